"""The scene a grasp is checked against: the frame's depth as a labelled point cloud in the camera
frame, plus the bin walls sampled as points, and which way is down."""

from __future__ import annotations

import dataclasses

import numba
import numpy as np

from binpick_cli.geometry import camera, transforms
from binpick_cli.pose.observation import View, pixel_rays

BACKGROUND = 0  # depth pixels in no instance mask (bin floor, unlabelled parts)
BIN_WALL = -1  # points sampled on the bin model


class PointGrid:
    """Points (N,3) of one frame listed by the cubic cell of edge cell_m they fall in, for
    cropping by an oriented box without touching the points far from it."""

    def __init__(self, points: np.ndarray, cell_m: float = 0.02):
        self.points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(self.points)):
            raise ValueError("points: expected finite coordinates")
        if not cell_m > 0:
            raise ValueError("cell_m: expected a length > 0 in metres")
        self.lo = self.points.min(axis=0) if len(self.points) else np.zeros(3)
        span = self.points.max(axis=0) - self.lo if len(self.points) else np.zeros(3)
        # a dense array of cell starts: far-flung points (a depth without a bin to crop it to)
        # get coarser cells rather than a huge array; the crops stay exact whatever the cell size
        while np.prod(np.floor(span / cell_m) + 1) > 8 * len(self.points) + 4096:
            cell_m *= 2
        self.cell_m = float(cell_m)
        ijk = np.floor((self.points - self.lo) / self.cell_m).astype(np.int64)
        self.dims = ijk.max(axis=0) + 1 if len(self.points) else np.ones(3, np.int64)
        flat = (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2]
        self.order = np.argsort(flat, kind="stable")
        self.starts = np.searchsorted(flat[self.order], np.arange(int(np.prod(self.dims)) + 1))
        # the kernels' view: the points also stored cell by cell, so a cell's points are read in a row
        self.arrays = (self.points, np.ascontiguousarray(self.points[self.order]), self.order, self.starts,
                       self.lo, self.dims, self.cell_m)

    def crop(self, T_cam_from_x: np.ndarray, lo_x: np.ndarray, hi_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices (n,) ascending of the points inside the box [lo_x, hi_x] (3,, finite) of frame
        x, and those points in frame x (n,3). Only the cells the box can touch are visited (a cell spans
        its half edge times sum|R[:, a]| along box axis a)."""
        if len(self.points) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        return _crop(self.arrays, np.ascontiguousarray(T_cam_from_x, np.float64), np.asarray(lo_x, np.float64),
                     np.asarray(hi_x, np.float64))


@dataclasses.dataclass(frozen=True, eq=False)
class GraspScene:
    """points_cam (N,3) float64 metres, camera frame; labels (N,) int32: BACKGROUND, BIN_WALL, or
    i + 1 for instance i of the frame's instance list; vertical_cam (3,) unit vector pointing down
    (gravity) in the camera frame."""

    points_cam: np.ndarray
    labels: np.ndarray
    vertical_cam: np.ndarray
    K: np.ndarray | None = None  # with image_shape: `in_view` tests against the camera
    image_shape: tuple[int, int] | None = None  # (H, W): what the camera saw
    cell_m: float = 0.02  # edge of the cells `in_box` looks points up by

    def __post_init__(self) -> None:
        grid = PointGrid(self.points_cam, self.cell_m)
        object.__setattr__(self, "points_cam", grid.points)
        object.__setattr__(self, "_grid", grid)

    def in_box(self, T_cam_from_x: np.ndarray, lo_x: np.ndarray, hi_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points inside the box [lo_x, hi_x] (3,) of frame x, in frame x (n,3), and their
        labels (n,), in scene order."""
        idx, q = self._grid.crop(T_cam_from_x, lo_x, hi_x)  # type: ignore[attr-defined]
        return q, self.labels[idx]

    def in_view(self, T_cam_from_x: np.ndarray, corners_x: np.ndarray) -> bool:
        """Whether every corner (M,3, frame x) projects inside the image in front of the camera:
        beyond the image the depth says nothing, so a gripper part there is checked against
        nothing. True without K / image_shape."""
        if self.K is None or self.image_shape is None:
            return True
        c = transforms.apply(T_cam_from_x, corners_x)
        if np.any(c[:, 2] <= 1e-3):
            return False
        u, v = camera.project(self.K, c).T
        h, w = self.image_shape
        return bool(np.all((u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)))

    def label_name(self, label: int) -> str:
        if label == BIN_WALL:
            return "bin_wall"
        if label == BACKGROUND:
            return "scene"
        return f"instance {label - 1}"


@numba.njit(cache=True)
def _crop(grid, T, lo, hi):  # pragma: no cover - compiled
    """PointGrid.crop's kernel (grid: PointGrid.arrays): (indices ascending, points in frame x)."""
    points, by_cell, order, starts, g_lo, dims, cell_m = grid
    R = T[:3, :3]
    c = np.empty(3)
    h = np.empty(3)
    reach = np.empty(3)
    a = np.empty(3, np.int64)
    b = np.empty(3, np.int64)
    for ax in range(3):
        c[ax] = 0.5 * (lo[ax] + hi[ax])
        h[ax] = 0.5 * (hi[ax] - lo[ax])
        reach[ax] = h[ax] + 0.5 * cell_m * (abs(R[0, ax]) + abs(R[1, ax]) + abs(R[2, ax]))
    for r in range(3):
        cc = R[r, 0] * c[0] + R[r, 1] * c[1] + R[r, 2] * c[2] + T[r, 3]
        hc = abs(R[r, 0]) * h[0] + abs(R[r, 1]) * h[1] + abs(R[r, 2]) * h[2]
        a[r] = max(int(np.floor((cc - hc - g_lo[r]) / cell_m)), 0)
        b[r] = min(int(np.floor((cc + hc - g_lo[r]) / cell_m)), dims[r] - 1)
    # scalars: the point loops below then hold them in registers
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2]
    tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
    lo0, lo1, lo2, hi0, hi1, hi2 = lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
    cap = 0
    for i in range(a[0], b[0] + 1):
        for j in range(a[1], b[1] + 1):
            base = (i * dims[1] + j) * dims[2]
            if b[2] >= a[2]:
                cap += starts[base + b[2] + 1] - starts[base + a[2]]
    idx = np.empty(cap, np.int64)
    n = 0
    for i in range(a[0], b[0] + 1):
        for j in range(a[1], b[1] + 1):
            for k in range(a[2], b[2] + 1):
                cell = (i * dims[1] + j) * dims[2] + k
                s0, s1 = starts[cell], starts[cell + 1]
                if s0 == s1:
                    continue
                e0 = g_lo[0] + (i + 0.5) * cell_m - T[0, 3]
                e1 = g_lo[1] + (j + 0.5) * cell_m - T[1, 3]
                e2 = g_lo[2] + (k + 0.5) * cell_m - T[2, 3]
                near = True
                for ax in range(3):
                    if abs(e0 * R[0, ax] + e1 * R[1, ax] + e2 * R[2, ax] - c[ax]) > reach[ax]:
                        near = False
                if not near:
                    continue
                for m in range(s0, s1):
                    d0, d1, d2 = by_cell[m, 0] - tx, by_cell[m, 1] - ty, by_cell[m, 2] - tz
                    v = d0 * r02 + d1 * r12 + d2 * r22  # z first: a crop's depth range drops the most
                    if v < lo2 or v > hi2:
                        continue
                    v = d0 * r00 + d1 * r10 + d2 * r20
                    if v < lo0 or v > hi0:
                        continue
                    v = d0 * r01 + d1 * r11 + d2 * r21
                    if v < lo1 or v > hi1:
                        continue
                    idx[n] = order[m]
                    n += 1
    idx = np.sort(idx[:n])
    q = np.empty((n, 3))
    for m in range(n):
        pi = idx[m]
        d0, d1, d2 = points[pi, 0] - tx, points[pi, 1] - ty, points[pi, 2] - tz
        q[m, 0] = d0 * r00 + d1 * r10 + d2 * r20
        q[m, 1] = d0 * r01 + d1 * r11 + d2 * r21
        q[m, 2] = d0 * r02 + d1 * r12 + d2 * r22
    return idx, q


def label_image(masks: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """(H,W) int32 labels from instance masks (list of (H,W) bool, instance i -> i + 1); where
    masks overlap the earlier instance keeps the pixel."""
    labels = np.zeros(shape, np.int32)
    for i in range(len(masks) - 1, -1, -1):
        labels[np.asarray(masks[i], bool)] = i + 1
    return labels


def voxel_downsample(points: np.ndarray, labels: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the mean) per occupied voxel and label, so a target's points never merge with a
    neighbour's; deterministic (sorted by voxel key)."""
    if voxel_size_m <= 0 or len(points) == 0:
        return points, labels
    ijk = np.floor(points / voxel_size_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    lab = labels.astype(np.int64) - int(labels.min())
    # one integer key per (voxel, label): a 1-D unique sorts far faster than unique(axis=0)
    key = ((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]) * (int(lab.max()) + 1) + lab
    uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    mean = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(uniq)) for k in range(3)], axis=1)
    return mean / counts[:, None], labels[first].astype(np.int32)


def build(view: View, labels_hw: np.ndarray, voxel_size_m: float, vertical_cam: np.ndarray,
          wall_points_cam: np.ndarray | None = None,
          roi: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> GraspScene:
    """Scene of one frame: every valid depth pixel de-projected (lens distortion undone), labelled
    by `labels_hw` (H,W), kept when inside `roi` (T_cam_from_box (4,4), lo (3,), hi (3,): a box
    around the bin), voxel-downsampled, plus the bin-wall points (M,3) already in the camera
    frame."""
    depth = np.asarray(view.depth_m)
    # a voxel spans several pixels at bin distances: every `step`-th pixel still puts two or more
    # samples into each voxel along each axis, for a fraction of the work
    coarse = depth[::8, ::8]
    z_med = float(np.median(coarse[coarse > 0])) if np.any(coarse > 0) else 0.0
    step = max(1, int(round(voxel_size_m * float(view.K[0, 0]) / (2 * z_med)))) if z_med > 0 else 1
    sub = depth[::step, ::step]
    rows, cols = np.nonzero(np.isfinite(sub) & (sub > 0))
    rows, cols = rows * step, cols * step
    rays = pixel_rays(view, np.stack([cols, rows], axis=1))
    pts = rays * depth[rows, cols].astype(np.float64)[:, None]
    labels = np.asarray(labels_hw, np.int32)[rows, cols]
    pts, labels = voxel_downsample(pts, labels, voxel_size_m)
    if roi is not None:
        T, lo, hi = roi
        d = pts - T[:3, 3]
        local = d[:, 0:1] * T[0, :3] + d[:, 1:2] * T[1, :3] + d[:, 2:3] * T[2, :3]
        inside = np.all((local >= lo) & (local <= hi), axis=1)
        pts, labels = pts[inside], labels[inside]
    if wall_points_cam is not None and len(wall_points_cam):
        pts = np.concatenate([pts, np.asarray(wall_points_cam, np.float64)])
        labels = np.concatenate([labels, np.full(len(wall_points_cam), BIN_WALL, np.int32)])
    v = np.asarray(vertical_cam, np.float64)
    return GraspScene(pts, labels, v / np.linalg.norm(v), K=np.asarray(view.K, np.float64),
                      image_shape=tuple(int(x) for x in depth.shape))
