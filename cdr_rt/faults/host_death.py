"""Real time, three processes: the controller process dies (SIGSTOP, SIGKILL) mid-motion; the drives'
own timeouts must stop them, and fresh daemons must bring them up without a jump."""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from cdr_rt.config import load_run
from cdr_rt.faults.procs import Daemon, Served, SocketcandSpy, free_port, wait_for
from cdr_rt.faults.spy import TorqueSpy
from cdr_rt.protocols import protocol as bundle
from cdr_rt.service.paths import config
from drivers import make_driver
from drivers.watchdogs import drive_timeouts

T = 0.001


def _merge(into: dict, extra: Mapping) -> None:
    for k, v in extra.items():
        if isinstance(v, Mapping):
            _merge(into.setdefault(k, {}), v)
        else:
            into[k] = v


def host_death_runs(protocol: str, tmp: Path, port: int) -> tuple[Path, Any]:
    """The server's run file, and a maker of the daemon's: the shipped robot over socketcand (every
    drive with a drive-side timeout: the bundle's fault_table_driver), PID (robust on a loaded wall
    clock), the feedback watchdog's slack for a path across two processes (as run_bus_vanish)."""

    robot = yaml.safe_load(bundle(protocol).robot_file().read_text())
    for j in robot["joints"]:
        _merge(j["driver"], bundle(protocol).fault_table_driver)
    controller = str(config("controllers", "pid.yaml"))
    case1 = str(config("cases", "case1.yaml"))
    server = tmp / "serve.yaml"
    # case 1's initial state, without its disturbance: a joint nothing holds (MIT's timeout leaves it limp)
    # comes to rest hanging, instead of swinging on for ever under the sine
    served_case = {**yaml.safe_load((config("cases", "case1.yaml")).read_text()), "disturbance": {"amplitude": 0.0}}
    server.write_text(yaml.safe_dump({"robot": robot, "controller": controller, "case": served_case,
                                      "loop": {"period": 0.001, "clock": "realtime"}}))
    daemon_robot = json.loads(json.dumps(robot))
    for b in daemon_robot["buses"].values():
        b.update(interface="socketcand", options={"host": "127.0.0.1", "port": port, "tcp_tune": True})

    def daemon_run(name: str, hold_deg: list[float] | None = None) -> tuple[Path, Path]:
        """hold_deg: hold there for 1.5 s, then a smooth 10 deg step (a fresh daemon starting where the
        drives stopped); None: case 1 from its start."""
        if hold_deg is None:
            case: Any = case1
        else:
            case = {"name": "hold-then-step", "reference": {
                "type": "step", "offset_deg": [round(q, 4) for q in hold_deg], "amplitude_deg": 10.0,
                "step_time": 1.5, "prefilter": {"type": "crit3", "bandwidth_hz": 2.0}}}
        sock = tmp / f"{name}.sock"
        run = tmp / f"{name}.yaml"
        run.write_text(yaml.safe_dump({"robot": daemon_robot, "controller": controller, "case": case,
                                       "loop": {"period": 0.001, "clock": "realtime"},
                                       "safety": {"reaction": "disable", "feedback_timeout_cycles": 30},
                                       "daemon": {"socket": str(sock)}}))
        return run, sock

    return server, daemon_run



class _HostDeath:
    """One protocol's run: the served drives, what they report, the daemons started on them."""

    def __init__(self, served: Served, n: int, tmp: Path, daemon_run):
        self.served, self.n, self.tmp, self.daemon_run = served, n, tmp, daemon_run
        self.daemons: list[Daemon] = []

    def daemon(self, name: str, hold_deg: list[float] | None = None) -> Daemon:
        run, sock = self.daemon_run(name, hold_deg)
        d = Daemon(run, sock, self.tmp / f"{name}.log")
        self.daemons.append(d)
        return d

    def every_joint(self, mark: int, kind: str):
        got = self.served.first_per_joint(mark, kind, self.n)
        return got if all(got) else None

    def to_safe(self, mark: int, t0: float, what: str) -> dict[str, Any]:
        got = wait_for(lambda: self.every_joint(mark, "safe"), 5.0, f"every drive's safe state after {what}")
        return {"to_safe_s": [e["monotonic"] - t0 for e in got], "since_last_rx_s": [e["since_last_rx_s"] for e in got],
                "states": [e["state"] for e in got]}

    def first_second(self, mark: int, d: Daemon) -> dict[str, Any]:
        wins = wait_for(lambda: self.every_joint(mark, "enabled_window"), 60.0,
                        f"a second of motion after the fresh daemon enabled (log: {d.log_path})", alive=d.proc)
        return {"max_displacement_deg": [w["max_displacement_deg"] for w in wins],
                "max_step_deg": [w["max_step_deg"] for w in wins], "max_torque": [w["max_torque"] for w in wins]}

    def rest(self, t_signal: float, q0: list[float], got: dict[str, Any]) -> list[float]:
        """Wait until the links are at rest (on their brakes, or, where a drive's safe state leaves
        the joint limp, hanging); record how far they went from q0 since the signal."""
        t0 = time.monotonic()
        seen: list[list[float]] = []
        while True:
            time.sleep(0.05)
            q = self.served.q()
            seen = (seen + [q])[-10:]
            if len(seen) == 10 and all(max(c) - min(c) < 0.1 for c in zip(*seen, strict=True)):
                break
            if time.monotonic() - t0 > 20.0:
                raise TimeoutError("the links did not come to rest within 20 s")
        got["moved_after_deg"] = self.served.moved(t_signal, q0)
        got["rest_after_s"] = time.monotonic() - t_signal
        return q

    def sigstop(self) -> tuple[dict[str, Any], float, list[float]]:
        """1. SIGSTOP mid-motion: the drives' safe state; after SIGCONT a latched fault, no torque again."""
        served = self.served
        d = self.daemon("frozen")
        d.wait_cycles(1000, 60.0)
        mark = len(served.events)
        q_stop = served.q()
        t_stop = time.monotonic()
        os.kill(d.proc.pid, signal.SIGSTOP)
        stop = self.to_safe(mark, t_stop, "SIGSTOP")
        time.sleep(0.2)
        mark = len(served.events)
        t_cont = time.monotonic()
        os.kill(d.proc.pid, signal.SIGCONT)
        st = wait_for(lambda: _latched(d), 10.0, "a latched fault in the daemon after SIGCONT", alive=d.proc)
        stop["latched_s"] = time.monotonic() - t_cont
        stop["fault"] = st["fault"]["cause"]
        stop["fault_detail"] = st["fault"]["detail"]
        time.sleep(0.5)                          # an observation window: nothing may start again
        stop["reenabled"] = []
        for e in served.since(mark, "enabled"):
            back = [s_["monotonic"] for s_ in served.since(mark, "safe") if s_["index"] == e["index"]
                    and s_["monotonic"] >= e["monotonic"]]
            stop["reenabled"].append({"joint": e["joint"], "after_s": e["monotonic"] - t_cont,
                                      "for_s": (min(back) - e["monotonic"]) if back else None})
        d.close()
        return stop, t_stop, q_stop

    def fresh_then_sigkill(self, hold_deg: list[float], out: dict[str, Any]) -> tuple[float, list[float]]:
        """2. A fresh daemon from the drives' safe state; SIGKILL it mid-motion."""
        mark = len(self.served.events)
        d = self.daemon("fresh", hold_deg)
        out["fresh_after_sigstop"] = self.first_second(mark, d)
        d.wait_cycles(1800, 60.0)               # 0.3 s into its step: moving
        mark = len(self.served.events)
        q_kill = self.served.q()
        t_kill = time.monotonic()
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)
        out["sigkill"] = self.to_safe(mark, t_kill, "SIGKILL")
        return t_kill, q_kill

    def after_kill(self, hold_deg: list[float], out: dict[str, Any]) -> None:
        """3. Another fresh daemon after the kill, without a jump."""
        mark = len(self.served.events)
        d = self.daemon("after-kill", hold_deg)
        out["fresh_after_sigkill"] = self.first_second(mark, d)
        out["fresh_fault"] = (d.status() or {}).get("fault")
        d.close()


def _latched(d: Daemon):
    st = d.status()
    return st if st and st.get("fault") else None


def run_host_death(protocol: str = "cia402", workdir: str | Path | None = None) -> dict[str, Any]:
    """Real time, three processes: `cdr-sim serve --watch`, the daemon (`cdr-rt run` over socketcand),
    and this one (a socketcand spy on every torque frame, the control socket, the watch lines).

    1. SIGSTOP the daemon mid-motion: every drive must reach its safe state on its drive-side
       timeout (measured from the signal, and from the last frame the drive heard); after SIGCONT
       the daemon latches a fault and no drive produces torque again.
    2. A fresh daemon brings the drives up from there (the largest joint step and displacement
       in its first second), moves, and is SIGKILLed mid-motion: the drives' safe state again.
    3. Another fresh daemon comes up after the kill, without a jump.
    """
    tmp_ctx = tempfile.TemporaryDirectory(prefix="cdr-host-death-") if workdir is None else None
    tmp = Path(tmp_ctx.name) if tmp_ctx is not None else Path(str(workdir))
    tmp.mkdir(parents=True, exist_ok=True)
    port = free_port()
    server_run, daemon_run = host_death_runs(protocol, tmp, port)
    robot = load_run(server_run).robot
    timeouts = [t_.seconds for t_ in drive_timeouts(robot, T)]
    spy = TorqueSpy([make_driver(j, T) for j in robot.joints], [j.limits.torque for j in robot.joints])
    out: dict[str, Any] = {"protocol": protocol, "drive_timeouts_s": timeouts, "workdir": str(tmp)}
    served = Served(server_run, port, tmp / "serve.log")
    watcher = None
    run = _HostDeath(served, robot.n_joints, tmp, daemon_run)
    try:
        watcher = SocketcandSpy(robot.buses[next(iter(robot.buses))].channel, port, spy)
        stop, t_stop, q_stop = run.sigstop()
        out["sigstop"] = stop
        t_kill, q_kill = run.fresh_then_sigkill(run.rest(t_stop, q_stop, stop), out)
        run.after_kill(run.rest(t_kill, q_kill, out["sigkill"]), out)
    finally:
        for d in run.daemons:
            d.close()
        if watcher is not None:
            watcher.close()
        served.close()
        # what the drives did, for a look afterwards (with a workdir)
        (tmp / "watch.jsonl").write_text("".join(json.dumps(e) + "\n" for e in served.events + served.states))
        out.update(spy.summary())
        if tmp_ctx is not None:
            tmp_ctx.cleanup()
    return out
