"""Pinhole camera in the OpenCV optical frame (x right, y down, z forward), pixels with the centre
of the top-left pixel at (0, 0). K is (3,3) float64; depth is z along the optical axis in metres."""

from __future__ import annotations

import numpy as np


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Pixels (N,2) of points (N,3) in the camera frame (z must be > 0)."""
    p = np.asarray(points_cam, dtype=np.float64)
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def project_T(K: np.ndarray, T_cam_from_src: np.ndarray, points_src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N,2) and depths z (N,) in metres of points (N,3) given in frame `src`."""
    T = np.asarray(T_cam_from_src, dtype=np.float64)
    p_cam = np.asarray(points_src, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    return project(K, p_cam), p_cam[..., 2]


def back_project(K: np.ndarray, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Camera-frame points (N,3) of pixels uv (N,2) with z-depths (N,) in metres."""
    K = np.asarray(K, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth_m, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[..., 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def depth_to_points(K: np.ndarray, depth_m: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (N,3) in the camera frame of the valid (depth > 0, optional mask) pixels of an (H,W)
    depth map, and their pixel indices (N,2) as (row, col)."""
    depth_m = np.asarray(depth_m)
    valid = depth_m > 0
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    rows, cols = np.nonzero(valid)
    pts = back_project(K, np.stack([cols, rows], axis=1), depth_m[rows, cols])
    return pts, np.stack([rows, cols], axis=1)


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by (sx, sy), pixel-centre convention kept: c' = (c + 0.5) s - 0.5."""
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K
