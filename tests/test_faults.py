"""The fault scenarios of `cdr-rt faults`, as tests (lockstep, every protocol)."""

import pytest

from cdr_rt import faults as F

CASES = [(sc, p) for sc in F.SCENARIOS for p in sc.protocols]


@pytest.fixture(scope="module")
def clean():
    return {p: F.run_scenario(None, p) for p in F.RUNS}


@pytest.mark.parametrize("sc,protocol", CASES, ids=[f"{sc.kind}-{p}" for sc, p in CASES])
def test_fault_scenario(sc, protocol, clean):
    r = F.run_scenario(sc, protocol)
    observed, ok, detail = F.judge(sc, protocol, r, clean[protocol])
    assert ok, (sc.name, protocol, sc.expect(protocol), observed, detail, r)
    assert r["tau_after"] <= r["limit"] + 0.2            # never a torque above the limit


def test_faults_cli_table(tmp_path, capsys):
    assert F.main(str(tmp_path / "f.json"), only=["drive_fault", "duplicate"]) == 0
    out = capsys.readouterr().out
    assert "drive fault" in out and "PASS" in out and "6/6 scenarios passed" in out


def test_bus_vanishes_and_comes_back():
    r = F.run_bus_vanish("cia402")
    assert r["fault"] in ("bus_error", "stale_feedback"), r
    assert r["safe_cycle"] - r["fault_cycle"] <= 2
    assert r["still_faulted_after_return"], r          # no motion when the bus returns
    assert r["reset"].startswith("reset") and r["running_after_reset"], r   # only an explicit reset
