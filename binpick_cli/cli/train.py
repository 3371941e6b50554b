"""`binpick train`: thin wrapper over binpick_cli.stages.train."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console

HELP = """Train the multi-task network (boxes + instance masks + keypoints in one pass) on a dataset.

DATASET is a dataset folder (render-dataset or annotate-convert output), or
a split folder with train/ and val/ (annotate-convert --split). Defaults
follow paper 000: Adam, lr 0.002, input 640, no pretrained weights; stops at
--epochs, below loss_threshold, or after `patience` epochs without a better
validation fitness. `--set time_budget_s=3600` fits the epochs (and the lr
decay) to a time budget, refitted after every epoch. RUN_DIR gets last.pt
(with what --resume needs), best.pt, results.csv (every loss part and
validation metric per epoch) and results.png. Until the run ends it lives in
RUN_DIR.partial; `--resume` continues an interrupted run with identical
results (under a time budget, later refits follow the resumed run's clock).

On a CPU with native bfloat16 (AVX512-BF16, AMX) the network trains in
bfloat16 autocast, the loss in float32 (`--set amp=false`: float32); CUDA
uses float16. Decoded samples are kept in RAM when they take at most a
quarter of the available memory (`--set cache=ram|off` to force).

Several processes (GPUs or CPU workers) through PyTorch DDP:

  torchrun --nproc_per_node 2 -m binpick_cli train ds -o run

Examples:

  binpick train data/usb -o runs/usb --imgsz 320 --epochs 50

  binpick train data/splits -o runs/usb --set scale=s --set mosaic=0.5

  binpick train data/usb -o runs/usb --imgsz 320 --epochs 50 --resume

  binpick train data/usb -o runs/usb --imgsz 320 --set infer_size=640

(the last: 320 px windows of the images at 640, a model that runs at 640
for the training cost of 320 steps)
"""


def register(app: typer.Typer) -> None:
    @app.command("train", help=HELP)
    @common.stage_options
    def train(
        dataset: Annotated[Path, typer.Argument(help="Training dataset folder (or a split folder with train/ and val/).")],
        out: common.Out,
        val: Annotated[Optional[Path], typer.Option("--val", help="Validation dataset folder.")] = None,
        epochs: Annotated[Optional[int], typer.Option("--epochs", help="Maximum epochs (param epochs).")] = None,
        imgsz: Annotated[Optional[int], typer.Option("--imgsz", help="Square input size, a multiple of 32 (param input_size).")] = None,
        batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="Images per step, all processes together.")] = None,
        resume: Annotated[bool, typer.Option("--resume", help="Continue the interrupted run in RUN_DIR.partial.")] = False,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import train as stage

        sets: list[str] = []
        for key, value in (("epochs", epochs), ("input_size", imgsz), ("batch_size", batch_size)):
            if value is not None:
                sets.append(f"{key}={value}")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return
        rank0 = stage.world_size() == 1 or int(__import__("os").environ.get("RANK", "0")) == 0
        with console.progress("training") as bar:
            result = stage.run(dataset, out, p, seed=opts.seed, device=opts.device, val=val, resume=resume,
                               progress=bar if rank0 else None, log=console.info if rank0 else None)
        if rank0:
            console.info(f"stopped after {result.epochs_done} epochs ({result.stop_reason}); best epoch "
                         f"{result.best_epoch}; wrote {out}")
