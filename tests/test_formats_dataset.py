"""Dataset folder formats: frame npz (round trip, determinism, golden, rejections) and coco.json
(validation, golden file read by pycocotools, shard merge)."""

from __future__ import annotations

import copy
import json
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as ds

GOLDEN_DIR = Path(__file__).parent / "golden"
GOLDEN_FRAME = GOLDEN_DIR / "frame_v1.npz"
GOLDEN_COCO = GOLDEN_DIR / "coco_v1.json"

# ---------------------------------------------------------------- literal frame, H=4, W=5, N=2

DEPTH = np.array([[0.0, 0.5, 0.5, 0.0, 0.0],
                  [0.0, 0.5, 0.5, 0.75, 0.0],
                  [0.0, 0.5, 0.0, 0.75, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 0.0]], dtype=np.float32)
DEPTH_CLEAN = np.array([[0.0, 0.5, 0.5, 0.0, 0.0],
                        [0.0, 0.5, 0.5, 0.75, 0.0],
                        [0.0, 0.5, 0.5, 0.75, 0.0],
                        [0.0, 0.0, 0.0, 0.0, 0.0]], dtype=np.float32)
INST = np.array([[0, 1, 1, 0, 0],
                 [0, 1, 1, 2, 0],
                 [0, 1, 1, 2, 0],
                 [0, 0, 0, 0, 0]], dtype=np.uint16)
K_LIT = np.array([[5.0, 0.0, 2.0], [0.0, 5.0, 1.5], [0.0, 0.0, 1.0]])
T_WORLD_FROM_CAM = np.array([[1.0, 0.0, 0.0, 0.0],
                             [0.0, -1.0, 0.0, 0.0],
                             [0.0, 0.0, -1.0, 1.0],
                             [0.0, 0.0, 0.0, 1.0]])
T_CAM_FROM_OBJ = np.array([[[1.0, 0.0, 0.0, -0.05], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]],
                           [[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.75], [0.0, 0.0, 0.0, 1.0]]])


def literal_frame() -> ds.Frame:
    return ds.Frame(
        depth_m=DEPTH.copy(),
        depth_clean_m=DEPTH_CLEAN.copy(),
        inst_mask=INST.copy(),
        K=K_LIT.copy(),
        T_world_from_cam=T_WORLD_FROM_CAM.copy(),
        T_cam_from_obj=T_CAM_FROM_OBJ.copy(),
        object_names=np.array(["soap", "usb_pack"]),
        class_names=np.array(["soap", "usb_pack_front"]),
        category_ids=np.array([1, 2], dtype=np.int32),
        visib_fract=np.array([1.0, 0.5], dtype=np.float32),
        px_count_visib=np.array([6, 2], dtype=np.int32),
        px_count_all=np.array([6, 4], dtype=np.int32),
        ann_ids=np.array([10, 11], dtype=np.int64),
    )


FRAME_FIELDS = [f for f in ds.Frame.__dataclass_fields__]


def assert_frames_equal(a: ds.Frame, b: ds.Frame):
    for name in FRAME_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_frame_round_trip(tmp_path):
    f = literal_frame()
    p = tmp_path / "000000.npz"
    ds.save_frame(p, f)
    back = ds.load_frame(p)
    assert_frames_equal(back, f)
    assert back.inst_mask.dtype == np.uint16 and back.depth_m.dtype == np.float32
    assert back.object_names.dtype.kind == "U" and back.ann_ids.dtype == np.int64
    # the file is a plain npz any numpy reads, with the schema version inside
    with np.load(p) as z:
        assert sorted(z.files) == sorted(FRAME_FIELDS + ["schema_version"])
        assert int(z["schema_version"]) == 1


def test_frame_round_trip_of_non_contiguous_arrays(tmp_path):
    f = literal_frame()
    f.depth_m = np.asfortranarray(DEPTH)
    f.T_cam_from_obj = np.ascontiguousarray(T_CAM_FROM_OBJ.transpose(0, 2, 1)).transpose(0, 2, 1)
    ds.save_frame(tmp_path / "f.npz", f)
    assert_frames_equal(ds.load_frame(tmp_path / "f.npz"), literal_frame())


def test_save_frame_is_byte_deterministic(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    ds.save_frame(a, literal_frame())
    time.sleep(1.1)  # a wall-clock zip timestamp (2 s resolution, or mtime) could differ by now
    ds.save_frame(b, literal_frame())
    assert a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as zf:
        infos = zf.infolist()
        assert [i.filename for i in infos] == sorted(i.filename for i in infos)
        assert {i.date_time for i in infos} == {(1980, 1, 1, 0, 0, 0)}


def test_compressed_frame_round_trip_and_determinism(tmp_path):
    import zipfile

    f = literal_frame()
    ds.save_frame(tmp_path / "c1.npz", f, compress=True)
    ds.save_frame(tmp_path / "c2.npz", f, compress=True)
    assert (tmp_path / "c1.npz").read_bytes() == (tmp_path / "c2.npz").read_bytes()
    with zipfile.ZipFile(tmp_path / "c1.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
    assert_frames_equal(ds.load_frame(tmp_path / "c1.npz"), f)


def test_golden_frame_loads_to_literals():
    g = ds.load_frame(GOLDEN_FRAME)
    assert_frames_equal(g, literal_frame())
    # spelled out once more for the fields a reader relies on most
    np.testing.assert_array_equal(g.inst_mask[1], [0, 1, 1, 2, 0])
    assert g.depth_m[1, 3] == np.float32(0.75)
    assert g.object_names.tolist() == ["soap", "usb_pack"]
    assert g.class_names.tolist() == ["soap", "usb_pack_front"]
    assert g.ann_ids.tolist() == [10, 11]
    np.testing.assert_array_equal(g.T_cam_from_obj[1, :3, 3], [0.1, 0.0, 0.75])


def _arrays():
    return literal_frame().arrays()


@pytest.mark.parametrize("name", FRAME_FIELDS + ["schema_version"])
def test_validate_frame_rejects_missing_key(name):
    arrays = _arrays()
    del arrays[name]
    with pytest.raises(InputError) as exc:
        ds.validate_frame(arrays, "frames/000000.npz")
    assert exc.value.field == name
    assert f"frames/000000.npz: {name}: missing" == str(exc.value)


@pytest.mark.parametrize("name, value", [
    ("inst_mask", np.zeros((3, 5), dtype=np.uint16)),          # other H than depth_m
    ("depth_clean_m", np.zeros((4, 6), dtype=np.float32)),     # other W
    ("depth_m", np.zeros((4, 5, 1), dtype=np.float32)),        # wrong ndim
    ("K", np.eye(4)),
    ("T_world_from_cam", np.eye(3)),
    ("T_cam_from_obj", np.zeros((2, 3, 4))),
    ("category_ids", np.array([1, 2, 3], dtype=np.int32)),     # other N than T_cam_from_obj
    ("ann_ids", np.array([1, 2, 3], dtype=np.int64)),          # other N
    ("visib_fract", np.ones((2, 1), dtype=np.float32)),
])
def test_validate_frame_rejects_wrong_shape(name, value):
    arrays = _arrays()
    arrays[name] = value
    with pytest.raises(InputError) as exc:
        ds.validate_frame(arrays, "f.npz")
    assert exc.value.field == name
    assert f"{name}:" in str(exc.value) and "f.npz" in str(exc.value)


@pytest.mark.parametrize("name, value", [
    ("depth_m", DEPTH.astype(np.int32)),
    ("inst_mask", INST.astype(np.float32)),
    ("object_names", np.array([1, 2])),
    ("ann_ids", np.array([10, 11], dtype=np.uint64)),
])
def test_validate_frame_rejects_wrong_dtype(name, value):
    arrays = _arrays()
    arrays[name] = value
    with pytest.raises(InputError) as exc:
        ds.validate_frame(arrays, "f.npz")
    assert exc.value.field == name


@pytest.mark.parametrize("version", [np.array(2, dtype=np.int32), np.array(0), np.array([1, 1])])
def test_validate_frame_rejects_wrong_schema_version(version):
    arrays = _arrays()
    arrays["schema_version"] = version
    with pytest.raises(InputError) as exc:
        ds.validate_frame(arrays, "f.npz")
    assert exc.value.field == "schema_version"
    assert "schema_version" in str(exc.value)


def test_load_frame_rejects_bad_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InputError) as exc:
        ds.load_frame(junk)
    assert "junk.npz" in str(exc.value)
    # an npz with a wrong-H inst_mask fails on load, naming the field
    arrays = _arrays()
    arrays["inst_mask"] = np.zeros((2, 5), dtype=np.uint16)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(InputError) as exc:
        ds.load_frame(bad)
    assert exc.value.field == "inst_mask"


# ---------------------------------------------------------------- coco.json

# mask of the golden annotation (H=4, W=5), pixel (row, col)
GOLDEN_MASK = np.array([[0, 1, 1, 0, 0],
                        [0, 1, 1, 1, 0],
                        [0, 1, 1, 0, 0],
                        [0, 0, 0, 0, 0]], dtype=np.uint8)


def coco_doc() -> dict:
    doc = ds.empty_coco([{"id": 1, "name": "box", "supercategory": "object",
                          "keypoints": ["a", "b"], "skeleton": [[1, 2]]}])
    doc["images"] = [{"id": 1, "file_name": "rgb/000001.png", "width": 5, "height": 4,
                      "K": K_LIT.tolist(), "T_world_from_cam": T_WORLD_FROM_CAM.tolist()}]
    doc["annotations"] = [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1.0, 0.0, 3.0, 3.0],
                           "area": 7.0, "iscrowd": 0, "keypoints": [1.5, 0.5, 2, 3.5, 1.5, 1], "num_keypoints": 2,
                           "segmentation": [[1, 0, 3, 0, 3, 3, 1, 3]], "T_cam_from_obj": T_CAM_FROM_OBJ[0].tolist()}]
    return doc


def test_validate_coco_accepts_a_good_document():
    doc = coco_doc()
    assert ds.validate_coco(doc, "coco.json") is doc


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.pop("schema_version"), "schema_version"),
    (lambda d: d.update(schema="coco"), "schema"),
    (lambda d: d.pop("images"), "images"),
    (lambda d: d.update(annotations={}), "annotations"),
    (lambda d: d["categories"][0].pop("name"), "categories[0].name"),
    (lambda d: d["images"][0].pop("height"), "images[0].height"),
    (lambda d: d["images"].append(dict(d["images"][0])), "images[1].id"),
    (lambda d: d["images"][0].update(K=[[1, 0], [0, 1]]), "images[0].K"),
    (lambda d: d["images"][0].update(T_world_from_cam=np.eye(3).tolist()), "images[0].T_world_from_cam"),
    (lambda d: d["annotations"][0].update(image_id=99), "annotations[0].image_id"),
    (lambda d: d["annotations"][0].update(category_id=7), "annotations[0].category_id"),
    (lambda d: d["annotations"][0].update(keypoints=[1.5, 0.5, 2]), "annotations[0].keypoints"),
    (lambda d: d["annotations"][0].update(keypoints=[0.0] * 9), "annotations[0].keypoints"),
    (lambda d: d["annotations"][0].update(bbox=[0, 0, 1]), "annotations[0].bbox"),
    (lambda d: d["annotations"][0].pop("area"), "annotations[0].area"),
    (lambda d: d["annotations"][0].update(T_cam_from_obj=[[1, 0, 0]]), "annotations[0].T_cam_from_obj"),
    (lambda d: d["annotations"].append(dict(d["annotations"][0])), "annotations[1].id"),
])
def test_validate_coco_rejections_name_the_field(edit, field):
    doc = coco_doc()
    edit(doc)
    with pytest.raises(InputError) as exc:
        ds.validate_coco(doc, "data/coco.json")
    assert exc.value.field == field
    assert f"data/coco.json: {field}:" in str(exc.value)


def test_coco_save_load_round_trip(tmp_path):
    doc = coco_doc()
    ds.save_coco(tmp_path / "coco.json", doc)
    assert ds.load_coco(tmp_path / "coco.json") == doc
    assert ds.load_coco(tmp_path) == doc  # a dataset folder names its coco.json
    bad = copy.deepcopy(doc)
    bad["annotations"][0]["image_id"] = 5
    with pytest.raises(InputError):
        ds.save_coco(tmp_path / "bad.json", bad)
    assert not (tmp_path / "bad.json").exists()
    with pytest.raises(InputError, match="not found"):
        ds.load_coco(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="JSON"):
        ds.load_coco(tmp_path / "broken.json")


@pytest.mark.filterwarnings("ignore::DeprecationWarning:pycocotools")
def test_golden_coco_validates_and_loads_in_pycocotools(tmp_path, capsys):
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO

    doc = ds.load_coco(GOLDEN_COCO)
    assert doc["schema"] == "binpick.dataset" and doc["schema_version"] == 1
    assert [im["id"] for im in doc["images"]] == [1]
    (ann,) = doc["annotations"]
    assert ann["area"] == float(GOLDEN_MASK.sum()) == 7.0
    assert ann["bbox"] == [1.0, 0.0, 3.0, 3.0]
    assert ann["keypoints"] == [1.5, 0.5, 2, 3.5, 1.5, 1]
    np.testing.assert_array_equal(doc["images"][0]["K"], K_LIT)
    np.testing.assert_array_equal(ann["T_cam_from_obj"], T_CAM_FROM_OBJ[0])

    tmp = tmp_path / "coco.json"
    tmp.write_text(json.dumps(doc))
    coco = COCO(str(tmp))
    capsys.readouterr()  # COCO() prints progress to stdout
    assert coco.getImgIds() == [1]
    assert coco.getCatIds() == [1] and coco.loadCats(1)[0]["keypoints"] == ["a", "b"]
    (cann,) = coco.loadAnns(coco.getAnnIds(imgIds=[1]))
    m = coco.annToMask(cann)
    np.testing.assert_array_equal(m, GOLDEN_MASK)
    assert float(m.sum()) == cann["area"]
    rle = coco.annToRLE(cann)
    assert float(mask_utils.area(rle)) == cann["area"]
    np.testing.assert_allclose(mask_utils.toBbox(rle), cann["bbox"])


# ---------------------------------------------------------------- merge


def make_shard(root: Path, image_ids, ann_ids, info=None) -> Path:
    root.mkdir(parents=True)
    doc = coco_doc()
    doc["info"].update(info or {})
    im0, a0 = doc["images"][0], doc["annotations"][0]
    doc["images"] = [dict(im0, id=i, file_name=f"rgb/{i:06d}.png") for i in image_ids]
    doc["annotations"] = [dict(a0, id=a, image_id=i) for i, a in zip(image_ids, ann_ids)]
    ds.save_coco(root / "coco.json", doc)
    (root / "rgb").mkdir()
    (root / "frames").mkdir()
    for i in image_ids:
        (root / "rgb" / f"{i:06d}.png").write_bytes(f"png{i}".encode())
        ds.save_frame(root / "frames" / f"{i:06d}.npz", literal_frame())
    (root / "objects" / "box").mkdir(parents=True)
    (root / "objects" / "box" / "object.yaml").write_text("name: box\n")
    (root / "meta.json").write_text('{"shard": "x"}\n')
    return root


def test_merge_disjoint_shards(tmp_path):
    a = make_shard(tmp_path / "a", [3, 1], [30, 10], info={"shard": "1/2"})
    b = make_shard(tmp_path / "b", [2], [20], info={"shard": "2/2"})
    out = ds.merge([a, b], tmp_path / "merged", meta={"stage": "merge"})
    assert out == tmp_path / "merged"
    doc = ds.load_coco(out / "coco.json")
    assert [im["id"] for im in doc["images"]] == [1, 2, 3]
    assert [an["id"] for an in doc["annotations"]] == [10, 20, 30]
    assert [an["image_id"] for an in doc["annotations"]] == [1, 2, 3]
    assert doc["info"]["shard"] is None
    assert doc["categories"] == coco_doc()["categories"]
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == ["coco.json", "frames/000001.npz", "frames/000002.npz", "frames/000003.npz", "meta.json",
                     "objects/box/object.yaml", "rgb/000001.png", "rgb/000002.png", "rgb/000003.png"]
    assert (out / "rgb" / "000002.png").read_bytes() == b"png2"
    assert json.loads((out / "meta.json").read_text()) == {"stage": "merge"}
    assert_frames_equal(ds.load_frame(out / "frames" / "000003.npz"), literal_frame())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "merged"]


def test_merge_without_meta_writes_none(tmp_path):
    a = make_shard(tmp_path / "a", [1], [1])
    out = ds.merge([a], tmp_path / "m")
    assert not (out / "meta.json").exists()


def test_merge_rejects_overlapping_image_ids(tmp_path):
    a = make_shard(tmp_path / "a", [1, 2], [10, 20])
    b = make_shard(tmp_path / "b", [2, 3], [21, 30])
    with pytest.raises(InputError) as exc:
        ds.merge([a, b], tmp_path / "merged")
    assert "image id 2" in str(exc.value)
    assert str(b / "coco.json") in str(exc.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_merge_rejects_overlapping_annotation_ids_and_other_categories(tmp_path):
    a = make_shard(tmp_path / "a", [1], [10])
    b = make_shard(tmp_path / "b", [2], [10])
    with pytest.raises(InputError) as exc:
        ds.merge([a, b], tmp_path / "merged")
    assert "annotations" in str(exc.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
    c = make_shard(tmp_path / "c", [5], [50])
    doc = json.loads((c / "coco.json").read_text())
    doc["categories"][0]["name"] = "other"
    (c / "coco.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        ds.merge([a, c], tmp_path / "merged")
    assert exc.value.field == "categories"
    with pytest.raises(InputError):
        ds.merge([], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()
