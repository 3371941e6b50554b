"""Provenance sidecar: `<out>.meta.json` beside a file output, or `meta.json` inside a folder output.

Content: schema, tool version, stage, resolved params, seed, and input paths with SHA-256 content
hashes. No timestamps, so identical runs give identical sidecars.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Iterable

from binpick_cli import __version__
from binpick_cli.errors import InputError
from binpick_cli.formats.document import check_header

SCHEMA = "binpick.meta"
SCHEMA_VERSION = 1


def sha256_path(path: str | Path) -> str:
    """SHA-256 of a file, or of a folder's files (relative names, sizes and contents, sorted by name)."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        if path.is_dir():
            # name and byte length before the content, so no two different folders share a stream
            h.update(str(f.relative_to(path)).encode() + b"\0" + str(f.stat().st_size).encode() + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def make_meta(stage: str, params: dict[str, Any], seed: int | None, inputs: Iterable[str | Path] = (),
              extra: dict[str, Any] | None = None) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "tool": "binpick",
        "tool_version": __version__,
        "stage": stage,
        "seed": seed,
        "params": params,
        "inputs": [{"path": str(p), "sha256": sha256_path(p)} for p in inputs],
    }
    if extra:
        meta.update(extra)
    return meta


def validate_meta(meta: Any, source: str | Path) -> dict[str, Any]:
    check_header(meta, SCHEMA, SCHEMA_VERSION, source)
    for key in ("tool_version", "stage", "params", "inputs"):
        if key not in meta:
            raise InputError("missing", file=source, field=key)
    return meta
