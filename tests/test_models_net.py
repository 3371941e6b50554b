"""MultiTaskNet: the architecture is YOLOv8's (parameter counts equal Ultralytics' published ones),
output layout, decode and the export wrapper."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn

from binpick_cli.models.assigner import make_anchors
from binpick_cli.models.config import NetConfig
from binpick_cli.models.net import ExportModule, MultiTaskNet, count_params, gflops

ALL_TASKS = [("det",), ("det", "seg"), ("det", "kpt"), ("det", "seg", "kpt")]


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny tensors on a shared 2-core machine: one intra-op thread runs several times faster than
    two contending ones. Restored after each test."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _meta_net(**kw) -> MultiTaskNet:
    """Built on the meta device: shapes and counts without allocating or initialising weights."""
    with torch.device("meta"):
        return MultiTaskNet(NetConfig(**kw))


def _fused_params(net: nn.Module) -> int:
    """Parameter count after Ultralytics' Conv+BN fusion (each BN's weight and bias become one
    conv bias): what their '(fused)' summaries print."""
    return count_params(net) - sum(m.num_features for m in net.modules() if isinstance(m, nn.BatchNorm2d))


# Ultralytics model summaries (unfused "YOLOv8x summary: ... parameters" and "(fused)" lines)
@pytest.mark.parametrize("kw, unfused, fused", [
    (dict(num_classes=80, tasks=("det",)), 3_157_200, 3_151_904),  # yolov8n.pt (COCO)
    (dict(num_classes=80, tasks=("det", "seg")), 3_409_968, 3_404_320),  # yolov8n-seg.pt (COCO)
    (dict(num_classes=1, tasks=("det", "seg")), 3_263_811, 3_258_259),  # yolov8n-seg, 1 class
    (dict(num_classes=1, num_keypoints=17, tasks=("det", "kpt")), 3_295_470, 3_289_964),  # yolov8n-pose.pt
    (dict(num_classes=1, num_keypoints=5, tasks=("det", "kpt")), 3_083_424, 3_078_128),  # pose, kpt_shape [5, 3]
    (dict(num_classes=80, scale="s", tasks=("det",)), 11_166_560, None),  # yolov8s.pt
    (dict(num_classes=80, scale="m", tasks=("det",)), 25_902_640, None),  # yolov8m.pt
])
def test_parameter_counts_equal_ultralytics(kw, unfused, fused):
    net = _meta_net(**kw)
    assert count_params(net) == unfused
    if fused is not None:
        assert _fused_params(net) == fused


def test_gflops_at_640_match_ultralytics():
    # Ultralytics (thop) prints 8.7 for yolov8n and 9.2 for yolov8n-pose, which these match.
    # For yolov8n-seg it prints 12.6: thop counts the proto's ConvTranspose2d(64, 64, 2, 2) on the
    # output grid (160^2 * 64 * 64 * 4 MACs = 0.84 GFLOPs) instead of the input grid (0.21);
    # without that 4x over-count its number is 12.0.
    assert gflops(_meta_net(num_classes=80, tasks=("det",)), 640) == pytest.approx(8.7, rel=0.01)
    assert gflops(_meta_net(num_classes=1, num_keypoints=17, tasks=("det", "kpt")), 640) == pytest.approx(9.2, rel=0.01)
    assert gflops(_meta_net(num_classes=80, tasks=("det", "seg")), 640) == pytest.approx(12.0, rel=0.01)


def test_gflops_leaves_the_model_alone():
    net = MultiTaskNet(NetConfig(num_classes=1, tasks=("det",)))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    assert gflops(net, 64) > 0
    assert net.training and all(torch.equal(before[k], v) for k, v in net.state_dict().items())


@pytest.mark.parametrize("tasks", ALL_TASKS)
def test_output_shapes(tasks):
    torch.manual_seed(0)
    c, k, nm, s, b = 3, 4, 32, 64, 2
    net = MultiTaskNet(NetConfig(num_classes=c, num_keypoints=k if "kpt" in tasks else 0, tasks=tasks))
    a = (s // 8) ** 2 + (s // 16) ** 2 + (s // 32) ** 2
    with torch.no_grad():
        outs = [net.train()(torch.rand(b, 3, s, s)), net.eval()(torch.rand(b, 3, s, s))]
    expected = {"box": (b, 64, a), "cls": (b, c, a), "anchors": (a, 2), "strides": (a, 1)}
    if "kpt" in tasks:
        expected["kpt"] = (b, 3 * k, a)
    if "seg" in tasks:
        expected["coef"], expected["proto"] = (b, nm, a), (b, nm, s // 4, s // 4)
    for out in outs:  # same layout in train and eval
        assert {key: tuple(v.shape) for key, v in out.items()} == expected
    dec = net.decode(outs[1])
    assert tuple(dec["boxes"].shape) == (b, a, 4) and tuple(dec["scores"].shape) == (b, a, c)
    assert ("kpts" in dec) == ("kpt" in tasks) and ("coef" in dec) == ("seg" in tasks)
    if "kpt" in tasks:
        assert tuple(dec["kpts"].shape) == (b, a, k, 3)


def test_in_channels_and_anchor_order():
    net = MultiTaskNet(NetConfig(num_classes=1, tasks=("det",), in_channels=4))
    with torch.no_grad():
        out = net.eval()(torch.rand(1, 4, 96, 96))
    anchors, strides = out["anchors"], out["strides"]
    assert anchors.shape == (144 + 36 + 9, 2)
    # stride 8 first, row-major: (x, y) = (col + 0.5, row + 0.5)
    assert anchors[:2].tolist() == [[0.5, 0.5], [1.5, 0.5]] and anchors[12].tolist() == [0.5, 1.5]
    assert strides[:144].eq(8).all() and strides[144:180].eq(16).all() and strides[180:].eq(32).all()
    assert anchors[-1].tolist() == [2.5, 2.5]


def test_head_bias_init():
    net = MultiTaskNet(NetConfig(num_classes=4, tasks=("det",)))
    for box, cls, s in zip(net.head.cv2, net.head.cv3, (8, 16, 32)):
        assert box[-1].bias.eq(1.0).all()
        assert torch.allclose(cls[-1].bias, torch.full((4,), math.log(5 / 4 / (640 / s) ** 2)))
    bn = net.stem.bn
    assert (bn.eps, bn.momentum) == (1e-3, 0.03)


def _raw_out(net: MultiTaskNet, s: int, b: int = 1) -> dict:
    """Hand-built raw output with zeros everywhere, for decode checks."""
    cfg = net.cfg
    sizes = [(s // st, s // st) for st in (8, 16, 32)]
    anchors, strides = make_anchors(sizes, (8, 16, 32))
    a = anchors.shape[0]
    out = {"box": torch.zeros(b, 4 * cfg.reg_max, a), "cls": torch.zeros(b, cfg.num_classes, a),
           "anchors": anchors, "strides": strides}
    if cfg.has_kpt:
        out["kpt"] = torch.zeros(b, 3 * cfg.num_keypoints, a)
    if cfg.has_seg:
        out["coef"] = torch.zeros(b, cfg.num_protos, a)
        out["proto"] = torch.zeros(b, cfg.num_protos, s // 4, s // 4)
    return out


def test_decode_hand_values():
    net = MultiTaskNet(NetConfig(num_classes=2, num_keypoints=2, tasks=("det", "kpt")))
    out = _raw_out(net, 64)
    # anchor 9: stride 8, cell (1, 1) -> centre (12, 12) px. Uniform logits -> 7.5 bins per side.
    # anchor 70: stride 16, cell (2, 1) -> centre (40, 24) px; one-hot left = bin 3, top = bin 0,
    # right = half bin 2 / half bin 4 (-> 3), bottom uniform.
    out["box"][0, 0 * 16 + 3, 70] = 50.0
    out["box"][0, 1 * 16 + 0, 70] = 50.0
    out["box"][0, 2 * 16 + 2, 70] = out["box"][0, 2 * 16 + 4, 70] = 50.0
    out["cls"][0, 1, 9] = math.log(3.0)  # sigmoid -> 0.75
    # keypoint 1 of anchor 70: raw (0.25, -0.5, 0) -> x = (0.5 + 2.5 - 0.5) * 16 = 40,
    # y = (-1 + 1.5 - 0.5) * 16 = 0, visibility sigmoid(0) = 0.5
    out["kpt"][0, 3:6, 70] = torch.tensor([0.25, -0.5, 0.0])
    d = net.decode(out)
    assert torch.allclose(d["boxes"][0, 9], torch.tensor([12 - 60.0, 12 - 60, 12 + 60, 12 + 60]), atol=1e-4)
    assert torch.allclose(d["boxes"][0, 70], torch.tensor([40 - 48.0, 24 - 0, 40 + 48, 24 + 7.5 * 16]), atol=1e-4)
    assert torch.allclose(d["scores"][0, 9], torch.tensor([0.5, 0.75]))
    assert torch.allclose(d["kpts"][0, 70, 1], torch.tensor([40.0, 0.0, 0.5]))
    # keypoint 0 of anchor 9 with raw zeros: ((0 + 1.5 - 0.5) * 8) = 8 px on both axes
    assert torch.allclose(d["kpts"][0, 9, 0], torch.tensor([8.0, 8.0, 0.5]))


@pytest.mark.parametrize("tasks", [("det", "kpt"), ("det", "seg", "kpt"), ("det", "seg")])
def test_export_module_layout(tasks):
    torch.manual_seed(1)
    k, c = 3, 2
    net = MultiTaskNet(NetConfig(num_classes=c, num_keypoints=k if "kpt" in tasks else 0, tasks=tasks,
                                 num_protos=8)).eval()
    exp = ExportModule(net)
    assert not exp.training  # takes the net's mode
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        pred, proto = exp(x)
        d = net.decode(net(x))
    nk = 3 * k if "kpt" in tasks else 0
    nm = 8 if "seg" in tasks else 0
    assert tuple(pred.shape) == (2, 84, 4 + c + nk + nm)
    assert tuple(proto.shape) == (2, nm, 16, 16)
    assert torch.equal(pred[..., :4], d["boxes"]) and torch.equal(pred[..., 4:4 + c], d["scores"])
    if nk:
        assert torch.equal(pred[..., 4 + c:4 + c + nk].view(2, 84, k, 3), d["kpts"])
    if nm:
        assert torch.equal(pred[..., 4 + c + nk:], d["coef"]) and torch.equal(proto, d["proto"])


def test_for_inference_folds_batchnorm_with_the_same_outputs():
    from binpick_cli.models.net import for_inference

    torch.manual_seed(2)
    net = MultiTaskNet(NetConfig(num_classes=2, num_keypoints=3, num_protos=8))
    with torch.no_grad():  # BatchNorm statistics far from the identity, so folding them matters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    ref = ExportModule(net.eval())
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        ref_pred, ref_proto = ref(x)
        given = copy.deepcopy(net)
        fused = for_inference(given, "cpu")
        pred, proto = ExportModule(fused)(x.contiguous(memory_format=torch.channels_last))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert fused is given  # in place, as documented
    assert not fused.training
    convs = [m.weight for m in fused.modules() if isinstance(m, torch.nn.Conv2d) and m.weight.shape[-1] > 1]
    assert convs and all(w.is_contiguous(memory_format=torch.channels_last) for w in convs)
    torch.testing.assert_close(pred, ref_pred, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(proto, ref_proto, rtol=1e-4, atol=1e-4)
    # the folding changed the arithmetic (it is not the same graph run twice)
    assert not torch.equal(pred, ref_pred)
