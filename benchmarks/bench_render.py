"""Benchmark of render-dataset: seconds per rendered frame against a bare pybullet getCameraImage of
the same scenes, measured in the same run (goal: ratio <= 1.5).

Scenes: 640x480, 20 usb_packs per scene, default parameters otherwise. The baseline rebuilds each
scene with the stage's own scene builder and times only getCameraImage with the same camera, light
and flags (RGB + depth + segmentation, TinyRenderer, shadows). Writes benchmarks/results/render.json.

Each figure is the median of --repeats runs (the machine's timing noise is a few per cent).

Usage: .venv/bin/python benchmarks/bench_render.py [--frames N] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from binpick_cli.render import gl_camera  # noqa: E402
from binpick_cli.stages import render_dataset as stage  # noqa: E402


def time_render(params: stage.Params, out: Path) -> float:
    t0 = time.perf_counter()
    stage.run(out, params, seed=0)
    return time.perf_counter() - t0


def time_bare(params: stage.Params, scenes: int) -> float:
    """Total seconds of getCameraImage alone on the same scenes (one call each)."""
    setup = stage.load_setup(params)
    total = 0.0
    with tempfile.TemporaryDirectory() as work:
        for s in range(scenes):
            with stage.build_scene(params, setup, s, 0, Path(work)) as sc:
                p = sc.world.p
                view, proj = gl_camera.pybullet_matrices(setup.K, sc.T_world_from_cam, setup.width_px,
                                                         setup.height_px, params.near_m, params.far_m)
                t0 = time.perf_counter()
                p.getCameraImage(setup.width_px, setup.height_px, view, proj, renderer=p.ER_TINY_RENDERER,
                                 flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=sc.world.client,
                                 **sc.light)
                total += time.perf_counter() - t0
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    n = args.frames
    median = statistics.median
    base = dict(num_images=n, min_objects=20, max_objects=20, image_width_px=640, image_height_px=480)
    work = Path(tempfile.mkdtemp(prefix="bench-render-"))
    try:
        # warm-up: imports, first pybullet connection, file caches
        stage.run(work / "warm", stage.Params(num_images=1, workers=1), seed=0)
        bares, ones, defaults, seqs = [], [], [], []
        for r in range(args.repeats):
            bares.append(time_bare(stage.Params(**base), n))
            ones.append(time_render(stage.Params(**base, workers=1), work / f"w1_{r}"))
            defaults.append(time_render(stage.Params(**base), work / f"wdef_{r}"))
            seqs.append(time_render(stage.Params(**{**base, "sequence_length": 4}, workers=1), work / f"seq_{r}"))
        bare, one, default, seq = median(bares), median(ones), median(defaults), median(seqs)
        bytes_per_frame = sum(f.stat().st_size for f in (work / "w1_0").rglob("*") if f.is_file()) / n
    finally:
        shutil.rmtree(work, ignore_errors=True)
    workers = min(os.cpu_count() or 1, n)
    res = {
        "benchmark": "render",
        "frames": n, "repeats": args.repeats, "statistic": "median", "parts_per_scene": 20, "image": [640, 480], "object": "usb_pack",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "bare_getCameraImage_s_per_frame": round(bare / n, 4),
        "render_dataset_s_per_frame_1_worker": round(one / n, 4),
        f"render_dataset_s_per_frame_default_{workers}_workers": round(default / n, 4),
        "render_dataset_s_per_frame_sequence4_1_worker": round(seq / n, 4),
        "ratio_1_worker": round(one / bare, 3),
        f"ratio_default_{workers}_workers": round(default / bare, 3),
        "ratio_sequence4_1_worker": round(seq / bare, 3),
        "fps_1_worker": round(n / one, 2),
        f"fps_default_{workers}_workers": round(n / default, 2),
        "dataset_bytes_per_frame": int(bytes_per_frame),
        "goal_ratio": 1.5,
        "notes": "1 worker = one process; a second thread applies sensor effects and encodes files. "
                 "default = one worker process per CPU core, as a user runs it.",
    }
    out = HERE / "results" / "render.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"bare getCameraImage            {bare / n:.3f} s/frame")
    print(f"render-dataset, 1 worker       {one / n:.3f} s/frame   ratio {one / bare:.2f}   {n / one:.2f} fps")
    print(f"render-dataset, default ({workers} wk) {default / n:.3f} s/frame   ratio {default / bare:.2f}   {n / default:.2f} fps")
    print(f"render-dataset, sequences of 4 {seq / n:.3f} s/frame   ratio {seq / bare:.2f}")
    print(f"goal: ratio <= 1.5          -> wrote {out.relative_to(HERE.parent)}")


if __name__ == "__main__":
    main()
