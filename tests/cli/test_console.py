"""The daemon's console (lockstep, in-process): a start line and an end summary on stdout whether or not
it is a terminal, the last status line kept on a terminal, and the clients that wait (stop --wait,
follow --wait) against the daemon's own control-socket server."""

from __future__ import annotations

import io
import re
import sys
import threading
import time

import pytest

from cdr_rt.cli import main
from cdr_rt.cli.service import format_controllers
from cdr_rt.cli.status import format_status
from cdr_rt.service.daemon import ControlServer, Daemon
from cdr_rt.service.recording import LOG_TOPIC, STATE_TOPIC

from helpers import lockstep_run

IDENTITY = {"pid": 4242, "run_file": "/etc/cdr-rt/run.yaml", "robot": "paper-2dof", "socket": "/run/x.sock"}


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """One short lockstep run of the daemon, recorded, its console and stderr captured."""
    tmp = tmp_path_factory.mktemp("console")
    run = lockstep_run("cia402", **{"daemon.socket": str(tmp / "d.sock")})
    out, err = io.StringIO(), io.StringIO()
    old = sys.stderr
    sys.stderr = err
    try:
        d = Daemon(None, run, duration=0.3, record=str(tmp / "r.mcap"), status_line=True, console=out)
        d.outputs["live"] = "ws://127.0.0.1:8765"
        code = d.main()
    finally:
        sys.stderr = old
    return code, out.getvalue(), err.getvalue(), tmp / "r.mcap", d


def test_the_start_line_and_the_end_summary_go_to_stdout(ran):
    code, out, _, rec, d = ran
    assert code == 0
    start, end = out.splitlines()
    assert start.startswith("cdr-rt: running pid ") and "robot paper-2dof" in start
    assert "sim0 (cdr_sim paper-2dof: cia402; shoulder, elbow)" in start
    assert re.search(r"controller pid_nftsm from \S+pid_nftsm_robot\.yaml, purpose robot", start)
    assert f"socket {d.identity['socket']}" in start and f"record {rec}" in start
    assert "live ws://127.0.0.1:8765" in start
    m = re.match(r"cdr-rt: ran 0\.300 s \(300 cycles\); no faults; tracking error RMS/max \[deg\]: "
                 r"shoulder ([0-9.]+)/([0-9.]+), elbow ([0-9.]+)/([0-9.]+); (\d+) overruns", end)
    assert m, end
    tr = d.loop.tracking()
    assert float(m.group(2)) == pytest.approx(tr["max_deg"][0], abs=1e-4)


def test_the_last_status_line_stays_on_a_terminal(ran):
    _, _, err, _, _ = ran
    # the final status line, then a newline: the shell's prompt starts below it
    last = err.split("\r")[-1]
    assert last.endswith("\033[K\n") and "t=    0.30s" in last and "overruns=" in last


def test_the_recording_names_the_joints_and_holds_the_log(ran):
    from mcap.reader import make_reader  # noqa: PLC0415 - optional extra

    _, _, _, rec, _ = ran
    with open(rec, "rb") as f:
        summary = make_reader(f).get_summary()
    chans = {c.topic: c for c in summary.channels.values()}
    meta = chans[STATE_TOPIC].metadata
    assert meta["joints"] == "shoulder,elbow" and '"q": "rad"' in meta["units"] and meta["robot"] == "paper-2dof"
    schemas = {s.id: s.name for s in summary.schemas.values()}
    assert schemas[chans[LOG_TOPIC].schema_id] == "foxglove.Log"


@pytest.fixture
def fake_daemon(tmp_path):
    replies: dict = {}
    sock = str(tmp_path / "d.sock")
    srv = ControlServer(sock, lambda req: replies[req["cmd"]](req) if callable(replies[req["cmd"]])
                        else replies[req["cmd"]]).start()
    yield sock, replies, srv
    srv.close()


def test_swap_by_name_sends_the_name_and_force(fake_daemon, capsys):
    sock, replies, _ = fake_daemon
    seen = []
    replies["swap"] = lambda req: seen.append(req) or {"ok": False, "error": "a study controller", "daemon": IDENTITY}
    assert main(["swap", "pid_nftsm", "--socket", sock]) == 1
    assert main(["swap", "pid_nftsm", "--force", "--socket", sock]) == 1
    assert seen[0] == {"cmd": "swap", "name": "pid_nftsm"} and seen[1]["force"] is True
    err = capsys.readouterr().err
    assert err.count("error:") == 2 and err.splitlines()[0] == "error: swap refused by the daemon: a study controller"


def test_stop_wait_returns_once_the_daemon_is_gone(fake_daemon, capsys):
    sock, replies, srv = fake_daemon
    closing = threading.Timer(0.3, srv.close)

    def stop(req):
        closing.start()
        return {"ok": True, "result": "stopping", "daemon": {**IDENTITY, "pid": 2 ** 22 + 7}}   # no such pid
    replies["stop"] = stop
    t0 = time.monotonic()
    assert main(["stop", "--wait", "5", "--socket", sock]) == 0
    assert time.monotonic() - t0 >= 0.25
    assert "stop: the daemon exited" in capsys.readouterr().out


def test_follow_wait_until_the_trajectory_ends(fake_daemon, tmp_path, capsys):
    sock, replies, _ = fake_daemon
    traj = tmp_path / "t.yaml"
    traj.write_text("waypoints:\n  - {t: 1.0, q_deg: [10, 0]}\n")
    replies["trajectory"] = {"ok": True, "file": str(traj), "waypoints": 1, "duration_s": 1.0, "daemon": IDENTITY}
    polls = iter([False, False, True])
    replies["status"] = lambda req: {"ok": True, "e_deg": [0.01, 0.0], "fault": None, "reference": {
        "source": "trajectory", "file": str(traj), "done": next(polls, True)}}
    assert main(["follow", str(traj), "--wait", "5", "--socket", sock]) == 0
    assert "follow: done, within 0.010 deg" in capsys.readouterr().out
    # a status snapshot taken before the cycle the trajectory was applied at still shows the case: wait on
    replies["trajectory"] = {**replies["trajectory"], "cycle": 100}
    states = iter([{"source": "case case1"}, {"source": "trajectory", "file": str(traj), "done": True}])
    replies["status"] = lambda req: {"ok": True, "cycle": 99, "e_deg": [0.0, 0.0], "fault": None,
                                     "reference": next(states, {"source": "trajectory", "file": str(traj),
                                                                "done": True})}
    assert main(["follow", str(traj), "--wait", "5", "--socket", sock]) == 0
    capsys.readouterr()
    replies["status"] = {"ok": True, "e_deg": [0.0, 0.0], "fault": None, "reference": {"source": "setpoint"}}
    assert main(["follow", str(traj), "--wait", "5", "--socket", sock]) == 1
    assert "replaced before its end" in capsys.readouterr().err


def test_the_readable_status_shows_the_sync_mode_and_the_controller_file():
    st = {"state": "running", "controller": "pid_nftsm", "controller_file": "/x/pid_nftsm_robot.yaml",
          "controller_purpose": "robot", "joints": ["shoulder", "elbow"], "e_deg": [0.1, 0.2],
          "loop": {"overruns": 0, "sync": "periodic", "feedback_waits": 3, "feedback_wait_timeouts": 1},
          "monitors": {"HostStall": {"limit_s": 0.098, "worst_wake_delay_s": 0.0129, "tripped": 0}},
          "buses": {"sim0": {"received": 10, "foreign": 5}}}
    text = format_status(st)
    assert "controller pid_nftsm (/x/pid_nftsm_robot.yaml, purpose robot)" in text
    assert "sync:    periodic, feedback waits 3, timed out 1" in text
    assert "host stall worst 12.9 ms of 98 ms (0 trips)" in text
    assert "foreign 5 (frames no driver of this robot owns: the SYNC, other nodes)" in text
    assert text.splitlines()[3].split() == ["shoulder", "elbow"]


def test_the_controllers_table_marks_the_running_one():
    reply = {"running": {"type": "tde_pd", "file": "/c/tde_pd_robot.yaml", "purpose": "robot"},
             "joints": ["a", "b", "c"], "search": ["/c"], "controllers": [
                 {"name": "tde_pd_robot", "path": "/c/tde_pd_robot.yaml", "purpose": "robot", "type": "tde_pd",
                  "joints": None, "source": "user", "description": "mine"},
                 {"name": "pid_nftsm", "path": "/s/pid_nftsm.yaml", "purpose": "study", "type": "pid_nftsm",
                  "joints": 2, "source": "shipped", "description": "paper",
                  "problem": "expected one value per joint (3), got 2"}]}
    lines = format_controllers(reply, local=False).splitlines()
    assert lines[0].startswith("running: tde_pd from /c/tde_pd_robot.yaml (purpose robot); robot joints: a, b, c")
    assert lines[2].startswith("*  tde_pd_robot") and " any " in lines[2]
    assert "study" in lines[3] and "(cannot run here: expected one value per joint (3), got 2) paper" in lines[3]


def test_a_missing_extra_is_one_line_naming_it_and_a_closed_pipe_is_quiet(monkeypatch, capsys):
    import cdr_rt.cli.recordings as R  # noqa: PLC0415 - the module whose handler is replaced

    def no_matplotlib(args):
        raise ModuleNotFoundError("No module named 'matplotlib'", name="matplotlib")
    monkeypatch.setattr(R, "plot", no_matplotlib)
    assert main(["plot", "x.mcap"]) == 1
    err = capsys.readouterr().err
    assert err == ("error: plot needs matplotlib, from the `plot` extra: pip install 'cdr-rt[plot]' (`make run` "
                   "installs the run extra only; `make test`'s .venv has every extra)\n")

    def closed(args):
        raise BrokenPipeError(32, "Broken pipe")
    monkeypatch.setattr(R, "plot", closed)
    monkeypatch.setattr(sys, "stdout", sys.stdout)        # main() drops stdout on a closed pipe: restored after
    assert main(["plot", "x.mcap"]) == 141 and capsys.readouterr().err == ""
