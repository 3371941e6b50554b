"""annotate-convert: labelled datasets from one format to another, and dataset operations.

Formats (`--from` / `--to`): binpick (our dataset folder), coco (plain COCO, Roboflow's export),
via (VGG Image Annotator 2.x), labelme, yolo-seg, yolo-pose. Operations: convert (one SRC), merge
(several SRC: image and annotation ids renumbered, categories unified by name) and split (train /
val (/ test) by ratio, seeded, optionally stratified by class; an image is never in two splits).

Every reader reports bad records through a Report: strict (default) stops with exit 2 naming the
file, the record and the field; lenient drops them and writes `dropped.json` beside the output.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import categories as categories_fmt
from binpick_cli.formats.atomic import atomic_dir, write_json
from binpick_cli.formats.label_set import LabelSet, Report, check
from binpick_cli.formats.provenance import make_meta

STAGE = "annotate-convert"
FORMATS = ("binpick", "coco", "via", "labelme", "yolo-seg", "yolo-pose", "bop", "dope")
OPERATIONS = ("convert", "merge", "split")


@dataclasses.dataclass(frozen=True)
class Params:
    from_format: str = "binpick"
    to_format: str = "binpick"
    operation: str = "convert"
    categories: str = ""
    check_images: bool = True
    lenient: bool = False
    split_ratios: tuple[float, ...] = (0.8, 0.2)
    split_names: tuple[str, ...] = ("train", "val", "test")
    stratify: bool = False

    def __post_init__(self) -> None:
        for name in ("from_format", "to_format"):
            if getattr(self, name) not in FORMATS:
                raise ValueError(f"{name}: expected one of {', '.join(FORMATS)}, got {getattr(self, name)!r}")
        if self.operation not in OPERATIONS:
            raise ValueError(f"operation: expected one of {', '.join(OPERATIONS)}, got {self.operation!r}")
        if not 2 <= len(self.split_ratios) <= len(self.split_names) or min(self.split_ratios) <= 0:
            raise ValueError(f"split_ratios: expected 2 to {len(self.split_names)} positive ratios, "
                             f"got {list(self.split_ratios)}")
        if len(set(self.split_names)) != len(self.split_names):
            raise ValueError("split_names: expected distinct names")


def _reader(fmt: str) -> Callable[[Path, Report, list[dict] | None], LabelSet]:
    from binpick_cli.formats import coco_labels, dataset

    if fmt == "binpick":
        return dataset.read_labelset
    if fmt == "coco":
        return coco_labels.read
    if fmt == "via":
        from binpick_cli.formats import via

        return via.read
    if fmt == "labelme":
        from binpick_cli.formats import labelme

        return labelme.read
    if fmt in ("bop", "dope"):
        import importlib

        return importlib.import_module(f"binpick_cli.formats.{fmt}").read
    from binpick_cli.formats import yolo

    task = fmt.split("-")[1]
    return lambda src, report, cats: yolo.read(src, report, cats, task)


def _writer(fmt: str) -> Callable[[LabelSet, Path], None]:
    from binpick_cli.formats import coco_labels, dataset

    if fmt == "binpick":
        return dataset.write_labelset
    if fmt == "coco":
        return coco_labels.write
    if fmt == "via":
        from binpick_cli.formats import via

        return via.write
    if fmt == "labelme":
        from binpick_cli.formats import labelme

        return labelme.write
    if fmt in ("bop", "dope"):
        import importlib

        return importlib.import_module(f"binpick_cli.formats.{fmt}").write
    from binpick_cli.formats import yolo

    task = fmt.split("-")[1]
    return lambda ls, dst: yolo.write(ls, dst, task)


def read(src: Path, params: Params, report: Report) -> LabelSet:
    """Read and check one source dataset."""
    src = Path(src)
    if not src.exists():
        raise InputError("not found", file=src, field="SRC")
    cats = categories_fmt.load(params.categories) if params.categories else None
    ls = _reader(params.from_format)(src, report, cats)
    return check(ls, report, src, params.check_images)


def merge(sets: list[LabelSet], sources: list[Path]) -> LabelSet:
    """One LabelSet from several: categories unified by name (keypoint lists must agree), image
    and annotation ids renumbered from 1 in input order."""
    cats: list[dict] = []
    by_name: dict[str, dict] = {}
    for ls, src in zip(sets, sources):
        for c in ls.categories:
            known = by_name.get(c["name"])
            if known is None:
                c2 = dict(c, id=len(cats) + 1)
                cats.append(c2)
                by_name[c["name"]] = c2
            elif known.get("keypoints", []) != c.get("keypoints", []):
                raise InputError(f"category {c['name']!r} has keypoints {c.get('keypoints', [])}, but "
                                 f"{known.get('keypoints', [])} in an earlier source", file=src, field="categories")
    out = LabelSet(categories=cats, images=[], annotations=[], info={"description": "merged by binpick"})
    for ls, src in zip(sets, sources):
        cat_map = {c["id"]: by_name[c["name"]]["id"] for c in ls.categories}
        img_map = {}
        for im in ls.images:
            img_map[im["id"]] = len(out.images) + 1
            out.images.append(dict(im, id=img_map[im["id"]], merged_from=str(src)))
            if im["id"] in ls.frames:
                out.frames[img_map[im["id"]]] = ls.frames[im["id"]]
        for a in ls.annotations:
            out.annotations.append(dict(a, id=len(out.annotations) + 1, image_id=img_map[a["image_id"]],
                                        category_id=cat_map[a["category_id"]]))
    return out


def split(ls: LabelSet, ratios: tuple[float, ...], names: tuple[str, ...], seed: int,
          stratify: bool) -> dict[str, LabelSet]:
    """Disjoint subsets of images by ratio (largest-remainder rounding per group), seeded.

    With `stratify`, images are grouped by their most frequent category and each group is split
    by the ratios, so every class keeps its share in every split."""
    rng = np.random.default_rng(seed)
    by_image = ls.annotations_by_image()
    groups: dict[object, list[int]] = {}
    for im in ls.images:
        key = None
        if stratify:
            cats = [a["category_id"] for a in by_image.get(im["id"], [])]
            key = max(set(cats), key=lambda c: (cats.count(c), -c)) if cats else -1
        groups.setdefault(key, []).append(im["id"])
    weights = np.asarray(ratios, float) / sum(ratios)
    assign: dict[int, str] = {}
    for key in sorted(groups, key=lambda k: (k is None, k if k is not None else 0)):
        ids = [groups[key][i] for i in rng.permutation(len(groups[key]))]
        exact = weights * len(ids)
        counts = np.floor(exact).astype(int)
        for i in np.argsort(-(exact - counts), kind="stable")[: len(ids) - counts.sum()]:
            counts[i] += 1
        start = 0
        for name, n in zip(names, counts):
            for image_id in ids[start:start + n]:
                assign[image_id] = name
            start += n
    out = {}
    for name in names[: len(ratios)]:
        images = [dict(im, split=name) for im in ls.images if assign[im["id"]] == name]
        keep = {im["id"] for im in images}
        out[name] = LabelSet(categories=ls.categories, images=images,
                             annotations=[a for a in ls.annotations if a["image_id"] in keep],
                             frames={k: v for k, v in ls.frames.items() if k in keep}, info=dict(ls.info))
    return out


def compute(sources: list[Path], params: Params, seed: int = 0) -> tuple[dict[str, LabelSet], Report]:
    """The output LabelSets ({"": one} for convert / merge, {split name: ...} for split)."""
    report = Report(lenient=params.lenient)
    if params.operation == "merge":
        if len(sources) < 2:
            raise InputError("merge needs at least two SRC datasets", field="SRC")
        sets = [read(s, params, report) for s in sources]
        return {"": merge(sets, list(sources))}, report
    if len(sources) != 1:
        raise InputError(f"{params.operation} takes one SRC dataset, got {len(sources)} (merge takes several)",
                         field="SRC")
    ls = read(sources[0], params, report)
    if params.operation == "split":
        return split(ls, params.split_ratios, params.split_names, seed, params.stratify), report
    return {"": ls}, report


def run(sources: list[str | Path], out: str | Path, params: Params, seed: int = 0) -> Report:
    """Convert / merge / split into folder `out` (atomically); return the report of dropped records."""
    sources = [Path(s) for s in sources]
    outputs, report = compute(sources, params, seed)
    writer = _writer(params.to_format)
    with atomic_dir(out) as tmp:
        for name, ls in outputs.items():
            dst = tmp / name if name else tmp
            dst.mkdir(exist_ok=True)
            writer(ls, dst)
        if report.problems:
            write_json(tmp / "dropped.json", {"schema": "binpick.dropped", "schema_version": 1,
                                              "count": len(report.problems),
                                              "records": [dataclasses.asdict(p) for p in report.problems]})
        write_json(tmp / "meta.json", make_meta(STAGE, params_mod.to_dict(params), seed, sources,
                                                {"dropped": len(report.problems),
                                                 "outputs": {n or ".": {"images": len(ls.images),
                                                                         "annotations": len(ls.annotations)}
                                                             for n, ls in outputs.items()}}))
    return report
