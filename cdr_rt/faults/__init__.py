"""`cdr-rt faults`: every fault scenario on each protocol, in lockstep simulation, one table.

Expected outcomes: isolated frame loss, duplicates and one-period jitter ride through with a
tracking RMS within 10 % of the clean run; loss past the feedback watchdog, corrupted values
that decode to non-finite or out-of-range numbers, drive faults, silent or rebooting drives,
and an overrun streak reach the safe state within 2 cycles of detection, with no torque above
the limit after it and no motion until an explicit reset. An encoder spike may do either, but
never produces a torque above the limit. Where the loop or the bus under it is what failed (a
frozen host, a bus-off interface, a babbling node), the drives must reach their safe state on
their own drive-side timeouts, judged by the simulated drives' truth (sim_bus.faults.DriveWatch).
Every row runs a bus spy: not one frame with a non-finite or over-limit torque leaves the service.

The modules: `scenarios` (the table), `spy` (TorqueSpy), `lockstep` (run_scenario), `bus_vanish`
and `host_death` (the real-time rows, in separate processes: `procs`), `judges`, `cli` (main, the
table). The injectors are the simulator's (sim_bus.injectors); the runners are imported on first
use. docs/reliability.md: what each row means.
"""

from __future__ import annotations

import importlib
from typing import Any

from cdr_rt.faults.judges import BLIP_S, KILL_SLACK_S, SAG_DEG, STEP_DEG, judge, judge_host_death
from cdr_rt.faults.procs import Daemon, Served, SocketcandSpy, free_port, wait_for
from cdr_rt.faults.scenarios import (
    CIA_VELOCITY,
    EITHER,
    HARNESS_KINDS,
    REALTIME_KINDS,
    RIDE,
    RIDE_ANY,
    SAFE,
    SAFE_DRIVE,
    SCENARIOS,
    SKIP,
    Scenario,
    drive_timeout_overrides,
)
from cdr_rt.faults.spy import TorqueSpy

# the runners start simulated robots: imported when first asked for, so that the table (and the CLI
# that lists its kinds) does not load the simulator
_RUNNERS = {"load_section_pid": "bus_vanish", "run_bus_vanish": "bus_vanish", "main": "cli",
            "host_death_runs": "host_death", "run_host_death": "host_death", "lockstep_run": "lockstep",
            "run_scenario": "lockstep"}


def __getattr__(name: str) -> Any:
    if name in _RUNNERS:
        return getattr(importlib.import_module(f"cdr_rt.faults.{_RUNNERS[name]}"), name)
    raise AttributeError(f"module 'cdr_rt.faults' has no attribute {name!r}")

__all__ = ["BLIP_S", "CIA_VELOCITY", "EITHER", "HARNESS_KINDS", "KILL_SLACK_S", "REALTIME_KINDS", "RIDE", "RIDE_ANY",
           "SAFE", "SAFE_DRIVE", "SAG_DEG", "SCENARIOS", "SKIP", "STEP_DEG", "Daemon", "Scenario", "Served",
           "SocketcandSpy", "TorqueSpy", "drive_timeout_overrides", "free_port", "host_death_runs", "judge",
           "judge_host_death", "load_section_pid", "lockstep_run", "main", "run_bus_vanish", "run_host_death",
           "run_scenario", "wait_for"]
