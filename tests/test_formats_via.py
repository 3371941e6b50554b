"""VIA 2.x reader and writer (binpick_cli.formats.via): exact instances from a hand-made project,
VIA 1.x / plain export forms, write -> read round trips, and every bad-input case in strict and
lenient mode."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from binpick_cli.errors import InputError
from binpick_cli.formats import categories as categories_fmt
from binpick_cli.formats import via
from binpick_cli.formats.label_set import LabelSet, Report, check, mask_of
from label_asserts import assert_same_instances

H, W = 48, 64
KP = ["corner_1", "corner_2", "corner_3", "corner_4"]


@pytest.fixture
def cats() -> list[dict]:
    doc = {"schema": "binpick.categories", "schema_version": 1,
           "categories": [{"name": "usb_pack_front", "keypoints": list(KP)}]}
    return categories_fmt.validate(doc, "cats.yaml")


def _png(path: Path) -> None:
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 1] = 80
    cv2.imwrite(str(path), img)


def _poly(xs, ys, cls="usb_pack_front", **attrs):
    return {"shape_attributes": {"name": "polygon", "all_points_x": list(xs), "all_points_y": list(ys)},
            "region_attributes": {"class": cls, **attrs}}


def _point(x, y, **attrs):
    return {"shape_attributes": {"name": "point", "cx": x, "cy": y}, "region_attributes": attrs}


QUAD_X, QUAD_Y = [10, 30, 28, 8], [10, 12, 26, 24]


def _project() -> dict:
    """img_001: a quadrilateral with 3 of 4 corners (three ways of naming a keypoint), a rect
    (checkbox-style class) with corner_4; img_002: a big polygon holding a small rect, and a
    point in each (the smaller containing instance wins)."""
    r1 = [
        _poly(QUAD_X, QUAD_Y),
        _point(10, 10, keypoint="corner_1"),
        _point(30, 12, **{"class": "usb_pack_front:corner_2"}),
        _point(28.5, 25.5, label="corner_3"),
        {"shape_attributes": {"name": "rect", "x": 40, "y": 5, "width": 15, "height": 20},
         "region_attributes": {"class": {"usb_pack_front": True, "other": False}}},
        _point(50, 20, **{"class": "usb_pack_front", "keypoint": "corner_4"}),
    ]
    r2 = [
        _point(25, 25, keypoint="corner_1"),
        _poly([2, 60, 60, 2], [2, 2, 45, 45]),
        {"shape_attributes": {"name": "rect", "x": 20, "y": 20, "width": 10, "height": 10},
         "region_attributes": {"label": "usb_pack_front"}},
        _point(5, 5, keypoint="corner_1"),
    ]
    meta = {"img_001.png123": {"filename": "img_001.png", "size": 123, "regions": r1, "file_attributes": {}},
            "img_002.png456": {"filename": "img_002.png", "size": 456, "regions": r2, "file_attributes": {}}}
    return {"_via_settings": {"core": {"default_filepath": ""}}, "_via_img_metadata": meta,
            "_via_attributes": {"region": {}, "file": {}}, "_via_data_format_version": "2.0.10",
            "_via_image_id_list": list(meta)}


def _write_project(folder: Path, doc: dict, name: str = "labels.json") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for f in ("img_001.png", "img_002.png"):
        if not (folder / f).exists():
            _png(folder / f)
    (folder / name).write_text(json.dumps(doc))
    return folder / name


def _coco_area_bbox(poly):
    rle = mask_utils.merge(mask_utils.frPyObjects([poly], H, W))
    return float(mask_utils.area(rle)), [float(v) for v in mask_utils.toBbox(rle)]


def _flat(xs, ys):
    return [float(v) for p in zip(xs, ys) for v in p]


def test_read_exact_instances(tmp_path, cats):
    path = _write_project(tmp_path / "via", _project())
    report = Report()
    ls = via.read(path, report, cats)
    assert report.problems == []
    assert [c["name"] for c in ls.categories] == ["usb_pack_front"] and ls.categories[0]["keypoints"] == KP
    assert [(im["id"], im["file_name"], im["width"], im["height"]) for im in ls.images] == [
        (1, "img_001.png", W, H), (2, "img_002.png", W, H)]
    assert ls.images[0]["source"] == str((tmp_path / "via" / "img_001.png").resolve())
    a = ls.annotations
    assert [(x["id"], x["image_id"], x["category_id"], x["iscrowd"]) for x in a] == [
        (1, 1, 1, 0), (2, 1, 1, 0), (3, 2, 1, 0), (4, 2, 1, 0)]
    quad = _flat(QUAD_X, QUAD_Y)
    rect = _flat([40, 55, 55, 40], [5, 5, 25, 25])
    assert a[0]["segmentation"] == [quad] and a[1]["segmentation"] == [rect]
    for ann, poly in ((a[0], quad), (a[1], rect)):
        area, bbox = _coco_area_bbox(poly)
        assert ann["area"] == area and ann["bbox"] == bbox
    # keypoints in category order; corner_4 missing -> v=0, x=y=0
    assert a[0]["keypoints"] == [10, 10, 2, 30, 12, 2, 28.5, 25.5, 2, 0, 0, 0] and a[0]["num_keypoints"] == 3
    assert a[1]["keypoints"] == [0, 0, 0, 0, 0, 0, 0, 0, 0, 50, 20, 2] and a[1]["num_keypoints"] == 1
    # img_002: the point in both instances goes to the smaller (the rect)
    big, small = a[2], a[3]
    assert big["segmentation"] == [_flat([2, 60, 60, 2], [2, 2, 45, 45])]
    assert big["keypoints"][:3] == [5, 5, 2] and small["keypoints"][:3] == [25, 25, 2]
    assert check(ls, Report(), path).annotations == ls.annotations  # passes the shared checks


def test_folder_source_and_via1_export(tmp_path, cats):
    """A folder with one JSON (plus a binpick meta.json), VIA 1.x regions keyed by index."""
    doc = _project()
    export = {}
    for key, entry in doc["_via_img_metadata"].items():
        export[key] = dict(entry, regions={str(k): r for k, r in enumerate(entry["regions"])})
    folder = tmp_path / "v1"
    _write_project(folder, export, "via_export_json.json")
    (folder / "meta.json").write_text(json.dumps({"schema": "binpick.meta", "schema_version": 1}))
    ls = via.read(folder, Report(), cats)
    ref = via.read(_write_project(tmp_path / "v2", doc), Report(), cats)
    assert ls.annotations == ref.annotations
    (folder / "other.json").write_text("{}")
    with pytest.raises(InputError, match="exactly one"):
        via.read(folder, Report(), cats)


def test_without_categories(tmp_path):
    doc = _project()
    for entry in doc["_via_img_metadata"].values():
        entry["regions"] = [r for r in entry["regions"] if r["shape_attributes"]["name"] != "point"]
    doc["_via_img_metadata"]["img_002.png456"]["regions"][0]["region_attributes"]["class"] = "bin_wall"
    ls = via.read(_write_project(tmp_path, doc), Report(), None)
    assert [(c["id"], c["name"], c["keypoints"]) for c in ls.categories] == [
        (1, "bin_wall", []), (2, "usb_pack_front", [])]
    assert [a["category_id"] for a in ls.annotations] == [2, 2, 1, 2]
    assert all(a["keypoints"] == [] and a["num_keypoints"] == 0 for a in ls.annotations)
    # keypoints need a categories file
    with pytest.raises(InputError, match="categories file"):
        via.read(_write_project(tmp_path / "kp", _project()), Report(), None)


def test_round_trip(tmp_path, cats):
    ls = via.read(_write_project(tmp_path / "src", _project()), Report(), cats)
    out = tmp_path / "out"
    out.mkdir()
    via.write(ls, out)
    assert sorted(p.name for p in out.iterdir()) == ["img_001.png", "img_002.png", "via_project.json"]
    doc = json.loads((out / "via_project.json").read_text())
    assert set(doc["_via_attributes"]["region"]) == {"class", "keypoint", "instance"}
    back = via.read(out, Report(), cats)
    assert_same_instances(ls, back, H, W)
    assert [a["segmentation"] for a in back.annotations] == [a["segmentation"] for a in ls.annotations]


def _disk_mask(cx, cy, r):
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (cx, cy), r, 1, -1)
    return m


def test_round_trip_rle_and_multipart(tmp_path, cats):
    """RLE masks become (approximate) polygons; a two-part instance stays one instance; keypoints
    outside the visible mask stay attached (the instance attribute)."""
    src = tmp_path / "src"
    src.mkdir()
    _png(src / "a.png")
    rle = mask_utils.encode(np.asfortranarray(_disk_mask(20, 24, 12)))
    rle = {"size": [H, W], "counts": rle["counts"].decode("ascii")}
    ls = LabelSet(
        categories=cats,
        images=[{"id": 1, "file_name": "rgb/a.png", "width": W, "height": H, "source": str(src / "a.png")}],
        annotations=[
            {"id": 1, "image_id": 1, "category_id": 1, "segmentation": rle, "iscrowd": 0,
             "keypoints": [8.25, 12.5, 2, 32.0, 12.0, 1, 0, 0, 0, 3.0, 40.0, 2]},
            {"id": 2, "image_id": 1, "category_id": 1, "iscrowd": 0,
             "segmentation": [[40, 5, 60, 5, 60, 15, 40, 15], [40, 30, 60, 30, 60, 44, 40, 44]],
             "keypoints": [50, 20, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0]},
        ])
    out = tmp_path / "out"
    out.mkdir()
    via.write(ls, out)
    back = via.read(out / "via_project.json", Report(), cats)
    assert len(back.annotations) == 2
    assert_same_instances(ls, back, H, W)
    assert back.annotations[1]["segmentation"] == [[float(v) for v in p] for p in ls.annotations[1]["segmentation"]]


def test_rle_to_polygons_accuracy():
    for m in (_disk_mask(30, 20, 9), np.pad(np.ones((10, 20), np.uint8), ((10, 28), (10, 34)))):
        polys = via.mask_polygons(m.astype(bool))
        back = mask_of([p.ravel().tolist() for p in polys], H, W)
        assert (back & (m > 0)).sum() / (back | (m > 0)).sum() >= 0.98


# --- bad input: each case names the file and the field; lenient drops the record ---------------

def _regions(doc, img="img_001.png123"):
    return doc["_via_img_metadata"][img]["regions"]


TRI = 6  # index of the triangle appended to img_001's regions, the target of instance-level cases


def _bad_few_points(doc):
    _regions(doc)[TRI]["shape_attributes"].update(all_points_x=[2, 12], all_points_y=[30, 30])


def _bad_outside_x(doc):
    _regions(doc)[TRI]["shape_attributes"]["all_points_x"][1] = 66.5


def _bad_outside_y(doc):
    _regions(doc)[TRI]["shape_attributes"]["all_points_y"][2] = -3


def _bad_category(doc):
    _regions(doc)[TRI]["region_attributes"]["class"] = "banana"


def _bad_shape(doc):
    _regions(doc)[TRI]["shape_attributes"]["name"] = "polyline"


def _bad_number(doc):
    _regions(doc)[TRI]["shape_attributes"]["all_points_y"][1] = None


def _bad_keypoint_name(doc):
    _regions(doc)[1]["region_attributes"]["keypoint"] = "corner_9"


def _bad_point_nowhere(doc):
    _regions(doc)[1]["shape_attributes"].update(cx=35, cy=40)


def _bad_twice(doc):
    _regions(doc).append(_point(12, 14, keypoint="corner_1"))


QUAD_KPS = [10, 10, 2, 30, 12, 2, 28.5, 25.5, 2, 0, 0, 0]
NO_C1 = [0, 0, 0] + QUAD_KPS[3:]
BAD = [
    # mutate, field, record, annotations left in lenient mode, keypoints of the quadrilateral then
    (_bad_few_points, "shape_attributes.all_points_x", "region 6 of img_001.png", 4, QUAD_KPS),
    (_bad_outside_x, "shape_attributes.all_points_x", "region 6 of img_001.png", 4, QUAD_KPS),
    (_bad_outside_y, "shape_attributes.all_points_y", "region 6 of img_001.png", 4, QUAD_KPS),
    (_bad_category, "region_attributes.class", "region 6 of img_001.png", 4, QUAD_KPS),
    (_bad_shape, "shape_attributes.name", "region 6 of img_001.png", 4, QUAD_KPS),
    (_bad_number, "shape_attributes.all_points_y", "region 6 of img_001.png", 4, QUAD_KPS),
    (_bad_keypoint_name, "region_attributes.keypoint", "region 1 of img_001.png", 5, NO_C1),
    (_bad_point_nowhere, "shape_attributes.cx", "region 1 of img_001.png", 5, NO_C1),
    (_bad_twice, "region_attributes.keypoint", "region 7 of img_001.png", 5, QUAD_KPS),
]


@pytest.mark.parametrize("mutate,field,record,n_left,kps", BAD, ids=[b[0].__name__ for b in BAD])
def test_bad_input(tmp_path, cats, mutate, field, record, n_left, kps):
    doc = _project()
    _regions(doc).append(_poly([2, 12, 7], [30, 30, 44]))
    assert len(via.read(_write_project(tmp_path / "good", doc), Report(), cats).annotations) == 5
    mutate(doc)
    path = _write_project(tmp_path / "bad", doc)
    with pytest.raises(InputError) as exc:
        via.read(path, Report(), cats)
    assert str(exc.value).startswith(f"{path}: {field}: {record}: ")
    report = Report(lenient=True)
    ls = via.read(path, report, cats)
    assert [(p.file, p.record, p.field) for p in report.problems] == [(str(path), record, field)]
    assert len(ls.annotations) == n_left
    assert ls.annotations[0]["keypoints"] == kps


def test_bad_missing_image(tmp_path, cats):
    path = _write_project(tmp_path, _project())
    (tmp_path / "img_002.png").unlink()
    with pytest.raises(InputError, match=r"image img_002.png: .*size"):
        via.read(path, Report(), cats)
    report = Report(lenient=True)
    ls = via.read(path, report, cats)
    assert [p.field for p in report.problems] == ["size"]
    assert [im["file_name"] for im in ls.images] == ["img_001.png"] and len(ls.annotations) == 2


def test_bad_json(tmp_path, cats):
    path = tmp_path / "broken.json"
    path.write_text('{"_via_img_metadata": {')
    for report in (Report(), Report(lenient=True)):
        with pytest.raises(InputError, match="not valid JSON") as exc:
            via.read(path, report, cats)
        assert str(path) in str(exc.value)
    path.write_text(json.dumps({"_via_img_metadata": [1, 2]}))
    with pytest.raises(InputError, match="_via_img_metadata"):
        via.read(path, Report(), cats)


def test_lenient_cascade(tmp_path, cats):
    """A dropped instance leaves its keypoints without an instance: each is reported too."""
    doc = _project()
    _regions(doc)[0]["region_attributes"]["class"] = "banana"
    report = Report(lenient=True)
    ls = via.read(_write_project(tmp_path, doc), report, cats)
    assert [(p.record, p.field) for p in report.problems] == [
        ("region 0 of img_001.png", "region_attributes.class"), ("region 1 of img_001.png", "shape_attributes.cx"),
        ("region 2 of img_001.png", "shape_attributes.cx"), ("region 3 of img_001.png", "shape_attributes.cx")]
    assert len(ls.annotations) == 3 and ls.annotations[0]["keypoints"][9:] == [50, 20, 2]


def test_circle_ellipse_and_written_regions(tmp_path, cats):
    doc = _project()
    _regions(doc, "img_002.png456")[:] = [
        {"shape_attributes": {"name": "circle", "cx": 20, "cy": 20, "r": 8},
         "region_attributes": {"class": "usb_pack_front"}},
        {"shape_attributes": {"name": "ellipse", "cx": 45, "cy": 24, "rx": 10, "ry": 5, "theta": np.pi / 2},
         "region_attributes": {"class": "usb_pack_front"}},
    ]
    ls = via.read(_write_project(tmp_path / "src", doc), Report(), cats)
    circle, ellipse = ls.annotations[2:]
    assert abs(circle["area"] - np.pi * 64) < 8 and abs(ellipse["area"] - np.pi * 50) < 8
    assert abs(ellipse["bbox"][2] - 10) <= 1 and abs(ellipse["bbox"][3] - 20) <= 1  # rotated by 90 deg
    out = tmp_path / "out"
    out.mkdir()
    via.write(ls, out)
    written = json.loads((out / "via_project.json").read_text())
    assert written["_via_data_format_version"] == "2.0.10"
    first = written["_via_img_metadata"][written["_via_image_id_list"][0]]
    assert first["filename"] == "img_001.png" and first["size"] == (out / "img_001.png").stat().st_size
    assert first["regions"][:2] == [  # golden: a polygon region and its first keypoint
        {"shape_attributes": {"name": "polygon", "all_points_x": [10.0, 30.0, 28.0, 8.0],
                              "all_points_y": [10.0, 12.0, 26.0, 24.0]},
         "region_attributes": {"class": "usb_pack_front", "instance": "1"}},
        {"shape_attributes": {"name": "point", "cx": 10.0, "cy": 10.0},
         "region_attributes": {"class": "usb_pack_front", "instance": "1", "keypoint": "corner_1"}}]
