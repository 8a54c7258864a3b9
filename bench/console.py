"""A real console for benches and end-to-end tests: ``coilpilot serve`` in a subprocess, and
a small REST client that drives it like an operator's browser would.

:class:`ConsoleProcess` starts ``python -m server.cli serve`` on the simulator (robot ``twin``
or ``ur-emulator``, tracker ``twin``, every inherited ``COILPILOT_*`` variable dropped, so a
bench can never reach a real robot or another database) on free loopback ports with the given data
directory, waits for ``GET /api/v1/health`` to say ``ok``, and stops it with SIGTERM (the
lifespan stops the worker, the robot made safe) or kills it with SIGKILL (a crash: the worker
is orphaned and stops the robot by its own server-heartbeat check). It can start again on the
same data directory and ports. Its output goes to ``console-<n>.log`` in ``log_dir``.

:class:`ConsoleClient` holds one login and does the REST steps of a treatment session
(tests/server/test_sessions_api.py has the same flow): subject, single-sample calibration
(retried until the robot has been at rest long enough), accept, registration from landmarks,
the 10-20 F3 target, session, control lock with a background heartbeat thread, plan, confirm,
wait for a state. :meth:`ConsoleClient.drive_to_contact` does all of it and returns the
session id once the coil rests on the head (``in_contact``). A step that fails raises
:class:`ConsoleError` with the step, the HTTP status and the server's own message.

Clock: ``time.monotonic()`` for every deadline.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Collection, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt

from control.errors import CoilPilotError, InvalidInput
from server import backends

HEARTBEAT_INTERVAL_S = 0.25
"""How often the lock holder's console beats (the server wants 0.25-0.5 s; 1 s is stale)."""


class ConsoleError(CoilPilotError):
    """Starting, stopping or driving the console failed; the message says which step and
    carries the server's reply (or the tail of its log)."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def twin_landmarks() -> dict[str, npt.NDArray[np.float64]]:
    """The default twin's true landmarks (3,) [m] in its headband-marker frame: what a
    perfect digitization of the twin's head would give."""
    from sim.twin import Twin, TwinParams  # noqa: PLC0415 (builds a MuJoCo model: on demand)

    return Twin(TwinParams()).landmarks_in_head_marker()


def _process_gone(pid: int) -> bool:
    """True when ``pid`` no longer runs (no such process, or a zombie nobody reaped)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def wait_process_gone(pid: int, timeout_s: float) -> float | None:
    """Wait until process ``pid`` has ended; returns the seconds it took, None on timeout."""
    started = time.monotonic()
    while time.monotonic() - started < timeout_s:
        if _process_gone(pid):
            return time.monotonic() - started
        time.sleep(0.05)
    return None


class ConsoleProcess:
    """``coilpilot serve`` on the twin in a subprocess (module docstring).

    Args:
        data_dir: the console's data directory (its SQLite database lives there).
        admin_password: the first administrator's password (``COILPILOT_ADMIN_PASSWORD``).
        live_rate_hz: the live stream's telemetry rate per client [Hz], 1-60.
        log_dir: where the server's output goes; None: ``data_dir``.
        start_timeout_s: how long :meth:`start` waits for a healthy console [s].
        robot: the ``--robot`` the console runs with: ``twin`` (the twin in the worker, the
            default here: fast and steady under load) or ``ur-emulator[:<address>]`` (the
            production code path through ur_rtde and OpenIGTLink).
    """

    def __init__(
        self,
        data_dir: Path,
        *,
        admin_password: str,
        live_rate_hz: float = 30.0,
        log_dir: Path | None = None,
        start_timeout_s: float = 120.0,
        robot: str = "twin",
    ) -> None:
        if not 1.0 <= live_rate_hz <= 60.0:
            raise InvalidInput(f"live_rate_hz must be in [1, 60] Hz, got {live_rate_hz:g}")
        if len(admin_password) < 12:
            raise InvalidInput("admin_password must have at least 12 characters")
        self.data_dir, self.admin_password = Path(data_dir), admin_password
        self.live_rate_hz, self.start_timeout_s = float(live_rate_hz), start_timeout_s
        self.log_dir = self.data_dir if log_dir is None else Path(log_dir)
        if backends.parse_robot(robot).kind not in ("twin", "ur-emulator"):
            raise InvalidInput(f"robot must be twin or ur-emulator[:<address>], got {robot!r}")
        self.robot = robot
        self.port, self.viser_port = free_port(), free_port()
        self._process: subprocess.Popen[bytes] | None = None
        self._starts = 0

    @property
    def url(self) -> str:
        """The console's base URL (``http://127.0.0.1:<port>``)."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int | None:
        """The server process's id while it runs."""
        return None if self._process is None else self._process.pid

    @property
    def log_file(self) -> Path:
        """The output of the latest start."""
        return self.log_dir / f"console-{self._starts}.log"

    def log_tail(self, lines: int = 30) -> str:
        """The last ``lines`` lines of the latest start's output."""
        try:
            text = self.log_file.read_text(errors="replace")
        except FileNotFoundError:
            return "(no output)"
        return "\n".join(text.splitlines()[-lines:])

    def _env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("COILPILOT_")}
        env.update(
            COILPILOT_ADMIN_PASSWORD=self.admin_password,
            COILPILOT_VISER_PORT=str(self.viser_port),
            COILPILOT_LIVE_RATE_HZ=f"{self.live_rate_hz:g}",
            COILPILOT_WORKER_READY_TIMEOUT_S="60",
        )
        return env

    def start(self) -> dict[str, Any]:
        """Start the server (again, on the same data directory and ports) and wait until it is
        healthy; returns the health body.

        Raises:
            ConsoleError: it runs already, it exited, or it was not healthy in time (the
                message has the end of its log).
        """
        if self._process is not None and self._process.poll() is None:
            raise ConsoleError(f"the console runs already (pid {self._process.pid})")
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._starts += 1
        command = [
            sys.executable, "-m", "server.cli", "serve", "--host", "127.0.0.1",
            "--port", str(self.port), "--data-dir", str(self.data_dir),
            "--robot", self.robot, "--tracker", "twin",
        ]  # fmt: skip
        with self.log_file.open("wb") as log:
            self._process = subprocess.Popen(
                command, stdout=log, stderr=subprocess.STDOUT, env=self._env()
            )
        deadline = time.monotonic() + self.start_timeout_s
        last: object = "no answer"
        while time.monotonic() < deadline:
            if self._process.poll() is not None:
                raise ConsoleError(
                    f"the console exited with code {self._process.returncode} while starting:"
                    f"\n{self.log_tail()}"
                )
            try:
                body: dict[str, Any] = httpx.get(
                    f"{self.url}/api/v1/health", timeout=2.0, trust_env=False
                ).json()
            except (httpx.HTTPError, ValueError) as exc:
                last = exc
            else:
                if body.get("status") == "ok":
                    return body
                last = body
            time.sleep(0.2)
        self.kill()
        raise ConsoleError(
            f"the console was not healthy within {self.start_timeout_s:g} s (last: {last}):"
            f"\n{self.log_tail()}"
        )

    def health(self) -> dict[str, Any]:
        """``GET /api/v1/health`` (no authentication).

        Raises:
            ConsoleError: no answer.
        """
        try:
            body: dict[str, Any] = httpx.get(
                f"{self.url}/api/v1/health", timeout=5.0, trust_env=False
            ).json()
        except (httpx.HTTPError, ValueError) as exc:
            raise ConsoleError(f"health: {exc}") from None
        return body

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM and wait (uvicorn's shutdown stops the worker); the exit code (−15 after a
        clean shutdown: uvicorn raises the signal again once it has shut down), or None if it
        was never started.

        Raises:
            ConsoleError: it did not end within ``timeout_s`` (then it is killed).
        """
        process = self._process
        if process is None or process.poll() is not None:
            return None if process is None else process.returncode
        process.send_signal(signal.SIGTERM)
        try:
            return process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise ConsoleError(
                f"the console did not stop within {timeout_s:g} s of SIGTERM: killed"
                f"\n{self.log_tail()}"
            ) from None

    def kill(self) -> float:
        """SIGKILL the server process (a crash) and reap it; returns ``time.monotonic()``
        just before the signal."""
        now = time.monotonic()
        process = self._process
        if process is not None and process.poll() is None:
            process.kill()
            process.wait(30.0)
        return now

    def __enter__(self) -> ConsoleProcess:
        self.start()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


class _Heartbeat:
    """A daemon thread that posts the lock holder's heartbeat every ``interval_s``; errors
    are kept (the latest in :attr:`error`), never raised into the thread."""

    def __init__(self, base_url: str, headers: dict[str, str], interval_s: float) -> None:
        self._client = httpx.Client(
            base_url=base_url, headers=headers, timeout=2.0, trust_env=False
        )
        self._interval_s = interval_s
        self._stop = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="console-heartbeat", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                response = self._client.post("/api/v1/control/heartbeat")
                self.error = None if response.is_success else response.text
            except httpx.HTTPError as exc:
                self.error = str(exc) or type(exc).__name__
            self._stop.wait(self._interval_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._client.close()


class ConsoleClient:
    """One login on a console over REST (module docstring).

    Args:
        base_url: the console's URL (:attr:`ConsoleProcess.url`).
        timeout_s: per request [s].
    """

    def __init__(self, base_url: str, *, timeout_s: float = 10.0) -> None:
        self.base_url = base_url
        self._http = httpx.Client(base_url=base_url, timeout=timeout_s, trust_env=False)
        self.token: str | None = None
        self._heartbeat: _Heartbeat | None = None

    # ------------------------------------------------------------------ plumbing

    def call(self, step: str, method: str, path: str, *, expect: int = 200, **kwargs: Any) -> Any:
        """One request; the JSON body when the status is ``expect``.

        Raises:
            ConsoleError: no answer, or another status (with the server's ``detail``).
        """
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise ConsoleError(f"{step}: {method} {path}: {exc}") from None
        if response.status_code != expect:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ConsoleError(f"{step}: {method} {path} answered {response.status_code}: {detail}")
        return response.json()

    def login(self, name: str, password: str) -> str:
        """Log in; every later request carries the token. Returns the token."""
        body = self.call(
            "login", "POST", "/api/v1/auth/login", json={"name": name, "password": password}
        )
        self.token = str(body["token"])
        self._http.headers["Authorization"] = f"Bearer {self.token}"
        return self.token

    def create_user(self, name: str, role: str, password: str) -> dict[str, Any]:
        """A new user (administrators only)."""
        user: dict[str, Any] = self.call(
            f"create user {name!r}", "POST", "/api/v1/users", expect=201,
            json={"name": name, "role": role, "password": password},
        )  # fmt: skip
        return user

    # ------------------------------------------------------------------ the session's steps

    def create_subject(self, code: str) -> int:
        """A new subject under a pseudonymous code; its id."""
        body = self.call("subject", "POST", "/api/v1/subjects", expect=201, json={"code": code})
        return int(body["id"])

    def single_sample_calibration(self, timeout_s: float = 15.0) -> int:
        """The single-sample calibration, asked again while the robot is not yet at rest
        (409) until ``timeout_s``; accepted; its id."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                made = self.call(
                    "calibration", "POST", "/api/v1/calibrations/single-sample", expect=201
                )
                break
            except ConsoleError as exc:
                if " answered 409: " not in str(exc) or time.monotonic() > deadline:
                    raise
            time.sleep(0.2)
        calibration_id = int(made["id"])
        self.call("accept calibration", "POST", f"/api/v1/calibrations/{calibration_id}/accept")
        return calibration_id

    def register(self, subject_id: int, landmarks: Mapping[str, npt.ArrayLike]) -> int:
        """A registration from digitized landmarks (3,) [m] in the headband-marker frame;
        its id."""
        body = self.call(
            "registration", "POST", "/api/v1/registrations", expect=201,
            json={
                "subject_id": subject_id,
                "landmarks": {k: np.asarray(p, dtype=float).tolist() for k, p in landmarks.items()},
            },
        )  # fmt: skip
        return int(body["id"])

    def target_f3(self, registration_id: int) -> int:
        """The 10-20 F3 target on a registration (confirmed by this operator); its id."""
        body = self.call(
            "target", "POST", "/api/v1/targets", expect=201,
            json={"registration_id": registration_id, "method": "10-20", "position": "F3"},
        )  # fmt: skip
        return int(body["id"])

    def create_session(
        self, subject_id: int, calibration_id: int, registration_id: int, target_id: int
    ) -> int:
        """A treatment session using these records; its id."""
        body = self.call(
            "session", "POST", "/api/v1/sessions", expect=201,
            json={"subject_id": subject_id, "calibration_id": calibration_id,
                  "registration_id": registration_id, "target_id": target_id},
        )  # fmt: skip
        return int(body["id"])

    def take_lock(self) -> None:
        """Take the control lock and keep its heartbeat fresh from a background thread."""
        self.call("take the control lock", "POST", "/api/v1/control/lock")
        if self._heartbeat is None:
            self._heartbeat = _Heartbeat(
                self.base_url, dict(self._http.headers), HEARTBEAT_INTERVAL_S
            )

    def stop_heartbeat(self) -> None:
        """Stop the heartbeat thread (the lock goes stale after 1 s)."""
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None

    def plan(self, session_id: int) -> int:
        """Plan the session from the robot's pose; the preview's plan id."""
        preview = self.call("plan", "POST", f"/api/v1/sessions/{session_id}/plan")
        return int(preview["plan_id"])

    def confirm(self, session_id: int, plan_id: int) -> None:
        """Confirm the previewed plan: the approach starts."""
        self.call(
            "confirm", "POST", f"/api/v1/sessions/{session_id}/confirm", json={"plan_id": plan_id}
        )

    def session(self, session_id: int) -> dict[str, Any]:
        """``GET /api/v1/sessions/{id}``."""
        body: dict[str, Any] = self.call("session", "GET", f"/api/v1/sessions/{session_id}")
        return body

    def wait_state(self, session_id: int, states: Collection[str], timeout_s: float) -> str:
        """Poll the session until its state is one of ``states``; that state.

        Raises:
            ConsoleError: not reached in ``timeout_s`` (the last state in the message).
        """
        deadline = time.monotonic() + timeout_s
        state = ""
        while time.monotonic() < deadline:
            state = str(self.session(session_id)["state"])
            if state in states:
                return state
            time.sleep(0.2)
        beat = "" if self._heartbeat is None else f"; heartbeat error: {self._heartbeat.error}"
        raise ConsoleError(
            f"session {session_id} did not reach {sorted(states)} in {timeout_s:g} s "
            f"(state {state!r}{beat})"
        )

    def start_session(
        self, subject_code: str = "BENCH-1", landmarks: Mapping[str, npt.ArrayLike] | None = None
    ) -> int:
        """Subject, calibration, registration (the twin's true landmarks by default), F3,
        session, lock, plan and confirm: the approach starts; the session id. The lock is
        kept (heartbeat thread running) until :meth:`close` or :meth:`stop_heartbeat`."""
        subject_id = self.create_subject(subject_code)
        calibration_id = self.single_sample_calibration()
        registration_id = self.register(
            subject_id, twin_landmarks() if landmarks is None else landmarks
        )
        target_id = self.target_f3(registration_id)
        session_id = self.create_session(subject_id, calibration_id, registration_id, target_id)
        self.take_lock()
        self.confirm(session_id, self.plan(session_id))
        return session_id

    def wait_outcome(self, session_id: int, timeout_s: float = 15.0) -> str | None:
        """Poll until the ended session has its outcome stored; the outcome (None if not in
        ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while (outcome := self.session(session_id)["outcome"]) is None:
            if time.monotonic() > deadline:
                return None
            time.sleep(0.1)
        return str(outcome)

    def drive_to_contact(
        self,
        subject_code: str = "BENCH-1",
        landmarks: Mapping[str, npt.ArrayLike] | None = None,
        timeout_s: float = 90.0,
    ) -> int:
        """Subject, calibration, registration (the twin's true landmarks by default), F3,
        session, lock, plan, confirm, and wait for ``in_contact``; the session id. The lock
        is kept (heartbeat thread running) until :meth:`close`.

        Raises:
            ConsoleError: a step failed, or the session ended in another state.
        """
        session_id = self.start_session(subject_code, landmarks)
        state = self.wait_state(session_id, {"in_contact", "fault", "done"}, timeout_s)
        if state != "in_contact":
            history = self.session(session_id).get("state_history") or [{}]
            cause = history[-1].get("cause") or "no cause given"
            raise ConsoleError(f"session {session_id} went to {state!r} before contact: {cause}")
        return session_id

    def close(self) -> None:
        """Stop the heartbeat and close the connections (the lock is not released: a
        restart frees it, or it goes stale)."""
        self.stop_heartbeat()
        self._http.close()

    def __enter__(self) -> ConsoleClient:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
