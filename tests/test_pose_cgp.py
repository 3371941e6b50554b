"""Protective correction (binpick_cli.pose.cgp, paper 001 Algorithm 1): the decision table, the
measured and expected visible-surface centroids on rendered soap frames, keep / replace / reject."""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.formats import object_model
from binpick_cli.formats.dataset import load_frame
from binpick_cli.pose import cgp
from binpick_cli.pose.observation import Observation, View


@pytest.mark.parametrize("D0,verdict", [(0.0, "keep"), (0.005, "keep"), (0.01, "keep"), (np.nextafter(0.01, 1), "replace"),
                                        (0.02, "replace"), (0.03, "replace"), (np.nextafter(0.03, 1), "reject"),
                                        (0.5, "reject")])
def test_decision_table(D0, verdict):
    assert cgp.decide(D0, 0.01, 0.03) == verdict


def test_decision_errors():
    for bad in (-1e-9, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="D0_m"):
            cgp.decide(bad, 0.01, 0.03)
    for d1, d2 in ((0.03, 0.01), (0.02, 0.02), (-0.01, 0.03), (0.01, float("nan"))):
        with pytest.raises(ValueError, match="d1_m"):
            cgp.decide(0.0, d1, d2)
        with pytest.raises(ValueError, match="d1_m"):
            cgp.CgpParams(d1_m=d1, d2_m=d2)
    assert cgp.CgpParams().d1_m == 0.01 and cgp.CgpParams().d2_m == 0.03  # the paper's values
    with pytest.raises(ValueError, match="correction_iterations"):
        cgp.CgpParams(correction_iterations=0)


@pytest.fixture(scope="module")
def soap():
    return object_model.load("soap")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("cgp") / "ds"
    render_dataset.run(out, render_dataset.Params(objects=("soap",), num_images=2, min_objects=3, max_objects=4,
                                                  image_width_px=640, image_height_px=480, workers=1,
                                                  preview_images=0), seed=0)
    return [load_frame(out / "frames" / f"{i:06d}.npz") for i in range(2)]


def instances(frames, sensor=False):
    for f in frames:
        view = View(f.K, np.zeros(5), f.depth_m if sensor else f.depth_clean_m)
        for row in range(len(f.T_cam_from_obj)):
            yield view, Observation("soap", 0, f.inst_mask == row + 1, np.zeros((9, 3))), f.T_cam_from_obj[row]


def test_model_depth_matches_the_render(frames, soap):
    from binpick_cli.pose.observation import instance_points

    for view, obs, G in instances(frames):
        pts, _, rays = instance_points(view, obs.mask)
        z = cgp.model_depth_m(soap, G, rays)
        assert np.all(np.isfinite(z))
        assert np.max(np.abs(z - pts[:, 2])) < 2e-5  # measured 9e-6 m (float32 depth and rays)


def test_ground_truth_pose_is_kept(frames, soap):
    worst = {False: 0.0, True: 0.0}
    for sensor in (False, True):
        for view, obs, G in instances(frames, sensor):
            r = cgp.check(view, obs, soap, G)
            assert r.verdict == "keep" and r.failure is None
            assert np.array_equal(r.T_cam_from_obj_corrected, G)
            assert r.num_points > 1000 and r.num_expected_points > 1000
            worst[sensor] = max(worst[sensor], r.D0_m)
            # the visible-surface centroid is not the object centre: comparing with the origin
            # would report the part's depth offset as an error
            assert np.abs(r.t_measured_m - G[:3, 3]).sum() > 0.005
    # measured: 0.023 mm on exact depth, 0.071 mm on sensor-like depth (noise, edge dropout)
    assert worst[False] < 1e-4 and worst[True] < 2e-4


@pytest.mark.parametrize("shift", [(0.02, 0, 0), (0, -0.02, 0), (0, 0, 0.02), (0, 0, -0.02), (0.01, 0.008, 0)])
def test_two_centimetre_error_is_replaced(frames, soap, shift):
    for sensor in (False, True):
        for view, obs, G in instances(frames, sensor):
            T = G.copy()
            T[:3, 3] += shift
            r = cgp.check(view, obs, soap, T)
            assert r.verdict == "replace", (sensor, r.D0_m)
            assert 0.01 < r.D0_m <= 0.03
            Tc = r.T_cam_from_obj_corrected
            assert np.array_equal(Tc[:3, :3], T[:3, :3]) and np.array_equal(Tc[3], [0, 0, 0, 1])
            # measured: <= 0.03 mm on exact depth, <= 0.5 mm on sensor-like depth
            assert np.linalg.norm(Tc[:3, 3] - G[:3, 3]) < (2e-4 if not sensor else 1e-3)


@pytest.mark.parametrize("shift", [(0.05, 0, 0), (0, 0.05, 0), (0, 0, 0.05), (-0.03, 0.03, 0)])
def test_five_centimetre_error_is_rejected(frames, soap, shift):
    for view, obs, G in instances(frames):
        T = G.copy()
        T[:3, 3] += shift
        r = cgp.check(view, obs, soap, T)
        assert r.verdict == "reject" and r.T_cam_from_obj_corrected is None and r.failure is None
        assert r.D0_m > 0.03


def test_single_correction_step(frames, soap):
    view, obs, G = next(instances(frames))
    T = G.copy()
    T[:3, 3] += (0.02, 0, 0)
    r = cgp.check(view, obs, soap, T, cgp.CgpParams(correction_iterations=1))
    assert r.verdict == "replace" and r.correction_steps == 1
    assert np.allclose(r.T_cam_from_obj_corrected[:3, 3], T[:3, 3] + r.t_measured_m - r.t_expected_m)


def test_largest_component_ignores_stray_mask_pixels(frames, soap):
    f = frames[0]
    view = View(f.K, np.zeros(5), f.depth_clean_m)
    G = f.T_cam_from_obj[0]
    clean = cgp.check(view, Observation("soap", 0, f.inst_mask == 1, np.zeros((9, 3))), soap, G)
    # a blob of another instance's pixels joins the mask (a segmentation error)
    mask = f.inst_mask == 1
    rows, cols = np.nonzero(f.inst_mask == 2)
    blob = np.argsort(rows * 10000 + cols)[:200]
    mask[rows[blob], cols[blob]] = True
    r = cgp.check(view, Observation("soap", 0, mask, np.zeros((9, 3))), soap, G)
    assert r.num_points == clean.num_points
    assert np.allclose(r.t_measured_m, clean.t_measured_m, atol=1e-12)
    assert r.verdict == "keep" and r.D0_m < 1e-4
    # the component is found in 3D: the part's own pixels stay together, except single pixels of
    # side faces seen at a grazing angle on the silhouette, whose depth jumps by more than the
    # connection threshold (33 of 6658 here); they are left out of measurement and expectation alike
    from scipy.ndimage import binary_erosion

    own = f.inst_mask == 1
    t, pts, comp = cgp.measure(view, Observation("soap", 0, own, np.zeros((9, 3))))
    assert comp.sum() == len(pts) >= 0.99 * int((own & (f.depth_clean_m > 0)).sum())
    interior = binary_erosion(own, np.ones((3, 3), bool))
    assert not np.any(own & ~comp & interior)


def test_occluded_part(frames, soap):
    """A board 4 cm in front of the part hides its left half (every image column left of the
    part's median column): the mask loses those pixels, the depth shows the board; the expected
    centroid leaves the hidden pixels out, so the GT pose is kept and a shifted one corrected."""
    f = frames[0]
    G = f.T_cam_from_obj[0]
    mask = f.inst_mask == 1
    rows, cols = np.nonzero(mask)
    c_cut = int(np.median(cols))
    depth = f.depth_clean_m.copy()
    depth[:, :c_cut] = np.float32(f.depth_clean_m[mask].min() - 0.04)
    mask[:, :c_cut] = False
    view = View(f.K, np.zeros(5), depth)
    r = cgp.check(view, Observation("soap", 0, mask, np.zeros((9, 3))), soap, G)
    assert r.verdict == "keep" and r.D0_m < 1e-4
    T = G.copy()
    T[:3, 3] += (0.0, 0.015, 0.0)
    r = cgp.check(view, Observation("soap", 0, mask, np.zeros((9, 3))), soap, T)
    assert r.verdict == "replace" and np.linalg.norm(r.T_cam_from_obj_corrected[:3, 3] - G[:3, 3]) < 1e-3


def test_failures_reject_with_a_reason(frames, soap):
    f = frames[0]
    view = View(f.K, np.zeros(5), f.depth_clean_m)
    G = f.T_cam_from_obj[0]
    r = cgp.check(view, Observation("soap", 0, np.zeros(view.shape, bool), np.zeros((9, 3))), soap, G)
    assert r.verdict == "reject" and r.failure == "too_few_points" and r.T_cam_from_obj_corrected is None
    assert np.isnan(r.D0_m) and r.num_points == 0
    T = G.copy()
    T[:3, 3] = (0.0, 0.0, -0.5)  # predicted behind the camera: nothing to compare with
    r = cgp.check(view, Observation("soap", 0, f.inst_mask == 1, np.zeros((9, 3))), soap, T)
    assert r.verdict == "reject" and r.failure == "no_expected_surface"


def test_deterministic(frames, soap):
    view, obs, G = next(instances(frames, sensor=True))
    T = G.copy()
    T[:3, 3] += (0.012, 0, 0.005)
    a, b = cgp.check(view, obs, soap, T), cgp.check(view, obs, soap, T)
    assert a.D0_m == b.D0_m and np.array_equal(a.T_cam_from_obj_corrected, b.T_cam_from_obj_corrected)
