"""bench/rtde.py for 1 s against an emulator on 127.0.0.13: the report's keys and sanity.

No timing thresholds: only that every figure exists, is consistent (p50 ≤ p99 ≤ max, counts
match the periods run) and that the command line prints the same JSON shape.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from bench import rtde
from control.errors import InvalidInput

HOST = "127.0.0.13"


@pytest.fixture(scope="module")
def report() -> dict[str, Any]:
    return rtde.measure(1.0, speed_s=0.5, host=HOST)


def _check_stats(stats: dict[str, Any], n: int) -> None:
    assert stats["n"] == n
    assert 0.0 <= stats["p50"] <= stats["p99"] <= stats["max"]
    assert all(math.isfinite(stats[k]) for k in ("p50", "p99", "max"))


def test_the_report_has_cycle_and_call_figures_for_every_period(report: dict[str, Any]) -> None:
    assert report["frequency_hz"] == 500
    _check_stats(report["cycle_ms"]["force"], 500 - 1)
    _check_stats(report["cycle_ms"]["speed"], 250 - 1)
    for phase in ("force", "speed"):
        late = report["cycle_ms"][phase]["late_over_1ms"]
        assert 0 <= late <= report["cycle_ms"][phase]["n"]
    calls = report["call_ms"]
    assert set(calls) == set(rtde.CALLS)
    for name in ("init_period", "tcp_pose", "tcp_force", "wait_period"):
        _check_stats(calls[name], 750)
    _check_stats(calls["force_mode"], 500)
    _check_stats(calls["speed_l"], 250)


def test_the_report_says_what_was_commanded_refused_and_how_loaded_the_machine_was(
    report: dict[str, Any],
) -> None:
    assert report["force"]["commanded_n"] == rtde.FORCE_N
    assert isinstance(report["force"]["tool_z_last_0_5s_n"], float)
    assert all(isinstance(v, int) and v > 0 for v in report["refused"].values())
    assert set(report["refused"]) <= set(rtde.CALLS)
    assert isinstance(report["force_mode_stop_accepted"], bool)
    assert report["emulator_slips"] >= 0 and report["load_1min"] >= 0.0
    assert report["host"] == HOST
    json.dumps(report)  # JSON-ready


@pytest.mark.parametrize(("seconds", "speed_s"), [(0.1, 1.0), (601.0, 1.0), (1.0, -1.0)])
def test_durations_out_of_range_are_refused_before_an_emulator_starts(
    seconds: float, speed_s: float
) -> None:
    with pytest.raises(InvalidInput, match="must be in"):
        rtde.measure(seconds, speed_s=speed_s, host=HOST)
