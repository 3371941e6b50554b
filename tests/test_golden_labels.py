"""Golden files of annotate-convert's label formats (DESIGN §6): tests/golden/labels/<format>/.

Each fixture is tiny and hand-written (32 x 24 images); every expected value below was worked out by
hand from what the fixture holds, in COCO continuous pixel coordinates (top-left image corner at
(0, 0)): VIA / LabelMe coordinates as written, YOLO normalised values times the image size, DOPE's
OpenCV-pixel points + 0.5, BOP millimetres times 0.001. Polygons are axis-aligned with integer
vertices, so pycocotools' rasterised area is the plain pixel count of the shape.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats import categories as categories_fmt
from binpick_cli.formats.label_set import mask_of
from binpick_cli.stages.annotate_convert import Params, compute

GOLDEN = Path(__file__).resolve().parent / "golden" / "labels"
CATS = GOLDEN / "categories" / "categories.yaml"
W, H = 32, 24

# what categories.yaml holds, as COCO categories (part_b's id and supercategory are the defaults)
CATEGORIES = [
    {"id": 1, "name": "part_a", "supercategory": "part", "keypoints": ["tip", "left", "right"],
     "skeleton": [[1, 2], [1, 3]], "flip_pairs": [[2, 3]], "kpt_oks_sigmas": [0.025, 0.035, 0.035]},
    {"id": 2, "name": "part_b", "supercategory": "part_b", "keypoints": ["end_1", "end_2", "middle"],
     "skeleton": [[1, 3], [3, 2]], "flip_pairs": [[1, 2]], "kpt_oks_sigmas": [0.05, 0.05, 0.04]},
]


def read(path: Path, fmt: str, categories: Path | None = None):
    """The one LabelSet of a strict convert read of `path` (no record may be dropped)."""
    out, report = compute([path], Params(from_format=fmt, categories=str(categories) if categories else "",
                                         check_images=True))
    assert report.problems == []
    assert list(out) == [""]
    return out[""]


def block(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """(H, W) bool mask of pixel columns x0..x1-1, rows y0..y1-1."""
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def compressed(counts: list[int]) -> str:
    """pycocotools' compressed string of an uncompressed column-major (H, W) RLE."""
    from pycocotools import mask as mask_utils

    return mask_utils.frPyObjects({"size": [H, W], "counts": counts}, H, W)["counts"].decode("ascii")


# --- the fixtures themselves ------------------------------------------------------------------------


def test_fixtures_are_tiny_and_their_images_are_32x24():
    import cv2

    for folder in sorted(p for p in GOLDEN.iterdir() if p.is_dir()):
        files = [p for p in folder.rglob("*") if p.is_file()]
        assert files, folder
        assert sum(p.stat().st_size for p in files) < 20_000, folder
        for p in files:
            if p.suffix in (".png", ".jpg"):
                img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                assert img is not None and img.shape[:2] == (H, W), p


# --- categories -------------------------------------------------------------------------------------


def test_categories_golden():
    assert categories_fmt.load(CATS) == CATEGORIES


def _bad_categories(tmp_path: Path, mutate) -> Path:
    doc = yaml.safe_load(CATS.read_text(encoding="utf-8"))
    mutate(doc)
    path = tmp_path / "categories.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


def _set(path: tuple, value):
    def mutate(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


@pytest.mark.parametrize("mutate, field, words", [
    (_set(("schema_version",), 2), "schema_version", "expected 1, got 2"),
    (lambda doc: doc.pop("categories"), "categories", "expected a non-empty list"),
    (_set(("categories", 0, "skeleton", 1), [1, 4]), "categories[0].skeleton[1]",
     "pair of 1-based keypoint indices <= 3"),
    (_set(("categories", 1, "skeleton", 0), [0, 2]), "categories[1].skeleton[0]",
     "pair of 1-based keypoint indices <= 3"),
    (_set(("categories", 1, "flip_pairs", 0), [1, 2, 3]), "categories[1].flip_pairs[0]", "pair"),
    (_set(("categories", 1, "kpt_oks_sigmas"), [0.05, 0.05]), "categories[1].kpt_oks_sigmas",
     "expected 3 positive numbers"),
])
def test_categories_rejections_name_the_field(tmp_path, mutate, field, words):
    path = _bad_categories(tmp_path, mutate)
    with pytest.raises(InputError) as exc:
        categories_fmt.load(path)
    assert exc.value.field == field
    assert f"{path}: {field}: " in str(exc.value) and words in str(exc.value)


def test_bad_categories_file_stops_the_stage(tmp_path):
    path = _bad_categories(tmp_path, _set(("categories", 0, "kpt_oks_sigmas"), [0.025]))
    with pytest.raises(InputError) as exc:
        compute([GOLDEN / "via"], Params(from_format="via", categories=str(path)))
    assert exc.value.field == "categories[0].kpt_oks_sigmas"


# --- coco (Roboflow export) -------------------------------------------------------------------------

RF_IMAGE = "bin_0001_png.rf.3f9c2a1b7d.jpg"
RF_INFO = {"year": "2024", "version": "3", "description": "Exported from roboflow.com", "contributor": "",
           "url": "https://public.roboflow.com/object-detection/undefined",
           "date_created": "2024-05-01T10:00:00+00:00",
           "licenses": [{"id": 1, "url": "https://creativecommons.org/licenses/by/4.0/", "name": "CC BY 4.0"}]}
RF_POLYGON = {"id": 0, "image_id": 0, "category_id": 1, "bbox": [4, 4, 12, 12], "area": 120,
              "segmentation": [[4, 4, 16, 4, 16, 12, 4, 16]], "iscrowd": 0,
              "keypoints": [10, 5, 2, 5, 14, 1, 0, 0, 0], "num_keypoints": 2}
# crowd block: columns 20..23, rows 14..19; column-major runs: 20 * 24 + 14 = 494 zeros, then
# 6 ones / 18 zeros (4 + 14) per column, then 4 + 8 * 24 = 196 zeros (768 = 24 * 32 pixels)
RF_CROWD = {"id": 1, "image_id": 0, "category_id": 2, "bbox": [20, 14, 4, 6], "area": 24,
            "segmentation": {"size": [24, 32], "counts": [494, 6, 18, 6, 18, 6, 18, 6, 196]}, "iscrowd": 1}


def test_coco_roboflow_split_folder():
    ls = read(GOLDEN / "coco" / "train", "coco")
    # the id-0 record "parts" is only the supercategory of the real classes: dropped
    assert ls.categories == [
        {"id": 1, "name": "part_a", "supercategory": "parts", "keypoints": ["tip", "left", "right"],
         "skeleton": [[1, 2], [1, 3]]},
        {"id": 2, "name": "part_b", "supercategory": "parts"},
    ]
    assert ls.images == [{"id": 0, "license": 1, "file_name": RF_IMAGE, "height": 24, "width": 32,
                          "date_captured": "2024-05-01T10:00:00+00:00",
                          "source": str(GOLDEN / "coco" / "train" / RF_IMAGE)}]
    assert ls.annotations == [RF_POLYGON, RF_CROWD]  # every field kept, ids as written (Roboflow's from 0)
    assert ls.info == RF_INFO
    np.testing.assert_array_equal(mask_of(ls.annotations[1]["segmentation"], H, W), block(20, 14, 24, 20))


def test_coco_roboflow_root_renumbers_and_marks_the_split():
    ls = read(GOLDEN / "coco", "coco")
    assert [(im["id"], im["file_name"], im["split"]) for im in ls.images] == [(1, RF_IMAGE, "train")]
    assert ls.annotations == [dict(RF_POLYGON, id=1, image_id=1), dict(RF_CROWD, id=2, image_id=1)]


def test_coco_with_categories_file_adds_only_what_is_missing():
    ls = read(GOLDEN / "coco" / "train", "coco", CATS)
    assert ls.categories == [
        {"id": 1, "name": "part_a", "supercategory": "parts", "keypoints": ["tip", "left", "right"],
         "skeleton": [[1, 2], [1, 3]], "flip_pairs": [[2, 3]], "kpt_oks_sigmas": [0.025, 0.035, 0.035]},
        {"id": 2, "name": "part_b", "supercategory": "parts", "keypoints": ["end_1", "end_2", "middle"],
         "skeleton": [[1, 3], [3, 2]], "flip_pairs": [[1, 2]], "kpt_oks_sigmas": [0.05, 0.05, 0.04]},
    ]
    assert ls.annotations == [RF_POLYGON, RF_CROWD]


# --- via --------------------------------------------------------------------------------------------


def test_via_project():
    ls = read(GOLDEN / "via", "via", CATS)
    assert ls.categories == CATEGORIES
    assert ls.images == [{"id": 1, "file_name": "frame_0001.png", "width": 32, "height": 24,
                          "source": str(GOLDEN / "via" / "frame_0001.png")}]
    assert ls.annotations == [
        # L-shaped polygon: 10 x 4 top bar + 4 x 8 leg = 72 px
        {"id": 1, "image_id": 1, "category_id": 1,
         "segmentation": [[2.0, 2.0, 12.0, 2.0, 12.0, 6.0, 6.0, 6.0, 6.0, 14.0, 2.0, 14.0]],
         "area": 72.0, "bbox": [2.0, 2.0, 10.0, 12.0], "iscrowd": 0,
         # tip named with class + keypoint, left by keypoint only (attached by containment), right absent
         "keypoints": [4.0, 3.0, 2, 3.5, 12.5, 2, 0.0, 0.0, 0], "num_keypoints": 2},
        # rect x 18, y 10, 10 x 8 -> a 4-point polygon
        {"id": 2, "image_id": 1, "category_id": 2, "segmentation": [[18.0, 10.0, 28.0, 10.0, 28.0, 18.0, 18.0, 18.0]],
         "area": 80.0, "bbox": [18.0, 10.0, 10.0, 8.0], "iscrowd": 0,
         "keypoints": [0.0, 0.0, 0, 0.0, 0.0, 0, 23.0, 14.0, 2], "num_keypoints": 1},  # class "part_b:middle"
    ]


def test_via_points_need_a_categories_file():
    with pytest.raises(InputError) as exc:
        read(GOLDEN / "via", "via")
    assert exc.value.field == "region_attributes.keypoint"
    assert "region 2 of frame_0001.png" in str(exc.value) and "categories file" in str(exc.value)


# --- labelme ----------------------------------------------------------------------------------------


def test_labelme_groups_and_points():
    ls = read(GOLDEN / "labelme", "labelme", CATS)
    assert ls.categories == CATEGORIES
    assert ls.images == [{"id": 1, "file_name": "frame_0001.png", "width": 32, "height": 24,
                          "source": str(GOLDEN / "labelme" / "frame_0001.png")}]
    assert ls.annotations == [
        # group 1, T-shape: 12 x 4 bar + 4 x 8 stem = 80 px
        {"id": 1, "image_id": 1, "category_id": 1,
         "segmentation": [[3.0, 3.0, 15.0, 3.0, 15.0, 7.0, 11.0, 7.0, 11.0, 15.0, 7.0, 15.0, 7.0, 7.0, 3.0, 7.0]],
         "area": 80.0, "bbox": [3.0, 3.0, 12.0, 12.0], "iscrowd": 0,
         "keypoints": [9.0, 13.5, 2, 4.0, 5.0, 2, 14.0, 5.0, 2], "num_keypoints": 3},  # right as "part_a/right"
        # group 2: its "left" (16.5, 6) lies outside it, yet belongs to it by group_id
        {"id": 2, "image_id": 1, "category_id": 1, "segmentation": [[18.0, 4.0, 26.0, 4.0, 26.0, 10.0, 18.0, 10.0]],
         "area": 48.0, "bbox": [18.0, 4.0, 8.0, 6.0], "iscrowd": 0,
         "keypoints": [22.0, 5.0, 2, 16.5, 6.0, 2, 0.0, 0.0, 0], "num_keypoints": 2},
        # 2-corner rectangle, no group; "middle" attached by containment
        {"id": 3, "image_id": 1, "category_id": 2, "segmentation": [[20.0, 14.0, 30.0, 14.0, 30.0, 22.0, 20.0, 22.0]],
         "area": 80.0, "bbox": [20.0, 14.0, 10.0, 8.0], "iscrowd": 0,
         "keypoints": [0.0, 0.0, 0, 0.0, 0.0, 0, 25.0, 18.0, 2], "num_keypoints": 1},
    ]


# --- yolo -------------------------------------------------------------------------------------------

YOLO_SEG_ANNS = [
    # 0 0.125 0.25 0.5 0.25 0.5 0.75 0.125 0.75: x * 32, y * 24
    {"id": 1, "image_id": 1, "category_id": 1, "segmentation": [[4.0, 6.0, 16.0, 6.0, 16.0, 18.0, 4.0, 18.0]],
     "area": 144.0, "bbox": [4.0, 6.0, 12.0, 12.0], "iscrowd": 0},
    # L-shape: 8 x 3 top + 4 x 6 leg = 48 px
    {"id": 2, "image_id": 1, "category_id": 2,
     "segmentation": [[20.0, 3.0, 28.0, 3.0, 28.0, 6.0, 24.0, 6.0, 24.0, 12.0, 20.0, 12.0]],
     "area": 48.0, "bbox": [20.0, 3.0, 8.0, 9.0], "iscrowd": 0},
]


def _yolo_image(fmt: str, name: str, image_id: int) -> dict:
    return {"id": image_id, "file_name": f"images/train/{name}", "width": 32, "height": 24,
            "source": str(GOLDEN / fmt / "images" / "train" / name), "split": "train"}


def test_yolo_seg():
    ls = read(GOLDEN / "yolo-seg", "yolo-seg")
    assert ls.categories == [
        {"id": 1, "name": "part_a", "supercategory": "part_a", "keypoints": [], "skeleton": []},
        {"id": 2, "name": "part_b", "supercategory": "part_b", "keypoints": [], "skeleton": []},
    ]
    assert ls.images == [_yolo_image("yolo-seg", "frame_0001.png", 1)]  # val = train: read once, as train
    assert ls.annotations == YOLO_SEG_ANNS
    assert ls.info == {"source_format": "yolo-seg", "yolo_yaml": str(GOLDEN / "yolo-seg" / "data.yaml")}


def test_yolo_seg_with_categories_file():
    ls = read(GOLDEN / "yolo-seg", "yolo-seg", CATS)
    assert ls.categories == CATEGORIES
    assert ls.annotations == [dict(a, keypoints=[0] * 9, num_keypoints=0) for a in YOLO_SEG_ANNS]


YOLO_POSE_ANNS = [
    # 0 0.3125 0.5 0.375 0.5 | 0.3125 0.25 2 | 0.125 0.75 1 | 0 0 0
    {"id": 1, "image_id": 1, "category_id": 1, "segmentation": [], "area": 144.0, "bbox": [4.0, 6.0, 12.0, 12.0],
     "iscrowd": 0, "keypoints": [10.0, 6.0, 2, 4.0, 18.0, 1, 0, 0, 0], "num_keypoints": 2},
    # 1 0.75 0.3125 0.25 0.375 | 0.640625 0.3125 2 | 0.875 0.3125 2 | 0.75 0.3125 1
    {"id": 2, "image_id": 1, "category_id": 2, "segmentation": [], "area": 72.0, "bbox": [20.0, 3.0, 8.0, 9.0],
     "iscrowd": 0, "keypoints": [20.5, 7.5, 2, 28.0, 7.5, 2, 24.0, 7.5, 1], "num_keypoints": 3},
]


def test_yolo_pose_with_categories_file():
    ls = read(GOLDEN / "yolo-pose", "yolo-pose", CATS)
    assert ls.categories == CATEGORIES
    # frame_0002 has no label file: a background image
    assert ls.images == [_yolo_image("yolo-pose", "frame_0001.png", 1), _yolo_image("yolo-pose", "frame_0002.png", 2)]
    assert ls.annotations == YOLO_POSE_ANNS


def test_yolo_pose_without_categories_names_keypoints_and_flip_pairs_from_the_yaml():
    ls = read(GOLDEN / "yolo-pose", "yolo-pose")
    assert ls.categories == [
        {"id": i, "name": n, "supercategory": n, "keypoints": ["kp_0", "kp_1", "kp_2"], "skeleton": [],
         "flip_pairs": [[2, 3]]}  # flip_idx [0, 2, 1]
        for i, n in ((1, "part_a"), (2, "part_b"))
    ]
    assert ls.annotations == YOLO_POSE_ANNS


# --- bop --------------------------------------------------------------------------------------------

BOP_IMAGE_ID = 2_000_001  # scene 2 * 1_000_000 + image 1
BOP_SCENE = GOLDEN / "bop" / "test" / "000002"


def test_bop_scene():
    ls = read(GOLDEN / "bop" / "test", "bop", CATS)
    # names by obj_id; keypoint metadata (names, skeleton, flip pairs, OKS sigmas) from the file
    assert ls.categories == [
        {"id": 1, "name": "part_a", "supercategory": "part", "keypoints": ["tip", "left", "right"],
         "skeleton": [[1, 2], [1, 3]], "bop_obj_id": 1, "flip_pairs": [[2, 3]], "kpt_oks_sigmas": [0.025, 0.035, 0.035]},
        {"id": 2, "name": "part_b", "supercategory": "part_b", "keypoints": ["end_1", "end_2", "middle"],
         "skeleton": [[1, 3], [3, 2]], "bop_obj_id": 2, "flip_pairs": [[1, 2]], "kpt_oks_sigmas": [0.05, 0.05, 0.04]},
    ]
    [im] = ls.images
    T_world_from_cam = im.pop("T_world_from_cam")
    assert im == {"id": BOP_IMAGE_ID, "file_name": "000001.png", "width": 32, "height": 24,
                  "source": str(BOP_SCENE / "rgb" / "000001.png"),
                  "K": [[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]],
                  "bop_scene_id": 2, "bop_im_id": 1, "depth_scale": 1.0}
    # cam_R_w2c = diag(1, -1, -1), cam_t_w2c = (100, -50, 800) mm: inverse t = -R^T t = (-0.1, -0.05, 0.8) m
    np.testing.assert_allclose(T_world_from_cam, [[1, 0, 0, -0.1], [0, -1, 0, -0.05], [0, 0, -1, 0.8], [0, 0, 0, 1]],
                               rtol=0, atol=1e-12)

    a0, a1 = ls.annotations
    T0, T1 = a0.pop("T_cam_from_obj"), a1.pop("T_cam_from_obj")
    np.testing.assert_allclose(T0, [[0, -1, 0, 0.01], [1, 0, 0, -0.005], [0, 0, 1, 0.5], [0, 0, 0, 1]],
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(T1, [[1, 0, 0, -0.04], [0, 1, 0, 0.03], [0, 0, 1, 0.65], [0, 0, 0, 1]],
                               rtol=0, atol=1e-12)
    seg = a0.pop("segmentation")
    assert a0 == {"id": BOP_IMAGE_ID * 1000 + 1, "image_id": BOP_IMAGE_ID, "category_id": 1,
                  "bbox": [12.0, 8.0, 8.0, 6.0], "area": 48.0, "iscrowd": 0, "keypoints": [0.0, 0.0, 0] * 3,
                  "num_keypoints": 0, "npz_row": 0, "inst_mask_value": 1, "visib_fract": 0.5, "px_count_all": 96,
                  "px_count_valid": 96, "px_count_visib": 48, "bbox_obj": [10, 6, 12, 10]}
    # mask_visib: columns 12..19, rows 8..13; column-major: 12 * 24 + 8 = 296 zeros, 8 columns of
    # 6 ones with 18 zeros between them, then 10 + 12 * 24 = 298 zeros
    assert seg == {"size": [24, 32], "counts": compressed([296] + [6, 18] * 7 + [6, 298])}
    np.testing.assert_array_equal(mask_of(seg, H, W), block(12, 8, 20, 14))
    # bbox_visib [-1, -1, -1, -1] (no visible pixel) -> empty box, flagged crowd; no mask file
    assert a1 == {"id": BOP_IMAGE_ID * 1000 + 2, "image_id": BOP_IMAGE_ID, "category_id": 2,
                  "bbox": [0.0, 0.0, 0.0, 0.0], "area": 0.0, "iscrowd": 1, "segmentation": [],
                  "keypoints": [0.0, 0.0, 0] * 3, "num_keypoints": 0, "npz_row": 1, "inst_mask_value": 2,
                  "visib_fract": 0.0, "px_count_all": 30, "px_count_valid": 30, "px_count_visib": 0,
                  "bbox_obj": [26, 2, 6, 5]}

    f = ls.frames[BOP_IMAGE_ID]
    want_depth = np.where(block(12, 8, 20, 14), 0.5, 0.8)  # depth PNG 500 / 800 mm, depth_scale 1
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (H, W)
    np.testing.assert_allclose(f.depth_m, want_depth, rtol=1e-6, atol=0)
    np.testing.assert_array_equal(f.inst_mask, block(12, 8, 20, 14).astype(np.uint16))
    np.testing.assert_array_equal(f.K, [[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(f.T_cam_from_obj, np.stack([T0, T1]), rtol=0, atol=0)
    assert f.object_names.tolist() == ["part_a", "part_b"] and f.category_ids.tolist() == [1, 2]
    assert f.visib_fract.tolist() == [0.5, 0.0]
    assert f.px_count_visib.tolist() == [48, 0] and f.px_count_all.tolist() == [96, 30]
    assert f.ann_ids.tolist() == [BOP_IMAGE_ID * 1000 + 1, BOP_IMAGE_ID * 1000 + 2]


def test_bop_scene_without_categories_file():
    ls = read(BOP_SCENE, "bop")  # a scene folder works as well as its split folder
    assert ls.categories == [
        {"id": 1, "name": "obj_000001", "supercategory": "bop", "keypoints": [], "skeleton": [], "bop_obj_id": 1},
        {"id": 2, "name": "obj_000002", "supercategory": "bop", "keypoints": [], "skeleton": [], "bop_obj_id": 2},
    ]
    assert [(a["id"], a["keypoints"], a["num_keypoints"]) for a in ls.annotations] == [
        (BOP_IMAGE_ID * 1000 + 1, [], 0), (BOP_IMAGE_ID * 1000 + 2, [], 0)]


# --- dope -------------------------------------------------------------------------------------------

DOPE_NAMES = ["front_top_right", "front_top_left", "front_bottom_left", "front_bottom_right", "rear_top_right",
              "rear_top_left", "rear_bottom_left", "rear_bottom_right", "center"]
DOPE_EDGES = [[1, 2], [2, 3], [3, 4], [4, 1], [5, 6], [6, 7], [7, 8], [8, 5], [1, 5], [2, 6], [3, 7], [4, 8]]
DOPE_CUBOID = [[28.7273, 18.3636], [28.7273, 9.2727], [31.5556, 8.6667], [31.5556, 19.7778], [25.0909, 18.3636],
               [25.0909, 9.2727], [27.1111, 8.6667], [27.1111, 19.7778], [28.0, 14.0]]


def test_dope_classic_ndds():
    ls = read(GOLDEN / "dope", "dope")
    assert ls.categories == [{"id": 1, "name": "soap", "supercategory": "soap", "keypoints": DOPE_NAMES,
                              "skeleton": DOPE_EDGES}]
    # size and K from the NDDS _camera_settings.json beside the frame (camera_data has no intrinsics)
    assert ls.images == [{"id": 1, "file_name": "000001.png", "width": 32, "height": 24,
                          "source": str(GOLDEN / "dope" / "000001.png"),
                          "K": [[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]}]
    [a] = ls.annotations
    kps, bbox, area, T = a.pop("keypoints"), a.pop("bbox"), a.pop("area"), a.pop("T_cam_from_obj")
    assert a == {"id": 1, "image_id": 1, "category_id": 1, "segmentation": [], "iscrowd": 0, "num_keypoints": 7,
                 "dope_projected_cuboid": DOPE_CUBOID, "visib_fract": 0.75}
    # DOPE points + 0.5; both front-bottom corners land at x = 32.0556 >= 32: outside, v = 0
    assert kps == pytest.approx([29.2273, 18.8636, 2, 29.2273, 9.7727, 2, 0.0, 0.0, 0, 0.0, 0.0, 0,
                                 25.5909, 18.8636, 2, 25.5909, 9.7727, 2, 27.6111, 9.1667, 2, 27.6111, 20.2778, 2,
                                 28.5, 14.5, 2], rel=0, abs=1e-9)
    assert kps[2::3] == [2, 2, 0, 0, 2, 2, 2, 2, 2]
    # box of all 9 points + 0.5 (the NDDS bounding_box is not used), clipped to x <= 32
    assert bbox == pytest.approx([25.5909, 9.1667, 32 - 25.5909, 20.2778 - 9.1667], rel=0, abs=1e-9)
    assert area == pytest.approx(6.4091 * 11.1111, rel=0, abs=1e-9)
    # location (12, 2, 30) cm; quaternion xyzw (0.5, 0.5, 0.5, 0.5): 120 degrees about (1, 1, 1)
    np.testing.assert_allclose(T, [[0, 0, 1, 0.12], [1, 0, 0, 0.02], [0, 1, 0, 0.3], [0, 0, 0, 1]], rtol=0, atol=1e-12)


def test_dope_cuboid_agrees_with_K_and_pose():
    """The fixture itself is consistent: its 9 points are the K-projection of a 10 x 6 x 4 cm cuboid at
    the pose it states (to the 1e-4 px the points are written with)."""
    ls = read(GOLDEN / "dope", "dope")
    T = np.asarray(ls.annotations[0]["T_cam_from_obj"])
    K = np.asarray(ls.images[0]["K"])
    half = np.array([0.05, 0.03, 0.02])
    signs = [[1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1],
             [0, 0, 0]]
    X = (np.asarray(signs) * half) @ T[:3, :3].T + T[:3, 3]
    uv = X @ K.T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], DOPE_CUBOID, rtol=0, atol=6e-5)
