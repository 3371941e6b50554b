"""Benchmark of calibrate-handeye (issue 7): the five OpenCV AX=XB methods, the two AX=ZB robot-world
methods and the joint reprojection refinement, on synthetic pose pairs with exact ground truth, and
end to end from images rendered by pybullet (a Franka Panda with a wrist camera, or holding the board
under a fixed camera). Writes benchmarks/results/handeye.json.

(a) Synthetic (calib.synthetic.synthetic_pairs): 20 poses, Gaussian noise 0.1 deg (per axis of the
    rotation vector) / 0.5 mm (per axis) on the robot poses and on the board detections (the observed
    corners are the projection of the perturbed board pose), 50 seeded data sets per setup. Per method:
    median (and p90) rotation (deg) and translation (m) error of the recovered hand-eye transform X
    against the truth. The refinement (calib.handeye.refine, the ML bundle adjustment over the corners
    and per-pose robot corrections) starts from the OpenCV method with the lowest corner reprojection
    RMS (the stage's choice: no ground truth used) and runs exactly as the stage runs it, with the
    stage's default Params (stages.calibrate_handeye.refine_options: Huber 1 px, corners 0.5 px,
    robot 0.1 deg / 0.5 mm, no board-pose prior): row "refined". Row "refined_board_pose_prior": the
    same function with the generator's full noise model (board-pose prior at the board noise, corner
    sigma max(pixel noise, 0.05 px)) -- not the stage default; row "ref_pose_ml" (bench-only
    reference): weighted least squares on the per-pose chain closure, the ML estimate for pose noise.
    Also the Cramer-Rao bound of each data set (crlb_errors; crlb_corner_errors for the corner-noise
    variant: the inverse Fisher information of the generator's noise model at the truth, drawn as
    error samples and pooled like the rows): the median error of an efficient unbiased estimator,
    so a goal below it is out of any method's reach.
    Goal: refined median <= 0.8 x the best OpenCV method's median, rotation and translation, both
    setups (the best method taken separately for each figure, over all seven: a selection that
    favours OpenCV); for context also the ratio against the best single method (the lowest sum of
    its two ranks).
(b) End to end (calib.synthetic.render_samples, 15 rendered 640x480 images): the stage
    (stages.calibrate_handeye.run) with the true K given, and again with K calibrated from the same
    images; error of the written T_flange_from_cam / T_base_from_cam. Goal: within 1 mm and 0.1 deg.
(c) refine_intrinsics on --intrinsics-seeds rendered sets per setup (seeds of (b), then +10, +20,
    ...), K calibrated from the images: the focal lengths refined with the chain (on) against held
    (off), the baseline of the same run; mean errors and their ratios.

Usage: .venv/bin/python benchmarks/bench_handeye.py [--sets 50] [--poses 20] [--images 15]
       [--intrinsics-seeds 7]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small dense solves: BLAS threads only contend
os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from binpick_cli.calib import handeye as he  # noqa: E402
from binpick_cli.calib import synthetic as S  # noqa: E402
from binpick_cli.stages import calibrate_handeye as stage  # noqa: E402

WORK = HERE / "work" / "handeye"
OPENCV = he.METHODS + he.ROBOT_WORLD_METHODS


def rot_err_deg(T, T_gt) -> float:
    R = np.asarray(T)[:3, :3].T @ np.asarray(T_gt)[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def trans_err_m(T, T_gt) -> float:
    return float(np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(T_gt)[:3, 3]))


# -- bench-only reference estimator (not part of the tool): what the ML estimator for pose-level noise
# (robot and board) reaches on the same data, to tell a weak refinement from an unreachable goal.
def _exps(xi: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    xi = np.atleast_2d(xi)
    T = np.tile(np.eye(4), (len(xi), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    T[:, :3, 3] = xi[:, 3:]
    return T


def _log(T: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return np.r_[Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]


def _adjoint(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


def _closure_whiteners(setup, X, Y, C, rot_deg, trans_m, board_rot_deg, board_trans_m):
    """Per pose, the inverse Cholesky factor (6,6) of the chain closure error's first-order covariance
    under the generator's pose noise: robot poses (rot_deg / trans_m per axis, right perturbation)
    and board poses (board_*)."""
    inv = np.linalg.inv
    S_r = np.diag([np.deg2rad(rot_deg) ** 2] * 3 + [trans_m ** 2] * 3)
    S_b = np.diag([np.deg2rad(board_rot_deg) ** 2] * 3 + [board_trans_m ** 2] * 3) + 1e-18 * np.eye(6)
    out = []
    for c in C:
        A = _adjoint(inv(c) @ inv(X)) if setup == "eye_in_hand" else _adjoint(inv(Y))
        out.append(np.linalg.cholesky(inv(A @ S_r @ A.T + S_b)).T)
    return out


def _closure_residuals(setup, X, Y, F, C, L):
    """The whitened closure errors (6n,): log((F X C)^-1 Y) per pose (eye_in_hand, Y = T_base_from_target)
    or log(Y^-1 F^-1 X C) (eye_to_hand, Y = T_flange_from_target); L: _closure_whiteners."""
    inv = np.linalg.inv
    E = [inv(f @ X @ c) @ Y if setup == "eye_in_hand" else inv(Y) @ inv(f) @ X @ c for f, c in zip(F, C)]
    return np.concatenate([w @ _log(e) for w, e in zip(L, E)])


def ref_pose_ml(setup, X0, Y0, F, C, rot_deg, trans_m, board_rot_deg, board_trans_m):
    """Weighted least squares on the chain's closure error per pose (_closure_residuals), each
    whitened by its first-order covariance from the generator's true pose noise (robot and board):
    the ML estimate for pose-level noise."""
    from scipy.optimize import least_squares

    def unpack(p):
        return _exps(p[:6])[0] @ X0, _exps(p[6:])[0] @ Y0

    x = np.zeros(12)
    for _ in range(2):
        L = _closure_whiteners(setup, *unpack(x), C, rot_deg, trans_m, board_rot_deg, board_trans_m)
        x = least_squares(lambda p: _closure_residuals(setup, *unpack(p), F, C, L), x, method="lm").x
    return unpack(x)


def _draw_errors(cov_x: np.ndarray, X: np.ndarray, rng, draws: int) -> tuple[np.ndarray, np.ndarray]:
    """Error samples (rotation (draws,) deg, translation (draws,) m) of X = exp(dX) X_true, dX ~ N(0,
    cov_x (6,6)) (rotation vector, then translation); the translation error is w x t + v."""
    t = X[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    lin = np.hstack([-tx, np.eye(3)])  # -[t]x w + v
    dx = rng.multivariate_normal(np.zeros(6), cov_x, size=draws)
    return np.degrees(np.linalg.norm(dx[:, :3], axis=1)), np.linalg.norm(dx @ lin.T, axis=1)


def crlb_corner_errors(setup, X, Y, F, K, obj, rot_deg, trans_m, pixel_px, rng, draws: int = 400):
    """The Cramér-Rao bound when the board is seen through its corners (Gaussian pixel noise pixel_px
    per coordinate, no board-pose noise) and the robot poses carry rot_deg / trans_m (right
    perturbation): the Fisher information of X, Y and the 6 true-pose corrections of every robot
    pose (their prior from the robot's noise), the corrections eliminated (Schur complement), at
    the truth F (n,4,4). Error samples as crlb_errors."""
    from binpick_cli.calib.synthetic import project

    inv = np.linalg.inv

    def corners(Xp, Yp, f):
        Cp = inv(f @ Xp) @ Yp if setup == "eye_in_hand" else inv(Xp) @ f @ Yp
        return project(K, Cp, obj)[0].ravel() / pixel_px

    h = 1e-6
    info_tt = np.zeros((12, 12))
    prior = np.linalg.inv(np.diag([np.deg2rad(rot_deg) ** 2] * 3 + [trans_m ** 2] * 3))
    for f in F:
        J = np.empty((2 * len(obj), 18))  # X (6), Y (6), this pose's correction (6)
        for k in range(18):
            d = np.zeros(18)
            d[k] = h
            args = [(_exps(e[:6])[0] @ X, _exps(e[6:12])[0] @ Y, f @ _exps(e[12:])[0]) for e in (d, -d)]
            J[:, k] = (corners(*args[0]) - corners(*args[1])) / (2 * h)
        I = J.T @ J
        I[12:, 12:] += prior
        info_tt += I[:12, :12] - I[:12, 12:] @ np.linalg.solve(I[12:, 12:], I[12:, :12])
    return _draw_errors(np.linalg.inv(info_tt)[:6, :6], X, rng, draws)


def crlb_errors(setup, X, Y, F, C, rot_deg, trans_m, board_rot_deg, board_trans_m, rng, draws: int = 400):
    """The Cramér-Rao bound of one data set, as error samples: the first-order covariance of any unbiased
    estimate of X (inverse Fisher information of X and Y from the whitened closure errors of the
    noise-free poses F, C at the true X, Y: the information of the generator's pose noise model,
    the nuisance true poses eliminated), drawn `draws` times. Returns (rotation errors (draws,) deg,
    translation errors (draws,) m) of X = exp(dX) X_true, whose translation error is w x t + v."""
    L = _closure_whiteners(setup, X, Y, C, rot_deg, trans_m, board_rot_deg, board_trans_m)
    h = 1e-6
    J = np.empty((6 * len(F), 12))
    for k in range(12):
        d = np.zeros(12)
        d[k] = h
        plus = _closure_residuals(setup, _exps(d[:6])[0] @ X, _exps(d[6:])[0] @ Y, F, C, L)
        minus = _closure_residuals(setup, _exps(-d[:6])[0] @ X, _exps(-d[6:])[0] @ Y, F, C, L)
        J[:, k] = (plus - minus) / (2 * h)
    return _draw_errors(np.linalg.inv(J.T @ J)[:6, :6], X, rng, draws)


def _stats(rows: list[tuple[float, float]], failures: int) -> dict:
    r = np.array([a for a, _ in rows]) if rows else np.array([np.nan])
    t = np.array([b for _, b in rows]) if rows else np.array([np.nan])
    return {"rot_median_deg": float(np.median(r)), "rot_p90_deg": float(np.percentile(r, 90)),
            "trans_median_m": float(np.median(t)), "trans_p90_m": float(np.percentile(t, 90)),
            "n": len(rows), "failures": failures}


REFS = ("refined_board_pose_prior", "ref_pose_ml")


def synthetic(setup: str, sets: int, poses: int, rot_deg: float, trans_m: float, pixel_px: float, seed: int,
              board_rot_deg: float | None = None, board_trans_m: float | None = None) -> dict:
    b_rot = rot_deg if board_rot_deg is None else board_rot_deg
    b_trans = trans_m if board_trans_m is None else board_trans_m
    errs: dict[str, list] = {m: [] for m in OPENCV + ("refined",) + REFS}
    fails = {m: 0 for m in errs}
    init_counts: dict[str, int] = {}
    t_refine = []
    # the bound of the generator's noise: board poses perturbed (pose model) or, without board-pose
    # noise, corners with pixel noise (corner model); both together have no bound here
    bound = "pose" if pixel_px == 0 and b_rot > 0 and b_trans > 0 else \
        "corners" if pixel_px > 0 and b_rot == 0 and b_trans == 0 else None
    bound_rot, bound_trans = [], []
    for k in range(sets):
        d = S.synthetic_pairs(setup, poses, np.random.default_rng(seed + k), rot_deg, trans_m, pixel_px,
                              board_rot_noise_deg=b_rot, board_trans_noise_m=b_trans)
        if bound:
            b_rng = np.random.default_rng(seed + k + 500)
            r_deg, t_m = crlb_errors(setup, d["T_handeye"], d["T_other"], d["T_base_from_flange"], d["T_cam_from_target"],
                                     rot_deg, trans_m, b_rot, b_trans, b_rng) if bound == "pose" else \
                crlb_corner_errors(setup, d["T_handeye"], d["T_other"], d["T_base_from_flange"], d["K"],
                                   d["object_points"], rot_deg, trans_m, pixel_px, b_rng)
            bound_rot.append(r_deg)
            bound_trans.append(t_m)
        F, C, K, dist = d["T_base_from_flange_noisy"], d["T_cam_from_target_noisy"], d["K"], d["dist"]
        obj, img = d["object_points_list"], d["image_points_list"]
        sols, rms = {}, {}
        for m in OPENCV:
            try:
                X, Y = he.solve(setup, F, C, m)
                if not np.all(np.isfinite(X)):
                    raise ValueError("non-finite")
            except Exception:  # noqa: BLE001 - a failing solver is counted, as the stage reports it
                fails[m] += 1
                continue
            sols[m] = (X, Y)
            rms[m] = he.reprojection(setup, X, Y, F, obj, img, K, dist)[0]
            errs[m].append((rot_err_deg(X, d["T_handeye"]), trans_err_m(X, d["T_handeye"])))
        best = min(rms, key=rms.get)
        init_counts[best] = init_counts.get(best, 0) + 1
        t0 = time.perf_counter()
        r = he.refine(setup, *sols[best], F, obj, img, K, dist, **stage.refine_options(stage.Params(setup=setup)))
        t_refine.append(time.perf_counter() - t0)
        errs["refined"].append((rot_err_deg(r.T_handeye, d["T_handeye"]), trans_err_m(r.T_handeye, d["T_handeye"])))
        full = stage.refine_options(stage.Params(setup=setup, refine_pixel_sigma_px=max(pixel_px, 0.05),
                                                 refine_board_rot_sigma_deg=b_rot, refine_board_trans_sigma_m=b_trans))
        refs = {"refined_board_pose_prior": lambda: he.refine(setup, *sols[best], F, obj, img, K, dist, **full).T_handeye[None],
                "ref_pose_ml": lambda: ref_pose_ml(setup, *sols[best], F, C, rot_deg, trans_m, b_rot, b_trans)}
        for name, f in refs.items():
            try:
                X = f()[0]
            except Exception:  # noqa: BLE001
                fails[name] += 1
                continue
            errs[name].append((rot_err_deg(X, d["T_handeye"]), trans_err_m(X, d["T_handeye"])))
    out = {"methods": {m: _stats(errs[m], fails[m]) for m in errs}, "refine_init_method_counts": init_counts,
           "refine_time_median_s": float(np.median(t_refine))}
    ms = out["methods"]
    best_r = min(OPENCV, key=lambda m: ms[m]["rot_median_deg"])
    best_t = min(OPENCV, key=lambda m: ms[m]["trans_median_m"])
    if bound:
        # the errors an efficient unbiased estimator would make on these data sets, pooled like the rows
        r_all, t_all = np.concatenate(bound_rot), np.concatenate(bound_trans)
        out["crlb"] = {"rot_median_deg": float(np.median(r_all)), "rot_p90_deg": float(np.percentile(r_all, 90)),
                       "trans_median_m": float(np.median(t_all)), "trans_p90_m": float(np.percentile(t_all, 90)),
                       "draws_per_set": len(bound_rot[0]), "noise_model": bound}
        out["ratio_rotation_crlb_over_best"] = out["crlb"]["rot_median_deg"] / ms[best_r]["rot_median_deg"]
        out["ratio_translation_crlb_over_best"] = out["crlb"]["trans_median_m"] / ms[best_t]["trans_median_m"]
    out["best_opencv_rotation"] = best_r
    out["best_opencv_translation"] = best_t
    out["ratio_rotation_refined_over_best"] = ms["refined"]["rot_median_deg"] / ms[best_r]["rot_median_deg"]
    out["ratio_translation_refined_over_best"] = ms["refined"]["trans_median_m"] / ms[best_t]["trans_median_m"]
    rank_r = {m: i for i, m in enumerate(sorted(OPENCV, key=lambda m: ms[m]["rot_median_deg"]))}
    rank_t = {m: i for i, m in enumerate(sorted(OPENCV, key=lambda m: ms[m]["trans_median_m"]))}
    single = min(OPENCV, key=lambda m: (rank_r[m] + rank_t[m], ms[m]["rot_median_deg"] / ms[best_r]["rot_median_deg"]
                                        + ms[m]["trans_median_m"] / ms[best_t]["trans_median_m"]))
    out["best_single_opencv"] = single
    for name in ("refined",) + REFS:
        out[f"ratio_rotation_{name}_over_best"] = ms[name]["rot_median_deg"] / ms[best_r]["rot_median_deg"]
        out[f"ratio_translation_{name}_over_best"] = ms[name]["trans_median_m"] / ms[best_t]["trans_median_m"]
        out[f"ratio_rotation_{name}_over_best_single"] = ms[name]["rot_median_deg"] / ms[single]["rot_median_deg"]
        out[f"ratio_translation_{name}_over_best_single"] = ms[name]["trans_median_m"] / ms[single]["trans_median_m"]
    return out


def print_synthetic(title: str, s: dict) -> None:
    print(f"\n{title} ({s['wall_s']:.1f} s)")
    print(f"  {'method':22s} {'rot med':>9s} {'rot p90':>9s} {'trans med':>10s} {'trans p90':>10s}  fail")
    for m, st in s["methods"].items():
        print(f"  {m:22s} {st['rot_median_deg']:7.4f}°  {st['rot_p90_deg']:7.4f}°  {1000 * st['trans_median_m']:7.3f} mm "
              f"{1000 * st['trans_p90_m']:7.3f} mm  {st['failures']}")
    print(f"  refined / best OpenCV: rotation {s['ratio_rotation_refined_over_best']:.3f} (vs {s['best_opencv_rotation']}), "
          f"translation {s['ratio_translation_refined_over_best']:.3f} (vs {s['best_opencv_translation']}); "
          f"refine init {s['refine_init_method_counts']}")
    if "crlb" in s:
        b = s["crlb"]
        print(f"  {'Cramer-Rao bound':22s} {b['rot_median_deg']:7.4f}°  {b['rot_p90_deg']:7.4f}°  "
              f"{1000 * b['trans_median_m']:7.3f} mm {1000 * b['trans_p90_m']:7.3f} mm  (an unbiased estimator's floor; "
              f"/ best OpenCV: rotation {s['ratio_rotation_crlb_over_best']:.3f}, "
              f"translation {s['ratio_translation_crlb_over_best']:.3f})")
    for name in ("refined",) + REFS:
        print(f"  {name:24s} / best OpenCV per metric: rotation {s[f'ratio_rotation_{name}_over_best']:.3f}, "
              f"translation {s[f'ratio_translation_{name}_over_best']:.3f};  / best single ({s['best_single_opencv']}): "
              f"rotation {s[f'ratio_rotation_{name}_over_best_single']:.3f}, "
              f"translation {s[f'ratio_translation_{name}_over_best_single']:.3f}", flush=True)


def _write_intrinsics_yaml(path: Path, K: np.ndarray, dist: np.ndarray) -> None:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.asarray(K, np.float64))
    fs.write("distortion_coefficients", np.asarray(dist, np.float64).reshape(1, -1))
    fs.release()


def end_to_end(setup: str, images: int, seed: int) -> dict:
    samples = WORK / f"samples_{setup}"
    t0 = time.perf_counter()
    gt = S.render_samples(samples, setup=setup, n_poses=images, seed=seed)
    t_render = time.perf_counter() - t0
    X_gt = gt["T_handeye"]
    key = "T_flange_from_cam" if setup == "eye_in_hand" else "T_base_from_cam"
    res: dict = {"images": images, "render_s": t_render, "samples": str(samples.relative_to(HERE.parent)), "key": key}
    yaml = WORK / "true_intrinsics.yml"
    _write_intrinsics_yaml(yaml, gt["K"], gt["dist"])
    runs = {"true_K": yaml, "calibrated_K": None}
    for name, intr in runs.items():
        t0 = time.perf_counter()
        if stage is not None:
            p = stage.Params(setup=setup, board="chessboard", board_size=(gt["board"]["cols"], gt["board"]["rows"]),
                             square_m=gt["board"]["square_m"])
            doc = stage.run(samples, WORK / f"handeye_{setup}_{name}.json", p, intrinsics=intr)
            route = "stage"
            per = {m: np.asarray(r[key]) for m, r in doc["methods"].items() if key in r}
            X = np.asarray(doc[key])
            extra = {"solution_method": doc.get("solution_method"), "reprojection_rms_px": doc.get("reprojection_rms_px"),
                     "K_error_px": float(np.abs(np.asarray(doc["K"]) - gt["K"]).max())}
        else:
            if intr is None:
                continue
            X, per, extra = _library_route(setup, samples, gt)
            route = "library"
        rec = {"route": route, "wall_s": time.perf_counter() - t0, "rot_err_deg": rot_err_deg(X, X_gt),
               "trans_err_m": trans_err_m(X, X_gt), **extra,
               "methods": {m: {"rot_err_deg": rot_err_deg(T, X_gt), "trans_err_m": trans_err_m(T, X_gt)} for m, T in per.items()}}
        rec["within_1mm_0.1deg"] = rec["rot_err_deg"] <= 0.1 and rec["trans_err_m"] <= 0.001
        res[name] = rec
    return res


def intrinsics_seeds(setup: str, images: int, seeds: list[int]) -> dict:
    """The stage on rendered samples of each seed with intrinsics calibrated from them: the focal
    lengths refined with the chain (refine_intrinsics on) against held (off, the baseline, same
    run). Per seed and mean: the transform's rotation / translation error and K's largest error."""
    samples = WORK / f"samples_{setup}_seeds"
    key = "T_flange_from_cam" if setup == "eye_in_hand" else "T_base_from_cam"
    rows: dict[str, dict[str, list[float]]] = {v: {"rot_err_deg": [], "trans_err_m": [], "K_error_px": []}
                                               for v in ("refined", "held")}
    for seed in seeds:
        gt = S.render_samples(samples, setup=setup, n_poses=images, seed=seed)
        for name, mode in (("refined", "on"), ("held", "off")):
            p = stage.Params(setup=setup, board="chessboard", board_size=(gt["board"]["cols"], gt["board"]["rows"]),
                             square_m=gt["board"]["square_m"], refine_intrinsics=mode, kfold=0)
            doc = stage.run(samples, WORK / f"handeye_{setup}_seeds_{name}.json", p)
            X = np.asarray(doc[key])
            rows[name]["rot_err_deg"].append(rot_err_deg(X, gt["T_handeye"]))
            rows[name]["trans_err_m"].append(trans_err_m(X, gt["T_handeye"]))
            rows[name]["K_error_px"].append(float(np.abs(np.asarray(doc["K"]) - gt["K"]).max()))
    out: dict = {"seeds": seeds, "images": images}
    for name, r in rows.items():
        out[name] = {**r, **{f"mean_{k}": float(np.mean(v)) for k, v in r.items()}}
    out["ratio_refined_over_held"] = {k: out["refined"][f"mean_{k}"] / out["held"][f"mean_{k}"]
                                      for k in ("rot_err_deg", "trans_err_m", "K_error_px")}
    return out


def _library_route(setup: str, samples: Path, gt: dict):
    """detect -> intrinsics.target_pose (true K) -> every solver -> refine from the lowest-RMS one."""
    import cv2

    from binpick_cli.calib import board as board_mod
    from binpick_cli.calib import intrinsics as intr

    b = board_mod.Board(kind="chessboard", cols=gt["board"]["cols"], rows=gt["board"]["rows"], square_m=gt["board"]["square_m"])
    P = b.object_points()
    K, dist = gt["K"], gt["dist"]
    obj, img, F = [], [], []
    for rec in gt["poses"]:
        det = board_mod.detect(cv2.imread(str(samples / rec["file_name"]), cv2.IMREAD_GRAYSCALE), b)
        if det is None:
            continue
        obj.append(P[det[0]])
        img.append(det[1])
        F.append(rec["T_base_from_flange"])
    F = np.asarray(F)
    C = np.array([intr.target_pose(o, q, K, dist) for o, q in zip(obj, img)])
    per, rms = {}, {}
    for m in OPENCV:
        try:
            X, Y = he.solve(setup, F, C, m)
        except Exception:  # noqa: BLE001
            continue
        per[m] = X
        rms[m] = (he.reprojection(setup, X, Y, F, obj, img, K, dist)[0], Y)
    best = min(rms, key=lambda m: rms[m][0])
    r = he.refine(setup, per[best], rms[best][1], F, obj, img, K, dist, **stage.refine_options(stage.Params(setup=setup)))
    per["refined"] = r.T_handeye
    return r.T_handeye, per, {"solution_method": "refined", "reprojection_rms_px": r.rms_px}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=50)
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--rot-noise-deg", type=float, default=0.1)
    ap.add_argument("--trans-noise-m", type=float, default=0.0005)
    ap.add_argument("--pixel-noise-px", type=float, default=0.0, help="extra corner noise on top of the pose noise")
    ap.add_argument("--corner-sets", type=int, default=25, help="data sets of the corner-noise variant (0: skip)")
    ap.add_argument("--corner-noise-px", type=float, default=0.3)
    ap.add_argument("--images", type=int, default=15)
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--intrinsics-seeds", type=int, default=7,
                    help="rendered sets per setup for refine_intrinsics on against off (0: skip)")
    args = ap.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    result: dict = {"machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                                "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS")},
                    "refine_options_stage_default": stage.refine_options(stage.Params()),
                    "synthetic_config": {"sets": args.sets, "poses": args.poses, "rot_noise_deg": args.rot_noise_deg,
                                         "trans_noise_m": args.trans_noise_m, "pixel_noise_px": args.pixel_noise_px,
                                         "noise_model": "per-axis Gaussian, local (right) perturbation; corners = "
                                                        "projection of the perturbed board pose"}}
    goals: dict = {}
    result["synthetic"] = {}
    result["synthetic_corner_noise"] = {}
    for i, setup in enumerate(S.SETUPS):
        t0 = time.perf_counter()
        s = synthetic(setup, args.sets, args.poses, args.rot_noise_deg, args.trans_noise_m, args.pixel_noise_px,
                      seed=7000 + 1000 * i)
        s["wall_s"] = time.perf_counter() - t0
        result["synthetic"][setup] = s
        print_synthetic(f"(a) synthetic {setup}: {args.sets} sets x {args.poses} poses, noise {args.rot_noise_deg} deg / "
                        f"{1000 * args.trans_noise_m} mm on the robot and the board poses", s)
        goals[f"{setup}_rotation_refined_over_best_opencv_over_0.8"] = s["ratio_rotation_refined_over_best"] / 0.8
        goals[f"{setup}_translation_refined_over_best_opencv_over_0.8"] = s["ratio_translation_refined_over_best"] / 0.8
    if args.corner_sets:
        # (a') the board detections' noise as corner noise instead (board pose from solvePnP), robot as in (a)
        for i, setup in enumerate(S.SETUPS):
            t0 = time.perf_counter()
            s = synthetic(setup, args.corner_sets, args.poses, args.rot_noise_deg, args.trans_noise_m, args.corner_noise_px,
                          seed=9000 + 1000 * i, board_rot_deg=0.0, board_trans_m=0.0)
            s["wall_s"] = time.perf_counter() - t0
            s["config"] = {"robot": [args.rot_noise_deg, args.trans_noise_m], "board_pose": [0.0, 0.0],
                           "corner_noise_px": args.corner_noise_px}
            result["synthetic_corner_noise"][setup] = s
            print_synthetic(f"(a') synthetic {setup}: {args.corner_sets} sets x {args.poses} poses, robot noise "
                            f"{args.rot_noise_deg} deg / {1000 * args.trans_noise_m} mm, corners {args.corner_noise_px} px", s)
    if not args.skip_render:
        result["end_to_end"] = {}
        for i, setup in enumerate(S.SETUPS):
            e = end_to_end(setup, args.images, seed=i)
            result["end_to_end"][setup] = e
            print(f"\n(b) end to end {setup}: {args.images} rendered images ({e['render_s']:.1f} s to render)")
            for name in ("true_K", "calibrated_K"):
                if name not in e:
                    continue
                r = e[name]
                print(f"  {name:12s} [{r['route']}] {e['key']} error {r['rot_err_deg']:.4f}° {1000 * r['trans_err_m']:.3f} mm "
                      f"(solution {r['solution_method']}, RMS {r['reprojection_rms_px']:.3f} px, {r['wall_s']:.1f} s)")
                print("     " + "  ".join(f"{m} {v['rot_err_deg']:.3f}°/{1000 * v['trans_err_m']:.2f}mm" for m, v in r["methods"].items()))
                goals[f"e2e_{setup}_{name}_rotation_over_0.1deg"] = r["rot_err_deg"] / 0.1
                goals[f"e2e_{setup}_{name}_translation_over_1mm"] = r["trans_err_m"] / 0.001
    if not args.skip_render and args.intrinsics_seeds:
        # (c) refine_intrinsics over several rendered sets (the seeds of (b) and 10, 20, ... on)
        result["intrinsics_refinement"] = {}
        for i, setup in enumerate(S.SETUPS):
            e = intrinsics_seeds(setup, args.images, [i + 10 * k for k in range(args.intrinsics_seeds)])
            result["intrinsics_refinement"][setup] = e
            print(f"\n(c) {setup}, intrinsics calibrated from the images, {len(e['seeds'])} rendered sets: mean error")
            for name in ("refined", "held"):
                r = e[name]
                print(f"  focal lengths {name:8s} {r['mean_rot_err_deg']:.4f}° {1000 * r['mean_trans_err_m']:.3f} mm, "
                      f"K {r['mean_K_error_px']:.2f} px off")
            print("  refined / held: " + ", ".join(f"{k} {v:.3f}" for k, v in e["ratio_refined_over_held"].items()))
    result["wall_s"] = time.perf_counter() - t_start
    result["goal_ratios"] = goals  # <= 1 is the goal
    print(json.dumps(goals, indent=1))
    out = HERE / "results" / "handeye.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out} ({result['wall_s']:.1f} s)")


if __name__ == "__main__":
    main()
