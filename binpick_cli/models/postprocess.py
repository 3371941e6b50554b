"""From the exported network output to per-image detections in the ORIGINAL image.

Input is what `models.net.ExportModule` returns, as torch tensors or numpy arrays (the PyTorch
and the ONNX paths share this code): `pred` (B, A, 4 + C + 3K + nm) = [box xyxy, class scores,
keypoints (x, y, vis) * K, mask coefficients] in network-input px (COCO continuous, anchors at cell
centres) and `proto` (B, nm, S/4, S/4) mask prototypes.

Steps per image, as Ultralytics' `predict` (multi_label=False):
1. candidates: anchors whose best class score > conf_threshold; class = that argmax;
2. greedy NMS per class: highest score first, a box suppresses every later box of the same class
   with IoU > iou_threshold, stopped at max_det kept boxes. Exact (float64, the same decisions as
   torchvision's batched_nms, which is not installed here), without an A x A IoU matrix: one IoU
   row per kept box, so memory stays O(A) and time O(max_det * A) even at conf 0.001;
3. boxes and keypoints mapped through the letterbox to the original image and clipped to it;
4. masks: sigmoid(coef @ proto) at prototype resolution, sampled bilinearly (PyTorch's
   align_corners=False rule, borders clamped) at every original-image pixel centre inside the
   box, thresholded at 0.5. Sampling the original pixel grid directly through the composed map
   (proto -> network input -> un-letterbox) is the one-interpolation equivalent of "upsample to the
   network input, remove the padding, resize to the image", and touching only the box's pixels
   keeps a full bin (hundreds of parts) cheap. A pixel (col, row) is in the box when its centre
   (col + 0.5, row + 0.5) is.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from binpick_cli.models.preprocess import Letterbox


@dataclasses.dataclass
class Detections:
    """One image's detections, N of them, best score first; coordinates are COCO continuous px of
    the original image (H, W) = image_hw.

    boxes_xyxy (N,4) float64; scores (N,) float64 in [0, 1]; class_idx (N,) int64 (0-based, the
    checkpoint's category order); kpts (N,K,3) float64 (x, y, visibility score; K = 0 without the
    keypoint task); mask_crops: per detection (row0, col0, (h,w) bool) covering the pixels of its
    box, or None without the segmentation task (`masks()` expands them to (N,H,W) bool)."""

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    class_idx: np.ndarray
    kpts: np.ndarray
    mask_crops: list[tuple[int, int, np.ndarray]] | None
    image_hw: tuple[int, int]

    def __len__(self) -> int:
        return len(self.scores)

    @property
    def has_masks(self) -> bool:
        return self.mask_crops is not None

    def mask(self, i: int) -> np.ndarray:
        """(H,W) bool mask of detection i."""
        out = np.zeros(self.image_hw, dtype=bool)
        r0, c0, crop = self.mask_crops[i]
        out[r0:r0 + crop.shape[0], c0:c0 + crop.shape[1]] = crop
        return out

    def masks(self) -> np.ndarray:
        """(N,H,W) bool; memory N*H*W bytes, so prefer mask(i) / mask_crops for big images."""
        out = np.zeros((len(self),) + tuple(self.image_hw), dtype=bool)
        for i, (r0, c0, crop) in enumerate(self.mask_crops or []):
            out[i, r0:r0 + crop.shape[0], c0:c0 + crop.shape[1]] = crop
        return out


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def split_pred(pred: np.ndarray, num_classes: int, num_protos: int) -> tuple[np.ndarray, ...]:
    """(..., 4 + C + 3K + nm) -> boxes (...,4), scores (...,C), kpts (...,K,3), coef (...,nm)."""
    d = pred.shape[-1]
    nk3 = d - 4 - num_classes - num_protos
    if nk3 < 0 or nk3 % 3:
        raise ValueError(f"pred: last dimension {d} does not split as 4 + {num_classes} classes + 3K + {num_protos} "
                         "mask coefficients")
    c1, c2 = 4 + num_classes, 4 + num_classes + nk3
    kpts = pred[..., c1:c2].reshape(pred.shape[:-1] + (nk3 // 3, 3))
    return pred[..., :4], pred[..., 4:c1], kpts, pred[..., c2:]


def box_iou_one(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one xyxy box (4,) with boxes (M,4) -> (M,); 0 where the union is empty."""
    iw = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    ih = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = iw * ih
    area = max(box[2] - box[0], 0) * max(box[3] - box[1], 0)
    areas = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    union = area + areas - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float,
        max_det: int) -> np.ndarray:
    """Greedy per-class NMS. boxes (M,4) xyxy, scores (M,), classes (M,) -> kept indices (<= max_det,)
    in descending score order (ties: lower index first, so the result is deterministic)."""
    order = np.argsort(-scores, kind="stable")
    b = boxes[order].astype(np.float64)
    c = classes[order]
    alive = np.ones(len(order), dtype=bool)
    keep: list[int] = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) >= max_det:
            break
        rest = slice(i + 1, None)
        same = c[rest] == c[i]
        if same.any():
            alive[rest] &= ~(same & (box_iou_one(b[i], b[rest]) > iou_threshold))
    return order[np.asarray(keep, dtype=np.int64)]


def _sample_axis(centres_img: np.ndarray, scale: float, pad: float, stride: float, n: int):
    """Bilinear taps along one axis: original-image pixel centres -> (i0, i1, frac) in a prototype
    axis of n cells, with PyTorch's align_corners=False rule (source clamped at 0, i1 <= n - 1)."""
    src = (centres_img * scale + pad) / stride - 0.5
    src = np.clip(src, 0.0, None)
    i0 = np.minimum(np.floor(src).astype(np.int64), n - 1)
    frac = src - i0
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, frac


def box_pixels(box_xyxy: np.ndarray, image_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """Pixel ranges (r0, r1, c0, c1), end exclusive, of the pixels whose centre lies in the box."""
    h, w = image_hw
    x1, y1, x2, y2 = box_xyxy
    c0 = int(np.clip(np.ceil(x1 - 0.5), 0, w))
    c1 = int(np.clip(np.ceil(x2 - 0.5), c0, w))
    r0 = int(np.clip(np.ceil(y1 - 0.5), 0, h))
    r1 = int(np.clip(np.ceil(y2 - 0.5), r0, h))
    return r0, r1, c0, c1


def mask_crop(coef: np.ndarray, proto: np.ndarray, box_img: np.ndarray, lb: Letterbox,
              threshold: float = 0.5) -> tuple[int, int, np.ndarray]:
    """One instance mask over its box: coef (nm,), proto (nm,h,w) at stride S/w of the network
    input, box_img (4,) xyxy original-image px -> (row0, col0, (rows, cols) bool)."""
    nm, ph, pw = proto.shape
    r0, r1, c0, c1 = box_pixels(box_img, lb.orig_hw)
    if r1 <= r0 or c1 <= c0:
        return r0, c0, np.zeros((max(r1 - r0, 0), max(c1 - c0, 0)), dtype=bool)
    ys0, ys1, fy = _sample_axis(np.arange(r0, r1) + 0.5, lb.scale, lb.pad_y, lb.size / ph, ph)
    xs0, xs1, fx = _sample_axis(np.arange(c0, c1) + 0.5, lb.scale, lb.pad_x, lb.size / pw, pw)
    # logits only on the prototype window the taps touch
    wy0, wy1 = int(ys0.min()), int(ys1.max()) + 1
    wx0, wx1 = int(xs0.min()), int(xs1.max()) + 1
    window = proto[:, wy0:wy1, wx0:wx1].reshape(nm, -1).astype(np.float32)
    logits = (coef.astype(np.float32) @ window).reshape(wy1 - wy0, wx1 - wx0)
    prob = 0.5 * (1.0 + np.tanh(0.5 * logits))  # the sigmoid, without overflow for large logits
    # bilinear is separable: along x on the few window rows first, then along y on the box
    fx, fy = fx.astype(np.float32), fy.astype(np.float32)[:, None]
    px = prob[:, xs0 - wx0] * (1 - fx) + prob[:, xs1 - wx0] * fx
    value = px[ys0 - wy0] * (1 - fy) + px[ys1 - wy0] * fy
    return r0, c0, value > threshold


def postprocess(pred: Any, proto: Any, letterboxes: Sequence[Letterbox], num_classes: int,
                conf_threshold: float = 0.25, iou_threshold: float = 0.7, max_det: int = 300,
                mask_threshold: float = 0.5) -> list[Detections]:
    """pred (B,A,4+C+3K+nm), proto (B,nm,S/4,S/4) (nm = 0: no masks), one Letterbox per image ->
    one Detections per image (see the module docstring for the steps)."""
    pred, proto = _numpy(pred), _numpy(proto)
    if pred.ndim != 3 or proto.ndim != 4 or pred.shape[0] != proto.shape[0] or pred.shape[0] != len(letterboxes):
        raise ValueError(f"expected pred (B,A,D), proto (B,nm,h,w) and B letterboxes, got {pred.shape}, "
                         f"{proto.shape}, {len(letterboxes)}")
    nm = proto.shape[1]
    boxes_all, scores_all, kpts_all, coef_all = split_pred(pred, num_classes, nm)
    out = []
    for b, lb in enumerate(letterboxes):
        h, w = lb.orig_hw
        cls_scores = scores_all[b]
        best = cls_scores.argmax(-1) if num_classes else np.zeros(len(cls_scores), np.int64)
        score = np.take_along_axis(cls_scores, best[:, None], -1)[:, 0]
        cand = np.flatnonzero(score > conf_threshold)
        keep = cand[nms(boxes_all[b][cand], score[cand], best[cand], iou_threshold, max_det)]
        boxes = boxes_all[b][keep].astype(np.float64).reshape(-1, 2, 2)
        boxes = lb.to_image(boxes).reshape(-1, 4)
        boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w)
        boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h)
        kpts = kpts_all[b][keep].astype(np.float64)
        if kpts.shape[1]:
            kpts[..., :2] = lb.to_image(kpts[..., :2])
            kpts[..., 0] = np.clip(kpts[..., 0], 0, w)
            kpts[..., 1] = np.clip(kpts[..., 1], 0, h)
        crops = None
        if nm:
            coef, pr = coef_all[b][keep], proto[b]
            crops = [mask_crop(coef[i], pr, boxes[i], lb, mask_threshold) for i in range(len(keep))]
        out.append(Detections(boxes_xyxy=boxes, scores=score[keep].astype(np.float64),
                              class_idx=best[keep].astype(np.int64), kpts=kpts, mask_crops=crops,
                              image_hw=(int(h), int(w))))
    return out
