"""infer: boxes, instance masks and keypoints from one forward pass of the multi-task network.

MODEL is a binpick checkpoint (`.pt`, formats/checkpoint) or an `.onnx` file written by
`export_onnx` (the checkpoint's categories, input size, config and keypoint permutations travel in
the ONNX model's `metadata_props["binpick"]` as JSON, so the file alone is enough; it runs with
onnxruntime's CPUExecutionProvider). Both paths run `models.net.ExportModule`'s graph and share
`models.postprocess`, so they give the same detections.

INPUT is an image file, a folder of images (png, jpg, jpeg, bmp; sorted by name; image ids 0, 1,
... in that order) or a dataset folder (`coco.json`: its image ids and file names, so predictions
evaluate against it). Output: a COCO results list (formats/predictions) and its sidecar with the
images, the categories and a timing summary.

Per image times (ms): read (file decode), pre (letterbox + layout), forward (network, including
host/device copies; a batch's time is split evenly over its images), post (NMS, mapping to the
image, masks) and encode (RLE + result records). Timings make the sidecar the one part of an infer
output that differs between identical runs.

conf_threshold 0.25 is Ultralytics' predict default (what a user wants to look at); evaluation wants
nearly every candidate (COCO AP integrates over the whole ranking): use conf_threshold 0.001.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError, StageError
from binpick_cli.formats import checkpoint as checkpoint_fmt
from binpick_cli.formats import predictions as predictions_fmt
from binpick_cli.formats.atomic import atomic_dir, atomic_file, write_json
from binpick_cli.formats.provenance import make_meta

STAGE = "infer"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
EXPORTS = ("", "onnx")
PHASES = ("read", "pre", "forward", "post", "encode")
ONNX_META_KEY = "binpick"
ONNX_SCHEMA = "binpick.onnx_model"
ONNX_SCHEMA_VERSION = 1
EXPORTERS = ("auto", "torchscript", "dynamo")
# opsets >= 17 (what the issue asks): 17 for the TorchScript exporter, 18 (its own) for dynamo
ONNX_OPSETS = {"torchscript": 17, "dynamo": 18}


@dataclasses.dataclass(frozen=True)
class Params:
    conf_threshold: float = 0.25
    iou_threshold: float = 0.7
    max_det: int = 300
    batch_size: int = 1
    input_size: int = 0  # 0 = the checkpoint's
    export: str = ""  # "onnx": write MODEL as an ONNX file to --out instead of predicting
    onnx_exporter: str = "auto"  # auto: torchscript where this torch still has it, else dynamo

    def __post_init__(self) -> None:
        if not 0.0 <= self.conf_threshold < 1.0:
            raise ValueError("conf_threshold: expected a value in [0, 1) (0.001 for evaluation)")
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError("iou_threshold: expected a value in (0, 1]")
        if self.max_det < 1:
            raise ValueError("max_det: expected >= 1")
        if self.batch_size < 1:
            raise ValueError("batch_size: expected >= 1")
        if self.input_size < 0 or self.input_size % 32:
            raise ValueError(f"input_size: expected 0 (the checkpoint's) or a multiple of 32, got {self.input_size}")
        if self.export not in EXPORTS:
            raise ValueError(f"export: expected '' or 'onnx', got {self.export!r}")
        if self.onnx_exporter not in EXPORTERS:
            raise ValueError(f"onnx_exporter: expected one of {', '.join(EXPORTERS)}, got {self.onnx_exporter!r}")


# ---------------------------------------------------------------------------------------------
# models


@dataclasses.dataclass
class Model:
    """A network ready to run, PyTorch or ONNX. forward: (B, C, S, S) float32 in [0, 1] ->
    (pred (B, A, 4 + C + 3K + nm), proto (B, nm, S/4, S/4)) float32 numpy arrays."""

    path: Path
    kind: str  # "checkpoint" or "onnx"
    config: Any  # models.config.NetConfig
    categories: list[dict]
    input_size: int
    kpt_perms: list
    normalisation: dict
    device: str
    max_batch: int | None  # None: any batch size
    forward: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def resolve_device(device: str) -> str:
    """cpu / cuda / cuda:N / auto -> a torch device string; unavailable CUDA is an InputError."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError("CUDA is not available on this machine (use cpu or auto)", field="--device")
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise InputError(f"no CUDA device {index} ({torch.cuda.device_count()} available)", field="--device")
    elif device != "cpu":
        raise InputError(f"expected cpu, auto, cuda or cuda:N, got {device!r}", field="--device")
    return device


def _check_normalisation(norm: dict, source: Path) -> None:
    # preprocess.letterbox pads with 114 and to_tensor_layout scales by 1/255: what training uses
    if abs(float(norm.get("scale", 0)) - 1.0 / 255.0) > 1e-12 or norm.get("pad_value") != 114:
        raise InputError(f"unsupported normalisation {norm} (expected scale 1/255, pad_value 114)",
                         file=source, field="normalisation")


def _torch_model(path: Path, device: str, input_size: int) -> Model:
    import torch

    from binpick_cli.models.net import ExportModule, for_inference, memory_format_for

    ckpt = checkpoint_fmt.load(path)
    _check_normalisation(ckpt.normalisation, path)
    dev = resolve_device(device)
    module = ExportModule(for_inference(checkpoint_fmt.build_model(ckpt, path), dev))
    layout = memory_format_for(dev)

    def forward(batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            pred, proto = module(torch.from_numpy(batch).to(dev).contiguous(memory_format=layout))
            return pred.float().cpu().numpy(), proto.float().contiguous().cpu().numpy()

    return Model(path, "checkpoint", ckpt.config, ckpt.categories, input_size or ckpt.input_size, ckpt.kpt_perms,
                 ckpt.normalisation, dev, None, forward)


def _session_options():
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # errors only: graph-optimiser notices are not a user's business
    return opts


def _onnx_model(path: Path, device: str, input_size: int) -> Model:
    import onnxruntime as ort

    if device not in ("cpu", "auto"):
        raise InputError("ONNX models run on the CPU (onnxruntime CPUExecutionProvider); use --device cpu",
                         field="--device")
    if not path.is_file():
        raise InputError("no such file", file=path)
    try:
        sess = ort.InferenceSession(str(path), _session_options(), providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own untyped errors for a bad file
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise InputError(f"cannot load as an ONNX model ({first})", file=path) from None
    raw = sess.get_modelmeta().custom_metadata_map.get(ONNX_META_KEY)
    if raw is None:
        raise InputError(f"no binpick metadata (metadata_props[{ONNX_META_KEY!r}]): not exported by "
                         "`binpick infer --export onnx`", file=path, field="metadata_props")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as e:
        raise InputError(f"metadata is not valid JSON ({e})", file=path, field="metadata_props") from None
    if not isinstance(meta, dict) or (meta.get("schema"), meta.get("schema_version")) != (ONNX_SCHEMA,
                                                                                         ONNX_SCHEMA_VERSION):
        raise InputError(f"expected metadata schema {ONNX_SCHEMA!r} v{ONNX_SCHEMA_VERSION}", file=path,
                         field="metadata_props")
    # the checkpoint's own checks, on everything but the weights (they are the graph)
    ck = checkpoint_fmt.validate({**{k: v for k, v in meta.items() if k not in ("schema", "schema_version")},
                                  "schema": checkpoint_fmt.SCHEMA, "schema_version": checkpoint_fmt.SCHEMA_VERSION,
                                  "state_dict": {}}, path)
    _check_normalisation(ck.normalisation, path)
    inp = sess.get_inputs()[0]
    batch_dim, size = inp.shape[0], inp.shape[-1]
    if input_size and input_size != size:
        raise InputError(f"this ONNX model takes {size} px inputs, not {input_size} (export again with "
                         f"--set input_size={input_size})", field="input_size")
    names = [o.name for o in sess.get_outputs()]

    def forward(batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pred, proto = sess.run(names, {inp.name: np.ascontiguousarray(batch, dtype=np.float32)})
        return pred, proto

    return Model(path, "onnx", ck.config, ck.categories, int(size), ck.kpt_perms, ck.normalisation, "cpu",
                 batch_dim if isinstance(batch_dim, int) else None, forward)


def load_model(path: str | Path, device: str = "cpu", input_size: int = 0) -> Model:
    """A checkpoint (.pt) or an ONNX file (.onnx) written by export_onnx."""
    path = Path(path)
    if path.suffix.lower() == ".onnx":
        return _onnx_model(path, device, input_size)
    model = _torch_model(path, device, input_size)
    if model.config.in_channels != 3:
        raise InputError(f"infer reads RGB images; this model takes {model.config.in_channels} channels",
                         file=path, field="config.in_channels")
    return model


# ---------------------------------------------------------------------------------------------
# inputs


@dataclasses.dataclass
class ImageRecord:
    id: int
    file_name: str  # as written to the sidecar (relative to a folder INPUT)
    path: Path
    width: int | None = None  # from coco.json, checked against the decoded image
    height: int | None = None


def list_images(input_path: str | Path) -> tuple[list[ImageRecord], dict | None]:
    """The images of INPUT and, for a dataset folder, its coco.json document."""
    from binpick_cli.formats import dataset as dataset_fmt

    src = Path(input_path)
    if not src.exists():
        raise InputError("no such file or folder", file=src)
    if src.is_file():
        return [ImageRecord(0, src.name, src)], None
    if (src / "coco.json").is_file():
        coco = dataset_fmt.load_coco(src / "coco.json")
        if not coco["images"]:
            raise InputError("the dataset has no images", file=src / "coco.json", field="images")
        recs = [ImageRecord(im["id"], im["file_name"], src / im["file_name"], im["width"], im["height"])
                for im in coco["images"]]
        for i, r in enumerate(recs):
            if not r.path.is_file():
                raise InputError("image file not found", file=r.path, field=f"images[{i}].file_name")
        return recs, coco
    files = sorted(p for p in src.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder", file=src)
    return [ImageRecord(i, p.name, p) for i, p in enumerate(files)], None


def read_image(path: Path) -> np.ndarray:
    """(H,W,3) uint8 RGB (grey and 16-bit images converted; alpha dropped)."""
    import cv2

    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", file=path) from None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise InputError("cannot be decoded as an image", file=path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------------------------
# compute


def compute(model: Model, images: list[np.ndarray], params: Params) -> tuple[list, list[dict[str, float]]]:
    """Detections (models.postprocess.Detections, original-image px) for in-memory RGB images
    (H,W,3) uint8, in chunks of params.batch_size, and per image {"pre", "forward", "post"} ms."""
    from binpick_cli.models.postprocess import postprocess
    from binpick_cli.models.preprocess import letterbox, to_tensor_layout

    size = model.input_size
    bs = params.batch_size if model.max_batch is None else min(params.batch_size, model.max_batch)
    dets, times = [], []
    for start in range(0, len(images), bs):
        chunk = images[start:start + bs]
        boxes, tensors, t_pre = [], [], []
        for img in chunk:
            t0 = time.perf_counter()
            square, lb = letterbox(img, size)
            tensors.append(to_tensor_layout(square))
            boxes.append(lb)
            t_pre.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pred, proto = model.forward(np.stack(tensors))
        t_fwd = (time.perf_counter() - t0) / len(chunk)
        for i, lb in enumerate(boxes):
            t0 = time.perf_counter()
            dets.extend(postprocess(pred[i:i + 1], proto[i:i + 1], [lb], model.config.num_classes,
                                    params.conf_threshold, params.iou_threshold, params.max_det))
            times.append({"pre": 1e3 * t_pre[i], "forward": 1e3 * t_fwd, "post": 1e3 * (time.perf_counter() - t0)})
    return dets, times


def rle_from_crop(crop: np.ndarray, r0: int, c0: int, image_hw: tuple[int, int]) -> dict:
    """COCO RLE {size: [H, W], counts: str} of an (H,W) mask that is `crop` (bool (h,w)) at
    (r0, c0) and 0 elsewhere, equal to pycocotools' encode of the full mask, in time of the
    crop's size rather than the image's: the crop gets a zero row above and below that stands for
    the r0 and H - r0 - h zero pixels of its column, and each run's length is the sum of its cells'
    weights (column-major, as COCO counts)."""
    from pycocotools import mask as mask_utils

    h, w = image_hw
    rows, cols = crop.shape
    if rows == 0 or cols == 0:
        runs = [h * w]
    else:
        cells = np.zeros((rows + 2, cols), dtype=np.uint8)
        cells[1:-1] = crop
        weights = np.ones((rows + 2, cols), dtype=np.int64)
        weights[0], weights[-1] = r0, h - r0 - rows
        cells, weights = cells.ravel(order="F"), weights.ravel(order="F")
        keep = weights > 0  # a zero-weight pad would split a run that is contiguous in the image
        cells, weights = cells[keep], weights[keep]
        starts = np.concatenate([[0], np.flatnonzero(cells[1:] != cells[:-1]) + 1])
        runs = np.add.reduceat(weights, starts).tolist()
        if cells[0]:
            runs.insert(0, 0)  # counts start with a (possibly empty) run of zeros
        runs[0] += c0 * h
        tail = (w - c0 - cols) * h
        if tail:
            if len(runs) % 2:  # the last run is zeros
                runs[-1] += tail
            else:
                runs.append(tail)
    rle = mask_utils.frPyObjects({"size": [h, w], "counts": runs}, h, w)
    return {"size": [int(h), int(w)], "counts": rle["counts"].decode("ascii")}


def to_results(det, image_id: int, categories: list[dict]) -> list[dict]:
    """COCO results of one image: bbox [x, y, w, h], RLE segmentation, keypoints [x, y, score] * k
    where k = the category's keypoint count (the network's extra slots dropped)."""
    out = []
    for i in range(len(det)):
        cat = categories[int(det.class_idx[i])]
        x1, y1, x2, y2 = (float(v) for v in det.boxes_xyxy[i])
        r = {"image_id": int(image_id), "category_id": int(cat["id"]), "score": round(float(det.scores[i]), 5),
             "bbox": [round(x1, 3), round(y1, 3), round(x2 - x1, 3), round(y2 - y1, 3)]}
        if det.has_masks:
            r0, c0, crop = det.mask_crops[i]
            r["segmentation"] = rle_from_crop(crop, r0, c0, det.image_hw)
        k = min(len(cat.get("keypoints", [])), det.kpts.shape[1])
        if k:
            kp = det.kpts[i, :k]
            r["keypoints"] = [round(float(v), 3 if j % 3 < 2 else 5) for j, v in enumerate(kp.reshape(-1))]
        out.append(r)
    return out


def summarize(timings: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per phase (and total): mean, p50, p90 over images, ms."""
    out = {}
    phases = [p for p in (*PHASES, "total") if timings and p in timings[0]]
    for p in phases:
        v = np.array([t[p] for t in timings], dtype=np.float64)
        out[p] = {"mean": round(float(v.mean()), 3), "p50": round(float(np.percentile(v, 50)), 3),
                  "p90": round(float(np.percentile(v, 90)), 3)}
    return out


# ---------------------------------------------------------------------------------------------
# overlays


def overlay(rgb: np.ndarray, det, categories: list[dict]) -> np.ndarray:
    """Annotated copy (H,W,3) uint8 RGB: masks tinted, boxes, class and score, keypoints (green
    score >= 0.5, orange below) joined by the category's skeleton."""
    import colorsys

    import cv2

    img = rgb.astype(np.float32)
    colors = [np.array(colorsys.hsv_to_rgb((i * 0.618) % 1.0, 0.85, 1.0)) * 255 for i in range(len(det))]
    for i in range(len(det) if det.has_masks else 0):
        r0, c0, crop = det.mask_crops[i]
        region = img[r0:r0 + crop.shape[0], c0:c0 + crop.shape[1]]
        region[crop] = region[crop] * 0.55 + colors[i] * 0.45
    img = np.clip(img, 0, 255).astype(np.uint8)
    for i in range(len(det)):
        color = tuple(int(c) for c in colors[i])
        x1, y1, x2, y2 = det.boxes_xyxy[i]
        # COCO continuous corners -> the pixels cv2 draws through
        cv2.rectangle(img, (int(round(x1)), int(round(y1))), (int(round(x2)) - 1, int(round(y2)) - 1), color, 1)
        cat = categories[int(det.class_idx[i])]
        cv2.putText(img, f"{cat['name']} {det.scores[i]:.2f}", (int(x1), max(int(y1) - 3, 8)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, color, 1, cv2.LINE_AA)
        k = min(len(cat.get("keypoints", [])), det.kpts.shape[1])
        kp = det.kpts[i, :k]
        px = [(int(round(x - 0.5)), int(round(y - 0.5))) for x, y, _ in kp]
        for a, b in cat.get("skeleton", []):
            if 1 <= a <= k and 1 <= b <= k and kp[a - 1, 2] >= 0.5 and kp[b - 1, 2] >= 0.5:
                cv2.line(img, px[a - 1], px[b - 1], (200, 200, 255), 1, cv2.LINE_AA)
        for (u, v), s in zip(px, kp[:, 2]):
            cv2.circle(img, (u, v), 3, (0, 230, 0) if s >= 0.5 else (255, 150, 0), -1, cv2.LINE_AA)
    return img


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise StageError(f"cannot encode overlay {path.name} as PNG")
    path.write_bytes(buf.tobytes())


# ---------------------------------------------------------------------------------------------
# files


@dataclasses.dataclass
class Report:
    out: Path
    num_images: int
    num_detections: int
    timings: list[dict]  # per image: image_id, file_name, detections, and ms per phase
    summary: dict[str, dict[str, float]]
    model_kind: str
    device: str
    warnings: list[str]


def _category_warnings(coco: dict | None, categories: list[dict]) -> list[str]:
    if not coco:
        return []
    names = {c["id"]: c["name"] for c in coco["categories"]}
    bad = [f"{c['id']} ({c['name']} in the model, {names.get(c['id'], 'absent')} in the dataset)"
           for c in categories if names.get(c["id"]) != c["name"]]
    return [f"category ids that do not match the dataset's: {', '.join(bad)}"] if bad else []


def run(model_path: str | Path, input_path: str | Path | None, out: str | Path, params: Params,
        device: str = "cpu", progress: Callable[[int, int], None] | None = None,
        on_image: Callable[[dict], None] | None = None, overlays: str | Path | None = None,
        seed: int | None = 0) -> Report | Path:
    """Predict INPUT with MODEL into the COCO results file `out` (+ `<out>.meta.json`), with
    optional overlay PNGs in the folder `overlays` (`NNNNNN.png` by image id, and meta.json).
    With params.export == "onnx": write MODEL as ONNX to `out` instead (no INPUT) and return the path.
    Nothing is written unless every image succeeds."""
    out = Path(out)
    if params.export == "onnx":
        if input_path is not None:
            raise InputError("--export onnx converts MODEL and takes no INPUT", field="INPUT")
        return export_onnx(model_path, out, params, seed=seed)
    if input_path is None:
        raise InputError("expected an INPUT image, image folder or dataset folder", field="INPUT")
    if out.is_dir():
        raise InputError("output is a folder; expected a predictions .json file", file=out, field="--out")
    model = load_model(model_path, device, params.input_size)
    records, coco = list_images(input_path)
    warnings = _category_warnings(coco, model.categories)
    results: list[dict] = []
    timings: list[dict] = []
    images_meta: list[dict] = []
    bs = params.batch_size if model.max_batch is None else min(params.batch_size, model.max_batch)
    with contextlib.ExitStack() as stack:
        ov_dir = stack.enter_context(atomic_dir(overlays)) if overlays is not None else None
        for start in range(0, len(records), bs):
            chunk = records[start:start + bs]
            rgbs, t_read = [], []
            for i, rec in enumerate(chunk):
                t0 = time.perf_counter()
                rgb = read_image(rec.path)
                t_read.append(1e3 * (time.perf_counter() - t0))
                h, w = rgb.shape[:2]
                if rec.width is not None and (rec.width, rec.height) != (w, h):
                    raise InputError(f"image is {w}x{h} px but coco.json says {rec.width}x{rec.height}",
                                     file=rec.path, field=f"images[{start + i}].width")
                rgbs.append(rgb)
            dets, times = compute(model, rgbs, params)
            for rec, rgb, det, t, tr in zip(chunk, rgbs, dets, times, t_read):
                t0 = time.perf_counter()
                results.extend(to_results(det, rec.id, model.categories))
                t = {"read": tr, **t, "encode": 1e3 * (time.perf_counter() - t0)}
                t["total"] = sum(t[p] for p in PHASES)
                rec_t = {"image_id": rec.id, "file_name": rec.file_name, "detections": len(det),
                         **{k: round(v, 3) for k, v in t.items()}}
                timings.append(rec_t)
                h, w = rgb.shape[:2]
                images_meta.append({"id": rec.id, "file_name": rec.file_name, "width": w, "height": h,
                                    "detections": len(det)})
                if ov_dir is not None:
                    _write_png(ov_dir / f"{rec.id:06d}.png", overlay(rgb, det, model.categories))
                if on_image:
                    on_image(rec_t)
            if progress:
                progress(start + len(chunk), len(records))
        summary = summarize(timings)
        inputs = [Path(model_path), Path(input_path)]
        meta = make_meta(STAGE, params_mod.to_dict(params), seed, inputs, {
            "model": {"file": Path(model_path).name, "format": model.kind, "input_size": model.input_size,
                      "config": model.config.to_dict(), "device": model.device},
            "images": images_meta, "categories": model.categories,
            "timing_ms": {"summary": summary, "per_image": timings},
            "warnings": warnings})
        if ov_dir is not None:
            write_json(ov_dir / "meta.json", make_meta(STAGE, params_mod.to_dict(params), seed, inputs, {
                "overlays": [{"image_id": r["id"], "file_name": r["file_name"], "overlay": f"{r['id']:06d}.png"}
                             for r in images_meta]}))
        predictions_fmt.save(out, results, meta)
    return Report(out, len(records), len(results), timings, summary, model.kind, model.device, warnings)


# ---------------------------------------------------------------------------------------------
# ONNX export


def onnx_metadata(ckpt) -> dict:
    """What `_onnx_model` needs besides the graph: the checkpoint minus its weights."""
    return {"schema": ONNX_SCHEMA, "schema_version": ONNX_SCHEMA_VERSION, "config": ckpt.config.to_dict(),
            "categories": ckpt.categories, "input_size": int(ckpt.input_size), "kpt_perms": ckpt.kpt_perms,
            "normalisation": dict(ckpt.normalisation),
            "outputs": {"pred": "(B, A, 4 + C + 3K + nm): box xyxy px, class scores, keypoints (x px, y px, vis) * K, "
                                "mask coefficients", "proto": "(B, nm, S/4, S/4) mask prototypes"}}


@contextlib.contextmanager
def _quiet_exporter():
    """The exporter logs that torchvision is absent (its ops are not used here) and warns about
    deprecations inside torch: noise for a user, so both are silenced for the export only."""
    import logging
    import warnings

    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def export_onnx(model_path: str | Path, out: str | Path, params: Params, seed: int | None = 0,
                check: bool = True) -> Path:
    """Write the checkpoint's ExportModule as ONNX (dynamic batch axis, fixed S x S input, S =
    params.input_size or the checkpoint's) with the metadata in metadata_props["binpick"],
    atomically, and `<out>.meta.json`. With `check`, onnxruntime and PyTorch must agree on a test
    input (StageError otherwise).

    Exporter (params.onnx_exporter): torch 2.13 still has the TorchScript exporter
    (dynamo=False; deprecated, warns that it will be removed): it is about 2.5x faster to export
    and gives the smaller graph, so `auto` tries it first and falls back to the torch.export-based
    one (dynamo=True, onnxscript) when it fails or is gone. Both pass the parity check."""
    import onnx
    import torch

    from binpick_cli.models.net import ExportModule

    model_path, out = Path(model_path), Path(out)
    if model_path.suffix.lower() == ".onnx":
        raise InputError("already an ONNX model; --export onnx converts a checkpoint (.pt)", file=model_path)
    if out.suffix.lower() != ".onnx":
        raise InputError("expected an output file name ending in .onnx", file=out, field="--out")
    ckpt = checkpoint_fmt.load(model_path)
    if params.input_size:
        ckpt = dataclasses.replace(ckpt, input_size=params.input_size)
    module = ExportModule(checkpoint_fmt.build_model(ckpt, model_path)).eval()
    size, cin = ckpt.input_size, ckpt.config.in_channels
    # batch 2, so that no exporter specialises the batch axis to 1
    x = torch.rand((2, cin, size, size), generator=torch.Generator().manual_seed(0))
    routes = ("torchscript", "dynamo") if params.onnx_exporter == "auto" else (params.onnx_exporter,)
    failures = []
    for route in routes:
        try:
            proto = _export_torchscript(module, x) if route == "torchscript" else _export_dynamo(module, x)
            break
        except Exception as e:  # the exporters raise many types; any of them means this route failed
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            failures.append(f"{route}: {type(e).__name__}: {first}")
    else:
        raise StageError(f"ONNX export failed ({'; '.join(failures)})")
    entry = proto.metadata_props.add()
    entry.key, entry.value = ONNX_META_KEY, json.dumps(onnx_metadata(ckpt), separators=(",", ":"))
    proto.producer_name = "binpick"
    data = proto.SerializeToString()
    onnx.checker.check_model(onnx.load_from_string(data))
    diff = None
    if check:
        diff = _parity(module, data, x)
    with atomic_file(out, "wb") as fh:
        fh.write(data)
    write_json(predictions_fmt.meta_path(out), make_meta(STAGE, params_mod.to_dict(params), seed, [model_path], {
        "onnx": {"opset": ONNX_OPSETS[route], "exporter": f"{route} (torch.onnx.export(dynamo={route == 'dynamo'}), "
                                                           f"torch {torch.__version__})",
                 "input": ["batch", cin, size, size], "outputs": ["pred", "proto"],
                 "check_max_abs_diff": diff}}))
    return out


def _export_torchscript(module, x):
    import onnx
    import torch

    buf = io.BytesIO()
    with _quiet_exporter():
        torch.onnx.export(module, (x,), buf, dynamo=False, opset_version=ONNX_OPSETS["torchscript"],
                          input_names=["images"], output_names=["pred", "proto"],
                          dynamic_axes={"images": {0: "batch"}, "pred": {0: "batch"}, "proto": {0: "batch"}})
    return onnx.load_from_string(buf.getvalue())


def _export_dynamo(module, x):
    import torch

    batch = torch.export.Dim("batch", min=1, max=1024)
    # its progress lines go to stdout, which carries data, so they are captured
    with contextlib.redirect_stdout(io.StringIO()), _quiet_exporter():
        program = torch.onnx.export(module, (x,), None, dynamo=True, opset_version=ONNX_OPSETS["dynamo"],
                                    input_names=["images"], output_names=["pred", "proto"],
                                    dynamic_shapes=({0: batch},), optimize=True, verbose=False)
    return program.model_proto


def _parity(module, data: bytes, x) -> dict[str, float]:
    """Max |onnxruntime - PyTorch| of pred and proto on x, absolute and relative to each output
    column's magnitude; StageError beyond 1e-3 relative."""
    import onnxruntime as ort
    import torch

    sess = ort.InferenceSession(data, _session_options(), providers=["CPUExecutionProvider"])
    pred_o, proto_o = sess.run(["pred", "proto"], {"images": x.numpy()})
    with torch.inference_mode():
        pred_t, proto_t = (t.numpy() for t in module(x))
    if pred_o.shape != pred_t.shape or proto_o.shape != proto_t.shape:
        raise StageError(f"ONNX export check: shapes {pred_o.shape}, {proto_o.shape} differ from PyTorch's "
                         f"{pred_t.shape}, {proto_t.shape}")
    def rel(a: np.ndarray, b: np.ndarray) -> float:
        # per output column, relative to that column's magnitude (keypoints of an untrained net
        # reach thousands of px, class scores stay below 1)
        if not b.size:
            return 0.0
        ax = tuple(range(b.ndim - 1)) if b.ndim == 3 else None
        scale = np.maximum(np.abs(b).max(axis=ax), 1.0)
        return float((np.abs(a - b).max(axis=ax) / scale).max())

    diff = {"pred": float(np.abs(pred_o - pred_t).max()), "pred_rel": rel(pred_o, pred_t),
            "proto": float(np.abs(proto_o - proto_t).max()) if proto_t.size else 0.0,
            "proto_rel": rel(proto_o, proto_t)}
    if diff["pred_rel"] > 1e-3 or diff["proto_rel"] > 1e-3:
        raise StageError(f"ONNX export check: onnxruntime differs from PyTorch by {diff['pred_rel']:.3g} "
                         f"(pred), {diff['proto_rel']:.3g} (proto), relative")
    return diff
