"""The synthetic hand-eye generator (binpick_cli/calib/synthetic.py): its ground truth is self-consistent
(the chain closes exactly, A X = X B for noise-free pairs), its corners lie in the image, its noise is
what it says, and the rendered images agree with the ground truth (OpenCV's own detector against the
projection of the true corners by K)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from binpick_cli.calib import synthetic as S


def _inv(T):
    return np.linalg.inv(T)


def _angle_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _closure(setup, F, X, Z, C):
    """The fixed transform that the chain predicts from one pose: it must equal T_other."""
    return F @ X @ C if setup == "eye_in_hand" else _inv(F) @ X @ C


@pytest.mark.parametrize("setup", S.SETUPS)
def test_noise_free_pairs_close_the_chain(setup):
    d = S.synthetic_pairs(setup, 12, np.random.default_rng(3))
    F, C, X, Z = d["T_base_from_flange"], d["T_cam_from_target"], d["T_handeye"], d["T_other"]
    assert F.shape == C.shape == (12, 4, 4)
    for f, c in zip(F, C):
        np.testing.assert_allclose(_closure(setup, f, X, Z, c), Z, atol=1e-12)
        for T in (f, c):
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
            assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # A X = X B for every pair (i, j): eye_in_hand (F X C = Z) A = F_j^-1 F_i, B = C_j C_i^-1;
    # eye_to_hand (F Y = X C, X = T_base_from_cam) A = F_i F_j^-1, B = C_i C_j^-1.
    for i in range(12):
        for j in range(12):
            if setup == "eye_in_hand":
                A, B = _inv(F[j]) @ F[i], C[j] @ _inv(C[i])
                np.testing.assert_allclose(A @ X, X @ B, atol=1e-12)
            else:
                A, B = F[i] @ _inv(F[j]), C[i] @ _inv(C[j])
                np.testing.assert_allclose(A @ X, X @ B, atol=1e-12)
    # the named copies are the same transforms
    names = ("T_flange_from_cam", "T_base_from_target") if setup == "eye_in_hand" else ("T_base_from_cam", "T_flange_from_target")
    np.testing.assert_array_equal(d[names[0]], X)
    np.testing.assert_array_equal(d[names[1]], Z)
    # noise-free: the noisy inputs are the truth
    np.testing.assert_allclose(d["T_base_from_flange_noisy"], F, atol=1e-15)
    np.testing.assert_allclose(d["T_cam_from_target_noisy"], C, atol=1e-15)
    np.testing.assert_allclose(d["image_points"], d["image_points_true"], atol=1e-12)


@pytest.mark.parametrize("setup", S.SETUPS)
def test_corners_in_view_and_motions_varied(setup):
    d = S.synthetic_pairs(setup, 20, np.random.default_rng(5), image_size_wh=(640, 480))
    obj, K = d["object_points"], d["K"]
    assert obj.shape == (54, 3)
    uv = d["image_points_true"]
    assert uv.shape == (20, 54, 2)
    assert uv[..., 0].min() >= 10 and uv[..., 0].max() <= 629 and uv[..., 1].min() >= 10 and uv[..., 1].max() <= 469
    for C, u in zip(d["T_cam_from_target"], uv):
        p = obj @ C[:3, :3].T + C[:3, 3]
        assert p[:, 2].min() > 0.2  # in front, at a working distance
        np.testing.assert_allclose((p @ K.T)[:, :2] / p[:, 2:], u, atol=1e-9)
    # varied rotations: relative rotations between flange poses reach tens of degrees
    F = d["T_base_from_flange"]
    angles = [_angle_deg(F[i, :3, :3].T @ F[j, :3, :3]) for i in range(20) for j in range(i)]
    assert max(angles) > 40 and np.median(angles) > 15
    if setup == "eye_in_hand":  # camera 5-10 cm off the tool axis, looking along it within 5 deg
        X = d["T_flange_from_cam"]
        assert 0.05 <= np.linalg.norm(X[:2, 3]) <= 0.10 and 0.02 <= X[2, 3] <= 0.06
        assert np.degrees(np.arccos(X[2, 2])) <= 5.0 + 1e-9
    else:  # camera about 1 m above the table, looking down
        X = d["T_base_from_cam"]
        assert 0.95 <= X[2, 3] <= 1.05 and X[2, 2] < -np.cos(np.deg2rad(10.0)) - 1e-12


def test_noise_model_and_determinism():
    rng = np.random.default_rng(11)
    d = S.synthetic_pairs("eye_in_hand", 200, rng, rot_noise_deg=0.1, trans_noise_m=0.0005)
    dF = np.array([_inv(a) @ b for a, b in zip(d["T_base_from_flange"], d["T_base_from_flange_noisy"])])
    dC = np.array([_inv(a) @ b for a, b in zip(d["T_cam_from_target"], d["T_cam_from_target_noisy"])])
    for dT in (dF, dC):
        rv = np.array([cv2.Rodrigues(T[:3, :3])[0].ravel() for T in dT])
        # per-axis Gaussian: std of each rotation-vector component 0.1 deg, of each translation 0.5 mm
        np.testing.assert_allclose(np.degrees(rv.std(axis=0)), 0.1, rtol=0.25)
        np.testing.assert_allclose(dT[:, :3, 3].std(axis=0), 0.0005, rtol=0.25)
    # the observed corners are the projection of the perturbed board pose (no pixel noise here)
    for C, u in zip(d["T_cam_from_target_noisy"], d["image_points"]):
        np.testing.assert_allclose(S.project(d["K"], C, d["object_points"])[0], u, atol=1e-9)
    a = S.synthetic_pairs("eye_to_hand", 5, np.random.default_rng(2), 0.1, 0.001, 0.3)
    b = S.synthetic_pairs("eye_to_hand", 5, np.random.default_rng(2), 0.1, 0.001, 0.3)
    for key in ("T_handeye", "T_other", "T_base_from_flange_noisy", "T_cam_from_target_noisy", "image_points"):
        np.testing.assert_array_equal(a[key], b[key])
    # pixel noise: the noisy pose is solvePnP's on the noisy corners, so it reprojects onto them
    for C, u in zip(a["T_cam_from_target_noisy"], a["image_points"]):
        rms = np.sqrt(np.mean(np.sum((S.project(a["K"], C, a["object_points"])[0] - u) ** 2, axis=1)))
        assert rms < 0.5
    assert len(a["object_points_list"]) == len(a["image_points_list"]) == 5


def test_board_object_points_match_the_library_board():
    board_mod = pytest.importorskip("binpick_cli.calib.board")
    b = board_mod.Board(kind="chessboard", cols=7, rows=4, square_m=0.03)
    np.testing.assert_allclose(S.chessboard_object_points(7, 4, 0.03), b.object_points())


@pytest.mark.parametrize("setup", S.SETUPS)
def test_noise_free_pairs_are_solved_exactly_by_the_library(setup):
    handeye = pytest.importorskip("binpick_cli.calib.handeye")
    d = S.synthetic_pairs(setup, 10, np.random.default_rng(8))
    X, Z = handeye.solve(setup, d["T_base_from_flange"], d["T_cam_from_target"], "park")
    np.testing.assert_allclose(X, d["T_handeye"], atol=1e-6)
    np.testing.assert_allclose(Z, d["T_other"], atol=1e-6)


@pytest.mark.parametrize("setup,n", [("eye_in_hand", 4), ("eye_to_hand", 3)])
def test_rendered_samples_agree_with_ground_truth(tmp_path, setup, n):
    import pybullet as p
    import pybullet_data

    out = tmp_path / "samples"
    gt = S.render_samples(out, setup=setup, n_poses=n, seed=1)
    assert sorted(x.name for x in (out / "images").iterdir()) == [f"{i:06d}.png" for i in range(n)]
    doc = json.loads((out / "ground_truth.json").read_text())
    assert doc["schema"] == "binpick.handeye_ground_truth" and doc["setup"] == setup
    from binpick_cli.formats.handeye import load_robot_poses

    robot = load_robot_poses(out / "robot_poses.json")
    assert sorted(robot) == list(range(n))
    K = np.asarray(doc["K"])
    X = np.asarray(doc["T_flange_from_cam" if setup == "eye_in_hand" else "T_base_from_cam"])
    Z = np.asarray(doc["T_base_from_target" if setup == "eye_in_hand" else "T_flange_from_target"])
    obj = np.asarray(doc["object_points"])
    b = doc["board"]
    # independent forward kinematics: a fresh pybullet client from the stored joint positions
    cid = p.connect(p.DIRECT)
    try:
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        rid = p.loadURDF(S.PANDA_URDF, useFixedBase=True, physicsClientId=cid)
        movable = [j for j in range(p.getNumJoints(rid, physicsClientId=cid))
                   if p.getJointInfo(rid, j, physicsClientId=cid)[2] != p.JOINT_FIXED]
        link = [j for j in range(p.getNumJoints(rid, physicsClientId=cid))
                if p.getJointInfo(rid, j, physicsClientId=cid)[12].decode() == doc["flange_link"]][0]
        errs = []
        for rec in doc["poses"]:
            i = rec["image_id"]
            for j, q in zip(movable, rec["joint_positions_rad"]):
                p.resetJointState(rid, j, q, physicsClientId=cid)
            st = p.getLinkState(rid, link, computeForwardKinematics=True, physicsClientId=cid)
            F = np.eye(4)
            F[:3, :3] = np.asarray(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            F[:3, 3] = st[4]
            np.testing.assert_allclose(robot[i], F, atol=1e-9)
            C = np.asarray(rec["T_cam_from_target"])
            np.testing.assert_allclose(_closure(setup, F, X, Z, C), Z, atol=1e-9)
            uv = np.asarray(rec["corners_px"])
            np.testing.assert_allclose(S.project(K, C, obj)[0], uv, atol=1e-9)
            rgb = cv2.imread(str(out / rec["file_name"]), cv2.IMREAD_UNCHANGED)
            assert rgb.dtype == np.uint8 and rgb.shape == (480, 640, 3)
            gray = cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY)
            ok, corners = cv2.findChessboardCornersSB(gray, (b["cols"], b["rows"]), flags=cv2.CALIB_CB_ACCURACY)
            assert ok, rec["file_name"]
            e = np.linalg.norm(corners.reshape(-1, 2) - uv, axis=1)  # same order as the object points
            errs.append(e)
    finally:
        p.disconnect(physicsClientId=cid)
    errs = np.concatenate(errs)
    assert errs.mean() < 0.25 and errs.max() < 0.6, (errs.mean(), errs.max())
    np.testing.assert_allclose(gt["T_handeye"], X, atol=1e-15)
    assert gt["T_base_from_flange"].shape == (n, 4, 4)
