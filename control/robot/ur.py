"""The real UR5e behind the :class:`~control.robot.protocol.Robot` Protocol, on ur_rtde 1.6.5.

:class:`URRobot` maps every Protocol method onto one ur_rtde call with the same arguments,
units and semantics (docs/ur-backend.md; facts in UR-RTDE.md). It adds what ur_rtde leaves to
its caller:

* **Connecting is explicit**: :meth:`URRobot.connect` (or :meth:`URRobot.open`) probes the
  three ports ur_rtde needs with a timeout, builds ``RTDEReceiveInterface`` then
  ``RTDEControlInterface`` (which uploads ur_rtde's control script), and applies the script
  settings. Tests inject a recording fake at the ur_rtde boundary through ``interfaces=``.
* **Script settings**: the uploaded script starts with force-mode damping 0.025, gain
  scaling 0.5 and no watchdog; a script upload removes all watchdogs. After
  :meth:`~URRobot.connect`, :meth:`~URRobot.reupload_script` and :meth:`~URRobot.reconnect`
  the backend applies ``forceModeSetDamping``, ``forceModeSetGainScaling`` and
  ``setWatchdog``, in that order, with the values last accepted through the Protocol
  (initially :class:`URConfig`'s: the paper's 0.1 / 1.0). A refusal raises
  :class:`RobotUnavailable` naming the call, after stopping the script, so that no control
  script runs with the script's own defaults or without a watchdog.
* **Every result checked**: a command ur_rtde refuses returns ``False`` (the Protocol
  contract), logged once per distinct cause. An exception from the binding (``RuntimeError``
  on a lost connection) is caught and logged, the link is marked down and ``False``
  returned; from then on only the stops (:meth:`~URRobot.force_mode_stop`,
  :meth:`~URRobot.speed_stop`, :meth:`~URRobot.stop_l`) are still sent, everything else
  returns ``False`` without a call until :meth:`~URRobot.reconnect` succeeds.
* **Watchdog keeper**: the watchdog runs from the moment ``setWatchdog`` returns, and the
  owner's first period may come much later (the worker still builds its tracker; a loaded
  machine): at 50 Hz the UR emulator stopped the program 22 ms after connect. So after
  :meth:`~URRobot.connect`, :meth:`~URRobot.reupload_script` and :meth:`~URRobot.reconnect`
  a thread kicks the watchdog (``kickWatchdog`` at 4× its frequency) until the owner's next
  binding call: any command or stop, :meth:`~URRobot.init_period`, a re-upload, a
  reconnect or :meth:`~URRobot.close` stops and joins it first, so the bindings are never
  called from two threads at once (reads go through the receive interface meanwhile). No
  motion has been commanded while it runs; a kick refused or raising ends it (the next
  status shows why). From the owner's first command on, the watchdog guards the owner.
* **Settings gate**: whenever the backend sees that the control script may have restarted
  without it (program not running, an interface disconnected, no new RTDE data, a binding
  exception; ur_rtde's own reconnect after a socket error re-uploads its script),
  commands other than the stops return ``False`` until a re-upload or reconnect has applied
  the settings again. Force mode never runs with settings this backend did not apply, and a
  program found running when the link comes back, which those settings were not applied to
  (ur_rtde's own re-upload, without our watchdog), is stopped by :meth:`~URRobot.status`.
* **No stale readings**: reads return NaN-filled arrays (6,) when the link is down, the
  RTDE timestamp has not advanced for :attr:`URConfig.stale_after_s` (ur_rtde's getters
  keep returning the last sample for up to its 2.5 s read deadline), or the reading is
  malformed. :func:`control.controller.measure` rejects NaN, which the loop turns into a
  fault; the last good reading is never returned.
* **Status and events**: :meth:`~URRobot.status` maps unknown enum values to safe ones
  (STOPPED, UNDEFINED_SAFETY_MODE) and logs them; :meth:`~URRobot.poll_events` returns
  typed, human-readable events (protective stop, emergency stop, program stopped,
  connection lost/restored, ...) for the worker to forward.
* **The period**: ur_rtde's ``initPeriod``/``waitPeriod`` (steady clock, i.e. the
  monotonic clock; sleep then spin; the GIL released). Their ``datetime.timedelta`` is
  converted to float seconds and back at microsecond resolution.

Realtime commands (``speed_l``, ``servo_l``, ``force_mode``, ``kick_watchdog``) validate
their arguments and make exactly one non-blocking binding call. The others block in
ur_rtde's ready/done handshake (≈ 8-15 ms; ``move_l`` until the move ends): keep them out of
the 500 Hz loop. Arguments are validated at this boundary (shapes, finiteness, ur_rtde's
ranges) and NaN is refused with :class:`~control.errors.InvalidInput` before anything is
sent; numpy arrays go to the bindings as lists of Python floats (ints for the selection).

Not thread-safe: one owner (the controller worker) calls it. Importing this module does not
import ur_rtde; only the default interface factory does, inside a function.
"""

# ruff: noqa: N802  (the binding Protocols below mirror ur_rtde's camelCase method names)

from __future__ import annotations

import enum
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from types import TracebackType
from typing import Protocol, cast

import numpy as np

from control.arrays import ArrayLike, FloatArray, as_array, as_float, float_field
from control.errors import CoilPilotError, InvalidInput
from control.robot.protocol import RobotStatus, RuntimeState, SafetyMode

_log = logging.getLogger(__name__)

MAX_FREQUENCY_HZ = 500.0
"""RTDE's highest rate on e-Series [Hz]."""
MIN_WATCHDOG_HZ = 10.0
"""SAFETY.md requirement 7: the RTDE watchdog runs at ≥ 10 Hz."""
MAX_TOOL_SPEED = 3.0
"""ur_rtde's client-side range check on tool speeds [m/s] (UR-RTDE.md)."""
MAX_TOOL_ACCELERATION = 150.0
"""ur_rtde's client-side range check on tool accelerations [m/s²] (UR-RTDE.md)."""
SERVO_LOOKAHEAD_RANGE_S = (0.03, 0.2)
"""ur_rtde's range for the servo lookahead time [s]."""
SERVO_GAIN_RANGE = (100.0, 2000.0)
"""ur_rtde's range for the servo gain."""
DASHBOARD_PORT = 29999
UR_PORTS = ((DASHBOARD_PORT, "dashboard"), (30004, "RTDE"), (30003, "script"))
"""The controller ports RTDEControlInterface opens (UR-RTDE.md), probed before connecting."""
KEEPER_KICKS_PER_WATCHDOG_PERIOD = 4
"""The watchdog keeper kicks this many times per watchdog period (module docstring)."""
PROGRAM_START_TIMEOUT_S = 5.0
"""[s] how long :meth:`URRobot.reupload_script` waits for the re-uploaded program to run
before applying the settings (ur_rtde's reuploadScript returns as soon as the script is
sent)."""
_KEEPER_JOIN_S = 2.0
"""[s] how long a hand-over waits for the keeper's kick in progress (kicks do not block)."""


class ControlFlag(enum.IntFlag):
    """``RTDEControlInterface`` flags used here, with ur_rtde 1.6.5's values (a test checks
    them against the installed module)."""

    UPLOAD_SCRIPT = 1
    """Upload ur_rtde's control script on connect (ur_rtde's default)."""
    VERBOSE = 4
    """ur_rtde prints its progress to stdout."""
    UPPER_RANGE_REGISTERS = 8
    """Use RTDE registers 24-47 (when a fieldbus owns 0-23)."""


class RobotUnavailable(CoilPilotError):
    """The robot cannot be reached, set up or used: connecting failed, a script setting was
    refused after connect/re-upload/reconnect (the message names the call), or the robot is
    used before :meth:`URRobot.connect`."""


@dataclass(frozen=True)
class URConfig:
    """How to reach and set up the UR5e (docs/ur-backend.md).

    Attributes:
        host: the controller's address (IP or host name), non-empty, no spaces.
        frequency: RTDE rate [Hz] for both interfaces and the control period
            (``1/frequency``), in (0, 500] with a whole number of milliseconds per period
            (ur_rtde's ``waitPeriod`` truncates to whole ms). 500 = the 2 ms period.
        upper_range_registers: use registers 24-47 (``FLAG_UPPER_RANGE_REGISTERS``, and
            ``use_upper_range_registers`` for the receive interface): needed when a fieldbus
            (e.g. an EtherNet/IP or PROFINET adapter) owns registers 0-23.
        verbose: ur_rtde's own progress output (``FLAG_VERBOSE``, receive ``verbose``).
        watchdog_min_frequency_hz: ``setWatchdog`` rate [Hz] in [10, frequency]: the
            script stops when no command or kick arrives for ``1/f`` s. Default 50 (20 ms).
        force_mode_damping: ``forceModeSetDamping`` in [0, 1]; the paper's 0.1 (the
            script's own is 0.025).
        force_mode_gain_scaling: ``forceModeSetGainScaling`` in [0, 2]; the paper's 1.0
            (the script's own is 0.5).
        connect_timeout_s: per-port timeout [s] of the reachability probe, in (0, 60].
        stale_after_s: RTDE data whose timestamp has not advanced for this long [s] counts
            as lost (reads NaN, status disconnected), in [2 periods, 2.5 s]. Default 50 ms.
        close_deceleration: ``speedStop`` deceleration [m/s²] in :meth:`URRobot.close`, in
            (0, 150]; 10, ur_rtde's default and the ``stopl(10)`` of its forceModeStop.
    """

    host: str
    frequency: float = MAX_FREQUENCY_HZ
    upper_range_registers: bool = False
    verbose: bool = False
    watchdog_min_frequency_hz: float = 50.0
    force_mode_damping: float = 0.1
    force_mode_gain_scaling: float = 1.0
    connect_timeout_s: float = 2.0
    stale_after_s: float = 0.05
    close_deceleration: float = 10.0

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise InvalidInput(f"URConfig.host must be a non-empty string, got {self.host!r}")
        host = self.host.strip()
        if any(c.isspace() for c in host):
            raise InvalidInput(f"URConfig.host must not contain spaces, got {self.host!r}")
        object.__setattr__(self, "host", host)
        frequency = float_field(self, "frequency", low=0.0, high=MAX_FREQUENCY_HZ, low_open=True)
        period_ms = 1000.0 / frequency
        if abs(period_ms - round(period_ms)) > 1e-9:
            raise InvalidInput(
                f"URConfig.frequency must give a whole number of milliseconds per period "
                f"(e.g. 500, 250, 125), got {frequency:g} Hz ({period_ms:g} ms)"
            )
        for name in ("upper_range_registers", "verbose"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInput(f"URConfig.{name} must be a bool, got {getattr(self, name)!r}")
        float_field(self, "watchdog_min_frequency_hz", low=MIN_WATCHDOG_HZ, high=frequency)
        float_field(self, "force_mode_damping", low=0.0, high=1.0)
        float_field(self, "force_mode_gain_scaling", low=0.0, high=2.0)
        float_field(self, "connect_timeout_s", low=0.0, high=60.0, low_open=True)
        float_field(self, "stale_after_s", low=2.0 / frequency, high=2.5)
        float_field(self, "close_deceleration", low=0.0, high=MAX_TOOL_ACCELERATION, low_open=True)

    @property
    def period_s(self) -> float:
        """The control period [s] (``1/frequency``)."""
        return 1.0 / self.frequency


def control_flags(config: URConfig) -> int:
    """The ``RTDEControlInterface`` flags for ``config``: upload the script, plus
    UPPER_RANGE_REGISTERS / VERBOSE only when asked."""
    flags = ControlFlag.UPLOAD_SCRIPT
    if config.upper_range_registers:
        flags |= ControlFlag.UPPER_RANGE_REGISTERS
    if config.verbose:
        flags |= ControlFlag.VERBOSE
    return int(flags)


# --------------------------------------------------------------------------- the binding boundary


class ControlInterface(Protocol):
    """The subset of ``rtde_control.RTDEControlInterface`` (ur_rtde 1.6.5) this backend calls.

    A test checks that every method named here exists on the installed binding.
    """

    def speedL(self, xd: list[float], acceleration: float, time_s: float, /) -> bool: ...

    def servoL(
        self,
        pose: list[float],
        speed: float,
        acceleration: float,
        time_s: float,
        lookahead_time: float,
        gain: float,
        /,
    ) -> bool: ...

    def forceMode(
        self,
        task_frame: list[float],
        selection_vector: list[int],
        wrench: list[float],
        force_type: int,
        limits: list[float],
        /,
    ) -> bool: ...

    def kickWatchdog(self) -> bool: ...

    def moveL(
        self, pose: list[float], speed: float, acceleration: float, asynchronous: bool, /
    ) -> bool: ...

    def forceModeStop(self) -> bool: ...

    def forceModeSetDamping(self, damping: float, /) -> bool: ...

    def forceModeSetGainScaling(self, scaling: float, /) -> bool: ...

    def zeroFtSensor(self) -> bool: ...

    def speedStop(self, a: float, /) -> bool: ...

    def stopL(self, a: float, asynchronous: bool, /) -> None: ...

    def setWatchdog(self, min_frequency: float, /) -> bool: ...

    def initPeriod(self) -> timedelta: ...

    def waitPeriod(self, t_cycle_start: timedelta, /) -> None: ...

    def isProgramRunning(self) -> bool: ...

    def isConnected(self) -> bool: ...

    def reuploadScript(self) -> bool: ...

    def reconnect(self) -> bool: ...

    def stopScript(self) -> None: ...

    def disconnect(self) -> None: ...


class ReceiveInterface(Protocol):
    """The subset of ``rtde_receive.RTDEReceiveInterface`` (ur_rtde 1.6.5) this backend calls."""

    def getActualTCPPose(self) -> list[float]: ...

    def getActualTCPForce(self) -> list[float]: ...

    def getActualTCPSpeed(self) -> list[float]: ...

    def getActualQ(self) -> list[float]: ...

    def getTimestamp(self) -> float: ...

    def getRuntimeState(self) -> int: ...

    def getSafetyMode(self) -> int: ...

    def isConnected(self) -> bool: ...

    def reconnect(self) -> bool: ...

    def disconnect(self) -> None: ...


InterfaceFactory = Callable[[URConfig, int], tuple[ControlInterface, ReceiveInterface]]
"""``(config, control_flags) -> (control_interface, receive_interface)``, both connected."""


def probe(host: str, ports: tuple[tuple[int, str], ...], timeout_s: float) -> None:
    """Open and close a TCP connection to each port, so that an unreachable robot fails fast.

    ur_rtde's constructors block (holding the GIL) while they connect, so a timeout cannot
    be put around them from Python; this probe runs first.

    Raises:
        RobotUnavailable: a port did not accept a connection within ``timeout_s`` [s].
    """
    for port, name in ports:
        try:
            with socket.create_connection((host, port), timeout=timeout_s):
                pass
        except OSError as exc:
            raise RobotUnavailable(
                f"cannot reach the UR controller at {host}:{port} ({name} port) within "
                f"{timeout_s:g} s: {exc}; check the robot's IP address, the network cable "
                "and that the controller is booted"
            ) from exc


def _bindings() -> tuple[type, type]:
    """The ur_rtde classes ``(RTDEControlInterface, RTDEReceiveInterface)``, imported here."""
    import rtde_control  # noqa: PLC0415  (hardware client, imported lazily: pyproject contracts)
    import rtde_receive  # noqa: PLC0415

    return rtde_control.RTDEControlInterface, rtde_receive.RTDEReceiveInterface


def rtde_interfaces(config: URConfig, flags: int) -> tuple[ControlInterface, ReceiveInterface]:
    """The default :data:`InterfaceFactory`: probe, then the real ur_rtde interfaces.

    The receive interface is built first (it only reads); then the control interface, which
    connects to the dashboard, RTDE and script ports and uploads its control script. If the
    control interface fails, the receive interface is disconnected before re-raising.
    """
    probe(config.host, UR_PORTS, config.connect_timeout_s)
    control_class, receive_class = _bindings()
    receive = receive_class(
        config.host, config.frequency, [], config.verbose, config.upper_range_registers
    )
    try:
        control = control_class(config.host, config.frequency, flags)
    except BaseException:
        try:
            receive.disconnect()
        except Exception:
            _log.exception("RTDEReceiveInterface.disconnect failed after a failed connect")
        raise
    return cast(ControlInterface, control), cast(ReceiveInterface, receive)


# --------------------------------------------------------------------------- events


class RobotEventKind(enum.Enum):
    """What changed in the robot's status between two :meth:`URRobot.poll_events`."""

    CONNECTION_LOST = "connection_lost"
    CONNECTION_RESTORED = "connection_restored"
    EMERGENCY_STOP = "emergency_stop"
    EMERGENCY_STOP_RELEASED = "emergency_stop_released"
    PROTECTIVE_STOP = "protective_stop"
    PROTECTIVE_STOP_CLEARED = "protective_stop_cleared"
    SAFETY_MODE_CHANGED = "safety_mode_changed"
    PROGRAM_STOPPED = "program_stopped"
    PROGRAM_RUNNING = "program_running"
    UNRECOGNISED_VALUE = "unrecognised_value"


@dataclass(frozen=True)
class RobotEvent:
    """One change, for the operator and the event log.

    Attributes:
        kind: what happened.
        message: one human-readable sentence with the values.
        status: the status in which it was seen.
    """

    kind: RobotEventKind
    message: str
    status: RobotStatus


_NOMINAL = RobotStatus(RuntimeState.PLAYING, SafetyMode.NORMAL, True, True, math.nan)
"""What the first poll after connect compares with: stops already present are reported."""


def _unknown_status() -> RobotStatus:
    """The status while the values cannot be read (link down, closed, stale data)."""
    return RobotStatus(
        RuntimeState.STOPPED, SafetyMode.UNDEFINED_SAFETY_MODE, False, False, math.nan
    )


def status_changes(previous: RobotStatus, current: RobotStatus) -> tuple[RobotEvent, ...]:
    """Events for the safety-mode and program changes from ``previous`` to ``current``
    (both read while connected; the connection itself is :meth:`URRobot.poll_events`'s)."""
    events: list[RobotEvent] = []
    before, now = previous.safety_mode, current.safety_mode
    if now is not before:
        change = f"safety mode {before.name} -> {now.name}"
        if current.emergency_stopped and not previous.emergency_stopped:
            kind, text = RobotEventKind.EMERGENCY_STOP, f"emergency stop ({change})"
        elif current.protective_stopped and not previous.protective_stopped:
            kind, text = RobotEventKind.PROTECTIVE_STOP, f"protective stop ({change})"
        elif previous.emergency_stopped and not current.emergency_stopped:
            kind, text = (
                RobotEventKind.EMERGENCY_STOP_RELEASED,
                f"emergency stop released ({change})",
            )
        elif previous.protective_stopped and not current.protective_stopped:
            kind, text = (
                RobotEventKind.PROTECTIVE_STOP_CLEARED,
                f"protective stop cleared ({change})",
            )
        else:
            kind, text = RobotEventKind.SAFETY_MODE_CHANGED, change
        events.append(RobotEvent(kind, text, current))
    was_running = previous.program_running and previous.runtime_state is RuntimeState.PLAYING
    running = current.program_running and current.runtime_state is RuntimeState.PLAYING
    program = (
        f"runtime state {current.runtime_state.name}, program running "
        f"{current.program_running} (was {previous.runtime_state.name}, "
        f"{previous.program_running})"
    )
    if was_running and not running:
        events.append(
            RobotEvent(
                RobotEventKind.PROGRAM_STOPPED,
                f"the control program stopped: {program}; clear the cause, then re-upload "
                "the script",
                current,
            )
        )
    elif running and not was_running:
        events.append(
            RobotEvent(
                RobotEventKind.PROGRAM_RUNNING, f"the control program runs: {program}", current
            )
        )
    return tuple(events)


# --------------------------------------------------------------------------- the robot


class _WatchdogKeeper:
    """Kicks the watchdog from its own thread until :meth:`stop` (module docstring)."""

    def __init__(self, control: ControlInterface, period_s: float) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(control, period_s), name="ur-watchdog-keeper", daemon=True
        )
        self._thread.start()

    def _run(self, control: ControlInterface, period_s: float) -> None:
        while not self._stop.is_set():
            try:
                ok = control.kickWatchdog()
            except Exception as exc:
                _log.warning(
                    "watchdog keeper: kickWatchdog raised %s: %s; keeper stopped",
                    type(exc).__name__,
                    exc,
                )
                return
            if ok is not True:
                _log.warning("watchdog keeper: kickWatchdog returned %r; keeper stopped", ok)
                return
            self._stop.wait(period_s)

    def stop(self) -> None:
        """Stop kicking; returns once no kick is in progress."""
        self._stop.set()
        self._thread.join(_KEEPER_JOIN_S)
        if self._thread.is_alive():
            _log.error("the watchdog keeper did not stop within %g s", _KEEPER_JOIN_S)


REUPLOAD_ATTEMPTS = 2
"""How often :meth:`URRobot.reupload_script` uploads when the settings are refused right after
an upload (a program ur_rtde's own background reconnect replaced or stopped)."""
_UNWATCHED_STOP_WAIT_S = 3.0
"""[s] the most a re-upload waits for a dashboard stop in progress (its timeout is 2 s)."""


class _LinkLost(Exception):
    """Internal: a binding call raised; the link is already marked down."""


class URRobot:
    """The UR5e through ur_rtde 1.6.5; satisfies :class:`~control.robot.protocol.Robot`.

    Module docstring for the behaviour; docs/ur-backend.md for the set-up.

    Args:
        config: how to reach and set up the robot.
        interfaces: ``(config, flags) -> (control, receive)``; default
            :func:`rtde_interfaces` (the real ur_rtde). Tests pass a recording fake.
        clock: monotonic clock [s] used only for the freshness of RTDE data.
        watchdog_keeper: kick the watchdog from a thread between connect (re-upload,
            reconnect) and the owner's first call (module docstring). None (default): on
            with the real ur_rtde, off with injected ``interfaces`` (a recording fake then
            sees only the owner's calls, in order).
        program_stopper: ``host -> reply``: stops the UR's program independently of
            ur_rtde, for a program found running without our settings (:meth:`status`);
            default :func:`dashboard_stop`. Tests pass a recording fake.
    """

    def __init__(
        self,
        config: URConfig,
        *,
        interfaces: InterfaceFactory | None = None,
        clock: Callable[[], float] = time.monotonic,
        watchdog_keeper: bool | None = None,
        program_stopper: Callable[[str], str] | None = None,
    ) -> None:
        if not isinstance(config, URConfig):
            raise InvalidInput(f"config must be a URConfig, got {type(config).__name__}")
        self._config = config
        self._factory: InterfaceFactory = rtde_interfaces if interfaces is None else interfaces
        self._clock = clock
        self._control: ControlInterface | None = None
        self._receive: ReceiveInterface | None = None
        self._closed = False
        self._link_error: str | None = None
        self._settings_confirmed = False
        self._link_was_down = False
        self._damping = config.force_mode_damping
        self._gain_scaling = config.force_mode_gain_scaling
        self._watchdog_hz = config.watchdog_min_frequency_hz
        self._logged: set[tuple[str, str]] = set()
        self._last_timestamp = math.nan
        self._last_data_s = -math.inf
        self._unrecognised: tuple[str, ...] = ()
        self._reported_unrecognised: tuple[str, ...] = ()
        self._reference = _NOMINAL
        self._was_connected = True
        self._use_keeper = interfaces is None if watchdog_keeper is None else watchdog_keeper
        self._keeper: _WatchdogKeeper | None = None
        self._program_stopper = dashboard_stop if program_stopper is None else program_stopper
        self._unwatched_stop: threading.Thread | None = None

    @classmethod
    def open(
        cls,
        config: URConfig,
        *,
        interfaces: InterfaceFactory | None = None,
        clock: Callable[[], float] = time.monotonic,
        watchdog_keeper: bool | None = None,
        program_stopper: Callable[[str], str] | None = None,
    ) -> URRobot:
        """A connected robot (:meth:`connect` called); usable as ``with URRobot.open(c) as r``."""
        robot = cls(
            config,
            interfaces=interfaces,
            clock=clock,
            watchdog_keeper=watchdog_keeper,
            program_stopper=program_stopper,
        )
        robot.connect()
        return robot

    def __enter__(self) -> URRobot:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ backend-only API

    @property
    def config(self) -> URConfig:
        """The configuration."""
        return self._config

    @property
    def link_error(self) -> str | None:
        """Why the link was marked down (the binding exception), ``None`` while it is up."""
        return self._link_error

    @property
    def settings_confirmed(self) -> bool:
        """Damping, gain scaling and watchdog are known to be applied to the running script."""
        return self._settings_confirmed

    @property
    def keeping_watchdog(self) -> bool:
        """The watchdog keeper runs (connected, no call from the owner since; module
        docstring)."""
        return self._keeper is not None

    def connect(self) -> None:
        """Connect both interfaces (the control interface uploads its script), then apply
        damping, gain scaling and the watchdog (blocking, seconds).

        From the moment this returns the watchdog runs; the watchdog keeper kicks it until
        the owner's first command or :meth:`init_period` (module docstring), from then on a
        command or :meth:`kick_watchdog` must reach the robot at ≥
        ``watchdog_min_frequency_hz``.

        Raises:
            RobotUnavailable: the robot is unreachable, ur_rtde could not connect (e.g.
                Remote Control is off on the pendant), a setting was refused (the script is
                then stopped and both interfaces disconnected, so connect may be retried),
                or this robot was closed or is already connected.
        """
        if self._closed:
            raise RobotUnavailable("connect: this URRobot was closed; create a new one")
        if self._control is not None:
            raise RobotUnavailable("connect: already connected")
        host = self._config.host
        try:
            control, receive = self._factory(self._config, control_flags(self._config))
        except RobotUnavailable:
            raise
        except Exception as exc:
            raise RobotUnavailable(
                f"could not connect to the UR controller at {host}: {type(exc).__name__}: "
                f"{exc} (is Remote Control enabled on the pendant?)"
            ) from exc
        self._control, self._receive = control, receive
        self._link_error = None
        self._last_timestamp, self._last_data_s = math.nan, self._clock()
        try:
            self._apply_settings(control, "connect")
        except RobotUnavailable:
            self._disconnect(control, receive)
            self._control = self._receive = None
            raise
        _log.info(
            "connected to the UR controller at %s (flags %d)", host, control_flags(self._config)
        )

    def reupload_script(self) -> bool:
        """Upload ur_rtde's control script again (reuploadScript) and re-apply damping, gain
        scaling and the watchdog (blocking). The recovery after a protective stop (released
        on the pendant) or a watchdog stop.

        Returns:
            False if the link is down (call :meth:`reconnect`), the robot is closed, or
            ur_rtde refused the upload.

        Raises:
            RobotUnavailable: a setting was refused after the upload (the script is stopped
                again), or called before :meth:`connect`.
        """
        call = "reuploadScript"
        self._hand_over()
        control = self._connected_control(call)
        if control is None:
            return False
        if self._link_error is not None:
            return self._refuse(call, f"the link is down ({self._link_error}); reconnect()")
        self._await_unwatched_stop()
        self._link_was_down = False  # the program uploaded now is ours: not to be stopped
        for attempt in range(1, REUPLOAD_ATTEMPTS + 1):
            if not self._check(call, self._invoke(call, control.reuploadScript)):
                return False
            self._await_program()
            try:
                self._apply_settings(control, call)
            except RobotUnavailable:
                if attempt == REUPLOAD_ATTEMPTS or self._link_error is not None:
                    raise
                # Seen against the emulator after a stall: ur_rtde's own background
                # reconnect replaced or stopped the program just uploaded.
                _log.warning("%s: the settings were refused right after it; once more", call)
            else:
                return True
        return False  # not reached: the last attempt returns or raises

    def reconnect(self) -> bool:
        """Reconnect whichever interface is disconnected, re-upload the control script when
        the program is not running (the RTDE watchdog stopped it while the link was down, or
        :meth:`status` stopped the one ur_rtde uploaded by itself when it reconnected in the
        background), and re-apply damping, gain scaling and the watchdog (blocking).

        Returns:
            False if an interface could not reconnect or the link broke again while the
            settings were applied (the link stays down: try again), or the robot is closed.

        Raises:
            RobotUnavailable: a setting was refused after reconnecting (the script is
                stopped), or called before :meth:`connect`.
        """
        self._hand_over()
        control = self._connected_control("reconnect")
        if control is None:
            return False
        receive = self._receive
        if receive is None:  # connect() sets both or neither
            raise RobotUnavailable("reconnect: no receive interface")
        for name, interface in (
            ("RTDEReceiveInterface.reconnect", receive),
            ("RTDEControlInterface.reconnect", control),
        ):
            try:
                ok = interface.isConnected() is True or interface.reconnect() is True
            except Exception as exc:
                self._mark_lost(name, exc)
                return self._refuse(name, f"raised {type(exc).__name__}: {exc}", cause="raised")
            if not ok:
                return self._refuse(name, "failed (robot unreachable); the link stays down")
        self._link_error = None
        self._await_unwatched_stop()
        self._link_was_down = False  # what runs from now on gets our settings next
        self._last_timestamp, self._last_data_s = math.nan, self._clock()
        if not self._program_playing(receive):
            # The program stopped while the link was down (the RTDE watchdog does that) and
            # ur_rtde's own reconnect, done in the background, does not restart it.
            call = "reuploadScript"
            if not self._check(call, self._invoke(call, control.reuploadScript)):
                return False
            self._await_program()
        try:
            self._apply_settings(control, "reconnect")
        except RobotUnavailable:
            if self._link_down():  # the link broke again meanwhile: still down
                return False
            raise
        return True

    def _link_down(self) -> bool:
        """Whether a binding call has marked the link down since it was last restored."""
        return self._link_error is not None

    def _program_playing(self, receive: ReceiveInterface) -> bool:
        """Whether RTDE reports the runtime state PLAYING (False when it cannot be read)."""
        try:
            return bool(receive.getRuntimeState() == RuntimeState.PLAYING)
        except Exception as exc:
            self._mark_lost("getRuntimeState", exc)
            return False

    def poll_events(self) -> tuple[RobotEvent, ...]:
        """Read :meth:`status` and return what changed since the previous poll.

        The first poll after :meth:`connect` compares with a nominal status (connected,
        PLAYING, NORMAL), so a stop already present is reported. While disconnected only
        CONNECTION_LOST is reported (the values are unknown); on restore, the changes are
        taken against the last status read while connected.
        """
        current = self.status()
        events: list[RobotEvent] = []
        if not current.connected:
            if self._was_connected:
                if self._closed:
                    cause = "the robot was closed"
                else:
                    cause = self._link_error or "no live RTDE data or an interface disconnected"
                events.append(
                    RobotEvent(
                        RobotEventKind.CONNECTION_LOST,
                        f"connection to the UR controller at {self._config.host} lost: {cause}",
                        current,
                    )
                )
            self._was_connected = False
        else:
            if not self._was_connected:
                events.append(
                    RobotEvent(
                        RobotEventKind.CONNECTION_RESTORED,
                        f"connection to the UR controller at {self._config.host} restored",
                        current,
                    )
                )
            self._was_connected = True
            events.extend(status_changes(self._reference, current))
            self._reference = current
        for note in self._unrecognised:
            if note not in self._reported_unrecognised:
                events.append(
                    RobotEvent(
                        RobotEventKind.UNRECOGNISED_VALUE,
                        f"the controller reported an unrecognised {note}",
                        current,
                    )
                )
        self._reported_unrecognised = self._unrecognised
        return tuple(events)

    # ------------------------------------------------------------------ state (RTDE receive)

    def tcp_pose(self) -> FloatArray:
        """TCP pose ``[x, y, z, rx, ry, rz]`` (6,) [m, rad] in the base (getActualTCPPose);
        NaN (6,) when no live reading exists (module docstring). Non-blocking."""
        return self._read("getActualTCPPose", lambda r: r.getActualTCPPose())

    def tcp_force(self) -> FloatArray:
        """Wrench at the TCP ``[fx, fy, fz, tx, ty, tz]`` (6,) [N, N·m] in **base** axes
        (getActualTCPForce), as the UR reports it; NaN (6,) when no live reading exists.

        The rotation into the tool frame (for the paper's τ_c) is done by
        :func:`control.compliance.wrench_tool_from_base`, not here. Non-blocking.
        """
        return self._read("getActualTCPForce", lambda r: r.getActualTCPForce())

    def tcp_speed(self) -> FloatArray:
        """TCP twist ``[vx, vy, vz, wx, wy, wz]`` (6,) [m/s, rad/s], base (getActualTCPSpeed);
        NaN (6,) when no live reading exists. Non-blocking."""
        return self._read("getActualTCPSpeed", lambda r: r.getActualTCPSpeed())

    def joint_positions(self) -> FloatArray:
        """Joint angles (6,) [rad], base to wrist 3 (getActualQ); NaN (6,) when no live
        reading exists. Non-blocking."""
        return self._read("getActualQ", lambda r: r.getActualQ())

    def status(self) -> RobotStatus:
        """Runtime state and safety mode (receive getRuntimeState / getSafetyMode), program
        running (control isProgramRunning), connection (both isConnected, live RTDE data, no
        binding exception), timestamp (getTimestamp [s]). Non-blocking.

        Unknown enum values map to STOPPED / UNDEFINED_SAFETY_MODE and are logged once. While
        the values cannot be read the status is STOPPED, UNDEFINED_SAFETY_MODE, not running,
        disconnected, timestamp NaN. A status that is not connected and running also clears
        :attr:`settings_confirmed`.

        Raises:
            RobotUnavailable: called before :meth:`connect`.
        """
        receive = self._receive
        control = self._control
        if control is None or receive is None:
            if self._closed:
                return _unknown_status()
            raise RobotUnavailable("status: not connected; call connect() first")
        self._unrecognised = ()
        if self._closed or self._link_error is not None:
            self._settings_confirmed = False
            self._link_was_down = True
            return _unknown_status()
        try:
            timestamp = self._query("getTimestamp", receive.getTimestamp)
            receive_up = self._query("RTDEReceiveInterface.isConnected", receive.isConnected)
            control_up = self._query("RTDEControlInterface.isConnected", control.isConnected)
            running = control_up is True and (
                self._query("isProgramRunning", control.isProgramRunning) is True
            )
            if not (receive_up is True and self._fresh(timestamp)):
                self._settings_confirmed = False
                self._link_was_down = True
                return _unknown_status()
            runtime = self._runtime_state(self._query("getRuntimeState", receive.getRuntimeState))
            safety = self._safety_mode(self._query("getSafetyMode", receive.getSafetyMode))
        except _LinkLost:
            return _unknown_status()
        connected = control_up is True
        if not connected:
            self._link_was_down = True
        elif running and self._link_was_down and not self._settings_confirmed:
            running = self._stop_unconfirmed_program()
        status = RobotStatus(runtime, safety, running, connected, float(cast(float, timestamp)))
        if not (connected and running) or status.protective_stopped or status.emergency_stopped:
            # A stop the UR made ends our program's settings too (the recovery re-uploads):
            # seen here before the program itself reads as stopped, it already gates motion.
            self._settings_confirmed = False
        return status

    def _stop_unconfirmed_program(self) -> bool:
        """The link is back and a program runs that our settings were never applied to:
        ur_rtde 1.6.5 reconnects by itself after a drop and uploads its control script
        again, a program without our RTDE watchdog. Stop it over the UR's dashboard, in a
        thread of its own: ur_rtde's stopScript blocked for up to 300 s here while it was
        reconnecting (seen against the emulator), and this runs inside the 500 Hz loop.
        Motion needs :meth:`reupload_script` or :meth:`reconnect` anyway (both wait for this
        stop first, so that it never lands on the program they upload). Returns False: the
        program is being stopped."""
        _log.warning(
            "the link to %s is back with a control script running that our settings "
            "(watchdog, damping, gain scaling) were not applied to: stopping it over the "
            "dashboard; reupload_script() or reconnect() before motion",
            self._config.host,
        )
        self._link_was_down = False  # one stop per return of the link
        if self._unwatched_stop is None or not self._unwatched_stop.is_alive():
            self._unwatched_stop = threading.Thread(
                target=self._stop_over_dashboard, name="ur-unwatched-stop", daemon=True
            )
            self._unwatched_stop.start()
        return False

    def _stop_over_dashboard(self) -> None:
        try:
            reply = self._program_stopper(self._config.host)
        except Exception as exc:  # a thread of its own: say it, never die silently
            _log.error(
                "the unwatched program on %s could not be stopped over the dashboard (%s): it "
                "runs without our watchdog; stop it on the teach pendant",
                self._config.host,
                exc,
            )
        else:
            _log.warning("the unwatched program on %s: dashboard said %r", self._config.host, reply)

    def _await_unwatched_stop(self) -> None:
        """Let a dashboard stop in progress finish before a program of ours is uploaded."""
        stop = self._unwatched_stop
        if stop is not None and stop.is_alive():
            stop.join(_UNWATCHED_STOP_WAIT_S)
            if stop.is_alive():
                _log.error(
                    "the dashboard stop of the unwatched program did not end within %g s",
                    _UNWATCHED_STOP_WAIT_S,
                )

    # ------------------------------------------------------------------ realtime commands

    def speed_l(self, twist_base: FloatArray, acceleration: float, time_s: float) -> bool:
        """Accelerate to the TCP twist (6,) [m/s, rad/s], base axes (speedL), at
        ``acceleration`` [m/s², (0, 150]]; ``time_s`` [s] ≥ 0 (0: keep the twist).
        Realtime: returns at once."""
        twist = _vector6(twist_base, "twist_base")
        accel = _acceleration(acceleration, "acceleration")
        duration = as_float(time_s, "time_s", low=0.0)
        return self._send("speedL", lambda c: c.speedL(twist, accel, duration))

    def servo_l(
        self,
        ur_pose: FloatArray,
        speed: float,
        acceleration: float,
        time_s: float,
        lookahead_s: float,
        gain: float,
    ) -> bool:
        """Servo the TCP toward ``ur_pose`` (6,) [m, rad], base (servoL): ``time_s`` [s] ≥ 0,
        ``lookahead_s`` in [0.03, 0.2] s, ``gain`` in [100, 2000]; ``speed`` and
        ``acceleration`` (≥ 0) are unused by UR. ur_rtde's script runs IK + servoj (it can
        jump IK branches; UR-RTDE.md): prefer :meth:`speed_l`. Realtime: returns at once."""
        pose = _vector6(ur_pose, "ur_pose")
        v = as_float(speed, "speed", low=0.0)
        a = as_float(acceleration, "acceleration", low=0.0)
        duration = as_float(time_s, "time_s", low=0.0)
        lookahead = as_float(
            lookahead_s,
            "lookahead_s",
            low=SERVO_LOOKAHEAD_RANGE_S[0],
            high=SERVO_LOOKAHEAD_RANGE_S[1],
        )
        k = as_float(gain, "gain", low=SERVO_GAIN_RANGE[0], high=SERVO_GAIN_RANGE[1])
        return self._send("servoL", lambda c: c.servoL(pose, v, a, duration, lookahead, k))

    def force_mode(
        self,
        task_frame: FloatArray,
        selection: FloatArray,
        wrench: FloatArray,
        force_type: int,
        limits: FloatArray,
    ) -> bool:
        """Enter or update force mode (forceMode): ``task_frame`` (6,) UR pose in the base,
        ``selection`` (6,) of 0/1 (sent as ints), ``wrench`` (6,) [N, N·m] in task axes that
        the robot applies to its environment, ``force_type`` 1-3, ``limits`` (6,) ≥ 0
        (speeds on compliant axes, deviations on the others). Realtime: returns at once;
        refused while the script settings are not confirmed."""
        frame = _vector6(task_frame, "task_frame")
        chosen = as_array(selection, (6,), "selection")
        if not bool(np.all((chosen == 0.0) | (chosen == 1.0))):
            raise InvalidInput(f"selection must hold only 0 and 1, got {chosen.tolist()}")
        mask = [int(v) for v in chosen]
        command = _vector6(wrench, "wrench")
        bounds = as_array(limits, (6,), "limits")
        if bool(np.any(bounds < 0.0)):
            raise InvalidInput(f"limits must be ≥ 0, got {bounds.tolist()}")
        if isinstance(force_type, bool) or not isinstance(force_type, int | np.integer):
            raise InvalidInput(f"force_type must be an integer 1, 2 or 3, got {force_type!r}")
        kind = int(force_type)
        if kind not in (1, 2, 3):
            raise InvalidInput(f"force_type must be 1, 2 or 3, got {kind}")
        box = bounds.tolist()
        return self._send("forceMode", lambda c: c.forceMode(frame, mask, command, kind, box))

    def kick_watchdog(self) -> bool:
        """Tell the RTDE watchdog the controller is alive (kickWatchdog). Realtime."""
        return self._send("kickWatchdog", lambda c: c.kickWatchdog())

    # ------------------------------------------------------------------ blocking commands

    def move_l(self, ur_pose: FloatArray, speed: float, acceleration: float) -> bool:
        """Move linearly to ``ur_pose`` (6,) [m, rad] at ``speed`` [m/s, (0, 3]] with
        ``acceleration`` [m/s², (0, 150]] (moveL, synchronous). Blocking until the move ends."""
        pose = _vector6(ur_pose, "ur_pose")
        v = as_float(speed, "speed", low=0.0, high=MAX_TOOL_SPEED, low_open=True)
        a = _acceleration(acceleration, "acceleration")
        return self._send("moveL", lambda c: c.moveL(pose, v, a, False))

    def force_mode_stop(self) -> bool:
        """Leave force mode; ur_rtde's script then brakes with ``stopl(10)`` (forceModeStop).
        Blocking. A stop: sent even while the link is marked down."""
        return self._send("forceModeStop", lambda c: c.forceModeStop(), stop=True)

    def force_mode_set_damping(self, damping: float) -> bool:
        """Force-mode damping in [0, 1] (forceModeSetDamping); the value re-applied after
        every upload or reconnect from then on. Blocking."""
        value = as_float(damping, "damping", low=0.0, high=1.0)
        ok = self._send("forceModeSetDamping", lambda c: c.forceModeSetDamping(value))
        if ok:
            self._damping = value
        return ok

    def force_mode_set_gain_scaling(self, scaling: float) -> bool:
        """Force-mode gain scaling in [0, 2] (forceModeSetGainScaling); re-applied likewise.
        Blocking."""
        value = as_float(scaling, "scaling", low=0.0, high=2.0)
        ok = self._send("forceModeSetGainScaling", lambda c: c.forceModeSetGainScaling(value))
        if ok:
            self._gain_scaling = value
        return ok

    def zero_ft_sensor(self) -> bool:
        """Subtract the present F/T reading from later ones (zeroFtSensor); out of contact.
        Blocking."""
        return self._send("zeroFtSensor", lambda c: c.zeroFtSensor())

    def speed_stop(self, deceleration: float) -> bool:
        """Decelerate a speed_l motion to rest at ``deceleration`` [m/s², (0, 150]]
        (speedStop). Blocking. A stop: sent even while the link is marked down."""
        a = _acceleration(deceleration, "deceleration")
        return self._send("speedStop", lambda c: c.speedStop(a), stop=True)

    def stop_l(self, deceleration: float) -> bool:
        """Decelerate any linear motion to rest at ``deceleration`` [m/s², (0, 150]] (stopL,
        synchronous). Blocking. ur_rtde 1.6.5's stopL returns nothing: True means it
        returned without an exception. A stop: sent even while the link is marked down."""
        a = _acceleration(deceleration, "deceleration")
        return self._send("stopL", lambda c: c.stopL(a, False), stop=True, returns_none=True)

    def set_watchdog(self, min_frequency_hz: float) -> bool:
        """Stop the UR program if no command or kick arrives at ``min_frequency_hz`` [Hz, in
        [10, frequency]] (setWatchdog); re-applied after every upload or reconnect from then
        on. Blocking."""
        value = as_float(
            min_frequency_hz, "min_frequency_hz", low=MIN_WATCHDOG_HZ, high=self._config.frequency
        )
        ok = self._send("setWatchdog", lambda c: c.setWatchdog(value))
        if ok:
            self._watchdog_hz = value
        return ok

    # ------------------------------------------------------------------ the control period

    def init_period(self) -> float:
        """Start of a control period: ur_rtde's initPeriod (steady = monotonic clock) [s].

        Raises:
            RobotUnavailable: called before :meth:`connect`, or the binding failed.
        """
        self._hand_over()
        control = self._require_control("initPeriod")
        try:
            start = control.initPeriod()
        except Exception as exc:
            raise RobotUnavailable(f"initPeriod raised {type(exc).__name__}: {exc}") from exc
        if not isinstance(start, timedelta):
            raise RobotUnavailable(f"initPeriod returned {start!r}, not a datetime.timedelta")
        return start.total_seconds()

    def wait_period(self, t_start: float) -> None:
        """Wait until one period (``1/frequency``) after ``t_start`` [s] (waitPeriod: sleep,
        then spin; releases the GIL).

        Raises:
            InvalidInput: ``t_start`` is not finite.
            RobotUnavailable: called before :meth:`connect`, or the binding failed.
        """
        start = timedelta(seconds=as_float(t_start, "t_start"))
        control = self._require_control("waitPeriod")
        try:
            control.waitPeriod(start)
        except Exception as exc:
            raise RobotUnavailable(f"waitPeriod raised {type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        """Stop and release the robot: forceModeStop, speedStop(close_deceleration),
        stopScript, then disconnect both interfaces (blocking). Every step is attempted even
        if an earlier one fails (each failure logged); safe to call twice."""
        if self._closed:
            return
        self._hand_over()
        self._closed = True
        self._settings_confirmed = False
        control, receive = self._control, self._receive
        if control is not None and receive is not None:
            self._shutdown(control, receive)
            _log.info("closed the connection to the UR controller at %s", self._config.host)

    # ------------------------------------------------------------------ internals

    def _await_program(self) -> None:
        """Wait until RTDE reports the runtime state PLAYING (at most
        :data:`PROGRAM_START_TIMEOUT_S`): ur_rtde 1.6.5's reuploadScript returns once the
        script is sent, and a command before the program runs is refused (found with the UR
        emulator). On timeout the settings are applied anyway and their refusal raises."""
        receive = self._receive
        if receive is None:
            return
        deadline = time.monotonic() + PROGRAM_START_TIMEOUT_S
        try:
            sent_at = receive.getTimestamp()
        except Exception as exc:
            self._mark_lost("getTimestamp", exc)
            return
        while True:
            try:
                # a sample from after the upload: the one before may still say PLAYING
                fresh = receive.getTimestamp() > sent_at
                state = receive.getRuntimeState()
            except Exception as exc:
                self._mark_lost("getRuntimeState", exc)
                return
            if fresh and state == RuntimeState.PLAYING:
                return
            if time.monotonic() > deadline:
                _log.warning(
                    "the re-uploaded program did not run within %g s (runtime state %r)",
                    PROGRAM_START_TIMEOUT_S,
                    state,
                )
                return
            time.sleep(self._config.period_s)

    def _hand_over(self) -> None:
        """The owner calls the bindings: stop the watchdog keeper first (module docstring)."""
        keeper, self._keeper = self._keeper, None
        if keeper is not None:
            keeper.stop()

    def _require_control(self, call: str) -> ControlInterface:
        if self._control is None:
            raise RobotUnavailable(f"{call}: not connected; call connect() first")
        return self._control

    def _connected_control(self, call: str) -> ControlInterface | None:
        """The control interface; None (refusal logged) after close; raises before connect."""
        if self._closed:
            self._refuse(call, "the robot is closed")
            return None
        return self._require_control(call)

    def _apply_settings(self, control: ControlInterface, after: str) -> None:
        """forceModeSetDamping, forceModeSetGainScaling, setWatchdog, each checked.

        Raises:
            RobotUnavailable: a step was refused or raised; the script has been stopped.
        """
        self._settings_confirmed = False
        steps: tuple[tuple[str, float, Callable[[float], object]], ...] = (
            ("forceModeSetDamping", self._damping, control.forceModeSetDamping),
            ("forceModeSetGainScaling", self._gain_scaling, control.forceModeSetGainScaling),
            ("setWatchdog", self._watchdog_hz, control.setWatchdog),
        )
        for call, value, method in steps:
            try:
                result = method(value)
            except Exception as exc:
                self._mark_lost(call, exc)
                problem = f"raised {type(exc).__name__}: {exc} after {after}"
            else:
                if result is True:
                    continue
                problem = (
                    f"was refused after {after} (ur_rtde returned {result!r}: program not "
                    "running, protective or emergency stop, or a timeout)"
                )
            message = f"{call}({value:g}) {problem}; the control script is stopped"
            _log.error("%s", message)
            self._stop_script(control)
            raise RobotUnavailable(message)
        self._settings_confirmed = True
        self._link_was_down = False
        self._logged.clear()
        if self._use_keeper:
            period_s = 1.0 / (KEEPER_KICKS_PER_WATCHDOG_PERIOD * self._watchdog_hz)
            self._keeper = _WatchdogKeeper(control, period_s)
        _log.info(
            "after %s: force-mode damping %g, gain scaling %g, watchdog %g Hz",
            after,
            self._damping,
            self._gain_scaling,
            self._watchdog_hz,
        )

    def _stop_script(self, control: ControlInterface) -> None:
        try:
            control.stopScript()
        except Exception:
            _log.exception("stopScript failed")

    def _shutdown(self, control: ControlInterface, receive: ReceiveInterface) -> None:
        """forceModeStop, speedStop, stopScript, then both disconnects; every step attempted."""
        deceleration = self._config.close_deceleration
        self._steps(
            (
                ("forceModeStop", control.forceModeStop),
                ("speedStop", lambda: control.speedStop(deceleration)),
                ("stopScript", control.stopScript),
            )
        )
        self._disconnect(control, receive)

    def _disconnect(self, control: ControlInterface, receive: ReceiveInterface) -> None:
        self._steps(
            (
                ("RTDEControlInterface.disconnect", control.disconnect),
                ("RTDEReceiveInterface.disconnect", receive.disconnect),
            )
        )

    def _steps(self, steps: tuple[tuple[str, Callable[[], object]], ...]) -> None:
        """Attempt every step, logging each failure (a raise or a False)."""
        for call, step in steps:
            try:
                result = step()
            except Exception as exc:
                _log.warning("%s failed while closing: %s: %s", call, type(exc).__name__, exc)
                continue
            if result is False:
                _log.warning("%s was refused while closing", call)

    def _refuse(self, call: str, reason: str, *, cause: str | None = None) -> bool:
        """Log ``call: reason`` once per distinct ``cause`` (default: the reason) until the
        settings are next applied; returns False."""
        key = (call, reason if cause is None else cause)
        if key not in self._logged:
            self._logged.add(key)
            _log.warning("%s not executed: %s", call, reason)
        return False

    def _mark_lost(self, call: str, exc: Exception) -> None:
        cause = f"{call} raised {type(exc).__name__}: {exc}"
        if self._link_error is None:
            self._link_error = cause
            _log.error("link to the UR controller marked down: %s", cause)
        self._settings_confirmed = False

    def _invoke(self, call: str, action: Callable[[], object]) -> object:
        """Call the binding; an exception marks the link down and yields ``None``."""
        try:
            return action()
        except Exception as exc:
            self._mark_lost(call, exc)
            return None

    def _check(self, call: str, result: object) -> bool:
        if result is True:
            return True
        if self._link_error is not None and result is None:
            return self._refuse(call, f"the link is down ({self._link_error})")
        return self._refuse(
            call,
            f"ur_rtde returned {result!r} (program not running, protective or emergency stop, "
            "or ur_rtde timed out)",
        )

    def _send(
        self,
        call: str,
        action: Callable[[ControlInterface], object],
        *,
        stop: bool = False,
        returns_none: bool = False,
    ) -> bool:
        """One command: gate, call, check (module docstring)."""
        self._hand_over()
        control = self._connected_control(call)
        if control is None:
            return False
        if not stop:
            if self._link_error is not None:
                return self._refuse(call, f"the link is down ({self._link_error}); reconnect()")
            if not self._settings_confirmed:
                return self._refuse(
                    call,
                    "the script settings (damping, gain scaling, watchdog) are not confirmed "
                    "since the program or link was seen down; reupload_script() or reconnect()",
                )
        try:
            result = action(control)
        except Exception as exc:
            self._mark_lost(call, exc)
            return self._refuse(
                call, f"raised {type(exc).__name__}: {exc}", cause=type(exc).__name__
            )
        if returns_none and result is None:
            return True
        return self._check(call, result)

    def _query(self, call: str, getter: Callable[[], object]) -> object:
        """A status read; a binding exception marks the link down and raises _LinkLost."""
        try:
            return getter()
        except Exception as exc:
            self._mark_lost(call, exc)
            raise _LinkLost(call) from exc

    def _fresh(self, timestamp: object) -> bool:
        """Whether RTDE data is live: its timestamp advanced within ``stale_after_s``."""
        if isinstance(timestamp, bool) or not isinstance(timestamp, int | float):
            self._refuse("getTimestamp", f"returned {timestamp!r}, not a number")
            return False
        value = float(timestamp)
        if not math.isfinite(value):
            self._refuse("getTimestamp", f"returned {value}")
            return False
        now = self._clock()
        if value != self._last_timestamp:
            self._last_timestamp, self._last_data_s = value, now
        if now - self._last_data_s > self._config.stale_after_s:
            self._settings_confirmed = False
            self._refuse(
                "RTDE receive",
                f"no new data for more than {self._config.stale_after_s:g} s (timestamp "
                f"{value:g} s)",
            )
            return False
        return True

    def _read(self, call: str, getter: Callable[[ReceiveInterface], object]) -> FloatArray:
        receive = self._receive
        if receive is None:
            if self._closed:
                return _nan6()
            raise RobotUnavailable(f"{call}: not connected; call connect() first")
        if self._closed:
            self._refuse(call, "the robot is closed")
            return _nan6()
        if self._link_error is not None:
            self._refuse(call, f"the link is down ({self._link_error}); reading NaN")
            return _nan6()
        try:
            timestamp = receive.getTimestamp()
            values = getter(receive)
        except Exception as exc:
            self._mark_lost(call, exc)
            return _nan6()
        if not self._fresh(timestamp):
            return _nan6()
        try:
            return as_array(cast(ArrayLike, values), (6,), call)
        except InvalidInput as exc:
            self._refuse(call, f"malformed reading, NaN returned: {exc}", cause="malformed")
            return _nan6()

    def _runtime_state(self, value: object) -> RuntimeState:
        try:
            return RuntimeState(cast(int, value))
        except (ValueError, TypeError):
            note = f"runtime state {value!r} (taken as STOPPED)"
            self._unrecognised += (note,)
            self._refuse("getRuntimeState", f"unrecognised value {value!r}, taken as STOPPED")
            return RuntimeState.STOPPED

    def _safety_mode(self, value: object) -> SafetyMode:
        try:
            return SafetyMode(cast(int, value))
        except (ValueError, TypeError):
            note = f"safety mode {value!r} (taken as UNDEFINED_SAFETY_MODE)"
            self._unrecognised += (note,)
            self._refuse(
                "getSafetyMode", f"unrecognised value {value!r}, taken as UNDEFINED_SAFETY_MODE"
            )
            return SafetyMode.UNDEFINED_SAFETY_MODE


def _nan6() -> FloatArray:
    return np.full(6, np.nan)


def _vector6(value: FloatArray, name: str) -> list[float]:
    """A finite (6,) vector as a list of Python floats (what the bindings take)."""
    result: list[float] = as_array(value, (6,), name).tolist()
    return result


def _acceleration(value: float, name: str) -> float:
    return as_float(value, name, low=0.0, high=MAX_TOOL_ACCELERATION, low_open=True)


def dashboard_stop(host: str, timeout_s: float = 2.0) -> str:
    """Stop the UR's running program over its dashboard server (port 29999, a connection of
    its own, independent of RTDE and of ur_rtde): the UR brakes the arm. Used when the
    controller worker is gone and nothing else may stop a program (a crashed worker's
    ``finally:`` never ran, and ur_rtde may have uploaded a program without our watchdog).

    Returns:
        The UR's reply ("Stopped" when it stopped or nothing ran).

    Raises:
        RobotUnavailable: the dashboard could not be reached or did not answer in time.
    """
    timeout = as_float(timeout_s, "timeout_s", low=0.0, low_open=True)
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout) as conn:
            reader = conn.makefile("rb")
            reader.readline()  # the greeting
            conn.sendall(b"stop\n")
            return reader.readline().decode("utf-8", "replace").strip()
    except OSError as exc:
        raise RobotUnavailable(f"dashboard stop at {host}:{DASHBOARD_PORT} failed: {exc}") from exc
