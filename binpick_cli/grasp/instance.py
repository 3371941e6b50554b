"""Family 1: top-down grasp candidates from instance scores (paper 000 §2.3, eqs. 2-4, Algorithm 2).

For instance i with mask M (visible pixels), keypoints k_j (j = 1..K, OpenCV px) with confidences
c_j and the estimated pose T_cam_from_obj, with E the model's silhouette rendered at that pose
(every mesh triangle projected with K and the lens distortion and filled, not clipped to the
image, so a part cut by the border loses area too):

- S_area = min(1, |M| / |E|): the visible share of the area the part should have at its pose
  (and so at its depth);
- S_compact = min(1, C(M) / C(E)) with C(X) = |X| / area(minAreaRect(X)) (the rectangle through the
  pixel centres, a pixel wider each way, so it covers the pixels' squares): how much of its minimum
  rectangle the mask fills, relative to what the part's own outline fills (1 for a rectangular
  part seen whole, whatever its shape; bites taken out by occluders lower it);
- S_mask = w_a·S_area + w_c·S_compact (eq. 2);
- S_vis = (1/K) Σ_j v_j with v_j = 1 when keypoint j is visible (ground truth v = 2; a prediction
  with c_j >= keypoint_min_conf);
- S_inside = (1/K) Σ_j [k_j in M dilated by inside_tolerance_px] (corner keypoints lie on the
  mask's border);
- S_geo = (1/K) Σ_j exp(-d_j² / (2 |E| κ_j²)): the OKS between the keypoints and the model's
  keypoints projected at the pose, d_j in px, κ_j = 2σ_j from the class's oks sigmas (COCO's
  convention), so keypoints that no rigid placement of the model explains score low;
- S_conf = (1/K) Σ_j c_j (ground truth: 1 for visible, 0 otherwise);
- S_kpt = w_v·S_vis + w_p·S_inside + w_g·S_geo + w_q·S_conf (eq. 3);
- S = α·S_mask + β·S_kpt (eq. 4).

Algorithm 2: reject when S_mask < τ_m (0.91) or S_kpt < τ_k (0.94), keep when S >= τ_s (0.92).

The grasp itself is top-down on the face of the part that looks at the camera: origin at that
face's centre, approach along minus its outward normal, the jaws closing across the face's
shorter side (the longer as a second choice); rank-grasps then measures the width and checks
collisions (grasp/collision.py).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numba
import numpy as np

from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.geometry import raster, transforms
from binpick_cli.pose.observation import mask_box


@dataclasses.dataclass(frozen=True)
class InstanceParams:
    w_area: float = 0.5
    w_compact: float = 0.5
    w_vis: float = 0.25
    w_inside: float = 0.25
    w_geo: float = 0.25
    w_conf: float = 0.25
    alpha: float = 0.5
    beta: float = 0.5
    tau_mask: float = 0.91
    tau_kpt: float = 0.94
    tau_score: float = 0.92
    keypoint_min_conf: float = 0.5
    inside_tolerance_px: float = 3.0
    # pickup points tried along the part (fractions of its half length), the centre first
    offsets: tuple[float, ...] = (0.0, 0.5, -0.5)
    default_oks_sigma: float = 0.05  # classes that declare no oks sigmas

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "offsets" and v < 0:
                raise ValueError(f"{f.name}: expected a non-negative number")
        if not self.offsets or any(abs(f) > 1 for f in self.offsets):
            raise ValueError("offsets: expected a non-empty list of fractions in [-1, 1]")
        for name in ("tau_mask", "tau_kpt", "tau_score", "keypoint_min_conf"):
            if getattr(self, name) > 1:
                raise ValueError(f"{name}: expected a number in [0, 1]")
        if self.default_oks_sigma <= 0:
            raise ValueError("default_oks_sigma: expected a positive number")


def project(K: np.ndarray, dist: np.ndarray, T_cam_from_obj: np.ndarray, pts_obj: np.ndarray) -> np.ndarray:
    """(N,2) OpenCV pixels of object-frame points (N,3), with lens distortion."""
    import cv2

    T = np.asarray(T_cam_from_obj, np.float64)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(pts_obj, np.float64).reshape(-1, 1, 3), rvec, T[:3, 3],
                              np.asarray(K, np.float64), np.asarray(dist, np.float64))
    return uv.reshape(-1, 2)


def silhouette(model: ObjectModel, T_cam_from_obj: np.ndarray, K: np.ndarray, dist: np.ndarray,
               supersample: int = 4, uv: np.ndarray | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """The model's silhouette at a pose, not clipped to any image: a bool image over its bounding
    box and the (row, col) of that box's top-left pixel in image coordinates. A pixel is in when
    at least half of it is covered (rasterised at `supersample`x by cv2, which also takes the
    sub-pixels an edge touches: about 1/8 px wider all round than the renderer's mask of the whole
    part, which geometry/raster.fill_triangles matches exactly). uv: the vertices' pixels (N,2)
    (`project`), when already known.

    The exact silhouette is not used here: it takes whole parts' S_area from about 0.995 to 1,
    which lifts the instance family's scores above the surface family's (bench-sim's suction
    oracle then picked 193 of 207 times from the instance family instead of 30) and changed
    bench-sim's outcomes; the families' scores need calibrating against each other first."""
    if uv is None:
        uv = project(K, dist, T_cam_from_obj, model.vertices_m)
    f = int(supersample)
    canvas, (h, w), (row0, col0) = _coverage_canvas(model, uv, f)
    # in when 2·count >= f², i.e. count >= ceil(f²/2) of its f x f sub-pixels
    need = (f * f + 1) // 2
    if f == 4:  # the default: a block row's four sub-pixels read as one 32-bit word
        return _half_covered4(canvas.view(np.uint32), h, w, need), (row0, col0)
    return _half_covered(canvas, f, h, w, need), (row0, col0)


def _coverage_canvas(model: ObjectModel, uv: np.ndarray, f: int) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """silhouette's sub-pixel canvas: (h·f, w·f) uint8, 1 where a triangle covers the sub-pixel,
    over the (h, w) pixels of the bounding box whose top-left pixel is (row0, col0)."""
    import cv2

    if not 1 <= f <= 8:
        raise ValueError("supersample: expected 1..8")
    lo = np.floor(uv.min(axis=0)).astype(int) - 1
    hi = np.ceil(uv.max(axis=0)).astype(int) + 1
    w, h = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    canvas = np.zeros((h * f, w * f), np.uint8)
    # sub-pixel centres of pixel j lie at j - 0.5 + (k + 0.5) / f; the fixed-point shift keeps
    # sub-pixel vertices; one call per triangle, since fillPoly's even-odd rule would cancel
    # overlapping front and back faces
    sub = ((uv - lo) + 0.5) * f - 0.5
    tri = np.round(sub[model.faces] * 16).astype(np.int32)
    for t in tri:
        cv2.fillConvexPoly(canvas, t, 1, lineType=cv2.LINE_8, shift=4)
    return canvas, (h, w), (int(lo[1]), int(lo[0]))


@numba.njit(cache=True)
def _area_terms(words, h, w, need, mask, ij, offsets):  # pragma: no cover - compiled
    """scores' pixel figures in one compiled call (a call each cost more than the work): the
    silhouette (_half_covered4 of the f = 4 canvas as words) and the mask (crop), the area and
    hull (raster.hull_points) of each, and how many keypoints ij (K,2) lie near the mask
    (_near_mask)."""
    E = _half_covered4(words, h, w, need)
    hull_e = raster._hull_of_row_ends(*raster._row_ends(E))
    hull_m = raster._hull_of_row_ends(*raster._row_ends(mask))
    return E.sum(), hull_e, mask.sum(), hull_m, _near_mask(mask, ij, offsets).sum()


@numba.njit(cache=True)
def _half_covered(canvas, f, h, w, need):  # pragma: no cover - compiled
    """(h,w) bool: the f x f blocks of the 0/1 canvas (h·f, w·f) holding at least `need` ones
    (a row of blocks summed along the canvas rows first: contiguous, vectorised; 40 % of the cost
    of cv2's INTER_AREA average that this replaced)."""
    out = np.empty((h, w), np.bool_)
    acc = np.empty(f * w, np.int32)
    for r in range(h):
        acc[:] = 0
        for a in range(f):
            row = canvas[f * r + a]
            for x in range(f * w):
                acc[x] += row[x]
        for q in range(w):
            s = 0
            for b in range(f):
                s += acc[f * q + b]
            out[r, q] = s >= need
    return out


@numba.njit(cache=True)
def _half_covered4(words, h, w, need):  # pragma: no cover - compiled
    """_half_covered for f = 4 with the 0/1 canvas (4h, 4w) viewed as 32-bit words (4h, w), one
    word a block's row: the four rows' words added (each byte then counts at most 4) and the
    word's bytes summed by one multiplication (the sum lands in bits 24-31, no carries below)."""
    out = np.empty((h, w), np.bool_)
    for r in range(h):
        for q in range(w):
            v = (np.int64(words[4 * r, q]) + np.int64(words[4 * r + 1, q]) + np.int64(words[4 * r + 2, q])
                 + np.int64(words[4 * r + 3, q]))
            out[r, q] = ((v * 0x01010101) >> 24) & 0xFF >= need
    return out


def _compactness(hull_xy: np.ndarray, n: int) -> float:
    """C(X) of a mask with n pixels and the convex hull hull_xy (raster.hull_points) of them."""
    import cv2

    if n < 3:
        return 0.0
    (_, _), (rw, rh), _ = cv2.minAreaRect(hull_xy)
    # pixel centres: the rectangle through them is one pixel short per side
    return float(n / max((rw + 1.0) * (rh + 1.0), 1.0))


def scores(mask: np.ndarray, keypoints_px: np.ndarray, conf: np.ndarray, visible: np.ndarray,
           model: ObjectModel, class_index: int, T_cam_from_obj: np.ndarray, K: np.ndarray, dist: np.ndarray,
           p: InstanceParams, box: tuple[int, int, int, int] | None = None) -> dict[str, float]:
    """Every term of eqs. 2-4 (see the module docstring). mask (H,W) bool; keypoints_px (K,2)
    OpenCV px; conf (K,) in [0, 1]; visible (K,) bool; box: the mask's tight bounding box
    (r0, r1, c0, c1) (observation.mask_box), found here when not given."""
    mask = np.asarray(mask, bool)
    # everything below works on the mask's bounding box (keypoints shifted to it): the full
    # frame would cost a pass over every pixel per term and instance
    r = int(np.ceil(p.inside_tolerance_px))
    b0, b1, b2, b3 = box if box is not None else mask_box(mask)
    if b1 > b0:
        r0, r1 = max(b0 - r - 1, 0), b1 + r + 1
        c0, c1 = max(b2 - r - 1, 0), b3 + r + 1
        mask = mask[r0:r1, c0:c1]
    else:
        r0 = c0 = 0
    kp = np.asarray(keypoints_px, np.float64).reshape(-1, 2)
    n = len(kp)
    cls = model.classes[class_index]
    # the vertices and the model's keypoints in one projection
    uv = project(K, dist, T_cam_from_obj,
                 np.concatenate([model.vertices_m, np.asarray(cls.keypoints_obj, np.float64).reshape(-1, 3)]))
    nv = len(model.vertices_m)
    # the silhouette (see `silhouette`), both areas and hulls and the keypoints near the mask in
    # one compiled call: a call each cost more than the work
    canvas, (h, w), _ = _coverage_canvas(model, uv[:nv], 4)
    ij = np.round(kp).astype(np.int64) - [c0, r0] if n else np.zeros((0, 2), np.int64)
    # inside the mask dilated by the elliptic structuring element of radius r (cv2.dilate's)
    area_e, hull_e, area_m, hull_m, n_near = _area_terms(canvas.view(np.uint32), h, w, (4 * 4 + 1) // 2,
                                                         np.ascontiguousarray(mask), ij, _ellipse_offsets(r))
    area_e, area_m = float(area_e), float(area_m)
    s_area = min(1.0, area_m / area_e) if area_e > 0 else 0.0
    c_e = _compactness(hull_e, int(area_e))
    s_compact = min(1.0, _compactness(hull_m, int(area_m)) / c_e) if c_e > 0 else 0.0
    if n == 0:
        s_vis = s_inside = s_geo = s_conf = 0.0
    else:
        # K is a handful: plain floats (numpy's per-call cost would dominate; np.mean's arithmetic
        # below 8 keypoints, where its pairwise sum starts)
        s_vis = sum(bool(v) for v in np.asarray(visible, bool).tolist()) / n
        s_inside = float(n_near) / n
        sigmas = cls.kpt_oks_sigmas if cls.kpt_oks_sigmas else [p.default_oks_sigma] * n
        if len(sigmas) != n:
            raise ValueError(f"kpt_oks_sigmas: expected one per keypoint ({n}), got {len(sigmas)}")
        expected = uv[nv:]
        if len(expected) != n:
            raise ValueError(f"keypoints_px: expected one per model keypoint ({len(expected)}), got {n}")
        d2 = ((kp - expected) ** 2).sum(axis=1).tolist()
        scale = 2 * max(area_e, 1.0)
        s_geo = sum(math.exp(-d / (scale * (2 * float(sg)) ** 2)) for d, sg in zip(d2, sigmas)) / n
        s_conf = sum(min(max(c, 0.0), 1.0) for c in np.asarray(conf, np.float64).tolist()) / n
    s_mask = p.w_area * s_area + p.w_compact * s_compact
    s_kpt = p.w_vis * s_vis + p.w_inside * s_inside + p.w_geo * s_geo + p.w_conf * s_conf
    return {"S_area": s_area, "S_compact": s_compact, "S_mask": s_mask, "S_vis": s_vis, "S_inside": s_inside,
            "S_geo": s_geo, "S_conf": s_conf, "S_kpt": s_kpt, "S": p.alpha * s_mask + p.beta * s_kpt,
            "expected_area_px": area_e, "mask_area_px": area_m}


@functools.lru_cache(maxsize=8)
def _ellipse_offsets(r: int) -> np.ndarray:
    """(M,2) (row, col) offsets of cv2's elliptic structuring element of size 2r + 1 from its
    centre: the pixels cv2.dilate takes the maximum over (read-only)."""
    import cv2

    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r > 0 else np.ones((1, 1), np.uint8)
    off = np.argwhere(se > 0).astype(np.int64) - r
    off.flags.writeable = False
    return off


@numba.njit(cache=True)
def _near_mask(mask, ij, offsets):  # pragma: no cover - compiled
    """(K,) bool: whether each pixel ij (K,2) (col, row) lies in the image of mask (h, w) and
    some mask pixel lies at one of the (row, col) offsets from it (cv2.dilate by that element,
    read at ij)."""
    h, w = mask.shape
    out = np.zeros(len(ij), np.bool_)
    for k in range(len(ij)):
        c, r = ij[k, 0], ij[k, 1]
        if not (0 <= c < w and 0 <= r < h):
            continue
        for m in range(len(offsets)):
            rr, cc = r + offsets[m, 0], c + offsets[m, 1]
            if 0 <= rr < h and 0 <= cc < w and mask[rr, cc]:
                out[k] = True
                break
    return out


def decide(s: dict[str, float], p: InstanceParams) -> tuple[str | None, dict]:
    """Algorithm 2's verdict: None (keep) or a reason with the figure and its threshold."""
    if s["S_mask"] < p.tau_mask:
        return "mask_score_below_threshold", {"S_mask": s["S_mask"], "tau_mask": p.tau_mask}
    if s["S_kpt"] < p.tau_kpt:
        return "keypoint_score_below_threshold", {"S_kpt": s["S_kpt"], "tau_kpt": p.tau_kpt}
    if s["S"] < p.tau_score:
        return "score_below_threshold", {"S": s["S"], "tau_score": p.tau_score}
    return None, {}


def top_face_frames(model: ObjectModel, T_cam_from_obj: np.ndarray, offsets: tuple[float, ...] = (0.0,)
                    ) -> list[np.ndarray]:
    """T_cam_from_surface (4,4) candidates on the model's bounding-box face that looks most at the
    camera: z = minus its outward normal, x across the face's shorter side first, then across the
    longer; for each, the origin at the face centre and then shifted along the face by each of
    `offsets` (fractions of the half length across which the jaws do not close: eq. 5's pickup
    point moved along the part, where a neighbour leaves the fingers no room at the centre)."""
    T = np.asarray(T_cam_from_obj, np.float64)
    lo, hi = model.vertices_m.min(axis=0), model.vertices_m.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    to_obj = T[:3, :3] @ centre + T[:3, 3]
    view = to_obj / np.linalg.norm(to_obj)
    best = None
    for axis in range(3):
        for sign in (1.0, -1.0):
            n_cam = sign * T[:3, axis]
            facing = -float(n_cam @ view)
            if best is None or facing > best[0] + 1e-12:
                best = (facing, axis, sign)
    _, axis, sign = best
    n_obj = np.zeros(3)
    n_obj[axis] = sign
    face_obj = centre + n_obj * half[axis]
    z = -sign * T[:3, axis]
    others = sorted((a for a in range(3) if a != axis), key=lambda a: (half[a], a))
    frames = []
    for a in others:
        along = next(b for b in others if b != a)
        x = T[:3, a].copy()
        if x @ np.array([1.0, 0.0, 0.0]) < 0:
            x = -x
        y = transforms.cross(z, x)
        for f in offsets:
            shift = np.zeros(3)
            shift[along] = f * half[along]
            F = np.eye(4)
            F[:3, 0], F[:3, 1], F[:3, 2] = x, y, z
            F[:3, 3] = T[:3, :3] @ (face_obj + shift) + T[:3, 3]
            frames.append(F)
    return frames
