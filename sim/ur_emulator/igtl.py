"""OpenIGTLink server of the emulator process: the twin's Polaris frames as PlusServer sends them.

Per twin tracker frame (60 Hz, with the Polaris emulation's latency, noise and occlusions)
:class:`TrackerStreamer` sends every connected client one OpenIGTLink TRANSFORM message per
visible tool, the way ``control.tracker.openigtlink.OpenIGTLinkTracker`` expects from a
PlusServer configured with ``SendValidTransformsOnly="TRUE"``:

* device names ``CoilToTracker``, ``HeadToTracker``, ``StylusToTracker``
  (``control.tracker.openigtlink.DEFAULT_DEVICES``), the pose ``T_cam_<tool>`` as the matrix;
* translations in **millimetres** (PLUS's unit, the client's default ``units="mm"``);
* one timestamp for all tools of one frame: the frame's measurement time on the twin's clock
  plus a fixed epoch (the wall-clock time at which the twin's clock read 0), so stamps are
  seconds since 1970 as OpenIGTLink uses them, and always positive (0 means "none");
* a MISSING tool (occluded, not held, out of sight) is not sent; an OUT_OF_VOLUME one is sent
  (PLUS reports the pose of a tool NDI flags out of volume);
* header version 2 with the metadata ``TransformStatus: OK``, as PLUS 2.8+ sends.

Simulator-only extra devices (:data:`TRUTH_DEVICES`, sent only when asked for) carry the
twin's true poses for experiments' ground-truth metrics; the client ignores devices it is
not configured for.

Why not ``pyigtl.OpenIGTLinkServer``: pyigtl 0.3.4's server binds 127.0.0.1 or an interface
address found by name (never an alias such as 127.0.0.5), serves one client at a time, queues
up to 100 messages while nobody is connected (sent stale to the next client) and installs
SIGTERM/SIGINT handlers from its constructor (which fails off the main thread). This server
uses pyigtl's message encoding (:class:`pyigtl.TransformMessage`) over its own sockets: any
number of clients, each with a small latest-frames queue, so a slow client never stalls the
control loop.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import socket
import threading
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from control.arrays import Transform
from control.errors import InvalidInput
from control.tracker.openigtlink import DEFAULT_DEVICES
from control.tracker.protocol import TrackerFrame

_log = logging.getLogger(__name__)

IGTL_PORT = 18944
"""OpenIGTLink's conventional port (PlusServer's default)."""
TRUTH_DEVICES: Mapping[str, str] = MappingProxyType(
    {"coil": "TruthCoilToTracker", "head": "TruthHeadToTracker"}
)
"""Simulator only: tool -> device of the twin's TRUE marker poses (no noise, no latency)."""
QUEUE_FRAMES = 8
"""Frames buffered per client; a client further behind loses its oldest frames."""
MM_PER_M = 1000.0


def transform_messages(
    frame: TrackerFrame, stamp_s: float, devices: Mapping[str, str] = DEFAULT_DEVICES
) -> list[Any]:
    """The TRANSFORM messages of one frame: one per visible configured tool, in mm.

    Args:
        frame: a twin tracker frame (poses ``T_cam_<tool>`` [m]).
        stamp_s: the OpenIGTLink timestamp of the frame [s] (> 0), the same for every tool.
        devices: tool name -> device name; tools not named here are not sent.

    Returns:
        ``pyigtl.TransformMessage`` objects (header version 2, ``TransformStatus: OK``).

    Raises:
        InvalidInput: ``stamp_s`` is not positive.
    """
    if not stamp_s > 0.0:
        raise InvalidInput(f"stamp_s must be > 0 (OpenIGTLink 0 means none), got {stamp_s}")
    messages = []
    for tool, device in devices.items():
        pose = frame.tools.get(tool)
        if pose is None or not pose.visible:
            continue
        messages.append(_message(pose.T_cam_tool, stamp_s, device))
    return messages


def truth_messages(
    truth: Mapping[str, Transform], stamp_s: float, devices: Mapping[str, str] = TRUTH_DEVICES
) -> list[Any]:
    """TRANSFORM messages of the twin's true poses (simulator only), in mm.

    Args:
        truth: tool -> true ``T_cam_<tool>`` (4, 4) [m].
        stamp_s: timestamp [s] (> 0).
        devices: tool -> device name.
    """
    return [_message(truth[tool], stamp_s, device) for tool, device in devices.items()]


def _message(T_cam_tool: Transform, stamp_s: float, device: str) -> Any:
    import pyigtl  # noqa: PLC0415 (the emulator's only use of it)

    matrix = np.array(T_cam_tool, dtype=np.float64)
    matrix[:3, 3] *= MM_PER_M
    message = pyigtl.TransformMessage(matrix, timestamp=stamp_s, device_name=device)
    message.header_version = 2
    message.metadata = {"TransformStatus": "OK"}
    return message


class _Client:
    """One connected client: its socket and the packed frames waiting to be sent."""

    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.queue: collections.deque[bytes] = collections.deque(maxlen=QUEUE_FRAMES)
        self.ready = threading.Condition()
        self.closed = False


class TrackerStreamer:
    """The OpenIGTLink server (module docstring): bind with :meth:`start`, feed frames with
    :meth:`publish` (the emulator's control loop; never blocks), :meth:`stop` at the end.

    Args:
        host: IPv4 address to serve on.
        port: TCP port (1-65535).
    """

    def __init__(self, host: str, port: int = IGTL_PORT) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise InvalidInput(f"OpenIGTLink port must be an int in [1, 65535], got {port!r}")
        self._address = (host, port)
        self._server: socket.socket | None = None
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stopped = threading.Event()

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` served."""
        return self._address

    def client_count(self) -> int:
        """Clients connected now."""
        with self._lock:
            return len(self._clients)

    def start(self) -> None:
        """Bind (SO_REUSEADDR: a dead emulator's port does not block a restart) and accept.

        Raises:
            OSError: the address cannot be bound.
        """
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind(self._address)
            server.listen(8)
        except OSError:
            server.close()
            raise
        self._server = server
        threading.Thread(target=self._accept, name="igtl-accept", daemon=True).start()

    def publish(self, messages: list[Any]) -> None:
        """Queue the messages of one frame (packed once) to every client; never blocks."""
        if not messages:
            return
        packet = b"".join(message.pack() for message in messages)
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            with client.ready:
                client.queue.append(packet)
                client.ready.notify()

    def stop(self) -> None:
        """Close the server and every client connection."""
        self._stopped.set()
        if self._server is not None:
            with contextlib.suppress(OSError):
                self._server.shutdown(socket.SHUT_RDWR)
            self._server.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for client in clients:
            self._close(client)

    def _accept(self) -> None:
        server = self._server
        while server is not None and not self._stopped.is_set():
            try:
                conn, peer = server.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(conn)
            with self._lock:
                self._clients.append(client)
            _log.info("OpenIGTLink client %s:%d connected", *peer)
            threading.Thread(target=self._send, args=(client,), daemon=True).start()
            threading.Thread(target=self._drain, args=(client,), daemon=True).start()

    def _send(self, client: _Client) -> None:
        """Send the client's queued frames until it or the server closes."""
        try:
            while True:
                with client.ready:
                    while not client.queue and not client.closed:
                        client.ready.wait(0.5)
                    if client.closed:
                        return
                    packet = client.queue.popleft()
                client.conn.sendall(packet)
        except OSError as exc:
            _log.info("OpenIGTLink client lost: %s", exc)
        finally:
            self._close(client)

    def _drain(self, client: _Client) -> None:
        """Read and discard what the client sends (PLUS clients may send commands); notice
        the close."""
        try:
            while client.conn.recv(65536):
                pass
        except OSError:
            pass
        finally:
            self._close(client)

    def _close(self, client: _Client) -> None:
        with client.ready:
            already, client.closed = client.closed, True
            client.ready.notify_all()
        if already:
            return
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)
        with contextlib.suppress(OSError):
            client.conn.shutdown(socket.SHUT_RDWR)
        client.conn.close()
