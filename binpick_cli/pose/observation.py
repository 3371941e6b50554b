"""What a pose method sees of one frame (`View`) and of one instance (`Observation`), and what it
returns (`PoseEstimate`). Shared by every method in binpick_cli.pose and by stages/estimate_pose."""

from __future__ import annotations

import dataclasses
from typing import Any

import numba
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """One frame. K (3,3) OpenCV px; dist (5,) OpenCV order (k1, k2, p1, p2, k3), zeros for
    renders; depth_m (H,W) float32 camera z in metres, 0 = no measurement."""

    K: np.ndarray
    dist: np.ndarray
    depth_m: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_m.shape


def pixel_rays(view: View, uv_px: np.ndarray) -> np.ndarray:
    """Rays (N,3) = (x', y', 1) of OpenCV pixel coordinates uv (N,2) (sub-pixel allowed) in the
    camera frame, so that a point at depth z is z * ray. Undistorted with view.dist (OpenCV model)
    when it is not all zeros."""
    K = np.asarray(view.K, dtype=np.float64)
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    dist = np.asarray(view.dist, dtype=np.float64).reshape(-1)
    if dist.size and np.any(dist != 0):
        import cv2

        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    else:
        xy = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The tight bounding box (r0, r1, c0, c1), half-open, of a (H,W) bool mask's pixels; (0, 0, 0, 0)
    for an empty mask."""
    import cv2

    c0, r0, w, h = cv2.boundingRect(np.asarray(mask, bool).view(np.uint8))
    return (r0, r0 + h, c0, c0 + w) if w and h else (0, 0, 0, 0)


def instance_points(view: View, mask: np.ndarray, box: tuple[int, int, int, int] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) of the mask's (H,W) pixels with a depth measurement, their pixel
    indices (N,2) as (row, col) in row-major order, and their rays (N,3) (see `pixel_rays`). box:
    the mask's `mask_box`, when known (only its pixels are then visited)."""
    depth = np.asarray(view.depth_m)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != depth.shape:
        raise ValueError(f"mask shape {mask.shape} does not match depth shape {depth.shape}")
    h, w = mask.shape
    r0, r1, c0, c1 = box if box is not None else (0, h, 0, w)
    # a box reaching past the image is clipped to it (as slicing would)
    return _points_of(view, mask, (max(int(r0), 0), min(int(r1), h), max(int(c0), 0), min(int(c1), w)), 1)


def depth_points(view: View, step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """instance_points of every step-th pixel of every step-th row (from (0, 0)) with a depth
    measurement, whatever it shows."""
    h, w = np.asarray(view.depth_m).shape
    return _points_of(view, None, (0, h, 0, w), int(step))


def _points_of(view: View, mask: np.ndarray | None, box: tuple[int, int, int, int], step: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    depth = np.asarray(view.depth_m)
    dist = np.asarray(view.dist, dtype=np.float64).reshape(-1)
    pinhole = not (dist.size and np.any(dist != 0))
    # one compiled pass over the box (numpy's nonzero, fancy indexing and ray arithmetic cost
    # ten times as much); the pinhole rays and points with numpy's arithmetic
    pts, rc, rays = _mask_points(depth, np.ones((1, 1), bool) if mask is None else mask, mask is not None, *box, step,
                                 np.asarray(view.K, dtype=np.float64), pinhole)
    if not pinhole:
        rays = pixel_rays(view, rc[:, ::-1])
        pts = rays * depth[rc[:, 0], rc[:, 1]].astype(np.float64)[:, None]
    return pts, rc, rays


@numba.njit(cache=True)
def _mask_points(depth, mask, masked, r0, r1, c0, c1, step, K, pinhole):  # pragma: no cover - compiled
    """instance_points' pixels (row-major) within rows r0..r1-1, cols c0..c1-1 (every step-th
    of each), in the mask when masked, with a finite depth > 0: (points (N,3), (row, col) (N,2),
    rays (N,3)); points and rays only when pinhole (zeros otherwise)."""
    n = 0
    for r in range(r0, r1, step):
        for c in range(c0, c1, step):
            if (not masked or mask[r, c]) and np.isfinite(depth[r, c]) and depth[r, c] > 0:
                n += 1
    rc = np.empty((n, 2), np.int64)
    pts = np.zeros((n, 3))
    rays = np.zeros((n, 3))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    k = 0
    for r in range(r0, r1, step):
        for c in range(c0, c1, step):
            if (not masked or mask[r, c]) and np.isfinite(depth[r, c]) and depth[r, c] > 0:
                rc[k, 0], rc[k, 1] = r, c
                if pinhole:
                    d = np.float64(depth[r, c])
                    x, y = (c - cx) / fx, (r - cy) / fy
                    rays[k, 0], rays[k, 1], rays[k, 2] = x, y, 1.0
                    pts[k, 0], pts[k, 1], pts[k, 2] = x * d, y * d, d
                k += 1
    return pts, rc, rays


@dataclasses.dataclass(frozen=True, eq=False)
class Observation:
    """One instance in a View.

    mask (H,W) bool: visible pixels. keypoints_px (K,3): x, y in OpenCV pixel coordinates (pixel
    centres at integers, i.e. COCO keypoint - 0.5) and a weight w: > 0 usable (a GT visibility flag
    or a predicted keypoint score), 0 unknown. Row k belongs to model.classes[class_index]
    .keypoints_obj[k]. score: detection score (1 for ground truth)."""

    object_name: str
    class_index: int
    mask: np.ndarray
    keypoints_px: np.ndarray
    score: float = 1.0


@dataclasses.dataclass(eq=False)
class PoseEstimate:
    """T_cam_from_obj (4,4) float64 metres, None when the method failed; then ok is False and
    `failure` is a short snake_case reason (e.g. "too_few_points", "pnp_failed"). `quality` holds
    the method's figures (floats or ints, names carry units: fitness, inlier_rmse_m,
    reprojection_rms_px, plane_rms_m, num_points...). `extra` holds further 4x4 frames or values
    for poses.json (e.g. T_cam_from_pickup of planar-keypoints)."""

    T_cam_from_obj: np.ndarray | None
    ok: bool
    failure: str | None = None
    quality: dict[str, float] = dataclasses.field(default_factory=dict)
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    @staticmethod
    def failed(reason: str, **quality: float) -> "PoseEstimate":
        return PoseEstimate(None, False, reason, dict(quality))
