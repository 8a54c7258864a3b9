"""bench/compare_rtde.py: its comparison arithmetic on records built here, and one short run
through a real emulator (127.0.0.20) with the real ur_rtde client: the report's shape.

No figure is asserted against a target: only that the report says what happened, consistently.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench import compare_rtde
from control.errors import InvalidInput
from sim import experiments as ex

HOST = "127.0.0.20"
SHORT = """
name = "short, in contact"
seed = 3
duration_s = 2
pipeline = "ground_truth"

[start]
mode = "in_contact"
offset_mm = 8

[force]
mode = "fixed"
newtons = 10
"""


def record(t: np.ndarray, e_m: np.ndarray, fc_n: np.ndarray) -> ex.Record:
    out = ex.Record(end="contact")
    out.t_s, out.e, out.contact_force = list(t), list(e_m), list(fc_n)
    out.e_n, out.e_p, out.theta, out.force = list(e_m), [0.0] * len(t), [0.0] * len(t), list(fc_n)
    out.torque_tool = [np.zeros(3)] * len(t)
    out.stage_m = [np.zeros(3)] * len(t)
    return out


def test_the_prefix_comparison_covers_the_time_both_runs_have() -> None:
    t = np.arange(0.0, 10.0, 0.002)
    direct = record(t, 0.010 * np.exp(-t), np.full_like(t, 5.0))
    short = t[t <= 4.0]  # cut off at 4 s, e 0.1 mm above the direct run's, F_c 0.5 N below
    through = record(short, 0.010 * np.exp(-short) + 1e-4, np.full_like(short, 4.5))
    prefix = compare_rtde.prefix_comparison(direct, through)
    assert prefix is not None
    assert prefix["window_s"] == pytest.approx(4.0, abs=0.002)
    assert prefix["e_max_diff_mm"] == pytest.approx(0.1, abs=1e-3)
    assert prefix["e_mean_diff_mm"] == pytest.approx(0.1, abs=1e-3)
    assert prefix["fc_max_diff_n"] == pytest.approx(0.5) == prefix["fc_mean_diff_n"]
    ends = prefix["e_end_mm"]
    assert ends["through_rtde"] - ends["direct"] == pytest.approx(0.1, abs=1e-3)
    assert compare_rtde.prefix_comparison(direct, ex.Record(end="fault")) is None


def test_figure_verdicts_apply_each_tolerance_and_compare_the_trip_kinds() -> None:
    direct = {"e0_mm": 13.0, "e_final_mm": 0.5, "t_to_3mm_s": 2.8, "t_above_20n_s": 3.5}
    direct |= {"fc_final_n": 4.8, "safety_trips": []}
    close = dict(direct, e_final_mm=1.4, t_to_3mm_s=4.2)  # 0.9 mm and 1.4 s: within
    verdicts = compare_rtde.figure_verdicts(direct, close)
    assert verdicts["all_within"] is True
    assert verdicts["e_final_mm"]["diff"] == pytest.approx(0.9)
    far = dict(direct, fc_final_n=6.4)  # 1.6 N against 1.5 N
    assert compare_rtde.figure_verdicts(direct, far)["fc_final_n"]["within"] is False
    assert compare_rtde.figure_verdicts(direct, far)["all_within"] is False
    never = dict(direct, t_to_3mm_s=None)  # one run never got under 3 mm
    assert compare_rtde.figure_verdicts(direct, never)["t_to_3mm_s"]["within"] is False
    tripped = dict(direct, safety_trips=[{"kind": "loop_overrun"}])
    result = compare_rtde.figure_verdicts(direct, tripped)
    assert result["safety_trips"] == {
        "direct": [],
        "through_rtde": ["loop_overrun"],
        "within": False,
    }


@pytest.mark.parametrize("attempts", [0, 21, True, 2.5])
def test_attempts_outside_the_range_are_refused_before_anything_runs(attempts: Any) -> None:
    with pytest.raises(InvalidInput, match="attempts must be"):
        compare_rtde.measure(compare_rtde.DEFAULT_SCENARIO, attempts)


def test_a_short_run_through_ur_rtde_is_reported_with_its_end_and_comparison(
    tmp_path: Path,
) -> None:
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    report = compare_rtde.measure(path, 1, host=HOST)
    assert report["direct"]["end"] == "contact" and report["direct"]["duration_s"] > 1.9
    (run,) = report["through_rtde"]
    assert run["attempt"] == 1 and run["end"]
    if run["end"] == "contact":
        assert report["completed"]["attempt"] == 1
        verdicts = report["completed"]["verdicts"]
        assert set(compare_rtde.TOLERANCE) < set(verdicts)
        assert isinstance(verdicts["all_within"], bool)
    else:  # only this machine's scheduling may cut it short (docs/ur-emulator.md): the
        # loop-overrun stop, or RTDE data that went stale (a reader thread descheduled > 50 ms)
        assert report["completed"] is None
        trips = {trip["kind"] for trip in run["safety_trips"]}
        stale = run["end"].startswith("robot readings unusable") and "no new data" in run["end"]
        assert trips == {"loop_overrun"} or (stale and not trips), run
    if run["force_control_s"] > 0:
        assert 0 < run["prefix"]["window_s"] <= run["force_control_s"] + 0.01
        assert run["prefix"]["e_max_diff_mm"] >= run["prefix"]["e_mean_diff_mm"] >= 0
    assert report["machine"]["kernel_preemption"]
