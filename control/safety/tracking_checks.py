"""Tracking and head-motion checks (SAFETY.md req 3, 4; SPEC §5).

Freshness is judged by the tracker's frame number, not by the host's receive times (SAFETY.md
"Facts": "Time frames by the tracker's frame number, not the host clock"): a frame counts as
new only when its number is larger than the last one; the monotonic host clock only measures
how long the number has not advanced. Head speed uses the tracker's own timestamps.

Hot path: inputs are not re-validated; NaN poses, times or errors trip (never raise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.arrays import FloatArray, Vec3
from control.safety.limits import SafetyLimits
from control.safety.violations import (
    FLAG,
    MILLIMETRE,
    MILLISECOND,
    MM_PER_S,
    SECOND,
    CheckStep,
    Reaction,
    Violation,
    ViolationKind,
    elapsed,
    make_violation,
    quantity_text,
)


def check_marker(
    label: str,
    pose: FloatArray,
    fit_error_m: float,
    *,
    missing: bool,
    out_of_volume: bool,
    limits: SafetyLimits,
) -> tuple[Violation, ...]:
    """One tracked marker's validity in this frame -> HOLD (SAFETY.md req 3).

    A marker reported MISSING or with NaN/inf in its pose is TRACKING_LOST (and nothing else
    is judged); otherwise OUT_OF_VOLUME when the tracker flags it, and FIT_ERROR when the RMS
    fit error is above ``fit_error_max_m`` (0.5 mm passes, 0.5001 mm trips; NaN trips).

    Args:
        label: the marker's name for the message, e.g. "head marker".
        pose: its pose as the tracker gives it (a (4, 4) matrix or 7 numbers); only its
            finiteness is judged here.
        fit_error_m: the tracker's RMS fit error [m] (NDI "quality").
        missing: the tracker's MISSING status.
        out_of_volume: the tracker's out-of-volume status.
        limits: the active limits.
    """
    total = pose.sum() if isinstance(pose, np.ndarray) else np.sum(pose)  # one reduction
    if missing or not math.isfinite(float(total)):
        why = "reported missing by the tracker" if missing else "pose is not finite"
        return (
            make_violation(
                ViolationKind.TRACKING_LOST,
                Reaction.HOLD,
                1.0,
                0.0,
                FLAG,
                template=f"{label} lost: {why}",
            ),
        )
    violations: tuple[Violation, ...] = ()
    if out_of_volume:
        violations += (
            make_violation(
                ViolationKind.OUT_OF_VOLUME,
                Reaction.HOLD,
                1.0,
                0.0,
                FLAG,
                template=f"{label} is outside the tracker's measurement volume",
            ),
        )
    if not fit_error_m <= limits.fit_error_max_m:
        violations += (
            make_violation(
                ViolationKind.FIT_ERROR,
                Reaction.HOLD,
                fit_error_m,
                limits.fit_error_max_m,
                MILLIMETRE,
                template=f"{label} fit error {{m}} above the {{t}} limit",
            ),
        )
    return violations


@dataclass(frozen=True)
class TrackingState:
    """State of :func:`update_tracking` (start with ``TrackingState()``: stale, never good).

    A tracker reconnect restarts its frame numbers: start a fresh state then.

    Attributes:
        last_frame: the largest frame number seen (-1: none yet).
        new_frame_at_s: monotonic time [s] when the frame number last advanced.
        good_at_s: monotonic time [s] of the last cycle with fresh, valid tracking.
    """

    last_frame: int = -1
    new_frame_at_s: float = -math.inf
    good_at_s: float = -math.inf


def update_tracking(
    state: TrackingState,
    now_s: float,
    frame_number: int,
    *,
    markers_valid: bool,
    in_contact: bool,
    limits: SafetyLimits,
) -> CheckStep[TrackingState]:
    """Tracking freshness and its restoration while in contact (SAFETY.md req 3).

    TRACKING_STALE (HOLD) when the frame number has not advanced for more than
    ``frame_stale_s`` of monotonic time (100 ms passes, 100.001 ms trips). Tracking is good in
    a cycle when it is not stale and ``markers_valid``; TRACKING_NOT_RESTORED (RETRACT) when
    the coil is in contact and the last good cycle is more than ``tracking_restore_s`` ago.

    Args:
        state: the previous state.
        now_s: monotonic time [s] of this cycle.
        frame_number: the tracker's frame number of the latest frame received.
        markers_valid: True when :func:`check_marker` found nothing for every marker used.
        in_contact: the coil is on the head (force control).
        limits: the active limits.
    """
    last_frame, new_frame_at = state.last_frame, state.new_frame_at_s
    if frame_number > last_frame:
        last_frame, new_frame_at = frame_number, now_s
    age = now_s - new_frame_at
    stale = not age <= limits.frame_stale_s
    good_at = now_s if markers_valid and not stale else state.good_at_s
    violations: tuple[Violation, ...] = ()
    if stale:
        template = (
            "no tracker frame received yet (limit: a new frame every {t})"
            if last_frame < 0
            else f"tracker frame number {last_frame} has not advanced for {{m}}, "
            "above the {t} limit"
        )
        violations += (
            make_violation(
                ViolationKind.TRACKING_STALE,
                Reaction.HOLD,
                age,
                limits.frame_stale_s,
                MILLISECOND,
                template=template,
            ),
        )
    lost_for = now_s - good_at
    if in_contact and not lost_for <= limits.tracking_restore_s:
        violations += (
            make_violation(
                ViolationKind.TRACKING_NOT_RESTORED,
                Reaction.RETRACT,
                lost_for,
                limits.tracking_restore_s,
                SECOND,
                template="in contact, tracking not restored for {m}, above the {t} limit",
            ),
        )
    return CheckStep(TrackingState(last_frame, new_frame_at, good_at), violations)


def check_head_motion(
    position_prev: Vec3,
    time_prev_s: float,
    position_now: Vec3,
    time_now_s: float,
    limits: SafetyLimits,
) -> tuple[Violation, ...]:
    """Head speed or jump between two tracker samples above its limit -> STOP_REPLAN (req 4).

    ``speed = ‖p_now − p_prev‖ / (t_now − t_prev)``; ``jump = ‖p_now − p_prev‖``. Timestamps
    that do not increase give no speed and trip HEAD_SPEED (a tracker or caller fault).

    Choice (SPEC is silent): the point should be a head-fixed point whose motion matters, best
    the target ``x_f``, which moves with head rotations too; the jump compares consecutive
    frames. The speed's noise is about ``√2 σ / Δt`` (0.045 mm static RMSE at Δt = 1/60 s gives
    ≈ 3.8 mm/s RMS against the 20 mm/s limit); a baseline of a few frames lowers it.

    Args:
        position_prev, position_now: the point [m], shape (3,), in one frame (base or camera).
        time_prev_s, time_now_s: the tracker's timestamps [s] of the two samples.
        limits: the active limits.
    """
    distance = math.dist(position_now, position_prev)
    interval = time_now_s - time_prev_s
    speed = distance / interval if interval > 0.0 else math.nan
    violations: tuple[Violation, ...] = ()
    if not speed <= limits.head_speed_max_mps:
        if interval > 0.0:
            template = f"head speed {{m}} over {quantity_text(interval, MILLISECOND)}, "
        else:
            template = (
                f"head speed unknown: tracker timestamps do not increase (Δt = {interval:g} s), "
            )
        violations += (
            make_violation(
                ViolationKind.HEAD_SPEED,
                Reaction.STOP_REPLAN,
                speed,
                limits.head_speed_max_mps,
                MM_PER_S,
                template=template + "above the {t} limit",
            ),
        )
    if not distance <= limits.head_jump_max_m:
        violations += (
            make_violation(
                ViolationKind.HEAD_JUMP,
                Reaction.STOP_REPLAN,
                distance,
                limits.head_jump_max_m,
                MILLIMETRE,
                template="head moved {m} between frames, above the {t} limit",
            ),
        )
    return violations


@dataclass(frozen=True)
class ContactErrorTimer:
    """State of :func:`update_contact_error`: continuous time [s] with e above its limit."""

    above_s: float = 0.0


_NO_CONTACT_ERROR: CheckStep[ContactErrorTimer] = CheckStep(ContactErrorTimer(), ())
"""The result of every cycle with e within its limit (immutable, so one is shared)."""


def update_contact_error(
    timer: ContactErrorTimer,
    error_m: float,
    in_contact: bool,
    dt_s: float,
    limits: SafetyLimits,
) -> CheckStep[ContactErrorTimer]:
    """In contact, target error e above ``contact_error_max_m`` for too long -> RETRACT (req 4).

    The time is continuous: it resets when e drops to the limit or below, and out of contact.
    e = 10.0 mm never counts; a NaN e counts as above. Trips when the time exceeds
    ``contact_error_s`` (2 s passes).

    Args:
        timer: the previous state.
        error_m: ``e = ‖x_f − x_t‖`` [m] (SPEC §6, paper eq 9).
        in_contact: the coil is on the head.
        dt_s: this cycle's duration [s].
        limits: the active limits.
    """
    if not in_contact or error_m <= limits.contact_error_max_m:
        return _NO_CONTACT_ERROR
    above = timer.above_s + elapsed(dt_s)
    violations: tuple[Violation, ...] = ()
    if not above <= limits.contact_error_s:
        level = quantity_text(limits.contact_error_max_m, MILLIMETRE)
        error = f"{error_m * 1e3:.1f} mm" if math.isfinite(error_m) else f"{error_m}"
        violations = (
            make_violation(
                ViolationKind.CONTACT_ERROR,
                Reaction.RETRACT,
                above,
                limits.contact_error_s,
                SECOND,
                template=f"in contact, target error above {level} for {{m}} (now {error}), "
                "above the {t} limit",
            ),
        )
    return CheckStep(ContactErrorTimer(above), violations)
