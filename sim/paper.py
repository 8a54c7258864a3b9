"""The paper's experiments E1-E5 (SPEC §7) reproduced on the twin: ``coilpilot experiment paper``.

All five share one preparation (multi-pose calibration through the twin's tracker, landmark
registration with the stylus, the F3 target) and one approach (phases 1-4): the runs branch
from the moment force control starts (sim.experiments.approach_to_contact), so they differ
only in what each experiment varies (SPEC §7):

* E1: the hybrid law against force only, both at a fixed 20 N, no torque control. 20 N, not
  lower: at 5 and 10 N the coil stays on its rim in this twin and SAFETY.md's "error above
  10 mm for 2 s in contact" retracts it (E2 shows this), which would leave nothing to compare.
* E2: fixed 5, 10, 20, 30, 40 N, no torque control.
* E3: the force schedule (eq 12), no torque control.
* E4: the schedule with torque control, k_p = 0, 1, 2, 4, 4.5.
* E5: the schedule with k_p = 4; the head stage moves 7 mm in base x and y at 1 mm/s per
  axis, starting ``e5_move_s`` after force control started; navigation re-estimates the
  target from the tracked headband every frame.

The safety layer runs in every run with the hard caps (limits can only be tightened): a run
the supervisor stops (for example 30 and 40 N, which exceed SAFETY.md's 10 s above 20 N) is
reported with its trip and its shorter duration, never hidden.

:func:`statements` turns the figures into the report's table: each paper statement, the
measured value, and whether it holds; a figure the run is too short for (``--quick``) is
"not assessed", never guessed.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from control import controller as ctl
from control.contact import ForceTorqueParams
from control.force import FixedForce, ForceLaw, ForceSchedule, TorqueParams
from sim import experiments as ex
from sim import plots
from sim.twin import TwinParams
from sim.ur_params import URControllerParams

E2_FORCES_N = (5.0, 10.0, 20.0, 30.0, 40.0)
E4_GAINS = (0.0, 1.0, 2.0, 4.0, 4.5)
E1_FORCE_N = 20.0
PAPER_T5_SPREAD_S = 1.244
"""Paper §VII-C: max − min over k_p of the time to first reach e < 5 mm."""
PAPER_E10_SPREAD_MM = 1.1
"""Paper §VII-C: the error difference between k_p values after 10 s is below this."""


@dataclass(frozen=True)
class PaperConfig:
    """Durations and seed of a paper run.

    Attributes:
        seed: the twin's seed (noise, stylus placement, calibration poses).
        duration_s: force control per run for E1-E4 [s].
        e5_duration_s: force control for E5 [s].
        e5_move_s: when E5's stage move starts, after force control started [s].
        quick: the ``--quick`` durations were used (reported).
        command_latency_periods: the twin's ``URControllerParams.command_latency_periods``
            (``--command-latency``): 0, the twin the constants were identified on, or 1, the
            UR's RTDE timing (reported when not 0).
    """

    seed: int = 0
    duration_s: float = 30.0
    e5_duration_s: float = 40.0
    e5_move_s: float = 10.0
    quick: bool = False
    command_latency_periods: int = 0

    @classmethod
    def of(cls, *, quick: bool, seed: int, command_latency_periods: int = 0) -> PaperConfig:
        """Full durations (30 s, E5 40 s with the move at 10 s) or ``--quick`` ones (12 s,
        E5 22 s with the move at 4 s: E4's figure after 20 s is then not assessed)."""
        latency = command_latency_periods
        if quick:
            return cls(
                seed=seed,
                duration_s=12.0,
                e5_duration_s=22.0,
                e5_move_s=4.0,
                quick=True,
                command_latency_periods=latency,
            )
        return cls(seed=seed, command_latency_periods=latency)


def _params(profile: FixedForce | ForceSchedule, law: ForceLaw, k_p: float) -> ctl.ControllerParams:
    force = ForceTorqueParams(profile=profile, law=law, torque=TorqueParams(k_p))
    return ctl.ControllerParams(force=force)


def runs(config: PaperConfig) -> dict[str, dict[str, ex.ExperimentConfig]]:
    """Every run of E1-E5 as an ExperimentConfig, keyed as in results.json."""
    ur = URControllerParams(command_latency_periods=config.command_latency_periods)
    base = ex.ExperimentConfig(
        twin=TwinParams(ur=ur, seed=config.seed), duration_s=config.duration_s
    )

    def with_(
        profile: FixedForce | ForceSchedule, law: ForceLaw = ForceLaw.HYBRID, k_p: float = 0.0
    ) -> ex.ExperimentConfig:
        return replace(base, controller=_params(profile, law, k_p))

    move = ex.StageMove(start_s=config.e5_move_s, displacement_m=(0.007, 0.007, 0.0))
    e5 = replace(with_(ForceSchedule(), k_p=4.0), stage=move, duration_s=config.e5_duration_s)
    return {
        "E1": {
            "hybrid": with_(FixedForce(E1_FORCE_N)),
            "force_only": with_(FixedForce(E1_FORCE_N), ForceLaw.FORCE_ONLY),
        },
        "E2": {f"{f:g}": with_(FixedForce(f)) for f in E2_FORCES_N},
        "E3": {"": with_(ForceSchedule())},
        "E4": {f"{k:g}": with_(ForceSchedule(), k_p=k) for k in E4_GAINS},
        "E5": {"": e5},
    }


@dataclass(frozen=True)
class PaperResult:
    """Everything a paper run produced (records for the plots, figures for the files)."""

    config: PaperConfig
    records: dict[str, dict[str, ex.Record]]
    results: dict[str, Any]


def run_paper(config: PaperConfig, progress: Callable[[str], None] | None = None) -> PaperResult:
    """Prepare once, approach once, then run every branch of E1-E5.

    Raises:
        InvalidInput: preparation failed or force control never started (with the cause).
    """
    say = progress or (lambda _: None)
    started = time.perf_counter()
    plan = runs(config)
    first = plan["E3"][""]
    say("calibrating and registering through the twin")
    prepared = ex.prepare(first)
    say("approaching the F3 target (phases 1-4)")
    branch = ex.approach_to_contact(first, prepared)
    records: dict[str, dict[str, ex.Record]] = {}
    figures: dict[str, Any] = {}
    for experiment, cases in plan.items():
        records[experiment], figures[experiment] = {}, {}
        for key, case in cases.items():
            say(f"{experiment} {key}".strip())
            record = ex.run_from(branch, case)
            records[experiment][key] = record
            figures[experiment][key] = ex.metrics(record, case.controller.period_s)
    results: dict[str, Any] = {
        name: (value[""] if set(value) == {""} else value) for name, value in figures.items()
    }
    results["statements"] = statements(results, config)
    results["meta"] = {
        "seed": config.seed,
        "quick": config.quick,
        "command_latency_periods": config.command_latency_periods,
        "duration_s": config.duration_s,
        "e5_duration_s": config.e5_duration_s,
        "e5_move_s": config.e5_move_s,
        "e1_force_n": E1_FORCE_N,
        "preparation": prepared.report,
        "approach_events": [
            {"t_s": round(t, 3), "event": event} for t, event in branch.record.events
        ],
        "wall_s": round(time.perf_counter() - started, 1),
    }
    return PaperResult(config, records, results)


# --------------------------------------------------------------------------- statements


def _row(
    experiment: str, statement: str, paper: str, measured: str, holds: bool | None, note: str = ""
) -> dict[str, Any]:
    return {
        "experiment": experiment,
        "statement": statement,
        "paper": paper,
        "measured": measured,
        "holds": holds,
        "note": note,
    }


def _fmt(value: float | None, unit: str) -> str:
    return "never" if value is None else f"{value:g} {unit}"


def _or_inf(value: float | None) -> float:
    return math.inf if value is None else float(value)


def statements(results: Mapping[str, Any], config: PaperConfig) -> list[dict[str, Any]]:
    """Each SPEC §7 statement with our figure and a verdict (module docstring)."""
    rows = []
    h, f = results["E1"]["hybrid"], results["E1"]["force_only"]
    rows.append(
        _row(
            "E1",
            "e is smaller with the hybrid law than with force only",
            "Fig. 11(a)-(b)",
            f"final e {h['e_final_mm']} mm (hybrid) vs {f['e_final_mm']} mm (force only)",
            h["e_final_mm"] < f["e_final_mm"],
        )
    )
    gain_n = abs(f["en_final_mm"]) - abs(h["en_final_mm"])
    gain_p = f["ep_final_mm"] - h["ep_final_mm"]
    rows.append(
        _row(
            "E1",
            "the hybrid law corrects e_n more than e_p",
            "Fig. 11(c)-(f)",
            f"hybrid's reduction of final |e_n| {gain_n:.3f} mm, of final e_p {gain_p:.3f} mm",
            gain_n > gain_p,
            "with SPEC's definitions F2 is perpendicular to F1, so the hybrid term acts on e_p",
        )
    )
    e2 = results["E2"]
    times = [(float(k), e2[k]["t_to_5mm_s"]) for k in sorted(e2, key=float)]
    ordered = all(_or_inf(b) <= _or_inf(a) for (_, a), (_, b) in itertools.pairwise(times))
    faster = _or_inf(times[-1][1]) < _or_inf(times[0][1])
    rows.append(
        _row(
            "E2",
            "a larger desired force reduces e faster",
            "Fig. 12(a)",
            "time to e < 5 mm: " + ", ".join(f"{force:g} N {_fmt(t, 's')}" for force, t in times),
            ordered and faster,
            "runs the safety layer stopped: "
            + (
                ", ".join(
                    f"{k} N ({e2[k]['safety_trips'][0]['kind']} at "
                    f"{e2[k]['safety_trips'][0]['t_s']} s)"
                    for k in sorted(e2, key=float)
                    if e2[k]["safety_trips"]
                )
                or "none"
            ),
        )
    )
    small = all(e2[k]["en_mean_abs_mm"] < 0.5 * e2[k]["ep_mean_mm"] for k in e2)
    rows.append(
        _row(
            "E2",
            "e_n is much smaller than e_p during the experiment",
            "Fig. 12(a)-(c)",
            "mean |e_n| / mean e_p: "
            + ", ".join(
                f"{k} N {e2[k]['en_mean_abs_mm']:.2f}/{e2[k]['ep_mean_mm']:.2f} mm"
                for k in sorted(e2, key=float)
            ),
            small,
            "holds means |e_n| < 0.5 e_p for every force; in the twin the first contact is on "
            "the coil's rim with the centre short of the target along the axis, so e starts "
            "as e_n",
        )
    )
    e3 = results["E3"]
    rows.append(
        _row(
            "E3",
            "e converges under 3 mm",
            "Fig. 14(a)",
            f"final e {e3['e_final_mm']} mm; first under 3 mm at {_fmt(e3['t_to_3mm_s'], 's')}",
            e3["e_final_mm"] < 3.0,
        )
    )
    rows.append(
        _row(
            "E3",
            "the force is above 20 N for less than 10 s",
            "Fig. 14(b), abstract",
            f"{e3['t_above_20n_s']} s above 20 N",
            e3["t_above_20n_s"] < 10.0,
        )
    )
    e4 = results["E4"]
    gains = sorted(e4, key=float)
    t5 = [e4[k]["t_to_5mm_s"] for k in gains]
    spread = None if any(t is None for t in t5) else max(t5) - min(t5)
    rows.append(
        _row(
            "E4",
            "the time to first reach e < 5 mm varies little with k_p",
            f"spread {PAPER_T5_SPREAD_S} s",
            "spread "
            + _fmt(None if spread is None else round(spread, 3), "s")
            + " ("
            + ", ".join(f"k_p {k}: {_fmt(t, 's')}" for k, t in zip(gains, t5, strict=True))
            + ")",
            None if spread is None else spread <= PAPER_T5_SPREAD_S,
            "holds means a spread no larger than the paper's",
        )
    )
    e10 = [e4[k]["e_at_10s_mm"] for k in gains]
    spread10 = None if any(v is None for v in e10) else max(e10) - min(e10)
    rows.append(
        _row(
            "E4",
            "after 10 s the errors of all k_p differ by less than 1.1 mm",
            f"< {PAPER_E10_SPREAD_MM} mm",
            "not assessed" if spread10 is None else f"spread {spread10:.3f} mm",
            None if spread10 is None else spread10 < PAPER_E10_SPREAD_MM,
        )
    )
    ratio = {k: e4[k]["tau_over_fc_mm_after_20s"] for k in gains}
    lower = [k for k in gains if float(k) < 4.0]
    assessed = ratio["4"] is not None and all(ratio[k] is not None for k in lower)
    rows.append(
        _row(
            "E4",
            "k_p = 4 gives a lower |τ_c|/F_c after 20 s than smaller k_p",
            "Fig. 16(b)",
            "not assessed: runs shorter than 20 s"
            if not assessed
            else ", ".join(f"k_p {k}: {ratio[k]} mm" for k in gains),
            None if not assessed else all(ratio["4"] < ratio[k] for k in lower),
            f"|τ_c| and F_c averaged over {ex.TORQUE_FILTER_S * 1e3:g} ms before the ratio",
        )
    )
    std4, std45 = e4["4"]["fc_std_final_n"], e4["4.5"]["fc_std_final_n"]
    rows.append(
        _row(
            "E4",
            "k_p above 4 oscillates",
            "Fig. 16(b)",
            f"std of F_c over the last {ex.FINAL_WINDOW_S:g} s: {std45} N at k_p 4.5 vs "
            f"{std4} N at 4",
            std45 > std4,
        )
    )
    e5 = results["E5"]
    kept = e5.get("contact_kept_fraction")
    rows.append(
        _row(
            "E5",
            "F_c does not drop abruptly while the head moves (contact kept)",
            "Fig. 17(a)",
            f"contact kept {kept} of the move; lowest F_c ({ex.FORCE_FILTER_S * 1e3:g} ms "
            f"average) {e5.get('min_fc_during_move_n')} N",
            None
            if kept is None
            else kept >= 0.99 and e5["min_fc_during_move_n"] >= ex.CONTACT_FORCE_KEPT_N,
            f"kept: averaged F_c ≥ {ex.CONTACT_FORCE_KEPT_N:g} N in at least 99 % of the cycles",
        )
    )
    after = e5.get("e_after_move_final_mm")
    rows.append(
        _row(
            "E5",
            "the coil reaches the new target",
            "Fig. 17(b)",
            f"final e {_fmt(after, 'mm')}; under 3 mm "
            f"{_fmt(e5.get('t_to_3mm_after_retarget_s'), 's')} after the move ended",
            None if after is None else after < 3.0,
        )
    )
    if config.quick:
        for row in rows:
            row["note"] = (row["note"] + "; " if row["note"] else "") + "--quick durations"
    if config.command_latency_periods:
        for row in rows:
            row["note"] = (row["note"] + "; " if row["note"] else "") + (
                f"commands {config.command_latency_periods} period(s) late"
            )
    return rows


# --------------------------------------------------------------------------- report


def _verdict(holds: bool | None) -> str:
    return "not assessed" if holds is None else ("holds" if holds else "does not hold")


def _cell(text: str) -> str:
    """A Markdown table cell: a literal ``|`` (as in |e_n|) must not split the cell."""
    return str(text).replace("|", "\\|")


def report_markdown(result: PaperResult) -> str:
    """``report.md``: the statements table, then the key figures of every run."""
    r, c = result.results, result.config
    meta = r["meta"]
    prep = meta["preparation"]
    lines = [
        "# The paper's experiments on the CoilPilot twin",
        "",
        f"Seed {c.seed}; force control {c.duration_s:g} s per run (E5 {c.e5_duration_s:g} s, "
        f"head move at {c.e5_move_s:g} s){' — --quick durations' if c.quick else ''}; "
        + (
            f"the twin applies each realtime command {c.command_latency_periods} control "
            "period(s) late (URControllerParams.command_latency_periods); "
            if c.command_latency_periods
            else ""
        )
        + f"wall time {meta['wall_s']} s. Generated by `coilpilot experiment paper`; every "
        "figure below was computed in this run.",
        "",
        "Preparation through the twin: multi-pose calibration "
        f"({prep.get('calibration_poses')} poses, RMS {prep.get('calibration_rms_mm')} mm, "
        f"error at the target {prep.get('calibration_error_at_target_mm')} mm), landmarks "
        f"digitized with the stylus (RMS error {prep.get('landmark_error_rms_mm')} mm), "
        f"F3 target {prep.get('target_error_mm')} mm from the true F3. Force control "
        f"started after: {'; '.join(e['event'] for e in meta['approach_events'])}.",
        "",
        "The twin's force-mode damping constants were identified from E4's statements (k_p = 4 "
        "stable, docs/twin.md): those rows are a fit, not independent evidence.",
        "",
        "## Statements",
        "",
        "| exp | paper's statement | paper | measured here | verdict | note |",
        "|---|---|---|---|---|---|",
    ]
    for row in r["statements"]:
        cells = [row["experiment"], row["statement"], row["paper"], row["measured"]]
        cells += [f"**{_verdict(row['holds'])}**", row["note"]]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    lines += [
        "",
        "## Runs",
        "",
        "| run | end | e0 mm | e final mm | e_n / e_p final mm | t<5 mm s | t<3 mm s | "
        ">20 N s | F_c final N (σ) | max F_c N | τ/F after 20 s mm | safety trips |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for experiment in ("E1", "E2", "E3", "E4", "E5"):
        value = r[experiment]
        cases = {"": value} if "e0_mm" in value else value
        for key, m in cases.items():
            name = f"{experiment} {key}".strip()
            trips = "; ".join(f"{t['kind']} at {t['t_s']} s" for t in m["safety_trips"]) or "—"
            lines.append(
                f"| {name} | {m['end']} | {m['e0_mm']} | {m['e_final_mm']} | "
                f"{m['en_final_mm']} / {m['ep_final_mm']} | {m['t_to_5mm_s']} | "
                f"{m['t_to_3mm_s']} | {m['t_above_20n_s']} | {m['fc_final_n']} "
                f"({m['fc_std_final_n']}) | {m['max_fc_n']} | {m['tau_over_fc_mm_after_20s']} | "
                f"{trips} |"
            )
    e5 = r["E5"]
    lines += [
        "",
        f"E5: move {e5.get('move_start_s')}-{e5.get('move_end_s')} s, contact kept "
        f"{e5.get('contact_kept_fraction')}, lowest F_c {e5.get('min_fc_during_move_n')} N, "
        f"largest e during the move {e5.get('max_e_during_move_mm')} mm, under 3 mm "
        f"{e5.get('t_to_3mm_after_retarget_s')} s after it, final e "
        f"{e5.get('e_after_move_final_mm')} mm.",
        "",
        "Plots: fig11_e1.png, fig12_e2.png, fig14_e3.png, fig16_e4.png, fig17_e5.png.",
        "",
    ]
    return "\n".join(lines)


def write_outputs(result: PaperResult, out: Path) -> list[Path]:
    """Write results.json, report.md and the plots into ``out``; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "results.json", out / "report.md"]
    written[0].write_text(json.dumps(result.results, indent=2, allow_nan=False) + "\n")
    written[1].write_text(report_markdown(result))
    written += plots.paper_figures(result.records, out, result.config.e5_move_s)
    return written
