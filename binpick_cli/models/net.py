"""The multi-task network of paper 000 (§2.2, Fig. 3): a YOLOv8 backbone (C2f + SPPF), PAN-FPN neck
and one anchor-free decoupled head at strides 8/16/32 that predicts, per anchor, DFL box logits,
class logits, mask coefficients (with a prototype net on P3) and keypoints (x, y, visibility).

The layout reproduces Ultralytics' yolov8.yaml layer for layer (same channels, repeats, head
widths and initialisation), so the single-task variants (NetConfig.tasks without "seg" or "kpt")
have exactly the parameter counts of yolov8n-pose / yolov8n-seg and comparisons are like for like.

Coordinates: continuous pixels of the network input (image corner at (0, 0)); anchor centres at
(cell index + 0.5) * stride.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from binpick_cli.models.assigner import dist2bbox, make_anchors
from binpick_cli.models.blocks import C2f, DFL, SPPF, Conv, Proto, make_divisible
from binpick_cli.models.config import SCALES, STRIDES, NetConfig


def _branch(c_in: int, c_hidden: int, c_out: int) -> nn.Sequential:
    """Two 3x3 Convs and a 1x1 prediction conv (with bias): one head branch at one stride."""
    return nn.Sequential(Conv(c_in, c_hidden, 3), Conv(c_hidden, c_hidden, 3), nn.Conv2d(c_hidden, c_out, 1))


class MultiTaskHead(nn.Module):
    """Decoupled head on the three neck outputs ch = (P3, P4, P5 channels).

    cv2: box DFL logits (4*reg_max), cv3: class logits (C), cv4_coef: mask coefficients (nm) and
    proto: prototypes from P3 [seg], cv4_kpt: keypoints (3K) [kpt]. Branch widths as Ultralytics
    Detect / Segment / Pose."""

    def __init__(self, nc: int, ch: tuple[int, int, int], reg_max: int, nk: int, nm: int, npr: int):
        super().__init__()
        self.nc, self.reg_max, self.nk, self.nm = nc, reg_max, nk, nm
        c2 = max(16, ch[0] // 4, 4 * reg_max)
        c3 = max(ch[0], min(nc, 100))
        self.cv2 = nn.ModuleList(_branch(x, c2, 4 * reg_max) for x in ch)
        self.cv3 = nn.ModuleList(_branch(x, c3, nc) for x in ch)
        if nm:
            self.proto = Proto(ch[0], npr, nm)
            c4 = max(ch[0] // 4, nm)
            self.cv4_coef = nn.ModuleList(_branch(x, c4, nm) for x in ch)
        if nk:
            c4k = max(ch[0] // 4, nk)
            self.cv4_kpt = nn.ModuleList(_branch(x, c4k, nk) for x in ch)
        self.dfl = DFL(reg_max)
        self._bias_init()

    def _bias_init(self) -> None:
        """Ultralytics Detect.bias_init: box logits start at 1.0; class logits at a prior of
        ~5 objects per 640 px image spread over the classes and the cells of each stride."""
        with torch.no_grad():
            for a, b, s in zip(self.cv2, self.cv3, STRIDES):
                a[-1].bias.fill_(1.0)
                b[-1].bias.fill_(math.log(5 / self.nc / (640 / s) ** 2))

    def forward(self, feats: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        b = feats[0].shape[0]

        def flat(branches: nn.ModuleList) -> torch.Tensor:
            # per stride (B, c, h, w) -> (B, c, h*w), concatenated in stride order, row-major
            return torch.cat([m(f).view(b, -1, f.shape[2] * f.shape[3]) for m, f in zip(branches, feats)], 2)

        anchors, strides = make_anchors([f.shape[2:] for f in feats], STRIDES, dtype=feats[0].dtype,
                                        device=feats[0].device)
        out = {"box": flat(self.cv2), "cls": flat(self.cv3)}
        if self.nk:
            out["kpt"] = flat(self.cv4_kpt)
        if self.nm:
            out["coef"] = flat(self.cv4_coef)
            out["proto"] = self.proto(feats[0])
        out["anchors"] = anchors
        out["strides"] = strides
        return out


class MultiTaskNet(nn.Module):
    """YOLOv8 multi-task network built from a NetConfig (scale n / s / m, heads from cfg.tasks).

    forward(x (B, in_channels, S, S) in [0, 1], S a multiple of 32) -> dict, in train and eval:
      box (B, 4*reg_max, A) DFL logits; cls (B, C, A) logits; kpt (B, 3K, A) raw [x0, y0, v0, ...]
      [kpt]; coef (B, nm, A) and proto (B, nm, S/4, S/4) [seg]; anchors (A, 2) grid units
      (cell + 0.5); strides (A, 1) px. A = sum over strides 8, 16, 32 of (S/s)^2."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        depth, width, max_ch = SCALES[cfg.scale]

        def ch(c: int) -> int:
            return make_divisible(min(c, max_ch) * width, 8)

        def rep(n: int) -> int:
            return max(round(n * depth), 1) if n > 1 else n

        # backbone (yolov8.yaml layers 0-9)
        self.stem = Conv(cfg.in_channels, ch(64), 3, 2)  # P1/2
        self.down1 = Conv(ch(64), ch(128), 3, 2)  # P2/4
        self.c2f1 = C2f(ch(128), ch(128), rep(3), shortcut=True)
        self.down2 = Conv(ch(128), ch(256), 3, 2)  # P3/8
        self.c2f2 = C2f(ch(256), ch(256), rep(6), shortcut=True)
        self.down3 = Conv(ch(256), ch(512), 3, 2)  # P4/16
        self.c2f3 = C2f(ch(512), ch(512), rep(6), shortcut=True)
        self.down4 = Conv(ch(512), ch(1024), 3, 2)  # P5/32
        self.c2f4 = C2f(ch(1024), ch(1024), rep(3), shortcut=True)
        self.sppf = SPPF(ch(1024), ch(1024), 5)
        # PAN-FPN neck (layers 10-21): top-down, then bottom-up
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.td_p4 = C2f(ch(1024) + ch(512), ch(512), rep(3))
        self.td_p3 = C2f(ch(512) + ch(256), ch(256), rep(3))  # P3 out
        self.bu_down3 = Conv(ch(256), ch(256), 3, 2)
        self.bu_p4 = C2f(ch(256) + ch(512), ch(512), rep(3))  # P4 out
        self.bu_down4 = Conv(ch(512), ch(512), 3, 2)
        self.bu_p5 = C2f(ch(512) + ch(1024), ch(1024), rep(3))  # P5 out
        # head (layer 22)
        nk = 3 * cfg.num_keypoints if cfg.has_kpt else 0
        nm = cfg.num_protos if cfg.has_seg else 0
        self.head = MultiTaskHead(cfg.num_classes, (ch(256), ch(512), ch(1024)), cfg.reg_max, nk, nm, ch(256))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.c2f1(self.down1(self.stem(x)))
        p3 = self.c2f2(self.down2(x))
        p4 = self.c2f3(self.down3(p3))
        p5 = self.sppf(self.c2f4(self.down4(p4)))
        t4 = self.td_p4(torch.cat([self.up(p5), p4], 1))
        n3 = self.td_p3(torch.cat([self.up(t4), p3], 1))
        n4 = self.bu_p4(torch.cat([self.bu_down3(n3), t4], 1))
        n5 = self.bu_p5(torch.cat([self.bu_down4(n4), p5], 1))
        return self.head([n3, n4, n5])

    def decode(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw forward output -> boxes (B, A, 4) xyxy net px, scores (B, A, C) sigmoid, kpts
        (B, A, K, 3) x, y net px + sigmoid visibility [kpt], coef (B, A, nm) and proto [seg]."""
        anchors, strides = out["anchors"], out["strides"]
        dist = self.head.dfl(out["box"]).transpose(1, 2)  # (B, A, 4) ltrb, grid units
        res = {"boxes": dist2bbox(dist, anchors) * strides, "scores": out["cls"].sigmoid().transpose(1, 2)}
        if "kpt" in out:
            b, _, a = out["kpt"].shape
            k = self.cfg.num_keypoints
            raw = out["kpt"].view(b, k, 3, a).permute(0, 3, 1, 2)  # (B, A, K, 3)
            xy = (raw[..., :2] * 2.0 + (anchors[:, None, :] - 0.5)) * strides[:, None, :]
            res["kpts"] = torch.cat([xy, raw[..., 2:].sigmoid()], -1)
        if "coef" in out:
            res["coef"] = out["coef"].transpose(1, 2)
            res["proto"] = out["proto"]
        return res


class ExportModule(nn.Module):
    """Inference wrapper shared by the PyTorch and the ONNX paths of `infer`.

    forward(x (B, in_channels, S, S)) -> (pred (B, A, 4 + C + 3K + nm), proto (B, nm, S/4, S/4)):
    pred = [boxes xyxy net px, class probabilities, keypoints (x, y, vis) * K, mask coefficients];
    parts of absent tasks have zero width (proto is (B, 0, S/4, S/4) without the seg task).
    Put the net in eval mode first: the wrapper takes the net's mode (a new nn.Module would be in
    training mode, and torch.onnx.export restores that mode afterwards, switching the net's
    BatchNorms to batch statistics)."""

    def __init__(self, net: MultiTaskNet):
        super().__init__()
        self.net = net
        self.train(net.training)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return pack_outputs(self.net.decode(self.net(x)), x)


def memory_format_for(device: str | torch.device) -> torch.memory_format:
    """The tensor layout the network runs fastest in on `device`: channels-last (NHWC) on a CPU,
    where oneDNN's convolutions are NHWC natively (infer's forward about 25 % faster), else
    PyTorch's default. Outputs agree with the default layout to float rounding. Training keeps
    PyTorch's default: a bfloat16 step alone ran about 10 % faster channels-last, but whole
    training loops did not (paired runs 0.82-1.24x, median about 0.9x)."""
    return torch.channels_last if torch.device(device).type == "cpu" else torch.contiguous_format


def for_inference(net: MultiTaskNet, device: str | torch.device = "cpu") -> MultiTaskNet:
    """`net` made ready to run, in place, and returned: eval mode, every Conv block's BatchNorm
    folded into its convolution (torch.nn.utils.fusion.fuse_conv_bn_eval: the block then runs
    conv + SiLU, about 10 % less forward time on a CPU), moved to `device` in
    memory_format_for(device). Outputs equal the eval-mode net's to float rounding. A folded net
    has no BatchNorm left and cannot be trained or saved as a checkpoint of its architecture."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    from binpick_cli.models.blocks import Conv

    net.eval()
    for m in net.modules():
        if isinstance(m, Conv) and isinstance(m.bn, nn.BatchNorm2d):
            m.conv, m.bn = fuse_conv_bn_eval(m.conv, m.bn), nn.Identity()
    return net.to(device).to(memory_format=memory_format_for(device))


def pack_outputs(d: dict[str, torch.Tensor], x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MultiTaskNet.decode's dict -> ExportModule's (pred, proto) layout; x is the network input
    (only its shape is used, for the empty proto of a net without the seg task)."""
    parts = [d["boxes"], d["scores"]]
    if "kpts" in d:
        parts.append(d["kpts"].flatten(2))
    if "coef" in d:
        parts.append(d["coef"])
        proto = d["proto"]
    else:
        proto = x[:, :0, ::4, ::4]  # (B, 0, S/4, S/4): same layout, traceable without a constant
    return torch.cat(parts, -1), proto


def count_params(model: nn.Module) -> int:
    """All parameters, trainable or not (the DFL weight included), as Ultralytics counts them."""
    return sum(p.numel() for p in model.parameters())


def gflops(model: nn.Module, size: int = 640, in_channels: int | None = None) -> float:
    """GFLOPs (2 x multiply-accumulates, as Ultralytics reports) of one forward at batch 1 and
    size x size input. Counted on a meta-device copy: no compute, the model is not touched."""
    from torch.utils.flop_counter import FlopCounterMode

    if in_channels is None:
        in_channels = model.cfg.in_channels if isinstance(model, MultiTaskNet) else 3
    meta = copy.deepcopy(model).to("meta").eval()
    x = torch.zeros(1, in_channels, size, size, device="meta")
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        meta(x)
    return counter.get_total_flops() / 1e9
