"""The emulator process's tracker over OpenIGTLink, its stylus hand, and its supervisor.

OUR client (control.tracker.openigtlink.OpenIGTLinkTracker on pyigtl) reads the twin's
Polaris frames from an emulator process on 127.0.0.5 (EmulatorProcess); the stylus is held
through sim.ur_emulator.guide.EmulatorStylusGuide. The supervisor tests use 127.0.0.7.
Deadlines are generous; nothing is timed.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import time
from collections.abc import Callable, Iterator
from types import MappingProxyType

import numpy as np
import pytest

from control import frames
from control.errors import InvalidInput
from control.tracker.openigtlink import (
    DEFAULT_DEVICES,
    OpenIGTLinkConfig,
    OpenIGTLinkTracker,
)
from control.tracker.protocol import (
    MISSING_TOOL,
    StylusGuide,
    ToolPose,
    ToolStatus,
    Tracker,
    TrackerFrame,
    stylus_tip_in,
)
from sim import polaris
from sim.twin import Twin, TwinParams
from sim.ur_emulator import dashboard, extensions, igtl
from sim.ur_emulator.extensions import Extension, ExtensionKind
from sim.ur_emulator.guide import (
    EmulatorCommandFailed,
    EmulatorStylusGuide,
    EmulatorUnavailable,
    emulator_command,
)
from sim.ur_emulator.process import EmulatorProcess, EmulatorStartFailed
from sim.ur_emulator.server import EmulatorConfig

HOST, RESTART_HOST = "127.0.0.5", "127.0.0.7"
OCCLUDED_S = tuple((4.0 * k + 2.0, 4.0 * k + 3.5) for k in range(200))
"""The coil marker is occluded 1.5 s of every 4 s of twin time."""


def wait_for(condition: Callable[[], bool], what: str, timeout_s: float = 20.0) -> None:
    """Poll ``condition`` until it holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.01)


def twin_params() -> TwinParams:
    tools = (polaris.ToolSpec("coil", occlusions=OCCLUDED_S), *TwinParams().polaris.tools[1:])
    return TwinParams(polaris=polaris.PolarisParams(tools=tools), seed=3)


@pytest.fixture(scope="module")
def emulator() -> Iterator[EmulatorProcess]:
    with EmulatorProcess(EmulatorConfig(host=HOST, twin=twin_params(), publish_truth=True)) as emu:
        yield emu


@pytest.fixture
def tracker(emulator: EmulatorProcess) -> Iterator[OpenIGTLinkTracker]:
    client = OpenIGTLinkTracker(OpenIGTLinkConfig(host=HOST, assumed_fit_error_m=1e-4))
    yield client
    client.close()


def frame_where(
    tracker: Tracker, condition: Callable[[TrackerFrame], bool], what: str
) -> TrackerFrame:
    found: list[TrackerFrame] = []

    def check() -> bool:
        frame = tracker.latest_frame()
        if frame is not None and condition(frame):
            found.append(frame)
        return bool(found)

    wait_for(check, what)
    return found[0]


def visible(frame: TrackerFrame, *tools: str) -> bool:
    return all(frame.tools[name].status is ToolStatus.OK for name in tools)


# ---------------------------------------------------------------------- messages (no process)


def _frame() -> TrackerFrame:
    pose = frames.make_transform(np.eye(3), np.array([0.1, -0.2, 1.9]))
    tools = {"coil": ToolPose(pose, 1e-4, ToolStatus.OK), "head": MISSING_TOOL}
    tools["stylus"] = ToolPose(pose, 1e-4, ToolStatus.OUT_OF_VOLUME)
    return TrackerFrame(7, 0.5, 0, MappingProxyType(tools))


def test_a_frame_becomes_one_transform_per_visible_tool_in_mm_with_one_timestamp():
    messages = igtl.transform_messages(_frame(), 1.7e9)
    assert [m.device_name for m in messages] == [DEFAULT_DEVICES["coil"], "StylusToTracker"]
    for message in messages:
        assert message.timestamp == 1.7e9
        assert message.header_version == 2
        assert message.metadata == {"TransformStatus": "OK"}
        np.testing.assert_allclose(message.matrix[:3, 3], [100.0, -200.0, 1900.0], atol=1e-3)


def test_a_zero_timestamp_is_refused():
    with pytest.raises(InvalidInput, match="stamp_s must be > 0"):
        igtl.transform_messages(_frame(), 0.0)


def test_an_igtl_port_that_is_a_ur_port_is_refused():
    with pytest.raises(InvalidInput, match="one of the UR ports"):
        EmulatorConfig(host=HOST, igtl_port=30004)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("coilpilot stylus hold nasion", Extension(ExtensionKind.STYLUS_HOLD, point="nasion")),
        ("coilpilot stylus release", Extension(ExtensionKind.STYLUS_RELEASE)),
        ("COILPILOT fault protective-stop", Extension(ExtensionKind.PROTECTIVE_STOP)),
        ("coilpilot fault emergency-stop", Extension(ExtensionKind.EMERGENCY_STOP)),
        (
            "coilpilot fault emergency-stop release",
            Extension(ExtensionKind.EMERGENCY_STOP_RELEASE),
        ),
        ("coilpilot fault drop-rtde", Extension(ExtensionKind.DROP_RTDE)),
        ("coilpilot fault stall 250", Extension(ExtensionKind.STALL, stall_ms=250)),
    ],
)
def test_emulator_commands_parse(line, expected):
    assert extensions.is_extension(line)
    assert extensions.parse(line) == expected


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("coilpilot stylus hold", "needs one point name"),
        ("coilpilot fault stall 0", "whole number of ms in 1..10000"),
        ("coilpilot fault stall 1.5", "whole number of ms"),
        ("coilpilot dance", "unknown emulator command 'dance'; allowed: coilpilot stylus hold"),
    ],
)
def test_a_malformed_emulator_command_is_an_error_reply_naming_what_is_allowed(line, message):
    reply = extensions.parse(line)
    assert isinstance(reply, str)
    assert reply.startswith(extensions.ERROR)
    assert message in reply


def test_ur_commands_are_not_emulator_commands():
    assert not extensions.is_extension("power on")
    assert not extensions.is_extension("")


def test_power_on_is_refused_while_the_emergency_stop_is_pressed():
    view = dashboard.DashboardView(
        "5.11.1.108318", "1", "POWER_OFF", "ROBOT_EMERGENCY_STOP", False, False
    )
    text, action = dashboard.reply("power on", view)
    assert action is None
    assert text.startswith("Failed to execute: power on")


def test_an_emulator_command_must_start_with_coilpilot():
    with pytest.raises(InvalidInput, match="starting with 'coilpilot'"):
        emulator_command(HOST, "power on")


# ---------------------------------------------------------------------- against the process


def test_frames_match_the_twins_true_poses_within_the_tracker_noise(emulator, tracker):
    truth = OpenIGTLinkTracker(
        OpenIGTLinkConfig(host=HOST, devices=dict(igtl.TRUTH_DEVICES), assumed_fit_error_m=0.0)
    )
    try:
        for _ in range(5):
            frame = frame_where(tracker, lambda f: visible(f, "coil", "head"), "coil and head")
            true = frame_where(
                truth, lambda f, n=frame: f.t_tracker_s >= n.t_tracker_s, "a truth frame as new"
            )
            for tool in ("coil", "head"):
                measured, real = frame.tools[tool].T_cam_tool, true.tools[tool].T_cam_tool
                assert np.linalg.norm(measured[:3, 3] - real[:3, 3]) < 1.5e-3
                angle = frames.rotation_angle(real[:3, :3].T @ measured[:3, :3])
                assert angle < math.radians(0.6)
            time.sleep(0.05)
    finally:
        truth.close()
    # Only the simulator-only truth devices, which the console's client is not configured for.
    assert set(tracker.stats().rejected) <= {"unknown_device"}


def test_poses_are_in_the_cameras_volume_in_metres(tracker):
    frame = frame_where(tracker, lambda f: visible(f, "head"), "the head")
    depth = frame.tools["head"].T_cam_tool[2, 3]
    assert 1.0 < depth < 3.0  # metres: the client read mm and the camera is ~2 m away


def test_an_occluded_tool_is_not_sent_and_reads_missing(tracker):
    frame = frame_where(
        tracker,
        lambda f: f.tools["coil"].status is ToolStatus.MISSING and visible(f, "head"),
        "a frame with the coil occluded and the head seen",
    )
    assert not frame.tools["coil"].visible
    frame_where(tracker, lambda f: visible(f, "coil"), "the coil back in view")
    assert set(tracker.stats().rejected) <= {"unknown_device"}


def test_frame_numbers_increase_one_per_tracker_frame(tracker):
    first = frame_where(tracker, lambda f: True, "a frame")
    later = frame_where(tracker, lambda f: f.frame_number >= first.frame_number + 30, "30 more")
    elapsed = later.t_tracker_s - first.t_tracker_s
    assert later.frame_number - first.frame_number == pytest.approx(elapsed * 60.0, abs=2)


def test_the_stylus_guide_is_a_tracker_and_a_stylus_guide(tracker):
    guide = EmulatorStylusGuide(tracker, HOST)
    assert isinstance(guide, Tracker)
    assert isinstance(guide, StylusGuide)
    assert guide.tool_names() == ("coil", "head", "stylus")


def test_the_guided_stylus_tip_is_on_the_landmark_and_gone_after_release(tracker):
    guide = EmulatorStylusGuide(tracker, HOST)
    params = twin_params()
    landmark = Twin(params).landmarks_in_head_marker()["nasion"]
    tip = np.array(params.polaris.tip_stylus_m)
    guide.guide_stylus("nasion")
    try:
        frame = frame_where(tracker, lambda f: visible(f, "stylus", "head"), "the stylus")
        measured = stylus_tip_in(frame, "stylus", "head", tip)
        assert np.linalg.norm(measured - landmark) < 6e-3  # 1 mm RMS FLE + tracker noise
    finally:
        guide.release_stylus()
    frame_where(
        tracker,
        lambda f: f.tools["stylus"].status is ToolStatus.MISSING and visible(f, "head"),
        "the stylus out of view",
    )


def test_an_unknown_point_is_invalid_input_listing_the_names(tracker):
    guide = EmulatorStylusGuide(tracker, HOST)
    with pytest.raises(InvalidInput, match=r"unknown point 'NAS'.*allowed: nasion"):
        guide.guide_stylus("NAS")
    with pytest.raises(InvalidInput, match="one word"):
        guide.guide_stylus("left ear")


def test_an_unknown_emulator_command_is_refused_by_the_process(emulator):
    with pytest.raises(EmulatorCommandFailed, match="unknown emulator command"):
        emulator_command(HOST, "coilpilot fly")


def test_an_unreachable_emulator_is_emulator_unavailable():
    guide = EmulatorStylusGuide(_NullTracker(), "127.0.0.9", timeout_s=2.0)
    with pytest.raises(EmulatorUnavailable, match=r"127\.0\.0\.9:29999 did not answer"):
        guide.release_stylus()


class _NullTracker:
    def tool_names(self) -> tuple[str, ...]:
        return ()

    def latest_frame(self) -> TrackerFrame | None:
        return None

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------- the supervisor


def test_a_second_emulator_on_a_served_address_is_refused(emulator):
    with pytest.raises(EmulatorStartFailed, match=r"already served by another process"):
        EmulatorProcess(EmulatorConfig(host=HOST)).start()


def test_an_emulator_that_cannot_bind_fails_with_its_stderr_tail():
    process = EmulatorProcess(EmulatorConfig(host="192.0.2.1"))  # TEST-NET: not on this host
    with pytest.raises(EmulatorStartFailed, match=r"exited with code 2(.|\n)*cannot start"):
        process.start(timeout_s=60.0)
    assert not process.is_running()


def test_a_killed_emulators_address_can_be_served_again_and_stop_is_clean():
    config = EmulatorConfig(host=RESTART_HOST, igtl_port=18945)
    first = EmulatorProcess(config)
    first.start()
    assert first.ports() == (29999, 30003, 30004, 18945)
    with socket.create_connection((RESTART_HOST, 29999), timeout=5.0) as held:
        held.recv(100)  # a client connected when the emulator dies
        pid = first.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert first.stop() == -signal.SIGKILL
    with EmulatorProcess(config) as second:
        assert second.is_running()
        assert emulator_command(RESTART_HOST, "coilpilot stylus release") == "stylus released"
        code = second.stop()
    assert code == 0
