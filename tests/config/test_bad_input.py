"""Bad input: mutated configuration files, random frames on the bus, a long soak."""

import json
import re
import subprocess
import sys
import sys as _s

import can
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cdr_rt.cli import main
from cdr_rt.service.launch import launch

from helpers import CONFIGS, ROOT, examples, lockstep_run

FILES = [CONFIGS / "robots" / "paper_2dof.yaml", CONFIGS / "controllers" / "pid_nftsm.yaml",
         CONFIGS / "controllers" / "van_pid_nftsm.yaml", CONFIGS / "cases" / "case3.yaml"]
JUNK = ["abc", "-1", "0", "1e9", "[1, 2, 3]", "[]", "{}", "null", ".nan", ".inf", "true", "'x'", "[0.5]",
        "{a: 1}", "-0.5", "2.5", "300000000000000000000"]


@st.composite
def mutated(draw):
    path = draw(st.sampled_from(FILES))
    lines = path.read_text().splitlines()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["value", "delete", "unknown", "duplicate", "truncate", "indent"]))
        i = draw(st.integers(0, len(lines) - 1))
        if op == "value" and ":" in lines[i]:
            key, _, _ = lines[i].partition(":")
            lines[i] = f"{key}: {draw(st.sampled_from(JUNK))}"
        elif op == "delete":
            del lines[i]
        elif op == "unknown":
            indent = re.match(r"\s*", lines[i]).group(0)
            lines.insert(i, f"{indent}{draw(st.sampled_from(['kpp', 'typo', 'gain', 'joints2']))}: 1")
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "truncate":
            lines = lines[:i] + [lines[i][: len(lines[i]) // 2]]
        elif op == "indent":
            lines[i] = "   " + lines[i]
        if not lines:
            lines = ["x"]
    return path.name, "\n".join(lines) + "\n"


@settings(max_examples=examples(250), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutated())
# regressions found by the random search (make fuzz), replayed on every run:
@example(("pid_nftsm.yaml", "type: [1, 2, 3]\ngains: {kp: 80.0}\n"))        # unhashable controller type
@example(("pid_nftsm.yaml", "type: {a: 1}\n"))
@example(("pid_nftsm.yaml", "type: pid_nftsm\nestimation: {velocity_filter: {order: true}}\n"))  # bool is not 1
def test_mutated_configs_give_clear_errors_never_tracebacks(tmp_path, capsys, case):
    name, text = case
    p = tmp_path / name
    p.write_text(text)
    code = main(["check", str(p)])         # an exception here fails the test: no traceback allowed
    err = capsys.readouterr().err
    assert code in (0, 2)
    if code == 2:
        lines = [l for l in err.splitlines() if l]
        assert lines and all(l.startswith(f"error: {p}") for l in lines), err


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), min_size=1, max_size=30))
def test_random_frames_on_the_bus_never_crash_the_loop(launched_module, frames):
    L, bus = launched_module
    before = L.loop.buses["sim0"].foreign + L.loop.buses["sim0"].received
    for arb, data in frames:
        bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    L.loop.cycle()                          # must not raise, whatever the frames
    L.loop.cycle()
    assert L.loop.buses["sim0"].received + L.loop.buses["sim0"].foreign >= before + len(frames) - 0
    if L.loop.safety.fault is not None:     # a frame that decoded badly for a drive: the safe state
        assert L.loop.state == "faulted"
        L.loop.reset_fault()


@pytest.fixture(scope="module")
def launched_module():
    _s.path.insert(0, str(ROOT / "tests"))

    L = launch(lockstep_run("cia402", **{"robot.joints.0.limits.tracking_error_deg": 90,
                                         "robot.joints.1.limits.tracking_error_deg": 90}))
    L.loop.start()
    L.loop.begin()
    bus = can.Bus(interface="cdr_sim", channel="paper-2dof")
    yield L, bus
    bus.shutdown()
    L.loop.stop()
    L.close()


@pytest.mark.realtime
def test_soak_60_seconds(tmp_path):
    """The CI version of scripts/soak: no fault, RSS growth <= 32 MB, a readable recording."""
    out = tmp_path / "soak"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak"), "--minutes", "1", "--swap-every", "20",
                           "--out", str(out), "--max-rss-growth-mb", "32"], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    res = json.loads((out / "soak.json").read_text())
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-2000:])
    assert res["faults"] == [] and res["recording_readable"] and res["swaps"] >= 2
    # every period of the minute is accounted for: run, or skipped after an overrun it counted
    # (how many are skipped depends on how loaded this shared machine is, not on the loop)
    assert res["rss_growth_mb"] <= 32 and res["periods"] >= 59000
    assert res["cycles"] + res["skipped_periods"] == res["periods"]
