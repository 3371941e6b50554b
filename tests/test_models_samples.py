"""Training samples: letterbox, augmentation and collation keep image, masks, boxes and keypoints
consistent (exact ground truth from a drawn rectangle)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from binpick_cli.models import samples
from binpick_cli.models.preprocess import PAD_VALUE


def rect_sample(h=60, w=100, box=(20.0, 10.0, 60.0, 40.0), cls=0) -> samples.Sample:
    """One white rectangle on black; keypoints at its corners TL, TR, BR, BL (COCO continuous px)."""
    x0, y0, x1, y1 = box
    img = np.zeros((h, w, 3), np.uint8)
    img[int(y0):int(y1), int(x0):int(x1)] = 255
    mask = (img[..., 0] > 0).astype(np.uint8)[None]
    kp = np.array([[[x0, y0, 2], [x1, y0, 2], [x1, y1, 2], [x0, y1, 2]]], dtype=np.float64)
    return samples.Sample(image=img, cls=np.array([cls]), boxes_xyxy=np.array([box], float), kpts=kp, masks=mask)


FLIP = np.array([[1, 0, 3, 2]])  # mirror: TL <-> TR, BR <-> BL


def test_letterbox_maps_everything_alike():
    s = samples.prepare(rect_sample(), 64, None, samples.NO_AUGMENT, None)
    # 100x60 -> scale 0.64, 64x38 inside, padded 13 rows on top
    sc, pad_y = 0.64, 13
    np.testing.assert_allclose(s.boxes_xyxy[0], [20 * sc, 10 * sc + pad_y, 60 * sc, 40 * sc + pad_y], atol=1e-9)
    np.testing.assert_allclose(s.kpts[0, :, :2], [[12.8, 19.4], [38.4, 19.4], [38.4, 38.6], [12.8, 38.6]], atol=1e-9)
    assert s.image.shape == (64, 64, 3) and s.masks.shape == (1, 16, 16)
    assert (s.image[:pad_y - 1] == PAD_VALUE).all() and s.image[30, 25, 0] == 255
    ys, xs = np.nonzero(s.masks[0])
    # the mask at 1/4 resolution covers the box to within one coarse cell
    np.testing.assert_allclose([xs.min() * 4, ys.min() * 4, (xs.max() + 1) * 4, (ys.max() + 1) * 4],
                               s.boxes_xyxy[0], atol=4.0)


@pytest.mark.parametrize("seed", range(6))
def test_augmented_geometry_stays_consistent(seed):
    p = dataclasses.replace(samples.AugmentParams(), fliplr=0.5, scale=0.4, translate=0.15)
    s = samples.prepare(rect_sample(), 128, np.random.default_rng(seed), p, FLIP)
    if not len(s.cls):
        return
    box = s.boxes_xyxy[0]
    kp = s.kpts[0]
    vis = kp[:, 2] > 0
    # keypoints stay the rectangle's corners, in TL, TR, BR, BL order even after a flip
    if vis.all():
        np.testing.assert_allclose(kp[[0, 3], 0], box[0], atol=1e-6)
        np.testing.assert_allclose(kp[[1, 2], 0], box[2], atol=1e-6)
        np.testing.assert_allclose(kp[[0, 1], 1], box[1], atol=1e-6)
        np.testing.assert_allclose(kp[[2, 3], 1], box[3], atol=1e-6)
    ys, xs = np.nonzero(s.masks[0])
    np.testing.assert_allclose([xs.min() * 4, ys.min() * 4, (xs.max() + 1) * 4, (ys.max() + 1) * 4], box, atol=4.0)
    # the bright pixels of the image are where the box says (photometric changes keep the contrast)
    inner = s.image[int(box[1]) + 2:int(box[3]) - 2, int(box[0]) + 2:int(box[2]) - 2].astype(float).mean()
    assert inner > s.image.astype(float).mean()


def test_view_size_cuts_windows_at_the_inference_scale():
    # 100x60 image, model run at 128 (scale 1.28), trained on 64 px windows of that canvas
    h, w, size, view = 60, 100, 64, 128
    for translate in (0.0, 0.2):
        p = dataclasses.replace(samples.NO_AUGMENT, translate=translate)
        m = translate * size
        origins = []
        for seed in range(200):
            M = samples.random_affine((h, w), size, np.random.default_rng(seed), p, view)
            np.testing.assert_allclose(M[:, :2], np.eye(2) * 1.28, atol=1e-12)  # inference scale, no zoom
            # the window's origin on the letterboxed canvas (content x 0..128, y 25.6..102.4) lies in
            # the content widened by the margin: x in [-m, 128 - 64 + m], y in [25.6 - m, 102.4 - 64 + m]
            ox, oy = -M[0, 2], 25.6 - M[1, 2]
            assert -m - 1e-9 <= ox <= 128 - size + m + 1e-9
            assert 25.6 - m - 1e-9 <= oy <= 102.4 - size + m + 1e-9
            origins.append((ox, oy))
        o = np.array(origins)
        # uniform over that range: both ends are reached
        assert o[:, 0].min() < -m + 3 and o[:, 0].max() > 128 - size + m - 3
        assert o[:, 1].min() < 25.6 - m + 2 and o[:, 1].max() > 102.4 - size + m - 2
    zoom = dataclasses.replace(samples.NO_AUGMENT, scale=0.3)
    scales = [samples.random_affine((h, w), size, np.random.default_rng(s), zoom, view)[0, 0] for s in range(50)]
    assert 1.28 * 0.7 - 1e-9 <= min(scales) < 1.28 * 0.8 and 1.28 * 1.2 < max(scales) <= 1.28 * 1.3 + 1e-9
    # zoomed out so that the content is narrower than the window: the window holds all of it
    out = dataclasses.replace(samples.NO_AUGMENT, scale=0.5)
    narrow = 0
    for seed in range(100):
        M = samples.random_affine((h, w), size, np.random.default_rng(seed), out, 72)
        y0, y1 = M[1, 2], M[1, 2] + M[1, 1] * h
        if y1 - y0 < size:
            narrow += 1
            assert 0 <= y0 and y1 <= size
    assert narrow > 10
    # a view_size equal to size is the plain letterbox-and-jitter path, draw for draw
    for seed in range(5):
        a = samples.random_affine((h, w), size, np.random.default_rng(seed), samples.AugmentParams(), size)
        b = samples.random_affine((h, w), size, np.random.default_rng(seed), samples.AugmentParams())
        assert np.array_equal(a, b)


@pytest.mark.parametrize("seed", range(6))
def test_view_size_windows_keep_geometry_consistent(seed):
    p = dataclasses.replace(samples.AugmentParams(), scale=0.2, translate=0.1)
    s = samples.prepare(rect_sample(), 64, np.random.default_rng(seed), p, FLIP, view_size=128)
    assert s.image.shape == (64, 64, 3) and s.masks.shape[1:] == (16, 16)
    for box, kp, mask in zip(s.boxes_xyxy, s.kpts, s.masks):
        vis = kp[:, 2] > 0
        # visible corners sit on the (clipped) box's edges
        assert np.all((np.isclose(kp[vis, 0], box[0]) | np.isclose(kp[vis, 0], box[2])))
        ys, xs = np.nonzero(mask)
        np.testing.assert_allclose([xs.min() * 4, ys.min() * 4, (xs.max() + 1) * 4, (ys.max() + 1) * 4], box, atol=4.0)
        # the rectangle (40 x 30 px) at the 1.28 inference scale, +-20 % zoom, is >= 41 px wide unless cut
        if box[0] > 0.5 and box[2] < 63.5:
            assert 40 * 1.28 * 0.8 - 1e-6 <= box[2] - box[0] <= 40 * 1.28 * 1.2 + 1e-6


def test_augmentation_is_a_function_of_the_rng():
    p = samples.AugmentParams()
    a = samples.prepare(rect_sample(), 64, np.random.default_rng(5), p, FLIP)
    b = samples.prepare(rect_sample(), 64, np.random.default_rng(5), p, FLIP)
    c = samples.prepare(rect_sample(), 64, np.random.default_rng(6), p, FLIP)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.kpts, b.kpts)
    assert not np.array_equal(a.image, c.image)


def test_noise_reaches_every_channel_with_the_drawn_strength():
    # a uniform grey image: what photometric adds is the noise alone (no other change enabled)
    p = dataclasses.replace(samples.NO_AUGMENT, noise_std=0.04)
    img = np.full((128, 128, 3), 128, np.uint8)
    stds = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        sigma = np.random.default_rng(seed).uniform(0, 0.04)  # photometric's first draw
        out = samples.photometric(img, rng, p).astype(np.float64) / 255.0
        per_channel = out.reshape(-1, 3).std(0)
        assert np.allclose(per_channel, sigma, rtol=0.1, atol=0.002)
        stds.append(per_channel.mean())
    assert abs(np.mean(stds) - 0.02) < 0.004  # sigma ~ U(0, noise_std)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    assert np.array_equal(samples.photometric(img, rng_a, p), samples.photometric(img, rng_b, p))


@pytest.mark.parametrize("stride,size", [(4, 64), (1, 64), (4, 66)])
def test_mask_warp_of_the_box_equals_the_full_canvas_warp(stride, size):
    import cv2

    rng = np.random.default_rng(stride * 1000 + size)
    checked = 0
    for _ in range(60):
        mask = np.zeros((60, 100), np.uint8)
        cx, cy = rng.uniform(-5, 105), rng.uniform(-5, 65)
        cv2.ellipse(mask, (int(cx), int(cy)), (int(rng.integers(1, 30)), int(rng.integers(1, 20))),
                    float(rng.uniform(0, 180)), 0, 360, 1, -1)
        M = samples.random_affine(mask.shape, size, rng, samples.AugmentParams(scale=0.6, translate=0.4))
        A = samples._cv_affine(M)
        full = cv2.warpAffine(mask.astype(np.float32), A, (size, size), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ms = size // stride
        want = cv2.resize(full, (ms, ms), interpolation=cv2.INTER_AREA) > 0.5 if stride > 1 else full > 0.5
        got = np.zeros((ms, ms), np.uint8)
        samples._warp_mask(mask, A, size, stride, got)
        assert np.array_equal(got.astype(bool), want)
        checked += int(want.any())
    assert checked > 20  # most masks stay (partly) in view


def test_instances_pushed_out_of_view_are_dropped():
    p = dataclasses.replace(samples.NO_AUGMENT, translate=0.0)
    s = rect_sample(box=(0.0, 0.0, 4.0, 60.0))
    M = np.array([[1.0, 0, -3.5], [0, 1.0, 0]])  # only half a pixel column stays in view
    out = samples.warp(s, M, 64, None, p)
    assert len(out.cls) == 0 and out.kpts.shape == (0, 4, 3) and out.masks.shape == (0, 16, 16)


def test_keypoints_leaving_the_image_become_unlabelled():
    s = rect_sample(box=(20.0, 10.0, 60.0, 40.0))
    M = np.array([[1.0, 0, -30.0], [0, 1.0, 0]])  # the left corners fall off the image
    out = samples.warp(s, M, 64, None, samples.NO_AUGMENT)
    np.testing.assert_array_equal(out.kpts[0, :, 2], [0, 2, 2, 0])
    assert (out.kpts[0, [0, 3]] == 0).all()


def test_mosaic_keeps_every_instance_in_its_quadrant():
    parts = [rect_sample(cls=i) for i in range(4)]
    m = samples.mosaic4(parts, 128)
    assert sorted(m.cls.tolist()) == [0, 1, 2, 3] and m.masks.shape == (4, 128, 128)
    for c, box in zip(m.cls, m.boxes_xyxy):
        qx, qy = c % 2, c // 2
        assert qx * 64 <= box[0] < box[2] <= (qx + 1) * 64 and qy * 64 <= box[1] < box[3] <= (qy + 1) * 64
        ys, xs = np.nonzero(m.masks[list(m.cls).index(c)])
        np.testing.assert_allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], box, atol=1.0)


def test_collate_layout():
    a = samples.prepare(rect_sample(), 64, None, samples.NO_AUGMENT, None)
    b = samples.prepare(rect_sample(box=(5.0, 5.0, 30.0, 30.0), cls=1), 64, None, samples.NO_AUGMENT, None)
    imgs, t = samples.collate([a, b])
    assert imgs.shape == (2, 3, 64, 64) and float(imgs.max()) <= 1.0
    assert t["batch_idx"].tolist() == [0, 1] and t["cls"].tolist() == [0, 1]
    assert t["boxes"].shape == (2, 4) and t["kpts"].shape == (2, 4, 3) and t["masks"].shape == (2, 16, 16)


def test_images_without_instances_and_datasets_without_keypoints():
    empty = samples.Sample(image=np.zeros((60, 100, 3), np.uint8), cls=np.zeros(0, np.int64),
                           boxes_xyxy=np.zeros((0, 4)), kpts=np.zeros((0, 4, 3)), masks=np.zeros((0, 60, 100), np.uint8))
    s = samples.prepare(empty, 64, np.random.default_rng(0), samples.AugmentParams(), FLIP)
    assert s.kpts.shape == (0, 4, 3) and s.masks.shape == (0, 16, 16)
    no_kpt = rect_sample()
    no_kpt.kpts = np.zeros((1, 0, 3))
    a = samples.prepare(no_kpt, 64, np.random.default_rng(0), samples.AugmentParams(), None)
    m = samples.mosaic4([no_kpt, empty_like(no_kpt), no_kpt, no_kpt], 64)
    imgs, t = samples.collate([a, samples.prepare(m, 64, None, samples.NO_AUGMENT, None)])
    assert t["kpts"].shape == (4, 0, 3) and t["masks"].shape == (4, 16, 16)


def empty_like(s: samples.Sample) -> samples.Sample:
    k = s.kpts.shape[1]
    return samples.Sample(image=s.image, cls=np.zeros(0, np.int64), boxes_xyxy=np.zeros((0, 4)),
                          kpts=np.zeros((0, k, 3)), masks=np.zeros((0,) + s.image.shape[:2], np.uint8))
