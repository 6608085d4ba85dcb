"""`cdr-rt run` (the daemon) and its clients: `status`, `swap`, `reset-fault`, `stop`.

`run` registers the daemon's extensions: the `setpoint` and `trajectory` commands
(cdr_rt.reference.setpoints), the live view (cdr_rt.service.live, `--live` or the run file's `live:`), the CAN
traffic log (cdr_rt.service.canlog, `--can-log`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from cdr_rt.cli.common import (
    CliError,
    add_command,
    expect_kind,
    load_run_file,
    output_file,
    positive,
)
from cdr_rt.cli.status import format_status, identity
from cdr_rt.reference.setpoints import SetpointCommands
from cdr_rt.service import catalog, paths
from cdr_rt.service.canlog import CanLog, check_path
from cdr_rt.service.daemon import Daemon, default_socket_path, queue_logging, request
from cdr_rt.service.live import LiveUnavailable, LiveView

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def run(args: argparse.Namespace) -> int:
    path = args.config or str(paths.config("runs", "default.yaml"))
    output_file(args.record)
    output_file(args.json)
    output_file(args.can_log)
    if args.can_log:
        try:
            check_path(args.can_log)
        except ValueError as exc:
            raise CliError(f"--can-log {exc}") from None
    cfg = load_run_file(path)               # a ConfigError becomes main()'s error lines, exit 2
    daemon = Daemon(path, cfg, duration=args.duration, record=args.record, summary=args.json)
    SetpointCommands(cfg).install(daemon)
    live = None
    if args.live or args.live_port is not None or cfg.live.enabled:
        port = cfg.live.port if args.live_port is None else args.live_port
        try:
            live = LiveView(cfg.n_joints, [j.name for j in cfg.robot.joints], port, cfg.live.rate_hz, cfg.robot.name,
                            commands=lambda req: daemon.handle(req) if daemon.loop is not None else
                            {"ok": False, "error": "the daemon is still starting"})
        except LiveUnavailable as exc:
            raise CliError(str(exc), 1) from None

        def bind_live(d: Daemon) -> LiveView:
            assert d.loop is not None           # sinks are made after the launch
            return live.bind(d.loop.ring)
        daemon.sink_factories.append(bind_live)
        daemon.outputs["live"] = live.url
        print(f"cdr-rt: live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket; layout "
              f"{paths.config('foxglove', 'cdr-rt.json')})", file=sys.stderr, flush=True)
    if args.can_log:
        canlog = CanLog(args.can_log, lockstep=cfg.loop.clock == "lockstep")

        def start_log(d: Daemon) -> None:
            assert d.loop is not None           # startup hooks run after the launch
            canlog.open()
            canlog.attach(d.loop.buses)
        daemon.startup_hooks.append(start_log)
        daemon.outputs["can log"] = str(args.can_log)
        daemon.shutdown_hooks.append(lambda d: canlog.close())
    listener = queue_logging(args.log_level.upper())
    try:
        code = daemon.main()
    finally:
        listener.stop()
        if live is not None:
            live.close()          # (the daemon closed it already, unless it failed before the launch)
    if daemon.final_line:         # the last line, after every log record: what the exit code says
        print(daemon.final_line, file=sys.stderr, flush=True)
    return code


def _ask(args: argparse.Namespace, msg: dict) -> tuple[dict, str]:
    sock = args.socket or default_socket_path()
    try:
        reply = request(sock, msg)
    except FileNotFoundError:
        raise CliError(f"no daemon on {sock} (no such socket; is `cdr-rt run` running? --socket picks "
                       f"another)", 1) from None
    except ConnectionRefusedError:
        raise CliError(f"no daemon on {sock} (a stale socket: nothing listens on it)", 1) from None
    except TimeoutError:
        raise CliError(f"the daemon on {sock} did not answer within 5 s", 1) from None
    except ValueError as exc:
        raise CliError(f"the daemon on {sock} sent a reply that is not JSON: {exc}", 1) from None
    except OSError as exc:
        raise CliError(f"cannot reach a daemon on {sock}: {exc.strerror or exc}", 1) from None
    if not isinstance(reply, dict):
        raise CliError(f"the daemon on {sock} sent {reply!r}, not an object", 1)
    return reply, sock


def _result(cmd: str, reply: dict) -> str:
    if cmd == "swap":
        return f"swapped to {reply.get('controller')} from {reply.get('file')} at cycle {reply.get('cycle')}"
    r = reply.get("result")
    return str(r) if r is not None else "done"


def _looks_like_a_path(text: str) -> bool:
    return os.sep in text or text.endswith((".yaml", ".yml")) or Path(text).exists()


def swap_request(target: str, force: bool) -> dict:
    """A file (checked here: exists, is a controller file) or a catalog name (the daemon resolves it)."""
    msg: dict = {"cmd": "swap"}
    if _looks_like_a_path(target):
        msg["file"] = str(expect_kind(target, "controller").resolve())
    else:
        msg["name"] = target
    if force:
        msg["force"] = True
    return msg


def _gone(pid: int) -> bool:
    """The process has exited (or is a zombie its parent has not reaped yet)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:            # alive, another user's
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def wait_exit(reply: dict, sock: str, timeout: float) -> float:
    """After a stop: wait until the daemon's socket is gone and its process has exited; the seconds waited."""
    t0 = time.monotonic()
    pid = (reply.get("daemon") or {}).get("pid")
    while True:
        done = not os.path.exists(sock) and (not isinstance(pid, int) or _gone(pid))
        if done:
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            raise CliError(f"the daemon on {sock} (pid {pid}) has not exited {timeout:g} s after the stop", 1)
        time.sleep(0.05)


def client(cmd: str):
    def go(args: argparse.Namespace) -> int:
        msg: dict = {"cmd": cmd}
        if cmd == "swap":
            msg = swap_request(args.controller, args.force)
        box = output_file(getattr(args, "black_box", None))
        if box is not None:
            msg["black_box"] = "full"
        reply, sock = _ask(args, msg)
        if box is not None:
            boxes = reply.pop("black_boxes", [])
            box.write_text(json.dumps(boxes, indent=1))
            print(f"black box: {len(boxes)} fault window(s), every cycle, written to {box}", file=sys.stderr)
        if args.json:
            print(json.dumps(reply, indent=1))
        elif cmd == "status" and reply.get("ok", True):
            print(format_status(reply, sock))
        else:
            print(identity(reply, sock))
            if reply.get("ok"):
                print(f"{cmd}: {_result(cmd, reply)}")
        if not reply.get("ok"):
            raise CliError(f"{cmd} refused by the daemon: {reply.get('error', 'no reason given')}", 1)
        if cmd == "stop" and args.wait is not None:
            waited = wait_exit(reply, sock, args.wait)
            if not args.json:
                print(f"stop: the daemon exited ({waited:.2f} s after the request)")
        return 0
    return go


def format_controllers(reply: dict, local: bool) -> str:
    """The catalog as a table: name, purpose, law, joints, source, what it is; the running one starred."""
    entries = reply.get("controllers") or []
    running = reply.get("running") or {}
    run_file = running.get("file")
    lines = []
    if local:
        lines.append("no daemon running: the controllers on this machine (whether each fits a robot is checked "
                     "against the running daemon's robot)")
    else:
        lines.append(f"running: {running.get('type')} from {run_file or 'the run file (inline)'}"
                     + (f" (purpose {running['purpose']})" if running.get("purpose") else "")
                     + f"; robot joints: {', '.join(reply.get('joints') or [])}")
    rows = [("", "name", "purpose", "law", "joints", "source", "what it is")]
    for e in entries:
        mark = "*" if run_file and e.get("path") == run_file else ""
        what = e.get("description") or ""
        if e.get("shadowed_by"):
            what = f"(shadowed by {e['shadowed_by']}) " + what
        if e.get("problem"):
            what = f"(cannot run here: {e['problem']}) " + what
        rows.append((mark, str(e.get("name")), e.get("purpose") or "unstated", str(e.get("type") or "-"),
                     "any" if e.get("joints") is None else str(e["joints"]), str(e.get("source")), what))
    widths = [max(len(r[i]) for r in rows) for i in range(6)]
    for r in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r[:6], widths)) + "  " + r[6])
    lines.append("swap by name: cdr-rt swap NAME (a study controller needs --force); folders searched: "
                 + ", ".join(reply.get("search") or []))
    return "\n".join(line.rstrip() for line in lines)


def controllers(args: argparse.Namespace) -> int:
    extra = list(args.dir or [])
    for d in extra:
        if not Path(d).is_dir():
            raise CliError(f"--dir {d}: no such folder")
    sock = args.socket or default_socket_path()
    reply: dict | None = None
    if not extra and os.path.exists(sock):
        try:
            reply, sock = _ask(args, {"cmd": "controllers"})
        except CliError:
            reply = None
        if reply is not None and not reply.get("ok"):     # a daemon of an older version: list locally
            reply = None
    local = reply is None
    if reply is None:
        entries = catalog.catalog(extra)
        reply = {"ok": True, "controllers": [e.as_dict() for e in entries], "running": None,
                 "search": [str(d) for d in catalog.search_dirs(extra)]}
    if args.json:
        print(json.dumps(reply, indent=1))
    else:
        if not local:
            print(identity(reply, sock))
        print(format_controllers(reply, local))
    return 0


def port_number(text: str) -> int:
    """argparse type: a TCP port, 0-65535 (0: any free one)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be in [0, 65535], got {v}")
    return v


def register(sub) -> None:
    p = add_command(sub, "run", run, "run the daemon (default: the paper robot simulated in real time, case 1)",
                    "Run the control daemon on a run file until Ctrl-C, SIGTERM, `cdr-rt stop` or --duration.")
    p.add_argument("config", nargs="?", metavar="RUN.yaml",
                   help="run file (default: the shipped runs/default.yaml, see `cdr-rt check`)")
    p.add_argument("--duration", type=positive(float), default=None, metavar="S",
                   help="stop after this many seconds of loop time (default: run until stopped)")
    p.add_argument("--record", default=None, metavar="FILE.mcap", help="write an MCAP recording (opens in Foxglove)")
    p.add_argument("--json", default=None, metavar="SUMMARY.json",
                   help="write a summary at exit (tracking, loop statistics, faults)")
    p.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS, help="log level")
    p.add_argument("--live", action="store_true",
                   help="serve the live view (Foxglove WebSocket on 127.0.0.1; the `live` extra), as `live: "
                        "{enabled: true}` in the run file does")
    p.add_argument("--live-port", type=port_number, default=None, metavar="PORT",
                   help="port of the live view (implies --live; default: the run file's live.port, 8765)")
    p.add_argument("--can-log", default=None, metavar="FILE.asc|.blf|.log",
                   help="log every CAN frame in and out (python-can's writers; read back with can.LogReader)")

    def socket_arg(p):
        p.add_argument("--socket", default=None, metavar="PATH",
                       help="the daemon's control socket (default: $XDG_RUNTIME_DIR/cdr-rt.sock, else "
                            "/run/cdr-rt/cdr-rt.sock)")
        p.add_argument("--json", action="store_true", help="print the daemon's raw reply as JSON")

    p = add_command(sub, "status", client("status"), "the running daemon's status (readable; --json for all)")
    p.add_argument("--black-box", default=None, metavar="FILE.json",
                   help="write every fault's black box (each cycle of the seconds before it: wake delay, cycle "
                        "time, feedback age per joint, frames per bus, torque) to FILE")
    socket_arg(p)
    p = add_command(sub, "controllers", controllers,
                    "the controllers you can run: shipped and your own, what each is for, which is running",
                    "List the controller files by name (the shipped configs/controllers and yours: "
                    "$CDR_RT_CONTROLLERS, ~/.config/cdr-rt/controllers, the running run's controller folder), each "
                    "file's purpose (robot or study), law and joint count, and which one the running daemon runs.")
    p.add_argument("--dir", action="append", default=None, metavar="DIR",
                   help="also list the controller files in DIR (repeatable; lists locally, without asking the daemon)")
    socket_arg(p)
    p = add_command(sub, "swap", client("swap"), "swap the running controller for another, by name or file (bumpless)")
    p.add_argument("controller", metavar="NAME|CONTROLLER.yaml",
                   help="a name from `cdr-rt controllers` (e.g. tde_pd_robot) or a controller file; validated before "
                        "the swap")
    p.add_argument("--force", action="store_true",
                   help="swap to a `purpose: study` controller (the paper's ideal sensor) on the running robot anyway")
    socket_arg(p)
    p = add_command(sub, "reset-fault", client("reset-fault"), "reset a latched fault (motion resumes)")
    socket_arg(p)
    p = add_command(sub, "stop", client("stop"), "stop the daemon safely (drives to their safe state)")
    p.add_argument("--wait", type=positive(float), nargs="?", const=30.0, default=None, metavar="S",
                   help="return only once the daemon has exited (its drives safe, recording closed), up to S "
                        "seconds (30 without S)")
    socket_arg(p)

