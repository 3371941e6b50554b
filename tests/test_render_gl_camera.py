"""The OpenCV -> pybullet camera mapping, pinned by golden numbers and by rendering single parts."""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.formats import object_model
from binpick_cli.geometry import camera, raster, rotations, transforms
from binpick_cli.render import annotate, gl_camera


def test_projection_matrix_golden():
    K = camera.make_K(600.0, 500.0, 300.0, 200.0)
    P = gl_camera.projection_matrix(K, 640, 480, 0.1, 10.0)
    expected = np.array([
        [2 * 600 / 640, 0.0, 1 - 2 * 300 / 640, 0.0],
        [0.0, 2 * 500 / 480, 2 * 201 / 480 - 1, 0.0],
        [0.0, 0.0, -10.1 / 9.9, -2 * 10 * 0.1 / 9.9],
        [0.0, 0.0, -1.0, 0.0],
    ])
    np.testing.assert_allclose(P, expected, rtol=0, atol=1e-12)


def test_view_matrix_maps_cv_camera_to_gl_eye():
    T_world_from_cam = transforms.make_T(rotations.matrix_from_axis_angle([1, 0, 0], np.pi), [0.1, -0.2, 0.8])
    view, _ = gl_camera.pybullet_matrices(camera.make_K(500, 500, 320, 240), T_world_from_cam, 640, 480, 0.1, 5)
    V = np.asarray(view).reshape(4, 4).T  # pybullet lists are column-major
    p_world = np.array([0.1, -0.2, 0.3, 1.0])  # 0.5 m in front of the camera (camera looks down -z_world)
    p_eye = V @ p_world
    np.testing.assert_allclose(p_eye, [0, 0, -0.5, 1], atol=1e-12)  # OpenGL eye: z backwards


def test_depth_from_zbuffer():
    n, f = 0.05, 3.0
    z = np.array([[0.3, 1.7]])
    zbuf = (1 / n - 1 / z) / (1 / n - 1 / f)  # the non-linear buffer value of depth z
    np.testing.assert_allclose(gl_camera.depth_from_zbuffer(zbuf, n, f), z, rtol=1e-6)
    assert gl_camera.depth_from_zbuffer(np.array([[1.0]]), n, f)[0, 0] == 0.0


@pytest.mark.parametrize("name", ["soap", "usb_pack", "l_bracket"])
def test_rendered_part_matches_projection(name, tmp_path):
    """Clean depth back-projects onto the mesh (micrometres), and the rendered mask is the
    K-projected silhouette, pixel for pixel (annotate's crop, and geometry.raster's over the frame). l_bracket has its centre of
    mass away from its frame origin, which pins the COM handling of the pose read-back."""
    import open3d as o3d

    from binpick_cli.render.scene import BinWorld

    m = object_model.load(name)
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(m.vertices_m.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    K = camera.make_K(611.0, 611.3, 321.5, 240.9)
    eye = [0.02, 0.01, 0.6]
    T_world_from_cam = transforms.make_T(rotations.look_at_matrix(eye, [0, 0, 0.1], [0, 1, 0]), eye)
    rng = np.random.default_rng(1)
    for _ in range(3):
        T_world_from_obj = transforms.make_T(rotations.random_rotation(rng), [*rng.uniform(-0.05, 0.05, 2), 0.1])
        with BinWorld((0.4, 0.3, 0.15), 0.01, 240, tmp_path) as world:
            body = world.add_part(0, m, T_world_from_obj)
            np.testing.assert_allclose(world.T_world_from_obj(body), T_world_from_obj, atol=1e-6)
            _, depth, seg = world.render(K, T_world_from_cam, 640, 480, 0.05, 3.0)
        T_cam_from_obj = transforms.invert(T_world_from_cam) @ T_world_from_obj
        visible = seg == body.body_id
        pts, _ = camera.depth_to_points(K, depth, visible)
        d = sc.compute_distance(o3d.core.Tensor(transforms.apply(transforms.invert(T_cam_from_obj), pts).astype(np.float32)))
        assert d.numpy().max() < 5e-5
        # both silhouettes sample the pixel centres as the renderer does: the very same pixels (a
        # half-pixel convention error would flip ~4 % of them)
        assert np.array_equal(annotate.silhouette(m, T_cam_from_obj, K, 640, 480), visible)
        # and over the whole frame, unclipped triangles
        uv = camera.project_T(K, T_cam_from_obj, m.vertices_m)[0]
        assert np.array_equal(raster.fill_triangles(uv[m.faces], 480, 640), visible)


@pytest.mark.parametrize("name", object_model.builtin_names())
def test_builtin_meshes_are_closed_and_outward(name):
    """TinyRenderer culls back faces, so built-in meshes must wind outwards (positive volume equal
    to the part's real volume)."""
    from binpick_cli.render.scene import mesh_centroid_volume

    m = object_model.load(name)
    v, f = m.vertices_m, m.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    signed = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)
    expected = {"usb_pack": 0.1 * 0.06 * 0.01, "soap": 0.094 * 0.058 * 0.032, "calcium_tablet": 0.045 * 0.045 * 0.087,
                "tissue": 0.135 * 0.1 * 0.07, "l_bracket": 0.08 * 0.04 * 0.006 + 0.006 * 0.04 * 0.044}[name]
    assert signed == pytest.approx(expected, rel=1e-4)
    com, vol = mesh_centroid_volume(v, f)
    assert vol == pytest.approx(expected, rel=1e-4)


def test_a_texture_is_loaded_once_per_world(tmp_path):
    import cv2

    from binpick_cli.render.scene import BinWorld

    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), np.full((8, 8, 3), 40, np.uint8))
    cv2.imwrite(str(b), np.full((8, 8, 3), 200, np.uint8))
    with BinWorld((0.4, 0.3, 0.15), 0.01, 240, tmp_path / "meshes") as world:
        ta = world.load_texture(a)
        assert world.load_texture(a) == ta and world.load_texture(b) != ta
