"""A socketcand-compatible server on 127.0.0.1 with the simulated robot behind it.

A service in another process connects with python-can's own `socketcand` interface.
Protocol (linux-can/socketcand): `< hi >` on accept; `< open CHAN >` answered `< ok >` puts the
session in BCM mode; `< rawmode >` (answered `< ok >`, each reply in its own segment) switches it to
raw mode, where the server emits every frame on the bus as `< frame ID SECS.USECS HEXDATA >`.
Both modes take `< send ID DLC b0 b1 ... >`. BCM mode also takes the broadcast manager's cyclic
jobs, `< add SECS USECS ID DLC b0 ... >`, `< update ID DLC b0 ... >` and `< delete ID >`: a job
runs on the simulated robot's own clock (`SimRobot.send_periodic`), as socketcand's runs in the
server host's kernel, so a client's scheduling never moves its frames; `update` changes its data
from the next frame on without moving its timer (socketcand's TX_SETUP without SETTIMER), an
`add` for an id with a job replaces it and starts its timer again; a job is removed when its
session closes.

A client that stops reading (a frozen daemon: SIGSTOP) never stalls the simulated robot: the
world's thread writes a frame with one non-blocking send; what the socket cannot take waits in a
bounded backlog that a writer thread drains, and beyond that bound frames are dropped and
counted, as SocketCAN drops frames for a socket whose receive queue is full.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import can

log = logging.getLogger(__name__)
MAX_LINE = 512
MAX_BACKLOG = 1 << 20        # bytes a client that stopped reading may owe before frames are dropped


def format_frame(msg: can.Message) -> bytes:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    ts = msg.timestamp or time.time()
    return f"< frame {ident} {int(ts)}.{int((ts % 1) * 1e6):06d} {bytes(msg.data).hex().upper()} >".encode()


def parse_send(text: str) -> can.Message:
    """`< send ID DLC b0 ... >` -> Message; raises ValueError naming the problem."""
    parts = text.strip()[1:-1].split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send command: {text!r}")
    ident, dlc = parts[1], int(parts[2], 16)
    data = bytes(int(b, 16) for b in parts[3:])
    if len(data) != dlc or dlc > 8:
        raise ValueError(f"DLC {dlc} does not match {len(data)} data bytes in {text!r}")
    return can.Message(arbitration_id=int(ident, 16), data=data, is_extended_id=len(ident) == 8)


class _Client:
    pumps = False      # its reads do not catch the world up (sim_bus.world.SimRobot.defer)

    def __init__(self, server: SocketcandServer, conn: socket.socket, addr):
        self.server = server
        self.conn = conn
        self.addr = addr
        self.channel: str | None = None
        self.receive_own_messages = False
        self._wlock = threading.Lock()
        self.open = True
        self._backlog: list[bytes] = []       # what the socket could not take at once, in order
        self._backlog_bytes = 0
        self._flushing = False
        self._wake = threading.Event()
        self.dropped = 0                       # frames lost to a client that stopped reading
        self.raw = False                       # raw mode (every frame pushed) or BCM mode (the default)
        self._holding = False                  # raw mode's frames wait until its `< ok >` has gone
        self.jobs: dict[int, object] = {}      # BCM mode: cyclic jobs by CAN id (their tasks' stop())

    def _send(self, data: bytes) -> None:
        with self._wlock:
            self.conn.sendall(data)

    def _push(self, msg: can.Message) -> None:     # a frame on the bus -> this client (never blocks)
        if not self.open:
            return
        data = format_frame(msg)
        with self._wlock:
            if self._backlog or self._flushing or self._holding:     # keep the order: behind what waits
                self._queue(data)
                return
            try:
                n = self.conn.send(data, socket.MSG_DONTWAIT)
            except BlockingIOError:
                n = 0
            except OSError:
                self.open = False
                self._wake.set()
                return
            if n < len(data):
                self._queue(data[n:], partial=n > 0)

    def _queue(self, data: bytes, partial: bool = False) -> None:
        if self._backlog_bytes + len(data) > MAX_BACKLOG and not partial:
            self.dropped += 1                  # a part-sent frame is always completed: the stream stays parseable
            return
        self._backlog.append(data)
        self._backlog_bytes += len(data)
        self._wake.set()

    def _writer(self) -> None:
        """Drain the backlog with blocking writes, off the world's thread."""
        while self.open:
            self._wake.wait(0.5)
            self._wake.clear()
            while self.open:
                with self._wlock:
                    if not self._backlog or self._holding:
                        self._flushing = False
                        break
                    chunk = b"".join(self._backlog)
                    self._backlog.clear()
                    self._backlog_bytes = 0
                    self._flushing = True
                try:
                    self.conn.sendall(chunk)
                except OSError:
                    self.open = False

    def serve(self) -> None:
        robot = self.server.robot
        buf = b""
        threading.Thread(target=self._writer, name=f"socketcand-writer-{self.addr}", daemon=True).start()
        try:
            self._send(b"< hi >")
            while True:
                chunk = self.conn.recv(4096)
                if not chunk:
                    break
                buf += chunk
                while b">" in buf:
                    end = buf.index(b">") + 1
                    start = buf.find(b"<")
                    line, buf = buf[start:end].decode("ascii", "replace"), buf[end:]
                    self._command(line, robot)
                if len(buf) > MAX_LINE:
                    log.warning("socketcand client %s: line too long, dropped", self.addr)
                    buf = b""
        except OSError:
            pass
        finally:
            self.open = False
            self._wake.set()
            for job in self.jobs.values():
                job.stop()                     # type: ignore[attr-defined]
            self.jobs.clear()
            if self.channel:
                robot.detach(self.channel, self)
            self.conn.close()

    def _command(self, line: str, robot) -> None:
        word = line[1:-1].split()
        if not word:
            return
        if word[0] == "open" and len(word) == 2:
            if word[1] not in robot.endpoints:
                self._send(b"< error unknown channel >")
                return
            self.channel = word[1]
            self._send(b"< ok >")
        elif word[0] == "rawmode":
            # every frame on the bus from this command on is the client's, held back until the reply
            # has left in a segment of its own (python-can reads the reply alone, then the frames)
            with self._wlock:
                self._holding = True
            self.raw = True
            robot.attach(self.channel, self)
            time.sleep(0.01)
            self._send(b"< ok >")
            time.sleep(0.01)
            with self._wlock:
                self._holding = False
                if self._backlog:
                    self._wake.set()
        elif word[0] == "send" and self.channel:
            try:
                robot.deliver(self.channel, parse_send(line), self)
            except ValueError as exc:
                log.warning("socketcand client %s: %s", self.addr, exc)
        elif word[0] in ("add", "update", "delete") and self.channel and not self.raw:
            try:
                self._job(word, robot)
            except ValueError as exc:
                log.warning("socketcand client %s: %s", self.addr, exc)
                self._send(f"< error {exc} >".encode())
        else:
            self._send(b"< error unknown command >")


    def _job(self, word: list[str], robot) -> None:
        """BCM mode's `< add SECS USECS ID DLC b0 ... >` (a job for that id replaces the last one),
        `< update ID DLC b0 ... >` and `< delete ID >`; raises ValueError naming what is wrong."""
        if word[0] == "delete":
            if len(word) != 2:
                raise ValueError(f"delete takes one CAN id: {' '.join(word)!r}")
            job = self.jobs.pop(int(word[1], 16), None)
            if job is None:
                raise ValueError(f"no cyclic job for id {word[1]}")
            job.stop()                         # type: ignore[attr-defined]
            return
        if word[0] == "update":
            if len(word) < 3:
                raise ValueError(f"update takes ID DLC and the data bytes: {' '.join(word)!r}")
            msg = parse_send("< send " + " ".join(word[1:]) + " >")
            job = self.jobs.get(msg.arbitration_id)
            if job is None:
                raise ValueError(f"no cyclic job for id {word[1]} to update")
            job.msgs = [msg]                   # type: ignore[attr-defined]  # the next frame on, same timer
            return
        if len(word) < 5:
            raise ValueError(f"add takes SECS USECS ID DLC and the data bytes: {' '.join(word)!r}")
        period = int(word[1]) + int(word[2]) * 1e-6
        msg = parse_send("< send " + " ".join(word[3:]) + " >")
        if period <= 0.0:
            raise ValueError(f"a cyclic job needs an interval above 0, got {word[1]} s {word[2]} us")
        old = self.jobs.pop(msg.arbitration_id, None)
        if old is not None:
            old.stop()                         # type: ignore[attr-defined]
        self.jobs[msg.arbitration_id] = robot.send_periodic(self.channel, [msg], period, self)


class SocketcandServer:
    def __init__(self, robot, host: str = "127.0.0.1", port: int = 29536):
        self.robot = robot
        self.sock = socket.create_server((host, port), reuse_port=False)
        self.host, self.port = self.sock.getsockname()[:2]
        self._stop = threading.Event()
        self.clients: list[_Client] = []

    def serve_forever(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, addr = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(self, conn, addr)
            self.clients.append(c)
            threading.Thread(target=c.serve, name=f"socketcand-{addr}", daemon=True).start()

    def start(self) -> SocketcandServer:
        threading.Thread(target=self.serve_forever, name="socketcand", daemon=True).start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        for c in self.clients:
            try:
                c.conn.close()
            except OSError:
                pass
