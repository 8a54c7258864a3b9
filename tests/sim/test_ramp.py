"""sim/ramp.py: the profile of the twin's ramped faults (property tests)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim.ramp import ramp_fraction

times = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
durations = st.one_of(st.just(0.0), st.floats(min_value=1e-6, max_value=1e3))


@given(times, times, durations)
def test_the_fraction_is_0_before_the_start_1_after_the_ramp_and_in_between_linear(t, at, d):
    k = ramp_fraction(t, at, d)
    assert 0.0 <= k <= 1.0
    if t < at:
        assert k == 0.0
    elif t >= at + d:
        assert k == 1.0
    else:
        assert k == pytest.approx((t - at) / d)


@given(times, times, times, durations)
def test_the_fraction_never_goes_back(t1, t2, at, d):
    early, late = sorted((t1, t2))
    assert ramp_fraction(early, at, d) <= ramp_fraction(late, at, d)


def test_a_zero_duration_is_a_step_at_the_start():
    assert (ramp_fraction(0.999, 1.0, 0.0), ramp_fraction(1.0, 1.0, 0.0)) == (0.0, 1.0)
