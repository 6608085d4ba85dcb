#!/usr/bin/env python3
"""The proposed control under a 17-bit joint encoder: where to put the low-pass filter.

Run from the repository root: .venv/bin/python scripts/encoder_filters.py
Prints case-1 RMS tracking error after 1 s (study runner, paper gains, substitute rigid part)
for the ideal sensor, naive differences, and filters on qd/qdd or on Nhat as a whole.
The comparison of every estimation method (Kalman, ESO, Levant, torque-driven observers) across
encoders, sensor delay and the TDE margin is `cdr-rt estimators` (docs/estimators.md).
"""

import dataclasses

from cdr_rt.config import load_run, load_section
from cdr_rt.study.runner import simulate, with_overrides

base = load_run("configs/runs/default.yaml")
base = dataclasses.replace(base, controller=load_section("controller", "configs/controllers/pid_nftsm.yaml", 2))
Q = {"robot.plant.sensor.bits": 17}
CASES = [
    ("ideal sensor, no filter", {}, {}),
    ("17 bit, no filter (naive differences)", Q, {}),
    ("17 bit, qd and qdd 1st order 100 Hz", Q, {"velocity_filter": {"order": 1, "cutoff_hz": 100},
                                                "acceleration_filter": {"order": 1, "cutoff_hz": 100}}),
    ("17 bit, Nhat 1st order 50 Hz", Q, {"nhat_filter": {"order": 1, "cutoff_hz": 50}}),
    ("17 bit, qd 2nd order 70 Hz", Q, {"velocity_filter": {"order": 2, "cutoff_hz": 70}}),
    ("17 bit, qd 2nd order 70 Hz + Nhat 1st order 50 Hz", Q, {"velocity_filter": {"order": 2, "cutoff_hz": 70},
                                                              "nhat_filter": {"order": 1, "cutoff_hz": 50}}),
    ("ideal sensor, qd 2nd order 70 Hz + Nhat 1st order 50 Hz", {}, {"velocity_filter": {"order": 2, "cutoff_hz": 70},
                                                                     "nhat_filter": {"order": 1, "cutoff_hz": 50}}),
]
for label, ov, est in CASES:
    run = with_overrides(base, {**ov, **{f"controller.estimation.{k}": v for k, v in est.items()}})
    m = simulate(run, record=False).metrics[0]
    r = "diverged" if m["diverged"] else "/".join(f"{x:.4f}" for x in m["rms_deg_after_1s"])
    print(f"{label:58s} RMS after 1 s [deg]: {r}")
