"""Anchors, box encodings, CIoU and the task-aligned assigner (TOOD; Ultralytics v8 variant).

Pure torch and batched. Boxes are xyxy; units are whatever the caller passes consistently (net px
for the assigner, grid units of each anchor's stride for DFL distances).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def make_anchors(sizes: Sequence[Sequence[int]], strides: Sequence[int], offset: float = 0.5,
                 dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor centres of feature maps with (h, w) sizes at the given strides.

    Returns anchors (A, 2) as (x, y) in grid units (cell index + offset) and strides (A, 1) px;
    levels in the given order, cells row-major, so anchors * strides are centres in net px."""
    points, stride_col = [], []
    for (h, w), s in zip(sizes, strides):
        # no int(h): under ONNX tracing the sizes stay symbolic (no TracerWarning)
        sx = torch.arange(end=w, dtype=dtype, device=device) + offset
        sy = torch.arange(end=h, dtype=dtype, device=device) + offset
        gy, gx = torch.meshgrid(sy, sx, indexing="ij")
        points.append(torch.stack((gx, gy), -1).view(-1, 2))
        stride_col.append(torch.full_like(gx.reshape(-1, 1), float(s)))
    return torch.cat(points), torch.cat(stride_col)


def dist2bbox(distance: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """(..., 4) distances (left, top, right, bottom) from (..., 2) anchor points -> (..., 4) xyxy."""
    lt, rb = distance.chunk(2, -1)
    return torch.cat((anchors - lt, anchors + rb), -1)


def bbox2dist(anchors: torch.Tensor, bbox: torch.Tensor, reg_max: int) -> torch.Tensor:
    """(..., 4) xyxy boxes -> (..., 4) ltrb distances from anchors, clamped to [0, reg_max - 1.01]
    so that both DFL bins around every target exist."""
    x1y1, x2y2 = bbox.chunk(2, -1)
    return torch.cat((anchors - x1y1, x2y2 - anchors), -1).clamp(0, reg_max - 1 - 0.01)


def bbox_iou(box1: torch.Tensor, box2: torch.Tensor, ciou: bool = False, eps: float = 1e-7) -> torch.Tensor:
    """IoU, or Complete IoU, of broadcastable (..., 4) xyxy boxes -> (..., 1).

    CIoU = IoU - rho^2 / c^2 - alpha v, with rho the distance of the centres, c the diagonal of
    the enclosing box, v = 4/pi^2 (atan(w2/h2) - atan(w1/h1))^2 and alpha = v / (v - IoU + 1)
    (alpha carries no gradient, as in the CIoU paper and Ultralytics)."""
    b1x1, b1y1, b1x2, b1y2 = box1.chunk(4, -1)
    b2x1, b2y1, b2x2, b2y2 = box2.chunk(4, -1)
    w1, h1 = b1x2 - b1x1, b1y2 - b1y1 + eps
    w2, h2 = b2x2 - b2x1, b2y2 - b2y1 + eps
    inter = ((b1x2.minimum(b2x2) - b1x1.maximum(b2x1)).clamp(0)
             * (b1y2.minimum(b2y2) - b1y1.maximum(b2y1)).clamp(0))
    union = w1 * h1 + w2 * h2 - inter + eps
    iou = inter / union
    if not ciou:
        return iou
    cw = b1x2.maximum(b2x2) - b1x1.minimum(b2x1)
    ch = b1y2.maximum(b2y2) - b1y1.minimum(b2y1)
    c2 = cw.pow(2) + ch.pow(2) + eps
    rho2 = ((b2x1 + b2x2 - b1x1 - b1x2).pow(2) + (b2y1 + b2y2 - b1y1 - b1y2).pow(2)) / 4
    v = (4 / math.pi**2) * ((w2 / h2).atan() - (w1 / h1).atan()).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


class TaskAlignedAssigner(torch.nn.Module):
    """Task-aligned assignment (TOOD) as in Ultralytics v8.

    An anchor is a candidate for a GT when its centre lies strictly inside the GT box; its
    alignment metric is t = s^alpha * CIoU^beta (s: predicted probability of the GT's class, CIoU
    of predicted vs GT box, clamped at 0). Each GT keeps its top-k candidates by t; an anchor kept
    by several GTs goes to the one it overlaps most. Target scores are the one-hot class times t
    normalised per GT, so that a GT's best anchor scores that GT's largest CIoU."""

    def __init__(self, topk: int = 10, num_classes: int = 80, alpha: float = 0.5, beta: float = 6.0,
                 eps: float = 1e-9):
        super().__init__()
        self.topk, self.num_classes, self.alpha, self.beta, self.eps = topk, num_classes, alpha, beta, eps

    @torch.no_grad()
    def forward(self, pd_scores: torch.Tensor, pd_bboxes: torch.Tensor, anc_points: torch.Tensor,
                gt_labels: torch.Tensor, gt_bboxes: torch.Tensor, mask_gt: torch.Tensor):
        """pd_scores (B, A, C) probabilities; pd_bboxes (B, A, 4) xyxy; anc_points (A, 2) anchor
        centres in the boxes' units; gt_labels (B, M, 1) class index; gt_bboxes (B, M, 4) xyxy;
        mask_gt (B, M, 1) 1 for real GTs, 0 for padding.

        Returns target_labels (B, A) long, target_bboxes (B, A, 4), target_scores (B, A, C),
        fg_mask (B, A) bool and target_gt_idx (B, A) long (index into M; 0 on background)."""
        bs, na = pd_scores.shape[:2]
        n_max = gt_bboxes.shape[1]
        device = pd_scores.device
        if n_max == 0:
            return (torch.zeros(bs, na, dtype=torch.long, device=device), torch.zeros_like(pd_bboxes),
                    torch.zeros_like(pd_scores), torch.zeros(bs, na, dtype=torch.bool, device=device),
                    torch.zeros(bs, na, dtype=torch.long, device=device))
        gt_labels = gt_labels.long()
        mask_gt = mask_gt.to(pd_scores.dtype)

        mask_in = self._in_gts(anc_points, gt_bboxes) * mask_gt  # (B, M, A)
        align, overlaps = self._box_metrics(pd_scores, pd_bboxes, gt_labels, gt_bboxes, mask_in)
        mask_pos = self._topk(align, mask_gt.expand(-1, -1, min(self.topk, na)).bool()) * mask_in

        # an anchor kept by several GTs keeps only the one it overlaps most
        fg = mask_pos.sum(1)  # (B, A)
        if fg.max() > 1:
            multi = (fg.unsqueeze(1) > 1).expand(-1, n_max, -1)
            best = torch.zeros_like(mask_pos).scatter_(1, overlaps.argmax(1, keepdim=True), 1)
            mask_pos = torch.where(multi, best, mask_pos)
            fg = mask_pos.sum(1)
        target_gt_idx = mask_pos.argmax(1)  # (B, A)
        fg_mask = fg > 0

        batch_ind = torch.arange(bs, device=device).unsqueeze(1)
        target_labels = gt_labels.squeeze(-1)[batch_ind, target_gt_idx].clamp(0)  # (B, A)
        target_bboxes = gt_bboxes[batch_ind, target_gt_idx]  # (B, A, 4)
        target_scores = torch.nn.functional.one_hot(target_labels, self.num_classes).to(pd_scores.dtype)
        target_scores = target_scores * fg_mask.unsqueeze(-1)

        # normalise t per GT: its largest t becomes its largest CIoU
        align = align * mask_pos
        pos_align_max = align.amax(-1, keepdim=True)  # (B, M, 1)
        pos_overlap_max = (overlaps * mask_pos).amax(-1, keepdim=True)
        norm = (align * pos_overlap_max / (pos_align_max + self.eps)).amax(1).unsqueeze(-1)  # (B, A, 1)
        return target_labels, target_bboxes, target_scores * norm, fg_mask, target_gt_idx

    def _in_gts(self, anc: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
        """(A, 2) points, (B, M, 4) boxes -> (B, M, A), 1.0 where the point is strictly inside."""
        deltas = torch.cat((anc[None, None] - gt[:, :, None, :2], gt[:, :, None, 2:] - anc[None, None]), -1)
        return (deltas.amin(-1) > self.eps).to(gt.dtype)

    def _box_metrics(self, pd_scores, pd_bboxes, gt_labels, gt_bboxes, mask):
        """Alignment metric and clamped CIoU, both (B, M, A), computed where mask (0 elsewhere)."""
        bs, m, na = mask.shape
        sel = mask.bool()
        overlaps = torch.zeros(bs, m, na, dtype=pd_bboxes.dtype, device=pd_bboxes.device)
        scores = torch.zeros(bs, m, na, dtype=pd_scores.dtype, device=pd_scores.device)
        b_ind = torch.arange(bs, device=pd_scores.device).view(-1, 1).expand(-1, m)
        scores[sel] = pd_scores[b_ind, :, gt_labels.squeeze(-1)][sel]  # GT class score per anchor
        pd = pd_bboxes.unsqueeze(1).expand(-1, m, -1, -1)[sel]
        gt = gt_bboxes.unsqueeze(2).expand(-1, -1, na, -1)[sel]
        overlaps[sel] = bbox_iou(gt, pd, ciou=True).squeeze(-1).clamp(0).to(overlaps.dtype)
        return scores.pow(self.alpha) * overlaps.pow(self.beta), overlaps

    @staticmethod
    def _topk(metrics: torch.Tensor, topk_mask: torch.Tensor) -> torch.Tensor:
        """(B, M, A) metrics -> (B, M, A), 1.0 at each real GT's top-k anchors."""
        _, idx = torch.topk(metrics, topk_mask.shape[-1], dim=-1, largest=True)
        idx = idx.masked_fill(~topk_mask, 0)
        count = torch.zeros_like(metrics, dtype=torch.int32).scatter_add_(
            -1, idx, torch.ones_like(idx, dtype=torch.int32))
        # padded GTs point every slot at anchor 0; a count above 1 marks those, drop them
        return (count == 1).to(metrics.dtype)
