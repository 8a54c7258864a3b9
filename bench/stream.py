"""The live stream under load, over a real console, as JSON (not a timed test).

Starts ``coilpilot serve`` on the twin in a subprocess (bench.console) with a fresh data
directory, drives a treatment session into contact over REST, then opens ``--clients``
websockets on ``/ws/live`` in ONE asyncio loop in this process and reads them for
``--seconds``. Reports:

* ``clients``, ``seconds``, ``live_rate_hz`` (the server's configured stream rate);
* ``rate_hz_min`` / ``rate_hz_p50``: telemetry messages per second per client (the lowest,
  the median client), counting the rows made in the window and received before its end
  (what sat in a socket from before the window is left out);
* ``latency_ms_p50`` / ``_p99`` / ``_max``: this process's ``time.monotonic()`` when a
  telemetry message arrived minus the worker's ``mono_s`` of its row (one monotonic clock
  for every process on the machine), over every client's messages;
* ``dropped``: clients disconnected before the end; ``server_coalesced_max``: the most
  telemetry messages the server replaced in one client's slot before sending (latest value
  wins: a client that keeps up has 0);
* ``session_state`` (REST, after the window) and ``session_states_seen`` (in the messages):
  the coil must be in contact throughout (``in_contact_throughout``);
* ``cycles``, ``cycles_missing`` and ``late_cycles_over_1ms``: the worker's cycles in the
  streaming window (from the first to the last ``t_s`` received) as the recorder stored them,
  late ones started more than 1 ms after their slot, not counting the cycles after a
  blocking command (bench.loop's definition; counted apart in
  ``cycles_after_blocking_commands``), and ``late_ms_max``. ``late_cycles_source`` says where
  they were read: ``export`` (``GET /api/v1/sessions/{id}/telemetry``) or ``database`` (the
  console's SQLite file, read-only, when that route is not mounted);
* ``baseline``: with ``--baseline-s`` > 0, the same cycle counts over that many seconds in
  contact with no client, just before the clients connect (what the worker does on this
  machine without the stream);
* with ``--rest-rps R`` > 0, a steady REST load in the same loop alongside the stream: R GETs
  per second round robin over ``REST_PATHS`` (session, robot, health, control, tracker,
  sessions list) as the operator; ``rest_requests``, ``rest_errors`` (any failure or status
  >= 400, at most 20 shown) and ``rest_latency_ms_p50`` / ``_p99`` / ``_max``;
* ``client_loop_lag_ms_p99`` / ``_max``: how late a 10 ms sleep woke in the clients' loop, and
  ``client_cpu_percent`` (this process): whether one loop was enough to receive everything on
  time, i.e. whether the latencies are the server's or this process's; ``host``: the CPUs
  and the 1-minute load average at the start and the end (other processes share them).

Run: ``.venv/bin/python -m bench.stream [--clients N] [--seconds S] [--live-rate-hz R]
[--baseline-s B] [--rest-rps R] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
from sqlalchemy import create_engine
from sqlmodel import Session
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from bench.console import ConsoleClient, ConsoleError, ConsoleProcess
from bench.report import emit
from control.errors import InvalidInput
from control.telemetry import Flag
from server.db.telemetry import read_rows

ADMIN_PASSWORD = "the bench admin's password"
OPERATOR = ("bench-op", "operator", "the bench operator's password")
LATE_S = 1e-3
"""A cycle that starts later than this after its slot is late [s]."""
RECORDER_WAIT_S = 10.0
"""How long to wait for the recorder to store the window's last row [s]."""


def main(argv: list[str] | None = None) -> None:
    """Run the stream bench and print (and optionally write) the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=10, help="websocket clients")
    parser.add_argument("--seconds", type=float, default=30.0, help="streaming time [s]")
    parser.add_argument("--live-rate-hz", type=float, default=30.0, help="server's rate [Hz]")
    parser.add_argument(
        "--baseline-s", type=float, default=10.0, help="in contact with no client first [s]"
    )
    parser.add_argument(
        "--rest-rps", type=float, default=0.0, help="REST GETs per second alongside (0: none)"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        figures = run(
            args.clients,
            args.seconds,
            live_rate_hz=args.live_rate_hz,
            baseline_s=args.baseline_s,
            rest_rps=args.rest_rps,
        )
    except InvalidInput as exc:
        parser.error(str(exc))
    emit(figures, args.out)


# --------------------------------------------------------------------------- the cycles


def cycle_figures(
    seq: npt.NDArray[np.int64], late_s: npt.NDArray[np.float64], flags: npt.NDArray[np.int64]
) -> dict[str, Any]:
    """The worker's cycles of a window, in sequence order: how many, how many are missing,
    how many started late (module docstring: the cycle after a blocking command is apart).

    Args:
        seq: (N,) sequence numbers, increasing.
        late_s: (N,) how late each cycle started [s].
        flags: (N,) :class:`~control.telemetry.Flag` bits of each cycle.
    """
    if len(seq) == 0:
        return {
            "cycles": 0, "cycles_missing": 0, "late_cycles_over_1ms": 0,
            "cycles_after_blocking_commands": 0, "late_ms_max": None,
        }  # fmt: skip
    after_blocking = np.zeros(len(seq), dtype=bool)
    follows = np.diff(seq) == 1
    after_blocking[1:] = ((flags[:-1] & Flag.BLOCKING.value) != 0) & follows
    late = late_s > LATE_S
    return {
        "cycles": len(seq),
        "cycles_missing": int(seq[-1] - seq[0] + 1 - len(seq)),
        "late_cycles_over_1ms": int(np.sum(late & ~after_blocking)),
        "cycles_after_blocking_commands": int(np.sum(after_blocking)),
        "late_ms_max": round(float(np.nanmax(late_s)) * 1e3, 3),
    }


def _flag_bits(names: list[str] | None) -> int:
    return sum(Flag[name].value for name in names or () if name in Flag.__members__)


def _export_cycles(
    client: ConsoleClient, session_id: int, t_from: float, t_to: float
) -> dict[str, Any] | None:
    """The window's cycles through the export route; None when the route is not mounted."""
    path = f"/api/v1/sessions/{session_id}/telemetry"
    params: dict[str, Any] = {"format": "json", "fields": "late_s,flags"}
    try:
        body = client.call(
            "telemetry export", "GET", path, params={**params, "t_from": t_from, "t_to": t_to}
        )
    except ConsoleError as exc:
        if " answered 404: Not Found" in str(exc):  # FastAPI's own 404: no such route
            return None
        raise
    columns = {name: i for i, name in enumerate(body["columns"])}
    rows = body["rows"]
    seq = np.array([r[columns["seq"]] for r in rows], dtype=np.int64)
    late = np.array([r[columns["late_s"]] for r in rows], dtype=np.float64)
    flags = np.array([_flag_bits(r[columns["flags"]]) for r in rows], dtype=np.int64)
    return {**cycle_figures(seq, late, flags), "late_cycles_source": "export"}


def _database_cycles(database: Path, session_id: int, t_from: float, t_to: float) -> dict[str, Any]:
    """The window's cycles read from the console's SQLite file (read-only)."""
    engine = create_engine(f"sqlite:///file:{database}?mode=ro&uri=true")
    try:
        with Session(engine) as db:
            rows = read_rows(db, session_id, t_from=t_from, t_to=t_to)
    finally:
        engine.dispose()
    figures = cycle_figures(
        rows["seq"].astype(np.int64), rows["late_s"], rows["flags"].astype(np.int64)
    )
    return {**figures, "late_cycles_source": "database"}


def _stored_cycles(
    client: ConsoleClient, console: ConsoleProcess, session_id: int, t_from: float, t_to: float
) -> dict[str, Any]:
    """The cycles with ``t_from <= t_s <= t_to`` [s] once the recorder has stored the last
    of them (it writes at most ~1.2 s behind), through the export route or, when that is
    not mounted, from the console's database file.

    Raises:
        ConsoleError: the row at ``t_to`` was not stored within RECORDER_WAIT_S.
    """
    database = console.data_dir / "coilpilot.db"

    def read(low: float, high: float) -> dict[str, Any]:
        figures = _export_cycles(client, session_id, low, high)
        return figures if figures is not None else _database_cycles(database, session_id, low, high)

    deadline = time.monotonic() + RECORDER_WAIT_S
    while read(t_to, t_to + 1.0)["cycles"] == 0:
        if time.monotonic() > deadline:
            raise ConsoleError(
                f"the recorder did not store session {session_id}'s row at t_s = {t_to:.3f} s "
                f"within {RECORDER_WAIT_S:g} s"
            )
        time.sleep(0.3)
    return read(t_from, t_to)


# --------------------------------------------------------------------------- the clients


@dataclass
class _Received:
    """What one client received in the window."""

    latencies_s: list[float] = field(default_factory=list)
    t_s: list[float] = field(default_factory=list)
    states: set[str] = field(default_factory=set)
    coalesced: int = 0
    disconnected: str | None = None


async def _read(ws: ClientConnection, start: float, until: float, out: _Received) -> None:
    """Receive until ``until`` and keep the telemetry messages of rows made from ``start`` on
    (both on the loop's clock, time.monotonic()), each stamped on arrival: what the server
    sent before the window and sat in the socket is not counted."""
    try:
        async with asyncio.timeout_at(until):
            while True:
                raw = await ws.recv()
                arrived = time.monotonic()
                message = json.loads(raw)
                if message.get("kind") != "telemetry" or float(message["mono_s"]) < start:
                    continue
                out.latencies_s.append(arrived - float(message["mono_s"]))
                out.t_s.append(float(message["t_s"]))
                out.states.add(str(message["session_state"]))
                out.coalesced = max(out.coalesced, int(message.get("dropped_telemetry", 0)))
    except TimeoutError:
        pass
    except ConnectionClosed as exc:
        out.disconnected = str(exc) or type(exc).__name__


async def _probe_lag(until: float, out: list[float]) -> None:
    """How late a 10 ms sleep wakes in this loop [s], until ``until``."""
    while time.monotonic() < until:
        asked = time.monotonic()
        await asyncio.sleep(0.01)
        out.append(time.monotonic() - asked - 0.01)


@dataclass
class _Rest:
    """What the REST load saw: each request's latency [s], and the refused or failed ones."""

    sent: int = 0
    latencies_s: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


REST_PATHS = (
    "/api/v1/sessions/{session_id}",
    "/api/v1/robot",
    "/api/v1/health",
    "/api/v1/control",
    "/api/v1/tracker",
    "/api/v1/sessions?limit=20",
)
"""What the REST load asks for, round robin: what a dashboard and an integration poll."""


async def _rest_load(rest: RestLoad, until: float, seen: _Rest) -> None:
    """GET ``REST_PATHS`` in turn at ``rest.rps`` requests per second (open loop: a late
    request goes out at once, none is skipped) until ``until`` (loop time)."""
    loop = asyncio.get_running_loop()
    headers = {"Authorization": f"Bearer {rest.token}"}
    paths = [p.format(session_id=rest.session_id) for p in REST_PATHS]
    async with httpx.AsyncClient(base_url=rest.base_url, headers=headers, timeout=10.0) as http:
        start, k = loop.time(), 0
        while (due := start + k / rest.rps) < until:
            await asyncio.sleep(max(0.0, due - loop.time()))
            path = paths[k % len(paths)]
            k += 1
            seen.sent += 1
            sent = time.monotonic()
            try:
                response = await http.get(path)
            except httpx.HTTPError as exc:
                seen.errors.append(f"{path}: {exc!r}")
                continue
            seen.latencies_s.append(time.monotonic() - sent)
            if response.status_code >= 400:
                seen.errors.append(f"{path}: {response.status_code} {response.text[:120]}")


@dataclass(frozen=True)
class RestLoad:
    """A steady REST load next to the stream: ``rps`` GETs per second with ``token``."""

    base_url: str
    token: str
    session_id: int
    rps: float


async def _stream(
    url: str, clients: int, seconds: float, rest: RestLoad | None = None
) -> tuple[list[_Received], list[float], _Rest]:
    """Connect every client, then read them all for ``seconds`` in this loop (and run the
    REST load, if any, alongside)."""
    sockets = await asyncio.gather(
        *(connect(url, proxy=None, open_timeout=20.0) for _ in range(clients))
    )
    received = [_Received() for _ in sockets]
    lag: list[float] = []
    seen = _Rest()
    try:
        start = asyncio.get_running_loop().time()
        until = start + seconds
        load = [] if rest is None else [_rest_load(rest, until, seen)]
        await asyncio.gather(
            _probe_lag(until, lag),
            *load,
            *(_read(ws, start, until, r) for ws, r in zip(sockets, received, strict=True)),
        )
    finally:
        await asyncio.gather(*(ws.close() for ws in sockets), return_exceptions=True)
    return received, lag, seen


def _percentile_ms(values: list[float] | npt.NDArray[np.float64], q: float) -> float | None:
    return None if len(values) == 0 else round(float(np.percentile(values, q)) * 1e3, 3)


# --------------------------------------------------------------------------- the run


def _check(
    clients: int, seconds: float, live_rate_hz: float, baseline_s: float, rest_rps: float
) -> None:
    if isinstance(clients, bool) or not isinstance(clients, int) or not 1 <= clients <= 200:
        raise InvalidInput(f"clients must be an integer in [1, 200], got {clients!r}")
    if not 1.0 <= seconds <= 3600.0:
        raise InvalidInput(f"seconds must be in [1, 3600] s, got {seconds:g}")
    if not 1.0 <= live_rate_hz <= 60.0:
        raise InvalidInput(f"live_rate_hz must be in [1, 60] Hz, got {live_rate_hz:g}")
    if not 0.0 <= baseline_s <= 600.0:
        raise InvalidInput(f"baseline_s must be in [0, 600] s, got {baseline_s:g}")
    if not 0.0 <= rest_rps <= 500.0:
        raise InvalidInput(f"rest_rps must be in [0, 500] requests/s, got {rest_rps:g}")


def run(
    clients: int,
    seconds: float,
    *,
    live_rate_hz: float = 30.0,
    baseline_s: float = 0.0,
    rest_rps: float = 0.0,
    data_dir: Path | None = None,
) -> dict[str, Any]:
    """The figures of one run (module docstring).

    Args:
        clients: websocket clients, 1-200.
        seconds: streaming time [s], 1-3600.
        live_rate_hz: the server's live stream rate per client [Hz], 1-60.
        baseline_s: in contact with no client before streaming [s] (0: no baseline).
        rest_rps: REST GETs per second alongside the stream (0: none), 0-500.
        data_dir: the console's data directory; None: a temporary one, removed after.

    Raises:
        InvalidInput: a parameter out of range.
        ConsoleError: the console did not start, or a REST step failed.
    """
    _check(clients, seconds, live_rate_hz, baseline_s, rest_rps)
    with tempfile.TemporaryDirectory(prefix="coilpilot-stream-") as folder:
        console = ConsoleProcess(
            Path(folder) if data_dir is None else data_dir,
            admin_password=ADMIN_PASSWORD,
            live_rate_hz=live_rate_hz,
        )
        console.start()
        try:
            return _measure(console, clients, seconds, baseline_s, rest_rps)
        finally:
            console.stop()


def _measure(
    console: ConsoleProcess, clients: int, seconds: float, baseline_s: float, rest_rps: float
) -> dict[str, Any]:
    load_start = _load()
    with ConsoleClient(console.url) as admin, ConsoleClient(console.url) as operator:
        admin.login("admin", ADMIN_PASSWORD)
        admin.create_user(*OPERATOR)
        operator.login(OPERATOR[0], OPERATOR[2])
        session_id = operator.drive_to_contact()
        baseline = None
        if baseline_s > 0.0:
            t0 = float(operator.call("robot status", "GET", "/api/v1/robot")["t_s"])
            time.sleep(baseline_s)
            _require_contact(operator, session_id, "after the baseline")
            baseline = _stored_cycles(operator, console, session_id, t0, t0 + baseline_s)
        url = f"ws://127.0.0.1:{console.port}/ws/live?token={operator.token}"
        cpu0, wall0 = time.process_time(), time.monotonic()
        rest = None
        if rest_rps > 0.0:
            token = operator.token or ""
            rest = RestLoad(console.url, token, session_id, rest_rps)
        received, lag, polled = asyncio.run(_stream(url, clients, seconds, rest))
        cpu_percent = 100.0 * (time.process_time() - cpu0) / (time.monotonic() - wall0)
        state = _require_contact(operator, session_id, "after streaming")
        stamps = [t for r in received for t in r.t_s]
        if not stamps:
            raise ConsoleError(f"no client received telemetry in {seconds:g} s")
        cycles = _stored_cycles(operator, console, session_id, min(stamps), max(stamps))
    latencies = np.array([v for r in received for v in r.latencies_s])
    rates = [len(r.t_s) / seconds for r in received]
    seen = sorted({state for r in received for state in r.states})
    return {
        "clients": clients,
        "seconds": seconds,
        "live_rate_hz": console.live_rate_hz,
        "rate_hz_min": round(min(rates), 2),
        "rate_hz_p50": round(float(np.median(rates)), 2),
        "messages": len(latencies),
        "latency_ms_p50": _percentile_ms(latencies, 50),
        "latency_ms_p99": _percentile_ms(latencies, 99),
        "latency_ms_max": _percentile_ms(latencies, 100),
        "dropped": sum(r.disconnected is not None for r in received),
        "disconnect_reasons": sorted({r.disconnected for r in received if r.disconnected}),
        "server_coalesced_max": max(r.coalesced for r in received),
        "session_state": state,
        "session_states_seen": seen,
        "in_contact_throughout": seen == ["in_contact"] and state == "in_contact",
        **cycles,
        "baseline": None if baseline is None else {"seconds": baseline_s, **baseline},
        "rest_rps": rest_rps,
        "rest_requests": polled.sent,
        "rest_errors": polled.errors[:20],
        "rest_latency_ms_p50": _percentile_ms(polled.latencies_s, 50),
        "rest_latency_ms_p99": _percentile_ms(polled.latencies_s, 99),
        "rest_latency_ms_max": _percentile_ms(polled.latencies_s, 100),
        "client_loop_lag_ms_p99": _percentile_ms(lag, 99),
        "client_loop_lag_ms_max": _percentile_ms(lag, 100),
        "client_cpu_percent": round(cpu_percent, 1),
        "client_loops": 1,
        "host": {"cpus": os.cpu_count(), "load_1min_start": load_start, "load_1min_end": _load()},
        "session_id": session_id,
    }


def _require_contact(client: ConsoleClient, session_id: int, when: str) -> str:
    """The session's state, which must still be ``in_contact`` (else its telemetry stops
    being recorded and the figures would not be of a session in contact).

    Raises:
        ConsoleError: it left contact (the state and its cause in the message).
    """
    row = client.session(session_id)
    state = str(row["state"])
    if state != "in_contact":
        history = row.get("state_history") or [{}]
        cause = history[-1].get("cause") or "no cause given"
        raise ConsoleError(f"session {session_id} left contact {when}: {state} ({cause})")
    return state


def _load() -> float:
    """The machine's 1-minute load average (other processes share the CPUs)."""
    return round(os.getloadavg()[0], 2)


if __name__ == "__main__":
    main()
