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
and the free depth under a finger is the `min_collision_points`-th shallowest point's. A finger (or the
cup) that the camera would not see at the grasp is `out_of_view` before any collision test: there
the depth shows nothing, so no test could clear it.

`check_parallel_many` / `check_suction_many` check a batch of candidates in one compiled call,
its candidates on every core (each writes only its own outputs: the results are those of one
call each, whatever the thread count); `check_parallel` / `check_suction` are a batch of one.
`check_parallel_batch` is check_parallel_many's outcome read per candidate: a rejected one's
reason and detail without a CheckResult.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numba
import numpy as np

from binpick_cli.grasp.gripper import ParallelJaw, Suction
from binpick_cli.grasp.scene import BIN_WALL, GraspScene, _crop_any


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
    object_points_grasp (n,3): the part's points between the fingers in the final grasp frame
    (a feasible parallel-jaw grasp; see check_parallel_many)."""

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


def _pregrasps(Ts_cam_from_grasp: np.ndarray, distance_m: float) -> np.ndarray:
    """pregrasp of each of the frames (n,4,4), along each frame's own z (the batched checks')."""
    Tp = Ts_cam_from_grasp.copy()
    Tp[:, :3, 3] = Ts_cam_from_grasp[:, :3, 3] + Ts_cam_from_grasp[:, :3, 2] * -distance_m
    return Tp


_PARTS = ("finger_1", "finger_2", "palm", "closing_region")
# kernel verdicts of check_parallel's two passes
_OK, _EMPTY, _TOO_WIDE, _TOO_NARROW, _BLOCKED, _HIT = range(6)
_NO_TARGET = np.iinfo(np.int32).min


@functools.lru_cache(maxsize=32)  # every candidate of a run asks with the same parameters
def _kernel_params(p: CheckParams) -> np.ndarray:
    """The kernels' `c` array (read-only): (safety_margin, tip_margin, pre_grasp_distance,
    finger_clearance, grasp_depth, min_grasp_depth, min_collision_points, top_band,
    clearance_ref), metres."""
    c = np.array([p.safety_margin_m, p.tip_margin_m, p.pre_grasp_distance_m, p.finger_clearance_m, p.grasp_depth_m,
                  p.min_grasp_depth_m, p.min_collision_points, p.top_band_m, p.clearance_ref_m])
    c.flags.writeable = False
    return c


@functools.lru_cache(maxsize=32)
def _jaw_params(gripper: ParallelJaw) -> np.ndarray:
    """The jaw kernels' `g` array (read-only): (max_opening, min_opening, finger_length,
    finger_width, finger_thickness, palm_width, palm_depth, palm_height), metres."""
    g = np.array([gripper.max_opening_m, gripper.min_opening_m, gripper.finger_length_m, gripper.finger_width_m,
                  gripper.finger_thickness_m, gripper.palm_width_m, gripper.palm_depth_m, gripper.palm_height_m])
    g.flags.writeable = False
    return g


@numba.njit(cache=True)
def _own(x, y, z, lab, dz, target, half_w, m, grasp_depth, x_lo_c, x_hi_c):  # pragma: no cover - compiled
    """own_of in check_parallel: the target's label, or (no target) the points between the
    measured extremes (x_lo_c, x_hi_c, already shifted by the centre) that are not bin wall."""
    if target != _NO_TARGET:
        return lab == target
    return (abs(y) <= half_w + m and z + dz <= grasp_depth and x >= x_lo_c - 1e-9 and x <= x_hi_c + 1e-9
            and lab != BIN_WALL)


@numba.njit(cache=True)
def _jaw_pass1(grid, labels, T, target, g, c, own_grid):  # pragma: no cover - compiled
    """Width, centring and free depth (check_parallel's first pass). g: (max_opening, min_opening,
    finger_length, finger_width, finger_thickness, palm_width, palm_depth, palm_height); c:
    _kernel_params; own_grid: the PointGrid arrays of the target's points alone (any grid without
    a target). Returns (verdict, width, opening, centre_x, depth, x_lo, x_hi, label of the
    blocking point).

    The points are those in the box [±(span + t + m), ±(half_w + m), -L - m .. grasp_depth +
    tip + m] of the surface frame. With a target, its extremes come from its own grid, and the
    points under the fingers from crops of the two finger slots alone (about a tenth of the
    points of the whole box; the same points, and ties broken by scene index as the box's
    ascending crop did)."""
    L, t, m = g[2], g[4], c[0]
    half_w = g[3] / 2
    span = g[0] / 2 if target == _NO_TARGET else g[0]
    lo = np.array([-span - t - m, -half_w - m, -L - m])
    hi = np.array([span + t + m, half_w + m, c[4] + c[1] + m])
    x_lo, x_hi, found = np.inf, -np.inf, False
    if target == _NO_TARGET:
        # unsorted: the extremes are order-free and the blocking point below breaks ties by index
        idx, q = _crop_any(grid, T, lo, hi)
        for i in range(len(idx)):
            x, y, z = q[i, 0], q[i, 1], q[i, 2]
            lab = labels[idx[i]]
            if (abs(y) <= half_w and abs(x) <= span and z <= c[4] and z >= -c[7] and z <= c[7]
                    and lab != BIN_WALL):
                found = True
                x_lo = min(x_lo, x)
                x_hi = max(x_hi, x)
    else:
        _, q = _crop_any(own_grid, T, np.array([-span, -half_w, lo[2]]), np.array([span, half_w, c[4]]))
        for i in range(len(q)):
            found = True
            x_lo = min(x_lo, q[i, 0])
            x_hi = max(x_hi, q[i, 0])
    if not found:
        return _EMPTY, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0
    width = x_hi - x_lo
    opening = width + 2 * c[3]
    if opening > g[0]:
        return _TOO_WIDE, width, opening, 0.0, 0.0, x_lo, x_hi, 0
    if width < g[1]:
        return _TOO_NARROW, width, opening, 0.0, 0.0, x_lo, x_hi, 0
    centre_x = 0.5 * (x_lo + x_hi)
    h = opening / 2
    if target != _NO_TARGET:
        # the fingers' slots h - m <= |x - centre_x| <= h + t + m within the box, a hair wider (the
        # exact test below decides), as one crop where they meet
        eps = 1e-9
        a_lo, a_hi = max(centre_x + h - m, lo[0]) - eps, min(centre_x + h + t + m, hi[0]) + eps
        b_lo, b_hi = max(centre_x - h - t - m, lo[0]) - eps, min(centre_x - h + m, hi[0]) + eps
        zlo = max(0.0, lo[2])
        # unsorted: the blocking point below is chosen by depth, then scene index
        if b_hi >= a_lo:
            idx, q = _crop_any(grid, T, np.array([b_lo, lo[1], zlo]), np.array([a_hi, hi[1], hi[2]]))
            ib, qb = idx[:0], q[:0]
        else:
            idx, q = _crop_any(grid, T, np.array([a_lo, lo[1], zlo]), np.array([a_hi, hi[1], hi[2]]))
            ib, qb = _crop_any(grid, T, np.array([b_lo, lo[1], zlo]), np.array([b_hi, hi[1], hi[2]]))
    else:
        ib, qb = idx[:0], q[:0]
    zs = np.empty(len(idx) + len(ib))
    ks = np.empty(len(idx) + len(ib), np.int64)
    nu = _under_fingers(idx, q, labels, lo, hi, centre_x, h, t, m, half_w, target, c, x_lo, x_hi, zs, ks, 0)
    nu = _under_fingers(ib, qb, labels, lo, hi, centre_x, h, t, m, half_w, target, c, x_lo, x_hi, zs, ks, nu)
    depth = c[4]
    blocker = 0
    if nu > 0:
        nth = min(int(c[6]), nu) - 1
        sel = _nth_by_depth(zs[:nu], ks[:nu], nth)
        blocker = labels[ks[sel]]
        depth = min(depth, zs[sel] - c[1] - _EPS_M)
        if depth < c[5]:
            return _BLOCKED, width, opening, centre_x, depth, x_lo, x_hi, blocker
    return _OK, width, opening, centre_x, depth, x_lo, x_hi, blocker


@numba.njit(cache=True)
def _under_fingers(idx, q, labels, lo, hi, centre_x, h, t, m, half_w, target, c, x_lo, x_hi, zs, ks, nu
                   ):  # pragma: no cover - compiled
    """Pass 1's points under the fingers among a crop (idx, q): inside the box [lo, hi] (the
    slots' crops are a hair wider), in a finger's inflated footprint, below the surface point, not
    the part's own; their depth and scene index appended to zs, ks from nu on. Returns the new nu."""
    for i in range(len(idx)):
        x0, y, z = q[i, 0], q[i, 1], q[i, 2]
        if not (x0 >= lo[0] and x0 <= hi[0] and y >= lo[1] and y <= hi[1] and z >= lo[2] and z <= hi[2]):
            continue
        x = x0 - centre_x
        lab = labels[idx[i]]
        if (abs(y) <= half_w + m and abs(x) >= h - m and abs(x) <= h + t + m and z > 0
                and not _own(x, y, z, lab, 0.0, target, half_w, m, c[4], x_lo - centre_x, x_hi - centre_x)):
            zs[nu] = z
            ks[nu] = idx[i]
            nu += 1
    return nu


@numba.njit(cache=True)
def _nth_by_depth(zs, ks, nth):  # pragma: no cover - compiled
    """The position in zs (n,) of the nth (0-based) point ordered by depth, ties by scene index ks
    (n,): the nth smallest (z, k) pair, kept among the nth + 1 smallest in one pass (nth is
    min_collision_points - 1, a handful)."""
    best = np.empty(nth + 1, np.int64)
    m = 0
    for i in range(len(zs)):
        # insert i into best[:m] (sorted by (z, k)) when it is among the nth + 1 smallest so far
        if m == nth + 1:
            j = best[nth]
            if not (zs[i] < zs[j] or (zs[i] == zs[j] and ks[i] < ks[j])):
                continue
            m -= 1
        at = m
        while at > 0 and (zs[i] < zs[best[at - 1]] or (zs[i] == zs[best[at - 1]] and ks[i] < ks[best[at - 1]])):
            best[at] = best[at - 1]
            at -= 1
        best[at] = i
        m += 1
    return best[nth]


@numba.njit(cache=True)
def _jaw_pass2(grid, labels, T, target, g, c, opening, depth, x_lo_c, x_hi_c, want_obj):  # pragma: no cover - compiled
    """check_parallel's second pass at the executed grasp T (its frame already centred and
    lowered). Returns (verdict, part index into _PARTS, label, approach?, point (3,),
    clearance, how many of the part's points lie between the fingers, those points (k,3) in
    scene order when want_obj, else (0,3)).

    One pass over the crop gathers every test's figures; the verdict then takes them in the
    order of precedence: the others against the inflated swept parts (tip_margin under the
    fingertips), then the target's own points against the bare ones (the first part with
    enough points inside reports its deepest-in-approach point, ties by scene index), then
    another part between the jaws, else the clearance to the swept parts of the others beside
    the jaws and along the approach (z <= 0)."""
    L, t, m, tip, pre, ref = g[2], g[4], c[0], c[1], c[2], c[8]
    half_w = w = g[3] / 2
    h = opening / 2
    # fingers and palm at the grasp (grasp_z_lo is each part's z low end there), swept back to
    # the pre-grasp pose along -z
    box = np.empty((3, 2, 3))
    box[0, 0, 0], box[0, 0, 1], box[0, 0, 2] = -h - t, -w, -L
    box[0, 1, 0], box[0, 1, 1], box[0, 1, 2] = -h, w, 0.0
    box[1, 0, 0], box[1, 0, 1], box[1, 0, 2] = h, -w, -L
    box[1, 1, 0], box[1, 1, 1], box[1, 1, 2] = h + t, w, 0.0
    box[2, 0, 0], box[2, 0, 1], box[2, 0, 2] = -g[5] / 2, -g[6] / 2, -L - g[7]
    box[2, 1, 0], box[2, 1, 1], box[2, 1, 2] = g[5] / 2, g[6] / 2, -L
    z_lo = np.empty(3)
    for b in range(3):
        z_lo[b] = box[b, 0, 2]
        box[b, 0, 2] = box[b, 0, 2] - pre
    grow = m + ref
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = min(box[0, 0, a], box[1, 0, a], box[2, 0, a]) - grow
    hi[0] = max(box[0, 1, 0], box[1, 1, 0], box[2, 1, 0]) + grow
    hi[1] = max(box[0, 1, 1], box[1, 1, 1], box[2, 1, 1]) + grow
    # nothing below the inflated fingertips (z > tip) enters a test: the part's surface under
    # them would be most of the crop
    hi[2] = tip
    # unsorted: everything below is order-free or breaks ties by the scene index
    idx, q = _crop_any(grid, T, lo, hi)
    n = len(idx)
    min_pts = max(int(c[6]), 1)
    count = np.zeros(6, np.int64)  # (others, own) x (finger 1, finger 2, palm)
    best = np.full(6, -1, np.int64)
    between, first = 0, -1
    k = 0
    obj_at = np.empty(n if want_obj else 0, np.int64)
    # the others beside the jaws and along the approach (z <= 0): their clearance is measured only
    # once no test failed (most candidates that reach this pass collide)
    near_at = np.empty(n, np.int64)
    n_near = 0
    for i in range(n):
        x, y, z = q[i, 0], q[i, 1], q[i, 2]
        lab = labels[idx[i]]
        own = _own(x, y, z, lab, depth, target, half_w, m, c[4], x_lo_c, x_hi_c)
        closing = z >= -L and z <= 0.0 and x >= -h and x <= h and y >= -w and y <= w
        # the part's points between the fingers: their count decides empty_grasp, the points
        # themselves are kept only when asked (want_obj)
        if closing and ((target != _NO_TARGET and lab == target)
                        or (target == _NO_TARGET and abs(z + depth) <= c[7] and lab != BIN_WALL)):
            if want_obj:
                obj_at[k] = i
            k += 1
        if closing and not own and target != _NO_TARGET:
            between += 1
            if first < 0 or idx[i] < idx[first]:
                first = i
        for bx in range(3):
            if own:
                inside = (z >= box[bx, 0, 2] and z <= box[bx, 1, 2] and x >= box[bx, 0, 0] and x <= box[bx, 1, 0]
                          and y >= box[bx, 0, 1] and y <= box[bx, 1, 1])
            else:
                inside = (z >= box[bx, 0, 2] - m and z <= box[bx, 1, 2] + tip and x >= box[bx, 0, 0] - m
                          and x <= box[bx, 1, 0] + m and y >= box[bx, 0, 1] - m and y <= box[bx, 1, 1] + m)
            if inside:
                j = 3 * own + bx
                count[j] += 1
                e = best[j]
                if e < 0 or z < q[e, 2] or (z == q[e, 2] and idx[i] < idx[e]):
                    best[j] = i
        if not own and z <= 0.0:
            near_at[n_near] = i
            n_near += 1
    obj = np.empty((k if want_obj else 0, 3))
    if want_obj:
        obj_at = obj_at[:k][np.argsort(idx[obj_at[:k]])]  # in scene order
        for j in range(k):
            obj[j] = q[obj_at[j]]
    for j in range(6):
        if count[j] >= min_pts:
            e = best[j]
            return (_HIT, j % 3, labels[idx[e]], q[e, 2] < z_lo[j % 3], q[e].copy(), np.inf, k, obj)
    if target != _NO_TARGET and between >= int(c[6]):
        return (_HIT, 3, labels[idx[first]], False, q[first].copy(), np.inf, k, obj)
    clear2 = np.inf
    for i in near_at[:n_near]:
        x, y, z = q[i, 0], q[i, 1], q[i, 2]
        for bx in range(3):
            dx = max(max(box[bx, 0, 0] - x, x - box[bx, 1, 0]), 0.0)
            dy = max(max(box[bx, 0, 1] - y, y - box[bx, 1, 1]), 0.0)
            dz = max(max(box[bx, 0, 2] - z, z - box[bx, 1, 2]), 0.0)
            clear2 = min(clear2, dx * dx + dy * dy + dz * dz)
    # sqrt is monotonic (and correctly rounded): the smallest distance is the root of the smallest square
    return (_OK, -1, 0, False, np.zeros(3), np.sqrt(clear2), k, obj)


_OUT_OF_VIEW, _EMPTY_AT_GRASP = 6, 7  # check_parallel_many's verdicts beyond the passes'


@numba.njit(cache=True)
def _box_in_view(T, lo, hi, K, hw):  # pragma: no cover - compiled
    """Whether the 8 corners of the box [lo, hi] (3,) of frame T project inside the image of
    hw = (rows, cols) in front of the camera (beyond the image the depth says nothing, so a
    gripper part there is checked against nothing); True when hw[0] < 0 (no camera)."""
    if hw[0] < 0:
        return True
    for bits in range(8):
        x = hi[0] if bits & 4 else lo[0]
        y = hi[1] if bits & 2 else lo[1]
        z = hi[2] if bits & 1 else lo[2]
        cx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        cy = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        cz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        if not cz > 1e-3:
            return False
        w = K[2, 0] * cx + K[2, 1] * cy + K[2, 2] * cz
        u = (K[0, 0] * cx + K[0, 1] * cy + K[0, 2] * cz) / w
        v = (K[1, 0] * cx + K[1, 1] * cy + K[1, 2] * cz) / w
        if not (u >= -0.5 and u <= hw[1] - 0.5 and v >= -0.5 and v <= hw[0] - 0.5):
            return False
    return True


@numba.njit(cache=True)
def _verdict_arrays(n):  # pragma: no cover - compiled
    """The batched checks' outputs for n candidates: verdict (0), part (-1), label (0), approach
    (False), point (3,) (zeros)."""
    return (np.zeros(n, np.int64), np.full(n, -1, np.int64), np.zeros(n, np.int64), np.zeros(n, np.bool_),
            np.zeros((n, 3)))


@numba.njit(cache=True, parallel=True)
def _jaw_many(grid, labels, Ts, target, g, c, own_grid, K, hw):  # pragma: no cover - compiled
    """Pass 1 of check_parallel for each surface frame Ts[i] (n,4,4), then for those it passes
    the fingers' in-view test at the executed grasp and pass 2 (the frames on every core).
    Returns (verdict (n,), part (n,), label (n,), approach (n,), values (n,8): width, opening,
    centre_x, depth, clearance, the part's points between the fingers at the grasp (their count;
    0 where pass 2 did not run), the measured extremes x_lo, x_hi relative to centre_x; point
    (n,3); T_cam_from_grasp (n,4,4))."""
    n = Ts.shape[0]
    verdict, part, label, approach, point = _verdict_arrays(n)
    vals = np.zeros((n, 8))
    Tg = np.zeros((n, 4, 4))
    L, t, w = g[2], g[4], g[3] / 2
    for i in numba.prange(n):
        T = Ts[i]
        v, width, opening, cx, depth, x_lo, x_hi, blocker = _jaw_pass1(grid, labels, T, target, g, c, own_grid)
        vals[i, 0], vals[i, 1], vals[i, 2], vals[i, 3], vals[i, 4] = width, opening, cx, depth, np.inf
        vals[i, 6], vals[i, 7] = x_lo - cx, x_hi - cx
        label[i] = blocker
        verdict[i] = v
        if v != _OK:
            continue
        G = T.copy()
        for r in range(3):
            G[r, 3] = T[r, 3] + (T[r, 0] * cx + T[r, 1] * 0.0 + T[r, 2] * depth)
        Tg[i] = G
        # a finger the camera does not see is checked against nothing: no collision test can clear
        # it (and the test is the most costly part: it goes first)
        h = opening / 2
        if not _box_in_view(G, np.array([-h - t, -w, -L]), np.array([-h, w, 0.0]), K, hw):
            verdict[i], part[i] = _OUT_OF_VIEW, 0
            continue
        if not _box_in_view(G, np.array([h, -w, -L]), np.array([h + t, w, 0.0]), K, hw):
            verdict[i], part[i] = _OUT_OF_VIEW, 1
            continue
        v, pt, lab, appr, p3, clear, k, _ = _jaw_pass2(grid, labels, G, target, g, c, opening, depth, x_lo - cx,
                                                       x_hi - cx, False)
        vals[i, 5] = k
        if v == _HIT:
            verdict[i], part[i], label[i], approach[i] = _HIT, pt, lab, appr
            point[i] = p3
        elif k == 0:
            verdict[i] = _EMPTY_AT_GRASP
        else:
            vals[i, 4] = clear
    return verdict, part, label, approach, vals, point, Tg


@numba.njit(cache=True)
def _jaw_points(grid, labels, Tg, target, g, c, vals):  # pragma: no cover - compiled
    """The part's points between the fingers (k,3) at each executed grasp Tg (m,4,4) (pass 2
    again, for the callers that look at them; vals: _jaw_many's rows of them), concatenated;
    starts (m + 1,) their slices."""
    m = Tg.shape[0]
    starts = np.zeros(m + 1, np.int64)
    parts = []
    for i in range(m):
        o = _jaw_pass2(grid, labels, Tg[i], target, g, c, vals[i, 1], vals[i, 3], vals[i, 6], vals[i, 7], True)[7]
        parts.append(o)
        starts[i + 1] = starts[i] + len(o)
    obj = np.empty((starts[m], 3))
    for i in range(m):
        obj[starts[i]:starts[i + 1]] = parts[i]
    return obj, starts


def _camera(scene: GraspScene) -> tuple[np.ndarray, np.ndarray]:
    """The kernels' (K (3,3), (rows, cols)) of the scene's camera; rows -1 when it has none."""
    if scene.K is None or scene.image_shape is None:
        return np.eye(3), np.array([-1, -1], np.int64)
    return np.ascontiguousarray(scene.K, np.float64), np.array(scene.image_shape, np.int64)


def check_parallel(scene: GraspScene, gripper: ParallelJaw, T_cam_from_surface: np.ndarray, target: int | None,
                   p: CheckParams) -> CheckResult:
    """Execute-and-check one parallel-jaw candidate (see the module docstring). target: the label of
    the part to grasp (None: the points within top_band_m below the surface point). Two passes:
    width and depth from the points around the jaws only (where most candidates end), then the
    collision checks over the whole swept gripper (compiled: numpy's per-call cost dominated)."""
    return check_parallel_many(scene, gripper, np.asarray(T_cam_from_surface, np.float64)[None], target, p,
                               with_points=True)[0]


def check_parallel_many(scene: GraspScene, gripper: ParallelJaw, Ts_cam_from_surface: np.ndarray, target: int | None,
                        p: CheckParams, with_points: bool = False) -> list[CheckResult]:
    """check_parallel of each surface frame (n,4,4), all with the same target, in one compiled
    call (a candidate's own cost is a few microseconds, so the per-call overhead dominated).
    object_points_grasp is filled only with_points, for the feasible candidates (it costs pass 2
    again); otherwise it is None."""
    checks = check_parallel_batch(scene, gripper, Ts_cam_from_surface, target, p, with_points)
    return [checks.result(i) for i in range(len(checks))]


class JawChecks:
    """check_parallel_many's outcome for n surface frames, read per candidate: `rejection(i)` is
    (reason, detail, width_m) for a rejected one (None: feasible), without the CheckResult that
    `result(i)` builds (most candidates are rejected, and their caller wants only these)."""

    __slots__ = ("verdict", "part", "label", "approach", "vals", "point", "Tg", "Tp", "surface_cam", "objects",
                 "scene", "max_opening_m", "min_opening_m", "min_grasp_depth_m")

    def __init__(self, scene: GraspScene, gripper: ParallelJaw, p: CheckParams, verdict: np.ndarray, part: np.ndarray,
                 label: np.ndarray, approach: np.ndarray, vals: np.ndarray, point: np.ndarray, Tg: np.ndarray,
                 objects: dict[int, np.ndarray]):
        # whole-batch conversions: a candidate's own share of the reading is a few microseconds
        self.verdict, self.part, self.label = verdict.tolist(), part.tolist(), label.tolist()
        self.approach, self.vals, self.point = approach.tolist(), vals[:, :5].tolist(), point
        self.Tg, self.objects, self.scene = Tg, objects, scene
        self.Tp = _pregrasps(Tg, p.pre_grasp_distance_m)
        self.surface_cam = Tg[:, :3, 3] - Tg[:, :3, 2] * vals[:, 3:4]
        self.max_opening_m, self.min_opening_m = gripper.max_opening_m, gripper.min_opening_m
        self.min_grasp_depth_m = p.min_grasp_depth_m

    def __len__(self) -> int:
        return len(self.verdict)

    def rejection(self, i: int) -> tuple[str, dict[str, Any], float | None] | None:
        v = self.verdict[i]
        if v == _OK:
            return None
        width, _, _, depth, _ = self.vals[i]
        if v == _EMPTY:
            return "empty_grasp", {"what": "no part points between the open fingers"}, None
        if v == _TOO_WIDE:
            return "too_wide", {"width_m": width, "max_opening_m": self.max_opening_m}, width
        if v == _TOO_NARROW:
            return "too_narrow", {"width_m": width, "min_opening_m": self.min_opening_m}, width
        if v == _BLOCKED:
            return "fingers_blocked", {"with": self.scene.label_name(self.label[i]), "free_depth_m": max(depth, 0.0),
                                       "min_grasp_depth_m": self.min_grasp_depth_m}, width
        if v == _EMPTY_AT_GRASP:
            # the part seen between the open jaws is not between them once centred and lowered (a
            # thin ridge at the band's edge): there is nothing to squeeze
            return "empty_grasp", {"what": "no part points between the fingers at the grasp"}, width
        if v == _HIT:
            return "collision", {"part": _PARTS[self.part[i]], "with": self.scene.label_name(self.label[i]),
                                 "phase": "approach" if self.approach[i] else "grasp",
                                 "point_grasp_m": self.point[i].tolist()}, width
        return "out_of_view", {"part": _PARTS[self.part[i]]}, width

    def result(self, i: int) -> CheckResult:
        v = self.verdict[i]
        width, opening, _, _, clearance = self.vals[i]
        rej = self.rejection(i)
        if v in (_EMPTY, _TOO_WIDE, _TOO_NARROW, _BLOCKED):
            return CheckResult(False, rej[0], rej[1], width_m=rej[2])  # type: ignore[index]
        if v == _EMPTY_AT_GRASP:
            return CheckResult(False, rej[0], rej[1], self.Tg[i], self.Tp[i], width, opening)  # type: ignore[index]
        if rej is None:
            # the surface under the fingertips is held off by tip_margin_m; Q_clear is about the
            # neighbours and walls beside the jaws and along the approach
            res = CheckResult(True, None, {}, self.Tg[i], self.Tp[i], width, opening, clearance)
        else:
            res = CheckResult(False, rej[0], rej[1], self.Tg[i], self.Tp[i], width, opening)
        res.surface_point_cam = self.surface_cam[i]
        res.object_points_grasp = self.objects.get(i)
        return res


def check_parallel_batch(scene: GraspScene, gripper: ParallelJaw, Ts_cam_from_surface: np.ndarray, target: int | None,
                         p: CheckParams, with_points: bool = False) -> JawChecks:
    """check_parallel_many's kernel outcome, read per candidate (JawChecks)."""
    Ts = np.ascontiguousarray(np.asarray(Ts_cam_from_surface, np.float64).reshape(-1, 4, 4))
    grid = scene._grid  # type: ignore[attr-defined]
    n = len(Ts)
    if len(grid.points) == 0:
        verdict, part, label, approach, point = np.full(n, _EMPTY), np.full(n, -1), np.zeros(n, np.int64), \
            np.zeros(n, bool), np.zeros((n, 3))
        return JawChecks(scene, gripper, p, verdict, part, label, approach, np.zeros((n, 8)), point,
                         np.zeros((n, 4, 4)), {})
    tgt = _NO_TARGET if target is None else int(target)
    own_grid = grid if target is None else scene.label_grid(tgt)
    g, c = _jaw_params(gripper), _kernel_params(p)
    verdict, part, label, approach, vals, point, Tg = _jaw_many(grid.arrays, scene.labels, Ts, tgt, g, c,
                                                                own_grid.arrays, *_camera(scene))
    objects: dict[int, np.ndarray] = {}
    reached = np.flatnonzero(verdict == _OK)
    if with_points and len(reached):
        obj, starts = _jaw_points(grid.arrays, scene.labels, np.ascontiguousarray(Tg[reached]), tgt, g, c,
                                  np.ascontiguousarray(vals[reached]))
        objects = {int(i): obj[starts[k]:starts[k + 1]] for k, i in enumerate(reached)}
    return JawChecks(scene, gripper, p, verdict, part, label, approach, vals, point, Tg, objects)


@numba.njit(cache=True)
def _cup_check(grid, labels, T, target, g, c):  # pragma: no cover - compiled
    """check_suction's tests. g: (cup radius, cup height, body radius, body length, seal
    tolerance); c as check_parallel's. Returns (verdict, part: 0 cup, 1 body, 2 cup_lip, label,
    approach?, point (3,), clearance)."""
    r, h, rb, bl, tol = g[0], g[1], g[2], g[3], g[4]
    m, pre, ref = c[0], c[2], c[8]
    reach = max(r, rb) + m + ref
    behind = h + bl + pre + m + ref
    # unsorted: everything below is order-free or breaks ties by the scene index
    # nothing more than tol + m below the contact plane enters a test (the target's surface there
    # would be most of the crop)
    idx, q = _crop_any(grid, T, np.array([-reach, -reach, -behind]), np.array([reach, reach, tol + m]))
    n = len(idx)
    lab = np.empty(n, np.int64)
    own = np.empty(n, np.bool_)
    for i in range(n):
        lab[i] = labels[idx[i]]
        own[i] = target != _NO_TARGET and lab[i] == target
    # cylinders about z, swept back to the pre-grasp pose: (radius, z lo, z hi) for the others
    # (the cup stops short of the sealed patch) and for the target's own points (further short:
    # below that the seal fit judged the surface)
    cyl = np.empty((2, 2, 3))
    cyl[0, 0, 0], cyl[0, 0, 1], cyl[0, 0, 2] = r, -h - pre, -(tol + m)
    cyl[1, 0, 0], cyl[1, 0, 1], cyl[1, 0, 2] = rb, -h - bl - pre, -h
    cyl[0, 1, 0], cyl[0, 1, 1], cyl[0, 1, 2] = r, -h - pre, -max(2 * tol, h / 2)
    cyl[1, 1, 0], cyl[1, 1, 1], cyl[1, 1, 2] = rb, -h - bl - pre, -h
    z_lo = np.array([-h, -h - bl])
    min_pts = max(int(c[6]), 1)
    for pass_own in range(2):
        for b in range(2):
            rr, lo, hi = cyl[b, pass_own, 0], cyl[b, pass_own, 1], cyl[b, pass_own, 2]
            if pass_own == 0:  # the others against the parts inflated by the margin
                rr, lo, hi = rr + m, lo - m, hi + m
            count, best = 0, -1
            for i in range(n):
                if own[i] != (pass_own == 1):
                    continue
                if q[i, 2] >= lo and q[i, 2] <= hi and q[i, 0] ** 2 + q[i, 1] ** 2 <= rr ** 2:
                    count += 1
                    if best < 0 or q[i, 2] < q[best, 2] or (q[i, 2] == q[best, 2] and idx[i] < idx[best]):
                        best = i
            if count >= min_pts:
                return 1, b, lab[best], q[best, 2] < z_lo[b], q[best].copy(), np.inf
    if target != _NO_TARGET:
        # another part (or a wall) under the lip: the cup would straddle it
        count, first = 0, -1
        for i in range(n):
            if not own[i] and math.hypot(q[i, 0], q[i, 1]) <= r and abs(q[i, 2]) <= tol + m:
                count += 1
                if first < 0 or idx[i] < idx[first]:
                    first = i
        if count >= int(c[6]):
            return 1, 2, lab[first], False, q[first].copy(), np.inf
    clear = np.inf
    for i in range(n):
        if own[i] or not q[i, 2] < -(tol + m):
            continue
        for b in range(2):
            dr = max(math.hypot(q[i, 0], q[i, 1]) - cyl[b, 0, 0], 0.0)
            dz = max(max(cyl[b, 0, 1] - q[i, 2], q[i, 2] - cyl[b, 0, 2]), 0.0)
            clear = min(clear, np.sqrt(dr * dr + dz * dz))
    return 0, -1, 0, False, np.zeros(3), clear


@numba.njit(cache=True, parallel=True)
def _cup_many(grid, labels, Ts, target, g, c, K, hw):  # pragma: no cover - compiled
    """The cup's in-view test at each contact frame Ts[i] (n,4,4) (verdict 2: out of view), then
    _cup_check for those in view. Returns (verdict, part, label, approach, point (n,3),
    clearance), each over the n frames (the frames on every core)."""
    n = Ts.shape[0]
    verdict, part, label, approach, point = _verdict_arrays(n)
    clearance = np.full(n, np.inf)
    r, h = g[0], g[1]
    for i in numba.prange(n):
        # the cup out of view is checked against nothing (see _jaw_many): that test goes first
        if not _box_in_view(Ts[i], np.array([-r, -r, -h]), np.array([r, r, 0.0]), K, hw):
            verdict[i], part[i] = 2, 0
            continue
        v, pt, lab, appr, p3, clear = _cup_check(grid, labels, Ts[i], target, g, c)
        if v:
            verdict[i], part[i], label[i], approach[i] = 1, pt, lab, appr
            point[i] = p3
        else:
            clearance[i] = clear
    return verdict, part, label, approach, point, clearance


def check_suction(scene: GraspScene, gripper: Suction, T_cam_from_contact: np.ndarray, seal_tolerance_m: float,
                  p: CheckParams, target: int | None = None) -> CheckResult:
    """Collision of the cup and body at the contact and along the approach. The cup's lip sits on
    the surface, so points within seal_tolerance_m + margin of the contact plane under the cup are
    the sealed patch, not obstacles; the target's own points (label `target`) are tested against
    the un-inflated body and the cup's part at least max(2 x seal_tolerance_m, half the cup's
    height) off the contact plane: below that the seal check judged the target's surface, depth
    noise included. Compiled, as check_parallel."""
    return check_suction_many(scene, gripper, np.asarray(T_cam_from_contact, np.float64)[None], seal_tolerance_m, p,
                              target)[0]


def check_suction_many(scene: GraspScene, gripper: Suction, Ts_cam_from_contact: np.ndarray, seal_tolerance_m: float,
                       p: CheckParams, target: int | None = None) -> list[CheckResult]:
    """check_suction at each contact frame (n,4,4) in one compiled call."""
    Ts = np.array(Ts_cam_from_contact, np.float64).reshape(-1, 4, 4)  # a copy: the results hold its rows
    g = np.array([gripper.cup_diameter_m / 2, gripper.cup_height_m, gripper.body_diameter_m / 2, gripper.body_length_m,
                  seal_tolerance_m])
    verdict, part, label, approach, point, clearance = _cup_many(
        scene._grid.arrays, scene.labels, Ts, _NO_TARGET if target is None else int(target), g,  # type: ignore[attr-defined]
        _kernel_params(p), *_camera(scene))
    Tp = _pregrasps(Ts, p.pre_grasp_distance_m)
    out = []
    for i, v in enumerate(verdict.tolist()):
        if v == 1:
            res = CheckResult(False, "collision", {"part": ("cup", "body", "cup_lip")[part[i]],
                                                   "with": scene.label_name(int(label[i])),
                                                   "phase": "approach" if approach[i] else "grasp",
                                                   "point_grasp_m": point[i].tolist()}, Ts[i], Tp[i])
        elif v == 2:
            res = CheckResult(False, "out_of_view", {"part": "cup"}, Ts[i], Tp[i])
        else:
            res = CheckResult(True, None, {}, Ts[i], Tp[i], clearance_m=float(clearance[i]))
        res.surface_point_cam = Ts[i, :3, 3].copy()
        out.append(res)
    return out
