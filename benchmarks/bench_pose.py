"""Benchmark of estimate-pose (issue 5): accuracy from ground-truth keypoints and masks on held-out
rendered scenes with sensor depth noise, per-instance times, the registration speed against Open3D's
FPFH + RANSAC (1 000 000 iterations, confidence 0.9999) on the same clouds, and real data (LM-O
image 3, the RealSense pipes bin). Writes benchmarks/results/pose.json.

Goals (issue 5): planar-keypoints normal error median <= 1 deg and translation median <= 2 mm
(paper 000: about 3 deg, 3.5 mm); pnp on cuboids ADD <= 10 % of the diameter for >= 95 % of the
instances with visible fraction >= 0.5; register success (<= 5 deg, <= 5 mm) >= 95 % on the same
instances; register >= 95 % success at <= 0.1x Open3D's time.

Errors are symmetry-aware: the best over the object's discrete symmetries (identity included).

Usage: .venv/bin/python benchmarks/bench_pose.py [--images N] [--skip-speed] [--skip-real]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from binpick_cli import params as params_mod  # noqa: E402
from binpick_cli.formats import object_model  # noqa: E402
from binpick_cli.geometry import pose_errors  # noqa: E402
from binpick_cli.geometry.mesh import diameter, sample_surface  # noqa: E402
from binpick_cli.stages import estimate_pose, render_dataset  # noqa: E402

WORK = HERE / "work" / "pose"
SHARED_REAL = HERE.parent.parent / "shared" / "data" / "real"


def render(name: str, objects: tuple[str, ...], images: int, seed: int, max_objects: int) -> Path:
    out = WORK / name
    if not (out / "coco.json").is_file():
        if out.exists():
            shutil.rmtree(out)
        p = render_dataset.Params(objects=objects, num_images=images, min_objects=6, max_objects=max_objects,
                                  image_width_px=640, image_height_px=480, preview_images=0, workers=0)
        render_dataset.run(out, p, seed=seed)
    return out


def solve(ds: Path, method: str, **sets) -> tuple[dict, float]:
    p = params_mod.resolve(estimate_pose.Params, None, [f"method={method}", "record_timings=true"]
                           + [f"{k}={v}" for k, v in sets.items()])
    t0 = time.perf_counter()
    doc = estimate_pose.run(ds, None, WORK / f"{ds.name}_{method}_{sets.get('register_init', '')}.json", p)
    return doc, time.perf_counter() - t0


def errors(doc: dict, ds: Path, min_visib: float) -> dict:
    """Per annotation with visib_fract >= min_visib: rotation (deg) and translation (m) errors against
    the nearest symmetry member, normal error (deg, the class's view normal), ADD against the best
    member (2000 surface samples) (m), and per-instance times; failures count as misses."""
    coco = json.loads((ds / "coco.json").read_text())
    anns = {a["id"]: a for a in coco["annotations"]}
    models = {}
    rows = []
    for im in doc["images"]:
        for inst in im["instances"]:
            a = anns[inst["ann_id"]]
            if a["visib_fract"] < min_visib:
                continue
            name = inst["object_name"]
            if name not in models:
                m = object_model.load(ds / "objects" / name)
                syms = pose_errors.symmetry_transforms(m.symmetries_discrete, m.symmetries_continuous)
                models[name] = (m, syms, diameter(m.vertices_m), sample_surface(m.vertices_m, m.faces, 2000)[0])
            model, syms, diam, points = models[name]
            row = {"ok": inst["ok"], "time_s": inst["time_s"], "diameter_m": diam, "failure": inst["failure"]}
            if inst["ok"]:
                T, T_gt = np.asarray(inst["T_cam_from_obj"]), np.asarray(a["T_cam_from_obj"])
                # one symmetry member for rotation and translation together: the one nearest in rotation
                per = [(pose_errors.rotation_error_deg(T, T_gt @ S), pose_errors.translation_error(T, T_gt @ S))
                       for S in syms]
                row["re_deg"], row["te_m"] = min(per)
                row["success_5deg_5mm"] = any(r <= 5.0 and t <= 0.005 for r, t in per)
                normal = model.classes[inst["class_index"]].view_normal_obj
                row["ne_deg"] = None if normal is None else pose_errors.normal_error_deg(T, T_gt, normal, syms)
                row["add_sym_m"] = min(pose_errors.add(T, T_gt @ S, points) for S in syms)
            rows.append(row)
    return rows


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["ok"]]
    n = len(rows)

    def med(key):
        vals = [r[key] for r in ok if r.get(key) is not None]
        return float(np.median(vals)) if vals else None

    fails: dict[str, int] = {}
    for r in rows:
        if not r["ok"]:
            fails[r["failure"]] = fails.get(r["failure"], 0) + 1
    return {
        "instances": n, "solved": len(ok),
        "re_median_deg": med("re_deg"), "te_median_m": med("te_m"), "normal_error_median_deg": med("ne_deg"),
        "add_median_m": med("add_sym_m"),
        "add_within_10pct_diameter": sum(r["add_sym_m"] <= 0.1 * r["diameter_m"] for r in ok) / max(n, 1),
        "success_5deg_5mm": sum(r["success_5deg_5mm"] for r in ok) / max(n, 1),
        "time_median_s": float(np.median([r["time_s"] for r in rows])) if rows else None,
        "failures": fails,
    }


def accuracy(images: int) -> dict:
    usb = render("usb_test", ("usb_pack",), images, seed=501, max_objects=16)
    cub = render("cuboid_test", ("soap", "tissue", "calcium_tablet"), images, seed=502, max_objects=12)
    out: dict = {"datasets": {"usb_pack": str(usb.relative_to(HERE.parent)),
                              "cuboids": str(cub.relative_to(HERE.parent)), "images_each": images}}
    runs = [("planar-keypoints", usb, {}), ("pca", usb, {}), ("pnp", cub, {}), ("register", cub, {}),
            ("register", cub, {"register_init": "pnp"}), ("pca", cub, {})]
    for method, ds, sets in runs:
        doc, wall = solve(ds, method, **sets)
        key = f"{method}{'+init_' + sets['register_init'] if sets else ''}/{'usb_pack' if ds is usb else 'cuboids'}"
        out[key] = {"visib_ge_0.5": summary(errors(doc, ds, 0.5)), "all": summary(errors(doc, ds, 0.0)),
                    "wall_s": wall}
        s = out[key]["visib_ge_0.5"]
        print(f"{key:34s} n {s['instances']:4d} solved {s['solved']:4d}  re {s['re_median_deg']:.3f} deg  "
              f"te {1000 * s['te_median_m']:.2f} mm  ADD<=10% {s['add_within_10pct_diameter']:.3f}  "
              f"5deg/5mm {s['success_5deg_5mm']:.3f}  {1000 * s['time_median_s']:.1f} ms/inst", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=12)
    ap.add_argument("--speed-scenes", type=int, default=12, help="frames rendered for the speed comparison")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per instance and method (best kept)")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    args = ap.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()}}
    result["accuracy"] = acc = accuracy(args.images)
    planar = acc["planar-keypoints/usb_pack"]["visib_ge_0.5"]
    pnp = acc["pnp/cuboids"]["visib_ge_0.5"]
    reg = acc["register/cuboids"]["visib_ge_0.5"]
    reg_init = acc["register+init_pnp/cuboids"]["visib_ge_0.5"]
    goals = {
        "planar_normal_median_over_1deg": planar["normal_error_median_deg"] / 1.0,
        "planar_translation_median_over_2mm": planar["te_median_m"] / 0.002,
        "pnp_add10_fraction_over_0.95": pnp["add_within_10pct_diameter"] / 0.95,
        "register_success_over_0.95": reg["success_5deg_5mm"] / 0.95,
        "register_init_pnp_success_over_0.95": reg_init["success_5deg_5mm"] / 0.95,
    }
    if not args.skip_speed:
        import pose_register

        result["register_speed"] = speed = pose_register.speed_benchmark(scenes=args.speed_scenes, repeats=args.repeats)
        goals["register_global_time_over_open3d"] = speed["time_ratio"]
        goals["register_global_speed_success_over_0.95"] = speed["ours"]["success_rate"] / 0.95
        goals["register_initialised_time_over_open3d"] = speed["time_ratio_initialised"]
        goals["register_initialised_speed_success_over_0.95"] = speed["ours_initialised"]["success_rate"] / 0.95
        goals["open3d_success"] = speed["baseline_o3d"]["success_rate"]
        for key in ("ours", "ours_initialised", "baseline_o3d"):
            d = speed[key]
            print(f"speed {key:17s} success {d['success_rate']:.3f}  median {1000 * d['median_time_s']:.0f} ms  "
                  f"mean {1000 * d['mean_time_s']:.0f} ms", flush=True)
    if not args.skip_real and SHARED_REAL.is_dir():
        import pose_register

        result["real"] = pose_register.real_data(SHARED_REAL)
        from binpick_cli.stages import evaluate_poses

        root = SHARED_REAL / "lmo-bop-scene2"
        bop = {}
        for csv in sorted((root / "results").glob("*.csv")):
            t0 = time.perf_counter()
            m = evaluate_poses.run(root, csv, WORK / f"{csv.stem}.json", evaluate_poses.PoseParams())
            bop[csv.name.split("_")[0]] = {"AR_MSSD": m["overall"]["AR_MSSD"], "AR_MSPD": m["overall"]["AR_MSPD"],
                                           "time_s": time.perf_counter() - t0}
            print(f"LM-O {csv.name.split('_')[0]:28s} AR_MSSD {m['overall']['AR_MSSD']:.4f} "
                  f"AR_MSPD {m['overall']['AR_MSPD']:.4f}", flush=True)
        result["lmo_bop19"] = bop
    result["goal_ratios"] = goals  # <= 1 is the goal for times / errors, >= 1 for fractions
    print(json.dumps(goals, indent=1))
    out = HERE / "results" / "pose.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
