"""Golden matrices that pin which side each transform of the robot chain sits on (paper 000 eq. 10,
paper 001 eqs. 4-6)."""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.geometry import chain, rotations, transforms

# camera 0.8 m above the base origin looking straight down (x along base x, y along base -y)
T_BASE_FROM_CAM = np.array([[1.0, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, 0.8], [0, 0, 0, 1]])
# object 0.6 m in front of the camera, turned 90 degrees about the optical axis
T_CAM_FROM_OBJ = np.array([[0.0, -1, 0, 0.01], [1, 0, 0, -0.02], [0, 0, 1, 0.6], [0, 0, 0, 1]])


def test_object_in_base_golden():
    T = chain.T_base_from_obj(T_BASE_FROM_CAM, T_CAM_FROM_OBJ)
    golden = np.array([[0.0, -1, 0, 0.51], [-1, 0, 0, 0.02], [0, 0, -1, 0.2], [0, 0, 0, 1]])
    assert np.allclose(T, golden, rtol=0, atol=1e-15)
    # the object's origin, seen by the camera at (0.01, -0.02, 0.6), is 0.2 m above the base
    assert np.allclose(transforms.apply(T, np.zeros((1, 3)))[0], [0.51, 0.02, 0.2])


def test_eye_in_hand_and_eye_to_hand():
    T_base_from_flange = transforms.make_T(rotations.matrix_from_axis_angle([0, 0, 1], np.pi / 2), [0.3, 0.0, 0.5])
    T_flange_from_cam = transforms.make_T(np.eye(3), [0.0, 0.0, 0.1])
    T = chain.T_base_from_cam("eye_in_hand", T_flange_from_cam, T_base_from_flange)
    assert np.allclose(T[:3, 3], [0.3, 0.0, 0.6])  # 10 cm along the flange's z, which is the base's z
    assert np.allclose(chain.T_base_from_cam("eye_to_hand", T_BASE_FROM_CAM), T_BASE_FROM_CAM)
    with pytest.raises(ValueError):
        chain.T_base_from_cam("eye_in_hand", T_flange_from_cam)
    with pytest.raises(ValueError):
        chain.T_base_from_cam("eye_on_table", T_flange_from_cam)


def test_control_values_quaternion_xyzw():
    v = chain.control_values(transforms.make_T(rotations.matrix_from_axis_angle([0, 0, 1], np.pi / 2), [1, 2, 3]))
    assert np.allclose(v["quat_xyzw"], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    assert v["translation_m"] == [1.0, 2.0, 3.0]
    # paper 001 eq. 5 is the transpose of the active matrix of (x, y, z, w)
    x, y, z, w = v["quat_xyzw"]
    eq5 = np.array([[1 - 2 * y * y - 2 * z * z, 2 * x * y + 2 * w * z, 2 * x * z - 2 * w * y],
                    [2 * x * y - 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z + 2 * w * x],
                    [2 * x * z + 2 * w * y, 2 * y * z - 2 * w * x, 1 - 2 * x * x - 2 * y * y]])
    assert np.allclose(eq5.T, rotations.matrix_from_axis_angle([0, 0, 1], np.pi / 2))
