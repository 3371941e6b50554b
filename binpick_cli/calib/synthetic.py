"""Synthetic hand-eye data with exact ground truth, for tests and benchmarks (issue 7).

Two generators:

- `synthetic_pairs(setup, n_poses, rng, ...)`: pose pairs and board-corner observations computed in
  closed form (no rendering), with controlled noise.
- `render_samples(out_dir, setup, ...)`: a pybullet world with the Franka Panda of pybullet_data
  (joint configurations from IK), a chessboard rendered by TinyRenderer through the K-based
  matrices of `render/gl_camera.py`, written as a samples folder.

Frames (DESIGN.md section 4): `T_dst_from_src`, p_dst = T @ p_src, metres; `cam` is the OpenCV
optical frame; `target` is the board frame (corners at z = 0; the camera sees the board from the
target's -z side, i.e. target z points away from the camera, as solvePnP returns it for a board
seen from its printed side). `base` = pybullet's world (the Panda's base sits at the origin).

The chain, per pose i, both setups with the same names as `calib.handeye.solve`:

    eye_in_hand:  T_base_from_flange_i @ T_flange_from_cam @ T_cam_from_target_i = T_base_from_target
                  (T_handeye = T_flange_from_cam, T_other = T_base_from_target, both fixed)
    eye_to_hand:  T_base_from_flange_i @ T_flange_from_target = T_base_from_cam @ T_cam_from_target_i
                  (T_handeye = T_base_from_cam, T_other = T_flange_from_target, both fixed)

Noise model of `synthetic_pairs` (all Gaussian, seeded by `rng`):

- robot: T_base_from_flange_noisy = T_base_from_flange @ dT, dT = [exp(w), dt] with each of the three
  components of the rotation vector w ~ N(0, rot_noise_deg^2) and each of dt ~ N(0, trans_noise_m^2)
  (per axis, in the flange frame: a local perturbation of the measured pose);
- board detections: the same perturbation model applied to T_cam_from_target, in the target frame
  (a direct pose perturbation); the observed corners `image_points` are the projection of that
  perturbed pose, plus N(0, pixel_noise_px^2) per pixel coordinate. When pixel_noise_px > 0 the
  noisy T_cam_from_target is re-solved by solvePnP (iterative, from the perturbed pose) on those
  noisy corners, so that the pose pairs and the corners fed to a refinement always carry the same
  information. `image_points_true` are the noise-free projections.

The samples folder written by `render_samples`:

    out_dir/
      images/NNNNNN.png      8-bit RGB, image_id = NNNNNN (0, 1, 2, ...)
      robot_poses.json       binpick.robot_poses v1: {"poses": [{"image_id", "T_base_from_flange"}]}
      ground_truth.json      binpick.handeye_ground_truth v1 (see `render_samples`)
      meta.json              binpick.meta provenance sidecar
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from binpick_cli.geometry.rotations import look_at_matrix, matrix_from_rotvec, matrix_from_quat_xyzw, quat_xyzw_from_matrix

SETUPS = ("eye_in_hand", "eye_to_hand")
GROUND_TRUTH_SCHEMA = "binpick.handeye_ground_truth"
GROUND_TRUTH_SCHEMA_VERSION = 1
PANDA_URDF = "franka_panda/panda.urdf"
FLANGE_LINK = "panda_link8"  # Franka's flange frame (the hand is mounted on it, rotated -45 deg about z)


@dataclass(frozen=True)
class _Chessboard:
    """Stand-in for calib.board.Board when that module is not importable (same fields)."""
    kind: str = "chessboard"
    cols: int = 9
    rows: int = 6
    square_m: float = 0.025
    marker_m: float = 0.0
    dictionary: str = "DICT_5X5_250"

    def object_points(self) -> np.ndarray:
        return chessboard_object_points(self.cols, self.rows, self.square_m)


def chessboard_object_points(cols: int, rows: int, square_m: float) -> np.ndarray:
    """(cols*rows, 3) inner corners in the target frame, OpenCV order: index = r * cols + c at
    (c * square_m, r * square_m, 0); the origin is the first inner corner."""
    c, r = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([c.ravel() * square_m, r.ravel() * square_m, np.zeros(cols * rows)], axis=1).astype(np.float64)


def default_board():
    """A 9x6 (inner corners) chessboard of 25 mm squares: calib.board.Board if it exists."""
    try:
        from binpick_cli.calib.board import Board
        return Board(kind="chessboard", cols=9, rows=6, square_m=0.025)
    except Exception:  # noqa: BLE001 - the library may not exist yet or differ; the stand-in is enough here
        return _Chessboard()


def board_object_points(board) -> np.ndarray:
    if hasattr(board, "object_points"):
        return np.asarray(board.object_points(), dtype=np.float64)
    return chessboard_object_points(board.cols, board.rows, board.square_m)


def default_K(image_size_wh=(640, 480)) -> np.ndarray:
    """fx = fy = 0.9375 W (600 px at 640 wide: about 56 x 44 deg), principal point a little off centre."""
    W, H = image_size_wh
    f = 0.9375 * W
    return np.array([[f, 0.0, 0.5 * W + 1.7], [0.0, f, 0.5 * H - 2.3], [0.0, 0.0, 1.0]])


def _T(R=None, t=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _rot(axis: str, angle_rad: float) -> np.ndarray:
    i = "xyz".index(axis)
    v = np.zeros(3)
    v[i] = angle_rad
    return matrix_from_rotvec(v)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def perturb(T: np.ndarray, rng: np.random.Generator, rot_sigma_deg: float, trans_sigma_m: float) -> np.ndarray:
    """T @ dT, dT = [exp(w), dt], w ~ N(0, rot_sigma^2 I3) (radians of rot_sigma_deg), dt ~ N(0, trans_sigma^2 I3)."""
    w = rng.normal(scale=np.deg2rad(rot_sigma_deg), size=3)
    dt = rng.normal(scale=trans_sigma_m, size=3)
    return T @ _T(matrix_from_rotvec(w), dt)


def project(K: np.ndarray, T_cam_from_target: np.ndarray, points_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv (M,2), z (M,)) of target points through T_cam_from_target and K (no distortion)."""
    p = points_target @ T_cam_from_target[:3, :3].T + T_cam_from_target[:3, 3]
    uvw = p @ K.T
    return uvw[:, :2] / uvw[:, 2:3], p[:, 2]


def in_view(K, T_cam_from_target, points_target, image_size_wh, margin_px: float = 10.0, min_z_m: float = 0.05) -> bool:
    """All points in front of the camera and at least margin_px inside the image (pixel centres at integers)."""
    uv, z = project(K, T_cam_from_target, points_target)
    W, H = image_size_wh
    return bool(np.all(z > min_z_m) and np.all(uv[:, 0] >= margin_px) and np.all(uv[:, 0] <= W - 1 - margin_px)
                and np.all(uv[:, 1] >= margin_px) and np.all(uv[:, 1] <= H - 1 - margin_px))


def board_centre(object_points: np.ndarray) -> np.ndarray:
    return 0.5 * (object_points.min(axis=0) + object_points.max(axis=0))


# ---------------------------------------------------------------------------------------------------
# Ground-truth layout of the two setups


def true_handeye(setup: str, rng: np.random.Generator, object_points: np.ndarray, for_panda: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(T_handeye, T_other) of a plausible cell.

    eye_in_hand: the camera 5-10 cm off the tool axis and 2-6 cm forward of the flange, looking along
    the tool axis (+z of the flange) within 5 deg, any roll; the board on the table 0.45-0.6 m in
    front of the robot, printed side up, any yaw. With `for_panda` the offset lies along the hand's
    x axis (perpendicular to the fingers' travel), outside the hand's body.
    eye_to_hand: a fixed camera about 1 m above the table (0.95-1.05 m), looking down within 10 deg at
    the workspace in front of the robot; the board held 12-14 cm ahead of the flange on the tool
    axis, its printed side facing away from the flange (along +z of the flange), any roll.
    """
    c = board_centre(object_points)
    if setup == "eye_in_hand":
        if for_panda:
            phi = -np.pi / 4  # the hand's x axis in the flange frame (panda_hand_joint: -45 deg about z)
            r, z = 0.075, 0.045
        else:
            phi, r, z = rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.10), rng.uniform(0.02, 0.06)
        t = np.array([r * np.cos(phi), r * np.sin(phi), z])
        # camera x along the offset direction: the hand then lies at the image's left edge, outside the view
        R = _rot("z", phi) @ matrix_from_rotvec(_random_unit(rng) * np.deg2rad(rng.uniform(0.0, 5.0)))
        if not for_panda:
            R = _rot("z", rng.uniform(-np.pi, np.pi)) @ R
        X = _T(R, t)
        yaw = rng.uniform(-np.pi, np.pi)
        R_bt = _rot("z", yaw) @ _rot("x", np.pi)  # target z down: the camera looks at it from above
        p = np.array([rng.uniform(0.45, 0.6), rng.uniform(-0.1, 0.1), 0.0])
        Z = _T(R_bt, p - R_bt @ c)  # board centre at p
        return X, Z
    if setup == "eye_to_hand":
        eye = np.array([rng.uniform(0.45, 0.6), rng.uniform(-0.1, 0.1), rng.uniform(0.95, 1.05)])
        tilt = _random_unit(rng) * np.array([1.0, 1.0, 0.0])
        tilt /= max(np.linalg.norm(tilt), 1e-12)
        look = eye + np.array([0, 0, -1.0]) + tilt * np.tan(np.deg2rad(rng.uniform(0.0, 10.0)))
        R = look_at_matrix(eye, look, up_hint=np.array([np.cos(rng.uniform(-np.pi, np.pi)), 0.3, 0.0]))
        X = _T(R, eye)
        R_ft = _rot("z", rng.uniform(-np.pi, np.pi)) @ _rot("x", np.pi)  # target z toward the flange
        p = np.array([0.0, 0.0, rng.uniform(0.12, 0.14)])
        Y = _T(R_ft, p - R_ft @ c)
        return X, Y
    raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")


def sample_view(setup: str, rng: np.random.Generator, object_points: np.ndarray, K, image_size_wh,
                T_handeye: np.ndarray, max_tries: int = 2000) -> np.ndarray:
    """A T_cam_from_target with every corner in view (10 px margin): eye_in_hand, the camera 0.3-0.5 m
    from the board centre, up to 35 deg off the board's normal, looking within ~2 cm of the centre,
    rolled +-45 deg about the nominal; eye_to_hand, the board 0.5-0.75 m below the camera anywhere
    in view, tilted up to 35 deg about a random axis, rolled +-45 deg."""
    c = board_centre(object_points)
    for _ in range(max_tries):
        if setup == "eye_in_hand":
            d = rng.uniform(0.3, 0.5)
            axis = _random_unit(rng) * np.array([1.0, 1.0, 0.0])
            axis /= max(np.linalg.norm(axis), 1e-12)
            tilt = np.deg2rad(rng.uniform(0.0, 35.0))
            view_dir = matrix_from_rotvec(axis * tilt) @ np.array([0.0, 0.0, -1.0])  # from the board to the camera
            eye = c + d * view_dir
            aim = c + np.r_[rng.uniform(-0.02, 0.02, size=2), 0.0]
            R = look_at_matrix(eye, aim, up_hint=np.array([0.0, -1.0, 0.0]))  # image y ~ target y
            R = R @ _rot("z", np.deg2rad(rng.uniform(-45.0, 45.0)))
            C = _inv(_T(R, eye))
        else:
            depth = rng.uniform(0.5, 0.75)
            W, H = image_size_wh
            uv = np.array([rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H, 1.0])
            p = np.linalg.solve(K, uv) * depth
            tilt = matrix_from_rotvec(_random_unit(rng) * np.deg2rad(rng.uniform(0.0, 35.0)))
            R = tilt @ _rot("z", np.deg2rad(rng.uniform(-45.0, 45.0)))  # target z ~ camera z (away)
            C = _T(R, p - R @ c)
        if in_view(K, C, object_points, image_size_wh):
            return C
    raise RuntimeError("could not sample a view with the whole board in the image")


def flange_from_view(setup: str, C: np.ndarray, T_handeye: np.ndarray, T_other: np.ndarray) -> np.ndarray:
    """T_base_from_flange that puts the camera/board at T_cam_from_target C."""
    if setup == "eye_in_hand":  # F X C = Z
        return T_other @ _inv(C) @ _inv(T_handeye)
    return T_handeye @ C @ _inv(T_other)  # F Y = X C


def view_from_flange(setup: str, F: np.ndarray, T_handeye: np.ndarray, T_other: np.ndarray) -> np.ndarray:
    """T_cam_from_target of the chain for the flange pose F."""
    if setup == "eye_in_hand":
        return _inv(T_handeye) @ _inv(F) @ T_other
    return _inv(T_handeye) @ F @ T_other


def _solve_pnp(object_points, image_points, K, T_init) -> np.ndarray:
    import cv2

    from binpick_cli.geometry.rotations import rotvec_from_matrix

    rvec = rotvec_from_matrix(T_init[:3, :3]).reshape(3, 1)
    tvec = T_init[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec = cv2.solvePnP(object_points.astype(np.float64), image_points.astype(np.float64), K, np.zeros(5),
                                  rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return T_init
    return _T(matrix_from_rotvec(rvec.ravel()), tvec.ravel())


def synthetic_pairs(setup: str, n_poses: int, rng: np.random.Generator, rot_noise_deg: float = 0.0,
                    trans_noise_m: float = 0.0, pixel_noise_px: float = 0.0, board=None, K=None,
                    image_size_wh=(640, 480), board_rot_noise_deg: float | None = None,
                    board_trans_noise_m: float | None = None) -> dict[str, Any]:
    """A random, realistic hand-eye data set (see the module docstring for the cell and the noise).

    Returns a dict of numpy arrays: setup, K (3,3), dist (5,), image_size_wh, board, object_points
    (M,3); the truth T_handeye, T_other (and the same under their own names: T_flange_from_cam and
    T_base_from_target, or T_base_from_cam and T_flange_from_target), T_base_from_flange (N,4,4),
    T_cam_from_target (N,4,4), image_points_true (N,M,2); the noisy inputs T_base_from_flange_noisy,
    T_cam_from_target_noisy (N,4,4), image_points (N,M,2) and the per-pose lists that
    calib.handeye.refine takes: object_points_list, image_points_list.

    rot_noise_deg / trans_noise_m perturb the robot poses and the board detections alike (the
    issue's "0.1 deg / 0.5 mm on the robot and the board detections"); board_rot_noise_deg /
    board_trans_noise_m, when given, set the board detections' pose noise apart (0 with
    pixel_noise_px > 0: detection noise as corner noise only, the board pose then from solvePnP).
    """
    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    board = default_board() if board is None else board
    K = default_K(image_size_wh) if K is None else np.asarray(K, dtype=np.float64)
    obj = board_object_points(board)
    X, Z = true_handeye(setup, rng, obj)
    Cs, Fs = [], []
    for _ in range(n_poses):
        C = sample_view(setup, rng, obj, K, image_size_wh, X)
        Cs.append(C)
        Fs.append(flange_from_view(setup, C, X, Z))
    Cs, Fs = np.array(Cs), np.array(Fs)
    uv_true = np.array([project(K, C, obj)[0] for C in Cs])
    F_noisy = np.array([perturb(F, rng, rot_noise_deg, trans_noise_m) for F in Fs])
    b_rot = rot_noise_deg if board_rot_noise_deg is None else board_rot_noise_deg
    b_trans = trans_noise_m if board_trans_noise_m is None else board_trans_noise_m
    C_obs = np.array([perturb(C, rng, b_rot, b_trans) for C in Cs])
    uv = np.array([project(K, C, obj)[0] for C in C_obs])
    if pixel_noise_px > 0:
        uv = uv + rng.normal(scale=pixel_noise_px, size=uv.shape)
        C_noisy = np.array([_solve_pnp(obj, u, K, C) for u, C in zip(uv, C_obs)])
    else:
        C_noisy = C_obs
    names = ("T_flange_from_cam", "T_base_from_target") if setup == "eye_in_hand" else ("T_base_from_cam", "T_flange_from_target")
    return {
        "setup": setup, "K": K, "dist": np.zeros(5), "image_size_wh": tuple(image_size_wh), "board": board,
        "object_points": obj,
        "T_handeye": X, "T_other": Z, names[0]: X, names[1]: Z,
        "T_base_from_flange": Fs, "T_cam_from_target": Cs, "image_points_true": uv_true,
        "T_base_from_flange_noisy": F_noisy, "T_cam_from_target_noisy": C_noisy, "image_points": uv,
        "object_points_list": [obj.copy() for _ in range(n_poses)], "image_points_list": [u for u in uv],
        "noise": {"rot_noise_deg": rot_noise_deg, "trans_noise_m": trans_noise_m, "pixel_noise_px": pixel_noise_px,
                  "board_rot_noise_deg": b_rot, "board_trans_noise_m": b_trans},
    }


# ---------------------------------------------------------------------------------------------------
# Rendering


def chessboard_texture(cols: int, rows: int, px_per_square: int = 64, margin_squares: float = 1.0) -> tuple[np.ndarray, float]:
    """RGB texture (H,W,3) uint8 of a (cols+1) x (rows+1)-square chessboard with a white margin.

    Texture column j / row i covers target x / y growing with j / i; the square at the target's
    origin corner (x < 0, y < 0 of the first inner corner) is white: then cv2.findChessboardCornersSB
    returns the corners in `chessboard_object_points` order (checked in the tests; with a black
    square there, it returns them reversed). Returns (image, margin_px)."""
    m = int(round(margin_squares * px_per_square))
    sq = (np.indices((rows + 1, cols + 1)).sum(axis=0) + 1) % 2  # 1 white at (0, 0)
    img = np.kron(sq, np.ones((px_per_square, px_per_square))).astype(np.uint8) * 255
    img = np.pad(img, m, constant_values=255)
    return np.repeat(img[:, :, None], 3, axis=2), m


def _board_body(p, board, tex_path: Path, client: int) -> tuple[int, int]:
    """(print, backing): a textured quad on the printed side (target -z; a mesh with explicit uvs, so
    that the texture's placement is exact) and a thin grey box behind it (3 mm), two bodies whose base
    frames are both the target frame."""
    s, cols, rows = board.square_m, board.cols, board.rows
    x0, x1 = -2 * s, (cols + 1) * s  # one square of chessboard border, then one square of margin
    y0, y1 = -2 * s, (rows + 1) * s
    z = -0.0002  # the print, just in front of the backing
    # uv: u along x, v along y; texture row 0 at v = 1 in pybullet's loader (checked by the tests'
    # detected-vs-projected corners), hence v = 1 - (y - y0) / (y1 - y0)
    verts = [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]
    uvs = [[0, 1], [1, 1], [1, 0], [0, 0]]
    normals = [[0, 0, -1]] * 4
    indices = [0, 2, 1, 0, 3, 2]  # counter-clockwise seen from -z (the camera's side)
    quad = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=indices, uvs=uvs, normals=normals,
                               rgbaColor=[1, 1, 1, 1], physicsClientId=client)
    body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=quad, physicsClientId=client)
    tex = p.loadTexture(str(tex_path), physicsClientId=client)
    p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=client)
    backing = p.createVisualShape(p.GEOM_BOX, halfExtents=[(x1 - x0) / 2, (y1 - y0) / 2, 0.0015],
                                  visualFramePosition=[(x0 + x1) / 2, (y0 + y1) / 2, 0.0015],
                                  rgbaColor=[0.85, 0.85, 0.85, 1], physicsClientId=client)
    back = p.createMultiBody(baseMass=0, baseVisualShapeIndex=backing, physicsClientId=client)
    return body, back


def _pose_of(p, body: int, link: int, client: int) -> np.ndarray:
    if link < 0:
        pos, q = p.getBasePositionAndOrientation(body, physicsClientId=client)
    else:
        st = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
        pos, q = st[4], st[5]  # the URDF link frame, not the inertial frame
    return _T(matrix_from_quat_xyzw(q), pos)


def _set_pose(p, body: int, T: np.ndarray, client: int) -> None:
    p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), quat_xyzw_from_matrix(T[:3, :3]).tolist(),
                                      physicsClientId=client)


def render_samples(out_dir: str | Path, setup: str = "eye_in_hand", n_poses: int = 15, seed: int = 0, board=None,
                   image_size_wh=(640, 480)) -> dict[str, Any]:
    """Render a samples folder (module docstring) with the Panda moving a wrist camera (eye_in_hand)
    or holding the board under a fixed camera (eye_to_hand); returns the ground truth.

    Each pose: a view sampled as in `sample_view`, the flange pose it needs, IK for it
    (`calculateInverseKinematics`, refined by a few restarts from the last solution), the joints
    set exactly (`resetJointState`); the true T_base_from_flange is then read back from the flange
    link's state, and T_cam_from_target recomputed from it, so the ground truth is exact whatever the
    IK residual. A pose is kept only if IK came within 2 cm / 3 deg, every corner is in view (10 px
    margin) and every corner's pixel sees the board (segmentation mask: no occlusion by the arm).

    ground_truth.json: {"schema": "binpick.handeye_ground_truth", "schema_version": 1, "setup",
    "flange_link", "image_size_wh", "K", "dist", "board": {kind, cols, rows, square_m},
    "object_points" (M,3), "T_flange_from_cam" + "T_base_from_target" (eye_in_hand) or
    "T_base_from_cam" + "T_flange_from_target" (eye_to_hand), "poses": [{"image_id", "file_name",
    "T_base_from_flange", "T_cam_from_target", "joint_positions_rad", "corners_px" (M,2)}]}.
    The returned dict holds the same, with numpy arrays, plus "T_handeye" and "T_other".
    """
    import cv2
    import pybullet as p
    import pybullet_data

    from binpick_cli.formats.atomic import atomic_dir, write_json
    from binpick_cli.formats.handeye import ROBOT_POSES_SCHEMA, ROBOT_POSES_SCHEMA_VERSION
    from binpick_cli.formats.provenance import make_meta
    from binpick_cli.render.gl_camera import pybullet_matrices

    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    board = default_board() if board is None else board
    if board.kind != "chessboard":
        raise NotImplementedError("render_samples renders chessboards only")
    obj = board_object_points(board)
    if not np.allclose(obj, chessboard_object_points(board.cols, board.rows, board.square_m)):
        raise ValueError("the board's object points are not in OpenCV's chessboard order")
    W, H = image_size_wh
    K = default_K(image_size_wh)
    rng = np.random.default_rng(seed)
    X, Z = true_handeye(setup, rng, obj, for_panda=True)
    near, far = 0.02, 4.0

    client = p.connect(p.DIRECT)
    try:
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        robot = p.loadURDF(PANDA_URDF, useFixedBase=True, physicsClientId=client)
        names = {p.getJointInfo(robot, j, physicsClientId=client)[12].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=client))}
        flange = names[FLANGE_LINK]
        movable = [j for j in range(p.getNumJoints(robot, physicsClientId=client))
                   if p.getJointInfo(robot, j, physicsClientId=client)[2] != p.JOINT_FIXED]
        info = [p.getJointInfo(robot, j, physicsClientId=client) for j in movable]
        lower = [i[8] for i in info]
        upper = [i[9] for i in info]
        ranges = [u - lo for lo, u in zip(lower, upper)]
        rest = [0.0, -0.6, 0.0, -2.2, 0.0, 1.8, 0.8, 0.0, 0.0] if setup == "eye_in_hand" else \
               [0.0, 0.3, 0.0, -1.6, 0.0, 0.4, 0.8, 0.0, 0.0]
        rest = rest[:len(movable)]
        finger = [j for j, i in zip(movable, info) if b"finger" in i[1]]
        table = p.createVisualShape(p.GEOM_BOX, halfExtents=[1.0, 1.0, 0.01], visualFramePosition=[0.5, 0, -0.0101],
                                    rgbaColor=[0.45, 0.47, 0.5, 1], physicsClientId=client)
        p.createMultiBody(baseMass=0, baseVisualShapeIndex=table, physicsClientId=client)

        with atomic_dir(out_dir) as tmp:
            (tmp / "images").mkdir()
            tex, _ = chessboard_texture(board.cols, board.rows)
            with tempfile.TemporaryDirectory() as tex_dir:  # not in the samples folder: it is no sample
                tex_path = Path(tex_dir) / "board.png"
                cv2.imwrite(str(tex_path), cv2.cvtColor(tex, cv2.COLOR_RGB2BGR))
                board_id, back_id = _board_body(p, board, tex_path, client)
            if setup == "eye_in_hand":
                _set_pose(p, board_id, Z, client)
                _set_pose(p, back_id, Z, client)
            poses, tries = [], 0
            while len(poses) < n_poses:
                tries += 1
                if tries > 60 * n_poses:
                    raise RuntimeError(f"only {len(poses)} of {n_poses} reachable, unoccluded views found")
                C_want = sample_view(setup, rng, obj, K, image_size_wh, X)
                F_want = flange_from_view(setup, C_want, X, Z)
                for j, q in zip(movable, rest):
                    p.resetJointState(robot, j, q, physicsClientId=client)
                pos = F_want[:3, 3].tolist()
                quat = quat_xyzw_from_matrix(F_want[:3, :3]).tolist()
                for _ in range(4):
                    q = p.calculateInverseKinematics(robot, flange, pos, quat, lowerLimits=lower, upperLimits=upper,
                                                     jointRanges=ranges, restPoses=rest, maxNumIterations=200,
                                                     residualThreshold=1e-6, physicsClientId=client)
                    q = np.clip(np.asarray(q), lower, upper)
                    for j, qj in zip(movable, q):
                        p.resetJointState(robot, j, float(qj), physicsClientId=client)
                for j in finger:
                    p.resetJointState(robot, j, 0.0, physicsClientId=client)  # fingers closed
                F = _pose_of(p, robot, flange, client)
                dpos = np.linalg.norm(F[:3, 3] - F_want[:3, 3])
                dang = np.degrees(np.arccos(np.clip((np.trace(F[:3, :3].T @ F_want[:3, :3]) - 1) / 2, -1, 1)))
                if dpos > 0.02 or dang > 3.0:
                    continue
                C = view_from_flange(setup, F, X, Z)
                if not in_view(K, C, obj, image_size_wh):
                    continue
                T_base_from_cam = F @ X if setup == "eye_in_hand" else X
                if setup == "eye_to_hand":
                    _set_pose(p, board_id, F @ Z, client)
                    _set_pose(p, back_id, F @ Z, client)
                view, proj = pybullet_matrices(K, T_base_from_cam, W, H, near, far)
                _, _, rgba, _, seg = p.getCameraImage(W, H, viewMatrix=view, projectionMatrix=proj,
                                                      renderer=p.ER_TINY_RENDERER, shadow=0,
                                                      lightDirection=[0.3, 0.2, 1.0], lightAmbientCoeff=0.75,
                                                      lightDiffuseCoeff=0.25, lightSpecularCoeff=0.0,
                                                      physicsClientId=client)
                seg = np.asarray(seg).reshape(H, W)
                uv = project(K, C, obj)[0]
                px = np.round(uv).astype(int)
                if not np.all((seg[px[:, 1], px[:, 0]] & 0xFFFFFF) == board_id):
                    continue
                rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[:, :, :3]
                image_id = len(poses)
                name = f"images/{image_id:06d}.png"
                cv2.imwrite(str(tmp / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                joints = [p.getJointState(robot, j, physicsClientId=client)[0] for j in movable]
                poses.append({"image_id": image_id, "file_name": name, "T_base_from_flange": F, "T_cam_from_target": C,
                              "joint_positions_rad": joints, "corners_px": uv})
            keys = ("T_flange_from_cam", "T_base_from_target") if setup == "eye_in_hand" else ("T_base_from_cam", "T_flange_from_target")
            gt = {"schema": GROUND_TRUTH_SCHEMA, "schema_version": GROUND_TRUTH_SCHEMA_VERSION, "setup": setup,
                  "flange_link": FLANGE_LINK, "image_size_wh": [W, H], "K": K, "dist": np.zeros(5),
                  "board": {"kind": board.kind, "cols": board.cols, "rows": board.rows, "square_m": board.square_m},
                  "object_points": obj, keys[0]: X, keys[1]: Z, "poses": poses}
            write_json(tmp / "ground_truth.json", _jsonable(gt))
            write_json(tmp / "robot_poses.json", {
                "schema": ROBOT_POSES_SCHEMA, "schema_version": ROBOT_POSES_SCHEMA_VERSION,
                "poses": [{"image_id": r["image_id"], "T_base_from_flange": r["T_base_from_flange"].tolist()} for r in poses]})
            write_json(tmp / "meta.json", make_meta("synthetic.render_samples", {
                "setup": setup, "n_poses": n_poses, "image_size_wh": [W, H],
                "board": gt["board"]}, seed))
    finally:
        p.disconnect(physicsClientId=client)
    gt["T_handeye"], gt["T_other"] = X, Z
    gt["T_base_from_flange"] = np.array([r["T_base_from_flange"] for r in poses])
    gt["T_cam_from_target"] = np.array([r["T_cam_from_target"] for r in poses])
    return gt


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x
