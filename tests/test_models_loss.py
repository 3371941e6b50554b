"""Assigner and loss of the multi-task network against hand-computed values; symmetry-aware
keypoints; degenerate batches; a tiny overfit."""

from __future__ import annotations

import math

import pytest
import torch

from binpick_cli.models.assigner import TaskAlignedAssigner, bbox2dist, bbox_iou, dist2bbox, make_anchors
from binpick_cli.models.config import NetConfig
from binpick_cli.models.loss import LossWeights, MultiTaskLoss, dfl_loss, keypoint_oks_loss
from binpick_cli.models.net import MultiTaskNet

S = 64  # network input side, px
SIZES = [(S // 8, S // 8), (S // 16, S // 16), (S // 32, S // 32)]


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny tensors on a shared 2-core machine: one intra-op thread runs several times faster than
    two contending ones. Restored after each test."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def ciou_ref(b1, b2):
    """CIoU of two xyxy boxes written out with python math (no eps)."""
    w1, h1, w2, h2 = b1[2] - b1[0], b1[3] - b1[1], b2[2] - b2[0], b2[3] - b2[1]
    iw = max(0.0, min(b1[2], b2[2]) - max(b1[0], b2[0]))
    ih = max(0.0, min(b1[3], b2[3]) - max(b1[1], b2[1]))
    inter = iw * ih
    iou = inter / (w1 * h1 + w2 * h2 - inter)
    c2 = (max(b1[2], b2[2]) - min(b1[0], b2[0])) ** 2 + (max(b1[3], b2[3]) - min(b1[1], b2[1])) ** 2
    rho2 = ((b1[0] + b1[2]) / 2 - (b2[0] + b2[2]) / 2) ** 2 + ((b1[1] + b1[3]) / 2 - (b2[1] + b2[3]) / 2) ** 2
    v = 4 / math.pi**2 * (math.atan(w2 / h2) - math.atan(w1 / h1)) ** 2
    alpha = v / (v - iou + 1) if v else 0.0
    return iou - rho2 / c2 - alpha * v


def test_ciou_hand_value():
    b1, b2 = (0.0, 0.0, 4.0, 2.0), (1.0, 1.0, 4.0, 5.0)
    # by hand: inter 3 x 1, union 8 + 12 - 3 = 17; enclosing 4 x 5 -> c^2 = 41;
    # centres (2, 1), (2.5, 3) -> rho^2 = 4.25; v = 4/pi^2 (atan(3/4) - atan(2))^2
    iou = 3 / 17
    v = 4 / math.pi**2 * (math.atan(0.75) - math.atan(2.0)) ** 2
    expected = iou - 4.25 / 41 - v / (v - iou + 1) * v
    assert ciou_ref(b1, b2) == pytest.approx(expected, abs=1e-12)
    got = bbox_iou(torch.tensor(b1, dtype=torch.float64), torch.tensor(b2, dtype=torch.float64), ciou=True)
    assert got.item() == pytest.approx(expected, abs=1e-6)
    plain = bbox_iou(torch.tensor(b1), torch.tensor(b2))
    assert plain.item() == pytest.approx(iou, abs=1e-6)
    same = bbox_iou(torch.tensor(b1), torch.tensor(b1), ciou=True)
    assert same.item() == pytest.approx(1.0, abs=1e-6)


def test_box_encodings_round_trip():
    anchors, strides = make_anchors(SIZES, (8, 16, 32))
    assert anchors.shape == (84, 2) and strides.shape == (84, 1)
    d = torch.tensor([1.0, 2.0, 3.0, 4.5]).expand(84, 4)
    box = dist2bbox(d, anchors)
    assert torch.allclose(bbox2dist(anchors, box, 16), d)
    assert bbox2dist(anchors, box + torch.tensor([-40.0, 0, 40, 0]), 16)[:, 0].max() == pytest.approx(14.99)


def _assign_case():
    """Four anchors on a row (px), two GTs sharing anchor 1; predictions chosen by hand."""
    anc = torch.tensor([[5.0, 5.0], [15.0, 5.0], [25.0, 5.0], [35.0, 5.0]])
    gts = [(0.0, 0.0, 20.0, 10.0), (10.0, 0.0, 40.0, 10.0)]  # class 0, class 1
    pds = [(0.0, 0.0, 20.0, 10.0), (10.0, 0.0, 30.0, 10.0), (20.0, 0.0, 40.0, 10.0), (30.0, 0.0, 40.0, 10.0)]
    scores = [[0.9, 0.1], [0.5, 0.6], [0.1, 0.8], [0.1, 0.9]]
    return anc, gts, pds, scores


def test_assigner_hand_case():
    anc, gts, pds, scores = _assign_case()
    # by hand, topk 2: GT0 contains anchors 0, 1; GT1 contains anchors 1, 2, 3.
    # t = s^0.5 CIoU^6: GT1's top 2 are anchors 2 and 1 (anchor 3 has CIoU ~ 1/3). Anchor 1 is
    # kept by both GTs and goes to GT1 (CIoU ~0.6 vs ~0.3). Anchor 3 is background.
    ov = {(g, a): max(0.0, ciou_ref(gts[g], pds[a])) for g in range(2) for a in range(4)}
    t = {(g, a): scores[a][g] ** 0.5 * ov[g, a] ** 6 for g in range(2) for a in range(4)}
    assert t[1, 3] < t[1, 1] < t[1, 2] and ov[1, 1] > ov[0, 1]
    # normalised scores: t / (GT's max t) * (GT's max CIoU), over the anchors each GT keeps
    exp_scores = torch.zeros(4, 2, dtype=torch.float64)
    exp_scores[0, 0] = t[0, 0] / t[0, 0] * ov[0, 0]
    exp_scores[1, 1] = t[1, 1] / t[1, 2] * max(ov[1, 1], ov[1, 2])
    exp_scores[2, 1] = t[1, 2] / t[1, 2] * max(ov[1, 1], ov[1, 2])

    assigner = TaskAlignedAssigner(topk=2, num_classes=2, alpha=0.5, beta=6.0)
    f64 = dict(dtype=torch.float64)
    labels, boxes, tscores, fg, gt_idx = assigner(
        torch.tensor([scores], **f64), torch.tensor([pds], **f64), anc.double(),
        torch.tensor([[[0], [1]]]), torch.tensor([gts], **f64), torch.ones(1, 2, 1))
    assert fg[0].tolist() == [True, True, True, False]
    assert gt_idx[0, :3].tolist() == [0, 1, 1] and labels[0, :3].tolist() == [0, 1, 1]
    assert torch.equal(boxes[0, :3], torch.tensor([gts[0], gts[1], gts[1]], **f64))
    assert torch.allclose(tscores[0], exp_scores, atol=1e-6)


def test_assigner_batched_with_padding_and_empty_images():
    anc, gts, pds, scores = _assign_case()
    assigner = TaskAlignedAssigner(topk=2, num_classes=2)
    # image 0: the hand case; image 1: no GT (padding rows only)
    pd_scores = torch.tensor([scores, scores])
    pd_boxes = torch.tensor([pds, pds])
    gt_boxes = torch.tensor([gts, [(0.0, 0.0, 0.0, 0.0)] * 2])
    mask_gt = torch.tensor([[[1.0], [1.0]], [[0.0], [0.0]]])
    labels, boxes, tscores, fg, gt_idx = assigner(pd_scores, pd_boxes, anc, torch.tensor([[[0], [1]], [[0], [0]]]),
                                                  gt_boxes, mask_gt)
    single = assigner(pd_scores[:1], pd_boxes[:1], anc, torch.tensor([[[0], [1]]]), gt_boxes[:1], mask_gt[:1])
    assert torch.equal(fg[:1], single[3]) and torch.allclose(tscores[:1], single[2])
    assert not fg[1].any() and tscores[1].eq(0).all()
    # no GT at all in the batch
    out = assigner(pd_scores, pd_boxes, anc, torch.zeros(2, 0, 1, dtype=torch.long), torch.zeros(2, 0, 4),
                   torch.zeros(2, 0, 1))
    assert not out[3].any() and out[2].eq(0).all()


def test_dfl_loss_hand_value():
    logits = torch.tensor([[[0.0, 1.0, 2.0, 0.5], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 3.0, 0.0], [0.2, 0.1, 0.0, 0.3]]])
    target = torch.tensor([[1.3, 0.0, 2.5, 3.7]])  # 3.7 is clamped to 4 - 1.01 = 2.99

    def side(z, t):
        lse = math.log(sum(math.exp(v) for v in z))
        tl = int(t)
        wl = tl + 1 - t
        return wl * (lse - z[tl]) + (1 - wl) * (lse - z[tl + 1])

    expected = sum(side(z, t) for z, t in zip(logits[0].tolist(), [1.3, 0.0, 2.5, 2.99])) / 4
    assert dfl_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)


def test_oks_keypoint_loss_hand_value():
    pred = torch.tensor([[[10.0, 10.0], [20.0, 20.0], [0.0, 0.0]]])
    gt = torch.tensor([[[13.0, 14.0, 2.0], [20.0, 22.0, 1.0], [50.0, 50.0, 0.0]]])  # third unlabelled
    sigmas = torch.tensor([[0.1, 0.2, 0.3]])
    area = torch.tensor([100.0])
    # e = d / ((2 sigma)^2 area 2): 25 / (0.04 * 200) = 3.125 and 4 / (0.16 * 200) = 0.125;
    # K / n_labelled = 3 / 2, mean over the 3 keypoints
    expected = 1.5 * ((1 - math.exp(-3.125)) + (1 - math.exp(-0.125))) / 3
    assert keypoint_oks_loss(pred, gt, sigmas, area).item() == pytest.approx(expected, rel=1e-6)
    none_labelled = gt.clone()
    none_labelled[..., 2] = 0
    assert keypoint_oks_loss(pred, none_labelled, sigmas, area).item() == 0.0


def _cfg(**kw) -> NetConfig:
    return NetConfig(num_classes=2, num_keypoints=4, num_protos=4, **kw)


def _random_out(cfg: NetConfig, b: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    anchors, strides = make_anchors(SIZES, (8, 16, 32))
    a = anchors.shape[0]
    out = {"box": torch.randn(b, 4 * cfg.reg_max, a, generator=g),
           "cls": torch.randn(b, cfg.num_classes, a, generator=g), "anchors": anchors, "strides": strides}
    if cfg.has_kpt:
        out["kpt"] = torch.randn(b, 3 * cfg.num_keypoints, a, generator=g)
    if cfg.has_seg:
        out["coef"] = torch.randn(b, cfg.num_protos, a, generator=g)
        out["proto"] = torch.randn(b, cfg.num_protos, S // 4, S // 4, generator=g)
    for v in out.values():
        v.requires_grad_(v.is_floating_point() and v.dim() > 2)
    return out


def _box_mask(box, size=S // 4) -> torch.Tensor:
    m = torch.zeros(size, size)
    x1, y1, x2, y2 = (int(round(v / 4)) for v in box)
    m[y1:y2, x1:x2] = 1
    return m


def _targets() -> dict:
    boxes = torch.tensor([[8.0, 8.0, 56.0, 40.0], [20.0, 30.0, 60.0, 62.0], [4.0, 4.0, 44.0, 60.0]])
    kpts = torch.zeros(3, 4, 3)
    for i, (x1, y1, x2, y2) in enumerate(boxes.tolist()):
        kpts[i, :, :2] = torch.tensor([[x1, y1], [x2, y1], [x2, y2], [x1, y2]]) + torch.tensor([1.0, 2.0])
    kpts[:, :, 2] = torch.tensor([2.0, 0.0, 2.0, 1.0])  # keypoint 1 unlabelled
    return {"batch_idx": torch.tensor([0, 0, 1]), "cls": torch.tensor([0, 1, 0]), "boxes": boxes, "kpts": kpts,
            "masks": torch.stack([_box_mask(b) for b in boxes.tolist()])}


# class 0: a planar part whose 180 deg turn maps corner k to corner (k + 2) % 4; class 1: none
PERMS = [torch.tensor([[0, 1, 2, 3], [2, 3, 0, 1]]), torch.tensor([[0, 1, 2, 3]])]


def test_loss_parts_and_total():
    cfg = _cfg()
    w = LossWeights(box=1.0, cls=2.0, dfl=3.0, kpt=4.0, kobj=5.0, seg=6.0)
    loss = MultiTaskLoss(cfg, w, kpt_sigmas=torch.full((2, 4), 0.1), kpt_perms=PERMS)
    out = _random_out(cfg)
    total, parts = loss(out, _targets())
    assert list(parts) == ["box", "cls", "dfl", "kpt", "kobj", "seg"]
    assert all(torch.isfinite(v) and v > 0 and not v.requires_grad for v in parts.values())
    expected = sum(getattr(w, k) * v for k, v in parts.items())
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)
    total.backward()
    assert all(torch.isfinite(v.grad).all() for v in out.values() if v.requires_grad)
    # single-task variants report only their parts
    for tasks, keys in [(("det",), ["box", "cls", "dfl"]), (("det", "seg"), ["box", "cls", "dfl", "seg"]),
                        (("det", "kpt"), ["box", "cls", "dfl", "kpt", "kobj"])]:
        c = _cfg(tasks=tasks)
        assert list(MultiTaskLoss(c)(_random_out(c), _targets())[1]) == keys


def test_symmetry_declared_permutation_leaves_keypoint_losses_unchanged():
    cfg = _cfg()
    loss = MultiTaskLoss(cfg, kpt_sigmas=torch.full((2, 4), 0.1), kpt_perms=PERMS)
    out = _random_out(cfg, seed=3)
    tg = _targets()
    _, base = loss(out, tg)

    def permuted(rows, perm):
        t = dict(tg)
        t["kpts"] = tg["kpts"].clone()
        t["kpts"][rows] = tg["kpts"][rows][:, perm]
        return loss(out, t)[1]

    turned = permuted([0, 2], [2, 3, 0, 1])  # class 0 objects turned by their declared symmetry
    assert torch.equal(turned["kpt"], base["kpt"]) and torch.equal(turned["kobj"], base["kobj"])
    assert all(torch.equal(turned[k], base[k]) for k in ("box", "cls", "dfl", "seg"))
    # a permutation that is not declared is a different labelling and costs something else
    for rows, perm in [([0, 2], [1, 0, 2, 3]), ([1], [2, 3, 0, 1])]:
        other = permuted(rows, perm)
        assert not torch.equal(other["kpt"], base["kpt"]) and not torch.equal(other["kobj"], base["kobj"])
    # without the declared symmetry the turn changes the loss too
    plain = MultiTaskLoss(cfg, kpt_sigmas=torch.full((2, 4), 0.1))
    t = dict(tg)
    t["kpts"] = tg["kpts"].clone()
    t["kpts"][[0, 2]] = tg["kpts"][[0, 2]][:, [2, 3, 0, 1]]
    assert not torch.equal(plain(out, t)[1]["kpt"], plain(out, tg)[1]["kpt"])


def test_symmetric_loss_is_the_minimum_over_permutations():
    cfg = _cfg()
    out = _random_out(cfg, seed=5)
    tg = _targets()
    sym = MultiTaskLoss(cfg, kpt_sigmas=torch.full((2, 4), 0.1), kpt_perms=PERMS)(out, tg)[1]["kpt"]
    plain = MultiTaskLoss(cfg, kpt_sigmas=torch.full((2, 4), 0.1))
    t = dict(tg)
    t["kpts"] = tg["kpts"].clone()
    t["kpts"][[0, 2]] = tg["kpts"][[0, 2]][:, [2, 3, 0, 1]]
    assert sym <= plain(out, tg)[1]["kpt"] and sym <= plain(out, t)[1]["kpt"]


def test_fine_sigma_term_mixes_two_oks_losses():
    """kpt with fine sigmas = (1 - w) kpt at the wide sigmas + w kpt at the fine ones, per anchor
    under one permutation choice; every other part is unchanged; w = 0 is the plain loss."""
    cfg = _cfg()
    out, tg = _random_out(cfg, seed=11), _targets()
    wide, fine = torch.full((2, 4), 0.25), torch.full((2, 4), 0.05)
    base = MultiTaskLoss(cfg, kpt_sigmas=wide)(out, tg)[1]
    only_fine = MultiTaskLoss(cfg, kpt_sigmas=fine)(out, tg)[1]
    for w in (0.0, 0.3, 1.0):
        mixed = MultiTaskLoss(cfg, kpt_sigmas=wide, kpt_sigmas_fine=fine, kpt_fine_weight=w)(out, tg)[1]
        # identity permutation only: the mean of the mix is the mix of the means
        assert mixed["kpt"].item() == pytest.approx((1 - w) * base["kpt"].item() + w * only_fine["kpt"].item(),
                                                    rel=1e-6)
        assert all(torch.equal(mixed[k], base[k]) for k in ("box", "cls", "dfl", "kobj", "seg"))
    # near the target the tight term pulls harder: 3 px off a 40 x 40 px box
    gt = torch.tensor([[[20.0, 20.0, 2.0]]])
    pred = torch.tensor([[[23.0, 20.0]]], requires_grad=True)
    area = torch.tensor([1600.0])
    grads = []
    for s in (0.25, 0.05):
        g, = torch.autograd.grad(keypoint_oks_loss(pred, gt, torch.tensor([[s]]), area).sum(), pred)
        grads.append(g[0, 0, 0].item())
    assert grads[1] > 10 * grads[0] > 0
    with pytest.raises(ValueError, match="kpt_fine_weight"):
        MultiTaskLoss(cfg, kpt_sigmas_fine=fine, kpt_fine_weight=1.5)
    with pytest.raises(ValueError, match="kpt_sigmas_fine"):
        MultiTaskLoss(cfg, kpt_fine_weight=0.5)
    with pytest.raises(ValueError, match="kpt_sigmas"):
        MultiTaskLoss(cfg, kpt_sigmas_fine=torch.ones(2, 3), kpt_fine_weight=0.5)


def _perfect_out(cfg: NetConfig, box, kpts, mask) -> dict:
    """Hand-built predictions that match one GT (class 0) at every anchor inside its box."""
    anchors, strides = make_anchors(SIZES, (8, 16, 32))
    a, r = anchors.shape[0], cfg.reg_max
    centres = anchors * strides
    inside = ((centres[:, 0] > box[0]) & (centres[:, 0] < box[2]) & (centres[:, 1] > box[1]) & (centres[:, 1] < box[3]))
    d = bbox2dist(anchors, torch.tensor(box) / strides, r)  # (A, 4) bins
    tl = d.floor().long()
    wl = tl + 1 - d
    probs = torch.zeros(a, 4, r)
    probs.scatter_(-1, tl[..., None], wl[..., None])
    probs.scatter_add_(-1, (tl + 1)[..., None], (1 - wl)[..., None])
    box_logits = probs.clamp(min=1e-12).log()  # softmax gives back probs: expectation = d exactly
    cls = torch.full((cfg.num_classes, a), -16.0)
    cls[0, inside] = 16.0
    xy = kpts[:, :2]
    raw_xy = (xy[None] / strides[:, None] - anchors[:, None] + 0.5) / 2  # (A, K, 2)
    vis = torch.where(kpts[:, 2] > 0, 12.0, -12.0).expand(a, -1)
    kpt = torch.cat([raw_xy, vis[..., None]], -1).reshape(a, -1).T  # (3K, A)
    coef = torch.zeros(cfg.num_protos, a)
    coef[0] = 1.0
    proto = torch.zeros(cfg.num_protos, S // 4, S // 4)
    proto[0] = 12.0 * (2 * mask - 1)
    return {"box": box_logits.reshape(a, 4 * r).T[None], "cls": cls[None], "kpt": kpt[None], "coef": coef[None],
            "proto": proto[None], "anchors": anchors, "strides": strides}, inside, d


def test_perfect_predictions_reach_the_minimum():
    cfg = _cfg()
    # 32 x 16 px box: 9 anchor centres inside (8 at stride 8, 1 at stride 32) <= topk, so all are fg
    box = (8.0, 8.0, 40.0, 24.0)
    kpts = torch.tensor([[8.0, 8.0, 2.0], [40.0, 8.0, 2.0], [40.0, 24.0, 1.0], [8.0, 24.0, 0.0]])
    mask = _box_mask(box)
    tg = {"batch_idx": torch.tensor([0]), "cls": torch.tensor([0]), "boxes": torch.tensor([box]),
          "kpts": kpts[None], "masks": mask[None]}
    out, inside, d = _perfect_out(cfg, box, kpts, mask)
    assert int(inside.sum()) == 9
    loss = MultiTaskLoss(cfg)
    _, perfect = loss(out, tg)
    for k in ("box", "cls", "kpt", "kobj", "seg"):
        assert perfect[k] < 1e-4, k
    # DFL cannot go below the entropy of the two-bin target: mean over fg anchors and sides
    wl = (d.floor() + 1 - d)[inside]
    entropy = -(wl * wl.clamp(min=1e-12).log() + (1 - wl) * (1 - wl).clamp(min=1e-12).log()).mean()
    assert perfect["dfl"].item() == pytest.approx(entropy.item(), abs=1e-4)
    total_perfect, _ = loss(out, tg)
    total_rnd, rnd = loss(_random_out(cfg, b=1, seed=7), tg)
    assert total_rnd > 10 * total_perfect
    # not dfl: like Ultralytics, box and dfl are weighted by the target scores and divided by
    # max(their sum, 1), so poor boxes (tiny target scores) get tiny weights
    assert all(rnd[k] > 100 * perfect[k] for k in ("box", "cls", "kpt", "kobj", "seg"))


def test_batches_without_targets_are_finite():
    torch.manual_seed(0)
    cfg = _cfg()
    net = MultiTaskNet(cfg)
    loss = MultiTaskLoss(cfg, LossWeights(), kpt_sigmas=torch.full((2, 4), 0.1), kpt_perms=PERMS)
    empty = {"batch_idx": torch.zeros(0, dtype=torch.long), "cls": torch.zeros(0, dtype=torch.long),
             "boxes": torch.zeros(0, 4), "kpts": torch.zeros(0, 4, 3), "masks": torch.zeros(0, S // 4, S // 4)}
    out = net(torch.rand(2, 3, S, S))
    total, parts = loss(out, empty)
    assert torch.isfinite(total) and parts["cls"] > 0
    assert all(parts[k] == 0 for k in ("box", "dfl", "kpt", "kobj", "seg"))
    assert total.item() == pytest.approx(LossWeights().cls * parts["cls"].item())
    total.backward()
    # every trainable parameter gets a (zero or finite) gradient: DDP needs them all in the graph
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters() if p.requires_grad)
    # one image with targets, one without
    tg = _targets()
    keep = tg["batch_idx"] == 0
    some = {k: v[keep] for k, v in tg.items()}
    total, parts = loss(_random_out(cfg), some)
    assert torch.isfinite(total) and all(torch.isfinite(v) for v in parts.values())


def test_bad_loss_inputs():
    cfg = _cfg()
    with pytest.raises(ValueError, match="kpt_perms"):
        MultiTaskLoss(cfg, kpt_perms=[torch.tensor([[1, 0, 2, 3]]), torch.tensor([[0, 1, 2, 3]])])
    with pytest.raises(ValueError, match="kpt_sigmas"):
        MultiTaskLoss(cfg, kpt_sigmas=torch.ones(2, 3))
    with pytest.raises(ValueError, match="loss weight kpt"):
        LossWeights(kpt=-1.0)
    tg = _targets()
    tg["cls"] = torch.tensor([0, 2, 0])
    with pytest.raises(ValueError, match="cls"):
        MultiTaskLoss(cfg)(_random_out(cfg), tg)


def test_tiny_model_overfits_one_image():
    """60 Adam steps (paper 000 §3.1: lr 0.002) on one 64 px image with one white rectangle:
    every loss part falls."""
    torch.manual_seed(0)
    cfg = NetConfig(num_classes=1, num_keypoints=4)
    net = MultiTaskNet(cfg)
    # 40 x 32 px with edges on stride-8 cell centres: the initial (uniform DFL) boxes overlap it
    # enough that box and dfl do not start near 0 from tiny target-score weights, and the best
    # anchors' DFL targets are whole bins (the DFL minimum there is 0, not a two-bin entropy)
    x1, y1, x2, y2 = 12.0, 12.0, 52.0, 44.0
    img = torch.zeros(1, 3, S, S)
    img[:, :, int(y1):int(y2), int(x1):int(x2)] = 1.0
    corners = torch.tensor([[[x1, y1, 2], [x2, y1, 2], [x2, y2, 2], [x1, y2, 2]]])
    tg = {"batch_idx": torch.tensor([0]), "cls": torch.tensor([0]), "boxes": torch.tensor([[x1, y1, x2, y2]]),
          "kpts": corners, "masks": _box_mask((x1, y1, x2, y2))[None]}
    loss = MultiTaskLoss(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=0.002)
    history = []
    for _ in range(60):
        total, parts = loss(net(img), tg)
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(parts)
    _, end = loss(net(img), tg)
    start = history[0]
    assert all(end[k] < start[k] for k in start), {k: (start[k].item(), end[k].item()) for k in start}
