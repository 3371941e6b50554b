"""The scene's compiled kernels against plain numpy: the radix sort, the voxel means, and the
crop-and-append of build()."""

import numpy as np
import pytest

from binpick_cli.grasp import scene
from binpick_cli.grasp.scene import BIN_WALL


@pytest.mark.parametrize("bits", [0, 1, 11, 12, 26, 40])
def test_radix_argsort_is_numpys_stable_argsort(bits):
    rng = np.random.default_rng(bits)
    key = rng.integers(0, 1 << bits, 5000) if bits else np.zeros(5000, np.int64)
    key[::7] = key[3]  # ties, which a stable sort keeps in input order
    order, sorted_key = scene._radix_argsort(key.astype(np.int64))
    assert np.array_equal(order, np.argsort(key, kind="stable"))
    assert np.array_equal(sorted_key, key[order])


def _voxel_reference(points, labels, v):
    """One mean per (voxel, label), summed in input order, sorted by voxel then label."""
    ijk = np.floor(points / v).astype(np.int64)
    groups: dict = {}
    for p, k, lab in zip(points, map(tuple, ijk), labels):
        groups.setdefault((*k, int(lab)), []).append(p)
    keys = sorted(groups)
    means = []
    for k in keys:
        s = np.zeros(3)
        for p in groups[k]:
            s = s + p
        means.append(s / len(groups[k]))
    return np.array(means), np.array([k[3] for k in keys], np.int32)


def test_voxel_means_equal_the_per_voxel_mean_in_input_order():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.2, -0.15, 0.6], [0.2, 0.15, 0.9], size=(3000, 3))
    pts[1000:1500] = pts[:500] + 1e-4  # several points per voxel
    labels = rng.integers(-1, 6, len(pts)).astype(np.int32)
    got, got_labels = scene.voxel_downsample(pts, labels, 0.01)
    ref, ref_labels = _voxel_reference(pts, labels, 0.01)
    assert np.array_equal(got_labels, ref_labels)
    assert np.array_equal(got, ref)  # bit for bit: the same sums in the same order


def test_build_keeps_the_roi_and_appends_the_walls_in_order():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.3, 0.3, size=(400, 3))
    labels = rng.integers(0, 4, len(pts)).astype(np.int32)
    walls = rng.uniform(-0.3, 0.3, size=(50, 3))
    T = np.eye(4)
    T[:3, 3] = [0.05, 0.0, 0.0]
    lo, hi = np.array([-0.1, -0.2, -0.3]), np.array([0.1, 0.2, 0.3])
    got, got_labels = scene._kept_with_walls(pts, labels, T, lo, hi, walls)
    x = pts - T[:3, 3]
    inside = np.all((x >= lo) & (x <= hi), axis=1)
    assert 0 < inside.sum() < len(pts)
    assert np.array_equal(got, np.concatenate([pts[inside], walls]))
    assert np.array_equal(got_labels, np.concatenate([labels[inside], np.full(len(walls), BIN_WALL)]))
    assert got_labels.dtype == np.int32
