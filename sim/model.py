"""The twin's MJCF, built from code from a typed frozen parameter set (issue 3 item 3).

One scene: a UR5e built from its DH parameters, the incurved TMS coil on its flange with a
wrist force/torque sensor between them, and an ellipsoid dummy head on a 3-axis micrometer
stage in front of the robot. The parameters (defaults, units, sources) live in
:mod:`sim.model_params` (:class:`~sim.model_params.TwinModelParams`); this module turns them
into the scene. :func:`build_mjcf` writes the XML text, :func:`load_model`
compiles it, :class:`TwinHandles` gives the UR emulator typed ids and slices into it, and
:func:`dh_forward` is the DH forward kinematics (base -> flange) in numpy.

Frames (SI units; SPEC §1):

* MuJoCo's world frame **is** the UR base frame: DH frame 0 of UR's published parameters, the
  frame of the controller's ``actual_TCP_pose`` (z up, along joint 1). At ``q = 0`` the arm
  stretches along base −x and the flange sits at (−0.8172, −0.2329, 0.0628) m.
* Body ``link<i>`` (i = 1..6) carries hinge ``<joint>`` i about its local z: its frame is DH
  frame i−1 rotated by q_i about z. Its child sits at DH frame i: position ``(a_i, 0, d_i)``,
  rotation ``Rx(α_i)`` (standard DH ``Rz(θ)·Tz(d)·Tx(a)·Rx(α)``). Site ``flange`` is DH
  frame 6; MuJoCo's forward kinematics of it equals :func:`dh_forward` to rounding.
* Body ``coil`` is welded to ``link6`` at the flange. Site ``ft`` (the flange, child side) holds
  the force and torque sensors; site ``tcp`` is the coil-floor centre, ``sim.rig.T_FLANGE_TOOL``
  from the flange, axes parallel to the flange's; tool +z points out of the floor into the head.
* Body ``head`` is the head (ear-line) frame of ``sim.rig.HeadGeometry``; the ellipsoid centre
  is ``centre_raise`` above it. The stage slides ``stage_x/y/z`` move it along **base** axes.

Wrist F/T sign convention (TWIN-NOTES pitfalls 1 and 7): ``sensordata[ft_force]`` and
``sensordata[ft_torque]`` are the force [N] and torque [N·m] that the wrist (parent, ``link6``)
applies to the coil (child), in flange axes, the torque about the flange origin. MuJoCo computes
them from the Newton-Euler balance of the coil, so they are inertial: at rest out of contact
they read ``−m·g`` in flange axes (the wrist holds the coil up: −14.7 N along flange z with
the flange pointing down, for the default 1.5 kg), in motion they add ``m·a``, and in static
contact they read (wrench the coil applies to the head) − ``m·g``. After subtracting the
out-of-contact reading (``zero_ftsensor``), pressing the floor into the head therefore reads
**+z**, tool-on-environment, the sign of UR's ``force_mode`` wrench. The UR emulator models
the payload compensation and moves the reference point to the TCP
(``τ_tcp = τ_flange − r × f``, ``r`` the flange -> TCP offset in flange axes).

Joint drive (how a later UR emulator servos the arm): each arm joint has a position servo
(``<position>``: ``τ = kp·(ctrl − q) − kv·q̇``, clamped to the joint's torque limit). ``kv`` is
integrated implicitly by ``implicitfast``. To track a reference ``(q_ref, q̇_ref)`` without
lag, set ``ctrl = q_ref + (kv/kp)·q̇_ref`` (:attr:`TwinHandles.arm_velocity_feedforward`),
which gives ``τ = kp·(q_ref − q) + kv·(q̇_ref − q̇)``; interpolate the reference at every
physics step (TWIN-NOTES pitfall 2). Gravity of the arm and of the coil is compensated in
joint space (body ``gravcomp = 1``), as the UR controller compensates its own links and the
configured payload; acting in joint space, it leaves the coil's weight in the F/T reading
(pitfall 1). MuJoCo has no joint speed limit: the emulator enforces
:attr:`~sim.model_params.UR5eParams.speed_limit`.

Stage drive: each slide has a stiff position servo (``kp`` 1e6 N/m: 40 N moves it 0.04 mm),
and the stage carries the head's weight (``gravcomp = 1``), like a micrometer stage on a table.

Contacts: only the coil floor against the head, and the arm links and coil housing against
the head (contype/conaffinity bits); the arm never collides with itself. The head and floor
geoms carry the same ``solref``/``solimp``/``friction``/``condim`` from
:class:`~sim.model_params.PhysicsParams`, so MuJoCo's mixing of the two geoms' values returns
them unchanged.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from control import frames
from control.arrays import FloatArray, Transform, as_array
from control.errors import InvalidInput
from sim.model_params import CoilParams, TwinModelParams, UR5eParams

ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
"""Arm joint names (UR's), base to flange; actuator ``<name>_servo`` drives joint ``<name>``."""
STAGE_JOINTS = ("stage_x", "stage_y", "stage_z")
"""Head-stage slide names, along base x, y, z; actuator ``<name>_servo`` drives each."""
FLANGE_SITE = "flange"
FT_SITE = "ft"
TCP_SITE = "tcp"
FORCE_SENSOR = "ft_force"
TORQUE_SENSOR = "ft_torque"
COIL_BODY = "coil"
HEAD_BODY = "head"
HEAD_GEOM = "head"
FLOOR_GEOM_PREFIX = "floor_"
HOME_KEY = "home"

_ARM_BITS = 2
"""contype bit of arm links and the coil housing: they hit the head, never each other."""
_CONTACT_BITS = 1
"""contype/conaffinity bit shared by the coil floor and the head."""


# --------------------------------------------------------------------------- kinematics

_DEFAULT_UR5E = UR5eParams()


def dh_forward(q: FloatArray, ur5e: UR5eParams | None = None) -> Transform:
    """T_base_flange (4, 4) [m] of the joint angles ``q`` (6,) [rad] by the standard DH formula.

    ``T = Π_i Rz(q_i)·Tz(d_i)·Tx(a_i)·Rx(α_i)`` with UR's published parameters (default
    :class:`~sim.model_params.UR5eParams`); the base is DH frame 0 (UR's base frame), the
    result DH frame 6 (the flange), the frame ``getActualTCPPose`` reports with a zero TCP offset.

    Raises:
        InvalidInput: ``q`` is not six finite numbers.
    """
    params = _DEFAULT_UR5E if ur5e is None else ur5e
    angles = as_array(q, (6,), "q")
    T = np.eye(4)
    for theta, d, a, alpha in zip(angles, params.d, params.a, params.alpha, strict=True):
        ct, st = math.cos(theta), math.sin(theta)
        ca, sa = math.cos(alpha), math.sin(alpha)
        T = T @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return T


def inverse_kinematics(
    T_base_flange: Transform, q_seed: FloatArray, ur5e: UR5eParams | None = None
) -> FloatArray:
    """Joint angles (6,) [rad] whose :func:`dh_forward` is ``T_base_flange`` (4, 4).

    Gauss-Newton on the pose error (position [m] and rotation vector [rad]) from ``q_seed``,
    with a numerical Jacobian; the branch is the one nearest the seed. For placing the arm of
    the twin at a start pose, not for control (the UR emulator servos by the Jacobian).

    Raises:
        InvalidInput: no solution within 1e-10 after 50 iterations (unreachable pose, or a
            seed on another branch).
    """
    goal = np.asarray(T_base_flange, dtype=np.float64)
    q = as_array(q_seed, (6,), "q_seed").copy()

    def error(angles: FloatArray) -> FloatArray:
        T = dh_forward(angles, ur5e)
        rotation = frames.matrix_to_rotvec(goal[:3, :3] @ T[:3, :3].T)
        return np.concatenate([goal[:3, 3] - T[:3, 3], rotation])

    for _ in range(50):
        e = error(q)
        if float(np.max(np.abs(e))) < 1e-10:
            return q
        h = 1e-7
        J = np.column_stack([(error(q + h * np.eye(6)[k]) - e) / h for k in range(6)])
        q = q - np.linalg.lstsq(J, e, rcond=None)[0]
    residual = float(np.max(np.abs(error(q))))
    raise InvalidInput(f"no inverse kinematics solution near the seed (residual {residual:.3g})")


# --------------------------------------------------------------------------- MJCF

Attr = str | float | int | tuple[float, ...] | list[float] | FloatArray
"""An MJCF attribute value: text as is, numbers as shortest round-trip reprs."""


def _text(value: Attr) -> str:
    """MJCF text of ``value``: full double precision, so MuJoCo's kinematics match the DH."""
    if isinstance(value, str):
        return value
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    return " ".join(repr(float(v)) for v in value)


def _sub(parent: ET.Element, tag: str, **attrib: Attr) -> ET.Element:
    return ET.SubElement(parent, tag, {k: _text(v) for k, v in attrib.items()})


def _quat(rotation: FloatArray) -> FloatArray:
    return frames.quat_from_matrix(rotation)


def _rot_x(angle: float) -> FloatArray:
    return frames.axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), angle)


def _cylinder_inertia(mass: float, radius: float, axis: FloatArray) -> FloatArray:
    """``fullinertia`` (Ixx Iyy Izz Ixy Ixz Iyz) [kg·m²] of a solid cylinder along ``axis``
    (its length = |axis|), about its centre."""
    length = float(np.linalg.norm(axis))
    u = axis / length
    along, across = 0.5 * mass * radius**2, mass * (3.0 * radius**2 + length**2) / 12.0
    t = across * np.eye(3) + (along - across) * np.outer(u, u)
    return np.array([t[0, 0], t[1, 1], t[2, 2], t[0, 1], t[0, 2], t[1, 2]])


def _floor_box_rotations(coil: CoilParams) -> list[FloatArray]:
    """R_tool_box (3, 3) of each floor box, row by row along tool y, then x: ``Ry(−φx)·Rx(φy)``.

    Box k along an axis sits at arc length ``s = (k − (n − 1)/2)·size/n`` from the centre,
    angle ``φ = s/R``; its local +z is the floor normal pointing at the sphere centre, its
    local x and y the floor tangents. Along y the boxes follow great circles, along x small
    circles (closer spacing away from the middle row); with half-widths ``R·tan(Δφ/2)``
    (:func:`_defaults`) neighbours' faces meet on great circles and overlap on small ones,
    so the floor has no gaps.
    """
    (nx, ny), (sx, sy), radius = coil.floor_grid, coil.floor_size, coil.floor_radius
    out = []
    for i in range(ny):
        phi_y = (i - (ny - 1) / 2.0) * sy / ny / radius
        for j in range(nx):
            phi_x = (j - (nx - 1) / 2.0) * sx / nx / radius
            rot_y = frames.axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), -phi_x)
            out.append(rot_y @ _rot_x(phi_y))
    return out


def _defaults(root: ET.Element, params: TwinModelParams) -> None:
    """Default classes: ``arm`` (links, servos), ``floor``/``head`` (the contact), ``stage``."""
    physics, coil, stage = params.physics, params.coil, params.stage
    contact: dict[str, Attr] = {
        "contype": _CONTACT_BITS,
        "conaffinity": _CONTACT_BITS,
        "condim": physics.condim,
        "friction": physics.friction,
        "solref": physics.contact_solref,
        "solimp": physics.contact_solimp,
    }
    top = _sub(root, "default")
    arm = _sub(top, "default", **{"class": "arm"})
    _sub(arm, "geom", type="capsule", contype=_ARM_BITS, conaffinity=0, group=1)
    limit = params.ur5e.joint_limit
    _sub(arm, "joint", type="hinge", axis="0 0 1", range=(-limit, limit))
    _sub(arm, "position", ctrlrange=(-limit, limit))
    (nx, ny), radius = coil.floor_grid, coil.floor_radius
    # Half-width R·tan(Δφ/2): the tangent faces of neighbours on a great circle meet exactly.
    half_x = radius * math.tan(0.5 * coil.floor_size[0] / nx / radius)
    half_y = radius * math.tan(0.5 * coil.floor_size[1] / ny / radius)
    half = (half_x, half_y, 0.5 * coil.floor_thickness)
    floor = _sub(top, "default", **{"class": "floor"})
    _sub(floor, "geom", type="box", size=half, rgba="0.9 0.9 0.95 1", **contact)
    head = _sub(top, "default", **{"class": "head"})
    _sub(head, "geom", type="ellipsoid", rgba="0.95 0.8 0.7 1", **contact)
    head[0].set("conaffinity", str(_CONTACT_BITS | _ARM_BITS))
    slide = _sub(top, "default", **{"class": "stage"})
    _sub(slide, "joint", type="slide", range=(-stage.travel, stage.travel))
    _sub(slide, "position", kp=stage.kp, kv=stage.kv, ctrlrange=(-stage.travel, stage.travel))


def _add_coil(parent: ET.Element, params: TwinModelParams) -> None:
    """The coil body at the flange: inertia, housing, floor boxes, the F/T and TCP sites."""
    coil, ur = params.coil, params.ur5e
    body = _sub(parent, "body", name=COIL_BODY, pos=(ur.a[5], 0.0, ur.d[5]), gravcomp=1)
    body.set("quat", _text(_quat(_rot_x(ur.alpha[5]))))
    tcp, radius = np.array(coil.tool_offset), coil.floor_radius
    half_x = radius * math.sin(0.5 * coil.floor_size[0] / radius)
    half_y = radius * math.sin(0.5 * coil.floor_size[1] / radius)
    box = np.array([2.0 * half_x, 2.0 * half_y, tcp[2]])
    inertia = coil.mass * (box @ box - box**2) / 12.0
    _sub(body, "inertial", pos=(tcp[0], tcp[1], 0.5 * tcp[2]), mass=coil.mass, diaginertia=inertia)
    half_z = 0.5 * (tcp[2] - coil.floor_thickness)
    _sub(
        body, "geom", name="coil_housing", type="box", size=(half_x, half_y, half_z),
        pos=(tcp[0], tcp[1], half_z), contype=_ARM_BITS, conaffinity=0, group=1,
        rgba="0.2 0.3 0.7 1",
    )  # fmt: skip
    centre, nx = tcp + np.array([0.0, 0.0, radius]), coil.floor_grid[0]
    for k, rotation in enumerate(_floor_box_rotations(coil)):
        pos = centre - (radius + 0.5 * coil.floor_thickness) * rotation[:, 2]
        name = f"{FLOOR_GEOM_PREFIX}{k // nx}_{k % nx}"
        _sub(body, "geom", name=name, pos=pos, quat=_quat(rotation), **{"class": "floor"})
    _sub(body, "site", name=FT_SITE, size=0.01, rgba="1 0 0 1")
    _sub(body, "site", name=TCP_SITE, pos=tcp, size=0.005, rgba="0 1 0 1")


def _add_arm(world: ET.Element, actuators: ET.Element, params: TwinModelParams) -> None:
    """Links 1-6 from the DH table (module docstring), each with its servo, then the coil.

    Each link's capsule runs along its DH segment ``(0, 0, 0) -> (a_i, 0, d_i)``; the
    segments along x (upper arm, forearm) are shifted along the joint axis to the published
    CoM, where UR's tubes are offset from the DH line.
    """
    ur = params.ur5e
    _sub(world, "geom", name="base", type="cylinder", size="0.075 0.04", pos="0 0 0.04",
         contype=0, conaffinity=0, group=1)  # fmt: skip
    parent, pos, rotation = world, np.zeros(3), np.eye(3)
    for i, name in enumerate(ARM_JOINTS):
        body = _sub(parent, "body", name=f"link{i + 1}", pos=pos, quat=_quat(rotation))
        body.set("gravcomp", "1")
        segment = np.array([ur.a[i], 0.0, ur.d[i]])
        com = segment + _rot_x(ur.alpha[i]) @ np.array(ur.link_com[i])
        inertia = _cylinder_inertia(ur.link_mass[i], ur.link_radius[i], segment)
        _sub(body, "inertial", pos=com, mass=ur.link_mass[i], fullinertia=inertia)
        _sub(body, "joint", name=name, armature=ur.armature[i], **{"class": "arm"})
        shift = np.array([0.0, 0.0, com[2] if ur.d[i] == 0.0 else 0.0])
        fromto = np.concatenate([shift, segment + shift])
        _sub(body, "geom", name=f"link{i + 1}", size=ur.link_radius[i], fromto=fromto,
             rgba="0.7 0.72 0.75 1", **{"class": "arm"})  # fmt: skip
        torque = ur.torque_limit[i]
        _sub(actuators, "position", name=f"{name}_servo", joint=name, kp=ur.servo_kp[i],
             kv=ur.servo_kv[i], forcerange=(-torque, torque), **{"class": "arm"})  # fmt: skip
        parent, pos, rotation = body, segment, _rot_x(ur.alpha[i])
    _sub(parent, "site", name=FLANGE_SITE, pos=pos, quat=_quat(rotation), size=0.01)
    _add_coil(parent, params)


def _add_head(world: ET.Element, actuators: ET.Element, params: TwinModelParams) -> None:
    """The stage (three slides along base x, y, z) carrying the head frame and ellipsoid."""
    head, stage = params.head, params.stage
    T_base_head = head.T_base_head
    parent = _sub(world, "body", name="stage", pos=T_base_head[:3, 3])
    plate = np.full(3, stage.carriage_mass * 0.01)  # a 0.2 m plate: 2·m·L²/12 ≈ m/100
    for name, axis in zip(STAGE_JOINTS, ("1 0 0", "0 1 0", "0 0 1"), strict=True):
        parent = _sub(parent, "body", name=name, gravcomp=1)
        _sub(parent, "inertial", pos="0 0 0", mass=stage.carriage_mass, diaginertia=plate)
        _sub(parent, "joint", name=name, axis=axis, **{"class": "stage"})
        _sub(actuators, "position", name=f"{name}_servo", joint=name, **{"class": "stage"})
    quat = _quat(T_base_head[:3, :3])
    body = _sub(parent, "body", name=HEAD_BODY, quat=quat, gravcomp=1)
    a, b, c = head.geometry.semi_axes
    centre = head.geometry.centre_head
    inertia = head.mass / 5.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    _sub(body, "inertial", pos=centre, mass=head.mass, diaginertia=inertia)
    _sub(body, "geom", name=HEAD_GEOM, size=(a, b, c), pos=centre, **{"class": "head"})


def build_mjcf(params: TwinModelParams | None = None) -> str:
    """The twin's MJCF XML text (module docstring for frames, drives and conventions).

    Args:
        params: the parameter set; default ``TwinModelParams()``.

    Raises:
        InvalidInput: ``params`` is not a :class:`TwinModelParams`.
    """
    params = TwinModelParams() if params is None else params
    if not isinstance(params, TwinModelParams):
        raise InvalidInput(f"params must be a TwinModelParams, got {type(params).__name__}")
    physics = params.physics
    root = ET.Element("mujoco", model="coilpilot_twin")
    _sub(root, "compiler", angle="radian", autolimits="true")
    option = _sub(root, "option", timestep=physics.timestep, integrator=physics.integrator,
                  cone=physics.cone, impratio=physics.impratio,
                  noslip_iterations=physics.noslip_iterations, gravity=physics.gravity)  # fmt: skip
    # The BVH midphase prunes nothing here (one head against the coil's 92 geoms, all within
    # the head's bounding sphere in contact) and costs ~6 µs per step; the contacts found
    # are the same without it (tests/sim/test_model.py).
    _sub(option, "flag", midphase="disable")
    _defaults(root, params)
    world = _sub(root, "worldbody")
    _sub(world, "light", name="top", pos="0 0 2.5", dir="0 0 -1", directional="true")
    actuators = ET.Element("actuator")
    _add_arm(world, actuators, params)
    _add_head(world, actuators, params)
    root.append(actuators)
    sensors = _sub(root, "sensor")
    _sub(sensors, "force", name=FORCE_SENSOR, site=FT_SITE)
    _sub(sensors, "torque", name=TORQUE_SENSOR, site=FT_SITE)
    home = list(params.ur5e.home) + [0.0] * len(STAGE_JOINTS)
    _sub(_sub(root, "keyframe"), "key", name=HOME_KEY, qpos=home, ctrl=home)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def write_mjcf(params: TwinModelParams | None, path: Path | str) -> Path:
    """Write :func:`build_mjcf` (``params``) to ``path`` (UTF-8); returns the path written."""
    target = Path(path)
    target.write_text(build_mjcf(params), encoding="utf-8")
    return target


def load_model(params: TwinModelParams | None = None) -> mujoco.MjModel:
    """The compiled MuJoCo model of :func:`build_mjcf` (``params``), from the XML string."""
    return mujoco.MjModel.from_xml_string(build_mjcf(params))


# --------------------------------------------------------------------------- handles


def _id(model: mujoco.MjModel, kind: str, name: str) -> int:
    """Id of the named object; :class:`InvalidInput` if the model has none (not our MJCF)."""
    index = int(mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{kind}"), name))
    if index < 0:
        raise InvalidInput(
            f"model has no {kind.lower()} named {name!r}: build it with sim.model.build_mjcf"
        )
    return index


def _span(addresses: list[int], what: str) -> slice:
    """The slice covering consecutive ``addresses``; they are consecutive in our MJCF."""
    if addresses != list(range(addresses[0], addresses[0] + len(addresses))):
        raise InvalidInput(f"{what} addresses {addresses} are not consecutive")
    return slice(addresses[0], addresses[0] + len(addresses))


@dataclass(frozen=True)
class TwinHandles:
    """Ids and slices into a compiled twin model and its ``MjData`` (built by :meth:`of`).

    Slices index ``qpos``/``qvel``/``ctrl``/``sensordata`` without copying (views), for the
    emulator's hot path: ``data.qpos[h.arm_qpos]`` are the six joint angles [rad] base to
    flange, ``data.ctrl[h.arm_ctrl]`` their servo setpoints, ``data.sensordata[h.ft_force]``
    the wrist force [N] and ``[h.ft_torque]`` the torque [N·m] (module docstring: wrist on
    coil, flange axes, about the flange origin).

    Attributes:
        arm_joints, arm_actuators: ids of the six arm joints and their servos.
        arm_qpos, arm_qvel, arm_ctrl: slices of the arm in ``qpos``, ``qvel``, ``ctrl``.
        arm_velocity_feedforward: ``kv/kp`` [s] per arm servo (6,): setpoint
            ``q_ref + kv/kp·q̇_ref`` tracks ``(q_ref, q̇_ref)`` without lag.
        stage_joints, stage_actuators, stage_qpos, stage_qvel, stage_ctrl: the same for the
            x, y, z stage slides [m].
        flange_site, ft_site, tcp_site: site ids (DH frame 6; F/T; coil-floor centre).
        ft_force, ft_torque: slices of the F/T sensors in ``sensordata``.
        coil_body, head_body: body ids (the head body is the head/ear-line frame).
        head_geom: the ellipsoid's geom id.
        floor_geoms: geom ids of the coil-floor boxes.
    """

    arm_joints: tuple[int, ...]
    arm_actuators: tuple[int, ...]
    arm_qpos: slice
    arm_qvel: slice
    arm_ctrl: slice
    arm_velocity_feedforward: tuple[float, ...]
    stage_joints: tuple[int, ...]
    stage_actuators: tuple[int, ...]
    stage_qpos: slice
    stage_qvel: slice
    stage_ctrl: slice
    flange_site: int
    ft_site: int
    tcp_site: int
    ft_force: slice
    ft_torque: slice
    coil_body: int
    head_body: int
    head_geom: int
    floor_geoms: tuple[int, ...]

    @classmethod
    def of(cls, model: mujoco.MjModel) -> TwinHandles:
        """The handles of ``model`` (compiled from :func:`build_mjcf`).

        Raises:
            InvalidInput: a named object is missing or an address block is not contiguous.
        """
        arm_joints = tuple(_id(model, "JOINT", n) for n in ARM_JOINTS)
        arm_act = tuple(_id(model, "ACTUATOR", f"{n}_servo") for n in ARM_JOINTS)
        stage_joints = tuple(_id(model, "JOINT", n) for n in STAGE_JOINTS)
        stage_act = tuple(_id(model, "ACTUATOR", f"{n}_servo") for n in STAGE_JOINTS)

        def joints(ids: tuple[int, ...], what: str) -> tuple[slice, slice]:
            qpos = _span([int(model.jnt_qposadr[j]) for j in ids], f"{what} qpos")
            qvel = _span([int(model.jnt_dofadr[j]) for j in ids], f"{what} qvel")
            return qpos, qvel

        def ctrl(ids: tuple[int, ...], what: str) -> slice:
            return _span([int(model.actuator_ctrladr[a]) for a in ids], f"{what} ctrl")

        def sensor(name: str) -> slice:
            index = _id(model, "SENSOR", name)
            start = int(model.sensor_adr[index])
            return slice(start, start + int(model.sensor_dim[index]))

        arm_qpos, arm_qvel = joints(arm_joints, "arm joint")
        stage_qpos, stage_qvel = joints(stage_joints, "stage joint")
        floor = tuple(
            g
            for g in range(model.ngeom)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith(
                FLOOR_GEOM_PREFIX
            )
        )
        feedforward = tuple(
            float(-model.actuator_biasprm[a, 2] / model.actuator_gainprm[a, 0]) for a in arm_act
        )
        return cls(
            arm_joints=arm_joints,
            arm_actuators=arm_act,
            arm_qpos=arm_qpos,
            arm_qvel=arm_qvel,
            arm_ctrl=ctrl(arm_act, "arm actuator"),
            arm_velocity_feedforward=feedforward,
            stage_joints=stage_joints,
            stage_actuators=stage_act,
            stage_qpos=stage_qpos,
            stage_qvel=stage_qvel,
            stage_ctrl=ctrl(stage_act, "stage actuator"),
            flange_site=_id(model, "SITE", FLANGE_SITE),
            ft_site=_id(model, "SITE", FT_SITE),
            tcp_site=_id(model, "SITE", TCP_SITE),
            ft_force=sensor(FORCE_SENSOR),
            ft_torque=sensor(TORQUE_SENSOR),
            coil_body=_id(model, "BODY", COIL_BODY),
            head_body=_id(model, "BODY", HEAD_BODY),
            head_geom=_id(model, "GEOM", HEAD_GEOM),
            floor_geoms=floor,
        )
