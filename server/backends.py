"""Which robot and tracker the worker drives, chosen by configuration (issue 4 item 5).

Robot: ``twin`` (the MuJoCo twin, paced to the wall clock) or ``ur:<host>`` (a UR5e through
ur_rtde, control.robot.ur). Tracker: ``twin`` (the twin's Polaris emulation; needs the twin
robot, whose physics moves it), ``openigtlink:<host>:<port>`` (PLUS Toolkit / 3D Slicer,
control.tracker.openigtlink) or ``ndi:<host>`` (a Polaris Vega on the network,
control.tracker.ndi; its ROM files come with :class:`BackendSpec`).

:func:`build` runs inside the worker process (the spawned worker calls
``functools.partial(build, spec)``), so everything here is picklable and nothing connects
before the worker starts.
"""

from __future__ import annotations

import functools
import ipaddress
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from control.errors import InvalidInput
from control.robot.protocol import Robot
from control.tracker.protocol import Tracker
from control.worker import BackendFactory
from sim.faults import TwinFaults, install, with_faults
from sim.twin import GuidedTracker, Twin, TwinParams

_HOST = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9.\-]{0,251}[A-Za-z0-9])?$")

ROBOT_FORMS = "twin or ur:<host>"
TRACKER_FORMS = "twin, openigtlink:<host>:<port> or ndi:<host>"


def _host(text: str, what: str) -> str:
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    if not _HOST.match(text):
        raise InvalidInput(f"{what}: {text!r} is not a host name or IP address")
    return text


@dataclass(frozen=True)
class RobotChoice:
    """A parsed ``--robot`` value: ``kind`` ``twin`` or ``ur`` (then ``host``)."""

    kind: str
    host: str | None = None


@dataclass(frozen=True)
class TrackerChoice:
    """A parsed ``--tracker`` value: ``twin``, ``openigtlink`` (host, port) or ``ndi`` (host)."""

    kind: str
    host: str | None = None
    port: int | None = None


def parse_robot(text: str) -> RobotChoice:
    """``twin`` or ``ur:<host>``.

    Raises:
        InvalidInput: anything else (the message lists the allowed forms).
    """
    value = text.strip()
    if value == "twin":
        return RobotChoice("twin")
    if value.startswith("ur:") and value[3:]:
        return RobotChoice("ur", _host(value[3:], "robot ur:<host>"))
    raise InvalidInput(f"robot must be {ROBOT_FORMS}, got {text!r}")


def parse_tracker(text: str) -> TrackerChoice:
    """``twin``, ``openigtlink:<host>:<port>`` or ``ndi:<host>``.

    Raises:
        InvalidInput: anything else (the message lists the allowed forms).
    """
    value = text.strip()
    if value == "twin":
        return TrackerChoice("twin")
    kind, _, rest = value.partition(":")
    if kind == "ndi" and rest:
        return TrackerChoice("ndi", _host(rest, "tracker ndi:<host>"))
    if kind == "openigtlink" and rest:
        host, _, port_text = rest.rpartition(":")
        if not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise InvalidInput(
                f"tracker openigtlink needs <host>:<port> with a port in 1-65535, got {rest!r}"
            )
        return TrackerChoice("openigtlink", _host(host, "tracker openigtlink host"), int(port_text))
    raise InvalidInput(f"tracker must be {TRACKER_FORMS}, got {text!r}")


@dataclass(frozen=True)
class BackendSpec:
    """Everything :func:`build` needs (picklable).

    Attributes:
        robot: the parsed ``--robot``.
        tracker: the parsed ``--tracker``.
        twin: the twin's parameters when the robot is the twin (``paced`` is forced on
            unless ``paced`` below says otherwise).
        paced: pace the twin to the wall clock (the console: True; fast tests: False).
        ndi_rom_files: tool name -> ROM file, for ``ndi``.
        faults: faults injected into the twin on a schedule (sim.faults; tests and
            ``coilpilot bench faults``), or None.
    """

    robot: RobotChoice = field(default_factory=lambda: RobotChoice("twin"))
    tracker: TrackerChoice = field(default_factory=lambda: TrackerChoice("twin"))
    twin: TwinParams = field(default_factory=TwinParams)
    paced: bool = True
    ndi_rom_files: Mapping[str, Path] = field(default_factory=dict)
    faults: TwinFaults | None = None

    def __post_init__(self) -> None:
        if self.tracker.kind == "twin" and self.robot.kind != "twin":
            raise InvalidInput(
                "tracker twin needs robot twin (the twin's physics moves its tracker); with a "
                f"real robot choose {TRACKER_FORMS.replace('twin, ', '')}"
            )
        if self.faults is not None and self.robot.kind != "twin":
            raise InvalidInput("faults can only be injected into the twin (robot twin)")
        if self.tracker.kind == "ndi" and not self.ndi_rom_files:
            raise InvalidInput("tracker ndi needs a ROM file per tool (ndi_rom_files)")


def build(spec: BackendSpec) -> tuple[Robot, Tracker]:
    """Make the robot and tracker of ``spec`` (in the worker process); connects to hardware.

    Raises:
        Whatever the backend raises when it cannot connect (RobotUnavailable, ImportError,
        InvalidInput); the worker reports it as its ERROR event.
    """
    twin: Twin | None = None
    if spec.robot.kind == "twin":
        params = replace(spec.twin, paced=spec.paced)
        if spec.faults is not None:
            params = with_faults(params, spec.faults)
        twin = Twin(params)
        robot: Robot = twin.robot
    else:
        from control.robot.ur import URConfig, URRobot  # noqa: PLC0415 (only for a real UR)

        robot = URRobot.open(URConfig(host=spec.robot.host or ""))
    try:
        return robot, _tracker(spec, twin)
    except BaseException:
        robot.close()
        raise


def _tracker(spec: BackendSpec, twin: Twin | None) -> Tracker:
    choice = spec.tracker
    if choice.kind == "twin":
        if twin is None:  # BackendSpec refuses this; kept for a spec built by hand
            raise InvalidInput("tracker twin needs robot twin")
        tracker = twin.tracker if spec.faults is None else install(twin, spec.faults)
        return GuidedTracker(tracker, twin)
    if choice.kind == "openigtlink":
        from control.tracker.openigtlink import (  # noqa: PLC0415
            OpenIGTLinkConfig,
            OpenIGTLinkTracker,
        )

        return OpenIGTLinkTracker(
            OpenIGTLinkConfig(host=choice.host or "", port=choice.port or 18944)
        )
    from control.tracker.ndi import NDIVegaConfig, NDIVegaTracker  # noqa: PLC0415

    return NDIVegaTracker(NDIVegaConfig(host=choice.host or "", rom_files=dict(spec.ndi_rom_files)))


def factory(spec: BackendSpec) -> BackendFactory:
    """The worker's picklable backend factory for ``spec``."""
    return functools.partial(build, spec)
