"""geometry/pose_errors: hand-computed translation, rotation, normal, ADD, ADD-S, MSSD, MSPD, the
accuracy-threshold AUC and bop_toolkit's greedy matching."""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.geometry import pose_errors as pe
from binpick_cli.geometry.rotations import matrix_from_axis_angle


def T_of(R=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot(axis, deg) -> np.ndarray:
    return matrix_from_axis_angle(np.asarray(axis, float), np.radians(deg))


# a 0.1 x 0.06 x 0.02 m box: its 8 corners, symmetric under half turns about x, y and z
CORNERS = np.array([[sx * 0.05, sy * 0.03, sz * 0.01] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
HALF_TURN_Z = T_of(rot([0, 0, 1], 180))
HALF_TURN_X = T_of(rot([1, 0, 0], 180))
GT = T_of(rot([0.3, -0.2, 0.9], 40), (0.05, -0.02, 0.6))


def test_translation_error_is_the_distance_of_the_origins():
    assert pe.translation_error(GT @ T_of(t=(0.003, 0.004, 0)), GT) == pytest.approx(0.005, abs=1e-12)
    assert pe.translation_error(T_of(t=(0, 0, 1)), T_of(rot([0, 0, 1], 90), (0, 0, 1))) == 0.0


@pytest.mark.parametrize("deg", [10.0, 0.001, 90.0, 179.5])
def test_rotation_error_of_a_known_turn_about_z(deg):
    est = GT @ T_of(rot([0, 0, 1], deg))
    assert pe.rotation_error_deg(est, GT) == pytest.approx(deg, abs=1e-9)
    assert pe.rotation_error_deg(GT, est) == pytest.approx(deg, abs=1e-9)


def test_symmetric_rotation_error_takes_the_best_symmetry():
    syms = pe.symmetry_transforms([HALF_TURN_Z])
    flipped = GT @ HALF_TURN_Z @ T_of(rot([0, 0, 1], 10))  # 190 deg from GT, 10 deg from its symmetric twin
    assert pe.rotation_error_deg(flipped, GT) == pytest.approx(170.0, abs=1e-9)
    assert pe.symmetric_rotation_error_deg(flipped, GT, syms) == pytest.approx(10.0, abs=1e-9)
    assert pe.symmetric_rotation_error_deg(flipped, GT, None) == pytest.approx(170.0, abs=1e-9)


def test_normal_error():
    n = np.array([0.0, 0.0, 1.0])
    # a turn about the normal itself leaves it in place; a 30 deg tilt moves it by 30 deg
    assert pe.normal_error_deg(GT @ T_of(rot([0, 0, 1], 70)), GT, n) == pytest.approx(0.0, abs=1e-6)
    assert pe.normal_error_deg(GT @ T_of(rot([1, 0, 0], 30)), GT, n) == pytest.approx(30.0, abs=1e-9)
    # upside down: 180 deg, unless the half turn about x is a symmetry of the part
    upside = GT @ HALF_TURN_X
    assert pe.normal_error_deg(upside, GT, n) == pytest.approx(180.0, abs=1e-9)
    assert pe.normal_error_deg(upside, GT, n, pe.symmetry_transforms([HALF_TURN_X])) == pytest.approx(0.0, abs=1e-6)


def test_add_of_a_pure_translation_is_its_length():
    d = np.array([0.01, -0.02, 0.02])
    est = T_of(GT[:3, :3], GT[:3, 3] + d)
    assert pe.add(est, GT, CORNERS) == pytest.approx(0.03, abs=1e-12)
    assert pe.mssd(est, GT, CORNERS) == pytest.approx(0.03, abs=1e-12)


def test_adds_of_a_symmetric_flip_is_zero_while_add_is_not():
    est = GT @ HALF_TURN_Z
    # a half turn about z moves each corner by twice its distance from the z axis
    expected_add = np.mean(2 * np.hypot(CORNERS[:, 0], CORNERS[:, 1]))
    assert pe.add(est, GT, CORNERS) == pytest.approx(expected_add, abs=1e-12)
    assert pe.adds(est, GT, CORNERS) == pytest.approx(0.0, abs=1e-12)
    # ADD-S of a translation along the short axis: every corner's nearest is its own shifted copy
    shifted = T_of(GT[:3, :3], GT[:3, 3] + GT[:3, :3] @ [0, 0, 0.004])
    assert pe.adds(shifted, GT, CORNERS) == pytest.approx(0.004, abs=1e-12)


def test_mssd_with_a_symmetry_is_zero():
    est = GT @ HALF_TURN_Z
    syms = pe.symmetry_transforms([HALF_TURN_Z])
    assert pe.mssd(est, GT, CORNERS, syms) == pytest.approx(0.0, abs=1e-12)
    # without it: the farthest corner moves by the diagonal of the 0.1 x 0.06 face
    assert pe.mssd(est, GT, CORNERS) == pytest.approx(np.hypot(0.1, 0.06), abs=1e-12)


def test_mspd_hand_computed():
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    gt = T_of(t=(0, 0, 1))
    # 1 cm sideways at 1 m: 1 px for every point
    assert pe.mspd(T_of(t=(0.01, 0, 1)), gt, K, pts) == pytest.approx(1.0, abs=1e-12)
    # twice as far: the origin stays at (0, 0), the other point goes from u = 10 to u = 5
    assert pe.mspd(T_of(t=(0, 0, 2)), gt, K, pts) == pytest.approx(5.0, abs=1e-12)
    # a half turn about the optical axis swaps nothing here but moves (0.1, 0, 0) to u = -10: 20 px,
    # 0 px when the half turn is a symmetry
    flip = T_of(rot([0, 0, 1], 180), (0, 0, 1))
    assert pe.mspd(flip, gt, K, pts) == pytest.approx(20.0, abs=1e-9)
    assert pe.mspd(flip, gt, K, pts, pe.symmetry_transforms([HALF_TURN_Z])) == pytest.approx(0.0, abs=1e-9)


def test_symmetry_transforms():
    s = pe.symmetry_transforms([HALF_TURN_Z, np.eye(4)])  # a listed identity is not repeated
    assert s.shape == (2, 4, 4) and np.array_equal(s[0], np.eye(4))
    cont = pe.symmetry_transforms(None, [{"axis": [0, 0, 2.0], "offset_m": [0.01, 0, 0]}], max_step_rad=np.pi / 2)
    assert cont.shape == (4, 4, 4) and np.allclose(cont[0], np.eye(4))
    # quarter turns about the z axis through (0.01, 0, 0): that point stays put
    for S in cont:
        assert np.allclose(S[:3, :3] @ [0.01, 0, 0] + S[:3, 3], [0.01, 0, 0])
    assert np.allclose(cont[1][:3, :3], rot([0, 0, 1], 90))
    both = pe.symmetry_transforms([HALF_TURN_X], [{"axis": [0, 0, 1]}], max_step_rad=np.pi / 2)
    assert both.shape == (8, 4, 4)


def test_auc_of_known_errors():
    errors = [0.0, 0.05, 0.1, np.inf]  # perfect, half way, at the limit, a miss
    assert pe.accuracy_auc(errors, 0.1) == pytest.approx((1 + 0.5 + 0 + 0) / 4, abs=1e-12)
    # the same from the curve itself (an independent route): mean pass rate on a fine grid
    errors = [0.003, 0.021, 0.047, 0.08, 0.25, np.inf]
    t = np.linspace(0, 0.1, 100001)
    curve = pe.pass_rate(errors, t)
    assert pe.accuracy_auc(errors, 0.1) == pytest.approx(np.trapezoid(curve, t) / 0.1, abs=1e-5)
    assert pe.pass_rate(errors, [0.021, 0.0211]).tolist() == [1 / 6, 2 / 6]  # strictly below
    assert pe.accuracy_auc([], 0.1) == 0.0


def test_greedy_match_is_bop_toolkits():
    err = np.array([[0.3, 0.1, 0.05],   # highest score: takes gt 2 (smallest error)
                    [0.2, 0.04, 0.01],  # gt 2 is taken: gt 1
                    [0.02, 0.5, 0.5]])  # gt 0 is not valid
    assert pe.greedy_match(err, [False, True, True], 0.25).tolist() == [2, 1, -1]
    # 0.05 is not below 0.05, so the first estimate finds none; the second takes gt 2, the third gt 0
    assert pe.greedy_match(err, [True, True, True], 0.05).tolist() == [-1, 2, 0]
