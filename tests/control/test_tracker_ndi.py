"""The NDI Vega backend with a scripted fake NDITracker (the real one needs a Vega), the
conversion of get_frame() output, and the real sksurgerynditracker's interface.

The fake replays get_frame() results in the library's format (handles, host timestamps, frame
numbers, 4x4 matrices in mm with NaN when missing, quality in mm); tests poll the backend with
a generous deadline instead of sleeping.
"""

from __future__ import annotations

import collections
import inspect
import logging
import math
import pickle
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from support.strategies import transforms

from control.errors import InvalidInput
from control.frames import axis_angle_to_matrix, make_transform
from control.tracker.ndi import (
    NDIConnectionError,
    NDIVegaConfig,
    NDIVegaTracker,
    Rejection,
    check_rom_files,
    convert_ndi_frame,
)
from control.tracker.protocol import ToolStatus, Tracker, TrackerFrame

DEADLINE_S = 10.0
TOOLS = ("coil", "head", "stylus")
HANDLES = {"coil": 10, "head": 11, "stylus": 12}
"""Port handles the fake assigns, in ROM-file order."""

T_MM = {
    "coil": make_transform(axis_angle_to_matrix([1.0, 2.0, 3.0], 0.7), [50.5, -100.25, -1800.0]),
    "head": make_transform(axis_angle_to_matrix([0.2, 1.0, -0.3], 2.1), [-40.0, 60.0, -1950.0]),
    "stylus": make_transform(axis_angle_to_matrix([0.0, 0.0, 1.0], -1.2), [12.0, 3.5, -1700.0]),
}
"""Poses in millimetres, NDI's native frame (volume at negative z)."""
NAN_MM = np.vstack([np.full((3, 4), np.nan), [0.0, 0.0, 0.0, 1.0]])
"""A missing tool as NDITracker reports it (NaN rotation and translation)."""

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


def ndi_output(
    frame_number: float, poses: Mapping[str, np.ndarray | None], quality: Mapping[str, float]
) -> tuple[list[Any], ...]:
    """One get_frame() result: every tool in HANDLES order; None pose -> NaN (missing)."""
    handles, stamps, numbers, tracking, qualities = [], [], [], [], []
    for tool, handle in HANDLES.items():
        pose = poses.get(tool)
        handles.append(handle)
        stamps.append(1.7e9)
        numbers.append(float(frame_number))
        tracking.append(NAN_MM.copy() if pose is None else np.array(pose, dtype=float))
        qualities.append(math.nan if pose is None else quality.get(tool, 0.1))
    return handles, stamps, numbers, tracking, qualities


Script = list[tuple[list[Any], ...] | Exception]


class FakeVega:
    """Stands in for NDITracker: replays a script of get_frame() results or exceptions, then
    repeats the last result (same frame number: no new frame)."""

    def __init__(self, configuration: dict[str, Any], script: Script) -> None:
        self.configuration = configuration
        self.script = collections.deque(script)
        self.last: tuple[list[Any], ...] | None = None
        self.calls: collections.Counter[str] = collections.Counter()
        self.exhausted = threading.Event()

    def get_tool_descriptions(self) -> tuple[list[Any], list[Any]]:
        self.calls["get_tool_descriptions"] += 1
        romfiles = self.configuration["romfiles"]
        return list(HANDLES.values())[: len(romfiles)], list(romfiles)

    def start_tracking(self) -> None:
        self.calls["start_tracking"] += 1

    def stop_tracking(self) -> None:
        self.calls["stop_tracking"] += 1

    def close(self) -> None:
        self.calls["close"] += 1

    def get_frame(self) -> tuple[list[Any], ...]:
        self.calls["get_frame"] += 1
        if self.script:
            item = self.script.popleft()
            if isinstance(item, Exception):
                raise item
            self.last = item
        else:
            self.exhausted.set()
        if self.last is None:
            raise OSError("no frame scripted yet")
        return self.last


class Factory:
    """A tracker_factory: each call builds a FakeVega with the next script."""

    def __init__(self, *scripts: Script) -> None:
        self.scripts = collections.deque(scripts)
        self.made: list[FakeVega] = []

    def __call__(self, configuration: dict[str, Any]) -> FakeVega:
        if not self.scripts:
            raise OSError("no Vega at this address (scripted)")
        fake = FakeVega(configuration, self.scripts.popleft())
        self.made.append(fake)
        return fake


@pytest.fixture
def rom_files(tmp_path: Path) -> dict[str, Path]:
    paths = {}
    for tool in TOOLS:
        path = tmp_path / f"{tool}.rom"
        path.write_bytes(b"NDI tool definition (fake)")
        paths[tool] = path
    return paths


@pytest.fixture
def make_tracker(rom_files) -> Iterator[Callable[..., NDIVegaTracker]]:
    made: list[NDIVegaTracker] = []

    def make(factory: Factory, **changes: Any) -> NDIVegaTracker:
        # Generous ages by default, so that a slow test thread still sees the frames fresh.
        settings = {"max_age_s": 5.0, "reconnect_after_s": 60.0, "retry_interval_s": 0.01}
        config = NDIVegaConfig("192.168.1.20", rom_files, **(settings | changes))
        tracker = NDIVegaTracker(config, tracker_factory=factory)
        made.append(tracker)
        return tracker

    yield make
    for tracker in made:
        tracker.close()


def frame_where(
    tracker: NDIVegaTracker, condition: Callable[[TrackerFrame], bool]
) -> Callable[[], TrackerFrame | None]:
    def probe() -> TrackerFrame | None:
        frame = tracker.latest_frame()
        return frame if frame is not None and condition(frame) else None

    return probe


def numbered(tracker: NDIVegaTracker, number: int) -> Callable[[], TrackerFrame | None]:
    return frame_where(tracker, lambda f: f.frame_number == number)


ALL_VISIBLE = {tool: T_MM[tool] for tool in TOOLS}


def test_poses_and_quality_are_converted_from_mm_to_metres(make_tracker):
    quality = {"coil": 0.12, "head": 0.31, "stylus": 0.05}
    tracker = make_tracker(Factory([ndi_output(5000, ALL_VISIBLE, quality)]))
    frame = wait_for("frame 5000", numbered(tracker, 5000))
    for tool in TOOLS:
        pose = frame.tool(tool)
        assert pose.status is ToolStatus.OK
        np.testing.assert_allclose(pose.T_cam_tool[:3, :3], T_MM[tool][:3, :3], atol=1e-12)
        np.testing.assert_allclose(pose.T_cam_tool[:3, 3], T_MM[tool][:3, 3] * 1e-3, atol=1e-12)
        assert pose.fit_error_m == pytest.approx(quality[tool] * 1e-3)
    assert frame.t_tracker_s == pytest.approx(5000 / 60.0)


def test_the_trackers_frame_numbers_are_passed_through_and_repeats_dropped(make_tracker):
    script: Script = [ndi_output(n, ALL_VISIBLE, {}) for n in (700, 700, 701, 703, 703)]
    factory = Factory(script)
    tracker = make_tracker(factory)
    wait_for("the script to be replayed", factory.made[0].exhausted.is_set)
    assert tracker.latest_frame().frame_number == 703
    assert tracker.stats().frames == 3  # 700, 701, 703: repeats are not new frames


def test_a_nan_pose_is_missing_with_nan_fit_error(make_tracker):
    poses = {"coil": T_MM["coil"], "head": None, "stylus": T_MM["stylus"]}
    tracker = make_tracker(Factory([ndi_output(1, poses, {})]))
    frame = wait_for("frame 1", numbered(tracker, 1))
    head = frame.tool("head")
    assert head.status is ToolStatus.MISSING
    assert np.all(np.isnan(head.T_cam_tool))
    assert math.isnan(head.fit_error_m)
    assert frame.tool("coil").visible and frame.tool("stylus").visible
    assert tracker.stats().rejected == {}  # not seen is not a rejection


def test_a_visible_tool_is_never_reported_out_of_volume(make_tracker):
    far = make_transform(np.eye(3), [3000.0, 3000.0, -6000.0])  # far outside any volume
    tracker = make_tracker(Factory([ndi_output(1, {"coil": far}, {})]))
    frame = wait_for("frame 1", numbered(tracker, 1))
    assert frame.tool("coil").status is ToolStatus.OK  # no port status bits: never guessed


@pytest.mark.parametrize(
    ("matrix", "quality", "reason"),
    [
        (np.diag([1.1, 1.0, 1.0, 1.0]), 0.1, Rejection.NOT_RIGID),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), 0.1, Rejection.NOT_RIGID),
        (np.eye(3), 0.1, Rejection.BAD_SHAPE),
        (T_MM["head"], math.nan, Rejection.BAD_QUALITY),
        (T_MM["head"], -0.1, Rejection.BAD_QUALITY),
    ],
    ids=["scaled", "reflection", "3x3", "nan-quality", "negative-quality"],
)
def test_a_bad_tool_entry_is_missing_counted_and_logged(
    make_tracker, caplog, matrix, quality, reason
):
    caplog.set_level(logging.INFO, logger="control.tracker.ndi")
    bad = ndi_output(1, ALL_VISIBLE, {})
    bad[3][1], bad[4][1] = matrix, quality  # the head entry
    good = ndi_output(2, ALL_VISIBLE, {})
    tracker = make_tracker(Factory([bad, good]))
    wait_for("frame 2", numbered(tracker, 2))
    assert tracker.stats().rejected == {reason.value: 1}
    messages = [r.getMessage() for r in caplog.records]
    assert any("'head' rejected from frame 1" in m and reason.value in m for m in messages)
    assert any("'head' accepted again from frame 2" in m for m in messages)


def test_the_first_bad_frame_is_missing_while_others_stay_visible(make_tracker):
    bad = ndi_output(1, ALL_VISIBLE, {})
    bad[3][1] = np.diag([1.1, 1.0, 1.0, 1.0])
    tracker = make_tracker(Factory([bad]))
    frame = wait_for("frame 1", numbered(tracker, 1))
    assert frame.tool("head").status is ToolStatus.MISSING
    assert frame.tool("coil").visible and frame.tool("stylus").visible


def test_an_exception_in_get_frame_disconnects_logs_and_reconnects(make_tracker, caplog):
    caplog.set_level(logging.INFO, logger="control.tracker.ndi")
    first: Script = [ndi_output(10, ALL_VISIBLE, {}), OSError("network unreachable")]
    second: Script = [ndi_output(12, ALL_VISIBLE, {})]
    factory = Factory(first, [], second)  # the middle device fails its first get_frame
    tracker = make_tracker(factory, retry_interval_s=0.05)
    frame = wait_for("frame 12 after the reconnection", numbered(tracker, 12))
    assert frame.tool("head").visible
    stats = tracker.stats()
    assert stats.errors >= 1 and stats.reconnects >= 1
    assert factory.made[0].calls["close"] == 1  # the failed device was released
    assert "network unreachable" in caplog.text
    assert any(r.levelno == logging.ERROR and r.exc_info for r in caplog.records)


def test_while_disconnected_the_last_frame_is_reissued_all_missing(make_tracker):
    factory = Factory([ndi_output(10, ALL_VISIBLE, {}), OSError("cable pulled")])
    tracker = make_tracker(factory, retry_interval_s=0.05)
    wait_for("the failure", lambda: tracker.stats().errors >= 1)
    frame = tracker.latest_frame()
    assert not tracker.connected
    assert frame.frame_number == 10
    assert all(pose.status is ToolStatus.MISSING for pose in frame.tools.values())


def test_a_frame_number_that_stops_advancing_counts_as_a_lost_link(make_tracker):
    factory = Factory([ndi_output(10, ALL_VISIBLE, {})], [ndi_output(11, ALL_VISIBLE, {})])
    tracker = make_tracker(factory, max_age_s=0.1, reconnect_after_s=0.2, retry_interval_s=0.05)
    wait_for("frame 11 after the reconnection", numbered(tracker, 11))
    assert tracker.stats().errors >= 1
    assert factory.made[0].calls["close"] == 1


def test_all_tools_go_missing_when_no_new_frame_arrives_for_max_age(make_tracker):
    factory = Factory([ndi_output(10, ALL_VISIBLE, {})])
    tracker = make_tracker(factory, max_age_s=0.5)
    seen = wait_for("frame 10", frame_where(tracker, lambda f: f.tool("head").visible))
    blank = wait_for(
        "every tool MISSING", frame_where(tracker, lambda f: not f.tool("head").visible)
    )
    assert blank.frame_number == seen.frame_number
    assert all(pose.status is ToolStatus.MISSING for pose in blank.tools.values())


def test_missing_rom_files_are_named_at_connect(rom_files, tmp_path):
    rom_files["head"] = tmp_path / "absent.rom"
    rom_files["stylus"] = tmp_path  # a directory
    config = NDIVegaConfig("vega.local", rom_files)  # the config itself does not check
    factory = Factory([])
    with pytest.raises(InvalidInput, match=r"'head'.*absent\.rom.*'stylus'"):
        NDIVegaTracker(config, tracker_factory=factory)
    assert factory.made == []


def test_a_connection_failure_raises_a_typed_error_with_the_address(rom_files):
    config = NDIVegaConfig("192.168.1.20", rom_files)
    with pytest.raises(NDIConnectionError, match=r"192\.168\.1\.20:8765.*no Vega"):
        NDIVegaTracker(config, tracker_factory=Factory())


def test_a_rom_file_without_a_port_handle_fails_to_connect(rom_files):
    class Partial(FakeVega):
        def get_tool_descriptions(self) -> tuple[list[Any], list[Any]]:
            return [10, 11], list(self.configuration["romfiles"])[:2]

    made: list[FakeVega] = []

    def factory(configuration: dict[str, Any]) -> FakeVega:
        made.append(Partial(configuration, []))
        return made[-1]

    with pytest.raises(NDIConnectionError, match="stylus"):
        NDIVegaTracker(NDIVegaConfig("vega.local", rom_files), tracker_factory=factory)
    assert made[0].calls["close"] == 1


def test_the_tracker_is_configured_for_a_vega_without_smoothing(make_tracker, rom_files):
    factory = Factory([ndi_output(1, ALL_VISIBLE, {})])
    make_tracker(factory, port=8766)
    configuration = factory.made[0].configuration
    assert configuration == {
        "tracker type": "vega",
        "ip address": "192.168.1.20",
        "port": 8766,
        "romfiles": [str(rom_files[tool]) for tool in TOOLS],
        "use quaternions": False,
        "smoothing buffer": 1,
    }
    assert factory.made[0].calls["start_tracking"] == 1


def test_close_twice_is_safe_joins_the_poller_and_releases_the_device(make_tracker):
    factory = Factory([ndi_output(1, ALL_VISIBLE, {})])
    tracker = make_tracker(factory)
    wait_for("frame 1", numbered(tracker, 1))
    tracker.close()
    tracker.close()
    assert [t for t in threading.enumerate() if t.name == "ndi-poller"] == []
    assert factory.made[0].calls["stop_tracking"] == 1
    assert factory.made[0].calls["close"] == 1
    assert not tracker.connected


def test_it_is_a_tracker_with_the_configured_tool_names(make_tracker):
    tracker = make_tracker(Factory([ndi_output(1, ALL_VISIBLE, {})]))
    assert isinstance(tracker, Tracker)
    assert tracker.tool_names() == TOOLS


@given(
    T_cam_tool=transforms(
        st.builds(np.array, st.lists(st.floats(-2.5, 2.5), min_size=3, max_size=3))
    ),
    quality_mm=st.floats(0.0, 5.0),
    frame_number=st.integers(0, 2**40),
)
def test_conversion_divides_translation_and_quality_by_1000_and_keeps_rotation(
    T_cam_tool, quality_mm, frame_number
):
    T_mm = T_cam_tool.copy()
    T_mm[:3, 3] *= 1e3
    output = ([7], [0.0], [float(frame_number)], [T_mm], [quality_mm])
    frame, rejected = convert_ndi_frame(
        output, {7: "coil"}, frame_rate_hz=60.0, rotation_tolerance=1e-5, t_received_ns=3
    )
    pose = frame.tool("coil")
    assert rejected == {}
    assert pose.status is ToolStatus.OK
    np.testing.assert_allclose(pose.T_cam_tool, T_cam_tool, atol=1e-9)
    assert pose.fit_error_m == pytest.approx(quality_mm * 1e-3)
    assert (frame.frame_number, frame.t_received_ns) == (frame_number, 3)
    assert frame.t_tracker_s == frame_number / 60.0


@given(
    index=st.tuples(st.integers(0, 2), st.integers(0, 3)),
    value=st.sampled_from([math.nan, math.inf]),
)
def test_conversion_makes_a_pose_with_any_non_finite_entry_missing(index, value):
    T_mm = T_MM["coil"].copy()
    T_mm[index] = value
    frame, rejected = convert_ndi_frame(
        ([7], [0.0], [1.0], [T_mm], [0.1]),
        {7: "coil"},
        frame_rate_hz=60.0,
        rotation_tolerance=1e-5,
        t_received_ns=0,
    )
    assert frame.tool("coil").status is ToolStatus.MISSING
    assert rejected == {}


def test_conversion_ignores_unconfigured_handles_and_marks_unreported_tools():
    output = ([7, 99], [0.0, 0.0], [4.0, 4.0], [T_MM["coil"], T_MM["head"]], [0.1, 0.1])
    frame, rejected = convert_ndi_frame(
        output, {7: "coil", 8: "head"}, frame_rate_hz=60.0, rotation_tolerance=1e-5, t_received_ns=0
    )
    assert set(frame.tools) == {"coil", "head"}
    assert frame.tool("head").status is ToolStatus.MISSING
    assert rejected == {"head": Rejection.NOT_REPORTED}


@pytest.mark.parametrize(
    "output",
    [
        ([7], [0.0], [1.0], [np.eye(4)]),  # four lists
        ([7], [0.0], [1.0, 2.0], [np.eye(4)], [0.1]),  # lengths differ
        ([7], [0.0], [1.5], [np.eye(4)], [0.1]),  # fractional frame number
        ([7], [0.0], [math.nan], [np.eye(4)], [0.1]),
        ([7], [0.0], [-1.0], [np.eye(4)], [0.1]),
    ],
    ids=["four-lists", "lengths", "fraction", "nan-number", "negative-number"],
)
def test_conversion_rejects_output_it_cannot_read(output: Sequence[Any]):
    with pytest.raises(InvalidInput, match="get_frame"):
        convert_ndi_frame(
            output, {7: "coil"}, frame_rate_hz=60.0, rotation_tolerance=1e-5, t_received_ns=0
        )


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"host": " "}, "host"),
        ({"port": 0}, "port"),
        ({"port": 8765.0}, "port"),
        ({"rom_files": {}}, "rom_files"),
        ({"rom_files": {"coil": "a.rom", "head": "a.rom"}}, "own ROM"),
        ({"rom_files": {"coil": ""}}, "non-empty path"),
        ({"rom_files": {"": "a.rom"}}, "tool names"),
        ({"poll_rate_hz": 0.0}, "poll_rate_hz"),
        ({"max_age_s": 0.01}, "frame period"),
        ({"reconnect_after_s": 0.05}, "reconnect_after_s"),
        ({"retry_interval_s": 0.0}, "retry_interval_s"),
        ({"rotation_tolerance": 0.1}, "rotation_tolerance"),
    ],
)
def test_invalid_configuration_is_rejected_with_its_name(changes, message):
    values = {"host": "vega.local", "rom_files": {"coil": "coil.rom"}} | changes
    with pytest.raises(InvalidInput, match=message):
        NDIVegaConfig(**values)


def test_the_configuration_is_picklable_and_keeps_paths_as_strings(rom_files):
    config = NDIVegaConfig("vega.local", rom_files)
    assert all(isinstance(path, str) for path in config.rom_files.values())
    assert pickle.loads(pickle.dumps(config)) == config
    check_rom_files(config)


def test_the_real_nditracker_has_the_methods_this_backend_calls(rom_files):
    from sksurgerynditracker.nditracker import NDITracker

    for name in ("start_tracking", "stop_tracking", "get_frame", "get_tool_descriptions", "close"):
        assert callable(getattr(NDITracker, name)), name
    assert list(inspect.signature(NDITracker).parameters) == ["configuration"]


def test_the_real_nditracker_output_converts_in_its_dummy_mode(rom_files):
    """sksurgerynditracker's "dummy" tracker runs its real get_frame() formatting (one tool,
    port handle None, frame number 0, NaN pose): the conversion reads it as MISSING."""
    from sksurgerynditracker.nditracker import NDITracker

    configuration = NDIVegaConfig("vega.local", {"coil": rom_files["coil"]}).tracker_configuration()
    dummy = NDITracker(configuration | {"tracker type": "dummy"})
    handles, descriptions = dummy.get_tool_descriptions()
    assert descriptions == [str(rom_files["coil"])]
    frame, rejected = convert_ndi_frame(
        dummy.get_frame(),
        {handles[0]: "coil"},
        frame_rate_hz=60.0,
        rotation_tolerance=1e-5,
        t_received_ns=0,
    )
    assert frame.frame_number == 0
    assert frame.tool("coil").status is ToolStatus.MISSING
    assert rejected == {}
