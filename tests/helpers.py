"""Shared test helpers (imported by the test modules; conftest.py holds only fixtures and hooks)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from cdr_rt.config import load_run, load_section
from cdr_rt.protocols import PROTOCOLS
from cdr_rt.protocols import protocol as protocol_bundle

# `make fuzz` (HYPOTHESIS_PROFILE=fuzz) widens every property-based test by this factor and
# draws new random examples; `make test` replays the same derandomized examples every run.
FUZZ_FACTOR = int(os.environ.get("CDR_FUZZ_FACTOR", "20"))


def examples(n: int) -> int:
    """max_examples for a property test: n in CI, n x FUZZ_FACTOR under `make fuzz`."""
    return n * FUZZ_FACTOR if os.environ.get("HYPOTHESIS_PROFILE") == "fuzz" else n


ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def controller_cfg(name: str, n: int = 2):
    return load_section("controller", CONFIGS / "controllers" / f"{name}.yaml", n)


def with_controller(run, name: str):
    return dataclasses.replace(run, controller=controller_cfg(name, run.n_joints))


CONTROLLERS = ("pid_nftsm", "wang_nftsm", "van_pid_nftsm", "tde_pd", "pid")


RUNS = {name: p.shipped_run for name, p in PROTOCOLS.items()}      # protocol -> its shipped run's name


def lockstep_run(protocol: str = "cia402", **overrides):
    """The default run on the given protocol's robot, on the lockstep simulator."""

    return load_run(protocol_bundle(protocol).run_file(), {"loop.clock": "lockstep", **overrides})


def started(launched, protocol: str = "cia402", **overrides):
    """A lockstep run launched (the `launched` fixture), its drives enabled and the loop begun."""
    L = launched(protocol, **overrides)
    L.loop.start()
    L.loop.begin()
    return L
