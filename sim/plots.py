"""PNG plots of experiment records, mirroring the paper's Figs. 11, 12, 14, 16 and 17.

matplotlib with the non-interactive Agg backend (no display needed). Every curve is a
recorded series of a run (sim.experiments.Record); the x axis is time since force control
started [s], errors in mm, forces in N, θ in degrees.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from sim import experiments as ex

Records = Mapping[str, ex.Record]


def _series(
    axes: Axes, records: Records, key: str, label: str, scale: float, legend: str = "{}"
) -> None:
    for name, record in records.items():
        s = record.arrays()
        axes.plot(s["t_s"], s[key] * scale, lw=0.8, label=legend.format(name))
    axes.set_ylabel(label)
    axes.grid(alpha=0.3)


def _save(figure: Figure, path: Path) -> Path:
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def errors_figure(
    records: Records, path: Path, title: str, legend: str = "{}", theta: bool = False
) -> Path:
    """e, e_n, e_p (and θ) of several runs, one panel each."""
    keys = [("e", "e [mm]"), ("e_n", "e_n [mm]"), ("e_p", "e_p [mm]")]
    figure, axes = plt.subplots(len(keys) + int(theta), 1, figsize=(7, 2.2 * (3 + theta)))
    panels: Sequence[Axes] = list(np.atleast_1d(axes))
    for panel, (key, label) in zip(panels, keys, strict=False):
        _series(panel, records, key, label, 1e3, legend)
    if theta:
        _series(panels[-1], records, "theta", "θ [deg]", 180.0 / math.pi, legend)
    panels[0].set_title(title)
    panels[0].legend(fontsize=7, ncol=3)
    panels[-1].set_xlabel("time since force control started [s]")
    return _save(figure, path)


def force_error_figure(
    record: ex.Record, path: Path, title: str, move: tuple[float, float] | None = None
) -> Path:
    """(a) commanded F and measured F_c; (b) e, e_n, e_p — Figs. 14 and 17."""
    s = record.arrays()
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5))
    top.plot(s["t_s"], s["force"], lw=0.9, label="commanded F")
    top.plot(s["t_s"], s["contact_force"], lw=0.5, alpha=0.8, label="measured F_c")
    top.set_ylabel("force [N]")
    bottom.plot(s["t_s"], s["e"] * 1e3, lw=0.9, label="e")
    bottom.plot(s["t_s"], s["e_n"] * 1e3, lw=0.7, label="e_n")
    bottom.plot(s["t_s"], s["e_p"] * 1e3, lw=0.7, label="e_p")
    bottom.set_ylabel("error [mm]")
    bottom.set_xlabel("time since force control started [s]")
    for panel in (top, bottom):
        if move is not None:
            panel.axvspan(*move, color="0.85", label="head moving")
        panel.grid(alpha=0.3)
        panel.legend(fontsize=7)
    top.set_title(title)
    return _save(figure, path)


def gains_figure(
    records: Records,
    path: Path,
    title: str = "E4: scheduled force with torque control",
    period_s: float = 0.002,
) -> Path:
    """Fig. 16: (a) e per k_p; (b) |τ_c|/F_c per k_p (filtered as in the metrics)."""
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5))
    for name, record in records.items():
        s = record.arrays()
        top.plot(s["t_s"], s["e"] * 1e3, lw=0.8, label=f"k_p = {name}")
        ratio = ex.torque_ratio_series(s, period_s)
        bottom.plot(s["t_s"], ratio * 1e3, lw=0.7, label=f"k_p = {name}")
    top.set_ylabel("e [mm]")
    bottom.set_ylabel("|τ_c| / F_c [mm]")
    bottom.set_xlabel("time since force control started [s]")
    top.set_title(title)
    for panel in (top, bottom):
        panel.grid(alpha=0.3)
        panel.legend(fontsize=7, ncol=3)
    return _save(figure, path)


def paper_figures(
    records: Mapping[str, Records], out: Path, e5_move_s: float | None = None
) -> list[Path]:
    """The five figures of a paper run into ``out``."""
    e5 = records["E5"][""]
    return [
        errors_figure(records["E1"], out / "fig11_e1.png", "E1: hybrid law vs force only, 20 N"),
        errors_figure(
            records["E2"], out / "fig12_e2.png", "E2: fixed desired force", "{} N", theta=True
        ),
        force_error_figure(records["E3"][""], out / "fig14_e3.png", "E3: scheduled force"),
        gains_figure(records["E4"], out / "fig16_e4.png"),
        force_error_figure(e5, out / "fig17_e5.png", "E5: head moved 7 mm in x and y", e5.move),
    ]


def run_figures(record: ex.Record, out: Path, name: str = "run") -> list[Path]:
    """The figures of one scenario run: force and errors, and |τ_c|/F_c."""
    return [
        force_error_figure(record, out / f"{name}_force_error.png", name, record.move),
        gains_figure({"run": record}, out / f"{name}_torque.png", name),
    ]
