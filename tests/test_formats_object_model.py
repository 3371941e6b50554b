"""Object model (object.yaml + mesh): built-ins, units, keypoint order, symmetries, golden, rejections."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats import object_model as om
from binpick_cli.geometry import transforms

GOLDEN = Path(__file__).parent / "golden" / "object_model"
BUILTINS = ["calcium_tablet", "l_bracket", "soap", "tissue", "usb_pack"]
BOX_EXTENTS_M = {
    "usb_pack": (0.100, 0.060, 0.010),
    "soap": (0.094, 0.058, 0.032),
    "calcium_tablet": (0.045, 0.045, 0.087),
    "tissue": (0.135, 0.100, 0.070),
    "l_bracket": (0.080, 0.040, 0.050),
}
DOPE_NAMES = ("front_top_right", "front_top_left", "front_bottom_left", "front_bottom_right",
              "rear_top_right", "rear_top_left", "rear_bottom_left", "rear_bottom_right", "center")


@pytest.fixture(scope="module")
def models():
    return {name: om.load(name) for name in BUILTINS}


def test_builtin_names():
    assert om.builtin_names() == BUILTINS


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_loads_with_extents_in_metres(models, name):
    m = models[name]
    assert m.name == name and m.unit == "m" and m.unit_scale_m == 1.0
    np.testing.assert_allclose(m.extent_m, BOX_EXTENTS_M[name], atol=1e-9)
    # the object frame is at the centre of the bounding box
    np.testing.assert_allclose((m.vertices_m.max(0) + m.vertices_m.min(0)) / 2, 0.0, atol=1e-9)
    assert m.vertices_m.dtype == np.float64 and m.vertices_m.shape[1] == 3
    assert m.faces.dtype == np.int32 and m.faces.shape[1] == 3 and len(m.faces) >= 12
    assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices_m)
    assert m.mass_kg > 0 and m.friction > 0
    assert m.mesh_file.is_file()
    assert m.symmetries_discrete.shape[1:] == (4, 4)
    for c in m.classes:
        assert c.keypoints_obj.shape == (len(c.keypoint_names), 3)
        for a, b in c.skeleton:
            assert 1 <= a <= len(c.keypoint_names) and 1 <= b <= len(c.keypoint_names)


def test_usb_pack_texture_and_l_bracket_collision(models):
    assert models["usb_pack"].texture_file is not None and models["usb_pack"].texture_file.is_file()
    assert models["l_bracket"].collision_file is not None and models["l_bracket"].collision_file.is_file()
    assert models["soap"].texture_file is None and models["soap"].collision_file is None


@pytest.mark.parametrize("name", ["soap", "calcium_tablet", "tissue"])
def test_dope_cuboid_keypoint_order(models, name):
    m = models[name]
    (c,) = m.classes
    assert c.keypoint_names == DOPE_NAMES
    h = np.asarray(BOX_EXTENTS_M[name]) / 2
    expected_signs = np.array([
        [+1, +1, +1],  # FrontTopRight
        [-1, +1, +1],  # FrontTopLeft
        [-1, -1, +1],  # FrontBottomLeft
        [+1, -1, +1],  # FrontBottomRight
        [+1, +1, -1],  # RearTopRight
        [-1, +1, -1],  # RearTopLeft
        [-1, -1, -1],  # RearBottomLeft
        [+1, -1, -1],  # RearBottomRight
        [0, 0, 0],     # Center
    ])
    np.testing.assert_allclose(c.keypoints_obj, expected_signs * h, atol=1e-12)
    # the 12 cuboid edges: front face, rear face, front-to-rear
    assert c.skeleton == ((1, 2), (2, 3), (3, 4), (4, 1), (5, 6), (6, 7), (7, 8), (8, 5),
                          (1, 5), (2, 6), (3, 7), (4, 8))


def test_soap_keypoints_literal(models):
    (c,) = models["soap"].classes
    np.testing.assert_allclose(c.keypoints_obj[0], [0.047, 0.029, 0.016], atol=1e-12)
    np.testing.assert_allclose(c.keypoints_obj[1], [-0.047, 0.029, 0.016], atol=1e-12)
    np.testing.assert_allclose(c.keypoints_obj[2], [-0.047, -0.029, 0.016], atol=1e-12)
    np.testing.assert_allclose(c.keypoints_obj[3], [0.047, -0.029, 0.016], atol=1e-12)
    np.testing.assert_allclose(c.keypoints_obj[6], [-0.047, -0.029, -0.016], atol=1e-12)
    np.testing.assert_allclose(c.keypoints_obj[8], [0.0, 0.0, 0.0], atol=1e-12)


def test_usb_pack_two_classes_by_view(models):
    m = models["usb_pack"]
    assert [c.name for c in m.classes] == ["usb_pack_front", "usb_pack_back"]
    np.testing.assert_array_equal(m.classes[0].view_normal_obj, [0, 0, 1])
    np.testing.assert_array_equal(m.classes[1].view_normal_obj, [0, 0, -1])
    assert m.class_for_view(np.array([0.0, 0.0, 1.0])) == 0
    assert m.class_for_view(np.array([0.0, 0.0, -1.0])) == 1
    assert m.class_for_view(np.array([0.6, -0.3, 0.2])) == 0
    assert m.class_for_view(np.array([0.6, 0.3, -0.2])) == 1
    # four corner keypoints on the face each class is seen from
    for c, z in zip(m.classes, (0.005, -0.005)):
        assert len(c.keypoint_names) == 4
        np.testing.assert_allclose(c.keypoints_obj[:, 2], z, atol=1e-12)
        np.testing.assert_allclose(np.abs(c.keypoints_obj[:, :2]), [[0.05, 0.03]] * 4, atol=1e-12)
    # single-class objects always answer 0
    assert models["soap"].class_for_view(np.array([0.0, 0.0, -1.0])) == 0


def _maps_vertex_set_onto_itself(T, verts, tol=1e-9):
    moved = transforms.apply(T, verts)
    d = np.linalg.norm(moved[:, None, :] - verts[None, :, :], axis=2)
    return bool(np.all(d.min(axis=1) <= tol))


@pytest.mark.parametrize("name", BUILTINS)
def test_discrete_symmetries_map_mesh_onto_itself(models, name):
    m = models[name]
    for T in m.symmetries_discrete:
        assert transforms.is_rigid(T, tol=1e-9)
        assert not np.allclose(T, np.eye(4))  # identity is excluded
        assert _maps_vertex_set_onto_itself(T, m.vertices_m), T
    # the symmetries are distinct
    S = m.symmetries_discrete.reshape(len(m.symmetries_discrete), 16)
    for i in range(len(S)):
        for j in range(i):
            assert not np.allclose(S[i], S[j])


def test_symmetry_check_can_fail(models):
    # the same check rejects a rotation that is not a symmetry of the box (90 deg about z for soap)
    T = transforms.make_T(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    assert not _maps_vertex_set_onto_itself(T, models["soap"].vertices_m)
    # but is one for the square-based calcium tablet box
    assert _maps_vertex_set_onto_itself(T, models["calcium_tablet"].vertices_m)


def test_symmetry_counts(models):
    counts = {n: len(models[n].symmetries_discrete) for n in BUILTINS}
    assert counts == {"calcium_tablet": 7, "l_bracket": 0, "soap": 3, "tissue": 3, "usb_pack": 3}


# ---------------------------------------------------------------- user models, units


def test_user_model_in_millimetres(tmp_path, shared_real):
    import open3d as o3d

    ply = shared_real / "pipes-bin-realsense" / "cad_models" / "Pipe_01.ply"
    if not ply.is_file():
        pytest.skip(f"{ply} not present")
    doc = {"schema": "binpick.object", "schema_version": 1, "name": "pipe_01", "unit": "mm", "mesh": str(ply),
           "mass_kg": 0.05,
           "classes": [{"name": "pipe", "keypoints": {"names": ["end_a", "end_b"], "points": [[0, 0, 39], [0, 0, -39]]},
                        "skeleton": [[1, 2]]}],
           "symmetry": {"discrete": [[[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]],
                                     [[1, 0, 0, 5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]],
                        "continuous": [{"axis": [0, 0, 3], "offset": [1, 2, 3]}]}}
    (tmp_path / "object.yaml").write_text(yaml.safe_dump(doc))
    m = om.load(tmp_path)
    raw = o3d.io.read_triangle_mesh(str(ply), enable_post_processing=False)
    np.testing.assert_array_equal(m.vertices_m, np.asarray(raw.vertices) * 0.001)
    np.testing.assert_array_equal(m.faces, np.asarray(raw.triangles))
    # independent route: the float32 x, y, z records right after the binary PLY header
    data = ply.read_bytes()
    start = data.index(b"end_header") + len(b"end_header")
    start += 2 if data[start:start + 2] == b"\r\n" else 1
    n = int(data.split(b"element vertex ")[1].split()[0])
    v_mm = np.frombuffer(data, dtype="<f4", count=3 * n, offset=start).reshape(n, 3).astype(np.float64)
    np.testing.assert_allclose(m.vertices_m, v_mm * 0.001, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.extent_m, [0.0332, 0.0332, 0.078], atol=1e-6)
    assert m.unit == "mm" and m.unit_scale_m == 0.001
    np.testing.assert_allclose(m.classes[0].keypoints_obj, [[0, 0, 0.039], [0, 0, -0.039]], atol=1e-15)
    # symmetry translations are scaled, rotations are not
    np.testing.assert_allclose(m.symmetries_discrete[1][:3, 3], [0.005, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(m.symmetries_discrete[0][:3, :3], np.diag([1.0, -1.0, -1.0]))
    (cont,) = m.symmetries_continuous
    np.testing.assert_allclose(cont["axis"], [0, 0, 1])
    np.testing.assert_allclose(cont["offset_m"], [0.001, 0.002, 0.003], atol=1e-15)
    # loading by the path of object.yaml gives the same model
    np.testing.assert_array_equal(om.load(tmp_path / "object.yaml").vertices_m, m.vertices_m)


@pytest.mark.parametrize("unit, scale", [("m", 1.0), ("cm", 0.01), ("mm", 0.001)])
def test_unit_scale_applies_to_vertices_and_keypoints(tmp_path, unit, scale):
    doc = yaml.safe_load((GOLDEN / "object.yaml").read_text())
    doc["unit"] = unit
    doc["mesh"] = str(GOLDEN / "box.obj")
    (tmp_path / "object.yaml").write_text(yaml.safe_dump(doc))
    m = om.load(tmp_path)
    np.testing.assert_allclose(m.extent_m, np.array([20.0, 10.0, 4.0]) * scale, rtol=1e-12)
    np.testing.assert_allclose(m.classes[0].keypoints_obj[2], np.array([10.0, 0.0, 0.0]) * scale, rtol=1e-12)
    np.testing.assert_allclose(m.symmetries_discrete[0][:3, 3], [20.0 * scale, 0, 0], rtol=1e-12)


# ---------------------------------------------------------------- golden


def test_golden_object_model_loads_to_literal_metres():
    m = om.load(GOLDEN)
    assert m.name == "golden_box" and m.unit == "mm"
    assert m.folder == GOLDEN and m.mesh_file == GOLDEN / "box.obj"
    assert m.texture_file is None and m.collision_file is None
    assert m.color_rgb == (0.25, 0.5, 0.75)
    assert m.mass_kg == 0.005 and m.friction == 0.6
    # vertex order is the mesh reader's business; the set of vertices and every triangle are pinned
    expected_vertices = np.array([[0, -5, -2], [20, -5, -2], [20, 5, -2], [0, 5, -2],
                                  [0, -5, 2], [20, -5, 2], [20, 5, 2], [0, 5, 2]], dtype=np.float64) * 0.001
    assert m.vertices_m.shape == (8, 3)
    np.testing.assert_allclose(np.array(sorted(map(tuple, m.vertices_m))),
                               np.array(sorted(map(tuple, expected_vertices))), atol=1e-15)
    obj_faces = np.array([[1, 3, 2], [1, 4, 3], [5, 6, 7], [5, 7, 8], [1, 2, 6], [1, 6, 5],
                          [4, 8, 7], [4, 7, 3], [1, 5, 8], [1, 8, 4], [2, 3, 7], [2, 7, 6]]) - 1
    np.testing.assert_allclose(m.vertices_m[m.faces], expected_vertices[obj_faces], atol=1e-15)
    np.testing.assert_allclose(m.extent_m, [0.020, 0.010, 0.004], atol=1e-15)
    top, bottom = m.classes
    assert top.name == "golden_box_top" and bottom.name == "golden_box_bottom"
    assert top.keypoint_names == ("top_a", "top_b", "centre")
    np.testing.assert_allclose(top.keypoints_obj, [[0.020, 0.005, 0.002], [0.0, 0.005, 0.002], [0.010, 0.0, 0.0]],
                               atol=1e-15)
    assert top.skeleton == ((1, 2), (2, 3))
    np.testing.assert_array_equal(top.view_normal_obj, [0.0, 0.0, 1.0])  # normalised from [0, 0, 2]
    assert bottom.keypoint_names == ("bottom_a",)
    np.testing.assert_allclose(bottom.keypoints_obj, [[0.020, -0.005, -0.002]], atol=1e-15)
    assert bottom.skeleton == ()
    np.testing.assert_allclose(m.symmetries_discrete, [[[-1, 0, 0, 0.020], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]],
                               atol=1e-15)
    assert m.symmetries_continuous == ()
    assert _maps_vertex_set_onto_itself(m.symmetries_discrete[0], m.vertices_m)
    assert m.class_for_view(np.array([0.0, 0.0, 1.0])) == 0 and m.class_for_view(np.array([0.0, 0.0, -1.0])) == 1


def test_save_yaml_round_trip(tmp_path):
    doc = yaml.safe_load((GOLDEN / "object.yaml").read_text())
    (tmp_path / "box.obj").write_bytes((GOLDEN / "box.obj").read_bytes())
    target = om.save_yaml(doc, tmp_path)
    assert target == tmp_path / "object.yaml"
    assert yaml.safe_load(target.read_text()) == doc
    a, b = om.load(tmp_path), om.load(GOLDEN)
    np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
    np.testing.assert_array_equal(a.symmetries_discrete, b.symmetries_discrete)
    assert [c.keypoint_names for c in a.classes] == [c.keypoint_names for c in b.classes]
    bad = dict(doc, schema_version=3)
    with pytest.raises(InputError, match="schema_version"):
        om.save_yaml(bad, tmp_path / "other")
    assert not (tmp_path / "other").exists()


# ---------------------------------------------------------------- rejections


def _user_model(tmp_path, edit=None, obj_text=None):
    doc = yaml.safe_load((GOLDEN / "object.yaml").read_text())
    (tmp_path / "box.obj").write_text(obj_text if obj_text is not None else (GOLDEN / "box.obj").read_text())
    if edit:
        edit(doc)
    (tmp_path / "object.yaml").write_text(yaml.safe_dump(doc))
    return tmp_path


def test_unknown_name_mentions_objects():
    with pytest.raises(InputError) as exc:
        om.load("no_such_object")
    assert "objects" in str(exc.value)
    assert exc.value.field == "objects"
    assert "usb_pack" in str(exc.value)  # lists the built-ins
    assert exc.value.exit_code == 2


def test_folder_without_object_yaml(tmp_path):
    with pytest.raises(InputError) as exc:
        om.load(tmp_path)
    assert "objects" in str(exc.value) and "object.yaml" in str(exc.value)


def test_mesh_without_faces(tmp_path):
    folder = _user_model(tmp_path, obj_text="v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(InputError) as exc:
        om.load(folder)
    assert exc.value.field == "mesh"
    assert "mesh:" in str(exc.value) and "object.yaml" in str(exc.value)


def test_missing_mesh_file(tmp_path):
    folder = _user_model(tmp_path, edit=lambda d: d.update(mesh="nowhere.obj"))
    with pytest.raises(InputError) as exc:
        om.load(folder)
    assert exc.value.field == "mesh" and "nowhere.obj" in str(exc.value)


def test_mesh_with_unsupported_suffix(tmp_path):
    folder = _user_model(tmp_path, edit=lambda d: d.update(mesh="box.txt"))
    (folder / "box.txt").write_text("v 0 0 0\n")
    with pytest.raises(InputError) as exc:
        om.load(folder)
    assert exc.value.field == "mesh"


def test_missing_optional_file(tmp_path):
    folder = _user_model(tmp_path, edit=lambda d: d.update(texture="missing.png"))
    with pytest.raises(InputError) as exc:
        om.load(folder)
    assert exc.value.field == "texture"


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.pop("schema_version"), "schema_version"),
    (lambda d: d.update(schema="binpick.camera"), "schema"),
    (lambda d: d.pop("mass_kg"), "mass_kg"),
    (lambda d: d.update(mass_kg=-1), "mass_kg"),
    (lambda d: d.update(friction=0), "friction"),
    (lambda d: d.pop("mesh"), "mesh"),
    (lambda d: d.update(unit="inch"), "unit"),
    (lambda d: d.update(classes=[]), "classes"),
    (lambda d: d["classes"][0].update(skeleton=[[1, 4]]), "classes[0].skeleton[0]"),
    (lambda d: d["classes"][0].update(skeleton=[[1, 2], [0, 1]]), "classes[0].skeleton[1]"),
    (lambda d: d["classes"][0].update(skeleton=[[1, 2, 3]]), "classes[0].skeleton[0]"),
    (lambda d: d["classes"][0].pop("name"), "classes[0].name"),
    (lambda d: d["classes"][0]["keypoints"].update(points=[[0, 0, 0], [1, 1, 1]]), "classes[0].keypoints.points"),
    (lambda d: d["classes"][0]["keypoints"].update(points=[[0, 0], [1, 1], [2, 2]]), "classes[0].keypoints.points"),
    (lambda d: d["classes"][0]["keypoints"].pop("points"), "classes[0].keypoints.points"),
    (lambda d: d["classes"][1].update(view_normal_obj=[0, 1]), "classes[1].view_normal_obj"),
    (lambda d: d["classes"][1].pop("view_normal_obj"), "classes"),
    (lambda d: d["symmetry"].update(discrete=[[[1, 0, 0], [0, 1, 0], [0, 0, 1]]]), "symmetry.discrete[0]"),
    (lambda d: d["symmetry"].update(continuous=[{"offset": [0, 0, 0]}]), "symmetry.continuous[0].axis"),
])
def test_rejections_name_the_field(tmp_path, edit, field):
    folder = _user_model(tmp_path, edit=edit)
    with pytest.raises(InputError) as exc:
        om.load(folder)
    assert exc.value.field == field
    assert f"{field}:" in str(exc.value)
    assert str(folder / "object.yaml") in str(exc.value)


def test_rejects_non_mapping_and_broken_yaml(tmp_path):
    (tmp_path / "object.yaml").write_text("- just\n- a list\n")
    with pytest.raises(InputError):
        om.load(tmp_path)
    (tmp_path / "object.yaml").write_text("name: [unclosed\n")
    with pytest.raises(InputError, match="YAML"):
        om.load(tmp_path)
