"""Collision checks of grasp/collision.py on point-cloud scenes built in code with exact geometry.

Camera looks straight down (z forward = down); the floor at z = 0.80 m; a box of 60 x 40 mm
footprint and 30 mm height stands on it, its top at z = 0.77 m centred on the optical axis."""

import numpy as np
import pytest

from binpick_cli.grasp import collision
from binpick_cli.grasp.gripper import ParallelJaw, Primitive, Suction
from binpick_cli.grasp.scene import BACKGROUND, BIN_WALL, GraspScene, voxel_downsample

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


def test_in_box_of_an_empty_scene():
    sc = GraspScene(np.zeros((0, 3)), np.zeros(0, np.int32), np.array([0.0, 0.0, 1.0]))
    q, lab = sc.in_box(np.eye(4), -np.ones(3), np.ones(3))
    assert q.shape == (0, 3) and lab.shape == (0,)
