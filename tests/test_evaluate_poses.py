"""`binpick evaluate` on poses: a poses.json against a rendered dataset (ground truth as estimates,
known perturbations, box-IoU pairing, failures, symmetric flips), bop_toolkit's BOP'19 numbers on
real LM-O results, and the command (exit 2, nothing left behind)."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import object_model
from binpick_cli.formats import pose_metrics as pm_fmt
from binpick_cli.formats import poses as poses_fmt
from binpick_cli.stages import evaluate as ev
from binpick_cli.stages import evaluate_poses as ep

LMO = "lmo-bop-scene2"
MEGAPOSE = "cnos-fastsammegapose_lmo-test_16ab01bd-f020-4194-9750-d42fc7f875d2.csv"
GT_CSV = "gt-pbrreal-rgb-mmodel_lmo-test_lmo.csv"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two rendered 160 x 120 frames of 3-4 usb_packs (seed 0)."""
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("pose_eval") / "ds"
    render_dataset.run(out, render_dataset.Params(num_images=2, min_objects=3, max_objects=4, image_width_px=160,
                                                  image_height_px=120, camera_height_m=(0.45, 0.5), workers=1,
                                                  preview_images=0), seed=0)
    return out


def gt_poses(ds: Path, by: str = "ann_id") -> dict:
    """A poses.json of the ground truth: one instance per annotation, paired by ann_id (source gt)
    or carrying the annotation's box as a detection (source predictions)."""
    coco = dataset_fmt.load_coco(ds)
    images = []
    k = 0
    for im in coco["images"]:
        frame = dataset_fmt.load_frame(ds / im["frame_file"])
        insts = []
        for a in (a for a in coco["annotations"] if a["image_id"] == im["id"]):
            inst = {"category_id": a["category_id"], "object_name": a["object_name"], "score": 0.9 - 0.01 * len(insts),
                    "method": "register", "ok": True,
                    "T_cam_from_obj": frame.T_cam_from_obj[a["npz_row"]].tolist(), "quality": {}}
            if by == "ann_id":
                inst["ann_id"] = a["id"]
            else:
                inst["det_index"], inst["bbox"] = k, list(a["bbox"])
                k += 1
            insts.append(inst)
        images.append({"image_id": im["id"], "file_name": im["file_name"], "instances": insts})
    return {"schema": poses_fmt.SCHEMA, "schema_version": poses_fmt.SCHEMA_VERSION,
            "source": "gt" if by == "ann_id" else "predictions", "images": images}


def write(tmp: Path, doc: dict, name: str = "poses.json") -> Path:
    path = tmp / name
    path.write_text(json.dumps(doc))
    return path


def targets(doc: dict) -> int:
    return sum(len(im["instances"]) for im in doc["images"])


def test_ground_truth_as_estimates_is_perfect(dataset, tmp_path):
    poses = gt_poses(dataset)
    m = ev.run(dataset, write(tmp_path, poses), tmp_path / "pm.json", ep.PoseParams())
    assert pm_fmt.load(tmp_path / "pm.json") == m
    o = m["overall"]
    n = targets(poses)
    assert o["counts"] == {"targets": n, "estimates": n, "matched": n, "misses": 0, "false_positives": 0, "failed": 0,
                           "ignored": 0}
    for key in ("te_median_m", "te_mean_m", "add_mean_m", "adds_mean_m", "mssd_median_m", "mspd_median_px"):
        assert o[key] == pytest.approx(0.0, abs=1e-9), key
    for key in ("re_median_deg", "re_mean_deg", "normal_median_deg", "normal_mean_deg"):
        assert o[key] == pytest.approx(0.0, abs=1e-5), key
    for key in ("auc_add", "auc_adds", "auc"):
        assert o[key] == pytest.approx(1.0, abs=1e-12), key
    for key in ("within_diameter_fraction", "AR_MSSD", "AR_MSPD", "AR"):
        assert o[key] == 1.0, key
    assert [o["name"] for o in m["objects"]] == ["usb_pack"] and m["objects"][0]["symmetric"] is True
    assert m["objects"][0]["diameter_m"] == pytest.approx(np.sqrt(0.1 ** 2 + 0.06 ** 2 + 0.01 ** 2), abs=1e-9)
    assert [c["name"] for c in m["classes"]] == ["usb_pack_front", "usb_pack_back"]
    assert sum(c["counts"]["targets"] for c in m["classes"]) == n
    meta = json.loads((tmp_path / "pm.json.meta.json").read_text())
    assert meta["stage"] == "evaluate" and meta["params"]["auc_max_m"] == 0.1


def test_a_known_translation_shows_up(dataset, tmp_path):
    poses = gt_poses(dataset)
    n = targets(poses)
    d = 0.05
    T = np.asarray(poses["images"][0]["instances"][1]["T_cam_from_obj"])
    T[:3, 3] += T[:3, :3] @ [0, 0, d]  # 5 cm off the pack's plane (it is 1 cm thick), in its own frame
    poses["images"][0]["instances"][1]["T_cam_from_obj"] = T.tolist()
    m = ev.run(dataset, write(tmp_path, poses), tmp_path / "pm.json", ep.PoseParams())
    o = m["overall"]
    assert o["te_mean_m"] == pytest.approx(d / n, abs=1e-12)
    assert o["te_median_m"] == pytest.approx(0.0, abs=1e-12)
    assert o["add_mean_m"] == pytest.approx(d / n, abs=1e-12)  # ADD of a translation is its length
    assert o["re_mean_deg"] == pytest.approx(0.0, abs=1e-5)
    assert o["auc_add"] == pytest.approx(1 - (d / 0.1) / n, abs=1e-12)
    # every surface point is >= 4 cm from the true surface: ADD-S far past 10 % of the 0.117 m
    # diameter; MSSD 5 cm = 0.43 diameters: correct at the thresholds 0.45 and 0.5 only
    assert o["within_diameter_fraction"] == pytest.approx((n - 1) / n, abs=1e-12)
    assert o["AR_MSSD"] == pytest.approx((n - 1 + 0.2) / n, abs=1e-12)
    assert o["mssd_median_m"] == pytest.approx(0.0, abs=1e-9)
    assert o["counts"]["matched"] == n


def test_a_symmetric_flip_is_no_error_but_add(dataset, tmp_path):
    poses = gt_poses(dataset)
    n = targets(poses)
    sym = object_model.load(dataset / "objects" / "usb_pack").symmetries_discrete[0]  # half turn about z
    inst = poses["images"][1]["instances"][0]
    inst["T_cam_from_obj"] = (np.asarray(inst["T_cam_from_obj"]) @ sym).tolist()
    m = ev.run(dataset, write(tmp_path, poses), tmp_path / "pm.json", ep.PoseParams())
    o = m["overall"]
    assert o["re_mean_deg"] == pytest.approx(0.0, abs=1e-5)  # symmetric rotation error
    assert o["adds_mean_m"] == pytest.approx(0.0, abs=1e-9)  # the model points are symmetrised
    assert o["add_mean_m"] > 0.03 / n
    assert o["AR"] == 1.0 and o["auc"] == pytest.approx(1.0, abs=1e-9)  # symmetric part: ADD-S
    assert o["auc_add"] < 1.0


def test_detections_pair_by_box_iou_with_false_positives_and_failures(dataset, tmp_path):
    poses = gt_poses(dataset, by="bbox")
    n = targets(poses)
    im = poses["images"][0]
    extra = copy.deepcopy(im["instances"][0])
    extra.update(score=0.1, det_index=99, bbox=[0.0, 0.0, 3.0, 3.0])  # overlaps nothing
    failed = copy.deepcopy(im["instances"][1])
    failed.update(ok=False, failure="too_few_points", T_cam_from_obj=None)
    im["instances"][1] = failed
    im["instances"].append(extra)
    m = ev.run(dataset, write(tmp_path, poses), tmp_path / "pm.json", ep.PoseParams())
    o = m["overall"]
    assert o["counts"] == {"targets": n, "estimates": n + 1, "matched": n - 1, "misses": 1, "false_positives": 1,
                           "failed": 1, "ignored": 0}
    assert o["failures"] == {"too_few_points": 1}
    assert o["AR_MSSD"] == pytest.approx((n - 1) / n, abs=1e-12)
    assert o["te_median_m"] == pytest.approx(0.0, abs=1e-9)
    assert o["auc"] == pytest.approx((n - 1) / n, abs=1e-9)


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["images"][0].update(image_id=987654), "images[0].image_id"),
    (lambda d: d["images"][0]["instances"][0].update(object_name="widget"), "images[0].instances[0].object_name"),
    (lambda d: d["images"][0]["instances"][0].update(category_id=77), "images[0].instances[0].category_id"),
    (lambda d: d["images"][0]["instances"][0].update(ann_id=5), "images[0].instances[0].ann_id"),
    (lambda d: d["images"][0]["instances"][0].pop("ann_id"), "images[0].instances[0].bbox"),
])
def test_bad_poses_name_the_field(dataset, tmp_path, mutate, field):
    poses = gt_poses(dataset)
    mutate(poses)
    with pytest.raises(InputError) as exc:
        ev.run(dataset, write(tmp_path, poses), tmp_path / "pm.json", ep.PoseParams())
    assert exc.value.field == field and exc.value.file.endswith("poses.json")
    assert not (tmp_path / "pm.json").exists()


def test_dispatch_by_second_argument(dataset, tmp_path):
    assert ev.kind_of(write(tmp_path, gt_poses(dataset))) == "poses"
    assert ev.kind_of(tmp_path / "results.csv") == "bop"
    assert ev.kind_of(write(tmp_path, [{"image_id": 1}], "pred.json")) == "coco"
    assert ev.params_class(tmp_path / "poses.json") is ep.PoseParams
    assert ev.params_class(tmp_path / "pred.json") is ev.Params
    with pytest.raises(InputError):
        ev.run(dataset, tmp_path / "poses.json", tmp_path / "pm.json", ev.Params())


# -- real data: bop_toolkit's BOP'19 numbers -----------------------------------------------------------------
@pytest.mark.parametrize("csv, ar_mssd, ar_mspd", [
    (MEGAPOSE, 0.49411764705882344, 0.6067128027681661),  # bop_toolkit's eval_bop19_pose_test.py
    (GT_CSV, 1.0, 1.0),
])
def test_reproduces_bop_toolkit_on_lmo(shared_real, tmp_path, csv, ar_mssd, ar_mspd):
    root = shared_real / LMO
    m = ev.run(root, root / "results" / csv, tmp_path / "pm.json", ep.PoseParams(), plots=tmp_path / "plots")
    o = m["overall"]
    assert m["source"] == "bop_csv" and o["counts"]["targets"] == 1445  # test_targets_bop19.json
    assert o["AR_MSSD"] == pytest.approx(ar_mssd, abs=1e-3)
    assert o["AR_MSPD"] == pytest.approx(ar_mspd, abs=1e-3)
    assert [g["name"] for g in m["objects"]] == [f"obj_{i:06d}" for i in (1, 5, 6, 8, 9, 10, 11, 12)]
    assert [g["symmetric"] for g in m["objects"]] == [False] * 5 + [True, True, False]  # eggbox, glue
    assert (tmp_path / "plots" / "add_curve_obj_000010.png").is_file()
    if csv == GT_CSV:
        assert o["te_mean_m"] == pytest.approx(0.0, abs=1e-6) and o["auc"] == pytest.approx(1.0, abs=1e-4)
    print(f"{csv}: AR_MSSD {o['AR_MSSD']:.6f} AR_MSPD {o['AR_MSPD']:.6f} AUC {o['auc']:.4f}")


def test_bop_csv_row_with_wrong_columns(shared_real, tmp_path):
    root = shared_real / LMO
    lines = (root / "results" / GT_CSV).read_text().splitlines()
    lines[5] = ",".join(lines[5].split(",")[:5])
    bad = write(tmp_path, {}, "bad_lmo-test.csv")
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as exc:
        ev.run(root, bad, tmp_path / "pm.json", ep.PoseParams())
    assert exc.value.field == "line 6" and "7 columns" in str(exc.value)


# -- the command ----------------------------------------------------------------------------------------
def binpick(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True, timeout=180)


def test_cli_pose_run_with_plots(dataset, tmp_path):
    poses = write(tmp_path, gt_poses(dataset))
    out = tmp_path / "out" / "pm.json"
    out.parent.mkdir()
    res = binpick("evaluate", str(dataset), str(poses), "-o", str(out), "--plots", str(tmp_path / "out" / "plots"),
                  "--set", "auc_max_m=0.05")
    assert res.returncode == 0, res.stderr
    assert "AR_MSSD 1.000" in res.stderr
    assert pm_fmt.load(out)["params"]["auc_max_m"] == 0.05
    assert sorted(p.name for p in (tmp_path / "out" / "plots").iterdir()) == [
        "add_curve_all.png", "add_curve_usb_pack.png", "meta.json"]
    pp = binpick("evaluate", str(dataset), str(poses), "-o", str(out), "--print-params")
    assert pp.returncode == 0 and "mssd_thresholds" in pp.stdout and "max_dets" not in pp.stdout
    bad = binpick("evaluate", str(dataset), str(poses), "-o", str(out), "--set", "max_dets=10")
    assert bad.returncode == 2 and "max_dets" in bad.stderr


def test_cli_unknown_image_exit_2_nothing_left(dataset, tmp_path):
    doc = gt_poses(dataset)
    doc["images"][1]["image_id"] = 4242
    poses = write(tmp_path, doc)
    res = binpick("evaluate", str(dataset), str(poses), "-o", str(tmp_path / "pm.json"), "--plots", str(tmp_path / "plots"))
    assert res.returncode == 2
    assert "poses.json" in res.stderr and "images[1].image_id" in res.stderr and "4242" in res.stderr
    assert "Traceback" not in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.json"]


def test_cli_help_mentions_poses():
    res = binpick("evaluate", "--help")
    assert res.returncode == 0
    for word in ("binpick.poses", "AR_MSSD", "auc_max_m", "--plots"):
        assert word in res.stdout


def test_bop_model_without_vertices_and_bad_header(tmp_path):
    from binpick_cli.formats import bop

    ply = tmp_path / "obj_000001.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                   "end_header\n")
    with pytest.raises(InputError) as exc:
        bop.read_model_points(ply)
    assert exc.value.field == "vertex" and "no vertices" in str(exc.value)
    csv = tmp_path / "x_lmo-test.csv"
    csv.write_text("scene,im,obj,score,R,t,time\n")
    with pytest.raises(InputError) as exc:
        bop.read_results_csv(csv)
    assert exc.value.field == "line 1"
    csv.write_text("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n")  # no header: fine, mm become metres
    (row,) = bop.read_results_csv(csv)
    assert row["T_cam_from_obj"][2, 3] == pytest.approx(0.5) and row["obj_id"] == 1
