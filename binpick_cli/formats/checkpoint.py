"""Model checkpoint (`binpick.checkpoint` v1): one `.pt` file that is enough to run `infer`.

A plain dict of tensors, numbers, strings and lists saved with `torch.save`, so it loads with
`torch.load(weights_only=True)` (nothing is unpickled but tensors and builtins):

  schema, schema_version     "binpick.checkpoint", 1
  config                     NetConfig.to_dict(): architecture
  state_dict                 weights to run (the EMA weights when training used EMA)
  categories                 COCO categories of the training set, in class-index order (class i
                             = categories[i]); each with keypoints, skeleton, and where known
                             kpt_oks_sigmas / flip_pairs. The network predicts K =
                             config.num_keypoints slots; a category with fewer keypoints uses the
                             first len(keypoints) slots (infer drops the rest)
  input_size                 square network input side, px (images are letterboxed to it)
  normalisation              {"scale": 1/255, "pad_value": 114}: x = rgb_uint8 * scale, RGB order
  kpt_perms                  per class, list of keypoint permutations (0-based, identity first)
                             from the objects' declared symmetries
  train                      optional: what `--resume` needs (epoch, step, optimizer, EMA, RNG,
                             history); absent in a shipped model
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import atomic_file

SCHEMA = "binpick.checkpoint"
SCHEMA_VERSION = 1


@dataclasses.dataclass
class Checkpoint:
    config: Any  # models.config.NetConfig
    state_dict: dict
    categories: list[dict]
    input_size: int
    kpt_perms: list[list[list[int]]]
    normalisation: dict = dataclasses.field(default_factory=lambda: {"scale": 1.0 / 255.0, "pad_value": 114})
    train: dict | None = None

    @property
    def class_names(self) -> list[str]:
        return [c["name"] for c in self.categories]


def to_dict(ckpt: Checkpoint) -> dict:
    d = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "config": ckpt.config.to_dict(),
         "state_dict": ckpt.state_dict, "categories": ckpt.categories, "input_size": int(ckpt.input_size),
         "normalisation": dict(ckpt.normalisation), "kpt_perms": ckpt.kpt_perms}
    if ckpt.train is not None:
        d["train"] = ckpt.train
    return d


def save(path: str | Path, ckpt: Checkpoint) -> None:
    """Atomic: a reader never sees a half-written checkpoint."""
    import torch

    buf = io.BytesIO()
    torch.save(to_dict(ckpt), buf)
    with atomic_file(path, "wb") as fh:
        fh.write(buf.getvalue())


def validate(d: Any, source: str | Path) -> Checkpoint:
    from binpick_cli.models.config import NetConfig

    if not isinstance(d, dict):
        raise InputError("expected a binpick checkpoint (a mapping)", file=source, field="schema")
    if d.get("schema") != SCHEMA:
        raise InputError(f"expected {SCHEMA!r}, got {d.get('schema')!r} (not a binpick checkpoint?)",
                         file=source, field="schema")
    if d.get("schema_version") != SCHEMA_VERSION:
        raise InputError(f"expected {SCHEMA_VERSION}, got {d.get('schema_version')!r}", file=source,
                         field="schema_version")
    for key in ("config", "state_dict", "categories", "input_size", "kpt_perms"):
        if key not in d:
            raise InputError("missing", file=source, field=key)
    try:
        cfg = NetConfig.from_dict(d["config"])
    except (ValueError, TypeError) as e:  # TypeError: e.g. tasks that are not a list
        raise InputError(str(e), file=source, field="config") from None
    cats = d["categories"]
    if not isinstance(cats, list) or len(cats) != cfg.num_classes:
        raise InputError(f"expected {cfg.num_classes} categories (config.num_classes)", file=source,
                         field="categories")
    for i, c in enumerate(cats):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not isinstance(c.get("id"), int):
            raise InputError("expected a COCO category with id and name", file=source, field=f"categories[{i}]")
        if not isinstance(c.get("keypoints", []), list) or len(c.get("keypoints", [])) > cfg.num_keypoints:
            raise InputError(f"expected at most {cfg.num_keypoints} keypoint names (config.num_keypoints)",
                             file=source, field=f"categories[{i}].keypoints")
    size = d["input_size"]
    if not isinstance(size, int) or size < 32 or size % 32:
        raise InputError(f"expected a multiple of 32, got {size!r}", file=source, field="input_size")
    perms = d["kpt_perms"]
    if not isinstance(perms, list) or len(perms) != cfg.num_classes:
        raise InputError(f"expected one permutation list per class ({cfg.num_classes})", file=source,
                         field="kpt_perms")
    k = cfg.num_keypoints
    for i, plist in enumerate(perms):
        if (not isinstance(plist, list) or not plist or plist[0] != list(range(k))
                or any(not isinstance(p, list) or any(type(v) is not int for v in p) or sorted(p) != list(range(k))
                       for p in plist)):
            raise InputError(f"expected permutations of range({k}), identity first", file=source,
                             field=f"kpt_perms[{i}]")
    if not isinstance(d["state_dict"], dict):
        raise InputError("expected a mapping of tensors", file=source, field="state_dict")
    return Checkpoint(config=cfg, state_dict=d["state_dict"], categories=cats, input_size=size,
                      kpt_perms=perms, normalisation=d.get("normalisation", {"scale": 1.0 / 255.0, "pad_value": 114}),
                      train=d.get("train"))


def load(path: str | Path) -> Checkpoint:
    """weights_only=True: a tampered file cannot run code; anything else is exit 2."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", file=path)
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError, AttributeError, KeyError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"cannot load as a checkpoint ({first[:200]})", file=path) from None
    return validate(d, path)


def build_model(ckpt: Checkpoint, source: str | Path = "checkpoint"):
    """The network with the checkpoint's weights, in eval mode. A state dict from another
    architecture (missing, unexpected or mis-shaped tensors) is an InputError."""
    from binpick_cli.models.net import MultiTaskNet

    model = MultiTaskNet(ckpt.config)
    own = model.state_dict()
    missing = sorted(set(own) - set(ckpt.state_dict))
    unexpected = sorted(set(ckpt.state_dict) - set(own))
    shape = sorted(k for k in set(own) & set(ckpt.state_dict)
                   if tuple(own[k].shape) != tuple(getattr(ckpt.state_dict[k], "shape", ())))
    if missing or unexpected or shape:
        what = (f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}" if unexpected
                else f"shape of {shape[:3]}")
        raise InputError(f"weights do not fit the architecture in config ({what})", file=source, field="state_dict")
    model.load_state_dict(ckpt.state_dict)
    model.eval()
    return model
