"""The uploaded ur_rtde control script, re-implemented over the RTDE registers.

ur_rtde 1.6.5 uploads ``def rtde_control(): ...`` on the script port. :func:`parse_program`
reads its name and register offset (0, or 24 with ``FLAG_UPPER_RANGE_REGISTERS``);
:class:`ScriptMachine` then does what that script's main loop does, once per control period
(``sync()``), on the twin's :class:`~sim.ur.TwinRobot`:

* ``cmd = input_int_register_0`` (+ offset). A **realtime** command (:data:`REALTIME`) is
  processed and ``output_int_register_0`` set to 1 (ready) in the same cycle, every cycle the
  register holds it (the script re-reads its arguments each cycle); ``cmd == 0`` clears:
  "not executing", ready. Any other command is processed once (``executing``), then
  ``output_int_register_0 = 2`` (done) until the client clears it; ``stopScript`` (255)
  ends the program instead.
* Blocking commands run the twin's blocking calls, which advance the twin period by period
  (the emulator keeps streaming RTDE meanwhile).
* Start-up side effects as the script's: force-mode gain scaling 0.5 and damping 0.025
  (``TwinRobot.reupload_script``), the async progress register reset, ready.
* **Watchdog** (``setWatchdog``, ``rtde_set_watchdog(..., "stop")``): the program stops when
  no RTDE input package updating the command register arrives for ``1/f`` s of twin time.
  As in the twin, time inside a blocking command counts as kicked (unverified on a UR). Time
  the emulator itself was away (its cycles more than ``STALL_S`` apart: a loaded machine
  descheduled it, and its RTDE reader with it) does not count as the client's silence, nor
  does input that has arrived but is still unread (the reader thread starved): a UR
  controller has its own cores and never stalls like that.
* A command the twin refuses (its ``last_error``) is a runtime error: the program stops and
  the arm brakes, so that ur_rtde's call fails instead of reporting success. Commands the
  twin cannot do (moveJ, speedJ, servoJ, ...) are refused that way with a warning naming
  them; commands without a physical effect on the twin are acknowledged with a warning.

The command ids and register layouts (:data:`COMMANDS`) were read from the script ur_rtde
1.6.5 uploads; ``tests/sim/test_ur_emulator_conformance.py`` captures the uploaded script and
fails when they differ.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from control import frames
from control.arrays import FloatArray
from control.errors import InvalidInput
from control.robot.protocol import CONTROL_PERIOD_S, RuntimeState
from sim import model
from sim.model_params import UR5eParams
from sim.ur import TwinRobot

_log = logging.getLogger(__name__)

UPPER_RANGE_OFFSET = 24
"""Register offset of ``FLAG_UPPER_RANGE_REGISTERS``."""


@dataclass(frozen=True)
class CommandSpec:
    """One command of the control script.

    Attributes:
        cmd: its id in ``input_int_register_0``.
        name: the ur_rtde method (camelCase).
        reads: the register reads of its branch in the script, in order: ``"int N"``,
            ``"float N"``, ``"pose N"`` / ``"q N"`` (six floats from N); checked against the
            uploaded script by the conformance test.
        supported: the twin executes it (False: refused with a warning, or, for the
            :data:`ACKNOWLEDGED` ids, acknowledged with a warning).
    """

    cmd: int
    name: str
    reads: tuple[str, ...]
    supported: bool = True


_MOVE = ("float 6", "float 7", "int 1")
COMMANDS: Mapping[int, CommandSpec] = {
    spec.cmd: spec
    for spec in (
        CommandSpec(1, "moveJ", ("q 0", *_MOVE), supported=False),
        CommandSpec(2, "moveJ_IK", ("pose 0", *_MOVE), supported=False),
        CommandSpec(3, "moveL", ("pose 0", *_MOVE)),
        CommandSpec(4, "moveL_FK", ("q 0", *_MOVE), supported=False),
        CommandSpec(
            6,
            "forceMode",
            (*(f"int {i}" for i in range(1, 8)), "pose 0", "q 6", "q 12"),
        ),
        CommandSpec(7, "forceModeStop", ()),
        CommandSpec(8, "zeroFtSensor", ()),
        CommandSpec(9, "speedJ", ("q 0", "float 6", "float 7"), supported=False),
        CommandSpec(10, "speedL", ("q 0", "float 6", "float 7")),
        CommandSpec(
            11,
            "servoJ",
            ("q 0", "float 6", "float 7", "float 8", "float 9", "float 10"),
            supported=False,
        ),
        CommandSpec(12, "servoC", ("pose 0", "float 6", "float 7", "float 8"), supported=False),
        CommandSpec(15, "speedStop", ("float 0",)),
        CommandSpec(16, "servoStop", ("float 0",)),
        CommandSpec(17, "setPayload", ("float 0", "float 1", "float 2", "float 3")),
        CommandSpec(18, "teachMode", (), supported=False),
        CommandSpec(19, "endTeachMode", (), supported=False),
        CommandSpec(20, "forceModeSetDamping", ("float 0",)),
        CommandSpec(21, "forceModeSetGainScaling", ("float 0",)),
        CommandSpec(
            24, "servoL", ("pose 0", "float 6", "float 7", "float 8", "float 9", "float 10")
        ),
        CommandSpec(26, "getStepTime", ()),
        CommandSpec(29, "setTcp", ("pose 0",)),
        CommandSpec(30, "getInverseKinematics", ("pose 0", "q 6", "float 12", "float 13")),
        CommandSpec(31, "triggerProtectiveStop", ()),
        CommandSpec(43, "getForwardKinematics", ()),
        CommandSpec(44, "getForwardKinematics", ("q 0", "pose 6")),
        CommandSpec(46, "getInverseKinematics", ("pose 0",)),
        CommandSpec(47, "isSteady", ()),
        CommandSpec(33, "stopL", ("float 0", "int 1")),
        CommandSpec(34, "stopJ", ("float 0", "int 1")),
        CommandSpec(35, "setWatchdog", ("float 0",)),
        CommandSpec(255, "stopScript", ()),
    )
}
"""The commands the emulator knows (id -> spec); any other id is acknowledged with a warning."""

REALTIME = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
"""Ids the script's main loop processes without the done handshake (ur_rtde 1.6.5)."""

_ASYNC_FINISHED = -1
STEADY_SPEED = 1.0e-3
"""isSteady: the TCP moves slower than this [m/s] ..."""
STEADY_ANGULAR_SPEED = 1.0e-2
"""... and turns slower than this [rad/s] (UR's own thresholds are not published)."""


@dataclass(frozen=True)
class Program:
    """A program received on the script port.

    Attributes:
        name: the name after ``def``.
        offset: register offset, 0 or 24.
    """

    name: str
    offset: int


_DEF = re.compile(r"^def (\w+)\(\):", re.MULTILINE)
_OFFSET = re.compile(r"global reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\d+)")


def parse_program(text: str) -> Program:
    """Name and register offset of an uploaded ur_rtde control program.

    ur_rtde 1.6.5 writes the offset value after the comment of ``global reg_offset_int = ``
    (on the next line); both placements are accepted.

    Raises:
        InvalidInput: not a ``def name():`` program, not ur_rtde's control script (no
            ``reg_offset_int``; the emulator runs no other URScript), or an offset other
            than 0 or 24.
    """
    match = _DEF.search(text)
    if match is None:
        raise InvalidInput("the script port received no 'def name():' program")
    offset = _OFFSET.search(text)
    if offset is None or "def rtde_cmd():" not in text:
        raise InvalidInput(
            f"program {match.group(1)!r} is not ur_rtde's control script (no reg_offset_int "
            "and rtde_cmd): the emulator only runs ur_rtde 1.6.5's rtde_control program"
        )
    value = int(offset.group(1))
    if value not in (0, UPPER_RANGE_OFFSET):
        raise InvalidInput(f"register offset {value} is not 0 or {UPPER_RANGE_OFFSET}")
    return Program(match.group(1), value)


STALL_S = 0.01
"""[s] cycles of the emulator further apart than this (5 periods) mean the emulator itself was
descheduled; that time is not counted against the client's watchdog."""


class ScriptMachine:
    """The running control script on a twin robot (module docstring).

    Args:
        robot: the twin's controller; its program state was just reset (reupload_script).
        program: the parsed program.
        tcp_offset: the twin's TCP in the flange frame, UR pose (6,) [m, rad] (setTcp
            accepts only this one).
        payload_kg: the coil's mass [kg] (setPayload warns about another one).
        ur5e: the arm's kinematics (getInverseKinematics).
        watchdog_clock: the clock [s] the watchdog measures silence on; default the twin's
            time. The emulator passes the wall clock (a controller's watchdog runs in real
            time; the twin's time runs faster while it catches up after a late period, which
            would fire the watchdog on a client that kicks in time).
    """

    def __init__(
        self,
        robot: TwinRobot,
        program: Program,
        *,
        tcp_offset: FloatArray,
        payload_kg: float,
        ur5e: UR5eParams,
        watchdog_clock: Callable[[], float] | None = None,
    ) -> None:
        self._robot = robot
        self._now = robot.init_period if watchdog_clock is None else watchdog_clock
        self._offset = program.offset
        self._tcp_offset = np.array(tcp_offset, dtype=np.float64)
        self._T_flange_tcp = frames.ur_pose_to_matrix(self._tcp_offset, "tcp_offset")
        self._ur5e = ur5e
        self._payload_kg = float(payload_kg)
        self._cmd_name = f"input_int_register_{program.offset}"
        self._running = True
        self._stop_reason = ""
        self._executing = False
        self._ints = [0, 0, 0]
        self._doubles = [0.0] * 6
        self._async_count = 0
        self._async_id = 0
        self._watchdog_s = math.inf
        self._last_update = -1
        self._last_kick_s = self._now()
        self._last_step_s = self._last_kick_s
        self._warned: set[str] = set()
        self._write_async_progress(_ASYNC_FINISHED)
        self._ints[0] = 1  # signal_ready

    @property
    def running(self) -> bool:
        """The program is running."""
        return self._running

    @property
    def stop_reason(self) -> str:
        """Why it stopped ("" while running or after stopScript)."""
        return self._stop_reason

    @staticmethod
    def output_names(offset: int) -> tuple[str, ...]:
        """The output registers the script writes (int 0-2, double 0-5, + ``offset``)."""
        ints = tuple(f"output_int_register_{offset + i}" for i in range(3))
        return ints + tuple(f"output_double_register_{offset + i}" for i in range(6))

    def outputs(self) -> dict[str, object]:
        """The script's output registers (``output_int_register_0..2``,
        ``output_double_register_0..5``, with the offset)."""
        return dict(
            zip(self.output_names(self._offset), [*self._ints, *self._doubles], strict=True)
        )

    def abort(self, reason: str) -> None:
        """Stop the program from outside (dashboard stop, a new upload): brake the arm."""
        if self._running:
            self._end(reason, error=False)

    def step(
        self,
        inputs: Mapping[str, object],
        updates: Mapping[str, int],
        input_waiting: Callable[[], bool] | None = None,
    ) -> None:
        """One cycle of the script's main loop on the latest RTDE inputs.

        Args:
            inputs: RTDE input values by field name (the registers).
            updates: per field, how many input packages have written it so far (the
                watchdog's kicks).
            input_waiting: asked before the watchdog stops the program: True when input
                the client sent is still unread (the emulator's reader was starved of CPU),
                which is not the client's silence.
        """
        if not self._running:
            return
        robot = self._robot
        now = self._now()
        if robot.status().runtime_state is not RuntimeState.PLAYING:
            self._running = False
            self._stop_reason = robot.stop_reason or robot.last_error
            _log.warning("program stopped by the controller: %s", self._stop_reason)
            return
        away = now - self._last_step_s
        self._last_step_s = now
        if away > STALL_S:  # the emulator was not running: not the client's silence
            self._last_kick_s += away
        count = updates.get(self._cmd_name, 0)
        if count != self._last_update:
            self._last_update, self._last_kick_s = count, now
        elif now - self._last_kick_s > self._watchdog_s and not (
            input_waiting is not None and input_waiting()
        ):
            self._end(
                f"watchdog: no RTDE input for {now - self._last_kick_s:.3f} s (limit "
                f"{self._watchdog_s:.3f} s): program stopped",
                error=True,
            )
            return
        cmd = _int(inputs.get(self._cmd_name, 0))
        if cmd in REALTIME:
            self._process(cmd, inputs)
            self._ints[0] = 1
        elif cmd == 0:
            self._executing = False
            self._ints[0] = 1
        elif not self._executing:
            self._executing = True
            blocking = self._process(cmd, inputs)
            if blocking:
                self._last_kick_s = self._now()
            if self._running and cmd != 255:
                self._ints[0] = 2

    # ------------------------------------------------------------------ commands

    def _process(self, cmd: int, inputs: Mapping[str, object]) -> bool:
        """Run one command; returns whether it ran twin periods (blocking)."""
        spec = COMMANDS.get(cmd)
        if spec is None:
            self._warn(f"command id {cmd}", "unknown to the emulator: acknowledged, no effect")
            return False
        if not spec.supported:
            self._end(f"{spec.name} (command {cmd}) is not supported by the twin", error=True)
            return False
        try:
            ok, blocking = self._dispatch(spec, _Registers(inputs, self._offset))
        except InvalidInput as exc:
            self._end(f"{spec.name}: {exc}", error=True)
            return False
        r = self._robot
        if not ok and self._running and r.status().runtime_state is RuntimeState.PLAYING:
            self._end(f"{spec.name}: {r.last_error}", error=True)
        return blocking

    def _dispatch(self, spec: CommandSpec, f: _Registers) -> tuple[bool, bool]:
        """Execute a supported command: (accepted by the twin, ran twin periods)."""
        r, cmd = self._robot, spec.cmd
        ok = True
        blocking = False
        if cmd == 3:
            if f.integer(1) == 1:
                self._warn("moveL", "asynchronous moveL runs synchronously in the emulator")
            ok, blocking = r.move_l(f.vec(0), f.real(6), f.real(7)), True
        elif cmd == 6:
            selection = np.array([f.integer(i) for i in range(2, 8)], dtype=np.float64)
            ok = r.force_mode(f.vec(0), selection, f.vec(6), f.integer(1), f.vec(12))
        elif cmd == 7:
            ok, blocking = r.force_mode_stop(), True
        elif cmd == 8:
            ok = r.zero_ft_sensor()
        elif cmd == 10:
            ok = r.speed_l(f.vec(0), f.real(6), f.real(7))
        elif cmd in (15, 16, 33, 34):
            if cmd == 34:
                self._warn("stopJ", "the twin brakes in Cartesian space (as stopL)")
            if cmd in (33, 34) and f.integer(1) == 1:
                self._warn(spec.name, "asynchronous stop runs synchronously in the emulator")
            ok, blocking = r.stop_l(f.real(0)), True
        elif cmd == 17:
            self._set_payload(f)
        elif cmd == 20:
            ok = r.force_mode_set_damping(f.real(0))
        elif cmd == 21:
            ok = r.force_mode_set_gain_scaling(f.real(0))
        elif cmd == 24:
            ok = r.servo_l(f.vec(0), f.real(6), f.real(7), f.real(8), f.real(9), f.real(10))
        elif cmd == 26:
            self._doubles[0] = CONTROL_PERIOD_S
        elif cmd == 29:
            self._set_tcp(f.vec(0))
        elif cmd == 30:
            self._inverse_kinematics(f.vec(0), f.vec(6))
        elif cmd == 46:
            self._inverse_kinematics(f.vec(0), np.zeros(6))
        elif cmd == 43:
            self._doubles[:] = r.tcp_pose().tolist()
        elif cmd == 44:
            T_base_tcp = model.dh_forward(f.vec(0), self._ur5e) @ frames.ur_pose_to_matrix(
                f.vec(6), "tcp_offset"
            )
            self._doubles[:] = frames.matrix_to_ur_pose(T_base_tcp).tolist()
        elif cmd == 47:
            speed = r.tcp_speed()
            steady = (
                float(np.linalg.norm(speed[:3])) < STEADY_SPEED
                and float(np.linalg.norm(speed[3:])) < STEADY_ANGULAR_SPEED
            )
            self._ints[1] = 1 if steady else 0
        elif cmd == 31:
            ok = r.trigger_protective_stop()
        elif cmd == 35:
            frequency = f.real(0)
            if not frequency > 0.0:
                self._end(f"setWatchdog: frequency {frequency:g} Hz must be > 0", error=True)
                return True, False
            self._watchdog_s = 1.0 / frequency
        elif cmd == 255:
            _log.info("stopScript received")
            self._end("", error=False)
        return ok, blocking

    def _set_payload(self, f: _Registers) -> None:
        mass = f.real(0)
        twin_mass = self._payload_kg
        if abs(mass - twin_mass) > 1e-3:
            self._warn(
                "setPayload",
                f"{mass:g} kg acknowledged, but the twin's F/T compensation keeps the coil's "
                f"{twin_mass:g} kg",
            )

    def _set_tcp(self, pose: FloatArray) -> None:
        if not np.allclose(pose, self._tcp_offset, atol=1e-6):
            self._end(
                f"setTcp: the twin's TCP is fixed at {np.round(self._tcp_offset, 6).tolist()} "
                f"(flange frame); {np.round(pose, 6).tolist()} refused",
                error=True,
            )

    def _inverse_kinematics(self, pose: FloatArray, q_near: FloatArray) -> None:
        """Joint angles of a TCP pose into the output double registers 0-5 (the branch
        nearest ``q_near``, or the present joints when it is all zeros)."""
        T_base_flange = frames.ur_pose_to_matrix(pose, "pose") @ frames.invert(self._T_flange_tcp)
        seed = q_near if np.any(q_near) else self._robot.joint_positions()
        try:
            q = model.inverse_kinematics(T_base_flange, seed, self._ur5e)
        except InvalidInput as exc:
            self._end(f"getInverseKinematics: {exc}", error=True)
            return
        self._doubles[:] = [float(v) for v in q]

    # ------------------------------------------------------------------ internals

    def _end(self, reason: str, *, error: bool) -> None:
        """End the program: the arm brakes (force mode off), outputs stop answering."""
        self._running = False
        self._stop_reason = reason
        if error:
            _log.error("runtime error, program stopped: %s", reason)
        robot = self._robot
        if robot.status().runtime_state is RuntimeState.PLAYING:
            robot.speed_stop(robot.params.brake_deceleration)

    def _warn(self, name: str, message: str) -> None:
        key = f"{name}: {message}"
        if key not in self._warned:
            self._warned.add(key)
            _log.warning("%s", key)

    def _write_async_progress(self, value: int) -> None:
        """The script's write_async_progress_register: change count in bits 16-23,
        operation id in bits 24-30, running flag (bit 15) and progress (bits 0-14)."""
        self._async_count = 0 if self._async_count >= 127 else self._async_count + 1
        if value == 0:
            self._async_id = 0 if self._async_id >= 127 else self._async_id + 1
        register = self._async_count * 65536 + self._async_id * 16777216
        if value >= 0:
            register += min(value, 32767) + 32768
        self._ints[2] = register


class _Registers:
    """Typed reads of the input registers, as the script's read_input_*_reg helpers."""

    def __init__(self, inputs: Mapping[str, object], offset: int) -> None:
        self._inputs, self._offset = inputs, offset

    def integer(self, index: int) -> int:
        return _int(self._inputs.get(f"input_int_register_{index + self._offset}", 0))

    def real(self, index: int) -> float:
        value = self._inputs.get(f"input_double_register_{index + self._offset}", 0.0)
        return float(value) if isinstance(value, int | float) else 0.0

    def vec(self, index: int) -> FloatArray:
        return np.array([self.real(index + i) for i in range(6)], dtype=np.float64)


def _int(value: object) -> int:
    return int(value) if isinstance(value, int | float) else 0
