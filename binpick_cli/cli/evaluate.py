"""`binpick evaluate`: thin wrapper over binpick_cli.stages.evaluate."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from binpick_cli.cli import common, console

HELP = """Box, mask and keypoint metrics of COCO results (binpick infer's predictions.json) against a dataset,
or 6D pose metrics of a poses.json (binpick estimate-pose) or a BOP'19 results CSV.

pycocotools' COCOeval with maxDets [1, 10, max_dets] (default 300: a bin
holds more than COCO's 100), OKS sigmas from the categories (kpt_oks_sigmas,
from the object models), symmetry-aware keypoint matching. Writes mAP50 and
mAP50-95 per class and overall, P and R at the confidence where the mean F1
over classes peaks (as Ultralytics reports them), and COCO's summary stats.
With --set max_dets=100 (20 for keypoints) the numbers are COCO's standard
ones.

Poses (second argument a poses.json with schema binpick.poses, or a .csv):
writes binpick.pose_metrics per class, per object and overall: translation /
symmetric rotation / surface-normal errors, ADD and ADD-S, the ADD(-S) AUC
up to auc_max_m (paper 001), the fraction within add_fraction_of_diameter of
the diameter, and BOP'19 AR_MSSD / AR_MSPD (mssd_thresholds x diameter,
mspd_thresholds_px at 640 px width). Instances pair with ground truth by
ann_id, or by box IoU >= iou_match; failed ones count as misses. A .csv is
evaluated against a BOP folder (test/SCENE/, models_eval/,
test_targets_bop19.json) as bop_toolkit's eval_bop19_pose does. --plots
writes the ADD(-S) accuracy-threshold curves. Pose parameters: auc_max_m,
add_fraction_of_diameter, iou_match, mssd_thresholds, mspd_thresholds_px,
mspd_reference_width_px, model_surface_points, add_max_points,
max_sym_disc_step_rad, ignore_crowd, curve_points (--print-params with a
poses file shows them).

Examples:

  binpick evaluate data/usb_val predictions.json -o metrics.json --plots plots

  binpick evaluate instances.json results.json -o metrics.json --set max_dets=100

  binpick evaluate data/usb_val poses.json -o pose_metrics.json --plots pose_plots

  binpick evaluate lmo results/method_lmo-test.csv -o pose_metrics.json
"""


def register(app: typer.Typer) -> None:
    @app.command("evaluate", help=HELP)
    @common.stage_options
    def evaluate(
        dataset: Annotated[Path, typer.Argument(help="Dataset folder (coco.json), or a COCO annotations file.")],
        predictions: Annotated[Path, typer.Argument(help="COCO results JSON (binpick infer -o predictions.json), a "
                                                         "poses.json (binpick.poses) or a BOP'19 results .csv.")],
        out: common.Out,
        plots: Annotated[Optional[Path], typer.Option("--plots", help="Folder of PR-curve PNGs, one per task (poses: "
                                                                      "ADD(-S) accuracy-threshold curves).")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import evaluate as stage

        p = opts.resolve(stage.params_class(predictions))
        if p is None:
            return
        metrics = stage.run(dataset, predictions, out, p, plots=plots, seed=opts.seed,
                            warn=lambda msg: console.info(f"[yellow]warning:[/yellow] {escape(msg)}"))
        if metrics.get("schema") == "binpick.pose_metrics":
            _report_poses(metrics)
            console.info(f"wrote {out}" + (f" and {plots}" if plots is not None else ""))
            return
        for task, t in metrics["tasks"].items():
            o = t["overall"]
            fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
            console.info(f"{task:9s} P {fmt(o['P'])}  R {fmt(o['R'])}  mAP50 {fmt(o['mAP50'])}  "
                         f"mAP50-95 {fmt(o['mAP50_95'])}  ({t['counts']['gts']} GTs, {t['counts']['dets']} detections)")
        console.info(f"wrote {out}" + (f" and {plots}" if plots is not None else ""))


def _report_poses(metrics: dict) -> None:
    """One line per object and the overall line of a binpick.pose_metrics document, on stderr."""
    def fmt(v, scale=1.0, digits=3):
        return "-" if v is None else f"{v * scale:.{digits}f}"

    rows = [(o["name"], o) for o in metrics["objects"]] + [("all", metrics["overall"])]
    for name, g in rows:
        c = g["counts"]
        console.info(f"{escape(name):12s} AR_MSSD {fmt(g['AR_MSSD'])}  AR_MSPD {fmt(g['AR_MSPD'])}  AUC {fmt(g['auc'])}  "
                     f"{c['matched']}/{c['targets']} matched  {c['false_positives']} FP  {c['failed']} failed")
    o = metrics["overall"]
    console.info(f"{'':12s} median te {fmt(o['te_median_m'], 1000, 1)} mm  re {fmt(o['re_median_deg'], 1, 2)} deg  "
                 f"ADD {fmt(o['add_mean_m'], 1000, 1)} mm  ADD-S {fmt(o['adds_mean_m'], 1000, 1)} mm (means)")
