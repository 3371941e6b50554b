"""Training samples: letterbox + online augmentation + collation into the loss's target layout.

Pure numpy / cv2 on in-memory arrays (reading files is the train stage's job). Coordinates are
COCO continuous px (image corner at (0, 0)); every geometric augmentation is one affine map
applied alike to the image, the masks, the boxes and the keypoints, so they stay consistent.
Randomness comes only from the `np.random.Generator` passed in, which the train stage seeds per
(seed, epoch, sample): a resumed run sees exactly the augmentations of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from binpick_cli.models.preprocess import PAD_VALUE, letterbox_params

MASK_STRIDE = 4  # prototype resolution: masks are supervised at 1/4 of the input


@dataclasses.dataclass
class Sample:
    """One image and its instances. image (H,W,3) uint8 RGB; cls (N,) int64 class index;
    boxes_xyxy (N,4) float64 px; kpts (N,K,3) float64 (x px, y px, v in {0,1,2}); masks (N,H,W)
    uint8 {0,1} at image resolution (or at MASK_STRIDE-times-smaller resolution once augmented)."""

    image: np.ndarray
    cls: np.ndarray
    boxes_xyxy: np.ndarray
    kpts: np.ndarray
    masks: np.ndarray


@dataclasses.dataclass(frozen=True)
class AugmentParams:
    """Ranges are (low, high) sampled uniformly; probabilities in [0, 1]; 0 disables."""

    brightness: float = 0.15          # additive, fraction of full scale
    contrast: float = 0.25            # gain in [1 - c, 1 + c] about the mean
    exposure_gamma: tuple[float, float] = (0.7, 1.4)
    hsv_h: float = 0.015              # hue shift, fraction of the hue circle
    hsv_s: float = 0.5                # saturation gain in [1 - s, 1 + s]
    hsv_v: float = 0.3                # value gain in [1 - v, 1 + v]
    noise_std: float = 0.02           # max std of additive Gaussian noise, fraction of full scale
    scale: float = 0.3                # zoom in [1 - scale, 1 + scale]
    translate: float = 0.1            # shift up to this fraction of the input size
    fliplr: float = 0.5               # used only where the categories define a flip index
    mosaic: float = 0.0               # probability of a 2x2 mosaic of four samples
    min_box_px: float = 3.0           # instances smaller than this after the warp are dropped
    min_visible_fraction: float = 0.25  # of the box area left inside the image after the warp


NO_AUGMENT = AugmentParams(brightness=0, contrast=0, exposure_gamma=(1.0, 1.0), hsv_h=0, hsv_s=0, hsv_v=0,
                           noise_std=0, scale=0, translate=0, fliplr=0, mosaic=0)


def _affine_letterbox(hw: tuple[int, int], size: int) -> np.ndarray:
    lb = letterbox_params(hw, size)
    return np.array([[lb.scale, 0, lb.pad_x], [0, lb.scale, lb.pad_y]], dtype=np.float64)


def _warp_points(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return xy @ M[:, :2].T + M[:, 2]


def _cv_affine(M: np.ndarray) -> np.ndarray:
    """COCO continuous coordinates -> the OpenCV pixel-centre convention warpAffine uses."""
    A = M.copy()
    A[:, 2] = M[:, 2] + M[:, :2] @ np.array([0.5, 0.5]) - 0.5
    return A


def _warp_mask(mask: np.ndarray, A: np.ndarray, size: int, stride: int, out: np.ndarray) -> None:
    """Write into out (size/stride, size/stride) the {0,1} mask (H,W) warped by the OpenCV-convention
    affine A to (size, size), area-averaged by stride and thresholded at 0.5.

    Only the mask's bounding box is warped, into the stride-aligned window it lands in: outside
    both the result is 0 anyway, and with whole stride blocks INTER_AREA averages the same pixels
    as on the full canvas. Parts are small against the frame, so this is most of the pixels saved."""
    if mask.dtype != np.uint8:  # boundingRect takes 8-bit images only
        mask = mask.astype(np.uint8)
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or h == 0:
        return
    if size % stride:  # the blocks would not align: the full canvas
        m = cv2.warpAffine(mask.astype(np.float32), A, (size, size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[:] = cv2.resize(m, out.shape[::-1], interpolation=cv2.INTER_AREA) > 0.5
        return
    # one pixel of zeros around the box: bilinear reads that far
    x0, y0 = max(x - 1, 0), max(y - 1, 0)
    x1, y1 = min(x + w + 1, mask.shape[1]), min(y + h + 1, mask.shape[0])
    corners = np.array([[x0 - 1, y0 - 1], [x1, y0 - 1], [x1, y1], [x0 - 1, y1]], np.float64)
    dst = corners @ A[:, :2].T + A[:, 2]
    lo = np.clip(np.floor(dst.min(0) / stride) * stride - stride, 0, size).astype(int)
    hi = np.clip(np.ceil(dst.max(0) / stride) * stride + stride, 0, size).astype(int)
    if (hi <= lo).any():
        return  # warped out of view
    B = A.copy()
    # crop origin in the source, window origin in the output: the same map in local coordinates
    B[:, 2] = A[:, 2] + A[:, :2] @ np.array([x0, y0], np.float64) - lo
    m = cv2.warpAffine(mask[y0:y1, x0:x1].astype(np.float32), B, (int(hi[0] - lo[0]), int(hi[1] - lo[1])),
                       flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if stride > 1:
        m = cv2.resize(m, (m.shape[1] // stride, m.shape[0] // stride), interpolation=cv2.INTER_AREA)
    out[lo[1] // stride:hi[1] // stride, lo[0] // stride:hi[0] // stride] = m > 0.5


def warp(sample: Sample, M: np.ndarray, size: int, flip_index: np.ndarray | None,
         params: AugmentParams, mask_stride: int = MASK_STRIDE) -> Sample:
    """Apply the affine map M (2x3, input px -> output px; with flip_index (C,K) not None also
    mirror x -> size - x and permute each instance's keypoints by its class's row) and keep the
    instances that stay visible. Masks come out at size / mask_stride."""
    if flip_index is not None:
        M = np.array([[-1, 0, size], [0, 1, 0]], dtype=np.float64) @ np.vstack([M, [0, 0, 1]])
    img = cv2.warpAffine(sample.image, _cv_affine(M), (size, size), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=(PAD_VALUE,) * 3)
    ms = size // mask_stride
    n = len(sample.cls)
    masks = np.zeros((n, ms, ms), dtype=np.uint8)
    A = _cv_affine(M)
    for i in range(n):
        # warped at input resolution, then area-averaged down: a direct warp to the coarse grid
        # would point-sample (alias) the mask; the 0.5 threshold keeps the area right
        _warp_mask(sample.masks[i], A, size, mask_stride, masks[i])
    corners = sample.boxes_xyxy[:, [0, 1, 2, 1, 2, 3, 0, 3]].reshape(n, 4, 2)
    wc = _warp_points(M, corners.reshape(-1, 2)).reshape(n, 4, 2)
    boxes = np.concatenate([wc.min(1), wc.max(1)], axis=1) if n else np.zeros((0, 4))
    area_full = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    boxes = np.clip(boxes, 0, size)
    wh = boxes[:, 2:] - boxes[:, :2]
    keep = (wh.min(1) >= params.min_box_px) & (np.prod(wh, 1) >= params.min_visible_fraction * np.maximum(area_full, 1e-9))
    kpts = sample.kpts.copy()
    if kpts.shape[1]:
        kpts[..., :2] = _warp_points(M, kpts[..., :2].reshape(-1, 2)).reshape(kpts.shape[:-1] + (2,))
        outside = (kpts[..., 0] < 0) | (kpts[..., 0] > size) | (kpts[..., 1] < 0) | (kpts[..., 1] > size)
        kpts[outside | (kpts[..., 2] <= 0)] = 0.0
        if flip_index is not None:
            kpts = np.take_along_axis(kpts, flip_index[sample.cls][:, :, None], axis=1)
    return Sample(image=img, cls=sample.cls[keep], boxes_xyxy=boxes[keep], kpts=kpts[keep], masks=masks[keep])


def photometric(img: np.ndarray, rng: np.random.Generator, p: AugmentParams) -> np.ndarray:
    """Brightness, contrast, exposure (gamma), HSV gains and Gaussian noise on (H,W,3) uint8 RGB."""
    x = img.astype(np.float32) / 255.0
    if p.hsv_h or p.hsv_s or p.hsv_v:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float: H in [0, 360)
        hsv[..., 0] = (hsv[..., 0] + 360.0 * rng.uniform(-p.hsv_h, p.hsv_h)) % 360.0
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - p.hsv_s, 1 + p.hsv_s), 0, 1)
        hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(1 - p.hsv_v, 1 + p.hsv_v), 0, 1)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if p.contrast:
        x = (x - x.mean()) * rng.uniform(1 - p.contrast, 1 + p.contrast) + x.mean()
    if p.brightness:
        x = x + rng.uniform(-p.brightness, p.brightness)
    g0, g1 = p.exposure_gamma
    if (g0, g1) != (1.0, 1.0):
        x = np.clip(x, 0, 1) ** rng.uniform(g0, g1)
    if p.noise_std:
        # cv2's generator seeded from rng: 4x faster than numpy's normal on a 320x320x3 image
        noise = np.empty(x.shape, np.float32)
        sigma = rng.uniform(0, p.noise_std)
        cv2.setRNGSeed(int(rng.integers(1 << 31)))
        # one channel: on a 3-channel Mat a scalar sigma would be (sigma, 0, 0), noise in R only
        cv2.randn(noise.reshape(x.shape[0], -1), 0.0, sigma)
        x = x + noise
    return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)


def random_affine(hw: tuple[int, int], size: int, rng: np.random.Generator, p: AugmentParams,
                  view_size: int = 0) -> np.ndarray:
    """Letterbox to `size`, then zoom about the centre and shift: (2,3) image px -> input px.

    With view_size > size: letterbox to view_size (the scale the model will see at inference),
    zoom about that canvas's centre, then cut a random size x size window whose position is uniform
    over the image content widened by `translate` x size on each side (centred, within that margin,
    on an axis where the content is narrower than the window)."""
    if view_size > size:
        M = np.vstack([_affine_letterbox(hw, view_size), [0, 0, 1]])
        s = rng.uniform(1 - p.scale, 1 + p.scale) if p.scale else 1.0
        c = view_size / 2.0
        M = np.array([[s, 0, c - s * c], [0, s, c - s * c], [0, 0, 1]]) @ M
        margin = p.translate * size
        lo = M[:2, 2] - margin                                       # content's top-left, x and y
        hi = M[:2, 2] + np.diag(M)[:2] * (hw[1], hw[0]) + margin - size  # its bottom-right - window
        o = rng.uniform(np.minimum(lo, hi), np.maximum(lo, hi))
        M[:2, 2] -= o
        return M[:2]
    M = np.vstack([_affine_letterbox(hw, size), [0, 0, 1]])
    s = rng.uniform(1 - p.scale, 1 + p.scale) if p.scale else 1.0
    t = rng.uniform(-p.translate, p.translate, 2) * size if p.translate else np.zeros(2)
    c = size / 2.0
    Z = np.array([[s, 0, c - s * c + t[0]], [0, s, c - s * c + t[1]], [0, 0, 1]])
    return (Z @ M)[:2]


def mosaic4(samples: list[Sample], size: int) -> Sample:
    """Four samples letterboxed into the quadrants of one size x size canvas (masks at full
    resolution, as an un-augmented Sample)."""
    half = size // 2
    img = np.full((size, size, 3), PAD_VALUE, dtype=np.uint8)
    parts = []
    for q, s in enumerate(samples):
        ox, oy = (q % 2) * half, (q // 2) * half
        M = _affine_letterbox(s.image.shape[:2], half)
        M[:, 2] += (ox, oy)
        sub = warp(s, M, size, None, dataclasses.replace(NO_AUGMENT, min_box_px=0, min_visible_fraction=0), mask_stride=1)
        img = np.where(cv2.warpAffine(np.ones(s.image.shape[:2], np.uint8), _cv_affine(M), (size, size))[..., None] > 0,
                       sub.image, img)
        parts.append(sub)
    return Sample(image=img, cls=np.concatenate([p.cls for p in parts]),
                  boxes_xyxy=np.concatenate([p.boxes_xyxy for p in parts]),
                  kpts=np.concatenate([p.kpts for p in parts]),
                  masks=np.concatenate([p.masks for p in parts]))


def prepare(sample: Sample, size: int, rng: np.random.Generator | None, params: AugmentParams,
            flip_index: np.ndarray | None, view_size: int = 0) -> Sample:
    """Letterboxed (and, with an rng, augmented) network-input sample; masks at size/MASK_STRIDE.
    flip_index (C,K): per class, the keypoint that keypoint k becomes in a horizontally flipped
    image; None disables flips. view_size > size (augmented samples only): a size x size window
    of the image letterboxed to view_size (see random_affine)."""
    if rng is None:
        return warp(sample, _affine_letterbox(sample.image.shape[:2], size), size, None, params)
    M = random_affine(sample.image.shape[:2], size, rng, params, view_size)
    flip = flip_index if (flip_index is not None and params.fliplr and rng.random() < params.fliplr) else None
    out = warp(sample, M, size, flip, params)
    out.image = photometric(out.image, rng, params)
    return out


def collate(samples: list[Sample]):
    """-> (images (B,3,S,S) float32 in [0, 1], targets dict as MultiTaskLoss expects)."""
    import torch

    imgs = torch.from_numpy(np.stack([s.image.transpose(2, 0, 1) for s in samples])).float().div_(255.0)
    bidx = np.concatenate([np.full(len(s.cls), i) for i, s in enumerate(samples)]).astype(np.int64)
    targets = {
        "batch_idx": torch.from_numpy(bidx),
        "cls": torch.from_numpy(np.concatenate([s.cls for s in samples]).astype(np.int64)),
        "boxes": torch.from_numpy(np.concatenate([s.boxes_xyxy for s in samples]).astype(np.float32)),
        "kpts": torch.from_numpy(np.concatenate([s.kpts for s in samples]).astype(np.float32)),
        "masks": torch.from_numpy(np.concatenate([s.masks for s in samples]).astype(np.float32)),
    }
    return imgs, targets
