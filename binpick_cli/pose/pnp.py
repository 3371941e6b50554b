"""Pose from 2D-3D keypoint correspondences (paper 001: DOPE cuboid keypoints solved with the
standard perspective-n-point algorithm), with optional RANSAC, Levenberg-Marquardt refinement and
depth refinement of the translation.

Keypoint k of an Observation (OpenCV pixels, weight > min_keypoint_weight) corresponds to
model.classes[obs.class_index].keypoints_obj[k] (metres, object frame). cv2.solvePnP returns
rvec, tvec with p_cam = R(rvec) p_obj + tvec, i.e. T_cam_from_obj = [R(rvec) tvec; 0 0 0 1].
"""

from __future__ import annotations

import dataclasses

import numpy as np

from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.pose.observation import Observation, PoseEstimate, View, instance_points

SOLVERS = ("sqpnp", "epnp", "iterative", "ippe")


@dataclasses.dataclass(frozen=True)
class PnpParams:
    """solver: "sqpnp" (globally optimal, >= 3 points, default), "epnp", "iterative" (EPnP start
    then OpenCV's Levenberg-Marquardt; works from 4 points), "ippe" (coplanar keypoints only, e.g.
    the four corners of a planar part's face). refine: polish with cv2.solvePnPRefineLM on the
    inliers. ransac: cv2.solvePnPRansac picks the inliers (reprojection threshold
    ransac_reprojection_px), then the solver runs on the inliers only. min_keypoint_weight:
    keypoints whose weight is <= it are ignored. min_keypoints: fewer usable keypoints (or RANSAC
    inliers) -> "too_few_keypoints". depth_refine: rescale the translation along its viewing ray
    so that the model's visible surface at the pose agrees with the View's depth inside the mask
    (median of the per-pixel differences; at least depth_refine_min_points pixels, and a shift of
    at most depth_refine_max_m, else the PnP translation is kept and quality says so).
    max_reprojection_rms_px: a larger RMS over the inliers -> "high_reprojection_error"."""

    solver: str = "sqpnp"
    refine: bool = True
    ransac: bool = False
    ransac_reprojection_px: float = 8.0
    ransac_iterations: int = 100
    ransac_confidence: float = 0.99
    min_keypoint_weight: float = 0.0
    min_keypoints: int = 4
    depth_refine: bool = False
    depth_refine_min_points: int = 30
    depth_refine_max_m: float = 0.05
    max_reprojection_rms_px: float = 5.0

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if not self.ransac_reprojection_px > 0:
            raise ValueError("ransac_reprojection_px: expected > 0")
        if not isinstance(self.ransac_iterations, int) or self.ransac_iterations < 1:
            raise ValueError("ransac_iterations: expected an integer >= 1")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError("ransac_confidence: expected 0 < confidence < 1")
        if not isinstance(self.min_keypoints, int) or self.min_keypoints < 4:
            raise ValueError("min_keypoints: expected an integer >= 4")
        if not isinstance(self.depth_refine_min_points, int) or self.depth_refine_min_points < 1:
            raise ValueError("depth_refine_min_points: expected an integer >= 1")
        if not self.depth_refine_max_m > 0:
            raise ValueError("depth_refine_max_m: expected > 0")
        if not self.max_reprojection_rms_px > 0:
            raise ValueError("max_reprojection_rms_px: expected > 0")


def _T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def is_coplanar(points: np.ndarray, rel_tol: float = 1e-6) -> bool:
    """True if points (N,3) lie on one plane (smallest singular value of the centred points
    below rel_tol times the largest)."""
    p = np.asarray(points, dtype=np.float64)
    s = np.linalg.svd(p - p.mean(0), compute_uv=False)
    return len(s) < 3 or s[2] <= rel_tol * max(s[0], 1e-300)


def _solve(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray, solver: str):
    """(rvec, tvec) or None; cv2 errors are failures, not exceptions."""
    import cv2

    try:
        if solver == "iterative":
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_EPNP)
            if not ok:
                return None
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, rvec, tvec, useExtrinsicGuess=True,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
        else:
            flag = {"sqpnp": cv2.SOLVEPNP_SQPNP, "epnp": cv2.SOLVEPNP_EPNP, "ippe": cv2.SOLVEPNP_IPPE}[solver]
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=flag)
    except cv2.error:
        return None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    return rvec, tvec


def reprojection_errors_px(K: np.ndarray, dist: np.ndarray, T_cam_from_obj: np.ndarray, obj: np.ndarray,
                           img: np.ndarray) -> np.ndarray:
    """Per-point reprojection error (N,) in pixels of object points (N,3) against pixels (N,2)."""
    import cv2

    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    proj = cv2.projectPoints(np.asarray(obj, dtype=np.float64).reshape(-1, 1, 3), rvec, T[:3, 3].copy(), K, dist)[0]
    return np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)


def depth_refine(view: View, obs: Observation, model: ObjectModel, T_cam_from_obj: np.ndarray,
                 min_points: int = 30, iterations: int = 3) -> tuple[np.ndarray, int, float]:
    """Rescale the translation along its viewing ray (rotation and the origin's image position
    kept) so that the model's ray-cast depth agrees with the measured depth inside the mask:
    median(depth - model depth) -> 0, a few fixed-point steps t <- t (1 + dz / t_z). Returns the
    pose, the number of pixels compared and the total shift along the ray (metres, + = away from
    the camera); the input pose and 0 pixels when fewer than min_points pixels overlap."""
    from binpick_cli.pose.cgp import model_depth_m

    pts, _, rays = instance_points(view, obs.mask)
    T = np.asarray(T_cam_from_obj, dtype=np.float64).copy()
    t0 = T[:3, 3].copy()
    n = 0
    for _ in range(iterations):
        z = model_depth_m(model, T, rays)
        ok = np.isfinite(z)
        n = int(ok.sum())
        if n < min_points:
            if np.array_equal(T[:3, 3], t0):
                return T, 0, 0.0
            break
        dz = float(np.median(pts[ok, 2] - z[ok]))
        T[:3, 3] *= 1.0 + dz / T[2, 3]
        if abs(dz) < 1e-7:
            break
    shift = float(np.sign(np.dot(T[:3, 3] - t0, t0)) * np.linalg.norm(T[:3, 3] - t0))
    return T, n, shift


def estimate(view: View, obs: Observation, model: ObjectModel, p: PnpParams = PnpParams()) -> PoseEstimate:
    """PnP pose of one instance. quality: num_keypoints (usable), num_inliers, reprojection_rms_px
    (over the inliers, at the PnP pose), and with depth_refine depth_refine_points and
    depth_refine_shift_m (0 when not applied). Failures (no pose): "too_few_keypoints",
    "keypoints_not_coplanar" (ippe), "pnp_failed", "behind_camera" (an inlier keypoint at z <= 0),
    "high_reprojection_error"."""
    import cv2

    cls = model.classes[obs.class_index]
    kp = np.asarray(obs.keypoints_px, dtype=np.float64).reshape(-1, 3)
    if len(kp) != len(cls.keypoints_obj):
        raise ValueError(f"observation has {len(kp)} keypoints, class {cls.name!r} of {model.name!r} "
                         f"has {len(cls.keypoints_obj)}")
    use = np.all(np.isfinite(kp), axis=1) & (kp[:, 2] > p.min_keypoint_weight)
    obj = np.ascontiguousarray(cls.keypoints_obj[use], dtype=np.float64)
    img = np.ascontiguousarray(kp[use, :2])
    n = int(use.sum())
    if n < p.min_keypoints:
        return PoseEstimate.failed("too_few_keypoints", num_keypoints=n)
    if p.solver == "ippe" and not is_coplanar(obj):
        return PoseEstimate.failed("keypoints_not_coplanar", num_keypoints=n)
    K = np.asarray(view.K, dtype=np.float64)
    dist = np.asarray(view.dist, dtype=np.float64).reshape(-1)
    inliers = np.arange(n)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    if p.ransac:
        try:
            ok, _, _, idx = cv2.solvePnPRansac(obj, img, K, dist, iterationsCount=p.ransac_iterations,
                                               reprojectionError=p.ransac_reprojection_px,
                                               confidence=p.ransac_confidence, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:
            ok, idx = False, None
        if not ok or idx is None:
            return PoseEstimate.failed("pnp_failed", num_keypoints=n)
        inliers = np.sort(np.asarray(idx, dtype=np.int64).reshape(-1))
        if len(inliers) < p.min_keypoints:
            return PoseEstimate.failed("too_few_keypoints", num_keypoints=n, num_inliers=int(len(inliers)))
    o_in, i_in = obj[inliers], img[inliers]
    sol = _solve(o_in, i_in, K, dist, p.solver)
    if sol is None:
        return PoseEstimate.failed("pnp_failed", num_keypoints=n, num_inliers=int(len(inliers)))
    rvec, tvec = sol
    if p.refine:
        try:
            rvec, tvec = cv2.solvePnPRefineLM(o_in, i_in, K, dist, rvec.copy(), tvec.copy(), criteria=criteria)
        except cv2.error:
            return PoseEstimate.failed("pnp_failed", num_keypoints=n, num_inliers=int(len(inliers)))
    T = _T(rvec, tvec)
    if p.ransac:
        # the final pose decides the inlier set (the RANSAC model was fitted on a minimal sample)
        err_all = reprojection_errors_px(K, dist, T, obj, img)
        again = np.nonzero(err_all <= p.ransac_reprojection_px)[0]
        if len(again) >= p.min_keypoints and not np.array_equal(again, inliers):
            sol2 = _solve(obj[again], img[again], K, dist, p.solver)
            if sol2 is not None:
                rvec, tvec = sol2
                if p.refine:
                    try:
                        rvec, tvec = cv2.solvePnPRefineLM(obj[again], img[again], K, dist, rvec.copy(), tvec.copy(),
                                                          criteria=criteria)
                    except cv2.error:
                        pass  # keep the unrefined solution; the reprojection check below decides
                T2 = _T(rvec, tvec)
                if np.sqrt(np.mean(reprojection_errors_px(K, dist, T2, obj[again], img[again]) ** 2)) <= \
                        p.ransac_reprojection_px:
                    T, inliers = T2, again
        o_in, i_in = obj[inliers], img[inliers]
    quality: dict[str, float] = {"num_keypoints": n, "num_inliers": int(len(inliers))}
    if not np.all(o_in @ T[:3, :3].T[:, 2] + T[2, 3] > 0):
        return PoseEstimate.failed("behind_camera", **quality)
    rms = float(np.sqrt(np.mean(reprojection_errors_px(K, dist, T, o_in, i_in) ** 2)))
    quality["reprojection_rms_px"] = rms
    if not rms <= p.max_reprojection_rms_px:
        return PoseEstimate.failed("high_reprojection_error", **quality)
    if p.depth_refine:
        T_d, npts, shift = depth_refine(view, obs, model, T, p.depth_refine_min_points)
        applied = npts > 0 and abs(shift) <= p.depth_refine_max_m
        if applied:
            T = T_d
        quality["depth_refine_points"] = int(npts)
        quality["depth_refine_shift_m"] = float(shift) if applied else 0.0
    return PoseEstimate(T, True, None, quality)
