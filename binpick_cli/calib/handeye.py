"""Hand-eye calibration: OpenCV's AX=XB and AX=ZB solvers, a joint maximum-likelihood refinement (a
bundle adjustment over the board corners and the robot poses) and the accuracy report (pair
residuals, chain consistency, k-fold hold-out, motion-set diagnostics).

Frames (T_dst_from_src, p_dst = T @ p_src, metres; `target` = calibration board):
- eye_in_hand (camera on the flange): T_handeye = T_flange_from_cam, T_other = T_base_from_target;
  T_cam_from_target_i = inv(T_flange_from_cam) @ inv(T_base_from_flange_i) @ T_base_from_target.
- eye_to_hand (fixed camera, board on the flange): T_handeye = T_base_from_cam, T_other =
  T_flange_from_target; T_cam_from_target_i = inv(T_base_from_cam) @ T_base_from_flange_i @
  T_flange_from_target.

OpenCV's names -> ours. cv2.calibrateHandEye(gripper2base, target2cam) returns cam2gripper: with
gripper2base = T_base_from_flange and target2cam = T_cam_from_target it is T_flange_from_cam
(eye-in-hand, as written); eye-to-hand passes inv(T_base_from_flange) as gripper2base (the robot
base plays the gripper) and gets T_base_from_cam. cv2.calibrateRobotWorldHandEye(world2cam,
base2gripper) solves A X = Z B with A = world2cam = T_cam_from_target, returning base2world (X) and
gripper2cam (Z): eye-in-hand passes base2gripper = inv(T_base_from_flange) and gets X =
T_target_from_base, Z = T_cam_from_flange; eye-to-hand passes base2gripper = T_base_from_flange and
gets X = T_target_from_flange, Z = T_cam_from_base.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from binpick_cli.geometry.transforms import invert

SETUPS = ("eye_in_hand", "eye_to_hand")
METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
ROBOT_WORLD_METHODS = ("shah", "li")
ALL_METHODS = METHODS + ROBOT_WORLD_METHODS


def _check_setup(setup: str) -> None:
    if setup not in SETUPS:
        raise ValueError(f"setup: expected one of {', '.join(SETUPS)}, got {setup!r}")


def _as_stack(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"expected (N,4,4) transforms, got shape {T.shape}")
    return T


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def mean_transform(Ts: np.ndarray) -> np.ndarray:
    """Least-squares (chordal) mean of rigid transforms (N,4,4): SVD projection of the summed
    rotations onto SO(3), mean translation."""
    Ts = _as_stack(Ts)
    U, _, Vt = np.linalg.svd(Ts[:, :3, :3].sum(axis=0))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return _T(R, Ts[:, :3, 3].mean(axis=0))


def other_poses(setup: str, T_handeye: np.ndarray, T_base_from_flange: np.ndarray,
                T_cam_from_target: np.ndarray) -> np.ndarray:
    """Per pose, the board's pose through the chain (N,4,4): eye_in_hand T_base_from_target_i =
    T_base_from_flange_i @ X @ T_cam_from_target_i; eye_to_hand T_flange_from_target_i =
    inv(T_base_from_flange_i) @ X @ T_cam_from_target_i."""
    _check_setup(setup)
    G = _as_stack(T_base_from_flange) if setup == "eye_in_hand" else invert(_as_stack(T_base_from_flange))
    return G @ np.asarray(T_handeye, np.float64) @ _as_stack(T_cam_from_target)


def predict_target(setup: str, T_handeye: np.ndarray, T_other: np.ndarray, T_base_from_flange: np.ndarray) -> np.ndarray:
    """T_cam_from_target (N,4,4) that the chain predicts for each robot pose."""
    _check_setup(setup)
    G = invert(_as_stack(T_base_from_flange)) if setup == "eye_in_hand" else _as_stack(T_base_from_flange)
    return invert(np.asarray(T_handeye, np.float64)) @ G @ np.asarray(T_other, np.float64)


def _cv_lists(T: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    return ([np.ascontiguousarray(M[:3, :3]) for M in T], [np.ascontiguousarray(M[:3, 3]).reshape(3, 1) for M in T])


def solve(setup: str, T_base_from_flange: np.ndarray, T_cam_from_target: np.ndarray, method: str
          ) -> tuple[np.ndarray, np.ndarray]:
    """(T_handeye, T_other) by one OpenCV method: eye_in_hand (T_flange_from_cam, T_base_from_target),
    eye_to_hand (T_base_from_cam, T_flange_from_target). AX=XB methods give T_other as the mean of
    the per-pose chain; shah / li solve both at once. Raises ValueError for fewer than three poses or
    a method OpenCV does not have."""
    import cv2

    _check_setup(setup)
    Tbf, Tct = _as_stack(T_base_from_flange), _as_stack(T_cam_from_target)
    if len(Tbf) != len(Tct):
        raise ValueError(f"expected as many robot poses as target poses, got {len(Tbf)} and {len(Tct)}")
    if len(Tbf) < 3:
        raise ValueError(f"need at least three poses, got {len(Tbf)}")
    if method in METHODS:
        G = Tbf if setup == "eye_in_hand" else invert(Tbf)
        flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
        R, t = cv2.calibrateHandEye(*_cv_lists(G), *_cv_lists(Tct), method=flag)
        X = _T(R, t)
        return X, mean_transform(other_poses(setup, X, Tbf, Tct))
    if method in ROBOT_WORLD_METHODS:
        B = invert(Tbf) if setup == "eye_in_hand" else Tbf
        flag = getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method.upper()}")
        Rx, tx, Rz, tz = cv2.calibrateRobotWorldHandEye(*_cv_lists(Tct), *_cv_lists(B), method=flag)
        return invert(_T(Rz, tz)), invert(_T(Rx, tx))
    raise ValueError(f"method: expected one of {', '.join(ALL_METHODS)}, got {method!r}")


# -- refinement -------------------------------------------------------------------------------------
@dataclass(eq=False)
class RefineResult:
    """`rms_px` / `per_image_rms_px`: the corners' reprojection error through the chain with the
    robot poses as measured (comparable with `reprojection` of any other solution);
    `corrected_rms_px`: with the refined robot poses `T_base_from_flange` (the measured ones times
    their estimated corrections, whose sizes are `robot_correction_rot_deg` / `_trans_m`)."""
    T_handeye: np.ndarray
    T_other: np.ndarray
    rms_px: float
    per_image_rms_px: np.ndarray
    nfev: int
    initial_rms_px: float = float("nan")
    corrected_rms_px: float = float("nan")
    T_base_from_flange: np.ndarray | None = None
    robot_correction_rot_deg: np.ndarray | None = None
    robot_correction_trans_m: np.ndarray | None = None
    K: np.ndarray | None = None  # the intrinsics of the chain: refined with refine_intrinsics, else the given
    dist: np.ndarray | None = None


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return _T(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:])


def _exps(xi: np.ndarray) -> np.ndarray:
    """(N,6) [rotation vector, translation] -> (N,4,4) [exp(w), t] (the generator's perturbation)."""
    from scipy.spatial.transform import Rotation

    xi = np.asarray(xi, np.float64).reshape(-1, 6)
    T = np.tile(np.eye(4), (len(xi), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    T[:, :3, 3] = xi[:, 3:]
    return T


def project(T_cam_from_target: np.ndarray, points: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (M,2) of target points (M,3) through one pose and the OpenCV model (k1, k2, p1, p2, k3)."""
    return _project_many(np.asarray(T_cam_from_target, np.float64)[None], np.asarray(points, np.float64),
                         np.zeros(len(points), int), K, dist)


def _project_many(Tct: np.ndarray, pts: np.ndarray, img_idx: np.ndarray, K, dist) -> np.ndarray:
    R = Tct[img_idx, :3, :3]
    t = Tct[img_idx, :3, 3]
    pc = np.einsum("nij,nj->ni", R, pts) + t
    z = pc[:, 2]
    x, y = pc[:, 0] / z, pc[:, 1] / z
    d = np.zeros(5)
    dd = np.asarray(dist, np.float64).reshape(-1)[:5]
    d[:len(dd)] = dd
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = np.asarray(K, np.float64)
    return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)


def _stack_points(object_points, image_points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obj = [np.asarray(o, np.float64).reshape(-1, 3) for o in object_points]
    img = [np.asarray(p, np.float64).reshape(-1, 2) for p in image_points]
    idx = np.concatenate([np.full(len(o), i) for i, o in enumerate(obj)]) if obj else np.zeros(0, int)
    return np.concatenate(obj), np.concatenate(img), idx


def _per_image_rms(err: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    sq = np.sum(err.reshape(-1, 2) ** 2, axis=1)
    num = np.bincount(idx, weights=sq, minlength=n)
    cnt = np.maximum(np.bincount(idx, minlength=n), 1)
    return np.sqrt(num / cnt)


def reprojection(setup, T_handeye, T_other, T_base_from_flange, object_points, image_points, K, dist
                 ) -> tuple[float, np.ndarray]:
    """(RMS px over all corners, per-image RMS px) of the board corners through the full chain."""
    pts, img, idx = _stack_points(object_points, image_points)
    pred = predict_target(setup, T_handeye, T_other, T_base_from_flange)
    err = _project_many(pred, pts, idx, K, dist) - img
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))), _per_image_rms(err, idx, len(pred))


_LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")


def _rho(loss: str, z: np.ndarray) -> np.ndarray:
    """scipy's robust losses rho(z), z = r^2 at unit scale: (3, len(z)) value, first, second derivative."""
    out = np.empty((3, len(z)))
    if loss == "linear":
        out[0], out[1], out[2] = z, 1.0, 0.0
    elif loss == "huber":
        big = z > 1
        s = np.sqrt(np.where(big, z, 1.0))
        out[0] = np.where(big, 2 * s - 1, z)
        out[1] = np.where(big, 1 / s, 1.0)
        out[2] = np.where(big, -0.5 / s ** 3, 0.0)
    elif loss == "soft_l1":
        t = 1 + z
        out[0], out[1], out[2] = 2 * (np.sqrt(t) - 1), t ** -0.5, -0.5 * t ** -1.5
    elif loss == "cauchy":
        out[0], out[1], out[2] = np.log1p(z), 1 / (1 + z), -1 / (1 + z) ** 2
    elif loss == "arctan":
        out[0], out[1], out[2] = np.arctan(z), 1 / (1 + z ** 2), -2 * z / (1 + z ** 2) ** 2
    else:
        raise ValueError(f"loss: expected one of {', '.join(_LOSSES)}, got {loss!r}")
    return out


def refine(setup: str, T_handeye0: np.ndarray, T_other0: np.ndarray, T_base_from_flange: np.ndarray,
           object_points: list[np.ndarray], image_points: list[np.ndarray], K: np.ndarray, dist: np.ndarray,
           loss: str = "huber", f_scale_px: float = 1.0, pixel_sigma_px: float = 0.5,
           robot_rot_sigma_deg: float = 0.1, robot_trans_sigma_m: float = 0.0005,
           board_rot_sigma_deg: float = 0.0, board_trans_sigma_m: float = 0.0, max_nfev: int = 200,
           refine_intrinsics: bool = False) -> RefineResult:
    """Maximum-likelihood bundle adjustment of the hand-eye chain (intrinsics fixed unless
    refine_intrinsics).

    Unknowns: the hand-eye transform and T_other (both perturbed on the left, T = exp(xi) @ T0), and
    per pose a correction of the measured robot pose, T_base_from_flange_i @ [exp(w_i), dt_i] (w, dt in
    the flange frame). Residuals: every corner's reprojection error / `pixel_sigma_px` (px, the
    corner noise; robust `loss` -- scipy's linear / huber / soft_l1 / cauchy / arctan -- with scale
    `f_scale_px` in px, on these residuals only) and the Gaussian prior of the robot's pose noise,
    w_i / `robot_rot_sigma_deg` (deg per axis of the rotation vector) and dt_i /
    `robot_trans_sigma_m` (m per axis). A sigma of 0 holds that part of the robot poses exact; both 0
    is the reprojection-only refinement with exact robot poses. Defaults: 0.5 px, 0.1 deg, 0.5 mm.

    Optionally (`board_rot_sigma_deg` / `board_trans_sigma_m` > 0, default 0: off) a per-image
    correction of the board pose, T_cam_from_target_i @ [exp(v_i), dp_i] in the target frame, with its
    Gaussian prior: detection errors that move the whole board rigidly (correlated corner errors)
    rather than independent corner noise.

    With refine_intrinsics, K's focal lengths fx and fy are unknowns too (principal point, skew and
    distortion stay as given): intrinsics calibrated from the same board views alone confuse focal
    length with distance when the views vary little in depth (a board held in front of a fixed
    camera), and the robot's measured motions fix that scale. (Freeing cx, cy as well gave about
    the same translations and worse rotations on bench-handeye's rendered sets, the principal point
    trading against the camera's rotation; freeing k1, k2, p1, p2 too, worse still.)

    Without noise the exact solution has zero residuals and zero corrections: it is recovered
    exactly. The Jacobian's sparsity (each image's corners see the two transforms and that pose's
    own corrections) makes its finite differences cost 12 + 6 residual evaluations whatever the
    number of poses; scipy's least_squares (trf) solves with that Jacobian, the robust loss on the
    pixel rows only (a callable loss: the prior rows stay plain squares).
    """
    from scipy.optimize import least_squares

    _check_setup(setup)
    if loss not in _LOSSES:
        raise ValueError(f"loss: expected one of {', '.join(_LOSSES)}, got {loss!r}")
    if not pixel_sigma_px > 0 or not f_scale_px > 0:
        raise ValueError("pixel_sigma_px and f_scale_px: expected > 0")
    sig = [robot_rot_sigma_deg, robot_trans_sigma_m, board_rot_sigma_deg, board_trans_sigma_m]
    if min(sig) < 0 or not np.all(np.isfinite(sig)):
        raise ValueError("robot/board sigmas: expected >= 0")
    Tbf = _as_stack(T_base_from_flange)
    n = len(Tbf)
    pts, img, idx = _stack_points(object_points, image_points)
    X0, Y0 = np.asarray(T_handeye0, np.float64), np.asarray(T_other0, np.float64)

    def active(rot_deg, trans_m):  # which of the 6 correction components are free, and their sigmas
        s = np.r_[[np.deg2rad(rot_deg)] * 3, [trans_m] * 3]
        return np.flatnonzero(s > 0), s

    r_on, r_sig = active(robot_rot_sigma_deg, robot_trans_sigma_m)
    b_on, b_sig = active(board_rot_sigma_deg, board_trans_sigma_m)
    kr, kb = len(r_on), len(b_on)
    K0 = np.asarray(K, np.float64)
    d0 = np.zeros(5)
    dd = np.asarray(dist, np.float64).reshape(-1)[:5]
    d0[:len(dd)] = dd
    ni = 2 if refine_intrinsics else 0  # fx, fy as offsets (px) from the given
    g0 = 12 + ni  # the global unknowns, then the per-pose corrections
    n_par = g0 + n * (kr + kb)
    n_pix = 2 * len(pts)

    def camera(p):
        if not ni:
            return K0, d0
        Kp = K0.copy()
        Kp[0, 0], Kp[1, 1] = K0[0, 0] + p[12], K0[1, 1] + p[13]
        return Kp, d0

    def unpack(p):
        X, Y = _exp_se3(p[:6]) @ X0, _exp_se3(p[6:12]) @ Y0
        dr = np.zeros((n, 6))
        dr[:, r_on] = p[g0:g0 + n * kr].reshape(n, kr) * r_sig[r_on]
        db = np.zeros((n, 6))
        db[:, b_on] = p[g0 + n * kr:].reshape(n, kb) * b_sig[b_on]
        return X, Y, Tbf @ _exps(dr) if kr else Tbf, _exps(db) if kb else None

    def chain(X, Y, F, dB):
        G = invert(F) if setup == "eye_in_hand" else F
        C = invert(X) @ G @ Y
        return C @ dB if dB is not None else C

    def fun(p):
        X, Y, F, dB = unpack(p)
        pix = (_project_many(chain(X, Y, F, dB), pts, idx, *camera(p)) - img).ravel() / pixel_sigma_px
        return np.concatenate([pix, p[g0:]])

    c2 = (f_scale_px / pixel_sigma_px) ** 2

    def rho(z):  # robust on the pixel residuals, plain squares on the prior
        out = np.empty((3, len(z)))
        out[0, n_pix:], out[1, n_pix:], out[2, n_pix:] = z[n_pix:], 1.0, 0.0
        r = _rho(loss, z[:n_pix] / c2)
        out[0, :n_pix], out[1, :n_pix], out[2, :n_pix] = c2 * r[0], r[1], r[2] / c2
        return out

    # Jacobian by forward differences in 12 (+ 2) + kr + kb evaluations: each image's corners see
    # the two transforms (and the intrinsics) and only that pose's corrections, so one correction
    # component of every pose is stepped at once; the prior rows are the identity.
    pose_of_row = idx[np.arange(n_pix) // 2]
    groups = [(c, None) for c in range(g0)] + [(g0 + j, kr) for j in range(kr)] + \
        [(g0 + n * kr + j, kb) for j in range(kb)]
    h = 1e-7

    def jac(p):
        f0 = fun(p)[:n_pix]
        Jd = np.zeros((len(f0) + n * (kr + kb), n_par))
        for c0, k in groups:
            q = p.copy()
            if k is None:
                q[c0] += h
                Jd[:n_pix, c0] = (fun(q)[:n_pix] - f0) / h
            else:
                cols = c0 + np.arange(n) * k
                q[cols] += h
                Jd[np.arange(n_pix), cols[pose_of_row]] = (fun(q)[:n_pix] - f0) / h
        d = np.arange(n * (kr + kb))
        Jd[n_pix + d, g0 + d] = 1.0
        return Jd

    err0 = (_project_many(chain(X0, Y0, Tbf, None), pts, idx, K0, d0) - img)
    sol = least_squares(fun, np.zeros(n_par), jac=jac, loss=rho, method="trf", x_scale="jac", max_nfev=max_nfev,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    x, nfev = sol.x, int(sol.nfev)
    res_fun = fun(x)
    X, Y, F, dB = unpack(x)
    K1, d1 = camera(x)
    err = _project_many(chain(X, Y, Tbf, None), pts, idx, K1, d1) - img  # through the measured robot poses
    err_c = res_fun[:n_pix].reshape(-1, 2) * pixel_sigma_px
    D = invert(Tbf) @ F
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if len(e) else float("nan")  # noqa: E731
    return RefineResult(T_handeye=X, T_other=Y, rms_px=rms(err), per_image_rms_px=_per_image_rms(err, idx, n),
                        nfev=nfev, initial_rms_px=rms(err0), corrected_rms_px=rms(err_c),
                        T_base_from_flange=F, robot_correction_rot_deg=_angles_deg(D[:, :3, :3]),
                        robot_correction_trans_m=np.linalg.norm(D[:, :3, 3], axis=1), K=K1,
                        dist=np.asarray(dist, np.float64).reshape(-1).copy())


# -- report -----------------------------------------------------------------------------------------
def _angles_deg(R: np.ndarray) -> np.ndarray:
    tr = np.trace(R, axis1=-2, axis2=-1)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(v, axis=-1), (tr - 1) / 2))  # precise near 0 and 180


def _stats(v: np.ndarray) -> dict:
    v = np.asarray(v, np.float64)
    if v.size == 0:
        return {"median": None, "mean": None, "max": None}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "max": float(np.max(v))}


def _motions(setup: str, T_base_from_flange: np.ndarray, T_cam_from_target: np.ndarray | None = None):
    """All pairs i < j: robot motions A_ij and camera motions B_ij with A X = X B."""
    Tbf = _as_stack(T_base_from_flange)
    G = Tbf if setup == "eye_in_hand" else invert(Tbf)
    i, j = np.triu_indices(len(G), k=1)
    A = invert(G[i]) @ G[j]
    if T_cam_from_target is None:
        return A, None
    C = _as_stack(T_cam_from_target)
    B = C[i] @ invert(C[j])
    return A, B


def residuals(setup, T_handeye, T_other, T_base_from_flange, T_cam_from_target) -> dict:
    """Accuracy figures of one solution. `pairs`: over all pose pairs, the rotation (deg) and
    translation (m) of inv(X B) @ (A X) (A the robot motion, B the camera motion; zero for a perfect
    calibration). `chain`: per pose, the measured T_cam_from_target against the one the chain
    (T_handeye, T_other) predicts (rotation deg, translation m), with the per-pose lists."""
    _check_setup(setup)
    X = np.asarray(T_handeye, np.float64)
    A, B = _motions(setup, T_base_from_flange, T_cam_from_target)
    AX, XB = A @ X, X @ B
    E = invert(XB) @ AX
    rot = _angles_deg(E[:, :3, :3])
    trans = np.linalg.norm(AX[:, :3, 3] - XB[:, :3, 3], axis=1)
    pred = predict_target(setup, X, T_other, T_base_from_flange)
    C = _as_stack(T_cam_from_target)
    crot = _angles_deg(np.swapaxes(pred[:, :3, :3], 1, 2) @ C[:, :3, :3])
    ctrans = np.linalg.norm(pred[:, :3, 3] - C[:, :3, 3], axis=1)
    return {"num_pairs": int(len(A)), "rotation_deg": _stats(rot), "translation_m": _stats(trans),
            "chain": {"rotation_deg": _stats(crot), "translation_m": _stats(ctrans),
                      "per_pose_rotation_deg": [float(v) for v in crot],
                      "per_pose_translation_m": [float(v) for v in ctrans]}}


def kfold(setup, T_base_from_flange, T_cam_from_target, method, k=5, object_points=None, image_points=None,
          K=None, dist=None, init_method: str = "park", loss: str = "huber", f_scale_px: float = 1.0,
          **refine_options) -> dict:
    """k-fold hold-out: pose i goes to fold i % k; each fold is predicted by the solution of the
    other k-1 folds (T_handeye and T_other solved on them) and compared with its measured
    T_cam_from_target (rotation deg, translation m) and, with the corners given, the held-out
    corners' reprojection RMS (px). `method` "refined" solves the training folds with `init_method`
    and refines on their corners (`loss`, `f_scale_px` and `refine_options` go to `refine`); the
    held-out poses are predicted from their measured robot poses."""
    Tbf, Tct = _as_stack(T_base_from_flange), _as_stack(T_cam_from_target)
    n = len(Tbf)
    k = int(min(k, n))
    folds = np.arange(n) % k
    rot, trans, px_sq, px_n = np.full(n, np.nan), np.full(n, np.nan), 0.0, 0
    have_pts = object_points is not None and image_points is not None and K is not None
    if method == "refined" and not have_pts:
        raise ValueError("method: refined hold-out needs the board corners and intrinsics")
    failed = 0
    for f in range(k):
        test, train = np.flatnonzero(folds == f), np.flatnonzero(folds != f)
        if len(train) < 3 or len(test) == 0:
            continue
        Kf, df = K, dist  # the held-out corners go through the fold's intrinsics (refined with refine_intrinsics)
        try:
            X, Y = solve(setup, Tbf[train], Tct[train], init_method if method == "refined" else method)
            if method == "refined":
                r = refine(setup, X, Y, Tbf[train], [object_points[i] for i in train], [image_points[i] for i in train],
                           K, dist, loss=loss, f_scale_px=f_scale_px, **refine_options)
                X, Y, Kf, df = r.T_handeye, r.T_other, r.K, r.dist
        except Exception:  # an OpenCV solver that fails on a fold is reported, not fatal
            failed += 1
            continue
        if not np.all(np.isfinite(X)) or not np.all(np.isfinite(Y)):
            failed += 1
            continue
        pred = predict_target(setup, X, Y, Tbf[test])
        rot[test] = _angles_deg(np.swapaxes(pred[:, :3, :3], 1, 2) @ Tct[test, :3, :3])
        trans[test] = np.linalg.norm(pred[:, :3, 3] - Tct[test, :3, 3], axis=1)
        if have_pts:
            pts, img, idx = _stack_points([object_points[i] for i in test], [image_points[i] for i in test])
            err = _project_many(pred, pts, idx, Kf, df) - img
            px_sq += float(np.sum(err ** 2))
            px_n += len(err)
    ok = np.isfinite(rot)
    out = {"k": k, "method": method, "num_predicted": int(ok.sum()), "failed_folds": failed,
           "rotation_deg": _stats(rot[ok]), "translation_m": _stats(trans[ok])}
    if have_pts:
        out["reprojection_rms_px"] = float(np.sqrt(px_sq / px_n)) if px_n else None
    return out


def diagnose(T_base_from_flange: np.ndarray, setup: str = "eye_in_hand", min_poses: int = 10,
             min_rotation_deg: float = 30.0) -> list[str]:
    """Warnings about the motion set: fewer than `min_poses` poses, a largest relative rotation under
    `min_rotation_deg`, rotation axes all near-parallel (the translation along them is then
    unobservable), or no rotation at all (degenerate: the rotation of X is undetermined)."""
    Tbf = _as_stack(T_base_from_flange)
    out: list[str] = []
    n = len(Tbf)
    if n < min_poses:
        out.append(f"only {n} poses: at least {min_poses} well-spread poses are recommended")
    if n < 2:
        return out
    A, _ = _motions(setup, Tbf)
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(A[:, :3, :3]).as_rotvec()
    ang = np.degrees(np.linalg.norm(rv, axis=1))
    if ang.max() < 1.0:
        out.append("degenerate motion set: the robot poses do not rotate (pure translation), the hand-eye "
                   "rotation is undetermined")
        return out
    if ang.max() < min_rotation_deg:
        out.append(f"too little rotation diversity: the largest relative rotation is {ang.max():.1f} deg "
                   f"(< {min_rotation_deg:g} deg); errors grow as the rotations shrink")
    axes = rv[ang > 2.0] / np.linalg.norm(rv[ang > 2.0], axis=1, keepdims=True)
    if len(axes) >= 1:
        w = np.sort(np.linalg.eigvalsh(axes.T @ axes / len(axes)))[::-1]
        if w[1] < 0.01:
            out.append("degenerate motion set: all relative rotations are about one axis; the translation "
                       "along it is undetermined (rotate about at least two non-parallel axes)")
        elif w[1] < 0.05:
            out.append(f"rotation axes are near-parallel (second axis spread {w[1]:.3f}); rotate about more "
                       f"varied axes")
    return out


def disambiguate_flips(setup: str, T_base_from_flange: np.ndarray, T_cam_from_target: np.ndarray,
                       T_flip: np.ndarray, max_sweeps: int = 10) -> np.ndarray:
    """For a 180-degree-symmetric board, which detections (N,) bool have the reversed corner order:
    the choice per image that makes the camera motions' rotation angles match the robot's (angle(A_ij)
    = angle(B_ij) for A X = X B, whatever X), by coordinate descent from "none flipped". A flipped
    image's pose is T_cam_from_target @ T_flip with its corners reversed."""
    Tbf, Tct = _as_stack(T_base_from_flange), _as_stack(T_cam_from_target)
    n = len(Tbf)
    G = Tbf if setup == "eye_in_hand" else invert(Tbf)
    RA = np.swapaxes(G[:, None, :3, :3], -1, -2) @ G[None, :, :3, :3]
    angA = _angles_deg(RA)
    cand = np.stack([Tct[:, :3, :3], (Tct @ T_flip)[:, :3, :3]])  # (2,N,3,3)
    flip = np.zeros(n, bool)
    for _ in range(max_sweeps):
        changed = False
        for j in range(n):
            cur = cand[flip.astype(int), np.arange(n)]  # (N,3,3)
            costs = []
            for s in (0, 1):
                RB = cur @ cand[s, j].T  # B_ij = R_i R_j^T
                d = np.abs(_angles_deg(RB) - angA[:, j])
                d[j] = 0
                costs.append(np.sum(np.minimum(d, 20.0)))
            best = bool(np.argmin(costs))
            if best != flip[j] and costs[int(best)] < costs[int(flip[j])] - 1e-9:
                flip[j] = best
                changed = True
        if not changed:
            break
    if flip.sum() > n / 2:  # keep the majority's frame
        flip = ~flip
    return flip
