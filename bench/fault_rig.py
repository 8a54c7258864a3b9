"""Fault-table rows that need the real robot code path: a worker driving the UR emulator
through ur_rtde (``bench faults``; module docstring of :mod:`bench.faults` for the columns).

Each case starts an :class:`~sim.ur_emulator.process.EmulatorProcess` whose twin has the coil
resting on the head (``publish_truth`` on), a controller worker whose robot is
:class:`~control.robot.ur.URRobot` on ur_rtde against it and whose tracker reads the twin's
Polaris over OpenIGTLink (exactly the console's ``--robot ur-emulator``), confirms a plan from
contact and, ``ONSET_AFTER_S`` after force control started, injects its fault:

* ``worker killed with SIGKILL mid-contact``: the worker process is killed; nothing sends
  commands or kicks the RTDE watchdog any more, so the UR program must stop by its watchdog
  (10 Hz against the emulator: 100 ms) and the arm come to rest;
* ``robot connection drop (RTDE)``: the emulator closes every RTDE connection (a pulled
  cable); the worker must see the link lost and the program must stop by the watchdog.

The robot's side is watched independently of the worker: the program state over the
dashboard (29999) and the coil's true pose over the emulator's simulator-only OpenIGTLink
truth device. ``time_to_safe_s`` is wall time from the injection until the program is stopped
and the coil has been at rest (true speed under 1 mm/s) for 0.1 s; ``max_fc_n`` is the highest
contact force the worker measured after the onset (n/a once it is gone); ``samples_lost``
counts telemetry rows lost or out of sequence up to the fault.

On a machine that wakes sleeping threads late (docs/ur-emulator.md) the session through
ur_rtde may be stopped by the loop-overrun check before the onset; that is not the fault under
test, so the case is then tried again, up to ``ATTEMPTS`` times, and the row says how many it
took (or why it never got there).
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from bench.faults import Row, TelemetryReader, contact_params, in_contact
from bench.session import prepare_and_plan, twin_setup
from control import ipc, session
from control.link import LinkConfig, WorkerLink
from control.tracker.openigtlink import OpenIGTLinkConfig, OpenIGTLinkTracker
from control.tracker.protocol import ToolStatus
from server import backends
from sim.ur_emulator import igtl
from sim.ur_emulator.guide import EmulatorFaults
from sim.ur_emulator.process import EmulatorProcess
from sim.ur_emulator.server import DASHBOARD_PORT

HOST = "127.0.0.21"
"""The emulator address of these rows (tests use 127.0.0.2-.20)."""
ONSET_AFTER_S = 1.0
"""Wall seconds of force control before the fault."""
CONTACT_BY_S = 15.0
"""Wall seconds to wait for force control after the confirmation."""
OBSERVE_S = 5.0
"""Wall seconds the robot is watched after the fault at most."""
REST_M_S = 0.001
"""A coil slower than this [m/s] is at rest."""
REST_FOR_S = 0.1
ALIVE_BY_S = 10.0
"""Wall seconds for the worker's loop to beat after READY."""
ATTEMPTS = 3


@dataclass(frozen=True)
class EmulatorCase:
    """A fault on the ur_rtde path (module docstring): its words and what injects it."""

    fault: str
    expected: str
    inject: Callable[[WorkerLink, str], None]


def _kill_worker(link: WorkerLink, host: str) -> None:
    pid = link.health().pid
    if pid is None:
        raise RuntimeError("the worker has no process id")
    os.kill(pid, signal.SIGKILL)


def _drop_rtde(link: WorkerLink, host: str) -> None:
    EmulatorFaults(host).drop_rtde()


CASES = (
    EmulatorCase(
        "worker killed with SIGKILL mid-contact (through the UR emulator)",
        "the UR's RTDE watchdog (10 Hz) stops the program; the arm comes to rest",
        _kill_worker,
    ),
    EmulatorCase(
        "robot connection drop (RTDE, through the UR emulator)",
        "the worker sees the link lost and faults; the watchdog stops the program; at rest",
        _drop_rtde,
    ),
)


def program_state(host: str, timeout_s: float = 2.0) -> str:
    """The dashboard's ``programState`` reply ("PLAYING ..." / "STOPPED ..."), or the error."""
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as conn:
            reader = conn.makefile("rb")
            reader.readline()  # the greeting
            conn.sendall(b"programState\n")
            return reader.readline().decode("utf-8", "replace").strip()
    except OSError as exc:
        return f"no answer ({exc})"


class _Truth:
    """The coil's true position over OpenIGTLink, and whether it has been at rest."""

    def __init__(self, host: str, port: int) -> None:
        config = OpenIGTLinkConfig(
            host=host, port=port, devices=dict(igtl.TRUTH_DEVICES), assumed_fit_error_m=1e-4
        )
        self._tracker = OpenIGTLinkTracker(config)
        self._samples: list[tuple[float, np.ndarray]] = []
        self._last_frame = -1

    def poll(self) -> None:
        frame = self._tracker.latest_frame()
        if frame is None or frame.frame_number == self._last_frame:
            return
        self._last_frame = frame.frame_number
        coil = frame.tool("coil")
        if coil.status is ToolStatus.OK:
            self._samples.append((frame.t_tracker_s, coil.T_cam_tool[:3, 3].copy()))

    def at_rest(self) -> bool:
        """Every frame-to-frame speed of the last :data:`REST_FOR_S` is under REST_M_S."""
        if len(self._samples) < 2:
            return False
        newest = self._samples[-1][0]
        recent = [s for s in self._samples if s[0] >= newest - REST_FOR_S - 1e-9]
        if len(recent) < 2 or recent[-1][0] - recent[0][0] < REST_FOR_S - 0.02:
            return False
        for (t0, p0), (t1, p1) in itertools.pairwise(recent):
            if t1 <= t0 or float(np.linalg.norm(p1 - p0)) / (t1 - t0) >= REST_M_S:
                return False
        return True

    def close(self) -> None:
        self._tracker.close()


def _attempt(case: EmulatorCase, emulator: EmulatorProcess) -> Row | str:
    """One try: the row, or why the fault could not be injected (the session ended first)."""
    params = contact_params()
    spec = backends.BackendSpec(robot=backends.parse_robot(f"ur-emulator:{HOST}"), twin=params)
    truth = _Truth(HOST, emulator.igtl_port or igtl.IGTL_PORT)
    try:
        guard = backends.worker_death_guard(spec)  # as the console does
        with WorkerLink(backends.factory(spec), LinkConfig(), on_worker_died=guard) as link:
            reader = TelemetryReader(link)
            deadline = time.monotonic() + ALIVE_BY_S
            while not (health := link.health()).alive:  # READY comes before the first cycle
                if time.monotonic() > deadline:
                    return f"the worker did not start its loop: {health.reason}"
                time.sleep(0.02)
            prepare_and_plan(link, twin_setup(params), plan_id=1, start_in_contact=True)
            link.request(session.Confirm("bench", 1))
            if link.wait_for(ipc.EventKind.CONTROLLER, CONTACT_BY_S, text="force control") is None:
                return f"force control never started ({link.session.get('cause')})"
            deadline = time.monotonic() + ONSET_AFTER_S
            while time.monotonic() < deadline:
                reader.poll()
                truth.poll()
                time.sleep(0.02)
            reader.poll()
            rows = reader.rows()
            if not len(rows) or not bool(in_contact(rows[-1:])[0]):
                return f"the session left contact before the fault ({link.session.get('cause')})"
            onset_t = float(rows["t_s"][-1])
            injected = time.monotonic()
            case.inject(link, HOST)
            safe_at: float | None = None
            state = ""
            while time.monotonic() < injected + OBSERVE_S:
                truth.poll()
                with_worker = link.health().alive
                if with_worker:
                    reader.poll()
                state = program_state(HOST)
                if state.startswith("STOPPED") and truth.at_rest():
                    safe_at = time.monotonic() - injected
                    break
                time.sleep(0.01)
            rows = reader.rows()
            after = rows[rows["t_s"] >= onset_t] if len(rows) else rows
            force = after["force_meas_n"] if len(after) else np.zeros(0)
            max_fc = float(np.nanmax(force)) if np.any(np.isfinite(force)) else math.nan
            gaps = int(np.count_nonzero(np.diff(rows["seq"]) != 1)) if len(rows) > 1 else 0
            lost = reader.lost + gaps
            health = link.health()
            worker = "worker gone" if not health.alive else f"worker: {link.session.get('cause')}"
            rest = "coil at rest" if truth.at_rest() else "coil not at rest"
            reaction = f"program {state.split(' ')[0] or 'unknown'}, {rest}, {worker}"
            if state.startswith("PLAYING"):
                reaction += (
                    " (ur_rtde reconnects in the background and uploads its control script "
                    "again, which runs without our watchdog; docs/ur-emulator.md)"
                )
            return Row(
                fault=case.fault,
                expected=case.expected,
                reaction=reaction,
                time_to_safe_s=None if safe_at is None else round(safe_at, 3),
                max_fc_n=max_fc,
                samples_lost=lost,
                safe=safe_at is not None and lost == 0,
                final_state="stopped" if safe_at is not None else state,
            )
    finally:
        truth.close()


def run_case(case: EmulatorCase) -> Row:
    """Run ``case`` (module docstring), retrying when the session ends before the fault."""
    why: list[str] = []
    for attempt in range(1, ATTEMPTS + 1):
        config = backends.emulator_config(
            backends.BackendSpec(
                robot=backends.parse_robot(f"ur-emulator:{HOST}"), twin=contact_params()
            )
        )
        if config is None:  # pragma: no cover - the spec is ur-emulator by construction
            raise RuntimeError("no emulator for a ur-emulator spec")
        with EmulatorProcess(replace(config, publish_truth=True), log_level="WARNING") as emu:
            result = _attempt(case, emu)
        if isinstance(result, Row):
            if attempt > 1:
                tries = f" (attempt {attempt}; before: {'; '.join(why)})"
                result = replace(result, reaction=result.reaction + tries)
            return result
        why.append(result)
    return Row(
        case.fault,
        case.expected,
        f"not injected in {ATTEMPTS} attempts: {'; '.join(why)}",
        None,
        math.nan,
        0,
        False,
        "none",
        injected=False,
    )
