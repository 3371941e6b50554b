"""Preview overlays for a person to look at: instance masks, boxes, keypoints by visibility
(green visible, orange occluded), skeleton, and pose axes (x red, y green, z blue, 3 cm)."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from binpick_cli.geometry import camera


def overlay(rgb: np.ndarray, inst_mask: np.ndarray, K: np.ndarray, annotations: list[dict],
            T_cam_from_obj: np.ndarray, categories: dict[int, dict], axis_len_m: float = 0.03) -> np.ndarray:
    """Annotated copy (H,W,3) uint8 RGB of `rgb`."""
    out = rgb.astype(np.float32)
    n = int(inst_mask.max())
    for i in range(1, n + 1):
        color = np.array(colorsys.hsv_to_rgb((i * 0.618) % 1.0, 0.85, 1.0)) * 255
        m = inst_mask == i
        out[m] = out[m] * 0.55 + color * 0.45
    img = np.clip(out, 0, 255).astype(np.uint8)
    for a in annotations:
        x, y, w, h = a["bbox"]
        color = (255, 255, 255) if not a.get("iscrowd") else (128, 128, 128)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w - 1), int(y + h - 1)), color, 1)
        kp = np.asarray(a["keypoints"], dtype=np.float64).reshape(-1, 3)
        cat = categories[a["category_id"]]
        for i, j in cat.get("skeleton", []):
            if kp[i - 1, 2] > 0 and kp[j - 1, 2] > 0:
                p1 = tuple(int(round(c - 0.5)) for c in kp[i - 1, :2])
                p2 = tuple(int(round(c - 0.5)) for c in kp[j - 1, :2])
                cv2.line(img, p1, p2, (200, 200, 255), 1, cv2.LINE_AA)
        for u, v, flag in kp:
            if flag > 0:
                cv2.circle(img, (int(round(u - 0.5)), int(round(v - 0.5))), 3,
                           (0, 230, 0) if flag == 2 else (255, 150, 0), -1, cv2.LINE_AA)
        T = T_cam_from_obj[a["npz_row"]]
        pts = np.array([[0, 0, 0], [axis_len_m, 0, 0], [0, axis_len_m, 0], [0, 0, axis_len_m]])
        uv, z = camera.project_T(K, T, pts)
        if np.all(z > 0):
            o = tuple(int(round(c)) for c in uv[0])
            for k, col in zip(range(1, 4), [(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
                cv2.line(img, o, tuple(int(round(c)) for c in uv[k]), col, 2, cv2.LINE_AA)
        cv2.putText(img, cat["name"], (int(x), max(int(y) - 3, 8)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, color, 1, cv2.LINE_AA)
    return img
