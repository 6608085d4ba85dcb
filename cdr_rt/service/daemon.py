"""The daemon on the robot PC: lifecycle, signals, control socket, sd_notify, recording.

Threads: the control thread runs the loop and nothing else; the main thread handles
signals, the status line and systemd; one thread serves the control socket; one drains
the telemetry ring into the recording. None of them touches a drive except through
requests the control thread executes at a cycle boundary.
"""

from __future__ import annotations

import json
import logging
import logging.handlers
import os
import queue
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Any, cast

import numpy as np

from cdr_rt.config import RunConfig, load_run, load_section, run_to_plain, to_plain
from cdr_rt.rt.loop import ControlLoop
from cdr_rt.rt.requests import Request
from cdr_rt.rt.telemetry import TelemetryDrain
from cdr_rt.schema import ConfigError
from cdr_rt.service import catalog
from cdr_rt.service.launch import Launched, StartupError, launch
from cdr_rt.service.recording import Recorder
from drivers.session import BringupError

log = logging.getLogger(__name__)


SOCKETCAND_LOGGER = "can.interfaces.socketcand.socketcand"

# `cdr-rt run`'s exit codes (docs/cli.md): 2 is a bad configuration or argument (cdr_rt.cli)
EXIT_OK = 0             # ran to its end (duration, `cdr-rt stop`, SIGTERM/SIGINT) with no fault latched
EXIT_FAILED = 1         # could not start (socket, bus, bring-up) or the control thread died
EXIT_FAULTED = 3        # ended with a fault latched: the robot was left in the fault's safe state


class RoutineSocketcandReads(logging.Filter):
    """python-can's socketcand client logs a WARNING whenever a TCP read ends inside a frame's text
    ("Got incomplete message => waiting for more data") and then reads the rest: that is TCP
    framing, not a fault, and at 1 kHz it buried every other line of a run's log. Such records
    pass only when DEBUG is on; they are counted either way."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage().startswith("Got incomplete message"):
            self.count += 1
            return logging.getLogger().isEnabledFor(logging.DEBUG)
        return True


def quiet_routine_reads() -> RoutineSocketcandReads:
    """Install (once) the filter on python-can's socketcand logger; returns it."""
    lg = logging.getLogger(SOCKETCAND_LOGGER)
    for f in lg.filters:
        if isinstance(f, RoutineSocketcandReads):
            return f
    f = RoutineSocketcandReads()
    lg.addFilter(f)
    return f


def queue_logging(level: str = "WARNING"):
    """Log records go through a queue to a writer thread: the control thread never blocks on a
    full pipe, a slow terminal or journald backpressure because it logged an overrun."""

    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    listener = logging.handlers.QueueListener(q, handler, respect_handler_level=False)
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(q)]
    root.setLevel(level)
    quiet_routine_reads()
    listener.start()
    return listener


def default_socket_path() -> str:
    base = os.environ.get("XDG_RUNTIME_DIR") or "/run/cdr-rt"
    return str(Path(base) / "cdr-rt.sock")


# ------------------------------------------------------------------ systemd

class Notifier:
    """sd_notify datagrams to $NOTIFY_SOCKET; without it, nothing."""

    def __init__(self, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        self.addr = env.get("NOTIFY_SOCKET")
        usec = env.get("WATCHDOG_USEC")
        self.watchdog_interval = int(usec) / 2e6 if usec and usec.isdigit() else None
        self.sock = None
        if self.addr:
            if self.addr.startswith("@"):
                self.addr = "\0" + self.addr[1:]
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self.sock.setblocking(False)    # a full receiver queue must never stall the daemon
        self.dropped = 0

    def notify(self, *lines: str) -> None:
        if self.sock is None or self.addr is None:     # (the socket exists only with an address)
            return
        try:
            self.sock.sendto("\n".join(lines).encode(), self.addr)
        except BlockingIOError:
            self.dropped += 1
        except OSError as exc:  # systemd gone: nothing to tell
            log.debug("sd_notify: %s", exc)


# ------------------------------------------------------------------ control socket

class AlreadyRunning(RuntimeError):
    pass


class ControlServer:
    """Line-delimited JSON over a Unix socket (mode 0600); bounded lines; unknown commands refused."""

    def __init__(self, path: str, handler, max_message: int = 65536):
        self.path = path
        self.handler = handler
        self.max = max_message
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        if os.path.exists(path):
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(path)
            except OSError:
                os.unlink(path)         # a stale socket of a daemon that died
            else:
                probe.close()
                raise AlreadyRunning(f"another cdr-rt daemon is running on {path}")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self.sock.bind(path)
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        self.sock.listen(8)
        self.sock.setblocking(False)
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.sock, selectors.EVENT_READ)
        self._bufs: dict[socket.socket, bytes] = {}
        self._stop = threading.Event()
        self.refused = 0
        self.thread = threading.Thread(target=self._serve, name="control-socket", daemon=True)

    def start(self) -> ControlServer:
        self.thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            for key, _ in self.sel.select(timeout=0.2):
                if key.fileobj is self.sock:
                    try:
                        conn, _ = self.sock.accept()
                    except OSError:
                        continue
                    conn.setblocking(False)
                    self._bufs[conn] = b""
                    self.sel.register(conn, selectors.EVENT_READ)
                else:
                    self._read(cast(socket.socket, key.fileobj))

    def _read(self, conn: socket.socket) -> None:
        try:
            chunk = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._close(conn)
            return
        buf = self._bufs[conn] + chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            self._reply(conn, self._handle(line))
        if len(buf) > self.max:
            self.refused += 1
            self._reply(conn, {"ok": False, "error": f"message longer than {self.max} bytes"})
            self._close(conn)
            return
        self._bufs[conn] = buf

    def _handle(self, line: bytes) -> dict:
        if len(line) > self.max:
            self.refused += 1
            return {"ok": False, "error": f"message longer than {self.max} bytes"}
        try:
            req = json.loads(line)
        except (ValueError, UnicodeDecodeError) as exc:
            self.refused += 1
            return {"ok": False, "error": f"not JSON: {exc}"}
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            self.refused += 1
            return {"ok": False, "error": 'expected an object like {"cmd": "status"}'}
        try:
            return self.handler(req)
        except Exception as exc:  # never let a request take the daemon down
            log.exception("control request %r", req.get("cmd"))
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def _reply(self, conn: socket.socket, msg: dict) -> None:
        try:
            conn.setblocking(True)
            conn.settimeout(1.0)
            conn.sendall(json.dumps(msg, default=_json_default).encode() + b"\n")
            conn.setblocking(False)
        except OSError:
            self._close(conn)

    def _close(self, conn: socket.socket) -> None:
        try:
            self.sel.unregister(conn)
        except (KeyError, ValueError):
            pass
        self._bufs.pop(conn, None)
        conn.close()

    def close(self) -> None:
        self._stop.set()
        if self.thread.is_alive():          # a daemon that failed to start never started it
            self.thread.join(timeout=2.0)
        for conn in list(self._bufs):
            self._close(conn)
        self.sock.close()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def request(path: str, msg: dict, timeout: float = 5.0) -> dict:
    """Client side: one request, one reply."""
    return request_raw(path, json.dumps(msg).encode() + b"\n", timeout)


def request_raw(path: str, data: bytes, timeout: float = 5.0) -> dict:
    """Send bytes as they are (tests send malformed ones), return the first reply line as JSON."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        s.connect(path)
        s.sendall(data)
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
        return json.loads(buf.split(b"\n", 1)[0])
    finally:
        s.close()


# ------------------------------------------------------------------ the daemon

class Daemon:
    def __init__(self, run_path: str | None, run: RunConfig, duration: float | None = None,
                 record: str | None = None, summary: str | None = None, status_line: bool | None = None,
                 console: Any = None):
        self.run_path = run_path
        self.run = run
        self.duration = duration
        self.record_path = record
        self.summary_path = summary
        self.status_line = sys.stderr.isatty() if status_line is None else status_line
        # the start line and the end summary: on stdout whether or not it is a terminal (None: quiet)
        self.console = sys.stdout if console is None else (console or None)
        # what the start line names beside the robot: live view, CAN log, ... (label -> where)
        self.outputs: dict[str, str] = {}
        src = run.sources.get("controller")
        self.controller_file: str | None = str(Path(src).resolve()) if src and src != "<memory>" else None
        self.gains_set_live: list[str] = []      # gains changed by `gains` requests since the file was loaded
        self.notifier = Notifier()
        self.stop_event = threading.Event()
        self.hup = threading.Event()
        self.launched: Launched | None = None
        self.loop: ControlLoop | None = None
        self.recorder: Recorder | None = None
        self.telemetry: TelemetryDrain | None = None
        # extensions: factories (daemon -> sink) added to the telemetry drain (the live view),
        # and control-socket commands by name (setpoints): name -> handler(daemon, request) -> reply
        self.sink_factories: list[Callable[[Daemon], Any]] = []
        self.commands: dict[str, Callable[[Daemon, dict], dict]] = {}
        # called after the launch, before the control thread starts (e.g. a CAN traffic log tapping
        # the buses), and at the end, after the safe stop (flush and close what they opened)
        self.startup_hooks: list[Callable[[Daemon], None]] = []
        self.shutdown_hooks: list[Callable[[Daemon], None]] = []
        self.server: ControlServer | None = None
        self.control_error: BaseException | None = None
        self.ready = False
        self.swap_log: list[dict] = []
        self._status_snapshot: tuple[float, dict] | None = None
        self._reports: dict[int, dict] = {}      # id(fault) -> its black box, full (built once, off the loop)
        self.final_line = ""                     # the run's verdict, printed last by `cdr-rt run`
        self.events: list[dict] = []             # what the control thread reported (the summary's, the last 1000)
        self.identity: dict = {"pid": os.getpid(), "run_file": run_path, "robot": run.robot.name, "socket": None}

    # -------------------------------------------------------------- requests
    def handle(self, req: dict) -> dict:
        """Every reply says which daemon answered: a client on the default socket may have reached
        another run's daemon than the one its user meant."""
        reply = self._handle(req)
        reply["daemon"] = self.identity
        return reply

    def _handle(self, req: dict) -> dict:
        cmd = req["cmd"]
        loop = self.loop
        if cmd == "status":
            # a snapshot the supervisor refreshes every 0.1 s: a client polling fast costs the
            # process (and so the control thread's share of the GIL) almost nothing
            snap = self._status_snapshot
            if snap is None or time.monotonic() - snap[0] > 0.25:
                self._refresh_status()
                snap = self._status_snapshot
                assert snap is not None
            out = dict(snap[1])
            if req.get("black_box") == "full":      # every cycle of each fault's window
                out["black_boxes"] = [self.black_box_report(i) for i in range(len(self.black_boxes))]
            return out
        if cmd == "swap":
            return self.swap(req.get("file"), name=req.get("name"), force=req.get("force") is True)
        if cmd == "controllers":
            return self.controllers()
        if cmd == "gains":
            return self.gains(req.get("set"))
        if cmd == "reset-fault":
            assert loop is not None       # the control socket serves only once the loop is launched
            return self.reset_fault()
        if cmd == "stop":
            self.stop_event.set()
            return {"ok": True, "result": "stopping"}
        handler = self.commands.get(cmd)
        if handler is not None:
            return handler(self, req)
        known = ", ".join(["status", "swap", "controllers", "gains", "reset-fault", "stop", *self.commands])
        return {"ok": False, "error": f"unknown command {cmd!r}; known: {known}"}

    def reset_fault(self, timeout: float = 10.0) -> dict:
        """The reset runs in the control thread at a cycle boundary; a caller that gives up first
        withdraws it (a cancelled reset never runs), one already running is waited for to its end."""
        loop = self.loop
        assert loop is not None
        fut = loop.call_in_loop(loop.reset_fault)
        try:
            result = fut.result(timeout=timeout)
        except FutureTimeout:
            if fut.cancel():
                return {"ok": False, "applied": False,
                        "error": f"not applied: the control thread did not reach a cycle boundary in {timeout:g} s"}
            try:
                result = fut.result()
            except Exception as exc:
                return {"ok": False, "error": f"reset failed: {exc}"}
        except Exception as exc:
            return {"ok": False, "error": f"reset failed: {exc}"}
        if self.telemetry is not None:
            self.telemetry.event("reset", str(result), {"cycle": loop.k})
        return {"ok": True, "result": result}

    def controller_dirs(self) -> list[str]:
        """The catalog's folders beside the user's and the shipped: the run's own controller folder."""
        return [str(Path(self.controller_file).parent)] if self.controller_file else []

    def controllers(self) -> dict:
        """The catalog for this robot (which files fit its joints) and which one is running."""
        loop = self.loop
        n = loop.n if loop is not None else self.run.n_joints
        entries = catalog.catalog(self.controller_dirs(), n)
        running = {"type": loop.controller_cfg.type if loop else self.run.controller.type,
                   "file": self.controller_file,
                   "purpose": (loop.controller_cfg if loop else self.run.controller).purpose}
        return {"ok": True, "controllers": [e.as_dict() for e in entries], "running": running,
                "joints": [j.name for j in self.run.robot.joints],
                "search": [str(d) for d in catalog.search_dirs(self.controller_dirs())]}

    def gains(self, changes: Any = None) -> dict:
        """The running controller's gains ({"cmd": "gains"}), or a bumpless swap to the same law with some
        changed ({"set": {"kp": [90, 60]}}): validated as a controller file is, refused as a swap is."""
        loop = self.loop
        assert loop is not None
        c = loop.controller_cfg
        current = {k: list(v) if isinstance(v, tuple) else v for k, v in to_plain(c.gains).items()
                   if isinstance(v, (tuple, list)) or (isinstance(v, (int, float)) and not isinstance(v, bool))}
        if changes is None:
            return {"ok": True, "controller": c.type, "gains": current, "set_live": list(self.gains_set_live)}
        if not isinstance(changes, dict) or not changes:
            return {"ok": False, "error": 'gains: "set" must map gain names to values, e.g. {"kp": [90, 60]}'}
        unknown = [k for k in changes if k not in current]
        if unknown:
            return {"ok": False, "error": f"gains: {c.type} has no gain {', '.join(map(repr, unknown))}; its gains: "
                                          f"{', '.join(current)}"}
        plain = {"type": c.type, "gains": {**to_plain(c.gains), **changes}, "estimation": to_plain(c.estimation),
                 "bumpless_time": c.bumpless_time, **({"purpose": c.purpose} if c.purpose else {})}
        label = f"gains {', '.join(changes)} set live"
        try:
            cfg = load_section("controller", f"<{label}>", loop.n, data=plain, lines={})
        except ConfigError as exc:
            msg = "; ".join(str(i) for i in exc.issues)
            log.error("%s refused: %s", label, msg)
            return {"ok": False, "error": msg}
        reply = self.swap(label, cfg=cfg, force=c.purpose == "study")     # (the law already running)
        if reply.get("ok"):
            self.gains_set_live = sorted({*self.gains_set_live, *changes})
        return reply

    def swap(self, path: Any, cfg=None, name: Any = None, force: bool = False) -> dict:
        """Validate off the control thread, switch at a cycle boundary; a rejected file changes nothing,
        and a swap the loop could not apply (faulted, stopped) is dropped, never applied later.
        `name` is a catalog name (cdr_rt.service.catalog); a `purpose: study` file is refused unless `force`."""
        loop = self.loop
        assert loop is not None
        entries: list[catalog.Entry] | None = None
        if cfg is None and name is not None and not path:
            if not isinstance(name, str) or not name:
                return {"ok": False, "error": 'swap needs {"name": "pid_nftsm_robot"} or {"file": "controller.yaml"}'}
            entries = catalog.catalog(self.controller_dirs())
            try:
                path = catalog.resolve(name, entries).path
            except LookupError as exc:
                log.error("swap to %s refused: %s", name, exc)
                return {"ok": False, "error": str(exc)}
        if cfg is None:
            if not isinstance(path, str) or not path:
                return {"ok": False, "error": 'swap needs {"file": "controller.yaml"} or {"name": "NAME"}'}
            try:
                cfg = load_section("controller", path, loop.n)
                issues = []
                cfg.estimation.check_period(loop.T, lambda k, m: issues.append(f"{path}: estimation.{k}: {m}"))
                if issues:
                    raise ValueError("; ".join(issues))
            except ConfigError as exc:
                msg = "; ".join(str(i) for i in exc.issues)
                log.error("swap to %s rejected: %s", path, msg)
                return {"ok": False, "error": msg}
            except ValueError as exc:
                log.error("swap to %s rejected: %s", path, exc)
                return {"ok": False, "error": str(exc)}
        if cfg.purpose == "study" and not force:
            stem = Path(path).stem
            alt = catalog.robot_form(stem, entries if entries is not None else catalog.catalog(self.controller_dirs()))
            msg = (f"{path} is a study controller (purpose: study: the paper's ideal sensor, no estimation a real "
                   f"encoder and clock need); refused on the running robot"
                   + (f"; its robot form is {alt}" if alt else "") + " (--force swaps it anyway)")
            log.error("swap to %s refused: %s", path, msg)
            return {"ok": False, "error": msg, "file": path}
        req = loop.request_swap(cfg, what=f"swap to {cfg.type} from {path}")
        self.answer(req, 2.0)
        if not req.applied:
            return {**req.answer(), "file": path}
        rec = {"controller": cfg.type, "cycle": req.cycle, "file": path, "purpose": cfg.purpose,
               **({"forced": True} if force and cfg.purpose == "study" else {})}
        self.swap_log.append(rec)
        if isinstance(path, str) and Path(path).is_file() and path != self.run_path:
            self.controller_file = str(Path(path).resolve())
            self.gains_set_live = []
        log.info("swapped to %s (%s) at cycle %d", cfg.type, path, req.cycle)
        return {**req.answer(), **rec}

    def answer(self, req: Request, timeout: float) -> Request:
        """Wait for a request's one answer and record it: applied (at its cycle) or refused (why)."""
        loop = self.loop
        assert loop is not None
        req.wait(timeout, lambda: f"not applied within {timeout:g} s: the loop is {loop.refusal() or 'late'}")
        if self.telemetry is not None:
            if req.applied:
                self.telemetry.event(req.kind, req.what, {"cycle": req.cycle, **req.detail})
            else:
                self.telemetry.event("refused", f"{req.what}: {req.reason}", {"kind": req.kind, "reason": req.reason})
        if not req.applied:
            log.warning("%s refused: %s", req.what, req.reason)
        return req

    def reload(self) -> None:
        """SIGHUP: re-read the run file; swap if its controller section changed."""
        if not self.run_path:
            log.warning("SIGHUP: no run file to re-read (running the built-in default)")
            return
        try:
            new = load_run(self.run_path)
        except ConfigError as exc:
            log.error("SIGHUP: %s rejected, keeping the running controller: %s", self.run_path,
                      "; ".join(str(i) for i in exc.issues))
            return
        assert self.loop is not None
        if new.controller == self.loop.controller_cfg:
            log.info("SIGHUP: controller section unchanged")
            return
        res = self.swap(self.run_path, cfg=new.controller)
        src = new.sources.get("controller")
        if res.get("ok") and src:
            self.controller_file = str(Path(src).resolve())
            self.gains_set_live = []
        log.info("SIGHUP: %s", res)

    def _refresh_status(self) -> None:
        assert self.loop is not None
        st = self.loop.status()
        st["joints"] = [j.name for j in self.run.robot.joints]
        st["controller_file"] = self.controller_file
        st["controller_purpose"] = self.loop.controller_cfg.purpose
        if self.gains_set_live:
            st["gains_set_live"] = list(self.gains_set_live)
        st["tracking"] = self.loop.tracking()
        st["ok"] = True
        st["snapshot_age_limit_s"] = 0.1
        if self.loop.black_boxes:                # the newest fault's window: its digest, the last 200 cycles
            st["black_box"] = self.black_box_report(len(self.loop.black_boxes) - 1, last_rows=200)
        self._status_snapshot = (time.monotonic(), st)

    @property
    def black_boxes(self) -> list:
        return self.loop.black_boxes if self.loop is not None else []

    def black_box_report(self, i: int, last_rows: int | None = None) -> dict:
        """Fault i's black box (cdr_rt.rt.blackbox): the fault, the digest with its evidence, the cycles."""
        loop = self.loop
        assert loop is not None
        fault, rows = loop.black_boxes[i]
        full = self._reports.get(id(fault))
        if full is None:
            full = {"fault": fault.as_dict(), **loop.blackbox.report(rows, fault.as_dict())}
            self._reports[id(fault)] = full
        if last_rows is None:
            return full
        cols = full.get("per_cycle", {})
        return {**full, "per_cycle": {k: v[-last_rows:] for k, v in cols.items()}}

    def _drain_events(self) -> None:
        """What the control thread queued (cdr_rt.rt.loop.ControlLoop.events): recorded and logged here."""
        loop = self.loop
        assert loop is not None
        while loop.events:
            kind, detail, data = loop.events.popleft()
            if kind == "black_box":
                i = next((i for i, (f, _) in enumerate(loop.black_boxes) if str(f) == detail), None)
                if i is None:
                    continue
                rep = self.black_box_report(i)
                log.error("black box of %s: %s", detail, _digest_line(rep))
                if self.telemetry is not None:
                    self.telemetry.event("fault", detail, {**rep["fault"], "black_box": rep}, fault=True)
                continue
            log.info("%s: %s", kind, detail)
            self.events = [*self.events[-999:], {"kind": kind, "detail": detail, **data}]
            if self.telemetry is not None:
                self.telemetry.event(kind, detail, data)

    # -------------------------------------------------------------- lifecycle
    def _control_thread(self) -> None:
        assert self.loop is not None
        try:
            self.loop.run(duration=self.duration)
        except BaseException as exc:  # bring-up failure or a bug: stop safely, report
            self.control_error = exc
        finally:
            self.stop_event.set()

    def main(self) -> int:
        failed = self._open()
        if failed is not None:
            return failed
        assert self.loop is not None and self.server is not None
        self._start_telemetry()
        for hook in self.startup_hooks:
            hook(self)
        self.server.start()
        self._say(self.start_line())
        old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        signal.signal(signal.SIGTERM, lambda *a: self.stop_event.set())
        signal.signal(signal.SIGINT, lambda *a: self.stop_event.set())
        signal.signal(signal.SIGHUP, lambda *a: self.hup.set())
        ctl = threading.Thread(target=self._control_thread, name="control", daemon=True)
        ctl.start()
        try:
            self._supervise(ctl)
        finally:
            self._shut_down(ctl)
            for s, h in old.items():
                signal.signal(s, h)
            self._write_summary()
            self._say(self.end_line())
        return self._outcome()

    def _open(self) -> int | None:
        """The control socket, then the launched loop; EXIT_FAILED (final_line says why) if either fails."""
        run = self.run
        sock_path = run.daemon.socket or default_socket_path()
        self.identity = {"pid": os.getpid(), "run_file": self.run_path, "robot": run.robot.name, "socket": sock_path}
        try:
            self.server = ControlServer(sock_path, self.handle, run.daemon.max_message)
        except AlreadyRunning as exc:
            self.final_line = f"cdr-rt: {exc}"
            return EXIT_FAILED
        except OSError as exc:
            self.final_line = f"cdr-rt: cannot create the control socket {sock_path}: {exc}"
            return EXIT_FAILED
        try:
            self.launched = launch(run)
        except StartupError as exc:
            self.final_line = f"cdr-rt: {exc}"
            self.server.close()
            return EXIT_FAILED
        self.loop = self.launched.loop
        self.loop.on_fault.append(self._on_fault)
        return None

    def _start_telemetry(self) -> None:
        """One thread drains the telemetry ring for every consumer (recording, live view, extensions)."""
        assert self.loop is not None
        self.telemetry = TelemetryDrain(self.loop.ring)
        if self.record_path:
            self.recorder = Recorder(self.record_path, self.loop.ring, self.run.daemon.record_flush,
                                     config=run_to_plain(self.run))
            self.telemetry.add(self.recorder)
        for make_sink in self.sink_factories:
            self.telemetry.add(make_sink(self))
        self.telemetry.start()

    def _shut_down(self, ctl: threading.Thread) -> None:
        """The loop stopped and the robot safe, then every record flushed and closed, the buses last."""
        assert self.loop is not None and self.launched is not None and self.server is not None
        assert self.telemetry is not None
        self.loop.request_stop()
        ctl.join(timeout=10.0)
        if self.status_line:          # the last status line stays on the terminal, log lines start below it
            sys.stderr.write("\r" + self._line() + "\033[K\n")
            sys.stderr.flush()
        try:
            self.loop.stop()          # torque to the safe state, drives disabled
        except Exception:  # pragma: no cover - a vanished bus at exit
            log.exception("safe stop")
        self._drain_events()                      # the last events (a fault's black box) are recorded
        for inj in self.launched.injectors:      # what the simulated bus injected, and when
            for ev in inj.events:
                self.telemetry.event("injected_fault", f"{inj.spec.kind}: {ev['what']}",
                                     {**ev, "kind": inj.spec.kind, "joint": inj.spec.joint,
                                      "dropped": inj.dropped, "injected": inj.injected})
        for hook in self.shutdown_hooks:
            try:
                hook(self)
            except Exception:  # one extension failing to close must not lose the others' data
                log.exception("shutdown hook %r", hook)
        self.telemetry.stop()                     # the last rows reach every sink
        for sink in self.telemetry.sinks:
            close = getattr(sink, "close", None)
            if close is not None:
                try:
                    close()
                except Exception:  # one sink failing to close must not lose the others' data
                    log.exception("closing %r", sink)
        self.server.close()
        self.notifier.notify("STOPPING=1", "STATUS=stopped")
        self.launched.close()

    def _outcome(self) -> int:
        """The exit code, and the final line that says it."""
        assert self.loop is not None
        err = self.control_error
        fault = self.loop.safety.fault
        if err is not None:
            if isinstance(err, (BringupError, StartupError)):
                self.final_line = f"cdr-rt: startup failed, drives left disabled: {err}"
            else:
                self.final_line = f"cdr-rt: control loop stopped by {type(err).__name__}: {err}"
            return EXIT_FAILED
        if fault is not None:
            self.final_line = (f"cdr-rt: the run ended FAULTED, the robot in the safe state of {fault.cause}: "
                               f"{fault} (exit {EXIT_FAULTED})")
            return EXIT_FAULTED
        seen = len(self.loop.safety.faults_seen)
        self.final_line = (f"cdr-rt: the run ended as asked after {self.loop.k * self.loop.T:.3f} s of loop time"
                           + (f"; {seen} fault(s) latched and reset on the way" if seen else "")
                           + f" (exit {EXIT_OK})")
        return EXIT_OK

    def _supervise(self, ctl: threading.Thread) -> None:
        loop = self.loop
        assert loop is not None
        last_status = 0.0
        last_wd = 0.0
        last_cycle = -1
        while not self.stop_event.wait(0.05):
            now = time.monotonic()
            self._drain_events()
            if self._status_snapshot is None or now - self._status_snapshot[0] >= 0.1:
                self._refresh_status()
            if self.hup.is_set():
                self.hup.clear()
                self.reload()
            if not self.ready and loop.state == "running" and loop.k >= 10:
                self.ready = True
                self.notifier.notify("READY=1", f"STATUS={self._short()}")
            wd = self.notifier.watchdog_interval or 1.0
            if self.ready and now - last_wd >= wd:
                # only while the cycle counter advances and no fault is latched
                if loop.k != last_cycle and loop.safety.fault is None:
                    self.notifier.notify("WATCHDOG=1", f"STATUS={self._short()}")
                else:
                    self.notifier.notify(f"STATUS={self._short()}")
                last_cycle = loop.k
                last_wd = now
            if self.status_line and now - last_status >= self.run.daemon.status_interval:
                last_status = now
                sys.stderr.write("\r" + self._line() + "\033[K")
                sys.stderr.flush()

    def _say(self, text: str) -> None:
        if self.console is not None and text:
            try:
                print(text, file=self.console, flush=True)
            except (OSError, ValueError):     # a closed pipe must not turn a safe stop into a traceback
                pass

    def start_line(self) -> str:
        """What runs, on one line: robot, each bus's interface and protocols, controller, socket, outputs."""
        run = self.run
        buses = []
        for name, bus in run.robot.buses.items():
            joints = [j for j in run.robot.joints if j.bus == name]
            if not joints:
                continue
            protos = sorted({j.driver.protocol for j in joints})
            buses.append(f"{name} ({bus.interface} {bus.channel}: {', '.join(protos)}; "
                         f"{', '.join(j.name for j in joints)})")
        c = self.loop.controller_cfg if self.loop is not None else run.controller
        where = f" from {self.controller_file}" if self.controller_file else " (inline)"
        purpose = f", purpose {c.purpose}" if c.purpose else ""
        parts = [f"robot {run.robot.name}", "buses " + ", ".join(buses), f"controller {c.type}{where}{purpose}",
                 f"case {run.case.name}", f"socket {self.identity.get('socket')}"]
        if self.duration is not None:
            parts.append(f"duration {self.duration:g} s")
        outputs = {**({"record": str(self.record_path)} if self.record_path else {}), **self.outputs,
                   **({"summary": str(self.summary_path)} if self.summary_path else {})}
        parts += [f"{k} {v}" for k, v in outputs.items()]
        return f"cdr-rt: running pid {os.getpid()}: " + "; ".join(parts)

    def end_line(self) -> str:
        """How the run went, on one line: duration, faults, tracking per joint by name, overruns."""
        loop = self.loop
        if loop is None:
            return ""
        tr = loop.tracking()
        names = [j.name for j in self.run.robot.joints]
        seen = loop.safety.faults_seen
        if seen:
            faults = f"{len(seen)} fault(s): " + ", ".join(
                f"{f.cause}{' on ' + f.joint if f.joint else ''} at t = {f.time:.3f} s" for f in seen)
            if loop.safety.fault is not None:
                faults += " (latched at the end)"
        else:
            faults = "no faults"
        per = ", ".join(f"{n} {r:.4f}/{m:.4f}" for n, r, m in zip(names, tr["rms_deg"], tr["max_deg"]))
        stats = loop.stats.summary()
        return (f"cdr-rt: ran {loop.k * loop.T:.3f} s ({loop.k} cycles); {faults}; tracking error RMS/max [deg]: "
                f"{per}; {stats.get('overruns', 0)} overruns, {stats.get('skipped_periods', 0)} periods skipped")

    def _short(self) -> str:
        loop = self.loop
        assert loop is not None
        f = loop.safety.fault
        return f"{loop.state.value} cycle {loop.k}" + (f" FAULT {f.cause}" if f else "")

    def _line(self) -> str:
        loop = self.loop
        assert loop is not None
        tr = loop.tracking()
        st = loop.stats.hist["cycle"].percentile(99)
        f = loop.safety.fault
        name = loop.ctrl.adaptive_gain
        gain = loop.ctrl.internals.get(name) if name else None
        g = "/".join(f"{x:.2f}" for x in gain) if gain is not None else "-"
        return (f"t={loop.k * loop.T:8.2f}s  rms={'/'.join(f'{x:.4f}' for x in tr['rms_deg'])}deg  "
                f"max={'/'.join(f'{x:.3f}' for x in tr['max_deg'])}deg  {name or 'gain'}={g}  "
                f"p99={st * 1e3:.2f}ms  overruns={loop.stats.overruns}  "
                f"{'FAULT ' + f.cause + (' ' + f.joint if f.joint else '') if f else loop.state.value}")

    def _on_fault(self, fault) -> None:
        """In the control thread: only the datagram (non-blocking); the record is the supervisor's."""
        self.notifier.notify(f"STATUS=FAULT {fault.cause}")

    def _write_summary(self) -> None:
        if not self.summary_path or self.loop is None:
            return
        loop = self.loop
        lp = {**loop.stats.summary(), "reads_past_next_sync": loop.reader.ahead,
              "sample_count_corrections": loop.reader.relabelled,
              "feedback_wait_timeouts": loop.reader.wait_timeouts, "sync": loop.schedule}
        boxes = {id(f): i for i, (f, _) in enumerate(loop.black_boxes)}
        faults = [{**f.as_dict(), **({"black_box": self.black_box_report(boxes[id(f)])} if id(f) in boxes else {})}
                  for f in loop.safety.faults_seen]
        out = {"tracking": loop.tracking(), "loop": lp, "safety": loop.safety.counters(),
               "faults": faults, "swaps": self.swap_log, "ended_faulted": loop.safety.fault is not None,
               "events": self.events, "reference": loop.reference_status(),
               "controller": loop.controller_cfg.type, "cycles": loop.k,
               "real_time_settings": [str(r) for r in loop.rt_reports],
               "recording": None if not self.recorder else {"path": str(self.recorder.path),
                                                            "messages": self.recorder.messages,
                                                            "bytes": self.recorder.bytes}}
        Path(self.summary_path).write_text(json.dumps(out, indent=1, default=_json_default))


def _digest_line(rep: dict) -> str:
    """One log line of a black box: the worst wake, the longest command gap per bus, the verdict."""
    d = rep.get("digest", {})
    if not d:
        return "no cycles recorded"
    gaps = ", ".join(f"{b} {g:.1f} ms" for b, g in d["command_gap_max_ms"].items())
    ages = ", ".join(f"{j} {'-' if a is None else f'{a:.1f}'} ms" for j, a in d["feedback_age_max_ms"].items())
    ev = d.get("evidence", {})
    return (f"over the last {rep['window_s']:.2f} s: longest wake delay {d['wake_delay_max_ms']:.1f} ms at "
            f"t={d['wake_delay_max_at_s']:.3f} s, longest gap between commands {gaps}, oldest feedback {ages}"
            + (f"; {ev['verdict']}" if ev.get("verdict") else ""))
