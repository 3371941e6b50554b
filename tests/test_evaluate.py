"""`binpick evaluate`: pycocotools' published numbers reproduced on real COCO data, hand-checked
metrics on synthetic datasets, symmetry-aware OKS, the binpick.metrics format, and the command."""

from __future__ import annotations

import copy
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import metrics as metrics_fmt
from binpick_cli.formats import object_model
from binpick_cli.render import annotate
from binpick_cli.stages import evaluate as ev

GOLDEN = Path(__file__).parent / "golden" / "metrics" / "metrics_v1.json"
COCO_DIR = "coco-val2014-100"

# cocoapi's stats vectors for its fake results (SOURCE.md of coco-val2014-100; val2014_fake_eval_res.txt
# prints the segm and bbox ones to 3 decimals)
PUBLISHED = {
    "bbox": [0.5045806987249628, 0.6969727247299577, 0.5729816669904824, 0.5856257209410443, 0.5193996948036719,
             0.5013978986347466, 0.38681277964578054, 0.5936795762842003, 0.595352982877607, 0.6398109626113442,
             0.5664205978994309, 0.5642905982905982],
    "segm": [0.3195452758576433, 0.5622883972521636, 0.29892653412086784, 0.3873740315997838, 0.31018272403369485,
             0.3269339071005138, 0.2682297225711534, 0.41544868114906375, 0.4168394992198818, 0.4694498622754236,
             0.37675922666197265, 0.3814715099715099],
    "keypoints": [0.5048844884488449, 0.7227722772277227, 0.6336633663366337, 0.46633663366336636,
                  0.7504950495049505, 0.5181818181818182, 0.7272727272727273, 0.6363636363636364,
                  0.4666666666666666, 0.75],
}


# -- real data: pycocotools' published numbers -----------------------------------------------------------
def _printed(path: Path) -> dict[str, list[float]]:
    """The 3-decimal stats of each `type=...` block of cocoapi's val2014_fake_eval_res.txt."""
    out, task = {}, None
    for line in path.read_text().splitlines():
        if line.startswith("type="):
            task = line.split("=", 1)[1].strip()
            out[task] = []
        elif task and "] = " in line:
            out[task].append(float(line.rsplit("=", 1)[1]))
    return out


@pytest.mark.parametrize("task, results", [("bbox", "instances_val2014_fakebbox100_results.json"),
                                           ("segm", "instances_val2014_fakesegm100_results.json")])
def test_reproduces_published_coco_numbers(shared_real, tmp_path, task, results):
    root = shared_real / COCO_DIR
    m = ev.run(root / "instances_val2014_100.json", root / results, tmp_path / "m.json", ev.Params(max_dets=100))
    assert list(m["tasks"]) == [task]  # bbox-only results give no masks, segm-only no own boxes
    t = m["tasks"][task]
    stats = [t["stats"][k] for k in metrics_fmt.STATS_DET]
    np.testing.assert_allclose(stats, PUBLISHED[task], rtol=0, atol=1e-12)
    assert [round(s, 3) for s in stats] == _printed(root / "val2014_fake_eval_res.txt")[task]
    assert t["overall"]["mAP50_95"] == t["stats"]["AP"] and t["overall"]["mAP50"] == t["stats"]["AP50"]
    assert t["counts"] == {"images": 100, "gts": 830, "dets": 734}  # 839 annotations, 9 crowd
    # the per-class numbers average to the overall ones (every class has GTs here... or is null)
    per = [c["mAP50_95"] for c in t["classes"] if c["mAP50_95"] is not None]
    assert np.mean(per) == pytest.approx(t["stats"]["AP"], abs=1e-12)
    assert metrics_fmt.load(tmp_path / "m.json") == m


def test_reproduces_published_keypoint_numbers(shared_real, tmp_path):
    root = shared_real / COCO_DIR / "keypoints_sample"
    m = ev.run(root / "gt_dataset.json", root / "dt_dataset.json", tmp_path / "m.json", ev.Params(max_dets=20))
    t = m["tasks"]["keypoints"]
    # COCO's 17-keypoint person keeps pycocotools' human sigmas, so the list is equal, not close
    assert [t["stats"][k] for k in metrics_fmt.STATS_KPT] == PUBLISHED["keypoints"]
    human = np.array([.26, .25, .25, .35, .35, .79, .79, .72, .72, .62, .62, 1.07, 1.07, .87, .87, .89, .89]) / 10
    assert t["classes"][0]["kpt_oks_sigmas"] == human.tolist()
    assert m["warnings"] == []


def test_symmetric_oks_with_identity_is_bit_identical_to_pycocotools(shared_real):
    from pycocotools.cocoeval import COCOeval

    root = shared_real / COCO_DIR / "keypoints_sample"
    gt, _, _ = ev.load_dataset(root / "gt_dataset.json")
    res, _ = ev.load_predictions(root / "dt_dataset.json", gt)
    evals = []
    for cls in (COCOeval, ev._symmetric_cocoeval()):
        coco_gt = ev._coco(ev._gt_for(gt, "keypoints", {1}))
        with ev._quiet():
            E = cls(coco_gt, coco_gt.loadRes(ev._results_for(res, "keypoints", {1})), "keypoints")
            E.kpt_sigmas, E.kpt_perms = {1: E.params.kpt_oks_sigmas}, {}
            E.evaluate()
        evals.append(E)
    assert evals[0].ious.keys() == evals[1].ious.keys()
    for key, ious in evals[0].ious.items():
        assert np.array_equal(np.asarray(ious), np.asarray(evals[1].ious[key]))


@pytest.mark.parametrize("k", [4, 9, 17])
def test_identity_oks_equals_pycocotools_on_random_keypoints(k):
    """computeOks operation for operation: random GTs (some with no labelled keypoint) and detections."""
    from pycocotools.cocoeval import COCOeval

    rng = np.random.default_rng(k)
    gt = {"images": [{"id": 1, "width": 200, "height": 150, "file_name": "a.png"}],
          "categories": [{"id": 1, "name": "part", "keypoints": [f"k{i}" for i in range(k)]}], "annotations": []}
    for j in range(6):
        xy = rng.uniform(10, 140, (k, 2))
        v = rng.integers(0, 3, k) if j != 5 else np.zeros(k, int)
        kp = np.column_stack([xy * (v[:, None] > 0), v]).ravel().tolist()
        x0, y0 = xy.min(0)
        w, h = xy.max(0) - xy.min(0)
        gt["annotations"].append({"id": j + 1, "image_id": 1, "category_id": 1, "bbox": [x0, y0, w, h],
                                  "area": float(w * h * 0.7), "iscrowd": 0, "keypoints": kp,
                                  "num_keypoints": int(np.count_nonzero(v))})
    dts = [{"image_id": 1, "category_id": 1, "score": float(rng.uniform()),
            "keypoints": np.column_stack([rng.uniform(0, 150, (k, 2)), rng.uniform(0, 1, k)]).ravel().tolist()}
           for _ in range(9)]
    sig = rng.uniform(0.02, 0.1, k)
    ious = []
    for cls in (COCOeval, ev._symmetric_cocoeval()):
        coco_gt = ev._coco(copy.deepcopy(gt))
        with ev._quiet():
            E = cls(coco_gt, coco_gt.loadRes(copy.deepcopy(dts)), "keypoints")
            E.params.kpt_oks_sigmas = sig
            E.kpt_sigmas, E.kpt_perms = {1: sig}, {1: np.arange(k)[None]}
            E.evaluate()
        ious.append(E.ious[1, 1])
    assert ious[0].shape == (9, 6) and np.array_equal(ious[0], ious[1])


# -- synthetic datasets ---------------------------------------------------------------------------------
W, H = 64, 48


def _rle(x0: int, y0: int, w: int, h: int) -> dict:
    from pycocotools import mask as mask_utils

    m = np.zeros((H, W), np.uint8)
    m[y0:y0 + h, x0:x0 + w] = 1
    rle = mask_utils.encode(np.asfortranarray(m))
    return {"size": [H, W], "counts": rle["counts"].decode("ascii")}


def _ann(aid: int, image_id: int, cat: dict, x0: int, y0: int, w: int, h: int) -> dict:
    """A rectangle part: mask, box and (for categories with 4 keypoints) its corners, COCO coordinates,
    in the usb_pack order (corner_1 (-x, -y), corner_2 (+x, -y), ...)."""
    a = {"id": aid, "image_id": image_id, "category_id": cat["id"], "bbox": [float(x0), float(y0), float(w), float(h)],
         "area": float(w * h), "iscrowd": 0, "segmentation": _rle(x0, y0, w, h)}
    if cat["keypoints"]:
        corners = [(x0, y0), (x0 + w, y0), (x0 + w, y0 + h), (x0, y0 + h)]
        a["keypoints"] = [float(v) for x, y in corners for v in (x, y, 2)]
        a["num_keypoints"] = 4
    return a


def _categories() -> list[dict]:
    cats, _ = annotate.categories([object_model.load("usb_pack")])  # ids 1, 2 with OKS sigmas 0.05
    return cats + [{"id": 3, "name": "tray", "supercategory": "tray", "keypoints": [], "skeleton": []}]


BOXES = {  # image id -> (category id, x0, y0, w, h)
    0: [(1, 2, 2, 20, 12), (2, 30, 4, 24, 14), (3, 4, 26, 16, 16)],
    1: [(1, 36, 28, 22, 14), (3, 6, 6, 14, 14), (3, 26, 4, 12, 12)],
}


def _dataset(tmp_path: Path | None = None) -> dict:
    """A binpick dataset doc (and folder with objects/usb_pack when tmp_path is given)."""
    cats = _categories()
    by_id = {c["id"]: c for c in cats}
    doc = dataset_fmt.empty_coco(cats)
    for image_id, boxes in BOXES.items():
        doc["images"].append({"id": image_id, "file_name": f"rgb/{image_id:06d}.png", "width": W, "height": H})
        for j, (cid, *box) in enumerate(boxes):
            doc["annotations"].append(_ann(image_id * 1000 + j + 1, image_id, by_id[cid], *box))
    if tmp_path is not None:
        root = tmp_path / "ds"
        shutil.copytree(object_model.data_dir() / "objects" / "usb_pack", root / "objects" / "usb_pack")
        dataset_fmt.save_coco(root / "coco.json", doc)
    return doc


def _perfect(doc: dict, score: float = 0.9) -> list[dict]:
    out = []
    for a in doc["annotations"]:
        r = {"image_id": a["image_id"], "category_id": a["category_id"], "score": score, "bbox": list(a["bbox"]),
             "segmentation": dict(a["segmentation"])}
        if "keypoints" in a:
            r["keypoints"] = [v if i % 3 != 2 else 0.9 for i, v in enumerate(a["keypoints"])]
        out.append(r)
        score -= 0.01
    return out


def _write(tmp_path: Path, results: list[dict], name: str = "pred.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(results))
    return path


def test_perfect_predictions_score_one(tmp_path):
    doc = _dataset(tmp_path)
    m = ev.run(tmp_path / "ds", _write(tmp_path, _perfect(doc)), tmp_path / "m.json", ev.Params())
    assert list(m["tasks"]) == ["bbox", "segm", "keypoints"]
    # (COCOeval's precision is tp / (tp + fp + eps): a class with one GT gets 1 - 1e-16)
    for task, t in m["tasks"].items():
        assert t["overall"] == pytest.approx({"mAP50": 1.0, "mAP50_95": 1.0, "P": 1.0, "R": 1.0}, abs=1e-15), task
        for c in t["classes"]:
            assert (c["mAP50"], c["mAP50_95"], c["P"], c["R"]) == pytest.approx((1.0,) * 4, abs=1e-15), (task, c)
    kp = m["tasks"]["keypoints"]
    assert [c["category_id"] for c in kp["classes"]] == [1, 2]  # only categories with keypoints
    assert kp["classes"][0]["kpt_oks_sigmas"] == [0.05] * 4 and kp["classes"][0]["kpt_perms"] == 2
    assert m["tasks"]["bbox"]["counts"] == {"images": 2, "gts": 6, "dets": 6}
    assert m["tasks"]["keypoints"]["counts"] == {"images": 2, "gts": 3, "dets": 3}
    assert m["warnings"] == []
    meta = json.loads((tmp_path / "m.json.meta.json").read_text())
    assert meta["stage"] == "evaluate" and meta["params"]["max_dets"] == 300
    assert [Path(i["path"]).name for i in meta["inputs"]] == ["coco.json", "objects", "pred.json"]


def _shifted_and_missing(doc: dict) -> list[dict]:
    """Trays (3 GTs): one exact at 0.9, one shifted far off its GT at 0.8 (a false positive, and
    that GT missed), one exact at 0.7. Packs: exact at 0.95."""
    res = [r for r in _perfect(doc, 0.95) if r["category_id"] != 3]
    trays = [a for a in doc["annotations"] if a["category_id"] == 3]
    for a, score, dx in zip(trays, (0.9, 0.8, 0.7), (0, 30, 0)):
        x, y, w, h = (int(v) for v in a["bbox"])
        x = x + dx if x + dx + w <= W else x - dx
        res.append({"image_id": a["image_id"], "category_id": 3, "score": score, "bbox": [float(x), y, w, h],
                    "segmentation": _rle(x, y, w, h)})
    return res


def test_shifted_and_missing_detection_hand_checked(tmp_path):
    doc = _dataset()
    res = _shifted_and_missing(doc)
    m = ev.compute(doc, res, {"bbox": True, "segm": True, "keypoints": True}, ev.Params(), {}).metrics
    for task in ("bbox", "segm"):
        t = m["tasks"][task]
        tray = t["classes"][2]
        assert tray["name"] == "tray" and (tray["gts"], tray["dets"]) == (3, 3)
        # ranked: TP (P 1, R 1/3), FP (1/2, 1/3), TP (2/3, 2/3); COCO's 101-point interpolated AP:
        # precision 1 at recall 0 ... 0.33 (34 points), 2/3 at 0.34 ... 0.66 (33 points), 0 beyond
        assert tray["mAP50"] == pytest.approx(56 / 101, abs=1e-12)
        assert tray["mAP50_95"] == pytest.approx(56 / 101, abs=1e-12)  # the two hits are exact
        # F1 per threshold: 0.9 -> 1/2, 0.8 -> 2/5, 0.7 -> 2/3; the packs score F1 = 1 at all three
        assert t["conf_threshold"] == 0.7
        assert (tray["P"], tray["R"]) == pytest.approx((2 / 3, 2 / 3), abs=1e-12)
        assert t["overall"]["P"] == pytest.approx((1 + 1 + 2 / 3) / 3, abs=1e-12)
        assert t["overall"]["R"] == pytest.approx((1 + 1 + 2 / 3) / 3, abs=1e-12)
        assert t["overall"]["mAP50"] == pytest.approx((1 + 1 + 56 / 101) / 3, abs=1e-12)
    assert m["tasks"]["keypoints"]["overall"]["mAP50"] == 1.0


def test_best_f1_hand_checked():
    # class A: scores .9 TP, .6 FP, .3 TP (2 GTs); class B: .8 TP, .5 TP (3 GTs)
    per = [(np.array([.9, .6, .3]), np.array([1, 0, 1], bool), 2), (np.array([.8, .5]), np.array([1, 1], bool), 3)]
    conf, P, R = ev.best_f1(per)
    # threshold .3: A P 2/3 R 1 (F1 .8), B P 1 R 2/3 (F1 .8) -> mean .8, the best (at .5 A's F1 is 2/3)
    assert conf == 0.3 and P == pytest.approx([2 / 3, 1.0]) and R == pytest.approx([1.0, 2 / 3])
    # a class without detections: P = R = 0 (as Ultralytics reports a class it never predicts)
    conf, P, R = ev.best_f1([(np.array([.7]), np.array([True]), 1), (np.zeros(0), np.zeros(0, bool), 4)])
    assert (conf, P, R) == (0.7, [1.0, 0.0], [1.0, 0.0])
    assert ev.best_f1([(np.zeros(0), np.zeros(0, bool), 2)]) == (None, [0.0], [0.0])


def test_symmetric_keypoints_score_one_only_with_the_symmetry(tmp_path):
    doc = _dataset(tmp_path)
    res = _perfect(doc)
    for r in res:
        if "keypoints" in r:  # the pack turned by half a turn: corner i labelled where corner p[i] is
            kp = np.asarray(r["keypoints"]).reshape(4, 3)
            r["keypoints"] = kp[[2, 3, 0, 1]].ravel().tolist()
    pred = _write(tmp_path, res)
    m = ev.run(tmp_path / "ds", pred, tmp_path / "m.json", ev.Params(tasks=("keypoints",)))
    assert m["tasks"]["keypoints"]["overall"]["mAP50"] == 1.0 and m["tasks"]["keypoints"]["symmetric_keypoints"]
    off = ev.run(tmp_path / "ds", pred, tmp_path / "m2.json",
                 ev.Params(tasks=("keypoints",), symmetric_keypoints=False))
    assert off["tasks"]["keypoints"]["overall"]["mAP50"] < 1.0
    assert off["tasks"]["keypoints"]["overall"]["mAP50"] == 0.0  # diagonal corners are a pack length away
    # a plain COCO file has no objects/ folder: identity only, so the turned pack misses too
    plain = {k: v for k, v in doc.items() if k not in ("schema", "schema_version")}
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "instances.json").write_text(json.dumps(plain))
    m3 = ev.run(tmp_path / "plain" / "instances.json", pred, tmp_path / "m3.json", ev.Params(tasks=("keypoints",)))
    assert m3["tasks"]["keypoints"]["overall"]["mAP50"] == 0.0


def test_rendered_dataset_sigmas_and_symmetry_from_its_objects(tmp_path):
    """render-dataset's folder carries the OKS sigmas in its categories and the object models in
    objects/: half-turned pack keypoints score 1, with no warning."""
    from binpick_cli.stages import render_dataset

    ds = tmp_path / "ds"
    render_dataset.run(ds, render_dataset.Params(num_images=2, min_objects=4, max_objects=6, image_width_px=160,
                                                 image_height_px=120, workers=1, preview_images=0), seed=1)
    doc = dataset_fmt.load_coco(ds)
    assert all(c["kpt_oks_sigmas"] == [0.05] * 4 for c in doc["categories"])
    res = _perfect(doc)
    for r in res[::2]:
        r["keypoints"] = np.asarray(r["keypoints"]).reshape(4, 3)[[2, 3, 0, 1]].ravel().tolist()
    seen = []
    m = ev.run(ds, _write(tmp_path, res), tmp_path / "m.json", ev.Params(), warn=seen.append)
    assert seen == [] and list(m["tasks"]) == ["bbox", "segm", "keypoints"]
    for t in m["tasks"].values():
        assert t["overall"]["mAP50"] == pytest.approx(1.0, abs=1e-15)
    assert m["tasks"]["bbox"]["counts"]["gts"] == sum(not a["iscrowd"] for a in doc["annotations"])
    assert m["tasks"]["keypoints"]["counts"]["gts"] == sum(not a["iscrowd"] and a["num_keypoints"] > 0
                                                           for a in doc["annotations"])
    assert [c["kpt_perms"] for c in m["tasks"]["keypoints"]["classes"]] == [2, 2]


@pytest.mark.parametrize("sigmas, ok", [([0.05, 0.05, 0.1, 0.05], True), ([0.05] * 3, False),
                                         ([0.05, 0.0, 0.05, 0.05], False), ([0.05, -1, 0.05, 0.05], False),
                                         ("0.05", False), ([0.05, True, 0.05, 0.05], False)])
def test_object_model_oks_sigmas_reach_the_categories(tmp_path, sigmas, ok):
    import yaml

    folder = tmp_path / "usb_pack"
    shutil.copytree(object_model.data_dir() / "objects" / "usb_pack", folder)
    doc = yaml.safe_load((folder / "object.yaml").read_text())
    doc["classes"][0]["keypoints"]["oks_sigmas"] = sigmas
    (folder / "object.yaml").write_text(yaml.safe_dump(doc))
    if not ok:
        with pytest.raises(InputError) as exc:
            object_model.load(folder)
        assert exc.value.field == "classes[0].keypoints.oks_sigmas"
        return
    model = object_model.load(folder)
    assert model.classes[0].kpt_oks_sigmas == tuple(sigmas)
    cats, _ = annotate.categories([model])
    assert cats[0]["kpt_oks_sigmas"] == sigmas and cats[1]["kpt_oks_sigmas"] == [0.05] * 4
    del doc["classes"][1]["keypoints"]["oks_sigmas"]  # optional: no field, no category key
    (folder / "object.yaml").write_text(yaml.safe_dump(doc))
    model = object_model.load(folder)
    assert model.classes[1].kpt_oks_sigmas is None
    assert "kpt_oks_sigmas" not in annotate.categories([model])[0][1]


def test_oks_sigmas_default_with_a_warning_and_never_human():
    doc = _dataset()
    for c in doc["categories"]:
        c.pop("kpt_oks_sigmas", None)
    seen = []
    m = ev.compute(doc, _perfect(doc), {"bbox": True, "segm": True, "keypoints": True},
                   ev.Params(default_kpt_oks_sigma=0.07), {}, warn=seen.append).metrics
    assert len(seen) == 2 and all("default_kpt_oks_sigma = 0.07" in w for w in seen)
    assert m["warnings"] == seen
    assert [c["kpt_oks_sigmas"] for c in m["tasks"]["keypoints"]["classes"]] == [[0.07] * 4] * 2
    # a 17-keypoint category that is not COCO's person still gets the default, not the human sigmas
    sig = ev.kpt_sigmas([{"id": 5, "name": "robot", "keypoints": ev.COCO_PERSON_KEYPOINTS}], 0.05, "x", seen.append)
    np.testing.assert_array_equal(sig[5], np.full(17, 0.05))


def _oks(doc: dict, res: list[dict], sigmas: dict, perms: dict) -> dict:
    """OKS matrices (dets x GTs) per (image, category) of the stage's COCOeval."""
    cats = {c["id"] for c in doc["categories"] if c["keypoints"]}
    coco_gt = ev._coco(ev._gt_for(doc, "keypoints", cats))
    with ev._quiet():
        E = ev._symmetric_cocoeval()(coco_gt, coco_gt.loadRes(ev._results_for(res, "keypoints", cats)), "keypoints")
        E.params.catIds = sorted(cats)
        E.kpt_sigmas, E.kpt_perms = sigmas, perms
        E.evaluate()
    return E.ious


def test_oks_uses_the_category_sigmas_and_the_best_permutation():
    """3 px off in x on every corner of the 20 x 12 px pack: OKS = exp(-9 / (2 * 240 * (2 sigma)^2))."""
    doc = _dataset()
    res = [r for r in _perfect(doc) if r["category_id"] == 1 and r["image_id"] == 0]
    res[0]["keypoints"] = [v + 3.0 if i % 3 == 0 else v for i, v in enumerate(res[0]["keypoints"])]
    for sigma in (0.05, 0.2):
        ious = _oks(doc, res, {1: np.full(4, sigma), 2: np.full(4, sigma)}, {})
        assert ious[0, 1][0, 0] == pytest.approx(np.exp(-9 / (2 * 240 * (2 * sigma) ** 2)), rel=1e-12)
    # per-keypoint sigmas: corner 1 loose, the others tight
    sig = np.array([0.5, 0.05, 0.05, 0.05])
    want = np.mean(np.exp(-9 / (2 * 240 * (2 * sig) ** 2)))
    assert _oks(doc, res, {1: sig, 2: sig}, {})[0, 1][0, 0] == pytest.approx(want, rel=1e-12)
    # turned by half a turn: about 0 with the identity, the exact value with the symmetry
    turned = copy.deepcopy(res)
    turned[0]["keypoints"] = np.asarray(res[0]["keypoints"]).reshape(4, 3)[[2, 3, 0, 1]].ravel().tolist()
    perms = {1: np.array([[0, 1, 2, 3], [2, 3, 0, 1]])}
    assert _oks(doc, turned, {1: np.full(4, 0.05), 2: np.full(4, 0.05)}, {})[0, 1][0, 0] < 1e-6
    assert _oks(doc, turned, {1: np.full(4, 0.05), 2: np.full(4, 0.05)}, perms)[0, 1][0, 0] == pytest.approx(
        np.exp(-9 / (2 * 240 * 0.1 ** 2)), rel=1e-12)


def test_want_tasks_and_fields(tmp_path):
    doc = _dataset()
    res = [{k: v for k, v in r.items() if k != "segmentation"} for r in _perfect(doc)]
    path = _write(tmp_path, res)
    got, has = ev.load_predictions(path, doc)
    assert has == {"bbox": True, "segm": False, "keypoints": True}
    # masks-only results (cocoapi's fake segm file): no bbox task, the mask's area for the ranges
    res = [{k: v for k, v in r.items() if k not in ("bbox", "keypoints")} for r in _perfect(doc)]
    got, has = ev.load_predictions(_write(tmp_path, res), doc)
    assert has == {"bbox": False, "segm": True, "keypoints": False}
    m = ev.compute(doc, got, has, ev.Params(), {}).metrics
    assert list(m["tasks"]) == ["segm"] and m["tasks"]["segm"]["overall"]["mAP50"] == 1.0
    # polygons and uncompressed RLE come in as compressed RLE of the image size
    res = _perfect(doc)[:1]
    x, y, w, h = res[0]["bbox"]
    res[0]["segmentation"] = [[x, y, x + w, y, x + w, y + h, x, y + h]]
    got, _ = ev.load_predictions(_write(tmp_path, res), doc)
    assert got[0]["segmentation"]["size"] == [H, W] and isinstance(got[0]["segmentation"]["counts"], str)
    # no results at all: every supported task, all zeros
    m = ev.compute(doc, [], {"bbox": True, "segm": True, "keypoints": True}, ev.Params(), {}).metrics
    assert list(m["tasks"]) == ["bbox", "segm", "keypoints"]
    assert m["tasks"]["bbox"]["overall"] == {"mAP50": 0.0, "mAP50_95": 0.0, "P": 0.0, "R": 0.0}
    assert m["tasks"]["bbox"]["conf_threshold"] is None


def test_class_without_ground_truth_is_null():
    doc = _dataset()
    doc["categories"].append({"id": 4, "name": "lid", "supercategory": "lid", "keypoints": [], "skeleton": []})
    res = _perfect(doc) + [{"image_id": 0, "category_id": 4, "score": 0.5, "bbox": [1.0, 1.0, 5.0, 5.0]}]
    m = ev.compute(doc, res, {"bbox": True, "segm": False, "keypoints": False}, ev.Params(tasks=("bbox",)), {}).metrics
    lid = m["tasks"]["bbox"]["classes"][3]
    assert lid["name"] == "lid" and (lid["mAP50"], lid["mAP50_95"], lid["P"], lid["R"]) == (None,) * 4
    assert (lid["gts"], lid["dets"]) == (0, 1)
    assert m["tasks"]["bbox"]["overall"]["mAP50"] == 1.0  # as COCO: classes without GTs do not count
    metrics_fmt.validate(m, "m.json")


# -- bad input: exit 2 naming file and field, nothing written -------------------------------------------
def _bad_cases(doc: dict):
    def edit(fn):
        res = _perfect(doc)
        fn(res)
        return res

    yield "image", edit(lambda r: r[1].update(image_id=77)), "[1].image_id", "77"
    yield "category", edit(lambda r: r[0].update(category_id=9)), "[0].category_id", "9"
    yield "kpt_count", edit(lambda r: r[0].update(keypoints=r[0]["keypoints"][:9])), "[0].keypoints", "4 keypoints"
    yield "kpt_on_tray", edit(lambda r: r[2].update(keypoints=[1.0, 2.0, 0.5])), "[2].keypoints", "0 keypoints"
    yield "mask_size", edit(lambda r: r[0].update(segmentation=_rle_size(r[0]))), "[0].segmentation.size", "[48, 64]"
    yield "some_masks", edit(lambda r: r[3].pop("segmentation")), "[3].segmentation", "all or none"
    yield "score", edit(lambda r: r[0].update(score=1.5)), "[0].score", "[0, 1]"


def _rle_size(r: dict) -> dict:
    from pycocotools import mask as mask_utils

    rle = mask_utils.encode(np.asfortranarray(np.ones((10, 10), np.uint8)))
    return {"size": [10, 10], "counts": rle["counts"].decode()}


@pytest.mark.parametrize("case", ["image", "category", "kpt_count", "kpt_on_tray", "mask_size", "some_masks", "score"])
def test_bad_predictions_raise_naming_the_field(tmp_path, case):
    doc = _dataset(tmp_path)
    (name, res, field, words), = [c for c in _bad_cases(doc) if c[0] == case]
    pred = _write(tmp_path, res)
    with pytest.raises(InputError) as exc:
        ev.run(tmp_path / "ds", pred, tmp_path / "out" / "m.json", ev.Params(), plots=tmp_path / "plots")
    assert exc.value.field == field and exc.value.file == str(pred) and words in str(exc.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "pred.json"]


def test_bad_dataset_raises(tmp_path):
    doc = _dataset(tmp_path)
    pred = _write(tmp_path, _perfect(doc))
    empty = dict(doc, annotations=[])
    (tmp_path / "empty.json").write_text(json.dumps(empty))
    with pytest.raises(InputError) as exc:
        ev.run(tmp_path / "empty.json", pred, tmp_path / "m.json", ev.Params())
    assert exc.value.field == "annotations" and exc.value.file == str(tmp_path / "empty.json")
    bad = copy.deepcopy(doc)
    bad["categories"][0]["kpt_oks_sigmas"] = [0.05, 0.05]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(InputError) as exc:
        ev.run(tmp_path / "bad.json", pred, tmp_path / "m.json", ev.Params())
    assert exc.value.field == "categories[0].kpt_oks_sigmas"
    bad = copy.deepcopy(doc)
    bad["annotations"][4]["segmentation"]["counts"] = "abc"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(InputError) as exc:
        ev.run(tmp_path / "bad.json", pred, tmp_path / "m.json", ev.Params())
    assert exc.value.field == "annotations[4].segmentation" and exc.value.file == str(tmp_path / "bad.json")
    with pytest.raises(InputError) as exc:
        ev.run(tmp_path / "ds", tmp_path / "missing.json", tmp_path / "m.json", ev.Params())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "ds", "empty.json", "pred.json"]
    # masks asked of a dataset without them: skipped with a warning; nothing at all to do: an error
    no_masks = copy.deepcopy(doc)
    for a in no_masks["annotations"]:
        del a["segmentation"]
    m = ev.compute(no_masks, _perfect(doc), {"bbox": True, "segm": True, "keypoints": True}, ev.Params(), {},
                   warn=lambda _: None).metrics
    assert list(m["tasks"]) == ["bbox", "keypoints"] and "segm" in m["warnings"][0]
    with pytest.raises(InputError, match="nothing to evaluate"):
        ev.compute(no_masks, _perfect(doc), {"bbox": True, "segm": True, "keypoints": True},
                   ev.Params(tasks=("segm",)), {}, warn=lambda _: None)


def test_rle_counts_decoder_agrees_with_pycocotools():
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(0)
    for _ in range(100):
        h, w = rng.integers(1, 40, 2)
        m = (rng.uniform(size=(h, w)) < rng.uniform()).astype(np.uint8)
        counts = ev._rle_counts(mask_utils.encode(np.asfortranarray(m))["counts"].decode())
        runs = np.concatenate([np.full(n, i % 2, np.uint8) for i, n in enumerate(counts)])
        np.testing.assert_array_equal(runs.reshape(w, h).T, m)  # column-major runs from 0s
    for bad in ("abc", "1", "\x7f0"):
        with pytest.raises(ValueError):
            ev._rle({"size": [48, 64], "counts": bad}, 48, 64)


def test_params_are_checked():
    from binpick_cli import params as params_mod

    for sets, field in ((["max_dets=5"], "max_dets"), (["tasks=[bbox, masks]"], "tasks"),
                        (["default_kpt_oks_sigma=0"], "default_kpt_oks_sigma")):
        with pytest.raises(InputError) as exc:
            params_mod.resolve(ev.Params, None, sets)
        assert exc.value.field == field


# -- binpick.metrics format -----------------------------------------------------------------------------
def _golden_case() -> dict:
    doc = _dataset()
    res = _shifted_and_missing(doc)
    for r in res:  # one pack corner 3 px off (OKS 0.79), so keypoint AP50-95 is not all ones
        if r["category_id"] == 1:
            r["keypoints"][0] += 3.0
            break
    return ev.compute(doc, res, {"bbox": True, "segm": True, "keypoints": True}, ev.Params(), {}).metrics


def test_golden_metrics_file():
    """The checked-in file loads, and today's evaluation of the same synthetic case writes it exactly
    (regenerate: metrics_fmt.save(GOLDEN, _golden_case()))."""
    golden = metrics_fmt.load(GOLDEN)
    assert golden == json.loads(json.dumps(_golden_case()))
    assert golden["tasks"]["bbox"]["classes"][2]["mAP50"] == pytest.approx(56 / 101, abs=1e-12)
    assert 0 < golden["tasks"]["keypoints"]["overall"]["mAP50_95"] < 1


def test_metrics_round_trip(tmp_path):
    doc = _golden_case()
    metrics_fmt.save(tmp_path / "m.json", doc)
    assert metrics_fmt.load(tmp_path / "m.json") == json.loads(json.dumps(doc))


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.update(schema="binpick.poses"), "schema"),
    (lambda d: d.pop("tasks"), "tasks"),
    (lambda d: d["tasks"]["bbox"]["overall"].pop("mAP50"), "tasks.bbox.overall.mAP50"),
    (lambda d: d["tasks"]["segm"].pop("classes"), "tasks.segm.classes"),
    (lambda d: d["tasks"]["keypoints"]["stats"].pop("AR75"), "tasks.keypoints.stats.AR75"),
    (lambda d: d["tasks"]["bbox"]["counts"].update(gts="6"), "tasks.bbox.counts.gts"),
    (lambda d: d["tasks"]["bbox"]["classes"][1].update(P=1.5), "tasks.bbox.classes[1].P"),
    (lambda d: d["tasks"]["bbox"]["classes"][0].update(category_id="1"), "tasks.bbox.classes[0].category_id"),
    (lambda d: d["tasks"]["bbox"].update(conf_threshold="high"), "tasks.bbox.conf_threshold"),
    (lambda d: d["tasks"].update(pose={}), "tasks.pose"),
    (lambda d: d.update(max_dets=-1), "max_dets"),
    (lambda d: d.update(warnings="none"), "warnings"),
])
def test_metrics_rejections_name_the_field(tmp_path, mutate, field):
    doc = json.loads(GOLDEN.read_text())
    mutate(doc)
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        metrics_fmt.load(path)
    assert exc.value.field == field and exc.value.file == str(path)


# -- the command ----------------------------------------------------------------------------------------
def binpick(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_cli_help():
    res = binpick("evaluate", "--help")
    assert res.returncode == 0
    for word in ("--out", "--plots", "--params", "--set", "--print-params", "max_dets"):
        assert word in res.stdout


def test_cli_tiny_real_run_with_plots(shared_real, tmp_path):
    root = shared_real / COCO_DIR / "keypoints_sample"
    out = tmp_path / "m.json"
    res = binpick("evaluate", str(root / "gt_dataset.json"), str(root / "dt_dataset.json"), "-o", str(out),
                  "--plots", str(tmp_path / "plots"), "--set", "max_dets=20")
    assert res.returncode == 0, res.stderr
    assert res.stdout == ""  # pycocotools' progress prints are swallowed; data goes to files
    assert re.search(r"keypoints\s+P 1\.000\s+R 0\.727\s+mAP50 0\.723\s+mAP50-95 0\.505", res.stderr)
    m = metrics_fmt.load(out)
    assert m["tasks"]["keypoints"]["stats"]["AP"] == PUBLISHED["keypoints"][0]
    assert json.loads((tmp_path / "m.json.meta.json").read_text())["params"]["max_dets"] == 20
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert pngs == ["meta.json", "pr_bbox.png", "pr_keypoints.png"]
    assert (tmp_path / "plots" / "pr_keypoints.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run replaces both outputs
    again = binpick("evaluate", str(root / "gt_dataset.json"), str(root / "dt_dataset.json"), "-o", str(out),
                    "--plots", str(tmp_path / "plots"), "-q")
    assert again.returncode == 0, again.stderr
    assert metrics_fmt.load(out)["max_dets"] == 300
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.json.meta.json", "plots"]


def test_cli_bad_input_exit_2_nothing_left(shared_real, tmp_path):
    root = shared_real / COCO_DIR
    res = json.loads((root / "instances_val2014_fakebbox100_results.json").read_text())
    res[3]["image_id"] = 123456789
    pred = _write(tmp_path, res)
    out = binpick("evaluate", str(root / "instances_val2014_100.json"), str(pred), "-o", str(tmp_path / "m.json"),
                  "--plots", str(tmp_path / "plots"))
    assert out.returncode == 2
    assert "pred.json" in out.stderr and "[3].image_id" in out.stderr and "123456789" in out.stderr
    assert "Traceback" not in out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred.json"]
