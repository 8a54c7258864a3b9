"""The time profile shared by the twin's ramped faults (a stage move, an F/T drift)."""

from __future__ import annotations


def ramp_fraction(t_s: float, at_s: float, duration_s: float) -> float:
    """How much of a change that starts at ``at_s`` [s] and ramps in linearly over
    ``duration_s`` [s] has happened at ``t_s`` [s]: 0 before ``at_s``, 1 from
    ``at_s + duration_s`` on (``duration_s`` 0: a step at ``at_s``).

    Trusted inputs (finite, ``duration_s`` ≥ 0: the faults check them when built).
    """
    if t_s < at_s:
        return 0.0
    if duration_s == 0.0:
        return 1.0
    return min((t_s - at_s) / duration_s, 1.0)
