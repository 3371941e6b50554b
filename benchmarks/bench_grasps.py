"""Benchmark of rank-grasps (issue 6): the quality of the top-ranked grasp on rendered bins with ground
truth, judged independently of our collision code by pybullet, and each candidate family's time
against one forward pass of the multi-task network at 320 px measured in the same run. Writes
benchmarks/results/grasps.json.

Data: 20 rendered 640x480 frames of exactly 20 usb_pack parts each (cached under
benchmarks/work/grasps/), poses by estimate-pose's default method (planar-keypoints on the
ground-truth masks and keypoints, with the sensor depth: realistic pose error).

Quality, per (gripper, family) run of rank-grasps alone (robotiq_2f85: instance, surface, valley;
suction_30mm: instance, surface), on the rank-1 grasp of every frame: a pybullet (DIRECT) world of
the frame at its ground truth, in the camera frame: every instance of the frame (visible or not)
as a static triangle mesh of its object at its true pose, the bin's five slabs and the floor
(world z = 0) as boxes; the gripper's primitives (grasp/gripper.py) at the executed opening placed
with T_cam_from_grasp, and the same primitives swept back along the approach to the pre-grasp
pose. A part collides when pybullet's closest-point query finds a penetration deeper than 1 mm
(the mesh margin is set to 0, so distances are exact). A frame succeeds when its top grasp is
collision-free (at the grasp and along the approach) and on a part whose ground-truth visible
fraction is >= 0.8 (the grasp's instance, for valley the majority label of its ridge, via its
annotation); a frame without a grasp fails. Colliding top grasps are judged again in the world of
the estimated poses: a collision that vanishes there is the pose error's (cause pose_error); one
that stays is out_of_view when the colliding finger or cup lies outside the image (no depth could
show the obstacle), else missed_by_check. Besides the top grasp, every feasible grasp of every
frame is judged the same way (how often the check's verdict holds; --judge-feasible N: the first N).

Speed, on the first 5 frames: rank_grasps.compute_frame per family alone (robotiq_2f85: instance,
surface with 500 candidates, valley; suction_30mm: instance, surface), inputs built once outside
the timing (reading the frame, decoding each instance mask and its bounding box:
rank_grasps.frame_inputs); median ms per frame (best of --repeats per frame; a frame that has taken 2 s is not
repeated; the scene build every family shares is also timed alone, and each family's time without
it reported beside; so is Algorithm 2 alone, rank_grasps.instance_scores: family instance's scores
and verdicts without the scene, grasp frames and checks, since the issue names collision checks
for family surface only), and one forward pass of the default multi-task network (scale n, the dataset's 2
classes / 4 keypoints, random weights, as infer runs a network on a CPU: models.net.for_inference,
BatchNorm folded and channels-last; torch.no_grad, batch 1, 3x320x320, torch's default
thread count; rank-grasps' compiled kernels use numba's, as many as there are cores), median of
--forward-repeats timed passes after warm-up, measured right before each family (and before the
scene and Algorithm 2 timings), so each ratio is against the forward of the same minutes (this
VM's speed drifts by tens of percent within a run); `forward_ms` pools them all. Beside it each
family's `paired_ratio_to_forward`: --repeats pairs per frame of one forward and one frame timed
back to back (each after an untimed call of its own), the median and 10th / 90th percentiles of
their ratios, which a slow phase of the machine moves less. The load average is recorded: under
load torch's threads stall, and the ratios are not this machine's (a warning says so).

Goals (issue 6): success (collision-free and visible fraction >= 0.8) in >= 95 % of frames for
families instance and surface; family instance <= 0.1x and family surface (500 candidates, with
collision checks) <= 0.5x the forward pass.

Usage: .venv/bin/python benchmarks/bench_grasps.py [--images N] [--speed-frames N] [--repeats N]
       [--forward-repeats N] [--judge-feasible N] [--skip-quality] [--skip-speed]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from binpick_cli import params as params_mod  # noqa: E402
from binpick_cli.formats import bin as bin_fmt  # noqa: E402
from binpick_cli.formats import dataset as dataset_fmt  # noqa: E402
from binpick_cli.formats import gripper as gripper_fmt  # noqa: E402
from binpick_cli.formats import object_model  # noqa: E402
from binpick_cli.formats import poses as poses_fmt  # noqa: E402
from binpick_cli.grasp.gripper import ParallelJaw, Primitive  # noqa: E402
from binpick_cli.stages import estimate_pose, rank_grasps, render_dataset  # noqa: E402

WORK = HERE / "work" / "grasps"


def _threading_layer() -> str:
    """The threading layer numba's parallel kernels ran on (after they ran)."""
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel kernel has run
        return "none"

SEED = 601
PARTS = 20
RUNS = (("robotiq_2f85", "instance"), ("robotiq_2f85", "surface"), ("robotiq_2f85", "valley"),
        ("suction_30mm", "instance"), ("suction_30mm", "surface"))
GOAL_RUNS = ("robotiq_2f85/instance", "robotiq_2f85/surface", "suction_30mm/instance", "suction_30mm/surface")
MIN_VISIB = 0.8
PENETRATION_TOL_M = 0.001
GOAL_SUCCESS = 0.95
GOAL_RATIO = {"instance": 0.1, "surface": 0.5}


# -- data -------------------------------------------------------------------------------------------------
def render(images: int, seed: int) -> Path:
    out = WORK / f"usb_pack_{images}x{PARTS}_seed{seed}"
    if not (out / "coco.json").is_file():
        if out.exists():
            shutil.rmtree(out)
        p = render_dataset.Params(objects=("usb_pack",), num_images=images, min_objects=PARTS, max_objects=PARTS,
                                  image_width_px=640, image_height_px=480, preview_images=0, workers=0)
        render_dataset.run(out, p, seed=seed)
    return out


def solve_poses(ds: Path) -> Path:
    out = WORK / f"{ds.name}_poses.json"
    estimate_pose.run(ds, None, out, params_mod.resolve(estimate_pose.Params, None, []))
    return out


def stage_params(gripper: str, family: str, *sets: str):
    return params_mod.resolve(rank_grasps.Params, None, [f"families=[{family}]", f"gripper={gripper}", *sets])


# -- the independent judge ----------------------------------------------------------------------------------
def _quat_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


class Judge:
    """A pybullet DIRECT world of one frame in the camera frame; gripper primitives tested against it."""

    def __init__(self, ds: Path, coco: dict):
        import pybullet

        self.pb = pybullet
        self.cid = pybullet.connect(pybullet.DIRECT)
        self.ds = ds
        self.bin = bin_fmt.from_coco(coco, ds / "coco.json")
        self.models: dict[str, object_model.ObjectModel] = {}
        self.bodies: list[tuple[int, dict]] = []  # (body id, what)

    def close(self) -> None:
        self.pb.disconnect(self.cid)

    def _static(self, shape: int, T: np.ndarray, margin_zero: bool = False) -> int:
        pb = self.pb
        b = pb.createMultiBody(0, shape, basePosition=T[:3, 3].tolist(), baseOrientation=_quat_xyzw(T[:3, :3]),
                               physicsClientId=self.cid)
        if margin_zero:
            # meshes carry a 1 mm collision margin by default, which reads as 1 mm of penetration
            pb.changeDynamics(b, -1, collisionMargin=0.0, physicsClientId=self.cid)
        return b

    def _box(self, half: np.ndarray, T: np.ndarray) -> int:
        s = self.pb.createCollisionShape(self.pb.GEOM_BOX, halfExtents=[float(v) for v in half], physicsClientId=self.cid)
        return self._static(s, T)

    def _primitive(self, prim: Primitive, T_cam_from_grasp: np.ndarray) -> int:
        lo, hi = np.asarray(prim.lo, float), np.asarray(prim.hi, float)
        T = T_cam_from_grasp.copy()
        if prim.radius_m is None:
            centre = 0.5 * (lo + hi)
            T[:3, 3] = T_cam_from_grasp[:3, :3] @ centre + T_cam_from_grasp[:3, 3]
            return self._box(0.5 * (hi - lo), T)
        centre = np.array([0.0, 0.0, 0.5 * (lo[2] + hi[2])])
        T[:3, 3] = T_cam_from_grasp[:3, :3] @ centre + T_cam_from_grasp[:3, 3]
        s = self.pb.createCollisionShape(self.pb.GEOM_CYLINDER, radius=float(prim.radius_m), height=float(hi[2] - lo[2]),
                                         physicsClientId=self.cid)
        return self._static(s, T)

    def load(self, frame: dataset_fmt.Frame, T_cam_from_obj: np.ndarray | None = None) -> None:
        """The frame's world: every npz row at its true pose (or at `T_cam_from_obj` (N,4,4) where
        given and finite), the bin slabs and the floor."""
        pb = self.pb
        pb.resetSimulation(physicsClientId=self.cid)
        self.bodies = []
        poses = np.asarray(frame.T_cam_from_obj, np.float64)
        for row, name in enumerate(frame.object_names):
            name = str(name)
            if name not in self.models:
                self.models[name] = object_model.load(dataset_fmt.object_folder(self.ds, name) or name)
            m = self.models[name]
            s = pb.createCollisionShape(pb.GEOM_MESH, vertices=m.vertices_m.tolist(), indices=m.faces.reshape(-1).tolist(),
                                        flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=self.cid)
            T = poses[row]
            if T_cam_from_obj is not None and np.all(np.isfinite(T_cam_from_obj[row])):
                T = T_cam_from_obj[row]
            self.bodies.append((self._static(s, T, margin_zero=True),
                                {"kind": "instance", "row": row, "ann_id": int(frame.ann_ids[row])}))
        T_cam_from_world = np.linalg.inv(np.asarray(frame.T_world_from_cam, np.float64))
        if self.bin is not None:
            if self.bin.frame != "world":
                raise SystemExit(f"the dataset's bin is in frame {self.bin.frame}, expected world")
            for name, T_world_from_box, half in bin_fmt.boxes(self.bin):
                self.bodies.append((self._box(half, T_cam_from_world @ T_world_from_box), {"kind": "bin", "name": name}))
        T_floor = np.eye(4)
        T_floor[2, 3] = -0.05
        self.bodies.append((self._box(np.array([5.0, 5.0, 0.05]), T_cam_from_world @ T_floor), {"kind": "floor"}))

    def hits(self, prims: list[Primitive], T_cam_from_grasp: np.ndarray) -> list[dict]:
        """Every (part, body) pair that penetrates deeper than PENETRATION_TOL_M, with the depth (m)."""
        pb = self.pb
        out = []
        for prim in prims:
            g = self._primitive(prim, T_cam_from_grasp)
            for b, what in self.bodies:
                pts = pb.getClosestPoints(g, b, distance=0.0, physicsClientId=self.cid)
                d = min((q[8] for q in pts), default=None)
                if d is not None and d < -PENETRATION_TOL_M:
                    out.append({"part": prim.name, "depth_m": float(-d), **what})
            pb.removeBody(g, physicsClientId=self.cid)
        return out


def judge_grasp(judge: Judge, gripper, g: dict, pre_m: float) -> dict:
    T = np.asarray(g["T_cam_from_grasp"], np.float64)
    T_pre = np.asarray(g["T_cam_from_pregrasp"], np.float64)
    # the pre-grasp pose is the grasp moved back by pre_m along its approach (z): the swept primitives
    # in the grasp frame cover exactly the path from T_pre to T
    np.testing.assert_allclose(T_pre[:3, 3], T[:3, 3] - pre_m * T[:3, 2], atol=1e-6)
    opening = g["extra"].get("opening_m") if isinstance(gripper, ParallelJaw) else None
    prims = list(gripper.primitives(opening))
    at = judge.hits(prims, T)
    swept = judge.hits([pr.swept(pre_m) for pr in prims], T)
    return {"at_grasp": at, "approach": swept}


# -- quality --------------------------------------------------------------------------------------------
def _target_row(frame: dataset_fmt.Frame, ann_id: int | None) -> int | None:
    if ann_id is None:
        return None
    rows = np.flatnonzero(frame.ann_ids == ann_id)
    return int(rows[0]) if len(rows) else None


def _describe(h: dict, target_row: int | None) -> str:
    if h["kind"] == "instance":
        return "target" if h["row"] == target_row else "other_instance"
    return h["kind"]


def out_of_view(gripper, g: dict, K: np.ndarray, width: int, height: int) -> list[str]:
    """The gripper parts at the grasp (fingers, cup: what reaches down to the parts) with a corner
    that projects outside the image: the depth the check sees says nothing about what lies there."""
    T = np.asarray(g["T_cam_from_grasp"], np.float64)
    opening = g["extra"].get("opening_m") if isinstance(gripper, ParallelJaw) else None
    out = []
    for prim in gripper.primitives(opening):
        if prim.name not in ("finger_1", "finger_2", "cup"):
            continue
        c = prim.corners() @ T[:3, :3].T + T[:3, 3]
        uv = c @ np.asarray(K, np.float64).T
        uv = uv[:, :2] / uv[:, 2:3]
        if np.any((c[:, 2] <= 0) | (uv[:, 0] < 0) | (uv[:, 0] > width) | (uv[:, 1] < 0) | (uv[:, 1] > height)):
            out.append(prim.name)
    return out


def quality(ds: Path, poses_path: Path, judge_feasible: int) -> dict:
    coco = json.loads((ds / "coco.json").read_text())
    anns = {a["id"]: a for a in coco["annotations"]}
    images = {im["id"]: im for im in coco["images"]}
    poses = poses_fmt.load(poses_path)
    est_by_image = {}
    for pim in poses["images"]:
        est_by_image[pim["image_id"]] = [(inst.get("ann_id"), inst["T_cam_from_obj"] if inst["ok"] else None)
                                         for inst in pim["instances"]]
    frames = {i: dataset_fmt.load_frame(ds / images[i]["frame_file"]) for i in images}
    size = {i: (int(im["width"]), int(im["height"])) for i, im in images.items()}
    judge = Judge(ds, coco)
    out: dict = {}
    for gname, family in RUNS:
        key = f"{gname}/{family}"
        p = stage_params(gname, family)
        pre_m = rank_grasps.group(p, "check_").pre_grasp_distance_m
        gripper = gripper_fmt.load(gname)
        t0 = time.perf_counter()
        doc = rank_grasps.run(ds, poses_path, WORK / f"{ds.name}_{gname}_{family}.json", p)
        wall = time.perf_counter() - t0
        reasons: dict[str, int] = {}
        collision_parts: dict[str, int] = {}
        candidates = rejected = 0
        per_frame = []
        feasible: dict = {"judged": 0, "collision_free": 0, "visib_ge_0.8": 0, "colliding_by_part_and_body": {},
                          "colliding_part_out_of_view": 0, "colliding": []}
        for im in doc["images"]:
            candidates += sum(c["candidates"] for c in im["counts"].values())
            rejected += len(im["rejected"])
            for r in im["rejected"]:
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
                if r["reason"] == "collision":
                    d = r["detail"]
                    k = f"{d.get('part')}/{str(d.get('with', '')).split(' ')[0]}/{d.get('phase')}"
                    collision_parts[k] = collision_parts.get(k, 0) + 1
            frame = frames[im["image_id"]]
            rec: dict = {"image_id": im["image_id"], "grasp": bool(im["grasps"])}
            if im["grasps"]:
                g = im["grasps"][0]
                inst = g["instance"]
                ann_id = inst.get("ann_id") if inst else None
                visib = float(anns[ann_id]["visib_fract"]) if ann_id in anns else None
                row = _target_row(frame, ann_id)
                judge.load(frame)
                verdict = judge_grasp(judge, gripper, g, pre_m)
                rec.update(score=g["score"], ann_id=ann_id, visib_fract=visib, width_m=g["width_m"],
                           opening_m=g["extra"].get("opening_m"),
                           free_at_grasp=not verdict["at_grasp"], free_approach=not verdict["approach"])
                rec["free"] = rec["free_at_grasp"] and rec["free_approach"]
                rec["visible"] = visib is not None and visib >= MIN_VISIB
                rec["success"] = rec["free"] and rec["visible"]
                hits = verdict["approach"]  # a superset of the grasp's (the swept parts contain them)
                at = {(h["part"], h["kind"], h.get("row"), h.get("name")) for h in verdict["at_grasp"]}
                rec["hits"] = [{"part": h["part"], "with": _describe(h, row), "depth_mm": round(1000 * h["depth_m"], 2),
                                "at_grasp": (h["part"], h["kind"], h.get("row"), h.get("name")) in at} for h in hits]
                if hits:
                    # the same grasp in the world of the estimated poses (ground truth where none): a
                    # collision that vanishes there is the pose error's
                    est = np.full((len(frame.object_names), 4, 4), np.nan)
                    for a_id, T in est_by_image.get(im["image_id"], []):
                        r = _target_row(frame, a_id)
                        if r is not None and T is not None:
                            est[r] = np.asarray(T, np.float64)
                    judge.load(frame, est)
                    v2 = judge_grasp(judge, gripper, g, pre_m)
                    rec["hits_with_estimated_poses"] = [{"part": h["part"], "with": _describe(h, row),
                                                         "depth_mm": round(1000 * h["depth_m"], 2)} for h in v2["approach"]]
                    rec["parts_out_of_view"] = out_of_view(gripper, g, frame.K, *size[im["image_id"]])
                    colliding = {h["part"] for h in hits}
                    if not v2["approach"]:
                        rec["cause"] = "pose_error"
                    elif colliding & set(rec["parts_out_of_view"]):
                        rec["cause"] = "out_of_view"
                    else:
                        rec["cause"] = "missed_by_check"
            else:
                rec.update(free_at_grasp=False, free_approach=False, free=False, visible=False, success=False)
            per_frame.append(rec)
            # every feasible grasp of the frame (or the first judge_feasible): how often the verdict holds
            if im["grasps"]:
                judge.load(frame)
            for g in (im["grasps"] if judge_feasible <= 0 else im["grasps"][:judge_feasible]):
                inst = g["instance"]
                ann_id = inst.get("ann_id") if inst else None
                v = judge_grasp(judge, gripper, g, pre_m)
                feasible["judged"] += 1
                feasible["collision_free"] += not v["approach"]
                feasible["visib_ge_0.8"] += ann_id in anns and anns[ann_id]["visib_fract"] >= MIN_VISIB
                for k in sorted({f"{h['part']}/{_describe(h, _target_row(frame, ann_id))}" for h in v["approach"]}):
                    feasible["colliding_by_part_and_body"][k] = feasible["colliding_by_part_and_body"].get(k, 0) + 1
                if v["approach"]:
                    oov = set(out_of_view(gripper, g, frame.K, *size[im["image_id"]]))
                    feasible["colliding_part_out_of_view"] += bool(oov & {h["part"] for h in v["approach"]})
                    feasible["colliding"].append({"image_id": im["image_id"], "rank": g["rank"], "family": g["family"],
                                                  "width_m": g["width_m"], "opening_m": g["extra"].get("opening_m"),
                                                  "parts_out_of_view": sorted(oov),
                                                  "hits": [{"part": h["part"],
                                                            "with": _describe(h, _target_row(frame, ann_id)),
                                                            "depth_mm": round(1000 * h["depth_m"], 2)}
                                                           for h in v["approach"]]})
        n = len(per_frame)
        with_grasp = [r for r in per_frame if r["grasp"]]
        colliding = [r for r in with_grasp if not r["free"]]
        causes: dict[str, int] = {}
        for r in colliding:
            causes[r["cause"]] = causes.get(r["cause"], 0) + 1
        hit_with: dict[str, int] = {}
        for r in colliding:
            for k in sorted({f"{h['part']}/{h['with']}" for h in r["hits"]}):
                hit_with[k] = hit_with.get(k, 0) + 1
        out[key] = {
            "frames": n, "frames_with_grasp": len(with_grasp),
            "collision_free_at_grasp": sum(r["free_at_grasp"] for r in with_grasp),
            "collision_free_approach": sum(r["free_approach"] for r in with_grasp),
            "collision_free": sum(r["free"] for r in with_grasp),
            "visib_ge_0.8": sum(r["visible"] for r in with_grasp),
            "success": sum(r["success"] for r in per_frame),
            "success_rate": sum(r["success"] for r in per_frame) / max(n, 1),
            "colliding_top_grasps_by_part_and_body": hit_with,
            "colliding_top_grasps_cause": causes,
            "feasible_grasps": feasible,
            "candidates": candidates, "rejected": rejected, "rejection_reasons": dict(sorted(reasons.items())),
            "collision_rejections_by_part_with_phase": dict(sorted(collision_parts.items(), key=lambda kv: -kv[1])),
            "wall_s": wall, "per_frame": per_frame,
        }
        q = out[key]
        print(f"{key:22s} frames {n:3d} grasp {q['frames_with_grasp']:3d}  free@grasp {q['collision_free_at_grasp']:3d} "
              f"free approach {q['collision_free_approach']:3d}  free {q['collision_free']:3d}  visib>=0.8 "
              f"{q['visib_ge_0.8']:3d}  success {q['success_rate']:.3f}  | feasible judged {feasible['judged']} free "
              f"{feasible['collision_free']}  ({wall:.0f} s)", flush=True)
    judge.close()
    return out


# -- speed --------------------------------------------------------------------------------------------------
def forward_net(nc: int, k: int):
    """The default multi-task network (random weights, seed 0) the speed goals compare with, as
    infer runs it on a CPU (models.net.for_inference: BatchNorm folded, channels-last)."""
    import torch

    from binpick_cli.models.config import NetConfig
    from binpick_cli.models.net import MultiTaskNet, for_inference

    torch.manual_seed(0)
    return for_inference(MultiTaskNet(NetConfig(num_classes=nc, num_keypoints=k)), "cpu")


def forward_samples(net, repeats: int, warmup: int = 5) -> list[float]:
    """ms per forward pass of `net` (forward_net) at 320 px, batch 1 (after warm-up)."""
    import torch

    from binpick_cli.models.net import memory_format_for

    x = torch.rand(1, 3, 320, 320).contiguous(memory_format=memory_format_for("cpu"))
    ts = []
    with torch.no_grad():
        for _ in range(warmup):
            net(x)
        for _ in range(repeats):
            t0 = time.perf_counter()
            net(x)
            ts.append(1e3 * (time.perf_counter() - t0))
    return ts


def _best_ms(run, repeats: int, warm: bool = False) -> float:
    """The best of max(repeats, 1) timed calls of run(), ms (after one untimed call when warm)."""
    if warm:
        run()
    best = float("inf")
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        run()
        best = min(best, 1e3 * (time.perf_counter() - t0))
    return best


def speed(ds: Path, poses_path: Path, n_frames: int, repeats: int, fwd_repeats: int) -> dict:
    import torch

    coco_path = ds / "coco.json"
    coco = dataset_fmt.validate_coco(json.loads(coco_path.read_text()), coco_path)
    nc = len(coco["categories"])
    k = len(coco["categories"][0].get("keypoints", []))
    p0 = params_mod.resolve(rank_grasps.Params, None, [])
    poses = poses_fmt.load(poses_path)
    frames = list(rank_grasps.frame_inputs(coco, ds, coco_path, poses, poses_path, None, None, p0,
                                      bin_fmt.from_coco(coco, coco_path), f"{coco_path}: bin", None))[:n_frames]
    load_before = os.getloadavg()
    net = forward_net(nc, k)
    fwd_all: list[float] = []

    def forward_now() -> float:
        """The forward's median ms now (pooled into fwd_all)."""
        ts = forward_samples(net, fwd_repeats)
        fwd_all.extend(ts)
        return statistics.median(ts)

    fwd_first = forward_now()
    print(f"forward 320 (first): median {fwd_first:.1f} ms", flush=True)
    fams: dict = {}
    # the scene every family checks against (labels, de-projection, crop, voxels, bin points): built
    # once per frame whichever families run; reported so a family's own cost can be read apart
    scene_ms = [_best_ms(lambda: rank_grasps.frame_scene(fr, p0), repeats) for fr in frames]
    print(f"scene build     median {statistics.median(scene_ms):8.1f} ms/frame", flush=True)
    # Algorithm 2 alone (family 1's scores and verdicts, paper 000 §2.3), before the grasp frames
    # and collision checks that rank-grasps adds to it (issue 6 names checks for family 3 only)
    ip = rank_grasps.group(p0, "instance_")
    scoring_ms = [_best_ms(lambda: rank_grasps.instance_scores(fr, ip), repeats, warm=True) for fr in frames]
    print(f"instance scores median {statistics.median(scoring_ms):8.1f} ms/frame (Algorithm 2 alone)", flush=True)
    for gname, family in RUNS:
        sets = ["surface_num_samples=500"] if family == "surface" else []
        p = stage_params(gname, family, *sets)
        gripper = gripper_fmt.load(gname)
        rank_grasps.compute_frame(frames[0], gripper, p)  # warm-up
        fwd_here = forward_now()
        per_frame, cands, kept, paired = [], [], [], []
        for fr in frames:
            best, spent = float("inf"), 0.0
            for r in range(repeats):
                if r and spent > 2000.0:  # slow frames: fewer repeats (their noise is relatively small)
                    break
                t0 = time.perf_counter()
                im, ranked = rank_grasps.compute_frame(fr, gripper, p)
                dt = 1e3 * (time.perf_counter() - t0)
                best, spent = min(best, dt), spent + dt
            per_frame.append(best)
            cands.append(im["counts"][family]["candidates"])
            kept.append(len(ranked))
            # pairs: a forward and the frame back to back (each after one untimed call of its own),
            # so the two share the machine's speed of that moment
            for _ in range(max(repeats, 1)):
                f_ms = forward_samples(net, 1, warmup=1)[0]
                rank_grasps.compute_frame(fr, gripper, p)
                t0 = time.perf_counter()
                rank_grasps.compute_frame(fr, gripper, p)
                paired.append(1e3 * (time.perf_counter() - t0) / f_ms)
        fams[f"{gname}/{family}"] = {"median_ms": statistics.median(per_frame), "per_frame_ms": per_frame,
                                     "candidates": statistics.median(cands), "candidates_per_frame": cands,
                                     "feasible_per_frame": kept, "forward_ms": fwd_here,
                                     "paired_ratio_to_forward": {
                                         "median": statistics.median(paired), "p10": float(np.percentile(paired, 10)),
                                         "p90": float(np.percentile(paired, 90)), "pairs": len(paired)}}
        print(f"{gname}/{family:9s} median {statistics.median(per_frame):8.1f} ms/frame  candidates "
              f"{statistics.median(cands):.0f}  (forward just before: {fwd_here:.1f} ms; paired ratio "
              f"{statistics.median(paired):.2f})", flush=True)
    load_after = os.getloadavg()
    fwd = statistics.median(fwd_all)
    for d in fams.values():
        d["ratio_to_forward"] = d["median_ms"] / d["forward_ms"]
        d["median_ms_without_scene"] = d["median_ms"] - statistics.median(scene_ms)
        d["ratio_to_forward_without_scene"] = d["median_ms_without_scene"] / d["forward_ms"]
    # torch's worker threads stall whenever another process holds a core: under load the forward
    # (and with it every ratio) is not this machine's figure
    warnings = []
    cores = os.cpu_count() or 1
    if max(load_before[0], load_after[0]) > 0.75 * cores:
        warnings.append(f"load average {load_before[0]:.1f} / {load_after[0]:.1f} (before / after) on {cores} cores: "
                        f"other processes competed for the CPU; rerun on an idle machine")
    here = [fwd_first] + [d["forward_ms"] for d in fams.values()]
    if max(here) > 1.5 * min(here):
        warnings.append(f"forward {min(here):.1f} to {max(here):.1f} ms across the run: the machine's speed changed "
                        f"during it (each family's ratio is against the forward timed just before it)")
    for w in warnings:
        print(f"WARNING: {w}", flush=True)
    return {"forward_ms": fwd, "forward_ms_first": fwd_first,
            "forward_ms_per_family": {key: d["forward_ms"] for key, d in fams.items()},
            "forward_ms_min": min(fwd_all), "forward_input": [1, 3, 320, 320],
            "load_average_1min_before_after": [load_before[0], load_after[0]], "warnings": warnings,
            "forward_net": {"scale": "n", "num_classes": nc, "num_keypoints": k, "weights": "random"},
            "torch_threads": torch.get_num_threads(), "numba_threads": numba.get_num_threads(),
            "numba_threading_layer": _threading_layer(), "frames": len(frames), "repeats_per_frame": repeats,
            "scene_build_ms": statistics.median(scene_ms),
            "instance_scoring": {"median_ms": statistics.median(scoring_ms), "per_frame_ms": scoring_ms,
                                 "ratio_to_forward": statistics.median(scoring_ms) / fwd_first,
                                 "what": "Algorithm 2 alone: every instance's eq. 2-4 scores and verdict, without "
                                         "the scene, the grasp frames and the collision checks"},
            "families": fams}


# -- main ---------------------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=20, help="rendered frames (20 usb_pack parts each)")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--speed-frames", type=int, default=5, help="frames timed (0: all)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per frame and family (best kept; fewer once a frame has taken 2 s)")
    ap.add_argument("--forward-repeats", type=int, default=30, help="timed forward passes each time the forward is measured (first, and before each family)")
    ap.add_argument("--judge-feasible", type=int, default=0,
                    help="feasible grasps per frame judged besides the top one (0: all)")
    ap.add_argument("--skip-quality", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    if args.forward_repeats < 10:
        ap.error("--forward-repeats: expected >= 10 (timed passes each time the forward is measured)")
    WORK.mkdir(parents=True, exist_ok=True)
    import torch

    result: dict = {"benchmark": "grasps",
                    "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                                "python": platform.python_version(), "torch": torch.__version__,
                                "torch_threads": torch.get_num_threads(), "numba_threads": numba.get_num_threads()}}
    ds = render(args.images, args.seed)
    t0 = time.perf_counter()
    poses_path = solve_poses(ds)
    poses = json.loads(poses_path.read_text())
    n_inst = sum(len(im["instances"]) for im in poses["images"])
    n_ok = sum(inst["ok"] for im in poses["images"] for inst in im["instances"])
    result["dataset"] = {"path": str(ds.relative_to(HERE.parent)), "images": args.images, "parts_per_image": PARTS,
                         "object": "usb_pack", "size_px": [640, 480], "seed": args.seed,
                         "poses": {"method": "planar-keypoints (estimate-pose defaults, ground-truth masks and keypoints, "
                                             "sensor depth)", "instances": n_inst, "solved": n_ok,
                                   "wall_s": time.perf_counter() - t0}}
    print(f"dataset {ds.name}: {args.images} frames, poses {n_ok}/{n_inst} solved", flush=True)
    goals: dict = {}
    if not args.skip_quality:
        result["quality"] = q = quality(ds, poses_path, args.judge_feasible)
        for key in GOAL_RUNS:
            v = q[key]["success_rate"]
            goals[f"success_{key}"] = {"value": v, "goal": f">= {GOAL_SUCCESS}", "met": v >= GOAL_SUCCESS}
    if not args.skip_speed:
        n = args.speed_frames if args.speed_frames > 0 else args.images
        result["speed"] = s = speed(ds, poses_path, n, args.repeats, args.forward_repeats)
        for key, d in s["families"].items():
            fam = key.split("/")[1]
            if fam in GOAL_RATIO:
                goals[f"time_{key}_over_forward"] = {"value": d["ratio_to_forward"], "goal": f"<= {GOAL_RATIO[fam]}",
                                                     "met": d["ratio_to_forward"] <= GOAL_RATIO[fam],
                                                     "paired_median": d["paired_ratio_to_forward"]["median"]}
    result["goals"] = goals
    print()
    if "quality" in result:
        print(f"{'run':22s} {'grasp':>5s} {'free':>5s} {'vis.8':>5s} {'succ':>6s} {'feasible free':>14s}   rejections")
        for key, d in result["quality"].items():
            top = ", ".join(f"{k} {v}" for k, v in sorted(d["rejection_reasons"].items(), key=lambda kv: -kv[1])[:4])
            fz = d["feasible_grasps"]
            print(f"{key:22s} {d['frames_with_grasp']:5d} {d['collision_free']:5d} {d['visib_ge_0.8']:5d} "
                  f"{d['success_rate']:6.3f} {fz['collision_free']:6d}/{fz['judged']:<6d}   {top}")
    if "speed" in result:
        s = result["speed"]
        print(f"\nforward 320: {s['forward_ms']:.1f} ms pooled   ({s['frames']} frames, {s['torch_threads']} torch threads, "
              f"rank-grasps on {s['numba_threads']} numba threads ({s['numba_threading_layer']})); "
              f"scene build {s['scene_build_ms']:.1f} ms (in every family's time)")
        for key, d in s["families"].items():
            print(f"{key:22s} {d['median_ms']:8.1f} ms  {d['ratio_to_forward']:6.2f}x the forward of {d['forward_ms']:.1f} ms "
                  f"({d['ratio_to_forward_without_scene']:5.2f}x without the scene)  {d['candidates']:.0f} candidates; "
                  f"paired {d['paired_ratio_to_forward']['median']:.2f}x [{d['paired_ratio_to_forward']['p10']:.2f}, "
                  f"{d['paired_ratio_to_forward']['p90']:.2f}]")
        sc = s["instance_scoring"]
        print(f"{'instance scores alone':22s} {sc['median_ms']:8.1f} ms  {sc['ratio_to_forward']:6.2f}x the forward of "
              f"{s['forward_ms_first']:.1f} ms "
              f"(Algorithm 2: eqs. 2-4 and the thresholds, no scene or checks)")
    print()
    for k, g in goals.items():
        print(f"{k:45s} {g['value']:.3f} (goal {g['goal']}) {'met' if g['met'] else 'NOT met'}")
    out = HERE / "results" / "grasps.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
