"""Letterbox an image to the network's square input and map coordinates back.

Coordinates are COCO continuous pixels (image corner at (0, 0)); the mapping is
x_net = x_img * scale + pad_x, y_net = y_img * scale + pad_y."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

PAD_VALUE = 114


@dataclasses.dataclass(frozen=True)
class Letterbox:
    scale: float
    pad_x: int
    pad_y: int
    size: int  # square network input side, px
    orig_hw: tuple[int, int]

    def to_net(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) image px -> network-input px."""
        return xy * self.scale + np.array([self.pad_x, self.pad_y], dtype=np.float64)

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) network-input px -> image px."""
        return (xy - np.array([self.pad_x, self.pad_y], dtype=np.float64)) / self.scale

    @property
    def inner_hw(self) -> tuple[int, int]:
        """Size of the resized image inside the padded square."""
        h, w = self.orig_hw
        return int(round(h * self.scale)), int(round(w * self.scale))


def letterbox_params(orig_hw: tuple[int, int], size: int) -> Letterbox:
    h, w = orig_hw
    scale = min(size / h, size / w)
    nh, nw = int(round(h * scale)), int(round(w * scale))
    return Letterbox(scale=scale, pad_x=(size - nw) // 2, pad_y=(size - nh) // 2, size=size, orig_hw=(h, w))


def letterbox(img: np.ndarray, size: int, interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, Letterbox]:
    """(H,W,C) uint8 -> (size,size,C) uint8 padded with PAD_VALUE, and the mapping."""
    lb = letterbox_params(img.shape[:2], size)
    nh, nw = lb.inner_hw
    out = np.full((size, size) + img.shape[2:], PAD_VALUE, dtype=img.dtype)
    resized = img if (nh, nw) == img.shape[:2] else cv2.resize(img, (nw, nh), interpolation=interpolation)
    out[lb.pad_y:lb.pad_y + nh, lb.pad_x:lb.pad_x + nw] = resized.reshape((nh, nw) + img.shape[2:])
    return out, lb


def to_tensor_layout(img: np.ndarray) -> np.ndarray:
    """(H,W,C) uint8 -> (C,H,W) float32 in [0, 1]: the normalisation every checkpoint records."""
    return np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0
