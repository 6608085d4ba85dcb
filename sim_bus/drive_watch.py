"""What every simulated drive did, and when: the truth a fault scenario is judged by, since the
service's own view may be the very thing that failed (`cdr-sim serve --watch` prints it)."""

from __future__ import annotations

import collections
import math
from typing import Any

from .firmware.base import Twin, TwinHook


def is_safe(twin: Twin) -> bool:
    """A drive in its safe state: no torque (disabled, faulted, idle), or, for a firmware whose timeout
    zeroes the command and keeps the motor mode (MIT), that timeout fired."""
    return not twin.torque_enabled or twin.timeout_fired()


def state_text(twin: Twin) -> str:
    return ", ".join(["torque on" if twin.torque_enabled else "torque off", *twin.state_parts()])


class _Watched(TwinHook):
    """DriveWatch's hook on drive i: after each period and each frame."""

    def __init__(self, watch: DriveWatch, i: int):
        self.watch, self.i = watch, i
        self._frames_in = 0

    def after_period(self, twin, t):
        self.watch._period(self.i, twin, t)

    def before_frame(self, twin, msg, t):
        self._frames_in = twin.frames_in

    def after_frame(self, twin, msg, t):
        # heard: a frame the drive took (its own ids; a bus carries every node's frames, and
        # another node's command after this one's last is not one this drive heard)
        if twin.frames_in != self._frames_in:
            self.watch.last_rx[self.i] = t
        self.watch._after(self.i, twin, t)


ZERO_TORQUE = 0.1       # [N m at the joint]: below this a motor-mode firmware produces no torque to speak of


class DriveWatch:
    """What every simulated drive did, at the instants it did it.

    Wraps the twins' on_period / on_frame (where the drives' timers fire and their frames
    arrive) and records each drive's transitions between its safe state (is_safe) and
    producing torque, with the simulated instant, the host-clock instant (time.monotonic:
    comparable across processes on one machine), and the time since the drive last heard a
    frame that feeds its command timeout (`last_command_rx`). For `window` seconds after each
    enable it records the largest joint step per period and the largest displacement: a jump at bring-up shows there.
    """

    def __init__(self, sim, window: float = 1.0):
        self.sim = sim
        self.window = window
        self.names = [j.name for j in sim.robot.joints]
        n = len(sim.twins)
        self.events: collections.deque = collections.deque()     # appended by the world's thread
        self.log: list[dict[str, Any]] = []
        self.safe = [is_safe(tw) for tw in sim.twins]
        self.initial = list(self.safe)
        self.last_rx = [-math.inf] * n
        self.max_torque = [0.0] * n
        self._window: list[dict[str, Any] | None] = [None] * n
        self._pending: list[tuple[float, float, str] | None] = [None] * n     # a drive that just produced torque
        for i, tw in enumerate(sim.twins):
            tw.hooks.append(_Watched(self, i))

    def _period(self, i: int, tw, t: float) -> None:
        self._after(i, tw, t)
        w = self._window[i]
        if w is not None:
            w["max_step_deg"] = max(w["max_step_deg"], abs(math.degrees(tw.q - w["_prev"])))
            w["max_displacement_deg"] = max(w["max_displacement_deg"], abs(math.degrees(tw.q - w["_q0"])))
            w["_prev"] = tw.q
            if t - w["t_enabled"] >= self.window - 1e-9:
                self._window[i] = None
                self._emit({k: v for k, v in w.items() if not k.startswith("_")})

    def _after(self, i: int, tw, t: float) -> None:
        tau = abs(tw.joint_torque())
        self.max_torque[i] = max(self.max_torque[i], tau)
        w = self._window[i]
        if w is not None:
            w["max_torque"] = max(w["max_torque"], tau)
        safe = is_safe(tw)
        pending = self._pending[i]
        if safe == self.safe[i]:
            # an enable undone at the same instant (MIT's safe state: a zero command, then exit motor
            # mode) never produced torque: it is not a re-enable
            self._pending[i] = None
            return
        if safe:
            self.safe[i] = True
            self._pending[i] = None
            self._emit(self._transition(i, tw, t, "safe"))
            self._window[i] = None
            return
        if tw.timeout_keeps_mode and tau <= ZERO_TORQUE:
            # a firmware that keeps its motor mode (MIT) leaves its zeroed state only by a command with
            # torque in it: the zero command the driver sends before it exits motor mode is not one
            return
        if pending is None:
            self._pending[i] = (t, tw.q, state_text(tw))
            return
        if t <= pending[0]:
            return
        # still producing torque a moment later: enabled since the pending instant
        t0, q0, state = pending
        self._pending[i] = None
        self.safe[i] = False
        ev = self._transition(i, tw, t0, "enabled")
        ev.update(state=state, q_deg=math.degrees(q0))
        self._emit(ev)
        self._window[i] = {"watch": "enabled_window", "joint": self.names[i], "index": i, "t_enabled": t0,
                           "monotonic": self.sim.host_time(t0), "window_s": self.window, "max_step_deg": 0.0,
                           "max_displacement_deg": abs(math.degrees(tw.q - q0)), "max_torque": tau, "_q0": q0,
                           "_prev": tw.q}

    def _transition(self, i: int, tw, t: float, what: str) -> dict[str, Any]:
        return {"watch": what, "joint": self.names[i], "index": i, "protocol": tw.protocol, "t": t,
                "monotonic": self.sim.host_time(t), "since_last_rx_s": t - self._heard(i, tw),
                "state": state_text(tw), "q_deg": math.degrees(tw.q)}

    def _heard(self, i: int, tw) -> float:
        """The instant the drive's own timeout runs from (its last command frame), else its last frame."""
        t = tw.last_command_rx()
        return self.last_rx[i] if t is None else t

    def _emit(self, ev: dict[str, Any]) -> None:
        self.log.append(ev)
        self.events.append(ev)

    def snapshot(self) -> dict[str, Any]:
        """Every drive now: position, safe state, torque (for a status line)."""
        sim = self.sim
        t = sim.t
        return {"watch": "state", "t": t, "monotonic": sim.host_time(t),
                "q_deg": [math.degrees(tw.q) for tw in sim.twins], "safe": list(self.safe),
                "torque": [tw.joint_torque() for tw in sim.twins], "state": [state_text(tw) for tw in sim.twins]}

    def safe_at(self, i: int, t: float) -> bool:
        """Was drive i in its safe state at simulated time t?"""
        safe = self.initial[i]
        for e in self.log:
            if e["index"] == i and e["watch"] in ("safe", "enabled") and e["t"] <= t:
                safe = e["watch"] == "safe"
        return safe

    def safe_times(self, after: float = -math.inf) -> list[float | None]:
        """Per drive, the first simulated instant at or after `after` it was in its safe state (None: never)."""
        out: list[float | None] = []
        for i in range(len(self.names)):
            if self.safe_at(i, after):
                out.append(after)
                continue
            ts = [e["t"] for e in self.log if e["index"] == i and e["watch"] == "safe" and e["t"] > after]
            out.append(min(ts) if ts else None)
        return out

    def enabled_after(self, t: float) -> list[dict[str, Any]]:
        """Re-enables (a drive leaving its safe state) at or after simulated time t."""
        return [e for e in self.log if e["watch"] == "enabled" and e["t"] >= t]
