"""BOP scenewise datasets (https://bop.felk.cvut.cz format) in and out.

Layout: SPLIT/SCENE/ with scene_gt.json (per image: obj_id, cam_R_m2c row-major 3x3, cam_t_m2c in
mm), scene_camera.json (cam_K, depth_scale, optional cam_R_w2c / cam_t_w2c in mm),
scene_gt_info.json (bbox_obj, bbox_visib, px_count_*, visib_fract), rgb/ (or gray/), depth/ (uint16
PNG, depth_scale mm per unit), mask/ and mask_visib/ (IMID_GTIDX.png). `src` is a scene folder or a
split folder of scenes; models_info.json is looked up in SRC/../models/ and SRC/../../models/.
Millimetres exist only at this boundary: inside binpick everything is metres.

binpick image id = scene_id * 1_000_000 + im_id; annotation id = image id * 1000 + gt index + 1,
and the annotation's npz_row is the gt index. Categories: one per obj_id, named obj_NNNNNN unless a
categories file gives the names (matched by id), each with its `bop_obj_id`.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import read_document
from binpick_cli.formats.label_set import Guard, LabelSet, Report, mask_of

MM = 0.001
IMAGE_ID_SCALE = 1_000_000


def _scenes(src: Path) -> list[Path]:
    if (src / "scene_gt.json").is_file():
        return [src]
    scenes = sorted(p for p in src.iterdir() if (p / "scene_gt.json").is_file()) if src.is_dir() else []
    if not scenes:
        raise InputError("no BOP scene: expected scene_gt.json here or in its sub-folders", file=src, field="SRC")
    return scenes


def _models_info(src: Path) -> dict:
    for cand in (src.parent / "models", src.parent.parent / "models", src.parent.parent.parent / "models"):
        if (cand / "models_info.json").is_file():
            return read_document(cand / "models_info.json")
    return {}


def _image_file(scene: Path, im_id: int) -> Path | None:
    for sub in ("rgb", "gray"):
        for ext in (".png", ".jpg", ".tif"):
            p = scene / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
    return None


def read(src: Path, report: Report, categories: list[dict] | None = None) -> LabelSet:
    from pycocotools import mask as mask_utils

    from binpick_cli.formats.dataset import Frame

    src = Path(src)
    info = _models_info(src)
    names = {c.get("bop_obj_id", c["id"]): c for c in (categories or [])}
    cats: dict[int, dict] = {}
    images, anns, frames = [], [], {}
    for scene in _scenes(src):
        try:
            scene_id = int(scene.name)
        except ValueError:
            raise InputError("expected a numeric BOP scene folder name", file=scene, field="scene") from None
        gt_doc = read_document(scene / "scene_gt.json")
        cam_doc = read_document(scene / "scene_camera.json") if (scene / "scene_camera.json").is_file() else {}
        info_path = scene / "scene_gt_info.json"
        gt_info = read_document(info_path) if info_path.is_file() else {}
        keys = sorted(gt_doc, key=lambda k: (not str(k).isdigit(), int(k) if str(k).isdigit() else 0))
        for key in keys:
            n_images, n_anns, had_frames = len(images), len(anns), set(frames)
            with Guard(report, scene / "scene_gt.json", f"image {key} of scene {scene.name}") as g:
                im_id = int(key)
                rec = f"image {im_id} of scene {scene.name}"
                cam = cam_doc.get(key)
                if cam is None or "cam_K" not in cam:
                    report.bad(scene / "scene_camera.json", rec, "cam_K", "no camera entry for this image")
                    continue
                K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
                image_id = scene_id * IMAGE_ID_SCALE + im_id
                path = _image_file(scene, im_id)
                if path is not None:
                    h, w = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape[:2]
                else:  # label-only (BOP test sets often ship a subset of images): sizes from the depth or K
                    depth_path = scene / "depth" / f"{im_id:06d}.png"
                    shape = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED).shape if depth_path.is_file() else None
                    h, w = shape[:2] if shape is not None else (int(round(K[1, 2] * 2)), int(round(K[0, 2] * 2)))
                image = {"id": image_id, "file_name": path.name if path else f"{im_id:06d}.png", "width": int(w),
                         "height": int(h), "source": str(path.resolve()) if path else None, "K": K.tolist(),
                         "bop_scene_id": scene_id, "bop_im_id": im_id, "depth_scale": cam.get("depth_scale", 1.0)}
                if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
                    T_cam_from_world = np.eye(4)
                    T_cam_from_world[:3, :3] = np.asarray(cam["cam_R_w2c"], float).reshape(3, 3)
                    T_cam_from_world[:3, 3] = np.asarray(cam["cam_t_w2c"], float) * MM
                    image["T_world_from_cam"] = np.linalg.inv(T_cam_from_world).tolist()
                images.append(image)
                infos = gt_info.get(key, [])
                Ts = []
                for gi, gt in enumerate(gt_doc[key]):
                    grec = f"gt {gi} of image {im_id} (scene {scene.name})"
                    if not all(k in gt for k in ("obj_id", "cam_R_m2c", "cam_t_m2c")):
                        report.bad(scene / "scene_gt.json", grec, "obj_id/cam_R_m2c/cam_t_m2c", "missing")
                        Ts.append(None)
                        continue
                    oid = int(gt["obj_id"])
                    if oid not in cats:
                        base = names.get(oid)
                        cats[oid] = {"id": oid, "name": base["name"] if base else f"obj_{oid:06d}",
                                     "supercategory": base.get("supercategory", "bop") if base else "bop",
                                     "keypoints": base.get("keypoints", []) if base else [],
                                     "skeleton": base.get("skeleton", []) if base else [], "bop_obj_id": oid}
                        for extra in ("flip_pairs", "kpt_oks_sigmas"):
                            if base and extra in base:
                                cats[oid][extra] = base[extra]
                        if str(oid) in info:
                            cats[oid]["bop_model_info"] = info[str(oid)]
                    T = np.eye(4)
                    T[:3, :3] = np.asarray(gt["cam_R_m2c"], float).reshape(3, 3)
                    T[:3, 3] = np.asarray(gt["cam_t_m2c"], float) * MM
                    Ts.append(T)
                    gi_info = infos[gi] if gi < len(infos) else {}
                    bbox = [float(v) for v in gi_info.get("bbox_visib", [0, 0, 0, 0])]
                    if min(bbox) < 0:  # BOP writes [-1, -1, -1, -1] for an instance with no visible pixel
                        bbox = [0.0, 0.0, 0.0, 0.0]
                    ann = {"id": image_id * 1000 + gi + 1, "image_id": image_id, "category_id": oid, "bbox": bbox,
                           "area": float(gi_info.get("px_count_visib", bbox[2] * bbox[3])), "iscrowd": 0,
                           "segmentation": [], "keypoints": [0.0, 0.0, 0] * len(cats[oid]["keypoints"]),
                           "num_keypoints": 0, "npz_row": gi, "inst_mask_value": gi + 1, "T_cam_from_obj": T.tolist()}
                    for k in ("visib_fract", "px_count_all", "px_count_valid", "px_count_visib", "bbox_obj"):
                        if k in gi_info:
                            ann[k] = gi_info[k]
                    mask_path = scene / "mask_visib" / f"{im_id:06d}_{gi:06d}.png"
                    if mask_path.is_file():
                        m = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 0
                        rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
                        ann["area"] = float(mask_utils.area(rle))
                        rle["counts"] = rle["counts"].decode("ascii")
                        ann["segmentation"] = rle
                    # a box without a visible pixel means the instance is hidden: flag it as COCO crowd
                    ann["iscrowd"] = int(bbox[2] <= 0 or bbox[3] <= 0)
                    anns.append(ann)
                depth_path = scene / "depth" / f"{im_id:06d}.png"
                if depth_path.is_file() and all(T is not None for T in Ts):
                    depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED).astype(np.float32)
                    depth *= np.float32(cam.get("depth_scale", 1.0) * MM)
                    inst = np.zeros(depth.shape, np.uint16)
                    for gi in range(len(Ts)):
                        mp = scene / "mask_visib" / f"{im_id:06d}_{gi:06d}.png"
                        if mp.is_file():
                            inst[cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE) > 0] = gi + 1
                    n = len(Ts)
                    gts = gt_doc[key]
                    frames[image_id] = Frame(
                        depth_m=depth, depth_clean_m=np.zeros_like(depth), inst_mask=inst, K=K,
                        T_world_from_cam=np.asarray(image.get("T_world_from_cam", np.eye(4))),
                        T_cam_from_obj=np.stack(Ts) if n else np.zeros((0, 4, 4)),
                        object_names=np.array([cats[int(g["obj_id"])]["name"] for g in gts], dtype="U64"),
                        class_names=np.array([cats[int(g["obj_id"])]["name"] for g in gts], dtype="U64"),
                        category_ids=np.array([int(g["obj_id"]) for g in gts], np.int32),
                        visib_fract=np.array([(infos[i] if i < len(infos) else {}).get("visib_fract", 0.0) for i in range(n)],
                                             np.float32),
                        px_count_visib=np.array([(infos[i] if i < len(infos) else {}).get("px_count_visib", 0)
                                                 for i in range(n)], np.int32),
                        px_count_all=np.array([(infos[i] if i < len(infos) else {}).get("px_count_all", 0)
                                               for i in range(n)], np.int32),
                        ann_ids=np.array([image_id * 1000 + i + 1 for i in range(n)], np.int64))
            if g.failed:  # drop what the image had added
                del images[n_images:], anns[n_anns:]
                for k in set(frames) - had_frames:
                    del frames[k]
    categories_out = [cats[k] for k in sorted(cats)]
    return LabelSet(categories=categories_out, images=images, annotations=anns, frames=frames,
                    info={"description": f"imported from BOP {src}"})


def write(ls: LabelSet, dst: Path) -> None:
    """One BOP scene folder per bop_scene_id (scene 000000 for images without one)."""
    from binpick_cli.formats.dataset import Frame, load_frame

    by_image = ls.annotations_by_image()
    cats = {c["id"]: c for c in ls.categories}
    scenes: dict[int, dict[str, dict]] = {}
    for im in ls.images:
        scene_id = int(im.get("bop_scene_id", 0))
        im_id = int(im.get("bop_im_id", im["id"]))
        sd = scenes.setdefault(scene_id, {"gt": {}, "cam": {}, "info": {}})
        if str(im_id) in sd["gt"]:  # e.g. two merged imports of the same scene: next free image id
            im_id = max(int(k) for k in sd["gt"]) + 1
        folder = dst / f"{scene_id:06d}"
        if "K" not in im:
            raise InputError("BOP needs the camera matrix K of every image", field=f"images[id={im['id']}].K")
        cam = {"cam_K": [float(v) for v in np.asarray(im["K"], float).reshape(-1)], "depth_scale": 1.0}
        if "T_world_from_cam" in im:
            T_cw = np.linalg.inv(np.asarray(im["T_world_from_cam"], float))
            cam["cam_R_w2c"] = T_cw[:3, :3].reshape(-1).tolist()
            cam["cam_t_w2c"] = (T_cw[:3, 3] / MM).tolist()
        sd["cam"][str(im_id)] = cam
        gts, infos = [], []
        anns = sorted(by_image.get(im["id"], []), key=lambda a: a.get("npz_row", a["id"]))
        for gi, a in enumerate(anns):
            if "T_cam_from_obj" not in a:
                raise InputError("BOP needs the pose T_cam_from_obj of every annotation", field=f"annotations[id={a['id']}].T_cam_from_obj")
            T = np.asarray(a["T_cam_from_obj"], float)
            gts.append({"cam_R_m2c": T[:3, :3].reshape(-1).tolist(), "cam_t_m2c": (T[:3, 3] / MM).tolist(),
                        "obj_id": int(cats[a["category_id"]].get("bop_obj_id", a["category_id"]))})
            gi_info = {"bbox_visib": [int(round(v)) for v in a["bbox"]]}
            if "bbox_obj" in a:  # the unoccluded box is unknown unless the source had it
                gi_info["bbox_obj"] = a["bbox_obj"]
            for k in ("px_count_all", "px_count_valid", "px_count_visib", "visib_fract"):
                if k in a:
                    gi_info[k] = a[k]
            infos.append(gi_info)
            if a.get("segmentation"):
                (folder / "mask_visib").mkdir(parents=True, exist_ok=True)
                m = mask_of(a["segmentation"], im["height"], im["width"])
                cv2.imwrite(str(folder / "mask_visib" / f"{im_id:06d}_{gi:06d}.png"), m.astype(np.uint8) * 255)
        sd["gt"][str(im_id)] = gts
        sd["info"][str(im_id)] = infos
        if im.get("source"):
            (folder / "rgb").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(im["source"], folder / "rgb" / f"{im_id:06d}{Path(im['source']).suffix.lower()}")
        frame = ls.frames.get(im["id"])
        if frame is not None:
            frame = frame if isinstance(frame, Frame) else load_frame(frame)
            (folder / "depth").mkdir(parents=True, exist_ok=True)
            depth_mm = np.round(np.asarray(frame.depth_m, np.float64) / MM).clip(0, 65535).astype(np.uint16)
            cv2.imwrite(str(folder / "depth" / f"{im_id:06d}.png"), depth_mm)
    for scene_id, sd in scenes.items():
        folder = dst / f"{scene_id:06d}"
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "scene_gt.json", sd["gt"])
        write_json(folder / "scene_camera.json", sd["cam"])
        write_json(folder / "scene_gt_info.json", sd["info"])


# -- BOP pose evaluation inputs (binpick evaluate BOP_FOLDER results.csv) ------------------------------
# Everything below returns metres: BOP's millimetres are converted as the files are read.
RESULT_COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def _pose_mm(R, t, source: Path, field: str) -> np.ndarray:
    """T_cam_from_obj (4,4) metres from BOP's cam_R_m2c (9 values, row-major) and cam_t_m2c (3, mm)."""
    try:
        R = np.asarray(R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(t, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise InputError("expected R as 9 numbers and t as 3 numbers (mm)", file=source, field=field) from None
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise InputError("expected finite numbers", file=source, field=field)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t * MM
    return T


def pose_scenes(src: str | Path) -> tuple[Path, list[Path]]:
    """(dataset root, scene folders) of a BOP folder given as its root (with test/ or another split
    folder of scenes), a split folder, or one scene folder. The root is where models_eval/,
    models/ and test_targets_bop19.json are looked up (the first ancestor that has models)."""
    src = Path(src)
    if not src.is_dir():
        raise InputError("expected a BOP folder (root, split or scene)", file=src, field="DATASET")
    if (src / "scene_gt.json").is_file() or any((p / "scene_gt.json").is_file() for p in src.iterdir() if p.is_dir()):
        scenes = _scenes(src)
    else:
        splits = [src / "test"] if (src / "test").is_dir() else sorted(p for p in src.iterdir() if p.is_dir())
        scenes = []
        for split in splits:
            scenes += [p for p in sorted(split.iterdir()) if p.is_dir() and (p / "scene_gt.json").is_file()]
        if not scenes:
            raise InputError("no BOP scene: expected test/SCENE/scene_gt.json (or scene folders) here",
                             file=src, field="DATASET")
    root = src
    for cand in (src, src.parent, src.parent.parent, src.parent.parent.parent):
        if (cand / "models_eval").is_dir() or (cand / "models").is_dir():
            root = cand
            break
    return root, scenes


def read_scene_gt(scene: Path) -> dict[int, list[dict]]:
    """{im_id: [{obj_id, T_cam_from_obj (4,4) m}]} of a scene's scene_gt.json, in gt-index order."""
    path = Path(scene) / "scene_gt.json"
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InputError("expected a mapping of image ids", file=path)
    out = {}
    for key, gts in doc.items():
        if not str(key).isdigit() or not isinstance(gts, list):
            raise InputError("expected an image id with a list of ground truths", file=path, field=str(key))
        rows = []
        for gi, gt in enumerate(gts):
            field = f"{key}[{gi}]"
            if not isinstance(gt, dict) or not all(k in gt for k in ("obj_id", "cam_R_m2c", "cam_t_m2c")):
                raise InputError("expected obj_id, cam_R_m2c, cam_t_m2c", file=path, field=field)
            rows.append({"obj_id": int(gt["obj_id"]), "T_cam_from_obj": _pose_mm(gt["cam_R_m2c"], gt["cam_t_m2c"], path, field)})
        out[int(key)] = rows
    return out


def read_scene_gt_info(scene: Path) -> dict[int, list[dict]]:
    """{im_id: [{visib_fract, bbox_visib, ...}]} of scene_gt_info.json ({} when the file is absent)."""
    path = Path(scene) / "scene_gt_info.json"
    if not path.is_file():
        return {}
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InputError("expected a mapping of image ids", file=path)
    return {int(k): list(v) for k, v in doc.items()}


def read_scene_camera(scene: Path) -> dict[int, dict]:
    """{im_id: {K (3,3) px, depth_scale}} of scene_camera.json."""
    path = Path(scene) / "scene_camera.json"
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InputError("expected a mapping of image ids", file=path)
    out = {}
    for key, cam in doc.items():
        try:
            K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
        except (KeyError, TypeError, ValueError):
            raise InputError("expected cam_K as 9 numbers", file=path, field=f"{key}.cam_K") from None
        out[int(key)] = {"K": K, "depth_scale": float(cam.get("depth_scale", 1.0))}
    return out


def image_width(root: Path, scene: Path, cam: dict) -> int:
    """Image width (px) of a scene: root/camera.json `width`, else the first rgb/gray/depth image of
    the scene, else 2·cx rounded."""
    cam_file = Path(root) / "camera.json"
    if cam_file.is_file():
        doc = read_document(cam_file)
        if isinstance(doc, dict) and isinstance(doc.get("width"), int):
            return int(doc["width"])
    for sub in ("rgb", "gray", "depth"):
        folder = Path(scene) / sub
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if im is not None:
                    return int(im.shape[1])
    return int(round(2 * float(cam["K"][0, 2])))


def read_models_info(path: Path) -> dict[int, dict]:
    """{obj_id: {diameter_m, symmetries_discrete (S,4,4) T_obj_from_obj m, symmetries_continuous
    [{axis (3,), offset_m (3,)}]}} of a models_info.json (lengths in mm in the file)."""
    path = Path(path)
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InputError("expected a mapping of object ids", file=path)
    out = {}
    for key, info in doc.items():
        if not str(key).isdigit() or not isinstance(info, dict):
            raise InputError("expected an object id with a mapping", file=path, field=str(key))
        d = info.get("diameter")
        if not isinstance(d, (int, float)) or not d > 0:
            raise InputError("expected a positive diameter (mm)", file=path, field=f"{key}.diameter")
        try:
            disc = np.asarray(info.get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 4, 4).copy()
        except ValueError:
            raise InputError("expected 4x4 matrices (16 numbers each)", file=path,
                             field=f"{key}.symmetries_discrete") from None
        disc[:, :3, 3] *= MM
        cont = [{"axis": np.asarray(c["axis"], dtype=np.float64),
                 "offset_m": np.asarray(c.get("offset", [0, 0, 0]), dtype=np.float64) * MM}
                for c in info.get("symmetries_continuous", [])]
        out[int(key)] = {"diameter_m": float(d) * MM, "symmetries_discrete": disc, "symmetries_continuous": cont}
    return out


def models_folder(root: Path) -> Path:
    """models_eval/ (BOP's resampled meshes for error computation) or else models/ under the root."""
    for name in ("models_eval", "models"):
        if (Path(root) / name / "models_info.json").is_file():
            return Path(root) / name
    raise InputError("no models_eval/models_info.json or models/models_info.json", file=root, field="DATASET")


def read_model_points(path: Path) -> np.ndarray:
    """Vertices (V,3) in metres of a BOP model PLY (mm), via open3d."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError("model file not found", file=path, field="models")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    if pts.ndim != 2 or len(pts) == 0:
        raise InputError("the mesh has no vertices", file=path, field="vertex")
    if not np.all(np.isfinite(pts)):
        raise InputError("non-finite vertex coordinates", file=path, field="vertex")
    return pts * MM


def read_targets(path: Path) -> list[dict]:
    """BOP'19 test targets [{scene_id, im_id, obj_id, inst_count}] (test_targets_bop19.json)."""
    path = Path(path)
    doc = read_document(path)
    if not isinstance(doc, list):
        raise InputError("expected a list of targets", file=path)
    out = []
    for i, t in enumerate(doc):
        if not isinstance(t, dict) or not all(isinstance(t.get(k), int) for k in ("scene_id", "im_id", "obj_id", "inst_count")):
            raise InputError("expected integer scene_id, im_id, obj_id, inst_count", file=path, field=f"[{i}]")
        out.append({k: int(t[k]) for k in ("scene_id", "im_id", "obj_id", "inst_count")})
    return out


def read_results_csv(path: Path) -> list[dict]:
    """BOP'19 pose results (`scene_id,im_id,obj_id,score,R,t,time`, R 9 row-major values and t 3
    values in mm, space-separated): [{scene_id, im_id, obj_id, score, T_cam_from_obj (4,4) m, time_s,
    row}] in file order (`row` = 0-based data row). A header line, when present, must name these
    columns; a row with other columns is an InputError naming the line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable text file ({exc})", file=path) from None
    out = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if n == 1 and not cells[0].lstrip("-").isdigit():
            if tuple(cells) != RESULT_COLUMNS:
                raise InputError(f"expected the header {','.join(RESULT_COLUMNS)}, got {line.strip()!r}",
                                 file=path, field="line 1")
            continue
        field = f"line {n}"
        if len(cells) != len(RESULT_COLUMNS):
            raise InputError(f"expected {len(RESULT_COLUMNS)} columns ({','.join(RESULT_COLUMNS)}), got {len(cells)}",
                             file=path, field=field)
        try:
            scene_id, im_id, obj_id = int(cells[0]), int(cells[1]), int(cells[2])
            score = float(cells[3])
            R = [float(v) for v in cells[4].split()]
            t = [float(v) for v in cells[5].split()]
            time_s = float(cells[6])
        except ValueError:
            raise InputError("expected integers scene_id, im_id, obj_id and numbers score, R, t, time",
                             file=path, field=field) from None
        if len(R) != 9 or len(t) != 3 or not np.isfinite(score):
            raise InputError(f"expected 9 values in R and 3 in t, got {len(R)} and {len(t)}", file=path, field=field)
        out.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "score": score,
                    "T_cam_from_obj": _pose_mm(R, t, path, field), "time_s": time_s, "row": len(out)})
    return out
