"""The UR5e wrist force/torque sensor of the twin: payload compensation, TCP wrench, errors.

Sign convention (TWIN-NOTES pitfalls 1 and 7; read this before using any number here):

* **Input** (``sim.model``): MuJoCo's ``ft_force`` / ``ft_torque`` sensors give the wrench the
  wrist (parent) applies to the coil (child), in the axes of site ``ft`` (the flange), the
  torque about the site origin. It is inertial: at rest out of contact it reads ``−m·g``, and
  in contact it adds the wrench the coil applies to the head.
* **Output** (:attr:`WristFTSensor.wrench_base`, what ``TwinRobot.tcp_force`` returns, like
  ur_rtde ``getActualTCPForce``): ``[fx, fy, fz, tx, ty, tz]`` [N, N·m] in **base** axes, the
  torque about the **TCP**, **tool-on-environment**: pressing the coil floor into the head
  reads + along tool +z, the sign of the UR ``force_mode`` wrench.

Model, per sample at simulated time ``t`` (all in sensor axes ``s`` until the last step):

1. Payload compensation, as the UR does with a configured payload (mass ``m_cfg``, centre of
   mass ``c``): ``f = f_raw + m_cfg·g_s``, ``τ = τ_raw + c × (m_cfg·g_s)``, with
   ``g_s = R_base_sᵀ·g`` the gravity vector in sensor axes. With ``m_cfg`` equal to the coil
   mass this removes the static weight in every orientation; what is left is the contact
   wrench plus the coil's inertial term ``m·a`` (the UR cannot remove that either).
   ``m_cfg = m + payload_mass_error_kg`` models a wrongly configured payload.
2. Sensor errors, in sensor axes at the sensor origin (where the strain gauges are):
   ``+ bias + drift_rate·(t − t0) + noise``. ``bias`` and ``drift_rate`` are drawn once per
   sensor (normal per axis); ``noise`` is white, normal per axis, one draw per sample.
3. Zeroing (``zero_ftsensor``): :meth:`WristFTSensor.zero` stores the present reading of step
   2 (bias, drift so far and that sample's noise included) and subtracts it from later
   readings, in sensor axes: rotating the tool afterwards shows a payload-mass error, as on
   the UR.
4. Reference point to the TCP: ``τ_tcp = τ − r × f`` with ``r`` the sensor -> TCP offset in
   sensor axes (``sim.model``'s convention).
5. Base axes: ``f_base = R_base_s·f``, ``τ_base = R_base_s·τ_tcp``.

Because the errors enter at the sensor origin, the torque noise at the TCP about tool x and y
is ``sqrt(σ_τ² + (|r|·σ_f)²)`` (the lever adds the force noise), about tool z it is ``σ_τ``.

Randomness: one :class:`numpy.random.Generator`; the draws happen in a fixed order (bias,
drift, then blocks of noise), so the same seed gives the same readings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.arrays import FloatArray, Matrix3, Vec3, as_float, as_vec3, float_field
from control.errors import InvalidInput
from sim.ramp import ramp_fraction

_NOISE_BLOCK = 512
"""Samples of noise drawn at once (the sequence does not depend on the block size)."""


@dataclass(frozen=True)
class FTSensorParams:
    """Errors of the emulated UR5e wrist F/T sensor (module docstring for the model).

    UR5e datasheet: force range 50 N, precision 3.5 N, accuracy 4.0 N; torque range 10 N·m,
    precision 0.2 N·m, accuracy 0.3 N·m (TWIN-NOTES). The defaults are provisional until the
    twin is identified (issue 3 item 4); all are per axis, in sensor axes.

    Attributes:
        noise_force_n: σ [N] of the white force noise per sample; 0.5 N, well inside the
            3.5 N precision (which bounds the spread, not σ).
        noise_torque_nm: σ [N·m] of the white torque noise (at the sensor origin); 0.02 N·m.
        bias_force_n: σ [N] of the constant force bias drawn at start; 1.3 N, so that 3σ stays
            within the 4.0 N accuracy.
        bias_torque_nm: σ [N·m] of the constant torque bias; 0.1 N·m (3σ = the 0.3 N·m
            accuracy).
        drift_force_n_per_s: σ [N/s] of the per-axis force drift rate drawn at start; 0.01 N/s
            (0.3 N over a 30 s experiment; an assumption, UR publishes no drift figure).
        drift_torque_nm_per_s: σ [N·m/s] of the torque drift rate; 0.0005 N·m/s (assumption).
        payload_mass_error_kg: configured payload mass minus the true coil mass [kg]; 0 (the
            payload is configured correctly).
    """

    noise_force_n: float = 0.5
    noise_torque_nm: float = 0.02
    bias_force_n: float = 1.3
    bias_torque_nm: float = 0.1
    drift_force_n_per_s: float = 0.01
    drift_torque_nm_per_s: float = 0.0005
    payload_mass_error_kg: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "noise_force_n",
            "noise_torque_nm",
            "bias_force_n",
            "bias_torque_nm",
            "drift_force_n_per_s",
            "drift_torque_nm_per_s",
        ):
            float_field(self, name, low=0.0)
        float_field(self, "payload_mass_error_kg")


class WristFTSensor:
    """The wrist F/T sensor: one reading per :meth:`sample` (module docstring for the model).

    Args:
        params: the error model.
        rng: the generator all draws come from.
        payload_mass_kg: the true coil mass [kg] (> 0); the configured payload is this plus
            ``params.payload_mass_error_kg`` (must stay ≥ 0).
        com_sensor: the payload centre of mass (3,) [m] in sensor axes, from the sensor origin.
        tcp_sensor: the TCP (3,) [m] in sensor axes, from the sensor origin.
        gravity_base: the gravity vector (3,) [m/s²] in base axes.
        t0_s: simulated time [s] at which the drift starts.

    Raises:
        InvalidInput: a vector is not three finite numbers, or the configured mass is < 0.
    """

    def __init__(
        self,
        params: FTSensorParams,
        rng: np.random.Generator,
        *,
        payload_mass_kg: float,
        com_sensor: Vec3,
        tcp_sensor: Vec3,
        gravity_base: Vec3,
        t0_s: float = 0.0,
    ) -> None:
        if not isinstance(params, FTSensorParams):
            raise InvalidInput(f"params must be an FTSensorParams, got {type(params).__name__}")
        mass = as_float(payload_mass_kg, "payload_mass_kg", low=0.0, low_open=True)
        configured = mass + params.payload_mass_error_kg
        if configured < 0.0:
            raise InvalidInput(
                "FTSensorParams.payload_mass_error_kg makes the configured payload negative: "
                f"{mass:g} + {params.payload_mass_error_kg:g} kg"
            )
        self._params = params
        self._rng = rng
        self._com = [float(v) for v in as_vec3(com_sensor, "com_sensor")]
        self._lever = [float(v) for v in as_vec3(tcp_sensor, "tcp_sensor")]
        self._weight_base = configured * as_vec3(gravity_base, "gravity_base")
        self._t0 = as_float(t0_s, "t0_s")
        force, torque = params.bias_force_n, params.bias_torque_nm
        self._bias: FloatArray = rng.normal(0.0, 1.0, 6) * np.array([force] * 3 + [torque] * 3)
        rate_f, rate_t = params.drift_force_n_per_s, params.drift_torque_nm_per_s
        self._drift: FloatArray = rng.normal(0.0, 1.0, 6) * np.array([rate_f] * 3 + [rate_t] * 3)
        self._bias_values = tuple(self._bias.tolist())
        self._drift_values = tuple(self._drift.tolist())
        self._noise_scale = np.array([params.noise_force_n] * 3 + [params.noise_torque_nm] * 3)
        self._noise = np.empty((0, 6))
        self._next_noise = 0
        self._offset = np.zeros(6)
        self._injected: tuple[float, float, tuple[float, float, float]] | None = None
        self._sensor: FloatArray = np.zeros(6)
        self._base: FloatArray = np.zeros(6)

    @property
    def params(self) -> FTSensorParams:
        """The error model."""
        return self._params

    @property
    def bias(self) -> FloatArray:
        """The constant bias (6,) [N, N·m] drawn at start, sensor axes (a copy)."""
        return self._bias.copy()

    @property
    def drift_rate(self) -> FloatArray:
        """The drift rate (6,) [N/s, N·m/s] drawn at start, sensor axes (a copy)."""
        return self._drift.copy()

    @property
    def wrench_base(self) -> FloatArray:
        """The latest reading (6,) at the TCP in base axes (module docstring); the live array,
        overwritten by every :meth:`sample`: copy it to keep it."""
        return self._base

    @property
    def wrench_sensor(self) -> FloatArray:
        """The latest compensated, zeroed reading (6,) in sensor axes about the sensor origin
        (steps 1-3); the live array."""
        return self._sensor

    def zero(self) -> None:
        """Subtract the present reading (errors included) from later ones (zero_ftsensor)."""
        self._offset += self._sensor

    def inject_force_drift(
        self, at_s: float, duration_s: float, force_sensor: tuple[float, float, float]
    ) -> None:
        """A fault: from ``at_s`` [s] the force reading drifts linearly by ``force_sensor``
        (3,) [N], sensor axes, over ``duration_s`` [s] (0: a step), then stays offset. Zeroing
        after the onset removes the drift so far, as it would on the real sensor.

        Raises:
            InvalidInput: a time is negative or not finite, or the force is not three numbers.
        """
        start = as_float(at_s, "at_s", low=0.0)
        duration = as_float(duration_s, "duration_s", low=0.0)
        x, y, z = (float(v) for v in as_vec3(force_sensor, "force_sensor"))
        self._injected = (start, duration, (x, y, z))

    def sample(
        self, t_s: float, force_raw: FloatArray, torque_raw: FloatArray, R_base_sensor: Matrix3
    ) -> FloatArray:
        """Take one reading from the MuJoCo sensors; returns :attr:`wrench_base`.

        Args:
            t_s: simulated time [s] of the sample (for the drift).
            force_raw: ``sensordata[ft_force]`` (3,) [N], wrist on coil, sensor axes.
            torque_raw: ``sensordata[ft_torque]`` (3,) [N·m] about the sensor origin.
            R_base_sensor: (3, 3) orientation of the sensor site in the base.

        Trusted inputs (called every control period).
        """
        if self._next_noise >= len(self._noise):
            self._noise = self._rng.standard_normal((_NOISE_BLOCK, 6)) * self._noise_scale
            self._next_noise = 0
        noise = self._noise[self._next_noise]
        self._next_noise += 1
        wx, wy, wz = (R_base_sensor.T @ self._weight_base).tolist()  # payload weight, sensor
        cx, cy, cz = self._com
        dt = t_s - self._t0
        # Steps 1-2: payload compensation f += w, τ += c × w; bias, drift and noise; step 3:
        # minus the zero offset. Per element in float arithmetic, in that order (six numpy
        # operations on a 6-vector cost more than the arithmetic).
        fx, fy, fz, tx, ty, tz = (
            raw + compensation + bias + drift * dt + draw - offset
            for raw, compensation, bias, drift, draw, offset in zip(
                (*force_raw.tolist(), *torque_raw.tolist()),
                (wx, wy, wz, cy * wz - cz * wy, cz * wx - cx * wz, cx * wy - cy * wx),
                self._bias_values,
                self._drift_values,
                noise.tolist(),
                self._offset.tolist(),
                strict=True,
            )
        )
        if self._injected is not None:
            start, duration, (ix, iy, iz) = self._injected
            k = ramp_fraction(t_s, start, duration)
            fx, fy, fz = fx + k * ix, fy + k * iy, fz + k * iz
        self._sensor[:] = (fx, fy, fz, tx, ty, tz)
        rx, ry, rz = self._lever
        # Steps 4-5: torque about the TCP, τ − r × f, then both rows into base axes.
        self._base[:] = (
            np.array(
                (
                    (fx, fy, fz),
                    (tx - (ry * fz - rz * fy), ty - (rz * fx - rx * fz), tz - (rx * fy - ry * fx)),
                )
            )
            @ R_base_sensor.T
        ).ravel()
        return self._base
