"""The treatment-session state machine: the documented table, refusals, safety, timeouts.

``expected`` below restates the module docstring's table independently of the code; every
(state, event) pair is checked against it, exhaustively over a set of reachable sessions and by
random walks (hypothesis).
"""

from __future__ import annotations

import itertools
import pickle
from collections.abc import Callable
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.controller import Phase
from control.errors import InvalidInput
from control.safety.violations import Reaction
from control.session import (
    COMMANDS,
    EVENT_TYPES,
    MOVING_STATES,
    STOP_EVENTS,
    Calibrated,
    Cancel,
    Confirm,
    ConfirmTimedOut,
    ContactDetected,
    ControllerFault,
    Event,
    Finish,
    ForceControlStarted,
    Hold,
    HoldTimedOut,
    IllegalTransition,
    PlanReady,
    Prerequisite,
    Registered,
    Reset,
    Resume,
    Retract,
    Retracted,
    RetractStarted,
    RetractTimedOut,
    RobotStopped,
    SafetyTrip,
    Session,
    SessionParams,
    SessionState,
    StaleConfirmation,
    Stop,
    TargetSet,
    Transition,
    WorkerLost,
    allowed,
    apply,
    event_for_phase,
    new_session,
    tick,
)

S = SessionState
NO_TIMEOUTS = SessionParams(confirm_timeout_s=1e6, hold_timeout_s=1e6, retract_timeout_s=1e6)
"""Limits far beyond any test's clock, so that only the timeout tests see timeouts."""
DT = 0.01
SETUP = {S.IDLE, S.CALIBRATED, S.REGISTERED, S.TARGET_SET}
TRIP = "contact force 50.0 N above the 45 N abort limit"


def run(events: list[Event], session: Session | None = None) -> Session:
    """Apply ``events`` one every DT seconds."""
    s = session if session is not None else new_session(0.0, NO_TIMEOUTS)
    for event in events:
        s = apply(s, event, s.t_s + DT)
    return s


SETUP_DONE = [Calibrated(1), Registered(2), TargetSet(3)]
PLANNED = [*SETUP_DONE, PlanReady(4)]
APPROACHING = [*PLANNED, Confirm("ana", 4)]
ZEROING = [*APPROACHING, ContactDetected()]
IN_CONTACT = [*ZEROING, ForceControlStarted()]

RECIPES: dict[str, list[Event]] = {
    "idle": [],
    "calibrated": [Calibrated(1)],
    "registered, calibrated": [Calibrated(1), Registered(2)],
    "registered, not calibrated": [Registered(2)],
    "target set, not calibrated": [Registered(2), TargetSet(3)],
    "target set": SETUP_DONE,
    "planned": PLANNED,
    "planned in contact": [*SETUP_DONE, PlanReady(4, starts_in_contact=True)],
    "approaching": APPROACHING,
    "zeroing": ZEROING,
    "zeroing from a start in contact": [
        *SETUP_DONE,
        PlanReady(4, starts_in_contact=True),
        Confirm("ana", 4),
    ],
    "in contact": IN_CONTACT,
    "hold from approaching": [*APPROACHING, Hold()],
    "hold from zeroing": [*ZEROING, Hold()],
    "hold from in contact": [*IN_CONTACT, Hold()],
    "retracting (operator)": [*IN_CONTACT, Retract()],
    "retracting (fault)": [*IN_CONTACT, SafetyTrip(TRIP, Reaction.RETRACT)],
    "done": [*IN_CONTACT, Finish(), Retracted()],
    "fault": [*IN_CONTACT, Stop()],
    "fault after a fault retract": [*IN_CONTACT, RetractStarted(TRIP), Retracted()],
    "target set after a fault": [*IN_CONTACT, Stop(), Reset()],
}
SESSIONS = {name: run(events) for name, events in RECIPES.items()}


def examples(session: Session) -> list[Event]:
    """At least one instance of every event type, with the payload variants that matter."""
    plan = session.plan_id if session.plan_id is not None else 4
    return [
        Calibrated(11),
        Registered(12),
        TargetSet(13),
        PlanReady(14),
        PlanReady(14, starts_in_contact=True),
        Cancel(),
        Confirm("ana", plan),
        Hold(),
        Resume(),
        Retract(),
        Finish(),
        Stop(),
        Reset(),
        Reset(frozenset({Prerequisite.CALIBRATION})),
        Reset(frozenset({Prerequisite.REGISTRATION})),
        Reset(frozenset({Prerequisite.TARGET, Prerequisite.PLAN})),
        ContactDetected(),
        ForceControlStarted(),
        RetractStarted(TRIP),
        Retracted(),
        ControllerFault("no contact within the overshoot"),
        *(SafetyTrip(f"trip at {r.name}", r) for r in Reaction if r is not Reaction.NONE),
        WorkerLost(),
        RobotStopped("protective stop"),
        ConfirmTimedOut(31.0),
        HoldTimedOut(61.0),
        RetractTimedOut(6.0),
    ]


def test_examples_cover_every_event_type():
    assert {type(e) for e in examples(SESSIONS["idle"])} == EVENT_TYPES


def setup_of(cal: int | None, reg: int | None, target: int | None) -> SessionState:
    if target is not None:
        return S.TARGET_SET
    if reg is not None:
        return S.REGISTERED
    return S.IDLE if cal is None else S.CALIBRATED


def expected(s: Session, e: Event) -> SessionState | None:
    """The documented next state, or None where the event must be refused."""
    state, held = s.state, s.held_from
    cal, reg, target = s.calibration_id, s.registration_id, s.target_id
    editable = state in SETUP or state is S.PLANNED
    if type(e) in STOP_EVENTS:
        if state is S.PLANNED:
            return S.TARGET_SET
        if state not in MOVING_STATES:
            return state
        reaction = e.reaction if isinstance(e, SafetyTrip) else Reaction.PROTECTIVE_STOP
        if reaction is Reaction.PROTECTIVE_STOP:
            return S.FAULT
        if reaction <= Reaction.HOLD or state is S.RETRACTING:
            return state
        if reaction is Reaction.RETRACT or S.IN_CONTACT in (state, held):
            return S.RETRACTING
        return S.FAULT
    if isinstance(e, Calibrated):
        return setup_of(e.calibration_id, reg, target) if editable else None
    if isinstance(e, Registered):
        return setup_of(cal, e.registration_id, None) if editable else None
    if isinstance(e, TargetSet):
        return S.TARGET_SET if editable and reg is not None else None
    if isinstance(e, PlanReady):
        ok = state in (S.TARGET_SET, S.PLANNED) and cal is not None
        return S.PLANNED if ok else None
    if isinstance(e, Cancel | ConfirmTimedOut):
        return S.TARGET_SET if state is S.PLANNED else None
    if isinstance(e, Confirm):
        if state is not S.PLANNED:
            return None
        return S.ZEROING if s.starts_in_contact else S.APPROACHING
    if isinstance(e, Hold):
        return S.HOLD if state in (S.APPROACHING, S.ZEROING, S.IN_CONTACT) else None
    if isinstance(e, Resume):
        return held if state is S.HOLD else None
    if isinstance(e, Retract):
        ok = state in (S.APPROACHING, S.ZEROING, S.IN_CONTACT, S.HOLD)
        return S.RETRACTING if ok else None
    if isinstance(e, Finish):
        return S.RETRACTING if S.IN_CONTACT in (state, held) else None
    if isinstance(e, HoldTimedOut):
        return S.RETRACTING if state is S.HOLD else None
    if isinstance(e, ContactDetected):
        if state is S.APPROACHING:
            return S.ZEROING
        return S.HOLD if held is S.APPROACHING else None
    if isinstance(e, ForceControlStarted):
        if state is S.ZEROING:
            return S.IN_CONTACT
        return S.HOLD if held is S.ZEROING else None
    if isinstance(e, RetractStarted):
        return S.RETRACTING if state in MOVING_STATES else None
    if isinstance(e, Retracted):
        if state is S.RETRACTING:
            return S.DONE if s.cause is None else S.FAULT
        return state if state in (S.DONE, S.FAULT) else None
    if isinstance(e, RetractTimedOut):
        return S.FAULT if state is S.RETRACTING else None
    if isinstance(e, Reset):
        if state not in (S.DONE, S.FAULT):
            return None
        keep_reg = None if Prerequisite.REGISTRATION in e.redo else reg
        keep_target = None if keep_reg is None or Prerequisite.TARGET in e.redo else target
        keep_cal = None if Prerequisite.CALIBRATION in e.redo else cal
        return setup_of(keep_cal, keep_reg, keep_target)
    raise AssertionError(f"the test's table misses {e!r}")


def check_against_table(s: Session, e: Event) -> Session | None:
    """Apply ``e`` and check the outcome against :func:`expected`; the new session or None."""
    want = expected(s, e)
    if want is None:
        with pytest.raises(IllegalTransition) as refused:
            apply(s, e, s.t_s + DT)
        message = str(refused.value)
        assert s.state.name in message and repr(e) in message
        assert refused.value.allowed == allowed(s)
        for kind in allowed(s):
            assert kind.__name__ in message
        assert type(e) not in allowed(s)
        return None
    after = apply(s, e, s.t_s + DT)
    assert after.state is want
    assert type(e) in allowed(s)
    return after


CASES = [(name, e) for name, s in SESSIONS.items() for e in examples(s)]


@pytest.mark.parametrize(("name", "event"), CASES, ids=[f"{n}: {e!r}" for n, e in CASES])
def test_every_state_and_event_gives_the_documented_state_or_raises(name, event):
    check_against_table(SESSIONS[name], event)


def test_recipes_reach_every_state():
    assert {s.state for s in SESSIONS.values()} == set(SessionState)


@st.composite
def walks(draw: st.DrawFn) -> Session:
    """A session reached from a recipe by up to 12 random events of any type."""
    s = SESSIONS[draw(st.sampled_from(sorted(SESSIONS)))]
    for _ in range(draw(st.integers(0, 12))):
        event = draw(st.sampled_from(examples(s)))
        after = check_against_table(s, event)
        s = s if after is None else after
    return s


@settings(max_examples=300, deadline=None)
@given(walks(), st.data())
def test_random_walks_follow_the_documented_table(session, data):
    check_against_table(session, data.draw(st.sampled_from(examples(session))))


@settings(max_examples=200, deadline=None)
@given(walks(), st.data())
def test_stop_class_events_never_raise_where_the_robot_may_move(session, data):
    moving = session.state in MOVING_STATES
    event = data.draw(st.sampled_from([e for e in examples(session) if type(e) in STOP_EVENTS]))
    after = apply(session, event, session.t_s + DT)
    if moving and isinstance(event, Stop):
        assert after.state is S.FAULT
        assert after.cause is not None and after.cause.endswith("stopped by the operator")


def test_stop_class_events_are_allowed_in_every_state():
    for s in SESSIONS.values():
        assert allowed(s) >= STOP_EVENTS


@pytest.mark.parametrize("name", ["idle", "target set", "done", "fault"])
def test_a_stop_where_nothing_moves_is_recorded_and_changes_nothing_else(name):
    s = SESSIONS[name]
    after = apply(s, Stop(), s.t_s + DT)
    assert after.history[-1] == Transition(s.t_s + DT, s.state, s.state, Stop())
    assert after == Session(**{**vars(s), "t_s": s.t_s + DT, "history": after.history})


def test_a_stop_in_planned_drops_the_preview():
    after = run([Stop()], SESSIONS["planned"])
    assert after.state is S.TARGET_SET and after.plan_id is None
    assert after.target_id == 3


END_EVENTS = [Retracted(), ControllerFault("stopped"), RobotStopped("protective stop")]


@settings(max_examples=200, deadline=None)
@given(walks(), st.lists(st.sampled_from(END_EVENTS), max_size=4))
def test_a_stop_then_the_controllers_end_events_leave_nothing_moving(session, ends):
    # The controller runs, and so reports its end, only where the robot may move.
    was_moving = session.state in MOVING_STATES
    after = run([Stop(), *(ends if was_moving else [])], session)
    assert after.state not in MOVING_STATES
    if was_moving:
        assert after.state in (S.DONE, S.FAULT)


# Prerequisites and invalidation.


def test_a_new_calibration_drops_the_plan_and_keeps_registration_and_target():
    after = run([Calibrated(9)], SESSIONS["planned"])
    assert after.state is S.TARGET_SET
    assert (after.calibration_id, after.registration_id, after.target_id) == (9, 2, 3)
    assert after.plan_id is None and after.missing == {Prerequisite.PLAN}


def test_a_new_registration_drops_the_target_and_the_plan():
    after = run([Registered(9)], SESSIONS["planned"])
    assert after.state is S.REGISTERED
    assert (after.calibration_id, after.registration_id) == (1, 9)
    assert after.missing == {Prerequisite.TARGET, Prerequisite.PLAN}


def test_a_new_target_drops_the_plan():
    after = run([TargetSet(9)], SESSIONS["planned"])
    assert (after.state, after.target_id, after.plan_id) == (S.TARGET_SET, 9, None)


def test_calibration_may_come_after_registration_and_target():
    s = SESSIONS["target set, not calibrated"]
    assert s.state is S.TARGET_SET and s.missing == {Prerequisite.CALIBRATION, Prerequisite.PLAN}
    with pytest.raises(IllegalTransition, match="calibrate first"):
        apply(s, PlanReady(4), s.t_s + DT)
    after = run([Calibrated(1), PlanReady(4)], s)
    assert after.state is S.PLANNED and after.missing == frozenset()


def test_a_target_needs_a_registration():
    with pytest.raises(IllegalTransition, match="register first"):
        run([TargetSet(3)], SESSIONS["calibrated"])


def test_setup_cannot_change_while_the_robot_may_move_or_after_the_end():
    for name in ("approaching", "in contact", "hold from in contact", "done", "fault"):
        for event in (Calibrated(9), Registered(9), TargetSet(9), PlanReady(9)):
            with pytest.raises(IllegalTransition):
                run([event], SESSIONS[name])


@pytest.mark.parametrize(
    ("redo", "ids"),
    [
        (frozenset(), (1, 2, 3)),
        (frozenset({Prerequisite.CALIBRATION}), (None, 2, 3)),
        (frozenset({Prerequisite.TARGET}), (1, 2, None)),
        (frozenset({Prerequisite.REGISTRATION}), (1, None, None)),
        (frozenset({"calibration", "plan"}), (None, 2, 3)),
    ],
)
def test_reset_keeps_what_is_still_valid_and_never_the_plan(redo, ids):
    for name in ("done", "fault"):
        after = run([Reset(redo)], SESSIONS[name])
        assert (after.calibration_id, after.registration_id, after.target_id) == ids
        assert after.plan_id is None and after.cause is None and after.confirmed_by is None


def test_a_confirm_must_name_the_preview_shown():
    s = run([PlanReady(5)], SESSIONS["planned"])
    with pytest.raises(StaleConfirmation, match=r"names plan 4 but the preview .* is plan 5"):
        apply(s, Confirm("ana", 4), s.t_s + DT)
    after = run([Confirm("ana", 5)], s)
    assert (after.state, after.confirmed_by, after.plan_id) == (S.APPROACHING, "ana", 5)


def test_a_plan_that_starts_in_contact_begins_at_zeroing():
    assert SESSIONS["zeroing from a start in contact"].state is S.ZEROING


def test_ui_buttons_in_contact():
    assert allowed(SESSIONS["in contact"]) & COMMANDS == {Hold, Retract, Finish, Stop}
    assert allowed(SESSIONS["hold from approaching"]) & COMMANDS == {Resume, Retract, Stop}


# HOLD.


@pytest.mark.parametrize("name", ["approaching", "zeroing", "in contact"])
def test_hold_then_resume_returns_to_the_state_paused(name):
    s = SESSIONS[name]
    held = run([Hold()], s)
    assert (held.state, held.held_from) == (S.HOLD, s.state)
    resumed = run([Resume()], held)
    assert (resumed.state, resumed.held_from) == (s.state, None)


def test_a_holds_reason_is_kept_while_held_and_ends_with_the_hold():
    why = "no console watches: the console of op went silent"
    held = run([Hold(reason=why)], SESSIONS["approaching"])
    assert (held.state, held.held_because) == (S.HOLD, why)
    assert run([ContactDetected()], held).held_because == why  # still held, still why
    for ending in ([Resume()], [Retract()], [Stop()], [HoldTimedOut(61.0)]):
        after = run(ending, held)
        assert after.state is not S.HOLD and after.held_because is None, ending
    assert run([Hold()], SESSIONS["in contact"]).held_because is None  # the operator's own


@pytest.mark.parametrize("reason", ["", "   ", 3])
def test_a_hold_reason_must_be_words(reason):
    with pytest.raises(InvalidInput, match=r"Hold\.reason must be a non-empty string"):
        Hold(reason=reason)


def test_a_held_because_outside_hold_is_refused():
    with pytest.raises(InvalidInput, match="held_because is set only in HOLD"):
        replace(SESSIONS["approaching"], held_because="why")


def test_controller_progress_during_a_hold_moves_the_state_held():
    s = run([ContactDetected(), ForceControlStarted()], SESSIONS["hold from approaching"])
    assert (s.state, s.held_from) == (S.HOLD, S.IN_CONTACT)
    assert run([Resume()], s).state is S.IN_CONTACT
    assert run([Finish()], s).state is S.RETRACTING


def test_a_retract_is_never_paused():
    with pytest.raises(IllegalTransition, match="RETRACTING"):
        run([Hold()], SESSIONS["retracting (operator)"])


# Retract and fault.


def test_an_operator_retract_ends_in_done():
    s = run([Retracted()], SESSIONS["retracting (operator)"])
    assert (s.state, s.cause) == (S.DONE, None)


def test_a_fault_caused_retract_ends_in_fault_with_its_cause():
    s = SESSIONS["retracting (fault)"]
    assert s.cause == TRIP
    after = run([RetractStarted("retract: " + TRIP), Retracted()], s)
    assert (after.state, after.cause) == (S.FAULT, TRIP)


def test_a_trip_during_an_operator_retract_makes_it_end_in_fault():
    s = run(
        [SafetyTrip("head jump 12 mm", Reaction.STOP_REPLAN)], SESSIONS["retracting (operator)"]
    )
    assert (s.state, s.cause) == (S.RETRACTING, "head jump 12 mm")
    s = run([SafetyTrip(TRIP, Reaction.RETRACT), Retracted()], s)
    assert (s.state, s.cause) == (S.FAULT, "head jump 12 mm")


def test_a_stop_during_a_fault_retract_keeps_both_causes():
    s = run([Stop()], SESSIONS["retracting (fault)"])
    assert (s.state, s.cause) == (S.FAULT, f"{TRIP}; then stopped by the operator")


def test_the_controllers_report_of_a_stop_finds_the_session_already_in_fault():
    # The worker applies the operator's Stop first; the controller's RETRACT -> FAULT that
    # the stop causes maps to Retracted, which FAULT records without changing anything.
    s = run([Stop()], SESSIONS["retracting (operator)"])
    event = event_for_phase(Phase.RETRACT, Phase.FAULT, cause="stopped by the operator")
    assert event == Retracted()
    after = run([event], s)
    assert (after.state, after.cause) == (S.FAULT, "stopped by the operator")


@pytest.mark.parametrize(
    ("name", "reaction", "state"),
    [
        ("approaching", Reaction.STOP_REPLAN, S.FAULT),
        ("zeroing", Reaction.STOP_REPLAN, S.FAULT),
        ("in contact", Reaction.STOP_REPLAN, S.RETRACTING),
        ("hold from in contact", Reaction.STOP_REPLAN, S.RETRACTING),
        ("hold from approaching", Reaction.STOP_REPLAN, S.FAULT),
        ("approaching", Reaction.RETRACT, S.RETRACTING),
        ("in contact", Reaction.PROTECTIVE_STOP, S.FAULT),
        ("in contact", Reaction.HOLD, S.IN_CONTACT),
        ("approaching", Reaction.BLOCK_NEW_MOTION, S.APPROACHING),
    ],
)
def test_safety_trips_act_as_the_controller_reacts(name, reaction, state):
    s = run([SafetyTrip("why", reaction)], SESSIONS[name])
    assert s.state is state
    assert s.cause == (None if state not in (S.FAULT, S.RETRACTING) else "why")
    assert s.held_from is None


# Timeouts.


def timed(events: list[Event]) -> Session:
    params = SessionParams(confirm_timeout_s=30.0, hold_timeout_s=60.0, retract_timeout_s=5.0)
    return run(events, new_session(0.0, params))


def test_an_unconfirmed_preview_goes_stale_after_the_limit():
    s = timed(PLANNED)
    assert tick(s, s.since_s + 30.0) is s  # at the limit: still within it
    after = tick(s, s.since_s + 30.5)
    assert (after.state, after.plan_id) == (S.TARGET_SET, None)
    assert after.history[-1].event == ConfirmTimedOut(30.5)


def test_a_late_confirm_is_refused_even_without_a_tick():
    s = timed(PLANNED)
    with pytest.raises(IllegalTransition, match=r"ConfirmTimedOut.*due before this event"):
        apply(s, Confirm("ana", 4), s.since_s + 31.0)


def test_a_new_preview_restarts_the_confirm_clock_and_a_recorded_event_does_not():
    s = timed(PLANNED)
    s = apply(s, PlanReady(5), s.t_s + 20.0)
    assert tick(s, s.t_s + 25.0).state is S.PLANNED
    held = timed([*IN_CONTACT, Hold()])
    held = apply(held, SafetyTrip("marker missing", Reaction.HOLD), held.t_s + 50.0)
    assert tick(held, held.t_s + 11.0).state is S.RETRACTING


def test_a_long_hold_retracts_with_the_reason_and_ends_in_fault():
    s = timed([*IN_CONTACT, Hold()])
    after = tick(s, s.since_s + 61.0)
    assert after.state is S.RETRACTING
    assert after.cause is not None and "60 s hold limit" in after.cause
    assert run([Retracted()], after).state is S.FAULT


def test_a_retract_that_does_not_finish_is_a_fault():
    s = timed([*IN_CONTACT, Retract()])
    after = tick(s, s.since_s + 6.0)
    assert after.state is S.FAULT
    assert after.cause is not None and "did not finish within 5 s" in after.cause


@pytest.mark.parametrize("name", ["idle", "approaching", "in contact", "done", "fault"])
def test_no_timeout_where_none_is_defined(name):
    s = SESSIONS[name]
    assert tick(s, s.t_s + 1e9) is s


# History and time.


@settings(max_examples=100, deadline=None)
@given(walks(), st.data())
def test_history_grows_by_one_transition_per_applied_event(session, data):
    event = data.draw(st.sampled_from(sorted(allowed(session), key=lambda k: k.__name__)))
    instance = next(e for e in examples(session) if type(e) is event)
    t = session.t_s + 0.5
    after = apply(session, instance, t)
    assert after.history == (*session.history, Transition(t, session.state, after.state, instance))


def test_history_keeps_only_the_newest_transitions():
    params = SessionParams(history_limit=3)
    s = run(PLANNED, new_session(0.0, params))
    assert [h.event for h in s.history] == PLANNED[1:]


@pytest.mark.parametrize("late", [-1.0, float("nan")])
def test_a_stop_with_a_bad_time_is_still_applied_at_the_last_events_time(late, caplog):
    s = SESSIONS["in contact"]
    after = apply(s, Stop(), s.t_s + late)
    assert (after.state, after.t_s) == (S.FAULT, s.t_s)
    assert "Stop() applied at the last event's time" in caplog.text


def test_time_must_not_go_back():
    s = SESSIONS["calibrated"]
    with pytest.raises(InvalidInput, match="back in time"):
        apply(s, Registered(2), s.t_s - 0.001)
    with pytest.raises(InvalidInput, match="finite"):
        tick(s, float("nan"))


# The controller's phases.


PHASE_CASES: list[tuple[Phase, Phase, Reaction, Callable[[Event | None], bool]]] = [
    (Phase.APPROACH, Phase.APPROACH, Reaction.HOLD, lambda e: e is None),
    (Phase.APPROACH, Phase.ZEROING, Reaction.NONE, lambda e: e == ContactDetected()),
    (Phase.ZEROING, Phase.CONTACT, Reaction.NONE, lambda e: e == ForceControlStarted()),
    (Phase.CONTACT, Phase.RETRACT, Reaction.RETRACT, lambda e: e == RetractStarted("why")),
    (Phase.RETRACT, Phase.FAULT, Reaction.HOLD, lambda e: e == Retracted()),
    (Phase.RETRACT, Phase.DONE, Reaction.NONE, lambda e: e == Retracted()),
    (Phase.RETRACT, Phase.FAULT, Reaction.PROTECTIVE_STOP, lambda e: e == ControllerFault("why")),
    (Phase.CONTACT, Phase.FAULT, Reaction.PROTECTIVE_STOP, lambda e: e == ControllerFault("why")),
    (Phase.APPROACH, Phase.FAULT, Reaction.NONE, lambda e: e == ControllerFault("why")),
    (Phase.CONTACT, Phase.APPROACH, Reaction.NONE, lambda e: isinstance(e, ControllerFault)),
    (Phase.APPROACH, Phase.DONE, Reaction.NONE, lambda e: isinstance(e, ControllerFault)),
]


@pytest.mark.parametrize(("previous", "current", "reaction", "check"), PHASE_CASES)
def test_controller_phase_changes_map_to_session_events(previous, current, reaction, check):
    assert check(event_for_phase(previous, current, cause="why", reaction=reaction))


@given(st.sampled_from(Phase), st.sampled_from(Phase), st.sampled_from(Reaction))
def test_every_phase_change_maps_to_an_event_and_none_to_nothing(previous, current, reaction):
    event = event_for_phase(previous, current, reaction=reaction)
    assert (event is None) == (previous is current)
    assert event is None or type(event) in EVENT_TYPES


def test_the_controllers_phases_drive_a_session_to_fault_with_the_cause():
    phases = [Phase.APPROACH, Phase.ZEROING, Phase.CONTACT, Phase.RETRACT, Phase.FAULT]
    s = SESSIONS["approaching"]
    for previous, current in itertools.pairwise(phases):
        event = event_for_phase(previous, current, cause="retract: " + TRIP)
        assert event is not None
        s = run([event], s)
    assert (s.state, s.cause) == (S.FAULT, "retract: " + TRIP)


# Validation.


@pytest.mark.parametrize(
    "make",
    [
        lambda: SessionParams(confirm_timeout_s=0.0),
        lambda: SessionParams(hold_timeout_s=float("inf")),
        lambda: SessionParams(history_limit=0),
        lambda: SessionParams(history_limit=True),
        lambda: Calibrated(-1),
        lambda: Registered(True),
        lambda: PlanReady(4, starts_in_contact=1),
        lambda: Confirm(" ", 4),
        lambda: RetractStarted(""),
        lambda: SafetyTrip("why", Reaction.NONE),
        lambda: SafetyTrip("why", 4),
        lambda: Reset(frozenset({"landmarks"})),
        lambda: Reset("calibration"),
        lambda: HoldTimedOut(-1.0),
    ],
)
def test_invalid_parameters_and_events_are_refused_with_a_typed_error(make):
    with pytest.raises(InvalidInput):
        make()


@pytest.mark.parametrize(
    "changes",
    [
        {"state": S.APPROACHING},  # no plan, not confirmed
        {"state": S.CALIBRATED},  # no calibration
        {"target_id": 3},  # a target without a registration
        {"state": S.HOLD},  # nothing held
        {"cause": "why"},  # a cause outside RETRACTING and FAULT
        {"since_s": 1.0},  # the state entered after the last event
    ],
)
def test_an_inconsistent_session_record_is_refused(changes):
    with pytest.raises(InvalidInput):
        Session(**{**vars(SESSIONS["idle"]), **changes})


def test_an_unknown_event_is_refused():
    with pytest.raises(InvalidInput, match="session events"):
        apply(SESSIONS["idle"], Event(), 1.0)


def test_illegal_transition_survives_pickling_across_processes():
    with pytest.raises(IllegalTransition) as refused:
        run([Resume()], SESSIONS["idle"])
    copy = pickle.loads(pickle.dumps(refused.value))
    assert (str(copy), copy.state, copy.allowed) == (
        str(refused.value),
        S.IDLE,
        refused.value.allowed,
    )
