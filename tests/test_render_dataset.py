"""render-dataset ground truth, checked on rendered scenes against independent computations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import object_model
from binpick_cli.geometry import camera, transforms
from binpick_cli.stages import render_dataset as stage

SMALL = dict(objects=("usb_pack", "soap", "l_bracket"), num_images=4, sequence_length=2, min_objects=6,
             max_objects=9, image_width_px=320, image_height_px=240, workers=1, preview_images=1,
             camera_height_m=(0.35, 0.5))


def small_params(**kw) -> stage.Params:
    return stage.Params(**{**SMALL, **kw})


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("render") / "ds"
    stage.run(out, small_params(), seed=3)
    return out


def frames_and_coco(ds: Path):
    coco = dataset_fmt.load_coco(ds / "coco.json")
    frames = {im["id"]: dataset_fmt.load_frame(ds / im["frame_file"]) for im in coco["images"]}
    return coco, frames


def test_layout_and_counts(rendered):
    coco, frames = frames_and_coco(rendered)
    assert [im["id"] for im in coco["images"]] == [0, 1, 2, 3]
    for im in coco["images"]:
        assert (rendered / im["file_name"]).is_file()
        assert im["width"] == 320 and im["height"] == 240
    assert (rendered / "preview" / "000000.png").is_file()
    assert not (rendered / "preview" / "000001.png").exists()
    for name in ("usb_pack", "soap", "l_bracket"):
        assert object_model.load(rendered / "objects" / name).name == name
    meta = json.loads((rendered / "meta.json").read_text())
    assert meta["stage"] == "render-dataset" and meta["seed"] == 3
    assert meta["params"] == stage.provenance_params(small_params())
    assert "workers" not in meta["params"]  # execution detail: does not change a byte of output
    # every COCO annotation points at its npz row and inst_mask value, and the pose agrees
    for a in coco["annotations"]:
        f = frames[a["image_id"]]
        row = a["npz_row"]
        assert a["inst_mask_value"] == row + 1
        assert f.ann_ids[row] == a["id"]
        assert f.object_names[row] == a["object_name"]
        assert f.category_ids[row] == a["category_id"]
        np.testing.assert_array_equal(np.asarray(a["T_cam_from_obj"]), f.T_cam_from_obj[row])
    # instances without any visible pixel stay in the npz, flagged by ann_id -1
    for f in frames.values():
        assert np.all((f.ann_ids == -1) == (f.px_count_visib == 0))


def test_keypoints_are_projections(rendered):
    coco, frames = frames_and_coco(rendered)
    cats = {c["id"]: c for c in coco["categories"]}
    models = {m: object_model.load(m) for m in ("usb_pack", "soap", "l_bracket")}
    checked = 0
    for a in coco["annotations"]:
        f = frames[a["image_id"]]
        model = models[a["object_name"]]
        cls = next(c for c in model.classes if c.name == cats[a["category_id"]]["name"])
        T = f.T_cam_from_obj[a["npz_row"]]
        p = cls.keypoints_obj @ T[:3, :3].T + T[:3, 3]  # written out, not the library's projection
        z = p[:, 2]
        uv = np.stack([f.K[0, 0] * p[:, 0] / z + f.K[0, 2], f.K[1, 1] * p[:, 1] / z + f.K[1, 2]], axis=1)
        kp = np.asarray(a["keypoints"]).reshape(-1, 3)
        for (u, v), (x, y, flag), zz in zip(uv, kp, z):
            if flag > 0:
                # COCO continuous coordinates = OpenCV pixel coordinates + 0.5
                assert abs(x - 0.5 - u) < 0.01 and abs(y - 0.5 - v) < 0.01
                checked += 1
            else:
                inside = zz > 0 and -0.5 <= u < 319.5 and -0.5 <= v < 239.5
                assert not inside
        assert a["num_keypoints"] == int((kp[:, 2] > 0).sum())
    assert checked > 20


def test_clean_depth_lies_on_the_mesh(rendered):
    import open3d as o3d

    coco, frames = frames_and_coco(rendered)
    scenes = {}
    for name in ("usb_pack", "soap", "l_bracket"):
        m = object_model.load(name)
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor(m.vertices_m.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
        scenes[name] = sc
    worst, n_pts = 0.0, 0
    for f in frames.values():
        for row in range(len(f.object_names)):
            mask = f.inst_mask == row + 1
            if not mask.any():
                continue
            pts_cam, _ = camera.depth_to_points(f.K, f.depth_clean_m, mask)
            assert len(pts_cam) == mask.sum()  # every visible pixel has clean depth
            pts_obj = transforms.apply(transforms.invert(f.T_cam_from_obj[row]), pts_cam)
            d = scenes[str(f.object_names[row])].compute_distance(o3d.core.Tensor(pts_obj.astype(np.float32))).numpy()
            worst = max(worst, float(d.max()))
            n_pts += len(d)
    assert n_pts > 5000
    assert worst < 0.001, f"worst distance {worst * 1000:.3f} mm"


def test_boxes_areas_masks(rendered):
    from pycocotools import mask as mask_utils

    coco, frames = frames_and_coco(rendered)
    for a in coco["annotations"]:
        f = frames[a["image_id"]]
        mask = f.inst_mask == a["inst_mask_value"]
        rows, cols = np.nonzero(mask)
        assert a["bbox"] == [cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1]
        assert a["area"] == mask.sum() == f.px_count_visib[a["npz_row"]]
        rle = dict(a["segmentation"], counts=a["segmentation"]["counts"].encode())
        np.testing.assert_array_equal(mask_utils.decode(rle).astype(bool), mask)


def test_visibility_flags_follow_the_depth_test(rendered):
    coco, frames = frames_and_coco(rendered)
    cats = {c["id"]: c for c in coco["categories"]}
    tol = small_params().kpt_occlusion_tol_m
    models = {m: object_model.load(m) for m in ("usb_pack", "soap", "l_bracket")}
    counts = {1: 0, 2: 0}
    for a in coco["annotations"]:
        f = frames[a["image_id"]]
        cls = next(c for c in models[a["object_name"]].classes if c.name == cats[a["category_id"]]["name"])
        p_cam = transforms.apply(f.T_cam_from_obj[a["npz_row"]], cls.keypoints_obj)
        uv = camera.project(f.K, p_cam)
        for (u, v), z, flag in zip(uv, p_cam[:, 2], np.asarray(a["keypoints"]).reshape(-1, 3)[:, 2]):
            c, r = int(round(u)), int(round(v))
            if not (0 <= c < 320 and 0 <= r < 240):
                assert flag == 0
                continue
            rendered_z = f.depth_clean_m[r, c]
            expected = 1 if 0 < rendered_z < z - tol else 2
            assert flag == expected
            counts[int(flag)] += 1
    assert counts[1] > 0 and counts[2] > 0  # both cases occur in a pile


def test_visible_fraction_and_low_visibility_flag(rendered):
    coco, frames = frames_and_coco(rendered)
    for f in frames.values():
        np.testing.assert_allclose(f.visib_fract, np.where(f.px_count_all > 0, f.px_count_visib / np.maximum(f.px_count_all, 1), 0),
                                   rtol=1e-6)
        assert np.all(f.visib_fract <= 1)
    for a in coco["annotations"]:
        low = a["visib_fract"] < 0.1
        assert a["low_visibility"] == low and a["iscrowd"] == int(low)


def test_isolated_part_is_fully_visible_and_classed_by_side(tmp_path):
    """One part alone in a wide, shallow bin: the rasterised silhouette must match the rendered mask
    (visib 1 up to a pixel), and the usb_pack's class must be the side whose normal faces the camera."""
    frames = list(stage.compute(small_params(objects=("usb_pack",), min_objects=1, max_objects=1, num_images=6,
                                             sequence_length=1, camera_tilt_deg=(0.0, 0.0),
                                             bin_size_m=(0.5, 0.4, 0.02)), seed=5))
    sides = set()
    for rf in frames:
        f = rf.frame
        assert len(f.object_names) == 1
        rows, cols = np.nonzero(f.inst_mask == 1)
        if f.px_count_visib[0] < 300 or rows.min() == 0 or cols.min() == 0 or rows.max() == 239 or cols.max() == 319:
            continue  # cut by the image border: the fraction of a sliver says little
        # the silhouette samples the pixel centres as the renderer does: a pixel of its rounding at most
        assert f.px_count_all[0] - f.px_count_visib[0] <= 1, (f.px_count_visib, f.px_count_all)
        T = f.T_cam_from_obj[0]
        facing_front = float(T[:3, 2] @ -T[:3, 3]) > 0  # object +z towards the camera
        assert f.class_names[0] == ("usb_pack_front" if facing_front else "usb_pack_back")
        sides.add(str(f.class_names[0]))
    assert sides  # at least one frame saw the part


def test_sequence_removes_the_topmost_part(rendered):
    coco, frames = frames_and_coco(rendered)
    by_id = {im["id"]: im for im in coco["images"]}
    for first in (0, 2):
        a, b = by_id[first], by_id[first + 1]
        assert a["scene_index"] == b["scene_index"] and (a["sequence_step"], b["sequence_step"]) == (0, 1)
        assert b["num_parts"] == a["num_parts"] - 1 - (b["parts_escaped"] - a["parts_escaped"])
        np.testing.assert_array_equal(frames[first].T_world_from_cam, frames[first + 1].T_world_from_cam)


def test_depth_noise_is_plausible(rendered):
    _, frames = frames_and_coco(rendered)
    for f in frames.values():
        clean, noisy = f.depth_clean_m, f.depth_m
        assert np.all(noisy[clean == 0] == 0)
        both = (clean > 0) & (noisy > 0)
        err = noisy[both] - clean[both]
        assert 0.9 < both.sum() / (clean > 0).sum() < 0.999  # some dropouts, most pixels kept
        assert 0.0005 < np.std(err) < 0.005 and abs(np.mean(err)) < 0.0005
        assert np.allclose(np.round(noisy[both] / 0.001) * 0.001, noisy[both], atol=1e-6)  # quantised to 1 mm


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_files_and_shards_reunite(rendered, tmp_path):
    again = tmp_path / "again"
    stage.run(again, small_params(), seed=3)
    assert _files(again) == _files(rendered)
    # shard 1/2 in a worker pool, shard 2/2 in-process; the merge equals the single run
    stage.run(tmp_path / "s1", small_params(workers=2), seed=3, shard=(1, 2))
    stage.run(tmp_path / "s2", small_params(), seed=3, shard=(2, 2))
    assert json.loads((tmp_path / "s1" / "coco.json").read_text())["images"][0]["id"] == 0
    stage.merge([tmp_path / "s2", tmp_path / "s1"], tmp_path / "merged")
    merged, single = _files(tmp_path / "merged"), _files(rendered)
    meta_m, meta_s = json.loads(merged.pop("meta.json")), json.loads(single.pop("meta.json"))
    assert merged == single
    assert meta_m["params"] == meta_s["params"] and meta_m["merged_from"] == ["2/2", "1/2"]
    other = tmp_path / "other_seed"
    stage.run(other, small_params(num_images=1, sequence_length=1), seed=4)
    assert (other / "rgb/000000.png").read_bytes() != (rendered / "rgb/000000.png").read_bytes()


def test_style_ratio_is_exact():
    styles = [stage.scene_style(s, 0.7) for s in range(10)]
    assert styles.count("dr") == 7
    assert [stage.scene_style(s, 0.5) for s in range(4)].count("dr") == 2
    assert all(stage.scene_style(s, 0.0) == "photoreal" for s in range(5))


def test_camera_heights_and_tilts_follow_params():
    p = small_params(camera_height_m=(0.35, 0.75), camera_tilt_deg=(10.0, 20.0))
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = stage.sample_camera(p, 0.01, rng)
        assert transforms.is_rigid(T)
        z_axis = T[:3, 2]
        tilt = np.degrees(np.arccos(-z_axis[2]))
        assert 10 - 1e-6 <= tilt <= 20 + 1e-6
        dist = (T[2, 3] - 0.01) / np.cos(np.radians(tilt))
        assert 0.35 - 1e-6 <= dist <= 0.75 + 1e-6


def test_real_cad_model_in_millimetres_renders(shared_real, tmp_path):
    """A user's SolidWorks PLY in mm (pipes-bin-realsense) renders with consistent ground truth:
    the mesh is converted for pybullet, scaled to metres, and depth lands on its surface."""
    import open3d as o3d
    import yaml

    folder = tmp_path / "pipe"
    folder.mkdir()
    cad = shared_real / "pipes-bin-realsense" / "cad_models" / "Pipe_02.ply"
    (folder / "object.yaml").write_text(yaml.safe_dump({
        "schema": "binpick.object", "schema_version": 1, "name": "pipe_02", "unit": "mm", "mesh": str(cad),
        "mass_kg": 0.2, "classes": [{"name": "pipe_02"}]}))
    model = object_model.load(folder)
    assert 0.01 < model.extent_m.max() < 0.5  # millimetres became metres
    out = tmp_path / "ds"
    stage.run(out, small_params(objects=(str(folder),), num_images=1, sequence_length=1, min_objects=3,
                                max_objects=3, bin_size_m=(0.5, 0.4, 0.15)), seed=1)
    coco, frames = frames_and_coco(out)
    assert coco["categories"][0]["name"] == "pipe_02" and coco["annotations"]
    # the copied model loads on its own, and its mesh is hashed in the provenance
    assert object_model.load(out / "objects" / "pipe_02").vertices_m.shape == model.vertices_m.shape
    assert str(cad) in [i["path"] for i in json.loads((out / "meta.json").read_text())["inputs"]]
    # converted meshes are shared by worker processes: the pool must give the same bytes
    stage.run(tmp_path / "ds2", small_params(objects=(str(folder),), num_images=4, sequence_length=1, min_objects=3,
                                             max_objects=3, bin_size_m=(0.5, 0.4, 0.15), workers=2), seed=1)
    stage.run(tmp_path / "ds1", small_params(objects=(str(folder),), num_images=4, sequence_length=1, min_objects=3,
                                             max_objects=3, bin_size_m=(0.5, 0.4, 0.15)), seed=1)
    assert _files(tmp_path / "ds2") == _files(tmp_path / "ds1")
    f = frames[0]
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(model.vertices_m.astype(np.float32)), o3d.core.Tensor(model.faces.astype(np.uint32)))
    for row in range(len(f.object_names)):
        mask = f.inst_mask == row + 1
        if mask.sum() < 20:
            continue
        pts, _ = camera.depth_to_points(f.K, f.depth_clean_m, mask)
        d = sc.compute_distance(o3d.core.Tensor(transforms.apply(transforms.invert(f.T_cam_from_obj[row]), pts)
                                                .astype(np.float32))).numpy()
        assert d.max() < 0.001
