"""Backend selection: the --robot and --tracker forms, and what is refused with what message."""

from __future__ import annotations

import pickle

import pytest

from control.errors import InvalidInput
from control.realtime import Preemption
from server import backends
from sim.faults import TwinFaults
from sim.twin import TwinParams


@pytest.mark.parametrize(
    ("text", "kind", "host"),
    [
        ("auto", "auto", None),
        ("twin", "twin", None),
        ("ur-emulator", "ur-emulator", "127.0.0.2"),
        ("ur-emulator:127.0.0.9", "ur-emulator", "127.0.0.9"),
        ("ur:192.168.1.10", "ur", "192.168.1.10"),
        ("ur:ur5e.lab", "ur", "ur5e.lab"),
    ],
)
def test_robot_forms(text, kind, host):
    choice = backends.parse_robot(text)
    assert (choice.kind, choice.host) == (kind, host)
    assert backends.parse_robot(choice.text) == choice  # the text selects the same choice


@pytest.mark.parametrize(
    ("model", "robot"), [("rt", "ur-emulator"), ("full", "ur-emulator"), ("none", "twin")]
)
def test_auto_takes_the_ur_rtde_path_only_where_the_kernel_can_hold_the_loop(model, robot):
    kernel = Preemption(model, "a test", dynamic=True)
    chosen, why = backends.resolve_robot(backends.parse_robot("auto"), kernel)
    assert chosen.text == robot and why.startswith(f"robot auto -> {robot}"), why
    if robot == "twin":
        assert "cannot hold the 2 ms loop" in why and "--robot ur-emulator" in why
    configured = backends.parse_robot("ur-emulator:127.0.0.9")
    assert backends.resolve_robot(configured, kernel) == (
        configured,
        "robot ur-emulator:127.0.0.9 (configured)",
    )
    with pytest.raises(InvalidInput, match="robot auto must be resolved first"):
        backends.BackendSpec(robot=backends.parse_robot("auto"))


@pytest.mark.parametrize("text", ["", "ur", "ur:", "UR:1.2.3.4", "robot", "ur:bad host", "ur:-x"])
def test_bad_robot_forms_list_what_is_allowed(text):
    with pytest.raises(InvalidInput, match=r"ur-emulator, .*twin or ur:<host>|not a host name"):
        backends.parse_robot(text)


@pytest.mark.parametrize("text", ["ur-emulator:", "ur-emulator:10.0.0.2", "ur-emulator:localhost"])
def test_the_emulator_serves_only_a_loopback_address(text):
    with pytest.raises(InvalidInput, match="IPv4 loopback address"):
        backends.parse_robot(text)


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("twin", "twin", None, None),
        ("openigtlink:127.0.0.1:18944", "openigtlink", "127.0.0.1", 18944),
        ("openigtlink:plus.local:1", "openigtlink", "plus.local", 1),
        ("ndi:169.254.10.2", "ndi", "169.254.10.2", None),
    ],
)
def test_tracker_forms(text, kind, host, port):
    choice = backends.parse_tracker(text)
    assert (choice.kind, choice.host, choice.port) == (kind, host, port)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("polaris", "twin, openigtlink"),
        ("openigtlink:host", "port in 1-65535"),
        ("openigtlink:host:0", "port in 1-65535"),
        ("openigtlink:host:70000", "port in 1-65535"),
        ("openigtlink::18944", "port in 1-65535"),
        ("ndi:", "twin, openigtlink"),
    ],
)
def test_bad_tracker_forms_say_what_is_allowed(text, match):
    with pytest.raises(InvalidInput, match=match):
        backends.parse_tracker(text)


def test_the_twin_tracker_needs_the_twin_robot():
    with pytest.raises(InvalidInput, match="tracker twin needs robot twin or ur-emulator"):
        backends.BackendSpec(robot=backends.parse_robot("ur:10.0.0.2"))


def test_only_the_emulated_robot_asks_for_an_emulator_with_the_spec_twin():
    assert backends.emulator_config(backends.BackendSpec()) is None
    twin = TwinParams(seed=5)
    spec = backends.BackendSpec(robot=backends.parse_robot("ur-emulator:127.0.0.9"), twin=twin)
    config = backends.emulator_config(spec)
    assert config is not None and config.host == "127.0.0.9" and config.twin == twin
    with pytest.raises(InvalidInput, match="only be injected into the twin"):
        backends.BackendSpec(robot=spec.robot, faults=TwinFaults())


def test_faults_only_go_into_the_twin():
    with pytest.raises(InvalidInput, match="only be injected into the twin"):
        backends.BackendSpec(
            robot=backends.parse_robot("ur:10.0.0.2"),
            tracker=backends.parse_tracker("openigtlink:127.0.0.1:18944"),
            faults=TwinFaults(),
        )


def test_ndi_needs_rom_files():
    with pytest.raises(InvalidInput, match="ROM file"):
        backends.BackendSpec(tracker=backends.parse_tracker("ndi:10.0.0.3"))


def test_the_factory_pickles_for_the_spawned_worker():
    spec = backends.BackendSpec(robot=backends.parse_robot("twin"), faults=TwinFaults())
    factory = pickle.loads(pickle.dumps(backends.factory(spec)))
    assert factory.func is backends.build
    assert factory.args[0].robot == spec.robot and factory.args[0].faults == spec.faults


def test_the_twin_backends_satisfy_the_protocols():
    from control.robot.protocol import Robot
    from control.tracker.protocol import Tracker

    robot, tracker = backends.build(backends.BackendSpec(paced=False))
    try:
        assert isinstance(robot, Robot) and isinstance(tracker, Tracker)
    finally:
        robot.close()
        tracker.close()
