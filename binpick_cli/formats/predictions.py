"""Predictions: a COCO results JSON (a plain list, so pycocotools' `loadRes` reads it as is) and its
sidecar `<file>.meta.json` (`binpick.meta` with `schema: binpick.predictions`-style extras).

Each result: image_id (int), category_id (int), score (float in [0, 1]), bbox [x, y, w, h] (COCO
continuous px), and where the model has them segmentation (RLE {size: [H, W], counts: str}) and
keypoints [x, y, score] * K (COCO continuous px; score = visibility probability in [0, 1]).

The sidecar (written by infer) carries `predictions_schema: binpick.predictions`,
`predictions_schema_version: 1`, the images [{id, file_name, width, height}] and the categories
the ids refer to. Results from other tools (no sidecar) load too.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import is_number, read_document

SCHEMA = "binpick.predictions"
SCHEMA_VERSION = 1


def validate(doc: Any, source: str | Path, num_keypoints: int | None = None) -> list[dict]:
    """Checks the list and every result's fields; `num_keypoints` (if given) fixes len(keypoints)/3."""
    if not isinstance(doc, list):
        raise InputError("expected a COCO results list at the top level", file=source)
    for i, r in enumerate(doc):
        pre = f"[{i}]"
        if not isinstance(r, dict):
            raise InputError("expected a result mapping", file=source, field=pre)
        for key in ("image_id", "category_id"):
            if not isinstance(r.get(key), int) or isinstance(r.get(key), bool):
                raise InputError("expected an integer", file=source, field=f"{pre}.{key}")
        if not is_number(r.get("score")) or not 0.0 <= r["score"] <= 1.0:
            raise InputError("expected a number in [0, 1]", file=source, field=f"{pre}.score")
        b = r.get("bbox")
        if not (isinstance(b, list) and len(b) == 4 and all(is_number(v) for v in b) and b[2] >= 0 and b[3] >= 0):
            raise InputError("expected [x, y, w, h] with w, h >= 0", file=source, field=f"{pre}.bbox")
        seg = r.get("segmentation")
        if seg is not None:
            if isinstance(seg, dict):
                size = seg.get("size")
                if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size)
                        and isinstance(seg.get("counts"), (str, list))):
                    raise InputError("expected RLE {size: [H, W], counts}", file=source, field=f"{pre}.segmentation")
            elif not isinstance(seg, list):
                raise InputError("expected RLE or polygons", file=source, field=f"{pre}.segmentation")
        kp = r.get("keypoints")
        if kp is not None:
            if not (isinstance(kp, list) and len(kp) % 3 == 0 and all(is_number(v) for v in kp)):
                raise InputError("expected [x, y, score] * K numbers", file=source, field=f"{pre}.keypoints")
            if num_keypoints is not None and len(kp) != 3 * num_keypoints:
                raise InputError(f"expected {num_keypoints} keypoints, got {len(kp) // 3}", file=source,
                                 field=f"{pre}.keypoints")
    return doc


def load(path: str | Path, num_keypoints: int | None = None) -> list[dict]:
    return validate(read_document(Path(path)), path, num_keypoints)


def meta_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".meta.json")


def save(path: str | Path, results: list[dict], meta: dict | None = None) -> None:
    """Validate, then write, each atomically, the sidecar (if given) and then the list (compact): the
    predictions file is a Make target, so it must not appear before its sidecar."""
    validate(results, path)
    if meta is not None:
        meta = dict(meta)
        meta.setdefault("predictions_schema", SCHEMA)
        meta.setdefault("predictions_schema_version", SCHEMA_VERSION)
        write_json(meta_path(path), meta)
    write_json(path, results, compact=True)


def load_meta(path: str | Path) -> dict | None:
    """The sidecar of a predictions file, or None when there is none."""
    mp = meta_path(path)
    if not mp.is_file():
        return None
    try:
        return json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e})", file=mp) from None
