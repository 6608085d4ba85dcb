"""Requests from other threads to the control thread: each has exactly one answer.

A request (a controller swap, a reference switch, a setpoint) is applied by the control thread
at a cycle boundary, or dropped; never both, and never applied after its requester was told no.
The requester waits for the answer with a deadline; on the deadline it withdraws the request,
and the withdrawal and the control thread's claim race under one lock, so exactly one of them
wins: either the reply says "applied at cycle k" and it was, or it says why not and it never is.

The loop drops what is pending when a fault latches or the loop stops: a request made before a
fault is not carried across the reset to surprise an operator who was told it did not happen.
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable
from typing import Any

from cdr_rt.rt.record import CycleRecord


class State(str, enum.Enum):  # noqa: UP042 - keeps str() as State.X
    PENDING = "pending"
    CLAIMED = "claimed"        # the control thread is applying it (a withdrawal can no longer win)
    APPLIED = "applied"
    DROPPED = "dropped"


class Request:
    """One request: `apply(rec)` runs in the control thread at a cycle boundary and returns a
    detail dict for the reply and the record; an exception it raises drops the request with it."""

    def __init__(self, kind: str, apply: Callable[[CycleRecord], dict[str, Any] | None], what: str = ""):
        self.kind = kind
        self.what = what or kind
        self._apply = apply
        self._lock = threading.Lock()
        self._done = threading.Event()
        self.state = State.PENDING
        self.cycle: int | None = None
        self.reason = ""
        self.detail: dict[str, Any] = {}

    # ------------------------------------------------------------------ control thread
    def run(self, rec: CycleRecord) -> bool:
        """Claim and apply it now (the control thread, at a cycle boundary). False: it was dropped
        or withdrawn before, and nothing is done."""
        with self._lock:
            if self.state is not State.PENDING:
                return False
            self.state = State.CLAIMED
        try:
            self.detail = dict(self._apply(rec) or {})
        except Exception as exc:  # the requester gets the reason; the loop goes on
            self.reason = f"{type(exc).__name__}: {exc}"
            self._finish(State.DROPPED)
            return False
        self.cycle = rec.k
        self._finish(State.APPLIED)
        return True

    def drop(self, reason: str) -> bool:
        """Drop it unless the control thread has claimed it; True if this call dropped it."""
        with self._lock:
            if self.state is not State.PENDING:
                return False
            self.reason = reason
            self.state = State.DROPPED
        self._done.set()
        return True

    def _finish(self, state: State) -> None:
        with self._lock:
            self.state = state
        self._done.set()

    # ------------------------------------------------------------------ requester
    def wait(self, timeout: float, why_late: Callable[[], str] | None = None) -> State:
        """Wait for the answer; at the deadline withdraw it. A request the control thread has
        claimed is waited for to its end (applying takes one cycle, not a deadline)."""
        if not self._done.wait(timeout):
            reason = why_late() if why_late is not None else ""
            if self.drop(reason or f"not applied within {timeout:g} s (the loop did not reach a cycle boundary)"):
                return State.DROPPED
            self._done.wait()
        return self.state

    @property
    def applied(self) -> bool:
        return self.state is State.APPLIED

    def answer(self) -> dict[str, Any]:
        """The reply's part: ok and the cycle it was applied at, or why it was not."""
        if self.state is State.APPLIED:
            return {"ok": True, "applied": True, "cycle": self.cycle, **self.detail}
        return {"ok": False, "applied": False, "error": f"not applied: {self.reason or self.state.value}"}


class Inbox:
    """The control thread's pending requests, in arrival order. A request put with `supersede`
    drops the pending ones of its kind (a newer controller swap wins over an older one); without
    it they queue (setpoints naming different joints each apply). Written by any thread, emptied
    by the control thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._queue: list[Request] = []
        self.pending = False            # read without the lock by the control thread: a hint only

    def put(self, req: Request, supersede: bool = False) -> Request:
        with self._lock:
            old = [r for r in self._queue if r.kind == req.kind] if supersede else []
            self._queue = [r for r in self._queue if r not in old] + [req]
            self.pending = True
        for r in old:
            r.drop(f"superseded by a newer {req.kind} request")
        return req

    def take(self, kinds: tuple[str, ...]) -> list[Request]:
        """The pending requests of these kinds, oldest first, removed from the inbox."""
        with self._lock:
            out = [r for r in self._queue if r.kind in kinds]
            if out:
                self._queue = [r for r in self._queue if r.kind not in kinds]
                self.pending = bool(self._queue)
        return out

    def drop_all(self, reason: str) -> list[Request]:
        """Drop everything pending (a fault latched, the loop stopped); the ones this dropped."""
        with self._lock:
            reqs, self._queue = self._queue, []
            self.pending = False
        return [r for r in reqs if r.drop(reason)]


__all__ = ["Inbox", "Request", "State"]
