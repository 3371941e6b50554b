"""LabelSet: a labelled dataset in memory, the hub every annotate-convert reader fills and every
writer reads.

Records are COCO's (categories, images, annotations, binpick extensions allowed) with two additions:
an image's `source` (absolute path of its pixels, or None for label-only data) and, per image id, an
optional binpick frame npz to carry over. Coordinates are COCO's continuous pixel coordinates
(top-left image corner at (0, 0)); keypoints are [x, y, v] * K with v in {0, 1, 2} and x = y = 0
when v = 0. Segmentations are polygons (list of flat [x1, y1, x2, y2, ...]) or RLE dicts.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats.document import is_number


@dataclasses.dataclass
class Problem:
    file: str
    record: str
    field: str
    message: str

    def line(self) -> str:
        return f"{self.file}: {self.record}: {self.field}: {self.message}"


MALFORMED = (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError)


class Guard:
    """Per-record guard for readers: a malformed value anywhere in the record (wrong type, missing
    key, bad number) becomes `report.bad(...)` for that record instead of a traceback.

        with Guard(report, file, "annotation 7") as g:
            ...parse...
        if g.failed:
            continue
    """

    def __init__(self, report: "Report", file: str | Path, record: str, field: str = "record"):
        self.report, self.file, self.record, self.field = report, file, record, field
        self.failed = False

    def __enter__(self) -> "Guard":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None and issubclass(exc_type, MALFORMED):
            self.failed = True
            self.report.bad(self.file, self.record, self.field, f"malformed value ({exc_type.__name__}: {exc})")
            return True
        return False


class Report:
    """Where readers send bad records: raised at once (strict, exit 2) or collected (lenient), in
    which case the reader drops the record and goes on."""

    def __init__(self, lenient: bool = False):
        self.lenient = lenient
        self.problems: list[Problem] = []

    def bad(self, file: str | Path, record: str, field: str, message: str) -> None:
        problem = Problem(str(file), record, field, message)
        if not self.lenient:
            raise InputError(f"{record}: {message}", file=file, field=field)
        self.problems.append(problem)


@dataclasses.dataclass
class LabelSet:
    categories: list[dict]
    images: list[dict]
    annotations: list[dict]
    frames: dict[int, Path] = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)
    # what a binpick dataset folder holds beside its records (other formats have neither): the
    # scene's bin (coco.json `bin`; rank-grasps checks grasps against its walls) and the object
    # model folders by name (`objects/NAME`: symmetries for evaluate and train, meshes for poses)
    bin: dict | None = None
    object_dirs: dict[str, Path] = dataclasses.field(default_factory=dict)

    def category_ids_by_name(self) -> dict[str, int]:
        return {c["name"]: c["id"] for c in self.categories}

    def annotations_by_image(self) -> dict[int, list[dict]]:
        out: dict[int, list[dict]] = {im["id"]: [] for im in self.images}
        for a in self.annotations:
            out.setdefault(a["image_id"], []).append(a)
        return out


def output_names(images: list[dict], unique_stem: bool = False, reserved: set[str] = frozenset()) -> dict[int, str]:
    """Image id -> file name in a written folder: the basename, or `NNNNNN_<basename>` when that
    clashes with an earlier one (by stem too with `unique_stem`, for one JSON per image) or with
    a `reserved` name (stem)."""
    def key(n: str) -> str:
        return Path(n).stem if unique_stem else n

    used: set[str] = set(reserved)
    out = {}
    for im in images:
        base = Path(str(im.get("file_name") or im.get("source") or f"{im['id']:06d}.png").replace("\\", "/")).name
        name, k = base, 0
        while key(name) in used:
            k += 1
            name = f"{im['id']:06d}_{base}" if k == 1 else f"{im['id']:06d}_{k}_{base}"
        used.add(key(name))
        out[im["id"]] = name
    return out


def polygon_area_bbox(polygons: list[list[float]], height: int, width: int) -> tuple[float, list[float]]:
    """Pixel area and [x, y, w, h] box of polygons as COCO computes them (rasterised RLE)."""
    from pycocotools import mask as mask_utils

    rles = mask_utils.frPyObjects(polygons, height, width)
    rle = mask_utils.merge(rles)
    return float(mask_utils.area(rle)), [float(v) for v in mask_utils.toBbox(rle)]


def mask_of(segmentation: Any, height: int, width: int) -> np.ndarray:
    """(H,W) bool mask of a COCO segmentation (polygons, compressed or uncompressed RLE)."""
    from pycocotools import mask as mask_utils

    if isinstance(segmentation, list):
        rle = mask_utils.merge(mask_utils.frPyObjects(segmentation, height, width))
    elif isinstance(segmentation.get("counts"), list):
        rle = mask_utils.frPyObjects(segmentation, height, width)
    else:
        rle = dict(segmentation)
        if isinstance(rle["counts"], str):
            rle["counts"] = rle["counts"].encode("ascii")
    return mask_utils.decode(rle).astype(bool)


def _annotation_types(a: dict) -> tuple[str, str] | None:
    """(field, message) of the first wrongly typed field of an annotation, or None."""
    for key in ("id", "image_id", "category_id"):
        if not isinstance(a.get(key), int) or isinstance(a.get(key), bool):
            return key, f"expected an integer, got {a.get(key)!r}"
    bbox = a.get("bbox")
    if bbox is not None and not (isinstance(bbox, list) and all(is_number(v) for v in bbox)):
        return "bbox", f"expected [x, y, w, h] numbers, got {bbox!r}"
    seg = a.get("segmentation")
    if isinstance(seg, list):
        for k, poly in enumerate(seg):
            if not (isinstance(poly, list) and all(is_number(v) for v in poly)):
                return f"segmentation[{k}]", "expected a flat list of polygon coordinates"
    elif isinstance(seg, dict):
        size, counts = seg.get("size"), seg.get("counts")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)
                and isinstance(counts, (str, list))):
            return "segmentation", "expected an RLE {size: [H, W], counts}"
    elif seg is not None:
        return "segmentation", f"expected polygons or RLE, got {type(seg).__name__}"
    kps = a.get("keypoints")
    if kps is not None and not (isinstance(kps, list) and all(is_number(v) for v in kps)):
        return "keypoints", "expected a flat list of numbers [x, y, v, ...]"
    if kps and any(v not in (0, 1, 2) for v in kps[2::3]):
        return "keypoints", "expected visibility flags 0, 1 or 2"
    return None


def check(ls: LabelSet, report: Report, source: str | Path, check_images: bool = True) -> LabelSet:
    """Checks every format shares: unique ids, known categories, keypoint counts, polygons of at
    least 3 points inside the image, boxes inside the image, image files present. Bad records go
    to `report`; in lenient mode they (and annotations of dropped images) are removed."""
    cats = {}
    for i, c in enumerate(ls.categories):
        if not (isinstance(c, dict) and isinstance(c.get("id"), int) and isinstance(c.get("name"), str)
                and isinstance(c.get("keypoints", []), list) and all(isinstance(k, str) for k in c.get("keypoints", []))):
            raise InputError("expected a category with an integer id, a name and a keypoint list", file=source,
                             field=f"categories[{i}]")
        cats[c["id"]] = c
    seen_images: dict[int, dict] = {}
    images = []
    for im in ls.images:
        if not isinstance(im, dict):
            report.bad(source, "image", "record", f"expected a mapping, got {im!r}")
            continue
        rec = f"image {im.get('id')} ({im.get('file_name')})"
        if not isinstance(im.get("id"), int) or isinstance(im.get("id"), bool) or not isinstance(im.get("file_name"), str):
            report.bad(source, rec, "id/file_name", "expected an integer id and a file name")
            continue
        if im.get("id") in seen_images:
            report.bad(source, rec, "id", f"duplicate image id {im.get('id')}")
            continue
        if not (isinstance(im.get("width"), int) and isinstance(im.get("height"), int) and im["width"] > 0
                and im["height"] > 0):
            report.bad(source, rec, "width/height", f"expected positive integers, got {im.get('width')!r} x {im.get('height')!r}")
            continue
        if check_images and (im.get("source") is None or not Path(im["source"]).is_file()):
            report.bad(source, rec, "file_name", f"image file not found: {im.get('source')} (use --no-image-check for "
                                                 "label-only conversions)")
            continue
        seen_images[im["id"]] = im
        images.append(im)
    anns, seen_anns = [], set()
    for a in ls.annotations:
        if not isinstance(a, dict):
            report.bad(source, "annotation", "record", f"expected a mapping, got {a!r}")
            continue
        rec = f"annotation {a.get('id')} (image {a.get('image_id')})"
        with Guard(report, source, rec) as g:
            bad = _annotation_types(a)
        if g.failed:
            continue
        if bad:
            report.bad(source, rec, *bad)
            continue
        im = seen_images.get(a.get("image_id"))
        if a.get("id") in seen_anns:
            report.bad(source, rec, "id", f"duplicate annotation id {a.get('id')}")
            continue
        if im is None:
            if not any(i.get("id") == a.get("image_id") for i in ls.images):
                report.bad(source, rec, "image_id", f"unknown image id {a.get('image_id')}")
            continue  # its image was dropped
        cat = cats.get(a.get("category_id"))
        if cat is None:
            report.bad(source, rec, "category_id", f"unknown category {a.get('category_id')!r}")
            continue
        w, h = im["width"], im["height"]
        bbox = a.get("bbox")
        if bbox is not None:
            if len(bbox) != 4 or bbox[2] < 0 or bbox[3] < 0:
                report.bad(source, rec, "bbox", f"expected [x, y, w, h] with w, h >= 0, got {bbox!r}")
                continue
            tol = 1.0  # labelling tools round to the pixel
            if bbox[0] < -tol or bbox[1] < -tol or bbox[0] + bbox[2] > w + tol or bbox[1] + bbox[3] > h + tol:
                report.bad(source, rec, "bbox", f"box {bbox} outside the {w}x{h} image")
                continue
        seg = a.get("segmentation")
        if isinstance(seg, dict):
            if seg.get("size") != [h, w]:
                report.bad(source, rec, "segmentation.size", f"RLE size {seg.get('size')} is not the image's [{h}, {w}]")
                continue
            counts = seg["counts"]
            if isinstance(counts, list) and (not all(isinstance(v, int) and v >= 0 for v in counts)
                                             or sum(counts) != h * w):
                report.bad(source, rec, "segmentation.counts", f"uncompressed RLE counts must be non-negative "
                                                                 f"integers summing to {h * w} pixels")
                continue
            with Guard(report, source, rec, "segmentation.counts") as g:
                mask_of(seg, h, w)  # decodes: a corrupt compressed string fails here, not in a writer
            if g.failed:
                continue
        if isinstance(seg, list):
            bad = None
            for k, poly in enumerate(seg):
                if len(poly) < 6 or len(poly) % 2:
                    bad = (f"segmentation[{k}]", f"polygon with {len(poly) // 2} points; expected at least 3")
                    break
                xs, ys = np.asarray(poly[0::2], float), np.asarray(poly[1::2], float)
                if xs.min() < -1 or ys.min() < -1 or xs.max() > w + 1 or ys.max() > h + 1:
                    bad = (f"segmentation[{k}]", f"polygon point outside the {w}x{h} image")
                    break
            if bad:
                report.bad(source, rec, *bad)
                continue
        n_kp = len(cat.get("keypoints", []))
        kps = a.get("keypoints")
        if kps is not None and len(kps) != 3 * n_kp:
            report.bad(source, rec, "keypoints", f"{len(kps) // 3} keypoints; category {cat['name']!r} has {n_kp}")
            continue
        if kps:
            xy = np.asarray(kps, float).reshape(-1, 3)
            labelled = xy[:, 2] > 0
            if np.any(labelled & ((xy[:, 0] < -1) | (xy[:, 1] < -1) | (xy[:, 0] > w + 1) | (xy[:, 1] > h + 1))):
                report.bad(source, rec, "keypoints", f"a labelled keypoint lies outside the {w}x{h} image")
                continue
        seen_anns.add(a["id"])
        anns.append(a)
    ls.images, ls.annotations = images, anns
    ls.frames = {k: v for k, v in ls.frames.items() if k in seen_images}
    return ls
