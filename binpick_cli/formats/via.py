"""VIA (VGG Image Annotator) 2.x labels for `annotate-convert`: `read` into a LabelSet, `write` a
VIA project.

Reading
-------
`src` is a VIA JSON file, or a folder holding exactly one VIA JSON (a binpick `meta.json` sidecar
is ignored) with the images beside it. The JSON is a VIA 2 project (`_via_img_metadata` inside) or
the plain annotation export (a dict of `"<filename><size>": {filename, size, regions,
file_attributes}`). `regions` is a list (VIA 2) or a dict keyed by region index (VIA 1.x). Records
in problem messages are named `region K of FILENAME`, K being the region's index in `regions`
(0-based, as in the JSON).

- Class: the first of the region attributes `class`, `label`, `name`, `category` present; its
  value is a string or, for dropdown / checkbox / radio attributes, a dict {option: true} with
  exactly one true option. With `categories` it must be a category name; without, categories are
  built from the class values seen (sorted by name, ids from 1, no keypoints).
- Instances: `polygon` and `rect` regions (a rect becomes a 4-point polygon). `circle` and
  `ellipse` become polygons of about one vertex per pixel of circumference (approximate).
  `polyline` and other shapes are bad records.
- Keypoints (choice): a `point` region names its keypoint with the region attribute `keypoint`
  (then a class attribute, if present, names its category); without a `keypoint` attribute, the
  class attribute holds `"<category>:<keypoint>"` or just `"<keypoint>"`. The point is attached to
  the smallest-area instance that contains it (boundary included) among the instances of a
  category with that keypoint name (of the named category when given); when none contains it,
  instances within 1 px of it are considered (labelling tools round to the pixel); if still none,
  the point is a bad record. Keypoints need a categories file: without one, point regions are bad
  records. Binpick extension: a region attribute `instance` (written by `write`) groups the
  polygons of one multi-part instance and attaches points to that instance directly.
- Keypoints are ordered by the category's keypoint names; present ones get v=2 (VIA has no
  visibility flag), missing ones v=0 with x=y=0.
- Coordinates: VIA's pixel coordinates are taken as COCO's continuous coordinates (no shift).
  Points more than 1 px outside the image are bad records.
- Image size: read from the image file (VIA does not store it); without the file the image is a
  bad record, also under --no-image-check.

Writing
-------
`write(ls, dst)` fills the existing empty folder `dst` with `via_project.json` (VIA 2.0.10 project:
`_via_settings`, `_via_img_metadata`, `_via_attributes` declaring the region attributes `class`,
`keypoint` (dropdowns) and `instance` (text), `_via_image_id_list`) and copies of the images (by
basename; clashing basenames get an `NNNNNN_` image-id prefix). Each instance's polygons become
`polygon` regions with attributes class and instance; keypoints with v > 0 become `point`
regions with class, keypoint and instance. RLE masks are converted to polygons (approximate):
external contours of the mask (holes are lost), traced on a 4x upsampled crop so that they follow
pixel edges, simplified by cv2.approxPolyDP with epsilon 0.5 px. An annotation without a
segmentation is written as a `rect` of its bbox. Coordinates are rounded to 0.001 px. Keypoint
visibility 1 becomes 2 on reading back, and `iscrowd` is not represented.

The helpers in the "shared" section are also used by `labelme.py`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import LabelSet, Report, mask_of, output_names, polygon_area_bbox

TOL_PX = 1.0  # labelling tools round to the pixel
CLASS_KEYS = ("class", "label", "name", "category")
PROJECT_FILE = "via_project.json"


# ---------------------------------------------------------------------------------------------
# shared with labelme.py

class Bad(Exception):
    """A bad record inside a reader: (field, message); the reader sends it to the Report."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field
        self.message = message


@dataclasses.dataclass
class Instance:
    record: str
    category: str
    polygons: list[np.ndarray]  # each (N, 2) float64, N >= 3
    masks: list[tuple[int, int, np.ndarray]] = dataclasses.field(default_factory=list)  # (x0, y0, bool crop)
    group: Any = None
    keypoints: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    area: float = 0.0
    bbox: list[float] = dataclasses.field(default_factory=list)
    segmentation: Any = None


@dataclasses.dataclass
class PointMark:
    record: str
    field: str
    x: float
    y: float
    keypoint: str
    category: str | None = None
    group: Any = None
    pos_field: str = ""  # the field of its coordinates, for "in no instance"
    group_field: str = ""  # the field of its group, for "no instance with that group"


def number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise Bad(field, f"expected a number, got {value!r}")
    return float(value)


def check_inside(xs: np.ndarray, ys: np.ndarray, width: int, height: int, field_x: str, field_y: str) -> None:
    if xs.size and (xs.min() < -TOL_PX or xs.max() > width + TOL_PX):
        raise Bad(field_x, f"x = {float(xs.min() if xs.min() < -TOL_PX else xs.max()):g} outside the "
                           f"{width}x{height} image")
    if ys.size and (ys.min() < -TOL_PX or ys.max() > height + TOL_PX):
        raise Bad(field_y, f"y = {float(ys.min() if ys.min() < -TOL_PX else ys.max()):g} outside the "
                           f"{width}x{height} image")


def ellipse_polygon(cx: float, cy: float, rx: float, ry: float, theta: float = 0.0) -> np.ndarray:
    """(N, 2) polygon of an ellipse, about one vertex per pixel of circumference (at least 16)."""
    n = max(16, int(math.ceil(2 * math.pi * max(rx, ry))))
    t = np.arange(n) * (2 * math.pi / n)
    c, s = math.cos(theta), math.sin(theta)
    x = cx + rx * np.cos(t) * c - ry * np.sin(t) * s
    y = cy + rx * np.cos(t) * s + ry * np.sin(t) * c
    return np.stack([x, y], axis=1)


def add_instance(instances: list[Instance], inst: Instance) -> None:
    """Append `inst`, or merge it into the earlier instance of the same group (multi-part)."""
    if inst.group is not None:
        for other in instances:
            if other.group == inst.group:
                if other.category != inst.category:
                    raise Bad("group", f"instance {inst.group!r} has class {other.category!r} in "
                                       f"{other.record} but {inst.category!r} here")
                other.polygons.extend(inst.polygons)
                other.masks.extend(inst.masks)
                return
    instances.append(inst)


def finish_instance(inst: Instance, height: int, width: int) -> None:
    """Segmentation, area and bbox of an instance, as COCO computes them."""
    from pycocotools import mask as mask_utils

    polys = [[float(v) for v in p.ravel()] for p in inst.polygons]
    if not inst.masks:
        inst.segmentation = polys
        inst.area, inst.bbox = polygon_area_bbox(polys, height, width)
        return
    full = mask_of(polys, height, width) if polys else np.zeros((height, width), bool)
    for x0, y0, crop in inst.masks:  # crops may stick out of the image by up to TOL_PX
        crop = crop[max(0, -y0):, max(0, -x0):]
        x0, y0 = max(x0, 0), max(y0, 0)
        h, w = crop.shape
        full[y0:y0 + h, x0:x0 + w] |= crop[:max(0, height - y0), :max(0, width - x0)]
    rle = mask_utils.encode(np.asfortranarray(full.astype(np.uint8)))
    inst.area = float(mask_utils.area(rle))
    inst.bbox = [float(v) for v in mask_utils.toBbox(rle)]
    inst.segmentation = {"size": [height, width], "counts": rle["counts"].decode("ascii")}


def _distance_inside(inst: Instance, x: float, y: float) -> float:
    """Signed distance of (x, y) to the instance (>= 0 inside or on the boundary)."""
    best = -math.inf
    for p in inst.polygons:
        best = max(best, cv2.pointPolygonTest(p.astype(np.float32).reshape(-1, 1, 2), (float(x), float(y)), True))
    for x0, y0, crop in inst.masks:
        ix, iy = int(math.floor(x)) - x0, int(math.floor(y)) - y0
        if 0 <= iy < crop.shape[0] and 0 <= ix < crop.shape[1] and crop[iy, ix]:
            return 0.0
        win = crop[max(0, iy - 1):max(0, iy + 2), max(0, ix - 1):max(0, ix + 2)]
        if win.size and win.any():
            best = max(best, -TOL_PX)
    return best


def attach_points(instances: list[Instance], points: list[PointMark], cats_by_name: dict[str, dict],
                  report: Report, file: str | Path, group_word: str) -> None:
    """Attach each point to its instance: by group when the point has one, else the smallest
    instance containing it (then within TOL_PX) among those whose category has that keypoint."""
    for pt in points:
        try:
            if pt.group is not None:
                cands = [i for i in instances if i.group == pt.group]
                if not cands:
                    raise Bad(pt.group_field or pt.field,
                              f"no instance with {group_word} {pt.group!r} for keypoint {pt.keypoint!r}")
                inst = cands[0]
                if pt.category is not None and pt.category != inst.category:
                    raise Bad(pt.field, f"keypoint of class {pt.category!r} in {group_word} {pt.group!r} of class "
                                        f"{inst.category!r}")
                if pt.keypoint not in cats_by_name[inst.category].get("keypoints", []):
                    raise Bad(pt.field, f"keypoint {pt.keypoint!r} is not one of category {inst.category!r}'s "
                                        f"keypoints {cats_by_name[inst.category].get('keypoints', [])}")
            else:
                scored = []
                for k, i in enumerate(instances):
                    if pt.category is not None and i.category != pt.category:
                        continue
                    if pt.keypoint not in cats_by_name[i.category].get("keypoints", []):
                        continue
                    d = _distance_inside(i, pt.x, pt.y)
                    if d >= -TOL_PX:
                        scored.append((d < 0, i.area, k))
                if not scored:
                    raise Bad(pt.pos_field or pt.field,
                              f"keypoint {pt.keypoint!r} at ({pt.x:g}, {pt.y:g}) lies in no instance "
                              "of a category with that keypoint")
                inst = instances[min(scored)[2]]
            if pt.keypoint in inst.keypoints:
                raise Bad(pt.field, f"keypoint {pt.keypoint!r} twice in the instance of {inst.record}")
            inst.keypoints[pt.keypoint] = (pt.x, pt.y)
        except Bad as exc:
            report.bad(file, pt.record, exc.field, exc.message)


def keypoint_target(cats_by_name: dict[str, dict] | None, category: str | None, keypoint: str,
                    field: str) -> None:
    """Check that a keypoint name (and its category when named) is known."""
    if cats_by_name is None:
        raise Bad(field, "keypoints need a categories file (--categories)")
    if category is not None:
        if category not in cats_by_name:
            raise Bad(field, f"unknown category {category!r}; expected one of {sorted(cats_by_name)}")
        if keypoint not in cats_by_name[category].get("keypoints", []):
            raise Bad(field, f"keypoint {keypoint!r} is not one of category {category!r}'s keypoints "
                             f"{cats_by_name[category].get('keypoints', [])}")
    elif not any(keypoint in c.get("keypoints", []) for c in cats_by_name.values()):
        raise Bad(field, f"unknown keypoint name {keypoint!r}; no category has it")


def categories_from_names(names: set[str]) -> list[dict]:
    return [{"id": k + 1, "name": n, "supercategory": n, "keypoints": [], "skeleton": []}
            for k, n in enumerate(sorted(names))]


def build_labelset(per_image: list[tuple[dict, list[Instance]]], categories: list[dict] | None) -> LabelSet:
    """LabelSet from parsed images (ids 1..N in order) and their finished instances."""
    if categories is None:
        categories = categories_from_names({i.category for _, insts in per_image for i in insts})
    ids = {c["name"]: c["id"] for c in categories}
    cats_by_name = {c["name"]: c for c in categories}
    images, anns = [], []
    for k, (im, insts) in enumerate(per_image, 1):
        images.append(dict(im, id=k))
        for inst in insts:
            names = cats_by_name[inst.category].get("keypoints", [])
            kps: list[float] = []
            for name in names:
                if name in inst.keypoints:
                    x, y = inst.keypoints[name]
                    kps += [float(x), float(y), 2]
                else:
                    kps += [0.0, 0.0, 0]
            anns.append({"id": len(anns) + 1, "image_id": k, "category_id": ids[inst.category],
                         "segmentation": inst.segmentation, "area": inst.area, "bbox": inst.bbox, "iscrowd": 0,
                         "keypoints": kps, "num_keypoints": len(inst.keypoints)})
    return LabelSet(categories=[dict(c) for c in categories], images=images, annotations=anns)


def image_size(path: Path) -> tuple[int, int] | None:
    """(height, width) of an image file, or None when it is missing or unreadable."""
    if not path.is_file():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return int(img.shape[0]), int(img.shape[1])


def is_binpick_sidecar(path: Path) -> bool:
    if path.name != "meta.json":
        return False
    try:
        doc = read_document(path)
    except InputError:
        return False
    return isinstance(doc, dict) and doc.get("schema") == "binpick.meta"


def copy_image(im: dict, target: Path) -> int:
    """Copy an image's pixels to `target`; its size in bytes, or -1 when it has no source file."""
    src = im.get("source")
    if not src or not Path(src).is_file():
        return -1
    shutil.copyfile(src, target)
    return os.path.getsize(target)


def mask_polygons(mask: np.ndarray, scale: int = 4, epsilon_px: float = 0.5) -> list[np.ndarray]:
    """Approximate (N, 2) polygons (COCO continuous coordinates) of a mask's external contours:
    traced on a `scale`x nearest-upsampled crop so that they follow pixel edges, simplified with
    cv2.approxPolyDP (epsilon in original pixels). Holes are lost."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return []
    x0, y0 = max(int(xs.min()) - 1, 0), max(int(ys.min()) - 1, 0)
    crop = mask[y0:int(ys.max()) + 2, x0:int(xs.max()) + 2].astype(np.uint8)
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        c = cv2.approxPolyDP(c, epsilon_px * scale, True).reshape(-1, 2).astype(np.float64)
        if len(c) >= 3:
            out.append((c + 0.5) / scale + [x0, y0])
    return out


def instance_shapes(ann: dict, height: int, width: int) -> list[tuple[str, np.ndarray]]:
    """What to draw for an annotation: ("polygon", (N, 2)) parts, or one ("rect", [x, y, w, h])."""
    seg = ann.get("segmentation")
    if isinstance(seg, list) and seg:
        return [("polygon", np.asarray(p, np.float64).reshape(-1, 2)) for p in seg if len(p) >= 6]
    if isinstance(seg, dict):
        polys = mask_polygons(mask_of(seg, height, width))
        if polys:
            return [("polygon", p) for p in polys]
    bbox = ann.get("bbox")
    if bbox and len(bbox) == 4 and bbox[2] > 0 and bbox[3] > 0:
        return [("rect", np.asarray(bbox, np.float64))]
    return []


def visible_keypoints(ann: dict, cat: dict) -> list[tuple[str, float, float]]:
    kps = ann.get("keypoints") or []
    names = cat.get("keypoints", [])
    return [(names[k], float(kps[3 * k]), float(kps[3 * k + 1])) for k in range(min(len(names), len(kps) // 3))
            if kps[3 * k + 2] > 0]


def r3(v: float) -> float:
    return round(float(v), 3)


# ---------------------------------------------------------------------------------------------
# VIA reader

def _find_json(src: Path) -> Path:
    if src.is_dir():
        found = sorted(p for p in src.glob("*.json") if not is_binpick_sidecar(p))
        if len(found) != 1:
            raise InputError(f"expected exactly one VIA *.json in the folder, found {len(found)}"
                             + (f" ({', '.join(p.name for p in found)})" if found else ""), file=src, field="SRC")
        return found[0]
    if not src.is_file():
        raise InputError("not found", file=src, field="SRC")
    return src


def _attr_value(attrs: dict, key: str, field: str) -> str | None:
    """A region attribute's value: a string, or the one true option of a {option: true} dict."""
    v = attrs.get(key)
    if v is None:
        return None
    if isinstance(v, dict):
        on = [k for k, flag in v.items() if flag]
        if not on:
            return None
        if len(on) > 1:
            raise Bad(field, f"expected one selected option, got {sorted(on)}")
        v = on[0]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = str(v)
    if not isinstance(v, str):
        raise Bad(field, f"expected a string, got {v!r}")
    v = v.strip()
    return v or None


def _class_attr(attrs: dict) -> tuple[str | None, str]:
    for key in CLASS_KEYS:
        if key in attrs:
            return _attr_value(attrs, key, f"region_attributes.{key}"), f"region_attributes.{key}"
    return None, "region_attributes.class"


def _parse_region(region: Any, width: int, height: int, cats_by_name: dict[str, dict] | None, record: str):
    if not isinstance(region, dict):
        raise Bad("regions", "expected a mapping with shape_attributes and region_attributes")
    sa, ra = region.get("shape_attributes"), region.get("region_attributes", {})
    if not isinstance(sa, dict):
        raise Bad("shape_attributes", "expected a mapping")
    if not isinstance(ra, dict):
        raise Bad("region_attributes", "expected a mapping")
    shape = sa.get("name")
    cls, cls_field = _class_attr(ra)
    group = _attr_value(ra, "instance", "region_attributes.instance")

    if shape == "point":
        x = number(sa.get("cx"), "shape_attributes.cx")
        y = number(sa.get("cy"), "shape_attributes.cy")
        check_inside(np.array([x]), np.array([y]), width, height, "shape_attributes.cx", "shape_attributes.cy")
        kp = _attr_value(ra, "keypoint", "region_attributes.keypoint")
        if kp is not None:
            category, field = cls, "region_attributes.keypoint"
        elif cls is not None:
            field = cls_field
            if ":" in cls:
                category, kp = (s.strip() for s in cls.split(":", 1))
            else:
                category, kp = None, cls
                if cats_by_name is not None and cls in cats_by_name and not any(
                        cls in c.get("keypoints", []) for c in cats_by_name.values()):
                    raise Bad("region_attributes.keypoint", f"point region of class {cls!r} names no keypoint")
        else:
            raise Bad("region_attributes.keypoint", "point region without a keypoint name (attribute keypoint, "
                                                    "or a class attribute '<category>:<keypoint>')")
        keypoint_target(cats_by_name, category, kp, field)
        return PointMark(record, field, x, y, kp, category, group, "shape_attributes.cx", "region_attributes.instance")

    if shape == "polygon":
        fx, fy = "shape_attributes.all_points_x", "shape_attributes.all_points_y"
        px, py = sa.get("all_points_x"), sa.get("all_points_y")
        if not isinstance(px, list):
            raise Bad(fx, f"expected a list of numbers, got {px!r}")
        if not isinstance(py, list) or len(py) != len(px):
            raise Bad(fy, f"expected a list of {len(px)} numbers (as many as all_points_x)")
        xs = np.array([number(v, fx) for v in px], np.float64)
        ys = np.array([number(v, fy) for v in py], np.float64)
        if len(xs) >= 2 and xs[0] == xs[-1] and ys[0] == ys[-1]:
            xs, ys = xs[:-1], ys[:-1]  # closed by repeating the first point
        if len(xs) < 3:
            raise Bad(fx, f"polygon with {len(xs)} points; expected at least 3")
        check_inside(xs, ys, width, height, fx, fy)
        poly = np.stack([xs, ys], axis=1)
    elif shape == "rect":
        x, y = number(sa.get("x"), "shape_attributes.x"), number(sa.get("y"), "shape_attributes.y")
        w, h = number(sa.get("width"), "shape_attributes.width"), number(sa.get("height"), "shape_attributes.height")
        if w <= 0 or h <= 0:
            raise Bad("shape_attributes.width" if w <= 0 else "shape_attributes.height",
                      f"expected a positive size, got {w:g} x {h:g}")
        check_inside(np.array([x, x + w]), np.array([y, y + h]), width, height, "shape_attributes.x",
                     "shape_attributes.y")
        poly = np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], np.float64)
    elif shape in ("circle", "ellipse"):
        cx, cy = number(sa.get("cx"), "shape_attributes.cx"), number(sa.get("cy"), "shape_attributes.cy")
        if shape == "circle":
            rx = ry = number(sa.get("r"), "shape_attributes.r")
            theta = 0.0
        else:
            rx, ry = number(sa.get("rx"), "shape_attributes.rx"), number(sa.get("ry"), "shape_attributes.ry")
            theta = number(sa.get("theta", 0.0), "shape_attributes.theta")
        if rx <= 0 or ry <= 0:
            raise Bad("shape_attributes.r" if shape == "circle" else "shape_attributes.rx",
                      "expected a positive radius")
        poly = ellipse_polygon(cx, cy, rx, ry, theta)
        check_inside(poly[:, 0], poly[:, 1], width, height, "shape_attributes.cx", "shape_attributes.cy")
    else:
        raise Bad("shape_attributes.name", f"unsupported shape {shape!r}; expected polygon, rect, circle, "
                                           "ellipse or point")
    if cls is None:
        raise Bad(cls_field, "region without a class (region attribute class, label, name or category)")
    if cats_by_name is not None and cls not in cats_by_name:
        raise Bad(cls_field, f"unknown category {cls!r}; expected one of {sorted(cats_by_name)}")
    return Instance(record, cls, [poly], group=group)


def _regions(entry: dict) -> list[tuple[str, Any]]:
    regions = entry.get("regions", [])
    if isinstance(regions, list):
        return [(str(k), r) for k, r in enumerate(regions)]
    if isinstance(regions, dict):  # VIA 1.x: keyed by region index
        keys = sorted(regions, key=lambda k: (0, int(k)) if str(k).isdigit() else (1, str(k)))
        return [(str(k), regions[k]) for k in keys]
    raise Bad("regions", f"expected a list (VIA 2) or a mapping (VIA 1.x), got {type(regions).__name__}")


def read(src: Path, report: Report, categories: list[dict] | None) -> LabelSet:
    """LabelSet of a VIA project or annotation export (see the module docstring)."""
    path = _find_json(Path(src))
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InputError("expected a VIA project or annotation export (a JSON object)", file=path)
    meta = doc["_via_img_metadata"] if "_via_img_metadata" in doc else doc  # project file, or plain export
    if not isinstance(meta, dict):
        raise InputError("expected a mapping of image records", file=path, field="_via_img_metadata")
    folders = [path.parent]
    settings = doc.get("_via_settings")
    core = settings.get("core") if isinstance(settings, dict) else None
    default_fp = core.get("default_filepath") if isinstance(core, dict) else None
    if isinstance(default_fp, str) and default_fp and "://" not in default_fp:
        folders.append(path.parent / default_fp)
    cats_by_name = {c["name"]: c for c in categories} if categories is not None else None

    per_image: list[tuple[dict, list[Instance]]] = []
    seen_files: set[str] = set()
    for key, entry in meta.items():
        if str(key).startswith("_via_"):
            continue
        if not isinstance(entry, dict) or not isinstance(entry.get("filename"), str) or not entry["filename"]:
            report.bad(path, f"image record {key!r}", "filename", "expected a mapping with a filename")
            continue
        fname = entry["filename"]
        rec = f"image {fname}"
        if fname in seen_files:
            report.bad(path, rec, "filename", f"image {fname!r} listed twice")
            continue
        seen_files.add(fname)
        candidates = [(f / fname.replace("\\", "/")).resolve() for f in folders]
        img_path = next((p for p in candidates if p.is_file()), candidates[0])
        size = image_size(img_path)
        if size is None:
            report.bad(path, rec, "size", f"image file needed for its size (VIA does not store it): {img_path} "
                                          f"{'is not a readable image' if img_path.is_file() else 'not found'}")
            continue
        height, width = size
        try:
            regions = _regions(entry)
        except Bad as exc:
            report.bad(path, rec, exc.field, exc.message)
            continue
        instances: list[Instance] = []
        points: list[PointMark] = []
        for rk, region in regions:
            rrec = f"region {rk} of {fname}"
            try:
                item = _parse_region(region, width, height, cats_by_name, rrec)
                if isinstance(item, PointMark):
                    points.append(item)
                else:
                    add_instance(instances, item)
            except Bad as exc:
                report.bad(path, rrec, exc.field if exc.field != "group" else "region_attributes.instance",
                           exc.message)
        for inst in instances:
            finish_instance(inst, height, width)
        if points:
            attach_points(instances, points, cats_by_name, report, path, "instance")
        per_image.append(({"file_name": Path(fname.replace("\\", "/")).name, "width": width, "height": height,
                           "source": str(img_path)}, instances))
    return build_labelset(per_image, categories)


# ---------------------------------------------------------------------------------------------
# VIA writer

def _settings() -> dict:
    return {
        "ui": {"annotation_editor_height": 25, "annotation_editor_fontsize": 0.8, "leftsidebar_width": 18,
               "image_grid": {"img_height": 80, "rshape_fill": "none", "rshape_fill_opacity": 0.3,
                              "rshape_stroke": "yellow", "rshape_stroke_width": 2, "show_region_shape": True,
                              "show_image_policy": "all"},
               "image": {"region_label": "class", "region_color": "class", "region_label_font": "10px Sans",
                         "on_image_annotation_editor_placement": "NEAR_REGION"}},
        "core": {"buffer_size": 18, "filepath": {}, "default_filepath": ""},
        "project": {"name": "binpick"},
    }


def write(ls: LabelSet, dst: Path) -> None:
    """`via_project.json` and image copies into the existing empty folder `dst`."""
    dst = Path(dst)
    cats = {c["id"]: c for c in ls.categories}
    names = output_names(ls.images, reserved={PROJECT_FILE, "meta.json"})
    by_image = ls.annotations_by_image()
    metadata: dict[str, dict] = {}
    for im in ls.images:
        fname = names[im["id"]]
        size = copy_image(im, dst / fname)
        regions = []
        for n, ann in enumerate(by_image.get(im["id"], []), 1):
            cat = cats[ann["category_id"]]
            shapes = instance_shapes(ann, im["height"], im["width"])
            if not shapes:
                continue
            attrs = {"class": cat["name"], "instance": str(n)}
            for kind, geom in shapes:
                if kind == "rect":
                    x, y, w, h = (r3(v) for v in geom)
                    sa = {"name": "rect", "x": x, "y": y, "width": w, "height": h}
                else:
                    sa = {"name": "polygon", "all_points_x": [r3(v) for v in geom[:, 0]],
                          "all_points_y": [r3(v) for v in geom[:, 1]]}
                regions.append({"shape_attributes": sa, "region_attributes": dict(attrs)})
            for name, x, y in visible_keypoints(ann, cat):
                regions.append({"shape_attributes": {"name": "point", "cx": r3(x), "cy": r3(y)},
                                "region_attributes": dict(attrs, keypoint=name)})
        metadata[f"{fname}{size}"] = {"filename": fname, "size": size, "regions": regions, "file_attributes": {}}
    kp_names: list[str] = []
    for c in ls.categories:
        kp_names += [k for k in c.get("keypoints", []) if k not in kp_names]
    attributes = {
        "region": {
            "class": {"type": "dropdown", "description": "category name",
                      "options": {c["name"]: "" for c in ls.categories}, "default_options": {}},
            "keypoint": {"type": "dropdown", "description": "keypoint name (point regions)",
                         "options": {k: "" for k in kp_names}, "default_options": {}},
            "instance": {"type": "text", "description": "instance number in the image (groups parts and keypoints)",
                         "default_value": ""},
        },
        "file": {},
    }
    write_json(dst / PROJECT_FILE, {"_via_settings": _settings(), "_via_img_metadata": metadata,
                                    "_via_attributes": attributes, "_via_data_format_version": "2.0.10",
                                    "_via_image_id_list": list(metadata)})
