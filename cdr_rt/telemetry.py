"""A preallocated telemetry ring: the control thread writes one row per cycle, a consumer
outside it drains rows (recording, status). No allocation, encoding or I/O in the cycle."""

from __future__ import annotations

import threading

import numpy as np


def columns(n: int) -> list[str]:
    cols = ["t", "cycle"]
    for name in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat"):
        cols += [f"{name}{j}" for j in range(n)]
    cols += ["wake", "read", "compute", "write", "cycle_time", "fault", "clamped", "unowned"]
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
