"""The worker's telemetry: one fixed-layout record per control cycle in a shared-memory ring.

The worker process writes one :data:`TELEMETRY_DTYPE` row every cycle (500 Hz); the server
reads the ring without locks and without ever blocking the writer. Layout of the shared
block: a header of two little-endian int64 (``published``: how many rows were written, and
``capacity``), then ``capacity`` rows. Row ``seq`` (0, 1, 2, ...) lives at slot
``seq % capacity`` and carries its own ``seq``.

Writer (:meth:`TelemetryRing.write`): fill the slot, then publish by storing ``published =
seq + 1`` (one aligned 8-byte store; x86-64 and ARM64 keep the order of a single writer's
stores as seen by a reader that copies after loading ``published``, and the reader's check
below catches what it cannot).
Reader (:meth:`TelemetryRing.read_since`): load ``published``, copy the wanted slots, then
check each copied row's ``seq``: a row the writer overwrote while it was being copied (the
reader fell more than ``capacity`` rows behind) carries a newer ``seq`` and is dropped and
counted as lost. Sequence numbers are how the recorder proves that no sample was lost.

Units: SI (m, rad, N, N·m, s). Poses: ``tcp_pose`` and ``target_pose`` are UR pose vectors
``[x, y, z, rx, ry, rz]`` in the robot base; the markers are ``[x, y, z, qw, qx, qy, qz]`` in
the camera frame (NaN when not seen). Quantities that do not exist in a cycle (the error
before contact, a missing marker) are NaN, never 0.
"""

from __future__ import annotations

import contextlib
import enum
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np
import numpy.typing as npt

from control.errors import InvalidInput

TELEMETRY_DTYPE = np.dtype(
    [
        ("seq", "<i8"),
        ("t_s", "<f8"),
        ("mono_s", "<f8"),
        ("cycle", "<i8"),
        ("session_state", "u1"),
        ("phase", "u1"),
        ("flags", "<u4"),
        ("tcp_pose", "<f8", (6,)),
        ("coil_marker", "<f8", (7,)),
        ("head_marker", "<f8", (7,)),
        ("target_pose", "<f8", (6,)),
        ("wrench_cmd", "<f8", (6,)),
        ("wrench_meas", "<f8", (6,)),
        ("e_m", "<f8"),
        ("e_n_m", "<f8"),
        ("e_p_m", "<f8"),
        ("theta_rad", "<f8"),
        ("force_cmd_n", "<f8"),
        ("force_meas_n", "<f8"),
        ("tau_over_fc_m", "<f8"),
        ("cycle_s", "<f8"),
        ("compute_s", "<f8"),
        ("late_s", "<f8"),
        ("tracker_frame", "<i8"),
        ("tracker_to_command_s", "<f8"),
    ]
)
"""One cycle (module docstring for frames and units).

``t_s``: the cycle's start on the robot's period clock; ``mono_s``: the same instant on the
host's monotonic clock (``time.monotonic()``, shared by every process on the machine: the
live stream's latency is measured against it); ``cycle``: the worker's cycle count;
``session_state`` / ``phase``: indexes into :data:`SESSION_STATE_CODES` /
:data:`PHASE_CODES`; ``flags``: :class:`Flag` bits; ``wrench_cmd``: the force-mode wrench sent
(task = tool axes; NaN when not in force mode); ``wrench_meas``: the measured TCP wrench, base
axes; ``e_m``... ``tau_over_fc_m``: SPEC §6 metrics in contact (NaN otherwise; the ratio NaN
below its contact-force threshold); ``cycle_s``: time since the previous cycle's start;
``compute_s``: read + step + send of this cycle; ``late_s``: how far the cycle started after
its slot on the period grid; ``tracker_frame``: the frame number used (−1: none);
``tracker_to_command_s``: from that frame's arrival to this cycle's command, when the frame
was new this cycle (NaN otherwise)."""

_HEADER_BYTES = 16


class Flag(enum.IntFlag):
    """Per-cycle indicator bits of a telemetry row."""

    TRACKING_FRESH = 1
    """A tracker frame newer than the previous cycle's was used this cycle or recently."""
    HEAD_VISIBLE = 2
    COIL_VISIBLE = 4
    IN_CONTACT = 8
    """The controller is in force control."""
    COMPENSATION_ON = 16
    """The target follows the tracked head (in contact and not paused)."""
    FORCE_MODE = 32
    """A force-mode command was sent this cycle."""
    ROBOT_CAN_MOVE = 64
    SERVER_ALIVE = 128
    """The server's heartbeat is within its timeout."""
    SAFETY_TRIP = 256
    """The safety supervisor reported a violation this cycle."""
    HOLD = 512
    """Paused by the operator or held by the safety layer."""
    BLOCKING = 1024
    """This cycle sent a blocking command (stopL, forceModeStop, zeroFtSensor, the
    compliance settings: ≈ 8-15 ms on a UR), so the next cycle starts late by design; they
    are sent only on phase changes and stops."""
    CALIBRATING = 2048
    """A robot-driven calibration run moves the robot (control.calibration_run)."""


@dataclass(frozen=True)
class RingRead:
    """What one :meth:`TelemetryRing.read_since` returned.

    Attributes:
        rows: the rows read, in sequence order (a structured array of TELEMETRY_DTYPE).
        next_seq: the sequence number to ask for next time.
        lost: rows between the asked-for sequence number and ``next_seq`` that were
            overwritten before they could be read (0 when the reader keeps up).
    """

    rows: npt.NDArray[np.void]
    next_seq: int
    lost: int


class TelemetryRing:
    """A fixed-capacity ring of telemetry rows in a named shared-memory block.

    One process creates it (:meth:`create`, the owner: it unlinks the block on
    :meth:`close`) and writes; others attach by name (:meth:`attach`) and read. Not
    thread-safe for several writers (there is one: the worker's loop).
    """

    def __init__(self, block: shared_memory.SharedMemory, *, owner: bool) -> None:
        self._block = block
        self._owner = owner
        self._closed = False
        header = np.ndarray((2,), dtype="<i8", buffer=block.buf, offset=0)
        capacity = int(header[1])
        if capacity < 1 or _HEADER_BYTES + capacity * TELEMETRY_DTYPE.itemsize > block.size:
            raise InvalidInput(
                f"shared block {block.name!r} is not a telemetry ring (capacity {capacity})"
            )
        self._header = header
        self._rows = np.ndarray(
            (capacity,), dtype=TELEMETRY_DTYPE, buffer=block.buf, offset=_HEADER_BYTES
        )
        self._capacity = capacity

    @classmethod
    def create(cls, capacity: int) -> TelemetryRing:
        """A new ring of ``capacity`` rows (≥ 2; e.g. 2¹⁶ rows ≈ 131 s at 500 Hz).

        Raises:
            InvalidInput: ``capacity`` is not an integer ≥ 2.
        """
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise InvalidInput(f"ring capacity must be an integer >= 2, got {capacity!r}")
        size = _HEADER_BYTES + capacity * TELEMETRY_DTYPE.itemsize
        block = shared_memory.SharedMemory(create=True, size=size)
        header = np.ndarray((2,), dtype="<i8", buffer=block.buf, offset=0)
        header[0], header[1] = 0, capacity
        return cls(block, owner=True)

    @classmethod
    def attach(cls, name: str) -> TelemetryRing:
        """Open an existing ring by its shared-memory name (read or write; never unlinks).

        Attach from processes the owner started (multiprocessing children share its resource
        tracker, which Python 3.11 also registers an attached block with: a process with a
        tracker of its own would have the block removed when it exits).

        Raises:
            InvalidInput: no such block, or it is not a ring.
        """
        try:
            block = shared_memory.SharedMemory(name=name, create=False)
        except FileNotFoundError:
            raise InvalidInput(f"no telemetry ring named {name!r}") from None
        return cls(block, owner=False)

    @property
    def name(self) -> str:
        """The shared-memory name other processes attach with."""
        return self._block.name

    @property
    def capacity(self) -> int:
        """Rows the ring holds before the oldest is overwritten."""
        return self._capacity

    @property
    def published(self) -> int:
        """Rows written so far (the next row's sequence number)."""
        return int(self._header[0])

    def write(self, seq: int, values: tuple[object, ...]) -> None:
        """Fill row ``seq`` with ``values`` (in :data:`TELEMETRY_DTYPE`'s field order, ``seq``
        first) and publish it."""
        self._rows[seq % self._capacity] = values
        self._header[0] = seq + 1

    def latest(self) -> npt.NDArray[np.void] | None:
        """A copy of the newest row (shape (1,)), or None before the first."""
        return self.read_since(max(self.published - 1, 0)).rows[-1:] if self.published else None

    def read_since(self, seq: int, limit: int | None = None) -> RingRead:
        """Rows from sequence number ``seq`` on (at most ``limit``), as a copy.

        Rows older than the ring holds are reported in ``lost``; so is a row the writer
        overwrote while it was being copied (module docstring).

        Raises:
            InvalidInput: ``seq`` is negative or ahead of what was published, or ``limit`` < 1.
        """
        published = self.published
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= published:
            raise InvalidInput(f"seq must be an integer in [0, {published}], got {seq!r}")
        if limit is not None and limit < 1:
            raise InvalidInput(f"limit must be >= 1, got {limit}")
        start = max(seq, published - self._capacity)
        end = published if limit is None else min(published, start + limit)
        indices = np.arange(start, end) % self._capacity
        rows = self._rows[indices]  # fancy indexing copies
        expected = np.arange(start, end)
        intact = rows["seq"] == expected
        if not intact.all():
            # Overwritten during the copy: keep the intact tail only (sequence order holds).
            first_bad = int(np.flatnonzero(~intact)[-1]) + 1
            rows = rows[first_bad:]
            start += first_bad
        return RingRead(rows, end, start - seq)

    def close(self) -> None:
        """Detach; the owner also removes the block. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        del self._header, self._rows  # the views must go before the buffer is released
        self._block.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):  # already removed
                self._block.unlink()
