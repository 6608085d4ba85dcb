"""The supervise stage: the buses' and drives' health, the monitors beyond the drivers' own
(cdr_rt.rt.supervision), and the overrun streak where the policy faults on it.

Ports (of the CycleRecord): reads fresh, stale, q_raw, stamp, k, t (and what the monitors
read); writes nothing of it: a finding latches a fault on the safety stage.
"""

from __future__ import annotations

from cdr_rt.config import RunConfig
from cdr_rt.rt.interfaces import Monitor
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.safety import Safety
from cdr_rt.rt.timing import LoopStats


class SuperviseStage:
    def __init__(self, run: RunConfig, safety: Safety, buses: dict, drivers: list, stats: LoopStats):
        self.safety = safety
        self.ios = list(buses.values())
        self.drivers = drivers
        self.stats = stats
        self.timeout_cycles = run.safety.feedback_timeout_cycles
        self.fault_after = run.loop.overrun_fault_after if run.loop.overrun_policy == "fault" else None
        # each has check(rec) -> [(cause, joint, detail, values)] and status() -> dict
        self.monitors: list[Monitor] = []

    def check(self, rec: CycleRecord) -> None:
        safety = self.safety
        safety.check_io(self.ios, self.drivers, rec, self.timeout_cycles)
        if safety.fault is None:
            # a monitor reports by its return value (it never trips the safety stage itself): the
            # first finding latches, and no monitor after it runs while the fault is latched
            for monitor in self.monitors:
                found = monitor.check(rec)
                if found:
                    for cause, joint, detail, values in found:
                        safety.trip(cause, joint, detail, rec.k, rec.t, **values)
                    break
        if self.fault_after is not None:
            safety.check_timing(self.stats.streak, self.fault_after, rec)

    def reset(self) -> None:
        """The loop (re)starts its schedule: k goes on across a reset, the monitors are told it restarts."""
        for monitor in self.monitors:
            monitor.reset()


__all__ = ["SuperviseStage"]
