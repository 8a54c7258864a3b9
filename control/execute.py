"""Send the controller's commands to a Robot, one ur_rtde call each, checking every result.

ur_rtde returns ``False`` when a command was not executed (program not running, protective or
emergency stop, connection lost): that is never ignored here. :func:`send_all` stops at the
first refused command and says which one, so the caller (the control loop) can make the
robot safe and report the fault.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from control.commands import (
    Command,
    ForceMode,
    ForceModeStop,
    SetCompliance,
    SpeedL,
    StopL,
    ZeroFtSensor,
)
from control.compliance import FORCE_MODE_SELECTION
from control.robot.protocol import Robot

_SELECTION_FLOAT = FORCE_MODE_SELECTION.astype(np.float64)
"""The shared selection as the float array ``forceMode`` takes (read-only), converted once."""
_SELECTION_FLOAT.setflags(write=False)


@dataclass(frozen=True)
class CommandRefused:
    """A command the robot did not execute.

    Attributes:
        command: the refused command.
        call: the ur_rtde call that returned False.
    """

    command: Command
    call: str

    @property
    def message(self) -> str:
        """For the operator and the event log."""
        return f"the robot refused {self.call} (program stopped, protective stop or link lost)"


def send(robot: Robot, command: Command) -> CommandRefused | None:
    """Send one command; ``None`` when the robot executed it, else what was refused."""
    if isinstance(command, SpeedL):
        ok = robot.speed_l(command.twist_base, command.acceleration, 0.0)
        return None if ok else CommandRefused(command, "speedL")
    if isinstance(command, ForceMode):
        c = command.command
        selection = (
            _SELECTION_FLOAT
            if c.selection is FORCE_MODE_SELECTION
            else c.selection.astype(np.float64)
        )
        ok = robot.force_mode(c.task_frame, selection, c.wrench, c.force_type, c.limits)
        return None if ok else CommandRefused(command, "forceMode")
    if isinstance(command, SetCompliance):
        if not robot.force_mode_set_damping(command.damping):
            return CommandRefused(command, "forceModeSetDamping")
        if not robot.force_mode_set_gain_scaling(command.gain_scaling):
            return CommandRefused(command, "forceModeSetGainScaling")
        return None
    if isinstance(command, ZeroFtSensor):
        return None if robot.zero_ft_sensor() else CommandRefused(command, "zeroFtSensor")
    if isinstance(command, ForceModeStop):
        return None if robot.force_mode_stop() else CommandRefused(command, "forceModeStop")
    if isinstance(command, StopL):
        return None if robot.stop_l(command.deceleration) else CommandRefused(command, "stopL")
    raise TypeError(f"not a robot command: {command!r}")


def send_all(robot: Robot, commands: Iterable[Command]) -> CommandRefused | None:
    """Send commands in order; stop at and return the first refused one (``None``: all sent)."""
    for command in commands:
        refused = send(robot, command)
        if refused is not None:
            return refused
    return None
