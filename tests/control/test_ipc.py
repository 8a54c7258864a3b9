"""The worker's command messages refuse bad numbers where they are made (issue 8 item 2):
NaN, ±inf, huge, negative, bools and floats where an int belongs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from control import ipc
from control.errors import InvalidInput

TIP = (0.0, 0.0, 0.1)
BAD_INTS = [-1, 1.0, math.nan, math.inf, True, "3", None]
POSES = np.tile(np.eye(4), (6, 1, 1))


def _digitize(**change: object) -> ipc.Digitize:
    return ipc.Digitize(**{"request_id": 1, "point": "nasion", "tip_stylus": TIP, **change})  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", BAD_INTS)
@pytest.mark.parametrize(
    "make",
    [
        lambda bad: ipc.RequestPlan(plan_id=bad),
        lambda bad: _digitize(request_id=bad),
        lambda bad: _digitize(frames=bad),
        lambda bad: ipc.Calibrate(run_id=bad, poses=POSES, T_tool_flange=np.eye(4)),
        lambda bad: ipc.Envelope(command_id=bad, command=ipc.Shutdown()),
    ],
    ids=["RequestPlan.plan_id", "Digitize.request_id", "Digitize.frames", "Calibrate.run_id",
         "Envelope.command_id"],
)  # fmt: skip
def test_an_id_or_count_that_is_not_a_non_negative_int_is_refused_naming_it(make, bad):
    with pytest.raises(InvalidInput, match=r"must be an int"):
        make(bad)


@pytest.mark.parametrize("frames", [0, 121, 10**30])
def test_digitize_frames_outside_1_to_120_are_refused_with_the_range(frames):
    with pytest.raises(InvalidInput, match=r"Digitize.frames must be an int in \[1, 120\]"):
        _digitize(frames=frames)


@given(
    value=st.one_of(
        st.just(math.nan), st.just(math.inf), st.just(-math.inf),
        st.floats(max_value=0.0), st.floats(min_value=30.0001, allow_infinity=False),
    )
)  # fmt: skip
def test_a_digitize_timeout_outside_0_to_30_s_is_refused(value):
    with pytest.raises(InvalidInput, match=r"Digitize\.timeout_s"):
        _digitize(timeout_s=value)


@pytest.mark.parametrize("value", [math.nan, math.inf, 0.0, -0.001, 0.0101, 1e308])
def test_a_digitize_spread_outside_0_to_10_mm_is_refused(value):
    with pytest.raises(InvalidInput, match=r"Digitize\.max_spread_m"):
        _digitize(max_spread_m=value)


@pytest.mark.parametrize(
    "tip", [(math.nan, 0, 0), (0, math.inf, 0), (0, 0), (0, 0, 0, 0), ("a", 0, 0)]
)
def test_a_stylus_tip_that_is_not_a_finite_3_vector_is_refused(tip):
    with pytest.raises(InvalidInput, match="tip_stylus"):
        _digitize(tip_stylus=tip)


def test_a_request_plan_start_flag_must_be_a_bool():
    with pytest.raises(InvalidInput, match="start_in_contact must be a bool"):
        ipc.RequestPlan(plan_id=1, start_in_contact="yes")  # type: ignore[arg-type]


def test_valid_messages_keep_their_values():
    assert ipc.RequestPlan(plan_id=np.int64(7)).plan_id == 7  # numpy ints are ints
    assert type(ipc.RequestPlan(plan_id=np.int64(7)).plan_id) is int
    assert _digitize(frames=120, timeout_s="2.5").timeout_s == 2.5  # type: ignore[arg-type]
