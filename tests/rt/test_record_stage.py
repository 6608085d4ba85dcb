"""The record stage (cdr_rt.rt.record_stage) fills a telemetry row in the order of the one column
definition (cdr_rt.rt.telemetry.JOINT_COLUMNS, CYCLE_COLUMNS) that the recording and the status read."""

import numpy as np

from cdr_rt.rt.telemetry import CYCLE_COLUMNS, JOINT_COLUMNS, columns
from cdr_rt.service.launch import launch

from helpers import lockstep_run


def test_each_named_column_holds_what_the_cycle_did():
    L = launch(lockstep_run("cia402", **{"case.duration": 1.0}))
    try:
        loop = L.loop
        loop.start()
        loop.begin()
        for _ in range(60):
            loop.cycle()
        rec, ring = loop.rec, loop.ring
        row, ix = ring.latest(), ring.index
        assert list(ring.index) == columns(loop.n)
        internals = loop.ctrl.internals
        want = {"q": rec.q, "qd": rec.qd, "ref": rec.ref.q, "e": loop.recorder.tracking.e, "tau_cmd": rec.tau_cmd,
                "tau": rec.tau, "s_pid": internals[loop.ctrl.sliding_variable],
                "gain": internals[loop.ctrl.adaptive_gain], "nhat": internals[loop.ctrl.tde_estimate]}
        assert set(want) == set(JOINT_COLUMNS)
        for name, values in want.items():
            got = np.array([row[ix[f"{name}{j}"]] for j in range(loop.n)])
            assert np.array_equal(got, np.asarray(values, dtype=float)), name
        assert (row[ix["t"]], row[ix["cycle"]]) == (rec.t, rec.k - 1)     # k moved on after the record
        cyc = dict(zip(CYCLE_COLUMNS, (rec.wake_delay, rec.read_s, rec.compute_s, rec.write_s, rec.cycle_s,
                                       0.0, float(loop.safety.clamped_total)), strict=False))
        for name, value in cyc.items():
            assert row[ix[name]] == value, name
        assert np.abs(want["e"]).max() > 0 and np.abs(rec.tau).max() > 0     # a row of a moving robot
    finally:
        L.loop.stop()
        L.close()
