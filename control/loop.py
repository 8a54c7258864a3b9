"""The control loop: read robot and tracker, run the controller step, send its commands.

The twin's experiment runner calls :func:`run` directly; the worker process
(control.worker) runs its own loop around the same controller step, with IPC and the session,
and shares :func:`make_safe` with this one. Time is
the robot's period clock (:meth:`Robot.init_period`: monotonic on the real UR, simulated on
the twin). Every cycle passes the controller's safety supervisor before a command goes out,
and the robot is made safe in ``finally:`` whatever happened (a refused command, an exception,
the end of the run): force mode is left and the arm decelerated.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from control.controller import (
    ControllerParams,
    ControllerState,
    Measurement,
    Phase,
    Setup,
    Step,
    measure,
    start,
    step,
)
from control.errors import CoilPilotError
from control.execute import send_all
from control.robot.protocol import Robot
from control.tracker.protocol import Tracker

_log = logging.getLogger(__name__)

SAFE_DECELERATION = 0.5
"""[m/s²] used by the ``finally:`` stop (UR's stopL default)."""


@dataclass(frozen=True)
class RunResult:
    """How a run ended.

    Attributes:
        state: the controller's last state (its ``cause`` says why a FAULT happened).
        cycles: control cycles run.
        refused: the ur_rtde call the robot refused, if that ended the run.
        unusable: why a cycle's readings could not be used (not finite: a real UR's RTDE
            data gone stale or the link lost reads NaN), if that ended the run; no command
            went out in that cycle.
    """

    state: ControllerState
    cycles: int
    refused: str | None = None
    unusable: str | None = None


def run(
    robot: Robot,
    tracker: Tracker,
    setup: Setup,
    params: ControllerParams,
    *,
    duration_s: float,
    on_step: Callable[[float, Step], None] | None = None,
    stop_when: Callable[[Step], bool] | None = None,
    state: ControllerState | None = None,
    begin: Callable[[Setup, ControllerParams, Measurement], ControllerState] = start,
) -> RunResult:
    """Plan from the robot's pose and run the controller until ``duration_s`` of robot time,
    a DONE/FAULT phase, ``stop_when(step)``, a refused command, or readings that cannot be
    used (:attr:`RunResult.unusable`; the worker halts on them the same way).

    Args:
        robot, tracker: the hardware (or the twin) behind their Protocols.
        setup, params: the controller's inputs (calibration, target, gains, limits).
        duration_s: the longest run [s] of robot time.
        on_step: called after every cycle with its time and result (telemetry, recording).
        stop_when: optional early end (e.g. an experiment's duration in contact).
        state: continue from this controller state (a run resumed after a pause, or an
            experiment branched from a common approach) instead of calling ``begin``.
        begin: how a fresh run starts: :func:`control.controller.start` (plan the approach,
            the default) or :func:`control.controller.start_at_contact` (coil on the head).

    Raises:
        Whatever :func:`control.controller.start` raises (no tracked headband, no safe plan);
        the robot is made safe first.
    """
    cycles = 0
    try:
        t0 = robot.init_period()
        if state is None:
            state = begin(setup, params, read(robot, tracker, t0))
        robot.wait_period(t0)
        while True:
            t = robot.init_period()
            if t - t0 > duration_s:
                return RunResult(state, cycles)
            try:
                measurement = read(robot, tracker, t)
            except CoilPilotError as exc:
                return RunResult(state, cycles, unusable=str(exc))
            result = step(setup, params, state, measurement)
            state = result.state
            cycles += 1
            refused = send_all(robot, result.commands)
            if on_step is not None:
                on_step(t, result)
            if refused is not None:
                return RunResult(state, cycles, refused.call)
            if state.phase in (Phase.DONE, Phase.FAULT) or (
                stop_when is not None and stop_when(result)
            ):
                return RunResult(state, cycles)
            robot.wait_period(t)
    finally:
        make_safe(robot)


def read(robot: Robot, tracker: Tracker, t: float) -> Measurement:
    """This cycle's measurement: the robot's TCP pose, wrench and speed and the latest
    tracker frame, validated (:func:`control.controller.measure`)."""
    frame = tracker.latest_frame()
    return measure(t, robot.tcp_pose(), robot.tcp_force(), robot.tcp_speed(), frame)


def make_safe(robot: Robot) -> None:
    """Leave force mode and decelerate the arm to rest (the ``finally:`` of every loop).

    Both are attempted whatever the first does: a refusal means the robot is already stopped
    by its own safety system or unreachable, and is logged; an exception from the first is
    logged and the second still runs. Never raises.
    """
    for name, call in (
        ("forceModeStop", robot.force_mode_stop),
        ("speedStop", lambda: robot.speed_stop(SAFE_DECELERATION)),
    ):
        try:
            if not call():
                _log.warning("%s refused while making the robot safe", name)
        except Exception:
            _log.exception("%s failed while making the robot safe", name)
