"""Camera preset / intrinsics file (`binpick.camera` YAML or JSON): image size, K (3,3) in pixels,
OpenCV distortion (k1, k2, p1, p2, k3), and the depth sensor's working range in metres."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import atomic_file
from binpick_cli.formats.document import check_header, read_document
from binpick_cli.formats.object_model import data_dir

SCHEMA = "binpick.camera"
SCHEMA_VERSION = 1


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    name: str
    width_px: int
    height_px: int
    K: np.ndarray  # (3,3) float64
    dist: np.ndarray  # (5,) float64
    depth_min_m: float = 0.1
    depth_max_m: float = 3.0

    def to_doc(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "name": self.name,
                "image_width_px": self.width_px, "image_height_px": self.height_px,
                "K": self.K.tolist(), "dist": self.dist.tolist(),
                "depth_min_m": self.depth_min_m, "depth_max_m": self.depth_max_m}


def builtin_names() -> list[str]:
    return sorted(p.stem for p in (data_dir() / "cameras").glob("*.yaml"))


def validate(doc: Any, source: str | Path) -> Camera:
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    for key in ("image_width_px", "image_height_px"):
        v = doc.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise InputError(f"expected a positive integer, got {v!r}", file=source, field=key)
    if "K" not in doc:
        raise InputError("missing", file=source, field="K")
    try:
        K = np.asarray(doc["K"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("expected a 3x3 matrix of numbers", file=source, field="K") from None
    if K.shape != (3, 3):
        raise InputError(f"expected shape (3, 3), got {K.shape}", file=source, field="K")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0 and np.all(np.isfinite(K))):
        raise InputError("expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", file=source, field="K")
    try:
        dist = np.asarray(doc.get("dist", [0.0] * 5), dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("expected 5 numbers (k1, k2, p1, p2, k3)", file=source, field="dist") from None
    if dist.shape != (5,):
        raise InputError(f"expected 5 coefficients (k1, k2, p1, p2, k3), got shape {dist.shape}", file=source, field="dist")
    for key in ("depth_min_m", "depth_max_m"):
        v = doc.get(key)
        if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
            raise InputError(f"expected a number in metres, got {v!r}", file=source, field=key)
    dmin, dmax = float(doc.get("depth_min_m", 0.1)), float(doc.get("depth_max_m", 3.0))
    if not 0 < dmin < dmax:
        raise InputError("expected 0 < depth_min_m < depth_max_m", file=source, field="depth_min_m")
    return Camera(name=str(doc.get("name", Path(source).stem)), width_px=doc["image_width_px"],
                  height_px=doc["image_height_px"], K=K, dist=dist, depth_min_m=dmin, depth_max_m=dmax)


def load(name_or_path: str | Path) -> Camera:
    """Load a camera by built-in preset name or by path (YAML or JSON)."""
    p = Path(name_or_path)
    if not p.is_file():
        builtin = data_dir() / "cameras" / f"{name_or_path}.yaml"
        if "/" in str(name_or_path) or not builtin.is_file():
            raise InputError(f"unknown camera {str(name_or_path)!r}: expected a preset ({', '.join(builtin_names())}) "
                             "or a camera file", field="camera")
        p = builtin
    doc = read_document(p)
    return validate(doc, p)


def save(camera: Camera, path: str | Path) -> None:
    with atomic_file(path) as fh:
        yaml.safe_dump(camera.to_doc(), fh, sort_keys=False, default_flow_style=None)
