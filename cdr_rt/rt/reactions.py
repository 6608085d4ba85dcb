"""What a latched fault does, one small strategy each: disable the drives, command zero, or hold.

The loop asks the configured reaction for the torque of every faulted cycle (None: send no
commands, the drives are disabled). 'hold' needs feedback it can trust; after a fault that
makes the feedback untrustworthy it escalates to 'disable'. Motion never resumes by itself:
only an explicit reset leaves the faulted state.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from cdr_rt.controllers import Measurement, Reference, make_default
from cdr_rt.rt.safety import NO_FEEDBACK
from cdr_rt.rt.supervision import NO_FEEDBACK_CAUSES

if TYPE_CHECKING:
    from cdr_rt.rt.loop import ControlLoop
    from cdr_rt.rt.record import CycleRecord

log = logging.getLogger("cdr_rt.rt.loop")

# A disabled robot is kept disabled: the safe state is re-sent this often, so a drive that was
# unreachable or rebooted gets it again when it comes back instead of replaying its last command.
SAFE_REPEAT_CYCLES = 100


class Reaction:
    name = ""
    commands = True             # whether the loop keeps sending torque commands

    def start(self, loop: ControlLoop, rec: CycleRecord) -> None:
        """Called once, in the cycle that latched the fault."""

    def torque(self, loop: ControlLoop, rec: CycleRecord) -> np.ndarray | None:
        raise NotImplementedError  # pragma: no cover


class Disable(Reaction):
    """Each protocol's safe state (quick stop / exit motor mode / idle), drives disabled."""

    name = "disable"
    commands = False

    def start(self, loop, rec):
        loop.session.shutdown(loop.drivers)
        loop.safe_since_cycle = rec.k

    def torque(self, loop, rec):
        if (rec.k - loop.safe_since_cycle) % SAFE_REPEAT_CYCLES == 0 and rec.k != loop.safe_since_cycle:
            loop.session.shutdown(loop.drivers)
        return None


class ZeroTorque(Reaction):
    """Drives stay enabled, commanded zero torque every cycle (a brake-less robot sags under gravity)."""

    name = "zero_torque"

    def start(self, loop, rec):
        loop.safe_since_cycle = rec.k

    def torque(self, loop, rec):
        return np.zeros(loop.n)


class Hold(Reaction):
    """The fallback controller holds the measured position, inside the torque limits."""

    name = "hold"

    def start(self, loop, rec):
        cfg = loop.run_cfg
        mbar = loop.ctrl.p.get("mbar")
        self.ctrl = make_default(cfg.safety.fallback, loop.n, loop.T, cfg.controller.estimation, mbar,
                                 torque_lag=loop.feedback_delay)
        self.ref = Reference(np.array(rec.q, dtype=float), np.zeros(loop.n), np.zeros(loop.n))
        self.ctrl.reset(Measurement(rec.q, rec.qd, rec.qdd, loop.tau), self.ref, loop.tau)
        loop.safe_since_cycle = rec.k
        log.warning("holding position %s deg with %s", np.round(np.degrees(rec.q), 3).tolist(), self.ctrl.name)

    def torque(self, loop, rec):
        tau = self.ctrl.update(Measurement(rec.q, rec.qd, rec.qdd, loop.tau, rec.hold), self.ref)
        lim = loop.safety.tau_max
        return np.minimum(np.maximum(np.nan_to_num(tau), -lim), lim)


REACTIONS = {r.name: r for r in (Disable, ZeroTorque, Hold)}


def reaction_for(configured: str, cause: str, feedback_ok: bool) -> Reaction:
    """The configured reaction, or 'disable' where holding needs feedback that cannot be trusted."""
    if configured == "hold" and (cause in NO_FEEDBACK or cause in NO_FEEDBACK_CAUSES or not feedback_ok):
        configured = "disable"
    return REACTIONS[configured]()
