"""LabelMe reader and writer (binpick_cli.formats.labelme): exact instances from hand-made JSONs,
group_id and point-in-polygon attachment, label-only reading, write -> read round trips, and every
bad-input case in strict and lenient mode."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from binpick_cli.errors import InputError
from binpick_cli.formats import categories as categories_fmt
from binpick_cli.formats import labelme
from binpick_cli.formats.label_set import LabelSet, Report, check, mask_of
from label_asserts import assert_same_instances

H, W = 48, 64
KP = ["corner_1", "corner_2", "corner_3", "corner_4"]
QUAD = [[10, 10], [30, 12], [28, 26], [8, 24]]


@pytest.fixture
def cats() -> list[dict]:
    doc = {"schema": "binpick.categories", "schema_version": 1,
           "categories": [{"name": "usb_pack_front", "keypoints": list(KP)}]}
    return categories_fmt.validate(doc, "cats.yaml")


def _png(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 2] = 90
    cv2.imwrite(str(path), img)


def _shape(label, points, shape_type="polygon", group_id=None, **extra):
    return {"label": label, "points": points, "group_id": group_id, "description": "", "shape_type": shape_type,
            "flags": {}, **extra}


def _doc(image: str, shapes: list) -> dict:
    return {"version": "5.4.1", "flags": {}, "shapes": shapes, "imagePath": image, "imageData": None,
            "imageHeight": H, "imageWidth": W}


def _docs() -> dict[str, dict]:
    """a.json: a quadrilateral with 3 corners by point-in-polygon (one as "<category>/<kp>"), a
    rectangle with corner_4 attached by group_id although it lies outside it; sub/b.json: a big
    polygon holding a small rectangle, and a point in each (the smaller containing one wins)."""
    a = _doc("a.png", [
        _shape("corner_1", [[10, 10]], "point"),
        _shape("usb_pack_front", QUAD),
        _shape("usb_pack_front/corner_2", [[30, 12]], "point"),
        _shape("corner_3", [[28.5, 25.5]], "point"),
        _shape("usb_pack_front", [[55, 25], [40, 5]], "rectangle", group_id=7),
        _shape("corner_4", [[58, 30]], "point", group_id=7),
    ])
    b = _doc("../../imgs/b.png", [
        _shape("corner_1", [[25, 25]], "point"),
        _shape("usb_pack_front", [[2, 2], [60, 2], [60, 45], [2, 45]]),
        _shape("usb_pack_front", [[20, 20], [30, 30]], "rectangle"),
        _shape("corner_1", [[5, 5]], "point"),
    ])
    return {"a.json": a, "sub/b.json": b}


def _write(root: Path, docs: dict[str, dict], images: bool = True) -> Path:
    for name, doc in docs.items():
        p = root / "labels" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(doc))
        if images:
            img = (p.parent / doc["imagePath"]).resolve()
            if not img.exists():
                _png(img)
    return root / "labels"


def _coco_area_bbox(poly):
    rle = mask_utils.merge(mask_utils.frPyObjects([poly], H, W))
    return float(mask_utils.area(rle)), [float(v) for v in mask_utils.toBbox(rle)]


def _flat(points):
    return [float(v) for p in points for v in p]


def test_read_exact_instances(tmp_path, cats):
    src = _write(tmp_path, _docs())
    report = Report()
    ls = labelme.read(src, report, cats)
    assert report.problems == []
    assert [(im["id"], im["file_name"], im["width"], im["height"]) for im in ls.images] == [
        (1, "a.png", W, H), (2, "b.png", W, H)]  # b.png lies outside src: its basename
    assert ls.images[1]["source"] == str((tmp_path / "imgs" / "b.png").resolve())
    a = ls.annotations
    assert [(x["id"], x["image_id"], x["category_id"], x["iscrowd"]) for x in a] == [
        (1, 1, 1, 0), (2, 1, 1, 0), (3, 2, 1, 0), (4, 2, 1, 0)]
    quad, rect = _flat(QUAD), _flat([[40, 5], [55, 5], [55, 25], [40, 25]])
    assert a[0]["segmentation"] == [quad] and a[1]["segmentation"] == [rect]
    for ann, poly in ((a[0], quad), (a[1], rect)):
        area, bbox = _coco_area_bbox(poly)
        assert ann["area"] == area and ann["bbox"] == bbox
    assert a[0]["keypoints"] == [10, 10, 2, 30, 12, 2, 28.5, 25.5, 2, 0, 0, 0] and a[0]["num_keypoints"] == 3
    assert a[1]["keypoints"] == [0, 0, 0, 0, 0, 0, 0, 0, 0, 58, 30, 2]  # by group_id, outside the box
    assert a[2]["keypoints"][:3] == [5, 5, 2] and a[3]["keypoints"][:3] == [25, 25, 2]
    assert check(ls, Report(), src).annotations == ls.annotations


def test_label_only_and_no_categories(tmp_path):
    """Sizes come from the JSON, so no image file is needed; without categories, they are built
    from the instance labels and keypoints are refused."""
    docs = _docs()
    for d in docs.values():
        d["shapes"] = [s for s in d["shapes"] if s["shape_type"] != "point"]
    docs["sub/b.json"]["shapes"][0]["label"] = "bin_wall"
    src = _write(tmp_path, docs, images=False)
    ls = labelme.read(src, Report(), None)
    assert [(c["id"], c["name"]) for c in ls.categories] == [(1, "bin_wall"), (2, "usb_pack_front")]
    assert [a["category_id"] for a in ls.annotations] == [2, 2, 1, 2]
    assert check(ls, Report(), src, check_images=False).images == ls.images
    with pytest.raises(InputError, match="categories file"):
        labelme.read(_write(tmp_path / "kp", _docs(), images=False), Report(), None)


def test_mask_and_circle_shapes(tmp_path, cats):
    crop = np.zeros((6, 8), np.uint8)
    crop[1:5, 2:7] = 255
    ok, png = cv2.imencode(".png", crop)
    b64 = base64.b64encode(png.tobytes()).decode("ascii")
    doc = _doc("a.png", [_shape("usb_pack_front", [[10, 20], [17, 25]], "mask", mask=b64),
                         _shape("usb_pack_front", [[40, 20], [46, 20]], "circle")])
    ls = labelme.read(_write(tmp_path, {"a.json": doc}), Report(), cats)
    m = mask_of(ls.annotations[0]["segmentation"], H, W)
    expected = np.zeros((H, W), bool)
    expected[21:25, 12:17] = True
    assert np.array_equal(m, expected) and ls.annotations[0]["area"] == 20
    assert ls.annotations[0]["bbox"] == [12, 21, 5, 4]
    assert abs(ls.annotations[1]["area"] - np.pi * 36) < 6


def test_round_trip(tmp_path, cats):
    ls = labelme.read(_write(tmp_path / "src", _docs()), Report(), cats)
    out = tmp_path / "out"
    out.mkdir()
    labelme.write(ls, out)
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "a.png", "b.json", "b.png"]
    doc = json.loads((out / "a.json").read_text())
    assert doc["version"] == "5.4.1" and doc["imageData"] is None and doc["imagePath"] == "a.png"
    assert [(s["shape_type"], s["group_id"]) for s in doc["shapes"]] == [
        ("polygon", 1), ("point", 1), ("point", 1), ("point", 1), ("polygon", 2), ("point", 2)]
    back = labelme.read(out, Report(), cats)
    assert_same_instances(ls, back, H, W)
    assert [a["segmentation"] for a in back.annotations] == [a["segmentation"] for a in ls.annotations]


def test_round_trip_rle_and_multipart(tmp_path, cats):
    src = tmp_path / "src"
    _png(src / "a.png")
    disk = np.zeros((H, W), np.uint8)
    cv2.circle(disk, (20, 24), 12, 1, -1)
    rle = mask_utils.encode(np.asfortranarray(disk))
    ls = LabelSet(
        categories=cats,
        images=[{"id": 1, "file_name": "rgb/a.png", "width": W, "height": H, "source": str(src / "a.png")}],
        annotations=[
            {"id": 1, "image_id": 1, "category_id": 1, "iscrowd": 0,
             "segmentation": {"size": [H, W], "counts": rle["counts"].decode("ascii")},
             "keypoints": [8.25, 12.5, 2, 32.0, 12.0, 1, 0, 0, 0, 3.0, 40.0, 2]},
            {"id": 2, "image_id": 1, "category_id": 1, "iscrowd": 0,
             "segmentation": [[40, 5, 60, 5, 60, 15, 40, 15], [40, 30, 60, 30, 60, 44, 40, 44]],
             "keypoints": [50, 20, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0]},
        ])
    out = tmp_path / "out"
    out.mkdir()
    labelme.write(ls, out)
    back = labelme.read(out, Report(), cats)
    assert len(back.annotations) == 2 and len(back.annotations[1]["segmentation"]) == 2
    assert_same_instances(ls, back, H, W)


# --- bad input: each case names the file and the field; lenient drops the record ---------------

TRI = 6  # index of a triangle appended to a.json's shapes, the target of instance-level cases


def _shapes(docs):
    return docs["a.json"]["shapes"]


def _bad_few_points(docs):
    _shapes(docs)[TRI]["points"] = [[2, 30], [12, 30]]


def _bad_outside_x(docs):
    _shapes(docs)[TRI]["points"][1] = [65.5, 30]


def _bad_outside_y(docs):
    _shapes(docs)[TRI]["points"][2] = [7, 50]


def _bad_category(docs):
    _shapes(docs)[TRI]["label"] = "banana"


def _bad_shape_type(docs):
    _shapes(docs)[TRI]["shape_type"] = "linestrip"


def _bad_number(docs):
    _shapes(docs)[TRI]["points"][0] = [2, "30"]


def _bad_keypoint_name(docs):
    _shapes(docs)[0]["label"] = "corner_9"


def _bad_keypoint_of_category(docs):
    _shapes(docs)[0]["label"] = "usb_pack_front/corner_9"


def _bad_point_nowhere(docs):
    _shapes(docs)[0]["points"] = [[35, 40]]


def _bad_twice(docs):
    _shapes(docs).append(_shape("corner_1", [[12, 14]], "point"))


def _bad_group(docs):
    _shapes(docs)[5]["group_id"] = 8


QUAD_KPS = [10, 10, 2, 30, 12, 2, 28.5, 25.5, 2, 0, 0, 0]
NO_C1 = [0, 0, 0] + QUAD_KPS[3:]
BAD = [
    # mutate, field, record, annotations left in lenient mode, keypoints of the quadrilateral
    (_bad_few_points, "shapes[6].points", "shape 6 of a.json", 4, QUAD_KPS),
    (_bad_outside_x, "shapes[6].points", "shape 6 of a.json", 4, QUAD_KPS),
    (_bad_outside_y, "shapes[6].points", "shape 6 of a.json", 4, QUAD_KPS),
    (_bad_category, "shapes[6].label", "shape 6 of a.json", 4, QUAD_KPS),
    (_bad_shape_type, "shapes[6].shape_type", "shape 6 of a.json", 4, QUAD_KPS),
    (_bad_number, "shapes[6].points", "shape 6 of a.json", 4, QUAD_KPS),
    (_bad_keypoint_name, "shapes[0].label", "shape 0 of a.json", 5, NO_C1),
    (_bad_keypoint_of_category, "shapes[0].label", "shape 0 of a.json", 5, NO_C1),
    (_bad_point_nowhere, "shapes[0].points", "shape 0 of a.json", 5, NO_C1),
    (_bad_twice, "shapes[7].label", "shape 7 of a.json", 5, QUAD_KPS),
    (_bad_group, "shapes[5].group_id", "shape 5 of a.json", 5, QUAD_KPS),
]


@pytest.mark.parametrize("mutate,field,record,n_left,kps", BAD, ids=[b[0].__name__ for b in BAD])
def test_bad_input(tmp_path, cats, mutate, field, record, n_left, kps):
    docs = _docs()
    _shapes(docs).append(_shape("usb_pack_front", [[2, 30], [12, 30], [7, 44]]))
    assert len(labelme.read(_write(tmp_path / "good", docs), Report(), cats).annotations) == 5
    mutate(docs)
    src = _write(tmp_path / "bad", docs)
    path = src / "a.json"
    with pytest.raises(InputError) as exc:
        labelme.read(src, Report(), cats)
    assert str(exc.value).startswith(f"{path}: {field}: {record}: ")
    report = Report(lenient=True)
    ls = labelme.read(src, report, cats)
    assert [(p.file, p.record, p.field) for p in report.problems] == [(str(path), record, field)]
    assert len(ls.annotations) == n_left
    assert ls.annotations[0]["keypoints"] == kps


def test_bad_json_and_header(tmp_path, cats):
    src = _write(tmp_path, _docs())
    (src / "a.json").write_text('{"shapes": [')
    with pytest.raises(InputError, match="not valid JSON") as exc:
        labelme.read(src, Report(), cats)
    assert str(src / "a.json") in str(exc.value)
    report = Report(lenient=True)
    ls = labelme.read(src, report, cats)
    assert [p.file for p in report.problems] == [str(src / "a.json")]
    assert [im["file_name"] for im in ls.images] == ["b.png"] and len(ls.annotations) == 2
    for key, value in (("imageWidth", "64"), ("imagePath", None), ("shapes", {})):
        d = _doc("a.png", [])
        d[key] = value
        (src / "a.json").write_text(json.dumps(d))
        with pytest.raises(InputError, match=rf"a.json: {key}: "):
            labelme.read(src, Report(), cats)


def test_no_json(tmp_path, cats):
    with pytest.raises(InputError, match="no LabelMe"):
        labelme.read(tmp_path, Report(), cats)
