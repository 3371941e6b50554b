"""What a pose method sees of one frame (`View`) and of one instance (`Observation`), and what it
returns (`PoseEstimate`). Shared by every method in binpick_cli.pose and by stages/estimate_pose."""

from __future__ import annotations

import dataclasses
from typing import Any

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
