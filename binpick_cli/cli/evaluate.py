"""`binpick evaluate`: thin wrapper over binpick_cli.stages.evaluate."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from binpick_cli.cli import common, console

HELP = """Box, mask and keypoint metrics of COCO results (binpick infer's predictions.json) against a dataset.

pycocotools' COCOeval with maxDets [1, 10, max_dets] (default 300: a bin holds more than COCO's
100), OKS sigmas from the categories (kpt_oks_sigmas, from the object models), symmetry-aware
keypoint matching. Writes mAP50 and mAP50-95 per class and overall, P and R at the confidence
where the mean F1 over classes peaks (as Ultralytics reports them), and COCO's summary stats.
With --set max_dets=100 (20 for keypoints) the numbers are COCO's standard ones.

Examples:

  binpick evaluate data/usb_val predictions.json -o metrics.json --plots plots

  binpick evaluate instances.json results.json -o metrics.json --set max_dets=100
"""


def register(app: typer.Typer) -> None:
    @app.command("evaluate", help=HELP)
    def evaluate(
        dataset: Annotated[Path, typer.Argument(help="Dataset folder (coco.json), or a COCO annotations file.")],
        predictions: Annotated[Path, typer.Argument(help="COCO results JSON (binpick infer -o predictions.json).")],
        out: common.Out,
        plots: Annotated[Optional[Path], typer.Option("--plots", help="Folder of PR-curve PNGs, one per task.")] = None,
        params_file: common.ParamsFile = None,
        set_: common.Set = None,
        print_params: common.PrintParams = False,
        seed: common.Seed = 0,
        device: common.Device = "cpu",
        verbose: common.Verbose = 0,
        quiet: common.Quiet = False,
    ) -> None:
        from binpick_cli.stages import evaluate as stage

        p = common.resolve(stage.Params, params_file, set_, print_params, verbose, quiet, device)
        if p is None:
            return
        metrics = stage.run(dataset, predictions, out, p, plots=plots, seed=seed,
                            warn=lambda msg: console.info(f"[yellow]warning:[/yellow] {escape(msg)}"))
        for task, t in metrics["tasks"].items():
            o = t["overall"]
            fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
            console.info(f"{task:9s} P {fmt(o['P'])}  R {fmt(o['R'])}  mAP50 {fmt(o['mAP50'])}  "
                         f"mAP50-95 {fmt(o['mAP50_95'])}  ({t['counts']['gts']} GTs, {t['counts']['dets']} detections)")
        console.info(f"wrote {out}" + (f" and {plots}" if plots is not None else ""))
