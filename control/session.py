"""The pure state machine of one treatment session: events in, the next session record out.

Issue 4. The worker process owns the 500 Hz loop; it feeds this machine with the operator's
commands, the controller's phase changes (:func:`event_for_phase`), safety trips and the
clock (:func:`tick`), and acts on the state it gets back (for example it starts the
controller's retract when the session enters RETRACTING on a command or a timeout, and
stops the robot when it enters FAULT). The server asks :func:`allowed` which events are legal
now, to grey out buttons. Nothing here reads a clock, touches the robot or keeps global state:
:func:`apply` takes a :class:`Session` and returns a new one.

For the worker: apply an operator command, a lost link or a robot stop to the session first,
then to the controller (control.controller hold, resume, retract, stop), then map the
controller's phase change with :func:`event_for_phase`. The controller's own report of what a
command made it do then finds the session already there (a RetractStarted in RETRACTING, a
Retracted or ControllerFault in FAULT are recorded); the other order would read a retract
stopped half-way (RETRACT -> FAULT) as a finished one. Send a SafetyTrip when a trip first
occurs (its reaction rises), not every cycle it persists: the history is bounded and the event
log wants one entry per trip. An IllegalTransition raised for a controller fact means the
worker and the session disagree about what the robot does: stop the robot and apply a
RobotStopped, which is always accepted.

Prerequisites. Calibration (camera to robot base), registration (landmarks in the head-marker
frame) and the target (head-marker frame) are independent results, each named by the id the
server stored it under. What depends on what: the plan on all three (it is made in the robot
base from the target), the target on the registration (it is defined on the registered head).
So a new calibration drops the plan, a new registration drops the target and the plan, a new
target drops the plan; a result is never silently kept after what it was made from was redone.
Any new result counts as redone, even under the same id (a repeated report costs a re-plan; a
kept stale plan could cost more). Calibration may come before or after registration and
target. The setup states name the furthest step done: TARGET_SET (a target, hence a
registration), else REGISTERED, else CALIBRATED (a calibration only), else IDLE; the record's
ids and :attr:`Session.missing` say what is done and what is missing (REGISTERED does not
imply a calibration: PlanReady needs all three).

Stop-class events (Stop, SafetyTrip, RobotStopped, WorkerLost, ControllerFault) are accepted
in every state and never raise: a stop is never refused while the robot may move, and raising
on a Stop when nothing moves would be hostile to an operator who pressed it to be sure. Where
the robot may move (:data:`MOVING_STATES`) they act as the controller does (control.controller
step): a protective stop or a lost link ends in FAULT at once, a retract-level trip retracts
(and so does a stop-and-replan trip in contact), a stop-and-replan trip before contact stops in
FAULT, and HOLD- or block-level trips are only recorded (the controller holds cycle by cycle
and resumes by itself when the cause clears, so the session stays where it is). In PLANNED
every stop-class event drops the preview (confirming must not start a motion that the
operator or the safety layer objected to). Elsewhere (setup states, DONE, FAULT) they are
recorded in the history and change nothing. An event "recorded" below is appended to the
history with the same state before and after; nothing else is ever accepted unchanged.

Every other event not listed for a state raises :class:`IllegalTransition`, whose message names
the state, the event and the events allowed there.

Transitions (state x event -> next state: why). SETUP is IDLE, CALIBRATED, REGISTERED and
TARGET_SET; "setup" as a next state is the setup state of the ids kept. "contact" means
IN_CONTACT or HOLD paused from IN_CONTACT.

===================================  ========================  ==============================
state                                event                     next state: why
===================================  ========================  ==============================
SETUP, PLANNED                       Calibrated(c)             setup: plan dropped (made with
                                                               the old calibration)
SETUP, PLANNED                       Registered(r)             setup: target and plan dropped
SETUP, PLANNED with a registration   TargetSet(t)              TARGET_SET: plan dropped
TARGET_SET, PLANNED, calibrated      PlanReady(p)              PLANNED: a preview to confirm
                                                               (a new one replaces the old and
                                                               restarts the confirm timer)
PLANNED                              Cancel                    TARGET_SET: preview rejected
PLANNED                              Confirm(user, p)          APPROACHING (ZEROING if the
                                                               plan starts in contact); p must
                                                               be the previewed plan, else
                                                               StaleConfirmation
PLANNED                              ConfirmTimedOut           TARGET_SET: the preview is
                                                               stale (robot and head moved on)
APPROACHING, ZEROING, IN_CONTACT     Hold                      HOLD, remembering the state
HOLD                                 Resume                    the state held
APPROACHING, ZEROING, IN_CONTACT,    Retract                   RETRACTING: the operator backs
HOLD                                                           the coil off; ends in DONE
contact                              Finish                    RETRACTING: treatment complete;
                                                               ends in DONE
HOLD                                 HoldTimedOut              RETRACTING with the cause: an
                                                               interruption too long for the
                                                               coil to stay; ends in FAULT
APPROACHING; HOLD from APPROACHING   ContactDetected           ZEROING (phase 4); in HOLD the
                                                               state held becomes ZEROING
ZEROING; HOLD from ZEROING           ForceControlStarted       IN_CONTACT; in HOLD the state
                                                               held becomes IN_CONTACT
APPROACHING, ZEROING, IN_CONTACT,    RetractStarted(cause)     RETRACTING with the cause: the
HOLD                                                           controller retracts on a trip
RETRACTING                           RetractStarted            recorded: the controller began
                                                               the retract already under way
RETRACTING                           Retracted                 DONE, or FAULT with the cause
                                                               if a fault caused the retract
DONE, FAULT                          Retracted                 recorded (a late report)
RETRACTING                           RetractTimedOut           FAULT: the retract did not end
DONE, FAULT                          Reset(redo)               setup: the plan and whatever
                                                               ``redo`` names are dropped
MOVING                               Stop, WorkerLost,         FAULT with the cause (the robot
                                     RobotStopped,             is stopped where it is); in
                                     ControllerFault,          RETRACTING the cause is added
                                     SafetyTrip at             to the retract's
                                     PROTECTIVE_STOP
MOVING except RETRACTING             SafetyTrip(RETRACT)       RETRACTING with the cause
contact                              SafetyTrip(STOP_REPLAN)   RETRACTING with the cause
APPROACHING, ZEROING, HOLD from      SafetyTrip(STOP_REPLAN)   FAULT with the cause (stopped;
either                                                         the operator plans again)
RETRACTING                           SafetyTrip(STOP_REPLAN    RETRACTING, the cause kept (the
                                     or RETRACT)               first one) or set: ends in FAULT
MOVING                               SafetyTrip(HOLD or        recorded
                                     BLOCK_NEW_MOTION)
PLANNED                              any stop-class event      TARGET_SET: preview dropped
SETUP, DONE, FAULT                   any stop-class event      recorded
===================================  ========================  ==============================

HOLD may also pause ZEROING (the controller can freeze the zeroing plan as it freezes the
approach), so a pause pressed during the 5 mm retreat and the sensor zeroing is honoured rather
than refused. A contact or the start of force control reported during a HOLD (the operator's
Hold racing with the controller's cycle) moves the state held forward, so Resume returns to
where the controller really is.

Timeouts (:class:`SessionParams`) are due when the time in the state is *above* the limit; the
state's clock restarts when the state changes (and on a new preview). :func:`apply` applies a
due timeout before the event it is given, so a Confirm or a Resume that arrives late is refused
even if :func:`tick` was not called in time.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

from control.arrays import as_float, float_field
from control.controller import Phase
from control.errors import CoilPilotError, InvalidInput
from control.safety.violations import Reaction

_log = logging.getLogger(__name__)


class SessionState(enum.StrEnum):
    """Where a treatment session is (module docstring); the value is the name shown and logged."""

    IDLE = "idle"
    CALIBRATED = "calibrated"
    REGISTERED = "registered"
    TARGET_SET = "target_set"
    PLANNED = "planned"
    APPROACHING = "approaching"
    ZEROING = "zeroing"
    IN_CONTACT = "in_contact"
    HOLD = "hold"
    RETRACTING = "retracting"
    DONE = "done"
    FAULT = "fault"


SETUP_STATES = frozenset(
    {SessionState.IDLE, SessionState.CALIBRATED, SessionState.REGISTERED, SessionState.TARGET_SET}
)
"""States before a plan exists: nothing moves."""
MOVING_STATES = frozenset(
    {
        SessionState.APPROACHING,
        SessionState.ZEROING,
        SessionState.IN_CONTACT,
        SessionState.HOLD,
        SessionState.RETRACTING,
    }
)
"""States in which the controller runs and the robot may move."""
HOLDABLE_STATES = frozenset(
    {SessionState.APPROACHING, SessionState.ZEROING, SessionState.IN_CONTACT}
)
"""States that Hold can pause (and Resume return to)."""


class Prerequisite(enum.StrEnum):
    """A setup result a treatment needs (:attr:`Session.missing`, :class:`Reset`)."""

    CALIBRATION = "calibration"
    REGISTRATION = "registration"
    TARGET = "target"
    PLAN = "plan"


class IllegalTransition(CoilPilotError):
    """An event is not allowed in the session's state (the message lists what is allowed).

    Attributes:
        state: the state the event was applied in.
        event: the refused event.
        allowed: the event types allowed in that state.
    """

    def __init__(
        self, state: SessionState, event: Event, allowed: frozenset[type[Event]], why: str = ""
    ) -> None:
        names = ", ".join(sorted(kind.__name__ for kind in allowed))
        super().__init__(f"{event!r} is not allowed in {state.name}{why}; allowed there: {names}")
        self.state = state
        self.event = event
        self.allowed = allowed
        self._why = why

    def __reduce__(self) -> tuple[type[IllegalTransition], tuple[object, ...]]:
        """Pickle by the constructor's arguments (the worker may pass it across processes)."""
        return type(self), (self.state, self.event, self.allowed, self._why)


class StaleConfirmation(IllegalTransition):
    """A Confirm names another plan than the preview awaiting confirmation."""


@dataclass(frozen=True)
class SessionParams:
    """The session's time limits; every default documented.

    Attributes:
        confirm_timeout_s: [s] a preview not confirmed within this is stale (back to
            TARGET_SET). 30 s: the plan starts from the robot's pose and the tracked head at
            planning time; the head drifts 1-2 mm/s in a session (SAFETY.md "Facts").
        hold_timeout_s: [s] a HOLD longer than this retracts the coil (FAULT at the end).
            60 s: a pause for a word with the subject, not an interruption of the treatment.
        retract_timeout_s: [s] a retract not finished within this is a FAULT. 5 s: the
            15 mm retract at 40 mm/s takes about 0.4 s.
        history_limit: transitions kept in :attr:`Session.history` (the oldest dropped
            first; the worker writes every one to the event log as it happens).
    """

    confirm_timeout_s: float = 30.0
    hold_timeout_s: float = 60.0
    retract_timeout_s: float = 5.0
    history_limit: int = 1000

    def __post_init__(self) -> None:
        for name in ("confirm_timeout_s", "hold_timeout_s", "retract_timeout_s"):
            float_field(self, name, low=0.0, low_open=True)
        limit = self.history_limit
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise InvalidInput(f"SessionParams.history_limit must be an int >= 1, got {limit!r}")


def _check_id(value: object, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InvalidInput(f"{name} must be an int >= 0 (a stored record's id), got {value!r}")


def _check_text(value: object, name: str) -> None:
    if not isinstance(value, str) or not value.strip():
        raise InvalidInput(f"{name} must be a non-empty string, got {value!r}")


@dataclass(frozen=True)
class Event:
    """Base of every session event (the subclasses below; the module docstring's table)."""


# Operator commands and setup results (the server sends these).


@dataclass(frozen=True)
class Calibrated(Event):
    """A camera-to-robot calibration was accepted (control.calibration), stored as ``id``."""

    calibration_id: int

    def __post_init__(self) -> None:
        _check_id(self.calibration_id, "Calibrated.calibration_id")


@dataclass(frozen=True)
class Registered(Event):
    """A landmark registration in the head-marker frame was accepted, stored as ``id``."""

    registration_id: int

    def __post_init__(self) -> None:
        _check_id(self.registration_id, "Registered.registration_id")


@dataclass(frozen=True)
class TargetSet(Event):
    """A treatment target in the head-marker frame was chosen, stored as ``id``."""

    target_id: int

    def __post_init__(self) -> None:
        _check_id(self.target_id, "TargetSet.target_id")


@dataclass(frozen=True)
class PlanReady(Event):
    """A plan was made and is shown as a preview awaiting confirmation.

    Attributes:
        plan_id: the preview's id (Confirm must name it).
        starts_in_contact: the coil already rests on the head (control.controller
            start_at_contact): confirming starts at phase 4 (ZEROING), not at the approach.
    """

    plan_id: int
    starts_in_contact: bool = False

    def __post_init__(self) -> None:
        _check_id(self.plan_id, "PlanReady.plan_id")
        if not isinstance(self.starts_in_contact, bool):
            raise InvalidInput(
                f"PlanReady.starts_in_contact must be a bool, got {self.starts_in_contact!r}"
            )


@dataclass(frozen=True)
class Cancel(Event):
    """The operator rejects the preview."""


@dataclass(frozen=True)
class Confirm(Event):
    """The operator confirms the preview ``plan_id`` they saw; the robot starts moving.

    Attributes:
        user: who confirmed (SAFETY.md req 8-9: logged with the user).
        plan_id: the preview confirmed; a Confirm of an older preview is refused.
    """

    user: str
    plan_id: int

    def __post_init__(self) -> None:
        _check_text(self.user, "Confirm.user")
        _check_id(self.plan_id, "Confirm.plan_id")


@dataclass(frozen=True)
class Hold(Event):
    """Pause in place (in contact: keep adhesion toward the last target).

    Attributes:
        reason: why, when it is not the operator's own command (the server holds an
            approach whose console went silent); kept as :attr:`Session.held_because`.
    """

    reason: str | None = None

    def __post_init__(self) -> None:
        if self.reason is not None:
            _check_text(self.reason, "Hold.reason")


@dataclass(frozen=True)
class Resume(Event):
    """Continue the state paused by Hold."""


@dataclass(frozen=True)
class Retract(Event):
    """Back the coil off along its axis and end in DONE (FAULT if a trip happens on the way).

    Not offered in FAULT: control.controller.retract does not move a faulted controller (after
    a stop in place the coil is freed by hand, with the robot in freedrive)."""


@dataclass(frozen=True)
class Finish(Event):
    """The treatment is complete: retract and end in DONE."""


@dataclass(frozen=True)
class Stop(Event):
    """Stop the robot where it is, now (a stop-class event: never refused)."""


@dataclass(frozen=True)
class Reset(Event):
    """Leave DONE or FAULT for setup, keeping every result but the plan and ``redo``.

    Attributes:
        redo: results to drop as no longer valid (for example the calibration after a
            calibration-consistency trip). Dropping the registration drops the target; the
            plan is always dropped, so naming it changes nothing.
    """

    redo: frozenset[Prerequisite] = frozenset()

    def __post_init__(self) -> None:
        given: object = self.redo
        if isinstance(given, str) or not isinstance(given, Iterable):
            raise InvalidInput(f"Reset.redo must be a set of Prerequisite, got {given!r}")
        items = tuple(given)
        try:
            redo = frozenset(Prerequisite(item) for item in items)
        except ValueError:
            allowed = ", ".join(p.value for p in Prerequisite)
            raise InvalidInput(
                f"Reset.redo must name only {allowed}; got {sorted(map(str, items))}"
            ) from None
        object.__setattr__(self, "redo", redo)


# Controller facts (the worker sends these, :func:`event_for_phase`).


@dataclass(frozen=True)
class ContactDetected(Event):
    """Phase 3 detected contact; the controller zeroes the F/T sensor (phase 4)."""


@dataclass(frozen=True)
class ForceControlStarted(Event):
    """Zeroing is done; the force/torque law runs and tracks the head."""


@dataclass(frozen=True)
class RetractStarted(Event):
    """The controller began a retract (it does so on its own only on a safety trip)."""

    cause: str

    def __post_init__(self) -> None:
        _check_text(self.cause, "RetractStarted.cause")


@dataclass(frozen=True)
class Retracted(Event):
    """The retract ended: the coil is off the head and the robot stands still."""


@dataclass(frozen=True)
class ControllerFault(Event):
    """The controller stopped the robot in FAULT (stop-class): overshoot without contact,
    a stop before contact, a protective stop, a start that failed."""

    cause: str

    def __post_init__(self) -> None:
        _check_text(self.cause, "ControllerFault.cause")


# Safety and system events (stop-class).


@dataclass(frozen=True)
class SafetyTrip(Event):
    """A safety check tripped (control.safety); ``reaction`` says how severe it is."""

    cause: str
    reaction: Reaction

    def __post_init__(self) -> None:
        _check_text(self.cause, "SafetyTrip.cause")
        if not isinstance(self.reaction, Reaction) or self.reaction is Reaction.NONE:
            raise InvalidInput(
                f"SafetyTrip.reaction must be a Reaction above NONE, got {self.reaction!r}"
            )


@dataclass(frozen=True)
class WorkerLost(Event):
    """The server and the controller worker lost each other; the worker stops the robot."""


@dataclass(frozen=True)
class RobotStopped(Event):
    """The robot stopped on its own: protective or emergency stop, program not running, a
    refused command (control.execute)."""

    cause: str

    def __post_init__(self) -> None:
        _check_text(self.cause, "RobotStopped.cause")


# Timeouts (:func:`tick` makes these).


@dataclass(frozen=True)
class _TimedOut(Event):
    waited_s: float

    def __post_init__(self) -> None:
        float_field(self, "waited_s", low=0.0)


@dataclass(frozen=True)
class ConfirmTimedOut(_TimedOut):
    """The preview waited ``waited_s`` [s], longer than ``confirm_timeout_s``."""


@dataclass(frozen=True)
class HoldTimedOut(_TimedOut):
    """The HOLD lasted ``waited_s`` [s], longer than ``hold_timeout_s``."""


@dataclass(frozen=True)
class RetractTimedOut(_TimedOut):
    """The retract has run ``waited_s`` [s], longer than ``retract_timeout_s``."""


STOP_EVENTS: frozenset[type[Event]] = frozenset(
    {Stop, SafetyTrip, RobotStopped, WorkerLost, ControllerFault}
)
"""Accepted in every state, never refused (module docstring)."""
COMMANDS: frozenset[type[Event]] = frozenset(
    {
        Calibrated,
        Registered,
        TargetSet,
        PlanReady,
        Cancel,
        Confirm,
        Hold,
        Resume,
        Retract,
        Finish,
        Stop,
        Reset,
    }
)
"""What the server sends for the operator (``allowed(s) & COMMANDS`` enables the buttons)."""
EVENT_TYPES: frozenset[type[Event]] = (
    COMMANDS
    | STOP_EVENTS
    | {
        ContactDetected,
        ForceControlStarted,
        RetractStarted,
        Retracted,
        ConfirmTimedOut,
        HoldTimedOut,
        RetractTimedOut,
    }
)
"""Every event the machine knows."""

_S = SessionState
_EDITABLE = SETUP_STATES | {_S.PLANNED}
_ENDED = frozenset({_S.DONE, _S.FAULT})
_ACCEPTED: dict[type[Event], frozenset[SessionState]] = {
    Calibrated: _EDITABLE,
    Registered: _EDITABLE,
    TargetSet: _EDITABLE,
    PlanReady: frozenset({_S.TARGET_SET, _S.PLANNED}),
    Cancel: frozenset({_S.PLANNED}),
    Confirm: frozenset({_S.PLANNED}),
    ConfirmTimedOut: frozenset({_S.PLANNED}),
    Hold: HOLDABLE_STATES,
    Resume: frozenset({_S.HOLD}),
    Retract: HOLDABLE_STATES | {_S.HOLD},
    Finish: frozenset({_S.IN_CONTACT, _S.HOLD}),
    HoldTimedOut: frozenset({_S.HOLD}),
    ContactDetected: frozenset({_S.APPROACHING, _S.HOLD}),
    ForceControlStarted: frozenset({_S.ZEROING, _S.HOLD}),
    RetractStarted: MOVING_STATES,
    Retracted: frozenset({_S.RETRACTING}) | _ENDED,
    RetractTimedOut: frozenset({_S.RETRACTING}),
    Reset: _ENDED,
    **{kind: frozenset(SessionState) for kind in STOP_EVENTS},
}


@dataclass(frozen=True)
class Transition:
    """One applied event: at ``t_s`` [s] the session went from ``source`` to ``target``."""

    t_s: float
    source: SessionState
    target: SessionState
    event: Event


@dataclass(frozen=True)
class Session:
    """A treatment session: its state, what is done, and how it got here (immutable).

    Build the first one with :func:`new_session`; every later one comes from :func:`apply`
    or :func:`tick`. A record built by hand (for example restored from the database) is
    checked for consistency here.

    Attributes:
        state: where the session is.
        t_s: [s] time of the last applied event (the caller's monotonic clock).
        since_s: [s] when the state was entered (or the preview made): the timeouts' clock.
        params: the time limits.
        calibration_id, registration_id, target_id, plan_id: the results in force (None:
            not done, or dropped because what it was made from was redone).
        starts_in_contact: the plan begins at phase 4 (PlanReady).
        confirmed_by: who confirmed the plan being run (set from APPROACHING on).
        held_from: in HOLD, the state paused (APPROACHING, ZEROING or IN_CONTACT).
        held_because: in HOLD, the reason the Hold gave (None: the operator's own hold).
        cause: in FAULT, why; in RETRACTING, the fault that caused the retract (the retract
            then ends in FAULT), None for a retract the operator asked for.
        history: the last ``params.history_limit`` transitions, oldest first.
    """

    state: SessionState
    t_s: float
    since_s: float
    params: SessionParams = field(default_factory=SessionParams)
    calibration_id: int | None = None
    registration_id: int | None = None
    target_id: int | None = None
    plan_id: int | None = None
    starts_in_contact: bool = False
    confirmed_by: str | None = None
    held_from: SessionState | None = None
    held_because: str | None = None
    cause: str | None = None
    history: tuple[Transition, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.state, SessionState):
            raise InvalidInput(f"Session.state must be a SessionState, got {self.state!r}")
        if not isinstance(self.params, SessionParams):
            raise InvalidInput(f"Session.params must be SessionParams, got {self.params!r}")
        float_field(self, "since_s", high=float_field(self, "t_s"))
        for name in ("calibration_id", "registration_id", "target_id", "plan_id"):
            value = getattr(self, name)
            if value is not None:
                _check_id(value, f"Session.{name}")
        if len(self.history) > self.params.history_limit:
            raise InvalidInput(
                f"Session.history holds {len(self.history)} transitions, more than the "
                f"history_limit {self.params.history_limit}"
            )
        problem = _inconsistency(self)
        if problem:
            raise InvalidInput(f"Session in {self.state.name} is inconsistent: {problem}")

    @property
    def missing(self) -> frozenset[Prerequisite]:
        """The results not (or no longer) in force, for the UI's checklist."""
        ids = {
            Prerequisite.CALIBRATION: self.calibration_id,
            Prerequisite.REGISTRATION: self.registration_id,
            Prerequisite.TARGET: self.target_id,
            Prerequisite.PLAN: self.plan_id,
        }
        return frozenset(p for p, value in ids.items() if value is None)


def _setup_state(
    calibration_id: int | None, registration_id: int | None, target_id: int | None
) -> SessionState:
    """The setup state that names the furthest step done (module docstring)."""
    if target_id is not None:
        return _S.TARGET_SET
    if registration_id is not None:
        return _S.REGISTERED
    if calibration_id is not None:
        return _S.CALIBRATED
    return _S.IDLE


def _inconsistency(s: Session) -> str:
    """What breaks the record's invariants (empty when none)."""
    if s.target_id is not None and s.registration_id is None:
        return "a target needs a registration"
    if s.state in SETUP_STATES:
        if s.plan_id is not None or s.starts_in_contact:
            return "no plan exists before PLANNED"
        setup = _setup_state(s.calibration_id, s.registration_id, s.target_id)
        if s.state is not setup:
            return f"the ids done make it {setup.name}"
    elif s.missing:
        return "needs a calibration, registration, target and plan; missing: " + ", ".join(
            sorted(s.missing)
        )
    if (s.confirmed_by is None) == (s.state in MOVING_STATES | _ENDED):
        return "confirmed_by is set exactly from APPROACHING on"
    if s.confirmed_by is not None:
        _check_text(s.confirmed_by, "Session.confirmed_by")
    if (s.state is _S.HOLD) != (s.held_from in HOLDABLE_STATES):
        return "held_from is APPROACHING, ZEROING or IN_CONTACT in HOLD, else None"
    if s.state is not _S.HOLD and s.held_from is not None:
        return "held_from is set only in HOLD"
    if s.held_because is not None:
        if s.state is not _S.HOLD:
            return "held_because is set only in HOLD"
        _check_text(s.held_because, "Session.held_because")
    if s.state is _S.FAULT and s.cause is None:
        return "FAULT needs a cause"
    if s.cause is not None:
        if s.state not in (_S.FAULT, _S.RETRACTING):
            return "a cause is kept only in RETRACTING and FAULT"
        _check_text(s.cause, "Session.cause")
    return ""


def new_session(t_s: float, params: SessionParams | None = None) -> Session:
    """A session in IDLE at ``t_s`` [s] with nothing done."""
    t = as_float(t_s, "t_s")
    return Session(_S.IDLE, t, t, params or SessionParams())


_NEEDS_HELD: dict[type[Event], SessionState] = {
    Finish: _S.IN_CONTACT,
    ContactDetected: _S.APPROACHING,
    ForceControlStarted: _S.ZEROING,
}
"""In HOLD, the events that need a particular state held."""


def _refusal(session: Session, kind: type[Event]) -> str | None:
    """Why ``kind`` is refused now: None when it is allowed, else words for the message ("" if
    the state alone refuses it). Depends on the record only, not on the event's fields
    (Confirm's plan id is checked in :func:`_apply`)."""
    if session.state not in _ACCEPTED.get(kind, frozenset()):
        return ""
    if kind is TargetSet and session.registration_id is None:
        return " (register first: a target is defined on the registered head)"
    if kind is PlanReady and session.calibration_id is None:
        return " (calibrate first: the plan is made in the robot base)"
    held = session.held_from
    if session.state is _S.HOLD and kind in _NEEDS_HELD and held is not _NEEDS_HELD[kind]:
        return f" (the state held is {held.name if held else None})"
    return None


def allowed(session: Session) -> frozenset[type[Event]]:
    """The event types :func:`apply` accepts in ``session`` now (intersect with COMMANDS for
    the operator's buttons). A timeout due but not yet ticked is not taken into account."""
    return frozenset(kind for kind in EVENT_TYPES if _refusal(session, kind) is None)


def _time(session: Session, t_s: float) -> float:
    t = as_float(t_s, "t_s")
    if t < session.t_s:
        raise InvalidInput(
            f"t_s must not go back in time: {t:g} s is before the last event at {session.t_s:g} s"
        )
    return t


def apply(session: Session, event: Event, t_s: float) -> Session:
    """Apply ``event`` at ``t_s`` [s] and return the new session (a due timeout first).

    A stop-class event is never refused for its time: if ``t_s`` is not finite or earlier than
    the last event, it is applied at the last event's time and a warning is logged.

    Raises:
        IllegalTransition: the event is not allowed in the state (after any due timeout);
            StaleConfirmation for a Confirm of another plan than the preview.
        InvalidInput: ``t_s`` is not finite or earlier than the session's last event (not
            for a stop-class event).
    """
    try:
        t = _time(session, t_s)
    except InvalidInput as exc:
        if type(event) not in STOP_EVENTS:
            raise
        _log.warning("%r applied at the last event's time %g s: %s", event, session.t_s, exc)
        t = session.t_s
    due = tick(session, t)
    note = ""
    if due is not session:
        note = f" (reached by {due.history[-1].event!r}, due before this event)"
    return _apply(due, event, t, note)


def tick(session: Session, t_s: float) -> Session:
    """The session after the timeout due at ``t_s`` [s], or ``session`` itself if none is.

    Raises:
        InvalidInput: ``t_s`` is not finite or earlier than the session's last event.
    """
    t = _time(session, t_s)
    waited, params = t - session.since_s, session.params
    event: Event
    if session.state is _S.PLANNED and waited > params.confirm_timeout_s:
        event = ConfirmTimedOut(waited)
    elif session.state is _S.HOLD and waited > params.hold_timeout_s:
        event = HoldTimedOut(waited)
    elif session.state is _S.RETRACTING and waited > params.retract_timeout_s:
        event = RetractTimedOut(waited)
    else:
        return session
    return _apply(session, event, t, "")


def _apply(session: Session, event: Event, t_s: float, note: str) -> Session:
    if not isinstance(event, Event) or type(event) not in EVENT_TYPES:
        raise InvalidInput(f"event must be one of the session events, got {event!r}")
    why = _refusal(session, type(event))
    if why is not None:
        raise IllegalTransition(session.state, event, allowed(session), why + note)
    if isinstance(event, Confirm) and event.plan_id != session.plan_id:
        raise StaleConfirmation(
            session.state,
            event,
            allowed(session),
            f": it names plan {event.plan_id} but the preview awaiting confirmation is plan "
            f"{session.plan_id} (confirm the plan shown)",
        )
    nxt = _next(session, event)
    restart = nxt.state is not session.state or isinstance(event, PlanReady)
    step = Transition(t_s, session.state, nxt.state, event)
    history = (*session.history, step)[-session.params.history_limit :]
    return replace(nxt, t_s=t_s, since_s=t_s if restart else session.since_s, history=history)


def _to_setup(
    s: Session, calibration_id: int | None, registration_id: int | None, target_id: int | None
) -> Session:
    """The setup state of the given ids; plan, confirmation, hold and cause dropped."""
    return replace(
        s,
        state=_setup_state(calibration_id, registration_id, target_id),
        calibration_id=calibration_id,
        registration_id=registration_id,
        target_id=target_id,
        plan_id=None,
        starts_in_contact=False,
        confirmed_by=None,
        held_from=None,
        cause=None,
    )


def _joined(first: str | None, then: str) -> str:
    return then if first is None else f"{first}; then {then}"


def _next(s: Session, event: Event) -> Session:
    """The record after an allowed event (history and clock are :func:`_apply`'s); a hold's
    reason stays while the session stays held and ends with the hold."""
    if s.held_because is None:
        return _transition(s, event)
    nxt = _transition(replace(s, held_because=None), event)
    return replace(nxt, held_because=s.held_because) if nxt.state is _S.HOLD else nxt


def _transition(s: Session, event: Event) -> Session:
    """:func:`_next` for a record without a hold reason."""
    if type(event) in STOP_EVENTS:
        return _halt(s, event)
    cal, reg, tgt = s.calibration_id, s.registration_id, s.target_id
    match event:
        case Calibrated(calibration_id=new):
            return _to_setup(s, new, reg, tgt)
        case Registered(registration_id=new):
            return _to_setup(s, cal, new, None)
        case TargetSet(target_id=new):
            return _to_setup(s, cal, reg, new)
        case PlanReady(plan_id=plan, starts_in_contact=in_contact):
            return replace(s, state=_S.PLANNED, plan_id=plan, starts_in_contact=in_contact)
        case Cancel() | ConfirmTimedOut():
            return _to_setup(s, cal, reg, tgt)
        case Confirm(user=user):
            first = _S.ZEROING if s.starts_in_contact else _S.APPROACHING
            return replace(s, state=first, confirmed_by=user)
        case Hold(reason=reason):
            return replace(s, state=_S.HOLD, held_from=s.state, held_because=reason)
        case Resume() if s.held_from is not None:
            return replace(s, state=s.held_from, held_from=None)
        case Retract() | Finish():
            return replace(s, state=_S.RETRACTING, held_from=None)
        case HoldTimedOut(waited_s=waited):
            cause = (
                f"held {waited:.1f} s, longer than the {s.params.hold_timeout_s:g} s hold "
                "limit: the coil is retracted"
            )
            return replace(s, state=_S.RETRACTING, held_from=None, cause=cause)
        case ContactDetected():
            return _advance(s, _S.ZEROING)
        case ForceControlStarted():
            return _advance(s, _S.IN_CONTACT)
        case RetractStarted(cause=cause):
            if s.state is _S.RETRACTING:
                return s
            return replace(s, state=_S.RETRACTING, held_from=None, cause=cause)
        case Retracted():
            if s.state is not _S.RETRACTING:
                return s
            return replace(s, state=_S.DONE if s.cause is None else _S.FAULT)
        case RetractTimedOut(waited_s=waited):
            cause = (
                f"the retract did not finish within {s.params.retract_timeout_s:g} s "
                f"({waited:.1f} s): the robot is stopped; check where the coil is"
            )
            return replace(s, state=_S.FAULT, cause=_joined(s.cause, cause))
        case Reset(redo=redo):
            new_reg = None if Prerequisite.REGISTRATION in redo else reg
            new_tgt = None if new_reg is None or Prerequisite.TARGET in redo else tgt
            new_cal = None if Prerequisite.CALIBRATION in redo else cal
            return _to_setup(s, new_cal, new_reg, new_tgt)
    raise InvalidInput(f"no transition for {event!r} (the session's table is incomplete)")


def _advance(s: Session, phase_state: SessionState) -> Session:
    """The controller moved on: the state, or in HOLD the state held."""
    if s.state is _S.HOLD:
        return replace(s, held_from=phase_state)
    return replace(s, state=phase_state)


def _severity(event: Event) -> tuple[Reaction, str]:
    """How a stop-class event acts (as the controller reacts) and its words."""
    match event:
        case SafetyTrip(cause=cause, reaction=reaction):
            return reaction, cause
        case Stop():
            return Reaction.PROTECTIVE_STOP, "stopped by the operator"
        case WorkerLost():
            return Reaction.PROTECTIVE_STOP, (
                "the server and the controller worker lost each other: the robot was stopped"
            )
        case RobotStopped(cause=cause) | ControllerFault(cause=cause):
            return Reaction.PROTECTIVE_STOP, cause
    raise InvalidInput(f"{event!r} is not a stop-class event")


def _halt(s: Session, event: Event) -> Session:
    """A stop-class event (module docstring: what it does in each state)."""
    if s.state is _S.PLANNED:
        return _to_setup(s, s.calibration_id, s.registration_id, s.target_id)
    if s.state not in MOVING_STATES:
        return s
    reaction, cause = _severity(event)
    if reaction >= Reaction.PROTECTIVE_STOP:
        return replace(s, state=_S.FAULT, held_from=None, cause=_joined(s.cause, cause))
    if reaction < Reaction.STOP_REPLAN:
        return s
    if s.state is _S.RETRACTING:
        return replace(s, cause=s.cause or cause)
    in_contact = _S.IN_CONTACT in (s.state, s.held_from)
    if reaction >= Reaction.RETRACT or in_contact:
        return replace(s, state=_S.RETRACTING, held_from=None, cause=cause)
    return replace(s, state=_S.FAULT, held_from=None, cause=cause)


def event_for_phase(
    previous: Phase,
    current: Phase,
    *,
    cause: str | None = None,
    reaction: Reaction = Reaction.NONE,
) -> Event | None:
    """The session event for a controller phase change (None when the phase did not change).

    Call it after every control step with the phase before and after, the controller
    state's ``cause`` and the step verdict's ``reaction``:
    ``event_for_phase(state.phase, step.state.phase, cause=step.state.cause,
    reaction=step.verdict.reaction)``. A change the controller does not make (for example
    back to APPROACH) is reported as a ControllerFault, so that it stops the session. The
    trips that change no phase (a retract-level trip during a retract) are for the worker
    to send as SafetyTrip when they first occur.

    Args:
        previous: the controller's phase before the step.
        current: its phase after the step.
        cause: the controller's ``cause`` after the step (FAULT, RETRACT).
        reaction: the step's safety reaction; a PROTECTIVE_STOP that ends a retract is a
            fault, not a finished retract.
    """
    if previous is current:
        return None
    if previous is Phase.APPROACH and current is Phase.ZEROING:
        return ContactDetected()
    if previous is Phase.ZEROING and current is Phase.CONTACT:
        return ForceControlStarted()
    if current is Phase.RETRACT:
        return RetractStarted(cause or "the controller began a retract")
    ended = current in (Phase.FAULT, Phase.DONE)
    if ended and previous is Phase.RETRACT and reaction < Reaction.PROTECTIVE_STOP:
        return Retracted()
    if current is Phase.FAULT:
        return ControllerFault(cause or "the controller faulted without giving a cause")
    return ControllerFault(
        f"the controller went from {previous.value} to {current.value}, "
        "a change it does not make: stopped to be safe"
    )
