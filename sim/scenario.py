"""Scenario files: one twin experiment written as TOML, read into an ExperimentConfig.

A scenario file (docs/scenarios.md documents every table and key) names what a run on the
twin varies: the head (size, centre, orientation), the target, the start (full approach from
a home pose, or in contact at an offset), the force law and force profile, ``k_p``, the
tracker and F/T sensor errors, the scalp contact, a head-stage move, the duration and the
seed. Everything else keeps the defaults of the dataclasses it maps to (``sim.twin``,
``sim.experiments``, ``control.controller``), so an empty file is ``ExperimentConfig()``.

Units: the file is in the user's units (mm, degrees, N, s, mm/s, ms) and every key carries
its unit in its name (``offset_mm``, ``yaw_deg``); the returned dataclasses are SI (m, rad,
N, s). Every key is checked here (type, finiteness, range, which mode it belongs to) before
a dataclass is built, so that a malformed file raises one :class:`ScenarioError` naming the
dotted key (``force.newtons``), what was found and what is allowed. A check only a dataclass
makes is re-raised prefixed with the table it was building (``[force] ...``).
"""

from __future__ import annotations

import datetime
import math
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from decimal import Decimal
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, NoReturn, cast

import numpy as np

from control import controller as ctl
from control import frames
from control.arrays import Transform
from control.errors import InvalidInput
from control.force import FixedForce, ForceLaw, ForceProfile, ForceSchedule
from control.tentwenty import ALIASES, TAPE_BOUNDS, TEN_TWENTY_NAMES, beam_f3_distances
from sim.experiments import ExperimentConfig, InContactStart, StageMove, TargetSpec
from sim.model_params import HeadParams, PhysicsParams
from sim.polaris import PolarisParams
from sim.twin import TwinParams
from sim.ur_params import URControllerParams

TargetKind = Literal["ten_twenty", "beam_f3", "manual"]

PER_SI = 1000.0
"""File units per SI unit: mm per m, ms per s, mm/s per m/s."""

KEYS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "": (
            "name",
            "description",
            "seed",
            "duration_s",
            "pipeline",
            "calibration_poses",
            "scalp_points",
        ),
        "head": (
            "semi_axes_mm",
            "centre_raise_mm",
            "forehead_elevation_deg",
            "centre_mm",
            "yaw_deg",
            "pitch_deg",
            "roll_deg",
        ),
        "target": ("kind", "name", "tape_mm", "point_mm"),
        "start": ("mode", "home_mm", "offset_mm", "direction_deg", "clearance_mm"),
        "control": ("law", "k_p"),
        "force": (
            "mode",
            "newtons",
            "f_high_n",
            "f_low_n",
            "upper_joint",
            "lower_joint",
            "e0_floor_mm",
            "rearm_mm",
        ),
        "tracker": (
            "position_rms_mm",
            "rotation_rms_deg",
            "depth_factor",
            "latency_ms",
            "latency_jitter_ms",
            "stylus_fle_mm",
        ),
        "ft": (
            "noise_force_n",
            "noise_torque_nm",
            "bias_force_n",
            "bias_torque_nm",
            "drift_force_n_per_s",
            "drift_torque_nm_per_s",
            "payload_mass_error_kg",
        ),
        "robot": ("command_latency_periods",),
        "scalp": ("timeconst_s", "dampratio", "friction"),
        "stage": ("start_s", "displacement_mm", "speed_mm_s", "retarget"),
    }
)
"""Allowed keys: ``""`` holds the top-level keys, the others are the tables ``[head]`` etc."""

TABLES: tuple[str, ...] = tuple(name for name in KEYS if name)
"""The tables a scenario may contain, in the order they are read."""

MAX_SEED = 2**63 - 1
"""Largest accepted ``seed`` (TOML integers are 64-bit signed)."""

_DEFAULT_TWIN = TwinParams()
_TIMECONST_MIN_S = 2.0 * _DEFAULT_TWIN.scene.physics.timestep
"""MuJoCo silently raises a solref timeconst below 2 physics steps (PhysicsParams)."""
_STAGE_TRAVEL_MM = _DEFAULT_TWIN.scene.stage.travel * PER_SI
_LIMITS = ctl.ControllerParams().force.limits
_FORCE_RANGE_N = (_LIMITS.min_force, _LIMITS.max_force)
"""[2, 40] N: the controller clamps a commanded force to these limits, so a force outside
them in a file would silently not be what runs."""

DEFAULT_YAW_DEG = math.degrees(_DEFAULT_TWIN.scene.head.rotvec_base[2])
"""The head's default yaw [deg] (+90: the subject's left side toward the robot, sim.twin)."""


class ScenarioError(InvalidInput):
    """A scenario file is missing, is not TOML, or holds a key or value that is not allowed.

    Attributes:
        source: the file (or the label given to :func:`parse_scenario`).
        key: the dotted key at fault (``force.newtons``, ``[stage]`` for a table), or None
            when the whole file is at fault (missing, syntax error).
    """

    def __init__(self, source: str, message: str, key: str | None = None) -> None:
        super().__init__(f"{source}: {message}")
        self.source = source
        self.key = key


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario.

    Attributes:
        name: the file's ``name`` label; the file stem when the file gives none (empty for
            a mapping without one).
        description: the file's ``description``, or "".
        config: the run it describes.
    """

    name: str
    description: str
    config: ExperimentConfig


# --------------------------------------------------------------------------- public API


def load_scenario(path: Path) -> ExperimentConfig:
    """The ExperimentConfig of the scenario file ``path`` (docs/scenarios.md).

    Raises:
        ScenarioError: the file is missing or unreadable, is not valid TOML (the message
            gives the line and column), or holds a key or value that is not allowed.
    """
    return read_scenario(path).config


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> ExperimentConfig:
    """The ExperimentConfig of a scenario already parsed from TOML (a mapping of tables).

    Args:
        data: the top-level table, as ``tomllib.loads`` returns it.
        source: names the scenario in error messages.

    Raises:
        ScenarioError: a key or value that is not allowed (the message names the dotted key).
    """
    return scenario_from_mapping(data, source).config


def read_scenario(path: Path) -> Scenario:
    """Read and parse the scenario file ``path``; its name defaults to the file stem.

    Raises:
        ScenarioError: as :func:`load_scenario`.
    """
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(source, "scenario file not found") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(source, f"the file is not UTF-8 text (TOML must be): {exc}") from None
    except OSError as exc:
        raise ScenarioError(source, f"cannot read the scenario file: {exc.strerror}") from None
    scenario = scenario_from_toml(text, source)
    if not scenario.name:
        scenario = replace(scenario, name=Path(path).stem)
    return scenario


def scenario_from_toml(text: str, source: str = "<scenario>") -> Scenario:
    """Parse scenario TOML text.

    Raises:
        ScenarioError: a TOML syntax error (with its line and column) or a key or value that
            is not allowed.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, f"TOML syntax error: {exc}") from None
    return scenario_from_mapping(data, source)


def scenario_from_mapping(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Parse an already-decoded scenario (module docstring; docs/scenarios.md).

    Raises:
        ScenarioError: a key or value that is not allowed (the message names the dotted key).
    """
    if not isinstance(data, Mapping):
        raise ScenarioError(source, f"a scenario must be a table of keys, got {_found(data)}")
    return _Parser(data, source).scenario()


# --------------------------------------------------------------------------- value checks


def _found(value: object) -> str:
    """How a value found in the file is shown in a message: the value and its TOML type."""
    if isinstance(value, bool):
        return f"{'true' if value else 'false'} (a boolean)"
    if isinstance(value, int):
        return f"{_short(str(value))} (an integer)"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan (NaN is not a number the scenario accepts)"
        if math.isinf(value):
            return f"{'-' if value < 0 else ''}inf (infinity is not allowed)"
        return f"{value!r} (a float)"
    if isinstance(value, str):
        return f"{_short(repr(value))} (a string)"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list | tuple):
        return f"{_short(repr(list(value)))} (an array of {len(value)})"
    if isinstance(value, datetime.date | datetime.time):
        return f"{value} (a date/time)"
    return f"{_short(repr(value))} (a {type(value).__name__})"


def _short(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _interval(
    low: float | None, high: float | None, low_open: bool, high_open: bool, unit: str
) -> str:
    left = "(" if low_open or low is None else "["
    right = ")" if high_open or high is None else "]"
    lo = "-inf" if low is None else f"{low:g}"
    hi = "inf" if high is None else f"{high:g}"
    return f"{left}{lo}, {hi}{right}" + (f" {unit}" if unit else "")


def _quoted(choices: Sequence[str]) -> str:
    return ", ".join(f'"{c}"' for c in choices)


@dataclass(frozen=True)
class _Table:
    """One table of the file with typed, range-checked getters that name the dotted key."""

    data: Mapping[str, Any]
    name: str
    source: str

    def dotted(self, key: str) -> str:
        return f"{self.name}.{key}" if self.name else key

    def fail(self, key: str | None, message: str) -> NoReturn:
        raise ScenarioError(self.source, message, key)

    def has(self, key: str) -> bool:
        return key in self.data

    def check_keys(self) -> None:
        allowed = KEYS[self.name]
        for key, value in self.data.items():
            if key in allowed or (not self.name and key in TABLES):
                continue
            if not self.name and isinstance(value, Mapping):
                self.fail(
                    f"[{key}]",
                    f"unknown table [{key}]; allowed tables: "
                    + ", ".join(f"[{t}]" for t in TABLES)
                    + "; allowed top-level keys: "
                    + ", ".join(KEYS[""]),
                )
            where = f"in [{self.name}]" if self.name else "at the top level"
            self.fail(
                self.dotted(str(key)),
                f"unknown key {self.dotted(str(key))}; allowed keys {where}: " + ", ".join(allowed),
            )

    def number(
        self,
        key: str,
        unit: str,
        *,
        low: float | None = None,
        high: float | None = None,
        low_open: bool = False,
        high_open: bool = False,
    ) -> float | None:
        """The number at ``key`` (int or float, finite, within the bounds), or None."""
        if key not in self.data:
            return None
        return self._number(self.data[key], self.dotted(key), unit, low, high, low_open, high_open)

    def _number(
        self,
        value: object,
        label: str,
        unit: str,
        low: float | None,
        high: float | None,
        low_open: bool,
        high_open: bool,
    ) -> float:
        allowed = "a number in " + _interval(low, high, low_open, high_open, unit)
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(label, f"{label} must be {allowed}, got {_found(value)}")
        try:
            number = float(value)
        except OverflowError:
            self.fail(label, f"{label} must be {allowed}, got {_found(value)}")
        if not math.isfinite(number):
            self.fail(label, f"{label} must be {allowed}, got {_found(value)}")
        too_low = low is not None and (number <= low if low_open else number < low)
        too_high = high is not None and (number >= high if high_open else number > high)
        if too_low or too_high:
            self.fail(label, f"{label} must be {allowed}, got {_found(value)}")
        if unit in _MILLI_UNITS:
            # A value inside an open bound in mm can fall onto it in metres (5e-324 mm is 0 m).
            si = _milli(number)
            if (low is not None and low_open and si <= _milli(low)) or (
                high is not None and high_open and si >= _milli(high)
            ):
                self.fail(
                    label,
                    f"{label} must be {allowed}, got {_found(value)}, which is {si:g} in SI units",
                )
        return number

    def integer(self, key: str, *, low: int, high: int) -> int | None:
        """The integer at ``key`` within [low, high], or None."""
        if key not in self.data:
            return None
        value, label = self.data[key], self.dotted(key)
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            self.fail(label, f"{label} must be an integer in [{low}, {high}], got {_found(value)}")
        return value

    def vector(
        self,
        key: str,
        unit: str,
        *,
        low: float | None = None,
        high: float | None = None,
        low_open: bool = False,
        high_open: bool = False,
        parts: tuple[str, str, str] = ("x", "y", "z"),
    ) -> tuple[float, float, float] | None:
        """The array of three numbers at ``key`` (each within the bounds), or None."""
        if key not in self.data:
            return None
        value, label = self.data[key], self.dotted(key)
        if not isinstance(value, list | tuple) or len(value) != 3:
            each = _interval(low, high, low_open, high_open, unit)
            self.fail(
                label,
                f"{label} must be an array of 3 numbers [{', '.join(parts)}], each in {each}, "
                f"got {_found(value)}",
            )
        a, b, c = (
            self._number(v, f"{label}[{i}] ({parts[i]})", unit, low, high, low_open, high_open)
            for i, v in enumerate(value)
        )
        return (a, b, c)

    def choice(self, key: str, choices: Sequence[str]) -> str | None:
        """The string at ``key``, one of ``choices``, or None."""
        if key not in self.data:
            return None
        value, label = self.data[key], self.dotted(key)
        if not isinstance(value, str) or value not in choices:
            self.fail(label, f"{label} must be one of {_quoted(choices)}, got {_found(value)}")
        return value

    def text(self, key: str) -> str | None:
        """The string at ``key`` (at most 200 characters), or None."""
        if key not in self.data:
            return None
        value, label = self.data[key], self.dotted(key)
        if not isinstance(value, str) or len(value) > 200:
            self.fail(
                label, f"{label} must be a string of at most 200 characters, got {_found(value)}"
            )
        return value

    def flag(self, key: str) -> bool | None:
        """The boolean at ``key``, or None."""
        if key not in self.data:
            return None
        value, label = self.data[key], self.dotted(key)
        if not isinstance(value, bool):
            self.fail(label, f"{label} must be true or false, got {_found(value)}")
        return value

    def only_with(self, keys: Sequence[str], selector: str, wanted: str, actual: str) -> None:
        """Reject any of ``keys`` present while ``selector`` is not ``wanted``."""
        if actual == wanted:
            return
        for key in keys:
            if key in self.data:
                label, chosen = self.dotted(key), self.dotted(selector)
                default = "" if selector in self.data else " (the default)"
                self.fail(
                    label,
                    f'{label} applies only with {chosen} = "{wanted}", but {chosen} is '
                    f'"{actual}"{default}; remove {label} or set {chosen} = "{wanted}"',
                )


@contextmanager
def _building(source: str, table: str) -> Iterator[None]:
    """Re-raise a dataclass's InvalidInput as a ScenarioError naming the table."""
    try:
        yield
    except ScenarioError:
        raise
    except InvalidInput as exc:
        label = f"[{table}]" if table else "scenario"
        raise ScenarioError(source, f"{label} {exc}", label) from exc


_MILLI_UNITS = frozenset({"mm", "mm/s", "ms"})
"""Units the scenario converts to SI by × 10⁻³ (:func:`_milli`)."""


def _milli(value: float) -> float:
    """``value`` × 10⁻³ (mm -> m, ms -> s, mm/s -> m/s), rounded once from the decimal the
    file wrote: 0.12 mm is exactly the float 0.12e-3, not 0.12 / 1000."""
    return float(Decimal(repr(value)).scaleb(-3))


def _si(value: float | None) -> float | None:
    """mm -> m (ms -> s, mm/s -> m/s), None kept."""
    return None if value is None else _milli(value)


def _si3(value: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
    """Three mm -> m, None kept."""
    return None if value is None else (_milli(value[0]), _milli(value[1]), _milli(value[2]))


def _given(**values: Any) -> dict[str, Any]:
    """The keyword arguments whose value was given (not None), for dataclasses.replace."""
    return {name: value for name, value in values.items() if value is not None}


# --------------------------------------------------------------------------- the parser


class _Parser:
    """Reads one scenario mapping table by table (docs/scenarios.md)."""

    def __init__(self, data: Mapping[str, Any], source: str) -> None:
        self.source = source
        self.top = _Table(data, "", source)
        self.top.check_keys()
        self.tables: dict[str, _Table] = {}
        for name in TABLES:
            if name not in data:
                continue
            value = data[name]
            if not isinstance(value, Mapping):
                self.top.fail(name, f"{name} must be a table [{name}], got {_found(value)}")
            table = _Table(value, name, source)
            table.check_keys()
            self.tables[name] = table

    def table(self, name: str) -> _Table:
        return self.tables.get(name, _Table(MappingProxyType({}), name, self.source))

    def scenario(self) -> Scenario:
        top = self.top
        name = top.text("name") or ""
        description = top.text("description") or ""
        duration = top.number("duration_s", "s", low=0.0, high=600.0, low_open=True)
        pipeline = top.choice("pipeline", ("full", "ground_truth"))
        poses = top.integer("calibration_poses", low=6, high=100)
        scalp_points = top.integer("scalp_points", low=0, high=500)
        default = ExperimentConfig()
        duration_s = default.duration_s if duration is None else duration
        start = self.start()
        changes = _given(
            twin=self.twin(),
            target=self.target(),
            controller=self.controller(),
            duration_s=duration,
            pipeline=pipeline,
            calibration_poses=poses,
            scalp_points=scalp_points,
        )
        stage = self.stage(duration_s)
        with _building(self.source, ""):
            config = replace(default, start=start, stage=stage, **changes)
        return Scenario(name=name, description=description, config=config)

    # ------------------------------------------------------------------ the twin

    def twin(self) -> TwinParams:
        base = _DEFAULT_TWIN
        seed = self.top.integer("seed", low=0, high=MAX_SEED)
        scene = replace(base.scene, head=self.head(), physics=self.scalp())
        with _building(self.source, ""):
            return replace(
                base,
                scene=scene,
                polaris=self.tracker(),
                ur=self.robot(self.ft()),
                **_given(seed=seed, start_tool_pose=self.home()),
            )

    def head(self) -> HeadParams:
        t = self.table("head")
        head = _DEFAULT_TWIN.scene.head
        semi = t.vector("semi_axes_mm", "mm", low=40.0, high=150.0, parts=("a", "b", "c"))
        c_mm = head.geometry.semi_axes[2] * PER_SI if semi is None else semi[2]
        raise_mm = t.number(
            "centre_raise_mm", "mm", low=-c_mm, high=c_mm, low_open=True, high_open=True
        )
        elevation = t.number(
            "forehead_elevation_deg", "deg", low=0.0, high=90.0, low_open=True, high_open=True
        )
        centre = t.vector("centre_mm", "mm", low=-1500.0, high=1500.0)
        yaw = t.number("yaw_deg", "deg", low=-180.0, high=180.0)
        pitch = t.number("pitch_deg", "deg", low=-90.0, high=90.0)
        roll = t.number("roll_deg", "deg", low=-90.0, high=90.0)
        geometry = replace(
            head.geometry,
            **_given(
                semi_axes=_si3(semi),
                centre_raise=_si(raise_mm),
                forehead_elevation=None if elevation is None else math.radians(elevation),
            ),
        )
        rotvec = None
        if yaw is not None or pitch is not None or roll is not None:
            rotvec = head_rotvec(DEFAULT_YAW_DEG if yaw is None else yaw, pitch or 0.0, roll or 0.0)
        with _building(self.source, "head"):
            return replace(
                head,
                geometry=geometry,
                **_given(centre_base=_si3(centre), rotvec_base=rotvec),
            )

    def scalp(self) -> PhysicsParams:
        t = self.table("scalp")
        physics = _DEFAULT_TWIN.scene.physics
        timeconst = t.number("timeconst_s", "s", low=_TIMECONST_MIN_S, high=1.0)
        dampratio = t.number("dampratio", "", low=0.0, high=10.0, low_open=True)
        friction = t.number("friction", "", low=0.01, high=2.0)
        solref = physics.contact_solref
        if timeconst is not None or dampratio is not None:
            solref = (
                solref[0] if timeconst is None else timeconst,
                solref[1] if dampratio is None else dampratio,
            )
        sliding = physics.friction if friction is None else (friction, *physics.friction[1:])
        with _building(self.source, "scalp"):
            return replace(physics, contact_solref=solref, friction=sliding)

    def tracker(self) -> PolarisParams:
        t = self.table("tracker")
        polaris = _DEFAULT_TWIN.polaris
        position = t.number("position_rms_mm", "mm", low=0.0, high=5.0)
        rotation = t.number("rotation_rms_deg", "deg", low=0.0, high=5.0)
        depth = t.number("depth_factor", "", low=0.0, high=10.0, low_open=True)
        latency = t.number("latency_ms", "ms", low=0.0, high=200.0)
        jitter = t.number("latency_jitter_ms", "ms", low=0.0, high=50.0)
        fle = t.number("stylus_fle_mm", "mm", low=0.0, high=20.0)
        tool_changes = _given(
            position_rms_m=_si(position),
            rotation_rms_rad=None if rotation is None else math.radians(rotation),
            depth_factor=depth,
        )
        with _building(self.source, "tracker"):
            tools = tuple(replace(spec, **tool_changes) for spec in polaris.tools)
            return replace(
                polaris,
                tools=tools,
                **_given(
                    latency_s=_si(latency),
                    latency_jitter_s=_si(jitter),
                    fle_rms_m=_si(fle),
                ),
            )

    def ft(self) -> URControllerParams:
        t = self.table("ft")
        ur = _DEFAULT_TWIN.ur
        changes = _given(
            noise_force_n=t.number("noise_force_n", "N", low=0.0, high=10.0),
            noise_torque_nm=t.number("noise_torque_nm", "N·m", low=0.0, high=1.0),
            bias_force_n=t.number("bias_force_n", "N", low=0.0, high=20.0),
            bias_torque_nm=t.number("bias_torque_nm", "N·m", low=0.0, high=2.0),
            drift_force_n_per_s=t.number("drift_force_n_per_s", "N/s", low=0.0, high=1.0),
            drift_torque_nm_per_s=t.number("drift_torque_nm_per_s", "N·m/s", low=0.0, high=0.1),
            payload_mass_error_kg=t.number("payload_mass_error_kg", "kg", low=-1.0, high=1.0),
        )
        with _building(self.source, "ft"):
            return replace(ur, ft=replace(ur.ft, **changes))

    def robot(self, ur: URControllerParams) -> URControllerParams:
        latency = self.table("robot").integer("command_latency_periods", low=0, high=1)
        return ur if latency is None else replace(ur, command_latency_periods=latency)

    # ------------------------------------------------------------------ target and start

    def target(self) -> TargetSpec:
        t = self.table("target")
        kind = t.choice("kind", ("ten_twenty", "beam_f3", "manual")) or TargetSpec().kind
        t.only_with(("name",), "kind", "ten_twenty", kind)
        t.only_with(("tape_mm",), "kind", "beam_f3", kind)
        t.only_with(("point_mm",), "kind", "manual", kind)
        names = (*TEN_TWENTY_NAMES, *ALIASES)
        name = t.choice("name", names)
        tape = self._tape(t)
        point = t.vector("point_mm", "mm", low=-300.0, high=300.0)
        if kind == "manual" and point is None:
            t.fail(
                "target.point_mm",
                'target.point_mm is required with target.kind = "manual": an array of 3 '
                "numbers [x, y, z] in mm, head (ear-line) frame, each in [-300, 300] mm",
            )
        with _building(self.source, "target"):
            return TargetSpec(
                kind=cast(TargetKind, kind),
                **_given(name=name, tape_m=_si3(tape), point_head_m=_si3(point)),
            )

    def _tape(self, t: _Table) -> tuple[float, float, float] | None:
        if not t.has("tape_mm"):
            return None
        parts = ("TT", "NI", "HC")
        value = t.data["tape_mm"]
        if not isinstance(value, list | tuple) or len(value) != 3:
            t.fail(
                "target.tape_mm",
                "target.tape_mm must be an array of 3 tape measures [TT, NI, HC] in mm, TT and "
                f"NI in [150, 600] mm, HC in [300, 800] mm, got {_found(value)}",
            )
        measures = []
        for i, (part, item) in enumerate(zip(parts, value, strict=True)):
            low, high = TAPE_BOUNDS[part.lower()]
            label = f"target.tape_mm[{i}] ({part})"
            measures.append(t._number(item, label, "mm", low * PER_SI, high * PER_SI, False, False))
        tt, ni, hc = measures
        try:
            beam_f3_distances(_milli(tt), _milli(ni), _milli(hc))
        except InvalidInput as exc:
            t.fail("target.tape_mm", f"target.tape_mm gives no Beam F3: {exc}")
        return (tt, ni, hc)

    def start(self) -> InContactStart | None:
        t = self.table("start")
        mode = t.choice("mode", ("approach", "in_contact")) or "approach"
        in_contact = ("offset_mm", "direction_deg", "clearance_mm")
        if mode == "approach":
            t.only_with(in_contact, "mode", "in_contact", mode)
            return None
        t.only_with(("home_mm",), "mode", "approach", mode)
        offset = t.number("offset_mm", "mm", low=0.0, high=40.0)
        direction = t.number("direction_deg", "deg", low=-360.0, high=360.0)
        clearance = t.number("clearance_mm", "mm", low=0.0, high=5.0)
        with _building(self.source, "start"):
            return InContactStart(
                **_given(
                    offset_m=_si(offset),
                    direction_rad=None if direction is None else math.radians(direction),
                    clearance_m=_si(clearance),
                )
            )

    def home(self) -> Transform | None:
        """The approach's start TCP pose from ``start.home_mm`` (coil axis kept), or None."""
        home = self.table("start").vector("home_mm", "mm", low=-1000.0, high=1000.0)
        default = _DEFAULT_TWIN.start_tool_pose
        if home is None or default is None:
            return None
        return frames.make_transform(default[:3, :3], np.array(_si3(home)))

    # ------------------------------------------------------------------ controller

    def controller(self) -> ctl.ControllerParams:
        c = self.table("control")
        law = c.choice("law", tuple(law.value for law in ForceLaw))
        k_p = c.number("k_p", "", low=0.0, high=20.0)
        base = ctl.ControllerParams()
        profile = self.profile()
        with _building(self.source, "control"):
            torque = replace(base.force.torque, **_given(k_p=k_p))
            force = replace(
                base.force,
                profile=profile,
                torque=torque,
                **_given(law=None if law is None else ForceLaw(law)),
            )
            return replace(base, force=force)

    def profile(self) -> ForceProfile:
        t = self.table("force")
        mode = t.choice("mode", ("schedule", "fixed")) or "schedule"
        schedule_keys = (
            "f_high_n",
            "f_low_n",
            "upper_joint",
            "lower_joint",
            "e0_floor_mm",
            "rearm_mm",
        )
        low_n, high_n = _FORCE_RANGE_N
        if mode == "fixed":
            t.only_with(schedule_keys, "mode", "schedule", mode)
            newtons = t.number("newtons", "N", low=low_n, high=high_n)
            if newtons is None:
                t.fail(
                    "force.newtons",
                    f'force.newtons is required with force.mode = "fixed": a number in '
                    f"[{low_n:g}, {high_n:g}] N",
                )
            with _building(self.source, "force"):
                return FixedForce(newtons)
        t.only_with(("newtons",), "mode", "fixed", mode)
        default = ForceSchedule()
        f_high = t.number("f_high_n", "N", low=low_n, high=high_n)
        f_low = t.number("f_low_n", "N", low=low_n, high=high_n)
        upper = t.number("upper_joint", "", low=0.0, high=1.0, low_open=True)
        lower = t.number("lower_joint", "", low=0.0, high=1.0, low_open=True, high_open=True)
        floor = t.number("e0_floor_mm", "mm", low=0.0, high=100.0, low_open=True)
        rearm = self._rearm(t)
        self._ordered(
            t,
            ("f_low_n", f_low, default.f_low),
            ("f_high_n", f_high, default.f_high),
            strict=False,
            unit=" N",
        )
        self._ordered(
            t,
            ("lower_joint", lower, default.lower_joint),
            ("upper_joint", upper, default.upper_joint),
            strict=True,
            unit="",
        )
        with _building(self.source, "force"):
            schedule = replace(
                default,
                **_given(
                    f_high=f_high,
                    f_low=f_low,
                    upper_joint=upper,
                    lower_joint=lower,
                    e0_floor=_si(floor),
                ),
            )
            if rearm is not None:
                schedule = replace(schedule, rearm_distance=None if rearm is False else rearm)
            return schedule

    @staticmethod
    def _rearm(t: _Table) -> float | bool | None:
        """``force.rearm_mm``: a distance [m] after conversion, False (never), or None."""
        if not t.has("rearm_mm"):
            return None
        value = t.data["rearm_mm"]
        if value is False:
            return False
        allowed = "a number in (0, 100] mm, or false (never re-arm)"
        if isinstance(value, bool) or not isinstance(value, int | float):
            t.fail("force.rearm_mm", f"force.rearm_mm must be {allowed}, got {_found(value)}")
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not (math.isfinite(number) and 0.0 < number <= 100.0):
            t.fail("force.rearm_mm", f"force.rearm_mm must be {allowed}, got {_found(value)}")
        return _milli(number)

    @staticmethod
    def _ordered(
        t: _Table,
        small: tuple[str, float | None, float],
        large: tuple[str, float | None, float],
        *,
        strict: bool,
        unit: str,
    ) -> None:
        """Fail unless small ≤ large (< when ``strict``), defaults standing in for absences."""
        (s_key, s_value, s_default), (l_key, l_value, l_default) = small, large
        s = s_default if s_value is None else s_value
        large_value = l_default if l_value is None else l_value
        if (s < large_value) if strict else (s <= large_value):
            return
        relation = "<" if strict else "≤"
        s_note = ", the default" if s_value is None else ""
        l_note = ", the default" if l_value is None else ""
        key = t.dotted(l_key if s_value is None else s_key)
        t.fail(
            key,
            f"force.{s_key} ({s:g}{unit}{s_note}) must be {relation} force.{l_key} "
            f"({large_value:g}{unit}{l_note})",
        )

    # ------------------------------------------------------------------ stage

    def stage(self, duration_s: float) -> StageMove | None:
        if "stage" not in self.tables:
            return None
        t = self.tables["stage"]
        start = t.number("start_s", "s", low=0.0, high=600.0)
        begins = StageMove().start_s if start is None else start
        if begins >= duration_s:
            note = ", the default" if start is None else ""
            t.fail(
                "stage.start_s",
                f"stage.start_s ({begins:g} s{note}) must be < duration_s ({duration_s:g} s): "
                "the move would begin after the run ends",
            )
        travel = _STAGE_TRAVEL_MM
        displacement = t.vector("displacement_mm", "mm", low=-travel, high=travel)
        speed = t.number("speed_mm_s", "mm/s", low=0.0, high=50.0, low_open=True)
        retarget = t.flag("retarget")
        with _building(self.source, "stage"):
            return StageMove(
                **_given(
                    start_s=start,
                    displacement_m=_si3(displacement),
                    speed_mps=_si(speed),
                    retarget=retarget,
                )
            )


# --------------------------------------------------------------------------- helpers


def head_rotvec(yaw_deg: float, pitch_deg: float, roll_deg: float) -> tuple[float, float, float]:
    """The head's ``rotvec_base`` [rad] for R = Rz(yaw)·Ry(pitch)·Rx(roll) [deg].

    Yaw turns the head about base z (0: facing base +x, away from the robot; +90: the
    subject's left side toward the robot); pitch then tips it about its own left (+y) axis
    (positive: nose down), roll about its own anterior (+x) axis (positive: left ear up).
    With pitch and roll zero the result is exactly ``(0, 0, radians(yaw))``.
    """
    yaw, pitch, roll = (math.radians(v) for v in (yaw_deg, pitch_deg, roll_deg))
    if pitch == 0.0 and roll == 0.0:
        return (0.0, 0.0, yaw)
    z, y, x = np.eye(3)[2], np.eye(3)[1], np.eye(3)[0]
    R = (
        frames.axis_angle_to_matrix(z, yaw)
        @ frames.axis_angle_to_matrix(y, pitch)
        @ frames.axis_angle_to_matrix(x, roll)
    )
    r = frames.matrix_to_rotvec(R)
    return (float(r[0]), float(r[1]), float(r[2]))


def dotted_keys() -> tuple[str, ...]:
    """Every key a scenario accepts, dotted (``seed``, ``force.newtons``), in file order."""
    return tuple(f"{table}.{key}" if table else key for table, keys in KEYS.items() for key in keys)
