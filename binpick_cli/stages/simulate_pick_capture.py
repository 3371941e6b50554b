"""simulate-pick's capture and the perception and planning chain on it, in memory (a stage module:
it runs estimate-pose, rank-grasps and infer, which sim/ may not import).

capture(): the camera renders the world (RGB, clean depth, body ids); the renderer's ground truth
gives the annotations of the frame exactly as render-dataset writes them (render/annotate.py), and
the sensor model of render-dataset makes the depth noisy. The camera pose the planner is given is the
*believed* one (from a hand-eye calibration, with its error); the image itself is rendered from the
true pose, so a calibration error moves every grasp as on a real cell.

plan(): the frame's instances (the ground truth for `oracle` perception, the network's predictions
for `model`) go through estimate-pose and rank-grasps exactly as their file-level stages run them
(stages.estimate_pose.frame_inputs / compute, stages.rank_grasps.frame_inputs / compute_frame),
with the capture's frame handed over in memory instead of an npz file.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from binpick_cli.formats import bin as bin_fmt
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import object_model
from binpick_cli.formats import poses as poses_fmt
from binpick_cli.geometry import transforms

SOURCE = Path("<simulate-pick capture>")  # stands in for a coco.json path in messages


@dataclasses.dataclass
class Capture:
    """One rendered frame. rows_body: the world body id of each npz row (instance row i <-> body)."""

    image: dict  # COCO image record; its T_world_from_cam is the believed camera pose
    rgb: np.ndarray  # (H,W,3) uint8
    frame: dataset_fmt.Frame
    annotations: list[dict]  # ground truth, as render-dataset's coco.json has them
    rows_body: list[int]


@dataclasses.dataclass
class Plan:
    """What perception and planning made of a capture: the poses.json and grasps.json image records,
    the ranked candidates, and wall seconds of each part."""

    poses_image: dict
    grasps_image: dict
    perception_s: float
    planning_s: float
    num_instances: int
    num_poses_ok: int
    predictions: list[dict] | None = None  # the network's COCO results (perception model)


def capture(world, models: list[object_model.ObjectModel], cat_ids: dict, K: np.ndarray, width_px: int,
            height_px: int, T_world_from_cam_true: np.ndarray, T_world_from_cam_believed: np.ndarray,
            image_id: int, rd_params: Any, camera, rng: np.random.Generator) -> Capture:
    """Render and annotate the world from the true camera pose (rd_params: render_dataset.Params for
    the depth noise, visibility and near/far settings; camera: its formats.camera.Camera)."""
    from binpick_cli.render import annotate, sensor
    from binpick_cli.stages import render_dataset

    rgb, depth_clean, body_seg = world.render(K, T_world_from_cam_true, width_px, height_px, rd_params.near_m,
                                              rd_params.far_m)
    T_cam_from_world = transforms.invert(T_world_from_cam_true)
    instances = [annotate.Instance(b.model_index, T_cam_from_world @ world.T_world_from_obj(b)) for b in world.bodies]
    inst_mask = world.instance_mask(body_seg)  # robot links and the intruder are background, as the bin
    arrays, anns = annotate.annotate(models, cat_ids, instances, inst_mask, depth_clean, K, image_id,
                                     rd_params.min_visib_fract, rd_params.low_visibility, rd_params.kpt_occlusion_tol_m)
    depth = sensor.noisy_depth(depth_clean, K, render_dataset.depth_noise(rd_params, camera), rng)
    frame = dataset_fmt.Frame(depth_m=depth, depth_clean_m=depth_clean, inst_mask=inst_mask, K=K,
                              T_world_from_cam=T_world_from_cam_believed, **arrays)
    image = {"id": image_id, "file_name": f"rgb/{image_id:06d}.png", "width": width_px, "height": height_px,
             "K": K.tolist(), "T_world_from_cam": T_world_from_cam_believed.tolist()}
    return Capture(image, rgb, frame, anns, [b.body_id for b in world.bodies])


def categories_match(model_categories: list[dict], categories: list[dict]) -> list[str]:
    """How the network's categories differ from the scene's (each id with its name, both ways: a
    model of fewer classes would never see some parts): empty when they are the same."""
    mine = {c["id"]: c["name"] for c in model_categories}
    scene = {c["id"]: c["name"] for c in categories}
    out = [f"{i} {n} (not in the scene)" for i, n in mine.items() if scene.get(i) != n]
    return out + [f"{i} {n} (not in the model)" for i, n in scene.items() if mine.get(i) != n]


def predict(net, infer_params, cap: Capture) -> list[dict]:
    """COCO results of the network on the capture's RGB image (stages.infer)."""
    from binpick_cli.stages import infer

    dets, _ = infer.compute(net, [cap.rgb], infer_params)
    return infer.to_results(dets[0], cap.image["id"], net.categories)


def plan(cap: Capture, categories: list[dict], models: dict[str, object_model.ObjectModel], pose_params: Any,
         grasp_params: Any, gripper, bin_: bin_fmt.Bin, T_base_from_cam: np.ndarray, seed: int,
         net=None, infer_params=None) -> Plan:
    """Perception (the network when `net` is given, else the ground truth) -> estimate-pose ->
    rank-grasps on one capture; grasps get T_base_from_grasp through the believed T_base_from_cam."""
    from binpick_cli.stages import estimate_pose, rank_grasps

    t0 = time.perf_counter()
    coco = {**dataset_fmt.empty_coco(categories), "images": [cap.image], "annotations": cap.annotations,
            "bin": bin_fmt.to_doc(bin_)}
    preds = predict(net, infer_params, cap) if net is not None else None
    models, cat_class = estimate_pose.models_of(coco, SOURCE.parent, SOURCE, models)
    per_image = estimate_pose.gather(coco, SOURCE, pose_params, preds, SOURCE if preds is not None else None, cat_class)
    frames = {cap.image["id"]: cap.frame}
    pose_inputs = list(estimate_pose.frame_inputs(coco, SOURCE.parent, SOURCE, pose_params, per_image, models, cat_class,
                                                  None, SOURCE if preds is not None else None, frames=frames))
    for fr in pose_inputs:
        fr.T_base_from_cam = T_base_from_cam
    images = estimate_pose.compute(pose_inputs, models, pose_params, seed)
    poses_doc = {"schema": poses_fmt.SCHEMA, "schema_version": poses_fmt.SCHEMA_VERSION,
                 "source": "gt" if preds is None else "predictions", "method": pose_params.method, "images": images}
    t1 = time.perf_counter()
    (fr,) = rank_grasps.frame_inputs(coco, SOURCE.parent, SOURCE, poses_doc, SOURCE, preds, SOURCE, grasp_params, bin_,
                                     "bin", None, frames=frames, models=models)
    fr.T_base_from_cam = T_base_from_cam
    grasps_image, _ = rank_grasps.compute_frame(fr, gripper, grasp_params, seed)
    t2 = time.perf_counter()
    insts = images[0]["instances"] if images else []
    return Plan(images[0] if images else {"instances": []}, grasps_image, t1 - t0, t2 - t1, len(insts),
                sum(bool(i["ok"]) for i in insts), preds)


def body_of(cap: Capture, instance: dict | None, predictions: list[dict] | None) -> int | None:
    """The world body a grasp's instance (grasps.json `instance`) is: through its annotation id
    (ground truth), or for a prediction the part most of whose visible pixels its mask covers."""
    from binpick_cli.formats.label_set import mask_of

    if not instance:
        return None
    if instance.get("ann_id") is not None:
        rows = np.flatnonzero(cap.frame.ann_ids == instance["ann_id"])
        return cap.rows_body[int(rows[0])] if len(rows) else None
    d = instance.get("det_index")
    if predictions is None or d is None or not 0 <= d < len(predictions):
        return None
    h, w = cap.frame.inst_mask.shape
    values = cap.frame.inst_mask[mask_of(predictions[d]["segmentation"], h, w).astype(bool)]
    values = values[values > 0]
    if not len(values):
        return None
    return cap.rows_body[int(np.bincount(values).argmax()) - 1]
