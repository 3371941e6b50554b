"""sim/robot.py: the merged URDF, FK/IK, path checks, simulated motion with holds, and picks
with a parallel jaw and a suction cup in a BinWorld (Panda of pybullet_data, base as in the
simulate-pick default: world (0, -0.52, 0), +90 deg about z)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats import gripper as gripper_fmt
from binpick_cli.geometry import rotations, transforms
from binpick_cli.grasp.gripper import ParallelJaw
from binpick_cli.render.scene import BinWorld
from binpick_cli.sim import robot as robot_mod
from binpick_cli.sim.robot import Robot, RobotParams

T_WORLD_FROM_BASE = transforms.make_T(rotations.matrix_from_axis_angle([0, 0, 1], np.pi / 2), [0.0, -0.52, 0.0])
DOWN = np.diag([1.0, -1.0, -1.0])  # TCP z (approach) straight down, x along world x
BOX_HALF_M = 0.02


@pytest.fixture
def make(tmp_path):
    """make(gripper_name) -> (world, robot); every world is closed at the end."""
    worlds = []

    def _make(name: str, params: RobotParams | None = None):
        world = BinWorld((0.4, 0.3, 0.15), 0.01, 240.0, tmp_path / "meshes")
        worlds.append(world)
        robot = Robot(world, gripper_fmt.load(name), params or RobotParams(), T_WORLD_FROM_BASE, tmp_path / "robot")
        return world, robot

    yield _make
    for w in worlds:
        w.close()


def add_box(world, half_m, xyz, mass_kg: float, friction: float = 0.8) -> int:
    p, c = world.p, world.client
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_m), physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half_m), physicsClientId=c)
    bid = p.createMultiBody(mass_kg, col, vis, basePosition=list(xyz), physicsClientId=c)
    p.changeDynamics(bid, -1, lateralFriction=friction, physicsClientId=c)
    return bid


def floor_box(world, mass_kg: float = 0.1, xy=(0.05, 0.02)) -> int:
    """A 4 cm cube resting on the bin floor, settled."""
    bid = add_box(world, [BOX_HALF_M] * 3, [xy[0], xy[1], world.bin_floor_z + BOX_HALF_M], mass_kg)
    for _ in range(30):
        world.p.stepSimulation(physicsClientId=world.client)
    return bid


def z_of(world, bid: int) -> float:
    return world.p.getBasePositionAndOrientation(bid, physicsClientId=world.client)[0][2]


def pick(world, robot, bid: int, xy=(0.05, 0.02)) -> dict:
    """Top-down pick of the floor box: pre-grasp 10 cm above, straight down, grip, lift 10 cm."""
    top = world.bin_floor_z + 2 * BOX_HALF_M
    # parallel jaw: fingertips 5 mm above the floor; suction: the lip on the top face
    z = world.bin_floor_z + 0.005 if isinstance(robot.gripper, ParallelJaw) else top
    T_grasp = transforms.make_T(DOWN, [xy[0], xy[1], z])
    T_pre = T_grasp.copy()
    T_pre[2, 3] += 0.10
    q_pre = robot.ik(T_pre)
    assert q_pre is not None
    assert robot.move_joints(q_pre)["reached"]
    down = robot.move_line(T_grasp)
    assert down["reached"] and not down["ik_failed"]
    z0 = z_of(world, bid)
    out = {"down": down}
    if isinstance(robot.gripper, ParallelJaw):
        out["grip"] = robot.close_gripper()
        out["held_after_grip"] = robot.holding()
    else:
        out["held_after_grip"] = robot.suction_on([bid])
    T_up = T_grasp.copy()
    T_up[2, 3] += 0.10
    out["up"] = robot.move_line(T_up)
    out["rise_m"] = z_of(world, bid) - z0
    out["held"] = robot.holding()
    return out


# -- params, fit, URDF ---------------------------------------------------------------------------------
def test_params_validation():
    with pytest.raises(ValueError, match="^max_joint_speed_rad_s: "):
        RobotParams(max_joint_speed_rad_s=0.0)
    with pytest.raises(ValueError, match="^suction_rays: "):
        RobotParams(suction_rays=2)
    with pytest.raises(ValueError, match="^home_q: "):
        RobotParams(home_q=())


def test_check_fit_rejects_a_long_finger(tmp_path):
    doc = gripper_fmt.to_doc(gripper_fmt.load("robotiq_2f85"))
    doc["finger"]["length"] = 1.0
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(doc))
    g = gripper_fmt.load(path)
    with pytest.raises(InputError) as exc:
        robot_mod.check_fit(g, RobotParams(), path)
    assert exc.value.field == "gripper" and exc.value.file == str(path)
    assert "1.100" in str(exc.value) and "0.350" in str(exc.value)
    robot_mod.check_fit(gripper_fmt.load("robotiq_2f85"), RobotParams(), "robotiq_2f85")  # fits


def test_build_urdf_errors(tmp_path):
    g = gripper_fmt.load("suction_30mm")
    with pytest.raises(InputError) as exc:
        robot_mod.build_urdf(RobotParams(urdf=str(tmp_path / "none.urdf")), g, tmp_path)
    assert exc.value.field == "robot_urdf"
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link name='a'>")
    with pytest.raises(InputError) as exc:
        robot_mod.build_urdf(RobotParams(urdf=str(bad)), g, tmp_path)
    assert exc.value.field == "robot_urdf"
    with pytest.raises(InputError) as exc:
        robot_mod.build_urdf(RobotParams(flange_link="panda_link99"), g, tmp_path)
    assert exc.value.field == "robot_flange_link"


def test_build_urdf_drops_the_hand_and_adds_the_tool(tmp_path):
    import xml.etree.ElementTree as ET

    out = robot_mod.build_urdf(RobotParams(), gripper_fmt.load("robotiq_2f85"), tmp_path)
    root = ET.parse(out).getroot()
    links = {el.get("name") for el in root.findall("link")}
    assert "panda_hand" not in links and "panda_leftfinger" not in links and "panda_link8" in links
    assert {"tool_palm", "tool_finger_1", "tool_finger_2", "tool_tcp"} <= links
    fingers = {j.get("name"): j for j in root.findall("joint") if j.get("type") == "prismatic"}
    assert set(fingers) == {"tool_finger_1_joint", "tool_finger_2_joint"}
    lim = fingers["tool_finger_1_joint"].find("limit")
    assert float(lim.get("lower")) == 0.0 and float(lim.get("upper")) == pytest.approx(0.0425)
    assert float(lim.get("effort")) == 235.0
    for mesh in root.iter("mesh"):
        assert mesh.get("filename").startswith("/")


@pytest.mark.parametrize("name", ["robotiq_2f85", "franka_hand", "suction_30mm"])
def test_tool_tcp_sits_at_the_tool_length(make, name):
    world, robot = make(name)
    g = robot.gripper
    expected = g.finger_length_m + g.palm_height_m if isinstance(g, ParallelJaw) else g.cup_height_m + g.body_length_m
    T_flange = robot._link_T(robot.flange_link)
    T_flange_from_tcp = transforms.invert(T_flange) @ robot.T_world_from_tcp()
    assert np.allclose(T_flange_from_tcp[:3, 3], [0.0, 0.0, expected], atol=1e-6)
    assert np.allclose(T_flange_from_tcp[:3, :3], np.eye(3), atol=1e-6)
    assert np.allclose(robot.T_flange_from_tcp, T_flange_from_tcp, atol=1e-6)
    assert len(robot.arm_joints) == 7 and np.allclose(robot.q(), RobotParams().home_q)
    if isinstance(g, ParallelJaw):
        assert len(robot.finger_joints) == 2 and robot.opening_m() == pytest.approx(g.max_opening_m)
    else:
        assert robot.finger_joints == [] and robot.cup_link is not None


def test_home_q_length_must_match_the_arm(make):
    with pytest.raises(InputError) as exc:
        make("suction_30mm", RobotParams(home_q=(0.0, 0.0, 0.0)))
    assert exc.value.field == "robot_home_q"


# -- kinematics and path checks ------------------------------------------------------------------------
def test_fk_ik_round_trip_and_unreachable(make):
    world, robot = make("robotiq_2f85")
    T = transforms.make_T(DOWN @ rotations.matrix_from_axis_angle([0, 0, 1], 0.4), [0.08, -0.05, 0.12])
    q_before = robot.q()
    q = robot.ik(T)
    assert q is not None
    assert np.array_equal(robot.q(), q_before)  # ik leaves the state alone
    T_fk = robot.T_world_from_tcp(q)
    assert np.array_equal(robot.q(), q_before)
    assert np.linalg.norm(T_fk[:3, 3] - T[:3, 3]) < RobotParams().ik_tol_m
    assert np.degrees(rotations.angle_between_rad(T_fk[:3, :3], T[:3, :3])) < RobotParams().ik_tol_deg
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    assert np.array_equal(robot.ik(T), q)  # deterministic
    far = transforms.make_T(DOWN, [2.0, 0.0, 0.2])
    assert robot.ik(far) is None


def test_path_collision(make):
    world, robot = make("robotiq_2f85")
    q_a = robot.ik(transforms.make_T(DOWN, [-0.12, 0.0, 0.25]))
    q_b = robot.ik(transforms.make_T(DOWN, [0.12, 0.0, 0.25]))
    assert q_a is not None and q_b is not None
    path = np.stack([q_a, q_b])
    bin_ids = [b for k, b in world.static_ids.items() if k != "floor"]
    q_before = robot.q()
    assert robot.path_collision(path, bin_ids, 0.01) is None
    # a static slab across the TCP's way at mid path
    slab = add_box(world, [0.01, 0.1, 0.1], [0.0, 0.0, 0.25], 0.0)
    hit = robot.path_collision(path, bin_ids + [slab], 0.01)
    assert hit is not None and hit["body"] == slab and hit["index"] == 1
    assert hit["link"].startswith("tool_") and hit["distance_m"] <= 0.01
    assert np.array_equal(robot.q(), q_before)
    # the slab's own position: the start of the path is clear of it, so not before the first step
    assert robot.path_collision(path[:1], [slab], 0.01) is None


# -- motion --------------------------------------------------------------------------------------------
def test_move_joints_hold_and_resume(make):
    world, robot = make("suction_30mm")
    q_target = robot.ik(transforms.make_T(DOWN, [0.1, 0.05, 0.2]))
    hold_from, hold_to = 0.2, 0.7

    def on_step(t):
        return "hold" if hold_from <= t < hold_to else None

    res = robot.move_joints(q_target, on_step=on_step)
    assert res["reached"]
    assert len(res["stops"]) == 1
    stop = res["stops"][0]
    assert stop["detected_s"] == pytest.approx(hold_from, abs=world.dt + 1e-9)
    assert 0 < stop["latency_s"] < 0.5
    assert res["held_s"] == pytest.approx(hold_to - hold_from, abs=2 * world.dt)
    assert np.max(np.abs(robot.q() - q_target)) < 0.01
    # without a hold the same move takes held_s less simulated time
    world2, robot2 = make("suction_30mm")
    res2 = robot2.move_joints(q_target)
    assert res2["reached"] and res2["held_s"] == 0 and res2["stops"] == []
    assert res["sim_time_s"] > res2["sim_time_s"] + 0.4


# -- picks ---------------------------------------------------------------------------------------------
def test_parallel_jaw_pick_lifts_the_box(make):
    world, robot = make("robotiq_2f85")
    bid = floor_box(world)
    out = pick(world, robot, bid)
    assert not out["grip"]["saturated"]
    assert out["grip"]["opening_m"] == pytest.approx(2 * BOX_HALF_M, abs=0.003)
    assert out["held_after_grip"] == bid
    assert out["up"]["reached"]
    assert out["rise_m"] >= 0.09
    assert out["held"] == bid
    assert {b for _, b in robot.contacts(exclude=set())} == {bid}
    assert robot.contacts(exclude={bid}) == []


def test_parallel_jaw_pick_of_a_thin_usb_pack(make):
    """The 10 mm pack across its 60 mm width, fingertips 3 mm above the floor: a squeeze that the
    fingers neither sink deep into nor pass through, and that holds it through a lift and a swing home."""
    from binpick_cli.formats import object_model

    world, robot = make("robotiq_2f85")
    body = world.add_part(0, object_model.load("usb_pack"),
                          transforms.make_T(rotations.matrix_from_axis_angle([0, 0, 1], 0.3), [0.02, 0.01, 0.0151]))
    world.settle(1.0)
    T_obj = world.T_world_from_obj(body)
    x = T_obj[:3, 1]  # close across the pack's width (its y axis)
    R = np.column_stack([x, np.cross([0.0, 0.0, -1.0], x), [0.0, 0.0, -1.0]])
    T_grasp = transforms.make_T(R, [T_obj[0, 3], T_obj[1, 3], world.bin_floor_z + 0.003])
    T_pre = T_grasp.copy()
    T_pre[2, 3] += 0.1
    robot.open_gripper(0.075)
    assert robot.move_joints(robot.ik(T_pre))["reached"]
    assert robot.move_line(T_grasp)["reached"]
    grip = robot.close_gripper()
    assert not grip["saturated"] and 0.057 < grip["opening_m"] <= 0.0601
    z0 = z_of(world, body.body_id)
    assert robot.move_line(T_pre)["reached"]
    assert robot.move_joints(np.asarray(RobotParams().home_q))["reached"]
    assert robot.holding() == body.body_id and z_of(world, body.body_id) - z0 > 0.3


def test_closing_on_nothing_saturates(make):
    world, robot = make("franka_hand")
    res = robot.close_gripper()
    assert res["saturated"] and res["opening_m"] < 0.001
    assert robot.holding() is None
    res = robot.open_gripper(0.05)
    assert not res["saturated"] and res["opening_m"] == pytest.approx(0.05, abs=0.001)


def test_suction_pick_lifts_the_box(make):
    world, robot = make("suction_30mm")
    bid = floor_box(world)
    out = pick(world, robot, bid)
    assert out["held_after_grip"] == bid and robot.attached == bid
    assert out["rise_m"] >= 0.09 and out["held"] == bid
    robot.suction_off()
    assert robot.holding() is None
    for _ in range(120):
        world.p.stepSimulation(physicsClientId=world.client)
    assert z_of(world, bid) < world.bin_floor_z + 0.1  # released: it fell


def test_suction_pick_of_a_usb_pack(make, tmp_path):
    from binpick_cli.formats import object_model

    world, robot = make("suction_30mm")
    model = object_model.load("usb_pack")  # 100 x 60 x 10 mm, object frame at its centre
    body = world.add_part(0, model, transforms.make_T(t=[-0.05, 0.03, world.bin_floor_z + 0.005 + 1e-4]))
    world.settle(1.0)
    top = world.T_world_from_obj(body)[2, 3] + 0.005
    T_grasp = transforms.make_T(DOWN, [-0.05, 0.03, top])
    T_pre = T_grasp.copy()
    T_pre[2, 3] += 0.1
    assert robot.move_joints(robot.ik(T_pre))["reached"]
    assert robot.move_line(T_grasp)["reached"]
    z0 = z_of(world, body.body_id)
    assert robot.suction_on([body.body_id]) == body.body_id
    assert robot.move_line(T_pre)["reached"]
    assert z_of(world, body.body_id) - z0 >= 0.09 and robot.holding() == body.body_id


def test_suction_needs_a_surface_under_the_cup(make):
    world, robot = make("suction_30mm")
    bid = floor_box(world)
    # the lip 3 cm above the box: the rays (7 mm beyond the lip) find nothing
    q = robot.ik(transforms.make_T(DOWN, [0.05, 0.02, world.bin_floor_z + 2 * BOX_HALF_M + 0.03]))
    robot.set_q(q)
    assert robot.suction_on([bid]) is None
    # on the edge of the box: part of the ring misses it
    q = robot.ik(transforms.make_T(DOWN, [0.05 + BOX_HALF_M, 0.02, world.bin_floor_z + 2 * BOX_HALF_M]))
    robot.set_q(q)
    assert robot.suction_on([bid]) is None
    # on the box but it is not a candidate
    q = robot.ik(transforms.make_T(DOWN, [0.05, 0.02, world.bin_floor_z + 2 * BOX_HALF_M]))
    robot.set_q(q)
    assert robot.suction_on([bid + 100]) is None
    assert robot.suction_on([bid]) == bid


@pytest.mark.parametrize("tilt_deg, seals", [(12.0, True), (25.0, False)])
def test_suction_seal_tilt_limit(make, tilt_deg, seals):
    world, robot = make("suction_30mm")  # max_tilt_deg 20
    R = rotations.matrix_from_axis_angle([1, 0, 0], np.radians(tilt_deg))
    centre = np.array([0.0, 0.0, 0.08])
    slab = add_box(world, [0.05, 0.05, 0.01], [0.0, 0.0, 0.0], 0.0)
    top = centre + R @ [0.0, 0.0, 0.01]
    world.p.resetBasePositionAndOrientation(slab, centre.tolist(), rotations.quat_xyzw_from_matrix(R).tolist(),
                                            physicsClientId=world.client)
    robot.set_q(robot.ik(transforms.make_T(DOWN, top)))  # straight down onto the tilted face's centre
    assert (robot.seal_test([slab]) == slab) is seals


def test_suction_loses_a_box_too_heavy_for_the_cup(make):
    world, robot = make("suction_30mm")
    mass = 3.0
    assert mass * 9.81 > robot.gripper.max_force_n
    bid = floor_box(world, mass_kg=mass)
    out = pick(world, robot, bid)
    assert out["held_after_grip"] == bid  # the seal test passes on the flat top ...
    assert out["held"] is None and robot.attached is None  # ... but update_hold lost it in the lift
    assert out["rise_m"] < 0.02


def test_pick_is_deterministic(make):
    finals = []
    for _ in range(2):
        world, robot = make("robotiq_2f85")
        bid = floor_box(world)
        pick(world, robot, bid)
        finals.append(world.p.getBasePositionAndOrientation(bid, physicsClientId=world.client))
        world.close()
    assert finals[0] == finals[1]
