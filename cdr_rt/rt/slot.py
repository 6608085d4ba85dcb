"""The controller slot: the running law, the swap to another one, its bumpless start.

A swap is built off the control thread (`request`: a Request the loop's inbox holds) and
applied at a cycle boundary (`swap`), or dropped: a request refused (faulted, not running,
superseded) never applies later, and a fault drops what is pending.

Ports (of the CycleRecord): `control` reads q, qd, qdd, hold, ref (the law's inputs from the
estimate stage) and writes tau_cmd; `swap` and `reset` read q, qd, qdd, ref.
"""

from __future__ import annotations

import logging

import numpy as np

from cdr_rt.config import ControllerConfig
from cdr_rt.controllers import REGISTRY, Controller, Measurement, make_controller
from cdr_rt.rt.estimate import EstimateStage
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.requests import Request

log = logging.getLogger("cdr_rt.rt.loop")


class ControllerSlot:
    """Owns the running controller and its configuration; counts swaps."""

    def __init__(self, cfg: ControllerConfig, period: float, torque_lag: int):
        self.T = period
        self.torque_lag = torque_lag
        self.cfg = cfg
        self.ctrl: Controller = self.make(cfg)
        self.swaps = 0
        self.swap_cycle: int | None = None

    def make(self, cfg: ControllerConfig) -> Controller:
        """The controller for cfg (its update is one compiled call)."""
        return make_controller(cfg, self.T, torque_lag=self.torque_lag)

    @property
    def mbar(self) -> np.ndarray | None:
        return self.ctrl.p.get("mbar")

    def reset(self, q: np.ndarray, rec: CycleRecord, tau: np.ndarray) -> None:
        """Start the running law from the measured position q and the torque `tau` (a begin)."""
        self.ctrl.reset(Measurement(q, rec.qd, rec.qdd, tau.copy()), rec.ref, tau.copy())

    def renew(self) -> None:
        """A fresh law of the running configuration (after a fault: no state carried over)."""
        self.ctrl = self.make(self.cfg)

    def request(self, cfg: ControllerConfig, estimate: EstimateStage, tau: np.ndarray, what: str = "") -> Request:
        """A swap to cfg, built now (off the control thread), to apply at a cycle boundary."""
        if cfg.type not in REGISTRY:
            raise ValueError(f"unknown controller type {cfg.type!r}")
        ctrl = self.make(cfg)
        return Request("swap", lambda rec: self.swap(rec, cfg, ctrl, estimate, tau), what or f"swap to {cfg.type}")

    def swap(self, rec: CycleRecord, cfg: ControllerConfig, ctrl: Controller,
             estimate: EstimateStage, tau: np.ndarray) -> dict:
        if cfg.estimation != self.cfg.estimation:
            estimate.rebuild(cfg.estimation, ctrl.p.get("mbar"), rec)
        # Bumpless: the new controller starts from the measured state and the last torque.
        ctrl.reset(Measurement(rec.q, rec.qd, rec.qdd, tau), rec.ref, tau)
        self.ctrl, self.cfg = ctrl, cfg
        self.swaps += 1
        self.swap_cycle = rec.k
        log.info("controller swapped to %s at cycle %d", cfg.type, rec.k)
        return {"controller": cfg.type}

    def control(self, rec: CycleRecord, q_law: np.ndarray, ref_law, tau: np.ndarray) -> np.ndarray:
        """The law's torque (rec.tau_cmd) from its inputs and the torque sent last cycle."""
        rec.tau_cmd[:] = self.ctrl.update(Measurement(q_law, rec.qd, rec.qdd, tau, rec.hold), ref_law)
        return rec.tau_cmd


__all__ = ["ControllerSlot"]
