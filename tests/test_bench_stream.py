"""The live-stream bench over a real console: a short run prints every figure it promises with
sane values (no timing is asserted), the cycle counts follow bench.loop's definition, and a
console that cannot start says why."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from bench import stream
from bench.console import ConsoleError, ConsoleProcess
from control.errors import InvalidInput
from control.telemetry import Flag

KEYS = {
    "clients", "seconds", "live_rate_hz", "rate_hz_min", "rate_hz_p50", "messages",
    "latency_ms_p50", "latency_ms_p99", "latency_ms_max", "dropped", "server_coalesced_max",
    "session_state", "session_states_seen", "in_contact_throughout", "cycles", "cycles_missing",
    "late_cycles_over_1ms", "cycles_after_blocking_commands", "late_ms_max",
    "late_cycles_source", "baseline", "client_loop_lag_ms_p99", "client_loop_lag_ms_max",
    "client_cpu_percent", "rest_requests", "rest_errors", "rest_latency_ms_p50",
    "rest_latency_ms_p99", "rest_latency_ms_max",
}  # fmt: skip


def test_a_short_stream_run_prints_every_figure_with_sane_values(capsys, tmp_path):
    out = tmp_path / "stream.json"
    stream.main(
        ["--clients", "2", "--seconds", "3", "--baseline-s", "1", "--rest-rps", "20",
         "--out", str(out)]
    )  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == report
    assert set(report) >= KEYS, KEYS - set(report)
    assert report["clients"] == 2 and report["seconds"] == 3 and report["live_rate_hz"] == 30
    assert report["dropped"] == 0 and report["disconnect_reasons"] == []
    assert report["session_state"] == "in_contact" and report["in_contact_throughout"]
    assert 0 < report["rate_hz_min"] <= report["rate_hz_p50"] <= report["live_rate_hz"] * 1.1
    assert report["messages"] > 0
    assert 0 < report["latency_ms_p50"] <= report["latency_ms_p99"] <= report["latency_ms_max"]
    # the window spans ~3 s of 500 Hz cycles, every one of them stored
    assert 1000 < report["cycles"] < 2000 and report["cycles_missing"] == 0
    assert 0 <= report["late_cycles_over_1ms"] <= report["cycles"]
    assert report["late_cycles_source"] in {"export", "database"}
    assert report["baseline"]["seconds"] == 1 and report["baseline"]["cycles"] > 400
    assert report["client_loop_lag_ms_max"] >= 0 and report["client_cpu_percent"] > 0
    # the REST load ran alongside: every request answered, none refused
    assert report["rest_rps"] == 20 and report["rest_requests"] >= 30
    assert report["rest_errors"] == []
    assert 0 < report["rest_latency_ms_p50"] <= report["rest_latency_ms_p99"]


def test_late_cycles_leave_out_the_cycle_after_a_blocking_command_and_count_gaps():
    seq = np.array([10, 11, 12, 13, 15, 16])
    late_s = np.array([0.0, 0.012, 0.0, 0.002, 0.0, 0.0005])
    flags = np.array([Flag.BLOCKING, 0, 0, Flag.BLOCKING, 0, 0])
    figures = stream.cycle_figures(seq, late_s, flags)
    # seq 11 follows a blocking command (late by design); seq 13 is late; seq 15 follows a
    # gap, not the blocking seq 13
    assert figures == {
        "cycles": 6,
        "cycles_missing": 1,
        "late_cycles_over_1ms": 1,
        "cycles_after_blocking_commands": 1,
        "late_ms_max": 12.0,
    }
    empty = stream.cycle_figures(np.array([], dtype=int), np.array([]), np.array([], dtype=int))
    assert empty["cycles"] == 0 and empty["late_ms_max"] is None


@pytest.mark.parametrize(
    ("arguments", "match"),
    [
        ({"clients": 0, "seconds": 3.0}, "clients"),
        ({"clients": 2, "seconds": 0.5}, "seconds"),
        ({"clients": 2, "seconds": 3.0, "live_rate_hz": 90.0}, "live_rate_hz"),
        ({"clients": 2, "seconds": 3.0, "rest_rps": -1.0}, "rest_rps"),
    ],
)
def test_the_bench_refuses_parameters_out_of_range_before_starting_anything(arguments, match):
    with pytest.raises(InvalidInput, match=match):
        stream.run(**arguments)


def test_a_console_that_cannot_listen_fails_with_the_servers_own_message(tmp_path):
    console = ConsoleProcess(tmp_path, admin_password="a long enough secret")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", console.port))
        taken.listen()
        with pytest.raises(ConsoleError, match="exited with code") as failed:
            console.start()
    assert "address already in use" in str(failed.value).lower()
    assert console.stop() is not None  # it ended by itself; stop only reports its code
