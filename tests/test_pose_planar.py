"""planar-keypoints (paper 000 §2.4): exact poses from ground-truth keypoints on noise-free rendered
frames, robust plane fitting, the eq. 6-9 frame, and failure reasons instead of made-up poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import object_model
from binpick_cli.formats.label_set import mask_of
from binpick_cli.geometry import rotations, transforms
from binpick_cli.pose import planar
from binpick_cli.pose.observation import Observation, View


def _instances(ds, clean=True):
    """(view, observation, GT T_cam_from_obj, annotation) for every non-crowd annotation."""
    coco = json.loads((ds / "coco.json").read_text())
    model = object_model.load(ds / "objects" / "usb_pack")
    cats = {c["id"]: c for c in coco["categories"]}
    names = [c.name for c in model.classes]
    out = []
    for im in coco["images"]:
        fr = dataset_fmt.load_frame(ds / im["frame_file"])
        view = View(fr.K, np.zeros(5), fr.depth_clean_m if clean else fr.depth_m)
        for a in coco["annotations"]:
            if a["image_id"] != im["id"] or a["iscrowd"]:
                continue
            kp = np.asarray(a["keypoints"], float).reshape(-1, 3)
            kp[:, :2] -= 0.5  # COCO continuous -> OpenCV pixel centres
            kp[:, 2] = kp[:, 2] > 0
            obs = Observation("usb_pack", names.index(cats[a["category_id"]]["name"]),
                              mask_of(a["segmentation"], im["height"], im["width"]), kp)
            out.append((view, obs, np.asarray(a["T_cam_from_obj"]), a))
    return model, out


def _errors(T, T_gt):
    dR = T[:3, :3].T @ T_gt[:3, :3]
    return np.degrees(rotations.angle_between_rad(np.eye(3), dR)), np.linalg.norm(T[:3, 3] - T_gt[:3, 3])


def test_exact_recovery_on_noise_free_frames(pose_usb_dataset):
    model, insts = _instances(pose_usb_dataset)
    solved = 0
    for view, obs, T_gt, a in insts:
        if a["visib_fract"] < 0.9 or a["num_keypoints"] < 4:
            continue
        est = planar.estimate(view, obs, model, planar.PlanarParams())
        assert est.ok, (a["id"], est.failure)
        deg, m = _errors(est.T_cam_from_obj, T_gt)
        assert deg <= 0.05 and m <= 1e-4, (a["id"], deg, m)
        assert est.quality["plane_rms_m"] < 1e-5 and est.quality["keypoint_fit_rms_m"] < 1e-5
        # T_cam_from_pickup: the eq. 5 frame at the keypoints' centroid on the visible face
        pick = est.extra["T_cam_from_pickup"]
        corners = transforms.apply(T_gt, model.classes[obs.class_index].keypoints_obj)
        assert np.allclose(pick[:3, 3], corners.mean(0), atol=1e-4)
        assert pick[:3, 2] @ pick[:3, 3] < 0  # u_z, the face normal, points towards the camera
        solved += 1
    assert solved >= 4


def test_sensor_depth_stays_within_the_paper_bar(pose_usb_dataset):
    model, insts = _instances(pose_usb_dataset, clean=False)
    errs = [_errors(planar.estimate(v, o, model, planar.PlanarParams()).T_cam_from_obj, T)
            for v, o, T, a in insts if a["visib_fract"] > 0.9 and a["num_keypoints"] == 4]
    deg, m = np.median(np.array(errs), axis=0)
    assert deg < 1.0 and m < 0.002  # paper 000 got about 3 degrees and 3.5 mm


def test_edge_frame_is_eqs_6_to_9():
    P = np.array([[0.0, 0, 1], [2, 0, 1], [2, 1, 1], [0, 1.5, 1]])
    T = planar.edge_frame(P)
    assert np.allclose(T[:3, :3], np.eye(3)) and np.allclose(T[:3, 3], P.mean(0))
    with pytest.raises(ValueError):
        planar.edge_frame(np.array([[0.0, 0, 0], [1, 0, 0], [3, 0, 0], [2, 0, 0]]))


def test_fit_plane_ignores_outliers_and_orients_normal_to_camera():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.05, 0.05, (500, 2))
    pts = np.c_[xy, 0.6 + 0.2 * xy[:, 0]]  # a tilted plane 0.6 m away
    pts[:100, 2] += rng.uniform(0.01, 0.05, 100)  # 20 % of points off the plane (a neighbour, the side faces)
    n, d, inliers, rms = planar.fit_plane(pts, planar.PlanarParams(), seed=0)
    expected = np.array([0.2, 0.0, -1.0]) / np.linalg.norm([0.2, 0.0, -1.0])
    assert np.allclose(n, expected, atol=1e-9) and d > 0 and rms < 1e-9
    assert not inliers[:100].any() and inliers[100:].all()


def test_missing_keypoints_still_exact_while_two_are_left(pose_usb_dataset):
    model, insts = _instances(pose_usb_dataset)
    view, obs, T_gt, _ = next(i for i in insts if i[3]["visib_fract"] > 0.9 and i[3]["num_keypoints"] == 4)
    kp = obs.keypoints_px.copy()
    kp[2, 2] = 0
    est = planar.estimate(view, Observation(obs.object_name, obs.class_index, obs.mask, kp), model, planar.PlanarParams())
    deg, m = _errors(est.T_cam_from_obj, T_gt)
    assert est.ok and deg < 0.05 and m < 1e-4
    kp[1, 2] = 0  # P2 missing too: P1, P4 and the plane's normal still fix the pose
    est = planar.estimate(view, Observation(obs.object_name, obs.class_index, obs.mask, kp), model, planar.PlanarParams())
    deg, m = _errors(est.T_cam_from_obj, T_gt)
    assert est.ok and deg < 0.05 and m < 1e-4 and est.extra["keypoint_frame"] == "all"
    kp[0, 2] = 0  # one keypoint: a failure, not a made-up pose
    est = planar.estimate(view, Observation(obs.object_name, obs.class_index, obs.mask, kp), model, planar.PlanarParams())
    assert not est.ok and est.failure == "missing_keypoints" and est.T_cam_from_obj is None
    kp[0, 2] = 1
    # P4 missing: eqs. 6-9 cannot be used, the least-squares fit of the three left is still exact
    kp[1, 2] = kp[2, 2] = 1
    kp[3, 2] = 0
    for frame in ("edges", "all"):
        est = planar.estimate(view, Observation(obs.object_name, obs.class_index, obs.mask, kp), model,
                              planar.PlanarParams(frame=frame))
        deg, m = _errors(est.T_cam_from_obj, T_gt)
        assert est.ok and deg < 0.05 and m < 1e-4 and est.extra["keypoint_frame"] == "all"


def test_empty_mask_and_no_depth_are_failures_not_poses(pose_usb_dataset):
    model, insts = _instances(pose_usb_dataset)
    view, obs, _, _ = insts[0]
    empty = Observation(obs.object_name, obs.class_index, np.zeros_like(obs.mask), obs.keypoints_px)
    est = planar.estimate(view, empty, model, planar.PlanarParams())
    assert not est.ok and est.failure == "too_few_points"
    flat = View(view.K, view.dist, np.zeros_like(view.depth_m))
    assert planar.estimate(flat, obs, model, planar.PlanarParams()).failure == "too_few_points"


def test_three_keypoint_class_and_view_normal_orientation(pose_usb_dataset):
    """A class with three keypoints solves by the least-squares path (no index past the third), and
    the face normal comes from the class's view normal, so a model whose corners wind the other way
    still gives the right pose, not one turned by half a turn."""
    import dataclasses

    model, insts = _instances(pose_usb_dataset)
    view, obs, T_gt, _ = next(i for i in insts if i[3]["visib_fract"] > 0.9 and i[3]["num_keypoints"] == 4)
    cls = model.classes[obs.class_index]
    for order in ([0, 1, 2], [2, 1, 0]):  # as given, and wound the other way
        three = dataclasses.replace(cls, keypoint_names=tuple(cls.keypoint_names[i] for i in order),
                                    keypoints_obj=cls.keypoints_obj[order])
        classes = list(model.classes)
        classes[obs.class_index] = three
        m3 = dataclasses.replace(model, classes=tuple(classes))
        o3 = Observation(obs.object_name, obs.class_index, obs.mask, obs.keypoints_px[order])
        for frame in ("edges", "all"):
            est = planar.estimate(view, o3, m3, planar.PlanarParams(frame=frame))
            deg, m = _errors(est.T_cam_from_obj, T_gt)
            assert est.ok and deg < 0.05 and m < 1e-4, (order, frame, deg, m)
