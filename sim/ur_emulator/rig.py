"""A scenario through ur_rtde: our URRobot and OpenIGTLinkTracker against an emulator process.

``coilpilot experiment run SCENARIO.toml --via-rtde`` runs the same controller code
(control.loop / control.controller) as the direct run, but the robot is
:class:`control.robot.ur.URRobot` on the real ur_rtde 1.6.5 client and the tracker is
:class:`control.tracker.openigtlink.OpenIGTLinkTracker` on pyigtl, both against an
:class:`~sim.ur_emulator.process.EmulatorProcess` whose twin is built from the scenario's twin
parameters and paced to the wall clock (the run takes its real duration). Preparation
(calibration and registration, or the ground-truth setup) runs in-process on its own twin, as
in the direct run (``sim.experiments.prepare``: its own twin and noise stream there too).

Ground truth comes from the emulator's **simulator-only** OpenIGTLink devices
(``publish_truth``: ``TruthCoilToTracker``, ``TruthHeadToTracker``, no noise, no latency),
read by a second OpenIGTLinkTracker; the recorded stage offset is the true head displacement
from its rest pose in base axes (the direct run records the stage's commanded offset).

Not supported through ur_rtde yet: head-stage moves (``[stage]``: the emulator has no
command to move its stage); :func:`run_via_rtde` refuses them.

Units: SI (m, s, N, rad).
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import numpy as np

from control import frames
from control.arrays import Transform, Vec3
from control.errors import InvalidInput
from control.robot.ur import URRobot
from control.tracker.openigtlink import OpenIGTLinkConfig, OpenIGTLinkTracker
from control.tracker.protocol import ToolStatus, Tracker, TrackerFrame
from sim import experiments as ex
from sim.twin import StageProfile, Twin, TwinParams
from sim.ur_emulator import igtl
from sim.ur_emulator.client import client_config
from sim.ur_emulator.process import EmulatorProcess
from sim.ur_emulator.server import EmulatorConfig

_log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.10"
"""Loopback address of ``experiment run --via-rtde``'s emulator (the emulator test suites
bind 127.0.0.2-.7, their unreachable-host test uses .9)."""
ASSUMED_FIT_ERROR_M = 1e-4
"""[m] marker fit error reported for every OpenIGTLink pose (the protocol carries none)."""
REALTIME_PRIORITY = 10
"""SCHED_FIFO priority asked for the control loop's thread during the run (as the worker asks
for one): under the load of other processes a normal thread is now and then descheduled for
more than 4 ms, and the supervisor's loop-overrun check (3 periods, SAFETY.md req 7, a hard
cap) then protective-stops the run: measured on this 2-core machine, the first E3 attempt
ended so during the approach. The direct run cannot overrun (its clock is simulated)."""
SWITCH_INTERVAL_S = 0.0005
"""[s] the interpreter's thread switch interval during the run (default 5 ms): the loop
thread, back from ur_rtde's waitPeriod (GIL released), otherwise waits up to 5 ms for the GIL
while the OpenIGTLink receiver threads run Python, which alone makes a 6 ms cycle."""
SETTLE_S = 1.0
"""[s] the connected robot is left to the watchdog keeper this long before the run: the
emulator's first second (its twin and RTDE senders starting) had a gap over URRobot's 50 ms
staleness limit, whose NaN reads end a run."""
FIRST_FRAME_TIMEOUT_S = 20.0
"""[s] how long to wait for the first tracker frame with the coil and head visible."""
_SLIP = re.compile(r"fell \d+ ms behind the wall clock")


class RTDEUnavailable(InvalidInput):
    """The emulator's tracker or truth frames did not arrive in time (the run cannot start)."""


class EmulatedURRobot(URRobot):
    """:class:`URRobot` with a ``last_error`` for the experiment's record (the twin's robot
    has one; URRobot logs each refusal's cause instead)."""

    @property
    def last_error(self) -> str:
        """Why commands may be refused now: the link error, or the reported status."""
        if self.link_error is not None:
            return f"link down: {self.link_error}"
        status = self.status()
        return (
            f"runtime state {status.runtime_state.name}, safety mode {status.safety_mode.name}, "
            f"program {'running' if status.program_running else 'not running'}, "
            f"{'connected' if status.connected else 'disconnected'} (URRobot's log has the cause)"
        )


@dataclass(frozen=True)
class RTDERig:
    """A robot, a tracker and the true head pose, as ``sim.experiments.run(rig=)`` drives them.

    Attributes:
        robot: our URRobot on ur_rtde, connected to the emulator.
        tracker: our OpenIGTLinkTracker on the emulator's Polaris stream.
        truth: an OpenIGTLinkTracker on the simulator-only truth devices (coil, head).
        T_base_cam: the true camera pose in the base (4, 4) [m].
        T_head_marker: the headband marker in the head frame (4, 4) [m].
        head_rest_m: (3,) the true head origin in the base at rest [m].
    """

    robot: EmulatedURRobot
    tracker: Tracker
    truth: OpenIGTLinkTracker
    T_base_cam: Transform
    T_head_marker: Transform
    head_rest_m: Vec3

    def set_stage_motion(self, profile: StageProfile | None) -> None:
        """Refuse a stage move (the emulator has no stage command yet); None is a no-op.

        Raises:
            InvalidInput: a profile was given.
        """
        if profile is not None:
            raise InvalidInput("head-stage moves are not supported through ur_rtde (--via-rtde)")

    def stage_offset(self) -> Vec3:
        """The true head displacement (3,) [m] from its rest pose, base axes (NaN while the
        truth frame has no head)."""
        frame = self.truth.latest_frame()
        if frame is None or frame.tool("head").status is not ToolStatus.OK:
            return np.full(3, np.nan)
        T_base_head = (
            self.T_base_cam @ frame.tool("head").T_cam_tool @ frames.invert(self.T_head_marker)
        )
        offset: Vec3 = T_base_head[:3, 3] - self.head_rest_m
        return offset


def twin_params(config: ex.ExperimentConfig) -> TwinParams:
    """The emulator's twin parameters for ``config``: its twin, with the in-contact start pose
    when the scenario starts on the head (as ``sim.experiments.run`` builds its twin)."""
    params = config.twin
    if config.start is not None:
        params = dataclasses.replace(
            params, start_tool_pose=ex.in_contact_pose(config, config.start)
        )
    return params


def _wait_frame(tracker: Tracker, what: str, ok: Callable[[TrackerFrame], bool]) -> None:
    deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S
    while True:
        frame = tracker.latest_frame()
        if frame is not None and ok(frame):
            return
        if time.monotonic() > deadline:
            raise RTDEUnavailable(
                f"no {what} from the emulator within {FIRST_FRAME_TIMEOUT_S:g} s (OpenIGTLink)"
            )
        time.sleep(0.01)


def _visible(frame: TrackerFrame) -> bool:
    return all(frame.tool(name).status is ToolStatus.OK for name in ("coil", "head"))


@contextmanager
def rtde_rig(
    config: ex.ExperimentConfig,
    host: str = DEFAULT_HOST,
    slips: list[int] | None = None,
) -> Iterator[RTDERig]:
    """Start an emulator for ``config`` on ``host``, connect URRobot and the trackers, and
    yield the rig; everything is closed and the emulator stopped on exit.

    Args:
        config: the scenario's run (its twin parameters and start).
        host: the emulator's loopback address (one emulator per address).
        slips: when given, the count of the emulator's "fell behind the wall clock" warnings
            (pacing slips under load) is appended on exit.

    Raises:
        EmulatorStartFailed: the emulator did not start (address busy, child failed).
        RobotUnavailable: URRobot could not connect or apply its settings.
        RTDEUnavailable: no tracker or truth frame with the coil and head arrived.
    """
    params = twin_params(config)
    twin = Twin(params)  # the bench's true geometry, in this process (the emulator has its own)
    emulator = EmulatorProcess(
        EmulatorConfig(host=host, twin=params, publish_truth=True), log_level="WARNING"
    )
    with ExitStack() as stack:
        stack.enter_context(emulator)
        if slips is not None:
            stack.callback(lambda: slips.append(len(_SLIP.findall(emulator.stderr_tail(10**6)))))
        port = emulator.igtl_port or igtl.IGTL_PORT
        tracker = OpenIGTLinkTracker(
            OpenIGTLinkConfig(host=host, port=port, assumed_fit_error_m=ASSUMED_FIT_ERROR_M)
        )
        stack.callback(tracker.close)
        truth = OpenIGTLinkTracker(
            OpenIGTLinkConfig(
                host=host,
                port=port,
                devices=dict(igtl.TRUTH_DEVICES),
                assumed_fit_error_m=ASSUMED_FIT_ERROR_M,
            )
        )
        stack.callback(truth.close)
        _wait_frame(tracker, "tracker frame with the coil and head visible", _visible)
        _wait_frame(truth, "truth frame", _visible)
        robot = EmulatedURRobot(client_config(host))
        stack.callback(robot.close)
        robot.connect()
        time.sleep(SETTLE_S)
        yield RTDERig(
            robot=robot,
            tracker=tracker,
            truth=truth,
            T_base_cam=twin.T_base_cam,
            T_head_marker=params.T_head_marker,
            head_rest_m=twin.T_base_head()[:3, 3].copy(),
        )


@contextmanager
def realtime(priority: int | None) -> Iterator[str]:
    """Run the calling thread at SCHED_FIFO ``priority`` (1-99) inside the block when the OS
    allows it, with the thread switch interval :data:`SWITCH_INTERVAL_S`, restoring both
    after; yields what it got, in words. None: both unchanged.

    Raises:
        InvalidInput: ``priority`` outside 1-99.
    """
    if priority is None:
        yield "normal (real-time priority not requested)"
        return
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise InvalidInput(f"priority must be an integer in 1-99 or None, got {priority!r}")
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            _log.warning(
                "SCHED_FIFO %d refused (%s): the run may overrun under load", priority, exc
            )
            yield f"normal (SCHED_FIFO {priority} refused: {exc})"
            return
        try:
            yield f"SCHED_FIFO {priority}"
        finally:
            os.sched_setscheduler(0, policy, param)
    finally:
        sys.setswitchinterval(interval)


@dataclass(frozen=True)
class RTDERun:
    """One run through ur_rtde.

    Attributes:
        record: what the run recorded (as ``sim.experiments.run``).
        scheduling: the control loop thread's scheduling during the run (:func:`realtime`).
        slips: the emulator's pacing slips (twin more than 100 ms behind the wall
            clock, re-anchored) during the run; 0 on an unloaded machine.
    """

    record: ex.Record
    slips: int
    scheduling: str


def run_via_rtde(
    config: ex.ExperimentConfig,
    prepared: ex.Prepared | None = None,
    *,
    host: str = DEFAULT_HOST,
    realtime_priority: int | None = REALTIME_PRIORITY,
) -> RTDERun:
    """Run ``config`` through ur_rtde against an emulator (module docstring).

    Args:
        config: the scenario's run.
        prepared: calibration and registration; default ``sim.experiments.prepare(config)``.
        host: the emulator's loopback address.
        realtime_priority: SCHED_FIFO priority (:data:`REALTIME_PRIORITY`) of this thread,
            and so of the emulator process and every thread started for the run (they
            inherit it), or None for normal scheduling.

    Raises:
        InvalidInput: the scenario has a head-stage move (not supported through ur_rtde).
        EmulatorStartFailed, RobotUnavailable, RTDEUnavailable: as :func:`rtde_rig`.
    """
    if config.stage is not None:
        raise InvalidInput(
            "--via-rtde does not run head-stage moves ([stage]): the emulator has no command "
            "to move its head stage; run the scenario without --via-rtde"
        )
    prepared = ex.prepare(config) if prepared is None else prepared
    slips: list[int] = []
    # Real time first: the emulator process and every thread (ur_rtde's, pyigtl's) started
    # inside inherit the policy, as the worker's do; the loop's thread then runs above them
    # (threads of one FIFO priority are not time-sliced).
    below = None if realtime_priority is None else max(1, realtime_priority - 5)
    with (
        realtime(below) as io_scheduling,
        frozen_heap(),  # its full collection holds the GIL: before the robot's watchdog runs
        rtde_rig(config, host, slips) as rig,
        realtime(realtime_priority) as loop_scheduling,
    ):
        # The collection just done may have kept the tracker's receiver from its frames for
        # longer than their freshness limit: start on a fresh frame, as the worker would.
        _wait_frame(rig.tracker, "tracker frame with the coil and head visible", _visible)
        record = ex.run(config, prepared, rig=rig)
    scheduling = f"loop {loop_scheduling}, emulator and I/O threads {io_scheduling}"
    return RTDERun(record, slips[0] if slips else 0, scheduling)


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Collect, then freeze every object alive into the permanent generation for the block
    (as the worker does before its loop): the many objects of the twin built for the truth
    and of the preparation would otherwise be traversed by a full collection inside a cycle."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
