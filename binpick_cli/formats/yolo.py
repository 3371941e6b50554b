"""Ultralytics YOLO segmentation and pose datasets <-> LabelSet.

Layout (Ultralytics): a dataset YAML (`data.yaml` or `dataset.yaml` at the folder root) with `path`,
`train`, `val`, optional `test` (image folders, or .txt lists of images, relative to `path`),
`names` (list, or {index: name}) and, for pose, `kpt_shape: [K, 2 or 3]` and `flip_idx` (0-based
permutation). Images live in `images/<split>/`, labels in `labels/<split>/<image stem>.txt` (the
last `/images/` of an image path replaced by `/labels/`, the suffix by `.txt`, as Ultralytics does).

Label lines, all coordinates normalised by the image width / height:
  seg   `cls x1 y1 x2 y2 ...`                                 one polygon
  pose  `cls cx cy w h px1 py1 [v1] px2 py2 [v2] ...`         box centre / size, K keypoints
with v = 0 not labelled, 1 labelled but occluded, 2 visible (when kpt_shape[1] == 3). In the
LabelSet they are COCO continuous pixel coordinates: x_px = x * W, y_px = y * H, no half-pixel
shift (pixel (0, 0) covers [0, 1) x [0, 1)).

Reading needs the image files (labels are normalised; the size comes from cv2.imread). Every image
record gets `split` (train / val / test); an image listed under several splits is read once, under
the first of train, val, test (Ultralytics datasets without a validation split point `val` at the
training images). An image without a label file is background, as in Ultralytics. A relative `path`
is taken relative to the YAML's folder (a dataset is self-contained); an absolute `path` that does
not exist (a moved dataset) falls back to the YAML's folder. Tolerance on normalised values:
[-1e-3, 1 + 1e-3], then clipped to [0, 1]. In the 2-value keypoint form a keypoint at (0, 0) is
missing (v = 0) and any other is visible (v = 2).

Writing (one LabelSet gives both datasets):
- `task="seg"`: one polygon line per annotation with a segmentation. YOLO has one polygon per
  instance without holes: an RLE mask is traced as its external contours, simplified with
  cv2.approxPolyDP (epsilon 0.5 px), and several parts (an instance cut in two by an occluder, or a
  multi-part polygon segmentation) are joined into one polygon by zero-width slits (see _bridged),
  as Ultralytics' own COCO converter does; holes are lost. Contours are traced on the mask's
  bounding-box crop supersampled by up to 8x, so that the polygon follows the pixels' outer edges
  instead of their centres (a centre contour shrinks a mask by half a pixel all round: IoU 0.84 on
  a radius-8 disc).
  Annotations without a segmentation are not written.
- `task="pose"`: box + keypoints lines, kpt_shape [K, 3]; all categories must have the same number
  K of keypoints and the same flip pairs (YOLO pose has one `kpt_shape` and one `flip_idx` per
  dataset). The box is the annotation's `bbox` (or that of its segmentation), clipped to the image.
- Boxes, polygons and keypoints are clipped to the image (Ultralytics rejects values outside [0, 1]).
- Crowd annotations (`iscrowd` = 1) are skipped: YOLO has no crowd regions.
- Classes are 0..N-1 in the LabelSet's category order; `names` is written as a list.
- Images are copied byte for byte to images/<split>/<basename of source> (`split` from the image
  record, default train); a basename already used in that split (case-insensitively, stem only,
  since the label file is named after the stem) gets `_<image id>` appended. Images without
  annotations get an empty label file (background for Ultralytics).
- `data.yaml`: train / val (/ test), names, and kpt_shape / flip_idx for pose, and no `path`, so
  that Ultralytics resolves the splits against the YAML's own folder (a relative `path` would be
  taken against its global datasets folder). Ultralytics requires both `train` and `val`: a missing
  one points at another split's folder.
"""

from __future__ import annotations

import copy
import math
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import LabelSet, Report, mask_of, polygon_area_bbox

TASKS = ("seg", "pose")
SPLITS = ("train", "val", "test")
YAML_NAMES = ("data.yaml", "dataset.yaml")
IMG_SUFFIXES = {".bmp", ".dng", ".jpeg", ".jpg", ".mpo", ".png", ".tif", ".tiff", ".webp", ".pfm"}
TOL = 1e-3  # on normalised values
DECIMALS = 6  # normalised values written with 6 decimals: 0.005 px at 10000 px
MAX_SUPERSAMPLED_PX = 4_000_000  # cap on the supersampled crop when tracing an RLE mask


def _check_task(task: str) -> None:
    if task not in TASKS:
        raise InputError(f"expected one of {', '.join(TASKS)}, got {task!r}", field="task")


# -- reading ---------------------------------------------------------------------------------------
def _find_yaml(src: Path) -> Path:
    if src.is_dir():
        for name in YAML_NAMES:
            if (src / name).is_file():
                return src / name
        raise InputError(f"not found (looked for {' and '.join(YAML_NAMES)} in the folder)", file=src,
                         field="data.yaml")
    return src


def _root_of(doc: dict, yaml_path: Path) -> Path:
    base = yaml_path.parent.absolute()
    path = doc.get("path")
    if path in (None, ""):
        return base
    if not isinstance(path, str):
        raise InputError(f"expected a folder path, got {path!r}", file=yaml_path, field="path")
    p = Path(path)
    if p.is_absolute():
        return p if p.is_dir() else base  # a moved dataset: its YAML's folder
    return base / p


def _names(doc: dict, yaml_path: Path) -> list[str]:
    names = doc.get("names")
    if names is None:
        raise InputError("missing: expected the class names (a list or {index: name})", file=yaml_path, field="names")
    if isinstance(names, dict):
        try:
            by_index = {int(k): v for k, v in names.items()}
        except (TypeError, ValueError):
            raise InputError(f"expected integer class indices as keys, got {list(names)!r}", file=yaml_path,
                             field="names") from None
        if sorted(by_index) != list(range(len(by_index))):
            raise InputError(f"expected class indices 0..{len(by_index) - 1}, got {sorted(by_index)}", file=yaml_path,
                             field="names")
        names = [by_index[i] for i in range(len(by_index))]
    if not isinstance(names, list) or not names:
        raise InputError(f"expected a non-empty list or {{index: name}} mapping, got {names!r}", file=yaml_path,
                         field="names")
    out = [str(n) if isinstance(n, (int, float)) and not isinstance(n, bool) else n for n in names]
    for i, n in enumerate(out):
        if not isinstance(n, str) or not n:
            raise InputError(f"expected a class name, got {n!r}", file=yaml_path, field=f"names[{i}]")
    if len(set(out)) != len(out):
        dup = next(n for n in out if out.count(n) > 1)
        raise InputError(f"duplicate class name {dup!r}", file=yaml_path, field="names")
    nc = doc.get("nc")
    if nc is not None and nc != len(out):
        raise InputError(f"nc is {nc!r} but names has {len(out)} entries", file=yaml_path, field="nc")
    return out


def _pose_shape(doc: dict, yaml_path: Path) -> tuple[int, int, list[int] | None]:
    shape = doc.get("kpt_shape")
    if shape is None:
        raise InputError("missing: a YOLO pose dataset needs kpt_shape: [K, 2 or 3] (a segmentation dataset? "
                         "read it as yolo-seg)", file=yaml_path, field="kpt_shape")
    if (not isinstance(shape, list) or len(shape) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                                                    for v in shape)
            or shape[0] < 1 or shape[1] not in (2, 3)):
        raise InputError(f"expected [K, 2 or 3] with K >= 1, got {shape!r}", file=yaml_path, field="kpt_shape")
    k, d = shape
    flip = doc.get("flip_idx")
    if flip is not None:
        if (not isinstance(flip, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in flip)
                or sorted(flip) != list(range(k))
                or any(flip[flip[i]] != i for i in range(k))):
            raise InputError(f"expected a permutation of 0..{k - 1} that swaps pairs (flip_idx[flip_idx[i]] == i), "
                             f"got {flip!r}", file=yaml_path, field="flip_idx")
    return k, d, flip


def _categories(names: list[str], categories: list[dict] | None, task: str, k: int, flip: list[int] | None,
                yaml_path: Path) -> tuple[list[dict], list[dict]]:
    """(categories of the LabelSet, the category of each YOLO class index)."""
    if categories is None:
        cats = []
        for i, name in enumerate(names):
            cat = {"id": i + 1, "name": name, "supercategory": name, "keypoints": [], "skeleton": []}
            if task == "pose":
                cat["keypoints"] = [f"kp_{j}" for j in range(k)]
                if flip is not None:
                    cat["flip_pairs"] = [[j + 1, flip[j] + 1] for j in range(k) if j < flip[j]]
            cats.append(cat)
        return cats, list(cats)
    cats = copy.deepcopy(categories)
    by_name = {c["name"]: c for c in cats}
    of_class = []
    for i, name in enumerate(names):
        cat = by_name.get(name)
        if cat is None:
            raise InputError(f"class {name!r} is not in the categories given ({', '.join(sorted(by_name))})",
                             file=yaml_path, field=f"names[{i}]")
        n_kp = len(cat.get("keypoints", []))
        if task == "pose" and n_kp != k:
            raise InputError(f"kpt_shape has {k} keypoints but category {name!r} has {n_kp}", file=yaml_path,
                             field="kpt_shape")
        of_class.append(cat)
    return cats, of_class


def _label_path(image: Path) -> Path:
    """Ultralytics' img2label_paths: last /images/ -> /labels/, suffix -> .txt."""
    sa, sb = f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}"
    return Path(sb.join(str(image).rsplit(sa, 1)).rsplit(".", 1)[0] + ".txt")


def _label_dir(image_dir: Path) -> Path:
    sa, sb = f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}"
    return Path(sb.join((str(image_dir) + os.sep).rsplit(sa, 1)))


def _split_sources(doc: dict, root: Path, yaml_path: Path) -> list[tuple[str, list[Path], list[Path]]]:
    """Per split: (split, image files, image folders listed)."""
    doc = dict(doc)
    if "val" not in doc and "validation" in doc:
        doc["val"] = doc["validation"]
    out = []
    for split in SPLITS:
        entry = doc.get(split)
        if entry in (None, "", []):
            continue
        entries = entry if isinstance(entry, list) else [entry]
        files, dirs = [], []
        for e in entries:
            if not isinstance(e, str):
                raise InputError(f"expected a folder or .txt list of images, got {e!r}", file=yaml_path, field=split)
            try:
                p = Path(e) if Path(e).is_absolute() else root / e
                kind = "dir" if p.is_dir() else "file" if p.is_file() else None
            except (OSError, ValueError):  # a NUL byte, a name too long...
                kind = None
            if kind == "dir":
                dirs.append(p)
                files += sorted((f for f in p.rglob("*") if f.suffix.lower() in IMG_SUFFIXES and f.is_file()),
                                key=lambda f: str(f))
            elif kind == "file" and p.suffix.lower() == ".txt":
                try:
                    listed = p.read_text(encoding="utf-8").splitlines()
                except (OSError, UnicodeDecodeError) as exc:
                    raise InputError(f"cannot read the image list {p} ({exc.__class__.__name__})", file=yaml_path,
                                     field=split) from None
                for line in listed:
                    line = line.strip()
                    if line:
                        q = Path(line)
                        files.append(q if q.is_absolute() else p.parent / line)
            elif kind == "file" and p.suffix.lower() in IMG_SUFFIXES:
                files.append(p)
            else:
                raise InputError(f"image folder or .txt list not found: {e}", file=yaml_path, field=split)
        out.append((split, files, dirs))
    if not out:
        raise InputError("no split: expected at least one of train, val, test", file=yaml_path, field="train")
    return out


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _parse_line(line: str, where: tuple[str, str], report: Report, n_classes: int, task: str, k: int, d: int):
    """(class index, values) of one label line, or None (reported) when it is bad."""
    file, rec = where
    parts = line.split()
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        bad = next(p for p in parts if not _is_float(p))
        report.bad(file, rec, "values", f"not a number: {bad!r}")
        return None
    if not all(math.isfinite(v) for v in vals):
        report.bad(file, rec, "values", "non-finite value")
        return None
    cls = vals[0]
    if not cls.is_integer() or not 0 <= cls < n_classes:
        report.bad(file, rec, "class", f"class index {parts[0]} out of range 0..{n_classes - 1}")
        return None
    coords = vals[1:]
    if task == "seg":
        if len(coords) % 2:
            report.bad(file, rec, "polygon", f"odd number of coordinate values ({len(coords)})")
            return None
        if len(coords) < 6:
            report.bad(file, rec, "polygon", f"polygon with {len(coords) // 2} points; expected at least 3")
            return None
        spans = [("polygon", coords)]
    else:
        want = 4 + k * d
        if len(coords) != want:
            report.bad(file, rec, "keypoints", f"{len(coords)} values after the class; kpt_shape [{k}, {d}] needs "
                                               f"4 box values + {k} x {d} keypoint values = {want}")
            return None
        kp = np.asarray(coords[4:]).reshape(k, d)
        spans = [("bbox", coords[:4]), ("keypoints", kp[:, :2].ravel().tolist())]
        if d == 3 and not all(v in (0.0, 1.0, 2.0) for v in kp[:, 2]):
            report.bad(file, rec, "keypoints", f"visibility {kp[:, 2].tolist()}: expected 0, 1 or 2")
            return None
    for field, vs in spans:
        out = [v for v in vs if not -TOL <= v <= 1 + TOL]
        if out:
            report.bad(file, rec, field, f"value {out[0]:g} outside [0, 1] (normalised coordinates expected)")
            return None
    return int(cls), coords


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _annotation(cls_cat: dict, coords: list[float], task: str, k: int, d: int, w: int, h: int) -> dict:
    n_kp = len(cls_cat.get("keypoints", []))
    c = np.clip(np.asarray(coords, float), 0.0, 1.0)
    ann: dict[str, Any] = {"category_id": cls_cat["id"]}
    if task == "seg":
        xy = c.reshape(-1, 2) * [w, h]
        poly = [float(v) for v in xy.ravel()]
        area, bbox = polygon_area_bbox([poly], h, w)
        ann.update(segmentation=[poly], area=area, bbox=bbox, iscrowd=0)
        if n_kp:
            ann.update(keypoints=[0] * (3 * n_kp), num_keypoints=0)
        return ann
    cx, cy, bw, bh = c[:4]
    bbox = [float((cx - bw / 2) * w), float((cy - bh / 2) * h), float(bw * w), float(bh * h)]
    kps: list[float | int] = []
    for x, y, *v in np.asarray(coords[4:], float).reshape(k, d):
        vis = int(v[0]) if d == 3 else (0 if x == 0 and y == 0 else 2)
        if vis == 0:
            kps += [0, 0, 0]
        else:
            kps += [float(min(max(x, 0.0), 1.0) * w), float(min(max(y, 0.0), 1.0) * h), vis]
    ann.update(segmentation=[], area=bbox[2] * bbox[3], bbox=bbox, iscrowd=0, keypoints=kps,
               num_keypoints=sum(1 for v in kps[2::3] if v > 0))
    return ann


def read(src: Path, report: Report, categories: list[dict] | None, task: str) -> LabelSet:
    """A YOLO seg (`task="seg"`) or pose (`task="pose"`) dataset (its folder or its YAML) as a LabelSet.

    Class names come from `names`; with `categories` (COCO category dicts) the classes are matched by
    name and the categories' ids, keypoint names, skeleton and flip pairs are kept. Without them, ids
    are 1..N in class order, and for pose the keypoints are named kp_0..kp_{K-1} with flip pairs from
    `flip_idx`. Dataset-level problems (no YAML, bad YAML, no names, bad kpt_shape / flip_idx, a class
    not in `categories`) raise InputError; bad label lines, label files without an image and images
    that cannot be read go to `report` (in lenient mode the line / file / image is dropped)."""
    import cv2

    _check_task(task)
    yaml_path = _find_yaml(Path(src))
    doc = read_document(yaml_path)
    if not isinstance(doc, dict):
        raise InputError("expected a mapping at the top level", file=yaml_path)
    names = _names(doc, yaml_path)
    k, d, flip = 0, 0, None
    if task == "pose":
        k, d, flip = _pose_shape(doc, yaml_path)
    elif doc.get("kpt_shape") is not None:
        raise InputError("a pose dataset (it has kpt_shape): read it as yolo-pose", file=yaml_path, field="kpt_shape")
    cats, of_class = _categories(names, categories, task, k, flip, yaml_path)
    root = _root_of(doc, yaml_path)
    sources = _split_sources(doc, root, yaml_path)

    images, annotations = [], []
    seen: set[str] = set()
    expected_labels: set[str] = set()
    for split, files, _dirs in sources:
        for img in files:
            key = os.path.abspath(img)
            if key in seen:
                continue
            seen.add(key)
            label = _label_path(img)
            expected_labels.add(os.path.abspath(label))
            try:
                found = img.is_file()
            except (OSError, ValueError):
                found = False
            pixels = cv2.imread(str(img), cv2.IMREAD_COLOR) if found else None
            if pixels is None:
                report.bad(img, f"image {_rel(img, root)}", "image",
                           "cannot be read as an image (cv2.imread)" if found else "image file not found")
                continue
            h, w = pixels.shape[:2]
            image_id = len(images) + 1
            anns = []
            if label.is_file():
                rel = _rel(label, root)
                try:
                    text = label.read_text(encoding="utf-8")
                except UnicodeDecodeError:
                    report.bad(label, f"label file {rel}", "encoding", "not UTF-8 text")
                    continue  # the image goes too: without its labels it would be taken as background
                except OSError as exc:
                    report.bad(label, f"label file {rel}", "file", f"cannot read ({exc.__class__.__name__})")
                    continue  # the image goes too: without its labels it would be taken as background
                for n, line in enumerate(text.splitlines(), start=1):
                    if not line.strip():
                        continue
                    parsed = _parse_line(line, (str(label), f"line {n} of {rel}"), report, len(names), task, k, d)
                    if parsed is not None:
                        anns.append(_annotation(of_class[parsed[0]], parsed[1], task, k, d, w, h))
            images.append({"id": image_id, "file_name": _rel(img, root), "width": int(w), "height": int(h),
                           "source": str(img.absolute()), "split": split})
            for a in anns:
                annotations.append({"id": len(annotations) + 1, "image_id": image_id, **a})
    # label files without an image, in the label folders of the image folders listed
    for _split, _files, dirs in sources:
        for label_dir in sorted({_label_dir(p) for p in dirs}, key=str):
            if not label_dir.is_dir():
                continue
            for label in sorted(label_dir.rglob("*.txt"), key=str):
                if label.is_file() and os.path.abspath(label) not in expected_labels:
                    expected_labels.add(os.path.abspath(label))  # reported once
                    report.bad(label, f"label file {_rel(label, root)}", "image",
                               f"no image for this label file (expected {label.stem}.<image suffix> under the "
                               "matching images/ folder)")
    return LabelSet(categories=cats, images=images, annotations=annotations,
                    info={"source_format": f"yolo-{task}", "yolo_yaml": str(yaml_path)})


# -- writing ---------------------------------------------------------------------------------------
def _pose_layout(categories: list[dict]) -> tuple[int, list[int]]:
    """(K, flip_idx) shared by all categories, or InputError naming the one that differs."""
    counts = [len(c.get("keypoints", [])) for c in categories]
    k = max(counts)
    if k == 0:
        raise InputError("no category has keypoints; a YOLO pose dataset needs them (write yolo-seg instead)",
                         field="categories")
    ref = categories[counts.index(k)]
    flip_ref = None
    for i, (c, n) in enumerate(zip(categories, counts)):
        if n != k:
            raise InputError(f"category {c['name']!r} has {n} keypoints but {ref['name']!r} has {k}; all categories "
                             "of a YOLO pose dataset share one kpt_shape", field=f"categories[{i}].keypoints")
        flip = list(range(k))
        for a, b in c.get("flip_pairs", []) or []:
            if not (1 <= a <= k and 1 <= b <= k and a != b and flip[a - 1] == a - 1 and flip[b - 1] == b - 1):
                raise InputError(f"category {c['name']!r}: flip pair {[a, b]} is not a pair of distinct, unpaired "
                                 f"1-based keypoint indices <= {k}", field=f"categories[{i}].flip_pairs")
            flip[a - 1], flip[b - 1] = b - 1, a - 1
        if flip_ref is None:
            flip_ref = flip
        elif flip != flip_ref:
            raise InputError(f"category {c['name']!r} has other flip pairs than {categories[0]['name']!r}; all "
                             "categories of a YOLO pose dataset share one flip_idx",
                             field=f"categories[{i}].flip_pairs")
    return k, flip_ref


def _shoelace(poly: list[float]) -> float:
    xy = np.asarray(poly, float).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _mask_polygons(mask: np.ndarray) -> list[list[float]]:
    """External contours of a mask as polygons along the pixels' outer edges (COCO coords)."""
    import cv2

    ys, xs = np.nonzero(mask)
    if not len(xs):
        return []
    x0, y0 = int(xs.min()), int(ys.min())
    crop = mask[y0:ys.max() + 1, x0:xs.max() + 1].astype(np.uint8)
    s = int(max(1, min(8, math.isqrt(MAX_SUPERSAMPLED_PX // crop.size))))
    up = np.pad(crop.repeat(s, axis=0).repeat(s, axis=1), 1)
    contours, _ = cv2.findContours(up, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in sorted(contours, key=cv2.contourArea, reverse=True):
        approx = cv2.approxPolyDP(c, 0.5 * s, True).reshape(-1, 2)
        if len(approx) < 3:
            approx = c.reshape(-1, 2)
        if len(approx) < 3:  # a single (supersampled) pixel: its square
            px, py = approx[0]
            approx = np.array([[px, py], [px + 1, py], [px + 1, py + 1], [px, py + 1]]) - 0.5
        pts = (approx.astype(float) - 1 + 0.5) / s + [x0, y0]
        out.append([float(v) for v in pts.ravel()])
    return out


def _bridged(parts: list[list[float]]) -> list[float]:
    """One polygon covering several disjoint parts, for formats with one polygon per instance.

    The largest part is walked once; at its vertex nearest to each other part the walk detours
    along a zero-width slit to that part, goes round it and comes back, so the polygon's area is
    the union of the parts (the slits add no area under COCO's rasteriser)."""
    rings = [np.asarray(p, float).reshape(-1, 2) for p in sorted(parts, key=_shoelace, reverse=True)]
    main, detours = rings[0], {}
    for ring in rings[1:]:
        d = np.linalg.norm(main[:, None, :] - ring[None, :, :], axis=2)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        loop = np.concatenate([np.roll(ring, -j, axis=0), ring[j:j + 1]])  # round the part, back to its entry
        detours.setdefault(int(i), []).append(loop)
    pts = []
    for i, v in enumerate(main):
        pts.append(v)
        for loop in detours.get(i, []):
            pts.extend(loop)
            pts.append(v)
    return [float(c) for c in np.asarray(pts).ravel()]


def _polygon_of(seg: Any, h: int, w: int) -> list[float] | None:
    if isinstance(seg, list):
        parts = [p for p in seg if isinstance(p, list) and len(p) >= 6]
    elif isinstance(seg, dict) and "counts" in seg:
        parts = _mask_polygons(mask_of(seg, h, w))
    else:
        return None
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else _bridged(parts)


def _box_of(a: dict, h: int, w: int) -> list[float] | None:
    if a.get("bbox") is not None and len(a["bbox"]) == 4:
        return [float(v) for v in a["bbox"]]
    seg = a.get("segmentation")
    if isinstance(seg, list) and any(len(p) >= 6 for p in seg):
        return polygon_area_bbox([p for p in seg if len(p) >= 6], h, w)[1]
    if isinstance(seg, dict) and "counts" in seg:
        ys, xs = np.nonzero(mask_of(seg, h, w))
        if len(xs):
            return [float(xs.min()), float(ys.min()), float(xs.max() + 1 - xs.min()), float(ys.max() + 1 - ys.min())]
    return None


def _fmt(v: float) -> str:
    return f"{min(max(v, 0.0), 1.0):.{DECIMALS}f}"


def _split_of(im: dict) -> str:
    split = im.get("split") or "train"
    if split not in SPLITS:
        raise InputError(f"image {im.get('id')} ({im.get('file_name')}): split {split!r}; expected one of "
                         f"{', '.join(SPLITS)}", field="split")
    return split


def write(ls: LabelSet, dst: Path, task: str) -> None:
    """Write `ls` as a YOLO seg or pose dataset into the existing empty folder `dst` (see the module
    docstring for what each task keeps: seg writes the largest part of multi-part polygons only)."""
    _check_task(task)
    dst = Path(dst)
    cats = ls.categories
    if not cats:
        raise InputError("no categories to write", field="categories")
    class_of = {c["id"]: i for i, c in enumerate(cats)}
    k, flip = _pose_layout(cats) if task == "pose" else (0, [])
    by_image = ls.annotations_by_image()
    used: dict[str, set[str]] = {s: set() for s in SPLITS}
    for im in ls.images:
        split = _split_of(im)
        src = im.get("source")
        if not src or not Path(src).is_file():
            raise InputError(f"image {im.get('id')} ({im.get('file_name')}): image file not found ({src}); a YOLO "
                             "dataset needs the images", field="source")
        src = Path(src)
        stem, suffix = src.stem, src.suffix
        if stem.lower() in used[split]:
            stem = f"{stem}_{im['id']}"
            n = 2
            while stem.lower() in used[split]:
                stem, n = f"{src.stem}_{im['id']}_{n}", n + 1
        used[split].add(stem.lower())
        w, h = im["width"], im["height"]
        lines = []
        for a in by_image.get(im["id"], []):
            rec = f"annotation {a.get('id')} (image {im['id']})"
            if a.get("iscrowd"):
                continue
            if a.get("category_id") not in class_of:
                raise InputError(f"{rec}: unknown category {a.get('category_id')!r}", field="category_id")
            cls = class_of[a["category_id"]]
            if task == "seg":
                poly = _polygon_of(a.get("segmentation"), h, w)
                if poly is None:
                    continue
                xy = np.asarray(poly, float).reshape(-1, 2) / [w, h]
                lines.append(" ".join([str(cls)] + [_fmt(v) for v in xy.ravel()]))
                continue
            box = _box_of(a, h, w)
            if box is None:
                raise InputError(f"{rec}: no bbox and no segmentation to take it from; a YOLO pose line needs a box",
                                 field="bbox")
            x0, y0 = min(max(box[0], 0.0), w), min(max(box[1], 0.0), h)
            x1, y1 = min(max(box[0] + box[2], 0.0), w), min(max(box[1] + box[3], 0.0), h)
            kps = a.get("keypoints") or [0] * (3 * k)
            if len(kps) != 3 * k:
                raise InputError(f"{rec}: {len(kps) // 3} keypoints; kpt_shape has {k}", field="keypoints")
            vals = [str(cls), _fmt((x0 + x1) / 2 / w), _fmt((y0 + y1) / 2 / h), _fmt((x1 - x0) / w),
                    _fmt((y1 - y0) / h)]
            for j in range(k):
                x, y, v = kps[3 * j:3 * j + 3]
                v = int(round(v))
                vals += ["0", "0", "0"] if v == 0 else [_fmt(x / w), _fmt(y / h), str(v)]
            lines.append(" ".join(vals))
        (dst / "images" / split).mkdir(parents=True, exist_ok=True)
        (dst / "labels" / split).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst / "images" / split / f"{stem}{suffix}")
        (dst / "labels" / split / f"{stem}.txt").write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    present = [s for s in SPLITS if used[s]]
    if not present:
        (dst / "images" / "train").mkdir(parents=True, exist_ok=True)
        (dst / "labels" / "train").mkdir(parents=True, exist_ok=True)
        present = ["train"]
    # no `path`: Ultralytics then resolves train/val against this YAML's folder (a relative `path`
    # would be taken against its global datasets folder instead)
    doc: dict[str, Any] = {}
    for s in ("train", "val"):
        doc[s] = f"images/{s if s in present else present[0]}"
    if "test" in present:
        doc["test"] = "images/test"
    doc["names"] = [c["name"] for c in cats]
    if task == "pose":
        doc["kpt_shape"] = [k, 3]
        doc["flip_idx"] = flip
    header = (f"# Ultralytics YOLO {'segmentation' if task == 'seg' else 'pose'} dataset written by binpick "
              "(annotate-convert); splits are relative to this file.\n")
    (dst / "data.yaml").write_text(header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None,
                                                           allow_unicode=True), encoding="utf-8")
