"""OpenIGTLink tracker backend: TRANSFORM messages from PLUS Toolkit or 3D Slicer, on pyigtl.

:class:`OpenIGTLinkTracker` satisfies ``control.tracker.protocol.Tracker``. It connects as a
client (``pyigtl.OpenIGTLinkClient``, imported lazily) to an OpenIGTLink server such as
PlusServer (port 18944 by convention) and turns the TRANSFORM message of each configured
device (``"HeadToTracker"``, ...) into the pose ``T_cam_<tool>`` [m]. docs/trackers.md says how
to set up the peer. What pyigtl 0.3.4 does and does not do decides much of what is here:

* **Message types.** pyigtl parses TRANSFORM, POSITION, POINT, STRING and IMAGE only; it reads
  and silently drops every other type, TDATA (tracking data) included, before this module
  sees it. So only TRANSFORM messages carry poses here: configure the peer to send TRANSFORM.
  A message of another type under a configured device name is rejected (the tool keeps its
  state: the message says nothing about the pose).
* **Latest message only.** pyigtl keeps the newest message per device; older ones are
  overwritten unseen. A receiver thread drains them every quarter frame period
  (``1 / (4 rate_hz)``, 4.2 ms at 60 Hz) so that silence is noticed even while nobody calls
  :meth:`~OpenIGTLinkTracker.latest_frame`, which itself only copies the newest frame under a
  lock (never blocks on the network).
* **Frames.** OpenIGTLink has no frame counter: the frame number is synthesised, one per
  distinct message timestamp newer than the last frame's (frame 0 first). PlusServer stamps
  every transform of one tracker frame with that frame's time, so one frame here is one
  tracker frame; frames that pyigtl overwrote before the drain are not counted. A frame is
  published when every configured tool has a message with its timestamp, else one drain
  later (a drain may fall between the transforms of one frame); a transform with the
  published frame's timestamp that arrives later still completes that frame (same number:
  no new time, one more tool). The numbers never restart for the life of the object,
  reconnects included. ``t_tracker_s`` is the newest message
  timestamp (the peer's clock, seconds; never compared with the host clock; it restarts
  with a restarted peer clock); ``t_received_ns`` is ``time.monotonic_ns()`` at publication.
* **Staleness.** A tool whose newest message is more than ``max_age_s`` older than the frame
  (by message timestamps) is MISSING in it (PlusServer with ``SendValidTransformsOnly="TRUE"``
  stops sending an occluded tool). When no new frame has arrived for ``max_age_s`` of host
  time (link lost, peer stopped), :meth:`~OpenIGTLinkTracker.latest_frame` returns the last
  frame re-issued with every tool MISSING: same frame number and timestamps, since nothing
  was measured.
* **Reconnect.** pyigtl's client reconnects after a socket error, but not when the server
  closes the connection cleanly: it then keeps a dead socket that reads nothing (and spins on
  it). So when pyigtl reports a connection but no message has arrived for
  ``reconnect_after_s``, the receiver thread replaces the client with a new one. While not
  connected, pyigtl retries every 10 ms (with a 10 ms connect timeout: fine on a LAN).
* **Validation.** Every pose passes :func:`~control.tracker.protocol.validate_tool_pose` or
  the tool becomes MISSING: a message whose ``TransformStatus`` metadata (PLUS, OpenIGTLink v3
  header) is not ``"OK"`` (PLUS then sends an identity matrix), a matrix with NaN/inf, or one
  that is not rigid within ``rotation_tolerance``; an accepted rotation is projected onto the
  nearest rotation (float32 transport rounds it). Each rejection increments a counter
  (:meth:`~OpenIGTLinkTracker.stats`) and logs a line, at most one per reason and device
  every 5 s. Nothing a peer sends can raise out of the receiver thread.
* **Fit error.** TRANSFORM messages carry no marker fit error, so every visible pose reports
  ``assumed_fit_error_m``: the safety layer's fit-error check cannot see a bad fit through
  this backend (docs/trackers.md).

The camera frame is the peer's tracker frame as it sends it (PLUS ``Tracker``: for an NDI
device NDI's native frame, the volume at negative z); nothing is converted but the units.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from control.arrays import float_field
from control.errors import InvalidInput
from control.tracker.protocol import (
    MISSING_TOOL,
    ToolPose,
    TrackerFrame,
    measured_tool_pose,
)

logger = logging.getLogger(__name__)

DEFAULT_DEVICES: Mapping[str, str] = MappingProxyType(
    {"coil": "CoilToTracker", "head": "HeadToTracker", "stylus": "StylusToTracker"}
)
"""Tool name -> OpenIGTLink device name, as PLUS names ``<Tool>To<Reference>`` transforms."""

DEVICE_NAME_LENGTH = 20
"""Bytes of the device name field of the OpenIGTLink header."""

UNIT_SCALE: Mapping[str, float] = MappingProxyType({"mm": 1e-3, "m": 1.0})
"""Metres per unit of the incoming translations."""

LOG_INTERVAL_S = 5.0
"""At most one log line per rejection reason and device in this interval [s]."""

_JOIN_TIMEOUT_S = 5.0
"""How long :meth:`OpenIGTLinkTracker.close` waits for the receiver thread [s] (pyigtl's stop
polls every 0.1 s)."""


class Rejection(enum.StrEnum):
    """Why a received message did not become a pose (the keys of the rejection counters)."""

    UNKNOWN_DEVICE = "unknown_device"
    """Device name not configured: ignored (PLUS often sends more transforms than are used)."""
    WRONG_TYPE = "wrong_type"
    """Not a TRANSFORM message: ignored, the tool keeps its state."""
    NO_TIMESTAMP = "no_timestamp"
    """Timestamp 0 ("none" in OpenIGTLink) or not finite: ignored (staleness needs it)."""
    NOT_NEWER = "not_newer"
    """Not newer than the tool's last message (a repeat or out of order): ignored."""
    PEER_INVALID = "peer_invalid"
    """The peer's ``TransformStatus`` is not ``"OK"``: the tool is MISSING."""
    NOT_FINITE = "not_finite"
    """NaN or inf in the matrix: the tool is MISSING."""
    NOT_RIGID = "not_rigid"
    """Not a rigid transform within the tolerance: the tool is MISSING."""


def _port(value: object, name: str) -> int:
    """A TCP port number: an int in [1, 65535]."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
        raise InvalidInput(f"{name} must be an int in [1, 65535], got {value!r}")
    return value


def _device_map(value: object) -> dict[str, str]:
    """Validated copy of the tool -> device mapping (message: OpenIGTLinkConfig.devices)."""
    if not isinstance(value, Mapping) or not value:
        raise InvalidInput(
            f"OpenIGTLinkConfig.devices must be a non-empty mapping tool name -> device name, "
            f"got {value!r}"
        )
    devices: dict[str, str] = {}
    for tool, device in value.items():
        if not isinstance(tool, str) or not tool:
            raise InvalidInput(
                f"OpenIGTLinkConfig.devices: tool names must be non-empty, got {tool!r}"
            )
        ok = (
            isinstance(device, str)
            and device.isascii()
            and device.isprintable()
            and device == device.strip()
            and 0 < len(device) <= DEVICE_NAME_LENGTH
        )
        if not ok:
            raise InvalidInput(
                f"OpenIGTLinkConfig.devices[{tool!r}] must be a printable ASCII device name of "
                f"1-{DEVICE_NAME_LENGTH} characters without surrounding spaces, got {device!r}"
            )
        devices[tool] = device
    shared = sorted(d for d, n in collections.Counter(devices.values()).items() if n > 1)
    if shared:
        raise InvalidInput(
            f"OpenIGTLinkConfig.devices: each device must name one tool; shared: {shared}"
        )
    return devices


@dataclass(frozen=True)
class OpenIGTLinkConfig:
    """Where the OpenIGTLink server is and how to read its transforms.

    Attributes:
        host: server host name or address (non-empty).
        port: server TCP port, an int in [1, 65535]; 18944 by convention.
        devices: tool name -> OpenIGTLink device name (1-20 ASCII characters, one device per
            tool); the tools of every frame, in this order. A copy is kept: treat it as
            read-only. Default: coil, head and stylus as PLUS names them.
        units: unit of the incoming translations, ``"mm"`` (PLUS, 3D Slicer) or ``"m"``;
            converted to metres.
        max_age_s: a tool whose newest message is older than the frame by more than this
            (message timestamps), or every tool when no frame has arrived for this long (host
            clock), is MISSING [s]; more than one frame period. Default 0.1 s, the "no new
            frame for 100 ms" limit of SAFETY.md req 3.
        rate_hz: nominal frame rate of the peer [Hz] (> 0); 60 Hz (Polaris Vega). Sets the
            drain period (a quarter frame) and the lower bound of ``max_age_s``.
        reconnect_after_s: replace the pyigtl client when it reports a connection but nothing
            has arrived for this long [s] (>= max_age_s). Default 2 s: PlusServer streams at
            the tracker rate, so 2 s of silence is a dead link or a stalled server.
        assumed_fit_error_m: the fit error [m] (>= 0) reported for every visible pose, because
            OpenIGTLink TRANSFORM messages carry none. Default 0: the fit-error safety check
            cannot trip through this backend (docs/trackers.md).
        rotation_tolerance: largest accepted ``|RᵀR − I|`` element and ``|det R − 1|`` of an
            incoming rotation, in (0, 1e-3]; accepted ones are projected onto the nearest
            rotation. Default 1e-5: float32 transport and 6-digit calibration matrices in PLUS
            configurations stay inside, a scaled or sheared matrix does not.
    """

    host: str = "127.0.0.1"
    port: int = 18944
    devices: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_DEVICES))
    units: Literal["mm", "m"] = "mm"
    max_age_s: float = 0.1
    rate_hz: float = 60.0
    reconnect_after_s: float = 2.0
    assumed_fit_error_m: float = 0.0
    rotation_tolerance: float = 1e-5

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise InvalidInput(
                f"OpenIGTLinkConfig.host must be a non-empty string, got {self.host!r}"
            )
        _port(self.port, "OpenIGTLinkConfig.port")
        object.__setattr__(self, "devices", _device_map(self.devices))
        if self.units not in UNIT_SCALE:
            raise InvalidInput(
                f"OpenIGTLinkConfig.units must be one of {sorted(UNIT_SCALE)}, got {self.units!r}"
            )
        rate = float_field(self, "rate_hz", low=0.0, low_open=True)
        max_age = float_field(self, "max_age_s", low=0.0, low_open=True)
        if not max_age > 1.0 / rate:
            raise InvalidInput(
                f"OpenIGTLinkConfig.max_age_s must exceed one frame period (1/rate_hz = "
                f"{1.0 / rate:g} s), got {max_age:g}: every tool would flicker MISSING"
            )
        float_field(self, "reconnect_after_s", low=max_age)
        float_field(self, "assumed_fit_error_m", low=0.0)
        float_field(self, "rotation_tolerance", low=0.0, high=1e-3, low_open=True)


@dataclass(frozen=True)
class OpenIGTLinkStats:
    """What the receiver thread has seen since the tracker was created.

    Attributes:
        messages: messages drained from pyigtl (each the newest of its device at the time).
        frames: frames built (the next frame number).
        rejected: :class:`Rejection` value -> number of messages rejected for it.
        reconnects: pyigtl clients replaced after silence on a connected socket.
    """

    messages: int
    frames: int
    rejected: Mapping[str, int]
    reconnects: int


@dataclass(frozen=True)
class _ToolState:
    """The newest accepted message of one tool: its timestamp [s, peer clock] and pose."""

    stamp_s: float
    pose: ToolPose


class _RateLimitedLog:
    """At most one log line per key every ``interval_s``; the next says how many were held."""

    def __init__(self, interval_s: float) -> None:
        self._interval_ns = round(interval_s * 1e9)
        self._last: dict[tuple[str, str], tuple[int, int]] = {}

    def log(self, level: int, key: tuple[str, str], message: str, exc_info: bool = False) -> None:
        now_ns = time.monotonic_ns()
        last = self._last.get(key)
        if last is not None and now_ns - last[0] < self._interval_ns:
            self._last[key] = (last[0], last[1] + 1)
            return
        held = f" ({last[1]} more like this since the last report)" if last and last[1] else ""
        logger.log(level, "%s%s", message, held, exc_info=exc_info)
        self._last[key] = (now_ns, 0)


class OpenIGTLinkTracker:
    """Tool poses from an OpenIGTLink server (module docstring); satisfies ``Tracker``.

    Creating it starts the pyigtl client and the receiver thread; it does not wait for the
    connection (:meth:`latest_frame` is ``None`` until the first frame). Call :meth:`close`.

    Raises:
        ImportError: pyigtl is not installed.
    """

    def __init__(self, config: OpenIGTLinkConfig | None = None) -> None:
        import pyigtl  # noqa: PLC0415 (lazy: the backend's client library, architecture.md)

        self._config = config if config is not None else OpenIGTLinkConfig()
        cfg = self._config
        self._names = tuple(cfg.devices)
        self._tool_of_device = {device: tool for tool, device in cfg.devices.items()}
        self._scale = UNIT_SCALE[cfg.units]
        self._max_age_ns = round(cfg.max_age_s * 1e9)
        self._client_class: Any = pyigtl.OpenIGTLinkClient
        self._transform_class: Any = pyigtl.TransformMessage
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._connected = False
        # Published under the lock, read by latest_frame / stats.
        self._frame: TrackerFrame | None = None
        self._blank: TrackerFrame | None = None
        self._messages = 0
        self._rejected: dict[str, int] = {}
        self._reconnects = 0
        # Receiver thread only.
        self._states: dict[str, _ToolState] = {}
        self._frame_count = 0
        self._frame_stamp_s = -math.inf
        self._pending: set[float] = set()
        self._pending_drains = 0
        self._late = False
        self._log = _RateLimitedLog(LOG_INTERVAL_S)
        if cfg.assumed_fit_error_m == 0.0:
            logger.warning(
                "OpenIGTLink carries no marker fit error: every visible pose from %s:%d "
                "reports 0 m, so the fit-error check cannot trip for this tracker",
                cfg.host,
                cfg.port,
            )
        client = self._new_client()
        self._thread = threading.Thread(
            target=self._run, args=(client,), name="openigtlink-receiver", daemon=True
        )
        self._thread.start()

    @property
    def config(self) -> OpenIGTLinkConfig:
        """The configuration."""
        return self._config

    @property
    def connected(self) -> bool:
        """pyigtl's view of the socket at the last drain (True on a dead link until the
        reconnect; judge the data by :meth:`latest_frame`)."""
        return self._connected

    def tool_names(self) -> tuple[str, ...]:
        """The configured tools, in configuration order."""
        return self._names

    def latest_frame(self) -> TrackerFrame | None:
        """The newest frame, or ``None`` before the first; never blocks on the network.

        When no new frame has arrived for ``max_age_s`` (host monotonic clock), the last
        frame re-issued with every tool MISSING (same frame number and timestamps).
        """
        with self._lock:
            frame, blank = self._frame, self._blank
        if frame is None or blank is None:
            return None
        if time.monotonic_ns() - frame.t_received_ns > self._max_age_ns:
            return blank
        return frame

    def stats(self) -> OpenIGTLinkStats:
        """Counters of messages, frames, rejections and reconnects so far."""
        with self._lock:
            return OpenIGTLinkStats(
                messages=self._messages,
                frames=self._frame_count,
                rejected=MappingProxyType(dict(self._rejected)),
                reconnects=self._reconnects,
            )

    def close(self) -> None:
        """Stop the receiver thread and the pyigtl client (joined); safe to call twice.

        The last frame stays the latest (all MISSING once older than ``max_age_s``).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._thread.join(_JOIN_TIMEOUT_S)
        if self._thread.is_alive():
            logger.error(
                "the OpenIGTLink receiver thread did not stop within %g s (left as a daemon)",
                _JOIN_TIMEOUT_S,
            )

    # ------------------------------------------------------------------ receiver thread

    def _new_client(self) -> Any:
        return self._client_class(host=self._config.host, port=self._config.port, start_now=True)

    def _run(self, client: Any) -> None:
        """Drain pyigtl every quarter frame, build frames, replace a silent client."""
        cfg = self._config
        period_s = 0.25 / cfg.rate_hz
        silence_ns = round(cfg.reconnect_after_s * 1e9)
        quiet_since_ns = time.monotonic_ns()
        try:
            while not self._stop.wait(period_s):
                try:
                    if client is None:
                        client = self._new_client()
                        quiet_since_ns = time.monotonic_ns()
                        continue
                    messages = client.get_latest_messages()
                    self._connected = bool(client.is_connected())
                    now_ns = time.monotonic_ns()
                    if messages:
                        quiet_since_ns = now_ns
                        self._ingest(messages)
                    self._settle(now_ns)
                    if not messages and now_ns - quiet_since_ns > silence_ns:
                        quiet_since_ns = now_ns
                        if self._connected:
                            logger.warning(
                                "no OpenIGTLink message from %s:%d for %g s on an open "
                                "connection; reconnecting",
                                cfg.host,
                                cfg.port,
                                cfg.reconnect_after_s,
                            )
                            client.stop()
                            client = None
                            self._reset_states()
                            with self._lock:
                                self._reconnects += 1
                        else:
                            self._log.log(
                                logging.WARNING,
                                ("not_connected", ""),
                                f"not connected to the OpenIGTLink server at {cfg.host}:"
                                f"{cfg.port} (pyigtl keeps retrying)",
                            )
                except Exception:  # a bug or a pyigtl failure must not end the thread
                    self._log.log(
                        logging.ERROR,
                        ("receiver", ""),
                        "OpenIGTLink receiver iteration failed; continuing",
                        exc_info=True,
                    )
        finally:
            self._connected = False
            if client is not None:
                client.stop()

    def _ingest(self, messages: list[Any]) -> None:
        """Apply drained messages to the tool states; note the timestamps newer than the
        last frame's."""
        for message in messages:
            stamp = self._accept(message)
            if stamp is not None and stamp > self._frame_stamp_s:
                self._pending.add(stamp)
            elif stamp is not None and stamp == self._frame_stamp_s:
                self._late = True
        with self._lock:
            self._messages += len(messages)

    def _settle(self, now_ns: int) -> None:
        """Publish the newest pending frame once it is complete or has waited one drain.

        Complete: every configured tool has a message with the newest timestamp (PlusServer
        sends a frame's transforms back to back, and a drain may fall between them). A tool
        the peer did not send (PLUS skips invalid ones) makes the frame wait one drain
        period, ``1 / (4 rate_hz)``. Every distinct pending timestamp counts one frame. A
        message with the timestamp of the frame already published (a late part of it)
        completes that frame: same number, timestamps and ``t_received_ns``.
        """
        if self._pending:
            newest = max(self._pending)
            complete = all(
                (state := self._states.get(name)) is not None and state.stamp_s == newest
                for name in self._names
            )
            if not complete and self._pending_drains == 0:
                self._pending_drains = 1
                return
            self._frame_count += len(self._pending)
            self._pending.clear()
            self._pending_drains = 0
            self._frame_stamp_s = newest
            self._publish(self._frame_count - 1, newest, now_ns)
        elif self._late:
            with self._lock:
                frame = self._frame
            if frame is not None:
                self._publish(frame.frame_number, frame.t_tracker_s, frame.t_received_ns)
        self._late = False

    def _publish(self, number: int, stamp_s: float, t_received_ns: int) -> None:
        """Build the frame at ``stamp_s`` from the tool states and make it the latest."""
        max_age_s = self._config.max_age_s
        tools: dict[str, ToolPose] = {}
        for name in self._names:
            state = self._states.get(name)
            fresh = state is not None and stamp_s - state.stamp_s <= max_age_s
            tools[name] = state.pose if state is not None and fresh else MISSING_TOOL
        frame = TrackerFrame(number, stamp_s, t_received_ns, MappingProxyType(tools))
        blank = TrackerFrame(
            number,
            stamp_s,
            t_received_ns,
            MappingProxyType(dict.fromkeys(self._names, MISSING_TOOL)),
        )
        with self._lock:
            self._frame, self._blank = frame, blank

    def _accept(self, message: Any) -> float | None:
        """Update the state of the message's tool; its timestamp if it did, else None.

        A timestamp more than ``reconnect_after_s`` older than the tool's last is a restarted
        peer clock: every tool state and the pending frames are cleared, and the message
        starts the new clock.
        """
        device = str(getattr(message, "device_name", ""))
        tool = self._tool_of_device.get(device)
        if tool is None:
            self._reject(
                Rejection.UNKNOWN_DEVICE,
                device,
                f"device {device!r} is not configured "
                f"(configured: {', '.join(self._tool_of_device)}); message ignored",
            )
            return None
        if not isinstance(message, self._transform_class):
            kind = getattr(message, "message_type", type(message).__name__)
            self._reject(
                Rejection.WRONG_TYPE,
                device,
                f"device {device!r} (tool {tool!r}) sent a {kind} message; only TRANSFORM "
                "carries a pose (tool unchanged)",
            )
            return None
        try:
            stamp = float(message.timestamp)
        except (TypeError, ValueError):
            stamp = math.nan
        if not (math.isfinite(stamp) and stamp > 0.0):
            self._reject(
                Rejection.NO_TIMESTAMP,
                device,
                f"device {device!r} sent timestamp {stamp}: OpenIGTLink 0 means none, and "
                "staleness cannot be judged without it; message ignored",
            )
            return None
        previous = self._states.get(tool)
        if previous is not None and previous.stamp_s - stamp > self._config.reconnect_after_s:
            logger.warning(
                "OpenIGTLink: device %r timestamps went back by %.3f s: the peer's clock "
                "restarted; every tool state is reset",
                device,
                previous.stamp_s - stamp,
            )
            self._reset_states()
        elif previous is not None and stamp <= previous.stamp_s:
            self._reject(
                Rejection.NOT_NEWER,
                device,
                f"device {device!r} sent timestamp {stamp:.6f}, not newer than its last "
                f"{previous.stamp_s:.6f}; message ignored",
            )
            return None
        self._states[tool] = _ToolState(stamp, self._pose(message, tool, device))
        return stamp

    def _pose(self, message: Any, tool: str, device: str) -> ToolPose:
        """The validated pose of one TRANSFORM message [m], or MISSING (rejection logged)."""
        metadata = getattr(message, "metadata", None)
        status = metadata.get("TransformStatus") if isinstance(metadata, Mapping) else None
        if status is not None and status != "OK":
            self._reject(
                Rejection.PEER_INVALID,
                device,
                f"tool {tool!r}: the peer reports TransformStatus {status!r}; MISSING",
            )
            return MISSING_TOOL
        try:
            matrix = np.array(message.matrix, dtype=np.float64)
        except (TypeError, ValueError):
            matrix = np.full(1, np.nan)
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            self._reject(
                Rejection.NOT_FINITE,
                device,
                f"tool {tool!r}: the matrix is not a finite 4x4 (shape {matrix.shape}); MISSING",
            )
            return MISSING_TOOL
        cfg = self._config
        try:
            return measured_tool_pose(
                matrix, self._scale, cfg.assumed_fit_error_m, tool, cfg.rotation_tolerance
            )
        except InvalidInput as exc:
            self._reject(Rejection.NOT_RIGID, device, f"{exc}; MISSING")
            return MISSING_TOOL

    def _reset_states(self) -> None:
        """Forget every tool's last message and the pending frames (new connection or
        restarted peer clock); the frame numbers go on."""
        self._states.clear()
        self._pending.clear()
        self._pending_drains = 0
        self._late = False
        self._frame_stamp_s = -math.inf

    def _reject(self, reason: Rejection, device: str, message: str) -> None:
        with self._lock:
            self._rejected[reason.value] = self._rejected.get(reason.value, 0) + 1
        quiet = reason in (Rejection.UNKNOWN_DEVICE, Rejection.PEER_INVALID)
        level = logging.INFO if quiet else logging.WARNING
        self._log.log(level, (reason.value, device), f"OpenIGTLink: {message}")
