"""The OpenIGTLink backend against a real pyigtl OpenIGTLinkServer peer on 127.0.0.1.

Every test polls with a generous deadline (no fixed sleeps); the server sends TRANSFORM
messages in millimetres as PLUS does, with explicit timestamps (the peer's clock).
"""

from __future__ import annotations

import logging
import math
import pickle
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

import numpy as np
import pyigtl
import pytest

from control.errors import InvalidInput
from control.frames import axis_angle_to_matrix, make_transform
from control.tracker.openigtlink import (
    DEFAULT_DEVICES,
    OpenIGTLinkConfig,
    OpenIGTLinkTracker,
    Rejection,
)
from control.tracker.protocol import ToolStatus, Tracker, TrackerFrame

DEADLINE_S = 10.0
T0 = 1_700_000_000.0
"""A peer timestamp [s] (seconds since 1970, as PLUS and Slicer send)."""
PERIOD = 1.0 / 60.0

T_MM = {
    "head": make_transform(axis_angle_to_matrix([0.2, 1.0, -0.3], 2.1), [-40.0, 60.0, -1950.0]),
    "coil": make_transform(axis_angle_to_matrix([1.0, 2.0, 3.0], 0.7), [50.5, -100.25, -1800.0]),
    "stylus": make_transform(axis_angle_to_matrix([0.0, 0.0, 1.0], -1.2), [12.0, 3.5, -1700.0]),
}
"""Poses in millimetres as the peer sends them."""

Value = TypeVar("Value")


def wait_for(what: str, probe: Callable[[], Value | None]) -> Value:
    """Poll ``probe`` until it returns something truthy, or fail after DEADLINE_S."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError(f"timed out after {DEADLINE_S} s waiting for {what}")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
    return port


class Peer:
    """A pyigtl server on loopback; restores the signal handlers pyigtl installs."""

    def __init__(self, port: int) -> None:
        self.port = port
        self._handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        self.server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)

    def wait_connected(self) -> None:
        wait_for("the client to connect", self.server.is_connected)

    def send(self, message: pyigtl.MessageBase) -> None:
        self.wait_connected()
        self.server.send_message(message, wait=True)

    def transform(self, device: str, matrix: np.ndarray, stamp: float, **metadata: str) -> None:
        message = pyigtl.TransformMessage(matrix, timestamp=stamp, device_name=device)
        if metadata:
            message.header_version = 2
            message.metadata = dict(metadata)
        self.send(message)

    def tools(self, stamp: float, names=("head", "coil", "stylus")) -> None:
        """One tracker frame as PlusServer sends it: the tools' transforms back to back."""
        self.wait_connected()
        for name in names:
            message = pyigtl.TransformMessage(
                T_MM[name], timestamp=stamp, device_name=DEFAULT_DEVICES[name]
            )
            self.server.send_message(message, wait=name == names[-1])

    def stop(self) -> None:
        if self._handlers:
            self.server.stop()
            for sig, handler in self._handlers.items():
                signal.signal(sig, handler)
            self._handlers = {}


@pytest.fixture
def peer() -> Iterator[Peer]:
    server = Peer(free_port())
    yield server
    server.stop()


@pytest.fixture
def make_tracker(peer: Peer) -> Iterator[Callable[..., OpenIGTLinkTracker]]:
    made: list[OpenIGTLinkTracker] = []

    def make(**changes: object) -> OpenIGTLinkTracker:
        # Generous ages by default, so that a slow test thread still sees the frames fresh.
        settings = {"max_age_s": 5.0, "reconnect_after_s": 10.0} | changes
        config = OpenIGTLinkConfig(port=peer.port, **settings)  # type: ignore[arg-type]
        tracker = OpenIGTLinkTracker(config)
        made.append(tracker)
        return tracker

    yield make
    for tracker in made:
        tracker.close()


def frame_where(
    tracker: OpenIGTLinkTracker, condition: Callable[[TrackerFrame], bool]
) -> Callable[[], TrackerFrame | None]:
    """Probe: the latest frame once ``condition`` holds for it."""

    def probe() -> TrackerFrame | None:
        frame = tracker.latest_frame()
        return frame if frame is not None and condition(frame) else None

    return probe


def frame_at(tracker: OpenIGTLinkTracker, stamp: float) -> Callable[[], TrackerFrame | None]:
    """Probe: the latest frame once its tracker time is ``stamp``."""
    return frame_where(tracker, lambda frame: frame.t_tracker_s == stamp)


def rejected(tracker: OpenIGTLinkTracker, reason: Rejection) -> int:
    return tracker.stats().rejected.get(reason.value, 0)


def test_poses_arrive_in_metres_equal_to_what_was_sent(peer, make_tracker):
    tracker = make_tracker()
    peer.tools(T0)

    def all_three():
        frame = tracker.latest_frame()
        ok = frame is not None and all(frame.tool(n).visible for n in T_MM)
        return frame if ok else None

    frame = wait_for("a frame with all three tools", all_three)
    for name, T_mm in T_MM.items():
        pose = frame.tool(name)
        assert pose.status is ToolStatus.OK
        np.testing.assert_allclose(pose.T_cam_tool[:3, :3], T_mm[:3, :3], atol=1e-6)
        np.testing.assert_allclose(pose.T_cam_tool[:3, 3], T_mm[:3, 3] * 1e-3, atol=1e-7)
        np.testing.assert_array_equal(pose.T_cam_tool[3], [0.0, 0.0, 0.0, 1.0])
        assert pose.fit_error_m == 0.0
    assert frame.t_tracker_s == T0
    assert 0 < frame.t_received_ns <= time.monotonic_ns()


def test_translations_already_in_metres_are_not_scaled(peer, make_tracker):
    tracker = make_tracker(units="m")
    T_m = make_transform(np.eye(3), [0.1, -0.2, -1.5])
    peer.transform("HeadToTracker", T_m, T0)
    frame = wait_for("the head frame", frame_at(tracker, T0))
    np.testing.assert_allclose(frame.tool("head").T_cam_tool, T_m, atol=1e-7)


def test_frame_numbers_increase_by_one_per_new_timestamp(peer, make_tracker):
    tracker = make_tracker()
    numbers = []
    for k in range(4):
        stamp = T0 + k * PERIOD
        peer.tools(stamp, names=("head",))
        numbers.append(wait_for(f"frame {k}", frame_at(tracker, stamp)).frame_number)
    assert numbers == [0, 1, 2, 3]


def test_a_tool_not_sent_is_missing_with_a_nan_pose(peer, make_tracker):
    tracker = make_tracker()
    peer.tools(T0, names=("head", "coil"))
    frame = wait_for("head and coil", frame_at(tracker, T0))
    assert frame.tool("head").visible and frame.tool("coil").visible
    stylus = frame.tool("stylus")
    assert stylus.status is ToolStatus.MISSING
    assert np.all(np.isnan(stylus.T_cam_tool))
    assert math.isnan(stylus.fit_error_m)
    assert set(frame.tools) == {"coil", "head", "stylus"}


def test_a_late_transform_of_the_same_timestamp_completes_the_frame(peer, make_tracker):
    tracker = make_tracker()
    peer.tools(T0, names=("head",))
    first = wait_for("the head", frame_at(tracker, T0))
    assert not first.tool("coil").visible
    peer.tools(T0, names=("coil",))
    frame = wait_for("the coil", frame_where(tracker, lambda f: f.tool("coil").visible))
    assert (frame.frame_number, frame.t_tracker_s) == (first.frame_number, T0)
    assert frame.t_received_ns == first.t_received_ns
    assert frame.tool("head").visible


def test_latest_frame_is_none_before_the_first_message(peer, make_tracker):
    tracker = make_tracker()
    peer.wait_connected()
    assert tracker.latest_frame() is None


def test_a_tool_older_than_max_age_by_timestamp_is_missing(peer, make_tracker):
    tracker = make_tracker(max_age_s=1.0)
    peer.tools(T0, names=("head", "coil"))
    wait_for("the coil", frame_where(tracker, lambda f: f.tool("coil").visible))
    later = T0 + 1.0 + PERIOD  # the coil's message is now older than max_age_s
    peer.tools(later, names=("head",))
    frame = wait_for("the later head frame", frame_at(tracker, later))
    assert frame.tool("head").visible
    assert frame.tool("coil").status is ToolStatus.MISSING


def test_a_tool_exactly_max_age_old_is_still_used(peer, make_tracker):
    tracker = make_tracker(max_age_s=1.0)
    peer.tools(T0, names=("head", "coil"))
    wait_for("the coil", frame_where(tracker, lambda f: f.tool("coil").visible))
    peer.tools(T0 + 1.0, names=("head",))
    frame = wait_for("the later head frame", frame_at(tracker, T0 + 1.0))
    assert frame.tool("coil").visible


def test_all_tools_go_missing_when_the_peer_stops_sending(peer, make_tracker):
    tracker = make_tracker(max_age_s=0.5)
    peer.tools(T0)
    seen = wait_for("all tools", frame_where(tracker, lambda f: f.tool("stylus").visible))
    blank = wait_for(
        "every tool MISSING",
        frame_where(tracker, lambda f: not any(p.visible for p in f.tools.values())),
    )
    assert blank.frame_number == seen.frame_number
    assert blank.t_tracker_s == seen.t_tracker_s
    assert all(np.all(np.isnan(p.T_cam_tool)) for p in blank.tools.values())


@pytest.mark.parametrize(
    ("matrix", "reason"),
    [
        (np.diag([1.1, 1.0, 1.0, 1.0]), Rejection.NOT_RIGID),
        (
            np.array([[1.0, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
            Rejection.NOT_RIGID,
        ),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), Rejection.NOT_RIGID),
        (np.full((4, 4), np.nan), Rejection.NOT_FINITE),
        (make_transform(np.eye(3), [np.inf, 0.0, 0.0]), Rejection.NOT_FINITE),
    ],
    ids=["scaled", "sheared", "reflection", "nan", "inf"],
)
def test_a_bad_matrix_from_the_peer_makes_the_tool_missing_and_is_counted(
    peer, make_tracker, matrix, reason
):
    tracker = make_tracker()
    peer.tools(T0, names=("head", "coil"))
    wait_for("the coil", frame_where(tracker, lambda f: f.tool("coil").visible))
    peer.transform("HeadToTracker", matrix, T0 + PERIOD)
    frame = wait_for("the bad head frame", frame_at(tracker, T0 + PERIOD))
    assert frame.tool("head").status is ToolStatus.MISSING
    assert np.all(np.isnan(frame.tool("head").T_cam_tool))
    assert frame.tool("coil").visible
    assert rejected(tracker, reason) == 1
    peer.tools(T0 + 2 * PERIOD, names=("head",))  # the receiver survived: the next one is used
    assert wait_for("the good head frame", frame_at(tracker, T0 + 2 * PERIOD)).tool("head").visible


def test_a_peer_status_other_than_ok_makes_the_tool_missing(peer, make_tracker):
    tracker = make_tracker()
    peer.transform("HeadToTracker", T_MM["head"], T0, TransformStatus="OK")
    assert wait_for("the head", frame_at(tracker, T0)).tool("head").visible
    peer.transform("HeadToTracker", np.eye(4), T0 + PERIOD, TransformStatus="TOOL_MISSING")
    frame = wait_for("the invalid head", frame_at(tracker, T0 + PERIOD))
    assert frame.tool("head").status is ToolStatus.MISSING
    assert rejected(tracker, Rejection.PEER_INVALID) == 1


def test_unknown_devices_are_ignored(peer, make_tracker):
    tracker = make_tracker()
    peer.tools(T0, names=("head",))
    before = wait_for("the head", frame_at(tracker, T0))
    peer.transform("NeedleToTracker", T_MM["coil"], T0 + PERIOD)
    wait_for("the rejection", lambda: rejected(tracker, Rejection.UNKNOWN_DEVICE) == 1)
    frame = tracker.latest_frame()
    assert frame.frame_number == before.frame_number
    assert set(frame.tools) == {"coil", "head", "stylus"}


def test_a_message_of_another_type_leaves_the_tool_unchanged(peer, make_tracker):
    tracker = make_tracker()
    peer.tools(T0, names=("head",))
    before = wait_for("the head", frame_at(tracker, T0))
    peer.send(pyigtl.StringMessage("hello", timestamp=T0 + PERIOD, device_name="HeadToTracker"))
    wait_for("the rejection", lambda: rejected(tracker, Rejection.WRONG_TYPE) == 1)
    frame = tracker.latest_frame()
    assert frame.frame_number == before.frame_number
    np.testing.assert_array_equal(frame.tool("head").T_cam_tool, before.tool("head").T_cam_tool)


def test_a_zero_timestamp_or_a_repeat_is_ignored(peer, make_tracker):
    tracker = make_tracker()
    peer.tools(T0, names=("head",))
    first = wait_for("the head", frame_at(tracker, T0))
    peer.transform("HeadToTracker", T_MM["head"], 0.0)
    wait_for("no timestamp", lambda: rejected(tracker, Rejection.NO_TIMESTAMP) == 1)
    peer.transform("HeadToTracker", T_MM["head"], T0)
    wait_for("the repeat", lambda: rejected(tracker, Rejection.NOT_NEWER) == 1)
    assert tracker.latest_frame().frame_number == first.frame_number


def test_a_restarted_peer_clock_resets_the_tool_states(peer, make_tracker, caplog):
    tracker = make_tracker()
    peer.tools(T0, names=("head", "coil"))
    wait_for("the coil", frame_where(tracker, lambda f: f.tool("coil").visible))
    caplog.set_level(logging.WARNING, logger="control.tracker.openigtlink")
    peer.tools(100.0, names=("head",))
    frame = wait_for("the head on the new clock", frame_at(tracker, 100.0))
    assert frame.tool("head").visible
    assert frame.tool("coil").status is ToolStatus.MISSING  # its state was on the old clock
    assert frame.frame_number == 1
    assert "clock restarted" in caplog.text


def test_rejections_are_logged_at_most_once_per_interval(peer, make_tracker, caplog):
    tracker = make_tracker()
    caplog.set_level(logging.WARNING, logger="control.tracker.openigtlink")
    for k in range(3):
        peer.transform("HeadToTracker", np.full((4, 4), np.nan), T0 + k * PERIOD)
        wait_for(f"rejection {k}", lambda k=k: rejected(tracker, Rejection.NOT_FINITE) == k + 1)
    lines = [r for r in caplog.records if "not a finite 4x4" in r.getMessage()]
    assert len(lines) == 1
    assert "'head'" in lines[0].getMessage()


def test_it_reconnects_when_the_server_restarts(peer, make_tracker):
    tracker = make_tracker(max_age_s=0.5, reconnect_after_s=1.0)
    peer.tools(T0, names=("head",))
    wait_for("the head", frame_at(tracker, T0))
    peer.stop()  # a clean close: pyigtl's client keeps its dead socket
    restarted = Peer(peer.port)
    try:
        restarted.tools(T0 + PERIOD, names=("head",))
        frame = wait_for("the head from the new server", frame_at(tracker, T0 + PERIOD))
        assert frame.tool("head").visible
        assert frame.frame_number == 1
        assert tracker.stats().reconnects == 1
    finally:
        tracker.close()
        restarted.stop()


def test_it_is_a_tracker_with_the_configured_tool_names(make_tracker):
    tracker = make_tracker(devices={"head": "HeadToTracker", "coil": "CoilToTracker"})
    assert isinstance(tracker, Tracker)
    assert tracker.tool_names() == ("head", "coil")


def test_close_twice_is_safe_and_joins_the_receiver(peer, make_tracker):
    tracker = make_tracker()
    peer.wait_connected()
    tracker.close()
    tracker.close()
    alive = [t for t in threading.enumerate() if t.name == "openigtlink-receiver"]
    assert alive == []
    assert not tracker.connected


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"host": ""}, "host"),
        ({"port": 0}, "port"),
        ({"port": 65536}, "port"),
        ({"port": True}, "port"),
        ({"devices": {}}, "devices"),
        ({"devices": {"head": "H", "coil": "H"}}, "shared"),
        ({"devices": {"head": "X" * 21}}, "1-20"),
        ({"devices": {"head": " Head"}}, "spaces"),
        ({"units": "cm"}, "units"),
        ({"max_age_s": 0.01}, "frame period"),
        ({"reconnect_after_s": 0.05}, "reconnect_after_s"),
        ({"assumed_fit_error_m": -1e-4}, "assumed_fit_error_m"),
        ({"rotation_tolerance": 0.0}, "rotation_tolerance"),
        ({"rate_hz": math.nan}, "rate_hz"),
    ],
)
def test_invalid_configuration_is_rejected_with_its_name(changes, message):
    with pytest.raises(InvalidInput, match=message):
        OpenIGTLinkConfig(**changes)


def test_the_configuration_is_picklable_and_keeps_its_own_copy():
    devices = {"head": "HeadToTracker"}
    config = OpenIGTLinkConfig(devices=devices, max_age_s="0.2")  # type: ignore[arg-type]
    devices["coil"] = "CoilToTracker"
    assert dict(config.devices) == {"head": "HeadToTracker"}
    assert config.max_age_s == 0.2
    assert pickle.loads(pickle.dumps(config)) == config
