"""`binpick annotate-convert`: thin wrapper over binpick_cli.stages.annotate_convert."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console
from binpick_cli.errors import InputError

HELP = """Convert labelled datasets between formats, or merge / split them.

Formats: binpick, coco (also Roboflow's COCO export), via, labelme,
yolo-seg, yolo-pose, bop, dope. Bad records stop the run (exit 2, naming
file, record and field) unless --lenient, which drops them and lists them in
DST/dropped.json.

Examples:

  binpick annotate-convert labels.json -o ds --from coco --to binpick --no-image-check

  binpick annotate-convert ds -o yolo --from binpick --to yolo-pose

  binpick annotate-convert via_project.json -o ds --from via --categories cats.yaml

  binpick annotate-convert ds1 ds2 -o all --merge

  binpick annotate-convert all -o splits --split 8:2 --set stratify=true

  binpick annotate-convert splits/train -o train_aug --augment 4
"""


def _ratios(text: str) -> list[float]:
    try:
        ratios = [float(x) for x in text.replace(",", ":").split(":")]
    except ValueError:
        raise InputError(f"expected ratios such as 8:2 or 7:2:1, got {text!r}", field="--split") from None
    return ratios


def register(app: typer.Typer) -> None:
    @app.command("annotate-convert", help=HELP)
    @common.stage_options
    def annotate_convert(
        sources: Annotated[list[Path], typer.Argument(help="Source dataset(s): a folder or a label file.")],
        out: common.Out,
        from_format: Annotated[Optional[str], typer.Option("--from", help="Source format (default binpick).")] = None,
        to_format: Annotated[Optional[str], typer.Option("--to", help="Output format (default binpick).")] = None,
        categories: Annotated[Optional[Path], typer.Option("--categories", help="binpick.categories YAML: class and keypoint names, skeleton, flip pairs, OKS sigmas.")] = None,
        no_image_check: Annotated[bool, typer.Option("--no-image-check", help="Allow label-only data whose images are absent.")] = False,
        lenient: Annotated[bool, typer.Option("--lenient", help="Drop bad records (listed in DST/dropped.json) instead of failing.")] = False,
        merge: Annotated[bool, typer.Option("--merge", help="Merge several SRC datasets into one.")] = False,
        split: Annotated[Optional[str], typer.Option("--split", help="Split into train/val(/test) by ratios, e.g. 8:2.")] = None,
        augment: Annotated[Optional[int], typer.Option("--augment", help="Add N augmented copies of every training image.")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import annotate_convert as stage

        sets: list[str] = []
        for key, value in (("from_format", from_format), ("to_format", to_format)):
            if value is not None:
                sets.append(f"{key}={value}")
        if categories is not None:
            sets.append(f"categories={categories}")
        if no_image_check:
            sets.append("check_images=false")
        if lenient:
            sets.append("lenient=true")
        if sum(x is not None and x is not False for x in (merge, split, augment)) > 1:
            raise InputError("choose one of --merge, --split and --augment", field="--merge")
        if augment is not None:
            sets += ["operation=augment", f"augment_factor={augment}"]
        if merge:
            sets.append("operation=merge")
        if split:
            sets.append("operation=split")
            sets.append(f"split_ratios=[{', '.join(str(r) for r in _ratios(split))}]")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return
        report = stage.run(sources, out, p, seed=opts.seed)
        if report.problems:
            console.info(f"dropped {len(report.problems)} bad records (see {out / 'dropped.json'})")
        console.info(f"wrote {out}")
