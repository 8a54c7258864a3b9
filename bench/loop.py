"""The controller worker's timing with the twin in the loop, as JSON (not a timed test).

Starts the worker (control.link.WorkerLink) on the twin paced to the wall clock, runs a full
session (ground-truth setup, plan from the start pose, approach, zeroing, force control) for
``--seconds`` of wall time, then reads the worker's telemetry ring and reports:

* ``hz``: cycles per wall second; ``cycles``;
* ``period_ms_p50`` / ``period_ms_max``: wall time between cycle starts;
* ``compute_ms_p50`` / ``_p99`` / ``_p999``: read + commands + controller step + send +
  telemetry of one cycle (the twin's physics runs after it, in ``wait_period``);
* ``late_cycles_over_1ms``: cycles that started more than 1 ms after their slot (one period
  after the previous cycle's start), not counting the cycles after a blocking command
  (reported apart: ``cycles_after_blocking_commands`` and their longest period);
* ``cpu_percent``: the worker process's CPU time over the wall time (100 = one core);
* ``tracker_to_command_ms_p99``: from a tracker frame's arrival to the command computed from
  it, on the robot's clock (the twin's simulated clock, paced to the wall clock);
* ``phase_cycles``: cycles spent in each controller phase, ``lost``: telemetry rows lost;
* ``baseline``: the same count for a trivial loop on this machine (0.4 ms of spinning per
  2 ms period at the worker's priority, sleep then spin, ``--baseline-s`` long, in its own
  process): what the machine (a VM's scheduling, steal time) does to any 500 Hz loop, so
  that the worker's figure can be read against it.

Run: ``.venv/bin/python -m bench.loop [--seconds S] [--out FILE]`` or
``coilpilot bench loop``.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import emit
from bench.session import prepare_and_plan, twin_setup
from control import session
from control.link import WorkerLink, WorkerUnavailable
from control.telemetry import Flag
from control.worker import PHASE_CODES, WorkerConfig
from server import backends
from sim.twin import TwinParams


def main(argv: list[str] | None = None) -> None:
    """Run the worker for ``--seconds`` and print (and optionally write) the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="wall time [s]")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument(
        "--baseline-s", type=float, default=10.0, help="trivial-loop baseline [s], 0 = none"
    )
    args = parser.parse_args(argv)
    if not 2.0 <= args.seconds <= 3600.0:
        parser.error("--seconds must be in [2, 3600]")
    if not 0.0 <= args.baseline_s <= 600.0:
        parser.error("--baseline-s must be in [0, 600]")
    figures = measure(args.seconds)
    if args.baseline_s > 0.0:
        figures["baseline"] = baseline(args.baseline_s)
    emit(figures, args.out)


def _trivial_loop(seconds: float, priority: int | None, out: Any) -> None:
    """0.4 ms of spinning per 2 ms period, paced like the worker; lateness per cycle [s]."""
    if priority is not None:
        with contextlib.suppress(PermissionError, OSError):  # as the worker: normal priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    late: list[float] = []
    slot = time.monotonic()
    for _ in range(round(seconds / 0.002)):
        slot += 0.002
        start = time.perf_counter()
        while time.perf_counter() - start < 0.0004:
            pass
        now = time.monotonic()
        if slot - now > 0.0003:
            time.sleep(slot - now - 0.0003)
        while time.monotonic() < slot:
            pass
        late.append(time.monotonic() - slot)
        slot = max(slot, time.monotonic() - 0.002)  # relative scheduling, never a burst
    out.put(late)


def baseline(seconds: float) -> dict[str, Any]:
    """The trivial loop's lateness on this machine (module docstring)."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    process = ctx.Process(
        target=_trivial_loop, args=(seconds, WorkerConfig().realtime_priority, out)
    )
    process.start()
    late = np.array(out.get(timeout=seconds + 30.0)) * 1e3
    process.join(5.0)
    return {
        "seconds": seconds,
        "late_cycles_over_1ms": int(np.sum(late > 1.0)),
        "late_ms_max": round(float(late.max()), 3),
    }


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks


def measure(seconds: float) -> dict[str, Any]:
    """The figures of one worker run of ``seconds`` wall seconds (module docstring)."""
    params = TwinParams()
    setup = twin_setup(params)
    link = WorkerLink(backends.factory(backends.BackendSpec(twin=params, paced=True)))
    link.start()
    try:
        pid = link.health().pid
        if pid is None:
            raise WorkerUnavailable("the worker has no process id")
        cpu0, wall0 = _cpu_s(pid), time.monotonic()
        prepare_and_plan(link, setup)
        link.request(session.Confirm("bench", 1))
        time.sleep(max(0.0, seconds - (time.monotonic() - wall0)))
        cpu1, wall1 = _cpu_s(pid), time.monotonic()
        read = link.telemetry_since(0)
        end_state = link.session.get("state")
    finally:
        link.close()
    rows = read.rows[1:]  # the first cycle has no previous one
    # A cycle after one that sent a blocking command starts late by design (Flag.BLOCKING).
    after_blocking = (read.rows["flags"][:-1] & Flag.BLOCKING) != 0
    late = rows["late_s"] > 1e-3
    period = rows["cycle_s"] * 1e3
    compute = rows["compute_s"] * 1e3
    latency = rows["tracker_to_command_s"][np.isfinite(rows["tracker_to_command_s"])] * 1e3
    phases = {
        "none" if p is None else p.value: int(np.sum(rows["phase"] == code))
        for code, p in enumerate(PHASE_CODES)
    }
    return {
        "scene": "standard twin, paced, full session from the start pose into force control",
        "seconds": round(wall1 - wall0, 3),
        "cycles": len(read.rows),
        "hz": round(len(read.rows) / (wall1 - wall0), 1),
        "period_ms_p50": round(float(np.median(period)), 4),
        "period_ms_max": round(float(np.max(period)), 3),
        "compute_ms_p50": round(float(np.median(compute)), 4),
        "compute_ms_p99": round(float(np.percentile(compute, 99)), 4),
        "compute_ms_p999": round(float(np.percentile(compute, 99.9)), 4),
        "late_cycles_over_1ms": int(np.sum(late & ~after_blocking)),
        "cycles_after_blocking_commands": int(np.sum(after_blocking)),
        "after_blocking_period_ms_max": round(float(np.max(period[after_blocking])), 3)
        if after_blocking.any()
        else None,
        "cpu_percent": round(100.0 * (cpu1 - cpu0) / (wall1 - wall0), 1),
        "tracker_to_command_ms_p50": round(float(np.median(latency)), 3) if latency.size else None,
        "tracker_to_command_ms_p99": round(float(np.percentile(latency, 99)), 3)
        if latency.size
        else None,
        "phase_cycles": phases,
        "end_state": end_state,
        "lost": read.lost,
    }


if __name__ == "__main__":
    main()
