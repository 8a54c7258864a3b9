"""The experiment runner on the twin and the paper's experiments (issue 3 items 5 and 7).

The ``--quick`` paper run is the acceptance test the issue asks for: E3's two figures and
E1's ordering, through the full pipeline (calibration and registration through the twin).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from control import controller as ctl
from control.contact import ForceTorqueParams
from control.force import FixedForce, TorqueParams
from control.tracker.protocol import ToolStatus
from sim import experiments as ex
from sim import paper
from sim.twin import Twin, TwinParams
from sim.ur_params import URControllerParams

REQUIRED = {
    "e0_mm",
    "e_final_mm",
    "en_final_mm",
    "ep_final_mm",
    "t_to_5mm_s",
    "t_to_3mm_s",
    "e_at_10s_mm",
    "t_above_20n_s",
    "fc_final_n",
    "fc_std_final_n",
    "max_fc_n",
    "tau_over_fc_mm_after_20s",
    "safety_trips",
    "duration_s",
}
E5_EXTRA = {
    "contact_kept_fraction",
    "min_fc_during_move_n",
    "t_to_3mm_after_retarget_s",
    "e_after_move_final_mm",
}


@pytest.fixture(scope="module")
def quick_paper() -> paper.PaperResult:
    return paper.run_paper(paper.PaperConfig.of(quick=True, seed=0))


def _paper_twins_ur(config: paper.PaperConfig) -> list[URControllerParams]:
    return [case.twin.ur for runs in paper.runs(config).values() for case in runs.values()]


def test_a_paper_run_with_command_latency_sets_it_in_every_twin_and_only_then():
    late = _paper_twins_ur(paper.PaperConfig.of(quick=True, seed=0, command_latency_periods=1))
    assert len(late) == 14
    assert {ur.command_latency_periods for ur in late} == {1}
    assert set(_paper_twins_ur(paper.PaperConfig())) == {URControllerParams()}


def test_quick_paper_reproduces_e3_figures_and_e1_ordering(quick_paper):
    results = quick_paper.results
    assert results["E3"]["e_final_mm"] < 3.0
    assert results["E3"]["t_above_20n_s"] < 10.0
    assert results["E1"]["hybrid"]["e_final_mm"] < results["E1"]["force_only"]["e_final_mm"]


def test_quick_paper_results_have_the_issue_layout(quick_paper):
    results = quick_paper.results
    assert set(results["E1"]) == {"hybrid", "force_only"}
    assert set(results["E2"]) == {"5", "10", "20", "30", "40"}
    assert set(results["E4"]) == {"0", "1", "2", "4", "4.5"}
    runs = [*results["E1"].values(), *results["E2"].values(), results["E3"]]
    runs += [*results["E4"].values(), results["E5"]]
    for m in runs:
        assert set(m) >= REQUIRED, REQUIRED - set(m)
    assert set(results["E5"]) >= E5_EXTRA
    # The preparation really went through the twin's tracker and stylus.
    prep = results["meta"]["preparation"]
    assert prep["pipeline"] == "full" and prep["calibration_poses"] == 15
    assert 0.0 < prep["calibration_error_at_target_mm"] < 1.0
    assert 0.0 < prep["target_error_mm"] < 3.0


def test_the_safety_layer_runs_in_the_paper_runs_and_its_trips_are_reported(quick_paper):
    e2 = quick_paper.results["E2"]
    # 40 N fixed exceeds SAFETY.md's budget of 10 s above 20 N only after 10 s: the quick
    # run (12 s) must show the trip and stop there, not silently run on.
    trips = {t["kind"] for t in e2["40"]["safety_trips"]}
    assert "high_force_time" in trips, e2["40"]["safety_trips"]
    assert e2["40"]["duration_s"] == pytest.approx(10.0, abs=0.1)
    # The statements table judges what it can and says "not assessed" where it cannot.
    rows = quick_paper.results["statements"]
    assert {r["experiment"] for r in rows} == {"E1", "E2", "E3", "E4", "E5"}
    after_20s = [r for r in rows if "after 20 s" in r["statement"]]
    assert after_20s and all(r["holds"] is None for r in after_20s)


def test_paper_outputs_are_written(quick_paper, tmp_path):
    written = paper.write_outputs(quick_paper, tmp_path)
    names = {p.name for p in written}
    assert {"results.json", "report.md", "fig11_e1.png", "fig17_e5.png"} <= names
    loaded = json.loads((tmp_path / "results.json").read_text())
    assert loaded["E3"]["e_final_mm"] == quick_paper.results["E3"]["e_final_mm"]
    for name in names - {"results.json", "report.md"}:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tmp_path / "report.md").read_text()
    assert "| E3 | e converges under 3 mm |" in report
    assert "**holds**" in report or "**does not hold**" in report


def _short(seed: int, **kwargs: object) -> ex.ExperimentConfig:
    params = ctl.ControllerParams(
        force=ForceTorqueParams(profile=FixedForce(10.0), torque=TorqueParams(0.0))
    )
    base = ex.ExperimentConfig(
        twin=TwinParams(seed=seed),
        start=ex.InContactStart(offset_m=0.008),
        controller=params,
        duration_s=1.0,
        pipeline="ground_truth",
    )
    return ex.ExperimentConfig(**{**base.__dict__, **kwargs})


@pytest.fixture(scope="module")
def in_contact_run():
    config = _short(3)
    return config, ex.run(config)


def test_a_run_started_in_contact_zeroes_then_corrects_the_offset(in_contact_run):
    _, record = in_contact_run
    events = [e for _, e in record.events]
    assert "F/T sensor zeroed 5 mm off the head" in events
    assert "force control started" in events
    s = record.arrays()
    assert len(s["t_s"]) == 500  # 1 s of 2 ms cycles
    # Placed 8 mm from the target along the scalp: e0 is about that, and the law reduces it.
    assert 0.006 < s["e"][0] < 0.011
    assert s["e"][-50:].mean() < s["e"][0] - 0.002


def test_runs_are_deterministic_for_a_seed_and_differ_between_seeds(in_contact_run):
    config, record = in_contact_run
    again = ex.run(config)
    assert np.array_equal(again.arrays()["e"], record.arrays()["e"])
    assert ex.metrics(again) == ex.metrics(record)
    other = ex.run(_short(4))
    assert not np.array_equal(other.arrays()["contact_force"], record.arrays()["contact_force"])


def test_branches_from_one_approach_are_identical_and_independent():
    config = _short(5, duration_s=0.4)
    prepared = ex.prepare(config)
    branch = ex.approach_to_contact(config, prepared)
    first, second = ex.run_from(branch, config), ex.run_from(branch, config)
    assert np.array_equal(first.arrays()["e"], second.arrays()["e"])
    stronger = ex.run_from(
        branch,
        ex.ExperimentConfig(
            **{
                **config.__dict__,
                "controller": ctl.ControllerParams(
                    force=ForceTorqueParams(profile=FixedForce(30.0), torque=TorqueParams(0.0))
                ),
            }
        ),
    )
    assert stronger.arrays()["force"][0] == pytest.approx(30.0)
    assert first.arrays()["force"][0] == pytest.approx(10.0)


def test_held_head_tracker_freezes_only_the_headband():
    twin = Twin()
    twin.run_periods(20)
    held = ex.HeldHeadTracker(twin.tracker)
    held.hold()
    before = held.latest_frame().tool("head").T_cam_tool.copy()
    twin.set_stage_motion(lambda t: np.array([0.005, 0.0, 0.0]))
    twin.run_periods(30)
    frame = held.latest_frame()
    assert np.array_equal(frame.tool("head").T_cam_tool, before)
    moved = twin.tracker.latest_frame().tool("head").T_cam_tool
    assert np.linalg.norm(moved[:3, 3] - before[:3, 3]) > 0.004
    assert frame.tool("coil").status is ToolStatus.OK


def test_stage_move_profile_is_a_straight_ramp():
    move = ex.StageMove(start_s=2.0, displacement_m=(0.006, 0.008, 0.0), speed_mps=0.001)
    assert move.duration_s == pytest.approx(10.0)
    offset = move.profile(100.0)
    assert np.allclose(offset(101.0), 0.0)
    assert np.allclose(offset(107.0), [0.003, 0.004, 0.0])
    assert np.allclose(offset(200.0), [0.006, 0.008, 0.0])


def test_metrics_of_a_known_record():
    record = ex.Record()
    record.t_force_control_s = 0.0
    for i in range(6000):  # 12 s: e falls linearly from 12 mm to 0 at 12 s
        t = i * 0.002
        record.t_s.append(t)
        record.e.append(0.012 * (1 - t / 12.0))
        record.e_n.append(0.0)
        record.e_p.append(0.012 * (1 - t / 12.0))
        record.theta.append(math.pi / 2)
        record.force.append(40.0 if t < 3.0 else 5.0)
        record.contact_force.append(10.0)
        record.torque_tool.append(np.array([0.02, 0.0, 0.0]))
        record.stage_m.append(np.zeros(3))
    m = ex.metrics(record)
    assert m["e0_mm"] == pytest.approx(12.0)
    assert m["t_to_5mm_s"] == pytest.approx(7.0, abs=0.003)
    assert m["t_to_3mm_s"] == pytest.approx(9.0, abs=0.003)
    assert m["e_at_10s_mm"] == pytest.approx(2.0, abs=0.003)
    assert m["t_above_20n_s"] == pytest.approx(3.0, abs=0.003)
    assert m["e_final_mm"] == pytest.approx(1.0, abs=0.01)  # mean over 10-12 s
    assert m["tau_over_fc_mm_after_20s"] is None  # shorter than 20 s
    assert m["duration_s"] == pytest.approx(12.0)
    ratio = ex.torque_ratio_series(record.arrays(), 0.002)
    assert ratio[-1] == pytest.approx(0.002)  # 0.02 N·m over 10 N: 2 mm


def test_bad_experiment_configs_are_refused_with_the_allowed_range():
    from control.errors import InvalidInput

    with pytest.raises(InvalidInput, match="duration_s"):
        ex.ExperimentConfig(duration_s=0.0)
    with pytest.raises(InvalidInput, match="offset_m"):
        ex.InContactStart(offset_m=0.1)
    with pytest.raises(InvalidInput, match="manual"):
        ex.TargetSpec(kind="manual")
    with pytest.raises(InvalidInput, match="pipeline"):
        ex.ExperimentConfig(pipeline="magic")  # type: ignore[arg-type]
