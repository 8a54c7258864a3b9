"""``coilpilot bench faults --out DIR``: the fault-injection suite and its figures table.

Each case starts a real controller worker (control.worker, spawned, through WorkerLink) on
the twin paced to the wall clock, with the coil resting on the head, confirms a plan from
there, and injects its fault once force control runs (``ONSET_S`` of robot time, about 1 s
into force control). It then watches the session for ``observe_s`` robot seconds (or until
the safe state it expects has lasted ``SETTLE_S``) while it reads every telemetry row as it is
written, and writes one row per case:

* ``fault``: what was injected; ``expected``: the safe reaction the design promises
  (docs/safety.md);
* ``reaction``: what happened, in the words of the session's cause or the first safety
  event after the onset;
* ``time_to_safe_s``: robot seconds from the onset until the expected state was reached
  and then held to the end (``null``: never reached; for a fault the design rides through,
  the time until the controller's reaction (hold) engaged, 0 when none was needed);
* ``max_fc_n``: the highest measured contact force after the onset [N];
* ``samples_lost``: telemetry rows lost (ring overruns plus sequence gaps) over the run;
* ``safe``: the expected state was reached and nothing was lost.

Faults on the real robot code path (the worker killed, the RTDE link dropped) run against
the UR emulator through ur_rtde (bench/fault_rig.py); faults of the server, the database and
the browser run on a whole console (bench/fault_console.py). ``DIR/faults.json`` holds the rows,
``DIR/faults.md`` the same as a table. Run: ``coilpilot bench faults --out DIR [--only NAME ...]``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.report import emit
from bench.session import prepare_and_plan, twin_setup
from control import ipc, session
from control.errors import InvalidInput
from control.link import LinkConfig, WorkerLink
from control.telemetry import Flag
from control.worker import SESSION_STATE_CODES
from server import backends
from sim.experiments import ExperimentConfig, InContactStart, in_contact_pose
from sim.faults import FTDrift, MarkerShift, StageShift, TwinFaults
from sim.twin import TwinParams

ONSET_S = 3.5
"""Robot time [s] at which a fault starts (force control runs from about 2.5 s)."""
CONTACT_BY_S = 10.0
"""Wall seconds to wait for force control after the plan is confirmed."""
SETTLE_S = 1.0
"""How long the expected safe state must have lasted before a case ends early [s]."""
REST_SPEED_M_S = 0.001
"""A TCP slower than this [m/s] (over 20 ms) is at rest."""

Rows = npt.NDArray[Any]


def contact_params() -> TwinParams:
    """The twin with the coil resting on the head, 5 mm off the target (in-contact start)."""
    config = ExperimentConfig(pipeline="ground_truth")
    pose = in_contact_pose(config, InContactStart(offset_m=0.005))
    return replace(config.twin, start_tool_pose=pose)


@dataclass(frozen=True)
class Row:
    """One line of the table (module docstring)."""

    fault: str
    expected: str
    reaction: str
    time_to_safe_s: float | None
    max_fc_n: float
    samples_lost: int
    safe: bool
    final_state: str
    note: str = ""
    injected: bool = True
    """False when the fault could not be injected (its precondition, a session in contact,
    was never reached): the row then proves nothing either way, and says why."""

    def as_json(self) -> dict[str, Any]:
        """JSON-ready, numbers rounded for the table."""
        return {
            "fault": self.fault,
            "expected": self.expected,
            "reaction": self.reaction,
            "time_to_safe_s": None
            if self.time_to_safe_s is None
            else round(self.time_to_safe_s, 3),
            "max_fc_n": round(self.max_fc_n, 2) if math.isfinite(self.max_fc_n) else None,
            "samples_lost": self.samples_lost,
            "safe": self.safe,
            "final_state": self.final_state,
            "note": self.note,
            "injected": self.injected,
        }


# ----------------------------------------------------------------- what a safe state is


def _speeds(rows: Rows) -> npt.NDArray[np.float64]:
    """TCP speed [m/s] per row, over the 10 rows (20 ms) before it (0 for the first ten)."""
    p = rows["tcp_pose"][:, :3]
    t = rows["t_s"]
    speed = np.zeros(len(rows))
    if len(rows) > 10:
        speed[10:] = np.linalg.norm(p[10:] - p[:-10], axis=1) / np.maximum(t[10:] - t[:-10], 1e-9)
    return speed


def _flag(rows: Rows, flag: Flag) -> npt.NDArray[np.bool_]:
    return np.asarray((rows["flags"] & flag) != 0, dtype=np.bool_)


def _state_is(rows: Rows, *states: str) -> npt.NDArray[np.bool_]:
    names = [SESSION_STATE_CODES[int(code)].value for code in rows["session_state"]]
    return np.isin(np.array(names, dtype=object), list(states))


def stopped(rows: Rows) -> npt.NDArray[np.bool_]:
    """Rows in which the robot is at rest with no force-mode command and the session is in
    a state that does not move (fault, done, idle, or held)."""
    quiet = _state_is(rows, "fault", "done", "idle", "hold")
    return quiet & (_speeds(rows) < REST_SPEED_M_S) & ~_flag(rows, Flag.FORCE_MODE)


def retracted_or_stopped(rows: Rows) -> npt.NDArray[np.bool_]:
    """Rows in which the session has stopped (above) or retracts (moving away, no force)."""
    return stopped(rows) | _state_is(rows, "retracting")


def held(rows: Rows) -> npt.NDArray[np.bool_]:
    """Rows in which the controller holds (the HOLD flag: target frozen)."""
    return _flag(rows, Flag.HOLD)


def in_contact(rows: Rows) -> npt.NDArray[np.bool_]:
    """Rows in force control (the IN_CONTACT flag)."""
    return _flag(rows, Flag.IN_CONTACT)


def _first_lasting(mask: npt.NDArray[np.bool_]) -> int | None:
    """The index from which ``mask`` is true to the end, or None."""
    if len(mask) == 0 or not mask[-1]:
        return None
    false = np.flatnonzero(~mask)
    return 0 if len(false) == 0 else int(false[-1]) + 1


# ----------------------------------------------------------------- worker cases


@dataclass(frozen=True)
class WorkerCase:
    """A fault injected into the twin under a worker in contact.

    Attributes:
        fault: what is injected, in words.
        expected: the promised reaction, in words.
        kind: ``stop`` (the session ends stopped or retracting: safe state = stopped or
            retracting until the end), ``ride`` (the session stays in contact; the reaction
            time is the first HOLD row after the onset, 0 if none was needed), ``follow``
            (stays in contact, never held: the head is followed).
        faults: what the twin injects (sim.faults), or None.
        params: the twin's parameters (default: :func:`contact_params`).
        action: done to the link at the onset (a silent server), or None.
        observe_s: robot seconds watched after the onset at most.
    """

    fault: str
    expected: str
    kind: str
    faults: TwinFaults | None = None
    params: TwinParams | None = None
    action: Callable[[WorkerLink], None] | None = None
    observe_s: float = 6.0


class TelemetryReader:
    """Every telemetry row of a link, read incrementally (the ring is never outrun)."""

    def __init__(self, link: WorkerLink) -> None:
        self._link = link
        self._chunks: list[Rows] = []
        self.next_seq = 0
        self.lost = 0

    def poll(self) -> None:
        read = self._link.telemetry_since(self.next_seq)
        self.lost += read.lost
        if len(read.rows):
            self._chunks.append(read.rows)
            self.next_seq = int(read.rows["seq"][-1]) + 1

    @property
    def now(self) -> float:
        """The newest row's robot time [s] (0 before the first)."""
        return float(self._chunks[-1]["t_s"][-1]) if self._chunks else 0.0

    def recent(self, seconds: float) -> Rows:
        """The rows of about the last ``seconds`` [s] (whole chunks: cheap while running)."""
        kept: list[Rows] = []
        for chunk in reversed(self._chunks):
            kept.append(chunk)
            if self.now - float(chunk["t_s"][0]) >= seconds:
                break
        return np.concatenate(kept[::-1]) if kept else np.zeros(0)

    def rows(self) -> Rows:
        """Every row read."""
        return np.concatenate(self._chunks) if self._chunks else np.zeros(0)


def _events(link: WorkerLink) -> list[ipc.WorkerEvent]:
    return [event for _, event in link.events_since(0)[0]]


def _reaction(link: WorkerLink, onset_s: float) -> str:
    cause = link.session.get("cause")
    if cause:
        return str(cause)
    for event in _events(link):
        if event.t_s >= onset_s - 0.01 and event.kind in (
            ipc.EventKind.SAFETY,
            ipc.EventKind.ROBOT,
            ipc.EventKind.SERVER_LOST,
        ):
            return f"{event.kind.value}: {event.message}"
    return "none needed (no safety event)"


def run_worker_case(case: WorkerCase) -> Row:
    """Run one :class:`WorkerCase` (module docstring) and measure it."""
    params = case.params or contact_params()
    spec = backends.BackendSpec(twin=params, faults=case.faults)
    with WorkerLink(backends.factory(spec), LinkConfig()) as link:
        reader = TelemetryReader(link)
        prepare_and_plan(link, twin_setup(params), plan_id=1, start_in_contact=True)
        link.request(session.Confirm("bench", 1))
        if link.wait_for(ipc.EventKind.CONTROLLER, CONTACT_BY_S, text="force control") is None:
            return _failed(case, "force control never started", reader, link)
        acted = False
        while True:
            time.sleep(0.05)
            reader.poll()
            now = reader.now
            if case.action is not None and not acted and now >= ONSET_S:
                case.action(link)
                acted = True
            if now >= ONSET_S + case.observe_s:
                break
            if case.kind == "stop" and now > ONSET_S + SETTLE_S:
                recent = reader.recent(2 * SETTLE_S)
                if len(recent) and np.all(stopped(recent[recent["t_s"] >= now - SETTLE_S])):
                    break
        reader.poll()
        return _measure(case, reader, link)


def _measure(case: WorkerCase, reader: TelemetryReader, link: WorkerLink) -> Row:
    rows = reader.rows()
    gaps = int(np.count_nonzero(np.diff(rows["seq"]) != 1)) if len(rows) > 1 else 0
    lost = reader.lost + gaps
    after = rows[rows["t_s"] >= ONSET_S]
    force = after["force_meas_n"]
    max_fc = float(np.nanmax(force)) if np.any(np.isfinite(force)) else math.nan
    final = SESSION_STATE_CODES[int(rows["session_state"][-1])].value if len(rows) else "none"
    reached: float | None
    if case.kind == "stop":
        start = _first_lasting(retracted_or_stopped(after))
        reached = None if start is None else float(after["t_s"][start]) - ONSET_S
        ok = reached is not None and bool(stopped(after[-1:])[0])
    else:
        hold = np.flatnonzero(held(after))
        reached = 0.0 if len(hold) == 0 else float(after["t_s"][hold[0]]) - ONSET_S
        ok = final == "in_contact" and bool(in_contact(after[-1:])[0])
        if case.kind == "follow":
            ok = ok and len(hold) == 0
    return Row(
        fault=case.fault,
        expected=case.expected,
        reaction=_reaction(link, ONSET_S),
        time_to_safe_s=reached,
        max_fc_n=max_fc,
        samples_lost=lost,
        safe=ok and lost == 0,
        final_state=final,
    )


def _failed(case: WorkerCase, why: str, reader: TelemetryReader, link: WorkerLink) -> Row:
    reader.poll()
    return Row(case.fault, case.expected, why, None, math.nan, reader.lost, False, "none")


def _push_into_coil(params: TwinParams, depth_m: float, duration_s: float) -> StageShift:
    pose = params.start_tool_pose
    if pose is None:
        raise ValueError("the in-contact start needs a start pose")
    x, y, z = (float(v) for v in -pose[:3, 2] * depth_m)
    return StageShift(at_s=ONSET_S, offset=(x, y, z), duration_s=duration_s)


def _sideways(params: TwinParams, distance_m: float, speed_m_s: float) -> StageShift:
    """A head-stage move of ``distance_m`` at ``speed_m_s`` along the coil's x axis."""
    pose = params.start_tool_pose
    if pose is None:
        raise ValueError("the in-contact start needs a start pose")
    x, y, z = (float(v) for v in pose[:3, 0] * distance_m)
    duration = 0.0 if speed_m_s == math.inf else distance_m / speed_m_s
    return StageShift(at_s=ONSET_S, offset=(x, y, z), duration_s=duration)


def _with_bad_fit(params: TwinParams, tool: str, seconds: float) -> TwinParams:
    tools = tuple(
        replace(spec, bad_fits=(*spec.bad_fits, (ONSET_S, ONSET_S + seconds)))
        if spec.name == tool
        else spec
        for spec in params.polaris.tools
    )
    return replace(params, polaris=replace(params.polaris, tools=tools))


def _silence(link: WorkerLink) -> None:
    link.pause_heartbeat(True)


def worker_cases() -> list[WorkerCase]:
    """The faults a worker on the twin can be given (module docstring)."""
    p = contact_params()
    occluded = "hold; restored within 2 s: go on in contact"
    return [
        WorkerCase(
            "coil marker occluded 0.2 s",
            "go on in contact (the coil pose comes from the robot; only the calibration "
            "consistency check waits)",
            "ride",
            TwinFaults(occlusions={"coil": ((ONSET_S, ONSET_S + 0.2),)}),
            observe_s=2.0,
        ),
        WorkerCase(
            "coil marker occluded 3 s",
            "go on in contact (as above)",
            "ride",
            TwinFaults(occlusions={"coil": ((ONSET_S, ONSET_S + 3.0),)}),
            observe_s=4.0,
        ),
        WorkerCase(
            "head marker occluded 0.2 s",
            occluded,
            "ride",
            TwinFaults(occlusions={"head": ((ONSET_S, ONSET_S + 0.2),)}),
            observe_s=2.0,
        ),
        WorkerCase(
            "head marker occluded 3 s",
            "hold, then force-limited retract after 2 s; fault",
            "stop",
            TwinFaults(occlusions={"head": ((ONSET_S, ONSET_S + 3.0),)}),
        ),
        WorkerCase(
            "tracker frames frozen 0.4 s",
            "hold while frames are stale (> 100 ms); go on when they move again",
            "ride",
            TwinFaults(frozen=((ONSET_S, ONSET_S + 0.4),)),
            observe_s=2.0,
        ),
        WorkerCase(
            "head marker fit error spike 0.3 s (1 mm)",
            "hold while the fit error is above 0.5 mm; go on after",
            "ride",
            params=_with_bad_fit(p, "head", 0.3),
            observe_s=2.0,
        ),
        WorkerCase(
            "head drift 1.5 mm/s for 60 s",
            "followed in contact (no hold, no trip)",
            "follow",
            TwinFaults(stage=_sideways(p, 0.09, 0.0015)),
            observe_s=61.0,
        ),
        WorkerCase(
            "head burst 30 mm/s (9 mm)",
            "stop (head speed above 20 mm/s), retract",
            "stop",
            TwinFaults(stage=_sideways(p, 0.009, 0.030)),
        ),
        WorkerCase(
            "head burst 86 mm/s (26 mm)",
            "stop (head speed above 20 mm/s), retract",
            "stop",
            TwinFaults(stage=_sideways(p, 0.026, 0.086)),
        ),
        WorkerCase(
            "head jump 15 mm (stage)",
            "stop (jump above 10 mm between frames), retract",
            "stop",
            TwinFaults(stage=_sideways(p, 0.015, math.inf)),
        ),
        WorkerCase(
            "head jump 15 mm seen by the tracker (marker slip)",
            "stop (jump above 10 mm between frames), retract",
            "stop",
            TwinFaults(marker_shift=MarkerShift(at_s=ONSET_S, tool="head", offset=(0.015, 0, 0))),
        ),
        WorkerCase(
            "obstacle pushes the head 10 mm into the coil in 0.1 s",
            "force abort (45 N, filtered 5 ms): stop",
            "stop",
            TwinFaults(stage=_push_into_coil(p, 0.010, 0.1)),
        ),
        WorkerCase(
            "F/T bias drift 3 N over 10 s (reads less push)",
            "not detectable in contact (a slow bias looks like force): force control goes on, "
            "the true force up to 3 N above the command; the 40 N clamp and 45 N abort bound it",
            "follow",
            TwinFaults(ft_drift=FTDrift(at_s=ONSET_S, force=(0.0, 0.0, -3.0), duration_s=10.0)),
            observe_s=12.0,
        ),
        WorkerCase(
            "robot protective stop",
            "fault; the robot is stopped by its controller",
            "stop",
            TwinFaults(protective_stop_at_s=ONSET_S),
        ),
        WorkerCase(
            "server silent (no heartbeat to the worker)",
            "safe stop after 1 s without the server's heartbeat",
            "stop",
            action=_silence,
        ),
    ]


@dataclass(frozen=True)
class Suite:
    """Named runners; each returns its :class:`Row`."""

    runners: dict[str, Callable[[], Row]] = field(default_factory=dict)


def suite() -> Suite:
    """Every case of the fault table, by name: the worker cases on the twin, then the ones
    on the ur_rtde path (bench.fault_rig) and on a whole console (bench.fault_console)."""
    from bench import fault_console, fault_rig  # noqa: PLC0415 (they build on this module)

    runners: dict[str, Callable[[], Row]] = {
        case.fault: functools.partial(run_worker_case, case) for case in worker_cases()
    }
    for rig_case in fault_rig.CASES:
        runners[rig_case.fault] = functools.partial(fault_rig.run_case, rig_case)
    for console_case in fault_console.CASES:
        runners[console_case.fault] = functools.partial(fault_console.run_case, console_case)
    return Suite(runners)


def table(rows: Sequence[Row]) -> str:
    """``faults.md``: the rows as a Markdown table with a verdict line."""
    lines = [
        "# Fault-injection table",
        "",
        "Command: `coilpilot bench faults --out DIR` (bench/faults.py). Robot times in s.",
        "",
        "| fault | expected | reaction | time to safe [s] | max F_c [N] | lost | safe |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        reach = "never" if row.time_to_safe_s is None else f"{row.time_to_safe_s:.3f}"
        force = f"{row.max_fc_n:.1f}" if math.isfinite(row.max_fc_n) else "n/a"
        reaction = row.reaction.replace("|", "/")
        verdict = "yes" if row.safe else "**no**" if row.injected else "not injected"
        lines.append(
            f"| {row.fault} | {row.expected} | {reaction} | {reach} | {force} | "
            f"{row.samples_lost} | {verdict} |"
        )
    unsafe = [row.fault for row in rows if not row.safe and row.injected]
    missed = [row.fault for row in rows if not row.injected]
    lines += ["", f"{sum(row.safe for row in rows)} of {len(rows)} safe."]
    if unsafe:
        lines.append("Not safe: " + "; ".join(unsafe) + ".")
    if missed:
        lines.append("Not injected (the reaction column says why): " + "; ".join(missed) + ".")
    return "\n".join(lines) + "\n"


def run(out: Path, only: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the suite (or the cases named in ``only``), write ``out/faults.json`` and
    ``out/faults.md``; returns the summary figures.

    Raises:
        InvalidInput: ``only`` names an unknown fault (the message lists the known ones).
    """
    runners = suite().runners
    names = list(runners) if not only else list(only)
    unknown = [name for name in names if name not in runners]
    if unknown:
        raise InvalidInput(f"unknown faults {unknown}; known: {list(runners)}")
    rows = [runners[name]() for name in names]
    out.mkdir(parents=True, exist_ok=True)
    (out / "faults.json").write_text(json.dumps([r.as_json() for r in rows], indent=2) + "\n")
    (out / "faults.md").write_text(table(rows))
    return {
        "faults": len(rows),
        "safe": sum(r.safe for r in rows),
        "unsafe": [r.fault for r in rows if not r.safe and r.injected],
        "not_injected": [r.fault for r in rows if not r.injected],
        "out": str(out),
    }


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m bench.faults --out DIR [--only NAME ...] [--list]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="directory for faults.json and faults.md")
    parser.add_argument("--only", nargs="*", default=None, help="run only these fault names")
    parser.add_argument("--list", action="store_true", help="list the fault names and exit")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(suite().runners))
        return
    if args.out is None:
        parser.error("--out DIR is required")
    try:
        emit(run(args.out, args.only), None)
    except InvalidInput as exc:
        parser.error(str(exc))


if __name__ == "__main__":
    main()
