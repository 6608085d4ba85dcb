"""Joint zero offsets measured on the robot (`cdr-rt zero`), kept next to the robot file.

A calibration file `<robot>.calibration.yaml` beside the robot file overrides each joint's
`driver.zero_offset` when a run loads; the robot file itself is never edited (it is the robot's
design, the calibration is this robot's measurement, and a reinstalled encoder changes only the
latter). The loader applies it to every run whose robot is a file (`cdr_rt.config.load_run`);
`cdr-rt check` shows it.

What a zero offset means: joint angle = direction * motor / gear_ratio + zero_offset (the
driver's `Units`). The file also keeps how it was measured: `drive` when the drive's own position
was set to 0 at the pose (MIT set-zero, CiA 402 homing on the current position, ODrive
Set_Absolute_Position), which holds only as long as the drive keeps that zero (MIT firmware
writes it to flash; a CiA 402 drive or an ODrive loses it at power-off unless it is stored or the
encoder is absolute), or `offset` when only the offset was computed from the drive's reading.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from cdr_rt.schema import _FAIL, REQUIRED, ConfigError, Ctx, Issue, _hint, build, load_yaml, spec

SUFFIX = ".calibration.yaml"


@dataclass(frozen=True)
class JointCalibration:
    zero_offset: float = spec(REQUIRED, doc="joint angle at motor position 0 [rad]: replaces driver.zero_offset")
    method: Literal["drive", "offset"] = spec(
        "offset", doc="drive: the drive's own position was set to 0 at the pose; offset: computed from its reading")
    pose_deg: float | None = spec(None, doc="the joint angle the robot was held at when it was measured [deg]")
    motor_rad: float | None = spec(None, doc="the drive's motor position read at that pose (after a drive zero) [rad]")
    protocol: str = spec("", doc="the drive's protocol when it was measured (informational)")
    node_id: int | None = spec(None, doc="the drive's node id when it was measured (informational)")

    def check(self, err) -> None:
        if not math.isfinite(self.zero_offset):
            err("zero_offset", f"must be finite, got {self.zero_offset}")


@dataclass(frozen=True)
class Calibration:
    robot: str = spec(REQUIRED, doc="name of the robot it was measured on (the robot file's `name`)")
    joints: dict[str, JointCalibration] = spec(REQUIRED, doc="joint name -> its calibration")
    written: str = spec("", doc="when `cdr-rt zero` wrote it (ISO 8601)")


def calibration_path(robot_file: str | Path) -> Path:
    p = Path(robot_file)
    return p.with_name(p.stem + SUFFIX)


def load_calibration(path: str | Path, robot=None) -> Calibration:
    """Read and validate a calibration file; with `robot`, check it belongs to that robot's joints."""
    data, lines = load_yaml(path)
    ctx = Ctx(str(path), lines)
    cal = build(Calibration, data, ctx)
    ctx.raise_if_any()
    if robot is not None:
        issues: list[Issue] = []
        if cal.robot != robot.name:
            issues.append(Issue(str(path), "robot", lines.get(("robot",)),
                                f"measured on robot {cal.robot!r}, the robot file is {robot.name!r}: "
                                f"run `cdr-rt zero` on this robot or remove the file"))
        names = [j.name for j in robot.joints]
        for name in cal.joints:
            if name not in names:
                issues.append(Issue(str(path), f"joints.{name}", lines.get(("joints", name)),
                                    f"no joint {name!r} in robot {robot.name!r} (joints: {', '.join(names)})"
                                    f"{_hint(name, names)}"))
        if issues:
            raise ConfigError(issues)
    return cal


def apply_calibration(robot, robot_file: str | Path | None):
    """The robot configuration with the calibration file's offsets applied (unchanged if none)."""
    if robot_file is None or robot is _FAIL:
        return robot
    path = calibration_path(robot_file)
    if not path.is_file():
        return robot
    cal = load_calibration(path, robot)
    return calibrated(robot, cal)


def calibrated(robot, cal: Calibration):
    """`robot` with each calibrated joint's driver.zero_offset replaced."""
    joints = tuple(dataclasses.replace(j, driver=dataclasses.replace(j.driver,
                                                                     zero_offset=cal.joints[j.name].zero_offset))
                   if j.name in cal.joints else j for j in robot.joints)
    return dataclasses.replace(robot, joints=joints)


def describe(robot, robot_file: str | Path | None) -> list[str]:
    """Lines for `cdr-rt check`: which calibration applies, and each offset against the file's."""
    if robot_file is None:
        return ["calibration: none (the robot is inline; a calibration needs a robot file)"]
    path = calibration_path(robot_file)
    if not path.is_file():
        return [f"calibration: none ({path} does not exist; `cdr-rt zero` writes it)"]
    cal = load_calibration(path, robot)
    out = [f"calibration: {path} (robot {cal.robot}, written {cal.written or 'unknown'})"]
    for name, jc in cal.joints.items():
        how = {"drive": "drive zeroed", "offset": "offset from the drive's reading"}[jc.method]
        pose = "" if jc.pose_deg is None else f" at pose {jc.pose_deg:g} deg"
        out.append(f"  {name}: zero_offset {jc.zero_offset:.6f} rad ({math.degrees(jc.zero_offset):.4f} deg), "
                   f"{how}{pose}")
    return out


def write_calibration(path: str | Path, cal: Calibration, comment: str = "") -> Path:
    """Write `cal` as YAML (with a header saying what it is), then read it back through the validator."""
    path = Path(path)
    plain: dict[str, Any] = {"robot": cal.robot, "written": cal.written,
                             "joints": {name: {k: v for k, v in dataclasses.asdict(jc).items() if v not in (None, "")}
                                        for name, jc in cal.joints.items()}}
    head = ["# Joint zero offsets measured by `cdr-rt zero`: they override driver.zero_offset of the robot",
            "# file next to this one whenever a run loads it. Delete this file to go back to the robot file's."]
    head += [f"# {line}" for line in comment.splitlines() if line]
    path.write_text("\n".join(head) + "\n" + yaml.safe_dump(plain, sort_keys=False))
    load_calibration(path)
    return path


__all__ = ["Calibration", "JointCalibration", "apply_calibration", "calibrated", "calibration_path", "describe",
           "load_calibration", "write_calibration"]
