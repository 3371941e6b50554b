"""Camera intrinsics from board detections (Zhang's method, cv2.calibrateCamera) with per-image
reprojection errors and automatic rejection of outlier images, and the board pose per image.

K is OpenCV's 3x3 camera matrix (pixels), dist OpenCV's (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(eq=False)
class IntrinsicsResult:
    K: np.ndarray  # (3,3)
    dist: np.ndarray  # (5,)
    rms_px: float  # over the corners of the images used
    per_image_rms_px: np.ndarray  # (N,) every image, through the final K / dist (own pose by solvePnP for rejected ones)
    used: np.ndarray  # (N,) bool: False for rejected outlier images
    T_cam_from_target: np.ndarray  # (N,4,4) the board pose per image (calibrateCamera's, solvePnP for rejected)


def _flags(fix_aspect_ratio: bool, fix_k3: bool, zero_tangent: bool) -> int:
    import cv2

    return ((cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0) | (cv2.CALIB_FIX_K3 if fix_k3 else 0)
            | (cv2.CALIB_ZERO_TANGENT_DIST if zero_tangent else 0))


def per_image_rms(object_points, image_points, K, dist, T_cam_from_target) -> np.ndarray:
    import cv2

    out = []
    for obj, img, T in zip(object_points, image_points, T_cam_from_target):
        rvec = cv2.Rodrigues(np.asarray(T[:3, :3], dtype=np.float64))[0]
        proj = cv2.projectPoints(np.asarray(obj, np.float64), rvec, T[:3, 3], K, dist)[0].reshape(-1, 2)
        out.append(float(np.sqrt(np.mean(np.sum((proj - np.asarray(img).reshape(-1, 2)) ** 2, axis=1)))))
    return np.asarray(out)


def _T(rvec, tvec) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def calibrate(object_points: list[np.ndarray], image_points: list[np.ndarray], image_size_wh: tuple[int, int],
              max_image_rms_px: float = 1.5, outlier_factor: float = 3.0, min_images: int = 3,
              fix_aspect_ratio: bool = False, fix_k3: bool = False, zero_tangent: bool = False,
              max_rounds: int = 5) -> IntrinsicsResult:
    """calibrateCamera over all images; then, while some image's RMS exceeds both `max_image_rms_px`
    and `outlier_factor` x the median image RMS, the worst such image is dropped and the camera
    recalibrated (at most `max_rounds` times, never below `min_images`)."""
    import cv2

    n = len(object_points)
    if n < min_images:
        raise ValueError(f"images: need at least {min_images} board detections, got {n}")
    obj = [np.asarray(o, np.float32).reshape(-1, 3) for o in object_points]
    img = [np.asarray(p, np.float32).reshape(-1, 2) for p in image_points]
    used = np.ones(n, bool)
    flags = _flags(fix_aspect_ratio, fix_k3, zero_tangent)
    w, h = int(image_size_wh[0]), int(image_size_wh[1])
    K0 = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], dtype=np.float64)
    for _ in range(max_rounds + 1):
        idx = np.flatnonzero(used)
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj[i] for i in idx], [img[i] for i in idx], (w, h),
                                                         K0.copy(), np.zeros(5), flags=flags)
        dist = np.asarray(dist, dtype=np.float64).reshape(-1)[:5]
        T = np.zeros((n, 4, 4))
        for j, i in enumerate(idx):
            T[i] = _T(rvecs[j], tvecs[j])
        for i in np.flatnonzero(~used):
            T[i] = target_pose(obj[i], img[i], K, dist)
        per = per_image_rms(obj, img, K, dist, T)
        med = float(np.median(per[used]))
        bad = used & (per > max_image_rms_px) & (per > outlier_factor * med)
        if not bad.any() or used.sum() <= min_images:
            break
        worst = int(np.argmax(np.where(bad, per, -1)))
        used[worst] = False
    return IntrinsicsResult(K=np.asarray(K, np.float64), dist=dist, rms_px=float(rms), per_image_rms_px=per,
                            used=used, T_cam_from_target=T)


def target_pose(object_points, image_points, K, dist) -> np.ndarray:
    """T_cam_from_target (4,4) of one image: solvePnP (iterative) refined by Levenberg-Marquardt."""
    import cv2

    obj = np.asarray(object_points, np.float64).reshape(-1, 3)
    img = np.asarray(image_points, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64).reshape(-1)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return _T(rvec, tvec)
