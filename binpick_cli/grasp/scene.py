"""The scene a grasp is checked against: the frame's depth as a labelled point cloud in the camera
frame, plus the bin walls sampled as points, and which way is down."""

from __future__ import annotations

import dataclasses

import numba
import numpy as np

from binpick_cli.pose.observation import View, depth_points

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
        # numpy's min / max over axis 0 of an (N,3) array run ~50x slower than this loop
        self.lo, hi = _bounds(self.points) if len(self.points) else (np.zeros(3), np.zeros(3))
        span = hi - self.lo
        # a dense array of cell starts: far-flung points (a depth without a bin to crop it to)
        # get coarser cells rather than a huge array; the crops stay exact whatever the cell size
        while np.prod(np.floor(span / cell_m) + 1) > 8 * len(self.points) + 4096:
            cell_m *= 2
        self.cell_m = float(cell_m)
        self.dims = (np.floor(span / self.cell_m).astype(np.int64) + 1) if len(self.points) else np.ones(3, np.int64)
        # order: the points sorted by cell, stable; starts[c]:starts[c + 1] the slice of cell c
        self.order, self.starts, by_cell = _cell_order(self.points, self.lo, self.cell_m, self.dims)
        # the kernels' view: the points also stored cell by cell, so a cell's points are read in a row
        self.arrays = (self.points, by_cell, self.order, self.starts, self.lo, self.dims, self.cell_m)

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
    K: np.ndarray | None = None  # with image_shape: the checks' camera (what it cannot see is not free)
    image_shape: tuple[int, int] | None = None  # (H, W): what the camera saw
    cell_m: float = 0.02  # edge of the cells `in_box` looks points up by

    def __post_init__(self) -> None:
        grid = PointGrid(self.points_cam, self.cell_m)
        object.__setattr__(self, "points_cam", grid.points)
        object.__setattr__(self, "_grid", grid)
        object.__setattr__(self, "_label_grids", {})

    def label_grid(self, label: int) -> PointGrid:
        """A PointGrid of the points of one label alone (made on first use), for the checks that
        look for a part's own points in a region crowded with others; its points are
        points_cam[labels == label], in scene order."""
        grids = self._label_grids  # type: ignore[attr-defined]
        if label not in grids:
            if not hasattr(self, "_by_label"):
                # one stable counting sort by label serves every label (a mask over all points each
                # costs as much)
                object.__setattr__(self, "_by_label", _label_order(np.ascontiguousarray(self.labels, np.int64)))
            order, starts, first = self._by_label  # type: ignore[attr-defined]
            k = label - first
            lo, hi = (starts[k], starts[k + 1]) if 0 <= k < len(starts) - 1 else (0, 0)
            grids[label] = PointGrid(self.points_cam[order[lo:hi]], self.cell_m)
        return grids[label]

    def in_box(self, T_cam_from_x: np.ndarray, lo_x: np.ndarray, hi_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points inside the box [lo_x, hi_x] (3,) of frame x, in frame x (n,3), and their
        labels (n,), in scene order."""
        idx, q = self._grid.crop(T_cam_from_x, lo_x, hi_x)  # type: ignore[attr-defined]
        return q, self.labels[idx]

    def label_name(self, label: int) -> str:
        if label == BIN_WALL:
            return "bin_wall"
        if label == BACKGROUND:
            return "scene"
        return f"instance {label - 1}"


@numba.njit(cache=True)
def _label_order(labels):  # pragma: no cover - compiled
    """The stable argsort of integer labels (N,) by counting: (order (N,), starts (L + 1,), the
    smallest label); label first + k holds order[starts[k]:starts[k + 1]]."""
    n = labels.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64), 0
    first, last = labels[0], labels[0]
    for m in range(n):
        first, last = min(first, labels[m]), max(last, labels[m])
    starts = np.zeros(last - first + 2, np.int64)
    for m in range(n):
        starts[labels[m] - first + 1] += 1
    for k in range(1, starts.shape[0]):
        starts[k] += starts[k - 1]
    fill = starts[:-1].copy()
    order = np.empty(n, np.int64)
    for m in range(n):
        k = labels[m] - first
        order[fill[k]] = m
        fill[k] += 1
    return order, starts, first


@numba.njit(cache=True)
def _bounds(points):  # pragma: no cover - compiled
    """(min (3,), max (3,)) over the rows of points (N >= 1, 3)."""
    lo = points[0].copy()
    hi = points[0].copy()
    for m in range(1, points.shape[0]):
        for a in range(3):
            v = points[m, a]
            if v < lo[a]:
                lo[a] = v
            elif v > hi[a]:
                hi[a] = v
    return lo, hi


@numba.njit(cache=True)
def _cell_order(points, lo, cell_m, dims):  # pragma: no cover - compiled
    """A counting sort of the points (N,3) by cell: (order (N,), starts (cells + 1,), the points
    in that order (N,3)); points of one cell keep their input order."""
    n = points.shape[0]
    cell = np.empty(n, np.int64)
    starts = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    for m in range(n):
        i = min(int(np.floor((points[m, 0] - lo[0]) / cell_m)), dims[0] - 1)
        j = min(int(np.floor((points[m, 1] - lo[1]) / cell_m)), dims[1] - 1)
        k = min(int(np.floor((points[m, 2] - lo[2]) / cell_m)), dims[2] - 1)
        cell[m] = (i * dims[1] + j) * dims[2] + k
        starts[cell[m] + 1] += 1
    for c in range(1, starts.shape[0]):
        starts[c] += starts[c - 1]
    fill = starts[:-1].copy()
    order = np.empty(n, np.int64)
    by_cell = np.empty((n, 3))
    for m in range(n):
        at = fill[cell[m]]
        fill[cell[m]] += 1
        order[at] = m
        by_cell[at, 0], by_cell[at, 1], by_cell[at, 2] = points[m, 0], points[m, 1], points[m, 2]
    return order, starts, by_cell


@numba.njit(cache=True)
def _crop(grid, T, lo, hi):  # pragma: no cover - compiled
    """PointGrid.crop's kernel (grid: PointGrid.arrays): (indices ascending, points in frame x)."""
    return _crop_cells(grid, T, lo, hi, True)


@numba.njit(cache=True)
def _crop_any(grid, T, lo, hi):  # pragma: no cover - compiled
    """_crop in the order the cells are visited (not ascending): for callers whose results do not
    depend on the order, or that break ties by index; sorting a large crop costs as much as
    finding it."""
    return _crop_cells(grid, T, lo, hi, False)


@numba.njit(cache=True)
def _crop_cells(grid, T, lo, hi, ascending):  # pragma: no cover - compiled
    """_crop (ascending) or _crop_any (in cell order, the points transformed as they are found)."""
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
    qc = np.empty((0 if ascending else cap, 3))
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
                # without branches: every point is written at n and kept by advancing n (about
                # half the points of a cell fail a test, in no pattern a branch predictor learns)
                for m in range(s0, s1):
                    d0, d1, d2 = by_cell[m, 0] - tx, by_cell[m, 1] - ty, by_cell[m, 2] - tz
                    vx = d0 * r00 + d1 * r10 + d2 * r20
                    vy = d0 * r01 + d1 * r11 + d2 * r21
                    vz = d0 * r02 + d1 * r12 + d2 * r22
                    idx[n] = order[m]
                    if not ascending:
                        qc[n, 0] = vx
                        qc[n, 1] = vy
                        qc[n, 2] = vz
                    n += (vx >= lo0) & (vx <= hi0) & (vy >= lo1) & (vy <= hi1) & (vz >= lo2) & (vz <= hi2)
    if not ascending:
        return idx[:n].copy(), qc[:n].copy()
    idx = np.sort(idx[:n])
    q = np.empty((n, 3))
    for m in range(n):
        pi = idx[m]
        d0, d1, d2 = points[pi, 0] - tx, points[pi, 1] - ty, points[pi, 2] - tz
        q[m, 0] = d0 * r00 + d1 * r10 + d2 * r20
        q[m, 1] = d0 * r01 + d1 * r11 + d2 * r21
        q[m, 2] = d0 * r02 + d1 * r12 + d2 * r22
    return idx, q


def label_image(masks: list[np.ndarray], shape: tuple[int, int],
                boxes: list[tuple[int, int, int, int]] | None = None) -> np.ndarray:
    """(H,W) int32 labels from instance masks (list of (H,W) bool, instance i -> i + 1); where
    masks overlap the earlier instance keeps the pixel. boxes: each mask's bounding box
    (r0, r1, c0, c1) (observation.mask_box), when known: only those pixels are then visited."""
    labels = np.zeros(shape, np.int32)
    for i in range(len(masks) - 1, -1, -1):
        r0, r1, c0, c1 = boxes[i] if boxes is not None else (0, shape[0], 0, shape[1])
        labels[r0:r1, c0:c1][np.asarray(masks[i], bool)[r0:r1, c0:c1]] = i + 1
    return labels


def voxel_downsample(points: np.ndarray, labels: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the mean) per occupied voxel and label, so a target's points never merge with a
    neighbour's; deterministic (sorted by voxel key)."""
    if voxel_size_m <= 0 or len(points) == 0:
        return points, labels
    return _voxel_means(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(labels, np.int64),
                        float(voxel_size_m))


@numba.njit(cache=True)
def _radix_argsort(key):  # pragma: no cover - compiled
    """The stable argsort of non-negative int64 keys (N,), 11 bits a pass, and the keys in that
    order: a few passes over the keys instead of a comparison sort's log N. Every pass's digit
    counts come from one read of the keys, and the keys travel with the indices, so each pass
    reads them in a row."""
    n = key.shape[0]
    top = 0
    for m in range(n):
        top = max(top, key[m])
    passes = 0
    while (top >> (11 * passes)) > 0:
        passes += 1
    order = np.arange(n)
    if passes == 0:
        return order, key.copy()
    count = np.zeros((passes, 2049), np.int64)
    for m in range(n):
        k = key[m]
        for p in range(passes):
            count[p, ((k >> (11 * p)) & 2047) + 1] += 1
    for p in range(passes):
        for b in range(1, 2049):
            count[p, b] += count[p, b - 1]
    keys = key.copy()
    tmp = np.empty(n, np.int64)
    tmp_keys = np.empty(n, np.int64)
    for p in range(passes):
        shift = 11 * p
        for m in range(n):
            k = keys[m]
            d = (k >> shift) & 2047
            at = count[p, d]
            tmp[at] = order[m]
            tmp_keys[at] = k
            count[p, d] = at + 1
        order, tmp = tmp, order
        keys, tmp_keys = tmp_keys, keys
    return order, keys


@numba.njit(cache=True)
def _voxel_means(points, labels, voxel_size_m):  # pragma: no cover - compiled
    """voxel_downsample's kernel: points (N >= 1, 3), labels (N,) -> means (M,3), labels (M,) int32."""
    n = points.shape[0]
    ijk = np.empty((n, 3), np.int64)
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = hi[a] = int(np.floor(points[0, a] / voxel_size_m))
    lab_lo, lab_hi = labels[0], labels[0]
    for m in range(n):
        for a in range(3):
            v = int(np.floor(points[m, a] / voxel_size_m))
            ijk[m, a] = v
            lo[a] = min(lo[a], v)
            hi[a] = max(hi[a], v)
        lab_lo, lab_hi = min(lab_lo, labels[m]), max(lab_hi, labels[m])
    span1, span2, n_lab = hi[1] - lo[1] + 1, hi[2] - lo[2] + 1, lab_hi - lab_lo + 1
    # one integer key per (voxel, label), so a target's points never merge with a neighbour's
    key = np.empty(n, np.int64)
    for m in range(n):
        key[m] = (((ijk[m, 0] - lo[0]) * span1 + ijk[m, 1] - lo[1]) * span2 + ijk[m, 2] - lo[2]) * n_lab \
            + labels[m] - lab_lo
    # stable: a voxel's points are summed in input order, as np.bincount did before this kernel
    order, sorted_key = _radix_argsort(key)
    means = np.empty((n, 3))
    out_labels = np.empty(n, np.int32)
    g = -1
    count = 0
    sx = sy = sz = 0.0
    for t in range(n):
        m = order[t]
        if t == 0 or sorted_key[t] != sorted_key[t - 1]:
            if g >= 0:
                means[g, 0], means[g, 1], means[g, 2] = sx / count, sy / count, sz / count
            g += 1
            count = 0
            sx = sy = sz = 0.0
            out_labels[g] = labels[m]
        sx += points[m, 0]
        sy += points[m, 1]
        sz += points[m, 2]
        count += 1
    means[g, 0], means[g, 1], means[g, 2] = sx / count, sy / count, sz / count
    return means[:g + 1].copy(), out_labels[:g + 1].copy()


@numba.njit(cache=True)
def _inside_box(pts, T, lo, hi):  # pragma: no cover - compiled
    """(N,) bool: points (N,3) inside the box [lo, hi] of frame x, T = T_cam_from_x (the same
    arithmetic as (p - t) @ R, term by term)."""
    out = np.empty(pts.shape[0], np.bool_)
    for m in range(pts.shape[0]):
        d0, d1, d2 = pts[m, 0] - T[0, 3], pts[m, 1] - T[1, 3], pts[m, 2] - T[2, 3]
        ok = True
        for a in range(3):
            v = d0 * T[0, a] + d1 * T[1, a] + d2 * T[2, a]
            if v < lo[a] or v > hi[a]:
                ok = False
                break
        out[m] = ok
    return out


@numba.njit(cache=True)
def _labels_at(labels_hw, rc):  # pragma: no cover - compiled
    """(N,) int32: labels_hw (H,W) read at the (row, col) pixels rc (N,2)."""
    out = np.empty(rc.shape[0], np.int32)
    for m in range(rc.shape[0]):
        out[m] = labels_hw[rc[m, 0], rc[m, 1]]
    return out


@numba.njit(cache=True)
def _kept_with_walls(pts, labels, T, lo, hi, walls):  # pragma: no cover - compiled
    """The points (N,3) inside the box [lo, hi] of frame T (_inside_box) with their labels (N,),
    in order, then the wall points (M,3) labelled BIN_WALL: (points, labels int32)."""
    inside = _inside_box(pts, T, lo, hi)
    n = 0
    for m in range(pts.shape[0]):
        n += inside[m]
    out = np.empty((n + walls.shape[0], 3))
    out_labels = np.empty(n + walls.shape[0], np.int32)
    k = 0
    for m in range(pts.shape[0]):
        if inside[m]:
            out[k, 0], out[k, 1], out[k, 2] = pts[m, 0], pts[m, 1], pts[m, 2]
            out_labels[k] = labels[m]
            k += 1
    for m in range(walls.shape[0]):
        out[k, 0], out[k, 1], out[k, 2] = walls[m, 0], walls[m, 1], walls[m, 2]
        out_labels[k] = BIN_WALL
        k += 1
    return out, out_labels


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
    pts, rc, _ = depth_points(view, step)
    labels = _labels_at(np.ascontiguousarray(labels_hw, np.int32), rc)
    pts, labels = voxel_downsample(pts, labels, voxel_size_m)
    walls = np.zeros((0, 3)) if wall_points_cam is None else np.ascontiguousarray(wall_points_cam, np.float64).reshape(-1, 3)
    if roi is not None:
        T, lo, hi = roi
        pts, labels = _kept_with_walls(pts, labels, np.ascontiguousarray(T, np.float64), np.asarray(lo, np.float64),
                                       np.asarray(hi, np.float64), walls)
    elif len(walls):
        pts = np.concatenate([pts, walls])
        labels = np.concatenate([labels, np.full(len(walls), BIN_WALL, np.int32)])
    v = np.asarray(vertical_cam, np.float64)
    return GraspScene(pts, labels, v / np.linalg.norm(v), K=np.asarray(view.K, np.float64),
                      image_shape=tuple(int(x) for x in depth.shape))
