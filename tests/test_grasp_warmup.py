"""The warm-up `make setup` runs: after it, ranking another frame compiles and loads no kernel."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

# In a fresh process (this one has compiled kernels of its own): the warm-up, then the stage on a
# different frame (more parts, another seed) with both grippers and every family, counting each
# cached kernel's cache loads and compilations and numba's compile events in that second part.
SCRIPT = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import numba
    from numba.core import event
    from binpick_cli import params as params_mod
    from binpick_cli.grasp import collision, instance, scene, surface, valley, warmup
    from binpick_cli.pose import observation
    from binpick_cli.stages import estimate_pose, rank_grasps, render_dataset

    tmp = Path(sys.argv[1])
    warmup.compile_kernels(tmp / "warm")
    ds = tmp / "ds"
    render_dataset.run(ds, render_dataset.Params(num_images=1, min_objects=6, max_objects=6, image_width_px=320,
                                                 image_height_px=240, camera_height_m=(0.45, 0.55), workers=0,
                                                 preview_images=0), seed=2)
    estimate_pose.run(ds, None, tmp / "poses.json", params_mod.resolve(estimate_pose.Params, None, []))
    kernels = {f"{m.__name__}.{k}": v for m in (collision, instance, scene, surface, valley, observation)
               for k, v in vars(m).items() if isinstance(v, numba.core.registry.CPUDispatcher)}

    def dispatched():
        return {k: sum(d.stats.cache_hits.values()) + sum(d.stats.cache_misses.values()) for k, d in kernels.items()}

    before = dispatched()
    with event.install_recorder("numba:compile") as rec:
        for gripper in warmup.GRIPPERS:
            p = params_mod.resolve(rank_grasps.Params, None, [f"gripper={gripper}"])
            rank_grasps.run(ds, tmp / "poses.json", tmp / f"grasps_{gripper}.json", p)
    after = dispatched()
    print(json.dumps({"kernels": len(kernels), "new": sorted(k for k in kernels if after[k] != before[k]),
                      "compiled": len(rec.buffer)}))
""")


def test_after_the_warm_up_the_stage_compiles_and_loads_nothing(tmp_path):
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["kernels"] >= 20  # the modules' cached kernels were found
    assert res["new"] == [] and res["compiled"] == 0, res
