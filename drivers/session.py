"""Bring-up and safe shutdown of the drives, outside the control cycle.

The cyclic path (non-blocking drain and send) is `drivers.bus_io.BusIO`. `Session` runs the
slow, blocking sequences the drivers describe (`Driver.configure`, `enable` / `enable_done`,
`disable_steps`) with timeouts on the given clock, so the same code runs on the wall clock
with hardware and in lockstep with the simulator. It names no protocol: what a drive needs
is the driver's business, the order and the timing are the session's.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable

import can

from .base import BringupError, Driver, HostHeartbeat
from .bus_io import BusIO
from .watchdogs import host_heartbeats

__all__ = ["BringupError", "BusIO", "Session"]

log = logging.getLogger(__name__)


class _Link:
    """One driver's view of the session (drivers.base.Link): its bus, the session's waits."""

    def __init__(self, session: Session, io: BusIO):
        self.session = session
        self.io = io

    def send(self, frames: Iterable[can.Message]) -> bool:
        return self.io.send(frames)

    def sync(self) -> None:
        self.io.sync()

    def wait(self, pred: Callable[[], bool], what: str, repeat: Callable[[], None] | None = None,
             timeout: float | None = None) -> None:
        self.session.wait(pred, what, repeat, timeout)


class Session:
    def __init__(self, buses: dict[str, BusIO], clock, period: float, timeout: float = 2.0):
        self.buses = buses
        self.clock = clock
        self.period = period
        self.timeout = timeout
        self._armed: list[Driver] = []
        self._heartbeat_due: dict[tuple[str, int], float] = {}
        self._heartbeats: list[tuple[tuple[str, int], BusIO, HostHeartbeat]] | None = None

    def io_of(self, d: Driver) -> BusIO:
        for io in self.buses.values():
            if d in io.drivers:
                return io
        raise KeyError(d.joint)

    def link(self, d: Driver) -> _Link:
        return _Link(self, self.io_of(d))

    def poll(self) -> None:
        now = self.clock.now()
        for io in self.buses.values():
            io.drain(now)

    def wait(self, pred: Callable[[], bool], what: str, repeat: Callable[[], None] | None = None,
             timeout: float | None = None) -> None:
        """Poll (advancing the clock one period at a time) until pred() or a timeout.

        Drives already armed keep getting their keepalive (a zero command) meanwhile, and the
        master's heartbeat keeps going, so no drive-side timeout (CiA 402 RPDO deadline and
        heartbeat consumer, ODrive watchdog, MIT timeout) expires while another drive comes up.
        """
        deadline = self.clock.now() + (timeout or self.timeout)
        while True:
            self.poll()
            if pred():
                return
            if self.clock.now() >= deadline:
                raise BringupError(f"{what}: no answer within {timeout or self.timeout:g} s")
            self.clock.sleep_until(self.clock.now() + self.period)
            self._keepalive()
            if repeat:
                repeat()

    def _keepalive(self) -> None:
        for d in self._armed:
            self.io_of(d).send(d.keepalive())
        self.send_heartbeats()

    def heartbeats(self) -> list[tuple[tuple[str, int], BusIO, HostHeartbeat]]:
        """(bus name and frame id, bus, heartbeat) of every heartbeat the drives consume, worked out
        once: the drives' configuration does not change while they run."""
        if self._heartbeats is None:
            self._heartbeats = [((name, hb.frame.arbitration_id), io, hb)
                                for name, io in self.buses.items() for hb in host_heartbeats(io.drivers)]
        return self._heartbeats

    def send_heartbeats(self, force: bool = False) -> None:
        """The master's heartbeats the drives consume, each when its period is due (the control loop
        sends them between bring-ups; a session waiting on the wall clock must not go quiet). Each
        goes out as a new Message: a CAN log keeps the one it was handed."""
        plan = self.heartbeats()
        if not plan:
            return
        now = self.clock.now()
        due = self._heartbeat_due
        for key, io, hb in plan:
            if force or now >= due.get(key, -math.inf):
                f = hb.frame
                io.send([can.Message(arbitration_id=f.arbitration_id, data=bytearray(f.data),
                                     is_extended_id=f.is_extended_id, is_remote_frame=f.is_remote_frame, dlc=f.dlc)])
                due[key] = now + hb.period

    def sdo(self, d: Driver, index: int, sub: int, value: int | None = None, size: int = 4) -> int | None:
        """An SDO read (value None) or write on a drive that has an SDO server (CiA 402)."""
        return d.sdo(self.link(d), index, sub, value, size)

    # ------------------------------------------------------------------ all
    def bring_up(self, drivers: Iterable[Driver]) -> None:
        """Configure and enable every drive with zero torque; on any failure, disable them all."""
        drivers = list(drivers)
        self._armed = []
        for d in drivers:
            d.enabled = False          # during bring-up, state changes are expected, not faults
            d.armed = False
        try:
            self.send_heartbeats(force=True)
            # Prepare every drive without producing torque (brakes stay engaged) ...
            for d in drivers:
                d.configure(self.link(d))
                self._armed.append(d)
            # ... then enable them all in the same cycle, so no joint hangs on zero torque for
            # the time another drive takes to come up.
            self._enable(drivers)
            self.wait(lambda: all(math.isfinite(d.feedback.position) for d in drivers), "first feedback",
                      repeat=self._sync_all)
            for d in drivers:
                d.clear_fault()
                d.enabled = True
        except Exception:
            self.shutdown(drivers)
            raise

    def _enable(self, drivers: list[Driver]) -> None:
        for io in self.buses.values():
            io.send([m for d in drivers if d in io.drivers for m in d.enable()])
            io.sync()

        def why() -> str:
            return ", ".join(f"{d.joint}: {d.state_text()}" for d in drivers if not d.enable_done())

        self.wait(lambda: all(d.enable_done() for d in drivers), f"enable ({why()})", repeat=self._sync_all)
        for d in drivers:
            if d.fault is not None:
                raise BringupError(str(d.fault))

    def _sync_all(self) -> None:
        for io in self.buses.values():
            io.sync()

    def shutdown(self, drivers: Iterable[Driver]) -> None:
        """Each drive's safe state, drive after drive, its steps each followed by a SYNC where the
        bus needs one; best effort on every drive even if one bus fails. (Every drive's step 1
        then every drive's step 2 would need fewer SYNCs; the order is kept as it was, so the
        frames on the bus, and the fault table, stay the same.)"""
        drivers = list(drivers)
        for d in drivers:
            d.enabled = False
            d.armed = False
        self._armed = [d for d in self._armed if d not in drivers]
        for io in self.buses.values():
            for d in drivers:
                if d not in io.drivers:
                    continue
                for step in d.disable_steps():
                    io.send(step)
                    io.sync()
        try:
            self.poll()
        except Exception:  # pragma: no cover - a vanished bus at shutdown
            pass
