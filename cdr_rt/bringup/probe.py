"""`cdr-rt inspect` and `cdr-rt clear-errors`: the probe, deeper, for a robot file's joints.

First what answers on each bus at all (drivers.probe.probe: heartbeats, CANopen identities, the
MIT ids the robot file names), so a drive on the wrong node id shows up as a stranger; then one
page per configured joint (drivers.probe.probe_joint): identity, firmware, state, errors, encoder
resolution and rated torque as read back against the robot file, and the joint's angle as the
robot file (and its calibration) maps it. Nothing is enabled. The same report is the gate every
moving tool passes first (`Rig.require`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from cdr_rt.bringup.rig import BringupRefused, Rig
from drivers.base import BringupError
from drivers.probe import Found, JointReport, asked_ids, probe


@dataclass
class Inspection:
    robot: str
    joints: list[JointReport]
    buses: dict[str, list[Found]] = field(default_factory=dict)     # what answered on each bus
    strangers: list[str] = field(default_factory=list)              # answered, but no joint of the robot file

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.joints)

    def text(self) -> str:
        lines = [f"robot {self.robot}: {'every drive answers and agrees with the robot file' if self.ok else 'NOT OK'}"]
        for name, found in self.buses.items():
            lines.append(f"bus {name}: {len(found)} drive(s) answered")
            lines += [f"  {f}" for f in found]
        lines += [f"  not in the robot file: {s}" for s in self.strangers]
        for r in self.joints:
            lines += ["", r.text()]
        problems = [p for r in self.joints for p in r.problems()]
        if problems:
            lines += [""] + [f"problem: {p}" for p in problems]
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {"robot": self.robot, "ok": self.ok, "joints": [r.as_dict() for r in self.joints],
                "buses": {k: [f.as_dict() for f in v] for k, v in self.buses.items()}, "strangers": self.strangers}


def inspect(rig: Rig, listen: float = 0.3, scan: bool = True) -> Inspection:
    """Who answers on each bus (`scan`, listening `listen` s), then every joint's report."""
    buses: dict[str, list[Found]] = {}
    strangers: list[str] = []
    if scan:
        for name, io in rig.buses.items():
            mine = {(d.protocol, d.node_id) for d in io.drivers}
            found = probe(io.bus, listen, asked_ids(io.drivers))
            buses[name] = found
            strangers += [f"bus {name}: {f.protocol} node {f.node_id}" for f in found
                          if (f.protocol, f.node_id) not in mine]
    return Inspection(rig.run.robot.name, rig.probe(), buses, strangers)


@dataclass(frozen=True)
class Cleared:
    joint: str
    before: str
    after: str

    def text(self) -> str:
        return f"{self.joint}: errors before: {self.before}; after: {self.after}"


def clear_errors(rig: Rig, joints: Sequence[str] | None = None) -> list[Cleared]:
    """Each drive's own error reset (CiA 402 fault reset, MIT exit motor mode, ODrive Clear_Errors)."""
    chosen = [rig.index(j) for j in joints] if joints else list(range(rig.run.n_joints))
    before = rig.probe()
    out = []
    for i in chosen:
        d = rig.drivers[i]
        try:
            after = d.reset_errors(rig.session.link(d))          # type: ignore[attr-defined]
        except BringupError as exc:
            raise BringupRefused(f"{d.joint}: {exc}") from None
        out.append(Cleared(d.joint, before[i].errors, after))
    return out


__all__ = ["Cleared", "Inspection", "clear_errors", "inspect"]
