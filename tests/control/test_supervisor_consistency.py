"""The runtime calibration-consistency check in the supervisor (SAFETY.md req 6): a coil
marker measured more than 2 mm or 1° from where the calibration and the robot put it holds
the coil; it is only judged on fresh frames, at low TCP speed, and never from a marker the
tracker did not see."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control import supervisor as sup
from control.frames import axis_angle_to_matrix, make_transform
from control.safety import HARD_CAPS, ForceBudget, MotionPhase, Reaction, ViolationKind
from control.tracker.protocol import MISSING_TOOL, ToolPose, ToolStatus, TrackerFrame

PREDICTED = make_transform(axis_angle_to_matrix(np.array([0.2, 1.0, 0.1]), 0.7), [0.1, -0.2, 2.3])
HEAD = ToolPose(make_transform(np.eye(3), [0.0, 0.0, 2.4]), 1e-4, ToolStatus.OK)


def _facts(speed_mps: float = 0.0, predicted=PREDICTED) -> sup.CycleFacts:
    return sup.CycleFacts(
        t_s=1.0,
        cycle_s=0.002,
        after_blocking=False,
        period_s=0.002,
        motion=MotionPhase.CONTACT,
        tcp=np.array([0.4, 0.0, 0.3]),
        tcp_speed_mps=speed_mps,
        contact_force_n=8.0,
        commanded_force_n=8.0,
        error_m=0.002,
        sphere_centre=np.array([0.4, 0.0, 0.1]),
        sphere_radius=0.1,
        target_point=np.array([0.4, 0.0, 0.3]),
        coil_marker_predicted=predicted,
    )


def _frame(number: int, coil: ToolPose) -> TrackerFrame:
    return TrackerFrame(number, number / 60.0, number, {"head": HEAD, "coil": coil})


def _measured(offset_m: float = 0.0, angle_rad: float = 0.0) -> ToolPose:
    T = PREDICTED.copy()
    T[:3, 3] += np.array([offset_m, 0.0, 0.0])
    T[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), angle_rad) @ T[:3, :3]
    return ToolPose(T, 1e-4, ToolStatus.OK)


def _state(speed_mps: float = 0.0) -> sup.SupervisorState:
    return sup.SupervisorState(ForceBudget(1), tcp_speed_mps=speed_mps)


def _calibration(verdict) -> list:
    return [v for v in verdict.violations if v.kind is ViolationKind.CALIBRATION_INCONSISTENT]


@settings(max_examples=40, deadline=None)
@given(offset=st.floats(0.0, 0.006), angle=st.floats(0.0, math.radians(3.0)))
def test_the_coil_marker_is_judged_against_2_mm_and_1_degree(offset, angle):
    _, verdict = sup.supervise(
        _state(), _facts(), _frame(5, _measured(offset, angle)), "head", HARD_CAPS
    )
    found = _calibration(verdict)
    expected = int(offset > 0.002 + 1e-9) + int(angle > math.radians(1.0) + 1e-9)
    if abs(offset - 0.002) > 1e-7 and abs(angle - math.radians(1.0)) > 1e-7:
        assert len(found) == expected
    assert all(v.reaction is Reaction.HOLD for v in found)


def test_an_inconsistency_holds_until_a_fresh_frame_agrees_again():
    state, verdict = sup.supervise(
        _state(), _facts(), _frame(5, _measured(0.004)), "head", HARD_CAPS
    )
    assert _calibration(verdict)
    # The same frame again: not re-judged, the finding stays.
    state, verdict = sup.supervise(state, _facts(), _frame(5, _measured(0.0)), "head", HARD_CAPS)
    assert _calibration(verdict) and verdict.reaction >= Reaction.HOLD
    state, verdict = sup.supervise(state, _facts(), _frame(6, _measured(0.0)), "head", HARD_CAPS)
    assert not _calibration(verdict)


def test_it_is_not_judged_while_the_tcp_moves_fast():
    fast = sup.CONSISTENCY_MAX_SPEED_MPS * 5
    _, verdict = sup.supervise(
        _state(fast), _facts(fast), _frame(5, _measured(0.004)), "head", HARD_CAPS
    )
    assert not _calibration(verdict)


@pytest.mark.parametrize(
    "coil",
    [MISSING_TOOL, ToolPose(_measured(0.004).T_cam_tool, 1e-4, ToolStatus.OUT_OF_VOLUME)],
)
def test_an_unseen_or_unreliable_coil_marker_is_not_judged(coil):
    _, verdict = sup.supervise(_state(), _facts(), _frame(5, coil), "head", HARD_CAPS)
    assert not _calibration(verdict)


def test_without_a_hand_eye_result_nothing_is_checked():
    _, verdict = sup.supervise(
        _state(), _facts(predicted=None), _frame(5, _measured(0.01)), "head", HARD_CAPS
    )
    assert not _calibration(verdict)


def test_an_installation_workspace_is_checked_every_cycle():
    from dataclasses import replace

    from control.safety import Workspace

    inside = Workspace(np.array([0.0, -0.5, 0.0]), np.array([0.8, 0.5, 0.8]), 0.85)
    outside = Workspace(np.array([0.0, -0.5, 0.0]), np.array([0.3, 0.5, 0.8]), 0.85)
    frame = _frame(5, _measured())
    _, ok = sup.supervise(_state(), replace(_facts(), workspace=inside), frame, "head", HARD_CAPS)
    assert not [v for v in ok.violations if v.kind is ViolationKind.WORKSPACE]
    _, bad = sup.supervise(_state(), replace(_facts(), workspace=outside), frame, "head", HARD_CAPS)
    found = [v for v in bad.violations if v.kind is ViolationKind.WORKSPACE]
    assert found and found[0].reaction is Reaction.STOP_REPLAN
    assert "outside the workspace box" in found[0].message
