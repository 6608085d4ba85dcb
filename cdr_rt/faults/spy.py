"""The bus spy every fault row runs: not one frame with a non-finite or over-limit torque may leave
the service. Each driver decodes its own torque commands (`Driver.commanded_torque`)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

from drivers.base import Driver


class TorqueSpy:
    """Decodes every torque command the service sends (a BusIO tap, or frames a second socketcand
    client sees): counts the frames whose torque is non-finite or beyond the joint's limit."""

    def __init__(self, drivers: Sequence[Driver], limits: Iterable[float]) -> None:
        self.drivers = list(drivers)
        self.limit = [float(lim) + max(d.torque_resolution(), 1e-9) for d, lim in zip(drivers, limits, strict=True)]
        self.frames = 0
        self.bad: list[str] = []
        self.max_abs = [0.0] * len(self.drivers)

    def _decode(self, msg) -> tuple[int, float] | None:
        for i, d in enumerate(self.drivers):
            tau = d.commanded_torque(msg)
            if tau is not None:
                return i, tau
        return None

    def __call__(self, msg, received: bool = False) -> None:
        if received or msg.is_error_frame:
            return
        got = self._decode(msg)
        if got is None:
            return
        i, tau = got
        self.frames += 1
        if not math.isfinite(tau) or abs(tau) > self.limit[i]:
            if len(self.bad) < 20:
                self.bad.append(f"joint {i}: {tau} N m in 0x{msg.arbitration_id:03X} {bytes(msg.data).hex(' ')}")
            else:
                self.bad.append("...")
        elif abs(tau) > self.max_abs[i]:
            self.max_abs[i] = abs(tau)

    def summary(self) -> dict[str, Any]:
        return {"spy_frames": self.frames, "spy_bad": len(self.bad), "spy_bad_frames": self.bad[:5],
                "spy_max_torque": max(self.max_abs, default=0.0)}
