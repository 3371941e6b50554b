"""Collision and clearance of a gripper at a grasp and along its approach, against a GraspScene.

A candidate arrives as a *surface frame*: origin on the part's surface where the gripper meets it,
z = approach (into the part), x = closing direction. `check_parallel` turns it into the executed
grasp: it measures the width the jaws must span from the part's points between the fingers,
re-centres the tool centre point on them, lowers it by the deepest free depth (at most
`grasp_depth_m`, never into whatever lies under the fingers), then checks fingers and palm at the
grasp and over the whole approach from the pre-grasp pose (paper 002 eq. 19: T_pre is a pure
translation by `pre_grasp_distance_m` along -z of the grasp frame, so the swept volume of each box
is the box extended along -z). Every point of another label inside a part inflated by
`safety_margin_m` (paper 002: 5 mm; `tip_margin_m` under the fingertips, which may come that close
to whatever the part lies on) is a collision; the target's own points are tested against the
un-inflated fingers, since the jaws are meant to touch it. Depth sensors scatter single points by
millimetres, so a part collides only when at least `min_collision_points` points are inside it,
and the free depth under a finger is the `min_collision_points`-th shallowest point's.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from binpick_cli.grasp.gripper import ParallelJaw, Primitive, Suction
from binpick_cli.grasp.scene import BIN_WALL, GraspScene


@dataclasses.dataclass(frozen=True)
class CheckParams:
    safety_margin_m: float = 0.005
    tip_margin_m: float = 0.002  # below the fingertips, towards the surface the part lies on
    pre_grasp_distance_m: float = 0.10
    finger_clearance_m: float = 0.005  # opening beyond the part's width on each side
    grasp_depth_m: float = 0.02  # deepest the fingertips go below the surface point
    min_grasp_depth_m: float = 0.003  # less finger overlap than this is no grasp
    min_collision_points: int = 3  # fewer scene points inside a part are sensor noise
    top_band_m: float = 0.01  # no target label: the grasped part is what lies this close below the surface point
    clearance_ref_m: float = 0.02  # Q_clear = 1 from this distance to the nearest obstacle

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"{f.name}: expected a non-negative length in metres")
        if self.min_collision_points < 1:
            raise ValueError("min_collision_points: expected an integer >= 1")
        if self.min_grasp_depth_m > self.grasp_depth_m:
            raise ValueError("min_grasp_depth_m: expected at most grasp_depth_m")
        if self.clearance_ref_m <= 0:
            raise ValueError("clearance_ref_m: expected a positive length in metres")


@dataclasses.dataclass(eq=False)
class CheckResult:
    """ok, or a reason (too_wide, too_narrow, empty_grasp, fingers_blocked, collision,
    no_seal...) with detail. T_cam_from_grasp / T_cam_from_pregrasp (4,4): the executed frames;
    width_m the part's measured width, opening_m the jaws' pre-grasp opening; clearance_m the
    distance from the swept gripper to the nearest other point (inf when none is near);
    object_points_grasp (n,3): the part's points between the fingers in the final grasp frame."""

    ok: bool
    reason: str | None = None
    detail: dict[str, Any] = dataclasses.field(default_factory=dict)
    T_cam_from_grasp: np.ndarray | None = None
    T_cam_from_pregrasp: np.ndarray | None = None
    width_m: float | None = None
    opening_m: float | None = None
    clearance_m: float = float("inf")
    object_points_grasp: np.ndarray | None = None
    surface_point_cam: np.ndarray | None = None  # where the gripper meets the part (before lowering)


_EPS_M = 1e-6  # keeps a finger lowered to exactly the margin from touching it


def _translated(T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] = T[:3, 3] + T[:3, :3] @ offset
    return out


def pregrasp(T_cam_from_grasp: np.ndarray, distance_m: float) -> np.ndarray:
    """T_cam_from_pregrasp = T_cam_from_grasp @ Trans(0, 0, -distance_m) (paper 002 eq. 19's T_pre)."""
    return _translated(T_cam_from_grasp, np.array([0.0, 0.0, -distance_m]))


def _in_box(scene: GraspScene, T: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scene points (in frame T) and labels inside the box [lo, hi] (3,) of frame T, in scene order."""
    return scene.in_box(T, lo, hi)


def _first_hit(prims: list[Primitive], pts: np.ndarray, labels: np.ndarray, scene: GraspScene,
               grasp_z_lo: dict[str, float], min_points: int = 1) -> dict[str, Any] | None:
    """The first primitive with at least min_points points inside: which part, hit by which
    label (the deepest-in-approach of them, i.e. the first met), and whether on the approach."""
    for prim in prims:
        inside = prim.contains(pts)
        if inside.sum() >= max(min_points, 1):
            k = int(np.flatnonzero(inside)[np.argmin(pts[inside, 2])])
            phase = "approach" if pts[k, 2] < grasp_z_lo[prim.name] else "grasp"
            return {"part": prim.name, "with": scene.label_name(int(labels[k])), "phase": phase,
                    "point_grasp_m": [float(v) for v in pts[k]]}
    return None


def _out_of_view(scene: GraspScene, T: np.ndarray, prims: list[Primitive]) -> dict[str, Any] | None:
    """An `out_of_view` rejection when a part that goes down to the part (fingers, cup) leaves the
    image: the space there is unknown, not free."""
    for prim in prims:
        if not scene.in_view(T, prim.corners()):
            return {"reason": "out_of_view", "part": prim.name}
    return None


def _clearance(prims: list[Primitive], pts: np.ndarray) -> float:
    if len(pts) == 0:
        return float("inf")
    return float(min(prim.distance(pts).min() for prim in prims))


def check_parallel(scene: GraspScene, gripper: ParallelJaw, T_cam_from_surface: np.ndarray, target: int | None,
                   p: CheckParams) -> CheckResult:
    """Execute-and-check one parallel-jaw candidate (see the module docstring). target: the label of
    the part to grasp (None: the points within top_band_m below the surface point). Two passes:
    width and depth from the points around the jaws only (where most candidates end), then the
    collision checks over the whole swept gripper."""
    L, t, m = gripper.finger_length_m, gripper.finger_thickness_m, p.safety_margin_m
    half_w = gripper.finger_width_m / 2
    # the part's points the closed jaws would squeeze: a labelled target wherever the re-centred
    # jaws can reach it, else the top band between the open fingers; bin walls are never the part
    span = gripper.max_opening_m / 2 if target is None else gripper.max_opening_m
    pts, labels = _in_box(scene, T_cam_from_surface, np.array([-span - t - m, -half_w - m, -L - m]),
                          np.array([span + t + m, half_w + m, p.grasp_depth_m + p.tip_margin_m + m]))
    region = (np.abs(pts[:, 1]) <= half_w) & (np.abs(pts[:, 0]) <= span) & (pts[:, 2] <= p.grasp_depth_m)
    if target is None:
        is_obj = region & (pts[:, 2] >= -p.top_band_m) & (pts[:, 2] <= p.top_band_m) & (labels != BIN_WALL)
    else:
        is_obj = region & (labels == target)
    if not is_obj.any():
        return CheckResult(False, "empty_grasp", {"what": "no part points between the open fingers"})
    x_lo, x_hi = float(pts[is_obj, 0].min()), float(pts[is_obj, 0].max())
    width = x_hi - x_lo
    opening = width + 2 * p.finger_clearance_m
    if opening > gripper.max_opening_m:
        return CheckResult(False, "too_wide", {"width_m": width, "max_opening_m": gripper.max_opening_m}, width_m=width)
    if width < gripper.min_opening_m:
        return CheckResult(False, "too_narrow", {"width_m": width, "min_opening_m": gripper.min_opening_m}, width_m=width)
    centre_x = 0.5 * (x_lo + x_hi)

    def own_of(q: np.ndarray, lab: np.ndarray, dz: float) -> np.ndarray:
        """The part's own points among q (frame shifted by centre_x and lowered by dz)."""
        if target is not None:
            return lab == target
        # no labels: everything between the measured extremes is the part (or lies under it)
        return ((np.abs(q[:, 1]) <= half_w + m) & (q[:, 2] + dz <= p.grasp_depth_m)
                & (q[:, 0] >= x_lo - centre_x - 1e-9) & (q[:, 0] <= x_hi - centre_x + 1e-9) & (lab != BIN_WALL))

    pts = pts - np.array([centre_x, 0.0, 0.0])
    # deepest free depth: the shallowest non-target point under either finger's footprint (inflated)
    h = opening / 2
    under = (np.abs(pts[:, 1]) <= half_w + m) & (np.abs(pts[:, 0]) >= h - m) & (np.abs(pts[:, 0]) <= h + t + m) & (pts[:, 2] > 0)
    under &= ~own_of(pts, labels, 0.0)
    depth = p.grasp_depth_m
    if under.any():
        idx = np.flatnonzero(under)
        nth = min(p.min_collision_points, len(idx)) - 1
        k = int(idx[np.argpartition(pts[idx, 2], nth)[nth]])
        depth = min(depth, float(pts[k, 2]) - p.tip_margin_m - _EPS_M)
        if depth < p.min_grasp_depth_m:
            return CheckResult(False, "fingers_blocked",
                               {"with": scene.label_name(int(labels[k])), "free_depth_m": max(depth, 0.0),
                                "min_grasp_depth_m": p.min_grasp_depth_m}, width_m=width)
    T_grasp = _translated(T_cam_from_surface, np.array([centre_x, 0.0, depth]))
    prims = list(gripper.primitives(opening))
    grasp_z_lo = {pr.name: pr.lo[2] for pr in prims}
    swept = [pr.swept(p.pre_grasp_distance_m) for pr in prims]
    # second pass: every point the swept gripper, inflated, or Q_clear's reach can meet
    corners = np.concatenate([s.corners() for s in swept])
    grow = m + p.clearance_ref_m
    pts, labels = _in_box(scene, T_grasp, corners.min(axis=0) - grow,
                          np.array([*(corners.max(axis=0)[:2] + grow), p.tip_margin_m + p.clearance_ref_m]))
    own = own_of(pts, labels, depth)
    others = ~own
    hit = _first_hit([s.inflated(m, p.tip_margin_m) for s in swept], pts[others], labels[others], scene, grasp_z_lo,
                     p.min_collision_points)
    if hit is None and own.any():
        hit = _first_hit(swept, pts[own], labels[own], scene, grasp_z_lo, p.min_collision_points)
    if hit is None and target is not None:
        # another part between the jaws would be squeezed too
        between = gripper.closing_region(opening).contains(pts) & others
        if between.sum() >= p.min_collision_points:
            k = int(np.flatnonzero(between)[0])
            hit = {"part": "closing_region", "with": scene.label_name(int(labels[k])), "phase": "grasp",
                   "point_grasp_m": [float(v) for v in pts[k]]}
    if hit is None:
        hit = _out_of_view(scene, T_grasp, prims[:2])
    res = CheckResult(hit is None, None if hit is None else hit.pop("reason", "collision"), hit or {}, T_grasp,
                      pregrasp(T_grasp, p.pre_grasp_distance_m), width, opening)
    res.surface_point_cam = T_grasp[:3, 3] - T_grasp[:3, 2] * depth
    if hit is None:
        # the surface under the fingertips is held off by tip_margin_m; Q_clear is about the
        # neighbours and walls beside the jaws and along the approach
        res.clearance_m = _clearance(swept, pts[others & (pts[:, 2] <= 0.0)])
    closing = gripper.closing_region(opening).contains(pts)
    if target is not None:
        obj_now = closing & (labels == target)
    else:
        obj_now = closing & (np.abs(pts[:, 2] + depth) <= p.top_band_m) & (labels != BIN_WALL)
    res.object_points_grasp = pts[obj_now]
    if res.ok and not obj_now.any():
        # the part seen between the open jaws is not between them once centred and lowered (a thin
        # ridge at the band's edge): there is nothing to squeeze
        return CheckResult(False, "empty_grasp", {"what": "no part points between the fingers at the grasp"},
                           T_grasp, res.T_cam_from_pregrasp, width, opening)
    return res


def check_suction(scene: GraspScene, gripper: Suction, T_cam_from_contact: np.ndarray, seal_tolerance_m: float,
                  p: CheckParams, target: int | None = None) -> CheckResult:
    """Collision of the cup and body at the contact and along the approach. The cup's lip sits on
    the surface, so points within seal_tolerance_m + margin of the contact plane under the cup are
    the sealed patch, not obstacles; the target's own points (label `target`) are tested against
    the un-inflated body and the cup's part at least max(2 x seal_tolerance_m, half the cup's
    height) off the contact plane: below that the seal check judged the target's surface, depth
    noise included."""
    m = p.safety_margin_m
    cup, body = gripper.primitives()
    others_cup = dataclasses.replace(cup, hi=(cup.hi[0], cup.hi[1], -(seal_tolerance_m + m)))
    own_cup = dataclasses.replace(cup, hi=(cup.hi[0], cup.hi[1], -max(2 * seal_tolerance_m, gripper.cup_height_m / 2)))
    grasp_z_lo = {pr.name: pr.lo[2] for pr in (cup, body)}
    reach = max(gripper.cup_diameter_m, gripper.body_diameter_m) / 2 + m + p.clearance_ref_m
    behind = gripper.cup_height_m + gripper.body_length_m + p.pre_grasp_distance_m + m + p.clearance_ref_m
    pts, labels = _in_box(scene, T_cam_from_contact, np.array([-reach, -reach, -behind]),
                          np.array([reach, reach, seal_tolerance_m + m + p.clearance_ref_m]))
    own = labels == target if target is not None else np.zeros(len(pts), bool)
    swept_others = [pr.swept(p.pre_grasp_distance_m) for pr in (others_cup, body)]
    hit = _first_hit([s.inflated(m) for s in swept_others], pts[~own], labels[~own], scene, grasp_z_lo,
                     p.min_collision_points)
    if hit is None and own.any():
        swept_own = [pr.swept(p.pre_grasp_distance_m) for pr in (own_cup, body)]
        hit = _first_hit(swept_own, pts[own], labels[own], scene, grasp_z_lo, p.min_collision_points)
    if hit is None and target is not None:
        # another part (or a wall) under the lip: the cup would straddle it
        under = (~own & (np.hypot(pts[:, 0], pts[:, 1]) <= cup.radius_m)
                 & (np.abs(pts[:, 2]) <= seal_tolerance_m + m))
        if under.sum() >= p.min_collision_points:
            k = int(np.flatnonzero(under)[0])
            hit = {"part": "cup_lip", "with": scene.label_name(int(labels[k])), "phase": "grasp",
                   "point_grasp_m": [float(v) for v in pts[k]]}
    if hit is None:
        hit = _out_of_view(scene, T_cam_from_contact, [cup])
    res = CheckResult(hit is None, None if hit is None else hit.pop("reason", "collision"), hit or {},
                      T_cam_from_contact.copy(), pregrasp(T_cam_from_contact, p.pre_grasp_distance_m))
    res.surface_point_cam = T_cam_from_contact[:3, 3].copy()
    if hit is None:
        above = (pts[:, 2] < -(seal_tolerance_m + m)) & ~own
        res.clearance_m = _clearance(swept_others, pts[above])
    return res
