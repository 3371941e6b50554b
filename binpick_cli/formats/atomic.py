"""Atomic outputs: a target appears complete or not at all, so Make never sees half a result.

Files are written to a temporary sibling and renamed; folders are built in a temporary sibling
folder and renamed into place at the end. Any exception (KeyboardInterrupt included) removes the
temporary and leaves a previous target untouched.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

from binpick_cli.errors import InputError


def _check_parent(target: Path) -> Path:
    parent = target.parent if str(target.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise InputError("parent of the output is not a folder", file=target, field="--out")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output's parent folder ({exc.strerror})", file=target, field="--out") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError("output folder is not writable", file=target, field="--out")
    return parent


@contextlib.contextmanager
def atomic_dir(target: str | Path) -> Iterator[Path]:
    """Yield a temporary folder that replaces `target` when the block exits without error."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise InputError("output exists and is not a folder", file=target, field="--out")
    parent = _check_parent(target)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    except OSError as exc:
        raise InputError(f"cannot write in the output folder ({exc.strerror})", file=target, field="--out") from None
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=parent))
            os.rename(target, old / "x")
            os.rename(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def atomic_file(target: str | Path, mode: str = "w") -> Iterator[Any]:
    """Open a temporary sibling of `target` for writing; rename it over `target` on success."""
    target = Path(target)
    parent = _check_parent(target)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.tmp-", dir=parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(target: str | Path, obj: Any) -> None:
    """Write `obj` as indented, key-ordered-as-given JSON, atomically."""
    with atomic_file(target) as fh:
        json.dump(obj, fh, indent=1)
        fh.write("\n")
