"""The UR emulator's pieces without ur_rtde: RTDE framing and recipes, the dashboard's replies,
program parsing, the script's command state machine on a lock-step twin, and the RTDE server
over raw sockets (an in-process emulator on 127.0.0.4)."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from control import frames
from control.errors import InvalidInput
from sim.twin import Twin
from sim.ur_emulator import dashboard, rtde, script
from sim.ur_emulator.__main__ import main
from sim.ur_emulator.server import EmulatorConfig, UREmulator, split_program

PROGRAM_HEAD = "def rtde_control():\n    global reg_offset_float = # float register offset\n"


def program(offset: int) -> str:
    """A minimal program shaped like ur_rtde 1.6.5's (offset after the comment's newline)."""
    return (
        f"{PROGRAM_HEAD}{offset}    global reg_offset_int = # int register offset\n{offset}"
        "    def rtde_cmd():\n      return 0\n    end\n    sync()\nend\n"
    )


# ------------------------------------------------------------------ framing and recipes


@given(
    payloads=st.lists(st.binary(max_size=40), min_size=1, max_size=6),
    cuts=st.lists(st.integers(min_value=0, max_value=400), max_size=10),
)
def test_packets_reassemble_whatever_the_read_boundaries(
    payloads: list[bytes], cuts: list[int]
) -> None:
    stream = b"".join(rtde.encode_packet(85, p) for p in payloads)
    bounds = sorted({min(c, len(stream)) for c in cuts} | {0, len(stream)})
    reader = rtde.PacketReader()
    received = []
    for a, b in itertools.pairwise(bounds):
        received.extend(reader.feed(stream[a:b]))
    assert received == [(85, p) for p in payloads]


def test_a_packet_size_below_the_header_is_a_protocol_error() -> None:
    with pytest.raises(rtde.ProtocolError, match="below the 3-byte header"):
        rtde.PacketReader().feed(b"\x00\x02U")


def test_recipe_encodes_values_in_order_and_zeros_what_is_missing() -> None:
    names = ("timestamp", "actual_TCP_pose", "runtime_state", "robot_mode", "joint_mode")
    recipe = rtde.Recipe(1, names, tuple(rtde.VARIABLES[n] for n in names))
    packet = recipe.encode({"timestamp": 1.5, "actual_TCP_pose": [1, 2, 3, 4, 5, 6]})
    ((kind, payload),) = rtde.PacketReader().feed(packet)
    assert kind == rtde.PacketType.DATA_PACKAGE and payload[0] == 1
    decoded = recipe.decode(payload[1:])
    assert decoded["timestamp"] == 1.5
    assert decoded["actual_TCP_pose"] == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert decoded["runtime_state"] == 0 and decoded["joint_mode"] == (0,) * 6


def test_recipe_refuses_a_data_package_of_the_wrong_length() -> None:
    recipe = rtde.Recipe(2, ("input_int_register_0",), ("INT32",))
    with pytest.raises(rtde.ProtocolError, match="has 3 bytes, the recipe needs 4"):
        recipe.decode(b"\x00\x00\x01")


def test_inputs_and_outputs_are_told_apart() -> None:
    assert rtde.is_input("input_int_register_0") and rtde.is_input("standard_digital_output")
    assert not rtde.is_input("standard_analog_input0") and not rtde.is_input("actual_q")
    assert rtde.parse_names(b"a,b,") == ("a", "b")


# ------------------------------------------------------------------ dashboard


def view(**changes: object) -> dashboard.DashboardView:
    base = dashboard.DashboardView("5.11.1.108318", "20235500001", "RUNNING", "NORMAL", True, True)
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_dashboard_stop_stops_a_running_program_and_answers_stopped_without_one() -> None:
    assert dashboard.reply("stop", view()) == ("Stopped", dashboard.DashboardAction.STOP)
    assert dashboard.reply("stop", view(program_running=False)) == ("Stopped", None)


def test_dashboard_unlock_is_refused_until_the_delay_has_passed() -> None:
    text, action = dashboard.reply("unlock protective stop", view(unlock_wait_s=2.0))
    assert text.startswith("Cannot unlock protective stop until 5s") and action is None
    assert dashboard.reply("unlock protective stop", view())[1] is (
        dashboard.DashboardAction.UNLOCK_PROTECTIVE_STOP
    )


def test_dashboard_reports_modes_and_program_state() -> None:
    v = view(robot_mode="POWER_OFF", program_running=False, safety_mode="PROTECTIVE_STOP")
    assert dashboard.reply("robotmode", v)[0] == "Robotmode: POWER_OFF"
    assert dashboard.reply("safetystatus", v)[0] == "Safetystatus: PROTECTIVE_STOP"
    assert dashboard.reply("running", v)[0] == "Program running: false"
    assert dashboard.reply("programState", v)[0] == "STOPPED rtde_control.urp"
    assert dashboard.reply("play", v) == ("Failed to execute: play", None)


# ------------------------------------------------------------------ programs


@pytest.mark.parametrize("offset", [0, 24])
def test_program_offset_is_detected(offset: int) -> None:
    assert script.parse_program(program(offset)) == script.Program("rtde_control", offset)


def test_a_program_that_is_not_ur_rtdes_control_script_is_refused() -> None:
    with pytest.raises(InvalidInput, match="not ur_rtde's control script"):
        script.parse_program("def hello():\n  textmsg(1)\nend\n")
    with pytest.raises(InvalidInput, match="offset 7 is not 0 or 24"):
        script.parse_program(program(7))


def test_a_program_is_complete_at_its_closing_end() -> None:
    text = program(0)
    assert split_program(text[:-5]) == (None, text[:-5])
    assert split_program(text + "def next") == (text, "def next")


# ------------------------------------------------------------------ the state machine


@functools.cache
def lockstep_twin() -> Twin:
    return Twin()


def machine(twin: Twin) -> script.ScriptMachine:
    assert twin.robot.reupload_script()
    scene = twin.params.scene
    return script.ScriptMachine(
        twin.robot,
        script.Program("rtde_control", 0),
        tcp_offset=frames.matrix_to_ur_pose(scene.coil.T_flange_tool),
        payload_kg=1.5,
        ur5e=scene.ur5e,
    )


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from([0, 0, 21, 10]), min_size=1, max_size=12))
def test_handshake_blocking_commands_run_once_and_answer_done_until_cleared(
    commands: list[int],
) -> None:
    """As ur_rtde 1.6.5's main loop: a clear (0) ends "executing" and answers 1 (ready); a
    realtime command answers 1 and leaves "executing" alone; a blocking command runs only when
    not executing, answers 2 (done) and sets executing, so one held in the register (or
    repeated without a clear) runs once."""
    twin = lockstep_twin()
    m = machine(twin)
    assert m.outputs()["output_int_register_0"] == 1
    gains = iter(np.linspace(0.1, 1.9, len(commands)))
    executing, expected_out = False, 1
    for k, cmd in enumerate(commands):
        gain = float(next(gains))
        inputs = {
            "input_int_register_0": cmd,
            "input_double_register_0": gain if cmd == 21 else 0.0,
            "input_double_register_6": 1.0,
        }
        before = twin.robot.gain_scaling
        m.step(inputs, {"input_int_register_0": k})
        assert m.running
        if cmd == 21:
            assert twin.robot.gain_scaling == (before if executing else pytest.approx(gain))
            if not executing:
                expected_out = 2
            executing = True
        else:
            executing = executing and cmd != 0
            expected_out = 1
        assert m.outputs()["output_int_register_0"] == expected_out
        twin.run_periods(1)


def test_watchdog_stops_the_program_when_inputs_stop_arriving() -> None:
    twin = lockstep_twin()
    m = machine(twin)
    m.step({"input_int_register_0": 35, "input_double_register_0": 50.0}, {})
    assert m.running
    for k in range(5):
        m.step({"input_int_register_0": 0}, {"input_int_register_0": k + 1})
        twin.run_periods(1)
    assert m.running
    for _ in range(15):  # 30 ms > 1/50 Hz without an update
        m.step({"input_int_register_0": 0}, {"input_int_register_0": 5})
        twin.run_periods(1)
    assert not m.running and "watchdog" in m.stop_reason


def test_unknown_commands_are_acknowledged_and_unsupported_ones_stop_the_program() -> None:
    twin = lockstep_twin()
    m = machine(twin)
    m.step({"input_int_register_0": 59}, {})  # setGravity: no effect on the twin
    assert m.running and m.outputs()["output_int_register_0"] == 2
    m.step({"input_int_register_0": 0}, {})
    m.step({"input_int_register_0": 9}, {})  # speedJ
    assert not m.running and "speedJ (command 9) is not supported" in m.stop_reason


def test_a_refused_argument_is_a_runtime_error_that_stops_the_program() -> None:
    twin = lockstep_twin()
    m = machine(twin)
    m.step({"input_int_register_0": 20, "input_double_register_0": 3.0}, {})
    assert not m.running and "forceModeSetDamping" in m.stop_reason


def test_the_command_line_refuses_a_bad_address_or_version() -> None:
    assert main(["--host", "not-an-address"]) == 2
    assert main(["--polyscope-version", "5.11"]) == 2
    assert main(["--log-level", "chatty"]) == 2


# ------------------------------------------------------------------ RTDE server, raw sockets

RAW_HOST = "127.0.0.4"


@pytest.fixture(scope="module")
def raw_server() -> Iterator[UREmulator]:
    emulator = UREmulator(EmulatorConfig(host=RAW_HOST, polyscope_version="5.9.4.1031232"))
    emulator.start()
    thread = threading.Thread(target=emulator.serve, daemon=True)
    thread.start()
    yield emulator
    emulator.stop()
    thread.join(timeout=10.0)


class RawClient:
    """An RTDE client over a plain socket that sends every packet one byte at a time."""

    def __init__(self) -> None:
        self.sock = socket.create_connection((RAW_HOST, 30004), timeout=5.0)
        self.reader = rtde.PacketReader()
        self.pending: list[tuple[int, bytes]] = []

    def request(self, kind: int, payload: bytes = b"") -> bytes:
        for byte in rtde.encode_packet(kind, payload):
            self.sock.sendall(bytes([byte]))
        return self.receive(kind)

    def receive(self, kind: int) -> bytes:
        while True:
            for i, (k, p) in enumerate(self.pending):
                if k == kind:
                    del self.pending[i]
                    return p
            self.pending.extend(self.reader.feed(self.sock.recv(65536)))

    def close(self) -> None:
        self.sock.close()


def test_rtde_versions_setup_and_streaming_over_partial_writes(raw_server: UREmulator) -> None:
    client = RawClient()
    try:
        assert client.request(86, struct.pack(">H", 2)) == b"\x01"
        assert struct.unpack(">IIII", client.request(118)) == (5, 9, 4, 1031232)
        reply = client.request(79, struct.pack(">d", 125.0) + b"timestamp,no_such_field")
        assert reply[0] == 0 and reply[1:] == b"DOUBLE,NOT_FOUND"
        names = b"timestamp,actual_TCP_pose,runtime_state"
        reply = client.request(79, struct.pack(">d", 125.0) + names)
        assert reply == b"\x01DOUBLE,VECTOR6D,UINT32"
        assert client.request(83) == b"\x01"
        first = client.receive(85)
        second = client.receive(85)
        recipe = rtde.Recipe(1, tuple(names.decode().split(",")), ("DOUBLE", "VECTOR6D", "UINT32"))
        t1 = recipe.decode(first[1:])["timestamp"]
        t2 = recipe.decode(second[1:])["timestamp"]
        assert isinstance(t1, float) and isinstance(t2, float) and t2 > t1
        assert client.request(80) == b"\x01"
    finally:
        client.close()


def test_an_input_owned_by_another_connection_is_in_use(raw_server: UREmulator) -> None:
    owner, other = RawClient(), RawClient()
    try:
        assert owner.request(73, b"input_double_register_40") == b"\x01DOUBLE"
        assert other.request(73, b"input_double_register_40") == b"\x00IN_USE"
        assert other.request(73, b"actual_q") == b"\x00NOT_FOUND"
        owner.close()
        deadline = time.monotonic() + 10.0
        while other.request(73, b"input_double_register_40")[0] == 0:
            assert time.monotonic() < deadline, "the input was not released on disconnect"
            time.sleep(0.05)
    finally:
        other.close()
