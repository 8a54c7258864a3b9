"""Emulator-only dashboard commands (``coilpilot ...``): the stylus hand and fault injection.

**These are NOT UR dashboard commands**; a real controller answers them with
``could not understand``. They let another process (the console's worker, a test, a bench)
drive what only the simulator has: the simulated assistant's hand holding the stylus, and
faults. One command per line on the dashboard port (29999); every reply is one line that
starts with ``coilpilot ok: `` or ``coilpilot error: `` (the error says what is allowed).

==========================================  ===============================================
``coilpilot stylus hold <point>``           hold the stylus tip on a landmark (nasion, lpa, ...)
                                            or ``scalp`` (``Twin.hold_stylus``)
``coilpilot stylus release``                take the stylus out of view
``coilpilot fault protective-stop``         protective stop (as ``triggerProtectiveStop``)
``coilpilot fault emergency-stop``          press the robot's emergency stop
``coilpilot fault emergency-stop release``  pull the button out again (then ``power on``,
                                            ``brake release``, re-upload)
``coilpilot fault drop-rtde``               close every RTDE connection (as a cable pull)
``coilpilot fault stall <ms>``              stop the control loop for 1..10000 ms (no
                                            physics, no RTDE output, no tracker frames)
==========================================  ===============================================

:func:`parse` is pure: a line to a :class:`Extension` (or the error reply).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

PREFIX = "coilpilot"
"""The first word of every emulator-only command."""
OK = "coilpilot ok: "
ERROR = "coilpilot error: "
MAX_STALL_MS = 10_000

USAGE = (
    "coilpilot stylus hold <point> | coilpilot stylus release | coilpilot fault "
    "protective-stop | coilpilot fault emergency-stop [release] | coilpilot fault drop-rtde "
    f"| coilpilot fault stall <ms 1..{MAX_STALL_MS}>"
)


class ExtensionKind(enum.Enum):
    """What an emulator-only command does."""

    STYLUS_HOLD = "stylus hold"
    STYLUS_RELEASE = "stylus release"
    PROTECTIVE_STOP = "fault protective-stop"
    EMERGENCY_STOP = "fault emergency-stop"
    EMERGENCY_STOP_RELEASE = "fault emergency-stop release"
    DROP_RTDE = "fault drop-rtde"
    STALL = "fault stall"


@dataclass(frozen=True)
class Extension:
    """One parsed emulator-only command.

    Attributes:
        kind: what to do.
        point: the landmark for STYLUS_HOLD ("" otherwise; checked by the twin).
        stall_ms: the stall length for STALL [ms] (0 otherwise).
    """

    kind: ExtensionKind
    point: str = ""
    stall_ms: int = 0


def is_extension(line: str) -> bool:
    """Whether a dashboard line is an emulator-only command (first word ``coilpilot``)."""
    words = line.split()
    return bool(words) and words[0].lower() == PREFIX


def parse(line: str) -> Extension | str:
    """The command of an emulator-only line, or the error reply naming what is allowed."""
    words = line.split()[1:]
    lowered = [w.lower() for w in words]
    simple = {
        ("stylus", "release"): ExtensionKind.STYLUS_RELEASE,
        ("fault", "protective-stop"): ExtensionKind.PROTECTIVE_STOP,
        ("fault", "emergency-stop"): ExtensionKind.EMERGENCY_STOP,
        ("fault", "emergency-stop", "release"): ExtensionKind.EMERGENCY_STOP_RELEASE,
        ("fault", "drop-rtde"): ExtensionKind.DROP_RTDE,
    }
    kind = simple.get(tuple(lowered))
    if kind is not None:
        return Extension(kind)
    if lowered[:2] == ["stylus", "hold"]:
        if len(words) != 3:
            return f"{ERROR}stylus hold needs one point name (e.g. nasion, lpa, rpa, scalp)"
        return Extension(ExtensionKind.STYLUS_HOLD, point=words[2])
    if lowered[:2] == ["fault", "stall"]:
        text = words[2] if len(words) == 3 else ""
        if not text.isdigit() or not 1 <= int(text) <= MAX_STALL_MS:
            return f"{ERROR}fault stall needs a whole number of ms in 1..{MAX_STALL_MS}"
        return Extension(ExtensionKind.STALL, stall_ms=int(text))
    return f"{ERROR}unknown emulator command {' '.join(words)!r}; allowed: {USAGE}"
