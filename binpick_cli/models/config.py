"""Architecture configuration of the multi-task network: what a checkpoint needs to rebuild it."""

from __future__ import annotations

import dataclasses
from typing import Any

TASKS = ("det", "seg", "kpt")
# YOLOv8 scales: (depth multiple, width multiple, max channels)
SCALES = {"n": (0.33, 0.25, 1024), "s": (0.33, 0.50, 1024), "m": (0.67, 0.75, 768)}
STRIDES = (8, 16, 32)


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """num_classes: C classes (dataset categories in id order). num_keypoints: K per instance (the
    same K for every class; 0 without the kpt task). tasks: "det" always, plus "seg" and/or "kpt"
    (the single-task variants of paper 000 Table 2 drop one). in_channels: 3 for RGB (4 for RGB-D).
    reg_max: DFL bins per box side. num_protos: mask prototypes (and coefficients per anchor)."""

    num_classes: int
    num_keypoints: int = 0
    tasks: tuple[str, ...] = TASKS
    scale: str = "n"
    in_channels: int = 3
    reg_max: int = 16
    num_protos: int = 32

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {self.num_classes}")
        if self.scale not in SCALES:
            raise ValueError(f"scale: expected one of {', '.join(SCALES)}, got {self.scale!r}")
        tasks = tuple(self.tasks)
        if "det" not in tasks or not set(tasks) <= set(TASKS) or len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks: expected 'det' plus any of 'seg', 'kpt', got {list(tasks)}")
        object.__setattr__(self, "tasks", tuple(t for t in TASKS if t in tasks))
        if "kpt" in tasks and self.num_keypoints < 1:
            raise ValueError("num_keypoints: the kpt task needs at least one keypoint")
        if self.in_channels < 1 or self.reg_max < 2 or self.num_protos < 1:
            raise ValueError("in_channels, reg_max, num_protos: expected >= 1, >= 2, >= 1")

    @property
    def has_seg(self) -> bool:
        return "seg" in self.tasks

    @property
    def has_kpt(self) -> bool:
        return "kpt" in self.tasks

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["tasks"] = list(self.tasks)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NetConfig":
        """Raises ValueError("field: ...") for unknown or bad fields."""
        if not isinstance(d, dict):
            raise ValueError("config: expected a mapping")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config: unknown field(s) {sorted(unknown)}")
        kw = dict(d)
        if "tasks" in kw:
            kw["tasks"] = tuple(kw["tasks"])
        try:
            return cls(**kw)
        except TypeError as e:
            raise ValueError(f"config: {e}") from None
