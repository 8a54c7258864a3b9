"""The safety supervisor: every check of control.safety that applies to one control cycle.

The controller step (:mod:`control.controller`) calls :func:`supervise` once per cycle, before
any command goes out, and obeys the verdict's reaction. This module only gathers the inputs
and keeps the checks' small states together; the thresholds and messages are
``control.safety``'s. Which checks run:

* always: contact-force abort, loop overrun (except right after a blocking command, which the
  controller sends only on phase changes), speed zone for the motion phase, tracking
  freshness by frame number and the headband marker's validity;
* before contact (FREE motion): the keep-out sphere, which follows the tracked head;
* whenever a new headband frame arrives: the jump since the previous frame, and the head speed
  over at least ``HEAD_SPEED_WINDOW_S``, both measured on the target point (it also moves
  when the head only rotates; safety.check_head_motion's docstring);
* in contact: the force budgets (contact force above 25 N, command above 20 N, per target)
  and the contact-error timer.

* on every new coil-marker frame while the TCP moves at most ``CONSISTENCY_MAX_SPEED_MPS``,
  with a hand-eye result in the setup: the calibration consistency (SAFETY.md req 6);
* with an installation workspace in the controller's parameters: the TCP inside it.

Not here: the server's heartbeat (control.worker checks it), the operator's heartbeat and the
control lock (the server's, docs/safety.md), and the arm's links against the sphere.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.arrays import Transform, Vec3
from control.safety import (
    ContactErrorTimer,
    ForceBudget,
    LowPass,
    MotionPhase,
    SafetyLimits,
    SafetyVerdict,
    TrackingState,
    Violation,
    ViolationKind,
    Workspace,
    check_calibration_consistency,
    check_force_abort,
    check_head_motion,
    check_keep_out,
    check_loop_overrun,
    check_marker,
    check_speed_zone,
    check_workspace,
    combine,
    low_pass,
    sphere_surface_distance,
    update_contact_error,
    update_force_budget,
    update_tracking,
)
from control.tracker.protocol import ToolStatus, TrackerFrame

SPEED_FILTER = LowPass(time_constant_s=0.02)
"""Low-pass of the measured TCP speed before the speed-zone check. The UR's actual TCP speed
is instantaneous (from joint velocities) and rings with the servos when the coil touches the
head. 20 ms smooths that ringing and delays the detection of a real overspeed by about as
much, far below the UR's 66-98 ms stopping time (SAFETY.md "Facts")."""

FORCE_FILTER = LowPass(time_constant_s=0.005)
"""Low-pass of the measured contact force before the abort check (SAFETY.md req 1: "filtered,
payload-compensated contact force"). 5 ms removes single-sample sensor noise and keeps the
abort within a few milliseconds (safety.LowPass's docstring: every millisecond of lag delays
it)."""

CONSISTENCY_MAX_SPEED_MPS = 0.01
"""The calibration-consistency check (SAFETY.md req 6) compares the coil marker a tracker
frame measured with the one predicted from this cycle's TCP pose. The frame is ~15-30 ms old
(exposure to arrival), so the check only runs while the filtered TCP speed is at most this:
10 mm/s × 30 ms = 0.3 mm, well inside the 2 mm limit. That covers the final approach (≤ 10
mm/s), zeroing, contact and standing still, where a wrong calibration would put the coil on
the wrong place of a head; faster free motion away from the head is not checked."""

HEAD_SPEED_WINDOW_S = 0.1
"""Shortest interval [s] over which the head speed is estimated. Frame to frame (1/60 s) the
tracker's noise alone reads as head speed: 0.12 mm / 0.1° RMS on a marker ~0.1 m from the
target gives ≈ 0.3 mm RMS between two samples, ≈ 18 mm/s at 60 Hz, against the 20 mm/s limit
(the twin tripped it at rest). Over 0.1 s the same noise is ≈ 3 mm/s, and a real burst
(32-86 mm/s, SAFETY.md) is still seen within 0.1 s plus the tracker's latency. The jump check
stays frame to frame."""


@dataclass(frozen=True)
class SupervisorState:
    """The checks' memory between cycles.

    Attributes:
        budget: force budgets of the current target.
        tracking: frame-number freshness.
        contact_error: time with e above its limit in contact.
        head_history: (tracker time [s], target point (3,) [m]) of recent headband frames,
            newest last, reaching back at least ``HEAD_SPEED_WINDOW_S`` when available.
        head_frame: the newest one's frame number (-1: none yet).
        tcp_speed_mps: the low-passed TCP speed [m/s] (``SPEED_FILTER``).
        contact_force_n: the low-passed contact force [N] (``FORCE_FILTER``).
        coil_frame: frame number of the last calibration-consistency evaluation (-1: none).
        calibration: what that evaluation found (held until the next one).
    """

    budget: ForceBudget
    tracking: TrackingState = field(default_factory=TrackingState)
    contact_error: ContactErrorTimer = field(default_factory=ContactErrorTimer)
    head_history: tuple[tuple[float, Vec3], ...] = ()
    head_frame: int = -1
    tcp_speed_mps: float = 0.0
    contact_force_n: float = 0.0
    coil_frame: int = -1
    calibration: tuple[Violation, ...] = ()


@dataclass(frozen=True)
class CycleFacts:
    """What one cycle measured and intends, for the checks (SI units, base frame).

    Attributes:
        t_s: the cycle's time [s] (monotonic, or the twin's clock).
        cycle_s: time since the previous cycle [s].
        after_blocking: the previous cycle sent a blocking command (forceModeStop, stopL,
            zeroFtSensor, the compliance settings), so a long cycle is expected and is not an
            overrun; these are only sent on phase changes and faults, never every cycle.
        period_s: the nominal control period [s].
        motion: which speed and keep-out rules apply.
        tcp: TCP position (3,).
        tcp_speed_mps: measured TCP linear speed.
        contact_force_n: measured contact force magnitude ‖f‖ (payload-compensated).
        commanded_force_n: commanded force magnitude this cycle (0 when not in force mode).
        error_m: target error e (NaN when not in contact).
        sphere_centre: keep-out centre (3,), from the latest head pose.
        sphere_radius: keep-out radius [m].
        target_point: target point x_f (3,) from this cycle's headband frame, or None.
        coil_marker_predicted: (4, 4) ``T_cam_marker`` of the coil marker predicted from the
            calibration and this cycle's TCP pose, or None (no hand-eye result in the setup).
        coil_tool: the coil marker's tracker tool name.
        workspace: the installation's workspace, or None (not checked).
    """

    t_s: float
    cycle_s: float
    after_blocking: bool
    period_s: float
    motion: MotionPhase
    tcp: Vec3
    tcp_speed_mps: float
    contact_force_n: float
    commanded_force_n: float
    error_m: float
    sphere_centre: Vec3
    sphere_radius: float
    target_point: Vec3 | None
    coil_marker_predicted: Transform | None = None
    coil_tool: str = "coil"
    workspace: Workspace | None = None


def supervise(
    state: SupervisorState,
    facts: CycleFacts,
    frame: TrackerFrame | None,
    head_tool: str,
    limits: SafetyLimits,
) -> tuple[SupervisorState, SafetyVerdict]:
    """Run the cycle's checks (module docstring); return the new state and the verdict."""
    in_contact = facts.motion is MotionPhase.CONTACT
    speed = low_pass(SPEED_FILTER, state.tcp_speed_mps, facts.tcp_speed_mps, facts.cycle_s)
    force = low_pass(FORCE_FILTER, state.contact_force_n, facts.contact_force_n, facts.cycle_s)
    groups = [
        check_force_abort(force, limits),
        () if facts.after_blocking else check_loop_overrun(facts.cycle_s, facts.period_s, limits),
        check_speed_zone(
            speed,
            sphere_surface_distance(facts.tcp, facts.sphere_centre, facts.sphere_radius),
            facts.motion,
            limits,
        ),
        check_keep_out(facts.motion, facts.tcp, facts.sphere_centre, facts.sphere_radius, limits),
        () if facts.workspace is None else check_workspace(facts.workspace, facts.tcp),
    ]

    markers_valid = False
    frame_number = -1
    if frame is not None:
        frame_number = frame.frame_number
        head = frame.tool(head_tool)
        marker = check_marker(
            "headband marker",
            head.T_cam_tool,
            head.fit_error_m,
            missing=head.status is ToolStatus.MISSING,
            out_of_volume=head.status is ToolStatus.OUT_OF_VOLUME,
            limits=limits,
        )
        groups.append(marker)
        markers_valid = not marker
    tracking = update_tracking(
        state.tracking,
        facts.t_s,
        frame_number,
        markers_valid=markers_valid,
        in_contact=in_contact,
        limits=limits,
    )
    groups.append(tracking.violations)

    history, head_frame = state.head_history, state.head_frame
    if frame is not None and facts.target_point is not None and frame.frame_number > head_frame:
        now = frame.t_tracker_s
        point = np.array(facts.target_point)
        groups.append(_head_motion(history, now, point, limits))
        history = _trim((*history, (now, point)), now)
        head_frame = frame.frame_number

    coil_frame, calibration = state.coil_frame, state.calibration
    predicted = facts.coil_marker_predicted
    if (
        predicted is not None
        and frame is not None
        and frame.frame_number > coil_frame
        and speed <= CONSISTENCY_MAX_SPEED_MPS
    ):
        coil = frame.tools.get(facts.coil_tool)
        if coil is not None and coil.status is ToolStatus.OK and coil.visible:
            calibration = check_calibration_consistency(predicted, coil.T_cam_tool, limits)
            coil_frame = frame.frame_number
    groups.append(calibration)

    budget, contact_error = state.budget, state.contact_error
    if in_contact:
        budget_step = update_force_budget(
            budget, force, facts.commanded_force_n, facts.cycle_s, limits
        )
        error_step = update_contact_error(contact_error, facts.error_m, True, facts.cycle_s, limits)
        budget, contact_error = budget_step.state, error_step.state
        groups += [budget_step.violations, error_step.violations]

    new_state = SupervisorState(
        budget,
        tracking.state,
        contact_error,
        history,
        head_frame,
        speed,
        force,
        coil_frame,
        calibration,
    )
    return new_state, combine(*groups)


def _head_motion(
    history: tuple[tuple[float, Vec3], ...], now: float, point: Vec3, limits: SafetyLimits
) -> tuple[Violation, ...]:
    """The jump since the previous frame and the speed since the newest sample at least
    ``HEAD_SPEED_WINDOW_S`` old (none yet: no speed check)."""
    if not history:
        return ()
    t_prev, p_prev = history[-1]
    found: list[Violation] = [
        v
        for v in check_head_motion(p_prev, t_prev, point, now, limits)
        if v.kind is ViolationKind.HEAD_JUMP or not now > t_prev
    ]
    base = next((s for s in reversed(history) if now - s[0] >= HEAD_SPEED_WINDOW_S), None)
    if base is not None:
        found += [
            v
            for v in check_head_motion(base[1], base[0], point, now, limits)
            if v.kind is ViolationKind.HEAD_SPEED
        ]
    return tuple(found)


def _trim(history: tuple[tuple[float, Vec3], ...], now: float) -> tuple[tuple[float, Vec3], ...]:
    """Drop samples older than the newest one that is at least the speed window old."""
    for index in range(len(history) - 1, -1, -1):
        if now - history[index][0] >= HEAD_SPEED_WINDOW_S:
            return history[index:]
    return history
