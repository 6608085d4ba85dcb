"""A behaviour signature of every shipped run: a hash of 2500 lockstep cycles of the torques and the
joint positions. Run it before and after a change that must not change behaviour (a refactor) and
compare: equal hashes mean bit-identical cycles.

Usage: .venv/bin/python scripts/lockstep_signature.py [RUN ...]   (default: the five shipped robots' runs)
"""

from __future__ import annotations

import hashlib
import sys

import numpy as np

from cdr_rt.config import load_run
from cdr_rt.service import paths
from cdr_rt.service.launch import launch

RUNS = ("default", "sim_mit", "sim_odrive", "arm6", "arm12")
CYCLES = 2500


def signature(name: str) -> tuple[str, list[float]]:
    run = load_run(paths.config("runs", f"{name}.yaml"), {"loop.clock": "lockstep"})
    L = launch(run)
    h = hashlib.sha256()
    try:
        L.loop.start()
        L.loop.begin()
        for _ in range(CYCLES):
            L.loop.cycle()
            h.update(np.asarray(L.loop.rec.tau, dtype=float).tobytes())
            h.update(np.asarray(L.loop.rec.q, dtype=float).tobytes())
        rms = list(L.loop.tracking()["rms_deg"])
    finally:
        L.loop.stop()
        L.close()
    return h.hexdigest()[:16], rms


def main(names: list[str]) -> int:
    for name in names or RUNS:
        digest, rms = signature(name)
        print(f"{name:12s} {digest}  rms {[f'{x:.5f}' for x in rms]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
