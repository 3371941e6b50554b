"""Rotations: matrices (3,3) <-> quaternions with explicit order in the name, rotation vectors.

Quaternions are unit, scalar-last `xyzw` (pybullet, ROS, scipy) or scalar-first `wxyz` (BOP tools,
Eigen's constructor). Rotation vectors are axis * angle in radians. Backed by scipy.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def matrix_from_quat_xyzw(q) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def quat_xyzw_from_matrix(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return np.where(q[..., 3:4] < 0, -q, q)


def matrix_from_quat_wxyz(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return matrix_from_quat_xyzw(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def quat_wxyz_from_matrix(R) -> np.ndarray:
    q = quat_xyzw_from_matrix(R)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def matrix_from_rotvec(rotvec) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()


def rotvec_from_matrix(R) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def matrix_from_axis_angle(axis, angle_rad: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return matrix_from_rotvec(axis / np.linalg.norm(axis) * angle_rad)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed rotation matrix (3,3) from `rng` (deterministic for a seeded rng)."""
    q = rng.normal(size=4)
    return matrix_from_quat_xyzw(q / np.linalg.norm(q))


def angle_between_rad(R_a, R_b) -> float:
    """Geodesic angle (radians) of R_a^T R_b."""
    R = np.asarray(R_a, dtype=np.float64).T @ np.asarray(R_b, dtype=np.float64)
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def look_at_matrix(eye, target, up_hint) -> np.ndarray:
    """Rotation (3,3) of an OpenCV camera at `eye` looking at `target`: columns are the camera's
    x (right), y (down), z (forward) axes in the world frame; y is kept close to -up_hint."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    down = -np.asarray(up_hint, dtype=np.float64)
    y = down - z * np.dot(down, z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("up_hint is parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)
