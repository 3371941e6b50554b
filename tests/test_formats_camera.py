"""Camera preset / intrinsics file (binpick.camera): presets, round trip, golden file, rejections."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats import camera as camfmt

GOLDEN = Path(__file__).parent / "golden" / "camera.yaml"


def assert_same_camera(a: camfmt.Camera, b: camfmt.Camera):
    assert (a.name, a.width_px, a.height_px, a.depth_min_m, a.depth_max_m) == \
        (b.name, b.width_px, b.height_px, b.depth_min_m, b.depth_max_m)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.dist, b.dist)


def test_builtin_presets_load():
    assert {"realsense_d435_640x480", "kinect_v1_640x480"} <= set(camfmt.builtin_names())
    rs = camfmt.load("realsense_d435_640x480")
    assert rs.name == "realsense_d435_640x480"
    assert (rs.width_px, rs.height_px) == (640, 480)
    np.testing.assert_array_equal(rs.K, [[611.028564453125, 0.0, 321.5130615234375],
                                         [0.0, 611.33837890625, 240.90025329589844],
                                         [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(rs.dist, np.zeros(5))
    assert (rs.depth_min_m, rs.depth_max_m) == (0.105, 3.0)
    kin = camfmt.load("kinect_v1_640x480")
    assert (kin.width_px, kin.height_px) == (640, 480)
    np.testing.assert_array_equal(kin.K, [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    assert (kin.depth_min_m, kin.depth_max_m) == (0.4, 4.0)
    for cam in (rs, kin):
        assert cam.K.dtype == np.float64 and cam.K.shape == (3, 3)
        assert cam.dist.dtype == np.float64 and cam.dist.shape == (5,)


def test_golden_file_loads_to_literal_values():
    cam = camfmt.load(GOLDEN)
    assert cam.name == "golden_cam"
    assert cam.width_px == 320 and cam.height_px == 240
    np.testing.assert_array_equal(cam.K, [[300.5, 0.0, 159.25], [0.0, 301.75, 119.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(cam.dist, [0.1, -0.05, 0.001, -0.002, 0.01])
    assert cam.depth_min_m == 0.2 and cam.depth_max_m == 2.5


def test_save_load_round_trip(tmp_path):
    cam = camfmt.Camera(name="rt", width_px=64, height_px=48,
                        K=np.array([[50.125, 0.5, 31.5], [0.0, 50.0625, 23.5], [0.0, 0.0, 1.0]]),
                        dist=np.array([0.01, -0.002, 0.0003, 0.0, -1e-5]), depth_min_m=0.15, depth_max_m=1.25)
    out = tmp_path / "cam.yaml"
    camfmt.save(cam, out)
    back = camfmt.load(out)
    assert_same_camera(back, cam)
    doc = yaml.safe_load(out.read_text())
    assert doc["schema"] == "binpick.camera" and doc["schema_version"] == 1
    # the golden file round-trips as well
    camfmt.save(camfmt.load(GOLDEN), tmp_path / "g.yaml")
    assert_same_camera(camfmt.load(tmp_path / "g.yaml"), camfmt.load(GOLDEN))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.yaml", "g.yaml"]


def test_json_camera_file(tmp_path):
    doc = yaml.safe_load(GOLDEN.read_text())
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(doc))
    assert_same_camera(camfmt.load(p), camfmt.load(GOLDEN))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="JSON"):
        camfmt.load(bad)


def test_defaults_for_optional_fields(tmp_path):
    doc = yaml.safe_load(GOLDEN.read_text())
    for key in ("dist", "depth_min_m", "depth_max_m", "name"):
        del doc[key]
    cam = camfmt.validate(doc, tmp_path / "mycam.yaml")
    np.testing.assert_array_equal(cam.dist, np.zeros(5))
    assert (cam.depth_min_m, cam.depth_max_m) == (0.1, 3.0)
    assert cam.name == "mycam"


def _golden_doc():
    return yaml.safe_load(GOLDEN.read_text())


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.pop("schema_version"), "schema_version"),
    (lambda d: d.update(schema="binpick.object"), "schema"),
    (lambda d: d.pop("K"), "K"),
    (lambda d: d.update(K=[[300.0, 0.0, 160.0], [0.0, 300.0, 120.0]]), "K"),
    (lambda d: d.update(K=[[300.0, 0.0], [0.0, 300.0, 120.0], [0, 0, 1]]), "K"),
    (lambda d: d.update(K=[["a", 0, 1], [0, 1, 1], [0, 0, 1]]), "K"),
    (lambda d: d.update(K=[[-300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0, 0, 1]]), "K"),
    (lambda d: d.update(K=[[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0, 0, 2]]), "K"),
    (lambda d: d.update(dist=[0.1, 0.0, 0.0, 0.0]), "dist"),
    (lambda d: d.update(dist=[0.0] * 8), "dist"),
    (lambda d: d.update(dist=["a", "b", "c", "d", "e"]), "dist"),
    (lambda d: d.pop("image_width_px"), "image_width_px"),
    (lambda d: d.update(image_height_px=0), "image_height_px"),
    (lambda d: d.update(image_height_px=240.0), "image_height_px"),
    (lambda d: d.update(depth_min_m=3.0), "depth_min_m"),
    (lambda d: d.update(depth_min_m="near"), "depth_min_m"),
    (lambda d: d.update(depth_max_m="far"), "depth_max_m"),
])
def test_rejections_name_the_field(tmp_path, edit, field):
    doc = _golden_doc()
    edit(doc)
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError) as exc:
        camfmt.load(p)
    assert exc.value.field == field
    assert f"{field}:" in str(exc.value)
    assert str(p) in str(exc.value)
    assert exc.value.exit_code == 2


def test_rejects_unknown_preset_and_bad_documents(tmp_path):
    with pytest.raises(InputError) as exc:
        camfmt.load("no_such_camera")
    assert "realsense_d435_640x480" in str(exc.value)  # lists the presets
    assert exc.value.field == "camera"
    with pytest.raises(InputError):
        camfmt.load(tmp_path / "missing.yaml")
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(InputError):
        camfmt.load(listy)
    broken = tmp_path / "broken.yaml"
    broken.write_text("K: [1, 2\n")
    with pytest.raises(InputError, match="YAML"):
        camfmt.load(broken)
