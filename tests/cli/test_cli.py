"""The command line as a user meets it: every subcommand, bad arguments, help, the daemon's clients."""

from __future__ import annotations

import argparse
import copy
import io
import json
import os
import subprocess
import sys
from importlib.metadata import version

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cdr_rt.cli.configs as C
from cdr_rt.cli import build_parser, main
from cdr_rt.cli.status import FOREIGN, format_status, identity
from cdr_rt.rt.telemetry import Ring
from cdr_rt.service.daemon import ControlServer
from cdr_rt.service.recording import Recorder
from cdr_rt.study.progress import progress
from cdr_rt.study.sweep import config_keys, key_hint

from helpers import CONFIGS, examples

RUN = str(CONFIGS / "runs" / "study_case1.yaml")
CASE = str(CONFIGS / "cases" / "case1.yaml")
PID = str(CONFIGS / "controllers" / "pid.yaml")

# A status reply recorded from `cdr-rt run` (the default run, faulted on this shared machine's
# stalls), as Daemon._refresh_status built it; the daemon identity field is added where a test needs it.
RECORDED_STATUS = {
    "state": "faulted", "cycle": 1171, "time": 1.171, "controller": "pid_nftsm",
    "fault": {"cause": "velocity_limit", "joint": "elbow", "detail": "velocity 759.5 deg/s above 720.0 deg/s",
              "cycle": 274, "time": 0.274, "values": {"qd": [-1.2067115832658168, 13.255035505516888]}},
    "loop": {"cycles": 850, "overruns": 101, "skipped_periods": 321, "max_overrun_streak": 4,
             "wake_s": {"p50": 7.585775750291837e-05, "p99": 0.007585775750291835, "p99.9": 0.012169571999947948,
                        "max": 0.012169571999947948, "mean": 0.000527913652763613, "n": 850},
             "read_s": {"p50": 7.585775750291837e-05, "p99": 0.0005495408738576243, "p99.9": 0.004346177999650536,
                        "max": 0.004346177999650536, "mean": 0.00010299681411946522, "n": 850},
             "compute_s": {"p50": 7.943282347242814e-05, "p99": 0.003981071705534974,
                           "p99.9": 0.008258511999883922, "max": 0.008258511999883922,
                           "mean": 0.00022831565292482777, "n": 850},
             "write_s": {"p50": 6.025595860743577e-07, "p99": 0.0030199517204020157, "p99.9": 0.010531068999625859,
                         "max": 0.010531068999625859, "mean": 0.00010601389530861257, "n": 850},
             "cycle_s": {"p50": 0.00015848931924611142, "p99": 0.005248074602497722, "p99.9": 0.01091286399969249,
                         "max": 0.01091286399969249, "mean": 0.0004373263623529056, "n": 850}},
    "safety": {"torque_clamped": [0, 2], "torque_rate_limited": [0, 0], "reference_clamped": [0, 0]},
    "swaps": 0, "buses": {"sim0": {"received": 437, "foreign": 0, "rejected": 0, "send_errors": 0}},
    "q_deg": [0.47131347656250006, 11.206604003906248], "e_deg": [1.3265671097375868, -9.408723417606161],
    "tau": [0.0, 0.0], "gain": [2.8290500374947376, 8.73966248138581],
    "tracking": {"rms_deg": [0.3018688353112581, 1.4952059990848674],
                 "max_deg": [1.3265671097375868, 9.408723417606161],
                 "rms_deg_after_1s": [0.0, 0.0], "max_deg_after_1s": [0.0, 0.0]},
    "ok": True, "snapshot_age_limit_s": 0.1}
IDENTITY = {"pid": 4242, "run_file": "/etc/cdr-rt/run.yaml", "robot": "paper-2dof", "socket": "/run/cdr-rt/cdr-rt.sock"}


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


# ------------------------------------------------------------------ help and defaults

def test_every_argument_of_every_subcommand_has_help():
    parsers = {"cdr-rt": build_parser(), **subcommands()}
    for name, p in parsers.items():
        for a in p._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert a.help and a.help != argparse.SUPPRESS, f"{name} {a.dest}: no help text"


def test_help_shows_defaults():
    text = " ".join(subcommands()["sweep"].format_help().split())      # argparse wraps lines anywhere
    assert "(default: 64)" in text and "(default: out/sweep)" in text and "(default: csv)" in text
    assert "(default: None)" not in text                # nothing to show is not shown
    assert "(default: WARNING)" in " ".join(subcommands()["run"].format_help().split())


def test_version_is_the_package_metadata(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"cdr-rt {version('cdr-rt')}"


# ------------------------------------------------------------------ bad arguments, everywhere

@pytest.fixture
def files(tmp_path):
    """Inputs that are wrong in the ways users get them wrong."""
    (tmp_path / "text.mcap").write_text("not a recording\n")
    (tmp_path / "notconfig.yaml").write_text("x: 1\n")
    from mcap.writer import Writer  # noqa: PLC0415 - optional extra

    with open(tmp_path / "empty.mcap", "wb") as f:        # a valid MCAP without a single state message
        w = Writer(f)
        w.start(profile="", library="test")
        w.finish()
    return tmp_path


# {tmp}: a fresh folder (no daemon socket in it, no subfolder 'nodir').
BAD_ARGS: dict[str, list[list[str]]] = {
    "check": [["{tmp}/missing.yaml"], ["{tmp}/notconfig.yaml"]],
    "run": [["{tmp}/missing.yaml"], ["--duration", "-1"], ["--record", "{tmp}/nodir/r.mcap"],
            ["--log-level", "LOUD"], [CASE], ["--can-log", "{tmp}/x.txt"], ["--can-log", "{tmp}/nodir/x.asc"],
            ["--live-port", "70000"], ["--live-port", "port"]],
    "status": [["--socket", "{tmp}/none.sock"], []],
    "swap": [["{tmp}/missing.yaml", "--socket", "{tmp}/none.sock"], [PID, "--socket", "{tmp}/none.sock"],
             [CASE, "--socket", "{tmp}/none.sock"], ["pid_nftsm_robot", "--socket", "{tmp}/none.sock"],
             ["{tmp}/notconfig.yaml", "--force"]],
    "controllers": [["--dir", "{tmp}/nodir"], ["--dir"]],
    "reset-fault": [["--socket", "{tmp}/none.sock"]],
    "stop": [["--socket", "{tmp}/none.sock"], [], ["--wait", "0"], ["--wait", "x", "--socket", "{tmp}/none.sock"]],
    "move": [["shoulder=10", "--socket", "{tmp}/none.sock"], ["shoulder", "--socket", "{tmp}/none.sock"],
             ["shoulder=ten"], ["a=1", "a=2"], ["a=inf"], ["a=1", "--wait", "0"], ["a=1", "--tolerance", "-1"]],
    "follow": [["{tmp}/missing.yaml"], ["{tmp}"], ["{tmp}/missing.yaml", "--socket", "{tmp}/none.sock"],
               ["{tmp}/missing.yaml", "--wait", "-1"], ["{tmp}/missing.yaml", "--tolerance", "0"]],
    "compare": [["{tmp}/missing.yaml"], [RUN], [CASE, "--controllers", "foo"], [CASE, "--controllers", ","], [],
                ["--all", CASE], [CASE, "--format", "gif"], [CASE, "--robot", "{tmp}/missing.yaml"],
                [CASE, "--json", "{tmp}/nodir/m.json"]],
    "sweep": [[RUN, "--param", "kp=40:80:2"], [RUN, "--param", "controller.gains.kp=40:80"], [RUN],
              ["{tmp}/missing.yaml", "--param", "controller.gains.kp=1:2:2"],
              [RUN, "--param", "controller.gains.rho1=3:4:2"], [RUN, "--param", "=1:2:2"],
              [RUN, "--param", "controller.gains.kp=40:80:2", "--workers", "0"]],
    "robustness": [[RUN, "--controllers", "foo"], ["{tmp}/missing.yaml"], [RUN, "--trials", "0"], [PID]],
    "tune": [["{tmp}/missing.yaml"], [RUN, "--duration", "0"], [RUN, "--out", "{tmp}/nodir/t.yaml"]],
    "faults": [["--only", "nosuch"], ["--only", "duplicate,nosuch"], ["--json", "{tmp}/nodir/f.json"]],
    "bench": [["--json", "{tmp}/nodir/b.json"]],
    "probe": [["--bus", "nosuch:x"], ["--bus", "can0"], ["--bus", "virtual:cli-test", "--listen", "0.05"],
              ["--bus", "virtual:x", "--option", "bitrate"], ["--bus", "virtual:x", "--mit-ids", "a,b"],
              ["--bus", "virtual:x", "--sim", RUN], []],
    "plot": [["{tmp}/missing.mcap"], ["{tmp}/text.mcap"], ["{tmp}/empty.mcap"], ["{tmp}/text.mcap", "--out",
             "{tmp}/f.gif"], ["{tmp}/empty.mcap", "--out", "{tmp}/f.png", "--format", "pdf"]],
    "margin": [["{tmp}/missing.yaml"], [PID], [RUN, "--duration", "0"], [RUN, "--json", "{tmp}/nodir/m.json"]],
    "export": [["{tmp}/missing.mcap", "--csv", "{tmp}/o.csv"], ["{tmp}/text.mcap", "--csv", "{tmp}/o.csv"],
               ["{tmp}/empty.mcap", "--csv", "{tmp}/o.csv"], ["{tmp}/empty.mcap"]],
    "inspect": [["{tmp}/missing.yaml"], [CASE], ["{tmp}/notconfig.yaml"], [RUN, "--json", "{tmp}/nodir/i.json"],
                [RUN, "--listen", "0"]],
    "clear-errors": [["{tmp}/missing.yaml"], [PID], [RUN, "--lockstep", "--joint", "wrist"]],
    "sdo": [["read", "1", "0x6041"], ["read", "1", "0x6041", "--bus", "virtual:x", "--config", RUN],
            ["read", "0", "0x6041", "--bus", "virtual:cli-sdo"], ["read", "1", "zz", "--bus", "virtual:x"],
            ["write", "1", "0x1017", "--bus", "virtual:x"], ["read", "1", "0x6041", "0", "5", "--bus", "virtual:x"],
            ["read", "1", "0x6041", "--bus", "nosuch:x"], ["write", "1", "0x1017", "0", "70000", "--size", "2",
                                                            "--bus", "virtual:x"], ["peek", "1", "0x6041"]],
    "zero": [["{tmp}/missing.yaml"], [CASE], [RUN, "--pose-deg", "a,b"], [RUN, "--method", "glue"]],
    "jog": [[RUN], [RUN, "--joint", "shoulder", "--period", "0"], [CASE, "--joint", "shoulder"],
            [RUN, "--joint", "shoulder", "--hold", "van_pid_nftsm"]],
    "estimators": [["--estimators", "nosuch"], ["--sensors", "99"], ["--grid", "x"], ["--delays", "a"],
                   ["--run", "{tmp}/missing.yaml"], ["--grid", "4:1"]],
    "identify": [["{tmp}/missing.yaml"], [RUN, "--band", "10:2"], [RUN, "--amplitude", "x"],
                 [RUN, "--out", "{tmp}/nodir/c.yaml"], [RUN, "--case", "{tmp}/missing.yaml"], [RUN, "--duration", "0"]],
}


def _cases() -> list[tuple[str, list[str]]]:
    """Every subcommand with an unknown option and with each positional a missing file (generated from the
    parser, so a new subcommand is covered), plus the cases above."""
    out = []
    for name, p in subcommands().items():
        out.append((name, [name, "--no-such-option"]))
        pos = [a for a in p._actions if not a.option_strings and a.dest != "help"]
        if pos:
            req = [x for a in p._actions if a.option_strings and a.required
                   for x in (a.option_strings[-1], "{tmp}/out.x")]
            out.append((name, [name, *("{tmp}/missing.file" for _ in pos), *req]))
        out += [(name, [name, *args]) for args in BAD_ARGS.get(name, [])]
    return out


def test_every_subcommand_has_bad_arguments_listed():
    missing = sorted(set(subcommands()) - set(BAD_ARGS))
    assert not missing, f"add bad arguments for {missing} to BAD_ARGS in tests/cli/test_cli.py"


@pytest.mark.parametrize("name,argv", _cases(), ids=lambda x: " ".join(x) if isinstance(x, list) else x)
def test_bad_arguments_end_in_one_error_line(name, argv, files, capsys, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(files))         # the default socket: no daemon there
    argv = [a.replace("{tmp}", str(files)) for a in argv]
    code = main(argv)
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert code != 0, (argv, err)
    assert len(errors) == 1, (argv, err)
    assert "Traceback" not in err and "unexpected" not in err, (argv, err)


def test_config_errors_are_one_line_per_issue(capsys, files):
    """A configuration gets every problem at once, like `cdr-rt check`: one `error: file:line: key:` line each."""
    assert main(["run", str(files / "notconfig.yaml")]) == 2
    err = capsys.readouterr().err.splitlines()
    # the unknown key, and the two sections a run needs (a run without a case holds the measured pose)
    assert len(err) == 3 and all(line.startswith(f"error: {files / 'notconfig.yaml'}") for line in err)
    assert any(":1: x: unknown key" in line for line in err)
    assert [line.split(": ")[2] for line in err[1:]] == ["robot", "controller"]


def test_hints_name_the_close_match(capsys, files):
    assert main(["sweep", RUN, "--param", "kp=40:80:2"]) == 2
    assert "did you mean controller.gains.kp?" in capsys.readouterr().err
    assert main(["compare", CASE, "--controllers", "pid_nftsn"]) == 2
    assert "did you mean pid_nftsm?" in capsys.readouterr().err
    assert main(["faults", "--only", "duplicat"]) == 2
    err = capsys.readouterr().err
    assert "did you mean duplicate?" in err and "bus_vanish" in err
    assert main(["plot", str(files / "text.mcap")]) == 2
    assert "not an MCAP recording" in capsys.readouterr().err
    assert main(["export", str(files / "empty.mcap"), "--csv", str(files / "o.csv")]) == 2
    assert "no /cdr_rt/state messages" in capsys.readouterr().err


def test_key_hints():
    known = config_keys({"controller": {"gains": {"kp": [1, 2], "ki": 3}}, "robot": {"joints": [{"name": "a"}]}})
    assert "controller.gains.kp.1" in known and "robot.joints.0.name" in known
    assert key_hint("kp", known) == " (did you mean controller.gains.kp?)"
    assert key_hint("controller.gains.kpp", known) == " (did you mean controller.gains.kp?)"
    assert key_hint("zzz", known) == ""


def test_a_real_process_exits_with_one_line_and_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "cdr_rt", "compare", str(tmp_path / "missing.yaml")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and p.stderr.startswith("error: ") and "Traceback" not in p.stderr


def test_an_internal_error_is_one_line_too(monkeypatch, capsys):
    def bug(args):
        raise KeyError("bug")
    monkeypatch.setattr(C, "check", bug)          # register() binds the handler when main() builds the parser
    monkeypatch.delenv("CDR_RT_TRACEBACK", raising=False)
    assert main(["check", CASE]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: unexpected KeyError") and err.count("\n") == 1
    monkeypatch.setenv("CDR_RT_TRACEBACK", "1")
    with pytest.raises(KeyError):
        main(["check", CASE])


# ------------------------------------------------------------------ the daemon's clients

@pytest.fixture
def fake_daemon(tmp_path):
    """The daemon's own control-socket server, answering with what a test sets."""
    replies = {}
    sock = str(tmp_path / "d.sock")
    srv = ControlServer(sock, lambda req: replies[req["cmd"]](req) if callable(replies[req["cmd"]])
                        else replies[req["cmd"]]).start()
    yield sock, replies
    srv.close()


@pytest.mark.parametrize("cmd,reply,said", [
    ("stop", {"ok": True, "result": "stopping"}, "stop: stopping"),
    ("reset-fault", {"ok": True, "result": "reset, drives enabled"}, "reset-fault: reset, drives enabled"),
])
def test_client_says_which_daemon_it_reached(fake_daemon, capsys, cmd, reply, said):
    sock, replies = fake_daemon
    replies[cmd] = {**reply, "daemon": IDENTITY}
    assert main([cmd, "--socket", sock]) == 0
    out = capsys.readouterr().out
    assert "daemon pid 4242, robot paper-2dof, run file /etc/cdr-rt/run.yaml, socket /run/cdr-rt/cdr-rt.sock" in out
    assert said in out
    replies[cmd] = reply
    assert main([cmd, "--socket", sock]) == 0
    assert f"daemon identity not reported on {sock}" in capsys.readouterr().out


def test_swap_reply_and_refusal(fake_daemon, capsys):
    sock, replies = fake_daemon
    replies["swap"] = lambda req: {"ok": True, "controller": "pid", "cycle": 1234, "file": req["file"],
                                   "daemon": IDENTITY}
    assert main(["swap", PID, "--socket", sock]) == 0
    out = capsys.readouterr().out
    assert "daemon pid 4242" in out and f"swapped to pid from {PID} at cycle 1234" in out
    replies["swap"] = {"ok": False, "error": "not swapped (the loop is faulted or not running)", "daemon": IDENTITY}
    assert main(["swap", PID, "--socket", sock]) == 1
    cap = capsys.readouterr()
    assert "daemon pid 4242" in cap.out
    assert cap.err == "error: swap refused by the daemon: not swapped (the loop is faulted or not running)\n"


def test_status_readable_and_raw(fake_daemon, capsys):
    sock, replies = fake_daemon
    replies["status"] = {**RECORDED_STATUS, "daemon": IDENTITY}
    assert main(["status", "--socket", sock]) == 0
    assert capsys.readouterr().out.rstrip("\n") == format_status(replies["status"], sock)
    assert main(["status", "--socket", sock, "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == replies["status"]


# ------------------------------------------------------------------ status as text

def test_status_summary_of_a_recorded_reply():
    text = format_status({**RECORDED_STATUS, "daemon": IDENTITY})
    lines = text.splitlines()
    assert lines[0] == ("daemon pid 4242, robot paper-2dof, run file /etc/cdr-rt/run.yaml, "
                        "socket /run/cdr-rt/cdr-rt.sock")
    assert lines[1] == "state:   faulted, controller pid_nftsm, t = 1.17 s (cycle 1171), 0 swaps"
    assert lines[2] == ("fault:   velocity_limit on joint elbow at t = 0.274 s, cycle 274: "
                        "velocity 759.5 deg/s above 720.0 deg/s")
    row = {line.split("  ")[1].strip(): line.split()[-2:] for line in lines[4:] if line.startswith("  ")}
    assert row["tracking error RMS [deg]"] == ["0.3019", "1.4952"]      # deg, to 0.1 millidegree
    assert row["position [deg]"] == ["0.47", "11.21"]
    assert row["torque clamped [cycles]"] == ["0", "2"]
    loop = next(line for line in lines if line.startswith("loop:"))
    assert "101 overruns" in loop and "wake-up late p99 7.586 ms, max 12.170 ms" in loop
    assert f"bus sim0: received 437, foreign 0{FOREIGN}, rejected 0, send errors 0" in lines


def test_status_summary_shows_what_the_bus_supervisor_measures():
    st = {**RECORDED_STATUS, "monitors": {
        "BusLoad": {"sim0": {"frames_per_s": 4010.0, "load": 0.5149, "admitted_load": 0.515, "limit": 0.8}},
        "BusErrors": {"sim0": {"error_frames": 3, "state": "error-passive", "bus_offs": 1}}}}
    lines = format_status(st).splitlines()
    i = lines.index(f"bus sim0: received 437, foreign 0{FOREIGN}, rejected 0, send errors 0")
    assert lines[i + 1] == ("  load 51.5 % measured (4010 frames/s), admitted 51.5 %; error-passive, 3 error frames, "
                            "1 bus-offs")


def test_status_summary_running_and_sparse():
    running = {**RECORDED_STATUS, "state": "running", "fault": None, "joints": ["shoulder", "elbow"],
               "setpoint": {"some": "future field"}}
    text = format_status(running)
    assert "fault:   none" in text and "shoulder" in text and "future field" not in text
    assert "daemon identity not reported" in text
    sparse = format_status({"state": "running"})
    assert sparse.splitlines()[1:] == ["state:   running", "fault:   none"]


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                       max_size=4), max_leaves=20)


@settings(max_examples=examples(100), deadline=None)
@given(st.data())
def test_status_summary_never_fails_on_odd_replies(data):
    """Fields come and go as the daemon grows: any of them missing, extra or of another type."""
    st_ = copy.deepcopy(RECORDED_STATUS)
    for key in data.draw(st.lists(st.sampled_from(sorted(st_)), max_size=6)):
        if data.draw(st.booleans()):
            st_.pop(key, None)
        else:
            st_[key] = data.draw(json_values)
    st_.update(data.draw(st.dictionaries(st.text(max_size=6), json_values, max_size=3)))
    text = format_status(st_)
    assert isinstance(text, str) and text.startswith("daemon")
    assert isinstance(identity(data.draw(st.dictionaries(st.text(max_size=6), json_values, max_size=3))), str)


# ------------------------------------------------------------------ progress bars

class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_shows_on_a_terminal_only():
    pipe, tty, hushed = io.StringIO(), _Tty(), _Tty()
    assert list(progress(range(3), desc="work", file=pipe)) == [0, 1, 2]
    assert list(progress(range(3), desc="work", file=tty)) == [0, 1, 2]
    assert list(progress(range(3), desc="work", file=hushed, quiet=True)) == [0, 1, 2]
    assert pipe.getvalue() == "" and hushed.getvalue() == ""
    assert "work" in tty.getvalue() and "3/3" in tty.getvalue()


def test_progress_honours_tqdm_disable():
    """tqdm reads its TQDM_* settings when it is imported: a fresh process."""
    code = ("import io, sys; from cdr_rt.study.progress import progress\n"
            "class T(io.StringIO):\n    def isatty(self): return True\n"
            "f = T(); list(progress(range(3), desc='work', file=f)); sys.stdout.write(repr(f.getvalue()))")
    out = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ, **env}).stdout for env in ({"TQDM_DISABLE": "1"}, {})]
    assert out[0] == "''" and "3/3" in out[1]


# ------------------------------------------------------------------ recordings

@pytest.fixture
def recording(tmp_path):
    """A small recording made by the daemon's own Recorder: 1.5 s of two joints, one fault at 1.2 s."""

    ring = Ring(2, 4096)
    cfg = {"controller": {"type": "pid_nftsm"}, "robot": {"joints": [{"name": "shoulder"}, {"name": "elbow"}]}}
    rec = Recorder(tmp_path / "r.mcap", ring, config=cfg)
    ix = ring.index
    for k in range(1500):
        row = ring.row()
        row[:] = 0.0
        t = k * 0.001
        row[ix["t"]], row[ix["cycle"]] = t, k
        for j in range(2):
            row[ix[f"q{j}"]], row[ix[f"ref{j}"]] = np.sin(t), np.sin(t) + 1e-4
            row[ix[f"tau{j}"]] = -700.0 if k < 3 else np.cos(t)
        ring.commit()
    rec.drain()
    rec.event("fault", "tracking_error", {"time": 1.2}, fault=True)
    rec.close()
    return tmp_path / "r.mcap"


def test_plot_a_recording_in_each_format(recording, tmp_path, capsys):
    assert main(["plot", str(recording), "--format", "svg"]) == 0
    svg = recording.with_suffix(".svg").read_text()
    assert ">(a) shoulder: tracking<" in svg and ">(c) elbow: torque<" in svg     # joint names from the recording
    assert "off scale for t &lt; 0.5 s: min -700" in svg
    assert "proposed (pid_nftsm)" in svg and "1500 cycles" in svg
    assert main(["plot", str(recording), "--out", str(tmp_path / "p.pdf")]) == 0
    assert (tmp_path / "p.pdf").read_bytes()[:5] == b"%PDF-"
    assert f"wrote {tmp_path / 'p.pdf'}" in capsys.readouterr().out


def test_export_a_recording(recording, tmp_path):
    out = tmp_path / "r.csv"
    assert main(["export", str(recording), "--csv", str(out)]) == 0
    rows = out.read_text().splitlines()
    head = rows[0].split(",")
    assert len(rows) == 1501 and head[:4] == ["t_s", "cycle", "shoulder_q_deg", "elbow_q_deg"] and len(head) == 20
    assert "elbow_tau_Nm" in head and "shoulder_qd_deg_s" in head
    first = dict(zip(head, rows[1].split(",")))
    assert float(first["shoulder_q_deg"]) == 0.0
    assert float(first["shoulder_ref_deg"]) == pytest.approx(np.degrees(1e-4))      # rad in, degrees out
