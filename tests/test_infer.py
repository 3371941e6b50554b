"""`binpick infer` with a tiny untrained network (scale n, 64 px input): COCO results that
pycocotools loads against a matching ground truth, the ONNX path agreeing with PyTorch, the CLI
(help, real runs on a folder and on a dataset folder, overlays), exit 2 on bad inputs and nothing
left behind after a failure.

The untrained net gets data-dependent BatchNorm statistics (one train-mode pass over random
images), so its outputs vary over anchors like a real model's and thresholds / NMS have work to do."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from binpick_cli.errors import InputError
from binpick_cli.formats import checkpoint as checkpoint_fmt
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import predictions as predictions_fmt
from binpick_cli.models.config import NetConfig
from binpick_cli.models.net import MultiTaskNet
from binpick_cli.stages import infer

SIZE = 64
CONF = 0.001  # the evaluation threshold: an untrained net still gives detections
CATEGORIES = [
    {"id": 3, "name": "pack_front", "supercategory": "pack", "keypoints": ["a", "b", "c", "d"],
     "skeleton": [[1, 2], [2, 3]]},
    {"id": 7, "name": "pack_back", "supercategory": "pack", "keypoints": ["a", "b", "c"], "skeleton": []},
]


def _net(cfg: NetConfig, seed: int = 0) -> MultiTaskNet:
    torch.manual_seed(seed)
    net = MultiTaskNet(cfg)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = None  # cumulative average: one pass sets the statistics
            m.reset_running_stats()
    with torch.no_grad():
        net.train()(torch.rand(4, cfg.in_channels, SIZE, SIZE))
    return net.eval()


def make_checkpoint(path: Path, tasks=("det", "seg", "kpt"), seed: int = 0) -> Path:
    cfg = NetConfig(num_classes=2, num_keypoints=4, tasks=tasks)
    cats = [dict(c) for c in CATEGORIES]
    if "kpt" not in tasks:
        cats = [{k: v for k, v in c.items() if k not in ("keypoints", "skeleton")} for c in cats]
        cfg = NetConfig(num_classes=2, num_keypoints=0, tasks=tasks)
    k = cfg.num_keypoints
    ckpt = checkpoint_fmt.Checkpoint(cfg, _net(cfg, seed).state_dict(), cats, SIZE,
                                     [[list(range(k))], [list(range(k))]])
    checkpoint_fmt.save(path, ckpt)
    return path


def write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def images(n: int = 2, hw=(60, 100), seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = np.full(hw + (3,), 90, np.uint8)
        for _ in range(6):  # a few bright rectangles on a grey floor
            y, x = rng.integers(0, hw[0] - 10), rng.integers(0, hw[1] - 10)
            img[y:y + rng.integers(6, 20), x:x + rng.integers(6, 30)] = rng.integers(120, 255, 3)
        out.append(img)
    return out


def make_dataset(folder: Path, ids=(5, 9)) -> Path:
    """A dataset folder: coco.json (one box / mask / keypoint annotation per image) + rgb PNGs."""
    from pycocotools import mask as mask_utils

    coco = dataset_fmt.empty_coco([dict(c) for c in CATEGORIES])
    for image_id, img in zip(ids, images(len(ids))):
        name = f"rgb/{image_id:06d}.png"
        write_png(folder / name, img)
        h, w = img.shape[:2]
        coco["images"].append({"id": image_id, "file_name": name, "width": w, "height": h})
        m = np.zeros((h, w), np.uint8, order="F")
        m[10:30, 20:50] = 1
        rle = mask_utils.encode(m)
        coco["annotations"].append({
            "id": image_id * 1000 + 1, "image_id": image_id, "category_id": 3, "bbox": [20.0, 10.0, 30.0, 20.0],
            "area": 600.0, "iscrowd": 0, "segmentation": {"size": [h, w], "counts": rle["counts"].decode()},
            "keypoints": [21.5, 11.5, 2, 48.5, 11.5, 2, 48.5, 28.5, 1, 21.5, 28.5, 2], "num_keypoints": 4})
    dataset_fmt.save_coco(folder / "coco.json", coco)
    return folder


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("infer")
    ckpt = make_checkpoint(root / "model.pt")
    folder = root / "imgs"
    for i, img in enumerate(images(2)):
        write_png(folder / f"img_{i}.png", img)
    return {"root": root, "ckpt": ckpt, "folder": folder, "dataset": make_dataset(root / "ds")}


def cli(*args: str) -> tuple[int, str, str]:
    """In-process `binpick ...` (torch is imported once): exit code, stdout and stderr text."""
    import contextlib
    import io

    from binpick_cli.cli import console
    from binpick_cli.cli.app import main

    out, err = io.StringIO(), io.StringIO()
    # rich's Console.file reads sys.stderr when none was set; restore "none set" (None), not the
    # stream of the moment, or later tests' messages go to this test's long-gone capture
    old = console.console._file
    console.console.file = err
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(list(args))
            except SystemExit as e:
                rc = e.code
    finally:
        console.console.file = old
        console.set_verbosity(0, False)
    return int(rc or 0), out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def onnx_model(work) -> Path:
    """Exported once through the CLI (`--export onnx`)."""
    out = work["root"] / "model.onnx"
    rc, _, err = cli("infer", str(work["ckpt"]), "--export", "onnx", "-o", str(out), "-q")
    assert rc == 0, err
    return out


# ---------------------------------------------------------------------------------------------
# stage


def test_params_defaults_and_checks():
    p = infer.Params()
    assert (p.conf_threshold, p.iou_threshold, p.max_det, p.batch_size, p.input_size, p.export) == \
        (0.25, 0.7, 300, 1, 0, "")
    assert p.onnx_exporter == "auto"
    for bad in ({"conf_threshold": 1.5}, {"iou_threshold": 0.0}, {"max_det": 0}, {"batch_size": 0},
                {"input_size": 100}, {"export": "tflite"}, {"onnx_exporter": "tf"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            infer.Params(**bad)


def test_dataset_predictions_load_with_pycocotools(work, tmp_path):
    from pycocotools.coco import COCO

    out = tmp_path / "preds.json"
    seen = []
    report = infer.run(work["ckpt"], work["dataset"], out, infer.Params(conf_threshold=CONF), on_image=seen.append)
    results = predictions_fmt.load(out)
    assert report.num_images == 2 and report.num_detections == len(results) > 0
    assert {r["image_id"] for r in results} <= {5, 9} and [s["image_id"] for s in seen] == [5, 9]
    assert {r["category_id"] for r in results} <= {3, 7}
    for r in results:
        assert r["segmentation"]["size"] == [60, 100]
        assert len(r["keypoints"]) == 3 * (4 if r["category_id"] == 3 else 3)  # extra slot dropped
        x, y, w, h = r["bbox"]
        assert 0 <= x and 0 <= y and x + w <= 100 + 1e-6 and y + h <= 60 + 1e-6
    gt = COCO(str(work["dataset"] / "coco.json"))
    dt = gt.loadRes(results)
    assert len(dt.getAnnIds()) == len(results)
    meta = predictions_fmt.load_meta(out)
    assert meta["predictions_schema"] == "binpick.predictions" and meta["stage"] == "infer"
    assert [(im["id"], im["file_name"], im["width"], im["height"]) for im in meta["images"]] == \
        [(5, "rgb/000005.png", 100, 60), (9, "rgb/000009.png", 100, 60)]
    assert meta["categories"] == CATEGORIES and meta["warnings"] == []
    assert set(meta["timing_ms"]["summary"]) == {"read", "pre", "forward", "post", "encode", "total"}
    assert len(meta["timing_ms"]["per_image"]) == 2
    assert meta["params"]["conf_threshold"] == CONF


@pytest.mark.parametrize("r0, c0, shape, fill", [
    (1, 2, (5, 6), "random"), (0, 0, (7, 9), "random"), (0, 0, (7, 9), "ones"), (2, 3, (5, 6), "ones"),
    (4, 8, (3, 1), "zeros"), (2, 2, (0, 3), "zeros"), (0, 5, (7, 4), "random"), (6, 0, (1, 9), "ones"),
    (0, 2, (7, 3), "ones"), (3, 0, (2, 9), "random")])
def test_rle_from_crop_equals_pycocotools(r0, c0, shape, fill):
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(r0 * 10 + c0)
    crop = {"random": rng.random(shape) > 0.5, "ones": np.ones(shape, bool), "zeros": np.zeros(shape, bool)}[fill]
    full = np.zeros((7, 9), np.uint8, order="F")
    full[r0:r0 + shape[0], c0:c0 + shape[1]] = crop
    want = mask_utils.encode(full)
    got = infer.rle_from_crop(crop, r0, c0, (7, 9))
    assert got == {"size": [7, 9], "counts": want["counts"].decode()}


def test_masks_agree_with_detections(work):
    model = infer.load_model(work["ckpt"])
    img = images(1)[0]
    (det,), (t,) = infer.compute(model, [img], infer.Params(conf_threshold=CONF))
    assert set(t) == {"pre", "forward", "post"} and len(det) > 0
    masks = det.masks()
    assert masks.shape == (len(det), 60, 100)
    for i in range(len(det)):  # every mask pixel lies inside its box
        ys, xs = np.nonzero(masks[i])
        if len(xs):
            x1, y1, x2, y2 = det.boxes_xyxy[i]
            assert xs.min() + 0.5 >= x1 and xs.max() + 0.5 <= x2 and ys.min() + 0.5 >= y1 and ys.max() + 0.5 <= y2
    assert np.all(np.diff(det.scores) <= 0) and np.all(det.scores > CONF)


def test_batching_and_determinism(work, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    infer.run(work["ckpt"], work["folder"], a, infer.Params(conf_threshold=CONF))
    infer.run(work["ckpt"], work["folder"], b, infer.Params(conf_threshold=CONF, batch_size=2))
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert len(ra) == len(rb) and [r["category_id"] for r in ra] == [r["category_id"] for r in rb]
    np.testing.assert_allclose([r["bbox"] for r in ra], [r["bbox"] for r in rb], rtol=1e-4, atol=1e-2)
    infer.run(work["ckpt"], work["folder"], b, infer.Params(conf_threshold=CONF))
    assert a.read_bytes() == b.read_bytes()


def test_cpu_forward_folded_and_channels_last_gives_the_built_nets_outputs(work, monkeypatch, tmp_path):
    from binpick_cli.models.net import ExportModule, for_inference, memory_format_for
    from binpick_cli.models.preprocess import letterbox, to_tensor_layout

    import binpick_cli.models.net as net_mod

    assert memory_format_for("cpu") is torch.channels_last
    assert memory_format_for("cuda") is torch.contiguous_format
    folded = []

    def spy(net, device="cpu"):
        out = for_inference(net, device)
        folded.append(not any(isinstance(m, nn.BatchNorm2d) for m in out.modules()))
        return out

    monkeypatch.setattr(net_mod, "for_inference", spy)
    model = infer.load_model(work["ckpt"])
    assert folded == [True]  # infer runs the folded net
    net = ExportModule(checkpoint_fmt.build_model(checkpoint_fmt.load(work["ckpt"]), work["ckpt"])).eval()
    batch = np.stack([to_tensor_layout(letterbox(img, model.input_size)[0]) for img in images(2)])
    with torch.inference_mode():
        ref_pred, ref_proto = (t.numpy() for t in net(torch.from_numpy(batch)))
    pred, proto = model.forward(batch)
    assert proto.flags["C_CONTIGUOUS"] and pred.shape == ref_pred.shape and proto.shape == ref_proto.shape
    # raw outputs to float rounding, relative to each output's scale: through a random net the
    # folded arithmetic moves single elements by up to ~0.3 % (seen on one CPU), never the whole
    assert np.max(np.abs(pred - ref_pred)) / np.max(np.abs(ref_pred)) < 1e-3
    assert np.max(np.abs(proto - ref_proto)) / np.max(np.abs(ref_proto)) < 1e-3
    # and what a user sees: the same detections as the built (unfolded, contiguous) net, judged
    # as the ONNX parity judges them
    ours, built = tmp_path / "folded.json", tmp_path / "built.json"
    infer.run(work["ckpt"], work["dataset"], ours, infer.Params(conf_threshold=CONF))
    monkeypatch.setattr(net_mod, "for_inference", lambda net, device="cpu": net.eval().to(device))
    infer.run(work["ckpt"], work["dataset"], built, infer.Params(conf_threshold=CONF))
    assert folded == [True, True]
    ra, rb = predictions_fmt.load(ours), predictions_fmt.load(built)
    assert len(ra) == len(rb) > 0
    assert _match(ra, rb) < 1e-3 and _match(rb, ra) < 1e-3
    np.testing.assert_allclose(sorted(r["score"] for r in ra), sorted(r["score"] for r in rb), atol=1e-4)


@pytest.mark.parametrize("tasks", [("det", "seg"), ("det", "kpt")])
def test_single_task_models(tmp_path, tasks):
    ckpt = make_checkpoint(tmp_path / "m.pt", tasks)
    write_png(tmp_path / "x.png", images(1)[0])
    infer.run(ckpt, tmp_path / "x.png", tmp_path / "p.json", infer.Params(conf_threshold=CONF))
    results = predictions_fmt.load(tmp_path / "p.json")
    assert results and all(("segmentation" in r) == ("seg" in tasks) for r in results)
    assert all(("keypoints" in r) == ("kpt" in tasks) for r in results)


def test_input_size_override(work, tmp_path):
    out = tmp_path / "p.json"
    infer.run(work["ckpt"], work["folder"], out, infer.Params(conf_threshold=CONF, input_size=96))
    assert predictions_fmt.load_meta(out)["model"]["input_size"] == 96


def _match(ra: list[dict], rb: list[dict]) -> float:
    """Largest relative box difference between two result lists, each result paired with the
    same-image, same-class result of the nearest box (a near-tie may swap ranks, not boxes).
    Relative to the coordinate or the box's size, whichever is larger: a box edge 2.65 px from the
    image border that moved 0.003 px between runtimes is 1e-3 of its coordinate but 3e-5 of its
    100 px box (seen on one CPU)."""
    worst = 0.0
    for r in ra:
        cand = [s for s in rb if s["image_id"] == r["image_id"] and s["category_id"] == r["category_id"]]
        assert cand, r
        a = np.array(r["bbox"])
        scale = np.maximum(np.abs(a), max(a[2], a[3], 1.0))
        rel = [np.max(np.abs(a - np.array(s["bbox"])) / scale) for s in cand]
        worst = max(worst, min(rel))
    return worst


def test_onnx_parity(work, onnx_model, tmp_path):
    import onnx

    meta = json.loads({p.key: p.value for p in onnx.load(str(onnx_model)).metadata_props}["binpick"])
    assert meta["categories"] == CATEGORIES and meta["input_size"] == SIZE and meta["config"]["num_classes"] == 2
    assert onnx.load(str(onnx_model)).opset_import[0].version >= 17
    side = json.loads(predictions_fmt.meta_path(onnx_model).read_text())
    assert side["onnx"]["check_max_abs_diff"]["pred_rel"] < 1e-4 and side["onnx"]["exporter"].startswith("torchscript")
    assert side["onnx"]["opset"] == 17
    pt, ox = tmp_path / "pt.json", tmp_path / "onnx.json"
    p = infer.Params(conf_threshold=CONF)
    infer.run(work["ckpt"], work["dataset"], pt, p)
    report = infer.run(onnx_model, work["dataset"], ox, infer.Params(conf_threshold=CONF, batch_size=2))
    assert report.model_kind == "onnx"
    rp, ro = predictions_fmt.load(pt), predictions_fmt.load(ox)
    assert len(rp) == len(ro) > 0
    for image_id in (5, 9):
        assert sorted(r["category_id"] for r in rp if r["image_id"] == image_id) == \
            sorted(r["category_id"] for r in ro if r["image_id"] == image_id)
    assert _match(rp, ro) < 1e-3 and _match(ro, rp) < 1e-3
    np.testing.assert_allclose(sorted(r["score"] for r in rp), sorted(r["score"] for r in ro), atol=1e-4)


def test_onnx_dynamo_route(work, tmp_path):
    """The torch.export-based exporter, which `auto` falls back to once the TorchScript one is gone."""
    path = infer.run(work["ckpt"], None, tmp_path / "d.onnx", infer.Params(export="onnx", onnx_exporter="dynamo"))
    side = json.loads(predictions_fmt.meta_path(path).read_text())["onnx"]
    assert side["exporter"].startswith("dynamo") and side["opset"] == 18
    assert side["check_max_abs_diff"]["pred_rel"] < 1e-4
    p = infer.Params(conf_threshold=CONF)
    infer.run(work["ckpt"], work["dataset"], tmp_path / "pt.json", p)
    infer.run(path, work["dataset"], tmp_path / "onnx.json", p)
    rp, ro = predictions_fmt.load(tmp_path / "pt.json"), predictions_fmt.load(tmp_path / "onnx.json")
    assert len(rp) == len(ro) > 0 and _match(rp, ro) < 1e-3 and _match(ro, rp) < 1e-3


def test_onnx_without_our_metadata_is_input_error(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 64, 64])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 64, 64])])
    path = tmp_path / "plain.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    with pytest.raises(InputError, match="metadata"):
        infer.load_model(path)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match="cannot load as an ONNX model"):
        infer.load_model(tmp_path / "junk.onnx")


# ---------------------------------------------------------------------------------------------
# command line


def test_help():
    res = subprocess.run([sys.executable, "-m", "binpick_cli", "infer", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0
    for word in ("--out", "--conf", "--iou", "--max-det", "--batch-size", "--overlays", "--export", "--params",
                 "--set", "--print-params", "--seed", "--device"):
        assert word in res.stdout


def test_cli_folder_run_with_overlays(work, tmp_path):
    out, ov = tmp_path / "preds.json", tmp_path / "ov"
    res = subprocess.run([sys.executable, "-m", "binpick_cli", "infer", str(work["ckpt"]), str(work["folder"]),
                          "-o", str(out), "--conf", str(CONF), "--overlays", str(ov), "--max-det", "5"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout == ""  # data goes to files
    assert "forward" in res.stderr and "p90" in res.stderr  # the timing table
    results = predictions_fmt.load(out, num_keypoints=None)
    assert {r["image_id"] for r in results} <= {0, 1}
    assert max(sum(r["image_id"] == i for r in results) for i in (0, 1)) <= 5
    meta = predictions_fmt.load_meta(out)
    assert [im["file_name"] for im in meta["images"]] == ["img_0.png", "img_1.png"]
    assert sorted(p.name for p in ov.iterdir()) == ["000000.png", "000001.png", "meta.json"]
    assert cv2.imread(str(ov / "000000.png")).shape == (60, 100, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ov", "preds.json", "preds.json.meta.json"]


def test_cli_dataset_run_and_onnx_model(work, onnx_model, tmp_path):
    out = tmp_path / "preds.json"
    rc, stdout, err = cli("infer", str(onnx_model), str(work["dataset"]), "-o", str(out), "--conf", str(CONF), "-q")
    assert rc == 0 and stdout == "" and err == "", err
    assert {r["image_id"] for r in predictions_fmt.load(out)} <= {5, 9}
    rc, stdout, err = cli("infer", str(work["ckpt"]), str(work["dataset"]), "-o", str(tmp_path / "x.json"),
                          "--print-params", "--iou", "0.5")
    assert rc == 0 and "iou_threshold: 0.5" in stdout and not (tmp_path / "x.json").exists()


def _corrupt_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "bad_imgs"
    write_png(folder / "a.png", images(1)[0])
    (folder / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)  # PNG signature, no image
    return folder


@pytest.mark.parametrize("case, expect", [
    ("corrupt_png", ["b.png", "decoded"]),
    ("empty_folder", ["no images"]),
    ("missing_input", ["nope", "no such"]),
    ("random_checkpoint", ["model.pt", "cannot load as a checkpoint"]),
    ("mismatched_state_dict", ["model.pt", "state_dict", "do not fit"]),
    ("bad_param", ["conf_threshold"]),
    ("onnx_size", ["input_size", "64"]),
    ("export_with_input", ["takes no INPUT"]),
    ("export_bad_suffix", ["x.json", ".onnx"]),
])
def test_cli_bad_input_exit_2_and_nothing_left(work, onnx_model, tmp_path, case, expect):
    ckpt, inp = str(work["ckpt"]), str(work["folder"])
    extra: list[str] = ["--overlays", str(tmp_path / "ov")]
    out = tmp_path / "preds.json"
    if case == "corrupt_png":
        inp = str(_corrupt_folder(tmp_path))
    elif case == "empty_folder":
        (tmp_path / "empty").mkdir()
        inp = str(tmp_path / "empty")
    elif case == "missing_input":
        inp = str(tmp_path / "nope")
    elif case == "random_checkpoint":
        (tmp_path / "model.pt").write_bytes(np.random.default_rng(0).bytes(5000))
        ckpt = str(tmp_path / "model.pt")
    elif case == "mismatched_state_dict":
        good = checkpoint_fmt.load(work["ckpt"])
        other = MultiTaskNet(NetConfig(num_classes=5, num_keypoints=4)).state_dict()
        checkpoint_fmt.save(tmp_path / "model.pt", checkpoint_fmt.Checkpoint(
            good.config, other, good.categories, good.input_size, good.kpt_perms))
        ckpt = str(tmp_path / "model.pt")
    elif case == "bad_param":
        extra += ["--conf", "2"]
    elif case == "onnx_size":
        ckpt, extra = str(onnx_model), extra + ["--imgsz", "96"]
    elif case == "export_with_input":
        extra = ["--export", "onnx"]
        out = tmp_path / "x.onnx"
    elif case == "export_bad_suffix":
        inp, extra, out = None, ["--export", "onnx"], tmp_path / "x.json"
    before = sorted(p.name for p in tmp_path.iterdir())
    rc, _, err = cli("infer", ckpt, *([inp] if inp else []), "-o", str(out), *extra)
    assert rc == 2, err
    assert "Traceback" not in err
    for word in expect:
        assert word in err, (word, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no temporaries


def test_category_mismatch_is_a_warning(work, tmp_path):
    ds = tmp_path / "ds"
    make_dataset(ds)
    coco = json.loads((ds / "coco.json").read_text())
    coco["categories"][1]["name"] = "something_else"
    (ds / "coco.json").write_text(json.dumps(coco))
    report = infer.run(work["ckpt"], ds, tmp_path / "p.json", infer.Params(conf_threshold=CONF))
    assert report.warnings and "7 (pack_back in the model, something_else" in report.warnings[0]
