"""evaluate: box, mask and keypoint metrics of COCO results against a dataset, with pycocotools.

Per task (bbox, segm, keypoints: those the results carry and the ground truth supports) COCOeval
runs with maxDets [1, 10, max_dets] (bins hold more parts than COCO's 100) and gives mAP50 and
mAP50-95, overall and per class. P and R are reported as Ultralytics (paper 000 Table 1) does:
from the matches at IoU 0.5, precision and recall per class as functions of the confidence
threshold, read at the one threshold where the mean-over-classes F1 peaks.

Keypoints: OKS with each category's own sigmas (`kpt_oks_sigmas`; COCO's 17 human sigmas only for
COCO's 17-keypoint person), and the OKS between a detection and a ground truth is the best over the
category's keypoint permutations (formats.dataset.keypoint_symmetries), so a pack turned by its
symmetry is not counted as a miss. With the identity alone every number equals pycocotools'.

Poses: a second argument that is a binpick poses.json (`schema: binpick.poses`) or a BOP'19 results
CSV goes to the pose evaluation instead (stages/evaluate_poses.py, parameters `PoseParams`, output
binpick.pose_metrics); `kind_of` tells which, `params_class` gives the parameter class.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import metrics as metrics_fmt
from binpick_cli.formats import predictions as predictions_fmt
from binpick_cli.formats.document import read_document

STAGE = "evaluate"
TASKS = metrics_fmt.TASKS
LOG = logging.getLogger("binpick.evaluate")
COCO_PERSON_KEYPOINTS = ["nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
                         "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
                         "right_knee", "left_ankle", "right_ankle"]
# result fields each task's COCOeval sees: segm without bbox, so that loadRes takes the mask's area
# for the small / medium / large ranges (as detectron2 does); keypoints with the detector's box
_TASK_FIELDS = {"bbox": ("bbox",), "segm": ("segmentation",), "keypoints": ("keypoints", "bbox")}
_FIELD = {"bbox": "bbox", "segm": "segmentation", "keypoints": "keypoints"}


@dataclasses.dataclass(frozen=True)
class Params:
    max_dets: int = 300  # detections per image that count (COCO: 100; a full bin holds more)
    default_kpt_oks_sigma: float = 0.05  # for keypoints of categories that declare no kpt_oks_sigmas
    tasks: tuple[str, ...] = TASKS  # evaluated where the results carry the field and the GT supports it
    symmetric_keypoints: bool = True  # OKS = best over the category's keypoint permutations

    def __post_init__(self) -> None:
        if self.max_dets < 10:
            raise ValueError("max_dets: expected an integer >= 10 (COCO's AR1 and AR10 come first)")
        if not (self.default_kpt_oks_sigma > 0 and np.isfinite(self.default_kpt_oks_sigma)):
            raise ValueError("default_kpt_oks_sigma: expected a positive number")
        if not self.tasks or any(t not in TASKS for t in self.tasks) or len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks: expected distinct names from {', '.join(TASKS)}, got {list(self.tasks)}")


def kind_of(predictions: str | Path) -> str:
    """"coco" (COCO results), "poses" (binpick poses.json) or "bop" (a BOP'19 results CSV)."""
    from binpick_cli.stages import evaluate_poses

    return evaluate_poses.kind_of(predictions)


def params_class(predictions: str | Path) -> type:
    """The parameter class of the evaluation that `predictions` gets: Params or PoseParams."""
    if kind_of(predictions) == "coco":
        return Params
    from binpick_cli.stages.evaluate_poses import PoseParams

    return PoseParams


@dataclasses.dataclass
class Evaluation:
    """Result of compute(): the binpick.metrics document, and per task the PR curves at IoU 0.5
    (recall thresholds (R,), precision (C, R) per class with GTs, their names) for plots."""

    metrics: dict
    curves: dict[str, dict[str, Any]]


# -- inputs -------------------------------------------------------------------------------------------
def load_dataset(path: str | Path) -> tuple[dict, Path, Path]:
    """(coco doc, dataset folder, coco.json path) of a binpick dataset folder, its coco.json, or a
    plain COCO file (no `schema` header: checked with the same record rules)."""
    path = Path(path)
    coco_path = path / "coco.json" if path.is_dir() else path
    doc = read_document(coco_path)
    if isinstance(doc, dict) and "schema" not in doc:
        doc = dict(doc, schema=dataset_fmt.SCHEMA, schema_version=dataset_fmt.SCHEMA_VERSION)
    dataset_fmt.validate_coco(doc, coco_path)
    if not doc["annotations"]:
        raise InputError("no annotations: nothing to evaluate against", file=coco_path, field="annotations")
    return doc, coco_path.parent, coco_path


def _rle_counts(text: str) -> list[int]:
    """Run lengths of a compressed RLE string (pycocotools' rleFrString: 6-bit groups from '0' on,
    0x20 = more, 0x10 = sign of the last group, each count from the third on a delta to the
    one two back)."""
    counts: list[int] = []
    p = 0
    while p < len(text):
        x, k, more = 0, 0, True
        while more:
            if p >= len(text):
                raise ValueError("truncated counts string")
            c = ord(text[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"character {text[p]!r} outside the RLE alphabet")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _rle(seg: Any, height: int, width: int) -> dict:
    """Compressed RLE {size, counts: str} of polygons, uncompressed or compressed RLE (image H x W)."""
    from pycocotools import mask as mask_utils

    if isinstance(seg, list):
        rle = mask_utils.merge(mask_utils.frPyObjects(seg, height, width))
    elif isinstance(seg["counts"], list):
        rle = mask_utils.frPyObjects(seg, *seg["size"])
    else:
        rle = dict(seg)
        # pycocotools decodes a corrupt string without complaint (and reads past its buffer)
        text = rle["counts"].decode("ascii") if isinstance(rle["counts"], bytes) else str(rle["counts"])
        counts = _rle_counts(text)
        if min(counts, default=0) < 0 or sum(counts) != int(rle["size"][0]) * int(rle["size"][1]):
            raise ValueError(f"run lengths that are negative or do not add up to {rle['size'][0]} x {rle['size'][1]}")
    if isinstance(rle["counts"], bytes):
        rle["counts"] = rle["counts"].decode("ascii")
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"]}


def load_predictions(path: str | Path, gt: dict) -> tuple[list[dict], dict[str, bool]]:
    """Checked results (segmentation as compressed RLE) and which fields they carry.

    A result may lack `bbox` when it has a segmentation or keypoints (cocoapi's segm-only results);
    each of bbox, segmentation and keypoints (the latter for categories with keypoints) must be on
    every result or on none."""
    raw = read_document(Path(path))
    if not isinstance(raw, list):
        raise InputError("expected a COCO results list at the top level", file=path)
    no_box = [isinstance(r, dict) and "bbox" not in r and ("segmentation" in r or "keypoints" in r) for r in raw]
    # a placeholder box only to pass the shared checks; the bbox task then does not run
    predictions_fmt.validate([dict(r, bbox=[0, 0, 0, 0]) if nb else r for r, nb in zip(raw, no_box)], path)
    images = {im["id"]: im for im in gt["images"]}
    cats = {c["id"]: c for c in gt["categories"]}
    out = []
    for i, r in enumerate(raw):
        pre = f"[{i}]"
        im = images.get(r["image_id"])
        if im is None:
            raise InputError(f"image id {r['image_id']} is not in the dataset", file=path, field=f"{pre}.image_id")
        cat = cats.get(r["category_id"])
        if cat is None:
            raise InputError(f"category id {r['category_id']} is not in the dataset (known: {sorted(cats)})",
                             file=path, field=f"{pre}.category_id")
        k = len(cat.get("keypoints") or [])
        r = dict(r)
        if "keypoints" in r:
            if k == 0 and r["keypoints"] == []:
                del r["keypoints"]
            elif len(r["keypoints"]) != 3 * k:
                raise InputError(f"expected {k} keypoints (category {cat['name']!r}), got {len(r['keypoints']) // 3}",
                                 file=path, field=f"{pre}.keypoints")
        if r.get("segmentation") is not None:
            size = [im["height"], im["width"]]
            try:
                r["segmentation"] = _rle(r["segmentation"], *size)
            except (TypeError, ValueError, KeyError, IndexError) as exc:
                raise InputError(f"not a valid mask ({exc})", file=path, field=f"{pre}.segmentation") from None
            if r["segmentation"]["size"] != size:
                raise InputError(f"mask size {r['segmentation']['size']} differs from the image's [H, W] = {size}",
                                 file=path, field=f"{pre}.segmentation.size")
        else:
            r.pop("segmentation", None)
        out.append(r)
    has = {}
    for task, field in _FIELD.items():
        relevant = [i for i, r in enumerate(out) if task != "keypoints" or cats[r["category_id"]].get("keypoints")]
        holders = [i for i in relevant if field in out[i]]
        if holders and len(holders) != len(relevant):
            first = next(i for i in relevant if field not in out[i])
            raise InputError(f"missing, while {len(holders)} of {len(relevant)} results carry it (all or none)",
                             file=path, field=f"[{first}].{field}")
        has[task] = len(holders) == len(relevant)
    return out, has


def kpt_sigmas(categories: list[dict], default: float, source: str | Path,
               warn: Callable[[str], None]) -> dict[int, np.ndarray]:
    """OKS sigmas (K,) per category with keypoints: its `kpt_oks_sigmas`; pycocotools' own for COCO's
    17-keypoint person; else `default` for every keypoint, with a warning."""
    from pycocotools.cocoeval import Params as CocoParams

    out = {}
    for i, c in enumerate(categories):
        k = len(c.get("keypoints") or [])
        if k == 0:
            continue
        sig = c.get("kpt_oks_sigmas")
        if sig is not None:
            if (not isinstance(sig, list) or len(sig) != k
                    or not all(isinstance(s, (int, float)) and not isinstance(s, bool) and np.isfinite(s) and s > 0
                               for s in sig)):
                raise InputError(f"expected {k} positive numbers (one per keypoint)", file=source,
                                 field=f"categories[{i}].kpt_oks_sigmas")
            out[c["id"]] = np.asarray(sig, dtype=np.float64)
        elif c.get("name") == "person" and list(c["keypoints"]) == COCO_PERSON_KEYPOINTS:
            out[c["id"]] = CocoParams(iouType="keypoints").kpt_oks_sigmas
        else:
            warn(f"category {c['name']!r} declares no kpt_oks_sigmas: OKS uses default_kpt_oks_sigma = {default} "
                 f"for its {k} keypoints")
            out[c["id"]] = np.full(k, default, dtype=np.float64)
    return out


# -- COCOeval -------------------------------------------------------------------------------------------
def _quiet():
    """pycocotools prints progress to stdout, where binpick writes no data and no logs."""
    return contextlib.redirect_stdout(io.StringIO())


def _symmetric_cocoeval():
    from pycocotools.cocoeval import COCOeval

    class SymmetricCOCOeval(COCOeval):
        """COCOeval whose OKS uses per-category sigmas and the best of the GT category's keypoint
        permutations (kpt_perms[cat] (P, K), identity first). Operation for operation pycocotools'
        computeOks (vectorised over detections), so identity-only OKS are bit-identical."""

        kpt_sigmas: dict[int, np.ndarray]  # (K,) per category id, set before evaluate()
        kpt_perms: dict[int, np.ndarray]  # (P, K) per category id; absent: identity only

        def computeOks(self, imgId, catId):
            p = self.params
            gts = self._gts[imgId, catId]
            dts = self._dts[imgId, catId]
            inds = np.argsort([-d["score"] for d in dts], kind="mergesort")
            dts = [dts[i] for i in inds]
            if len(dts) > p.maxDets[-1]:
                dts = dts[0:p.maxDets[-1]]
            if len(gts) == 0 or len(dts) == 0:
                return []
            sigmas = self.kpt_sigmas[catId]
            vars = (sigmas * 2) ** 2
            k = len(sigmas)
            perms = self.kpt_perms.get(catId, np.arange(k)[None])
            d = np.array([dt["keypoints"] for dt in dts], dtype=np.float64).reshape(len(dts), 3 * k)
            xd, yd = np.ascontiguousarray(d[:, 0::3]), np.ascontiguousarray(d[:, 1::3])  # (D, K)
            ious = np.zeros((len(dts), len(gts)))
            for j, gt in enumerate(gts):
                g = np.array(gt["keypoints"])
                xg, yg, vg = g[0::3], g[1::3], g[2::3]
                k1 = np.count_nonzero(vg > 0)
                bb = gt["bbox"]
                x0, x1 = bb[0] - bb[2], bb[0] + bb[2] * 2
                y0, y1 = bb[1] - bb[3], bb[1] + bb[3] * 2
                if k1 > 0:
                    best = None
                    for perm in perms:
                        dx = xd - xg[perm]
                        dy = yd - yg[perm]
                        e = (dx ** 2 + dy ** 2) / vars / (gt["area"] + np.spacing(1)) / 2
                        # C order: numpy sums contiguous rows pairwise, exactly as pycocotools' 1-D sum
                        # (the fancy-indexed array comes out in Fortran order, summed sequentially)
                        e = np.ascontiguousarray(e[:, np.flatnonzero(vg[perm] > 0)])
                        oks = np.sum(np.exp(-e), axis=1) / e.shape[1]
                        best = oks if best is None else np.maximum(best, oks)
                    ious[:, j] = best
                else:
                    # no labelled keypoint: distance to the doubled GT box, the same for every permutation
                    dx = np.maximum(0.0, x0 - xd) + np.maximum(0.0, xd - x1)
                    dy = np.maximum(0.0, y0 - yd) + np.maximum(0.0, yd - y1)
                    e = np.ascontiguousarray((dx ** 2 + dy ** 2) / vars / (gt["area"] + np.spacing(1)) / 2)
                    ious[:, j] = np.sum(np.exp(-e), axis=1) / e.shape[1]
            return ious

    return SymmetricCOCOeval


def _coco(doc: dict):
    from pycocotools.coco import COCO

    coco = COCO()
    coco.dataset = doc
    with _quiet():
        coco.createIndex()
    return coco


def _gt_for(gt: dict, task: str, kpt_cats: set[int], source: str | Path = "coco.json") -> dict:
    """A copy of the ground truth for one task (pycocotools writes into its records); segm: masks
    as compressed RLE, checked here so that a bad one is an InputError naming the annotation."""
    anns = copy.deepcopy(gt["annotations"])
    if task == "segm":
        images = {im["id"]: im for im in gt["images"]}
        for i, a in enumerate(anns):
            size = [images[a["image_id"]]["height"], images[a["image_id"]]["width"]]
            try:
                a["segmentation"] = _rle(a["segmentation"], *size)
            except (TypeError, ValueError, KeyError, IndexError) as exc:
                raise InputError(f"not a valid mask ({exc})", file=source,
                                 field=f"annotations[{i}].segmentation") from None
            if a["segmentation"]["size"] != size:
                raise InputError(f"mask size {a['segmentation']['size']} differs from the image's [H, W] = {size}",
                                 file=source, field=f"annotations[{i}].segmentation.size")
    if task == "keypoints":
        cats = {c["id"]: c for c in gt["categories"]}
        for a in anns:
            if a["category_id"] not in kpt_cats:
                continue
            if "keypoints" not in a:  # an instance without keypoint labels: ignored, as COCO's
                a["keypoints"] = [0] * (3 * len(cats[a["category_id"]]["keypoints"]))
            a.setdefault("num_keypoints", int(np.count_nonzero(np.asarray(a["keypoints"][2::3]) > 0)))
    return {"images": gt["images"], "annotations": anns, "categories": copy.deepcopy(gt["categories"])}


def _results_for(results: list[dict], task: str, cats: set[int]) -> list[dict]:
    fields = _TASK_FIELDS[task]
    return [{"image_id": r["image_id"], "category_id": r["category_id"], "score": r["score"],
             **{f: copy.deepcopy(r[f]) for f in fields if f in r}} for r in results if r["category_id"] in cats]


def _summarize(E, ap: bool, iou: float | None = None, area: str = "all", max_dets: int = 100) -> float | None:
    """COCOeval.summarize's _summarize, silent, with None for its -1."""
    p = E.params
    aind = [i for i, a in enumerate(p.areaRngLbl) if a == area]
    mind = [i for i, m in enumerate(p.maxDets) if m == max_dets]
    s = E.eval["precision"] if ap else E.eval["recall"]
    if iou is not None:
        s = s[np.where(iou == p.iouThrs)[0]]
    s = s[:, :, :, aind, mind] if ap else s[:, :, aind, mind]
    return float(np.mean(s[s > -1])) if len(s[s > -1]) else None


def coco_stats(E, task: str, max_dets: int) -> dict[str, float | None]:
    """COCOeval.stats by name, with `max_dets` where COCO uses 100 (boxes, masks) or 20 (keypoints)."""
    if task == "keypoints":
        vals = [_summarize(E, True, None, "all", max_dets), _summarize(E, True, .5, "all", max_dets),
                _summarize(E, True, .75, "all", max_dets), _summarize(E, True, None, "medium", max_dets),
                _summarize(E, True, None, "large", max_dets), _summarize(E, False, None, "all", max_dets),
                _summarize(E, False, .5, "all", max_dets), _summarize(E, False, .75, "all", max_dets),
                _summarize(E, False, None, "medium", max_dets), _summarize(E, False, None, "large", max_dets)]
    else:
        vals = [_summarize(E, True, None, "all", max_dets), _summarize(E, True, .5, "all", max_dets),
                _summarize(E, True, .75, "all", max_dets), _summarize(E, True, None, "small", max_dets),
                _summarize(E, True, None, "medium", max_dets), _summarize(E, True, None, "large", max_dets),
                _summarize(E, False, None, "all", 1), _summarize(E, False, None, "all", 10),
                _summarize(E, False, None, "all", max_dets), _summarize(E, False, None, "small", max_dets),
                _summarize(E, False, None, "medium", max_dets), _summarize(E, False, None, "large", max_dets)]
    return dict(zip(metrics_fmt.stat_names(task), vals))


def best_f1(per_class: list[tuple[np.ndarray, np.ndarray, int]]) -> tuple[float | None, list[float], list[float]]:
    """Ultralytics-style P and R from matches: per class (scores (D,), is_tp (D,) bool, n_gt > 0).

    Class c at threshold t counts its detections with score >= t: P_c = TP / detections (0 with no
    detection), R_c = TP / n_gt. Returns the threshold among the detection scores where the mean of
    F1_c peaks (the lowest on ties; None without detections) and P_c, R_c there. Exact on the step
    functions: Ultralytics samples them on a 1000-point grid and smooths the F1 curve first."""
    thresholds = np.unique(np.concatenate([s for s, _, _ in per_class] + [np.zeros(0)]))  # ascending
    if len(thresholds) == 0:
        return None, [0.0] * len(per_class), [0.0] * len(per_class)
    P = np.zeros((len(per_class), len(thresholds)))
    R = np.zeros_like(P)
    for c, (scores, tp, n_gt) in enumerate(per_class):
        order = np.argsort(-scores, kind="mergesort")
        s_desc, cum_tp = scores[order], np.concatenate([[0], np.cumsum(tp[order])])
        n = np.searchsorted(-s_desc, -thresholds, side="right")  # detections with score >= t
        P[c] = np.where(n > 0, cum_tp[n] / np.maximum(n, 1), 0.0)
        R[c] = cum_tp[n] / n_gt
    F1 = np.where(P + R > 0, 2 * P * R / np.where(P + R > 0, P + R, 1.0), 0.0)
    best = int(np.argmax(F1.mean(0)))
    return float(thresholds[best]), P[:, best].tolist(), R[:, best].tolist()


def _evaluate_task(gt: dict, results: list[dict], task: str, cat_ids: list[int], params: Params,
                   sigmas: dict[int, np.ndarray], perms: dict[int, np.ndarray],
                   source: str | Path = "coco.json") -> tuple[dict, dict]:
    """One COCOeval run: (the task's metrics entry, its PR curves at IoU 0.5)."""
    coco_gt = _coco(_gt_for(gt, task, set(cat_ids), source))
    res = _results_for(results, task, set(cat_ids))
    if res:
        with _quiet():
            coco_dt = coco_gt.loadRes(res)
    else:  # loadRes cannot take an empty list
        coco_dt = _coco({"images": gt["images"], "annotations": [], "categories": copy.deepcopy(gt["categories"])})
    E = _symmetric_cocoeval()(coco_gt, coco_dt, task)
    E.kpt_sigmas, E.kpt_perms = sigmas, (perms if params.symmetric_keypoints else {})
    p = E.params
    p.catIds = sorted(cat_ids)
    p.maxDets = sorted({1, 10, params.max_dets})
    with _quiet():
        E.evaluate()
        E.accumulate()
    t50 = int(np.flatnonzero(np.isclose(p.iouThrs, 0.5))[0])
    a_all = p.areaRngLbl.index("all")
    m_last = p.maxDets.index(params.max_dets)
    # matches at IoU 0.5 for every (image, class) at area "all" (evalImgs: cat x area x image)
    by_cat: dict[int, list] = {c: [] for c in p.catIds}
    for e in E.evalImgs:
        if e is not None and e["aRng"] == p.areaRng[a_all]:
            by_cat[e["category_id"]].append(e)
    names = {c["id"]: c["name"] for c in gt["categories"]}
    n_dets = {c: 0 for c in p.catIds}
    for r in res:
        n_dets[r["category_id"]] += 1
    classes, per_class, with_gt = [], [], []
    for ki, c in enumerate(p.catIds):
        es = by_cat[c]
        n_gt = int(sum(np.count_nonzero(np.asarray(e["gtIgnore"]) == 0) for e in es))
        prec = E.eval["precision"][:, :, ki, a_all, m_last]  # (T, R)
        entry = {"category_id": int(c), "name": names[c],
                 "mAP50": float(np.mean(prec[t50])) if np.all(prec[t50] > -1) else None,
                 "mAP50_95": float(np.mean(prec[prec > -1])) if np.any(prec > -1) else None,
                 "P": None, "R": None, "gts": n_gt, "dets": n_dets[c]}
        if task == "keypoints":
            entry["kpt_oks_sigmas"] = [float(s) for s in sigmas[c]]
            entry["kpt_perms"] = len(perms.get(c, [0])) if params.symmetric_keypoints else 1
        classes.append(entry)
        if n_gt > 0:
            keep = [(np.asarray(e["dtScores"], dtype=np.float64)[~e["dtIgnore"][t50].astype(bool)],
                     (e["dtMatches"][t50] > 0)[~e["dtIgnore"][t50].astype(bool)]) for e in es]
            scores = np.concatenate([s for s, _ in keep] + [np.zeros(0)])
            tp = np.concatenate([t for _, t in keep] + [np.zeros(0, bool)])
            per_class.append((scores, tp, n_gt))
            with_gt.append(ki)
    conf, P, R = best_f1(per_class)
    for ki, pc, rc in zip(with_gt, P, R):
        classes[ki]["P"], classes[ki]["R"] = pc, rc
    stats = coco_stats(E, task, params.max_dets)
    entry = {"counts": {"images": len(p.imgIds), "gts": int(sum(c["gts"] for c in classes)), "dets": len(res)},
             "overall": {"mAP50": stats["AP50"], "mAP50_95": stats["AP"],
                         "P": float(np.mean(P)) if P else None, "R": float(np.mean(R)) if R else None},
             "conf_threshold": conf, "stats": stats, "classes": classes}
    if task == "keypoints":
        entry["symmetric_keypoints"] = params.symmetric_keypoints
    curves = {"recall": np.asarray(p.recThrs, dtype=np.float64),
              "precision": np.stack([E.eval["precision"][t50, :, ki, a_all, m_last] for ki in with_gt])
              if with_gt else np.zeros((0, len(p.recThrs))),
              "names": [classes[ki]["name"] for ki in with_gt],
              "ap50": [classes[ki]["mAP50"] for ki in with_gt]}
    return entry, curves


def compute(gt: dict, results: list[dict], has: dict[str, bool], params: Params,
            perms: dict[int, np.ndarray], source: str | Path = "coco.json",
            warn: Callable[[str], None] | None = None) -> Evaluation:
    """Metrics of checked `results` (load_predictions) against checked `gt` (load_dataset)."""
    warnings: list[str] = []

    def note(msg: str) -> None:
        warnings.append(msg)
        (warn or LOG.warning)(msg)

    cats = gt["categories"]
    all_ids = [c["id"] for c in cats]
    kpt_ids = [c["id"] for c in cats if c.get("keypoints")]
    with_seg = all("segmentation" in a and a["segmentation"] not in ([], None, {}) for a in gt["annotations"])
    plan = {}
    for task in params.tasks:
        if not has[task]:
            continue
        if task == "segm" and not with_seg:
            note("segm: skipped, some ground-truth annotations have no segmentation")
            continue
        if task == "keypoints" and not kpt_ids:
            continue
        plan[task] = kpt_ids if task == "keypoints" else all_ids
    if not plan:
        raise InputError(f"nothing to evaluate: the results carry none of the fields of tasks {list(params.tasks)} "
                         "that the dataset supports", field="PREDICTIONS")
    sigmas = kpt_sigmas(cats, params.default_kpt_oks_sigma, source, note) if "keypoints" in plan else {}
    doc = {"schema": metrics_fmt.SCHEMA, "schema_version": metrics_fmt.SCHEMA_VERSION,
           "max_dets": params.max_dets, "images": len(gt["images"]), "tasks": {}, "warnings": warnings}
    curves = {}
    for task, ids in plan.items():
        doc["tasks"][task], curves[task] = _evaluate_task(gt, results, task, ids, params, sigmas, perms, source)
    return Evaluation(metrics=doc, curves=curves)


# -- outputs --------------------------------------------------------------------------------------------
def write_plots(curves: dict[str, dict[str, Any]], folder: Path) -> list[Path]:
    """pr_<task>.png per task: precision vs recall at IoU 0.5 per class (COCO's 101 recall
    thresholds) and their mean, thick."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = []
    for task, cv in curves.items():
        fig = Figure(figsize=(6.4, 4.8), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        r, prec = cv["recall"], cv["precision"]
        many = len(prec) > 20  # as Ultralytics: past 20 classes the legend names only the mean
        for name, pc, ap in zip(cv["names"], prec, cv["ap50"]):
            ax.plot(r, pc, linewidth=1, color="grey" if many else None, alpha=0.5 if many else 1.0,
                    label=None if many else f"{name} {ap:.3f}")
        if len(prec):
            ax.plot(r, prec.mean(0), linewidth=3, color="tab:blue" if len(prec) == 1 else "black",
                    label=f"all classes {float(prec.mean()):.3f} mAP50")
        ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.01), title=f"{task}: PR at IoU 0.5")
        ax.grid(alpha=0.3)
        if len(prec):
            ax.legend(loc="lower left", fontsize=7)
        path = folder / f"pr_{task}.png"
        fig.savefig(path, metadata={"Software": None})
        out.append(path)
    return out


def run(dataset: str | Path, predictions: str | Path, out: str | Path, params: Params, plots: str | Path | None = None,
        seed: int | None = None, warn: Callable[[str], None] | None = None) -> dict:
    """Evaluate `predictions` against `dataset`; write metrics JSON `out` (+ `<out>.meta.json`) and,
    with `plots`, a folder of PR curves, each atomically. Bad input raises before anything is written.

    A poses.json or a BOP results CSV (kind_of) is a pose evaluation instead: evaluate_poses.run,
    with `params` a PoseParams, writing binpick.pose_metrics."""
    from binpick_cli.formats.atomic import atomic_dir, write_json
    from binpick_cli.formats.provenance import make_meta

    if kind_of(predictions) != "coco":
        from binpick_cli.stages import evaluate_poses

        if not isinstance(params, evaluate_poses.PoseParams):
            raise InputError(f"a pose evaluation takes PoseParams, got {type(params).__name__}", field="params")
        return evaluate_poses.run(dataset, predictions, out, params, plots=plots, seed=seed, warn=warn)

    gt, folder, coco_path = load_dataset(dataset)
    if not Path(predictions).is_file():
        raise InputError("file not found", file=predictions, field="PREDICTIONS")
    results, has = load_predictions(predictions, gt)
    perms = dataset_fmt.keypoint_symmetries(folder, gt)
    ev = compute(gt, results, has, params, perms, coco_path, warn)
    inputs = [coco_path] + ([folder / "objects"] if (folder / "objects").is_dir() else []) + [Path(predictions)]
    meta = make_meta(STAGE, params_mod.to_dict(params), seed, inputs)
    out = Path(out)
    if out.is_dir():
        raise InputError("output exists and is a folder", file=out, field="--out")
    metrics_fmt.validate(ev.metrics, out)
    with atomic_dir(plots) if plots is not None else contextlib.nullcontext() as tmp:
        if tmp is not None:
            write_plots(ev.curves, tmp)
            write_json(tmp / "meta.json", meta)
        metrics_fmt.validate(ev.metrics, out)
        write_json(predictions_fmt.meta_path(out), meta)  # the sidecar first: the metrics file is the Make target
        metrics_fmt.save(out, ev.metrics)
    return ev.metrics
