"""MCAP recording (the `record` extra): JSON-schema messages that open in Foxglove.

Written by a thread outside the control loop: it drains the telemetry ring, encodes,
and flushes a chunk every `flush_s` (default 1 s), so a SIGKILL loses at most that much.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

STATE_TOPIC = "/cdr_rt/state"
FAULT_TOPIC = "/cdr_rt/fault"
EVENT_TOPIC = "/cdr_rt/event"


def _vec(n: int) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}


def state_schema(n: int) -> dict:
    props = {k: _vec(n) for k in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat")}
    props.update({"t": {"type": "number", "description": "loop time [s]"},
                  "cycle": {"type": "integer"},
                  "timing": {"type": "object", "properties": {k: {"type": "number"} for k in
                                                              ("wake", "read", "compute", "write", "cycle")}},
                  "fault": {"type": "boolean"}, "clamped": {"type": "integer"}, "unowned": {"type": "integer"}})
    return {"title": "cdr_rt.State", "type": "object", "properties": props,
            "description": "one control cycle: positions [rad], torques [N m], controller internals"}


EVENT_SCHEMA = {"title": "cdr_rt.Event", "type": "object",
                "properties": {"kind": {"type": "string"}, "detail": {"type": "string"},
                               "data": {"type": "object"}}}


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class Recorder:
    def __init__(self, path: str | Path, ring, flush_s: float = 1.0, config: dict | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.ring = ring
        self.n = ring.n
        self.flush_s = flush_s
        self._f = open(self.path, "wb")
        try:
            import zstandard  # noqa: F401
            comp = CompressionType.ZSTD
        except ImportError:  # pragma: no cover
            comp = CompressionType.NONE
        self.w = Writer(self._f, chunk_size=1 << 20, compression=comp)
        self.w.start(profile="", library="cdr-rt")
        sid = self.w.register_schema("cdr_rt.State", "jsonschema", json.dumps(state_schema(self.n)).encode())
        eid = self.w.register_schema("cdr_rt.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        self.state_ch = self.w.register_channel(STATE_TOPIC, "json", sid)
        self.fault_ch = self.w.register_channel(FAULT_TOPIC, "json", eid)
        self.event_ch = self.w.register_channel(EVENT_TOPIC, "json", eid)
        if config is not None:
            self.w.add_metadata("config", {"run": json.dumps(config, default=str)})
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.messages = 0
        self.bytes = 0
        self._t_wall0 = time.time_ns()
        self._cols = ring.index

    def start(self) -> "Recorder":
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        last_flush = time.monotonic()
        while not self._stop.wait(0.1):
            self.drain()
            if time.monotonic() - last_flush >= self.flush_s:
                with self._lock:
                    self.w.flush()
                last_flush = time.monotonic()

    def _template(self) -> str:
        """One %-format string per message: ~4x cheaper than building a dict for json.dumps,
        which matters because this thread shares the interpreter with the control loop."""
        n = self.n

        def vec():
            return "[" + ",".join(["%.9g"] * n) + "]"
        parts = ['{"t":%.9g,"cycle":%d']
        for name in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat"):
            parts.append(f'"{name}":' + vec())
        parts.append('"timing":{"wake":%.6g,"read":%.6g,"compute":%.6g,"write":%.6g,"cycle":%.6g}')
        parts.append('"fault":%s,"clamped":%d,"unowned":%d}')
        return ",".join(parts)

    def drain(self) -> int:
        rows = self.ring.drain()
        if not len(rows):
            return 0
        if not hasattr(self, "_tpl"):
            self._tpl = self._template()
            n, c = self.n, self._cols
            vec_cols = [c[f"{name}{j}"] for name in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat")
                        for j in range(n)]
            self._order = [c["t"], c["cycle"]] + vec_cols + [c[k] for k in ("wake", "read", "compute", "write",
                                                                              "cycle_time")]
        c = self._cols
        tpl = self._tpl
        vals = rows[:, self._order]
        faults = rows[:, c["fault"]] > 0
        clamped = rows[:, c["clamped"]].astype(int)
        unowned = rows[:, c["unowned"]].astype(int)
        finite = np.isfinite(vals).all(axis=1)
        with self._lock:
            for i in range(len(rows)):
                v = vals[i].tolist()
                v[1] = int(v[1])
                text = tpl % (*v, "true" if faults[i] else "false", clamped[i], unowned[i])
                if not finite[i]:     # JSON has no NaN or inf (no key contains "nan" or "inf")
                    text = text.replace("-inf", "null").replace("nan", "null").replace("inf", "null")
                data = text.encode()
                ts = self._t_wall0 + int(v[0] * 1e9)
                self.w.add_message(self.state_ch, ts, data, ts, sequence=v[1])
                self.messages += 1
                self.bytes += len(data)
        return len(rows)

    def event(self, kind: str, detail: str, data: dict | None = None, fault: bool = False) -> None:
        payload = json.dumps({"kind": kind, "detail": detail, "data": data or {}}, default=str).encode()
        ts = time.time_ns()
        with self._lock:
            self.w.add_message(self.fault_ch if fault else self.event_ch, ts, payload, ts)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.drain()
        with self._lock:
            self.w.finish()
        self._f.close()


# ------------------------------------------------------------------ reading back

def read_states(path: str | Path) -> tuple[list[dict], list[dict]]:
    """All state messages and fault/event messages; tolerates a file cut short (SIGKILL)."""
    from mcap.reader import NonSeekingReader

    states, events = [], []
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages():
                d = json.loads(message.data)
                if channel.topic == STATE_TOPIC:
                    states.append(d)
                else:
                    d["topic"] = channel.topic
                    events.append(d)
        except Exception as exc:  # a truncated last chunk: keep everything before it
            log.warning("%s: stopped reading at a damaged record (%s)", path, exc)
    return states, events


def as_arrays(states: list[dict]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"t": np.array([s["t"] for s in states]),
                                  "cycle": np.array([s["cycle"] for s in states])}
    for k in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat"):
        out[k] = np.array([[np.nan if v is None else v for v in s[k]] for s in states], dtype=float)
    return out


def export_csv(path: str | Path, out: str | Path) -> int:
    import csv

    states, _ = read_states(path)
    a = as_arrays(states)
    n = a["q"].shape[1] if len(states) else 0
    cols = ["t", "cycle"] + [f"{k}{j}" for k in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat")
                             for j in range(n)]
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(len(states)):
            row = [a["t"][i], int(a["cycle"][i])]
            for k in ("q", "qd", "ref", "e", "tau_cmd", "tau", "s_pid", "gain", "nhat"):
                row += list(a[k][i])
            w.writerow(row)
    return len(states)


def plot(path: str | Path, out: str | Path) -> None:
    """The paper-style figure from a recording: tracking, error, torque, gain, Nhat."""
    from .figures import _plt

    plt = _plt()
    states, events = read_states(path)
    a = as_arrays(states)
    n = a["q"].shape[1]
    deg = 180 / np.pi
    fig, ax = plt.subplots(5, n, figsize=(6.5 * n, 14), squeeze=False)
    for j in range(n):
        ax[0, j].plot(a["t"], a["q"][:, j] * deg, label="q")
        ax[0, j].plot(a["t"], a["ref"][:, j] * deg, "k--", label="reference")
        ax[1, j].plot(a["t"], a["e"][:, j] * deg)
        ax[2, j].plot(a["t"], a["tau"][:, j], label="tau sent")
        ax[2, j].plot(a["t"], a["tau_cmd"][:, j], alpha=0.5, label="tau controller")
        ax[3, j].plot(a["t"], a["gain"][:, j])
        ax[4, j].plot(a["t"], a["nhat"][:, j])
        for i, title in enumerate(["(a) tracking [deg]", "(b) error [deg]", "(c) torque [N m]",
                                   "(f) adaptive gain", "(e) Nhat [N m]"]):
            ax[i, j].set_title(f"joint {j + 1}: {title}", fontsize=9)
            ax[i, j].grid(alpha=0.3)
        ax[0, j].legend(fontsize=7)
        ax[2, j].legend(fontsize=7)
        for e in events:
            if e.get("topic") == FAULT_TOPIC and "time" in e.get("data", {}):
                for i in range(5):
                    ax[i, j].axvline(e["data"]["time"], color="r", lw=0.8)
    fig.suptitle(f"{Path(path).name}: {len(states)} cycles")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
