"""LabelMe JSON labels for `annotate-convert`: `read` into a LabelSet, `write` one JSON per image.

Reading
-------
`src` is a folder of LabelMe `*.json` files (searched recursively, sorted by path; a binpick
`meta.json` sidecar is ignored) or one such file. Each holds `shapes` ([{label, points, group_id,
shape_type, flags}]), `imagePath` (relative to the JSON), `imageHeight`, `imageWidth` and an
optional `imageData` that is never needed. The image size comes from the JSON, so conversions
work without the image files (--no-image-check); only when `imageHeight` / `imageWidth` are absent
is the image file read for it. An image's `file_name` is its path relative to `src` (its basename
when it lies outside). Records in problem messages are named `shape K of FILE.json` (K 0-based,
the index in `shapes`).

- Instances: `polygon`, `rectangle` (2 corners; 4 points are taken as a polygon), `circle` (centre
  and a point on the circle; approximated by a polygon of about one vertex per pixel of
  circumference) and `mask` (LabelMe 5.3+: a base64 PNG crop whose top-left pixel is points[0];
  kept as an RLE mask) shapes whose label is a category name. Shapes that share a `group_id` are
  the parts of one instance (they must have the same label). `line`, `linestrip` and other shape
  types are bad records.
- Keypoints: `point` shapes whose label is a keypoint name, or `"<category>/<keypoint>"`. A point
  with a `group_id` belongs to the instance with that group_id; without one, to the smallest-area
  instance containing it (boundary included; else within 1 px) among the instances of a category
  with that keypoint. Keypoints are ordered by the category's keypoint names; present ones get
  v=2, missing ones v=0 with x=y=0. Keypoints need a categories file; without one, categories are
  built from the instance labels (sorted by name, ids from 1, no keypoints) and point shapes are
  bad records.
- Coordinates are taken as COCO continuous coordinates (no shift); points more than 1 px outside
  the image are bad records. A JSON that does not parse is a bad record (the whole image).

Writing
-------
`write(ls, dst)` fills the existing empty folder `dst` with, per image, a copy of the image (by
basename; clashes get an `NNNNNN_` image-id prefix) and `<image stem>.json` (version "5.4.1",
imageData null). Each instance gets a group_id (1, 2, ... in the image) shared by its polygon
shapes (one per part) and its keypoints (v > 0) as `point` shapes labelled with the keypoint name.
RLE masks are written as polygons (approximate, see `via.mask_polygons`: external contours,
approxPolyDP epsilon 0.5 px, holes lost), which every LabelMe reader understands; an annotation
without a segmentation is written as a `rectangle` of its bbox. Coordinates are rounded to 0.001
px; keypoint visibility 1 becomes 2 on reading back and `iscrowd` is not represented.
"""

from __future__ import annotations

import base64
import binascii
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import LabelSet, Report, output_names
from binpick_cli.formats.via import (
    Bad,
    Instance,
    PointMark,
    add_instance,
    attach_points,
    build_labelset,
    check_inside,
    copy_image,
    ellipse_polygon,
    finish_instance,
    image_size,
    instance_shapes,
    is_binpick_sidecar,
    keypoint_target,
    number,
    r3,
    visible_keypoints,
)

VERSION = "5.4.1"


def _points(value: Any, field: str) -> np.ndarray:
    if not isinstance(value, list) or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in value):
        raise Bad(field, "expected a list of [x, y] points")
    return np.array([[number(p[0], field), number(p[1], field)] for p in value], np.float64).reshape(-1, 2)


def _decode_mask(value: Any, field: str) -> np.ndarray:
    if not isinstance(value, str) or not value:
        raise Bad(field, "expected a base64 PNG mask")
    try:
        buf = np.frombuffer(base64.b64decode(value, validate=False), np.uint8)
    except (binascii.Error, ValueError):
        raise Bad(field, "not valid base64") from None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise Bad(field, "not a decodable image")
    if img.ndim == 3:
        img = img.max(axis=2)
    return img > 0


def _parse_shape(sh: Any, k: int, width: int, height: int, cats_by_name: dict[str, dict] | None, record: str):
    pre = f"shapes[{k}]"
    if not isinstance(sh, dict):
        raise Bad(pre, "expected a mapping with label, points and shape_type")
    label = sh.get("label")
    if not isinstance(label, str) or not label.strip():
        raise Bad(f"{pre}.label", f"expected a non-empty string, got {label!r}")
    label = label.strip()
    group = sh.get("group_id")
    if group is not None and (isinstance(group, bool) or not isinstance(group, int)):
        raise Bad(f"{pre}.group_id", f"expected an integer or null, got {group!r}")
    kind = sh.get("shape_type") or "polygon"  # old LabelMe versions wrote no shape_type
    fp = f"{pre}.points"
    pts = _points(sh.get("points"), fp)

    if kind == "point":
        if len(pts) != 1:
            raise Bad(fp, f"point shape with {len(pts)} points; expected 1")
        x, y = float(pts[0, 0]), float(pts[0, 1])
        check_inside(pts[:, 0], pts[:, 1], width, height, fp, fp)
        known_kp = cats_by_name is not None and any(label in c.get("keypoints", []) for c in cats_by_name.values())
        if not known_kp and "/" in label:
            category, kp = (s.strip() for s in label.rsplit("/", 1))
        else:
            category, kp = None, label
            if cats_by_name is not None and label in cats_by_name and not known_kp:
                raise Bad(f"{pre}.label", f"point shape labelled with category {label!r} names no keypoint "
                                          "(expected '<keypoint>' or '<category>/<keypoint>')")
        keypoint_target(cats_by_name, category, kp, f"{pre}.label")
        return PointMark(record, f"{pre}.label", x, y, kp, category, group, fp, f"{pre}.group_id")

    masks: list[tuple[int, int, np.ndarray]] = []
    if kind == "polygon" or (kind == "rectangle" and len(pts) == 4):
        if len(pts) >= 2 and np.array_equal(pts[0], pts[-1]):
            pts = pts[:-1]  # closed by repeating the first point
        if len(pts) < 3:
            raise Bad(fp, f"polygon with {len(pts)} points; expected at least 3")
        check_inside(pts[:, 0], pts[:, 1], width, height, fp, fp)
        polys = [pts]
    elif kind == "rectangle":
        if len(pts) != 2:
            raise Bad(fp, f"rectangle with {len(pts)} points; expected 2 corners")
        (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
        if x1 <= x0 or y1 <= y0:
            raise Bad(fp, "rectangle of zero size")
        check_inside(pts[:, 0], pts[:, 1], width, height, fp, fp)
        polys = [np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)]
    elif kind == "circle":
        if len(pts) != 2:
            raise Bad(fp, f"circle with {len(pts)} points; expected centre and a point on the circle")
        r = float(np.hypot(*(pts[1] - pts[0])))
        if r <= 0:
            raise Bad(fp, "circle of zero radius")
        poly = ellipse_polygon(float(pts[0, 0]), float(pts[0, 1]), r, r)
        check_inside(poly[:, 0], poly[:, 1], width, height, fp, fp)
        polys = [poly]
    elif kind == "mask":
        if len(pts) < 1:
            raise Bad(fp, "mask shape without its top-left corner")
        crop = _decode_mask(sh.get("mask"), f"{pre}.mask")
        x0, y0 = int(math.floor(pts[0, 0])), int(math.floor(pts[0, 1]))
        h, w = crop.shape
        check_inside(np.array([x0, x0 + w]), np.array([y0, y0 + h]), width, height, fp, fp)
        masks.append((x0, y0, crop))
        polys = []
    else:
        raise Bad(f"{pre}.shape_type", f"unsupported shape type {kind!r}; expected polygon, rectangle, circle, "
                                       "mask or point")
    if cats_by_name is not None and label not in cats_by_name:
        raise Bad(f"{pre}.label", f"unknown category {label!r}; expected one of {sorted(cats_by_name)}")
    return Instance(record, label, polys, masks, group=group)


def _files(src: Path) -> tuple[Path, list[Path]]:
    if src.is_dir():
        files = sorted(p for p in src.rglob("*.json") if not is_binpick_sidecar(p))
        if not files:
            raise InputError("no LabelMe *.json files in the folder", file=src, field="SRC")
        return src, files
    if src.is_file():
        return src.parent, [src]
    raise InputError("not found", file=src, field="SRC")


def _size(doc: dict, img_path: Path) -> tuple[int, int]:
    h, w = doc.get("imageHeight"), doc.get("imageWidth")
    if h is None and w is None:
        size = image_size(img_path)
        if size is None:
            raise Bad("imageHeight", f"missing, and the image {img_path} to read it from is not there")
        return size
    for key, v in (("imageHeight", h), ("imageWidth", w)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise Bad(key, f"expected a positive integer, got {v!r}")
    return int(h), int(w)


def read(src: Path, report: Report, categories: list[dict] | None) -> LabelSet:
    """LabelSet of a folder of LabelMe JSON files (see the module docstring)."""
    root, files = _files(Path(src))
    root = root.resolve()
    cats_by_name = {c["name"]: c for c in categories} if categories is not None else None
    per_image: list[tuple[dict, list[Instance]]] = []
    seen: set[Path] = set()
    for f in files:
        rec = f"labelme file {f.name}"
        try:
            doc = read_document(f)
        except InputError as exc:
            report.bad(f, rec, "(document)", exc.detail)
            continue
        try:
            if not isinstance(doc, dict):
                raise Bad("(document)", "expected a LabelMe JSON object")
            shapes = doc.get("shapes")
            if not isinstance(shapes, list):
                raise Bad("shapes", f"expected a list of shapes, got {type(shapes).__name__}")
            ipath = doc.get("imagePath")
            if not isinstance(ipath, str) or not ipath.strip():
                raise Bad("imagePath", f"expected the image's path, got {ipath!r}")
            img_path = (f.parent / ipath.strip().replace("\\", "/")).resolve()
            if img_path in seen:
                raise Bad("imagePath", f"image {img_path} is labelled by an earlier JSON too")
            height, width = _size(doc, img_path)
        except Bad as exc:
            report.bad(f, rec, exc.field, exc.message)
            continue
        seen.add(img_path)
        instances: list[Instance] = []
        points: list[PointMark] = []
        for k, sh in enumerate(shapes):
            srec = f"shape {k} of {f.name}"
            try:
                item = _parse_shape(sh, k, width, height, cats_by_name, srec)
                if isinstance(item, PointMark):
                    points.append(item)
                else:
                    add_instance(instances, item)
            except Bad as exc:
                report.bad(f, srec, exc.field if exc.field != "group" else f"shapes[{k}].group_id", exc.message)
        for inst in instances:
            finish_instance(inst, height, width)
        if points:
            attach_points(instances, points, cats_by_name, report, f, "group_id")
        try:
            file_name = img_path.relative_to(root).as_posix()
        except ValueError:
            file_name = img_path.name
        per_image.append(({"file_name": file_name, "width": width, "height": height, "source": str(img_path)},
                          instances))
    return build_labelset(per_image, categories)


def write(ls: LabelSet, dst: Path) -> None:
    """One LabelMe JSON per image, plus image copies, into the existing empty folder `dst`."""
    dst = Path(dst)
    cats = {c["id"]: c for c in ls.categories}
    names = output_names(ls.images, unique_stem=True, reserved={"meta"})
    by_image = ls.annotations_by_image()
    for im in ls.images:
        fname = names[im["id"]]
        copy_image(im, dst / fname)
        shapes = []
        group = 0
        for ann in by_image.get(im["id"], []):
            cat = cats[ann["category_id"]]
            geoms = instance_shapes(ann, im["height"], im["width"])
            if not geoms:
                continue
            group += 1
            for kind, g in geoms:
                if kind == "rect":
                    x, y, w, h = (float(v) for v in g)
                    pts, stype = [[r3(x), r3(y)], [r3(x + w), r3(y + h)]], "rectangle"
                else:
                    pts, stype = [[r3(x), r3(y)] for x, y in g], "polygon"
                shapes.append({"label": cat["name"], "points": pts, "group_id": group, "description": "",
                               "shape_type": stype, "flags": {}, "mask": None})
            for name, x, y in visible_keypoints(ann, cat):
                shapes.append({"label": name, "points": [[r3(x), r3(y)]], "group_id": group, "description": "",
                               "shape_type": "point", "flags": {}, "mask": None})
        write_json(dst / f"{Path(fname).stem}.json",
                   {"version": VERSION, "flags": {}, "shapes": shapes, "imagePath": fname, "imageData": None,
                    "imageHeight": im["height"], "imageWidth": im["width"]})
