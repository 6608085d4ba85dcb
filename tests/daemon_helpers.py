"""Daemon subprocesses for the tests: a run file, a stand-in for systemd's notify socket, a daemon
process with its output in files, waits on a condition, the control socket's status."""

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from cdr_rt.service.daemon import request, request_raw

from helpers import CONFIGS, ROOT


def write_run(tmp: Path, controller: str = "pid.yaml", extra: str = "", case: str | None = None) -> Path:
    case_line = f"case: {case}" if case else f"case: {CONFIGS / 'cases' / 'case1.yaml'}"
    p = tmp / "run.yaml"
    p.write_text(f"robot: {CONFIGS / 'robots' / 'paper_2dof.yaml'}\n"
                 f"controller: {CONFIGS / 'controllers' / controller}\n"
                 f"{case_line}\nloop: {{period: 0.001, clock: realtime}}\n"
                 f"daemon: {{socket: {tmp / 'cdr-rt.sock'}}}\n{extra}")
    return p


class Notify:
    """A stand-in for systemd's notify socket: a thread receives as systemd would."""

    def __init__(self, tmp: Path):
        self.path = str(tmp / "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.got: list[tuple[float, str]] = []
        self._stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self.got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except TimeoutError:
                pass

    def pump(self, seconds: float = 0.0) -> None:
        time.sleep(seconds)      # collect for a while (the receiving thread is always on)

    def has(self, text: str) -> bool:
        return any(text in m for _, m in self.got)


class Proc:
    """A daemon subprocess whose output goes to files (a full pipe must not stall it)."""

    def __init__(self, tmp: Path, run: Path, args, env, tag):
        self.out_path, self.err_path = tmp / f"{tag}.out", tmp / f"{tag}.err"
        e = dict(os.environ, XDG_RUNTIME_DIR=str(tmp), **(env or {}))
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.p = subprocess.Popen([sys.executable, "-m", "cdr_rt.cli", "run", str(run), *args,
                                       "--log-level", "INFO"], cwd=ROOT, env=e, stdout=out, stderr=err)

    def poll(self):
        return self.p.poll()

    def send_signal(self, sig):
        self.p.send_signal(sig)

    def kill(self):
        self.p.kill()

    @property
    def returncode(self):
        return self.p.returncode

    def communicate(self, timeout):
        self.p.wait(timeout=timeout)
        return self.out_path.read_text(), self.err_path.read_text()


def start(tmp: Path, run: Path, *args, env=None, tag="daemon"):
    return Proc(tmp, run, args, env, tag)


def wait_for(pred, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def status(sock):
    try:
        return request(str(sock), {"cmd": "status"})
    except OSError:
        return None


def raw(sock_path, data: bytes) -> dict:
    return request_raw(str(sock_path), data)
