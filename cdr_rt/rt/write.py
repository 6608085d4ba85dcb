"""The write stage: each driver's command frames for the cycle's torque, one send per bus, the
loop's SYNC where it sends one, and the master heartbeat.

Ports (of the CycleRecord): reads woke (for the rate-limited log); writes tau (what was sent:
zero where nothing was). `tau` here is the torque sent last, which the next cycle's estimate and
law read.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from cdr_rt.rt.interfaces import Session
from cdr_rt.rt.record import CycleRecord

log = logging.getLogger("cdr_rt.rt.loop")


class RateLimitedLog:
    """At most one record per `interval` seconds per key; counts what it suppressed."""

    def __init__(self, interval: float = 1.0):
        self.interval = interval
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def __call__(self, key: str, now: float, level: int, msg: str, *args, exc_info: bool = False) -> None:
        last = self._last.get(key, -math.inf)
        if now - last >= self.interval:
            n = self.suppressed.pop(key, 0)
            log.log(level, msg + (f" ({n} similar suppressed)" if n else ""), *args, exc_info=exc_info)
            self._last[key] = now
        else:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1


class WriteStage:
    """Commands out, per bus; counts the frames sent per bus into `sent` (the black box's)."""

    def __init__(self, buses: dict, drivers: list, session: Session, sent: np.ndarray, ratelog: RateLimitedLog):
        self.session = session
        self.bus_joints = [(io, [(drivers.index(d), d) for d in io.drivers]) for io in buses.values()]
        self.sent = sent
        self.ratelog = ratelog
        self.tau = np.zeros(len(drivers))        # the torque sent last cycle (after safety)

    def write(self, rec: CycleRecord, tau: np.ndarray | None) -> None:
        """Send tau (None: send nothing, the drives are disabled), then the heartbeat: it comes
        from this thread, faulted or not, so a frozen or killed loop stops it and a running one
        keeps the drives from timing out."""
        if tau is not None:
            self.send(tau, rec.woke)
            self.tau[...] = tau
            rec.tau[...] = tau
        else:
            self.tau[...] = 0.0
            rec.tau[...] = 0.0
        self.session.send_heartbeats()

    def send(self, tau: np.ndarray, now: float) -> None:
        taus = tau.tolist()
        sent = self.sent
        for b, (io, joints) in enumerate(self.bus_joints):
            frames: list = []
            for i, d in joints:
                frames += d.command(taus[i])
            sent[b] = len(frames)
            if not io.send(frames):
                self.ratelog("send", now, logging.ERROR, "bus %s: send failed: %s", io.name, io.last_error)
            io.sync()


__all__ = ["RateLimitedLog", "WriteStage"]
