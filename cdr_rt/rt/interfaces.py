"""The seams of the control loop as typing Protocols: what the loop needs of the things it is given.

Drivers and the simulated drives are abstract base classes of their own (drivers.base.Driver,
sim_bus.firmware.base.Twin); these are the loop's other collaborators, so that a clock, a
reference source, a monitor or a telemetry sink of the user's own is checked by mypy against
what the loop calls, not discovered at run time.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from cdr_rt.controllers import Reference
    from cdr_rt.rt.record import CycleRecord


class Clock(Protocol):
    """Time for the loop: the wall clock (cdr_rt.rt.timing.WallClock) or the simulator's (LockstepClock)."""

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> float:
        """Sleep to an absolute deadline; return the time woken (later than asked, never earlier)."""
        ...


class Session(Protocol):
    """The drives' slow sequences outside the cycle (drivers.session.Session)."""

    def bring_up(self, drivers: Iterable[Any]) -> None: ...

    def shutdown(self, drivers: Iterable[Any]) -> None: ...

    def poll(self) -> None: ...

    def send_heartbeats(self, force: bool = False) -> None: ...


class ReferenceSource(Protocol):
    """What the loop tracks (cdr_rt.reference.trajectory.Trajectory, cdr_rt.reference.setpoints sources)."""

    def sample(self, t: float) -> Reference: ...

    def reset(self) -> None: ...


class Monitor(Protocol):
    """A supervisor run in the safety stage every cycle (cdr_rt.rt.supervision). It reports by its
    return value and never trips the safety stage itself: the first finding latches, and no monitor
    after it runs in that cycle."""

    def check(self, rec: CycleRecord) -> list[tuple[str, int | str | None, str, dict]]: ...

    def status(self) -> dict: ...

    def reset(self) -> None:
        """At a start and at every reset: the cycle counter goes on across them, so a monitor
        with a window over past cycles is told to start it afresh."""
