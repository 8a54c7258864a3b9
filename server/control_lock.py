"""The control lock: one operator at a time may move the robot; everyone else watches.

SAFETY.md req 8: the lock holder is the only user whose commands can start motion (plan,
confirm, resume, calibrate, digitize); anyone with the operator or admin role can always stop
(Stop, Hold, Retract need no lock: stopping is never refused). Req 7: the holder's console sends
a heartbeat (``POST /api/v1/control/heartbeat``, every 0.25-0.5 s); when it is older than
``heartbeat_limit_s`` (1 s) no new motion may start. A holder silent for ``stale_after_s``
(30 s) loses the lock to the next operator who asks; an administrator may take it over at any
time (logged). The lock lives in the server process: a restart frees it.

Clock: ``time.monotonic()`` (a heartbeat's age must not jump with the wall clock).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from control.errors import CoilPilotError
from server.auth import Principal
from server.db.models import Role


class LockRequired(CoilPilotError):
    """The caller does not hold the control lock, or its heartbeat is too old (HTTP 409)."""


@dataclass(frozen=True)
class Holder:
    """Who holds the lock, since when, and their latest heartbeat (monotonic seconds)."""

    user_id: int
    name: str
    since_s: float
    beat_s: float


class ControlLock:
    """The lock (module docstring). Thread-safe."""

    def __init__(
        self,
        *,
        heartbeat_limit_s: float = 1.0,
        stale_after_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.heartbeat_limit_s, self.stale_after_s = heartbeat_limit_s, stale_after_s
        self._clock = clock
        self._lock = threading.Lock()
        self._holder: Holder | None = None

    def _current(self, now: float) -> Holder | None:
        holder = self._holder
        if holder is not None and now - holder.beat_s > self.stale_after_s:
            self._holder = holder = None
        return holder

    def acquire(self, who: Principal, *, take_over: bool = False) -> tuple[Holder, Holder | None]:
        """Take the lock; returns (the new holder, the one it was taken from or None).

        Raises:
            LockRequired: another user holds it (and ``take_over`` was not asked by an admin).
        """
        with self._lock:
            now = self._clock()
            holder = self._current(now)
            if holder is not None and holder.user_id == who.user_id:
                self._holder = Holder(holder.user_id, holder.name, holder.since_s, now)
                return self._holder, None
            if holder is not None and not (take_over and who.role is Role.ADMIN):
                hint = " (an administrator may take it over)" if who.role is not Role.ADMIN else ""
                raise LockRequired(
                    f"the control lock is held by {holder.name} (heartbeat "
                    f"{now - holder.beat_s:.1f} s ago){hint}"
                )
            self._holder = Holder(who.user_id, who.name, now, now)
            return self._holder, holder

    def release(self, who: Principal) -> bool:
        """Give the lock up (the holder, or an admin for anyone); True if it was held."""
        with self._lock:
            holder = self._current(self._clock())
            if holder is None:
                return False
            if holder.user_id != who.user_id and who.role is not Role.ADMIN:
                raise LockRequired(f"the control lock is held by {holder.name}, not by you")
            self._holder = None
            return True

    def heartbeat(self, who: Principal) -> Holder:
        """Refresh the holder's heartbeat.

        Raises:
            LockRequired: ``who`` does not hold the lock.
        """
        with self._lock:
            now = self._clock()
            holder = self._current(now)
            if holder is None or holder.user_id != who.user_id:
                raise LockRequired(self._missing(holder))
            self._holder = Holder(holder.user_id, holder.name, holder.since_s, now)
            return self._holder

    def require_motion(self, who: Principal) -> None:
        """Allow a command that starts motion only for the holder with a fresh heartbeat.

        Raises:
            LockRequired: not the holder, or the heartbeat is older than the limit.
        """
        with self._lock:
            now = self._clock()
            holder = self._current(now)
            if holder is None or holder.user_id != who.user_id:
                raise LockRequired(self._missing(holder))
            age = now - holder.beat_s
            if age > self.heartbeat_limit_s:
                raise LockRequired(
                    f"your console's heartbeat is {age:.1f} s old (limit "
                    f"{self.heartbeat_limit_s:g} s): no new motion may start; send POST "
                    "/api/v1/control/heartbeat"
                )

    def silence(self) -> str | None:
        """Why no console watches the robot now, or None while the holder's heartbeat is
        fresh: nobody holds the lock, or the holder's heartbeat is older than the limit."""
        with self._lock:
            now = self._clock()
            holder = self._current(now)
            if holder is None:
                return "nobody holds the control lock"
            age = now - holder.beat_s
            if age > self.heartbeat_limit_s:
                return (
                    f"the console of {holder.name} went silent (heartbeat {age:.1f} s old, "
                    f"limit {self.heartbeat_limit_s:g} s)"
                )
            return None

    @staticmethod
    def _missing(holder: Holder | None) -> str:
        if holder is None:
            return "take the control lock first: POST /api/v1/control/lock"
        return f"the control lock is held by {holder.name}: only they can start motion"

    def status(self) -> dict[str, Any]:
        """JSON-ready: the holder (or None) and the heartbeat's age."""
        with self._lock:
            now = self._clock()
            holder = self._current(now)
            if holder is None:
                return {"held": False, "holder": None}
            age = now - holder.beat_s
            return {
                "held": True,
                "holder": {"user_id": holder.user_id, "name": holder.name},
                "held_for_s": round(now - holder.since_s, 1),
                "heartbeat_age_s": round(age, 3),
                "heartbeat_fresh": age <= self.heartbeat_limit_s,
            }
