"""Workspace-intrusion monitor (paper 003 §VI) and a kinematic intruder body for simulate-pick.

The monitor is a depth camera straight above the workspace, looking down. Of the points it sees it
drops those inside known cuboids (the bin's slabs and inside, given by the caller, and the robot's
link AABBs, read at every check), all grown by a margin, and those outside the arm's workspace (a
vertical cylinder around the robot base); more than `min_points` left means something unknown is
in the workspace and the arm holds until the space has stayed clear for `resume_clear_s`.

All positions are world frame, metres; times are simulated seconds.

Resolution: the paper's 800-point threshold was set for an Xtion (640 x 480); at the default
320 x 240 and 2 m a point covers about 4x the area, so 800 points is a larger object. Measured
(tests/test_sim_monitor.py world): a (0.12 x 0.12 x 0.6) m vertical forearm block above the bin
gives ~2500 points with its centre at z = 0.9, ~1200 at 0.6, but only ~720 standing on the floor
(centre z = 0.3): not detected there. A horizontal one (half extents (0.06, 0.3, 0.06)) at z = 0.35
gives ~1700.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Iterable

import numpy as np

from binpick_cli.geometry import camera, transforms


@dataclasses.dataclass(frozen=True)
class MonitorParams:
    """Workspace camera, intrusion threshold and workspace volume (exposed flat as `monitor_*`)."""

    enabled: bool = False
    camera_height_m: float = 2.0  # above workspace_centre_m, looking straight down
    width_px: int = 320  # small: every read renders RGB too (TinyRenderer), ~17 ms at 320 x 240
    height_px: int = 240
    fov_deg: float = 70.0  # horizontal; square pixels, principal point at the image centre
    min_points: int = 800  # paper 003 §VI, for an Xtion at 640 x 480 (see the module docstring)
    period_s: float = 0.05  # simulated time between camera reads
    cuboid_margin_m: float = 0.03  # known cuboids and robot AABBs are grown by this
    workspace_centre_m: tuple[float, ...] = ()  # [x, y, z] world; [] (simulate-pick): the robot's base
    workspace_radius_m: float = 1.0  # horizontal distance from workspace_centre_m
    workspace_min_z_m: float = 0.02  # the floor (z = 0) lies below
    workspace_max_z_m: float = 1.5
    resume_clear_s: float = 0.3  # the space must stay clear this long before the arm moves again

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError("enabled: expected true or false")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 8:
                raise ValueError(f"{name}: expected an integer >= 8 pixels")
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, int) or self.min_points < 0:
            raise ValueError("min_points: expected an integer >= 0")
        for name in ("camera_height_m", "period_s", "workspace_radius_m"):
            if not _finite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected a positive number")
        for name in ("cuboid_margin_m", "resume_clear_s"):
            if not _finite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a non-negative number")
        if not _finite(self.fov_deg) or not 0 < self.fov_deg < 180:
            raise ValueError("fov_deg: expected an angle in (0, 180) degrees")
        c = self.workspace_centre_m
        if not (isinstance(c, (tuple, list)) and len(c) in (0, 3) and all(_finite(v) for v in c)):
            raise ValueError("workspace_centre_m: expected [x, y, z] in metres, or [] for the robot's base")
        object.__setattr__(self, "workspace_centre_m", tuple(float(v) for v in c))
        if not (_finite(self.workspace_min_z_m) and _finite(self.workspace_max_z_m)):
            raise ValueError("workspace_min_z_m, workspace_max_z_m: expected numbers in metres")
        if self.workspace_min_z_m >= self.workspace_max_z_m:
            raise ValueError("workspace_min_z_m, workspace_max_z_m: expected workspace_min_z_m < workspace_max_z_m")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class WorkspaceMonitor:
    """Counts unknown points in the workspace from a top-down depth camera of `world` (a
    render.scene.BinWorld) and turns the count into hold / go decisions.

    known_cuboids: [(T_world_from_box (4,4), half_extents (3,) metres)], e.g. the bin's slabs from
    formats.bin.boxes() and the bin's inside up to its rim (where the parts are expected).
    robot_bodies: the robot's pybullet body id (or several: a separate tool, a grasped part); every
    link's AABB (base -1 included) is read at each check. The list may be changed between checks.
    K (3,3) and T_world_from_cam (4,4, OpenCV camera frame) describe the workspace camera."""

    def __init__(self, world, params: MonitorParams, known_cuboids: list[tuple[np.ndarray, np.ndarray]],
                 robot_body: int | Iterable[int] | None = None):
        self.world = world
        self.params = params
        self.cuboids = [(transforms.invert(np.asarray(T, dtype=np.float64)),
                         np.asarray(h, dtype=np.float64).reshape(3) + params.cuboid_margin_m)
                        for T, h in known_cuboids]
        if robot_body is None:
            self.robot_bodies: list[int] = []
        elif isinstance(robot_body, (int, np.integer)):
            self.robot_bodies = [int(robot_body)]
        else:
            self.robot_bodies = [int(b) for b in robot_body]
        w, h = params.width_px, params.height_px
        f = (w / 2) / math.tan(math.radians(params.fov_deg) / 2)
        self.K = camera.make_K(f, f, (w - 1) / 2, (h - 1) / 2)
        # OpenCV camera looking down: x along world +x, y along world -y, z along world -z
        if len(params.workspace_centre_m) != 3:
            raise ValueError("workspace_centre_m: the monitor needs the workspace's centre [x, y, z]")
        centre = np.asarray(params.workspace_centre_m)
        self.T_world_from_cam = transforms.make_T(np.diag([1.0, -1.0, -1.0]),
                                                  centre + [0.0, 0.0, params.camera_height_m])
        self.near_m = 0.05
        # beyond the floor, so everything under the camera is seen (the floor is filtered by z)
        self.far_m = params.camera_height_m + max(0.0, float(centre[2])) + 1.0
        self.log: list[dict] = []
        self.last_count: int | None = None
        self.reads = 0
        self.read_wall_s = 0.0  # wall seconds spent in camera reads (render + filtering)
        self._first_read_s: float | None = None
        self._read_index = 0  # the next read is due at _first_read_s + _read_index * period_s
        self._event: dict | None = None  # the open log entry (intruded or waiting to resume)
        self._clear_since_s: float | None = None

    # -- sensing ---------------------------------------------------------------------------------
    def points(self) -> np.ndarray:
        """(N,3) world points of the workspace camera's depth image; nothing-hit pixels dropped."""
        p = self.params
        _, depth, _ = self.world.render(self.K, self.T_world_from_cam, p.width_px, p.height_px,
                                        self.near_m, self.far_m)
        pts_cam, _ = camera.depth_to_points(self.K, depth)
        return transforms.apply(self.T_world_from_cam, pts_cam)

    def _robot_aabbs(self) -> list[tuple[np.ndarray, np.ndarray]]:
        pb, cid, m = self.world.p, self.world.client, self.params.cuboid_margin_m
        out = []
        for body in self.robot_bodies:
            for link in range(-1, pb.getNumJoints(body, physicsClientId=cid)):
                lo, hi = (np.asarray(v) for v in pb.getAABB(body, link, physicsClientId=cid))
                if np.all(hi - lo <= 0):
                    continue  # a link without a collision shape reports a point
                out.append((lo - m, hi + m))
        return out

    def unknown_points(self, pts_world: np.ndarray | None = None) -> np.ndarray:
        """(M,3) the points (default: a fresh camera read) inside the workspace and outside every
        grown known cuboid and robot link AABB."""
        p = self.params
        pts = self.points() if pts_world is None else np.asarray(pts_world, dtype=np.float64)
        c = np.asarray(p.workspace_centre_m)
        d2 = (pts[:, 0] - c[0]) ** 2 + (pts[:, 1] - c[1]) ** 2
        z = pts[:, 2]
        pts = pts[(d2 <= p.workspace_radius_m ** 2) & (z >= p.workspace_min_z_m) & (z <= p.workspace_max_z_m)]
        for T_box_from_world, half in self.cuboids:
            if not len(pts):
                break
            local = transforms.apply(T_box_from_world, pts)
            pts = pts[np.any(np.abs(local) > half, axis=1)]
        for lo, hi in self._robot_aabbs():
            if not len(pts):
                break
            pts = pts[np.any((pts < lo) | (pts > hi), axis=1)]
        return pts

    def count(self) -> int:
        """Number of unknown points in the workspace now (one camera read)."""
        return int(len(self.unknown_points()))

    # -- decisions -------------------------------------------------------------------------------
    def update(self, t_s: float) -> str | None:
        """Call every physics step with the simulated time t_s. Reads the camera every period_s;
        returns "hold" while the workspace is intruded (count > min_points) and until it has stayed
        clear for resume_clear_s, else None. Each intrusion adds a log entry {"detected_s",
        "cleared_s" (the first clear read; None while open), "resumed_s" (when update() returned None
        again: cleared_s + resume_clear_s rounded up to a call; None while open), "max_points"}."""
        p = self.params
        if self._first_read_s is None:
            self._first_read_s = float(t_s)
        # reads on a fixed grid t0 + k period_s (not "period_s after the last read", which would
        # drift by up to a physics step per read); the tolerance absorbs k * dt rounding
        next_read_s = self._first_read_s + self._read_index * p.period_s
        if t_s >= next_read_s - 1e-9:
            self._read_index = int(math.floor((t_s - self._first_read_s + 1e-9) / p.period_s)) + 1
            t0 = time.perf_counter()
            n = self.count()
            self.read_wall_s += time.perf_counter() - t0
            self.reads += 1
            self.last_count = n
            if n > p.min_points:
                if self._event is None:
                    self._event = {"detected_s": float(t_s), "cleared_s": None, "resumed_s": None, "max_points": n}
                    self.log.append(self._event)
                self._event["max_points"] = max(self._event["max_points"], n)
                self._clear_since_s = None
            elif self._event is not None and self._clear_since_s is None:
                self._clear_since_s = float(t_s)
        if self._event is None:
            return None
        if self._clear_since_s is not None and t_s - self._clear_since_s >= p.resume_clear_s - 1e-9:
            self._event["cleared_s"] = self._clear_since_s
            self._event["resumed_s"] = float(t_s)
            self._event = None
            self._clear_since_s = None
            return None
        return "hold"

    @property
    def holding(self) -> bool:
        """True while an intrusion is open (detected and not yet clear for resume_clear_s)."""
        return self._event is not None


class Intruder:
    """A kinematic box (mass 0, placed with resetBasePositionAndOrientation) standing in for a
    person's forearm: at start_m (outside the workspace) until t_enter_s, then moving at speed_m_s
    straight to target_m, staying there until t_leave_s, then moving straight back to start_m and
    staying there. Leaving before the target is reached turns it back from where it is.
    Positions are the box centre, world frame, metres; the box is axis-aligned (half_extents_m
    chooses a vertical or a horizontal forearm). Being static, it pushes dynamic bodies it is
    moved into (parts) by penetration recovery; keep its path out of the bin unless that is meant."""

    def __init__(self, world, start_m, target_m, t_enter_s: float, t_leave_s: float, speed_m_s: float = 0.5,
                 half_extents_m=(0.06, 0.06, 0.3), rgba=(0.85, 0.65, 0.5, 1.0)):
        if not speed_m_s > 0:
            raise ValueError("speed_m_s: expected a positive speed")
        if not t_leave_s >= t_enter_s:
            raise ValueError("t_leave_s: expected t_leave_s >= t_enter_s")
        self.world = world
        self.start_m = np.asarray(start_m, dtype=np.float64).reshape(3)
        self.target_m = np.asarray(target_m, dtype=np.float64).reshape(3)
        self.t_enter_s, self.t_leave_s, self.speed_m_s = float(t_enter_s), float(t_leave_s), float(speed_m_s)
        self.half_extents_m = np.asarray(half_extents_m, dtype=np.float64).reshape(3)
        seg = self.target_m - self.start_m
        self._length_m = float(np.linalg.norm(seg))
        self._dir = seg / self._length_m if self._length_m > 0 else np.zeros(3)
        p, cid = world.p, world.client
        half = self.half_extents_m.tolist()
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=cid)
        self.body_id = p.createMultiBody(0.0, col, vis, basePosition=self.start_m.tolist(), physicsClientId=cid)
        self.position_m = self.start_m.copy()

    def _travel_m(self, t_s: float) -> float:
        """Distance along start -> target at time t_s."""
        if t_s <= self.t_enter_s:
            return 0.0
        out_m = min(self._length_m, self.speed_m_s * (min(t_s, self.t_leave_s) - self.t_enter_s))
        if t_s <= self.t_leave_s:
            return out_m
        return max(0.0, out_m - self.speed_m_s * (t_s - self.t_leave_s))

    def position_at(self, t_s: float) -> np.ndarray:
        """(3,) box centre at time t_s, world frame, metres."""
        return self.start_m + self._dir * self._travel_m(t_s)

    def update(self, t_s: float) -> None:
        """Place the box where the schedule has it at simulated time t_s."""
        self.position_m = self.position_at(t_s)
        self.world.p.resetBasePositionAndOrientation(self.body_id, self.position_m.tolist(), [0, 0, 0, 1],
                                                     physicsClientId=self.world.client)

    def min_distance(self, body_id: int, max_distance_m: float = 10.0) -> float:
        """Closest distance (m) between the box and any link of body `body_id` (negative when they
        interpenetrate; inf when farther than max_distance_m)."""
        pts = self.world.p.getClosestPoints(self.body_id, body_id, max_distance_m, physicsClientId=self.world.client)
        return min((float(c[8]) for c in pts), default=math.inf)

    def remove(self) -> None:
        if self.body_id is not None:
            self.world.p.removeBody(self.body_id, physicsClientId=self.world.client)
            self.body_id = None
