"""The robot-frame chain: where the camera is for each hand-eye setup, and the values a robot
controller takes. Every later stage composes transforms through these functions.

Paper notation -> ours. Paper 000 eq. 10 writes OBT = OCT.CTT.TBT with OCT the object in the
camera, CTT the camera in the tool and TBT the tool in the base; read as our column-vector
transforms (`p_dst = T_dst_from_src @ p_src`) the product runs the other way:
    T_base_from_obj = T_base_from_tool @ T_tool_from_cam @ T_cam_from_obj.
Paper 001 eq. 4 (wH = cH.eH.wH, camera -> end effector -> world) is the same chain with the
flange as the end effector. Eye-to-hand replaces the first two factors by the fixed
T_base_from_cam.
"""

from __future__ import annotations

import numpy as np

from binpick_cli.geometry import rotations

SETUPS = ("eye_in_hand", "eye_to_hand")


def T_base_from_cam(setup: str, T_handeye: np.ndarray, T_base_from_flange: np.ndarray | None = None) -> np.ndarray:
    """Camera pose in the robot base frame (4,4). eye_in_hand: T_handeye = T_flange_from_cam and
    the robot's T_base_from_flange at capture time is required; eye_to_hand: T_handeye =
    T_base_from_cam (the flange pose is not used)."""
    T_handeye = np.asarray(T_handeye, dtype=np.float64)
    if setup == "eye_in_hand":
        if T_base_from_flange is None:
            raise ValueError("eye_in_hand needs the robot's T_base_from_flange at capture time")
        return np.asarray(T_base_from_flange, dtype=np.float64) @ T_handeye
    if setup == "eye_to_hand":
        return T_handeye.copy()
    raise ValueError(f"setup: expected one of {', '.join(SETUPS)}, got {setup!r}")


def T_base_from_obj(T_base_from_cam_: np.ndarray, T_cam_from_obj: np.ndarray) -> np.ndarray:
    """Object pose in the base frame (4,4): T_base_from_cam @ T_cam_from_obj (paper 000 eq. 10)."""
    return np.asarray(T_base_from_cam_, dtype=np.float64) @ np.asarray(T_cam_from_obj, dtype=np.float64)


def control_values(T_base_from_x: np.ndarray) -> dict[str, list[float]]:
    """What a robot controller takes for a target frame (paper 001 eqs. 5-6): the translation in
    metres and the rotation as a unit quaternion (x, y, z, w), Hamilton convention as ROS and
    pybullet use it, w >= 0. (Eq. 5 prints the matrix of that quaternion transposed, i.e. the
    passive form; this is the active rotation of T's columns.)"""
    T = np.asarray(T_base_from_x, dtype=np.float64)
    q = rotations.quat_xyzw_from_matrix(T[:3, :3])
    return {"translation_m": [float(v) for v in T[:3, 3]], "quat_xyzw": [float(v) for v in q]}
