"""PnP pose from keypoints (binpick_cli.pose.pnp): exact recovery on noise-free rendered soap
cuboids (GT keypoints from coco.json), RANSAC against corrupted keypoints, depth refinement, and
every failure reason."""

from __future__ import annotations

import json

import numpy as np
import pytest

from binpick_cli.formats import object_model
from binpick_cli.formats.dataset import load_frame
from binpick_cli.pose import pnp
from binpick_cli.pose.observation import Observation, View

# the "Done when" bar on noise-free rendered frames
MAX_T_ERR_M = 1e-4
MAX_R_ERR_DEG = 0.05


def rot_err_deg(T, G):
    dR = G[:3, :3].T @ T[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))


def t_err_m(T, G):
    return float(np.linalg.norm(T[:3, 3] - G[:3, 3]))


@pytest.fixture(scope="module")
def soap_model():
    return object_model.load("soap")


@pytest.fixture(scope="module")
def soap_instances(tmp_path_factory):
    """(view with exact depth, view with sensor depth, observation with GT keypoints, GT pose)
    per annotated soap instance of two rendered 640x480 frames."""
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("pnp") / "ds"
    render_dataset.run(out, render_dataset.Params(objects=("soap",), num_images=2, min_objects=3, max_objects=4,
                                                  image_width_px=640, image_height_px=480, workers=1,
                                                  preview_images=0), seed=0)
    coco = json.loads((out / "coco.json").read_text())
    images = {im["id"]: im for im in coco["images"]}
    frames = {}
    items = []
    for ann in coco["annotations"]:
        im = images[ann["image_id"]]
        if im["id"] not in frames:
            frames[im["id"]] = load_frame(out / im["frame_file"])
        f = frames[im["id"]]
        kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
        kp[:, :2] -= 0.5  # COCO continuous -> OpenCV pixel centres
        kp[:, 2] = (kp[:, 2] > 0).astype(np.float64)  # visible or occluded in the image: exact GT
        row = ann["npz_row"]
        obs = Observation("soap", 0, f.inst_mask == row + 1, kp)
        items.append((View(f.K, np.zeros(5), f.depth_clean_m), View(f.K, np.zeros(5), f.depth_m), obs,
                      f.T_cam_from_obj[row]))
    assert len(items) >= 6
    return items


def usable(items, min_kp=6):
    out = [it for it in items if int((it[2].keypoints_px[:, 2] > 0).sum()) >= min_kp]
    assert out
    return out


@pytest.mark.parametrize("solver,refine", [("sqpnp", True), ("sqpnp", False), ("epnp", True), ("iterative", False)])
def test_exact_recovery_on_rendered_soap(soap_instances, soap_model, solver, refine):
    for view, _, obs, G in usable(soap_instances):
        est = pnp.estimate(view, obs, soap_model, pnp.PnpParams(solver=solver, refine=refine))
        assert est.ok and est.failure is None
        assert t_err_m(est.T_cam_from_obj, G) <= MAX_T_ERR_M
        assert rot_err_deg(est.T_cam_from_obj, G) <= MAX_R_ERR_DEG
        # measured: ~1e-13 m and ~1e-6 deg (arccos rounding); a margin, not the bar
        assert t_err_m(est.T_cam_from_obj, G) < 1e-9
        assert rot_err_deg(est.T_cam_from_obj, G) < 1e-4
        n = int((obs.keypoints_px[:, 2] > 0).sum())
        assert est.quality["num_keypoints"] == n and est.quality["num_inliers"] == n
        assert est.quality["reprojection_rms_px"] < 1e-8


def test_ransac_recovers_with_two_corrupted_keypoints(soap_instances, soap_model):
    for view, _, obs, G in usable(soap_instances, 8):
        kp = obs.keypoints_px.copy()
        kp[0, :2] += (30.0, -20.0)
        kp[5, :2] += (-25.0, 40.0)
        bad = Observation(obs.object_name, 0, obs.mask, kp)
        est = pnp.estimate(view, bad, soap_model, pnp.PnpParams(ransac=True))
        assert est.ok
        assert t_err_m(est.T_cam_from_obj, G) <= MAX_T_ERR_M
        assert rot_err_deg(est.T_cam_from_obj, G) <= MAX_R_ERR_DEG
        assert est.quality["num_inliers"] == est.quality["num_keypoints"] - 2
        # without RANSAC the outliers spoil the fit, and that is reported, not returned as a pose
        plain = pnp.estimate(view, bad, soap_model, pnp.PnpParams())
        assert not plain.ok and plain.failure == "high_reprojection_error" and plain.T_cam_from_obj is None
        assert plain.quality["reprojection_rms_px"] > 5


def test_ransac_is_deterministic(soap_instances, soap_model):
    view, _, obs, _ = usable(soap_instances, 8)[0]
    kp = obs.keypoints_px.copy()
    kp[2, :2] += (15.0, 15.0)
    bad = Observation(obs.object_name, 0, obs.mask, kp)
    a = pnp.estimate(view, bad, soap_model, pnp.PnpParams(ransac=True))
    b = pnp.estimate(view, bad, soap_model, pnp.PnpParams(ransac=True))
    assert np.array_equal(a.T_cam_from_obj, b.T_cam_from_obj) and a.quality == b.quality


def test_weights_select_keypoints(soap_instances, soap_model):
    view, _, obs, G = usable(soap_instances, 9)[0]
    kp = obs.keypoints_px.copy()
    kp[:, 2] = [0.9, 0.9, 0.9, 0.9, 0.2, 0.9, 0.9, 0.3, 0.5]
    kp[4, :2] += 50.0  # low-score keypoints are wrong: they must be ignored
    kp[7, :2] -= 50.0
    est = pnp.estimate(view, Observation("soap", 0, obs.mask, kp), soap_model, pnp.PnpParams(min_keypoint_weight=0.3))
    assert est.ok and est.quality["num_keypoints"] == 7
    assert t_err_m(est.T_cam_from_obj, G) < 1e-9
    kp[:, 2] = [0.9, 0.9, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    est = pnp.estimate(view, Observation("soap", 0, obs.mask, kp), soap_model, pnp.PnpParams())
    assert not est.ok and est.failure == "too_few_keypoints" and est.T_cam_from_obj is None
    assert est.quality["num_keypoints"] == 3
    kp[:, 2] = 1.0
    kp[0, 0] = np.nan  # a non-finite keypoint is not usable either
    est = pnp.estimate(view, Observation("soap", 0, obs.mask, kp), soap_model, pnp.PnpParams(min_keypoints=9))
    assert est.failure == "too_few_keypoints"


def test_keypoint_count_mismatch_is_an_error(soap_instances, soap_model):
    view, _, obs, _ = soap_instances[0]
    with pytest.raises(ValueError, match="keypoints"):
        pnp.estimate(view, Observation("soap", 0, obs.mask, obs.keypoints_px[:4]), soap_model, pnp.PnpParams())


def _synthetic(points_obj, T, K, dist=np.zeros(5)):
    import cv2

    rvec = cv2.Rodrigues(T[:3, :3])[0]
    uv = cv2.projectPoints(points_obj.reshape(-1, 1, 3), rvec, T[:3, 3].copy(), K, dist)[0].reshape(-1, 2)
    return np.concatenate([uv, np.ones((len(uv), 1))], axis=1)


def _pose(rvec, t):
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = t
    return T


K640 = np.array([[611.0, 0.0, 321.5], [0.0, 611.3, 240.9], [0.0, 0.0, 1.0]])


def test_ippe_on_coplanar_face_corners_and_refusal_otherwise(soap_model):
    usb = object_model.load("usb_pack")
    G = _pose([0.3, -0.2, 0.1], [0.03, -0.02, 0.45])
    for ci in range(2):
        kp = _synthetic(usb.classes[ci].keypoints_obj, G, K640)
        view = View(K640, np.zeros(5), np.zeros((480, 640), np.float32))
        obs = Observation("usb_pack", ci, np.zeros((480, 640), bool), kp)
        for solver in ("ippe", "sqpnp", "iterative"):
            est = pnp.estimate(view, obs, usb, pnp.PnpParams(solver=solver))
            assert est.ok, solver
            assert t_err_m(est.T_cam_from_obj, G) < 1e-8 and rot_err_deg(est.T_cam_from_obj, G) < 1e-4
    kp = _synthetic(soap_model.classes[0].keypoints_obj, G, K640)
    est = pnp.estimate(View(K640, np.zeros(5), np.zeros((480, 640), np.float32)),
                       Observation("soap", 0, np.zeros((480, 640), bool), kp), soap_model, pnp.PnpParams(solver="ippe"))
    assert not est.ok and est.failure == "keypoints_not_coplanar"


def test_lens_distortion_is_used(soap_model):
    dist = np.array([-0.12, 0.05, 0.001, -0.0008, 0.0])
    G = _pose([2.0, 0.4, -0.3], [-0.08, 0.06, 0.6])
    kp = _synthetic(soap_model.classes[0].keypoints_obj, G, K640, dist)
    obs = Observation("soap", 0, np.zeros((480, 640), bool), kp)
    est = pnp.estimate(View(K640, dist, np.zeros((480, 640), np.float32)), obs, soap_model, pnp.PnpParams())
    assert est.ok and t_err_m(est.T_cam_from_obj, G) < 1e-9 and rot_err_deg(est.T_cam_from_obj, G) < 1e-4
    # ignoring the distortion gives a visibly wrong pose
    est0 = pnp.estimate(View(K640, np.zeros(5), np.zeros((480, 640), np.float32)), obs, soap_model,
                        pnp.PnpParams(max_reprojection_rms_px=100))
    assert t_err_m(est0.T_cam_from_obj, G) > 1e-3


def test_behind_camera_and_solver_failures(soap_model, monkeypatch):
    import cv2

    G = _pose([0.1, 0.2, 0.3], [0.0, 0.0, 0.5])
    kp = _synthetic(soap_model.classes[0].keypoints_obj, G, K640)
    view = View(K640, np.zeros(5), np.zeros((480, 640), np.float32))
    obs = Observation("soap", 0, np.zeros((480, 640), bool), kp)
    # a solver answer behind the camera is refused
    monkeypatch.setattr(pnp, "_solve", lambda *a: (np.zeros((3, 1)), np.array([[0.0], [0.0], [-0.5]])))
    est = pnp.estimate(view, obs, soap_model, pnp.PnpParams(refine=False))
    assert not est.ok and est.failure == "behind_camera" and est.T_cam_from_obj is None
    monkeypatch.undo()

    def boom(*a, **k):
        raise cv2.error("synthetic failure")

    monkeypatch.setattr(cv2, "solvePnP", boom)
    monkeypatch.setattr(cv2, "solvePnPRansac", boom)
    for p in (pnp.PnpParams(), pnp.PnpParams(ransac=True)):
        est = pnp.estimate(view, obs, soap_model, p)
        assert not est.ok and est.failure == "pnp_failed" and est.T_cam_from_obj is None


def test_inconsistent_keypoints_never_give_a_pose(soap_model):
    # the image of the points mirrored through the camera centre (an object behind the camera):
    # no rigid pose in front of the camera explains it
    G = _pose([0.1, 0.2, 0.3], [0.0, 0.0, 0.5])
    pts = soap_model.classes[0].keypoints_obj @ G[:3, :3].T + G[:3, 3]
    uvw = pts @ K640.T
    kp = np.concatenate([uvw[:, :2] / uvw[:, 2:], np.ones((len(pts), 1))], axis=1)
    kp[:4, :2] = 2 * kp[8, :2] - kp[:4, :2]  # front face mirrored about the centre keypoint
    view = View(K640, np.zeros(5), np.zeros((480, 640), np.float32))
    for p in (pnp.PnpParams(), pnp.PnpParams(solver="epnp"), pnp.PnpParams(solver="iterative")):
        est = pnp.estimate(view, Observation("soap", 0, np.zeros((480, 640), bool), kp), soap_model, p)
        assert not est.ok and est.T_cam_from_obj is None
        assert est.failure in ("high_reprojection_error", "behind_camera", "pnp_failed")


def test_depth_refine(soap_instances, soap_model):
    rng = np.random.default_rng(0)
    before, after = [], []
    for view, sensor_view, obs, G in usable(soap_instances):
        # exact keypoints: depth refinement keeps the exact pose (float32 ray casting)
        est = pnp.estimate(view, obs, soap_model, pnp.PnpParams(depth_refine=True))
        assert est.ok and est.quality["depth_refine_points"] > 1000
        assert t_err_m(est.T_cam_from_obj, G) < 1e-5
        # noisy keypoints (1 px): the error along the viewing ray dominates; sensor depth fixes it
        kp = obs.keypoints_px.copy()
        kp[:, :2] += rng.normal(0.0, 1.0, (len(kp), 2))
        noisy = Observation("soap", 0, obs.mask, kp)
        e0 = pnp.estimate(sensor_view, noisy, soap_model, pnp.PnpParams())
        e1 = pnp.estimate(sensor_view, noisy, soap_model, pnp.PnpParams(depth_refine=True))
        before.append(t_err_m(e0.T_cam_from_obj, G))
        after.append(t_err_m(e1.T_cam_from_obj, G))
        # rotation and the origin's viewing ray are kept
        assert np.array_equal(e1.T_cam_from_obj[:3, :3], e0.T_cam_from_obj[:3, :3])
        ray0 = e0.T_cam_from_obj[:3, 3] / np.linalg.norm(e0.T_cam_from_obj[:3, 3])
        ray1 = e1.T_cam_from_obj[:3, 3] / np.linalg.norm(e1.T_cam_from_obj[:3, 3])
        assert np.allclose(ray0, ray1, atol=1e-12)
        assert e1.quality["reprojection_rms_px"] == e0.quality["reprojection_rms_px"]
    # measured: 1.2-15.7 mm before, 0.4-0.65 mm after
    assert max(after) < 1e-3 and np.mean(after) < 0.5 * np.mean(before)


def test_depth_refine_without_depth_keeps_the_pnp_pose(soap_instances, soap_model):
    view, _, obs, G = usable(soap_instances)[0]
    empty = View(view.K, view.dist, np.zeros_like(view.depth_m))
    est = pnp.estimate(empty, obs, soap_model, pnp.PnpParams(depth_refine=True))
    assert est.ok and est.quality["depth_refine_points"] == 0 and est.quality["depth_refine_shift_m"] == 0.0
    assert t_err_m(est.T_cam_from_obj, G) < 1e-9


@pytest.mark.parametrize("kw,field", [({"solver": "p3p"}, "solver"), ({"min_keypoints": 3}, "min_keypoints"),
                                      ({"ransac_confidence": 1.0}, "ransac_confidence"),
                                      ({"ransac_reprojection_px": 0}, "ransac_reprojection_px"),
                                      ({"max_reprojection_rms_px": -1}, "max_reprojection_rms_px")])
def test_params_validation(kw, field):
    with pytest.raises(ValueError, match=field):
        pnp.PnpParams(**kw)
