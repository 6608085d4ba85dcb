"""The daemon in a subprocess on the simulated robot: socket, swaps, SIGHUP, SIGTERM, sd_notify, recording."""

import configparser
import json
import logging
import os
import re
import signal
import time

import numpy as np
import pytest

from cdr_rt.service.daemon import EXIT_FAULTED, SOCKETCAND_LOGGER, Daemon, quiet_routine_reads, request
from cdr_rt.service.recording import as_arrays, read_states
from daemon_helpers import Notify, raw, start, status, wait_for, write_run

from helpers import CONFIGS

pytestmark = pytest.mark.realtime          # every daemon here runs on the wall clock


def test_daemon_lifecycle(tmp_path):
    run = write_run(tmp_path)
    sock = tmp_path / "cdr-rt.sock"
    notify = Notify(tmp_path)
    rec, summary = tmp_path / "rec.mcap", tmp_path / "summary.json"
    proc = start(tmp_path, run, "--record", str(rec), "--json", str(summary),
                 env={"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "200000"})
    try:
        s1 = wait_for(lambda: (st := status(sock)) and st["state"] == "running" and st, what="daemon running")
        assert oct(os.stat(sock).st_mode & 0o777) == "0o600"
        s2 = wait_for(lambda: (st := status(sock)) and st["cycle"] > s1["cycle"] + 200 and st, what="cycles")
        assert s2["controller"] == "pid" and s2["fault"] is None
        notify.pump(0.5)
        assert notify.has("READY=1") and notify.has("WATCHDOG=1")

        # a second daemon on the same socket is refused, and does not touch the drives
        second = start(tmp_path, run, tag="second")
        out, err = second.communicate(timeout=30)
        assert second.returncode == 1 and "another cdr-rt daemon" in err

        # bad requests are refused without disturbing the loop
        assert "unknown command" in request(str(sock), {"cmd": "launch-missiles"})["error"]
        assert "not JSON" in raw(sock, b"{nope\n")["error"]
        assert "longer than" in raw(sock, b"x" * 70000)["error"]
        assert "expected an object" in raw(sock, b"[1, 2]\n")["error"]
        bad = tmp_path / "bad.yaml"
        bad.write_text("type: pid_nftsm\ngains: {rho1: 3.0}\n")
        r = request(str(sock), {"cmd": "swap", "file": str(bad)})
        assert not r["ok"] and "gains.rho1" in r["error"]
        r = request(str(sock), {"cmd": "swap", "file": str(tmp_path / "missing.yaml")})
        assert not r["ok"] and "file not found" in r["error"]
        r = request(str(sock), {"cmd": "swap", "name": "tde_pd"})          # by name: a study controller
        assert not r["ok"] and "study controller" in r["error"] and "tde_pd_robot" in r["error"]
        # (status is a snapshot at most 0.1 s old: wait for the next one)
        s3 = wait_for(lambda: (st := status(sock)) and st["cycle"] > s2["cycle"] and st, what="cycles")
        assert s3["controller"] == "pid" and s3["fault"] is None

        # swap mid-run: bumpless. (A PID with other gains: on this machine's wall-clock jitter the
        # TDE controllers lose stability within a second, which is a separate, measured finding.)
        other = tmp_path / "pid2.yaml"
        other.write_text("type: pid\ngains: {kp: [900.0, 300.0], ki: [100.0, 50.0], kd: [40.0, 10.0], "
                         "tau_limit: 200.0}\n")
        r = request(str(sock), {"cmd": "swap", "file": str(other)})
        assert r["ok"] and r["controller"] == "pid"
        swap_cycle = r["cycle"]
        wait_for(lambda: (st := status(sock)) and st["swaps"] == 1, what="the swap in status")

        # SIGHUP with an invalid run file: rejected, the running controller stays
        run.write_text(run.read_text().replace("pid.yaml", "does-not-exist.yaml"))
        proc.send_signal(signal.SIGHUP)
        wait_for(lambda: (st := status(sock)) and st["cycle"] > s3["cycle"] + 300, what="cycles after SIGHUP")
        assert status(sock)["swaps"] == 1 and status(sock)["fault"] is None

        time.sleep(0.3)   # let the recorder flush a chunk covering the swap (not a correctness wait)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "SIGHUP" in err and "rejected" in err
    # off a terminal (stdout is a file here) the start line and the end summary are still written
    first, last = out.splitlines()[:2]
    assert first.startswith("cdr-rt: running pid") and f"socket {sock}" in first and f"record {rec}" in first
    assert last.startswith("cdr-rt: ran ") and "shoulder " in last and "elbow " in last and "overruns" in last
    notify.pump(0.2)
    assert notify.has("STOPPING=1")
    summ = json.loads(summary.read_text())
    assert summ["swaps"][0]["controller"] == "pid" and summ["faults"] == []
    # the recording opens and holds every cycle up to the stop
    states, events = read_states(rec)
    a = as_arrays(states)
    assert len(states) == summ["loop"]["cycles"]                      # one message per cycle run
    gaps = np.diff(a["cycle"])
    assert np.all(gaps >= 1) and a["cycle"][-1] == summ["cycles"] - 1   # up to the last period
    assert int((gaps - 1).sum()) + int(a["cycle"][0]) == summ["loop"]["skipped_periods"]  # gaps = skipped
    assert any(e["kind"] == "swap" for e in events)
    # bumpless: the torque of the swap cycle continues the last one to within 1 N m; afterwards the
    # new gains act, and the change per cycle stays within what the run shows anyway (its p99.9)
    i = int(np.searchsorted(a["cycle"], swap_cycle))
    assert a["cycle"][i] == swap_cycle
    assert np.abs(a["tau"][i] - a["tau"][i - 1]).max() < 1.0, a["tau"][i - 1:i + 1]
    d = np.abs(np.diff(a["tau"], axis=0))
    assert d[i:i + 5].max() <= 3 * np.percentile(d, 99.9)


def test_no_watchdog_after_a_latched_fault(tmp_path):
    case = tmp_path / "step.yaml"
    case.write_text("name: step\nduration: 20\nreference: {type: step, amplitude_deg: 30.0, step_time: 1.0}\n"
                    "initial: {q_deg: 0.0, qd_deg_s: 0.0, motor_deg: 0.0}\n")
    robot = tmp_path / "robot.yaml"
    robot.write_text((CONFIGS / "robots" / "paper_2dof.yaml").read_text().replace("tracking_error_deg: 20",
                                                                                   "tracking_error_deg: 10"))
    run = write_run(tmp_path, case=str(case))
    run.write_text(run.read_text().replace(str(CONFIGS / "robots" / "paper_2dof.yaml"), str(robot)))
    sock = tmp_path / "cdr-rt.sock"
    notify = Notify(tmp_path)
    proc = start(tmp_path, run, env={"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "100000"})
    try:
        st = wait_for(lambda: (s := status(sock)) and s["fault"] and s, timeout=30, what="the fault")
        assert st["fault"]["cause"] == "tracking_error"
        t_fault = time.monotonic()
        notify.pump(0.6)
        before = [m for t, m in notify.got if t < t_fault - 0.15]
        after = [m for t, m in notify.got if t > t_fault + 0.15]
        assert any("READY=1" in m for m in before) and any("WATCHDOG=1" in m for m in before)
        assert after and not any("WATCHDOG=1" in m for m in after)
        assert any("FAULT" in m for m in after)
        # and the drives are disabled, not resuming
        assert status(sock)["state"] == "faulted"
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # a run that ends with a fault latched says so to systemd and scripts (docs/cli.md, exit codes)
    assert proc.returncode == EXIT_FAULTED


def test_startup_failure_is_one_clear_line(tmp_path):
    run = write_run(tmp_path)
    text = run.read_text().replace(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}", "robot: robot.yaml")
    run.write_text(text)
    robot = (CONFIGS / "robots" / "paper_2dof.yaml").read_text()
    # a robot PC whose CAN interface is missing (or a kernel without SocketCAN, as here): python-can
    # fails at once (a socketcand server that is not there costs its client's 10 s of retries)
    robot = re.sub(r"interface: cdr_sim.*\n(\s+)channel: .*", r"interface: socketcan\n\1channel: cdrmissing0", robot)
    (tmp_path / "robot.yaml").write_text(robot)
    proc = start(tmp_path, run)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    lines = [l for l in err.splitlines() if l.startswith("cdr-rt:")]
    assert len(lines) == 1 and "cannot open bus 'sim0' (socketcan:cdrmissing0)" in lines[0], lines


def test_bad_config_exits_2(tmp_path):
    run = write_run(tmp_path, extra="loop: {period: -1}\n")
    proc = start(tmp_path, run)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "duplicate key" in err or "loop.period" in err or "period" in err


def test_systemd_unit_never_restarts_into_motion():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.read(CONFIGS / "systemd" / "cdr-rt.service")
    svc = unit["Service"]
    assert svc["Type"] == "notify" and svc["WatchdogSec"] and svc["CPUSchedulingPolicy"] == "fifo"
    assert svc["LimitRTPRIO"] and svc["LimitMEMLOCK"] and svc["User"] != "root"
    assert svc["Restart"] == "no" and "cdr-rt run" in svc["ExecStart"]


def test_status_line_has_the_named_fields(launched):
    L = launched("cia402")
    L.loop.start()
    L.loop.begin()
    for _ in range(50):
        L.loop.cycle()
    d = Daemon(None, L.loop.run_cfg, status_line=True)
    d.loop = L.loop
    line = d._line()
    for field in ("t=", "rms=", "max=", "k3hat=", "p99=", "overruns=", "running"):
        assert field in line, line


def test_socketcands_routine_partial_reads_stay_out_of_the_log(caplog):
    """python-can's socketcand client warns on every TCP read that ends inside a frame; the filter
    keeps those at DEBUG (counted) and lets its other warnings through."""
    f = quiet_routine_reads()
    assert quiet_routine_reads() is f                    # installed once
    lg = logging.getLogger(SOCKETCAND_LOGGER)
    caplog.set_level(logging.NOTSET, logger=SOCKETCAND_LOGGER)   # another test's harness may have raised it
    before = f.count
    root = logging.getLogger()
    old = root.level
    try:
        root.setLevel(logging.WARNING)
        with caplog.at_level(logging.WARNING):
            lg.warning("Got incomplete message => waiting for more data")
            lg.warning("Invalid Frame: < frame 1 >")
        texts = [r.getMessage() for r in caplog.records]
        assert "Invalid Frame: < frame 1 >" in texts
        assert not any(t.startswith("Got incomplete") for t in texts)
        assert f.count == before + 1
        caplog.clear()
        root.setLevel(logging.DEBUG)
        with caplog.at_level(logging.DEBUG):
            lg.warning("Got incomplete message => waiting for more data")
        assert any(r.getMessage().startswith("Got incomplete") for r in caplog.records)
    finally:
        root.setLevel(old)
