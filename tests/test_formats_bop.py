"""BOP import/export: the real LM-O scene, and binpick -> bop -> binpick round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import bop
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats.label_set import Report, check, mask_of
from binpick_cli.stages import annotate_convert as stage
from binpick_cli.stages import render_dataset


def test_lmo_scene_imports_poses_intrinsics_and_visibility(shared_real, tmp_path):
    scene = shared_real / "lmo-bop-scene2" / "test" / "000002"
    ls = bop.read(scene.parent, Report(), None)
    ls = check(ls, Report(), scene, check_images=False)
    gt = json.loads((scene / "scene_gt.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    assert len(ls.images) == 200 and len(ls.annotations) == 1517
    assert sum(im["source"] is not None for im in ls.images) == 40  # the 40 RGB frames shipped
    anns = {a["id"]: a for a in ls.annotations}
    for im in ls.images:
        key = str(im["bop_im_id"])
        np.testing.assert_array_equal(np.asarray(im["K"]).reshape(-1), cam[key]["cam_K"])
        for gi, g in enumerate(gt[key]):
            a = anns[im["id"] * 1000 + gi + 1]
            T = np.asarray(a["T_cam_from_obj"])
            np.testing.assert_allclose(T[:3, :3].reshape(-1), g["cam_R_m2c"], rtol=0, atol=0)
            np.testing.assert_allclose(T[:3, 3], np.asarray(g["cam_t_m2c"]) / 1000, rtol=1e-15, atol=0)
            assert a["visib_fract"] == info[key][gi]["visib_fract"]
            assert ls.categories[[c["id"] for c in ls.categories].index(a["category_id"])]["bop_obj_id"] == g["obj_id"]
    # the one depth frame (image 3) becomes an npz frame in metres
    frame = ls.frames[2 * bop.IMAGE_ID_SCALE + 3]
    assert frame.depth_m.dtype == np.float32 and 0.3 < np.median(frame.depth_m[frame.depth_m > 0]) < 2.0
    convert_out = tmp_path / "ds"
    stage.run([scene.parent], convert_out, stage.Params(from_format="bop", check_images=False))
    coco = dataset_fmt.load_coco(convert_out)
    assert len(coco["annotations"]) == 1517
    loaded = dataset_fmt.load_frame(convert_out / "frames" / f"{2 * bop.IMAGE_ID_SCALE + 3:06d}.npz")
    assert loaded.T_cam_from_obj.shape[0] == len(gt["3"])


def test_missing_camera_entry_is_reported(shared_real, tmp_path):
    scene = tmp_path / "000007"
    scene.mkdir()
    src = shared_real / "lmo-bop-scene2" / "test" / "000002"
    (scene / "scene_gt.json").write_text((src / "scene_gt.json").read_text())
    cam = json.loads((src / "scene_camera.json").read_text())
    del cam["3"]
    (scene / "scene_camera.json").write_text(json.dumps(cam))
    with pytest.raises(InputError) as err:
        bop.read(scene, Report(), None)
    assert "scene_camera.json" in str(err.value) and "cam_K" in str(err.value) and "image 3" in str(err.value)
    lenient = Report(lenient=True)
    ls = bop.read(scene, lenient, None)
    assert len(ls.images) == 199 and len(lenient.problems) == 1


def test_binpick_bop_binpick_round_trip(tmp_path):
    src = tmp_path / "render"
    render_dataset.run(src, render_dataset.Params(num_images=2, min_objects=4, max_objects=6, image_width_px=160,
                                                  image_height_px=120, workers=1, preview_images=0), seed=5)
    stage.run([src], tmp_path / "bop", stage.Params(to_format="bop"))
    stage.run([tmp_path / "bop"], tmp_path / "back", stage.Params(from_format="bop"))
    a, b = dataset_fmt.load_coco(src), dataset_fmt.load_coco(tmp_path / "back")
    assert len(a["images"]) == len(b["images"]) == 2
    for im_a, im_b in zip(a["images"], b["images"]):
        assert im_b["K"] == im_a["K"]  # intrinsics exactly
        assert (tmp_path / "back" / im_b["file_name"]).read_bytes() == (src / im_a["file_name"]).read_bytes()
    by_a = {(x["image_id"], x["npz_row"]): x for x in a["annotations"]}
    by_b = {(im_b["id"], x["npz_row"]): x for im_b in b["images"] for x in b["annotations"] if x["image_id"] == im_b["id"]}
    ids = {im_b["id"]: im_a["id"] for im_a, im_b in zip(a["images"], b["images"])}
    assert len(by_b) == len(by_a)
    for (img_b, row), x in by_b.items():
        y = by_a[(ids[img_b], row)]
        np.testing.assert_allclose(np.asarray(x["T_cam_from_obj"]), np.asarray(y["T_cam_from_obj"]), rtol=0, atol=1e-9)
        assert x["visib_fract"] == y["visib_fract"]
        m_a = mask_of(y["segmentation"], 120, 160)
        m_b = mask_of(x["segmentation"], 120, 160)
        assert np.array_equal(m_a, m_b)  # masks travel as lossless PNGs
    fa = dataset_fmt.load_frame(src / a["images"][0]["frame_file"])
    fb = dataset_fmt.load_frame(tmp_path / "back" / b["images"][0]["frame_file"])
    np.testing.assert_array_equal(fb.inst_mask, fa.inst_mask)
    np.testing.assert_allclose(fb.depth_m, fa.depth_m, atol=0.0005 + 1e-6)  # BOP depth is whole millimetres


def test_bop_writer_needs_poses_and_K(tmp_path):
    ls = stage.LabelSet(categories=[{"id": 1, "name": "a"}],
                        images=[{"id": 1, "file_name": "x.png", "width": 4, "height": 4}], annotations=[])
    with pytest.raises(InputError, match="K"):
        bop.write(ls, tmp_path)
