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


def _is_replaceable(folder: Path) -> bool:
    """An existing output folder may be replaced only if it is empty or a previous binpick output
    (it holds a binpick provenance sidecar): never a user's folder that happens to be named."""
    if not any(folder.iterdir()):
        return True
    meta = folder / "meta.json"
    try:
        return json.loads(meta.read_text(encoding="utf-8")).get("schema") == "binpick.meta"
    except (OSError, ValueError, AttributeError):
        return False


@contextlib.contextmanager
def atomic_dir(target: str | Path) -> Iterator[Path]:
    """Yield a temporary folder that replaces `target` when the block exits without error.

    An existing `target` is replaced only when empty or a previous binpick output; the current
    folder and its ancestors are refused."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise InputError("output exists and is not a folder", file=target, field="--out")
    resolved, cwd = target.resolve(), Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise InputError("output would replace the current folder or one of its parents", file=target, field="--out")
    if target.exists() and not _is_replaceable(target):
        raise InputError("output folder exists and is not a binpick output (no binpick meta.json); "
                         "choose a new or empty folder", file=target, field="--out")
    parent = _check_parent(target)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    except OSError as exc:
        raise InputError(f"cannot write in the output folder ({exc.strerror})", file=target, field="--out") from None
    old = None
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=parent))
            os.rename(target, old / "x")
        os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and (old / "x").exists() and not target.exists():
            os.rename(old / "x", target)  # put the previous output back
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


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


def write_json(target: str | Path, obj: Any, compact: bool = False) -> None:
    """Write `obj` as JSON with keys in the given order, atomically: indented, or `compact` (one
    line, through json's C encoder, for large files such as coco.json)."""
    with atomic_file(target) as fh:
        if compact:
            json.dump(obj, fh, separators=(",", ":"))
        else:
            json.dump(obj, fh, indent=1)
        fh.write("\n")
