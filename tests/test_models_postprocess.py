"""models/postprocess on hand-built network outputs: candidates, per-class NMS, max_det, boxes and
keypoints through a non-trivial letterbox (100 x 60 image in a 64 px input), masks cropped to the
box and un-letterboxed to the original image."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from binpick_cli.models.postprocess import box_iou_one, box_pixels, nms, postprocess, split_pred
from binpick_cli.models.preprocess import letterbox_params

H, W, S = 60, 100, 64  # scale 0.64, inner 64 x 38, pad_y 13
LB = letterbox_params((H, W), S)


def test_letterbox_is_non_trivial():
    assert (LB.scale, LB.pad_x, LB.pad_y, LB.inner_hw) == (0.64, 0, 13, (38, 64))


def _pred(rows: list[tuple], num_classes: int = 2, k: int = 2, nm: int = 0) -> np.ndarray:
    """rows of (box xyxy net px, class scores, keypoints (K,3) or None, coef or None) -> (1, A, D)."""
    out = []
    for box, scores, kpts, coef in rows:
        kp = np.zeros((k, 3)) if kpts is None else np.asarray(kpts, dtype=np.float64)
        cf = np.zeros(nm) if coef is None else np.asarray(coef, dtype=np.float64)
        out.append(np.concatenate([box, scores, kp.reshape(-1), cf]))
    assert len(out[0]) == 4 + num_classes + 3 * k + nm
    return np.asarray(out, dtype=np.float32)[None]


def _to_image(xy):
    return (np.asarray(xy, dtype=np.float64) - [LB.pad_x, LB.pad_y]) / LB.scale


ROWS = [
    ([10, 20, 30, 40], [0.1, 0.9], [[12, 22, 0.8], [28, 38, 0.3]], None),   # kept first
    ([11, 21, 31, 41], [0.0, 0.8], None, None),                            # IoU 0.82 with row 0, same class: suppressed
    ([10, 20, 30, 40], [0.85, 0.2], [[15, 25, 0.6], [20, 30, 0.4]], None),  # same box, other class: kept
    ([40, 30, 60, 50], [0.1, 0.2], None, None),                            # below conf 0.25: dropped
    ([40, 30, 60, 50], [0.5, 0.0], None, None),                            # disjoint: kept
    ([50, 5, 70, 45], [0.0, 0.4], [[66, 4, 0.9], [55, 40, 0.9]], None),    # crosses the padding: clipped
]


def test_candidates_nms_and_mapping():
    (det,) = postprocess(_pred(ROWS), np.zeros((1, 0, 16, 16), np.float32), [LB], num_classes=2)
    assert det.image_hw == (H, W) and not det.has_masks
    np.testing.assert_array_equal(det.class_idx, [1, 0, 0, 1])
    np.testing.assert_allclose(det.scores, [0.9, 0.85, 0.5, 0.4], rtol=1e-6)
    want = np.array([_to_image([[10, 20], [30, 40]]), _to_image([[10, 20], [30, 40]]),
                     _to_image([[40, 30], [60, 50]]), _to_image([[50, 5], [70, 45]])]).reshape(-1, 4)
    want[3] = [50 / 0.64, 0.0, 100.0, 32 / 0.64]  # y1 = -12.5 and x2 = 109.4 clipped to the image
    np.testing.assert_allclose(det.boxes_xyxy, want, rtol=1e-6)
    np.testing.assert_allclose(det.kpts[0, :, :2], _to_image([[12, 22], [28, 38]]), rtol=1e-6)
    np.testing.assert_allclose(det.kpts[0, :, 2], [0.8, 0.3], rtol=1e-6)
    np.testing.assert_allclose(det.kpts[1, :, :2], _to_image([[15, 25], [20, 30]]), rtol=1e-6)
    np.testing.assert_allclose(det.kpts[3], [[100.0, 0.0, 0.9], [55 / 0.64, 27 / 0.64, 0.9]], rtol=1e-6)


def test_thresholds_and_max_det_and_torch_input():
    pred = torch.from_numpy(_pred(ROWS))
    proto = torch.zeros((1, 0, 16, 16))
    (det,) = postprocess(pred, proto, [LB], 2, conf_threshold=0.25, iou_threshold=0.9)
    np.testing.assert_allclose(det.scores, [0.9, 0.85, 0.8, 0.5, 0.4], rtol=1e-6)  # 0.82 IoU now survives
    (det,) = postprocess(pred, proto, [LB], 2, conf_threshold=0.0, max_det=2)
    np.testing.assert_allclose(det.scores, [0.9, 0.85], rtol=1e-6)
    (det,) = postprocess(pred, proto, [LB], 2, conf_threshold=0.95)
    assert len(det) == 0 and det.boxes_xyxy.shape == (0, 4) and det.kpts.shape == (0, 2, 3)


def test_batch_of_two_images_with_different_letterboxes():
    lb2 = letterbox_params((64, 32), S)  # portrait: pad_x 16
    pred = np.concatenate([_pred(ROWS), _pred(ROWS)])
    dets = postprocess(pred, np.zeros((2, 0, 16, 16), np.float32), [LB, lb2], 2)
    assert len(dets) == 2 and dets[1].image_hw == (64, 32)
    np.testing.assert_allclose(dets[1].boxes_xyxy[0], [0, 20, 14, 40])  # x 10 - 16 clipped to 0


def _nms_reference(boxes, scores, classes, thr, max_det):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(classes[i] != classes[j] or _iou(boxes[i], boxes[j]) <= thr for j in keep):
            keep.append(i)
    return keep[:max_det]


def _iou(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih
    return iw * ih / union if union > 0 else 0.0


@pytest.mark.parametrize("seed", range(6))
def test_nms_matches_the_textbook_greedy_loop(seed):
    rng = np.random.default_rng(seed)
    n = 120
    xy = rng.uniform(0, 50, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(2, 20, (n, 2))], 1)
    scores = rng.choice(rng.uniform(0, 1, n // 3), n)  # ties on purpose
    classes = rng.integers(0, 3, n)
    thr = [0.3, 0.5, 0.7][seed % 3]
    got = nms(boxes, scores, classes, thr, max_det=50 if seed % 2 else 1000)
    assert got.tolist() == _nms_reference(boxes, scores, classes, thr, 50 if seed % 2 else 1000)


def test_split_pred_layout():
    pred = np.arange(2 * 3 * 16, dtype=np.float32).reshape(2, 3, 16)  # C 2, K 2, nm 4
    boxes, scores, kpts, coef = split_pred(pred, 2, 4)
    assert boxes.shape == (2, 3, 4) and scores.shape == (2, 3, 2) and kpts.shape == (2, 3, 2, 3)
    assert coef.shape == (2, 3, 4) and kpts[0, 0, 1, 2] == 11 and coef[0, 0, 0] == 12
    with pytest.raises(ValueError, match="does not split"):
        split_pred(pred, 3, 4)


def test_box_iou_one():
    boxes = np.array([[0, 0, 2, 2], [1, 1, 3, 3], [5, 5, 6, 6], [0, 0, 0, 0]], dtype=np.float64)
    np.testing.assert_allclose(box_iou_one(boxes[0], boxes), [1, 1 / 7, 0, 0])
    assert box_iou_one(boxes[3], boxes[3:]).tolist() == [0.0]  # empty union: 0, never NaN


def test_box_pixels_uses_pixel_centres():
    assert box_pixels(np.array([0.4, 0.6, 2.5, 3.49]), (10, 10)) == (1, 3, 0, 2)
    assert box_pixels(np.array([-5, -5, 50, 50]), (10, 12)) == (0, 10, 0, 12)


def test_mask_crop_and_unletterbox():
    """One prototype: +10 on proto cells x 4..11, y 6..9 (net px x [16, 48), y [24, 40)), -10
    elsewhere; the box (net px [8.2, 20.2, 40.3, 50.3]) crops it. Expected: the image pixels whose
    centre, mapped to the network input, is inside the box and where the bilinear value > 0.5."""
    proto = np.full((1, 1, 16, 16), -10.0, np.float32)
    proto[0, 0, 6:10, 4:12] = 10.0
    rows = [([8.2, 20.2, 40.3, 50.3], [0.9, 0.0], None, [1.0]), ([44, 30, 60, 45], [0.0, 0.8], None, [1.0])]
    (det,) = postprocess(_pred(rows, nm=1), proto, [LB], 2)
    masks = det.masks()
    assert masks.shape == (2, H, W) and masks.dtype == bool
    cx = (np.arange(W) + 0.5) * LB.scale + LB.pad_x  # net px of the image pixel centres
    cy = (np.arange(H) + 0.5) * LB.scale + LB.pad_y
    # weight of the +10 cells among the two bilinear taps per axis (src = net px / 4 - 0.5): a
    # tent, 1 inside, ramping over one cell at each edge; value > 0.5 <=> wx * wy > 0.5, so edges
    # sit exactly on net px 16, 48, 24, 40 and corners are rounded
    wx = np.clip(np.minimum(cx / 4 - 0.5 - 3, 12 - (cx / 4 - 0.5)), 0, 1)
    wy = np.clip(np.minimum(cy / 4 - 0.5 - 5, 10 - (cy / 4 - 0.5)), 0, 1)
    in_rect = wy[:, None] * wx[None, :] > 0.5
    edges = ((cy > 24) & (cy < 40))[:, None] & ((cx > 16) & (cx < 48))[None, :]
    assert (in_rect <= edges).all() and (edges & ~in_rect).sum() <= 16  # a few per corner
    for i, box_net in enumerate([(8.2, 20.2, 40.3, 50.3), (44, 30, 60, 45)]):
        in_box = (((cy > box_net[1]) & (cy < box_net[3]))[:, None]
                  & ((cx > box_net[0]) & (cx < box_net[2]))[None, :])
        np.testing.assert_array_equal(masks[i], in_rect & in_box)
        np.testing.assert_array_equal(det.mask(i), masks[i])
    cols = np.flatnonzero(masks[0].any(0))
    rows_ = np.flatnonzero(masks[0].any(1))
    assert (cols[0], cols[-1], rows_[0], rows_[-1]) == (25, 62, 17, 41)
    assert masks[1].any()  # the second box overlaps the rectangle's right edge
