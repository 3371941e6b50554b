"""binpick calibrate-handeye end to end: real data (OpenCV's chessboard intrinsics, MoveIt's
eye-to-hand pose pairs, the Tabb eye-in-hand images and robot poses) and bad input via the CLI."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import numpy as np

from binpick_cli.formats import handeye as handeye_fmt
from binpick_cli.geometry import rotations


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "binpick_cli", "calibrate-handeye", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help():
    res = cli("--help")
    assert res.returncode == 0
    for word in ("--setup", "--board-size", "--square-m", "--intrinsics-only", "--format", "--intrinsics"):
        assert word in res.stdout


def test_opencv_intrinsics_match_the_published_calibration(shared_real, tmp_path):
    import cv2

    folder = shared_real / "opencv-stereo-chessboard"
    out = tmp_path / "intr.json"
    # OpenCV's own procedure (findChessboardCorners + cornerSubPix 11x11) on the 13 left images
    res = cli(folder, "-o", out, "--intrinsics-only", "--board-size", "9x6", "--square-m", "0.025",
              "--set", "detector=classic", "--set", "image_pattern=left*", "-q")
    assert res.returncode == 0, res.stderr
    doc = handeye_fmt.validate_intrinsics(json.loads(out.read_text()), out)
    fs = cv2.FileStorage(str(folder / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K_ref = fs.getNode("camera_matrix").mat()
    fs.release()
    K = np.asarray(doc["K"])
    print("opencv intrinsics fx fy cx cy", K[0, 0], K[1, 1], K[0, 2], K[1, 2], "rms", doc["rms_px"],
          "ref", K_ref[0, 0], K_ref[1, 1], K_ref[0, 2], K_ref[1, 2])
    for (i, j) in ((0, 0), (1, 1), (0, 2), (1, 2)):
        assert abs(K[i, j] - K_ref[i, j]) < 0.5
    assert len(doc["per_image"]) == 13 and doc["rejected"] == [] and abs(doc["rms_px"] - 0.3926) < 0.03
    assert (tmp_path / "intr.json.meta.json").is_file()


def _eigen_xyz(a, b, c):
    return rotations.matrix_from_axis_angle([1, 0, 0], a) @ rotations.matrix_from_axis_angle(
        [0, 1, 0], b) @ rotations.matrix_from_axis_angle([0, 0, 1], c)


def test_moveit_pose_pairs_eye_to_hand(shared_real, tmp_path):
    out = tmp_path / "he.json"
    res = cli(shared_real / "moveit-handeye" / "pose_samples.json", "-o", out, "--setup", "eye-to-hand", "-q")
    assert res.returncode == 0, res.stderr
    doc = handeye_fmt.load(out)
    t_ref, R_ref = np.array([0.659, -0.249, 0.830]), _eigen_xyz(0.230, -2.540, 1.950)
    assert doc["num_poses"] == 50 and doc["samples"]["format"] == "moveit"
    for name in ("tsai", "park", "daniilidis", "horaud", "andreff", "shah", "li"):
        T = np.asarray(doc["methods"][name]["T_base_from_cam"])
        # MoveIt's isApprox(0.01) on translation and Euler angles: ~1 cm and ~0.03 rad here
        assert np.linalg.norm(T[:3, 3] - t_ref) <= 0.01 * np.linalg.norm(t_ref), name
        assert rotations.angle_between_rad(T[:3, :3], R_ref) < 0.03, name
    T = handeye_fmt.transform(doc)
    print("moveit T_base_from_cam t", T[:3, 3], "angle to ref (rad)", rotations.angle_between_rad(T[:3, :3], R_ref),
          "solution", doc["solution_method"], "holdout", doc["holdout"]["translation_m"])
    assert doc["reprojection_rms_px"] is None and "refined" not in doc["methods"]


def test_tabb_eye_in_hand_end_to_end(shared_real, tmp_path):
    out = tmp_path / "he.json"
    t0 = time.perf_counter()
    res = cli(shared_real / "tabb-rwhe-dataset1", "-o", out, "--setup", "eye-in-hand", "--set", "image_step=4", "-q")
    wall = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr
    doc = handeye_fmt.load(out)
    assert doc["samples"]["format"] == "tabb" and doc["num_poses"] == 22 and doc["solution_method"] == "refined"
    assert doc["intrinsics"]["board"] == {"kind": "chessboard", "cols": 8, "rows": 6, "square_m": 0.0285}
    report = {"wall_s": wall, "reprojection_rms_px": doc["reprojection_rms_px"], "K": doc["K"],
              "holdout": {k: doc["holdout"][k] for k in ("rotation_deg", "translation_m", "reprojection_rms_px")},
              "methods": {m: r.get("failed") or {"t_mm": (np.asarray(r["T_flange_from_cam"])[:3, 3] * 1000).round(2).tolist(),
                                                 "pair_rot_deg": r["residuals"]["rotation_deg"]["median"],
                                                 "pair_trans_m": r["residuals"]["translation_m"]["median"],
                                                 "reproj_px": r.get("reprojection_rms_px")}
                          for m, r in doc["methods"].items()}, "warnings": doc["warnings"]}
    print(json.dumps(report, indent=1))
    assert doc["reprojection_rms_px"] < 3.0
    assert doc["reprojection_rms_px"] <= min(r["reprojection_rms_px"] for m, r in doc["methods"].items()
                                             if m != "refined" and "failed" not in r)
    assert doc["holdout"]["translation_m"]["median"] < 0.05


def _binpick_samples(shared_real, tmp_path, n_images=4, n_poses=4, rigid=True):
    folder = tmp_path / "samples"
    folder.mkdir()
    src = sorted((shared_real / "tabb-rwhe-dataset1" / "images").glob("*.png"))
    for p in src[:n_images]:
        shutil.copy(p, folder / p.name)
    T = np.eye(4).tolist()
    poses = [{"image_id": i, "T_base_from_flange": T} for i in range(n_poses)]
    if not rigid:
        poses[1]["T_base_from_flange"] = (np.eye(4) * [2, 1, 1, 1]).tolist()
    (folder / "robot_poses.json").write_text(json.dumps({"schema": "binpick.robot_poses", "schema_version": 1,
                                                         "poses": poses}))
    return folder


def _fails(res, *words):
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    for w in words:
        assert w in res.stderr, res.stderr


def test_bad_inputs_exit_2_and_leave_nothing(shared_real, tmp_path):
    out = tmp_path / "out" / "he.json"
    board = ("--board-size", "8x6", "--square-m", "0.0285")
    # unequal counts of images and poses
    folder = _binpick_samples(shared_real, tmp_path, n_images=4, n_poses=3)
    _fails(cli(folder, "-o", out, *board), "robot_poses.json", "poses", "4 images")
    shutil.rmtree(folder)
    # the board is not found in most images (wrong board size)
    folder = _binpick_samples(shared_real, tmp_path, n_images=4, n_poses=4)
    _fails(cli(folder, "-o", out, "--board-size", "7x5", "--square-m", "0.03"), "images", "found in only")
    shutil.rmtree(folder)
    # a non-rigid matrix
    folder = _binpick_samples(shared_real, tmp_path, rigid=False)
    _fails(cli(folder, "-o", out, *board), "poses[1].T_base_from_flange", "rigid")
    shutil.rmtree(folder)
    # fewer than three poses
    pairs = json.loads((shared_real / "moveit-handeye" / "pose_samples.json").read_text())
    (tmp_path / "two.json").write_text(json.dumps(pairs[:2]))
    _fails(cli(tmp_path / "two.json", "-o", out, "--setup", "eye-to-hand"), "two.json", "poses", "at least 3")
    # a non-rigid matrix in pose pairs, an unknown setup, a bad board size
    pairs[3][1][0][0] = 3.0
    (tmp_path / "bad.json").write_text(json.dumps(pairs))
    _fails(cli(tmp_path / "bad.json", "-o", out, "--setup", "eye-to-hand"), "bad.json", "[3][1]")
    _fails(cli(tmp_path / "two.json", "-o", out, "--setup", "eye-on-table"), "setup")
    _fails(cli(tmp_path / "two.json", "-o", out, "--board-size", "9by6"), "--board-size")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_intrinsics_calibrated_here_are_refined_with_the_chain(tmp_path):
    """Rendered eye-to-hand views (a board on the flange before a fixed camera, bench-handeye's
    seed): calibrateCamera alone gets the focal length a few px off, and the chain's robot motions
    fix it (refine_intrinsics auto: these motions raise no warning). The refined K is nearer the
    truth than calibrateCamera's (kept under intrinsics), and so is T_base_from_cam than with the
    intrinsics held; intrinsics given with --intrinsics stay."""
    from binpick_cli.calib import synthetic as S
    from binpick_cli.stages import calibrate_handeye as stage

    samples = tmp_path / "samples"
    gt = S.render_samples(samples, setup="eye_to_hand", n_poses=15, seed=1)
    b = gt["board"]
    base = dict(setup="eye_to_hand", board="chessboard", board_size=(b["cols"], b["rows"]), square_m=b["square_m"],
                kfold=0)
    err_m = lambda doc: float(np.linalg.norm(np.asarray(doc["T_base_from_cam"])[:3, 3] - gt["T_handeye"][:3, 3]))  # noqa: E731
    free = stage.run(samples, tmp_path / "free.json", stage.Params(**base))
    held = stage.run(samples, tmp_path / "held.json", stage.Params(**base, refine_intrinsics="off"))
    K_cal = np.asarray(free["intrinsics"]["calibrate_camera"]["K"])
    assert np.array_equal(K_cal, np.asarray(held["K"])) and "calibrate_camera" not in held["intrinsics"]
    assert free["methods"]["refined"]["options"]["refine_intrinsics"] is True
    assert free["K"] == free["methods"]["refined"]["K"] and free["dist"] == held["dist"]
    k_err = lambda K: float(np.abs(np.asarray(K) - gt["K"]).max())  # noqa: E731
    assert k_err(free["K"]) < 0.6 * k_err(K_cal) and k_err(K_cal) > 1.0
    assert err_m(free) < 0.6 * err_m(held) and err_m(free) < 0.002
    # given intrinsics are the camera's: held as given
    given = tmp_path / "intrinsics.json"
    given.write_text(json.dumps({"schema": "binpick.intrinsics", "schema_version": 1, "K": np.asarray(gt["K"]).tolist(),
                                 "dist": [float(v) for v in gt["dist"]], "image_size_wh": [640, 480]}))
    doc = stage.run(samples, tmp_path / "given.json", stage.Params(**base), intrinsics=given)
    assert doc["K"] == np.asarray(gt["K"]).tolist() and "K" not in doc["methods"]["refined"]
    assert "refine_intrinsics" not in doc["methods"]["refined"]["options"]
    # motions that raise a warning (here: fewer poses than warn_poses asks for) keep auto off
    few = stage.run(samples, tmp_path / "few.json", stage.Params(**base, warn_poses=16))
    assert few["warnings"] and "refine_intrinsics" not in few["methods"]["refined"]["options"]
    assert few["K"] == held["K"]
