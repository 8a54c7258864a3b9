"""Approach trajectories: the four phases of SPEC §3 and their check.

Implements SPEC §3 (paper §III) within the speed zones of SAFETY.md requirement 5:
:func:`plan_approach` (phases 1-3) and :func:`plan_zeroing` (phase 4) build a
:class:`~control.segments.MotionPlan` of straight and great-circle segments
(:mod:`control.segments`), timed by the profiles of :mod:`control.profiles`, under
:class:`ApproachLimits`; :func:`validate_plan` samples a plan
and checks it against the keep-out sphere and the zones. All positions are in the robot base
frame [m], times in [s], rotations are (3, 3) matrices and poses ``T_base_tool`` (4, 4); the
tool frame is the centre of the coil floor with +z, the coil axis, pointing from the floor into
the head.

Choices where SPEC §3 is silent (each is repeated where it is implemented):

* Speed zones (SAFETY 5): phase 1 is split into a *far* trapezoid (≤ ``speed_far_mps``) that
  stops where the path enters the near zone, ``near_zone_m`` from the sphere, and a *near*
  trapezoid (≤ ``speed_near_mps``) from there to the sphere. The coil stops for an instant at
  the zone boundary; in exchange every piece is a plain trapezoid that never exceeds its zone.
  The coil turns to face x_o during the far trapezoid, so it already faces x_o near the head.
* Nearly antipodal x_si, x_sf (arc angle within ``antipodal_threshold_rad``, default 5°, of π):
  phase 2 is two arcs over the vertex x_o + R·up, with a stop there.
* x_f outside the sphere, or x_i inside it, is a :class:`~control.errors.PlanningError`.
* Phase 4 rests ``zeroing_hold_s`` at the retreat point for the sensor to settle.
* Position and orientation moved together are synchronised: the slower of the two sets the
  duration and the other is re-timed to it with its own acceleration and a lower cruise speed
  (:func:`control.profiles.synchronise`), so both start and stop together and neither exceeds
  its limits.
* Phase 2 keeps the whole TCP acceleration, centripetal part included, within
  ``accel_near_mps2`` and the coil's angular speed within ``angular_speed_radps``.
* Phase 3 runs at constant speed with no ramps (the paper's "without the third phase"): its
  commanded speed steps from 0 to ``speed_final_mps`` (≤ 10 mm/s) and back; the robot's own
  ``speedL``/``moveL`` acceleration realises the step (at 0.5 m/s² it lasts 20 ms and 0.1 mm).
  The plan reports zero acceleration inside phase 3; the steps are not samples.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, fields, replace

import numpy as np

from control.arrays import (
    ArrayLike,
    FloatArray,
    Matrix3,
    Vec3,
    as_float,
    as_positive,
    as_unit,
    as_vec3,
)
from control.errors import InvalidInput, PlanningError
from control.frames import (
    cross,
    rotation_aligning,
    rotation_angle_between,
    rotvec_to_matrix,
    validate_transform,
)
from control.profiles import (
    ConstantSpeedProfile,
    Profile,
    RotationMove,
    TrapezoidProfile,
    plan_rotation,
    synchronise,
    trapezoid_profile,
)
from control.segments import ArcSegment, IntArray, LineSegment, MotionPlan, Segment

KEEP_OUT_TOLERANCE_M = 1e-6
"""A phase-1/2 point counts as inside the keep-out sphere only if it is more than this [m]
inside; a start within this band of the surface counts as on it."""

ZONE_TOLERANCE_M = 1e-9
"""The near-zone limits apply where the distance to the sphere is below ``near_zone_m`` minus
this [m]: the far trapezoid decelerates *to* the boundary and must not be judged by the
near-zone acceleration because of rounding."""

LIMIT_RTOL = 1e-9
"""Relative tolerance of :func:`validate_plan` on speed and acceleration limits."""

JOINT_TOLERANCE = 1e-9
"""Largest position [m] and orientation [rad] jump allowed where two segments meet."""

_ANTIPODAL_DEFAULT_RAD = math.radians(5.0)


# --------------------------------------------------------------------------- parameters


ZONE_SPEED_CAPS_MPS = {"speed_far_mps": 0.25, "speed_near_mps": 0.05, "speed_final_mps": 0.01}
"""SAFETY.md requirement 5's speed zones [m/s]: 250 mm/s outside the sphere, 50 mm/s within
50 mm of it, 10 mm/s on the final approach. Stated here again on purpose: the planner does not
import the safety layer that checks it (docs/architecture.md, "Boundaries")."""


@dataclass(frozen=True)
class ApproachLimits:
    """Speeds, accelerations and distances of the approach (SPEC §3, SAFETY.md requirement 5).

    The speed defaults are 80 % of the SAFETY 5 zone caps (:data:`ZONE_SPEED_CAPS_MPS`), so
    that path-tracking error and speed-measurement noise of a normal approach never trip the
    independent safety layer, which stops at the caps themselves. They may be configured down,
    never above the caps. Speeds must not rise toward the head:
    ``speed_final_mps ≤ speed_near_mps ≤ speed_far_mps``. The linear
    limits bound the tool centre point (coil-floor centre); a point of the coil ``r`` from it
    moves up to ``angular_speed_radps · r`` faster while the coil turns.
    """

    speed_far_mps: float = 0.20
    """Phase 1 farther than ``near_zone_m`` from the sphere [m/s] (SAFETY 5: ≤ 250 mm/s)."""
    accel_far_mps2: float = 0.5
    """Acceleration there [m/s²]: 0.4 s and 40 mm to reach 0.2 m/s."""
    speed_near_mps: float = 0.04
    """Phase 1 within ``near_zone_m`` of the sphere and phase 2 on it [m/s] (≤ 50 mm/s)."""
    accel_near_mps2: float = 0.1
    """Acceleration there [m/s²], centripetal part included in phase 2."""
    speed_final_mps: float = 0.008
    """Phase 3 constant speed and phase 4 cruise [m/s] (SAFETY 5 final approach: ≤ 10 mm/s)."""
    accel_final_mps2: float = 0.05
    """Phase 4 acceleration [m/s²]: 0.16 s and 0.64 mm to reach 8 mm/s."""
    near_zone_m: float = 0.05
    """Width of the slow zone around the sphere [m] (SAFETY 5: 50 mm)."""
    angular_speed_radps: float = 0.5
    """Coil angular speed limit [rad/s] (≈ 29°/s: a point 0.1 m off the axis moves 50 mm/s)."""
    angular_accel_radps2: float = 0.5
    """Coil angular acceleration [rad/s²]. Half the controller's ``speedL`` acceleration, as
    the linear ``accel_far_mps2`` is (``ControllerParams`` requires that headroom): the UR
    ramps rotation at the same acceleration as translation, and a plan that used it all left
    nothing for the correction toward the plan, so through ur_rtde (one period more of
    latency) the arm fell behind the plan's braking and entered the near zone at 53-73 mm/s."""
    contact_overshoot_m: float = 0.01
    """Phase 3 continues this far past ``x_f`` [m]; reaching its end without contact is a fault."""
    retreat_m: float = 0.005
    """Phase 4 retreat along −(coil axis) before zeroing the F/T sensor [m] (paper §III-D)."""
    zeroing_hold_s: float = 0.5
    """Phase 4 rest at the retreat point so the sensor settles before it is zeroed [s] (>= 0)."""
    antipodal_threshold_rad: float = _ANTIPODAL_DEFAULT_RAD
    """Phase 2 goes over the vertex when the arc angle is within this of π [rad] (default 5°,
    ≈ 10 mm on a 120 mm sphere: there the two ways round are nearly equal and a millimetre of
    target motion would flip the side the coil passes; over the vertex is away from face and
    neck). Must be in (0, π/4]."""

    def __post_init__(self) -> None:
        for field in fields(self):
            name = field.name
            value = getattr(self, name)
            if name == "zeroing_hold_s":
                number = as_float(value, name, low=0.0)
            elif name == "antipodal_threshold_rad":
                number = as_float(value, name, low=0.0, high=math.pi / 4, low_open=True)
            else:
                number = as_positive(value, name)
            object.__setattr__(self, name, number)
        for name, cap in ZONE_SPEED_CAPS_MPS.items():
            if getattr(self, name) > cap:
                raise InvalidInput(
                    f"{name} must be at most the SAFETY.md zone cap {cap:g} m/s, "
                    f"got {getattr(self, name):g}"
                )
        if not self.speed_final_mps <= self.speed_near_mps <= self.speed_far_mps:
            raise InvalidInput(
                "speeds must not rise toward the head: need speed_final_mps ≤ speed_near_mps ≤ "
                f"speed_far_mps, got {self.speed_final_mps:g}, {self.speed_near_mps:g}, "
                f"{self.speed_far_mps:g}"
            )


# --------------------------------------------------------------------------- the approach


@dataclass(frozen=True)
class ApproachPlan(MotionPlan):
    """Phases 1-3 of SPEC §3 (base frame, metres, seconds).

    ``x_sphere_entry`` is x_si, ``x_sphere_exit`` x_sf, ``x_end`` the end of phase 3
    (``contact_overshoot_m`` past ``x_target``). Phase 3 starts at ``t_approach_start``; the
    coil passes ``x_target`` at ``t_overshoot_start``. The caller stops on contact; reaching
    ``duration`` (the coil at ``x_end``) without contact is a fault, not a success.
    ``over_vertex`` says whether phase 2 went over the vertex (nearly antipodal x_si, x_sf).
    """

    x_initial: Vec3
    x_sphere_entry: Vec3
    x_sphere_exit: Vec3
    x_target: Vec3
    x_end: Vec3
    t_approach_start: float
    t_overshoot_start: float
    over_vertex: bool


@dataclass(frozen=True)
class ZeroingPlan(MotionPlan):
    """Phase 4 of SPEC §3: retreat, rest, return to ``x_contact`` (base frame, metres, seconds).

    Zero the F/T sensor at ``t_zero_sensor``, the end of the rest at ``x_retreat``.
    """

    x_contact: Vec3
    x_retreat: Vec3
    t_zero_sensor: float


def _hold(rotation: Matrix3) -> RotationMove:
    """The orientation held at ``rotation``: a rotation move of zero angle and duration."""
    return RotationMove(rotation, rotation, np.zeros(3), TrapezoidProfile(0.0, 0.0, 1.0, 0.0, 0.0))


def _line(
    phase: int,
    name: str,
    t_start: float,
    p_start: Vec3,
    p_end: Vec3,
    *,
    speed: float,
    accel: float | None,
    rotation: RotationMove,
) -> LineSegment:
    """Straight segment over the distance between the points: a trapezoid synchronised with the
    rotation, or (``accel`` None, phase 3) constant speed with the orientation held."""
    distance = float(np.linalg.norm(p_end - p_start))
    translation: Profile
    if accel is None:
        translation = ConstantSpeedProfile(distance, speed)
    else:
        both = synchronise(trapezoid_profile(distance, speed, accel), rotation.profile)
        translation = both.translation
        rotation = replace(rotation, profile=both.rotation)
    duration = max(translation.t_f, rotation.profile.t_f)
    return LineSegment(phase, name, t_start, duration, p_start, p_end, translation, rotation)


def _arc(
    name: str,
    t_start: float,
    p_start: Vec3,
    p_end: Vec3,
    R_start: Matrix3,
    *,
    centre: Vec3,
    radius: float,
    limits: ApproachLimits,
) -> ArcSegment:
    """Phase-2 segment on the shorter great-circle arc from ``p_start`` to ``p_end``.

    The tangential limits are cut so that the whole TCP acceleration, centripetal ``v²/R``
    included, stays within ``accel_near_mps2`` (centripetal ≤ half of it) and the coil's angular
    speed ``v/R`` and acceleration within the angular limits.
    """
    u0 = (p_start - centre) / radius
    u1 = (p_end - centre) / radius
    normal = cross(u0, u1)
    sin_angle = float(np.linalg.norm(normal))
    angle = math.atan2(sin_angle, float(u0 @ u1))
    axis = normal / sin_angle if sin_angle > 1e-12 else np.zeros(3)
    if sin_angle <= 1e-12:  # coincident ends (antipodal ones never get here: over the vertex)
        angle = 0.0
    speed = min(
        limits.speed_near_mps,
        limits.angular_speed_radps * radius,
        math.sqrt(0.5 * limits.accel_near_mps2 * radius),
    )
    centripetal = speed * speed / radius
    accel = min(
        math.sqrt(limits.accel_near_mps2**2 - centripetal**2),
        limits.angular_accel_radps2 * radius,
    )
    profile = trapezoid_profile(radius * angle, speed, accel)
    R_end = rotvec_to_matrix(axis * angle) @ R_start
    return ArcSegment(
        2,
        name,
        t_start,
        profile.t_f,
        centre,
        radius,
        axis,
        angle,
        p_start,
        p_end,
        R_start,
        R_end,
        profile,
    )


def _angle(u: Vec3, v: Vec3) -> float:
    return math.atan2(float(np.linalg.norm(cross(u, v))), float(u @ v))


def plan_approach(
    T_base_tool_initial: ArrayLike,
    x_target_base: ArrayLike,
    sphere_centre_base: ArrayLike,
    sphere_radius: float,
    *,
    up_base: ArrayLike,
    limits: ApproachLimits,
) -> ApproachPlan:
    """Plan phases 1-3 of the approach to the target (SPEC §3, paper §III, SAFETY 5).

    Phase 1: straight from x_i to x_si = x_o + R (x_i − x_o)/‖x_i − x_o‖. Speed zones: a far
    trapezoid up to ``near_zone_m`` from the sphere (the coil turns during it, synchronised),
    a stop, then a near trapezoid to the sphere with the coil already pointing at x_o; if x_i
    starts within the near zone there is only the near trapezoid (turning and moving), and on
    the sphere (within ``KEEP_OUT_TOLERANCE_M``) phase 1 only turns the coil. The turn is the
    smallest rotation taking the tool +z onto x_o − x_i (keeps the coil's roll).
    Phase 2: the shorter great-circle arc x_si -> x_sf, x_sf = x_o + R (x_f − x_o)/‖x_f − x_o‖,
    the coil turning with the radius so its axis keeps pointing at x_o. If the arc angle is
    within ``antipodal_threshold_rad`` of π, two arcs over the vertex x_o + R·up, stopping
    there. Phase 3: constant ``speed_final_mps`` from x_sf along the ray to x_f and
    ``contact_overshoot_m`` beyond, orientation held (see :class:`ApproachPlan`).

    Args:
        T_base_tool_initial: initial coil pose (4, 4).
        x_target_base: target x_f (3,) [m]; on the scalp, so inside the keep-out sphere.
        sphere_centre_base: keep-out sphere centre x_o (3,) [m].
        sphere_radius: R [m] >= 1 mm.
        up_base: the head's superior axis (3,), normalised here; used over the vertex.
        limits: speeds, accelerations and distances.

    Raises:
        InvalidInput / InvalidTransform: a non-finite or malformed input.
        PlanningError: x_i inside the sphere; x_f outside it (the approach ray would not start
            on the sphere) or within ``contact_overshoot_m`` of x_o; or nearly antipodal x_si,
            x_sf with one of them nearly antipodal to the vertex too.
    """
    T0 = validate_transform(T_base_tool_initial, "T_base_tool_initial")
    x_f = as_vec3(x_target_base, "x_target_base")
    x_o = as_vec3(sphere_centre_base, "sphere_centre_base")
    radius = as_float(sphere_radius, "sphere_radius", low=1e-3)
    up = as_unit(up_base, "up_base")
    if not isinstance(limits, ApproachLimits):
        raise InvalidInput(f"limits must be an ApproachLimits, got {type(limits).__name__}")
    x_i, R_i = T0[:3, 3], T0[:3, :3]
    rho_i = float(np.linalg.norm(x_i - x_o))
    if rho_i < radius - KEEP_OUT_TOLERANCE_M:
        raise PlanningError(
            f"the initial coil position is inside the keep-out sphere ({rho_i * 1e3:.1f} mm "
            f"from its centre, radius {radius * 1e3:.1f} mm): planning from inside the keep-out "
            "region is unsafe; move the coil out of it first"
        )
    rho_f = float(np.linalg.norm(x_f - x_o))
    if rho_f > radius + KEEP_OUT_TOLERANCE_M:
        raise PlanningError(
            f"the target is outside the keep-out sphere ({rho_f * 1e3:.1f} mm from its centre, "
            f"radius {radius * 1e3:.1f} mm): the approach ray would not start on the sphere; "
            "check the target and the sphere"
        )
    if rho_f <= limits.contact_overshoot_m:
        raise PlanningError(
            f"the target is {rho_f * 1e3:.1f} mm from the sphere centre, not farther than the "
            f"contact overshoot {limits.contact_overshoot_m * 1e3:.1f} mm: not a scalp target"
        )
    u_i = (x_i - x_o) / rho_i
    u_f = (x_f - x_o) / rho_f
    # A coil already on the sphere enters it where it is (projecting it would move the plan's
    # start off the initial pose by rounding).
    x_si = x_i.copy() if abs(rho_i - radius) <= 1e-12 else x_o + radius * u_i
    x_sf = x_o + radius * u_f

    # The smallest turn of the tool +z onto x_o − x_i (keeps the coil's roll).
    R_point = rotation_aligning(R_i[:, 2], -u_i) @ R_i
    turn = plan_rotation(R_i, R_point, limits.angular_speed_radps, limits.angular_accel_radps2)
    near = {"speed": limits.speed_near_mps, "accel": limits.accel_near_mps2}
    segments: list[Segment] = []
    if rho_i - radius > limits.near_zone_m:
        x_zone = x_o + (radius + limits.near_zone_m) * u_i
        far = {"speed": limits.speed_far_mps, "accel": limits.accel_far_mps2}
        segments.append(_line(1, "1-far", 0.0, x_i, x_zone, **far, rotation=turn))
        t_zone = segments[-1].t_end
        segments.append(_line(1, "1-near", t_zone, x_zone, x_si, **near, rotation=_hold(R_point)))
    else:
        segments.append(_line(1, "1-near", 0.0, x_i, x_si, **near, rotation=turn))

    over_vertex = math.pi - _angle(u_i, u_f) < limits.antipodal_threshold_rad
    if over_vertex:
        limit = math.pi - limits.antipodal_threshold_rad
        if _angle(u_i, up) > limit or _angle(up, u_f) > limit:
            raise PlanningError(
                "the sphere entry and exit points are nearly antipodal and one of them is nearly "
                "antipodal to the vertex: no path over the vertex is defined; start the coil "
                "from another side"
            )
        stops = [x_si, x_o + radius * up, x_sf]
        names = ["2-to-vertex", "2-from-vertex"]
    else:
        stops, names = [x_si, x_sf], ["2-arc"]
    rotation = R_point
    for name, start, end in zip(names, stops[:-1], stops[1:], strict=True):
        t_arc = segments[-1].t_end
        arc = _arc(name, t_arc, start, end, rotation, centre=x_o, radius=radius, limits=limits)
        segments.append(arc)
        rotation = arc.R_end

    x_end = x_o + (rho_f - limits.contact_overshoot_m) * u_f
    t_approach_start = segments[-1].t_end
    hold, speed = _hold(rotation), limits.speed_final_mps
    segments.append(
        _line(
            3, "3-approach", t_approach_start, x_sf, x_end, speed=speed, accel=None, rotation=hold
        )
    )
    return ApproachPlan(
        segments=tuple(segments),
        duration=segments[-1].t_end,
        x_initial=x_i,
        x_sphere_entry=x_si,
        x_sphere_exit=x_sf,
        x_target=x_f,
        x_end=x_end,
        t_approach_start=t_approach_start,
        t_overshoot_start=t_approach_start
        + float(np.linalg.norm(x_f - x_sf)) / limits.speed_final_mps,
        over_vertex=over_vertex,
    )


def plan_zeroing(T_base_tool_contact: ArrayLike, limits: ApproachLimits) -> ZeroingPlan:
    """Plan phase 4 (SPEC §3, paper §III-D): retreat, rest, return to the contact pose.

    Retreats ``retreat_m`` along −(coil axis), the tool −z, away from the head, on a trapezoid
    (``speed_final_mps``, ``accel_final_mps2``); rests ``zeroing_hold_s`` for the sensor to
    settle; returns to exactly the contact position. The orientation is held throughout.

    Args:
        T_base_tool_contact: the coil pose at contact (4, 4).
        limits: speeds, accelerations and distances.

    Raises:
        InvalidTransform: the pose is not a valid transform. InvalidInput: bad ``limits``.
    """
    T = validate_transform(T_base_tool_contact, "T_base_tool_contact")
    if not isinstance(limits, ApproachLimits):
        raise InvalidInput(f"limits must be an ApproachLimits, got {type(limits).__name__}")
    x_c, R_c = T[:3, 3], T[:3, :3]
    x_r = x_c - limits.retreat_m * R_c[:, 2] / np.linalg.norm(R_c[:, 2])
    hold = _hold(R_c)
    move = {"speed": limits.speed_final_mps, "accel": limits.accel_final_mps2}
    out = _line(4, "4-retreat", 0.0, x_c, x_r, **move, rotation=hold)
    rest = replace(
        out,
        name="4-rest",
        t_start=out.t_end,
        duration=limits.zeroing_hold_s,
        p_start=x_r,
        translation=_hold(R_c).profile,
    )
    back = _line(4, "4-return", rest.t_end, x_r, x_c, **move, rotation=hold)
    return ZeroingPlan(
        segments=(out, rest, back),
        duration=back.t_end,
        x_contact=x_c,
        x_retreat=x_r,
        t_zero_sensor=rest.t_end,
    )


# --------------------------------------------------------------------------- validation


@dataclass(frozen=True)
class PlanViolation:
    """All samples of one phase that break one rule of :func:`validate_plan`.

    ``kind`` is one of ``"keep_out"`` (depth inside the sphere [m]), ``"speed"`` [m/s],
    ``"acceleration"`` [m/s²], ``"angular_speed"`` [rad/s], ``"angular_acceleration"``
    [rad/s²], ``"position_jump"`` [m] or ``"orientation_jump"`` [rad]; ``worst`` is the largest
    offending value and ``limit`` the limit at that sample; ``t_first`` the first time [s].
    """

    kind: str
    phase: int
    count: int
    t_first: float
    worst: float
    limit: float

    @property
    def message(self) -> str:
        """One line for the operator and the event log."""
        return (
            f"phase {self.phase}: {self.kind} {self.worst:.6g} exceeds {self.limit:.6g} at "
            f"{self.count} sample(s) from t = {self.t_first:.3f} s"
        )


@dataclass(frozen=True)
class PlanValidation:
    """What :func:`validate_plan` found; ``ok`` when nothing is violated."""

    violations: tuple[PlanViolation, ...]
    sample_count: int

    @property
    def ok(self) -> bool:
        """True when the plan breaks no rule."""
        return not self.violations

    @property
    def kinds(self) -> frozenset[str]:
        """The kinds of rule broken."""
        return frozenset(v.kind for v in self.violations)


def _collect(
    kind: str, values: FloatArray, limit: FloatArray, *, t: FloatArray, phase: IntArray
) -> list[PlanViolation]:
    """One violation per phase where ``values > limit`` (arrays of one length)."""
    bad = values > limit
    found = []
    for p in np.unique(phase[bad]):
        idx = np.flatnonzero(bad & (phase == p))
        worst = idx[int(np.argmax(values[idx]))]
        first, value, bound = float(t[idx[0]]), float(values[worst]), float(limit[worst])
        found.append(PlanViolation(kind, int(p), idx.size, first, value, bound))
    return found


def validate_plan(
    plan: MotionPlan,
    sphere_centre_base: ArrayLike,
    sphere_radius: float,
    limits: ApproachLimits,
    dt: float = 0.01,
) -> PlanValidation:
    """Check a plan against the keep-out sphere and the speed zones (SPEC §3, SAFETY 5).

    Samples the plan every ``dt`` [s] and at every segment boundary, and checks:

    * keep-out: no phase-1/2 sample more than ``KEEP_OUT_TOLERANCE_M`` inside the sphere;
    * zones: phase-1/2 samples closer than ``near_zone_m`` to the sphere (minus
      ``ZONE_TOLERANCE_M``) obey the near speed and acceleration, the rest the far ones;
      phase 3/4 samples obey the final ones (phase 3 is evaluated between its speed steps);
    * angular speed and acceleration everywhere;
    * continuity: between consecutive samples the TCP moves at most the larger zone speed ×
      the time step and the coil turns at most ``angular_speed_radps`` × the time step (plus
      ``JOINT_TOLERANCE``), and at every segment joint the pose jumps less than
      ``JOINT_TOLERANCE``.

    Limits get a relative tolerance ``LIMIT_RTOL``. The sphere is given as plain arrays
    (x_o (3,) [m], R [m] > 0), as to :func:`plan_approach`.

    Raises:
        InvalidInput: malformed sphere, limits, plan or ``dt``.
    """
    if not isinstance(plan, MotionPlan):
        raise InvalidInput(f"plan must be a MotionPlan, got {type(plan).__name__}")
    if not isinstance(limits, ApproachLimits):
        raise InvalidInput(f"limits must be an ApproachLimits, got {type(limits).__name__}")
    centre = as_vec3(sphere_centre_base, "sphere_centre_base")
    radius = as_positive(sphere_radius, "sphere_radius")
    samples = plan.sample(dt)
    t, phase = samples.t, samples.phase
    depth = radius - np.linalg.norm(samples.position - centre, axis=1)
    approach = phase <= 2
    near = -depth < limits.near_zone_m - ZONE_TOLERANCE_M
    lim = limits
    speed_limit = np.where(
        approach, np.where(near, lim.speed_near_mps, lim.speed_far_mps), lim.speed_final_mps
    )
    accel_limit = np.where(
        approach, np.where(near, lim.accel_near_mps2, lim.accel_far_mps2), lim.accel_final_mps2
    )
    ones = np.ones_like(t)
    slack = 1.0 + LIMIT_RTOL
    violations = _collect(
        "keep_out",
        np.where(approach, depth, -np.inf),
        KEEP_OUT_TOLERANCE_M * ones,
        t=t,
        phase=phase,
    )
    for kind, values, limit in (
        ("speed", samples.speed, speed_limit),
        ("acceleration", samples.acceleration, accel_limit),
        ("angular_speed", samples.angular_velocity, lim.angular_speed_radps * ones),
        ("angular_acceleration", samples.angular_acceleration, lim.angular_accel_radps2 * ones),
    ):
        norms = values if values.ndim == 1 else np.linalg.norm(values, axis=1)
        violations += _collect(kind, norms, limit * slack, t=t, phase=phase)

    step_t = np.diff(t)
    step_x = np.linalg.norm(np.diff(samples.position, axis=0), axis=1)
    rotations = samples.T_base_tool[:, :3, :3]
    step_r = np.array([rotation_angle_between(a, b) for a, b in itertools.pairwise(rotations)])
    allowed_x = np.maximum(speed_limit[:-1], speed_limit[1:]) * step_t * slack + JOINT_TOLERANCE
    allowed_r = lim.angular_speed_radps * step_t * slack + JOINT_TOLERANCE
    violations += _collect("position_jump", step_x, allowed_x, t=t[1:], phase=phase[1:])
    violations += _collect("orientation_jump", step_r, allowed_r, t=t[1:], phase=phase[1:])
    for before, after in itertools.pairwise(plan.segments):
        end = before.evaluate(before.t_end).T_base_tool
        start = after.evaluate(after.t_start).T_base_tool
        jumps = (
            ("position_jump", float(np.linalg.norm(end[:3, 3] - start[:3, 3]))),
            ("orientation_jump", rotation_angle_between(end[:3, :3], start[:3, :3])),
        )
        violations += [
            PlanViolation(kind, after.phase, 1, after.t_start, jump, JOINT_TOLERANCE)
            for kind, jump in jumps
            if jump > JOINT_TOLERANCE
        ]
    return PlanValidation(tuple(violations), int(t.size))
