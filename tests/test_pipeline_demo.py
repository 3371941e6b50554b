"""The demo pipeline through Make (pipelines/demo.mk): a miniature of `make demo` with a tiny
trained model runs every stage to the report, then Make's view of the run is checked: up to date
as a whole, and a touched params YAML makes exactly its stage and the stages after it out of date."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from binpick_cli.formats import (checkpoint, dataset, grasps, metrics, pose_metrics, poses, predictions, report,
                                 sim_report)

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")

# a few frames, a one-epoch model at 64 px and one short episode: every stage runs, in about a minute
SHRINK = {
    "render-dataset.yaml": {"num_images": 6, "preview_images": 2, "min_objects": 4, "max_objects": 6},
    "train.yaml": {"input_size": 64, "epochs": 1, "batch_size": 2, "max_time_s": 0.0},
    # a useless model must not make the episode long: 2 parts, at most 3 attempts
    "simulate-pick.yaml": {"episodes": 1, "parts_per_bin": [2, 2], "max_attempts": 3},
    "report.yaml": {"preview_images": 2, "grasp_images": 2},
}
# target (relative to DEMO_OUT) of every stage
TARGETS = {"dataset": "dataset/coco.json", "splits": "splits/meta.json", "train": "train/best.pt",
           "predictions": "predictions.json", "metrics": "metrics.json", "poses": "poses.json",
           "pose_metrics": "pose_metrics.json", "grasps": "grasps.json", "sim": "sim/report.json",
           "report": "report.html"}


def make(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    # GPUS=0: the same plan on a machine with a GPU; no settings of a make that runs this test
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    env["GPUS"] = "0"
    # -o: the installation counts as done (a pyproject.toml newer than the stamp must not start pip here)
    return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "-o", ".venv/.installed", *args],
                          capture_output=True, text=True, timeout=timeout, env=env)


def planned(res: subprocess.CompletedProcess) -> list[list[str]]:
    """The binpick command lines of a `make -n` plan, as argument lists."""
    text = res.stdout.replace("\\\n", " ")
    return [shlex.split(line)[1:] for line in text.splitlines() if line.strip().startswith(".venv/bin/binpick ")]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipeline")
    params = tmp / "params"
    shutil.copytree(REPO / "pipelines" / "demo", params)
    for name, changes in SHRINK.items():
        doc = yaml.safe_load((params / name).read_text()) or {}
        (params / name).write_text(yaml.safe_dump({**doc, **changes}, sort_keys=False))
    out = tmp / "out"
    args = [f"DEMO_PARAMS={params}", f"DEMO_OUT={out}", "TRAIN=1", "DEVICE=cpu"]
    res = make("-j2", "demo", *args, timeout=600)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    return params, out, args, res


def test_outputs_valid(run):
    params, out, _, res = run
    assert f"report: {out / 'report.html'}" in res.stdout
    coco = dataset.load_coco(out / "dataset" / "coco.json")
    assert len(coco["images"]) == 6 and len(list((out / "dataset" / "preview").glob("*.png"))) == 2
    val = dataset.load_coco(out / "splits" / "val" / "coco.json")
    train = dataset.load_coco(out / "splits" / "train" / "coco.json")
    assert len(val["images"]) + len(train["images"]) == 6 and val["images"]
    ckpt = checkpoint.load(out / "train" / "best.pt")
    assert ckpt.input_size == 64
    preds = predictions.load(out / "predictions.json")
    assert {p["image_id"] for p in preds} <= {im["id"] for im in val["images"]}
    assert predictions.load_meta(out / "predictions.json")["params"]["conf_threshold"] == 0.001
    assert set(metrics.load(out / "metrics.json")["tasks"]) == {"bbox", "segm", "keypoints"}
    assert list((out / "plots" / "detection").glob("*.png"))
    p = poses.load(out / "poses.json")
    assert p["source"] == "predictions" and len(p["images"]) == len(val["images"])
    pose_metrics.load(out / "pose_metrics.json")
    assert list((out / "plots" / "poses").glob("*.png"))
    g = grasps.load(out / "grasps.json")
    assert g["gripper"]["name"] == "suction_30mm_long" and len(g["images"]) == len(val["images"])
    assert len(list((out / "grasps_overlay").glob("*.png"))) == len(val["images"])
    sim = sim_report.load(out / "sim" / "report.json")
    assert sim["counts"]["attempts"] <= 3
    assert (out / ".model").read_text().strip() == str(out / "train" / "best.pt")
    page = report.load(out / "report.html")
    assert page["sections"] == list(report.SECTIONS)
    assert (out / "report.md").is_file() and (out / "report_files").is_dir()


def test_up_to_date_and_one_yaml_reruns_its_stage_and_later(run):
    params, out, args, _ = run
    res = make("-q", "demo", *args)
    assert res.returncode == 0, make("-n", "demo", *args).stdout
    # a second before now is not enough on a file system with 1 s (or 2 s) times
    future = time.time() + 10
    os.utime(params / "estimate-pose.yaml", (future, future))
    stale = {name for name, target in TARGETS.items() if make("-q", str(out / target), *args).returncode != 0}
    assert stale == {"poses", "pose_metrics", "grasps", "report"}
    assert [cmd[0] for cmd in planned(make("-n", "demo", *args))] == ["estimate-pose", "evaluate", "rank-grasps",
                                                                       "report"]
    # another model (TRAIN=0: the shipped checkpoint) reruns what depends on it, and the file
    # that tells is only read: the TRAIN=1 run is still up to date afterwards
    plan = [cmd[0] for cmd in planned(make("-n", "demo", *args[:2], "TRAIN=0"))]
    assert "render-dataset" not in plan and "train" not in plan
    assert {"infer", "simulate-pick", "report"} <= set(plan)
    os.utime(params / "estimate-pose.yaml", (future - 3600, future - 3600))
    assert make("-q", "demo", *args).returncode == 0


def test_cuboids_plan_without_model():
    """`make -n demo DEMO=cuboids` with TRAIN=0: ground-truth poses by PnP, no infer / evaluate of
    detections, the oracle in simulate-pick, the Robotiq 2F-140 in rank-grasps and the simulation
    (the parameters as the commands resolve them)."""
    res = make("-n", "demo", "DEMO=cuboids", "TRAIN=0", "DEMO_OUT=/nonexistent/cuboids")
    assert res.returncode == 0, res.stderr
    cmds = {cmd[0]: cmd for cmd in planned(res)}
    assert "infer" not in cmds and "train" not in cmds
    assert "--use-gt" in cmds["estimate-pose"] and "--predictions" not in cmds["rank-grasps"]
    assert "--model" not in cmds["simulate-pick"]

    def resolved(cmd: list[str]) -> dict:
        r = subprocess.run([sys.executable, "-m", "binpick_cli", *cmd, "--print-params"], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        return yaml.safe_load(r.stdout)

    assert resolved(cmds["estimate-pose"])["method"] == "pnp"
    assert resolved(cmds["rank-grasps"])["gripper"] == "robotiq_2f140"
    sim = resolved(cmds["simulate-pick"])
    assert (sim["grasp_gripper"], sim["pose_method"], sim["perception"]) == ("robotiq_2f140", "pnp", "oracle")
    assert sim["objects"] == ["soap", "tissue", "calcium_tablet"]


def test_shards_plan(tmp_path):
    """`make -n shards`: every shard rendered by its own command, merged by render-dataset, the
    extra dataset merged in by annotate-convert, split, and trained by torchrun."""
    extra = tmp_path / "extra"
    extra.mkdir()
    (extra / "coco.json").write_text("{}")  # Make only needs the file; -n runs nothing
    res = make("-n", "shards", "SHARDS=3", f"SHARDS_EXTRA={extra}", f"SHARDS_OUT={tmp_path / 'shards'}", "NPROC=2")
    assert res.returncode == 0, res.stderr
    cmds = planned(res)
    renders = [c for c in cmds if c[0] == "render-dataset" and "--shard" in c]
    assert sorted(c[c.index("--shard") + 1] for c in renders) == ["1/3", "2/3", "3/3"]
    merge = next(c for c in cmds if c[0] == "render-dataset" and "--merge" in c)
    assert [Path(x).name for x in merge[2:5]] == ["part-1-of-3", "part-2-of-3", "part-3-of-3"]
    convert = [c for c in cmds if c[0] == "annotate-convert"]
    assert "--merge" in convert[0] and str(extra) in convert[0]
    assert convert[1][1] == str(tmp_path / "shards" / "merged")
    train = [line for line in res.stdout.splitlines() if "torchrun" in line]
    assert len(train) == 1 and "--nproc-per-node 2" in train[0] and "-m binpick_cli train" in train[0]
