"""Provenance sidecar (meta.json): content hashes, no timestamps, validation naming the field."""

from __future__ import annotations

import copy
import hashlib
import json
import re

import pytest

from binpick_cli import __version__
from binpick_cli.errors import InputError
from binpick_cli.formats import provenance
from binpick_cli.formats.provenance import make_meta, sha256_path, validate_meta


def make_tree(root, files: dict[str, bytes]):
    root.mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return root


def test_sha256_of_a_file_is_the_plain_content_hash(tmp_path):
    f = tmp_path / "x.bin"
    data = bytes(range(256)) * 5000  # > 1 MiB, several read chunks
    f.write_bytes(data)
    assert sha256_path(f) == hashlib.sha256(data).hexdigest()
    assert sha256_path(str(f)) == sha256_path(f)
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert sha256_path(empty) == hashlib.sha256(b"").hexdigest()


def test_sha256_of_a_folder_is_deterministic(tmp_path):
    files = {"b.txt": b"bee", "a.txt": b"ay", "sub/c.bin": b"\x00\x01"}
    d1 = make_tree(tmp_path / "one", files)
    # same content, created in the opposite order
    d2 = make_tree(tmp_path / "two", dict(reversed(list(files.items()))))
    h = sha256_path(d1)
    assert re.fullmatch(r"[0-9a-f]{64}", h)
    assert sha256_path(d1) == h
    assert sha256_path(d2) == h
    # an empty sub-folder does not change the hash (files only)
    (d2 / "emptydir").mkdir()
    assert sha256_path(d2) == h


@pytest.mark.parametrize("change", ["content", "rename", "add", "remove", "move"])
def test_sha256_of_a_folder_sees_every_change(tmp_path, change):
    files = {"a.txt": b"ay", "sub/c.bin": b"\x00\x01"}
    d = make_tree(tmp_path / "d", files)
    before = sha256_path(d)
    if change == "content":
        (d / "a.txt").write_bytes(b"az")
    elif change == "rename":
        (d / "a.txt").rename(d / "b.txt")
    elif change == "add":
        (d / "new.txt").write_bytes(b"")
    elif change == "remove":
        (d / "a.txt").unlink()
    elif change == "move":
        (d / "sub" / "c.bin").rename(d / "c.bin")
    assert sha256_path(d) != before


def test_sha256_of_a_folder_has_no_boundary_collisions(tmp_path):
    # one file whose content spells the next file's name must not hash like two files
    d1 = make_tree(tmp_path / "one", {"a": b"xb\x00y"})
    d2 = make_tree(tmp_path / "two", {"a": b"x", "b": b"y"})
    assert sha256_path(d1) != sha256_path(d2)
    d3 = make_tree(tmp_path / "three", {"a": b"xsub/c\x00z"})
    d4 = make_tree(tmp_path / "four", {"a": b"x", "sub/c": b"z"})
    assert sha256_path(d3) != sha256_path(d4)


def test_make_meta_content_and_no_timestamps(tmp_path):
    f = tmp_path / "in.txt"
    f.write_bytes(b"input")
    d = make_tree(tmp_path / "objs", {"m.obj": b"v 0 0 0\n"})
    params = {"count": 2, "range_m": [0.1, 0.2]}
    m1 = make_meta("render-dataset", params, 7, [f, d], {"frames": 3})
    m2 = make_meta("render-dataset", copy.deepcopy(params), 7, [f, d], {"frames": 3})
    assert m1 == m2
    assert json.dumps(m1, sort_keys=True) == json.dumps(m2, sort_keys=True)
    assert m1["schema"] == "binpick.meta" and m1["schema_version"] == 1
    assert m1["tool"] == "binpick" and m1["tool_version"] == __version__
    assert m1["stage"] == "render-dataset" and m1["seed"] == 7 and m1["params"] == params
    assert m1["frames"] == 3
    assert m1["inputs"] == [{"path": str(f), "sha256": hashlib.sha256(b"input").hexdigest()},
                            {"path": str(d), "sha256": sha256_path(d)}]
    keys = set(m1) | {k for entry in m1["inputs"] for k in entry}
    assert keys == {"schema", "schema_version", "tool", "tool_version", "stage", "seed", "params", "inputs",
                    "frames", "path", "sha256"}  # nothing time-, host- or user-dependent
    # a changed input changes the sidecar
    f.write_bytes(b"input2")
    assert make_meta("render-dataset", params, 7, [f, d], {"frames": 3}) != m1
    assert validate_meta(m1, "meta.json") is m1


def _meta():
    return make_meta("stage-x", {"a": 1}, None, [])


@pytest.mark.parametrize("value", [0, 2, "1", None])
def test_validate_meta_wrong_schema_version(value):
    m = _meta()
    m["schema_version"] = value
    with pytest.raises(InputError) as exc:
        validate_meta(m, "out/meta.json")
    assert exc.value.field == "schema_version"
    assert "schema_version" in str(exc.value) and "out/meta.json" in str(exc.value)


def test_validate_meta_missing_version_and_wrong_schema():
    m = _meta()
    del m["schema_version"]
    with pytest.raises(InputError, match="schema_version"):
        validate_meta(m, "m.json")
    m = _meta()
    m["schema"] = "binpick.poses"
    with pytest.raises(InputError) as exc:
        validate_meta(m, "m.json")
    assert exc.value.field == "schema"
    with pytest.raises(InputError):
        validate_meta([m], "m.json")


@pytest.mark.parametrize("key", ["tool_version", "stage", "params", "inputs"])
def test_validate_meta_missing_key_names_the_field(key):
    m = _meta()
    del m[key]
    with pytest.raises(InputError) as exc:
        validate_meta(m, "meta.json")
    assert exc.value.field == key
    assert f"meta.json: {key}: missing" == str(exc.value)


def test_schema_constants():
    assert provenance.SCHEMA == "binpick.meta" and provenance.SCHEMA_VERSION == 1
