"""Dashboard server (port 29999) of the emulated UR controller: one reply per command line.

:func:`reply` is pure: it maps a command line and a :class:`DashboardView` of the controller
to the reply text and, for commands that change the controller, a :class:`DashboardAction`
that the emulator's control loop executes (the twin is only touched from that loop). Replies
follow PolyScope 5's wording for the commands ur_rtde sends (``PolyscopeVersion``, ``get
serial number``, ``is in remote control``, ``stop``) and the ones an operator uses.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

GREETING = "Connected: Universal Robots Dashboard Server"
"""The first line a dashboard client receives."""
PROGRAM_NAME = "rtde_control"
"""The name of the program ur_rtde uploads (``def rtde_control():``)."""


_EMERGENCY_STOPS = ("ROBOT_EMERGENCY_STOP", "SYSTEM_EMERGENCY_STOP")


class DashboardAction(enum.Enum):
    """A controller change requested on the dashboard."""

    STOP = "stop"
    PLAY = "play"
    PAUSE = "pause"
    POWER_ON = "power on"
    POWER_OFF = "power off"
    BRAKE_RELEASE = "brake release"
    UNLOCK_PROTECTIVE_STOP = "unlock protective stop"
    CLOSE = "quit"


@dataclass(frozen=True)
class DashboardView:
    """What the dashboard reports, read from the controller.

    Attributes:
        polyscope_version: e.g. ``"5.11.1.108318"``.
        serial_number: the robot's serial number.
        robot_mode: UR robot mode name (``RUNNING``, ``POWER_OFF``, ``IDLE``, ...).
        safety_mode: UR safety mode name (``NORMAL``, ``PROTECTIVE_STOP``, ...).
        program_running: the uploaded program is running.
        program_loaded: a program has been uploaded since start.
        unlock_wait_s: how long [s] until a protective stop may be unlocked (0 when it
            may, or when there is none).
    """

    polyscope_version: str
    serial_number: str
    robot_mode: str
    safety_mode: str
    program_running: bool
    program_loaded: bool
    unlock_wait_s: float = 0.0


def reply(line: str, view: DashboardView) -> tuple[str, DashboardAction | None]:
    """The reply to one dashboard command line and the action it requests (or None)."""
    command = line.strip()
    key = command.lower()
    state = "PLAYING" if view.program_running else "STOPPED"
    simple: dict[str, tuple[str, DashboardAction | None]] = {
        "polyscopeversion": (
            f"URSoftware {view.polyscope_version} (emulated by CoilPilot)",
            None,
        ),
        "version": (view.polyscope_version, None),
        "get serial number": (view.serial_number, None),
        "get robot model": ("UR5", None),
        "is in remote control": ("true", None),
        "robotmode": (f"Robotmode: {view.robot_mode}", None),
        "safetymode": (f"Safetymode: {view.safety_mode}", None),
        "safetystatus": (f"Safetystatus: {view.safety_mode}", None),
        "running": (f"Program running: {'true' if view.program_running else 'false'}", None),
        "programstate": (f"{state} {PROGRAM_NAME}.urp", None),
        "get loaded program": (
            f"Loaded program: {PROGRAM_NAME}.urp" if view.program_loaded else "No program loaded",
            None,
        ),
        "isprogramsaved": (f"true {PROGRAM_NAME}.urp", None),
        "power on": ("Powering on", DashboardAction.POWER_ON),
        "power off": ("Powering off", DashboardAction.POWER_OFF),
        "brake release": ("Brake releasing", DashboardAction.BRAKE_RELEASE),
        "unlock protective stop": (
            "Protective stop releasing",
            DashboardAction.UNLOCK_PROTECTIVE_STOP,
        ),
        "close popup": ("closing popup", None),
        "close safety popup": ("closing safety popup", None),
        "quit": ("Disconnected", DashboardAction.CLOSE),
    }
    if key == "unlock protective stop" and view.unlock_wait_s > 0.0:
        return (
            "Cannot unlock protective stop until 5s after occurrence. Always inspect cause "
            "of protective stop before unlocking",
            None,
        )
    if key in ("power on", "brake release") and view.safety_mode in _EMERGENCY_STOPS:
        return f"Failed to execute: {key} (emergency stop pressed: release it first)", None
    if key in simple:
        return simple[key]
    if key == "stop":
        # "Stopped" also with nothing running: ur_rtde 1.6.5's reuploadScript sends
        # stopScript, then this, and raises on any other reply (unverified on a UR).
        return "Stopped", DashboardAction.STOP if view.program_running else None
    if key == "pause":
        if view.program_running:
            return "Pausing program", DashboardAction.PAUSE
        return "Failed to execute: pause", None
    if key == "play":
        if view.program_loaded and view.robot_mode == "RUNNING":
            return "Starting program", DashboardAction.PLAY
        return "Failed to execute: play", None
    if key.startswith("load "):
        return f"File not found: {command[5:]}", None
    if key.startswith("popup ") or key.startswith("addtolog "):
        return "showing popup" if key.startswith("popup") else "Added log message", None
    return f"could not understand: '{command}'", None
