"""Supervision beyond the drivers' own checks: the host, the bus itself, and numbers a talking drive gets wrong.

The loop calls every monitor's `check(rec)` once per cycle, in its safety stage (while no fault
is latched); each returns the faults it sees as (cause, joint index or name or None, detail,
values). `status()` goes into the daemon's status under "monitors". Frames reach the monitors
through one `BusTap` per bus (`BusIO.taps`): it counts and returns, nothing else.

What each monitor decides, and from what (docs/reliability.md has the physics and the numbers):

- HostStall: the loop woke later than the drives' own timeouts allow. By then every drive with
  a drive-side timeout has stopped itself (CiA 402 RPDO deadline, ODrive watchdog, MIT firmware
  timeout); a loop that picked up where it was would start them again (an MIT motor applies the
  next command it gets). A frozen daemon (SIGSTOP, a VM pause) latches this in its first cycle.
- BusErrors: SocketCAN error frames (CAN_ERR_* of linux/can/error.h in the arbitration id):
  counted by class; bus-off latches at once, a rate above the configured one latches, an
  error-passive interface is reported (or latches, if configured).
- BusLoad: the load the bus actually carries, frames in and out, in bits with worst-case
  stuffing (drivers.busload) over a window, against the admission figure of the robot file;
  above the limit (default the bus's max_load) it latches: a babbling node.
- SecondMaster: a frame with an id this service transmits (SYNC, NMT, a drive's command) that
  another node sent. On SocketCAN our own SYNC producer's frames come back to us flagged as
  local (python-can Message.is_rx False, MSG_DONTROUTE): those are checked against what we
  produced; any frame of our ids from another node (is_rx True) is someone else's.
- DriveNumbers: a position that does not move as the drive's own velocity says it does (where a
  velocity is reported: MIT, ODrive, CiA 402 with 0x606C mapped); a torque actual (CiA 402
  0x6077, MIT) that disagrees with the command for N samples (a drive in current limit).
"""

from __future__ import annotations

import collections
import math
import operator
from collections.abc import Iterable, Sequence
from typing import Any

import can
import numpy as np

from cdr_rt.config.supervision import SupervisionConfig
from cdr_rt.controllers.kernel import layout, row_kernel
from drivers.busload import bus_loads, frame_bits
from drivers.cia402 import SYNC_ID
from drivers.watchdogs import drive_timeouts

# ------------------------------------------------------------------ fault causes (stable strings)
HOST_STALL = "host_stall"
LOOP_RATE = "loop_rate"
BUS_OFF = "bus_off"
BUS_ERROR_RATE = "bus_error_rate"
BUS_ERROR_PASSIVE = "bus_error_passive"
BUS_OVERLOAD = "bus_overload"
SECOND_MASTER = "second_master"
POSITION_VELOCITY_MISMATCH = "position_velocity_mismatch"
TORQUE_MISMATCH = "torque_mismatch"
CAUSES = (HOST_STALL, LOOP_RATE, BUS_OFF, BUS_ERROR_RATE, BUS_ERROR_PASSIVE, BUS_OVERLOAD, SECOND_MASTER,
          POSITION_VELOCITY_MISMATCH, TORQUE_MISMATCH)
# After each of these the measured state (or the drives' obedience to it) cannot be trusted:
# the 'hold' reaction must escalate to 'disable' (cdr_rt.rt.reactions.reaction_for reads both this and
# cdr_rt.rt.safety.NO_FEEDBACK).
NO_FEEDBACK_CAUSES = frozenset(CAUSES)

# ------------------------------------------------------------------ linux/can/error.h
CAN_ERR_TX_TIMEOUT = 0x001      # TX timeout (by netdevice driver)
CAN_ERR_LOSTARB = 0x002         # lost arbitration / data[0]
CAN_ERR_CRTL = 0x004            # controller problems / data[1]
CAN_ERR_PROT = 0x008            # protocol violations / data[2..3]
CAN_ERR_TRX = 0x010             # transceiver status / data[4]
CAN_ERR_ACK = 0x020             # received no ACK on transmission
CAN_ERR_BUSOFF = 0x040          # bus off
CAN_ERR_BUSERROR = 0x080        # bus error (may flood!)
CAN_ERR_RESTARTED = 0x100       # controller restarted
CAN_ERR_CNT = 0x200             # TX error counter / data[6], RX error counter / data[7]
ERROR_CLASSES = {CAN_ERR_TX_TIMEOUT: "tx_timeout", CAN_ERR_LOSTARB: "lost_arbitration", CAN_ERR_CRTL: "controller",
                 CAN_ERR_PROT: "protocol", CAN_ERR_TRX: "transceiver", CAN_ERR_ACK: "no_ack",
                 CAN_ERR_BUSOFF: "bus_off", CAN_ERR_BUSERROR: "bus_error", CAN_ERR_RESTARTED: "restarted",
                 CAN_ERR_CNT: "counters"}
# data[1] of CAN_ERR_CRTL
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40      # recovered to error-active state
# data[2] of CAN_ERR_PROT
CAN_ERR_PROT_BIT = 0x01
CAN_ERR_PROT_FORM = 0x02
CAN_ERR_PROT_STUFF = 0x04
CAN_ERR_PROT_BIT0 = 0x08
CAN_ERR_PROT_BIT1 = 0x10
CAN_ERR_PROT_OVERLOAD = 0x20
CAN_ERR_PROT_ACTIVE = 0x40
CAN_ERR_PROT_TX = 0x80

_BITS = [frame_bits(n) for n in range(9)]            # 11-bit ids, worst-case stuffing
_BITS_EXT = [b + 25 for b in _BITS]                  # 29-bit ids: 20 more bits, about 5 more stuff bits


def describe_error_frame(msg: can.Message) -> str:
    """An error frame in words: its classes, the controller state, the error counters."""
    cls = msg.arbitration_id & 0x1FFFFFFF
    names = [n for bit, n in ERROR_CLASSES.items() if cls & bit] or [f"0x{cls:X}"]
    d = bytes(msg.data).ljust(8, b"\0")
    extra = []
    if cls & CAN_ERR_CRTL:
        crtl = [n for bit, n in ((CAN_ERR_CRTL_RX_OVERFLOW, "rx overflow"), (CAN_ERR_CRTL_TX_OVERFLOW, "tx overflow"),
                                 (CAN_ERR_CRTL_RX_WARNING, "rx warning"), (CAN_ERR_CRTL_TX_WARNING, "tx warning"),
                                 (CAN_ERR_CRTL_RX_PASSIVE, "rx passive"), (CAN_ERR_CRTL_TX_PASSIVE, "tx passive"),
                                 (CAN_ERR_CRTL_ACTIVE, "error-active")) if d[1] & bit]
        extra.append("controller " + ("/".join(crtl) or "unspecified"))
    if cls & CAN_ERR_PROT:
        prot = [n for bit, n in ((CAN_ERR_PROT_BIT, "bit"), (CAN_ERR_PROT_FORM, "form"), (CAN_ERR_PROT_STUFF, "stuff"),
                                 (CAN_ERR_PROT_BIT0, "bit0"), (CAN_ERR_PROT_BIT1, "bit1"),
                                 (CAN_ERR_PROT_OVERLOAD, "overload")) if d[2] & bit]
        extra.append("protocol " + ("/".join(prot) or "unspecified") + (" (tx)" if d[2] & CAN_ERR_PROT_TX else ""))
    if cls & CAN_ERR_CNT:
        extra.append(f"tx errors {d[6]}, rx errors {d[7]}")
    return f"error frame {'+'.join(names)}" + (f": {', '.join(extra)}" if extra else "") + f" [{d.hex(' ')}]"


def describe_frame(msg: can.Message) -> str:
    ident = f"0x{msg.arbitration_id:08X}" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}"
    return f"frame {ident} [{len(msg.data)}] {bytes(msg.data).hex(' ')}"


# ------------------------------------------------------------------ the frames of one bus

class BusTap:
    """One bus's frames, counted as BusIO passes them (in and out): one call per frame, cheap.

    Counts frames and their worst-case bits, error frames by class and the interface state
    they announce, and frames with an id this service transmits that come back: from this
    host (`is_rx` False: SocketCAN's local echo) or from another node (`is_rx` True).
    """

    def __init__(self, io, bitrate: int):
        self.io = io
        self.name = io.name
        self.bitrate = bitrate
        self.drivers = list(io.drivers)
        self.frames = 0
        self.bits = 0
        self.stamp = 0.0                     # the newest received frame's own timestamp (0: none stamped)
        self.error_frames = 0
        self.error_counts: dict[str, int] = {}
        self.bus_off = False
        self.bus_offs = 0
        self.restarts = 0
        self.passive = False
        self.warning = False
        self.counters = (0, 0)               # tx, rx error counters the interface reported last
        self.last_error: str | None = None
        self.sent: dict[int, int] = {}       # our ids -> frames we sent (BusIO.send, after success)
        self.echo: dict[int, int] = {}       # our ids -> frames that came back from this host
        self.foreign = 0                     # frames of our ids from another node
        self.foreign_last: str | None = None
        if io.needs_sync:
            self.sent[SYNC_ID] = 0           # the periodic producer's frames never pass BusIO.send
        self._bus = io.bus

    def __call__(self, msg: can.Message, received: bool) -> None:
        n = len(msg.data)
        self.frames += 1
        if not msg.is_error_frame:
            self.bits += (_BITS_EXT if msg.is_extended_id else _BITS)[n if n <= 8 else 8]
        aid = msg.arbitration_id
        if not received:
            self.sent[aid] = self.sent.get(aid, 0) + 1
            return
        ts = msg.timestamp
        if ts > self.stamp:
            self.stamp = ts
        if msg.is_error_frame:
            self._error(msg)
            return
        if aid in self.sent and not msg.is_extended_id and not self._owned(msg):
            # a SYNC of ours run by the endpoint comes back received: counted as an echo, whose
            # rate against our producer's still shows a second master's SYNC
            if msg.is_rx and not (aid == SYNC_ID and self.io.sync_in_endpoint):
                self.foreign += 1
                self.foreign_last = describe_frame(msg)
            else:
                self.echo[aid] = self.echo.get(aid, 0) + 1

    def _owned(self, msg: can.Message) -> bool:
        # a drive that answers on the id of the request (ODrive Get_Version) answers, it does not command
        return any(d.owns(msg) for d in self.drivers)

    def _error(self, msg: can.Message) -> None:
        self.error_frames += 1
        cls = msg.arbitration_id & 0x1FFFFFFF
        for bit, name in ERROR_CLASSES.items():
            if cls & bit:
                self.error_counts[name] = self.error_counts.get(name, 0) + 1
        d = bytes(msg.data).ljust(8, b"\0")
        if cls & CAN_ERR_BUSOFF:
            self.bus_off = True
            self.bus_offs += 1
        if cls & CAN_ERR_RESTARTED:
            self.bus_off = False
            self.restarts += 1
        if cls & CAN_ERR_CRTL:
            if d[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self.passive = True
            if d[1] & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                self.warning = True
            if d[1] & CAN_ERR_CRTL_ACTIVE:
                self.passive = self.warning = False
        if cls & CAN_ERR_CNT:
            self.counters = (d[6], d[7])
        self.last_error = describe_error_frame(msg)

    def reopened(self) -> bool:
        """Has BusIO replaced its bus (an explicit reset reconnected it)? A fresh interface is
        not in the old one's bus-off or error-passive state."""
        if self.io.bus is self._bus:
            return False
        self._bus = self.io.bus
        self.bus_off = self.passive = self.warning = False
        return True

    @property
    def state(self) -> str:
        return "bus-off" if self.bus_off else "error-passive" if self.passive else \
            "error-warning" if self.warning else "error-active"


# The rate monitors sample their counters every this many cycles (and the error count on every change).
SAMPLE_EVERY = 10


class _Window:
    """Cumulative counters sampled once per check, so a rate over a time window is one subtraction.

    Spans `window` seconds of the loop's clock; after a stall the span covers the stall too, so
    the frames that queued during it are not read as a burst."""

    def __init__(self, window: float, period: float, width: int):
        self.window = window
        self._full = window * (1 - 1e-9)             # (k T sums round)
        self.ring: collections.deque = collections.deque(maxlen=max(2, int(math.ceil(window / period)) + 2))
        self.width = width

    def reset(self) -> None:
        self.ring.clear()

    def add(self, t: float, values: Sequence[float], partial: bool = False) -> tuple[float, tuple] | None:
        """Record the counters at time t; return (span, increments) over the last window once it is
        full (or at once with `partial`: a count over less than the window is a lower bound of the
        count over the window, which is what a limit on counts needs)."""
        ring, full = self.ring, self._full
        ring.append((t, tuple(values)))
        while len(ring) > 2 and t - ring[1][0] >= full:
            ring.popleft()
        t0, v0 = ring[0]
        span = t - t0
        if span < full and not partial:
            return None
        return span, tuple(map(operator.sub, values, v0))   # a few numbers: no numpy call


# ------------------------------------------------------------------ monitors

class Monitor:
    """The interface the loop calls (cdr_rt.rt.loop: check in the safety stage, status for the daemon)."""

    def check(self, rec) -> list[tuple[str, Any, str, dict]]:  # pragma: no cover - interface
        raise NotImplementedError

    def reset(self) -> None:
        """The loop (re)starts its schedule (ControlLoop.begin: the first start, a reset after a
        fault): windows and comparisons start afresh. The cycle counter goes on across a reset,
        so a monitor cannot tell a restart from it."""

    def status(self) -> dict:  # pragma: no cover - interface
        return {}


class HostStall(Monitor):
    """The loop woke after the drives' own timeouts had stopped them: never just pick up again."""

    def __init__(self, limit: float, why: str):
        self.limit = limit
        self.why = why
        self.worst = 0.0
        self.tripped = 0

    def check(self, rec):
        d = rec.wake_delay
        if d > self.worst:
            self.worst = d
        if d <= self.limit:
            return []
        self.tripped += 1
        return [(HOST_STALL, None, f"the loop woke {d * 1e3:.0f} ms late (limit {self.limit * 1e3:.0f} ms: "
                 f"{self.why}): the drives have stopped on their own timeouts; motion resumes only after a reset",
                 {"wake_delay_s": d, "limit_s": self.limit})]

    def status(self) -> dict:
        return {"limit_s": self.limit, "worst_wake_delay_s": self.worst, "tripped": self.tripped}


class LoopRate(Monitor):
    """The host keeps the loop's rate: of the periods of the last window, at least `min_fraction` ran.

    A host that runs only some of the cycles (a CPU-starved or throttled PC, each wake several
    milliseconds late and the periods in between skipped) runs a law tuned for its period at an
    irregular fraction of it; measured on this project's VM under CPU starvation, the elbow's TDE
    loop then lost stability within seconds (docs/reliability.md). Stop with this cause first."""

    def __init__(self, min_fraction: float, window: float, period: float):
        self.min_fraction = min_fraction
        self.T = period
        self.win = _Window(window, period * SAMPLE_EVERY, 1)
        self.ran = 0
        self.last_t = -math.inf
        self.worst = 1.0

    def check(self, rec):
        self.ran += 1
        if self.ran % SAMPLE_EVERY:
            return []
        t = rec.t
        if t - self.last_t > self.win.window:       # the loop did not check meanwhile (faulted)
            self.win.reset()
        self.last_t = t
        got = self.win.add(t, (self.ran,))
        if got is None:
            return []
        span, (ran,) = got
        fraction = ran / max(span / self.T, 1.0)
        self.worst = min(self.worst, fraction)
        if fraction >= self.min_fraction:
            return []
        return [(LOOP_RATE, None, f"only {fraction:.0%} of the loop's {1 / self.T:g} Hz cycles ran over the last "
                 f"{span:.2f} s (limit {self.min_fraction:.0%}): the host does not keep the loop's rate (starved of "
                 f"CPU?), and the law is not run at the period it is tuned for",
                 {"fraction": fraction, "span_s": span})]

    def reset(self) -> None:
        self.win.reset()

    def status(self) -> dict:
        return {"min_fraction": self.min_fraction, "worst_fraction": self.worst}


class BusErrors(Monitor):
    """Error frames per bus: bus-off latches, a rate above the limit latches, error-passive is reported."""

    def __init__(self, taps: Sequence[BusTap], cfg: SupervisionConfig, period: float):
        self.taps = list(taps)
        self.cfg = cfg
        self.windows = [_Window(cfg.error_window_s, period, 1) for _ in self.taps]
        self.rate = [0.0] * len(self.taps)
        self._seen = [-1] * len(self.taps)      # the error-frame count at the last sample

    def reset(self) -> None:
        for w in self.windows:
            w.reset()
        self._seen = [-1] * len(self.taps)

    def check(self, rec):
        # The count is sampled when it changes (a limit latches in the cycle of the frame that
        # crosses it) and every SAMPLE_EVERY cycles: between samples it is constant, so the
        # increment over the window is exact; only the span (and the rate shown) is rounded up.
        periodic = rec.k % SAMPLE_EVERY == 0
        for i, tap in enumerate(self.taps):
            # only a bus with something to sample, a latched state or a new interface: elsewhere _look does nothing
            if periodic or tap.bus_off or tap.passive or tap.error_frames != self._seen[i] or \
                    tap.io.bus is not tap._bus:
                found = self._look(i, tap, rec, periodic)
                if found:
                    return found
        return []

    def _look(self, i: int, tap: BusTap, rec, periodic: bool) -> list:
        tap.reopened()
        got = None
        if periodic or tap.error_frames != self._seen[i]:
            self._seen[i] = tap.error_frames
            got = self.windows[i].add(rec.woke, (tap.error_frames,), partial=True)
        if got is not None and got[0] >= self.cfg.error_window_s * (1 - 1e-9):
            self.rate[i] = got[1][0] / got[0]
        if tap.bus_off:
            return [(BUS_OFF, None, f"bus {tap.name}: the interface went bus-off ({tap.last_error}); no frame "
                     f"of ours reaches the drives, their own timeouts stop them", {"bus": tap.name})]
        if got is not None and self.cfg.error_frames_max is not None and got[1][0] > self.cfg.error_frames_max:
            return [(BUS_ERROR_RATE, None, f"bus {tap.name}: {int(got[1][0])} error frames in "
                     f"{got[0] * 1e3:.0f} ms (limit {self.cfg.error_frames_max} in "
                     f"{self.cfg.error_window_s * 1e3:.0f} ms); last: {tap.last_error}",
                     {"bus": tap.name, "error_frames": int(got[1][0]), "window_s": got[0]})]
        if tap.passive and self.cfg.error_passive_fault:
            return [(BUS_ERROR_PASSIVE, None, f"bus {tap.name}: the interface is error-passive "
                     f"({tap.last_error})", {"bus": tap.name})]
        return []

    def status(self) -> dict:
        return {tap.name: {"error_frames": tap.error_frames, "per_s": round(self.rate[i], 1), "state": tap.state,
                           "by_class": dict(tap.error_counts), "bus_offs": tap.bus_offs, "restarts": tap.restarts,
                           "tx_rx_error_counters": list(tap.counters), "last": tap.last_error}
                for i, tap in enumerate(self.taps)}


class BusLoad(Monitor):
    """The load each bus carries (our frames and everybody's), against the robot file's admission figure."""

    def __init__(self, taps: Sequence[BusTap], admitted: dict[str, Any], cfg: SupervisionConfig, period: float):
        self.taps = list(taps)
        self.admitted = admitted                     # bus name -> drivers.busload.BusLoad
        self.cfg = cfg
        self.windows = [_Window(cfg.load_window_s, period, 3) for _ in self.taps]
        self.now = [(0.0, 0.0, 0.0)] * len(self.taps)      # frames/s, bits/s, load
        self.peak = [0.0] * len(self.taps)
        self._next = 0                       # the cycle of the next sample

    def limit(self, tap: BusTap) -> float:
        if self.cfg.load_fault is not None:
            return self.cfg.load_fault
        a = self.admitted.get(tap.name)
        return a.limit if a is not None else 0.8

    def _sync_bits(self, tap: BusTap) -> float:
        """Bits/s of our periodic SYNC producer, whose frames never pass BusIO (unless this host echoes them)."""
        io = tap.io
        if io.sync_task is None or not io.sync_period or tap.echo.get(SYNC_ID):
            return 0.0
        src = io.sync_source
        return _BITS[1 if src is not None and src.overflow else 0] / io.sync_period

    def reset(self) -> None:
        for w in self.windows:
            w.reset()
        self._next = 0

    def check(self, rec):
        # a load over a window of load_window_s (100 ms), judged every SAMPLE_EVERY cycles: a babbling
        # node is caught as soon, give or take those cycles, at a tenth of the cost per cycle
        if rec.k < self._next:
            return []
        self._next = rec.k + SAMPLE_EVERY
        out = []
        for i, tap in enumerate(self.taps):
            got = self.windows[i].add(rec.woke, (tap.frames, tap.bits, tap.stamp))
            if got is None:
                continue
            span, (frames, bits, stamped) = got
            # The frames came in over `span` of this host's clock, but were on the bus over the span
            # of their own stamps (the interface's, or the simulated bus's instants): frames that
            # queued in an adapter, a socket or a simulator catching up arrive together without
            # having been a burst on the wire (arm12 in real time, 10 min: bus_overload at 81 %
            # measured on arrival, where 74.5 % is the most its own frames can be).
            if self.cfg.load_window_s < stamped < 10 * self.cfg.load_window_s:
                span = max(span, stamped)
            if span <= 0:
                continue
            bps = bits / span + self._sync_bits(tap)
            load = bps / tap.bitrate
            self.now[i] = (frames / span, bps, load)
            self.peak[i] = max(self.peak[i], load)
            limit = self.limit(tap)
            if limit > 0 and load > limit and not out:
                a = self.admitted.get(tap.name)
                out.append((BUS_OVERLOAD, None, f"bus {tap.name}: {100 * load:.0f} % of {tap.bitrate / 1e3:g} kbit/s "
                            f"({frames / span:.0f} frames/s) over {span * 1e3:.0f} ms, limit {100 * limit:.0f} %"
                            + (f"; our own traffic is admitted at {100 * a.load:.0f} %" if a else "")
                            + ": another node floods the bus (a babbling node)",
                            {"bus": tap.name, "load": load, "frames_per_s": frames / span, "limit": limit}))
        return out

    def status(self) -> dict:
        out = {}
        for i, tap in enumerate(self.taps):
            a = self.admitted.get(tap.name)
            fps, bps, load = self.now[i]
            out[tap.name] = {"frames_per_s": round(fps, 1), "bits_per_s": round(bps), "load": round(load, 4),
                             "peak_load": round(self.peak[i], 4), "bitrate": tap.bitrate,
                             "admitted_load": None if a is None else round(a.load, 4),
                             "limit": self.limit(tap)}
        return out


# SYNC frames of a producer run by the endpoint (socketcand's broadcast manager) that may still be
# on their way when a count begins: a frame there is now and then 5-15 ms late on this machine (the
# socketcand run file's feedback timeout is 20 periods for the same reason). A second master's SYNC
# at the same rate doubles the count within a few tens of periods all the same.
ENDPOINT_SYNC_IN_TRANSIT = 20
ENDPOINT_RECOUNT_S = 1.0       # [s] how long one count of an endpoint's SYNC runs before it restarts


class SecondMaster(Monitor):
    """Frames with our ids that we did not send: SYNC or NMT from another CANopen master, a drive's command."""

    def __init__(self, taps: Sequence[BusTap], cfg: SupervisionConfig):
        self.taps = list(taps)
        self.cfg = cfg
        self._base: list[tuple[float, dict[int, int], dict[int, int]] | None] = [None] * len(self.taps)
        self.detected: str | None = None

    def reset(self) -> None:
        self._base = [None] * len(self.taps)

    def check(self, rec):
        for i, tap in enumerate(self.taps):
            if tap.foreign:
                self.detected = f"bus {tap.name}: {tap.foreign} frame(s) with our ids from another node, last " \
                                f"{tap.foreign_last}"
                tap.foreign = 0
                if self.cfg.second_master_fault:
                    return [(SECOND_MASTER, None, self.detected + ": two masters on one bus, nobody knows who "
                             "commands the drives", {"bus": tap.name})]
            base = self._base[i]
            if base is None:
                self._base[i] = (rec.woke, dict(tap.echo), dict(tap.sent))
                continue
            if tap.echo:
                found = self._compare(i, tap, rec, base)
                if found:
                    return found
            io = tap.io
            if io.sync_task is not None and io.sync_in_endpoint and rec.woke - base[0] >= ENDPOINT_RECOUNT_S:
                # the endpoint's timer is another crystal (a socketcand host): a count that never
                # restarted would drift past any slack (50 ppm: 20 frames in under 7 minutes)
                self._base[i] = (rec.woke, dict(tap.echo), dict(tap.sent))
        return []

    def _compare(self, i: int, tap: BusTap, rec, base: tuple) -> list:
        """The frames of our ids that came back since the count began, against those we produced."""
        t0, echo0, sent0 = base
        for aid, n in tap.echo.items():
            echoed = n - echo0.get(aid, 0)
            allowed = tap.sent.get(aid, 0) - sent0.get(aid, 0)
            io = tap.io
            if aid == SYNC_ID and io.sync_task is not None and io.sync_period:
                allowed += int((rec.woke - t0) / io.sync_period) + 1 + self.cfg.echo_slack
                if io.sync_in_endpoint:      # the frames still on their way (TCP) when the count began
                    allowed += ENDPOINT_SYNC_IN_TRANSIT
            if echoed > allowed:
                where = "from the endpoint" if io.sync_in_endpoint else "from this host"
                self.detected = (f"bus {tap.name}: {echoed} frames with id 0x{aid:03X} {where} against "
                                 f"{allowed} we produced (another master "
                                 f"{'on the bus' if io.sync_in_endpoint else 'on this PC'})")
                self._base[i] = (rec.woke, dict(tap.echo), dict(tap.sent))
                if self.cfg.second_master_fault:
                    return [(SECOND_MASTER, None, self.detected, {"bus": tap.name, "id": aid})]
        return []

    def status(self) -> dict:
        return {"detected": self.detected,
                **{tap.name: {"our_ids": len(tap.sent), "echoed": sum(tap.echo.values())} for tap in self.taps}}


class DriveNumbers(Monitor):
    """Numbers from a drive that still talks: position against its own velocity, torque against the command.

    Both checks run as one compiled verdict over the joints (`_drive_numbers`) on preallocated
    state; only a hit is put into words here."""

    def __init__(self, drivers: Sequence, cfg: SupervisionConfig, period: float):
        self.drivers = list(drivers)
        self.names = [d.joint for d in self.drivers]
        n = len(self.drivers)
        self.cfg = cfg
        self.T = period
        self.pv_window = cfg.position_velocity_window_s
        self.tq_cycles = cfg.torque_mismatch_cycles
        self._pv = self.pv_window is not None
        self._window = float(self.pv_window) if self.pv_window is not None else 0.0
        self._ratio = float(cfg.torque_tolerance_ratio)
        self._cycles = int(self.tq_cycles) if self.tq_cycles is not None else 0
        self._st = np.zeros((n, len(_S)))
        pv_tol = np.asarray(cfg.position_velocity_tolerance_deg, float)
        self._st[:, _S.pv_tol] = np.radians(np.broadcast_to(pv_tol, (n,)))
        self._st[:, _S.tq_tol] = np.broadcast_to(np.asarray(cfg.torque_tolerance, float), (n,))
        self._vel = self._st[:, _S.vel]            # a view: the drives' velocities, gathered each cycle
        self._ix = np.zeros((n, len(_IX)), dtype=np.int64)
        # (stamp, position, velocity integral) of each joint's samples in the window, oldest at its head;
        # it grows where a window holds more samples (_grow), so no sample is ever dropped from it
        self._ring = np.zeros((n, max(4, int(math.ceil(self._window / period)) + 4), 3))
        self._feedback = [(i, d.feedback) for i, d in enumerate(self.drivers)]    # (as the read stage keeps them)
        self._rec = None
        self._args: tuple = ()
        self._warm()

    def _warm(self) -> None:
        """Compile (or load from numba's cache) the verdict now, not in the first control cycle."""
        n = len(self.drivers)
        z = np.zeros(n)
        _drive_numbers(np.zeros(n, dtype=np.bool_), z, z, z, z, self._st.copy(), self._ix.copy(), self._ring.copy(),
                       self._window, self._pv, self._ratio, self._cycles)

    @property
    def pv_worst(self) -> list[float]:
        """Per joint, the largest disagreement seen [rad]."""
        return self._st[:, _S.pv_worst].tolist()

    @property
    def tq_worst(self) -> list[float]:
        """Per joint, the largest torque disagreement seen [N m]."""
        return self._st[:, _S.tq_worst].tolist()

    @property
    def streak(self) -> list[int]:
        """Per joint, the consecutive fresh samples whose torque disagreed."""
        return self._ix[:, _IX.streak].tolist()

    def reset(self) -> None:
        self._ix[:, (_IX.count, _IX.has_last, _IX.streak)] = 0
        self._st[:, (_S.integral, _S.tau_prev)] = 0.0

    def check(self, rec):
        if self._pv:
            vel = self._vel
            for i, fb in self._feedback:
                vel[i] = fb.velocity
        if rec is not self._rec:
            self._bind(rec)
        code, i = _drive_numbers(*self._args)
        if code == _NONE:
            return []
        if code == _GROW:
            self._grow()
            return self.check(rec)
        return [self._finding(code, i)]

    def _bind(self, rec) -> None:
        """The verdict's arguments, for this record (preallocated, written in place every cycle)."""
        self._rec = rec
        self._args = (rec.fresh, rec.q_raw, rec.stamp, rec.tau_meas, rec.tau, self._st, self._ix, self._ring,
                      self._window, self._pv, self._ratio, self._cycles)

    def _finding(self, code: int, i: int) -> tuple[str, int, str, dict]:
        """A hit of _drive_numbers in words, from the numbers it left in st[i, _S.found:]."""
        a, b, c = self._st[i, _S.found:_S.found + 3].tolist()
        if code == _PV_HIT:
            moved, integrated, span = a, b, c
            return (POSITION_VELOCITY_MISMATCH, i,
                    f"position moved {math.degrees(moved):.2f} deg in {span * 1e3:.0f} ms while the drive's "
                    f"velocity integrates to {math.degrees(integrated):.2f} deg (tolerance "
                    f"{math.degrees(self._st[i, _S.pv_tol]):.2f} deg): a frozen encoder or position register, or "
                    f"(with a motor-side velocity) a cable that went slack",
                    {"moved_deg": math.degrees(moved), "integrated_deg": math.degrees(integrated), "window_s": span})
        m, sent, tol = a, b, c
        streak = int(self._ix[i, _IX.streak])
        return (TORQUE_MISMATCH, i,
                f"the drive reports {m:.2f} N m for {streak} samples while {sent:.2f} N m is "
                f"commanded (tolerance {tol:.2f} N m): a drive in current limit, or one that does not "
                f"follow its commands", {"reported": m, "commanded": sent, "samples": streak})

    def _grow(self) -> None:
        """Twice the ring's length, each joint's window kept in order from index 0."""
        ring, ix = self._ring, self._ix
        n, cap, _ = ring.shape
        out = np.zeros((n, 2 * cap, 3))
        for i in range(n):
            head, count = int(ix[i, _IX.head]), int(ix[i, _IX.count])
            out[i, :count] = ring[i, (head + np.arange(count)) % cap]
            ix[i, _IX.head] = 0
        self._ring = out
        self._rec = None                # the verdict's arguments name the new ring

    def status(self) -> dict:
        st, ix = self._st, self._ix
        return {name: {"position_velocity_worst_deg": round(math.degrees(st[i, _S.pv_worst]), 4),
                       "torque_worst_nm": round(float(st[i, _S.tq_worst]), 3), "torque_streak": int(ix[i, _IX.streak])}
                for i, name in enumerate(self.names)}


# DriveNumbers' state, one row per joint: the columns of its float array (found, found1, found2: a hit's
# three numbers: moved, integrated, span / reported, commanded, tolerance) ...
_S = layout("DriveNumbersState", "last_t", "last_v", "integral", "pv_worst", "pv_tol", "tau_prev", "tq_worst",
            "tq_tol", "vel", "found", "found1", "found2")
# ... and of its integer array: the ring's oldest entry and length, a last sample kept, the torque streak
_IX = layout("DriveNumbersCounts", "head", "count", "has_last", "streak")
_NONE, _PV_HIT, _TQ_HIT, _GROW = range(4)


@row_kernel
def _drive_numbers(fresh, q_raw, stamp, tau_meas, tau, st, ix, ring, window, pv, ratio, cycles):
    """(verdict, joint) of DriveNumbers over the fresh samples, in joint order, the first hit ending it:

    - position against velocity (pv): the trapezoidal integral of the drive's velocity over the
      samples' own stamps, against the position's change over the last `window` seconds (the
      oldest sample kept is the newest one at least `window` old); a gap in the stamps longer than
      the window (or backwards) starts the window afresh. A disagreement above the tolerance: _PV_HIT.
    - torque (cycles > 0, where pv found nothing): the reported torque against the command of last
      cycle or the one before, tolerance plus `ratio` of the larger; `cycles` consecutive samples
      outside it: _TQ_HIT.

    _GROW (nothing changed) where a ring could overflow: the caller grows it and asks again. The
    hit's numbers go into st[joint, _S.found:]; the command sent becomes the previous one in any case."""
    n = fresh.shape[0]
    cap = ring.shape[1]
    code, hit = _NONE, -1
    if pv:
        for i in range(n):
            if fresh[i] and ix[i, _IX.count] >= cap:
                return _GROW, i
        slack = window * (1 - 1e-9)                 # (k T sums round)
        for i in range(n):
            if not fresh[i]:
                continue
            v, q, t = st[i, _S.vel], q_raw[i], stamp[i]
            if not (math.isfinite(v) and math.isfinite(q) and math.isfinite(t)):
                continue
            if ix[i, _IX.has_last]:
                dt = t - st[i, _S.last_t]
                if dt > window or dt < 0:           # a gap: nothing to compare across it
                    ix[i, _IX.count] = 0
                    st[i, _S.integral] = 0.0
                elif dt > 0:
                    st[i, _S.integral] += 0.5 * (v + st[i, _S.last_v]) * dt
            st[i, _S.last_t], st[i, _S.last_v] = t, v
            ix[i, _IX.has_last] = 1
            head, count = ix[i, _IX.head], ix[i, _IX.count]
            k = (head + count) % cap
            ring[i, k, 0], ring[i, k, 1], ring[i, k, 2] = t, q, st[i, _S.integral]
            count += 1
            while count > 2 and t - ring[i, (head + 1) % cap, 0] >= window:
                head = (head + 1) % cap
                count -= 1
            ix[i, _IX.head], ix[i, _IX.count] = head, count
            t0 = ring[i, head, 0]
            if t - t0 < slack:
                continue
            moved, integrated = q - ring[i, head, 1], st[i, _S.integral] - ring[i, head, 2]
            err = abs(moved - integrated)
            if err > st[i, _S.pv_worst]:
                st[i, _S.pv_worst] = err
            if err > st[i, _S.pv_tol]:
                code, hit = _PV_HIT, i
                st[i, _S.found], st[i, _S.found + 1], st[i, _S.found + 2] = moved, integrated, t - t0
                break
    if code == _NONE and cycles > 0:
        for i in range(n):
            m = tau_meas[i]
            if not fresh[i] or not math.isfinite(m):
                continue
            # the drive reports the torque it applied at the sample: last cycle's command, or the one
            # before where that command missed its SYNC (min and max as Python's, also for a NaN)
            sent, prev = tau[i], st[i, _S.tau_prev]
            a, b = abs(m - sent), abs(m - prev)
            err = b if b < a else a
            a, b = abs(sent), abs(prev)
            tol = st[i, _S.tq_tol] + ratio * (b if b > a else a)
            if err > st[i, _S.tq_worst]:
                st[i, _S.tq_worst] = err
            if err <= tol:
                ix[i, _IX.streak] = 0
                continue
            ix[i, _IX.streak] += 1
            if ix[i, _IX.streak] >= cycles:
                code, hit = _TQ_HIT, i
                st[i, _S.found], st[i, _S.found + 1], st[i, _S.found + 2] = m, sent, tol
                break
    for i in range(n):
        st[i, _S.tau_prev] = tau[i]
    return code, hit


# ------------------------------------------------------------------ assembly

def stall_limit(run, cfg: SupervisionConfig) -> tuple[float, str]:
    """The wake delay that latches host_stall, and why that value."""
    T = run.loop.period
    if cfg.stall_limit_s is not None:
        return cfg.stall_limit_s, "supervision.stall_limit_s"
    timeouts = [(t.seconds, t.joint) for t in drive_timeouts(run.robot, T) if t.seconds is not None]
    if not timeouts:
        return 0.1, "no joint has a drive-side timeout; the default"
    s, joint = min(timeouts)
    return max(s - 2 * T, T), f"the drive-side timeout of joint {joint} ({s * 1e3:g} ms) less two periods"


def make_monitors(run, buses: dict, drivers: list) -> list:
    """The monitors a run configures (its `supervision:` section).

    Installs one BusTap on every BusIO (`io.taps`)."""
    cfg: SupervisionConfig = run.supervision
    T = run.loop.period
    taps = []
    for name, io in buses.items():
        bus_cfg = run.robot.buses.get(name)
        tap = BusTap(io, bus_cfg.bitrate if bus_cfg is not None else 1_000_000)
        io.taps.append(tap)
        taps.append(tap)
    admitted = {b.bus: b for b in bus_loads(run.robot, T)}
    monitors: list[Monitor] = []
    if cfg.stall_fault:
        monitors.append(HostStall(*stall_limit(run, cfg)))
    if cfg.rate_min_fraction:
        monitors.append(LoopRate(cfg.rate_min_fraction, cfg.rate_window_s, T))
    monitors += [BusErrors(taps, cfg, T), BusLoad(taps, admitted, cfg, T), SecondMaster(taps, cfg),
                 DriveNumbers(drivers, cfg, T)]
    return monitors


def taps_of(buses: Iterable) -> list[BusTap]:
    """The BusTaps make_monitors installed (for tests and tools)."""
    return [t for io in buses for t in io.taps if isinstance(t, BusTap)]


__all__ = ["BusErrors", "BusLoad", "BusTap", "CAUSES", "DriveNumbers", "HostStall", "LoopRate", "Monitor",
           "NO_FEEDBACK_CAUSES", "SecondMaster", "describe_error_frame", "describe_frame", "make_monitors",
           "stall_limit", "taps_of"]
