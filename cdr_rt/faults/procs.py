"""The processes of the real-time rows: `cdr-sim serve --watch`, a daemon (`cdr-rt run`), a second
socketcand client spying on the daemon's frames; and a bounded wait on any of them."""

from __future__ import annotations

import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from cdr_rt.faults.spy import TorqueSpy
from cdr_rt.service.daemon import request


def wait_for(pred, timeout: float, what: str, alive=None):
    """Poll a condition of a running scenario until it holds (returns its value); a scenario that
    cannot reach it fails with its name (and at once if the process it waits on exited)."""

    end = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if alive is not None and alive.poll() is not None:
            raise RuntimeError(f"the process exited (code {alive.returncode}) before {what}")
        if time.monotonic() > end:
            raise TimeoutError(f"no {what} within {timeout:g} s")
        time.sleep(0.005)


def free_port() -> int:
    with socket.socket() as s_:
        s_.bind(("127.0.0.1", 0))
        return s_.getsockname()[1]


class Served:
    """`cdr-sim serve --watch` in its own process, and what it reports of the drives (read in a thread)."""

    def __init__(self, run_file: Path, port: int, log: Path):
        self._log = open(log, "w")          # noqa: SIM115 - open for the server's lifetime, closed in close()
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(run_file), "--port", str(port),
                                      "--watch", "--watch-interval", "0.05"],
                                     stdout=subprocess.PIPE, stderr=self._log, text=True)
        assert self.proc.stdout is not None
        self._out = self.proc.stdout
        first = self._out.readline()
        if "socketcand" not in first:
            self.close()
            raise RuntimeError(f"cdr-sim serve did not start ({first.strip()!r}; see {log})")
        self.events: list[dict] = []
        self.state: dict | None = None
        self.states: list[dict] = []          # every state line (20 per second)
        threading.Thread(target=self._read, name="served-watch", daemon=True).start()
        wait_for(lambda: self.state is not None, 10.0, "a state line from cdr-sim serve --watch", alive=self.proc)

    def q(self) -> list[float]:
        """Every joint's position now [deg] (the newest state line)."""
        assert self.state is not None
        return list(self.state["q_deg"])

    def _read(self) -> None:
        for line in self._out:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if ev.get("watch") == "state":
                self.state = ev
                self.states.append(ev)
            else:
                self.events.append(ev)

    def moved(self, since: float, q0: list[float]) -> list[float]:
        """The largest distance of each joint from q0 in the state lines since host-clock time `since`."""
        rows = [s_["q_deg"] for s_ in self.states if s_["monotonic"] >= since]
        return [max((abs(r[i] - q0[i]) for r in rows), default=0.0) for i in range(len(q0))]

    def since(self, mark: int, kind: str) -> list[dict]:
        return [e for e in self.events[mark:] if e.get("watch") == kind]

    def first_per_joint(self, mark: int, kind: str, n: int) -> list[dict | None]:
        out: list[dict | None] = [None] * n
        for e in self.since(mark, kind):
            if out[e["index"]] is None:
                out[e["index"]] = e
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except Exception:  # pragma: no cover - a server that ignores SIGTERM
                self.proc.kill()
        self._log.close()


class Daemon:
    """`cdr-rt run RUN.yaml` in its own process, asked over its control socket."""

    def __init__(self, run_file: Path, sock: Path, log: Path):
        self.sock = str(sock)
        self._log = open(log, "w")
        self.log_path = log
        self.proc = subprocess.Popen([sys.executable, "-m", "cdr_rt.cli", "run", str(run_file)],
                                     stdout=subprocess.DEVNULL, stderr=self._log)

    def status(self, timeout: float = 1.0) -> dict | None:
        try:
            return request(self.sock, {"cmd": "status"}, timeout=timeout)
        except (OSError, ValueError):
            return None

    def wait_cycles(self, cycles: int, timeout: float) -> dict:
        def running():
            st = self.status()
            return st if st and st.get("state") == "running" and st.get("cycle", 0) >= cycles else None
        return wait_for(running, timeout, f"the daemon running for {cycles} cycles (log: {self.log_path})",
                     alive=self.proc)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGCONT)
                self.proc.terminate()
                self.proc.wait(15)
            except Exception:  # pragma: no cover - a daemon that does not stop
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


class SocketcandSpy:
    """A second socketcand client on the simulated bus: every frame the daemon sends passes the spy."""

    def __init__(self, channel: str, port: int, spy: TorqueSpy):
        # python-can's socketcand client warns on every frame split across two TCP reads
        logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
        self.bus = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)
        self.spy = spy
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="socketcand-spy", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except can.CanError:
                return
            if msg is not None:
                self.spy(msg, False)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.bus.shutdown()

