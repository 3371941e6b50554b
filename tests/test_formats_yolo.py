"""YOLO seg / pose datasets (binpick_cli.formats.yolo): round trips through both tasks from one
LabelSet, the data.yaml written, a hand-written fixture read to exact pixels, and bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from pycocotools import mask as mask_utils

from binpick_cli.errors import InputError
from binpick_cli.formats import yolo
from binpick_cli.formats.label_set import LabelSet, Report, check, mask_of, polygon_area_bbox

W, H = 80, 60
FLIP = [[1, 2], [3, 4]]


def _image(path: Path, w: int = W, h: int = H, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    assert cv2.imwrite(str(path), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    return path


def _category(cid: int, name: str) -> dict:
    return {"id": cid, "name": name, "supercategory": "part", "keypoints": ["tl", "tr", "br", "bl"],
            "skeleton": [[1, 2], [2, 3], [3, 4], [4, 1]], "flip_pairs": [list(p) for p in FLIP],
            "kpt_oks_sigmas": [0.05] * 4}


def _ann(aid: int, image_id: int, cat: int, seg, kps: list[float]) -> dict:
    if isinstance(seg, list):
        area, bbox = polygon_area_bbox(seg, H, W)
    else:
        area, bbox = float(mask_utils.area(seg)), [float(v) for v in mask_utils.toBbox(seg)]
    return {"id": aid, "image_id": image_id, "category_id": cat, "segmentation": seg, "area": area, "bbox": bbox,
            "iscrowd": 0, "keypoints": kps, "num_keypoints": sum(1 for v in kps[2::3] if v)}


def make_labelset(tmp: Path) -> LabelSet:
    src = tmp / "src"
    a, b, c = _image(src / "a.png", seed=1), _image(src / "b.png", seed=2), _image(src / "c.png", 64, 48, seed=3)
    ellipse = np.zeros((H, W), np.uint8)
    cv2.ellipse(ellipse, (50, 30), (18, 9), 25, 0, 360, 1, -1)
    rle = mask_utils.encode(np.asfortranarray(ellipse))
    rle["counts"] = rle["counts"].decode("ascii")
    images = [
        {"id": 1, "file_name": "rgb/a.png", "width": W, "height": H, "source": str(a), "split": "train"},
        {"id": 2, "file_name": "rgb/b.png", "width": W, "height": H, "source": str(b), "split": "val"},
        {"id": 3, "file_name": "rgb/c.png", "width": 64, "height": 48, "source": str(c)},  # no split: train
    ]
    anns = [
        _ann(1, 1, 1, [[10.3, 8.7, 35.2, 10.1, 33.8, 30.6, 11.9, 28.4]],
             [10.3, 8.7, 2, 35.2, 10.1, 2, 33.8, 30.6, 1, 11.9, 28.4, 2]),  # one occluded (v=1)
        _ann(2, 1, 2, [[45.5, 40.25, 70.75, 35.5, 60.125, 55.0]],
             [45.5, 40.25, 2, 70.75, 35.5, 2, 60.125, 55.0, 2, 0, 0, 0]),  # one not labelled (v=0)
        _ann(3, 2, 1, rle, [36.0, 25.0, 2, 64.0, 35.0, 1, 0, 0, 0, 40.5, 33.5, 2]),  # RLE mask
        _ann(4, 2, 2, [[5.0, 5.0, 25.0, 5.0, 25.0, 20.0, 15.0, 12.0, 5.0, 20.0]],  # concave
             [5.0, 5.0, 2, 25.0, 5.0, 2, 25.0, 20.0, 2, 5.0, 20.0, 2]),
    ]
    ls = LabelSet(categories=[_category(1, "plate"), _category(2, "bracket")], images=images, annotations=anns)
    return check(ls, Report(), "fixture")


def _by_basename(ls: LabelSet) -> dict[str, tuple[dict, list[dict]]]:
    by_image = ls.annotations_by_image()
    return {Path(im.get("source") or im["file_name"]).name: (im, by_image[im["id"]]) for im in ls.images}


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


# -- round trips -----------------------------------------------------------------------------------
@pytest.mark.parametrize("with_categories", [True, False])
def test_seg_round_trip_keeps_masks(tmp_path, with_categories):
    ls = make_labelset(tmp_path)
    out = tmp_path / "seg"
    out.mkdir()
    yolo.write(ls, out, "seg")
    back = yolo.read(out, Report(), ls.categories if with_categories else None, "seg")
    assert len(back.images) == 3 and len(back.annotations) == 4
    orig, got = _by_basename(ls), _by_basename(back)
    assert set(orig) == set(got)
    for name, (im, anns) in orig.items():
        im2, anns2 = got[name]
        assert (im2["width"], im2["height"]) == (im["width"], im["height"])
        assert im2["split"] == im.get("split", "train")
        assert len(anns2) == len(anns)
        for a, a2 in zip(anns, anns2):  # same order within an image
            iou = _iou(mask_of(a["segmentation"], im["height"], im["width"]),
                       mask_of(a2["segmentation"], im2["height"], im2["width"]))
            assert iou >= 0.98, (name, a["id"], iou)
            assert isinstance(a2["segmentation"], list) and len(a2["segmentation"]) == 1
            assert (a2["area"], a2["bbox"]) == polygon_area_bbox(a2["segmentation"], im2["height"], im2["width"])
            if with_categories:
                assert a2["category_id"] == a["category_id"]
                assert a2["keypoints"] == [0] * 12 and a2["num_keypoints"] == 0  # seg carries no keypoints
            else:
                assert "keypoints" not in a2
                assert back.categories[a2["category_id"] - 1]["name"] == \
                    {c["id"]: c["name"] for c in ls.categories}[a["category_id"]]
    if with_categories:
        assert back.categories == ls.categories
    check(back, Report(), "back")  # a valid LabelSet


@pytest.mark.parametrize("with_categories", [True, False])
def test_pose_round_trip_keeps_keypoints_and_boxes(tmp_path, with_categories):
    ls = make_labelset(tmp_path)
    out = tmp_path / "pose"
    out.mkdir()
    yolo.write(ls, out, "pose")
    back = yolo.read(out / "data.yaml", Report(), ls.categories if with_categories else None, "pose")
    assert len(back.annotations) == 4
    orig, got = _by_basename(ls), _by_basename(back)
    for name, (im, anns) in orig.items():
        _im2, anns2 = got[name]
        assert len(anns2) == len(anns)
        for a, a2 in zip(anns, anns2):
            k, k2 = np.reshape(a["keypoints"], (-1, 3)), np.reshape(a2["keypoints"], (-1, 3))
            assert np.array_equal(k[:, 2], k2[:, 2])  # same visibility, v=1 included
            assert np.abs(k[:, :2] - k2[:, :2]).max() <= 0.01
            assert np.all(k2[k2[:, 2] == 0] == 0)  # missing stays [0, 0, 0]
            assert np.abs(np.subtract(a["bbox"], a2["bbox"])).max() <= 0.01
            assert a2["area"] == pytest.approx(a2["bbox"][2] * a2["bbox"][3])
            assert a2["segmentation"] == []
            assert a2["num_keypoints"] == int((k[:, 2] > 0).sum())
    if with_categories:
        assert back.categories == ls.categories
    else:
        assert [c["name"] for c in back.categories] == ["plate", "bracket"]
        for c in back.categories:
            assert c["keypoints"] == ["kp_0", "kp_1", "kp_2", "kp_3"]
            assert c["flip_pairs"] == FLIP
    check(back, Report(), "back")


def test_written_files_and_data_yaml(tmp_path):
    ls = make_labelset(tmp_path)
    seg, pose = tmp_path / "seg", tmp_path / "pose"
    seg.mkdir(), pose.mkdir()
    yolo.write(ls, seg, "seg")
    yolo.write(ls, pose, "pose")
    doc = yaml.safe_load((seg / "data.yaml").read_text())
    assert doc == {"train": "images/train", "val": "images/val", "names": ["plate", "bracket"]}
    doc = yaml.safe_load((pose / "data.yaml").read_text())
    assert doc == {"train": "images/train", "val": "images/val", "names": ["plate", "bracket"],
                   "kpt_shape": [4, 3], "flip_idx": [1, 0, 3, 2]}
    for root in (seg, pose):
        for split, name in (("train", "a"), ("val", "b"), ("train", "c")):
            assert (root / f"images/{split}/{name}.png").read_bytes() == (tmp_path / f"src/{name}.png").read_bytes()
            assert (root / f"labels/{split}/{name}.txt").is_file()
        assert (root / "labels/train/c.txt").read_text() == ""  # background image
    lines = (pose / "labels/train/a.txt").read_text().splitlines()
    assert [len(line.split()) for line in lines] == [17, 17]
    assert lines[1].split()[0] == "1" and lines[1].split()[-3:] == ["0", "0", "0"]
    seg_lines = (seg / "labels/val/b.txt").read_text().splitlines()
    assert seg_lines[1].split()[0] == "1" and len(seg_lines[1].split()) == 11  # the concave pentagon as is


def test_only_train_split_points_val_at_train_and_reads_once(tmp_path):
    ls = make_labelset(tmp_path)
    for im in ls.images:
        im.pop("split", None)
    out = tmp_path / "out"
    out.mkdir()
    yolo.write(ls, out, "seg")
    doc = yaml.safe_load((out / "data.yaml").read_text())
    assert doc["train"] == doc["val"] == "images/train" and "test" not in doc
    back = yolo.read(out, Report(), None, "seg")
    assert len(back.images) == 3 and {im["split"] for im in back.images} == {"train"}


def test_multi_part_polygon_is_bridged_into_one_and_skips_crowd(tmp_path):
    src = _image(tmp_path / "a.png")
    small, large = [2.0, 2.0, 8.0, 2.0, 8.0, 8.0], [20.0, 20.0, 60.0, 20.0, 60.0, 50.0, 20.0, 50.0]
    crowd = {"id": 2, "image_id": 1, "category_id": 1, "segmentation": [large], "bbox": [20, 20, 40, 30],
             "area": 1200.0, "iscrowd": 1}
    ls = LabelSet(categories=[{"id": 1, "name": "p", "keypoints": []}],
                  images=[{"id": 1, "file_name": "a.png", "width": W, "height": H, "source": str(src)}],
                  annotations=[{"id": 1, "image_id": 1, "category_id": 1, "segmentation": [small, large],
                                "bbox": [2, 2, 58, 48], "area": 1218.0, "iscrowd": 0}, crowd])
    out = tmp_path / "out"
    out.mkdir()
    yolo.write(ls, out, "seg")
    back = yolo.read(out, Report(), None, "seg")
    assert len(back.annotations) == 1
    # one polygon, covering both parts: the same mask as the two-part original
    assert len(back.annotations[0]["segmentation"]) == 1
    want = mask_of([small, large], H, W)
    got = mask_of(back.annotations[0]["segmentation"], H, W)
    assert (want & got).sum() / (want | got).sum() >= 0.98
    assert abs(int(got.sum()) - int(want.sum())) <= 2  # the slit between the parts adds (almost) nothing


def test_same_basename_in_one_split_is_renamed(tmp_path):
    a1, a2 = _image(tmp_path / "x/a.png", seed=1), _image(tmp_path / "y/A.png", seed=2)
    ls = LabelSet(categories=[{"id": 1, "name": "p"}],
                  images=[{"id": 1, "file_name": "x/a.png", "width": W, "height": H, "source": str(a1)},
                          {"id": 7, "file_name": "y/A.png", "width": W, "height": H, "source": str(a2)}],
                  annotations=[])
    out = tmp_path / "out"
    out.mkdir()
    yolo.write(ls, out, "seg")
    assert (out / "images/train/a.png").read_bytes() == a1.read_bytes()
    assert (out / "images/train/A_7.png").read_bytes() == a2.read_bytes()
    assert (out / "labels/train/A_7.txt").is_file()


# -- hand-written fixtures -------------------------------------------------------------------------
def _yolo_dir(root: Path, doc: dict, labels: dict[str, str], yaml_name: str = "data.yaml") -> Path:
    """A YOLO dataset: `labels` maps 'split/stem' to label text; each gets an 80x60 PNG."""
    (root / "images/val").mkdir(parents=True, exist_ok=True)  # may stay empty
    (root / yaml_name).write_text(yaml.safe_dump(doc, sort_keys=False))
    for key, text in labels.items():
        split, stem = key.split("/")
        _image(root / "images" / split / f"{stem}.png")
        if text is not None:
            (root / "labels" / split).mkdir(parents=True, exist_ok=True)
            (root / "labels" / split / f"{stem}.txt").write_text(text)
    return root


SEG_DOC = {"path": ".", "train": "images/train", "val": "images/val", "names": {0: "plate", 1: "bracket"}}
POSE_DOC = {"train": "images/train", "val": "images/val", "names": ["plate"], "kpt_shape": [3, 3],
            "flip_idx": [1, 0, 2]}


def test_hand_written_seg_reads_exact_pixels(tmp_path):
    root = _yolo_dir(tmp_path / "ds", SEG_DOC, {"train/img_1": "\n1 0.25 0.5 0.75 0.5 0.5 1.0\n\n",
                                                "val/img_2": None}, yaml_name="dataset.yaml")
    ls = yolo.read(root, Report(), None, "seg")
    assert [c["name"] for c in ls.categories] == ["plate", "bracket"]
    assert [(im["file_name"], im["split"], im["width"], im["height"]) for im in ls.images] == \
        [("images/train/img_1.png", "train", 80, 60), ("images/val/img_2.png", "val", 80, 60)]
    assert ls.images[0]["source"] == str((root / "images/train/img_1.png").absolute())
    (a,) = ls.annotations
    assert a["image_id"] == 1 and a["category_id"] == 2 and a["iscrowd"] == 0
    assert a["segmentation"] == [[20.0, 30.0, 60.0, 30.0, 40.0, 60.0]]
    area, bbox = polygon_area_bbox(a["segmentation"], 60, 80)
    assert (a["area"], a["bbox"]) == (area, bbox)
    assert bbox == [20.0, 30.0, 40.0, 29.0] and 590 <= area <= 630  # pycocotools rasterised


def test_hand_written_pose_reads_exact_pixels(tmp_path):
    line = "0 0.5 0.5 0.25 0.5 0.25 0.5 2 0.75 0.25 1 0 0 0\n"
    root = _yolo_dir(tmp_path / "ds", POSE_DOC, {"train/img_1": line})
    ls = yolo.read(root / "data.yaml", Report(), None, "pose")
    (cat,) = ls.categories
    assert cat["keypoints"] == ["kp_0", "kp_1", "kp_2"] and cat["flip_pairs"] == [[1, 2]]
    (a,) = ls.annotations
    assert a["bbox"] == [30.0, 15.0, 20.0, 30.0] and a["area"] == 600.0 and a["segmentation"] == []
    assert a["keypoints"] == [20.0, 30.0, 2, 60.0, 15.0, 1, 0, 0, 0] and a["num_keypoints"] == 2
    cats = [{"id": 5, "name": "plate", "keypoints": ["a", "b", "c"], "skeleton": [[1, 2]], "flip_pairs": [[1, 2]]}]
    ls = yolo.read(root, Report(), cats, "pose")
    assert ls.categories == cats and ls.annotations[0]["category_id"] == 5


def test_hand_written_pose_two_value_keypoints(tmp_path):
    doc = {"train": "images/train", "val": "images/train", "names": ["p"], "kpt_shape": [2, 2]}
    root = _yolo_dir(tmp_path / "ds", doc, {"train/img_1": "0 0.5 0.5 0.5 0.5 0.1 0.2 0 0\n"})
    ls = yolo.read(root, Report(), None, "pose")
    assert ls.annotations[0]["keypoints"] == [8.0, 12.0, 2, 0, 0, 0]
    assert "flip_pairs" not in ls.categories[0]


# -- bad input -------------------------------------------------------------------------------------
GOOD_SEG = "0 0.1 0.1 0.3 0.1 0.3 0.3\n"
GOOD_POSE = "0 0.5 0.5 0.2 0.2 0.4 0.4 2 0.6 0.4 2 0.5 0.6 0\n"


@pytest.mark.parametrize("task, bad_line, field", [
    ("seg", "2 0.1 0.1 0.3 0.1 0.3 0.3", "class"),
    ("seg", "-1 0.1 0.1 0.3 0.1 0.3 0.3", "class"),
    ("seg", "0.5 0.1 0.1 0.3 0.1 0.3 0.3", "class"),
    ("seg", "0 0.1 0.1 0.3 0.1 0.3", "polygon"),  # odd number of values
    ("seg", "0 0.1 0.1 0.3 0.1", "polygon"),  # 2 points
    ("seg", "0 0.1 0.1 1.2 0.1 0.3 0.3", "polygon"),  # outside [0, 1]
    ("seg", "0 0.1 0.1 0.3 -0.01 0.3 0.3", "polygon"),
    ("seg", "0 0.1 abc 0.3 0.1 0.3 0.3", "values"),
    ("pose", "0 0.5 0.5 0.2 0.2 0.4 0.4 2 0.6 0.4 2", "keypoints"),  # 2 keypoints for kpt_shape [3, 3]
    ("pose", "0 0.5 0.5 0.2 0.2 0.4 0.4 2 0.6 0.4 2 0.5 0.6 0 0.1", "keypoints"),
    ("pose", "0 0.5 1.5 0.2 0.2 0.4 0.4 2 0.6 0.4 2 0.5 0.6 0", "bbox"),
    ("pose", "0 0.5 0.5 0.2 0.2 0.4 1.4 2 0.6 0.4 2 0.5 0.6 0", "keypoints"),
    ("pose", "0 0.5 0.5 0.2 0.2 0.4 0.4 3 0.6 0.4 2 0.5 0.6 0", "keypoints"),  # visibility 3
    ("pose", "1 0.5 0.5 0.2 0.2 0.4 0.4 2 0.6 0.4 2 0.5 0.6 0", "class"),
])
def test_bad_label_line(tmp_path, task, bad_line, field):
    doc = {**SEG_DOC, "names": ["plate", "bracket"]} if task == "seg" else POSE_DOC
    good = GOOD_SEG if task == "seg" else GOOD_POSE
    root = _yolo_dir(tmp_path / "ds", doc, {"train/img_7": good + bad_line + "\n"})
    label = root / "labels/train/img_7.txt"
    with pytest.raises(InputError) as exc:
        yolo.read(root, Report(), None, task)
    assert exc.value.file == str(label) and exc.value.field == field
    assert "line 2 of labels/train/img_7.txt" in str(exc.value)
    report = Report(lenient=True)
    ls = yolo.read(root, report, None, task)
    assert [(p.file, p.record, p.field) for p in report.problems] == \
        [(str(label), "line 2 of labels/train/img_7.txt", field)]
    assert len(ls.images) == 1 and len(ls.annotations) == 1  # the bad line dropped, the good one kept


def test_label_file_without_image(tmp_path):
    root = _yolo_dir(tmp_path / "ds", SEG_DOC, {"train/img_1": GOOD_SEG})
    ghost = root / "labels/train/ghost.txt"
    ghost.write_text(GOOD_SEG)
    with pytest.raises(InputError) as exc:
        yolo.read(root, Report(), None, "seg")
    assert exc.value.file == str(ghost) and exc.value.field == "image"
    report = Report(lenient=True)
    ls = yolo.read(root, report, None, "seg")
    assert [(p.file, p.field) for p in report.problems] == [(str(ghost), "image")]
    assert len(ls.images) == 1 and len(ls.annotations) == 1


def test_unreadable_image(tmp_path):
    root = _yolo_dir(tmp_path / "ds", SEG_DOC, {"train/img_1": GOOD_SEG, "train/img_2": GOOD_SEG})
    broken = root / "images/train/img_2.png"
    broken.write_bytes(b"not a png")
    with pytest.raises(InputError) as exc:
        yolo.read(root, Report(), None, "seg")
    assert exc.value.file == str(broken) and exc.value.field == "image"
    report = Report(lenient=True)
    ls = yolo.read(root, report, None, "seg")
    assert [(p.file, p.field) for p in report.problems] == [(str(broken), "image")]  # its label file: no orphan
    assert [im["file_name"] for im in ls.images] == ["images/train/img_1.png"] and len(ls.annotations) == 1


@pytest.mark.parametrize("lenient", [False, True])
@pytest.mark.parametrize("case, field", [
    ("no_yaml", "data.yaml"),
    ("no_names", "names"),
    ("names_gap", "names"),
    ("bad_yaml", None),
    ("pose_no_kpt_shape", "kpt_shape"),
    ("pose_bad_flip_idx", "flip_idx"),
    ("seg_of_pose_dataset", "kpt_shape"),
    ("unknown_category", "names[1]"),
    ("category_kp_count", "kpt_shape"),
    ("missing_split_folder", "val"),
])
def test_bad_dataset_raises_even_when_lenient(tmp_path, case, field, lenient):
    task = "pose" if case.startswith("pose") or case == "category_kp_count" else "seg"
    doc = dict(POSE_DOC if task == "pose" or case == "seg_of_pose_dataset" else SEG_DOC)
    cats = None
    if case == "no_names":
        del doc["names"]
    elif case == "names_gap":
        doc["names"] = {0: "a", 2: "b"}
    elif case == "pose_no_kpt_shape":
        del doc["kpt_shape"]
    elif case == "pose_bad_flip_idx":
        doc["flip_idx"] = [1, 2, 0]
    elif case == "unknown_category":
        cats = [{"id": 1, "name": "plate"}]
    elif case == "category_kp_count":
        cats = [{"id": 1, "name": "plate", "keypoints": ["a", "b"]}]
    elif case == "missing_split_folder":
        doc["val"] = "images/nowhere"
    root = _yolo_dir(tmp_path / "ds", doc, {"train/img_1": ""})
    yaml_path = root / "data.yaml"
    if case == "no_yaml":
        yaml_path.unlink()
    elif case == "bad_yaml":
        yaml_path.write_text("names: [a, b\ntrain: images/train\n")
    with pytest.raises(InputError) as exc:
        yolo.read(root, Report(lenient=lenient), cats, task)
    assert exc.value.file == str(root if case == "no_yaml" else yaml_path)
    assert exc.value.field == field


# -- writer refusals -------------------------------------------------------------------------------
def test_pose_write_needs_one_keypoint_layout(tmp_path):
    ls = make_labelset(tmp_path)
    ls.categories[1]["keypoints"] = ["a", "b", "c"]
    ls.categories[1]["flip_pairs"] = []
    with pytest.raises(InputError, match="'bracket' has 3 keypoints") as exc:
        yolo.write(ls, tmp_path / "out", "pose")
    assert exc.value.field == "categories[1].keypoints"
    ls = make_labelset(tmp_path)
    ls.categories[1]["flip_pairs"] = [[1, 4]]
    with pytest.raises(InputError, match="'bracket'") as exc:
        yolo.write(ls, tmp_path / "out", "pose")
    assert exc.value.field == "categories[1].flip_pairs"
    ls = make_labelset(tmp_path)
    for c in ls.categories:
        c["keypoints"], c["flip_pairs"] = [], []
    with pytest.raises(InputError, match="no category has keypoints"):
        yolo.write(ls, tmp_path / "out", "pose")


def test_write_rejects_unknown_split(tmp_path):
    ls = make_labelset(tmp_path)
    ls.images[1]["split"] = "holdout"
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match="holdout") as exc:
        yolo.write(ls, out, "seg")
    assert exc.value.field == "split"
