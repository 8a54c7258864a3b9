"""How our ur_rtde client (:class:`control.robot.ur.URRobot`) is set up against the emulator.

The console's ``--robot ur-emulator`` backend (server/backends.py) and the experiment rig
through ur_rtde (:mod:`sim.ur_emulator.rig`) connect with the same settings, so a run through
the emulator in a test, a bench or the console meets the same watchdog and staleness limits.
Against a real UR the defaults of :class:`~control.robot.ur.URConfig` hold (50 Hz, 50 ms).
"""

from __future__ import annotations

from dataclasses import replace

from control.robot.ur import URConfig

WATCHDOG_HZ = 10.0
"""[Hz] the RTDE watchdog against the emulator: SAFETY.md's minimum (100 ms without a command
stops the program) instead of URConfig's 50 Hz. The emulator shares this machine's cores with
the console, the worker and often a test suite; at 50 Hz a 20 ms stall of the client process
(its start-up, a loaded CI machine) stopped the program, which on a UR controller with its own
cores would not happen."""
STALE_AFTER_S = 0.25
"""[s] RTDE data older than this marks the link down against the emulator (URConfig's 50 ms
for a UR). The emulator is a Python process that a loaded machine deschedules for 100-200 ms
at a time (its "fell behind" warnings); at 50 ms URRobot saw the link down, stopped kicking
the watchdog by design, and the emulator's watchdog then stopped the program (in the console),
or the NaN reads ended an experiment run through ur_rtde. The controller's own checks (loop
overrun, stale tracking) are unchanged."""


def client_config(host: str, config: URConfig | None = None) -> URConfig:
    """``config`` (default ``URConfig(host=host)``) with the emulator's watchdog and
    staleness limits (:data:`WATCHDOG_HZ`, :data:`STALE_AFTER_S`) and ``host``.

    Raises:
        InvalidInput: ``host`` is not a valid address (URConfig's check).
    """
    base = URConfig(host=host) if config is None else replace(config, host=host)
    return replace(base, watchdog_min_frequency_hz=WATCHDOG_HZ, stale_after_s=STALE_AFTER_S)
