"""rank-grasps: ranked, collision-checked grasps for every frame of a dataset, from the poses of
estimate-pose and the instances (ground truth or predictions) they were solved from.

Three candidate families, each selectable (`families`), all scored into one ranking:
- `instance` (paper 000 §2.3, eqs. 2-4, Algorithm 2; grasp/instance.py): one top-down grasp per
  instance whose mask and keypoints pass the scores S_mask, S_kpt and S; score S;
- `valley` (paper 003 §IV, eqs. 1-7, 12-13; grasp/valley.py): ridges narrower than the jaws in
  the depth map, no detector needed, the grasp frame from the PCA of each ridge's points;
- `surface` (paper 002 §3.3, eqs. 14-17; grasp/surface.py, grasp/quality.py): grasps sampled on
  the instances' visible surface along the depth normals, antipodal contacts on the model at its
  pose (parallel jaw) or a seal-fitting patch (suction).
`valley` and `surface` candidates score S(g) = α1·Q_wrench + α2·Q_align + α3·Q_clear (eq. 16).

Every candidate is checked for collision of the gripper at the grasp and along the approach from
the pre-grasp pose against the scene points and the bin walls (grasp/collision.py); the rejected
ones keep their reason. The feasible ones are ordered by `strategy`: score, highest (grasp point
highest against gravity), least_occluded (the instance's visible share of its expected silhouette
first) or nearest (to `reference_point_cam_m`). With a hand-eye calibration every grasp gets
T_base_from_grasp, the pre-grasp and the controller's values (geometry/chain.py).

Parameters are flat: the stage's own, then each component's with its prefix (`check_`,
`instance_`, `valley_`, `surface_`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import bin as bin_fmt
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import grasps as grasps_fmt
from binpick_cli.formats import gripper as gripper_fmt
from binpick_cli.formats import handeye as handeye_fmt
from binpick_cli.formats import object_model
from binpick_cli.formats import poses as poses_fmt
from binpick_cli.formats import predictions as predictions_fmt
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import mask_of
from binpick_cli.geometry import chain, transforms
from binpick_cli.grasp import collision, instance, quality, surface, valley
from binpick_cli.grasp import scene as scene_mod
from binpick_cli.grasp.candidate import FAMILIES, Candidate
from binpick_cli.grasp.gripper import ParallelJaw, Suction
from binpick_cli.pose import observation
from binpick_cli.pose.observation import View, instance_points

STAGE = "rank-grasps"
STRATEGIES = ("score", "highest", "least_occluded", "nearest")
MIN_FRICTION = 0.05
_EYE4_LIST = np.eye(4).tolist()
MIN_DEPTH_M = 0.01  # a posed model closer to the camera than this is an implausible pose
GROUPS: dict[str, type] = {"check_": collision.CheckParams, "instance_": instance.InstanceParams,
                           "valley_": valley.ValleyParams, "surface_": surface.SurfaceParams}


@dataclasses.dataclass(frozen=True)
class _StageParams:
    families: tuple[str, ...] = FAMILIES
    gripper: str = "robotiq_2f85"  # a built-in name (data/grippers) or a binpick.gripper YAML path
    strategy: str = "score"
    reference_point_cam_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # strategy nearest
    depth: str = "sensor"  # sensor: the frame's depth_m; clean: its exact rendered depth_clean_m
    voxel_size_m: float = 0.004  # scene points for collision checks
    bin_point_spacing_m: float = 0.004  # bin walls sampled this densely (below the safety margin)
    roi_margin_m: float = 0.05  # depth points farther than this outside the bin are dropped
    alpha_wrench: float = 0.4  # eq. 16 weights
    alpha_align: float = 0.3
    alpha_clear: float = 0.3
    align_w_normal: float = 0.5  # Q_align: agreement with the surface normal vs a vertical approach
    friction_mu: float = 0.0  # 0: each object model's friction coefficient
    torsion_gamma: float = 0.1  # soft-finger torsional friction (relative to the contact force, per metre of torque scale)
    cone_edges: int = 8
    max_rejected: int = -1  # rejected candidates kept per image in grasps.json (-1: all)

    def _checks(self) -> None:
        if not self.families or any(f not in FAMILIES for f in self.families) or len(set(self.families)) != len(self.families):
            raise ValueError(f"families: expected a non-empty list of distinct {', '.join(FAMILIES)}, got {list(self.families)}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy: expected one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        if self.depth not in ("sensor", "clean"):
            raise ValueError(f"depth: expected sensor or clean, got {self.depth!r}")
        for name in ("voxel_size_m", "bin_point_spacing_m", "roi_margin_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected a positive length in metres")
        for name in ("alpha_wrench", "alpha_align", "alpha_clear", "friction_mu"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a non-negative number")
        if self.alpha_wrench + self.alpha_align + self.alpha_clear <= 0:
            raise ValueError("alpha_wrench, alpha_align, alpha_clear: expected at least one positive weight")
        if not self.torsion_gamma > 0:
            raise ValueError("torsion_gamma: expected a positive number (without torsional friction two contacts "
                             "resist no torque about their line, so every Q_wrench would be 0)")
        if not 0 <= self.align_w_normal <= 1:
            raise ValueError("align_w_normal: expected a number in [0, 1]")
        if self.cone_edges < 3:
            raise ValueError("cone_edges: expected an integer >= 3")


def group(p: Any, prefix: str) -> Any:
    """The component Params of group `prefix` (e.g. "check_") out of the flat stage Params."""
    return params_mod.group(p, prefix, GROUPS)


Params = params_mod.flatten("Params", __name__, _StageParams, GROUPS,
                            "rank-grasps parameters: the stage's, then each component's with its prefix (see GROUPS).")


@dataclasses.dataclass(eq=False)
class InstanceInput:
    """One instance of poses.json with what it was solved from. mask (H,W) bool; keypoints_px
    (K,2) OpenCV px, conf (K,) in [0, 1], visible (K,) bool; T_cam_from_obj None when the pose
    failed (`failure` then says why)."""

    pose_index: int
    record: dict
    model: object_model.ObjectModel
    class_index: int
    mask: np.ndarray
    keypoints_px: np.ndarray
    conf: np.ndarray
    visible: np.ndarray
    T_cam_from_obj: np.ndarray | None
    failure: str | None = None
    mask_box: tuple[int, int, int, int] = dataclasses.field(init=False)  # (r0, r1, c0, c1) of `mask`

    def __post_init__(self) -> None:
        # with the mask's decoding, once: every later step then works on the box alone
        self.mask_box = observation.mask_box(self.mask)


@dataclasses.dataclass(eq=False)
class FrameInput:
    image: dict
    view: View
    instances: list[InstanceInput]
    vertical_cam: np.ndarray
    wall_points_cam: np.ndarray | None = None
    T_base_from_cam: np.ndarray | None = None
    roi: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (T_cam_from_box, lo, hi): depth kept inside
    bin_inner: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the bin's inside, same form


# -- scoring ------------------------------------------------------------------------------------------
class _Scorer:
    """Eq. 16 for one frame and gripper: Q_wrench against the ideal grasp of the same contact
    model, Q_align, Q_clear."""

    def __init__(self, gripper, p: Any):
        self.gripper, self.p = gripper, p
        self.clearance_ref_m = group(p, "check_").clearance_ref_m  # once: align_clear runs per candidate

    def mu(self, model: object_model.ObjectModel | None) -> float:
        if self.p.friction_mu > 0:
            return self.p.friction_mu
        # a frictionless model would make every grasp infeasible and the reference grasp degenerate
        return max(float(model.friction), MIN_FRICTION) if model is not None else 0.5

    def total(self, q: dict[str, float]) -> float:
        p = self.p
        # the weights are normalised (Params requires one of them positive)
        den = p.alpha_wrench + p.alpha_align + p.alpha_clear
        return (p.alpha_wrench * q["Q_wrench"] + p.alpha_align * q["Q_align"] + p.alpha_clear * q["Q_clear"]) / den

    def antipodal(self, contacts: np.ndarray, normals_into: np.ndarray, centre: np.ndarray, scale_m: float,
                  mu: float) -> np.ndarray:
        """Q_wrench (k,) of k two-finger grasps (contacts, normals_into (k,2,3)) on one part."""
        p = self.p
        G = quality.wrench_matrices(contacts, normals_into, centre, mu, p.torsion_gamma, p.cone_edges, scale_m)
        return np.atleast_1d(quality.q_wrench(G, quality.reference_antipodal(mu, p.torsion_gamma, p.cone_edges)))

    def suction(self, contacts: np.ndarray, normals_into: np.ndarray, centre: np.ndarray, scale_m: float,
                mu: float) -> np.ndarray:
        """Q_wrench (k,) of k cups (contacts, normals_into (k,3)) on one part."""
        p, g = self.p, self.gripper
        G = quality.suction_wrench_matrices(contacts, normals_into, centre, mu, p.torsion_gamma, g.cup_diameter_m / 2,
                                            p.cone_edges, scale_m)
        return np.atleast_1d(quality.q_wrench(G, quality.reference_suction(mu, p.torsion_gamma,
                                                                            g.cup_diameter_m / 2 / scale_m,
                                                                            p.cone_edges)))

    def align_clear(self, T: np.ndarray, normal_cam: np.ndarray, vertical_cam: np.ndarray, clearance_m: float) -> dict:
        return {"Q_align": quality.q_align(T[:3, 2], normal_cam, vertical_cam, self.p.align_w_normal),
                "Q_clear": quality.q_clear(clearance_m, self.clearance_ref_m)}

    def align_clear_many(self, Ts: np.ndarray, normals_cam: np.ndarray, vertical_cam: np.ndarray,
                         clearances_m: np.ndarray) -> tuple[list[float], list[float]]:
        """align_clear of k grasps (Ts (k,4,4), normals (k,3), clearances (k,)) in one pass: the
        arithmetic of the one-grasp case, element by element."""
        qa = quality.q_align(Ts[:, :3, 2], normals_cam, vertical_cam, self.p.align_w_normal)
        qc = quality.q_clear(np.asarray(clearances_m, np.float64), self.clearance_ref_m)
        return np.atleast_1d(qa).tolist(), np.atleast_1d(qc).tolist()


def _apply_check(c: Candidate, res: collision.CheckResult) -> bool:
    """Copy a collision check's outcome into the candidate; False when it rejected it."""
    if res.width_m is not None:
        c.width_m = float(res.width_m)
    if not res.ok:
        c.reject(res.reason, **res.detail)
        return False
    c.T_cam_from_grasp = res.T_cam_from_grasp
    c.extra["T_cam_from_pregrasp"] = res.T_cam_from_pregrasp
    if res.opening_m is not None:
        c.extra["opening_m"] = float(res.opening_m)
    c.extra["clearance_m"] = None if not np.isfinite(res.clearance_m) else float(res.clearance_m)
    if res.surface_point_cam is not None:
        c.extra["surface_point_cam_m"] = [float(v) for v in res.surface_point_cam]
    return True


def _model_centre_cam(inst: InstanceInput) -> tuple[np.ndarray, float]:
    """The model's centre (bounding-box centre) in the camera frame and its half diameter (m): the
    wrench's reference point and torque scale."""
    v = inst.model.vertices_m
    lo, hi = v.min(axis=0), v.max(axis=0)
    T = inst.T_cam_from_obj
    return T[:3, :3] @ (0.5 * (lo + hi)) + T[:3, 3], float(0.5 * np.linalg.norm(hi - lo))


def instance_scores(fr: FrameInput, ip: instance.InstanceParams) -> list[tuple[dict[str, float], str | None, dict]]:
    """Algorithm 2 on the frame's instances (paper 000 §2.3): per instance its eq. 2-4 terms
    (instance.scores) and verdict (instance.decide); ({}, "no_pose", {}) for one without a pose."""
    out = []
    for inst in fr.instances:
        if inst.T_cam_from_obj is None:
            out.append(({}, "no_pose", {}))
            continue
        s = instance.scores(inst.mask, inst.keypoints_px, inst.conf, inst.visible, inst.model, inst.class_index,
                            inst.T_cam_from_obj, fr.view.K, fr.view.dist, ip, box=inst.mask_box)
        out.append((s, *instance.decide(s, ip)))
    return out


def _instance_family(fr: FrameInput, sc: scene_mod.GraspScene, gripper, p: Any, scorer: _Scorer) -> list[Candidate]:
    ip, cp, sp = group(p, "instance_"), group(p, "check_"), group(p, "surface_")
    out = []
    for inst, (s, reason, detail) in zip(fr.instances, instance_scores(fr, ip)):
        c = Candidate("instance", gripper.name, np.eye(4), instance=inst.pose_index)
        out.append(c)
        if inst.T_cam_from_obj is None:
            c.reject("no_pose", failure=inst.failure)
            continue
        c.sub_scores = {k: float(v) for k, v in s.items() if k.startswith("S_")}
        c.score = float(s["S"])
        c.extra.update(expected_area_px=s["expected_area_px"], mask_area_px=s["mask_area_px"])
        if reason is not None:
            c.reject(reason, **detail)
            continue
        # the centre across the narrow side first, then along the part, then across
        frames = np.array(instance.top_face_frames(inst.model, inst.T_cam_from_obj, ip.offsets))
        # the seals of every pickup point in one pass over the instance's points
        seals = _seals(fr, gripper, frames, inst, sp, *_instance_cloud(fr, inst)) if isinstance(gripper, Suction) \
            else [None] * len(frames)
        # the first pickup point alone (it mostly works), then the others in one call; the first
        # of them that works is taken
        results = _check_frames(fr, sc, gripper, frames[:1], inst, cp, sp, seals[:1])
        if not results[0].ok:
            results += _check_frames(fr, sc, gripper, frames[1:], inst, cp, sp, seals[1:])
        j = next((j for j, res in enumerate(results) if res.ok), 0)
        # a part no pickup point works for is reported by its first (most natural) one
        c.T_cam_from_grasp, res = frames[j], results[j]
        if _apply_check(c, res) is False:
            c.detail["pickup_points_tried"] = len(frames)
    return out


def _check_frames(fr: FrameInput, sc: scene_mod.GraspScene, gripper, Ts_surface: np.ndarray, inst: InstanceInput,
                  cp: collision.CheckParams, sp: surface.SurfaceParams, seals: list) -> list[collision.CheckResult]:
    """The collision checks (and for a cup its seals, already fitted: `seals`, one per frame) of
    one instance's surface frames (n,4,4), in one call."""
    if isinstance(gripper, Suction):
        return _suction_many(fr, sc, gripper, Ts_surface, inst, cp, sp, seals)
    return collision.check_parallel_many(sc, gripper, Ts_surface, inst.pose_index + 1, cp)


def _suction_many(fr: FrameInput, sc, gripper: Suction, Ts_contact: np.ndarray, inst: InstanceInput,
                  cp: collision.CheckParams, sp: surface.SurfaceParams, seals: list[surface.SealResult] | None = None
                  ) -> list[collision.CheckResult]:
    """Seal (grasp/surface.py) then collision (grasp/collision.py) of the cup at each contact
    frame (n,4,4); the contact moves onto the fitted patch and the approach onto its normal.
    seals: the seals at Ts_contact on the instance's points, when already fitted (see _seals)."""
    if seals is None:
        seals = _seals(fr, gripper, Ts_contact, inst, sp)
    out: list[collision.CheckResult | None] = [None] * len(seals)
    sealed = []
    for j, seal in enumerate(seals):
        if seal.ok:
            sealed.append(j)
        else:
            out[j] = collision.CheckResult(False, seal.reason, {"max_deviation_m": seal.max_deviation_m,
                                                                "tilt_deg": seal.tilt_deg})
    if sealed:
        # the lip lands where the approach axis meets the fitted patch and conforms to it (within
        # the cup's max_tilt_deg): the executed grasp approaches along the patch normal
        Ts = _aligned(np.asarray(Ts_contact)[sealed], -np.array([seals[j].normal_cam for j in sealed]),
                      np.array([seals[j].contact_cam for j in sealed]))
        checked = collision.check_suction_many(sc, gripper, Ts, gripper.seal_tolerance_m, cp, inst.pose_index + 1)
        for j, res in zip(sealed, checked):
            res.detail.setdefault("max_deviation_m", seals[j].max_deviation_m)
            res.detail.setdefault("tilt_deg", seals[j].tilt_deg)
            res.seal = seals[j]  # type: ignore[attr-defined]
            out[j] = res
    return out  # type: ignore[return-value]


def _instance_cloud(fr: FrameInput, inst: InstanceInput) -> tuple[np.ndarray, scene_mod.PointGrid | None]:
    """Every pixel's point of the instance (N,3), for the seal fit under the cup, and a PointGrid of
    them with small cells (a crop around the cup then visits few points beyond its disk; None
    when a point is not finite)."""
    pts_all = instance_points(fr.view, inst.mask, inst.mask_box)[0]
    return pts_all, scene_mod.PointGrid(pts_all, cell_m=0.005) if np.all(np.isfinite(pts_all)) else None


def _seals(fr: FrameInput, gripper: Suction, Ts_contact: np.ndarray, inst: InstanceInput, sp: surface.SurfaceParams,
           points_cam: np.ndarray | None = None, grid: scene_mod.PointGrid | None = None) -> list[surface.SealResult]:
    """The cup's seal at each contact frame (n,4,4) on the instance's points (default: from its
    mask; grid: a PointGrid of them)."""
    if points_cam is None:
        points_cam, _, _ = instance_points(fr.view, inst.mask, inst.mask_box)
    return surface.suction_seals(points_cam, Ts_contact, gripper.cup_diameter_m / 2, gripper.seal_tolerance_m,
                                 gripper.max_tilt_deg, sp, grid=grid)


def _aligned(Ts: np.ndarray, z_cam: np.ndarray, origin_cam: np.ndarray) -> np.ndarray:
    """Each frame Ts (k,4,4) turned by the smallest rotation that takes its z axis onto z_cam
    (k,3), and moved to origin_cam (k,3)."""
    z0 = Ts[:, :3, 2]
    z1 = z_cam / np.sqrt(np.sum(z_cam * z_cam, axis=1, keepdims=True))
    v = transforms.cross(z0, z1)
    s = np.sqrt(np.sum(v * v, axis=1))
    c = np.clip(np.sum(z0 * z1, axis=1), -1, 1)
    out = Ts.copy()
    turn = s > 1e-12
    # opposite z axes: half a turn about the frame's own x
    flip = ~turn & (c < 0)
    out[flip, :3, 1:3] = -Ts[flip, :3, 1:3]
    if np.any(turn):
        # Rodrigues with axis v/s and angle atan2(s, c): R = I + [v]x + [v]x²·(1 - c)/s² (not
        # 1/(1 + c), which loses every digit near a half turn)
        v, s, c = v[turn], s[turn], c[turn]
        V = np.zeros((len(v), 3, 3))
        V[:, 0, 1], V[:, 0, 2], V[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
        V[:, 1, 0], V[:, 2, 0], V[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
        out[turn, :3, :3] = (np.eye(3) + V + (V @ V) * ((1.0 - c) / (s * s))[:, None, None]) @ Ts[turn, :3, :3]
    out[:, :3, 3] = origin_cam
    return out


def _label_of(labels_hw: np.ndarray, pixels_rc: np.ndarray) -> int | None:
    """The instance most of the pixels belong to (None when most are background)."""
    vals = labels_hw[pixels_rc[:, 0], pixels_rc[:, 1]]
    counts = np.bincount(vals[vals >= 0], minlength=1)
    best = int(np.argmax(counts))
    return best - 1 if best > 0 and counts[best] * 2 > len(vals) else None


def _depth_contacts(obj_pts_grasp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contacts of a depth-only parallel grasp (grasp frame): where the jaws meet the part's
    outermost points along x at its mean depth, normals into the part along ∓x, and the part's
    centre (its points' mean)."""
    x_lo, x_hi = obj_pts_grasp[:, 0].min(), obj_pts_grasp[:, 0].max()
    centre = obj_pts_grasp.mean(axis=0)
    zc = centre[2]
    contacts = np.array([[x_lo, 0.0, zc], [x_hi, 0.0, zc]])
    normals = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    return contacts, normals, centre


def _valley_family(fr: FrameInput, sc, gripper, p: Any, scorer: _Scorer, labels_hw: np.ndarray) -> list[Candidate]:
    cp, vp = group(p, "check_"), group(p, "valley_")
    width = vp.width_m if vp.width_m is not None else valley.width_from_gripper(gripper, cp.finger_clearance_m)
    band_cp = dataclasses.replace(cp, top_band_m=min(cp.top_band_m, vp.depth_level_m))
    out = []
    todo = []  # (candidate, surface frame) of the ridges inside the bin
    for k, (cluster, T_surface) in enumerate(valley.detect(fr.view, width, vp)):
        label = _label_of(labels_hw, cluster.pixels)
        c = Candidate("valley", gripper.name, T_surface, instance=label)
        c.extra.update(valley_rank=k + 1, mean_depth_m=float(cluster.mean_depth_m), cluster_px=int(len(cluster.pixels)),
                       rect_px=[float(cluster.rect[0][0]), float(cluster.rect[0][1]), float(cluster.rect[1][0]),
                                float(cluster.rect[1][1]), float(cluster.rect[2])])
        out.append(c)
        if fr.bin_inner is not None:
            T_cb, lo, hi = fr.bin_inner
            local = (T_surface[:3, 3] - T_cb[:3, 3]) @ T_cb[:3, :3]
            if not np.all((local >= lo) & (local <= hi)):
                c.reject("outside_bin", what="a ridge of the bin itself or of what lies outside it")
                continue
        todo.append((c, T_surface))
    if not todo:
        return out
    # the ridge is what rises at least the operator's depth level above its surroundings
    results = collision.check_parallel_many(sc, gripper, np.array([T for _, T in todo]), None, band_cp,
                                            with_points=True)
    for (c, T_surface), res in zip(todo, results):
        if not _apply_check(c, res):
            continue
        contacts, normals, centre = _depth_contacts(res.object_points_grasp)
        R, t = c.T_cam_from_grasp[:3, :3], c.T_cam_from_grasp[:3, 3]
        model = fr.instances[c.instance].model if c.instance is not None else None
        q = {"Q_wrench": float(scorer.antipodal((contacts @ R.T + t)[None], (normals @ R.T)[None], R @ centre + t,
                                                max(res.width_m / 2, 1e-3), scorer.mu(model))[0])}
        q.update(scorer.align_clear(c.T_cam_from_grasp, -T_surface[:3, 2], fr.vertical_cam, res.clearance_m))
        c.sub_scores, c.score = q, scorer.total(q)
    return out


def _closing_refs(inst: InstanceInput, normals_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per surface point (normals (N,3)), the closing direction eq. 15's δα turns about: across the
    part's narrowest side that lies in the tangent plane (the model's bounding-box axes at its
    pose, an axis counting as in-plane when at least 70 % of it is), and for one point in four the
    next narrowest, so parts whose narrow side is blocked still get candidates."""
    v = inst.model.vertices_m
    extent = v.max(axis=0) - v.min(axis=0)
    A = inst.T_cam_from_obj[:3, :3].T  # rows: object axes in the camera frame
    dots = normals_cam @ A.T  # (N,3)
    in_plane = np.sqrt(np.clip(1 - dots ** 2, 0, 1)) >= 0.7
    cost = np.where(in_plane, extent[None, :], np.inf)
    order = np.argsort(cost, axis=1, kind="stable")
    pick = np.where((rng.random(len(normals_cam)) < 0.25) & np.isfinite(np.take_along_axis(cost, order[:, 1:2], 1)[:, 0]),
                    order[:, 1], order[:, 0])
    return A[pick]


def _surface_family(fr: FrameInput, sc, gripper, p: Any, scorer: _Scorer, rng: np.random.Generator) -> list[Candidate]:
    cp, sp = group(p, "check_"), group(p, "surface_")
    posed = [inst for inst in fr.instances if inst.T_cam_from_obj is not None]
    suction = isinstance(gripper, Suction)
    kind = "suction" if suction else "parallel_jaw"
    # the frame's samples, drawn from the scene's voxel points of the posed instances together
    # (uniform density, so each instance gets its share by its usable surface); normals fitted to
    # the instance's own points (the neighbour behind an edge does not bend them), only for the
    # points drawn
    grids = [sc.label_grid(inst.pose_index + 1) for inst in posed]
    drawn = surface.draw_surface_points(grids, sp.num_samples, rng, sp)
    sampled = []  # (instance, its cloud, normals, frames, their source points)
    for inst, grid, (idx, nrm) in zip(posed, grids, drawn):
        if len(idx) == 0:
            continue
        # every pixel's point, for the seal fit under the cup (the jaws look at the scene's voxels)
        cloud = _instance_cloud(fr, inst) if suction else None
        ref = _closing_refs(inst, nrm, rng) if kind == "parallel_jaw" else None
        sampled.append((inst, cloud, nrm, *surface.sample_grasps(grid.points[idx], nrm, len(idx), rng, sp, kind,
                                                                 closing_ref_cam=ref)))
    out: list[Candidate] = []
    if kind == "parallel_jaw" and sp.wall_lean_deg > 0 and fr.bin_inner is not None and sampled:
        # every instance's samples in one call, every second near a wall counted per instance
        Ts, _ = surface.lean_from_walls(np.concatenate([x[3] for x in sampled]), *fr.bin_inner,
                                        sp.wall_lean_within_m, sp.wall_lean_deg,
                                        groups=np.repeat(np.arange(len(sampled)), [len(x[3]) for x in sampled]))
        cut = np.cumsum([len(x[3]) for x in sampled])[:-1]
        sampled = [(*x[:3], T, x[4]) for x, T in zip(sampled, np.split(Ts, cut))]
    for inst, cloud, nrm, Ts, src in sampled:
        centre, scale = _model_centre_cam(inst)
        mu = scorer.mu(inst.model)
        seals = _seals(fr, gripper, Ts, inst, sp, *cloud) if suction else None
        checked = []  # (candidate, check result, normal index) of those that pass the checks
        if suction:
            for T_surface, k, res in zip(Ts, src, _suction_many(fr, sc, gripper, Ts, inst, cp, sp, seals)):
                c = Candidate("surface", gripper.name, T_surface, instance=inst.pose_index)
                out.append(c)
                if _apply_check(c, res):
                    checked.append((c, res, k))
        else:
            jaws = collision.check_parallel_batch(sc, gripper, Ts, inst.pose_index + 1, cp)
            for i, (T_surface, k) in enumerate(zip(Ts, src)):
                rej = jaws.rejection(i)
                if rej is not None:  # as _apply_check would record it, without the CheckResult
                    out.append(Candidate("surface", gripper.name, T_surface, None if rej[2] is None else float(rej[2]),
                                         instance=inst.pose_index, rejected=rej[0], detail=rej[1]))
                    continue
                c = Candidate("surface", gripper.name, T_surface, instance=inst.pose_index)
                out.append(c)
                res = jaws.result(i)
                _apply_check(c, res)
                checked.append((c, res, k))
        if kind == "parallel_jaw" and checked:
            # the jaws' contacts on the model at its pose, every checked grasp's rays in one cast
            mesh = surface.posed_object_scene(inst.model, inst.T_cam_from_obj)
            contacts = surface.antipodal_contacts_many(mesh, np.array([c.T_cam_from_grasp for c, _, _ in checked]),
                                                       gripper.max_opening_m)
        if kind == "suction" and checked:
            seals_ok = [res.seal for _, res, _ in checked]  # type: ignore[attr-defined]
            Qw_all = scorer.suction(np.array([sl.contact_cam for sl in seals_ok]),
                                    -np.array([sl.normal_cam for sl in seals_ok]), centre, scale, mu)
        if kind == "parallel_jaw" and checked:
            held = []  # the jaws' contacts on the model are there and fit in the opening
            for j, (c, res, k) in enumerate(checked):
                ap = contacts[j]
                if ap is None:
                    c.reject("no_contact", what="the model at its pose is not between the fingers")
                elif ap.width_m + 2 * cp.finger_clearance_m > res.opening_m + 1e-9:
                    c.reject("too_wide", width_m=float(ap.width_m), opening_m=float(res.opening_m), source="model")
                else:
                    held.append(j)
            scored = []
            if held:
                cone = surface.friction_cone_ok(np.concatenate([contacts[j].normals_into for j in held]),
                                                np.repeat([checked[j][0].T_cam_from_grasp[:3, 0] for j in held], 2, axis=0),
                                                mu).reshape(len(held), -1).all(axis=1)
                for j, ok in zip(held, cone.tolist()):
                    if ok:
                        checked[j][0].width_m = float(contacts[j].width_m)
                        scored.append(j)
                    else:
                        checked[j][0].reject("not_antipodal", friction_mu=mu)
            Qw_all = scorer.antipodal(np.array([contacts[j].contacts_cam for j in scored]).reshape(-1, 2, 3),
                                      np.array([contacts[j].normals_into for j in scored]).reshape(-1, 2, 3),
                                      centre, scale, mu) if scored else np.zeros(0)
            Qw_of = dict(zip(scored, Qw_all.tolist()))
        # the scored ones (the rest were rejected above), their Q_align and Q_clear in one pass
        scored_j = list(range(len(checked))) if kind == "suction" else [j for j in range(len(checked)) if j in Qw_of]
        if not scored_j:
            continue
        Qa, Qc = scorer.align_clear_many(np.array([checked[j][0].T_cam_from_grasp for j in scored_j]),
                                         nrm[[checked[j][2] for j in scored_j]], fr.vertical_cam,
                                         np.array([checked[j][1].clearance_m for j in scored_j]))
        for j, qa, qc in zip(scored_j, Qa, Qc):
            c = checked[j][0]
            q = {"Q_wrench": float(Qw_all[j]) if kind == "suction" else Qw_of[j], "Q_align": qa, "Q_clear": qc}
            c.sub_scores, c.score = q, scorer.total(q)
    return out


def rank(cands: list[Candidate], fr: FrameInput, p: Any, visible_est: dict[int, float]) -> list[Candidate]:
    """The feasible candidates in pick order (ties broken by score, then family order, then
    generation order, so the ranking is deterministic)."""
    ok = [c for c in cands if c.rejected is None]
    order = {f: i for i, f in enumerate(FAMILIES)}

    def key(ic: tuple[int, Candidate]) -> tuple:
        i, c = ic
        pos = c.T_cam_from_grasp[:3, 3]
        if p.strategy == "highest":
            # the part's height where the gripper meets it, not the tool point lowered beside it
            pos = np.asarray(c.extra.get("surface_point_cam_m", pos))
            first = float(pos @ fr.vertical_cam)
        elif p.strategy == "least_occluded":
            first = -visible_est.get(c.instance, 0.0) if c.instance is not None else 1.0
        elif p.strategy == "nearest":
            first = float(np.linalg.norm(pos - np.asarray(p.reference_point_cam_m)))
        else:
            first = 0.0
        return (round(first, 9), -c.score, order[c.family], i)

    return [c for _, c in sorted(enumerate(ok), key=key)]


def _visible_estimates(fr: FrameInput) -> dict[int, float]:
    """Per posed instance, its mask area over its silhouette's at the pose (S_area without the cap)."""
    out = {}
    for inst in fr.instances:
        if inst.T_cam_from_obj is None:
            continue
        E, _ = instance.silhouette(inst.model, inst.T_cam_from_obj, fr.view.K, fr.view.dist)
        out[inst.pose_index] = float(min(1.0, inst.mask.sum() / max(E.sum(), 1)))
    return out


def _instance_doc(fr: FrameInput, index: int | None) -> dict | None:
    if index is None:
        return None
    inst = fr.instances[index]
    r = inst.record
    return {"pose_index": index, "category_id": r["category_id"], "object_name": r["object_name"],
            "ann_id": r.get("ann_id"), "det_index": r.get("det_index")}


def _plain(v: Any) -> Any:
    t = type(v)
    if t is float:  # the common cases first: every rejected candidate's detail passes here
        return v if math.isfinite(v) else None
    if t is str or t is int or v is None:
        return v
    if t is dict:  # a detail: its plain numbers and names without a call each
        out = {}
        for k, x in v.items():
            tx = type(x)
            out[k] = x if (tx is float and math.isfinite(x)) or tx is str or tx is int else _plain(x)
        return out
    if t is list:
        return [x if type(x) is float and math.isfinite(x) else _plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _grasp_doc(c: Candidate, fr: FrameInput, rank_: int, pre_m: float) -> dict:
    T = c.T_cam_from_grasp
    T_pre = c.extra.get("T_cam_from_pregrasp")
    if T_pre is None:
        T_pre = collision.pregrasp(T, pre_m)
    extra = {k: _plain(v) for k, v in c.extra.items() if k != "T_cam_from_pregrasp"}
    doc = {"rank": rank_, "family": c.family, "gripper": c.gripper, "score": float(c.score),
           "sub_scores": {k: float(v) for k, v in c.sub_scores.items()}, "width_m": c.width_m,
           "T_cam_from_grasp": T.tolist(), "T_cam_from_pregrasp": T_pre.tolist(),
           "instance": _instance_doc(fr, c.instance), "extra": extra}
    if fr.T_base_from_cam is not None:
        T_b = fr.T_base_from_cam @ T
        T_bp = fr.T_base_from_cam @ T_pre
        doc.update(T_base_from_grasp=T_b.tolist(), T_base_from_pregrasp=T_bp.tolist(),
                   robot=chain.control_values(T_b), robot_pregrasp=chain.control_values(T_bp))
    return doc


def _rejected_doc(c: Candidate, fr: FrameInput, instance_docs: dict[int | None, dict | None]) -> dict:
    """instance_docs: _instance_doc by index, filled as met (one frame's rejected candidates then
    share each instance's record, read-only)."""
    if c.instance not in instance_docs:
        instance_docs[c.instance] = _instance_doc(fr, c.instance)
    doc = {"family": c.family, "gripper": c.gripper, "reason": c.rejected, "detail": _plain(c.detail),
           "instance": instance_docs[c.instance]}
    if c.sub_scores:
        doc["sub_scores"] = {k: float(v) for k, v in c.sub_scores.items()}
        doc["score"] = float(c.score)
    if c.width_m is not None:
        doc["width_m"] = float(c.width_m)
    T = c.T_cam_from_grasp.tolist()
    # np.eye(4): no frame was made (NaN: write it)
    if T != _EYE4_LIST and not all(abs(a - b) <= 1e-8 for ra, rb in zip(T, _EYE4_LIST) for a, b in zip(ra, rb)):
        doc["T_cam_from_grasp"] = T
    return doc


def frame_scene(fr: FrameInput, p: Any) -> tuple[np.ndarray, scene_mod.GraspScene]:
    """The frame's instance labels (H,W) and the scene every family checks against."""
    labels_hw = scene_mod.label_image([inst.mask for inst in fr.instances], fr.view.shape,
                                      [inst.mask_box for inst in fr.instances])
    return labels_hw, scene_mod.build(fr.view, labels_hw, p.voxel_size_m, fr.vertical_cam, fr.wall_points_cam, fr.roi)


def compute_frame(fr: FrameInput, gripper, p: Any, seed: int = 0) -> tuple[dict, list[Candidate]]:
    """The grasps.json image record of one frame, and its ranked candidates."""
    labels_hw, sc = frame_scene(fr, p)
    scorer = _Scorer(gripper, p)
    rng = np.random.default_rng([seed, int(fr.image["id"])])
    cands: list[Candidate] = []
    for family in FAMILIES:
        if family not in p.families:
            continue
        if family == "instance":
            cands += _instance_family(fr, sc, gripper, p, scorer)
        elif family == "valley" and isinstance(gripper, ParallelJaw):
            cands += _valley_family(fr, sc, gripper, p, scorer, labels_hw)
        elif family == "surface":
            cands += _surface_family(fr, sc, gripper, p, scorer, rng)
    visible = _visible_estimates(fr) if p.strategy == "least_occluded" else {}
    for c in cands:
        if c.instance in visible:
            c.extra["visible_fraction_est"] = visible[c.instance]
    ranked = rank(cands, fr, p, visible)
    pre = group(p, "check_").pre_grasp_distance_m
    rejected = [c for c in cands if c.rejected is not None]
    kept = rejected if p.max_rejected < 0 else rejected[:p.max_rejected]
    instance_docs: dict[int | None, dict | None] = {}  # shared by the rejected records: never edit one in place
    counts = {f: {"candidates": sum(c.family == f for c in cands), "rejected": sum(c.family == f for c in rejected)}
              for f in p.families}
    im = {"image_id": fr.image["id"], "file_name": fr.image["file_name"],
          "grasps": [_grasp_doc(c, fr, i + 1, pre) for i, c in enumerate(ranked)],
          "rejected": [_rejected_doc(c, fr, instance_docs) for c in kept], "counts": counts}
    if fr.T_base_from_cam is not None:
        im["T_base_from_cam"] = fr.T_base_from_cam.tolist()
    return im, ranked


def compute(frames: Iterable[FrameInput], gripper, p: Any, seed: int = 0,
            progress: Callable[[int], None] | None = None) -> list[dict]:
    """grasps.json image records, one per frame; `progress(n)` after each frame."""
    images = []
    for n, fr in enumerate(frames, 1):
        images.append(compute_frame(fr, gripper, p, seed)[0])
        if progress is not None:
            progress(n)
    return images


# -- inputs ---------------------------------------------------------------------------------------------
def _vertical_cam(T_world_from_cam: np.ndarray | None, T_base_from_cam: np.ndarray | None) -> np.ndarray:
    """Gravity in the camera frame: from the world frame of a rendered dataset (z up), else the
    robot base's (z up), else the optical axis (a camera looking down into the bin)."""
    if T_world_from_cam is not None:
        return T_world_from_cam[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    if T_base_from_cam is not None:
        return T_base_from_cam[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    return np.array([0.0, 0.0, 1.0])


def _reachable_bin_points(bin_: bin_fmt.Bin, spacing_m: float) -> np.ndarray:
    """The bin's faces a gripper can reach from inside it (the floor, the walls' inner faces and
    their rims) as points (N,3) in the bin frame: the same for every frame, so computed once."""
    local, _ = bin_fmt.surface_points(dataclasses.replace(bin_, T_frame_from_bin=np.eye(4)), spacing_m)
    (lx, ly, lz), t = bin_.inner_size_m, bin_.wall_thickness_m
    eps = 1e-9
    inner = (np.abs(local[:, 0]) <= lx / 2 + eps) & (np.abs(local[:, 1]) <= ly / 2 + eps) & (local[:, 2] >= t - eps)
    rim = local[:, 2] >= t + lz - eps
    return local[inner | rim]


def _T_cam_from_bin(bin_: bin_fmt.Bin, T_world_from_cam: np.ndarray | None, T_base_from_cam: np.ndarray | None,
                    where: str) -> np.ndarray:
    """The bin's pose in the camera frame of one image, through the frame the bin is given in."""
    if bin_.frame == "cam":
        T_cam_from_frame = np.eye(4)
    elif bin_.frame == "world":
        if T_world_from_cam is None:
            raise InputError("the bin is given in the world frame but the image has no T_world_from_cam", field=where)
        T_cam_from_frame = np.linalg.inv(T_world_from_cam)
    else:
        if T_base_from_cam is None:
            raise InputError("the bin is given in the base frame: pass --handeye (and --robot-poses)", field=where)
        T_cam_from_frame = np.linalg.inv(T_base_from_cam)
    return T_cam_from_frame @ np.asarray(bin_.T_frame_from_bin, np.float64)


def _keypoints(values: list | None, k: int, kind: str, min_conf: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K,2) OpenCV px (COCO - 0.5), confidences and visibility of COCO [x, y, v/score]*K."""
    kp, conf, vis = np.zeros((k, 2)), np.zeros(k), np.zeros(k, bool)
    if values:
        a = np.asarray(values, np.float64).reshape(-1, 3)[:k]
        kp[:len(a)] = a[:, :2] - 0.5
        if kind == "gt":
            vis[:len(a)] = a[:, 2] == 2
            conf[:len(a)] = vis[:len(a)]
        else:
            conf[:len(a)] = np.clip(a[:, 2], 0, 1)
            vis[:len(a)] = a[:, 2] >= min_conf
    return kp, conf, vis


def frame_inputs(coco: dict, folder: Path, coco_path: Path, poses: dict, poses_path: Path, preds: list | None,
                 preds_path: Path | None, p: Any, bin_: bin_fmt.Bin | None, bin_where: str,
                 robot: handeye_fmt.RobotSetup | None, frames: dict[int, dataset_fmt.Frame] | None = None,
                 models: dict[str, object_model.ObjectModel] | None = None) -> Iterator[FrameInput]:
    """FrameInputs of every image in `poses`, frames read from the dataset folder (or taken from
    `frames` by image id, object models from `models` by name, when given: simulate-pick's captures
    never touch the disk)."""
    images = {im["id"]: (index, im) for index, im in enumerate(coco["images"])}
    anns = {a["id"]: a for a in coco["annotations"]}
    models = {} if models is None else dict(models)
    ip = group(p, "instance_")
    bin_points = _reachable_bin_points(bin_, p.bin_point_spacing_m) if bin_ is not None else None
    for i, pim in enumerate(poses["images"]):
        if pim["image_id"] not in images:
            raise InputError(f"image id {pim['image_id']} is not in {coco_path}", file=poses_path,
                             field=f"images[{i}].image_id")
        index, image = images[pim["image_id"]]
        frame_file = image.get("frame_file")
        if frames is not None and image["id"] in frames:
            frame, frame_path = frames[image["id"]], coco_path
        elif not isinstance(frame_file, str) or not (folder / frame_file).is_file():
            raise InputError("missing: rank-grasps needs the frame's depth (frames/NNNNNN.npz)", file=coco_path,
                             field=f"images[{index}].frame_file")
        else:
            frame_path = folder / frame_file
            frame = dataset_fmt.load_frame(frame_path)
        depth = frame.depth_clean_m if p.depth == "clean" else frame.depth_m
        key = "depth_clean_m" if p.depth == "clean" else "depth_m"
        h, w = int(image["height"]), int(image["width"])
        if depth.shape != (h, w):
            raise InputError(f"expected shape ({h}, {w}) (the image's height, width), got {depth.shape}",
                             file=frame_path, field=key)
        if not np.any(depth > 0):
            raise InputError("no valid depth (all 0): collision checks need the scene's depth", file=frame_path, field=key)
        view = View(K=np.asarray(frame.K, np.float64), dist=dataset_fmt.image_dist(image, coco_path, index),
                    depth_m=depth)
        insts = []
        for j, rec in enumerate(pim["instances"]):
            where = f"images[{i}].instances[{j}]"
            name = rec["object_name"]
            if name not in models:
                models[name] = object_model.load(dataset_fmt.object_folder(folder, name) or name)
            model = models[name]
            cls_idx = rec.get("class_index", 0)
            if not isinstance(cls_idx, int) or not 0 <= cls_idx < len(model.classes):
                raise InputError(f"expected a class index of object {name!r} (0..{len(model.classes) - 1})",
                                 file=poses_path, field=f"{where}.class_index")
            k = len(model.classes[cls_idx].keypoints_obj)
            if poses["source"] == "gt":
                if rec.get("ann_id") not in anns:
                    raise InputError(f"annotation id {rec.get('ann_id')!r} is not in {coco_path}", file=poses_path,
                                     field=f"{where}.ann_id")
                src = anns[rec["ann_id"]]
                kind = "gt"
            else:
                if preds is None:
                    raise InputError("these poses were solved from predictions: pass the same --predictions",
                                     file=poses_path, field="source")
                d = rec.get("det_index")
                if not isinstance(d, int) or not 0 <= d < len(preds):
                    raise InputError(f"expected an index into {preds_path} (0..{len(preds) - 1})", file=poses_path,
                                     field=f"{where}.det_index")
                src = preds[d]
                if src["image_id"] != pim["image_id"]:
                    raise InputError(f"prediction {d} is of image {src['image_id']}, not {pim['image_id']}",
                                     file=poses_path, field=f"{where}.det_index")
                kind = "pred"
            seg = src.get("segmentation")
            mask = mask_of(seg, h, w) if seg is not None else np.zeros((h, w), bool)
            kp, conf, vis = _keypoints(src.get("keypoints"), k, kind, ip.keypoint_min_conf)
            T = poses_fmt.matrix(rec.get("T_cam_from_obj")) if rec["ok"] else None
            failure = rec.get("failure")
            if T is not None and np.min(model.vertices_m @ T[2, :3] + T[2, 3]) < MIN_DEPTH_M:
                T, failure = None, "pose_behind_camera"  # nothing can be projected or grasped there
            insts.append(InstanceInput(j, rec, model, cls_idx, mask.astype(bool), kp, conf, vis, T, failure))
        T_base_from_cam = robot.T_base_from_cam(image["id"]) if robot is not None else None
        T_wc = np.asarray(frame.T_world_from_cam, np.float64)
        T_wc = T_wc if np.all(np.isfinite(T_wc)) else None
        walls = roi = inner = None
        if bin_ is not None:
            T_cam_from_bin = _T_cam_from_bin(bin_, T_wc, T_base_from_cam, bin_where)
            walls = transforms.apply(T_cam_from_bin, bin_points)
            # the depth outside the bin (the floor around it) matters only as far as a gripper reaches
            (lx, ly, _), t = bin_.inner_size_m, bin_.wall_thickness_m
            m = p.roi_margin_m
            # no upper bound: a heap above the rim is still in the gripper's way
            roi = (T_cam_from_bin, np.array([-lx / 2 - t - m, -ly / 2 - t - m, -m]),
                   np.array([lx / 2 + t + m, ly / 2 + t + m, np.inf]))
            inner = (T_cam_from_bin, np.array([-lx / 2, -ly / 2, t]), np.array([lx / 2, ly / 2, np.inf]))
        yield FrameInput(image, view, insts, _vertical_cam(T_wc, T_base_from_cam), walls, T_base_from_cam, roi, inner)


def run(dataset: str | Path, poses: str | Path, out: str | Path, params: Any, seed: int = 0,
        predictions: str | Path | None = None, bin_file: str | Path | None = None,
        handeye: str | Path | None = None, robot_poses: str | Path | None = None,
        overlay_dir: str | Path | None = None, overlay_top: int = 5,
        progress: Callable[[int, int], None] | None = None) -> dict:
    """Rank the grasps of every image in `poses` and write grasps.json `out` (+ `<out>.meta.json`,
    and with `overlay_dir` one PNG per image with the top `overlay_top` grasps drawn). Bad input
    raises InputError before anything is written."""
    from binpick_cli.formats.atomic import write_json
    from binpick_cli.formats.provenance import make_meta

    dataset = Path(dataset)
    coco_path = dataset / "coco.json" if dataset.is_dir() else dataset
    coco = dataset_fmt.validate_coco(read_document(coco_path), coco_path)
    folder = coco_path.parent
    poses_path = Path(poses)
    poses_doc = poses_fmt.load(poses_path)
    preds = None
    preds_path = Path(predictions) if predictions is not None else None
    if preds_path is not None:
        if not preds_path.is_file():
            raise InputError("file not found", file=preds_path, field="--predictions")
        preds = predictions_fmt.load(preds_path)
    gripper = gripper_fmt.load(params.gripper)
    if bin_file is not None:
        bin_, bin_where = bin_fmt.load(bin_file), "--bin"
    else:
        bin_, bin_where = bin_fmt.from_coco(coco, coco_path), f"{coco_path}: bin"
    robot = handeye_fmt.load_setup(handeye, robot_poses)
    out = Path(out)
    if out.is_dir():
        raise InputError("output exists and is a folder", file=out, field="--out")
    frames = list(frame_inputs(coco, folder, coco_path, poses_doc, poses_path, preds, preds_path, params, bin_, bin_where, robot))
    total = len(frames)
    ranked_all = []
    images = []
    for n, fr in enumerate(frames, 1):
        im, ranked = compute_frame(fr, gripper, params, seed)
        images.append(im)
        ranked_all.append(ranked)
        if progress is not None:
            progress(n, total)
    warnings = []
    if bin_ is None:
        warnings.append("no bin model (coco.json `bin` or --bin): grasps were checked against the depth only")
    if "valley" in params.families and isinstance(gripper, Suction):
        warnings.append(f"family valley needs a parallel jaw; skipped for suction gripper {gripper.name}")
    result = {"schema": grasps_fmt.SCHEMA, "schema_version": grasps_fmt.SCHEMA_VERSION, "source": poses_doc["source"],
              "dataset": str(dataset), "poses": str(poses_path), "gripper": gripper_fmt.to_doc(gripper),
              "families": list(params.families), "strategy": params.strategy, "warnings": warnings, "images": images}
    inputs = [coco_path, poses_path] + ([folder / "objects"] if (folder / "objects").is_dir() else [])
    inputs += [Path(x) for x in (predictions, bin_file, handeye, robot_poses) if x is not None]
    if Path(params.gripper).suffix.lower() in (".yaml", ".yml"):
        inputs.append(Path(params.gripper))
    meta = make_meta(STAGE, params_mod.to_dict(params), seed, inputs)
    grasps_fmt.validate(result, out)
    if overlay_dir is not None:
        from binpick_cli.grasp import overlay

        overlay.write(overlay_dir, folder, frames, images, gripper, overlay_top)
    # the sidecar first: grasps.json appears last, complete, with its provenance beside it
    write_json(predictions_fmt.meta_path(out), meta)
    grasps_fmt.save(out, result)
    return result
