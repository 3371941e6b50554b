"""evaluate, pose part: 6D pose metrics of a binpick poses.json against a dataset, or of a BOP'19
results CSV against a BOP folder (dispatched from stages/evaluate.py).

Ground truth and estimates become per-image `Case`s (metres, `T_cam_from_obj`), then `compute`:

- Pairing for the error statistics. poses.json: an instance with `ann_id` is paired with that
  annotation; one with a box (`det_index`, `bbox`) greedily, by decreasing score, with the unpaired
  annotation of the same object with the highest box IoU >= iou_match. BOP CSV: per image and object
  the top inst_count estimates by score, greedily with the unpaired target of least MSSD. Errors of
  the pairs (te, re, normal, ADD, ADD-S, MSSD, MSPD) give medians and means; targets without an
  ok pose paired are misses (error +inf in the AUC and the pass rates).
- BOP'19 recalls, exactly bop_toolkit's eval_calc_errors + eval_calc_scores (localisation, n_top =
  -1): per image and object the top n estimates by score (n = the target's inst_count; for a
  binpick dataset the number of its valid annotations of that object), their MSSD (inf when the
  origins are a diameter or more apart) and MSPD against every ground truth of the object; per
  threshold a greedy match by score to the valid unmatched ground truth of least error strictly
  below it; recall = matched targets / targets, AR = mean over the thresholds (MSSD: fractions of
  the diameter; MSPD: px, errors scaled by 640 / image width).

Symmetries: the model's discrete ones (identity included) and its continuous axes discretised
(geometry/pose_errors.symmetry_transforms); `symmetric` objects use ADD-S in `auc` and in
`within_diameter_fraction`, the others ADD.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import re
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import pose_metrics as pm_fmt
from binpick_cli.geometry import pose_errors as pe

STAGE = "evaluate"
LOG = logging.getLogger("binpick.evaluate")
MSSD_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 11))  # BOP'19: 0.05..0.5 x diameter
MSPD_THRESHOLDS_PX = tuple(float(5 * k) for k in range(1, 11))  # BOP'19: 5..50 px at 640 px width


@dataclasses.dataclass(frozen=True)
class PoseParams:
    auc_max_m: float = 0.1  # ADD(-S) accuracy-threshold curve and its AUC over [0, auc_max_m] (paper 001)
    add_fraction_of_diameter: float = 0.1  # within_diameter_fraction: ADD(-S) < this x diameter
    iou_match: float = 0.5  # box IoU that pairs a detected instance with a ground-truth annotation
    mssd_thresholds: tuple[float, ...] = MSSD_THRESHOLDS  # AR_MSSD thresholds, fractions of the diameter
    mspd_thresholds_px: tuple[float, ...] = MSPD_THRESHOLDS_PX  # AR_MSPD thresholds at the reference width
    mspd_reference_width_px: float = 640.0  # MSPD errors are scaled by reference width / image width
    model_surface_points: int = 1000  # binpick models: uniform surface samples added to the mesh vertices
    add_max_points: int = 2000  # ADD / ADD-S average over at most this many model points (fixed stride; 0 = all)
    max_sym_disc_step_rad: float = 0.02  # sampling step of a continuous symmetry axis
    ignore_crowd: bool = True  # crowd (low-visibility) annotations are no targets; poses paired with them ignored
    curve_points: int = 101  # thresholds on the plotted accuracy-threshold curves

    def __post_init__(self) -> None:
        def bad(key: str, msg: str) -> None:
            raise ValueError(f"{key}: {msg}")

        for key in ("auc_max_m", "add_fraction_of_diameter", "mspd_reference_width_px", "max_sym_disc_step_rad"):
            v = getattr(self, key)
            if not (v > 0 and np.isfinite(v)):
                bad(key, "expected a positive number")
        if not 0 < self.iou_match <= 1:
            bad("iou_match", "expected a number in (0, 1]")
        for key in ("mssd_thresholds", "mspd_thresholds_px"):
            v = getattr(self, key)
            if not v or not all(t > 0 and np.isfinite(t) for t in v):
                bad(key, "expected a non-empty list of positive numbers")
        for key in ("model_surface_points", "add_max_points"):
            if getattr(self, key) < 0:
                bad(key, "expected an integer >= 0")
        if self.curve_points < 2:
            bad("curve_points", "expected an integer >= 2")


# -- the evaluation's data ----------------------------------------------------------------------------
@dataclasses.dataclass(eq=False)
class Model:
    """Points and symmetries of one object, object frame, metres."""

    name: str
    points_m: np.ndarray  # (P,3): what ADD, ADD-S, MSSD and MSPD run over
    diameter_m: float
    symmetries: np.ndarray  # (S,4,4) T_obj_from_obj, identity first
    symmetric: bool
    obj_id: int | None = None  # BOP object id
    _tree: Any = None

    @property
    def tree(self):
        """cKDTree of all the model points (ADD-S's nearest neighbours)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points_m, leafsize=64)
        return self._tree

    def add_points(self, max_points: int) -> np.ndarray:
        """The model points ADD and ADD-S average over: every k-th point, k = ceil(P / max_points)."""
        if max_points <= 0 or len(self.points_m) <= max_points:
            return self.points_m
        return self.points_m[::int(np.ceil(len(self.points_m) / max_points))]


@dataclasses.dataclass(eq=False)
class Gt:
    T: np.ndarray  # (4,4) T_cam_from_obj, m
    object: str
    category: str
    category_id: int
    valid: bool  # a target (else it can be matched, and what matches it is ignored)
    normal_obj: np.ndarray | None = None  # (3,) object-frame unit normal for the normal error


@dataclasses.dataclass(eq=False)
class Est:
    T: np.ndarray | None  # (4,4) T_cam_from_obj, m; None when the method failed
    object: str
    category: str
    category_id: int
    score: float
    failure: str | None = None  # the reason when the method failed (ok: false)
    gt: int | None = None  # index of the paired ground truth in the case's gts


@dataclasses.dataclass(eq=False)
class Case:
    """One image: intrinsics K (3,3) px, width (px), its ground truths and estimates; top_n: estimates
    per object for the BOP recalls (None: the number of valid ground truths of the object)."""

    K: np.ndarray
    width_px: int
    gts: list[Gt]
    ests: list[Est]
    top_n: dict[str, int] | None = None
    _cache: dict = dataclasses.field(default_factory=dict)  # (est, gt) -> (MSSD m, MSPD px)

    def errors(self, i: int, j: int, models: dict[str, "Model"]) -> tuple[float, float]:
        """(MSSD m, MSPD px) of estimate i against ground truth j (computed once)."""
        if (i, j) not in self._cache:
            m, e, g = models[self.gts[j].object], self.ests[i], self.gts[j]
            self._cache[i, j] = (pe.mssd(e.T, g.T, m.points_m, m.symmetries),
                                 pe.mspd(e.T, g.T, self.K, m.points_m, m.symmetries))
        return self._cache[i, j]


@dataclasses.dataclass
class PoseEvaluation:
    metrics: dict
    curves: dict[str, np.ndarray]  # "thresholds_m" (T,), and per group name the pass rate (T,)


# -- computation --------------------------------------------------------------------------------------
def _order(ests: list[Est], idx: list[int]) -> list[int]:
    """Indices sorted by decreasing score, stable (Python's sorted(..., reverse=True), as bop_toolkit)."""
    return sorted(idx, key=lambda i: ests[i].score, reverse=True)


def pair_by_mssd(case: Case, models: dict[str, Model]) -> None:
    """BOP CSV pairing for the error statistics: per object, the top n estimates by score take in
    turn the valid unpaired ground truth of least MSSD (sets Est.gt)."""
    for obj in sorted({g.object for g in case.gts if g.valid}):
        g_idx = [j for j, g in enumerate(case.gts) if g.object == obj]
        n = case.top_n.get(obj, 0) if case.top_n is not None else sum(case.gts[j].valid for j in g_idx)
        e_idx = _order(case.ests, [i for i, e in enumerate(case.ests) if e.object == obj and e.T is not None])[:n]
        if not e_idx:
            continue
        err = np.array([[case.errors(i, j, models)[0] for j in g_idx] for i in e_idx])
        match = pe.greedy_match(err, [case.gts[j].valid for j in g_idx], np.inf)
        for i, k in zip(e_idx, match):
            if k >= 0:
                case.ests[i].gt = g_idx[k]


def _pair_errors(i: int, j: int, case: Case, models: dict[str, Model], params: PoseParams) -> dict[str, float]:
    """The error statistics of estimate i paired with ground truth j."""
    e, g = case.ests[i], case.gts[j]
    m = models[g.object]
    mssd, mspd = case.errors(i, j, models)
    pts = m.add_points(params.add_max_points)
    errs = {"te": pe.translation_error(e.T, g.T),
            "re": pe.symmetric_rotation_error_deg(e.T, g.T, m.symmetries),
            "normal": (pe.normal_error_deg(e.T, g.T, g.normal_obj, m.symmetries)
                       if g.normal_obj is not None else None),
            "add": pe.add(e.T, g.T, pts),
            "adds": pe.adds(e.T, g.T, pts, m.tree, m.points_m),
            "mssd": mssd, "mspd": mspd}
    return errs


def _bop_tps(case: Case, models: dict[str, Model], params: PoseParams) -> tuple[np.ndarray, np.ndarray]:
    """(G, T_mssd) and (G, T_mspd) bool: ground truth j matched at threshold k (BOP'19 matching)."""
    G = len(case.gts)
    tp_mssd = np.zeros((G, len(params.mssd_thresholds)), bool)
    tp_mspd = np.zeros((G, len(params.mspd_thresholds_px)), bool)
    scale = params.mspd_reference_width_px / float(case.width_px)
    for obj in sorted({g.object for g in case.gts if g.valid}):
        m = models[obj]
        g_idx = [j for j, g in enumerate(case.gts) if g.object == obj]
        valid = [case.gts[j].valid for j in g_idx]
        n = case.top_n.get(obj, 0) if case.top_n is not None else sum(valid)
        e_idx = _order(case.ests, [i for i, e in enumerate(case.ests) if e.object == obj and e.T is not None])[:n]
        if not e_idx:
            continue
        mssd = np.full((len(e_idx), len(g_idx)), np.inf)
        mspd = np.zeros((len(e_idx), len(g_idx)))
        for a, i in enumerate(e_idx):
            T_e = case.ests[i].T
            for b, j in enumerate(g_idx):
                T_g = case.gts[j].T
                e_mssd, e_mspd = case.errors(i, j, models)
                if np.linalg.norm(T_e[:3, 3] - T_g[:3, 3]) < m.diameter_m:  # bop_toolkit: spheres overlap
                    mssd[a, b] = e_mssd / m.diameter_m
                mspd[a, b] = e_mspd * scale
        for k, th in enumerate(params.mssd_thresholds):
            for b in pe.greedy_match(mssd, valid, th):
                if b >= 0:
                    tp_mssd[g_idx[b], k] = True
        for k, th in enumerate(params.mspd_thresholds_px):
            for b in pe.greedy_match(mspd, valid, th):
                if b >= 0:
                    tp_mspd[g_idx[b], k] = True
    return tp_mssd, tp_mspd


def _stat(values: list[float], how: str) -> float | None:
    v = [x for x in values if x is not None]
    if not v:
        return None
    r = float({"median": np.median, "mean": np.mean, "std": np.std}[how](v))
    return r if np.isfinite(r) else None  # e.g. MSPD of a pose with points on the camera plane


def _group(gts: list[dict], ests: list[dict], params: PoseParams) -> dict:
    """GROUP of the binpick.pose_metrics document from per-target and per-estimate records."""
    targets = [g for g in gts if g["valid"]]
    paired = [g for g in targets if g["errors"] is not None]
    err = {k: [g["errors"][k] for g in paired] for k in ("te", "re", "normal", "add", "adds", "mssd", "mspd")}
    inf = float("inf")
    add = [g["errors"]["add"] if g["errors"] else inf for g in targets]
    adds = [g["errors"]["adds"] if g["errors"] else inf for g in targets]
    mixed = [s if g["symmetric"] else a for g, a, s in zip(targets, add, adds)]
    n = len(targets)
    within = (float(np.mean([e < params.add_fraction_of_diameter * g["diameter_m"] for g, e in zip(targets, mixed)]))
              if n else None)
    ar_mssd = float(np.mean([g["tp_mssd"] for g in targets])) if n else None
    ar_mspd = float(np.mean([g["tp_mspd"] for g in targets])) if n else None
    return {
        "counts": {"targets": n, "estimates": len(ests), "matched": len(paired), "misses": n - len(paired),
                   "false_positives": sum(e["status"] == "false_positive" for e in ests),
                   "failed": sum(e["status"] == "failed" for e in ests),
                   "ignored": sum(e["status"] == "ignored" for e in ests)},
        "failures": dict(sorted(Counter(e["failure"] for e in ests if e["status"] == "failed").items())),
        "te_median_m": _stat(err["te"], "median"), "te_mean_m": _stat(err["te"], "mean"),
        "re_median_deg": _stat(err["re"], "median"), "re_mean_deg": _stat(err["re"], "mean"),
        "normal_median_deg": _stat(err["normal"], "median"), "normal_mean_deg": _stat(err["normal"], "mean"),
        # population standard deviations: paper 000 Table 4 reports mean ± std
        "te_std_m": _stat(err["te"], "std"), "re_std_deg": _stat(err["re"], "std"),
        "normal_std_deg": _stat(err["normal"], "std"),
        "add_mean_m": _stat(err["add"], "mean"), "adds_mean_m": _stat(err["adds"], "mean"),
        "mssd_median_m": _stat(err["mssd"], "median"), "mspd_median_px": _stat(err["mspd"], "median"),
        "auc_add": pe.accuracy_auc(add, params.auc_max_m) if n else None,
        "auc_adds": pe.accuracy_auc(adds, params.auc_max_m) if n else None,
        "auc": pe.accuracy_auc(mixed, params.auc_max_m) if n else None,
        "within_diameter_fraction": within,
        "AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd,
        "AR": None if n == 0 else float((ar_mssd + ar_mspd) / 2),
    }


def _mixed_errors(gts: list[dict]) -> list[float]:
    inf = float("inf")
    return [(g["errors"]["adds"] if g["symmetric"] else g["errors"]["add"]) if g["errors"] else inf
            for g in gts if g["valid"]]


def compute(cases: list[Case], models: dict[str, Model], params: PoseParams, source: str,
            categories: list[tuple[int, str]], warnings: list[str] | None = None) -> PoseEvaluation:
    """The binpick.pose_metrics document of paired `cases` (Est.gt set) and the pass-rate curves.
    `categories`: (id, name) of every class to report, in order; `source`: poses or bop_csv."""
    gt_recs: list[dict] = []
    est_recs: list[dict] = []
    for case in cases:
        tp_mssd, tp_mspd = _bop_tps(case, models, params)
        paired: dict[int, int] = {}
        for i, e in enumerate(case.ests):
            rec = {"object": e.object, "category": e.category, "failure": e.failure}
            if e.failure is not None:
                rec["status"] = "failed"
            elif e.gt is None:
                rec["status"] = "false_positive"
            elif not case.gts[e.gt].valid:
                rec["status"] = "ignored"
            else:
                rec["status"] = "matched"
            if e.gt is not None:
                paired.setdefault(e.gt, i)
            est_recs.append(rec)
        for j, g in enumerate(case.gts):
            m = models[g.object]
            i = paired.get(j)
            ok = g.valid and i is not None and case.ests[i].T is not None
            errors = _pair_errors(i, j, case, models, params) if ok else None
            gt_recs.append({"object": g.object, "category": g.category, "valid": g.valid, "errors": errors,
                            "symmetric": m.symmetric, "diameter_m": m.diameter_m,
                            "tp_mssd": tp_mssd[j], "tp_mspd": tp_mspd[j]})
    classes = []
    for cid, name in categories:
        classes.append({"name": name, "category_id": int(cid),
                        **_group([g for g in gt_recs if g["category"] == name],
                                 [e for e in est_recs if e["category"] == name], params)})
    objects = []
    thresholds = np.linspace(0.0, params.auc_max_m, params.curve_points)
    curves = {"thresholds_m": thresholds, "all": pe.pass_rate(_mixed_errors(gt_recs), thresholds)}
    for name in sorted(models):
        m = models[name]
        g_obj = [g for g in gt_recs if g["object"] == name]
        entry = {"name": name, "diameter_m": m.diameter_m, "symmetric": m.symmetric}
        if m.obj_id is not None:
            entry["obj_id"] = m.obj_id
        objects.append({**entry, **_group(g_obj, [e for e in est_recs if e["object"] == name], params)})
        curves[name] = pe.pass_rate(_mixed_errors(g_obj), thresholds)
    doc = {"schema": pm_fmt.SCHEMA, "schema_version": pm_fmt.SCHEMA_VERSION, "source": source,
           "images": len(cases), "params": params_mod.to_dict(params),
           "overall": _group(gt_recs, est_recs, params), "classes": classes, "objects": objects,
           "curves": {k: [float(x) for x in v] for k, v in curves.items()},
           "warnings": list(warnings or [])}
    return PoseEvaluation(metrics=doc, curves=curves)


# -- binpick dataset + poses.json -----------------------------------------------------------------------
def load_model(folder: Path, params: PoseParams) -> tuple[Model, Any]:
    """Model of an object folder (object.yaml): mesh vertices plus `model_surface_points` uniform
    surface samples (seed 0), together with their images under the discrete symmetries; its mesh
    diameter, its symmetries; and the loaded ObjectModel."""
    from binpick_cli.formats import object_model
    from binpick_cli.geometry import mesh

    om = object_model.load(folder)
    pts = om.vertices_m
    if len(pts) == 0:
        raise InputError("the mesh has no vertices", file=om.mesh_file, field="mesh")
    if params.model_surface_points > 0:
        try:
            samples, _ = mesh.sample_surface(om.vertices_m, om.faces, params.model_surface_points, seed=0)
            pts = np.concatenate([pts, samples])
        except ValueError:  # a mesh of zero area: its vertices alone
            pass
    syms = pe.symmetry_transforms(om.symmetries_discrete,
                                  [{"axis": c["axis"], "offset_m": c["offset_m"]} for c in om.symmetries_continuous],
                                  params.max_sym_disc_step_rad)
    if len(om.symmetries_discrete):
        # the samples mapped by every discrete symmetry as well: an invariant set, so that ADD-S of a
        # pose turned by a symmetry is 0 and not the sampling distance (vertices map onto vertices)
        group = pe.symmetry_transforms(om.symmetries_discrete)
        pts = np.concatenate([pts @ S[:3, :3].T + S[:3, 3] for S in group])
        _, first = np.unique(np.round(pts, 9), axis=0, return_index=True)
        pts = pts[np.sort(first)]
    return Model(name=om.name, points_m=pts, diameter_m=mesh.diameter(om.vertices_m), symmetries=syms,
                 symmetric=len(syms) > 1), om


def _gt_poses(folder: Path, im: dict, anns: list[dict], coco_path: Path) -> dict[int, np.ndarray]:
    """{annotation id: T_cam_from_obj (4,4)} of an image: its frame npz rows (by ann_ids), else the
    annotations' own T_cam_from_obj."""
    from binpick_cli.formats.dataset import load_frame

    out: dict[int, np.ndarray] = {}
    if isinstance(im.get("frame_file"), str) and (folder / im["frame_file"]).is_file():
        fr = load_frame(folder / im["frame_file"])
        for row, aid in enumerate(fr.ann_ids.tolist()):
            if aid >= 0:
                out[int(aid)] = np.asarray(fr.T_cam_from_obj[row], dtype=np.float64)
    for a in anns:
        if a["id"] not in out:
            if "T_cam_from_obj" not in a:
                raise InputError(f"annotation {a['id']} has no ground-truth pose (no frame row, no T_cam_from_obj)",
                                 file=coco_path, field=f"annotations[id={a['id']}].T_cam_from_obj")
            out[a["id"]] = np.asarray(a["T_cam_from_obj"], dtype=np.float64).reshape(4, 4)
    return out


def _object_of(a: dict, cats: dict[int, dict]) -> str:
    return str(a.get("object_name") or cats[a["category_id"]].get("supercategory") or cats[a["category_id"]]["name"])


def load_binpick(dataset: str | Path, poses_path: str | Path, params: PoseParams
                 ) -> tuple[list[Case], dict[str, Model], list[tuple[int, str]], list[Path]]:
    """Cases, models, categories and the input paths (for provenance) of a poses.json against a
    binpick dataset folder; InputError naming file and field on bad input."""
    from binpick_cli.formats import dataset as dataset_fmt
    from binpick_cli.formats import poses as poses_fmt

    dataset = Path(dataset)
    folder = dataset if dataset.is_dir() else dataset.parent
    coco_path = folder / "coco.json"
    coco = dataset_fmt.load_coco(coco_path)
    poses = poses_fmt.load(poses_path)
    cats = {c["id"]: c for c in coco["categories"]}
    images = {im["id"]: im for im in coco["images"]}
    by_image: dict[int, list[dict]] = {}
    for a in coco["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    names = sorted({_object_of(a, cats) for a in coco["annotations"]})
    models: dict[str, Model] = {}
    normals: dict[str, np.ndarray | None] = {}
    for name in names:
        obj_folder = dataset_fmt.object_folder(folder, name)
        if obj_folder is None:
            raise InputError(f"no object model for {name!r} (expected objects/{name}/object.yaml or a built-in)",
                             file=coco_path, field="annotations.object_name")
        models[name], om = load_model(obj_folder, params)
        for cls in om.classes:
            normals[cls.name] = cls.view_normal_obj
    cases = []
    for i, pim in enumerate(poses["images"]):
        pre = f"images[{i}]"
        im = images.get(pim["image_id"])
        if im is None:
            raise InputError(f"image id {pim['image_id']} is not in the dataset", file=poses_path, field=f"{pre}.image_id")
        anns = by_image.get(im["id"], [])
        T_gt = _gt_poses(folder, im, anns, coco_path)
        gts = [Gt(T=T_gt[a["id"]], object=_object_of(a, cats), category=cats[a["category_id"]]["name"],
                  category_id=a["category_id"], valid=not (params.ignore_crowd and a.get("iscrowd", 0)),
                  normal_obj=normals.get(cats[a["category_id"]]["name"])) for a in anns]
        ann_index = {a["id"]: j for j, a in enumerate(anns)}
        ests = []
        for j, inst in enumerate(pim["instances"]):
            ipre = f"{pre}.instances[{j}]"
            if inst["object_name"] not in models:
                raise InputError(f"unknown object {inst['object_name']!r} (the dataset has {', '.join(names)})",
                                 file=poses_path, field=f"{ipre}.object_name")
            cat = cats.get(inst["category_id"])
            if cat is None:
                raise InputError(f"category id {inst['category_id']} is not in the dataset (known: {sorted(cats)})",
                                 file=poses_path, field=f"{ipre}.category_id")
            if inst.get("ann_id") is not None:
                k = ann_index.get(inst["ann_id"])
                if k is None:
                    raise InputError(f"annotation id {inst['ann_id']} is not an annotation of image {im['id']}",
                                     file=poses_path, field=f"{ipre}.ann_id")
                if gts[k].object != inst["object_name"]:
                    raise InputError(f"annotation {inst['ann_id']} is a {gts[k].object!r}, not a "
                                     f"{inst['object_name']!r}", file=poses_path, field=f"{ipre}.object_name")
            elif inst.get("bbox") is None:
                raise InputError("expected ann_id or bbox to pair the instance with the ground truth",
                                 file=poses_path, field=f"{ipre}.bbox")
            ests.append(Est(T=poses_fmt.matrix(inst.get("T_cam_from_obj")) if inst["ok"] else None,
                            object=inst["object_name"], category=cat["name"], category_id=cat["id"],
                            score=float(inst["score"]), failure=None if inst["ok"] else str(inst["failure"])))
        _pair_instances(pim["instances"], ests, gts, anns, ann_index, params)
        K = np.asarray(im.get("K"), dtype=np.float64) if im.get("K") is not None else None
        if K is None or K.shape != (3, 3):
            raise InputError("the image has no camera matrix K (needed for MSPD)", file=coco_path,
                             field=f"images[id={im['id']}].K")
        cases.append(Case(K=K, width_px=int(im["width"]), gts=gts, ests=ests))
    categories = [(c["id"], c["name"]) for c in coco["categories"]]
    inputs = [coco_path] + ([folder / "objects"] if (folder / "objects").is_dir() else []) + [Path(poses_path)]
    return cases, models, categories, inputs


def _box_iou(a: list[float], b: list[list[float]]) -> np.ndarray:
    """IoU (B,) of COCO box a [x, y, w, h] with boxes b (B,4), by pycocotools."""
    from pycocotools import mask as mask_utils

    if not b:
        return np.zeros(0)
    return np.asarray(mask_utils.iou([list(map(float, a))], [list(map(float, x)) for x in b], [0] * len(b)),
                      dtype=np.float64).reshape(-1)


def _pair_instances(insts: list[dict], ests: list[Est], gts: list[Gt], anns: list[dict], ann_index: dict[int, int],
                    params: PoseParams) -> None:
    """Est.gt of one image: ann_id instances first (a repeated annotation pairs once), then the
    others by decreasing score with the unpaired annotation of the same object of highest box IoU
    >= iou_match."""
    taken: set[int] = set()
    with_ann = [i for i, inst in enumerate(insts) if inst.get("ann_id") is not None]
    for i in _order(ests, with_ann):
        k = ann_index[insts[i]["ann_id"]]
        if k not in taken:
            ests[i].gt = k
            taken.add(k)
    for i in _order(ests, [i for i in range(len(insts)) if i not in set(with_ann)]):
        cand = [k for k, g in enumerate(gts) if k not in taken and g.object == ests[i].object]
        if not cand:
            continue
        iou = _box_iou(insts[i]["bbox"], [anns[k]["bbox"] for k in cand])
        best = int(np.argmax(iou))
        if iou[best] >= params.iou_match:
            ests[i].gt = cand[best]
            taken.add(cand[best])


# -- BOP folder + results CSV ---------------------------------------------------------------------------
def _bop_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}"


def load_bop(src: str | Path, csv_path: str | Path, params: PoseParams
             ) -> tuple[list[Case], dict[str, Model], list[tuple[int, str]], list[Path], list[str]]:
    """Cases (paired by least MSSD), models, categories (one per object), input paths and warnings
    of a BOP'19 results CSV against a BOP folder: test_targets_bop19.json targets (all ground truths
    when absent), models_eval/ vertices, models_info diameters and symmetries."""
    from binpick_cli.formats import bop

    root, scenes = bop.pose_scenes(src)
    mfolder = bop.models_folder(root)
    info = bop.read_models_info(mfolder / "models_info.json")
    results = bop.read_results_csv(Path(csv_path))
    targets_path = root / "test_targets_bop19.json"
    scene_ids = {}
    for s in scenes:
        try:
            scene_ids[int(s.name)] = s
        except ValueError:
            raise InputError("expected a numeric BOP scene folder name", file=s, field="scene") from None
    gt_cache: dict[int, tuple] = {}

    def scene_data(sid: int):
        if sid not in gt_cache:
            s = scene_ids[sid]
            cam = bop.read_scene_camera(s)
            first = cam[min(cam)] if cam else {"K": np.eye(3)}
            gt_cache[sid] = (bop.read_scene_gt(s), bop.read_scene_gt_info(s), cam, bop.image_width(root, s, first))
        return gt_cache[sid]

    if targets_path.is_file():
        targets = [t for t in bop.read_targets(targets_path) if t["scene_id"] in scene_ids]
    else:
        targets = []
        for sid in sorted(scene_ids):
            for im_id, gts in sorted(scene_data(sid)[0].items()):
                for oid, n in sorted(Counter(g["obj_id"] for g in gts).items()):
                    targets.append({"scene_id": sid, "im_id": im_id, "obj_id": oid, "inst_count": n})
    per_image: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        per_image.setdefault((t["scene_id"], t["im_id"]), {})[t["obj_id"]] = t["inst_count"]
    models: dict[str, Model] = {}
    for oid in sorted({t["obj_id"] for t in targets}):
        if oid not in info:
            raise InputError(f"object {oid} of the targets is not in models_info.json", file=mfolder / "models_info.json",
                             field=str(oid))
        pts = bop.read_model_points(mfolder / f"obj_{oid:06d}.ply")
        syms = pe.symmetry_transforms(info[oid]["symmetries_discrete"], info[oid]["symmetries_continuous"],
                                      params.max_sym_disc_step_rad)
        models[_bop_name(oid)] = Model(name=_bop_name(oid), points_m=pts, diameter_m=info[oid]["diameter_m"],
                                       symmetries=syms, symmetric=len(syms) > 1, obj_id=oid)
    ests_by: dict[tuple[int, int, int], list[dict]] = {}
    for r in results:
        ests_by.setdefault((r["scene_id"], r["im_id"], r["obj_id"]), []).append(r)
    cases, used = [], 0
    for (sid, im_id), objs in per_image.items():
        scene_gt, scene_info, cam, width = scene_data(sid)
        if im_id not in scene_gt or im_id not in cam:
            raise InputError(f"target image {im_id} is not in scene_gt.json / scene_camera.json", file=targets_path,
                             field=f"scene {sid} im_id {im_id}")
        im_gts, im_info = scene_gt[im_id], scene_info.get(im_id, [])
        # bop_toolkit (visib_gt_min = -1): the inst_count most visible ground truths of each target object
        visib = [float(im_info[k].get("visib_fract", 0.0)) if k < len(im_info) else 0.0 for k in range(len(im_gts))]
        to_add = dict(objs)
        valid = [False] * len(im_gts)
        for k in sorted(range(len(im_gts)), key=lambda k: visib[k], reverse=True):
            oid = im_gts[k]["obj_id"]
            if to_add.get(oid, 0) > 0:
                valid[k] = True
                to_add[oid] -= 1
        gts = [Gt(T=g["T_cam_from_obj"], object=_bop_name(g["obj_id"]), category=_bop_name(g["obj_id"]),
                  category_id=g["obj_id"], valid=valid[k]) for k, g in enumerate(im_gts) if g["obj_id"] in objs]
        ests = []
        for oid in objs:
            for r in ests_by.get((sid, im_id, oid), []):
                ests.append(Est(T=r["T_cam_from_obj"], object=_bop_name(oid), category=_bop_name(oid), category_id=oid,
                                score=r["score"]))
                used += 1
        case = Case(K=cam[im_id]["K"], width_px=width, gts=gts, ests=ests,
                    top_n={_bop_name(o): n for o, n in objs.items()})
        pair_by_mssd(case, models)
        cases.append(case)
    warnings = []
    if used < len(results):
        warnings.append(f"{len(results) - used} of {len(results)} result rows name no target (scene, image, object): "
                        "not evaluated")
    categories = [(m.obj_id, name) for name, m in sorted(models.items())]
    inputs = ([Path(csv_path), mfolder / "models_info.json"] + [mfolder / f"obj_{m.obj_id:06d}.ply" for m in models.values()]
              + [scene_ids[sid] / f for sid in sorted(gt_cache) for f in ("scene_gt.json", "scene_gt_info.json",
                                                                           "scene_camera.json")
                 if (scene_ids[sid] / f).is_file()]
              + ([targets_path] if targets_path.is_file() else []))
    return cases, models, categories, inputs, warnings


# -- dispatch, outputs --------------------------------------------------------------------------------------
def kind_of(predictions: str | Path) -> str:
    """"bop" for a .csv, "poses" for a JSON document with schema binpick.poses, else "coco"."""
    p = Path(predictions)
    if p.suffix.lower() == ".csv":
        return "bop"
    if p.is_file():
        try:
            with open(p, encoding="utf-8") as fh:
                head = fh.read(4096)
            m = re.search(r'"schema"\s*:\s*"([^"]*)"', head)
            if m is None and head.lstrip().startswith("{"):
                doc = json.loads(p.read_text(encoding="utf-8"))
                return "poses" if isinstance(doc, dict) and doc.get("schema") == "binpick.poses" else "coco"
            return "poses" if m is not None and m.group(1) == "binpick.poses" else "coco"
        except (OSError, UnicodeDecodeError, ValueError):
            return "coco"
    return "coco"


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def write_plots(ev: PoseEvaluation, folder: Path) -> list[Path]:
    """add_curve_all.png and add_curve_<object>.png: pass rate vs ADD(-S) threshold (ADD-S for
    symmetric objects) over [0, auc_max_m], AUC in the legend."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = ev.curves["thresholds_m"]
    groups = {"all": ev.metrics["overall"], **{o["name"]: o for o in ev.metrics["objects"]}}
    out = []
    for name, g in groups.items():
        fig = Figure(figsize=(6.4, 4.8), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        auc = g["auc"]
        label = f"{name}  AUC {auc:.3f}" if auc is not None else f"{name}  (no target)"
        ax.plot(t * 100.0, ev.curves[name], linewidth=2, label=label)
        ax.set(xlabel="ADD(-S) threshold (cm)", ylabel="accuracy (pass rate)", xlim=(0, t[-1] * 100.0), ylim=(0, 1.01),
               title=f"{name}: accuracy-threshold curve ({g['counts']['targets']} targets)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        path = folder / f"add_curve_{_slug(name)}.png"
        fig.savefig(path, metadata={"Software": None})
        out.append(path)
    return out


def run(dataset: str | Path, predictions: str | Path, out: str | Path, params: PoseParams,
        plots: str | Path | None = None, seed: int | None = None,
        warn: Callable[[str], None] | None = None) -> dict:
    """Evaluate a poses.json (against a binpick dataset) or a BOP results CSV (against a BOP folder);
    write the binpick.pose_metrics JSON `out` (+ `<out>.meta.json`) and, with `plots`, a folder of
    accuracy-threshold curves, each atomically. Bad input raises before anything is written."""
    from binpick_cli.formats.atomic import atomic_dir, write_json
    from binpick_cli.formats.predictions import meta_path
    from binpick_cli.formats.provenance import make_meta

    if not Path(predictions).is_file():
        raise InputError("file not found", file=predictions, field="PREDICTIONS")
    out = Path(out)
    if out.is_dir():
        raise InputError("output exists and is a folder", file=out, field="--out")
    if kind_of(predictions) == "bop":
        cases, models, cats, inputs, warnings = load_bop(dataset, predictions, params)
        source = "bop_csv"
    else:
        cases, models, cats, inputs = load_binpick(dataset, predictions, params)
        warnings, source = [], "poses"
    for w in warnings:
        (warn or LOG.warning)(w)
    ev = compute(cases, models, params, source, cats, warnings)
    meta = make_meta(STAGE, params_mod.to_dict(params), seed, inputs)
    pm_fmt.validate(ev.metrics, out)
    with atomic_dir(plots) if plots is not None else contextlib.nullcontext() as tmp:
        if tmp is not None:
            write_plots(ev, tmp)
            write_json(tmp / "meta.json", meta)
        pm_fmt.validate(ev.metrics, out)
        write_json(meta_path(out), meta)  # the sidecar first: the metrics file is the Make target
        pm_fmt.save(out, ev.metrics)
    return ev.metrics
