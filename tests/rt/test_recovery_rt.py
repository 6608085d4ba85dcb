"""A fresh daemon on a robot a killed one left away from the case's start (real time, over socketcand).

Three processes, as on a robot PC: the simulated robot serving socketcand (`cdr-sim serve`), a daemon
that moves the arm to 30/-20 deg and is killed with SIGKILL there (the drives stop on their own
deadlines and hold; an MIT motor goes limp and the arm falls), and a fresh daemon on case 1, which
starts from where the robot stands: more than the tracking bound (20 deg) from the case's start, where
the old restart latched tracking_error at cycle 0."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from cdr_rt.protocols import PROTOCOLS
from cdr_rt.service.daemon import request

from helpers import CONFIGS, ROOT

TARGET = {"shoulder": 30.0, "elbow": -20.0}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str, proc: subprocess.Popen | None = None):
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        out = pred()
        if out:
            return out
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process exited with {proc.returncode}")
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout} s")


def _files(tmp: Path, protocol: str, port: int) -> tuple[Path, Path]:
    robot = yaml.safe_load(PROTOCOLS[protocol].robot_file().read_text())
    if protocol == "mit":              # a drive-side deadline, so that the killed daemon's arm stops
        for j in robot["joints"]:
            j["driver"]["mit"]["firmware_timeout"] = 0.1
    server = tmp / "serve.yaml"
    server.write_text(yaml.safe_dump({"robot": robot, "controller": str(CONFIGS / "controllers" / "pid.yaml"),
                                      "case": str(CONFIGS / "cases" / "case1.yaml"),
                                      "loop": {"period": 0.001, "clock": "realtime"}}))
    for b in robot["buses"].values():
        b.update(interface="socketcand", options={"host": "127.0.0.1", "port": port, "tcp_tune": True})
    run = tmp / "run.yaml"
    run.write_text(yaml.safe_dump({
        "robot": robot, "controller": str(CONFIGS / "controllers" / "pid_nftsm_robot.yaml"),
        "case": str(CONFIGS / "cases" / "case1.yaml"),
        "loop": {"period": 0.001, "clock": "realtime", "read_offset": 0.4, "read_wait": 0.45},
        "safety": {"reaction": "disable", "feedback_timeout_cycles": 20},
        "daemon": {"socket": str(tmp / "cdr-rt.sock")}}))
    return server, run


@pytest.mark.realtime
@pytest.mark.parametrize("protocol", ["cia402", "mit", "odrive"])
def test_a_fresh_daemon_starts_where_a_killed_one_left_the_robot(tmp_path, protocol):
    port = _free_port()
    server, run = _files(tmp_path, protocol, port)
    env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)}
    sock = str(tmp_path / "cdr-rt.sock")
    served = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(server), "--port", str(port)],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    first = subprocess.Popen([sys.executable, "-m", "cdr_rt.cli", "run", str(run)], cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=open(tmp_path / "first.log", "w"))
    try:
        assert served.stdout is not None and "socketcand" in served.stdout.readline()

        def status() -> dict | None:
            try:
                return request(sock, {"cmd": "status"}, timeout=1.0)
            except (OSError, ValueError):
                return None
        _wait(lambda: (st := status()) and st.get("state") == "running" and st["cycle"] > 300, 30.0,
              "the first daemon running", first)
        reply = request(sock, {"cmd": "setpoint", "q_deg": TARGET})
        assert reply["ok"] and reply["applied"], reply
        _wait(lambda: (st := status()) and all(abs(q - t) < 0.5 for q, t in zip(st["q_deg"], TARGET.values())),
              15.0, "the arm at 30/-20 deg", first)
        first.send_signal(signal.SIGKILL)
        first.wait(5)
        time.sleep(1.0)                           # the drives' deadlines stop them; their brakes hold
        summary = tmp_path / "second.json"
        second = subprocess.run([sys.executable, "-m", "cdr_rt.cli", "run", str(run), "--duration", "5",
                                 "--json", str(summary)], cwd=ROOT, env=env, capture_output=True, text=True,
                                timeout=60)
        assert second.returncode == 0, second.stderr
        s = json.loads(summary.read_text())
        assert s["faults"] == [], s["faults"]
        plan = next(e for e in s["events"] if e["kind"] == "transition")
        if protocol == "mit":            # no brake: at its firmware timeout the motor goes limp, the arm falls
            assert max(abs(q) for q in plan["from_deg"]) > 20.0, plan
        else:                            # the drives stop on their deadlines and their brakes hold
            assert all(abs(q - t) < 1.5 for q, t in zip(plan["from_deg"], TARGET.values())), plan
        assert any(e["kind"] == "joined" for e in s["events"])
        tr = s["tracking"]
        wake = tr["longest_wake"]["delay_s"] if tr["longest_wake"] else 0.0
        bound = 0.5 + 31.0 * wake                 # the pre-stop check's bound of a real-time run
        assert max(tr["max_deg_after_1s"]) < max(bound, 1.0), tr      # the case, from 1 s after the join
        assert max(tr["max_deg"]) < 5.0, tr       # the transition too (catching a falling arm, for MIT)
    finally:
        for p in (first, served):
            if p.poll() is None:
                p.terminate()
                p.wait(10)
