"""One python-can bus and the drivers on it: the cyclic path (non-blocking drain, send, SYNC).

Every read and write of a bus goes through here, so a bus that fails (an interface gone
down, a socketcand server reset by peer, ENOBUFS) becomes a counted error or a `broken`
flag that the loop turns into a fault, never an exception inside the control cycle.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import can

from .base import BringupError, Driver, ProtocolError
from .watchdogs import sync_producer

log = logging.getLogger(__name__)

# How long an explicit reset may spend reconnecting a bus that vanished.
REOPEN_TIMEOUT = 3.0


class BusIO:
    """One python-can bus and the drivers on it."""

    def __init__(self, name: str, bus: can.BusABC, drivers: Iterable[Driver],
                 opener: Callable[[], can.BusABC] | None = None,
                 periodic: Callable[[list[can.Message], float], Any] | None = None):
        self.name = name
        self.bus = bus
        self.opener = opener          # reopens the bus after it vanished (explicit reset only)
        # a cyclic job run by the endpoint itself where python-can's interface would use a thread
        # of this process (drivers.cyclic: socketcand's BCM mode); bus.send_periodic otherwise
        self.periodic = periodic
        self.broken = False
        self.drivers = list(drivers)
        self.needs_sync = any(d.needs_sync for d in self.drivers)
        self.sync_source = sync_producer(self.drivers)     # SYNC frames (with the CiA 301 counter, if set)
        # a periodic SYNC producer (start_sync), or None: sync() sends one
        self.sync_task: can.broadcastmanager.CyclicSendTaskABC | None = None
        self.sync_period: float | None = None
        self.sync_phase_known = True  # False: the producer's first SYNC is not known on this side
        self.foreign = 0      # frames on the bus no driver of this robot owns (another master, the server's SYNC)
        self.rejected = 0
        self.received = 0
        self.send_errors = 0
        self.last_error: str | None = None
        self.protocol_errors: list[tuple[Driver, ProtocolError]] = []
        self.error_frames = 0
        # observers of every frame in (received=True) and out: a CAN traffic log, the bus supervisor.
        # Each must be cheap (the control thread calls them): queue the frame, count, return.
        self.taps: list[Callable[[can.Message, bool], None]] = []
        # observers of the frames the periodic producer sends (SYNC on cdr_sim's own clock), called
        # from the producer's thread with each frame stamped at its instant: never via send()
        self.periodic_taps: list[Callable[[can.Message], None]] = []

    def drain(self, now: float, limit: int = 1000) -> int:
        """Dispatch every waiting frame to its driver; never blocks (receive, in one loop)."""
        n = 0
        if self.broken:
            return n
        recv, dispatch = self.bus.recv, self.dispatch
        while n < limit:
            try:
                msg = recv(0.0)
            except (can.CanError, OSError) as exc:
                self._recv_failed(exc)
                return n
            if msg is None:
                return n
            dispatch(msg, now)
            n += 1
        return n

    def receive(self, timeout: float, now: float) -> bool:
        """Wait up to `timeout` for one frame and dispatch it. Every read of the bus goes through
        here (or drain): a bus that fails (a socketcand server reset by peer, an interface gone
        down) marks the bus broken, which the loop turns into a fault, instead of raising into the cycle."""
        if self.broken:
            return False
        try:
            msg = self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            self._recv_failed(exc)
            return False
        if msg is None:
            return False
        self.dispatch(msg, now)
        return True

    def _recv_failed(self, exc: Exception) -> None:
        self.broken = True
        self.last_error = f"{type(exc).__name__}: {exc}"

    def dispatch(self, msg: can.Message, now: float) -> None:
        self.received += 1
        for tap in self.taps:
            tap(msg, True)
        if msg.is_error_frame:          # SocketCAN's error frames: the supervisor's to judge
            self.error_frames += 1
            return
        for d in self.drivers:
            if d.owns(msg):
                try:
                    d.handle(msg, now)
                except ProtocolError as exc:
                    self.rejected += 1
                    self.protocol_errors.append((d, exc))
                return
        self.foreign += 1

    def send(self, msgs: Iterable[can.Message]) -> bool:
        """Every frame is stamped (seconds since the epoch) as it is handed to the bus, before the
        answer it may cause exists; a bus that stamps its frames itself (cdr_sim) overwrites it."""
        if type(msgs) is not list:
            msgs = list(msgs)
        taps = self.taps
        if taps:
            now = time.time()
            for m in msgs:
                m.timestamp = now
        # a bus class of ours that takes a cycle's frames at once (sim_bus.bus.SimBus.send_many); looked
        # up on the class, so a wrapper that forwards attributes (a spy, a logger) still sees each send
        many = getattr(type(self.bus), "send_many", None)
        if many is not None:
            try:
                many(self.bus, msgs)
            except (can.CanError, OSError) as exc:
                self._send_failed(exc)
                return False
            for m in msgs:
                for tap in taps:
                    tap(m, False)
            return True
        ok = True
        for m in msgs:
            try:
                self.bus.send(m, timeout=0.0)
                for tap in taps:
                    tap(m, False)
            except (can.CanError, OSError) as exc:  # ENOBUFS under load, a vanished socketcand server
                self._send_failed(exc)
                ok = False
        return ok

    def _send_failed(self, exc: Exception) -> None:
        self.send_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.broken = not isinstance(exc, can.CanOperationError) or "No buffer" not in str(exc)

    def reopen(self, timeout: float = REOPEN_TIMEOUT) -> None:
        """Replace a bus that vanished (a socketcand server that died) with a fresh connection.

        Bounded: opening a bus can block without limit (python-can's socketcand client waits
        for the server's handshake in a recv() with no timeout, and retries a refused connect
        for 10 s), so it runs in a helper thread; after `timeout` the reset fails with a clear
        reason and whatever that thread opens later is closed, never used.
        """
        if self.opener is None:
            raise BringupError(f"bus {self.name}: cannot reopen ({self.last_error})")
        try:
            self.bus.shutdown()
        except Exception:  # the old connection is gone anyway
            pass
        box: dict[str, Any] = {}
        lock = threading.Lock()
        answered = threading.Event()
        opener = self.opener

        def open_bus() -> None:
            try:
                bus = opener()
            except Exception as exc:  # reported below, in the caller's thread
                with lock:
                    box["error"] = exc
                answered.set()
                return
            with lock:
                late = box.get("abandoned", False)
                if not late:
                    box["bus"] = bus
            answered.set()
            if late:                   # the caller gave up on it: never used, closed
                bus.shutdown()

        threading.Thread(target=open_bus, name=f"reopen-{self.name}", daemon=True).start()
        answered.wait(timeout)
        with lock:
            if "bus" not in box and "error" not in box:
                box["abandoned"] = True
                raise BringupError(f"bus {self.name}: reconnect did not complete within {timeout:g} s (the "
                                   f"server accepted the connection but did not answer, or kept refusing it)")
        if "error" in box:
            raise BringupError(f"bus {self.name}: still unreachable: {box['error']}") from None
        self.bus = box["bus"]
        self.broken = False

    def start_sync(self, period: float, now: float) -> float | None:
        """Start a SYNC producer independent of the control thread (python-can's `send_periodic`:
        the kernel's broadcast manager on SocketCAN, the simulated robot's clock on cdr_sim, a
        python-can thread elsewhere; socketcand's broadcast manager where `periodic` says so).
        Returns the first SYNC's time on the loop's clock (`now` for a thread started here), or
        None where no drive on this bus needs SYNC or the producer runs elsewhere on a clock of
        its own (`sync_phase_known` False: the loop anchors on the drives' feedback)."""
        if not self.needs_sync:
            return None
        self.stop_sync()
        # with a SYNC counter the producer cycles through its frames (1..overflow); a broadcast
        # manager does that natively
        src = self.sync_source
        assert src is not None                   # needs_sync: a drive's SYNC counter made one
        frames = [src.frame() for _ in range(max(1, src.overflow))]
        self.sync_task = None
        if self.periodic is not None:
            try:
                self.sync_task = self.periodic(frames, period)
            except (can.CanError, OSError, ValueError, NotImplementedError) as exc:
                log.warning("bus %s: the endpoint cannot run the SYNC itself (%s: %s); python-can's "
                            "periodic transmit runs it instead", self.name, type(exc).__name__, exc)
        if self.sync_task is None:
            try:
                # started once its hooks are in place: python-can's thread that fails at its first
                # frames would otherwise die before it has an on_error to call
                task = self.bus.send_periodic(frames, period, autostart=False)
                if hasattr(task, "on_error"):     # python-can's own thread: its failure is a bus fault
                    task.on_error = self._sync_failed
                sent = getattr(task, "on_sent", None)
                if sent is not None:              # sim_bus.periodic: each SYNC as it goes on the bus
                    sent.append(self._periodic_sent)
                if isinstance(task, can.broadcastmanager.RestartableCyclicTaskABC):
                    task.start()                  # (a task without start() ran from its creation)
                self.sync_task = task
            except (can.CanError, OSError, NotImplementedError) as exc:
                self.sync_task = None
                self.last_error = f"SYNC producer: {type(exc).__name__}: {exc}"
                return None
        self.sync_period = period
        start = getattr(self.sync_task, "start_time", now)
        self.sync_phase_known = start is not None
        return start

    def _periodic_sent(self, msg: can.Message) -> None:
        for tap in self.periodic_taps:
            tap(msg)

    @property
    def sync_in_endpoint(self) -> bool:
        """Our SYNC is produced by the endpoint (socketcand's broadcast manager): its frames come
        back as received frames, like another node's, and are ours all the same."""
        return self.sync_task is not None and not self.sync_phase_known

    def _sync_failed(self, exc: Exception) -> bool:
        """python-can's producer thread could not send (a socketcand server gone, an interface
        down): the bus is broken (the loop faults on it) and the thread stops, instead of dying
        with an unhandled exception while the loop believes SYNC still runs."""
        self.last_error = f"SYNC producer: {type(exc).__name__}: {exc}"
        self.broken = True
        return False

    def stop_sync(self) -> None:
        if self.sync_task is not None:
            try:
                self.sync_task.stop()
            except (can.CanError, OSError):
                pass
            self.sync_task = None

    def sync(self) -> None:
        """One SYNC now, where no periodic producer runs (the loop then paces the drives itself)."""
        if self.sync_source is not None and self.sync_task is None:
            self.send([self.sync_source.frame()])
