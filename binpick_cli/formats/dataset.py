"""Dataset folder: `coco.json` + `rgb/NNNNNN.png` + `frames/NNNNNN.npz` (+ `objects/`, `preview/`,
`meta.json`). Written by render-dataset and annotate-convert; see FORMATS.md for every field.

COCO records carry binpick extensions (camera K, T_world_from_cam, T_cam_from_obj, npz row...) so
that a COCO-only reader loses nothing it needs. Frames are written as deterministic npz files (zip
entries with a fixed timestamp), so the same render gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import io
import shutil
import zipfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats import bin as bin_fmt
from binpick_cli.formats.atomic import atomic_dir, write_json
from binpick_cli.formats.document import check_header, read_document

SCHEMA = "binpick.dataset"
SCHEMA_VERSION = 1
FRAME_SCHEMA_VERSION = 1
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


@dataclasses.dataclass(eq=False)
class Frame:
    """One rendered or imported frame, as stored in frames/NNNNNN.npz. N instances, image (H,W)."""

    depth_m: np.ndarray  # (H,W) float32, sensor-like depth, 0 = no measurement
    depth_clean_m: np.ndarray  # (H,W) float32, exact rendered depth, 0 = nothing rendered
    inst_mask: np.ndarray  # (H,W) uint16, 0 = background, i + 1 = instance row i
    K: np.ndarray  # (3,3) float64
    T_world_from_cam: np.ndarray  # (4,4) float64
    T_cam_from_obj: np.ndarray  # (N,4,4) float64
    object_names: np.ndarray  # (N,) str
    class_names: np.ndarray  # (N,) str
    category_ids: np.ndarray  # (N,) int32, COCO category id
    visib_fract: np.ndarray  # (N,) float32
    px_count_visib: np.ndarray  # (N,) int32
    px_count_all: np.ndarray  # (N,) int32, unoccluded silhouette pixels inside the image
    ann_ids: np.ndarray  # (N,) int64, COCO annotation id, -1 = no annotation (no visible pixel)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["schema_version"] = np.array(FRAME_SCHEMA_VERSION, dtype=np.int32)
        return out


FRAME_SPEC: dict[str, tuple[tuple, tuple[str, ...]]] = {
    # name: (shape with None for free dims / "H","W","N", accepted dtype kinds)
    "depth_m": (("H", "W"), ("f",)),
    "depth_clean_m": (("H", "W"), ("f",)),
    "inst_mask": (("H", "W"), ("u", "i")),
    "K": ((3, 3), ("f",)),
    "T_world_from_cam": ((4, 4), ("f",)),
    "T_cam_from_obj": (("N", 4, 4), ("f",)),
    "object_names": (("N",), ("U",)),
    "class_names": (("N",), ("U",)),
    "category_ids": (("N",), ("i", "u")),
    "visib_fract": (("N",), ("f",)),
    "px_count_visib": (("N",), ("i", "u")),
    "px_count_all": (("N",), ("i", "u")),
    "ann_ids": (("N",), ("i",)),
}


def save_frame(path: str | Path, frame: Frame, compress: bool = False) -> None:
    """Write a frame npz deterministically (fixed zip timestamps, sorted entry names); `compress`
    deflates the entries (np.load reads both)."""
    arrays = frame.arrays()
    mode = dict(compression=zipfile.ZIP_DEFLATED, compresslevel=1) if compress else dict(compression=zipfile.ZIP_STORED)
    with zipfile.ZipFile(path, "w", **mode) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_DATE)
            info.external_attr = 0o644 << 16
            info.compress_type = zf.compression  # a ZipInfo does not inherit the archive's setting
            zf.writestr(info, buf.getvalue(), compresslevel=1 if compress else None)


def validate_frame(arrays: dict[str, np.ndarray], source: str | Path) -> None:
    version = arrays.get("schema_version")
    if version is None:
        raise InputError("missing", file=source, field="schema_version")
    if version.size != 1 or int(version.reshape(-1)[0]) != FRAME_SCHEMA_VERSION:
        raise InputError(f"expected {FRAME_SCHEMA_VERSION}, got {version.tolist()}", file=source, field="schema_version")
    dims: dict[str, int] = {}
    for name, (shape, kinds) in FRAME_SPEC.items():
        if name not in arrays:
            raise InputError("missing", file=source, field=name)
        a = arrays[name]
        if a.dtype.kind not in kinds:
            raise InputError(f"expected dtype kind {'/'.join(kinds)}, got {a.dtype}", file=source, field=name)
        if a.ndim != len(shape):
            raise InputError(f"expected shape {shape}, got {a.shape}", file=source, field=name)
        for want, got in zip(shape, a.shape):
            if isinstance(want, str):
                if dims.setdefault(want, got) != got:
                    raise InputError(f"expected {want}={dims[want]} (shape {shape}), got {a.shape}", file=source, field=name)
            elif want != got:
                raise InputError(f"expected shape {shape}, got {a.shape}", file=source, field=name)


def load_frame(path: str | Path) -> Frame:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(f"not a readable npz file ({exc})", file=path) from None
    validate_frame(arrays, path)
    return Frame(**{f.name: arrays[f.name] for f in dataclasses.fields(Frame)})


def empty_coco(categories: list[dict], info: dict | None = None) -> dict:
    return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION,
            "info": {"description": "binpick dataset", **(info or {})}, "licenses": [],
            "images": [], "annotations": [], "categories": categories}


def validate_coco(doc: Any, source: str | Path, records: bool = True) -> dict:
    """Check a dataset coco.json; raise InputError naming the first bad field. With records=False
    only the header and the top-level lists (annotate-convert checks records itself, leniently)."""
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key), list):
            raise InputError("expected a list", file=source, field=key)
    if "bin" in doc:
        bin_fmt.validate(doc["bin"], source, prefix="bin.")
    if not records:
        return doc
    cats = {}
    for i, c in enumerate(doc["categories"]):
        for key in ("id", "name"):
            if key not in c:
                raise InputError("missing", file=source, field=f"categories[{i}].{key}")
        cats[c["id"]] = c
    images = {}
    for i, im in enumerate(doc["images"]):
        for key in ("id", "file_name", "width", "height"):
            if key not in im:
                raise InputError("missing", file=source, field=f"images[{i}].{key}")
        if im["id"] in images:
            raise InputError(f"duplicate image id {im['id']}", file=source, field=f"images[{i}].id")
        images[im["id"]] = im
        if "K" in im and np.asarray(im["K"]).shape != (3, 3):
            raise InputError(f"expected shape (3, 3), got {np.asarray(im['K']).shape}", file=source, field=f"images[{i}].K")
        if "T_world_from_cam" in im and np.asarray(im["T_world_from_cam"]).shape != (4, 4):
            raise InputError("expected shape (4, 4)", file=source, field=f"images[{i}].T_world_from_cam")
    seen = set()
    for i, a in enumerate(doc["annotations"]):
        pre = f"annotations[{i}]"
        for key in ("id", "image_id", "category_id", "bbox", "area", "iscrowd"):
            if key not in a:
                raise InputError("missing", file=source, field=f"{pre}.{key}")
        if a["id"] in seen:
            raise InputError(f"duplicate annotation id {a['id']}", file=source, field=f"{pre}.id")
        seen.add(a["id"])
        if a["image_id"] not in images:
            raise InputError(f"unknown image id {a['image_id']}", file=source, field=f"{pre}.image_id")
        if a["category_id"] not in cats:
            raise InputError(f"unknown category id {a['category_id']}", file=source, field=f"{pre}.category_id")
        if len(a["bbox"]) != 4:
            raise InputError(f"expected [x, y, w, h], got {a['bbox']!r}", file=source, field=f"{pre}.bbox")
        nk = len(cats[a["category_id"]].get("keypoints", []))
        if "keypoints" in a and len(a["keypoints"]) != 3 * nk:
            raise InputError(f"expected {3 * nk} values (x, y, v per keypoint of the category), got {len(a['keypoints'])}",
                             file=source, field=f"{pre}.keypoints")
        if "T_cam_from_obj" in a and np.asarray(a["T_cam_from_obj"]).shape != (4, 4):
            raise InputError("expected shape (4, 4)", file=source, field=f"{pre}.T_cam_from_obj")
    return doc


def load_coco(path: str | Path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "coco.json"
    return validate_coco(read_document(path), path)


def save_coco(path: str | Path, doc: dict) -> None:
    validate_coco(doc, path)
    write_json(path, doc, compact=True)


def merge(shard_dirs: Iterable[str | Path], out: str | Path, meta: dict | None = None) -> Path:
    """Reunite shard folders (same categories, disjoint image ids) into one dataset folder."""
    shard_dirs = [Path(d) for d in shard_dirs]
    if not shard_dirs:
        raise InputError("expected at least one shard folder", field="inputs")
    docs = [load_coco(d / "coco.json") for d in shard_dirs]
    base = docs[0]
    for d, doc in zip(shard_dirs[1:], docs[1:]):
        if doc["categories"] != base["categories"]:
            raise InputError("categories differ from the first shard's", file=d / "coco.json", field="categories")
    for key, what in (("images", "image"), ("annotations", "annotation")):
        ids: dict[int, Path] = {}
        for d, doc in zip(shard_dirs, docs):
            for rec in doc[key]:
                if rec["id"] in ids:
                    raise InputError(f"{what} id {rec['id']} is also in {ids[rec['id']]}", file=d / "coco.json",
                                     field=f"{key}.id")
                ids[rec["id"]] = d
    merged = dict(base)  # keeps the key order of a single run's coco.json
    merged["info"] = dict(base.get("info", {}))
    if "shard" in merged["info"]:
        merged["info"]["shard"] = None
    merged["images"] = sorted((im for doc in docs for im in doc["images"]), key=lambda im: im["id"])
    merged["annotations"] = sorted((a for doc in docs for a in doc["annotations"]), key=lambda a: a["id"])
    with atomic_dir(out) as tmp:
        for d in shard_dirs:
            for sub in sorted(p for p in d.rglob("*") if p.is_file()):
                rel = sub.relative_to(d)
                if rel.parts[0] in ("coco.json", "meta.json"):
                    continue
                dst = tmp / rel
                if dst.exists():
                    if rel.parts[0] == "objects":
                        continue  # every shard carries the same object models
                    raise InputError(f"{rel} is in two shards", file=sub, field="inputs")
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(sub, dst)
        save_coco(tmp / "coco.json", merged)
        if meta is not None:
            write_json(tmp / "meta.json", meta)
    return Path(out)


def object_folder(dataset_dir: str | Path, name: str) -> Path | None:
    """Folder of object model `name` for a dataset: its own copy objects/NAME/, else the built-in
    of that name, else None."""
    from binpick_cli.formats import object_model

    local = Path(dataset_dir) / "objects" / name
    if (local / "object.yaml").is_file():
        return local
    return object_model.resolve_folder(name) if name in object_model.builtin_names() else None


def keypoint_symmetries(dataset_dir: str | Path | None, coco_doc: dict) -> dict[int, np.ndarray]:
    """Keypoint permutations per category id: (P, K) int64, identity first (see geometry/symmetry.py
    for the convention: `gt[p]` is an equally valid label of ground truth `gt`).

    A category's own `kpt_perms` (lists of 0-based indices) wins; else the discrete symmetries of
    `objects/<supercategory>/object.yaml` in the dataset folder, class by category name; identity
    only when neither is there (a plain COCO file, a category of an unknown object)."""
    from binpick_cli.formats import object_model
    from binpick_cli.geometry.symmetry import keypoint_permutations

    source = Path(dataset_dir) / "coco.json" if dataset_dir is not None else "coco.json"
    models: dict[str, object_model.ObjectModel | None] = {}
    out: dict[int, np.ndarray] = {}
    for i, c in enumerate(coco_doc["categories"]):
        names = list(c.get("keypoints") or [])
        k = len(names)
        identity = np.arange(k, dtype=np.int64)[None]
        if "kpt_perms" in c:
            perms = c["kpt_perms"]
            rows = []
            for j, row in enumerate(perms if isinstance(perms, list) else [None]):
                if (not isinstance(row, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in row)
                        or sorted(row) != list(range(k))):
                    raise InputError(f"expected lists that are permutations of 0..{k - 1}", file=source,
                                     field=f"categories[{i}].kpt_perms" + (f"[{j}]" if isinstance(perms, list) else ""))
                if row not in rows:
                    rows.append(row)
            rows = [list(range(k))] + [r for r in rows if r != list(range(k))]
            out[c["id"]] = np.array(rows, dtype=np.int64).reshape(-1, k)
            continue
        out[c["id"]] = identity
        sup = c.get("supercategory")
        if dataset_dir is None or k == 0 or not isinstance(sup, str) or Path(sup).name != sup or sup == "..":
            continue
        folder = Path(dataset_dir) / "objects" / sup
        if sup not in models:
            models[sup] = object_model.load(folder) if (folder / "object.yaml").is_file() else None
        model = models[sup]
        cls = next((oc for oc in model.classes if oc.name == c["name"]), None) if model is not None else None
        if cls is None:
            continue
        if list(cls.keypoint_names) != names:
            raise InputError(f"keypoints {list(cls.keypoint_names)} of class {c['name']!r} in {folder / 'object.yaml'} "
                             f"differ from the category's {names}", file=source, field=f"categories[{i}].keypoints")
        out[c["id"]] = keypoint_permutations(cls.keypoints_obj, model.symmetries_discrete)
    return out


# -- LabelSet bridge (annotate-convert) ----------------------------------------------------------------
def read_labelset(src: str | Path, report, categories: list[dict] | None = None):
    """A binpick dataset folder as a LabelSet (images' `source` and frame npz paths resolved)."""
    from binpick_cli.formats.label_set import LabelSet

    src = Path(src)
    path = src / "coco.json" if src.is_dir() else src
    doc = validate_coco(read_document(path), path, records=False)
    root = src if src.is_dir() else src.parent
    images, frames = [], {}
    for im in doc["images"]:
        if not isinstance(im, dict) or not isinstance(im.get("file_name"), str):
            images.append(im)  # check() reports it
            continue
        im = dict(im)
        path = root / im["file_name"]
        im["source"] = str(path.resolve()) if path.is_file() else None
        if isinstance(im.get("frame_file"), str) and (root / im["frame_file"]).is_file():
            frames[im["id"]] = root / im["frame_file"]
        images.append(im)
    info = dict(doc["info"]) if isinstance(doc.get("info"), dict) else {}
    objects = root / "objects"
    object_dirs = {d.name: d for d in sorted(objects.iterdir()) if (d / "object.yaml").is_file()} if objects.is_dir() else {}
    return LabelSet(categories=[dict(c) if isinstance(c, dict) else c for c in doc["categories"]], images=images,
                    annotations=[dict(a) if isinstance(a, dict) else a for a in doc["annotations"]], frames=frames,
                    info=info, bin=doc.get("bin"), object_dirs=object_dirs)


def write_labelset(ls, dst: Path) -> None:
    """Write a LabelSet as a binpick dataset folder into the (empty) folder `dst`.

    Images keep their bytes and extension as rgb/NNNNNN.<ext> (NNNNNN = image id); frames are
    carried over with their `ann_ids` / `category_ids` rewritten from the annotations' `npz_row`,
    so merged or renumbered datasets stay linked, and deflated again where the source frame was;
    the bin and the object model folders (`objects/NAME`) come along."""
    (dst / "rgb").mkdir(exist_ok=True)
    cat_by_name = {c["name"]: c["id"] for c in ls.categories}
    by_image = ls.annotations_by_image()
    images = []
    for im in ls.images:
        rec = {k: v for k, v in im.items() if k != "source"}
        suffix = Path(im["file_name"]).suffix.lower() or ".png"
        rec["file_name"] = f"rgb/{im['id']:06d}{suffix}"
        if im["file_name"] != rec["file_name"] and "original_file_name" not in rec:
            rec["original_file_name"] = im["file_name"]  # what the labels called it, restored on export
        if im.get("source"):
            shutil.copyfile(im["source"], dst / rec["file_name"])
        if im["id"] in ls.frames:
            held = ls.frames[im["id"]]
            frame = held if isinstance(held, Frame) else load_frame(held)
            ann_ids = np.full(len(frame.object_names), -1, np.int64)
            for a in by_image.get(im["id"], []):
                if "npz_row" in a and 0 <= a["npz_row"] < len(ann_ids):
                    ann_ids[a["npz_row"]] = a["id"]
            frame.ann_ids = ann_ids
            frame.category_ids = np.array([cat_by_name.get(str(n), -1) for n in frame.class_names], np.int32)
            rec["frame_file"] = f"frames/{im['id']:06d}.npz"
            (dst / "frames").mkdir(exist_ok=True)
            save_frame(dst / rec["frame_file"], frame, compress=not isinstance(held, Frame) and _deflated(held))
        else:
            rec.pop("frame_file", None)
        images.append(rec)
    for name, folder in ls.object_dirs.items():
        shutil.copytree(folder, dst / "objects" / name)
    doc = empty_coco(ls.categories, ls.info)
    doc["images"], doc["annotations"] = images, ls.annotations
    if ls.bin is not None:
        doc["bin"] = ls.bin
    save_coco(dst / "coco.json", doc)


def _deflated(npz: Path) -> bool:
    """Whether an .npz file's arrays are stored deflated (np.savez_compressed)."""
    import zipfile

    with zipfile.ZipFile(npz) as z:
        return any(i.compress_type != zipfile.ZIP_STORED for i in z.infolist())


def image_dist(image: dict, source: str | Path, index: int) -> np.ndarray:
    """The image record's OpenCV distortion coefficients (zeros when absent: a render or an
    undistorted image); InputError naming `images[index].dist` when malformed."""
    from binpick_cli.formats.document import is_number

    dist = image.get("dist", [0.0] * 5)
    if not (isinstance(dist, list) and len(dist) in (4, 5, 8, 12, 14) and all(is_number(v) for v in dist)):
        raise InputError("expected OpenCV distortion coefficients: 4, 5, 8, 12 or 14 finite numbers",
                         file=source, field=f"images[{index}].dist")
    return np.asarray(dist, dtype=np.float64)
