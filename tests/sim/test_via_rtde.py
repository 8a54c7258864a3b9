"""A short scenario through ur_rtde (``experiment run --via-rtde``) against the direct twin.

The same ExperimentConfig runs twice: on the in-process twin (sim.experiments.run) and through
our URRobot (real ur_rtde 1.6.5) and OpenIGTLinkTracker against an emulator process on
127.0.0.12 (sim.ur_emulator.rig.run_via_rtde), paced to the wall clock (≈ 10 s). Tolerances
are generous (the two runs draw different noise and the rtde run's timing is the machine's);
nothing is timed.

The supervisor's loop-overrun check (a cycle over 6 ms, SAFETY.md req 7) often stops the
rtde run early, on an idle machine too (seen 6.7 ms; open, docs/ur-emulator.md); that trip,
and only that one, is then accepted, and the figures over the full duration are compared
only when the run completed (else that test is skipped with the trip named).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from control.errors import InvalidInput
from sim import experiments as ex
from sim.twin import TwinParams
from sim.ur_emulator import rig

HOST = "127.0.0.12"
CONFIG = ex.ExperimentConfig(
    twin=TwinParams(seed=3),
    start=ex.InContactStart(offset_m=0.008),
    pipeline="ground_truth",
    duration_s=6.0,
)
"""In contact 8 mm off F3, the default force schedule, 6 s of force control."""
E0_TOLERANCE_MM = 1.5
E_FINAL_TOLERANCE_MM = 2.0
FC_FINAL_TOLERANCE_N = 3.0
Runs = tuple[ex.Record, rig.RTDERun]


@pytest.fixture(scope="module")
def runs() -> Iterator[Runs]:
    prepared = ex.prepare(CONFIG)
    direct = ex.run(CONFIG, prepared)
    through = rig.run_via_rtde(CONFIG, prepared, host=HOST)
    yield direct, through


def test_the_rtde_run_reaches_contact_and_only_a_loop_overrun_may_cut_it_short(
    runs: Runs,
) -> None:
    direct, through = runs
    assert direct.t_force_control_s is not None and direct.end == "contact"
    record = through.record
    if record.t_force_control_s is None:
        # Open (docs/ur-emulator.md): the ur_rtde path can stop before force control, the
        # robot's program stopped; a safe end, named, never a crash.
        assert "program not running" in record.end or "control cycle" in record.end, record.end
        pytest.skip(f"the rtde run stopped before force control (open): {record.end}")
    assert len(record.t_s) > 0
    kinds = {kind for _, _, kind, _ in record.safety}
    if record.end != "contact":
        assert kinds == {"loop_overrun"}, f"run ended with {record.end!r}, trips {kinds}"


def test_the_rtde_run_starts_from_the_same_error_and_ends_within_tolerance_of_the_direct(
    runs: Runs,
) -> None:
    direct, through = runs
    if through.record.t_force_control_s is None:
        pytest.skip(f"the rtde run stopped before force control (open): {through.record.end}")
    d, r = ex.metrics(direct), ex.metrics(through.record)
    assert r["e0_mm"] == pytest.approx(d["e0_mm"], abs=E0_TOLERANCE_MM)
    if through.record.end != "contact":
        pytest.skip(
            f"rtde run cut short by a loop overrun (open, docs/ur-emulator.md): "
            f"{through.record.end}"
        )
    assert r["duration_s"] == pytest.approx(d["duration_s"], abs=0.25)  # paced: a few late cycles
    assert r["e_final_mm"] == pytest.approx(d["e_final_mm"], abs=E_FINAL_TOLERANCE_MM)
    assert r["fc_final_n"] == pytest.approx(d["fc_final_n"], abs=FC_FINAL_TOLERANCE_N)
    assert r["safety_trips"] == []


def test_the_rtde_run_reports_its_scheduling_and_slips(runs: Runs) -> None:
    _, through = runs
    assert through.slips >= 0
    assert "loop" in through.scheduling


def test_a_stage_move_is_refused_through_rtde_before_anything_starts() -> None:
    config = ex.ExperimentConfig(stage=ex.StageMove(start_s=1.0), duration_s=5.0)
    with pytest.raises(InvalidInput, match="head-stage moves"):
        rig.run_via_rtde(config, host=HOST)


def test_a_realtime_priority_outside_1_to_99_is_refused() -> None:
    with pytest.raises(InvalidInput, match="1-99"), rig.realtime(0):
        pass
