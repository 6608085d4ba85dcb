"""The real-time simulated robot in a child process, so it does not share the control loop's
interpreter (and GIL). Frames cross a pipe as fixed-size records; the child sends each burst of
its work's frames as one message.

Used by `cdr_sim` with `process: true` in the bus options (the default run files do this).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import struct
import threading
import time
from collections.abc import Callable

import can

from .world import PeriodicFrames, SimRobot

REC = struct.Struct("<dIBB?8s")      # timestamp, arbitration id, channel index, dlc, extended, data
PERIODIC = struct.Struct("<IBddI")   # task id, channel index, period, start (time.monotonic), frame count
TASK = struct.Struct("<I")           # a task id
MODIFY = struct.Struct("<II")        # task id, frame count
# Messages on the pipe: a burst of frames (a multiple of REC.size), or one tagged by its first byte
# and sized so that it is never such a multiple: P (start a periodic task), U (its new frames),
# X (stop it), E (child -> parent: a frame a task sent). REC.size is 23; the tagged headers are 5, 9 or 26 bytes.


def pack(msg: can.Message, ch: int) -> bytes:
    d = bytes(msg.data)
    return REC.pack(msg.timestamp or 0.0, msg.arbitration_id, ch, len(d), msg.is_extended_id, d.ljust(8, b"\0"))


def unpack(b: bytes) -> tuple[int, can.Message]:
    ts, arb, ch, dlc, ext, data = REC.unpack(b)
    return ch, can.Message(timestamp=ts, arbitration_id=arb, data=data[:dlc], is_extended_id=ext)


class _Outbox:
    """In the child: the frames one burst of the world's work produced, on every channel, sent to
    the parent as one message (a SYNC's TPDOs of all drives: one write and one wake of the
    parent's reader, not one per frame)."""

    def __init__(self, conn):
        self.conn = conn
        self.lock = threading.Lock()
        self.records: list[bytes] = []
        self.echoes: list[bytes] = []     # frames the parent's periodic tasks sent here (the SYNC)

    def add(self, record: bytes) -> None:
        with self.lock:
            self.records.append(record)

    def echo(self, task_id: int, record: bytes) -> None:
        """A frame of a parent's periodic task as it went on the bus: the parent's other endpoints
        and the task's observers (the CAN log) see it, as in one process."""
        with self.lock:
            self.echoes.append(b"E" + TASK.pack(task_id) + record)

    def flush(self) -> None:
        with self.lock:
            # the SYNC first: the TPDOs it triggered in this burst come after it
            payloads = self.echoes + ([b"".join(self.records)] if self.records else [])
            self.records.clear()
            self.echoes.clear()
        for payload in payloads:
            try:
                self.conn.send_bytes(payload)
            except (OSError, EOFError):
                return


class _PipeEndpoint:
    """In the child: an endpoint on one channel whose frames go to the parent."""

    pumps = False      # its reads do not catch the world up (sim_bus.world.SimRobot.defer)

    def __init__(self, outbox: _Outbox, ch_index: int):
        self.outbox, self.ch = outbox, ch_index
        self.receive_own_messages = False

    def _push(self, msg: can.Message) -> None:
        self.outbox.add(pack(msg, self.ch))


def _child(conn, robot_cfg, case_cfg, period: float, channels: list[str]) -> None:
    # the child is a real-time process too: no cyclic garbage collection of the start-up's objects
    # in the middle of a period; it keeps the default switch interval (docs/simulator.md: the loop's
    # short one here slows the parent's reads and writes)
    gc.collect()
    gc.freeze()
    sim = SimRobot(robot_cfg, case_cfg, period, realtime=True)
    outbox = _Outbox(conn)
    eps = [_PipeEndpoint(outbox, i) for i in range(len(channels))]
    for ch, ep in zip(channels, eps):
        sim.attach(ch, ep)
    sim.after_work.append(outbox.flush)
    conn.send_bytes(b"ready")      # first: the world's thread sends frames as soon as it runs
    sim.start()
    tasks: dict[int, PeriodicFrames] = {}
    try:
        while True:
            b = conn.recv_bytes()
            if len(b) % REC.size == 0:  # frames (no other message is a multiple of a record's size)
                for off in range(0, len(b), REC.size):
                    i, msg = unpack(b[off:off + REC.size])
                    sim.deliver(channels[i], msg, eps[i])
                continue
            if b == b"stop":
                break
            if b[:1] == b"P":           # a periodic transmit of the parent's: SYNC on the robot's clock
                tid, i, period, start, count = PERIODIC.unpack_from(b, 1)
                msgs = [unpack(b[1 + PERIODIC.size + k * REC.size:1 + PERIODIC.size + (k + 1) * REC.size])[1]
                        for k in range(count)]
                started = sim.send_periodic(channels[i], msgs, period, eps[i], start=start - sim.host_time(0.0))
                started.on_sent = lambda m, tid=tid, i=i: outbox.echo(tid, pack(m, i))
                tasks[tid] = started
                continue
            if b[:1] == b"U":           # new frames for a task, its instants kept (modify_data)
                tid, count = MODIFY.unpack_from(b, 1)
                running = tasks.get(tid)
                if running is not None:
                    running.msgs = [unpack(b[1 + MODIFY.size + k * REC.size:1 + MODIFY.size + (k + 1) * REC.size])[1]
                                 for k in range(count)]
                continue
            if b[:1] == b"X":
                stopped = tasks.pop(TASK.unpack_from(b, 1)[0], None)
                if stopped is not None:
                    stopped.stop()
    except (EOFError, OSError):
        pass
    finally:
        sim.stop()


class SimProcess:
    """Parent side: one child per simulated robot; SimBus endpoints share its pipe."""

    _by_channel: dict[str, SimProcess] = {}

    def __init__(self, robot_cfg, case_cfg, period: float):
        self.channels = [b.channel for b in robot_cfg.buses.values()]
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_child, args=(child, robot_cfg, case_cfg, period, self.channels),
                                name=f"sim-{robot_cfg.name}", daemon=True)
        self.proc.start()
        if not self.conn.poll(60) or self.conn.recv_bytes() != b"ready":
            raise can.CanInitializationError("the simulated robot's process did not start")
        self.lock = threading.Lock()
        self.queues: dict[int, list] = {i: [] for i in range(len(self.channels))}
        self.cv = threading.Condition()
        self.endpoints: dict[int, list] = {i: [] for i in range(len(self.channels))}
        self._stop = threading.Event()
        self.reader = threading.Thread(target=self._read, name="sim-pipe", daemon=True)
        self.reader.start()
        for ch in self.channels:
            SimProcess._by_channel[ch] = self
        self.realtime = True
        self._next_task = 0
        self.tasks: dict[int, ProcessPeriodic] = {}

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                if not self.conn.poll(0.1):
                    continue
                b = self.conn.recv_bytes()
            except (EOFError, OSError):
                break
            if len(b) % REC.size and b[:1] == b"E":                 # a frame one of our tasks sent
                (tid,) = TASK.unpack_from(b, 1)
                i, msg = unpack(b[1 + TASK.size:1 + TASK.size + REC.size])
                task = self.tasks.get(tid)
                for ep in self.endpoints[i]:
                    if task is None or ep is not task.sender:
                        ep._push(msg)
                if task is not None and task.on_sent is not None:
                    task.on_sent(msg)
                continue
            for off in range(0, len(b) - REC.size + 1, REC.size):     # a burst of records
                i, msg = unpack(b[off:off + REC.size])
                for ep in self.endpoints[i]:
                    ep._push(msg)

    def attach(self, channel: str, endpoint) -> None:
        self.endpoints[self.channels.index(channel)].append(endpoint)

    def detach(self, channel: str, endpoint) -> None:
        eps = self.endpoints[self.channels.index(channel)]
        if endpoint in eps:
            eps.remove(endpoint)

    def deliver(self, channel: str, msg: can.Message, sender) -> None:
        self.deliver_many(channel, [msg], sender)

    def deliver_many(self, channel: str, msgs: list[can.Message], sender) -> None:
        """Frames sent together on `channel`: one pipe write (the child takes a message whose size is
        a multiple of a record's as that many frames)."""
        if not msgs:
            return
        i = self.channels.index(channel)
        now = time.time()                     # frame stamps are seconds since the epoch (python-can's)
        eps = [ep for ep in self.endpoints[i] if ep is not sender]
        for msg in msgs:
            msg.timestamp = now
            for ep in eps:
                ep._push(msg)
        payload = b"".join(pack(msg, i) for msg in msgs)
        with self.lock:
            self.conn.send_bytes(payload)

    def send_periodic(self, channel: str, msgs: list[can.Message], period: float, sender) -> ProcessPeriodic:
        """A periodic transmit done by the robot's process on its own clock (the native send_periodic
        of cdr_sim, across the pipe): starts 2 ms from now, an instant both processes agree on."""
        i = self.channels.index(channel)
        self._next_task += 1
        start = time.monotonic() + 0.002
        payload = b"P" + PERIODIC.pack(self._next_task, i, period, start, len(msgs)) + b"".join(
            pack(m, i) for m in msgs)
        task = ProcessPeriodic(self, self._next_task, msgs, period, start, sender, channel)
        self.tasks[task.task_id] = task
        with self.lock:
            self.conn.send_bytes(payload)
        return task

    def modify_periodic(self, task_id: int, msgs: list[can.Message]) -> None:
        """The task's frames from its next instant on, its instants kept."""
        i = self.channels.index(self.tasks[task_id].channel) if task_id in self.tasks else 0
        payload = b"U" + MODIFY.pack(task_id, len(msgs)) + b"".join(pack(m, i) for m in msgs)
        try:
            with self.lock:
                self.conn.send_bytes(payload)
        except (OSError, EOFError):
            pass

    def stop_periodic(self, task_id: int) -> None:
        self.tasks.pop(task_id, None)
        try:
            with self.lock:
                self.conn.send_bytes(b"X" + TASK.pack(task_id))
        except (OSError, EOFError):
            pass

    def unregister(self) -> None:
        self._stop.set()
        try:
            with self.lock:
                self.conn.send_bytes(b"stop")
        except (OSError, EOFError):
            pass
        self.proc.join(5)
        if self.proc.is_alive():
            self.proc.terminate()
        for ch in self.channels:
            SimProcess._by_channel.pop(ch, None)

    @classmethod
    def lookup(cls, channel: str) -> SimProcess | None:
        return cls._by_channel.get(channel)


class ProcessPeriodic:
    """The parent's handle on a periodic transmit running in the robot's process."""

    def __init__(self, proc: SimProcess, task_id: int, msgs, period: float, start: float, sender, channel: str = ""):
        self.proc, self.task_id, self.messages, self.period = proc, task_id, msgs, period
        self.start_time = start              # time.monotonic of the first frame
        self.sender, self.channel = sender, channel
        self.on_sent: Callable[[can.Message], None] | None = None     # each frame as it went on the bus

    def modify(self, msgs: list[can.Message]) -> None:
        self.messages = msgs
        self.proc.modify_periodic(self.task_id, msgs)

    def stop(self) -> None:
        self.proc.stop_periodic(self.task_id)
