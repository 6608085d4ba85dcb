"""The reference stage: what the loop tracks, sampled once per cycle.

The run's motion (the case's trajectory, or a hold of the measured pose) joined from the
measured state at each begin over a shaped transition (cdr_rt.reference.join), or an
operator's source (setpoints, a trajectory file) switched to at a cycle boundary. The loop's
clock (cycle k, time k T) runs on across resets; the motion keeps a clock of its own
(sampled at rec.t - t0).

Ports (of the CycleRecord): `sample` reads t and returns the reference (the loop's safety
stage clamps it into rec.ref); `start` reads t, q; `switch` passes the record to the source.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from cdr_rt.config import RunConfig
from cdr_rt.controllers import Reference
from cdr_rt.reference.join import HoldMeasured, Joined
from cdr_rt.reference.setpoints import Limits
from cdr_rt.reference.trajectory import Trajectory
from cdr_rt.rt.interfaces import ReferenceSource
from cdr_rt.rt.record import CycleRecord

log = logging.getLogger("cdr_rt.rt.loop")

Event = Callable[[str, str, "dict | None"], None]


class ReferenceStage:
    """The motion, the source followed now, and the transition between them."""

    def __init__(self, run: RunConfig, event: Event):
        n, T = run.n_joints, run.loop.period
        self.n, self.T = n, T
        self.case = run.case.name
        self.event = event
        self.motion: ReferenceSource = HoldMeasured(n) if run.case.reference.type == "hold_measured" \
            else Trajectory(run.case.reference, n, T)
        self.traj: ReferenceSource = self.motion
        sp = run.setpoints
        self.join_limits = Limits.of(run.robot.joints, sp)
        self.join_tolerance = (math.radians(sp.join_tolerance_deg), math.radians(sp.join_tolerance_deg_s))
        self.t_begin = 0.0                       # loop time the motion last started (metrics after 1 s count from it)
        self.t0 = 0.0                            # the reference is sampled at rec.t - t0 (the motion's clock)
        self.joining: Joined | None = None       # the transition from the measured state, while it runs

    def sample(self, rec: CycleRecord) -> Reference:
        """The reference at the cycle's time (the motion takes over where its transition ends)."""
        joining = self.joining
        if joining is not None and rec.t >= joining.t_join - 0.5 * self.T:
            self._joined(joining)
        return self.traj.sample(rec.t - self.t0)

    def start(self, rec: CycleRecord, q: np.ndarray, v: np.ndarray) -> None:
        """From the measured state: the run's motion joined over a transition, a hold of the pose,
        or (an operator's source: setpoints, a trajectory) that source's own restart, which holds
        where the robot is until it is told more (it never resumes a command given before a fault)."""
        self.t_begin = rec.t
        src = self.traj
        self.joining, self.t0 = None, 0.0
        if src is not self.motion and not isinstance(src, (Joined, HoldMeasured)):
            rec.qd[:] = v                        # the operator's source restarts from the measured state
            src.reset()
            rec.qd[:] = 0.0
            self.event("reference", f"{type(src).__name__} restarted at the measured pose {_deg(q)} deg",
                       {"q_deg": np.degrees(q).tolist()})
            return
        if isinstance(self.motion, HoldMeasured):
            self.motion.hold(q)
            self.traj = self.motion
            self.event("reference", f"holding the measured pose {_deg(q)} deg", {"hold_deg": np.degrees(q).tolist()})
            return
        joined = Joined(self.motion, self.join_limits, self.T, self.join_tolerance, name=f"case {self.case}")
        try:
            plan = joined.start(rec.t, q, v)
        except ValueError as exc:           # no transition within the limits: hold instead
            log.error("%s; holding the measured pose", exc)
            hold = HoldMeasured(self.n)
            hold.hold(q)
            self.traj = hold
            self.event("reference", f"{exc}; holding the measured pose", {"hold_deg": np.degrees(q).tolist()})
            return
        if not plan["transition"]:
            self.traj, self.t0 = self.motion, rec.t
            return
        self.traj, self.joining = joined, joined
        self.t_begin = joined.t_join            # "after 1 s" of the motion, as in a study
        self.event("transition", f"from {_deg(q)} deg to the {joined.name}'s start {_deg(joined.q_to)} deg "
                   f"over {plan['duration_s']:.3f} s; the case's clock starts at the join", plan)
        log.info("reference: a %.3f s transition from %s deg to the %s's start, then the case",
                 plan["duration_s"], _deg(q), joined.name)

    def _joined(self, joined: Joined) -> None:
        """The transition ended: the motion from its t = 0, on the loop's grid."""
        self.joining = None
        self.traj, self.t0 = self.motion, joined.t_join
        self.event("joined", f"the {joined.name} starts at t = {joined.t_join:.3f} s", {"t_join": joined.t_join})

    def switch(self, rec: CycleRecord, source: ReferenceSource) -> dict:
        """Follow `source` from this cycle (a request applied at the boundary)."""
        start = getattr(source, "start", None)
        if start is not None:
            start(rec)
        self.traj, self.t0, self.joining = source, 0.0, None
        log.info("reference source: %s from t=%.3f s", type(source).__name__, rec.t)
        return {"source": type(source).__name__, "t": rec.t}

    def status(self, t: float) -> dict[str, Any]:
        """What the loop tracks: the transition to the motion, the motion (on its own clock), a
        hold, or an operator's source."""
        if self.joining is not None:
            return self.joining.status(t)
        src = self.traj
        if src is self.motion and not isinstance(src, HoldMeasured):
            return {"source": f"case {self.case}", "joining": False, "motion_time_s": t - self.t0}
        sub = getattr(src, "status", None)
        return sub() if sub is not None else {"source": type(src).__name__}


def _deg(q: np.ndarray) -> str:
    return "/".join(f"{x:.2f}" for x in np.degrees(q))


__all__ = ["ReferenceStage"]
