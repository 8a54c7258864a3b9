"""``coilpilot experiment run`` and ``coilpilot bench twin`` from the command line.

(``coilpilot experiment paper`` is exercised through sim.paper in tests/sim/test_experiments.py;
running it again here would double CI's longest test.)
"""

from __future__ import annotations

import json

import pytest

from server.cli import main

SHORT = """
name = "short in-contact run"
seed = 2
duration_s = 1.5
pipeline = "ground_truth"

[start]
mode = "in_contact"
offset_mm = 6

[control]
k_p = 0

[force]
mode = "fixed"
newtons = 15
"""


def test_experiment_run_writes_metrics_and_plots(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    out = tmp_path / "out"
    assert main(["experiment", "run", str(scenario), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == json.loads(capsys.readouterr().out)
    assert metrics["end"] == "contact"
    assert metrics["duration_s"] == pytest.approx(1.5, abs=0.01)
    assert 4.0 < metrics["e0_mm"] < 8.5
    assert metrics["e_final_mm"] < metrics["e0_mm"]
    for name in ("short_force_error.png", "short_torque.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_a_malformed_scenario_is_an_error_naming_the_key(tmp_path, capsys):
    scenario = tmp_path / "bad.toml"
    scenario.write_text('[force]\nmode = "fixed"\nnewtons = 400\n')
    assert main(["experiment", "run", str(scenario), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "force.newtons" in err
    assert not (tmp_path / "o").exists()  # nothing half-written


def test_experiment_paper_needs_an_output_directory(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["experiment", "paper"])
    assert exit_info.value.code == 2
    assert "--out" in capsys.readouterr().err


def test_bench_twin_prints_the_issue_keys(tmp_path, capsys):
    out = tmp_path / "twin.json"
    assert main(["bench", "twin", "--no-paper", "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == report
    assert report["paper_wall_s"] is None
    for key in ("rtf", "rtf_in_process", "step_us_p50", "controller_us_p50"):
        assert report[key] > 0
    assert report["rtf"] == report["pipelined"]["rtf_contact"]
    assert report["rtf_in_process"] == report["in_process"]["rtf_contact"]
    assert report["pipelined"]["end"] == report["in_process"]["end"] == "contact"


def test_experiment_paper_allows_a_command_latency_of_0_or_1_only(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["experiment", "paper", "--out", str(tmp_path / "o"), "--command-latency", "2"])
    assert exit_info.value.code == 2
    assert "invalid choice: 2 (choose from 0, 1)" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
