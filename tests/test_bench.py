"""The benchmarks run and print the JSON figures they promise (no timing is asserted)."""

from __future__ import annotations

import json

from bench import calibration, control_step


def test_calibration_benchmark_prints_both_methods(capsys, tmp_path):
    out = tmp_path / "calibration.json"
    calibration.main(["--seeds", "2", "--poses", "8", "--out", str(out)])
    report = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == report
    for method in ("single_sample", "multi_pose"):
        assert set(report[method]["target_error_mm"]) == {"mean", "median", "p95"}
    assert report["config"]["seeds"] == 2


def test_control_step_benchmark_prints_percentiles(capsys):
    control_step.main(["--cycles", "200"])
    report = json.loads(capsys.readouterr().out)
    for piece in ("force_torque_step_with_validation", "safety_checks_contact_cycle"):
        assert set(report[piece]) == {"p50_us", "p99_us", "p999_us", "max_us"}
        assert 0 < report[piece]["p50_us"] <= report[piece]["max_us"]


def test_twin_benchmark_reaches_force_control_on_both_twins_and_prints_their_figures(capsys):
    from bench import twin

    twin.main(["--contact-s", "0.2"])
    both = json.loads(capsys.readouterr().out)
    assert set(both) == {"in_process", "pipelined"}
    for report in both.values():
        assert report["end"] == "contact"
        assert report["contact_cycles"] >= 90
        for key in ("rtf_contact", "twin_us_p50", "controller_us_p50", "rtf_run"):
            assert report[key] > 0


def test_loop_benchmark_runs_the_worker_and_prints_its_figures(capsys, tmp_path):
    from server import cli

    out = tmp_path / "loop.json"
    assert (
        cli.main(["bench", "loop", "--seconds", "3", "--baseline-s", "1", "--out", str(out)]) == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == report
    assert report["lost"] == 0 and report["cycles"] > 500
    assert report["phase_cycles"]["approach"] > 0  # the session really moved the robot
    for key in ("hz", "period_ms_p50", "compute_ms_p99", "compute_ms_p999", "cpu_percent"):
        assert report[key] > 0
    assert report["late_cycles_over_1ms"] >= 0
    assert report["baseline"]["seconds"] == 1


def test_loop_benchmark_refuses_a_bad_duration(capsys):
    import pytest

    from server import cli

    with pytest.raises(SystemExit):
        cli.main(["bench", "loop", "--seconds", "0.5"])
    assert "must be in [2, 3600]" in capsys.readouterr().err


def test_record_benchmark_stores_every_sample_and_prints_its_figures(capsys, tmp_path):
    from server import cli

    out = tmp_path / "record.json"
    assert cli.main(["bench", "record", "--seconds", "3", "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == report
    assert report["samples_expected"] > 500
    assert report["samples_stored"] == report["samples_expected"]
    assert report["lost_samples"] == 0 and report["sequence_gaps"] == 0
    assert report["mb_per_30min"] > 0 and report["overview_30min_ms"] is None
