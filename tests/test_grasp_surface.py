"""grasp/surface.py: surface normals, 6-DoF sampling on the visible surface (eq. 15), antipodal
contacts on a mesh, friction cones and the suction seal."""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.geometry import transforms
from binpick_cli.geometry.rotations import matrix_from_axis_angle, random_rotation
from binpick_cli.grasp import surface as s
from binpick_cli.pose.observation import View, instance_points, pixel_rays

K = np.array([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]])
H, W = 120, 160


def _plane_view(normal: np.ndarray, point: np.ndarray) -> View:
    """Depth of the plane n·X = n·point seen by K."""
    rows, cols = np.mgrid[0:H, 0:W]
    rays = pixel_rays(View(K, np.zeros(5), np.zeros((H, W), np.float32)), np.stack([cols.ravel(), rows.ravel()], 1))
    z = (normal @ point) / (rays @ normal)
    return View(K, np.zeros(5), z.reshape(H, W).astype(np.float32))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


# ---------------------------------------------------------------------------------------------
# normals of the visible surface

def test_point_normals_of_a_tilted_plane():
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    pts, _, _ = instance_points(_plane_view(n, np.array([0.0, 0.0, 0.5])), np.ones((H, W), bool))
    N = s.point_normals(pts, 0.01)
    assert N.shape == pts.shape
    assert np.all(_angle_deg(N, n) < 0.5)


def test_point_normals_face_the_camera_and_stay_on_their_side_of_a_step():
    n = np.array([0.0, 0.0, 1.0])  # given pointing away: the result points towards the camera
    depth = np.asarray(_plane_view(n, np.array([0, 0, 0.5])).depth_m).copy()
    depth[:, 80:] -= 0.02  # a 20 mm step between columns 79 and 80
    view = View(K, np.zeros(5), depth)
    # each side on its own (as rank-grasps fits an instance's own points): flat up to the step
    for cols in (slice(0, 80), slice(80, None)):
        mask = np.zeros((H, W), bool)
        mask[:, cols] = True
        pts, _, _ = instance_points(view, mask)
        assert np.allclose(s.point_normals(pts, 0.01), [0, 0, -1], atol=1e-6)
    assert s.point_normals(np.zeros((2, 3)), 0.01).shape == (2, 3)


def test_point_normals_at_equal_point_normals_whatever_the_cells():
    """The normals of chosen points through a grid of another cell size (a scene's label grid)."""
    from binpick_cli.grasp.scene import PointGrid

    rng = np.random.default_rng(4)
    pts = rng.normal(size=(600, 3)) * [0.03, 0.02, 0.004] + [0.0, 0.0, 0.5]
    every = s.point_normals(pts, 0.012, 40)
    idx = rng.choice(len(pts), 50, replace=False)
    for cell in (0.005, 0.02, 0.1):
        got = s.point_normals_at(PointGrid(pts, cell), idx, 0.012, 40)
        np.testing.assert_allclose(got, every[idx], atol=1e-9)
    with pytest.raises(ValueError, match="idx"):
        s.point_normals_at(PointGrid(pts), np.array([600]), 0.012)


def _grids_with_a_wall(rng):
    """Two flat patches facing the camera and a patch seen edge-on (no eligible point)."""
    from binpick_cli.grasp.scene import PointGrid

    flat = [np.column_stack([rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n), np.full(n, z)])
            for n, z in ((300, 0.5), (100, 0.52))]
    side = np.column_stack([np.full(200, 0.1), rng.uniform(-0.02, 0.02, 200), rng.uniform(0.5, 0.54, 200)])
    return [PointGrid(flat[0]), PointGrid(side), PointGrid(flat[1])]


def test_draw_surface_points_is_uniform_over_the_eligible_points_without_replacement():
    grids = _grids_with_a_wall(np.random.default_rng(0))
    p = s.SurfaceParams()
    hits = np.zeros(400)
    for seed in range(200):
        drawn = s.draw_surface_points(grids, 100, np.random.default_rng(seed), p)
        assert len(drawn[1][0]) == 0  # the edge-on patch: no normal faces the camera
        for (idx, nrm), grid in zip(drawn, grids):
            assert len(np.unique(idx)) == len(idx)
            np.testing.assert_allclose(nrm, s.point_normals(grid.points, p.normal_radius_m)[idx], atol=1e-9)
        assert len(drawn[0][0]) + len(drawn[2][0]) == 100
        hits[drawn[0][0]] += 1
        hits[300 + drawn[2][0]] += 1
    # each of the 400 eligible points drawn with probability 1/4: 50 of 200 times, binomial sd 6.1
    assert abs(hits.mean() - 50) < 1e-9 and hits.min() > 25 and hits.max() < 75
    # the first patch holds 3/4 of the eligible surface: its share of the draws (hypergeometric, the
    # mean of 200 has sd 0.0027)
    assert abs(hits[:300].sum() / hits.sum() - 0.75) < 0.01
    again = s.draw_surface_points(grids, 100, np.random.default_rng(5), p)
    for (a, _), (b, _) in zip(again, s.draw_surface_points(grids, 100, np.random.default_rng(5), p)):
        assert np.array_equal(a, b)


def test_draw_surface_points_repeats_points_once_all_are_drawn():
    grids = _grids_with_a_wall(np.random.default_rng(1))
    drawn = s.draw_surface_points(grids, 1000, np.random.default_rng(2), s.SurfaceParams())
    assert sum(len(i) for i, _ in drawn) == 1000
    assert len(np.unique(drawn[0][0])) == 300 and len(np.unique(drawn[2][0])) == 100
    assert all(len(i) == 0 for i, _ in s.draw_surface_points(grids, 0, np.random.default_rng(2), s.SurfaceParams()))
    assert all(len(i) == 0 for i, _ in s.draw_surface_points(grids[1:2], 50, np.random.default_rng(2), s.SurfaceParams()))


def _open3d_normals(pts: np.ndarray, radius_m: float, max_nn: int) -> np.ndarray:
    """The open3d call point_normals replaced (hybrid search, then turned to the camera)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    n = np.asarray(pcd.normals, dtype=np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[np.sum(n * pts, axis=1) > 0] *= -1
    return n


def test_point_normals_match_open3d():
    """Curved, noisy, sparse and dense clouds (more than max_nn in the radius, and isolated points
    with fewer than 3 neighbours) against open3d's estimate_normals, the oracle."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.04, 0.04, (1500, 2))
    z = 0.5 + 2.0 * xy[:, 0] ** 2 - 1.5 * xy[:, 0] * xy[:, 1] + rng.normal(0, 2e-4, len(xy))
    bumpy = np.c_[xy, z]
    dense = np.c_[rng.uniform(-0.01, 0.01, (400, 2)), 0.6 + rng.normal(0, 1e-4, 400)]
    lonely = np.array([[0.2, 0.2, 0.7], [0.3, -0.2, 0.8]])
    line = np.c_[np.linspace(-0.02, 0.02, 30), np.zeros(30), np.full(30, 0.55)]  # a double eigenvalue
    for pts, radius, max_nn in ((bumpy, 0.008, 80), (np.concatenate([dense, lonely]), 0.005, 30),
                                (bumpy[:300], 0.02, 500)):
        ours = s.point_normals(pts, radius, max_nn)
        assert np.allclose(np.linalg.norm(ours, axis=1), 1.0)
        assert np.all(_angle_deg(ours, _open3d_normals(pts, radius, max_nn)) < 1e-4)
    n_line = s.point_normals(line, 0.01)
    assert np.allclose(np.linalg.norm(n_line, axis=1), 1.0) and np.allclose(n_line[:, 0], 0.0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# sampling

def _cloud(rng: np.random.Generator, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    pts = np.c_[rng.uniform(-0.05, 0.05, (n, 2)), np.full(n, 0.5)]
    nrm = rng.normal(size=(n, 3)) * 0.2 + [0, 0, -1]
    return pts, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _rigid(T: np.ndarray) -> None:
    R = T[:, :3, :3]
    assert np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(T[:, 3], [0, 0, 0, 1])


def test_sample_grasps_without_noise_approach_along_minus_normal():
    pts, nrm = _cloud(np.random.default_rng(0))
    p = s.SurfaceParams(sigma_position_m=0.0, sigma_rotation_deg=0.0)
    for kind in ("parallel_jaw", "suction"):
        T, src = s.sample_grasps(pts, nrm, 50, np.random.default_rng(1), p, kind)
        assert T.shape == (50, 4, 4) and src.shape == (50,)
        _rigid(T)
        assert np.allclose(T[:, :3, 2], -nrm[src], atol=1e-12)
        assert np.allclose(T[:, :3, 3], pts[src])
        assert len(np.unique(src)) == 50  # N >= n: without replacement


def test_sample_grasps_noise_roll_and_determinism():
    pts, nrm = _cloud(np.random.default_rng(0))
    p = s.SurfaceParams(sigma_position_m=0.002, sigma_rotation_deg=5.0)
    T1, s1 = s.sample_grasps(pts, nrm, 300, np.random.default_rng(7), p)
    T2, s2 = s.sample_grasps(pts, nrm, 300, np.random.default_rng(7), p)
    T3, _ = s.sample_grasps(pts, nrm, 300, np.random.default_rng(8), p)
    assert np.array_equal(T1, T2) and np.array_equal(s1, s2)
    assert not np.allclose(T1, T3)
    _rigid(T1)
    assert len(np.unique(s1)) < 300  # N = 200 < n: with replacement
    tilt = _angle_deg(T1[:, :3, 2], -nrm[s1])
    assert 2.0 < np.median(tilt) < 10.0 and tilt.max() < 30.0  # Rayleigh with sigma 5°: median 5.9°
    off = np.linalg.norm(T1[:, :3, 3] - pts[s1], axis=1)
    assert 0.001 < np.median(off) < 0.005
    # the closing direction's roll about the approach covers [0, pi) (jaw symmetric under pi)
    p0 = s.SurfaceParams(sigma_position_m=0.0, sigma_rotation_deg=0.0)
    flat = np.tile([0.0, 0.0, -1.0], (len(pts), 1))
    T, _ = s.sample_grasps(pts, flat, 400, np.random.default_rng(2), p0)
    roll = np.arctan2(T[:, 1, 0], T[:, 0, 0])  # from the camera x (the reference x for this z)
    assert roll.min() >= -1e-12 and roll.max() < np.pi and np.ptp(roll) > 0.95 * np.pi


def _reference_sample_grasps(points_cam, normals_cam, n, rng, p, kind, closing_ref_cam=None):
    """The numpy sample_grasps the kernel replaced (the oracle): the same draws in the same order."""
    pts, nrm = np.asarray(points_cam, np.float64), np.asarray(normals_cam, np.float64)
    unit = s._normalized(nrm)
    sight = -np.sum(unit * s._normalized(pts), axis=1)
    eligible = np.flatnonzero((np.linalg.norm(nrm, axis=1) > 0.5) & (sight >= p.min_normal_z))
    idx = rng.choice(eligible, size=n, replace=len(eligible) < n)
    z0 = -unit[idx]

    def tangent(z):
        a = np.where(np.abs(z[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        x0 = s._normalized(a - np.sum(a * z, axis=1, keepdims=True) * z)
        return x0, transforms.cross(z, x0)

    t1, t2 = tangent(z0)
    d = rng.normal(0.0, np.deg2rad(p.sigma_rotation_deg), size=(n, 2))
    w = d[:, :1] * t1 + d[:, 1:] * t2
    ang = np.linalg.norm(w, axis=1, keepdims=True)
    z = s._normalized(z0 * np.cos(ang) + transforms.cross(s._normalized(w), z0) * np.sin(ang))
    roll = rng.uniform(0.0, np.pi if kind == "parallel_jaw" else 2 * np.pi, size=n)
    x0, y0 = tangent(z)
    if closing_ref_cam is not None:
        ref = closing_ref_cam[idx]
        roll = np.arctan2(np.sum(ref * y0, axis=1), np.sum(ref * x0, axis=1)) \
            + rng.normal(0.0, np.deg2rad(p.sigma_roll_deg), size=n)
    origin = pts[idx] + rng.normal(0.0, p.sigma_position_m, size=(n, 3))
    x = np.cos(roll)[:, None] * x0 + np.sin(roll)[:, None] * y0
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = np.stack([x, transforms.cross(z, x), z], axis=2)
    T[:, :3, 3] = origin
    return T, idx


@pytest.mark.parametrize("kind, with_ref", [("parallel_jaw", False), ("parallel_jaw", True), ("suction", False)])
def test_sample_grasps_equal_the_numpy_reference(kind, with_ref):
    """The compiled frames against the numpy code they replaced: the same samples and the same
    frames to round-off, for normals near the x axis too (the other helper axis of the tangent
    basis). Round-off, not bits: on some CPUs numba's compiled code and numpy differ in the last
    bit (4e-16 seen), as fused multiply-adds are used or not."""
    rng = np.random.default_rng(11)
    pts = rng.uniform([-0.1, -0.1, 0.6], [0.1, 0.1, 0.8], size=(300, 3))
    nrm = -pts / np.linalg.norm(pts, axis=1, keepdims=True) + rng.normal(scale=0.3, size=(300, 3))
    nrm[:40] = [[-0.95, 0.1, -0.3]] * 40
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ref = rng.normal(size=(300, 3)) if with_ref else None
    p = s.SurfaceParams(min_normal_z=0.1)
    T, src = s.sample_grasps(pts, nrm, 250, np.random.default_rng(5), p, kind, closing_ref_cam=ref)
    T_ref, src_ref = _reference_sample_grasps(pts, nrm, 250, np.random.default_rng(5), p, kind, ref)
    np.testing.assert_array_equal(src, src_ref)
    np.testing.assert_allclose(T, T_ref, rtol=0, atol=1e-12)


def test_sample_grasps_skips_grazing_and_missing_normals():
    pts = np.array([[0, 0, 0.5], [0.01, 0, 0.5], [0.02, 0, 0.5]])
    nrm = np.array([[0, 0, 0.0], [1.0, 0, -0.1], [0, 0, -1.0]])  # none, grazing, good
    T, src = s.sample_grasps(pts, nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12), 10,
                             np.random.default_rng(0), s.SurfaceParams())
    assert np.all(src == 2)
    T, src = s.sample_grasps(pts[:2], nrm[:2], 10, np.random.default_rng(0), s.SurfaceParams())
    assert T.shape == (0, 4, 4) and src.shape == (0,)
    with pytest.raises(ValueError, match="kind"):
        s.sample_grasps(pts, nrm, 1, np.random.default_rng(0), s.SurfaceParams(), "magnet")
    with pytest.raises(ValueError, match="sigma_rotation_deg"):
        s.SurfaceParams(sigma_rotation_deg=-1.0)


# ---------------------------------------------------------------------------------------------
# antipodal contacts

HALF = np.array([0.020, 0.030, 0.015])  # box 40 x 60 x 30 mm


def _box() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * HALF
    # outward, counter-clockwise faces (vertex index = 4·(x>0) + 2·(y>0) + (z>0))
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],   # -x, +x
                  [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],   # -y, +y
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # -z, +z
    return v, f


def _posed_box(rng: np.random.Generator) -> tuple[np.ndarray, s.ObjectScene]:
    v, f = _box()
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = [0.03, -0.02, 0.55]
    return T, s.object_scene(v @ T[:3, :3].T + T[:3, 3], f)


def _grasp(T_obj: np.ndarray, origin_obj) -> np.ndarray:
    """Grasp frame: closing x = box x, approach z = box -z, origin at origin_obj (box frame)."""
    R_local = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # columns x, y, z
    G = np.eye(4)
    G[:3, :3] = T_obj[:3, :3] @ R_local
    G[:3, 3] = T_obj[:3, :3] @ np.asarray(origin_obj, float) + T_obj[:3, 3]
    return G


def test_box_outward_faces():
    v, f = _box()
    c = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.sum(c * v[f].mean(axis=1), axis=1) > 0)


def test_posed_object_scene_finds_the_contacts_object_scene_finds():
    """The model's own scene, shared by its instances, with the rays mapped into the object frame:
    the same contacts as a scene of the posed mesh (both re-intersected in float64)."""
    from binpick_cli.formats import object_model

    model = object_model.load("usb_pack")
    rng = np.random.default_rng(9)
    for _ in range(5):
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.7)]
        grasps = np.array([_grasp(T, [rng.uniform(-0.04, 0.04), rng.uniform(-0.02, 0.02), 0.0]) for _ in range(20)])
        # across the pack's 60 mm side (its 100 mm do not fit the opening): closing x = object y
        grasps[:, :3, :3] = T[:3, :3] @ np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
        posed = s.posed_object_scene(model, T)
        assert posed.raycasting is s.posed_object_scene(model, np.eye(4)).raycasting  # built once per model
        ref = s.object_scene(model.vertices_m @ T[:3, :3].T + T[:3, 3], model.faces)
        np.testing.assert_array_equal(posed.vertices_cam, ref.vertices_cam)
        got = s.antipodal_contacts_many(posed, grasps, 0.085, (0.0, 0.002))
        want = s.antipodal_contacts_many(ref, grasps, 0.085, (0.0, 0.002))
        assert [g is None for g in got] == [w is None for w in want] and any(w is not None for w in want)
        for g, w in zip(got, want):
            if w is not None:
                np.testing.assert_allclose(g.contacts_cam, w.contacts_cam, atol=1e-12)
                np.testing.assert_allclose(g.normals_into, w.normals_into, atol=1e-12)
                assert g.width_m == pytest.approx(w.width_m, abs=1e-12)


def test_antipodal_contacts_through_the_box_centre():
    T_obj, scene = _posed_box(np.random.default_rng(4))
    res = s.antipodal_contacts(scene, _grasp(T_obj, [0, 0, 0]), 0.085)
    assert res is not None
    assert res.width_m == pytest.approx(0.040, abs=1e-12)
    x_obj = T_obj[:3, 0]
    assert np.allclose(res.normals_into, [x_obj, -x_obj], atol=1e-12)
    expect = np.array([[-HALF[0], 0, 0], [HALF[0], 0, 0]]) @ T_obj[:3, :3].T + T_obj[:3, 3]
    assert np.allclose(res.contacts_cam, expect, atol=1e-12)
    assert np.allclose(res.closing_axis_cam, x_obj)
    assert np.all(s.friction_cone_ok(res.normals_into, res.closing_axis_cam, 0.3))
    # off-centre line and a tilted roll: still the two x faces, wider path, same normals
    Rz = matrix_from_axis_angle([0, 0, 1], np.deg2rad(20))
    G = _grasp(T_obj, [0.0, 0.01, 0.005])
    G[:3, :3] = G[:3, :3] @ Rz
    res = s.antipodal_contacts(scene, G, 0.085)
    assert res.width_m == pytest.approx(0.040 / np.cos(np.deg2rad(20)), abs=1e-12)
    assert np.allclose(res.normals_into, [x_obj, -x_obj], atol=1e-12)
    assert not np.any(s.friction_cone_ok(res.normals_into, res.closing_axis_cam, 0.3))  # 20° > atan(0.3)
    assert np.all(s.friction_cone_ok(res.normals_into, res.closing_axis_cam, 0.4))


def test_antipodal_contacts_miss_too_wide_and_depths():
    T_obj, scene = _posed_box(np.random.default_rng(5))
    assert s.antipodal_contacts(scene, _grasp(T_obj, [0, 0.1, 0]), 0.085) is None  # beside the box
    assert s.antipodal_contacts(scene, _grasp(T_obj, [0, 0, HALF[2] + 0.005]), 0.085) is None  # above it
    assert s.antipodal_contacts(scene, _grasp(T_obj, [0, 0, 0]), 0.030) is None  # wider than the opening
    # 5 mm above the top face; the slices 10 and 20 mm further along the approach hold the box
    res = s.antipodal_contacts(scene, _grasp(T_obj, [0, 0, HALF[2] + 0.005]), 0.085, (0.0, 0.01, 0.02))
    assert res is not None and res.depth_m == pytest.approx(0.01)
    assert res.width_m == pytest.approx(0.040, abs=1e-12)


def test_antipodal_contacts_many_equal_one_call_each():
    """All grasps' rays in one cast: per grasp the result of its own call, misses included."""
    T_obj, scene = _posed_box(np.random.default_rng(6))
    rng = np.random.default_rng(7)
    Gs = []
    for _ in range(40):
        G = _grasp(T_obj, rng.uniform(-0.03, 0.03, 3))
        G[:3, :3] = G[:3, :3] @ matrix_from_axis_angle(rng.normal(size=3), rng.uniform(0, 0.6))
        Gs.append(G)
    for depths in ((0.0,), (0.0, 0.01, -0.005)):
        many = s.antipodal_contacts_many(scene, np.array(Gs), 0.085, depths)
        assert sum(r is None for r in many) not in (0, len(Gs))
        for r, G in zip(many, Gs):
            one = s.antipodal_contacts(scene, G, 0.085, depths)
            assert (r is None) == (one is None)
            if r is not None:
                np.testing.assert_array_equal(np.r_[r.contacts_cam.ravel(), r.normals_into.ravel(), r.width_m,
                                                    r.depth_m], np.r_[one.contacts_cam.ravel(),
                                                                      one.normals_into.ravel(), one.width_m, one.depth_m])
    assert s.antipodal_contacts_many(scene, np.zeros((0, 4, 4)), 0.085) == []


def test_smallest_eigenvector_of_degenerate_matrices():
    """Closed-form eigenvector of the smallest eigenvalue: random, double, triple, rank-deficient
    and (numerically) scalar matrices, against numpy's eigh."""
    rng = np.random.default_rng(8)
    for k in range(3000):
        Q = matrix_from_axis_angle(rng.normal(size=3), rng.uniform(0, np.pi))
        lam = np.sort(rng.uniform(0, 1, 3))
        if k % 4 == 1:
            lam[1] = lam[2]  # the larger two equal: the smallest is isolated
        elif k % 4 == 2:
            lam[1] = lam[0]  # the smaller two equal (points on a line): any vector orthogonal to the third
        elif k % 4 == 3:
            lam[0] = 0.0  # a plane through the points
        A = Q @ np.diag(lam) @ Q.T * 10.0 ** rng.uniform(-8, 2)
        e = np.array(s._smallest_eigenvector(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]))
        assert np.linalg.norm(e) == pytest.approx(1.0, abs=1e-12)
        w, V = np.linalg.eigh(A)
        # the Rayleigh quotient reaches the smallest eigenvalue
        assert e @ A @ e == pytest.approx(w[0], abs=1e-9 * max(abs(w[-1]), 1e-300))
    for args in ((1, 1e-100, 0, 1, 0, 1), (1, 1e-110, 1e-110, 1, 1e-110, 1), (0, 0, 0, 0, 0, 0), (2, 0, 0, 1, 0, 3),
                 (5, 0, 0, 5, 0, 5)):
        e = np.array(s._smallest_eigenvector(*args))
        assert np.linalg.norm(e) == pytest.approx(1.0)
    assert s._smallest_eigenvector(2, 0, 0, 1, 0, 3) == (0.0, 1.0, 0.0)


def test_friction_cone_ok():
    axis = np.array([1.0, 0.0, 0.0])
    a = np.deg2rad([0.0, 25.0, 28.0])
    n = np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)
    assert list(s.friction_cone_ok(n, axis, 0.5)) == [True, True, False]  # atan(0.5) = 26.57°
    assert list(s.friction_cone_ok(-n, axis, 0.5)) == [True, True, False]  # either finger
    assert not np.any(s.friction_cone_ok(n[1:], axis, 0.0))


# ---------------------------------------------------------------------------------------------
# suction seal

CUP_R, TOL, TILT = 0.01, 0.002, 15.0


def _patch(height, half_m: float = 0.02, step_m: float = 0.0005) -> np.ndarray:
    """Grid points (x, y, 0.5 + height(x, y)) in the camera frame (camera looking along +z)."""
    g = np.arange(-half_m, half_m + 1e-12, step_m)
    x, y = np.meshgrid(g, g)
    return np.c_[x.ravel(), y.ravel(), 0.5 + height(x, y).ravel()]


def _down(origin=(0.0, 0.0, 0.5)) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = origin
    return T


def test_suction_seal_flat_patch():
    pts = _patch(lambda x, y: 0.0 * x)
    r = s.suction_seal(pts, _down((0.001, -0.002, 0.49)), CUP_R, TOL, TILT)
    assert r.ok and r.reason is None
    assert r.max_deviation_m < 1e-12 and r.tilt_deg < 1e-6 and r.coverage == 1.0
    assert np.allclose(r.normal_cam, [0, 0, -1])
    assert np.allclose(r.contact_cam, [0.001, -0.002, 0.5])


def test_suction_seal_uneven():
    ridge = _patch(lambda x, y: np.abs(x))  # a 90° edge (two faces at 45°) under the cup
    r = s.suction_seal(ridge, _down(), CUP_R, TOL, TILT)
    assert not r.ok and r.reason == "seal_uneven" and r.max_deviation_m > TOL
    step = _patch(lambda x, y: np.where(x > 0.003, 0.003, 0.0))  # a 3 mm step > 2 mm tolerance
    r = s.suction_seal(step, _down(), CUP_R, TOL, TILT)
    assert r.reason == "seal_uneven" and r.max_deviation_m > TOL
    small = _patch(lambda x, y: np.where(x > 0.003, 0.001, 0.0))  # 1 mm: the lip bridges it
    assert s.suction_seal(small, _down(), CUP_R, TOL, TILT).ok


def test_suction_seal_tilt():
    for deg, ok in ((10.0, True), (20.0, False)):
        a = np.deg2rad(deg)
        pts = _patch(lambda x, y: np.tan(a) * x, half_m=0.03)
        r = s.suction_seal(pts, _down(), CUP_R, TOL, TILT)
        assert r.tilt_deg == pytest.approx(deg, abs=1e-6)
        assert r.ok == ok and r.reason == (None if ok else "seal_tilt")
        assert r.max_deviation_m < 1e-9
        assert np.allclose(r.normal_cam, [np.sin(a), 0, -np.cos(a)])


def test_suction_seal_gap():
    disc = _patch(lambda x, y: 0.0 * x)
    small = disc[np.hypot(disc[:, 0], disc[:, 1]) <= 0.6 * CUP_R]  # a patch smaller than the cup
    r = s.suction_seal(small, _down(), CUP_R, TOL, TILT)
    assert not r.ok and r.reason == "seal_gap" and r.coverage == 0.0
    half = disc[disc[:, 0] < 0.0]  # the cup hangs half over the patch's edge
    r = s.suction_seal(half, _down(), CUP_R, TOL, TILT)
    assert r.reason == "seal_gap" and r.coverage == pytest.approx(0.5)
    few = disc[np.hypot(disc[:, 0], disc[:, 1]) < 0.0006]  # 5 points under the cup
    r = s.suction_seal(few, _down(), CUP_R, TOL, TILT)
    assert r.reason == "seal_gap" and r.num_points == 5


def test_suction_seal_matches_the_numpy_reference():
    """The compiled seal against the numpy code it replaced, for tilted approaches over a rough,
    stepped patch with holes and edges in reach (every verdict occurs), with and without a grid."""
    from binpick_cli.grasp.scene import PointGrid

    rng = np.random.default_rng(3)
    pts = _patch(lambda x, y: np.where(x > 0.004, 0.0015, 0.0) + 0.0004 * np.sin(300 * y), half_m=0.04)
    pts += rng.normal(scale=0.0003, size=pts.shape)
    pts = pts[(np.hypot(pts[:, 0] + 0.02, pts[:, 1] - 0.02) > 0.006) & (pts[:, 1] < 0.03)]  # a hole, an edge
    grid = PointGrid(pts)
    reasons = set()
    Ts = []
    for k in range(200):
        T = _down((rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), 0.49))
        axis = np.array([rng.normal(), rng.normal(), 0.0])
        T[:3, :3] = matrix_from_axis_angle(axis / np.linalg.norm(axis), np.deg2rad(rng.uniform(0, 25)))
        Ts.append(T)
        tol = [TOL, 0.001, 0.004][k % 3]
        a = s.suction_seal(pts, T, CUP_R, tol, TILT, grid=grid if k % 2 else None)
        b = _reference_seal(pts, T, CUP_R, tol, TILT)
        reasons.add(a.reason)
        assert (a.ok, a.reason, a.num_points) == (b.ok, b.reason, b.num_points)
        assert a.coverage == pytest.approx(b.coverage, abs=1e-12)
        np.testing.assert_allclose([a.max_deviation_m, a.tilt_deg], [b.max_deviation_m, b.tilt_deg], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.r_[a.normal_cam, a.contact_cam], np.r_[b.normal_cam, b.contact_cam], atol=1e-9)
    assert {None, "seal_gap", "seal_uneven", "seal_tilt"} <= reasons, reasons
    # all grasps in one batch: the same results as one call each
    for a, T in zip(s.suction_seals(pts, np.array(Ts), CUP_R, TOL, TILT, grid=grid), Ts):
        b = s.suction_seal(pts, T, CUP_R, TOL, TILT, grid=grid)
        assert (a.ok, a.reason, a.num_points, a.coverage) == (b.ok, b.reason, b.num_points, b.coverage)
        np.testing.assert_array_equal(np.r_[a.max_deviation_m, a.tilt_deg, a.normal_cam, a.contact_cam],
                                      np.r_[b.max_deviation_m, b.tilt_deg, b.normal_cam, b.contact_cam])


@pytest.mark.parametrize("sectors", [1, 2, 3, 5, 12, 16])
def test_seal_sectors_by_pseudo_angle_are_atan2s(sectors):
    """The seal kernel finds a point's rim sector by comparing its pseudo-angle with the sectors'
    bounds: the sector floor((atan2(y, x) + π) / 2π · sectors) of the atan2 it replaced (random
    directions, the axes, the diagonals, the seam at -x, the origin)."""
    rng = np.random.default_rng(sectors)
    xy = rng.normal(size=(20000, 2)) * rng.choice([1e-4, 1.0, 1e3], size=(20000, 1))
    xy[:8] = [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [-1, 1], [-1, -1], [1, -1]]
    bounds = s._sector_bounds(sectors)
    for x, y in xy:
        want = min(max(int(np.floor((np.arctan2(y, x) + np.pi) / (2 * np.pi) * sectors)), 0), sectors - 1)
        assert s._sector(x, y, sectors, bounds) == want, (x, y)
    assert s._sector(0.0, 0.0, sectors, bounds) == sectors // 2


def test_quantile_is_numpys_linear_quantile():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        v = rng.normal(size=rng.integers(1, 20))
        q = float(rng.choice([0.0, 0.1, 0.5, 0.9, 1.0, rng.uniform()]))
        assert s._quantile(np.sort(v), q) == np.quantile(v, q)


def _reference_seal(points_cam, T_cam_from_grasp, cup_radius_m, seal_tolerance_m, max_tilt_deg, p=s.SurfaceParams()):
    """The numpy suction_seal the kernel replaced, over every point (the oracle)."""
    T = np.asarray(T_cam_from_grasp, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    q = (pts - t) @ R  # grasp frame
    q = q[np.all(np.isfinite(q), axis=1)]
    rad = np.hypot(q[:, 0], q[:, 1])
    inside = rad <= cup_radius_m
    q, rad = q[inside], rad[inside]
    nan3 = np.full(3, np.nan)
    if len(q) < 3:
        return s.SealResult(False, "seal_gap", float("nan"), float("nan"), nan3, nan3, 0.0, int(len(q)))
    rim = rad >= (1 - p.seal_rim_band) * cup_radius_m
    sector = np.floor((np.arctan2(q[rim, 1], q[rim, 0]) + np.pi) / (2 * np.pi) * p.seal_sectors).astype(np.int64)
    coverage = int(np.count_nonzero(np.bincount(np.clip(sector, 0, p.seal_sectors - 1), minlength=p.seal_sectors))) \
        / p.seal_sectors
    centroid = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - centroid, full_matrices=False)
    normal = vt[-1]
    if normal[2] > 0:  # out of the surface, towards the gripper: against the approach +z
        normal = -normal
    d = (q - centroid) @ normal
    # the spread of the surface, not of the sensor's speckle: distances averaged per cell of the
    # cup's disk (seal_sectors sectors x 2 rings), then trimmed; a step or an edge moves whole
    # cells, millimetre noise on a flat patch averages out
    ang = np.floor((np.arctan2(q[:, 1], q[:, 0]) + np.pi) / (2 * np.pi) * p.seal_sectors).astype(np.int64)
    cell = np.clip(ang, 0, p.seal_sectors - 1) * 2 + (rad >= cup_radius_m / np.sqrt(2)).astype(np.int64)
    counts = np.bincount(cell, minlength=2 * p.seal_sectors)
    means = np.bincount(cell, weights=d, minlength=2 * p.seal_sectors)[counts >= 3] / counts[counts >= 3]
    if len(means) < 2:
        means = d
    f = p.seal_outlier_fraction
    spread = float(np.quantile(means, 1 - f) - np.quantile(means, f)) if f > 0 \
        else float(means.max() - means.min())
    tilt = float(np.degrees(np.arccos(np.clip(-normal[2], -1.0, 1.0))))
    # the approach axis (0, 0, s) meets the plane where (s·ẑ − centroid)·n = 0
    contact = np.array([0.0, 0.0, centroid @ normal / normal[2]]) if abs(normal[2]) > 1e-6 else centroid
    if len(q) < p.seal_min_points or coverage < p.seal_min_coverage - 1e-12:
        reason = "seal_gap"
    elif spread > seal_tolerance_m:
        reason = "seal_uneven"
    elif tilt > max_tilt_deg:
        reason = "seal_tilt"
    else:
        reason = None
    return s.SealResult(reason is None, reason, spread, tilt, R @ normal, R @ contact + t, float(coverage), int(len(q)))


def test_lean_from_walls_tilts_every_second_grasp_near_a_wall_towards_it():
    """A camera looking straight down at a 0.4 x 0.3 m bin: of the approaches near a wall that
    close along it, one in two leans towards the wall by the angle, turned about its closing axis
    (the gripper's back away from the wall, both fingertips as deep); the others, those closing
    across the wall and every grasp in the middle stay as sampled."""
    T_cam_from_bin = np.eye(4)
    T_cam_from_bin[:3, :3] = np.diag([1.0, -1.0, -1.0])  # bin z up = camera -z
    T_cam_from_bin[:3, 3] = [0.0, 0.0, 0.8]
    lo, hi = np.array([-0.2, -0.15, 0.01]), np.array([0.2, 0.15, np.inf])
    along_y = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x = camera y, z = camera z
    T = np.tile(np.eye(4), (8, 1, 1))
    T[:, :3, :3] = along_y
    T[:, :3, 3] = [[0.18, 0.0, 0.75], [0.17, 0.05, 0.75], [0.0, 0.0, 0.75], [0.19, -0.02, 0.75],
                   [-0.185, 0.0, 0.75], [-0.19, 0.01, 0.75], [0.18, 0.0, 0.75], [0.185, 0.0, 0.75]]
    T[6:, :3, :3] = np.eye(3)  # closing across the +x wall
    out, leaned = s.lean_from_walls(T, T_cam_from_bin, lo, hi, within_m=0.05, lean_deg=15.0)
    assert leaned.tolist() == [False, True, False, False, True, False, False, False]  # near: 0, 1, 3, 4, 5
    np.testing.assert_array_equal(out[~leaned], T[~leaned])
    np.testing.assert_array_equal(out[:, :3, 3], T[:, :3, 3])
    np.testing.assert_array_equal(out[:, :3, 0], T[:, :3, 0])  # turned about the closing axis
    for i, wall_x in ((1, 1.0), (4, -1.0)):
        z = out[i, :3, 2]
        assert z[2] == pytest.approx(np.cos(np.deg2rad(15))) and z[0] == pytest.approx(wall_x * np.sin(np.deg2rad(15)))
        np.testing.assert_allclose(out[i, :3, :3] @ out[i, :3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(out[i, :3, :3]) == pytest.approx(1.0)
    same, none = s.lean_from_walls(T, T_cam_from_bin, lo, hi, within_m=0.05, lean_deg=0.0)
    np.testing.assert_array_equal(same, T)
    assert not none.any()
    # several calls' frames at once (groups): every second near a wall counted within each group,
    # the same frames as one call per group
    for cuts in ([3], [1, 4], [2, 5, 7], [8]):
        groups = np.repeat(np.arange(len(cuts) + 1), np.diff([0, *cuts, 8]))
        both, both_leaned = s.lean_from_walls(T, T_cam_from_bin, lo, hi, within_m=0.05, lean_deg=15.0, groups=groups)
        parts = [s.lean_from_walls(T[groups == g], T_cam_from_bin, lo, hi, within_m=0.05, lean_deg=15.0)
                 for g in range(len(cuts) + 1)]
        np.testing.assert_array_equal(both, np.concatenate([x[0] for x in parts]))
        np.testing.assert_array_equal(both_leaned, np.concatenate([x[1] for x in parts]))


def test_lean_from_walls_in_a_turned_bin_leans_towards_each_wall():
    """A bin turned 30 degrees about the camera axis: near each of its four walls, frames closing
    along the wall lean towards it (z·n grows by sin of the angle from 0), whatever frame the bin's
    axes are in."""
    from binpick_cli.geometry.rotations import matrix_from_axis_angle as rot

    T_cam_from_bin = np.eye(4)
    T_cam_from_bin[:3, :3] = rot(np.array([0.0, 0.0, 1.0]), np.deg2rad(30)) @ np.diag([1.0, -1.0, -1.0])
    T_cam_from_bin[:3, 3] = [0.01, -0.02, 0.8]
    lo, hi = np.array([-0.2, -0.15, 0.01]), np.array([0.2, 0.15, np.inf])
    R_cb = T_cam_from_bin[:3, :3]
    for wall_bin, at_bin in (((1, 0, 0), (0.19, 0.0)), ((-1, 0, 0), (-0.19, 0.05)), ((0, 1, 0), (0.0, 0.14)),
                             ((0, -1, 0), (0.03, -0.14))):
        n_cam = R_cb @ np.array(wall_bin, float)
        along_cam = R_cb @ np.array([wall_bin[1], -wall_bin[0], 0.0])  # in the floor plane, along the wall
        z = R_cb @ np.array([0.0, 0.0, -1.0])  # straight down into the bin
        T = np.tile(np.eye(4), (2, 1, 1))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = along_cam, np.cross(z, along_cam), z
        T[:, :3, 3] = R_cb @ np.array([*at_bin, 0.05]) + T_cam_from_bin[:3, 3]
        out, leaned = s.lean_from_walls(T, T_cam_from_bin, lo, hi, within_m=0.05, lean_deg=20.0)
        assert leaned.tolist() == [False, True]
        assert out[1, :3, 2] @ n_cam == pytest.approx(np.sin(np.deg2rad(20)))
        np.testing.assert_allclose(out[1, :3, 0], along_cam, atol=1e-12)

