"""`binpick estimate-pose`: every method on ground truth and on predictions, the protective check, the
robot-frame values, bad input (exit 2, nothing written) and the command line."""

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
from binpick_cli.formats import object_model
from binpick_cli.formats import poses as poses_fmt
from binpick_cli.geometry import rotations
from binpick_cli.stages import estimate_pose as stage


def binpick(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True, timeout=300)


def _p(**kw):
    return params_mod.resolve(stage.Params, None, [f"{k}={v}" for k, v in kw.items()])


def _sym_errors(doc: dict, ds: Path) -> list[tuple[float, float]]:
    """(rotation deg, translation m) per solved instance against its annotation, best over the
    object's symmetries."""
    coco = json.loads((ds / "coco.json").read_text())
    anns = {a["id"]: a for a in coco["annotations"]}
    out = []
    for im in doc["images"]:
        for inst in im["instances"]:
            if not inst["ok"]:
                continue
            model = object_model.load(ds / "objects" / inst["object_name"])
            T = np.asarray(inst["T_cam_from_obj"])
            T_gt = np.asarray(anns[inst["ann_id"]]["T_cam_from_obj"])
            best = min((np.degrees(rotations.angle_between_rad(T[:3, :3], (T_gt @ S)[:3, :3])),
                        float(np.linalg.norm(T[:3, 3] - (T_gt @ S)[:3, 3])))
                       for S in np.concatenate([np.eye(4)[None], model.symmetries_discrete]))
            out.append(best)
    return out


@pytest.fixture(scope="module")
def soap_dataset(tmp_path_factory) -> Path:
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("pose_soap") / "ds"
    render_dataset.run(out, render_dataset.Params(objects=("soap",), num_images=1, min_objects=4, max_objects=5,
                                                  image_width_px=320, image_height_px=240,
                                                  camera_height_m=(0.45, 0.5), workers=1, preview_images=0), seed=2)
    return out


def test_planar_keypoints_on_ground_truth_is_exact(pose_usb_dataset, tmp_path):
    doc = stage.run(pose_usb_dataset, None, tmp_path / "poses.json", _p(depth="clean"))
    assert poses_fmt.load(tmp_path / "poses.json") == json.loads(json.dumps(doc))
    coco = json.loads((pose_usb_dataset / "coco.json").read_text())
    n_ann = sum(1 for a in coco["annotations"] if not a["iscrowd"])
    insts = [i for im in doc["images"] for i in im["instances"]]
    assert len(insts) == n_ann and doc["source"] == "gt" and all(i["ann_id"] is not None for i in insts)
    visible = {a["id"] for a in coco["annotations"] if a["visib_fract"] > 0.9 and a["num_keypoints"] >= 3}
    assert all(i["ok"] for i in insts if i["ann_id"] in visible)
    errs = _sym_errors(doc, pose_usb_dataset)
    assert len(errs) >= len(visible) and max(e[0] for e in errs) < 0.05 and max(e[1] for e in errs) < 1e-4
    assert all("T_cam_from_pickup" in i and "time_s" not in i for i in insts if i["ok"])
    # deterministic: a second run writes the same bytes; wall times only when asked for
    stage.run(pose_usb_dataset, None, tmp_path / "again.json", _p(depth="clean"))
    assert (tmp_path / "again.json").read_bytes() == (tmp_path / "poses.json").read_bytes()
    timed = stage.run(pose_usb_dataset, None, tmp_path / "timed.json", _p(depth="clean", record_timings=True))
    assert all(i["time_s"] >= 0 for im in timed["images"] for i in im["instances"])
    meta = json.loads((tmp_path / "poses.json.meta.json").read_text())
    assert meta["stage"] == "estimate-pose" and meta["params"]["method"] == "planar-keypoints"


@pytest.mark.parametrize("method, extra", [("pnp", {}), ("register", {}), ("register", {"register_init": "pnp"}),
                                           ("pca", {})])
def test_other_methods_run_on_ground_truth(soap_dataset, tmp_path, method, extra):
    doc = stage.run(soap_dataset, None, tmp_path / "poses.json", _p(method=method, depth="clean", **extra))
    insts = [i for im in doc["images"] for i in im["instances"]]
    assert insts and all(i["method"] == method for i in insts)
    assert all(i["ok"] or isinstance(i["failure"], str) for i in insts)
    if method in ("pnp", "register"):
        coco = json.loads((soap_dataset / "coco.json").read_text())
        good = {a["id"] for a in coco["annotations"] if a["visib_fract"] > 0.7}
        errs = dict(zip([i["ann_id"] for i in insts if i["ok"]], _sym_errors(doc, soap_dataset)))
        assert good and good <= set(errs), (good, errs)
        # exact for keypoints; registration of a top view (one or two faces seen) leaves the slide
        # along a face fixed only by the silhouette: test_pose_register checks exactness on 3-face views
        deg, m = (0.05, 1e-4) if method == "pnp" else (0.5, 0.002)
        assert all(errs[a][0] < deg and errs[a][1] < m for a in good), errs


def _predictions_from_gt(ds: Path, score: float = 0.9) -> list[dict]:
    coco = json.loads((ds / "coco.json").read_text())
    out = []
    for a in coco["annotations"]:
        if a["iscrowd"]:
            continue
        kp = np.asarray(a["keypoints"], float).reshape(-1, 3)
        kp[:, 2] = np.where(kp[:, 2] > 0, 0.95, 0.01)
        out.append({"image_id": a["image_id"], "category_id": a["category_id"], "score": score,
                    "bbox": a["bbox"], "segmentation": a["segmentation"], "keypoints": kp.ravel().tolist()})
    return out


def test_predictions_cgp_and_robot_values(pose_usb_dataset, tmp_path):
    preds = _predictions_from_gt(pose_usb_dataset)
    preds.append(dict(preds[0], score=0.2))  # below min_score: skipped
    (tmp_path / "pred.json").write_text(json.dumps(preds))
    T_base_from_cam = np.array([[1.0, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, 0.8], [0, 0, 0, 1]])
    (tmp_path / "he.json").write_text(json.dumps({"schema": "binpick.handeye", "schema_version": 1,
                                                  "setup": "eye_to_hand", "T_base_from_cam": T_base_from_cam.tolist()}))
    doc = stage.run(pose_usb_dataset, tmp_path / "pred.json", tmp_path / "poses.json", _p(depth="clean", cgp=True),
                    handeye=tmp_path / "he.json")
    insts = [i for im in doc["images"] for i in im["instances"]]
    assert doc["source"] == "predictions" and len(insts) == len(preds) - 1
    assert [i["det_index"] for i in insts] == list(range(len(preds) - 1))
    assert all(i["bbox"] == preds[i["det_index"]]["bbox"] for i in insts)
    for i in insts:
        if not i["ok"]:
            continue
        assert i["cgp"]["verdict"] == "keep" and i["cgp"]["D0_m"] < 0.01 and i["redetect"] is False
        T = np.asarray(i["T_cam_from_obj"])
        assert np.allclose(i["T_base_from_obj"], T_base_from_cam @ T)
        pick = T_base_from_cam @ np.asarray(i["T_cam_from_pickup"])
        assert i["robot"]["frame"] == "pickup" and np.allclose(i["robot"]["translation_m"], pick[:3, 3])
        assert np.allclose(rotations.matrix_from_quat_xyzw(i["robot"]["quat_xyzw"]), pick[:3, :3])
    assert all(np.allclose(im["T_base_from_cam"], T_base_from_cam) for im in doc["images"])


def test_cgp_replaces_and_rejects_shifted_poses(pose_usb_dataset):
    """A method whose translation is 2 cm off is corrected, 5 cm off is rejected (paper 001 Alg. 1)."""
    coco = json.loads((pose_usb_dataset / "coco.json").read_text())
    im = coco["images"][0]
    frame = dataset_fmt.load_frame(pose_usb_dataset / im["frame_file"])
    a = next(a for a in coco["annotations"] if a["image_id"] == im["id"] and a["num_keypoints"] == 4)
    models, cat_class = stage.models_of(coco, pose_usb_dataset, pose_usb_dataset / "coco.json")
    p = _p(depth="clean", cgp=True)
    per_image = {im["id"]: [(a, "gt", coco["annotations"].index(a))]}
    fr = next(stage.frame_inputs({**coco, "images": [im]}, pose_usb_dataset, pose_usb_dataset / "coco.json", p,
                            per_image, models, cat_class, None))
    T_gt = np.asarray(a["T_cam_from_obj"])
    for shift, verdict in ((0.02, "replace"), (0.05, "reject")):
        est = stage.planar.estimate(fr.view, fr.instances[0].obs, models["usb_pack"], stage.group(p, "planar_"))
        est.T_cam_from_obj[:3, 3] += [shift, 0, 0]
        res = stage.cgp.check(fr.view, fr.instances[0].obs, models["usb_pack"], est.T_cam_from_obj,
                              stage.group(p, "cgp_"))
        assert res.verdict == verdict, (shift, res.D0_m)
        if verdict == "replace":
            assert np.linalg.norm(res.T_cam_from_obj_corrected[:3, 3] - T_gt[:3, 3]) < 0.005
    assert frame.K.shape == (3, 3)


# -- bad input ------------------------------------------------------------------------------------------
def _copy(ds: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(ds, dst)
    return dst


def test_bad_input_exit_2_and_nothing_written(pose_usb_dataset, tmp_path):
    ds = _copy(pose_usb_dataset, tmp_path)
    coco = json.loads((ds / "coco.json").read_text())
    out = tmp_path / "out" / "poses.json"
    (tmp_path / "out").mkdir()

    def fails(field: str, words: str, predictions=None, p=None, **kw):
        with pytest.raises(InputError) as e:
            stage.run(ds, predictions, out, p or _p(), **kw)
        assert e.value.field == field and words in str(e.value), str(e.value)
        assert list((tmp_path / "out").iterdir()) == []

    # predictions for an image the dataset does not have
    preds = _predictions_from_gt(ds)
    preds[1]["image_id"] = 999
    (tmp_path / "pred.json").write_text(json.dumps(preds))
    fails("[1].image_id", "999", predictions=tmp_path / "pred.json")
    # an empty mask (or record it as a failure with empty_mask=fail)
    bad = json.loads(json.dumps(coco))
    from pycocotools import mask as mask_utils

    im = coco["images"][0]
    empty = mask_utils.encode(np.zeros((im["height"], im["width"]), np.uint8, order="F"))
    j = next(k for k, a in enumerate(bad["annotations"]) if not a["iscrowd"] and a["image_id"] == im["id"])
    bad["annotations"][j]["segmentation"] = {"size": empty["size"], "counts": empty["counts"].decode()}
    (ds / "coco.json").write_text(json.dumps(bad))
    fails(f"annotations[{j}].segmentation", "empty mask")
    doc = stage.run(ds, None, out, _p(empty_mask="fail"))
    failed = [i for im in doc["images"] for i in im["instances"] if i["ann_id"] == bad["annotations"][j]["id"]]
    assert failed[0]["ok"] is False and failed[0]["failure"] == "empty_mask" and failed[0]["T_cam_from_obj"] is None
    out.unlink()
    out.with_name("poses.json.meta.json").unlink()
    (ds / "coco.json").write_text(json.dumps(coco))
    # no depth in the frame
    frame_path = ds / coco["images"][0]["frame_file"]
    fr = dataset_fmt.load_frame(frame_path)
    fr.depth_m[:] = 0
    dataset_fmt.save_frame(frame_path, fr)
    fails("depth_m", "no valid depth")
    # ... which pnp does not need, but pnp still needs the intrinsics
    (ds / "frames" / frame_path.name).unlink()
    no_k = json.loads(json.dumps(coco))
    no_k["images"][0].pop("K", None)
    (ds / "coco.json").write_text(json.dumps(no_k))
    fails("images[0].K", "intrinsics", p=_p(method="pnp"))
    fails("images[0].frame_file", "depth")
    # eye-in-hand without the robot's flange pose
    (ds / "coco.json").write_text(json.dumps(coco))
    shutil.copy(pose_usb_dataset / coco["images"][0]["frame_file"], frame_path)
    (tmp_path / "he.json").write_text(json.dumps({"schema": "binpick.handeye", "schema_version": 1,
                                                  "setup": "eye_in_hand", "T_flange_from_cam": np.eye(4).tolist()}))
    fails("--robot-poses", "T_base_from_flange", handeye=tmp_path / "he.json")


def test_a_mesh_without_vertices_is_bad_input(pose_usb_dataset, tmp_path):
    ds = _copy(pose_usb_dataset, tmp_path)
    (ds / "objects" / "usb_pack" / "mesh.obj").write_text("# no vertices\n")
    with pytest.raises(InputError) as e:
        stage.run(ds, None, tmp_path / "poses.json", _p())
    assert e.value.field == "mesh" and "mesh.obj" in str(e.value)
    assert not (tmp_path / "poses.json").exists()


def test_params_are_flat_and_checked():
    p = _p(method="pnp", pnp_ransac="true", cgp_d1_m=0.02)
    assert stage.group(p, "pnp_").ransac is True and stage.group(p, "cgp_").d1_m == 0.02
    for sets, field in ((["method=magic"], "method"), (["register_init=register"], "register_init"),
                        (["planar_frame=corners"], "planar_frame"), (["cgp_d1_m=0.05"], "cgp_d1_m, cgp_d2_m")):
        with pytest.raises(InputError) as e:
            params_mod.resolve(stage.Params, None, sets)
        assert f"{field}: " in str(e.value), (sets, str(e.value))


# -- the command ----------------------------------------------------------------------------------------
def test_cli_help_and_print_params():
    res = binpick("estimate-pose", "--help")
    assert res.returncode == 0
    for word in ("--use-gt", "--method", "--cgp", "--handeye", "--robot-poses", "planar-keypoints", "register_init"):
        assert word in res.stdout, word
    res = binpick("estimate-pose", "x", "--use-gt", "-o", "y", "--print-params")
    assert res.returncode == 0 and "pnp_solver:" in res.stdout and "cgp_d2_m: 0.03" in res.stdout


def test_cli_run_and_usage_errors(pose_usb_dataset, tmp_path):
    out = tmp_path / "poses.json"
    res = binpick("estimate-pose", str(pose_usb_dataset), "--use-gt", "-o", str(out), "--set", "depth=clean")
    assert res.returncode == 0, res.stderr
    assert "instances solved" in res.stderr and poses_fmt.load(out)["method"] == "planar-keypoints"
    res = binpick("estimate-pose", str(pose_usb_dataset), "-o", str(tmp_path / "x.json"))
    assert res.returncode == 2 and "--use-gt" in res.stderr and "Traceback" not in res.stderr
    res = binpick("estimate-pose", str(pose_usb_dataset), "--use-gt", "-o", str(tmp_path / "x.json"),
                  "--method", "guess")
    assert res.returncode == 2 and "method" in res.stderr
    assert not (tmp_path / "x.json").exists()


def test_predictions_that_do_not_fit_the_dataset_exit_2(pose_usb_dataset, tmp_path):
    """A mask of another image size, another keypoint count, bad distortion: exit 2 naming the field."""
    from pycocotools import mask as mask_utils

    preds = _predictions_from_gt(pose_usb_dataset)
    cases = []
    small = mask_utils.encode(np.ones((10, 12), np.uint8, order="F"))
    cases.append(([dict(preds[0], segmentation={"size": [10, 12], "counts": small["counts"].decode()})],
                  "[0].segmentation", "size"))
    cases.append(([dict(preds[0], keypoints=preds[0]["keypoints"][:9])], "[0].keypoints", "4 keypoints"))
    for i, (bad, field, words) in enumerate(cases):
        path = tmp_path / f"p{i}.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(InputError) as e:
            stage.run(pose_usb_dataset, path, tmp_path / "poses.json", _p())
        assert e.value.field == field and words in str(e.value) and e.value.file == str(path), str(e.value)
    ds = _copy(pose_usb_dataset, tmp_path)
    coco = json.loads((ds / "coco.json").read_text())
    coco["images"][0]["dist"] = [0.1, "x"]
    (ds / "coco.json").write_text(json.dumps(coco))
    with pytest.raises(InputError) as e:
        stage.run(ds, None, tmp_path / "poses.json", _p())
    assert e.value.field == "images[0].dist"
    assert not (tmp_path / "poses.json").exists()
