"""The calibration file next to a robot file: loaded by every run, shown by `cdr-rt check`, errors name
file:line:key."""

from __future__ import annotations

import math

import pytest
import yaml

from cdr_rt.cli import main
from cdr_rt.config import load_run
from cdr_rt.schema import ConfigError
from cdr_rt.service.calibration import (
    Calibration,
    JointCalibration,
    apply_calibration,
    calibration_path,
    describe,
    load_calibration,
    write_calibration,
)

from bringup_helpers import robot_file, run_file


def _write(robot, **joints):
    cal = Calibration("paper-2dof", {k: JointCalibration(v, "offset", 1.0, 0.5) for k, v in joints.items()}, "now")
    return write_calibration(calibration_path(robot), cal)


def test_a_run_loads_the_calibration_beside_its_robot_file_and_the_file_stays_as_it_was(tmp_path):
    robot = robot_file(tmp_path)
    text = robot.read_text()
    run = run_file(robot)
    assert [j.driver.zero_offset for j in load_run(run).robot.joints] == [0.0, 0.0]
    path = _write(robot, shoulder=0.25)
    assert path == tmp_path / "robot.calibration.yaml"
    cal = load_run(run).robot
    assert [j.driver.zero_offset for j in cal.joints] == [0.25, 0.0]        # only the calibrated joint
    assert robot.read_text() == text
    assert load_calibration(path).joints["shoulder"].pose_deg == 1.0


def test_an_inline_robot_has_no_calibration(tmp_path):
    """A calibration belongs to a robot file: an inline robot has none, whatever lies beside the run file."""
    robot = robot_file(tmp_path)
    tree = yaml.safe_load(run_file(robot).read_text())
    tree["robot"] = yaml.safe_load(robot.read_text())
    inline = tmp_path / "inline.yaml"
    inline.write_text(yaml.safe_dump(tree))
    _write(inline, shoulder=0.25)                   # inline.calibration.yaml
    _write(robot, shoulder=0.25)
    run = load_run(inline)
    assert [j.driver.zero_offset for j in run.robot.joints] == [0.0, 0.0]
    assert apply_calibration(run.robot, None) is run.robot
    assert "inline" in describe(run.robot, None)[0]


@pytest.mark.parametrize("body,key,line,says", [
    ("robot: paper-2dof\njoints:\n  wrist: {zero_offset: 0.1}\n", "joints.wrist", 3, "no joint 'wrist'"),
    ("robot: other-robot\njoints:\n  shoulder: {zero_offset: 0.1}\n", "robot", 1, "measured on robot 'other-robot'"),
    ("robot: paper-2dof\njoints:\n  shoulder: {zero_offset: 0.1, method: guess}\n", "joints.shoulder.method", 3,
     "must be one of"),
    ("robot: paper-2dof\njoints:\n  shoulder:\n    zero_offset: lots\n", "joints.shoulder.zero_offset", 4,
     "expected a number"),
    ("robot: paper-2dof\n", "joints", None, "missing required key"),
])
def test_a_bad_calibration_names_its_file_line_and_key(tmp_path, body, key, line, says):
    robot = robot_file(tmp_path)
    calibration_path(robot).write_text(body)
    with pytest.raises(ConfigError) as exc:
        load_run(run_file(robot))
    issue = exc.value.issues[0]
    assert issue.file == str(calibration_path(robot)) and issue.path == key and says in issue.message
    if line is not None:
        assert issue.line == line


def test_check_shows_the_calibration_and_the_offsets_it_applies(tmp_path, capsys):
    robot = robot_file(tmp_path)
    assert main(["check", str(robot)]) == 0
    out = capsys.readouterr().out
    assert f"# calibration: none ({calibration_path(robot)} does not exist" in out
    _write(robot, shoulder=-0.125, elbow=math.radians(30))
    assert main(["check", str(robot)]) == 0
    out = capsys.readouterr().out
    assert f"# calibration: {calibration_path(robot)} (robot paper-2dof, written now)" in out
    assert "shoulder: zero_offset -0.125000 rad (-7.1620 deg), offset from the drive's reading at pose 1 deg" in out
    resolved = yaml.safe_load(out)                          # the resolved robot carries the calibrated offsets
    assert [j["driver"]["zero_offset"] for j in resolved["joints"]] == [-0.125, pytest.approx(math.radians(30))]
    assert main(["check", str(run_file(robot))]) == 0
    assert f"# calibration: {calibration_path(robot)}" in capsys.readouterr().out
    calibration_path(robot).write_text("robot: paper-2dof\njoints: {wrist: {zero_offset: 1}}\n")
    assert main(["check", str(robot)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {calibration_path(robot)}:2: joints.wrist: no joint 'wrist'")
