"""The pipelined twin: the twin in a second process, one control period ahead of the
controller, as a UR is.

:class:`PipelinedTwin` starts a process that owns a :class:`sim.twin.Twin` and gives this
process ``robot`` (``control.robot.protocol.Robot``) and ``tracker``
(``control.tracker.protocol.Tracker``). While the controller computes its command from the
state at the start of period k, the other process already simulates period k with the
commands of the cycle before, which is the UR's RTDE timing (a command is applied at the
tick after the state it was computed from) and the twin's ``command_latency_periods = 1``.
So the two run on two cores, and a run gives, bit for bit, the trajectory of the in-process
twin with latency 1 (tests/sim/test_pipelined.py); only the wall time differs.

Commands (the same semantics as ``sim.ur.TwinRobot`` with latency 1):

* the :data:`sim.ur.DEFERRED_COMMANDS` (speed_l, servo_l, force_mode, the force-mode settings,
  zero_ft_sensor, the watchdog's) are validated and accepted or refused here, against the
  script state of the latest period, and sent with the cycle's ``wait_period``;
* every other command (move_l, the stops, close) waits for the period in flight, then runs
  in the twin's process after the commands sent before it; its result (or its InvalidInput)
  comes back.

Hand-off: one shared block, a memory file (``memfd``) both processes map. The twin's
process writes each period's state into one of two slots (by period parity) and its index
last; this process writes one message at a time (the cycle's commands, or a command to run
now) and its sequence number last, and waits for the other side by spinning on those
numbers (a round trip costs well under a microsecond on this VM, docs/twin.md "Speed"). The
protocol relies on x86-64's total store order: on another architecture
:class:`PipelinedTwin` refuses to start.

Failure: a twin process that dies, raises or stops answering for ``timeout_s`` is reported as
:class:`TwinProcessError`; :meth:`PipelinedTwin.close` (also on garbage collection) ends the
process and frees the memory. The process ends by itself when this one is gone.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import pickle
import platform
import subprocess
import sys
import time
import traceback
import weakref
from collections.abc import Callable
from dataclasses import replace
from types import MappingProxyType
from typing import Any, TypeVar

import numpy as np

from control import frames
from control.arrays import FloatArray, as_float
from control.errors import InvalidInput
from control.robot.protocol import RobotStatus, RuntimeState, SafetyMode
from control.tracker.protocol import TrackerFrame
from sim.twin import Twin, TwinParams
from sim.ur import Deferred, ScriptState, command_refusal, validate_command

# ------------------------------------------------------------------ the shared block layout

_HEADER = 8
"""int64 words: message seq, message consumed, reply seq, child state (below), spare."""
_MSG_SEQ, _MSG_DONE, _REPLY_SEQ, _CHILD = 0, 1, 2, 3
_CHILD_STARTING, _CHILD_READY, _CHILD_FAILED, _CHILD_ENDED = 0, 1, 2, 3
_STATE = 39
"""float64 words of a state slot: index, time, TCP position 3 and rotation matrix 9 (the
pose's rotation vector is computed on this side, which has time to spare), force 6, speed 6,
q 6, runtime, safety, connected, in force mode, extras version, extras length, spare."""
_IDX, _TIME, _POS, _XMAT, _FORCE, _SPEED, _Q = 0, 1, 2, 5, 14, 20, 26
_RUNTIME, _SAFETY, _CONNECTED, _IN_FORCE, _EXTRAS_VERSION, _EXTRAS_LEN = 32, 33, 34, 35, 36, 37
_EXTRAS_BYTES = 1 << 16
"""Per slot: the pickled (latest tracker frame, stop reason, last error), when they change."""
_MESSAGE_BYTES = 1 << 16
_REPLY_BYTES = 1 << 16
_OFF_STATE = 8 * _HEADER
_OFF_EXTRAS = _OFF_STATE + 2 * 8 * _STATE
_OFF_MESSAGE = _OFF_EXTRAS + 2 * _EXTRAS_BYTES
_OFF_REPLY = _OFF_MESSAGE + _MESSAGE_BYTES
_SIZE = _OFF_REPLY + _REPLY_BYTES

T = TypeVar("T")


class TwinProcessError(RuntimeError):
    """The twin's process died, failed or stopped answering (the message says which)."""


def _spin(ready: Any, deadline_s: float, alive: Any, what: str) -> None:
    """Spin until ``ready()``, yielding the CPU more and more after 2 ms of spinning (an idle
    side costs little); raise TwinProcessError when ``alive()`` is false or ``deadline_s``
    (monotonic) passes."""
    spins = 0
    started = time.monotonic()
    while not ready():
        spins += 1
        if spins & 0x3FF == 0:
            now = time.monotonic()
            if not alive():
                raise TwinProcessError(f"the twin's process ended while {what}")
            if now > deadline_s:
                raise TwinProcessError(f"the twin's process did not answer in time ({what})")
            waited = now - started
            if waited > 0.002:  # a long wait (a blocking command, an idle caller): yield
                time.sleep(0.0 if waited < 0.05 else (0.0001 if waited < 1.0 else 0.001))


class _Block:
    """Views of the shared block (both processes): an anonymous memory file (``memfd``)
    mapped by each side, so nothing outlives the two processes."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.map = mmap.mmap(fd, _SIZE)
        self.buf = memoryview(self.map)
        self.header = np.ndarray((_HEADER,), np.int64, self.buf, 0)
        self.slots = np.ndarray((2, _STATE), np.float64, self.buf, _OFF_STATE)

    @classmethod
    def create(cls) -> _Block:
        fd = os.memfd_create("coilpilot-pipelined-twin", os.MFD_CLOEXEC)
        os.ftruncate(fd, _SIZE)
        return cls(fd)

    def write_bytes(self, offset: int, limit: int, data: bytes, what: str) -> None:
        if len(data) > limit:
            raise InvalidInput(f"{what} is {len(data)} bytes, above the {limit}-byte slot")
        self.buf[offset : offset + len(data)] = data

    def read_bytes(self, offset: int, length: int) -> bytes:
        return bytes(self.buf[offset : offset + length])

    def release(self) -> None:
        del self.header, self.slots
        self.buf.release()
        self.map.close()
        os.close(self.fd)


# ------------------------------------------------------------------ the twin's process


def _twin_process(fd: int, params: TwinParams, parent_pid: int) -> None:
    """The twin's side (module docstring): run the period in flight, publish its state, take
    the next message; a failure is written as the reply and ends the process."""
    block = _Block(fd)
    header = block.header
    try:
        twin = Twin(replace(params, ur=replace(params.ur, command_latency_periods=0)))
        _TwinSide(twin, block, parent_pid).serve()
    except BaseException:  # reported to the controller's process, which raises it
        _reply(block, int(header[_MSG_SEQ]), ("failed", traceback.format_exc()))
        header[_CHILD] = _CHILD_FAILED
    finally:
        block.release()


def _to_wire(args: tuple[Any, ...]) -> tuple[Any, ...]:
    """A Deferred's arguments with each float array as (shape, bytes): exact, and cheaper to
    pickle than the array."""
    return tuple(
        (a.shape, a.tobytes()) if isinstance(a, np.ndarray) and a.dtype == np.float64 else a
        for a in args
    )


def _from_wire(values: tuple[Any, ...]) -> tuple[Any, ...]:
    return tuple(
        np.frombuffer(v[1], np.float64).reshape(v[0]).copy()
        if isinstance(v, tuple) and len(v) == 2 and isinstance(v[1], bytes)
        else v
        for v in values
    )


def _frame_fields(frame: TrackerFrame | None) -> tuple[Any, ...] | None:
    """A frame as picklable fields (its tools mapping is read-only)."""
    if frame is None:
        return None
    return frame.frame_number, frame.t_tracker_s, frame.t_received_ns, dict(frame.tools)


def _reply(block: _Block, seq: int, reply: object) -> None:
    data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
    block.write_bytes(_OFF_REPLY + 8, _REPLY_BYTES - 8, data, "the reply")
    np.ndarray((1,), np.int64, block.buf, _OFF_REPLY)[0] = len(data)
    block.header[_REPLY_SEQ] = seq


class _TwinSide:
    def __init__(self, twin: Twin, block: _Block, parent_pid: int) -> None:
        self.twin, self.robot, self.block = twin, twin.robot, block
        self.parent_pid = parent_pid
        self.data, self.tcp_site = twin.robot.data, twin.robot.handles.tcp_site
        self.index = 0
        self.extras: tuple[Any, ...] | None = None
        self.extras_version = 0

    def serve(self) -> None:
        """Run the period in flight (at once after a cycle's commands, when the next message
        comes after a command that ran at once), answer, repeat until ``close``."""
        header, robot = self.block.header, self.robot
        batch: list[Deferred] = []  # applied at the start of the period in flight
        eager, in_flight_done = True, False
        self.publish()
        header[_CHILD] = _CHILD_READY
        seq = 0
        while True:
            if eager and not in_flight_done:
                self.run_period(batch)
                in_flight_done = True
            seq += 1
            _spin(
                lambda seq=seq: bool(header[_MSG_SEQ] >= seq),
                math.inf,
                lambda: os.getppid() == self.parent_pid,
                "waiting for the controller",
            )
            kind, commands, name, args = self.read_message()
            header[_MSG_DONE] = seq
            if kind == "query":
                try:
                    answer: tuple[str, object] = ("ok", self.query(name, args))
                except Exception as exc:  # the caller's function failed: raised there
                    answer = ("raised", exc)
                _reply(self.block, seq, answer)
                continue
            if not in_flight_done:
                self.run_period(batch)
            in_flight_done = False
            if kind == "cycle":
                batch, eager = commands, True
                continue
            for command in commands:
                robot.apply_deferred(command)
            try:
                answer = ("ok", getattr(robot, name)(*args))
            except InvalidInput as exc:  # a malformed argument: raised in the caller
                answer = ("raised", exc)
            self.publish()
            _reply(self.block, seq, answer)
            batch, eager = [], False
            if name == "close":
                header[_CHILD] = _CHILD_ENDED
                return

    def query(self, name: str, args: tuple[Any, ...]) -> object:
        """A question that runs no period: the tracker's tools, or ``fn(twin, *args)``."""
        if name == "call":
            fn, fn_args = args
            return fn(self.twin, *fn_args)
        return self.twin.tracker.tool_names()

    def run_period(self, batch: list[Deferred]) -> None:
        robot = self.robot
        for command in batch:
            robot.apply_deferred(command)
        robot.wait_period(robot.init_period())
        self.index += 1
        self.publish()

    def read_message(self) -> tuple[str, list[Deferred], str, tuple[Any, ...]]:
        length = int(np.ndarray((1,), np.int64, self.block.buf, _OFF_MESSAGE)[0])
        kind, wire, name, args = pickle.loads(self.block.read_bytes(_OFF_MESSAGE + 8, length))
        batch = [Deferred(command, _from_wire(values)) for command, values in wire]
        return kind, batch, name, args

    def publish(self) -> None:
        """Write the state into the slot of this period's parity, its index last."""
        robot, block = self.robot, self.block
        slot = block.slots[self.index % 2]
        slot[_TIME] = robot.init_period()
        tcp = self.tcp_site
        slot[_POS : _POS + 3] = self.data.site_xpos[tcp]
        slot[_XMAT : _XMAT + 9] = self.data.site_xmat[tcp]
        slot[_FORCE : _FORCE + 6] = robot.tcp_force()
        slot[_SPEED : _SPEED + 6] = robot.tcp_speed()
        slot[_Q : _Q + 6] = robot.joint_positions()
        script = robot.script_state()
        slot[_RUNTIME], slot[_SAFETY] = int(script.runtime), int(script.safety)
        slot[_CONNECTED], slot[_IN_FORCE] = script.connected, script.in_force_mode
        extras = (self.twin.tracker.latest_frame(), script.stop_reason, robot.last_error)
        if self.extras is None or any(a is not b for a, b in zip(extras, self.extras, strict=True)):
            self.extras, self.extras_version = extras, self.extras_version + 1
        if slot[_EXTRAS_VERSION] != self.extras_version:
            data = pickle.dumps((_frame_fields(extras[0]), *extras[1:]), pickle.HIGHEST_PROTOCOL)
            offset = _OFF_EXTRAS + (self.index % 2) * _EXTRAS_BYTES
            block.write_bytes(offset, _EXTRAS_BYTES, data, "the tracker frame")
            slot[_EXTRAS_LEN], slot[_EXTRAS_VERSION] = len(data), self.extras_version
        slot[_IDX] = self.index


# ------------------------------------------------------------------ the controller's side


class PipelinedTwin:
    """The twin in its own process, one period ahead (module docstring).

    Args:
        params: the twin's parameters; ``params.ur.command_latency_periods`` must be 1, the
            timing this twin has (the process runs the twin with 0 and the pipeline adds
            the period). Default: ``TwinParams`` with latency 1.
        timeout_s: the longest wait for the twin's process [s] before TwinProcessError
            (a blocking command's whole run counts as one wait).

    Raises:
        InvalidInput: not x86-64, a latency other than 1, or a non-positive timeout.
        TwinProcessError: the process failed to start (its traceback in the message).
    """

    def __init__(self, params: TwinParams | None = None, *, timeout_s: float = 60.0) -> None:
        if platform.machine().lower() not in ("x86_64", "amd64"):
            raise InvalidInput(
                f"the pipelined twin needs x86-64's store order, this machine is "
                f"{platform.machine()!r}; use sim.twin.Twin (command_latency_periods = 1)"
            )
        if params is None:
            params = replace(TwinParams(), ur=replace(TwinParams().ur, command_latency_periods=1))
        if params.ur.command_latency_periods != 1:
            raise InvalidInput(
                "PipelinedTwin runs one period behind the controller: params.ur."
                f"command_latency_periods must be 1, got {params.ur.command_latency_periods}"
            )
        if not timeout_s > 0.0:
            raise InvalidInput(f"timeout_s must be > 0, got {timeout_s!r}")
        self.params, self._timeout_s = params, float(timeout_s)
        self._block = _Block.create()
        self._block.header[:] = 0
        self._block.slots[:] = -1.0
        # A process of its own (python -m sim.pipelined), not multiprocessing's spawn, which
        # would import the caller's __main__ again.
        self._process = subprocess.Popen(
            [sys.executable, "-m", "sim.pipelined", str(self._block.fd)],
            stdin=subprocess.PIPE,
            pass_fds=(self._block.fd,),
        )
        self._finalizer = weakref.finalize(self, _cleanup, self._process, self._block)
        assert self._process.stdin is not None
        try:
            with self._process.stdin as start:
                start.write(pickle.dumps((params, os.getpid()), pickle.HIGHEST_PROTOCOL))
        except BrokenPipeError:
            self.close()
            raise TwinProcessError("the twin's process ended while starting") from None
        self._seq = 0
        header = self._block.header
        try:
            _spin(
                lambda: header[_CHILD] != _CHILD_STARTING,
                time.monotonic() + self._timeout_s,
                self._alive,
                "starting",
            )
            if header[_CHILD] == _CHILD_FAILED:
                self._raise_failure()
        except BaseException:
            self.close()
            raise
        self._index = 0
        self._state: FloatArray = self._block.slots[0].copy()
        self._pose: FloatArray | None = None
        self._extras_version = -1.0
        self._frame: TrackerFrame | None = None
        self._stop_reason = ""
        self._twin_error = ""
        self._error = ""
        self._read_extras(0)
        self._batch: list[Deferred] = []
        self.robot = PipelinedRobot(self)
        self.tracker = PipelinedTracker(self)
        self._tools: tuple[str, ...] = self._ask("tool_names", ())

    # -------------------------------------------------------------- life cycle

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(twin, *args)`` run on the :class:`~sim.twin.Twin` in its process, no period
        passing (ground truth, e.g. ``sim.experiments.ground_truth_setup``); ``fn`` must be
        a module-level function and its arguments and result picklable."""
        result: T = self._ask("call", (fn, args))
        return result

    def run_periods(self, count: int) -> None:
        """Let ``count`` periods pass with no new command."""
        for _ in range(count):
            self.robot.wait_period(self.robot.init_period())

    def close(self) -> None:
        """End the twin (robot ``close``: force mode off, the arm braked), its process and
        the shared memory; idempotent."""
        if self._finalizer.alive:
            if self._alive() and self._block.header[_CHILD] == _CHILD_READY:
                with contextlib.suppress(TwinProcessError):
                    self._sync("close", ())
            self._finalizer()

    def __enter__(self) -> PipelinedTwin:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------- the hand-off

    def _send(self, kind: str, name: str, args: tuple[Any, ...]) -> int:
        """Write a message (the cycle's commands go with it) once the last one was read."""
        self._check_open()
        block, header = self._block, self._block.header
        seq = self._seq + 1
        _spin(
            lambda: header[_MSG_DONE] >= seq - 1,
            time.monotonic() + self._timeout_s,
            self._alive,
            "taking the last message",
        )
        batch, self._batch = (self._batch, []) if kind != "query" else ([], self._batch)
        wire = [(command.command, _to_wire(command.args)) for command in batch]
        data = pickle.dumps((kind, wire, name, args), protocol=pickle.HIGHEST_PROTOCOL)
        block.write_bytes(_OFF_MESSAGE + 8, _MESSAGE_BYTES - 8, data, "the message")
        np.ndarray((1,), np.int64, block.buf, _OFF_MESSAGE)[0] = len(data)
        header[_MSG_SEQ] = self._seq = seq
        return seq

    def _await_reply(self, seq: int, what: str) -> Any:
        header = self._block.header
        _spin(
            lambda: header[_REPLY_SEQ] >= seq or header[_CHILD] == _CHILD_FAILED,
            time.monotonic() + self._timeout_s,
            self._alive,
            what,
        )
        if header[_CHILD] == _CHILD_FAILED:
            self._raise_failure()
        status, value = self._reply()
        if status == "raised":
            raise value
        return value

    def _reply(self) -> tuple[str, Any]:
        buf = self._block.buf
        length = int(np.ndarray((1,), np.int64, buf, _OFF_REPLY)[0])
        reply: tuple[str, Any] = pickle.loads(self._block.read_bytes(_OFF_REPLY + 8, length))
        return reply

    def _raise_failure(self) -> None:
        _status, text = self._reply()
        raise TwinProcessError(f"the twin's process failed:\n{text}")

    def _ask(self, name: str, args: tuple[Any, ...]) -> Any:
        return self._await_reply(self._send("query", name, args), f"answering {name}")

    def _sync(self, name: str, args: tuple[Any, ...]) -> Any:
        """Run a command at once in the twin (after the period in flight); its result."""
        try:
            return self._await_reply(self._send("sync", name, args), f"running {name}")
        finally:
            self._take_latest()

    def _cycle(self) -> None:
        """The cycle's commands go; wait for the state at the end of the period in flight."""
        self._send("cycle", "", ())
        index = self._index + 1
        slot = self._block.slots[index % 2]
        _spin(
            lambda: slot[_IDX] == index or self._block.header[_CHILD] == _CHILD_FAILED,
            time.monotonic() + self._timeout_s,
            self._alive,
            "simulating a period",
        )
        if self._block.header[_CHILD] == _CHILD_FAILED:
            self._raise_failure()
        self._take(index)

    def _take_latest(self) -> None:
        """After a command ran at once: the state it left (the newest slot)."""
        slots = self._block.slots
        self._take(int(max(slots[0, _IDX], slots[1, _IDX])))

    def _take(self, index: int) -> None:
        self._state = self._block.slots[index % 2].copy()
        self._pose = None
        self._index = index
        self._read_extras(index)

    def _read_extras(self, index: int) -> None:
        state = self._state
        if state[_EXTRAS_VERSION] != self._extras_version:
            offset = _OFF_EXTRAS + (index % 2) * _EXTRAS_BYTES
            data = self._block.read_bytes(offset, int(state[_EXTRAS_LEN]))
            fields, self._stop_reason, self._twin_error = pickle.loads(data)
            if fields is None:
                self._frame = None
            else:
                number, t_tracker_s, t_received_ns, tools = fields
                self._frame = TrackerFrame(
                    number, t_tracker_s, t_received_ns, MappingProxyType(tools)
                )
            self._extras_version = state[_EXTRAS_VERSION]

    def _alive(self) -> bool:
        return self._process.poll() is None

    def _check_open(self) -> None:
        if not self._finalizer.alive:
            raise TwinProcessError("the pipelined twin is closed")

    def _script(self) -> ScriptState:
        s = self._state
        return ScriptState(
            bool(s[_CONNECTED]),
            SafetyMode(int(s[_SAFETY])),
            RuntimeState(int(s[_RUNTIME])),
            self._stop_reason,
            bool(s[_IN_FORCE]),
        )


def _cleanup(process: subprocess.Popen[bytes], block: _Block) -> None:
    """End the twin's process and unmap the block (after close(), the process has ended or
    is ending; collected or at exit unclosed, it is terminated: it holds nothing else)."""
    if block.header[_CHILD] != _CHILD_ENDED and process.poll() is None:
        process.terminate()
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=5.0)
    block.release()


class PipelinedRobot:
    """``control.robot.protocol.Robot`` of a :class:`PipelinedTwin` (module docstring)."""

    def __init__(self, twin: PipelinedTwin) -> None:
        self._twin = twin

    @property
    def last_error(self) -> str:
        """Why the last command was refused: here, or in the twin (as TwinRobot's)."""
        return self._twin._error or self._twin._twin_error

    def tcp_pose(self) -> FloatArray:
        """TCP pose [x, y, z, rx, ry, rz] (6,) at the start of this period."""
        twin = self._twin
        if twin._pose is None:
            state = twin._state
            R = state[_XMAT : _XMAT + 9].reshape(3, 3)  # as TwinRobot.tcp_pose, bit for bit
            twin._pose = np.concatenate((state[_POS : _POS + 3], frames.matrix_to_rotvec(R)))
        value: FloatArray = twin._pose.copy()
        return value

    def tcp_force(self) -> FloatArray:
        """TCP wrench (6,) [N, N·m], base axes (TwinRobot.tcp_force)."""
        value: FloatArray = self._twin._state[_FORCE : _FORCE + 6].copy()
        return value

    def tcp_speed(self) -> FloatArray:
        """TCP twist (6,) [m/s, rad/s], base axes."""
        value: FloatArray = self._twin._state[_SPEED : _SPEED + 6].copy()
        return value

    def joint_positions(self) -> FloatArray:
        """Joint angles (6,) [rad]."""
        value: FloatArray = self._twin._state[_Q : _Q + 6].copy()
        return value

    def status(self) -> RobotStatus:
        """Runtime state, safety mode, program and connection at the start of this period."""
        script = self._twin._script()
        return RobotStatus(
            runtime_state=script.runtime,
            safety_mode=script.safety,
            program_running=script.runtime is RuntimeState.PLAYING,
            connected=script.connected,
            timestamp_s=float(self._twin._state[_TIME]),
        )

    def _deferrable(self, name: str, args: tuple[Any, ...]) -> bool:
        twin = self._twin
        command = validate_command(name, args)
        reason = command_refusal(command, twin._script())
        if reason is not None:
            twin._error = reason
            return False
        twin._error = ""
        twin._batch.append(command)
        return True

    def speed_l(self, twist_base: FloatArray, acceleration: float, time_s: float) -> bool:
        """speedL (TwinRobot.speed_l), applied after the period in flight."""
        return self._deferrable("speed_l", (twist_base, acceleration, time_s))

    def servo_l(
        self,
        ur_pose: FloatArray,
        speed: float,
        acceleration: float,
        time_s: float,
        lookahead_s: float,
        gain: float,
    ) -> bool:
        """servoL (TwinRobot.servo_l), applied after the period in flight."""
        return self._deferrable(
            "servo_l", (ur_pose, speed, acceleration, time_s, lookahead_s, gain)
        )

    def force_mode(
        self,
        task_frame: FloatArray,
        selection: FloatArray,
        wrench: FloatArray,
        force_type: int,
        limits: FloatArray,
    ) -> bool:
        """forceMode (TwinRobot.force_mode), applied after the period in flight."""
        return self._deferrable("force_mode", (task_frame, selection, wrench, force_type, limits))

    def kick_watchdog(self) -> bool:
        """kickWatchdog, applied after the period in flight."""
        return self._deferrable("kick_watchdog", ())

    def force_mode_set_damping(self, damping: float) -> bool:
        """forceModeSetDamping, applied after the period in flight."""
        return self._deferrable("force_mode_set_damping", (damping,))

    def force_mode_set_gain_scaling(self, scaling: float) -> bool:
        """forceModeSetGainScaling, applied after the period in flight."""
        return self._deferrable("force_mode_set_gain_scaling", (scaling,))

    def zero_ft_sensor(self) -> bool:
        """zeroFtSensor, applied after the period in flight."""
        return self._deferrable("zero_ft_sensor", ())

    def set_watchdog(self, min_frequency_hz: float) -> bool:
        """The watchdog's minimum frequency [Hz], applied after the period in flight."""
        return self._deferrable("set_watchdog", (min_frequency_hz,))

    def _now(self, name: str, *args: Any) -> bool:
        result = bool(self._twin._sync(name, args))
        self._twin._error = ""
        return result

    def move_l(self, ur_pose: FloatArray, speed: float, acceleration: float) -> bool:
        """moveL (blocking; TwinRobot.move_l)."""
        return self._now("move_l", ur_pose, speed, acceleration)

    def force_mode_stop(self) -> bool:
        """forceModeStop (blocking)."""
        return self._now("force_mode_stop")

    def speed_stop(self, deceleration: float) -> bool:
        """speedStop (blocking)."""
        return self._now("speed_stop", deceleration)

    def stop_l(self, deceleration: float) -> bool:
        """stopL (blocking)."""
        return self._now("stop_l", deceleration)

    def reupload_script(self) -> bool:
        """Upload the script again (TwinRobot.reupload_script)."""
        return self._now("reupload_script")

    def trigger_protective_stop(self) -> bool:
        """Protective-stop the robot (a test hook)."""
        return self._now("trigger_protective_stop")

    def unlock_protective_stop(self) -> bool:
        """Release a protective stop (TwinRobot.unlock_protective_stop)."""
        return self._now("unlock_protective_stop")

    def init_period(self) -> float:
        """The simulated time [s] at the start of this period."""
        return float(self._twin._state[_TIME])

    def wait_period(self, t_start: float) -> None:
        """Send this cycle's commands; return with the state at the start of the next."""
        as_float(t_start, "t_start")
        self._twin._cycle()

    def close(self) -> None:
        """Close the robot and end the twin's process (PipelinedTwin.close)."""
        self._twin.close()


class PipelinedTracker:
    """``control.tracker.protocol.Tracker`` of a :class:`PipelinedTwin`: the twin's tracker
    as of the start of this period."""

    def __init__(self, twin: PipelinedTwin) -> None:
        self._twin = twin

    def tool_names(self) -> tuple[str, ...]:
        """The tracker's tools."""
        return self._twin._tools

    def latest_frame(self) -> TrackerFrame | None:
        """The newest frame the twin's tracker had at the start of this period."""
        return self._twin._frame

    def close(self) -> None:
        """Nothing to close here (the twin closes with PipelinedTwin.close)."""


def _main() -> None:
    """``python -m sim.pipelined FD``: the twin's process; its parameters come pickled on
    standard input from :class:`PipelinedTwin`, the shared block is the memory file FD."""
    params, parent_pid = pickle.loads(sys.stdin.buffer.read())
    _twin_process(int(sys.argv[1]), params, parent_pid)


if __name__ == "__main__":
    _main()
