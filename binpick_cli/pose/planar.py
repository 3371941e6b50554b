"""`planar-keypoints`: the 6D pose of a planar part from four keypoints and depth (paper 000 §2.4,
eqs. 5-9), with the keypoints lifted to 3D robustly: a plane fitted to the instance's masked depth
points (seeded RANSAC, then least-squares refits on the inliers) and each keypoint's viewing ray
intersected with it, instead of reading single-pixel depth at a corner (which is often on the edge,
or off the part).

Paper -> code. With P1..P4 the lifted keypoints in the camera frame,
u_x = (P2 - P1)/|P2 - P1| (eq. 6), v_y = P4 - P1 (eq. 7), u_z = u_x x v_y / |u_x x v_y| (eq. 8),
u_y = u_z x u_x (eq. 9). The paper's OCT (eq. 5) "maps the object's local frame to the camera
frame": it is `T_cam_from_pickup` here, the 4x4 whose rotation columns are u_x, u_y, u_z (eq. 5
prints them on the diagonal, which only makes sense read as columns) and whose translation is the
pickup point P_offset = the keypoints' centroid + `pickup_offset_m` along u_z (the face normal,
pointing out of the visible face, i.e. towards the camera). The same construction applied to the
class's model keypoints gives `T_obj_from_pickup` (with zero offset), so
`T_cam_from_obj = T_cam_from_kpts @ inv(T_obj_from_kpts)`: the pose of the model's own frame,
exact whenever the keypoints and the plane are. Eq. 10 (OBT = OCT.CTT.TBT) is the robot-frame
composition in geometry/chain.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from binpick_cli.geometry import transforms
from binpick_cli.pose.observation import Observation, PoseEstimate, View, instance_points, pixel_rays


@dataclasses.dataclass(frozen=True)
class PlanarParams:
    plane_inlier_threshold_m: float = 0.003  # RANSAC inlier distance to the plane
    plane_ransac_iterations: int = 200
    plane_refits: int = 3  # least-squares refits on inliers, threshold from the residuals' MAD
    min_plane_points: int = 30
    min_inlier_fraction: float = 0.3  # of the masked points; below it the mask is not one plane
    min_keypoint_weight: float = 0.0  # keypoints with weight <= it are missing
    max_ray_angle_deg: float = 85.0  # a ray this close to parallel to the plane gives no point
    pickup_offset_m: float = 0.0  # along the face normal (towards the camera), for T_cam_from_pickup
    # edges: paper eqs. 6-9 from P1, P2, P4 (a least-squares fit of the others and the plane's normal
    # when one of them is missing); all: always that fit
    frame: str = "edges"

    def __post_init__(self) -> None:
        if self.frame not in ("edges", "all"):
            raise ValueError(f"frame: expected edges or all, got {self.frame!r}")
        if not self.plane_inlier_threshold_m > 0:
            raise ValueError("plane_inlier_threshold_m: expected a positive number")
        if self.plane_ransac_iterations < 1 or self.min_plane_points < 3:
            raise ValueError("plane_ransac_iterations: expected >= 1 (and min_plane_points >= 3)")


def fit_plane(points: np.ndarray, p: PlanarParams, seed: int = 0) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Robust plane through points (N,3) metres: (unit normal n (3,), offset d, inlier mask (N,),
    inlier RMS in metres) with n . x + d = 0, n oriented towards the camera origin (d > 0)."""
    pts = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    n_pts = len(pts)
    best_count, best = -1, None
    tri = rng.integers(0, n_pts, size=(p.plane_ransac_iterations, 3))
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    good = norm > 1e-12
    normals[good] /= norm[good, None]
    # score hypotheses on a fixed subsample: the count ranks them, the refit below is on all points
    sub = pts if n_pts <= 2000 else pts[rng.choice(n_pts, 2000, replace=False)]
    for i in np.nonzero(good)[0]:
        count = int((np.abs((sub - a[i]) @ normals[i]) < p.plane_inlier_threshold_m).sum())
        if count > best_count:
            best_count, best = count, (normals[i], -float(normals[i] @ a[i]))
    if best is None:
        raise ValueError("degenerate point set")
    n, d = best
    inliers = np.abs(pts @ n + d) < p.plane_inlier_threshold_m
    threshold = p.plane_inlier_threshold_m
    for _ in range(max(1, p.plane_refits)):
        if inliers.sum() < 3:
            break
        q = pts[inliers]
        centroid = q.mean(0)
        _, _, vt = np.linalg.svd(q - centroid, full_matrices=False)
        n = vt[2]
        d = -float(n @ centroid)
        resid = np.abs(pts @ n + d)
        mad = float(np.median(resid[inliers])) * 1.4826
        threshold = min(p.plane_inlier_threshold_m, max(3.0 * mad, 1e-5))
        inliers = resid < threshold
    if d < 0:
        n, d = -n, -d
    rms = float(np.sqrt(np.mean((pts[inliers] @ n + d) ** 2))) if inliers.any() else float("inf")
    return n, d, inliers, rms


def lift_to_plane(view: View, uv_px: np.ndarray, n: np.ndarray, d: float, max_ray_angle_deg: float = 85.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) where the pixels' rays meet the plane n . x + d = 0, and a (N,)
    bool of rays that meet it in front of the camera at less than max_ray_angle_deg from its normal."""
    r = pixel_rays(view, uv_px)
    denom = r @ n
    cos = np.abs(denom) / np.linalg.norm(r, axis=1)
    ok = cos > np.cos(np.radians(max_ray_angle_deg))
    s = np.where(ok, -d / np.where(ok, denom, 1.0), 0.0)
    ok &= s > 0
    return r * s[:, None], ok


def edge_frame(P: np.ndarray) -> np.ndarray:
    """T (4,4) of paper 000 eqs. 6-9 from four points P (4,3) (P1..P4): rotation columns u_x, u_y,
    u_z, origin at the points' centroid. Raises ValueError for collinear points."""
    P = np.asarray(P, dtype=np.float64)
    u_x = P[1] - P[0]
    nx = np.linalg.norm(u_x)
    v_y = P[3] - P[0]
    cz = np.cross(u_x, v_y)
    if nx < 1e-12 or np.linalg.norm(cz) < 1e-12 * max(1.0, nx * np.linalg.norm(v_y)):
        raise ValueError("keypoints P1, P2, P4 are collinear")
    u_x = u_x / nx
    u_z = cz / np.linalg.norm(cz)
    u_y = np.cross(u_z, u_x)
    return transforms.make_T(np.stack([u_x, u_y, u_z], axis=1), P.mean(0))


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid T (4,4) minimising sum |T src_i - dst_i|^2 for points (N,3), N >= 3 not collinear."""
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    R = vt.T @ s @ u.T
    return transforms.make_T(R, cd - R @ cs)


def face_mask(obs: Observation, p: PlanarParams) -> np.ndarray:
    """(H,W) bool: the instance's mask inside the convex hull of its usable keypoints (>= 3), i.e.
    the face the keypoints outline; a part seen at a steep angle otherwise lets a side face win the
    plane fit. The whole mask when fewer than three keypoints are usable."""
    import cv2

    kp = np.asarray(obs.keypoints_px, dtype=np.float64).reshape(-1, 3)
    xy = kp[kp[:, 2] > p.min_keypoint_weight, :2]
    mask = np.asarray(obs.mask, dtype=bool)
    if len(xy) < 3:
        return mask
    hull = cv2.convexHull(np.round(xy).astype(np.int32))
    poly = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(poly, hull, 1)
    return mask & poly.astype(bool)


def estimate(view: View, obs: Observation, model, p: PlanarParams, seed: int = 0) -> PoseEstimate:
    """Pose of a planar part: plane from the masked depth inside the keypoints' outline (the whole
    mask when that has too few points), keypoints lifted onto it, frame by
    eqs. 6-9 (or a least-squares fit of the usable keypoints, >= 2, and the plane's normal:
    `frame: all`, or when P1, P2 or P4 is missing; extra["keypoint_frame"] says which). quality: plane_rms_m,
    plane_inlier_fraction, num_points, num_keypoints, keypoint_fit_rms_m (lifted keypoints against
    the model's after the fit: the planar part's shape check)."""
    kpts_obj = np.asarray(model.classes[obs.class_index].keypoints_obj, dtype=np.float64)
    kp = np.asarray(obs.keypoints_px, dtype=np.float64).reshape(-1, 3)
    if len(kpts_obj) < 3 or len(kp) != len(kpts_obj):
        return PoseEstimate.failed("too_few_keypoints", num_keypoints=float(len(kp)))
    # back-projected through the same (undistorted) camera model as the keypoints' rays
    pts = instance_points(view, face_mask(obs, p))[0]
    if len(pts) < p.min_plane_points:
        pts = instance_points(view, np.asarray(obs.mask, dtype=bool))[0]
    if len(pts) < p.min_plane_points:
        return PoseEstimate.failed("too_few_points", num_points=float(len(pts)))
    try:
        n, d, inliers, rms = fit_plane(pts, p, seed)
    except ValueError:
        return PoseEstimate.failed("no_plane", num_points=float(len(pts)))
    frac = float(inliers.mean())
    quality = {"plane_rms_m": rms, "plane_inlier_fraction": frac, "num_points": float(len(pts))}
    if frac < p.min_inlier_fraction:
        return PoseEstimate.failed("no_plane", **quality)
    lifted, hit = lift_to_plane(view, kp[:, :2], n, d, p.max_ray_angle_deg)
    usable = hit & (kp[:, 2] > p.min_keypoint_weight)
    quality["num_keypoints"] = float(usable.sum())
    try:
        # eqs. 6-9 need P1, P2 and P4
        frame = "edges" if p.frame == "edges" and len(kp) >= 4 and usable[[0, 1, 3]].all() else "all"
        if frame == "edges":

            def four(P: np.ndarray) -> np.ndarray:
                # P3 only enters the origin (the centroid): when it is missing, the parallelogram's
                # fourth corner stands in for it on both sides, so the pose stays exact
                return P[:4] if usable[2] else np.stack([P[0], P[1], P[1] + P[3] - P[0], P[3]])

            T_cam_from_kpts = edge_frame(four(lifted))
            T_obj_from_kpts = edge_frame(four(kpts_obj))
            T_cam_from_obj = T_cam_from_kpts @ transforms.invert(T_obj_from_kpts)
            fit_idx = np.array([0, 1, 2, 3] if usable[2] else [0, 1, 3])
        else:
            # corners outside the image: the least-squares fit of the (>= 2) others, with the face
            # normal as one more correspondence (the fitted plane's normal, towards the camera, for
            # the model's face normal), so that two corners and the plane fix the pose
            if usable.sum() < 2:
                # keypoints there, but their rays graze the plane: a face seen edge-on
                grazing = int(((kp[:, 2] > p.min_keypoint_weight) & ~hit).sum()) > 0
                return PoseEstimate.failed("grazing_plane" if grazing else "missing_keypoints", **quality)
            fit_idx = np.nonzero(usable)[0]
            T_obj_from_kpts = edge_frame(kpts_obj[:4]) if len(kpts_obj) >= 4 else edge_frame(kpts_obj[[0, 1, 2, 2]])
            arm_m = float(np.linalg.norm(np.ptp(kpts_obj, axis=0))) or 1.0
            # the visible face's outward normal in the object frame: the class's view normal, else
            # the keypoints' winding (counter-clockwise seen from outside, as FORMATS.md asks)
            view_normal = model.classes[obs.class_index].view_normal_obj
            n_obj = T_obj_from_kpts[:3, 2] if view_normal is None else np.asarray(view_normal, dtype=np.float64)
            src = np.vstack([kpts_obj[fit_idx], kpts_obj[fit_idx].mean(0) + arm_m * n_obj])
            dst = np.vstack([lifted[fit_idx], lifted[fit_idx].mean(0) + arm_m * n])
            T_cam_from_obj = kabsch(src, dst)
    except ValueError:
        return PoseEstimate.failed("degenerate_keypoints", **quality)
    if T_cam_from_obj[2, 3] <= 0:
        return PoseEstimate.failed("behind_camera", **quality)
    pred = transforms.apply(T_cam_from_obj, kpts_obj[fit_idx])
    quality["keypoint_fit_rms_m"] = float(np.sqrt(np.mean(np.sum((pred - lifted[fit_idx]) ** 2, axis=1))))
    T_cam_from_pickup = T_cam_from_obj @ T_obj_from_kpts
    T_cam_from_pickup[:3, 3] += p.pickup_offset_m * T_cam_from_pickup[:3, 2]
    return PoseEstimate(T_cam_from_obj, True, None, quality, {"T_cam_from_pickup": T_cam_from_pickup,
                                                            "plane_normal_cam": n, "keypoint_frame": frame})
