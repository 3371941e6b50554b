"""Compile rank-grasps' numba kernels into their on-disk cache ahead of first use.

The kernels are compiled with cache=True: the first process that calls them spends about a
minute compiling (the grasp, collision, surface and observation modules), every later one loads
them in a fraction of a second. `make setup` runs this module once, so the first `rank-grasps`
(or `simulate-pick`, `make demo`, the test suite) does not stall. It runs the real stage on a small
rendered frame (one 320x240 image of three usb_packs) with every family and both kinds of gripper,
so each kernel is compiled for the argument types the stage passes it. A source change
invalidates a module's cache; its kernels then compile again on first use.

Usage: python -m binpick_cli.grasp.warmup
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

GRIPPERS = ("robotiq_2f85", "suction_30mm")


def compile_kernels(work_dir: Path) -> float:
    """Render one frame into work_dir, solve its poses and rank its grasps with every family for
    each of GRIPPERS; returns the wall time in seconds."""
    import numpy as np

    from binpick_cli import params as params_mod
    from binpick_cli.grasp.scene import PointGrid
    from binpick_cli.stages import estimate_pose, rank_grasps, render_dataset

    t0 = time.perf_counter()
    ds = work_dir / "ds"
    render_dataset.run(ds, render_dataset.Params(num_images=1, min_objects=3, max_objects=3, image_width_px=320,
                                                 image_height_px=240, camera_height_m=(0.45, 0.55), workers=0,
                                                 preview_images=0), seed=1)
    poses = work_dir / "poses.json"
    estimate_pose.run(ds, None, poses, params_mod.resolve(estimate_pose.Params, None, []))
    for gripper in GRIPPERS:
        p = params_mod.resolve(rank_grasps.Params, None, [f"gripper={gripper}"])  # every family by default
        rank_grasps.run(ds, poses, work_dir / f"grasps_{gripper}.json", p)
    # the ascending crop (GraspScene.in_box), which the stage itself does not call
    PointGrid(np.zeros((1, 3))).crop(np.eye(4), -np.ones(3), np.ones(3))
    return time.perf_counter() - t0


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="binpick_warmup_") as tmp:
        print("compiling rank-grasps' kernels into numba's cache (about a minute, once)", flush=True)
        print(f"done in {compile_kernels(Path(tmp)):.0f} s", flush=True)


if __name__ == "__main__":
    sys.exit(main())
