"""Benchmark of the multi-task network (paper 000 Tables 2 and 3), measured side by side in one run.

1. Latency at batch 1, 640 and 320 px, on this CPU: the multi-task model (boxes + masks +
   keypoints), the seg-only and pose-only variants built by the same code, and the two single-task
   models run in sequence. Forward pass alone (ExportModule: network + decode), and full `infer`
   (letterbox + forward + NMS / mask / keypoint post-processing + RLE encoding) on rendered
   640x480 frames. Full infer uses the shipped checkpoint's predictions so the number of
   detections is realistic; each single-task variant post-processes the same detections with only
   the fields it has (masks or keypoints). Goal: multi-task <= 0.60x the sequential pair and
   <= 1.15x seg-only. Each ratio twice: the ratio of the medians, and (paired_ratios_*) the
   median with the 10th / 90th percentiles of the ratios round by round (in a round each variant
   runs once, back to back, so a pair shares the machine's speed of that moment). Parameters and
   GFLOPs of each variant (as built). Every variant runs as `infer` runs a network on a CPU
   (models.net.for_inference: BatchNorm folded into the convolutions, channels-last); the
   multi-task net as built (BatchNorm unfolded, PyTorch's default layout) is the baseline of that
   choice, timed against it in rounds of their own, in alternating order
   (forward_multitask_vs_unfolded_contiguous).
2. Training throughput (images/s) at 320 on CPU: `train` on a rendered usb_pack dataset for a
   few short epochs (batch 16), the first excluded; with the defaults (data loading in the
   training process, decoded samples cached in RAM, bfloat16 autocast on a CPU with native
   bfloat16) and, as baselines, with one loader process, without the cache, and without the cache
   in float32 (the defaults before both).
3. Accuracy (--accuracy-run RUN --accuracy-val VAL [NAME]): evaluates a finished training run
   (best.pt) on a held-out rendered set through `infer` + `evaluate`, and reports box, mask and
   keypoint P / R / mAP50 / mAP50-95 next to paper 000 Table 1's numbers.

Writes benchmarks/results/network.json (merging accuracy entries from earlier runs).

Usage: .venv/bin/python benchmarks/bench_network.py [--repeats N] [--model data/models/usb_pack.pt]
       [--accuracy-run RUN_DIR --accuracy-val VAL_DATASET --accuracy-name usb_pack]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from binpick_cli.report.paper import TABLE2_MULTI_TASK  # noqa: E402

RESULTS = HERE / "results" / "network.json"
PAPER_TABLE1 = TABLE2_MULTI_TASK  # the multi-task row over both sides (paper 000 Tables 1 and 2)
GOALS = {"bbox": 0.97, "segm": 0.90, "keypoints": 0.95}


def _interleaved_ms(fns: dict, repeats: int, rounds: dict | None = None, alternate: bool = False) -> dict:
    """Median ms of each fn, timed in rounds of one call each (this VM's speed drifts by tens of
    per cent within a minute: timing one variant after another compares slow phases with fast).
    rounds, when given, receives every fn's per-round ms (for paired ratios). alternate: every
    other round runs the fns in reverse order, so none always follows the same one."""
    for fn in fns.values():
        fn()  # warm-up
        fn()
    ts: dict = {name: [] for name in fns}
    order = list(fns.items())
    for r in range(repeats):
        for name, fn in (order[::-1] if alternate and r % 2 else order):
            t0 = time.perf_counter()
            fn()
            ts[name].append(time.perf_counter() - t0)
    if rounds is not None:
        rounds.update({name: [1e3 * t for t in v] for name, v in ts.items()})
    return {name: 1e3 * statistics.median(v) for name, v in ts.items()}


def paired_ratio(rounds: dict, num: str, den: str) -> dict:
    """The ratio num / den of each round (the two timed back to back, so they share the machine's
    state of that moment): median and the 10th / 90th percentiles over the rounds."""
    r = np.array(rounds[num]) / np.array(rounds[den])
    return {"median": round(float(np.median(r)), 3), "p10": round(float(np.percentile(r, 10)), 3),
            "p90": round(float(np.percentile(r, 90)), 3), "rounds": len(r)}


def variants(nc: int, k: int):
    import torch

    from binpick_cli.models.config import NetConfig
    from binpick_cli.models.net import ExportModule, MultiTaskNet, for_inference

    out = {}
    for name, tasks in (("multitask", ("det", "seg", "kpt")), ("seg_only", ("det", "seg")), ("pose_only", ("det", "kpt"))):
        torch.manual_seed(0)
        net = MultiTaskNet(NetConfig(num_classes=nc, num_keypoints=k if "kpt" in tasks else 0, tasks=tasks)).eval()
        # counted as built; run as infer runs a network on a CPU (BatchNorm folded, channels-last), every variant alike
        out[name] = (net, ExportModule(for_inference(copy.deepcopy(net), "cpu")))
    return out


def latency(repeats: int, frames: list[np.ndarray], model_path: Path | None) -> dict:
    """Forward and full-infer latency (ms, median) per variant and size."""
    import torch

    from binpick_cli.models.net import ExportModule, count_params, gflops, memory_format_for
    from binpick_cli.models.postprocess import postprocess
    from binpick_cli.models.preprocess import letterbox, to_tensor_layout
    from binpick_cli.stages import infer as infer_stage

    nc, k = 2, 4
    vs = variants(nc, k)
    res: dict = {"params": {n: count_params(net) for n, (net, _) in vs.items()},
                 "gflops_640": {n: round(gflops(net, 640), 3) for n, (net, _) in vs.items()}}
    trained = infer_stage.load_model(model_path) if model_path and model_path.is_file() else None
    layout = memory_format_for("cpu")
    plain = ExportModule(vs["multitask"][0]).eval()  # as built: BatchNorm unfolded, PyTorch's default layout
    for size in (640, 320):
        x = torch.from_numpy(np.stack([to_tensor_layout(letterbox(frames[0], size)[0])])).contiguous(
            memory_format=layout)
        x_plain = x.contiguous()
        with torch.inference_mode():
            seg, pose = vs["seg_only"][1], vs["pose_only"][1]
            fwd_rounds: dict = {}
            fwd = _interleaved_ms({**{name: (lambda e=exp: e(x)) for name, (_, exp) in vs.items()},
                                   "sequential_seg_then_pose": lambda: (seg(x), pose(x))}, repeats, fwd_rounds)
            # baseline: the net as built (how infer ran it before for_inference), in rounds of its own
            # with the multi-task net, in alternating order: run between the variants, it slowed down
            # whichever ran next
            plain_rounds: dict = {}
            fwd_plain = _interleaved_ms({"multitask": lambda: vs["multitask"][1](x),
                                         "multitask_unfolded_contiguous": lambda: plain(x_plain)}, repeats,
                                        plain_rounds, alternate=True)
            fwd["multitask_in_baseline_rounds"] = fwd_plain["multitask"]
            fwd["multitask_unfolded_contiguous"] = fwd_plain["multitask_unfolded_contiguous"]
        # full infer: the same realistic detections for every variant (from the trained model where
        # shipped, else from the untrained multi-task net at a threshold that keeps ~20 per frame)
        if trained is not None and trained.input_size != size:
            src = infer_stage.load_model(model_path, input_size=size)
        else:
            src = trained
        per_frame = []
        for img in frames:
            square, lb = letterbox(img, size)
            xt = to_tensor_layout(square)[None]
            if src is not None:
                pred, proto = src.forward(xt)
                conf = 0.25
            else:
                with torch.inference_mode():
                    pred, proto = (t.numpy() for t in vs["multitask"][1](torch.from_numpy(xt)))
                conf = float(np.sort(pred[0, :, 4:4 + nc].max(1))[-20])
            per_frame.append((img, xt, lb, pred, proto, conf))
        A = per_frame[0][3].shape[1]
        n_det = []

        def post(pred, proto, lb, conf, drop_kpt: bool, drop_seg: bool):
            if drop_kpt:
                pred = np.concatenate([pred[..., :4 + nc], pred[..., 4 + nc + 3 * k:]], -1)
            if drop_seg:
                pred, proto = pred[..., :pred.shape[-1] - proto.shape[1]], proto[:, :0]
            dets = postprocess(pred, proto, [lb], nc, conf, 0.7, 300)
            cats = [{"id": i + 1, "name": f"c{i}", "keypoints": [] if drop_kpt else [f"k{j}" for j in range(k)]}
                    for i in range(nc)]
            infer_stage.to_results(dets[0], 0, cats)
            return len(dets[0])

        with torch.inference_mode():
            fns = {}
            for name, (_, exp) in vs.items():
                def one(name=name, exp=exp):
                    for img, xt, lb, pred, proto, conf in per_frame:
                        sq, lb2 = letterbox(img, size)
                        exp(torch.from_numpy(to_tensor_layout(sq)[None]).contiguous(memory_format=layout))
                        n = post(pred, proto, lb2, conf, name == "seg_only", name == "pose_only")
                        if name == "multitask":
                            n_det.append(n)
                fns[name] = one

            def seq():
                for img, xt, lb, pred, proto, conf in per_frame:
                    sq, lb2 = letterbox(img, size)
                    t = torch.from_numpy(to_tensor_layout(sq)[None]).contiguous(memory_format=layout)
                    vs["seg_only"][1](t)
                    post(pred, proto, lb2, conf, True, False)
                    vs["pose_only"][1](t)
                    post(pred, proto, lb2, conf, False, True)
            fns["sequential_seg_then_pose"] = seq
            full_rounds: dict = {}
            full = {name: v / len(per_frame) for name, v in _interleaved_ms(fns, repeats, full_rounds).items()}
        res[f"forward_ms_{size}"] = {n: round(v, 2) for n, v in fwd.items()}
        res[f"infer_ms_{size}"] = {n: round(v, 2) for n, v in full.items()}
        res[f"ratios_{size}"] = {
            "forward_multitask_vs_sequential": round(fwd["multitask"] / fwd["sequential_seg_then_pose"], 3),
            "forward_multitask_vs_seg_only": round(fwd["multitask"] / fwd["seg_only"], 3),
            "infer_multitask_vs_sequential": round(full["multitask"] / full["sequential_seg_then_pose"], 3),
            "infer_multitask_vs_seg_only": round(full["multitask"] / full["seg_only"], 3),
            "forward_multitask_vs_unfolded_contiguous":
                round(fwd_plain["multitask"] / fwd_plain["multitask_unfolded_contiguous"], 3)}
        # the same ratios round by round: the goal's verdict wants their spread, not only a ratio of medians
        res[f"paired_ratios_{size}"] = {
            "forward_multitask_vs_sequential": paired_ratio(fwd_rounds, "multitask", "sequential_seg_then_pose"),
            "forward_multitask_vs_seg_only": paired_ratio(fwd_rounds, "multitask", "seg_only"),
            "infer_multitask_vs_sequential": paired_ratio(full_rounds, "multitask", "sequential_seg_then_pose"),
            "infer_multitask_vs_seg_only": paired_ratio(full_rounds, "multitask", "seg_only"),
            "forward_multitask_vs_unfolded_contiguous":
                paired_ratio(plain_rounds, "multitask", "multitask_unfolded_contiguous")}
        res[f"detections_per_frame_{size}"] = round(float(np.mean(n_det)), 1) if n_det else 0
        res[f"anchors_{size}"] = A
    res["detections_from"] = str(model_path) if trained is not None else "untrained net, top 20 scores"
    return res


def _throughput_once(dataset: Path, batch: int, workers: int, epochs: int = 3, amp: bool = True,
                     cache: str = "auto") -> tuple[float, int]:
    """(images/s, steps timed) over whole epochs after the first: from the last step of epoch 1 to
    the last of epoch `epochs`, so epoch ends (checkpoints, data-loader start-up) count as they do
    in a real run, and the first epoch's warm-up does not."""
    from binpick_cli.stages import train as train_stage

    n_images = len(json.loads((dataset / "coco.json").read_text())["images"])
    per_epoch = -(-n_images // batch)
    stamps: dict[int, float] = {}
    work = Path(tempfile.mkdtemp(prefix="bench-train-"))
    try:
        p = train_stage.Params(input_size=320, batch_size=batch, epochs=epochs, workers=workers, patience=0, amp=amp,
                               cache=cache)
        train_stage.run(dataset, work / "run", p, seed=0, progress=lambda d, t: stamps.__setitem__(d, time.perf_counter()))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    steps = (epochs - 1) * per_epoch
    return (epochs - 1) * n_images / (stamps[epochs * per_epoch] - stamps[per_epoch]), steps


def throughput(dataset: Path, batch: int = 16) -> dict:
    """Training images/s at 320 with the defaults (data loaded in the training process on the
    CPU, decoded samples cached in RAM, bfloat16 autocast where this CPU has it natively) and, as
    baselines measured in the same run: one loader process; no sample cache; no cache and float32
    (amp off: the defaults before bfloat16 and the cache). Two rounds, the second in reverse
    order, so the machine's drift hits all alike and no variant always runs first; the best of
    each variant's two runs is reported, and every run in runs_images_per_s."""
    import torch

    from binpick_cli.stages import train as train_stage

    auto = train_stage.loader_workers(train_stage.Params().workers, "cpu")
    variants = {"default": (auto, True, "auto"), "one_loader_process": (1, True, "auto"),
                "no_cache": (auto, True, "off"), "float32_no_cache": (auto, False, "off")}
    runs: dict[str, list[float]] = {k: [] for k in variants}
    timed = 0
    order = list(variants.items())
    for r in range(2):
        for name, (w, amp, cache) in (order[::-1] if r % 2 else order):  # each variant early once, late once
            ips, n = _throughput_once(dataset, batch, w, amp=amp, cache=cache)
            runs[name].append(ips)
            timed = n
    best = {k: max(v) for k, v in runs.items()}
    dtype = train_stage.autocast_dtype(True, "cpu")
    return {"images_per_s_320_batch16": round(best["default"], 2),
            "images_per_s_320_batch16_one_loader_process": round(best["one_loader_process"], 2),
            "default_vs_one_loader_process": round(best["default"] / best["one_loader_process"], 3),
            "images_per_s_320_batch16_no_cache": round(best["no_cache"], 2),
            "default_vs_no_cache": round(best["default"] / best["no_cache"], 3),
            "images_per_s_320_batch16_float32_no_cache": round(best["float32_no_cache"], 2),
            "default_vs_float32_no_cache": round(best["default"] / best["float32_no_cache"], 3),
            "no_cache_vs_float32_no_cache": round(best["no_cache"] / best["float32_no_cache"], 3),
            "runs_images_per_s": {k: [round(v, 2) for v in vs] for k, vs in runs.items()},
            "default_autocast": str(dtype).removeprefix("torch.") if dtype is not None else "float32",
            "default_cache": train_stage.use_cache("auto", train_stage.load_train_set(dataset, check_images=False)),
            "cpu_capabilities": {k: bool(v) for k, v in torch.cpu.get_capabilities().items()
                                 if k in ("avx512_bf16", "amx_bf16")} if hasattr(torch.cpu, "get_capabilities") else {},
            "default_workers": auto, "steps_timed": timed,
            "note": "epochs 2-3 of 3, whole (epoch ends included), on 640x480 frames with 8-20 parts, "
                    "augmentation on; best of two runs each, the second round in reverse order"}


def _with_sigma(val: Path, dst: Path, sigma_of_k) -> Path:
    """A view of dataset `val` whose categories carry other OKS sigmas (images and object models
    linked, not copied)."""
    dst.mkdir()
    coco = json.loads((val / "coco.json").read_text())
    for c in coco["categories"]:
        if c.get("keypoints"):
            c["kpt_oks_sigmas"] = [sigma_of_k(len(c["keypoints"]))] * len(c["keypoints"])
    (dst / "coco.json").write_text(json.dumps(coco))
    for name in ("rgb", "objects", "frames"):
        if (val / name).exists():
            (dst / name).symlink_to((val / name).resolve())
    return dst


def accuracy(run_dir: Path, val: Path) -> dict:
    """Metrics of best.pt on `val`; keypoints also with Ultralytics' sigma 1/K, the one paper 000's
    Table 1 was measured with (its tool's default for non-human keypoints)."""
    from binpick_cli.formats import checkpoint as ckpt_fmt
    from binpick_cli.stages import evaluate as evaluate_stage
    from binpick_cli.stages import infer as infer_stage

    work = Path(tempfile.mkdtemp(prefix="bench-acc-"))
    try:
        t0 = time.perf_counter()
        infer_stage.run(run_dir / "best.pt", val, work / "pred.json", infer_stage.Params(conf_threshold=0.001))
        infer_s = time.perf_counter() - t0
        m = evaluate_stage.run(val, work / "pred.json", work / "metrics.json", evaluate_stage.Params())
        ul = _with_sigma(val, work / "val_sigma_1_over_k", lambda k: 1.0 / k)
        m_ul = evaluate_stage.run(ul, work / "pred.json", work / "metrics_ul.json", evaluate_stage.Params())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    meta = json.loads((run_dir / "meta.json").read_text())
    rows = (run_dir / "results.csv").read_text().splitlines()
    table = {}
    for task, d in m["tasks"].items():
        o = d["overall"]
        table[task] = {"P": o["P"], "R": o["R"], "mAP50": o["mAP50"], "mAP50_95": o["mAP50_95"],
                       # COCO's summary, with AP by (visible) area: small < 32^2 px, large > 96^2
                       "coco_stats": d["stats"],
                       "per_class": {c["name"]: {k: c.get(k) for k in ("P", "R", "mAP50", "mAP50_95")}
                                     for c in d.get("classes", [])},
                       "goal_mAP50": GOALS.get(task), "paper000_table1": PAPER_TABLE1.get(task)}
    if "keypoints" in m_ul["tasks"]:
        o = m_ul["tasks"]["keypoints"]["overall"]
        table["keypoints_sigma_1_over_k"] = {"P": o["P"], "R": o["R"], "mAP50": o["mAP50"], "mAP50_95": o["mAP50_95"],
                                             "paper000_table1": PAPER_TABLE1["keypoints"]}
    ck = ckpt_fmt.load(run_dir / "best.pt")
    return {"run": str(run_dir), "val": str(val), "val_images": m["images"], "metrics": table,
            "infer_wall_s_conf_0.001": round(infer_s, 1),
            "epochs_done": meta.get("epochs_done"), "best_epoch": meta.get("best_epoch"),
            "stop_reason": meta.get("stop_reason"), "train_params": meta.get("params"),
            "classes": ck.class_names, "model_input_size": int(ck.input_size), "csv_rows": len(rows) - 1}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--train-steps", type=int, default=10, help="steps (batches of 16) per epoch in the throughput runs")
    ap.add_argument("--model", type=Path, default=REPO / "data" / "models" / "usb_pack.pt")
    ap.add_argument("--accuracy-run", type=Path)
    ap.add_argument("--accuracy-val", type=Path)
    ap.add_argument("--accuracy-name", default="usb_pack")
    ap.add_argument("--skip-speed", action="store_true", help="only the accuracy part")
    ap.add_argument("--only-training", action="store_true", help="only the training-throughput part")
    ap.add_argument("--only-latency", action="store_true", help="only the latency part (the training figures kept)")
    args = ap.parse_args()

    import torch

    from binpick_cli.stages import render_dataset
    from binpick_cli.stages import infer as infer_stage

    res = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    res.update({"benchmark": "network", "statistic": "median; latency variants timed in interleaved rounds",
                "machine": {"cpus": torch.get_num_threads(), "python": platform.python_version(),
                            "torch": torch.__version__, "platform": platform.platform()}})
    if not args.skip_speed:
        work = Path(tempfile.mkdtemp(prefix="bench-net-"))
        try:
            ds = work / "ds"
            # train_steps batches an epoch for the throughput runs
            render_dataset.run(ds, render_dataset.Params(num_images=args.frames if args.only_latency else
                                                         max(args.frames, 16 * args.train_steps),
                                                         preview_images=0), seed=5)
            frames = [infer_stage.read_image(p) for p in sorted((ds / "rgb").glob("*.png"))[:args.frames]]
            if not args.only_training:
                res["latency"] = latency(args.repeats, frames, args.model)
            if not args.only_latency:
                res["training"] = throughput(ds)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        res["goals"] = {"infer_multitask_vs_sequential": 0.60, "infer_multitask_vs_seg_only": 1.15}
    if args.accuracy_run:
        res.setdefault("accuracy", {})[args.accuracy_name] = accuracy(args.accuracy_run, args.accuracy_val)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k in ("latency", "training", "accuracy")}, indent=1))


if __name__ == "__main__":
    main()
