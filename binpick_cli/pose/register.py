"""`register` pose method (paper 004 §3.2): instance depth points -> FPFH + RANSAC global
registration against the CAD model -> point-to-plane ICP.

Pipeline (all lengths in metres, scene in the `cam` frame, model in the `obj` frame):

1. Scene points: the instance mask's valid depth pixels back-projected with K (undistorted when the
   View has distortion), a fine voxel grid (`voxel * icp_voxel_factor`, one real point per voxel),
   statistical outlier removal on it (on the raw points, faces seen at grazing angles would go as
   outliers), and the coarse voxel grid (`voxel`, centroids) for features.
2. Model: `sample_surface` of the mesh (exact face normals), voxel down-sampled at the same coarse
   voxel, PCA normals oriented along the face normals, FPFH; a distance grid of the surface; the
   mesh's closest-point structure (Open3D RaycastingScene); all cached per model and voxel size.
3. Scene normals (Open3D PCA, oriented towards the camera) and FPFH (Open3D
   `compute_fpfh_feature`, hybrid radius / max-nn search).
4. Global step (skipped when `T_init` is given): our own RANSAC, see `_ransac`. Open3D's
   `registration_ransac_based_on_feature_matching` is not reproducible run to run even with a seed
   (Open3D issue #7475), so hypotheses are drawn with numpy's seeded Generator: pairs of scene
   points, each with its `feature_knn` nearest model points in FPFH space (scipy cKDTree); every
   candidate pair whose point-pair feature agrees gives a pose (two oriented points); poses are
   scored in batches by fitness (distance-grid lookup) + coverage (`_coverage`: the share of the
   model surface the camera would see that has scene points, with the depth map: not counting
   surface behind other objects). Early stop at the RANSAC bound for `ransac_confidence`, or once
   a hypothesis reaches `ransac_stop_fitness` and `ransac_stop_coverage`.
5. ICP (ours, numpy Gauss-Newton, Huber weights, normal-compatibility rejection, damped): the best
   hypotheses are refined against dense model samples and ranked, the winner refined against the
   exact mesh: point to plane where the closest mesh point lies inside a triangle, point to edge /
   vertex otherwise, so a noise-free scene converges to the exact pose. Refined poses are scored
   by fitness + coverage + fine coverage (`coverage_fine_factor`: the coverage within a tighter
   distance, which tells apart poses of a box that tie at the coarse one).
6. Exploration (global mode): RANSAC on FPFH of flat faces often proposes a box turned by 90 deg or
   slid along a face (its points fit, the right pose is never drawn). When the refined pose's
   fitness / coverage is below `explore_below` (or its fine coverage below `explore_below_fine`),
   `_explore` tries the pose turned about the model's bounding-box centre by the axis rotations of
   its obj frame (modulo its symmetries) and small turns, each on a grid of shifts, screened by
   grid fitness and coverage; the best few are refined as above and replace the pose when they
   score higher, for up to `explore_rounds` rounds. If the fitness (coverage) is then still below
   `retry_below_fitness` (`retry_below_coverage`), the global step runs once more with `retry_feature_knn` candidates (and
   its pose is explored the same way).

Every step is deterministic for given inputs and seed (seeded Generator, single-threaded KD-tree
queries, our own voxel grids and reductions in numpy; Open3D only computes normals, FPFH, the
outlier filter and closest mesh points, all per point).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import numpy as np

from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.geometry import mesh as mesh_geom
from binpick_cli.geometry.symmetry import canonical_pose, symmetry_group
from binpick_cli.pose.observation import Observation, PoseEstimate, View, instance_points


@dataclasses.dataclass(frozen=True)
class RegisterParams:
    """Parameters of the `register` method. Factors are relative to the coarse voxel size."""

    voxel_size_m: float | None = None          # coarse voxel; None: model diameter * voxel_diameter_fraction
    voxel_diameter_fraction: float = 1.0 / 30.0
    icp_voxel_factor: float = 0.5              # fine (ICP) voxel = voxel * this
    outlier_nb_neighbors: int = 20             # statistical outlier removal (0 disables)
    outlier_std_ratio: float = 2.0
    model_sample_count: int = 20000            # surface samples of the CAD mesh before down-sampling
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    fpfh_radius_factor: float = 5.0
    fpfh_max_nn: int = 100
    feature_knn: int = 10                      # candidate model points (nearest FPFH) per scene point
    ransac_max_iterations: int = 20000         # scene point pairs drawn at most
    ransac_min_iterations: int = 512           # ... and at least (no early stop before)
    ransac_confidence: float = 0.9999
    ransac_batch_size: int = 128               # scene pairs per vectorised batch (x feature_knn^2 candidates)
    ransac_distance_factor: float = 1.5        # inlier distance = voxel * this
    ransac_min_edge_fraction: float = 0.15     # sampled pair distance >= diameter * this
    ransac_angle_tolerance_deg: float = 20.0   # point-pair feature angles must agree within this
    ransac_score_points: int = 150             # scene points a hypothesis is first scored on
    ransac_coverage_top: int = 8               # per batch, the best hypotheses by fitness also scored by coverage
    ransac_min_fitness: float = 0.3            # hypotheses below this fitness are not kept
    ransac_refine_top: int = 5                 # best distinct hypotheses refined by ICP, the best one kept
    ransac_stop_fitness: float = 0.95          # early stop once a hypothesis explains this fraction of the
    ransac_stop_coverage: float = 0.95         # points and has a scene point at this share of its visible surface
    retry_below_fitness: float = 0.9           # refined (and explored) fitness below this: search again with ...
    retry_below_coverage: float = 0.9          # ... or refined coverage below this: the same
    retry_feature_knn: int = 20                # ... this many candidate model points per scene point
    explore_below: float = 0.995               # refined fitness or coverage below this ...
    explore_below_fine: float = 0.99           # ... or fine coverage below this: explore the pose's
                                               # neighbourhood (`_explore`) for a better-scoring one
    explore_rounds: int = 4                    # ... at most this many times, while it improves the score (0: off)
    explore_small_turn_deg: float = 5.0        # ... turns: the 24 axis rotations of the obj frame and +- this
                                               # (deg) about each obj axis (0: no small turns)
    explore_steps: int = 3                     # ... translations: +-explore_steps steps per camera axis,
    explore_step_factor: float = 1.5           # ... each step voxel * this
    explore_screen_points: int = 48            # ... all candidates first scored on this many scene points,
    explore_rescore_top: int = 96              # ... the best this many on all coarse points (among them the
    explore_per_rotation: int = 2              # ... best this many translations of every turn)
    explore_score_top: int = 24                # ... the best distinct candidates by fitness scored by coverage
    explore_refine_top: int = 4                # ... the best of those by fitness + coverage refined by ICP
    coverage_weight: float = 1.0               # hypothesis score = fitness + coverage_weight * coverage
    coverage_fine_weight: float = 1.0          # refined poses: + this * the coverage within voxel *
    coverage_fine_factor: float = 0.5          # coverage_fine_factor (tells apart poses whose coarse scores tie)
    icp_rank_points: int = 300                 # scene points of the coarse ICP that ranks the hypotheses
    icp_rank_iterations: int = 15              # its iterations (nearest dense model sample, point to plane)
    icp_max_iterations: int = 30               # final ICP on the exact mesh, all fine points
    icp_max_correspondence_factor: float = 2.0   # coarse ICP after RANSAC starts at voxel * this
    icp_init_correspondence_factor: float = 3.0  # ... and from a given T_init at voxel * this
    icp_final_correspondence_factor: float = 1.0  # last ICP stage: voxel * this
    icp_normal_angle_deg: float = 45.0
    icp_tolerance_m: float = 1e-6              # stop when an update moves no point by more (or stalls)
    icp_max_points: int = 800                  # final ICP on at most this many fine points (evenly spread)
    fitness_distance_factor: float = 1.0       # fitness / inlier RMSE: point-to-mesh distance <= voxel * this
    min_fitness: float = 0.6
    min_points: int = 30                       # points after the fine voxel grid and outlier removal

    def __post_init__(self) -> None:
        if self.voxel_size_m is not None and not self.voxel_size_m > 0:
            raise ValueError("voxel_size_m: expected a positive number or None")
        for name in ("voxel_diameter_fraction", "icp_voxel_factor", "normal_radius_factor", "fpfh_radius_factor",
                     "ransac_distance_factor", "icp_max_correspondence_factor", "icp_final_correspondence_factor",
                     "fitness_distance_factor", "coverage_fine_factor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive number")
        for name in ("icp_rank_points", "icp_rank_iterations", "icp_max_iterations", "icp_max_points",
                     "model_sample_count", "normal_max_nn", "fpfh_max_nn", "feature_knn", "ransac_max_iterations",
                     "ransac_batch_size", "ransac_refine_top", "min_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer")
        for name in ("explore_screen_points", "explore_rescore_top", "explore_per_rotation", "explore_score_top",
                     "explore_refine_top"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer")
        for name in ("explore_rounds", "explore_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a non-negative integer")
        for name in ("explore_small_turn_deg", "coverage_weight", "coverage_fine_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected a non-negative number")
        if not self.explore_step_factor > 0:
            raise ValueError("explore_step_factor: expected a positive number")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError("ransac_confidence: expected a number in (0, 1)")
        if not 0 < self.ransac_angle_tolerance_deg < 90:
            raise ValueError("ransac_angle_tolerance_deg: expected a number in (0, 90)")


# --------------------------------------------------------------------------------------------
# point-cloud helpers


def voxel_down(points: np.ndarray, voxel_m: float, normals: np.ndarray | None = None,
               mode: str = "mean") -> tuple[np.ndarray, np.ndarray | None]:
    """Deterministic voxel grid (origin 0, cubes of `voxel_m`), voxels in sorted key order.
    mode "mean": the centroid of each voxel's points (normals averaged and re-normalised);
    "first": the voxel's first point in input order (a real point, kept exactly on the surface)."""
    cells = np.floor(points / voxel_m).astype(np.int64)
    keys = np.zeros(0, np.int64)
    if len(cells):
        # one int64 per voxel, ordered as the rows (x, y, z) lexicographically: a 1-D unique is
        # several times faster than np.unique(axis=0) and gives the same voxels in the same order
        cells -= cells.min(0)
        span = cells.max(0) + 1
        keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    if mode == "first":
        return points[first], None if normals is None else normals[first]
    sums = np.zeros((len(first), 3))
    np.add.at(sums, inverse, points)
    out = sums / counts[:, None]
    nout = None
    if normals is not None:
        nsum = np.zeros((len(first), 3))
        np.add.at(nsum, inverse, normals)
        norm = np.linalg.norm(nsum, axis=1, keepdims=True)
        nout = np.divide(nsum, norm, out=np.zeros_like(nsum), where=norm > 0)
    return out, nout


def _o3d_cloud(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pc


def estimate_normals(points: np.ndarray, radius_m: float, max_nn: int, towards: np.ndarray | None = None,
                     reference: np.ndarray | None = None) -> np.ndarray:
    """PCA normals (N,3) (Open3D hybrid search), each flipped to point towards `towards` (a point, e.g.
    the camera centre) or to agree with `reference` normals (N,3)."""
    import open3d as o3d

    pc = _o3d_cloud(points)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    n = np.asarray(pc.normals).copy()
    if towards is not None:
        flip = np.einsum("ij,ij->i", n, np.asarray(towards)[None, :] - points) < 0
    elif reference is not None:
        flip = np.einsum("ij,ij->i", n, reference) < 0
    else:
        flip = np.zeros(len(n), bool)
    n[flip] *= -1
    return n


def fpfh(points: np.ndarray, normals: np.ndarray, radius_m: float, max_nn: int) -> np.ndarray:
    """FPFH features (N,33) of a cloud with normals (Open3D, hybrid radius / max-nn search)."""
    import open3d as o3d

    feat = o3d.pipelines.registration.compute_fpfh_feature(
        _o3d_cloud(points, normals), o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    return np.asarray(feat.data).T.copy()


def remove_statistical_outliers(points: np.ndarray, nb_neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices of the points kept by Open3D's statistical outlier removal (mean distance to the
    `nb_neighbors` nearest points within mean + std_ratio * std of all points), sorted."""
    if nb_neighbors <= 0 or len(points) <= nb_neighbors:
        return np.arange(len(points))
    _, idx = _o3d_cloud(points).remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return np.sort(np.asarray(idx, dtype=np.int64))


# --------------------------------------------------------------------------------------------
# model cache


@dataclasses.dataclass(eq=False)
class _ModelData:
    diameter_m: float
    voxel_m: float
    points: np.ndarray     # (M,3) coarse model cloud
    normals: np.ndarray    # (M,3)
    features: np.ndarray   # (M,33)
    scene: Any             # open3d RaycastingScene of the mesh
    face_normals: np.ndarray  # (F,3)
    grid: np.ndarray       # (X,Y,Z) bool: cell centre within the inlier distance of the surface
    grid_origin: np.ndarray  # (3,) obj frame corner of cell (0,0,0)
    grid_cell_m: float
    dense_points: np.ndarray  # (S,3) surface samples, exact face normals below
    dense_normals: np.ndarray
    dense_tree: Any           # scipy cKDTree of dense_points
    center: np.ndarray | None = None  # (3,) obj frame centre of the mesh's axis-aligned bounding box
    grid_fine: np.ndarray | None = None  # like grid, within voxel * fitness_distance_factor (`_explore`)


_model_cache: dict[tuple, _ModelData] = {}
_diameter_cache: dict[tuple, float] = {}
_MAX_CACHE = 32


def _model_key(model: ObjectModel) -> tuple:
    v = np.ascontiguousarray(model.vertices_m)
    f = np.ascontiguousarray(model.faces)
    return (model.name, v.shape, f.shape, hash(v.tobytes()), hash(f.tobytes()))


def model_diameter(model: ObjectModel) -> float:
    key = _model_key(model)
    if key not in _diameter_cache:
        _diameter_cache[key] = mesh_geom.diameter(model.vertices_m)
    return _diameter_cache[key]


def resolve_voxel(model: ObjectModel, p: RegisterParams) -> float:
    return float(p.voxel_size_m) if p.voxel_size_m is not None else model_diameter(model) * p.voxel_diameter_fraction


def model_data(model: ObjectModel, p: RegisterParams) -> _ModelData:
    """Coarse model cloud, normals, FPFH and the mesh's closest-point structure (cached)."""
    import open3d as o3d

    voxel = resolve_voxel(model, p)
    key = (_model_key(model), voxel, p.model_sample_count, p.normal_radius_factor, p.normal_max_nn,
           p.fpfh_radius_factor, p.fpfh_max_nn, p.ransac_distance_factor, p.fitness_distance_factor)
    hit = _model_cache.get(key)
    if hit is not None:
        return hit
    pts, nrm = mesh_geom.sample_surface(model.vertices_m, model.faces, p.model_sample_count, seed=0)
    cpts, cnrm = voxel_down(pts, voxel, nrm)
    cn = estimate_normals(cpts, voxel * p.normal_radius_factor, p.normal_max_nn, reference=cnrm)
    feats = fpfh(cpts, cn, voxel * p.fpfh_radius_factor, p.fpfh_max_nn)
    rc = o3d.t.geometry.RaycastingScene()
    tmesh = o3d.t.geometry.TriangleMesh()
    tmesh.vertex.positions = o3d.core.Tensor(np.asarray(model.vertices_m, dtype=np.float32))
    tmesh.triangle.indices = o3d.core.Tensor(np.asarray(model.faces, dtype=np.int32))
    rc.add_triangles(tmesh)
    fn, _ = mesh_geom.face_normals_areas(model.vertices_m, model.faces)
    grid, origin, cell = _distance_grid(pts, voxel * p.ransac_distance_factor, voxel * 0.5)
    # same cells and origin as `grid` (the margin is the larger threshold's), a tighter threshold
    grid_fine, _, _ = _distance_grid(pts, voxel * p.ransac_distance_factor, voxel * 0.5,
                                     keep_m=voxel * min(p.fitness_distance_factor, p.ransac_distance_factor))
    from scipy.spatial import cKDTree

    data = _ModelData(model_diameter(model), voxel, cpts, cn, feats, rc, fn, grid, origin, cell, pts, nrm, cKDTree(pts),
                     0.5 * (np.min(model.vertices_m, 0) + np.max(model.vertices_m, 0)), grid_fine)
    if len(_model_cache) >= _MAX_CACHE:
        _model_cache.pop(next(iter(_model_cache)))
    _model_cache[key] = data
    return data


def _distance_grid(points: np.ndarray, thr_m: float, cell_m: float, keep_m: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """Boolean grid over the points' bounding box (plus thr_m): True where the cell centre lies
    within keep_m (default thr_m, at most thr_m) of an occupied cell's centre (scipy's exact
    Euclidean distance transform)."""
    from scipy.ndimage import distance_transform_edt

    origin = points.min(0) - thr_m - cell_m
    shape = np.ceil((points.max(0) + thr_m + cell_m - origin) / cell_m).astype(np.int64) + 1
    occ = np.zeros(tuple(shape), bool)
    idx = np.floor((points - origin) / cell_m).astype(np.int64)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    dist = distance_transform_edt(~occ, sampling=cell_m)
    grid = dist <= (thr_m if keep_m is None else min(keep_m, thr_m))
    # the boundary layer lies farther than thr_m from every point (the margin above); kept False
    # explicitly, so that `_grid_fitness` may clip outside points onto it
    grid[[0, -1], :, :] = False
    grid[:, [0, -1], :] = False
    grid[:, :, [0, -1]] = False
    return grid, origin, float(cell_m)


def _closest_on_mesh(md: _ModelData, points_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points (N,3) on the mesh, their triangles' normals (N,3), both in the obj frame, and
    whether each closest point lies inside its triangle (N,) (else on an edge or a vertex).

    Open3D's RaycastingScene works in float32; the closest point is refined in float64 by projecting
    onto the found triangle's plane (exact for points whose closest point is inside the triangle)."""
    import open3d as o3d

    q = o3d.core.Tensor(np.asarray(points_obj, dtype=np.float32))
    ans = md.scene.compute_closest_points(q)
    cp = ans["points"].numpy().astype(np.float64)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    n = md.face_normals[tri]
    # float64 refinement along the normal: closest = p - ((p - cp) . n) n + (tangential part of cp)
    d = points_obj - cp
    along = np.einsum("ij,ij->i", d, n)
    tangential = d - along[:, None] * n
    inside = np.linalg.norm(tangential, axis=1) < 1e-5
    cp[inside] = points_obj[inside] - along[inside, None] * n[inside]
    return cp, n, inside


# --------------------------------------------------------------------------------------------
# global step


def _fitness(md: _ModelData, pts_cam: np.ndarray, T: np.ndarray, thr_m: float) -> tuple[float, float]:
    """(fitness, inlier RMSE m): share of the scene points within thr_m of the mesh at pose T, and
    the RMS point-to-mesh distance of those points (inf when there are none)."""
    R, t = T[:3, :3], T[:3, 3]
    p_obj = (pts_cam - t) @ R
    cp, _, _ = _closest_on_mesh(md, p_obj)
    d = np.linalg.norm(p_obj - cp, axis=1)
    inl = d <= thr_m
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    return float(inl.mean()), rmse


@dataclasses.dataclass(frozen=True, eq=False)
class _DepthContext:
    """The frame's depth map and intrinsics, when known: lets the coverage score tell model surface
    hidden behind an occluder (measured depth in front of it) from surface that should have been
    seen (measured depth behind it, or nothing there)."""

    K: np.ndarray
    depth_m: np.ndarray
    mask: np.ndarray | None = None   # (H,W) bool: the instance's own pixels


def _coverage(md: _ModelData, T: np.ndarray, scene_tree: Any, thr_m: float,
              ctx: _DepthContext | None = None) -> float:
    """Share of the model's surface seen from the camera at pose T (coarse model points facing the
    camera and in front in a coarse angular z-buffer) that has a scene point within thr_m. Among
    poses that explain the points equally well, the right one leaves the least visible model
    surface unexplained (a box seen from one side fits the points at several poses, which differ
    here). With the depth map (ctx), surface behind a measured occluder (depth in front of the
    model by more than thr_m, at a pixel outside the instance's mask) or where the depth map has no
    measurement is left out, so occlusion by other objects and sensor dropout do not count against
    a pose; the instance's own pixels never occlude it."""
    pc = md.points @ T[:3, :3].T + T[:3, 3]
    nc = md.normals @ T[:3, :3].T
    z = pc[:, 2]
    # facing the camera, not at a grazing angle (> ~75 deg: a depth sensor barely sees those)
    front = (z > 1e-6) & (np.einsum("ij,ij->i", nc, pc) < -0.25 * np.linalg.norm(pc, axis=1))
    if not front.any():
        return 0.0
    pf = pc[front]
    zf = pf[:, 2]
    cell = md.voxel_m / float(np.median(zf))
    uv = np.floor(pf[:, :2] / zf[:, None] / cell).astype(np.int64)
    _, inv = np.unique(uv, axis=0, return_inverse=True)
    inv = inv.ravel()
    zmin = np.full(inv.max() + 1, np.inf)
    np.minimum.at(zmin, inv, zf)
    vis = zf <= zmin[inv] + thr_m
    pv = pf[vis]
    if ctx is not None:
        K = ctx.K
        H, W = ctx.depth_m.shape
        u = np.rint(K[0, 0] * pv[:, 0] / pv[:, 2] + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * pv[:, 1] / pv[:, 2] + K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = np.zeros(len(pv))
        d[inside] = ctx.depth_m[v[inside], u[inside]]
        occluded = (d > 0) & (d < pv[:, 2] - thr_m)
        if ctx.mask is not None:
            own = np.zeros(len(pv), bool)
            own[inside] = ctx.mask[v[inside], u[inside]]
            occluded &= ~own
        occluded |= d <= 0          # no measurement there: unknown, left out too
        pv = pv[inside & ~occluded]
        if not len(pv):
            return 0.0
    dist, _ = scene_tree.query(pv, k=1, distance_upper_bound=thr_m)
    return float(np.mean(np.isfinite(dist)))


def _better(a: tuple[float, float], b: tuple[float, float], fit_tol: float) -> bool:
    """Pose score a = (fitness, coverage) beats b: clearly higher fitness, or fitness within
    fit_tol and higher coverage."""
    if a[0] > b[0] + fit_tol:
        return True
    if a[0] < b[0] - fit_tol:
        return False
    return a[1] > b[1]


def _frames(p: np.ndarray, q: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal frames (..., 3, 3) (columns e1, e2, e3) of oriented point pairs: e1 along q - p,
    e2 the normal n made orthogonal to e1; and |sin| of the angle between n and q - p (...,)."""
    e1 = q - p
    e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = n - np.sum(n * e1, axis=-1, keepdims=True) * e1
    s = np.linalg.norm(e2, axis=-1)
    e2 = e2 / np.maximum(s, 1e-12)[..., None]
    return np.stack([e1, e2, np.cross(e1, e2)], axis=-1), s


def _ppf(p: np.ndarray, q: np.ndarray, n_p: np.ndarray, n_q: np.ndarray) -> tuple[np.ndarray, ...]:
    """Point-pair feature: distance, angle(n_p, d), angle(n_q, d), angle(n_p, n_q) (radians)."""
    d = q - p
    dist = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(dist, 1e-12)[..., None]

    def ang(a, b):
        return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))
    return dist, ang(n_p, u), ang(n_q, u), ang(n_p, n_q)


def _grid_fitness(md: _ModelData, R: np.ndarray, t: np.ndarray, pts_cam: np.ndarray,
                  fine: bool = False) -> np.ndarray:
    """(B,) share of the scene points (N,3) that land within the inlier distance of the model
    surface for each pose (R (B,3,3), t (B,3)), by lookup in the model's distance grid (fine: the
    tighter `grid_fine`, within the fitness distance). Points
    outside the grid are clipped onto its boundary layer, which is False (`_distance_grid`)."""
    Rt = np.transpose(R, (0, 2, 1)) / md.grid_cell_m                                # (B,3,3)
    off = -(np.einsum("bij,bj->bi", Rt, t) + md.grid_origin / md.grid_cell_m)        # (B,3)
    q = np.matmul(Rt, np.ascontiguousarray(pts_cam.T)) + off[:, :, None]           # (B,3,N) cells
    shape = md.grid.shape
    i0 = np.clip(np.floor(q[:, 0]), 0, shape[0] - 1).astype(np.int64)
    i1 = np.clip(np.floor(q[:, 1]), 0, shape[1] - 1).astype(np.int64)
    i2 = np.clip(np.floor(q[:, 2]), 0, shape[2] - 1).astype(np.int64)
    flat = (i0 * shape[1] + i1) * shape[2] + i2
    grid = md.grid_fine if fine and md.grid_fine is not None else md.grid
    return grid.ravel()[flat].mean(axis=1)


def _ransac(sc_pts: np.ndarray, sc_nrm: np.ndarray, sc_feat: np.ndarray, md: _ModelData,
            p: RegisterParams, rng: np.random.Generator, ctx: _DepthContext | None = None
            ) -> tuple[list[np.ndarray], dict[str, float]]:
    """Seeded RANSAC over FPFH correspondences with two-point oriented hypotheses.

    Each iteration draws a pair of scene points (numpy Generator, so a seed reproduces it) at least
    `ransac_min_edge_fraction` of the diameter apart; each point's candidates are its `feature_knn`
    nearest model points in FPFH space (scipy cKDTree). Every candidate pair whose point-pair
    feature (distance, the normals' angles to the connecting line and to each other) agrees with the
    scene pair's gives one pose (the two oriented points' frames aligned). Poses are scored by the
    share of all scene points within the inlier distance of the model surface (a precomputed
    distance grid), the best `ransac_refine_top` distinct ones kept. Stops at the RANSAC bound for
    `ransac_confidence` (w = share of scene points whose candidates include a point consistent with
    the best pose, a pair being good with probability w^2), at `ransac_stop_fitness`, or after
    `ransac_max_iterations` pairs. Returns the kept poses T_cam_from_obj, best first."""
    from scipy.spatial import cKDTree

    voxel = md.voxel_m
    N = len(sc_pts)
    k = min(p.feature_knn, len(md.features))
    _, nn = cKDTree(md.features).query(sc_feat, k=k)
    nn = np.asarray(nn).reshape(N, k)
    thr = voxel * p.ransac_distance_factor
    min_d, max_d = md.diameter_m * p.ransac_min_edge_fraction, md.diameter_m * 1.05
    tol = math.radians(p.ransac_angle_tolerance_deg)
    log_fail = math.log(1.0 - p.ransac_confidence)
    mp, mn = md.points, md.normals

    tree = cKDTree(sc_pts)
    sub = sc_pts[np.linspace(0, N - 1, min(N, p.ransac_score_points)).astype(np.int64)]
    kept: list[tuple[float, float, int, np.ndarray, float]] = []    # (score, fitness, order, T, coverage)
    drawn, hyps, order = 0, 0, 0
    needed = p.ransac_max_iterations
    best = -1.0
    while drawn < min(max(needed, p.ransac_min_iterations), p.ransac_max_iterations):
        B = min(p.ransac_batch_size, p.ransac_max_iterations - drawn)
        ij = rng.integers(0, N, size=(B, 2))
        drawn += B
        d_s = np.linalg.norm(sc_pts[ij[:, 0]] - sc_pts[ij[:, 1]], axis=1)
        ok = (d_s >= min_d) & (d_s <= max_d)
        ij = ij[ok]
        if not len(ij):
            continue
        si, sj = sc_pts[ij[:, 0]], sc_pts[ij[:, 1]]
        ni, nj = sc_nrm[ij[:, 0]], sc_nrm[ij[:, 1]]
        f_s = _ppf(si, sj, ni, nj)                                     # each (b,)
        ci, cj = nn[ij[:, 0]], nn[ij[:, 1]]                            # (b,k) model indices
        mi, mj = mp[ci][:, :, None], mp[cj][:, None, :]                # (b,k,1,3), (b,1,k,3)
        f_m = _ppf(mi, mj, mn[ci][:, :, None], mn[cj][:, None, :])     # each (b,k,k)
        good = np.abs(f_m[0] - f_s[0][:, None, None]) <= thr
        for a in (1, 2, 3):
            good &= np.abs(f_m[a] - f_s[a][:, None, None]) <= tol
        b_idx, ki, kj = np.nonzero(good)
        if not len(b_idx):
            continue
        F_s, s_s = _frames(si[b_idx], sj[b_idx], ni[b_idx])
        F_m, s_m = _frames(mp[ci[b_idx, ki]], mp[cj[b_idx, kj]], mn[ci[b_idx, ki]])
        ok = (s_s > 0.25) & (s_m > 0.25)                               # normal not along the line
        if not ok.any():
            continue
        R = np.einsum("bij,bkj->bik", F_s[ok], F_m[ok])                # F_s F_m^T
        mid_s = 0.5 * (si[b_idx] + sj[b_idx])[ok]
        mid_m = 0.5 * (mp[ci[b_idx, ki]] + mp[cj[b_idx, kj]])[ok]
        t = mid_s - np.einsum("bij,bj->bi", R, mid_m)
        hyps += len(R)
        fit = _grid_fitness(md, R, t, sub)               # on a fixed subset first, then the best on all
        top = np.argsort(-fit, kind="stable")[:p.ransac_coverage_top]
        fit_all = _grid_fitness(md, R[top], t[top], sc_pts)
        for j, f in zip(top, fit_all):
            if f < p.ransac_min_fitness:
                continue
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[j], t[j]
            if any(_same_pose(T, e[3], thr) for e in kept):
                continue
            cov = _coverage(md, T, tree, thr, ctx)
            kept.append((float(f) + p.coverage_weight * cov, float(f), order, T, cov))
            order += 1
        kept.sort(key=lambda e: (-e[0], e[2]))
        del kept[p.ransac_refine_top:]
        if kept and kept[0][0] > best:
            best = kept[0][0]
            if (kept[0][1] >= p.ransac_stop_fitness and kept[0][4] >= p.ransac_stop_coverage
                    and drawn >= p.ransac_min_iterations):
                break
            T = kept[0][3]
            pred = np.einsum("ij,nkj->nki", T[:3, :3], mp[nn]) + T[:3, 3]   # (N,k,3)
            w = float(np.mean(np.any(np.linalg.norm(pred - sc_pts[:, None], axis=2) < thr, axis=1)))
            w2 = w * w
            needed = drawn if w2 >= 1 else (p.ransac_max_iterations if w2 <= 0 else
                                            min(p.ransac_max_iterations, int(math.ceil(log_fail / math.log1p(-w2)))))
    info = {"ransac_iterations": int(drawn), "ransac_hypotheses": int(hyps),
            "ransac_fitness": float(kept[0][1]) if kept else 0.0, "ransac_coverage": float(kept[0][4]) if kept else 0.0}
    return [e[3] for e in kept], info


def _rotations24() -> np.ndarray:
    """(24,3,3) the proper rotations that map the coordinate axes onto the axes (signed permutation
    matrices with determinant 1), identity first."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            S = np.zeros((3, 3))
            S[np.arange(3), perm] = signs
            if np.linalg.det(S) > 0:
                out.append(S)
    out.sort(key=lambda S: -np.trace(S))
    return np.stack(out)


_ROT24 = _rotations24()


def _explore_rotations(symmetries: np.ndarray, small_turn_deg: float = 0.0) -> np.ndarray:
    """The rotations `_explore` tries for a model with these discrete symmetries (S,4,4) (cached;
    see `_explore_rotations_cached`)."""
    syms = np.ascontiguousarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    return _explore_rotations_cached(syms.tobytes(), len(syms), float(small_turn_deg))


@functools.lru_cache(maxsize=64)
def _explore_rotations_cached(syms_bytes: bytes, count: int, small_turn_deg: float) -> np.ndarray:
    """(K,3,3) one member of `_ROT24` per class modulo the model's discrete symmetries (their
    rotation parts; a turn that maps the model onto itself gives no new pose), identity first,
    then (small_turn_deg > 0) the six turns by +-small_turn_deg about the obj axes."""
    syms = np.frombuffer(syms_bytes, dtype=np.float64).reshape(count, 4, 4)
    G = symmetry_group(syms)[:, :3, :3] if len(syms) else np.eye(3)[None]
    out: list[np.ndarray] = []
    for S in _ROT24:
        if not any(np.allclose(S, Q @ g, atol=1e-3) for Q in out for g in G):
            out.append(S)
    # small turns (+-small_turn_deg about each obj axis): ICP can stall a few degrees off on a box
    # whose faces are seen at grazing angles
    if small_turn_deg > 0:
        a = math.radians(small_turn_deg)
        for axis in range(3):
            for sgn in (1.0, -1.0):
                k = np.zeros(3)
                k[axis] = sgn * a
                out.append(_rotvec(k))
    rot = np.stack(out)
    rot.setflags(write=False)
    return rot


def _rotvec(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    theta = float(np.linalg.norm(omega))
    if theta == 0:
        return np.eye(3)
    kx = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]]) / theta
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def _explore(md: _ModelData, T: np.ndarray, sc_pts: np.ndarray, scene_tree: Any, p: RegisterParams,
             ctx: _DepthContext | None = None, rotations: np.ndarray = _ROT24) -> list[np.ndarray]:
    """Candidate poses near a refined pose T that RANSAC may have missed: the model turned about
    its bounding-box centre by `rotations` (obj frame; `_explore_rotations`: the 24 axis-aligned
    rotations distinct modulo the model's symmetries, and small turns: a box seen from a few sides
    fits its points at poses turned by 90 deg, FPFH of flat faces cannot tell them apart, and ICP
    can stall a few degrees off), each shifted by a grid of translations (+-explore_steps steps of
    voxel * explore_step_factor along each camera axis: sliding along a face). All candidates are
    scored by grid fitness (within the fitness distance) on `explore_screen_points` of sc_pts, the
    best `explore_per_rotation` of every turn and the best overall up to `explore_rescore_top` on
    all sc_pts, the best `explore_score_top` distinct ones (at most `explore_per_rotation` per turn)
    by fitness + coverage too; returns the best `explore_refine_top` of those (best first), for
    ICP. Deterministic (no sampling)."""
    voxel = md.voxel_m
    thr = voxel * p.ransac_distance_factor
    c_m = md.center if md.center is not None else 0.5 * (md.points.min(0) + md.points.max(0))
    R, t = T[:3, :3], T[:3, 3]
    c_cam = R @ c_m + t
    Rs = np.einsum("ij,bjk->bik", R, rotations)                    # (K,3,3)
    t0 = c_cam - np.einsum("bij,j->bi", Rs, c_m)                    # rotation about the centre
    g = np.arange(-p.explore_steps, p.explore_steps + 1) * voxel * p.explore_step_factor
    offs = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    Ra = np.repeat(Rs, len(offs), axis=0)
    ta = (t0[:, None] + offs[None]).reshape(-1, 3)
    # two stages: every candidate on a few evenly spread points, the best ones on all
    few = sc_pts[np.linspace(0, len(sc_pts) - 1, min(len(sc_pts), p.explore_screen_points)).astype(np.int64)]
    fit0 = _grid_fitness(md, Ra, ta, few, fine=True).reshape(len(Rs), len(offs))
    # the best translations of every rotation (so that each rotation gets its chance), then the
    # best of the rest overall
    per = np.argsort(-fit0, axis=1, kind="stable")[:, :p.explore_per_rotation]
    first = (per + np.arange(len(Rs))[:, None] * len(offs)).ravel()
    fit0 = fit0.ravel()
    rest = np.ones(len(fit0), bool)
    rest[first] = False
    others = np.nonzero(rest)[0]
    others = others[np.argsort(-fit0[others], kind="stable")[:max(0, p.explore_rescore_top - len(first))]]
    keep = np.concatenate([first, others])
    Ra, ta = Ra[keep], ta[keep]
    fit = _grid_fitness(md, Ra, ta, sc_pts, fine=True)
    order = np.argsort(-fit, kind="stable")
    chosen: list[tuple[float, int, np.ndarray]] = []
    rot_of = keep // len(offs)
    per_rot = np.zeros(len(Rs), np.int64)
    for j in order:
        if len(chosen) >= p.explore_score_top or fit[j] < p.ransac_min_fitness:
            break
        if per_rot[rot_of[j]] >= p.explore_per_rotation:
            continue
        C = np.eye(4)
        C[:3, :3], C[:3, 3] = Ra[j], ta[j]
        if any(_same_pose(C, e[2], 0.5 * voxel * p.explore_step_factor) for e in chosen):
            continue
        per_rot[rot_of[j]] += 1
        chosen.append((float(fit[j]), int(j), C))
    scored = [(-(f + p.coverage_weight * _coverage(md, C, scene_tree, thr, ctx)), j, C) for f, j, C in chosen]
    scored.sort(key=lambda e: (e[0], e[1]))
    return [e[2] for e in scored[:p.explore_refine_top]]


def _same_pose(A: np.ndarray, B: np.ndarray, tol_m: float) -> bool:
    return bool(np.linalg.norm(A[:3, 3] - B[:3, 3]) < tol_m
                and np.trace(A[:3, :3].T @ B[:3, :3]) > 1 + 2 * math.cos(math.radians(10)))


# --------------------------------------------------------------------------------------------
# ICP


def icp_point_to_plane(md: _ModelData, pts_cam: np.ndarray, nrm_cam: np.ndarray | None, T_init: np.ndarray,
                       p: RegisterParams, max_iterations: int | None = None, exact: bool = True,
                       start_factor: float | None = None) -> tuple[np.ndarray, int]:
    """Point-to-plane ICP of scene points (N,3) cam onto the model; (T_cam_from_obj, iterations).

    exact=True: correspondences are the closest points on the mesh (point to plane inside a
    triangle, point to edge / vertex outside), so a noise-free scene converges to the exact pose;
    exact=False: the nearest dense surface sample and its face normal (faster, for ranking
    hypotheses). The correspondence distance shrinks linearly from voxel * start_factor to
    voxel * icp_final_correspondence_factor over the first third of the iterations."""
    T = np.asarray(T_init, dtype=np.float64).copy()
    iters = p.icp_max_iterations if max_iterations is None else max_iterations
    voxel = md.voxel_m
    d_lo = voxel * p.icp_final_correspondence_factor
    d_hi = voxel * (p.icp_max_correspondence_factor if start_factor is None else start_factor)
    cos_n = math.cos(math.radians(p.icp_normal_angle_deg))
    c = pts_cam.mean(0)
    ramp = max(1, iters // 3)
    it = 0
    stalled, best_move = 0, math.inf
    for it in range(1, iters + 1):
        frac = min(1.0, (it - 1) / ramp)
        dmax = d_hi + (d_lo - d_hi) * frac
        R, t = T[:3, :3], T[:3, 3]
        p_obj = (pts_cam - t) @ R                       # scene points in the obj frame
        if exact:
            cp, n, inside = _closest_on_mesh(md, p_obj)
        else:
            _, j = md.dense_tree.query(p_obj, k=1)
            cp, n, inside = md.dense_points[j], md.dense_normals[j], np.ones(len(p_obj), bool)
        diff = p_obj - cp
        dist = np.linalg.norm(diff, axis=1)
        keep = dist <= dmax
        # residual direction: the face normal where the closest point is inside a triangle (point
        # to plane), else the direction to the edge / vertex (point to surface), which also holds
        # the pose along a face whose outline is seen
        far = ~inside & (dist > 1e-9)
        if nrm_cam is not None:  # normal compatibility, where the closest point has one normal
            keep &= far | (np.einsum("ij,ij->i", nrm_cam @ R, n) > cos_n)
        if keep.sum() < 6:
            break
        n = n.copy()
        n[far] = diff[far] / dist[far, None]
        # camera frame, about the scene centroid c (keeps rotation and translation well
        # conditioned): the model moves by q -> R_d (q - c) + c + t_d, R_d ~ I + [omega]x. Target
        # point q = R cp + t with normal m = R n; residual r = (R_d^T (x - c - t_d) - (q - c)) . m
        # for the scene point x, linearised r ~ r0 - omega . ((x - c) x m) - t_d . m
        x = pts_cam[keep] - c
        q = cp[keep] @ R.T + t - c
        mn = n[keep] @ R.T
        r = np.einsum("ij,ij->i", x - q, mn)
        huber = max(voxel * 0.25, 1e-6)
        w = np.where(np.abs(r) <= huber, 1.0, huber / np.maximum(np.abs(r), 1e-30))
        J = -np.concatenate([np.cross(x, mn), mn], axis=1)   # d r / d (omega, t_d)
        A = (J * w[:, None]).T @ J
        b = -(J * w[:, None]).T @ r
        # Levenberg-style damping: directions the points do not constrain (e.g. sliding along a
        # single visible plane) stay put instead of drifting
        A += np.diag(1e-6 * np.full(6, max(float(np.max(np.diag(A))), 1e-30)))
        try:
            delta = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            break
        omega, dt = delta[:3], delta[3:]
        theta = float(np.linalg.norm(omega))
        if theta > 0:
            kx = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]]) / theta
            Rd = np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx
        else:
            Rd = np.eye(3)
        Td = np.eye(4)
        Td[:3, :3], Td[:3, 3] = Rd, c + dt - Rd @ c
        T = Td @ T
        move = theta * float(np.max(np.linalg.norm(x, axis=1))) + float(np.linalg.norm(dt))
        if frac >= 1.0:
            # converged, or stalled: on noisy points the update settles into a jitter well below
            # the noise instead of shrinking, so stop once it has not shrunk for three iterations
            if move < p.icp_tolerance_m:
                break
            stalled = stalled + 1 if move > 0.5 * best_move else 0
            best_move = min(best_move, move)
            if stalled >= 3:
                break
    return T, it


# --------------------------------------------------------------------------------------------
# entry points


def register(view: View, obs: Observation, model: ObjectModel, p: RegisterParams,
             T_init: np.ndarray | None = None, seed: int = 0) -> PoseEstimate:
    """Pose of one instance from its masked depth points (see the module docstring)."""
    mask = np.asarray(obs.mask, dtype=bool)
    if mask.shape != view.shape:
        raise ValueError(f"mask shape {mask.shape} != depth shape {view.shape}")
    t0 = time.perf_counter()
    pts = instance_points(view, mask)[0]
    est = register_points(pts, model, p, T_init=T_init, seed=seed, K=view.K, depth_m=view.depth_m,
                          mask=mask)
    est.quality["time_s"] = time.perf_counter() - t0
    return est


def register_points(points_cam: np.ndarray, model: ObjectModel, p: RegisterParams,
                    T_init: np.ndarray | None = None, seed: int = 0, *, K: np.ndarray | None = None,
                    depth_m: np.ndarray | None = None, mask: np.ndarray | None = None) -> PoseEstimate:
    """Pose T_cam_from_obj of `model` from an instance's points (N,3) in the camera frame (metres).

    Global mode (T_init None): FPFH + seeded RANSAC, then ICP. Initialised mode: ICP from T_init
    (e.g. a keypoint / PnP pose). Failures: "too_few_points" (fewer than p.min_points after outlier
    removal, or too few for features), "no_hypothesis" (RANSAC found no consistent triplet),
    "low_fitness" (the refined pose explains less than p.min_fitness of the points; the pose is then
    still withheld). Symmetric models: the canonical member of the pose's discrete symmetry class
    (geometry.symmetry.canonical_pose); continuous symmetries are not canonicalised yet (the ICP
    result is returned as is).

    K (3,3), depth_m (H,W) and mask (H,W) bool, optional (`register` passes them): the frame's
    depth map and the instance's mask, so that hypotheses are not penalised for model surface
    hidden behind another object (see `_coverage`)."""
    from scipy.spatial import cKDTree

    ctx = None if K is None or depth_m is None else _DepthContext(
        np.asarray(K, dtype=np.float64), np.asarray(depth_m), None if mask is None else np.asarray(mask, dtype=bool))

    t0 = time.perf_counter()
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    n_raw = len(pts)
    if n_raw < p.min_points:
        return PoseEstimate.failed("too_few_points", num_points=n_raw, time_s=time.perf_counter() - t0)
    md = model_data(model, p)
    voxel = md.voxel_m
    # outliers are removed after the fine voxel grid, where the density no longer depends on the
    # viewing angle (on the raw points a face seen at a grazing angle would go as "outliers")
    fine, _ = voxel_down(pts, voxel * p.icp_voxel_factor, mode="first")
    fine = fine[remove_statistical_outliers(fine, p.outlier_nb_neighbors, p.outlier_std_ratio)]
    quality: dict[str, float] = {"num_points_raw": int(n_raw), "num_points": int(len(fine)),
                                 "voxel_size_m": float(voxel)}
    if len(fine) < p.min_points:
        return PoseEstimate.failed("too_few_points", **quality, time_s=time.perf_counter() - t0)
    fine_n = estimate_normals(fine, voxel * p.normal_radius_factor, p.normal_max_nn, towards=np.zeros(3))
    if T_init is None:
        coarse, _ = voxel_down(fine, voxel)
        if len(coarse) < 6:
            return PoseEstimate.failed("too_few_points", **quality, time_s=time.perf_counter() - t0)
        cn = estimate_normals(coarse, voxel * p.normal_radius_factor, p.normal_max_nn, towards=np.zeros(3))
        cf = fpfh(coarse, cn, voxel * p.fpfh_radius_factor, p.fpfh_max_nn)
        quality["num_points_global"] = int(len(coarse))
        t1 = time.perf_counter()
        rng = np.random.default_rng(seed)
        hyps, info = _ransac(coarse, cn, cf, md, p, rng, ctx)
        start = p.icp_max_correspondence_factor
        quality.update(info)
        quality["ransac_time_s"] = time.perf_counter() - t1
        if not hyps:
            return PoseEstimate.failed("no_hypothesis", **quality, time_s=time.perf_counter() - t0)
        mode = "global"
    else:
        T0 = np.asarray(T_init, dtype=np.float64)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise ValueError("T_init: expected a finite (4,4) matrix")
        hyps = [T0]
        start = p.icp_init_correspondence_factor
        quality["ransac_iterations"] = 0
        mode = "initialised"
    t2 = time.perf_counter()
    thr_fit = voxel * p.fitness_distance_factor
    fine_tree = cKDTree(fine)
    rank_idx = np.linspace(0, len(fine) - 1, min(len(fine), p.icp_rank_points)).astype(np.int64)
    icp_idx = np.linspace(0, len(fine) - 1, min(len(fine), p.icp_max_points)).astype(np.int64)

    thr_cov, thr_cov_fine = voxel * p.ransac_distance_factor, voxel * p.coverage_fine_factor

    def score(fit: float, cov: float, cov_fine: float) -> float:
        return fit + p.coverage_weight * cov + p.coverage_fine_weight * cov_fine

    def rank_score(T: np.ndarray) -> tuple[float, float]:
        """(score, rmse) of a pose on the ranking points."""
        fit, rmse = _fitness(md, fine[rank_idx], T, thr_fit)
        cov = _coverage(md, T, fine_tree, thr_cov, ctx)
        cov_f = _coverage(md, T, fine_tree, thr_cov_fine, ctx) if p.coverage_fine_weight else 0.0
        return score(fit, cov, cov_f), rmse

    def refine(hyps: list[np.ndarray], start: float, beat: float | None = None) -> tuple | None:
        """Coarse ICP of every hypothesis, ranked by `score` (then RMSE, then rank); exact ICP of
        the best one. (T, icp iterations, fitness, rmse, coverage, rank, fine coverage, score);
        None when `beat` is given and no hypothesis' ranking score exceeds it."""
        results = []
        for rank, T0 in enumerate(hyps):
            T, _ = icp_point_to_plane(md, fine[rank_idx], fine_n[rank_idx], T0, p, p.icp_rank_iterations,
                                      exact=False, start_factor=start)
            sc, rmse = rank_score(T)
            results.append((-sc, rmse, rank, T))
        results.sort(key=lambda e: (e[0], e[1], e[2]))
        if beat is not None and not -results[0][0] > beat:
            return None
        rank, T = results[0][2], results[0][3]
        T, iters = icp_point_to_plane(md, fine[icp_idx], fine_n[icp_idx], T, p, exact=True,
                                      start_factor=p.icp_final_correspondence_factor * 1.5)
        fit, rmse = _fitness(md, fine, T, thr_fit)
        cov = _coverage(md, T, fine_tree, thr_cov, ctx)
        cov_f = _coverage(md, T, fine_tree, thr_cov_fine, ctx)
        return T, iters, fit, rmse, cov, rank, cov_f, score(fit, cov, cov_f)

    res = refine(hyps, start)
    explore_rot = (_explore_rotations(model.symmetries_discrete, p.explore_small_turn_deg)
                   if mode == "global" and p.explore_rounds > 0 else None)
    if mode == "global":
        quality["explore_time_s"] = 0.0

    def explore(res: tuple) -> tuple:
        """A pose that leaves points or visible surface unexplained: look around it (turned by the
        axis rotations, shifted) for a better one that the sampled hypotheses missed, repeatedly
        while that improves the score."""
        t3 = time.perf_counter()
        for _ in range(p.explore_rounds if explore_rot is not None else 0):
            if min(res[2], res[4]) >= p.explore_below and res[6] >= p.explore_below_fine:
                break
            cands = _explore(md, res[0], coarse, fine_tree, p, ctx, explore_rot)
            quality["explored"] = quality.get("explored", 0) + 1
            if not cands:
                break
            # the exact ICP only for a candidate that beats the pose on the ranking points
            second = refine(cands, start, beat=rank_score(res[0])[0])
            if second is None or not second[7] > res[7]:
                break
            res = second
            quality["explore_improved"] = quality.get("explore_improved", 0) + 1
        if explore_rot is not None:
            quality["explore_time_s"] += time.perf_counter() - t3
        return res

    res = explore(res)
    if (mode == "global" and (res[2] < p.retry_below_fitness or res[4] < p.retry_below_coverage)
            and p.retry_feature_knn > p.feature_knn):
        # a poor best pose: the right one may lack good correspondences among the nearest
        # features; search again with more candidates per point (same seeded generator stream)
        t3 = time.perf_counter()
        hyps2, info2 = _ransac(coarse, cn, cf, md, dataclasses.replace(p, feature_knn=p.retry_feature_knn),
                               rng, ctx)
        quality["ransac_time_s"] += time.perf_counter() - t3
        quality["ransac_iterations"] += info2["ransac_iterations"]
        quality["ransac_retry"] = 1
        if hyps2:
            second = explore(refine(hyps2, start))
            if second[7] > res[7]:
                res = second
    T, iters, fit, rmse, cov, rank, cov_f, _ = res
    quality["coverage_fine"] = cov_f
    quality["coverage"] = cov
    quality["icp_iterations"] = int(iters)
    quality["icp_time_s"] = time.perf_counter() - t2
    quality["hypothesis_rank"] = int(rank)
    quality["fitness"] = fit
    quality["inlier_rmse_m"] = rmse
    quality["time_s"] = time.perf_counter() - t0
    if fit < p.min_fitness:
        return PoseEstimate(None, False, "low_fitness", quality, {"mode": mode})
    if len(model.symmetries_discrete):
        T = canonical_pose(T, model.symmetries_discrete)
    return PoseEstimate(T, True, None, quality, {"mode": mode})
