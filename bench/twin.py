"""Speed of the twin with the controller in the loop, as JSON (not a timed test).

Runs the standard scene under the real control loop (``control.loop.run``): approach,
contact, zeroing, then ``--contact-s`` seconds of force control, twice:

* ``in_process``: the twin the experiments use (``sim.twin.Twin()``, lock step in this
  process; commands drive the period that follows them);
* ``pipelined``: the pipelined twin (``sim.pipelined.PipelinedTwin``: the twin in a second
  process simulating period k while the controller computes from the state at k, so a
  command takes effect one period later, as on the UR; bit for bit the in-process twin with
  ``command_latency_periods = 1``).

Per control period (2 ms of simulated time, 1 ms physics) it times ``robot.wait_period``
(in process: the twin's physics, UR emulation and tracker emulation; pipelined: the wait for
the twin's process) and the whole cycle, and reports for each:

* ``rtf_contact``: simulated seconds per wall second over every force-control cycle (a mean:
  the cycles in which the tracker emulation measures a 60 Hz frame count too);
* ``twin_us_p50``: ``wait_period`` in contact;
* ``controller_us_p50``: the rest of the cycle (read, step, safety, send) in contact;
* ``rtf_run``: the whole run's simulated time over its wall time.

Run: ``.venv/bin/python -m bench.twin [--contact-s S] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import emit
from control import controller as ctl
from control import loop
from control.robot.protocol import Robot
from control.tracker.protocol import Tracker
from sim.experiments import ground_truth_setup
from sim.pipelined import PipelinedTwin
from sim.twin import Twin


def main(argv: list[str] | None = None) -> None:
    """Run the twin under the control loop and print (and optionally write) the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--contact-s", type=float, default=3.0, help="force control [s]")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if not 0.1 <= args.contact_s <= 60.0:
        parser.error("--contact-s must be in [0.1, 60]")
    emit(measure_both(args.contact_s), args.out)


def measure_both(contact_s: float) -> dict[str, Any]:
    """Both twins' figures (module docstring), in process first."""
    return {"in_process": measure(contact_s), "pipelined": measure(contact_s, pipelined=True)}


def measure(contact_s: float, *, pipelined: bool = False) -> dict[str, Any]:
    """The figures of one run with ``contact_s`` seconds of force control (module docstring)."""
    if not pipelined:
        twin = Twin()
        twin.run_periods(20)
        return _measure(twin.robot, twin.tracker, ground_truth_setup(twin), contact_s)
    with PipelinedTwin() as pipe:  # the standard scene with latency 1, the timing it has
        pipe.run_periods(20)
        return _measure(pipe.robot, pipe.tracker, pipe.call(ground_truth_setup), contact_s)


def _measure(robot: Robot, tracker: Tracker, setup: ctl.Setup, contact_s: float) -> dict[str, Any]:
    twin_ns: list[int] = []
    wait_period = robot.wait_period

    def timed_wait(t_start: float) -> None:
        start = time.perf_counter_ns()
        wait_period(t_start)
        twin_ns.append(time.perf_counter_ns() - start)

    robot.wait_period = timed_wait  # type: ignore[method-assign]
    cycle_ns: list[int] = []
    phases: list[ctl.Phase] = []
    in_force_control = [0]
    last = [time.perf_counter_ns()]
    contact_cycles = round(contact_s / ctl.ControllerParams().period_s)

    def on_step(t: float, step: ctl.Step) -> None:
        now = time.perf_counter_ns()
        cycle_ns.append(now - last[0])
        last[0] = now
        phases.append(step.state.phase)
        in_force_control[0] += step.state.phase is ctl.Phase.CONTACT

    started = time.perf_counter()
    result = loop.run(
        robot,
        tracker,
        setup,
        ctl.ControllerParams(),
        duration_s=120.0,
        on_step=on_step,
        stop_when=lambda step: in_force_control[0] >= contact_cycles,
    )
    wall = time.perf_counter() - started
    # cycle i's wall time ends at on_step i; the twin's wait of cycle i-1 is inside it.
    in_contact = [
        i for i in range(1, len(phases)) if phases[i] is ctl.Phase.CONTACT and i - 1 < len(twin_ns)
    ]
    cycles = np.array([cycle_ns[i] for i in in_contact]) / 1e3
    twin_part = np.array([twin_ns[i - 1] for i in in_contact]) / 1e3
    period_us = ctl.ControllerParams().period_s * 1e6
    report = {
        "scene": "standard twin, F3 target, contact at the head's front-left",
        "end": result.state.phase.value if result.state.cause is None else result.state.cause,
        "contact_cycles": len(in_contact),
        "rtf_contact": round(period_us / float(np.mean(cycles)), 2) if len(cycles) else None,
        "cycle_us_p50": round(float(np.median(cycles)), 1) if len(cycles) else None,
        "twin_us_p50": round(float(np.median(twin_part)), 1) if len(cycles) else None,
        "controller_us_p50": round(float(np.median(cycles - twin_part)), 1)
        if len(cycles)
        else None,
        "rtf_run": round(result.cycles * period_us / 1e6 / wall, 2),
        "simulated_s": round(result.cycles * period_us / 1e6, 3),
        "wall_s": round(wall, 3),
    }
    return report


if __name__ == "__main__":
    main()
