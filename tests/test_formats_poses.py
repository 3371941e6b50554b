"""poses.json (binpick.poses), handeye.json (binpick.handeye) and robot poses: golden files, round
trips, and rejection of a wrong version, a missing key and a wrong shape naming the field."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import handeye as handeye_fmt
from binpick_cli.formats import poses as poses_fmt
from binpick_cli.geometry import chain

GOLDEN = Path(__file__).parent / "golden" / "poses"


def test_golden_poses_file_loads_and_is_consistent():
    doc = poses_fmt.load(GOLDEN / "poses_v1.json")
    inst = doc["images"][0]["instances"][0]
    T_base_from_cam = poses_fmt.matrix(doc["images"][0]["T_base_from_cam"])
    # the stored base-frame values follow from the stored camera-frame pose through geometry.chain
    assert np.allclose(chain.T_base_from_obj(T_base_from_cam, poses_fmt.matrix(inst["T_cam_from_obj"])),
                       poses_fmt.matrix(inst["T_base_from_obj"]))
    values = chain.control_values(T_base_from_cam @ poses_fmt.matrix(inst["T_cam_from_pickup"]))
    assert np.allclose(values["translation_m"], inst["robot"]["translation_m"])
    assert np.allclose(values["quat_xyzw"], inst["robot"]["quat_xyzw"])
    assert doc["images"][0]["instances"][1]["failure"] == "missing_keypoints"


def test_poses_round_trip(tmp_path):
    doc = poses_fmt.load(GOLDEN / "poses_v1.json")
    poses_fmt.save(tmp_path / "p.json", doc)
    assert json.loads((tmp_path / "p.json").read_text()) == doc
    assert not list(tmp_path.glob(".*"))  # no temporary left


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.pop("images"), "images"),
    (lambda d: d.update(source="guess"), "source"),
    (lambda d: d["images"][0]["instances"][0].update(T_cam_from_obj=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
     "images[0].instances[0].T_cam_from_obj"),
    (lambda d: d["images"][0]["instances"][0].update(T_cam_from_obj=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     "images[0].instances[0].T_cam_from_obj"),
    (lambda d: d["images"][0]["instances"][0].pop("object_name"), "images[0].instances[0].object_name"),
    (lambda d: d["images"][0]["instances"][0].update(method="magic"), "images[0].instances[0].method"),
    (lambda d: d["images"][0]["instances"][0].update(T_cam_from_obj=None), "images[0].instances[0].T_cam_from_obj"),
    (lambda d: d["images"][0]["instances"][1].pop("failure"), "images[0].instances[1].failure"),
    (lambda d: d["images"][0]["instances"][0]["cgp"].update(verdict="maybe"), "images[0].instances[0].cgp.verdict"),
    (lambda d: d["images"][1].update(image_id=3), "images[1].image_id"),
])
def test_poses_rejects_bad_documents(mutate, field):
    doc = copy.deepcopy(poses_fmt.load(GOLDEN / "poses_v1.json"))
    mutate(doc)
    with pytest.raises(InputError) as e:
        poses_fmt.validate(doc, "poses.json")
    assert e.value.field == field and e.value.file == "poses.json"


def test_golden_handeye_and_robot_poses():
    he = handeye_fmt.load(GOLDEN / "handeye_v1.json")
    assert he["setup"] == "eye_in_hand"
    T_flange_from_cam = handeye_fmt.transform(he)
    robot = handeye_fmt.load_robot_poses(GOLDEN / "robot_poses_v1.json")
    assert set(robot) == {3}
    T = chain.T_base_from_cam("eye_in_hand", T_flange_from_cam, robot[3])
    # eye-in-hand: the camera sits on the flange, so its base pose is T_base_from_flange @ T_flange_from_cam
    assert np.allclose(T, robot[3] @ T_flange_from_cam)
    assert np.allclose(T[:3, 3], [0.4 + 0.03, 0.1 + 0.01, 0.7 - 0.06])


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=0), "schema_version"),
    (lambda d: d.update(setup="eye_on_table"), "setup"),
    (lambda d: d.pop("T_flange_from_cam"), "T_flange_from_cam"),
    (lambda d: d.update(setup="eye_to_hand"), "T_base_from_cam"),
    (lambda d: d.update(K=[[1, 0], [0, 1]]), "K"),
])
def test_handeye_rejects_bad_documents(mutate, field):
    doc = copy.deepcopy(handeye_fmt.load(GOLDEN / "handeye_v1.json"))
    mutate(doc)
    with pytest.raises(InputError) as e:
        handeye_fmt.validate(doc, "handeye.json")
    assert e.value.field == field


def test_handeye_round_trip(tmp_path):
    doc = handeye_fmt.load(GOLDEN / "handeye_v1.json")
    handeye_fmt.save(tmp_path / "h.json", doc)
    assert handeye_fmt.load(tmp_path / "h.json") == doc


def test_robot_poses_rejects_bad_pose(tmp_path):
    doc = json.loads((GOLDEN / "robot_poses_v1.json").read_text())
    doc["poses"][0]["T_base_from_flange"] = [[1, 0, 0, 0]]
    (tmp_path / "r.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        handeye_fmt.load_robot_poses(tmp_path / "r.json")
    assert e.value.field == "poses[0].T_base_from_flange"
