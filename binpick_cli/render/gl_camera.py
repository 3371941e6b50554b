"""OpenCV intrinsics/extrinsics -> pybullet (OpenGL) view and projection matrices, and back.

Convention mapping, stated once: OpenCV camera frame `cam` has x right, y down, z forward; the
OpenGL eye frame has y up, z backward, so T_gl_from_cv = diag(1, -1, -1, 1). pybullet reads both
matrices column-major, hence the transposes.

TinyRenderer samples each pixel at the integer corner of its window coordinates, and pybullet
flips rows (GL row r becomes image row H - 1 - r). So with cx used as is and cy + 1 in the
projection, rendered pixel (u, v) sees exactly the ray K^-1 [u, v, 1] of OpenCV (pixel centres at
integers): back-projected clean depth then lies on the mesh to within a micrometre
(tests/test_render_gl_camera.py), where the textbook cy leaves a one-pixel shift in v.
"""

from __future__ import annotations

import numpy as np

T_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def projection_matrix(K: np.ndarray, width_px: int, height_px: int, near_m: float, far_m: float) -> np.ndarray:
    """OpenGL projection P (4,4) for intrinsics K (3,3) and an image of width x height pixels."""
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2], K[1, 2] + 1.0
    n, f = near_m, far_m
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width_px
    P[0, 1] = -2 * K[0, 1] / width_px
    P[1, 1] = 2 * fy / height_px
    P[0, 2] = 1 - 2 * cx / width_px
    P[1, 2] = 2 * cy / height_px - 1
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2 * f * n / (f - n)
    P[3, 2] = -1
    return P


def pybullet_matrices(K: np.ndarray, T_world_from_cam: np.ndarray, width_px: int, height_px: int,
                      near_m: float, far_m: float) -> tuple[list[float], list[float]]:
    """(viewMatrix, projectionMatrix) as the flat column-major lists pybullet expects."""
    T_cam_from_world = np.linalg.inv(T_world_from_cam)
    view = (T_GL_FROM_CV @ T_cam_from_world).T.flatten()
    proj = projection_matrix(K, width_px, height_px, near_m, far_m).T.flatten()
    return view.tolist(), proj.tolist()


def depth_from_zbuffer(zbuf: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric z-depth (H,W) float32 from pybullet's non-linear depth buffer; 0 where nothing was hit."""
    zbuf = np.asarray(zbuf, dtype=np.float64)
    depth = far_m * near_m / (far_m - (far_m - near_m) * zbuf)
    depth[zbuf >= 1.0 - 1e-7] = 0.0
    return depth.astype(np.float32)
