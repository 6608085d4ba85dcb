"""The fault scenarios of `cdr-rt faults`, as tests (lockstep, every protocol)."""

import dataclasses
import json
import subprocess
import sys

import pytest

from cdr_rt import faults as F
from cdr_rt.config import load_run
from cdr_rt.protocols import PROTOCOLS
from cdr_rt.schema import ConfigError
from cdr_rt.service.recording import read_states

from helpers import CONFIGS, ROOT

CASES = [(sc, p) for sc in F.SCENARIOS for p in sc.protocols]


@pytest.fixture(scope="module")
def clean():
    return {p: F.run_scenario(None, p) for p in PROTOCOLS}


@pytest.mark.parametrize("sc,protocol", CASES, ids=[f"{sc.kind}-{p}" for sc, p in CASES])
def test_fault_scenario(sc, protocol, clean):
    r = F.run_scenario(sc, protocol)
    observed, ok, detail = F.judge(sc, protocol, r, clean[protocol])
    assert ok, (sc.name, protocol, sc.expect(protocol), observed, detail, r)
    assert r["tau_after"] <= r["limit"] + 0.2            # never a torque above the limit
    assert r["spy_frames"] > 0 and r["spy_bad"] == 0     # ... and not one such frame sent


def scenario(kind: str, name_part: str = "") -> F.Scenario:
    return next(sc for sc in F.SCENARIOS if sc.kind == kind and name_part in sc.name)


def test_a_drive_without_a_drive_side_timeout_fails_the_bus_off_row():
    """The shipped MIT robot documents no firmware timeout: with the interface bus-off nothing stops it."""
    sc = dataclasses.replace(scenario("bus_off"), params={"duration": 5.0}, overrides=None,
                             needs_drive_timeouts=False, reset_at=None, duration=1.0)
    r = F.run_scenario(sc, "mit")
    observed, ok, detail = F.judge(sc, "mit", r, {})
    assert r["fault"] == "bus_off" and r["drive_timeouts_s"] == [None, None]
    assert r["drive_safe_s"] == [None, None] and not ok and "timeouts none/none" in detail


def test_what_the_monitors_report_in_the_status():
    r = F.run_scenario(scenario("error_passive"), "cia402")
    errors = r["monitors"]["BusErrors"]["sim0"]
    assert errors["by_class"]["controller"] == 2 and errors["state"] == "error-active"     # passive, then back
    r = F.run_scenario(scenario("babble", "35"), "odrive")
    load = r["monitors"]["BusLoad"]["sim0"]
    assert load["peak_load"] > 0.8 > load["admitted_load"] and load["limit"] == 0.8
    assert r["fault"] == "bus_overload"


def test_faults_cli_table(tmp_path, capsys):
    assert F.main(str(tmp_path / "f.json"), only=["drive_fault", "duplicate"]) == 0
    out = capsys.readouterr().out
    assert "drive fault" in out and "PASS" in out and "6/6 scenarios passed" in out


@pytest.mark.realtime
def test_bus_vanishes_and_comes_back():
    r = F.run_bus_vanish("cia402")
    assert r["fault"] in ("bus_error", "stale_feedback"), r
    assert r["safe_cycle"] - r["fault_cycle"] <= 2
    assert r["still_faulted_after_return"], r          # no motion when the bus returns
    assert r["reset"].startswith("reset") and r["running_after_reset"], r   # only an explicit reset
    assert r["fault_after_reset"] is None, r


def test_faults_from_the_run_file_are_injected_and_recorded(tmp_path):
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                   f"controller: {CONFIGS / 'controllers' / 'pid.yaml'}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nloop: {{clock: lockstep}}\n"
                   f"daemon: {{socket: {tmp_path / 's.sock'}}}\n"
                   "faults:\n  - {kind: drive_fault, start: 0.5, joint: 1}\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text(run.read_text().replace("drive_fault", "drive_falt"))
    with pytest.raises(ConfigError) as exc:
        load_run(bad)
    assert "did you mean 'drive_fault'" in str(exc.value)
    rec, summ = tmp_path / "r.mcap", tmp_path / "s.json"
    p = subprocess.run([sys.executable, "-m", "cdr_rt.cli", "run", str(run), "--duration", "1.0", "--record", str(rec),
                        "--json", str(summ)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 3, p.stderr              # ended with the fault latched (docs/cli.md)
    assert p.stderr.splitlines()[-1].startswith("cdr-rt: the run ended FAULTED"), p.stderr
    faults = json.loads(summ.read_text())["faults"]
    assert faults and faults[0]["cause"] == "driver_fault" and faults[0]["joint"] == "elbow"
    _, events = read_states(rec)
    assert any(e["kind"] == "injected_fault" and "drive_fault" in e["detail"] for e in events)
    assert any(e["kind"] == "fault" for e in events)
