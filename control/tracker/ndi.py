"""NDI Polaris Vega backend over the network, on scikit-surgerynditracker.

:class:`NDIVegaTracker` satisfies ``control.tracker.protocol.Tracker``. It drives
``sksurgerynditracker.nditracker.NDITracker`` (1.0.6, imported lazily) with ``"tracker type":
"vega"``, one ROM file per tool, no smoothing and 4x4 matrices. Facts from that library's
source, and what follows from them:

* ``NDITracker(configuration)`` connects in its constructor (it first runs the system
  ``ping`` once, then INIT, loads the ROM files into port handles, enables them); it blocks
  and raises IOError/OSError/KeyError/ValueError on failure. :class:`NDIVegaTracker` connects
  in its constructor too and raises :class:`NDIConnectionError`.
* ``get_frame()`` sends one BX (or TX) request and blocks on the network reply. A background
  thread polls it at ``poll_rate_hz``; :meth:`~NDIVegaTracker.latest_frame` returns the
  newest frame under a lock and never blocks.
* It returns five lists, one entry per port handle: handles, host timestamps
  (``time.time()`` at the request), the tracker's frame numbers, 4x4 matrices (translation in
  mm; NaN rotation and translation when the tool is missing or disabled) and "quality", the
  RMS marker fit error in mm (NaN when missing). Handles map to tools through
  ``get_tool_descriptions()`` (the description of a ROM-file tool is its path).
* The frame number is the tracker's own (60 Hz on the Vega ST); a frame is published only
  when it differs from the last one (polling faster than the camera repeats frames).
  ``t_tracker_s = frame_number / frame_rate_hz``: the tracker's clock; the host timestamps
  are wall-clock request times and are not used.
* Port status bits (NDI's "out of volume" and "partially out of volume") are read by ndicapi
  but not returned by ``get_frame()``, so this backend cannot tell OUT_OF_VOLUME: a visible
  tool is always OK, never falsely OUT_OF_VOLUME (docs/trackers.md).
* ``get_frame()`` does not check ndicapi's error state, so a lost link may not raise; a
  frame number that does not advance for ``reconnect_after_s`` is treated like an exception.

Validation: a matrix with NaN anywhere is MISSING (not seen); a finite one must be rigid
within ``rotation_tolerance`` (then projected onto the nearest rotation) with a finite,
non-negative quality, and pass :func:`~control.tracker.protocol.validate_tool_pose`, or the
tool is MISSING for that frame and the rejection counted (:meth:`~NDIVegaTracker.stats`) and
logged when a tool starts and stops being rejected.

Failures: an exception in the polling thread (from ``get_frame``, or output this module cannot
read) is logged with its traceback, the tracker is marked disconnected
(:meth:`~NDIVegaTracker.latest_frame` re-issues the last frame with every tool MISSING), the
device is released and the thread reconnects every ``retry_interval_s`` until it succeeds or
:meth:`~NDIVegaTracker.close` is called; every failed attempt is logged. The thread never ends
on its own.

Poses are in NDI's native camera frame (the measurement volume at negative z; the twin's
``sim/polaris.py`` looks along +z instead): only mm become m.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from control.arrays import float_field
from control.errors import CoilPilotError, InvalidInput
from control.tracker.protocol import (
    MISSING_TOOL,
    ToolPose,
    TrackerFrame,
    measured_tool_pose,
)

logger = logging.getLogger(__name__)

MM = 1e-3
"""Metres per millimetre (NDI reports translations and quality in mm)."""

_JOIN_TIMEOUT_S = 10.0
"""How long :meth:`NDIVegaTracker.close` waits for the polling thread [s]: a ``get_frame`` in
progress has to return first (ndicapi's network timeouts are seconds)."""


class NDIConnectionError(CoilPilotError):
    """The NDI tracker could not be connected, or its tools do not match the configuration."""


class Rejection(enum.StrEnum):
    """Why a finite tool pose from the tracker was not used (keys of the rejection counters)."""

    BAD_SHAPE = "bad_shape"
    """The tracking entry is not a 4x4 matrix."""
    BAD_QUALITY = "bad_quality"
    """The fit error (quality) is NaN, inf or negative while the pose is finite."""
    NOT_RIGID = "not_rigid"
    """The matrix is not a rigid transform within the tolerance."""
    NOT_REPORTED = "not_reported"
    """The tool's port handle is absent from the frame."""


class NDITrackerLike(Protocol):
    """The part of ``sksurgerynditracker.nditracker.NDITracker`` this backend calls."""

    def start_tracking(self) -> None:
        """TSTART: start tracking."""
        ...

    def stop_tracking(self) -> None:
        """TSTOP: stop tracking."""
        ...

    def get_frame(self) -> Sequence[Sequence[Any]]:
        """Handles, host timestamps, frame numbers, 4x4 matrices [mm], qualities [mm]."""
        ...

    def get_tool_descriptions(self) -> Sequence[Sequence[Any]]:
        """Port handles and their descriptions (the ROM path for a ROM-file tool)."""
        ...

    def close(self) -> None:
        """Close the connection."""
        ...


TrackerFactory = Callable[[dict[str, Any]], NDITrackerLike]
"""Builds a connected NDI tracker from an ``NDITracker`` configuration dictionary."""


@dataclass(frozen=True)
class NDIVegaConfig:
    """A Polaris Vega on the network and the tools it tracks.

    Attributes:
        host: the Vega's host name or IP address (non-empty).
        rom_files: tool name -> path of its ROM (tool definition) file; the tools of every
            frame, in this order. Paths must be distinct; they are checked to exist when the
            tracker connects, not here. A copy is kept (paths as ``str``): treat it as
            read-only.
        port: the Vega's TCP port, an int in [1, 65535]; 8765 (NDI's default).
        poll_rate_hz: how often ``get_frame`` is requested [Hz] (> 0). Default 120 Hz, twice
            the camera rate, so that no frame is skipped; repeats are dropped by frame number.
        frame_rate_hz: rate of the tracker's frame counter [Hz] (> 0); 60 Hz on the Vega ST
            (SAFETY.md). ``t_tracker_s = frame_number / frame_rate_hz``.
        max_age_s: when no new frame has arrived for this long (host monotonic clock), every
            tool is MISSING [s]; more than one frame period. Default 0.1 s (SAFETY.md req 3).
        reconnect_after_s: a frame number that has not advanced for this long counts as a
            lost link: release and reconnect [s] (>= max_age_s). Default 2 s.
        retry_interval_s: wait between reconnection attempts [s] (> 0). Default 1 s.
        rotation_tolerance: largest accepted ``|RᵀR − I|`` element and ``|det R − 1|`` of a
            rotation from the tracker, in (0, 1e-3]; accepted ones are projected onto the
            nearest rotation. Default 1e-5 (float quaternions stay far inside).
    """

    host: str
    rom_files: Mapping[str, str | os.PathLike[str]]
    port: int = 8765
    poll_rate_hz: float = 120.0
    frame_rate_hz: float = 60.0
    max_age_s: float = 0.1
    reconnect_after_s: float = 2.0
    retry_interval_s: float = 1.0
    rotation_tolerance: float = 1e-5

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise InvalidInput(f"NDIVegaConfig.host must be a non-empty string, got {self.host!r}")
        port = self.port
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise InvalidInput(f"NDIVegaConfig.port must be an int in [1, 65535], got {port!r}")
        object.__setattr__(self, "rom_files", _rom_map(self.rom_files))
        float_field(self, "poll_rate_hz", low=0.0, low_open=True)
        rate = float_field(self, "frame_rate_hz", low=0.0, low_open=True)
        max_age = float_field(self, "max_age_s", low=0.0, low_open=True)
        if not max_age > 1.0 / rate:
            raise InvalidInput(
                f"NDIVegaConfig.max_age_s must exceed one frame period (1/frame_rate_hz = "
                f"{1.0 / rate:g} s), got {max_age:g}: every tool would flicker MISSING"
            )
        float_field(self, "reconnect_after_s", low=max_age)
        float_field(self, "retry_interval_s", low=0.0, low_open=True)
        float_field(self, "rotation_tolerance", low=0.0, high=1e-3, low_open=True)

    def tracker_configuration(self) -> dict[str, Any]:
        """The ``NDITracker`` configuration dictionary (ROM files in tool order, no smoothing:
        its rolling mean would average a missing tool's NaN away into an old pose)."""
        return {
            "tracker type": "vega",
            "ip address": self.host,
            "port": self.port,
            "romfiles": list(self.rom_files.values()),
            "use quaternions": False,
            "smoothing buffer": 1,
        }


def _rom_map(value: object) -> dict[str, str]:
    """Validated copy of tool -> ROM path (message: NDIVegaConfig.rom_files)."""
    if not isinstance(value, Mapping) or not value:
        raise InvalidInput(
            f"NDIVegaConfig.rom_files must be a non-empty mapping tool name -> ROM file path, "
            f"got {value!r}"
        )
    roms: dict[str, str] = {}
    for tool, path in value.items():
        if not isinstance(tool, str) or not tool:
            raise InvalidInput(
                f"NDIVegaConfig.rom_files: tool names must be non-empty, got {tool!r}"
            )
        if not isinstance(path, str | os.PathLike) or not os.fspath(path):
            raise InvalidInput(
                f"NDIVegaConfig.rom_files[{tool!r}] must be a non-empty path, got {path!r}"
            )
        roms[tool] = str(os.fspath(path))
    if len(set(roms.values())) != len(roms):
        raise InvalidInput(f"NDIVegaConfig.rom_files: each tool needs its own ROM file, got {roms}")
    return roms


def check_rom_files(config: NDIVegaConfig) -> None:
    """Check that every tool's ROM file exists and is a file.

    Raises:
        InvalidInput: naming each tool whose file is missing or not a regular file.
    """
    bad = [
        f"{tool!r}: {path!r}" for tool, path in config.rom_files.items() if not os.path.isfile(path)
    ]
    if bad:
        raise InvalidInput(
            "ROM file not found or not a regular file for tool "
            + "; ".join(bad)
            + " (give each tool's NDI tool definition .rom file)"
        )


@dataclass(frozen=True)
class NDIStats:
    """What the polling thread has seen since the tracker was created.

    Attributes:
        frames: frames published (new frame numbers).
        errors: polling failures (exceptions, unreadable output, frame number stuck).
        reconnects: successful reconnections after a failure.
        rejected: :class:`Rejection` value -> tool poses rejected for it.
    """

    frames: int
    errors: int
    reconnects: int
    rejected: Mapping[str, int]


def convert_ndi_frame(
    output: Sequence[Any],
    handle_tools: Mapping[Hashable, str],
    *,
    frame_rate_hz: float,
    rotation_tolerance: float,
    t_received_ns: int,
) -> tuple[TrackerFrame, Mapping[str, Rejection]]:
    """One ``NDITracker.get_frame()`` result as a :class:`TrackerFrame` in metres.

    Args:
        output: ``(port_handles, time_stamps, frame_numbers, tracking, quality)``, one entry
            per port handle; tracking 4x4 [mm] with NaN when missing, quality RMS fit error
            [mm].
        handle_tools: port handle -> tool name; handles not in it are ignored, tools it names
            that the frame lacks are MISSING (:attr:`Rejection.NOT_REPORTED`).
        frame_rate_hz: rate of the frame counter [Hz]: ``t_tracker_s = frame / rate``.
        rotation_tolerance: see :class:`NDIVegaConfig`.
        t_received_ns: host ``time.monotonic_ns()`` of the reply.

    Returns:
        The frame (frame number: the largest of the configured tools'), and tool name -> why
        its finite pose was rejected (those tools are MISSING).

    Raises:
        InvalidInput: the output is not five equal-length sequences, or no configured tool
            has a whole, non-negative, finite frame number.
    """
    try:
        handles, _, numbers, tracking, quality = (list(part) for part in output)
    except (TypeError, ValueError):
        raise InvalidInput(
            "NDITracker.get_frame() must return 5 sequences (handles, timestamps, frame "
            f"numbers, tracking, quality), got {output!r}"
        ) from None
    if not len(handles) == len(numbers) == len(tracking) == len(quality):
        raise InvalidInput(
            "NDITracker.get_frame() returned lists of different lengths: "
            f"{len(handles)} handles, {len(numbers)} frame numbers, {len(tracking)} matrices, "
            f"{len(quality)} qualities"
        )
    tools: dict[str, ToolPose] = dict.fromkeys(handle_tools.values(), MISSING_TOOL)
    rejected: dict[str, Rejection] = {}
    seen: set[str] = set()
    frame_number = -1
    for handle, number, matrix, fit in zip(handles, numbers, tracking, quality, strict=True):
        tool = handle_tools.get(handle) if isinstance(handle, Hashable) else None
        if tool is None:
            continue
        seen.add(tool)
        frame_number = max(frame_number, _frame_number(number))
        pose, why = _tool_pose(matrix, fit, tool, rotation_tolerance)
        tools[tool] = pose
        if why is not None:
            rejected[tool] = why
    for tool in tools.keys() - seen:
        rejected[tool] = Rejection.NOT_REPORTED
    if frame_number < 0:
        raise InvalidInput(
            f"NDITracker.get_frame() gave no valid frame number for the configured tools "
            f"(frame numbers {numbers!r})"
        )
    frame = TrackerFrame(
        frame_number, frame_number / frame_rate_hz, t_received_ns, MappingProxyType(tools)
    )
    return frame, rejected


def _frame_number(value: Any) -> int:
    """A whole, finite, non-negative frame number as an int, or -1."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return -1
    if not (math.isfinite(number) and number >= 0.0 and number.is_integer()):
        return -1
    return int(number)


def _tool_pose(
    matrix: Any, fit: Any, tool: str, tolerance: float
) -> tuple[ToolPose, Rejection | None]:
    """One tool's pose [m] and fit error [m], MISSING when NaN; why it was rejected, if so."""
    try:
        T = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        return MISSING_TOOL, Rejection.BAD_SHAPE
    if T.shape != (4, 4):
        return MISSING_TOOL, Rejection.BAD_SHAPE
    if not np.all(np.isfinite(T)):
        return MISSING_TOOL, None
    try:
        fit_mm = float(fit)
    except (TypeError, ValueError):
        fit_mm = math.nan
    if not (math.isfinite(fit_mm) and fit_mm >= 0.0):
        return MISSING_TOOL, Rejection.BAD_QUALITY
    try:
        return measured_tool_pose(T, MM, fit_mm * MM, tool, tolerance), None
    except InvalidInput:
        return MISSING_TOOL, Rejection.NOT_RIGID


def _real_factory() -> TrackerFactory:
    from sksurgerynditracker.nditracker import (  # noqa: PLC0415 (lazy: architecture.md)
        NDITracker,
    )

    factory: TrackerFactory = NDITracker
    return factory


class NDIVegaTracker:
    """A Polaris Vega over the network (module docstring); satisfies ``Tracker``.

    Args:
        config: the tracker and its tools.
        tracker_factory: builds the connected device from an ``NDITracker`` configuration
            dictionary; default ``sksurgerynditracker.nditracker.NDITracker`` (tests inject a
            fake, the real one needs hardware).

    Raises:
        InvalidInput: a ROM file does not exist.
        NDIConnectionError: the tracker cannot be connected or started, or its port handles
            do not match the ROM files.
    """

    def __init__(
        self, config: NDIVegaConfig, tracker_factory: TrackerFactory | None = None
    ) -> None:
        check_rom_files(config)
        self._config = config
        self._names = tuple(config.rom_files)
        self._factory = tracker_factory if tracker_factory is not None else _real_factory()
        self._max_age_ns = round(config.max_age_s * 1e9)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        # Published under the lock.
        self._connected = False
        self._frame: TrackerFrame | None = None
        self._blank: TrackerFrame | None = None
        self._frames = 0
        self._errors = 0
        self._reconnects = 0
        self._rejected: dict[str, int] = {}
        # Polling thread only (after the constructor).
        self._tool_rejection: dict[str, tuple[Rejection, int]] = {}
        device, handle_tools = self._connect()
        self._connected = True
        self._thread = threading.Thread(
            target=self._run, args=(device, handle_tools), name="ndi-poller", daemon=True
        )
        self._thread.start()

    @property
    def config(self) -> NDIVegaConfig:
        """The configuration."""
        return self._config

    @property
    def connected(self) -> bool:
        """False from a polling failure until the reconnection succeeds, and after close."""
        return self._connected

    def tool_names(self) -> tuple[str, ...]:
        """The configured tools, in configuration order."""
        return self._names

    def latest_frame(self) -> TrackerFrame | None:
        """The newest frame, or ``None`` before the first; never blocks.

        While disconnected, or when no new frame has arrived for ``max_age_s`` (host
        monotonic clock), the last frame re-issued with every tool MISSING (same number).
        """
        with self._lock:
            frame, blank, connected = self._frame, self._blank, self._connected
        if frame is None or blank is None:
            return None
        if not connected or time.monotonic_ns() - frame.t_received_ns > self._max_age_ns:
            return blank
        return frame

    def stats(self) -> NDIStats:
        """Counters of frames, failures, reconnections and rejected poses so far."""
        with self._lock:
            return NDIStats(
                self._frames, self._errors, self._reconnects, MappingProxyType(dict(self._rejected))
            )

    def close(self) -> None:
        """Stop the polling thread (joined) and release the tracker; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._thread.join(_JOIN_TIMEOUT_S)
        if self._thread.is_alive():
            logger.error(
                "the NDI polling thread did not stop within %g s (a get_frame is still "
                "blocked; left as a daemon)",
                _JOIN_TIMEOUT_S,
            )

    # ------------------------------------------------------------------ connection

    def _connect(self) -> tuple[NDITrackerLike, dict[Hashable, str]]:
        """Build, map and start the device.

        Raises:
            NDIConnectionError: with the address and the library's reason.
        """
        cfg = self._config
        where = f"NDI Vega at {cfg.host}:{cfg.port}"
        try:
            device = self._factory(cfg.tracker_configuration())
        except Exception as exc:
            raise NDIConnectionError(f"could not connect to the {where}: {exc!r}") from exc
        try:
            handle_tools = self._map_handles(device)
            device.start_tracking()
        except Exception as exc:
            _release(device)
            if isinstance(exc, NDIConnectionError):
                raise
            raise NDIConnectionError(f"could not start tracking on the {where}: {exc!r}") from exc
        logger.info("tracking on the %s: %s", where, ", ".join(self._names))
        return device, handle_tools

    def _map_handles(self, device: NDITrackerLike) -> dict[Hashable, str]:
        """Port handle -> tool, from the device's tool descriptions (ROM paths)."""
        handles, descriptions = (list(part) for part in device.get_tool_descriptions())
        tool_of_path = {path: tool for tool, path in self._config.rom_files.items()}
        handle_tools: dict[Hashable, str] = {}
        for handle, description in zip(handles, descriptions, strict=True):
            tool = tool_of_path.get(description) if isinstance(description, str) else None
            if tool is None:
                logger.info(
                    "NDI port handle %r (%r) is not a configured tool: ignored", handle, description
                )
                continue
            if not isinstance(handle, Hashable) or handle in handle_tools:
                raise NDIConnectionError(
                    f"NDI port handle {handle!r} of tool {tool!r} is not a unique handle "
                    f"(handles: {handles!r})"
                )
            if tool in handle_tools.values():
                raise NDIConnectionError(f"tool {tool!r} was loaded into two port handles")
            handle_tools[handle] = tool
        missing = [tool for tool in self._names if tool not in handle_tools.values()]
        if missing:
            raise NDIConnectionError(
                f"the tracker has no port handle for tools {missing} (descriptions: "
                f"{descriptions!r}); check the ROM files"
            )
        return handle_tools

    # ------------------------------------------------------------------ polling thread

    def _run(self, device: NDITrackerLike | None, handle_tools: dict[Hashable, str]) -> None:
        """Poll at ``poll_rate_hz``; on failure release, mark disconnected, reconnect."""
        cfg = self._config
        period_s = 1.0 / cfg.poll_rate_hz
        stuck_ns = round(cfg.reconnect_after_s * 1e9)
        last_number: int | None = None
        advanced_ns = time.monotonic_ns()
        next_s = time.monotonic()
        try:
            while not self._stop.is_set():
                if device is None:
                    try:
                        device, handle_tools = self._connect()
                    except Exception as exc:
                        logger.warning(
                            "NDI reconnection failed (next attempt in %g s): %s",
                            cfg.retry_interval_s,
                            exc,
                        )
                        self._stop.wait(cfg.retry_interval_s)
                        continue
                    advanced_ns = time.monotonic_ns()
                    with self._lock:
                        self._connected = True
                        self._reconnects += 1
                try:
                    output = device.get_frame()
                    now_ns = time.monotonic_ns()
                    frame, rejected = convert_ndi_frame(
                        output,
                        handle_tools,
                        frame_rate_hz=cfg.frame_rate_hz,
                        rotation_tolerance=cfg.rotation_tolerance,
                        t_received_ns=now_ns,
                    )
                    if frame.frame_number != last_number:
                        if last_number is not None and frame.frame_number < last_number:
                            logger.warning(
                                "NDI frame number went back from %d to %d (tracker restarted?)",
                                last_number,
                                frame.frame_number,
                            )
                        last_number = frame.frame_number
                        advanced_ns = now_ns
                        self._publish(frame, rejected)
                    elif now_ns - advanced_ns > stuck_ns:
                        raise NDIConnectionError(
                            f"NDI frame number {last_number} has not advanced for "
                            f"{cfg.reconnect_after_s:g} s"
                        )
                except Exception:
                    logger.exception(
                        "NDI polling failed; tools are MISSING until the tracker is reconnected"
                    )
                    with self._lock:
                        self._connected = False
                        self._errors += 1
                    _release(device)
                    device = None
                    self._stop.wait(cfg.retry_interval_s)
                    continue
                next_s += period_s
                delay = next_s - time.monotonic()
                if delay > 0.0:
                    self._stop.wait(delay)
                else:
                    next_s = time.monotonic()  # behind: poll at once, do not burst
        finally:
            with self._lock:
                self._connected = False
            if device is not None:
                _release(device)

    def _publish(self, frame: TrackerFrame, rejected: Mapping[str, Rejection]) -> None:
        """Make ``frame`` the latest; count and log rejections when they start and stop."""
        for tool in self._names:
            why = rejected.get(tool)
            before = self._tool_rejection.get(tool)
            if why is not None and (before is None or before[0] is not why):
                logger.warning(
                    "NDI tool %r rejected from frame %d: %s; MISSING",
                    tool,
                    frame.frame_number,
                    why.value,
                )
                self._tool_rejection[tool] = (why, 1)
            elif why is not None and before is not None:
                self._tool_rejection[tool] = (why, before[1] + 1)
            elif why is None and before is not None:
                logger.info(
                    "NDI tool %r accepted again from frame %d after %d rejected frames",
                    tool,
                    frame.frame_number,
                    before[1],
                )
                del self._tool_rejection[tool]
        blank = TrackerFrame(
            frame.frame_number,
            frame.t_tracker_s,
            frame.t_received_ns,
            MappingProxyType(dict.fromkeys(self._names, MISSING_TOOL)),
        )
        with self._lock:
            self._frame, self._blank = frame, blank
            self._frames += 1
            for why in rejected.values():
                self._rejected[why.value] = self._rejected.get(why.value, 0) + 1


def _release(device: NDITrackerLike) -> None:
    """Stop tracking and close the device; failures are logged (the link may be gone)."""
    for step, call in (("stop tracking", device.stop_tracking), ("close", device.close)):
        try:
            call()
        except Exception as exc:
            logger.warning("NDI %s failed while releasing the tracker: %r", step, exc)
