"""Scenario files (sim/scenario.py, docs/scenarios.md): parsing only, no run.

Each malformed file must give one ScenarioError naming the dotted key and what is allowed;
the SI values the dataclasses receive are checked against hand conversions (mm -> m,
deg -> rad, ms -> s) and, for the head orientation, against scipy's Euler angles.
"""

from __future__ import annotations

import datetime
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from control import controller as ctl
from control import frames
from control.errors import InvalidInput
from control.force import FixedForce, ForceLaw, ForceSchedule
from sim import scenario
from sim.experiments import ExperimentConfig, InContactStart, StageMove, TargetSpec
from sim.scenario import ScenarioError, load_scenario, parse_scenario, scenario_from_toml
from sim.twin import TwinParams

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "docs" / "scenarios").glob("*.toml"))
DOC = ROOT / "docs" / "scenarios.md"


def parse(text: str) -> ExperimentConfig:
    return scenario_from_toml(text, "test.toml").config


def assert_default_twin(twin: TwinParams) -> None:
    default = TwinParams()
    assert twin.scene == default.scene
    assert twin.polaris == default.polaris
    assert twin.ur == default.ur
    assert twin.seed == default.seed
    assert twin.start_tool_pose is not None and default.start_tool_pose is not None
    np.testing.assert_array_equal(twin.start_tool_pose, default.start_tool_pose)


def assert_default(config: ExperimentConfig) -> None:
    default = ExperimentConfig()
    assert_default_twin(config.twin)
    assert config.target == default.target
    assert config.start is None
    assert config.stage is None
    assert config.controller == default.controller
    assert config.duration_s == default.duration_s
    assert config.pipeline == default.pipeline
    assert config.calibration_poses == default.calibration_poses
    assert config.scalp_points == default.scalp_points


# --------------------------------------------------------------------------- examples and docs


def test_there_are_example_files() -> None:
    assert len(EXAMPLES) >= 2


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_every_example_parses(path: Path) -> None:
    read = scenario.read_scenario(path)
    assert isinstance(read.config, ExperimentConfig)
    assert read.name  # every example has a label


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_every_example_is_shown_verbatim_in_the_docs(path: Path) -> None:
    doc = DOC.read_text(encoding="utf-8")
    assert f"`docs/scenarios/{path.name}`" in doc
    assert f"```toml\n{path.read_text(encoding='utf-8')}```" in doc


def test_every_key_is_documented_in_its_table_section() -> None:
    doc = DOC.read_text(encoding="utf-8")
    sections = {
        match.group(1): match.group(2)
        for match in re.finditer(r"^## (.+?)\n(.*?)(?=^## |\Z)", doc, re.M | re.S)
    }
    for table, keys in scenario.KEYS.items():
        heading = "Top-level keys" if not table else f"`[{table}]`"
        assert heading in sections, heading
        for key in keys:
            assert f"| `{key}` |" in sections[heading], f"{table}.{key}"


def test_the_e3_example_is_the_schedule_without_torque_control() -> None:
    config = load_scenario(ROOT / "docs" / "scenarios" / "e3-schedule.toml")
    assert config.controller.force.profile == ForceSchedule()
    assert config.controller.force.torque.k_p == 0.0
    assert config.controller.force.law is ForceLaw.HYBRID
    assert config.start is None and config.stage is None
    assert config.pipeline == "full"


def test_the_e5_example_moves_the_head_7_mm_with_retargeting() -> None:
    config = load_scenario(ROOT / "docs" / "scenarios" / "e5-head-move.toml")
    assert config.stage == StageMove(10.0, (0.007, 0.007, 0.0), 0.001, True)
    assert config.duration_s == 40.0
    assert config.controller.force.torque.k_p == 4.0


def test_the_in_contact_example() -> None:
    config = load_scenario(ROOT / "docs" / "scenarios" / "in-contact-soft-scalp.toml")
    assert config.start == InContactStart(0.01, math.radians(45.0), 0.001)
    assert config.controller.force.profile == FixedForce(20.0)
    assert config.target == TargetSpec("beam_f3", tape_m=(0.35, 0.36, 0.56))
    assert config.twin.scene.physics.contact_solref == (0.03, 1.0)
    assert config.twin.scene.physics.friction[0] == 0.8
    assert config.pipeline == "ground_truth"


# --------------------------------------------------------------------------- defaults


def test_an_empty_mapping_gives_the_default_config() -> None:
    assert_default(parse_scenario({}))


def test_an_empty_file_gives_the_default_config(tmp_path: Path) -> None:
    path = tmp_path / "empty.toml"
    path.write_text("# nothing\n", encoding="utf-8")
    assert_default(load_scenario(path))
    assert scenario.read_scenario(path).name == "empty"


def test_empty_tables_keep_the_defaults_except_the_stage() -> None:
    text = "\n".join(f"[{t}]" for t in scenario.TABLES if t != "stage")
    assert_default(parse(text))
    assert parse("[stage]").stage == StageMove()


DOCUMENTED_DEFAULTS = """
seed = 0
duration_s = 30
pipeline = "full"
calibration_poses = 15
scalp_points = 20
[head]
semi_axes_mm = [95, 75, 85]
centre_raise_mm = 30
forehead_elevation_deg = 40
centre_mm = [500, 0, 300]
yaw_deg = 90
pitch_deg = 0
roll_deg = 0
[target]
kind = "ten_twenty"
name = "F3"
[start]
mode = "approach"
home_mm = [400, 50, 600]
[control]
law = "hybrid"
k_p = 4.0
[force]
mode = "schedule"
f_high_n = 40
f_low_n = 5
upper_joint = 0.2
lower_joint = 0.1
e0_floor_mm = 10
rearm_mm = 2
[tracker]
position_rms_mm = 0.12
rotation_rms_deg = 0.1
depth_factor = 3
latency_ms = 14.2
latency_jitter_ms = 1.8
stylus_fle_mm = 1.0
[ft]
noise_force_n = 0.5
noise_torque_nm = 0.02
bias_force_n = 1.3
bias_torque_nm = 0.1
drift_force_n_per_s = 0.01
drift_torque_nm_per_s = 0.0005
payload_mass_error_kg = 0
[scalp]
timeconst_s = 0.02
dampratio = 1.0
friction = 0.5
"""


def test_the_documented_defaults_are_the_dataclass_defaults() -> None:
    config = parse(DOCUMENTED_DEFAULTS)
    assert_default(config)


def test_the_documented_in_contact_defaults_are_in_contact_starts_defaults() -> None:
    explicit = parse(
        '[start]\nmode = "in_contact"\noffset_mm = 10\ndirection_deg = 0\nclearance_mm = 1'
    )
    assert explicit.start == parse('[start]\nmode = "in_contact"').start == InContactStart()


# --------------------------------------------------------------------------- mapping and units


FULL = """
name = "every key"
description = "all of them"
seed = 7
duration_s = 45.5
pipeline = "ground_truth"
calibration_poses = 9
scalp_points = 12
[head]
semi_axes_mm = [100, 80, 90]
centre_raise_mm = 25
forehead_elevation_deg = 35
centre_mm = [520, -10, 310]
yaw_deg = 60
[target]
kind = "manual"
point_mm = [40, 50, 70]
[start]
mode = "in_contact"
offset_mm = 12.5
direction_deg = 30
clearance_mm = 2
[control]
law = "force_only"
k_p = 2.5
[force]
mode = "fixed"
newtons = 15
[tracker]
position_rms_mm = 0.3
rotation_rms_deg = 0.25
depth_factor = 2
latency_ms = 20
latency_jitter_ms = 3
stylus_fle_mm = 1.5
[ft]
noise_force_n = 0.7
noise_torque_nm = 0.03
bias_force_n = 2
bias_torque_nm = 0.2
drift_force_n_per_s = 0.02
drift_torque_nm_per_s = 0.001
payload_mass_error_kg = 0.1
[robot]
command_latency_periods = 1
[scalp]
timeconst_s = 0.05
dampratio = 0.8
friction = 0.9
[stage]
start_s = 5
displacement_mm = [-3, 4, 1]
speed_mm_s = 2
retarget = false
"""


def test_every_key_reaches_its_field_in_si_units() -> None:
    read = scenario_from_toml(FULL)
    config = read.config
    assert (read.name, read.description) == ("every key", "all of them")
    assert config.duration_s == 45.5
    assert config.pipeline == "ground_truth"
    assert (config.calibration_poses, config.scalp_points) == (9, 12)
    twin = config.twin
    assert twin.seed == 7
    head = twin.scene.head
    assert head.geometry.semi_axes == pytest.approx((0.100, 0.080, 0.090))
    assert head.geometry.centre_raise == pytest.approx(0.025)
    assert head.geometry.forehead_elevation == pytest.approx(math.radians(35.0))
    assert head.centre_base == pytest.approx((0.520, -0.010, 0.310))
    assert head.rotvec_base == pytest.approx((0.0, 0.0, math.pi / 3))
    assert config.target == TargetSpec("manual", point_head_m=(0.04, 0.05, 0.07))
    assert config.start is not None
    assert config.start.offset_m == pytest.approx(0.0125)
    assert config.start.direction_rad == pytest.approx(math.pi / 6)
    assert config.start.clearance_m == pytest.approx(0.002)
    force = config.controller.force
    assert force.law is ForceLaw.FORCE_ONLY
    assert force.torque.k_p == 2.5
    assert force.profile == FixedForce(15.0)
    for tool in twin.polaris.tools:
        assert tool.position_rms_m == pytest.approx(0.3e-3)
        assert tool.rotation_rms_rad == pytest.approx(math.radians(0.25))
        assert tool.depth_factor == 2.0
    assert twin.polaris.latency_s == pytest.approx(0.020)
    assert twin.polaris.latency_jitter_s == pytest.approx(0.003)
    assert twin.polaris.fle_rms_m == pytest.approx(1.5e-3)
    ft = twin.ur.ft
    assert (ft.noise_force_n, ft.noise_torque_nm) == (0.7, 0.03)
    assert (ft.bias_force_n, ft.bias_torque_nm) == (2.0, 0.2)
    assert (ft.drift_force_n_per_s, ft.drift_torque_nm_per_s) == (0.02, 0.001)
    assert ft.payload_mass_error_kg == 0.1
    assert twin.ur.command_latency_periods == 1
    physics = twin.scene.physics
    assert physics.contact_solref == (0.05, 0.8)
    assert physics.friction == (0.9, *TwinParams().scene.physics.friction[1:])
    assert config.stage == StageMove(5.0, (-0.003, 0.004, 0.001), 0.002, False)
    # What is not in the file keeps its default.
    assert twin.scene.ur5e == TwinParams().scene.ur5e
    assert config.controller.force.limits == ctl.ControllerParams().force.limits


def test_the_schedule_keys_reach_the_force_schedule() -> None:
    profile = parse(
        "[force]\nf_high_n = 30\nf_low_n = 4\nupper_joint = 0.5\nlower_joint = 0.25\n"
        "e0_floor_mm = 8\nrearm_mm = 3"
    ).controller.force.profile
    assert profile == ForceSchedule(30.0, 4.0, 0.5, 0.25, 0.008, 0.003)


def test_rearm_false_never_re_arms() -> None:
    profile = parse("[force]\nrearm_mm = false").controller.force.profile
    assert isinstance(profile, ForceSchedule)
    assert profile.rearm_distance is None


def test_beam_f3_tape_and_the_home_pose_are_converted() -> None:
    config = parse(
        '[target]\nkind = "beam_f3"\ntape_mm = [350, 360, 560]\n[start]\nhome_mm = [420, 0, 580]'
    )
    assert config.target.tape_m == pytest.approx((0.35, 0.36, 0.56))
    default = TwinParams().start_tool_pose
    assert config.twin.start_tool_pose is not None and default is not None
    np.testing.assert_allclose(config.twin.start_tool_pose[:3, 3], (0.42, 0.0, 0.58))
    np.testing.assert_array_equal(config.twin.start_tool_pose[:3, :3], default[:3, :3])


def test_a_head_table_without_orientation_keeps_the_default_yaw() -> None:
    config = parse("[head]\nsemi_axes_mm = [90, 70, 80]")
    assert config.twin.scene.head.rotvec_base == TwinParams().scene.head.rotvec_base
    assert config.twin.scene.head.rotvec_base == pytest.approx((0.0, 0.0, math.pi / 2))


@pytest.mark.parametrize(
    ("keys", "yaw", "pitch", "roll"),
    [
        ("pitch_deg = 10", 90.0, 10.0, 0.0),
        ("yaw_deg = -30\nroll_deg = 15", -30.0, 0.0, 15.0),
        ("yaw_deg = 120\npitch_deg = -20\nroll_deg = 5", 120.0, -20.0, 5.0),
    ],
)
def test_head_orientation_is_yaw_then_pitch_then_roll(
    keys: str, yaw: float, pitch: float, roll: float
) -> None:
    rotvec = parse(f"[head]\n{keys}").twin.scene.head.rotvec_base
    expected = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
    np.testing.assert_allclose(frames.rotvec_to_matrix(np.array(rotvec)), expected, atol=1e-12)


def test_positive_pitch_tips_the_nose_down() -> None:
    rotvec = parse("[head]\nyaw_deg = 0\npitch_deg = 20").twin.scene.head.rotvec_base
    anterior = frames.rotvec_to_matrix(np.array(rotvec))[:, 0]
    assert anterior[2] < -0.3


# --------------------------------------------------------------------------- malformed files


MALFORMED = [
    # (id, TOML text, dotted key, fragments the message must contain)
    ("unknown key", "[head]\nradius_mm = 90", "head.radius_mm", ["semi_axes_mm", "yaw_deg"]),
    ("unknown top key", "speed = 3", "speed", ["duration_s", "seed"]),
    ("unknown table", "[camera]\ndistance_m = 2", "[camera]", ["[stage]", "[force]"]),
    ("unknown nested table", "[force.extra]\na = 1", "force.extra", ["newtons"]),
    ("table as a value", "head = 3", "head", ["table", "3 (an integer)"]),
    ("array of tables", "[[stage]]\nstart_s = 1", "stage", ["table"]),
    ("wrong type", 'duration_s = "30"', "duration_s", ["(0, 600] s", "'30' (a string)"]),
    ("date", "duration_s = 1979-05-27", "duration_s", ["(0, 600] s", "date/time"]),
    ("table for a number", "[control]\nk_p = {a = 1}", "control.k_p", ["[0, 20]", "table"]),
    (
        "bool for a number",
        '[force]\nmode = "fixed"\nnewtons = true',
        "force.newtons",
        ["[2, 40] N", "true (a boolean)"],
    ),
    (
        "bool in a vector",
        "[head]\ncentre_mm = [500, false, 300]",
        "head.centre_mm[1] (y)",
        ["[-1500, 1500] mm", "boolean"],
    ),
    ("nan", "duration_s = nan", "duration_s", ["(0, 600] s", "NaN"]),
    ("inf", "[control]\nk_p = inf", "control.k_p", ["[0, 20]", "inf"]),
    (
        "-inf in a vector",
        "[head]\ncentre_mm = [500, -inf, 300]",
        "head.centre_mm[1] (y)",
        ["[-1500, 1500] mm", "-inf"],
    ),
    ("nan in the schedule", "[force]\nf_low_n = nan", "force.f_low_n", ["[2, 40] N", "NaN"]),
    (
        "out of range",
        '[start]\nmode = "in_contact"\noffset_mm = 50',
        "start.offset_mm",
        ["[0, 40] mm", "50"],
    ),
    ("duration zero", "duration_s = 0", "duration_s", ["(0, 600] s"]),
    ("force above the cap", "[force]\nf_high_n = 45", "force.f_high_n", ["[2, 40] N", "45"]),
    ("tracker negative", "[tracker]\nlatency_ms = -1", "tracker.latency_ms", ["[0, 200] ms"]),
    ("ft too noisy", "[ft]\nnoise_force_n = 11", "ft.noise_force_n", ["[0, 10] N"]),
    (
        "latency not whole",
        "[robot]\ncommand_latency_periods = 1.5",
        "robot.command_latency_periods",
        ["integer in [0, 1]", "1.5"],
    ),
    ("soft beyond MuJoCo", "[scalp]\ntimeconst_s = 0.001", "scalp.timeconst_s", ["[0.002, 1] s"]),
    ("friction zero", "[scalp]\nfriction = 0", "scalp.friction", ["[0.01, 2]"]),
    (
        "stage beyond travel",
        "[stage]\ndisplacement_mm = [7, 13, 0]",
        "stage.displacement_mm[1] (y)",
        ["[-12.5, 12.5] mm"],
    ),
    ("stage speed zero", "[stage]\nspeed_mm_s = 0", "stage.speed_mm_s", ["(0, 50] mm/s"]),
    (
        "vector too short",
        "[stage]\ndisplacement_mm = [7, 7]",
        "stage.displacement_mm",
        ["array of 3 numbers", "[-12.5, 12.5] mm", "an array of 2"],
    ),
    (
        "vector not an array",
        "[head]\nsemi_axes_mm = 90",
        "head.semi_axes_mm",
        ["array of 3 numbers [a, b, c]", "[40, 150] mm"],
    ),
    ("seed float", "seed = 1.5", "seed", ["integer in [0, "]),
    ("seed negative", "seed = -1", "seed", ["integer in [0, "]),
    ("seed bool", "seed = true", "seed", ["integer", "boolean"]),
    ("poses too few", "calibration_poses = 5", "calibration_poses", ["[6, 100]"]),
    ("bad choice", 'pipeline = "fast"', "pipeline", ['"full", "ground_truth"', "'fast'"]),
    ("bad law", '[control]\nlaw = "pid"', "control.law", ['"hybrid", "force_only"']),
    (
        "bad target kind",
        '[target]\nkind = "mni"',
        "target.kind",
        ['"ten_twenty", "beam_f3", "manual"'],
    ),
    ("bad 10-20 name", '[target]\nname = "F9"', "target.name", ["F3", "Cz", "'F9'"]),
    ("name not a string", "name = 3", "name", ["string"]),
    (
        "fixed without newtons",
        '[force]\nmode = "fixed"',
        "force.newtons",
        ["required", 'force.mode = "fixed"', "[2, 40] N"],
    ),
    (
        "newtons with the schedule",
        "[force]\nnewtons = 10",
        "force.newtons",
        ['force.mode = "fixed"', '"schedule" (the default)'],
    ),
    (
        "schedule key with fixed",
        '[force]\nmode = "fixed"\nnewtons = 10\nf_low_n = 5',
        "force.f_low_n",
        ['force.mode = "schedule"'],
    ),
    (
        "f_low above f_high",
        "[force]\nf_low_n = 30\nf_high_n = 20",
        "force.f_low_n",
        ["force.f_low_n (30 N)", "≤ force.f_high_n (20 N)"],
    ),
    (
        "f_high below the default f_low",
        "[force]\nf_high_n = 4",
        "force.f_high_n",
        ["5 N, the default", "≤ force.f_high_n (4 N)"],
    ),
    (
        "joints crossed",
        "[force]\nlower_joint = 0.3",
        "force.lower_joint",
        ["< force.upper_joint (0.2, the default)"],
    ),
    ("rearm true", "[force]\nrearm_mm = true", "force.rearm_mm", ["(0, 100] mm", "false"]),
    ("rearm zero", "[force]\nrearm_mm = 0", "force.rearm_mm", ["(0, 100] mm"]),
    (
        "manual without point",
        '[target]\nkind = "manual"',
        "target.point_mm",
        ["required", 'target.kind = "manual"', "[-300, 300] mm"],
    ),
    (
        "point without manual",
        "[target]\npoint_mm = [1, 2, 3]",
        "target.point_mm",
        ['target.kind = "manual"', '"ten_twenty" (the default)'],
    ),
    (
        "name with manual",
        '[target]\nkind = "manual"\nname = "F3"\npoint_mm = [40, 40, 60]',
        "target.name",
        ['target.kind = "ten_twenty"', '"manual"'],
    ),
    (
        "tape without beam",
        "[target]\ntape_mm = [350, 360, 560]",
        "target.tape_mm",
        ['target.kind = "beam_f3"'],
    ),
    (
        "tape in cm",
        '[target]\nkind = "beam_f3"\ntape_mm = [35, 36, 56]',
        "target.tape_mm[0] (TT)",
        ["[150, 600] mm"],
    ),
    (
        "tape hc",
        '[target]\nkind = "beam_f3"\ntape_mm = [350, 360, 900]',
        "target.tape_mm[2] (HC)",
        ["[300, 800] mm"],
    ),
    (
        "tape not three",
        '[target]\nkind = "beam_f3"\ntape_mm = [350, 360]',
        "target.tape_mm",
        ["[TT, NI, HC]", "HC in [300, 800] mm"],
    ),
    (
        "in_contact options with approach",
        "[start]\noffset_mm = 10",
        "start.offset_mm",
        ['start.mode = "in_contact"', '"approach" (the default)'],
    ),
    (
        "in_contact options with explicit approach",
        '[start]\nmode = "approach"\ndirection_deg = 10',
        "start.direction_deg",
        ['start.mode = "in_contact"'],
    ),
    (
        "home with in_contact",
        '[start]\nmode = "in_contact"\nhome_mm = [400, 50, 600]',
        "start.home_mm",
        ['start.mode = "approach"'],
    ),
    (
        "raise beyond c",
        "[head]\nsemi_axes_mm = [95, 75, 45]\ncentre_raise_mm = 50",
        "head.centre_raise_mm",
        ["(-45, 45) mm"],
    ),
    (
        "raise beyond default c",
        "[head]\ncentre_raise_mm = 85",
        "head.centre_raise_mm",
        ["(-85, 85) mm"],
    ),
    (
        "stage after the end",
        "duration_s = 8\n[stage]",
        "stage.start_s",
        ["10 s, the default", "< duration_s (8 s)"],
    ),
    (
        "stage start late",
        "duration_s = 20\n[stage]\nstart_s = 25",
        "stage.start_s",
        ["< duration_s (20 s)"],
    ),
    ("retarget not a bool", "[stage]\nretarget = 1", "stage.retarget", ["true or false"]),
]


@pytest.mark.parametrize(
    ("text", "key", "fragments"), [case[1:] for case in MALFORMED], ids=[c[0] for c in MALFORMED]
)
def test_a_malformed_file_names_the_key_and_what_is_allowed(
    text: str, key: str, fragments: list[str]
) -> None:
    with pytest.raises(ScenarioError) as caught:
        parse(text)
    error = caught.value
    assert error.key == key
    message = str(error)
    assert message.startswith("test.toml: ")
    assert key in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_a_scenario_error_is_an_invalid_input() -> None:
    with pytest.raises(InvalidInput):
        parse("duration_s = -1")
    with pytest.raises(ValueError, match="duration_s"):
        parse("duration_s = -1")


def test_a_toml_syntax_error_gives_its_line() -> None:
    with pytest.raises(ScenarioError, match=r"TOML syntax error.*line 3") as caught:
        parse('seed = 1\nduration_s = 30\npipeline = = "full"\n')
    assert caught.value.key is None


def test_a_duplicate_key_is_a_syntax_error() -> None:
    with pytest.raises(ScenarioError, match="TOML syntax error"):
        parse("seed = 1\nseed = 2")


def test_a_missing_file_says_so(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError, match="not found") as caught:
        load_scenario(path)
    assert str(path) in str(caught.value)


def test_a_directory_is_not_a_scenario(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path)


def test_a_binary_file_is_not_a_scenario(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"seed = 1\n\xff\xfe")
    with pytest.raises(ScenarioError, match="UTF-8"):
        load_scenario(path)


def test_a_mapping_that_is_not_a_table_is_refused() -> None:
    with pytest.raises(ScenarioError, match="table of keys"):
        parse_scenario([1, 2], "x")  # type: ignore[arg-type]


def test_a_dataclass_refusal_is_reraised_with_the_table(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(**_: object) -> InContactStart:
        raise InvalidInput("InContactStart.offset_m refused")

    monkeypatch.setattr(scenario, "InContactStart", refuse)
    with pytest.raises(ScenarioError, match=r"^test\.toml: \[start\] InContactStart") as caught:
        parse('[start]\nmode = "in_contact"')
    assert caught.value.key == "[start]"


# --------------------------------------------------------------------------- property tests


NUMERIC_KEYS: list[tuple[str, str, dict[str, Any]]] = [
    # (table, key, other keys the table needs for the key to apply)
    ("", "seed", {}),
    ("", "duration_s", {}),
    ("", "calibration_poses", {}),
    ("", "scalp_points", {}),
    ("head", "semi_axes_mm", {}),
    ("head", "centre_raise_mm", {}),
    ("head", "forehead_elevation_deg", {}),
    ("head", "centre_mm", {}),
    ("head", "yaw_deg", {}),
    ("head", "pitch_deg", {}),
    ("head", "roll_deg", {}),
    ("target", "tape_mm", {"kind": "beam_f3"}),
    ("target", "point_mm", {"kind": "manual"}),
    ("start", "home_mm", {}),
    ("start", "offset_mm", {"mode": "in_contact"}),
    ("start", "direction_deg", {"mode": "in_contact"}),
    ("start", "clearance_mm", {"mode": "in_contact"}),
    ("control", "k_p", {}),
    ("force", "newtons", {"mode": "fixed"}),
    ("force", "f_high_n", {}),
    ("force", "f_low_n", {}),
    ("force", "upper_joint", {}),
    ("force", "lower_joint", {}),
    ("force", "e0_floor_mm", {}),
    ("force", "rearm_mm", {}),
    ("tracker", "position_rms_mm", {}),
    ("tracker", "rotation_rms_deg", {}),
    ("tracker", "depth_factor", {}),
    ("tracker", "latency_ms", {}),
    ("tracker", "latency_jitter_ms", {}),
    ("tracker", "stylus_fle_mm", {}),
    ("ft", "noise_force_n", {}),
    ("ft", "noise_torque_nm", {}),
    ("ft", "bias_force_n", {}),
    ("ft", "bias_torque_nm", {}),
    ("ft", "drift_force_n_per_s", {}),
    ("ft", "drift_torque_nm_per_s", {}),
    ("ft", "payload_mass_error_kg", {}),
    ("robot", "command_latency_periods", {}),
    ("scalp", "timeconst_s", {}),
    ("scalp", "dampratio", {}),
    ("scalp", "friction", {}),
    ("stage", "start_s", {}),
    ("stage", "displacement_mm", {}),
    ("stage", "speed_mm_s", {}),
]

scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.integers(min_value=-1000, max_value=1000),
    st.floats(-1000.0, 1000.0),
    st.booleans(),
    st.text(max_size=5),
    st.none(),
    st.dates(),
)
junk = st.one_of(
    scalars,
    st.lists(scalars, max_size=4),
    st.dictionaries(st.text(max_size=3), scalars, max_size=2),
)


def test_the_property_test_covers_every_numeric_key() -> None:
    covered = {(table, key) for table, key, _ in NUMERIC_KEYS}
    choices = {"name", "description", "pipeline", "kind", "mode", "law", "retarget"}
    expected = {
        (table, key) for table, keys in scenario.KEYS.items() for key in keys if key not in choices
    }
    assert covered == expected


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(NUMERIC_KEYS), junk)
def test_junk_values_raise_nothing_but_scenario_error(
    where: tuple[str, str, dict[str, Any]], value: object
) -> None:
    table, key, context = where
    data: dict[str, Any] = {key: value} if not table else {table: {**context, key: value}}
    dotted = f"{table}.{key}" if table else key
    try:
        config = parse_scenario(data, "junk")
    except ScenarioError as error:
        assert error.key is not None and error.key.startswith(dotted)
        assert dotted in str(error)
    else:
        assert isinstance(config, ExperimentConfig)
        assert not isinstance(value, bool) or key == "rearm_mm"
        if isinstance(value, float):
            assert math.isfinite(value)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 40.0), st.floats(-360.0, 360.0), st.floats(0.0, 5.0))
def test_in_range_in_contact_values_are_converted_to_si(
    offset: float, direction: float, clearance: float
) -> None:
    data = {
        "start": {
            "mode": "in_contact",
            "offset_mm": offset,
            "direction_deg": direction,
            "clearance_mm": clearance,
        }
    }
    start = parse_scenario(data).start
    assert start is not None
    assert start.offset_m == pytest.approx(offset / 1000.0, abs=1e-15)
    assert start.direction_rad == pytest.approx(math.radians(direction), abs=1e-15)
    assert start.clearance_m == pytest.approx(clearance / 1000.0, abs=1e-15)


@settings(max_examples=100, deadline=None)
@given(st.floats(2.0, 40.0), st.floats(2.0, 40.0))
def test_schedule_forces_are_accepted_exactly_when_ordered(f_low: float, f_high: float) -> None:
    data = {"force": {"f_low_n": f_low, "f_high_n": f_high}}
    if f_low <= f_high:
        profile = parse_scenario(data).controller.force.profile
        assert isinstance(profile, ForceSchedule)
        assert (profile.f_low, profile.f_high) == (f_low, f_high)
    else:
        with pytest.raises(ScenarioError, match=r"force\.f_low_n .* ≤ force\.f_high_n"):
            parse_scenario(data)


def test_dates_are_not_numbers() -> None:
    with pytest.raises(ScenarioError, match="date/time"):
        parse_scenario({"duration_s": datetime.time(1, 2)})


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"force": {"e0_floor_mm": 5e-324}}, "force.e0_floor_mm"),
        ({"stage": {"speed_mm_s": 5e-324}}, "stage.speed_mm_s"),
    ],
)
def test_a_value_that_vanishes_in_si_units_is_refused_at_its_key(data, key):
    """Hypothesis found it: 5e-324 mm passes an open lower bound of 0 mm but is 0 m."""
    with pytest.raises(ScenarioError, match="which is 0 in SI units") as error:
        parse_scenario(data, "tiny")
    assert error.value.key == key
