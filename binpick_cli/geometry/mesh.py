"""Triangle-mesh helpers in the object frame (pure numpy): surface sampling and diameter."""

from __future__ import annotations

import numpy as np


def face_normals_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (F,3) (right-hand rule over the face's vertex order) and areas (F,) of a mesh
    with vertices (V,3) and faces (F,3) int; degenerate faces get a zero normal and area 0."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return normals, 0.5 * norm


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`n` points (n,3) uniformly distributed over the mesh surface (area-weighted faces, uniform
    barycentric coordinates) and their face normals (n,3). Deterministic for a given seed."""
    normals, areas = face_normals_areas(vertices, faces)
    total = areas.sum()
    if n <= 0 or not total > 0:
        raise ValueError("sample_surface: expected n > 0 and a mesh with non-zero area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(areas), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1.0 - s, s * (1.0 - r2), s * r2
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)[face]
    pts = w0[:, None] * v[f[:, 0]] + w1[:, None] * v[f[:, 1]] + w2[:, None] * v[f[:, 2]]
    return pts, normals[face]


def diameter(points: np.ndarray) -> float:
    """Largest distance between two of the points (N,3), in their unit (BOP's object diameter when
    given the mesh vertices). Exact: over the convex hull's vertices when there are many points."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) > 2000:
        from scipy.spatial import ConvexHull

        p = p[ConvexHull(p).vertices]
    best = 0.0
    for i in range(0, len(p), 512):
        d = np.linalg.norm(p[i:i + 512, None, :] - p[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best
