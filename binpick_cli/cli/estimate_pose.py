"""`binpick estimate-pose`: thin wrapper over binpick_cli.stages.estimate_pose."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console
from binpick_cli.errors import InputError

HELP = """6D poses (T_cam_from_obj) of every instance, from predictions or the ground truth, plus depth.

Methods (--method): planar-keypoints (paper 000: four keypoints lifted onto
a plane fitted to the masked depth, frame from two edges), pnp (paper 001:
model keypoints against 2D keypoints with OpenCV solvePnP), register (paper
004: FPFH + RANSAC against the CAD model, then point-to-plane ICP; --set
register_init=pnp starts ICP from another method's pose, the global search
where that fails), pca (paper 003: the principal axes of the instance's
point cloud).

DATASET is a dataset folder (coco.json + frames/*.npz with depth and K).
PREDICTIONS is binpick infer's predictions.json; with --use-gt the dataset's
own annotations are used instead, so pose accuracy can be measured apart
from detection (binpick evaluate DATASET poses.json). --cgp adds paper 001's
protective check (keep / replace / reject each translation against the
measured point cloud); --handeye (with --robot-poses for eye-in-hand) adds
T_base_from_obj and the controller's quaternion + translation. An instance
that cannot be solved is recorded with its failure reason; method parameters
are --set <method>_<name>=value (see --print-params).

Examples:

  binpick estimate-pose data/usb_val --use-gt -o poses.json

  binpick estimate-pose data/cub_val preds.json -o poses.json --method pnp --cgp

  binpick estimate-pose data/cub_val --use-gt -o poses.json --method register --set register_init=pnp

  binpick estimate-pose data/bin preds.json -o poses.json --handeye handeye.json --robot-poses robot.json
"""


def register(app: typer.Typer) -> None:
    @app.command("estimate-pose", help=HELP)
    @common.stage_options
    def estimate_pose(
        dataset: Annotated[Path, typer.Argument(metavar="DATASET", help="Dataset folder (coco.json + frames/*.npz).")],
        out: common.Out,
        predictions: Annotated[Optional[Path], typer.Argument(
            metavar="[PREDICTIONS]", help="COCO results (binpick infer); omit with --use-gt.")] = None,
        method: Annotated[Optional[str], typer.Option(
            "--method", help="planar-keypoints, pnp, register or pca (param method).")] = None,
        use_gt: Annotated[bool, typer.Option("--use-gt", help="Solve the dataset's ground-truth annotations.")] = False,
        cgp: Annotated[bool, typer.Option("--cgp", help="Protective check of each translation (param cgp).")] = False,
        handeye: Annotated[Optional[Path], typer.Option("--handeye", help="handeye.json (binpick calibrate-handeye).")] = None,
        robot_poses: Annotated[Optional[Path], typer.Option(
            "--robot-poses", help="binpick.robot_poses JSON: T_base_from_flange per image (eye-in-hand).")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import estimate_pose as stage

        sets: list[str] = []
        if method is not None:
            sets.append(f"method={method}")
        if cgp:
            sets.append("cgp=true")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return
        if use_gt == (predictions is not None):
            raise InputError("give PREDICTIONS or --use-gt (exactly one)", field="PREDICTIONS")
        with console.progress(f"estimate-pose ({p.method})") as bar:
            doc = stage.run(dataset, predictions, out, p, seed=opts.seed, handeye=handeye, robot_poses=robot_poses,
                            progress=bar)
        insts = [i for im in doc["images"] for i in im["instances"]]
        ok = sum(i["ok"] for i in insts)
        failures = Counter(i["failure"] for i in insts if not i["ok"])
        why = ", ".join(f"{k} {v}" for k, v in failures.most_common())
        console.info(f"{len(doc['images'])} images, {ok}/{len(insts)} instances solved"
                     + (f" (failed: {why})" if why else "") + f"; wrote {out}")
