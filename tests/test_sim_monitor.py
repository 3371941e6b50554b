"""Workspace-intrusion monitor (paper 003 §VI) and the kinematic intruder, in a BinWorld with parts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from binpick_cli.formats import bin as binfmt
from binpick_cli.formats import object_model
from binpick_cli.geometry import transforms
from binpick_cli.render.scene import BinWorld
from binpick_cli.sim.monitor import Intruder, MonitorParams, WorkspaceMonitor

CENTRE = (0.0, -0.52, 0.0)  # the robot base of simulate-pick's default cell

SIZE, WALL = (0.4, 0.3, 0.15), 0.01


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    with BinWorld(SIZE, WALL, 240.0, tmp_path_factory.mktemp("monitor") / "meshes") as w:
        w.drop([object_model.load("usb_pack")], [0] * 5, np.random.default_rng(0))
        w.settle(2.0)
        yield w


def bin_cuboids() -> list[tuple[np.ndarray, np.ndarray]]:
    """The bin's five slabs and its inside up to the rim, world frame."""
    b = binfmt.Bin(SIZE, WALL, "world", np.eye(4))
    out = [(T, h) for _, T, h in binfmt.boxes(b)]
    lx, ly, lz = SIZE
    out.append((transforms.translation([0.0, 0.0, WALL + lz / 2]), np.array([lx / 2, ly / 2, lz / 2])))
    return out


def static_box(world, half, pos) -> int:
    p = world.p
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=world.client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=world.client)
    return p.createMultiBody(0.0, col, vis, basePosition=list(pos), physicsClientId=world.client)


def visible_pixels(world, mon: WorkspaceMonitor, body_id: int) -> int:
    p = mon.params
    _, _, ids = world.render(mon.K, mon.T_world_from_cam, p.width_px, p.height_px, mon.near_m, mon.far_m)
    return int((ids == body_id).sum())


def test_params_validation():
    assert MonitorParams().min_points == 800 and MonitorParams().workspace_centre_m == ()
    for bad in ({"width_px": 4}, {"period_s": 0.0}, {"fov_deg": 180.0}, {"cuboid_margin_m": -0.1},
                {"workspace_min_z_m": 2.0}, {"workspace_centre_m": (0.0, 1.0)}, {"enabled": 1}):
        field = next(iter(bad))
        with pytest.raises(ValueError, match=field):
            MonitorParams(**bad)


def test_camera_geometry():
    mon = WorkspaceMonitor(None, MonitorParams(workspace_centre_m=CENTRE), [])
    assert mon.T_world_from_cam[:3, 3] == pytest.approx([0.0, -0.52, 2.0])
    # the optical axis points straight down, and the horizontal field of view is fov_deg
    assert mon.T_world_from_cam[:3, 2] == pytest.approx([0.0, 0.0, -1.0])
    half_fov = math.atan((320 / 2) / mon.K[0, 0])
    assert math.degrees(2 * half_fov) == pytest.approx(70.0)
    assert mon.K[:2, 2] == pytest.approx([159.5, 119.5])


def test_empty_workspace_and_intruders(world):
    mon = WorkspaceMonitor(world, MonitorParams(workspace_centre_m=CENTRE), bin_cuboids())
    pts = mon.points()
    assert len(pts) > 0.9 * 320 * 240  # floor, bin and parts fill nearly the whole view
    # the bin, its parts (grown by the margin) and the floor are all known: nothing is left
    assert mon.count() <= 5
    # without the margin the tops of parts and wall edges leak a few dozen points, still far under 800
    assert WorkspaceMonitor(world, MonitorParams(cuboid_margin_m=0.0, workspace_centre_m=CENTRE), bin_cuboids()).count() < 200

    inside = Intruder(world, [0.3, -0.3, 0.9], [0.3, -0.3, 0.9], 0.0, 0.0)
    try:
        assert mon.count() > 800
    finally:
        inside.remove()

    # in view but farther than workspace_radius_m (1 m) from the robot base: ignored
    outside = Intruder(world, [1.25, -0.52, 0.3], [1.25, -0.52, 0.3], 0.0, 0.0, half_extents_m=(0.12, 0.2, 0.3))
    try:
        assert visible_pixels(world, mon, outside.body_id) > 800
        assert mon.count() <= 5
    finally:
        outside.remove()


def test_extra_box_filtered_as_cuboid_or_robot(world):
    half, pos = (0.1, 0.1, 0.4), (0.0, -0.52, 0.4)  # a robot stand-in at the base
    box = static_box(world, half, pos)
    try:
        mon = WorkspaceMonitor(world, MonitorParams(workspace_centre_m=CENTRE), bin_cuboids())
        assert visible_pixels(world, mon, box) > 800
        assert mon.count() > 800
        cuboid = (transforms.translation(pos), np.array(half))
        assert WorkspaceMonitor(world, MonitorParams(workspace_centre_m=CENTRE), bin_cuboids() + [cuboid]).count() <= 5
        # as a robot body: its AABB is read at each check, so moving it keeps it filtered
        robot = WorkspaceMonitor(world, MonitorParams(workspace_centre_m=CENTRE), bin_cuboids(), robot_body=box)
        assert robot.count() <= 5
        world.p.resetBasePositionAndOrientation(box, [0.3, -0.6, 0.4], [0, 0, 0, 1], physicsClientId=world.client)
        assert robot.count() <= 5
    finally:
        world.p.removeBody(box, physicsClientId=world.client)


def test_update_hold_and_resume(world):
    params = MonitorParams(workspace_centre_m=CENTRE)
    mon = WorkspaceMonitor(world, params, bin_cuboids())
    truth = WorkspaceMonitor(world, params, bin_cuboids())
    # in from +y (outside the radius and out of view) to above the bin, back out again
    t_enter, t_leave, speed = 0.2, 0.9, 2.0
    intruder = Intruder(world, [0.3, 0.7, 0.9], [0.3, -0.3, 0.9], t_enter, t_leave, speed_m_s=speed)
    t_arrive, t_out = t_enter + 1.0 / speed, t_leave + 1.0 / speed
    try:
        decisions, truth_in, truth_clear = [], None, None
        for k in range(int(round(2.0 / world.dt))):
            t = k * world.dt
            intruder.update(t)
            decisions.append((t, mon.update(t)))
            # ground truth: the count at every step while the intruder moves in and out
            if (t_enter <= t <= t_arrive and truth_in is None) or (t_leave <= t <= t_out and truth_clear is None):
                n = truth.count()
                if truth_in is None and n > params.min_points:
                    truth_in = t
                elif truth_in is not None and t >= t_leave and n <= params.min_points:
                    truth_clear = t
            world.p.stepSimulation(physicsClientId=world.client)
        assert truth_in is not None and truth_clear is not None
        holds = [t for t, d in decisions if d == "hold"]
        assert all(d is None for t, d in decisions if t < t_enter)
        assert truth_in <= holds[0] <= truth_in + params.period_s + 1e-9
        # one contiguous hold, ending resume_clear_s after the space cleared (to within one read)
        assert len(holds) == round((holds[-1] - holds[0]) / world.dt) + 1
        resumed = holds[-1] + world.dt
        assert truth_clear + params.resume_clear_s - 1e-9 <= resumed
        assert resumed <= truth_clear + params.period_s + params.resume_clear_s + world.dt + 1e-9
        assert all(d is None for t, d in decisions if t >= resumed)
        assert len(mon.log) == 1
        entry = mon.log[0]
        assert entry["detected_s"] == pytest.approx(holds[0])
        assert entry["resumed_s"] == pytest.approx(resumed)
        assert entry["cleared_s"] == pytest.approx(resumed - params.resume_clear_s, abs=world.dt + 1e-9)
        assert entry["max_points"] > 1000
        assert mon.reads == pytest.approx(2.0 / params.period_s, abs=1)
    finally:
        intruder.remove()


def test_intruder_schedule(world):
    it = Intruder(world, [3.0, 0.0, 1.0], [4.0, 0.0, 1.0], 1.0, 4.0, speed_m_s=0.5)
    early = Intruder(world, [3.0, 0.0, 1.0], [4.0, 0.0, 1.0], 1.0, 2.0, speed_m_s=0.5)
    try:
        xs = {t: it.position_at(t)[0] - 3.0 for t in (0.0, 1.0, 2.0, 3.0, 3.5, 4.0, 5.0, 6.0, 7.0)}
        assert xs == pytest.approx({0.0: 0, 1.0: 0, 2.0: 0.5, 3.0: 1, 3.5: 1, 4.0: 1, 5.0: 0.5, 6.0: 0, 7.0: 0})
        it.update(2.0)
        pos, _ = world.p.getBasePositionAndOrientation(it.body_id, physicsClientId=world.client)
        assert pos == pytest.approx([3.5, 0.0, 1.0])
        # leaving before arriving turns it back from where it is
        assert early.position_at(2.5)[0] == pytest.approx(3.25)
        assert early.position_at(3.0)[0] == pytest.approx(3.0)
        with pytest.raises(ValueError, match="t_leave_s"):
            Intruder(world, [0, 0, 0], [1, 0, 0], 2.0, 1.0)
    finally:
        it.remove()
        early.remove()


def test_min_distance(world):
    it = Intruder(world, [2.0, 0.0, 0.5], [2.0, 0.0, 0.5], 0.0, 0.0)  # half extents (0.06, 0.06, 0.3)
    a = static_box(world, (0.1, 0.1, 0.1), (2.5, 0.0, 0.5))  # face to face: 0.5 - 0.06 - 0.1
    b = static_box(world, (0.05, 0.05, 0.05), (2.0 - 0.3, 0.3, 0.5))  # edge to edge, diagonal in xy
    try:
        assert it.min_distance(a) == pytest.approx(0.34, abs=1e-3)
        assert it.min_distance(b) == pytest.approx(math.hypot(0.19, 0.19), abs=1e-3)
        it.update(0.0)  # placing it at its (unchanged) start keeps the distances
        assert it.min_distance(a) == pytest.approx(0.34, abs=1e-3)
    finally:
        it.remove()
        for body in (a, b):
            world.p.removeBody(body, physicsClientId=world.client)
    assert it.body_id is None


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        MonitorParams(workspace_centre_m=CENTRE).enabled = True  # type: ignore[misc]
