"""Readers of the sample layouts calibrate-handeye accepts, into one `Samples` record.

- `binpick`: a folder of images (PNG/JPEG, in the folder itself or in `images/`) and one
  `binpick.robot_poses` JSON (`robot_poses.json`, or the only such JSON in the folder); pose record
  `image_id` i belongs to the i-th image in name order (0-based), or a record's `file_name` names
  its image.
- `pairs`: a `binpick.pose_pairs` JSON: {"pairs": [{"T_base_from_flange": 4x4, "T_cam_from_target": 4x4}]}.
- `moveit`: MoveIt calibration's `pose_samples.json`, a list of [eef_wrt_world, obj_wrt_sensor]
  (T_base_from_flange, T_cam_from_target), metres.
- `tabb`: Tabb & Ahmad Yousef's layout: `images/`, `robot_cali.txt` (count, then 4x4 base-to-hand
  matrices in millimetres: T_flange_from_base, the INVERSE of T_base_from_flange) and
  `calibration_object.txt` ("tile size: 28.5 mm", "8x6 chessboard" inner corners).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from binpick_cli.calib.board import Board
from binpick_cli.errors import InputError
from binpick_cli.geometry.transforms import invert

FORMATS = ("auto", "binpick", "tabb", "moveit", "pairs")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
PAIRS_SCHEMA = "binpick.pose_pairs"


@dataclass(eq=False)
class Samples:
    format: str
    T_base_from_flange: np.ndarray | None  # (N,4,4), None for images alone (intrinsics only)
    T_cam_from_target: np.ndarray | None = None  # (N,4,4) given pose pairs
    image_paths: list[Path] | None = None
    names: list[str] = field(default_factory=list)
    board: Board | None = None  # a board the layout itself describes (tabb)
    inputs: list[Path] = field(default_factory=list)  # files for the provenance sidecar


def rigid(M, source, field_name: str, tol: float = 1e-4) -> np.ndarray:
    """A 4x4 rigid transform (re-orthonormalised) or InputError naming the field."""
    try:
        T = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("expected a 4x4 matrix of numbers", file=source, field=field_name) from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"expected a 4x4 matrix of numbers, got shape {T.shape}", file=source, field=field_name)
    R = T[:3, :3]
    if (np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9 or np.abs(R @ R.T - np.eye(3)).max() > tol
            or np.linalg.det(R) < 0):
        raise InputError("expected a rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)",
                         file=source, field=field_name)
    U, _, Vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = U @ Vt
    return out


def list_images(folder: Path, pattern: str = "*") -> list[Path]:
    """Image files of `folder` whose name matches the glob `pattern`, in name order."""
    import fnmatch

    return sorted(p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and fnmatch.fnmatch(p.name, pattern))


def _image_folder(folder: Path) -> Path:
    return folder / "images" if (folder / "images").is_dir() and list_images(folder / "images") else folder


def _json_schema(path: Path) -> str | None:
    import json

    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if isinstance(doc, list):
        return "list"
    return doc.get("schema") if isinstance(doc, dict) else None


def detect_format(path: Path) -> str:
    path = Path(path)
    if not path.exists():
        raise InputError("not found", file=path, field="SAMPLES")
    if path.is_file():
        kind = _json_schema(path) if path.suffix.lower() == ".json" else None
        if kind == "list":
            return "moveit"
        if kind == PAIRS_SCHEMA:
            return "pairs"
        raise InputError(f"expected a pose-pairs JSON ({PAIRS_SCHEMA}, or MoveIt's list of [eef_wrt_world, "
                         f"obj_wrt_sensor]) or a samples folder", file=path, field="SAMPLES")
    if (path / "robot_cali.txt").is_file():
        return "tabb"
    if (path / "pose_samples.json").is_file():
        return "moveit"
    return "binpick"


def load(path: str | Path, fmt: str = "auto", intrinsics_only: bool = False, image_pattern: str = "*") -> Samples:
    path = Path(path)
    if fmt not in FORMATS:
        raise InputError(f"expected one of {', '.join(FORMATS)}, got {fmt!r}", field="--format")
    if not path.exists():
        raise InputError("not found", file=path, field="SAMPLES")
    if intrinsics_only and path.is_dir() and fmt in ("auto", "binpick", "tabb"):
        images = list_images(_image_folder(path), image_pattern)
        if not images:
            raise InputError(f"no images (png, jpg, bmp, tif) matching {image_pattern!r} in the folder", file=path,
                             field="SAMPLES")
        board = _tabb_board(path) if (path / "calibration_object.txt").is_file() else None
        return Samples("images", None, None, images, [p.name for p in images], board, list(images))
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt in ("binpick", "tabb"):
        return (load_binpick if fmt == "binpick" else load_tabb)(path, image_pattern)
    return {"moveit": load_moveit, "pairs": load_pairs}[fmt](path)


def load_binpick(folder: Path, image_pattern: str = "*") -> Samples:
    from binpick_cli.formats import handeye as handeye_fmt
    from binpick_cli.formats.document import read_document

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("expected a folder of images and a robot poses JSON", file=folder, field="SAMPLES")
    images = list_images(_image_folder(folder), image_pattern)
    if not images:
        raise InputError("no images (png, jpg, bmp, tif) in the samples folder", file=folder, field="SAMPLES")
    poses_path = folder / "robot_poses.json"
    if not poses_path.is_file():
        cands = [p for p in sorted(folder.glob("*.json")) if _json_schema(p) == handeye_fmt.ROBOT_POSES_SCHEMA]
        if len(cands) != 1:
            raise InputError("expected robot_poses.json (binpick.robot_poses) beside the images"
                             + (f", found several: {', '.join(p.name for p in cands)}" if cands else ""),
                             file=folder, field="SAMPLES")
        poses_path = cands[0]
    by_id = handeye_fmt.load_robot_poses(poses_path)
    names = [p.name for p in images]
    doc = read_document(poses_path)
    records = doc.get("poses", [])
    if None in by_id:
        raise InputError("hand-eye calibration needs one T_base_from_flange per image (a poses list), not one "
                         "pose for every image", file=poses_path, field="T_base_from_flange")
    if len(by_id) != len(images):
        raise InputError(f"expected one pose per image: {len(images)} images in {_image_folder(folder)}, "
                         f"{len(by_id)} poses", file=poses_path, field="poses")
    T = [None] * len(images)
    for i, rec in enumerate(records):
        if isinstance(rec.get("file_name"), str):
            name = Path(rec["file_name"]).name
            if name not in names:
                raise InputError(f"no image named {name!r} in the samples folder", file=poses_path,
                                 field=f"poses[{i}].file_name")
            k = names.index(name)
        else:
            k = rec["image_id"]
            if not 0 <= k < len(images):
                raise InputError(f"expected an image index 0..{len(images) - 1} (images in name order)",
                                 file=poses_path, field=f"poses[{i}].image_id")
        if T[k] is not None:
            raise InputError(f"second pose for image {names[k]}", file=poses_path, field=f"poses[{i}]")
        T[k] = rigid(rec["T_base_from_flange"], poses_path, f"poses[{i}].T_base_from_flange")
    return Samples("binpick", np.stack(T), None, images, names, None, list(images) + [poses_path])


def load_pairs(path: Path) -> Samples:
    from binpick_cli.formats.document import check_header, read_document

    doc = check_header(read_document(path), PAIRS_SCHEMA, 1, path)
    pairs = doc.get("pairs")
    if not isinstance(pairs, list):
        raise InputError("expected a list of {T_base_from_flange, T_cam_from_target}", file=path, field="pairs")
    Tbf, Tct = [], []
    for i, rec in enumerate(pairs):
        if not isinstance(rec, dict):
            raise InputError("expected {T_base_from_flange, T_cam_from_target}", file=path, field=f"pairs[{i}]")
        for key, out in (("T_base_from_flange", Tbf), ("T_cam_from_target", Tct)):
            if key not in rec:
                raise InputError("missing", file=path, field=f"pairs[{i}].{key}")
            out.append(rigid(rec[key], path, f"pairs[{i}].{key}"))
    return _pairs("pairs", Tbf, Tct, path)


def _pairs(fmt, Tbf, Tct, path) -> Samples:
    n = len(Tbf)
    return Samples(fmt, np.stack(Tbf) if n else np.zeros((0, 4, 4)), np.stack(Tct) if n else np.zeros((0, 4, 4)),
                   None, [f"pair{i:03d}" for i in range(n)], None, [path])


def load_moveit(path: Path) -> Samples:
    from binpick_cli.formats.document import read_document

    path = Path(path)
    if path.is_dir():
        path = path / "pose_samples.json"
    doc = read_document(path)
    if not isinstance(doc, list):
        raise InputError("expected MoveIt's list of [eef_wrt_world, obj_wrt_sensor] pairs", file=path)
    Tbf, Tct = [], []
    for i, rec in enumerate(doc):
        if not (isinstance(rec, list) and len(rec) == 2):
            raise InputError("expected [eef_wrt_world, obj_wrt_sensor] (two 4x4 matrices)", file=path, field=f"[{i}]")
        Tbf.append(rigid(rec[0], path, f"[{i}][0] (eef_wrt_world)"))
        Tct.append(rigid(rec[1], path, f"[{i}][1] (obj_wrt_sensor)"))
    return _pairs("moveit", Tbf, Tct, path)


def _tabb_board(folder: Path) -> Board:
    path = folder / "calibration_object.txt"
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        raise InputError("file not found", file=path) from None
    size = re.search(r"(\d+)\s*[xX]\s*(\d+)", text)
    tile = re.search(r"tile size\s*:?\s*([0-9.]+)\s*mm", text, re.I)
    if not size or not tile:
        raise InputError("expected 'tile size: <mm> mm' and '<cols>x<rows> chessboard'", file=path)
    return Board("chessboard", int(size.group(1)), int(size.group(2)), float(tile.group(1)) / 1000.0)


def load_tabb(folder: Path, image_pattern: str = "*") -> Samples:
    folder = Path(folder)
    path = folder / "robot_cali.txt"
    try:
        tokens = path.read_text(encoding="utf-8").split()
    except OSError:
        raise InputError("file not found", file=path) from None
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise InputError("expected numbers: the count, then 4x4 matrices", file=path) from None
    if not values or values[0] != int(values[0]):
        raise InputError("expected the number of poses on the first line", file=path, field="count")
    n = int(values[0])
    if len(values) - 1 != 16 * n:
        raise InputError(f"expected {n} 4x4 matrices ({16 * n} numbers) after the count, got {len(values) - 1} "
                         f"numbers", file=path, field="count")
    Tbf = []
    for i in range(n):
        M = np.asarray(values[1 + 16 * i:17 + 16 * i]).reshape(4, 4)
        M[:3, 3] /= 1000.0  # millimetres
        Tbf.append(invert(rigid(M, path, f"pose[{i}]")))  # base-to-hand = T_flange_from_base
    images = list_images(folder / "images", image_pattern) if (folder / "images").is_dir() else []
    if len(images) != n:
        raise InputError(f"expected one image per pose: {n} poses, {len(images)} images in {folder / 'images'}",
                         file=path, field="count")
    board = _tabb_board(folder)
    return Samples("tabb", np.stack(Tbf), None, images, [p.name for p in images], board,
                   list(images) + [path, folder / "calibration_object.txt"])
