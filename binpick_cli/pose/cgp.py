"""Protective correction: the corrected grasping pose (CGP) of paper 001, Algorithm 1.

The paper compares the predicted translation (x_e, y_e, z_e) with the measured one (x_i, y_i, z_i),
the mean of the object's segmented point cloud (its eq. 1, after keeping the largest connected
region), by the L1 distance D0 = |x_e - x_i| + |y_e - y_i| + |z_e - z_i| and two thresholds
D1 = 0.01 m, D2 = 0.03 m (related to the object's largest side):
  0 <= D0 <= D1       keep the predicted translation;
  D1 <  D0 <= D2      replace it by the measured one;
  D0 >  D2            reject: ask for a new estimate and measurement (no grasp).
(The paper's listing writes the second branch as D1 <= D0 <= D2; D0 = D1 is taken by the first.)

Like with like: the point-cloud mean is the centroid of the *visible surface*, not the object's
centre, so comparing it with the predicted object origin would report the part's half thickness as
an error. Here the prediction is turned into the measurement it predicts: the model is ray-cast at
the predicted pose through the image grid, and the expected measurement is the mean of the model's
front surface points over the pixels where the camera would measure the part at that pose: pixels
of the predicted silhouette with a depth measurement, except those inside the instance mask that
fall outside its largest connected component (treated as not the part, as for the measurement), and
those outside the mask where the measured depth lies in front of the model (another object hides
the part there). At the true pose these are the measured pixels, and the two centroids agree to
rendering precision; a translation error moves the expected centroid by (nearly) the same vector.
"Replace" applies that difference: translation += (t_measured - t_expected), repeated with the
corrected pose (`correction_iterations`) because perspective makes the visible centroid move
slightly differently from the part.
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np

from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.pose.observation import Observation, View, instance_points, pixel_rays

VERDICTS = ("keep", "replace", "reject")


@dataclasses.dataclass(frozen=True)
class CgpParams:
    """d1_m, d2_m: paper 001's D1, D2 (L1 distance, metres). cluster_eps_m: two neighbouring pixels
    (8-neighbourhood) are connected when their 3D points are closer than this (plus 3 pixel
    footprints, so that a surface seen at a grazing angle stays connected). min_points: fewer
    points in the largest component (or fewer expected pixels) -> reject with a failure.
    occlusion_tol_m: outside the mask, a pixel whose measured depth is in front of the model by
    more than this is occluded at the predicted pose. correction_iterations: replace steps (>= 1);
    stops early when a step is below correction_tol_m."""

    d1_m: float = 0.01
    d2_m: float = 0.03
    cluster_eps_m: float = 0.005
    min_points: int = 30
    occlusion_tol_m: float = 0.005
    correction_iterations: int = 5
    correction_tol_m: float = 1e-5

    def __post_init__(self) -> None:
        _check_thresholds(self.d1_m, self.d2_m)
        if not self.cluster_eps_m > 0:
            raise ValueError("cluster_eps_m: expected > 0")
        if not isinstance(self.min_points, int) or self.min_points < 1:
            raise ValueError("min_points: expected an integer >= 1")
        if not self.occlusion_tol_m >= 0:
            raise ValueError("occlusion_tol_m: expected >= 0")
        if not isinstance(self.correction_iterations, int) or self.correction_iterations < 1:
            raise ValueError("correction_iterations: expected an integer >= 1")
        if not self.correction_tol_m >= 0:
            raise ValueError("correction_tol_m: expected >= 0")


@dataclasses.dataclass(eq=False)
class CgpResult:
    """verdict: "keep" | "replace" | "reject". D0_m: L1 distance (metres) between t_measured_m and
    t_expected_m (camera frame, (3,) each; NaN when they could not be computed, see failure).
    T_cam_from_obj_corrected: the pose to use ((4,4): the input for keep, the corrected
    translation for replace), None for reject. num_points: points of the measured component.
    failure: None, or why no comparison was possible ("too_few_points", "no_expected_surface")."""

    verdict: str
    D0_m: float
    t_measured_m: np.ndarray
    t_expected_m: np.ndarray
    T_cam_from_obj_corrected: np.ndarray | None
    num_points: int
    num_expected_points: int = 0
    correction_steps: int = 0
    failure: str | None = None


def _check_thresholds(d1_m: float, d2_m: float) -> None:
    if not (np.isfinite(d1_m) and np.isfinite(d2_m) and 0 <= d1_m < d2_m):
        raise ValueError(f"d1_m, d2_m: expected 0 <= d1_m < d2_m, got {d1_m!r}, {d2_m!r}")


def decide(D0_m: float, d1_m: float = 0.01, d2_m: float = 0.03) -> str:
    """Algorithm 1's verdict for an L1 distance D0_m >= 0: "keep" (D0 <= D1), "replace"
    (D1 < D0 <= D2) or "reject" (D0 > D2). ValueError for a negative or non-finite D0 or
    thresholds that are not 0 <= d1 < d2."""
    _check_thresholds(d1_m, d2_m)
    if not np.isfinite(D0_m) or D0_m < 0:
        raise ValueError(f"D0_m: expected a finite distance >= 0, got {D0_m!r}")
    if D0_m <= d1_m:
        return "keep"
    if D0_m <= d2_m:
        return "replace"
    return "reject"


# ---------------------------------------------------------------------------------------------
# model depth at a pose (ray casting)

_SCENES: "weakref.WeakKeyDictionary[ObjectModel, object]" = weakref.WeakKeyDictionary()


def _scene(model: ObjectModel):
    import open3d as o3d

    scene = _SCENES.get(model)
    if scene is None:
        scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.asarray(model.vertices_m, dtype=np.float32)),
                                           o3d.core.Tensor(np.asarray(model.faces, dtype=np.int32)))
        scene.add_triangles(mesh)
        _SCENES[model] = scene
    return scene


def model_depth_m(model: ObjectModel, T_cam_from_obj: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Camera z (N,) in metres where rays (N,3) = (x', y', 1) from the camera centre first hit the
    model's mesh at pose T_cam_from_obj; NaN where they miss. Exact ray casting of the triangles
    (open3d / Embree, in the object frame so that float32 keeps sub-micrometre precision); the
    first hit is the visible surface, so self-occlusion is handled for any mesh."""
    import open3d as o3d

    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    rays = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    if len(rays) == 0:
        return np.zeros(0)
    origin = -R.T @ t
    d_obj = rays @ R  # R^T d: a direction of (x', y', 1) keeps t_hit = camera z
    r = np.concatenate([np.broadcast_to(origin, d_obj.shape), d_obj], axis=1).astype(np.float32)
    hit = _scene(model).cast_rays(o3d.core.Tensor(r))["t_hit"].numpy().astype(np.float64)
    hit[~np.isfinite(hit)] = np.nan
    return hit


def silhouette_bbox(view: View, model: ObjectModel, T_cam_from_obj: np.ndarray, margin_px: int = 2
                    ) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1) (half-open, clipped to the image) around the projection of the
    model's vertices at the pose (distortion ignored, plus a margin); None when the model is not
    entirely in front of the camera or projects outside the image."""
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    v = model.vertices_m @ T[:3, :3].T + T[:3, 3]
    if not np.all(v[:, 2] > 0):
        return None
    K = np.asarray(view.K, dtype=np.float64)
    u = K[0, 0] * v[:, 0] / v[:, 2] + K[0, 2]
    w = K[1, 1] * v[:, 1] / v[:, 2] + K[1, 2]
    dist = np.asarray(view.dist, dtype=np.float64).reshape(-1)
    if dist.size and np.any(dist != 0):
        margin_px += int(0.05 * max(view.shape))  # distortion moves the silhouette a little
    H, W = view.shape
    r0, r1 = max(0, int(np.floor(w.min())) - margin_px), min(H, int(np.ceil(w.max())) + margin_px + 1)
    c0, c1 = max(0, int(np.floor(u.min())) - margin_px), min(W, int(np.ceil(u.max())) + margin_px + 1)
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


# ---------------------------------------------------------------------------------------------
# measurement


def largest_component(view: View, pixels_rc: np.ndarray, points: np.ndarray, eps_m: float) -> np.ndarray:
    """Boolean (N,) selecting the largest 3D-connected component of an organised point cloud:
    points (N,3) at pixels (N,2) (row, col); 8-neighbour pixels are connected when their points
    are closer than eps_m + 3 pixel footprints (z / fx). Deterministic (ties: the component
    containing the first pixel in row-major order)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=bool)
    H, W = view.shape
    index = np.full((H, W), -1, dtype=np.int64)
    index[pixels_rc[:, 0], pixels_rc[:, 1]] = np.arange(n)
    fx = float(np.asarray(view.K)[0, 0])
    src, dst = [], []
    r, c = pixels_rc[:, 0], pixels_rc[:, 1]
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        rr, cc = r + dr, c + dc
        ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
        j = np.full(n, -1, dtype=np.int64)
        j[ok] = index[rr[ok], cc[ok]]
        i = np.nonzero(j >= 0)[0]
        j = j[i]
        d = np.linalg.norm(points[i] - points[j], axis=1)
        tol = eps_m + 3.0 * np.maximum(points[i, 2], points[j, 2]) / fx
        good = d < tol
        src.append(i[good])
        dst.append(j[good])
    src, dst = np.concatenate(src), np.concatenate(dst)
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    counts = np.bincount(labels)
    best = int(np.argmax(counts))  # first label with the largest count; labels follow index order
    return labels == best


def measure(view: View, obs: Observation, p: CgpParams = CgpParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's measured translation: centroid (3,) of the largest connected component of the
    instance's point cloud (mask + depth), the component's points (M,3) and the component's
    pixel mask (H,W) bool."""
    pts, rc, _ = instance_points(view, obs.mask)
    keep = largest_component(view, rc, pts, p.cluster_eps_m)
    comp = np.zeros(view.shape, dtype=bool)
    comp[rc[keep, 0], rc[keep, 1]] = True
    pts = pts[keep]
    centroid = pts.mean(axis=0) if len(pts) else np.full(3, np.nan)
    return centroid, pts, comp


def expected_centroid(view: View, obs: Observation, model: ObjectModel, T_cam_from_obj: np.ndarray,
                      component_mask: np.ndarray, p: CgpParams = CgpParams()) -> tuple[np.ndarray, int]:
    """Centroid (3,) of the model's surface the camera would measure at the pose (see the module
    docstring for the pixel rule) and the number of pixels it averages; NaN and 0 when none."""
    bbox = silhouette_bbox(view, model, T_cam_from_obj)
    if bbox is None:
        return np.full(3, np.nan), 0
    r0, r1, c0, c1 = bbox
    rows, cols = np.mgrid[r0:r1, c0:c1]
    rows, cols = rows.ravel(), cols.ravel()
    rays = pixel_rays(view, np.stack([cols, rows], axis=1))
    z = model_depth_m(model, T_cam_from_obj, rays)
    depth = np.asarray(view.depth_m, dtype=np.float64)[rows, cols]
    in_mask = np.asarray(obs.mask, dtype=bool)[rows, cols]
    in_comp = component_mask[rows, cols]
    hit = np.isfinite(z)
    measured = np.isfinite(depth) & (depth > 0)
    unoccluded = depth >= np.where(hit, z, np.inf) - p.occlusion_tol_m
    use = hit & measured & np.where(in_mask, in_comp, unoccluded)
    if not np.any(use):
        return np.full(3, np.nan), 0
    pts = rays[use] * z[use, None]
    return pts.mean(axis=0), int(use.sum())


def check(view: View, obs: Observation, model: ObjectModel, T_cam_from_obj: np.ndarray,
          p: CgpParams = CgpParams()) -> CgpResult:
    """Protective correction of one predicted pose (Algorithm 1): compare the measured visible
    centroid with the one the pose predicts; keep, replace (translation corrected, rotation kept)
    or reject. Never raises for a bad measurement: a failure rejects, with the reason."""
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    t_meas, pts, comp = measure(view, obs, p)
    nan3 = np.full(3, np.nan)
    if len(pts) < p.min_points:
        return CgpResult("reject", float("nan"), t_meas, nan3, None, int(len(pts)), failure="too_few_points")
    t_exp, n_exp = expected_centroid(view, obs, model, T, comp, p)
    if n_exp < p.min_points:
        return CgpResult("reject", float("nan"), t_meas, t_exp, None, int(len(pts)), n_exp,
                         failure="no_expected_surface")
    D0 = float(np.abs(t_meas - t_exp).sum())
    verdict = decide(D0, p.d1_m, p.d2_m)
    if verdict == "keep":
        return CgpResult(verdict, D0, t_meas, t_exp, T.copy(), int(len(pts)), n_exp)
    if verdict == "reject":
        return CgpResult(verdict, D0, t_meas, t_exp, None, int(len(pts)), n_exp)
    T_corr = T.copy()
    steps = 0
    step = t_meas - t_exp
    for _ in range(p.correction_iterations):
        T_corr[:3, 3] += step
        steps += 1
        if np.linalg.norm(step) <= p.correction_tol_m or steps == p.correction_iterations:
            break
        t_now, n_now = expected_centroid(view, obs, model, T_corr, comp, p)
        if n_now < p.min_points:
            break
        step = t_meas - t_now
    return CgpResult(verdict, D0, t_meas, t_exp, T_corr, int(len(pts)), n_exp, steps)
