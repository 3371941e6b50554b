"""`binpick simulate-pick`: thin wrapper over binpick_cli.stages.simulate_pick."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from binpick_cli.cli import common, console

HELP = """Closed-loop picking in pybullet: a robot arm empties simulated bins with
binpick's own perception, estimate-pose and rank-grasps, and REPORT_DIR says
how often it succeeds, why it fails and how long each step takes (paper 002
§4.3-4.4).

Each episode drops --set parts_per_bin=\\[min,max] parts of --set
objects=\\[...] (render-dataset's scene generator) into a bin in front of the
Franka Panda of pybullet_data (--set robot_urdf=... for another arm)
carrying --gripper (a rank-grasps gripper: robotiq_2f85, robotiq_2f140,
franka_hand, suction_30mm, suction_30mm_long or a YAML; in the default 150
mm deep bin the Panda's wrist meets the walls behind short tools like
suction_30mm's 100 mm tube: suction_30mm_long). Per attempt: capture from a
camera above the bin (or on the wrist: --set camera_mode=eye_in_hand),
perception (oracle: the renderer's masks and keypoints; --model: the
network), estimate-pose, rank-grasps, IK and a collision-checked path to the
pre-grasp, a straight approach, grip, lift, hold, transport and release.
Success: the part rose >= 5 cm, was still held after 2 s and reached the
place point. With nothing to pick the tool pushes the highest part over;
a parallel jaw instead drags a part off the wall it lies against, and drags
such a part off first when at most --set singulate_max_graspable=1 part is
still pickable. The planner's camera pose comes from --handeye (then
handeye_error_* are not used) or is the true one off by --set
handeye_error_deg=... / handeye_error_m=.... --device runs the network
(--model) on cpu, cuda or auto.

REPORT_DIR gets report.json (success rates with bootstrap 95 % intervals,
failures by category, timing percentiles, budget violations, picks per
simulated hour), attempts.csv, three plots and meta.json. Parameters of the
sub-stages carry prefixes: robot_, monitor_ (workspace-intrusion stop),
pose_ (estimate-pose), grasp_ (rank-grasps), infer_; see --print-params.

Examples:

  binpick simulate-pick -o sim_report --episodes 5 --gripper suction_30mm_long

  binpick simulate-pick -o sim_report --model data/models/usb_pack.pt --gripper suction_30mm_long

  binpick simulate-pick -o sim_report --gripper robotiq_2f140 --set objects=\\[soap,tissue,calcium_tablet] --set pose_method=pnp

  binpick simulate-pick -o sim_report --episodes 1 --set monitor_enabled=true --set intruder=true
"""


def register(app: typer.Typer) -> None:
    @app.command("simulate-pick", help=HELP)
    @common.stage_options
    def simulate_pick(
        out: common.Out,
        model: Annotated[Optional[Path], typer.Option(
            "--model", help="Network checkpoint (.pt) or .onnx for perception (sets perception=model).")] = None,
        episodes: Annotated[Optional[int], typer.Option("--episodes", help="Bins to simulate (param episodes).")] = None,
        gripper: Annotated[Optional[str], typer.Option(
            "--gripper", help="Built-in gripper name or binpick.gripper YAML (param grasp_gripper).")] = None,
        handeye: Annotated[Optional[Path], typer.Option(
            "--handeye", help="handeye.json whose transform the planner believes (else the true one, off by "
                              "handeye_error_deg / handeye_error_m).")] = None,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.stages import simulate_pick as stage

        sets: list[str] = []
        if model is not None:
            sets.append("perception=model")
        if episodes is not None:
            sets.append(f"episodes={episodes}")
        if gripper is not None:
            sets.append(f"grasp_gripper={gripper}")
        p = opts.resolve(stage.Params, sets)
        if p is None:
            return

        def on_attempt(a: dict) -> None:
            what = "picked" if a["success"] else a["failure"]
            console.debug(f"episode {a['episode']} attempt {a['attempt']}: {what} ({a['object_name'] or '-'}, "
                          f"{a['parts_in_bin']} parts in the bin)")

        with console.progress("simulate-pick (episodes)") as bar:
            rep = stage.run(out, p, seed=opts.seed, model=model, handeye=handeye, progress=bar, on_attempt=on_attempt,
                            device=opts.device)
        for w in rep.get("warnings", []):
            console.info(f"warning: {w}")

        def pct(v) -> str:
            return "-" if v is None else f"{100 * v:.1f} %"

        c = rep["counts"]
        fails = ", ".join(f"{k} {v}" for k, v in rep["failures"].items() if v)
        console.info(f"{c['episodes']} episodes, {rep['attempts']} attempts, {c['parts_picked']}/{c['parts_initial']} "
                     f"parts picked, first-attempt success {pct(rep['success_rate_first_attempt'])}, overall "
                     f"{pct(rep['success_rate'])}" + (f" (failures: {fails})" if fails else "") + f"; wrote {out}")
