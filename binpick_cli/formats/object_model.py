"""Object model: `object.yaml` + mesh (OBJ/PLY/STL) (+ optional texture and convex collision parts).

Loaded by built-in name (data/objects/NAME/) or by a path to a folder in the same layout. Every
length in the file (mesh vertices, keypoints, symmetry translations) is in the declared `unit`
and converted to metres on load.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import atomic_file
from binpick_cli.formats.document import check_header, is_number, read_document

SCHEMA = "binpick.object"
SCHEMA_VERSION = 1
UNIT_SCALE_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MESH_SUFFIXES = (".obj", ".ply", ".stl")


def data_dir() -> Path:
    """The built-in data folder (override with $BINPICK_DATA_DIR)."""
    env = os.environ.get("BINPICK_DATA_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "data"


def builtin_names() -> list[str]:
    root = data_dir() / "objects"
    return sorted(p.parent.name for p in root.glob("*/object.yaml"))


@dataclasses.dataclass(frozen=True)
class ObjectClass:
    """One class (COCO category) of an object, e.g. a visible side of a planar part.

    view_normal_obj: (3,) unit vector in the object frame; the class of an instance is the one whose
    normal points most towards the camera (None: the only class). keypoints_obj: (K,3) metres.
    skeleton: 1-based keypoint index pairs (COCO convention). kpt_oks_sigmas: (K,) COCO OKS
    sigmas (unitless, relative to the instance scale sqrt(area)), None when not declared."""

    name: str
    view_normal_obj: np.ndarray | None
    keypoint_names: tuple[str, ...]
    keypoints_obj: np.ndarray
    skeleton: tuple[tuple[int, int], ...]
    kpt_oks_sigmas: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectModel:
    """A loaded object model; all lengths in metres, frame `obj`."""

    name: str
    folder: Path
    unit: str
    mesh_file: Path
    collision_file: Path | None
    texture_file: Path | None
    color_rgb: tuple[float, float, float]
    mass_kg: float
    friction: float
    classes: tuple[ObjectClass, ...]
    symmetries_discrete: np.ndarray  # (S,4,4) T_obj_from_obj, identity excluded
    symmetries_continuous: tuple[dict[str, Any], ...]  # {"axis": (3,), "offset_m": (3,)}
    vertices_m: np.ndarray  # (V,3) float64
    faces: np.ndarray  # (F,3) int32

    @property
    def unit_scale_m(self) -> float:
        return UNIT_SCALE_M[self.unit]

    @property
    def extent_m(self) -> np.ndarray:
        return self.vertices_m.max(0) - self.vertices_m.min(0)

    def class_for_view(self, view_dir_obj: np.ndarray) -> int:
        """Index of the class seen when looking from direction `view_dir_obj` (object -> camera)."""
        if len(self.classes) == 1 or self.classes[0].view_normal_obj is None:
            return 0
        scores = [float(np.dot(c.view_normal_obj, view_dir_obj)) for c in self.classes]
        return int(np.argmax(scores))


def _req(doc: dict, key: str, source: Path, prefix: str = "") -> Any:
    if key not in doc:
        raise InputError("missing", file=source, field=prefix + key)
    return doc[key]


def _array(value: Any, shape: tuple, source: Path, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"expected numbers of shape {shape}", file=source, field=field) from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise InputError(f"expected shape {shape}, got {arr.shape}", file=source, field=field)
    if not np.all(np.isfinite(arr)):
        raise InputError("expected finite numbers", file=source, field=field)
    return arr


def read_mesh(path: Path, scale_m: float, source: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V,3) in metres and faces (F,3) of an OBJ/PLY/STL mesh, via open3d."""
    import open3d as o3d

    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"expected a mesh file ending in {', '.join(MESH_SUFFIXES)}", file=source, field="mesh")
    if not path.is_file():
        raise InputError(f"mesh file not found: {path}", file=source, field="mesh")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False)
    faces = np.asarray(mesh.triangles, dtype=np.int32)
    verts = np.asarray(mesh.vertices, dtype=np.float64) * scale_m
    if len(faces) == 0 or len(verts) == 0:
        raise InputError(f"mesh has no faces: {path}", file=source, field="mesh")
    if not np.all(np.isfinite(verts)):
        raise InputError(f"mesh has non-finite vertex coordinates: {path}", file=source, field="mesh")
    a, b, c = (verts[faces[:, i]] for i in range(3))
    if float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) < 0:
        # renderers cull back faces: an inside-out mesh would render as its far side only
        raise InputError(f"mesh triangles face inwards (negative volume): {path}; flip their winding",
                         file=source, field="mesh")
    return verts, faces


def validate(doc: Any, source: Path) -> dict:
    """Check an object.yaml document; raise InputError naming the field on the first problem."""
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    for key in ("name", "unit", "mesh", "mass_kg", "classes"):
        _req(doc, key, source)
    if doc["unit"] not in UNIT_SCALE_M:
        raise InputError(f"expected one of {sorted(UNIT_SCALE_M)}, got {doc['unit']!r}", file=source, field="unit")
    for key in ("mass_kg", "friction"):
        if key in doc and (not isinstance(doc[key], (int, float)) or doc[key] <= 0):
            raise InputError(f"expected a positive number, got {doc[key]!r}", file=source, field=key)
    classes = doc["classes"]
    if not isinstance(classes, list) or not classes:
        raise InputError("expected a non-empty list", file=source, field="classes")
    for i, c in enumerate(classes):
        pre = f"classes[{i}]."
        if not isinstance(c, dict):
            raise InputError("expected a mapping", file=source, field=f"classes[{i}]")
        _req(c, "name", source, pre)
        kp = c.get("keypoints", {"names": [], "points": []})
        names = _req(kp, "names", source, pre + "keypoints.")
        pts = _array(_req(kp, "points", source, pre + "keypoints."), (len(names), 3), source, pre + "keypoints.points") \
            if names else np.zeros((0, 3))
        del pts
        sig = kp.get("oks_sigmas")
        if sig is not None and (not isinstance(sig, list) or len(sig) != len(names) or not all(
                is_number(v) and v > 0 for v in sig)):
            raise InputError(f"expected {len(names)} positive numbers (one per keypoint)", file=source,
                             field=pre + "keypoints.oks_sigmas")
        for j, pair in enumerate(c.get("skeleton", [])):
            if (not isinstance(pair, list) or len(pair) != 2
                    or not all(isinstance(k, int) and 1 <= k <= len(names) for k in pair)):
                raise InputError(f"expected a pair of 1-based keypoint indices <= {len(names)}", file=source,
                                 field=f"{pre}skeleton[{j}]")
        if "view_normal_obj" in c and c["view_normal_obj"] is not None:
            _array(c["view_normal_obj"], (3,), source, pre + "view_normal_obj")
    if len(classes) > 1 and any(c.get("view_normal_obj") is None for c in classes):
        raise InputError("every class needs view_normal_obj when there are several classes", file=source, field="classes")
    sym = doc.get("symmetry") or {}
    if not isinstance(sym, dict):
        raise InputError("expected a mapping with 'discrete' and/or 'continuous'", file=source, field="symmetry")
    for i, T in enumerate(sym.get("discrete", []) or []):
        _array(T, (4, 4), source, f"symmetry.discrete[{i}]")
    for i, c in enumerate(sym.get("continuous", []) or []):
        _array(_req(c, "axis", source, f"symmetry.continuous[{i}]."), (3,), source, f"symmetry.continuous[{i}].axis")
    return doc


def resolve_folder(name_or_path: str | Path) -> Path:
    """Folder of a built-in object name or of a user path (folder or its object.yaml)."""
    p = Path(name_or_path)
    if p.name == "object.yaml" and p.is_file():
        return p.parent
    if p.is_dir():
        if not (p / "object.yaml").is_file():
            raise InputError("folder has no object.yaml", file=p, field="objects")
        return p
    builtin = data_dir() / "objects" / str(name_or_path)
    if "/" not in str(name_or_path) and (builtin / "object.yaml").is_file():
        return builtin
    known = ", ".join(builtin_names())
    raise InputError(f"unknown object {str(name_or_path)!r}: expected a built-in name ({known}) or a folder with object.yaml",
                     field="objects")


def load(name_or_path: str | Path) -> ObjectModel:
    """Load and validate an object model by built-in name or folder path."""
    folder = resolve_folder(name_or_path)
    source = folder / "object.yaml"
    doc = validate(read_document(source), source)
    s = UNIT_SCALE_M[doc["unit"]]
    verts, faces = read_mesh(folder / doc["mesh"], s, source)
    classes = []
    for c in doc["classes"]:
        kp = c.get("keypoints", {"names": [], "points": []})
        pts = np.asarray(kp["points"], dtype=np.float64).reshape(-1, 3) * s
        normal = c.get("view_normal_obj")
        if normal is not None:
            normal = np.asarray(normal, dtype=np.float64)
            normal = normal / np.linalg.norm(normal)
        classes.append(ObjectClass(name=str(c["name"]), view_normal_obj=normal,
                                   keypoint_names=tuple(str(n) for n in kp["names"]), keypoints_obj=pts,
                                   skeleton=tuple(tuple(int(k) for k in pair) for pair in c.get("skeleton", [])),
                                   kpt_oks_sigmas=None if kp.get("oks_sigmas") is None
                                   else tuple(float(v) for v in kp["oks_sigmas"])))
    sym = doc.get("symmetry") or {}
    disc = np.asarray(sym.get("discrete", []) or np.zeros((0, 4, 4)), dtype=np.float64).reshape(-1, 4, 4).copy()
    disc[:, :3, 3] *= s
    cont = tuple({"axis": np.asarray(c["axis"], dtype=np.float64) / np.linalg.norm(c["axis"]),
                  "offset_m": np.asarray(c.get("offset", [0, 0, 0]), dtype=np.float64) * s}
                 for c in (sym.get("continuous", []) or []))

    def optional_file(key: str) -> Path | None:
        if not doc.get(key):
            return None
        path = folder / doc[key]
        if not path.is_file():
            raise InputError(f"file not found: {path}", file=source, field=key)
        return path

    return ObjectModel(
        name=str(doc["name"]), folder=folder, unit=doc["unit"], mesh_file=folder / doc["mesh"],
        collision_file=optional_file("collision_mesh"), texture_file=optional_file("texture"),
        color_rgb=tuple(float(x) for x in doc.get("color_rgb", [0.7, 0.7, 0.7])),
        mass_kg=float(doc["mass_kg"]), friction=float(doc.get("friction", 0.5)), classes=tuple(classes),
        symmetries_discrete=disc, symmetries_continuous=cont, vertices_m=verts, faces=faces)


def save_yaml(doc: dict, folder: str | Path) -> Path:
    """Validate and write an object.yaml document into `folder` (atomically)."""
    folder = Path(folder)
    target = folder / "object.yaml"
    validate(doc, target)
    with atomic_file(target) as fh:
        yaml.safe_dump(doc, fh, sort_keys=False, default_flow_style=None)
    return target
