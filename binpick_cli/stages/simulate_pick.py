"""simulate-pick: closed-loop picking in pybullet with binpick's own perception, poses and grasps.

One episode = one bin: the parts of render-dataset's scene generator (same object models, same
drop and settle, render/scene.py) in front of a robot arm (the Franka Panda of pybullet_data by
default) carrying a tool built from a rank-grasps gripper YAML (sim/robot.py). Each attempt:

  capture (stages/simulate_pick_capture.py: RGB + noisy depth from the true camera pose; the
  planner is given the believed pose, from --handeye or the true one perturbed by
  handeye_error_deg / _m)
  -> perception (oracle: the renderer's masks and keypoints; model: the network, stages.infer)
  -> estimate-pose -> rank-grasps (grasps in the base frame through the believed hand-eye)
  -> planning: the ranked grasps in order (at most max_candidates, max_candidates_per_part on one
     part, none within taboo_radius_m of a grasp that failed since the last pick): IK of the
     pre-grasp (a parallel jaw also turned 180 deg about its approach, a suction cup at four
     turns), the joint-space path to it and the approach's own waypoints checked against the bin
     with the safety margin (rank-grasps' check_safety_margin_m; among the parts only the gripper
     goes, and rank-grasps checked it against the depth: the planner uses no ground truth)
  -> execution: joint move to the pre-grasp, straight-line approach, grip, straight lift by
     lift_height_m, hold_s of holding still, out above the rim, transport to the place point,
     release, back home. Nothing to pick: with recovery_push the tool pushes a part over, or a
     parallel jaw drags a part off the wall it lies against (drag_off_wall); and when at most
     singulate_max_graspable parts can be picked, a jaw first drags such a part off its wall.

Success (paper 002 §4.4): the part rose by >= success_lift_m and was still held after hold_s,
and reached the place point. Failures (paper 002 §4.3) in sim/stats.py FAILURES: no_candidate
(no feasible grasp), pose_rejected (every pose failed or was rejected by the protective check),
unreachable (IK failed for every candidate tried), collision_before_contact (the planned path
meets the bin, or a robot link touched the bin or another part before the grip, or the approach
stalled on something), missed_grasp (the cup found no seal), gripper_saturation (the jaws closed
to their stroke limit: nothing between them), slip_during_lift (lost in the lift or the hold),
drop_during_transport, timeout (a motion did not finish, e.g. a lift stalled by a caught part).

After a failure the next attempt takes a new capture (paper 003's second attempt) or, with
retry: next_candidate, the next feasible candidate of the same capture when the failed attempt
touched nothing. An episode ends when the bin is empty, after max_consecutive_failures failures
in a row, or after max_attempts attempts. Timing per attempt: perception and planning are wall
seconds of binpick's code (the render is the sensor's), execution is simulated seconds of all
the robot did in the attempt but the hold test. With monitor_enabled a workspace camera stops the
arm while something unknown is in the workspace (paper 003 §VI, sim/monitor.py); intruder: true
moves a block in beside the place point.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import AbstractSet, Any, Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import bin as bin_fmt
from binpick_cli.formats import gripper as gripper_fmt
from binpick_cli.formats import handeye as handeye_fmt
from binpick_cli.geometry import rotations, transforms
from binpick_cli.grasp.gripper import ParallelJaw
from binpick_cli.stages import simulate_pick_capture as perception
from binpick_cli.sim.monitor import MonitorParams
from binpick_cli.sim.robot import RobotParams
from binpick_cli.stages import estimate_pose, infer, rank_grasps

STAGE = "simulate-pick"
PERCEPTION = ("oracle", "model")
CAMERA_MODES = ("eye_to_hand", "eye_in_hand")
RETRY = ("recapture", "next_candidate")
R_DOWN = np.diag([1.0, -1.0, -1.0])  # a tool frame whose approach (z) points straight down, x along world x
GROUPS: dict[str, type] = {"robot_": RobotParams, "monitor_": MonitorParams, "pose_": estimate_pose.Params,
                           "grasp_": rank_grasps.Params, "infer_": infer.Params}


@dataclasses.dataclass(frozen=True)
class _StageParams:
    episodes: int = 5
    objects: tuple[str, ...] = ("usb_pack",)  # built-in names or object folders, as render-dataset's
    object_weights: tuple[float, ...] = ()
    parts_per_bin: tuple[int, int] = (10, 10)  # [min, max] parts dropped into each bin
    bin_size_m: tuple[float, float, float] = (0.40, 0.30, 0.15)
    bin_wall_thickness_m: float = 0.01
    part_friction: float = 0.0  # 0: each object model's own
    gripper_max_force_n: float = 0.0  # 0: the gripper YAML's max_force_n (jaw grip / cup hold)
    part_mass_scale: float = 1.0
    physics_hz: float = 240.0
    settle_max_s: float = 3.0
    perception: str = "oracle"  # oracle: the renderer's ground truth; model: the network (--model)
    camera: str = "realsense_d435_640x480"
    image_width_px: int = 0  # 0: the camera preset's
    image_height_px: int = 0
    camera_mode: str = "eye_to_hand"  # eye_to_hand: fixed above the bin; eye_in_hand: on the flange
    camera_height_m: float = 0.70  # the camera above the bin floor at capture (both modes)
    wrist_camera_offset_m: tuple[float, float, float] = (0.0, 0.07, 0.02)  # eye_in_hand: camera in the flange frame
    handeye_error_deg: float = 0.0  # the believed hand-eye transform is off by this rotation ...
    handeye_error_m: float = 0.0  # ... and this translation (random directions, seeded per episode)
    robot_base_xyz_m: tuple[float, float, float] = (0.0, -0.52, 0.0)  # world frame: the bin is centred at the origin
    robot_base_yaw_deg: float = 90.0
    place_xyz_m: tuple[float, float, float] = (0.30, -0.35, 0.30)  # world: the TCP releases the part here
    transport_clearance_m: float = 0.15  # the TCP leaves the bin this far above its rim
    max_candidates: int = 10  # ranked grasps planned per capture before giving up on it
    max_candidates_per_part: int = 3  # ... of them at most this many on one part
    recovery_push: bool = True  # nothing to pick: push the highest part over (push_highest)
    taboo_radius_m: float = 0.02  # candidates this close to a grasp that failed since the last success are skipped
    push_distance_m: float = 0.08
    # recovery with a parallel jaw: a part within drag_wall_gap_m of a wall is dragged off it
    # (drag_off_wall) instead of pushed over; 0: always push
    drag_wall_gap_m: float = 0.02
    drag_press_m: float = 0.003  # the closed fingertips this far below the part's top while dragging
    # parallel jaw: when at most this many parts have a feasible grasp (but some do), first drag
    # off its wall a part that has none: once the others are gone nothing could be picked
    # ("singulate" in attempts.csv); 0 (or drag_wall_gap_m 0): never
    singulate_max_graspable: int = 1
    retry: str = "recapture"
    max_attempts: int = 0  # per episode; 0: 3 x the parts dropped
    max_consecutive_failures: int = 3
    lift_height_m: float = 0.10
    success_lift_m: float = 0.05  # paper 002 §4.4
    hold_s: float = 2.0  # paper 002 §4.4
    attempt_timeout_s: float = 30.0  # simulated seconds of one motion
    post_pick_settle_s: float = 0.5
    active_perception: bool = False  # eye_in_hand: move the camera closer to the chosen part and re-detect
    active_distance_m: float = 0.30  # camera above the chosen grasp (at least the tool's length + the pre-grasp)
    intruder: bool = False  # scenario: a block moves in over the place point (stopped for by monitor_enabled)
    intruder_enter_s: float = 4.0  # simulated seconds after the episode starts
    intruder_leave_s: float = 9.0
    intruder_speed_m_s: float = 1.0
    budget_perception_to_plan_s: float = 0.1  # paper 002 §4.4
    budget_pick_s: float = 1.0

    def _checks(self) -> None:
        if self.episodes < 1:
            raise ValueError("episodes: expected >= 1")
        if not self.objects:
            raise ValueError("objects: expected at least one object name or folder")
        lo, hi = self.parts_per_bin
        if not 1 <= lo <= hi:
            raise ValueError(f"parts_per_bin: expected [min, max] with 1 <= min <= max, got [{lo}, {hi}]")
        if self.perception not in PERCEPTION:
            raise ValueError(f"perception: expected one of {', '.join(PERCEPTION)}, got {self.perception!r}")
        if self.camera_mode not in CAMERA_MODES:
            raise ValueError(f"camera_mode: expected one of {', '.join(CAMERA_MODES)}, got {self.camera_mode!r}")
        if self.retry not in RETRY:
            raise ValueError(f"retry: expected one of {', '.join(RETRY)}, got {self.retry!r}")
        for name in ("camera_height_m", "lift_height_m", "transport_clearance_m", "push_distance_m", "intruder_speed_m_s", "hold_s", "attempt_timeout_s", "active_distance_m",
                     "budget_perception_to_plan_s", "budget_pick_s", "part_mass_scale", "settle_max_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive number")
        if not 0 < self.success_lift_m <= self.lift_height_m:
            raise ValueError("success_lift_m: expected 0 < success_lift_m <= lift_height_m")
        for name in ("handeye_error_deg", "handeye_error_m", "part_friction", "post_pick_settle_s", "max_attempts",
                     "taboo_radius_m", "gripper_max_force_n", "drag_wall_gap_m", "drag_press_m",
                     "singulate_max_graspable"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a non-negative number")
        if self.max_candidates < 1 or self.max_consecutive_failures < 1 or self.max_candidates_per_part < 1:
            raise ValueError("max_candidates: expected max_candidates, max_candidates_per_part and "
                             "max_consecutive_failures >= 1")
        if self.physics_hz < 60:
            raise ValueError("physics_hz: expected >= 60")
        if self.active_perception and self.camera_mode != "eye_in_hand":
            raise ValueError("active_perception: moving the camera closer needs camera_mode eye_in_hand")
        if self.intruder and not self.intruder_leave_s > self.intruder_enter_s >= 0:
            raise ValueError("intruder_enter_s: expected 0 <= intruder_enter_s < intruder_leave_s")


def group(p: Any, prefix: str) -> Any:
    """The component Params of group `prefix` (e.g. "robot_") out of the flat stage Params."""
    return params_mod.group(p, prefix, GROUPS)


Params = params_mod.flatten("Params", __name__, _StageParams, GROUPS,
                            "simulate-pick parameters: the stage's, then robot_, monitor_, and estimate-pose's (pose_), "
                            "rank-grasps' (grasp_) and infer's (infer_) own under their prefixes.")


# -- set-up ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Setup:
    """Everything loaded and checked once per run."""

    scene: Any  # render_dataset.Setup: models, camera, K, size, categories
    rd_params: Any  # render_dataset.Params of the bin, the drop and the sensor
    gripper: Any
    bin: bin_fmt.Bin
    T_world_from_base: np.ndarray
    handeye: dict | None
    net: Any | None
    params: Any


def _render_params(p: Any):
    from binpick_cli.stages import render_dataset

    try:
        return render_dataset.Params(objects=tuple(p.objects), object_weights=tuple(p.object_weights), num_images=1,
                                     min_objects=p.parts_per_bin[0], max_objects=p.parts_per_bin[1],
                                     bin_size_m=tuple(p.bin_size_m), bin_wall_thickness_m=p.bin_wall_thickness_m,
                                     camera=p.camera, image_width_px=p.image_width_px, image_height_px=p.image_height_px,
                                     physics_hz=p.physics_hz, settle_max_s=p.settle_max_s, preview_images=0)
    except ValueError as exc:
        field, _, rest = str(exc).partition(": ")
        raise InputError(rest or str(exc), field={"min_objects": "parts_per_bin", "max_objects": "parts_per_bin"}.get(field, field)) from None


def T_world_from_base(p: Any) -> np.ndarray:
    R = rotations.matrix_from_axis_angle([0.0, 0.0, 1.0], np.deg2rad(p.robot_base_yaw_deg))
    return transforms.make_T(R, p.robot_base_xyz_m)


def load(p: Any, model_path: str | Path | None = None, handeye: str | Path | None = None, device: str = "cpu") -> Setup:
    """Load and check the objects, camera, gripper (and that it fits the robot), the network and
    the hand-eye calibration; bad input raises InputError before any simulation."""
    from binpick_cli.render.scene import BinWorld
    from binpick_cli.sim import robot as robot_mod
    from binpick_cli.stages import render_dataset

    rd = _render_params(p)
    scene = render_dataset.load_setup(rd)
    gp = group(p, "grasp_")
    gripper = gripper_fmt.load(gp.gripper)
    if p.gripper_max_force_n > 0:  # the jaws' grip or the cup's hold, instead of the YAML's figure
        gripper = dataclasses.replace(gripper, max_force_n=p.gripper_max_force_n)
    robot_mod.check_fit(gripper, group(p, "robot_"), gp.gripper)
    bin_ = bin_fmt.Bin(tuple(p.bin_size_m), p.bin_wall_thickness_m, "world", np.eye(4))
    # the robot in an empty cell: an unknown URDF or flange link, or home_q that does not fit, fail here
    with tempfile.TemporaryDirectory(prefix="binpick-sim-check-") as tmp, \
            BinWorld(p.bin_size_m, p.bin_wall_thickness_m, p.physics_hz, Path(tmp) / "meshes") as world:
        robot_mod.Robot(world, gripper, group(p, "robot_"), T_world_from_base(p), Path(tmp))
    net = None
    if p.perception == "model":
        if model_path is None:
            raise InputError("perception model needs the network: pass --model", field="--model")
        net = infer.load_model(model_path, infer.resolve_device(device), group(p, "infer_").input_size)
        bad = perception.categories_match(net.categories, scene.categories)
        if bad:
            raise InputError(f"the model is for another object set than {', '.join(m.name for m in scene.models)}: "
                             f"{', '.join(bad)}", file=model_path, field="categories")
    elif model_path is not None:
        raise InputError("--model is used only with perception model (--set perception=model)", field="--model")
    he = None
    if handeye is not None:
        he = handeye_fmt.load(handeye)
        want = p.camera_mode
        if he["setup"] != want:
            raise InputError(f"expected a {want} calibration (camera_mode {want}), got {he['setup']}", file=handeye,
                             field="setup")
    return Setup(scene, rd, gripper, bin_, T_world_from_base(p), he, net, p)


def _perturbed(T: np.ndarray, deg: float, metres: float, rng: np.random.Generator) -> np.ndarray:
    """T with a rotation of `deg` about a random axis and a shift of `metres` in a random direction
    applied on its target side (the believed calibration of a real cell)."""
    axis = rng.normal(size=3)
    shift = rng.normal(size=3)
    E = transforms.make_T(rotations.matrix_from_axis_angle(axis / np.linalg.norm(axis), np.deg2rad(deg)),
                          metres * shift / np.linalg.norm(shift))
    return E @ T


def _look_down(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_from_cam of a camera at `eye` looking at `target`, image x along world x (the bin's long side
    across the wide side of the image), image top towards world +y (away from the robot)."""
    return transforms.make_T(rotations.look_at_matrix(eye, target, np.array([0.0, 1.0, 0.0])), eye)


# -- one episode ----------------------------------------------------------------------------------------
class _Clock:
    """Simulated seconds since the episode started, advanced once per physics step."""

    def __init__(self, dt: float):
        self.dt = dt
        self.t = 0.0


class Episode:
    """One bin: world, robot, cameras, optional monitor and intruder, and its attempts."""

    def __init__(self, setup: Setup, index: int, seed: int, work_dir: Path):
        from binpick_cli.render.scene import BinWorld
        from binpick_cli.sim.monitor import Intruder, WorkspaceMonitor
        from binpick_cli.sim.robot import Robot

        p = self.p = setup.params
        self.setup, self.index, self.seed = setup, index, seed
        self.rng = np.random.default_rng([seed, index])
        sc = setup.scene
        self.world = BinWorld(p.bin_size_m, p.bin_wall_thickness_m, p.physics_hz, work_dir / "meshes")
        n = int(self.rng.integers(p.parts_per_bin[0], p.parts_per_bin[1] + 1))
        indices = [int(i) for i in self.rng.choice(len(sc.models), size=n, p=sc.weights)]
        self.world.drop(sc.models, indices, self.rng)
        self._dress_parts()
        self.world.settle(p.settle_max_s)
        self.world.remove_escaped()
        self.parts_initial = len(self.world.bodies)
        self.names = {b.body_id: sc.models[b.model_index].name for b in self.world.bodies}
        self.clock = _Clock(self.world.dt)
        self.robot = Robot(self.world, setup.gripper, group(p, "robot_"), setup.T_world_from_base, work_dir)
        self.T_base_from_world = transforms.invert(setup.T_world_from_base)
        # the component parameters, built once (each group() call builds and checks a dataclass)
        self.pose_p, self.grasp_p, self.infer_p = group(p, "pose_"), group(p, "grasp_"), group(p, "infer_")
        self.margin_m = self.grasp_p.check_safety_margin_m
        self.home_q = np.asarray(group(p, "robot_").home_q)
        self.models = {m.name: m for m in sc.models}
        # what the planner checks the arm against: the bin, whose model it knows. The parts it knows only
        # as seen (rank-grasps checked the gripper among them against the depth); their true bodies are
        # the simulator's ground truth, which no real planner has
        self.bin_ids = [b for k, b in self.world.static_ids.items() if k != "floor"]
        self.transport_z = self.world.bin_floor_z + setup.bin.inner_size_m[2] + p.transport_clearance_m
        floor = np.array([0.0, 0.0, self.world.bin_floor_z])
        # the fixed camera (eye_to_hand), and the overview pose the wrist camera goes to (eye_in_hand)
        self.T_world_from_cam_fixed = _look_down(floor + [0.0, 0.0, p.camera_height_m], floor)
        self._he_rng = np.random.default_rng([seed, index, 7])
        self.T_flange_from_cam = transforms.make_T(None, p.wrist_camera_offset_m)
        self.T_flange_from_cam_believed, self.T_base_from_cam_believed = self._believed()
        self.monitor = self.intruder = None
        mp = group(p, "monitor_")
        if not mp.workspace_centre_m:  # the arm's workspace: around its base
            mp = dataclasses.replace(mp, workspace_centre_m=tuple(setup.T_world_from_base[:3, 3]))
        if mp.enabled:
            # known cuboids (paper 003 §VI): the bin's slabs, and its inside up to 10 cm above the rim,
            # where the parts lie (so a hand reaching into the bin itself is not seen, as in the paper)
            cuboids = [(T, half) for _, T, half in bin_fmt.boxes(setup.bin)]
            (lx, ly, lz), t = setup.bin.inner_size_m, setup.bin.wall_thickness_m
            cuboids.append((transforms.translation([0.0, 0.0, t + lz / 2 + 0.05]), np.array([lx / 2, ly / 2, lz / 2 + 0.05])))
            self.monitor = WorkspaceMonitor(self.world, mp, cuboids, robot_body=self.robot.body_id)
        if p.intruder:
            # a forearm reaching in horizontally to just beside the place point, where the arm is bound
            # (a block standing on the floor shows too few points to the workspace camera, sim/monitor.py)
            target = np.array(p.place_xyz_m) + np.array([0.2, 0.0, 0.12])
            start = target + np.array([1.4, 0.0, 0.0])
            self.intruder = Intruder(self.world, start, target, p.intruder_enter_s, p.intruder_leave_s,
                                     speed_m_s=p.intruder_speed_m_s, half_extents_m=(0.3, 0.06, 0.06))
        self.min_intruder_distance_m = np.inf
        self._steps = 0
        self._distance_every = max(1, int(round(mp.period_s / self.world.dt)))
        self.verdict: str | None = None
        self.robot.step_hook = self._tick
        self.attempts: list[dict] = []
        self.failed_at: list[np.ndarray] = []  # world positions of grasps that failed since the last success
        self.image_id = 0

    def close(self) -> None:
        self.world.close()

    def _dress_parts(self) -> None:
        """Friction and mass as set, and the look render-dataset's photoreal style gives a part (its
        texture, else its colour): a network in the loop sees the parts it was trained on."""
        p = self.p
        for b in self.world.bodies:
            model = self.setup.scene.models[b.model_index]
            if model.texture_file is not None:
                self.world.set_color(b.body_id, [1.0, 1.0, 1.0, 1.0], self.world.load_texture(model.texture_file))
            else:
                self.world.set_color(b.body_id, [*model.color_rgb, 1.0])
            kw = {"lateralFriction": p.part_friction or model.friction}
            if p.part_mass_scale != 1.0:
                kw["mass"] = model.mass_kg * p.part_mass_scale
            self.world.p.changeDynamics(b.body_id, -1, physicsClientId=self.world.client, **kw)

    # hand-eye: the truth and what the planner is given
    def _believed(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        p, he = self.p, self.setup.handeye
        if p.camera_mode == "eye_in_hand":
            true = self.T_flange_from_cam
        else:
            true = self.T_base_from_world @ self.T_world_from_cam_fixed
        T = handeye_fmt.transform(he) if he is not None else _perturbed(true, p.handeye_error_deg, p.handeye_error_m,
                                                                         self._he_rng)
        return (T, None) if p.camera_mode == "eye_in_hand" else (None, T)

    def _tick(self) -> None:
        """After every physics step (the robot's own, through its step_hook, and this class's): the
        clock, the intruder, the monitor's verdict."""
        self.clock.t += self.world.dt
        self._steps += 1
        if self.intruder is not None:
            self.intruder.update(self.clock.t)
            if self._steps % self._distance_every == 0:
                # the closest the intruder comes to the arm, read at the monitor's rate: the "no contact" check
                self.min_intruder_distance_m = min(self.min_intruder_distance_m,
                                                   self.intruder.min_distance(self.robot.body_id))
        if self.monitor is not None:
            self.verdict = self.monitor.update(self.clock.t)

    def on_step(self, _t: float | None = None) -> str | None:
        """A robot motion's per-step callback: "hold" while the monitor sees an intrusion."""
        return self.verdict

    def _stops(self, res: dict) -> list[dict]:
        """A motion's intrusion stops, each with the closest the intruder had come to the arm by the
        motion's end (m)."""
        d = None if not np.isfinite(self.min_intruder_distance_m) else float(self.min_intruder_distance_m)
        return [{**s, "min_distance_m": d} for s in res.get("stops", [])]

    def step(self, seconds: float, during: Callable[[], None] | None = None) -> None:
        for _ in range(max(1, int(round(seconds / self.world.dt)))):
            self.world.p.stepSimulation(physicsClientId=self.world.client)
            if during is not None:
                during()
            self._tick()

    # capture ------------------------------------------------------------------------------------------
    def _camera_now(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_from_cam true, T_base_from_cam believed) at this moment."""
        if self.p.camera_mode == "eye_to_hand":
            return self.T_world_from_cam_fixed, self.T_base_from_cam_believed
        T_world_from_flange = self.robot.T_world_from_tcp() @ transforms.invert(self.robot.T_flange_from_tcp)
        T_base_from_flange = self.T_base_from_world @ T_world_from_flange
        return T_world_from_flange @ self.T_flange_from_cam, T_base_from_flange @ self.T_flange_from_cam_believed

    def _move_camera_to(self, T_world_from_cam: np.ndarray) -> bool:
        """eye_in_hand: bring the wrist camera to a capture pose, turned about its optical axis by
        0, 90, 180 or 270 deg (the first the arm reaches without the tool, which rides beside the
        camera, meeting the bin); False when none is reachable."""
        margin = self.margin_m
        for turn in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2):
            T_cam = T_world_from_cam @ transforms.make_T(rotations.matrix_from_axis_angle([0.0, 0.0, 1.0], turn))
            T_world_from_tcp = T_cam @ transforms.invert(self.T_flange_from_cam) @ self.robot.T_flange_from_tcp
            q = self.robot.ik(T_world_from_tcp)
            if q is None or self.robot.path_collision(q[None], self.bin_ids, margin) is not None:
                continue
            if self.robot.path_collision(np.stack([self.robot.q(), q]), self.bin_ids, margin) is None:
                res = self.robot.move_joints(q, on_step=self.on_step, timeout_s=self.p.attempt_timeout_s)
            else:  # a joint-space swing would sweep the tool through the bin: a straight line instead
                res = self.robot.move_line(T_world_from_tcp, on_step=self.on_step, timeout_s=self.p.attempt_timeout_s)
            return bool(res["reached"])
        return False

    def capture(self):
        p = self.p
        if p.camera_mode == "eye_in_hand":  # the wrist camera to the overview pose of the fixed camera
            self._move_camera_to(self.T_world_from_cam_fixed)
        return self._capture_here()

    def _capture_here(self):
        """(capture from where the camera is now, the believed T_base_from_cam it was taken with)."""
        sc = self.setup.scene
        T_true, T_base_from_cam = self._camera_now()
        cap = perception.capture(self.world, sc.models, sc.cat_ids, sc.K, sc.width_px, sc.height_px, T_true,
                                 self.setup.T_world_from_base @ T_base_from_cam, self.image_id, self.setup.rd_params,
                                 sc.camera, self.rng)
        self.image_id += 1
        return cap, T_base_from_cam

    def _plan(self, cap, T_base_from_cam: np.ndarray):
        """Perception, estimate-pose and rank-grasps on a capture (stages/simulate_pick_capture.py)."""
        return perception.plan(cap, self.setup.scene.categories, self.models, self.pose_p, self.grasp_p,
                               self.setup.gripper, self.setup.bin, T_base_from_cam, self.seed, self.setup.net,
                               self.infer_p)

    def perceive_and_plan(self):
        t0 = time.perf_counter()
        cap, T_base_from_cam = self.capture()
        capture_s = time.perf_counter() - t0
        return cap, self._plan(cap, T_base_from_cam), capture_s

    # planning -----------------------------------------------------------------------------------------
    def _turns(self) -> list[float]:
        return [0.0, np.pi] if isinstance(self.setup.gripper, ParallelJaw) else [0.0, np.pi / 2, np.pi, 3 * np.pi / 2]

    def plan_candidate(self, g: dict) -> tuple[dict | None, str | None, str | None]:
        """IK and path check of one ranked grasp: ({q_pre, q_grasp, T_grasp, T_pre, turn}, None, None)
        or (None, failure, what the last planned path hit). The arm's joint path to the pre-grasp and on along the approach is checked
        against the bin with the safety margin: rank-grasps checked the gripper, this checks the
        arm behind it."""
        T_wb = self.setup.T_world_from_base
        T_grasp = T_wb @ np.asarray(g["T_base_from_grasp"], np.float64)
        T_pre = T_wb @ np.asarray(g["T_base_from_pregrasp"], np.float64)
        margin = self.margin_m
        failure, hit_what = "unreachable", None
        if isinstance(self.setup.gripper, ParallelJaw) and g["extra"].get("opening_m") is not None:
            self.robot.set_opening(g["extra"]["opening_m"])  # the jaws travel at the grasp's opening
        for turn in self._turns():
            Rz = transforms.make_T(rotations.matrix_from_axis_angle([0.0, 0.0, 1.0], turn))
            q_pre = self.robot.ik(T_pre @ Rz)
            if q_pre is None:
                continue
            line = self.robot.line_path(T_grasp @ Rz, q_start=q_pre)  # the approach move_line will follow
            if line is None:
                continue
            q_grasp = line[-1]
            hit = self.robot.path_collision(np.stack([self.robot.q(), q_pre]), self.bin_ids, margin)
            if hit is None:
                hit = self.robot.path_collision(line, self.bin_ids, margin)
            if hit is not None:
                failure = "collision_before_contact"
                hit_what = f"{hit['link']} with {self._body_name(hit['body'])} (planned)"
                continue
            return ({"q_pre": q_pre, "q_grasp": q_grasp, "T_grasp": T_grasp @ Rz, "T_pre": T_pre @ Rz, "turn": turn},
                    None, None)
        return None, failure, hit_what

    # execution ----------------------------------------------------------------------------------------
    def execute(self, g: dict, planned: dict, target: int | None) -> dict:
        """Run one planned grasp: {"failure", "phase", "lift_m", "hold_s", "hold_test_s" (simulated
        seconds of the hold test, which the attempt's execution time leaves out), "held_body",
        "stops", "detail"}."""
        p, robot, world = self.p, self.robot, self.world
        out: dict[str, Any] = {"failure": None, "phase": None, "lift_m": None, "hold_s": None, "held_body": None,
                               "stops": [], "detail": None}
        hold_time = 0.0
        timeout = p.attempt_timeout_s
        part_ids = {b.body_id for b in world.bodies}
        bin_ids = set(self.bin_ids)

        def finish(failure: str | None, phase: str | None) -> dict:
            out["failure"], out["phase"] = failure, phase
            out["hold_test_s"] = hold_time
            if robot.holding() is not None or robot.attached is not None:
                self._release()
            out["stops"] += self._stops(robot.move_joints(self.home_q, on_step=self.on_step, timeout_s=timeout))
            return out

        parallel = isinstance(self.setup.gripper, ParallelJaw)
        if parallel:
            robot.open_gripper(g["extra"].get("opening_m"))
        res = robot.move_joints(planned["q_pre"], on_step=self.on_step, timeout_s=timeout)
        out["stops"] += self._stops(res)
        if not res["reached"]:
            return finish("timeout", "to_pregrasp")
        res = robot.move_line(planned["T_grasp"], on_step=self.on_step, timeout_s=timeout)
        out["stops"] += self._stops(res)
        touched = [(link, b) for link, b in robot.contacts(exclude={target} if target is not None else set())
                   if b in bin_ids or (b in part_ids and not link.startswith("tool_finger") and link != "tool_cup")]
        if touched:
            out["detail"] = sorted({f"{link} with {self._body_name(b)}" for link, b in touched})
            return finish("collision_before_contact", "approach")
        if not res["reached"]:
            if res.get("ik_failed"):
                return finish("unreachable", "approach")
            # the approach stalled short of the grasp: the tool stands on something
            pressed = robot.contacts()
            if pressed:
                out["detail"] = sorted({f"{link} on {self._body_name(b)}" + (" (the target)" if b == target else "")
                                        for link, b in pressed})
                return finish("collision_before_contact", "approach")
            return finish("timeout", "approach")
        if parallel:
            grip = robot.close_gripper()
            if grip["saturated"]:
                return finish("gripper_saturation", "grip")
            held = grip["held"]
        else:
            held = robot.suction_on(sorted(part_ids))
        if held is None:
            return finish("missed_grasp", "grip")
        out["held_body"] = held
        z0 = world.p.getBasePositionAndOrientation(held, physicsClientId=world.client)[0][2]

        def still_held() -> bool:
            # the cup's seal or the jaws' grip (sim/robot.py) lets go once the part drifts in the tool
            return robot.attached == held

        T_up = planned["T_grasp"].copy()
        T_up[2, 3] += p.lift_height_m
        res = robot.move_line(T_up, on_step=self.on_step, timeout_s=timeout)
        out["stops"] += self._stops(res)
        z1 = world.p.getBasePositionAndOrientation(held, physicsClientId=world.client)[0][2]
        out["lift_m"] = float(z1 - z0)
        if not still_held() or z1 - z0 < p.success_lift_m:
            if not res["reached"]:
                # the lift stalled: what the held part is caught on
                caught = {pt[2] for pt in world.p.getContactPoints(bodyA=held, physicsClientId=world.client)
                          if pt[2] not in (held, robot.body_id)}
                out["detail"] = sorted(f"held part on {self._body_name(b)}" for b in caught)
            return finish("slip_during_lift" if res["reached"] else "timeout", "lift")
        t_hold = self.clock.t
        held_s = 0.0
        dt = world.dt
        while held_s < p.hold_s - 1e-9:
            self.step(dt, robot.update_hold)
            held_s += dt
            if not still_held():
                break
        hold_time = self.clock.t - t_hold
        out["hold_s"] = float(held_s)
        z2 = world.p.getBasePositionAndOrientation(held, physicsClientId=world.client)[0][2]
        if not still_held() or z2 - z0 < p.success_lift_m:
            return finish("slip_during_lift", "hold")
        # out of the bin: straight up until the TCP is transport_clearance_m above the rim, so the part
        # hanging from the tool clears the walls on the way to the place point
        T_out = robot.T_world_from_tcp()
        if T_out[2, 3] < self.transport_z:
            T_out[2, 3] = self.transport_z
            res = robot.move_line(T_out, on_step=self.on_step, timeout_s=timeout)
            out["stops"] += self._stops(res)
            if not still_held():
                return finish("drop_during_transport", "transport")
        # the part keeps the orientation it was lifted in where the arm allows (turning it in the jaws
        # changes the load on the grip), else the tool points straight down
        q_place = T_place = None
        for R in (planned["T_grasp"][:3, :3], R_DOWN):
            T_place = transforms.make_T(R, p.place_xyz_m)
            q_place = robot.ik(T_place)
            if q_place is not None:
                break
        if q_place is None:
            return finish("unreachable", "transport")
        if self.monitor is not None:
            self.monitor.robot_bodies.append(held)  # the part in the tool is known, not an intruder
        if robot.path_collision(np.stack([robot.q(), q_place]), self.bin_ids, self.margin_m) is None:
            res = robot.move_joints(q_place, on_step=self.on_step, timeout_s=timeout)
        else:  # the joint-space swing would dip into the bin: a straight line above it instead
            res = robot.move_line(T_place, on_step=self.on_step, timeout_s=timeout)
        if self.monitor is not None:
            self.monitor.robot_bodies.remove(held)
        out["stops"] += self._stops(res)
        if not still_held():
            return finish("drop_during_transport", "transport")
        if not res["reached"]:
            return finish("timeout", "transport")
        self._release()
        body = next((b for b in world.bodies if b.body_id == held), None)
        if body is not None:  # placed: out of the cell
            world.remove(body)
        return finish(None, None)

    def _release(self) -> None:
        if isinstance(self.setup.gripper, ParallelJaw):
            self.robot.open_gripper()
        else:
            self.robot.suction_off()

    # the loop -----------------------------------------------------------------------------------------
    def run(self, progress: Callable[[dict], None] | None = None) -> dict:
        """Pick until the bin is empty or a limit ends the episode; self.attempts gets one record per
        attempt (`progress(record)` after each); returns the episode record."""
        p = self.p
        t_wall = time.perf_counter()
        max_attempts = p.max_attempts or 3 * self.parts_initial
        failures_in_row = 0
        first = True
        end = "max_attempts"
        capture_index = 0
        pending: list[tuple] = []  # (capture, plan, grasps left) for retry next_candidate
        while len(self.attempts) < max_attempts:
            if not self.world.bodies:
                end = "empty"
                break
            if failures_in_row >= p.max_consecutive_failures:
                end = "failure_limit"
                break
            parts_in_bin = len(self.world.bodies)
            t_sim0 = self.clock.t  # the attempt's simulated time: camera moves, motions, pushes, return home
            reused = bool(pending)
            singulated, settle_s = None, 0.0
            if pending:
                cap, plan, grasps = pending.pop()
                perception_s, capture_s, planning_before = 0.0, 0.0, 0.0
            else:
                cap, plan, capture_s = self.perceive_and_plan()
                perception_s, planning_before = plan.perception_s, 0.0
                grasps = list(plan.grasps_image["grasps"])
                capture_index += 1
                graspable = self._graspable(plan)
                singulated = (self.drag_off_wall(cap, plan, skip=graspable, only=self._posed(plan))
                              if isinstance(self.setup.gripper, ParallelJaw) and p.singulate_max_graspable > 0
                              and 0 < len(graspable) <= p.singulate_max_graspable else None)
                if singulated is not None:
                    # the scene changed: settle (no robot time), look again and plan on what is there now
                    t_settle = self.clock.t
                    self.step(p.post_pick_settle_s)
                    settle_s = self.clock.t - t_settle
                    self.world.remove_escaped()
                    planning_before = plan.planning_s
                    cap, plan, dt = self.perceive_and_plan()
                    capture_s += dt
                    perception_s += plan.perception_s
                    grasps = list(plan.grasps_image["grasps"])
                    capture_index += 1
            rec: dict[str, Any] = {"episode": self.index, "attempt": len(self.attempts), "capture": capture_index - 1,
                                   "first_attempt": first, "object_name": None, "parts_in_bin": parts_in_bin,
                                   "family": None, "gripper": self.setup.gripper.name, "candidate_rank": None,
                                   "score": None, "success": False, "failure": None, "lift_m": None, "hold_s": None,
                                   "stops": [], "capture_s": capture_s}
            if singulated is not None:
                rec["singulation"] = singulated
            t0 = time.perf_counter()
            planned = chosen = None
            reasons: list[str] = []
            tried = 0
            per_part: dict = {}
            hits: list[str] = []
            while grasps and tried < p.max_candidates:
                g = grasps.pop(0)
                key = (g.get("instance") or {}).get("pose_index")
                if key is not None and per_part.get(key, 0) >= p.max_candidates_per_part:
                    continue  # the arm cannot get to this part: the next part, not the next sample on it
                if self._taboo(g):
                    continue  # where a grasp just failed, the same grasp would fail again
                tried += 1
                planned, why, hit_what = self.plan_candidate(g)
                if planned is not None:
                    chosen = g
                    break
                reasons.append(why)
                if hit_what is not None:
                    hits.append(hit_what)
                if key is not None:
                    per_part[key] = per_part.get(key, 0) + 1
            # a reused capture's rank-grasps time was counted with its first attempt
            planning_s = planning_before + (0.0 if reused else plan.planning_s) + (time.perf_counter() - t0)
            predictions = plan.predictions
            if chosen is not None and p.active_perception:
                cap, chosen, planned, dt_perc, dt_plan, predictions = self._look_closer(cap, chosen, planned,
                                                                                        predictions)
                perception_s += dt_perc
                planning_s += dt_plan
            hold_test_s = 0.0
            if chosen is None:
                if reasons:
                    rec["failure"] = max(set(reasons), key=lambda r: (reasons.count(r), r == "unreachable"))
                    rec["phase"] = "planning"
                    if hits:
                        rec["detail"] = sorted(set(hits))
                elif plan.num_instances and plan.num_poses_ok == 0:
                    rec["failure"] = "pose_rejected"
                else:
                    rec["failure"] = "no_candidate"
                    rec["detail"] = _rejections(plan.grasps_image)  # why rank-grasps found nothing
                if p.recovery_push and self.world.bodies:
                    drag = self.drag_off_wall(cap, plan) if isinstance(self.setup.gripper, ParallelJaw) else None
                    # a drag the arm could not do leaves the push to try
                    rec["recovery"] = drag if drag is not None and drag["done"] else (self.push_highest(cap, plan)
                                                                                       or drag)
            else:
                target = perception.body_of(cap, chosen.get("instance"), predictions)
                rec.update(family=chosen["family"], candidate_rank=chosen["rank"], score=chosen["score"])
                if target is not None:
                    rec["object_name"] = self._name_of(target)
                res = self.execute(chosen, planned, target)
                hold_test_s = res["hold_test_s"]
                rec.update(lift_m=res["lift_m"], hold_s=res["hold_s"], stops=res["stops"], failure=res["failure"])
                if res["failure"] is not None:
                    rec["phase"] = res["phase"]
                if res["detail"]:
                    rec["detail"] = res["detail"]
                if res["held_body"] is not None:
                    rec["object_name"] = self._name_of(res["held_body"]) or rec["object_name"]
                    rec["picked_target"] = res["held_body"] == target
                rec["success"] = res["failure"] is None
                if (not rec["success"] and p.retry == "next_candidate" and grasps
                        and (res["phase"] == "to_pregrasp" or (res["phase"] == "approach" and not res["detail"]))):
                    # the arm never touched anything: the scene is as captured, its next candidate holds
                    pending.append((cap, plan, grasps))
            exec_s = self.clock.t - t_sim0 - hold_test_s - settle_s
            if chosen is not None or rec.get("recovery"):
                self.step(p.post_pick_settle_s)  # the parts come to rest; no robot time
                self.world.remove_escaped()
            rec["timing_s"] = {"perception": perception_s, "planning": planning_s, "execution": exec_s}
            self.attempts.append(rec)
            if progress is not None:
                progress(rec)
            first = rec["success"]
            failures_in_row = 0 if rec["success"] else failures_in_row + 1
            if rec["success"]:
                self.failed_at.clear()
            elif planned is not None and rec.get("phase") not in (None, "planning"):
                self.failed_at.append(planned["T_grasp"][:3, 3].copy())
        else:
            end = "empty" if not self.world.bodies else "max_attempts"
        picked = sum(a["success"] for a in self.attempts)
        return {"episode": self.index, "seed": self.seed, "parts_initial": self.parts_initial, "parts_picked": picked,
                "attempts": len(self.attempts), "cleared": not self.world.bodies, "end": end,
                "sim_time_s": self.clock.t, "wall_time_s": time.perf_counter() - t_wall,
                "min_intruder_distance_m": None if not np.isfinite(self.min_intruder_distance_m) else float(self.min_intruder_distance_m),
                "intrusions": [] if self.monitor is None else list(self.monitor.log)}

    def _taboo(self, g: dict) -> bool:
        """True when the grasp lies within taboo_radius_m of a grasp executed and failed since the
        last success."""
        if not self.failed_at:
            return False
        x = (self.setup.T_world_from_base @ np.asarray(g["T_base_from_grasp"], np.float64))[:3, 3]
        return bool(min(np.linalg.norm(x - f) for f in self.failed_at) < self.p.taboo_radius_m)

    def push_highest(self, cap, plan) -> dict | None:
        """Recovery when a capture gives nothing to pick (a part on its edge, leaning on a wall, in
        a corner the arm cannot reach): the tool, pointing down, pushes the perceived instance
        whose top is highest by push_distance_m, 12 mm below its top, across its thinnest
        horizontal extent towards the bin's centre, so it falls flat or away from the wall.
        Everything from perception: the instance masks and the depth through the believed camera
        pose. Returns what was done, or None."""
        p, robot = self.p, self.robot
        best = None
        for _, pts in self._perceived_parts(cap, plan):
            top = pts[np.argsort(pts[:, 2])[-min(5, len(pts))]]  # the 5th highest: one noisy pixel is no top
            if best is None or top[2] > best[0][2]:
                best = (top, pts)
        if best is None:
            return None
        best, pts = best
        # across the part's thinnest horizontal extent (a part on its edge or leaning on a wall topples
        # that way), pointing towards the bin's centre (the world origin)
        xy = pts[:, :2] - pts[:, :2].mean(axis=0)
        d = np.linalg.eigh(xy.T @ xy)[1][:, 0]
        if d @ -best[:2] < 0:
            d = -d
        z = max(best[2] - 0.012, self.world.bin_floor_z + 0.01)
        # the tool comes down just behind the part (its seen extent against the push) and pushes
        # through where the part was
        back = float(np.min(pts[:, :2] @ d - best[:2] @ d))
        start = np.array([*(best[:2] + (back - 0.02) * d), z])
        above = transforms.make_T(R_DOWN, [start[0], start[1], self.transport_z])
        q = robot.ik(above)
        out = {"kind": "push", "point_m": [float(v) for v in best], "direction": [float(d[0]), float(d[1])], "done": False}
        if q is None:
            return out
        if isinstance(self.setup.gripper, ParallelJaw):
            robot.close_gripper()
            robot.suction_off()
        timeout = p.attempt_timeout_s
        if robot.move_joints(q, on_step=self.on_step, timeout_s=timeout)["reached"]:
            end = start + np.array([*(p.push_distance_m * d), 0.0])
            down = robot.move_line(transforms.make_T(R_DOWN, start), on_step=self.on_step, timeout_s=timeout)
            # "done": the tool got down beside the part and through the push (a part in the way stalls it)
            push = robot.move_line(transforms.make_T(R_DOWN, end), on_step=self.on_step, timeout_s=timeout)
            out["done"] = bool(down["reached"] and push["reached"])
            robot.move_line(transforms.make_T(R_DOWN, [end[0], end[1], self.transport_z]), on_step=self.on_step,
                            timeout_s=timeout)
        robot.move_joints(self.home_q, on_step=self.on_step, timeout_s=timeout)
        if isinstance(self.setup.gripper, ParallelJaw):
            robot.open_gripper()
        return out

    def _perceived_parts(self, cap, plan) -> list[tuple[tuple, np.ndarray]]:
        """(key, world points (n,3)) of each perceived instance with at least 10 points (its mask
        on the depth, through the believed camera pose); key ("ann_id", id) or ("det_index", i),
        as grasps.json's instance records name them."""
        from binpick_cli.formats.label_set import mask_of
        from binpick_cli.geometry import camera as cam_geom

        h, w = cap.frame.depth_m.shape
        model = plan.predictions is not None
        recs = plan.predictions if model else cap.annotations
        T_world_from_cam = np.asarray(cap.image["T_world_from_cam"], np.float64)
        out = []
        for i, r in enumerate(recs):
            pts, _ = cam_geom.depth_to_points(cap.frame.K, cap.frame.depth_m, mask_of(r["segmentation"], h, w))
            if len(pts) >= 10:
                key = ("det_index", i) if model else ("ann_id", int(r["id"]))
                out.append((key, transforms.apply(T_world_from_cam, pts)))
        return out

    @staticmethod
    def _keys(instances) -> set[tuple]:
        """Keys (as _perceived_parts') of poses.json / grasps.json instance records."""
        return {(k, int(inst[k])) for inst in instances for k in ("ann_id", "det_index") if inst.get(k) is not None}

    def _posed(self, plan) -> set[tuple]:
        """The instances estimate-pose took (not those it dropped: crowd regions, low scores), so
        that a stray mask is never taken for a stuck part."""
        return self._keys(plan.poses_image.get("instances", []))

    def _graspable(self, plan) -> set[tuple]:
        """The instances that have a feasible grasp in the plan."""
        return self._keys(g.get("instance") or {} for g in plan.grasps_image["grasps"])

    def drag_off_wall(self, cap, plan, skip: AbstractSet[tuple] = frozenset(),
                      only: AbstractSet[tuple] | None = None) -> dict | None:
        """For a parallel jaw, a part that lies against a wall (within drag_wall_gap_m), where no
        finger fits between them and a push from behind cannot get down either: the recovery when
        a capture gives nothing to pick, and the singulation before a pick. The closed fingertips
        come down on the part's top, press drag_press_m into it and drag it push_distance_m
        straight away from the wall(s) (from a corner, diagonally). The fingers' friction (1.0)
        against the part beats the bin floor's (0.6) once the press exceeds about 1.5 times the
        part's weight. Everything from
        perception; the bin is centred at the world origin. skip: keys of parts to leave alone,
        only: the keys to choose from (None: every perceived part; keys as _perceived_parts').
        Returns what was done ("done": the arm got there and through the drag), or None when
        drag_wall_gap_m is 0, no part is against a wall or none leaves the palm room above its
        top."""
        p, robot = self.p, self.robot
        if p.drag_wall_gap_m <= 0:
            return None
        lx, ly, _ = self.setup.bin.inner_size_m
        g = self.setup.gripper
        outward = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        turned = R_DOWN @ rotations.matrix_from_axis_angle([0.0, 0.0, 1.0], np.pi / 2)
        parts = []
        for key, pts_world in self._perceived_parts(cap, plan):
            if key in skip or (only is not None and key not in only):
                continue
            gaps = np.array([lx / 2 - pts_world[:, 0].max(), pts_world[:, 0].min() + lx / 2,
                             ly / 2 - pts_world[:, 1].max(), pts_world[:, 1].min() + ly / 2])
            if gaps.min() <= p.drag_wall_gap_m:
                parts.append((float(gaps.min()), gaps, pts_world))
        plan_ = None
        for _, gaps, pts_world in sorted(parts, key=lambda x: x[0]):  # the part closest to a wall first
            d = -outward[gaps <= p.drag_wall_gap_m].sum(axis=0)
            d = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-9 else -outward[int(np.argmin(gaps))]
            # the top face: the median height of the points near the highest (sensor noise
            # scatters single points by millimetres, and the press is only drag_press_m deep)
            top = pts_world[pts_world[:, 2] >= float(np.percentile(pts_world[:, 2], 95)) - 0.008]
            z_top = float(np.median(top[:, 2]))
            top = top[np.abs(top[:, 2] - z_top) <= 0.004]
            # the fingertips on the part's top where the palm above them clears every wall: the
            # palm's narrow side towards the drag first, else turned a quarter
            for R, (ex, ey) in sorted(((R_DOWN, (g.palm_width_m / 2, g.palm_depth_m / 2)),
                                       (turned, (g.palm_depth_m / 2, g.palm_width_m / 2))),
                                      key=lambda o: -abs(d[1]) if o[0] is R_DOWN else -abs(d[0])):
                ok = (np.abs(top[:, 0]) <= lx / 2 - ex - 0.005) & (np.abs(top[:, 1]) <= ly / 2 - ey - 0.005)
                if ok.sum() >= 5:
                    plan_ = (R, d, np.array([*top[ok, :2].mean(axis=0), z_top - p.drag_press_m]))
                    break
            if plan_ is not None:
                break
        if plan_ is None:
            return None
        R, d, start_world = plan_
        out = {"kind": "drag", "point_m": [float(v) for v in start_world],
               "direction": [float(d[0]), float(d[1])], "done": False}
        q = robot.ik(transforms.make_T(R, [start_world[0], start_world[1], self.transport_z]))
        if q is None:
            return out
        timeout = p.attempt_timeout_s
        robot.close_gripper()
        if robot.move_joints(q, on_step=self.on_step, timeout_s=timeout)["reached"]:
            above = start_world + [0.0, 0.0, 0.01]
            robot.move_line(transforms.make_T(R, above), on_step=self.on_step, timeout_s=timeout)
            press = robot.move_line(transforms.make_T(R, start_world), on_step=self.on_step, timeout_s=timeout)
            end_world = start_world + np.array([*(p.push_distance_m * d), 0.0])
            drag = robot.move_line(transforms.make_T(R, end_world), on_step=self.on_step, timeout_s=timeout)
            out["done"] = not (press["ik_failed"] or drag["ik_failed"])
            robot.move_line(transforms.make_T(R, [end_world[0], end_world[1], self.transport_z]),
                            on_step=self.on_step, timeout_s=timeout)
        robot.move_joints(self.home_q, on_step=self.on_step, timeout_s=timeout)
        robot.open_gripper()
        return out

    def _look_closer(self, cap, g: dict, planned: dict, predictions: list[dict] | None):
        """Active perception (paper 003 §III-B): the wrist camera moves to active_distance_m above
        the chosen grasp and the part is detected again; the new grasp nearest the old one (within
        the part's reach, 3 cm) replaces it. Returns (capture, grasp, plan, perception s, planning s,
        the capture's predictions)."""
        p = self.p
        centre = planned["T_grasp"][:3, 3]
        # no closer than keeps the tool's tip above the pre-grasp: the camera rides behind the tool
        pre = self.grasp_p.check_pre_grasp_distance_m
        reach = self.robot.T_flange_from_tcp[2, 3] - self.T_flange_from_cam[2, 3] + pre + 0.02
        eye = centre + np.array([0.0, 0.0, max(p.active_distance_m, reach)])
        if not self._move_camera_to(_look_down(eye, centre)):
            return cap, g, planned, 0.0, 0.0, predictions
        near, T_base_from_cam = self._capture_here()
        plan = self._plan(near, T_base_from_cam)
        t0 = time.perf_counter()
        T_wb = self.setup.T_world_from_base
        best = None
        for cand in plan.grasps_image["grasps"]:
            d = np.linalg.norm((T_wb @ np.asarray(cand["T_base_from_grasp"], np.float64))[:3, 3] - centre)
            if d < 0.03 and (best is None or d < best[0]):
                best = (d, cand)
        tries = ([(best[1], near, plan.predictions)] if best else []) + [(g, cap, predictions)]
        for cand, c, preds in tries:
            again, _, _ = self.plan_candidate(cand)  # from where the arm now is
            if again is not None:
                return c, cand, again, plan.perception_s, plan.planning_s + time.perf_counter() - t0, preds
        return cap, g, planned, plan.perception_s, plan.planning_s + time.perf_counter() - t0, predictions

    def _name_of(self, body_id: int) -> str | None:
        return self.names.get(body_id)

    def _body_name(self, body_id: int) -> str:
        """What a body is, for failure details: a bin slab, the floor, an object name, the intruder."""
        static = {v: k for k, v in self.world.static_ids.items()}
        if body_id in static:
            return static[body_id]
        if self.intruder is not None and body_id == self.intruder.body_id:
            return "intruder"
        return self.names.get(body_id, f"body {body_id}")


def _rejections(grasps_image: dict) -> list[str]:
    """rank-grasps' rejection reasons of one image, most frequent first: 'fingers_blocked x12',
    'collision (bin_wall) x30'."""
    from collections import Counter

    def what(r: dict) -> str:
        hit = (r.get("detail") or {}).get("with") if r["reason"] == "collision" else None
        kind = "bin_wall" if hit == "bin_wall" else ("part" if isinstance(hit, str) and hit.startswith("instance")
                                                      else hit)
        return f"{r['reason']} ({kind})" if kind else r["reason"]

    counts = Counter(what(r) for r in grasps_image.get("rejected", []))
    return [f"{k} x{v}" for k, v in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))] or ["no candidates"]


def compute(setup: Setup, seed: int = 0, progress: Callable[[int, int], None] | None = None,
            on_attempt: Callable[[dict], None] | None = None, episodes: list[int] | None = None
            ) -> tuple[list[dict], list[dict]]:
    """(attempt records, episode records) of every episode (sim/stats.py describes both);
    `progress(done, total)` after each episode, `on_attempt(record)` after each attempt."""
    attempts, eps = [], []
    todo = list(range(setup.params.episodes)) if episodes is None else list(episodes)
    with tempfile.TemporaryDirectory(prefix="binpick-sim-") as tmp:
        for n, e in enumerate(todo, 1):
            ep = Episode(setup, e, seed, Path(tmp))
            try:
                rec = ep.run(on_attempt)
            finally:
                ep.close()
            attempts += ep.attempts
            eps.append(rec)
            if progress is not None:
                progress(n, len(todo))
    return attempts, eps


def run(out: str | Path, params: Any, seed: int = 0, model: str | Path | None = None,
        handeye: str | Path | None = None, progress: Callable[[int, int], None] | None = None,
        on_attempt: Callable[[dict], None] | None = None, device: str = "cpu") -> dict:
    """Simulate params.episodes bins and write REPORT_DIR `out` atomically: report.json,
    attempts.csv, the plots and meta.json. Bad input raises InputError before any simulation."""
    from binpick_cli.formats.atomic import atomic_dir

    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"expected a non-negative integer, got {seed!r}", field="--seed")
    out = Path(out)
    if out.is_file():
        raise InputError("output exists and is a file", file=out, field="--out")
    setup = load(params, model, handeye, device)
    with atomic_dir(out) as tmp:  # entered first: an output that cannot be written fails before the simulation
        report = _simulate_into(tmp, setup, params, seed, model, handeye, progress, on_attempt)
    return report


def _simulate_into(tmp: Path, setup: Setup, params: Any, seed: int, model, handeye, progress, on_attempt) -> dict:
    """The simulation, its report and files, written into the (temporary) folder tmp."""
    from binpick_cli.formats import sim_report
    from binpick_cli.formats.atomic import write_json
    from binpick_cli.formats.provenance import make_meta
    from binpick_cli.sim import stats

    attempts, episodes = compute(setup, seed, progress, on_attempt)
    budgets = {"perception_to_plan_s": params.budget_perception_to_plan_s, "pick_s": params.budget_pick_s}
    warnings = []
    if params.perception == "oracle":
        warnings.append("oracle perception: masks and keypoints are the renderer's ground truth")
    if params.intruder and not group(params, "monitor_").enabled:
        warnings.append("intruder without monitor_enabled: nothing stops the arm for it")
    if handeye is not None and (params.handeye_error_deg or params.handeye_error_m):
        warnings.append("handeye_error_deg / handeye_error_m are not used with --handeye (its transform is what "
                        "the planner believes)")
    report = stats.summarize(attempts, episodes, budgets, seed=seed, params=params_mod.to_dict(params),
                             warnings=warnings)
    sim_report.validate(report, tmp / "report.json")
    inputs = [Path(x) for x in (model, handeye) if x is not None]
    stats.write_attempts_csv(tmp / "attempts.csv", attempts)
    stats.plots(tmp, attempts, report)
    write_json(tmp / "meta.json", make_meta(STAGE, params_mod.to_dict(params), seed, inputs))
    sim_report.save(tmp / "report.json", report)
    return report
