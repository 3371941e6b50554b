"""Collision checks of grasp/collision.py on point-cloud scenes built in code with exact geometry.

Camera looks straight down (z forward = down); the floor at z = 0.80 m; a box of 60 x 40 mm
footprint and 30 mm height stands on it, its top at z = 0.77 m centred on the optical axis."""

import dataclasses

import numpy as np
import pytest

from binpick_cli.grasp import collision
from binpick_cli.grasp.gripper import ParallelJaw, Primitive, Suction
from binpick_cli.grasp.scene import BACKGROUND, BIN_WALL, GraspScene, _crop_any, voxel_downsample

STEP = 0.002
JAW = ParallelJaw("jaw", max_opening_m=0.085, min_opening_m=0.0, finger_length_m=0.04, finger_width_m=0.02,
                  finger_thickness_m=0.01, palm_width_m=0.12, palm_depth_m=0.04, palm_height_m=0.06)
CUP = Suction("cup", cup_diameter_m=0.03, cup_height_m=0.02, body_diameter_m=0.02, body_length_m=0.1,
              max_tilt_deg=20, seal_tolerance_m=0.002)


def grid(x0, x1, y0, y1, z):
    xs = np.arange(x0, x1 + 1e-9, STEP)
    ys = np.arange(y0, y1 + 1e-9, STEP)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)


def box_scene(half=(0.03, 0.02), top=0.77, floor=0.80, extra=()):
    """Floor (background) around the box's footprint, the box's top (label 1) and its visible sides."""
    hx, hy = half
    fl = grid(-0.2, 0.2, -0.2, 0.2, floor)
    fl = fl[~((np.abs(fl[:, 0]) <= hx) & (np.abs(fl[:, 1]) <= hy))]
    top_pts = grid(-hx, hx, -hy, hy, top)
    pts = [fl, top_pts]
    labels = [np.full(len(fl), BACKGROUND), np.full(len(top_pts), 1)]
    for p, lab in extra:
        pts.append(p)
        labels.append(np.full(len(p), lab))
    return GraspScene(np.concatenate(pts), np.concatenate(labels).astype(np.int32), np.array([0.0, 0.0, 1.0]))


def frame(origin, x_axis=(1.0, 0.0, 0.0)):
    """Surface frame looking down the camera z, closing along x_axis."""
    T = np.eye(4)
    x = np.asarray(x_axis, float)
    z = np.array([0.0, 0.0, 1.0])
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, origin
    return T


P = collision.CheckParams()


def test_top_grasp_measures_width_and_recentres():
    sc = box_scene()
    # start 6 mm off centre along the closing direction (y across the 40 mm side)
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.006, 0.77], (0, 1, 0)), 1, P)
    assert res.ok, res.detail
    assert res.width_m == pytest.approx(0.04, abs=1e-9)
    assert res.opening_m == pytest.approx(0.04 + 2 * P.finger_clearance_m)
    np.testing.assert_allclose(res.T_cam_from_grasp[:3, 3], [0.0, 0.0, 0.77 + P.grasp_depth_m], atol=1e-9)
    np.testing.assert_allclose(res.T_cam_from_pregrasp[:3, 3], [0, 0, 0.77 + P.grasp_depth_m - P.pre_grasp_distance_m],
                               atol=1e-9)
    # the floor under the fingertips does not count for clearance; nothing else is near
    assert res.clearance_m == float("inf")
    # a taller neighbour (top at the palm's lower face) 20 mm beside the palm (half width 60 mm)
    nb = grid(-0.03, 0.03, 0.08, 0.1, 0.75)
    res = collision.check_parallel(box_scene(extra=[(nb, 2)]), JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, P)
    assert res.ok and res.clearance_m == pytest.approx(0.02, abs=1e-9)


def test_fingers_hitting_the_bin_wall_are_rejected_with_that_reason():
    # a wall 12 mm beside the box's +x face, rising 40 mm above the floor
    wall = np.concatenate([grid(0.042, 0.052, -0.2, 0.2, z) for z in np.arange(0.76, 0.80, STEP)])
    sc = box_scene(extra=[(wall, BIN_WALL)])
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (1, 0, 0)), 1, P)
    assert not res.ok
    assert res.reason in ("collision", "fingers_blocked")
    assert (res.detail.get("with")) == "bin_wall"
    # closing across the other side keeps the fingers away from the wall
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, P)
    assert res.ok, res.detail


def test_wall_collision_along_the_approach_only():
    # an overhang 120 mm above the box top (above the palm at the grasp), over the finger at +y:
    # free at the grasp, hit on the way down
    ledge = grid(-0.01, 0.01, 0.026, 0.04, 0.65)
    sc = box_scene(extra=[(ledge, BIN_WALL)])
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, P)
    assert not res.ok and res.reason == "collision"
    assert res.detail["with"] == "bin_wall" and res.detail["phase"] == "approach"
    assert res.detail["part"] == "finger_2"
    no_approach = collision.CheckParams(pre_grasp_distance_m=0.0)
    assert collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, no_approach).ok


def test_too_wide_and_too_narrow():
    sc = box_scene(half=(0.05, 0.02))
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (1, 0, 0)), 1, P)
    # the 100 mm side does not fit between the open fingers
    assert not res.ok and res.reason == "too_wide" and res.width_m == pytest.approx(0.1)
    narrow = ParallelJaw(**{**JAW.__dict__, "min_opening_m": 0.05})
    res = collision.check_parallel(sc, narrow, frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, P)
    assert not res.ok and res.reason == "too_narrow" and res.width_m == pytest.approx(0.04)


def test_flat_part_on_the_floor_blocks_the_fingers():
    # 4 mm thick: the fingertips can go 4 - 2 mm (tip margin) deep: less than min_grasp_depth_m
    sc = box_scene(top=0.796)
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.796], (0, 1, 0)), 1, P)
    assert not res.ok and res.reason == "fingers_blocked" and res.detail["with"] == "scene"
    # 10 mm thick: fingers go 10 - 2 = 8 mm deep
    sc = box_scene(top=0.79)
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.79], (0, 1, 0)), 1, P)
    assert res.ok
    assert res.T_cam_from_grasp[2, 3] == pytest.approx(0.79 + 0.008, abs=1e-5)
    # a single stray point under a finger is sensor noise, three are an obstacle
    for n, ok in ((1, True), (3, False)):
        stray = np.array([[0.0, 0.03 + 0.001 * i, 0.793] for i in range(n)])
        res = collision.check_parallel(box_scene(top=0.79, extra=[(stray, 2)]), JAW, frame([0.0, 0.0, 0.79], (0, 1, 0)),
                                       1, P)
        assert res.T_cam_from_grasp is None or res.T_cam_from_grasp[2, 3] == pytest.approx(0.798, abs=1e-5)
        assert (res.ok and res.T_cam_from_grasp[2, 3] > 0.797) == ok


def test_neighbour_beside_the_target_collides_or_is_squeezed():
    # a second part (label 2) 7 mm beside the target's +y face, same height
    nb = grid(-0.03, 0.03, 0.027, 0.05, 0.77)
    sc = box_scene(extra=[(nb, 2)])
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, P)
    assert not res.ok and res.reason == "collision" and res.detail["with"] == "instance 1"


def test_unlabelled_grasp_takes_the_top_band():
    sc = box_scene()
    sc = GraspScene(sc.points_cam, np.zeros_like(sc.labels), sc.vertical_cam)
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), None, P)
    assert res.ok and res.width_m == pytest.approx(0.04)


def test_nothing_between_the_fingers():
    sc = box_scene()
    res = collision.check_parallel(sc, JAW, frame([0.1, 0.1, 0.80], (0, 1, 0)), 1, P)
    assert not res.ok and res.reason == "empty_grasp"


def test_suction_on_the_top_and_beside_a_wall():
    sc = box_scene()
    res = collision.check_suction(sc, CUP, frame([0.0, 0.0, 0.77]), CUP.seal_tolerance_m, P)
    assert res.ok
    wall = np.concatenate([grid(0.03, 0.035, -0.1, 0.1, z) for z in np.arange(0.70, 0.80, STEP)])
    sc = box_scene(extra=[(wall, BIN_WALL)])
    res = collision.check_suction(sc, CUP, frame([0.02, 0.0, 0.77]), CUP.seal_tolerance_m, P)
    assert not res.ok and res.detail["with"] == "bin_wall"


def test_primitives_and_downsampling():
    box = Primitive("b", (-1, -1, -1), (1, 1, 1))
    pts = np.array([[0, 0, 0], [2, 0, 0], [1.5, 1.5, 0], [0, 0, -3]], float)
    assert box.contains(pts).tolist() == [True, False, False, False]
    np.testing.assert_allclose(box.distance(pts), [0, 1, np.sqrt(0.5), 2])
    np.testing.assert_allclose(box.swept(2).distance(pts), [0, 1, np.sqrt(0.5), 0])
    cyl = Primitive("c", (-1, -1, 0), (1, 1, 1), radius_m=1.0)
    assert cyl.contains(np.array([[0.7, 0.7, 0.5], [0.8, 0.8, 0.5]])).tolist() == [True, False]
    p = np.array([[0.0001, 0, 0], [0.0002, 0, 0], [0.0001, 0, 0]])
    lab = np.array([1, 1, 2], np.int32)
    q, ql = voxel_downsample(p, lab, 0.001)
    assert len(q) == 2 and sorted(ql.tolist()) == [1, 2]


def test_a_sample_off_the_part_centre_is_re_centred():
    # 35 mm off centre across the 40 mm side: the part reaches past the open finger, the jaws move over it
    sc = box_scene()
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.035, 0.77], (0, 1, 0)), 1, P)
    assert res.ok, res.detail
    np.testing.assert_allclose(res.T_cam_from_grasp[:3, 3], [0.0, 0.0, 0.77 + P.grasp_depth_m], atol=1e-9)
    np.testing.assert_allclose(res.surface_point_cam, [0.0, 0.0, 0.77], atol=1e-9)


def test_unlabelled_grasp_never_takes_a_wall_for_the_part():
    # the rim of a wall 10 mm thick, nothing else near: a ridge of the bin is not a part
    rim = np.concatenate([grid(-0.005, 0.005, -0.1, 0.1, z) for z in np.arange(0.70, 0.80, STEP)])
    sc = GraspScene(np.concatenate([grid(-0.2, 0.2, -0.2, 0.2, 0.80), rim]),
                    np.concatenate([np.zeros(len(grid(-0.2, 0.2, -0.2, 0.2, 0.80)), np.int32),
                                    np.full(len(rim), BIN_WALL, np.int32)]), np.array([0.0, 0.0, 1.0]))
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.70]), None, P)
    assert not res.ok and res.reason == "empty_grasp"


def test_suction_straddling_two_parts_is_rejected():
    # the cup centred on the seam between the target and a neighbour of the same height
    nb = grid(0.032, 0.08, -0.02, 0.02, 0.77)
    sc = box_scene(extra=[(nb, 2)])
    res = collision.check_suction(sc, CUP, frame([0.028, 0.0, 0.77]), CUP.seal_tolerance_m, P, target=1)
    assert not res.ok and res.detail["part"] == "cup_lip" and res.detail["with"] == "instance 1"
    res = collision.check_suction(sc, CUP, frame([0.0, 0.0, 0.77]), CUP.seal_tolerance_m, P, target=1)
    assert res.ok


@pytest.mark.parametrize("seed", range(6))
def test_in_box_equals_a_brute_force_crop(seed):
    """The cell-indexed crop returns exactly the points a test of every point finds, in scene
    order, in the box's frame, whatever the box's orientation and size against the cells."""
    from binpick_cli.geometry import rotations

    rng = np.random.default_rng(seed)
    pts = rng.uniform([-0.2, -0.15, 0.5], [0.2, 0.15, 0.9], size=(20000, 3))
    labels = rng.integers(-1, 5, size=len(pts)).astype(np.int32)
    sc = GraspScene(pts, labels, np.array([0.0, 0.0, 1.0]), cell_m=[0.01, 0.02, 0.05][seed % 3])
    for _ in range(20):
        T = np.eye(4)
        axis = rng.normal(size=3)
        T[:3, :3] = rotations.matrix_from_axis_angle(axis / np.linalg.norm(axis), rng.uniform(0, np.pi))
        T[:3, 3] = rng.uniform([-0.25, -0.2, 0.45], [0.25, 0.2, 0.95])
        lo = -rng.uniform(0.0, 0.12, size=3)
        hi = rng.uniform(0.0, 0.12, size=3)
        local = (pts - T[:3, 3]) @ T[:3, :3]
        want = np.flatnonzero(np.all((local >= lo) & (local <= hi), axis=1))
        q, lab = sc.in_box(T, lo, hi)
        np.testing.assert_allclose(q, local[want], atol=1e-12)
        np.testing.assert_array_equal(lab, labels[want])
        # the unsorted crop: the same points, the same coordinates, in another order
        idx_any, q_any = _crop_any(sc._grid.arrays, T, lo, hi)
        order = np.argsort(idx_any)
        np.testing.assert_array_equal(idx_any[order], want)
        np.testing.assert_array_equal(q_any[order], q)


def test_in_box_of_an_empty_scene():
    sc = GraspScene(np.zeros((0, 3)), np.zeros(0, np.int32), np.array([0.0, 0.0, 1.0]))
    q, lab = sc.in_box(np.eye(4), -np.ones(3), np.ones(3))
    assert q.shape == (0, 3) and lab.shape == (0,)


# -- the kernel against the numpy code it replaced ---------------------------------------------------
def _brute_in_box(scene, T, lo, hi):
    local = (scene.points_cam - T[:3, 3]) @ T[:3, :3]
    keep = np.all((local >= lo) & (local <= hi), axis=1)
    return local[keep], scene.labels[keep]


def _reference_check_parallel(scene, gripper, T_cam_from_surface, target, p):
    """The numpy check_parallel the kernel replaced, on a brute-force crop in scene order (the oracle)."""
    L, t, m = gripper.finger_length_m, gripper.finger_thickness_m, p.safety_margin_m
    half_w = gripper.finger_width_m / 2
    # the part's points the closed jaws would squeeze: a labelled target wherever the re-centred
    # jaws can reach it, else the top band between the open fingers; bin walls are never the part
    span = gripper.max_opening_m / 2 if target is None else gripper.max_opening_m
    pts, labels = _brute_in_box(scene, T_cam_from_surface, np.array([-span - t - m, -half_w - m, -L - m]),
                          np.array([span + t + m, half_w + m, p.grasp_depth_m + p.tip_margin_m + m]))
    region = (np.abs(pts[:, 1]) <= half_w) & (np.abs(pts[:, 0]) <= span) & (pts[:, 2] <= p.grasp_depth_m)
    if target is None:
        is_obj = region & (pts[:, 2] >= -p.top_band_m) & (pts[:, 2] <= p.top_band_m) & (labels != BIN_WALL)
    else:
        is_obj = region & (labels == target)
    if not is_obj.any():
        return collision.CheckResult(False, "empty_grasp", {"what": "no part points between the open fingers"})
    x_lo, x_hi = float(pts[is_obj, 0].min()), float(pts[is_obj, 0].max())
    width = x_hi - x_lo
    opening = width + 2 * p.finger_clearance_m
    if opening > gripper.max_opening_m:
        return collision.CheckResult(False, "too_wide", {"width_m": width, "max_opening_m": gripper.max_opening_m}, width_m=width)
    if width < gripper.min_opening_m:
        return collision.CheckResult(False, "too_narrow", {"width_m": width, "min_opening_m": gripper.min_opening_m}, width_m=width)
    centre_x = 0.5 * (x_lo + x_hi)

    def own_of(q: np.ndarray, lab: np.ndarray, dz: float) -> np.ndarray:
        """The part's own points among q (frame shifted by centre_x and lowered by dz)."""
        if target is not None:
            return lab == target
        # no labels: everything between the measured extremes is the part (or lies under it)
        return ((np.abs(q[:, 1]) <= half_w + m) & (q[:, 2] + dz <= p.grasp_depth_m)
                & (q[:, 0] >= x_lo - centre_x - 1e-9) & (q[:, 0] <= x_hi - centre_x + 1e-9) & (lab != BIN_WALL))

    pts = pts - np.array([centre_x, 0.0, 0.0])
    # deepest free depth: the shallowest non-target point under either finger's footprint (inflated)
    h = opening / 2
    under = (np.abs(pts[:, 1]) <= half_w + m) & (np.abs(pts[:, 0]) >= h - m) & (np.abs(pts[:, 0]) <= h + t + m) & (pts[:, 2] > 0)
    under &= ~own_of(pts, labels, 0.0)
    depth = p.grasp_depth_m
    if under.any():
        idx = np.flatnonzero(under)
        nth = min(p.min_collision_points, len(idx)) - 1
        k = int(idx[np.argpartition(pts[idx, 2], nth)[nth]])
        depth = min(depth, float(pts[k, 2]) - p.tip_margin_m - collision._EPS_M)
        if depth < p.min_grasp_depth_m:
            return collision.CheckResult(False, "fingers_blocked",
                               {"with": scene.label_name(int(labels[k])), "free_depth_m": max(depth, 0.0),
                                "min_grasp_depth_m": p.min_grasp_depth_m}, width_m=width)
    T_grasp = collision._translated(T_cam_from_surface, np.array([centre_x, 0.0, depth]))
    prims = list(gripper.primitives(opening))
    grasp_z_lo = {pr.name: pr.lo[2] for pr in prims}
    swept = [pr.swept(p.pre_grasp_distance_m) for pr in prims]
    # second pass: every point the swept gripper, inflated, or Q_clear's reach can meet
    corners = np.concatenate([s.corners() for s in swept])
    grow = m + p.clearance_ref_m
    pts, labels = _brute_in_box(scene, T_grasp, corners.min(axis=0) - grow,
                          np.array([*(corners.max(axis=0)[:2] + grow), p.tip_margin_m + p.clearance_ref_m]))
    own = own_of(pts, labels, depth)
    others = ~own
    # a finger out of view is checked against nothing: that verdict comes before any collision
    hit = _out_of_view(scene, T_grasp, prims[:2])
    if hit is None:
        hit = _first_hit([s.inflated(m, p.tip_margin_m) for s in swept], pts[others], labels[others], scene,
                         grasp_z_lo, p.min_collision_points)
    if hit is None and own.any():
        hit = _first_hit(swept, pts[own], labels[own], scene, grasp_z_lo, p.min_collision_points)
    if hit is None and target is not None:
        # another part between the jaws would be squeezed too
        between = gripper.closing_region(opening).contains(pts) & others
        if between.sum() >= p.min_collision_points:
            k = int(np.flatnonzero(between)[0])
            hit = {"part": "closing_region", "with": scene.label_name(int(labels[k])), "phase": "grasp",
                   "point_grasp_m": [float(v) for v in pts[k]]}
    res = collision.CheckResult(hit is None, None if hit is None else hit.pop("reason", "collision"), hit or {}, T_grasp,
                      collision.pregrasp(T_grasp, p.pre_grasp_distance_m), width, opening)
    res.surface_point_cam = T_grasp[:3, 3] - T_grasp[:3, 2] * depth
    if hit is None:
        # the surface under the fingertips is held off by tip_margin_m; Q_clear is about the
        # neighbours and walls beside the jaws and along the approach
        res.clearance_m = _clearance(swept, pts[others & (pts[:, 2] <= 0.0)])
    closing = gripper.closing_region(opening).contains(pts)
    if target is not None:
        obj_now = closing & (labels == target)
    else:
        obj_now = closing & (np.abs(pts[:, 2] + depth) <= p.top_band_m) & (labels != BIN_WALL)
    res.object_points_grasp = pts[obj_now] if res.ok else None  # kept for the feasible grasps only
    if res.ok and not obj_now.any():
        # the part seen between the open jaws is not between them once centred and lowered (a thin
        # ridge at the band's edge): there is nothing to squeeze
        return collision.CheckResult(False, "empty_grasp", {"what": "no part points between the fingers at the grasp"},
                           T_grasp, res.T_cam_from_pregrasp, width, opening)
    return res


@pytest.mark.parametrize("closing, part", [((1.0, 0.0, 0.0), "finger_2"), ((-1.0, 0.0, 0.0), "finger_1")])
def test_a_finger_beyond_the_image_is_out_of_view(closing, part):
    """The image ends at x = 0 on the right: the finger on the +x side is out of view, the space
    there unknown; with the whole box in view the same grasp is fine."""
    sc = box_scene()
    T = frame([0.0, 0.0, 0.77], closing)
    assert collision.check_parallel(sc, JAW, T, 1, P).ok
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    cut = GraspScene(sc.points_cam, sc.labels, sc.vertical_cam, K=K, image_shape=(480, 320))
    res = collision.check_parallel(cut, JAW, T, 1, P)
    assert (res.ok, res.reason, res.detail) == (False, "out_of_view", {"part": part})
    wide = GraspScene(sc.points_cam, sc.labels, sc.vertical_cam, K=K, image_shape=(480, 640))
    assert collision.check_parallel(wide, JAW, T, 1, P).ok


def test_out_of_view_comes_before_collision():
    """A part floating above the box meets the palm at the grasp: a collision where the camera
    sees both fingers; with one finger beyond the image the check stops at out_of_view (that
    finger is checked against nothing, so no collision test can clear the grasp), for the jaws as
    for the cup."""
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    sc = box_scene(extra=[(grid(-0.01, 0.01, -0.01, 0.01, 0.70), 2)])
    T = frame([0.0, 0.0, 0.77])
    views = {w: GraspScene(sc.points_cam, sc.labels, sc.vertical_cam, K=K, image_shape=(480, w)) for w in (320, 640)}
    seen = collision.check_parallel(views[640], JAW, T, 1, P)
    assert (seen.reason, seen.detail["part"], seen.detail["with"], seen.detail["phase"]) == \
        ("collision", "palm", "instance 1", "grasp")
    cut = collision.check_parallel(views[320], JAW, T, 1, P)
    assert (cut.reason, cut.detail) == ("out_of_view", {"part": "finger_2"})
    cup_seen = collision.check_suction(views[640], CUP, T, CUP.seal_tolerance_m, P, 1)
    assert (cup_seen.reason, cup_seen.detail["part"], cup_seen.detail["with"]) == ("collision", "cup", "instance 1")
    cup_cut = collision.check_suction(views[320], CUP, T, CUP.seal_tolerance_m, P, 1)
    assert (cup_cut.reason, cup_cut.detail) == ("out_of_view", {"part": "cup"})


def _out_of_view(scene, T, prims):
    """The numpy out-of-view test the kernels replaced: an `out_of_view` rejection naming the first
    primitive one of whose box corners projects outside the image or lies behind the camera."""
    if scene.K is None or scene.image_shape is None:
        return None
    for prim in prims:
        c = prim.corners() @ T[:3, :3].T + T[:3, 3]
        front = c[:, 2] > 1e-3
        c[:, 2] = np.where(front, c[:, 2], 1.0)
        uvw = c @ np.asarray(scene.K, np.float64).T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        h, w = scene.image_shape
        if not np.all(front & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)):
            return {"reason": "out_of_view", "part": prim.name}
    return None


def _first_hit(prims, pts, labels, scene,
               grasp_z_lo, min_points=1):
    """The first primitive with at least min_points points inside: which part, hit by which
    label (the deepest-in-approach of them, i.e. the first met), and whether on the approach."""
    for prim in prims:
        inside = prim.contains(pts)
        if inside.sum() >= max(min_points, 1):
            k = int(np.flatnonzero(inside)[np.argmin(pts[inside, 2])])
            phase = "approach" if pts[k, 2] < grasp_z_lo[prim.name] else "grasp"
            return {"part": prim.name, "with": scene.label_name(int(labels[k])), "phase": phase,
                    "point_grasp_m": [float(v) for v in pts[k]]}
    return None


def _clearance(prims, pts):
    if len(pts) == 0:
        return float("inf")
    return float(min(prim.distance(pts).min() for prim in prims))


def _reference_check_suction(scene, gripper, T_cam_from_contact, seal_tolerance_m, p, target=None):
    """The numpy check_suction the kernel replaced, on a brute-force crop in scene order (the oracle)."""
    m = p.safety_margin_m
    cup, body = gripper.primitives()
    others_cup = dataclasses.replace(cup, hi=(cup.hi[0], cup.hi[1], -(seal_tolerance_m + m)))
    own_cup = dataclasses.replace(cup, hi=(cup.hi[0], cup.hi[1], -max(2 * seal_tolerance_m, gripper.cup_height_m / 2)))
    grasp_z_lo = {pr.name: pr.lo[2] for pr in (cup, body)}
    reach = max(gripper.cup_diameter_m, gripper.body_diameter_m) / 2 + m + p.clearance_ref_m
    behind = gripper.cup_height_m + gripper.body_length_m + p.pre_grasp_distance_m + m + p.clearance_ref_m
    pts, labels = _brute_in_box(scene, T_cam_from_contact, np.array([-reach, -reach, -behind]),
                          np.array([reach, reach, seal_tolerance_m + m + p.clearance_ref_m]))
    own = labels == target if target is not None else np.zeros(len(pts), bool)
    swept_others = [pr.swept(p.pre_grasp_distance_m) for pr in (others_cup, body)]
    hit = _out_of_view(scene, T_cam_from_contact, [cup])  # first, as for the jaws
    if hit is None:
        hit = _first_hit([s.inflated(m) for s in swept_others], pts[~own], labels[~own], scene, grasp_z_lo,
                         p.min_collision_points)
    if hit is None and own.any():
        swept_own = [pr.swept(p.pre_grasp_distance_m) for pr in (own_cup, body)]
        hit = _first_hit(swept_own, pts[own], labels[own], scene, grasp_z_lo, p.min_collision_points)
    if hit is None and target is not None:
        # another part (or a wall) under the lip: the cup would straddle it
        under = (~own & (np.hypot(pts[:, 0], pts[:, 1]) <= cup.radius_m)
                 & (np.abs(pts[:, 2]) <= seal_tolerance_m + m))
        if under.sum() >= p.min_collision_points:
            k = int(np.flatnonzero(under)[0])
            hit = {"part": "cup_lip", "with": scene.label_name(int(labels[k])), "phase": "grasp",
                   "point_grasp_m": [float(v) for v in pts[k]]}
    res = collision.CheckResult(hit is None, None if hit is None else hit.pop("reason", "collision"), hit or {},
                      T_cam_from_contact.copy(), collision.pregrasp(T_cam_from_contact, p.pre_grasp_distance_m))
    res.surface_point_cam = T_cam_from_contact[:3, 3].copy()
    if hit is None:
        above = (pts[:, 2] < -(seal_tolerance_m + m)) & ~own
        res.clearance_m = _clearance(swept_others, pts[above])
    return res


def _cluttered_scene(rng):
    """The box, neighbours of other labels at random heights and offsets, sensor-like noise, and
    a wall: every verdict of the check occurs over a few hundred random candidates."""
    extra = []
    for lab in (2, 3, 4):
        cx, cy = rng.uniform(-0.08, 0.08, size=2)
        hx, hy = rng.uniform(0.01, 0.04, size=2)
        extra.append((grid(cx - hx, cx + hx, cy - hy, cy + hy, rng.uniform(0.74, 0.795)), lab))
    wall = np.concatenate([grid(0.09, 0.095, -0.1, 0.1, z) for z in np.arange(0.70, 0.80, 0.004)])
    extra.append((wall, BIN_WALL))
    sc = box_scene(extra=extra)
    pts = sc.points_cam + rng.normal(scale=0.0005, size=sc.points_cam.shape)
    return GraspScene(pts, sc.labels, sc.vertical_cam)


def _cut_by_the_image(sc, right_only=False):
    """The scene seen by a camera whose image is a band |x| <~ 0.02 m wide at the fingers' top
    (right_only: ends at x ~ 0 on the right, reaches far to the left), so that the grasps that
    pass every other test are out of view (finger_1 first, or finger_2 alone)."""
    cx, w = (120.0, 120) if right_only else (15.0, 30)
    K = np.array([[600.0, 0.0, cx], [0.0, 600.0, 90.0], [0.0, 0.0, 1.0]])
    return GraspScene(sc.points_cam, sc.labels, sc.vertical_cam, K=K, image_shape=(180, w))


@pytest.mark.parametrize("seed", range(4))
def test_check_parallel_matches_the_numpy_reference(seed):
    from binpick_cli.geometry import rotations

    rng = np.random.default_rng(seed)
    sc = _cluttered_scene(rng)
    scenes = (sc, _cut_by_the_image(sc), _cut_by_the_image(sc, right_only=True))
    params = [P, collision.CheckParams(min_collision_points=1, safety_margin_m=0.003),
              collision.CheckParams(grasp_depth_m=0.03, top_band_m=0.02)]
    reasons = set()
    for _ in range(150):
        T = frame([*rng.uniform(-0.06, 0.06, size=2), rng.uniform(0.765, 0.775)], (1.0, 0.0, 0.0))
        tilt = rng.normal(size=3)
        T[:3, :3] = rotations.matrix_from_axis_angle(tilt / np.linalg.norm(tilt), np.deg2rad(rng.uniform(0, 20))) \
            @ rotations.matrix_from_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, np.pi))
        target = None if rng.random() < 0.3 else 1
        p = params[int(rng.integers(len(params)))]
        for s in scenes:
            a, b = collision.check_parallel(s, JAW, T, target, p), _reference_check_parallel(s, JAW, T, target, p)
            reasons.add(a.reason)
            assert (a.ok, a.reason, sorted(a.detail)) == (b.ok, b.reason, sorted(b.detail))
            for key, va in a.detail.items():  # the oracle transforms by matmul: the last bits may differ
                if isinstance(va, str):
                    assert va == b.detail[key], key
                else:
                    np.testing.assert_allclose(va, b.detail[key], rtol=0, atol=1e-12, err_msg=key)
            for f in ("T_cam_from_grasp", "T_cam_from_pregrasp", "width_m", "opening_m", "clearance_m",
                      "object_points_grasp", "surface_point_cam"):
                va, vb = getattr(a, f), getattr(b, f)
                if va is None or vb is None:
                    assert va is None and vb is None, f
                else:
                    np.testing.assert_allclose(va, vb, rtol=0, atol=1e-12, err_msg=f)
    assert {None, "collision", "fingers_blocked", "empty_grasp", "out_of_view"} <= reasons, reasons


def test_check_suction_matches_the_numpy_reference():
    from binpick_cli.geometry import rotations

    rng = np.random.default_rng(0)
    reasons = set()
    for k in range(450):
        if k % 150 == 0:
            scenes = (_cluttered_scene(rng),)
            scenes += (_cut_by_the_image(scenes[0]),)
        T = frame([*rng.uniform(-0.06, 0.06, size=2), rng.uniform(0.766, 0.774)])
        tilt = rng.normal(size=3)
        T[:3, :3] = rotations.matrix_from_axis_angle(tilt / np.linalg.norm(tilt), np.deg2rad(rng.uniform(0, 20)))
        target = None if rng.random() < 0.3 else 1
        p = [P, collision.CheckParams(min_collision_points=1)][int(rng.integers(2))]
        for sc in scenes:
            a = collision.check_suction(sc, CUP, T, CUP.seal_tolerance_m, p, target)
            b = _reference_check_suction(sc, CUP, T, CUP.seal_tolerance_m, p, target)
            reasons.add((a.reason, a.detail.get("part")))
            assert (a.ok, a.reason, sorted(a.detail)) == (b.ok, b.reason, sorted(b.detail))
            for key, va in a.detail.items():
                if isinstance(va, str):
                    assert va == b.detail[key], key
                else:
                    np.testing.assert_allclose(va, b.detail[key], rtol=0, atol=1e-12, err_msg=key)
            np.testing.assert_allclose(a.clearance_m, b.clearance_m, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(a.T_cam_from_pregrasp, b.T_cam_from_pregrasp)
    assert {(None, None), ("collision", "cup"), ("collision", "cup_lip"), ("out_of_view", "cup")} <= reasons, reasons


def test_point_grid_of_far_flung_points_stays_small_and_exact():
    """A depth without a bin to crop it to can hold points metres apart: the grid coarsens its
    cells instead of allocating a cell array for the whole span, and its crops stay exact;
    non-finite points are refused."""
    from binpick_cli.grasp.scene import PointGrid

    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-0.1, 0.1, size=(2000, 3)) + [0, 0, 0.6], [[40.0, -30.0, 65.0]]])
    grid = PointGrid(pts)
    assert grid.cell_m > 0.02 and len(grid.starts) <= 8 * len(pts) + 4097
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.6]
    idx, q = grid.crop(T, np.full(3, -0.05), np.full(3, 0.05))
    want = np.flatnonzero(np.all(np.abs(pts - [0, 0, 0.6]) <= 0.05, axis=1))
    np.testing.assert_array_equal(idx, want)
    with pytest.raises(ValueError, match="finite"):
        PointGrid(np.array([[0.0, 0.0, np.nan]]))


def _reference_voxel_downsample(points, labels, voxel_size_m):
    """The numpy voxel_downsample that scene._voxel_means replaced (np.unique on one key per
    voxel and label, means by np.bincount)."""
    ijk = np.floor(points / voxel_size_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    lab = labels.astype(np.int64) - int(labels.min())
    key = ((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]) * (int(lab.max()) + 1) + lab
    uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    mean = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(uniq)) for k in range(3)], axis=1)
    return mean / counts[:, None], labels[first].astype(np.int32)


@pytest.mark.parametrize("seed", range(4))
def test_voxel_downsample_and_cell_order_match_numpy(seed):
    """The compiled voxel means (radix-sorted keys) and the grid's counting sort against the numpy
    code they replaced: the same points, bit for bit, in the same order."""
    from binpick_cli.grasp.scene import PointGrid

    rng = np.random.default_rng(seed)
    n = [50, 3000, 40000, 7][seed]
    pts = rng.uniform([-0.3, -0.2, 0.4], [0.3, 0.2, 1.2], size=(n, 3))
    if seed == 1:
        pts = np.round(pts, 3)  # many points on voxel boundaries and in the same voxel
    labels = rng.integers(-1, 30, size=n).astype(np.int32)
    for voxel in (0.004, 0.0005, 0.05):
        got, got_lab = voxel_downsample(pts, labels, voxel)
        want, want_lab = _reference_voxel_downsample(pts, labels, voxel)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got_lab, want_lab)
    grid = PointGrid(pts, cell_m=0.02)
    ijk = np.floor((pts - pts.min(axis=0)) / grid.cell_m).astype(np.int64)
    flat = (ijk[:, 0] * grid.dims[1] + ijk[:, 1]) * grid.dims[2] + ijk[:, 2]
    order = np.argsort(flat, kind="stable")
    np.testing.assert_array_equal(grid.order, order)
    np.testing.assert_array_equal(grid.starts, np.searchsorted(flat[order], np.arange(int(np.prod(grid.dims)) + 1)))
    np.testing.assert_array_equal(grid.arrays[1], pts[order])


def test_label_image_and_instance_points_on_the_mask_boxes():
    """Masks' bounding boxes (observation.mask_box) change nothing but the pixels visited."""
    from binpick_cli.grasp.scene import label_image
    from binpick_cli.pose.observation import View, instance_points, mask_box

    rng = np.random.default_rng(5)
    shape = (60, 80)
    masks = []
    for _ in range(6):
        m = np.zeros(shape, bool)
        r, c = rng.integers(0, 50), rng.integers(0, 70)
        m[r:r + rng.integers(1, 15), c:c + rng.integers(1, 15)] = True
        m &= rng.random(shape) < 0.8
        masks.append(m)
    masks.append(np.zeros(shape, bool))
    boxes = [mask_box(m) for m in masks]
    for m, (r0, r1, c0, c1) in zip(masks, boxes):
        rows, cols = np.nonzero(m)
        assert (r0, r1, c0, c1) == ((rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) if len(rows) else (0, 0, 0, 0))
    np.testing.assert_array_equal(label_image(masks, shape, boxes), label_image(masks, shape))
    depth = rng.uniform(0.5, 0.9, shape).astype(np.float32)
    depth[rng.random(shape) < 0.1] = 0.0
    view = View(np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]), np.zeros(5), depth)
    for m, b in zip(masks, boxes):
        for a, w in zip(instance_points(view, m, b), instance_points(view, m)):
            np.testing.assert_array_equal(a, w)


@pytest.mark.parametrize("dist", [np.zeros(5), np.array([-0.1, 0.02, 0.001, -0.002, 0.0])])
def test_instance_points_equal_the_numpy_reference(dist):
    """The compiled mask pass (instance_points, depth_points) against the numpy code it replaced
    (nonzero over the valid pixels, pixel_rays, rays times depth): the same pixels in the same
    order, the same bits; missing and non-finite depths dropped, with lens distortion too."""
    from binpick_cli.pose.observation import View, depth_points, instance_points, pixel_rays

    rng = np.random.default_rng(9)
    depth = rng.uniform(0.4, 1.0, size=(48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    depth[rng.random(depth.shape) < 0.02] = np.nan
    mask = rng.random(depth.shape) < 0.4
    view = View(np.array([[60.0, 0, 31.3], [0, 61.0, 24.7], [0, 0, 1]]), dist, depth)
    rows, cols = np.nonzero(mask & np.isfinite(depth) & (depth > 0))
    rays = pixel_rays(view, np.stack([cols, rows], axis=1))
    pts, rc, got_rays = instance_points(view, mask)
    np.testing.assert_array_equal(rc, np.stack([rows, cols], axis=1))
    np.testing.assert_array_equal(got_rays, rays)
    np.testing.assert_array_equal(pts, rays * depth[rows, cols].astype(np.float64)[:, None])
    assert len(pts) > 100
    # every step-th pixel of every step-th row, whatever the masks (the scene's de-projection)
    for step in (1, 2, 3):
        sub = depth[::step, ::step]
        rows, cols = np.nonzero(np.isfinite(sub) & (sub > 0))
        rows, cols = rows * step, cols * step
        rays = pixel_rays(view, np.stack([cols, rows], axis=1))
        pts, rc, got_rays = depth_points(view, step)
        np.testing.assert_array_equal(rc, np.stack([rows, cols], axis=1))
        np.testing.assert_array_equal(got_rays, rays)
        np.testing.assert_array_equal(pts, rays * depth[rows, cols].astype(np.float64)[:, None])


def test_ties_go_to_the_lowest_scene_index():
    """Points at exactly the same depth, of different labels: the blocking point under a finger and
    the point a collision reports are the first of them in scene order, wherever the unsorted crops
    find them."""
    p1 = dataclasses.replace(P, min_collision_points=1)
    # two single points of labels 2 and 3 side by side under the +y finger, 2 mm below the top
    a, b = np.array([[0.0, 0.0255, 0.772]]), np.array([[0.0005, 0.0255, 0.772]])
    for first, second, want in ((a, b, "instance 1"), (b, a, "instance 1")):
        res = collision.check_parallel(box_scene(extra=[(first, 2), (second, 3)]), JAW,
                                       frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, p1)
        assert res.reason == "fingers_blocked" and res.detail["with"] == want, res.detail
    # two points of labels 2 and 3 at the same depth inside the palm (its width runs along y here)
    pa, pb = np.array([[0.0, 0.05, 0.70]]), np.array([[0.0, -0.05, 0.70]])
    for first, second, want, at_x in ((2, 3, "instance 1", 0.05), (3, 2, "instance 2", 0.05)):
        res = collision.check_parallel(box_scene(extra=[(pa, first), (pb, second)]), JAW,
                                       frame([0.0, 0.0, 0.77], (0, 1, 0)), 1, p1)
        assert res.reason == "collision" and res.detail["part"] == "palm", res.detail
        assert res.detail["with"] == want and res.detail["point_grasp_m"][0] == pytest.approx(at_x)


def test_a_target_without_points_is_an_empty_grasp():
    sc = box_scene()
    assert len(sc.label_grid(7).points) == 0
    res = collision.check_parallel(sc, JAW, frame([0.0, 0.0, 0.77], (0, 1, 0)), 7, P)
    assert not res.ok and res.reason == "empty_grasp"


def _top_down_frames(rng, n):
    """n (n,4,4) top-down surface frames over _cluttered_scene's parts, each turned about its
    approach by a random angle."""
    from binpick_cli.geometry import rotations

    Ts = []
    for _ in range(n):
        T = frame([*rng.uniform(-0.06, 0.06, size=2), rng.uniform(0.765, 0.775)])
        T[:3, :3] = rotations.matrix_from_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, np.pi))
        Ts.append(T)
    return np.array(Ts)


def test_batched_checks_equal_one_at_a_time():
    """check_parallel_many / check_suction_many over a batch give, candidate for candidate, what
    one call each gives (the batch runs on every core into shared output arrays)."""
    rng = np.random.default_rng(7)
    plain = _cluttered_scene(rng)
    Ts = _top_down_frames(rng, 120)
    feasible = 0
    for sc, target in ((plain, 1), (plain, None), (_cut_by_the_image(plain, right_only=True), 1)):
        many = collision.check_parallel_many(sc, JAW, Ts, target, P, with_points=True)
        cups = collision.check_suction_many(sc, CUP, Ts, CUP.seal_tolerance_m, P, target)
        assert len({r.reason for r in many}) >= 3 and len({r.reason for r in cups}) >= 2
        feasible += sum(r.ok for r in many) + sum(r.ok for r in cups)
        # without the points: the same verdicts and figures, no points
        for a, b in zip(many, collision.check_parallel_many(sc, JAW, Ts, target, P)):
            assert (a.ok, a.reason, a.detail, a.width_m, a.clearance_m) == (b.ok, b.reason, b.detail, b.width_m,
                                                                               b.clearance_m)
            assert b.object_points_grasp is None and (a.object_points_grasp is not None) == a.ok
        for T, a, c in zip(Ts, many, cups):
            for x, y in ((a, collision.check_parallel(sc, JAW, T, target, P)),
                         (c, collision.check_suction(sc, CUP, T, CUP.seal_tolerance_m, P, target))):
                assert (x.ok, x.reason, x.detail) == (y.ok, y.reason, y.detail)
                for f in ("T_cam_from_grasp", "T_cam_from_pregrasp", "width_m", "opening_m", "clearance_m",
                          "object_points_grasp", "surface_point_cam"):
                    va, vb = getattr(x, f), getattr(y, f)
                    assert (va is None) == (vb is None), f
                    if va is not None:
                        np.testing.assert_array_equal(va, vb, err_msg=f)
    assert feasible >= 10
    assert collision.check_parallel_many(sc, JAW, np.zeros((0, 4, 4)), 1, P) == []


def test_batch_rejections_are_what_the_check_results_say():
    """check_parallel_batch's rejection(i), which rank-grasps records without building a
    CheckResult, is the reason, detail and width of check_parallel_many's result i; None exactly
    for the feasible ones. Also for a scene without points (every candidate an empty grasp)."""
    from binpick_cli.grasp.scene import GraspScene

    rng = np.random.default_rng(11)
    plain = _cluttered_scene(rng)
    Ts = _top_down_frames(rng, 120)
    empty = GraspScene(np.zeros((0, 3)), np.zeros(0, np.int32), np.array([0.0, 0.0, 1.0]))
    reasons = set()
    for sc, target in ((plain, 1), (plain, None), (_cut_by_the_image(plain, right_only=True), 1), (empty, 1)):
        checks = collision.check_parallel_batch(sc, JAW, Ts, target, P)
        results = collision.check_parallel_many(sc, JAW, Ts, target, P)
        assert len(checks) == len(results) == len(Ts)
        for i, res in enumerate(results):
            rej = checks.rejection(i)
            if res.ok:
                assert rej is None
            else:
                assert rej == (res.reason, res.detail, res.width_m)
                reasons.add(res.reason)
    assert {"empty_grasp", "collision", "out_of_view"} <= reasons and len(reasons) >= 4


def test_kernels_give_the_same_results_on_one_thread_as_on_every_core():
    """The prange kernels (jaw and cup checks, seals, normals) write only their own iteration's
    outputs: one numba thread and all of them give identical results."""
    import numba

    from binpick_cli.grasp import surface

    rng = np.random.default_rng(11)
    sc = _cluttered_scene(rng)
    Ts = _top_down_frames(rng, 80)

    def run():
        jaws = collision.check_parallel_many(sc, JAW, Ts, 1, P, with_points=True)
        cups = collision.check_suction_many(sc, CUP, Ts, CUP.seal_tolerance_m, P, 1)
        seals = surface.suction_seals(sc.points_cam, Ts, 0.015, 0.004, 30.0)
        normals = surface.point_normals(sc.points_cam, 0.012)
        return ([(r.ok, r.reason, r.detail, r.clearance_m, None if r.T_cam_from_grasp is None else r.T_cam_from_grasp.tolist())
                 for r in jaws + cups],
                [(s.ok, s.reason, s.max_deviation_m, s.tilt_deg, s.normal_cam.tolist(), s.coverage) for s in seals],
                normals)

    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = run()
    finally:
        numba.set_num_threads(n)
    every = run()
    assert one[0] == every[0] and one[1] == every[1]
    np.testing.assert_array_equal(one[2], every[2])
    assert sum(ok for ok, *_ in one[0]) >= 5


def test_nth_point_by_depth_then_scene_index():
    """The free depth's blocking point: the nth by depth, ties by scene index, as the stable sort
    of the scene-ordered points it replaced picks it (many ties included)."""
    rng = np.random.default_rng(4)
    for _ in range(500):
        n = int(rng.integers(1, 40))
        zs = rng.choice([0.001, 0.002, 0.003], size=n) if rng.random() < 0.5 else rng.uniform(0, 0.02, size=n)
        ks = rng.permutation(1000)[:n].astype(np.int64)
        nth = int(rng.integers(0, n))
        by_index = np.argsort(ks)
        want = by_index[np.argsort(zs[by_index], kind="mergesort")[nth]]
        assert collision._nth_by_depth(zs, ks, nth) == want


def test_label_grid_holds_the_labels_points_in_scene_order():
    rng = np.random.default_rng(8)
    pts = rng.uniform(-0.1, 0.1, size=(3000, 3)) + [0, 0, 0.7]
    labels = rng.integers(-1, 12, size=3000).astype(np.int32)
    sc = GraspScene(pts, labels, np.array([0.0, 0.0, 1.0]))
    for lab in (5, -1, 0, 11, 40, 3):  # 40: no such label
        np.testing.assert_array_equal(sc.label_grid(lab).points, pts[labels == lab].reshape(-1, 3))


def test_check_results_do_not_alias_the_callers_frames():
    """A caller that reuses its frame buffer does not change the results it already holds."""
    sc = box_scene()
    T = frame([0.0, 0.0, 0.77])
    res = collision.check_suction_many(sc, CUP, T[None], CUP.seal_tolerance_m, P, 1)[0]
    jaw = collision.check_parallel_many(sc, JAW, T[None], 1, P)[0]
    kept = res.T_cam_from_grasp.copy(), jaw.T_cam_from_grasp.copy()
    T[:3, 3] = 99.0
    np.testing.assert_array_equal(res.T_cam_from_grasp, kept[0])
    np.testing.assert_array_equal(jaw.T_cam_from_grasp, kept[1])


def test_instance_points_clip_a_box_past_the_image():
    from binpick_cli.pose.observation import View, instance_points

    depth = np.full((20, 30), 0.5, np.float32)
    mask = np.zeros((20, 30), bool)
    mask[15:, 25:] = True
    view = View(np.array([[50.0, 0, 15], [0, 50.0, 10], [0, 0, 1]]), np.zeros(5), depth)
    for a, b in zip(instance_points(view, mask, (10, 40, 20, 60)), instance_points(view, mask)):
        np.testing.assert_array_equal(a, b)
