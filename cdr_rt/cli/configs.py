"""`cdr-rt check`: validate configuration files and print them resolved."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from cdr_rt.cli.common import add_command
from cdr_rt.config import detect_kind, load_run, load_section, run_to_plain, to_plain
from cdr_rt.protocols import PROTOCOLS
from cdr_rt.schema import ConfigError, Issue, load_yaml
from cdr_rt.service.calibration import apply_calibration, describe
from drivers import drive_timeouts

PROTOCOL_BLOCKS = tuple(PROTOCOLS)       # each protocol's options block under `driver` is named after it


def own_protocol_only(robot: dict) -> dict:
    """A resolved robot shows each joint's own protocol's options, not the other protocols' defaults."""
    for j in robot.get("joints") or []:
        drv = j.get("driver") if isinstance(j, dict) else None
        if isinstance(drv, dict):
            for block in PROTOCOL_BLOCKS:
                if block != drv.get("protocol"):
                    drv.pop(block, None)
    return robot


def check(args: argparse.Namespace) -> int:
    status = 0
    for f in args.files:
        try:
            data, lines = load_yaml(f)
            kind = detect_kind(data)
            if kind is None:
                raise ConfigError([Issue(f, "", 1, "cannot tell what this file is: a run file has robot/controller/"
                                                   "case, a robot file has joints, a controller file has type, a "
                                                   "case file has reference")])
            warnings: list[str] = []
            notes: list[str] = []
            if kind == "run":
                run = load_run(f)              # applies the robot's calibration file, if any
                plain = run_to_plain(run)
                own_protocol_only(plain["robot"])
                warnings = [t.warning for t in drive_timeouts(run.robot, run.loop.period) if t.warning]
                robot_file = run.sources.get("robot")
                notes = describe(run.robot, None if robot_file == str(Path(f)) else robot_file)
            else:
                cfg = load_section(kind, f, data=data, lines=lines)
                if kind == "robot":
                    cfg = apply_calibration(cfg, f)
                    notes = describe(cfg, f)
                    warnings = [t.warning for t in drive_timeouts(cfg, 0.001) if t.warning]
                plain = to_plain(cfg)
                if kind == "robot":
                    own_protocol_only(plain)
            print(f"# {f}: valid {kind} configuration (resolved)")
            for line in notes:          # where the joints' zero offsets come from
                print(f"# {line}")
            print(yaml.safe_dump(plain, sort_keys=False, default_flow_style=None).rstrip())
            for w in warnings:          # valid, but a joint no drive-side timeout protects
                print(f"warning: {f}: {w}", file=sys.stderr)
        except ConfigError as exc:
            for issue in exc.issues:
                print(f"error: {issue}", file=sys.stderr)
            status = 2
    return status


def register(sub) -> None:
    p = add_command(sub, "check", check, "validate configuration files and print them resolved",
                    "Validate run, robot, controller and case files; print each resolved (exit 0), or every "
                    "error with its file:line:key (exit 2).")
    p.add_argument("files", nargs="+", metavar="FILE.yaml", help="configuration files (any kind, detected)")
