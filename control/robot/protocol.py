"""The robot as the controller sees it: the subset of ur_rtde that CoilPilot uses.

One :class:`Robot` Protocol, satisfied by the digital twin (``sim/``) and by the real UR5e
backend on ur_rtde 1.6.5 (``control/robot/ur.py``). Method names are ur_rtde's
in snake case, with the same arguments, units and semantics, so that the twin behaves like the
hardware where the controller can see it:

* poses are UR pose vectors ``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad) of the TCP
  (the coil-floor centre, set as the robot's TCP) in the robot base frame;
* :meth:`Robot.tcp_force` is ``getActualTCPForce``: the wrench at the TCP ``[fx, fy, fz, tx,
  ty, tz]`` (N, N·m) in **base** axes, as the UR reports it (rotate into the tool frame for
  the paper's τ_c);
* commands return ``True`` when the controller accepted them and ``False`` otherwise (ur_rtde:
  the program is not running, the robot is protective- or emergency-stopped, the connection
  is down). Every caller checks the result; a ``False`` is a fault, never ignored;
* "realtime" commands (``speed_l``, ``servo_l``, ``force_mode``, ``kick_watchdog``) return at
  once and may be called every control period; the others block (ur_rtde's ready/done
  handshake, ≈ 8-15 ms) and must be kept out of the 500 Hz loop.

:meth:`Robot.init_period` / :meth:`Robot.wait_period` keep the control period as ur_rtde does;
in the twin's lock-step mode ``wait_period`` is what advances the simulation by one period,
so the same loop runs as fast as possible, deterministically, or paced to the wall clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from control.arrays import FloatArray

CONTROL_PERIOD_S = 0.002
"""The UR e-Series RTDE period [s] (500 Hz)."""


class RuntimeState(enum.IntEnum):
    """RTDE ``runtime_state``: the state of the UR program (ur_rtde getRuntimeState)."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class SafetyMode(enum.IntEnum):
    """RTDE ``safety_mode`` (ur_rtde getSafetyMode); values as UR's client library defines."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


_MOTION_ALLOWED = frozenset({SafetyMode.NORMAL, SafetyMode.REDUCED})


@dataclass(frozen=True)
class RobotStatus:
    """What the robot says about itself, read once per control period.

    Attributes:
        runtime_state: the UR program's state; commands need ``PLAYING``.
        safety_mode: NORMAL or REDUCED allow motion; everything else is a stop.
        program_running: ur_rtde's ``isProgramRunning`` (its control script is alive).
        connected: the RTDE connection is up.
        timestamp_s: the controller's own clock [s] (RTDE ``timestamp``), for latency figures.
    """

    runtime_state: RuntimeState
    safety_mode: SafetyMode
    program_running: bool
    connected: bool
    timestamp_s: float

    @property
    def protective_stopped(self) -> bool:
        """The robot is in a protective or safeguard stop."""
        return self.safety_mode in (
            SafetyMode.PROTECTIVE_STOP,
            SafetyMode.SAFEGUARD_STOP,
            SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP,
            SafetyMode.SYSTEM_THREE_POSITION_ENABLING_STOP,
        )

    @property
    def emergency_stopped(self) -> bool:
        """An emergency stop (system or robot) is active."""
        return self.safety_mode in (
            SafetyMode.SYSTEM_EMERGENCY_STOP,
            SafetyMode.ROBOT_EMERGENCY_STOP,
        )

    @property
    def can_move(self) -> bool:
        """Connected, program playing and running, safety mode NORMAL or REDUCED."""
        return (
            self.connected
            and self.program_running
            and self.runtime_state is RuntimeState.PLAYING
            and self.safety_mode in _MOTION_ALLOWED
        )


@runtime_checkable
class Robot(Protocol):
    """The UR5e as the controller uses it (module docstring for units and semantics)."""

    # ---- state (RTDE receive; non-blocking, latest values)

    def tcp_pose(self) -> FloatArray:
        """TCP pose ``[x, y, z, rx, ry, rz]`` (6,) in the base frame (getActualTCPPose)."""
        ...

    def tcp_force(self) -> FloatArray:
        """Wrench at the TCP (6,) [N, N·m] in base axes (getActualTCPForce)."""
        ...

    def tcp_speed(self) -> FloatArray:
        """TCP twist ``[vx, vy, vz, wx, wy, wz]`` (6,) [m/s, rad/s], base (getActualTCPSpeed)."""
        ...

    def joint_positions(self) -> FloatArray:
        """Joint angles (6,) [rad], base to wrist 3 (getActualQ)."""
        ...

    def status(self) -> RobotStatus:
        """Runtime state, safety mode, program and connection status."""
        ...

    # ---- realtime commands (return at once; callable every period)

    def speed_l(self, twist_base: FloatArray, acceleration: float, time_s: float) -> bool:
        """Accelerate to the TCP twist (6,) [m/s, rad/s] in the base frame (speedL)."""
        ...

    def servo_l(
        self,
        ur_pose: FloatArray,
        speed: float,
        acceleration: float,
        time_s: float,
        lookahead_s: float,
        gain: float,
    ) -> bool:
        """Servo the TCP toward ``ur_pose`` (6,) within ``time_s`` (servoL; UR-RTDE.md: it is
        IK + servoj inside the UR script and can jump IK branches, prefer speed_l)."""
        ...

    def force_mode(
        self,
        task_frame: FloatArray,
        selection: FloatArray,
        wrench: FloatArray,
        force_type: int,
        limits: FloatArray,
    ) -> bool:
        """Enter or update force mode (forceMode): task frame (6,) UR pose in the base,
        selection (6,) of 0/1, wrench (6,) [N, N·m] in task-frame axes that the robot applies
        to its environment, type 1-3, limits (6,) (speeds on compliant axes, deviations on the
        others)."""
        ...

    def kick_watchdog(self) -> bool:
        """Tell the RTDE watchdog the controller is alive (kickWatchdog)."""
        ...

    # ---- blocking commands (keep them out of the 500 Hz loop)

    def move_l(self, ur_pose: FloatArray, speed: float, acceleration: float) -> bool:
        """Move linearly to ``ur_pose`` (6,) at ``speed`` [m/s] and return when there (moveL)."""
        ...

    def force_mode_stop(self) -> bool:
        """Leave force mode; the UR then brakes (forceModeStop)."""
        ...

    def force_mode_set_damping(self, damping: float) -> bool:
        """Force-mode damping in [0, 1] (forceModeSetDamping); re-apply after every upload."""
        ...

    def force_mode_set_gain_scaling(self, scaling: float) -> bool:
        """Force-mode gain scaling in [0, 2] (forceModeSetGainScaling); re-apply likewise."""
        ...

    def zero_ft_sensor(self) -> bool:
        """Subtract the present F/T reading from later ones (zeroFtSensor); out of contact."""
        ...

    def speed_stop(self, deceleration: float) -> bool:
        """Decelerate a speed_l motion to rest [m/s²] (speedStop)."""
        ...

    def stop_l(self, deceleration: float) -> bool:
        """Decelerate any linear motion to rest [m/s²] (stopL)."""
        ...

    def set_watchdog(self, min_frequency_hz: float) -> bool:
        """Stop the UR program if no command or kick arrives at this rate (setWatchdog)."""
        ...

    # ---- the control period

    def init_period(self) -> float:
        """Start of a control period; returns its start time [s] (initPeriod)."""
        ...

    def wait_period(self, t_start: float) -> None:
        """Wait until one period after ``t_start`` (waitPeriod); the twin steps here."""
        ...

    def close(self) -> None:
        """Stop any motion and release the connection; safe to call twice."""
        ...
