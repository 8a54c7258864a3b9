"""The twin's MJCF (sim.model) and its parameters (sim.model_params): it compiles and steps
cleanly, MuJoCo's kinematics match the DH formula, the coil floor and TCP sit where the
parameters say, the head rides its stage, and the wrist F/T sensor reads contact with the
documented sign.

Frames: base = MuJoCo world = UR base; flange = DH frame 6; tool = coil-floor centre, axes
parallel to the flange's, +z into the head. Units: m, rad, N, N·m.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from control import frames
from control.errors import InvalidInput
from sim import model, model_params
from sim.rig import T_FLANGE_TOOL, HeadGeometry

joint_angles = arrays(np.float64, 6, elements=st.floats(-2.0 * math.pi, 2.0 * math.pi))
"""(6,) joint angles [rad] over the UR5e's ±360° range."""

_MODEL = model.load_model()
"""The default model, shared by the tests that only read it."""


@pytest.fixture(scope="module")
def twin():
    """The default model and its handles (read-only: tests that edit a model build their own)."""
    return _MODEL, model.TwinHandles.of(_MODEL)


def site_pose(m, d, site: int) -> np.ndarray:
    """T_base_site (4, 4) from MuJoCo's kinematics."""
    return frames.make_transform(d.site_xmat[site].reshape(3, 3), d.site_xpos[site])


def warnings_raised(d) -> list[int]:
    return [int(w.number) for w in d.warning]


# ----------------------------------------------------------------------------- stepping


def test_scene_steps_500_times_at_home_without_warnings_or_nan(twin):
    m, h = twin
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home"))
    for _ in range(500):
        mujoco.mj_step(m, d)
    assert warnings_raised(d) == [0] * len(d.warning)
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    assert d.ncon == 0  # the home pose is away from the head
    # Gravity compensation and the servos hold the arm where the keyframe put it.
    np.testing.assert_allclose(d.qpos[h.arm_qpos], model_params.UR5eParams().home, atol=1e-9)


def test_physics_options_are_the_twin_notes_ones(twin):
    m, _ = twin
    assert m.opt.timestep == 0.001
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.noslip_iterations == 10
    assert m.opt.impratio == 10.0


def test_contact_parameters_reach_both_contact_geoms(twin):
    m, h = twin
    physics = model_params.PhysicsParams()
    for geom in (h.head_geom, h.floor_geoms[0], h.floor_geoms[-1]):
        np.testing.assert_allclose(m.geom_solref[geom], physics.contact_solref)
        np.testing.assert_allclose(m.geom_solimp[geom], physics.contact_solimp)
        np.testing.assert_allclose(m.geom_friction[geom], physics.friction)


# ----------------------------------------------------------------------------- kinematics


@settings(max_examples=30, deadline=None)
@given(joint_angles)
def test_mujoco_flange_matches_the_dh_formula(q):
    m = _MODEL
    d = mujoco.MjData(m)
    d.qpos[:6] = q
    mujoco.mj_kinematics(m, d)
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    np.testing.assert_allclose(site_pose(m, d, flange), model.dh_forward(q), rtol=0, atol=1e-12)


def test_dh_zero_pose_is_the_hand_computed_one():
    # q = 0: x = a2 + a3, y = −(d4 + d6), z = d1 − d5; R = Rx(π/2) (product of the α's).
    T = model.dh_forward(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)


def test_dh_wrist_3_spins_the_flange_about_its_own_z():
    q = np.array([0.3, -1.0, 1.2, -0.4, 0.8, 0.0])
    spun = q + np.array([0, 0, 0, 0, 0, 0.7])
    T, T_spun = model.dh_forward(q), model.dh_forward(spun)
    np.testing.assert_allclose(T_spun[:3, 3], T[:3, 3], atol=1e-15)
    rz = frames.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 0.7)
    np.testing.assert_allclose(T_spun[:3, :3], T[:3, :3] @ rz, atol=1e-15)


@pytest.mark.parametrize(
    ("q", "match"),
    [([0.0] * 5, r"q must have shape \(6\)"), ([0, 0, math.nan, 0, 0, 0], "q must be finite")],
)
def test_dh_rejects_bad_joint_vectors(q, match):
    with pytest.raises(InvalidInput, match=match):
        model.dh_forward(np.array(q))


@settings(max_examples=10, deadline=None)
@given(joint_angles)
def test_tcp_is_the_rig_tool_offset_from_the_flange_with_parallel_axes(q):
    m = _MODEL
    d = mujoco.MjData(m)
    d.qpos[:6] = q
    mujoco.mj_kinematics(m, d)
    h = model.TwinHandles.of(m)
    T_flange_tcp = frames.invert(site_pose(m, d, h.flange_site)) @ site_pose(m, d, h.tcp_site)
    np.testing.assert_allclose(T_flange_tcp, T_FLANGE_TOOL, atol=1e-12)
    assert T_FLANGE_TOOL[2, 3] == 0.11  # the number the coil must follow (rig, SPEC §1)


# ----------------------------------------------------------------------------- coil floor


def floor_in_tool(m, h):
    """Floor-box centres (N, 3) and local axes (N, 3, 3) (columns x, y, z) in the tool frame,
    in the order of ``h.floor_geoms`` (row by row along tool y, boxes along x in each row)."""
    d = mujoco.MjData(m)
    d.qpos[:6] = [0.4, -1.1, 1.3, -0.7, 0.9, 0.2]  # any pose: the floor is rigid on the coil
    mujoco.mj_kinematics(m, d)
    T_tool_base = frames.invert(site_pose(m, d, h.tcp_site))
    ids = list(h.floor_geoms)
    centres = frames.transform_points(T_tool_base, d.geom_xpos[ids])
    axes = np.array([T_tool_base[:3, :3] @ d.geom_xmat[g].reshape(3, 3) for g in ids])
    return centres, axes


@pytest.mark.parametrize(
    "coil",
    [
        model_params.CoilParams(),
        model_params.CoilParams(floor_radius=0.1, floor_grid=(5, 3), floor_thickness=0.003),
    ],
)
def test_coil_floor_is_concave_toward_tool_z_on_the_configured_sphere(coil):
    m = model.load_model(model_params.TwinModelParams(coil=coil))
    h = model.TwinHandles.of(m)
    centres, frames_box = floor_in_tool(m, h)
    axes = frames_box[:, :, 2]
    nx, ny = coil.floor_grid
    assert len(h.floor_geoms) == nx * ny
    R, half_t = coil.floor_radius, 0.5 * coil.floor_thickness
    sphere_centre = np.array([0.0, 0.0, R])  # R along tool +z from the TCP
    # Box centres sit half a thickness behind the sphere; their contact faces lie on it.
    np.testing.assert_allclose(
        np.linalg.norm(centres - sphere_centre, axis=1), R + half_t, atol=1e-12
    )
    faces = centres + half_t * axes
    np.testing.assert_allclose(np.linalg.norm(faces - sphere_centre, axis=1), R, atol=1e-12)
    # Each box faces the sphere centre (tangent to the arc) ...
    toward = (sphere_centre - centres) / np.linalg.norm(sphere_centre - centres, axis=1)[:, None]
    np.testing.assert_allclose(axes, toward, atol=1e-12)
    # ... the middle box's face passes through the TCP, and the rim curls toward +z.
    middle = np.argmin(np.linalg.norm(faces[:, :2], axis=1))
    np.testing.assert_allclose(faces[middle], [0.0, 0.0, 0.0], atol=1e-12)
    assert np.all(faces[:, 2] >= -1e-12)
    half_arc_x = 0.5 * coil.floor_size[0] * (nx - 1) / nx
    rim_x = faces[np.argmax(faces[:, 0])]
    assert rim_x[2] == pytest.approx(R * (1.0 - math.cos(half_arc_x / R)), abs=1e-12)
    # Neighbours along tool y (great circles) meet edge to edge: the floor has no gaps.
    half_y = m.geom_size[h.floor_geoms[0], 1]
    assert half_y == pytest.approx(R * math.tan(0.5 * coil.floor_size[1] / ny / R), abs=1e-15)
    y_axes = frames_box[:, :, 1]
    for k in range(nx * (ny - 1)):  # box k and the next one along y
        upper, lower = faces[k] + half_y * y_axes[k], faces[k + nx] - half_y * y_axes[k + nx]
        np.testing.assert_allclose(upper, lower, atol=1e-12)


def test_coil_mass_and_frames_follow_the_parameters(twin):
    m, h = twin
    assert m.body_mass[h.coil_body] == model_params.CoilParams().mass
    np.testing.assert_allclose(m.body_ipos[h.coil_body], [0.0, 0.0, 0.055], atol=1e-15)


# ----------------------------------------------------------------------------- head stage


def test_head_is_the_rig_ellipsoid_at_the_nominal_pose(twin):
    m, h = twin
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    assert m.geom_type[h.head_geom] == mujoco.mjtGeom.mjGEOM_ELLIPSOID
    np.testing.assert_allclose(m.geom_size[h.head_geom], HeadGeometry().semi_axes, atol=1e-15)
    np.testing.assert_allclose(d.geom_xpos[h.head_geom], [0.5, 0.0, 0.3], atol=1e-15)
    # The head body is the ear-line frame: centre_raise below the ellipsoid centre.
    np.testing.assert_allclose(d.xpos[h.head_body], [0.5, 0.0, 0.3 - 0.03], atol=1e-15)


def test_head_semi_axes_and_pose_follow_the_parameters():
    geometry = HeadGeometry(semi_axes=(0.1, 0.08, 0.09), centre_raise=0.02)
    head = model_params.HeadParams(
        geometry=geometry, centre_base=(0.45, 0.05, 0.25), rotvec_base=(0.0, 0.0, 0.3)
    )
    m = model.load_model(model_params.TwinModelParams(head=head))
    h = model.TwinHandles.of(m)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(m.geom_size[h.head_geom], (0.1, 0.08, 0.09))
    np.testing.assert_allclose(d.geom_xpos[h.head_geom], (0.45, 0.05, 0.25), atol=1e-15)
    rz = frames.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 0.3)
    np.testing.assert_allclose(d.geom_xmat[h.head_geom].reshape(3, 3), rz, atol=1e-15)


def test_stage_slides_move_the_head_along_base_axes(twin):
    m, h = twin
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    start = d.geom_xpos[h.head_geom].copy()
    offset = np.array([0.007, 0.005, -0.004])
    d.qpos[h.stage_qpos] = offset
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.geom_xpos[h.head_geom] - start, offset, atol=1e-15)


def test_stage_servos_drive_the_head_to_the_setpoint(twin):
    m, h = twin
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    start = d.geom_xpos[h.head_geom].copy()
    target = np.array([0.007, -0.005, 0.003])
    d.ctrl[h.stage_ctrl] = target
    for _ in range(200):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.geom_xpos[h.head_geom] - start, target, atol=1e-6)
    assert warnings_raised(d) == [0] * len(d.warning)


# ----------------------------------------------------------------------------- XML, handles


def test_written_xml_loads_back_with_the_same_counts(twin, tmp_path):
    m, _ = twin
    path = model.write_mjcf(model_params.TwinModelParams(), tmp_path / "twin.xml")
    back = mujoco.MjModel.from_xml_path(str(path))
    for count in ("nbody", "ngeom", "njnt", "nu", "nsensor", "nsite", "nkey"):
        assert getattr(back, count) == getattr(m, count), count
    assert (m.nbody, m.ngeom, m.njnt) == (13, 100, 9)  # 13×7 floor + housing + 6 links + ...


def test_handles_address_the_named_objects(twin):
    m, h = twin
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in h.arm_joints]
    assert names == list(model.ARM_JOINTS)
    assert [m.actuator_trnid[a, 0] for a in h.arm_actuators] == list(h.arm_joints)
    assert [m.actuator_trnid[a, 0] for a in h.stage_actuators] == list(h.stage_joints)
    assert (h.arm_qpos, h.stage_qpos, h.stage_ctrl) == (slice(0, 6), slice(6, 9), slice(6, 9))
    assert h.ft_torque.stop - h.ft_torque.start == 3 == h.ft_force.stop - h.ft_force.start
    ur = model_params.UR5eParams()
    np.testing.assert_allclose(h.arm_velocity_feedforward, np.divide(ur.servo_kv, ur.servo_kp))
    np.testing.assert_allclose(m.actuator_forcerange[h.arm_actuators[3]], [-28.0, 28.0])
    np.testing.assert_allclose(m.jnt_range[h.arm_joints[0]], [-2 * math.pi, 2 * math.pi])


def test_handles_refuse_a_model_that_is_not_the_twin():
    other = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    with pytest.raises(InvalidInput, match="no joint named 'shoulder_pan'"):
        model.TwinHandles.of(other)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (
            lambda: model_params.UR5eParams(link_mass=(1.0,) * 5),
            r"link_mass must be a sequence of 6",
        ),
        (
            lambda: model_params.UR5eParams(torque_limit=(150, 150, 150, 28, 28, 0)),
            r"torque_limit\[5\]",
        ),
        (
            lambda: model_params.UR5eParams(d=(0.1625, 0, 0, math.nan, 0.0997, 0.0996)),
            r"d\[3\] must be",
        ),
        (
            lambda: model_params.UR5eParams(d=(0.1625, 0, 0, 0, 0.0997, 0.0996), a=(0.0,) * 6),
            "link 2",
        ),
        (lambda: model_params.UR5eParams(home=(0, 0, 7.0, 0, 0, 0)), r"home\[2\] must be within"),
        (lambda: model_params.UR5eParams(link_com=((0, 0, 0),) * 5), r"link_com must have shape"),
        (lambda: model_params.CoilParams(mass=0.0), r"CoilParams.mass must be in \(0"),
        (lambda: model_params.CoilParams(floor_grid=(13, 0)), "floor_grid must be two integers"),
        (
            lambda: model_params.CoilParams(floor_size=(0.4, 0.09)),
            r"floor_size\[0\] / 2 must subtend",
        ),
        (lambda: model_params.CoilParams(tool_offset=(0, 0, 0.004)), "more than floor_thickness"),
        (lambda: model_params.CoilParams(floor_thickness=0.07), "floor_thickness must be <"),
        (lambda: model_params.HeadParams(geometry=HeadGeometry(semi_axes=(0.1, 0.0, 0.1))), "> 0"),
        (lambda: model_params.HeadParams(geometry=HeadGeometry(centre_raise=0.09)), "centre_raise"),
        (lambda: model_params.HeadParams(centre_base=(0.5, 0.0)), "centre_base must be a sequence"),
        (lambda: model_params.StageParams(travel=-0.01), r"StageParams.travel must be in \(0"),
        (lambda: model_params.PhysicsParams(timestep=0.0), r"timestep must be in \(0"),
        (lambda: model_params.PhysicsParams(integrator="Eulr"), "integrator must be one of"),
        (lambda: model_params.PhysicsParams(cone="round"), "cone must be one of"),
        (
            lambda: model_params.PhysicsParams(noslip_iterations=-1),
            "noslip_iterations must be an int",
        ),
        (lambda: model_params.PhysicsParams(contact_solref=(0.001, 1.0)), "timeconst must be ≥ 2·"),
        (lambda: model_params.PhysicsParams(contact_solref=(0.02, -1.0)), r"\(timeconst > 0"),
        (lambda: model_params.PhysicsParams(contact_solimp=(0.9, 1.0, 0.001, 0.5, 2)), "dmax"),
        (lambda: model_params.PhysicsParams(friction=(-0.1, 0.005, 0.0001)), r"friction\[0\]"),
        (lambda: model_params.PhysicsParams(condim=2), "condim must be 1, 3, 4 or 6"),
        (
            lambda: model_params.TwinModelParams(coil=model_params.HeadParams()),
            "coil must be a CoilParams",
        ),
        (lambda: model.build_mjcf("twin.xml"), "params must be a TwinModelParams"),
    ],
)
def test_invalid_parameters_are_refused_with_a_message(make, match):
    with pytest.raises(InvalidInput, match=match):
        make()


def test_parameters_are_frozen_and_coerced_to_floats():
    physics = model_params.PhysicsParams(timestep="0.002", contact_solref=(0.01, 1))
    assert physics.timestep == 0.002 and physics.contact_solref == (0.01, 1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        physics.timestep = 0.001
    assert model_params.PhysicsParams(contact_solref=(-5e4, -100.0)).contact_solref == (
        -5e4,
        -100.0,
    )


# ----------------------------------------------------------------------------- F/T sensor


def test_ft_reads_the_coil_weight_held_by_the_wrist_at_rest(twin):
    # Home: flange z points down, so the wrist holds the coil up along flange −z.
    m, h = twin
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    weight_n = model_params.CoilParams().mass * 9.81
    np.testing.assert_allclose(
        d.site_xmat[h.flange_site].reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-12
    )
    np.testing.assert_allclose(d.sensordata[h.ft_force], [0.0, 0.0, -weight_n], atol=1e-9)
    np.testing.assert_allclose(d.sensordata[h.ft_torque], 0.0, atol=1e-9)


def _pressed_scene(push_n: float):
    """The coil floor, flange down, held 2 mm above the head's vertex by the arm servos; the
    stage z servo is switched off and ``push_n`` upward presses the head into the floor for
    1 s. Returns the model, handles, data and the F/T reading zeroed out of contact."""
    params = model_params.TwinModelParams()
    m = model.load_model(params)
    h = model.TwinHandles.of(m)
    d = mujoco.MjData(m)
    vertex = np.array(model_params.NOMINAL_HEAD_CENTRE_BASE) + np.array(
        [0, 0, HeadGeometry().semi_axes[2]]
    )
    T_base_tool = frames.make_transform(
        np.diag([1.0, -1.0, -1.0]), vertex + np.array([0, 0, 0.002])
    )
    seed = np.array([math.pi, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
    q = model.inverse_kinematics(T_base_tool @ frames.invert(T_FLANGE_TOOL), seed)
    d.qpos[h.arm_qpos] = q
    d.ctrl[h.arm_ctrl] = q
    for _ in range(100):
        mujoco.mj_step(m, d)
    assert d.ncon == 0
    zero = d.sensordata.copy()  # zero_ftsensor out of contact

    stage_z = h.stage_actuators[2]
    m.actuator_gainprm[stage_z, 0] = 0.0
    m.actuator_biasprm[stage_z, :3] = 0.0
    d.xfrc_applied[h.head_body, 2] = push_n
    for _ in range(1000):
        mujoco.mj_step(m, d)
    return m, h, d, zero


def test_ft_reads_a_push_into_the_head_as_plus_tool_z():
    """Pressed 20 N into the floor (_pressed_scene), after zeroing out of contact the F/T
    reads +20 N along tool +z (tool-on-head), balanced by the summed contact forces, with the
    contact centred (|τ_tcp|/F small)."""
    push_n = 20.0
    m, h, d, zero = _pressed_scene(push_n)

    assert warnings_raised(d) == [0] * len(d.warning)
    assert d.ncon >= 1
    force_tool = d.sensordata[h.ft_force] - zero[h.ft_force]
    torque_flange = d.sensordata[h.ft_torque] - zero[h.ft_torque]
    assert force_tool[2] == pytest.approx(push_n, rel=0.01)
    # The contact forces on the coil balance the wrist's push (static equilibrium).
    on_coil = np.zeros(3)
    for i in range(d.ncon):
        contact, f6 = d.contact[i], np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f6)
        on_geom2 = contact.frame.reshape(3, 3).T @ f6[:3]
        on_coil += on_geom2 if contact.geom2 in h.floor_geoms else -on_geom2
    R_base_flange = d.site_xmat[h.flange_site].reshape(3, 3)
    np.testing.assert_allclose(R_base_flange @ force_tool, -on_coil, atol=0.02 * push_n)
    # Centred on the vertex: the torque about the TCP is a small fraction of F·(1 mm).
    torque_tcp = torque_flange - np.cross(T_FLANGE_TOOL[:3, 3], force_tool)
    assert np.linalg.norm(torque_tcp) / force_tool[2] < 0.002


def test_inverse_kinematics_recovers_a_reachable_pose_and_refuses_an_unreachable_one():
    q_true = np.array([3.0, -1.6, 1.1, -1.0, -1.57, -1.7])
    T = model.dh_forward(q_true)
    q = model.inverse_kinematics(T, q_true + 0.05)
    np.testing.assert_allclose(model.dh_forward(q), T, atol=1e-9)
    far = frames.make_transform(np.eye(3), np.array([2.0, 0.0, 0.5]))
    with pytest.raises(InvalidInput, match="no inverse kinematics solution"):
        model.inverse_kinematics(far, q_true)


def test_contacts_are_the_same_with_the_midphase_disabled():
    """The model disables MuJoCo's BVH midphase for speed; in contact it must find exactly the
    contacts the midphase finds (same geoms, depths and positions)."""
    m, _, d, _ = _pressed_scene(20.0)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MIDPHASE

    def contacts(flags: int) -> list[tuple[int, int, float, tuple[float, ...]]]:
        m.opt.disableflags = flags
        probe = mujoco.MjData(m)
        mujoco.mj_copyData(probe, m, d)
        mujoco.mj_forward(m, probe)
        found = [
            (int(c.geom1), int(c.geom2), float(c.dist), tuple(c.pos.tolist()))
            for c in probe.contact[: probe.ncon]
        ]
        return sorted(found)

    without = contacts(int(m.opt.disableflags))
    with_midphase = contacts(int(m.opt.disableflags) & ~int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE))
    assert len(without) >= 1
    assert without == with_midphase
