"""The black box: what the last seconds before a fault looked like, per cycle, kept for afterwards.

An operator who finds the robot stopped must be able to tell a correct stop (the host really
stalled past a drive's deadline) from a defect. The record stage writes one preallocated row per
cycle (no allocation, no I/O): the wake delay, the cycle time, each joint's feedback age and
stale count, the frames each bus received and the commands sent to it, the torque sent. When a
fault latches, the window is frozen; `report` (outside the control thread) turns it into the
per-cycle table and a digest with the fault's own evidence: for a drive that timed out, the
longest gap between our commands to its bus, against the drive's deadline.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cdr_rt.estimation import compiled
from cdr_rt.rt.record import CycleRecord

# Faults that a drive-side deadline (RPDO timeout, watchdog, heartbeat consumer) or a feedback
# watchdog decides: their evidence is the longest gap in the commands and in the feedback.
TIMEOUT_CAUSES = ("driver_fault", "stale_feedback", "bus_error", "host_stall")
# The drive faults that are deadlines, by the code the driver reports (drivers.*: CiA 402 EMCY
# 0x8250 RPDO timeout and 0x8130 heartbeat; ODrive's axis error WATCHDOG_TIMER_EXPIRED)
DEADLINE_CODES = {0x8250: "RPDO timeout", 0x8130: "heartbeat timeout"}
DEADLINE_BITS = {0x1000000: "watchdog timer expired"}


def deadline_fault(code: int | None, reason: str) -> str | None:
    """What deadline a drive fault is, or None if it is another fault (its reason says which)."""
    if code is None:
        return None
    if code in DEADLINE_CODES and ("EMCY" in reason or "heartbeat" in reason):
        return DEADLINE_CODES[code]
    return next((what for bit, what in DEADLINE_BITS.items() if code & bit and "WATCHDOG" in reason), None)


class BlackBox:
    """A ring of the last `seconds` of cycles for n joints on the named buses."""

    def __init__(self, joints: Sequence[str], buses: Sequence[str], period: float, seconds: float = 3.0,
                 deadlines: Sequence[float | None] = (), joint_bus: Sequence[int] = ()):
        self.joints, self.buses = list(joints), list(buses)
        self.T = period
        self.deadlines = list(deadlines) or [None] * len(self.joints)    # each drive's own timeout [s]
        self.joint_bus = list(joint_bus) or [0] * len(self.joints)
        n, b = len(self.joints), len(self.buses)
        self.cap = max(int(round(seconds / period)), 10)
        # columns: t, k, woke, wake_delay, cycle_s, host_s, then per joint age, stale, tau, then per bus in, out
        self._j0, self._b0 = 6, 6 + 3 * n
        self.width = 6 + 3 * n + 2 * b
        self.buf = np.full((self.cap, self.width), np.nan)
        self.written = 0
        self.received = np.zeros(b)               # each bus's frames in so far, filled by the loop
        self.handled = np.zeros(n)                # clock time each joint's newest frame was handled (the loop)
        self.frames_out = np.zeros(b)             # commands sent to each bus this cycle, filled by the loop
        self._received_before = np.zeros(b)
        z = np.zeros(n)
        _write(np.zeros((1, self.width)), 0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, z, np.zeros(n, dtype=np.int64), z,
               np.zeros(b), np.zeros(b), np.zeros(b))     # compile (or load) it now, not in the first cycle

    def write(self, rec: CycleRecord) -> None:
        """One row (the record stage, every cycle): the loop has filled `received` (each bus's
        cumulative count of frames in), `handled` (when each joint's newest frame was handled, on the
        loop's clock: its age at the wake is the feedback age) and `frames_out` (commands sent)."""
        _write(self.buf, self.written % self.cap, rec.t, rec.k, rec.woke, rec.wake_delay, rec.cycle_s, rec.sim_s,
               self.handled, rec.stale, rec.tau, self.received, self._received_before, self.frames_out)
        self.written += 1

    def freeze(self) -> np.ndarray:
        """The window's rows, oldest first (a copy: the ring goes on)."""
        w = self.written
        if w <= self.cap:
            return self.buf[:w].copy()
        i = w % self.cap
        return np.concatenate((self.buf[i:], self.buf[:i]))

    # ------------------------------------------------------------------ afterwards (not the control thread)
    def report(self, rows: np.ndarray, fault: dict[str, Any] | None, last_rows: int | None = None) -> dict[str, Any]:
        """The digest and the per-cycle table (all rows, or the last `last_rows`) of a frozen window."""
        n, nb = len(self.joints), len(self.buses)
        j0, b0 = self._j0, self._b0
        t = rows[:, 0]
        out: dict[str, Any] = {"window_s": float(t[-1] - t[0]) if len(t) else 0.0, "cycles": int(len(rows))}
        if not len(rows):
            return out
        wake = rows[:, 3]
        age = rows[:, j0:j0 + n]
        iw = int(np.nanargmax(wake))
        digest: dict[str, Any] = {
            "wake_delay_max_ms": float(wake[iw] * 1e3), "wake_delay_max_at_s": float(t[iw]),
            "wake_delay_p99_ms": float(np.nanpercentile(wake, 99) * 1e3),
            "cycle_max_ms": float(np.nanmax(rows[:, 4]) * 1e3),
            "host_cycle_max_ms": float(np.nanmax(rows[:, 5]) * 1e3),
            "feedback_age_max_ms": {self.joints[j]: _finite_ms(np.nanmax(age[:, j])) for j in range(n)},
            "command_gap_max_ms": {}, "feedback_gap_max_ms": {}}
        woke = rows[:, 2]
        for i, name in enumerate(self.buses):
            sent = woke[rows[:, b0 + nb + i] > 0]
            got = woke[rows[:, b0 + i] > 0]
            digest["command_gap_max_ms"][name] = _gap_ms(sent, woke[0], woke[-1])
            digest["feedback_gap_max_ms"][name] = _gap_ms(got, woke[0], woke[-1])
        if fault is not None:
            digest["evidence"] = self.evidence(fault, digest)
        out["digest"] = digest
        sel = rows if last_rows is None else rows[-last_rows:]
        cols: dict[str, Any] = {"t": sel[:, 0].tolist(), "cycle": sel[:, 1].astype(int).tolist(),
                                "wake_delay_ms": (sel[:, 3] * 1e3).round(4).tolist(),
                                "cycle_ms": (sel[:, 4] * 1e3).round(4).tolist()}
        for j, name in enumerate(self.joints):
            cols[f"{name}_feedback_age_ms"] = [_finite_ms(x) for x in sel[:, j0 + j]]
            cols[f"{name}_stale_cycles"] = sel[:, j0 + n + j].astype(int).tolist()
            cols[f"{name}_tau_nm"] = sel[:, j0 + 2 * n + j].round(6).tolist()
        for i, name in enumerate(self.buses):
            cols[f"{name}_frames_in"] = sel[:, b0 + i].astype(int).tolist()
            cols[f"{name}_commands_out"] = sel[:, b0 + nb + i].astype(int).tolist()
        out["per_cycle"] = cols
        return out

    def evidence(self, fault: dict[str, Any], digest: dict[str, Any]) -> dict[str, Any]:
        """For a timeout: the longest gap the drive could have seen against its deadline, and what that
        says (the host stalled past it: the stop was right; it did not: look at the path to the drive)."""
        cause, joint = fault.get("cause"), fault.get("joint")
        out: dict[str, Any] = {"cause": cause}
        if cause not in TIMEOUT_CAUSES:
            return out
        idx = self.joints.index(joint) if joint in self.joints else None
        buses = [self.buses[self.joint_bus[idx]]] if idx is not None else self.buses
        gap = max((float(digest["command_gap_max_ms"][b]) for b in buses), default=0.0)
        out["command_gap_max_ms"] = gap
        out["wake_delay_max_ms"] = digest["wake_delay_max_ms"]
        deadline: float | None = None
        own = self.deadlines[idx] if idx is not None else None
        if own is not None:
            deadline = float(own) * 1e3
        elif idx is None:
            known = [d for d in self.deadlines if d is not None]
            deadline = min(known) * 1e3 if known else None
        out["drive_deadline_ms"] = deadline
        kind = deadline_fault((fault.get("values") or {}).get("code"), str(fault.get("detail", "")))
        if cause == "host_stall":
            out["verdict"] = (f"the loop itself woke {digest['wake_delay_max_ms']:.1f} ms late: the host stalled "
                              f"(the drives' own deadlines stop them; a correct stop)")
        elif cause == "driver_fault" and kind is None:
            out["verdict"] = "not a deadline: the drive reports a fault of its own (its code and reason say which)"
        elif cause == "driver_fault" and deadline is not None:
            out["deadline"] = kind
            if gap >= deadline:
                out["verdict"] = (f"the host sent no command to bus {'/'.join(buses)} for {gap:.1f} ms, past the "
                                  f"drive's {deadline:g} ms deadline: a correct stop (the host stalled; longest "
                                  f"wake delay {digest['wake_delay_max_ms']:.1f} ms)")
            else:
                out["verdict"] = (f"the longest gap between our commands to bus {'/'.join(buses)} was {gap:.1f} ms, "
                                  f"under the drive's {deadline:g} ms deadline: the host did not stall past it; "
                                  f"the frames were held on their way to the drive, or the drive faulted for "
                                  f"another reason (its code says which)")
        return out


@compiled
def _write(buf, i, t, k, woke, wake, cycle_s, sim_s, handled, stale, tau, received, before, out):
    """Row i of the ring; the frames in are this cycle's (the count's step), the commands out reset."""
    n, nb = handled.shape[0], received.shape[0]
    row = buf[i]
    row[0], row[1], row[2], row[3], row[4], row[5] = t, k, woke, wake, cycle_s, cycle_s - sim_s
    for j in range(n):
        age = woke - handled[j]
        row[6 + j] = age if age > 0.0 else 0.0       # handled during this cycle's read: fresh
        row[6 + n + j] = stale[j]
        row[6 + 2 * n + j] = tau[j]
    b0 = 6 + 3 * n
    for b in range(nb):
        row[b0 + b] = received[b] - before[b]
        before[b] = received[b]
        row[b0 + nb + b] = out[b]
        out[b] = 0.0


def _finite_ms(x: float) -> float | None:
    return float(x * 1e3) if math.isfinite(x) else None


def _gap_ms(instants: np.ndarray, start: float, end: float) -> float:
    """The longest interval between consecutive instants, the last one to `end` included [ms]; none
    in the window: the whole window (the gap is at least that)."""
    if not len(instants):
        return float((end - start) * 1e3)
    return float(np.diff(np.append(instants, end)).max() * 1e3)


__all__ = ["BlackBox", "TIMEOUT_CAUSES"]
