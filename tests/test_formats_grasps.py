"""grasps.json (binpick.grasps), gripper files (binpick.gripper) and bin files (binpick.bin): golden
files, round trips, the built-in grippers, unit conversion, the bin's slabs against render's
BinWorld, its surface points, and rejection of a wrong version, a missing key and a wrong shape
naming the field."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import bin as bin_fmt
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import grasps as grasps_fmt
from binpick_cli.formats import gripper as gripper_fmt
from binpick_cli.formats.document import read_document
from binpick_cli.geometry import chain
from binpick_cli.grasp.gripper import ParallelJaw, Suction

GOLDEN = Path(__file__).parent / "golden" / "grasps"
GOLDEN_GRASPS = GOLDEN / "grasps_v1.json"
GOLDEN_GRIPPER = GOLDEN / "gripper_v1.yaml"
GOLDEN_BIN = GOLDEN / "bin_v1.yaml"


def translation_z(d: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = d
    return T


# ---------------------------------------------------------------- gripper


def test_builtin_grippers_load_in_metres():
    assert gripper_fmt.builtin_names() == ["franka_hand", "robotiq_2f140", "robotiq_2f85", "suction_30mm", "suction_30mm_long"]
    robotiq = gripper_fmt.load("robotiq_2f85")
    assert isinstance(robotiq, ParallelJaw) and robotiq.name == "robotiq_2f85"
    # the files are in mm: 85 mm stroke, 22 mm pads
    assert robotiq.max_opening_m == 0.085 and robotiq.min_opening_m == 0.0 and robotiq.finger_width_m == 0.022
    franka = gripper_fmt.load("franka_hand")
    assert isinstance(franka, ParallelJaw) and franka.max_opening_m == 0.08 and franka.finger_length_m == 0.045
    suction = gripper_fmt.load("suction_30mm")
    assert isinstance(suction, Suction)
    assert (suction.cup_diameter_m, suction.cup_height_m, suction.body_diameter_m, suction.body_length_m) == \
        (0.03, 0.02, 0.02, 0.1)
    assert suction.max_tilt_deg == 20.0 and suction.seal_tolerance_m == 0.002
    for name in gripper_fmt.builtin_names():
        g = gripper_fmt.load(name)
        assert gripper_fmt.validate(gripper_fmt.to_doc(g), "x.yaml") == g


def test_gripper_golden_equals_what_to_doc_and_save_write(tmp_path):
    g = gripper_fmt.load(GOLDEN_GRIPPER)
    assert g == ParallelJaw(name="test_jaw", max_opening_m=0.06, min_opening_m=0.005, finger_length_m=0.05,
                            finger_width_m=0.02, finger_thickness_m=0.008, palm_width_m=0.1, palm_depth_m=0.04,
                            palm_height_m=0.07, max_force_n=50.0)
    assert gripper_fmt.to_doc(g) == read_document(GOLDEN_GRIPPER)
    gripper_fmt.save(tmp_path / "g.yaml", g)
    assert (tmp_path / "g.yaml").read_bytes() == GOLDEN_GRIPPER.read_bytes()
    assert not list(tmp_path.glob(".*"))  # no temporary left


@pytest.mark.parametrize("name", ["robotiq_2f85", "suction_30mm"])
def test_gripper_round_trip(tmp_path, name):
    g = gripper_fmt.load(name)
    gripper_fmt.save(tmp_path / "g.yaml", g)
    assert gripper_fmt.load(tmp_path / "g.yaml") == g  # a path loads that file
    assert read_document(tmp_path / "g.yaml")["unit"] == "m"


def test_gripper_unit_mm_converts_to_metres():
    doc = read_document(GOLDEN_GRIPPER)
    mm = copy.deepcopy(doc)
    mm["unit"] = "mm"
    mm["max_opening"], mm["min_opening"] = 60, 5
    mm["finger"] = {"length": 50, "width": 20, "thickness": 8}
    mm["palm"] = {"width": 100, "depth": 40, "height": 70}
    assert gripper_fmt.validate(mm, "g.yaml") == gripper_fmt.validate(doc, "g.yaml")
    assert gripper_fmt.validate(mm, "g.yaml").palm_height_m == 0.07


def test_gripper_unknown_name_lists_the_builtins():
    with pytest.raises(InputError) as e:
        gripper_fmt.load("robotiq_3f")
    assert e.value.field == "gripper"
    for name in ("franka_hand", "robotiq_2f85", "suction_30mm"):
        assert name in str(e.value)
    with pytest.raises(InputError, match="not found"):
        gripper_fmt.load("missing/gripper.yaml")


@pytest.mark.parametrize("mutate, field, message", [
    (lambda d: d.update(schema_version=2), "schema_version", "expected 1"),
    (lambda d: d.pop("max_opening"), "max_opening", "missing"),
    (lambda d: d.update(max_opening=-0.01), "max_opening", "expected a positive length"),
    (lambda d: d.update(min_opening=-0.001), "min_opening", "expected a non-negative length"),
    (lambda d: d.update(min_opening=0.06), "min_opening", "min_opening < max_opening"),
    (lambda d: d["finger"].pop("length"), "finger.length", "missing"),
    (lambda d: d["palm"].update(depth=0), "palm.depth", "positive length"),
    (lambda d: d.update(finger=[0.05, 0.02, 0.008]), "finger", "expected a mapping"),
    (lambda d: d.update(kind="vacuum"), "kind", "parallel_jaw, suction"),
    (lambda d: d.update(unit="in"), "unit", "m, mm"),
    (lambda d: d.update(max_openning=0.07), "max_openning", "unknown key"),
    (lambda d: d.update(max_force_n=-5), "max_force_n", "positive force"),
])
def test_gripper_rejects_bad_documents(mutate, field, message):
    doc = read_document(GOLDEN_GRIPPER)
    mutate(doc)
    with pytest.raises(InputError) as e:
        gripper_fmt.validate(doc, "g.yaml")
    assert e.value.field == field and e.value.file == "g.yaml"
    assert message in e.value.detail


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(max_tilt_deg=90), "max_tilt_deg"),
    (lambda d: d.pop("max_tilt_deg"), "max_tilt_deg"),
    (lambda d: d.update(seal_tolerance=0), "seal_tolerance"),
    (lambda d: d["cup"].pop("diameter"), "cup.diameter"),
    (lambda d: d.update(max_opening=0.05), "max_opening"),  # a parallel-jaw field on a suction gripper
])
def test_suction_gripper_rejects_bad_documents(mutate, field):
    doc = gripper_fmt.to_doc(gripper_fmt.load("suction_30mm"))
    mutate(doc)
    with pytest.raises(InputError) as e:
        gripper_fmt.validate(doc, "s.yaml")
    assert e.value.field == field


# ---------------------------------------------------------------- bin


def test_bin_golden_equals_what_to_doc_and_save_write(tmp_path):
    b = bin_fmt.load(GOLDEN_BIN)
    assert b.inner_size_m == (0.4, 0.3, 0.15) and b.wall_thickness_m == 0.01 and b.frame == "cam"
    np.testing.assert_array_equal(b.T_frame_from_bin, [[1, 0, 0, 0.02], [0, -1, 0, -0.01], [0, 0, -1, 0.7], [0, 0, 0, 1]])
    assert bin_fmt.to_doc(b) == read_document(GOLDEN_BIN)
    bin_fmt.save(tmp_path / "b.yaml", b)
    assert (tmp_path / "b.yaml").read_bytes() == GOLDEN_BIN.read_bytes()
    assert not list(tmp_path.glob(".*"))


def test_bin_round_trip_and_mm(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.05]
    b = bin_fmt.Bin((0.5, 0.35, 0.2), 0.008, "base", T)
    bin_fmt.save(tmp_path / "b.yaml", b)
    back = bin_fmt.load(tmp_path / "b.yaml")
    assert bin_fmt.to_doc(back) == bin_fmt.to_doc(b) and back.frame == "base"
    mm = {"schema": "binpick.bin", "schema_version": 1, "unit": "mm", "inner_size": [500, 350, 200],
          "wall_thickness": 8, "T_base_from_bin": [[1, 0, 0, 100], [0, 1, 0, -200], [0, 0, 1, 50], [0, 0, 0, 1]]}
    assert bin_fmt.to_doc(bin_fmt.validate(mm, "b.yaml")) == bin_fmt.to_doc(b)


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.pop("inner_size"), "inner_size"),
    (lambda d: d.update(inner_size=[0.4, 0.3]), "inner_size"),
    (lambda d: d.update(inner_size=[0.4, -0.3, 0.15]), "inner_size"),
    (lambda d: d.update(wall_thickness=0), "wall_thickness"),
    (lambda d: d.update(unit="cm"), "unit"),
    (lambda d: d.update(T_cam_from_bin=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "T_cam_from_bin"),
    (lambda d: d.update(T_cam_from_bin=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "T_cam_from_bin"),
    (lambda d: d.pop("T_cam_from_bin"), "T_world_from_bin"),
    (lambda d: d.update(T_world_from_bin=np.eye(4).tolist()), "T_cam_from_bin"),
    (lambda d: d.update(size=[1, 2, 3]), "size"),
])
def test_bin_rejects_bad_documents(mutate, field):
    doc = read_document(GOLDEN_BIN)
    mutate(doc)
    with pytest.raises(InputError) as e:
        bin_fmt.validate(doc, "b.yaml")
    assert e.value.field == field and e.value.file == "b.yaml"


def test_bin_boxes_match_binworld(tmp_path):
    """The five slabs have the size and place of the boxes render.scene.BinWorld builds."""
    from binpick_cli.render.scene import BinWorld

    size, t = (0.4, 0.3, 0.15), 0.01
    boxes = bin_fmt.boxes(bin_fmt.Bin(size, t, "world", np.eye(4)))
    assert [name for name, _, _ in boxes] == list(bin_fmt.SLABS)
    with BinWorld(size, t, 240.0, tmp_path / "meshes") as world:
        p = world.p
        for name, T, half in boxes:
            bid = world.static_ids[name]
            (shape,) = p.getCollisionShapeData(bid, -1, physicsClientId=world.client)
            assert shape[2] == p.GEOM_BOX
            np.testing.assert_allclose(half, np.asarray(shape[3]) / 2, atol=1e-9)  # pybullet gives full extents
            pos, orn = p.getBasePositionAndOrientation(bid, physicsClientId=world.client)
            np.testing.assert_allclose(T[:3, 3], pos, atol=1e-9)
            np.testing.assert_allclose(orn, [0, 0, 0, 1], atol=1e-12)
            np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    by_name = {name: (T, half) for name, T, half in boxes}
    # by hand: floor slab 0.42 x 0.32 x 0.01 on z in [0, t]; walls up to t + lz
    np.testing.assert_allclose(by_name["bin_bottom"][1], [0.21, 0.16, 0.005])
    np.testing.assert_allclose(by_name["wall_x_pos"][0][:3, 3] + by_name["wall_x_pos"][1], [0.21, 0.16, 0.16])
    np.testing.assert_allclose(by_name["wall_y_neg"][0][:3, 3] - by_name["wall_y_neg"][1], [-0.2, -0.16, 0.01])


def test_bin_boxes_follow_the_pose():
    b = bin_fmt.load(GOLDEN_BIN)
    for (name, T, half), (_, T0, half0) in zip(bin_fmt.boxes(b), bin_fmt.boxes(bin_fmt.Bin(b.inner_size_m,
                                                                                           b.wall_thickness_m,
                                                                                           "world", np.eye(4)))):
        np.testing.assert_allclose(T, b.T_frame_from_bin @ T0)
        np.testing.assert_array_equal(half, half0)


@pytest.mark.parametrize("spacing", [0.02, 0.033, 0.5])
def test_bin_surface_points_lie_on_the_faces_with_the_spacing(spacing):
    b = bin_fmt.load(GOLDEN_BIN)  # posed in the camera frame: the points must follow
    pts, names = bin_fmt.surface_points(b, spacing)
    assert pts.shape == (len(names), 3) and pts.dtype == np.float64
    assert set(names.tolist()) == set(bin_fmt.SLABS)
    eps = 1e-9
    for name, T, half in bin_fmt.boxes(b):
        local = (pts[names == name] - T[:3, 3]) @ T[:3, :3]  # into the box frame
        # inside or on the box, and on at least one face
        assert np.all(np.abs(local) <= half + eps)
        assert np.all(np.min(half - np.abs(local), axis=1) <= eps)
        for axis in range(3):
            for sign in (-1, 1):
                face = local[np.abs(local[:, axis] - sign * half[axis]) <= eps]
                assert len(face) >= 4
                counts = 1
                for a in (a for a in range(3) if a != axis):
                    values = np.unique(np.round(face[:, a], 12))
                    # the grid reaches both edges and neighbours are at most `spacing` apart
                    assert values[0] == pytest.approx(-half[a]) and values[-1] == pytest.approx(half[a])
                    assert np.all(np.diff(values) <= spacing + eps)
                    counts *= len(values)
                assert len(face) >= counts  # a full grid (edge points may come twice)
    again, names_again = bin_fmt.surface_points(b, spacing)
    np.testing.assert_array_equal(again, pts)
    np.testing.assert_array_equal(names_again, names)


def test_bin_surface_points_rejects_bad_spacing():
    with pytest.raises(InputError) as e:
        bin_fmt.surface_points(bin_fmt.load(GOLDEN_BIN), 0.0)
    assert e.value.field == "spacing_m"


def test_bin_in_coco_json():
    doc = dataset_fmt.empty_coco([])
    assert bin_fmt.from_coco(doc, "coco.json") is None
    doc["bin"] = bin_fmt.to_doc(bin_fmt.Bin((0.4, 0.3, 0.15), 0.01, "world", np.eye(4)))
    dataset_fmt.validate_coco(doc, "coco.json")
    b = bin_fmt.from_coco(doc, "coco.json")
    assert b.inner_size_m == (0.4, 0.3, 0.15) and b.frame == "world"
    doc["bin"]["wall_thickness"] = -1
    for check in (lambda: dataset_fmt.validate_coco(doc, "coco.json"), lambda: bin_fmt.from_coco(doc, "coco.json")):
        with pytest.raises(InputError) as e:
            check()
        assert e.value.field == "bin.wall_thickness"
    doc["bin"] = [1, 2]
    with pytest.raises(InputError) as e:
        dataset_fmt.validate_coco(doc, "coco.json")
    assert e.value.field == "bin"


def test_dataset_merge_keeps_the_bin(tmp_path):
    bin_doc = bin_fmt.to_doc(bin_fmt.Bin((0.5, 0.4, 0.2), 0.012, "world", np.eye(4)))
    shards = []
    for i in (1, 2):
        doc = dataset_fmt.empty_coco([{"id": 1, "name": "part"}])
        doc["bin"] = bin_doc
        doc["images"] = [{"id": i, "file_name": f"rgb/{i:06d}.png", "width": 4, "height": 3}]
        shard = tmp_path / f"s{i}"
        (shard / "rgb").mkdir(parents=True)
        (shard / "rgb" / f"{i:06d}.png").write_bytes(b"png")
        dataset_fmt.save_coco(shard / "coco.json", doc)
        shards.append(shard)
    merged = dataset_fmt.load_coco(dataset_fmt.merge(shards, tmp_path / "merged"))
    assert merged["bin"] == bin_doc and [im["id"] for im in merged["images"]] == [1, 2]


def test_render_dataset_records_its_bin(tiny_usb_dataset):
    b = bin_fmt.from_coco(dataset_fmt.load_coco(tiny_usb_dataset), tiny_usb_dataset / "coco.json")
    assert b is not None and b.frame == "world"
    assert b.inner_size_m == (0.40, 0.30, 0.15) and b.wall_thickness_m == 0.01  # render-dataset's defaults
    np.testing.assert_array_equal(b.T_frame_from_bin, np.eye(4))


# ---------------------------------------------------------------- grasps


def test_golden_grasps_file_loads_and_is_consistent():
    doc = grasps_fmt.load(GOLDEN_GRASPS)
    assert gripper_fmt.validate(doc["gripper"], GOLDEN_GRASPS) == gripper_fmt.load("robotiq_2f85")
    im = doc["images"][0]
    T_base_from_cam = grasps_fmt.matrix(im["T_base_from_cam"])
    for g in im["grasps"]:
        T_grasp = grasps_fmt.matrix(g["T_cam_from_grasp"])
        # the pre-grasp pose is the grasp pose backed off 5 cm along the approach (grasp z)
        np.testing.assert_allclose(grasps_fmt.matrix(g["T_cam_from_pregrasp"]), T_grasp @ translation_z(-0.05),
                                   atol=1e-12)
        for suffix in ("grasp", "pregrasp"):
            T_base = grasps_fmt.matrix(g[f"T_base_from_{suffix}"])
            np.testing.assert_allclose(T_base, T_base_from_cam @ grasps_fmt.matrix(g[f"T_cam_from_{suffix}"]),
                                       atol=1e-12)
            values = chain.control_values(T_base)
            robot = g["robot" if suffix == "grasp" else "robot_pregrasp"]
            np.testing.assert_allclose(values["translation_m"], robot["translation_m"], atol=1e-12)
            np.testing.assert_allclose(values["quat_xyzw"], robot["quat_xyzw"], atol=1e-12)
    assert [g["rank"] for g in im["grasps"]] == [1, 2]
    assert [r["reason"] for r in im["rejected"]] == ["collision", "too_wide"]
    assert grasps_fmt.matrix(None) is None


def test_grasps_round_trip(tmp_path):
    doc = grasps_fmt.load(GOLDEN_GRASPS)
    grasps_fmt.save(tmp_path / "g.json", doc)
    assert json.loads((tmp_path / "g.json").read_text()) == doc == json.loads(GOLDEN_GRASPS.read_text())
    assert not list(tmp_path.glob(".*"))  # no temporary left


def test_grasps_save_refuses_an_invalid_document(tmp_path):
    doc = grasps_fmt.load(GOLDEN_GRASPS)
    doc["strategy"] = "random"
    with pytest.raises(InputError):
        grasps_fmt.save(tmp_path / "g.json", doc)
    assert not list(tmp_path.iterdir())


IDENTITY = np.eye(4).tolist()


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.pop("images"), "images"),
    (lambda d: d.pop("dataset"), "dataset"),
    (lambda d: d.pop("poses"), "poses"),
    (lambda d: d.update(source="guess"), "source"),
    (lambda d: d.update(strategy="random"), "strategy"),
    (lambda d: d.update(warnings=["ok", 3]), "warnings"),
    (lambda d: d.update(families=["instance", "grip"]), "families"),
    (lambda d: d.update(families=[]), "families"),
    (lambda d: d.pop("gripper"), "gripper"),
    (lambda d: d.update(gripper=[1]), "gripper"),
    (lambda d: d["gripper"].update(max_opening=-0.085), "gripper.max_opening"),
    (lambda d: d["gripper"]["finger"].pop("width"), "gripper.finger.width"),
    (lambda d: d["images"][1].update(image_id=3), "images[1].image_id"),
    (lambda d: d["images"][0].pop("file_name"), "images[0].file_name"),
    (lambda d: d["images"][0].update(T_base_from_cam=[[1, 0, 0, 0]]), "images[0].T_base_from_cam"),
    (lambda d: d["images"][0]["grasps"][0].update(rank=2), "images[0].grasps[0].rank"),
    (lambda d: d["images"][0]["grasps"].reverse(), "images[0].grasps[0].rank"),
    (lambda d: d["images"][0]["grasps"][1].update(family="magic"), "images[0].grasps[1].family"),
    (lambda d: d["images"][0]["grasps"][0].pop("gripper"), "images[0].grasps[0].gripper"),
    (lambda d: d["images"][0]["grasps"][0].update(score="high"), "images[0].grasps[0].score"),
    (lambda d: d["images"][0]["grasps"][0].pop("sub_scores"), "images[0].grasps[0].sub_scores"),
    (lambda d: d["images"][0]["grasps"][0]["sub_scores"].update(clearance=None), "images[0].grasps[0].sub_scores"),
    (lambda d: d["images"][0]["grasps"][0].update(width_m="wide"), "images[0].grasps[0].width_m"),
    (lambda d: d["images"][0]["grasps"][0].update(T_cam_from_grasp=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
     "images[0].grasps[0].T_cam_from_grasp"),
    (lambda d: d["images"][0]["grasps"][0].pop("T_cam_from_pregrasp"), "images[0].grasps[0].T_cam_from_pregrasp"),
    (lambda d: d["images"][0]["grasps"][1].update(T_cam_from_pregrasp=np.diag([1, 1, -1, 1]).tolist()),
     "images[0].grasps[1].T_cam_from_pregrasp"),
    (lambda d: d["images"][0]["grasps"][0].update(T_base_from_grasp=[[0.0] * 4] * 4), "images[0].grasps[0].T_base_from_grasp"),
    (lambda d: d["images"][0]["grasps"][0]["robot"].update(quat_xyzw=[1, 0, 0]), "images[0].grasps[0].robot.quat_xyzw"),
    (lambda d: d["images"][0]["grasps"][0]["robot"].update(quat_xyzw=[1, 1, 0, 0]), "images[0].grasps[0].robot.quat_xyzw"),
    (lambda d: d["images"][0]["grasps"][0]["robot_pregrasp"].pop("translation_m"),
     "images[0].grasps[0].robot_pregrasp.translation_m"),
    (lambda d: d["images"][0]["grasps"][0].pop("instance"), "images[0].grasps[0].instance"),
    (lambda d: d["images"][0]["grasps"][0]["instance"].update(det_index="0"), "images[0].grasps[0].instance.det_index"),
    (lambda d: d["images"][0]["grasps"][0]["instance"].update(pose_index=None), "images[0].grasps[0].instance.pose_index"),
    (lambda d: d["images"][0]["grasps"][0].update(extra=[1, 2]), "images[0].grasps[0].extra"),
    (lambda d: d["images"][0]["rejected"][0].update(reason=""), "images[0].rejected[0].reason"),
    (lambda d: d["images"][0]["rejected"][0].pop("detail"), "images[0].rejected[0].detail"),
    (lambda d: d["images"][0]["rejected"][0].update(T_cam_from_grasp=IDENTITY[:3]), "images[0].rejected[0].T_cam_from_grasp"),
    (lambda d: d["images"][0]["rejected"][1]["instance"].update(object_name=7), "images[0].rejected[1].instance.object_name"),
    (lambda d: d.update(families=["instance", "valley"]), "images[0].rejected[0].family"),
    (lambda d: d["images"][0].pop("counts"), "images[0].counts"),
    (lambda d: d["images"][0]["counts"]["valley"].update(rejected=2), "images[0].counts.valley.rejected"),
    (lambda d: d["images"][0]["counts"]["surface"].pop("candidates"), "images[0].counts.surface.candidates"),
    (lambda d: d["images"][1].update(grasps={}), "images[1].grasps"),
])
def test_grasps_rejects_bad_documents(mutate, field):
    doc = copy.deepcopy(grasps_fmt.load(GOLDEN_GRASPS))
    mutate(doc)
    with pytest.raises(InputError) as e:
        grasps_fmt.validate(doc, "grasps.json")
    assert e.value.field == field and e.value.file == "grasps.json"


def test_grasps_accepts_suction_and_no_poses_file():
    doc = copy.deepcopy(grasps_fmt.load(GOLDEN_GRASPS))
    doc["gripper"] = gripper_fmt.to_doc(gripper_fmt.load("suction_30mm"))
    doc["poses"] = None
    for g in doc["images"][0]["grasps"]:
        g["gripper"], g["width_m"] = "suction_30mm", None
    assert grasps_fmt.validate(doc, "grasps.json") is doc
