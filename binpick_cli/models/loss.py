"""Training loss of the multi-task network, paper 000 eq. 1:

    L_all = λ1 L_box + λ2 L_cls + λ3 L_dfl + λ4 L_kpt + λ5 L_kobj + λ6 L_seg

Each term is normalised as in Ultralytics v8 (v8DetectionLoss, v8SegmentationLoss, v8PoseLoss),
but not multiplied by the batch size:
  box   CIoU loss of fg anchors, weighted by target score, / sum of target scores
  cls   BCE over all anchors and classes / sum of target scores
  dfl   distribution focal loss of fg anchors, weighted like box
  kpt   OKS keypoint loss, mean over fg anchors (and keypoints); with fine sigmas, the mix
        (1 - w) OKS loss at the wide sigmas + w OKS loss at the fine ones
  kobj  BCE of the visibility logits vs "labelled" (v > 0), mean over fg anchors and keypoints
  seg   BCE of coef @ proto vs the GT mask inside the GT box, / box area, mean over fg anchors
Symmetric objects: kpt takes, per fg anchor, the minimum over the GT class's keypoint
permutations, and kobj uses the visibilities of the permutation chosen.

Units: boxes and keypoints in net px (COCO continuous, image corner at (0, 0)); DFL distances in
bins = grid units of each anchor's stride; masks at proto resolution (stride 4).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from binpick_cli.models.assigner import TaskAlignedAssigner, bbox2dist, bbox_iou, dist2bbox
from binpick_cli.models.config import NetConfig

PROTO_STRIDE = 4  # Proto up-samples P3 (stride 8) by 2
_EPS = 1e-9


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """λ1..λ6 of paper 000 eq. 1 (defaults: Ultralytics v8 box/cls/dfl/pose/kobj gains; seg
    weighted like box, as Ultralytics' segmentation loss does)."""

    box: float = 7.5
    cls: float = 0.5
    dfl: float = 1.5
    kpt: float = 12.0
    kobj: float = 1.0
    seg: float = 7.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and v >= 0 and v == v and v != float("inf")):
                raise ValueError(f"loss weight {f.name}: expected a finite number >= 0, got {v!r}")


def dfl_loss(pred_dist: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Distribution focal loss. pred_dist (N, 4, R) logits over R bins per side; target (N, 4)
    ltrb distances in bins. Cross-entropy to the two bins around the target, weighted by
    proximity, mean over the 4 sides -> (N,)."""
    r = pred_dist.shape[-1]
    t = target.clamp(0, r - 1 - 0.01)
    tl = t.long()
    wl = (tl + 1) - t
    logp = pred_dist.float().log_softmax(-1)
    left = logp.gather(-1, tl.unsqueeze(-1)).squeeze(-1)
    right = logp.gather(-1, (tl + 1).unsqueeze(-1)).squeeze(-1)
    return -(left * wl + right * (1 - wl)).mean(-1)


def keypoint_oks_loss(pred_xy: torch.Tensor, gt: torch.Tensor, sigmas: torch.Tensor,
                      area: torch.Tensor) -> torch.Tensor:
    """OKS keypoint loss per instance (Ultralytics KeypointLoss, before its mean over instances).

    Broadcastable shapes: pred_xy (..., K, 2) and gt (..., K, 3) = (x, y, v) in the same units,
    sigmas (..., K), area (...) GT box area in those units squared. With d the squared distance,
    e = d / ((2 sigma)^2 * (area + eps) * 2) (as COCOeval), and m = (v > 0):
    loss = K / (sum m) * mean_k((1 - exp(-e)) m) -> (...)."""
    m = (gt[..., 2] > 0).to(pred_xy.dtype)
    d = (pred_xy[..., 0] - gt[..., 0]).pow(2) + (pred_xy[..., 1] - gt[..., 1]).pow(2)
    e = d / ((2 * sigmas).pow(2) * (area.unsqueeze(-1) + _EPS) * 2)
    factor = m.shape[-1] / (m.sum(-1) + _EPS)
    return factor * ((1 - torch.exp(-e)) * m).mean(-1)


def crop_mask(masks: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Zero (n, h, w) maps outside (n, 4) xyxy boxes (pixel (c, r) kept when x1 <= c < x2 and
    y1 <= r < y2, coordinates of the maps' own pixel grid)."""
    _, h, w = masks.shape
    x1, y1, x2, y2 = (boxes[:, i, None, None] for i in range(4))  # each (n, 1, 1)
    c = torch.arange(w, device=masks.device, dtype=boxes.dtype)[None, None, :]
    r = torch.arange(h, device=masks.device, dtype=boxes.dtype)[None, :, None]
    return masks * ((c >= x1) & (c < x2) & (r >= y1) & (r < y2))


class MultiTaskLoss:
    """Loss of MultiTaskNet outputs against targets (see the module docstring for the terms).

    kpt_sigmas (C, K): OKS sigma per class and keypoint (default 1/K, Ultralytics' choice for
    non-human keypoints). kpt_sigmas_fine (C, K) with kpt_fine_weight w in [0, 1]: a second OKS
    term at tighter sigmas (the evaluation's), mixed in with weight w. The wide term gives a
    gradient far from the target, where the tight one saturates; the tight one keeps pulling a few
    pixels off, where the wide one is nearly flat. kpt_perms: per class a (P_c, K) permutation
    table, identity first (default identity only); row p maps predicted slot k to GT keypoint
    perms[p][k]."""

    def __init__(self, cfg: NetConfig, weights: LossWeights = LossWeights(),
                 kpt_sigmas: torch.Tensor | None = None, kpt_perms: Sequence | None = None,
                 topk: int = 10, alpha: float = 0.5, beta: float = 6.0,
                 kpt_sigmas_fine: torch.Tensor | None = None, kpt_fine_weight: float = 0.0):
        self.cfg, self.weights = cfg, weights
        self.nc, self.reg_max = cfg.num_classes, cfg.reg_max
        self.assigner = TaskAlignedAssigner(topk=topk, num_classes=self.nc, alpha=alpha, beta=beta)
        self.proj = torch.arange(self.reg_max, dtype=torch.float32)
        self.sigmas = self.perm_table = self.sigmas_fine = None
        if not 0.0 <= kpt_fine_weight <= 1.0:
            raise ValueError(f"kpt_fine_weight: expected a number in [0, 1], got {kpt_fine_weight!r}")
        if kpt_fine_weight > 0 and kpt_sigmas_fine is None:
            raise ValueError("kpt_fine_weight > 0 needs kpt_sigmas_fine")
        self.fine_weight = float(kpt_fine_weight)
        if cfg.has_kpt:
            k = cfg.num_keypoints
            self.sigmas = self._check_sigmas(kpt_sigmas, self.nc, k)
            self.perm_table = self._check_perms(kpt_perms, self.nc, k)
            if self.fine_weight > 0:
                self.sigmas_fine = self._check_sigmas(kpt_sigmas_fine, self.nc, k)

    @staticmethod
    def _check_sigmas(sigmas, nc: int, k: int) -> torch.Tensor:
        if sigmas is None:
            return torch.full((nc, k), 1.0 / k)
        s = torch.as_tensor(sigmas, dtype=torch.float32).cpu()
        if tuple(s.shape) != (nc, k) or not torch.isfinite(s).all() or (s <= 0).any():
            raise ValueError(f"kpt_sigmas: expected ({nc}, {k}) finite values > 0, got shape {tuple(s.shape)}")
        return s

    @staticmethod
    def _check_perms(perms, nc: int, k: int) -> torch.Tensor:
        """-> (C, P, K) long, each class padded to the common P with identity rows (a repeated
        identity does not change a minimum)."""
        ident = torch.arange(k)
        if perms is None:
            perms = [ident[None]] * nc
        if len(perms) != nc:
            raise ValueError(f"kpt_perms: expected one table per class ({nc}), got {len(perms)}")
        tables = []
        for c, p in enumerate(perms):
            t = torch.as_tensor(p, dtype=torch.long).cpu()
            if t.numel() % k == 0:
                t = t.reshape(-1, k)
            if (t.dim() != 2 or t.shape[0] == 0 or not torch.equal(t[0], ident)
                    or not torch.equal(t.sort(1).values, ident.expand_as(t))):
                raise ValueError(f"kpt_perms[{c}]: expected permutations of range({k}), identity first")
            tables.append(t)
        p_max = max(t.shape[0] for t in tables)
        return torch.stack([torch.cat([t, ident.expand(p_max - t.shape[0], k)]) for t in tables])

    def _to(self, device) -> None:
        """Keep the constant tables on the outputs' device (moved once, not every step)."""
        if self.proj.device != torch.device(device):
            self.proj = self.proj.to(device)
            if self.sigmas is not None:
                self.sigmas, self.perm_table = self.sigmas.to(device), self.perm_table.to(device)
            if self.sigmas_fine is not None:
                self.sigmas_fine = self.sigmas_fine.to(device)

    def _pad_targets(self, targets: dict, bs: int, device):
        """Targets (M rows) -> per-image padded gt_rows (B, Mmax) (row index, -1 = padding),
        gt_labels (B, Mmax, 1), gt_boxes (B, Mmax, 4), mask_gt (B, Mmax, 1)."""
        bi = targets["batch_idx"].to(device).long().view(-1)
        m = bi.numel()
        cls = targets["cls"].to(device).long().view(-1)
        boxes = targets["boxes"].to(device).float().view(-1, 4)
        if cls.numel() != m or boxes.shape[0] != m:
            raise ValueError(f"targets: batch_idx, cls and boxes disagree on M ({m}, {cls.numel()}, {boxes.shape[0]})")
        if m and (bi.min() < 0 or bi.max() >= bs or cls.min() < 0 or cls.max() >= self.nc):
            raise ValueError(f"targets: batch_idx expected in [0, {bs}), cls in [0, {self.nc})")
        counts = torch.bincount(bi, minlength=bs)
        m_max = int(counts.max()) if m else 0
        # slot of each target within its image, in input order
        order = torch.argsort(bi, stable=True)
        starts = counts.cumsum(0) - counts
        slot = torch.empty_like(bi)
        slot[order] = torch.arange(m, device=device) - starts[bi[order]]
        gt_rows = torch.full((bs, m_max), -1, dtype=torch.long, device=device)
        gt_rows[bi, slot] = torch.arange(m, device=device)
        gt_labels = torch.zeros(bs, m_max, 1, dtype=torch.long, device=device)
        gt_labels[bi, slot, 0] = cls
        gt_boxes = torch.zeros(bs, m_max, 4, device=device)
        gt_boxes[bi, slot] = boxes
        return gt_rows, gt_labels, gt_boxes, (gt_rows >= 0).unsqueeze(-1)

    def __call__(self, out: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]
                 ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """out: MultiTaskNet.forward output; targets: batch_idx (M,), cls (M,), boxes (M, 4) xyxy
        net px, kpts (M, K, 3) [kpt], masks (M, S/4, S/4) [seg].
        Returns (total with grad, unweighted parts detached: box, cls, dfl[, kpt, kobj][, seg])."""
        cfg = self.cfg
        box_logits = out["box"].float()
        bs, _, na = box_logits.shape
        device = box_logits.device
        self._to(device)
        anchors, strides = out["anchors"].float(), out["strides"].float()  # (A, 2) grid, (A, 1) px
        pred_distri = box_logits.transpose(1, 2).reshape(bs, na, 4, self.reg_max)  # (B, A, 4, R)
        pred_scores = out["cls"].float().transpose(1, 2)  # (B, A, C)
        # expected ltrb distance per side -> boxes in grid units
        pred_bboxes = dist2bbox(pred_distri.softmax(-1) @ self.proj, anchors)  # (B, A, 4)

        gt_rows, gt_labels, gt_boxes, mask_gt = self._pad_targets(targets, bs, device)
        target_labels, target_bboxes, target_scores, fg, target_gt_idx = self.assigner(
            pred_scores.detach().sigmoid(), pred_bboxes.detach() * strides, anchors * strides,
            gt_labels, gt_boxes, mask_gt)
        tss = target_scores.sum().clamp(min=1)

        parts: dict[str, torch.Tensor] = {}
        parts["cls"] = F.binary_cross_entropy_with_logits(pred_scores, target_scores, reduction="sum") / tss
        n_fg = int(fg.sum())
        if n_fg:
            weight = target_scores.sum(-1)[fg]  # (N,)
            tb_grid = target_bboxes / strides  # (B, A, 4) grid units
            iou = bbox_iou(pred_bboxes[fg], tb_grid[fg], ciou=True).squeeze(-1)
            parts["box"] = ((1.0 - iou) * weight).sum() / tss
            t_ltrb = bbox2dist(anchors, tb_grid, self.reg_max)[fg]  # (N, 4) bins
            parts["dfl"] = (dfl_loss(pred_distri[fg], t_ltrb) * weight).sum() / tss
        else:  # keep every head output in the graph (DDP needs a gradient for every parameter)
            parts["box"] = parts["dfl"] = (box_logits * 0).sum()

        if cfg.has_kpt:
            parts["kpt"], parts["kobj"] = self._keypoint_losses(
                out, targets, fg, n_fg, gt_rows, target_gt_idx, target_labels, target_bboxes, anchors, strides)
        if cfg.has_seg:
            parts["seg"] = self._mask_loss(out, targets, fg, n_fg, gt_rows, target_gt_idx, target_bboxes)

        total = sum(getattr(self.weights, k) * v for k, v in parts.items())
        order = ("box", "cls", "dfl", "kpt", "kobj", "seg")
        return total, {k: parts[k].detach() for k in order if k in parts}

    def _keypoint_losses(self, out, targets, fg, n_fg, gt_rows, target_gt_idx, target_labels,
                         target_bboxes, anchors, strides):
        raw = out["kpt"].float()
        if not n_fg:
            z = (raw * 0).sum()
            return z, z
        k = self.cfg.num_keypoints
        bs, _, na = raw.shape
        gt_kpts = targets["kpts"].to(raw.device).float()
        if gt_kpts.shape[1:] != (k, 3):
            raise ValueError(f"targets kpts: expected (M, {k}, 3), got {tuple(gt_kpts.shape)}")
        pred = raw.view(bs, k, 3, na).permute(0, 3, 1, 2)[fg]  # (N, K, 3) raw
        b_idx = torch.nonzero(fg)[:, 0]
        a_idx = torch.nonzero(fg)[:, 1]
        # Ultralytics decode: (2 raw + anchor - 0.5) * stride, net px
        xy = (pred[..., :2] * 2.0 + (anchors[a_idx, None, :] - 0.5)) * strides[a_idx, None, :]
        gt = gt_kpts[gt_rows[b_idx, target_gt_idx[fg]]]  # (N, K, 3)
        cls = target_labels[fg]
        perms = self.perm_table[cls]  # (N, P, K)
        n = torch.arange(n_fg, device=raw.device)
        gt_p = gt[n[:, None, None], perms]  # (N, P, K, 3): gt_p[:, p, k] = gt[:, perms[p, k]]
        tb = target_bboxes[fg]
        area = (tb[:, 2] - tb[:, 0]) * (tb[:, 3] - tb[:, 1])  # GT box area, px^2
        sig = self.sigmas[cls]  # (N, K)
        per_perm = keypoint_oks_loss(xy[:, None], gt_p, sig[:, None], area[:, None])  # (N, P)
        if self.sigmas_fine is not None:
            fine = keypoint_oks_loss(xy[:, None], gt_p, self.sigmas_fine[cls][:, None], area[:, None])
            per_perm = (1.0 - self.fine_weight) * per_perm + self.fine_weight * fine
        best = per_perm.argmin(1)
        kpt = per_perm[n, best].mean()
        vis = (gt_p[n, best, :, 2] > 0).float()  # (N, K) visibility under the chosen permutation
        kobj = F.binary_cross_entropy_with_logits(pred[..., 2], vis)
        return kpt, kobj

    def _mask_loss(self, out, targets, fg, n_fg, gt_rows, target_gt_idx, target_bboxes):
        coef = out["coef"].float().transpose(1, 2)  # (B, A, nm)
        proto = out["proto"].float()  # (B, nm, h, w)
        if not n_fg:
            return (coef * 0).sum() + (proto * 0).sum()
        masks = targets["masks"].to(proto.device).float()
        if masks.shape[1:] != proto.shape[2:]:
            raise ValueError(f"targets masks: expected (M, {proto.shape[2]}, {proto.shape[3]}) "
                             f"(proto resolution), got {tuple(masks.shape)}")
        loss = (proto * 0).sum()
        # one image at a time: (n_fg_i, h, w) logits per image instead of the whole batch's. The
        # images come from unbind, not proto[b]: each proto[b]'s backward would allocate and zero a
        # whole (B, nm, h, w) gradient (at batch 16 about 15 ms of a 650 ms CPU step), where
        # unbind's backward stacks the B slices once
        coefs, protos = coef.unbind(0), proto.unbind(0)
        for b in range(proto.shape[0]):
            fgb = fg[b]
            if not fgb.any():
                continue
            gt_m = masks[gt_rows[b, target_gt_idx[b][fgb]]]  # (n, h, w)
            logits = torch.einsum("in,nhw->ihw", coefs[b][fgb], protos[b])
            bce = F.binary_cross_entropy_with_logits(logits, gt_m, reduction="none")
            xyxy = target_bboxes[b][fgb] / PROTO_STRIDE  # proto px
            area = ((xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])).clamp(min=_EPS)
            loss = loss + (crop_mask(bce, xyxy).sum((1, 2)) / area).sum()
        return loss / n_fg
