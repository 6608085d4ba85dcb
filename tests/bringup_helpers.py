"""Helpers for the bring-up tests: robot files of one's own (own channel, edits), and a simulated
robot built from the *true* robot, registered first so the bring-up tools (built from a robot
file that may be wrong) talk to it (cdr_rt.service.launch.open_buses reuses a registered SimRobot)."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import re
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from cdr_rt.config import load_section
from cdr_rt.protocols import PROTOCOLS
from sim_bus.world import SimRobot

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
_channels = itertools.count()


def robot_file(folder: Path, protocol: str = "cia402", name: str = "robot", edits: tuple = (),
               ideal: bool = False) -> Path:
    """A copy of the shipped robot of that protocol in `folder`, on a channel of its own (a SimRobot a
    test elsewhere left registered cannot answer for it), with text edits (old, new) applied once each.

    The copy keeps the shipped robots' 17-bit joint encoder; `ideal`: the paper's ideal sensor instead."""
    ship = PROTOCOLS[protocol].shipped_robot
    text = PROTOCOLS[protocol].robot_file().read_text()
    if ideal:
        text = re.sub(r"(?m)^    bits: 17 .*\n(?:^ {30}#.*\n)?", "    bits: null\n", text, count=1)
        assert "    bits: null\n" in text, ship
    else:
        assert re.search(r"(?m)^    bits: 17 ", text), ship
    channel = f"bringup-{protocol}-{next(_channels)}"
    text = text.replace(f"channel: {ship.replace('_', '-')}", f"channel: {channel}")
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = folder / f"{name}.yaml"
    path.write_text(text)
    return path


def variant(path: Path, name: str, edits: tuple) -> Path:
    """Another file for the same robot (same channel), with text edits: a wrong robot file."""
    text = path.read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    out = path.with_name(f"{name}.yaml")
    out.write_text(text)
    return out


def run_file(robot: Path, name: str = "run", controller: str = "pid_nftsm_robot", case: str = "case1") -> Path:
    path = robot.with_name(f"{name}.yaml")
    path.write_text(f"robot: {robot.name}\ncontroller: {CONFIGS / 'controllers' / f'{controller}.yaml'}\n"
                    f"case: {CONFIGS / 'cases' / f'{case}.yaml'}\nloop: {{clock: lockstep}}\n")
    return path


@contextmanager
def true_robot(path: Path, pose_deg=(10.0, 20.0), zero_offsets=None, settle: float = 0.3):
    """The simulated robot of robot file `path` (the truth), at rest at `pose_deg` on its brakes, its
    encoders mounted `zero_offsets` [rad] away from the file's zero; registered for the test."""
    logging.getLogger("cdr_rt").setLevel(logging.CRITICAL)
    robot = load_section("robot", path)
    if zero_offsets is not None:
        robot = dataclasses.replace(robot, joints=tuple(
            dataclasses.replace(j, driver=dataclasses.replace(j.driver, zero_offset=z))
            for j, z in zip(robot.joints, zero_offsets, strict=True)))
    case = load_section("case", CONFIGS / "cases" / "case1.yaml", robot.n_joints)
    still = (0.0,) * robot.n_joints
    case = dataclasses.replace(case, disturbance=dataclasses.replace(case.disturbance, amplitude=still),
                               initial=dataclasses.replace(case.initial, q_deg=tuple(pose_deg),
                                                           qd_deg_s=still, motor_deg="equilibrium"))
    sim = SimRobot(robot, case, 0.001).register()
    try:
        sim.step(int(settle / 0.001))          # the cable settles on the brakes
        yield sim
    finally:
        sim.unregister()


def degrees(x) -> np.ndarray:
    return np.degrees(np.asarray(x, dtype=float))
