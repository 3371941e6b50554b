"""train: the multi-task network (boxes + instance masks + keypoints, paper 000) on a dataset folder.

Paper 000 §3.1 defaults: Adam, lr 0.002, no pretrained weights, loss eq. 1 with weights λ1..λ6,
stop when the epoch's mean L_all falls below `loss_threshold` (Algorithm 1) or at `epochs`, or
early when the validation fitness has not improved for `patience` epochs, or at `max_steps` /
`max_time_s` (checked at epoch ends). Linear warm-up then a linear (or cosine) decay to lr * lrf,
over `epochs` or, with `time_budget_s`, over as many of them as the budget fits (Plan: refitted at
every epoch's end from the epochs' measured cost, the decay re-anchored where the lr then is),
EMA weights, mixed precision (float16 on CUDA, bfloat16 for the network on a CPU with native
bfloat16, see autocast_dtype), gradient-norm clipping. The keypoint loss uses Ultralytics' OKS
sigma 1/K (see loss_sigmas), mixed with a share `kpt_loss_fine_weight` of the same loss at the
dataset's evaluation sigmas (loss_sigmas_fine).

Determinism and resume: the sample order of epoch e is a permutation drawn from (seed, e) and every
sample's augmentation from (seed, e, position), so no state hides in data-loader workers. `last.pt`
(saved every `save_every_steps` steps and at each epoch's end) holds weights, EMA, optimizer and
the position; `--resume` continues from it and ends with the weights of an uninterrupted run.

The run folder appears only when training ends: until then it is RUN_DIR.partial (what --resume
reads). Multi-process: launched by torchrun (WORLD_SIZE > 1), PyTorch DDP on gloo (CPU) or NCCL
(CUDA); each rank takes every WORLD_SIZE-th sample of the epoch's order (wrapped to equal shares),
rank 0 validates, decides when to stop and writes files.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError, StageError
from binpick_cli.formats import checkpoint as ckpt_fmt
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats.atomic import atomic_dir, atomic_file, write_json
from binpick_cli.formats.provenance import make_meta

STAGE = "train"
LOSS_PARTS = ("box", "cls", "dfl", "kpt", "kobj", "seg")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


@dataclasses.dataclass(frozen=True)
class Params:
    scale: str = "n"
    tasks: tuple[str, ...] = ("det", "seg", "kpt")
    input_size: int = 640
    infer_size: int = 0
    epochs: int = 100
    batch_size: int = 16
    optimizer: str = "adam"
    lr: float = 0.002
    lrf: float = 0.01
    schedule: str = "linear"
    momentum: float = 0.937
    weight_decay: float = 0.0005
    warmup_epochs: float = 3.0
    warmup_bias_lr: float = 0.1
    ema_decay: float = 0.9999
    ema_tau_steps: float = 2000.0
    grad_clip_norm: float = 10.0
    amp: bool = True
    loss_threshold: float = 0.0
    patience: int = 50
    val_every_epochs: int = 1
    val_conf_threshold: float = 0.001
    save_every_steps: int = 0
    save_period_epochs: int = 1
    workers: int = -1
    lambda_box: float = 7.5
    lambda_cls: float = 0.5
    lambda_dfl: float = 1.5
    lambda_kpt: float = 12.0
    lambda_kobj: float = 1.0
    lambda_seg: float = 7.5
    tal_topk: int = 10
    kpt_loss_sigma: float = 0.0
    kpt_loss_fine_weight: float = 0.5
    brightness: float = 0.15
    contrast: float = 0.25
    exposure_gamma: tuple[float, float] = (0.7, 1.4)
    hsv_h: float = 0.015
    hsv_s: float = 0.5
    hsv_v: float = 0.3
    noise_std: float = 0.02
    scale_jitter: float = 0.3
    translate: float = 0.1
    fliplr: float = 0.5
    mosaic: float = 0.0
    in_channels: int = 3
    max_steps: int = 0
    max_time_s: float = 0.0
    time_budget_s: float = 0.0
    cache: str = "auto"

    def __post_init__(self) -> None:
        from binpick_cli.models.config import SCALES, TASKS

        if self.scale not in SCALES:
            raise ValueError(f"scale: expected one of {', '.join(SCALES)}, got {self.scale!r}")
        if "det" not in self.tasks or not set(self.tasks) <= set(TASKS):
            raise ValueError(f"tasks: expected 'det' plus any of 'seg', 'kpt', got {list(self.tasks)}")
        if self.input_size < 32 or self.input_size % 32:
            raise ValueError(f"input_size: expected a multiple of 32, got {self.input_size}")
        if self.infer_size and (self.infer_size < self.input_size or self.infer_size % 32):
            raise ValueError(f"infer_size: expected 0 (= input_size) or a multiple of 32 >= input_size "
                             f"{self.input_size}, got {self.infer_size}")
        if self.optimizer not in ("adam", "adamw", "sgd"):
            raise ValueError(f"optimizer: expected adam, adamw or sgd, got {self.optimizer!r}")
        if self.schedule not in ("linear", "cosine"):
            raise ValueError(f"schedule: expected linear or cosine, got {self.schedule!r}")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or not 0 < self.lrf <= 1:
            raise ValueError("lr, lrf: expected lr > 0 and 0 < lrf <= 1")
        for name in ("fliplr", "mosaic"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        if self.in_channels != 3:
            raise ValueError("in_channels: only RGB (3) datasets are supported so far")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks: expected distinct names, got {list(self.tasks)}")
        for name in ("val_every_epochs", "tal_topk", "save_period_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not 0 <= self.kpt_loss_fine_weight <= 1:
            raise ValueError(f"kpt_loss_fine_weight: expected a number in [0, 1], got {self.kpt_loss_fine_weight}")
        if self.cache not in CACHES:
            raise ValueError(f"cache: expected one of {', '.join(CACHES)}, got {self.cache!r}")
        if self.workers < -1:
            raise ValueError(f"workers: expected -1 (auto), 0 (load in the training process) or a count, "
                             f"got {self.workers}")
        for name in ("max_steps", "save_every_steps", "patience", "max_time_s", "time_budget_s", "loss_threshold",
                     "warmup_epochs", "weight_decay", "kpt_loss_sigma", "lambda_box", "lambda_cls", "lambda_dfl",
                     "lambda_kpt", "lambda_kobj", "lambda_seg"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")

    @property
    def model_size(self) -> int:
        """The input size the trained model runs at: validation's, and the checkpoint's for infer.
        Larger than input_size, training steps see input_size windows of images at this scale."""
        return self.infer_size or self.input_size

    def augment(self):
        from binpick_cli.models.samples import AugmentParams

        return AugmentParams(brightness=self.brightness, contrast=self.contrast, exposure_gamma=self.exposure_gamma,
                             hsv_h=self.hsv_h, hsv_s=self.hsv_s, hsv_v=self.hsv_v, noise_std=self.noise_std,
                             scale=self.scale_jitter, translate=self.translate, fliplr=self.fliplr,
                             mosaic=self.mosaic)


# ---------------------------------------------------------------------------------------------
# dataset folder -> in-memory records


@dataclasses.dataclass
class ImageRecord:
    image_id: int
    path: Path
    height: int
    width: int
    anns: list[dict]


@dataclasses.dataclass
class TrainSet:
    """A dataset folder's images and instances, checked once. categories: COCO categories in
    class-index order; K: keypoint slots (max over categories)."""

    root: Path
    categories: list[dict]
    images: list[ImageRecord]
    K: int
    kpt_perms: list[list[list[int]]]   # per class, (P, K) permutations, identity first
    flip_index: np.ndarray | None      # (C, K) or None when some class has no known mirror

    @property
    def cat_index(self) -> dict[int, int]:
        return {c["id"]: i for i, c in enumerate(self.categories)}


def _coco_path(root: Path) -> Path:
    if root.is_file():
        return root
    p = root / "coco.json"
    if not p.is_file():
        raise InputError("expected a dataset folder with coco.json", file=root)
    return p


def _category_flip(cat: dict, root: Path) -> np.ndarray | None:
    """Flip index of one category: its flip_pairs (1-based), else a mirror of its object's keypoints."""
    k = len(cat.get("keypoints", []))
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    if "flip_pairs" in cat:
        idx = np.arange(k)
        for a, b in cat["flip_pairs"]:
            idx[a - 1], idx[b - 1] = b - 1, a - 1
        return idx
    try:
        from binpick_cli.formats import object_model
        from binpick_cli.geometry.symmetry import mirror_flip_index

        folder = root / "objects" / str(cat.get("supercategory", ""))
        if not (folder / "object.yaml").is_file():
            return None
        model = object_model.load(folder)
        cls = next((c for c in model.classes if c.name == cat["name"]), None)
        return None if cls is None else mirror_flip_index(cls.keypoints_obj)
    except (ImportError, InputError):
        return None


def load_train_set(root: str | Path, categories: list[dict] | None = None, check_images: bool = True) -> TrainSet:
    """Read and check a dataset folder (coco.json + images). `categories` forces the class order
    (the validation set must use the training set's)."""
    root = Path(root)
    coco_path = _coco_path(root)
    base = coco_path.parent
    doc = dataset_fmt.load_coco(coco_path)
    cats = categories if categories is not None else sorted(doc["categories"], key=lambda c: c["id"])
    if not cats:
        raise InputError("expected at least one category", file=coco_path, field="categories")
    index = {c["id"]: i for i, c in enumerate(cats)}
    if categories is not None:
        theirs = {c["id"]: c["name"] for c in doc["categories"]}
        for c in cats:
            if c["id"] in theirs and theirs[c["id"]] != c["name"]:
                raise InputError(f"category {c['id']} is {theirs[c['id']]!r} here but {c['name']!r} in the "
                                 "training set", file=coco_path, field="categories")
    K = max(len(c.get("keypoints", [])) for c in cats)
    by_image: dict[int, list[dict]] = {}
    n_used = 0
    for j, a in enumerate(doc["annotations"]):
        if a.get("iscrowd", 0):
            continue
        if a["category_id"] not in index:
            raise InputError(f"unknown category_id {a['category_id']}", file=coco_path,
                             field=f"annotations[{j}].category_id")
        k_c = len(cats[index[a["category_id"]]].get("keypoints", []))
        kp = a.get("keypoints")
        if k_c and kp is not None and len(kp) != 3 * k_c:
            raise InputError(f"expected {k_c} keypoints (x, y, v) for category {a['category_id']}, got "
                             f"{len(kp) / 3:g}", file=coco_path, field=f"annotations[{j}].keypoints")
        by_image.setdefault(a["image_id"], []).append(a)
        n_used += 1
    if n_used == 0:
        raise InputError("no annotations to train on (all absent or crowd)", file=coco_path, field="annotations")
    images = []
    for j, im in enumerate(doc["images"]):
        path = base / im["file_name"]
        if check_images:
            if not path.is_file():
                raise InputError("image file not found", file=path, field=f"images[{j}].file_name")
        images.append(ImageRecord(image_id=im["id"], path=path, height=im["height"], width=im["width"],
                                  anns=by_image.get(im["id"], [])))
    perms_by_cat = {}
    if hasattr(dataset_fmt, "keypoint_symmetries"):
        perms_by_cat = dataset_fmt.keypoint_symmetries(base, doc)
    kpt_perms, flips = [], []
    for i, c in enumerate(cats):
        k_c = len(c.get("keypoints", []))
        rows = np.asarray(perms_by_cat.get(c["id"], np.arange(k_c)[None]), dtype=np.int64)
        rows = rows.reshape(len(rows), k_c)
        full = np.tile(np.arange(K), (len(rows), 1))
        full[:, :k_c] = rows
        kpt_perms.append(full.tolist())
        f = _category_flip(c, base)
        if f is not None:
            full_f = np.arange(K)
            full_f[:k_c] = f
            f = full_f
        flips.append(f)
    flip_index = None if any(f is None for f in flips) else np.stack(flips) if K else np.zeros((len(cats), 0), int)
    return TrainSet(root=base, categories=[dict(c) for c in cats], images=images, K=K, kpt_perms=kpt_perms,
                    flip_index=flip_index)


def read_sample(ts: TrainSet, rec: ImageRecord):
    """Decode one image and its instances into a models.samples.Sample (image resolution)."""
    import cv2

    from binpick_cli.formats.label_set import mask_of
    from binpick_cli.models.samples import Sample

    bgr = decode_image(rec)
    h, w = rec.height, rec.width
    index = ts.cat_index
    n = len(rec.anns)
    cls = np.zeros(n, np.int64)
    boxes = np.zeros((n, 4))
    kpts = np.zeros((n, ts.K, 3))
    masks = np.zeros((n, h, w), np.uint8)
    for i, a in enumerate(rec.anns):
        cls[i] = index[a["category_id"]]
        x, y, bw, bh = a["bbox"]
        boxes[i] = (x, y, x + bw, y + bh)
        kp = a.get("keypoints")
        if kp:
            kpts[i, :len(kp) // 3] = np.asarray(kp, dtype=np.float64).reshape(-1, 3)
        seg = a.get("segmentation")
        if seg:
            masks[i] = mask_of(seg, h, w)
        else:  # no mask: the box stands in for it
            masks[i, int(y):int(math.ceil(y + bh)), int(x):int(math.ceil(x + bw))] = 1
    kpts[kpts[..., 2] <= 0] = 0.0
    return Sample(image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), cls=cls, boxes_xyxy=boxes, kpts=kpts, masks=masks)


CACHES = ("auto", "ram", "off")
CACHE_SHARE_OF_AVAILABLE = 0.25  # cache "auto": at most this share of the memory available at start


def cache_bytes(ts: TrainSet) -> int:
    """Bytes the RAM cache of a training set takes: each RGB image and its instance masks, bit-packed."""
    return sum(r.height * r.width * 3 + len(r.anns) * r.height * ((r.width + 7) // 8) for r in ts.images)


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), or None where it cannot be read."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def use_cache(mode: str, ts: TrainSet) -> bool:
    """Whether training keeps its decoded samples in RAM: "ram" always, "off" never, "auto" when
    they take at most CACHE_SHARE_OF_AVAILABLE of the memory available now (never where that is unknown)."""
    if mode != "auto":
        return mode == "ram"
    avail = available_memory_bytes()
    return avail is not None and cache_bytes(ts) <= CACHE_SHARE_OF_AVAILABLE * avail


class _SampleCache:
    """Decoded training samples kept in memory (read_sample's work: PNG decode, colour conversion,
    RLE decode into (N,H,W) masks; without it a 2-core CPU trained at 320 with 0.56x the images/s),
    masks bit-packed: every sample read is fresh arrays, equal to read_sample's."""

    def __init__(self, ts: TrainSet):
        self.ts = ts
        self.entries: dict[int, tuple] = {}

    def fill(self) -> None:
        for idx in range(len(self.ts.images)):
            self.get(idx)

    def get(self, idx: int):
        from binpick_cli.models.samples import Sample

        e = self.entries.get(idx)
        if e is None:
            s = read_sample(self.ts, self.ts.images[idx])
            e = self.entries[idx] = (s.image, s.cls, s.boxes_xyxy, s.kpts,
                                     np.packbits(s.masks.astype(bool), axis=-1), s.masks.shape[-1])
        image, cls, boxes, kpts, packed, width = e
        return Sample(image=image.copy(), cls=cls.copy(), boxes_xyxy=boxes.copy(), kpts=kpts.copy(),
                      masks=np.unpackbits(packed, axis=-1, count=width))


class _TorchData:
    """Map-style dataset over keys (epoch, position, index): the key seeds the augmentation."""

    def __init__(self, ts: TrainSet, size: int, seed: int, augment, train: bool, view_size: int = 0,
                 cache: _SampleCache | None = None):
        self.ts, self.size, self.seed, self.augment, self.train = ts, size, seed, augment, train
        self.view_size = view_size
        self.cache = cache

    def _read(self, idx: int):
        return self.cache.get(idx) if self.cache is not None else read_sample(self.ts, self.ts.images[idx])

    def __len__(self) -> int:
        return len(self.ts.images)

    def __getitem__(self, key):
        from binpick_cli.models import samples

        epoch, pos, idx = key
        if not self.train:
            return samples.prepare(read_sample(self.ts, self.ts.images[idx]), self.size, None, samples.NO_AUGMENT, None)
        rng = np.random.default_rng([self.seed, epoch, pos, 7])
        if self.augment.mosaic and rng.random() < self.augment.mosaic:
            others = rng.integers(0, len(self.ts.images), 3)
            base = samples.mosaic4([self._read(int(i)) for i in (idx, *others)], max(self.size, self.view_size))
        else:
            base = self._read(idx)
        return samples.prepare(base, self.size, rng, self.augment, self.ts.flip_index, self.view_size)


def loader_workers(workers: int, device_type: str, world: int = 1) -> int:
    """Data-loader processes for `workers` (-1: auto). Auto is 0 on the CPU: the network's threads
    already use every core, and a loader process beside them slowed each step more than loading in
    the training process costs (2 cores: about 27 % fewer images/s with one). With an accelerator,
    one per free core up to 8, shared among the ranks."""
    if workers >= 0:
        return workers
    if device_type == "cpu":
        return 0
    return max(1, min(8, (os.cpu_count() or 1) // max(world, 1) - 1))


def autocast_dtype(amp: bool, device_type: str):
    """The torch dtype training autocasts the network to, or None (float32): float16 on CUDA;
    bfloat16 on a CPU that computes it natively (AVX512-BF16 or AMX-BF16: the n model's forward +
    backward at 320 ran about 1.7x as fast as in float32 on a 2-core AVX512-BF16 CPU; elsewhere
    oneDNN emulates bfloat16, slower than float32); None without amp or on other devices."""
    import torch

    if not amp:
        return None
    if device_type == "cuda":
        return torch.float16
    if device_type == "cpu":
        caps = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else {}
        if caps.get("avx512_bf16") or caps.get("amx_bf16"):
            return torch.bfloat16
    return None


def _to_float32(out):
    """The network's outputs (tensors in dicts, lists, tuples) as float32."""
    import torch

    if isinstance(out, torch.Tensor):
        return out.float()
    if isinstance(out, dict):
        return {k: _to_float32(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return type(out)(_to_float32(v) for v in out)
    return out


def _collate(batch):
    from binpick_cli.models.samples import collate

    return collate(batch)


def _now() -> float:
    """The clock time_budget_s is measured with (s; a function of its own so tests can drive it)."""
    return time.perf_counter()


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch, 1]).permutation(n)


@dataclasses.dataclass(frozen=True)
class Plan:
    """The epochs the lr decays over: `epochs` of Params, or (time_budget_s) as many as the budget
    fits, refitted at epoch ends. A refit at global step anchor_step, where the decay's factor was
    anchor_factor, restarts the decay there from that factor, so the lr never jumps."""
    epochs: int
    anchor_step: int = 0
    anchor_factor: float = 1.0


def _decay(p: Params, plan: Plan, step: float, steps_per_epoch: int) -> float:
    """The decay's factor of lr (1 -> lrf) at a global step, warm-up aside."""
    total = plan.epochs * steps_per_epoch
    # never refitted: the schedule from 1 at step 0, in the arithmetic it always had (the general
    # form below with anchor 1 equals it only to rounding, and runs without a budget keep their
    # weights bit for bit)
    if plan.anchor_step == 0:
        x = step / max(total, 1)
        if p.schedule == "cosine":
            return ((1 - math.cos(x * math.pi)) / 2) * (p.lrf - 1) + 1
        return (1 - x) * (1.0 - p.lrf) + p.lrf
    x = min((step - plan.anchor_step) / max(total - plan.anchor_step, 1), 1.0)
    if p.schedule == "cosine":
        return p.lrf + (plan.anchor_factor - p.lrf) * (1 + math.cos(x * math.pi)) / 2
    return plan.anchor_factor + (p.lrf - plan.anchor_factor) * x


def refit_plan(p: Params, plan: Plan, epochs_done: int, steps_per_epoch: int, elapsed_s: float) -> Plan:
    """The plan after `epochs_done` epochs took `elapsed_s` (training, validation and checkpoints,
    from the first epoch's start; the sample cache's filling before it is not counted): as many
    epochs as the rest of time_budget_s fits at their mean cost so far, at least those done, at
    most `epochs`."""
    per_epoch = elapsed_s / max(epochs_done, 1)
    left = max(p.time_budget_s - elapsed_s, 0.0)
    epochs = min(max(epochs_done + int(left // max(per_epoch, 1e-9)), epochs_done), p.epochs)
    if epochs == plan.epochs:
        return plan
    step = epochs_done * steps_per_epoch
    return Plan(epochs, step, _decay(p, plan, step, steps_per_epoch))


def lr_at(p: Params, step: float, steps_per_epoch: int, plan: Plan | None = None) -> tuple[float, float]:
    """(lr factor of the weights' lr, bias lr) at a global step; warm-up is linear from 0 (bias
    from warmup_bias_lr), then linear or cosine decay from lr to lr * lrf over the plan's epochs
    (default: Params.epochs)."""
    f = _decay(p, plan or Plan(p.epochs), step, steps_per_epoch)
    warm = max(round(p.warmup_epochs * steps_per_epoch), 0)
    if warm and step < warm:
        a = step / warm
        return p.lr * f * a, p.warmup_bias_lr + (p.lr * f - p.warmup_bias_lr) * a
    return p.lr * f, p.lr * f


# ---------------------------------------------------------------------------------------------
# the loop


@dataclasses.dataclass
class TrainResult:
    epochs_done: int
    steps_done: int
    stop_reason: str
    history: list[dict]
    best_epoch: int
    best_fitness: float


class _EMA:
    """Exponential moving average of the weights (Ultralytics ModelEMA: decay ramps up with tau)."""

    def __init__(self, model, decay: float, tau: float, updates: int = 0):
        import copy

        self.module = copy.deepcopy(model).eval()
        for q in self.module.parameters():
            q.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, updates

    def update(self, model) -> None:
        import torch

        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        with torch.no_grad():
            msd = model.state_dict()
            for k, v in self.module.state_dict().items():
                if v.dtype.is_floating_point:
                    v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
                else:
                    v.copy_(msd[k])


def _param_groups(model, weight_decay: float):
    import torch.nn as nn

    decay, no_decay, bias = [], [], []
    for mod in model.modules():
        for name, prm in mod.named_parameters(recurse=False):
            if name == "bias":
                bias.append(prm)
            elif isinstance(mod, (nn.BatchNorm2d, nn.LayerNorm, nn.GroupNorm)):
                no_decay.append(prm)
            else:
                decay.append(prm)
    return [{"params": no_decay, "weight_decay": 0.0, "kind": "bn"},
            {"params": decay, "weight_decay": weight_decay, "kind": "weight"},
            {"params": bias, "weight_decay": 0.0, "kind": "bias"}]


def _make_optimizer(model, p: Params):
    import torch

    groups = _param_groups(model, p.weight_decay)
    if p.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=p.lr, momentum=p.momentum, nesterov=True)
    cls = torch.optim.Adam if p.optimizer == "adam" else torch.optim.AdamW
    return cls(groups, lr=p.lr, betas=(p.momentum, 0.999))


def _checkpoint(model_ema, ts: TrainSet, cfg, p: Params, train_state: dict | None):
    cats, perms = ts.categories, ts.kpt_perms
    if not cfg.has_kpt:  # a model without the keypoint head predicts none: say so
        drop = ("keypoints", "skeleton", "kpt_oks_sigmas", "flip_pairs")
        cats = [{k: v for k, v in c.items() if k not in drop} for c in cats]
        perms = [[[]] for _ in cats]
    return ckpt_fmt.Checkpoint(config=cfg, state_dict={k: v.detach().cpu().clone() for k, v in model_ema.state_dict().items()},
                               categories=cats, input_size=p.model_size, kpt_perms=perms, train=train_state)


def _validate(ema_model, val: TrainSet, p: Params, device, criterion, seed: int) -> dict[str, float]:
    """Validation loss (letterboxed, no augmentation) and COCO metrics per task, through infer's
    post-processing and evaluate's COCO evaluation: the same code users run."""
    import torch

    from binpick_cli.models.net import pack_outputs
    from binpick_cli.models.postprocess import postprocess
    from binpick_cli.models.preprocess import letterbox_params
    from binpick_cli.models.samples import NO_AUGMENT, collate, prepare
    from binpick_cli.stages import infer as infer_stage

    sums: dict[str, float] = {}
    n = 0
    results: list[dict] = []
    ema_model.eval()
    nc = len(val.categories)
    with torch.no_grad():
        for start in range(0, len(val.images), p.batch_size):
            recs = val.images[start:start + p.batch_size]
            batch = [prepare(read_sample(val, r), p.model_size, None, NO_AUGMENT, None) for r in recs]
            imgs, targets = collate(batch)
            imgs = imgs.to(device)
            out = ema_model(imgs)
            total, parts = criterion(out, {k: v.to(device) for k, v in targets.items()})
            for k, v in {**parts, "total": total}.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(recs)
            n += len(recs)
            pred, proto = pack_outputs(ema_model.decode(out), imgs)
            lbs = [letterbox_params((r.height, r.width), p.model_size) for r in recs]
            dets = postprocess(pred.float().cpu().numpy(), proto.float().cpu().numpy(), lbs, nc,
                               p.val_conf_threshold, 0.7, 300)
            for r, det in zip(recs, dets):
                results += infer_stage.to_results(det, r.image_id, val.categories)
    metrics = {f"val/{k}": v / max(n, 1) for k, v in sums.items()}
    metrics.update(_val_metrics(val, results, criterion_tasks(ema_model.cfg)))
    return metrics


def criterion_tasks(cfg) -> dict[str, bool]:
    return {"bbox": True, "segm": cfg.has_seg, "keypoints": cfg.has_kpt}


def _val_metrics(val: TrainSet, results: list[dict], has: dict[str, bool]) -> dict[str, float]:
    """mAP50, mAP50-95, P and R (overall) per task of `results` against the validation set."""
    from binpick_cli.stages import evaluate as evaluate_stage

    if not results:
        return {f"val/{t}_{k}": 0.0 for t, on in has.items() if on for k in ("mAP50", "mAP50_95")}
    gt, folder, coco_path = evaluate_stage.load_dataset(val.root)
    perms = dataset_fmt.keypoint_symmetries(folder, gt)
    ev = evaluate_stage.compute(gt, results, has, evaluate_stage.Params(), perms, coco_path, warn=lambda m: None)
    out = {}
    for task, d in ev.metrics["tasks"].items():
        for key in ("mAP50", "mAP50_95", "P", "R"):
            v = d["overall"].get(key)
            if v is not None:
                out[f"val/{task}_{key}"] = float(v)
    return out


def loss_sigmas(ts: TrainSet, p: Params) -> np.ndarray:
    """(C, K) sigmas of the OKS keypoint loss. A training choice, not the metric's: the dataset's
    evaluation sigmas (0.05 for exact rendered corners) make 1 - exp(-e) saturate a few pixels
    off, so a fresh network gets no gradient; Ultralytics' 1/K for custom keypoints (0.25 for
    four corners) keeps it alive. kpt_loss_sigma > 0 sets one value for every keypoint."""
    value = p.kpt_loss_sigma if p.kpt_loss_sigma > 0 else 1.0 / max(ts.K, 1)
    return np.full((len(ts.categories), ts.K), value)


def loss_sigmas_fine(ts: TrainSet) -> np.ndarray:
    """(C, K) sigmas of the fine keypoint term: the ones `evaluate` scores each category with
    (evaluate.kpt_sigmas); slots a category does not use get 1 (they have v = 0)."""
    from binpick_cli.stages import evaluate as evaluate_stage

    by_id = evaluate_stage.kpt_sigmas(ts.categories, evaluate_stage.Params().default_kpt_oks_sigma,
                                      Path(ts.root) / "coco.json", warn=lambda m: None)
    out = np.ones((len(ts.categories), ts.K))
    for i, c in enumerate(ts.categories):
        if c["id"] in by_id:
            out[i, :len(by_id[c["id"]])] = by_id[c["id"]]
    return out


def _fitness(metrics: dict[str, float], train_total: float) -> float:
    """Higher is better: mean over tasks of 0.1 mAP50 + 0.9 mAP50-95 (Ultralytics' weighting), or
    minus the validation (else training) loss when no metric is available."""
    tasks = [k[len("val/"):-len("_mAP50")] for k in metrics if k.endswith("_mAP50")]
    if tasks:
        return float(np.mean([0.1 * metrics[f"val/{t}_mAP50"] + 0.9 * metrics.get(f"val/{t}_mAP50_95", 0.0)
                              for t in tasks]))
    if "val/total" in metrics:
        return -metrics["val/total"]
    return -train_total


def compute(train_set: TrainSet, val_set: TrainSet | None, p: Params, work_dir: Path, seed: int = 0,
            device: str = "cpu", resume: dict | None = None, progress: Callable[[int, int], None] | None = None,
            log: Callable[[str], None] | None = None) -> TrainResult:
    """Train into work_dir (last.pt, best.pt, results.csv). `resume` is a last.pt's train state."""
    import torch
    import torch.distributed as dist

    from binpick_cli.models.config import NetConfig
    from binpick_cli.models.loss import LossWeights, MultiTaskLoss
    from binpick_cli.models.net import MultiTaskNet

    log = log or (lambda s: None)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    from binpick_cli.stages.infer import resolve_device

    dev = torch.device(resolve_device(device))
    if world > 1:
        if dev.type == "cuda":
            dev = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
            torch.cuda.set_device(dev)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    tasks = tuple(t for t in p.tasks if t != "kpt" or train_set.K > 0)
    cfg = NetConfig(num_classes=len(train_set.categories), num_keypoints=train_set.K if "kpt" in tasks else 0,
                    tasks=tasks, scale=p.scale, in_channels=p.in_channels)
    torch.manual_seed(seed)
    model = MultiTaskNet(cfg).to(dev)
    weights = LossWeights(box=p.lambda_box, cls=p.lambda_cls, dfl=p.lambda_dfl, kpt=p.lambda_kpt,
                          kobj=p.lambda_kobj, seg=p.lambda_seg)
    criterion = MultiTaskLoss(cfg, weights, torch.as_tensor(loss_sigmas(train_set, p), dtype=torch.float32, device=dev),
                              [torch.as_tensor(pp, dtype=torch.long, device=dev) for pp in train_set.kpt_perms],
                              topk=p.tal_topk, kpt_fine_weight=p.kpt_loss_fine_weight,
                              kpt_sigmas_fine=torch.as_tensor(loss_sigmas_fine(train_set), dtype=torch.float32, device=dev))
    optimizer = _make_optimizer(model, p)
    ema = _EMA(model, p.ema_decay, p.ema_tau_steps)
    start_epoch, start_step, history = 0, 0, []
    best_fitness, best_epoch = -math.inf, -1
    plan, spent_s = Plan(p.epochs), 0.0  # spent_s: time_budget_s used before this process (resume)
    if resume is not None:
        model.load_state_dict(resume["model"])
        ema.module.load_state_dict(resume["ema"])
        ema.updates = int(resume["ema_updates"])
        optimizer.load_state_dict(resume["optimizer"])
        start_epoch, start_step = int(resume["epoch"]), int(resume["step"])
        history = list(resume["history"])
        best_fitness, best_epoch = float(resume["best_fitness"]), int(resume["best_epoch"])
        if resume.get("plan"):
            epochs_, step_, factor_ = resume["plan"]
            plan, spent_s = Plan(int(epochs_), int(step_), float(factor_)), float(resume["budget_spent_s"])
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    amp_dtype = autocast_dtype(p.amp, dev.type)
    use_scaler = amp_dtype is torch.float16  # bfloat16 has float32's range: nothing to scale
    scaler = torch.amp.GradScaler("cuda", enabled=use_scaler)
    if amp_dtype is not None and not rank:
        log(f"mixed precision: {str(amp_dtype).removeprefix('torch.')} autocast on {dev.type}")
    elif p.amp and not rank:  # asked for, not available: say so, the run is about half as fast
        log(f"mixed precision: none on this {dev.type} (no native bfloat16 on a CPU), training in float32")
    cache = None
    if use_cache(p.cache, train_set):
        # filled before the loop, so loader processes inherit it (copy-on-write) instead of each
        # filling its own copy every epoch
        t_fill = time.perf_counter()
        cache = _SampleCache(train_set)
        cache.fill()
        if not rank:
            log(f"cached {len(train_set.images)} decoded training samples in RAM "
                f"({cache_bytes(train_set) / 2 ** 30:.2f} GiB, {time.perf_counter() - t_fill:.0f} s)")
    data = _TorchData(train_set, p.input_size, seed, p.augment(), train=True, view_size=p.infer_size, cache=cache)
    n_workers = loader_workers(p.workers, dev.type, world)
    n = len(train_set.images)
    per_rank_bs = max(p.batch_size // world, 1)
    per_rank_n = math.ceil(n / world)
    steps_per_epoch = math.ceil(per_rank_n / per_rank_bs)

    def total_steps() -> int:
        return min(plan.epochs * steps_per_epoch, p.max_steps or math.inf)

    csv_path = work_dir / "results.csv"
    stop_reason = "epochs"  # also when resuming a run whose epochs are all done
    t_budget = _now()  # time_budget_s counts from here: after the cache's filling

    def spent() -> float:
        return spent_s + _now() - t_budget

    steps_done = start_epoch * steps_per_epoch + start_step

    def save_last(epoch: int, step: int, partial: dict | None = None) -> None:
        if rank:
            return
        state = {"model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                 "ema": {k: v.detach().cpu().clone() for k, v in ema.module.state_dict().items()},
                 "ema_updates": ema.updates, "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict(),
                 "epoch": epoch, "step": step, "history": history, "best_fitness": best_fitness,
                 "best_epoch": best_epoch, "params": _resume_key(p), "seed": seed,
                 "plan": [plan.epochs, plan.anchor_step, plan.anchor_factor], "budget_spent_s": spent(),
                 # the epoch's running sums so far, so a resumed epoch logs the same means
                 "partial_sums": partial}
        ckpt_fmt.save(work_dir / "last.pt", _checkpoint(ema.module, train_set, cfg, p, state))

    def fail(msg: str):
        have = (work_dir / "last.pt").is_file()
        raise StageError(msg + (f"; the last good checkpoint is {work_dir / 'last.pt'}" if have else
                                "; no checkpoint was saved yet") + "; try a lower lr")

    if resume is not None and resume.get("scaler"):
        scaler.load_state_dict(resume["scaler"])
    t_start = time.perf_counter()
    epoch = start_epoch - 1
    while epoch + 1 < plan.epochs:
        epoch += 1
        # every rank gets ceil(n / world) samples (the order wrapped around, as DistributedSampler
        # does), so all ranks run the same number of steps and no collective waits forever
        order = epoch_order(seed, epoch, n)
        padded = np.resize(order, per_rank_n * world)
        mine = padded[rank::world]
        batches = [[(epoch, int(world * (b * per_rank_bs + j) + rank), int(idx))
                    for j, idx in enumerate(mine[b * per_rank_bs:(b + 1) * per_rank_bs])]
                   for b in range(steps_per_epoch)]
        first = start_step if epoch == start_epoch else 0
        loader = torch.utils.data.DataLoader(data, batch_sampler=batches[first:], collate_fn=_collate,
                                             num_workers=n_workers, persistent_workers=False)
        model.train()
        sums = {k: 0.0 for k in (*LOSS_PARTS, "total")}
        counted = 0
        t0 = time.perf_counter()
        images_seen = 0
        prev = resume.get("partial_sums") if (resume and epoch == start_epoch and first) else None
        if prev:
            sums.update(prev["sums"])
            counted = prev["counted"]
        for bi, (imgs, targets) in enumerate(loader, start=first):
            step = epoch * steps_per_epoch + bi
            lr_w, lr_b = lr_at(p, step, steps_per_epoch, plan)
            for g in optimizer.param_groups:
                g["lr"] = lr_b if g.get("kind") == "bias" else lr_w
            imgs = imgs.to(dev, non_blocking=True)
            targets = {k: v.to(dev) for k, v in targets.items()}
            with torch.autocast(device_type=dev.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                out = net(imgs)
                if amp_dtype is not torch.bfloat16:
                    loss, parts = criterion(out, targets)
            if amp_dtype is torch.bfloat16:
                # the network in bfloat16, the loss (assigner, IoUs, DFL, OKS) in float32
                loss, parts = criterion(_to_float32(out), targets)
            where = f"at epoch {epoch + 1}, step {bi + 1}"
            if not torch.isfinite(loss):
                fail(f"loss became {float(loss.detach())} {where} "
                     f"({', '.join(f'{k}={float(v):.4g}' for k, v in parts.items())})")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), p.grad_clip_norm)
            if not use_scaler and not torch.isfinite(grad_norm):
                # (with float16 AMP the scaler skips such steps and lowers its scale instead; bfloat16 has no scaler)
                fail(f"gradients became {float(grad_norm)} {where}")
            scaler.step(optimizer)
            scaler.update()
            ema.update(model)
            for k, v in parts.items():
                sums[k] += float(v)
            sums["total"] += float(loss.detach())
            counted += 1
            images_seen += imgs.shape[0]
            steps_done = step + 1
            if progress and not rank:
                progress(steps_done, total_steps())
            if p.save_every_steps and (bi + 1) % p.save_every_steps == 0 and bi + 1 < len(batches):
                save_last(epoch, bi + 1, {"sums": dict(sums), "counted": counted})
            if p.max_steps and steps_done >= p.max_steps:
                break
        elapsed = time.perf_counter() - t0
        if world > 1:  # the logged losses are the mean over all ranks' steps
            t = torch.tensor([sums[k] for k in (*LOSS_PARTS, "total")] + [counted, images_seen], dtype=torch.float64)
            dist.all_reduce(t)
            sums = dict(zip((*LOSS_PARTS, "total"), t[:-2].tolist()))
            counted, images_seen = int(t[-2]), int(t[-1])
        row: dict[str, Any] = {"epoch": epoch + 1, "lr": optimizer.param_groups[1]["lr"]}
        for k in (*criterion_parts(cfg), "total"):
            row[f"train/{k}"] = sums[k] / max(counted, 1)
        row["train/images_per_s"] = images_seen / max(elapsed, 1e-9)
        stop_reason = None
        if p.time_budget_s and epoch + 1 < plan.epochs and not (p.max_steps and steps_done >= p.max_steps):
            plan = refit_plan(p, plan, epoch + 1, steps_per_epoch, spent())
            if world > 1:  # rank 0 decides (clocks differ): all ranks follow
                t = torch.tensor([plan.epochs, plan.anchor_step, plan.anchor_factor], dtype=torch.float64)
                dist.broadcast(t, 0)
                plan = Plan(int(t[0]), int(t[1]), float(t[2]))
        if p.time_budget_s:
            row["epochs_planned"] = plan.epochs
        if steps_done >= plan.epochs * steps_per_epoch:
            # every planned epoch ran: "epochs" (or "time_budget" when the budget fitted fewer),
            # even when a limit was reached in the last one
            stop_reason = "time_budget" if plan.epochs < p.epochs else None
        elif p.max_steps and steps_done >= p.max_steps:
            stop_reason = "max_steps"
        elif p.max_time_s and time.perf_counter() - t_start >= p.max_time_s:
            stop_reason = "max_time"
        elif p.loss_threshold and row["train/total"] < p.loss_threshold:
            stop_reason = "loss_threshold"
        if world > 1:  # rank 0 decides (clocks differ): all ranks follow
            t = torch.tensor([STOP_REASONS.index(stop_reason) if stop_reason else -1], dtype=torch.int64)
            dist.broadcast(t, 0)
            stop_reason = STOP_REASONS[int(t[0])] if int(t[0]) >= 0 else None
        # the last epoch is always validated, so a run that stops early still has a best.pt
        validated = val_set is not None and ((epoch + 1) % p.val_every_epochs == 0 or epoch + 1 == plan.epochs
                                             or stop_reason is not None)
        if validated and not rank:
            row.update(_validate(ema.module, val_set, p, dev, criterion, seed))
        # with a validation set only validated epochs compete for best.pt; without one, the training loss
        fitness = (_fitness({k: v for k, v in row.items() if k.startswith("val/")}, row["train/total"])
                   if validated or val_set is None else -math.inf)
        improved = fitness > best_fitness
        if world > 1:  # rank 0 alone validates: its fitness is everyone's
            t = torch.tensor([fitness, float(improved)], dtype=torch.float64)
            dist.broadcast(t, 0)
            fitness, improved = float(t[0]), bool(t[1])
        if fitness > -math.inf:
            row["fitness"] = fitness
        history.append(row)
        if improved:
            best_fitness, best_epoch = fitness, epoch + 1
            if not rank:
                ckpt_fmt.save(work_dir / "best.pt", _checkpoint(ema.module, train_set, cfg, p, None))
        if stop_reason is None and p.patience and best_epoch > 0 and epoch + 1 - best_epoch >= p.patience:
            stop_reason = "patience"
        if not rank:  # the CSV first: a kill after last.pt must not lose this row
            _write_csv(csv_path, history)
        if stop_reason or epoch + 1 == plan.epochs or (epoch + 1) % p.save_period_epochs == 0:
            save_last(epoch + 1, 0)
        log(f"epoch {epoch + 1}/{plan.epochs}: loss {row['train/total']:.4f} "
            + " ".join(f"{k[6:]} {v:.3f}" for k, v in row.items() if k.startswith("train/") and k[6:] in LOSS_PARTS)
            + "".join(f", {k[4:]} {v:.3f}" for k, v in row.items() if k.endswith("_mAP50"))
            + f", {row['train/images_per_s']:.1f} img/s")
        if stop_reason:
            break
    else:
        stop_reason = "epochs"
    if world > 1:
        dist.barrier()
    return TrainResult(epochs_done=len(history), steps_done=steps_done, stop_reason=stop_reason, history=history,
                       best_epoch=best_epoch, best_fitness=best_fitness)


STOP_REASONS = ("epochs", "max_steps", "max_time", "loss_threshold", "patience", "time_budget")


RESULT_FREE = ("workers", "cache")  # execution details: no result depends on them (not in meta.json)
# change no step's result: a resumed run may set them anew (time_budget_s refits the plan from the
# next epoch's end on; the plan so far is in last.pt)
RESUME_FREE = (*RESULT_FREE, "max_time_s", "time_budget_s")


def _resume_key(p: Params | dict) -> dict:
    """What a resumed run must share with the interrupted one."""
    d = params_mod.to_dict(p) if isinstance(p, Params) else p
    return {k: v for k, v in d.items() if k not in RESUME_FREE}


def criterion_parts(cfg) -> tuple[str, ...]:
    parts = ["box", "cls", "dfl"]
    if cfg.has_kpt:
        parts += ["kpt", "kobj"]
    if cfg.has_seg:
        parts.append("seg")
    return tuple(parts)


def _write_csv(path: Path, history: list[dict]) -> None:
    keys: list[str] = []
    for row in history:
        keys += [k for k in row if k not in keys]
    with atomic_file(path) as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for row in history:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def plot_history(history: list[dict], path: Path) -> None:
    """One panel per logged quantity against epoch (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in history[0] if k not in ("epoch",)] if history else []
    for row in history[1:]:
        keys += [k for k in row if k not in keys and k != "epoch"]
    cols = 4
    rows = max(math.ceil(len(keys) / cols), 1)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax, k in zip(axes.flat, keys):
        xs = [r["epoch"] for r in history if k in r]
        ax.plot(xs, [r[k] for r in history if k in r], marker=".")
        ax.set_title(k, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.tight_layout()
    with atomic_file(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# files


def partial_dir(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def _split_dirs(dataset: Path, val: Path | None) -> tuple[Path, Path | None]:
    """A split folder (annotate-convert --split: DATASET/train, DATASET/val) is used as such."""
    if val is None and (dataset / "train" / "coco.json").is_file() and not (dataset / "coco.json").is_file():
        v = dataset / "val"
        return dataset / "train", (v if (v / "coco.json").is_file() else None)
    return dataset, val


def run(dataset: str | Path, out: str | Path, params: Params, seed: int = 0, device: str = "cpu",
        val: str | Path | None = None, resume: bool = False, progress: Callable[[int, int], None] | None = None,
        log: Callable[[str], None] | None = None) -> TrainResult:
    """Train on DATASET (optionally validate on VAL) into the run folder OUT: last.pt, best.pt,
    results.csv, results.png, meta.json. Interrupted runs stay in OUT.partial for --resume."""
    out = Path(out)
    train_dir, val_dir = _split_dirs(Path(dataset), Path(val) if val else None)
    rank = int(os.environ.get("RANK", "0"))
    work = partial_dir(out)
    state = None
    if resume:
        last = work / "last.pt"
        if not last.is_file():
            if (out / "best.pt").is_file():
                raise InputError("this run already finished; nothing to resume", file=out, field="--resume")
            raise InputError("no interrupted run to resume (expected last.pt)", file=work, field="--resume")
        ck = ckpt_fmt.load(last)
        if not ck.train:
            raise InputError("checkpoint holds no training state", file=last, field="train")
        state = dict(ck.train)
        saved = state.get("params", {})
        if _resume_key(saved) != _resume_key(params) or state.get("seed") != seed:
            raise InputError("parameters or seed differ from the interrupted run's; resume with the same ones",
                             file=last, field="train.params")
    ts = load_train_set(train_dir)
    vs = load_train_set(val_dir, categories=ts.categories) if val_dir else None
    # fail on undecodable images before any work
    for rec in ts.images + (vs.images if vs else []):
        decode_image(rec)
    if rank:  # other DDP ranks train alongside; rank 0 alone writes and renames the run folder
        return compute(ts, vs, params, work, seed=seed, device=device, resume=state, progress=progress, log=log)
    with atomic_dir(out) as final:  # checks that OUT may be replaced before any training
        if not resume:
            if work.exists():
                shutil.rmtree(work)
            work.mkdir(parents=True)
        result = compute(ts, vs, params, work, seed=seed, device=device, resume=state, progress=progress, log=log)
        plot_history(result.history, work / "results.png")
        inputs = [train_dir] + ([val_dir] if val_dir else [])
        resolved = {k: v for k, v in params_mod.to_dict(params).items() if k not in RESULT_FREE}
        meta = make_meta(STAGE, resolved, seed, inputs,
                         extra={"stop_reason": result.stop_reason, "epochs_done": result.epochs_done,
                                "best_epoch": result.best_epoch, "world_size": world_size()})
        write_json(work / "meta.json", meta)
        for name in ("last.pt", "best.pt", "results.csv", "results.png", "meta.json"):
            shutil.move(str(work / name), final / name)
    shutil.rmtree(work, ignore_errors=True)
    return result


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def decode_image(rec: ImageRecord):
    """(H,W,3) uint8 BGR of a record's image, checked against its size in coco.json. run() calls
    it on every image before training, so a bad image stops the run at once with its name (not
    mid-epoch, from inside a data-loader worker)."""
    import cv2

    bgr = cv2.imread(str(rec.path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError("cannot decode the image", file=rec.path)
    if bgr.shape[:2] != (rec.height, rec.width):
        raise InputError(f"image is {bgr.shape[1]}x{bgr.shape[0]}, coco.json says {rec.width}x{rec.height}",
                         file=rec.path, field="width/height")
    return bgr
