"""`binpick render-dataset` as a user runs it: help, a tiny real run, exit code 2 on bad input with a
message naming file and field, and no output left behind after a failure or Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from binpick_cli.formats import dataset as dataset_fmt

TINY = ["--set", "num_images=1", "--set", "min_objects=3", "--set", "max_objects=4",
        "--set", "image_width_px=160", "--set", "image_height_px=120", "--set", "workers=1"]


def binpick(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


def test_help():
    root = binpick("--help")
    assert root.returncode == 0 and "render-dataset" in root.stdout
    sub = binpick("render-dataset", "--help")
    assert sub.returncode == 0
    for word in ("--out", "--shard", "--merge", "--params", "--set", "--print-params", "--seed"):
        assert word in sub.stdout


def test_print_params_round_trips(tmp_path):
    res = binpick("render-dataset", "-o", str(tmp_path / "x"), "--print-params", "--set", "num_images=4")
    assert res.returncode == 0
    resolved = yaml.safe_load(res.stdout)
    assert resolved["num_images"] == 4 and resolved["objects"] == ["usb_pack"]
    (tmp_path / "p.yaml").write_text(res.stdout)
    again = binpick("render-dataset", "-o", str(tmp_path / "x"), "--print-params", "--params", str(tmp_path / "p.yaml"))
    assert yaml.safe_load(again.stdout) == resolved
    assert not (tmp_path / "x").exists()


def test_tiny_run_and_merge(tmp_path):
    out = tmp_path / "ds"
    res = binpick("render-dataset", "-o", str(out), "-q", "--seed", "2", *TINY)
    assert res.returncode == 0, res.stderr
    assert res.stdout == ""  # data goes to files, never to stdout
    coco = dataset_fmt.load_coco(out / "coco.json")
    assert len(coco["images"]) == 1 and coco["annotations"]
    dataset_fmt.load_frame(out / "frames" / "000000.npz")
    assert json.loads((out / "meta.json").read_text())["seed"] == 2
    assert leftovers(tmp_path) == ["ds"]
    merged = binpick("render-dataset", "--merge", str(out), "-o", str(tmp_path / "m"), "-q")
    assert merged.returncode == 0, merged.stderr
    assert (tmp_path / "m" / "coco.json").read_bytes() == (out / "coco.json").read_bytes()


def _bad_object(tmp_path: Path, kind: str) -> Path:
    folder = tmp_path / kind
    folder.mkdir()
    (folder / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n" + ("" if kind == "nofaces" else "f 1 2 3\n"))
    doc = {"schema": "binpick.object", "schema_version": 1, "name": kind, "unit": "mm",
           "mesh": "m.obj" if kind != "nomesh" else "missing.obj", "mass_kg": 0.1, "classes": [{"name": kind}]}
    (folder / "object.yaml").write_text(yaml.safe_dump(doc))
    return folder


@pytest.mark.parametrize("case, expect", [
    ("unknown_object", ["objects", "nope"]),
    ("unknown_param", ["num_imags", "num_images"]),
    ("bad_type", ["num_images", "integer"]),
    ("too_many", ["max_objects", "fit"]),
    ("nofaces", ["object.yaml", "mesh", "no faces"]),
    ("nomesh", ["object.yaml", "mesh", "not found"]),
    ("bad_camera", ["cam.yaml", "K"]),
    ("out_under_file", ["--out"]),
    ("bad_shard", ["--shard"]),
    ("bad_params_file", ["p.yaml", "max_objectz", "max_objects"]),
    ("bad_device", ["--device", "cuda:N"]),
    ("bad_K", ["K", "[fx, fy, cx, cy]"]),
    ("negative_seed", ["--seed"]),
])
def test_bad_input_exits_2_naming_the_field(tmp_path, case, expect):
    out = tmp_path / "out"
    extra: list[str] = []
    if case == "unknown_object":
        extra = ["--set", "objects=[nope]"]
    elif case == "unknown_param":
        extra = ["--set", "num_imags=3"]
    elif case == "bad_type":
        extra = ["--set", "num_images=many"]
    elif case == "too_many":
        extra = ["--set", "max_objects=900", "--set", "objects=[tissue]"]
    elif case in ("nofaces", "nomesh"):
        extra = ["--set", f"objects=[{_bad_object(tmp_path, case)}]"]
    elif case == "bad_camera":
        (tmp_path / "cam.yaml").write_text(yaml.safe_dump({"schema": "binpick.camera", "schema_version": 1,
                                                            "image_width_px": 640, "image_height_px": 480,
                                                            "K": [[500, 0, 320], [0, 500, 240]]}))
        extra = ["--set", f"camera={tmp_path / 'cam.yaml'}"]
    elif case == "out_under_file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "out"
    elif case == "bad_shard":
        extra = ["--shard", "3/2"]
    elif case == "bad_K":
        extra = ["--set", "K=[1, 2, 3]"]
    elif case == "negative_seed":
        extra = ["--seed", "-1"]
    elif case == "bad_device":
        extra = ["--device", "gpu0"]
    elif case == "bad_params_file":
        (tmp_path / "p.yaml").write_text("max_objectz: 3\n")
        extra = ["--params", str(tmp_path / "p.yaml")]
    before = leftovers(tmp_path)
    res = binpick("render-dataset", "-o", str(out), *TINY, *extra)
    assert res.returncode == 2, (res.returncode, res.stderr)
    message = res.stderr.strip().splitlines()[-1]
    for word in expect:
        assert word in message, message
    assert "Traceback" not in res.stderr
    assert leftovers(tmp_path) == before  # no output, no temporary folder


def _restore_default_signals() -> None:
    # a job started in the background inherits SIGINT ignored; a user's terminal does not
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    os.setpgrp()  # its own process group, as a terminal job has


@pytest.mark.parametrize("sig, code, workers", [(signal.SIGINT, 130, 1), (signal.SIGTERM, 128 + signal.SIGTERM, 1),
                                                (signal.SIGINT, 130, 2)])
def test_interrupt_leaves_nothing(tmp_path, sig, code, workers):
    """Ctrl-C (or a SIGTERM from make / a scheduler) in the middle of a render: no dataset, no
    temporary folder."""
    proc = subprocess.Popen([sys.executable, "-m", "binpick_cli", "render-dataset", "-o", str(tmp_path / "ds"),
                             "--set", "num_images=200", "--set", f"workers={workers}", "--set", "image_width_px=160",
                             "--set", "image_height_px=120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_restore_default_signals)
    deadline = time.time() + 60
    while time.time() < deadline and not any(p.name.startswith(".ds.tmp-") for p in tmp_path.iterdir()):
        time.sleep(0.05)
    assert any(p.name.startswith(".ds.tmp-") for p in tmp_path.iterdir()), "render never started"
    time.sleep(1.0)
    # a terminal's Ctrl-C goes to the whole process group (pool workers included)
    os.killpg(proc.pid, sig) if sig == signal.SIGINT else proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err.count("Traceback") == 0, err
    assert leftovers(tmp_path) == []


def test_merge_needs_every_shard(tmp_path):
    assert binpick("render-dataset", "-o", str(tmp_path / "s1"), "--shard", "1/2", "-q", *TINY).returncode == 0
    res = binpick("render-dataset", "--merge", str(tmp_path / "s1"), "-o", str(tmp_path / "m"))
    assert res.returncode == 2 and "shard" in res.stderr and "1/2" in res.stderr
    assert not (tmp_path / "m").exists()


def test_refuses_to_replace_a_foreign_folder(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "precious.txt").write_text("keep")
    res = binpick("render-dataset", "-o", str(tmp_path / "notes"), *TINY)
    assert res.returncode == 2 and "--out" in res.stderr
    assert (tmp_path / "notes" / "precious.txt").read_text() == "keep"


def test_failed_rerun_keeps_the_previous_output(tmp_path):
    out = tmp_path / "ds"
    assert binpick("render-dataset", "-o", str(out), "-q", *TINY).returncode == 0
    before = (out / "coco.json").read_bytes()
    res = binpick("render-dataset", "-o", str(out), *TINY, "--set", "objects=[nope]")
    assert res.returncode == 2
    assert (out / "coco.json").read_bytes() == before
    assert leftovers(tmp_path) == ["ds"]


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_module_entry_point_matches_console_script():
    res = binpick("--version")
    assert res.returncode == 0 and res.stdout.startswith("binpick ")
