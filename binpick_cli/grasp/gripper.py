"""Gripper geometry in the `grasp` frame, as rank-grasps checks it.

The grasp frame (DESIGN.md §4): z = approach direction (from the gripper towards the part), for a
parallel jaw x = closing direction (finger 1 at -x, finger 2 at +x), y = z × x. Its origin is the
tool centre point:
- parallel jaw: the point midway between the two fingertips; the fingers occupy
  z in [-finger_length_m, 0], the palm lies behind them (z < -finger_length_m);
- suction: the centre of the cup's lip, where it touches the surface; the cup occupies
  z in [-cup_height_m, 0] and the body behind it.

Every part is a `Primitive` (an axis-aligned box or a z-axis cylinder in the grasp frame), so a
collision test is a points-in-primitive test after one rigid transform, and the volume swept
along the approach from the pre-grasp pose (paper 002 eq. 19, a pure translation along -z by
`pre_grasp_distance_m`) is the same primitive extended along -z.

Loaded from YAML by formats/gripper.py; all lengths in metres.
"""

from __future__ import annotations

import dataclasses

import numpy as np

KINDS = ("parallel_jaw", "suction")


_CORNER_BITS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # (8,3): lo (0) or hi (1) per axis


@dataclasses.dataclass(frozen=True)
class Primitive:
    """A box (lo, hi: (3,) corners in the grasp frame) or a cylinder about the grasp z axis
    (centre x, y = 0, radius_m, z in [lo[2], hi[2]]). `name` says which part it is
    (finger_1, finger_2, palm, cup, body) for rejection reasons."""

    name: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    radius_m: float | None = None  # set: a cylinder about z; lo/hi x, y are then ±radius_m

    def swept(self, distance_m: float) -> "Primitive":
        """The volume covered while the primitive moves from -distance_m along z to where it is."""
        lo = (self.lo[0], self.lo[1], self.lo[2] - distance_m)
        return dataclasses.replace(self, lo=lo)

    def inflated(self, margin_m: float, tip_margin_m: float | None = None) -> "Primitive":
        """Grown by margin_m on every side, or by tip_margin_m on its +z side (towards the part)
        when given."""
        m = margin_m
        tip = m if tip_margin_m is None else tip_margin_m
        r = None if self.radius_m is None else self.radius_m + m
        return dataclasses.replace(self, lo=tuple(v - m for v in self.lo),
                                   hi=(self.hi[0] + m, self.hi[1] + m, self.hi[2] + tip), radius_m=r)

    def contains(self, pts_grasp: np.ndarray) -> np.ndarray:
        """(N,) bool: which points (N,3) in the grasp frame lie inside."""
        p = np.asarray(pts_grasp, dtype=np.float64)
        inside = (p[:, 2] >= self.lo[2]) & (p[:, 2] <= self.hi[2])
        if self.radius_m is None:
            inside &= (p[:, 0] >= self.lo[0]) & (p[:, 0] <= self.hi[0]) & (p[:, 1] >= self.lo[1]) & (p[:, 1] <= self.hi[1])
        else:
            inside &= p[:, 0] ** 2 + p[:, 1] ** 2 <= self.radius_m ** 2
        return inside

    def distance(self, pts_grasp: np.ndarray) -> np.ndarray:
        """(N,) Euclidean distance (m) of points (N,3) in the grasp frame to the primitive, 0 inside."""
        p = np.asarray(pts_grasp, dtype=np.float64)
        dz = np.maximum(np.maximum(self.lo[2] - p[:, 2], p[:, 2] - self.hi[2]), 0.0)
        if self.radius_m is None:
            dx = np.maximum(np.maximum(self.lo[0] - p[:, 0], p[:, 0] - self.hi[0]), 0.0)
            dy = np.maximum(np.maximum(self.lo[1] - p[:, 1], p[:, 1] - self.hi[1]), 0.0)
            return np.sqrt(dx * dx + dy * dy + dz * dz)
        dr = np.maximum(np.hypot(p[:, 0], p[:, 1]) - self.radius_m, 0.0)
        return np.sqrt(dr * dr + dz * dz)

    def corners(self) -> np.ndarray:
        """(8,3) corners of the primitive's box (a cylinder's bounding box) in the grasp frame."""
        return np.where(_CORNER_BITS == 0, np.asarray(self.lo, np.float64), np.asarray(self.hi, np.float64))


@dataclasses.dataclass(frozen=True)
class ParallelJaw:
    """Two-finger gripper. Opening between the fingers' inner faces in [min_opening_m,
    max_opening_m]; each finger a box finger_thickness_m (along x) × finger_width_m (along y) ×
    finger_length_m (along z); the palm a box palm_width_m (x) × palm_depth_m (y) × palm_height_m
    (z) centred on the z axis behind the fingers."""

    name: str
    max_opening_m: float
    min_opening_m: float
    finger_length_m: float
    finger_width_m: float
    finger_thickness_m: float
    palm_width_m: float
    palm_depth_m: float
    palm_height_m: float
    max_force_n: float = 100.0
    kind: str = "parallel_jaw"

    def primitives(self, opening_m: float) -> tuple[Primitive, ...]:
        """Fingers (inner faces at x = ±opening_m/2) and palm at an opening width."""
        h = opening_m / 2
        t, w, L = self.finger_thickness_m, self.finger_width_m / 2, self.finger_length_m
        return (Primitive("finger_1", (-h - t, -w, -L), (-h, w, 0.0)),
                Primitive("finger_2", (h, -w, -L), (h + t, w, 0.0)),
                Primitive("palm", (-self.palm_width_m / 2, -self.palm_depth_m / 2, -L - self.palm_height_m),
                          (self.palm_width_m / 2, self.palm_depth_m / 2, -L)))

    def closing_region(self, opening_m: float) -> Primitive:
        """The volume between the fingers at an opening width: what the jaws would squeeze."""
        h, w = opening_m / 2, self.finger_width_m / 2
        return Primitive("closing_region", (-h, -w, -self.finger_length_m), (h, w, 0.0))


@dataclasses.dataclass(frozen=True)
class Suction:
    """Suction cup of cup_diameter_m and cup_height_m on a body (a cylinder body_diameter_m ×
    body_length_m behind the cup). The seal holds on a patch that deviates from a plane by at most
    seal_tolerance_m over the cup's diameter, approached at most max_tilt_deg off the patch normal."""

    name: str
    cup_diameter_m: float
    cup_height_m: float
    body_diameter_m: float
    body_length_m: float
    max_tilt_deg: float
    seal_tolerance_m: float
    max_force_n: float = 20.0
    kind: str = "suction"

    def primitives(self, opening_m: float | None = None) -> tuple[Primitive, ...]:
        r, h = self.cup_diameter_m / 2, self.cup_height_m
        rb = self.body_diameter_m / 2
        return (Primitive("cup", (-r, -r, -h), (r, r, 0.0), radius_m=r),
                Primitive("body", (-rb, -rb, -h - self.body_length_m), (rb, rb, -h), radius_m=rb))


Gripper = ParallelJaw | Suction
