"""The real UR5e backend (control.robot.ur) against a recording fake of the ur_rtde interfaces.

The fake stands at the ur_rtde module boundary (``URRobot(..., interfaces=factory)``): it records
every call with its arguments, answers with scripted return values or exceptions, and accepts
only method names that exist on the installed ``rtde_control.RTDEControlInterface`` /
``rtde_receive.RTDEReceiveInterface``, so a misspelt binding call fails here. Nothing connects
to a robot. Units: m, rad, s, N, N·m; UR pose vectors ``[x, y, z, rx, ry, rz]``.
"""

from __future__ import annotations

import inspect
import logging
import math
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from datetime import timedelta

import numpy as np
import pytest
import rtde_control
import rtde_receive
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from control.errors import CoilPilotError, InvalidInput
from control.robot import ur
from control.robot.protocol import Robot, RobotStatus, RuntimeState, SafetyMode

REAL_CONTROL = rtde_control.RTDEControlInterface
REAL_RECEIVE = rtde_receive.RTDEReceiveInterface
POSE = [0.4, -0.1, 0.3, 0.0, math.pi, 0.0]
FORCE = [1.0, -2.0, 5.0, 0.1, -0.2, 0.0]
SPEED = [0.01, 0.0, -0.02, 0.0, 0.1, 0.0]
Q = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]
ZERO6 = np.zeros(6)


class FakeInterface:
    """One ur_rtde interface: records calls into a shared log; scripted answers.

    ``returns[name]`` is the sticky answer (a callable is called for each answer),
    ``queued[name]`` answers first, one per call, ``raises[name]`` is raised instead.
    """

    def __init__(self, side: str, binding: type, log: list, defaults: dict) -> None:
        self._side = side
        self._binding = binding
        self._log = log
        self.returns: dict[str, object] = dict(defaults)
        self.queued: dict[str, list[object]] = {}
        self.raises: dict[str, BaseException] = {}

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        if not hasattr(self._binding, name):
            raise AttributeError(f"ur_rtde's {self._binding.__name__} has no method {name!r}")

        def method(*args, **kwargs):
            assert not kwargs, f"{name} called with keyword arguments {kwargs}"
            self._log.append((self._side, name, args))
            if name in self.raises:
                raise self.raises[name]
            queue = self.queued.get(name)
            if queue:
                return queue.pop(0)
            answer = self.returns.get(name, True)
            return answer() if callable(answer) else answer

        return method


class Clock:
    """A monotonic clock the test advances by hand [s]."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Rig:
    calls: list = field(default_factory=list)
    flags: list[int] = field(default_factory=list)
    clock: Clock = field(default_factory=Clock)
    timestamp: list[float] = field(default_factory=lambda: [0.0])

    def __post_init__(self) -> None:
        self.control = FakeInterface(
            "control",
            REAL_CONTROL,
            self.calls,
            {
                "stopL": None,
                "stopScript": None,
                "disconnect": None,
                "waitPeriod": None,
                "initPeriod": timedelta(seconds=86_400.25),
            },
        )
        self.receive = FakeInterface(
            "receive",
            REAL_RECEIVE,
            self.calls,
            {
                "getActualTCPPose": lambda: list(POSE),
                "getActualTCPForce": lambda: list(FORCE),
                "getActualTCPSpeed": lambda: list(SPEED),
                "getActualQ": lambda: list(Q),
                "getTimestamp": self._tick,
                "getRuntimeState": 2,
                "getSafetyMode": 1,
                "disconnect": None,
            },
        )

    def _tick(self) -> float:
        self.timestamp[0] += 0.002
        return self.timestamp[0]

    def stop_program(self, host: str) -> str:
        """The dashboard's ``stop`` (URRobot's program_stopper), recorded in order."""
        self.calls.append(("dashboard", "stop", (host,)))
        return "Stopped"

    def dashboard_stops(self, mark: int = 0, wait_s: float = 2.0) -> int:
        """How many dashboard stops were made since ``mark`` (they run in a thread: waited
        for up to ``wait_s`` until there is one)."""
        deadline = time.monotonic() + wait_s
        while not self.names(mark, "dashboard") and time.monotonic() < deadline:
            time.sleep(0.005)
        return len(self.names(mark, "dashboard"))

    def factory(self, config: ur.URConfig, flags: int):
        self.flags.append(flags)
        return self.control, self.receive

    def mark(self) -> int:
        return len(self.calls)

    def since(self, mark: int, side: str | None = "control") -> list[tuple[str, tuple]]:
        return [(n, a) for s, n, a in self.calls[mark:] if side is None or s == side]

    def names(self, mark: int = 0, side: str | None = "control") -> list[str]:
        return [n for n, _ in self.since(mark, side)]


SETTINGS = ["forceModeSetDamping", "forceModeSetGainScaling", "setWatchdog"]


def make(**config: object) -> tuple[ur.URRobot, Rig]:
    rig = Rig()
    robot = ur.URRobot(
        ur.URConfig(host="192.168.1.10", **config),
        interfaces=rig.factory,
        clock=rig.clock,
        program_stopper=rig.stop_program,
    )
    return robot, rig


def connected(**config: object) -> tuple[ur.URRobot, Rig]:
    robot, rig = make(**config)
    robot.connect()
    return robot, rig


# ----------------------------------------------------------------------------- config


def test_backend_satisfies_the_robot_protocol():
    robot, _ = make()
    assert isinstance(robot, Robot)


def test_config_defaults_are_the_papers_force_mode_values_at_500_hz():
    config = ur.URConfig(host=" 10.0.0.2 ")
    assert config.host == "10.0.0.2"
    assert (config.force_mode_damping, config.force_mode_gain_scaling) == (0.1, 1.0)
    assert config.frequency == 500.0 and config.period_s == 0.002
    assert config.watchdog_min_frequency_hz == 50.0
    assert not config.upper_range_registers and not config.verbose


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"host": ""}, "host"),
        ({"host": "   "}, "host"),
        ({"host": "10.0.0.2 extra"}, "spaces"),
        ({"host": 10}, "host"),
        ({"frequency": 0.0}, "frequency"),
        ({"frequency": 1000.0}, "frequency"),
        ({"frequency": 300.0}, "whole number of milliseconds"),
        ({"frequency": math.nan}, "frequency"),
        ({"upper_range_registers": "yes"}, "bool"),
        ({"verbose": 1}, "bool"),
        ({"watchdog_min_frequency_hz": 5.0}, "watchdog"),
        ({"frequency": 125.0, "watchdog_min_frequency_hz": 200.0}, "watchdog"),
        ({"force_mode_damping": 1.5}, "damping"),
        ({"force_mode_damping": -0.1}, "damping"),
        ({"force_mode_gain_scaling": 2.5}, "gain"),
        ({"connect_timeout_s": 0.0}, "connect_timeout"),
        ({"stale_after_s": 0.001}, "stale"),
        ({"stale_after_s": 5.0}, "stale"),
        ({"close_deceleration": 0.0}, "close_deceleration"),
        ({"close_deceleration": 200.0}, "close_deceleration"),
    ],
)
def test_config_rejects_values_outside_what_is_allowed(changes, message):
    values = {"host": "10.0.0.2"} | changes
    with pytest.raises(InvalidInput, match=message):
        ur.URConfig(**values)


def test_robot_needs_a_urconfig():
    with pytest.raises(InvalidInput, match="URConfig"):
        ur.URRobot({"host": "10.0.0.2"})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("upper", "verbose", "expected"),
    [
        (False, False, REAL_CONTROL.FLAG_UPLOAD_SCRIPT),
        (True, False, REAL_CONTROL.FLAG_UPLOAD_SCRIPT | REAL_CONTROL.FLAG_UPPER_RANGE_REGISTERS),
        (False, True, REAL_CONTROL.FLAG_UPLOAD_SCRIPT | REAL_CONTROL.FLAG_VERBOSE),
    ],
)
def test_flags_include_upper_range_registers_and_verbose_only_when_asked(upper, verbose, expected):
    _, rig = connected(upper_range_registers=upper, verbose=verbose)
    assert rig.flags == [int(expected)]
    assert type(rig.flags[0]) is int


# ----------------------------------------------------------------------------- settings


def test_connect_applies_damping_gain_and_watchdog_in_that_order_with_the_config_values():
    _, rig = connected(
        force_mode_damping=0.2, force_mode_gain_scaling=0.8, watchdog_min_frequency_hz=25.0
    )
    assert rig.since(0) == [
        ("forceModeSetDamping", (0.2,)),
        ("forceModeSetGainScaling", (0.8,)),
        ("setWatchdog", (25.0,)),
    ]


def test_reupload_uploads_then_reapplies_the_settings():
    robot, rig = connected()
    mark = rig.mark()
    assert robot.reupload_script() is True
    assert rig.names(mark) == ["reuploadScript", *SETTINGS]
    assert robot.settings_confirmed


def test_settings_refused_right_after_a_reupload_get_one_more_upload():
    """ur_rtde's own background reconnect can replace or stop the program just uploaded
    (seen against the emulator after a stall): one more upload, then the settings."""
    robot, rig = connected()
    rig.control.queued["forceModeSetDamping"] = [False]
    mark = rig.mark()
    assert robot.reupload_script() is True
    names = rig.names(mark)
    assert names[0] == "reuploadScript" and names[-4:] == ["reuploadScript", *SETTINGS]
    assert names.count("reuploadScript") == 2 and robot.settings_confirmed
    rig.control.returns["forceModeSetDamping"] = False  # refused every time: given up
    with pytest.raises(ur.RobotUnavailable, match="forceModeSetDamping"):
        robot.reupload_script()
    assert not robot.settings_confirmed


def test_reconnect_reconnects_the_dropped_interfaces_then_reapplies_the_settings():
    robot, rig = connected()
    rig.receive.queued["isConnected"] = [False]
    rig.control.queued["isConnected"] = [False]
    mark = rig.mark()
    assert robot.reconnect() is True
    assert rig.names(mark, side=None) == [
        "isConnected",
        "reconnect",
        "isConnected",
        "reconnect",
        "getRuntimeState",  # PLAYING: the program survived the drop
        *SETTINGS,
    ]
    assert [s for s, _, _ in rig.calls[mark : mark + 4]] == ["receive"] * 2 + ["control"] * 2


def test_reconnect_reuploads_a_program_the_drop_stopped_before_the_settings():
    """The RTDE watchdog stops the program while the link is down; ur_rtde's background
    reconnect does not restart it, so reconnect() re-uploads it first."""
    robot, rig = connected()
    rig.receive.queued["getRuntimeState"] = [int(RuntimeState.STOPPED)]
    mark = rig.mark()
    assert robot.reconnect() is True
    assert rig.names(mark) == ["isConnected", "reuploadScript", *SETTINGS]
    assert robot.settings_confirmed


def test_reconnect_leaves_connected_interfaces_alone():
    robot, rig = connected()
    mark = rig.mark()
    assert robot.reconnect() is True
    assert "reconnect" not in rig.names(mark, side=None)
    assert rig.names(mark) == ["isConnected", *SETTINGS]


def test_settings_accepted_through_the_protocol_are_the_ones_reapplied():
    robot, rig = connected()
    assert robot.force_mode_set_damping(0.3)
    assert robot.force_mode_set_gain_scaling(1.5)
    assert robot.set_watchdog(100.0)
    rig.control.returns["forceModeSetDamping"] = False
    assert robot.force_mode_set_damping(0.9) is False  # refused: not what is re-applied
    rig.control.returns["forceModeSetDamping"] = True
    mark = rig.mark()
    robot.reupload_script()
    assert rig.since(mark)[1:] == [
        ("forceModeSetDamping", (0.3,)),
        ("forceModeSetGainScaling", (1.5,)),
        ("setWatchdog", (100.0,)),
    ]


@pytest.mark.parametrize("call", SETTINGS)
def test_a_refused_setting_on_connect_names_the_call_stops_the_script_and_disconnects(call):
    robot, rig = make()
    rig.control.returns[call] = False
    with pytest.raises(ur.RobotUnavailable, match=f"{call}.*refused after connect"):
        robot.connect()
    names = rig.names(0, side=None)
    assert names[names.index(call) + 1 :] == ["stopScript", "disconnect", "disconnect"]
    assert SETTINGS[SETTINGS.index(call) + 1 :] == [n for n in SETTINGS if n not in names]
    rig.control.returns[call] = True
    robot.connect()  # a failed connect may be retried
    assert robot.settings_confirmed


def test_a_setting_that_raises_after_reupload_is_a_robot_unavailable_and_stops_the_script():
    robot, rig = connected()
    rig.control.raises["setWatchdog"] = RuntimeError("RTDE control script is not running")
    mark = rig.mark()
    with pytest.raises(ur.RobotUnavailable, match=r"setWatchdog\(50\) raised RuntimeError"):
        robot.reupload_script()
    assert rig.names(mark)[-1] == "stopScript"
    assert not robot.settings_confirmed
    assert isinstance(ur.RobotUnavailable("x"), CoilPilotError)


def test_a_binding_error_while_connecting_is_a_robot_unavailable():
    def failing(config, flags):
        raise RuntimeError("ur_rtde: Please enable remote control on the robot!")

    robot = ur.URRobot(ur.URConfig(host="10.0.0.2"), interfaces=failing)
    with pytest.raises(ur.RobotUnavailable, match=r"10\.0\.0\.2.*remote control"):
        robot.connect()


def test_connect_twice_or_after_close_is_refused():
    robot, _ = connected()
    with pytest.raises(ur.RobotUnavailable, match="already connected"):
        robot.connect()
    robot.close()
    with pytest.raises(ur.RobotUnavailable, match="closed"):
        robot.connect()


def test_a_refused_reupload_returns_false_without_touching_the_settings():
    robot, rig = connected()
    rig.control.returns["reuploadScript"] = False
    mark = rig.mark()
    assert robot.reupload_script() is False
    assert rig.names(mark) == ["reuploadScript"]


def test_open_returns_a_connected_robot():
    rig = Rig()
    robot = ur.URRobot.open(ur.URConfig(host="10.0.0.2"), interfaces=rig.factory)
    assert robot.settings_confirmed and rig.names() == SETTINGS


def test_using_the_robot_before_connect_is_an_error_not_a_silent_false():
    robot, rig = make()
    for action in (
        robot.kick_watchdog,
        robot.tcp_pose,
        robot.status,
        robot.init_period,
        robot.force_mode_stop,
        robot.reupload_script,
    ):
        with pytest.raises(ur.RobotUnavailable, match="connect"):
            action()
    assert rig.calls == []


# ----------------------------------------------------------------------------- conversion

vectors = arrays(np.float64, 6, elements=st.floats(-10.0, 10.0, width=64))


def assert_plain_floats(values: object, expected: np.ndarray) -> None:
    assert type(values) is list
    assert all(type(v) is float for v in values)
    assert values == [float(x) for x in np.asarray(expected, dtype=np.float64)]


@given(vectors, st.floats(0.001, 150.0), st.floats(0.0, 10.0))
def test_speed_l_sends_the_twist_as_plain_python_floats(twist, acceleration, time_s):
    robot, rig = connected()
    mark = rig.mark()
    assert robot.speed_l(twist, np.float64(acceleration), time_s) is True
    [(name, (xd, a, t))] = rig.since(mark)
    assert name == "speedL"
    assert_plain_floats(xd, twist)
    assert (type(a), type(t)) == (float, float) and (a, t) == (acceleration, time_s)


@given(
    vectors,
    arrays(np.int64, 6, elements=st.integers(0, 1)),
    vectors,
    st.sampled_from([1, 2, 3]),
    arrays(np.float64, 6, elements=st.floats(0.0, 5.0)),
    st.sampled_from([np.float64, np.float32, np.int64, bool]),
)
def test_force_mode_sends_float_vectors_and_an_int_selection(
    frame, selection, wrench, force_type, limits, selection_dtype
):
    robot, rig = connected()
    mark = rig.mark()
    assert robot.force_mode(
        frame.astype(np.float32), selection.astype(selection_dtype), wrench, force_type, limits
    )
    [(name, (task, chosen, command, kind, box))] = rig.since(mark)
    assert name == "forceMode"
    assert_plain_floats(task, frame.astype(np.float32))
    assert type(chosen) is list and all(type(v) is int for v in chosen)
    assert chosen == selection.tolist()
    assert_plain_floats(command, wrench)
    assert type(kind) is int and kind == force_type
    assert_plain_floats(box, limits)


def test_servo_move_and_stops_are_sent_with_their_arguments():
    robot, rig = connected()
    mark = rig.mark()
    pose = np.array(POSE)
    assert robot.servo_l(pose, 0.0, 0.0, 0.002, 0.1, 300.0)
    assert robot.move_l(pose, 0.1, 0.5)
    assert robot.speed_stop(2.0)
    assert robot.stop_l(0.5)
    assert robot.force_mode_stop()
    assert robot.zero_ft_sensor()
    assert robot.kick_watchdog()
    assert rig.since(mark) == [
        ("servoL", (POSE, 0.0, 0.0, 0.002, 0.1, 300.0)),
        ("moveL", (POSE, 0.1, 0.5, False)),  # synchronous
        ("speedStop", (2.0,)),
        ("stopL", (0.5, False)),  # ur_rtde 1.6.5: returns None, synchronous
        ("forceModeStop", ()),
        ("zeroFtSensor", ()),
        ("kickWatchdog", ()),
    ]


@pytest.mark.parametrize(
    "command",
    [
        lambda r: r.speed_l(ZERO6, 0.5, 0.0),
        lambda r: r.servo_l(np.array(POSE), 0.0, 0.0, 0.002, 0.1, 300.0),
        lambda r: r.force_mode(ZERO6, np.ones(6), ZERO6, 2, np.ones(6)),
        lambda r: r.kick_watchdog(),
    ],
)
def test_a_realtime_command_makes_exactly_one_binding_call(command):
    robot, rig = connected()
    mark = rig.mark()
    assert command(robot) is True
    assert len(rig.since(mark, side=None)) == 1


NAN6 = np.array([0.0, 0.0, math.nan, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("command", "name"),
    [
        (lambda r: r.speed_l(NAN6, 0.5, 0.0), "twist_base"),
        (lambda r: r.speed_l(ZERO6, math.nan, 0.0), "acceleration"),
        (lambda r: r.speed_l(ZERO6, 0.5, math.inf), "time_s"),
        (lambda r: r.servo_l(NAN6, 0.0, 0.0, 0.002, 0.1, 300.0), "ur_pose"),
        (lambda r: r.servo_l(ZERO6, 0.0, 0.0, 0.002, math.nan, 300.0), "lookahead_s"),
        (lambda r: r.force_mode(NAN6, np.ones(6), ZERO6, 2, np.ones(6)), "task_frame"),
        (lambda r: r.force_mode(ZERO6, np.ones(6), NAN6, 2, np.ones(6)), "wrench"),
        (lambda r: r.force_mode(ZERO6, np.ones(6), ZERO6, 2, NAN6), "limits"),
        (lambda r: r.force_mode(ZERO6, NAN6, ZERO6, 2, np.ones(6)), "selection"),
        (lambda r: r.move_l(NAN6, 0.1, 0.5), "ur_pose"),
        (lambda r: r.move_l(ZERO6, math.nan, 0.5), "speed"),
        (lambda r: r.force_mode_set_damping(math.nan), "damping"),
        (lambda r: r.force_mode_set_gain_scaling(math.nan), "scaling"),
        (lambda r: r.speed_stop(math.nan), "deceleration"),
        (lambda r: r.stop_l(math.nan), "deceleration"),
        (lambda r: r.set_watchdog(math.nan), "min_frequency_hz"),
        (lambda r: r.wait_period(math.nan), "t_start"),
    ],
)
def test_nan_arguments_are_refused_before_anything_is_sent(command, name):
    robot, rig = connected()
    mark = rig.mark()
    with pytest.raises(InvalidInput, match=name):
        command(robot)
    assert rig.since(mark, side=None) == []


@pytest.mark.parametrize(
    ("command", "name"),
    [
        (lambda r: r.speed_l(np.zeros(5), 0.5, 0.0), "shape"),
        (lambda r: r.speed_l(ZERO6, 0.0, 0.0), "acceleration"),
        (lambda r: r.speed_l(ZERO6, 151.0, 0.0), "acceleration"),
        (lambda r: r.speed_l(ZERO6, 0.5, -1.0), "time_s"),
        (lambda r: r.servo_l(ZERO6, 0.0, 0.0, 0.002, 0.5, 300.0), "lookahead_s"),
        (lambda r: r.servo_l(ZERO6, 0.0, 0.0, 0.002, 0.1, 50.0), "gain"),
        (lambda r: r.force_mode(ZERO6, np.full(6, 0.5), ZERO6, 2, np.ones(6)), "0 and 1"),
        (lambda r: r.force_mode(ZERO6, np.ones(6), ZERO6, 4, np.ones(6)), "force_type"),
        (lambda r: r.force_mode(ZERO6, np.ones(6), ZERO6, True, np.ones(6)), "force_type"),
        (lambda r: r.force_mode(ZERO6, np.ones(6), ZERO6, 2.0, np.ones(6)), "force_type"),
        (lambda r: r.force_mode(ZERO6, np.ones(6), ZERO6, 2, -np.ones(6)), "limits"),
        (lambda r: r.move_l(ZERO6, 3.5, 0.5), "speed"),
        (lambda r: r.force_mode_set_damping(1.2), "damping"),
        (lambda r: r.force_mode_set_gain_scaling(2.1), "scaling"),
        (lambda r: r.set_watchdog(5.0), "min_frequency_hz"),
        (lambda r: r.set_watchdog(1000.0), "min_frequency_hz"),
    ],
)
def test_out_of_range_arguments_are_refused_before_anything_is_sent(command, name):
    robot, rig = connected()
    mark = rig.mark()
    with pytest.raises(InvalidInput, match=name):
        command(robot)
    assert rig.since(mark, side=None) == []


# ----------------------------------------------------------------------------- results


def test_a_refused_command_returns_false_and_is_logged_once_per_cause(caplog):
    robot, rig = connected()
    rig.control.returns["speedL"] = False
    with caplog.at_level(logging.WARNING, logger="control.robot.ur"):
        assert robot.speed_l(ZERO6, 0.5, 0.0) is False
        assert robot.speed_l(ZERO6, 0.5, 0.0) is False
        rig.control.returns["speedL"] = None
        assert robot.speed_l(ZERO6, 0.5, 0.0) is False
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2
    assert "speedL" in messages[0] and "False" in messages[0]
    assert "None" in messages[1]


def test_a_binding_exception_marks_the_link_down_and_returns_false(caplog):
    robot, rig = connected()
    rig.control.raises["speedL"] = RuntimeError("Lost connection to robot")
    with caplog.at_level(logging.ERROR, logger="control.robot.ur"):
        assert robot.speed_l(ZERO6, 0.5, 0.0) is False
    assert "speedL raised RuntimeError: Lost connection to robot" in robot.link_error
    assert any("marked down" in r.getMessage() for r in caplog.records)
    mark = rig.mark()
    assert robot.force_mode(ZERO6, np.ones(6), ZERO6, 2, np.ones(6)) is False
    assert robot.kick_watchdog() is False
    assert robot.reupload_script() is False
    assert np.isnan(robot.tcp_pose()).all() and np.isnan(robot.tcp_force()).all()
    status = robot.status()
    assert not status.connected and not status.can_move and math.isnan(status.timestamp_s)
    assert rig.since(mark, side=None) == []  # nothing sent or read on a dead link ...
    assert robot.force_mode_stop() is True  # ... but the stops are always attempted
    assert robot.speed_stop(0.5) is True
    assert robot.stop_l(0.5) is True
    assert rig.names(mark) == ["forceModeStop", "speedStop", "stopL"]


def test_a_stop_that_raises_returns_false():
    robot, rig = connected()
    rig.control.raises["forceModeStop"] = RuntimeError("boom")
    assert robot.force_mode_stop() is False
    assert robot.link_error is not None


def test_reconnect_after_a_lost_link_restores_commands_and_readings():
    robot, rig = connected()
    rig.control.raises["kickWatchdog"] = RuntimeError("Lost connection to robot")
    assert robot.kick_watchdog() is False
    del rig.control.raises["kickWatchdog"]
    rig.control.queued["isConnected"] = [False]
    assert robot.reconnect() is True
    assert robot.link_error is None and robot.settings_confirmed
    assert robot.kick_watchdog() is True
    np.testing.assert_array_equal(robot.tcp_pose(), POSE)


def test_a_failed_reconnect_returns_false_and_keeps_the_link_down():
    robot, rig = connected()
    rig.control.raises["zeroFtSensor"] = RuntimeError("Lost connection to robot")
    robot.zero_ft_sensor()
    rig.receive.returns["isConnected"] = False
    rig.receive.returns["reconnect"] = False
    assert robot.reconnect() is False
    assert robot.link_error is not None
    rig.receive.raises["reconnect"] = RuntimeError("no route to host")
    assert robot.reconnect() is False


# ----------------------------------------------------------------------------- reads


def test_reads_are_float64_arrays_of_the_rtde_values():
    robot, _ = connected()
    for read, expected in (
        (robot.tcp_pose, POSE),
        (robot.tcp_force, FORCE),
        (robot.tcp_speed, SPEED),
        (robot.joint_positions, Q),
    ):
        value = read()
        assert value.dtype == np.float64 and value.shape == (6,)
        np.testing.assert_array_equal(value, expected)


def test_tcp_force_is_passed_through_in_base_axes_unrotated():
    robot, rig = connected()
    rig.receive.returns["getActualTCPPose"] = [0.0, 0.0, 0.5, 0.0, math.pi, 0.0]  # tool flipped
    np.testing.assert_array_equal(robot.tcp_force(), FORCE)


def test_reads_are_nan_once_the_rtde_timestamp_stops_advancing():
    robot, rig = connected()
    rig.receive.returns["getTimestamp"] = 42.0
    assert np.isfinite(robot.tcp_pose()).all()
    rig.clock.now += 0.04
    assert np.isfinite(robot.tcp_force()).all()  # within stale_after_s = 50 ms
    rig.clock.now += 0.02
    assert np.isnan(robot.tcp_force()).all()  # never the last good reading
    assert np.isnan(robot.tcp_pose()).all()
    assert not robot.status().connected
    assert robot.kick_watchdog() is False  # the script may be restarting: settings unknown
    rig.receive.returns["getTimestamp"] = rig._tick
    assert np.isfinite(robot.tcp_pose()).all()
    assert robot.reupload_script() and robot.kick_watchdog()


@pytest.mark.parametrize("reading", [[], [0.0] * 5, [0.0, math.nan, 0, 0, 0, 0], None, "pose"])
def test_a_malformed_reading_is_nan(reading):
    robot, rig = connected()
    rig.receive.returns["getActualTCPPose"] = reading
    assert np.isnan(robot.tcp_pose()).all()
    assert robot.link_error is None


def test_a_read_that_raises_marks_the_link_down_and_is_nan():
    robot, rig = connected()
    rig.receive.raises["getActualQ"] = RuntimeError("receive thread died")
    assert np.isnan(robot.joint_positions()).all()
    assert "getActualQ" in robot.link_error


# ----------------------------------------------------------------------------- status


def test_status_maps_the_rtde_values():
    robot, rig = connected()
    rig.receive.returns["getRuntimeState"] = 4
    rig.receive.returns["getSafetyMode"] = 3
    rig.receive.returns["getTimestamp"] = 1234.5
    status = robot.status()
    assert status == RobotStatus(
        RuntimeState.PAUSED, SafetyMode.PROTECTIVE_STOP, True, True, 1234.5
    )
    assert status.protective_stopped and not status.can_move


def test_a_nominal_status_can_move():
    robot, _ = connected()
    assert robot.status().can_move


@pytest.mark.parametrize(
    ("runtime", "safety", "expected_runtime", "expected_safety"),
    [
        (99, 1, RuntimeState.STOPPED, SafetyMode.NORMAL),
        (2, 42, RuntimeState.PLAYING, SafetyMode.UNDEFINED_SAFETY_MODE),
        ("x", None, RuntimeState.STOPPED, SafetyMode.UNDEFINED_SAFETY_MODE),
    ],
)
def test_unknown_enum_values_map_to_safe_values_and_are_logged(
    caplog, runtime, safety, expected_runtime, expected_safety
):
    robot, rig = connected()
    rig.receive.returns["getRuntimeState"] = runtime
    rig.receive.returns["getSafetyMode"] = safety
    with caplog.at_level(logging.WARNING, logger="control.robot.ur"):
        status = robot.status()
        robot.status()
    assert (status.runtime_state, status.safety_mode) == (expected_runtime, expected_safety)
    assert not status.can_move
    unrecognised = [r for r in caplog.records if "unrecognised" in r.getMessage()]
    assert len(unrecognised) == (runtime not in (2,)) + (safety != 1)


@pytest.mark.parametrize(
    ("side", "name", "value"),
    [
        ("receive", "isConnected", False),
        ("control", "isConnected", False),
        ("control", "isProgramRunning", False),
    ],
)
def test_a_status_not_connected_and_running_holds_commands_until_reupload(side, name, value):
    robot, rig = connected()
    getattr(rig, side).returns[name] = value
    status = robot.status()
    assert not status.can_move
    assert not robot.settings_confirmed
    mark = rig.mark()
    assert robot.kick_watchdog() is False
    assert robot.force_mode(ZERO6, np.ones(6), ZERO6, 2, np.ones(6)) is False
    assert rig.since(mark) == []
    assert robot.speed_stop(0.5) is True  # stops still go out
    getattr(rig, side).returns[name] = True
    assert robot.reupload_script() and robot.kick_watchdog()


def test_a_status_read_that_raises_is_a_disconnected_status():
    robot, rig = connected()
    rig.control.raises["isProgramRunning"] = RuntimeError("gone")
    status = robot.status()
    assert not status.connected and status.safety_mode is SafetyMode.UNDEFINED_SAFETY_MODE
    assert "isProgramRunning" in robot.link_error


# ----------------------------------------------------------------------------- events


def kinds(events) -> list[ur.RobotEventKind]:
    return [e.kind for e in events]


def test_no_events_while_nothing_changes():
    robot, _ = connected()
    assert robot.poll_events() == ()
    assert robot.poll_events() == ()


@pytest.mark.parametrize("mode", [SafetyMode.PROTECTIVE_STOP, SafetyMode.ROBOT_EMERGENCY_STOP])
def test_a_stop_seen_before_the_program_reads_stopped_already_refuses_motion(mode):
    robot, rig = connected()
    rig.receive.returns["getSafetyMode"] = int(mode)  # the program still reads as running
    assert robot.status().program_running and not robot.status().can_move
    mark = rig.mark()
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)
    assert "speedL" not in rig.names(mark)  # refused here, never sent to ur_rtde
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.NORMAL)
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)  # cleared, still: reupload first
    assert robot.reupload_script()
    assert robot.speed_l(np.zeros(6), 1.0, 0.0)


def test_protective_stop_and_its_release_are_events_with_the_values():
    robot, rig = connected()
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.PROTECTIVE_STOP)
    rig.receive.returns["getRuntimeState"] = int(RuntimeState.STOPPED)
    rig.control.returns["isProgramRunning"] = False
    events = robot.poll_events()
    assert kinds(events) == [ur.RobotEventKind.PROTECTIVE_STOP, ur.RobotEventKind.PROGRAM_STOPPED]
    assert "NORMAL -> PROTECTIVE_STOP" in events[0].message
    assert "STOPPED" in events[1].message
    assert events[0].status.safety_mode is SafetyMode.PROTECTIVE_STOP
    assert robot.poll_events() == ()
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.NORMAL)
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.PROTECTIVE_STOP_CLEARED]
    rig.receive.returns["getRuntimeState"] = int(RuntimeState.PLAYING)
    rig.control.returns["isProgramRunning"] = True
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.PROGRAM_RUNNING]


def test_emergency_stop_is_an_event():
    robot, rig = connected()
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.ROBOT_EMERGENCY_STOP)
    [event] = robot.poll_events()
    assert event.kind is ur.RobotEventKind.EMERGENCY_STOP
    assert "ROBOT_EMERGENCY_STOP" in event.message
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.REDUCED)
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.EMERGENCY_STOP_RELEASED]
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.NORMAL)
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.SAFETY_MODE_CHANGED]


def test_a_stop_already_present_at_connect_is_reported_by_the_first_poll():
    robot, rig = connected()
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.SYSTEM_EMERGENCY_STOP)
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.EMERGENCY_STOP]


def test_connection_lost_and_restored_are_events():
    robot, rig = connected()
    rig.control.raises["isConnected"] = RuntimeError("Lost connection to robot")
    [event] = robot.poll_events()
    assert event.kind is ur.RobotEventKind.CONNECTION_LOST
    assert "192.168.1.10" in event.message and "RuntimeError" in event.message
    assert robot.poll_events() == ()
    del rig.control.raises["isConnected"]
    assert robot.reconnect()
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.CONNECTION_RESTORED]


def test_changes_while_disconnected_are_reported_on_restore():
    robot, rig = connected()
    rig.receive.returns["isConnected"] = False
    assert kinds(robot.poll_events()) == [ur.RobotEventKind.CONNECTION_LOST]
    rig.receive.returns["isConnected"] = True
    rig.receive.returns["getSafetyMode"] = int(SafetyMode.PROTECTIVE_STOP)
    mark = rig.mark()
    assert kinds(robot.poll_events()) == [
        ur.RobotEventKind.CONNECTION_RESTORED,
        ur.RobotEventKind.PROTECTIVE_STOP,
        ur.RobotEventKind.PROGRAM_STOPPED,  # the unconfirmed program was stopped (below)
    ]
    assert rig.dashboard_stops(mark) == 1 and "stopScript" not in rig.names(mark)


def test_a_program_running_when_the_link_comes_back_is_stopped_until_reuploaded():
    """ur_rtde 1.6.5 reconnects by itself after a drop and uploads its control script again,
    a program without our watchdog: URRobot stops it as soon as it sees the link back, once,
    and a reupload (which re-applies the settings) makes the robot movable again."""
    robot, rig = connected()
    assert robot.status().program_running
    rig.receive.returns["isConnected"] = False
    assert not robot.status().connected
    rig.receive.returns["isConnected"] = True  # back, the program (a new one) running
    mark = rig.mark()
    status = robot.status()
    assert status.connected and not status.program_running and not robot.settings_confirmed
    # Stopped over the dashboard, in a thread (ur_rtde's stopScript can block for minutes
    # while it reconnects), once: later reads of the running program do not stop it again.
    assert rig.dashboard_stops(mark) == 1 and "stopScript" not in rig.names(mark)
    robot.status()
    assert rig.dashboard_stops(mark, wait_s=0.1) == 1
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)  # no motion until the settings are back
    assert robot.reupload_script()
    mark = rig.mark()
    assert robot.status().can_move and rig.dashboard_stops(mark, wait_s=0.1) == 0
    assert robot.speed_l(np.zeros(6), 1.0, 0.0)


def test_a_reupload_waits_for_the_dashboard_stop_in_progress():
    """The stop must land before our new program, never on it."""
    robot, rig = connected()
    release = threading.Event()

    def slow_stop(host: str) -> str:
        release.wait(5.0)
        rig.calls.append(("dashboard", "stop", (host,)))
        return "Stopped"

    robot._program_stopper = slow_stop
    rig.receive.returns["isConnected"] = False
    robot.status()
    rig.receive.returns["isConnected"] = True
    robot.status()  # the stop starts and waits
    threading.Timer(0.2, release.set).start()
    mark = rig.mark()
    assert robot.reupload_script()
    names = [n for _, n, _ in rig.calls[mark:]]
    assert names.index("stop") < names.index("reuploadScript"), names


def test_a_failed_dashboard_stop_is_logged_as_an_error(caplog):
    robot, rig = connected()

    def unreachable(host: str) -> str:
        raise ur.RobotUnavailable(f"dashboard stop at {host}:29999 failed: refused")

    robot._program_stopper = unreachable
    rig.receive.returns["isConnected"] = False
    robot.status()
    rig.receive.returns["isConnected"] = True
    with caplog.at_level("ERROR"):
        robot.status()
        robot._await_unwatched_stop()
    assert "could not be stopped over the dashboard" in caplog.text
    assert not robot.speed_l(np.zeros(6), 1.0, 0.0)


def test_a_fresh_connection_never_stops_its_own_program():
    robot, rig = connected()
    mark = rig.mark()
    for _ in range(5):
        assert robot.status().can_move
    assert "stopScript" not in rig.names(mark) and rig.dashboard_stops(mark, wait_s=0.1) == 0


def test_an_unrecognised_value_is_an_event_once():
    robot, rig = connected()
    rig.receive.returns["getSafetyMode"] = 77
    events = robot.poll_events()
    assert kinds(events) == [
        ur.RobotEventKind.SAFETY_MODE_CHANGED,
        ur.RobotEventKind.UNRECOGNISED_VALUE,
    ]
    assert "77" in events[1].message
    assert robot.poll_events() == ()


# ----------------------------------------------------------------------------- period, close


def test_init_and_wait_period_use_ur_rtdes_steady_clock_in_float_seconds():
    robot, rig = connected()
    t0 = robot.init_period()
    assert t0 == 86_400.25 and type(t0) is float
    mark = rig.mark()
    robot.wait_period(t0)
    [(name, (start,))] = rig.since(mark)
    assert name == "waitPeriod" and start == timedelta(seconds=86_400.25)


def test_an_init_period_that_fails_is_a_robot_unavailable():
    robot, rig = connected()
    rig.control.returns["initPeriod"] = 1.5
    with pytest.raises(ur.RobotUnavailable, match="timedelta"):
        robot.init_period()
    rig.control.raises["waitPeriod"] = RuntimeError("x")
    with pytest.raises(ur.RobotUnavailable, match="waitPeriod"):
        robot.wait_period(1.0)


CLOSE_STEPS = [
    ("control", "forceModeStop", ()),
    ("control", "speedStop", (10.0,)),
    ("control", "stopScript", ()),
    ("control", "disconnect", ()),
    ("receive", "disconnect", ()),
]


def test_close_stops_force_mode_and_motion_stops_the_script_and_disconnects_both():
    robot, rig = connected()
    mark = rig.mark()
    robot.close()
    assert rig.calls[mark:] == CLOSE_STEPS


def test_close_attempts_every_step_even_if_each_one_fails(caplog):
    robot, rig = connected()
    for side, name, _ in CLOSE_STEPS:
        getattr(rig, side).raises[name] = RuntimeError(f"{name} failed")
    rig.control.returns["speedStop"] = False
    mark = rig.mark()
    with caplog.at_level(logging.WARNING, logger="control.robot.ur"):
        robot.close()
    assert rig.calls[mark:] == CLOSE_STEPS
    assert len(caplog.records) == len(CLOSE_STEPS)


def test_close_twice_is_safe_and_a_closed_robot_sends_nothing():
    robot, rig = connected()
    robot.close()
    mark = rig.mark()
    robot.close()
    assert robot.kick_watchdog() is False
    assert robot.force_mode_stop() is False
    assert robot.reupload_script() is False and robot.reconnect() is False
    assert np.isnan(robot.tcp_pose()).all()
    assert not robot.status().connected
    [event] = robot.poll_events()
    assert event.kind is ur.RobotEventKind.CONNECTION_LOST and "closed" in event.message
    assert rig.calls[mark:] == []


def test_close_before_connect_does_nothing():
    robot, rig = make()
    robot.close()
    robot.close()
    assert rig.calls == []
    assert np.isnan(robot.tcp_pose()).all()


def test_the_context_manager_closes_even_on_an_exception():
    rig = Rig()
    with (
        pytest.raises(KeyError),
        ur.URRobot.open(
            ur.URConfig(host="10.0.0.2", close_deceleration=2.0), interfaces=rig.factory
        ) as robot,
    ):
        assert robot.kick_watchdog()
        raise KeyError("worker failed")
    assert rig.names(side=None)[-5:] == [n for _, n, _ in CLOSE_STEPS]
    assert ("speedStop", (2.0,)) in rig.since(0)


# ----------------------------------------------------------------------------- the real ur_rtde


def test_the_default_factory_imports_the_installed_ur_rtde():
    assert ur._bindings() == (REAL_CONTROL, REAL_RECEIVE)
    assert ur.URRobot(ur.URConfig(host="10.0.0.2"))._factory is ur.rtde_interfaces


def test_flag_values_are_ur_rtdes():
    for flag in ur.ControlFlag:
        assert int(getattr(REAL_CONTROL, f"FLAG_{flag.name}")) == flag.value


def _members(protocol: type) -> list[str]:
    return [n for n, v in vars(protocol).items() if not n.startswith("_") and callable(v)]


def _split_top_level(text: str) -> list[str]:
    parts, depth, start = [], 0, 0
    for i, c in enumerate(text):
        depth += c in "[(<"
        depth -= c in "])>"
        if c == "," and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    parts.append(text[start:].strip())
    return [p for p in parts if p]


def _binding_signatures(binding: type, name: str) -> list[tuple[int, int, str]]:
    """(required, total, return type) of each overload in the pybind11 docstring."""
    pattern = re.compile(rf"^(?:\d+\. )?{name}\(self: [^,)]+(?:, )?(.*)\) -> (.+)$", re.MULTILINE)
    signatures = []
    for params, returns in pattern.findall(getattr(binding, name).__doc__):
        args = _split_top_level(params)
        required = sum("=" not in a for a in args)
        signatures.append((required, len(args), returns.strip()))
    return signatures


RETURN_NAMES = {"timedelta": "datetime.timedelta"}


@pytest.mark.parametrize(
    ("protocol", "binding"),
    [(ur.ControlInterface, REAL_CONTROL), (ur.ReceiveInterface, REAL_RECEIVE)],
)
def test_every_binding_method_the_backend_calls_exists_with_a_matching_signature(protocol, binding):
    for name in _members(protocol):
        assert hasattr(binding, name), f"{binding.__name__} has no {name}"
        mine = inspect.signature(getattr(protocol, name))
        count = len(mine.parameters) - 1  # self
        returns = RETURN_NAMES.get(mine.return_annotation, mine.return_annotation)
        overloads = _binding_signatures(binding, name)
        assert overloads, f"no signature in the docstring of {name}"
        assert any(
            required <= count <= total and returns == theirs
            for required, total, theirs in overloads
        ), f"{name}{mine} does not match ur_rtde's {overloads}"


def test_every_call_the_backend_makes_is_declared_in_the_binding_protocols():
    robot, rig = connected()
    pose = np.array(POSE)
    robot.speed_l(ZERO6, 0.5, 0.0)
    robot.servo_l(pose, 0.0, 0.0, 0.002, 0.1, 300.0)
    robot.force_mode(ZERO6, np.ones(6), ZERO6, 2, np.ones(6))
    robot.kick_watchdog()
    robot.move_l(pose, 0.1, 0.5)
    robot.force_mode_set_damping(0.1)
    robot.force_mode_set_gain_scaling(1.0)
    robot.set_watchdog(50.0)
    robot.zero_ft_sensor()
    robot.speed_stop(0.5)
    robot.stop_l(0.5)
    robot.force_mode_stop()
    robot.wait_period(robot.init_period())
    for read in (robot.tcp_pose, robot.tcp_force, robot.tcp_speed, robot.joint_positions):
        read()
    robot.poll_events()
    robot.reupload_script()
    rig.control.queued["isConnected"] = [False]
    rig.receive.queued["isConnected"] = [False]
    robot.reconnect()
    robot.close()
    declared = {"control": set(_members(ur.ControlInterface))}
    declared["receive"] = set(_members(ur.ReceiveInterface))
    used = {(side, name) for side, name, _ in rig.calls}
    assert {(s, n) for s, n in used if n not in declared[s]} == set()
    assert used == {(s, n) for s in declared for n in declared[s]}  # and every one is used


def test_the_default_factory_builds_receive_then_control_with_the_config(monkeypatch):
    built: list[tuple[str, tuple]] = []

    def control_class(*args):
        built.append(("control", args))
        return "control"

    def receive_class(*args):
        built.append(("receive", args))
        return "receive"

    probed: list[tuple] = []
    monkeypatch.setattr(ur, "_bindings", lambda: (control_class, receive_class))
    monkeypatch.setattr(ur, "probe", lambda *args: probed.append(args))
    config = ur.URConfig(host="10.0.0.2", frequency=250.0, upper_range_registers=True)
    assert ur.rtde_interfaces(config, 9) == ("control", "receive")
    assert probed == [("10.0.0.2", ur.UR_PORTS, 2.0)]
    assert built == [
        ("receive", ("10.0.0.2", 250.0, [], False, True)),
        ("control", ("10.0.0.2", 250.0, 9)),
    ]


def test_the_default_factory_disconnects_the_receive_interface_if_control_fails(monkeypatch):
    rig = Rig()

    def control_class(*args):
        raise RuntimeError("ur_rtde: Please enable remote control on the robot!")

    monkeypatch.setattr(ur, "_bindings", lambda: (control_class, lambda *args: rig.receive))
    monkeypatch.setattr(ur, "probe", lambda *args: None)
    robot = ur.URRobot(ur.URConfig(host="10.0.0.2"))
    with pytest.raises(ur.RobotUnavailable, match="remote control"):
        robot.connect()
    assert rig.names(side="receive") == ["disconnect"]


def test_the_probe_passes_a_listening_port_and_names_a_closed_one():
    with socket.create_server(("127.0.0.1", 0)) as server:
        open_port = server.getsockname()[1]
        ur.probe("127.0.0.1", ((open_port, "test"),), 1.0)
    with socket.socket() as unused:
        unused.bind(("127.0.0.1", 0))
        closed_port = unused.getsockname()[1]
    with pytest.raises(ur.RobotUnavailable, match=rf"127.0.0.1:{closed_port} \(RTDE port\)"):
        ur.probe("127.0.0.1", ((closed_port, "RTDE"),), 1.0)
