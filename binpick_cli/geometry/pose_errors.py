"""Pose errors of an estimated object pose against the ground truth (pure numpy / scipy).

Poses are 4x4 float64 rigid transforms `T_cam_from_obj` in metres (p_cam = T @ p_obj); model
points are (P, 3) in the object frame, metres; `K` is the 3x3 pinhole matrix in pixels.

Symmetries are (S, 4, 4) transforms `T_obj_from_obj` with the identity first
(`symmetry_transforms`): an object at pose T_gt looks the same at T_gt @ S, so a symmetric error is
the minimum over S of the error against T_gt @ S (BOP's convention: R_gt·R_S, R_gt·t_S + t_gt).

The BOP'19 errors follow bop_toolkit (pose_error.py, pose_matching.py, misc.py):
MSSD = min_S max_x ||T_est x − T_gt S x|| (m), MSPD = min_S max_x ||π(T_est x) − π(T_gt S x)|| (px),
and an estimate is correct at threshold τ when its error is strictly below τ.
"""

from __future__ import annotations

import numpy as np


# -- helpers ------------------------------------------------------------------------------------------
def _T(T) -> np.ndarray:
    return np.asarray(T, dtype=np.float64).reshape(4, 4)


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (P,3) mapped by the rigid transform T (4,4)."""
    return pts @ T[:3, :3].T + T[:3, 3]


def _syms(symmetries) -> np.ndarray:
    if symmetries is None:
        return np.eye(4)[None]
    s = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    return s if len(s) else np.eye(4)[None]


def symmetry_transforms(discrete=None, continuous=(), max_step_rad: float = 2 * np.pi / 315) -> np.ndarray:
    """(S, 4, 4) T_obj_from_obj: the identity first, then the discrete symmetries (D, 4, 4) (identity
    excluded, metres), each composed with every step of a discretised continuous symmetry.

    `continuous`: dicts with `axis` (3,) and `offset_m` (3,) (a point on the axis, object frame, m);
    the rotation about it is sampled every 2π/ceil(2π/max_step_rad) rad, the angle 0 included, so the
    identity and the discrete symmetries themselves stay in the set. (bop_toolkit's default step:
    ceil(π / 0.01) = 315 steps per turn.)"""
    disc = [np.eye(4)]
    for S in np.asarray(discrete if discrete is not None else np.zeros((0, 4, 4)), dtype=np.float64).reshape(-1, 4, 4):
        if not np.allclose(S, np.eye(4)):
            disc.append(S)
    out = disc
    for c in continuous or ():
        axis = np.asarray(c["axis"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(c.get("offset_m", np.zeros(3)), dtype=np.float64)
        n = int(np.ceil(2 * np.pi / max_step_rad))
        steps = []
        for i in range(n):
            a = 2 * np.pi * i / n
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)  # Rodrigues
            C = np.eye(4)
            C[:3, :3], C[:3, 3] = R, offset - R @ offset  # rotation about the axis through `offset`
            steps.append(C)
        out = [C @ S for S in out for C in steps]
    return np.stack(out)


# -- rotation and translation -------------------------------------------------------------------------
def translation_error(T_est, T_gt) -> float:
    """||t_est − t_gt|| (m): distance between the two object origins in the camera frame."""
    return float(np.linalg.norm(_T(T_est)[:3, 3] - _T(T_gt)[:3, 3]))


def rotation_angle_deg(R_a, R_b) -> float:
    """Geodesic angle (deg, in [0, 180]) between rotations R_a and R_b (3,3): the angle of R_aᵀ R_b,
    from atan2(|sin|, cos) so that small angles keep their precision."""
    D = np.asarray(R_a, dtype=np.float64)[:3, :3].T @ np.asarray(R_b, dtype=np.float64)[:3, :3]
    c = (np.trace(D) - 1.0) / 2.0
    s = np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(s, c)))


def rotation_error_deg(T_est, T_gt) -> float:
    """Geodesic rotation error (deg) between the rotations of two poses (4,4)."""
    return rotation_angle_deg(_T(T_est)[:3, :3], _T(T_gt)[:3, :3])


def symmetric_rotation_error_deg(T_est, T_gt, symmetries=None) -> float:
    """min over the symmetries S (S,4,4) (identity included) of the geodesic angle (deg) between
    R_est and R_gt·R_S."""
    R_e, R_g = _T(T_est)[:3, :3], _T(T_gt)[:3, :3]
    return min(rotation_angle_deg(R_e, R_g @ S[:3, :3]) for S in _syms(symmetries))


def normal_error_deg(T_est, T_gt, normal_obj, symmetries=None) -> float:
    """Angle (deg) between the directions, in the camera frame, of the object-frame unit vector
    `normal_obj` (3,) (e.g. a class's view_normal_obj: the face the camera sees) under the estimated
    and the true pose: acos(R_est n · R_gt R_S n), minimum over the symmetries S."""
    n = np.asarray(normal_obj, dtype=np.float64).reshape(3)
    n = n / np.linalg.norm(n)
    a = _T(T_est)[:3, :3] @ n
    R_g = _T(T_gt)[:3, :3]
    best = np.inf
    for S in _syms(symmetries):
        b = R_g @ S[:3, :3] @ n
        ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))
        best = min(best, float(ang))
    return best


# -- point distances ----------------------------------------------------------------------------------
def add(T_est, T_gt, points_obj) -> float:
    """ADD (m): mean over the model points x (P,3) of ||T_est x − T_gt x|| (paper 001 eq. 7)."""
    p = np.asarray(points_obj, dtype=np.float64)
    return float(np.linalg.norm(_apply(_T(T_est), p) - _apply(_T(T_gt), p), axis=1).mean())


def adds(T_est, T_gt, points_obj, tree=None, model_points=None) -> float:
    """ADD-S (m): mean over the model points x (P,3) of the distance from T_gt x to the nearest
    point of the model (`model_points` (M,3), default `points_obj`) placed at T_est (scipy cKDTree).

    Distances are invariant under a rigid transform, so the query runs in the estimated object frame
    (T_est⁻¹ T_gt x against the model points): pass `tree` = cKDTree(model_points) to reuse it."""
    from scipy.spatial import cKDTree

    p = np.asarray(points_obj, dtype=np.float64)
    if tree is None:
        tree = cKDTree(p if model_points is None else np.asarray(model_points, dtype=np.float64))
    T_e, T_g = _T(T_est), _T(T_gt)
    R_e, t_e = T_e[:3, :3], T_e[:3, 3]
    q = (_apply(T_g, p) - t_e) @ R_e  # R_eᵀ (T_gt x − t_e), row-wise
    d, _ = tree.query(q, k=1)
    return float(np.mean(d))


def mssd(T_est, T_gt, points_obj, symmetries=None) -> float:
    """Maximum symmetry-aware surface distance (m, BOP'19): min over S of max over the model points x
    (P,3) of ||T_est x − T_gt S x||."""
    p = np.asarray(points_obj, dtype=np.float64)
    e = _apply(_T(T_est), p)
    T_g = _T(T_gt)
    return float(min(np.linalg.norm(e - _apply(T_g @ S, p), axis=1).max() for S in _syms(symmetries)))


def project(K, points_cam) -> np.ndarray:
    """Pixel coordinates (P,2) of camera-frame points (P,3) under the pinhole K (3,3), no distortion."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    h = points_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[:, :2] / h[:, 2:3]
    return np.where(np.isfinite(uv), uv, np.inf)  # a point on the camera plane projects to infinity


def mspd(T_est, T_gt, K, points_obj, symmetries=None) -> float:
    """Maximum symmetry-aware projection distance (px, BOP'19): min over S of max over the model
    points x (P,3) of ||π(T_est x) − π(T_gt S x)||, π the pinhole projection by K (3,3)."""
    p = np.asarray(points_obj, dtype=np.float64)
    e = project(K, _apply(_T(T_est), p))
    T_g = _T(T_gt)
    return float(min(np.linalg.norm(e - project(K, _apply(T_g @ S, p)), axis=1).max()
                     for S in _syms(symmetries)))


# -- accuracy curves ----------------------------------------------------------------------------------
def pass_rate(errors, thresholds) -> np.ndarray:
    """Fraction of `errors` (N,) strictly below each threshold (T,); a miss is an error of +inf."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        return np.zeros(len(t))
    return (e[None, :] < t[:, None]).mean(axis=1)


def accuracy_auc(errors, max_threshold: float) -> float:
    """Normalised area under the accuracy-threshold curve (pass rate vs threshold) over
    [0, max_threshold] (paper 001 §V-B, Fig. 8: ADD up to 0.1 m), in [0, 1].

    Exact for the step curve: each error e contributes max(0, 1 − e / max_threshold), so a perfect
    pose gives 1, one at or beyond the maximum (or a miss, +inf) 0. Empty input: 0."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        return 0.0
    return float(np.clip(1.0 - e / float(max_threshold), 0.0, 1.0).mean())


def greedy_match(errors, valid, threshold: float) -> np.ndarray:
    """bop_toolkit's match_poses for one image and object: estimates (rows of `errors` (E,G), already
    in decreasing score order) take, in turn, the valid (G,) not yet matched ground truth with the
    smallest error strictly below `threshold` (the first on ties). Returns (E,) GT index or -1."""
    err = np.asarray(errors, dtype=np.float64).reshape(len(errors), -1)
    free = np.asarray(valid, dtype=bool).reshape(-1).copy()
    out = np.full(len(err), -1, dtype=np.int64)
    for i, row in enumerate(err):
        cand = np.flatnonzero(free & (row < threshold))
        if len(cand):
            j = int(cand[np.argmin(row[cand])])
            out[i] = j
            free[j] = False
    return out

