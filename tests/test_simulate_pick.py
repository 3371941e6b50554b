"""simulate-pick: single parts picked with each gripper under the paper 002 success rule, an
unreachable bin, the intrusion stop, determinism, bad input and the CLI."""

from __future__ import annotations

import json
import subprocess
import tempfile
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import sim_report
from binpick_cli.sim.stats import FAILURES, attempt_row, summarize
from binpick_cli.stages import simulate_pick as stage


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True, timeout=600)

DATA = Path(__file__).resolve().parents[1] / "data"
FAST = ["image_width_px=320", "image_height_px=240", "episodes=1"]


# a quarter of the default workspace camera's pixels (a quarter of the points: min_points 200): speed
INTRUSION = ("grasp_gripper=suction_30mm", "parts_per_bin=[1,1]", "monitor_enabled=true", "monitor_width_px=160",
             "monitor_height_px=120", "intruder=true")


def params(*sets: str):
    return params_mod.resolve(stage.Params, None, [*FAST, *sets])


def simulate(*sets: str, seed: int = 0, model=None):
    p = params(*sets)
    return stage.compute(stage.load(p, model), seed)


@pytest.mark.parametrize("gripper", ["suction_30mm", "robotiq_2f85"])
def test_single_part_is_picked(gripper):
    # seed 1 drops the part flat (seed 0 leaves it on its edge: no suction seal, a pose_rejected bin)
    attempts, episodes = simulate(f"grasp_gripper={gripper}", "parts_per_bin=[1,1]", seed=1)
    (ep,) = episodes
    assert ep["parts_initial"] == 1 and ep["cleared"] and ep["end"] == "empty"
    first = attempts[0]
    assert first["success"] and first["failure"] is None and first["first_attempt"]
    assert first["lift_m"] >= 0.05 and first["hold_s"] >= 2.0 - 1e-9
    assert first["object_name"] == "usb_pack" and first["family"] in ("instance", "surface", "valley")
    t = first["timing_s"]
    assert t["perception"] > 0 and t["planning"] > 0 and t["execution"] > 0


def test_a_part_dropped_during_the_hold_is_a_failure(monkeypatch):
    """The success rule checks the hold, not only the lift: the jaws open 1 s into the 2 s hold."""
    real_step = stage.Episode.step

    def step(self, seconds, during=None):
        if self.robot.holding() is not None and seconds == self.world.dt:
            self._hold_t = getattr(self, "_hold_t", 0.0) + seconds
            if abs(self._hold_t - 1.0) < seconds / 2:
                self.robot.open_gripper()
        return real_step(self, seconds, during)

    monkeypatch.setattr(stage.Episode, "step", step)
    attempts, _ = simulate("grasp_gripper=robotiq_2f85", "parts_per_bin=[1,1]", "max_attempts=1", seed=1)
    (a,) = attempts
    assert not a["success"] and a["failure"] == "slip_during_lift"
    assert a["lift_m"] >= 0.05  # it was lifted: only the hold failed
    assert 0.9 <= a["hold_s"] <= 1.1


def test_push_topples_a_part_on_its_edge():
    """Seed 0 leaves the part on its edge: no pose, no seal; the tool pushes it over and the next
    capture picks it."""
    attempts, episodes = simulate("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]", seed=0)
    first, second = attempts[:2]
    assert first["failure"] == "pose_rejected" and first["recovery"]["done"]
    assert second["success"] and episodes[0]["cleared"]


def test_a_part_flat_in_a_corner_is_dragged_out_and_picked():
    """A soap lying flat in the (+x, +y) corner leaves no room for a finger at its +x end or its
    +y side: no candidate. The jaws, closed, press on its top and drag it diagonally out of the
    corner; the next capture picks it. Without the drag (drag_wall_gap_m 0) the push cannot get
    behind it and the bin is not cleared."""
    rec, attempts = _soaps_placed(["corner"], "max_consecutive_failures=2")
    first = attempts[0]
    assert first["failure"] == "no_candidate" and first["recovery"]["kind"] == "drag" and first["recovery"]["done"]
    assert first["recovery"]["direction"] == pytest.approx([-np.sqrt(0.5), -np.sqrt(0.5)])
    assert attempts[1]["success"] and rec["cleared"]
    rec, attempts = _soaps_placed(["corner"], "max_consecutive_failures=2", "drag_wall_gap_m=0")
    assert all(a["failure"] == "no_candidate" for a in attempts) and not rec["cleared"]
    assert all(a["recovery"]["kind"] == "push" for a in attempts)


def test_a_stuck_part_is_singulated_while_another_can_be_picked():
    """A soap in the corner and one in the middle: the first capture could pick the middle one,
    and would then be left with the stuck one (no candidate). With one part graspable (at most
    singulate_max_graspable, 1) the jaws first drag the stuck one out, and both are picked at the
    first attempt; without (0), the corner soap costs a no_candidate first."""
    rec, attempts = _soaps_placed(["corner", "middle"])
    first = attempts[0]
    assert first["singulation"]["kind"] == "drag" and first["singulation"]["done"] and "recovery" not in first
    assert [a["success"] for a in attempts] == [True, True] and rec["cleared"]
    assert attempt_row(first)["recovery"] == "singulate"
    # the drag is the robot's time; the settle after it is not
    assert first["timing_s"]["execution"] > attempts[1]["timing_s"]["execution"]
    rec, attempts = _soaps_placed(["corner", "middle"], "singulate_max_graspable=0")
    assert attempts[0]["success"] and attempts[1]["failure"] == "no_candidate" and attempts[1]["first_attempt"]


def _soaps_placed(where: list[str], *sets: str):
    """One episode with a soap at each of `where`: "corner" flat 1 mm from the +x and the +y wall,
    its long side along x; "middle" flat left of the bin's centre. Returns (episode record, attempts)."""
    import pybullet as pb

    p = params("grasp_gripper=robotiq_2f140", "objects=[soap]", f"parts_per_bin=[{len(where)},{len(where)}]",
               "pose_method=pnp", *sets)
    ep = stage.Episode(stage.load(p), 0, 1, Path(tempfile.mkdtemp()))
    try:
        size = np.ptp(ep.models["soap"].vertices_m, axis=0)  # 94 x 58 x 32 mm, centred on its frame
        z = ep.world.bin_floor_z + size[2] / 2 + 0.002
        spots = {"corner": [p.bin_size_m[0] / 2 - size[0] / 2 - 0.001, p.bin_size_m[1] / 2 - size[1] / 2 - 0.001, z],
                 "middle": [-0.05, -0.03, z]}
        for body, w in zip(ep.world.bodies, where):
            pb.resetBasePositionAndOrientation(body.body_id, spots[w], [0.0, 0.0, 0.0, 1.0],
                                               physicsClientId=ep.world.client)
        ep.step(1.0)
        return ep.run(), ep.attempts
    finally:
        ep.close()


def test_parts_look_as_render_dataset_draws_them():
    """The camera sees a part's texture (usb_pack) or its colour (soap), as render-dataset's photoreal
    style draws them: a network in the loop sees the parts it was trained on."""
    looks = {}
    for obj in ("usb_pack", "soap"):
        p = params(f"objects=[{obj}]", "parts_per_bin=[1,1]", "grasp_gripper=suction_30mm")
        ep = stage.Episode(stage.load(p), 0, 1, Path(tempfile.mkdtemp()))
        try:
            cap, _ = ep.capture()
        finally:
            ep.close()
        inside = cap.frame.inst_mask > 0
        assert inside.sum() > 200
        looks[obj] = cap.rgb[inside].astype(np.float64)
    # the pack's printed faces: blue and white regions (a flat colour would have one); the soap's
    # colour keeps its hue under the lights: red > green > blue
    usb = looks["usb_pack"]
    assert usb.std(0).max() > 30
    r, g, b = looks["soap"].mean(0)
    assert r > g > b and r - b > 40


def test_eye_in_hand_with_active_perception():
    p = params("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]", "camera_mode=eye_in_hand",
               "active_perception=true")
    ep = stage.Episode(stage.load(p), 0, 1, Path(tempfile.mkdtemp()))
    try:
        rec = ep.run()
    finally:
        ep.close()
    assert rec["cleared"] and ep.attempts[0]["success"]
    assert ep.image_id == 2  # the overview from above the bin, then the close look at the chosen part


def test_network_in_the_loop():
    attempts, episodes = simulate("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]", "perception=model",
                                  seed=1, model=DATA / "models" / "usb_pack.pt")
    assert attempts[0]["success"] and episodes[0]["cleared"]


def test_handeye_error_moves_the_grasp():
    """The planner's camera pose 3 cm off: the cup comes down beside the part (the same bin is
    picked at the first attempt with the true pose, test_single_part_is_picked)."""
    attempts, _ = simulate("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]", "handeye_error_m=0.03",
                           "max_attempts=1", seed=1)
    assert not attempts[0]["success"] and attempts[0]["failure"] in ("missed_grasp", "collision_before_contact")


def _handeye(tmp_path, setup: str, T: np.ndarray) -> Path:
    key = "T_base_from_cam" if setup == "eye_to_hand" else "T_flange_from_cam"
    path = tmp_path / f"{setup}.json"
    path.write_text(json.dumps({"schema": "binpick.handeye", "schema_version": 1, "setup": setup, key: T.tolist()}))
    return path


def test_handeye_file_is_what_the_planner_believes(tmp_path):
    """The true eye-to-hand transform in a handeye.json: picked as with the truth; the same file
    6 cm off: missed; a calibration of the other setup: bad input."""
    p = params("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]", "max_attempts=1")
    true = np.linalg.inv(stage.T_world_from_base(p)) @ stage._look_down(np.array([0.0, 0.0, 0.71]),
                                                                        np.array([0.0, 0.0, 0.01]))
    attempts, _ = stage.compute(stage.load(p, handeye=_handeye(tmp_path, "eye_to_hand", true)), 1)
    assert attempts[0]["success"]
    off = true.copy()
    off[:3, 3] += [0.06, 0.0, 0.0]
    attempts, _ = stage.compute(stage.load(p, handeye=_handeye(tmp_path, "eye_to_hand", off)), 1)
    assert not attempts[0]["success"]
    with pytest.raises(InputError) as exc:
        stage.load(p, handeye=_handeye(tmp_path, "eye_in_hand", np.eye(4)))
    assert exc.value.field == "setup"


def test_without_recovery_an_edge_part_ends_the_episode():
    attempts, episodes = simulate("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]", "recovery_push=false",
                                  "max_consecutive_failures=2", seed=0)
    assert [a["failure"] for a in attempts] == ["pose_rejected", "pose_rejected"]
    assert "recovery" not in attempts[0] and episodes[0]["end"] == "failure_limit"


def test_gripper_time_is_on_the_clock():
    """Closing the jaws steps the physics, and the episode's clock (execution times, picks per
    simulated hour) counts those steps: closing from fully open takes 85 mm / 0.1 m/s."""
    p = params("grasp_gripper=robotiq_2f85", "parts_per_bin=[1,1]")
    ep = stage.Episode(stage.load(p), 0, 1, Path(tempfile.mkdtemp()))
    try:
        t0 = ep.clock.t
        ep.robot.close_gripper()
        assert ep.clock.t - t0 >= 0.085 / ep.p.robot_gripper_close_speed_m_s - 0.01
    finally:
        ep.close()


def test_another_arm_from_pybullet_data():
    """The KUKA iiwa of pybullet_data with the tool on its last link picks the single part too."""
    attempts, episodes = simulate("grasp_gripper=suction_30mm_long", "parts_per_bin=[1,1]",
                                  "robot_urdf=kuka_iiwa/model.urdf", "robot_flange_link=lbr_iiwa_link_7",
                                  "robot_home_q=[0,0.5,0,-1.2,0,1.2,0]", seed=1)
    assert attempts[0]["success"] and episodes[0]["cleared"]


def test_unreachable_bin():
    attempts, episodes = simulate("grasp_gripper=suction_30mm", "parts_per_bin=[1,1]", "robot_base_xyz_m=[0,-1.6,0]",
                                  "max_consecutive_failures=2", seed=1)
    assert [a["failure"] for a in attempts] == ["unreachable", "unreachable"]
    assert episodes[0]["end"] == "failure_limit" and not episodes[0]["cleared"]


def test_intruder_stops_the_arm_without_contact():
    attempts, episodes = simulate(*INTRUSION, "monitor_min_points=200", seed=1)
    stops = [s for a in attempts for s in a["stops"]]
    assert stops, "the intruder should have stopped the arm"
    assert all(0 <= s["latency_s"] < 0.5 and s["min_distance_m"] > 0 for s in stops)
    (ep,) = episodes
    assert ep["intrusions"] and ep["min_intruder_distance_m"] > 0
    assert attempts[-1]["success"]  # the arm went on once the space was clear
    rep = summarize(attempts, episodes)
    assert rep["intrusion"]["stops"] == len(stops) and not rep["intrusion"]["contact"]


def test_without_the_stop_the_intruder_hits_the_arm():
    """The same scenario with a monitor that never fires: the block meets the arm on its way to the
    place point (so the test above shows the stop, not a harmless intruder)."""
    attempts, episodes = simulate(*INTRUSION, "monitor_min_points=100000000", seed=1)
    assert not [s for a in attempts for s in a["stops"]]
    assert episodes[0]["min_intruder_distance_m"] <= 0
    assert summarize(attempts, episodes)["intrusion"]["contact"]


def _comparable(attempts):
    return [{k: v for k, v in a.items() if k not in ("timing_s", "capture_s")} | {"execution": a["timing_s"]["execution"]}
            for a in attempts]


def test_same_seed_same_attempts():
    a1, e1 = simulate("grasp_gripper=suction_30mm", "parts_per_bin=[3,3]", seed=4)
    a2, e2 = simulate("grasp_gripper=suction_30mm", "parts_per_bin=[3,3]", seed=4)
    assert _comparable(a1) == _comparable(a2)
    assert [e["sim_time_s"] for e in e1] == [e["sim_time_s"] for e in e2]


# -- bad input ------------------------------------------------------------------------------------------
def test_unknown_robot_urdf(tmp_path):
    with pytest.raises(InputError, match="robot_urdf"):
        stage.load(params(f"robot_urdf={tmp_path / 'nope.urdf'}"))


def test_gripper_that_does_not_fit(tmp_path):
    doc = yaml.safe_load((DATA / "grippers" / "robotiq_2f85.yaml").read_text())
    doc["name"] = "long_fingers"
    doc["finger"]["length"] = 1000
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError) as exc:
        stage.load(params(f"grasp_gripper={path}"))
    assert "gripper" in str(exc.value) and str(path) in str(exc.value)


def test_model_for_another_object_set():
    model = DATA / "models" / "usb_pack.pt"
    with pytest.raises(InputError) as exc:
        stage.load(params("objects=[soap]", "perception=model"), model)
    assert exc.value.field == "categories" and "not in the model" in str(exc.value)
    # a superset of the model's classes is another object set too: the network would never see the soap
    with pytest.raises(InputError, match="soap"):
        stage.load(params("objects=[usb_pack,soap]", "perception=model", "parts_per_bin=[2,2]"), model)


def test_params_checked():
    with pytest.raises(InputError, match="active_perception"):
        params("active_perception=true")
    with pytest.raises(InputError, match="parts_per_bin"):
        params("parts_per_bin=[3,1]")


# -- CLI ------------------------------------------------------------------------------------------------
def test_cli_help():
    r = run_cli(["simulate-pick", "--help"])
    assert r.returncode == 0 and "REPORT_DIR" in r.stdout


def test_cli_writes_the_report(tmp_path):
    out = tmp_path / "sim"
    r = run_cli(["simulate-pick", "-o", str(out), "--gripper", "suction_30mm", "--episodes", "1",
                 "--set", "parts_per_bin=[2,2]", "--set", "image_width_px=320", "--set", "image_height_px=240", "-q"])
    assert r.returncode == 0, r.stderr
    rep = sim_report.load(out / "report.json")
    assert rep["counts"]["episodes"] == 1 and rep["attempts"] >= 1
    assert set(rep["failures"]) == set(FAILURES)
    lines = (out / "attempts.csv").read_text().splitlines()
    assert len(lines) == rep["attempts"] + 1
    for png in ("cycle_time_hist.png", "success_by_clutter.png", "success_by_object.png"):
        assert (out / png).stat().st_size > 1000
    meta = json.loads((out / "meta.json").read_text())
    assert meta["params"]["grasp_gripper"] == "suction_30mm"


def test_cli_bad_input_exit_2_and_nothing_written(tmp_path):
    out = tmp_path / "sim"
    r = run_cli(["simulate-pick", "-o", str(out), "--set", "robot_urdf=missing.urdf"])
    assert r.returncode == 2 and "robot_urdf" in r.stderr
    assert not out.exists()
    r = run_cli(["simulate-pick", "-o", str(out), "--model", str(tmp_path / "none.pt")])
    assert r.returncode == 2 and "none.pt" in r.stderr
    assert not out.exists()


def test_no_candidate_detail_counts_rank_grasps_reasons():
    """A capture without a feasible grasp says why: rank-grasps' reasons, counted, most frequent first."""
    from binpick_cli.stages.simulate_pick import _rejections

    rej = ([{"reason": "fingers_blocked", "detail": {"with": "bin_wall"}}] * 3
           + [{"reason": "collision", "detail": {"with": "bin_wall"}}] * 2
           + [{"reason": "collision", "detail": {"with": "instance 4"}}, {"reason": "too_wide", "detail": {}}])
    assert _rejections({"rejected": rej}) == ["fingers_blocked x3", "collision (bin_wall) x2", "collision (part) x1",
                                              "too_wide x1"]
    assert _rejections({"rejected": []}) == ["no candidates"]
