"""Ground truth of a rendered frame: per-instance visible masks, visible fractions, boxes, classes
and keypoints with COCO visibility, as npz arrays (formats.dataset.Frame) and COCO annotations.

Pixel conventions: npz arrays, K and every projection use OpenCV pixel coordinates (centre of the
top-left pixel at (0, 0)). COCO keypoints, boxes and RLE masks use COCO's continuous coordinates
(top-left corner of the image at (0, 0)), so a COCO keypoint is the K-projection + 0.5 px; that
keeps keypoints, boxes and masks consistent with each other for any COCO tool.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.geometry import camera, raster

COCO_FROM_CV_PX = 0.5


def categories(models: list[ObjectModel]) -> tuple[list[dict], dict[tuple[int, int], int]]:
    """COCO categories (one per object class, ids from 1) and the (model, class) -> id map."""
    cats, ids = [], {}
    for mi, m in enumerate(models):
        for ci, c in enumerate(m.classes):
            cid = len(cats) + 1
            ids[(mi, ci)] = cid
            cat = {"id": cid, "name": c.name, "supercategory": m.name,
                   "keypoints": list(c.keypoint_names), "skeleton": [list(e) for e in c.skeleton]}
            if c.kpt_oks_sigmas is not None:
                cat["kpt_oks_sigmas"] = list(c.kpt_oks_sigmas)
            cats.append(cat)
    return cats, ids


def silhouette_crop(model: ObjectModel, T_cam_from_obj: np.ndarray, K: np.ndarray, width_px: int,
                    height_px: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Unoccluded silhouette of `model` inside the image, as a bool crop (h, w) and the (row, col) of
    its top-left pixel; an empty crop when the part is out of view or behind the camera.

    A pixel is in when its sample point, the OpenCV pixel centre (see gl_camera), lies in one of
    the projected triangles: what the renderer samples, so the rendered mask of an unoccluded part
    has the very same pixels, up to centres within round-off of an edge (geometry/raster.py)."""
    v_cam = model.vertices_m @ T_cam_from_obj[:3, :3].T + T_cam_from_obj[:3, 3]
    empty = np.zeros((0, 0), bool), (0, 0)
    if np.any(v_cam[:, 2] <= 1e-4):
        return empty
    uv = camera.project(K, v_cam)
    lo = np.floor(np.maximum(uv.min(0), -0.5) + 0.5).astype(int)
    hi = np.ceil(np.minimum(uv.max(0), [width_px - 0.5, height_px - 0.5]) + 0.5).astype(int)
    if np.any(hi <= lo):
        return empty
    # either winding: user meshes vary
    return raster.fill_triangles((uv - lo)[model.faces], hi[1] - lo[1], hi[0] - lo[0]), (int(lo[1]), int(lo[0]))


def silhouette(model: ObjectModel, T_cam_from_obj: np.ndarray, K: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Unoccluded silhouette (H,W) bool of `model` (see silhouette_crop)."""
    mask = np.zeros((height_px, width_px), bool)
    crop, (r0, c0) = silhouette_crop(model, T_cam_from_obj, K, width_px, height_px)
    mask[r0:r0 + crop.shape[0], c0:c0 + crop.shape[1]] = crop
    return mask


@dataclasses.dataclass
class Instance:
    model_index: int
    T_cam_from_obj: np.ndarray


def keypoint_visibility(uv_cv: np.ndarray, z_m: np.ndarray, depth_clean_m: np.ndarray, tol_m: float) -> np.ndarray:
    """COCO visibility (K,) of keypoints at OpenCV pixels uv_cv (K,2) with depths z_m (K,):
    0 outside the image or behind the camera, 1 occluded (rendered surface nearer than z - tol),
    2 visible."""
    h, w = depth_clean_m.shape
    col = np.round(uv_cv[:, 0]).astype(np.int64)
    row = np.round(uv_cv[:, 1]).astype(np.int64)
    inside = (z_m > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    vis = np.zeros(len(uv_cv), np.int32)
    d = np.zeros(len(uv_cv), np.float64)
    d[inside] = depth_clean_m[row[inside], col[inside]]
    occluded = inside & (d > 0) & (d < z_m - tol_m)
    vis[inside] = 2
    vis[occluded] = 1
    return vis


def annotate(models: list[ObjectModel], cat_ids: dict[tuple[int, int], int], instances: list[Instance],
             inst_mask: np.ndarray, depth_clean_m: np.ndarray, K: np.ndarray, image_id: int,
             min_visib_fract: float, low_visibility: str, kpt_occlusion_tol_m: float) -> tuple[dict, list[dict]]:
    """Per-instance arrays for the npz and the COCO annotations of one frame.

    inst_mask: (H,W) uint16 with i + 1 on the visible pixels of instance i."""
    from pycocotools import mask as mask_utils

    h, w = inst_mask.shape
    n = len(instances)
    arrays = {
        "T_cam_from_obj": np.zeros((n, 4, 4)), "object_names": np.array([models[i.model_index].name for i in instances], dtype="U64"),
        "class_names": np.zeros(n, dtype="U64"), "category_ids": np.zeros(n, np.int32),
        "visib_fract": np.zeros(n, np.float32), "px_count_visib": np.zeros(n, np.int32),
        "px_count_all": np.zeros(n, np.int32), "ann_ids": np.full(n, -1, np.int64),
    }
    anns = []
    from scipy import ndimage

    boxes = ndimage.find_objects(inst_mask, max_label=n)  # bounding slices of each row's visible pixels
    for row, inst in enumerate(instances):
        model = models[inst.model_index]
        T = inst.T_cam_from_obj
        arrays["T_cam_from_obj"][row] = T
        cam_in_obj = -T[:3, :3].T @ T[:3, 3]
        ci = model.class_for_view(cam_in_obj / np.linalg.norm(cam_in_obj))
        cls = model.classes[ci]
        arrays["class_names"][row] = cls.name
        arrays["category_ids"][row] = cat_ids[(inst.model_index, ci)]
        # counts on the union of the silhouette's and the visible pixels' boxes, not the whole frame
        sil, (sr, sc) = silhouette_crop(model, T, K, w, h)
        box = boxes[row]
        r0, c0, r1, c1 = sr, sc, sr + sil.shape[0], sc + sil.shape[1]
        if box is not None:
            if sil.size == 0:
                r0, c0, r1, c1 = box[0].start, box[1].start, box[0].stop, box[1].stop
            else:
                r0, c0 = min(r0, box[0].start), min(c0, box[1].start)
                r1, c1 = max(r1, box[0].stop), max(c1, box[1].stop)
        visible = inst_mask[r0:r1, c0:c1] == row + 1
        full = visible.copy()
        full[sr - r0:sr - r0 + sil.shape[0], sc - c0:sc - c0 + sil.shape[1]] |= sil
        n_vis, n_all = int(visible.sum()), int(full.sum())
        vf = n_vis / n_all if n_all else 0.0
        arrays["px_count_visib"][row], arrays["px_count_all"][row], arrays["visib_fract"][row] = n_vis, n_all, vf
        if n_vis == 0:
            continue  # nothing to annotate in COCO; the instance stays in the npz with visib_fract 0
        ann_id = image_id * 1000 + row + 1
        arrays["ann_ids"][row] = ann_id
        frame_mask = np.zeros((h, w), np.uint8, order="F")
        frame_mask[r0:r1, c0:c1] = visible
        rle = mask_utils.encode(frame_mask)
        bbox = [float(x) for x in mask_utils.toBbox(rle)]
        area = float(mask_utils.area(rle))
        rle["counts"] = rle["counts"].decode("ascii")
        uv, z = camera.project_T(K, T, cls.keypoints_obj)
        vis = keypoint_visibility(uv, z, depth_clean_m, kpt_occlusion_tol_m)
        kps = []
        for (u, v), flag in zip(uv, vis):
            kps += [float(u + COCO_FROM_CV_PX), float(v + COCO_FROM_CV_PX), int(flag)] if flag else [0.0, 0.0, 0]
        low = vf < min_visib_fract
        anns.append({
            "id": ann_id, "image_id": image_id, "category_id": int(arrays["category_ids"][row]),
            "segmentation": rle, "area": area, "bbox": bbox,
            "iscrowd": 1 if (low and low_visibility == "crowd") else 0,
            "keypoints": kps, "num_keypoints": int((vis > 0).sum()),
            "object_name": model.name, "npz_row": row, "inst_mask_value": row + 1,
            "visib_fract": round(vf, 6), "px_count_visib": n_vis, "px_count_all": n_all,
            "low_visibility": bool(low), "T_cam_from_obj": T.tolist(),
        })
    return arrays, anns
