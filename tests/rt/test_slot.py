"""The controller slot (cdr_rt.rt.slot): a swap is built off the control thread and applied at a
cycle boundary, bumplessly, or not at all."""

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cdr_rt.controllers import Measurement
from cdr_rt.rt.estimate import EstimateStage
from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.requests import State
from cdr_rt.rt.slot import ControllerSlot

from helpers import controller_cfg

T, N = 0.001, 2


@pytest.fixture
def slot_and_record():
    cfg = controller_cfg("pid_nftsm")
    slot = ControllerSlot(cfg, T, torque_lag=0)
    rec = CycleRecord(N, T)
    rec.q[:], rec.qd[:] = (0.1, -0.2), (0.3, 0.0)
    rec.ref.q[:] = (0.12, -0.18)
    slot.reset(rec.q.copy(), rec, np.zeros(N))
    est = EstimateStage(cfg.estimation, T, N, slot.mbar)
    return slot, rec, est


def test_an_unknown_type_is_refused_where_it_is_asked(slot_and_record):
    slot, _, est = slot_and_record
    with pytest.raises(ValueError, match="unknown controller type 'nope'"):
        slot.request(dataclasses.replace(controller_cfg("pid"), type="nope"), est, np.zeros(N))


def test_a_dropped_swap_never_applies(slot_and_record):
    slot, rec, est = slot_and_record
    before = slot.ctrl
    req = slot.request(controller_cfg("pid"), est, np.zeros(N))
    assert req.drop("the loop faulted")
    assert not req.run(rec)                     # the boundary after the drop: nothing happens
    assert slot.ctrl is before and slot.swaps == 0 and slot.cfg.type == "pid_nftsm"
    assert req.state is State.DROPPED


def test_a_swap_applies_once_and_starts_bumplessly(slot_and_record):
    slot, rec, est = slot_and_record
    tau = np.array([0.7, -0.4])                 # the torque sent last cycle
    req = slot.request(controller_cfg("pid"), est, tau)
    rec.k = 41
    assert req.run(rec) and not req.run(rec)
    assert slot.cfg.type == "pid" and slot.swaps == 1 and slot.swap_cycle == 41
    # the new law's first torque continues from the last one sent, not from zero
    out = slot.control(rec, rec.q, rec.ref, tau)
    assert out is rec.tau_cmd
    assert np.abs(out - tau).max() < 0.05, out
    fresh = ControllerSlot(controller_cfg("pid"), T, 0)
    fresh.ctrl.reset(Measurement(rec.q, rec.qd, rec.qdd, np.zeros(N)), rec.ref, np.zeros(N))
    cold = fresh.ctrl.update(Measurement(rec.q, rec.qd, rec.qdd, np.zeros(N), rec.hold), rec.ref)
    assert np.abs(cold - tau).max() > np.abs(out - tau).max()


def test_reactions_act_on_a_narrow_interface_not_on_the_loop():
    """No import cycle: the safe state's strategies import neither the loop nor its stages' wiring."""
    src = Path(__file__).resolve().parents[2] / "cdr_rt" / "rt" / "reactions.py"
    imported = {n.module for n in ast.walk(ast.parse(src.read_text())) if isinstance(n, ast.ImportFrom)}
    assert "cdr_rt.rt.loop" not in imported and imported, imported
