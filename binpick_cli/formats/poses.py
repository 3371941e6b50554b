"""Poses: `poses.json` (binpick.poses v1), written by estimate-pose, read by evaluate and
rank-grasps. See FORMATS.md for every field.

Per image, per instance: the pose `T_cam_from_obj` (4x4, metres; null when the method failed), the
method, `ok` and a `failure` reason, the quality figures of the method, and where used the
protective check (`cgp`) and the robot-frame values (`T_base_from_obj`, `robot`). An instance says
which input it came from: `ann_id` (ground truth, --use-gt) or `det_index` (row in the predictions
list, whose `bbox` it copies).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import check_header, is_integer, is_number, read_document

SCHEMA = "binpick.poses"
SCHEMA_VERSION = 1
METHODS = ("planar-keypoints", "pnp", "register", "pca")
SOURCES = ("gt", "predictions")
CGP_VERDICTS = ("keep", "replace", "reject")
_MATRIX_FIELDS = ("T_cam_from_obj", "T_cam_from_pickup", "T_base_from_obj", "T_cam_from_obj_before_cgp")


def check_transform(value: Any, source, field: str) -> None:
    ok = (isinstance(value, list) and len(value) == 4
          and all(isinstance(r, list) and len(r) == 4 and all(is_number(v) for v in r) for r in value))
    if not ok:
        raise InputError("expected a 4x4 list of numbers (row-major)", file=source, field=field)
    T = np.asarray(value, dtype=np.float64)
    R = T[:3, :3]
    if (np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9 or np.abs(R @ R.T - np.eye(3)).max() > 1e-5
            or np.linalg.det(R) < 0):
        raise InputError("expected a rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)",
                         file=source, field=field)


def validate(doc: Any, source: str | Path) -> dict:
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    if doc.get("source") not in SOURCES:
        raise InputError(f"expected one of {', '.join(SOURCES)}, got {doc.get('source')!r}", file=source, field="source")
    images = doc.get("images")
    if not isinstance(images, list):
        raise InputError("expected a list", file=source, field="images")
    seen: set[int] = set()
    for i, im in enumerate(images):
        pre = f"images[{i}]"
        if not isinstance(im, dict):
            raise InputError("expected a mapping", file=source, field=pre)
        if not is_integer(im.get("image_id")):
            raise InputError("expected an integer", file=source, field=f"{pre}.image_id")
        if im["image_id"] in seen:
            raise InputError(f"image_id {im['image_id']} appears twice", file=source, field=f"{pre}.image_id")
        seen.add(im["image_id"])
        if not isinstance(im.get("file_name"), str):
            raise InputError("expected a string", file=source, field=f"{pre}.file_name")
        insts = im.get("instances")
        if not isinstance(insts, list):
            raise InputError("expected a list", file=source, field=f"{pre}.instances")
        for j, inst in enumerate(insts):
            ipre = f"{pre}.instances[{j}]"
            if not isinstance(inst, dict):
                raise InputError("expected a mapping", file=source, field=ipre)
            if not is_integer(inst.get("category_id")):
                raise InputError("expected an integer", file=source, field=f"{ipre}.category_id")
            if not isinstance(inst.get("object_name"), str):
                raise InputError("expected a string", file=source, field=f"{ipre}.object_name")
            if inst.get("method") not in METHODS:
                raise InputError(f"expected one of {', '.join(METHODS)}, got {inst.get('method')!r}", file=source,
                                 field=f"{ipre}.method")
            if not is_number(inst.get("score")) or not 0.0 <= inst["score"] <= 1.0:
                raise InputError("expected a number in [0, 1]", file=source, field=f"{ipre}.score")
            if not isinstance(inst.get("ok"), bool):
                raise InputError("expected true or false", file=source, field=f"{ipre}.ok")
            if inst.get("ann_id") is not None and not is_integer(inst["ann_id"]):
                raise InputError("expected an integer or null", file=source, field=f"{ipre}.ann_id")
            if inst.get("det_index") is not None and not is_integer(inst["det_index"]):
                raise InputError("expected an integer or null", file=source, field=f"{ipre}.det_index")
            b = inst.get("bbox")
            if b is not None and not (isinstance(b, list) and len(b) == 4 and all(is_number(v) for v in b)):
                raise InputError("expected [x, y, w, h]", file=source, field=f"{ipre}.bbox")
            T = inst.get("T_cam_from_obj")
            if inst["ok"] and T is None:
                raise InputError("expected a 4x4 pose when ok is true", file=source, field=f"{ipre}.T_cam_from_obj")
            if not inst["ok"] and not isinstance(inst.get("failure"), str):
                raise InputError("expected a reason (string) when ok is false", file=source, field=f"{ipre}.failure")
            for key in _MATRIX_FIELDS:
                if inst.get(key) is not None:
                    check_transform(inst[key], source, f"{ipre}.{key}")
            q = inst.get("quality", {})
            if not isinstance(q, dict) or not all(isinstance(k, str) and (is_number(v) or v is None) for k, v in q.items()):
                raise InputError("expected a mapping of names to numbers", file=source, field=f"{ipre}.quality")
            cgp = inst.get("cgp")
            if cgp is not None:
                if not isinstance(cgp, dict) or cgp.get("verdict") not in CGP_VERDICTS:
                    raise InputError(f"expected verdict one of {', '.join(CGP_VERDICTS)}", file=source,
                                     field=f"{ipre}.cgp.verdict")
                if cgp.get("failure") is not None and not isinstance(cgp["failure"], str):
                    raise InputError("expected a reason (string) or null", file=source, field=f"{ipre}.cgp.failure")
                if not is_number(cgp.get("D0_m")) and not (cgp.get("D0_m") is None and cgp.get("failure")):
                    raise InputError("expected a number (metres; null only with a failure)", file=source,
                                     field=f"{ipre}.cgp.D0_m")
    return doc


def load(path: str | Path) -> dict:
    return validate(read_document(Path(path)), path)


def save(path: str | Path, doc: dict) -> None:
    """Validate, then write atomically."""
    validate(doc, path)
    write_json(path, doc)


def matrix(value: list | None) -> np.ndarray | None:
    """A stored 4x4 (nested lists) as a float64 array (None stays None)."""
    return None if value is None else np.asarray(value, dtype=np.float64).reshape(4, 4)
