"""Plain COCO label files (instances / keypoints JSON), including Roboflow's COCO export.

Reading: `src` is a JSON file or a folder holding one of `_annotations.coco.json` (Roboflow, one per
split folder), `annotations.json`, `coco.json`, or a single `annotations/*.json`; or a Roboflow
export root whose split folders (train / valid / test) each hold `_annotations.coco.json`, which
are read into one set with each image's `split` (Roboflow's "valid" becomes "val") and ids renumbered. Images are looked
up beside the JSON, then in `images/`. Roboflow quirk: its export adds a category with id 0 that is
only the supercategory of the real classes; it is dropped when no annotation uses it. Every other
field of every record is kept, so COCO -> binpick -> COCO loses nothing (RLE crowd masks included).

Writing: `annotations.json` (COCO, with any binpick extensions kept) and `images/` copies.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import LabelSet, Report, output_names

CANDIDATES = ("_annotations.coco.json", "annotations.json", "coco.json")
INTERNAL = ("source",)


def find_json(src: Path) -> Path:
    if src.is_file():
        return src
    if not src.is_dir():
        raise InputError("not found", file=src, field="SRC")
    for name in CANDIDATES:
        if (src / name).is_file():
            return src / name
    found = sorted((src / "annotations").glob("*.json")) if (src / "annotations").is_dir() else []
    if len(found) == 1:
        return found[0]
    raise InputError(f"no COCO file: expected one of {', '.join(CANDIDATES)} or a single annotations/*.json",
                     file=src, field="SRC")


ROBOFLOW_SPLITS = {"train": "train", "valid": "val", "val": "val", "test": "test"}


def read(src: Path, report: Report, categories: list[dict] | None = None) -> LabelSet:
    src = Path(src)
    splits = [src / name for name in ROBOFLOW_SPLITS if (src / name / "_annotations.coco.json").is_file()]
    if src.is_dir() and not any((src / n).is_file() for n in CANDIDATES) and splits:
        return _read_roboflow_root(splits, report, categories)
    return _read_one(src, report, categories)


def _read_roboflow_root(splits: list[Path], report: Report, categories: list[dict] | None) -> LabelSet:
    parts = [_read_one(s, report, categories) for s in splits]
    for s, ls in zip(splits[1:], parts[1:]):
        if [c["name"] for c in ls.categories] != [c["name"] for c in parts[0].categories]:
            raise InputError("categories differ from the first split's", file=s / "_annotations.coco.json",
                             field="categories")
    out = LabelSet(categories=parts[0].categories, images=[], annotations=[], info=parts[0].info)
    for s, ls in zip(splits, parts):
        ids = {}
        for im in ls.images:
            ids[im["id"]] = len(out.images) + 1
            out.images.append(dict(im, id=ids[im["id"]], split=ROBOFLOW_SPLITS[s.name]))
        for a in ls.annotations:
            if a.get("image_id") in ids:
                out.annotations.append(dict(a, id=len(out.annotations) + 1, image_id=ids[a["image_id"]]))
            else:
                report.bad(s / "_annotations.coco.json", f"annotation {a.get('id')}", "image_id",
                           f"unknown image id {a.get('image_id')!r}")
    return out


def _read_one(src: Path, report: Report, categories: list[dict] | None) -> LabelSet:
    path = find_json(Path(src))
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InputError("expected a JSON object", file=path)
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key, [] if key == "annotations" else None), list):
            raise InputError("expected a list", file=path, field=key)
    for i, c in enumerate(doc["categories"]):
        if not (isinstance(c, dict) and isinstance(c.get("id"), int) and isinstance(c.get("name"), str)):
            raise InputError("expected a mapping with an integer id and a name", file=path, field=f"categories[{i}]")
    cats = [dict(c) for c in doc["categories"]]
    used = {a.get("category_id") for a in doc.get("annotations", []) if isinstance(a, dict)
            and isinstance(a.get("category_id"), int)}
    supers = {c.get("supercategory") for c in cats if isinstance(c.get("supercategory"), str)}
    cats = [c for c in cats if not (c["id"] == 0 and c["id"] not in used and c["name"] in supers)]
    if categories:
        # a categories file may add keypoint names, skeleton, flip pairs and sigmas to known classes
        extra = {c["name"]: c for c in categories}
        for c in cats:
            given = extra.get(c["name"], {}).get("keypoints")
            if given is not None and c.get("keypoints") and given != c["keypoints"]:
                # flip pairs and sigmas are per keypoint index: another order would attach them wrongly
                raise InputError(f"category {c['name']!r} has keypoints {c['keypoints']} here but {given} in the "
                                 "categories file", file=path, field="categories.keypoints")
            for key in ("keypoints", "skeleton", "flip_pairs", "kpt_oks_sigmas"):
                if key in extra.get(c["name"], {}) and key not in c:
                    c[key] = extra[c["name"]][key]
    base = path.parent
    images = []
    for i, im in enumerate(doc["images"]):
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            report.bad(path, f"images[{i}]", "id/file_name", "expected an image record with id and file_name")
            continue
        im = dict(im)
        if not isinstance(im["file_name"], str) or not im["file_name"]:
            report.bad(path, f"images[{i}]", "file_name", f"expected a file name, got {im['file_name']!r}")
            continue
        for folder in (base, base / "images", base.parent / "images"):
            if (folder / im["file_name"]).is_file():
                im["source"] = str((folder / im["file_name"]).resolve())
                break
        else:
            im["source"] = None
        images.append(im)
    anns = []
    for i, a in enumerate(doc.get("annotations", [])):
        if not isinstance(a, dict) or not all(k in a for k in ("id", "image_id", "category_id")):
            report.bad(path, f"annotations[{i}]", "id/image_id/category_id", "expected id, image_id and category_id")
            continue
        anns.append(dict(a))
    info = doc.get("info", {}) if isinstance(doc.get("info"), dict) else {}
    extra = {k: doc[k] for k in ("licenses",) if k in doc}
    return LabelSet(categories=cats, images=images, annotations=anns, info={**info, **extra})


def write(ls: LabelSet, dst: Path) -> None:
    (dst / "images").mkdir(exist_ok=True)
    images = []
    # original names come back (binpick renames images by id), made unique within the folder
    named = [dict(im, file_name=im.get("original_file_name", im["file_name"])) for im in ls.images]
    names = output_names(named)
    for im in ls.images:
        rec = {k: v for k, v in im.items() if k not in INTERNAL and k != "original_file_name"}
        name = names[im["id"]]
        if im.get("source"):
            shutil.copyfile(im["source"], dst / "images" / name)
        rec["file_name"] = name
        images.append(rec)
    info = {k: v for k, v in ls.info.items() if k != "licenses"}
    doc = {"info": info, "licenses": ls.info.get("licenses", []), "images": images,
           "annotations": ls.annotations, "categories": ls.categories}
    write_json(dst / "annotations.json", doc, compact=True)
