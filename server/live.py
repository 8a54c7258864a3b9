"""The live stream: the worker's telemetry coalesced to a viewer rate, fanned out to clients.

One asyncio task per server (:class:`LiveBroadcaster`) wakes at ``rate_hz``, takes the newest
telemetry row (latest value wins: viewers need the present, the recorder keeps every sample)
and the worker events since the last tick, and hands them to every client: the telemetry into
a one-message slot (a slow client, whose websocket is not drained, gets only the newest when
it next sends), the events into a bounded queue (``queue_size``, oldest dropped first). A slow
client never stalls the others or the broadcaster, and the counts of what it lost travel with
its next telemetry message.

Message (``kind: "telemetry"``): seq, t_s, mono_s (the worker's host-monotonic time of the
sample, for latency), session state, phase, flags by name, TCP pose,
markers, target, commanded and measured wrench, e, e_n, e_p [m], θ [rad], F, F_c [N],
|τ_c|/F_c [m], cycle and compute time [s]; NaN becomes null. Events (``kind: "event"``) carry
the worker event's kind, message and data.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control.link import WorkerLink
from control.telemetry import Flag
from control.worker import PHASE_CODES, SESSION_STATE_CODES

_VECTORS = ("tcp_pose", "coil_marker", "head_marker", "target_pose", "wrench_cmd", "wrench_meas")
_SCALARS = (
    "e_m",
    "e_n_m",
    "e_p_m",
    "theta_rad",
    "force_cmd_n",
    "force_meas_n",
    "tau_over_fc_m",
    "cycle_s",
    "compute_s",
)


def _number(value: float) -> float | None:
    return None if not math.isfinite(value) else round(float(value), 7)


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (strict JSON: browsers'
    ``JSON.parse`` refuses NaN), recursively through dicts, lists and tuples."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(item) for item in value]
    return value


def row_message(row: np.void) -> dict[str, Any]:
    """One telemetry row as a JSON-ready dict (module docstring)."""
    flags = int(row["flags"])
    phase = PHASE_CODES[int(row["phase"])]
    message: dict[str, Any] = {
        "kind": "telemetry",
        "seq": int(row["seq"]),
        "t_s": float(row["t_s"]),
        "mono_s": float(row["mono_s"]),
        "session_state": SESSION_STATE_CODES[int(row["session_state"])].value,
        "phase": None if phase is None else phase.value,
        "flags": sorted(f.name for f in Flag if f.name and flags & f.value),
        "tracker_frame": int(row["tracker_frame"]),
    }
    for name in _VECTORS:
        values = [_number(v) for v in row[name].tolist()]
        message[name] = None if all(v is None for v in values) else values
    for name in _SCALARS:
        message[name] = _number(float(row[name]))
    return message


@dataclass(eq=False)  # identity: the broadcaster keeps clients in a set
class Client:
    """One subscriber: the newest telemetry message (a slot: latest value wins), the events
    not yet sent (bounded, oldest dropped first), and what it lost of each."""

    events: deque[dict[str, Any]]
    telemetry: dict[str, Any] | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    dropped_telemetry: int = 0
    dropped_events: int = 0

    def take(self) -> list[dict[str, Any]]:
        """Everything to send now: the pending events, then the newest telemetry."""
        out = list(self.events)
        self.events.clear()
        if self.telemetry is not None:
            out.append(
                {
                    **self.telemetry,
                    "dropped_telemetry": self.dropped_telemetry,
                    "dropped_events": self.dropped_events,
                }
            )
            self.telemetry = None
        self.wake.clear()
        return out


class LiveBroadcaster:
    """Coalesces telemetry to ``rate_hz`` and fans it out (module docstring)."""

    def __init__(self, link: WorkerLink, rate_hz: float, queue_size: int = 1000) -> None:
        self._link, self._period = link, 1.0 / rate_hz
        self._queue_size = queue_size
        self._clients: set[Client] = set()
        self._task: asyncio.Task[None] | None = None
        self._last_seq = -1
        self._event_seq = 0

    @property
    def clients(self) -> int:
        """Connected subscribers."""
        return len(self._clients)

    def subscribe(self) -> Client:
        """A new client with its own bounded event queue."""
        client = Client(deque(maxlen=self._queue_size))
        self._clients.add(client)
        return client

    def unsubscribe(self, client: Client) -> None:
        """Forget a client (it disconnected)."""
        self._clients.discard(client)

    def start(self) -> None:
        """Start the broadcasting task on the running loop."""
        _, self._event_seq = self._link.events_since(0)
        self._task = asyncio.get_running_loop().create_task(self._run(), name="coilpilot-live")

    async def stop(self) -> None:
        """Stop the task."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        next_tick = loop.time()
        while True:
            next_tick += self._period
            self.tick()
            await asyncio.sleep(max(0.0, next_tick - loop.time()))

    def tick(self) -> None:
        """One broadcast: the newest row (if new) and the events since the last tick."""
        messages: list[dict[str, Any]] = []
        events, self._event_seq = self._link.events_since(self._event_seq)
        for number, event in events:
            messages.append(
                {
                    "kind": "event",
                    "n": number,
                    "event": event.kind.value,
                    "t_s": event.t_s,
                    "message": event.message,
                    "data": json_safe(dict(event.data)),
                }
            )
        row = self._link.latest_telemetry()
        if row is not None and int(row["seq"][0]) != self._last_seq:
            self._last_seq = int(row["seq"][0])
            messages.append(row_message(row[0]))
        if not messages:
            return
        for client in list(self._clients):
            for message in messages:
                if message["kind"] == "telemetry":
                    if client.telemetry is not None:
                        client.dropped_telemetry += 1  # never sent: a newer one replaces it
                    client.telemetry = message
                else:
                    if len(client.events) == client.events.maxlen:
                        client.dropped_events += 1
                    client.events.append(message)
            client.wake.set()
