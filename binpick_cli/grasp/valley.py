"""Depth valleys for two-finger grippers (paper 003 §IV, eqs. 1-7 and 12-13): candidate family
"valley" of rank-grasps, which needs no detector, only a depth map.

A part that sticks out of its neighbourhood (closer to the camera than what lies on both sides of
it) forms a valley of the depth map. For every valid pixel (u, v) the operator looks at the eight
boundary pixels d(u ± s, v), d(u, v ± s), d(u ± s, v ± s), where s (eq. 1-3) is the number of
pixels that span the width w at the pixel's depth, and counts how many of them are NOT deeper than
the centre by more than `depth_level_m`. Valley pixels are grouped by region growth (eq. 4), each
group is described by its rotated bounding box (eq. 5-6), the groups are ordered closest first
(eq. 7) and each gets a grasp frame from the PCA of its de-projected points (eq. 12-13).

Choosing w. The boundary pixels lie at distance w on BOTH sides of the centre, so a part narrower
than w has all its top pixels marked, and one up to 2w wide a central band (the pixels nearer than
w to both of its edges: a band 2w - width wide); a wider one none. The jaws must open around the whole part, so the caller sets
w = half the usable opening (`width_from_gripper`: (max_opening_m - 2 finger clearance) / 2): then every marked part is at
most 2w = the opening wide along the direction that marked it.

Decisions where the paper is open:
- "c(u, v) < 0" in the text cannot be meant literally (c counts pixels); `rule="all"` reads it as
  c(u, v) = 0, all eight boundary pixels deeper. The default `rule="pair"` asks for one direction
  (horizontal, vertical or a diagonal) in which both boundary pixels are deeper: that is what a
  parallel jaw needs (its fingers go down on two opposite sides), and it keeps elongated parts
  (a bar longer than 2w) that "all" loses along their long axis. It also marks an s x s square
  at each corner of a top wider than 2w (both pixels of the diagonal across the corner fall off
  the top), a squeeze across a 90° corner that a parallel jaw does not hold: the collision and
  score checks of rank-grasps must judge those ("all" has no such corners).
- The diagonals use the offsets (±s, ±s) as written, so they reach √2 w (the text's disc
  ||(i, j) - (u, v)|| < s would put them at s / √2).
- s is rounded to the nearest integer, at least 1.
- Boundary pixels outside the image never count as deeper (nothing is known there); pixels with no
  depth count as not deeper with `invalid="blocked"` (the default: a shadow next to a part may hide
  a neighbour) or as deeper with `invalid="open"` (a shadow usually lies next to a raised edge).
- Eq. 4's region growth joins 8-connected valley pixels whose depths differ by less than
  `max_depth_jump_m`, so two touching parts at different heights stay apart.
- Clusters narrower than `min_width_px` are dropped (not in the paper): a side wall seen edge-on
  passes the operator column by column.
- The PCA of eq. 13 is unweighted, as in the paper (pixels, not surface area).

Frames: camera frame (OpenCV: x right, y down, z forward) in metres; pixels as (row, col) arrays
or OpenCV (x, y) = (col, row) coordinates with pixel centres at integers.
"""

from __future__ import annotations

import dataclasses
import functools

import numba
import numpy as np

from binpick_cli.geometry import transforms
from binpick_cli.pose.observation import View, pixel_rays

RULES = ("pair", "all")
INVALID = ("blocked", "open")

# Boundary-pixel offsets (d_row, d_col) in opposite pairs: horizontal, vertical, the two diagonals.
# valley_map relies on pair k being rows 2k and 2k+1.
OFFSETS = np.array([(0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (1, 1), (-1, 1), (1, -1)], dtype=np.int64)
# Forward 8-neighbourhood for region growth: each undirected pixel pair once.
_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))


@dataclasses.dataclass(frozen=True)
class ValleyParams:
    """width_m: w of eq. 1 in metres; None: the caller fills it from the gripper
    (`width_from_gripper`, half the usable opening; see the module docstring).
    depth_level_m: a boundary pixel is "deeper" only when its depth exceeds the centre's by more
    than this (the paper's depth level), so sensor noise does not turn flat tops into valleys.
    rule: "pair" = valley when in at least one of the four directions both boundary pixels are
    deeper; "all" = all eight deeper (the paper's c(u, v) = 0).
    invalid: boundary pixels with no depth count as not deeper ("blocked") or deeper ("open");
    outside the image they are never deeper.
    min_cluster_px: smaller clusters are dropped. min_width_px: so are clusters whose rotated box
    (eq. 5) is narrower than this in pixels (its shorter side centre to centre, + 1): slivers one
    or two pixels wide are no top to grasp but a side wall seen edge-on (each pixel column of a
    wall has one depth, so a column passes eq. 4 and the operator alike) or flying pixels along a
    depth edge; 1 = off. max_depth_jump_m: 8-connected valley pixels join a cluster only when
    their depths differ by less than this (eq. 4).
    max_clusters: at most this many clusters (the closest) are kept."""

    width_m: float | None = None
    depth_level_m: float = 0.005
    rule: str = "pair"
    invalid: str = "blocked"
    min_cluster_px: int = 20
    min_width_px: int = 3
    max_depth_jump_m: float = 0.004
    max_clusters: int = 50

    def __post_init__(self) -> None:
        if self.width_m is not None and not (np.isfinite(self.width_m) and self.width_m > 0):
            raise ValueError("width_m: expected a finite width > 0 in metres, or None (from the gripper)")
        if not (np.isfinite(self.depth_level_m) and self.depth_level_m >= 0):
            raise ValueError("depth_level_m: expected a finite depth >= 0 in metres")
        if self.rule not in RULES:
            raise ValueError(f"rule: expected one of {RULES}, got {self.rule!r}")
        if self.invalid not in INVALID:
            raise ValueError(f"invalid: expected one of {INVALID}, got {self.invalid!r}")
        if not isinstance(self.min_cluster_px, int) or isinstance(self.min_cluster_px, bool) or self.min_cluster_px < 3:
            raise ValueError("min_cluster_px: expected an integer >= 3 (a grasp frame needs 3 points)")
        if not isinstance(self.min_width_px, int) or isinstance(self.min_width_px, bool) or self.min_width_px < 1:
            raise ValueError("min_width_px: expected an integer >= 1 (1 = off)")
        if not (np.isfinite(self.max_depth_jump_m) and self.max_depth_jump_m > 0):
            raise ValueError("max_depth_jump_m: expected a finite depth > 0 in metres")
        if not isinstance(self.max_clusters, int) or isinstance(self.max_clusters, bool) or self.max_clusters < 1:
            raise ValueError("max_clusters: expected an integer >= 1")


@dataclasses.dataclass(frozen=True, eq=False)
class ValleyCluster:
    """One graspable part (eq. 4-6, 12). pixels (n,2) int (row, col); mean_depth_m: mean camera z
    of its pixels (eq. 7's key); rect: cv2.minAreaRect of the pixel centres in OpenCV (x, y) =
    (col, row) coordinates, ((cx, cy), (w, h), angle_deg) as cv2 returns it (the side w runs
    along (cos angle, sin angle); the angle's range differs between OpenCV versions) — w and h
    span centre to centre, one pixel less than the footprint; points_cam (n,3) the de-projected pixels (eq. 12), metres."""

    pixels: np.ndarray
    mean_depth_m: float
    rect: tuple[tuple[float, float], tuple[float, float], float]
    points_cam: np.ndarray


def width_from_gripper(gripper, finger_clearance_m: float = 0.0) -> float:
    """w (m) for a parallel jaw (gripper.ParallelJaw): half its usable opening, the maximum less
    finger_clearance_m on each side, so that a marked part fits between the opened fingers (see
    the module docstring)."""
    return (float(gripper.max_opening_m) - 2.0 * finger_clearance_m) / 2.0


def _resolve_width(width_m: float | None, p: ValleyParams) -> float:
    w = p.width_m if width_m is None else width_m
    if w is None or not (np.isfinite(w) and w > 0):
        raise ValueError("width_m: expected a finite width > 0 in metres (argument or ValleyParams.width_m)")
    return float(w)


def _valid(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


@functools.lru_cache(maxsize=4)
def _ray_step(K: bytes, dist: bytes, H: int, W: int) -> np.ndarray:
    """(H,W) ||ray(u+1, v) - ray(u, v)|| for one camera; cached because consecutive frames of one
    camera share it and the de-projection of a full grid is most of span_px's time."""
    view = View(np.frombuffer(K).reshape(3, 3), np.frombuffer(dist), np.zeros((H, W), np.float32))
    # rays of the pixel grid plus one column, so that ray(u+1, v) - ray(u, v) is a column difference
    rows, cols = np.mgrid[0:H, 0:W + 1]
    rays = pixel_rays(view, np.stack([cols.ravel(), rows.ravel()], axis=1)).reshape(H, W + 1, 3)
    step = np.linalg.norm(rays[:, 1:] - rays[:, :-1], axis=2)
    step.setflags(write=False)
    return step


def span_px(view: View, width_m: float) -> np.ndarray:
    """s of eq. 1-3 (H,W) float64: w / ||deproj(u+1, v, d) - deproj(u, v, d)||, the number of
    pixels that span width_m (m) at each pixel's depth; NaN where there is no depth. De-projects
    with `pixel_rays`, so lens distortion is taken into account (pinhole: w fx / d)."""
    depth = np.asarray(view.depth_m, dtype=np.float64)
    H, W = depth.shape
    K = np.ascontiguousarray(view.K, dtype=np.float64)
    dist = np.ascontiguousarray(view.dist, dtype=np.float64).reshape(-1)
    # deproj(u, v, d) = d * ray(u, v), hence ||p1 - p2|| = d * ||ray step||
    step = _ray_step(K.tobytes(), dist.tobytes(), H, W)
    s = np.full((H, W), np.nan)
    ok = _valid(depth)
    s[ok] = width_m / (depth[ok] * step[ok])
    return s


def valley_map(view: View, width_m: float | None = None, p: ValleyParams = ValleyParams()
               ) -> tuple[np.ndarray, np.ndarray]:
    """The valley operator on view.depth_m (H,W).

    width_m: w (m) of eq. 1; None takes p.width_m. Returns c (H,W) int8: how many of the eight
    boundary pixels are NOT deeper than the centre by more than p.depth_level_m, -1 where the
    centre has no depth; valley (H,W) bool by p.rule ("all": c == 0; "pair": both pixels of one
    opposite pair deeper)."""
    w = _resolve_width(width_m, p)
    depth = np.ascontiguousarray(view.depth_m, dtype=np.float64)
    H, W = depth.shape
    K = np.ascontiguousarray(view.K, dtype=np.float64)
    dist = np.ascontiguousarray(view.dist, dtype=np.float64).reshape(-1)
    step = _ray_step(K.tobytes(), dist.tobytes(), H, W)
    # one compiled pass (numpy's eight full-frame gathers cost ten times as much); the same
    # arithmetic as span_px and the comparisons of the module docstring
    return _valley_kernel(depth, step, float(w), float(p.depth_level_m), p.invalid == "blocked", p.rule == "all")


# error_model="numpy": a float division by zero gives inf (capped below) as numpy did, not an exception
@numba.njit(cache=True, parallel=True, error_model="numpy")
def _valley_kernel(depth, step, width_m, level_m, blocked, rule_all):  # pragma: no cover - compiled
    """valley_map's passes (rows on every core): depth (H,W) float64, step (H,W) the ray step
    (_ray_step). s = min(max(1, rint(w / (d · step))), max(H, W)); a boundary pixel is deeper
    when its value exceeds the centre's depth plus level_m, its value being its depth, or with no
    depth -inf when blocked (else +inf), and -inf outside the image (a padding of the largest s:
    the comparisons then need no branch)."""
    H, W = depth.shape
    cap = max(H, W)
    si = np.ones((H, W), np.int64)
    row_max = np.ones(H, np.int64)
    for r in numba.prange(H):
        top = 1
        for q in range(W):
            d = depth[r, q]
            if np.isfinite(d) and d > 0:
                s = int(min(max(1.0, np.rint(width_m / (d * step[r, q]))), cap))
                si[r, q] = s
                top = max(top, s)
        row_max[r] = top
    m = row_max.max()
    Wp = W + 2 * m
    pad = np.full((H + 2 * m) * Wp, -np.inf)
    no_depth = -np.inf if blocked else np.inf
    for r in numba.prange(H):
        for q in range(W):
            d = depth[r, q]
            pad[(r + m) * Wp + q + m] = d if (np.isfinite(d) and d > 0) else no_depth
    c = np.full((H, W), -1, np.int8)
    valley = np.zeros((H, W), np.bool_)
    for r in numba.prange(H):
        row = (r + m) * Wp + m
        for q in range(W):
            d = depth[r, q]
            if not (np.isfinite(d) and d > 0):
                continue
            s, o, level = si[r, q], row + q, d + level_m
            # the opposite pairs of OFFSETS: horizontal, vertical, the two diagonals
            a0, a1 = pad[o - s] > level, pad[o + s] > level
            b0, b1 = pad[o - s * Wp] > level, pad[o + s * Wp] > level
            c0, c1 = pad[o - s * Wp - s] > level, pad[o + s * Wp + s] > level
            e0, e1 = pad[o - s * Wp + s] > level, pad[o + s * Wp - s] > level
            n = (np.int64(a0) + np.int64(a1) + np.int64(b0) + np.int64(b1) + np.int64(c0) + np.int64(c1)
                 + np.int64(e0) + np.int64(e1))
            c[r, q] = 8 - n
            if rule_all:
                valley[r, q] = n == 8
            else:
                valley[r, q] = (a0 & a1) | (b0 & b1) | (c0 & c1) | (e0 & e1)
    return c, valley


def clusters(view: View, valley: np.ndarray, p: ValleyParams = ValleyParams()) -> list[ValleyCluster]:
    """Region growth (eq. 4) over the valley pixels (H,W) bool with depth: 8-connected pixels join
    when their depths differ by less than p.max_depth_jump_m. Clusters of fewer than
    p.min_cluster_px pixels or narrower than p.min_width_px are dropped; the rest are returned
    closest first (eq. 7: ascending mean depth; ties by first pixel in row-major order), at most
    p.max_clusters."""
    import cv2

    depth = np.ascontiguousarray(view.depth_m, dtype=np.float64)
    valley = np.asarray(valley, dtype=bool)
    if valley.shape != depth.shape:
        raise ValueError(f"valley shape {valley.shape} does not match depth shape {depth.shape}")
    rows, cols, d, members, starts, sums, first = _grow(depth, np.ascontiguousarray(valley), float(p.max_depth_jump_m))
    if len(rows) == 0:
        return []
    size = np.diff(starts)
    mean_d = sums / size
    keep = np.nonzero(size >= p.min_cluster_px)[0]
    keep = keep[np.lexsort((first[keep], mean_d[keep]))]
    out: list[ValleyCluster] = []
    for lab in keep:
        if len(out) == p.max_clusters:
            break
        m = members[starts[lab]:starts[lab + 1]]
        pix = np.stack([rows[m], cols[m]], axis=1)
        (cx, cy), (rw, rh), ang = cv2.minAreaRect(np.ascontiguousarray(pix[:, ::-1], dtype=np.float32))
        if min(rw, rh) + 1 < p.min_width_px:
            continue
        rect = ((float(cx), float(cy)), (float(rw), float(rh)), float(ang))
        pts = pixel_rays(view, pix[:, ::-1]) * d[m][:, None]
        out.append(ValleyCluster(pix, float(mean_d[lab]), rect, pts))
    return out


@numba.njit(cache=True)
def _find(parent, a):  # pragma: no cover - compiled
    root = a
    while parent[root] != root:
        root = parent[root]
    while parent[a] != root:  # path compression
        parent[a], a = root, parent[a]
    return root


@numba.njit(cache=True)
def _grow(depth, valley, jump_m):  # pragma: no cover - compiled
    """Eq. 4's regions of the valley pixels with depth (row-major indices 0..n-1): union-find over
    the 8-neighbour pairs closer in depth than jump_m. Returns rows, cols, depths (n,) of the
    pixels; members (n,): the pixels region by region, each region's in row-major order, the
    regions numbered by their first pixel; starts (k + 1,) their slices; per region the sum of
    its depths in row-major order (np.bincount's order) and its first pixel."""
    H, W = depth.shape
    index = np.full((H, W), -1, np.int64)
    n = 0
    for r in range(H):
        for q in range(W):
            if valley[r, q] and np.isfinite(depth[r, q]) and depth[r, q] > 0:
                index[r, q] = n
                n += 1
    rows = np.empty(n, np.int64)
    cols = np.empty(n, np.int64)
    d = np.empty(n)
    parent = np.arange(n)
    for r in range(H):
        for q in range(W):
            a = index[r, q]
            if a < 0:
                continue
            rows[a], cols[a], d[a] = r, q, depth[r, q]
            for k in range(4):
                rr, qq = r + _NEIGHBOURS[k][0], q + _NEIGHBOURS[k][1]
                if rr < H and 0 <= qq < W and index[rr, qq] >= 0 and abs(depth[r, q] - depth[rr, qq]) < jump_m:
                    ra, rb = _find(parent, a), _find(parent, index[rr, qq])
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
    region = np.full(n, -1, np.int64)
    k = 0
    for a in range(n):
        root = _find(parent, a)
        if region[root] < 0:
            region[root] = k
            k += 1
        region[a] = region[root]
    starts = np.zeros(k + 1, np.int64)
    sums = np.zeros(k)
    first = np.full(k, n, np.int64)
    for a in range(n):
        starts[region[a] + 1] += 1
        sums[region[a]] += d[a]
        first[region[a]] = min(first[region[a]], a)
    for j in range(k):
        starts[j + 1] += starts[j]
    fill = starts[:-1].copy()
    members = np.empty(n, np.int64)
    for a in range(n):
        members[fill[region[a]]] = a
        fill[region[a]] += 1
    return rows, cols, d, members, starts, sums, first


def grasp_frame(cluster: ValleyCluster) -> np.ndarray:
    """T_cam_from_grasp (4,4) of a cluster (eq. 13) in the grasp frame of gripper.py.

    PCA of points_cam: eigenvectors e1 (largest variance: along the ridge), e2, e3 (smallest: the
    normal of the top). Origin p_part = the centroid of the points. Eq. 13's [e1 e2 e3] becomes,
    up to signs, [x y z] = [e2 e1 e3]: z = e3 (the approach) signed so that z . p_part > 0, i.e.
    into the scene (when e3 is perpendicular to the viewing ray: z . (0, 0, 1) >= 0); x (the
    closing direction, across the ridge) = e2 made orthogonal to z, signed x . (1, 0, 0) > 0, or
    x . (0, 1, 0) > 0 when x is perpendicular to camera x; y = z × x (= ±e1, along the ridge), so
    the frame is right-handed. Axes are defined only up to noise where two eigenvalues are (nearly)
    equal (a square top: any x across it)."""
    pts = np.asarray(cluster.points_cam, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 3:
        raise ValueError(f"grasp_frame: expected at least 3 points, got {len(pts)}")
    centre = pts.mean(axis=0)
    dev = pts - centre
    cov = dev.T @ dev / len(pts)
    _, evecs = np.linalg.eigh(0.5 * (cov + cov.T))  # ascending: columns e3, e2, e1
    z, e2 = evecs[:, 0], evecs[:, 1]
    eps = 1e-9
    norm_c = float(np.linalg.norm(centre))
    dz = float(z @ centre) / norm_c if norm_c > 0 else 0.0
    if dz < -eps or (abs(dz) <= eps and z[2] < 0):
        z = -z
    x = e2 - (e2 @ z) * z
    x /= np.linalg.norm(x)
    if x[0] < -eps or (abs(x[0]) <= eps and x[1] < 0):
        x = -x
    y = transforms.cross(z, x)
    y /= np.linalg.norm(y)
    x = transforms.cross(y, z)  # re-orthogonalise against rounding
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, centre
    return T


def detect(view: View, width_m: float | None = None, p: ValleyParams = ValleyParams()
           ) -> list[tuple[ValleyCluster, np.ndarray]]:
    """The whole family: valley_map -> clusters -> grasp_frame. Returns (cluster,
    T_cam_from_grasp (4,4)) pairs, closest first, at most p.max_clusters. width_m: w (m), None
    takes p.width_m."""
    _, valley = valley_map(view, width_m, p)
    return [(cl, grasp_frame(cl)) for cl in clusters(view, valley, p)]
