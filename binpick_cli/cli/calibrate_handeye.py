"""`binpick calibrate-handeye`: thin wrapper over binpick_cli.stages.calibrate_handeye."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console
from binpick_cli.errors import InputError

HELP = """Camera intrinsics and the hand-eye transform, with an accuracy report.

--setup eye-in-hand (camera on the flange: T_flange_from_cam) or eye-to-hand
(fixed camera: T_base_from_cam). All five OpenCV AX=XB methods (tsai, park,
horaud, andreff, daniilidis) and the robot-world AX=ZB methods (shah, li)
side by side, then a joint maximum-likelihood refinement of the hand-eye
transform, the board pose and a correction of every robot pose: board-corner
reprojection errors of all images (robust loss) plus a prior on the robot
corrections (--set refine_robot_rot_sigma_deg / refine_robot_trans_sigma_m;
0 keeps the robot poses exact). The focal lengths of intrinsics calibrated
from the same images (no --intrinsics) are refined with it when the motions
raise no warning (--set refine_intrinsics=auto|on|off). Report: AX vs XB
residuals, chain consistency, reprojection RMS, k-fold hold-out, warnings.

SAMPLES: a folder of images + robot_poses.json (binpick.robot_poses,
T_base_from_flange per image), a pose-pairs JSON (binpick.pose_pairs, or
MoveIt's pose_samples.json), or the Tabb layout (images/, robot_cali.txt,
calibration_object.txt); recognised automatically or with --format.
--intrinsics-only calibrates the camera alone from a folder of images
(binpick.intrinsics).

Examples:

  binpick calibrate-handeye samples/ -o handeye.json --setup eye-in-hand --board-size 9x6 --square-m 0.025

  binpick calibrate-handeye pose_samples.json -o handeye.json --setup eye-to-hand

  binpick calibrate-handeye images/ -o intrinsics.json --intrinsics-only --board-size 9x6 --square-m 0.025
"""


def _size(text: str) -> str:
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", text)
    if not m:
        raise InputError(f"expected COLSxROWS such as 9x6, got {text!r}", field="--board-size")
    return f"[{m.group(1)}, {m.group(2)}]"


def register(app: typer.Typer) -> None:
    @app.command("calibrate-handeye", help=HELP)
    @common.stage_options
    def calibrate_handeye(
        samples: Annotated[Path, typer.Argument(metavar="SAMPLES", help="Samples folder or pose-pairs JSON.")],
        out: common.Out,
        setup: Annotated[Optional[str], typer.Option("--setup", help="eye-in-hand or eye-to-hand (param setup).")] = None,
        board: Annotated[Optional[str], typer.Option("--board", help="chessboard or charuco (param board).")] = None,
        board_size: Annotated[Optional[str], typer.Option(
            "--board-size", help="Chessboard inner corners / ChArUco squares, COLSxROWS (e.g. 9x6).")] = None,
        square_m: Annotated[Optional[float], typer.Option("--square-m", help="Square side in metres.")] = None,
        board_file: Annotated[Optional[Path], typer.Option(
            "--board-file", help="Board YAML {kind, cols, rows, square_m[, marker_m, dictionary]}.")] = None,
        intrinsics_only: Annotated[bool, typer.Option("--intrinsics-only", help="Calibrate the camera alone.")] = False,
        fmt: Annotated[Optional[str], typer.Option(
            "--format", help="auto, binpick, tabb, moveit or pairs (param format).")] = None,
        intrinsics: Annotated[Optional[Path], typer.Option(
            "--intrinsics", help="Known K and dist: handeye.json, binpick.intrinsics/camera, or an OpenCV YAML.")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import calibrate_handeye as stage

        sets: list[str] = []
        if setup is not None:
            sets.append(f"setup={setup.replace('-', '_')}")
        if board is not None:
            sets.append(f"board={board}")
        if board_size is not None:
            sets.append(f"board_size={_size(board_size)}")
        if square_m is not None:
            sets.append(f"square_m={square_m!r}")
        if fmt is not None:
            sets.append(f"format={fmt}")
        if intrinsics_only:
            sets.append("intrinsics_only=true")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return
        with console.progress("detect board") as det, console.progress("hand-eye methods") as solve:
            doc = stage.run(samples, out, p, seed=opts.seed, board_file=board_file, intrinsics=intrinsics,
                            progress=lambda phase, d, t: (det if phase == "detect" else solve)(d, t))
        if p.intrinsics_only:
            console.info(f"intrinsics: fx {doc['K'][0][0]:.2f} fy {doc['K'][1][1]:.2f} cx {doc['K'][0][2]:.2f} "
                         f"cy {doc['K'][1][2]:.2f}, RMS {doc.get('rms_px', float('nan')):.3f} px, "
                         f"rejected {len(doc.get('rejected', []))}; wrote {out}")
            return
        res = doc["residuals"]
        rms = doc.get("reprojection_rms_px")
        console.info(f"{doc['num_poses']} poses, solution {doc['solution_method']}: pair residual median "
                     f"{res['rotation_deg']['median']:.3f} deg / {1000 * res['translation_m']['median']:.2f} mm"
                     + (f", reprojection RMS {rms:.3f} px" if rms is not None else "") + f"; wrote {out}")
        for w in doc["warnings"]:
            console.info(f"[yellow]warning:[/yellow] {w}")
