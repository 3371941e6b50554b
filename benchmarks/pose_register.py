"""Benchmark functions of the `register` pose method (issue 5), called by the bench-pose benchmark.

- `render_scenes(out, num_images, seed)`: rendered 640x480 bins of soap / tissue / calcium_tablet.
- `speed_benchmark(scenes, repeats)`: on the instance clouds (visible fraction >= 0.5, sensor-like
  noisy depth) of those scenes, Open3D's `registration_ransac_based_on_feature_matching`
  (RANSACConvergenceCriteria(1_000_000, 0.9999)) against ours (`register_points`), both given the
  same points, the same down-sampled clouds and FPFH features and followed by the same ICP;
  success = rotation error <= 5 deg and translation error <= 5 mm, minimised over the object's
  symmetries. Reports success rates, median / mean times and time ratios. Also timed on the same
  instances: register initialised from PnP on the ground-truth keypoints (estimate-pose's
  `register_init=pnp`, end to end: PnP + ICP, the global search where PnP cannot run).
- `real_data(shared_real)`: LM-O scene 2 image 3 (real Kinect depth, GT poses) and the RealSense
  pipes scan (no GT: fitness / inlier RMSE).

Usage: .venv/bin/python benchmarks/pose_register.py [--images N] [--repeats R] [--real]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from binpick_cli.formats import dataset as ds_format  # noqa: E402
from binpick_cli.formats import object_model  # noqa: E402
from binpick_cli.formats.object_model import ObjectClass, ObjectModel  # noqa: E402
from binpick_cli.geometry.camera import depth_to_points, project_T  # noqa: E402
from binpick_cli.geometry.symmetry import symmetry_group  # noqa: E402
from binpick_cli.pose import register as reg  # noqa: E402
from binpick_cli.pose.observation import Observation, View  # noqa: E402
from binpick_cli.stages import estimate_pose  # noqa: E402

OBJECTS = ("soap", "tissue", "calcium_tablet")


# ------------------------------------------------------------------------------------------
# errors


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray, symmetries: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error m), minimised over the symmetry group: the member
    T_gt @ S with the smallest rotation error (its translation error reported with it)."""
    best = (math.inf, math.inf)
    for S in symmetry_group(np.asarray(symmetries).reshape(-1, 4, 4)):
        G = T_gt @ S
        c = (np.trace(T_est[:3, :3].T @ G[:3, :3]) - 1) / 2
        r = math.degrees(math.acos(min(1.0, max(-1.0, c))))
        t = float(np.linalg.norm(T_est[:3, 3] - G[:3, 3]))
        if (r, t) < best:
            best = (r, t)
    return best


def success(T_est: np.ndarray | None, T_gt: np.ndarray, symmetries: np.ndarray,
            max_deg: float = 5.0, max_m: float = 0.005) -> bool:
    if T_est is None:
        return False
    r, t = pose_errors(T_est, T_gt, symmetries)
    return r <= max_deg and t <= max_m


# ------------------------------------------------------------------------------------------
# rendered scenes


def render_scenes(out: Path, num_images: int, seed: int = 0) -> Path:
    from binpick_cli.stages import render_dataset

    params = render_dataset.Params(objects=OBJECTS, num_images=num_images, image_width_px=640, image_height_px=480,
                                   workers=1, preview_images=0, min_objects=4, max_objects=10)
    render_dataset.run(out, params, seed=seed)
    return out


@dataclasses.dataclass
class Instance:
    object_name: str
    points_cam: np.ndarray
    T_gt: np.ndarray
    frame: str
    row: int
    K: np.ndarray
    depth_m: np.ndarray
    mask: np.ndarray


def load_instances(dataset: Path, min_visib: float = 0.5, clean: bool = False) -> tuple[list[Instance], dict]:
    models = {n: object_model.load(dataset / "objects" / n) for n in OBJECTS if (dataset / "objects" / n).is_dir()}
    out = []
    for f in sorted((dataset / "frames").glob("*.npz")):
        fr = ds_format.load_frame(f)
        depth = fr.depth_clean_m if clean else fr.depth_m
        for row in range(len(fr.object_names)):
            if fr.visib_fract[row] < min_visib or str(fr.object_names[row]) not in models:
                continue
            mask = fr.inst_mask == row + 1
            pts, _ = depth_to_points(fr.K, depth, mask)
            out.append(Instance(str(fr.object_names[row]), pts, fr.T_cam_from_obj[row], f.name, row, fr.K, depth, mask))
    return out, models


def gt_keypoints(inst: Instance, model: ObjectModel) -> np.ndarray:
    """(K,3) OpenCV-pixel keypoints of class 0 at the GT pose (what render-dataset stores), weight 1
    inside the image and 0 outside (render-dataset's v = 0)."""
    uv, _ = project_T(inst.K, inst.T_gt, model.classes[0].keypoints_obj)
    h, w = inst.depth_m.shape
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    return np.c_[uv, inside.astype(np.float64)]


# ------------------------------------------------------------------------------------------
# baseline: Open3D RANSAC on the same clouds and features


def _prepared(inst: Instance, model: ObjectModel, p: reg.RegisterParams) -> dict:
    """The clouds and features `register_points` builds, for the baseline (same steps, same code)."""
    md = reg.model_data(model, p)
    v = md.voxel_m
    fine, _ = reg.voxel_down(inst.points_cam, v * p.icp_voxel_factor, mode="first")
    fine = fine[reg.remove_statistical_outliers(fine, p.outlier_nb_neighbors, p.outlier_std_ratio)]
    fine_n = reg.estimate_normals(fine, v * p.normal_radius_factor, p.normal_max_nn, towards=np.zeros(3))
    coarse, _ = reg.voxel_down(fine, v)
    cn = reg.estimate_normals(coarse, v * p.normal_radius_factor, p.normal_max_nn, towards=np.zeros(3))
    cf = reg.fpfh(coarse, cn, v * p.fpfh_radius_factor, p.fpfh_max_nn)
    return dict(md=md, coarse=coarse, cn=cn, cf=cf, fine=fine, fine_n=fine_n)


def baseline_o3d(inst: Instance, model: ObjectModel, p: reg.RegisterParams, max_iterations: int = 1_000_000,
                 confidence: float = 0.9999) -> tuple[np.ndarray, float]:
    """Open3D global registration (model -> scene) + our ICP; (T_cam_from_obj, seconds)."""
    import open3d as o3d

    R = o3d.pipelines.registration
    t0 = time.perf_counter()
    q = _prepared(inst, model, p)
    md = q["md"]
    v = md.voxel_m

    def feature(f: np.ndarray):
        F = R.Feature()
        F.data = np.ascontiguousarray(f.T)
        return F

    # source = the scene cloud, target = the model cloud (Open3D's fitness is the share of the
    # source explained, so its confidence-based termination can act); T_obj_from_cam inverted
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # "too few correspondences
        res = R.registration_ransac_based_on_feature_matching(  # after mutual filter" is a fallback, not news
            reg._o3d_cloud(q["coarse"], q["cn"]), reg._o3d_cloud(md.points, md.normals), feature(q["cf"]),
            feature(md.features), True, v * p.ransac_distance_factor, R.TransformationEstimationPointToPoint(False), 3,
            [R.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             R.CorrespondenceCheckerBasedOnDistance(v * p.ransac_distance_factor)],
            R.RANSACConvergenceCriteria(max_iterations, confidence))
    T0 = np.linalg.inv(np.asarray(res.transformation))
    T, _ = reg.icp_point_to_plane(md, q["fine"], q["fine_n"], T0, p, exact=False)
    T, _ = reg.icp_point_to_plane(md, q["fine"], q["fine_n"], T, p, exact=True,
                                  start_factor=p.icp_final_correspondence_factor * 1.5)
    return T, time.perf_counter() - t0


def speed_benchmark(scenes: Path | int | None = None, repeats: int = 3, num_images: int = 12, seed: int = 0,
                    params: reg.RegisterParams | None = None, baseline: bool = True) -> dict:
    """Success rates and timings of ours against Open3D's RANSAC (see the module docstring).

    `scenes`: a rendered dataset folder, or a number of frames to render into a temporary folder
    (None: `num_images`).
    Each method's time per instance is the best of `repeats` runs (the machine is shared); ours is
    run with seed 0. Returns a JSON-ready dict."""
    p = params or reg.RegisterParams()
    stage_params = estimate_pose.Params(register_init="pnp", **{f"register_{f.name}": getattr(p, f.name)
                                                               for f in dataclasses.fields(p)})
    tmp = None
    if isinstance(scenes, int):
        num_images, scenes = scenes, None
    if scenes is None:
        tmp = tempfile.TemporaryDirectory()
        scenes = render_scenes(Path(tmp.name) / "ds", num_images, seed)
    t_start = time.perf_counter()
    insts, models = load_instances(Path(scenes))
    for m in models.values():  # warm the model cache for both methods alike
        reg.model_data(m, p)
    rows = []
    for inst in insts:
        m = models[inst.object_name]
        ours_t, base_t = math.inf, math.inf
        ours_T = base_T = None
        for _ in range(repeats):
            t0 = time.perf_counter()
            est = reg.register(View(inst.K, np.zeros(5), inst.depth_m), Observation(m.name, 0, inst.mask, np.zeros((0, 3))),
                               m, p, seed=0)
            ours_t = min(ours_t, time.perf_counter() - t0)
            ours_T = est.T_cam_from_obj
            if baseline:
                base_T, bt = baseline_o3d(inst, m, p)
                base_t = min(base_t, bt)
        r_err, t_err = pose_errors(ours_T, inst.T_gt, m.symmetries_discrete) if ours_T is not None else (math.inf, math.inf)
        row = {"frame": inst.frame, "row": inst.row, "object": inst.object_name, "num_points": len(inst.points_cam),
               "ours_ok": bool(est.ok), "ours_success": success(ours_T, inst.T_gt, m.symmetries_discrete),
               "ours_rot_err_deg": r_err, "ours_trans_err_m": t_err, "ours_time_s": ours_t,
               "ours_fitness": est.quality.get("fitness"), "ours_ransac_iterations": est.quality.get("ransac_iterations"),
               "ours_failure": est.failure, "ours_ransac_fitness": est.quality.get("ransac_fitness")}
        if baseline:
            row.update(base_success=success(base_T, inst.T_gt, m.symmetries_discrete), base_time_s=base_t)
        # keypoint initialisation, as estimate-pose runs it with register_init=pnp: PnP on the
        # ground-truth keypoints that fall inside the image, ICP from its pose (the global search
        # where PnP cannot run), timed end to end
        view = View(inst.K, np.zeros(5), inst.depth_m)
        obs = Observation(m.name, 0, inst.mask, gt_keypoints(inst, m))
        init_t = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            est_i = estimate_pose.solve("register", view, obs, m, stage_params, seed=0)
            init_t = min(init_t, time.perf_counter() - t0)
        row.update(init_success=success(est_i.T_cam_from_obj, inst.T_gt, m.symmetries_discrete), init_time_s=init_t,
                   init_fell_back=est_i.extra.get("init_failure") is not None)
        rows.append(row)
    out: dict = {"instances": len(rows), "repeats": repeats, "params": dataclasses.asdict(p)}
    ot = [r["ours_time_s"] for r in rows]
    out["ours"] = {"success_rate": float(np.mean([r["ours_success"] for r in rows])) if rows else None,
                   "ok_rate": float(np.mean([r["ours_ok"] for r in rows])) if rows else None,
                   "median_time_s": statistics.median(ot) if ot else None,
                   "mean_time_s": statistics.fmean(ot) if ot else None}
    by_obj = {}
    for name in sorted({r["object"] for r in rows}):
        rs = [r for r in rows if r["object"] == name]
        by_obj[name] = {"instances": len(rs), "ours_success_rate": float(np.mean([r["ours_success"] for r in rs]))}
        if baseline:
            by_obj[name]["base_success_rate"] = float(np.mean([r["base_success"] for r in rs]))
    it = [r["init_time_s"] for r in rows]
    out["ours_initialised"] = {
        "success_rate": float(np.mean([r["init_success"] for r in rows])) if rows else None,
        "fell_back_to_global": int(sum(r["init_fell_back"] for r in rows)),
        "median_time_s": statistics.median(it) if it else None, "mean_time_s": statistics.fmean(it) if it else None,
        "how": "estimate-pose register with register_init=pnp: PnP on the ground-truth keypoints inside the image, "
               "ICP from its pose; the global search where fewer than 4 keypoints are in the image"}
    for name, d in by_obj.items():
        d["init_success_rate"] = float(np.mean([r["init_success"] for r in rows if r["object"] == name]))
    out["per_object"] = by_obj
    if baseline and rows:
        bt = [r["base_time_s"] for r in rows]
        out["baseline_o3d"] = {"success_rate": float(np.mean([r["base_success"] for r in rows])),
                               "median_time_s": statistics.median(bt), "mean_time_s": statistics.fmean(bt),
                               "criteria": "RANSACConvergenceCriteria(1000000, 0.9999), scene -> model, mutual filter, "
                                           "edge-length 0.9 + distance checkers, then the same ICP"}
        out["time_ratio_median"] = statistics.median(ot) / statistics.median(bt)
        out["time_ratio"] = out["time_ratio_median"]
        out["time_ratio_mean"] = statistics.fmean(ot) / statistics.fmean(bt)
        out["time_ratio_initialised"] = statistics.median(it) / statistics.median(bt)
        out["time_ratio_initialised_mean"] = statistics.fmean(it) / statistics.fmean(bt)
    out["failures"] = [r for r in rows if not r["ours_success"]]
    out["benchmark_wall_s"] = time.perf_counter() - t_start
    if tmp is not None:
        tmp.cleanup()
    return out


# ------------------------------------------------------------------------------------------
# real data


def mesh_model(name: str, ply: Path, unit_scale_m: float, symmetries: np.ndarray | None = None) -> ObjectModel:
    """An in-memory ObjectModel of a mesh file (lengths converted to metres)."""
    verts, faces = object_model.read_mesh(ply, unit_scale_m, ply)
    syms = np.zeros((0, 4, 4)) if symmetries is None else np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    return ObjectModel(name=name, folder=ply.parent, unit="m", mesh_file=ply, collision_file=None, texture_file=None,
                       color_rgb=(0.7, 0.7, 0.7), mass_kg=0.1, friction=0.5,
                       classes=(ObjectClass(name, None, (), np.zeros((0, 3)), ()),),
                       symmetries_discrete=syms, symmetries_continuous=(), vertices_m=verts, faces=faces)


def render_depth(K: np.ndarray, shape: tuple[int, int], model: ObjectModel, T_cam_from_obj: np.ndarray) -> np.ndarray:
    """Rendered z-depth (H,W) m of a mesh at a pose (Open3D ray casting, 0 = background)."""
    import open3d as o3d

    H, W = shape
    scene = o3d.t.geometry.RaycastingScene()
    tm = o3d.t.geometry.TriangleMesh()
    v = model.vertices_m @ T_cam_from_obj[:3, :3].T + T_cam_from_obj[:3, 3]
    tm.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    tm.triangle.indices = o3d.core.Tensor(model.faces.astype(np.int32))
    scene.add_triangles(tm)
    u, w = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (w - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=np.float64)], -1)
    rays = np.concatenate([np.zeros((H, W, 3)), d], -1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)   # direction has z = 1: t = z


def lmo_masks(K: np.ndarray, depth_m: np.ndarray, models: dict[int, ObjectModel], gts: list[dict],
              tol_m: float = 0.02) -> list[np.ndarray]:
    """Visible-part masks: each GT object rendered at its GT pose, z-buffered against the other
    objects (a pixel belongs to the nearest rendered object), and kept where the measured depth
    agrees with the rendered one within tol_m (BOP's mask_visib rule, which also drops the pixels
    where the sensor sees an unmodelled occluder)."""
    renders = [render_depth(K, depth_m.shape, models[g["obj_id"]], g["T"]) for g in gts]
    stack = np.stack([np.where(r > 0, r, np.inf) for r in renders])
    nearest = np.argmin(stack, axis=0)
    masks = []
    for i, r in enumerate(renders):
        m = (r > 0) & (nearest == i) & (depth_m > 0) & (np.abs(depth_m - r) <= tol_m)
        masks.append(m)
    return masks


def _bop_mssd_mspd(T_est, T_gt, model: ObjectModel, K, syms) -> tuple[float, float]:
    """BOP MSSD (m) and MSPD (px) over the mesh vertices, minimised over symmetries."""
    v = model.vertices_m
    best_s, best_p = math.inf, math.inf
    pe = v @ T_est[:3, :3].T + T_est[:3, 3]
    uv_e, _ = project_T(K, T_est, v)
    for S in symmetry_group(syms):
        G = T_gt @ S
        pg = v @ G[:3, :3].T + G[:3, 3]
        best_s = min(best_s, float(np.max(np.linalg.norm(pe - pg, axis=1))))
        uv_g, _ = project_T(K, G, v)
        best_p = min(best_p, float(np.max(np.linalg.norm(uv_e - uv_g, axis=1))))
    return best_s, best_p


def lmo(shared_real: Path, p: reg.RegisterParams | None = None, seed: int = 0) -> dict:
    """Register every GT object of LM-O scene 2 image 3 on the real Kinect depth."""
    import cv2

    root = Path(shared_real) / "lmo-bop-scene2"
    scene = root / "test" / "000002"
    cam = json.loads((scene / "scene_camera.json").read_text())["3"]
    K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
    depth = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) \
        * float(cam.get("depth_scale", 1.0)) * 1e-3
    info = json.loads((root / "models" / "models_info.json").read_text())
    gts = []
    for g in json.loads((scene / "scene_gt.json").read_text())["3"]:
        T = np.eye(4)
        U, _, Vt = np.linalg.svd(np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3))
        T[:3, :3] = U @ Vt     # the stored GT rotation is rounded: nearest rotation matrix
        T[:3, 3] = np.asarray(g["cam_t_m2c"], dtype=np.float64) * 1e-3
        gts.append({"obj_id": int(g["obj_id"]), "T": T})
    models = {}
    for g in gts:
        oid = g["obj_id"]
        syms = np.asarray(info[str(oid)].get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 4, 4).copy()
        syms[:, :3, 3] *= 1e-3
        models[oid] = mesh_model(f"obj_{oid:06d}", root / "models" / f"obj_{oid:06d}.ply", 1e-3, syms)
    masks = lmo_masks(K, depth, models, gts)
    p = p or reg.RegisterParams()
    view = View(K=K, dist=np.zeros(5), depth_m=depth)
    out = {}
    for g, mask in zip(gts, masks):
        m = models[g["obj_id"]]
        est = reg.register(view, Observation(m.name, 0, mask, np.zeros((0, 3))), m, p, seed=seed)
        row = {"mask_px": int(mask.sum()), "ok": est.ok, "failure": est.failure,
               "fitness": est.quality.get("fitness"), "inlier_rmse_m": est.quality.get("inlier_rmse_m"),
               "time_s": est.quality.get("time_s"), "diameter_m": reg.model_diameter(m)}
        # initialised mode from a perturbed GT (5 deg, 1 cm), as a keypoint / PnP start would be
        Rp = cv2.Rodrigues(np.radians([3.0, -3.0, 2.0]))[0]
        T_init = g["T"].copy()
        T_init[:3, :3] = Rp @ T_init[:3, :3]
        T_init[:3, 3] += [0.006, -0.005, 0.006]
        est_i = reg.register(view, Observation(m.name, 0, mask, np.zeros((0, 3))), m, p, T_init=T_init)
        for tag, e in (("global", est), ("initialised", est_i)):
            # errors of the raw pose, even when fitness is below min_fitness
            T = e.T_cam_from_obj
            if T is None:
                row[f"{tag}_success_5deg_5mm"] = False
                continue
            r, t = pose_errors(T, g["T"], m.symmetries_discrete)
            mssd, mspd = _bop_mssd_mspd(T, g["T"], m, K, m.symmetries_discrete)
            d = reg.model_diameter(m)
            row.update({f"{tag}_rot_err_deg": r, f"{tag}_trans_err_m": t,
                        f"{tag}_success_5deg_5mm": r <= 5 and t <= 0.005,
                        f"{tag}_mssd_m": mssd, f"{tag}_mspd_px": mspd,
                        f"{tag}_bop_mssd_ok_0.1d": mssd <= 0.1 * d, f"{tag}_bop_mspd_ok_20px": mspd <= 20})
        out[m.name] = row
    return out


def pipes(shared_real: Path, p: reg.RegisterParams | None = None, seed: int = 0, max_clusters: int = 6) -> dict:
    """Register each pipe CAD model into the RealSense scan's clusters (no GT: fitness / RMSE)."""
    import open3d as o3d

    root = Path(shared_real) / "pipes-bin-realsense"
    pc = o3d.io.read_point_cloud(str(root / "scenes" / "90_real_10_pre.ply"))
    pts = np.asarray(pc.points, dtype=np.float64) * np.array([1.0, -1.0, -1.0])  # OpenGL -> OpenCV camera
    # drop the bin floor (the dominant plane) and split the rest into clusters
    rest = _remove_dominant_plane(pts, 0.004)
    labels = np.asarray(reg._o3d_cloud(rest).cluster_dbscan(eps=0.006, min_points=20))
    sizes = [(int((labels == k).sum()), k) for k in range(labels.max() + 1)] if labels.size else []
    sizes.sort(key=lambda e: (-e[0], e[1]))
    p = p or reg.RegisterParams()
    models = {f.stem: mesh_model(f.stem, f, 1e-3) for f in sorted((root / "cad_models").glob("*.ply"))}
    out = {"scene_points": int(len(pts)), "points_off_plane": int(len(rest)), "clusters": []}
    for size, k in sizes[:max_clusters]:
        cl = rest[labels == k]
        row = {"points": size, "extent_m": (cl.max(0) - cl.min(0)).tolist(), "models": {}}
        for name, m in models.items():
            est = reg.register_points(cl, m, p, seed=seed)
            row["models"][name] = {"ok": est.ok, "failure": est.failure, "fitness": est.quality.get("fitness"),
                                   "inlier_rmse_m": est.quality.get("inlier_rmse_m"), "time_s": est.quality.get("time_s"),
                                   "diameter_m": reg.model_diameter(m)}
        out["clusters"].append(row)
    return out


def _remove_dominant_plane(pts: np.ndarray, tol_m: float, iterations: int = 500, seed: int = 0) -> np.ndarray:
    """Points off the dominant plane (seeded numpy RANSAC, so the result is reproducible)."""
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        cnt = int((np.abs((pts - a) @ n) < tol_m).sum())
        if cnt > best_n:
            best, best_n = (n, a), cnt
    n, a = best
    return pts[np.abs((pts - a) @ n) >= tol_m]


def real_data(shared_real: Path, p: reg.RegisterParams | None = None) -> dict:
    return {"lmo_scene2_im3": lmo(shared_real, p), "pipes_bin_realsense": pipes(shared_real, p)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenes", type=Path, default=None)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    if a.real:
        res = real_data(HERE.parent.parent / "shared" / "data" / "real")
    else:
        res = speed_benchmark(a.scenes, a.repeats, a.images, baseline=not a.no_baseline)
    text = json.dumps(res, indent=1, default=float)
    if a.out:
        a.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
