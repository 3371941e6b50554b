"""estimate-pose: `T_cam_from_obj` for every instance of a dataset's frames, from the network's
predictions or from the ground-truth annotations (`use_gt`), by one of four methods:

- `planar-keypoints` (paper 000 §2.4): four keypoints lifted onto a plane fitted to the masked
  depth, frame from two edges and their normal (pose/planar.py);
- `pnp` (paper 001): model keypoints against the 2D keypoints with OpenCV's solvePnP (pose/pnp.py);
- `register` (paper 004 §3.2): masked depth points against the CAD model, FPFH + RANSAC then
  point-to-plane ICP, or ICP alone from another method's pose (`register_init`) (pose/register.py);
- `pca` (paper 003 eq. 13): the principal axes of the instance's point cloud (pose/pca.py).

Optionally the protective check of paper 001 Algorithm 1 (`cgp`, pose/cgp.py) keeps, corrects or
rejects each translation against the measured point cloud, and with a hand-eye calibration the pose
in the robot base frame and the controller's values (geometry/chain.py) are added.

Parameters are flat: the stage's own, then each method's with its prefix (`planar_`, `pnp_`,
`register_`, `pca_`, `cgp_`), built from the methods' own Params classes so that defaults and
checks live in one place.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import handeye as handeye_fmt
from binpick_cli.formats import object_model
from binpick_cli.formats import poses as poses_fmt
from binpick_cli.formats import predictions as predictions_fmt
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import mask_of
from binpick_cli.geometry import chain
from binpick_cli.pose import cgp, pca, planar, pnp, register
from binpick_cli.pose.observation import Observation, PoseEstimate, View

STAGE = "estimate-pose"
METHODS = poses_fmt.METHODS
NEEDS_DEPTH = {"planar-keypoints": True, "pnp": False, "register": True, "pca": True}
NEEDS_MASK = {"planar-keypoints": True, "pnp": False, "register": True, "pca": True}
# prefix -> the method's own frozen Params dataclass
GROUPS: dict[str, type] = {"planar_": planar.PlanarParams, "pnp_": pnp.PnpParams, "register_": register.RegisterParams,
                           "pca_": pca.PcaParams, "cgp_": cgp.CgpParams}


@dataclasses.dataclass(frozen=True)
class _StageParams:
    method: str = "planar-keypoints"
    depth: str = "sensor"  # sensor: the frame's depth_m; clean: its exact rendered depth_clean_m
    min_score: float = 0.5  # predictions below are skipped
    keypoint_min_score: float = 0.5  # predicted keypoints below are treated as missing
    skip_crowd: bool = True  # ground truth: skip iscrowd annotations (low visibility)
    min_visib_fract: float = 0.0  # ground truth: skip annotations seen less than this
    empty_mask: str = "error"  # error: exit 2 naming the record; fail: record the instance as failed
    register_init: str = "none"  # register: none (global FPFH + RANSAC) or a method whose pose starts ICP
    cgp: bool = False  # protective check of every pose (paper 001 Algorithm 1)
    # wall times (time_s, *_time_s) in poses.json; off, the same inputs and seed give the same file
    record_timings: bool = False

    def _checks(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if self.depth not in ("sensor", "clean"):
            raise ValueError(f"depth: expected sensor or clean, got {self.depth!r}")
        if self.empty_mask not in ("error", "fail"):
            raise ValueError(f"empty_mask: expected error or fail, got {self.empty_mask!r}")
        if self.register_init not in ("none",) + tuple(m for m in METHODS if m != "register"):
            raise ValueError(f"register_init: expected none, planar-keypoints, pnp or pca, got {self.register_init!r}")
        for name in ("min_score", "keypoint_min_score", "min_visib_fract"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected a number in [0, 1]")


def group(p: Any, prefix: str) -> Any:
    """The method Params of group `prefix` (e.g. "pnp_") out of the flat stage Params."""
    return params_mod.group(p, prefix, GROUPS)


Params = params_mod.flatten("Params", __name__, _StageParams, GROUPS,
                            "estimate-pose parameters: the stage's, then each method's with its prefix (see GROUPS).")


@dataclasses.dataclass(eq=False)
class Instance:
    """One instance to solve: what the method sees and where it came from (ann_id for ground truth,
    det_index + bbox for a prediction)."""

    obs: Observation
    category_id: int
    ann_id: int | None = None
    det_index: int | None = None
    bbox: list[float] | None = None
    failure: str | None = None  # set before solving (e.g. an empty mask with empty_mask: fail)


@dataclasses.dataclass(eq=False)
class FrameInput:
    image: dict  # the COCO image record
    view: View
    instances: list[Instance]
    T_base_from_cam: np.ndarray | None = None


# -- solving --------------------------------------------------------------------------------------------
def solve(method: str, view: View, obs: Observation, model: object_model.ObjectModel, p: Any, seed: int = 0
          ) -> PoseEstimate:
    """One instance by one method (register with `register_init` starts ICP from that method's pose)."""
    if method == "planar-keypoints":
        return planar.estimate(view, obs, model, group(p, "planar_"), seed=seed)
    if method == "pnp":
        return pnp.estimate(view, obs, model, group(p, "pnp_"))
    if method == "pca":
        return pca.estimate(view, obs, model, group(p, "pca_"))
    T_init, init = None, None
    if p.register_init != "none":
        init = solve(p.register_init, view, obs, model, p, seed)
        # an initial method that fails (e.g. corners outside the image) leaves the global search
        T_init = init.T_cam_from_obj if init.ok else None
    est = register.register(view, obs, model, group(p, "register_"), T_init=T_init, seed=seed)
    if init is not None:
        est.quality.update({f"init_{k}": v for k, v in init.quality.items()})
        if not init.ok:
            est.extra["init_failure"] = init.failure
    return est


def _record(inst: Instance, method: str, est: PoseEstimate, time_s: float | None) -> dict:
    """The poses.json record of one instance; time_s None leaves out every wall time."""
    rec: dict[str, Any] = {"category_id": inst.category_id, "object_name": inst.obs.object_name,
                           "class_index": inst.obs.class_index, "score": float(inst.obs.score), "method": method,
                           "ok": bool(est.ok), "failure": est.failure,
                           "T_cam_from_obj": None if est.T_cam_from_obj is None else np.asarray(est.T_cam_from_obj).tolist(),
                           "ann_id": inst.ann_id, "det_index": inst.det_index}
    if inst.bbox is not None:
        rec["bbox"] = [float(v) for v in inst.bbox]
    rec["quality"] = {k: (None if v is None or not np.isfinite(v) else float(v)) for k, v in est.quality.items()
                      if time_s is not None or not k.endswith("time_s")}
    for key, value in est.extra.items():
        if isinstance(value, np.ndarray) and value.shape == (4, 4):
            rec[key] = value.tolist()
        elif isinstance(value, np.ndarray):
            rec[key] = [float(v) for v in value.reshape(-1)]
        else:
            rec[key] = value
    if time_s is not None:
        rec["time_s"] = float(time_s)
    return rec


def _finite(v: np.ndarray) -> list[float] | None:
    """A vector as floats, None when any entry is not finite (JSON has no NaN)."""
    return [float(x) for x in v] if np.all(np.isfinite(v)) else None


def compute(frames: Iterable[FrameInput], models: dict[str, object_model.ObjectModel], p: Any, seed: int = 0,
            progress: Callable[[int], None] | None = None) -> list[dict]:
    """poses.json image records for every frame: each instance solved by `p.method`, checked by CGP
    when `p.cgp`, and given base-frame values when the frame has T_base_from_cam. `progress(n)` is
    called after each instance with the number of instances done."""
    images, done = [], 0
    cgp_params = group(p, "cgp_")
    for fr in frames:
        insts = []
        for inst in fr.instances:
            model = models[inst.obs.object_name]
            t0 = time.perf_counter()
            if inst.failure is not None:
                est = PoseEstimate.failed(inst.failure)
            else:
                est = solve(p.method, fr.view, inst.obs, model, p, seed)
            cgp_doc = None
            if p.cgp and est.ok:
                res = cgp.check(fr.view, inst.obs, model, est.T_cam_from_obj, cgp_params)
                cgp_doc = {"verdict": res.verdict, "D0_m": float(res.D0_m) if np.isfinite(res.D0_m) else None,
                           "t_measured_m": _finite(res.t_measured_m), "t_expected_m": _finite(res.t_expected_m),
                           "num_points": int(res.num_points), "failure": res.failure}
                if res.verdict != "keep":
                    est.extra["T_cam_from_obj_before_cgp"] = est.T_cam_from_obj
                    if res.verdict == "replace":
                        shift = res.T_cam_from_obj_corrected[:3, 3] - est.T_cam_from_obj[:3, 3]
                        est.T_cam_from_obj = res.T_cam_from_obj_corrected
                        if "T_cam_from_pickup" in est.extra:
                            est.extra["T_cam_from_pickup"] = est.extra["T_cam_from_pickup"].copy()
                            est.extra["T_cam_from_pickup"][:3, 3] += shift
                    else:
                        # a rejected pose keeps only the method's pose for the record, no frame to act on
                        extra = {"T_cam_from_obj_before_cgp": est.T_cam_from_obj}
                        est = PoseEstimate(None, False, f"cgp_{res.failure}" if res.failure else "cgp_reject",
                                           est.quality, extra)
            rec = _record(inst, p.method, est, time.perf_counter() - t0 if p.record_timings else None)
            if cgp_doc is not None:
                rec["cgp"] = cgp_doc
                rec["redetect"] = cgp_doc["verdict"] == "reject"
            if fr.T_base_from_cam is not None and est.ok:
                T_base_from_obj = chain.T_base_from_obj(fr.T_base_from_cam, est.T_cam_from_obj)
                rec["T_base_from_obj"] = T_base_from_obj.tolist()
                target = est.extra.get("T_cam_from_pickup")
                frame = "obj" if target is None else "pickup"
                T_target = T_base_from_obj if target is None else chain.T_base_from_obj(fr.T_base_from_cam, target)
                rec["robot"] = {"frame": frame, **chain.control_values(T_target)}
            insts.append(rec)
            done += 1
            if progress is not None:
                progress(done)
        im = {"image_id": fr.image["id"], "file_name": fr.image["file_name"], "instances": insts}
        if fr.T_base_from_cam is not None:
            im["T_base_from_cam"] = fr.T_base_from_cam.tolist()
        images.append(im)
    return images


# -- inputs ---------------------------------------------------------------------------------------------
def _load_dataset(path: Path) -> tuple[dict, Path, Path]:
    coco_path = path / "coco.json" if path.is_dir() else path
    doc = dataset_fmt.validate_coco(read_document(coco_path), coco_path)
    return doc, coco_path.parent, coco_path


def models_of(doc: dict, folder: Path, coco_path: Path, models: dict[str, object_model.ObjectModel] | None = None
              ) -> tuple[dict[str, object_model.ObjectModel], dict[int, tuple[str, int]]]:
    """Object models by name (from `models` when given, else the dataset's objects/NAME, else a
    built-in) and, per category id, (object name, class index)."""
    models = {} if models is None else dict(models)
    cat_class: dict[int, tuple[str, int]] = {}
    for i, c in enumerate(doc["categories"]):
        name = c.get("supercategory")
        if not isinstance(name, str) or not name or Path(name).name != name:
            raise InputError("expected the object model's name", file=coco_path, field=f"categories[{i}].supercategory")
        if name not in models:
            # unknown names fall through to object_model.load's message listing the built-ins
            models[name] = object_model.load(dataset_fmt.object_folder(folder, name) or name)
        idx = next((k for k, oc in enumerate(models[name].classes) if oc.name == c["name"]), None)
        if idx is None:
            raise InputError(f"class {c['name']!r} is not a class of object {name!r} "
                             f"({', '.join(oc.name for oc in models[name].classes)})",
                             file=coco_path, field=f"categories[{i}].name")
        cat_class[c["id"]] = (name, idx)
    return models, cat_class


def _keypoints(values: list | None, k: int, offset: float, weight: Callable[[float], float]) -> np.ndarray:
    """(k,3) OpenCV-pixel keypoints from COCO [x, y, v/score]*K (COCO coords - 0.5), zeros if none."""
    out = np.zeros((k, 3))
    if values:
        a = np.asarray(values, dtype=np.float64).reshape(-1, 3)[:k]
        out[:len(a), :2] = a[:, :2] - offset
        out[:len(a), 2] = [weight(v) for v in a[:, 2]]
    return out


def _view(image: dict, frame: dataset_fmt.Frame | None, p: Any, coco_path: Path, index: int,
          frame_path: Path | None) -> View:
    dist = dataset_fmt.image_dist(image, coco_path, index)
    K = frame.K if frame is not None else image.get("K")
    if K is None:
        raise InputError("missing: estimate-pose needs the camera intrinsics K", file=coco_path,
                         field=f"images[{index}].K")
    K = np.asarray(K, dtype=np.float64)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.all(np.isfinite(K))):
        raise InputError(f"expected positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}",
                         file=frame_path or coco_path, field="K" if frame is not None else f"images[{index}].K")
    h, w = int(image["height"]), int(image["width"])
    if frame is None:
        depth = np.zeros((h, w), np.float32)
    else:
        depth = frame.depth_clean_m if p.depth == "clean" else frame.depth_m
        if depth.shape != (h, w):
            raise InputError(f"expected shape ({h}, {w}) (the image's height, width), got {depth.shape}",
                             file=frame_path, field="depth_m")
    if (NEEDS_DEPTH[p.method] or p.cgp or p.register_init != "none") and not np.any(depth > 0):
        where = f"{'depth_clean_m' if p.depth == 'clean' else 'depth_m'}"
        raise InputError(f"no valid depth (all 0): method {p.method}{' with cgp' if p.cgp else ''} needs depth",
                         file=frame_path or coco_path, field=where if frame_path else f"images[{index}].frame_file")
    return View(K=K, dist=dist, depth_m=depth)


def frame_inputs(doc: dict, folder: Path, coco_path: Path, p: Any, per_image: dict[int, list[tuple[dict, str, int]]],
            models, cat_class, robot: handeye_fmt.RobotSetup | None,
            predictions_path: Path | None = None,
            frames: dict[int, dataset_fmt.Frame] | None = None) -> Iterator[FrameInput]:
    """FrameInputs, one image at a time (frames are read lazily, or taken from `frames` by image id
    when given: simulate-pick's captures never touch the disk). per_image: image id -> [(record,
    kind "gt"/"pred", index in its list)]."""
    needs_frame = NEEDS_DEPTH[p.method] or p.cgp or p.register_init != "none"
    for index, image in enumerate(doc["images"]):
        frame, frame_path = None, None
        if frames is not None and image["id"] in frames:
            frame = frames[image["id"]]
        elif isinstance(image.get("frame_file"), str) and (folder / image["frame_file"]).is_file():
            frame_path = folder / image["frame_file"]
            frame = dataset_fmt.load_frame(frame_path)
        elif needs_frame:
            raise InputError(f"missing: method {p.method}{' with cgp' if p.cgp else ''} needs the frame's depth "
                             f"(frames/NNNNNN.npz)", file=coco_path, field=f"images[{index}].frame_file")
        view = _view(image, frame, p, coco_path, index, frame_path)
        h, w = view.shape
        insts = []
        for rec, kind, j in per_image.get(image["id"], []):
            name, cls_idx = cat_class[rec["category_id"]]
            k = len(models[name].classes[cls_idx].keypoints_obj)
            seg = rec.get("segmentation")
            src = (coco_path, f"annotations[{j}]") if kind == "gt" else (predictions_path, f"[{j}]")
            where = (src[0], f"{src[1]}.segmentation")
            mask = mask_of(seg, h, w) if seg is not None else np.zeros((h, w), bool)
            if mask.shape != (h, w):
                raise InputError(f"expected a mask of size [{h}, {w}] (the image's), got {list(mask.shape)}",
                                 file=where[0], field=where[1])
            values = rec.get("keypoints")
            if values is not None and len(values) != 3 * k:
                raise InputError(f"expected {k} keypoints (x, y, v) of class {models[name].classes[cls_idx].name!r}, "
                                 f"got {len(values) / 3:g}", file=src[0], field=f"{src[1]}.keypoints")
            failure = None
            if NEEDS_MASK[p.method] or p.cgp:
                if seg is None or not mask.any():
                    if p.empty_mask == "error":
                        raise InputError("empty mask: the method needs the instance's pixels (set empty_mask: fail "
                                         "to record such instances as failed)", file=where[0],
                                         field=where[1])
                    failure = "empty_mask"
            if kind == "gt":
                kp = _keypoints(rec.get("keypoints"), k, 0.5, lambda v: 1.0 if v > 0 else 0.0)
                inst = Instance(Observation(name, cls_idx, mask, kp, 1.0), rec["category_id"], ann_id=int(rec["id"]),
                                failure=failure)
            else:
                kp = _keypoints(rec.get("keypoints"), k, 0.5, lambda v: float(v) if v >= p.keypoint_min_score else 0.0)
                inst = Instance(Observation(name, cls_idx, mask, kp, float(rec["score"])), rec["category_id"],
                                det_index=j, bbox=list(rec["bbox"]), failure=failure)
            insts.append(inst)
        T_base_from_cam = robot.T_base_from_cam(image["id"]) if robot is not None else None
        yield FrameInput(image, view, insts, T_base_from_cam)


def gather(doc: dict, coco_path: Path, p: Any, predictions: list[dict] | None, predictions_path: Path | None,
           cat_class: dict[int, tuple[str, int]]) -> dict[int, list[tuple[dict, str, int]]]:
    """Per image id, the records to solve: ground-truth annotations (predictions None) or predictions."""
    out: dict[int, list[tuple[dict, str, int]]] = {}
    if predictions is None:
        for j, a in enumerate(doc["annotations"]):
            if p.skip_crowd and a.get("iscrowd", 0):
                continue
            visib = a.get("visib_fract")
            if visib is not None and float(visib) < p.min_visib_fract:
                continue
            out.setdefault(a["image_id"], []).append((a, "gt", j))
        return out
    image_ids = {im["id"] for im in doc["images"]}
    for j, r in enumerate(predictions):
        if r["image_id"] not in image_ids:
            raise InputError(f"image id {r['image_id']} is not in {coco_path}", file=predictions_path,
                             field=f"[{j}].image_id")
        if r["category_id"] not in cat_class:
            raise InputError(f"category id {r['category_id']} is not in {coco_path}", file=predictions_path,
                             field=f"[{j}].category_id")
        if r["score"] < p.min_score:
            continue
        out.setdefault(r["image_id"], []).append((r, "pred", j))
    return out


def run(dataset: str | Path, predictions: str | Path | None, out: str | Path, params: Any, seed: int = 0,
        handeye: str | Path | None = None, robot_poses: str | Path | None = None,
        progress: Callable[[int, int], None] | None = None) -> dict:
    """Solve every instance of `dataset` (its annotations when `predictions` is None, else the
    predictions) and write poses.json `out` (+ `<out>.meta.json`) atomically. Bad input raises
    InputError before anything is written."""
    from binpick_cli.formats.atomic import write_json
    from binpick_cli.formats.provenance import make_meta

    dataset = Path(dataset)
    doc, folder, coco_path = _load_dataset(dataset)
    models, cat_class = models_of(doc, folder, coco_path)
    preds = None
    if predictions is not None:
        if not Path(predictions).is_file():
            raise InputError("file not found", file=predictions, field="PREDICTIONS")
        preds = predictions_fmt.load(predictions)
    robot = handeye_fmt.load_setup(handeye, robot_poses)
    out = Path(out)
    if out.is_dir():
        raise InputError("output exists and is a folder", file=out, field="--out")
    per_image = gather(doc, coco_path, params, preds, Path(predictions) if predictions else None, cat_class)
    total = sum(len(v) for v in per_image.values())
    frames = frame_inputs(doc, folder, coco_path, params, per_image, models, cat_class, robot,
                     Path(predictions) if predictions else None)
    images = compute(frames, models, params, seed, (lambda n: progress(n, total)) if progress else None)
    result = {"schema": poses_fmt.SCHEMA, "schema_version": poses_fmt.SCHEMA_VERSION,
              "source": "gt" if preds is None else "predictions", "method": params.method,
              "dataset": str(dataset), "images": images}
    inputs = [coco_path] + ([folder / "objects"] if (folder / "objects").is_dir() else [])
    inputs += [Path(x) for x in (predictions, handeye, robot_poses) if x is not None]
    meta = make_meta(STAGE, params_mod.to_dict(params), seed, inputs)
    poses_fmt.validate(result, out)
    poses_fmt.validate(result, out)
    write_json(predictions_fmt.meta_path(out), meta)  # the sidecar first: poses.json is the Make target
    poses_fmt.save(out, result)
    return result
