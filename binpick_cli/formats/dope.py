"""DOPE datasets (NVlabs Deep_Object_Pose) in and out.

Layout: a folder of per-image `NAME.json` + image `NAME.png` / `NAME.jpg` (same stem; e.g.
`000000.json`, NViSII's `00000.json`, FAT's `000000.left.json`). Files starting with `_` (NDDS's
`_camera_settings.json`, `_object_settings.json`) and binpick's `meta.json` / `dropped.json` are
not image files. JSON: `camera_data` (may be `{}`) and `objects`, each with `class`, `location`,
`quaternion_xyzw`, `projected_cuboid` (9 image points [x, y]: DOPE's 8 cuboid corners, then the
centroid) and optionally `visibility`, `bounding_box_minx_maxx_miny_maxy`, `px_count_visib`,
`px_count_all`, `segmentation_id`, `name`.

Variants and units (`location` is the object frame's origin in the camera frame):

- NViSII exporter (any object has `local_to_world_matrix` or `provenance: nvisii`, or
  `camera_data` has `camera_view_matrix`): **metres**, OpenCV camera frame. Its `quaternion_xyzw`
  is computed from the scaled local-to-world matrix and is wrong for scaled meshes (NVlabs' own
  `output_example/00000.json`: |q| = 0.50, 46-92 degrees off, for all 14 Ketchup instances), so when
  `camera_data.camera_view_matrix` and the object's `local_to_world_matrix` are both present
  (both stored transposed, glm column-major) the rotation is taken from
  `view^T @ local_to_world^T` with the mesh scale removed; the location is kept as written.
- BlenderProc exporter (`camera_data.intrinsics` without any NViSII marker above, no binpick
  provenance, and every object at negative z, i.e. in front of a camera looking down -z):
  centimetres, in Blender's camera frame (x right, y up, z towards the viewer); converted here to
  the OpenCV frame (y, z negated). It writes `cx`, `cy` from K's
  transposed cells, so a K with cx = cy = 0 is dropped. Not checked against a real BlenderProc
  file.
- binpick's own output (objects with `provenance: binpick`): centimetres, OpenCV frame.
- Classic NDDS / FAT / `sample_data` files (anything else): **centimetres**, OpenCV frame; FAT's
  8-point `projected_cuboid` takes its `projected_cuboid_centroid` as the ninth point. Intrinsics
  come from `camera_data.intrinsics`, else from an NDDS `_camera_settings.json` in the folder that
  holds exactly one camera.

Everything is converted to metres inside (annotation extension `T_cam_from_obj`, 4x4 row-major).

Object frame: DOPE's cuboid axes are x right, y up (top), z front, with the corners in the order
FrontTopRight, FrontTopLeft, FrontBottomLeft, FrontBottomRight, RearTopRight, RearTopLeft,
RearBottomLeft, RearBottomRight, then Center. binpick's cuboid models (`soap`, `calcium_tablet`,
`tissue`) define their 9 keypoints with exactly these axes and names, so for them T_cam_from_obj
needs no axis change. A DOPE file's pose is that of whatever frame its generator used (NViSII: the
mesh's own frame, whose axes need not be the cuboid's - in NVlabs' example the Ketchup cuboid's
x, y, z are the mesh's -y, z, x); the projected cuboid, not the pose, is what DOPE trains on.

Pixels: DOPE's projected points are taken as OpenCV pixel coordinates (centre of the top-left
pixel = (0, 0)); COCO keypoints are those + 0.5 (binpick stores COCO continuous coordinates, see
FORMATS.md "Pixel conventions"), and the writer subtracts 0.5. A point is visible (v = 2) when its
COCO coordinates lie in [0, W) x [0, H); points outside get v = 0 and x = y = 0, as COCO. The 9
original points are always kept under the annotation extension `dope_projected_cuboid` (DOPE
pixels), so nothing is lost. Keypoint order follows the category's keypoint names, which must be
DOPE cuboid names (a subset is allowed). Without a categories file there is one category per
`class`, in order of first appearance, with the 9 names and the 12 cuboid edges as skeleton.

bbox: `bounding_box_minx_maxx_miny_maxy` as [minx, miny, maxx - minx, maxy - miny] when present
(as NVlabs' DOPE-to-COCO script does; the exporters' mask extents may be off by one pixel), else
the box of the 9 projected points clipped to the image. `visibility` in [0, 1] becomes
`visib_fract`; a larger value (BlenderProc writes a pixel count) becomes `px_count_visib`.

Writing: `NNNNNN.json` per image (6-digit image id) with `camera_data` (`intrinsics` when the image
has K - skew is not representable - `width`, `height`) and `objects` (`class` = category name,
`location` in **centimetres** (classic DOPE), `quaternion_xyzw`, `projected_cuboid`, `visibility`
(visib_fract or 1.0), `bounding_box_minx_maxx_miny_maxy`, `provenance: binpick`, and `name`,
`px_count_*` where known), plus `NNNNNN.png/.jpg` image copies. Each cuboid point comes from the
annotation's keypoint when it has v > 0 (minus 0.5), else from `dope_projected_cuboid`.
Annotations without `T_cam_from_obj` or without all 9 points raise InputError.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import LabelSet, Report
from binpick_cli.geometry.rotations import matrix_from_quat_xyzw, quat_xyzw_from_matrix

KEYPOINT_NAMES = ("front_top_right", "front_top_left", "front_bottom_left", "front_bottom_right",
                  "rear_top_right", "rear_top_left", "rear_bottom_left", "rear_bottom_right", "center")
SKELETON = [[1, 2], [2, 3], [3, 4], [4, 1], [5, 6], [6, 7], [7, 8], [8, 5], [1, 5], [2, 6], [3, 7], [4, 8]]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
NOT_IMAGE_JSON = ("meta.json", "dropped.json")
CM = 0.01
QUAT_TOL = 1e-3
T_CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera from Blender / OpenGL camera (self-inverse)


class _Bad(Exception):
    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field, self.message = field, message


def _numbers(value: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _Bad(field, f"expected numbers of shape {shape}") from None
    if arr.shape != shape:
        raise _Bad(field, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise _Bad(field, "expected finite numbers")
    return arr


def _json_files(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise InputError("not found", file=src, field="SRC")
    files = sorted(p for p in src.glob("*.json")
                   if p.is_file() and not p.name.startswith(("_", ".")) and p.name not in NOT_IMAGE_JSON)
    if not files:
        raise InputError("no DOPE .json files here (sub-folders are not searched)", file=src, field="SRC")
    return files


def _ndds_camera(folder: Path) -> tuple[np.ndarray | None, tuple[int, int] | None]:
    """K and (width, height) from an NDDS _camera_settings.json holding exactly one camera."""
    path = folder / "_camera_settings.json"
    if not path.is_file():
        return None, None
    doc = read_document(path)
    cams = doc.get("camera_settings") if isinstance(doc, dict) else None
    if not isinstance(cams, list) or len(cams) != 1 or not isinstance(cams[0], dict):
        return None, None
    intr = cams[0].get("intrinsic_settings") or {}
    try:
        K = np.array([[float(intr["fx"]), float(intr.get("s", 0.0)), float(intr["cx"])],
                      [0.0, float(intr["fy"]), float(intr["cy"])], [0.0, 0.0, 1.0]])
    except (KeyError, TypeError, ValueError):
        raise InputError("expected fx, fy, cx, cy numbers", file=path, field="camera_settings[0].intrinsic_settings") \
            from None
    size = cams[0].get("captured_image_size") or {}
    wh = (size.get("width"), size.get("height"))
    return K, (wh if all(isinstance(v, int) and v > 0 for v in wh) else None)


def _variant(camera: dict, objects: list) -> str:
    objs = [o for o in objects if isinstance(o, dict)]
    if any("local_to_world_matrix" in o or o.get("provenance") == "nvisii" for o in objs) \
            or "camera_view_matrix" in camera:
        return "nvisii"
    if objs and all(o.get("provenance") == "binpick" for o in objs):
        return "binpick"
    # BlenderProc's objects sit in Blender's camera frame (z towards the viewer): in front of the
    # camera means negative z; a classic file with intrinsics has them at positive z
    locs = [o.get("location") for o in objs]
    if "intrinsics" in camera and locs and all(isinstance(v, list) and len(v) == 3 and isinstance(v[2], (int, float))
                                               and v[2] < 0 for v in locs):
        return "blenderproc"
    return "classic"


def _image_size(path: Path) -> tuple[int, int] | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))


def _categories(categories: list[dict] | None) -> tuple[list[dict], dict[str, list[int]]]:
    """Categories and, per category name, the DOPE point index of each of its keypoints."""
    if categories is None:
        return [], {}
    order = {}
    for i, c in enumerate(categories):
        names = list(c.get("keypoints", []))
        unknown = [n for n in names if n not in KEYPOINT_NAMES]
        if unknown:
            raise InputError(f"category {c['name']!r}: keypoints {unknown} are not DOPE cuboid points; expected names "
                             f"from {', '.join(KEYPOINT_NAMES)}", field=f"categories[{i}].keypoints")
        order[c["name"]] = [KEYPOINT_NAMES.index(n) for n in names]
    return [dict(c) for c in categories], order


def _object(o: Any, variant: str, camera: dict) -> dict:
    """Parsed object: class, T_cam_from_obj (m), cuboid (9,2) DOPE pixels, extras. Raises _Bad."""
    if not isinstance(o, dict):
        raise _Bad("(object)", "expected a mapping")
    for key in ("class", "location", "quaternion_xyzw", "projected_cuboid"):
        if key not in o:
            raise _Bad(key, "missing")
    if not isinstance(o["class"], str) or not o["class"]:
        raise _Bad("class", f"expected a class name, got {o['class']!r}")
    cuboid = o["projected_cuboid"]
    if isinstance(cuboid, list) and len(cuboid) == 8 and isinstance(o.get("projected_cuboid_centroid"), list):
        cuboid = cuboid + [o["projected_cuboid_centroid"]]  # FAT / NDDS: the centroid is stored apart
    if not isinstance(cuboid, list) or len(cuboid) != 9:
        n = len(cuboid) if isinstance(cuboid, list) else type(cuboid).__name__
        raise _Bad("projected_cuboid", f"expected 9 points (8 corners, then the centroid), got {n}")
    cuboid = _numbers(cuboid, (9, 2), "projected_cuboid")
    loc = _numbers(o["location"], (3,), "location")
    q = _numbers(o["quaternion_xyzw"], (4,), "quaternion_xyzw")
    R = None
    if variant == "nvisii" and "local_to_world_matrix" in o and "camera_view_matrix" in camera:
        V = _numbers(camera["camera_view_matrix"], (4, 4), "camera_data.camera_view_matrix").T
        L = _numbers(o["local_to_world_matrix"], (4, 4), "local_to_world_matrix").T
        M = (V @ L)[:3, :3]
        scale = np.linalg.norm(M, axis=0)
        if np.any(scale < 1e-12) or np.linalg.det(M) <= 0:
            raise _Bad("local_to_world_matrix", "expected a proper rotation times a positive scale")
        U, _, Wt = np.linalg.svd(M / scale)
        R = U @ Wt
    else:
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_TOL:
            raise _Bad("quaternion_xyzw", f"expected a unit quaternion (x, y, z, w), got norm {norm:.6g}")
        R = matrix_from_quat_xyzw(q / norm)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = loc * (1.0 if variant == "nvisii" else CM)
    if variant == "blenderproc":
        T = T_CV_FROM_GL @ T
    out: dict[str, Any] = {"class": o["class"], "T": T, "cuboid": cuboid}
    vis = o.get("visibility")
    if vis is not None:
        if not isinstance(vis, (int, float)) or isinstance(vis, bool) or not math.isfinite(vis) or vis < 0:
            raise _Bad("visibility", f"expected a fraction in [0, 1] (or a pixel count), got {vis!r}")
        if vis <= 1:
            out["visib_fract"] = float(vis)
        else:
            out["px_count_visib"] = int(vis)
    for key in ("px_count_visib", "px_count_all"):
        if isinstance(o.get(key), int) and not isinstance(o.get(key), bool):
            out[key] = o[key]
    box = o.get("bounding_box_minx_maxx_miny_maxy")
    if box is not None:
        b = _numbers(box, (4,), "bounding_box_minx_maxx_miny_maxy")
        if b[1] < b[0] or b[3] < b[2]:
            raise _Bad("bounding_box_minx_maxx_miny_maxy", f"expected minx <= maxx and miny <= maxy, got {box}")
        out["bbox"] = [float(b[0]), float(b[2]), float(b[1] - b[0]), float(b[3] - b[2])]
    if isinstance(o.get("name"), str):
        out["dope_name"] = o["name"]
    if isinstance(o.get("segmentation_id"), int):
        out["dope_segmentation_id"] = o["segmentation_id"]
    return out


def read(src: Path, report: Report, categories: list[dict] | None) -> LabelSet:
    src = Path(src)
    files = _json_files(src)
    cats, kp_order = _categories(categories)
    fixed_cats = categories is not None
    cat_by_name = {c["name"]: c for c in cats}
    ndds_K, ndds_size = _ndds_camera(files[0].parent)
    images: list[dict] = []
    annotations: list[dict] = []
    for path in files:
        try:
            doc = read_document(path)
        except InputError as exc:
            report.bad(path, path.name, "(document)", exc.detail)
            continue
        if not isinstance(doc, dict):
            report.bad(path, path.name, "(document)", "expected a JSON object with camera_data and objects")
            continue
        camera = doc.get("camera_data", {})
        objects = doc.get("objects")
        if camera is None:
            camera = {}
        if not isinstance(camera, dict):
            report.bad(path, path.name, "camera_data", "expected a mapping")
            continue
        if not isinstance(objects, list):
            report.bad(path, path.name, "objects", "missing" if objects is None else "expected a list")
            continue
        variant = _variant(camera, objects)
        try:
            K = None
            intr = camera.get("intrinsics")
            if isinstance(intr, dict):
                fx, fy, cx, cy = (float(_numbers(intr.get(k), (), f"camera_data.intrinsics.{k}"))
                                  for k in ("fx", "fy", "cx", "cy"))
                if not (variant == "blenderproc" and cx == 0 and cy == 0):
                    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            elif intr is not None:
                raise _Bad("camera_data.intrinsics", "expected a mapping with fx, fy, cx, cy")
            elif ndds_K is not None:
                K = ndds_K
        except _Bad as exc:
            report.bad(path, path.name, exc.field, exc.message)
            continue
        stem = path.name[: -len(path.suffix)]
        image_path = next((path.parent / (stem + s) for s in IMAGE_SUFFIXES if (path.parent / (stem + s)).is_file()),
                          None)
        wh = (camera.get("width"), camera.get("height"))
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in wh):
            wh = ndds_size
            if wh is None and image_path is not None:
                wh = _image_size(image_path)
        if wh is None:
            report.bad(path, path.name, "camera_data.width/height",
                       "image size unknown: no width/height in camera_data and no readable image with the same stem")
            continue
        width, height = wh
        image_id = len(images) + 1
        im: dict[str, Any] = {"id": image_id, "file_name": image_path.name if image_path else stem + ".png",
                              "width": width, "height": height,
                              "source": str(image_path.resolve()) if image_path else None}
        if K is not None:
            im["K"] = K.tolist()
        images.append(im)
        for i, o in enumerate(objects):
            rec = f"objects[{i}] of {path.name}"
            try:
                obj = _object(o, variant, camera)
            except _Bad as exc:
                report.bad(path, rec, exc.field, exc.message)
                continue
            cat = cat_by_name.get(obj["class"])
            if cat is None:
                if fixed_cats:
                    report.bad(path, rec, "class", f"unknown class {obj['class']!r}; the categories are "
                                                   f"{', '.join(repr(n) for n in cat_by_name)}")
                    continue
                cat = {"id": len(cats) + 1, "name": obj["class"], "supercategory": obj["class"],
                       "keypoints": list(KEYPOINT_NAMES), "skeleton": [list(p) for p in SKELETON]}
                cats.append(cat)
                cat_by_name[cat["name"]] = cat
                kp_order[cat["name"]] = list(range(9))
            annotations.append(_annotation(len(annotations) + 1, image_id, cat["id"], obj, kp_order[cat["name"]],
                                           width, height))
    return LabelSet(categories=cats, images=images, annotations=annotations,
                    info={"description": f"DOPE dataset {src.name}"})


def _annotation(ann_id: int, image_id: int, cat_id: int, obj: dict, order: list[int], width: int, height: int
                ) -> dict:
    coco = obj["cuboid"] + 0.5
    inside = (coco[:, 0] >= 0) & (coco[:, 0] < width) & (coco[:, 1] >= 0) & (coco[:, 1] < height)
    kps: list[float | int] = []
    for j in order:
        kps += [float(coco[j, 0]), float(coco[j, 1]), 2] if inside[j] else [0.0, 0.0, 0]
    if "bbox" in obj:
        bbox = obj["bbox"]
    else:
        x0, y0 = np.clip(coco.min(0), 0, [width, height])
        x1, y1 = np.clip(coco.max(0), 0, [width, height])
        bbox = [float(x0), float(y0), float(x1 - x0), float(y1 - y0)]
    ann: dict[str, Any] = {"id": ann_id, "image_id": image_id, "category_id": cat_id, "bbox": bbox,
                           "area": float(bbox[2] * bbox[3]), "segmentation": [], "iscrowd": 0,
                           "keypoints": kps, "num_keypoints": int(sum(1 for j in order if inside[j])),
                           "T_cam_from_obj": obj["T"].tolist(),
                           "dope_projected_cuboid": obj["cuboid"].tolist()}
    for key in ("visib_fract", "px_count_visib", "px_count_all", "dope_name", "dope_segmentation_id"):
        if key in obj:
            ann[key] = obj[key]
    return ann


def _cuboid_of(a: dict, cat: dict) -> list[list[float]]:
    """The 9 DOPE points (OpenCV pixels) of an annotation, or InputError naming it."""
    rec = f"annotation {a.get('id')} (image {a.get('image_id')})"
    names = list(cat.get("keypoints", []))
    kps = np.asarray(a.get("keypoints") or [], dtype=np.float64).reshape(-1, 3)
    raw = a.get("dope_projected_cuboid")
    if raw is not None:
        raw = np.asarray(raw, dtype=np.float64)
        if raw.shape != (9, 2):
            raise InputError(f"{rec}: expected 9 [x, y] points, got shape {raw.shape}", field="dope_projected_cuboid")
    out = []
    for j, name in enumerate(KEYPOINT_NAMES):
        k = names.index(name) if name in names else None
        if k is not None and k < len(kps) and kps[k, 2] > 0:
            out.append([float(kps[k, 0] - 0.5), float(kps[k, 1] - 0.5)])
        elif raw is not None:
            out.append([float(raw[j, 0]), float(raw[j, 1])])
        else:
            raise InputError(f"{rec}: DOPE needs all 9 cuboid points; {name!r} is "
                             f"{'not labelled' if k is not None else 'not a keypoint of category ' + repr(cat['name'])}"
                             " and there is no dope_projected_cuboid", field="keypoints")
    return out


def write(ls: LabelSet, dst: Path) -> None:
    dst = Path(dst)
    cats = {c["id"]: c for c in ls.categories}
    by_image = ls.annotations_by_image()
    for im in ls.images:
        objects = []
        for a in by_image.get(im["id"], []):
            rec = f"annotation {a.get('id')} (image {im['id']})"
            if a.get("T_cam_from_obj") is None:
                raise InputError(f"{rec}: DOPE needs the object pose; no T_cam_from_obj", field="T_cam_from_obj")
            T = np.asarray(a["T_cam_from_obj"], dtype=np.float64)
            if T.shape != (4, 4):
                raise InputError(f"{rec}: expected a 4x4 matrix, got shape {T.shape}", field="T_cam_from_obj")
            cat = cats[a["category_id"]]
            o: dict[str, Any] = {"class": cat["name"], "provenance": "binpick",
                                 "location": [float(v) / CM for v in T[:3, 3]],
                                 "quaternion_xyzw": [float(v) for v in quat_xyzw_from_matrix(T[:3, :3])],
                                 "projected_cuboid": _cuboid_of(a, cat),
                                 "visibility": float(a["visib_fract"]) if a.get("visib_fract") is not None else 1.0}
            if a.get("bbox") is not None:
                x, y, w, h = (float(v) for v in a["bbox"])
                o["bounding_box_minx_maxx_miny_maxy"] = [x, x + w, y, y + h]
            for key in ("px_count_visib", "px_count_all"):
                if key in a:
                    o[key] = a[key]
            name = a.get("dope_name", a.get("object_name"))
            if name is not None:
                o["name"] = name
            objects.append(o)
        camera: dict[str, Any] = {"width": im["width"], "height": im["height"]}
        if im.get("K") is not None:
            K = np.asarray(im["K"], dtype=np.float64)
            camera["intrinsics"] = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                                    "cy": float(K[1, 2])}
        stem = f"{im['id']:06d}"
        write_json(dst / f"{stem}.json", {"camera_data": camera, "objects": objects})
        if im.get("source"):
            suffix = Path(im["source"]).suffix.lower() or ".png"
            shutil.copyfile(im["source"], dst / f"{stem}{suffix}")
