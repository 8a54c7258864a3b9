"""The ur_rtde path at 500 Hz against the UR emulator: cycle period and call latency, as JSON.

Starts an :class:`~sim.ur_emulator.process.EmulatorProcess` (the twin behind it, paced to the
wall clock) whose coil starts 1 mm above the F3 target, connects our
:class:`control.robot.ur.URRobot` on the real ur_rtde 1.6.5 client, zeroes the F/T sensor and
runs the loop the worker runs, one period at a time:

``initPeriod`` → ``getActualTCPPose`` → ``getActualTCPForce`` → ``forceMode`` (10 N along the
tool axis into the head, the paper's damping 0.1 and gain 1.0) → ``waitPeriod``

for ``seconds``, then ``forceModeStop`` and ``speed_s`` seconds of ``speedL`` (5 mm/s away from
the head) in the same loop. Every call goes through URRobot (argument checks, result checks,
staleness), as in the worker. It reports:

* ``cycle_ms``: the period between successive ``initPeriod`` starts, p50/p99/max, and the
  count of periods more than 1 ms late, per phase (``force``, ``speed``);
* ``call_ms``: per-call wall time, p50/p99/max, of ``init_period``, ``tcp_pose``,
  ``tcp_force``, ``force_mode``, ``speed_l`` and ``wait_period`` (the last includes the sleep
  to the period's end: it is the period's idle time, not an overhead);
* ``force``: the commanded force and the mean tool-axis reading over the last 0.5 s of force
  mode (a sanity check that the arm is pressing on the head);
* ``refused``: calls the robot refused (0 in a healthy run), ``emulator_slips`` (the emulator's
  pacing slips, "fell behind" warnings) and the machine's 1-minute load average.

Not a timed test: nothing here asserts a figure. Run:
``.venv/bin/python -m bench.rtde [--seconds S] [--speed-s S] [--host 127.0.0.11] [--out FILE]``
or ``coilpilot bench rtde``.
"""

from __future__ import annotations

import argparse
import os
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from bench.report import emit
from control import frames
from control.errors import InvalidInput
from control.robot.protocol import CONTROL_PERIOD_S
from control.robot.ur import URConfig, URRobot
from sim import experiments as ex
from sim.twin import TwinParams
from sim.ur_emulator.process import EmulatorProcess
from sim.ur_emulator.server import EmulatorConfig

DEFAULT_HOST = "127.0.0.11"
"""The bench's emulator address (``experiment run --via-rtde`` uses .10, the tests .2-.7,
.12, .13)."""
FORCE_N = 10.0
"""[N] commanded along the tool axis into the head."""
RETREAT_MPS = 0.005
"""[m/s] the speedL phase's speed away from the head."""
LATE_S = 0.001
"""A period more than this [s] longer than 2 ms counts as late."""
CALLS = ("init_period", "tcp_pose", "tcp_force", "force_mode", "speed_l", "wait_period")
_LIMITS = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5])
_SELECTION = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
_SLIP = re.compile(r"fell \d+ ms behind the wall clock")
_T = TypeVar("_T")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench and print (and optionally write) the figures; returns the exit code."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="force mode [s], 0.5-600")
    parser.add_argument("--speed-s", type=float, default=1.0, help="speedL phase [s], 0-60")
    parser.add_argument("--host", default=DEFAULT_HOST, help="the emulator's loopback address")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    emit(measure(args.seconds, speed_s=args.speed_s, host=args.host), args.out)
    return 0


def _stats_ms(values_s: list[float]) -> dict[str, float | int | None]:
    if not values_s:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = 1e3 * np.asarray(values_s)
    return {
        "n": len(values_s),
        "p50": round(float(np.percentile(a, 50)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
    }


def _cycle_stats(starts: list[float]) -> dict[str, Any]:
    periods = np.diff(np.asarray(starts)).tolist()
    out = _stats_ms(periods)
    out["late_over_1ms"] = int(sum(p > CONTROL_PERIOD_S + LATE_S for p in periods))
    return out


def _start_pose() -> np.ndarray:
    """The coil 1 mm above the default F3 target, its axis along the target's (4, 4)."""
    return ex.in_contact_pose(ex.ExperimentConfig(), ex.InContactStart(offset_m=0.0))


def measure(seconds: float, *, speed_s: float = 1.0, host: str = DEFAULT_HOST) -> dict[str, Any]:
    """The figures of one bench run (module docstring).

    Args:
        seconds: force mode [s], in [0.5, 600].
        speed_s: the speedL phase [s], in [0, 60].
        host: the emulator's loopback address (one emulator per address).

    Raises:
        InvalidInput: a duration out of range.
        EmulatorStartFailed: the emulator did not start (address busy?).
        RobotUnavailable: URRobot could not connect.
    """
    if not 0.5 <= seconds <= 600.0:
        raise InvalidInput(f"seconds must be in [0.5, 600], got {seconds!r}")
    if not 0.0 <= speed_s <= 60.0:
        raise InvalidInput(f"speed_s must be in [0, 60], got {speed_s!r}")
    params = TwinParams(start_tool_pose=_start_pose())
    emulator = EmulatorProcess(EmulatorConfig(host=host, twin=params), log_level="WARNING")
    with emulator:
        with URRobot.open(URConfig(host=host)) as robot:
            figures = _run(robot, seconds, speed_s)
        figures["emulator_slips"] = len(_SLIP.findall(emulator.stderr_tail(10**6)))
    figures["load_1min"] = round(os.getloadavg()[0], 2)
    figures["host"] = host
    return figures


def _run(robot: URRobot, seconds: float, speed_s: float) -> dict[str, Any]:
    calls: dict[str, list[float]] = {name: [] for name in CALLS}
    refused: dict[str, int] = {}

    def timed(name: str, call: Callable[..., _T], *args: object) -> _T:
        start = time.perf_counter()
        result = call(*args)
        calls[name].append(time.perf_counter() - start)
        if result is False:
            refused[name] = refused.get(name, 0) + 1
        return result

    if not robot.zero_ft_sensor():
        raise InvalidInput("bench rtde: zeroFtSensor was refused before force mode")
    wrench = np.array([0.0, 0.0, FORCE_N, 0.0, 0.0, 0.0])
    force_starts: list[float] = []
    readings: list[float] = []
    cycles = round(seconds / CONTROL_PERIOD_S)
    for _ in range(cycles):
        t = timed("init_period", robot.init_period)
        force_starts.append(t)
        pose = timed("tcp_pose", robot.tcp_pose)
        wrench_base = timed("tcp_force", robot.tcp_force)
        timed("force_mode", robot.force_mode, pose, _SELECTION, wrench, 2, _LIMITS)
        R = frames.rotvec_to_matrix(pose[3:])
        readings.append(float((R.T @ wrench_base[:3])[2]))
        timed("wait_period", robot.wait_period, t)
    stopped = robot.force_mode_stop()
    speed_starts: list[float] = []
    for _ in range(round(speed_s / CONTROL_PERIOD_S)):
        t = timed("init_period", robot.init_period)
        speed_starts.append(t)
        pose = timed("tcp_pose", robot.tcp_pose)
        timed("tcp_force", robot.tcp_force)
        axis = frames.rotvec_to_matrix(pose[3:])[:, 2]
        twist = np.concatenate([-RETREAT_MPS * axis, np.zeros(3)])
        timed("speed_l", robot.speed_l, twist, 0.5, 0.0)
        timed("wait_period", robot.wait_period, t)
    if speed_starts:
        robot.speed_stop(0.5)
    last = readings[-round(0.5 / CONTROL_PERIOD_S) :]
    return {
        "seconds": seconds,
        "speed_s": speed_s,
        "frequency_hz": round(1.0 / CONTROL_PERIOD_S),
        "cycle_ms": {"force": _cycle_stats(force_starts), "speed": _cycle_stats(speed_starts)},
        "call_ms": {name: _stats_ms(values) for name, values in calls.items()},
        "force": {
            "commanded_n": FORCE_N,
            "tool_z_last_0_5s_n": round(float(np.nanmean(last)), 3),
        },
        "refused": refused,
        "force_mode_stop_accepted": bool(stopped),
    }


if __name__ == "__main__":
    raise SystemExit(main())
