"""Fault injection in the simulated bus: seeded, per run, counted; and the drives' truth, watched.

A FaultSpec names a fault kind and its parameters; `injector(sim, spec)` puts the kind's
strategy (sim_bus.injectors, one class per kind) on a SimRobot. The kinds: frames towards the
service lost, duplicated, delayed, reordered or corrupted; encoder and drive faults; faults of
the bus itself (SocketCAN error frames, an interface error-passive or bus-off, a babbling node,
a second master); numbers from a drive that still talks (a frozen position under a live
velocity, a drive in current limit, a slack cable). A DriveWatch (sim_bus.drive_watch) records
what every simulated drive did and when. docs/reliability.md: the table these make.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cdr_rt.config import FAULT_KINDS, FaultConfig

from .drive_watch import ZERO_TORQUE, DriveWatch, is_safe, state_text
from .injectors import INJECTORS, Injector, error_frame

# beyond the run file's `faults:` kinds (cdr_rt.config.FAULT_KINDS): the bus, another node, a drive
# that reports wrong numbers
BUS_KINDS = ("error_frames", "error_passive", "bus_off", "babble", "foreign_frames", "second_master")
DRIVE_KINDS = ("position_frozen", "current_limit", "cable_slack")
KINDS = tuple(FAULT_KINDS) + tuple(k for k in BUS_KINDS + DRIVE_KINDS if k not in FAULT_KINDS)

__all__ = ["BUS_KINDS", "DRIVE_KINDS", "INJECTORS", "KINDS", "ZERO_TORQUE", "DriveWatch", "FaultInjector", "FaultSpec",
           "Injector", "error_frame", "from_config", "injector", "is_safe", "state_text"]


@dataclass
class FaultSpec:
    kind: str                   # see KINDS
    start: float = 1.0          # simulated time the fault begins [s]
    duration: float = math.inf  # how long it lasts [s]
    joint: int = 0              # which joint's drive (where it applies); its bus for bus faults
    rate: float = 0.0           # probability per frame (random loss, duplicates, jitter)
    cycles: int = 0             # burst length, in control periods
    counts: int = 0             # encoder spike size, in the protocol's position steps
    seed: int = 0
    count: int = 0              # error_frames / foreign_frames: how many (0: for the whole duration)
    interval: float = 0.001     # error_frames / foreign_frames: spacing [s]
    load: float = 1.0           # babble: fraction of the bus's bit rate the babbling node holds
    frame_id: int = 0x001       # babble / foreign_frames: the id it sends
    data: bytes = b""           # babble / foreign_frames: the payload
    queue: float = 0.01         # babble: a frame of ours that would wait longer than this [s] is lost
    delay: float = 0.0005       # second_master: its copy of each of our frames goes out this much later [s]
    limit: float = 0.0          # current_limit: the most torque the drive delivers [N m at the joint]
    factor: float = 0.0         # cable_slack: the cable's stiffness and damping are multiplied by this


def injector(sim, spec: FaultSpec) -> Injector:
    """The strategy of spec.kind, installed on the simulated robot `sim`."""
    if spec.kind not in KINDS:
        raise ValueError(f"unknown fault kind {spec.kind!r}; known: {', '.join(KINDS)}")
    return INJECTORS[spec.kind](sim, spec)


FaultInjector = injector     # the name cdr_rt.faults and launch knew


def from_config(sim, cfg: FaultConfig) -> Injector:
    return injector(sim, FaultSpec(cfg.kind, cfg.start, math.inf if cfg.duration is None else cfg.duration,
                                   cfg.joint, cfg.rate, 0, cfg.counts, cfg.seed))
