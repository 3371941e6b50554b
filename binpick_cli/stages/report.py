"""report: one page that tells a run's whole story, read from the run's own files.

RUN_DIR is the folder of a pipeline run (pipelines/demo.mk's layout; each input's path is a
parameter, relative to RUN_DIR): the dataset and its split, the train run (or the checkpoint infer
used), infer's predictions and their timings, evaluate's metrics and pose metrics, estimate-pose's
poses, rank-grasps' grasps and overlays, and simulate-pick's REPORT_DIR. Every input is read with
its format module, so a malformed file is a bad input (exit 2) that names the file and field; an
input the run does not have leaves its section with a line that says so.

Sections, in order (ids are part of the binpick.report format): `overview` (what the run holds and
the headline figures), `dataset` (counts, visibility histogram, preview overlays), `model` (the
training curve or the checkpoint used), `accuracy` (paper 000 Table 1 form, the paper's rows beside
ours), `latency` (Table 3 form), `poses` (Table 4 form and the ADD(-S) accuracy-threshold curve),
`grasps` (overlays and the top grasps' sub-scores, rejection reasons) and `simulation` (success
rates with their bootstrap intervals, failure breakdown, timing percentiles, cycle-time histogram).
The paper's numbers come from report/paper.py and are labelled as the paper's; every other number on
the page is read from RUN_DIR.
"""

from __future__ import annotations

import csv
import dataclasses
from collections import Counter
from pathlib import Path
from typing import Any, Callable

from binpick_cli import __version__
from binpick_cli.errors import InputError
from binpick_cli.report import paper
from binpick_cli.report import plots
from binpick_cli.report.page import Figure, Page, Paragraph, Section, Table

STAGE = "report"
Block = Paragraph | Table | Figure
TASKS = (("bbox", "Box"), ("segm", "Mask"), ("keypoints", "Keypoint"))


@dataclasses.dataclass(frozen=True)
class Params:
    title: str = "binpick run report"
    # inputs, relative to RUN_DIR (pipelines/demo.mk's layout); "" leaves that input out
    dataset: str = "dataset"  # render-dataset output (coco.json, preview/)
    eval_dataset: str = "splits/val"  # the held-out set infer, evaluate, estimate-pose and rank-grasps ran on
    train_dataset: str = "splits/train"
    train_run: str = "train"  # binpick train RUN_DIR (results.csv, meta.json); absent: a shipped checkpoint
    predictions: str = "predictions.json"  # with its .meta.json (model, timings)
    metrics: str = "metrics.json"
    detection_plots: str = "plots/detection"  # evaluate --plots (pr_<task>.png)
    poses: str = "poses.json"
    pose_metrics: str = "pose_metrics.json"
    grasps: str = "grasps.json"
    grasp_overlays: str = "grasps_overlay"  # rank-grasps --overlay (NNNNNN.png by image id)
    sim: str = "sim"  # simulate-pick REPORT_DIR
    # what the page shows
    preview_images: int = 4  # dataset preview overlays embedded
    grasp_images: int = 4  # images whose grasp overlay and top grasps are shown
    grasps_per_image: int = 5  # top grasps listed per shown image
    image_max_width_px: int = 640  # embedded images are scaled down to this width (keeps the page small)

    def __post_init__(self) -> None:
        for name in ("preview_images", "grasp_images", "grasps_per_image"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected an integer >= 0")
        if self.image_max_width_px < 64:
            raise ValueError("image_max_width_px: expected an integer >= 64")


# -- reading the run --------------------------------------------------------------------------------
@dataclasses.dataclass
class Inputs:
    """The run's documents, None where the run lacks them; `read` lists every file read."""
    run_dir: Path
    params: Params
    dataset: dict | None = None
    splits: dict[str, dict] = dataclasses.field(default_factory=dict)  # "train" / "val" -> coco.json
    previews: list[Path] = dataclasses.field(default_factory=list)
    train_meta: dict | None = None
    train_rows: list[dict] | None = None
    predictions_meta: dict | None = None
    metrics: dict | None = None
    pr_plots: list[Path] = dataclasses.field(default_factory=list)
    poses: dict | None = None
    pose_metrics: dict | None = None
    grasps: dict | None = None
    overlays: dict[int, Path] = dataclasses.field(default_factory=dict)
    sim: dict | None = None
    sim_plots: dict[str, Path] = dataclasses.field(default_factory=dict)
    read: list[Path] = dataclasses.field(default_factory=list)


def gather(run_dir: str | Path, p: Params) -> Inputs:
    """Load what RUN_DIR holds, each file through its format module (bad files raise InputError)."""
    from binpick_cli.formats import dataset as dataset_fmt
    from binpick_cli.formats import grasps as grasps_fmt
    from binpick_cli.formats import metrics as metrics_fmt
    from binpick_cli.formats import pose_metrics as pm_fmt
    from binpick_cli.formats import poses as poses_fmt
    from binpick_cli.formats import predictions as predictions_fmt
    from binpick_cli.formats import sim_report as sim_fmt
    from binpick_cli.sim import stats as sim_stats

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("expected the folder of a pipeline run", file=run_dir, field="RUN_DIR")
    inp = Inputs(run_dir, p)

    def at(rel: str, *parts: str) -> Path | None:
        """RUN_DIR/rel/parts, or None for an input left out (rel "")."""
        return run_dir.joinpath(rel, *parts) if rel else None

    def load(f: Path | None, loader: Callable[[Path], Any]) -> Any:
        if f is None or not f.is_file():
            return None
        inp.read.append(f)
        return loader(f)

    def pngs(folder: Path | None, pattern: str) -> list[Path]:
        return sorted(folder.glob(pattern)) if folder is not None and folder.is_dir() else []

    inp.dataset = load(at(p.dataset, "coco.json"), dataset_fmt.load_coco)
    for split, rel in (("train", p.train_dataset), ("val", p.eval_dataset)):
        doc = load(at(rel, "coco.json"), dataset_fmt.load_coco)
        if doc is not None:
            inp.splits[split] = doc
    inp.previews = pngs(at(p.dataset, "preview"), "*.png")[: p.preview_images]
    inp.train_meta = load(at(p.train_run, "meta.json"), _read_train_meta)
    inp.train_rows = load(at(p.train_run, "results.csv"), _read_results_csv)
    pred = at(p.predictions)
    if pred is not None and pred.is_file():
        inp.predictions_meta = load(predictions_fmt.meta_path(pred), _read_predictions_meta)
    inp.metrics = load(at(p.metrics), metrics_fmt.load)
    inp.pr_plots = pngs(at(p.detection_plots), "pr_*.png")
    inp.poses = load(at(p.poses), poses_fmt.load)
    inp.pose_metrics = load(at(p.pose_metrics), pm_fmt.load)
    inp.grasps = load(at(p.grasps), grasps_fmt.load)
    ov_dir = at(p.grasp_overlays)
    for im in (inp.grasps or {}).get("images", [])[: p.grasp_images]:
        f = ov_dir / f"{int(im['image_id']):06d}.png" if ov_dir is not None else None
        if f is not None and f.is_file():
            inp.overlays[int(im["image_id"])] = f
    inp.sim = load(at(p.sim, "report.json"), sim_fmt.load)
    if inp.sim is not None:
        for name in sim_stats.PLOT_FILES:
            if at(p.sim, name).is_file():
                inp.sim_plots[name] = at(p.sim, name)
    inp.read += inp.previews + inp.pr_plots + list(inp.overlays.values()) + list(inp.sim_plots.values())
    if not any(x is not None for x in (inp.dataset, inp.metrics, inp.poses, inp.pose_metrics, inp.grasps, inp.sim,
                                       inp.predictions_meta, inp.train_meta)):
        raise InputError(f"holds none of the files the report reads ({p.dataset}/coco.json, {p.metrics}, "
                         f"{p.poses}, {p.grasps}, {p.sim}/report.json, ...)", file=run_dir, field="RUN_DIR")
    return inp


def _read_predictions_meta(path: Path) -> dict:
    """infer's sidecar (binpick.meta): `model` {file, format, input_size, config {scale, tasks},
    device}, `categories` [{id, name}], `timing_ms.summary` phase -> {mean, p50, p90} in ms (pre,
    forward and post at least)."""
    from binpick_cli.formats.document import is_number, read_document
    from binpick_cli.formats.provenance import validate_meta

    meta = validate_meta(read_document(path), path)
    timing = meta.get("timing_ms")
    summ = timing.get("summary") if isinstance(timing, dict) else None
    if not isinstance(summ, dict):
        raise InputError("expected a mapping", file=path, field="timing_ms.summary")
    for phase in ("pre", "forward", "post"):
        if phase not in summ:
            raise InputError("missing", file=path, field=f"timing_ms.summary.{phase}")
    for phase, v in summ.items():
        if not (isinstance(v, dict) and all(is_number(v.get(k)) for k in ("mean", "p50", "p90"))):
            raise InputError("expected {mean, p50, p90} in ms", file=path, field=f"timing_ms.summary.{phase}")
    if not isinstance(timing.get("per_image", []), list):
        raise InputError("expected a list", file=path, field="timing_ms.per_image")
    model = meta.get("model", {})
    if not isinstance(model, dict) or not isinstance(model.get("config", {}), dict):
        raise InputError("expected a mapping with a mapping `config`", file=path, field="model")
    _check_names(model.get("config", {}).get("tasks", []), path, "model.config.tasks")
    cats = meta.get("categories", [])
    if not (isinstance(cats, list) and all(isinstance(c, dict) and isinstance(c.get("name"), str) for c in cats)):
        raise InputError("expected a list of {id, name}", file=path, field="categories")
    return meta


def _read_train_meta(path: Path) -> dict:
    """train's meta.json (binpick.meta with epochs_done, best_epoch, stop_reason)."""
    from binpick_cli.formats.document import read_document
    from binpick_cli.formats.provenance import validate_meta

    meta = validate_meta(read_document(path), path)
    if not isinstance(meta["params"], dict):
        raise InputError("expected a mapping", file=path, field="params")
    _check_names(meta["params"].get("tasks", []), path, "params.tasks")
    return meta


def _check_names(v: Any, path: Path, field: str) -> None:
    if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
        raise InputError("expected a list of strings", file=path, field=field)


def _read_results_csv(path: Path) -> list[dict]:
    """train's results.csv: one row per epoch, numbers as floats ('' -> None)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"not a UTF-8 CSV file ({exc})", file=path) from None
    out = []
    for i, r in enumerate(rows):
        if None in r or None in r.values():
            raise InputError("expected as many cells as the header has columns", file=path, field=f"row {i + 2}")
        try:
            out.append({k: (float(v) if v != "" else None) for k, v in r.items()})
        except ValueError as exc:
            raise InputError(f"expected numbers ({exc})", file=path, field=f"row {i + 2}") from None
    if out and "epoch" not in out[0]:
        raise InputError("missing", file=path, field="epoch")
    return out


# -- formatting ---------------------------------------------------------------------------------------
def f3(v: Any) -> str:
    return "–" if v is None else f"{v:.3f}"


def scaled(v: Any, scale: float, digits: int = 2) -> str:
    return "–" if v is None else f"{v * scale:.{digits}f}"


def pm(mean: Any, std: Any, scale: float = 1.0, digits: int = 2) -> str:
    if mean is None:
        return "–"
    return f"{mean * scale:.{digits}f}" + ("" if std is None else f" ± {std * scale:.{digits}f}")


def ci(rate: Any, interval: Any) -> str:
    if rate is None:
        return "–"
    lo, hi = interval if interval else (None, None)
    return f"{rate:.3f}" + ("" if lo is None else f" [{lo:.3f}, {hi:.3f}]")


def _success_rule(prm: dict) -> str:
    lift, hold = prm.get("success_lift_m"), prm.get("hold_s")
    if not (isinstance(lift, (int, float)) and isinstance(hold, (int, float))):
        return ""
    return f" Success: lifted >= {lift * 100:g} cm, held {hold:g} s, released at the place point."


def _ci_label(sim: dict) -> str:
    return f"{sim['bootstrap']['confidence'] * 100:g} % CI"


def _missing(inp: Inputs, what: str, param: str, tail: str, made_by: str, note: str = "") -> Paragraph:
    """The line of a section whose input (parameter `param`, file RUN_DIR/<value><tail>) is absent."""
    rel = getattr(inp.params, param)
    why = (f"left out (--set {param}=\"\")" if not rel else f"{rel}{tail} ({made_by}) is not there")
    return Paragraph(f"This run has no {what}: {why}.{' ' + note if note else ''}", kind="missing")


# -- sections -----------------------------------------------------------------------------------------
def _overview(inp: Inputs) -> Section:
    p = inp.params
    rows = [("render-dataset", p.dataset, "/coco.json", inp.dataset),
            ("annotate-convert --split", p.eval_dataset, "/coco.json", inp.splits.get("val")),
            ("train", p.train_run, "/meta.json", inp.train_meta),
            ("infer", p.predictions, "", inp.predictions_meta if inp.predictions_meta is not None else
             (True if p.predictions and (inp.run_dir / p.predictions).is_file() else None)),
            ("evaluate", p.metrics, "", inp.metrics),
            ("estimate-pose", p.poses, "", inp.poses),
            ("evaluate (poses)", p.pose_metrics, "", inp.pose_metrics),
            ("rank-grasps", p.grasps, "", inp.grasps),
            ("simulate-pick", p.sim, "/report.json", inp.sim)]
    stages = Table("Stages found in the run", ("stage", "file", "status"), tuple(
        (s, rel + tail if rel else "–", "found" if d is not None else ("not in this run" if rel else "left out"))
        for s, rel, tail, d in rows))
    head: list[tuple[str, str]] = []
    if inp.metrics is not None:
        for task, label in TASKS:
            t = inp.metrics["tasks"].get(task)
            if t is not None:
                head.append((f"{label} mAP50 (held-out set)", f3(t["overall"]["mAP50"])))
    if inp.pose_metrics is not None:
        o = inp.pose_metrics["overall"]
        head += [("Pose translation error, median (mm)", scaled(o["te_median_m"], 1000.0)),
                 (f"Pose ADD(-S) AUC up to {inp.pose_metrics['params'].get('auc_max_m', '?')} m", f3(o["auc"]))]
    if inp.grasps is not None:
        ims = inp.grasps["images"]
        head.append(("Images with a feasible grasp", f"{sum(bool(i['grasps']) for i in ims)} of {len(ims)}"))
    if inp.sim is not None:
        s = inp.sim
        head += [(f"Simulated picks: first-attempt success [{_ci_label(s)}]", ci(s["success_rate_first_attempt"],
                                                                                   s["ci95_first_attempt"])),
                 ("Simulated picks: bins cleared", f"{s['counts']['bins_cleared']} of {s['counts']['episodes']}")]
    blocks: list[Block] = [Paragraph(f"Run folder: {inp.run_dir}. Every figure below is read from its files; "
                                     "rows marked 'paper 000' are the published numbers, for comparison."), stages]
    if head:
        blocks.append(Table("Headline figures", ("figure", "value"), tuple(head)))
    return Section("overview", "Overview", tuple(blocks))


def _dataset(inp: Inputs) -> Section:
    p = inp.params
    if inp.dataset is None:
        return Section("dataset", "Dataset", (_missing(inp, "dataset", "dataset", "/coco.json", "render-dataset -o"),))
    d = inp.dataset
    names = {c["id"]: c["name"] for c in d["categories"]}
    anns = d["annotations"]
    per_image = Counter(a["image_id"] for a in anns if not a.get("iscrowd"))
    counts = [per_image.get(im["id"], 0) for im in d["images"]]
    rows = [("images", str(len(d["images"]))),
            ("annotated instances (visible enough to count)", str(sum(per_image.values()))),
            ("instances flagged low visibility (crowd, ignored by evaluation)",
             str(sum(1 for a in anns if a.get("iscrowd")))),
            ("instances per image: mean / min / max",
             f"{sum(counts) / len(counts):.1f} / {min(counts)} / {max(counts)}" if counts else "–")]
    rows += [(f"class {names[cid]}", str(n)) for cid, n in
             sorted(Counter(a["category_id"] for a in anns if not a.get("iscrowd")).items())]
    styles = Counter(im["style"] for im in d["images"] if isinstance(im.get("style"), str))
    rows += [(f"images in style {k}", str(v)) for k, v in sorted(styles.items())]
    blocks: list[Block] = [Table("Rendered dataset", ("quantity", "value"), tuple(rows))]
    if inp.splits:
        blocks.append(Table("Split (annotate-convert --split)", ("split", "images", "instances"), tuple(
            (k, str(len(v["images"])), str(sum(1 for a in v["annotations"] if not a.get("iscrowd"))))
            for k, v in inp.splits.items())))
    visib = [a["visib_fract"] for a in anns if isinstance(a.get("visib_fract"), (int, float))]
    if visib:
        blocks.append(Figure("dataset_visibility.png", plots.histogram(
            visib, 20, "visible fraction", "Visible fraction of every part"),
            f"Visible fraction of the {len(visib)} parts in the bins (render-dataset's visib_fract)."))
    for f in inp.previews:
        blocks.append(Figure(f"dataset_preview_{f.stem}.png", plots.image_png(f, p.image_max_width_px),
                             f"Preview overlay {f.name}: ground-truth masks, boxes and keypoints."))
    if not inp.previews:
        blocks.append(Paragraph(f"No preview overlays in {p.dataset}/preview/ (render-dataset preview_images=0).",
                                kind="note"))
    return Section("dataset", "Dataset", tuple(blocks))


def _model(inp: Inputs) -> Section:
    blocks: list[Block] = []
    m = inp.train_meta
    if m is not None:
        tp = m.get("params", {})
        rows = [("epochs run", str(m.get("epochs_done", "–"))), ("best epoch", str(m.get("best_epoch", "–"))),
                ("stop reason", str(m.get("stop_reason", "–"))), ("scale", str(tp.get("scale", "–"))),
                ("input size (px)", str(tp.get("input_size", "–"))), ("batch size", str(tp.get("batch_size", "–"))),
                ("tasks", ", ".join(tp.get("tasks", [])) or "–")]
        blocks.append(Table(f"Training run {inp.params.train_run}/", ("quantity", "value"), tuple(rows)))
        r = inp.train_rows or []
        if r:
            ep = [row["epoch"] for row in r]
            series = {k: [row.get(k) for row in r] for k in ("train/total", "val/total") if r[0].get(k) is not None}
            blocks.append(Figure("model_losses.png", plots.curves(ep, series, "epoch", "loss", "Training loss"),
                                 "Total loss per epoch (train, and validation where it ran), from results.csv."))
            maps = {k.split("/")[1].replace("_mAP50", " mAP50"): [row.get(k) for row in r]
                    for k in ("val/bbox_mAP50", "val/segm_mAP50", "val/keypoints_mAP50")
                    if k in r[0] and all(row.get(k) is not None for row in r)}
            if maps:
                blocks.append(Figure("model_val_map.png", plots.curves(ep, maps, "epoch", "mAP50",
                                                                       "Validation mAP50", (0.0, 1.0)),
                                     "Validation mAP50 per epoch (EMA weights), from results.csv."))
    pm_ = inp.predictions_meta
    if pm_ is not None and isinstance(pm_.get("model"), dict):
        mo = pm_["model"]
        cfg = mo.get("config", {})
        rows = [("file", str(mo.get("file", "–"))), ("format", str(mo.get("format", "–"))),
                ("input size (px)", str(mo.get("input_size", "–"))), ("scale", str(cfg.get("scale", "–"))),
                ("tasks", ", ".join(cfg.get("tasks", [])) or "–"), ("device", str(mo.get("device", "–"))),
                ("classes", ", ".join(c["name"] for c in pm_.get("categories", [])) or "–")]
        blocks.append(Table("Model infer ran", ("quantity", "value"), tuple(rows)))
        if m is None:
            blocks.append(Paragraph("No training run in this folder: infer used a checkpoint made elsewhere "
                                    "(the shipped one, see data/models/README.md).", kind="note"))
    if not blocks:
        blocks.append(Paragraph("This run has no model: no training run and no predictions (perception came "
                                "from the dataset's ground truth).", kind="missing"))
    return Section("model", "Model", tuple(blocks))


def _accuracy(inp: Inputs) -> Section:
    if inp.metrics is None:
        return Section("accuracy", "Detection accuracy (paper 000 Table 1)", (_missing(
            inp, "detection metrics", "metrics", "", "binpick evaluate on infer's predictions",
            "With ground-truth perception no network ran."),))
    tasks = inp.metrics["tasks"]
    header = ("class", "source") + tuple(f"{label} {k}" for _, label in TASKS for k in ("P", "R", "mAP50"))
    classes: list[str] = []
    for task, _ in TASKS:
        for c in tasks.get(task, {}).get("classes", []):
            if c["name"] not in classes:
                classes.append(c["name"])

    def ours(name: str | None) -> tuple[str, ...]:
        cells = []
        for task, _ in TASKS:
            t = tasks.get(task)
            g = None if t is None else (t["overall"] if name is None else
                                        next((c for c in t["classes"] if c["name"] == name), None))
            cells += [f3(g.get(k)) if g else "–" for k in ("P", "R", "mAP50")]
        return tuple(cells)

    def theirs(fig: dict) -> tuple[str, ...]:
        return tuple(f3(fig[task][k]) for task, _ in TASKS for k in ("P", "R", "mAP50"))

    rows = []
    for name in classes:
        rows.append((name, "this run") + ours(name))
        if name in paper.TABLE1:
            rows.append((paper.TABLE1[name]["label"], "paper 000") + theirs(paper.TABLE1[name]))
    rows.append(("all classes", "this run") + ours(None))
    rows.append(("both sides (Table 2, our method)", "paper 000") + theirs(paper.TABLE2_MULTI_TASK))
    sig = sorted({s for c in tasks.get("keypoints", {}).get("classes", []) for s in c.get("kpt_oks_sigmas") or []})
    note = ("P and R at the confidence where the mean F1 over classes peaks (as Ultralytics reports them); "
            f"mAP50 at IoU (OKS) 0.5, up to {inp.metrics['max_dets']} detections per image. "
            + (f"Keypoint OKS sigmas {', '.join(f'{s:g}' for s in sig)} (from the object model); paper 000 used "
               "Ultralytics' 1/K = 0.25 for four keypoints, which is far more lenient." if sig else ""))
    blocks: list[Block] = [Table(f"Held-out set, {inp.metrics['images']} images", header, tuple(rows), note)]
    blocks.append(Table("COCO summary", ("task", "mAP50-95", "mAP50", "ground truths", "detections"), tuple(
        (label, f3(tasks[t]["overall"]["mAP50_95"]), f3(tasks[t]["overall"]["mAP50"]),
         str(tasks[t]["counts"]["gts"]), str(tasks[t]["counts"]["dets"])) for t, label in TASKS if t in tasks)))
    for f in inp.pr_plots:
        blocks.append(Figure(f"accuracy_{f.name}", plots.image_png(f, inp.params.image_max_width_px),
                             f"Precision against recall at IoU 0.5 ({f.stem[3:]}), from evaluate --plots."))
    return Section("accuracy", "Detection accuracy (paper 000 Table 1)", tuple(blocks))


def _latency(inp: Inputs) -> Section:
    title = "Inference latency (paper 000 Table 3)"
    meta = inp.predictions_meta
    summ = (meta or {}).get("timing_ms", {}).get("summary")
    if not summ:
        return Section("latency", title, (_missing(inp, "inference timings", "predictions", ".meta.json",
                                                   "written by binpick infer"),))
    mo = meta.get("model", {})
    where = f"{mo.get('device', '?')}, {mo.get('input_size', '?')} px"
    n = len(meta["timing_ms"].get("per_image", []))
    rows = [(f"Multi-task network, this run: forward pass ({where})", f"{summ['forward']['mean']:.1f}"),
            (f"Multi-task network, this run: pre-process + forward + post-process ({where})",
             f"{summ['pre']['mean'] + summ['forward']['mean'] + summ['post']['mean']:.1f}")]
    rows += [(f"{k} (paper 000, its GPU)", f"{v:.1f}") for k, v in paper.TABLE3_MS.items()]
    phases = ("read", "pre", "forward", "post", "encode", "total")
    detail = tuple((ph, f"{summ[ph]['mean']:.1f}", f"{summ[ph]['p50']:.1f}", f"{summ[ph]['p90']:.1f}")
                   for ph in phases if ph in summ)
    return Section("latency", title, (
        Table("Processing time per image", ("method", "processing time (ms)"), tuple(rows),
              "Mean over the images infer ran on. The paper timed a GPU; on a CPU the forward pass is tens of "
              "times slower, so compare ratios (bench-network times the sequential pair on this machine)."),
        Table(f"infer's phases over {n} images (ms)", ("phase", "mean", "p50", "p90"), detail,
              "read: image decode; pre: letterbox and normalise; post: NMS, masks and keypoints; "
              "encode: RLE for the COCO results.")))


def _poses(inp: Inputs) -> Section:
    title = "Pose accuracy (paper 000 Table 4)"
    if inp.pose_metrics is None:
        return Section("poses", title, (_missing(inp, "pose metrics", "pose_metrics", "",
                                                 "binpick evaluate on estimate-pose's poses.json"),))
    pmx = inp.pose_metrics
    rows = []
    for c in pmx["classes"]:
        rows.append((c["name"], "this run", pm(c.get("normal_mean_deg"), c.get("normal_std_deg")),
                     pm(c.get("te_mean_m"), c.get("te_std_m"), 1000.0),
                     f"{c['counts']['matched']} of {c['counts']['targets']}"))
        ref = paper.TABLE4.get(c["name"])
        if ref:
            rows.append((ref["label"], "paper 000", "{:.2f} ± {:.2f}".format(*ref["normal_deg"]),
                         "{:.2f} ± {:.2f}".format(*ref["translation_mm"]), "–"))
    o = pmx["overall"]
    rows.append(("all classes", "this run", pm(o.get("normal_mean_deg"), o.get("normal_std_deg")),
                 pm(o.get("te_mean_m"), o.get("te_std_m"), 1000.0),
                 f"{o['counts']['matched']} of {o['counts']['targets']}"))
    methods = Counter(i.get("method", "?") for im in (inp.poses or {}).get("images", []) for i in im["instances"])
    src = (inp.poses or {}).get("source")
    blocks: list[Block] = [Table(
        "Surface-normal and translation errors, mean ± std",
        ("class", "source", "normal orientation error (°)", "translation error (mm)", "posed targets"), tuple(rows),
        "Over the targets paired with an ok pose; normal error is the angle between the true and estimated "
        "directions of the class's view normal."
        + (f" Poses by {', '.join(f'{k} ({v})' for k, v in sorted(methods.items()))}"
           f" from {'ground-truth annotations' if src == 'gt' else 'the network predictions'}." if methods else ""))]
    detail = []
    for g in [dict(o, name="all")] + list(pmx["objects"]):
        detail.append((g["name"], f"{g['counts']['matched']} / {g['counts']['targets']}",
                       str(g["counts"]["failed"]), scaled(g["te_median_m"], 1000.0), scaled(g["re_median_deg"], 1.0),
                       scaled(g["add_mean_m"], 1000.0), scaled(g["adds_mean_m"], 1000.0), f3(g["auc"]),
                       f3(g["within_diameter_fraction"]), f3(g["AR"])))
    frac = pmx["params"].get("add_fraction_of_diameter")
    blocks.append(Table("Per object", ("object", "matched / targets", "failed", "te median (mm)", "re median (°)",
                                       "ADD mean (mm)", "ADD-S mean (mm)", "ADD(-S) AUC",
                                       f"within {frac:g} x diameter" if frac else "within the diameter fraction",
                                       "BOP AR"),
                        tuple(detail), "ADD over a symmetric object's twin poses is large though the pose is "
                        "right; ADD(-S) takes ADD-S for symmetric objects. AUC of the pass rate against the "
                        f"ADD(-S) threshold over [0, {pmx['params'].get('auc_max_m', '?')} m] (paper 001 Fig. 8); "
                        "AR = mean of BOP'19 AR_MSSD and AR_MSPD."))
    if o["failures"]:
        blocks.append(Table("Instances estimate-pose could not solve", ("reason", "instances"),
                            tuple((k, str(v)) for k, v in sorted(o["failures"].items(), key=lambda kv: -kv[1]))))
    cv = pmx.get("curves")
    if cv:
        t_cm = [t * 100.0 for t in cv["thresholds_m"]]
        series = {k: v for k, v in cv.items() if k != "thresholds_m"}
        if len(series) == 2:  # one object: its curve is the overall one
            series = {"all": series["all"]}
        blocks.append(Figure("poses_add_curve.png", plots.curves(
            t_cm, series, "ADD(-S) threshold (cm)", "poses within threshold", "ADD(-S) accuracy-threshold curve",
            (0.0, 1.0)), "Fraction of targets whose pose is within the ADD (ADD-S for symmetric objects) "
            "threshold; a miss never passes."))
    else:
        blocks.append(Paragraph("pose_metrics.json holds no curves (written by an older binpick); "
                                "re-run binpick evaluate to draw the ADD curve.", kind="note"))
    return Section("poses", title, tuple(blocks))


def _grasps(inp: Inputs) -> Section:
    title = "Grasps (rank-grasps)"
    g = inp.grasps
    if g is None:
        return Section("grasps", title, (_missing(inp, "grasps", "grasps", "", "binpick rank-grasps"),))
    ims = g["images"]
    fam = Counter()
    rej = Counter()
    for im in ims:
        for f, c in im.get("counts", {}).items():
            fam[(f, "candidates")] += c["candidates"]
            fam[(f, "rejected")] += c["rejected"]
        rej.update(r["reason"] for r in im["rejected"])
    blocks: list[Block] = [
        Paragraph(f"Gripper {g['gripper'].get('name', '?')}, families {', '.join(g['families'])}, "
                  f"strategy {g['strategy']}, instances from {g['source']}."),
        Table("Candidates over all images", ("family", "candidates", "rejected", "feasible"), tuple(
            (f, str(fam[(f, "candidates")]), str(fam[(f, "rejected")]),
             str(fam[(f, "candidates")] - fam[(f, "rejected")])) for f in g["families"]),
            f"{sum(bool(im['grasps']) for im in ims)} of {len(ims)} images have at least one feasible grasp.")]
    if rej:
        blocks.append(Table("Why candidates were rejected", ("reason", "candidates"),
                            tuple((k, str(v)) for k, v in sorted(rej.items(), key=lambda kv: (-kv[1], kv[0])))))
    for im in ims[: inp.params.grasp_images]:
        top = im["grasps"][: inp.params.grasps_per_image]
        rows = tuple((str(x["rank"]), x["family"], f3(x["score"]),
                      ", ".join(f"{k} {v:.2f}" for k, v in x["sub_scores"].items()),
                      scaled(x.get("width_m"), 1000.0, 1),
                      str((x.get("instance") or {}).get("object_name", "–"))) for x in top)
        name = Path(im["file_name"]).name
        if rows:
            blocks.append(Table(f"Image {im['image_id']} ({name}): top {len(rows)} of {len(im['grasps'])} grasps",
                                ("rank", "family", "score", "sub-scores", "width (mm)", "object"), rows))
        elif im["grasps"]:
            blocks.append(Paragraph(f"Image {im['image_id']} ({name}): {len(im['grasps'])} feasible grasps.",
                                    kind="note"))
        else:
            blocks.append(Paragraph(f"Image {im['image_id']} ({name}): no feasible grasp "
                                    f"({len(im['rejected'])} candidates rejected).", kind="note"))
        f = inp.overlays.get(int(im["image_id"]))
        if f is not None:
            blocks.append(Figure(f"grasps_overlay_{f.stem}.png", plots.image_png(f, inp.params.image_max_width_px),
                                 f"Image {im['image_id']}: the top grasps drawn by rank-grasps --overlay."))
    return Section("grasps", title, tuple(blocks))


def _simulation(inp: Inputs) -> Section:
    title = "Simulated picking (paper 002 §4.3–4.4)"
    s = inp.sim
    if s is None:
        return Section("simulation", title, (_missing(inp, "simulation", "sim", "/report.json",
                                                      "binpick simulate-pick -o"),))
    c = s["counts"]
    prm = s.get("params", {})
    objs = prm.get("objects")
    known = [(label, prm.get(key)) for label, key in (("gripper", "grasp_gripper"), ("perception", "perception"),
                                                       ("pose method", "pose_method"))]
    setup = ", ".join([f"{label} {v}" for label, v in known if isinstance(v, str)]
                      + ([f"objects {', '.join(map(str, objs))}"] if isinstance(objs, list) else [])
                      + [f"{c['episodes']} bins"])
    setup = setup[0].upper() + setup[1:] + "."
    cl = _ci_label(s)
    rows = ((f"first-attempt success [{cl}]", ci(s["success_rate_first_attempt"], s["ci95_first_attempt"])),
            (f"success over all attempts [{cl}]", ci(s["success_rate"], s["ci95"])),
            ("success, mean over objects", f3(s["success_rate_macro"])),
            ("attempts", str(c["attempts"])), ("parts in the bins / picked", f"{c['parts_initial']} / {c['parts_picked']}"),
            ("bins cleared", f"{c['bins_cleared']} of {c['episodes']}"),
            ("attempts per picked part", scaled(s["attempts_per_part"], 1.0)),
            ("picks per simulated hour", scaled(s["picks_per_sim_hour"], 1.0, 0)),
            ("picks that lifted another part than the target", str(c["picked_other_part"])))
    b = s["bootstrap"]
    blocks: list[Block] = [Paragraph(setup), Table("Outcome", ("quantity", "value"), rows,
                                                   f"Intervals: {b['method']} bootstrap, {b['n_resamples']} "
                                                   "resamples." + _success_rule(prm))]
    fails = s["failures"]
    blocks.append(Table("Failure breakdown", ("category", "attempts"), tuple((k, str(v)) for k, v in fails.items())))
    if c["attempts"]:
        blocks.append(Figure("sim_failures.png", plots.bars(list(fails), list(fails.values()), "attempts",
                                                            "Failed attempts by category"),
                             "Failed attempts by category (paper 002 §4.3 taxonomy)."))
    t = s["timing_s"]
    blocks.append(Table("Timing per attempt (s)", ("phase", "p50", "p90", "p95", "mean", "max"), tuple(
        (ph, *(scaled(t[ph][k], 1.0, 3) for k in ("p50", "p90", "p95", "mean", "max"))) for ph in t),
        "perception and planning: wall seconds of binpick's code on this machine; execution: simulated "
        "seconds of the robot's motion; cycle = their sum."))
    bv = s["budget_violations"]
    blocks.append(Table("Budgets (paper 002 §4.4)", ("budget", "limit (s)", "attempts over it"), (
        ("perception to plan", f"{bv['budgets_s']['perception_to_plan_s']:g}", f"{bv['perception_to_plan']} of {c['attempts']}"),
        ("pick (cycle)", f"{bv['budgets_s']['pick_s']:g}", f"{bv['pick']} of {c['attempts']}"))))
    for key, label in (("by_object", "object"), ("by_clutter", "parts in the bin")):
        grp = s[key]
        if grp:
            blocks.append(Table(f"Success by {label}", (label, "attempts", "successes", f"success [{cl}]"), tuple(
                (k, str(v["attempts"]), str(v["successes"]), ci(v["success_rate"], v["ci95"])) for k, v in grp.items())))
    intr = s["intrusion"]
    if intr["stops"] or intr["min_distance_m"] is not None:
        blocks.append(Table("Workspace-intrusion stops (paper 003 §VI)", ("quantity", "value"), (
            ("stops", str(intr["stops"])), ("stop latency p50 / max (s)",
                                            f"{scaled(intr['latency_s']['p50'], 1.0, 3)} / {scaled(intr['latency_s']['max'], 1.0, 3)}"),
            ("closest approach of the intruder (m)", scaled(intr["min_distance_m"], 1.0, 3)),
            ("contact", "yes" if intr["contact"] else "no"))))
    captions = {"cycle_time_hist.png": "Cycle time per attempt (perception + planning + execution), pick budget "
                                       "dashed; from simulate-pick.",
                "success_by_clutter.png": "Success rate by the number of parts in the bin; from simulate-pick.",
                "success_by_object.png": "Success rate by object; from simulate-pick."}
    for name, f in inp.sim_plots.items():
        blocks.append(Figure(f"sim_{name}", plots.image_png(f, inp.params.image_max_width_px), captions[name]))
    return Section("simulation", title, tuple(blocks))


SECTIONS = (_overview, _dataset, _model, _accuracy, _latency, _poses, _grasps, _simulation)


def compute(inp: Inputs) -> Page:
    """The page of a gathered run: no file is read but the images `gather` listed (scaled and
    embedded), nothing is written."""
    return Page(title=inp.params.title,
                subtitle=f"binpick {__version__} · run {inp.run_dir.name}",
                sections=tuple(build(inp) for build in SECTIONS),
                generator=f"binpick {__version__}")


def run(run_dir: str | Path, out: str | Path, params: Params, progress: Callable[[str], None] | None = None) -> Page:
    """Write OUT (.html, self-contained), OUT with .md and the folder OUT-stem_files/ (the Markdown's
    figures), and OUT.meta.json; each atomically, the HTML last. Bad input raises before anything is
    written."""
    from binpick_cli import params as params_mod
    from binpick_cli.formats import report as report_fmt
    from binpick_cli.formats.provenance import make_meta

    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise InputError("expected an .html file name", file=out, field="--out")
    inp = gather(run_dir, params)
    if progress:
        progress(f"read {len(inp.read)} files of {run_dir}")
    page = compute(inp)
    meta = make_meta(STAGE, params_mod.to_dict(params), None, inp.read)
    report_fmt.save(out, page, meta)
    return page


def summary(page: Page) -> str:
    """One line per section: its id and how many tables and figures it holds."""
    return "\n".join(f"{s.id}: {sum(isinstance(b, Table) for b in s.blocks)} tables, "
                     f"{sum(isinstance(b, Figure) for b in s.blocks)} figures" for s in page.sections)
