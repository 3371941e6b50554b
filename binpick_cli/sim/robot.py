"""A robot arm carrying a tool built from a rank-grasps gripper, in a pybullet world.

The arm comes from a URDF (the Franka Panda of pybullet_data by default); every link below its
flange link is dropped and replaced by tool links built from the gripper's primitives
(grasp/gripper.py), so the simulated tool is exactly the geometry rank-grasps checked:

- parallel jaw: `tool_palm` (box, fixed to the flange), `tool_finger_1` / `tool_finger_2` on
  prismatic joints whose variable is the half opening (inner faces at x = -q / +q in the TCP
  frame), and a massless `tool_tcp` link at the TCP;
- suction: `tool_body` (the tube), `tool_cup` (the cup), `tool_tcp` at the lip centre.

Frames: the TCP frame is the grasp frame of grasp/gripper.py with its axes parallel to the
flange's (z = approach = flange z, x = closing direction = flange x), so
T_flange_from_tcp is a pure translation by the tool length along z.

Motion is simulated, not teleported: joint-space and straight-line moves drive the arm with
position control and step the world's physics once per world.dt, calling back after every step
so a monitor can pause the motion (and through step_hook after every step this class takes, the
fingers' included, so the caller's clock sees all of them). The fingers close, then squeeze with
about 10 N (not max_force_n: see _SQUEEZE_SPEED_M_S); a part touching both is then held by a
friction-limited constraint of at most 2 mu max_force_n (close_gripper). The suction cup is a fixed
constraint created when a ray seal test passes, with its force capped at the cup's holding force.
Both are removed when the part drifts more than hold_max_drift_m (update_hold); the tool's links
sit in a collision group of their own (_TOOL_GROUP) so the seal rays, which start inside the cup,
can skip them.
Everything is deterministic: no global RNG, and IK restarts come from a Generator with a fixed seed.
"""

from __future__ import annotations

import dataclasses
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable

import numpy as np

from binpick_cli.errors import InputError
from binpick_cli.geometry import rotations, transforms
from binpick_cli.grasp.gripper import Gripper, ParallelJaw, Suction


@dataclasses.dataclass(frozen=True)
class RobotParams:
    """Robot, motion and tool-actuation settings (exposed flat under the prefix `robot_`)."""

    urdf: str = "franka_panda/panda.urdf"  # relative names resolve in pybullet_data.getDataPath(), else a path
    flange_link: str = "panda_link8"  # the link the tool is mounted on; every link below it is removed
    home_q: tuple[float, ...] = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
    max_joint_speed_rad_s: float = 1.5
    max_cartesian_speed_m_s: float = 0.25  # straight-line moves (approach, lift)
    ik_tol_m: float = 0.002
    ik_tol_deg: float = 1.0
    ik_restarts: int = 6  # pseudo-random seeds tried after the current q and home_q
    path_step_rad: float = 0.05  # joint-space collision checks every this much joint motion
    max_tool_length_m: float = 0.35  # a gripper longer (flange to TCP) does not fit
    gripper_close_speed_m_s: float = 0.1  # rate of change of the opening (each finger moves at half)
    gripper_settle_s: float = 0.5  # extra time after the fingers' travel time before giving up on them stopping
    suction_rays: int = 8  # rays on the cup's lip ring (+1 at the centre) for the seal test
    hold_max_drift_m: float = 0.005  # the seal / grip is lost when the part drifts this far from where it was attached
    tool_mass_kg: float = 0.5

    def __post_init__(self) -> None:
        def bad(field: str, msg: str) -> None:
            raise ValueError(f"{field}: {msg}")

        if not self.urdf:
            bad("urdf", "expected a URDF file name or path")
        if not self.flange_link:
            bad("flange_link", "expected a link name")
        if not self.home_q or not all(math.isfinite(v) for v in self.home_q):
            bad("home_q", "expected a non-empty list of joint positions (rad / m)")
        for name in ("max_joint_speed_rad_s", "max_cartesian_speed_m_s", "ik_tol_m", "ik_tol_deg", "path_step_rad",
                     "max_tool_length_m", "gripper_close_speed_m_s", "hold_max_drift_m", "tool_mass_kg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                bad(name, f"expected a positive number, got {v!r}")
        if not (math.isfinite(self.gripper_settle_s) and self.gripper_settle_s >= 0):
            bad("gripper_settle_s", f"expected a non-negative number, got {self.gripper_settle_s!r}")
        if self.ik_restarts < 0:
            bad("ik_restarts", f"expected >= 0, got {self.ik_restarts}")
        if self.suction_rays < 3:
            bad("suction_rays", f"expected >= 3 (a plane needs three points), got {self.suction_rays}")


# -- tool geometry ------------------------------------------------------------------------------------
def tool_length_m(gripper: Gripper) -> float:
    """Flange to TCP along the approach axis (m)."""
    if isinstance(gripper, ParallelJaw):
        return gripper.finger_length_m + gripper.palm_height_m
    return gripper.cup_height_m + gripper.body_length_m


def check_fit(gripper: Gripper, params: RobotParams, source) -> None:
    """InputError (file=source, field="gripper") when the tool is longer than the robot takes."""
    length = tool_length_m(gripper)
    if length > params.max_tool_length_m:
        raise InputError(f"the tool is {length:.3f} m long (flange to TCP), more than robot_max_tool_length_m = "
                         f"{params.max_tool_length_m:.3f} m", file=source, field="gripper")


def resolve_urdf(urdf: str) -> Path:
    """A URDF name relative to pybullet_data's folder when it exists there, else a path."""
    p = Path(urdf)
    if not p.is_absolute():
        import pybullet_data

        in_data = Path(pybullet_data.getDataPath()) / p
        if in_data.is_file():
            return in_data
    return p


# The squeeze. A finger motor (POSITION_CONTROL, force = max_force_n) blocked by a part does not
# push with max_force_n: each solver iteration adds about finger mass x motor speed to its impulse,
# so it pushes with about numSolverIterations x finger mass x maxVelocity / dt (measured: 2.4 N for
# 20 g at 0.05 m/s, 10 iterations, 240 Hz; 9.6 N at 0.2 m/s), far below max_force_n. Pushing
# harder (heavier fingers, faster motors) makes the fingers sink into light parts and, on a 10 mm
# usb_pack, flips the contact normal so that they pass through it (at ~20 N with stiff contacts).
# So the fingers close at gripper_close_speed_m_s, then squeeze at _SQUEEZE_SPEED_M_S (about
# 10 N, the low end of real grippers' range, 1.5 mm into the 35 g pack, 0.2 mm into a 0.1 kg
# cube); soft finger contacts keep the sinking independent of the part's mass. The palm carries
# the rest of tool_mass_kg.
_FINGER_MASS_KG = 0.02
_SQUEEZE_SPEED_M_S = 0.2
_SQUEEZE_BEYOND_M = 0.05  # the squeeze targets this far past the closed limit: a steady push
_FINGER_CONTACT_STIFFNESS_N_M = 1e5
_FINGER_CONTACT_DAMPING = 1e3
_CUP_MASS_FRACTION = 0.2  # of tool_mass_kg (suction), the tube carries the rest
_TOOL_RGBA = "0.25 0.25 0.28 1"
_FINGER_RGBA = "0.15 0.15 0.15 1"


def _xyz(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _box_inertia(m: float, size) -> tuple[float, float, float]:
    x, y, z = size
    # floor: tiny inertias make pybullet's solver stiff and jittery
    return tuple(max(m * (b * b + c * c) / 12.0, 1e-6) for b, c in ((y, z), (x, z), (x, y)))


def _cyl_inertia(m: float, r: float, h: float) -> tuple[float, float, float]:
    ixx = max(m * (3 * r * r + h * h) / 12.0, 1e-6)
    return ixx, ixx, max(m * r * r / 2.0, 1e-6)


def _add_link(robot: ET.Element, name: str, mass: float, inertia, com_xyz, geom: ET.Element | None,
              geom_xyz, rgba: str) -> None:
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_xyz(com_xyz), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=repr(float(mass)))
    ixx, iyy, izz = inertia
    ET.SubElement(inertial, "inertia", ixx=repr(ixx), ixy="0", ixz="0", iyy=repr(iyy), iyz="0", izz=repr(izz))
    if geom is None:
        return
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=_xyz(geom_xyz), rpy="0 0 0")
        g = ET.SubElement(el, "geometry")
        g.append(geom)
        if tag == "visual":
            mat = ET.SubElement(el, "material", name=f"{name}_material")
            ET.SubElement(mat, "color", rgba=rgba)


def _add_joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, xyz, axis=None,
               limit: dict | None = None) -> None:
    j = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    ET.SubElement(j, "origin", xyz=_xyz(xyz), rpy="0 0 0")
    if axis is not None:
        ET.SubElement(j, "axis", xyz=_xyz(axis))
    if limit is not None:
        ET.SubElement(j, "limit", **{k: repr(float(v)) for k, v in limit.items()})


def _box(size) -> ET.Element:
    return ET.Element("box", size=_xyz(size))


def _cylinder(r: float, h: float) -> ET.Element:
    return ET.Element("cylinder", radius=repr(float(r)), length=repr(float(h)))


def _append_tool(robot: ET.Element, flange: str, gripper: Gripper, tool_mass_kg: float) -> None:
    """Tool links in the flange frame (z_flange = z_tcp + tool length)."""
    L = tool_length_m(gripper)
    if isinstance(gripper, ParallelJaw):
        g = gripper
        mf = min(_FINGER_MASS_KG, tool_mass_kg / 4)
        palm = (g.palm_width_m, g.palm_depth_m, g.palm_height_m)
        c = (0.0, 0.0, g.palm_height_m / 2)
        _add_link(robot, "tool_palm", tool_mass_kg - 2 * mf, _box_inertia(tool_mass_kg - 2 * mf, palm), c, _box(palm),
                  c, _TOOL_RGBA)
        _add_joint(robot, "tool_palm_joint", "fixed", flange, "tool_palm", (0, 0, 0))
        finger = (g.finger_thickness_m, g.finger_width_m, g.finger_length_m)
        limit = {"lower": g.min_opening_m / 2, "upper": g.max_opening_m / 2, "effort": g.max_force_n,
                 "velocity": 1.0}
        for k, sign in ((1, -1.0), (2, 1.0)):
            # the finger's frame sits on its inner face at the TCP's height: moving it by q along
            # sign * x puts the inner face at x = sign * q, the finger extends outwards and back
            c = (sign * g.finger_thickness_m / 2, 0.0, -g.finger_length_m / 2)
            _add_link(robot, f"tool_finger_{k}", mf, _box_inertia(mf, finger), c, _box(finger), c, _FINGER_RGBA)
            _add_joint(robot, f"tool_finger_{k}_joint", "prismatic", "tool_palm", f"tool_finger_{k}", (0, 0, L),
                       axis=(sign, 0, 0), limit=limit)
        tcp_parent = "tool_palm"
    else:
        g = gripper
        mc = tool_mass_kg * _CUP_MASS_FRACTION
        rb, rc = g.body_diameter_m / 2, g.cup_diameter_m / 2
        c = (0.0, 0.0, g.body_length_m / 2)
        _add_link(robot, "tool_body", tool_mass_kg - mc, _cyl_inertia(tool_mass_kg - mc, rb, g.body_length_m), c,
                  _cylinder(rb, g.body_length_m), c, _TOOL_RGBA)
        _add_joint(robot, "tool_body_joint", "fixed", flange, "tool_body", (0, 0, 0))
        # the cup's link frame at the cup's centre, so its COM frame (what constraints use) is it
        _add_link(robot, "tool_cup", mc, _cyl_inertia(mc, rc, g.cup_height_m), (0, 0, 0),
                  _cylinder(rc, g.cup_height_m), (0, 0, 0), _FINGER_RGBA)
        _add_joint(robot, "tool_cup_joint", "fixed", "tool_body", "tool_cup", (0, 0, g.body_length_m + g.cup_height_m / 2))
        tcp_parent = "tool_body"
    _add_link(robot, "tool_tcp", 0.0, (1e-6, 1e-6, 1e-6), (0, 0, 0), None, None, "")
    _add_joint(robot, "tool_tcp_joint", "fixed", tcp_parent, "tool_tcp", (0, 0, L))


def build_urdf(params: RobotParams, gripper: Gripper, out_dir: Path) -> Path:
    """The robot URDF without the links below `flange_link`, with the tool of `gripper` appended
    and mesh paths made absolute, written into out_dir; returns its path."""
    src = resolve_urdf(params.urdf)
    try:
        tree = ET.parse(src)
    except FileNotFoundError:
        raise InputError("file not found", file=src, field="robot_urdf") from None
    except (ET.ParseError, OSError) as exc:
        raise InputError(f"not a readable URDF ({exc})", file=src, field="robot_urdf") from None
    robot = tree.getroot()
    if robot.tag != "robot":
        raise InputError(f"expected a <robot> root element, got <{robot.tag}>", file=src, field="robot_urdf")
    links = {el.get("name") for el in robot.findall("link")}
    if params.flange_link not in links:
        raise InputError(f"no link {params.flange_link!r} in the URDF (links: {', '.join(sorted(map(str, links)))})",
                         file=src, field="robot_flange_link")
    children: dict[str, list[str]] = {}
    for j in robot.findall("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is not None and child is not None:
            children.setdefault(parent.get("link"), []).append(child.get("link"))
    below: set[str] = set()
    stack = list(children.get(params.flange_link, []))
    while stack:
        name = stack.pop()
        if name not in below:
            below.add(name)
            stack.extend(children.get(name, []))
    removed_joints: set[str] = set()
    for el in list(robot):
        if el.tag == "link" and el.get("name") in below:
            robot.remove(el)
        elif el.tag == "joint" and el.find("child") is not None and el.find("child").get("link") in below:
            removed_joints.add(el.get("name"))
            robot.remove(el)
    for el in list(robot):
        if el.tag == "transmission" and any(j.get("name") in removed_joints for j in el.iter("joint")):
            robot.remove(el)
    base_dir = src.resolve().parent
    for mesh in robot.iter("mesh"):
        fn = mesh.get("filename")
        if not fn:
            continue
        rel = fn[len("package://"):] if fn.startswith("package://") else fn
        if "://" not in rel and not Path(rel).is_absolute():
            mesh.set("filename", str(base_dir / rel))
    _append_tool(robot, params.flange_link, gripper, params.tool_mass_kg)
    out_dir.mkdir(parents=True, exist_ok=True)
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{src.stem}__{gripper.name}")
    out = out_dir / f"{safe}.urdf"
    ET.indent(tree)
    tree.write(out, encoding="utf-8", xml_declaration=True)
    return out


# -- the robot in a world -----------------------------------------------------------------------------
_IK_SEED = 20240611  # restarts are the same in every call: ik() does not depend on call history
_STOPPED_RAD_S = 0.01  # a stop is complete when every arm joint is slower than this
_MIN_JERK_PEAK = 1.875  # peak / mean speed of the minimum-jerk profile 10s^3 - 15s^4 + 6s^5
_REACHED_RAD = 0.01  # a move has reached its target when every joint is this close
_SETTLE_RAD = 0.0005  # after the plan's end, step until this close (and slow), then report
_SETTLE_MAX_S = 1.0  # ... or for at most this long
_STALLED_S = 0.1  # ... or until stopped (every joint slower than _STOPPED_RAD_S) this long
_LINE_STEP_M = 0.01  # straight-line waypoints at most this far apart
_LINE_STEP_RAD = math.radians(5.0)  # ... and at most this much rotation apart
_LINE_MAX_JUMP_RAD = 0.5  # a joint moving more than this between two line waypoints means an IK branch flip
_FINGER_FRICTION = 1.0
_FINGER_SPINNING_FRICTION = 0.05  # resists the part twisting about the grip axis
_FINGER_STOPPED_M_S = 0.002
# The seal test's rays start inside the cup, and a ray starting inside a convex shape may report
# it as hit at fraction 0; the tool's links get a collision group of their own (without the
# default group's bit, mask unchanged, so they still collide with everything) that the rays mask out.
_TOOL_GROUP = 1 << 10


class Robot:
    """The arm + tool of `gripper` in `world` (a render.scene.BinWorld), base at T_world_from_base.

    Attributes: body_id; arm_joints (joint indices of the arm's movable joints, URDF order);
    finger_joints (parallel jaw: [finger_1, finger_2], else []); tcp_link, cup_link (suction) and
    flange_link (link indices); link_names {link index: name} (-1 = base link);
    T_flange_from_tcp (4,4); attached (suction: the body held by the cup's constraint, else None)."""

    def __init__(self, world, gripper: Gripper, params: RobotParams, T_world_from_base: np.ndarray, work_dir: Path):
        p = world.p
        self.world, self.p, self.client = world, p, world.client
        self.gripper, self.params = gripper, params
        self.T_world_from_base = np.asarray(T_world_from_base, np.float64)
        urdf = build_urdf(params, gripper, Path(work_dir))
        q_xyzw = rotations.quat_xyzw_from_matrix(self.T_world_from_base[:3, :3])
        try:
            self.body_id = p.loadURDF(str(urdf), basePosition=self.T_world_from_base[:3, 3].tolist(),
                                      baseOrientation=q_xyzw.tolist(), useFixedBase=True,
                                      flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=self.client)
        except p.error as exc:
            raise InputError(f"pybullet could not load the robot ({exc})", file=resolve_urdf(params.urdf),
                             field="robot_urdf") from None
        c = {"physicsClientId": self.client}
        n_joints = p.getNumJoints(self.body_id, **c)
        self.link_names: dict[int, str] = {-1: p.getBodyInfo(self.body_id, **c)[0].decode()}
        self.arm_joints: list[int] = []
        self.finger_joints: list[int] = []
        self._movable: list[int] = []  # every non-fixed joint, in index order (pybullet's IK order)
        lower, upper, effort = {}, {}, {}
        by_name: dict[str, int] = {}
        for j in range(n_joints):
            info = p.getJointInfo(self.body_id, j, **c)
            jname, jtype, link = info[1].decode(), info[2], info[12].decode()
            self.link_names[j] = link
            by_name[link] = j
            if jtype in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                self._movable.append(j)
                lower[j], upper[j], effort[j] = info[8], info[9], info[10]
                if jname.startswith("tool_finger_"):
                    self.finger_joints.append(j)
                else:
                    self.arm_joints.append(j)
        if len(self.arm_joints) != len(params.home_q):
            raise InputError(f"the arm has {len(self.arm_joints)} movable joints, home_q gives {len(params.home_q)} "
                             "positions", field="robot_home_q")
        self.tcp_link = by_name["tool_tcp"]
        self.flange_link = by_name.get(params.flange_link, -1)
        self.cup_link = by_name.get("tool_cup")
        # the link a held part is fixed to: the cup, or the palm the fingers ride on
        self.hold_link = self.cup_link if self.cup_link is not None else by_name.get("tool_palm")
        self.T_flange_from_tcp = transforms.translation([0.0, 0.0, tool_length_m(gripper)])
        self.lower = np.array([lower[j] for j in self.arm_joints])
        self.upper = np.array([upper[j] for j in self.arm_joints])
        self.effort = np.array([effort[j] if effort[j] > 0 else 100.0 for j in self.arm_joints])
        self._arm_dof = [self._movable.index(j) for j in self.arm_joints]
        self._all_lower = [lower[j] for j in self._movable]
        self._all_upper = [upper[j] for j in self._movable]
        self._all_range = [max(upper[j] - lower[j], 1e-3) for j in self._movable]
        self.attached: int | None = None
        # called after every physics step this class takes (motions, fingers): the caller's clock
        self.step_hook: Callable[[], None] | None = None
        self._constraint: int | None = None
        self._T_link_from_attached: np.ndarray | None = None
        for j in self.finger_joints:
            p.changeDynamics(self.body_id, j, lateralFriction=_FINGER_FRICTION,
                             spinningFriction=_FINGER_SPINNING_FRICTION, frictionAnchor=1,
                             contactStiffness=_FINGER_CONTACT_STIFFNESS_N_M, contactDamping=_FINGER_CONTACT_DAMPING, **c)
        if self.cup_link is not None:
            p.changeDynamics(self.body_id, self.cup_link, lateralFriction=_FINGER_FRICTION, **c)
        for j, name in self.link_names.items():
            if name.startswith("tool_"):
                p.setCollisionFilterGroupMask(self.body_id, j, _TOOL_GROUP, -1, **c)
        home = np.asarray(params.home_q, np.float64)
        if np.any(home < self.lower - 1e-9) or np.any(home > self.upper + 1e-9):
            raise InputError("home_q is outside the arm's joint limits", field="robot_home_q")
        self.set_q(home)
        if self.finger_joints:
            half = gripper.max_opening_m / 2
            for j in self.finger_joints:
                p.resetJointState(self.body_id, j, half, 0.0, **c)
            self._command_fingers(half)

    # -- state ------------------------------------------------------------------------------------
    def q(self) -> np.ndarray:
        """(n,) arm joint positions (rad)."""
        states = self.p.getJointStates(self.body_id, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def qd(self) -> np.ndarray:
        """(n,) arm joint speeds (rad/s)."""
        states = self.p.getJointStates(self.body_id, self.arm_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def _command_arm(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        qd = np.zeros(len(self.arm_joints)) if qd is None else qd
        self.p.setJointMotorControlArray(self.body_id, self.arm_joints, self.p.POSITION_CONTROL,
                                         targetPositions=list(map(float, q)), targetVelocities=list(map(float, qd)),
                                         forces=list(map(float, self.effort)), physicsClientId=self.client)

    def set_q(self, q) -> None:
        """Teleport the arm to q (zero speed) and hold it there."""
        q = np.asarray(q, np.float64)
        for j, v in zip(self.arm_joints, q):
            self.p.resetJointState(self.body_id, j, float(v), 0.0, physicsClientId=self.client)
        self._command_arm(q)

    def _save(self) -> list[tuple[float, float]]:
        states = self.p.getJointStates(self.body_id, self._movable, physicsClientId=self.client)
        return [(s[0], s[1]) for s in states]

    def _restore(self, saved) -> None:
        for j, (pos, vel) in zip(self._movable, saved):
            self.p.resetJointState(self.body_id, j, pos, vel, physicsClientId=self.client)

    def _reset_arm(self, q) -> None:
        for j, v in zip(self.arm_joints, q):
            self.p.resetJointState(self.body_id, j, float(v), 0.0, physicsClientId=self.client)

    def _link_T(self, link: int, com: bool = False) -> np.ndarray:
        """(4,4) world pose of a link's URDF frame (com: of its centre-of-mass frame)."""
        s = self.p.getLinkState(self.body_id, link, computeForwardKinematics=True, physicsClientId=self.client)
        pos, q = (s[0], s[1]) if com else (s[4], s[5])
        return transforms.make_T(rotations.matrix_from_quat_xyzw(q), pos)

    def T_world_from_tcp(self, q=None) -> np.ndarray:
        """(4,4) TCP pose now, or at arm configuration q (the sim state is left as it was)."""
        if q is None:
            return self._link_T(self.tcp_link)
        saved = self._save()
        self._reset_arm(q)
        T = self._link_T(self.tcp_link)
        self._restore(saved)
        return T

    # -- inverse kinematics and collision checks --------------------------------------------------
    def _pose_error(self, T_target: np.ndarray) -> tuple[float, float]:
        T = self._link_T(self.tcp_link)
        return (float(np.linalg.norm(T[:3, 3] - T_target[:3, 3])),
                math.degrees(rotations.angle_between_rad(T[:3, :3], T_target[:3, :3])))

    def _solve_from(self, T_target: np.ndarray, pos, orn, seed: np.ndarray) -> np.ndarray | None:
        """pybullet IK from `seed`: one null-space solve pulled towards the seed and within the
        joint limits (keeps the seed's branch, but stops a few mm short), then plain solves from
        its result (they converge to < 1e-5 m) until the FK check passes; the arm is left wherever
        it ended (the caller restores)."""
        p, c = self.p, self.client
        rest = [s[0] for s in self._save()]  # the fingers stay where they are
        for k, i in enumerate(self._arm_dof):
            rest[i] = float(seed[k])
        self._reset_arm(seed)
        tol_m, tol_deg = self.params.ik_tol_m, self.params.ik_tol_deg
        null_space = {"lowerLimits": self._all_lower, "upperLimits": self._all_upper,
                      "jointRanges": self._all_range, "restPoses": rest}
        for it in range(4):
            sol = p.calculateInverseKinematics(self.body_id, self.tcp_link, pos, orn, maxNumIterations=200,
                                               residualThreshold=1e-7, physicsClientId=c,
                                               **(null_space if it == 0 else {}))
            q = np.array(sol, np.float64)[self._arm_dof]
            if not np.all(np.isfinite(q)):
                return None
            q = np.clip(q, self.lower, self.upper)
            self._reset_arm(q)
            err_m, err_deg = self._pose_error(T_target)
            if err_m <= 0.1 * tol_m and err_deg <= 0.1 * tol_deg:
                break
        return q if err_m <= tol_m and err_deg <= tol_deg else None

    def ik(self, T_world_from_tcp: np.ndarray, seeds=None) -> np.ndarray | None:
        """(n,) arm configuration putting the TCP at T_world_from_tcp (4,4), or None.

        Tries `seeds` (default: the current q), then home_q, then ik_restarts pseudo-random
        configurations (the same ones in every call); every solution is checked by forward
        kinematics (ik_tol_m, ik_tol_deg) and the joint limits. Returns the one closest in joint
        space to the first seed (the current q by default). The sim state is left as it was."""
        T = np.asarray(T_world_from_tcp, np.float64)
        pos = T[:3, 3].tolist()
        orn = rotations.quat_xyzw_from_matrix(T[:3, :3]).tolist()
        saved = self._save()
        start = [np.asarray(s, np.float64) for s in (seeds if seeds is not None else [self.q()])]
        rng = np.random.default_rng(_IK_SEED)
        tries = start + [np.asarray(self.params.home_q, np.float64)]
        tries += [rng.uniform(self.lower, self.upper) for _ in range(self.params.ik_restarts)]
        ref = start[0] if start else self.q()
        best, best_d = None, math.inf
        try:
            for seed in tries:
                q = self._solve_from(T, pos, orn, seed)
                if q is None:
                    continue
                d = float(np.linalg.norm(q - ref))
                if d < best_d - 1e-12:
                    best, best_d = q, d
        finally:
            self._restore(saved)
        return best

    def _ik_near(self, T_world_from_tcp: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        """IK from `seed` alone (a straight line's next waypoint: the branch of the previous one),
        falling back to every restart of ik() when that fails. The sim state is left as it was."""
        T = np.asarray(T_world_from_tcp, np.float64)
        saved = self._save()
        try:
            q = self._solve_from(T, T[:3, 3].tolist(), rotations.quat_xyzw_from_matrix(T[:3, :3]).tolist(), seed)
        finally:
            self._restore(saved)
        return q if q is not None else self.ik(T, seeds=[seed])

    def path_collision(self, q_path, obstacle_ids: list[int], margin_m: float,
                       ignore_links: set[int] = frozenset()) -> dict | None:
        """The first configuration along q_path (N, n), checked every <= path_step_rad of joint
        motion, where a robot link comes within margin_m of an obstacle body:
        {"index": i (the waypoint ending the segment it lies on; 0 = the start), "link": name,
        "body": id, "distance_m": d (negative = penetration), "q": (n,)}; None when the path is free.
        The fixed base link never counts (it stands on the floor and cannot move). The sim state is
        left as it was."""
        p, c = self.p, self.client
        path = np.atleast_2d(np.asarray(q_path, np.float64))
        ignore = set(ignore_links) | {-1}
        saved = self._save()

        def check(q: np.ndarray) -> tuple[int, int, float] | None:
            self._reset_arm(q)
            hit = None
            for b in obstacle_ids:
                for pt in p.getClosestPoints(self.body_id, b, margin_m, physicsClientId=c):
                    if pt[3] in ignore:
                        continue
                    if hit is None or pt[8] < hit[2]:
                        hit = (pt[3], b, float(pt[8]))
            return hit

        try:
            for i in range(len(path)):
                if i == 0:
                    configs = [path[0]]
                else:
                    dq = path[i] - path[i - 1]
                    n = max(1, math.ceil(float(np.max(np.abs(dq))) / self.params.path_step_rad - 1e-9))
                    configs = [path[i - 1] + dq * (k / n) for k in range(1, n + 1)]
                for q in configs:
                    hit = check(q)
                    if hit is not None:
                        return {"index": i, "link": self.link_names[hit[0]], "body": hit[1], "distance_m": hit[2],
                                "q": q.copy()}
            return None
        finally:
            self._restore(saved)

    # -- stepping and motion ----------------------------------------------------------------------
    def _step(self) -> None:
        self.p.stepSimulation(physicsClientId=self.client)
        if self.attached is not None:
            self.update_hold()
        if self.step_hook is not None:
            self.step_hook()

    def _follow(self, qs: np.ndarray, durations: np.ndarray, on_step: Callable | None, timeout_s: float) -> dict:
        """Track the piecewise-linear joint path through qs (K, n) with segment durations (K-1,) s."""
        dt = self.world.dt
        ends = np.concatenate([[0.0], np.cumsum(durations)])
        total = float(ends[-1])
        q_final = qs[-1]

        # the path is run through a minimum-jerk time scaling (zero velocity and acceleration at both
        # ends): a constant-speed plan starts and stops with a jolt that throws a held part out of the
        # fingers. Its peak speed is 1.875x the mean, so it takes 1.875x the constant-speed time.
        path_total = total
        total = _MIN_JERK_PEAK * path_total

        def plan(tau: float) -> tuple[np.ndarray, np.ndarray]:
            if tau >= total:
                return q_final, np.zeros_like(q_final)
            sig = tau / total
            u = path_total * (10 * sig ** 3 - 15 * sig ** 4 + 6 * sig ** 5)
            du = path_total * (30 * sig ** 2 - 60 * sig ** 3 + 30 * sig ** 4) / total
            k = min(int(np.searchsorted(ends, u, side="right")) - 1, len(durations) - 1)
            s = (u - ends[k]) / durations[k]
            vel = (qs[k + 1] - qs[k]) / durations[k]
            return qs[k] + (qs[k + 1] - qs[k]) * s, vel * du

        tau = t = held = 0.0
        settle_t = still_t = 0.0
        stops: list[dict] = []
        hold_q: np.ndarray | None = None
        open_stop: dict | None = None  # the latest stop whose latency is not known yet
        max_steps = max(1, int(math.ceil(timeout_s / dt - 1e-9)))
        for _ in range(max_steps):
            if hold_q is None:
                tau = min(tau + dt, total)
                q_cmd, v_cmd = plan(tau)
                self._command_arm(q_cmd, v_cmd)
            else:
                held += dt
            self._step()
            t += dt
            if open_stop is not None and np.all(np.abs(self.qd()) < _STOPPED_RAD_S):
                open_stop["latency_s"] = t - open_stop["detected_s"]
                open_stop = None
            verdict = on_step(t) if on_step is not None else None
            if verdict == "hold":
                if hold_q is None:
                    hold_q = self.q()
                    self._command_arm(hold_q)
                    open_stop = {"detected_s": t, "latency_s": None}
                    stops.append(open_stop)
                continue
            if hold_q is not None:  # released: the plan goes on from where its clock stopped
                if open_stop is not None:  # it never came to rest: the whole hold is its latency
                    open_stop["latency_s"] = t - open_stop["detected_s"]
                    open_stop = None
                hold_q = None
            if tau >= total:
                settle_t += dt
                stopped = bool(np.all(np.abs(self.qd()) < _STOPPED_RAD_S))
                still_t = still_t + dt if stopped else 0.0
                # converged; or stalled (pressing on a part: it will get no closer); or enough
                if ((stopped and np.all(np.abs(self.q() - q_final) < _SETTLE_RAD)) or still_t >= _STALLED_S
                        or settle_t >= _SETTLE_MAX_S):
                    break
        if open_stop is not None:
            open_stop["latency_s"] = t - open_stop["detected_s"]
        reached = bool(tau >= total and np.all(np.abs(self.q() - q_final) < _REACHED_RAD))
        return {"reached": reached, "sim_time_s": t, "held_s": held, "stops": stops}

    def move_joints(self, q_target, on_step: Callable | None = None, timeout_s: float = 10.0) -> dict:
        """Joint-space straight line to q_target at max_joint_speed_rad_s (the fastest joint), simulated.

        on_step(t_s) is called after every physics step (t_s: simulated seconds since the move
        began) and may return "hold" to pause (the arm holds where it is, the plan's clock stops).
        Returns {"reached", "sim_time_s", "held_s", "stops": [{"detected_s", "latency_s"}]}:
        detected_s is the t_s of the first "hold", latency_s the time from then until every arm
        joint is slower than 0.01 rad/s (the whole hold when it ended first); reached = every
        joint within 0.01 rad of q_target at the end. timeout_s bounds the simulated time."""
        q0 = self.q()
        q1 = np.clip(np.asarray(q_target, np.float64), self.lower, self.upper)
        T = max(float(np.max(np.abs(q1 - q0))) / self.params.max_joint_speed_rad_s, self.world.dt)
        return self._follow(np.stack([q0, q1]), np.array([T]), on_step, timeout_s)

    def line_path(self, T_world_from_tcp_target: np.ndarray, q_start=None) -> np.ndarray | None:
        """Joint waypoints (K, n) of the TCP's straight line from its pose at q_start (default: now)
        to the target, orientation slerped, waypoints <= 1 cm and <= 5 deg apart, each IK seeded by
        the previous one: exactly what move_line follows. None when a waypoint has no solution or
        the IK jumps to another branch. The sim state is left as it was."""
        from scipy.spatial.transform import Rotation, Slerp

        q0 = self.q() if q_start is None else np.asarray(q_start, np.float64)
        T0 = self.T_world_from_tcp(q0)
        T1 = np.asarray(T_world_from_tcp_target, np.float64)
        d = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        ang = rotations.angle_between_rad(T0[:3, :3], T1[:3, :3])
        n = max(1, math.ceil(d / _LINE_STEP_M - 1e-9), math.ceil(ang / _LINE_STEP_RAD - 1e-9))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
        qs = [q0]
        for k in range(1, n + 1):
            s = k / n
            Tk = transforms.make_T(slerp([s]).as_matrix()[0], T0[:3, 3] + (T1[:3, 3] - T0[:3, 3]) * s)
            if k == n:
                Tk = T1
            qk = self._ik_near(Tk, qs[-1])
            if qk is None or float(np.max(np.abs(qk - qs[-1]))) > _LINE_MAX_JUMP_RAD:
                return None
            qs.append(qk)
        return np.stack(qs)

    def move_line(self, T_world_from_tcp_target: np.ndarray, on_step: Callable | None = None,
                  timeout_s: float = 10.0) -> dict:
        """Straight line of the TCP (orientation slerped) at max_cartesian_speed_m_s, simulated.

        Every waypoint (<= 1 cm, <= 5 deg apart) is solved before the arm moves, each IK seeded by
        the previous one; a waypoint without a solution (or an IK branch flip) means no motion and
        ik_failed. Returns move_joints' dict plus "ik_failed"."""
        T1 = np.asarray(T_world_from_tcp_target, np.float64)
        qs_arr = self.line_path(T1)
        if qs_arr is None:
            return {"reached": False, "sim_time_s": 0.0, "held_s": 0.0, "stops": [], "ik_failed": True}
        n = len(qs_arr) - 1
        seg_m = float(np.linalg.norm(T1[:3, 3] - self.T_world_from_tcp()[:3, 3])) / n
        durations = np.array([max(seg_m / self.params.max_cartesian_speed_m_s,
                                  float(np.max(np.abs(qs_arr[k + 1] - qs_arr[k]))) / self.params.max_joint_speed_rad_s,
                                  self.world.dt) for k in range(n)])
        out = self._follow(qs_arr, durations, on_step, timeout_s)
        out["ik_failed"] = False
        return out

    # -- parallel jaw -----------------------------------------------------------------------------
    def _command_fingers(self, half_m: float, speed_m_s: float | None = None) -> None:
        """Both fingers to half opening half_m at speed_m_s each (default: the closing speed's half)."""
        speed = self.params.gripper_close_speed_m_s / 2 if speed_m_s is None else speed_m_s
        for j in self.finger_joints:
            self.p.setJointMotorControl2(self.body_id, j, self.p.POSITION_CONTROL, targetPosition=float(half_m),
                                         force=float(self.gripper.max_force_n), maxVelocity=float(speed),
                                         physicsClientId=self.client)

    def set_opening(self, opening_m: float) -> None:
        """Put the fingers at opening_m at once (no simulation) and hold them there: the opening the
        path checks are to see, before the arm moves."""
        g = self.gripper
        if not isinstance(g, ParallelJaw):
            return
        half = float(np.clip(opening_m, g.min_opening_m, g.max_opening_m)) / 2
        for j in self.finger_joints:
            self.p.resetJointState(self.body_id, j, half, 0.0, physicsClientId=self.client)
        self._command_fingers(half)

    def opening_m(self) -> float:
        """Measured distance between the fingers' inner faces (m); 0 for a suction tool."""
        states = self.p.getJointStates(self.body_id, self.finger_joints, physicsClientId=self.client)
        return float(sum(s[0] for s in states))

    def _step_fingers(self, max_t: float) -> None:
        """Step until both fingers have been still for 0.05 s (or max_t seconds)."""
        dt = self.world.dt
        t = still = 0.0
        while t < max_t:
            self._step()
            t += dt
            speeds = [abs(s[1]) for s in self.p.getJointStates(self.body_id, self.finger_joints,
                                                                physicsClientId=self.client)]
            still = still + dt if max(speeds) < _FINGER_STOPPED_M_S else 0.0
            if still >= 0.05:
                break

    def _actuate(self, half_m: float, squeeze: bool) -> dict:
        g = self.gripper
        if not isinstance(g, ParallelJaw):
            raise TypeError("open_gripper / close_gripper need a parallel-jaw gripper")
        self._command_fingers(half_m)
        travel = abs(2 * half_m - self.opening_m())
        self._step_fingers(travel / self.params.gripper_close_speed_m_s + self.params.gripper_settle_s)
        if squeeze:  # stopped on a part (or closed): push on (see _SQUEEZE_SPEED_M_S), and keep pushing
            self._command_fingers(g.min_opening_m / 2 - _SQUEEZE_BEYOND_M, _SQUEEZE_SPEED_M_S)
            self._step_fingers(self.params.gripper_settle_s)
        opening = self.opening_m()
        return {"opening_m": opening, "saturated": bool(opening <= g.min_opening_m + 0.001)}

    def open_gripper(self, opening_m: float | None = None) -> dict:
        """Release any grip and open to opening_m (default: fully), simulated; {"opening_m":
        measured, "saturated": bool}."""
        g = self.gripper
        if not isinstance(g, ParallelJaw):
            return {"opening_m": 0.0, "saturated": False}
        self.suction_off()
        target = g.max_opening_m if opening_m is None else float(np.clip(opening_m, g.min_opening_m, g.max_opening_m))
        return self._actuate(target / 2, squeeze=False)

    def close_gripper(self, part_friction: float | None = None) -> dict:
        """Close at gripper_close_speed_m_s until the fingers stop, then squeeze and keep squeezing;
        saturated = closed to within 1 mm of min_opening_m (nothing between the fingers).

        A part touching both fingers is then held by a friction-limited grip: fixed to the palm by
        a constraint of at most 2 mu max_force_n (Coulomb friction at two contacts, mu the contact's
        friction: the fingers' times the part's, pybullet's rule; part_friction None reads the
        part's), released when the part drifts more than hold_max_drift_m (update_hold). pybullet's
        finger motors alone squeeze with about 10 N whatever max_force_n says (the squeeze is bound
        by the 20 g fingers' motor impulse, see _SQUEEZE_SPEED_M_S), so a part gripped on a few
        millimetres of its side is pushed out of the jaws by the first swing of the arm; the
        constraint gives the gripper its rated force. The result gets "held": the body or None."""
        if not isinstance(self.gripper, ParallelJaw):
            raise TypeError("close_gripper needs a parallel-jaw gripper")
        out = self._actuate(self.gripper.min_opening_m / 2, squeeze=True)
        body = None if out["saturated"] else self._touching_both()
        if body is not None:
            mu = part_friction
            if mu is None:
                mu = self.p.getDynamicsInfo(body, -1, physicsClientId=self.client)[1]
            self._attach(body, self.hold_link, 2.0 * _FINGER_FRICTION * float(mu) * float(self.gripper.max_force_n))
        out["held"] = body
        return out

    def _attach(self, body: int, link: int, max_force_n: float) -> None:
        """Fix `body` to `link` at their current relative pose with a constraint of at most max_force_n."""
        p, c = self.p, self.client
        T_world_from_link = self._link_T(link, com=True)
        pos, q = p.getBasePositionAndOrientation(body, physicsClientId=c)
        T_world_from_body = transforms.make_T(rotations.matrix_from_quat_xyzw(q), pos)
        T_link_from_body = transforms.invert(T_world_from_link) @ T_world_from_body
        # pybullet constraint frames are relative to the links' centre-of-mass frames
        cid = p.createConstraint(self.body_id, link, body, -1, p.JOINT_FIXED, [0, 0, 0],
                                 parentFramePosition=T_link_from_body[:3, 3].tolist(),
                                 childFramePosition=[0, 0, 0],
                                 parentFrameOrientation=rotations.quat_xyzw_from_matrix(T_link_from_body[:3, :3]).tolist(),
                                 childFrameOrientation=[0, 0, 0, 1], physicsClientId=c)
        p.changeConstraint(cid, maxForce=float(max_force_n), physicsClientId=c)
        self._constraint, self.attached, self._T_link_from_attached = cid, body, T_link_from_body

    # -- suction ----------------------------------------------------------------------------------
    def seal_test(self, candidate_ids) -> int | None:
        """The body among candidate_ids the cup would seal on now, or None (see suction_on)."""
        g = self.gripper
        if not isinstance(g, Suction):
            raise TypeError("the seal test needs a suction gripper")
        T = self.T_world_from_tcp()
        n = self.params.suction_rays
        r = g.cup_diameter_m / 2 * 0.8
        ang = 2 * np.pi * np.arange(n) / n
        ring = np.concatenate([np.zeros((1, 2)), np.stack([r * np.cos(ang), r * np.sin(ang)], 1)])
        z0, z1 = -0.01, g.seal_tolerance_m + 0.005
        starts = transforms.apply(T, np.column_stack([ring, np.full(len(ring), z0)]))
        ends = transforms.apply(T, np.column_stack([ring, np.full(len(ring), z1)]))
        hits = self.p.rayTestBatch(starts.tolist(), ends.tolist(), collisionFilterMask=~_TOOL_GROUP,
                                   physicsClientId=self.client)
        candidates = {int(b) for b in candidate_ids}
        bodies = {h[0] for h in hits}
        if len(bodies) != 1:
            return None
        body = bodies.pop()
        if body not in candidates:
            return None
        # depths along the TCP z axis, then the deviation from the fitted plane z = a x + b y + c
        depth = z0 + np.array([h[2] for h in hits]) * (z1 - z0)
        A = np.column_stack([ring, np.ones(len(ring))])
        coef, *_ = np.linalg.lstsq(A, depth, rcond=None)
        resid = depth - A @ coef
        if float(resid.max() - resid.min()) > g.seal_tolerance_m:
            return None
        tilt_deg = math.degrees(math.atan(math.hypot(coef[0], coef[1])))
        if tilt_deg > g.max_tilt_deg:
            return None
        return body

    def suction_on(self, candidate_ids) -> int | None:
        """Seal test (rays from the lip ring, radius 0.8 x the cup's, and its centre, along the TCP
        z axis from 1 cm behind the lip to seal_tolerance_m + 5 mm beyond it: all must hit the same
        candidate body, their depths must deviate from a fitted plane by <= seal_tolerance_m and the
        plane must be tilted <= max_tilt_deg); on success the body is fixed to the cup at their
        current relative pose with a constraint of at most max_force_n. Returns the body or None."""
        if self.attached is not None:
            return self.attached
        body = self.seal_test(candidate_ids)
        if body is None:
            return None
        self._attach(body, self.cup_link, float(self.gripper.max_force_n))
        return body

    def suction_off(self) -> None:
        """Release the part held by the cup or the jaws' grip (nothing when none is)."""
        if self._constraint is not None:
            self.p.removeConstraint(self._constraint, physicsClientId=self.client)
        self._constraint, self.attached, self._T_link_from_attached = None, None, None

    def update_hold(self) -> bool:
        """Drop the part when it drifted more than hold_max_drift_m from its attached pose relative
        to the cup or palm (the seal or the grip is lost); True while a part is held. Called on
        every physics step of this class's own motions."""
        if self.attached is None:
            return False
        p, c = self.p, self.client
        try:
            pos, q = p.getBasePositionAndOrientation(self.attached, physicsClientId=c)
        except p.error:  # the body was removed
            self.suction_off()
            return False
        T_world_from_body = transforms.make_T(rotations.matrix_from_quat_xyzw(q), pos)
        T_rel = transforms.invert(self._link_T(self.hold_link, com=True)) @ T_world_from_body
        # drift of the part's centre and, for the cup, of the point under the lip centre, in the link frame
        T0 = self._T_link_from_attached
        drift = float(np.linalg.norm(T_rel[:3, 3] - T0[:3, 3]))
        if self.cup_link is not None:
            lip_cup = np.array([0.0, 0.0, self.gripper.cup_height_m / 2])
            lip_body0 = transforms.apply(transforms.invert(T0), lip_cup)
            drift = max(drift, float(np.linalg.norm(transforms.apply(T_rel, lip_body0) - lip_cup)))
        if drift > self.params.hold_max_drift_m:
            self.suction_off()
            return False
        return True

    # -- contacts ---------------------------------------------------------------------------------
    def holding(self) -> int | None:
        """The body held: suction, the attached body; parallel jaw, a body touching both fingers."""
        if not isinstance(self.gripper, ParallelJaw) or self.attached is not None:
            return self.attached
        return self._touching_both()

    def _touching_both(self) -> int | None:
        """A body in contact with both fingers (the lowest id when several are)."""
        p, c = self.p, self.client
        touching = []
        for j in self.finger_joints:
            touching.append({pt[2] for pt in p.getContactPoints(bodyA=self.body_id, linkIndexA=j, physicsClientId=c)
                             if pt[2] != self.body_id})
        both = touching[0] & touching[1]
        return min(both) if both else None

    def contacts(self, exclude: set[int] = frozenset()) -> list[tuple[str, int]]:
        """Sorted unique (link name, body id) of the robot's current contacts with other bodies not in exclude."""
        pts = self.p.getContactPoints(bodyA=self.body_id, physicsClientId=self.client)
        out = {(self.link_names[pt[3]], pt[2]) for pt in pts if pt[2] != self.body_id and pt[2] not in exclude}
        return sorted(out)
