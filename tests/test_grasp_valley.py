"""Depth valleys (binpick_cli.grasp.valley, paper 003 eqs. 1-7, 12-13) on depth maps ray-cast in
code from boxes on a floor, with exact ground truth: the ridge of stacked boxes, the "pair" and
"all" rules, flat and noisy floors, a rotated bar, missing depth, the grasp frame convention."""

from __future__ import annotations


import numpy as np
import pytest

from binpick_cli.grasp import valley
from binpick_cli.grasp.gripper import ParallelJaw
from binpick_cli.pose.observation import View

FX = FY = 600.0
W_PX, H_PX = 640, 480
K = np.array([[FX, 0.0, (W_PX - 1) / 2], [0.0, FY, (H_PX - 1) / 2], [0.0, 0.0, 1.0]])
FLOOR_M = 0.80
WIDTH_M = 0.04  # w: half of an 80 mm opening


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def box(cx, cy, size_x, size_y, top_m, bottom_m=FLOOR_M, yaw_deg=0.0):
    """A box standing on a plane z = bottom_m, its top face fronto-parallel at z = top_m, rotated
    by yaw_deg about the camera z axis: (centre (3,), half extents (3,), R_cam_from_box)."""
    return (np.array([cx, cy, 0.5 * (top_m + bottom_m)]),
            np.array([size_x / 2, size_y / 2, 0.5 * (bottom_m - top_m)]), rot_z(yaw_deg))


def render(boxes, K=K, shape=(H_PX, W_PX), floor_m=FLOOR_M):
    """Depth (H,W) float32: the first hit of each pixel-centre ray among the boxes (slab test, side
    walls included) and the floor plane z = floor_m."""
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    depth = np.full((H, W), floor_m)
    for c, h, R in boxes:
        o = -R.T @ c  # camera origin in the box frame
        dirs = rays @ R  # = (R^T ray) per pixel
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-h - o) / dirs
            t2 = (h - o) / dirs
        # a ray parallel to a slab: inside it for all t, or never
        par = dirs == 0
        inside = np.abs(o) <= h
        t1 = np.where(par, np.where(inside, -np.inf, np.inf), t1)
        t2 = np.where(par, np.where(inside, np.inf, -np.inf), t2)
        tn = np.minimum(t1, t2).max(axis=-1)
        tf = np.maximum(t1, t2).min(axis=-1)
        hit = (tn <= tf) & (tn > 0)
        depth = np.where(hit, np.minimum(depth, tn), depth)  # ray z = 1, so t is the camera z
    return depth.astype(np.float32)


def view(depth, K=K, dist=None):
    return View(K, np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64), depth)


def centroid(cl):
    return cl.points_cam.mean(axis=0)


def near(cls, point, tol_m=0.002):
    """Clusters whose centroid lies within tol_m of point."""
    return [cl for cl in cls if np.linalg.norm(centroid(cl) - point) < tol_m]


# the scene of the brief: a narrow bar on a wide box, and a second bar on the floor
WIDE = box(-0.05, 0.0, 0.20, 0.20, 0.72)
TOP_BAR = box(-0.05, 0.0, 0.030, 0.120, 0.68, bottom_m=0.72)
SIDE_BAR = box(0.15, 0.0, 0.030, 0.120, 0.74)


@pytest.fixture(scope="module")
def stacked():
    return view(render([WIDE, TOP_BAR, SIDE_BAR]))


def test_span_matches_pinhole_width():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.5, (60, 80)).astype(np.float32)
    depth[5, 7] = 0.0
    K_small = np.array([[600.0, 0, 39.5], [0, 610.0, 29.5], [0, 0, 1]])
    s = valley.span_px(view(depth, K_small), 0.037)
    ok = depth > 0
    assert np.allclose(s[ok], 0.037 * 600.0 / depth[ok].astype(np.float64), rtol=1e-6, atol=0)
    assert np.isnan(s[5, 7])


def test_span_with_distortion_is_the_pinhole_one_at_the_principal_point():
    depth = np.full((61, 81), 0.5, dtype=np.float32)
    K_small = np.array([[600.0, 0, 40.0], [0, 600.0, 30.0], [0, 0, 1]])
    s = valley.span_px(view(depth, K_small, dist=[-0.3, 0.1, 0.0, 0.0, 0.0]), 0.04)
    assert abs(s[30, 40] / (0.04 * 600 / 0.5) - 1) < 1e-3
    # barrel distortion: towards the corner a pixel covers more of the scene, so fewer pixels span w
    assert s[0, 0] < s[30, 40]


def test_stacked_boxes_closest_ridge_first(stacked):
    found = valley.detect(stacked, WIDTH_M, valley.ValleyParams())
    assert found
    depths = [cl.mean_depth_m for cl, _ in found]
    assert depths == sorted(depths)
    cl, T = found[0]
    top_centre = np.array([-0.05, 0.0, 0.68])
    assert np.linalg.norm(centroid(cl) - top_centre) < 0.002
    assert np.allclose(T[:3, 3], centroid(cl))
    assert abs(cl.mean_depth_m - 0.68) < 0.002
    short_axis = np.array([1.0, 0.0, 0.0])
    assert abs(T[:3, 0] @ short_axis) > 0.99
    assert T[:3, 2] @ np.array([0.0, 0.0, 1.0]) > 0.999
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and abs(np.linalg.det(R) - 1) < 1e-12
    # the whole top (30 mm < w) is one cluster: about 30 x 120 mm at 600/0.68 px per m
    px_per_m = FX / 0.68
    assert abs(len(cl.pixels) / (0.030 * 0.120 * px_per_m ** 2) - 1) < 0.1
    (_, _), (rw, rh), _ = cl.rect
    assert abs(max(rw, rh) - 0.120 * px_per_m) < 3 and abs(min(rw, rh) - 0.030 * px_per_m) < 3
    # the second bar is found too, behind the first
    side = near([c for c, _ in found], np.array([0.15, 0.0, 0.74]))
    assert len(side) == 1 and side[0] is not cl
    T_side = dict((id(c), T) for c, T in found)[id(side[0])]
    assert abs(T_side[:3, 0] @ short_axis) > 0.99


def test_side_walls_seen_edge_on_are_dropped_as_slivers():
    # each pixel column of the bar's visible side wall has one depth (x = const: z = x / x'), so
    # it passes the operator and eq. 4 as a one-pixel-wide cluster; min_width_px drops it
    v = view(render([SIDE_BAR]))
    _, vm = valley.valley_map(v, WIDTH_M)
    slivers = valley.clusters(v, vm, valley.ValleyParams(min_width_px=1))
    kept = valley.clusters(v, vm)
    assert len(kept) == 1 and len(near(kept, np.array([0.15, 0.0, 0.74]))) == 1
    assert len(slivers) > 1 and all(min(cl.rect[1]) < 1 for cl in slivers if cl is not slivers[0])


def test_a_part_between_w_and_2w_wide_gives_a_central_band():
    # boundary pixels at w on both sides: a 60 mm top (w = 40 mm) is marked where both of its
    # edges are nearer than w, a central band 2w - 60 mm = 20 mm wide
    v = view(render([box(0.0, 0.0, 0.060, 0.200, 0.74)]))
    c, vm = valley.valley_map(v, WIDTH_M)
    row = vm[H_PX // 2]
    cols = np.nonzero(row)[0]
    assert abs(len(cols) - 0.020 * FX / 0.74) <= 2
    assert abs(cols.mean() - K[0, 2]) <= 1
    # a 30 mm bar: at its centre the two vertical boundary pixels lie on the bar (not deeper)
    v = view(render([box(0.0, 0.0, 0.030, 0.120, 0.74)]))
    c, vm = valley.valley_map(v, WIDTH_M)
    assert c[H_PX // 2, W_PX // 2] == 2 and vm[H_PX // 2, W_PX // 2]


def test_noise_below_depth_level_keeps_the_result(stacked):
    rng = np.random.default_rng(1)
    noisy = stacked.depth_m + rng.uniform(-0.002, 0.002, stacked.depth_m.shape).astype(np.float32)
    cl, T = valley.detect(view(noisy), WIDTH_M)[0]
    assert np.linalg.norm(centroid(cl) - [-0.05, 0.0, 0.68]) < 0.002
    assert abs(T[:3, 0] @ [1.0, 0.0, 0.0]) > 0.99


def test_rule_all_finds_the_cube_but_not_the_bar_and_pair_both():
    cube, bar = box(-0.10, 0.0, 0.025, 0.025, 0.74), box(0.10, 0.0, 0.030, 0.120, 0.74)
    v = view(render([cube, bar]))
    cube_top, bar_top = np.array([-0.10, 0.0, 0.74]), np.array([0.10, 0.0, 0.74])
    got_all = valley.clusters(v, valley.valley_map(v, WIDTH_M, valley.ValleyParams(rule="all"))[1])
    assert len(got_all) == 1 and len(near(got_all, cube_top)) == 1
    got_pair = valley.clusters(v, valley.valley_map(v, WIDTH_M, valley.ValleyParams(rule="pair"))[1])
    assert len(got_pair) == 2
    assert len(near(got_pair, cube_top)) == 1 and len(near(got_pair, bar_top)) == 1
    # c of the cube's top centre: all eight boundary pixels are floor, 60 mm deeper
    c, _ = valley.valley_map(v, WIDTH_M)
    u, r = (K[:2, :2] @ (cube_top[:2] / cube_top[2]) + K[:2, 2]).round().astype(int)
    assert c[r, u] == 0


@pytest.mark.parametrize("rule", valley.RULES)
def test_flat_floor_gives_nothing(rule):
    v = view(render([]))
    c, vm = valley.valley_map(v, WIDTH_M, valley.ValleyParams(rule=rule))
    assert not vm.any() and np.all(c == 8)
    assert valley.detect(v, WIDTH_M, valley.ValleyParams(rule=rule)) == []


@pytest.mark.parametrize("rule", valley.RULES)
def test_noise_below_depth_level_makes_no_valleys_on_the_floor(rule):
    rng = np.random.default_rng(2)
    depth = render([]) + rng.uniform(-0.002, 0.002, (H_PX, W_PX)).astype(np.float32)
    p = valley.ValleyParams(rule=rule)
    assert not valley.valley_map(view(depth), WIDTH_M, p)[1].any()
    assert valley.detect(view(depth), WIDTH_M, p) == []
    # the same noise with no depth level does make valleys: the level is what keeps them out
    assert valley.valley_map(view(depth), WIDTH_M, valley.ValleyParams(rule=rule, depth_level_m=0.0))[1].any()


def test_rotated_bar_rotates_the_grasp():
    yaw = 30.0
    bar = box(0.02, -0.01, 0.030, 0.120, 0.72, yaw_deg=yaw)
    found = valley.detect(view(render([bar])), WIDTH_M)
    assert len(found) == 1
    cl, T = found[0]
    R = rot_z(yaw)
    short_axis, long_axis = R[:, 0], R[:, 1]
    assert np.linalg.norm(centroid(cl) - [0.02, -0.01, 0.72]) < 0.002
    assert abs(T[:3, 0] @ short_axis) > 0.99
    assert abs(T[:3, 1] @ long_axis) > 0.99
    assert T[:3, 2] @ [0.0, 0.0, 1.0] > 0.999
    assert T[0, 0] > 0  # sign convention: x . camera x > 0
    # minAreaRect: its longer side runs along the bar's long axis (image x, y = camera x, y here)
    (_, _), (rw, rh), ang = cl.rect
    a = np.radians(ang)
    side_w = np.array([np.cos(a), np.sin(a)])
    long_dir = side_w if rw >= rh else np.array([-side_w[1], side_w[0]])
    assert abs(long_dir @ long_axis[:2]) > np.cos(np.radians(2.0))
    assert abs(max(rw, rh) - 0.120 * FX / 0.72) < 3


def test_missing_depth_around_a_box_is_blocked():
    # a 100 mm box (wider than 2w) in a 60 px wide shadow ring: with "blocked" the ring says
    # nothing, so no valley; with "open" the ring counts as deeper and the corners become valleys
    bx = box(0.0, 0.0, 0.10, 0.10, 0.76)
    depth = render([bx])
    top = depth < 0.79
    from scipy.ndimage import binary_dilation

    ring = binary_dilation(top, iterations=60) & ~top
    depth[ring] = 0.0
    v = view(depth)
    c, vm = valley.valley_map(v, WIDTH_M, valley.ValleyParams(invalid="blocked"))
    assert not vm.any()
    assert np.all(c[ring] == -1)
    assert valley.detect(v, WIDTH_M, valley.ValleyParams(invalid="blocked")) == []
    assert valley.detect(v, WIDTH_M, valley.ValleyParams(invalid="open"))
    # a 20 mm strip of floor between two holes: a valley only if holes count as deeper
    strip = render([])
    cols = np.arange(W_PX)
    strip[:, (np.abs(cols - 320) > 8) & (np.abs(cols - 320) < 60)] = 0.0
    assert valley.detect(view(strip), WIDTH_M, valley.ValleyParams(invalid="blocked")) == []
    assert valley.detect(view(strip), WIDTH_M, valley.ValleyParams(invalid="open"))


def test_region_growth_splits_at_depth_jumps_and_drops_small_clusters():
    # two touching bars side by side, 10 mm apart in height: one valley each (eq. 4), not one
    a = box(-0.0075, 0.0, 0.015, 0.100, 0.73)
    b = box(0.0075, 0.0, 0.015, 0.100, 0.74)
    v = view(render([a, b]))
    _, vm = valley.valley_map(v, WIDTH_M)
    cls = valley.clusters(v, vm)
    assert len(cls) == 2
    assert abs(cls[0].mean_depth_m - 0.73) < 0.002 and abs(cls[1].mean_depth_m - 0.74) < 0.002
    joined = valley.clusters(v, vm, valley.ValleyParams(max_depth_jump_m=0.02))
    assert len(joined) == 1
    big = max(len(cl.pixels) for cl in cls)
    assert valley.clusters(v, vm, valley.ValleyParams(min_cluster_px=big + 1)) == []
    assert len(valley.clusters(v, vm, valley.ValleyParams(max_clusters=1))) == 1


def test_grasp_frame_convention_on_a_tilted_top():
    # a planar patch tilted 20 deg about camera y, long along camera y
    tilt = np.radians(20.0)
    n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])  # away from the camera
    across = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])
    a, b = np.meshgrid(np.linspace(-0.01, 0.01, 11), np.linspace(-0.05, 0.05, 41), indexing="ij")
    centre = np.array([0.03, 0.02, 0.7])
    pts = centre + a.reshape(-1, 1) * across + b.reshape(-1, 1) * np.array([0.0, 1.0, 0.0])
    cl = valley.ValleyCluster(np.zeros((len(pts), 2), dtype=int), 0.7, ((0.0, 0.0), (0.0, 0.0), 0.0), pts)
    T = valley.grasp_frame(cl)
    assert np.allclose(T[:3, 3], centre, atol=1e-12)
    assert np.allclose(T[:3, 2], n, atol=1e-9)
    assert np.allclose(T[:3, 0], across, atol=1e-9)
    assert np.allclose(T[:3, 1], np.cross(n, across), atol=1e-9)
    # the point order does not matter
    T2 = valley.grasp_frame(dataclasses_replace(cl, pts[::-1].copy()))
    assert np.allclose(T, T2, atol=1e-9)
    with pytest.raises(ValueError, match="at least 3"):
        valley.grasp_frame(dataclasses_replace(cl, pts[:2]))


def dataclasses_replace(cl, pts):
    import dataclasses

    return dataclasses.replace(cl, points_cam=pts)


def test_lens_distortion_is_accepted(stacked):
    # the depth map is the pinhole one; mild distortion changes s a little, not which part is top
    v = view(stacked.depth_m, dist=[-0.05, 0.01, 0.0, 0.0, 0.0])
    cl, T = valley.detect(v, WIDTH_M)[0]
    assert abs(cl.mean_depth_m - 0.68) < 0.002
    assert abs(T[:3, 0] @ [1.0, 0.0, 0.0]) > 0.99


def test_width_from_gripper_and_params():
    jaw = ParallelJaw("jaw", max_opening_m=0.08, min_opening_m=0.0, finger_length_m=0.05, finger_width_m=0.02,
                      finger_thickness_m=0.01, palm_width_m=0.12, palm_depth_m=0.04, palm_height_m=0.05)
    assert valley.width_from_gripper(jaw) == pytest.approx(0.04)
    assert valley.width_from_gripper(jaw, 0.005) == pytest.approx(0.035)
    depth = render([SIDE_BAR])
    by_param = valley.detect(view(depth), None, valley.ValleyParams(width_m=0.04))
    by_arg = valley.detect(view(depth), 0.04)
    assert len(by_param) == len(by_arg) == 1
    assert np.array_equal(by_param[0][0].pixels, by_arg[0][0].pixels)
    with pytest.raises(ValueError, match="width_m"):
        valley.valley_map(view(depth))
    for kw, field in [({"width_m": 0.0}, "width_m"), ({"depth_level_m": -1e-3}, "depth_level_m"),
                      ({"rule": "any"}, "rule"), ({"invalid": "skip"}, "invalid"),
                      ({"min_cluster_px": 2}, "min_cluster_px"), ({"max_depth_jump_m": 0.0}, "max_depth_jump_m"),
                      ({"max_clusters": 0}, "max_clusters")]:
        with pytest.raises(ValueError, match=f"^{field}: expected"):
            valley.ValleyParams(**kw)


def test_no_depth_at_all():
    v = view(np.zeros((40, 50), dtype=np.float32))
    c, vm = valley.valley_map(v, WIDTH_M)
    assert np.all(c == -1) and not vm.any()
    assert valley.detect(v, WIDTH_M) == []


# -- the compiled passes against the operator and the region growth written with numpy ------------
def _valley_map_numpy(v, width_m, p):
    """Eq. 1-3 and the rules with numpy's full-frame gathers (the implementation the compiled
    pass replaced)."""
    depth = np.asarray(v.depth_m, dtype=np.float64)
    H, W = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    s = valley.span_px(v, width_m)
    si = np.minimum(np.maximum(1.0, np.rint(np.where(valid, s, 1.0))), max(H, W)).astype(np.intp)
    m = int(si.max())
    cmp = np.where(valid, depth, -np.inf if p.invalid == "blocked" else np.inf)
    padded = np.pad(cmp, m, constant_values=-np.inf).ravel()
    Wp = W + 2 * m
    base = (np.arange(H, dtype=np.intp)[:, None] + m) * Wp + (np.arange(W, dtype=np.intp) + m)
    level = np.where(valid, depth + p.depth_level_m, np.inf)
    deeper = np.stack([padded[base + (int(dr) * Wp + int(dc)) * si] > level for dr, dc in valley.OFFSETS])
    c = (8 - deeper.sum(axis=0)).astype(np.int8)
    c[~valid] = -1
    vm = deeper.all(axis=0) if p.rule == "all" else (deeper[0::2] & deeper[1::2]).any(axis=0)
    return c, vm & valid


def _regions_numpy(v, vm, p):
    """Eq. 4 with scipy's connected components: per region (pixels row-major, mean depth)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    depth = np.asarray(v.depth_m, dtype=np.float64)
    H, W = depth.shape
    mask = vm & np.isfinite(depth) & (depth > 0)
    n = int(mask.sum())
    index = np.full((H, W), -1)
    index[mask] = np.arange(n)
    src, dst = [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        c0, c1 = max(0, -dc), W - max(0, dc)
        a, b = (slice(0, H - dr), slice(c0, c1)), (slice(dr, H), slice(c0 + dc, c1 + dc))
        join = mask[a] & mask[b] & (np.abs(depth[a] - depth[b]) < p.max_depth_jump_m)
        src.append(index[a][join])
        dst.append(index[b][join])
    i, j = np.concatenate(src), np.concatenate(dst)
    _, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)), directed=False)
    rows, cols = np.nonzero(mask)
    mean = np.bincount(label, weights=depth[rows, cols]) / np.bincount(label)
    return sorted((tuple(np.flatnonzero(label == k)), mean[k]) for k in range(label.max() + 1))


@pytest.mark.parametrize("rule,invalid", [("pair", "blocked"), ("all", "blocked"), ("pair", "open")])
def test_compiled_operator_and_growth_equal_numpy(rule, invalid):
    rng = np.random.default_rng(len(rule) + len(invalid))
    depth = render([box(0.0, 0.0, 0.06, 0.04, 0.74), box(0.08, 0.05, 0.03, 0.12, 0.76, yaw_deg=30),
                    box(-0.1, -0.06, 0.05, 0.05, 0.70, bottom_m=0.74)]).astype(np.float64)
    depth += rng.normal(0, 0.0015, depth.shape)  # ties of depth steps are rare, regions ragged
    depth[rng.random(depth.shape) < 0.03] = 0.0
    depth[rng.random(depth.shape) < 0.01] = np.nan
    p = valley.ValleyParams(rule=rule, invalid=invalid, max_depth_jump_m=0.003, min_cluster_px=3)
    for dist in (None, [-0.2, 0.05, 0.001, -0.001, 0.0]):
        v = view(depth, dist=dist)
        c, vm = valley.valley_map(v, WIDTH_M, p)
        c_ref, vm_ref = _valley_map_numpy(v, WIDTH_M, p)
        assert np.array_equal(c, c_ref) and np.array_equal(vm, vm_ref)
        assert 100 < vm.sum() < vm.size / 2
        rows, cols, d, members, starts, sums, first = valley._grow(np.ascontiguousarray(depth), vm, p.max_depth_jump_m)
        got = sorted((tuple(members[starts[k]:starts[k + 1]]), sums[k] / (starts[k + 1] - starts[k]))
                     for k in range(len(starts) - 1))
        assert got == _regions_numpy(v, vm, p)  # the same pixels, and the same means to the bit
        assert len(got) > 10
