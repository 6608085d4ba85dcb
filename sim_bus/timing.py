"""What the wall clock does to the control loop, done in simulated time (lockstep timing emulation).

A `TimingModel` tells the lockstep clock, cycle by cycle, how late the loop wakes and how long
its work takes before the commands leave, and tells the world how late each drive frame reaches
the host. The plant runs on under the held torque meanwhile, exactly as on a real robot whose
PC stalled. Deterministic for a seed; a recorded run's wakes and compute times can be replayed.

Sources of the numbers: `random` draws late wakes and stalls, by default (`profile: measured`,
cdr_rt.config.TimingConfig.PROFILES) as this VM's real-time acceptance runs showed them on an idle
machine (wake p99 0.35 ms, 0.4 % of wakes past 0.75 ms, a 5-20 ms stall every few minutes), or
the harder `stress` profile (2 % of wakes 1-3 ms late, a 5-50 ms stall every 2 s); `trace`
replays the per-cycle `wake` and `compute` columns of an MCAP recording (`cdr-rt run --record`),
`histogram` samples a run summary's wake histogram.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdr_rt.config import TimingConfig
from cdr_rt.service.recording import as_arrays, read_states


class TimingModel:
    """Per cycle: (late wake [s], compute time [s]); per drive frame: delay to the host [s]."""

    def next_cycle(self, k: int) -> tuple[float, float]:
        return 0.0, 0.0

    def feedback_delay(self) -> float:
        return 0.0

    def read_time(self, k: int) -> float:
        """How long cycle k's read stage takes after its wake [s]: the drives' frames that reach the
        bus meanwhile are read as well (a read that runs past the next SYNC finds its samples)."""
        return 0.0

    # what it did, for the report
    def summary(self) -> dict:
        return {}


@dataclass
class RandomTiming(TimingModel):
    """Seeded draws per cycle; its field defaults are the `stress` profile's (a config's `kind: random`
    fills them from its profile: from_config)."""

    seed: int = 0
    late_fraction: float = 0.02
    late_s: tuple[float, float] = (1e-3, 3e-3)
    stall_fraction: float = 0.0005
    stall_s: tuple[float, float] = (5e-3, 50e-3)
    compute_s: tuple[float, float] = (0.0, 0.0)
    feedback_late_fraction: float = 0.0
    feedback_late_s: tuple[float, float] = (0.0, 0.0)
    stall_at: tuple[float, ...] = ()          # extra stalls at these cycles (deterministic scenarios)
    stall_at_s: float = 0.0
    read_s: tuple[float, float] = (0.0, 0.0)  # the read stage's duration after the wake

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.frng = np.random.default_rng(self.seed + 7919)
        self.rrng = np.random.default_rng(self.seed + 104729)   # its own stream: the wakes stay as they were
        self.longest = 0.0
        self.late_wakes = 0
        self.stalls = 0

    def next_cycle(self, k: int) -> tuple[float, float]:
        u = self.rng.random()
        late = 0.0
        if k in self.stall_at:
            late = self.stall_at_s
            self.stalls += 1
        elif u < self.stall_fraction:
            late = self.rng.uniform(*self.stall_s)
            self.stalls += 1
        elif u < self.stall_fraction + self.late_fraction:
            late = self.rng.uniform(*self.late_s)
            self.late_wakes += 1
        lo, hi = self.compute_s
        compute = lo if hi <= lo else self.rng.uniform(lo, hi)
        self.longest = max(self.longest, late)
        return late, compute

    def feedback_delay(self) -> float:
        if self.feedback_late_fraction and self.frng.random() < self.feedback_late_fraction:
            return self.frng.uniform(*self.feedback_late_s)
        return 0.0

    def read_time(self, k: int) -> float:
        lo, hi = self.read_s
        return lo if hi <= lo else float(self.rrng.uniform(lo, hi))

    def summary(self) -> dict:
        return {"kind": "random", "seed": self.seed, "late_wakes": self.late_wakes, "stalls": self.stalls,
                "longest_late_s": self.longest}


class TraceTiming(TimingModel):
    """Replays recorded per-cycle wake lateness, read and compute times (cycles past the end wrap)."""

    def __init__(self, wake: Sequence[float] | np.ndarray, compute: Sequence[float] | np.ndarray,
                 read: Sequence[float] | np.ndarray | None = None):
        self.wake = np.maximum(np.asarray(wake, dtype=float), 0.0)
        self.compute = np.maximum(np.asarray(compute, dtype=float), 0.0)
        self.read = np.zeros_like(self.wake) if read is None else np.maximum(np.asarray(read, dtype=float), 0.0)
        if not len(self.wake):
            raise ValueError("a timing trace needs at least one cycle")
        if not len(self.read) == len(self.compute) == len(self.wake):
            raise ValueError("a timing trace needs as many read and compute times as wakes")

    @classmethod
    def from_recording(cls, path: str | Path) -> TraceTiming:
        """The recorded wake delays, read stage durations (the read may wait for feedback, and
        frames arriving meanwhile are read) and compute times (until the commands leave)."""
        states, _ = read_states(path)
        a = as_arrays(states)
        if "wake" not in a:
            raise ValueError(f"{path}: the recording has no per-cycle timing to replay")
        return cls(a["wake"], a["compute"], a["read"])

    def next_cycle(self, k: int) -> tuple[float, float]:
        i = k % len(self.wake)
        return float(self.wake[i]), float(self.compute[i])

    def read_time(self, k: int) -> float:
        return float(self.read[k % len(self.read)])

    def summary(self) -> dict:
        return {"kind": "trace", "cycles": len(self.wake), "longest_late_s": float(self.wake.max())}


class HistogramTiming(TimingModel):
    """Samples wake lateness from a run summary's histogram (`cdr-rt run --json`: loop.wake_hist)."""

    def __init__(self, edges: Sequence[float], counts: Sequence[int], compute_s: float = 0.0, seed: int = 0):
        self.edges = np.asarray(edges, dtype=float)
        c = np.asarray(counts, dtype=float)
        self.p = c / c.sum()
        self.compute_s = compute_s
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_summary(cls, path: str | Path, seed: int = 0) -> HistogramTiming:
        s = json.loads(Path(path).read_text())
        h = s["loop"]["wake_hist"]
        return cls(h["edges"], h["counts"], s["loop"]["compute_s"]["p50"], seed)

    def next_cycle(self, k: int) -> tuple[float, float]:
        i = int(self.rng.choice(len(self.p), p=self.p))
        lo, hi = self.edges[i], self.edges[i + 1]
        return float(self.rng.uniform(lo, hi) if math.isfinite(hi) else lo), self.compute_s


def from_config(cfg: TimingConfig, base_dir: Path | None = None) -> TimingModel | None:
    if cfg.kind == "none":
        return None
    if cfg.kind == "random":
        ms = 1e-3
        cfg = cfg.resolved()
        assert cfg.late_ms is not None and cfg.stall_ms is not None
        assert cfg.late_fraction is not None and cfg.stall_fraction is not None
        return RandomTiming(cfg.seed, cfg.late_fraction, (cfg.late_ms[0] * ms, cfg.late_ms[1] * ms),
                            cfg.stall_fraction, (cfg.stall_ms[0] * ms, cfg.stall_ms[1] * ms),
                            (cfg.compute_ms[0] * ms, cfg.compute_ms[1] * ms), cfg.feedback_late_fraction,
                            (cfg.feedback_late_ms[0] * ms, cfg.feedback_late_ms[1] * ms),
                            read_s=(cfg.read_ms[0] * ms, cfg.read_ms[1] * ms))
    assert cfg.file is not None              # the config check demands one for trace and histogram
    path = Path(cfg.file)
    if base_dir is not None and not path.is_absolute():
        path = base_dir / path
    if cfg.kind == "trace":
        return TraceTiming.from_recording(path)
    return HistogramTiming.from_summary(path, cfg.seed)
