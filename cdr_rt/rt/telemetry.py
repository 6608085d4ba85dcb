"""A preallocated telemetry ring: the control thread writes one row per cycle, a consumer
outside it drains rows (recording, status). No allocation, encoding or I/O in the cycle."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

log = logging.getLogger(__name__)


# The one definition of a telemetry row (the record stage fills it in this order; the recording,
# its schema, the CSV export and the status read it): per joint, then per cycle.
JOINT_COLUMNS = ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat")
# the cycle's timing [s] ("cycle_time" because "cycle" is the cycle's number)
TIMING_COLUMNS = ("wake", "read", "compute", "write", "cycle_time")
CYCLE_COLUMNS = (*TIMING_COLUMNS, "fault", "clamped", "foreign")


def columns(n: int) -> list[str]:
    cols = ["t", "cycle"]
    for name in JOINT_COLUMNS:
        cols += [f"{name}{j}" for j in range(n)]
    cols += list(CYCLE_COLUMNS)
    return cols


class Ring:
    """Single producer (the control thread), single consumer; `drain` returns the rows since last time."""

    def __init__(self, n_joints: int, capacity: int = 8192):
        self.n = n_joints
        self.cols = columns(n_joints)
        self.index = {c: i for i, c in enumerate(self.cols)}
        self.buf = np.full((capacity, len(self.cols)), np.nan)
        self.capacity = capacity
        self.written = 0        # rows ever written (the producer's counter)
        self.read = 0           # rows ever consumed
        self.dropped = 0
        self._lock = threading.Lock()    # consumers only; the producer never takes it

    def row(self) -> np.ndarray:
        """The next row to fill (a view); call commit() after filling it."""
        return self.buf[self.written % self.capacity]

    def commit(self) -> None:
        self.written += 1

    def drain(self) -> np.ndarray:
        with self._lock:
            w = self.written
            r = self.read
            if w - r > self.capacity:
                self.dropped += w - r - self.capacity
                r = w - self.capacity
            idx = np.arange(r, w) % self.capacity
            rows = self.buf[idx].copy()
            self.read = w
        return rows

    def latest(self) -> np.ndarray | None:
        w = self.written
        if w == 0:
            return None
        return self.buf[(w - 1) % self.capacity].copy()


class TelemetryDrain:
    """The one thread that empties the ring: every drained batch goes to each sink (the MCAP
    recording, the live view), so no sink ever runs on the control thread and the ring has a
    single consumer. A sink has `rows(rows)`; optionally `tick(now)` (periodic work such as a
    flush) and `event(kind, detail, data, fault)`."""

    def __init__(self, ring: Ring, sinks: list | None = None, period: float = 0.1):
        self.ring = ring
        self.sinks = list(sinks or [])
        self.period = period
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def add(self, sink) -> None:
        self.sinks.append(sink)

    def start(self) -> TelemetryDrain:
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()
        return self

    def _pass(self) -> None:
        rows = self.ring.drain()
        now = time.monotonic()
        for sink in self.sinks:
            try:
                if len(rows):
                    sink.rows(rows)
                tick = getattr(sink, "tick", None)
                if tick is not None:
                    tick(now)
            except Exception:  # a failing sink (a live client that vanished) must not stop the others
                self.errors += 1
                log.exception("telemetry sink %r", sink)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._pass()

    def event(self, kind: str, detail: str, data: dict | None = None, fault: bool = False) -> None:
        for sink in self.sinks:
            ev = getattr(sink, "event", None)
            if ev is not None:
                ev(kind, detail, data, fault=fault)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._pass()
