"""Geometry conventions pinned with hand-computed golden matrices (DESIGN.md section 4).

T_<dst>_from_<src>: p_dst = T_dst_from_src @ p_src; compose() multiplies left to right; quaternions
carry their order in the name; the camera is OpenCV's optical frame with pixel centres at integers.
"""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.geometry import camera, rotations, transforms

S = np.sqrt(0.5)

# Rz(+90 deg) with translation [1, 2, 3]: T_a_from_b
A = np.array([[0.0, -1.0, 0.0, 1.0],
              [1.0, 0.0, 0.0, 2.0],
              [0.0, 0.0, 1.0, 3.0],
              [0.0, 0.0, 0.0, 1.0]])
# Rx(+90 deg) with translation [0, 0, 1]: T_b_from_c
B = np.array([[1.0, 0.0, 0.0, 0.0],
              [0.0, 0.0, -1.0, 0.0],
              [0.0, 1.0, 0.0, 1.0],
              [0.0, 0.0, 0.0, 1.0]])
# A @ B by hand: R = Rz Rx, t = Rz [0,0,1] + [1,2,3] = [1, 2, 4]
AB = np.array([[0.0, 0.0, 1.0, 1.0],
               [1.0, 0.0, 0.0, 2.0],
               [0.0, 1.0, 0.0, 4.0],
               [0.0, 0.0, 0.0, 1.0]])
# B @ A by hand: R = Rx Rz, t = Rx [1,2,3] + [0,0,1] = [1, -3, 3]
BA = np.array([[0.0, -1.0, 0.0, 1.0],
               [0.0, 0.0, -1.0, -3.0],
               [1.0, 0.0, 0.0, 3.0],
               [0.0, 0.0, 0.0, 1.0]])
# inverse of A by hand: R^T, -R^T t = -[2, -1, 3]
A_INV = np.array([[0.0, 1.0, 0.0, -2.0],
                  [-1.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, 1.0, -3.0],
                  [0.0, 0.0, 0.0, 1.0]])

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
RX90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# ---------------------------------------------------------------- transforms


def test_make_T_builds_the_golden_poses():
    np.testing.assert_array_equal(transforms.make_T(RZ90, [1, 2, 3]), A)
    np.testing.assert_array_equal(transforms.make_T(RX90, np.array([[0], [0], [1]])), B)
    np.testing.assert_array_equal(transforms.make_T(), np.eye(4))
    T = transforms.translation([0.1, -0.2, 0.3])
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    np.testing.assert_array_equal(T[:3, 3], [0.1, -0.2, 0.3])
    assert T.dtype == np.float64


def test_compose_golden_non_commuting():
    np.testing.assert_allclose(transforms.compose(A, B), AB, atol=1e-15)
    np.testing.assert_allclose(transforms.compose(B, A), BA, atol=1e-15)
    assert not np.allclose(transforms.compose(A, B), transforms.compose(B, A))


def test_compose_is_left_to_right_and_cancels_inner_names():
    # T_a_from_c = T_a_from_b @ T_b_from_c: a point in c reaches a through b
    p_c = np.array([1.0, 0.0, 0.0])
    p_b = transforms.apply(B, p_c)
    np.testing.assert_allclose(p_b, [1.0, 0.0, 1.0], atol=1e-15)
    p_a = transforms.apply(A, p_b)
    np.testing.assert_allclose(p_a, [1.0, 3.0, 4.0], atol=1e-15)
    np.testing.assert_allclose(transforms.apply(transforms.compose(A, B), p_c), p_a, atol=1e-15)
    # three factors, and none at all
    np.testing.assert_allclose(transforms.compose(A, B, A_INV), AB @ A_INV, atol=1e-15)
    np.testing.assert_array_equal(transforms.compose(), np.eye(4))


def test_invert_golden_and_exact():
    np.testing.assert_allclose(transforms.invert(A), A_INV, atol=1e-15)
    np.testing.assert_allclose(transforms.invert(A) @ A, np.eye(4), atol=1e-15)
    np.testing.assert_allclose(A @ transforms.invert(A), np.eye(4), atol=1e-15)
    # (A B)^-1 = B^-1 A^-1
    np.testing.assert_allclose(transforms.invert(AB), transforms.invert(B) @ transforms.invert(A), atol=1e-15)
    rng = np.random.default_rng(3)
    T = transforms.make_T(rotations.random_rotation(rng), rng.normal(size=3))
    Ti = transforms.invert(T)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(Ti[3], [0, 0, 0, 1])
    # the rotation block is exactly the transpose (no numerical matrix inverse)
    np.testing.assert_array_equal(Ti[:3, :3], T[:3, :3].T)


def test_invert_batched():
    Ts = np.stack([A, B, AB])
    out = transforms.invert(Ts)
    assert out.shape == (3, 4, 4)
    for T, Ti in zip(Ts, out):
        np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-14)


def test_apply_points_and_rotate_vectors():
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(transforms.apply(A, pts), [[1, 3, 3], [0, 2, 3], [1, 2, 3]], atol=1e-15)
    # a single point (3,) stays (3,)
    assert transforms.apply(A, [0.0, 0.0, 0.0]).shape == (3,)
    # direction vectors ignore the translation
    np.testing.assert_allclose(transforms.rotate(A, pts), [[0, 1, 0], [-1, 0, 0], [0, 0, 0]], atol=1e-15)
    # apply and invert undo each other
    np.testing.assert_allclose(transforms.apply(transforms.invert(A), transforms.apply(A, pts)), pts, atol=1e-15)


def test_is_rigid():
    assert transforms.is_rigid(A) and transforms.is_rigid(AB)
    reflection = np.diag([1.0, 1.0, -1.0, 1.0])
    assert not transforms.is_rigid(reflection)
    assert not transforms.is_rigid(np.diag([2.0, 1.0, 1.0, 1.0]))
    bad_row = A.copy()
    bad_row[3, 0] = 0.5
    assert not transforms.is_rigid(bad_row)
    assert not transforms.is_rigid(np.eye(3))
    nan = A.copy()
    nan[0, 3] = np.nan
    assert not transforms.is_rigid(nan)


# ---------------------------------------------------------------- rotations


def test_quaternion_xyzw_literal_90deg_about_z():
    q_xyzw = [0.0, 0.0, S, S]
    np.testing.assert_allclose(rotations.matrix_from_quat_xyzw(q_xyzw), RZ90, atol=1e-15)
    np.testing.assert_allclose(rotations.quat_xyzw_from_matrix(RZ90), q_xyzw, atol=1e-15)
    # the same numbers read as wxyz are a different rotation (180 deg about [0, 1, 1]/sqrt2)
    R_other = rotations.matrix_from_quat_wxyz(q_xyzw)
    assert not np.allclose(R_other, RZ90)
    np.testing.assert_allclose(R_other, [[-1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-15)


def test_quaternion_wxyz_literal():
    q_wxyz = [S, 0.0, 0.0, S]
    np.testing.assert_allclose(rotations.matrix_from_quat_wxyz(q_wxyz), RZ90, atol=1e-15)
    np.testing.assert_allclose(rotations.quat_wxyz_from_matrix(RZ90), q_wxyz, atol=1e-15)
    # 90 deg about x: xyzw [s, 0, 0, s], wxyz [s, s, 0, 0]
    np.testing.assert_allclose(rotations.matrix_from_quat_xyzw([S, 0, 0, S]), RX90, atol=1e-15)
    np.testing.assert_allclose(rotations.matrix_from_quat_wxyz([S, S, 0, 0]), RX90, atol=1e-15)
    np.testing.assert_allclose(rotations.quat_wxyz_from_matrix(RX90), [S, S, 0, 0], atol=1e-15)


def test_quaternion_sign_is_canonical_and_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = rotations.random_rotation(rng)
        q = rotations.quat_xyzw_from_matrix(R)
        assert q[3] >= 0
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(rotations.matrix_from_quat_xyzw(q), R, atol=1e-12)
        np.testing.assert_allclose(rotations.matrix_from_quat_xyzw(-q), R, atol=1e-12)
        qw = rotations.quat_wxyz_from_matrix(R)
        np.testing.assert_allclose(qw, [q[3], q[0], q[1], q[2]], atol=1e-15)
        np.testing.assert_allclose(rotations.matrix_from_quat_wxyz(qw), R, atol=1e-12)
    # a rotation whose scipy quaternion may come out with w < 0: 270 deg about z
    R270 = RZ90.T
    q = rotations.quat_xyzw_from_matrix(R270)
    np.testing.assert_allclose(q, [0, 0, -S, S], atol=1e-15)


def test_rotvec_literal_and_round_trip():
    np.testing.assert_allclose(rotations.matrix_from_rotvec([0, 0, np.pi / 2]), RZ90, atol=1e-15)
    np.testing.assert_allclose(rotations.rotvec_from_matrix(RX90), [np.pi / 2, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rotations.matrix_from_axis_angle([0, 0, 5.0], np.pi / 2), RZ90, atol=1e-15)
    rng = np.random.default_rng(1)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        rv = axis * rng.uniform(0.01, np.pi - 0.01)
        np.testing.assert_allclose(rotations.rotvec_from_matrix(rotations.matrix_from_rotvec(rv)), rv, atol=1e-10)


def test_random_rotation_is_deterministic_and_proper():
    R1 = rotations.random_rotation(np.random.default_rng(42))
    R2 = rotations.random_rotation(np.random.default_rng(42))
    np.testing.assert_array_equal(R1, R2)
    assert not np.allclose(R1, rotations.random_rotation(np.random.default_rng(43)))
    np.testing.assert_allclose(R1.T @ R1, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R1) - 1) < 1e-12


def test_angle_between():
    assert rotations.angle_between_rad(np.eye(3), RZ90) == pytest.approx(np.pi / 2, abs=1e-12)
    assert rotations.angle_between_rad(RZ90, RZ90) == pytest.approx(0.0, abs=1e-7)
    assert rotations.angle_between_rad(np.eye(3), np.diag([1.0, -1.0, -1.0])) == pytest.approx(np.pi, abs=1e-12)
    assert rotations.angle_between_rad(RZ90, RX90) == pytest.approx(2 * np.pi / 3, abs=1e-12)


def test_look_at_literal():
    # camera 1 m above the origin looking down, world y up in the image means camera y = -world y
    R = rotations.look_at_matrix([0, 0, 1], [0, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(R, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-15)


def test_look_at_general_is_proper_and_points_at_target():
    rng = np.random.default_rng(7)
    K = camera.make_K(600, 600, 320, 240)
    for _ in range(10):
        eye = rng.normal(size=3)
        target = rng.normal(size=3) * 0.2
        up = np.array([0.0, 0.0, 1.0])
        R = rotations.look_at_matrix(eye, target, up)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1) < 1e-12
        d = (target - eye) / np.linalg.norm(target - eye)
        np.testing.assert_allclose(R[:, 2], d, atol=1e-12)
        assert np.dot(R[:, 1], up) < 0  # image down is world down
        assert abs(np.dot(R[:, 1], d)) < 1e-12
        # the target projects onto the principal point
        T_world_from_cam = transforms.make_T(R, eye)
        uv, z = camera.project_T(K, transforms.invert(T_world_from_cam), target[None])
        np.testing.assert_allclose(uv[0], [320, 240], atol=1e-9)
        assert z[0] == pytest.approx(np.linalg.norm(target - eye))


def test_look_at_rejects_parallel_up():
    with pytest.raises(ValueError):
        rotations.look_at_matrix([0, 0, 1], [0, 0, 0], [0, 0, 1])


# ---------------------------------------------------------------- camera

K = camera.make_K(500.0, 510.0, 320.0, 240.0)


def test_make_K_and_project_literal():
    np.testing.assert_array_equal(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 2.0], [-0.5, 0.25, 0.5]])
    # u = fx x / z + cx, v = fy y / z + cy
    np.testing.assert_allclose(camera.project(K, pts), [[320, 240], [345, 189], [-180, 495]], atol=1e-12)


def test_project_T_uses_the_transform():
    T_cam_from_obj = transforms.make_T(RZ90, [0.0, 0.0, 2.0])
    uv, z = camera.project_T(K, T_cam_from_obj, np.array([[0.1, 0.0, 0.0]]))
    # Rz90 [0.1, 0, 0] = [0, 0.1, 0], + [0, 0, 2]
    np.testing.assert_allclose(uv, [[320, 240 + 510 * 0.05]], atol=1e-12)
    np.testing.assert_allclose(z, [2.0])


def test_project_back_project_round_trip():
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0.3, 2.0, 50)])
    uv = camera.project(K, pts)
    np.testing.assert_allclose(camera.back_project(K, uv, pts[:, 2]), pts, atol=1e-12)
    # and the other way, from pixels
    uv0 = np.array([[0.0, 0.0], [639.0, 479.0], [10.5, 200.25]])
    z0 = np.array([1.0, 0.5, 2.0])
    np.testing.assert_allclose(camera.project(K, camera.back_project(K, uv0, z0)), uv0, atol=1e-10)
    # the principal point is on the optical axis
    np.testing.assert_allclose(camera.back_project(K, np.array([[320.0, 240.0]]), np.array([1.5])), [[0, 0, 1.5]])


def test_depth_to_points():
    Ks = camera.make_K(2.0, 4.0, 1.0, 0.5)
    depth = np.array([[1.0, 0.0, 2.0],
                      [0.0, 3.0, 0.0]], dtype=np.float32)
    pts, idx = camera.depth_to_points(Ks, depth)
    np.testing.assert_array_equal(idx, [[0, 0], [0, 2], [1, 1]])  # (row, col), row-major order
    # x = (col - cx) / fx z, y = (row - cy) / fy z
    np.testing.assert_allclose(pts, [[(0 - 1) / 2 * 1, (0 - 0.5) / 4 * 1, 1],
                                     [(2 - 1) / 2 * 2, (0 - 0.5) / 4 * 2, 2],
                                     [(1 - 1) / 2 * 3, (1 - 0.5) / 4 * 3, 3]], atol=1e-7)
    mask = np.array([[False, True, True], [True, True, True]])
    pts_m, idx_m = camera.depth_to_points(Ks, depth, mask)
    np.testing.assert_array_equal(idx_m, [[0, 2], [1, 1]])
    np.testing.assert_allclose(pts_m, pts[1:], atol=1e-7)
    # every point projects back to its own pixel (col, row)
    np.testing.assert_allclose(camera.project(Ks, pts), idx[:, ::-1], atol=1e-6)


def test_depth_to_points_empty():
    pts, idx = camera.depth_to_points(K, np.zeros((3, 4), dtype=np.float32))
    assert pts.shape == (0, 3) and idx.shape == (0, 2)


def test_scale_K_literal_pixel_centre_convention():
    K0 = camera.make_K(600.0, 600.0, 319.5, 239.5)  # exact centre of a 640x480 image
    K1 = camera.scale_K(K0, 0.5, 0.5)
    # fx' = 300; c' = (c + 0.5) s - 0.5 = 159.5, 119.5: the exact centre of 320x240
    np.testing.assert_allclose(K1, [[300, 0, 159.5], [0, 300, 119.5], [0, 0, 1]], atol=1e-12)
    K2 = camera.scale_K(camera.make_K(100.0, 200.0, 10.0, 20.0), 2.0, 3.0)
    # (10 + 0.5) 2 - 0.5 = 20.5; (20 + 0.5) 3 - 0.5 = 61
    np.testing.assert_allclose(K2, [[200, 0, 20.5], [0, 600, 61.0], [0, 0, 1]], atol=1e-12)
    # the input is not modified
    np.testing.assert_array_equal(K0, camera.make_K(600.0, 600.0, 319.5, 239.5))


def test_scale_K_matches_resized_pixel_coordinates():
    # a pixel coordinate u in the original image is (u + 0.5) s - 0.5 in the resized one
    sx, sy = 0.75, 1.5
    pts = np.array([[0.1, 0.05, 1.0], [-0.2, 0.1, 0.7]])
    uv = camera.project(K, pts)
    uv_scaled = camera.project(camera.scale_K(K, sx, sy), pts)
    np.testing.assert_allclose(uv_scaled[:, 0], (uv[:, 0] + 0.5) * sx - 0.5, atol=1e-10)
    np.testing.assert_allclose(uv_scaled[:, 1], (uv[:, 1] + 0.5) * sy - 0.5, atol=1e-10)


def test_cross_is_numpys_cross_bit_for_bit():
    from binpick_cli.geometry.transforms import cross

    rng = np.random.default_rng(0)
    for sa, sb in [((3,), (3,)), ((50, 3), (50, 3)), ((3,), (40, 3)), ((7, 5, 3), (5, 3)), ((2, 3), (3,))]:
        a, b = rng.normal(size=sa), rng.normal(size=sb)
        np.testing.assert_array_equal(cross(a, b), np.cross(a, b))
