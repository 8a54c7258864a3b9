"""Constants of the emulated UR e-Series controller (:class:`URControllerParams`).

What ``sim.ur.TwinRobot`` needs beyond the MuJoCo scene: the control period, the differential
IK, the motion tracking, the force-mode admittance and the safety behaviour. Where UR documents
a value it is cited; the force-mode dynamics are not published, so their defaults were
identified against the paper's statements as docs/twin.md explains. Units SI.

Script constants (UR-RTDE.md): the ur_rtde control script starts with
``force_mode_set_gain_scaling(0.5)`` and ``force_mode_set_damping(0.025)``; the twin starts
"just uploaded" with these (:data:`SCRIPT_GAIN_SCALING`, :data:`SCRIPT_DAMPING`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from control.arrays import float_field
from control.errors import InvalidInput
from control.robot.protocol import CONTROL_PERIOD_S
from sim.ftsensor import FTSensorParams
from sim.model_params import UR5eParams

SCRIPT_DAMPING = 0.025
"""Force-mode damping set by the uploaded ur_rtde script (UR-RTDE.md); UR's own default 0.005."""
SCRIPT_GAIN_SCALING = 0.5
"""Force-mode gain scaling set by the uploaded ur_rtde script (UR-RTDE.md); UR's default 1."""
MAX_TOOL_SPEED = 3.0
"""ur_rtde's client-side range check on tool speeds [m/s] (UR-RTDE.md)."""
MAX_TOOL_ACCELERATION = 150.0
"""ur_rtde's client-side range check on tool accelerations [m/s²] (UR-RTDE.md)."""
SERVO_LOOKAHEAD_RANGE_S = (0.03, 0.2)
"""ur_rtde's range for the servo lookahead time [s] (UR-RTDE.md)."""
SERVO_GAIN_RANGE = (100.0, 2000.0)
"""ur_rtde's range for the servo gain (UR-RTDE.md)."""


@dataclass(frozen=True)
class URControllerParams:
    """The emulated UR controller (``sim.ur`` module docstring for how each is used).

    Attributes:
        control_period_s: controller period [s]; 2 ms (RTDE 500 Hz). Must be a whole multiple
            of the model timestep (checked by ``TwinRobot``).
        joint_speed_limit: largest joint speed [rad/s] the IK may command; whole-vector scaling
            keeps the TCP path. Default ``UR5eParams.speed_limit`` (180°/s).
        ik_damping_m: λ [m] of the damped least squares ``q̇ = Jᵀ(JJᵀ + λ²I)⁻¹·twist``. 1 mm:
            with the UR5e's singular values of 0.1-1 m away from singularities the twist
            error is ≤ (λ/σ)² ≈ 1e-4 of the command; near a singularity the joint speed stays
            bounded (≈ |twist|/2λ) and is then scaled to the joint speed limit.
        pose_time_constant_s: time constant [s] of the pose feedback that move_l and servo_l
            add to their feed-forward twist (pose error / τ, on the measured TCP pose); 20 ms,
            well below the joint servos' bandwidth (~100 rad/s).
        move_position_tolerance_m: move_l is done when the TCP is this close to the target
            [m]; 0.01 mm.
        move_angle_tolerance_rad: ... and its orientation this close [rad]; 1e-4 rad (0.006°).
        move_settle_timeout_s: move_l fails (returns False) if not done this long [s] after
            its profile ends; 2 s.
        servo_acceleration: bound [m/s², rad/s²] on the change of the servo_l twist; 5
            (assumption: UR ignores servo_l's own speed/acceleration arguments).
        brake_deceleration: deceleration [m/s², rad/s²] of the brake after a protective stop,
            a watchdog stop, a script re-upload and close(); 10, as forceModeStop's stopl(10).
        force_mode_stop_deceleration: [m/s², rad/s²] after force_mode_stop: 10, the ur_rtde
            script's ``stopl(10)`` (UR-RTDE.md).
        virtual_mass_kg: force-mode admittance mass [kg] on the linear axes (TWIN-NOTES
            pitfall 1: a massless damper fed by the inertial sensor limit-cycles). It must
            exceed gain_scaling times the coil mass, whose inertia the sensor feeds back.
            10 kg (docs/twin.md "Identification").
        virtual_inertia_kgm2: admittance inertia [kg·m²] on the rotational axes; 0.05 kg·m²
            (docs/twin.md).
        damping_time_constant_s: τ_d [s] of the linear axes: the damping coefficient is
            ``c = M·d/τ_d`` for damping ``d`` (d = 1 "decelerates quickly", d = 0 keeps its
            speed, UR's wording), so the terminal speed is ``g·F/c``. 1 ms: at the paper's
            d = 0.1, c = 1000 N·s/m (1 mm/s per newton). Identified within bounds
            (docs/twin.md): heavier damping leaves 5 and 10 N fixed forces unable to seat
            the coil within SAFETY.md's 2 s at > 10 mm error.
        angular_damping_time_constant_s: τ_d [s] of the rotational axes (c = I·d/τ_d):
            0.25 ms, c = 20 N·m·s/rad at d = 0.1. Identified from the paper's E4 (docs/twin.md):
            at 1 ms and 0.5 ms the torque law at k_p = 4 rocked the coil off the head and the
            rebound tripped the 45 N abort; at 0.25 ms k_p = 4 is stable and 4.5 rocks more.
        hold_time_constant_s: time constant [s] with which force mode pulls non-compliant
            axes back to the pose held at its start; 20 ms (assumption).
        protective_force_limit_n: TCP force [N] (the F/T reading's magnitude) above which the
            controller protective-stops; 150 N, the UR safety configuration's force limit as
            commonly set (a configured value, not a fixed UR constant).
        protective_stop_unlock_delay_s: a protective stop can be unlocked only this long [s]
            after it happened; 5 s (UR dashboard server ``unlock protective stop``).
        command_latency_periods: 0 or 1. 0 (default, the twin the paper's experiments
            were identified on): a command computed from the state at the start of a period
            drives that period. 1: the UR's RTDE timing, where the controller applies a
            command at the tick after the state it was computed from, so the period in
            flight still follows the previous command (``sim.ur`` module docstring;
            docs/twin.md measures what it changes).
        ft: the wrist F/T sensor's error model.

    Raises:
        InvalidInput: a value is not finite or outside its range.
    """

    control_period_s: float = CONTROL_PERIOD_S
    joint_speed_limit: float = UR5eParams().speed_limit
    ik_damping_m: float = 1.0e-3
    pose_time_constant_s: float = 0.02
    move_position_tolerance_m: float = 1.0e-5
    move_angle_tolerance_rad: float = 1.0e-4
    move_settle_timeout_s: float = 2.0
    servo_acceleration: float = 5.0
    brake_deceleration: float = 10.0
    force_mode_stop_deceleration: float = 10.0
    virtual_mass_kg: float = 10.0
    virtual_inertia_kgm2: float = 0.05
    damping_time_constant_s: float = 1.0e-3
    angular_damping_time_constant_s: float = 2.5e-4
    hold_time_constant_s: float = 0.02
    protective_force_limit_n: float = 150.0
    protective_stop_unlock_delay_s: float = 5.0
    command_latency_periods: int = 0
    ft: FTSensorParams = field(default_factory=FTSensorParams)

    def __post_init__(self) -> None:
        float_field(self, "control_period_s", low=0.0, high=0.1, low_open=True)
        float_field(self, "joint_speed_limit", low=0.0, high=2.0 * math.pi, low_open=True)
        for name in (
            "ik_damping_m",
            "pose_time_constant_s",
            "move_position_tolerance_m",
            "move_angle_tolerance_rad",
            "move_settle_timeout_s",
            "servo_acceleration",
            "brake_deceleration",
            "force_mode_stop_deceleration",
            "virtual_mass_kg",
            "virtual_inertia_kgm2",
            "damping_time_constant_s",
            "angular_damping_time_constant_s",
            "hold_time_constant_s",
            "protective_force_limit_n",
        ):
            float_field(self, name, low=0.0, low_open=True)
        float_field(self, "protective_stop_unlock_delay_s", low=0.0)
        latency = self.command_latency_periods
        if isinstance(latency, bool) or latency not in (0, 1):
            raise InvalidInput(
                f"URControllerParams.command_latency_periods must be 0 or 1, got {latency!r}"
            )
        if not isinstance(self.ft, FTSensorParams):
            raise InvalidInput(
                f"URControllerParams.ft must be an FTSensorParams, got {type(self.ft).__name__}"
            )
