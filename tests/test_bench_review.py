"""bench.review end to end with a short session: a real console, a real browser, the JSON
figures well formed (no assertion on how fast: that is what the bench reports). The bench
runs in a subprocess, as ``python -m bench.review``: Playwright's sync API refuses to start
in a process where another test's browser still runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench import review

CHROMIUM = Path(review.CHROMIUM)


def test_the_review_bench_opens_a_short_session_and_reports_every_open(tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is not installed: apt-get install chromium (.ci/run does)")
    out = tmp_path / "review.json"
    run = subprocess.run(
        [sys.executable, "-m", "bench.review", "--minutes", "0.1", "--opens", "2", "--out",
         str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    printed = json.loads(run.stdout)
    assert json.loads(out.read_text()) == printed
    assert printed["rows"] == 3000 and printed["chunks"] == 6  # 6 s at 500 Hz, 500-row chunks
    assert printed["opens"] == 2
    for key in ("open_ms", "overview_request_ms", "report_ms"):
        figures = printed[key]
        assert len(figures["each"]) == 2 and all(v > 0 for v in figures["each"]), figures
        assert figures["max"] == max(figures["each"])
        assert min(figures["each"]) <= figures["p50"] <= figures["max"]
    assert printed["overview_request_ms"]["max"] <= printed["open_ms"]["max"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--minutes", "0"], "--minutes must be"), (["--opens", "0"], "--opens must be")],
)
def test_the_review_bench_refuses_a_bad_length_or_count(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        review.main(argv)
    assert message in capsys.readouterr().err
