"""The server's side of the controller worker: start and stop it, command it, read it.

:class:`WorkerLink` owns the worker process (spawned, control.worker), the telemetry ring
(it creates the shared block, so the telemetry up to a worker crash stays readable), the
bounded command queue and the event queue, and both heartbeats:

* the server's heartbeat: a thread stores ``time.monotonic()`` in a shared double every
  ``beat_interval_s``; a worker that sees it older than its ``server_timeout_s`` stops the
  robot (the server process is gone or hung);
* the worker's heartbeat: the worker stores its time every cycle; :meth:`WorkerLink.health`
  reports the worker lost when its process died or the beat is older than
  ``worker_timeout_s``, and :meth:`WorkerLink.send` then refuses every command.

A drain thread moves events from the worker's queue into a bounded deque (read them with
:meth:`WorkerLink.events_since`) and routes each REPLY to the command that waits for it
(:meth:`WorkerLink.request`). With a ``tail_dir`` the link records the worker it starts there
until it stops it, and an orphaned worker leaves its rows there (:mod:`control.tail`). No
FastAPI here: the server's routes call these methods and map
:class:`WorkerBusy` to 503 and :class:`WorkerUnavailable` to 503 with its message.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from multiprocessing.context import SpawnProcess
from pathlib import Path
from typing import Any

from control import tail
from control.errors import CoilPilotError, InvalidInput
from control.ipc import Command, Envelope, EventKind, Shutdown, WorkerEvent
from control.telemetry import RingRead, TelemetryRing
from control.worker import BackendFactory, WorkerConfig, worker_main

_log = logging.getLogger(__name__)


class WorkerUnavailable(CoilPilotError):
    """The worker is not running, not ready, or lost: no command can reach the robot."""


class WorkerBusy(CoilPilotError):
    """The command queue is full (the worker is behind): try again (HTTP 503)."""


class CommandRefused(CoilPilotError):
    """The worker refused a command; the message is the worker's reason."""


@dataclass(frozen=True)
class LinkConfig:
    """The link's settings.

    Attributes:
        worker: the worker's loop settings.
        ring_capacity: telemetry rows kept (2¹⁷ ≈ 262 s at 500 Hz).
        command_queue_size: commands waiting at most before :class:`WorkerBusy`.
        event_history: events kept for :meth:`WorkerLink.events_since`.
        beat_interval_s: how often the server's heartbeat is stored [s].
        worker_timeout_s: the worker's heartbeat may be this old [s] before it is reported
            lost.
        ready_timeout_s: how long :meth:`WorkerLink.start` waits for READY [s] (building the
            twin or connecting to a UR takes a few seconds).
        tail_dir: where the worker is recorded while it runs and writes its ring's rows if
            it is orphaned (:mod:`control.tail`; the server: ``<data dir>/worker-tails``), or
            None: an orphan's unrecorded rows are lost with the server.
    """

    worker: WorkerConfig = field(default_factory=WorkerConfig)
    ring_capacity: int = 1 << 17
    command_queue_size: int = 64
    event_history: int = 10_000
    beat_interval_s: float = 0.1
    worker_timeout_s: float = 1.0
    ready_timeout_s: float = 60.0
    tail_dir: Path | None = None


@dataclass(frozen=True)
class Health:
    """What the link knows about the worker.

    Attributes:
        alive: the process runs and its heartbeat is fresh.
        ready: it sent READY and has not exited.
        pid: the process id (None before start).
        exitcode: the process's exit code once it ended.
        heartbeat_age_s: seconds since the worker's last cycle (inf before the first).
        reason: why it is not alive, in words ('' when alive).
    """

    alive: bool
    ready: bool
    pid: int | None
    exitcode: int | None
    heartbeat_age_s: float
    reason: str


class WorkerLink:
    """One worker process and its channels (module docstring). Not picklable."""

    def __init__(
        self,
        factory: BackendFactory,
        config: LinkConfig | None = None,
        *,
        on_worker_died: Callable[[str], None] | None = None,
    ) -> None:
        self._factory = factory
        self.config = config or LinkConfig()
        self._on_worker_died = on_worker_died
        self._stopping = False
        self._died_reported = False
        self._ctx = mp.get_context("spawn")
        self._process: SpawnProcess | None = None
        self.ring: TelemetryRing | None = None
        self._commands: Any = None
        self._events: Any = None
        self._server_beat: Any = None
        self._worker_beat: Any = None
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._history: deque[tuple[int, WorkerEvent]] = deque(maxlen=self.config.event_history)
        self._event_seq = 0
        self._replies: dict[int, WorkerEvent] = {}
        self._awaited: set[int] = set()
        self._reply_ready = threading.Condition(self._lock)
        self._ready = threading.Event()
        self._exited = threading.Event()
        self._stop_threads = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_session: dict[str, Any] = {}

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> WorkerEvent:
        """Spawn the worker and wait for its READY event.

        Raises:
            WorkerUnavailable: it failed to start (its error event's message) or did not
                become ready within ``ready_timeout_s``; everything is cleaned up.
        """
        if self._process is not None:
            raise WorkerUnavailable("the worker was already started; stop() it first")
        config = self.config
        self.ring = TelemetryRing.create(config.ring_capacity)
        tail_file = None
        if config.tail_dir is not None:
            tail_file = str(tail.tail_path(config.tail_dir, self.ring.name))
        self._commands = self._ctx.Queue(config.command_queue_size)
        self._events = self._ctx.Queue()
        self._server_beat = self._ctx.Value("d", time.monotonic(), lock=False)
        self._worker_beat = self._ctx.Value("d", 0.0, lock=False)
        self._process = self._ctx.Process(
            target=worker_main,
            args=(
                self._factory,
                config.worker,
                self.ring.name,
                self._commands,
                self._events,
                self._server_beat,
                self._worker_beat,
                tail_file,
            ),
            name="coilpilot-worker",
            daemon=True,
        )
        self._process.start()
        if config.tail_dir is not None and self._process.pid is not None:
            try:
                tail.record_worker(config.tail_dir, self.ring.name, self._process.pid)
            except OSError as exc:  # a full disk must not keep the console from starting
                _log.warning(
                    "worker not recorded in %s (%s): if the server dies, the orphan's rows it "
                    "leaves are not recovered by a waiting start",
                    config.tail_dir,
                    exc,
                )
        for target, name in ((self._beat, "heartbeat"), (self._drain, "events")):
            thread = threading.Thread(target=target, name=f"coilpilot-link-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        deadline = time.monotonic() + config.ready_timeout_s
        while time.monotonic() < deadline:
            if self._ready.wait(0.05):
                ready = self._find(EventKind.READY)
                if ready is not None:
                    return ready
            if self._exited.is_set() or not self._process.is_alive():
                break
        error = self._find(EventKind.ERROR)
        reason = error.message if error is not None else "it did not become ready in time"
        self.stop()
        raise WorkerUnavailable(f"the controller worker did not start: {reason}")

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Ask the worker to shut down (robot made safe), wait, then end it; close the
        channels and the ring. Returns the exit code. Safe to call twice."""
        process = self._process
        if process is None:
            return None
        self._stopping = True
        if process.is_alive():
            try:
                self._commands.put(Envelope(0, Shutdown("server stopping")), timeout=0.5)
            except queue.Full:
                _log.warning("command queue full at shutdown; terminating the worker")
            process.join(timeout_s)
            if process.is_alive():
                _log.error("worker did not stop within %.1f s; terminating it", timeout_s)
                process.terminate()
                process.join(2.0)
            if process.is_alive():
                process.kill()
                process.join(2.0)
        self._exited.wait(1.0)
        self._stop_threads.set()
        for thread in self._threads:
            thread.join(2.0)
        self._threads.clear()
        for channel in (self._commands, self._events):
            if channel is not None:
                channel.close()
                channel.join_thread()
        code = process.exitcode
        self._process = None
        if self.config.tail_dir is not None and self.ring is not None:
            try:
                tail.forget_worker(self.config.tail_dir, self.ring.name)
            except OSError as exc:
                _log.warning("worker record in %s not removed: %s", self.config.tail_dir, exc)
        return code

    def close(self) -> None:
        """Stop the worker and remove the telemetry ring."""
        self.stop()
        if self.ring is not None:
            self.ring.close()
            self.ring = None

    def __enter__(self) -> WorkerLink:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ health

    def health(self) -> Health:
        """Whether the worker runs, is ready and beats (module docstring)."""
        process = self._process
        if process is None:
            return Health(False, False, None, None, float("inf"), "not started")
        beat = self._worker_beat.value
        age = time.monotonic() - beat if beat > 0.0 else float("inf")
        alive = process.is_alive()
        ready = self._ready.is_set() and not self._exited.is_set()
        reason = ""
        if not alive:
            reason = f"the worker process ended (exit code {process.exitcode})"
        elif not ready:
            reason = "the worker is not ready"
        elif age > self.config.worker_timeout_s:
            reason = f"the worker's heartbeat is {age:.2f} s old"
        return Health(not reason, ready, process.pid, process.exitcode, age, reason)

    def kill(self) -> None:
        """SIGKILL the worker (fault-injection tests: what a crash looks like)."""
        if self._process is not None and self._process.is_alive():
            self._process.kill()

    def pause_heartbeat(self, paused: bool) -> None:
        """Stop or restart storing the server's heartbeat (tests: a hung server)."""
        self._beat_paused = paused

    # ------------------------------------------------------------------ commands

    def send(self, command: Command) -> int:
        """Queue one command; returns its id (its REPLY event names it). Never blocks.

        Raises:
            WorkerUnavailable: the worker is not alive (the reason says why).
            WorkerBusy: the command queue is full.
        """
        return self._send(command, awaited=False)

    def _send(self, command: Command, *, awaited: bool) -> int:
        health = self.health()
        if not health.alive:
            raise WorkerUnavailable(f"no motion possible: {health.reason}")
        command_id = next(self._ids)
        if awaited:
            with self._lock:
                self._awaited.add(command_id)
        try:
            self._commands.put_nowait(Envelope(command_id, command))
        except queue.Full:
            with self._lock:
                self._awaited.discard(command_id)
            raise WorkerBusy(
                f"the controller's command queue is full ({self.config.command_queue_size}); "
                "try again"
            ) from None
        return command_id

    def request(self, command: Command, timeout_s: float = 2.0) -> WorkerEvent:
        """Send a command and wait for its REPLY.

        Raises:
            WorkerUnavailable, WorkerBusy: as :meth:`send`; also when no reply comes within
                ``timeout_s`` (the worker is lost or hung).
            CommandRefused: the worker refused it (its reason).
        """
        command_id = self._send(command, awaited=True)
        deadline = time.monotonic() + timeout_s
        with self._reply_ready:
            while command_id not in self._replies:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    self._awaited.discard(command_id)
                    raise WorkerUnavailable(
                        f"the controller worker did not answer within {timeout_s:g} s"
                    )
                self._reply_ready.wait(left)
            reply = self._replies.pop(command_id)
        if not reply.data.get("ok", False):
            raise CommandRefused(reply.message)
        return reply

    # ------------------------------------------------------------------ reading

    def telemetry_since(self, seq: int, limit: int | None = None) -> RingRead:
        """Telemetry rows from sequence number ``seq`` (control.telemetry).

        Raises:
            WorkerUnavailable: the link was never started.
            InvalidInput: ``seq`` or ``limit`` out of range.
        """
        if self.ring is None:
            raise WorkerUnavailable("no telemetry: the worker was never started")
        return self.ring.read_since(seq, limit)

    def latest_telemetry(self) -> Any:
        """The newest telemetry row (a copy), or None before the first cycle."""
        return None if self.ring is None else self.ring.latest()

    def events_since(self, seq: int) -> tuple[list[tuple[int, WorkerEvent]], int]:
        """Events numbered ``seq`` and later still kept, and the number to ask for next.

        Raises:
            InvalidInput: ``seq`` is negative.
        """
        if seq < 0:
            raise InvalidInput(f"seq must be >= 0, got {seq}")
        with self._lock:
            found = [(n, e) for n, e in self._history if n >= seq]
            return found, self._event_seq

    def wait_for(
        self,
        kind: EventKind,
        timeout_s: float,
        since: int = 0,
        text: str | None = None,
        data: Mapping[str, Any] | None = None,
    ) -> WorkerEvent | None:
        """The first event of ``kind`` numbered ``since`` or later (whose message contains
        ``text`` and whose data has the items of ``data``, if given), waiting up to
        ``timeout_s``; None if none came."""
        deadline = time.monotonic() + timeout_s
        wanted = dict(data or {})
        while True:
            for _, event in self.events_since(since)[0]:
                if (
                    event.kind is kind
                    and (text is None or text in event.message)
                    and all(event.data.get(key) == value for key, value in wanted.items())
                ):
                    return event
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.01)

    @property
    def session(self) -> dict[str, Any]:
        """The latest session summary the worker reported (control.ipc.session_summary)."""
        with self._lock:
            return dict(self._last_session)

    # ------------------------------------------------------------------ threads

    _beat_paused = False

    def _beat(self) -> None:
        while not self._stop_threads.wait(self.config.beat_interval_s):
            if not self._beat_paused:
                self._server_beat.value = time.monotonic()

    def _drain(self) -> None:
        while not self._stop_threads.is_set():
            try:
                event = self._events.get(timeout=0.05)
            except queue.Empty:
                if self._process is not None and not self._process.is_alive():
                    self._exited.set()
                    self._report_death(self._process.exitcode)
                continue
            except (EOFError, OSError):
                self._exited.set()
                self._report_death(None if self._process is None else self._process.exitcode)
                return
            if not isinstance(event, WorkerEvent):
                _log.error("unexpected object from the worker: %r", event)
                continue
            self._record(event)

    def _report_death(self, exitcode: int | None) -> None:
        """The worker process ended without :meth:`stop`: call ``on_worker_died`` once (the
        server's guard stops a UR's program over the dashboard: a worker that crashed, e.g.
        in ur_rtde, made nothing safe in its ``finally:``)."""
        if self._stopping or self._died_reported or self._on_worker_died is None:
            return
        self._died_reported = True
        reason = f"the controller worker ended unexpectedly (exit code {exitcode})"
        try:
            self._on_worker_died(reason)
        except Exception:
            _log.exception("on_worker_died failed")

    def _record(self, event: WorkerEvent) -> None:
        with self._lock:
            self._history.append((self._event_seq, event))
            self._event_seq += 1
            summary = event.data.get("session")
            if event.kind is EventKind.SESSION:
                summary = dict(event.data)
            if isinstance(summary, dict):
                self._last_session = summary
            if event.kind is EventKind.REPLY:
                command_id = int(event.data["command_id"])
                if command_id in self._awaited:
                    self._awaited.discard(command_id)
                    self._replies[command_id] = event
                    self._reply_ready.notify_all()
        if event.kind is EventKind.READY:
            self._ready.set()
        elif event.kind is EventKind.EXIT:
            self._exited.set()

    def _find(self, kind: EventKind) -> WorkerEvent | None:
        with self._lock:
            return next((e for _, e in self._history if e.kind is kind), None)
