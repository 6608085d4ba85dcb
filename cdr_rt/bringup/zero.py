"""`cdr-rt zero`: each joint's zero, measured at a pose the user holds, into the calibration file.

The user puts the robot in a known pose (the pose that defines the joint angles, or any pose
whose angles are known: a jig, a mechanical stop) and tells the tool its angles (default 0).
Two ways to get from there to the calibration (cdr_rt.service.calibration):

- `drive`: the drive's own position is set to 0 at the pose (MIT set-zero frame, CiA 402 homing
  mode 6 with method 37/35 "current position", ODrive Set_Absolute_Position 0); the joint's
  zero_offset is then the pose's angle. The drive does the bookkeeping, the position it reports
  is meaningful on its own (its display, its limits), but only as long as it keeps that zero.
- `offset`: the drive is left alone; zero_offset is computed from its reading so that the
  reading maps to the pose: zero_offset = pose - (angle read - zero_offset in use).

After a drive zero the tool reads the drive back (it must read 0 at the pose); it refuses to
write the file if a joint would not read its pose through the new offset. A drive with two
encoders (CiA 402 with a joint encoder 0x60E4:1 besides the motor's 0x6064) is zeroed on the one
the joint's position comes from (`driver.cia402.position_source`); homing zeroes the other at the
same pose too, an offset leaves it alone, and the tool says which (`Driver.encoder_note`).
Joints not zeroed keep their entry in an existing calibration file.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdr_rt.bringup.rig import BringupRefused, Rig
from cdr_rt.service.calibration import (
    Calibration,
    JointCalibration,
    calibration_path,
    load_calibration,
    write_calibration,
)
from drivers.base import BringupError, Units

METHODS = ("drive", "offset")


@dataclass(frozen=True)
class JointZero:
    joint: str
    pose_deg: float
    before_deg: float               # the angle the robot file (and any calibration) gave before
    zero_offset: float              # the new one [rad]
    after_deg: float                # read back through the new zero_offset
    method: str
    how: str                        # what was done on the drive

    def text(self) -> str:
        return (f"{self.joint}: read {self.before_deg:.4f} deg, pose {self.pose_deg:.4f} deg -> zero_offset "
                f"{self.zero_offset:.6f} rad ({math.degrees(self.zero_offset):.4f} deg); reads {self.after_deg:.4f} "
                f"deg now; {self.how}")


@dataclass(frozen=True)
class ZeroResult:
    path: Path
    joints: list[JointZero]

    def text(self) -> str:
        return "\n".join([f"calibration written: {self.path}"] + [f"  {j.text()}" for j in self.joints])


def zero(rig: Rig, pose_deg: Sequence[float] | None = None, method: str = "drive",
         joints: Sequence[str] | None = None, tolerance_deg: float | None = None) -> ZeroResult:
    """Zero the joints (all, or those named) at the pose the robot is held at; write the calibration."""
    if method not in METHODS:
        raise BringupRefused(f"method {method!r}: use one of {', '.join(METHODS)}")
    if rig.robot_file is None:
        raise BringupRefused("the robot is inline in the run file: a calibration needs a robot file beside it")
    n = rig.run.n_joints
    pose = np.zeros(n) if pose_deg is None else np.asarray(pose_deg, dtype=float)
    if pose.shape != (n,):
        raise BringupRefused(f"pose: give one angle per joint ({n}: {', '.join(rig.names)}), got {len(pose)}")
    chosen = [rig.index(j) for j in joints] if joints else list(range(n))
    rig.require()
    path = calibration_path(rig.robot_file)
    keep = dict(load_calibration(path, rig.run.robot).joints) if path.is_file() else {}
    out = []
    for i in chosen:
        d = rig.drivers[i]
        link = rig.session.link(d)
        before = d.read_position(link)                 # type: ignore[attr-defined]
        target = math.radians(pose[i])
        if method == "drive":
            try:
                how = d.set_zero(link)                                    # type: ignore[attr-defined]
            except BringupError as exc:
                raise BringupRefused(f"{d.joint}: zeroing on the drive failed: {exc}") from None
            motor = d.units.motor_angle(d.read_position(link))       # type: ignore[attr-defined]
        else:
            how = "offset from the drive's reading (drive left alone)"
            motor = d.units.motor_angle(before)
        # joint = direction * motor / gear + zero_offset: the offset that maps this reading to the pose
        offset = target - d.units.sign * motor / d.units.gear
        after = Units(dataclasses.replace(d.cfg, zero_offset=offset)).joint_angle(motor)
        tol = tolerance_deg if tolerance_deg is not None else max(1e-3, 4 * math.degrees(d.position_resolution()))
        if abs(math.degrees(after - target)) > tol:
            raise BringupRefused(f"{d.joint}: reads {math.degrees(after):.4f} deg after zeroing, pose "
                                 f"{pose[i]:.4f} deg: not written")
        note = d.encoder_note(link, zeroed=method == "drive")       # a drive's other encoder, if any
        how = f"{how}; {note}" if note else how
        out.append(JointZero(d.joint, float(pose[i]), math.degrees(before), offset, math.degrees(after), method, how))
        keep[d.joint] = JointCalibration(offset, "drive" if method == "drive" else "offset", float(pose[i]),
                                         float(motor), d.protocol, d.node_id)
    cal = Calibration(rig.run.robot.name, keep, datetime.datetime.now().astimezone().isoformat(timespec="seconds"))
    write_calibration(path, cal, comment=f"robot file: {rig.robot_file.name}")
    return ZeroResult(path, out)


__all__ = ["JointZero", "METHODS", "ZeroResult", "zero"]
