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
from pathlib import Path
from typing import Any, cast

import numpy as np

from drivers.session import BringupError

from .config import RunConfig, load_run, load_section, run_to_plain
from .launch import Launched, StartupError, launch
from .loop import ControlLoop
from .recorder import Recorder
from .schema import ConfigError
from .telemetry import TelemetryDrain

log = logging.getLogger(__name__)


SOCKETCAND_LOGGER = "can.interfaces.socketcand.socketcand"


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
                 record: str | None = None, summary: str | None = None, status_line: bool | None = None):
        self.run_path = run_path
        self.run = run
        self.duration = duration
        self.record_path = record
        self.summary_path = summary
        self.status_line = sys.stderr.isatty() if status_line is None else status_line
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
            return dict(snap[1])
        if cmd == "swap":
            return self.swap(req.get("file"))
        if cmd == "reset-fault":
            assert loop is not None       # the control socket serves only once the loop is launched
            fut = loop.call_in_loop(loop.reset_fault)
            try:
                return {"ok": True, "result": fut.result(timeout=10.0)}
            except Exception as exc:
                return {"ok": False, "error": f"reset failed: {exc}"}
        if cmd == "stop":
            self.stop_event.set()
            return {"ok": True, "result": "stopping"}
        handler = self.commands.get(cmd)
        if handler is not None:
            return handler(self, req)
        known = ", ".join(["status", "swap", "reset-fault", "stop", *self.commands])
        return {"ok": False, "error": f"unknown command {cmd!r}; known: {known}"}

    def swap(self, path: Any, cfg=None) -> dict:
        """Validate off the control thread, switch at a cycle boundary; a rejected file changes nothing."""
        loop = self.loop
        assert loop is not None
        if cfg is None:
            if not isinstance(path, str) or not path:
                return {"ok": False, "error": 'swap needs {"file": "controller.yaml"}'}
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
        before = loop.swaps
        loop.request_swap(cfg)
        deadline = time.monotonic() + 2.0
        while loop.swaps == before and time.monotonic() < deadline and loop.safety.fault is None:
            time.sleep(0.002)
        if loop.swaps == before:
            return {"ok": False, "error": "not swapped (the loop is faulted or not running)"}
        rec = {"controller": cfg.type, "cycle": loop.swap_cycle, "file": path}
        self.swap_log.append(rec)
        if self.telemetry is not None:
            self.telemetry.event("swap", f"controller {cfg.type} from {path}", rec)
        log.info("swapped to %s (%s) at cycle %d", cfg.type, path, loop.swap_cycle)
        return {"ok": True, **rec}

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
        log.info("SIGHUP: %s", res)

    def _refresh_status(self) -> None:
        assert self.loop is not None
        st = self.loop.status()
        st["tracking"] = self.loop.tracking()
        st["ok"] = True
        st["snapshot_age_limit_s"] = 0.1
        self._status_snapshot = (time.monotonic(), st)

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
        run = self.run
        sock_path = run.daemon.socket or default_socket_path()
        self.identity = {"pid": os.getpid(), "run_file": self.run_path, "robot": run.robot.name, "socket": sock_path}
        try:
            self.server = ControlServer(sock_path, self.handle, run.daemon.max_message)
        except AlreadyRunning as exc:
            print(f"cdr-rt: {exc}", file=sys.stderr)
            return 1
        except OSError as exc:
            print(f"cdr-rt: cannot create the control socket {sock_path}: {exc}", file=sys.stderr)
            return 1
        try:
            self.launched = launch(run)
        except StartupError as exc:
            print(f"cdr-rt: {exc}", file=sys.stderr)
            self.server.close()
            return 1
        self.loop = self.launched.loop
        self.loop.on_fault.append(self._on_fault)
        # one thread drains the telemetry ring for every consumer (recording, live view, extensions)
        self.telemetry = TelemetryDrain(self.loop.ring)
        if self.record_path:
            self.recorder = Recorder(self.record_path, self.loop.ring, run.daemon.record_flush,
                                     config=run_to_plain(run))
            self.telemetry.add(self.recorder)
        for make_sink in self.sink_factories:
            self.telemetry.add(make_sink(self))
        self.telemetry.start()
        for hook in self.startup_hooks:
            hook(self)
        self.server.start()
        old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        signal.signal(signal.SIGTERM, lambda *a: self.stop_event.set())
        signal.signal(signal.SIGINT, lambda *a: self.stop_event.set())
        signal.signal(signal.SIGHUP, lambda *a: self.hup.set())
        ctl = threading.Thread(target=self._control_thread, name="control", daemon=True)
        ctl.start()
        code = 0
        try:
            self._supervise(ctl)
        finally:
            self.loop.request_stop()
            ctl.join(timeout=10.0)
            try:
                self.loop.stop()          # torque to the safe state, drives disabled
            except Exception:  # pragma: no cover - a vanished bus at exit
                log.exception("safe stop")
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
            for s, h in old.items():
                signal.signal(s, h)
            if self.status_line:
                print(file=sys.stderr)
            self._write_summary()
        err = self.control_error
        if err is not None:
            if isinstance(err, (BringupError, StartupError)):
                print(f"cdr-rt: startup failed, drives left disabled: {err}", file=sys.stderr)
            else:
                print(f"cdr-rt: control loop stopped by {type(err).__name__}: {err}", file=sys.stderr)
            code = 1
        return code

    def _supervise(self, ctl: threading.Thread) -> None:
        loop = self.loop
        assert loop is not None
        last_status = 0.0
        last_wd = 0.0
        last_cycle = -1
        while not self.stop_event.wait(0.05):
            now = time.monotonic()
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
        self.notifier.notify(f"STATUS=FAULT {fault.cause}")
        if self.telemetry is not None:
            self.telemetry.event("fault", str(fault), fault.as_dict(), fault=True)

    def _write_summary(self) -> None:
        if not self.summary_path or self.loop is None:
            return
        loop = self.loop
        lp = {**loop.stats.summary(), "reads_past_next_sync": loop.reader.ahead,
              "sample_count_corrections": loop.reader.relabelled,
              "feedback_wait_timeouts": loop.reader.wait_timeouts, "sync": loop.schedule}
        out = {"tracking": loop.tracking(), "loop": lp, "safety": loop.safety.counters(),
               "faults": [f.as_dict() for f in loop.safety.faults_seen], "swaps": self.swap_log,
               "controller": loop.controller_cfg.type, "cycles": loop.k,
               "real_time_settings": [str(r) for r in loop.rt_reports],
               "recording": None if not self.recorder else {"path": str(self.recorder.path),
                                                            "messages": self.recorder.messages,
                                                            "bytes": self.recorder.bytes}}
        Path(self.summary_path).write_text(json.dumps(out, indent=1, default=_json_default))
