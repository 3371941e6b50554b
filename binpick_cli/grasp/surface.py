"""Grasps sampled on the visible surface (paper 002 §3.3, eqs. 14-15) and the contact geometry the
two gripper kinds need to score them (grasp/quality.py). Pure functions: no collision checks
(grasp/collision.py does those).

Eq. 14's g = [p_g, q_g, w_g] is a grasp frame T_cam_from_grasp (grasp/gripper.py: z = approach,
into the part; x = closing direction of a parallel jaw; origin = the tool centre point) and, for a
parallel jaw, the width between the contacts that `antipodal_contacts` finds on the model at its
estimated pose. Eq. 15 R_g = Align(z, n_s)·Rot_{n_s}(δα) at a visible surface point s with
normal n_s: `sample_grasps` (see there for how the Gaussian δ is split between tilt and roll), at
the points `draw_surface_points` draws uniformly over the visible surface of the parts.

Frames: camera frame (OpenCV: x right, y down, z forward), metres, radians inside (degrees only in
parameter names that say so).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import weakref
from typing import Any

import numba
import numpy as np

from binpick_cli.geometry import transforms
from binpick_cli.grasp.gripper import _CORNER_BITS, KINDS
from binpick_cli.grasp.scene import PointGrid, _crop_any


@dataclasses.dataclass(frozen=True)
class SurfaceParams:
    """num_samples: grasps sampled per frame (rank-grasps shares them among the instances).
    sigma_position_m: std of the isotropic Gaussian noise on the grasp origin (eq. 15's
    translation perturbation). sigma_rotation_deg: std of each of the two Gaussian tilt components
    of the approach away from −n_s (eq. 15's δ). min_normal_z: a point is sampled only when the
    cosine between its normal and the line of sight (−n·p/|p|) is at least this (grazing normals
    from depth are noisy). seal_*: `suction_seal` — seal_sectors angular
    sectors of the rim band (the outer seal_rim_band fraction of the cup radius), at least
    seal_min_coverage of them must hold a point; at least seal_min_points points under the cup;
    seal_outlier_fraction: share trimmed at each end of the cells' mean distances to the plane
    before their spread is taken. normal_radius_m: `point_normals`' neighbourhood. wall_lean_*:
    `lean_from_walls` (rank-grasps applies it to parallel-jaw samples)."""

    num_samples: int = 500
    sigma_position_m: float = 0.002
    sigma_rotation_deg: float = 2.0
    sigma_roll_deg: float = 10.0  # about the normal, around a reference closing direction (eq. 15's δα)
    min_normal_z: float = 0.2
    seal_sectors: int = 12
    seal_min_coverage: float = 0.7
    seal_rim_band: float = 0.3
    seal_min_points: int = 10
    seal_outlier_fraction: float = 0.02
    normal_radius_m: float = 0.012
    # parallel jaw: every second sample within wall_lean_within_m of a bin wall that closes along
    # it leans its approach by wall_lean_deg, the gripper's back away from that wall (0: never;
    # lean_from_walls)
    wall_lean_deg: float = 15.0
    wall_lean_within_m: float = 0.06

    def __post_init__(self) -> None:
        if not (np.isfinite(self.normal_radius_m) and self.normal_radius_m > 0):
            raise ValueError("normal_radius_m: expected a length > 0 in metres")
        for name in ("num_samples", "seal_sectors", "seal_min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "num_samples" else 3):
                raise ValueError(f"{name}: expected an integer >= {0 if name == 'num_samples' else 3}")
        for name in ("sigma_position_m", "sigma_rotation_deg", "sigma_roll_deg"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name}: expected a standard deviation >= 0")
        if not (np.isfinite(self.min_normal_z) and 0 <= self.min_normal_z <= 1):
            raise ValueError("min_normal_z: expected a cosine in [0, 1]")
        if not 0 < self.seal_min_coverage <= 1:
            raise ValueError("seal_min_coverage: expected a fraction in (0, 1]")
        if not 0 < self.seal_rim_band <= 1:
            raise ValueError("seal_rim_band: expected a fraction of the cup radius in (0, 1]")
        if not 0 <= self.seal_outlier_fraction < 0.5:
            raise ValueError("seal_outlier_fraction: expected a fraction in [0, 0.5)")
        if not (np.isfinite(self.wall_lean_deg) and 0 <= self.wall_lean_deg < 90):
            raise ValueError("wall_lean_deg: expected an angle in [0, 90) degrees")
        if not (np.isfinite(self.wall_lean_within_m) and self.wall_lean_within_m >= 0):
            raise ValueError("wall_lean_within_m: expected a length >= 0 in metres")


def _normalized(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


# ---------------------------------------------------------------------------------------------
# normals of the visible surface

def point_normals(points_cam: np.ndarray, radius_m: float, max_nn: int = 80) -> np.ndarray:
    """Unit normals (N,3) of camera-frame points (N,3), oriented towards the camera (n·p < 0):
    the smallest principal axis of the covariance of the neighbours within radius_m (the point
    itself included; at most the max_nn nearest), as open3d's hybrid-search `estimate_normals`
    fits them; a point with fewer than 3 neighbours gets the optical axis. Fitting over a
    centimetre averages the depth noise that makes one-pixel differences of the depth map
    scatter by tens of degrees on a real sensor. ValueError for non-finite points, radius_m <= 0
    or max_nn < 3."""
    pts = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 3:
        return np.zeros_like(pts)
    if not (np.isfinite(radius_m) and radius_m > 0) or max_nn < 3:
        raise ValueError("radius_m: expected a length > 0 in metres (max_nn: at least 3)")
    # cells of half the radius: a point's neighbours lie in the 5 x 5 x 5 cells around its own
    grid = PointGrid(pts, cell_m=float(radius_m) / 2)
    return _pca_normals(grid.arrays, np.arange(len(pts)), float(radius_m), int(max_nn))


def point_normals_at(grid: PointGrid, idx: np.ndarray, radius_m: float, max_nn: int = 80) -> np.ndarray:
    """point_normals of the grid's points idx (k,) among all of its points (the same fit, the
    neighbours found through the grid's cells whatever their size): (k,3)."""
    idx = np.ascontiguousarray(idx, np.int64).reshape(-1)
    if len(grid.points) < 3:
        return np.zeros((len(idx), 3))
    if not (np.isfinite(radius_m) and radius_m > 0) or max_nn < 3:
        raise ValueError("radius_m: expected a length > 0 in metres (max_nn: at least 3)")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(grid.points)):
        raise ValueError(f"idx: expected indices of the grid's {len(grid.points)} points")
    return _pca_normals(grid.arrays, idx, float(radius_m), int(max_nn))


@numba.njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):  # pragma: no cover - compiled
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True)
def _smallest_eigenvector(a00, a01, a02, a11, a12, a22):  # pragma: no cover - compiled
    """The unit eigenvector (3 floats) of the smallest eigenvalue of a symmetric 3x3 matrix, by
    the closed-form eigenvalues and cross products of the rows of A - λI; the better separated
    of the extreme eigenvalues is solved first (Eberly, "A Robust Eigensolver for 3x3 Symmetric
    Matrices"), so a double eigenvalue does not leave a zero vector."""
    scale = max(abs(a00), abs(a01), abs(a02), abs(a11), abs(a12), abs(a22))
    if scale == 0.0:
        return 0.0, 0.0, 1.0
    a00, a01, a02, a11, a12, a22 = a00 / scale, a01 / scale, a02 / scale, a11 / scale, a12 / scale, a22 / scale
    off = a01 * a01 + a02 * a02 + a12 * a12
    if off == 0.0:  # diagonal: the axis of the smallest entry
        return _diagonal_axis(a00, a11, a22)
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    pp = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    if not pp ** 3 > 0:  # λ·I up to round-off (pp³ underflows): every direction is as good
        return _diagonal_axis(a00, a11, a22)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)) / (pp ** 3)
    half = min(max(0.5 * det, -1.0), 1.0)
    phi = math.acos(half) / 3.0
    lam_max = q + 2.0 * pp * math.cos(phi)
    lam_min = q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min
    # half >= 0: the largest eigenvalue is the isolated one (its vector is well defined)
    lam = lam_max if half >= 0 else lam_min
    # the eigenvector is orthogonal to every row of A - λI: the longest cross product of two rows
    x0, x1, x2 = _cross(a00 - lam, a01, a02, a01, a11 - lam, a12)
    y0, y1, y2 = _cross(a00 - lam, a01, a02, a02, a12, a22 - lam)
    z0, z1, z2 = _cross(a01, a11 - lam, a12, a02, a12, a22 - lam)
    dx, dy, dz = x0 * x0 + x1 * x1 + x2 * x2, y0 * y0 + y1 * y1 + y2 * y2, z0 * z0 + z1 * z1 + z2 * z2
    if dx >= dy and dx >= dz:
        e0, e1, e2, d = x0, x1, x2, dx
    elif dy >= dz:
        e0, e1, e2, d = y0, y1, y2, dy
    else:
        e0, e1, e2, d = z0, z1, z2, dz
    if not d > 0:  # the rows of A - λI are parallel up to round-off: A is λ·I to working precision
        return _diagonal_axis(a00, a11, a22)
    d = math.sqrt(d)
    e0, e1, e2 = e0 / d, e1 / d, e2 / d
    if half < 0:
        return e0, e1, e2
    # the two smaller eigenvalues: lam_mid's vector in the plane orthogonal to e (a 2x2 problem);
    # the smallest's vector is orthogonal to both
    if abs(e0) > abs(e1):
        inv = 1.0 / math.sqrt(e0 * e0 + e2 * e2)
        u0, u1, u2 = -e2 * inv, 0.0, e0 * inv
    else:
        inv = 1.0 / math.sqrt(e1 * e1 + e2 * e2)
        u0, u1, u2 = 0.0, e2 * inv, -e1 * inv
    v0, v1, v2 = _cross(e0, e1, e2, u0, u1, u2)
    au0, au1, au2 = a00 * u0 + a01 * u1 + a02 * u2, a01 * u0 + a11 * u1 + a12 * u2, a02 * u0 + a12 * u1 + a22 * u2
    av0, av1, av2 = a00 * v0 + a01 * v1 + a02 * v2, a01 * v0 + a11 * v1 + a12 * v2, a02 * v0 + a12 * v1 + a22 * v2
    m00 = u0 * au0 + u1 * au1 + u2 * au2 - lam_mid
    m01 = u0 * av0 + u1 * av1 + u2 * av2
    m11 = v0 * av0 + v1 * av1 + v2 * av2 - lam_mid
    # the null vector (x, y) of [[m00, m01], [m01, m11]] from its larger row; w = x·u + y·v
    if abs(m00) >= abs(m11):
        x, y = (m01, -m00) if max(abs(m00), abs(m01)) > 0 else (1.0, 0.0)
    else:
        x, y = (m11, -m01) if max(abs(m11), abs(m01)) > 0 else (1.0, 0.0)
    w0, w1, w2 = x * u0 + y * v0, x * u1 + y * v1, x * u2 + y * v2
    d = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if not d > 0:
        w0, w1, w2, d = u0, u1, u2, 1.0
    return _cross(e0, e1, e2, w0 / d, w1 / d, w2 / d)


@numba.njit(cache=True)
def _diagonal_axis(a00, a11, a22):  # pragma: no cover - compiled
    """The coordinate axis of the smallest diagonal entry (the first on ties)."""
    if a00 <= a11 and a00 <= a22:
        return 1.0, 0.0, 0.0
    return (0.0, 1.0, 0.0) if a11 <= a22 else (0.0, 0.0, 1.0)


@numba.njit(cache=True, parallel=True)
def _pca_normals(grid, query, radius_m, max_nn):  # pragma: no cover - compiled
    """point_normals' kernel over a PointGrid's arrays (any cell size: the cells within
    ceil(radius_m / cell) of a point's own are searched), at its points query (k,): (k,3); the
    points in chunks on every core."""
    n = query.shape[0]
    normals = np.zeros((n, 3))
    chunks = min(n, 64)
    for k in numba.prange(chunks):
        _pca_normals_of(grid, query, radius_m, max_nn, k * n // chunks, (k + 1) * n // chunks, normals)
    return normals


@numba.njit(cache=True)
def _pca_normals_of(grid, query, radius_m, max_nn, m0, m1, normals):  # pragma: no cover - compiled
    """_pca_normals of the points query[m0..m1 - 1], into normals[m0..m1 - 1]."""
    points, by_cell, order, starts, g_lo, dims, cell_m = grid
    r2 = radius_m * radius_m
    reach = int(math.ceil(radius_m / cell_m))
    near = np.empty((256, 3))  # the neighbours' offsets d = q - p of one point (grown when full)
    for m in range(m0, m1):
        qm = query[m]
        px, py, pz = points[qm, 0], points[qm, 1], points[qm, 2]
        ci = min(int(math.floor((px - g_lo[0]) / cell_m)), dims[0] - 1)
        cj = min(int(math.floor((py - g_lo[1]) / cell_m)), dims[1] - 1)
        ck = min(int(math.floor((pz - g_lo[2]) / cell_m)), dims[2] - 1)
        k0, k1 = max(ck - reach, 0), min(ck + reach, dims[2] - 1)
        cnt = 0
        for i in range(max(ci - reach, 0), min(ci + reach, dims[0] - 1) + 1):
            for j in range(max(cj - reach, 0), min(cj + reach, dims[1] - 1) + 1):
                base = (i * dims[1] + j) * dims[2]
                for t in range(starts[base + k0], starts[base + k1 + 1]):
                    dx, dy, dz = by_cell[t, 0] - px, by_cell[t, 1] - py, by_cell[t, 2] - pz
                    if dx * dx + dy * dy + dz * dz < r2:
                        if cnt == near.shape[0]:
                            grown = np.empty((2 * cnt, 3))
                            grown[:cnt] = near
                            near = grown
                        near[cnt, 0], near[cnt, 1], near[cnt, 2] = dx, dy, dz
                        cnt += 1
        if cnt < 3:
            normals[m, 2] = -1.0  # the optical axis, towards the camera
            continue
        if cnt > max_nn:  # the max_nn nearest only
            sel = np.argsort(near[:cnt, 0] ** 2 + near[:cnt, 1] ** 2 + near[:cnt, 2] ** 2)[:max_nn]
        else:
            sel = np.arange(cnt)
        # moments of the offsets (small numbers: no cancellation in the covariance)
        sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = 0.0
        for t in sel:
            dx, dy, dz = near[t, 0], near[t, 1], near[t, 2]
            sx += dx
            sy += dy
            sz += dz
            sxx += dx * dx
            sxy += dx * dy
            sxz += dx * dz
            syy += dy * dy
            syz += dy * dz
            szz += dz * dz
        cnt = len(sel)
        mx, my, mz = sx / cnt, sy / cnt, sz / cnt
        e0, e1, e2 = _smallest_eigenvector(sxx / cnt - mx * mx, sxy / cnt - mx * my, sxz / cnt - mx * mz,
                                           syy / cnt - my * my, syz / cnt - my * mz, szz / cnt - mz * mz)
        if e0 * px + e1 * py + e2 * pz > 0:
            e0, e1, e2 = -e0, -e1, -e2
        normals[m, 0], normals[m, 1], normals[m, 2] = e0, e1, e2


# ---------------------------------------------------------------------------------------------
# sampling (eq. 15)

def sample_grasps(points_cam: np.ndarray, normals_cam: np.ndarray, n: int, rng: np.random.Generator,
                  p: SurfaceParams = SurfaceParams(), kind: str = "parallel_jaw",
                  closing_ref_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """n grasp frames on a visible surface: T_cam_from_grasp (n,4,4) and source_index (n,), the row
    of points_cam (N,3) / normals_cam (N,3) (unit, towards the camera; 0 = none) each came from.

    Eq. 15, R_g = Align(z, n_s)·Rot_{n_s}(δα): the approach z = −n_s (into the surface), tilted by a
    rotation about a tangent axis whose two components are Gaussian with std sigma_rotation_deg
    (the pose and normal uncertainty; a rotation about n_s alone, as eq. 15 writes it, could not
    tilt the approach). The roll about the approach, i.e. the closing direction x: with
    `closing_ref_cam` (N,3), per point a reference direction (e.g. across the part's narrow side,
    from its pose), x is that direction projected onto the tangent plane and turned about the
    approach by Gaussian δα of std sigma_roll_deg, which is eq. 15's Rot_{n_s}(δα); without it the
    roll is uniform: in [0, π) for a parallel jaw (it is symmetric under a half turn), in [0, 2π)
    for suction (where it does not matter). Origin = s + isotropic Gaussian noise of std
    sigma_position_m.

    Only points with a normal and a line-of-sight cosine −n·p/|p| >= p.min_normal_z are drawn:
    uniformly without replacement when there are at least n, else with replacement. Deterministic
    for a seeded rng. No eligible point (or n = 0): empty arrays."""
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError("n: expected an integer >= 0")
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals_cam, dtype=np.float64).reshape(-1, 3)
    if len(pts) != len(nrm):
        raise ValueError(f"normals_cam: expected one per point ({len(pts)}), got {len(nrm)}")
    ok, unit = _eligible(pts, nrm, p.min_normal_z)
    eligible = np.flatnonzero(ok)
    n = int(n)
    if n == 0 or len(eligible) == 0:
        return np.zeros((0, 4, 4)), np.zeros(0, dtype=np.int64)
    idx = rng.choice(eligible, size=n, replace=len(eligible) < n)
    d = rng.normal(0.0, np.deg2rad(p.sigma_rotation_deg), size=(n, 2))
    roll = rng.uniform(0.0, np.pi if kind == "parallel_jaw" else 2 * np.pi, size=n)
    ref = np.zeros((0, 3))
    if closing_ref_cam is not None:
        ref = np.ascontiguousarray(np.asarray(closing_ref_cam, dtype=np.float64).reshape(-1, 3)[idx])
        roll_noise = rng.normal(0.0, np.deg2rad(p.sigma_roll_deg), size=n)
    else:
        roll_noise = np.zeros(0)
    shift = rng.normal(0.0, p.sigma_position_m, size=(n, 3))
    # the draws above keep their order (a seeded run reproduces); the frames are compiled
    T = _sample_frames(np.ascontiguousarray(pts), np.ascontiguousarray(unit), idx, d, roll, ref, roll_noise, shift)
    return T, idx.astype(np.int64)


def draw_surface_points(grids: list[PointGrid], n: int, rng: np.random.Generator, p: SurfaceParams = SurfaceParams(),
                        max_nn: int = 80) -> list[tuple[np.ndarray, np.ndarray]]:
    """n points drawn uniformly from the eligible points of all the grids together (a normal, by
    point_normals with p.normal_radius_m among the grid's own points, whose line-of-sight cosine
    −n·p/|p| is >= p.min_normal_z), without replacement, and with replacement for the rest once all
    eligible points are drawn. Per grid: (indices of its points (k,), their unit normals (k,3)),
    in draw order.

    The points are visited in one random order and taken while eligible, so normals are fitted
    only for about the points drawn, not for every point (most of the cost of the family)."""
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError("n: expected an integer >= 0")
    sizes = np.array([len(g.points) for g in grids], np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    total, n = int(starts[-1]), int(n)
    picked_grid, picked_idx, picked_nrm = [], [], []
    if n > 0 and total > 0:
        order = rng.permutation(total)
        pos, taken = 0, 0
        while taken < n and pos < total:
            # a quarter more than still needed, as most points are eligible
            chunk = order[pos:pos + (5 * (n - taken)) // 4 + 16]
            pos += len(chunk)
            which = np.searchsorted(starts, chunk, side="right") - 1
            local = chunk - starts[which]
            pts = np.zeros((len(chunk), 3))
            nrm = np.zeros((len(chunk), 3))
            for j in np.unique(which).tolist():
                at = np.flatnonzero(which == j)
                pts[at] = grids[j].points[local[at]]
                nrm[at] = point_normals_at(grids[j], local[at], p.normal_radius_m, max_nn)
            # sample_grasps' own test, so it takes every point drawn here
            ok = np.flatnonzero(_eligible(pts, nrm, p.min_normal_z)[0])[:n - taken]
            picked_grid.append(which[ok])
            picked_idx.append(local[ok])
            picked_nrm.append(nrm[ok])
            taken += len(ok)
    g_all = np.concatenate(picked_grid) if picked_grid else np.zeros(0, np.int64)
    i_all = np.concatenate(picked_idx) if picked_idx else np.zeros(0, np.int64)
    n_all = np.concatenate(picked_nrm) if picked_nrm else np.zeros((0, 3))
    if 0 < len(g_all) < n:
        # every eligible point is drawn: the rest again, with replacement
        more = rng.integers(0, len(g_all), size=n - len(g_all))
        g_all, i_all, n_all = (np.concatenate([a, a[more]]) for a in (g_all, i_all, n_all))
    return [(i_all[g_all == j], n_all[g_all == j]) for j in range(len(grids))]


def _eligible(points_cam: np.ndarray, normals_cam: np.ndarray, min_normal_z: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool: the points (N,3) a grasp may be sampled at, with a normal (N,3) (norm > 0.5) whose
    line-of-sight cosine −n·p/|p| is >= min_normal_z; and the unit normals (N,3)."""
    unit = _normalized(normals_cam)
    sight = -np.sum(unit * _normalized(points_cam), axis=1)
    ok = (np.linalg.norm(normals_cam, axis=1) > 0.5) & np.all(np.isfinite(points_cam), axis=1) & (sight >= min_normal_z)
    return ok, unit


@numba.njit(cache=True)
def _unit_or_zero(v0, v1, v2):  # pragma: no cover - compiled
    """_normalized of one vector (np.linalg.norm's arithmetic): zeros for a zero vector."""
    nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if nv > 0:
        return v0 / nv, v1 / nv, v2 / nv
    return 0.0, 0.0, 0.0


@numba.njit(cache=True)
def _tangent_x(z0, z1, z2):  # pragma: no cover - compiled
    """The unit tangent a sampled frame's roll starts from: the x axis (the y axis for z within
    26 degrees of x) made orthogonal to the unit z."""
    a0, a1 = (1.0, 0.0) if abs(z0) < 0.9 else (0.0, 1.0)
    dot = a0 * z0 + a1 * z1 + 0.0 * z2
    return _unit_or_zero(a0 - dot * z0, a1 - dot * z1, 0.0 - dot * z2)


@numba.njit(cache=True)
def _sample_frames(pts, unit, idx, d, roll, ref, roll_noise, shift):  # pragma: no cover - compiled
    """sample_grasps' frames (n,4,4) from its draws, with numpy's arithmetic (the same bits):
    the approach -unit[idx] tilted by the rotation vector d (n,2) in its tangent basis, rolled
    by roll (n,) or, with ref (n,3), by ref's angle plus roll_noise (n,), at pts[idx] + shift."""
    n = len(idx)
    T = np.zeros((n, 4, 4))
    for i in range(n):
        k = idx[i]
        z0, z1, z2 = -unit[k, 0], -unit[k, 1], -unit[k, 2]
        t10, t11, t12 = _tangent_x(z0, z1, z2)
        t20, t21, t22 = _cross(z0, z1, z2, t10, t11, t12)
        w0 = d[i, 0] * t10 + d[i, 1] * t20
        w1 = d[i, 0] * t11 + d[i, 1] * t21
        w2 = d[i, 0] * t12 + d[i, 1] * t22
        ang = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        # Rodrigues for ω ⟂ z0: z = z0 cos|ω| + (ω̂ × z0) sin|ω|
        u0, u1, u2 = _unit_or_zero(w0, w1, w2)
        c0, c1, c2 = _cross(u0, u1, u2, z0, z1, z2)
        ca, sa = math.cos(ang), math.sin(ang)
        z0, z1, z2 = _unit_or_zero(z0 * ca + c0 * sa, z1 * ca + c1 * sa, z2 * ca + c2 * sa)
        x0, x1, x2 = _tangent_x(z0, z1, z2)
        y0, y1, y2 = _cross(z0, z1, z2, x0, x1, x2)
        r = roll[i]
        if len(ref):
            # the reference's angle in that basis, turned by the Gaussian δα
            r = math.atan2(ref[i, 0] * y0 + ref[i, 1] * y1 + ref[i, 2] * y2,
                           ref[i, 0] * x0 + ref[i, 1] * x1 + ref[i, 2] * x2) + roll_noise[i]
        cr, sr = math.cos(r), math.sin(r)
        x0, x1, x2 = cr * x0 + sr * y0, cr * x1 + sr * y1, cr * x2 + sr * y2
        y0, y1, y2 = _cross(z0, z1, z2, x0, x1, x2)
        T[i, 0, 0], T[i, 1, 0], T[i, 2, 0] = x0, x1, x2
        T[i, 0, 1], T[i, 1, 1], T[i, 2, 1] = y0, y1, y2
        T[i, 0, 2], T[i, 1, 2], T[i, 2, 2] = z0, z1, z2
        T[i, 0, 3], T[i, 1, 3], T[i, 2, 3] = pts[k, 0] + shift[i, 0], pts[k, 1] + shift[i, 1], pts[k, 2] + shift[i, 2]
        T[i, 3, 3] = 1.0
    return T


def lean_from_walls(T_cam_from_grasp: np.ndarray, T_cam_from_bin: np.ndarray, inner_lo_bin: np.ndarray,
                    inner_hi_bin: np.ndarray, within_m: float, lean_deg: float, groups: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Parallel-jaw grasp frames (n,4,4) near a bin wall and closing along it, every second of
    them turned by lean_deg about its closing axis x (through its origin) so that the approach z
    tilts towards the nearest wall: the gripper's back, and the arm's wrist behind it, move away
    from that wall, which they otherwise meet above a part lying beside it. Turning about x keeps
    both fingertips at the same depth. A frame counts as closing along the wall when x is at least
    60 degrees off the wall's normal (within 30 degrees of the wall). The bin's inside is the box
    [inner_lo_bin, inner_hi_bin] (3,) of frame T_cam_from_bin with walls at its x and y faces.
    groups (n,) int, non-decreasing: frames of several calls at once, every second counted within
    each group (as one call per group would). Returns the frames and which of them lean (n,) bool."""
    T = np.array(T_cam_from_grasp, dtype=np.float64).reshape(-1, 4, 4)
    leaned = np.zeros(len(T), bool)
    if len(T) == 0 or lean_deg <= 0:
        return T, leaned
    R_cb, t_cb = T_cam_from_bin[:3, :3], T_cam_from_bin[:3, 3]
    origin_bin = (T[:, :3, 3] - t_cb) @ R_cb
    # distances to the walls at +x, -x, +y, -y and their outward normals
    dist = np.stack([inner_hi_bin[0] - origin_bin[:, 0], origin_bin[:, 0] - inner_lo_bin[0],
                     inner_hi_bin[1] - origin_bin[:, 1], origin_bin[:, 1] - inner_lo_bin[1]], axis=1)
    out_bin = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    nearest = np.argmin(dist, axis=1)
    n_cam = out_bin[nearest] @ R_cb.T
    x, y = T[:, :3, 0], T[:, :3, 1]
    along = np.abs(np.sum(x * n_cam, axis=1)) <= 0.5
    near = np.flatnonzero((dist[np.arange(len(T)), nearest] <= within_m) & along)
    if groups is None:
        near = near[1::2]
    else:
        g = np.asarray(groups)[near]
        # each one's rank among its group's frames near a wall: every second of them
        near = near[(np.arange(len(near)) - np.searchsorted(g, g, side="left")) % 2 == 1]
    # about x by +a, z turns towards -y: the sign that turns it towards the wall's outward normal
    a = np.deg2rad(lean_deg) * np.where(np.sum(y[near] * n_cam[near], axis=1) < 0, 1.0, -1.0)
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    y0, z0 = T[near, :3, 1].copy(), T[near, :3, 2].copy()
    T[near, :3, 1] = c * y0 + s * z0
    T[near, :3, 2] = c * z0 - s * y0
    leaned[near] = True
    return T, leaned


# ---------------------------------------------------------------------------------------------
# parallel jaw: antipodal contacts on the model

@dataclasses.dataclass(frozen=True, eq=False)
class ObjectScene:
    """One object's mesh at its estimated pose in the camera frame: the open3d RaycastingScene
    (float32, Embree) to find the triangles, holding the mesh in frame `mesh` (rays are taken there
    by T_mesh_from_cam (4,4)), and the float64 vertices (V,3) in the camera frame / faces (F,3) to
    re-intersect the hit triangles exactly."""

    raycasting: Any
    vertices_cam: np.ndarray
    faces: np.ndarray
    T_mesh_from_cam: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))


def _raycasting(vertices: np.ndarray, faces: np.ndarray) -> Any:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh(o3d.core.Tensor(vertices.astype(np.float32)),
                                                    o3d.core.Tensor(faces.astype(np.int32))))
    return scene


def object_scene(vertices_cam: np.ndarray, faces: np.ndarray) -> ObjectScene:
    """Build the ray-casting scene of a mesh (vertices (V,3) metres in the camera frame, i.e. the
    model's vertices_m at T_cam_from_obj; faces (F,3) int) once per object instance."""
    v = np.asarray(vertices_cam, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces: expected vertex indices in [0, V)")
    return ObjectScene(_raycasting(v, f), v, f)


# one ray-casting scene per object model, in its own frame: every instance of it shares it
_MODEL_SCENES: "weakref.WeakKeyDictionary[Any, Any]" = weakref.WeakKeyDictionary()


def posed_object_scene(model: Any, T_cam_from_obj: np.ndarray) -> ObjectScene:
    """object_scene of an ObjectModel at T_cam_from_obj (4,4), the rays cast on the model's own
    scene (built once per model) after mapping them into the object frame. Embree only picks the
    triangle each ray meets: the contact is then re-intersected with it in the camera frame."""
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    v_obj = np.asarray(model.vertices_m, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(model.faces, dtype=np.int64).reshape(-1, 3)
    scene = _MODEL_SCENES.get(model)
    if scene is None:
        scene = _MODEL_SCENES[model] = _raycasting(v_obj, f)
    return ObjectScene(scene, v_obj @ T[:3, :3].T + T[:3, 3], f, transforms.invert(T))


@dataclasses.dataclass(frozen=True, eq=False)
class AntipodalResult:
    """Where closing parallel jaws touch the part. contacts_cam (2,3): finger 1's (coming from −x)
    and finger 2's (from +x) contact points, metres, camera frame; normals_into (2,3): unit triangle
    normals there pointing into the part (finger 1's ≈ +x, finger 2's ≈ −x); width_m: distance
    between the contacts along the closing axis; depth_m: the grasp-frame z of the slice they lie in;
    closing_axis_cam (3,): the grasp x in the camera frame."""

    contacts_cam: np.ndarray
    normals_into: np.ndarray
    width_m: float
    depth_m: float
    closing_axis_cam: np.ndarray


def antipodal_contacts(mesh_scene: ObjectScene, T_cam_from_grasp: np.ndarray, max_opening_m: float,
                       depth_offsets_m: tuple[float, ...] = (0.0,)) -> AntipodalResult | None:
    """Contacts of a parallel jaw at T_cam_from_grasp (4,4) on the mesh (`object_scene`).

    For each depth d of depth_offsets_m (grasp-frame z, metres; + = further along the approach),
    two rays along the closing line through (0, 0, d): from x = −max_opening_m/2 towards +x (finger
    1) and from x = +max_opening_m/2 towards −x (finger 2). Each first hit within the opening is a
    contact, re-intersected with its triangle in float64 (exact for planar faces). A slice counts
    when both rays hit and finger 1's contact lies before finger 2's (otherwise a ray started inside
    the part: it is wider than the opening there). Of the valid slices the widest is returned (the
    closing jaws stop at the widest section between them; equal widths: the first listed). None when no slice is valid (nothing
    between the fingers, or wider than the opening)."""
    return antipodal_contacts_many(mesh_scene, np.asarray(T_cam_from_grasp, dtype=np.float64)[None], max_opening_m,
                                   depth_offsets_m)[0]


def antipodal_contacts_many(mesh_scene: ObjectScene, T_cam_from_grasp: np.ndarray, max_opening_m: float,
                            depth_offsets_m: tuple[float, ...] = (0.0,)) -> list[AntipodalResult | None]:
    """`antipodal_contacts` at each of n grasps (n,4,4), all rays cast in one call."""
    if not (np.isfinite(max_opening_m) and max_opening_m > 0):
        raise ValueError("max_opening_m: expected a width > 0 in metres")
    depths = np.asarray(depth_offsets_m, dtype=np.float64).reshape(-1)
    if depths.size == 0 or not np.all(np.isfinite(depths)):
        raise ValueError("depth_offsets_m: expected one or more finite depths in metres")
    import open3d as o3d

    Ts = np.asarray(T_cam_from_grasp, dtype=np.float64).reshape(-1, 4, 4)
    if len(Ts) == 0:
        return []
    x = Ts[:, :3, 0] / np.linalg.norm(Ts[:, :3, 0], axis=1, keepdims=True)  # (n,3)
    z = Ts[:, :3, 2]
    h = max_opening_m / 2
    k = len(depths)
    centres = Ts[:, None, :3, 3] + depths[None, :, None] * z[:, None]  # (n,k,3)
    xk = np.broadcast_to(x[:, None], centres.shape)
    # per grasp: finger 1 rows, then finger 2 rows
    origins = np.concatenate([centres - h * xk, centres + h * xk], axis=1).reshape(-1, 3)
    dirs = np.concatenate([xk, -xk], axis=1).reshape(-1, 3)
    M = mesh_scene.T_mesh_from_cam
    rays = np.concatenate([origins @ M[:3, :3].T + M[:3, 3], dirs @ M[:3, :3].T], axis=1).astype(np.float32)
    hit = mesh_scene.raycasting.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t_hit)
    # float64 re-intersection with the hit triangle's plane: float32 Embree hits are off by ~1e-7 m
    v, f = mesh_scene.vertices_cam, mesh_scene.faces
    normals = np.zeros((len(rays), 3))
    if np.any(ok):
        tri = v[f[prim[ok]]]  # (m,3,3)
        nf = _normalized(transforms.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        den = np.sum(nf * dirs[ok], axis=1)
        exact = np.abs(den) > 1e-9
        t64 = np.where(exact, np.sum(nf * (tri[:, 0] - origins[ok]), axis=1) / np.where(exact, den, 1.0), t_hit[ok])
        t_hit[ok] = t64
        # into the part: the ray enters it at its first hit, so the inward normal goes with the ray
        normals[ok] = np.where((den < 0)[:, None], -nf, nf)
    ok &= t_hit <= 2 * h + 1e-9
    # every grasp's slices at once (the arithmetic of one slice at a time, element by element)
    n = len(Ts)
    rows = 2 * k * np.arange(n)[:, None] + np.arange(k)[None, :]  # (n,k) finger 1's ray; finger 2's is k on
    a, b = rows.reshape(-1), (rows + k).reshape(-1)
    xr = np.repeat(x, k, axis=0)  # (n*k,3) each slice's closing axis
    t = np.where(ok, t_hit, 0.0)  # a miss's inf would only make NaNs (and warnings) where `valid` is False
    p1 = origins[a] + t[a][:, None] * xr
    p2 = origins[b] - t[b][:, None] * xr
    d = p2 - p1
    width = d[:, 0] * xr[:, 0] + d[:, 1] * xr[:, 1] + d[:, 2] * xr[:, 2]
    into_a = normals[a, 0] * xr[:, 0] + normals[a, 1] * xr[:, 1] + normals[a, 2] * xr[:, 2]
    into_b = normals[b, 0] * xr[:, 0] + normals[b, 1] * xr[:, 1] + normals[b, 2] * xr[:, 2]
    # a finger ray that starts inside the part first meets the face it leaves by: then both rays
    # hit the same face and the "width" is 0; no contact pair there
    valid = (ok[a] & ok[b] & (width > 1e-6) & (into_a > 0) & (into_b < 0)).reshape(n, k)
    width = width.reshape(n, k)
    pick = np.full(n, -1)
    best_w = np.zeros(n)
    for i in range(k):  # ties (round-off): the first slice listed
        better = valid[:, i] & ((pick < 0) | (width[:, i] > best_w + 1e-9))
        pick[better], best_w[better] = i, width[better, i]
    out: list[AntipodalResult | None] = [None] * n
    for g in np.flatnonzero(pick >= 0).tolist():
        j = g * k + int(pick[g])
        out[g] = AntipodalResult(np.array([p1[j], p2[j]]), normals[[a[j], b[j]]], float(best_w[g]),
                                 float(depths[pick[g]]), x[g].copy())
    return out


def friction_cone_ok(normals_into: np.ndarray, closing_axis: np.ndarray, mu: float) -> np.ndarray:
    """(n,) bool: is each contact normal (n,3) within the friction cone about the closing line
    (3,) or (n,3) — angle between the normal and ±closing_axis <= atan(mu), so the finger's squeeze
    along the closing line does not make the contact slide (Nguyen 1988). The sign of the axis does
    not matter: a first hit's inward normal always goes along its finger's push."""
    if not (np.isfinite(mu) and mu >= 0):
        raise ValueError("mu: expected a friction coefficient >= 0")
    n = _normalized(np.asarray(normals_into, dtype=np.float64).reshape(-1, 3))
    a = _normalized(np.broadcast_to(np.asarray(closing_axis, dtype=np.float64), n.shape).copy())
    cos = np.abs(np.sum(n * a, axis=1))
    valid = (np.linalg.norm(n, axis=1) > 0) & (np.linalg.norm(a, axis=1) > 0)
    return valid & (np.arccos(np.clip(cos, -1.0, 1.0)) <= np.arctan(mu) + 1e-9)


# ---------------------------------------------------------------------------------------------
# suction: seal on the patch under the cup

@numba.njit(cache=True)
def _quantile(sorted_values, q):  # pragma: no cover - compiled
    """np.quantile(values, q) (its default 'linear' method, the same arithmetic) of values
    already sorted."""
    n = len(sorted_values)
    pos = q * (n - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, n - 1)
    g = pos - lo
    a, b = sorted_values[lo], sorted_values[hi]
    return b - (b - a) * (1 - g) if g >= 0.5 else a + (b - a) * g


@dataclasses.dataclass(frozen=True, eq=False)
class SealResult:
    """ok, or reason "seal_gap" (too few points under the cup or its rim not covered: the patch is
    smaller than the cup or has holes), "seal_uneven" (max_deviation_m > the tolerance) or
    "seal_tilt" (tilt_deg > the maximum). max_deviation_m: spread (max − min, trimmed) of the
    points' distances to the fitted plane — the largest gap the lip must bridge; tilt_deg: angle
    between the approach and the plane's normal; normal_cam (3,): the plane's unit normal out of the
    surface (against the approach); contact_cam (3,): where the approach axis meets the plane;
    coverage: share of rim sectors holding points; num_points: points under the cup. NaN / zeros
    when fewer than 3 points lie under the cup."""

    ok: bool
    reason: str | None
    max_deviation_m: float
    tilt_deg: float
    normal_cam: np.ndarray
    contact_cam: np.ndarray
    coverage: float
    num_points: int


def suction_seal(points_cam: np.ndarray, T_cam_from_grasp: np.ndarray, cup_radius_m: float, seal_tolerance_m: float,
                 max_tilt_deg: float, p: SurfaceParams = SurfaceParams(), grid: PointGrid | None = None) -> SealResult:
    """Can a cup of cup_radius_m seal at T_cam_from_grasp (4,4; z = approach, origin at the lip's
    centre) on the surface points (N,3) near it (camera frame)? The points within cup_radius_m of
    the approach axis (distance in the grasp xy plane, any z) get a least-squares plane. Checks, in
    this order: a gap (fewer than p.seal_min_points points, or fewer than p.seal_min_coverage of the
    p.seal_sectors angular sectors of the rim band [(1 − p.seal_rim_band)·r, r] hold a point),
    unevenness (spread of the distances to the plane, averaged per cell of the disk, >
    seal_tolerance_m) and tilt (plane normal vs approach > max_tilt_deg). grid: a PointGrid of
    the same points (made here without one; non-finite points are dropped), so that only those
    near the axis are looked at."""
    return suction_seals(points_cam, np.asarray(T_cam_from_grasp, dtype=np.float64)[None], cup_radius_m,
                         seal_tolerance_m, max_tilt_deg, p, grid)[0]


def suction_seals(points_cam: np.ndarray, T_cam_from_grasp: np.ndarray, cup_radius_m: float, seal_tolerance_m: float,
                  max_tilt_deg: float, p: SurfaceParams = SurfaceParams(), grid: PointGrid | None = None
                  ) -> list[SealResult]:
    """`suction_seal` at each of n grasps T_cam_from_grasp (n,4,4) on the same points, in one
    compiled pass (a call per grasp costs more than the fit)."""
    if not (math.isfinite(cup_radius_m) and cup_radius_m > 0):
        raise ValueError("cup_radius_m: expected a radius > 0 in metres")
    if not (math.isfinite(seal_tolerance_m) and seal_tolerance_m >= 0):
        raise ValueError("seal_tolerance_m: expected a length >= 0 in metres")
    if not (math.isfinite(max_tilt_deg) and 0 <= max_tilt_deg <= 90):
        raise ValueError("max_tilt_deg: expected an angle in [0, 90] degrees")
    Ts = np.ascontiguousarray(T_cam_from_grasp, dtype=np.float64).reshape(-1, 4, 4)
    if grid is None:
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        grid = PointGrid(pts[np.all(np.isfinite(pts), axis=1)])
    # every point of the grid lies within `reach` of a grasp's origin: its box is the whole axis
    corners = grid.lo + _CORNER_BITS * (grid.dims * grid.cell_m)
    reach = np.sqrt(np.max(np.sum((corners[None] - Ts[:, None, :3, 3]) ** 2, axis=2), axis=1)) + grid.cell_m
    n, coverage, spread, tilt, normal, contact = _seals(
        grid.arrays, Ts, float(cup_radius_m), reach, float(p.seal_rim_band), int(p.seal_sectors),
        float(p.seal_outlier_fraction), _sector_bounds(int(p.seal_sectors)))
    # batched R @ v (the arithmetic of one 3x3 @ 3 product; einsum's differs in the last bit)
    normal_cam = (Ts[:, :3, :3] @ normal[..., None])[..., 0]
    contact_cam = (Ts[:, :3, :3] @ contact[..., None])[..., 0] + Ts[:, :3, 3]
    out = []
    for k in range(len(Ts)):
        if n[k] < 3:
            nan3 = np.full(3, np.nan)
            out.append(SealResult(False, "seal_gap", float("nan"), float("nan"), nan3, nan3, 0.0, int(n[k])))
            continue
        if n[k] < p.seal_min_points or coverage[k] < p.seal_min_coverage - 1e-12:
            reason = "seal_gap"
        elif spread[k] > seal_tolerance_m:
            reason = "seal_uneven"
        elif tilt[k] > max_tilt_deg:
            reason = "seal_tilt"
        else:
            reason = None
        out.append(SealResult(reason is None, reason, float(spread[k]), float(tilt[k]), normal_cam[k], contact_cam[k],
                              float(coverage[k]), int(n[k])))
    return out


@numba.njit(cache=True, parallel=True)
def _seals(grid, Ts, r, reach, rim_band, sectors, f, bounds):  # pragma: no cover - compiled
    """_seal at each of the grasps Ts (n,4,4), reach (n,): arrays of its figures (the grasps on
    every core)."""
    k = Ts.shape[0]
    n = np.zeros(k, np.int64)
    coverage = np.zeros(k)
    spread = np.full(k, np.nan)
    tilt = np.full(k, np.nan)
    normal = np.zeros((k, 3))
    contact = np.zeros((k, 3))
    for i in numba.prange(k):
        n[i], coverage[i], spread[i], tilt[i], normal[i], contact[i] = _seal(
            grid, np.ascontiguousarray(Ts[i]), r, reach[i], rim_band, sectors, f, bounds)
    return n, coverage, spread, tilt, normal, contact


@numba.njit(cache=True)
def _sector(x, y, sectors, bounds):  # pragma: no cover - compiled
    """The rim sector of the point (x, y) of the cup's plane: floor((atan2(y, x) + π) / 2π ·
    sectors), by comparing pseudo-angles with the sector bounds (no trigonometry; a point within
    round-off of a bound may land in the sector beside). bounds: _sector_bounds(sectors)."""
    if x == 0.0 and y == 0.0:
        return sectors // 2  # atan2(0, 0) = 0: half a turn from the sectors' start
    # atan2(y, x) + π is the angle of (-x, -y) from +x
    a = _pseudo_angle(-x, -y)
    # the bounds ascend: the sector is how many of them a reaches (counted without branches, which
    # a point's angle would mispredict)
    s = 0
    for b in range(sectors - 1):
        s += a >= bounds[b]
    return s


@functools.lru_cache(maxsize=8)
def _sector_bounds(sectors: int) -> np.ndarray:
    """The pseudo-angles (_pseudo_angle) of the bounds 2πk / sectors, k = 1..sectors - 1, between
    the rim's sectors (read-only)."""
    a = 2 * np.pi * np.arange(1, sectors) / sectors
    b = np.array([_pseudo_angle(math.cos(t), math.sin(t)) for t in a], np.float64)
    b.flags.writeable = False
    return b


@numba.njit(cache=True)
def _pseudo_angle(u, v):  # pragma: no cover - compiled
    """A number in [0, 4] that grows with the angle of (u, v) from +x counter-clockwise (the
    diamond angle: no trigonometry)."""
    if v >= 0:
        if u > 0 and v == 0 and math.copysign(1.0, v) < 0:
            return 4.0  # (u, -0): a full turn less a hair, as atan2(-0, ·) is -0 (its sign of zero)
        return v / (u + v) if u >= 0 else 1.0 - u / (v - u)
    return 2.0 - v / (-u - v) if u < 0 else 3.0 + u / (u - v)


@numba.njit(cache=True)
def _seal(grid, T, r, reach, rim_band, sectors, f, bounds):  # pragma: no cover - compiled
    """suction_seal's figures from the points within r of the approach axis (grasp frame):
    (count, rim coverage, trimmed spread of the cell means, tilt in degrees, the plane's normal
    and the axis' meeting point with it, both in the grasp frame). bounds: _sector_bounds."""
    _, q = _crop_any(grid, T, np.array([-r, -r, -reach]), np.array([r, r, reach]))
    r2 = r * r
    rim2 = ((1 - rim_band) * r) ** 2
    ring2 = 0.5 * r2
    rim_hit = np.zeros(sectors, np.bool_)
    cell = np.empty(len(q), np.int64)
    n = 0
    cx = cy = cz = 0.0
    # one pass: the points under the cup (compacted to the front of q), their sector and ring
    # cell, the rim's sectors and the centroid
    for i in range(len(q)):
        x, y = q[i, 0], q[i, 1]
        d2 = x * x + y * y
        if d2 > r2:
            continue
        s = _sector(x, y, sectors, bounds)
        if d2 >= rim2:
            rim_hit[s] = True
        cell[n] = s * 2 + (1 if d2 >= ring2 else 0)
        q[n, 0], q[n, 1], q[n, 2] = x, y, q[i, 2]
        cx += x
        cy += y
        cz += q[i, 2]
        n += 1
    if n < 3:
        return n, 0.0, np.nan, np.nan, np.zeros(3), np.zeros(3)
    coverage = rim_hit.sum() / sectors
    cx, cy, cz = cx / n, cy / n, cz / n
    sxx = sxy = sxz = syy = syz = szz = 0.0
    for i in range(n):
        dx, dy, dz = q[i, 0] - cx, q[i, 1] - cy, q[i, 2] - cz
        sxx += dx * dx
        sxy += dx * dy
        sxz += dx * dz
        syy += dy * dy
        syz += dy * dz
        szz += dz * dz
    # the plane's normal: the scatter matrix's eigenvector of the smallest eigenvalue
    n0, n1, n2 = _smallest_eigenvector(sxx, sxy, sxz, syy, syz, szz)
    if n2 > 0:  # out of the surface, towards the gripper: against the approach +z
        n0, n1, n2 = -n0, -n1, -n2
    # the spread of the surface, not of the sensor's speckle: distances averaged per cell of the
    # cup's disk (sectors x 2 rings), then trimmed; a step or an edge moves whole cells,
    # millimetre noise on a flat patch averages out
    sums = np.zeros(2 * sectors)
    counts = np.zeros(2 * sectors, np.int64)
    for i in range(n):
        d = (q[i, 0] - cx) * n0 + (q[i, 1] - cy) * n1 + (q[i, 2] - cz) * n2
        sums[cell[i]] += d
        counts[cell[i]] += 1
    m = 0
    for c in range(2 * sectors):
        if counts[c] >= 3:
            m += 1
    if m >= 2:
        means = np.empty(m)
        m = 0
        for c in range(2 * sectors):
            if counts[c] >= 3:
                means[m] = sums[c] / counts[c]
                m += 1
    else:
        means = np.empty(n)
        for i in range(n):
            means[i] = (q[i, 0] - cx) * n0 + (q[i, 1] - cy) * n1 + (q[i, 2] - cz) * n2
    means = np.sort(means)
    if f > 0:
        spread = _quantile(means, 1 - f) - _quantile(means, f)
    else:
        spread = means[-1] - means[0]
    tilt = np.degrees(np.arccos(min(max(-n2, -1.0), 1.0)))
    normal = np.array([n0, n1, n2])
    contact = np.array([cx, cy, cz])
    if abs(n2) > 1e-6:
        # the approach axis (0, 0, s) meets the plane where (s·ẑ − centroid)·n = 0
        contact = np.array([0.0, 0.0, (cx * n0 + cy * n1 + cz * n2) / n2])
    return n, coverage, spread, tilt, normal, contact
