"""drivers/bus_io.py: a SYNC producer on python-can's own thread that cannot send makes the bus
broken (the loop's bus fault), and stops, instead of dying with an unhandled thread exception
while the loop believes SYNC still runs (seen when a socketcand server went away)."""

import threading

import can
import pytest

from drivers.bus_io import BusIO


class SyncDrive:
    """The two things BusIO asks of a drive about SYNC."""

    needs_sync = True

    def sync_counter(self) -> int:
        return 0


class FailingBus(can.BusABC):
    """Sends `ok` frames, then fails as a socketcand client does when its server is gone."""

    def __init__(self, ok: int):
        super().__init__(channel="failing")
        self.ok = ok
        self.sent = 0
        self.failed = threading.Event()

    def send(self, msg, timeout=None):
        if self.sent >= self.ok:
            self.failed.set()
            raise BrokenPipeError(32, "Broken pipe")
        self.sent += 1

    def _recv_internal(self, timeout):
        return None, False


@pytest.mark.parametrize("ok", [3, 0])      # 0: it fails at its very first frame, as it starts
def test_a_sync_thread_that_cannot_send_breaks_the_bus_and_stops(ok):
    bus = FailingBus(ok=ok)
    io = BusIO("failing", bus, [SyncDrive()])
    errors = []
    old_hook = threading.excepthook
    threading.excepthook = lambda args: errors.append(args.exc_value)
    try:
        io.start_sync(0.001, 0.0)
        assert bus.failed.wait(5.0)
        task = io.sync_task
        task.thread.join(5.0)
        assert not task.thread.is_alive()
    finally:
        threading.excepthook = old_hook
        io.stop_sync()
        bus.shutdown()
    assert io.broken
    assert "SYNC producer: BrokenPipeError" in io.last_error
    assert errors == []
    assert bus.sent == ok
