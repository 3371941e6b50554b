"""`register` pose method (FPFH + seeded RANSAC + point-to-plane ICP) and geometry.symmetry.canonical_pose."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.formats import dataset as ds_format
from binpick_cli.formats import object_model
from binpick_cli.geometry.rotations import matrix_from_axis_angle, random_rotation
from binpick_cli.geometry.symmetry import canonical_pose, symmetry_group
from binpick_cli.pose import register as reg
from binpick_cli.pose.observation import Observation, View, instance_points


def pose_errors(T_est, T_gt, symmetries) -> tuple[float, float]:
    """(deg, m), minimised over the symmetry group (rotation first)."""
    best = (math.inf, math.inf)
    for S in symmetry_group(np.asarray(symmetries).reshape(-1, 4, 4)):
        G = T_gt @ S
        c = (np.trace(T_est[:3, :3].T @ G[:3, :3]) - 1) / 2
        best = min(best, (math.degrees(math.acos(np.clip(c, -1, 1))), float(np.linalg.norm(T_est[:3, 3] - G[:3, 3]))))
    return best


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Two 320x240 rendered bins of soap and tissue boxes (seed 3), camera tilted 35-50 deg so that
    some boxes show three faces."""
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("reg") / "ds"
    render_dataset.run(out, render_dataset.Params(objects=("soap", "tissue"), num_images=2, min_objects=3, max_objects=5,
                                                  image_width_px=320, image_height_px=240, workers=1, preview_images=0,
                                                  camera_tilt_deg=(35.0, 50.0)),
                       seed=3)
    frames = [ds_format.load_frame(f) for f in sorted((out / "frames").glob("*.npz"))]
    models = {n: object_model.load(out / "objects" / n) for n in ("soap", "tissue")}
    return frames, models


def _faces_seen(fr, row, model) -> int:
    """How many box faces show at least 150 clean-depth points (3 = the pose is fully held)."""
    from binpick_cli.geometry.camera import depth_to_points

    pts, _ = depth_to_points(fr.K, fr.depth_clean_m, fr.inst_mask == row + 1)
    T = fr.T_cam_from_obj[row]
    p_obj = (pts - T[:3, 3]) @ T[:3, :3]
    half = model.extent_m / 2
    on = np.abs(np.abs(p_obj) - half) < 1e-4      # (N,3): on the face x = +-hx etc.
    return sum(int((on[:, a] & (np.sign(p_obj[:, a]) == s)).sum() >= 150) for a in range(3) for s in (-1, 1))


@pytest.fixture(scope="module")
def clean_case(rendered):
    """(View on the noise-free depth, Observation, model, T_gt) of a well-visible instance whose
    view shows three faces of its box."""
    frames, models = rendered
    best = None
    for fr in frames:
        for row in range(len(fr.object_names)):
            m = models[str(fr.object_names[row])]
            if fr.visib_fract[row] < 0.8:
                continue
            faces = _faces_seen(fr, row, m)
            if faces >= 3 and (best is None or fr.px_count_visib[row] > best[0]):
                best = (fr.px_count_visib[row], fr, row, m)
    assert best is not None, "no instance with three visible faces in the test render"
    _, fr, row, m = best
    view = View(fr.K, np.zeros(5), fr.depth_clean_m)
    obs = Observation(m.name, 0, fr.inst_mask == row + 1, np.zeros((0, 3)))
    return view, obs, m, fr.T_cam_from_obj[row]


def test_exact_recovery_global(clean_case):
    view, obs, m, T_gt = clean_case
    est = reg.register(view, obs, m, reg.RegisterParams(), seed=0)
    assert est.ok, (est.failure, est.quality)
    deg, dist = pose_errors(est.T_cam_from_obj, T_gt, m.symmetries_discrete)
    assert deg <= 0.05 and dist <= 1e-4, (deg, dist)
    assert est.quality["fitness"] > 0.99 and est.quality["inlier_rmse_m"] < 1e-5
    assert est.quality["ransac_iterations"] > 0 and est.extra["mode"] == "global"
    # a symmetric part's pose is reported as the canonical member of its class
    np.testing.assert_allclose(est.T_cam_from_obj, canonical_pose(est.T_cam_from_obj, m.symmetries_discrete), atol=1e-12)


def test_exact_recovery_initialised(clean_case):
    view, obs, m, T_gt = clean_case
    T_init = T_gt.copy()
    T_init[:3, :3] = matrix_from_axis_angle([1.0, -2.0, 0.5], math.radians(4.0)) @ T_gt[:3, :3]
    T_init[:3, 3] += [0.004, -0.003, 0.005]
    est = reg.register(view, obs, m, reg.RegisterParams(), T_init=T_init)
    assert est.ok and est.extra["mode"] == "initialised" and est.quality["ransac_iterations"] == 0
    deg, dist = pose_errors(est.T_cam_from_obj, T_gt, m.symmetries_discrete)
    assert deg <= 0.05 and dist <= 1e-4, (deg, dist)


def test_deterministic_same_seed(rendered):
    frames, models = rendered
    fr = frames[0]
    row = int(np.argmax(fr.visib_fract))
    m = models[str(fr.object_names[row])]
    view = View(fr.K, np.zeros(5), fr.depth_m)          # sensor-like noisy depth
    obs = Observation(m.name, 0, fr.inst_mask == row + 1, np.zeros((0, 3)))
    a = reg.register(view, obs, m, reg.RegisterParams(), seed=7)
    reg._model_cache.clear()                            # also from a cold model cache
    b = reg.register(view, obs, m, reg.RegisterParams(), seed=7)
    assert a.ok and b.ok
    assert np.array_equal(a.T_cam_from_obj, b.T_cam_from_obj)
    assert a.quality["ransac_iterations"] == b.quality["ransac_iterations"]


def test_failures_are_reported_not_invented(rendered):
    frames, models = rendered
    fr = frames[0]
    m = models["soap"]
    view = View(fr.K, np.zeros(5), fr.depth_m)
    empty = Observation("soap", 0, np.zeros(fr.depth_m.shape, bool), np.zeros((0, 3)))
    est = reg.register(view, empty, m, reg.RegisterParams())
    assert not est.ok and est.failure == "too_few_points" and est.T_cam_from_obj is None
    tiny = np.zeros(fr.depth_m.shape, bool)
    tiny[100:103, 100:103] = True
    est = reg.register(view, Observation("soap", 0, tiny, np.zeros((0, 3))), m, reg.RegisterParams())
    assert not est.ok and est.failure == "too_few_points"
    # points of a plane that cannot hold the box: a pose that explains too little is withheld
    g = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 80), np.linspace(-0.2, 0.2, 80)), -1).reshape(-1, 2)
    sphere = np.c_[g, 0.6 + 0.5 * np.sin(g[:, 0] * 40) * 0.02]
    est = reg.register_points(sphere, m, reg.RegisterParams(min_fitness=0.9))
    assert not est.ok and est.T_cam_from_obj is None and est.failure in ("low_fitness", "no_hypothesis")
    with pytest.raises(ValueError):
        reg.RegisterParams(voxel_size_m=0.0)


def test_explore_rotations_modulo_symmetries():
    # the 24 axis rotations of the obj frame, one per symmetry class, then the six small turns
    assert len(reg._explore_rotations(np.zeros((0, 4, 4)))) == 24
    assert len(reg._explore_rotations(np.zeros((0, 4, 4)), 5.0)) == 30
    tissue = object_model.load("tissue")                 # box: 3 half turns (group of 4)
    assert len(reg._explore_rotations(tissue.symmetries_discrete)) == 6
    rot = reg._explore_rotations(object_model.load("calcium_tablet").symmetries_discrete, 5.0)
    assert len(rot) == 3 + 6
    np.testing.assert_array_equal(rot[0], np.eye(3))
    np.testing.assert_allclose(np.einsum("bji,bjk->bik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)


def test_explore_finds_turned_and_shifted_box(clean_case):
    """From a pose turned by 90 deg about a box axis and slid along it (what FPFH + RANSAC proposes
    on flat faces), the neighbourhood search proposes the right pose again."""
    from scipy.spatial import cKDTree

    view, obs, m, T_gt = clean_case
    p = reg.RegisterParams()
    md = reg.model_data(m, p)
    pts = instance_points(view, obs.mask)[0]
    coarse, _ = reg.voxel_down(pts, md.voxel_m)
    ctx = reg._DepthContext(view.K, view.depth_m, obs.mask)
    turn = np.eye(4)
    turn[:3, :3] = matrix_from_axis_angle([0.0, 0.0, 1.0], math.pi / 2)
    T_bad = T_gt @ turn
    T_bad[:3, 3] += T_gt[:3, :3] @ np.array([0.008, 0.0, 0.0])
    assert pose_errors(T_bad, T_gt, m.symmetries_discrete)[0] > 45
    cands = reg._explore(md, T_bad, coarse, cKDTree(coarse), p, ctx,
                         reg._explore_rotations(m.symmetries_discrete, p.explore_small_turn_deg))
    assert 1 <= len(cands) <= p.explore_refine_top
    best = min(pose_errors(C, T_gt, m.symmetries_discrete) for C in cands)
    assert best[0] <= 1.0 and best[1] <= 2 * md.voxel_m, best


def test_canonical_pose_same_for_every_member():
    m = object_model.load("calcium_tablet")          # 8-member dihedral group
    rng = np.random.default_rng(0)
    group = symmetry_group(m.symmetries_discrete)
    assert len(group) == 8
    for _ in range(20):
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = rng.normal(size=3)
        c = canonical_pose(T, m.symmetries_discrete)
        assert any(np.allclose(c, T @ S, atol=1e-12) for S in group)
        for S in group:
            np.testing.assert_allclose(canonical_pose(T @ S, m.symmetries_discrete), c, atol=1e-9)
        # the rule: the member with the largest trace (object axes closest to the camera's)
        assert np.trace(c[:3, :3]) >= max(np.trace((T @ S)[:3, :3]) for S in group) - 1e-12


def test_canonical_pose_closes_generators_and_passes_asymmetric():
    Rz90 = np.eye(4)
    Rz90[:3, :3] = matrix_from_axis_angle([0, 0, 1], math.pi / 2)
    assert len(symmetry_group(Rz90[None])) == 4            # generator -> C4
    T = np.eye(4)
    T[:3, :3] = matrix_from_axis_angle([0.3, 1.0, 0.2], 2.0)
    c = canonical_pose(T, Rz90[None])
    for k in range(4):
        np.testing.assert_allclose(canonical_pose(T @ np.linalg.matrix_power(Rz90, k), Rz90[None]), c, atol=1e-9)
    np.testing.assert_array_equal(canonical_pose(T, np.zeros((0, 4, 4))), T)


def _lmo_case(shared_real: Path, obj_id: int):
    import importlib.util
    import sys

    import cv2

    spec = importlib.util.spec_from_file_location("pose_register_bench",
                                                  Path(__file__).resolve().parents[1] / "benchmarks" / "pose_register.py")
    bench = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("pose_register_bench", bench)
    spec.loader.exec_module(bench)
    scene = shared_real / "lmo-bop-scene2" / "test" / "000002"
    cam = json.loads((scene / "scene_camera.json").read_text())["3"]
    K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
    depth = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * 1e-3
    gts, models = [], {}
    for g in json.loads((scene / "scene_gt.json").read_text())["3"]:
        T = np.eye(4)
        U, _, Vt = np.linalg.svd(np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3))
        T[:3, :3] = U @ Vt     # the stored GT rotation is rounded: nearest rotation matrix
        T[:3, 3] = np.asarray(g["cam_t_m2c"], dtype=np.float64) * 1e-3
        oid = int(g["obj_id"])
        models[oid] = bench.mesh_model(f"obj_{oid:06d}", shared_real / "lmo-bop-scene2" / "models" / f"obj_{oid:06d}.ply", 1e-3)
        gts.append({"obj_id": oid, "T": T})
    masks = bench.lmo_masks(K, depth, models, gts)
    i = [g["obj_id"] for g in gts].index(obj_id)
    return View(K, np.zeros(5), depth), Observation(f"obj_{obj_id:06d}", 0, masks[i], np.zeros((0, 3))), \
        models[obj_id], gts[i]["T"]


def test_real_lmo_depth(shared_real):
    """Real Kinect depth (LM-O scene 2, image 3), obj 5 (can; no symmetry), mask rendered from GT."""
    view, obs, m, T_gt = _lmo_case(shared_real, 5)
    est = reg.register(view, obs, m, reg.RegisterParams(), seed=0)
    assert est.ok, (est.failure, est.quality)
    deg, dist = pose_errors(est.T_cam_from_obj, T_gt, np.zeros((0, 4, 4)))
    assert deg <= 5.0 and dist <= 0.01, (deg, dist)
    assert est.quality["fitness"] >= 0.8
