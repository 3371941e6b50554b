"""`binpick render-dataset`: thin wrapper over binpick_cli.stages.render_dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console
from binpick_cli.errors import InputError

HELP = """Render synthetic bin-picking scenes with exact ground truth into a dataset folder.

Drops parts into a bin in pybullet, lets them settle, renders RGB, clean and
sensor-like depth, instance masks, poses, boxes, classes and keypoints (COCO
+ npz frames), with domain randomisation. With no parameters: 8 images of
8-20 usb_packs seen by a RealSense-D435-like camera at 640x480.

Examples:

  binpick render-dataset -o data/usb --set num_images=100

  binpick render-dataset -o part1 --shard 1/2 ; binpick render-dataset -o part2 --shard 2/2

  binpick render-dataset --merge part1 part2 -o data/usb
"""


def _parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise InputError(f"expected I/N such as 1/4, got {text!r}", field="--shard") from None
    return i, n


def register(app: typer.Typer) -> None:
    @app.command("render-dataset", help=HELP)
    @common.stage_options
    def render_dataset(
        out: common.Out,
        shards: Annotated[Optional[list[Path]], typer.Argument(help="With --merge: shard folders to reunite.")] = None,
        merge: Annotated[bool, typer.Option("--merge", help="Reunite shard folders given as arguments into --out.")] = False,
        shard: Annotated[Optional[str], typer.Option("--shard", help="Render only shard I of N (1-based), e.g. 2/4.")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import render_dataset as stage

        if merge:
            opts.set_verbosity()
            if not shards:
                raise InputError("expected shard folders to merge", field="--merge")
            stage.merge(shards, out)
            console.info(f"merged {len(shards)} shards into {out}")
            return
        if shards:
            raise InputError("render-dataset takes no input paths (did you mean --merge?)", field="arguments")
        p = opts.resolve(stage.Params)
        if p is None:
            return
        with console.progress("rendering") as bar:
            stage.run(out, p, seed=opts.seed, shard=_parse_shard(shard), progress=bar)
        console.info(f"wrote {out}")
