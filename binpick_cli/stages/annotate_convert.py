"""annotate-convert: labelled datasets from one format to another, and dataset operations.

Formats (`--from` / `--to`): binpick (our dataset folder), coco (plain COCO, Roboflow's export),
via (VGG Image Annotator 2.x), labelme, yolo-seg, yolo-pose, bop, dope. Operations: convert (one
SRC), merge (several SRC: image and annotation ids renumbered, categories unified by name), split
(train / val (/ test) by ratio, seeded, optionally stratified by class; an image is never in two
splits) and augment (offline photometric + scale copies of training images only).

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
FORMATS = ("binpick", "coco", "via", "labelme", "yolo-seg", "yolo-pose", "bop", "dope")  # keys of _CODECS
OPERATIONS = ("convert", "merge", "split", "augment")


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
    augment_factor: int = 4
    augment_brightness: tuple[float, float] = (-0.15, 0.15)
    augment_contrast: tuple[float, float] = (0.75, 1.25)
    augment_exposure_gamma: tuple[float, float] = (0.7, 1.4)
    augment_noise_std: tuple[float, float] = (0.0, 0.03)
    augment_scale: tuple[float, float] = (0.8, 1.2)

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
        if self.augment_factor < 1:
            raise ValueError("augment_factor: expected >= 1 augmented copies per training image")
        for name in ("augment_brightness", "augment_contrast", "augment_exposure_gamma", "augment_noise_std",
                     "augment_scale"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: expected [low, high] with low <= high")
        if self.augment_scale[0] <= 0 or self.augment_contrast[0] <= 0 or self.augment_exposure_gamma[0] <= 0:
            raise ValueError("augment_scale: expected positive scale, contrast and gamma ranges")
        if self.augment_noise_std[0] < 0:
            raise ValueError("augment_noise_std: expected non-negative noise levels")


# format -> (module in binpick_cli.formats, reader, writer); modules load only when used
_CODECS = {"binpick": ("dataset", "read_labelset", "write_labelset"), "coco": ("coco_labels", "read", "write"),
           "via": ("via", "read", "write"), "labelme": ("labelme", "read", "write"), "bop": ("bop", "read", "write"),
           "dope": ("dope", "read", "write"), "yolo-seg": ("yolo", "read", "write"),
           "yolo-pose": ("yolo", "read", "write")}


def _codec(fmt: str) -> tuple[Callable[[Path, Report, list[dict] | None], LabelSet], Callable[[LabelSet, Path], None]]:
    """(read, write) of a format; YOLO's take the task (seg / pose) from the format name."""
    import importlib

    module, read_name, write_name = _CODECS[fmt]
    mod = importlib.import_module(f"binpick_cli.formats.{module}")
    reader, writer = getattr(mod, read_name), getattr(mod, write_name)
    if module == "yolo":
        task = fmt.split("-")[1]
        return (lambda src, report, cats: reader(src, report, cats, task)), (lambda ls, dst: writer(ls, dst, task))
    return reader, writer


def read(src: Path, params: Params, report: Report) -> LabelSet:
    """Read and check one source dataset."""
    src = Path(src)
    if not src.exists():
        raise InputError("not found", file=src, field="SRC")
    from binpick_cli.formats.label_set import MALFORMED

    cats = categories_fmt.load(params.categories) if params.categories else None
    try:
        ls = _codec(params.from_format)[0](src, report, cats)
        return check(ls, report, src, params.check_images)
    except MALFORMED as exc:
        # last resort, for a malformed value outside any guarded record: still exit 2, not a traceback
        raise InputError(f"malformed {params.from_format} data ({exc.__class__.__name__}: {exc})", file=src) from None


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
    bins = [ls.bin for ls in sets if ls.bin is not None]
    object_dirs: dict[str, Path] = {}
    for ls in sets:
        for name, folder in ls.object_dirs.items():
            object_dirs.setdefault(name, folder)  # same name, same model: render-dataset copies it per dataset
    out = LabelSet(categories=cats, images=[], annotations=[], info={"description": "merged by binpick"},
                   # one bin only when every source that has one agrees: grasps are checked against it
                   bin=bins[0] if bins and all(b == bins[0] for b in bins) else None, object_dirs=object_dirs)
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
    """Disjoint subsets of images by ratio (largest-remainder rounding of the total), seeded.

    With `stratify`, images are grouped by their most frequent category, shuffled within their
    group and interleaved in proportion to the group sizes before the one cut, so every class keeps
    its share in every split and no split comes out empty because of per-class rounding."""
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
    ranked = []  # (position in [0, 1) within its group, group order, image id)
    for g, key in enumerate(sorted(groups, key=lambda k: (k is None, k if k is not None else 0))):
        ids = [groups[key][i] for i in rng.permutation(len(groups[key]))]
        ranked += [((r + 0.5) / len(ids), g, image_id) for r, image_id in enumerate(ids)]
    order = [image_id for _, _, image_id in sorted(ranked)]
    exact = weights * len(order)
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: len(order) - counts.sum()]:
        counts[i] += 1
    assign: dict[int, str] = {}
    start = 0
    for name, n in zip(names, counts):
        for image_id in order[start:start + n]:
            assign[image_id] = name
        start += n
    out = {}
    for name in names[: len(ratios)]:
        images = [dict(im, split=name) for im in ls.images if assign[im["id"]] == name]
        keep = {im["id"] for im in images}
        out[name] = dataclasses.replace(ls, images=images,
                                        annotations=[a for a in ls.annotations if a["image_id"] in keep],
                                        frames={k: v for k, v in ls.frames.items() if k in keep}, info=dict(ls.info))
    return out


def _scale_segmentation(seg, h: int, w: int, h2: int, w2: int):
    """A segmentation of an (h, w) image resized to (h2, w2), as RLE (masks resized with the same
    pixel-centre mapping as the image)."""
    import cv2
    from pycocotools import mask as mask_utils

    from binpick_cli.formats.label_set import mask_of

    if not seg:
        return seg
    m = mask_of(seg, h, w).astype(np.uint8)
    m2 = cv2.resize(m, (w2, h2), interpolation=cv2.INTER_NEAREST)
    rle = mask_utils.encode(np.asfortranarray(m2))
    rle["counts"] = rle["counts"].decode("ascii")
    return rle


def augment(ls: LabelSet, params: Params, seed: int, work_dir: Path) -> LabelSet:
    """The dataset plus `augment_factor` photometric / scaled copies of each training image (images
    whose `split` is "train" or unset; val and test images are copied untouched).

    Photometric: brightness offset, contrast about the mean, exposure gamma, Gaussian noise, as
    paper 000 did offline. Geometric: a uniform rescale; masks (nearest), boxes (from the masks, or
    scaled when there is no mask), keypoints (COCO coordinates scale exactly: x' = s x) and K
    (pixel-centre convention) follow the image, so poses T_cam_from_obj stay valid. Depth frames are
    not resampled: augmented copies have no frame."""
    import cv2
    from pycocotools import mask as mask_utils

    from binpick_cli.geometry.camera import scale_K

    out = dataclasses.replace(ls, images=[dict(im) for im in ls.images], annotations=[dict(a) for a in ls.annotations],
                              frames=dict(ls.frames), info=dict(ls.info))
    by_image = ls.annotations_by_image()
    next_image = max([im["id"] for im in ls.images], default=0) + 1
    next_ann = max([a["id"] for a in ls.annotations], default=0) + 1
    work_dir.mkdir(parents=True, exist_ok=True)
    for im in ls.images:
        if im.get("split", "train") != "train":
            continue
        if not im.get("source"):
            raise InputError("augment needs the image's pixels; it has no image file", field=f"images[id={im['id']}]")
        img = cv2.imread(im["source"], cv2.IMREAD_COLOR)
        if img is None:
            raise InputError("cannot read the image", file=im["source"], field="file_name")
        for k in range(params.augment_factor):
            rng = np.random.default_rng([seed, int(im["id"]), k])
            s = float(rng.uniform(*params.augment_scale))
            h, w = img.shape[:2]
            w2, h2 = max(1, int(round(w * s))), max(1, int(round(h * s)))
            sx, sy = w2 / w, h2 / h  # the exact factors after rounding the size
            x = cv2.resize(img, (w2, h2), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            x = x.astype(np.float32) / 255.0
            x = (x - x.mean()) * rng.uniform(*params.augment_contrast) + x.mean()
            x = x + rng.uniform(*params.augment_brightness)
            x = np.clip(x, 0, 1) ** rng.uniform(*params.augment_exposure_gamma)
            x = x + rng.normal(0, rng.uniform(*params.augment_noise_std), x.shape)
            x = np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)
            path = work_dir / f"aug_{im['id']}_{k}.png"
            cv2.imwrite(str(path), x)
            new = {key: v for key, v in im.items() if key not in ("frame_file",)}
            new.update(id=next_image, file_name=path.name, width=w2, height=h2, source=str(path),
                       augmented_from=im["id"], split="train")
            if "K" in im:
                new["K"] = scale_K(np.asarray(im["K"]), sx, sy).tolist()
            out.images.append(new)
            for a in by_image.get(im["id"], []):
                b = dict(a, id=next_ann, image_id=next_image)
                # links to the source frame and pixel-unit extras that no longer describe the copy
                for key in ("npz_row", "inst_mask_value", "px_count_visib", "px_count_all", "px_count_valid",
                            "bbox_obj", "dope_projected_cuboid"):
                    b.pop(key, None)
                if a.get("segmentation"):
                    b["segmentation"] = _scale_segmentation(a["segmentation"], h, w, h2, w2)
                    rle = dict(b["segmentation"], counts=b["segmentation"]["counts"].encode("ascii"))
                    b["bbox"] = [float(v) for v in mask_utils.toBbox(rle)]
                    b["area"] = float(mask_utils.area(rle))
                elif "bbox" in a:
                    x0, y0, bw, bh = a["bbox"]
                    b["bbox"] = [x0 * sx, y0 * sy, bw * sx, bh * sy]
                    b["area"] = float(a.get("area", bw * bh)) * sx * sy
                if a.get("keypoints"):
                    kp = np.asarray(a["keypoints"], float).reshape(-1, 3)
                    kp[:, 0] *= np.where(kp[:, 2] > 0, sx, 0)
                    kp[:, 1] *= np.where(kp[:, 2] > 0, sy, 0)
                    b["keypoints"] = [float(v) if i % 3 < 2 else int(v) for i, v in enumerate(kp.reshape(-1))]
                out.annotations.append(b)
                next_ann += 1
            next_image += 1
    return out


def compute(sources: list[Path], params: Params, seed: int = 0, work_dir: Path | None = None
            ) -> tuple[dict[str, LabelSet], Report]:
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
    if params.operation == "augment":
        if work_dir is None:
            raise ValueError("augment needs a work folder for its images")
        return {"": augment(ls, params, seed, work_dir)}, report
    return {"": ls}, report


def run(sources: list[str | Path], out: str | Path, params: Params, seed: int = 0) -> Report:
    """Convert / merge / split into folder `out` (atomically); return the report of dropped records."""
    import tempfile

    sources = [Path(s) for s in sources]
    writer = _codec(params.to_format)[1]
    with atomic_dir(out) as tmp, tempfile.TemporaryDirectory(prefix="binpick-convert-") as work:
        outputs, report = compute(sources, params, seed, Path(work))
        if params.operation == "split" and params.to_format.startswith("yolo"):
            # YOLO keeps splits itself (images/<split>/, data.yaml train/val/test): one dataset
            parts = list(outputs.values())
            outputs = {"": dataclasses.replace(parts[0], images=[im for p in parts for im in p.images],
                                               annotations=[a for p in parts for a in p.annotations], frames={})}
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
