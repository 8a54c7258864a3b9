"""Start and stop the UR emulator as its own process (the console's ``serve``, experiments,
benches, tests).

:class:`EmulatorProcess` spawns ``python -m sim.ur_emulator`` with the given
:class:`~sim.ur_emulator.server.EmulatorConfig`. The twin's parameters go through a pickle in
a private temporary directory (mode 0700, removed on :meth:`~EmulatorProcess.stop`): every
``TwinParams`` field (head, polaris, seed, ...) reaches the child exactly. The child's
stderr goes to a file in that directory, so a failed start names the emulator's own last
lines. :meth:`~EmulatorProcess.start` returns once the dashboard, script, RTDE and
OpenIGTLink ports accept connections; :meth:`~EmulatorProcess.stop` sends SIGTERM, then
SIGKILL after a grace period.

A new emulator cannot reuse an address another live process serves: :meth:`start` refuses
when one of the ports already accepts connections (else the probe would find the old
emulator ready). The ports of a dead emulator do not block a restart (the servers set
SO_REUSEADDR). The child exits by itself when this process dies (``--parent-pid``: a
SIGKILLed console leaves no emulator behind holding the address).
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType

from control.errors import CoilPilotError, InvalidInput
from sim.ur_emulator.server import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT, EmulatorConfig

_log = logging.getLogger(__name__)

START_TIMEOUT_S = 60.0
"""[s] default deadline for the ports to accept (MuJoCo model build on a loaded machine)."""
STOP_GRACE_S = 10.0
"""[s] after SIGTERM before SIGKILL."""
_POLL_S = 0.05
_TAIL_LINES = 30


class EmulatorStartFailed(CoilPilotError):
    """The emulator process exited or did not serve its ports in time (the message carries
    the tail of its stderr), or its address is already served by another process."""


class EmulatorProcess:
    """One emulator process (module docstring); a context manager that starts and stops it.

    Args:
        config: the emulator's setup (host, twin parameters, OpenIGTLink port, ...).
        log_level: the child's logging level (DEBUG, INFO, WARNING, ERROR).
        python: the interpreter to run (default: this one).
    """

    def __init__(
        self, config: EmulatorConfig, *, log_level: str = "INFO", python: str = sys.executable
    ) -> None:
        if not isinstance(config, EmulatorConfig):
            raise InvalidInput(f"config must be an EmulatorConfig, got {type(config).__name__}")
        if log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise InvalidInput(
                f"log_level must be DEBUG, INFO, WARNING or ERROR, got {log_level!r}"
            )
        self._config, self._log_level, self._python = config, log_level.upper(), python
        self._process: subprocess.Popen[bytes] | None = None
        self._workdir: tempfile.TemporaryDirectory[str] | None = None
        self._stderr_path: Path | None = None

    # ------------------------------------------------------------------ where it serves

    @property
    def config(self) -> EmulatorConfig:
        """The emulator's setup."""
        return self._config

    @property
    def host(self) -> str:
        """The address every port is served on."""
        return self._config.host

    @property
    def dashboard_port(self) -> int:
        """The dashboard port (also the emulator-only ``coilpilot ...`` commands)."""
        return DASHBOARD_PORT

    @property
    def script_port(self) -> int:
        """The script port."""
        return SCRIPT_PORT

    @property
    def rtde_port(self) -> int:
        """The RTDE port."""
        return RTDE_PORT

    @property
    def igtl_port(self) -> int | None:
        """The OpenIGTLink port of the twin's tracker, or None when not served."""
        return self._config.igtl_port

    @property
    def pid(self) -> int | None:
        """The child's process id while started."""
        return None if self._process is None else self._process.pid

    def ports(self) -> tuple[int, ...]:
        """Every port the emulator serves."""
        extra = () if self.igtl_port is None else (self.igtl_port,)
        return (DASHBOARD_PORT, SCRIPT_PORT, RTDE_PORT, *extra)

    def is_running(self) -> bool:
        """The child was started and has not exited."""
        return self._process is not None and self._process.poll() is None

    def stderr_tail(self, lines: int = _TAIL_LINES) -> str:
        """The last ``lines`` lines the child wrote to stderr ("" before start)."""
        if self._stderr_path is None or not self._stderr_path.exists():
            return ""
        text = self._stderr_path.read_text(encoding="utf-8", errors="replace")
        return "\n".join(text.splitlines()[-lines:])

    # ------------------------------------------------------------------ lifecycle

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Spawn the emulator and wait until all its ports accept connections.

        Raises:
            InvalidInput: already started, or ``timeout_s`` not > 0.
            EmulatorStartFailed: a port is already served by another process, the child
                exited, or the ports did not all accept within ``timeout_s`` [s] (the child
                is then stopped); the message has the tail of its stderr.
        """
        if self._process is not None:
            raise InvalidInput("EmulatorProcess.start: already started; stop() first")
        if not timeout_s > 0.0:
            raise InvalidInput(f"timeout_s must be > 0, got {timeout_s}")
        busy = [port for port in self.ports() if _accepts(self.host, port)]
        if busy:
            raise EmulatorStartFailed(
                f"{self.host} ports {busy} are already served by another process (a running "
                "emulator?); stop it or choose another loopback address"
            )
        self._workdir = tempfile.TemporaryDirectory(prefix="coilpilot-ur-emulator-")
        workdir = Path(self._workdir.name)
        params_path = workdir / "twin.pickle"
        with params_path.open("wb") as sink:
            pickle.dump(self._config.twin, sink, protocol=pickle.HIGHEST_PROTOCOL)
        self._stderr_path = workdir / "stderr.log"
        command = [self._python, "-m", "sim.ur_emulator", *self._arguments(params_path)]
        with self._stderr_path.open("wb") as stderr:
            self._process = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=stderr
            )
        _log.info("UR emulator started on %s (pid %d)", self.host, self._process.pid)
        try:
            self._wait_ready(timeout_s)
        except BaseException:
            self.stop()
            raise

    def stop(self, grace_s: float = STOP_GRACE_S) -> int | None:
        """SIGTERM, wait ``grace_s`` [s], then SIGKILL; removes the temporary files. Safe to
        call twice. Returns the child's exit code (None if it was never started)."""
        process, self._process = self._process, None
        code = None
        if process is not None:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(grace_s)
                except subprocess.TimeoutExpired:
                    _log.warning(
                        "UR emulator pid %d ignored SIGTERM for %g s: SIGKILL", process.pid, grace_s
                    )
                    process.kill()
                    process.wait()
            code = process.returncode
            _log.info("UR emulator on %s stopped (exit code %s)", self.host, code)
        if self._workdir is not None:
            self._workdir.cleanup()
            self._workdir = None
            self._stderr_path = None
        return code

    def __enter__(self) -> EmulatorProcess:
        if self._process is None:
            self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()

    # ------------------------------------------------------------------ internals

    def _arguments(self, params_path: Path) -> list[str]:
        cfg = self._config
        arguments = [
            "--host",
            cfg.host,
            "--polyscope-version",
            cfg.polyscope_version,
            "--twin-pickle",
            str(params_path),
            "--igtl-port",
            str(cfg.igtl_port or 0),
            "--log-level",
            self._log_level,
            "--parent-pid",
            str(os.getpid()),
        ]
        if cfg.publish_truth:
            arguments.append("--publish-truth")
        if cfg.capture_dir is not None:
            arguments += ["--capture-dir", str(cfg.capture_dir)]
        return arguments

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        pending = list(self.ports())
        while pending:
            process = self._process
            if process is None or process.poll() is not None:
                code = None if process is None else process.returncode
                raise EmulatorStartFailed(
                    f"the UR emulator on {self.host} exited with code {code} before serving "
                    f"its ports; its stderr ends with:\n{self.stderr_tail()}"
                )
            if time.monotonic() > deadline:
                raise EmulatorStartFailed(
                    f"the UR emulator on {self.host} did not serve ports {pending} within "
                    f"{timeout_s:g} s; its stderr ends with:\n{self.stderr_tail()}"
                )
            pending = [port for port in pending if not _accepts(self.host, port)]
            if pending:
                time.sleep(_POLL_S)


def _accepts(host: str, port: int) -> bool:
    """Whether ``host:port`` accepts a TCP connection now (closed at once)."""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.5):
        return True
    return False
