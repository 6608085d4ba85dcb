"""What a latched fault does, one small strategy each: disable the drives, command zero, or hold.

The loop asks the configured reaction for the torque of every faulted cycle (None: send no
commands, the drives are disabled). 'hold' needs feedback it can trust; after a fault that
makes the feedback untrustworthy it escalates to 'disable'. Motion never resumes by itself:
only an explicit reset leaves the faulted state.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from cdr_rt.config import RunConfig
from cdr_rt.controllers import Measurement, Reference, make_default
from cdr_rt.rt.interfaces import Session
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.safety import INTERNAL_ERROR, NO_FEEDBACK, Fault
from cdr_rt.rt.supervision import NO_FEEDBACK_CAUSES

log = logging.getLogger("cdr_rt.rt.loop")

# A disabled robot is kept disabled: the safe state is re-sent this often, so a drive that was
# unreachable or rebooted gets it again when it comes back instead of replaying its last command.
SAFE_REPEAT_CYCLES = 100


class Robot:
    """What a reaction may act on (and nothing else of the loop): the session and drivers (to
    disable them), the torque sent last (read, never written), the torque limits, the fallback
    law's configuration and the running law's inertia estimate."""

    def __init__(self, run: RunConfig, session: Session, drivers: list, tau: np.ndarray, tau_max: np.ndarray,
                 torque_lag: int, mbar: Callable[[], np.ndarray | None]):
        self.run = run
        self.session = session
        self.drivers = drivers
        self.n = run.n_joints
        self.T = run.loop.period
        self.tau = tau
        self.tau_max = tau_max
        self.torque_lag = torque_lag
        self.mbar = mbar


class Reaction:
    name = ""
    commands = True             # whether the loop keeps sending torque commands
    since: int | None = None    # the cycle the safe state started

    def start(self, robot: Robot, rec: CycleRecord) -> None:
        """Called once, in the cycle that latched the fault."""

    def torque(self, robot: Robot, rec: CycleRecord) -> np.ndarray | None:
        raise NotImplementedError  # pragma: no cover


class Disable(Reaction):
    """Each protocol's safe state (quick stop / exit motor mode / idle), drives disabled."""

    name = "disable"
    commands = False

    def start(self, robot, rec):
        robot.session.shutdown(robot.drivers)
        self.since = rec.k

    def torque(self, robot, rec):
        since = self.since
        if since is not None and (rec.k - since) % SAFE_REPEAT_CYCLES == 0 and rec.k != since:
            robot.session.shutdown(robot.drivers)
        return None


class ZeroTorque(Reaction):
    """Drives stay enabled, commanded zero torque every cycle (a brake-less robot sags under gravity)."""

    name = "zero_torque"

    def start(self, robot, rec):
        self.since = rec.k

    def torque(self, robot, rec):
        return np.zeros(robot.n)


class Hold(Reaction):
    """The fallback controller holds the measured position, inside the torque limits."""

    name = "hold"

    def start(self, robot, rec):
        cfg = robot.run
        self.ctrl = make_default(cfg.safety.fallback, robot.n, robot.T, cfg.controller.estimation, robot.mbar(),
                                 torque_lag=robot.torque_lag)
        self.ref = Reference(np.array(rec.q, dtype=float), np.zeros(robot.n), np.zeros(robot.n))
        self.ctrl.reset(Measurement(rec.q, rec.qd, rec.qdd, robot.tau), self.ref, robot.tau)
        self.since = rec.k
        log.warning("holding position %s deg with %s", np.round(np.degrees(rec.q), 3).tolist(), self.ctrl.name)

    def torque(self, robot, rec):
        tau = self.ctrl.update(Measurement(rec.q, rec.qd, rec.qdd, robot.tau, rec.hold), self.ref)
        lim = robot.tau_max
        return np.minimum(np.maximum(np.nan_to_num(tau), -lim), lim)


REACTIONS = {r.name: r for r in (Disable, ZeroTorque, Hold)}


def reaction_for(configured: str, cause: str, feedback_ok: bool) -> Reaction:
    """The configured reaction, or 'disable' where holding needs feedback that cannot be trusted."""
    if configured == "hold" and (cause in NO_FEEDBACK or cause in NO_FEEDBACK_CAUSES or not feedback_ok):
        configured = "disable"
    return REACTIONS[configured]()


class FaultStage:
    """The safe state of a latched fault: the configured reaction, started once in the cycle that
    latched it, asked for every faulted cycle's torque until an explicit reset (`clear`).

    Ports (of the CycleRecord): reads k, finite, q, qd, qdd, hold; returns the torque to send
    (None: send nothing)."""

    def __init__(self, configured: str, robot: Robot):
        self.configured = configured
        self.robot = robot
        self.reaction: Reaction | None = None
        self.fault_cycle: int | None = None
        self.on_fault: list[Callable[[Fault], None]] = []     # told in the cycle that latched a fault

    @property
    def safe_since_cycle(self) -> int | None:
        return None if self.reaction is None else self.reaction.since

    def react(self, fault: Fault, rec: CycleRecord, latched: Callable[[Fault], None]) -> np.ndarray | None:
        """The cycle's torque under the fault; the first faulted cycle starts the safe state and
        then tells `latched`."""
        if self.reaction is None:
            self.fault_cycle = rec.k
            self.reaction = reaction_for(self.configured, fault.cause, rec.finite)
            self.reaction.start(self.robot, rec)
            latched(fault)
        return self.reaction.torque(self.robot, rec)

    def fail_safe(self, rec: CycleRecord) -> bool:
        """A cycle raised: the drives disabled, unless a reaction that sends nothing already runs
        (then False: nothing new happened)."""
        if self.reaction is not None and not self.reaction.commands:
            return False
        try:
            self.reaction = reaction_for("disable", INTERNAL_ERROR, False)
            self.fault_cycle = rec.k
            self.reaction.start(self.robot, rec)
        except Exception:  # best effort: the drives' own watchdogs are the last line
            log.exception("safe state after a failed cycle")
        return True

    def clear(self) -> bool:
        """An explicit reset: whether the drives need bringing up again (a reaction disabled them)."""
        disabled = self.reaction is not None and not self.reaction.commands
        self.reaction = self.fault_cycle = None
        return disabled
