"""The pipelined twin (sim.pipelined): the twin in its own process, one period ahead of the
controller. A controlled run through it is, bit for bit, the run of the in-process twin with
``command_latency_periods = 1``; commands are validated and refused where they are called;
a twin process that dies is an error, not a hang.

Frames and units as tests/sim/test_ur.py (base, m, rad, s, N).
"""

from __future__ import annotations

import dataclasses
import gc
import os
import signal
import time

import numpy as np
import pytest

from control import controller as ctl
from control import loop
from control.errors import InvalidInput
from sim.experiments import ground_truth_setup
from sim.pipelined import PipelinedTwin, TwinProcessError
from sim.twin import Twin, TwinParams

LATE = dataclasses.replace(
    TwinParams(), ur=dataclasses.replace(TwinParams().ur, command_latency_periods=1)
)
CONTACT_CYCLES = 250


def _controlled_run(robot, tracker, setup) -> tuple[list[np.ndarray], list[str], np.ndarray]:
    """Approach F3, make contact, then CONTACT_CYCLES of force control; every cycle's TCP pose
    and wrench, the phases, and the pose after the loop made the robot safe."""
    samples: list[np.ndarray] = []
    phases: list[str] = []
    in_contact = [0]

    def on_step(t: float, step: ctl.Step) -> None:
        samples.append(np.concatenate((robot.tcp_pose(), robot.tcp_force(), [t])))
        phases.append(step.state.phase.value)
        in_contact[0] += step.state.phase is ctl.Phase.CONTACT

    result = loop.run(
        robot,
        tracker,
        setup,
        ctl.ControllerParams(),
        duration_s=60.0,
        on_step=on_step,
        stop_when=lambda step: in_contact[0] >= CONTACT_CYCLES,
    )
    assert result.state.cause is None, result.state.cause
    return samples, phases, robot.tcp_pose()


def test_a_controlled_run_is_bit_for_bit_the_in_process_twin_with_latency_one():
    reference = Twin(LATE)
    reference.run_periods(20)
    expected = _controlled_run(reference.robot, reference.tracker, ground_truth_setup(reference))
    with PipelinedTwin(LATE) as twin:
        twin.run_periods(20)
        got = _controlled_run(twin.robot, twin.tracker, twin.call(ground_truth_setup))
    assert got[1] == expected[1]
    assert got[1].count("contact") == CONTACT_CYCLES
    np.testing.assert_array_equal(np.array(got[0]), np.array(expected[0]))
    np.testing.assert_array_equal(got[2], expected[2])  # after forceModeStop and speedStop


def test_commands_are_validated_and_refused_where_they_are_called():
    with PipelinedTwin(LATE) as twin:
        robot = twin.robot
        with pytest.raises(InvalidInput, match="twist_base"):
            robot.speed_l(np.array([0.0, np.nan, 0.0, 0.0, 0.0, 0.0]), 1.0, 0.0)
        with pytest.raises(InvalidInput, match="ur_pose"):
            robot.move_l(np.zeros(5), 0.1, 1.0)  # checked in the twin's process, raised here
        assert not robot.force_mode_set_damping(1.5)
        assert robot.last_error == "force_mode_set_damping: 1.5 is outside [0, 1]"
        assert robot.trigger_protective_stop()
        assert not robot.speed_l(np.zeros(6), 1.0, 0.0)
        assert "PROTECTIVE_STOP (protective stop triggered)" in robot.last_error
        assert robot.status().protective_stopped
        twin.close()
        twin.close()  # idempotent
        with pytest.raises(TwinProcessError, match="closed"):
            robot.wait_period(robot.init_period())


def test_a_twin_process_that_dies_is_an_error_and_its_memory_is_freed():
    twin = PipelinedTwin(LATE, timeout_s=5.0)
    fd = twin._block.fd
    os.kill(twin._process.pid, signal.SIGKILL)
    started = time.monotonic()
    with pytest.raises(TwinProcessError, match="the twin's process ended while"):
        twin.run_periods(5)
    assert time.monotonic() - started < 5.0
    twin.close()
    assert twin._process.returncode == -signal.SIGKILL
    with pytest.raises(OSError):
        os.fstat(fd)  # the memory file is closed here; the dead process held the only other


def test_a_function_that_fails_in_the_twins_process_raises_here_and_the_twin_goes_on():
    with PipelinedTwin(LATE) as twin:
        with pytest.raises(InvalidInput, match="XX"):
            twin.call(ground_truth_setup, "XX")
        twin.run_periods(3)
        assert twin.robot.init_period() == pytest.approx(3 * 0.002)
        assert twin.call(ground_truth_setup, "F3").sphere_radius > 0.05


def test_a_pipelined_twin_left_unclosed_ends_its_process_when_collected():
    twin = PipelinedTwin(LATE)
    process = twin._process
    twin.run_periods(2)
    del twin
    gc.collect()
    assert process.wait(timeout=5.0) == -signal.SIGTERM


def test_only_the_timing_it_has_is_accepted():
    with pytest.raises(InvalidInput, match="command_latency_periods must be 1, got 0"):
        PipelinedTwin(TwinParams())
    with pytest.raises(InvalidInput, match="timeout_s must be > 0"):
        PipelinedTwin(LATE, timeout_s=0.0)
