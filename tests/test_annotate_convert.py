"""annotate-convert: COCO / Roboflow / binpick conversions, merge and split, bad input."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.stages import annotate_convert as stage
from binpick_cli.stages import render_dataset


def coco_stats(gt_path: Path, results_path: Path, iou_type: str) -> np.ndarray:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(gt_path))
        dt = gt.loadRes(str(results_path))
        ev = COCOeval(gt, dt, iou_type)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return np.asarray(ev.stats)


def convert(src, out, **kw) -> stage.Report:
    return stage.run([src], out, stage.Params(**kw))


def test_real_coco_round_trip_keeps_evaluation_identical(shared_real, tmp_path):
    root = shared_real / "coco-val2014-100"
    convert(root / "instances_val2014_100.json", tmp_path / "ds", from_format="coco", to_format="binpick",
            check_images=False)
    convert(tmp_path / "ds", tmp_path / "back", from_format="binpick", to_format="coco", check_images=False)
    original = json.loads((root / "instances_val2014_100.json").read_text())
    back = json.loads((tmp_path / "back" / "annotations.json").read_text())
    assert len(back["annotations"]) == len(original["annotations"]) == 839
    crowd = {a["id"]: a["segmentation"] for a in original["annotations"] if a["iscrowd"]}
    assert len(crowd) == 9
    assert {a["id"]: a["segmentation"] for a in back["annotations"] if a["iscrowd"]} == crowd  # RLE kept
    for iou_type, res in (("bbox", "instances_val2014_fakebbox100_results.json"),
                          ("segm", "instances_val2014_fakesegm100_results.json")):
        before = coco_stats(root / "instances_val2014_100.json", root / res, iou_type)
        after = coco_stats(tmp_path / "back" / "annotations.json", root / res, iou_type)
        np.testing.assert_allclose(after, before, rtol=0, atol=1e-12)
    assert coco_stats(root / "instances_val2014_100.json", root / "instances_val2014_fakebbox100_results.json",
                      "bbox")[0] == pytest.approx(0.5045806987249628, abs=1e-12)  # SOURCE.md's published value


def test_real_coco_keypoints_round_trip(shared_real, tmp_path):
    root = shared_real / "coco-val2014-100" / "keypoints_sample"
    convert(root / "gt_dataset.json", tmp_path / "ds", from_format="coco", check_images=False)
    convert(tmp_path / "ds", tmp_path / "back", to_format="coco", check_images=False)
    before = coco_stats(root / "gt_dataset.json", root / "dt_dataset.json", "keypoints")
    after = coco_stats(tmp_path / "back" / "annotations.json", root / "dt_dataset.json", "keypoints")
    np.testing.assert_allclose(after, before, rtol=0, atol=1e-12)


def roboflow_fixture(root: Path) -> Path:
    """Roboflow's COCO export: train/_annotations.coco.json beside its images, id 0 supercategory."""
    split = root / "train"
    split.mkdir(parents=True)
    cv2.imwrite(str(split / "a_jpg.rf.123.jpg"), np.full((48, 64, 3), 128, np.uint8))
    doc = {"info": {"description": "roboflow"}, "licenses": [],
           "categories": [{"id": 0, "name": "usb-packs", "supercategory": "none"},
                          {"id": 1, "name": "usb_pack_front", "supercategory": "usb-packs",
                           "keypoints": ["corner_1", "corner_2", "corner_3", "corner_4"], "skeleton": []}],
           "images": [{"id": 0, "file_name": "a_jpg.rf.123.jpg", "width": 64, "height": 48}],
           "annotations": [{"id": 0, "image_id": 0, "category_id": 1, "bbox": [10, 8, 30, 20], "area": 600,
                            "iscrowd": 0, "segmentation": [[10, 8, 40, 8, 40, 28, 10, 28]],
                            "keypoints": [10, 8, 2, 40, 8, 2, 40, 28, 1, 0, 0, 0], "num_keypoints": 3}]}
    (split / "_annotations.coco.json").write_text(json.dumps(doc))
    return split


def test_roboflow_export_reads_without_its_supercategory(tmp_path):
    src = roboflow_fixture(tmp_path / "rf")
    convert(src, tmp_path / "ds", from_format="coco")
    coco = dataset_fmt.load_coco(tmp_path / "ds")
    assert [c["name"] for c in coco["categories"]] == ["usb_pack_front"]
    assert (tmp_path / "ds" / coco["images"][0]["file_name"]).read_bytes() == (src / "a_jpg.rf.123.jpg").read_bytes()
    a = coco["annotations"][0]
    assert a["keypoints"] == [10, 8, 2, 40, 8, 2, 40, 28, 1, 0, 0, 0]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("convert")
    p = dict(num_images=3, min_objects=3, max_objects=5, image_width_px=160, image_height_px=120, workers=1,
             preview_images=0)
    render_dataset.run(root / "a", render_dataset.Params(**p), seed=1)
    render_dataset.run(root / "b", render_dataset.Params(**p, objects=("soap", "usb_pack")), seed=2)
    return root / "a", root / "b"


def test_binpick_round_trip_is_lossless(rendered, tmp_path):
    a, _ = rendered
    convert(a, tmp_path / "copy")
    src, dst = dataset_fmt.load_coco(a), dataset_fmt.load_coco(tmp_path / "copy")
    assert dst["annotations"] == src["annotations"] and dst["categories"] == src["categories"]
    for im in src["images"]:
        assert (tmp_path / "copy" / im["file_name"]).read_bytes() == (a / im["file_name"]).read_bytes()
        assert (tmp_path / "copy" / im["frame_file"]).read_bytes() == (a / im["frame_file"]).read_bytes()


def test_merge_renumbers_and_keeps_frames_linked(rendered, tmp_path):
    a, b = rendered
    stage.run([a, b], tmp_path / "m", stage.Params(operation="merge"))
    m = dataset_fmt.load_coco(tmp_path / "m")
    ca, cb = dataset_fmt.load_coco(a), dataset_fmt.load_coco(b)
    assert [im["id"] for im in m["images"]] == list(range(1, 7))
    assert len(m["annotations"]) == len(ca["annotations"]) + len(cb["annotations"])
    assert [c["name"] for c in m["categories"]] == ["usb_pack_front", "usb_pack_back", "soap"]
    cat_names = {c["id"]: c["name"] for c in m["categories"]}
    for ann in m["annotations"]:
        im = next(i for i in m["images"] if i["id"] == ann["image_id"])
        frame = dataset_fmt.load_frame(tmp_path / "m" / im["frame_file"])
        assert frame.ann_ids[ann["npz_row"]] == ann["id"]
        assert cat_names[int(frame.category_ids[ann["npz_row"]])] == str(frame.class_names[ann["npz_row"]])


def test_merge_refuses_conflicting_keypoints(tmp_path):
    src = roboflow_fixture(tmp_path / "rf")
    doc = json.loads((src / "_annotations.coco.json").read_text())
    doc["categories"][1]["keypoints"] = ["a", "b", "c", "d"]
    other = tmp_path / "rf2"
    other.mkdir()
    (other / "_annotations.coco.json").write_text(json.dumps(doc))
    (other / "a_jpg.rf.123.jpg").write_bytes((src / "a_jpg.rf.123.jpg").read_bytes())
    with pytest.raises(InputError, match="keypoints"):
        stage.run([src, other], tmp_path / "m", stage.Params(operation="merge", from_format="coco"))
    assert not (tmp_path / "m").exists()


def synthetic_set(n_images: int) -> stage.LabelSet:
    cats = [{"id": 1, "name": "a"}, {"id": 2, "name": "b"}]
    images = [{"id": i + 1, "file_name": f"{i}.png", "width": 10, "height": 10} for i in range(n_images)]
    anns = [{"id": i + 1, "image_id": i + 1, "category_id": 1 if i % 4 else 2, "bbox": [0, 0, 1, 1]}
            for i in range(n_images)]
    return stage.LabelSet(categories=cats, images=images, annotations=anns)


def test_split_is_disjoint_complete_seeded_and_stratified():
    ls = synthetic_set(40)
    parts = stage.split(ls, (0.8, 0.2), ("train", "val", "test"), seed=3, stratify=False)
    ids = {k: {im["id"] for im in v.images} for k, v in parts.items()}
    assert len(ids["train"]) == 32 and len(ids["val"]) == 8 and not ids["train"] & ids["val"]
    assert ids["train"] | ids["val"] == set(range(1, 41))
    again = stage.split(ls, (0.8, 0.2), ("train", "val", "test"), seed=3, stratify=False)
    assert {k: [im["id"] for im in v.images] for k, v in again.items()} == {k: [im["id"] for im in v.images]
                                                                           for k, v in parts.items()}
    other = stage.split(ls, (0.8, 0.2), ("train", "val", "test"), seed=4, stratify=False)
    assert [im["id"] for im in other["val"].images] != [im["id"] for im in parts["val"].images]
    strat = stage.split(ls, (0.7, 0.2, 0.1), ("train", "val", "test"), seed=3, stratify=True)
    for name, share in (("train", 0.7), ("val", 0.2), ("test", 0.1)):
        cats = [a["category_id"] for a in strat[name].annotations]
        assert cats.count(2) == round(10 * share) and cats.count(1) == round(30 * share)
    for name, part in strat.items():
        assert all(im["split"] == name for im in part.images)
        keep = {im["id"] for im in part.images}
        assert all(a["image_id"] in keep for a in part.annotations)


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", "annotate-convert", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_split_writes_one_dataset_per_split(rendered, tmp_path):
    a, _ = rendered
    res = cli(str(a), "-o", str(tmp_path / "s"), "--split", "2:1", "-q")
    assert res.returncode == 0, res.stderr
    train, val = dataset_fmt.load_coco(tmp_path / "s" / "train"), dataset_fmt.load_coco(tmp_path / "s" / "val")
    assert len(train["images"]) == 2 and len(val["images"]) == 1
    assert json.loads((tmp_path / "s" / "meta.json").read_text())["stage"] == "annotate-convert"
    # what the folder holds beside its records comes along: the bin (rank-grasps checks against its
    # walls) and the object models (symmetries for evaluate and train)
    for split in ("train", "val"):
        d = tmp_path / "s" / split
        assert dataset_fmt.load_coco(d)["bin"] == dataset_fmt.load_coco(a)["bin"]
        assert (d / "objects" / "usb_pack" / "object.yaml").read_bytes() == \
            (a / "objects" / "usb_pack" / "object.yaml").read_bytes()
        got, want = (dataset_fmt.keypoint_symmetries(x, dataset_fmt.load_coco(x)) for x in (d, a))
        assert want and got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)


def test_merge_and_split_keep_bin_objects_and_frame_compression(rendered, tmp_path):
    import zipfile

    a, b = rendered
    z = tmp_path / "z"
    render_dataset.run(z, render_dataset.Params(num_images=2, min_objects=2, max_objects=3, image_width_px=160,
                                                image_height_px=120, workers=1, preview_images=0,
                                                compress_frames=True), seed=3)
    stage.run([a, b], tmp_path / "m", stage.Params(operation="merge"))
    m = tmp_path / "m"
    assert sorted(p.name for p in (m / "objects").iterdir()) == ["soap", "usb_pack"]
    assert dataset_fmt.load_coco(m)["bin"] == dataset_fmt.load_coco(a)["bin"]  # both rendered in the default bin
    stage.run([z], tmp_path / "zs", stage.Params(operation="split", split_ratios=(1, 1)))
    for split in ("train", "val"):
        for f in (tmp_path / "zs" / split / "frames").iterdir():
            with zipfile.ZipFile(f) as zf:
                assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
    # sources in different bins: no bin is made up for the merge
    coco = json.loads((z / "coco.json").read_text())
    coco["bin"]["inner_size"] = [x * 1.5 for x in coco["bin"]["inner_size"]]
    (z / "coco.json").write_text(json.dumps(coco))
    stage.run([a, z], tmp_path / "m2", stage.Params(operation="merge"))
    assert "bin" not in dataset_fmt.load_coco(tmp_path / "m2")


def bad_coco(tmp_path: Path, edit) -> Path:
    src = roboflow_fixture(tmp_path / "rf")
    doc = json.loads((src / "_annotations.coco.json").read_text())
    edit(doc)
    (src / "_annotations.coco.json").write_text(json.dumps(doc))
    return src


@pytest.mark.parametrize("name, edit, words", [
    ("short_polygon", lambda d: d["annotations"][0].update(segmentation=[[1, 1, 5, 5]]), ["segmentation[0]", "3"]),
    ("outside", lambda d: d["annotations"][0].update(bbox=[50, 40, 30, 20]), ["bbox", "outside"]),
    ("unknown_category", lambda d: d["annotations"][0].update(category_id=7), ["category_id", "7"]),
    ("duplicate_image", lambda d: d["images"].append(dict(d["images"][0])), ["id", "duplicate"]),
    ("keypoint_count", lambda d: d["annotations"][0].update(keypoints=[1, 1, 2]), ["keypoints", "4"]),
    ("missing_image", lambda d: d["images"][0].update(file_name="gone.jpg"), ["file_name", "gone.jpg"]),
])
def test_bad_records_exit_2_or_are_dropped_when_lenient(tmp_path, name, edit, words):
    src = bad_coco(tmp_path, edit)
    res = cli(str(src), "-o", str(tmp_path / "out"), "--from", "coco")
    assert res.returncode == 2, res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert "_annotations.coco.json" in line or "train" in line
    for w in words:
        assert w in line, line
    assert not (tmp_path / "out").exists()
    res = cli(str(src), "-o", str(tmp_path / "out"), "--from", "coco", "--lenient")
    assert res.returncode == 0, res.stderr
    dropped = json.loads((tmp_path / "out" / "dropped.json").read_text())
    assert dropped["count"] >= 1 and "dropped" in res.stderr


def test_malformed_json_and_unknown_format(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    res = cli(str(tmp_path / "x.json"), "-o", str(tmp_path / "o"), "--from", "coco")
    assert res.returncode == 2 and "x.json" in res.stderr and "JSON" in res.stderr
    res = cli(str(tmp_path / "x.json"), "-o", str(tmp_path / "o"), "--from", "pascal")
    assert res.returncode == 2 and "from_format" in res.stderr
    assert not (tmp_path / "o").exists()


def test_augment_transforms_labels_consistently_and_leaves_val_alone(rendered, tmp_path):
    from binpick_cli.formats.label_set import mask_of

    a, _ = rendered
    stage.run([a], tmp_path / "s", stage.Params(operation="split", split_ratios=(2, 1)))
    # the val split stays untouched: augmenting it gives back exactly its images
    res = cli(str(tmp_path / "s" / "val"), "-o", str(tmp_path / "val_aug"), "--augment", "3", "-q")
    assert res.returncode == 0, res.stderr
    assert len(dataset_fmt.load_coco(tmp_path / "val_aug")["images"]) == 1
    stage.run([tmp_path / "s" / "train"], tmp_path / "aug", stage.Params(operation="augment", augment_factor=3), seed=7)
    src, aug = dataset_fmt.load_coco(tmp_path / "s" / "train"), dataset_fmt.load_coco(tmp_path / "aug")
    assert len(aug["images"]) == 4 * len(src["images"])
    originals = {im["id"]: im for im in src["images"]}
    anns = {}
    for x in src["annotations"]:
        anns.setdefault(x["image_id"], []).append(x)
    copies = [im for im in aug["images"] if "augmented_from" in im]
    assert len(copies) == 3 * len(src["images"])
    for im in copies:
        orig = originals[im["augmented_from"]]
        sx, sy = im["width"] / orig["width"], im["height"] / orig["height"]
        assert 0.79 < sx < 1.21 and "frame_file" not in im
        np.testing.assert_allclose(np.asarray(im["K"])[0, 0], np.asarray(orig["K"])[0, 0] * sx)
        got = [x for x in aug["annotations"] if x["image_id"] == im["id"]]
        assert len(got) == len(anns[orig["id"]])
        for g, o in zip(got, anns[orig["id"]]):
            kp_o, kp_g = np.asarray(o["keypoints"]).reshape(-1, 3), np.asarray(g["keypoints"]).reshape(-1, 3)
            np.testing.assert_array_equal(kp_g[:, 2], kp_o[:, 2])
            vis = kp_o[:, 2] > 0
            np.testing.assert_allclose(kp_g[vis, 0], kp_o[vis, 0] * sx, atol=1e-9)
            np.testing.assert_allclose(kp_g[vis, 1], kp_o[vis, 1] * sy, atol=1e-9)
            m_o = mask_of(o["segmentation"], orig["height"], orig["width"]).astype(np.uint8)
            m_ref = cv2.resize(m_o, (im["width"], im["height"]), interpolation=cv2.INTER_NEAREST).astype(bool)
            m_g = mask_of(g["segmentation"], im["height"], im["width"])
            assert np.array_equal(m_g, m_ref)
            assert g["area"] == m_g.sum()
    again = tmp_path / "aug2"
    stage.run([tmp_path / "s" / "train"], again, stage.Params(operation="augment", augment_factor=3), seed=7)
    for im in copies:
        assert (again / im["file_name"]).read_bytes() == (tmp_path / "aug" / im["file_name"]).read_bytes()


def test_roboflow_export_root_reads_every_split(tmp_path):
    root = tmp_path / "rf"
    roboflow_fixture(root)
    (root / "train").rename(root / "valid")
    roboflow_fixture(root)  # a fresh train split beside the valid one
    convert(root, tmp_path / "ds", from_format="coco")
    coco = dataset_fmt.load_coco(tmp_path / "ds")
    assert sorted(im["split"] for im in coco["images"]) == ["train", "val"]
    assert [im["id"] for im in coco["images"]] == [1, 2] and len(coco["annotations"]) == 2
    stage.run([tmp_path / "ds"], tmp_path / "yolo", stage.Params(to_format="yolo-seg"))
    assert (tmp_path / "yolo" / "images" / "val").is_dir() and (tmp_path / "yolo" / "images" / "train").is_dir()


@pytest.mark.parametrize("fmt", ["yolo-seg", "yolo-pose", "via", "labelme", "coco", "bop"])
def test_rendered_dataset_round_trips_through_every_format(rendered, tmp_path, fmt):
    """binpick -> FORMAT -> binpick through the stage: keypoints within 0.01 px, masks IoU >= 0.98
    (where the format carries masks), classes and visibility kept."""
    from binpick_cli.formats.label_set import mask_of

    a, _ = rendered
    stage.run([a], tmp_path / "x", stage.Params(to_format=fmt))
    stage.run([tmp_path / "x"], tmp_path / "back",
              stage.Params(from_format=fmt, categories=str(categories_file(a, tmp_path))))
    src, back = dataset_fmt.load_coco(a), dataset_fmt.load_coco(tmp_path / "back")
    names = lambda doc: {c["id"]: c["name"] for c in doc["categories"]}  # noqa: E731
    n_src, n_back = names(src), names(back)
    # YOLO seg drops crowd regions (COCO-ignored low-visibility parts): compare the rest
    expected = [x for x in src["annotations"] if not (fmt == "yolo-seg" and x["iscrowd"])]
    assert len(back["annotations"]) == len(expected)
    by_image = {}
    for x in back["annotations"]:
        by_image.setdefault(x["image_id"], []).append(x)
    order = {im["id"]: i for i, im in enumerate(src["images"])}
    back_images = sorted(back["images"], key=lambda im: im["id"])
    ious = []
    for im_src in src["images"]:
        im_back = back_images[order[im_src["id"]]]
        want = [x for x in expected if x["image_id"] == im_src["id"]]
        got = by_image.get(im_back["id"], [])
        assert len(got) == len(want)
        for w in want:  # match by box centre
            cx, cy = w["bbox"][0] + w["bbox"][2] / 2, w["bbox"][1] + w["bbox"][3] / 2
            g = min(got, key=lambda x: abs(x["bbox"][0] + x["bbox"][2] / 2 - cx) + abs(x["bbox"][1] + x["bbox"][3] / 2 - cy))
            assert n_back[g["category_id"]] == n_src[w["category_id"]]
            kw, kg = np.asarray(w["keypoints"]).reshape(-1, 3), np.asarray(g["keypoints"]).reshape(-1, 3)
            if fmt in ("yolo-seg", "bop"):  # formats without keypoints: all come back unlabelled
                assert np.all(kg == 0)
            else:
                labelled = kw[:, 2] > 0
                np.testing.assert_allclose(kg[labelled, :2], kw[labelled, :2], atol=0.01)
                assert np.all((kg[:, 2] > 0) == labelled)
            if fmt != "yolo-pose" and g.get("segmentation"):
                m_w = mask_of(w["segmentation"], im_src["height"], im_src["width"])
                m_g = mask_of(g["segmentation"], im_src["height"], im_src["width"])
                ious.append((m_w & m_g).sum() / max((m_w | m_g).sum(), 1))
    if fmt != "yolo-pose":
        assert ious and min(ious) >= 0.98, min(ious)


def categories_file(ds: Path, tmp_path: Path) -> Path:
    from binpick_cli.formats import categories as categories_fmt

    coco = dataset_fmt.load_coco(ds)
    path = tmp_path / "cats.yaml"
    categories_fmt.save([{k: c[k] for k in ("id", "name", "keypoints", "skeleton")} for c in coco["categories"]], path)
    return path


def test_small_stratified_split_fills_every_split():
    ls = synthetic_set(6)
    parts = stage.split(ls, (0.7, 0.2, 0.1), ("train", "val", "test"), seed=0, stratify=True)
    assert [len(parts[n].images) for n in ("train", "val", "test")] == [4, 1, 1]


def test_split_to_yolo_writes_one_dataset_with_its_splits(rendered, tmp_path):
    import yaml

    a, _ = rendered
    stage.run([a], tmp_path / "y", stage.Params(operation="split", split_ratios=(2, 1), to_format="yolo-seg"))
    doc = yaml.safe_load((tmp_path / "y" / "data.yaml").read_text())
    assert doc["train"] == "images/train" and doc["val"] == "images/val"
    assert len(list((tmp_path / "y" / "images" / "train").iterdir())) == 2
    assert len(list((tmp_path / "y" / "images" / "val").iterdir())) == 1


def test_coco_export_keeps_every_image_and_the_original_names(rendered, shared_real, tmp_path):
    a, b = rendered
    stage.run([a, b], tmp_path / "m", stage.Params(operation="merge", to_format="coco"))
    doc = json.loads((tmp_path / "m" / "annotations.json").read_text())
    names = [im["file_name"] for im in doc["images"]]
    assert len(set(names)) == len(names) == 6  # both sources call their images rgb/000000.png ...
    assert all((tmp_path / "m" / "images" / n).is_file() for n in names)
    root = shared_real / "coco-val2014-100"
    convert(root / "instances_val2014_100.json", tmp_path / "ds", from_format="coco", check_images=False)
    convert(tmp_path / "ds", tmp_path / "back", to_format="coco", check_images=False)
    original = json.loads((root / "instances_val2014_100.json").read_text())
    back = json.loads((tmp_path / "back" / "annotations.json").read_text())
    assert [im["file_name"] for im in back["images"]] == [im["file_name"] for im in original["images"]]


def test_lenient_binpick_source_drops_only_the_bad_record(rendered, tmp_path):
    import shutil as sh

    a, _ = rendered
    src = tmp_path / "src"
    sh.copytree(a, src)
    doc = json.loads((src / "coco.json").read_text())
    doc["annotations"][0]["keypoints"] = doc["annotations"][0]["keypoints"][:3]
    doc["annotations"][1]["keypoints"][0:3] = [5000.0, 5000.0, 2]  # far outside the image
    (src / "coco.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="keypoints"):
        convert(src, tmp_path / "strict")
    report = convert(src, tmp_path / "lenient", lenient=True)
    assert [p.field for p in report.problems] == ["keypoints", "keypoints"]
    assert len(dataset_fmt.load_coco(tmp_path / "lenient")["annotations"]) == len(doc["annotations"]) - 2
