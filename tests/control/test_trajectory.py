"""Trajectory: segments and plans, the four approach phases and their validation."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from support.strategies import pose, rot_log, unit_quats, unit_vectors

from control import frames
from control import profiles as pr
from control import segments as sg
from control import trajectory as tr
from control.errors import InvalidInput, InvalidTransform, PlanningError

LIMITS = tr.ApproachLimits(
    speed_far_mps=0.25, speed_near_mps=0.05, speed_final_mps=0.01, angular_accel_radps2=1.0
)
"""Limits at the SAFETY.md zone caps (the defaults are 80 % of them) and an angular
acceleration of 1 rad/s² (the default is 0.5): the hand values below are computed for these
round numbers."""
FEW = settings(max_examples=25, deadline=None)
centres = arrays(np.float64, 3, elements=st.floats(-0.5, 0.5))
"""Head centres and contact points [m], each coordinate in [-0.5, 0.5]."""


# ----------------------------------------------------------------------------- planner


@dataclass(frozen=True)
class Scene:
    T_initial: np.ndarray
    x_f: np.ndarray
    x_o: np.ndarray
    radius: float
    up: np.ndarray

    def plan(self, limits: tr.ApproachLimits = LIMITS) -> tr.ApproachPlan:
        return tr.plan_approach(
            self.T_initial, self.x_f, self.x_o, self.radius, up_base=self.up, limits=limits
        )


@st.composite
def scenes(draw: st.DrawFn) -> Scene:
    """A head-sized sphere, a coil outside it (not below the head), a target on the scalp."""
    x_o = draw(centres)
    up = draw(unit_vectors)
    radius = draw(st.floats(0.1, 0.16))
    start = draw(unit_vectors.filter(lambda d: d @ up >= -0.5))
    gap = draw(st.one_of(st.just(0.0), st.floats(0.0, 0.06), st.floats(0.06, 0.6)))
    R_i = frames.quat_to_matrix(draw(unit_quats))
    scalp = draw(unit_vectors.filter(lambda d: d @ up >= -0.3))
    rho = draw(st.floats(0.07, radius - 0.03))
    x_c = x_o - 0.025 * up  # SPEC §3: x_o is 25 mm above the head centre
    return Scene(pose(R_i, x_o + (radius + gap) * start), x_c + rho * scalp, x_o, radius, up)


def phase_samples(plan: sg.MotionPlan, phase: int, dt: float = 0.02):
    samples = plan.sample(dt)
    return samples, samples.phase == phase


@FEW
@given(scenes())
def test_plan_passes_its_own_validation(scene):
    plan = scene.plan()
    result = tr.validate_plan(plan, scene.x_o, scene.radius, LIMITS)
    assert result.ok, [v.message for v in result.violations]


@FEW
@given(scenes())
def test_no_phase_1_or_2_sample_is_inside_the_sphere_and_zones_hold(scene):
    samples = scene.plan().sample(0.01)
    distance = np.linalg.norm(samples.position - scene.x_o, axis=1) - scene.radius
    early = samples.phase <= 2
    assert np.all(distance[early] >= -tr.KEEP_OUT_TOLERANCE_M)
    speed = samples.speed * (1 - 1e-9)
    assert np.all(speed <= 0.25)
    assert np.all(speed[early & (distance < 0.05 - 1e-9)] <= 0.05)
    assert np.all(speed[~early] <= 0.01)


@FEW
@given(scenes())
def test_sphere_entry_is_on_segment_from_centre_to_start_at_radius_and_coil_faces_centre(scene):
    plan = scene.plan()
    x_i, x_si = scene.T_initial[:3, 3], plan.x_sphere_entry
    assert np.linalg.norm(x_si - scene.x_o) == pytest.approx(scene.radius, abs=1e-12)
    along = (x_si - scene.x_o) @ (x_i - scene.x_o) / np.linalg.norm(x_i - scene.x_o) ** 2
    assert 0.0 < along <= 1.0 + 1e-9
    np.testing.assert_allclose(scene.x_o + along * (x_i - scene.x_o), x_si, atol=1e-12)
    phase_1 = [s for s in plan.segments if s.phase == 1]
    np.testing.assert_array_equal(plan.pose_at(0.0).T_base_tool, scene.T_initial)
    end = phase_1[-1].evaluate(phase_1[-1].t_end).T_base_tool
    np.testing.assert_array_equal(end[:3, 3], x_si)
    axis_to_centre = (scene.x_o - x_si) / scene.radius
    np.testing.assert_allclose(end[:3, 2], axis_to_centre, atol=1e-9)
    assert end[:3, 2] @ axis_to_centre > 0.999  # into the head, not away from it


@FEW
@given(scenes())
def test_phase_1_turn_and_move_start_and_end_together_within_their_limits(scene):
    plan = scene.plan()
    for segment in (s for s in plan.segments if s.phase == 1):
        assert segment.translation.t_f == segment.duration
        if segment.rotation.angle > 0.0:
            assert segment.rotation.profile.t_f == segment.duration
        assert segment.rotation.profile.v_peak <= LIMITS.angular_speed_radps * (1 + 1e-9)
    turned = [s for s in plan.segments if s.phase == 1 and s.rotation.angle > 0.0]
    assert len(turned) <= 1 and all(s is plan.segments[0] for s in turned)


@FEW
@given(scenes())
def test_phase_2_stays_on_the_sphere_on_the_shorter_arc_facing_the_centre(scene):
    plan = scene.plan()
    samples, on = phase_samples(plan, 2)
    offsets = samples.position[on] - scene.x_o
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), scene.radius, atol=1e-9)
    axes = samples.T_base_tool[on][:, :3, 2]
    np.testing.assert_allclose(axes, -offsets / scene.radius, atol=1e-9)
    u_i = (plan.x_sphere_entry - scene.x_o) / scene.radius
    u_f = (plan.x_sphere_exit - scene.x_o) / scene.radius
    arc = sum(s.translation.s for s in plan.segments if s.phase == 2)
    angle = math.atan2(np.linalg.norm(np.cross(u_i, u_f)), u_i @ u_f)
    if plan.over_vertex:
        assert arc <= (math.pi + LIMITS.antipodal_threshold_rad) * scene.radius + 1e-12
    else:
        assert arc <= math.pi * scene.radius + 1e-12
        assert arc == pytest.approx(angle * scene.radius, abs=1e-9)
    ends = [s for s in plan.segments if s.phase == 2]
    np.testing.assert_array_equal(
        ends[-1].evaluate(ends[-1].t_end).T_base_tool[:3, 3], plan.x_sphere_exit
    )


@FEW
@given(scenes())
def test_phase_3_is_a_straight_constant_speed_line_to_the_target_with_fixed_orientation(scene):
    plan = scene.plan()
    samples, on = phase_samples(plan, 3)
    on &= samples.t < plan.duration
    direction = (scene.x_f - plan.x_sphere_exit) / np.linalg.norm(scene.x_f - plan.x_sphere_exit)
    offsets = samples.position[on] - plan.x_sphere_exit
    along = offsets @ direction
    np.testing.assert_allclose(offsets, np.outer(along, direction), atol=1e-12)
    np.testing.assert_allclose(
        samples.velocity[on], np.tile(0.01 * direction, (on.sum(), 1)), rtol=1e-12, atol=1e-15
    )
    np.testing.assert_array_equal(samples.acceleration[on], 0.0)
    rotations = samples.T_base_tool[on][:, :3, :3]
    np.testing.assert_array_equal(rotations, np.broadcast_to(rotations[0], rotations.shape))
    np.testing.assert_allclose(rotations[0][:, 2], direction, atol=1e-9)  # axis along the ray
    np.testing.assert_allclose(
        plan.pose_at(plan.t_overshoot_start).T_base_tool[:3, 3], scene.x_f, atol=1e-12
    )
    np.testing.assert_allclose(plan.x_end, scene.x_f + 0.01 * direction, atol=1e-12)
    np.testing.assert_array_equal(plan.pose_at(plan.duration).T_base_tool[:3, 3], plan.x_end)
    assert plan.duration - plan.t_overshoot_start == pytest.approx(0.01 / 0.01)


@FEW
@given(scenes(), st.floats(0.02, 0.98))
def test_plan_velocities_are_derivatives_of_the_poses(scene, fraction):
    plan = scene.plan()
    h = 1e-5
    for segment in plan.segments:
        if segment.duration < 10 * h:
            continue
        t = segment.t_start + 2 * h + fraction * (segment.duration - 4 * h)
        before, now, after = plan.pose_at(t - h), plan.pose_at(t), plan.pose_at(t + h)
        A, B = before.T_base_tool, after.T_base_tool
        np.testing.assert_allclose((B[:3, 3] - A[:3, 3]) / (2 * h), now.velocity, atol=1e-5)
        omega = rot_log(B[:3, :3] @ A[:3, :3].T) / (2 * h)
        np.testing.assert_allclose(omega, now.angular_velocity, atol=1e-5)
        profile = segment.translation
        switches = [segment.t_start + k for k in (0.0, profile.t_f)]
        if isinstance(profile, pr.TrapezoidProfile):
            switches += [segment.t_start + profile.t_a, segment.t_start + profile.t_f - profile.t_a]
        if all(abs(t - k) > 3 * h for k in switches):
            numeric = (after.velocity - before.velocity) / (2 * h)
            np.testing.assert_allclose(numeric, now.acceleration, atol=1e-6)


def test_hand_computed_plan_in_a_plane():
    # Coil 400 mm out on +x, already facing the centre; target on the top of the sphere.
    R_facing = frames.rotation_with_z_axis(np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    T = pose(R_facing, [0.4, 0.0, 0.0])
    plan = tr.plan_approach(T, [0.0, 0.0, 0.08], np.zeros(3), 0.1, up_base=[0, 0, 1], limits=LIMITS)
    names = [s.name for s in plan.segments]
    assert names == ["1-far", "1-near", "2-arc", "3-approach"]
    far, near, arc, approach = plan.segments
    # Far: 250 mm at 0.25 m/s, 0.5 m/s² -> t_a 0.5 s, t_f 1.5 s. Near: 50 mm, 0.05, 0.1 -> 1.5 s.
    assert (far.duration, near.duration) == pytest.approx((1.5, 1.5))
    np.testing.assert_allclose(far.p_end, [0.15, 0.0, 0.0])
    # Arc: quarter circle, R = 0.1; v = 0.05 m/s, centripetal 0.025 m/s²: a_t = √(0.1² − 0.025²).
    a_t = math.sqrt(0.1**2 - 0.025**2)
    assert arc.translation.a == pytest.approx(a_t)
    assert arc.duration == pytest.approx(0.05 * math.pi / 0.05 + 0.05 / a_t)
    mid = plan.pose_at(arc.t_start + arc.duration / 2).T_base_tool
    c = math.sqrt(0.5)
    np.testing.assert_allclose(mid[:3, 3], [0.1 * c, 0.0, 0.1 * c], atol=1e-12)
    np.testing.assert_allclose(mid[:3, 2], [-c, 0.0, -c], atol=1e-12)
    # Approach: 20 mm to the target plus 10 mm overshoot at 10 mm/s.
    assert approach.duration == pytest.approx(3.0)
    assert plan.t_overshoot_start == pytest.approx(approach.t_start + 2.0)
    np.testing.assert_allclose(plan.x_end, [0.0, 0.0, 0.07], atol=1e-15)
    assert plan.duration == pytest.approx(1.5 + 1.5 + arc.duration + 3.0)
    assert not plan.over_vertex
    samples = plan.sample(0.1)  # arrays to draw: every 0.1 s plus each segment joint
    n = samples.t.size
    assert samples.position.shape == (n, 3) and samples.T_base_tool.shape == (n, 4, 4)
    assert {1.5, 3.0, arc.t_start, plan.duration} <= set(samples.t.tolist())
    assert samples.phase.tolist() == sorted(samples.phase.tolist())


def test_phase_2_keeps_the_whole_acceleration_with_centripetal_part_within_the_limit():
    # With 0.01 m/s² on R = 0.1 m, 50 mm/s would need 0.025 m/s² centripetal alone: the arc
    # speed drops to √(0.5 · 0.01 · 0.1) so that v²/R is half the limit.
    slow = tr.ApproachLimits(accel_near_mps2=0.01)
    scene = hand_scene()
    plan = scene.plan(slow)
    arc = plan.segments[2]
    assert arc.translation.v_peak == pytest.approx(math.sqrt(0.5 * 0.01 * 0.1))
    samples, on = phase_samples(plan, 2, dt=0.01)
    assert np.linalg.norm(samples.acceleration[on], axis=1).max() <= 0.01 * (1 + 1e-9)
    assert tr.validate_plan(plan, scene.x_o, scene.radius, slow).ok


def test_start_within_the_near_zone_uses_one_slow_trapezoid():
    T = pose(np.eye(3), [0.0, 0.13, 0.0])
    plan = tr.plan_approach(
        T, [0.05, 0.0, 0.05], np.zeros(3), 0.1, up_base=[0, 0, 1], limits=LIMITS
    )
    first = plan.segments[0]
    assert first.name == "1-near" and [s.phase for s in plan.segments].count(1) == 1
    assert first.translation.v_peak <= 0.05
    assert first.duration == first.rotation.profile.t_f == first.translation.t_f  # synchronised


@given(unit_quats, unit_vectors)
def test_start_on_the_sphere_only_turns_the_coil(q, direction):
    x_i = 0.12 * direction
    T = pose(frames.quat_to_matrix(q), x_i)
    plan = tr.plan_approach(
        T, 0.08 * direction, np.zeros(3), 0.12, up_base=[0, 0, 1], limits=LIMITS
    )
    first = plan.segments[0]
    assert plan.segments[1].phase == 2
    assert np.linalg.norm(first.p_end - x_i) <= 1e-15
    np.testing.assert_allclose(first.rotation.R_end[:, 2], -direction, atol=1e-9)


# ----------------------------------------------------------------------------- antipodal case


@st.composite
def antipodal_scenes(draw: st.DrawFn) -> Scene:
    """Start and target within the antipodal threshold of each other, the start near the
    equator; then the whole scene turned by a random rotation and moved to a random centre."""
    azimuth = draw(st.floats(0.0, 2 * math.pi))
    u_i = np.array([math.cos(azimuth), math.sin(azimuth), draw(st.floats(-0.3, 0.3))])
    u_i /= np.linalg.norm(u_i)
    off = draw(st.floats(0.0, 0.95)) * LIMITS.antipodal_threshold_rad
    spin = draw(st.floats(0.0, 2 * math.pi))
    perpendicular = frames.axis_angle_to_matrix(u_i, spin) @ np.cross(u_i, [0.0, 0.0, 1.0])
    u_f = frames.axis_angle_to_matrix(perpendicular, off) @ -u_i
    Q = frames.quat_to_matrix(draw(unit_quats))
    x_o = draw(centres)
    radius = 0.12
    x_i = x_o + (radius + draw(st.floats(0.0, 0.3))) * (Q @ u_i)
    x_f = x_o + draw(st.floats(0.05, 0.11)) * (Q @ u_f)
    return Scene(pose(Q, x_i), x_f, x_o, radius, Q @ np.array([0.0, 0.0, 1.0]))


@FEW
@given(antipodal_scenes())
def test_nearly_antipodal_arc_goes_over_the_vertex(scene):
    plan = scene.plan()
    assert plan.over_vertex
    arcs = [s for s in plan.segments if s.phase == 2]
    assert [s.name for s in arcs] == ["2-to-vertex", "2-from-vertex"]
    np.testing.assert_allclose(arcs[0].p_end, scene.x_o + scene.radius * scene.up, atol=1e-15)
    samples, on = phase_samples(plan, 2)
    heights = (samples.position[on] - scene.x_o) @ scene.up
    assert heights.max() == pytest.approx(scene.radius, abs=1e-12)
    # Over, not under: every sample is at least as high as the lower of the two ends.
    ends = np.array([plan.x_sphere_entry, plan.x_sphere_exit]) - scene.x_o
    assert heights.min() >= (ends @ scene.up).min() - 1e-9
    arc = sum(s.translation.s for s in arcs)
    assert arc <= (math.pi + LIMITS.antipodal_threshold_rad) * scene.radius
    assert tr.validate_plan(plan, scene.x_o, scene.radius, LIMITS).ok


def test_exactly_antipodal_goes_over_the_vertex_and_just_outside_threshold_does_not():
    R = frames.rotation_with_z_axis(np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    T = pose(R, [0.3, 0.0, 0.0])
    exact = tr.plan_approach(
        T, [-0.08, 0.0, 0.0], np.zeros(3), 0.1, up_base=[0, 0, 1], limits=LIMITS
    )
    assert exact.over_vertex
    vertex = exact.segments[2].evaluate(exact.segments[2].t_end).T_base_tool
    np.testing.assert_array_equal(vertex[:3, 3], [0.0, 0.0, 0.1])
    np.testing.assert_allclose(vertex[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    off = LIMITS.antipodal_threshold_rad * 1.05
    target = 0.08 * np.array([-math.cos(off), math.sin(off), 0.0])
    side = tr.plan_approach(T, target, np.zeros(3), 0.1, up_base=[0, 0, 1], limits=LIMITS)
    assert not side.over_vertex
    assert side.segments[2].translation.s == pytest.approx(0.1 * (math.pi - off))


def test_antipodal_along_the_up_axis_is_refused():
    T = pose(np.eye(3), [0.0, 0.0, -0.3])  # below the head, target on top
    with pytest.raises(PlanningError, match="antipodal"):
        tr.plan_approach(T, [0.0, 0.0, 0.08], np.zeros(3), 0.1, up_base=[0, 0, 1], limits=LIMITS)


# ----------------------------------------------------------------------------- phase 4


@given(unit_quats, centres)
def test_zeroing_retreats_5_mm_along_minus_axis_rests_and_returns_exactly(q, x_c):
    T_contact = pose(frames.quat_to_matrix(q), x_c)
    plan = tr.plan_zeroing(T_contact, LIMITS)
    axis = T_contact[:3, 2]
    np.testing.assert_allclose(plan.x_retreat, x_c - 0.005 * axis, atol=1e-15)
    assert np.linalg.norm(plan.x_retreat - x_c) == pytest.approx(0.005, rel=1e-12)
    at_zero = plan.pose_at(plan.t_zero_sensor)
    np.testing.assert_array_equal(at_zero.T_base_tool[:3, 3], plan.x_retreat)
    rest = plan.pose_at(plan.t_zero_sensor - LIMITS.zeroing_hold_s / 2)
    np.testing.assert_array_equal(rest.velocity, 0.0)
    np.testing.assert_array_equal(plan.pose_at(plan.duration).T_base_tool, T_contact)
    samples = plan.sample(0.01)
    np.testing.assert_array_equal(
        samples.T_base_tool[:, :3, :3], np.broadcast_to(T_contact[:3, :3], (samples.t.size, 3, 3))
    )
    assert np.all(samples.speed <= 0.01 * (1 + 1e-12))
    assert np.all((samples.position - x_c) @ axis <= 1e-15)  # never pushes into the head
    assert tr.validate_plan(plan, x_c, 0.1, LIMITS).ok


def test_zeroing_hand_values():
    plan = tr.plan_zeroing(np.eye(4), LIMITS)
    # 5 mm at 10 mm/s with 0.05 m/s²: t_a 0.2 s, t_f 0.5 + 0.2 = 0.7 s; rest 0.5 s.
    assert [s.duration for s in plan.segments] == pytest.approx([0.7, 0.5, 0.7])
    assert plan.t_zero_sensor == pytest.approx(1.2)
    np.testing.assert_allclose(plan.x_retreat, [0.0, 0.0, -0.005])


# ----------------------------------------------------------------------------- validation


def hand_scene() -> Scene:
    R = frames.rotation_with_z_axis(np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    return Scene(
        pose(R, [0.4, 0.0, 0.0]),
        np.array([0.0, 0.0, 0.08]),
        np.zeros(3),
        0.1,
        np.array([0.0, 0.0, 1.0]),
    )


def test_validation_flags_speed_in_the_near_zone():
    scene = hand_scene()
    plan = scene.plan(tr.ApproachLimits(near_zone_m=0.01))
    result = tr.validate_plan(plan, scene.x_o, scene.radius, LIMITS)
    assert "speed" in result.kinds
    speed = next(v for v in result.violations if v.kind == "speed")
    assert speed.phase == 1 and speed.limit == pytest.approx(0.05 * (1 + tr.LIMIT_RTOL))
    assert "phase 1: speed" in speed.message


def test_validation_flags_acceleration_and_angular_speed():
    scene = Scene(
        pose(np.eye(3), [0.4, 0.0, 0.0]),
        np.array([0.0, 0.0, 0.08]),
        np.zeros(3),
        0.1,
        np.array([0.0, 0.0, 1.0]),
    )
    fast = tr.ApproachLimits(accel_far_mps2=2.0, angular_speed_radps=2.0)
    result = tr.validate_plan(scene.plan(fast), scene.x_o, scene.radius, LIMITS)
    assert {"acceleration", "angular_speed"} <= result.kinds


def test_validation_flags_the_keep_out_sphere():
    scene = hand_scene()
    result = tr.validate_plan(scene.plan(), scene.x_o, scene.radius + 0.01, LIMITS)
    keep_out = [v for v in result.violations if v.kind == "keep_out"]
    assert {v.phase for v in keep_out} == {1, 2}
    assert max(v.worst for v in keep_out) == pytest.approx(0.01)


def test_validation_flags_jumps_between_segments():
    plan = hand_scene().plan()
    moved = replace(
        plan.segments[1], p_start=plan.segments[1].p_start + np.array([0.0, 0.001, 0.0])
    )
    jumpy = replace(plan, segments=(plan.segments[0], moved, *plan.segments[2:]))
    result = tr.validate_plan(jumpy, np.zeros(3), 0.1, LIMITS)
    assert "position_jump" in result.kinds
    turned = replace(
        plan.segments[3],
        rotation=pr.RotationMove(
            np.eye(3), np.eye(3), np.zeros(3), plan.segments[3].rotation.profile
        ),
    )
    twisted = replace(plan, segments=(*plan.segments[:3], turned))
    assert "orientation_jump" in tr.validate_plan(twisted, np.zeros(3), 0.1, LIMITS).kinds


def test_validation_rejects_bad_arguments():
    plan = hand_scene().plan()
    with pytest.raises(InvalidInput, match="MotionPlan"):
        tr.validate_plan("plan", np.zeros(3), 0.1, LIMITS)  # type: ignore[arg-type]
    with pytest.raises(InvalidInput, match="sphere_radius"):
        tr.validate_plan(plan, np.zeros(3), math.nan, LIMITS)
    with pytest.raises(InvalidInput, match="dt"):
        tr.validate_plan(plan, np.zeros(3), 0.1, LIMITS, dt=0.0)


# ----------------------------------------------------------------------------- planner errors


def test_default_speeds_are_80_percent_of_the_safety_zone_caps():
    defaults = tr.ApproachLimits()
    assert tr.ZONE_SPEED_CAPS_MPS == {
        "speed_far_mps": 0.25,
        "speed_near_mps": 0.05,
        "speed_final_mps": 0.01,
    }
    for name, cap in tr.ZONE_SPEED_CAPS_MPS.items():
        assert getattr(defaults, name) == pytest.approx(0.8 * cap)
    assert (defaults.near_zone_m, defaults.contact_overshoot_m, defaults.retreat_m) == (
        0.05,
        0.01,
        0.005,
    )


@pytest.mark.parametrize(("name", "cap"), list(tr.ZONE_SPEED_CAPS_MPS.items()))
def test_limits_reject_speeds_above_the_safety_zone_caps(name, cap):
    assert getattr(tr.ApproachLimits(**{name: cap, "speed_far_mps": 0.25}), name) == cap
    with pytest.raises(InvalidInput, match=f"{name} must be at most the SAFETY.md zone cap"):
        tr.ApproachLimits(**{name: cap * 1.01})


@pytest.mark.parametrize(
    "name",
    [f for f in tr.ApproachLimits.__dataclass_fields__ if f != "zeroing_hold_s"],
)
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan])
def test_limits_reject_zero_negative_and_nan(name, value):
    with pytest.raises(InvalidInput, match=name):
        tr.ApproachLimits(**{name: value})


def test_limits_reject_speeds_rising_toward_the_head_and_odd_holds():
    with pytest.raises(InvalidInput, match="must not rise toward the head"):
        tr.ApproachLimits(speed_near_mps=0.05, speed_far_mps=0.045)
    with pytest.raises(InvalidInput, match="zeroing_hold_s"):
        tr.ApproachLimits(zeroing_hold_s=-0.1)
    with pytest.raises(InvalidInput, match="antipodal_threshold_rad"):
        tr.ApproachLimits(antipodal_threshold_rad=1.0)


def plan_args(**changes):
    scene = hand_scene()
    args = {
        "T_base_tool_initial": scene.T_initial,
        "x_target_base": scene.x_f,
        "sphere_centre_base": scene.x_o,
        "sphere_radius": scene.radius,
        "up_base": scene.up,
        "limits": LIMITS,
    }
    args.update(changes)
    return args


@pytest.mark.parametrize(
    ("changes", "error", "message"),
    [
        ({"T_base_tool_initial": np.full((4, 4), np.nan)}, InvalidTransform, "finite"),
        ({"x_target_base": [0.0, math.nan, 0.08]}, InvalidInput, "x_target_base must be finite"),
        ({"sphere_centre_base": [math.inf, 0, 0]}, InvalidInput, "sphere_centre_base"),
        ({"sphere_radius": math.nan}, InvalidInput, "sphere_radius must be finite"),
        ({"sphere_radius": -0.1}, InvalidInput, "sphere_radius must be in"),
        ({"up_base": [0.0, 0.0, 0.0]}, InvalidInput, "up_base must be a non-zero"),
        ({"limits": None}, InvalidInput, "ApproachLimits"),
        (
            {"T_base_tool_initial": pose(np.eye(3), [0.05, 0.0, 0.0])},
            PlanningError,
            "inside the keep-out sphere.*unsafe",
        ),
        ({"x_target_base": [0.0, 0.0, 0.2]}, PlanningError, "outside the keep-out sphere"),
        ({"x_target_base": [0.0, 0.0, 0.005]}, PlanningError, "contact overshoot"),
    ],
)
def test_plan_approach_rejects_with_a_message(changes, error, message):
    with pytest.raises(error, match=message):
        tr.plan_approach(**plan_args(**changes))


def test_plan_time_and_dt_are_checked():
    plan = hand_scene().plan()
    for t, message in ((math.nan, "finite"), (-1.0, r"t must be in \[0")):
        with pytest.raises(InvalidInput, match=message):
            plan.pose_at(t)
    with pytest.raises(InvalidInput, match="more than"):
        plan.sample(1e-9)
    with pytest.raises(InvalidInput, match="dt"):
        plan.sample(-0.1)
    assert plan.pose_at(plan.duration + 5.0).velocity.tolist() == [0.0, 0.0, 0.0]


def test_plan_zeroing_rejects_bad_pose_and_limits():
    with pytest.raises(InvalidTransform, match="T_base_tool_contact"):
        tr.plan_zeroing(np.diag([1.0, 1.0, -1.0, 1.0]), LIMITS)
    with pytest.raises(InvalidInput, match="ApproachLimits"):
        tr.plan_zeroing(np.eye(4), "fast")  # type: ignore[arg-type]
