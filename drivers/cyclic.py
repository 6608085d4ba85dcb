"""Periodic transmit jobs run by the CAN endpoint, where python-can's interface has none of its own.

python-can's `socketcand` client sends a periodic frame from a thread of the calling process, so
every SYNC moves with that process's scheduling and crosses the TCP hop on its own. socketcand
itself offers better: a session in BCM mode hands a cyclic job to the broadcast manager of the
server host's kernel (`< add SECS USECS ID DLC b0 ... >`, removed by `< delete ID >` or when the
session closes). `SocketcandCyclicTask` is that job, on a TCP session of its own beside the raw-mode
bus: the frames then go out on the server's clock, wherever the control process is.

Its phase is not known to this side (the server's timer starts when the command arrives): the loop
anchors its schedule on the drives' feedback instead (cdr_rt.rt.schedule.Schedule.feedback_phase).
"""

from __future__ import annotations

import socket
from collections.abc import Sequence

import can

HANDSHAKE_TIMEOUT = 2.0     # [s] for the server's `< hi >` and `< ok >`
ERROR_WINDOW = 0.05         # [s] socketcand answers a bad BCM command with `< error ... >`, a good one with nothing


class SocketcandCyclicTask(can.broadcastmanager.ModifiableCyclicTaskABC):
    """One frame sent every `period` by a socketcand server's broadcast manager; `modify_data`
    changes it from the next frame on without moving the server's timer (`< update ... >`)."""

    start_time: float | None = None        # the server's first frame, unknown to the client

    def __init__(self, host: str, port: int, channel: str, msg: can.Message, period: float):
        super().__init__(msg, period)
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            raise ValueError("socketcand cyclic jobs here carry standard data frames only")
        usec = round(period * 1e6)
        if usec <= 0:
            raise ValueError(f"a cyclic job needs a period above 0, got {period!r} s")
        self.where = f"socketcand {host}:{port} channel {channel!r}"
        self.sock = socket.create_connection((host, port), HANDSHAKE_TIMEOUT)
        try:
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect("< hi >")
            self._command(f"< open {channel} >")
            self._expect("< ok >")
            self._command(f"< add {usec // 1_000_000} {usec % 1_000_000} {_frame(msg)} >")
            self._no_error()
        except BaseException:
            self.sock.close()
            raise

    def _command(self, text: str) -> None:
        self.sock.sendall(text.encode("ascii"))

    def _reply(self, timeout: float) -> str | None:
        self.sock.settimeout(timeout)
        buf = b""
        while b">" not in buf:
            try:
                chunk = self.sock.recv(512)
            except TimeoutError:
                return None
            if not chunk:
                raise can.CanOperationError(f"{self.where}: the server closed the BCM session")
            buf += chunk
        return buf[buf.find(b"<"):buf.index(b">") + 1].decode("ascii", "replace")

    def _expect(self, want: str) -> None:
        got = self._reply(HANDSHAKE_TIMEOUT)
        if got != want:
            raise can.CanInitializationError(f"{self.where}: expected {want!r}, got {got!r}")

    def _no_error(self) -> None:
        got = self._reply(ERROR_WINDOW)
        if got is not None and got.startswith("< error"):
            raise can.CanOperationError(f"{self.where}: the server refused the cyclic job: {got}")

    def modify_data(self, messages: can.Message | Sequence[can.Message]) -> None:
        super().modify_data(messages)
        self._command(f"< update {_frame(self.messages[0])} >")
        self._no_error()

    def stop(self) -> None:
        """Delete the job (closing the session would too: socketcand removes a session's jobs)."""
        try:
            self._command(f"< delete {self.arbitration_id:03X} >")
        except OSError:
            pass
        finally:
            self.sock.close()


def _frame(msg: can.Message) -> str:
    """`ID DLC b0 b1 ...` of a BCM command."""
    return " ".join([f"{msg.arbitration_id:03X}", str(msg.dlc), *(f"{b:02X}" for b in msg.data)])


def socketcand_cyclic(options: dict, channel: str):
    """A factory for BusIO: (frames, period) -> a server-side cyclic job, for one repeating frame."""
    host, port = options.get("host", "127.0.0.1"), int(options.get("port", 29536))

    def start(frames: list[can.Message], period: float) -> SocketcandCyclicTask:
        if len(frames) != 1:
            raise NotImplementedError("socketcand's BCM mode repeats one frame; a SYNC counter cycles through "
                                      f"{len(frames)}")
        return SocketcandCyclicTask(host, port, channel, frames[0], period)
    return start
