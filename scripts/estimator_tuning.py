#!/usr/bin/env python3
"""How the torque-driven observers were tuned: bandwidth x model inertia J on case 1.

Run from the repository root, e.g.
  .venv/bin/python scripts/estimator_tuning.py --method kalman --bandwidth 60,65,70,75 \
      --inertia 0.75:0.45,0.75:0.4,0.8:0.5,0.7:0.45
Prints, per setting, the proposed controller's RMS after 1 s (pid_nftsm_robot.yaml gains, case 1,
lockstep, substitute rigid part) as a multiple of the ideal-sensor RMS of the paper's law, for the
ideal sensor, a 17-bit and a 16-bit joint encoder (values joint 1/joint 2; inf = diverged). The
issue's targets: <= 1.2 (ideal) and <= 2 (17 bit) on every joint, in the same configuration.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from cdr_rt.study.estimator_compare import Candidate, _row_run, base_run
from cdr_rt.study.runner import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="kalman", choices=["kalman", "eso", "levant"])
    ap.add_argument("--bandwidth", default="60,70,80", help="Hz (kalman, eso) or L in rad/s^3 (levant), comma list")
    ap.add_argument("--inertia", default="0.75:0.4", help="J per joint as j1:j2, comma list; 'mbar' = the law's")
    ap.add_argument("--sensors", default="ideal,17,16")
    ap.add_argument("--duration", type=float, default=None)
    args = ap.parse_args()
    base = base_run()
    sensors = args.sensors.split(",")
    ref = simulate(_row_run(base, Candidate("ref", "", {}), "ideal", 0, args.duration), record=False)
    ref_rms = np.array(ref.metrics[0]["rms_deg_after_1s"])
    print(f"reference (paper's law, ideal sensor) RMS after 1 s: {ref_rms.round(4)} deg")
    key = "lipschitz" if args.method == "levant" else "bandwidth_hz"
    for bw, j in itertools.product(args.bandwidth.split(","), args.inertia.split(",")):
        opts = {key: float(bw), "torque_input": True}
        if j != "mbar":
            opts["inertia"] = [float(x) for x in j.split(":")]
        cand = Candidate("tune", "", {"method": args.method, args.method: opts})
        with np.errstate(over="ignore", invalid="ignore"):
            ms = simulate([_row_run(base, cand, s, 0, args.duration) for s in sensors], record=False).metrics
        cells = ["/".join(f"{x / r:.2f}" for x, r in zip(m["rms_deg_after_1s"], ref_rms)) for m in ms]
        print(f"{key} {bw:>6} J {j:<10} " + "  ".join(f"{s}: {c}" for s, c in zip(sensors, cells)), flush=True)


if __name__ == "__main__":
    main()
