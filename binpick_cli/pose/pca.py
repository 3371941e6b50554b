"""PCA pose of an instance's point cloud (paper 003, eq. 13): the frame of the eigenvectors of the
covariance of the back-projected instance pixels, and a coarse object pose from it.

Paper 003 writes the grasp pose as T_grasp = [e1 e2 e3 p_part; 0 0 0 1] with (e1, e2, e3) the
eigenvectors of the covariance of the part's points P and p_part its position. Here that matrix is
`T_cam_from_pca` (frame `pca`, in the camera frame) with columns ordered by decreasing eigenvalue
and a deterministic sign convention (see `frame`), which the paper leaves open.

`estimate` maps the PCA frame onto the object frame under one stated assumption: the visible
cloud's principal axes, ordered by spread, are the model's axes ordered by extent (largest ->
largest, smallest -> smallest). That holds for a flat part seen from one of its faces (the USB
packs of paper 000, a tablet blister, a lid), not for a box seen on its edge or a part in a pose
that hides its long side; a symmetric part's remaining ambiguity (the sign of its long axis) is one
of its discrete symmetries, so compare poses symmetry-aware.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.pose.observation import Observation, PoseEstimate, View, instance_points


OUTLIER_PASSES = 5


@dataclasses.dataclass(frozen=True)
class PcaParams:
    """min_points: fewer valid instance pixels -> failure "too_few_points".
    outlier_mad: 0 = off; else (default 3) drop points whose distance to the first-pass PCA plane exceeds
    `outlier_mad` robust sigmas (1.4826 MAD) or `outlier_min_m`, whichever is larger, and refit
    (repeated on the inliers until the set is stable, at most 5 passes)
    (flying pixels at depth edges, a neighbour's pixels bleeding into the mask).
    area_weighted: weight each pixel by the surface area it covers (see `pixel_area_m2`), so that
    the moments are those of the surface, not of its perspective image (a tilted part's near half
    covers more pixels than its far half).
    visible_surface_offset: move the translation from the visible-surface centroid to the object
    centre, by half the model's smallest extent along the viewing-side axis."""

    min_points: int = 50
    outlier_mad: float = 3.0
    outlier_min_m: float = 0.002
    area_weighted: bool = True
    visible_surface_offset: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.min_points, int) or self.min_points < 3:
            raise ValueError("min_points: expected an integer >= 3")
        if not self.outlier_mad >= 0:
            raise ValueError("outlier_mad: expected >= 0 (0 = off)")
        if not self.outlier_min_m >= 0:
            raise ValueError("outlier_min_m: expected >= 0")


def pixel_area_m2(K: np.ndarray, points_cam: np.ndarray, rays: np.ndarray, normal_cam: np.ndarray,
                  min_cos: float = 0.1) -> np.ndarray:
    """Surface area (N,) in m^2 seen by each pixel at `points_cam` (N,3) on a surface of unit
    normal `normal_cam` ((3,) or (N,3)), rays (N,3) = (x', y', 1).

    With the pixel's solid angle cos^3(a)/(fx fy) (a: angle of the ray to the optical axis), range
    z/cos(a) and the surface tilted by theta to the ray, the area is z^2 cos(a) / (fx fy cos theta)
    = z^2 / (fx fy |n . (x', y', 1)|). On the optical axis this is z^2/(fx fy)/|cos theta|; off axis
    the cos(a) matters (0.84 in the corner of a 640x480 image at fx 611). |cos theta| is clamped at
    `min_cos` so that grazing pixels do not dominate."""
    K = np.asarray(K, dtype=np.float64)
    z = points_cam[:, 2]
    n = np.asarray(normal_cam, dtype=np.float64)
    rn = np.linalg.norm(rays, axis=1)
    cos_theta = np.abs(np.sum(rays * n, axis=-1)) / rn
    cos_a = 1.0 / rn
    return z ** 2 * cos_a / (K[0, 0] * K[1, 1] * np.maximum(cos_theta, min_cos))


def _sign_tiebreak(v: np.ndarray, refs: list[np.ndarray], eps: float = 1e-12) -> np.ndarray:
    for r in refs:
        d = float(np.dot(v, r))
        if abs(d) > eps * max(1.0, float(np.linalg.norm(r))):
            return v if d > 0 else -v
    return v


def frame(points_cam: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """PCA frame of points (N,3) (N >= 3), optionally weighted (N,) >= 0: `T_cam_from_pca` (4,4)
    and the covariance eigenvalues (3,) in m^2, decreasing (x, y, z of the frame).

    Translation = the (weighted) centroid c. Axes, from the eigenvectors of the (weighted)
    covariance:
    - z = smallest-eigenvalue axis (the normal of a flat part), pointing towards the camera:
      z . (-c) > 0 (camera at the origin); when the normal is perpendicular to the viewing ray
      (|z . c| tiny), z . (0, 0, -1) > 0, then z . (-1, 0, 0) > 0, then z . (0, -1, 0) > 0;
    - x = largest-eigenvalue axis, with a positive component along camera x: x . (1, 0, 0) > 0;
      when x is perpendicular to camera x, x . (0, 1, 0) > 0, then x . (0, 0, 1) > 0;
    - y = z × x (so the frame is right-handed; y is the middle-eigenvalue axis).
    The result depends only on the point set (not on point order or an input frame's axis signs),
    but axes are only defined up to the noise where two eigenvalues are (nearly) equal."""
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise ValueError(f"frame: expected at least 3 points, got {len(p)}")
    if weights is None:
        w = np.full(len(p), 1.0 / len(p))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(p),) or np.any(~np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
            raise ValueError("frame: expected one finite weight >= 0 per point with a positive sum")
        w = w / w.sum()
    c = w @ p
    d = p - c
    cov = (d * w[:, None]).T @ d
    cov = 0.5 * (cov + cov.T)
    evals, evecs = np.linalg.eigh(cov)  # ascending
    z = evecs[:, 0]
    x = evecs[:, 2]
    z = _sign_tiebreak(z, [-c, np.array([0.0, 0.0, -1.0]), np.array([-1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])])
    x = _sign_tiebreak(x, [np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])])
    y = np.cross(z, x)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)  # re-orthogonalise against rounding (x, z are already orthonormal)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, c
    return T, np.maximum(evals[::-1], 0.0)


def model_axes(model: ObjectModel, class_index: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's principal axes from its extent: `R_obj_from_axes` (3,3) whose columns are the
    object-frame axes of largest, middle and smallest extent (right-handed), the extents (3,) in
    that order and the bounding-box centre (3,) in the object frame. The smallest axis points along
    the class's view_normal_obj when the class has one (the side that faces the camera), else along
    +; the largest along + its object axis."""
    ext = np.asarray(model.extent_m, dtype=np.float64)
    order = np.argsort(-ext, kind="stable")
    eye = np.eye(3)
    a1, a3 = eye[order[0]].copy(), eye[order[2]].copy()
    normal = model.classes[class_index].view_normal_obj if len(model.classes) > class_index else None
    if normal is not None and np.dot(a3, normal) < 0:
        a3 = -a3
    a2 = np.cross(a3, a1)
    R = np.stack([a1, a2, a3], axis=1)
    centre = 0.5 * (model.vertices_m.max(0) + model.vertices_m.min(0))
    return R, ext[order], centre


def estimate(view: View, obs: Observation, model: ObjectModel, p: PcaParams = PcaParams()) -> PoseEstimate:
    """PCA pose of one instance from the View's depth inside its mask.

    T_cam_from_obj: rotation R_cam_from_pca @ R_obj_from_axes^T (see `model_axes`; the frame's z,
    towards the camera, becomes the model's smallest axis on the class's viewing side), translation
    the visible-surface centroid moved by -z * (smallest extent / 2) when visible_surface_offset
    (the centre of a flat part lies half its thickness behind its visible face), then by the
    model's bounding-box centre. extra["T_cam_from_pca"]: the raw PCA frame (translation = the
    visible-surface centroid). quality: num_points, eigenvalue_{1,2,3}_m2 (decreasing),
    planarity = 1 - eigenvalue_3 / eigenvalue_2 (1 for a perfect plane)."""
    pts, _, rays = instance_points(view, obs.mask)
    if len(pts) < p.min_points:
        return PoseEstimate.failed("too_few_points", num_points=int(len(pts)))
    T_pca, evals = frame(pts)
    keep = np.ones(len(pts), dtype=bool)
    if p.outlier_mad > 0:
        # a few passes: outliers tilt the first plane, so refit on the inliers and re-test all points
        for _ in range(OUTLIER_PASSES):
            r = (pts - T_pca[:3, 3]) @ T_pca[:3, 2]
            med = np.median(r[keep])
            sigma = 1.4826 * np.median(np.abs(r[keep] - med))
            new = np.abs(r - med) <= max(p.outlier_mad * sigma, p.outlier_min_m)
            if new.sum() < p.min_points:
                return PoseEstimate.failed("too_few_points", num_points=int(new.sum()))
            if np.array_equal(new, keep):
                break
            keep = new
            T_pca, evals = frame(pts[keep])
        pts, rays = pts[keep], rays[keep]
    if p.area_weighted:
        # planar-part assumption: one normal (the first pass's) for every pixel; robust to depth
        # noise, exact for a flat part, approximate for curved or multi-face views
        w = pixel_area_m2(view.K, pts, rays, T_pca[:3, 2])
        T_pca, evals = frame(pts, w)
    R_axes, ext, centre_obj = model_axes(model, obs.class_index)
    R = T_pca[:3, :3] @ R_axes.T
    t_centre = T_pca[:3, 3].copy()
    if p.visible_surface_offset:
        t_centre -= T_pca[:3, 2] * (0.5 * ext[2])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t_centre - R @ centre_obj
    planarity = 1.0 - evals[2] / evals[1] if evals[1] > 0 else 0.0
    quality = {"num_points": int(len(pts)), "num_outliers": int((~keep).sum()),
               "eigenvalue_1_m2": float(evals[0]), "eigenvalue_2_m2": float(evals[1]),
               "eigenvalue_3_m2": float(evals[2]), "planarity": float(planarity)}
    return PoseEstimate(T, True, None, quality, {"T_cam_from_pca": T_pca})
