"""Lockstep runs are exactly reproducible: the same run twice gives the same plant, bit for bit.

python-can's BusABC.recv re-waits for what is left of its timeout on the wall clock; on the lockstep
simulator that advanced the plant by a wall-clock-dependent amount, so the plant's truth (and every
fault-table RMS compared against a clean run) changed from one run to the next.
"""

import numpy as np
import pytest

from cdr_rt.service.launch import launch

from helpers import lockstep_run


def _truth(protocol: str, cycles: int) -> np.ndarray:
    L = launch(lockstep_run(protocol))
    loop, sim = L.loop, L.sims[0]
    try:
        loop.start()
        loop.begin()
        rows = []
        for _ in range(cycles):
            loop.cycle()
            rows.append([sim.t, *sim.q, *loop.tau])
        return np.array(rows)
    finally:
        loop.stop()
        L.close()


@pytest.mark.parametrize("protocol", ["cia402", "mit", "odrive"])
def test_the_same_lockstep_run_twice_is_identical(protocol):
    a, b = _truth(protocol, 600), _truth(protocol, 600)
    assert np.array_equal(a, b), f"first difference at cycle {int(np.argmax(np.any(a != b, axis=1)))}"


def test_an_empty_lockstep_wait_spends_exactly_its_timeout():
    L = launch(lockstep_run("cia402"))
    try:
        bus = next(iter(L.loop.buses.values())).bus
        sim = L.sims[0]
        while bus.recv(0) is not None:       # drain what bring-up left queued
            pass
        bus.set_filters([{"can_id": 0x7FF, "can_mask": 0x7FF}])   # nothing on this bus matches
        t0 = sim.t
        assert bus.recv(0.0042) is None
        assert sim.t == pytest.approx(t0 + 0.0042, abs=1e-12)
    finally:
        L.close()
