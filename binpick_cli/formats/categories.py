"""Categories file (`binpick.categories` YAML): class names, keypoint names and order, skeleton,
flip pairs and OKS sigmas, for readers of formats that do not carry them (VIA, LabelMe, YOLO)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import atomic_file
from binpick_cli.formats.document import check_header, read_document

SCHEMA = "binpick.categories"
SCHEMA_VERSION = 1


def validate(doc: Any, source: str | Path) -> list[dict]:
    """COCO categories (ids from 1 in file order unless given) from a categories document."""
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    cats = doc.get("categories")
    if not isinstance(cats, list) or not cats:
        raise InputError("expected a non-empty list", file=source, field="categories")
    out, names, ids = [], set(), set()
    for i, c in enumerate(cats):
        pre = f"categories[{i}]"
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise InputError("expected a mapping with a name", file=source, field=pre)
        if c["name"] in names:
            raise InputError(f"duplicate category name {c['name']!r}", file=source, field=f"{pre}.name")
        names.add(c["name"])
        cid = c.get("id", i + 1)
        if not isinstance(cid, int) or cid in ids:
            raise InputError(f"expected a unique integer id, got {cid!r}", file=source, field=f"{pre}.id")
        ids.add(cid)
        kps = c.get("keypoints", [])
        if not isinstance(kps, list) or not all(isinstance(k, str) for k in kps) or len(set(kps)) != len(kps):
            raise InputError("expected a list of unique keypoint names", file=source, field=f"{pre}.keypoints")
        for key in ("skeleton", "flip_pairs"):
            for j, pair in enumerate(c.get(key, [])):
                if (not isinstance(pair, list) or len(pair) != 2
                        or not all(isinstance(k, int) and 1 <= k <= len(kps) for k in pair)):
                    raise InputError(f"expected a pair of 1-based keypoint indices <= {len(kps)}", file=source,
                                     field=f"{pre}.{key}[{j}]")
        sig = c.get("kpt_oks_sigmas")
        if sig is not None and (not isinstance(sig, list) or len(sig) != len(kps)
                                or not all(isinstance(s, (int, float)) and s > 0 for s in sig)):
            raise InputError(f"expected {len(kps)} positive numbers", file=source, field=f"{pre}.kpt_oks_sigmas")
        cat = {"id": cid, "name": c["name"], "supercategory": c.get("supercategory", c["name"]),
               "keypoints": list(kps), "skeleton": [list(p) for p in c.get("skeleton", [])]}
        if "flip_pairs" in c:
            cat["flip_pairs"] = [list(p) for p in c["flip_pairs"]]
        if sig is not None:
            cat["kpt_oks_sigmas"] = [float(s) for s in sig]
        out.append(cat)
    return out


def load(path: str | Path) -> list[dict]:
    return validate(read_document(path), path)


def save(categories: list[dict], path: str | Path) -> None:
    doc = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "categories": categories}
    validate(doc, path)
    with atomic_file(path) as fh:
        yaml.safe_dump(doc, fh, sort_keys=False, default_flow_style=None)
