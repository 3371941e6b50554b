"""Keypoint permutations from an object's symmetries, for symmetry-aware keypoint loss and matching.

Convention: a permutation row `p` says that the symmetry S (T_obj_from_obj) carries keypoint i onto
keypoint p[i] (S @ kp_i = kp_p[i]). An instance at pose T looks the same at pose T @ S, under which
keypoint i sits where keypoint p[i] sits at T; so the equally valid label of a ground truth `gt`
(K, ...) is `gt[p]`.
"""

from __future__ import annotations

import numpy as np


def _match(mapped: np.ndarray, points: np.ndarray, tol_m: float) -> np.ndarray | None:
    """Index j of the keypoint each mapped point lands on (within tol_m), or None unless a bijection."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    d = np.linalg.norm(mapped[:, None, :] - points[None, :, :], axis=-1)  # (K, K) m
    j = np.argmin(d, axis=1)
    if np.any(d[np.arange(len(points)), j] > tol_m) or len(set(j.tolist())) != len(points):
        return None
    return j.astype(np.int64)


def keypoint_permutations(points_obj: np.ndarray, symmetries: np.ndarray, tol_m: float = 1e-5) -> np.ndarray:
    """(P, K) int64: the identity first, then one row per distinct permutation that a symmetry
    (S, 4, 4) T_obj_from_obj maps the keypoint set (K, 3) m onto. Symmetries that move a keypoint
    off the set (e.g. a half turn that carries the front face's corners to the back face) give none.
    Only discrete symmetries: a continuous axis has no finite permutation set."""
    pts = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3)
    k = len(pts)
    rows = [np.arange(k, dtype=np.int64)]
    for T in np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4):
        p = _match(pts @ T[:3, :3].T + T[:3, 3], pts, tol_m)
        if p is not None and not any(np.array_equal(p, r) for r in rows):
            rows.append(p)
    return np.stack(rows)


def mirror_flip_index(points_obj: np.ndarray, tol_m: float = 1e-5) -> np.ndarray | None:
    """(K,) int64: the keypoint that keypoint i becomes after a horizontal image flip, or None.

    A flipped image shows the mirror image of the part; it labels like the part itself only if a
    reflection of the object maps the keypoints onto each other. Tries the reflections through the
    object's x = 0, y = 0 and z = 0 planes in that order and returns the first that maps the set
    onto itself (a reflection, so the result is an involution)."""
    pts = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3)
    for axis in range(3):
        mirror = np.ones(3)
        mirror[axis] = -1.0
        p = _match(pts * mirror, pts, tol_m)
        if p is not None:
            return p
    return None


def symmetry_group(symmetries: np.ndarray, tol: float = 1e-6, max_size: int = 256) -> np.ndarray:
    """(G, 4, 4): the identity first, then the given symmetries (S, 4, 4) T_obj_from_obj and every
    product of them, in order of discovery (deterministic), until the set is closed under
    composition (at most `max_size` members). A symmetry list that omits products (e.g. only the
    generators of a group) thus still gives one canonical member per symmetry class."""
    group = [np.eye(4)]
    for S in np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4):
        if not any(np.allclose(S, G, atol=tol) for G in group):
            group.append(S.copy())
    i = 0
    while i < len(group) and len(group) < max_size:
        for j in range(len(group)):
            P = group[i] @ group[j]
            if not any(np.allclose(P, G, atol=tol) for G in group):
                group.append(P)
                if len(group) >= max_size:
                    break
        i += 1
    return np.stack(group)


_GROUPS: dict[bytes, np.ndarray] = {}  # symmetry_group of each symmetry list seen, by its bytes


def canonical_pose(T_cam_from_obj: np.ndarray, symmetries_discrete: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """The one member of the symmetry class {T @ S : S in the group of `symmetries_discrete`} that a
    pose estimate reports, so that equivalent poses of a symmetric part read the same.

    Rule: the member whose rotation is closest to the identity, i.e. whose object axes point most
    nearly along the camera's x, y, z axes (largest trace of R_cam_from_obj, the geodesic distance
    to the camera frame being arccos((trace - 1) / 2)). Members within `tol` of the best trace are
    tied; among them the lexicographically largest rotation matrix (row-major, rounded to 9
    decimals) wins. The group is closed under composition first (`symmetry_group`), so every member
    of a class maps to the same canonical pose (up to rounding of the matrix products). With no
    symmetries the pose is returned unchanged (as a float64 copy)."""
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    syms = np.asarray(symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    if len(syms) == 0:
        return T.copy()
    key = syms.tobytes()
    group = _GROUPS.get(key)
    if group is None:
        group = _GROUPS.setdefault(key, symmetry_group(syms))
    members = T[None] @ group
    traces = np.trace(members[:, :3, :3], axis1=1, axis2=2)
    tied = np.flatnonzero(traces >= traces.max() - tol)
    keys = [tuple(np.round(members[k, :3, :3].ravel(), 9)) for k in tied]
    best = tied[max(range(len(tied)), key=lambda i: keys[i])]
    return members[best].copy()
