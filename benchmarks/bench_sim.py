"""Benchmark of simulate-pick (issue 8): seeded bins emptied by the Franka Panda with binpick's own
perception, poses and grasps, and the simulation's speed. Writes benchmarks/results/sim.json.

Runs (each the stage's compute() with its default Params but for the settings named):
- suction_oracle: oracle perception, suction_30mm_long (the 30 mm cup on a 250 mm extension: on
  the standard 100 mm tube of suction_30mm the Panda's wrist meets the walls of the 150 mm deep bin
  for parts near them), 10 usb_pack per bin, 20 seeded bins.
  Goals: first-attempt success >= 0.95, every bin cleared, <= 1.2 attempts per part picked.
- jaw_cuboids: oracle perception, robotiq_2f140 (the tissue box is 100 mm wide lying flat, over
  the 2F-85's 85 mm stroke), the three cuboids (soap, tissue, calcium_tablet) mixed, 10 per bin,
  pose_method pnp (their DOPE cuboid keypoints), 20 seeded bins. Goal: first-attempt success >= 0.90.
- suction_model: the shipped data/models/usb_pack.pt in the loop (perception model), suction, the
  usb_pack bins of the first run (same seeds). Goal: first-attempt success >= 0.90.
- context runs without a goal (--context-bins, 5): suction_short_tube_oracle (suction_30mm) and
  jaw_2f85_cuboids (robotiq_2f85), the grippers the goals' runs replace.
Every figure comes with its bootstrap 95 % interval (sim/stats.py) and the failure breakdown.

Speed: simulated seconds per wall second in DIRECT mode (goal >= 5), measured two ways: physics
alone (a bin of 10 usb_packs and the arm moving between two joint configurations, stepped for 20
simulated seconds) and whole episodes (the simulated time of suction_oracle's episodes over their
wall time, perception and planning included).

Usage: .venv/bin/python benchmarks/bench_sim.py [--bins 20] [--cuboid-bins 20] [--model-bins 20]
       [--skip-model] [--only RUN]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from binpick_cli import params as params_mod  # noqa: E402
from binpick_cli.sim import stats  # noqa: E402
from binpick_cli.stages import simulate_pick  # noqa: E402

SEED = 801
MODEL = HERE.parent / "data" / "models" / "usb_pack.pt"
GOALS = {"suction_oracle": {"success_rate_first_attempt": 0.95, "attempts_per_part": 1.2, "all_cleared": True},
         "jaw_cuboids": {"success_rate_first_attempt": 0.90},
         "suction_model": {"success_rate_first_attempt": 0.90},
         "speed": {"sim_s_per_wall_s": 5.0}}


def run_config(name: str, sets: list[str], model: Path | None = None) -> dict:
    p = params_mod.resolve(simulate_pick.Params, None, sets)
    setup = simulate_pick.load(p, model)
    t0 = time.perf_counter()

    def show(a: dict) -> None:
        what = "ok" if a["success"] else a["failure"]
        print(f"  [{name}] bin {a['episode']:2d} attempt {a['attempt']:2d} {what:24s} "
              f"({a['parts_in_bin']} in bin)", flush=True)

    attempts, episodes = simulate_pick.compute(setup, SEED, on_attempt=show)
    wall = time.perf_counter() - t0
    budgets = {"perception_to_plan_s": p.budget_perception_to_plan_s, "pick_s": p.budget_pick_s}
    rep = stats.summarize(attempts, episodes, budgets, seed=SEED)
    rep["wall_s"] = wall
    rep["settings"] = sets
    rep["episode_records"] = episodes
    return rep


def physics_speed(seconds: float = 20.0) -> dict:
    """Simulated seconds per wall second of the physics alone: a full bin and the arm moving."""
    import tempfile

    p = params_mod.resolve(simulate_pick.Params, None, ["grasp_gripper=suction_30mm"])
    setup = simulate_pick.load(p)
    with tempfile.TemporaryDirectory() as tmp:
        ep = simulate_pick.Episode(setup, 0, SEED, Path(tmp))
        try:
            robot = ep.robot
            home = np.asarray(simulate_pick.group(p, "robot_").home_q)
            other = home + np.array([0.6, 0.3, 0.0, 0.3, 0.0, -0.3, 0.0])
            steps = int(seconds / ep.world.dt)
            pb, cid = ep.world.p, ep.world.client
            t0 = time.perf_counter()
            for k in range(steps):
                q = home if (k // int(2.0 / ep.world.dt)) % 2 == 0 else other
                pb.setJointMotorControlArray(robot.body_id, robot.arm_joints, pb.POSITION_CONTROL,
                                             targetPositions=q.tolist(), physicsClientId=cid)
                pb.stepSimulation(physicsClientId=cid)
            wall = time.perf_counter() - t0
        finally:
            ep.close()
    return {"sim_s": seconds, "wall_s": wall, "sim_s_per_wall_s": seconds / wall, "parts": 10}


def brief(rep: dict) -> dict:
    keys = ("attempts", "success_rate_first_attempt", "ci95_first_attempt", "success_rate", "ci95",
            "attempts_per_part", "picks_per_sim_hour", "failures", "budget_violations", "counts", "wall_s")
    out = {k: rep.get(k) for k in keys}
    out["timing_s"] = rep["timing_s"]
    out["by_object"] = rep.get("by_object")
    out["by_clutter"] = rep.get("by_clutter")
    out["bins_cleared"] = sum(e["cleared"] for e in rep["episode_records"])
    out["bins"] = len(rep["episode_records"])
    out["episode_sim_s"] = sum(e["sim_time_s"] for e in rep["episode_records"])
    out["episode_wall_s"] = sum(e["wall_time_s"] for e in rep["episode_records"])
    out["settings"] = rep["settings"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bins", type=int, default=20)
    ap.add_argument("--cuboid-bins", type=int, default=20)
    ap.add_argument("--model-bins", type=int, default=20)
    ap.add_argument("--context-bins", type=int, default=5)
    ap.add_argument("--skip-model", action="store_true")
    ap.add_argument("--only", default="")
    a = ap.parse_args()
    res: dict = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                             "loadavg_start": os.getloadavg()}, "seed": SEED, "goals": GOALS, "runs": {}}
    configs = {
        "suction_oracle": (["grasp_gripper=suction_30mm_long", f"episodes={a.bins}", "objects=[usb_pack]",
                            "parts_per_bin=[10,10]"], None),
        "jaw_cuboids": (["grasp_gripper=robotiq_2f140", f"episodes={a.cuboid_bins}",
                         "objects=[soap,tissue,calcium_tablet]", "parts_per_bin=[10,10]", "pose_method=pnp"], None),
        "suction_model": (["grasp_gripper=suction_30mm_long", f"episodes={a.model_bins}", "objects=[usb_pack]",
                           "parts_per_bin=[10,10]", "perception=model"], MODEL),
        # context, no goal: the same cup on its standard 100 mm tube, and the narrower 2F-85 on the cuboids
        "suction_short_tube_oracle": (["grasp_gripper=suction_30mm", f"episodes={a.context_bins}",
                                       "objects=[usb_pack]", "parts_per_bin=[10,10]"], None),
        "jaw_2f85_cuboids": (["grasp_gripper=robotiq_2f85", f"episodes={a.context_bins}",
                              "objects=[soap,tissue,calcium_tablet]", "parts_per_bin=[10,10]", "pose_method=pnp"], None),
    }
    for name, (sets, model) in configs.items():
        if (a.only and name != a.only) or (name == "suction_model" and a.skip_model):
            continue
        print(f"== {name}", flush=True)
        rep = run_config(name, sets, model)
        res["runs"][name] = brief(rep)
        r = res["runs"][name]
        print(f"{name}: first attempt {r['success_rate_first_attempt']} {r['ci95_first_attempt']}, overall "
              f"{r['success_rate']} {r['ci95']}, attempts/part {r['attempts_per_part']}, bins cleared "
              f"{r['bins_cleared']}/{r['bins']}, failures {{{', '.join(f'{k}: {v}' for k, v in r['failures'].items() if v)}}}",
              flush=True)
    if not a.only or a.only == "speed":
        res["speed"] = physics_speed()
        runs = res["runs"]
        if "suction_oracle" in runs:
            r = runs["suction_oracle"]
            res["speed"]["episodes_sim_s_per_wall_s"] = r["episode_sim_s"] / r["episode_wall_s"]
        print(f"speed: physics {res['speed']['sim_s_per_wall_s']:.1f} sim s / wall s"
              + (f", whole episodes {res['speed'].get('episodes_sim_s_per_wall_s', 0):.2f}" if "episodes_sim_s_per_wall_s" in res["speed"] else ""))
    verdict = {}
    for name, goal in GOALS.items():
        if name == "speed":
            if "speed" in res:
                verdict[name] = res["speed"]["sim_s_per_wall_s"] >= goal["sim_s_per_wall_s"]
            continue
        r = res["runs"].get(name)
        if r is None:
            continue
        ok = (r["success_rate_first_attempt"] or 0) >= goal["success_rate_first_attempt"]
        if "attempts_per_part" in goal:
            ok &= r["attempts_per_part"] is not None and r["attempts_per_part"] <= goal["attempts_per_part"]
        if goal.get("all_cleared"):
            ok &= r["bins_cleared"] == r["bins"]
        verdict[name] = bool(ok)
    res["goals_met"] = verdict
    res["machine"]["loadavg_end"] = os.getloadavg()
    out = HERE / "results" / "sim.json"
    if a.only and out.is_file():
        old = json.loads(out.read_text())
        old.setdefault("runs", {}).update(res["runs"])
        for k in ("speed",):
            if k in res:
                old[k] = res[k]
        old.setdefault("goals_met", {}).update(verdict)
        old["machine"] = res["machine"]
        res = old
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=float) + "\n")
    print("goals met:", verdict)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
