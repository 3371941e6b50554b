"""PCA frame and PCA pose (binpick_cli.pose.pca, paper 003 eq. 13): exact frames on analytic point
sets, the sign convention, area weighting, and the pose of a flat usb_pack on a noise-free top view."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from binpick_cli.formats import object_model
from binpick_cli.formats.dataset import load_frame
from binpick_cli.pose import pca
from binpick_cli.pose.observation import Observation, View, instance_points

K640 = np.array([[611.0, 0.0, 321.5], [0.0, 611.3, 240.9], [0.0, 0.0, 1.0]])


def rotation(rvec):
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def grid(n=(21, 11, 3), h=(0.005, 0.005, 0.004)):
    """Anisotropic grid centred on 0: covariance diag((n^2 - 1) h^2 / 12) in its own frame."""
    axes = [(np.arange(k) - (k - 1) / 2) * s for k, s in zip(n, h)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    var = np.array([(k * k - 1) * s * s / 12 for k, s in zip(n, h)])
    return pts, var


def expected_axes(R, c):
    """The documented sign convention applied to the columns of R (largest, middle, smallest)."""
    x, z = R[:, 0].copy(), R[:, 2].copy()
    if np.dot(z, -c) < 0:
        z = -z
    if x[0] < 0:
        x = -x
    return x, np.cross(z, x), z


@pytest.mark.parametrize("rvec,t", [([0.3, -0.7, 0.2], [0.05, -0.02, 0.6]), ([2.5, 0.1, -1.0], [-0.1, 0.08, 0.4]),
                                    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.5])])
def test_exact_frame_of_a_rotated_grid(rvec, t):
    local, var = grid()
    R = rotation(rvec)
    pts = local @ R.T + t
    T, ev = pca.frame(pts)
    assert np.allclose(T[:3, 3], t, atol=1e-12)
    assert np.allclose(ev, var, rtol=1e-9, atol=0)
    x, y, z = expected_axes(R, np.asarray(t, dtype=np.float64))
    assert np.allclose(T[:3, 0], x, atol=1e-9)
    assert np.allclose(T[:3, 1], y, atol=1e-9)
    assert np.allclose(T[:3, 2], z, atol=1e-9)
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-12
    assert np.array_equal(T[3], [0, 0, 0, 1])


def test_sign_convention_under_all_axis_flips():
    local, _ = grid()
    R0 = rotation([0.4, 0.9, -0.3])
    t = np.array([0.03, 0.01, 0.55])
    frames = []
    for signs in itertools.product((1.0, -1.0), repeat=3):
        R = R0 @ np.diag(signs)  # the same point set described by a flipped (possibly left-handed) frame
        pts = local @ R.T + t
        T, _ = pca.frame(pts[::-1] if signs[0] < 0 else pts)  # point order must not matter either
        frames.append(T)
        assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-12
        assert np.allclose(np.cross(T[:3, 2], T[:3, 0]), T[:3, 1], atol=1e-12)  # y = z x x
        assert np.dot(T[:3, 2], -T[:3, 3]) > 0  # z towards the camera
        assert T[0, 0] > 0  # x along + camera x
    for T in frames[1:]:
        assert np.allclose(T, frames[0], atol=1e-9)


def test_tie_breaks_when_axes_are_perpendicular_to_the_references():
    local, _ = grid()
    # long axis along camera y (no camera-x component): x points along + camera y
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T, _ = pca.frame(local @ R.T + [0.0, 0.0, 0.5])
    assert np.allclose(T[:3, 0], [0, 1, 0], atol=1e-12) and np.allclose(T[:3, 2], [0, 0, -1], atol=1e-12)
    # a part seen edge-on (normal along camera x, perpendicular to the viewing ray of its
    # centroid): z points along - camera x
    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    T, _ = pca.frame(local @ R.T + [0.0, 0.0, 0.5])
    assert np.allclose(T[:3, 2], [-1, 0, 0], atol=1e-12)
    assert np.allclose(T[:3, 0], [0, 1, 0], atol=1e-12)
    assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-12


def test_weights_equal_repeated_points():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(40, 3)) * [0.05, 0.02, 0.005] + [0, 0, 0.5]
    reps = rng.integers(1, 4, size=40)
    Tw, ew = pca.frame(pts, reps.astype(float))
    Tr, er = pca.frame(np.repeat(pts, reps, axis=0))
    assert np.allclose(Tw, Tr, atol=1e-12) and np.allclose(ew, er, rtol=1e-10)


def test_frame_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 3"):
        pca.frame(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="weight"):
        pca.frame(np.eye(3), [1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="weight"):
        pca.frame(np.eye(3), [1.0, 1.0])


def _plane_through_pixel_corners(u, v, n, c):
    rays = np.array([[(uu - K640[0, 2]) / K640[0, 0], (vv - K640[1, 2]) / K640[1, 1], 1.0]
                     for uu, vv in ((u - .5, v - .5), (u + .5, v - .5), (u + .5, v + .5), (u - .5, v + .5))])
    P = rays * ((c @ n) / (rays @ n))[:, None]
    return 0.5 * np.linalg.norm(np.cross(P[2] - P[0], P[3] - P[1]))


def test_pixel_area_is_the_surface_footprint():
    """z^2 / (fx fy |n . (x', y', 1)|) against the quadrilateral cut from the plane by the pixel's
    corner rays, on and off axis, for several tilts."""
    for tilt_deg, (u, v) in itertools.product((0.0, 30.0, 60.0), ((321.5, 240.9), (20.0, 15.0), (630.0, 470.0))):
        th = np.radians(tilt_deg)
        n = np.array([0.0, np.sin(th), -np.cos(th)])
        c = np.array([0.0, 0.0, 0.5])
        ray = np.array([[(u - K640[0, 2]) / K640[0, 0], (v - K640[1, 2]) / K640[1, 1], 1.0]])
        p = ray * ((c @ n) / (ray @ n))
        area = pca.pixel_area_m2(K640, p, ray, n)[0]
        assert area == pytest.approx(_plane_through_pixel_corners(u, v, n, c), rel=1e-4)


def _tilted_rect_view(tilt_deg, centre, a=0.1, b=0.06):
    th = np.radians(tilt_deg)
    R = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    n, c = R[:, 2], np.asarray(centre, dtype=np.float64)
    rows, cols = np.mgrid[0:480, 0:640]
    d = np.stack([(cols - K640[0, 2]) / K640[0, 0], (rows - K640[1, 2]) / K640[1, 1], np.ones(cols.shape)], -1)
    P = d * ((c @ n) / (d @ n))[..., None]
    loc = (P - c) @ R
    inside = (np.abs(loc[..., 0]) <= a / 2) & (np.abs(loc[..., 1]) <= b / 2)
    return View(K640, np.zeros(5), np.where(inside, P[..., 2], 0.0)), inside, R, c


@pytest.mark.parametrize("tilt_deg", [30.0, 50.0, 60.0])
def test_area_weighting_removes_the_perspective_bias(tilt_deg):
    view, mask, R, c = _tilted_rect_view(tilt_deg, (0.0, 0.0, 0.5))
    pts, _, rays = instance_points(view, mask)
    T0, _ = pca.frame(pts)
    T1, _ = pca.frame(pts, pca.pixel_area_m2(K640, pts, rays, R[:, 2]))
    e0, e1 = np.linalg.norm(T0[:3, 3] - c), np.linalg.norm(T1[:3, 3] - c)
    # measured: 0.85-1.5 mm unweighted (the near half covers more pixels), 0.03-0.22 mm weighted
    assert e0 > 5e-4 and e1 < 2.5e-4 and e1 < 0.25 * e0


# --- rendered usb_pack -------------------------------------------------------------------------


def sym_err(model, T, G):
    """(rotation deg, translation m) of the best ground truth over {I} + discrete symmetries."""
    best = None
    for S in [np.eye(4), *model.symmetries_discrete]:
        Gs = G @ S
        dR = Gs[:3, :3].T @ T[:3, :3]
        ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        dt = float(np.linalg.norm(Gs[:3, 3] - T[:3, 3]))
        if best is None or ang < best[0]:
            best = (ang, dt)
    return best


@pytest.fixture(scope="module")
def usb():
    return object_model.load("usb_pack")


@pytest.fixture(scope="module")
def flat_usb_frames(tmp_path_factory):
    """Top views (camera 0.5 m, no tilt) of one usb_pack. Seed 0 of this render has the pack
    leaning on its long edge against the bin wall (normal perpendicular to the view), so the flat
    seeds 3 (front side up) and 1 (back side up) are used."""
    root = tmp_path_factory.mktemp("pca")
    return {seed: _render_flat(root / f"s{seed}", seed, 640, 480) for seed in (3, 1)}


def _render_flat(out, seed: int, width_px: int, height_px: int):
    """The frame of one usb_pack seen straight from above at 0.5 m."""
    from binpick_cli.stages import render_dataset

    render_dataset.run(out, render_dataset.Params(
        objects=("usb_pack",), num_images=1, min_objects=1, max_objects=1, image_width_px=width_px,
        image_height_px=height_px, camera_tilt_deg=(0, 0), camera_height_m=(0.5, 0.5), workers=1, preview_images=0),
        seed=seed)
    return load_frame(out / "frames" / "000000.npz")


def _obs(frame, model):
    cls = [c.name for c in model.classes].index(str(frame.class_names[0]))
    return Observation("usb_pack", cls, frame.inst_mask == 1, np.zeros((4, 3)))


def test_rendered_flat_usb_pack(flat_usb_frames, usb):
    for seed, f in flat_usb_frames.items():
        G = f.T_cam_from_obj[0]
        assert abs(G[2, 2]) > 0.999  # lying flat: the pack's normal is the viewing direction
        view = View(f.K, np.zeros(5), f.depth_clean_m)
        obs = _obs(f, usb)
        est = pca.estimate(view, obs, usb, pca.PcaParams(outlier_mad=3.0))
        assert est.ok
        ang, dt = sym_err(usb, est.T_cam_from_obj, G)
        # measured 0.025 / 0.063 deg and 0.12 / 0.23 mm: the thin side faces seen off axis are
        # removed as out-of-plane outliers
        assert ang < 0.15 and dt < 5e-4, (seed, ang, dt)
        # the class's viewing side fixes the face: the match is I or the turn about the normal
        Tp = est.T_cam_from_obj
        assert np.dot(Tp[:3, :3] @ usb.classes[obs.class_index].view_normal_obj, -Tp[:3, 3]) > 0
        q = est.quality
        assert q["num_points"] == int(((f.inst_mask == 1) & (f.depth_clean_m > 0)).sum()) - q["num_outliers"]
        assert q["eigenvalue_1_m2"] > q["eigenvalue_2_m2"] > q["eigenvalue_3_m2"] >= 0
        # a 100 x 60 mm face: variances a^2 / 12
        assert q["eigenvalue_1_m2"] == pytest.approx(0.1 ** 2 / 12, rel=0.03)
        assert q["eigenvalue_2_m2"] == pytest.approx(0.06 ** 2 / 12, rel=0.03)
        assert q["planarity"] > 0.9999
        Tpca = est.extra["T_cam_from_pca"]
        assert abs(np.linalg.det(Tpca[:3, :3]) - 1) < 1e-12
        # the raw frame sits on the visible face; the pose is half the thickness behind it
        assert np.allclose(Tpca[:3, 3] - Tpca[:3, 2] * 0.005, est.T_cam_from_obj[:3, 3], atol=1e-12)

        # without outlier removal the side faces tilt the plane a little (measured 0.49 / 0.61 deg,
        # 0.53 / 1.10 mm)
        raw = pca.estimate(view, obs, usb, pca.PcaParams(outlier_mad=0.0))
        ang0, dt0 = sym_err(usb, raw.T_cam_from_obj, G)
        assert ang0 < 1.0 and dt0 < 1.5e-3
        # sensor-like depth (noise, quantisation, edge dropout): measured 0.12 / 0.13 deg, 0.41 / 0.84 mm
        noisy = pca.estimate(View(f.K, np.zeros(5), f.depth_m), obs, usb, pca.PcaParams(outlier_mad=3.0))
        angn, dtn = sym_err(usb, noisy.T_cam_from_obj, G)
        assert angn < 0.3 and dtn < 1.5e-3, (seed, angn, dtn)


def test_visible_surface_offset(flat_usb_frames, usb):
    f = flat_usb_frames[3]
    view = View(f.K, np.zeros(5), f.depth_clean_m)
    on = pca.estimate(view, _obs(f, usb), usb, pca.PcaParams())
    off = pca.estimate(view, _obs(f, usb), usb, pca.PcaParams(visible_surface_offset=False))
    assert np.allclose(on.T_cam_from_obj[:3, :3], off.T_cam_from_obj[:3, :3])
    d = off.T_cam_from_obj[:3, 3] - on.T_cam_from_obj[:3, 3]
    assert np.allclose(d, 0.005 * on.extra["T_cam_from_pca"][:3, 2], atol=1e-12)
    assert np.allclose(off.T_cam_from_obj[:3, 3], off.extra["T_cam_from_pca"][:3, 3])


def test_outlier_removal_drops_flying_pixels(flat_usb_frames, usb):
    f = flat_usb_frames[1]
    G = f.T_cam_from_obj[0]
    depth = f.depth_clean_m.copy()
    rows, cols = np.nonzero(f.inst_mask == 1)
    pick = np.random.default_rng(0).choice(len(rows), 300, replace=False)
    depth[rows[pick], cols[pick]] += np.float32(0.08)  # 3 % of the pixels 8 cm behind the part
    obs = _obs(f, usb)
    est = pca.estimate(View(f.K, np.zeros(5), depth), obs, usb, pca.PcaParams(outlier_mad=3.0))
    assert est.quality["num_outliers"] >= 300
    ang, dt = sym_err(usb, est.T_cam_from_obj, G)
    # measured 0.22 deg, 0.28 mm: the removed pixels' share of the in-plane moments turns the long
    # axis by ~0.16 deg (eigenvalue gap (0.1^2 - 0.06^2) / 12); the plane itself is recovered
    assert ang < 0.35 and dt < 5e-4
    assert abs(np.dot(est.T_cam_from_obj[:3, 2], G[:3, 2])) > np.cos(np.radians(0.1))
    bad = pca.estimate(View(f.K, np.zeros(5), depth), obs, usb, pca.PcaParams(outlier_mad=0.0))
    assert sym_err(usb, bad.T_cam_from_obj, G)[1] > 1e-3


def test_too_few_points(flat_usb_frames, usb):
    f = flat_usb_frames[3]
    mask = np.zeros_like(f.inst_mask, dtype=bool)
    rows, cols = np.nonzero(f.inst_mask == 1)
    mask[rows[:10], cols[:10]] = True
    est = pca.estimate(View(f.K, np.zeros(5), f.depth_clean_m), Observation("usb_pack", 0, mask, np.zeros((4, 3))),
                       usb, pca.PcaParams())
    assert not est.ok and est.failure == "too_few_points" and est.T_cam_from_obj is None
    assert est.quality["num_points"] == 10


def test_model_axes(usb):
    for ci, sign in ((0, 1.0), (1, -1.0)):
        R, ext, centre = pca.model_axes(usb, ci)
        assert np.allclose(ext, [0.1, 0.06, 0.01]) and np.allclose(centre, 0)
        assert np.allclose(R[:, 0], [1, 0, 0]) and np.allclose(R[:, 2], [0, 0, sign])
        assert abs(np.linalg.det(R) - 1) < 1e-12


def test_params_validation():
    with pytest.raises(ValueError, match="min_points"):
        pca.PcaParams(min_points=2)
    with pytest.raises(ValueError, match="outlier_mad"):
        pca.PcaParams(outlier_mad=-1)


def test_rendered_flat_usb_pack_is_exact_with_a_noise_free_threshold(tmp_path, usb):
    """The issue's exact-recovery bar (<= 0.05 deg, <= 0.1 mm) on noise-free renders: with the
    out-of-plane threshold at 0.2 mm (what noise-free depth allows) the side faces' points go, and
    what is left is the top face, whose area-weighted moments give the pose. 1280 x 960 because at
    640 x 480 the pixels along the silhouette still tilt the axes by up to 0.2 degrees (measured:
    0.004 / 0.015 deg and 0.010 / 0.025 mm here)."""
    for seed in (3, 1):
        f = _render_flat(tmp_path / f"s{seed}", seed, 1280, 960)
        est = pca.estimate(View(f.K, np.zeros(5), f.depth_clean_m), _obs(f, usb), usb,
                           pca.PcaParams(outlier_mad=3.0, outlier_min_m=2e-4))
        ang, dt = sym_err(usb, est.T_cam_from_obj, f.T_cam_from_obj[0])
        assert ang <= 0.05 and dt <= 1e-4, (seed, ang, dt)
