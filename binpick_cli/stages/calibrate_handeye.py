"""calibrate-handeye: camera intrinsics and the hand-eye transform from images and robot poses (or
from given pose pairs), with every OpenCV method side by side, a joint reprojection refinement and
an accuracy report (pair residuals, chain consistency, reprojection RMS, k-fold hold-out, warnings).

Frames and the OpenCV mapping are stated once in calib/handeye.py. eye_in_hand solves
T_flange_from_cam (and the fixed board T_base_from_target); eye_to_hand solves T_base_from_cam (and
the board on the flange T_flange_from_target).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import handeye as handeye_fmt

STAGE = "calibrate-handeye"
ALL_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis", "shah", "li")
OTHER_KEY = {"eye_in_hand": "T_base_from_target", "eye_to_hand": "T_flange_from_target"}


@dataclasses.dataclass(frozen=True)
class Params:
    setup: str = "eye_in_hand"  # eye_in_hand (camera on the flange) or eye_to_hand (fixed camera)
    format: str = "auto"  # samples layout: auto, binpick, tabb, moveit, pairs
    intrinsics_only: bool = False  # calibrate the camera alone from a folder of images
    image_pattern: str = "*"  # glob on image file names (e.g. left*.jpg)
    board: str = "chessboard"  # chessboard or charuco
    board_size: tuple[int, int] | None = None  # chessboard inner corners / charuco squares (cols, rows); None: the layout's
    square_m: float | None = None
    marker_m: float = 0.0  # charuco marker side
    dictionary: str = "DICT_5X5_250"  # charuco ArUco dictionary
    detector: str = "auto"  # chessboard: sb (findChessboardCornersSB), classic, auto (sb, then classic)
    image_step: int = 1  # use every n-th sample (image and its pose)
    min_detected_fraction: float = 0.5  # the board must be found in at least this share of the images
    max_image_rms_px: float = 1.5  # intrinsics: an image is an outlier above this and outlier_factor x median
    outlier_factor: float = 3.0
    fix_aspect_ratio: bool = False
    fix_k3: bool = False
    methods: tuple[str, ...] = ALL_METHODS
    refine: bool = True  # joint ML refinement: corners + per-pose robot corrections (needs images)
    refine_loss: str = "huber"  # robust loss on the corner residuals
    refine_f_scale_px: float = 1.0
    refine_pixel_sigma_px: float = 0.5  # corner noise (px)
    refine_robot_rot_sigma_deg: float = 0.1  # robot pose noise per rotation axis (deg); 0 and 0: robot exact
    refine_robot_trans_sigma_m: float = 0.0005  # robot pose noise per axis (m)
    refine_board_rot_sigma_deg: float = 0.0  # per-image rigid board-pose error (deg); 0: off
    refine_board_trans_sigma_m: float = 0.0  # per-image rigid board-pose error (m); 0: off
    # the focal lengths of intrinsics calibrated here (not --intrinsics) refined with the chain:
    # auto (when the motions raise no warning: degenerate ones leave focal length and the
    # transform trading off), on, off
    refine_intrinsics: str = "auto"
    kfold: int = 5  # hold-out folds (0: no hold-out)
    min_poses: int = 3  # fewer is an input error
    warn_poses: int = 10  # fewer gives a warning
    min_rotation_deg: float = 30.0  # a largest relative rotation below gives a warning

    def __post_init__(self) -> None:
        from binpick_cli.calib import board, importers

        if self.setup not in handeye_fmt.SETUP_KEY:
            raise ValueError(f"setup: expected eye_in_hand or eye_to_hand, got {self.setup!r}")
        if self.format not in importers.FORMATS:
            raise ValueError(f"format: expected one of {', '.join(importers.FORMATS)}, got {self.format!r}")
        if self.board not in board.KINDS:
            raise ValueError(f"board: expected chessboard or charuco, got {self.board!r}")
        if self.detector not in board.DETECTORS:
            raise ValueError(f"detector: expected one of {', '.join(board.DETECTORS)}, got {self.detector!r}")
        bad = [m for m in self.methods if m not in ALL_METHODS]
        if bad or not self.methods:
            raise ValueError(f"methods: expected some of {', '.join(ALL_METHODS)}, got {bad or '[]'}")
        if self.refine_intrinsics not in ("auto", "on", "off"):
            raise ValueError(f"refine_intrinsics: expected auto, on or off, got {self.refine_intrinsics!r}")
        if self.refine_loss not in ("linear", "huber", "soft_l1", "cauchy", "arctan"):
            raise ValueError(f"refine_loss: expected linear, huber, soft_l1, cauchy or arctan, got {self.refine_loss!r}")
        if not (self.refine_pixel_sigma_px > 0 and self.refine_f_scale_px > 0):
            raise ValueError("refine_pixel_sigma_px and refine_f_scale_px: expected > 0")
        for f in ("refine_robot_rot_sigma_deg", "refine_robot_trans_sigma_m", "refine_board_rot_sigma_deg",
                  "refine_board_trans_sigma_m"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"{f}: expected >= 0")
        if self.image_step < 1:
            raise ValueError("image_step: expected >= 1")
        if not 0.0 < self.min_detected_fraction <= 1.0:
            raise ValueError("min_detected_fraction: expected a number in (0, 1]")
        if self.kfold == 1 or self.kfold < 0:
            raise ValueError("kfold: expected 0 (none) or >= 2")
        if self.min_poses < 3:
            raise ValueError("min_poses: expected >= 3")
        if self.square_m is not None and not self.square_m > 0:
            raise ValueError("square_m: expected > 0")
        if self.board_size is not None and min(self.board_size) < 2:
            raise ValueError("board_size: expected at least 2x2")


def _fail_doc(exc: Exception) -> dict:
    return {"failed": f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:300]}


def _finite_rigid(T: np.ndarray) -> bool:
    from binpick_cli.geometry.transforms import is_rigid

    return bool(np.all(np.isfinite(T)) and is_rigid(T, 1e-6))


def refine_options(p: Any) -> dict:
    """The keyword arguments of calib.handeye.refine that the Params give (Params' defaults for any
    field that `p` lacks)."""
    names = {"loss": "refine_loss", "f_scale_px": "refine_f_scale_px", "pixel_sigma_px": "refine_pixel_sigma_px",
             "robot_rot_sigma_deg": "refine_robot_rot_sigma_deg", "robot_trans_sigma_m": "refine_robot_trans_sigma_m",
             "board_rot_sigma_deg": "refine_board_rot_sigma_deg", "board_trans_sigma_m": "refine_board_trans_sigma_m"}
    return {k: getattr(p, f, getattr(Params, f)) for k, f in names.items()}


def compute(setup: str, T_base_from_flange: np.ndarray, T_cam_from_target: np.ndarray, p: Any,
            object_points: list[np.ndarray] | None = None, image_points: list[np.ndarray] | None = None,
            K: np.ndarray | None = None, dist: np.ndarray | None = None,
            progress: Callable[[int, int], None] | None = None, intrinsics_calibrated: bool = False) -> dict:
    """The hand-eye part of handeye.json (no header, no intrinsics): every method of `p.methods`
    with its residuals and hold-out, the refinement when corners are given, the chosen solution,
    the accuracy report and warnings. `progress(done, total)` after each method.
    intrinsics_calibrated: K, dist come from these images' calibrateCamera (the refinement then
    solves them too, see p.refine_intrinsics). The result's "K_dist" (not for the file): the
    (K, dist) the chosen solution used."""
    from binpick_cli.calib import handeye as he

    key, okey = handeye_fmt.SETUP_KEY[setup], OTHER_KEY[setup]
    Tbf, Tct = np.asarray(T_base_from_flange, np.float64), np.asarray(T_cam_from_target, np.float64)
    have_pts = object_points is not None and K is not None
    do_refine = p.refine and have_pts
    total, done = len(p.methods) + int(do_refine), 0
    methods: dict[str, dict] = {}
    solutions: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for m in p.methods:
        t0 = time.perf_counter()
        try:
            X, Y = he.solve(setup, Tbf, Tct, m)
            if not (_finite_rigid(X) and _finite_rigid(Y)):
                raise ValueError("OpenCV returned a non-finite or non-rigid transform")
            rec: dict[str, Any] = {key: X.tolist(), okey: Y.tolist(),
                                   "residuals": he.residuals(setup, X, Y, Tbf, Tct)}
            if have_pts:
                rec["reprojection_rms_px"] = he.reprojection(setup, X, Y, Tbf, object_points, image_points, K, dist)[0]
            if p.kfold:
                rec["holdout"] = he.kfold(setup, Tbf, Tct, m, p.kfold, object_points, image_points, K, dist)
            solutions[m] = (X, Y)
        except Exception as exc:  # a solver that fails on this data is reported beside the others
            rec = _fail_doc(exc)
        rec["time_s"] = time.perf_counter() - t0
        methods[m] = rec
        done += 1
        if progress:
            progress(done, total)
    if not solutions:
        from binpick_cli.errors import StageError

        raise StageError("every hand-eye method failed: " + "; ".join(f"{m}: {r['failed']}" for m, r in methods.items()))

    def score(m: str) -> float:
        r = methods[m]
        return r["reprojection_rms_px"] if have_pts else r["residuals"]["chain"]["translation_m"]["median"]

    best = min(solutions, key=score)
    chosen = best
    warnings = he.diagnose(Tbf, setup, min_poses=p.warn_poses, min_rotation_deg=p.min_rotation_deg)
    if do_refine:
        t0 = time.perf_counter()
        X0, Y0 = solutions[best]
        opts = refine_options(p)
        if intrinsics_calibrated and (p.refine_intrinsics == "on" or (p.refine_intrinsics == "auto" and not warnings)):
            opts["refine_intrinsics"] = True
        r = he.refine(setup, X0, Y0, Tbf, object_points, image_points, K, dist, **opts)
        Tct_r = Tct
        if opts.get("refine_intrinsics"):
            from binpick_cli.calib import intrinsics as intr

            # the board poses as the refined camera sees them: the residuals and the hold-out
            # compare the chain with these
            Tct_r = np.stack([intr.target_pose(o, q, r.K, r.dist) for o, q in zip(object_points, image_points)])
        rec = {key: r.T_handeye.tolist(), okey: r.T_other.tolist(), "init_method": best,
               "residuals": he.residuals(setup, r.T_handeye, r.T_other, Tbf, Tct_r),
               "reprojection_rms_px": r.rms_px, "initial_reprojection_rms_px": r.initial_rms_px,
               "per_image_rms_px": [float(v) for v in r.per_image_rms_px], "nfev": r.nfev,
               "robot_corrected_reprojection_rms_px": r.corrected_rms_px,
               "robot_correction": {"rotation_deg": he._stats(r.robot_correction_rot_deg),
                                    "translation_m": he._stats(r.robot_correction_trans_m)},
               "options": opts}
        if opts.get("refine_intrinsics"):
            rec["K"], rec["dist"] = r.K.tolist(), [float(v) for v in r.dist]
        if p.kfold:
            rec["holdout"] = he.kfold(setup, Tbf, Tct_r, "refined", p.kfold, object_points, image_points, K, dist,
                                      init_method=best, **opts)
        rec["time_s"] = time.perf_counter() - t0
        methods["refined"] = rec
        solutions["refined"] = (r.T_handeye, r.T_other)
        chosen = "refined"
        if progress:
            progress(total, total)
    X, Y = solutions[chosen]
    sel = methods[chosen]
    out_K = (np.asarray(sel["K"]), np.asarray(sel["dist"])) if "K" in sel else (K, dist)
    return {key: X.tolist(), okey: Y.tolist(), "solution_method": chosen, "methods": methods, "K_dist": out_K,
            "residuals": sel["residuals"], "reprojection_rms_px": sel.get("reprojection_rms_px"),
            "holdout": sel.get("holdout"), "warnings": warnings,
            "num_poses": int(len(Tbf))}


# -- inputs -------------------------------------------------------------------------------------------
def _board(p: Any, board_file: str | Path | None, layout_board):
    from binpick_cli.calib import board as board_mod

    if board_file is not None:
        return board_mod.load(board_file)
    if p.board_size is not None or p.square_m is not None:
        if p.board_size is None or p.square_m is None:
            raise InputError("give both board_size (--board-size) and square_m (--square-m)",
                             field="board_size" if p.board_size is None else "square_m")
        try:
            return board_mod.Board(p.board, int(p.board_size[0]), int(p.board_size[1]), float(p.square_m),
                                   float(p.marker_m), p.dictionary)
        except ValueError as exc:
            field, _, rest = str(exc).partition(": ")
            raise InputError(rest or str(exc), field=field) from None
    if layout_board is not None:
        return layout_board
    raise InputError("the board is not known: give --board-size and --square-m (or --board-file)", field="--board-size")


def load_intrinsics(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """K (3,3), dist (5,) from a handeye.json / binpick.intrinsics / binpick.camera file, or an OpenCV
    YAML with camera_matrix and distortion_coefficients (OpenCV's calibration sample's output)."""
    from binpick_cli.formats.document import read_document

    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", file=path, field="--intrinsics")
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.lstrip().startswith("%YAML") or "opencv-matrix" in text:
        import cv2

        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        K, d = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
        fs.release()
        if K is None or K.shape != (3, 3):
            raise InputError("expected camera_matrix (3x3)", file=path, field="camera_matrix")
        dist = np.zeros(5) if d is None else np.asarray(d, np.float64).reshape(-1)
    else:
        doc = read_document(path)
        schema = doc.get("schema") if isinstance(doc, dict) else None
        if schema == handeye_fmt.SCHEMA:
            doc = handeye_fmt.validate(doc, path)
        elif schema == handeye_fmt.INTRINSICS_SCHEMA:
            doc = handeye_fmt.validate_intrinsics(doc, path)
        elif schema == "binpick.camera":
            from binpick_cli.formats import camera

            cam = camera.load(path)
            return cam.K.copy(), cam.dist.copy()
        else:
            raise InputError(f"expected {handeye_fmt.SCHEMA}, {handeye_fmt.INTRINSICS_SCHEMA}, binpick.camera or an "
                             f"OpenCV YAML, got schema {schema!r}", file=path, field="schema")
        if "K" not in doc:
            raise InputError("missing: the file has no intrinsics", file=path, field="K")
        K, dist = np.asarray(doc["K"], np.float64), np.asarray(doc.get("dist", [0.0] * 5), np.float64).reshape(-1)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.all(np.isfinite(K))):
        raise InputError("expected positive focal lengths", file=path, field="K")
    if dist.size > 5:
        if np.any(dist[5:] != 0):
            raise InputError("only (k1, k2, p1, p2, k3) distortion is supported", file=path, field="dist")
        dist = dist[:5]
    return K, np.concatenate([dist, np.zeros(5 - dist.size)])


def _detect_all(images: list[Path], board, detector: str, progress) -> tuple[list, tuple[int, int]]:
    import cv2

    from binpick_cli.calib.board import detect

    out, size = [], None
    for i, path in enumerate(images):
        g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise InputError("cannot read the image", file=path, field="SAMPLES")
        hw = (g.shape[1], g.shape[0])
        if size is None:
            size = hw
        elif hw != size:
            raise InputError(f"expected every image {size[0]}x{size[1]} px (one camera), got {hw[0]}x{hw[1]}",
                             file=path, field="SAMPLES")
        out.append(detect(g, board, detector))
        if progress:
            progress(i + 1, len(images))
    return out, size


def _intrinsics_doc(res, K, dist, names, source: str, size, board, not_found: list[str]) -> dict:
    doc: dict[str, Any] = {"source": source, "image_size_wh": [int(size[0]), int(size[1])], "board": board.to_doc()}
    if res is not None:
        doc["rms_px"] = res.rms_px
        doc["per_image"] = [{"file_name": n, "rms_px": float(e), "used": bool(u)}
                            for n, e, u in zip(names, res.per_image_rms_px, res.used)]
        doc["rejected"] = [n for n, u in zip(names, res.used) if not u]
    doc["not_detected"] = not_found
    return doc


def run(samples: str | Path, out: str | Path, params: Any, seed: int = 0, board_file: str | Path | None = None,
        intrinsics: str | Path | None = None, progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Calibrate from SAMPLES and write handeye.json (`binpick.handeye`; with `intrinsics_only`,
    `binpick.intrinsics`) + `<out>.meta.json` atomically. Bad input raises InputError before
    anything is written. `progress(phase, done, total)`: phase "detect" then "solve"."""
    from binpick_cli.calib import handeye as he
    from binpick_cli.calib import importers
    from binpick_cli.calib import intrinsics as intr
    from binpick_cli.formats.atomic import write_json
    from binpick_cli.formats.provenance import make_meta

    p = params
    out = Path(out)
    if out.is_dir():
        raise InputError("output exists and is a folder", file=out, field="--out")
    samples = Path(samples)
    s = importers.load(samples, p.format, p.intrinsics_only, p.image_pattern)
    sl = slice(None, None, p.image_step)
    names = s.names[sl]
    Tbf = s.T_base_from_flange[sl] if s.T_base_from_flange is not None else None
    given = None if s.T_cam_from_target is None else s.T_cam_from_target[sl]
    inputs = list(s.inputs)
    K = dist = None
    if intrinsics is not None:
        K, dist = load_intrinsics(intrinsics)
        inputs.append(Path(intrinsics))
    header = {"samples": {"path": str(samples), "format": s.format, "image_step": p.image_step}}
    if s.image_paths is None:  # pose pairs
        if p.intrinsics_only:
            raise InputError("--intrinsics-only needs a folder of images", file=samples, field="SAMPLES")
        Tct, obj, img, intr_doc = given, None, None, None
        used_names = names
    else:
        board = _board(p, board_file, s.board)
        images = s.image_paths[sl]
        dets, size = _detect_all(images, board, p.detector, (lambda d, t: progress("detect", d, t)) if progress else None)
        found = [i for i, d in enumerate(dets) if d is not None and len(d[0]) >= 4]
        not_found = [names[i] for i in range(len(dets)) if i not in found]
        if len(found) < p.min_detected_fraction * len(dets) or len(found) < 3:
            raise InputError(f"board ({board.kind} {board.pattern_size[0]}x{board.pattern_size[1]} inner corners, "
                             f"{board.square_m} m squares) found in only {len(found)} of {len(dets)} images; "
                             f"check --board-size / --square-m", file=samples, field="images")
        P = board.object_points()
        obj = [P[dets[i][0]] for i in found]
        img = [dets[i][1] for i in found]
        fnames = [names[i] for i in found]
        res = None
        if K is None:
            try:
                res = intr.calibrate(obj, img, size, max_image_rms_px=p.max_image_rms_px,
                                     outlier_factor=p.outlier_factor, fix_aspect_ratio=p.fix_aspect_ratio,
                                     fix_k3=p.fix_k3)
            except ValueError as exc:
                raise InputError(str(exc), file=samples, field="images") from None
            K, dist = res.K, res.dist
        intr_doc = _intrinsics_doc(res, K, dist, fnames, "calibrated" if res is not None else str(intrinsics),
                                   size, board, not_found)
        if p.intrinsics_only:
            doc = {"schema": handeye_fmt.INTRINSICS_SCHEMA, "schema_version": handeye_fmt.INTRINSICS_SCHEMA_VERSION,
                   "K": K.tolist(), "dist": [float(v) for v in dist], **intr_doc, **header}
            handeye_fmt.validate_intrinsics(doc, out)
            meta = make_meta(STAGE, params_mod.to_dict(p), seed, inputs)
            write_json(out, doc)
            write_json(out.with_name(out.name + ".meta.json"), meta)
            return doc
        keep = [j for j in range(len(found)) if res is None or res.used[j]]
        obj, img = [obj[j] for j in keep], [img[j] for j in keep]
        used_names = [fnames[j] for j in keep]
        Tbf = Tbf[[found[j] for j in keep]]
        Tct = np.stack([intr.target_pose(o, q, K, dist) for o, q in zip(obj, img)])
        flipped = np.zeros(len(Tct), bool)
        if board.symmetric and len(Tct) >= 3:
            flipped = he.disambiguate_flips(p.setup, Tbf, Tct, board.flip_transform())
            for j in np.flatnonzero(flipped):
                img[j] = img[j][::-1].copy()
                Tct[j] = Tct[j] @ board.flip_transform()
        header["samples"]["corner_order_reversed"] = [used_names[j] for j in np.flatnonzero(flipped)]
    if len(Tbf) < p.min_poses:
        raise InputError(f"need at least {p.min_poses} poses for hand-eye calibration, got {len(Tbf)}",
                         file=samples, field="poses")
    header["samples"]["used"] = used_names
    calibrated = s.image_paths is not None and res is not None
    rep = compute(p.setup, Tbf, Tct, p, obj, img, K, dist,
                  progress=(lambda d, t: progress("solve", d, t)) if progress else None,
                  intrinsics_calibrated=calibrated)
    key, okey = handeye_fmt.SETUP_KEY[p.setup], OTHER_KEY[p.setup]
    doc: dict[str, Any] = {"schema": handeye_fmt.SCHEMA, "schema_version": handeye_fmt.SCHEMA_VERSION,
                           "setup": p.setup, key: rep.pop(key), okey: rep.pop(okey)}
    K_used, dist_used = rep.pop("K_dist")
    if K is not None:
        doc["K"] = np.asarray(K_used).tolist()
        doc["dist"] = [float(v) for v in dist_used]
    if intr_doc is not None:
        if "K" in rep["methods"].get(rep["solution_method"], {}):  # refined with the chain: calibrateCamera's beside
            intr_doc["calibrate_camera"] = {"K": np.asarray(K).tolist(), "dist": [float(v) for v in dist]}
        doc["intrinsics"] = intr_doc
    doc.update(rep)
    doc.update(header)
    handeye_fmt.validate(doc, out)
    meta = make_meta(STAGE, params_mod.to_dict(p), seed, inputs)
    handeye_fmt.save(out, doc)
    write_json(out.with_name(out.name + ".meta.json"), meta)
    return doc
