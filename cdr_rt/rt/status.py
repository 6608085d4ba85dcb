"""The loop's status object (what `cdr-rt status` shows, cdr_rt.cli.status), built from its
stages off the hot path."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cdr_rt.rt.loop import ControlLoop


def loop_status(loop: ControlLoop) -> dict[str, Any]:
    latest = loop.ring.latest()
    reader, estimate, safety = loop.reader, loop.estimate, loop.safety
    s: dict[str, Any] = {
        "state": loop.state.value, "cycle": loop.rec.k, "time": loop.rec.k * loop.T,
        "controller": loop.controller_cfg.type,
        "fault": None if safety.fault is None else safety.fault.as_dict(),
        "loop": {**loop.stats.summary(), "overruns_detail": loop.overruns.summary(),
                 "feedback_waits": reader.waited, "feedback_wait_timeouts": reader.wait_timeouts,
                 "reads_past_next_sync": reader.ahead, "sample_count_corrections": reader.relabelled,
                 "extrapolated": estimate.extrapolated, "reseeded": estimate.reseeded,
                 "sync": loop.schedule},
        "safety": safety.counters(), "swaps": loop.swaps, "reference": loop.reference_status(),
        "monitors": {type(m).__name__: m.status() for m in loop.monitors},
        "buses": {name: {"received": io.received, "foreign": io.foreign, "rejected": io.rejected,
                         "send_errors": io.send_errors, "error_frames": io.error_frames}
                  for name, io in loop.buses.items()}}
    if latest is not None:
        idx, n = loop.ring.index, loop.n
        s["q_deg"] = [math.degrees(latest[idx[f"q{j}"]]) for j in range(n)]
        s["e_deg"] = [math.degrees(latest[idx[f"e{j}"]]) for j in range(n)]
        s["tau"] = [latest[idx[f"tau{j}"]] for j in range(n)]
        s["gain"] = [latest[idx[f"gain{j}"]] for j in range(n)]
    return s


__all__ = ["loop_status"]
