"""Sensor models applied to clean renders: RGB exposure, noise and blur; structured-light style depth
noise (distance-dependent Gaussian, quantisation, dropouts at depth edges and grazing angles,
random holes). Every function takes its own numpy Generator, so results depend only on the seed."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class DepthNoise:
    base_std_m: float = 0.001  # sigma(z) = base_std_m + quad_std_per_m * z^2
    quad_std_per_m: float = 0.0025
    quantization_m: float = 0.001
    edge_threshold_m: float = 0.01
    edge_dropout_prob: float = 0.5
    grazing_deg: float = 78.0
    missing_prob: float = 0.005
    min_m: float = 0.1
    max_m: float = 3.0


def noisy_depth(depth_clean_m: np.ndarray, K: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Sensor-like depth (H,W) float32 metres from clean z-depth; 0 = no measurement."""
    z = depth_clean_m.astype(np.float32)
    valid = z > 0
    sigma = noise.base_std_m + noise.quad_std_per_m * z * z
    # OpenCV's generators, seeded from ours, are 3x faster than numpy's on full frames
    cv2.setRNGSeed(int(rng.integers(1 << 31)))
    gauss = np.empty(z.shape, np.float32)
    cv2.randn(gauss, 0.0, 1.0)
    uniform = [np.empty(z.shape, np.float32), np.empty(z.shape, np.float32)]
    for u in uniform:
        cv2.randu(u, 0.0, 1.0)
    out = z + gauss * sigma
    if noise.quantization_m > 0:
        out = np.round(out / noise.quantization_m) * noise.quantization_m
    # depth edges: a 3x3 neighbourhood spanning more than the threshold
    zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(valid, z, np.float32(1e3)), np.ones((3, 3), np.uint8))
    edge = (zmax - zmin) > noise.edge_threshold_m
    drop = edge & (uniform[0] < noise.edge_dropout_prob)
    # grazing angles: with P = z [a, b, 1] (a = (u - cx)/fx, b = (v - cy)/fy), the surface normal is
    # parallel to n = (-fx z_u, -fy z_v, a fx z_u + b fy z_v + z) and n . [a, b, 1] = z exactly, so
    # cos(angle to the viewing ray) = z / (|n| |[a, b, 1]|), from two depth derivatives only.
    if noise.grazing_deg < 90:
        h, w = z.shape
        a = ((np.arange(w, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0]))[None, :]
        b = ((np.arange(h, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1]))[:, None]
        zu = np.zeros_like(z)
        zv = np.zeros_like(z)
        zu[:, 1:-1] = (z[:, 2:] - z[:, :-2]) * 0.5
        zv[1:-1] = (z[2:] - z[:-2]) * 0.5
        nx, ny = -np.float32(K[0, 0]) * zu, -np.float32(K[1, 1]) * zv
        nz = -a * nx - b * ny + z
        cos2 = z * z / ((nx * nx + ny * ny + nz * nz) * (a * a + b * b + 1) + np.float32(1e-20))
        grazing = valid & ~edge & (cos2 < np.float32(np.cos(np.deg2rad(noise.grazing_deg)) ** 2))
        drop |= grazing
    drop |= uniform[1] < noise.missing_prob
    out[drop | ~valid | (out < noise.min_m) | (out > noise.max_m)] = 0.0
    return out.astype(np.float32)


def apply_rgb_effects(rgb: np.ndarray, exposure_gain: float, noise_std: float, blur_sigma_px: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Exposure (gain), Gaussian blur (sigma in pixels, 0 = none) and additive Gaussian noise
    (std in units of full scale) on an (H,W,3) uint8 image."""
    img = rgb.astype(np.float32)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    noise = np.empty_like(img)
    # OpenCV's generator, seeded from ours, is 3x faster than numpy's for a full image
    cv2.setRNGSeed(int(rng.integers(1 << 31)))
    cv2.randn(noise, 0.5, max(noise_std, 0.0) * 255.0)  # + 0.5: round to nearest on the cast
    img = cv2.scaleAdd(img, exposure_gain, noise)
    return np.clip(img, 0, 255).astype(np.uint8)
