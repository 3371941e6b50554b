"""`binpick rank-grasps`: a real run on rendered frames (every family, both gripper kinds), the
robot-frame values against a golden matrix, pick-order strategies, bad input (exit 2, nothing
written), a frame without a feasible grasp, and the command line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import grasps as grasps_fmt
from binpick_cli.stages import estimate_pose
from binpick_cli.stages import rank_grasps as stage


def binpick(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True, timeout=300)


def _p(**kw):
    return params_mod.resolve(stage.Params, None, [f"{k}={v}" for k, v in kw.items()])


@pytest.fixture(scope="module")
def posed(pose_usb_dataset, tmp_path_factory) -> tuple[Path, Path]:
    """The rendered usb_pack frames and their planar-keypoints poses from the ground truth."""
    out = tmp_path_factory.mktemp("grasp_poses") / "poses.json"
    estimate_pose.run(pose_usb_dataset, None, out, params_mod.resolve(estimate_pose.Params, None, []))
    return pose_usb_dataset, out


@pytest.fixture(scope="module")
def ranked(posed, tmp_path_factory) -> tuple[dict, Path]:
    ds, poses = posed
    out = tmp_path_factory.mktemp("grasps") / "grasps.json"
    doc = stage.run(ds, poses, out, _p(), overlay_dir=out.parent / "overlay")
    return doc, out


def test_run_ranks_every_family_and_explains_rejections(posed, ranked):
    ds, _ = posed
    doc, out = ranked
    assert grasps_fmt.load(out)["images"] == doc["images"]
    assert out.with_name("grasps.json.meta.json").is_file()
    assert doc["warnings"] == []  # render-dataset recorded its bin
    coco = json.loads((ds / "coco.json").read_text())
    assert len(doc["images"]) == len(coco["images"])
    families = set()
    for im in doc["images"]:
        assert im["grasps"], "every rendered frame has some feasible grasp"
        scores = [g["score"] for g in im["grasps"]]
        assert scores == sorted(scores, reverse=True)
        assert [g["rank"] for g in im["grasps"]] == list(range(1, len(scores) + 1))
        for g in im["grasps"]:
            families.add(g["family"])
            T = np.asarray(g["T_cam_from_grasp"])
            T_pre = np.asarray(g["T_cam_from_pregrasp"])
            # the pre-grasp lies 10 cm back along the approach
            np.testing.assert_allclose(T_pre[:3, 3], T[:3, 3] - 0.10 * T[:3, 2], atol=1e-9)
            assert g["width_m"] is not None and 0 < g["width_m"] <= 0.085
            if g["family"] == "instance":
                assert set(g["sub_scores"]) >= {"S_area", "S_compact", "S_mask", "S_vis", "S_inside", "S_geo",
                                                "S_conf", "S_kpt"}
                assert g["sub_scores"]["S_mask"] >= 0.91 and g["sub_scores"]["S_kpt"] >= 0.94 and g["score"] >= 0.92
            else:
                assert set(g["sub_scores"]) == {"Q_wrench", "Q_align", "Q_clear"}
                assert all(0 <= v <= 1 for v in g["sub_scores"].values())
        for r in im["rejected"]:
            assert r["reason"]
        total = {f: c["candidates"] for f, c in im["counts"].items()}
        assert total["surface"] > 100
        assert sum(total.values()) == len(im["grasps"]) + len(im["rejected"])
    assert families == {"instance", "valley", "surface"}
    # valley grasps are on parts inside the bin, not on its rim
    bin_doc = json.loads((ds / "coco.json").read_text())["bin"]
    (lx, ly, _), t = bin_doc["inner_size"], bin_doc["wall_thickness"]
    for im in doc["images"]:
        T_wc = np.asarray(next(i for i in coco["images"] if i["id"] == im["image_id"])["T_world_from_cam"])
        for g in im["grasps"]:
            if g["family"] == "valley":
                p_w = T_wc[:3, :3] @ np.asarray(g["extra"]["surface_point_cam_m"]) + T_wc[:3, 3]
                assert abs(p_w[0]) <= lx / 2 and abs(p_w[1]) <= ly / 2 and p_w[2] >= t
    reasons = {r["reason"] for im in doc["images"] for r in im["rejected"]}
    assert "collision" in reasons
    collided = next(r for im in doc["images"] for r in im["rejected"] if r["reason"] == "collision")
    assert collided["detail"]["part"] and collided["detail"]["with"] and collided["detail"]["phase"] in ("grasp", "approach")
    pngs = sorted((out.parent / "overlay").glob("*.png"))
    assert len(pngs) == len(coco["images"])


def test_deterministic(posed, ranked, tmp_path):
    ds, poses = posed
    doc, out = ranked
    again = stage.run(ds, poses, tmp_path / "g.json", _p())
    assert again["images"] == doc["images"]
    other = stage.run(ds, poses, tmp_path / "g2.json", _p(families="[surface]"), seed=5)
    assert other["images"][0]["grasps"] != [g for g in doc["images"][0]["grasps"] if g["family"] == "surface"]


def test_suction_gripper(posed, tmp_path):
    ds, poses = posed
    doc = stage.run(ds, poses, tmp_path / "g.json", _p(gripper="suction_30mm"))
    assert doc["gripper"]["kind"] == "suction"
    assert any("valley" in w for w in doc["warnings"])
    fams = {g["family"] for im in doc["images"] for g in im["grasps"]}
    assert fams == {"instance", "surface"}
    for im in doc["images"]:
        for g in im["grasps"]:
            assert g["width_m"] is None
            if g["family"] == "instance":
                # the cup sits on the face that looks at the camera, approaching against its normal
                assert np.asarray(g["T_cam_from_grasp"])[2, 2] > 0.5


def test_robot_frame_against_a_golden_matrix(posed, tmp_path):
    ds, poses = posed
    # eye-to-hand: a camera 1 m above the base at x = 0.5, looking straight down (180 deg about x)
    T_base_from_cam = np.array([[1.0, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]])
    he = tmp_path / "he.json"
    he.write_text(json.dumps({"schema": "binpick.handeye", "schema_version": 1, "setup": "eye_to_hand",
                              "T_base_from_cam": T_base_from_cam.tolist()}))
    doc = stage.run(ds, poses, tmp_path / "g.json", _p(families="[instance]"), handeye=he)
    g = doc["images"][0]["grasps"][0]
    T_cam = np.asarray(g["T_cam_from_grasp"])
    np.testing.assert_allclose(np.asarray(g["T_base_from_grasp"]), T_base_from_cam @ T_cam, atol=1e-12)
    np.testing.assert_allclose(g["robot"]["translation_m"], (T_base_from_cam @ T_cam)[:3, 3], atol=1e-12)
    # the same composition on a hand-made grasp, against matrices written out by hand
    fr = stage.FrameInput({"id": 0, "file_name": "x.png"}, None, [], np.array([0, 0, 1.0]), None, T_base_from_cam)
    from binpick_cli.grasp.candidate import Candidate

    T_grasp = np.eye(4)
    T_grasp[:3, 3] = [0.1, 0.2, 0.8]
    rec = stage._grasp_doc(Candidate("valley", "g", T_grasp), fr, 1, 0.1)
    golden = [[1.0, 0, 0, 0.6], [0, -1, 0, -0.2], [0, 0, -1, 0.2], [0, 0, 0, 1]]
    golden_pre = [[1.0, 0, 0, 0.6], [0, -1, 0, -0.2], [0, 0, -1, 0.3], [0, 0, 0, 1]]
    np.testing.assert_allclose(rec["T_base_from_grasp"], golden, atol=1e-12)
    np.testing.assert_allclose(rec["T_base_from_pregrasp"], golden_pre, atol=1e-12)
    np.testing.assert_allclose(rec["robot"]["quat_xyzw"], [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rec["robot_pregrasp"]["translation_m"], [0.6, -0.2, 0.3], atol=1e-12)


def test_strategies_order_the_feasible_grasps(posed, ranked, tmp_path):
    ds, poses = posed
    doc, _ = ranked
    high = stage.run(ds, poses, tmp_path / "h.json", _p(strategy="highest"))
    near = stage.run(ds, poses, tmp_path / "n.json", _p(strategy="nearest", reference_point_cam_m="[0.0, 0.0, 0.0]"))
    occl = stage.run(ds, poses, tmp_path / "o.json", _p(strategy="least_occluded"))
    for a, b, c, d in zip(doc["images"], high["images"], near["images"], occl["images"]):
        key = lambda g: json.dumps(g["T_cam_from_grasp"])  # noqa: E731
        assert sorted(map(key, a["grasps"])) == sorted(map(key, b["grasps"])) == sorted(map(key, c["grasps"]))
        assert len(d["grasps"]) == len(a["grasps"])
        vis = [g["extra"].get("visible_fraction_est", -1.0) for g in d["grasps"]]
        assert all(v >= w - 1e-9 for v, w in zip(vis, vis[1:]) if v >= 0 and w >= 0)
        # down is the world's -z: "highest" puts the smallest height-along-gravity first
        down = None
        coco = json.loads((ds / "coco.json").read_text())
        T_wc = np.asarray(next(im for im in coco["images"] if im["id"] == b["image_id"])["T_world_from_cam"])
        down = T_wc[:3, :3].T @ np.array([0, 0, -1.0])
        # measured where the gripper meets the part, not at the tool point lowered beside it
        h = [np.asarray(g["extra"]["surface_point_cam_m"]) @ down for g in b["grasps"]]
        assert h == sorted(h)
        dist = [np.linalg.norm(np.asarray(g["T_cam_from_grasp"])[:3, 3]) for g in c["grasps"]]
        assert np.all(np.diff(dist) >= -1e-9)


def test_no_feasible_grasp_is_an_empty_list_with_reasons(posed, tmp_path):
    ds, poses = posed
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text("schema: binpick.gripper\nschema_version: 1\nname: tiny\nkind: parallel_jaw\nunit: mm\n"
                    "max_opening: 4\nmin_opening: 0\nfinger: {length: 30, width: 10, thickness: 5}\n"
                    "palm: {width: 40, depth: 20, height: 30}\n")
    doc = stage.run(ds, poses, tmp_path / "g.json", _p(gripper=str(tiny), families="[instance,surface]"))
    for im in doc["images"]:
        assert im["grasps"] == []
        assert im["rejected"] and all(r["reason"] for r in im["rejected"])
    assert "too_wide" in {r["reason"] for im in doc["images"] for r in im["rejected"]}


def _copy(ds: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(ds, dst)
    return dst


def test_bad_input_exit_2_and_nothing_written(posed, tmp_path):
    ds0, poses0 = posed
    ds = _copy(ds0, tmp_path)
    (tmp_path / "out").mkdir()
    out = tmp_path / "out" / "grasps.json"

    def fails(field: str, words: str, poses=poses0, p=None, **kw):
        with pytest.raises(InputError) as e:
            stage.run(ds, poses, out, p or _p(), **kw)
        assert e.value.field == field and words in str(e.value), str(e.value)
        assert list((tmp_path / "out").iterdir()) == []

    # poses of an image the dataset does not have
    doc = json.loads(poses0.read_text())
    doc["images"][0]["image_id"] = 999
    bad = tmp_path / "bad_poses.json"
    bad.write_text(json.dumps(doc))
    fails("images[0].image_id", "999", poses=bad)
    # a gripper with a negative opening
    neg = tmp_path / "neg.yaml"
    neg.write_text("schema: binpick.gripper\nschema_version: 1\nname: neg\nkind: parallel_jaw\nunit: mm\n"
                   "max_opening: -85\nmin_opening: 0\nfinger: {length: 40, width: 20, thickness: 10}\n"
                   "palm: {width: 90, depth: 40, height: 60}\n")
    fails("max_opening", "", p=_p(gripper=str(neg)))
    # no depth
    coco = json.loads((ds / "coco.json").read_text())
    frame_path = ds / coco["images"][0]["frame_file"]
    fr = dataset_fmt.load_frame(frame_path)
    fr.depth_m[:] = 0
    dataset_fmt.save_frame(frame_path, fr)
    fails("depth_m", "no valid depth")
    frame_path.unlink()
    fails("images[0].frame_file", "depth")


def test_params_are_flat_and_checked():
    p = _p()
    assert p.check_safety_margin_m == 0.005 and p.instance_tau_mask == 0.91 and p.surface_num_samples == 500
    assert stage.group(p, "check_").pre_grasp_distance_m == 0.10
    with pytest.raises(InputError) as e:
        _p(families="[instance,nope]")
    assert e.value.field == "families"
    with pytest.raises(InputError) as e:
        _p(check_safety_margin_m=-1)
    assert e.value.field == "check_safety_margin_m"
    with pytest.raises(InputError) as e:
        _p(strategy="random")
    assert e.value.field == "strategy"


def test_cli(posed, tmp_path):
    ds, poses = posed
    r = binpick("rank-grasps", "--help")
    assert r.returncode == 0 and "valley" in r.stdout and "--gripper" in r.stdout
    r = binpick("rank-grasps", str(ds), str(poses), "-o", str(tmp_path / "g.json"), "--print-params")
    assert r.returncode == 0 and "check_safety_margin_m: 0.005" in r.stdout
    r = binpick("rank-grasps", str(ds), str(poses), "-o", str(tmp_path / "g.json"), "--families", "instance",
                "--gripper", "franka_hand", "-q")
    assert r.returncode == 0, r.stderr
    doc = grasps_fmt.load(tmp_path / "g.json")
    assert doc["families"] == ["instance"] and doc["gripper"]["name"] == "franka_hand"
    r = binpick("rank-grasps", str(ds), str(poses), "-o", str(tmp_path / "h.json"), "--gripper", "nope")
    assert r.returncode == 2 and "nope" in r.stderr and not (tmp_path / "h.json").exists()


def test_aligned_turns_each_frame_by_the_smallest_rotation():
    """_aligned (the cup conforming to its sealed patch) on a batch: the new z is the target
    direction, the rotation the smallest one (its axis normal to both z), the frame stays
    orthonormal, also at a half turn and with no turn at all."""
    from binpick_cli.geometry.rotations import random_rotation

    rng = np.random.default_rng(3)
    Ts = np.tile(np.eye(4), (6, 1, 1))
    for k in range(6):
        Ts[k, :3, :3] = random_rotation(rng)
    z = rng.normal(size=(6, 3))
    z[4] = -Ts[4, :3, 2]  # a half turn
    z[5] = 2.0 * Ts[5, :3, 2]  # already aligned (not unit)
    origins = rng.normal(size=(6, 3))
    out = stage._aligned(Ts, z, origins)
    for k in range(6):
        R0, R1 = Ts[k, :3, :3], out[k, :3, :3]
        np.testing.assert_allclose(R1.T @ R1, np.eye(3), atol=1e-12)
        assert np.linalg.det(R1) == pytest.approx(1.0)
        np.testing.assert_allclose(R1[:, 2], z[k] / np.linalg.norm(z[k]), atol=1e-12)
        np.testing.assert_array_equal(out[k, :3, 3], origins[k])
        if k < 4:  # the turn's axis is normal to both z axes: x and y turn by the same rotation
            Q = R1 @ R0.T
            axis = np.array([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])
            assert abs(axis @ R0[:, 2]) < 1e-9 and abs(axis @ R1[:, 2]) < 1e-9
    np.testing.assert_array_equal(out[5, :3, :3], Ts[5, :3, :3])


def test_align_clear_of_many_grasps_is_that_of_each_to_the_bit():
    from binpick_cli.formats import gripper as gripper_fmt
    from binpick_cli.geometry import rotations

    p = params_mod.resolve(stage.Params, None, [])
    scorer = stage._Scorer(gripper_fmt.load("robotiq_2f85"), p)
    rng = np.random.default_rng(3)
    Ts = np.stack([np.eye(4)] * 40)
    for T in Ts:
        T[:3, :3] = rotations.matrix_from_axis_angle(rng.normal(size=3), rng.uniform(0, np.pi))
    normals = rng.normal(size=(40, 3)) * rng.uniform(0.5, 2.0, size=(40, 1))
    clear = rng.uniform(0, 0.05, 40)
    clear[::7] = np.inf  # nothing near
    vertical = np.array([0.1, 0.2, 0.97])
    qa, qc = scorer.align_clear_many(Ts, normals, vertical, clear)
    one = [scorer.align_clear(T, n, vertical, float(c)) for T, n, c in zip(Ts, normals, clear)]
    assert qa == [d["Q_align"] for d in one] and qc == [d["Q_clear"] for d in one]
    assert 0 <= min(qa) < max(qa) <= 1 and len(set(qa)) > 30 and max(qc) == 1.0
