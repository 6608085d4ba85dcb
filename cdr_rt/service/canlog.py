"""The daemon's CAN traffic log: every frame in and out of every bus, through python-can's own
writers (`can.Logger` picks ASC, BLF or candump-style .log by the suffix), readable back with
`can.LogReader` and the tools python-can users have (Vector CANalyzer, `can.player`, ...).

The control thread only appends to a queue (BusIO taps, O(1)); a writer thread of its own
drains it. Frame timestamps are seconds since the epoch, as python-can's convention (SocketCAN's
kernel stamps) has them: every frame is stamped at the instant it went to or came from the bus (a
received one keeps the bus's stamp, a sent one the bus's, or BusIO's as the loop handed it over,
before any answer to it existed), so an answer never comes before its request. The SYNC a bus's
own periodic producer sends (cdr_sim's native `send_periodic`) is logged at its instants too;
on SocketCAN and socketcand's broadcast manager it comes back received, like another node's. In
lockstep simulation, where the bus stamps world time, the log puts world time 0 at the moment
the log was opened. Frames are written in timestamp order: a
frame read from a bus's queue a little later than it arrived (a boot-up message waiting for the
loop) is put where its stamp says, within a reorder window of `REORDER_S`. Buses are numbered in the robot file's
order: log channel 1 (ASC/BLF; python-can reads it back as channel 0) is the first bus.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
import math
import threading
import time
from pathlib import Path

import can

log = logging.getLogger(__name__)

SUFFIXES = (".asc", ".blf", ".log")
REORDER_S = 0.5          # frames are held this long (in their own time) to be written in stamp order


def check_path(path: str | Path) -> Path:
    """A log file name python-can writes: refuse others before the run starts (ValueError)."""
    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise ValueError(f"{path}: a CAN log must end in {', '.join(SUFFIXES)} (python-can's ASC, BLF or "
                         f"candump log), got {p.suffix or 'no suffix'!r}")
    return p


def asc_start(t: float) -> float:
    """The start of an ASC file's measurement for a first frame at t: t to the millisecond, the
    header's resolution, and never with fewer than 100 ms. python-can 4.6's ASCWriter writes the
    header's milliseconds without zero padding (33 ms as ".33", read back as 330 ms): a start of
    .000-.099 s is moved to .999 of the second before, so the header says exactly what it means."""
    ms = math.floor(t * 1000.0) / 1000.0
    if ms % 1.0 < 0.0995:
        ms = math.floor(t) - 0.001
    return ms


class CanLog:
    """Frames queued by taps on the control thread, written by a thread of the log's own."""

    def __init__(self, path: str | Path, lockstep: bool = False, flush_s: float = 0.05):
        self.path = check_path(path)
        self.lockstep = lockstep
        self.flush_s = flush_s
        self._q: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: can.Listener | None = None
        self._epoch0 = time.time()
        self._held: list = []                  # heap of (timestamp, seq, message) not yet written
        self._seq = itertools.count()
        self._newest = -float("inf")
        self.written = 0
        self.errors = 0
        self.channels: list[str] = []
        self._tapped: list = []
        self._periodic: list = []

    # -------------------------------------------------------------- taps (control thread)
    def tap_for(self, channel: int):
        """A BusIO tap for the bus numbered `channel`: one deque append per frame, nothing else."""
        append = self._q.append
        now = time.time

        def tap(msg: can.Message, received: bool) -> None:
            # the stamp now: a frame object sent again later (a keepalive) gets a new one
            append((now(), channel, msg, received, msg.timestamp))
        return tap

    def periodic_tap_for(self, channel: int):
        """A tap for the frames a periodic producer sends on the bus numbered `channel` (any thread)."""
        tap = self.tap_for(channel)

        def sent(msg: can.Message) -> None:
            tap(msg, False)
        return sent

    # -------------------------------------------------------------- life
    def open(self) -> CanLog:
        self._writer = can.Logger(str(self.path))
        self._epoch0 = time.time()
        self._thread = threading.Thread(target=self._run, name="can-log", daemon=True)
        self._thread.start()
        return self

    def attach(self, buses: dict) -> None:
        """Tap every BusIO of a launched loop (daemon startup hook: before the control thread starts)."""
        self.channels = list(buses)
        for i, io in enumerate(buses.values()):
            tap = self.tap_for(i)
            io.taps.append(tap)
            self._tapped.append((io, tap))
            periodic = self.periodic_tap_for(i)        # SYNC from the bus's own producer
            io.periodic_taps.append(periodic)
            self._periodic.append((io, periodic))

    def _stamp(self, wall: float, stamp: float) -> float:
        if self.lockstep:
            return self._epoch0 + (stamp or 0.0)
        return stamp or wall     # stamped by the bus, or by BusIO.send as it went to the bus

    def _drain(self, everything: bool = False) -> None:
        q, held = self._q, self._held
        while q:
            wall, ch, msg, received, stamp = q.popleft()
            ts = self._stamp(wall, stamp)
            out = can.Message(timestamp=ts, arbitration_id=msg.arbitration_id,
                              is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                              is_error_frame=msg.is_error_frame, channel=ch, dlc=msg.dlc, data=bytes(msg.data),
                              is_fd=msg.is_fd, is_rx=received, bitrate_switch=msg.bitrate_switch,
                              error_state_indicator=msg.error_state_indicator)
            heapq.heappush(held, (ts, next(self._seq), out))
            self._newest = max(self._newest, ts)
        until = math.inf if everything else self._newest - REORDER_S
        w = self._writer
        assert w is not None                    # opened before any frame is taken
        while held and held[0][0] <= until:
            out = heapq.heappop(held)[2]
            if self.written == 0 and isinstance(w, can.ASCWriter):
                w.log_event("cdr-rt CAN log", asc_start(out.timestamp))
            try:
                w.on_message_received(out)
                self.written += 1
            except Exception:  # a full disk must not take the daemon down; say it once
                self.errors += 1
                if self.errors == 1:
                    log.exception("CAN log %s: writing failed", self.path)

    def _run(self) -> None:
        while not self._stop.wait(self.flush_s):
            self._drain()

    def close(self) -> None:
        """Write what is queued, close the file (daemon shutdown hook: after the safe stop)."""
        for io, tap in self._tapped:
            if tap in io.taps:
                io.taps.remove(tap)
        self._tapped.clear()
        for io, tap in self._periodic:
            if tap in io.periodic_taps:
                io.periodic_taps.remove(tap)
        self._periodic.clear()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._writer is not None:
            self._drain(everything=True)
            self._writer.stop()
            self._writer = None
            log.info("CAN log %s: %d frames", self.path, self.written)


__all__ = ["CanLog", "SUFFIXES", "check_path"]
