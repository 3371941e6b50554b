"""`binpick infer`: thin wrapper over binpick_cli.stages.infer."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console
from binpick_cli.errors import InputError

HELP = """Run the multi-task network: boxes, instance masks and keypoints from one forward pass.

MODEL is a checkpoint (.pt, from `binpick train`) or an .onnx file written
by `--export onnx` (runs with onnxruntime on the CPU). INPUT is an image, a
folder of images (png, jpg, jpeg, bmp) or a dataset folder (its coco.json
image ids, so `binpick evaluate` can score the output). OUT gets COCO
results (bbox, RLE mask, keypoints with scores) and OUT.meta.json (images,
categories, per-image read / pre / forward / post / encode times). The
default --conf 0.25 is for looking at results; evaluation wants --conf
0.001.

Examples:

  binpick infer runs/usb/best.pt data/usb_val -o preds.json --conf 0.001

  binpick infer runs/usb/best.pt bin.png -o preds.json --overlays overlays

  binpick infer runs/usb/best.pt --export onnx -o usb.onnx

  binpick infer usb.onnx images/ -o preds.json
"""


def _timing_table(summary: dict) -> None:
    from rich.table import Table

    table = Table(title="per-image time (ms)", title_justify="left")
    for col in ("phase", "mean", "p50", "p90"):
        table.add_column(col, justify="left" if col == "phase" else "right")
    for phase, s in summary.items():
        table.add_row(phase, *(f"{s[k]:.1f}" for k in ("mean", "p50", "p90")))
    console.console.print(table)


def register(app: typer.Typer) -> None:
    @app.command("infer", help=HELP)
    @common.stage_options
    def infer(
        model: Annotated[Path, typer.Argument(metavar="MODEL", help="Checkpoint (.pt) or ONNX model (.onnx).")],
        out: common.Out,
        input_path: Annotated[Optional[Path], typer.Argument(
            metavar="INPUT", help="Image, image folder or dataset folder (none with --export).")] = None,
        conf: Annotated[Optional[float], typer.Option("--conf", help="Confidence threshold (param conf_threshold; 0.001 for evaluation).")] = None,
        iou: Annotated[Optional[float], typer.Option("--iou", help="NMS IoU threshold (param iou_threshold).")] = None,
        max_det: Annotated[Optional[int], typer.Option("--max-det", help="Most detections per image (param max_det).")] = None,
        batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="Images per forward pass.")] = None,
        imgsz: Annotated[Optional[int], typer.Option("--imgsz", help="Square input size, a multiple of 32 (default: the model's).")] = None,
        overlays: Annotated[Optional[Path], typer.Option("--overlays", help="Folder for overlay PNGs (masks, boxes, keypoints).")] = None,
        export: Annotated[Optional[str], typer.Option("--export", help="'onnx': write MODEL as ONNX to --out instead of predicting.")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import infer as stage

        sets: list[str] = []
        for key, value in (("conf_threshold", conf), ("iou_threshold", iou), ("max_det", max_det),
                           ("batch_size", batch_size), ("input_size", imgsz)):
            if value is not None:
                sets.append(f"{key}={value}")
        if export is not None:
            sets.append(f"export={export}")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return
        if p.export:
            if overlays is not None:
                raise InputError("--overlays draws predictions; --export writes a model", field="--overlays")
            stage.run(model, input_path, out, p, device=opts.device, seed=opts.seed)
            console.info(f"wrote {out}")
            return

        def per_image(t: dict) -> None:
            console.debug(f"{t['file_name']}: {t['detections']} detections, " + ", ".join(
                f"{k} {t[k]:.1f}" for k in (*stage.PHASES, "total")) + " ms")

        with console.progress("inferring") as bar:
            report = stage.run(model, input_path, out, p, device=opts.device, progress=bar, on_image=per_image,
                               overlays=overlays, seed=opts.seed)
        for w in report.warnings:
            console.info(f"[yellow]warning:[/yellow] {w}")
        if console.VERBOSITY["level"] >= 0:
            _timing_table(report.summary)
        console.info(f"{report.num_images} images, {report.num_detections} detections ({report.model_kind} on "
                     f"{report.device}); wrote {out}" + (f" and {overlays}" if overlays else ""))
