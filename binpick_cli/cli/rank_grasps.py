"""`binpick rank-grasps`: thin wrapper over binpick_cli.stages.rank_grasps."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console

HELP = """Ranked, collision-checked grasps for every image of POSES (binpick estimate-pose).

Candidate families (--families, default all three, one ranking): instance
(paper 000: one top-down grasp per instance whose mask and keypoint scores
S_mask, S_kpt and S pass 0.91 / 0.94 / 0.92), valley (paper 003: ridges of
the depth map narrower than the jaws, no detector needed; parallel jaws
only), surface (paper 002: grasps sampled along the visible surface normals,
antipodal contacts on the model at its pose or a sealing suction patch,
scored S = 0.4 Q_wrench + 0.3 Q_align + 0.3 Q_clear). Every candidate is
checked for collision of the gripper at the grasp and along the approach
from the pre-grasp pose against the depth points and the bin walls (5 mm
safety margin); rejected ones keep their reason in grasps.json.

DATASET is the dataset folder the poses were solved on (coco.json +
frames/*.npz with depth). With poses from predictions pass the same
--predictions. --gripper is a built-in (robotiq_2f85, franka_hand,
suction_30mm) or a binpick.gripper YAML. The bin comes from the dataset's
coco.json (render-dataset writes it) or --bin. --handeye (with --robot-poses
for eye-in-hand) adds T_base_from_grasp, the pre-grasp and the controller's
quaternion + position. --strategy orders the feasible grasps: score,
highest, least_occluded or nearest (--set reference_point_cam_m=\\[x,y,z]);
under score, instance grasps (S >= 0.92 by Algorithm 2) come before the
other families' S(g).

Examples:

  binpick rank-grasps data/bin poses.json -o grasps.json --overlay grasps_overlay

  binpick rank-grasps data/bin poses.json -o grasps.json --gripper suction_30mm --families surface

  binpick rank-grasps data/bin poses.json -o grasps.json --predictions preds.json --handeye handeye.json --robot-poses robot.json
"""


def register(app: typer.Typer) -> None:
    @app.command("rank-grasps", help=HELP)
    @common.stage_options
    def rank_grasps(
        dataset: Annotated[Path, typer.Argument(metavar="DATASET", help="Dataset folder (coco.json + frames/*.npz).")],
        poses: Annotated[Path, typer.Argument(metavar="POSES", help="poses.json (binpick estimate-pose).")],
        out: common.Out,
        predictions: Annotated[Optional[Path], typer.Option(
            "--predictions", help="predictions.json the poses were solved from (poses with source predictions).")] = None,
        gripper: Annotated[Optional[str], typer.Option(
            "--gripper", help="Built-in gripper name or binpick.gripper YAML (param gripper).")] = None,
        families: Annotated[Optional[str], typer.Option(
            "--families", help="Comma-separated: instance, valley, surface (param families).")] = None,
        strategy: Annotated[Optional[str], typer.Option(
            "--strategy", help="score, highest, least_occluded or nearest (param strategy).")] = None,
        bin_file: Annotated[Optional[Path], typer.Option("--bin", help="binpick.bin YAML (else the dataset's bin).")] = None,
        handeye: Annotated[Optional[Path], typer.Option("--handeye", help="handeye.json (binpick calibrate-handeye).")] = None,
        robot_poses: Annotated[Optional[Path], typer.Option(
            "--robot-poses", help="binpick.robot_poses JSON: T_base_from_flange per image (eye-in-hand).")] = None,
        overlay: Annotated[Optional[Path], typer.Option(
            "--overlay", help="Folder for one PNG per image with the top grasps drawn.")] = None,
        overlay_top: Annotated[int, typer.Option("--overlay-top", help="Grasps drawn per image.")] = 5,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import rank_grasps as stage

        sets: list[str] = []
        if gripper is not None:
            sets.append(f"gripper={gripper}")
        if families is not None:
            sets.append("families=[" + ",".join(f.strip() for f in families.split(",") if f.strip()) + "]")
        if strategy is not None:
            sets.append(f"strategy={strategy}")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return
        with console.progress("rank-grasps") as bar:
            doc = stage.run(dataset, poses, out, p, seed=opts.seed, predictions=predictions, bin_file=bin_file,
                            handeye=handeye, robot_poses=robot_poses, overlay_dir=overlay, overlay_top=overlay_top,
                            progress=bar)
        for w in doc.get("warnings", []):
            console.info(f"warning: {w}")
        ranked = sum(len(im["grasps"]) for im in doc["images"])
        reasons = Counter(r["reason"] for im in doc["images"] for r in im["rejected"])
        why = ", ".join(f"{k} {v}" for k, v in reasons.most_common(5))
        empty = sum(not im["grasps"] for im in doc["images"])
        console.info(f"{len(doc['images'])} images, {ranked} feasible grasps"
                     + (f", {empty} images without one" if empty else "")
                     + (f" (rejected: {why})" if why else "") + f"; wrote {out}")
