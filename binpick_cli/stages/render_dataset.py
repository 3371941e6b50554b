"""render-dataset: synthetic bin scenes with exact, consistent ground truth.

Per scene: a pybullet world (DIRECT) with a bin, N parts dropped and settled, a camera sampled
above the bin, then one frame (or a pick-one-and-resettle sequence of frames) rendered with the
CPU TinyRenderer: RGB, metric depth (clean and sensor-like), instance segmentation, and per
instance pose, visible mask, visible fraction, box, class and keypoints. Scenes are independent
(their own world and their own seed from (seed, scene index)), so shards and worker processes
give exactly the frames of a single run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from binpick_cli import params as params_mod
from binpick_cli.errors import InputError, StageError
from binpick_cli.formats import bin as bin_fmt
from binpick_cli.formats import camera as camera_fmt
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import object_model
from binpick_cli.formats.atomic import atomic_dir, write_json
from binpick_cli.formats.provenance import make_meta
from binpick_cli.geometry import camera as cam_geom
from binpick_cli.geometry import rotations, transforms

STAGE = "render-dataset"
MAX_OBJECTS_PER_SCENE = 999  # annotation ids are image_id * 1000 + row + 1


@dataclasses.dataclass(frozen=True)
class Params:
    objects: tuple[str, ...] = ("usb_pack",)
    object_weights: tuple[float, ...] = ()
    num_images: int = 8
    min_objects: int = 8
    max_objects: int = 20
    sequence_length: int = 1
    bin_size_m: tuple[float, float, float] = (0.40, 0.30, 0.15)
    bin_wall_thickness_m: float = 0.01
    max_fill_fraction: float = 0.3
    camera: str = "realsense_d435_640x480"
    K: tuple[float, ...] = ()
    image_width_px: int = 0
    image_height_px: int = 0
    camera_height_m: tuple[float, float] = (0.35, 0.75)
    camera_tilt_deg: tuple[float, float] = (0.0, 15.0)
    camera_roll_deg: tuple[float, float] = (-180.0, 180.0)
    camera_target_jitter_m: float = 0.03
    near_m: float = 0.05
    far_m: float = 3.0
    dr_fraction: float = 0.5
    exposure_gain: tuple[float, float] = (0.75, 1.25)
    rgb_noise_std: tuple[float, float] = (0.0, 0.03)
    blur_prob: float = 0.3
    blur_sigma_px: tuple[float, float] = (0.4, 1.2)
    depth_noise_base_std_m: float = 0.001
    depth_noise_quad_std_per_m: float = 0.0025
    depth_quantization_m: float = 0.001
    depth_edge_threshold_m: float = 0.01
    depth_edge_dropout_prob: float = 0.5
    depth_grazing_deg: float = 78.0
    depth_missing_prob: float = 0.005
    min_visib_fract: float = 0.1
    low_visibility: str = "crowd"
    kpt_occlusion_tol_m: float = 0.004
    physics_hz: float = 240.0
    settle_max_s: float = 3.0
    preview_images: int = 4
    compress_frames: bool = False
    workers: int = 0

    def __post_init__(self) -> None:
        def bad(field: str, msg: str) -> None:
            raise ValueError(f"{field}: {msg}")

        if not self.objects:
            bad("objects", "expected at least one object name or folder")
        if self.object_weights and (len(self.object_weights) != len(self.objects)
                                    or min(self.object_weights) < 0 or sum(self.object_weights) <= 0):
            bad("object_weights", f"expected {len(self.objects)} non-negative weights with a positive sum (or none)")
        if self.num_images < 1:
            bad("num_images", "expected >= 1")
        if not 1 <= self.min_objects <= self.max_objects:
            bad("min_objects", "expected 1 <= min_objects <= max_objects")
        if self.max_objects > MAX_OBJECTS_PER_SCENE:
            bad("max_objects", f"expected <= {MAX_OBJECTS_PER_SCENE}")
        if self.sequence_length < 1:
            bad("sequence_length", "expected >= 1")
        if min(self.bin_size_m) <= 0 or self.bin_wall_thickness_m <= 0:
            bad("bin_size_m", "expected positive sizes in metres")
        if len(self.K) not in (0, 4, 9):
            bad("K", "expected [] (preset), [fx, fy, cx, cy] or 9 row-major values")
        if self.image_width_px < 0 or self.image_height_px < 0:
            bad("image_width_px", "expected 0 (preset size) or a positive size")
        for name in ("camera_height_m", "camera_tilt_deg", "camera_roll_deg", "exposure_gain", "rgb_noise_std",
                     "blur_sigma_px"):
            lo, hi = getattr(self, name)
            if lo > hi:
                bad(name, f"expected [low, high] with low <= high, got [{lo}, {hi}]")
        if self.camera_height_m[0] <= self.near_m:
            bad("camera_height_m", f"expected heights above near_m ({self.near_m})")
        if not (0 <= self.camera_tilt_deg[0] and self.camera_tilt_deg[1] < 80):
            bad("camera_tilt_deg", "expected tilts within [0, 80) degrees")
        if not 0 < self.near_m < self.far_m:
            bad("near_m", "expected 0 < near_m < far_m")
        for name in ("dr_fraction", "blur_prob", "depth_edge_dropout_prob", "depth_missing_prob", "min_visib_fract",
                     "max_fill_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                bad(name, "expected a value in [0, 1]")
        if self.low_visibility not in ("crowd", "keep"):
            bad("low_visibility", "expected 'crowd' (iscrowd=1, ignored by COCO evaluation) or 'keep'")
        if self.physics_hz < 60 or self.settle_max_s <= 0:
            bad("physics_hz", "expected physics_hz >= 60 and settle_max_s > 0")
        if self.workers < 0:
            bad("workers", "expected 0 (one per CPU core) or a positive count")


@dataclasses.dataclass
class RenderedFrame:
    """One frame in memory: the npz content, the RGB image, and its COCO records."""

    image_id: int
    rgb: np.ndarray  # (H,W,3) uint8
    frame: dataset_fmt.Frame
    image: dict
    annotations: list[dict]


@dataclasses.dataclass
class Setup:
    """Everything loaded and checked once per run: models, camera, categories."""

    models: list[object_model.ObjectModel]
    camera: camera_fmt.Camera
    K: np.ndarray
    width_px: int
    height_px: int
    categories: list[dict]
    cat_ids: dict[tuple[int, int], int]
    weights: np.ndarray


def load_setup(params: Params) -> Setup:
    """Load object models and the camera, and check that the requested counts fit the bin."""
    from binpick_cli.render import annotate, scene

    models = [object_model.load(o) for o in params.objects]
    names = [m.name for m in models]
    if len(set(names)) != len(names):
        raise InputError(f"two object models share a name ({names})", field="objects")
    cam = camera_fmt.load(params.camera)
    w = params.image_width_px or cam.width_px
    h = params.image_height_px or cam.height_px
    if params.K:
        K = np.asarray(params.K, dtype=np.float64)
        K = cam_geom.make_K(*K) if K.size == 4 else K.reshape(3, 3)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise InputError("expected fx, fy > 0 and last row [0, 0, 1]", field="K")
    else:
        K = cam_geom.scale_K(cam.K, w / cam.width_px, h / cam.height_px)
    lx, ly, lz = params.bin_size_m
    bin_volume = lx * ly * lz
    for m in models:
        if np.sort(m.extent_m)[-1] > max(lx, ly) or np.sort(m.extent_m)[-2] > min(lx, ly):
            raise InputError(f"object {m.name} ({np.round(m.extent_m, 3).tolist()} m) does not fit the bin "
                             f"({list(params.bin_size_m)} m)", field="bin_size_m")
    weights = np.asarray(params.object_weights or [1.0] * len(models), dtype=np.float64)
    weights = weights / weights.sum()
    # expected part volume under the mixing weights: a bin is judged by the pile it gets on average
    volume = float(sum(wi * scene.mesh_centroid_volume(m.vertices_m, m.faces)[1] for wi, m in zip(weights, models)))
    if params.max_objects * volume > params.max_fill_fraction * bin_volume:
        fit = int(params.max_fill_fraction * bin_volume / volume)
        raise InputError(f"{params.max_objects} parts of {volume * 1e6:.0f} cm^3 on average do not fit a "
                         f"{bin_volume * 1e6:.0f} cm^3 bin filled to {params.max_fill_fraction:.0%}; at most {fit} fit",
                         field="max_objects")
    cats, cat_ids = annotate.categories(models)
    return Setup(models, cam, K, w, h, cats, cat_ids, weights)


def num_scenes(params: Params) -> int:
    return math.ceil(params.num_images / params.sequence_length)


def scene_style(scene_index: int, dr_fraction: float) -> str:
    """'dr' or 'photoreal', spread evenly so any prefix of scenes keeps the requested ratio."""
    return "dr" if math.floor((scene_index + 1) * dr_fraction) > math.floor(scene_index * dr_fraction) else "photoreal"


def sample_camera(params: Params, floor_z: float, rng: np.random.Generator) -> np.ndarray:
    """T_world_from_cam (4,4) of a camera above the bin, looking at the bin floor near its centre."""
    height = rng.uniform(*params.camera_height_m)
    tilt = np.deg2rad(rng.uniform(*params.camera_tilt_deg))
    azim = rng.uniform(0, 2 * np.pi)
    target = np.array([*rng.uniform(-params.camera_target_jitter_m, params.camera_target_jitter_m, 2), floor_z])
    eye = target + height * np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    roll = np.deg2rad(rng.uniform(*params.camera_roll_deg))
    up = np.array([np.cos(roll), np.sin(roll), 0.0])  # image "up" direction projected on the floor
    R = rotations.look_at_matrix(eye, target, up)
    return transforms.make_T(R, eye)


def depth_noise(params: Params, cam: camera_fmt.Camera):
    from binpick_cli.render.sensor import DepthNoise

    return DepthNoise(params.depth_noise_base_std_m, params.depth_noise_quad_std_per_m, params.depth_quantization_m,
                      params.depth_edge_threshold_m, params.depth_edge_dropout_prob, params.depth_grazing_deg,
                      params.depth_missing_prob, cam.depth_min_m, cam.depth_max_m)


def _appearance(world, setup: Setup, style: str, rng: np.random.Generator, tex_dir: Path) -> None:
    from binpick_cli.render import appearance

    bin_ids = [v for k, v in world.static_ids.items() if k != "floor"]
    if style == "photoreal":
        bin_rgb = appearance.BIN_COLORS[rng.integers(len(appearance.BIN_COLORS))]
        floor_rgb = appearance.FLOOR_COLORS[rng.integers(len(appearance.FLOOR_COLORS))]
        for bid in bin_ids:
            world.set_color(bid, [*bin_rgb, 1])
        world.set_color(world.static_ids["floor"], [*floor_rgb, 1])
    else:
        textures = []
        for k in range(4):  # bin, floor and two for the parts
            path = tex_dir / f"dr_{k}.png"
            appearance.procedural_texture(path, rng)
            textures.append(world.load_texture(path))
        bin_tex = textures[0] if rng.random() < 0.6 else None
        for bid in bin_ids:
            world.set_color(bid, [*appearance.random_color(rng), 1], bin_tex)
        world.set_color(world.static_ids["floor"], [*appearance.random_color(rng), 1],
                        textures[1] if rng.random() < 0.6 else None)
    for body in world.bodies:
        model = setup.models[body.model_index]
        if model.texture_file is not None:
            # the model's texture is what tells its classes apart: DR only tints it
            tint = [1, 1, 1] if style == "photoreal" else list(0.6 + 0.4 * np.array(appearance.random_color(rng)))
            world.set_color(body.body_id, [*tint, 1], world.load_texture(model.texture_file))
        elif style == "photoreal":
            jitter = rng.uniform(0.92, 1.05, 3)
            world.set_color(body.body_id, [*np.clip(np.array(model.color_rgb) * jitter, 0, 1), 1])
        else:
            pick = rng.integers(3)  # texture 2, texture 3 or plain
            world.set_color(body.body_id, [*appearance.random_color(rng), 1], textures[2 + pick] if pick < 2 else None)


@dataclasses.dataclass
class SceneState:
    """A settled scene ready to render: its world, random stream, style, camera and light."""

    world: object  # render.scene.BinWorld
    rng: np.random.Generator
    style: str
    T_world_from_cam: np.ndarray
    light: dict
    settle_s: float
    escaped: int


@contextlib.contextmanager
def build_scene(params: Params, setup: Setup, scene_index: int, seed: int, work_dir: Path) -> Iterator[SceneState]:
    """Drop and settle the parts of scene `scene_index`, dress it and place the camera."""
    from binpick_cli.render import appearance
    from binpick_cli.render.scene import BinWorld

    rng = np.random.default_rng([seed, scene_index])
    style = scene_style(scene_index, params.dr_fraction)
    n_parts = int(rng.integers(params.min_objects, params.max_objects + 1))
    model_indices = [int(i) for i in rng.choice(len(setup.models), size=n_parts, p=setup.weights)]
    tex_dir = work_dir / f"scene_{scene_index}"
    tex_dir.mkdir(parents=True, exist_ok=True)
    try:
        with BinWorld(params.bin_size_m, params.bin_wall_thickness_m, params.physics_hz, work_dir / "meshes") as world:
            world.drop(setup.models, model_indices, rng)
            settle_s = world.settle(params.settle_max_s)
            escaped = world.remove_escaped()
            _appearance(world, setup, style, rng, tex_dir)
            T_world_from_cam = sample_camera(params, world.bin_floor_z, rng)
            light = appearance.sample_light(style, rng)
            yield SceneState(world, rng, style, T_world_from_cam, light, settle_s, escaped)
    finally:
        shutil.rmtree(tex_dir, ignore_errors=True)


@dataclasses.dataclass
class CleanFrame:
    """A frame as rendered and annotated, before sensor effects: exact RGB and depth."""

    image_id: int
    rgb: np.ndarray  # (H,W,3) uint8
    depth_clean_m: np.ndarray  # (H,W) float32
    inst_mask: np.ndarray  # (H,W) uint16
    T_world_from_cam: np.ndarray
    arrays: dict
    image: dict
    annotations: list[dict]


def render_scene(params: Params, setup: Setup, scene_index: int, seed: int, work_dir: Path) -> Iterator[CleanFrame]:
    """The clean, annotated frames of one scene, in sequence order (a generator: the world stays
    alive between frames of a pick-one-and-resettle sequence)."""
    from binpick_cli.render import annotate

    first = scene_index * params.sequence_length
    frame_ids = list(range(first, min(first + params.sequence_length, params.num_images)))
    with build_scene(params, setup, scene_index, seed, work_dir) as sc:
        world = sc.world
        settle_s, escaped = sc.settle_s, sc.escaped
        T_cam_from_world = transforms.invert(sc.T_world_from_cam)
        for step, image_id in enumerate(frame_ids):
            if step > 0:
                top = world.topmost()
                if top is not None:
                    world.remove(top)
                settle_s = world.settle(params.settle_max_s)
                escaped += world.remove_escaped()
            rgb, depth_clean, body_seg = world.render(setup.K, sc.T_world_from_cam, setup.width_px, setup.height_px,
                                                      params.near_m, params.far_m, sc.light)
            instances = [annotate.Instance(b.model_index, T_cam_from_world @ world.T_world_from_obj(b))
                         for b in world.bodies]
            inst_mask = world.instance_mask(body_seg)
            # annotation is Python-heavy, so it stays on this thread: pybullet's calls hold the GIL,
            # and a second thread only gains on GIL-free work (OpenCV, large numpy operations)
            arrays, anns = annotate.annotate(setup.models, setup.cat_ids, instances, inst_mask, depth_clean, setup.K,
                                             image_id, params.min_visib_fract, params.low_visibility,
                                             params.kpt_occlusion_tol_m)
            image = {"id": image_id, "file_name": f"rgb/{image_id:06d}.png", "width": setup.width_px,
                     "height": setup.height_px, "frame_file": f"frames/{image_id:06d}.npz",
                     "camera": setup.camera.name, "K": setup.K.tolist(),
                     "T_world_from_cam": sc.T_world_from_cam.tolist(), "style": sc.style, "scene_index": scene_index,
                     "sequence_step": step, "num_parts": len(world.bodies), "parts_escaped": escaped,
                     "settle_time_s": round(settle_s, 4)}
            yield CleanFrame(image_id, rgb, depth_clean, inst_mask, sc.T_world_from_cam, arrays, image, anns)


def finish_frame(params: Params, setup: Setup, clean: CleanFrame, seed: int) -> RenderedFrame:
    """Sensor effects on a clean frame: depth noise and dropouts, exposure, blur, image noise.

    Seeded by (seed, image id) alone, so it may run on any thread or process in any order."""
    from binpick_cli.render import sensor

    rng = np.random.default_rng([seed, clean.image_id, 1])
    depth_noisy = sensor.noisy_depth(clean.depth_clean_m, setup.K, depth_noise(params, setup.camera), rng)
    blur = rng.uniform(*params.blur_sigma_px) if rng.random() < params.blur_prob else 0.0
    rgb = sensor.apply_rgb_effects(clean.rgb, rng.uniform(*params.exposure_gain), rng.uniform(*params.rgb_noise_std),
                                   blur, rng)
    frame = dataset_fmt.Frame(depth_m=depth_noisy, depth_clean_m=clean.depth_clean_m, inst_mask=clean.inst_mask,
                              K=setup.K, T_world_from_cam=clean.T_world_from_cam, **clean.arrays)
    return RenderedFrame(clean.image_id, rgb, frame, clean.image, clean.annotations)


def compute_scene(params: Params, setup: Setup, scene_index: int, seed: int, work_dir: Path) -> list[RenderedFrame]:
    """Render the frames of one scene (pure up to pybullet's need for texture files in work_dir)."""
    return [finish_frame(params, setup, c, seed) for c in render_scene(params, setup, scene_index, seed, work_dir)]


def compute(params: Params, seed: int = 0, scene_indices: list[int] | None = None) -> Iterator[RenderedFrame]:
    """Render in memory, in this process: the frames of `scene_indices` (default: all scenes)."""
    setup = load_setup(params)
    with tempfile.TemporaryDirectory(prefix="binpick-render-") as tmp:
        for s in (range(num_scenes(params)) if scene_indices is None else scene_indices):
            yield from compute_scene(params, setup, s, seed, Path(tmp))


# -- files -------------------------------------------------------------------------------------------
def encode(rf: RenderedFrame, categories: dict[int, dict], preview: bool, compress_frames: bool = False) -> dict[str, bytes]:
    """Files of one frame as {relative path: bytes}: rgb PNG, npz, optional preview PNG."""
    import cv2

    from binpick_cli.render.preview import overlay

    # Huffman-only PNG with the "up" filter: noisy renders compress as well as with zlib's defaults,
    # 2-3x faster
    fast = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
            cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]

    def png(rgb: np.ndarray) -> bytes:
        ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), fast)
        if not ok:
            raise StageError(f"OpenCV could not encode image {rf.image_id} as PNG")
        return data.tobytes()

    files = {rf.image["file_name"]: png(rf.rgb)}
    buf = io.BytesIO()
    dataset_fmt.save_frame(buf, rf.frame, compress=compress_frames)
    files[rf.image["frame_file"]] = buf.getvalue()
    if preview:
        img = overlay(rf.rgb, rf.frame.inst_mask, rf.frame.K, rf.annotations, rf.frame.T_cam_from_obj, categories)
        files[f"preview/{rf.image_id:06d}.png"] = png(img)
    return files


_WORKER: dict = {}


def _init_worker(setup: Setup, in_pool: bool = False) -> None:
    # the loaded setup travels pickled, so workers need not import open3d to read meshes again
    _WORKER["setup"] = setup
    if in_pool:
        import signal

        # Ctrl-C reaches the whole process group: the parent alone unwinds and ends the pool
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool_ignoring_sigint(ctx, workers: int, setup: Setup):
    """A pool whose workers ignore SIGINT from their first instruction: started while the parent
    ignores it, they inherit that through exec, so a Ctrl-C that reaches the process group while a
    worker is still importing cannot print its traceback; the parent's handler is back as soon as
    the workers exist (the initializer keeps them ignoring it)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return ctx.Pool(workers, initializer=_init_worker, initargs=(setup, True))
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return ctx.Pool(workers, initializer=_init_worker, initargs=(setup, True))
    finally:
        signal.signal(signal.SIGINT, previous)


def _encoded_frames(params: Params, setup: Setup, scene_indices: list[int], seed: int, work_dir: Path
                    ) -> Iterator[tuple[dict, list[dict], dict[str, bytes]]]:
    """(image record, annotations, files) of every frame of the scenes, in order.

    A second thread applies the sensor effects and encodes the files of a frame while this thread
    simulates, renders and annotates the next one: OpenCV and numpy release the GIL, and the
    physics loop hands it over between its many short pybullet calls."""
    from concurrent.futures import ThreadPoolExecutor

    cats = {c["id"]: c for c in setup.categories}

    def finish(clean: CleanFrame):
        rf = finish_frame(params, setup, clean, seed)
        return rf.image, rf.annotations, encode(rf, cats, rf.image_id < params.preview_images, params.compress_frames)

    pending = []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="binpick-encode") as pool:
        for s in scene_indices:
            for clean in render_scene(params, setup, s, seed, work_dir):
                pending.append(pool.submit(finish, clean))
                while len(pending) > 1 or (pending and pending[0].done()):  # at most one frame in flight
                    yield pending.pop(0).result()
        for fut in pending:
            yield fut.result()


def write_files(folder: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        path = folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def _scene_job(job: tuple) -> list[tuple[dict, list[dict], dict[str, bytes]]]:
    """Worker entry: render and encode one scene."""
    params, seed, scene_index, work_dir = job
    return list(_encoded_frames(params, _WORKER["setup"], [scene_index], seed, Path(work_dir)))


def provenance_params(params: Params) -> dict:
    """Resolved params for the sidecar, less those that cannot change the output (workers)."""
    return {k: v for k, v in params_mod.to_dict(params).items() if k != "workers"}


def shard_scenes(params: Params, shard: tuple[int, int] | None) -> list[int]:
    """Scene indices of shard (i, n), 1-based i: every n-th scene starting at i - 1."""
    if shard is None:
        return list(range(num_scenes(params)))
    i, n = shard
    if not (n >= 1 and 1 <= i <= n):
        raise InputError(f"expected I/N with 1 <= I <= N, got {i}/{n}", field="--shard")
    return list(range(i - 1, num_scenes(params), n))


def _model_files(m: object_model.ObjectModel) -> dict[str, Path]:
    """{object.yaml key: file} of a model's own files (the mesh may live outside its folder)."""
    files = {"mesh": m.mesh_file, "collision_mesh": m.collision_file, "texture": m.texture_file}
    return {k: v for k, v in files.items() if v is not None}


def _copy_models(setup: Setup, dst: Path) -> None:
    """objects/NAME/: object.yaml and its files side by side, so the copy loads on its own."""
    import yaml

    for m in setup.models:
        out = dst / "objects" / m.name
        out.mkdir(parents=True)
        doc = yaml.safe_load((m.folder / "object.yaml").read_text(encoding="utf-8"))
        for key, path in _model_files(m).items():
            name = {"mesh": "mesh", "collision_mesh": "collision", "texture": "texture"}[key] + path.suffix.lower()
            shutil.copyfile(path, out / name)
            doc[key] = name
        object_model.save_yaml(doc, out)


def run(out: str | Path, params: Params, seed: int = 0, shard: tuple[int, int] | None = None,
        progress: Callable[[int, int], None] | None = None) -> Path:
    """Render the dataset (or one shard of it) into folder `out`, atomically."""
    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"expected a non-negative integer, got {seed!r}", field="--seed")
    setup = load_setup(params)
    scenes = shard_scenes(params, shard)
    total = sum(len(range(s * params.sequence_length, min((s + 1) * params.sequence_length, params.num_images)))
                for s in scenes)
    workers = params.workers or (os.cpu_count() or 1)
    workers = max(1, min(workers, len(scenes)))
    coco = dataset_fmt.empty_coco(setup.categories, {"stage": STAGE, "shard": f"{shard[0]}/{shard[1]}" if shard else None})
    # the bin of every scene (render.scene.BinWorld: bin frame = world), for rank-grasps' collision checks
    coco["bin"] = bin_fmt.to_doc(bin_fmt.Bin(params.bin_size_m, params.bin_wall_thickness_m, "world", np.eye(4)))
    with atomic_dir(out) as tmp, tempfile.TemporaryDirectory(prefix="binpick-render-") as work:
        for sub in ("rgb", "frames"):
            (tmp / sub).mkdir()
        _copy_models(setup, tmp)
        done = 0

        def consume(results) -> None:
            nonlocal done
            for image, anns, files in results:
                write_files(tmp, files)
                coco["images"].append(image)
                coco["annotations"].extend(anns)
                done += 1
                if progress:
                    progress(done, total)

        if workers == 1:
            consume(_encoded_frames(params, setup, scenes, seed, Path(work)))
        else:
            import multiprocessing as mp

            # spawn, not fork: the parent may hold open3d / OpenMP threads that a fork would break
            with _pool_ignoring_sigint(mp.get_context("spawn"), workers, setup) as pool:
                for results in pool.imap(_scene_job, [(params, seed, s, work) for s in scenes]):
                    consume(results)
        coco["images"].sort(key=lambda im: im["id"])
        coco["annotations"].sort(key=lambda a: a["id"])
        dataset_fmt.save_coco(tmp / "coco.json", coco)
        inputs = [f for m in setup.models for f in (m.folder / "object.yaml", *_model_files(m).values())]
        cam_path = Path(params.camera)
        if not cam_path.is_file():
            cam_path = object_model.data_dir() / "cameras" / f"{params.camera}.yaml"
        inputs.append(cam_path)
        write_json(tmp / "meta.json", make_meta(STAGE, provenance_params(params), seed, inputs,
                                                {"shard": f"{shard[0]}/{shard[1]}" if shard else None,
                                                 "frames": total}))
    return Path(out)


def merge(shard_dirs: list[str | Path], out: str | Path) -> Path:
    """Reunite render-dataset shards into one dataset folder (same content as a single run)."""
    import json

    metas = []
    for d in shard_dirs:
        try:
            metas.append(json.loads((Path(d) / "meta.json").read_text()))
        except (OSError, json.JSONDecodeError):
            raise InputError("missing or unreadable meta.json (not a render-dataset shard?)", file=Path(d) / "meta.json") from None
    for d, m in zip(shard_dirs[1:], metas[1:]):
        for key in ("params", "seed", "inputs"):
            if m.get(key) != metas[0].get(key):
                raise InputError(f"{key} differ from the first shard's ({Path(shard_dirs[0]) / 'meta.json'})",
                                 file=Path(d) / "meta.json", field=key)
    shards = [m.get("shard") for m in metas]
    if shards != [None] or len(shard_dirs) != 1:
        try:
            parsed = [tuple(int(x) for x in str(s).split("/")) for s in shards]
        except ValueError:
            raise InputError(f"expected shards I/N, got {shards}", field="shard") from None
        n = {p[1] for p in parsed}
        if len(n) != 1 or sorted(p[0] for p in parsed) != list(range(1, next(iter(n)) + 1)):
            raise InputError(f"expected every shard 1/N ... N/N of one N exactly once, got {shards}", field="shard")
    meta = dict(metas[0])
    meta["shard"] = None
    meta["frames"] = sum(m.get("frames", 0) for m in metas)
    meta["merged_from"] = [m.get("shard") for m in metas]
    return dataset_fmt.merge(shard_dirs, out, meta)
