"""`coilpilot bench faults`: one real case end to end, the table, and bad names refused."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from bench import faults
from control.errors import InvalidInput

KEYS = {"fault", "reaction", "time_to_safe_s", "max_fc_n", "samples_lost", "safe"}


def test_a_protective_stop_case_runs_and_writes_the_json_and_the_table(tmp_path: Path) -> None:
    summary = faults.run(tmp_path, ["robot protective stop"])
    assert summary["faults"] == 1
    rows = json.loads((tmp_path / "faults.json").read_text())
    assert len(rows) == 1 and set(rows[0]) >= KEYS
    row = rows[0]
    assert row["safe"] is True and row["samples_lost"] == 0, row
    assert "protective stop" in row["reaction"] and row["final_state"] == "fault"
    assert 0.0 <= row["time_to_safe_s"] < 1.0
    table = (tmp_path / "faults.md").read_text()
    assert "| robot protective stop |" in table and "1 of 1 safe." in table


def test_the_table_marks_an_unsafe_row_and_lists_it() -> None:
    unsafe = faults.Row("x", "stop", "nothing", None, 50.0, 3, False, "in_contact")
    text = faults.table([unsafe])
    assert "| never | 50.0 | 3 | **no** |" in text and "Not safe: x." in text


def test_a_fault_that_could_not_be_injected_is_neither_safe_nor_unsafe() -> None:
    missed = faults.Row("y", "stop", "not injected: why", None, math.nan, 0, False, "none")
    missed = dataclasses.replace(missed, injected=False)
    text = faults.table([missed])
    assert "| never | n/a | 0 | not injected |" in text and "0 of 1 safe." in text
    assert "Not safe" not in text and "Not injected (the reaction column says why): y." in text


def test_every_case_of_the_issue_is_in_the_suite_once() -> None:
    names = list(faults.suite().runners)
    assert len(names) == len(set(names)) >= 17
    for needed in ("coil marker occluded 0.2 s", "head drift 1.5 mm/s for 60 s",
                   "robot protective stop", "head jump 15 mm (stage)",
                   "F/T bias drift 3 N over 10 s (reads less push)",
                   "disk full for the database"):  # fmt: skip
        assert needed in names


def test_an_unknown_fault_name_is_refused_with_the_known_ones(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match=r"known: .*robot protective stop"):
        faults.run(tmp_path, ["meteor strike"])
    assert not (tmp_path / "faults.json").exists()


def test_the_worker_sigkill_row_runs_through_the_ur_emulator_and_the_watchdog_stops_it() -> None:
    from bench import fault_rig

    (case,) = [c for c in fault_rig.CASES if "SIGKILL" in c.fault]
    row = fault_rig.run_case(case)
    if row.reaction.startswith("not injected"):
        # this VM's loop-overrun stops (docs/ur-emulator.md) ended every attempt first
        assert "control cycle took" in row.reaction, row
        pytest.skip(row.reaction)
    assert row.safe is True and row.samples_lost == 0, row
    assert "program STOPPED, coil at rest, worker gone" in row.reaction, row
    # the 10 Hz watchdog (100 ms), the brake and 0.1 s of rest, polled every 10 ms
    assert row.time_to_safe_s is not None and row.time_to_safe_s < 1.5, row


def test_the_database_locked_row_runs_on_a_whole_console_and_loses_nothing() -> None:
    from bench import fault_console

    (case,) = [c for c in fault_console.CASES if "database locked" in c.fault]
    row = fault_console.run_case(case)
    assert row.safe is True and row.samples_lost == 0, row
    assert row.reaction.startswith("lock held 3 s; session in_contact during it, then done")
    assert "0 missing" in row.reaction and row.final_state == "done", row
