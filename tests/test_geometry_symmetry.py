"""Keypoint permutations and flip indices from object symmetries (geometry/symmetry.py), and the
per-category permutations of a dataset (formats.dataset.keypoint_symmetries)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import object_model
from binpick_cli.geometry.symmetry import keypoint_permutations, mirror_flip_index
from binpick_cli.render import annotate

HALF_TURN_Z = [[[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]]


@pytest.fixture(scope="module")
def usb():
    return object_model.load("usb_pack")


def _is_perm(p: np.ndarray) -> bool:
    return sorted(p.tolist()) == list(range(len(p)))


def _check_rows(points: np.ndarray, syms: np.ndarray, perms: np.ndarray) -> None:
    """Every row is a permutation that some symmetry (or the identity) realises: S kp_i = kp_p[i]."""
    transforms = [np.eye(4)] + list(np.asarray(syms).reshape(-1, 4, 4))
    np.testing.assert_array_equal(perms[0], np.arange(len(points)))
    assert len({tuple(r) for r in perms.tolist()}) == len(perms)
    for p in perms:
        assert _is_perm(p)
        assert any(np.allclose(points @ T[:3, :3].T + T[:3, 3], points[p], atol=1e-9) for T in transforms)


def test_usb_pack_front_has_identity_and_the_half_turn_about_z(usb):
    front = usb.classes[0]
    perms = keypoint_permutations(front.keypoints_obj, usb.symmetries_discrete)
    # the half turns about x and y carry the front face's corners onto the back face: no permutation
    np.testing.assert_array_equal(perms, [[0, 1, 2, 3], [2, 3, 0, 1]])
    assert perms.dtype == np.int64
    _check_rows(front.keypoints_obj, usb.symmetries_discrete, perms)
    back = usb.classes[1]
    np.testing.assert_array_equal(keypoint_permutations(back.keypoints_obj, usb.symmetries_discrete),
                                  [[0, 1, 2, 3], [2, 3, 0, 1]])


def test_d2_box_gives_four_permutations_that_form_a_group():
    soap = object_model.load("soap")  # 94 x 58 x 32 mm: the three half turns (D2)
    pts = soap.classes[0].keypoints_obj
    perms = keypoint_permutations(pts, soap.symmetries_discrete)
    assert perms.shape == (4, 9)
    _check_rows(pts, soap.symmetries_discrete, perms)
    assert np.all(perms[:, 8] == 8)  # the centre stays
    rows = {tuple(r) for r in perms.tolist()}
    for a in perms:
        for b in perms:
            assert tuple(a[b].tolist()) in rows  # closed under composition
    # a square cross-section (45 x 45 mm) adds quarter turns and diagonal half turns: 8 rotations
    tablet = object_model.load("calcium_tablet")
    perms8 = keypoint_permutations(tablet.classes[0].keypoints_obj, tablet.symmetries_discrete)
    assert perms8.shape == (8, 9)
    _check_rows(tablet.classes[0].keypoints_obj, tablet.symmetries_discrete, perms8)


def test_tolerance_duplicates_and_no_symmetry():
    pts = np.array([[-0.05, -0.03, 0.0], [0.05, -0.03, 0.0], [0.05, 0.03, 0.0], [-0.05, 0.03, 0.0]])
    almost = np.array(HALF_TURN_Z, float)
    almost[0, 0, 3] = 2e-6  # 2 um off: within the default 10 um
    np.testing.assert_array_equal(keypoint_permutations(pts, almost), [[0, 1, 2, 3], [2, 3, 0, 1]])
    almost[0, 0, 3] = 1e-3
    np.testing.assert_array_equal(keypoint_permutations(pts, almost), [[0, 1, 2, 3]])
    # the identity listed, and the same permutation twice, give one row each
    twice = np.array([np.eye(4), HALF_TURN_Z[0], HALF_TURN_Z[0]])
    np.testing.assert_array_equal(keypoint_permutations(pts, twice), [[0, 1, 2, 3], [2, 3, 0, 1]])
    np.testing.assert_array_equal(keypoint_permutations(pts, np.zeros((0, 4, 4))), [[0, 1, 2, 3]])
    assert keypoint_permutations(np.zeros((0, 3)), np.array(HALF_TURN_Z)).shape == (1, 0)


def test_mirror_flip_index_of_usb_pack_front_is_an_involution(usb):
    pts = usb.classes[0].keypoints_obj
    flip = mirror_flip_index(pts)
    assert flip is not None and _is_perm(flip)
    np.testing.assert_array_equal(flip[flip], np.arange(4))  # flipping twice gives the identity
    np.testing.assert_array_equal(flip, [1, 0, 3, 2])  # reflection through x = 0 comes first
    np.testing.assert_allclose(pts * [-1, 1, 1], pts[flip], atol=1e-12)
    soap_flip = mirror_flip_index(object_model.load("soap").classes[0].keypoints_obj)
    np.testing.assert_array_equal(soap_flip, [1, 0, 3, 2, 5, 4, 7, 6, 8])


def test_mirror_flip_index_none_for_a_chiral_set():
    pts = np.array([[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.03], [0.01, 0.02, 0.03]])
    assert mirror_flip_index(pts) is None
    # only the y = 0 reflection works here, so it is the one returned
    pts = np.array([[0.01, 0.02, 0.0], [0.01, -0.02, 0.0], [0.03, 0.0, 0.0]])
    np.testing.assert_array_equal(mirror_flip_index(pts), [1, 0, 2])


# -- per-category permutations of a dataset -------------------------------------------------------------
def _dataset(tmp_path: Path, models=("usb_pack",)) -> tuple[Path, dict]:
    root = tmp_path / "ds"
    for name in models:
        shutil.copytree(object_model.data_dir() / "objects" / name, root / "objects" / name)
    cats, _ = annotate.categories([object_model.load(root / "objects" / n) for n in models])
    return root, dataset_fmt.empty_coco(cats)


def test_keypoint_symmetries_from_the_dataset_objects(tmp_path):
    root, doc = _dataset(tmp_path, ("usb_pack", "soap"))
    doc["categories"].append({"id": 9, "name": "tray", "supercategory": "tray", "keypoints": [], "skeleton": []})
    perms = dataset_fmt.keypoint_symmetries(root, doc)
    assert sorted(perms) == [1, 2, 3, 9]
    np.testing.assert_array_equal(perms[1], [[0, 1, 2, 3], [2, 3, 0, 1]])
    np.testing.assert_array_equal(perms[2], [[0, 1, 2, 3], [2, 3, 0, 1]])
    assert perms[3].shape == (4, 9)
    assert perms[9].shape == (1, 0)
    # no folder (a plain COCO file) or no object model: identity only
    assert all(p.shape[0] == 1 for p in dataset_fmt.keypoint_symmetries(None, doc).values())
    assert all(p.shape[0] == 1 for p in dataset_fmt.keypoint_symmetries(tmp_path / "elsewhere", doc).values())


def test_continuous_symmetry_is_ignored(tmp_path):
    folder = tmp_path / "ds" / "objects" / "pipe"
    folder.mkdir(parents=True)
    shutil.copyfile(Path(__file__).parent / "golden" / "object_model" / "box.obj", folder / "box.obj")
    (folder / "object.yaml").write_text(yaml.safe_dump({
        "schema": "binpick.object", "schema_version": 1, "name": "pipe", "unit": "mm", "mesh": "box.obj",
        "mass_kg": 0.1, "classes": [{"name": "pipe", "keypoints": {"names": ["a", "b"],
                                                                  "points": [[0, 0, 10], [0, 0, -10]]}}],
        "symmetry": {"continuous": [{"axis": [0, 0, 1]}]}}))
    doc = dataset_fmt.empty_coco([{"id": 1, "name": "pipe", "supercategory": "pipe", "keypoints": ["a", "b"]}])
    np.testing.assert_array_equal(dataset_fmt.keypoint_symmetries(tmp_path / "ds", doc)[1], [[0, 1]])


def test_category_kpt_perms_win_and_are_checked(tmp_path):
    root, doc = _dataset(tmp_path)
    doc["categories"][0]["kpt_perms"] = [[1, 0, 3, 2], [0, 1, 2, 3], [1, 0, 3, 2]]
    perms = dataset_fmt.keypoint_symmetries(root, doc)
    np.testing.assert_array_equal(perms[1], [[0, 1, 2, 3], [1, 0, 3, 2]])  # identity first, no repeats
    for bad, field in (([[0, 1, 2, 3], [0, 0, 1, 2]], "categories[0].kpt_perms[1]"),
                       ([[0, 1, 2]], "categories[0].kpt_perms[0]"), ("all", "categories[0].kpt_perms")):
        doc["categories"][0]["kpt_perms"] = bad
        with pytest.raises(InputError) as exc:
            dataset_fmt.keypoint_symmetries(root, doc)
        assert exc.value.field == field


def test_object_model_and_category_keypoints_must_agree(tmp_path):
    root, doc = _dataset(tmp_path)
    doc["categories"][1]["keypoints"] = ["a", "b", "c", "d"]
    with pytest.raises(InputError) as exc:
        dataset_fmt.keypoint_symmetries(root, doc)
    assert exc.value.field == "categories[1].keypoints" and "corner_1" in str(exc.value)
