#!/usr/bin/env python3
"""What one estimator update costs: 2 joints (the control loop's per-cycle call) and 1000 x 2 batched.

Run from the repository root: .venv/bin/python scripts/estimator_speed.py [--quick]
Prints the median time per update() for every method, compiled by numba (the `sim` extra) and as
plain Python (the same kernel's py_func: what runs without numba), and the numpy `filters` method.
A measurement, not a test. It reports CPU time per call (time.process_time): on a shared machine
the wall clock also counts the time other processes hold the core, which this does not.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from cdr_rt.estimation import ESOConfig, EstimationConfig, FilterConfig, KalmanConfig, LevantConfig, make_estimator

T = 0.001
CONFIGS = {
    "filters (numpy)": EstimationConfig(velocity_filter=FilterConfig(order=2, cutoff_hz=70.0),
                                        nhat_filter=FilterConfig(order=1, cutoff_hz=50.0)),
    "kalman+tau": EstimationConfig(method="kalman", kalman=KalmanConfig(bandwidth_hz=(70.0,), torque_input=True,
                                                                        inertia=(0.75, 0.4))),
    "eso+tau": EstimationConfig(method="eso", eso=ESOConfig(bandwidth_hz=(70.0,), torque_input=True)),
    "levant": EstimationConfig(method="levant", levant=LevantConfig()),
}


def per_call_us(est, shape, calls: int, rounds: int = 7) -> float:
    rng = np.random.default_rng(0)
    q = rng.normal(0, 1e-3, (calls,) + shape)
    tau = rng.normal(0, 1, shape)
    est.reset(np.zeros(shape))
    out = []
    for _ in range(rounds):
        t0 = time.process_time()
        for k in range(calls):
            est.update(q[k], None, tau)
        out.append((time.process_time() - t0) / calls * 1e6)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls (a rough figure in ~2 s)")
    args = ap.parse_args()
    n2, nb = (500, 20) if args.quick else (3000, 200)
    mbar2, mbarb = np.full(2, 0.15), np.full((1000, 2), 0.15)
    print(f"{'estimator':<18} {'path':<13} {'2 joints [us]':>14} {'1000 x 2 [us]':>14}   (CPU time per update)")
    for name, cfg in CONFIGS.items():
        paths = [("numpy", None)] if cfg.method == "filters" else [("numba", "jit"), ("plain Python", "py")]
        for label, how in paths:
            e2, eb = make_estimator(cfg, T, mbar=mbar2), make_estimator(cfg, T, mbar=mbarb)
            if how == "py":
                for e in (e2, eb):
                    e._step = getattr(e._step, "py_func", e._step)
            a = per_call_us(e2, (2,), n2)
            b = per_call_us(eb, (1000, 2), nb if how != "py" else 5, rounds=7 if how != "py" else 3)
            print(f"{name:<18} {label:<13} {a:>14.2f} {b:>14.1f}", flush=True)


if __name__ == "__main__":
    main()
