"""The live broadcaster against a real worker on the twin: rows coalesced to the viewer rate,
events delivered in order, a slow client only loses (counted) telemetry, never blocks."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np

from control.link import WorkerLink
from control.telemetry import TELEMETRY_DTYPE
from server import backends
from server.live import LiveBroadcaster, row_message


def test_a_row_becomes_json_with_nan_as_null():
    row = np.zeros(1, TELEMETRY_DTYPE)[0]
    row["e_m"] = math.nan
    row["coil_marker"] = math.nan
    row["flags"] = 8 | 16
    message = row_message(row)
    assert message["e_m"] is None and message["coil_marker"] is None
    assert message["flags"] == ["COMPENSATION_ON", "IN_CONTACT"]
    json.dumps(message, allow_nan=False)  # strict JSON


def test_clients_get_the_newest_row_and_every_event_and_a_slow_one_only_loses_rows():
    link = WorkerLink(backends.factory(backends.BackendSpec(paced=True)))
    link.start()
    try:
        asyncio.run(_broadcast(link))
    finally:
        link.close()


async def _broadcast(link: WorkerLink) -> None:
    live = LiveBroadcaster(link, rate_hz=50.0)
    fast, slow = live.subscribe(), live.subscribe()
    live.start()
    received: list[dict] = []
    try:
        for _ in range(25):  # ~0.5 s
            await asyncio.wait_for(fast.wake.wait(), 2.0)
            received += fast.take()
    finally:
        await live.stop()
    rows = [m for m in received if m["kind"] == "telemetry"]
    assert 15 <= len(rows) <= 30  # coalesced to ~50 Hz out of 500 Hz
    seqs = [m["seq"] for m in rows]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert seqs[-1] - seqs[0] > 100  # each message is the newest row, not a backlog
    assert all(m["session_state"] == "idle" for m in rows)
    backlog = slow.take()  # never drained until now
    assert sum(m["kind"] == "telemetry" for m in backlog) == 1
    assert backlog[-1]["dropped_telemetry"] >= 15
    assert live.clients == 2
