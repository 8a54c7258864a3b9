"""A scenario on the direct twin and through ur_rtde, compared figure by figure, as JSON.

``coilpilot bench compare-rtde [SCENARIO.toml] [--attempts N] [--out FILE]`` (default: the
paper's E3, ``docs/scenarios/e3-schedule.toml``) prepares the scenario once (calibration,
registration, target: ``sim.experiments.prepare``), runs it on the lock-step twin
(``sim.experiments.run``), then through our URRobot on the real ur_rtde client against an
emulator process (``sim.ur_emulator.rig.run_via_rtde``, paced to the wall clock), up to
``attempts`` times, stopping at the first run that completes.

A run through ur_rtde can end early for a reason that is the machine's, not the controller's:
the supervisor's loop-overrun stop (a cycle over 3 periods, SAFETY.md req 7), which a host that
wakes a sleeping thread late causes (docs/ur-emulator.md). For every attempt the report says
how it ended and how much force control it ran, and compares it with the direct run over the
force-control time both have (``window_s``): the largest and mean difference of the target
error e [mm] and of the contact force F_c [N] at the same force-control time, and e0. For a
completed attempt it also checks the scenario's figures (``sim.experiments.metrics``) against
:data:`TOLERANCE` and gives a verdict per figure.

Not a timed test: nothing here asserts a figure. Run:
``.venv/bin/python -m bench.compare_rtde [SCENARIO] [--attempts N] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import emit
from control.errors import CoilPilotError, InvalidInput
from control.realtime import kernel_preemption
from sim import experiments as ex
from sim import scenario
from sim.ur_emulator import rig

DEFAULT_SCENARIO = (
    Path(__file__).resolve().parent.parent / "docs" / "scenarios" / "e3-schedule.toml"
)
"""The paper's E3 (SPEC §7): full pipeline, approach from home, 30 s of scheduled force."""
HOST = "127.0.0.19"
"""This bench's emulator address (the tests use 127.0.0.2-.18)."""
MAX_ATTEMPTS = 20
TOLERANCE: dict[str, float] = {
    "e0_mm": 1.5,
    "e_final_mm": 1.0,
    "t_to_3mm_s": 1.5,
    "t_above_20n_s": 2.0,
    "fc_final_n": 1.5,
}
"""What "the same figures" means between the two runs (their noise streams differ: the
emulator's twin draws its own): |direct − through ur_rtde| at most this, per figure."""


def _series(record: ex.Record) -> dict[str, np.ndarray]:
    arrays = record.arrays()
    return {"t": arrays["t_s"], "e": arrays["e"], "fc": arrays["contact_force"]}


def prefix_comparison(direct: ex.Record, through: ex.Record) -> dict[str, Any] | None:
    """The two runs over the force-control time both have; None if ``through`` ran none.

    Returns:
        ``window_s`` [s]; ``e_max_diff_mm``, ``e_mean_diff_mm``: |e_through − e_direct| at the
        same force-control time (direct interpolated), largest and mean [mm];
        ``fc_max_diff_n``, ``fc_mean_diff_n`` likewise for the contact force [N];
        ``e_end_mm``: both errors at the window's end [mm].
    """
    d, r = _series(direct), _series(through)
    if len(r["t"]) == 0 or len(d["t"]) == 0:
        return None
    window = min(float(r["t"][-1]), float(d["t"][-1]))
    inside = r["t"] <= window
    t = r["t"][inside]
    e_direct = np.interp(t, d["t"], d["e"])
    fc_direct = np.interp(t, d["t"], d["fc"])
    de = np.abs(r["e"][inside] - e_direct)
    dfc = np.abs(r["fc"][inside] - fc_direct)
    return {
        "window_s": round(window, 3),
        "e_max_diff_mm": round(1e3 * float(de.max()), 3),
        "e_mean_diff_mm": round(1e3 * float(de.mean()), 3),
        "fc_max_diff_n": round(float(dfc.max()), 3),
        "fc_mean_diff_n": round(float(dfc.mean()), 3),
        "e_end_mm": {
            "direct": round(1e3 * float(e_direct[-1]), 3),
            "through_rtde": round(1e3 * float(r["e"][inside][-1]), 3),
        },
    }


def figure_verdicts(direct: dict[str, Any], through: dict[str, Any]) -> dict[str, Any]:
    """Per :data:`TOLERANCE` figure: both values, the difference and whether it is within;
    plus ``safety_trips`` (the same kinds on both) and ``all_within``."""
    rows: dict[str, Any] = {}
    ok = True
    for name, tolerance in TOLERANCE.items():
        a, b = direct.get(name), through.get(name)
        if a is None or b is None:
            within = a is None and b is None
            diff = None
        else:
            diff = round(abs(float(a) - float(b)), 3)
            within = diff <= tolerance
        rows[name] = {"direct": a, "through_rtde": b, "diff": diff, "tolerance": tolerance}
        rows[name]["within"] = within
        ok = ok and within
    kinds = [sorted({trip["kind"] for trip in m["safety_trips"]}) for m in (direct, through)]
    rows["safety_trips"] = {"direct": kinds[0], "through_rtde": kinds[1]}
    rows["safety_trips"]["within"] = kinds[0] == kinds[1]
    rows["all_within"] = ok and kinds[0] == kinds[1]
    return rows


def measure(path: Path, attempts: int, *, host: str = HOST) -> dict[str, Any]:
    """Run the comparison (module docstring) and return the report.

    Raises:
        InvalidInput: ``attempts`` outside 1-:data:`MAX_ATTEMPTS`, or a bad scenario file.
        CoilPilotError: the emulator or the preparation failed.
    """
    if isinstance(attempts, bool) or not isinstance(attempts, int):
        raise InvalidInput(f"attempts must be an integer, got {attempts!r}")
    if not 1 <= attempts <= MAX_ATTEMPTS:
        raise InvalidInput(f"attempts must be in 1-{MAX_ATTEMPTS}, got {attempts}")
    config = scenario.load_scenario(path)
    period = config.controller.period_s
    prepared = ex.prepare(config)
    direct_record = ex.run(config, prepared)
    direct = ex.metrics(direct_record, period)
    runs: list[dict[str, Any]] = []
    completed: dict[str, Any] | None = None
    for attempt in range(1, attempts + 1):
        through = rig.run_via_rtde(config, prepared, host=host)
        figures = ex.metrics(through.record, period)
        row: dict[str, Any] = {
            "attempt": attempt,
            "end": through.record.end,
            "force_control_s": figures["duration_s"],
            "safety_trips": figures["safety_trips"],
            "emulator_slips": through.slips,
            "scheduling": through.scheduling,
            "e0_mm": figures.get("e0_mm"),
            "prefix": prefix_comparison(direct_record, through.record),
        }
        runs.append(row)
        if through.record.end == direct_record.end == "contact":
            completed = {"attempt": attempt, "figures": figures}
            completed["verdicts"] = figure_verdicts(direct, figures)
            break
    return {
        "scenario": str(path),
        "attempts_allowed": attempts,
        "direct": direct,
        "through_rtde": runs,
        "completed": completed,
        "tolerance": TOLERANCE,
        "machine": {
            "kernel_preemption": kernel_preemption().model,
            "load_1min": round(os.getloadavg()[0], 2),
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m bench.compare_rtde``: print (and write) the report."""
    parser = argparse.ArgumentParser(prog="bench.compare_rtde", description=__doc__)
    parser.add_argument("scenario", type=Path, nargs="?", default=DEFAULT_SCENARIO)
    parser.add_argument("--attempts", type=int, default=3, help=f"1-{MAX_ATTEMPTS}")
    parser.add_argument("--host", default=HOST, help="the emulator's loopback address")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        report = measure(args.scenario, args.attempts, host=args.host)
    except CoilPilotError as exc:
        print(f"bench compare-rtde: {exc}")
        return 2
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
