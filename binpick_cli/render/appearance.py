"""Appearance randomisation: the "photoreal" style (plain materials, plausible overhead lighting)
and the "DR" style (random colours, procedural textures, random light colour and direction).

A style is sampled into a plain dict of numbers (AppearanceSample) before anything is rendered,
so the same seed always gives the same look."""

from __future__ import annotations

import colorsys
from pathlib import Path

import cv2
import numpy as np

# Industrial bin colours (RGB): grey, blue, green, black, orange-red KLT bins.
BIN_COLORS = [(0.45, 0.47, 0.5), (0.2, 0.32, 0.6), (0.2, 0.45, 0.3), (0.12, 0.12, 0.13), (0.75, 0.3, 0.15)]
FLOOR_COLORS = [(0.55, 0.55, 0.55), (0.4, 0.42, 0.45), (0.6, 0.58, 0.52)]


def random_color(rng: np.random.Generator) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb(float(rng.random()), float(rng.uniform(0.2, 1.0)), float(rng.uniform(0.25, 1.0)))


def procedural_texture(path: Path, rng: np.random.Generator, size_px: int = 128) -> None:
    """Write a random checker / stripes / blobs / noise texture (PNG) to `path`."""
    kind = int(rng.integers(4))
    c1 = np.array(random_color(rng)) * 255
    c2 = np.array(random_color(rng)) * 255
    yy, xx = np.mgrid[0:size_px, 0:size_px]
    if kind == 0:
        cell = int(rng.integers(8, 40))
        sel = ((xx // cell + yy // cell) % 2).astype(bool)
    elif kind == 1:
        period = float(rng.uniform(6, 30))
        angle = float(rng.uniform(0, np.pi))
        sel = np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * 2 * np.pi / period) > 0
    elif kind == 2:
        small = rng.random((8, 8)).astype(np.float32)
        sel = cv2.resize(small, (size_px, size_px), interpolation=cv2.INTER_CUBIC) > 0.5
    else:
        sel = rng.random((size_px, size_px)) > 0.5
    img = np.where(sel[..., None], c1, c2).astype(np.uint8)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def sample_light(style: str, rng: np.random.Generator) -> dict:
    """TinyRenderer light arguments for getCameraImage."""
    if style == "photoreal":
        elev = np.deg2rad(rng.uniform(55, 90))
        warm = rng.uniform(-0.08, 0.08)
        color = [1.0, 1.0 - abs(warm) * 0.5, 1.0 - max(warm, 0)]
        ambient, diffuse, specular = rng.uniform(0.45, 0.65), rng.uniform(0.35, 0.55), rng.uniform(0.05, 0.25)
    else:
        elev = np.deg2rad(rng.uniform(15, 90))
        color = list(np.array(random_color(rng)) * 0.5 + 0.5)
        ambient, diffuse, specular = rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.0, 0.6)
    azim = rng.uniform(0, 2 * np.pi)
    direction = [float(np.cos(elev) * np.cos(azim)), float(np.cos(elev) * np.sin(azim)), float(np.sin(elev))]
    return {"lightDirection": direction, "lightColor": [float(c) for c in color], "lightDistance": 2.0,
            "shadow": 1, "lightAmbientCoeff": float(ambient), "lightDiffuseCoeff": float(diffuse),
            "lightSpecularCoeff": float(specular)}
