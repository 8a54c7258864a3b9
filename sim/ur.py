"""The twin's UR e-Series controller: :class:`TwinRobot` satisfies ``control.robot.protocol.Robot``.

It drives the MuJoCo scene of :mod:`sim.model` (world = UR base, SI units) as the UR controller
drives the arm, with the constants of :class:`~sim.ur_params.URControllerParams`. Each choice
below is a documented emulation, not UR's (unpublished) implementation.

Wrench sign convention (as :mod:`sim.ftsensor`): :meth:`TwinRobot.tcp_force` is the wrench the
**tool applies to its environment** at the TCP, in **base** axes (getActualTCPForce); pressing
the coil into the head reads + along tool +z, the sign of the ``force_mode`` wrench.

* **Time.** Physics runs at the model timestep (1 ms); the controller every control period
  (2 ms, a whole number of steps). :meth:`~TwinRobot.init_period` returns the simulated time,
  :meth:`~TwinRobot.wait_period` advances exactly one period (lock step, deterministic);
  ``paced=True`` also sleeps so that simulated time never runs ahead of the monotonic wall
  clock (if the twin falls behind it does not catch up in a burst). By default
  (``command_latency_periods`` 0) a command drives the period that follows the call, whose
  start is the state it was computed from. With latency 1 (the UR's RTDE timing) the
  commands of :data:`DEFERRED_COMMANDS` (speed_l, servo_l, force_mode, the force-mode
  settings, zero_ft_sensor and the watchdog's) are validated and accepted or refused when
  called, and applied (the watchdog kicked) one period late, at the start of the period
  after the one in flight, if the program still accepts them then (else dropped, the reason
  in :attr:`~TwinRobot.last_error`; a stop of the program drops them); every other command
  first lets the period in flight run and applies the commands sent before it, then acts.
  Blocking commands (move_l, the stops, close) run periods internally, calling the physics
  listeners, and kick the watchdog while they run.
* **Joint reference.** Per period the controller computes joint speeds ``q̇`` and integrates
  ``q_ref``; inside the period the reference is interpolated at every physics step (pitfall 2)
  and the servos get ``ctrl = q_ref(t) + (kv/kp)·q̇``
  (``TwinHandles.arm_velocity_feedforward``). Physics listeners ``fn(t, data)`` run after
  every ``mj_step``. State reads (pose, speed, F/T) are refreshed at the end of each period;
  the F/T comes from the last physics step's sensors (≤ 1 timestep old, like an RTDE sample).
* **Cartesian motion.** Every mode produces a TCP twist (base axes, TCP point); damped least
  squares on the TCP-site Jacobian (``mj_jacSite``, λ = ``ik_damping_m``) turns it into joint
  speeds, scaled as a whole vector so that no joint exceeds ``joint_speed_limit`` (the path is
  kept, the speed drops). Twist changes are rate-limited as a whole vector (linear part in
  m/s², angular part in rad/s² with the same number, as URScript's ``aRot = a`` default), so
  a motion from rest along a twist stays on a straight line. ``speed_l`` ramps to the twist;
  with ``time_s > 0`` it decelerates after that time. ``servo_l`` (a simple emulation of UR's
  IK + servoj): the twist is pose error / max(time_s, lookahead_s, period), rate-limited by
  ``servo_acceleration``; its speed/acceleration arguments are ignored, as servoj ignores
  them, and ``gain`` is validated only. ``move_l`` (blocking): a straight line with a
  trapezoidal profile of the path length (m) or of the rotation angle (rad; speed and
  acceleration then read as rad/s and rad/s²), whichever takes longer, the rotation slerped
  along; feed-forward twist plus pose feedback (``pose_time_constant_s``) on the measured
  TCP; it returns True once within the move tolerances (a moving arm is first braked at the
  move's acceleration). ``speed_stop``/``stop_l`` brake at the given deceleration (blocking).
* **Force mode** (type 2 only; other types return False with the reason in
  :attr:`~TwinRobot.last_error`). In task-frame axes, every period, on compliant axes
  the admittance ``M·v̇ = g·(w_cmd − w_meas) − c·v`` with ``c = M·d/τ_d`` (d damping, g gain
  scaling, M the virtual mass or inertia, τ_d the linear or angular damping time constant,
  w_meas the zeroed TCP reading in task axes about the TCP) is integrated exactly over the
  period with the wrench held: ``v ← e^{−cΔt/M}·v + (1 − e^{−cΔt/M})·g·(w_cmd − w_meas)/c``
  (``Δt/M`` in place of ``(1 − e^{−cΔt/M})/c`` when d = 0), so the terminal speed is
  ``g·F/c`` whatever Δt, and a heavy damping stays stable; then clipped to the limits;
  non-compliant axes are pulled back to the pose held when force mode started (or when the
  selection changed) with ``hold_time_constant_s``; a deviation beyond the limit is a
  protective stop. Deviations are ``R_taskᵀ(p − p_hold)`` and
  ``R_taskᵀ·rotvec(R·R_holdᵀ)``. The twist is applied at the TCP. speed_l, servo_l and move_l
  are refused during force mode (the twin does not superpose motions); force_mode_stop ends
  it and brakes at ``force_mode_stop_deceleration``; speed_stop/stop_l end it too.
* **Script state.** Construction is "just uploaded": gain scaling 0.5, damping 0.025 (the
  ur_rtde script's), no watchdog. :meth:`~TwinRobot.reupload_script` restores that state (a
  controller that does not re-apply the paper's 1.0 / 0.1 behaves differently).
* **Safety.** Commands return True only when executed: never while closed, with the program
  stopped, or when stopped by safety. The watchdog (``set_watchdog``; every accepted command
  kicks it) stops the program if simulated time passes ``1/f`` without a kick: runtime
  STOPPED, the arm brakes (``brake_deceleration``), and commands fail until
  ``reupload_script``. A protective stop (:meth:`~TwinRobot.trigger_protective_stop`, a
  force-mode deviation, a joint limit, or an F/T force above ``protective_force_limit_n``)
  brakes the arm and, as UR-RTDE.md says of the ur_rtde script, also ends the program:
  recover with :meth:`~TwinRobot.unlock_protective_stop` (allowed
  ``protective_stop_unlock_delay_s`` after the stop), then ``reupload_script``.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from control import frames
from control.arrays import FloatArray, Matrix3, Vec3, all_finite, as_array, as_float
from control.errors import InvalidInput
from control.robot.protocol import RobotStatus, RuntimeState, SafetyMode
from sim.ftsensor import WristFTSensor
from sim.model import TwinHandles
from sim.ur_params import (
    MAX_TOOL_ACCELERATION,
    MAX_TOOL_SPEED,
    SCRIPT_DAMPING,
    SCRIPT_GAIN_SCALING,
    SERVO_GAIN_RANGE,
    SERVO_LOOKAHEAD_RANGE_S,
    URControllerParams,
)

PhysicsListener = Callable[[float, "mujoco.MjData"], None]
"""Called after every physics step with the simulated time [s] and the MjData."""

REST_SPEED = 1.0e-4
"""A blocking stop returns once the TCP moves slower than this [m/s] (the servos ring for some
tens of ms after an abrupt brake) ..."""
REST_ANGULAR_SPEED = 1.0e-3
"""... and turns slower than this [rad/s]."""
_BLOCKING_LIMIT_S = 60.0
"""A blocking brake gives up after this much simulated time (it never should)."""


class _Mode(enum.Enum):
    IDLE = "idle"
    SPEED = "speed_l"
    SERVO = "servo_l"
    MOVE = "move_l"
    FORCE = "force_mode"
    BRAKE = "brake"


@dataclass(frozen=True)
class Deferred:
    """A command the program may apply later than it was called (``command_latency_periods``,
    the pipelined twin): its name and validated arguments (:func:`validate_command`)."""

    command: str
    args: tuple[Any, ...]


@dataclass(frozen=True)
class ScriptState:
    """What decides, when a command is called, whether the program accepts it."""

    connected: bool
    safety: SafetyMode
    runtime: RuntimeState
    stop_reason: str
    in_force_mode: bool


DEFERRED_COMMANDS = (
    "speed_l",
    "servo_l",
    "force_mode",
    "kick_watchdog",
    "force_mode_set_damping",
    "force_mode_set_gain_scaling",
    "zero_ft_sensor",
    "set_watchdog",
)
"""The commands that take effect with the latency (realtime and setting commands); every
other command acts at once, after the period in flight."""


@dataclass
class _ForceMode:
    """Inputs and state of force mode (task-frame axes)."""

    R_task: Matrix3
    held: tuple[int, ...]
    wrench: FloatArray
    limits: FloatArray
    negative_limits: FloatArray
    velocity: FloatArray
    p_hold: Vec3
    R_hold: Matrix3


@dataclass(frozen=True)
class _Move:
    """A move_l: start and goal, the profiled distance and timing."""

    p0: Vec3
    delta: Vec3
    R0: Matrix3
    rotvec: Vec3
    distance: float
    speed: float
    acceleration: float
    duration_s: float
    t0_s: float


_BINARY = frozenset((0.0, 1.0))
"""The values a force-mode selection may hold."""

_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)

_SPIN_S = 0.0012
"""[s] the end of each paced period is spun, not slept. Linux sleeps overshoot by 50-100 µs
(more on a busy VM), and a core that slept through most of the period runs the next cycle
cold: measured with ``coilpilot bench loop`` on the 2-core CI machine, 0.3 ms of spin gave
compute p50/p99 0.33/0.59 ms and 11 late cycles in 20 s; 1.2 ms gave 0.28/0.48 ms and 3, at
83 % instead of 41 % of one core. A real-time loop trades CPU for determinism."""


def _trapezoid(distance: float, speed: float, acceleration: float, t: float) -> tuple[float, float]:
    """Fraction of ``distance`` covered and its rate [1/s] at time ``t`` of a trapezoidal
    (or, when too short, triangular) profile from rest to rest."""
    if distance <= 0.0:
        return 1.0, 0.0
    t_ramp = speed / acceleration
    if distance < speed * t_ramp:
        t_ramp = math.sqrt(distance / acceleration)
    peak = acceleration * t_ramp
    total = distance / peak + t_ramp
    if t <= 0.0:
        return 0.0, 0.0
    if t >= total:
        return 1.0, 0.0
    if t < t_ramp:
        s, v = 0.5 * acceleration * t * t, acceleration * t
    elif t <= total - t_ramp:
        s, v = 0.5 * peak * t_ramp + peak * (t - t_ramp), peak
    else:
        rest = total - t
        s, v = distance - 0.5 * acceleration * rest * rest, acceleration * rest
    return s / distance, v / distance


def _profile_duration(distance: float, speed: float, acceleration: float) -> float:
    """Duration [s] of the profile of :func:`_trapezoid`."""
    if distance <= 0.0:
        return 0.0
    if distance < speed * speed / acceleration:
        return 2.0 * math.sqrt(distance / acceleration)
    return distance / speed + speed / acceleration


class TwinRobot:
    """The UR5e of the twin, on a compiled :mod:`sim.model` scene (module docstring).

    Args:
        model: the compiled twin (``sim.model.load_model``).
        data: its ``MjData``; the arm starts (at rest, reference = present joint angles) from
            ``data.qpos``, e.g. after ``mj_resetDataKeyframe`` to ``home``.
        params: controller constants; default ``URControllerParams()``.
        seed: seed or generator of the F/T errors (same seed -> same readings).
        paced: sleep so that simulated time tracks the wall clock (module docstring).
        handles: ``TwinHandles.of(model)`` if already built.

    Raises:
        InvalidInput: the period is not a whole number of timesteps, or the arm starts
            outside its joint limits.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        params: URControllerParams | None = None,
        *,
        seed: int | np.random.Generator = 0,
        paced: bool = False,
        handles: TwinHandles | None = None,
    ) -> None:
        self._params = URControllerParams() if params is None else params
        if not isinstance(self._params, URControllerParams):
            raise InvalidInput(f"params must be a URControllerParams, got {type(params).__name__}")
        self._m, self._d = model, data
        self._h = h = TwinHandles.of(model) if handles is None else handles
        period, step = self._params.control_period_s, float(model.opt.timestep)
        self._steps = round(period / step)
        if self._steps < 1 or abs(self._steps * step - period) > 1e-9 * period:
            raise InvalidInput(
                f"control_period_s {period:g} s must be a whole multiple of the model "
                f"timestep {step:g} s"
            )
        self._dt, self._h_step = period, step
        self._limit_q = np.array([model.jnt_range[j, 1] for j in h.arm_joints])
        self._q_ref = data.qpos[h.arm_qpos].copy()
        if np.any(np.abs(self._q_ref) > self._limit_q):
            raise InvalidInput(f"the arm starts outside its joint limits: q = {self._q_ref}")
        self._qd_ref = np.zeros(6)
        self._ff = np.array(h.arm_velocity_feedforward)
        data.ctrl[h.arm_ctrl] = self._q_ref
        mujoco.mj_forward(model, data)
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        R_ft = data.site_xmat[h.ft_site].reshape(3, 3)
        origin = data.site_xpos[h.ft_site]
        self._sensor = WristFTSensor(
            self._params.ft,
            rng,
            payload_mass_kg=float(model.body_mass[h.coil_body]),
            com_sensor=R_ft.T @ (data.xipos[h.coil_body] - origin),
            tcp_sensor=R_ft.T @ (data.site_xpos[h.tcp_site] - origin),
            gravity_base=np.array(model.opt.gravity),
            t0_s=float(data.time),
        )
        mass, inertia = self._params.virtual_mass_kg, self._params.virtual_inertia_kgm2
        self._mass = np.array([mass] * 3 + [inertia] * 3)
        tau_lin = self._params.damping_time_constant_s
        tau_rot = self._params.angular_damping_time_constant_s
        self._tau_damping = np.array([tau_lin] * 3 + [tau_rot] * 3)
        self._jac = np.zeros((6, model.nv))
        self._arm_qvel = h.arm_qvel
        self._A = np.zeros((6, 6))
        self._y = np.zeros(6)
        self._speed = np.zeros(6)
        self._pose: FloatArray | None = None
        self._twist = np.zeros(6)
        self._mode = _Mode.IDLE
        self._target = np.zeros(6)
        self._accel = 0.0
        self._deadline = math.inf
        self._servo_goal = np.eye(4)
        self._servo_tau = period
        self._move: _Move | None = None
        self._force: _ForceMode | None = None
        self._held_axes: dict[tuple[float, ...], tuple[int, ...]] = {}
        self._listeners: list[PhysicsListener] = []
        self._paced = bool(paced)
        self._wall_anchor: float | None = None
        self._connected = True
        self._runtime = RuntimeState.PLAYING
        self._safety = SafetyMode.NORMAL
        self._t_protective = -math.inf
        self._last_error = ""
        self._stop_reason = ""
        self._watchdog_s = math.inf
        self._last_kick = float(data.time)
        self._latency = self._params.command_latency_periods
        self._issued: list[Deferred] = []  # this cycle's (latency 1)
        self._due: list[Deferred] = []  # to apply at the start of the next period
        self._set_script_defaults()
        self._refresh()

    # ------------------------------------------------------------------ twin-only API

    @property
    def params(self) -> URControllerParams:
        """The controller constants."""
        return self._params

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model the twin runs."""
        return self._m

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data the twin steps (the orchestrator's and the tests' view)."""
        return self._d

    @property
    def handles(self) -> TwinHandles:
        """Ids and slices into the model."""
        return self._h

    @property
    def sensor(self) -> WristFTSensor:
        """The wrist F/T sensor model (its drawn bias and drift, for tests and reports)."""
        return self._sensor

    @property
    def last_error(self) -> str:
        """Why the last command was refused or the program stopped ("" after a re-upload)."""
        return self._last_error

    @property
    def stop_reason(self) -> str:
        """Why the program last stopped (watchdog, protective stop); kept until re-upload."""
        return self._stop_reason

    @property
    def damping(self) -> float:
        """Present force-mode damping."""
        return self._damping

    @property
    def gain_scaling(self) -> float:
        """Present force-mode gain scaling."""
        return self._gain

    @property
    def in_force_mode(self) -> bool:
        """Force mode is active."""
        return self._force is not None

    def add_physics_listener(self, listener: PhysicsListener) -> None:
        """Call ``listener(t_s, data)`` after every physics step (the twin orchestrator's hook)."""
        self._listeners.append(listener)

    def remove_physics_listener(self, listener: PhysicsListener) -> None:
        """Stop calling ``listener``; InvalidInput if it was not added."""
        try:
            self._listeners.remove(listener)
        except ValueError:
            raise InvalidInput("remove_physics_listener: listener was not added") from None

    def reupload_script(self) -> bool:
        """Upload the control script again (ur_rtde reuploadScript): program PLAYING, gain
        scaling 0.5, damping 0.025, no watchdog, force mode off, any motion braked. False
        while closed or protective-stopped (unlock first)."""
        self._settle()
        if not self._connected:
            return self._refuse("reupload_script: not connected (closed)")
        if self._safety is not SafetyMode.NORMAL:
            return self._refuse("reupload_script: unlock the protective stop first")
        self._force = None
        if self._mode is not _Mode.IDLE:
            self._brake(self._params.brake_deceleration)
        self._runtime = RuntimeState.PLAYING
        self._set_script_defaults()
        self._last_error = self._stop_reason = ""
        self._last_kick = float(self._d.time)
        return True

    def trigger_protective_stop(self) -> bool:
        """Protective-stop the robot (ur_rtde triggerProtectiveStop; a test hook)."""
        self._settle()
        if not self._connected:
            return self._refuse("trigger_protective_stop: not connected (closed)")
        self._stop_program("protective stop triggered", protective=True)
        return True

    def unlock_protective_stop(self) -> bool:
        """Release a protective stop (dashboard ``unlock protective stop``); allowed
        ``protective_stop_unlock_delay_s`` after it. The program stays stopped: call
        :meth:`reupload_script` next. True (no-op) when not protective-stopped."""
        self._settle()
        if self._safety is not SafetyMode.PROTECTIVE_STOP:
            return True
        wait = self._params.protective_stop_unlock_delay_s
        if float(self._d.time) - self._t_protective < wait:
            return self._refuse(f"unlock_protective_stop: allowed {wait:g} s after the stop")
        self._safety = SafetyMode.NORMAL
        return True

    # ------------------------------------------------------------------ state

    def tcp_pose(self) -> FloatArray:
        """TCP pose ``[x, y, z, rx, ry, rz]`` (6,) [m, rad] in the base (the ``tcp`` site)."""
        if self._pose is None:
            R = self._d.site_xmat[self._h.tcp_site].reshape(3, 3)
            rotvec = frames.matrix_to_rotvec(R)
            self._pose = np.concatenate((self._d.site_xpos[self._h.tcp_site], rotvec))
        return self._pose.copy()

    @property
    def _arm_jacobian(self) -> FloatArray:
        """The arm's columns of the TCP Jacobian (6, 6), a view of ``_jac``: taken anew on
        each use, so that a deep copy of the twin (the experiments branch runs that way)
        reads its own Jacobian, not a frozen copy of the original's."""
        return self._jac[:, self._arm_qvel]

    def tcp_force(self) -> FloatArray:
        """Wrench (6,) [N, N·m] the tool applies at the TCP, base axes (:mod:`sim.ftsensor`)."""
        return self._sensor.wrench_base.copy()

    def tcp_speed(self) -> FloatArray:
        """TCP twist ``[v, ω]`` (6,) [m/s, rad/s] in base axes, of the TCP point."""
        return self._speed.copy()

    def joint_positions(self) -> FloatArray:
        """Joint angles (6,) [rad], base to wrist 3."""
        q: FloatArray = self._d.qpos[self._h.arm_qpos].copy()
        return q

    def status(self) -> RobotStatus:
        """Runtime state, safety mode, program and connection; timestamp = simulated time."""
        return RobotStatus(
            runtime_state=self._runtime,
            safety_mode=self._safety,
            program_running=self._runtime is RuntimeState.PLAYING,
            connected=self._connected,
            timestamp_s=float(self._d.time),
        )

    # ------------------------------------------------------------------ realtime commands

    def speed_l(self, twist_base: FloatArray, acceleration: float, time_s: float) -> bool:
        """Ramp the TCP to ``twist_base`` (6,) [m/s, rad/s], base axes, at ``acceleration``
        [m/s², (0, 150]]; after ``time_s`` [s] (> 0) decelerate to rest, 0 = keep it."""
        return self._deferrable(validate_command("speed_l", (twist_base, acceleration, time_s)))

    def servo_l(
        self,
        ur_pose: FloatArray,
        speed: float,
        acceleration: float,
        time_s: float,
        lookahead_s: float,
        gain: float,
    ) -> bool:
        """Servo the TCP toward ``ur_pose`` (6,) (module docstring: a simple emulation)."""
        args = (ur_pose, speed, acceleration, time_s, lookahead_s, gain)
        return self._deferrable(validate_command("servo_l", args))

    def force_mode(
        self,
        task_frame: FloatArray,
        selection: FloatArray,
        wrench: FloatArray,
        force_type: int,
        limits: FloatArray,
    ) -> bool:
        """Enter or update force mode (module docstring); only type 2 is emulated."""
        args = (task_frame, selection, wrench, force_type, limits)
        return self._deferrable(validate_command("force_mode", args))

    def kick_watchdog(self) -> bool:
        """Tell the watchdog the controller is alive."""
        return self._deferrable(Deferred("kick_watchdog", ()))

    def force_mode_set_damping(self, damping: float) -> bool:
        """Set the force-mode damping, UR's range [0, 1]; outside it: False (last_error)."""
        return self._deferrable(validate_command("force_mode_set_damping", (damping,)))

    def force_mode_set_gain_scaling(self, scaling: float) -> bool:
        """Set the force-mode gain scaling, UR's range [0, 2]; outside it: False (last_error)."""
        return self._deferrable(validate_command("force_mode_set_gain_scaling", (scaling,)))

    def zero_ft_sensor(self) -> bool:
        """Subtract the present F/T reading from later ones (do it out of contact)."""
        return self._deferrable(Deferred("zero_ft_sensor", ()))

    def set_watchdog(self, min_frequency_hz: float) -> bool:
        """Stop the program if simulated time passes ``1/f`` [s] without a command or kick."""
        return self._deferrable(validate_command("set_watchdog", (min_frequency_hz,)))

    def script_state(self) -> ScriptState:
        """What decides, when a command is called, whether the program accepts it."""
        return ScriptState(
            self._connected, self._safety, self._runtime, self._stop_reason, self._force is not None
        )

    def apply_deferred(self, command: Deferred) -> None:
        """Apply a command accepted earlier (``command_latency_periods``, or the pipelined
        twin's process) if the program still accepts it now: kick the watchdog and apply;
        else drop it, the reason in :attr:`last_error`."""
        reason = _state_refusal(command.command, self.script_state())
        if reason is None:
            self._last_kick = float(self._d.time)
            self._apply(command)
        else:
            self._last_error = f"{command.command} dropped before it took effect: {reason}"

    def _deferrable(self, command: Deferred) -> bool:
        """A deferrable command, validated: refused now, applied now (latency 0), or queued."""
        reason = command_refusal(command, self.script_state())
        if reason is not None:
            return self._refuse(reason)
        if self._latency:
            self._issued.append(command)
        else:
            self._last_kick = float(self._d.time)
            self._apply(command)
        return True

    def _apply(self, command: Deferred) -> None:
        name, args = command.command, command.args
        if name == "force_mode":
            self._apply_force_mode(*args[:4])  # args[4], the type, was checked when called
        elif name == "speed_l":
            twist, accel, duration = args
            self._mode, self._target, self._accel = _Mode.SPEED, twist, accel
            self._deadline = float(self._d.time) + duration if duration > 0.0 else math.inf
        elif name == "servo_l":
            goal, duration, lookahead = args
            self._mode, self._servo_goal = _Mode.SERVO, goal
            self._servo_tau = max(duration, lookahead, self._dt)
        elif name == "force_mode_set_damping":
            self._set_damping(args[0])
        elif name == "force_mode_set_gain_scaling":
            self._gain = float(args[0])
            self._drive = self._gain * self._input
        elif name == "zero_ft_sensor":
            self._sensor.zero()
        elif name == "set_watchdog":
            self._watchdog_s = 1.0 / args[0]
        # kick_watchdog: the kick is all it does

    def _apply_force_mode(
        self,
        pose: FloatArray,
        axes: tuple[float, ...],
        command: FloatArray,
        bounds: FloatArray,
    ) -> None:
        R_task = frames.rotvec_to_matrix(pose[3:])
        held = self._held_axes.get(axes)
        if held is None:  # the held axes of each selection, computed once
            held = self._held_axes[axes] = tuple(i for i in range(6) if axes[i] == 0.0)
        state = self._force
        if state is None or state.held != held:
            velocity = np.concatenate((R_task.T @ self._twist[:3], R_task.T @ self._twist[3:]))
            velocity[list(held)] = 0.0
            tcp = self._h.tcp_site
            state = _ForceMode(
                R_task=R_task,
                held=held,
                wrench=command,
                limits=bounds,
                negative_limits=-bounds,
                velocity=velocity,
                p_hold=self._d.site_xpos[tcp].copy(),
                R_hold=self._d.site_xmat[tcp].reshape(3, 3).copy(),
            )
            self._force, self._mode = state, _Mode.FORCE
        state.R_task, state.wrench = R_task, command
        state.limits, state.negative_limits = bounds, -bounds

    # ------------------------------------------------------------------ blocking commands

    def move_l(self, ur_pose: FloatArray, speed: float, acceleration: float) -> bool:
        """Move the TCP on a straight line to ``ur_pose`` (6,) at ``speed`` [m/s, (0, 3]] with
        ``acceleration`` [m/s², (0, 150]]; runs periods until there (module docstring)."""
        goal = frames.ur_pose_to_matrix(ur_pose, "ur_pose")
        v = as_float(speed, "speed", low=0.0, high=MAX_TOOL_SPEED, low_open=True)
        a = _acceleration(acceleration, "acceleration")
        self._settle()
        if not self._accept_motion("move_l"):
            return False
        if self._mode is not _Mode.IDLE and not self._run_brake(a):
            return False
        tcp = self._h.tcp_site
        p0 = self._d.site_xpos[tcp].copy()
        R0 = self._d.site_xmat[tcp].reshape(3, 3).copy()
        delta, rotvec = goal[:3, 3] - p0, frames.matrix_to_rotvec(goal[:3, :3] @ R0.T)
        length, angle = float(np.linalg.norm(delta)), float(np.linalg.norm(rotvec))
        t_line, t_turn = _profile_duration(length, v, a), _profile_duration(angle, v, a)
        distance = length if t_line >= t_turn else angle
        move = _Move(
            p0=p0,
            delta=delta,
            R0=R0,
            rotvec=rotvec,
            distance=distance,
            speed=v,
            acceleration=a,
            duration_s=max(t_line, t_turn),
            t0_s=float(self._d.time),
        )
        self._move, self._mode = move, _Mode.MOVE
        deadline = move.t0_s + move.duration_s + self._params.move_settle_timeout_s
        while True:
            self._advance()
            if self._mode is not _Mode.MOVE:
                return False  # a stop ended it; the reason is in last_error
            self._last_kick = float(self._d.time)
            if float(self._d.time) >= move.t0_s + move.duration_s and self._at(goal):
                self._mode, self._move = _Mode.IDLE, None
                self._twist[:] = 0.0
                return True
            if float(self._d.time) > deadline:
                self._mode, self._move = _Mode.IDLE, None
                self._twist[:] = 0.0
                return self._refuse("move_l: the target was not reached within the timeout")

    def force_mode_stop(self) -> bool:
        """Leave force mode and brake at ``force_mode_stop_deceleration`` (blocking)."""
        self._settle()
        if not self._accept("force_mode_stop"):
            return False
        self._force = None
        return self._run_brake(self._params.force_mode_stop_deceleration)

    def speed_stop(self, deceleration: float) -> bool:
        """Brake any motion to rest at ``deceleration`` [m/s², rad/s²] (blocking); ends force
        mode too (a stop always stops)."""
        return self._stop_command("speed_stop", deceleration)

    def stop_l(self, deceleration: float) -> bool:
        """As :meth:`speed_stop` (stopL)."""
        return self._stop_command("stop_l", deceleration)

    # ------------------------------------------------------------------ the period

    def init_period(self) -> float:
        """The simulated time [s] at the start of this period."""
        return float(self._d.time)

    def wait_period(self, t_start: float) -> None:
        """Advance the simulation by exactly one control period (``t_start`` is only checked:
        the twin is lock-step, module docstring)."""
        as_float(t_start, "t_start")
        self._advance()

    def close(self) -> None:
        """End force mode, brake any motion to rest (running periods), disconnect; idempotent."""
        if not self._connected:
            return
        self._settle()
        self._force = None
        if self._mode is not _Mode.IDLE:
            self._run_brake(self._params.brake_deceleration)
        self._connected = False
        self._runtime = RuntimeState.STOPPED

    # ------------------------------------------------------------------ internals

    def _set_script_defaults(self) -> None:
        self._gain = SCRIPT_GAIN_SCALING
        self._set_damping(SCRIPT_DAMPING)
        self._watchdog_s = math.inf

    def _set_damping(self, value: float) -> None:
        """Per-axis decay and input gain of the exact (zero-order-hold) discretization of
        ``M·v̇ = g·(w_cmd − w_meas) − c·v``, ``c = M·d/τ_d`` (module docstring)."""
        self._damping = value
        rate = value * self._dt / self._tau_damping  # c·Δt/M per axis
        self._decay = np.exp(-rate)
        if value > 0.0:
            # (1 − e^{−cΔt/M})/c, written so that it tends to Δt/M as d → 0.
            self._input = -np.expm1(-rate) * self._tau_damping / (self._mass * value)
        else:
            self._input = self._dt / self._mass
        self._drive = self._gain * self._input  # per-axis velocity change per unit error

    def _refuse(self, reason: str) -> bool:
        self._last_error = reason
        return False

    def _accept(self, command: str) -> bool:
        """Whether a command that acts now may run; kicks the watchdog when it may."""
        reason = _state_refusal(command, self.script_state(), motion=False)
        if reason is not None:
            return self._refuse(reason)
        self._last_kick = float(self._d.time)
        return True

    def _accept_motion(self, command: str) -> bool:
        if not self._accept(command):
            return False
        if self._force is not None:
            return self._refuse(f"{command}: force mode is active (call force_mode_stop first)")
        return True

    def _settle(self) -> None:
        """Before a command that acts at once, with latency 1: the period in flight runs (with
        the commands due at its start), then this cycle's commands are applied, as the UR
        applies them at the tick before a command sent after them. A closed robot runs no
        period."""
        if self._latency and self._connected:
            self._advance()
            due, self._due = self._due, []
            for command in due:
                self.apply_deferred(command)

    def _drop_commands(self) -> None:
        """Forget the commands not yet applied (a stop of the program)."""
        self._issued, self._due = [], []

    def _stop_command(self, command: str, deceleration: float) -> bool:
        decel = _acceleration(deceleration, "deceleration")
        self._settle()
        if not self._accept(command):
            return False
        self._force = None
        return self._run_brake(decel)

    def _brake(self, deceleration: float) -> None:
        self._mode, self._accel, self._move = _Mode.BRAKE, deceleration, None

    def _run_brake(self, deceleration: float) -> bool:
        """Brake to rest, running periods (blocking commands); False if a stop intervened."""
        self._brake(deceleration)
        end = float(self._d.time) + _BLOCKING_LIMIT_S
        running = self._runtime is RuntimeState.PLAYING
        while (self._mode is _Mode.BRAKE or not self._at_rest()) and float(self._d.time) < end:
            self._advance()
            self._last_kick = float(self._d.time)
        return not running or self._runtime is RuntimeState.PLAYING

    def _at_rest(self) -> bool:
        """The measured TCP speed is below :data:`REST_SPEED` / :data:`REST_ANGULAR_SPEED`."""
        v = self._speed
        return bool(
            float(v[:3] @ v[:3]) <= REST_SPEED**2 and float(v[3:] @ v[3:]) <= REST_ANGULAR_SPEED**2
        )

    def _stop_program(self, reason: str, *, protective: bool) -> None:
        """A safety or watchdog stop: program STOPPED, force mode off, brake."""
        self._last_error = self._stop_reason = reason
        self._runtime = RuntimeState.STOPPED
        self._drop_commands()
        if protective:
            self._safety = SafetyMode.PROTECTIVE_STOP
            self._t_protective = float(self._d.time)
        self._force = None
        self._brake(self._params.brake_deceleration)

    def _at(self, goal: FloatArray) -> bool:
        tcp = self._h.tcp_site
        error = goal[:3, 3] - self._d.site_xpos[tcp]
        R = self._d.site_xmat[tcp].reshape(3, 3)
        return bool(
            float(error @ error) <= self._params.move_position_tolerance_m**2
            and frames.rotation_angle(goal[:3, :3] @ R.T) <= self._params.move_angle_tolerance_rad
        )

    def _advance(self) -> None:
        """One control period: the commands due, controller update, the physics steps, the
        state refresh."""
        if self._latency:
            due, self._due, self._issued = self._due, self._issued, []
            for command in due:
                self.apply_deferred(command)
        self._control()
        m, d, h = self._m, self._d, self._h
        qd = self._qd_ref
        base = self._q_ref + self._ff * qd
        step = qd * self._h_step
        ctrl = d.ctrl
        for k in range(self._steps):
            ctrl[h.arm_ctrl] = base + k * step
            mujoco.mj_step(m, d)
            for listener in self._listeners:
                listener(float(d.time), d)
        self._q_ref += qd * self._dt
        self._refresh()
        self._check_limits()
        if self._paced:
            self._pace()

    def _pace(self) -> None:
        """Wait until the wall clock reaches the simulated time (as ur_rtde's waitPeriod:
        sleep, then spin the last ``_SPIN_S`` so that a late wake-up of the OS's sleep does
        not make the period long)."""
        now, sim = time.monotonic(), float(self._d.time)
        if self._wall_anchor is None or now > self._wall_anchor + sim:
            self._wall_anchor = now - sim  # never ahead of the wall clock, never a burst
            return
        deadline = self._wall_anchor + sim
        if deadline - now > _SPIN_S:
            time.sleep(deadline - now - _SPIN_S)
        while time.monotonic() < deadline:
            pass

    def _refresh(self) -> None:
        """Kinematics, Jacobian, TCP speed and the F/T sample at the present state."""
        m, d, h = self._m, self._d, self._h
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        self._pose = None
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], h.tcp_site)
        self._speed = self._arm_jacobian @ d.qvel[h.arm_qvel]
        R_ft = d.site_xmat[h.ft_site].reshape(3, 3)
        sensors = d.sensordata
        self._sensor.sample(float(d.time), sensors[h.ft_force], sensors[h.ft_torque], R_ft)

    def _check_limits(self) -> None:
        t = float(self._d.time)
        if self._runtime is RuntimeState.PLAYING and t - self._last_kick > self._watchdog_s:
            self._stop_program(
                f"watchdog: no command for {t - self._last_kick:.3f} s "
                f"(limit {self._watchdog_s:.3f} s)",
                protective=False,
            )
        force = self._sensor.wrench_base
        limit = self._params.protective_force_limit_n
        if self._safety is SafetyMode.NORMAL and float(force[:3] @ force[:3]) > limit * limit:
            self._stop_program(
                f"protective stop: TCP force {math.sqrt(float(force[:3] @ force[:3])):.1f} N "
                f"exceeds {limit:g} N",
                protective=True,
            )

    def _control(self) -> None:
        """Set the joint speeds of this period from the mode's TCP twist."""
        mode = self._mode
        if mode is _Mode.SPEED:
            if float(self._d.time) >= self._deadline:
                self._brake(self._accel)
            else:
                self._ramp(self._target, self._accel)
        elif mode is _Mode.SERVO:
            target = self._pose_error(self._servo_goal) / self._servo_tau
            self._ramp(target, self._params.servo_acceleration)
        elif mode is _Mode.MOVE and self._move is not None:
            self._move_twist(self._move)
        elif mode is _Mode.FORCE and self._force is not None:
            self._force_twist(self._force)
        if self._mode is _Mode.BRAKE:
            self._ramp(np.zeros(6), self._accel)
            if not np.any(self._twist):
                self._mode = _Mode.IDLE
        if self._mode is _Mode.IDLE:
            self._twist[:] = 0.0
            self._qd_ref = np.zeros(6)
            return
        self._solve_ik()

    def _ramp(self, target: FloatArray, acceleration: float) -> None:
        """Move the twist toward ``target`` by at most ``acceleration·Δt`` (whole vector)."""
        delta = target - self._twist
        step = acceleration * self._dt
        linear, angular = float(delta[:3] @ delta[:3]), float(delta[3:] @ delta[3:])
        largest = math.sqrt(max(linear, angular))
        if largest <= step:
            self._twist = target.copy()
        else:
            self._twist = self._twist + (step / largest) * delta

    def _pose_error(self, goal: FloatArray) -> FloatArray:
        """Twist-shaped error (6,) of the TCP to ``goal`` (4, 4): position, rotvec, base."""
        tcp = self._h.tcp_site
        R = self._d.site_xmat[tcp].reshape(3, 3)
        rotvec = frames.matrix_to_rotvec(goal[:3, :3] @ R.T)
        return np.concatenate((goal[:3, 3] - self._d.site_xpos[tcp], rotvec))

    def _move_twist(self, move: _Move) -> None:
        """Feed-forward of the move_l profile plus feedback to its reference pose."""
        tau = float(self._d.time) - move.t0_s
        fraction, rate = _trapezoid(move.distance, move.speed, move.acceleration, tau)
        reference = np.eye(4)
        reference[:3, 3] = move.p0 + fraction * move.delta
        reference[:3, :3] = frames.rotvec_to_matrix(fraction * move.rotvec) @ move.R0
        feedforward = rate * np.concatenate((move.delta, move.rotvec))
        self._twist = feedforward + self._pose_error(reference) / self._params.pose_time_constant_s

    def _force_twist(self, state: _ForceMode) -> None:
        """The force-mode admittance of this period (module docstring)."""
        R, w, v = state.R_task, self._sensor.wrench_base, state.velocity
        # Rows [f; τ] @ R are (Rᵀf)ᵀ and (Rᵀτ)ᵀ: the measured wrench in task-frame axes.
        error = state.wrench - (w.reshape(2, 3) @ R).ravel()
        v *= self._decay
        v += self._drive * error
        np.minimum(v, state.limits, out=v)
        np.maximum(v, state.negative_limits, out=v)
        if state.held:
            tcp = self._h.tcp_site
            held = state.held
            # Only the deviations of held axes are computed (TMS holds rotation about z only).
            linear = R.T @ (self._d.site_xpos[tcp] - state.p_hold) if held[0] < 3 else _ZERO3
            angular = (
                R.T @ frames.matrix_to_rotvec(self._d.site_xmat[tcp].reshape(3, 3) @ state.R_hold.T)
                if held[-1] >= 3
                else _ZERO3
            )
            hold_rate = 1.0 / self._params.hold_time_constant_s
            for axis in held:
                deviation = float(linear[axis] if axis < 3 else angular[axis - 3])
                limit = float(state.limits[axis])
                if abs(deviation) > limit:
                    self._stop_program(
                        f"protective stop: force-mode deviation {deviation:.4g} on task "
                        f"axis {axis} exceeds the limit {limit:.4g}",
                        protective=True,
                    )
                    return
                v[axis] = -hold_rate * deviation
        self._twist[:] = (v.reshape(2, 3) @ R.T).ravel()  # R v, linear and angular

    def _solve_ik(self) -> None:
        """Joint speeds of the twist by damped least squares, scaled to the speed limit."""
        J, A = self._arm_jacobian, self._A
        np.matmul(J, J.T, out=A)
        A.flat[::7] += self._params.ik_damping_m**2
        mujoco.mju_cholFactor(A, 0.0)
        mujoco.mju_cholSolve(self._y, A, self._twist)
        qd = J.T @ self._y
        peak = float(np.abs(qd).max())
        if peak > self._params.joint_speed_limit:
            scale = self._params.joint_speed_limit / peak
            qd *= scale
            self._twist *= scale
        if (np.abs(self._q_ref + qd * self._dt) > self._limit_q).any():
            self._stop_program("protective stop: joint limit", protective=True)
            qd[:] = 0.0
            self._twist[:] = 0.0
        self._qd_ref = qd


def _acceleration(value: float, name: str) -> float:
    return as_float(value, name, low=0.0, high=MAX_TOOL_ACCELERATION, low_open=True)


def _vectors6(values: tuple[FloatArray, ...], names: tuple[str, ...]) -> FloatArray:
    """``as_array(value, (6,), name)`` of each value, stacked (k, 6): one conversion and one
    finiteness test for the 500 Hz commands, the per-argument checks (and their messages) when
    that fails."""
    try:
        stacked = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        stacked = None
    if stacked is None or stacked.shape != (len(values), 6) or not all_finite(stacked):
        stacked = np.stack([as_array(v, (6,), n) for v, n in zip(values, names, strict=True)])
    return stacked


def validate_command(command: str, args: tuple[Any, ...]) -> Deferred:
    """The :class:`Deferred` of a deferrable command with its arguments as the Robot method
    takes them, validated and converted (what :meth:`TwinRobot._apply` reads).

    Raises:
        InvalidInput: a malformed argument (the message names it and what is allowed), or
            a command not in :data:`DEFERRED_COMMANDS`.
    """
    if command == "speed_l":
        twist_base, acceleration, time_s = args
        twist = as_array(twist_base, (6,), "twist_base")
        accel = _acceleration(acceleration, "acceleration")
        return Deferred(command, (twist, accel, as_float(time_s, "time_s", low=0.0)))
    if command == "servo_l":
        ur_pose, speed, acceleration, time_s, lookahead_s, gain = args
        goal = frames.ur_pose_to_matrix(ur_pose, "ur_pose")
        as_float(speed, "speed", low=0.0)
        as_float(acceleration, "acceleration", low=0.0)
        duration = as_float(time_s, "time_s", low=0.0)
        low, high = SERVO_LOOKAHEAD_RANGE_S
        lookahead = as_float(lookahead_s, "lookahead_s", low=low, high=high)
        as_float(gain, "gain", low=SERVO_GAIN_RANGE[0], high=SERVO_GAIN_RANGE[1])
        return Deferred(command, (goal, duration, lookahead))
    if command == "force_mode":
        task_frame, selection, wrench, force_type, limits = args
        pose, chosen, target, bounds = _vectors6(
            (task_frame, selection, wrench, limits), ("task_frame", "selection", "wrench", "limits")
        )
        axes = tuple(chosen.tolist())
        if not _BINARY.issuperset(axes):
            raise InvalidInput(f"selection must hold only 0 and 1, got {list(axes)}")
        if min(bounds.tolist()) < 0.0:
            raise InvalidInput(f"limits must be ≥ 0, got {bounds.tolist()}")
        if isinstance(force_type, bool) or not isinstance(force_type, int | np.integer):
            raise InvalidInput(f"force_type must be an integer, got {force_type!r}")
        return Deferred(command, (pose, axes, target, bounds, int(force_type)))
    if command == "force_mode_set_damping":
        return Deferred(command, (as_float(args[0], "damping"),))
    if command == "force_mode_set_gain_scaling":
        return Deferred(command, (as_float(args[0], "scaling"),))
    if command == "set_watchdog":
        frequency = as_float(args[0], "min_frequency_hz", low=0.0, low_open=True)
        return Deferred(command, (frequency,))
    if command in ("kick_watchdog", "zero_ft_sensor"):
        return Deferred(command, ())
    raise InvalidInput(f"{command!r} is not deferrable; allowed: {', '.join(DEFERRED_COMMANDS)}")


def command_refusal(command: Deferred, state: ScriptState) -> str | None:
    """Why the program refuses ``command`` when it is called in ``state`` (the message of
    :attr:`TwinRobot.last_error`), or None when it accepts it."""
    name, args = command.command, command.args
    reason = _state_refusal(name, state)
    if reason is not None:
        return reason
    if name == "force_mode" and args[4] != 2:
        return (
            f"force_mode: type {args[4]} is not emulated by the twin (only type 2, "
            "frame not transformed)"
        )
    if name == "force_mode_set_damping" and not 0.0 <= args[0] <= 1.0:
        return f"force_mode_set_damping: {args[0]:g} is outside [0, 1]"
    if name == "force_mode_set_gain_scaling" and not 0.0 <= args[0] <= 2.0:
        return f"force_mode_set_gain_scaling: {args[0]:g} is outside [0, 2]"
    return None


def _state_refusal(command: str, state: ScriptState, *, motion: bool | None = None) -> str | None:
    """The program's refusal of ``command`` in ``state``: closed, stopped by safety, not
    running, or (a motion command: speed_l, servo_l) force mode active; None if it runs."""
    if not state.connected:
        return f"{command}: not connected (closed)"
    if state.safety is not SafetyMode.NORMAL:
        return f"{command}: {state.safety.name} ({state.stop_reason})"
    if state.runtime is not RuntimeState.PLAYING:
        return f"{command}: the program is not running ({state.stop_reason}); reupload_script"
    is_motion = command in ("speed_l", "servo_l") if motion is None else motion
    if is_motion and state.in_force_mode:
        return f"{command}: force mode is active (call force_mode_stop first)"
    return None
