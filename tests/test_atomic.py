"""Atomic outputs: a target appears complete or not at all (DESIGN.md section 3)."""

from __future__ import annotations

import json
import os
import stat

import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import atomic_dir, atomic_file, write_json


def names(folder):
    return sorted(p.name for p in folder.iterdir())


# ---------------------------------------------------------------- atomic_dir


def test_atomic_dir_creates_target(tmp_path):
    target = tmp_path / "out"
    with atomic_dir(target) as tmp:
        assert tmp.parent == tmp_path and tmp != target
        assert not target.exists()  # nothing visible until the block ends
        (tmp / "a.txt").write_text("A")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text("B")
    assert (target / "a.txt").read_text() == "A"
    assert (target / "sub" / "b.txt").read_text() == "B"
    assert names(tmp_path) == ["out"]
    assert stat.S_IMODE(target.stat().st_mode) == 0o755


@pytest.mark.parametrize("exc_type", [ValueError, KeyboardInterrupt])
def test_atomic_dir_failure_leaves_nothing(tmp_path, exc_type):
    target = tmp_path / "out"
    with pytest.raises(exc_type):
        with atomic_dir(target) as tmp:
            (tmp / "half.txt").write_text("half")
            raise exc_type("boom")
    assert not target.exists()
    assert names(tmp_path) == []


BINPICK_META = '{"schema": "binpick.meta", "schema_version": 1}'


def test_atomic_dir_replaces_existing_target(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    (target / "meta.json").write_text(BINPICK_META)  # a previous binpick output
    with atomic_dir(target) as tmp:
        (tmp / "new.txt").write_text("new")
    assert names(target) == ["new.txt"]
    assert (target / "new.txt").read_text() == "new"
    assert names(tmp_path) == ["out"]


def test_atomic_dir_replaces_an_empty_folder(tmp_path):
    (tmp_path / "out").mkdir()
    with atomic_dir(tmp_path / "out") as tmp:
        (tmp / "new.txt").write_text("new")
    assert names(tmp_path / "out") == ["new.txt"]


@pytest.mark.parametrize("meta", [None, '{"schema": "something.else"}', "not json"])
def test_atomic_dir_refuses_a_foreign_folder(tmp_path, meta):
    target = tmp_path / "notes"
    target.mkdir()
    (target / "precious.txt").write_text("keep me")
    if meta is not None:
        (target / "meta.json").write_text(meta)
    with pytest.raises(InputError) as err:
        with atomic_dir(target) as tmp:
            (tmp / "x").write_text("x")
    assert "--out" in str(err.value) and "not a binpick output" in str(err.value)
    assert (target / "precious.txt").read_text() == "keep me"
    assert names(tmp_path) == ["notes"]


def test_atomic_dir_refuses_the_current_folder_and_its_parents(tmp_path, monkeypatch):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    for target in (".", "..", str(tmp_path)):
        with pytest.raises(InputError, match="current folder"):
            with atomic_dir(target):
                pass
    assert names(work) == []


@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_atomic_dir_failure_keeps_previous_target(tmp_path, exc_type):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    (target / "meta.json").write_text(BINPICK_META)
    with pytest.raises(exc_type):
        with atomic_dir(target) as tmp:
            (tmp / "new.txt").write_text("new")
            raise exc_type()
    assert names(target) == ["meta.json", "old.txt"]
    assert (target / "old.txt").read_text() == "old"
    assert names(tmp_path) == ["out"]


def test_atomic_dir_creates_missing_parents(tmp_path):
    target = tmp_path / "a" / "b" / "out"
    with atomic_dir(target) as tmp:
        (tmp / "x").write_text("x")
    assert (target / "x").read_text() == "x"
    assert names(target.parent) == ["out"]


def test_atomic_dir_target_is_a_file(tmp_path):
    target = tmp_path / "out"
    target.write_text("i am a file")
    with pytest.raises(InputError) as exc:
        with atomic_dir(target):
            pytest.fail("the block must not run")
    assert "--out" in str(exc.value) and str(target) in str(exc.value)
    assert target.read_text() == "i am a file"
    assert names(tmp_path) == ["out"]


def test_atomic_dir_parent_is_a_file(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    with pytest.raises(InputError) as exc:
        with atomic_dir(blocker / "out"):
            pytest.fail("the block must not run")
    assert exc.value.field == "--out"
    assert exc.value.exit_code == 2
    assert names(tmp_path) == ["blocker"]


def test_atomic_dir_grandparent_is_a_file(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    with pytest.raises(InputError):
        with atomic_dir(blocker / "sub" / "out"):
            pytest.fail("the block must not run")
    assert names(tmp_path) == ["blocker"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into a 0o500 folder")
def test_atomic_dir_unwritable_parent(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        with pytest.raises(InputError) as exc:
            with atomic_dir(parent / "out"):
                pytest.fail("the block must not run")
        assert exc.value.field == "--out"
        assert names(parent) == []
    finally:
        parent.chmod(0o700)


# ---------------------------------------------------------------- atomic_file


def test_atomic_file_text_and_binary(tmp_path):
    target = tmp_path / "out.txt"
    with atomic_file(target) as fh:
        fh.write("héllo\n")
        assert not target.exists()
    assert target.read_text(encoding="utf-8") == "héllo\n"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    with atomic_file(tmp_path / "out.bin", "wb") as fh:
        fh.write(b"\x00\x01")
    assert (tmp_path / "out.bin").read_bytes() == b"\x00\x01"
    assert names(tmp_path) == ["out.bin", "out.txt"]


@pytest.mark.parametrize("exc_type", [OSError, KeyboardInterrupt])
def test_atomic_file_failure_leaves_nothing(tmp_path, exc_type):
    target = tmp_path / "out.json"
    with pytest.raises(exc_type):
        with atomic_file(target) as fh:
            fh.write("{half")
            raise exc_type()
    assert not target.exists()
    assert names(tmp_path) == []


def test_atomic_file_replaces_existing(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with atomic_file(target) as fh:
        fh.write("new")
    assert target.read_text() == "new"
    assert names(tmp_path) == ["out.txt"]


@pytest.mark.parametrize("exc_type", [ValueError, KeyboardInterrupt])
def test_atomic_file_failure_keeps_previous(tmp_path, exc_type):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(exc_type):
        with atomic_file(target) as fh:
            fh.write("new")
            raise exc_type()
    assert target.read_text() == "old"
    assert names(tmp_path) == ["out.txt"]


def test_atomic_file_parent_is_a_file(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    with pytest.raises(InputError) as exc:
        with atomic_file(blocker / "out.txt"):
            pytest.fail("the block must not run")
    assert exc.value.field == "--out"
    assert blocker.read_text() == "x"
    assert names(tmp_path) == ["blocker"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into a 0o500 folder")
def test_atomic_file_unwritable_parent(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        with pytest.raises(InputError):
            with atomic_file(parent / "out.txt"):
                pytest.fail("the block must not run")
        assert names(parent) == []
    finally:
        parent.chmod(0o700)


def test_write_json(tmp_path):
    target = tmp_path / "sub" / "x.json"
    write_json(target, {"b": 1, "a": [1, 2]})
    text = target.read_text()
    assert text.endswith("\n")
    assert json.loads(text) == {"b": 1, "a": [1, 2]}
    assert text.index('"b"') < text.index('"a"')  # key order as given
    with pytest.raises(TypeError):
        write_json(target, {"x": object()})
    assert json.loads(target.read_text()) == {"b": 1, "a": [1, 2]}  # failed write keeps the old file
    assert names(target.parent) == ["x.json"]


def test_unwritable_parent_branch_even_as_root(tmp_path, monkeypatch):
    # as root the chmod tests above skip; pin the os.access branch by making it report "not writable"
    import binpick_cli.formats.atomic as atomic_mod

    monkeypatch.setattr(atomic_mod.os, "access", lambda path, mode: False)
    for ctx in (atomic_dir(tmp_path / "out"), atomic_file(tmp_path / "out.txt")):
        with pytest.raises(InputError) as exc:
            with ctx:
                pytest.fail("the block must not run")
        assert exc.value.field == "--out" and "not writable" in str(exc.value)
    assert names(tmp_path) == []
