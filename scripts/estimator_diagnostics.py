#!/usr/bin/env python3
"""Where the encoder's noise costs accuracy: the numbers behind docs/estimators.md, "Why these results".

Run from the repository root: .venv/bin/python scripts/estimator_diagnostics.py
Case 1, pid_nftsm_robot.yaml gains, lockstep, 20 s, substitute rigid part. Prints
1. an oracle estimator (the simulator's true velocity, qdd its difference over the interval, i.e. the
   mean acceleration the last torque caused) with the ideal and the 17-bit sensor: what quantising
   the position alone costs;
2. the adaptive gain k3hat (eq 14), its mean after 1 s, for the differences, the robot filters and
   the proposed Kalman filter, ideal and 17 bit;
3. the paper's law (ideal sensor) with k3hat pinned at k3min and at k3max.
The oracle wraps the simulator's measure() for the length of this script to read its state.
"""

from __future__ import annotations

import numpy as np

import cdr_rt.study.runner as study
import sim_bus.plant as plant_mod
from cdr_rt.study.estimator_compare import CANDIDATES, _row_run, base_run
from cdr_rt.study.runner import simulate, with_overrides

BY = {c.name: c for c in CANDIDATES}
_plant: dict = {}
_measure = plant_mod.Plant.measure


def _measure_and_keep(self):
    _plant["p"] = self
    return _measure(self)


class Oracle:
    """qd = the plant's velocity, qdd = its change over the last interval / T (the test's oracle)."""

    def __init__(self, period: float):
        self.period = period

    def reset(self, q, qd=None, qdd=None):
        self.qd = np.zeros_like(q) if qd is None else np.asarray(qd, dtype=float)
        self.qdd = np.zeros_like(q)

    def update(self, q, dt=None, tau=None):
        v = _plant["p"].qd.reshape(np.shape(q)).copy()
        self.qdd = (v - self.qd) / self.period
        self.qd = v
        return self.qd, self.qdd


def rms(m) -> str:
    return "diverged" if m["diverged"] else "/".join(f"{x:.4f}" for x in m["rms_deg_after_1s"])


def main() -> None:
    base = base_run()
    plant_mod.Plant.measure = _measure_and_keep
    make = study.make_estimator
    study.make_estimator = lambda cfg, period, mbar=None: Oracle(period)
    try:
        for s in ("ideal", "17"):
            m = simulate(_row_run(base, BY["differences"], s, 0, None), record=False).metrics[0]
            print(f"1. oracle estimator, sensor {s:>5}: RMS after 1 s {rms(m)} deg")
    finally:
        study.make_estimator = make
        plant_mod.Plant.measure = _measure
    for name in ("differences", "filters", "kalman+tau_j"):
        for s in ("ideal", "17"):
            r = simulate(_row_run(base, BY[name], s, 0, None), record=True)
            k1 = int(round(1.0 / base.loop.period))
            g = r.series["gain"][k1:, 0].mean(axis=0)
            print(f"2. {name:<13} sensor {s:>5}: RMS after 1 s {rms(r.metrics[0])} deg, "
                  f"k3hat mean after 1 s {g[0]:.2f}/{g[1]:.2f}")
    gains = base.controller.gains
    for label, lo, hi in (("k3min", gains.k3min[0], gains.k3min[0] * 1.001),
                          ("k3max", gains.k3max[0] * 0.999, gains.k3max[0])):
        run = with_overrides(_row_run(base, BY["differences"], "ideal", 0, None),
                             {"controller.gains.k3min": lo, "controller.gains.k3max": hi})
        print(f"3. paper's law, ideal sensor, k3hat pinned at {label}: RMS after 1 s "
              f"{rms(simulate(run, record=False).metrics[0])} deg")


if __name__ == "__main__":
    main()
