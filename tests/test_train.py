"""train: resume equivalence, stopping rules, run-folder contract, DDP on gloo, bad input."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from binpick_cli.cli.app import main
from binpick_cli.errors import InputError, StageError
from binpick_cli.formats import checkpoint as ckpt_fmt
from binpick_cli.stages import train as stage

REPO = Path(__file__).resolve().parents[1]

TINY = dict(input_size=64, batch_size=2, epochs=2, workers=0, warmup_epochs=0.5, patience=0)


def tiny(**kw) -> stage.Params:
    return stage.Params(**{**TINY, **kw})


def cli(*args: str) -> int:
    try:
        main(list(args))
    except SystemExit as e:
        return int(e.code or 0)
    return 0


def weights(path: Path) -> dict:
    return ckpt_fmt.load(path).state_dict


def test_run_folder_contract(tiny_usb_dataset, tmp_path):
    out = tmp_path / "run"
    res = stage.run(tiny_usb_dataset, out, tiny(), seed=1)
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "last.pt", "meta.json", "results.csv", "results.png"]
    assert not stage.partial_dir(out).exists()
    assert res.epochs_done == 2 and res.stop_reason == "epochs"
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"]
    for part in ("box", "cls", "dfl", "kpt", "kobj", "seg", "total"):
        assert np.isfinite(float(rows[-1][f"train/{part}"]))
    best = ckpt_fmt.load(out / "best.pt")
    assert best.train is None and best.input_size == 64
    assert [c["name"] for c in best.categories] == ["usb_pack_front", "usb_pack_back"]
    # the front class knows the pack's 180-degree turn as a keypoint permutation
    assert [2, 3, 0, 1] in best.kpt_perms[0]
    ckpt_fmt.build_model(best)  # enough to rebuild the network alone
    last = ckpt_fmt.load(out / "last.pt")
    assert last.train["epoch"] == 2 and last.train["step"] == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["stage"] == "train" and meta["stop_reason"] == "epochs"


class Kill(Exception):
    pass


def test_resume_after_a_kill_mid_epoch_gives_the_same_weights(tiny_usb_dataset, tmp_path):
    p = tiny(save_every_steps=1, epochs=2)
    ref = tmp_path / "ref"
    stage.run(tiny_usb_dataset, ref, p, seed=3)

    out = tmp_path / "run"

    def killer(done, total):
        if done == 5:  # mid-epoch 2 (3 steps per epoch): step 5 is done but not yet saved
            raise Kill

    with pytest.raises(Kill):
        stage.run(tiny_usb_dataset, out, p, seed=3, progress=killer)
    assert not out.exists() and (stage.partial_dir(out) / "last.pt").is_file()
    assert ckpt_fmt.load(stage.partial_dir(out) / "last.pt").train["step"] == 1
    stage.run(tiny_usb_dataset, out, p, seed=3, resume=True)
    a, b = weights(ref / "last.pt"), weights(out / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    ra = list(csv.DictReader(open(ref / "results.csv")))
    rb = list(csv.DictReader(open(out / "results.csv")))
    for x, y in zip(ra, rb):
        for k in x:
            if k.startswith("train/") and k != "train/images_per_s":
                assert float(x[k]) == pytest.approx(float(y[k]), rel=1e-4), k


def test_loader_workers_auto_and_explicit(monkeypatch):
    monkeypatch.setattr(stage.os, "cpu_count", lambda: 16)
    assert stage.loader_workers(-1, "cpu") == 0  # the network's threads have the cores
    assert stage.loader_workers(-1, "cuda") == 8 and stage.loader_workers(-1, "cuda", world=4) == 3
    assert stage.loader_workers(3, "cpu") == 3 and stage.loader_workers(0, "cuda") == 0
    monkeypatch.setattr(stage.os, "cpu_count", lambda: 1)
    assert stage.loader_workers(-1, "cuda") == 1
    assert stage.Params().workers == -1


def test_autocast_dtype_follows_the_device_and_the_cpu(monkeypatch):
    assert stage.autocast_dtype(False, "cuda") is None and stage.autocast_dtype(False, "cpu") is None
    assert stage.autocast_dtype(True, "cuda") is torch.float16
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": True, "amx_bf16": False})
    assert stage.autocast_dtype(True, "cpu") is torch.bfloat16
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": False, "amx_bf16": True})
    assert stage.autocast_dtype(True, "cpu") is torch.bfloat16
    # without native bfloat16 oneDNN emulates it: slower than float32, so not used
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": False, "avx2": True})
    assert stage.autocast_dtype(True, "cpu") is None
    assert stage.autocast_dtype(True, "mps") is None
    assert stage.Params().amp is True


def test_bfloat16_training_runs_the_network_in_bf16_and_the_loss_in_float32(tiny_usb_dataset, tmp_path, monkeypatch):
    from binpick_cli.models import loss as loss_mod

    def dtypes(tree) -> set:
        if isinstance(tree, torch.Tensor):
            return {tree.dtype}
        vals = tree.values() if isinstance(tree, dict) else tree if isinstance(tree, (list, tuple)) else []
        return set().union(*(dtypes(v) for v in vals)) if vals else set()

    net_out, loss_in = [], []
    to_f32, loss_fwd = stage._to_float32, loss_mod.MultiTaskLoss.__call__

    def cast_spy(out):
        if isinstance(out, dict):  # the network's output (the cast recurses into its values)
            net_out.append(dtypes(out))
        return to_f32(out)

    monkeypatch.setattr(stage, "_to_float32", cast_spy)

    def spy(self, out, targets):
        loss_in.append((dtypes(out), torch.is_autocast_enabled("cpu")))
        return loss_fwd(self, out, targets)

    monkeypatch.setattr(loss_mod.MultiTaskLoss, "__call__", spy)
    # forced: this must hold on a CPU without native bfloat16 too (where it is emulated)
    monkeypatch.setattr(stage, "autocast_dtype", lambda amp, device_type: torch.bfloat16 if amp else None)
    p = tiny(epochs=1, max_steps=2)
    bf = stage.run(tiny_usb_dataset, tmp_path / "bf16", p, seed=1)
    train_calls = len(net_out)
    assert train_calls == 2 and all(torch.bfloat16 in d for d in net_out)
    assert all(d == {torch.float32} and not autocast for d, autocast in loss_in[:train_calls])
    fp = stage.run(tiny_usb_dataset, tmp_path / "fp32", stage.Params(**{**TINY, "epochs": 1, "max_steps": 2,
                                                                         "amp": False}), seed=1)
    assert len(net_out) == train_calls  # no autocast, no cast back
    # the same samples and initial weights: the losses agree to bfloat16's precision
    for part in ("box", "cls", "dfl", "kpt", "kobj", "seg", "total"):
        a, b = bf.history[0][f"train/{part}"], fp.history[0][f"train/{part}"]
        assert abs(a - b) <= 0.05 * abs(b) + 1e-4, (part, a, b)
    w_bf, w_fp = weights(tmp_path / "bf16" / "last.pt"), weights(tmp_path / "fp32" / "last.pt")
    assert all(v.dtype == torch.float32 for v in w_bf.values() if v.is_floating_point())
    assert any(not torch.equal(w_bf[k], w_fp[k]) for k in w_fp)


def test_the_log_says_which_precision_the_run_used(tiny_usb_dataset, tmp_path, monkeypatch):
    cases = ((torch.bfloat16, True, "mixed precision: bfloat16 autocast on cpu"),
             (None, True, "mixed precision: none on this cpu"), (None, False, None))
    for i, (dtype, amp, said) in enumerate(cases):
        monkeypatch.setattr(stage, "autocast_dtype", lambda a, d, dtype=dtype: dtype if a else None)
        lines: list[str] = []
        stage.run(tiny_usb_dataset, tmp_path / f"run{i}", tiny(epochs=1, max_steps=1, amp=amp), seed=0,
                  log=lines.append)
        got = [m for m in lines if m.startswith("mixed precision")]
        assert got == ([] if said is None else [got[0]]) and (said is None or got[0].startswith(said)), lines


def test_a_loader_process_changes_no_result(tiny_usb_dataset, tmp_path):
    # augmentation is keyed by (seed, epoch, position): where a sample is prepared cannot matter
    stage.run(tiny_usb_dataset, tmp_path / "in_process", tiny(epochs=1, workers=0), seed=1)
    stage.run(tiny_usb_dataset, tmp_path / "one_worker", tiny(epochs=1, workers=1), seed=1)
    a, b = weights(tmp_path / "in_process" / "last.pt"), weights(tmp_path / "one_worker" / "last.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_cached_samples_equal_read_ones_and_are_fresh_arrays(tiny_usb_dataset):
    ts = stage.load_train_set(tiny_usb_dataset)
    cache = stage._SampleCache(ts)
    cache.fill()
    assert sorted(cache.entries) == list(range(len(ts.images)))
    for i, rec in enumerate(ts.images):
        want, got = stage.read_sample(ts, rec), cache.get(i)
        for field in ("image", "cls", "boxes_xyxy", "kpts", "masks"):
            a, b = getattr(want, field), getattr(got, field)
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), field
        assert got.masks.any()
        # augmentation may write into a sample: that must not reach the cache
        for field in ("image", "cls", "boxes_xyxy", "kpts", "masks"):
            getattr(got, field)[...] = 7
        again = cache.get(i)
        assert np.array_equal(again.image, want.image) and np.array_equal(again.masks, want.masks)
        assert np.array_equal(again.kpts, want.kpts) and np.array_equal(again.boxes_xyxy, want.boxes_xyxy)
    assert stage.cache_bytes(ts) == sum(r.height * r.width * 3 + len(r.anns) * r.height * ((r.width + 7) // 8)
                                        for r in ts.images)


def test_cache_auto_takes_a_quarter_of_the_available_memory_at_most(tiny_usb_dataset, monkeypatch):
    ts = stage.load_train_set(tiny_usb_dataset, check_images=False)
    need = stage.cache_bytes(ts)
    monkeypatch.setattr(stage, "available_memory_bytes", lambda: 4 * need)
    assert stage.use_cache("auto", ts)
    monkeypatch.setattr(stage, "available_memory_bytes", lambda: 4 * need - 1)
    assert not stage.use_cache("auto", ts) and stage.use_cache("ram", ts) and not stage.use_cache("off", ts)
    monkeypatch.setattr(stage, "available_memory_bytes", lambda: None)
    assert not stage.use_cache("auto", ts)
    assert stage.Params().cache == "auto"


def test_the_sample_cache_changes_no_result(tiny_usb_dataset, tmp_path, monkeypatch):
    reads = []
    read = stage.read_sample
    monkeypatch.setattr(stage, "read_sample", lambda ts, rec: (reads.append(rec.image_id), read(ts, rec))[1])
    stage.run(tiny_usb_dataset, tmp_path / "cached", tiny(epochs=2, cache="ram"), seed=1)
    n = len(stage.load_train_set(tiny_usb_dataset, check_images=False).images)
    assert sorted(reads) == sorted(set(reads)) and len(reads) == n  # each image decoded once for 2 epochs
    reads.clear()
    stage.run(tiny_usb_dataset, tmp_path / "read", tiny(epochs=2, cache="off"), seed=1)
    assert len(reads) == 2 * n
    a, b = weights(tmp_path / "cached" / "last.pt"), weights(tmp_path / "read" / "last.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    meta = [json.loads((tmp_path / d / "meta.json").read_text()) for d in ("cached", "read")]
    assert meta[0]["params"] == meta[1]["params"] and "cache" not in meta[0]["params"]


def test_resume_refuses_other_parameters(tiny_usb_dataset, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(Kill):
        stage.run(tiny_usb_dataset, out, tiny(save_every_steps=1), seed=0,
                  progress=lambda d, t: (_ for _ in ()).throw(Kill) if d == 2 else None)
    with pytest.raises(InputError, match="differ"):
        stage.run(tiny_usb_dataset, out, tiny(save_every_steps=1, lr=0.01), seed=0, resume=True)
    with pytest.raises(InputError, match="nothing to resume|no interrupted run"):
        stage.run(tiny_usb_dataset, tmp_path / "other", tiny(), seed=0, resume=True)


def test_loss_threshold_and_max_steps_stop_early(tiny_usb_dataset, tmp_path):
    res = stage.run(tiny_usb_dataset, tmp_path / "a", tiny(epochs=5, loss_threshold=1e6), seed=0)
    assert res.stop_reason == "loss_threshold" and res.epochs_done == 1
    res = stage.run(tiny_usb_dataset, tmp_path / "b", tiny(epochs=5, max_steps=4), seed=0)
    assert res.stop_reason == "max_steps" and res.steps_done == 4
    res = stage.run(tiny_usb_dataset, tmp_path / "c", tiny(epochs=2, max_time_s=1e-6), seed=0)
    assert res.stop_reason == "max_time" and res.epochs_done == 1
    # a limit reached in the last epoch, once every epoch has run, is no early stop
    res = stage.run(tiny_usb_dataset, tmp_path / "d", tiny(epochs=1, max_time_s=1e-6), seed=0)
    assert res.stop_reason == "epochs" and res.epochs_done == 1


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_a_time_budget_refits_the_decay_without_a_jump(schedule):
    p = stage.Params(epochs=10, lr=0.01, lrf=0.01, warmup_epochs=0, schedule=schedule, time_budget_s=100)
    spe, plan = 10, stage.Plan(10)
    # 2 epochs took 40 s: the 60 s left fit 3 more at 20 s each
    new = stage.refit_plan(p, plan, 2, spe, 40.0)
    assert (new.epochs, new.anchor_step) == (5, 20)
    assert stage.lr_at(p, 20, spe, new) == pytest.approx(stage.lr_at(p, 20, spe, plan))  # no jump
    assert stage.lr_at(p, 50, spe, new)[0] == pytest.approx(p.lr * p.lrf)  # the decay ends with the plan
    lrs = [stage.lr_at(p, s, spe, new)[0] for s in range(20, 51)]
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    if schedule == "linear":
        assert lrs[15] == pytest.approx((lrs[0] + lrs[-1]) / 2)
    # a plan that still fits stays as it is (and a never refitted one is the plain schedule)
    assert stage.refit_plan(p, plan, 2, spe, 20.0) is plan
    assert [stage.lr_at(p, s, spe, plan) for s in (0, 37, 99)] == [stage.lr_at(p, s, spe) for s in (0, 37, 99)]
    # never fewer epochs than done, never more than `epochs`
    assert stage.refit_plan(p, plan, 2, spe, 500.0).epochs == 2
    assert stage.refit_plan(p, stage.Plan(4, 10, 0.9), 2, spe, 2.0).epochs == 10


def _step_clock(monkeypatch):
    """train._now reads one second per training step done (set by the returned progress callback)."""
    clock = {"t": 0.0}
    monkeypatch.setattr(stage, "_now", lambda: clock["t"])

    def progress(done, total):
        clock["t"] = float(done)
    return clock, progress


def test_a_time_budget_fits_the_epochs_and_ends_the_decay_in_it(tiny_usb_dataset, tmp_path, monkeypatch):
    # 3 steps an epoch, one "second" each: after epoch 1 the 10 s budget fits 3 epochs of the 6
    p = tiny(epochs=6, time_budget_s=10, lrf=0.01)
    _, progress = _step_clock(monkeypatch)
    out = tmp_path / "b"
    res = stage.run(tiny_usb_dataset, out, p, seed=0, progress=progress)
    assert res.stop_reason == "time_budget" and res.epochs_done == 3
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [int(r["epochs_planned"]) for r in rows] == [3, 3, 3]
    plan = stage.Plan(3, 3, stage._decay(p, stage.Plan(6), 3, 3))
    assert float(rows[-1]["lr"]) == pytest.approx(stage.lr_at(p, 8, 3, plan)[1], rel=1e-5)
    assert float(rows[-1]["lr"]) < 0.5 * stage.lr_at(p, 8, 3)[1]  # far lower than the 6-epoch decay at the same step
    assert json.loads((out / "meta.json").read_text())["stop_reason"] == "time_budget"
    assert ckpt_fmt.load(out / "last.pt").train["plan"][0] == 3


def test_a_time_budget_run_resumes_with_its_plan(tiny_usb_dataset, tmp_path, monkeypatch):
    p = tiny(epochs=6, time_budget_s=10, save_every_steps=1)
    _, progress = _step_clock(monkeypatch)
    ref = tmp_path / "ref"
    stage.run(tiny_usb_dataset, ref, p, seed=3, progress=progress)
    clock, progress = _step_clock(monkeypatch)
    out = tmp_path / "run"

    def killer(done, total):
        progress(done, total)
        if done == 5:  # mid-epoch 2, after the refit at epoch 1's end; step 4 is the last saved
            raise Kill

    with pytest.raises(Kill):
        stage.run(tiny_usb_dataset, out, p, seed=3, progress=killer)
    state = ckpt_fmt.load(stage.partial_dir(out) / "last.pt").train
    assert state["plan"][0] == 3 and state["budget_spent_s"] == 4.0
    clock["t"] = 4.0  # the resumed process starts where the saved state was
    res = stage.run(tiny_usb_dataset, out, p, seed=3, resume=True, progress=progress)
    assert res.stop_reason == "time_budget" and res.epochs_done == 3
    a, b = weights(ref / "last.pt"), weights(out / "last.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny_usb_dataset, tmp_path, monkeypatch):
    from binpick_cli.models import loss as loss_mod

    real = loss_mod.MultiTaskLoss.__call__
    calls = {"n": 0}

    def poisoned(self, out, targets):
        total, parts = real(self, out, targets)
        calls["n"] += 1
        return (total * float("nan") if calls["n"] == 3 else total), parts

    monkeypatch.setattr(loss_mod.MultiTaskLoss, "__call__", poisoned)
    out = tmp_path / "run"
    with pytest.raises(StageError, match="loss became nan at epoch 1, step 3"):
        stage.run(tiny_usb_dataset, out, tiny(save_every_steps=1), seed=0)
    assert not out.exists()
    assert ckpt_fmt.load(stage.partial_dir(out) / "last.pt").train["step"] == 2


def _copy(ds: Path, dst: Path) -> Path:
    shutil.copytree(ds, dst)
    return dst


def test_bad_datasets_exit_2_and_leave_nothing(tiny_usb_dataset, tmp_path):
    coco = json.loads((tiny_usb_dataset / "coco.json").read_text())

    empty = _copy(tiny_usb_dataset, tmp_path / "empty")
    d = dict(coco, annotations=[])
    (empty / "coco.json").write_text(json.dumps(d))
    bad_kp = _copy(tiny_usb_dataset, tmp_path / "badkp")
    d = json.loads(json.dumps(coco))
    d["annotations"][0]["keypoints"] = d["annotations"][0]["keypoints"][:9]
    (bad_kp / "coco.json").write_text(json.dumps(d))
    broken = _copy(tiny_usb_dataset, tmp_path / "broken")
    (broken / coco["images"][1]["file_name"]).write_bytes(b"\x89PNG not really")
    for ds, needle in ((empty, "no annotations"), (bad_kp, "expected 12 values"), (broken, "cannot decode")):
        out = tmp_path / f"run_{ds.name}"
        with pytest.raises(InputError, match=needle):
            stage.run(ds, out, tiny(), seed=0)
        assert not out.exists() and not stage.partial_dir(out).exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(f".run_{ds.name}")]
        assert cli("train", str(ds), "-o", str(out), "--set", "input_size=64", "-q") == 2


def test_cli_help_and_tiny_run(tiny_usb_dataset, tmp_path, capsys):
    assert cli("train", "--help") == 0
    assert "--resume" in capsys.readouterr().out
    out = tmp_path / "run"
    assert cli("train", str(tiny_usb_dataset), "-o", str(out), "--imgsz", "64", "--epochs", "1",
               "--batch-size", "3", "--set", "workers=0", "-q") == 0
    assert (out / "best.pt").is_file()
    assert cli("train", str(tiny_usb_dataset), "-o", str(tmp_path / "x"), "--imgsz", "65") == 2


def test_ddp_two_cpu_processes_on_gloo(tiny_usb_dataset, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29531",
           "-m", "binpick_cli", "train", str(tiny_usb_dataset), "-o", str(out), "--imgsz", "64", "--epochs", "2",
           "--batch-size", "4", "--set", "workers=0", "--set", "time_budget_s=1e6", "-q"]
    r = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["world_size"] == 2 and meta["stop_reason"] == "epochs"
    last = ckpt_fmt.load(out / "last.pt")
    assert last.train["epoch"] == 2
    # the budget's plan, refitted by rank 0 at epoch 1's end and followed by both ranks
    assert [r["epochs_planned"] for r in csv.DictReader(open(out / "results.csv"))] == ["2", "2"]


def test_seg_only_and_keypointless_categories_give_loadable_checkpoints(tiny_usb_dataset, tmp_path):
    res = stage.run(tiny_usb_dataset, tmp_path / "seg", tiny(epochs=1, tasks=("det", "seg")), seed=0)
    ck = ckpt_fmt.load(tmp_path / "seg" / "best.pt")
    assert ck.config.tasks == ("det", "seg") and not any(c.get("keypoints") for c in ck.categories)
    ckpt_fmt.build_model(ck)
    assert res.epochs_done == 1
    # a dataset whose second category has no keypoints: K = 4 slots, the back class uses none
    ds = _copy(tiny_usb_dataset, tmp_path / "mixed")
    coco = json.loads((ds / "coco.json").read_text())
    for c in coco["categories"]:
        if c["id"] == 2:
            c["keypoints"], c["skeleton"] = [], []
            c.pop("kpt_oks_sigmas", None)
    for a in coco["annotations"]:
        if a["category_id"] == 2:
            a["keypoints"], a["num_keypoints"] = [], 0
    (ds / "coco.json").write_text(json.dumps(coco))
    shutil.rmtree(ds / "objects")  # no object models: identity permutations, no flips
    stage.run(ds, tmp_path / "mixed_run", tiny(epochs=1), seed=0)
    ck = ckpt_fmt.load(tmp_path / "mixed_run" / "best.pt")
    assert ck.config.num_keypoints == 4 and ck.categories[1]["keypoints"] == []


@pytest.mark.parametrize("setting", ["val_every_epochs=0", "lambda_seg=-1", "tasks=[det, det]", "workers=-2",
                                     "kpt_loss_fine_weight=2", "infer_size=320", "infer_size=650",
                                     "cache=disk"])
def test_bad_parameters_exit_2(tiny_usb_dataset, tmp_path, setting):
    assert cli("train", str(tiny_usb_dataset), "-o", str(tmp_path / "run"), "--set", setting, "-q") == 2
    assert not (tmp_path / "run").exists()


NO_AUG = dict(brightness=0, contrast=0, exposure_gamma=(1.0, 1.0), hsv_h=0, hsv_s=0, hsv_v=0, noise_std=0,
              scale_jitter=0, translate=0, fliplr=0)


def test_tiny_model_overfits_a_handful_of_rendered_images(tmp_path):
    """Two rendered 128 px images of 2-3 packs: every loss falls, and infer + evaluate on the
    training images reach mAP50 >= 0.9 for boxes
    and keypoints (masks too): the whole chain (targets, assigner, loss, decode, NMS, masks, COCO
    results, OKS with the object's sigmas and symmetry) is consistent."""
    from binpick_cli.stages import evaluate as evaluate_stage
    from binpick_cli.stages import infer as infer_stage
    from binpick_cli.stages import render_dataset

    ds = tmp_path / "ds"
    render_dataset.run(ds, render_dataset.Params(num_images=2, min_objects=2, max_objects=3, image_width_px=128,
                                                 image_height_px=96, camera_height_m=(0.2, 0.22), workers=1,
                                                 preview_images=0), seed=0)
    # 400 full-batch steps; cosine decay to lr/100 lets BatchNorm's running statistics (used by
    # infer) settle on the final weights. last.pt only every 100 epochs: writing it dominates tiny epochs.
    # No fine keypoint term: one of these parts is 7 px tall, where the 0.05-sigma OKS term's
    # gradient (about 1 / its 1.6 px scale) trips the gradient-norm clip and starves the box
    # and class gradients, so that part is never detected (bbox mAP50 0.66; 1.0 without the clip)
    p = stage.Params(input_size=128, batch_size=2, epochs=400, workers=0, patience=0, warmup_epochs=3,
                     lrf=0.01, schedule="cosine", save_period_epochs=100, kpt_loss_fine_weight=0.0, **NO_AUG)
    res = stage.run(ds, tmp_path / "run", p, seed=0)
    first, last = res.history[0], res.history[-1]
    for part in ("box", "cls", "dfl", "kpt", "kobj", "seg"):
        assert last[f"train/{part}"] < first[f"train/{part}"], part
    infer_stage.run(tmp_path / "run" / "last.pt", ds, tmp_path / "pred.json", infer_stage.Params(conf_threshold=0.001))
    m = evaluate_stage.run(ds, tmp_path / "pred.json", tmp_path / "metrics.json", evaluate_stage.Params())
    got = {t: d["overall"]["mAP50"] for t, d in m["tasks"].items()}
    assert got["bbox"] >= 0.9 and got["keypoints"] >= 0.9 and got["segm"] >= 0.9, got


def test_infer_size_trains_on_windows_and_validates_and_ships_at_it(tiny_usb_dataset, tmp_path, monkeypatch):
    from binpick_cli.models import samples

    seen = []
    real = samples.prepare

    def spy(sample, size, rng, params, flip_index, view_size=0):
        out = real(sample, size, rng, params, flip_index, view_size)
        seen.append((rng is not None, size, view_size, out.image.shape[:2]))
        return out

    monkeypatch.setattr(samples, "prepare", spy)
    stage.run(tiny_usb_dataset, tmp_path / "run", tiny(epochs=1, infer_size=96), seed=0, val=tiny_usb_dataset)
    train_calls = {c for c in seen if c[0]}
    val_calls = {c for c in seen if not c[0]}
    assert train_calls == {(True, 64, 96, (64, 64))}  # 64 px windows of images letterboxed to 96
    assert val_calls == {(False, 96, 0, (96, 96))}    # validated whole, at 96
    assert ckpt_fmt.load(tmp_path / "run" / "best.pt").input_size == 96  # infer's default size


def test_an_early_stop_still_validates_and_writes_best(tiny_usb_dataset, tmp_path):
    out = tmp_path / "run"
    res = stage.run(tiny_usb_dataset, out, tiny(epochs=10, max_steps=4, val_every_epochs=5), seed=0,
                    val=tiny_usb_dataset)
    assert res.stop_reason == "max_steps" and res.epochs_done == 2
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert rows[0]["val/bbox_mAP50"] == "" and rows[1]["val/bbox_mAP50"] != ""
    assert res.best_epoch == 2 and (out / "best.pt").is_file()


def test_fine_keypoint_sigmas_are_the_evaluation_sigmas(tmp_path):
    """The fine OKS term scores like `evaluate`: each category's kpt_oks_sigmas, else evaluate's
    default, COCO's own for its person; slots a category does not have get 1 (v = 0 there, so they
    never count)."""
    from types import SimpleNamespace

    from pycocotools.cocoeval import Params as CocoParams

    from binpick_cli.stages import evaluate as evaluate_stage

    cats = [{"id": 1, "name": "a", "keypoints": ["a", "b", "c"], "kpt_oks_sigmas": [0.02, 0.03, 0.04]},
            {"id": 2, "name": "b", "keypoints": ["a", "b"]}, {"id": 3, "name": "c", "keypoints": []},
            {"id": 4, "name": "person", "keypoints": list(evaluate_stage.COCO_PERSON_KEYPOINTS)}]
    got = stage.loss_sigmas_fine(SimpleNamespace(root=tmp_path, categories=cats, K=17))
    d = evaluate_stage.Params().default_kpt_oks_sigma
    want = np.ones((4, 17))
    want[0, :3], want[1, :2], want[3] = [0.02, 0.03, 0.04], d, CocoParams(iouType="keypoints").kpt_oks_sigmas
    np.testing.assert_array_equal(got, want)
    assert stage.Params().kpt_loss_fine_weight == 0.5
    with pytest.raises(ValueError, match="kpt_loss_fine_weight"):
        stage.Params(kpt_loss_fine_weight=1.5)
