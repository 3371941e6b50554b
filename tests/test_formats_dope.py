"""DOPE format (binpick_cli.formats.dope): NVlabs' samples, round trip, pixel / corner-order
conventions pinned with binpick's `soap` model, variants, rejections."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from binpick_cli.errors import InputError
from binpick_cli.formats import dope, object_model
from binpick_cli.formats.label_set import LabelSet, Report, check

DOPE_SAMPLES = "dope-sample-synthetic"


def _T(ann) -> np.ndarray:
    return np.asarray(ann["T_cam_from_obj"], dtype=np.float64)


def _kp(ann) -> np.ndarray:
    return np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)


def _project(K, T, pts_obj) -> np.ndarray:
    X = pts_obj @ T[:3, :3].T + T[:3, 3]
    uv = X @ np.asarray(K).T
    return uv[:, :2] / uv[:, 2:]


def _write_doc(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc, encoding="utf-8")
    return path


# --- NVlabs' samples ---------------------------------------------------------------------------


def test_read_sample_data(shared_real):
    folder = shared_real / DOPE_SAMPLES / "sample_data"
    ls = check(dope.read(folder, Report(), None), Report(), folder)
    assert [im["file_name"] for im in ls.images] == ["000000.png", "000001.png", "000030.png", "000031.png"]
    assert [im["id"] for im in ls.images] == [1, 2, 3, 4]
    assert all((im["width"], im["height"]) == (512, 512) and "K" not in im for im in ls.images)
    assert [c["name"] for c in ls.categories] == ["cracker"]
    assert ls.categories[0]["keypoints"] == list(dope.KEYPOINT_NAMES)
    assert [a["image_id"] for a in ls.annotations] == [1, 2, 3, 4]
    for im, a in zip(ls.images, ls.annotations):
        raw = json.loads((folder / im["file_name"]).with_suffix(".json").read_text())["objects"][0]
        T = _T(a)
        np.testing.assert_allclose(T[:3, 3], np.asarray(raw["location"]) * 0.01, rtol=0, atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(raw["quaternion_xyzw"]).as_matrix(), atol=1e-12)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        cub = np.asarray(raw["projected_cuboid"])
        np.testing.assert_array_equal(a["dope_projected_cuboid"], cub)
        kp = _kp(a)
        inside = (cub[:, 0] + 0.5 >= 0) & (cub[:, 0] + 0.5 < 512) & (cub[:, 1] + 0.5 >= 0) & (cub[:, 1] + 0.5 < 512)
        np.testing.assert_allclose(kp[inside, :2], cub[inside] + 0.5, atol=1e-12)
        assert np.all(kp[inside, 2] == 2) and np.all(kp[~inside] == 0)
        assert a["num_keypoints"] == int(inside.sum())
        assert a["visib_fract"] == 1.0 and a["iscrowd"] == 0 and a["segmentation"] == []
        x, y, w, h = a["bbox"]
        assert 0 <= x and 0 <= y and x + w <= 512 and y + h <= 512 and a["area"] == pytest.approx(w * h)
    T0 = _T(ls.annotations[0])
    np.testing.assert_allclose(T0[:3, 3], [-0.0540710973739624, 0.1020408821105957, 0.5531976318359375], atol=1e-12)
    # 000000 has two corners below the 512-row image: v = 0, original kept
    assert list(_kp(ls.annotations[0])[:, 2]) == [0, 2, 2, 2, 0, 2, 2, 2, 2]


def test_read_nvisii_example(shared_real):
    folder = shared_real / DOPE_SAMPLES / "nvisii_output_example"
    ls = check(dope.read(folder, Report(), None), Report(), folder)
    assert len(ls.images) == 1 and len(ls.annotations) == 22
    im = ls.images[0]
    assert (im["file_name"], im["width"], im["height"]) == ("00000.png", 500, 500)
    K = np.asarray(im["K"])
    np.testing.assert_allclose(K, [[603.5535278320312, 0, 250], [0, 603.5535278320312, 250], [0, 0, 1]])
    raw = json.loads((folder / "00000.json").read_text())["objects"]
    assert [c["name"] for c in ls.categories][-1] == "Ketchup" and len(ls.categories) == 9
    for a, o in zip(ls.annotations, raw):
        T = _T(a)
        np.testing.assert_array_equal(T[:3, 3], o["location"])  # metres, unchanged
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
        assert a["visib_fract"] == o["visibility"] and a["px_count_visib"] == o["px_count_visib"]
        bx = o["bounding_box_minx_maxx_miny_maxy"]
        assert a["bbox"] == [bx[0], bx[2], bx[1] - bx[0], bx[3] - bx[2]]
        if abs(np.linalg.norm(o["quaternion_xyzw"]) - 1) < 1e-3:  # unscaled meshes: the quaternion is right
            np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(o["quaternion_xyzw"]).as_matrix(), atol=1e-6)


def test_nvisii_rotation_from_matrices_fits_the_cuboid(shared_real):
    """The exporter's quaternion is wrong for scaled meshes (|q| = 0.5); the rotation taken from
    camera_view_matrix and local_to_world_matrix reprojects the Ketchup cuboid to 0.01 px."""
    folder = shared_real / DOPE_SAMPLES / "nvisii_output_example"
    ls = dope.read(folder, Report(), None)
    K = np.asarray(ls.images[0]["K"])
    ketchup = [c["id"] for c in ls.categories if c["name"] == "Ketchup"][0]
    # sign pattern of DOPE's corners; the Ketchup cuboid's x, y, z are the mesh's -y, z, x
    S = np.array([[1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
                  [1, -1, -1]], float)
    S_mesh = np.stack([S[:, 2], -S[:, 0], S[:, 1]], axis=1)
    anns = [a for a in ls.annotations if a["category_id"] == ketchup]
    assert len(anns) == 14
    for a in anns:
        T, uv = _T(a), np.asarray(a["dope_projected_cuboid"])
        rows, rhs = [], []
        for i in range(8):  # ray_i x (R diag(S_i) h + t) = 0, linear in the half extents h
            r = np.linalg.solve(K, [uv[i, 0], uv[i, 1], 1.0])
            sk = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
            rows.append(sk @ T[:3, :3] @ np.diag(S_mesh[i]))
            rhs.append(-sk @ T[:3, 3])
        h = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        np.testing.assert_allclose(2 * h, [0.0645, 0.1486, 0.0434], atol=5e-4)
        pts = np.vstack([S_mesh * h, [0, 0, 0]])
        np.testing.assert_allclose(_project(K, T, pts), uv, atol=0.02)


# --- round trip --------------------------------------------------------------------------------


@pytest.mark.parametrize("sample", ["sample_data", "nvisii_output_example"])
def test_round_trip(shared_real, tmp_path, sample):
    folder = shared_real / DOPE_SAMPLES / sample
    a_ls = dope.read(folder, Report(), None)
    out = tmp_path / "out"
    out.mkdir()
    dope.write(a_ls, out)
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{im['id']:06d}{ext}" for im in a_ls.images for ext in (".json", ".png"))
    doc = json.loads((out / "000001.json").read_text())
    assert doc["camera_data"]["width"] == a_ls.images[0]["width"]
    b_ls = check(dope.read(out, Report(), None), Report(), out)
    assert [c["name"] for c in b_ls.categories] == [c["name"] for c in a_ls.categories]
    assert [(im["width"], im["height"], im.get("K")) for im in b_ls.images] == \
        [(im["width"], im["height"], im.get("K")) for im in a_ls.images]
    assert len(b_ls.annotations) == len(a_ls.annotations)
    for a, b in zip(a_ls.annotations, b_ls.annotations):
        Ta, Tb = _T(a), _T(b)
        np.testing.assert_allclose(Tb[:3, 3], Ta[:3, 3], rtol=0, atol=1e-9)
        np.testing.assert_allclose(Tb[:3, :3], Ta[:3, :3], rtol=0, atol=1e-9)
        np.testing.assert_allclose(b["dope_projected_cuboid"], a["dope_projected_cuboid"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(b["keypoints"], a["keypoints"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(b["bbox"], a["bbox"], rtol=0, atol=1e-9)
        assert b.get("visib_fract", 1.0) == a.get("visib_fract", 1.0)
        assert b.get("dope_name") == a.get("dope_name")


# --- conventions pinned with binpick's soap model ----------------------------------------------


@pytest.fixture(scope="module")
def soap():
    return object_model.load("soap").classes[0]


K_SYN = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 239.5], [0.0, 0.0, 1.0]])


def _soap_pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    T[:3, 3] = [0.03, -0.02, 0.40]
    return T


def test_soap_projection_written_as_dope_reads_back_plus_half_pixel(tmp_path, soap):
    assert soap.keypoint_names == dope.KEYPOINT_NAMES
    T = _soap_pose()
    uv = _project(K_SYN, T, soap.keypoints_obj)
    # DOPE's corner pattern: front = +z, top = +y, right = +x
    assert np.all(soap.keypoints_obj[:4, 2] > 0) and np.all(soap.keypoints_obj[4:8, 2] < 0)
    assert np.all(soap.keypoints_obj[[0, 1, 4, 5], 1] > 0) and np.all(soap.keypoints_obj[[0, 3, 4, 7], 0] > 0)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    src = tmp_path / "dope"
    src.mkdir()
    _write_doc(src / "000000.json", {"camera_data": {"width": 640, "height": 480}, "objects": [
        {"class": "soap", "visibility": 0.8, "location": list(T[:3, 3] * 100), "quaternion_xyzw": list(q),
         "projected_cuboid": uv.tolist()}]})
    cats = [{"id": 7, "name": "soap", "supercategory": "soap", "keypoints": list(soap.keypoint_names),
             "skeleton": [list(p) for p in soap.skeleton]}]
    ls = check(dope.read(src, Report(), cats), Report(), src, check_images=False)
    a = ls.annotations[0]
    assert a["category_id"] == 7 and a["visib_fract"] == 0.8
    np.testing.assert_allclose(_kp(a)[:, :2], uv + 0.5, atol=1e-9)
    assert np.all(_kp(a)[:, 2] == 2)
    np.testing.assert_allclose(_T(a), T, atol=1e-12)
    # the pose read back reprojects the model onto the keypoints (less the half pixel)
    np.testing.assert_allclose(_project(K_SYN, _T(a), soap.keypoints_obj), _kp(a)[:, :2] - 0.5, atol=1e-9)
    # a category listing the same names in another order gets them in its order
    perm = [8, 3, 0, 1, 2, 7, 6, 5, 4]
    cats2 = [dict(cats[0], keypoints=[soap.keypoint_names[j] for j in perm], skeleton=[])]
    a2 = dope.read(src, Report(), cats2).annotations[0]
    np.testing.assert_allclose(_kp(a2)[:, :2], uv[perm] + 0.5, atol=1e-9)


def test_writer_subtracts_half_pixel_and_writes_centimetres(tmp_path, soap):
    T = _soap_pose()
    uv = _project(K_SYN, T, soap.keypoints_obj)
    kps = np.column_stack([uv + 0.5, np.full(9, 2)]).reshape(-1).tolist()
    cat = {"id": 1, "name": "soap", "supercategory": "soap", "keypoints": list(soap.keypoint_names), "skeleton": []}
    ls = LabelSet(categories=[cat], images=[{"id": 3, "file_name": "a.png", "width": 640, "height": 480,
                                              "source": None, "K": K_SYN.tolist()}],
                  annotations=[{"id": 1, "image_id": 3, "category_id": 1, "bbox": [10.0, 20.0, 30.0, 40.0],
                                "area": 1200.0, "iscrowd": 0, "segmentation": [], "keypoints": kps,
                                "num_keypoints": 9, "T_cam_from_obj": T.tolist(), "visib_fract": 0.5,
                                "object_name": "soap"}])
    dope.write(ls, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000003.json"]
    doc = json.loads((tmp_path / "000003.json").read_text())
    assert doc["camera_data"] == {"width": 640, "height": 480,
                                  "intrinsics": {"fx": 600.0, "fy": 610.0, "cx": 319.5, "cy": 239.5}}
    o = doc["objects"][0]
    assert (o["class"], o["visibility"], o["name"], o["provenance"]) == ("soap", 0.5, "soap", "binpick")
    np.testing.assert_allclose(o["projected_cuboid"], uv, atol=1e-9)
    np.testing.assert_allclose(o["location"], T[:3, 3] * 100, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(o["quaternion_xyzw"]).as_matrix(), T[:3, :3], atol=1e-12)
    assert o["bounding_box_minx_maxx_miny_maxy"] == [10.0, 40.0, 20.0, 60.0]
    back = dope.read(tmp_path, Report(), None)
    np.testing.assert_allclose(back.images[0]["K"], K_SYN)
    np.testing.assert_allclose(_T(back.annotations[0]), T, atol=1e-12)


def test_writer_rejects_annotations_without_pose_or_cuboid(tmp_path):
    cat = {"id": 1, "name": "soap", "keypoints": list(dope.KEYPOINT_NAMES[:8]), "skeleton": []}
    base = {"id": 5, "image_id": 1, "category_id": 1, "bbox": [0, 0, 1, 1], "keypoints": [1.0, 1.0, 2] * 8}
    im = {"id": 1, "file_name": "a.png", "width": 10, "height": 10, "source": None}
    with pytest.raises(InputError) as exc:
        dope.write(LabelSet([cat], [im], [dict(base)]), tmp_path)
    assert exc.value.field == "T_cam_from_obj" and "annotation 5" in str(exc.value)
    with pytest.raises(InputError) as exc:
        dope.write(LabelSet([cat], [im], [dict(base, T_cam_from_obj=np.eye(4).tolist())]), tmp_path)
    assert exc.value.field == "keypoints" and "annotation 5" in str(exc.value) and "'center'" in str(exc.value)
    # with the original cuboid kept, the missing point comes from it
    ok = dict(base, T_cam_from_obj=np.eye(4).tolist(), dope_projected_cuboid=[[float(j), 0.0] for j in range(9)])
    dope.write(LabelSet([cat], [im], [ok]), tmp_path)
    cub = json.loads((tmp_path / "000001.json").read_text())["objects"][0]["projected_cuboid"]
    assert cub == [[0.5, 0.5]] * 8 + [[8.0, 0.0]]


# --- variants ----------------------------------------------------------------------------------


def test_blenderproc_variant_and_ndds_camera_settings(tmp_path, soap):
    T = _soap_pose()
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    T_gl = np.diag([1.0, -1, -1, 1]) @ T  # Blender camera: y up, z towards the viewer
    uv = _project(K_SYN, T, soap.keypoints_obj)
    bp = tmp_path / "bp"
    bp.mkdir()
    _write_doc(bp / "000000.json", {
        "camera_data": {"width": 640, "height": 480, "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 0.0, "cy": 0.0}},
        "objects": [{"class": "soap", "name": "soap_000", "visibility": 5321, "projected_cuboid": uv.tolist(),
                     "location": list(T_gl[:3, 3] * 100),
                     "quaternion_xyzw": list(Rotation.from_matrix(T_gl[:3, :3]).as_quat())}]})
    ls = dope.read(bp, Report(), None)
    a = ls.annotations[0]
    np.testing.assert_allclose(_T(a), T, atol=1e-12)
    assert "K" not in ls.images[0] and a["px_count_visib"] == 5321 and "visib_fract" not in a
    assert a["dope_name"] == "soap_000"
    # NDDS: intrinsics from _camera_settings.json; settings and sidecar files are not images
    nd = tmp_path / "ndds"
    nd.mkdir()
    _write_doc(nd / "_camera_settings.json", {"camera_settings": [{"name": "Viewpoint", "intrinsic_settings": {
        "resX": 640, "resY": 480, "fx": 600.0, "fy": 610.0, "cx": 319.5, "cy": 239.5, "s": 0},
        "captured_image_size": {"width": 640, "height": 480}}]})
    _write_doc(nd / "_object_settings.json", {"exported_object_classes": ["soap"]})
    _write_doc(nd / "meta.json", {"schema": "binpick.meta"})
    _write_doc(nd / "000000.json", {"camera_data": {}, "objects": [
        {"class": "soap", "location": list(T[:3, 3] * 100), "quaternion_xyzw": list(q),
         "projected_cuboid": uv.tolist()}]})
    ls = dope.read(nd, Report(), None)
    assert len(ls.images) == 1 and (ls.images[0]["width"], ls.images[0]["height"]) == (640, 480)
    np.testing.assert_allclose(ls.images[0]["K"], K_SYN)
    np.testing.assert_allclose(_T(ls.annotations[0]), T, atol=1e-12)


# --- rejections --------------------------------------------------------------------------------


def _valid_object() -> dict:
    return {"class": "soap", "visibility": 1.0, "location": [1.0, 2.0, 40.0], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0],
            "projected_cuboid": [[10.0 + j, 20.0 + j] for j in range(9)]}


def _drop(key):
    def f(o):
        del o[key]
    return f


BAD_OBJECTS = [
    ("location", _drop("location"), "missing"),
    ("quaternion_xyzw", _drop("quaternion_xyzw"), "missing"),
    ("projected_cuboid", _drop("projected_cuboid"), "missing"),
    ("projected_cuboid", lambda o: o.update(projected_cuboid=o["projected_cuboid"][:8]), "9 points"),
    ("projected_cuboid", lambda o: o.update(projected_cuboid=[[1.0, 2.0, 3.0]] * 9), "shape"),
    ("quaternion_xyzw", lambda o: o.update(quaternion_xyzw=[0.0, 0.0, 0.0, 0.0]), "unit quaternion"),
    ("quaternion_xyzw", lambda o: o.update(quaternion_xyzw=[0.0, 0.0, 0.0, 1.01]), "unit quaternion"),
    ("location", lambda o: o.update(location=[1.0, 2.0]), "shape"),
    ("class", lambda o: o.update({"class": "shampoo"}), "unknown class"),
]
CATS = [{"id": 1, "name": "soap", "keypoints": list(dope.KEYPOINT_NAMES), "skeleton": []}]


@pytest.mark.parametrize("field,mutate,words", BAD_OBJECTS, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD_OBJECTS)])
def test_bad_object_strict_and_lenient(tmp_path, field, mutate, words):
    bad = _valid_object()
    mutate(bad)
    _write_doc(tmp_path / "000000.json", {"camera_data": {"width": 64, "height": 48}, "objects": [_valid_object()]})
    _write_doc(tmp_path / "000001.json", {"camera_data": {"width": 64, "height": 48},
                                          "objects": [_valid_object(), bad]})
    with pytest.raises(InputError) as exc:
        dope.read(tmp_path, Report(), CATS)
    assert exc.value.file == str(tmp_path / "000001.json") and exc.value.field == field
    assert "objects[1] of 000001.json" in str(exc.value) and words in str(exc.value)
    report = Report(lenient=True)
    ls = dope.read(tmp_path, report, CATS)
    assert len(ls.images) == 2 and [a["image_id"] for a in ls.annotations] == [1, 2]
    assert [(p.file, p.record, p.field) for p in report.problems] == \
        [(str(tmp_path / "000001.json"), "objects[1] of 000001.json", field)]


def test_bad_documents(tmp_path):
    _write_doc(tmp_path / "000000.json", {"camera_data": {"width": 64, "height": 48}, "objects": [_valid_object()]})
    _write_doc(tmp_path / "000001.json", '{"camera_data": {}, "objects": [')
    with pytest.raises(InputError) as exc:
        dope.read(tmp_path, Report(), None)
    assert exc.value.file == str(tmp_path / "000001.json") and "not valid JSON" in str(exc.value)
    report = Report(lenient=True)
    ls = dope.read(tmp_path, report, None)
    assert len(ls.images) == 1 and len(report.problems) == 1
    _write_doc(tmp_path / "000001.json", {"camera_data": {}})
    with pytest.raises(InputError) as exc:
        dope.read(tmp_path, Report(), None)
    assert exc.value.field == "objects" and "missing" in str(exc.value)
    # no size in camera_data and no image beside it
    _write_doc(tmp_path / "000001.json", {"camera_data": {}, "objects": []})
    with pytest.raises(InputError) as exc:
        dope.read(tmp_path, Report(), None)
    assert exc.value.field == "camera_data.width/height"
    # categories whose keypoints are not DOPE's
    with pytest.raises(InputError) as exc:
        dope.read(tmp_path, Report(), [{"id": 1, "name": "soap", "keypoints": ["tip"], "skeleton": []}])
    assert exc.value.field == "categories[0].keypoints"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError) as exc:
        dope.read(empty, Report(), None)
    assert exc.value.field == "SRC"


def test_keypoints_outside_the_image_are_v0_and_kept(tmp_path):
    o = _valid_object()
    o["projected_cuboid"][0] = [-0.6, 5.0]   # COCO x = -0.1: outside
    o["projected_cuboid"][1] = [-0.5, 5.0]   # COCO x = 0: inside
    o["projected_cuboid"][2] = [63.4, 5.0]   # COCO x = 63.9 < 64: inside
    o["projected_cuboid"][3] = [63.5, 5.0]   # COCO x = 64: outside
    _write_doc(tmp_path / "000000.json", {"camera_data": {"width": 64, "height": 48}, "objects": [o]})
    a = dope.read(tmp_path, Report(), None).annotations[0]
    kp = _kp(a)
    assert list(kp[:4, 2]) == [0, 2, 2, 0] and list(kp[0]) == [0, 0, 0] and list(kp[3]) == [0, 0, 0]
    assert a["num_keypoints"] == 7
    assert a["dope_projected_cuboid"][0] == [-0.6, 5.0] and a["dope_projected_cuboid"][3] == [63.5, 5.0]
    assert a["bbox"] == [0.0, 5.5, 64.0, 23.0]  # box of all 9 points, clipped to the image
