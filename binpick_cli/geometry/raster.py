"""Exact rasterisation at pixel centres, and the points of a mask that hold its convex hull.

Pixel (r, c) of an image has its centre at x = c, y = r (OpenCV's convention); a triangle covers
the pixel when that centre lies inside it or on its border, which is what a GPU rasteriser samples
(up to its tie-breaking on shared edges, a set of measure zero)."""

from __future__ import annotations

import numba
import numpy as np


def fill_triangles(tri_xy: np.ndarray, height_px: int, width_px: int) -> np.ndarray:
    """(H,W) bool: the pixels whose centres lie in at least one of the triangles (T,3,2) (x, y
    pixel coordinates of the image's own grid, anywhere: the parts outside it are clipped);
    degenerate triangles (under 1e-9 px², collinear up to round-off) cover nothing."""
    tri = np.ascontiguousarray(tri_xy, np.float64).reshape(-1, 3, 2)
    if not np.all(np.isfinite(tri)):
        raise ValueError("tri_xy: expected finite pixel coordinates")
    return _fill(tri, int(height_px), int(width_px))


@numba.njit(cache=True)
def _fill(tri, h, w):  # pragma: no cover - compiled
    out = np.zeros((h, w), np.bool_)
    for t in range(tri.shape[0]):
        x0, y0, x1, y1, x2, y2 = tri[t, 0, 0], tri[t, 0, 1], tri[t, 1, 0], tri[t, 1, 1], tri[t, 2, 0], tri[t, 2, 1]
        if abs((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)) <= 1e-9:
            continue  # under 1e-9 px² (collinear up to round-off): no centre lies inside, only on it
        # clamped before the integer conversion: far-off vertices must not wrap around
        r0 = int(np.ceil(max(min(y0, y1, y2), -1.0)))
        r1 = int(np.floor(min(max(y0, y1, y2), float(h))))
        r0, r1 = max(r0, 0), min(r1, h - 1)
        for r in range(r0, r1 + 1):
            y = float(r)
            xl, xr = np.inf, -np.inf
            for e in range(3):
                # each edge from its lower end, so the two triangles sharing it meet it at the same x
                ax, ay = tri[t, e, 0], tri[t, e, 1]
                bx, by = tri[t, (e + 1) % 3, 0], tri[t, (e + 1) % 3, 1]
                if ay > by:
                    ax, ay, bx, by = bx, by, ax, ay
                if ay == by or y < ay or y > by:
                    continue  # a horizontal edge's ends are the other two edges' ends
                # an end's row takes the end itself (the formula can round past it)
                x = ax if y == ay else (bx if y == by else ax + (y - ay) * (bx - ax) / (by - ay))
                xl = min(xl, x)
                xr = max(xr, x)
            c0 = max(int(np.ceil(max(xl, -1.0))), 0) if xl <= xr else w
            c1 = min(int(np.floor(min(xr, float(w)))), w - 1) if xl <= xr else -1
            for c in range(c0, c1 + 1):
                out[r, c] = True
    return out


def hull_points(mask: np.ndarray) -> np.ndarray:
    """(N,2) float32 (x, y): the vertices of the convex hull of the (H,W) bool mask's pixel
    centres, in order, without collinear ones; empty for an empty mask. The hull of each row's first
    and last pixel is the hull of all of them; taken row by row they come sorted, so the monotone
    chain needs no sort (cv2.convexHull would sort them again: ten times the cost)."""
    return _hull_of_row_ends(*_row_ends(np.ascontiguousarray(mask, np.bool_)))


@numba.njit(cache=True)
def _row_ends(mask):  # pragma: no cover - compiled
    """Each row's first and last True column of mask (H,W) (w and -1 in an empty row)."""
    h, w = mask.shape
    first = np.full(h, w, np.int64)
    last = np.full(h, -1, np.int64)
    for r in range(h):
        for c in range(w):
            if mask[r, c]:
                first[r] = c
                break
        if first[r] == w:
            continue
        for c in range(w - 1, first[r] - 1, -1):
            if mask[r, c]:
                last[r] = c
                break
    return first, last


@numba.njit(cache=True)
def _hull_of_row_ends(first, last):  # pragma: no cover - compiled
    """hull_points from each row's first and last column (H,) (first > last: an empty row)."""
    h = first.shape[0]
    pts = np.empty((2 * h, 2), np.float64)
    n = 0
    for r in range(h):
        if first[r] > last[r]:
            continue
        pts[n, 0], pts[n, 1] = first[r], r
        n += 1
        if last[r] != first[r]:
            pts[n, 0], pts[n, 1] = last[r], r
            n += 1
    # Andrew's monotone chain over the points in (y, x) order: out along one side, back along the other
    hull = np.empty((2 * n + 1, 2), np.float64)
    k = 0
    n_first = 0
    for t in range(2 * n - 1):
        m = t if t < n else 2 * n - 2 - t
        x, y = pts[m, 0], pts[m, 1]
        floor = 2 if t < n else n_first + 1
        while k >= floor and ((hull[k - 1, 0] - hull[k - 2, 0]) * (y - hull[k - 2, 1])
                              - (hull[k - 1, 1] - hull[k - 2, 1]) * (x - hull[k - 2, 0])) <= 0:
            k -= 1
        hull[k, 0], hull[k, 1] = x, y
        k += 1
        if t == n - 1:
            n_first = k
    k = k - 1 if n > 1 else n  # the way back ends where it began
    out = np.empty((max(k, 0), 2), np.float32)
    for m in range(out.shape[0]):
        out[m, 0], out[m, 1] = hull[m, 0], hull[m, 1]
    return out
