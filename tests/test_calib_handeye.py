"""calib/: hand-eye solvers (every method, both setups) on noise-free synthetic pose pairs, the
joint reprojection refinement, golden frame conventions, the report and the diagnostics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.calib import board as board_mod
from binpick_cli.calib import handeye as he
from binpick_cli.calib import importers, intrinsics
from binpick_cli.geometry import rotations
from binpick_cli.geometry.transforms import invert, make_T

GOLDEN = Path(__file__).parent / "golden" / "handeye"
K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
DIST = np.array([-0.1, 0.02, 0.001, -0.0005, 0.0])
BOARD = board_mod.Board("chessboard", 9, 6, 0.025)


def synthetic(setup: str, n: int = 12, seed: int = 0):
    """Random robot poses looking at the board, a known X and board pose, and the exact target poses."""
    rng = np.random.default_rng(seed)
    X = make_T(rotations.random_rotation(rng), [0.03, -0.05, 0.08]) if setup == "eye_in_hand" else None
    if setup == "eye_in_hand":
        # camera ~0.5 m above a board at the base origin region, looking down
        Y = make_T(np.eye(3), [0.5, -0.1, 0.0])  # T_base_from_target
        Tbf = []
        for _ in range(n):
            R_cam = rotations.matrix_from_rotvec(rng.normal(size=3) * 0.35) @ np.diag([1.0, -1.0, -1.0])
            T_base_from_cam = make_T(R_cam, [0.55, -0.04, 0.5] + rng.uniform(-0.05, 0.05, 3))
            Tbf.append(T_base_from_cam @ invert(X))
        Tbf = np.array(Tbf)
    else:
        X = make_T(rotations.look_at_matrix([0.42, 0.6, 0.62], [0.6, 0.0, 0.2], [0, 0, 1]), [0.42, 0.6, 0.62])  # not a 180 deg turn: Tsai is singular there
        Y = make_T(rotations.matrix_from_axis_angle([1, 0, 0], np.pi / 2), [-0.1, 0.0, 0.1])  # T_flange_from_target
        Tbf = []
        for _ in range(n):
            R = rotations.matrix_from_rotvec(rng.normal(size=3) * 0.35)
            Tbf.append(make_T(R, [0.6, 0.0, 0.2] + rng.uniform(-0.05, 0.05, 3)))
        Tbf = np.array(Tbf)
    Tct = he.predict_target(setup, X, Y, Tbf)
    return X, Y, Tbf, Tct


def corners(Tct):
    P = BOARD.object_points()
    img = [he.project(T, P, K, DIST) for T in Tct]
    return [P] * len(Tct), img


@pytest.mark.parametrize("setup", he.SETUPS)
@pytest.mark.parametrize("method", he.METHODS + he.ROBOT_WORLD_METHODS)
def test_noise_free_pairs_recover_the_transform(setup, method):
    X, Y, Tbf, Tct = synthetic(setup)
    Xs, Ys = he.solve(setup, Tbf, Tct, method)
    assert np.abs(Xs - X).max() < 1e-6 and np.abs(Ys - Y).max() < 1e-6
    r = he.residuals(setup, Xs, Ys, Tbf, Tct)
    assert r["rotation_deg"]["max"] < 1e-5 and r["translation_m"]["max"] < 1e-6
    assert r["chain"]["translation_m"]["max"] < 1e-6


@pytest.mark.parametrize("setup", he.SETUPS)
def test_refinement_recovers_the_transform_from_a_perturbed_start(setup):
    X, Y, Tbf, Tct = synthetic(setup)
    obj, img = corners(Tct)
    d = make_T(rotations.matrix_from_axis_angle([1, 2, 3], np.radians(1.0)), [0.004, -0.003, 0.002])
    r = he.refine(setup, d @ X, d @ Y, Tbf, obj, img, K, DIST)
    assert np.abs(r.T_handeye - X).max() < 1e-6 and np.abs(r.T_other - Y).max() < 1e-6
    assert r.rms_px < 1e-6 and r.initial_rms_px > 1.0 and r.per_image_rms_px.shape == (len(Tbf),)
    assert r.robot_correction_rot_deg.max() < 1e-5 and r.robot_correction_trans_m.max() < 1e-7
    assert np.abs(r.T_base_from_flange - Tbf).max() < 1e-6
    for kw in ({"robot_rot_sigma_deg": 0.0, "robot_trans_sigma_m": 0.0},  # robot exact: the former refinement
               {"board_rot_sigma_deg": 0.1, "board_trans_sigma_m": 0.0005, "loss": "linear"}):
        r = he.refine(setup, d @ X, d @ Y, Tbf, obj, img, K, DIST, **kw)
        assert np.abs(r.T_handeye - X).max() < 1e-6 and np.abs(r.T_other - Y).max() < 1e-6


@pytest.mark.parametrize("setup", he.SETUPS)
def test_refinement_recovers_the_intrinsics_with_the_chain(setup):
    """refine_intrinsics: from focal lengths 3 % off (what calibrateCamera can make of views of
    little depth range), noise-free corners and robot poses give back K and the transforms
    exactly; the principal point and the distortion stay as given."""
    X, Y, Tbf, Tct = synthetic(setup)
    obj, img = corners(Tct)
    K_off = K.copy()
    K_off[0, 0], K_off[1, 1] = 824.0, 822.0
    # the best the chain can do with the wrong K: the transforms pulled off to explain it
    fixed = he.refine(setup, X, Y, Tbf, obj, img, K_off, DIST)
    assert fixed.rms_px > 0.05 and np.abs(fixed.K - K_off).max() == 0
    r = he.refine(setup, X, Y, Tbf, obj, img, K_off, DIST, refine_intrinsics=True)
    assert np.abs(r.K - K).max() < 1e-5 and np.array_equal(r.dist, DIST)
    assert np.abs(r.T_handeye - X).max() < 1e-6 and np.abs(r.T_other - Y).max() < 1e-6 and r.rms_px < 1e-6


def test_robot_exact_keeps_the_measured_poses():
    X, Y, Tbf, Tct = synthetic("eye_in_hand")
    obj, img = corners(Tct)
    rng = np.random.default_rng(4)
    img = [q + rng.normal(scale=0.3, size=q.shape) for q in img]
    r = he.refine("eye_in_hand", X, Y, Tbf, obj, img, K, DIST, robot_rot_sigma_deg=0, robot_trans_sigma_m=0)
    assert np.array_equal(r.T_base_from_flange, Tbf) and abs(r.corrected_rms_px - r.rms_px) < 1e-12
    assert abs(he.reprojection("eye_in_hand", r.T_handeye, r.T_other, Tbf, obj, img, K, DIST)[0] - r.rms_px) < 1e-12
    with pytest.raises(ValueError, match="sigma"):
        he.refine("eye_in_hand", X, Y, Tbf, obj, img, K, DIST, robot_rot_sigma_deg=-1)


@pytest.mark.parametrize("setup", he.SETUPS)
def test_robot_prior_beats_exact_robot_under_robot_noise(setup):
    """Robot pose noise 0.1 deg / 0.5 mm and corner noise 0.3 px (the generator): the bundle
    adjustment with the robot's noise as a prior is more accurate than the refinement that takes
    the robot as exact, and than OpenCV's Park start, summed over three data sets."""
    from binpick_cli.calib import synthetic as S

    e_ml, e_exact, e_park = [], [], []
    for seed in range(3):
        d = S.synthetic_pairs(setup, 20, np.random.default_rng(100 + seed), 0.1, 0.0005, 0.3,
                              board_rot_noise_deg=0.0, board_trans_noise_m=0.0)
        F, C, Xt = d["T_base_from_flange_noisy"], d["T_cam_from_target_noisy"], d["T_handeye"]
        X0, Y0 = he.solve(setup, F, C, "park")
        args = (setup, X0, Y0, F, d["object_points_list"], d["image_points_list"], d["K"], d["dist"])
        r = he.refine(*args, pixel_sigma_px=0.3)
        r0 = he.refine(*args, robot_rot_sigma_deg=0, robot_trans_sigma_m=0)
        err = lambda T: np.linalg.norm(T[:3, 3] - Xt[:3, 3]) + 0.01 * rotations.angle_between_rad(T[:3, :3], Xt[:3, :3])  # noqa: E731
        e_ml.append(err(r.T_handeye))
        e_exact.append(err(r0.T_handeye))
        e_park.append(err(X0))
        assert r.robot_correction_trans_m.shape == (20,) and np.median(r.robot_correction_trans_m) < 0.003
        assert r.corrected_rms_px < r.rms_px
    assert sum(e_ml) < sum(e_exact) and sum(e_ml) < sum(e_park)


@pytest.mark.parametrize("setup", he.SETUPS)
def test_refinement_beats_opencv_under_corner_noise(setup):
    X, Y, Tbf, Tct = synthetic(setup, n=15, seed=3)
    obj, img = corners(Tct)
    rng = np.random.default_rng(1)
    img = [q + rng.normal(scale=0.3, size=q.shape) for q in img]
    Tct_n = np.stack([intrinsics.target_pose(o, q, K, DIST) for o, q in zip(obj, img)])
    X0, Y0 = he.solve(setup, Tbf, Tct_n, "park")
    r = he.refine(setup, X0, Y0, Tbf, obj, img, K, DIST)
    err0, err1 = np.linalg.norm(X0[:3, 3] - X[:3, 3]), np.linalg.norm(r.T_handeye[:3, 3] - X[:3, 3])
    assert err1 < 1e-3 and err1 <= err0 + 1e-4
    assert 0.35 < r.rms_px < 0.5  # about the added noise (sqrt(2) x 0.3 px)


@pytest.mark.parametrize("setup", he.SETUPS)
@pytest.mark.parametrize("method", he.METHODS + he.ROBOT_WORLD_METHODS)
def test_golden_frame_convention(setup, method):
    """The checked-in pairs: each method gives the checked-in T_flange_from_cam (eye-in-hand, a
    camera 6 cm along the flange's z, turned 90 deg about it) or T_base_from_cam (eye-to-hand)."""
    path = GOLDEN / f"pairs_{setup}.json"
    expected = json.loads(path.read_text())["expected"]
    s = importers.load(path)
    assert s.format == "pairs"
    X, Y = he.solve(setup, s.T_base_from_flange, s.T_cam_from_target, method)
    key = {"eye_in_hand": "T_flange_from_cam", "eye_to_hand": "T_base_from_cam"}[setup]
    okey = {"eye_in_hand": "T_base_from_target", "eye_to_hand": "T_flange_from_target"}[setup]
    assert np.allclose(X, expected[key], atol=1e-6) and np.allclose(Y, expected[okey], atol=1e-6)
    # the convention spelled out: a point at the camera origin sits at X's translation in the flange/base frame
    assert np.allclose((X @ [0, 0, 0, 1])[:3], np.asarray(expected[key])[:3, 3])


def test_kfold_and_diagnose():
    X, Y, Tbf, Tct = synthetic("eye_in_hand")
    obj, img = corners(Tct)
    k = he.kfold("eye_in_hand", Tbf, Tct, "tsai", 4, obj, img, K, DIST)
    assert k["num_predicted"] == len(Tbf) and k["translation_m"]["max"] < 1e-6 and k["reprojection_rms_px"] < 1e-5
    kr = he.kfold("eye_in_hand", Tbf, Tct, "refined", 3, obj, img, K, DIST)
    assert kr["translation_m"]["max"] < 1e-6
    assert he.diagnose(Tbf) == []
    few = he.diagnose(Tbf[:5])
    assert any("only 5 poses" in w for w in few)
    # rotations about one axis only
    one_axis = np.array([make_T(rotations.matrix_from_axis_angle([0, 0, 1], a), [0.1 * a, 0, 0.5])
                         for a in np.linspace(0, 1.5, 12)])
    assert any("about one axis" in w for w in he.diagnose(one_axis))
    small = np.array([make_T(rotations.matrix_from_rotvec(v), [0.5, 0, 0.5])
                      for v in np.random.default_rng(0).normal(size=(12, 3)) * 0.05])
    assert any("rotation diversity" in w for w in he.diagnose(small))
    trans = np.array([make_T(np.eye(3), [0.1 * i, 0, 0.5]) for i in range(12)])
    assert any("pure translation" in w for w in he.diagnose(trans))


def test_flipped_corner_order_is_found():
    board = board_mod.Board("chessboard", 8, 6, 0.03)
    assert board.symmetric and not BOARD.symmetric
    X, Y, Tbf, Tct = synthetic("eye_in_hand", n=14)
    F = board.flip_transform()
    truth = np.zeros(len(Tct), bool)
    truth[[2, 5, 11]] = True
    seen = Tct.copy()
    seen[truth] = Tct[truth] @ F  # F is its own inverse
    assert np.array_equal(he.disambiguate_flips("eye_in_hand", Tbf, seen, F), truth)
    P = board.object_points()
    assert np.allclose((F @ np.c_[P, np.ones(len(P))].T).T[:, :3], P[::-1])


def test_solve_rejects_too_few_poses_and_unknown_methods():
    X, Y, Tbf, Tct = synthetic("eye_in_hand", n=4)
    with pytest.raises(ValueError, match="three"):
        he.solve("eye_in_hand", Tbf[:2], Tct[:2], "tsai")
    with pytest.raises(ValueError, match="method"):
        he.solve("eye_in_hand", Tbf, Tct, "magic")


def test_intrinsics_from_rendered_corners():
    """calibrate() on exactly projected corners gives K and dist back; a corrupted image is rejected."""
    rng = np.random.default_rng(2)
    obj, img = [], []
    P = BOARD.object_points()
    for i in range(10):
        R = rotations.matrix_from_rotvec(rng.normal(size=3) * 0.3)
        T = make_T(R, [-0.1, -0.06, 0.45] + rng.uniform(-0.03, 0.03, 3))
        obj.append(P)
        img.append(he.project(T, P, K, DIST) + rng.normal(scale=0.05, size=(len(P), 2)))
    img[4] = img[4] + rng.normal(scale=4.0, size=img[4].shape)
    res = intrinsics.calibrate(obj, img, (640, 480))
    assert not res.used[4] and res.used.sum() == 9
    assert np.abs(res.K - K).max() < 2.0 and res.rms_px < 0.1 and res.per_image_rms_px[4] > 2
    T = intrinsics.target_pose(obj[0], img[0], res.K, res.dist)
    assert np.linalg.norm(he.project(T, P, res.K, res.dist) - img[0], axis=1).max() < 0.3


def test_board_detection_on_a_drawn_chessboard():
    board = board_mod.Board("chessboard", 6, 4, 0.03)
    s = 40
    im = np.full((7 * s + 80, 9 * s + 80), 255, np.uint8)
    for r in range(5):
        for c in range(7):
            if (r + c) % 2 == 0:
                im[40 + r * s + s:40 + (r + 1) * s + s, 40 + c * s + s:40 + (c + 1) * s + s] = 0
    det = board_mod.detect(im, board)
    assert det is not None
    ids, uv = det
    assert len(ids) == 24 and uv.shape == (24, 2)
    assert board_mod.detect(np.full((200, 200), 128, np.uint8), board) is None
