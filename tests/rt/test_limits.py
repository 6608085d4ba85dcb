"""Limits are stated or refused: position limits every joint must state, and limits the joint's protocol
cannot encode or its drive cannot give refused by `cdr-rt check` and at start-up (exit 2, file:line:key)."""

from __future__ import annotations

import pytest

from cdr_rt.cli import main
from cdr_rt.config import load_section
from cdr_rt.rt.safety import Safety
from cdr_rt.schema import ConfigError

from helpers import CONFIGS

TEMPLATE = CONFIGS / "robots" / "template_socketcan.yaml"
# the template's joints: base (CiA 402, 0.5 N m x 50), elbow (MIT AK80-9, T_MAX 18 N m, gear 1), wrist (ODrive, 9:1)
BASE = "    limits: {torque: 20.0, position_min_deg: -170, position_max_deg: 170, velocity_deg_s: 180,\n"
ELBOW = ("    limits: {torque: 15.0, position_min_deg: -120, position_max_deg: 120, velocity_deg_s: 360, "
         "tracking_error_deg: 10}")
WRIST = ("    limits: {torque: 5.0, position_min_deg: -180, position_max_deg: 180, velocity_deg_s: 360, "
         "tracking_error_deg: 10}")


def _edited(tmp_path, old: str, new: str):
    text = TEMPLATE.read_text()
    assert old in text
    p = tmp_path / "robot.yaml"
    p.write_text(text.replace(old, new))
    return p, text.replace(old, new).splitlines()


def _check(capsys, path) -> tuple[int, list[str]]:
    code = main(["check", str(path)])
    return code, [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]


def _line_of(lines: list[str], needle: str) -> int:
    return next(i for i, line in enumerate(lines, start=1) if needle in line)


def test_the_template_is_valid(capsys):
    assert main(["check", str(TEMPLATE)]) == 0


@pytest.mark.parametrize("key", ["position_min_deg", "position_max_deg"])
def test_a_joint_without_position_limits_is_refused(tmp_path, capsys, key):
    old = ", position_min_deg: -120" if key == "position_min_deg" else ", position_max_deg: 120"
    p, lines = _edited(tmp_path, ELBOW, ELBOW.replace(old, ""))
    code, errs = _check(capsys, p)
    assert code == 2 and len(errs) == 1, errs
    assert f"{p}:{_line_of(lines, 'torque: 15.0')}: joints[2].limits.{key}: missing" in errs[0], errs
    assert "continuous: true" in errs[0]


def test_a_continuous_joint_says_so(tmp_path, capsys):
    p, _ = _edited(tmp_path, WRIST, WRIST.replace("position_min_deg: -180, position_max_deg: 180",
                                                  "continuous: true"))
    assert main(["check", str(p)]) == 0
    robot = load_section("robot", p)
    safety = Safety(robot.joints, type("Cfg", (), {"torque_fault_ratio": 3.0})(), 0.001)
    assert safety.q_min[3] == -float("inf") and safety.q_max[3] == float("inf")
    p, lines = _edited(tmp_path, WRIST, WRIST.replace("position_min_deg: -180", "continuous: true"))
    code, errs = _check(capsys, p)
    assert code == 2 and "joints[3].limits.position_max_deg: a continuous joint has no position limits" in errs[0]


@pytest.mark.parametrize("old,new,key,phrase", [
    (ELBOW, ELBOW.replace("torque: 15.0", "torque: 40.0"), "joints[2].limits.torque",
     "T_MAX 18 N m x gear 1 = 18 N m at the joint"),
    (BASE, BASE.replace("torque: 20.0", "torque: 900.0"), "joints[0].limits.torque",
     "0x6071 (INTEGER16 per mille of the rated torque 0.5 N m) x gear 50 = 819.175 N m"),
    (WRIST, WRIST.replace("torque: 5.0", "torque: 9.0"), "joints[3].limits.torque",
     "current_limit 10 A x torque_constant 0.0827 N m/A x gear 9 = 7.443 N m"),
], ids=["mit", "cia402", "odrive"])
def test_torque_above_the_drives_range_is_refused(tmp_path, capsys, old, new, key, phrase):
    p, lines = _edited(tmp_path, old, new)
    code, errs = _check(capsys, p)
    assert code == 2 and len(errs) == 1 and f": {key}: " in errs[0] and phrase in errs[0], errs
    assert f"{p}:{_line_of(lines, new.splitlines()[0].strip())}:" in errs[0]          # at the line of the field


def test_positions_past_the_protocols_range_are_refused(tmp_path, capsys):
    p, lines = _edited(tmp_path, ELBOW, ELBOW.replace("position_min_deg: -120, position_max_deg: 120",
                                                      "position_min_deg: -900, position_max_deg: 900"))
    code, errs = _check(capsys, p)
    assert code == 2 and len(errs) == 2, errs
    assert "joints[2].limits.position_min_deg: -900 deg is past what the mit position can encode" in errs[0]
    assert "+-P_MAX 12.5 rad / gear 1 about zero_offset is [-716.197, 716.197] deg" in errs[1]
    p, _ = _edited(tmp_path, BASE, BASE.replace("position_max_deg: 170", "position_max_deg: 4.0e6"))
    code, errs = _check(capsys, p)
    assert code == 2 and "joints[0].limits.position_max_deg: 4e+06 deg is past what the cia402 position" in errs[0]


def test_a_continuous_mit_joint_is_refused(tmp_path, capsys):
    p, _ = _edited(tmp_path, ELBOW, ELBOW.replace("position_min_deg: -120, position_max_deg: 120",
                                                  "continuous: true"))
    code, errs = _check(capsys, p)
    assert code == 2 and "joints[2].limits.continuous: the mit position cannot encode a continuous joint" in errs[0]


def test_a_velocity_limit_past_mits_range_must_be_stated_below_it(tmp_path, capsys):
    p, _ = _edited(tmp_path, ELBOW, ELBOW.replace("velocity_deg_s: 360, ", ""))
    assert main(["check", str(p)]) == 0             # the default 720 deg/s is inside V_MAX 50 rad/s at gear 1
    p, _ = _edited(tmp_path, "gear_ratio: 1.0", "gear_ratio: 4.0")
    text = p.read_text().replace("velocity_deg_s: 360, tracking_error_deg: 10}\n  - name: wrist",
                                 "tracking_error_deg: 10}\n  - name: wrist")
    p.write_text(text)
    code, errs = _check(capsys, p)
    assert code == 2 and any("joints[2].limits.velocity_deg_s: 720 deg/s is past" in e and "state one" in e
                             for e in errs), errs


def test_a_cross_field_error_points_at_the_field(tmp_path):
    """A duplicate node id is reported at the node_id line of the second joint, not the file's top."""
    text = (CONFIGS / "robots" / "paper_2dof.yaml").read_text()
    old = "bus: sim0\n    driver:\n      protocol: cia402\n      node_id: 2"
    assert old in text
    p = tmp_path / "r.yaml"
    p.write_text(text.replace(old, old[:-1] + "1"))
    with pytest.raises(ConfigError) as exc:
        load_section("robot", p)
    issue = next(i for i in exc.value.issues if i.path == "joints[1].driver.node_id")
    lines = p.read_text().splitlines()
    second = [i for i, line in enumerate(lines, start=1) if line.strip() == "node_id: 1"][1]
    assert issue.line == second, (issue, second)


def test_shipped_robots_state_every_limit():
    for f in sorted((CONFIGS / "robots").glob("*.yaml")):
        robot = load_section("robot", f)
        for j in robot.joints:
            assert j.limits.continuous or (j.limits.position_min_deg is not None
                                           and j.limits.position_max_deg is not None), (f, j.name)
