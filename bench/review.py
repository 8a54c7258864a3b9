"""How fast a long recorded session opens in review, in a real browser, as JSON (not a test).

Builds a synthetic recorded session of ``--minutes`` (500 Hz rows in contact, with the noise
of the twin's sensors: the rows of docs/storage.md's measurement command) in a fresh SQLite
file, written chunk by chunk as the recorder writes them, starts the real console on it
(:class:`bench.console.ConsoleProcess`, on the twin), and opens its review page
(``#/review/<id>``) ``--opens`` times in Debian's Chromium, headless, each time in a new tab
of one logged-in browser context. It reports, per open:

* ``open_ms``: from the start of the navigation to the overview plots drawn (the page sets
  the performance mark ``coilpilot:overview-drawn`` in the frame after uPlot drew them);
* ``overview_request_ms``: the ``GET .../overview`` request alone (Resource Timing);
* ``report_ms``: the page's last request, ``GET .../report`` (the summary figures computed
  from every row), alone; the bench waits for it before the next open, so every open starts
  with the server idle;

with their p50 and max, the rows and chunks stored, and how long building the session took.
The first open loads the page's modules into the cache; the others find them there.

Run: ``.venv/bin/python -m bench.review [--minutes 30] [--opens 5] [--out FILE]`` or
``coilpilot bench review``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
from playwright.sync_api import sync_playwright
from sqlmodel import Session

from bench.console import ConsoleProcess
from bench.report import emit
from control.errors import CoilPilotError
from control.telemetry import TELEMETRY_DTYPE, Flag
from server.auth import add_user
from server.db import telemetry
from server.db.engine import make_engine, migrate
from server.db.models import Subject, TreatmentSession, User, utc_now

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
RATE_HZ = 500
CHUNK_ROWS = 500
ADMIN_PASSWORD = "the review bench's admin password"
DRAWN_MARK = "coilpilot:overview-drawn"
OPEN_TIMEOUT_MS = 60_000
REPORT_TIMEOUT_MS = 300_000
"""The report of a long session takes seconds (more on a loaded machine)."""
STOP_TIMEOUT_S = 120.0


def main(argv: list[str] | None = None) -> None:
    """Build the session, open it ``--opens`` times, print (and optionally write) the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="session length [min]")
    parser.add_argument("--opens", type=int, default=5, help="times the page is opened")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if not 0.05 <= args.minutes <= 240.0:
        parser.error("--minutes must be in [0.05, 240]")
    if not 1 <= args.opens <= 100:
        parser.error("--opens must be in [1, 100]")
    emit(measure(args.minutes, args.opens), args.out)


def synthetic_rows(first: int, n: int, rng: np.random.Generator) -> npt.NDArray[np.void]:
    """``n`` telemetry rows from sequence number ``first``: in contact, in force control, with
    the twin's noise (F/T 0.5 N and 0.02 N·m, Polaris 0.12 mm at 60 Hz), as docs/storage.md's
    measurement command makes them."""
    r = np.zeros(n, TELEMETRY_DTYPE)
    seq = np.arange(first, first + n)
    r["seq"] = r["cycle"] = seq
    r["t_s"] = 1000.0 + seq / RATE_HZ + rng.normal(0, 5e-6, n)
    r["mono_s"] = 86_400.0 + seq / RATE_HZ + rng.normal(0, 5e-5, n)
    r["session_state"], r["phase"] = 7, 3
    r["flags"] = int(Flag.HEAD_VISIBLE | Flag.COIL_VISIBLE | Flag.IN_CONTACT | Flag.FORCE_MODE
                     | Flag.COMPENSATION_ON | Flag.ROBOT_CAN_MOVE | Flag.SERVER_ALIVE)  # fmt: skip
    frame = seq * 60 // RATE_HZ  # 60 Hz tracker frames
    new = np.r_[True, frame[1:] != frame[:-1]]
    index = np.cumsum(new) - 1
    r["tracker_frame"] = frame
    pose = np.array([0.42, -0.11, 0.31, 2.9, 1.1, 0.05])
    r["tcp_pose"] = pose + rng.normal(0, 2e-5, (n, 6))
    r["tcp_pose"][:, 2] += 1e-3 * np.sin(np.pi / 2 * r["t_s"])  # breathing
    for name, p in (("coil_marker", [0.1, 0.02, -1.5]), ("head_marker", [0.05, 0.0, -1.45])):
        q = np.array([0.7, 0.1, 0.7, 0.1]) + rng.normal(0, 1e-4, (index[-1] + 1, 4))
        m = np.c_[p + rng.normal(0, 1.2e-4, (len(q), 3)), q / np.linalg.norm(q, axis=1)[:, None]]
        r[name] = m[index]
    r["target_pose"] = (pose + rng.normal(0, 3e-5, (index[-1] + 1, 6)))[index]
    r["wrench_cmd"] = np.array([0, 0, 5.0, 0, 0, 0]) + rng.normal(0, 0.05, (n, 6))
    r["wrench_meas"] = (
        np.array([0.3, -0.2, -5.0, 0.01, 0.02, 0.0])
        + np.c_[rng.normal(0, 0.5, (n, 3)), rng.normal(0, 0.02, (n, 3))]
    )
    r["e_m"], r["e_n_m"] = np.abs(rng.normal(1e-3, 2e-4, n)), rng.normal(0, 1e-4, n)
    r["e_p_m"] = np.abs(rng.normal(8e-4, 2e-4, n))
    r["theta_rad"] = np.abs(rng.normal(0.02, 0.005, n))
    r["force_cmd_n"], r["force_meas_n"] = 5.0, 5.0 + rng.normal(0, 0.5, n)
    r["tau_over_fc_m"] = np.abs(rng.normal(0.004, 0.001, n))
    r["cycle_s"] = 0.002 + rng.normal(0, 2e-6, n)
    r["compute_s"] = 2e-4 + np.abs(rng.normal(0, 2e-5, n))
    r["late_s"] = np.maximum(r["cycle_s"] - 0.002, 0)
    r["tracker_to_command_s"] = np.where(new, 0.004 + rng.normal(0, 5e-4, n), np.nan)
    return r


def build_session(url: str, minutes: float) -> tuple[int, int, int]:
    """A finished session of ``minutes`` of rows in the database at ``url`` (migrated here);
    its id, the rows and the chunks written."""
    total = round(minutes * 60 * RATE_HZ)
    migrate(url)
    engine = make_engine(url)
    rng = np.random.default_rng(0)
    try:
        admin = add_user(engine, "admin", "admin", ADMIN_PASSWORD)  # the console's first user
        with Session(engine) as db:
            user = User(name="bench", role="operator")
            db.add(user)
            db.flush()
            subject = Subject(code="BENCH-REVIEW", created_by=_id(admin.id))
            db.add(subject)
            db.flush()
            ended = utc_now()
            treatment = TreatmentSession(
                subject_id=_id(subject.id), operator_id=_id(user.id), state="done",
                outcome="completed", started_at=ended - timedelta(minutes=minutes),
                ended_at=ended, first_seq=0, last_seq=total - 1,
            )  # fmt: skip
            db.add(treatment)
            db.commit()
            treatment_id = _id(treatment.id)
        chunks = 0
        for first in range(0, total, CHUNK_ROWS):
            with Session(engine) as db:  # one transaction per chunk, as the recorder writes
                telemetry.write_chunk(
                    db, treatment_id, synthetic_rows(first, min(CHUNK_ROWS, total - first), rng)
                )
                db.commit()
            chunks += 1
    finally:
        engine.dispose()
    return treatment_id, total, chunks


def _id(value: int | None) -> int:
    if value is None:
        raise CoilPilotError("a stored row got no id")
    return value


def _summary(values: list[float]) -> dict[str, Any]:
    return {
        "each": [round(v, 1) for v in values],
        "p50": round(statistics.median(values), 1),
        "max": round(max(values), 1),
    }


def open_times(base_url: str, token: str, treatment_id: int, opens: int) -> list[dict[str, float]]:
    """Open ``#/review/<id>`` ``opens`` times; per open the drawn time and the overview
    request's time [ms]."""
    results: list[dict[str, float]] = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True
        )
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 800})
            context.add_init_script(f"sessionStorage.setItem('coilpilot.token', {token!r});")
            for _ in range(opens):
                page = context.new_page()
                page.goto(f"{base_url}/#/review/{treatment_id}")
                page.wait_for_selector(
                    '[data-testid="overview"][data-drawn="true"]', timeout=OPEN_TIMEOUT_MS
                )
                page.wait_for_selector('[data-testid="report"]', timeout=REPORT_TIMEOUT_MS)
                figures = page.evaluate(
                    """(mark) => {
                        const drawn = performance.getEntriesByName(mark)[0].startTime;
                        const took = (part) => {
                            const e = performance.getEntriesByType("resource")
                                .find((entry) => entry.name.includes(part));
                            return e.responseEnd - e.startTime;
                        };
                        return { open_ms: drawn, overview_request_ms: took("/overview"),
                                 report_ms: took("/report") };
                    }""",
                    DRAWN_MARK,
                )
                results.append({k: float(v) for k, v in figures.items()})
                page.close()
            context.close()
        finally:
            browser.close()
    return results


def measure(minutes: float, opens: int) -> dict[str, Any]:
    """Build, serve and open the session (module docstring); the figures."""
    with tempfile.TemporaryDirectory(prefix="coilpilot-bench-review-") as tmp:
        data_dir = Path(tmp) / "console"
        data_dir.mkdir()
        started = time.perf_counter()
        treatment_id, rows, chunks = build_session(
            f"sqlite:///{data_dir / 'coilpilot.db'}", minutes
        )
        build_s = time.perf_counter() - started
        console = ConsoleProcess(data_dir, admin_password=ADMIN_PASSWORD)
        console.start()
        try:
            login = httpx.post(
                f"{console.url}/api/v1/auth/login",
                json={"name": "admin", "password": ADMIN_PASSWORD},
                timeout=10.0,
                trust_env=False,
            )
            login.raise_for_status()
            results = open_times(console.url, login.json()["token"], treatment_id, opens)
        finally:
            console.stop(timeout_s=STOP_TIMEOUT_S)
    return {
        "session_minutes": minutes,
        "rows": rows,
        "chunks": chunks,
        "build_s": round(build_s, 1),
        "opens": opens,
        "open_ms": _summary([r["open_ms"] for r in results]),
        "overview_request_ms": _summary([r["overview_request_ms"] for r in results]),
        "report_ms": _summary([r["report_ms"] for r in results]),
        "what": "open_ms: navigation start to the overview plots drawn (performance mark "
        f"{DRAWN_MARK}); the first open loads the page's modules",
    }


if __name__ == "__main__":
    main()
