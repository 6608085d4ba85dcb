"""Clocks, wake strategies, preallocated timing histograms, and the real-time settings.

The wall clock sleeps to absolute deadlines of CLOCK_MONOTONIC (clock_nanosleep with
TIMER_ABSTIME through ctypes where available), never relative sleeps, so N cycles take N
periods without drift. The lockstep clock lives in the simulator (sim_bus.world).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from cdr_rt.estimation.base import compiled

# ------------------------------------------------------------------ absolute sleep

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_nanosleep():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.clock_nanosleep
        fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
        fn.restype = ctypes.c_int
        return fn
    except (OSError, AttributeError):  # pragma: no cover - non-Linux
        return None


_NANOSLEEP = _load_nanosleep()


def sleep_until_abs(deadline: float) -> None:
    """Sleep until `deadline` on time.monotonic() (CLOCK_MONOTONIC on Linux), absolute."""
    if _NANOSLEEP is not None:
        sec = int(deadline)
        ts = _Timespec(sec, int((deadline - sec) * 1e9))
        while _NANOSLEEP(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(ts), None) == 4:  # EINTR
            pass
        return
    remaining = deadline - time.monotonic()  # pragma: no cover
    if remaining > 0:  # pragma: no cover
        time.sleep(remaining)


def epoch_minus_monotonic(tries: int = 5) -> float:
    """time.time() - time.monotonic(), read where the two reads were closest together (a read
    interrupted between them would be off by the interruption)."""
    best, offset = math.inf, 0.0
    for _ in range(tries):
        a = time.monotonic()
        w = time.time()
        b = time.monotonic()
        if b - a < best:
            best, offset = b - a, w - 0.5 * (a + b)
    return offset


class WallClock:
    """The monotonic wall clock with a wake strategy: 'sleep', or 'spin' (sleep to deadline - margin, then spin).

    CAN frames carry python-can's stamps, seconds since the epoch (SocketCAN's kernel stamps,
    socketcand's, cdr_sim's in real time), not this clock's: `stamp_offset` is what to add to an
    instant of this clock to compare it with a frame's stamp. CLOCK_REALTIME and CLOCK_MONOTONIC
    are slewed alike by NTP, so the offset moves only when the system time is stepped.
    """

    def __init__(self, wake: str = "sleep", spin_margin: float = 0.0002):
        self.wake = wake
        self.margin = spin_margin
        self.now = time.monotonic

    @staticmethod
    def stamp_offset() -> float:
        return epoch_minus_monotonic()

    def sleep_until(self, deadline: float) -> float:
        if self.wake == "spin":
            if deadline - self.margin > time.monotonic():
                sleep_until_abs(deadline - self.margin)
            now = time.monotonic()
            while now < deadline:
                now = time.monotonic()
            return now
        if deadline > time.monotonic():
            sleep_until_abs(deadline)
        return time.monotonic()


# ------------------------------------------------------------------ histograms

_LO = 1e-7      # [s] the lowest bin's upper edge


class Histogram:
    """Log-spaced, preallocated: recording is O(1) with no allocation (safe inside the cycle).

    Its bins and its (samples, sum, max) may be rows of a LoopStats' arrays, which records all of
    a cycle's phases in one compiled call (`LoopStats.add_cycle`)."""

    LO, HI, BINS = _LO, 10.0, 400

    def __init__(self, name: str, counts: np.ndarray | None = None, acc: np.ndarray | None = None):
        self.name = name
        self.counts = np.zeros(self.BINS + 2, dtype=np.int64) if counts is None else counts
        self._acc = np.zeros(3) if acc is None else acc          # samples, sum, max
        self._scale = self.BINS / math.log(self.HI / self.LO)
        self._log_lo = math.log(self.LO)

    @property
    def n(self) -> int:
        return int(self._acc[0])

    @property
    def total(self) -> float:
        return float(self._acc[1])

    @property
    def max(self) -> float:
        return float(self._acc[2])

    def add(self, x: float) -> None:
        _add(self.counts, self._acc, x, self._log_lo, self._scale)

    def percentile(self, p: float) -> float:
        if self.n == 0:
            return math.nan
        target = p / 100.0 * self.n
        c = np.cumsum(self.counts)
        i = int(np.searchsorted(c, target))
        if i == 0:
            return self.LO
        upper = self.LO * math.exp(i / self._scale)
        return min(upper, self.max)

    def summary(self) -> dict[str, float]:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "p99.9": self.percentile(99.9),
                "max": self.max, "mean": self.total / self.n if self.n else math.nan, "n": self.n}

    def reset(self) -> None:
        self.counts[:] = 0
        self._acc[:] = 0.0

    def merge(self, other: Histogram) -> None:
        """Add another histogram's samples (the same bins): runs taken in turns, read as one."""
        self.counts += other.counts
        self._acc[0] += other._acc[0]
        self._acc[1] += other._acc[1]
        self._acc[2] = max(self._acc[2], other._acc[2])


@compiled
def _add(counts, acc, x, log_lo, scale):
    """One sample into its log-spaced bin (Histogram.LO/HI/BINS) and the (samples, sum, max)."""
    bins = counts.shape[0] - 2
    if x <= _LO:
        i = 0
    else:
        i = int((math.log(x) - log_lo) * scale) + 1
        if i > bins:
            i = bins + 1
    counts[i] += 1
    acc[0] += 1.0
    acc[1] += x
    if x > acc[2]:
        acc[2] = x


@compiled
def _add_cycle(counts, acc, read, compute, write, cycle, sim, log_lo, scale):
    """A cycle's phases after the wake into their histograms (rows 1..6 of PHASES)."""
    _add(counts[1], acc[1], read, log_lo, scale)
    _add(counts[2], acc[2], compute, log_lo, scale)
    _add(counts[3], acc[3], write, log_lo, scale)
    _add(counts[4], acc[4], cycle, log_lo, scale)
    _add(counts[5], acc[5], sim, log_lo, scale)
    _add(counts[6], acc[6], cycle - sim, log_lo, scale)


# sim: the simulated robot's own work done in the loop's thread during the cycle (an in-process
# simulator's reader pump, sim_bus); host_cycle: the cycle without it, what a robot PC spends
PHASES = ("wake", "read", "compute", "write", "cycle", "sim", "host_cycle")


class LoopStats:
    def __init__(self):
        self._counts = np.zeros((len(PHASES), Histogram.BINS + 2), dtype=np.int64)
        self._acc = np.zeros((len(PHASES), 3))
        self.hist = {p: Histogram(p, self._counts[i], self._acc[i]) for i, p in enumerate(PHASES)}
        h = self.hist["cycle"]
        self._log_lo, self._scale = h._log_lo, h._scale
        # compile (or load) the recording now, not in the first cycle
        _add_cycle(np.zeros_like(self._counts), np.zeros_like(self._acc), 1e-6, 1e-6, 1e-6, 3e-6, 0.0,
                   self._log_lo, self._scale)
        _add(np.zeros_like(self._counts[0]), np.zeros(3), 1e-6, self._log_lo, self._scale)
        self.cycles = 0
        self.overruns = 0
        self.skipped = 0
        self.streak = 0
        self.max_streak = 0

    def add_cycle(self, read: float, compute: float, write: float, cycle: float, sim: float) -> None:
        """The phases of one cycle (PHASES after the wake; host_cycle = cycle - sim), one call."""
        _add_cycle(self._counts, self._acc, read, compute, write, cycle, sim, self._log_lo, self._scale)

    def summary(self) -> dict:
        return {"cycles": self.cycles, "overruns": self.overruns, "skipped_periods": self.skipped,
                "max_overrun_streak": self.max_streak,
                **{f"{p}_s": self.hist[p].summary() for p in PHASES}}


# ------------------------------------------------------------------ real-time settings

@dataclass
class RtReport:
    setting: str
    applied: bool
    detail: str

    def __str__(self) -> str:
        return f"{self.setting}: {'applied' if self.applied else 'refused'} ({self.detail})"


def apply_rt_settings(loop_cfg) -> list[RtReport]:
    """Apply the optional real-time settings for the calling thread; report each, never silently."""
    out: list[RtReport] = []
    if loop_cfg.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(loop_cfg.rt_priority))
            out.append(RtReport("SCHED_FIFO", True, f"priority {loop_cfg.rt_priority}"))
        except (OSError, AttributeError) as exc:
            out.append(RtReport("SCHED_FIFO", False, f"{exc}; grant CAP_SYS_NICE or LimitRTPRIO"))
    if loop_cfg.cpu_affinity is not None:
        try:
            os.sched_setaffinity(0, set(loop_cfg.cpu_affinity))
            out.append(RtReport("cpu_affinity", True, f"CPUs {sorted(loop_cfg.cpu_affinity)}"))
        except (OSError, AttributeError, ValueError) as exc:
            out.append(RtReport("cpu_affinity", False, str(exc)))
    if loop_cfg.lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(3) != 0:  # MCL_CURRENT | MCL_FUTURE
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            out.append(RtReport("mlockall", True, "MCL_CURRENT|MCL_FUTURE"))
        except OSError as exc:
            out.append(RtReport("mlockall", False, f"{exc}; raise LimitMEMLOCK"))
    if loop_cfg.gc == "freeze":
        gc.collect()
        gc.freeze()
        out.append(RtReport("gc", True, "collected and frozen; generation-0 collections still run"))
    elif loop_cfg.gc == "disable":
        gc.collect()
        gc.freeze()
        gc.disable()
        out.append(RtReport("gc", True, "disabled while running"))
    old = sys.getswitchinterval()
    sys.setswitchinterval(loop_cfg.switch_interval)
    out.append(RtReport("switch_interval", True, f"{loop_cfg.switch_interval * 1e3:g} ms (was {old * 1e3:g} ms)"))
    return out


def restore_rt_settings(loop_cfg) -> None:
    if loop_cfg.gc == "disable":
        gc.enable()
    if loop_cfg.gc in ("freeze", "disable"):
        gc.unfreeze()
    sys.setswitchinterval(0.005)
