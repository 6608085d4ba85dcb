"""Configuration: shipped configs load; bad ones give errors naming file, key and line."""

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import yaml

from cdr_rt.cli import main
from cdr_rt.config import DriverConfig, load_run, load_section
from cdr_rt.protocols import PROTOCOLS
from cdr_rt.schema import ConfigError
from cdr_rt.service.launch import StartupError, launch
from cdr_rt.study.runner import simulate

from helpers import CONFIGS

GOOD_CTRL = (CONFIGS / "controllers" / "pid_nftsm.yaml").read_text()


def all_config_files():
    return sorted(p for p in CONFIGS.rglob("*.yaml"))


@pytest.mark.parametrize("path", all_config_files(), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_shipped_configs_are_valid(path, capsys):
    assert main(["check", str(path)]) == 0
    assert "valid" in capsys.readouterr().out


def test_paper_values_loaded(run_cfg):
    g = run_cfg.controller.gains
    assert g.rho1 == (0.9, 0.9) and g.eps == (0.5, 0.3)
    assert g.mbar == (0.15, 0.09)          # the robot file's Mbar keeps a TDE margin per joint (cdr-rt margin)
    paper = load_section("controller", CONFIGS / "controllers" / "pid_nftsm.yaml", 2)
    assert paper.gains.mbar == (0.15, 0.15)    # the paper's gains stay exactly the paper's
    assert run_cfg.robot.plant.cable.stiffness == (2e4, 1e4)
    assert run_cfg.case.initial.q_deg == (-0.5, -0.5)


def _ctrl_error(tmp_path, text, n=2):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_section("controller", p, n)
    return exc.value, p


BAD_CONTROLLERS = [
    # (replacement in the good file, key named, phrase in message)
    (("rho1: 0.9", "rho1: 1.2"), "gains.rho1", "(0.5, 1)"),
    (("rho2: 1.05", "rho2: 2.5"), "gains.rho2", "(1, 2)"),
    (("beta: 0.6", "beta: 1.0"), "gains.beta", "(0, 1)"),
    (("k3min: 1.0", "k3min: 30.0"), "gains.k3min", "k3max"),
    (("mbar: [0.15, 0.15]", "mbar: [0.15, -0.1]"), "gains.mbar[1]", "> 0"),
    (("mbar: [0.15, 0.15]", "mbar: [0.15, 0.15, 0.15]"), "gains.mbar", "one value per joint (2)"),
    (("kp: 80.0", "kp: fast"), "gains.kp", "expected a number"),
    (("kp: 80.0", "kpp: 80.0"), "gains.kpp", "did you mean 'kp'"),
    (("type: pid_nftsm", "type: pid_nftms"), "type", "did you mean 'pid_nftsm'"),
    (("tde_delay: 1", "tde_delay: 0"), "estimation.tde_delay", ">= 1 period"),
    (("delta: 0.01", "delta: 0"), "gains.delta", "> 0"),
    (("eps: [0.5, 0.3]", "eps: .nan"), "gains.eps", "finite"),
]


@pytest.mark.parametrize("edit,key,phrase", BAD_CONTROLLERS, ids=[b[1] for b in BAD_CONTROLLERS])
def test_bad_controller_names_key_and_line(tmp_path, edit, key, phrase):
    text = GOOD_CTRL.replace(*edit)
    assert text != GOOD_CTRL
    err, p = _ctrl_error(tmp_path, text)
    issue = next(i for i in err.issues if i.path == key)
    assert phrase in issue.message
    line_no = next(n for n, l in enumerate(text.splitlines(), 1) if edit[1].split(":")[0].strip() in l)
    assert issue.line == line_no
    assert issue.file == str(p)


def test_all_errors_reported_at_once(tmp_path):
    text = GOOD_CTRL.replace("rho1: 0.9", "rho1: 1.2").replace("beta: 0.6", "beta: 2")
    err, _ = _ctrl_error(tmp_path, text)
    assert {"gains.rho1", "gains.beta"} <= {i.path for i in err.issues}


def test_broken_yaml_names_line(tmp_path):
    err, _ = _ctrl_error(tmp_path, "type: pid_nftsm\ngains: {kp: [1, 2\n")
    assert "invalid YAML" in err.issues[0].message and err.issues[0].line is not None


def test_duplicate_key(tmp_path):
    err, _ = _ctrl_error(tmp_path, "type: pid_nftsm\ngains:\n  kp: 1\n  kp: 2\n")
    assert err.issues[0].path == "gains.kp" and "duplicate" in err.issues[0].message and err.issues[0].line == 4


def _robot_text():
    return (CONFIGS / "robots" / "paper_2dof.yaml").read_text()


@pytest.mark.parametrize("edit,key,phrase", [
    (("bus: sim0\n    driver:\n      protocol: cia402\n      node_id: 2",
      "bus: sim0\n    driver:\n      protocol: cia402\n      node_id: 1"),
     "joints[1].driver.node_id", "already used"),
    (("stiffness: [2.0e4, 1.0e4]", "stiffness: [2.0e4]"), "plant.cable.stiffness", "one value per joint"),
    (("protocol: cia402\n      node_id: 1", "protocol: canopen\n      node_id: 1"), "joints[0].driver.protocol",
     "one of"),
    (("limits: {torque: 200.0, position_min", "limits: {position_min"), "joints[0].limits.torque", "missing required"),
    (("- name: shoulder\n    bus: sim0", "- name: shoulder\n    bus: can9"), "joints[0].bus", "no bus 'can9'"),
    (("bits: 17", "bits: 40"), "plant.sensor.bits", "[1, 32]"),
], ids=["dup-node", "vec-len", "protocol", "missing-torque", "bus", "bits"])
def test_bad_robot(tmp_path, edit, key, phrase):
    text = _robot_text()
    assert edit[0] in text
    p = tmp_path / "r.yaml"
    p.write_text(text.replace(*edit))
    with pytest.raises(ConfigError) as exc:
        load_section("robot", p)
    assert any(i.path == key and phrase in i.message for i in exc.value.issues), exc.value


def test_run_file_errors_name_the_included_file(tmp_path):
    bad = tmp_path / "ctrl.yaml"
    bad.write_text(GOOD_CTRL.replace("rho1: 0.9", "rho1: 0.2"))
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\ncontroller: ctrl.yaml\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nloops: {{}}\n")
    with pytest.raises(ConfigError) as exc:
        load_run(run)
    paths = {(Path(i.file).name, i.path) for i in exc.value.issues}
    assert ("ctrl.yaml", "gains.rho1") in paths
    assert ("run.yaml", "loops") in paths


def test_inline_sections_and_nyquist(tmp_path):
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                   "controller:\n  type: tde_pd\n  estimation:\n    velocity_filter: {order: 1, cutoff_hz: 800}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nloop: {{period: 0.001}}\n")
    with pytest.raises(ConfigError) as exc:
        load_run(run)
    assert any("Nyquist" in i.message and i.path == "estimation.velocity_filter.cutoff_hz" for i in exc.value.issues)


def test_scalar_broadcasts_to_joints(run_cfg):
    assert run_cfg.case.reference.amplitude_deg == (20.0, 20.0)
    assert run_cfg.controller.gains.kp == (80.0, 80.0)


def test_check_cli_exit_code_2_with_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(GOOD_CTRL.replace("beta: 0.6", "beta: -1"))
    out = subprocess.run([sys.executable, "-m", "cdr_rt.cli", "check", str(p)], capture_output=True, text=True)
    assert out.returncode == 2
    assert f"{p}:" in out.stderr and "gains.beta" in out.stderr
    assert "Traceback" not in out.stderr


def test_check_cli_unknown_kind(tmp_path, capsys):
    p = tmp_path / "x.yaml"
    p.write_text("hello: 1\n")
    assert main(["check", str(p)]) == 2
    assert "cannot tell" in capsys.readouterr().err


def test_check_missing_file(capsys):
    assert main(["check", "/nonexistent.yaml"]) == 2
    assert "file not found" in capsys.readouterr().err


def test_overrides_are_validated():
    with pytest.raises(ConfigError) as exc:
        load_run(CONFIGS / "runs" / "default.yaml", {"controller.gains.rho1": 3.0})
    assert any(i.path == "gains.rho1" for i in exc.value.issues)
    r = load_run(CONFIGS / "runs" / "default.yaml", {"controller.gains.kp": 50.0})
    assert r.controller.gains.kp == (50.0, 50.0)


def test_a_whole_section_override_replaces_the_section_and_dotted_ones_apply_on_top():
    """robot: OTHER.yaml (relative to the run file, as in it) replaces the section; it used to be
    ignored without a word, so a test that swapped the controller this way ran the default one."""
    r = load_run(CONFIGS / "runs" / "study_case1.yaml", {"controller": "../controllers/wang_nftsm.yaml"})
    assert r.controller.type == "wang_nftsm"
    r = load_run(CONFIGS / "runs" / "default.yaml", {"robot": "../robots/paper_2dof_proc.yaml",
                                                     "robot.buses.sim0.bitrate": 500000})
    assert r.robot.buses["sim0"].options == {"process": True} and r.robot.buses["sim0"].bitrate == 500000
    with pytest.raises(ConfigError, match="file not found"):
        load_run(CONFIGS / "runs" / "default.yaml", {"case": "../cases/no_such_case.yaml"})


def test_robot_scalar_override_broadcasts():
    r = load_run(CONFIGS / "runs" / "default.yaml", {"robot.plant.cable.stiffness": 3e4})
    assert r.robot.plant.cable.stiffness == (3e4, 3e4)


@pytest.mark.parametrize("value", ["[1, 2, 3]", "{a: 1}", "7", "true", "null"])
def test_a_controller_type_that_is_not_a_name_is_a_clear_error(tmp_path, value):
    """A value used to look up a registry must be checked first: [1, 2, 3] is unhashable."""
    err, p = _ctrl_error(tmp_path, f"type: {value}\ngains: {{kp: 80.0}}\n")
    msg = str(err)
    assert f"{p}:1: type:" in msg
    assert ("expected the name of a controller type" in msg) or ("missing required key" in msg), msg


def test_registry_lookups_of_user_values_are_checked(tmp_path):
    """Every name a file uses to pick something (fallback controller, fault kind) gets the same care."""
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                   f"controller: {CONFIGS / 'controllers' / 'pid.yaml'}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nsafety: {{fallback: tde_pdd}}\n"
                   "faults:\n  - {kind: [1, 2]}\n  - {kind: drive_falt}\n")
    with pytest.raises(ConfigError) as exc:
        load_run(run)
    msg = str(exc.value)
    assert "safety.fallback: unknown controller type 'tde_pdd'" in msg and "did you mean 'tde_pd'" in msg
    assert "faults[0].kind: expected a string" in msg
    assert "faults[1].kind: unknown fault kind 'drive_falt'" in msg and "did you mean 'drive_fault'" in msg


def test_a_literal_choice_is_not_matched_by_a_bool(tmp_path):
    """YAML `true` == 1 in Python: a filter order of `true` must be refused, not read as 1."""
    err, _ = _ctrl_error(tmp_path, "type: pid_nftsm\nestimation: {velocity_filter: {order: true, cutoff_hz: 50}}\n")
    assert "estimation.velocity_filter.order: must be one of 0, 1, 2, got True" in str(err)


@pytest.mark.parametrize("key,phrase", [
    ("controller.gains.kp.x", "controller.gains.kp is a value (80.0), it has no key 'x'"),
    ("robot.joints.5.name", "robot.joints is a list of 2; 5 is not an index in it"),
])
def test_overrides_that_lead_nowhere_are_clear_errors(key, phrase):
    with pytest.raises(ConfigError) as exc:
        load_run(CONFIGS / "runs" / "default.yaml", {key: 1})
    assert phrase in str(exc.value)


def test_a_hardware_robot_with_any_number_of_joints_needs_no_plant(tmp_path):
    """The control laws are per joint: a SocketCAN robot file with 4 joints on 2 buses validates
    without a simulation `plant`; only simulating it asks for one, and says so."""

    robot = load_section("robot", CONFIGS / "robots" / "template_socketcan.yaml")
    assert robot.n_joints == 4 and robot.plant is None and len(robot.buses) == 2
    sim = tmp_path / "robot.yaml"
    sim.write_text((CONFIGS / "robots" / "template_socketcan.yaml").read_text()
                   .replace("interface: socketcan", "interface: cdr_sim"))
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {sim}\ncontroller: {{type: tde_pd, gains: {{kp: 400.0, kd: 40.0, mbar: 0.1}}}}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nloop: {{clock: lockstep}}\n")
    cfg = load_run(run)
    with pytest.raises(StartupError, match="needs the robot's plant section"):
        launch(cfg)
    with pytest.raises(ValueError, match="has no plant section"):
        simulate(cfg)


# each protocol's own rules, asked of its driver class (drivers/), keep their keys and words
DRIVER_RULES = [
    ("odrive", {0: {"node_id": 64}}, "joints[0].driver.node_id", "ODrive node ids are 0..63, got 64"),
    ("cia402", {0: {"node_id": 0}}, "joints[0].driver.node_id", "CANopen node ids are 1..127, got 0"),
    ("cia402", {0: {"cia402": {"heartbeat_consumer_ms": 300, "master_node_id": 1}}},
     "joints[0].driver.cia402.master_node_id", "the master's heartbeat id would be the drive's own (1)"),
    ("odrive", {0: {"odrive": {"watchdog_timeout_endpoint": 0x1A1, "firmware_version": "0.6.10"}}},
     "joints[0].driver.odrive",
     "give both watchdog_timeout_endpoint and enable_watchdog_endpoint, or neither"),
    ("odrive", {0: {"odrive": {"watchdog_timeout_endpoint": 0x1A1, "enable_watchdog_endpoint": 0x1A2}}},
     "joints[0].driver.odrive.firmware_version", "the endpoint ids belong to one firmware version: give it as "
                                                 "major.minor.revision (e.g. 0.6.10), got ''"),
    ("cia402", {1: {"cia402": {"sync_counter": 5}}}, "joints[1].driver.cia402.sync_counter",
     "the CiA 402 drives on bus 'sim0' must agree: joints[0] has 0, this one 5"),
]


@pytest.mark.parametrize("protocol,edits,key,message", DRIVER_RULES,
                         ids=["odrive-node", "cia402-node", "cia402-master-id", "odrive-endpoints",
                              "odrive-firmware", "cia402-bus-agree"])
def test_a_protocols_rules_name_key_and_say_why(tmp_path, protocol, edits, key, message):
    robot = yaml.safe_load(PROTOCOLS[protocol].robot_file().read_text())
    for i, changes in edits.items():
        drv = robot["joints"][i]["driver"]
        for k, v in changes.items():
            drv[k] = {**drv.get(k, {}), **v} if isinstance(v, dict) else v
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump(robot, sort_keys=False))
    with pytest.raises(ConfigError) as exc:
        load_section("robot", p)
    assert [(i.path, i.message) for i in exc.value.issues] == [(key, message)]
    assert exc.value.issues[0].file == str(p) and exc.value.issues[0].line is not None


def test_the_registry_and_the_config_name_the_same_protocols():
    names = set(typing.get_args(typing.get_type_hints(DriverConfig)["protocol"]))
    assert names == set(PROTOCOLS)
    for name, p in PROTOCOLS.items():
        assert p.driver.protocol == name and p.run_file().exists() and p.robot_file().exists()
        assert name in {f.name for f in dataclasses.fields(DriverConfig)}   # its options block is named after it
