"""Clients of the emulator-only dashboard commands: the stylus guide and fault injection.

:class:`EmulatorStylusGuide` is what the worker's tracker is when it runs against an emulator
process: the OpenIGTLink tracker (or any :class:`~control.tracker.protocol.Tracker`) for the
frames, plus :class:`~control.tracker.protocol.StylusGuide` over the emulator's dashboard
port (``coilpilot stylus hold <point>`` / ``coilpilot stylus release``,
:mod:`sim.ur_emulator.extensions`), so that the worker's Digitize command works unchanged.
:class:`EmulatorFaults` injects faults into a running emulator (tests, benches).

Each command opens a short dashboard connection (greeting, one line, one reply, close), so
nothing is held open between digitizations and a restarted emulator needs no reconnect.
"""

from __future__ import annotations

import socket

from control.errors import CoilPilotError, InvalidInput
from control.tracker.protocol import Tracker, TrackerFrame
from sim.ur_emulator import extensions

DASHBOARD_PORT = 29999
"""The UR dashboard port (``server.DASHBOARD_PORT``; not imported from there, so that this
client, which runs in the console's worker, does not load MuJoCo and the twin)."""
DEFAULT_TIMEOUT_S = 15.0
"""[s] a command's connect and reply deadline; the emulator itself gives up after 10 s when
its control loop is inside a blocking command."""


class EmulatorUnavailable(CoilPilotError):
    """The emulator's dashboard port could not be reached or did not answer."""


class EmulatorCommandFailed(CoilPilotError):
    """The emulator refused a ``coilpilot ...`` command (the message is its reply)."""


def emulator_command(
    host: str, command: str, *, port: int = DASHBOARD_PORT, timeout_s: float = DEFAULT_TIMEOUT_S
) -> str:
    """Send one emulator-only command (``coilpilot ...``) and return the text after
    ``coilpilot ok: ``.

    Args:
        host: the emulator's address.
        command: the full line, e.g. ``"coilpilot stylus hold NAS"`` (no newline).
        port: the dashboard port.
        timeout_s: connect and reply deadline [s] (> 0).

    Raises:
        InvalidInput: ``command`` is not an emulator-only command or spans lines.
        EmulatorUnavailable: no connection or no reply within ``timeout_s``.
        EmulatorCommandFailed: the emulator answered ``coilpilot error: ...``.
    """
    if "\n" in command or not extensions.is_extension(command):
        raise InvalidInput(
            f"command must be one line starting with {extensions.PREFIX!r}, got {command!r}"
        )
    if not timeout_s > 0.0:
        raise InvalidInput(f"timeout_s must be > 0, got {timeout_s}")
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as conn:
            reader = conn.makefile("rb")
            reader.readline()  # the greeting
            conn.sendall(command.encode() + b"\n")
            reply = reader.readline().decode("utf-8", "replace").strip()
    except OSError as exc:
        raise EmulatorUnavailable(
            f"the UR emulator's dashboard at {host}:{port} did not answer {command!r}: {exc}"
        ) from exc
    if reply.startswith(extensions.OK.strip()):
        return reply[len(extensions.OK) :]
    if reply.startswith(extensions.ERROR.strip()):
        raise EmulatorCommandFailed(reply[len(extensions.ERROR) :])
    raise EmulatorUnavailable(
        f"the dashboard at {host}:{port} answered {command!r} with {reply!r}: not a CoilPilot "
        "UR emulator (a real controller does not know emulator commands)"
    )


class EmulatorStylusGuide:
    """A tracker with the emulator's simulated hand (module docstring); satisfies both
    ``Tracker`` (delegating to ``tracker``) and ``StylusGuide`` (over the dashboard).

    Args:
        tracker: where the frames come from (the OpenIGTLink tracker on the emulator).
        host: the emulator's address.
        port: its dashboard port.
        timeout_s: per-command deadline [s].
    """

    def __init__(
        self,
        tracker: Tracker,
        host: str,
        *,
        port: int = DASHBOARD_PORT,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> None:
        if not timeout_s > 0.0:
            raise InvalidInput(f"timeout_s must be > 0, got {timeout_s}")
        self._tracker, self._host, self._port, self._timeout_s = tracker, host, port, timeout_s

    @property
    def tracker(self) -> Tracker:
        """The tracker the frames come from."""
        return self._tracker

    def tool_names(self) -> tuple[str, ...]:
        """The tracker's tools."""
        return self._tracker.tool_names()

    def latest_frame(self) -> TrackerFrame | None:
        """The tracker's newest frame."""
        return self._tracker.latest_frame()

    def close(self) -> None:
        """Close the tracker (the emulator's hand keeps what it holds)."""
        self._tracker.close()

    def guide_stylus(self, point: str) -> None:
        """Hold the stylus tip on ``point`` (a landmark or ``"scalp"``) in the emulator.

        Raises:
            InvalidInput: an unknown point (the emulator's message lists the names) or a
                point name with spaces.
            EmulatorUnavailable: the emulator did not answer.
        """
        if not isinstance(point, str) or not point or point.split() != [point]:
            raise InvalidInput(f"point must be one word (a landmark or 'scalp'), got {point!r}")
        try:
            self._command(f"stylus hold {point}")
        except EmulatorCommandFailed as exc:
            raise InvalidInput(str(exc)) from exc

    def release_stylus(self) -> None:
        """Take the stylus out of view.

        Raises:
            EmulatorUnavailable: the emulator did not answer.
        """
        self._command("stylus release")

    def _command(self, words: str) -> str:
        return emulator_command(
            self._host, f"{extensions.PREFIX} {words}", port=self._port, timeout_s=self._timeout_s
        )


class EmulatorFaults:
    """Faults injected into a running emulator (:mod:`sim.ur_emulator.extensions`).

    Every method raises :class:`EmulatorUnavailable` when the emulator does not answer and
    :class:`EmulatorCommandFailed` when it refuses.

    Args:
        host: the emulator's address.
        port: its dashboard port.
        timeout_s: per-command deadline [s].
    """

    def __init__(
        self, host: str, *, port: int = DASHBOARD_PORT, timeout_s: float = DEFAULT_TIMEOUT_S
    ) -> None:
        self._host, self._port, self._timeout_s = host, port, timeout_s

    def protective_stop(self) -> str:
        """Protective-stop the robot (recovery: ``unlock protective stop`` after 5 s, then
        re-upload the script)."""
        return self._fault("protective-stop")

    def emergency_stop(self) -> str:
        """Press the robot's emergency stop: program stopped, safety mode
        ROBOT_EMERGENCY_STOP, robot powered off."""
        return self._fault("emergency-stop")

    def release_emergency_stop(self) -> str:
        """Pull the emergency stop out: safety mode NORMAL, the robot stays powered off
        (dashboard ``power on``, ``brake release``, then re-upload)."""
        return self._fault("emergency-stop release")

    def drop_rtde(self) -> str:
        """Close every RTDE connection, as a pulled cable would (recovery: reconnect)."""
        return self._fault("drop-rtde")

    def stall(self, duration_s: float) -> str:
        """Stop the emulator's control loop for ``duration_s`` [s] (0.001-10, whole ms): no
        physics, no RTDE output, no tracker frames. Returns once the stall has begun and
        ended (the reply is sent after it)."""
        ms = round(duration_s * 1e3)
        if not 1 <= ms <= extensions.MAX_STALL_MS:
            raise InvalidInput(f"duration_s must be in [0.001, 10] s, got {duration_s}")
        return emulator_command(
            self._host,
            f"{extensions.PREFIX} fault stall {ms}",
            port=self._port,
            timeout_s=self._timeout_s + ms / 1e3,
        )

    def _fault(self, words: str) -> str:
        return emulator_command(
            self._host,
            f"{extensions.PREFIX} fault {words}",
            port=self._port,
            timeout_s=self._timeout_s,
        )
