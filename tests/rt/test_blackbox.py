"""The black box: the seconds before a fault, per cycle, with the fault's own evidence; and a run that
ends faulted exits non-zero, saying so in its last line (lockstep)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cdr_rt.cli.status import format_status
from cdr_rt.rt.blackbox import deadline_fault
from cdr_rt.service.daemon import EXIT_FAULTED, Daemon
from cdr_rt.service.launch import launch
from sim_bus.faults import from_config

from helpers import CONFIGS, ROOT, lockstep_run, started


def stall_once(loop, seconds: float) -> None:
    """The next wake comes `seconds` late (the plant and the drives run on meanwhile)."""
    real = loop.clock.sleep_until

    def late(deadline):
        loop.clock.sleep_until = real
        return real(deadline + seconds)
    loop.clock.sleep_until = late


@pytest.mark.parametrize("protocol,cause,deadline", [("cia402", "driver_fault", "RPDO timeout"),
                                                     ("odrive", "driver_fault", "watchdog timer expired"),
                                                     ("mit", "host_stall", None)])
def test_a_host_stall_past_the_drives_deadline_is_a_correct_stop_and_says_so(launched, protocol, cause, deadline):
    L = started(launched, protocol)
    loop = L.loop
    for _ in range(1000):
        loop.cycle()
    stall_once(loop, 0.3)
    for _ in range(300):
        loop.cycle()
    f = loop.safety.fault
    assert f is not None and f.cause == cause, f
    (frozen, rows), = loop.black_boxes
    assert frozen is f
    rep = loop.blackbox.report(rows, f.as_dict())
    d = rep["digest"]
    assert 299.0 < d["wake_delay_max_ms"] < 302.0 and 299.0 < d["command_gap_max_ms"]["sim0"] < 302.0
    ev = d["evidence"]
    assert ev.get("deadline") == deadline and "a correct stop" in ev["verdict"], ev
    # the window ends at the fault's cycle and holds every column per cycle, for every joint and bus
    cols = rep["per_cycle"]
    assert cols["cycle"][-1] == f.cycle and len(cols["t"]) == len(rows) > 1000 and np.all(np.diff(cols["t"]) > 0)
    for name in ("shoulder", "elbow"):
        assert {f"{name}_feedback_age_ms", f"{name}_stale_cycles", f"{name}_tau_nm"} <= set(cols)
    assert {"sim0_frames_in", "sim0_commands_out", "wake_delay_ms", "cycle_ms"} <= set(cols)
    assert max(cols["wake_delay_ms"]) == pytest.approx(d["wake_delay_max_ms"], abs=1e-3)
    before = cols["sim0_commands_out"][:-2]
    assert min(before) >= 2                     # a command per joint every cycle before the fault
    # the feedback's age at each wake (since its newest frame was handled): within a period while it ran
    age = np.array(cols["shoulder_feedback_age_ms"][:-2], dtype=float)
    assert 0.0 <= age.min() and age.max() <= 1.5, (age.min(), age.max())


def test_a_drive_that_faults_by_itself_is_not_called_a_timeout(launched):
    L = launched("cia402", **{"faults": [{"kind": "drive_fault", "start": 1.0, "joint": 1}]})
    inj = [from_config(L.sims[0], f) for f in L.loop.run_cfg.faults]
    L.loop.start()
    L.loop.begin()
    for _ in range(1500):
        L.loop.cycle()
    f = L.loop.safety.fault
    assert f is not None and f.cause == "driver_fault" and inj
    assert deadline_fault(f.values.get("code"), f.detail) is None
    rep = L.loop.blackbox.report(L.loop.black_boxes[0][1], f.as_dict())
    assert rep["digest"]["evidence"]["verdict"].startswith("not a deadline")
    assert rep["digest"]["command_gap_max_ms"]["sim0"] < 2.0      # the host never stalled


def test_the_status_carries_the_newest_black_box(launched):
    L = started(launched)
    loop = L.loop
    for _ in range(500):
        loop.cycle()
    stall_once(loop, 0.3)
    for _ in range(200):
        loop.cycle()
    d = Daemon(None, loop.run_cfg)
    d.loop = loop
    d._refresh_status()
    st = d.handle({"cmd": "status"})
    bb = st["black_box"]
    assert bb["fault"]["cause"] == "driver_fault" and len(bb["per_cycle"]["t"]) == 200
    assert "a correct stop" in bb["digest"]["evidence"]["verdict"]
    text = format_status(st)
    assert "black box: the " in text and "longest wake delay 300.0 ms" in text
    full = d.handle({"cmd": "status", "black_box": "full"})["black_boxes"]
    assert len(full) == 1 and len(full[0]["per_cycle"]["t"]) > 500


def test_a_run_that_latched_a_fault_exits_non_zero_with_its_black_box(tmp_path):
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                   f"controller: {CONFIGS / 'controllers' / 'pid_nftsm_robot.yaml'}\n"
                   f"case: {CONFIGS / 'cases' / 'case1.yaml'}\nloop: {{clock: lockstep}}\n"
                   f"daemon: {{socket: {tmp_path / 's.sock'}}}\n"
                   "faults:\n  - {kind: silent_drive, start: 1.0, joint: 0}\n")
    summ = tmp_path / "s.json"
    p = subprocess.run([sys.executable, "-m", "cdr_rt.cli", "run", str(run), "--duration", "2.0", "--json", str(summ)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == EXIT_FAULTED, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("cdr-rt: the run ended FAULTED") and f"(exit {EXIT_FAULTED})" in last, p.stderr
    assert "black box of FAULT" in p.stderr                   # the log carries it too
    s = json.loads(summ.read_text())
    assert s["ended_faulted"] is True
    bb = s["faults"][0]["black_box"]
    assert bb["fault"]["cause"] == s["faults"][0]["cause"] == "stale_feedback" and len(bb["per_cycle"]["cycle"]) > 900
    ages = bb["digest"]["feedback_age_max_ms"]          # the silent drive's joint: nothing heard for 5 cycles
    assert ages["shoulder"] >= 5.0 and ages["elbow"] < 1.5, ages
    run.write_text(run.read_text().split("faults:")[0])          # the same run without the fault
    p = subprocess.run([sys.executable, "-m", "cdr_rt.cli", "run", str(run), "--duration", "1.0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stderr.strip().splitlines()[-1].startswith("cdr-rt: the run ended as asked")


# ------------------------------------------------------------------ the loop-rate watchdog

def _starved(late_fraction: float, seconds: float, **ov):
    """The default run with the wall clock's late wakes emulated (late_fraction of the wakes 1-13 ms
    late): its fault, and the fraction of the periods that ran."""
    L = launch(lockstep_run("cia402", **{"loop.timing": {"kind": "random", "seed": 0, "late_fraction": late_fraction,
                                                         "late_ms": [1.0, 13.0], "stall_fraction": 0.0}, **ov}))
    try:
        L.loop.start()
        L.loop.begin()
        ran = 0
        while L.loop.k < seconds / L.loop.T and L.loop.safety.fault is None:
            L.loop.cycle()
            ran += 1
        return L.loop.safety.fault, ran / L.loop.k
    finally:
        L.loop.stop()
        L.close()


def test_a_host_that_runs_a_third_of_the_cycles_stops_with_loop_rate():
    f, fraction = _starved(0.3, 5.0)
    assert f is not None and f.cause == "loop_rate", f
    assert f.values["fraction"] < 0.5 and 0.5 <= f.time <= 0.6 and "does not keep the loop's rate" in f.detail


def test_the_loop_rate_watchdog_rides_through_this_machines_late_wakes():
    f, fraction = _starved(0.02, 5.0)         # the emulation's default lateness: 2 % of wakes late
    assert f is None and fraction > 0.85
    f, fraction = _starved(0.3, 5.0, **{"supervision.rate_min_fraction": None})
    assert f is None and fraction < 0.5       # off: it runs on (and the other watchdogs judge it)
