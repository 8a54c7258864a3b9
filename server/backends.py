"""Which robot and tracker the worker drives, chosen by configuration (issue 4 item 5).

Robot:

* ``auto`` (the default): ``ur-emulator`` when this machine's kernel can hold the worker's
  2 ms loop (its preemption model is full, lazy or PREEMPT_RT: control.realtime), else
  ``twin``; :func:`resolve_robot` says which and why, and the console logs it. On a kernel
  without preemption a sleeping real-time thread wakes milliseconds late, and through ur_rtde
  the supervisor's loop-overrun stop ends sessions within seconds (docs/ur-emulator.md);
* ``ur-emulator[:<address>]``: the real robot code path on the
  twin. The console starts the UR controller emulator (sim.ur_emulator, its own process, the
  twin inside, on loopback ``127.0.0.2`` unless given) and the worker drives it with
  :class:`~control.robot.ur.URRobot` through the unmodified ur_rtde client, exactly as it
  would drive a UR5e;
* ``twin``: the MuJoCo twin inside the worker process, paced to the wall clock (fast tests
  and experiments; no ur_rtde in between);
* ``ur:<host>``: a UR5e through ur_rtde (control.robot.ur).

Tracker: ``twin`` (the twin's Polaris emulation; needs the twin behind the robot, whose
physics moves it: with ``ur-emulator`` its frames come over OpenIGTLink from the emulator
process into :class:`~control.tracker.openigtlink.OpenIGTLinkTracker`, the real backend),
``openigtlink:<host>:<port>`` (PLUS Toolkit / 3D Slicer, control.tracker.openigtlink) or
``ndi:<host>`` (a Polaris Vega on the network, control.tracker.ndi; its ROM files come with
:class:`BackendSpec`).

:func:`build` runs inside the worker process (the spawned worker calls
``functools.partial(build, spec)``), so everything here is picklable and nothing connects
before the worker starts.
"""

from __future__ import annotations

import functools
import ipaddress
import logging
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from control.errors import CoilPilotError, InvalidInput
from control.realtime import Preemption, kernel_preemption
from control.robot.protocol import Robot
from control.tracker.protocol import Tracker
from control.worker import BackendFactory
from sim.faults import TwinFaults, install, with_faults
from sim.twin import GuidedTracker, Twin, TwinParams
from sim.ur_emulator.server import EmulatorConfig

_log = logging.getLogger(__name__)
_HOST = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9.\-]{0,251}[A-Za-z0-9])?$")

ROBOT_FORMS = "auto, ur-emulator, ur-emulator:<127.x.y.z>, twin or ur:<host>"
EMULATOR_HOST = "127.0.0.2"
"""The loopback address the UR emulator serves by default (its ports are UR's, fixed)."""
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
    """A parsed ``--robot`` value: ``kind`` ``auto``, ``twin``, ``ur-emulator`` or ``ur``
    (with ``host`` for the last two)."""

    kind: str
    host: str | None = None

    @property
    def text(self) -> str:
        """The ``--robot`` value that selects exactly this choice."""
        if self.kind == "ur-emulator":
            return "ur-emulator" if self.host == EMULATOR_HOST else f"ur-emulator:{self.host}"
        if self.kind == "ur":
            return f"ur:{self.host}"
        return self.kind


@dataclass(frozen=True)
class TrackerChoice:
    """A parsed ``--tracker`` value: ``twin``, ``openigtlink`` (host, port) or ``ndi`` (host)."""

    kind: str
    host: str | None = None
    port: int | None = None


def parse_robot(text: str) -> RobotChoice:
    """``auto``, ``ur-emulator[:<loopback address>]``, ``twin`` or ``ur:<host>``.

    Raises:
        InvalidInput: anything else (the message lists the allowed forms).
    """
    value = text.strip()
    if value in ("twin", "auto"):
        return RobotChoice(value)
    if value == "ur-emulator":
        return RobotChoice("ur-emulator", EMULATOR_HOST)
    if value.startswith("ur-emulator:"):
        address = value.removeprefix("ur-emulator:")
        try:
            loopback = ipaddress.IPv4Address(address).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise InvalidInput(
                f"robot ur-emulator:<address> needs an IPv4 loopback address (127.x.y.z: the "
                f"emulator serves only this machine), got {address!r}"
            )
        return RobotChoice("ur-emulator", address)
    if value.startswith("ur:") and value[3:]:
        return RobotChoice("ur", _host(value[3:], "robot ur:<host>"))
    raise InvalidInput(f"robot must be {ROBOT_FORMS}, got {text!r}")


def resolve_robot(
    choice: RobotChoice, preemption: Preemption | None = None
) -> tuple[RobotChoice, str]:
    """The robot ``choice`` stands for on this machine, and why, in words.

    ``auto`` becomes ``ur-emulator`` when the kernel's preemption model can hold the 2 ms loop
    (``preemption``, default :func:`control.realtime.kernel_preemption`), else ``twin``;
    every other choice is itself.
    """
    if choice.kind != "auto":
        return choice, f"robot {choice.text} (configured)"
    found = kernel_preemption() if preemption is None else preemption
    if found.good_enough:
        return RobotChoice("ur-emulator", EMULATOR_HOST), (
            f"robot auto -> ur-emulator: {found.describe()}; the worker drives the twin "
            "through ur_rtde, the real robot code path"
        )
    return RobotChoice("twin"), (
        f"robot auto -> twin: kernel preemption '{found.model}' ({found.source}) cannot hold "
        "the 2 ms loop through ur_rtde (sessions would end in loop-overrun stops, "
        "docs/ur-emulator.md); --robot ur-emulator runs that path anyway"
    )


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
        if self.robot.kind == "auto":
            raise InvalidInput("robot auto must be resolved first (resolve_robot)")
        if self.tracker.kind == "twin" and self.robot.kind == "ur":
            raise InvalidInput(
                "tracker twin needs robot twin or ur-emulator (the twin's physics moves its "
                f"tracker); with a real robot choose {TRACKER_FORMS.replace('twin, ', '')}"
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
    else:  # a UR or the UR emulator: the same code path
        from control.robot.ur import URConfig, URRobot  # noqa: PLC0415 (only for ur_rtde)
        from sim.ur_emulator.client import client_config  # noqa: PLC0415

        host = spec.robot.host or ""
        emulated = spec.robot.kind == "ur-emulator"
        robot = URRobot.open(client_config(host) if emulated else URConfig(host=host))
    try:
        return robot, _tracker(spec, twin)
    except BaseException:
        robot.close()
        raise


def _tracker(spec: BackendSpec, twin: Twin | None) -> Tracker:
    choice = spec.tracker
    if choice.kind == "twin" and spec.robot.kind == "ur-emulator":
        return _emulated_tracker(spec.robot.host or EMULATOR_HOST)
    if choice.kind == "twin":
        if twin is None:  # BackendSpec refuses this; kept for a spec built by hand
            raise InvalidInput("tracker twin needs robot twin or ur-emulator")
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


def _emulated_tracker(host: str) -> Tracker:
    """The emulator's twin tracker through the real OpenIGTLink backend, with the emulator's
    simulated hand for the stylus (sim.ur_emulator.guide)."""
    from control.tracker.openigtlink import (  # noqa: PLC0415
        OpenIGTLinkConfig,
        OpenIGTLinkTracker,
    )
    from sim.ur_emulator.guide import EmulatorStylusGuide  # noqa: PLC0415
    from sim.ur_emulator.igtl import IGTL_PORT  # noqa: PLC0415

    return EmulatorStylusGuide(
        OpenIGTLinkTracker(OpenIGTLinkConfig(host=host, port=IGTL_PORT)), host
    )


def emulator_config(spec: BackendSpec) -> EmulatorConfig | None:
    """The UR emulator the console must start before the worker (robot ``ur-emulator``; its
    twin is ``spec.twin``), or None."""
    if spec.robot.kind != "ur-emulator":
        return None
    return EmulatorConfig(host=spec.robot.host or EMULATOR_HOST, twin=spec.twin)


def stop_program_on_worker_death(host: str, reason: str) -> None:
    """The worker died: stop the UR's program over the dashboard (control.robot.ur
    .dashboard_stop) and log what the UR said; never raises."""
    from control.robot.ur import dashboard_stop  # noqa: PLC0415 (only for a UR)

    try:
        reply = dashboard_stop(host)
    except CoilPilotError as exc:
        _log.error("%s; the UR program could not be stopped over the dashboard: %s", reason, exc)
        return
    _log.error("%s; the UR program was stopped over the dashboard (%s)", reason, reply)


def worker_death_guard(spec: BackendSpec) -> Callable[[str], None] | None:
    """What the server does when the worker dies unexpectedly: with a UR or the emulator,
    :func:`stop_program_on_worker_death` on its address; with the twin nothing (the twin
    dies with the worker)."""
    if spec.robot.kind in ("ur", "ur-emulator") and spec.robot.host:
        return functools.partial(stop_program_on_worker_death, spec.robot.host)
    return None


def factory(spec: BackendSpec) -> BackendFactory:
    """The worker's picklable backend factory for ``spec``."""
    return functools.partial(build, spec)
