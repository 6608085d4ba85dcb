"""MCAP recording (the `record` extra): JSON-schema messages that open in Foxglove.

Written by a thread outside the control loop: it drains the telemetry ring, encodes,
and flushes a chunk every `flush_s` (default 1 s), so a SIGKILL loses at most that much.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import threading
import time
from pathlib import Path

import numpy as np

from cdr_rt.rt.telemetry import JOINT_COLUMNS, TIMING_COLUMNS, TelemetryDrain
from cdr_rt.study.figures import DEG, K3, K4, figure, name_of, save, scale_after_transient

log = logging.getLogger(__name__)

STATE_TOPIC = "/cdr_rt/state"
FAULT_TOPIC = "/cdr_rt/fault"
EVENT_TOPIC = "/cdr_rt/event"
LOG_TOPIC = "/cdr_rt/log"

# Each per-joint array's unit, as the state message carries it (SI), and as the CSV export writes it
UNITS = {"q": "rad", "qd": "rad/s", "ref": "rad", "e": "rad", "tau_cmd": "N m", "tau": "N m",
         "s_pid": "rad/s", "gain": "1", "nhat": "N m"}
CSV_UNITS = {"q": ("deg", DEG), "qd": ("deg_s", DEG), "ref": ("deg", DEG), "e": ("deg", DEG),
             "tau_cmd": ("Nm", 1.0), "tau": ("Nm", 1.0), "s_pid": ("rad_s", 1.0), "gain": ("1", 1.0),
             "nhat": ("Nm", 1.0)}

# foxglove.Log as a JSON schema (Foxglove's Log panel reads a channel of this schema name); levels:
# 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL
LOG_SCHEMA = {"title": "foxglove.Log", "type": "object", "properties": {
    "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
    "level": {"type": "integer"}, "message": {"type": "string"}, "name": {"type": "string"},
    "file": {"type": "string"}, "line": {"type": "integer"}}}
LOG_INFO, LOG_ERROR = 2, 4


def log_message(kind: str, detail: str, fault: bool, ns: int) -> dict:
    """A fault or event as a foxglove.Log message (the recording's and the live view's /cdr_rt/log)."""
    return {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "level": LOG_ERROR if fault else LOG_INFO,
            "message": f"{kind}: {detail}", "name": "cdr_rt", "file": "", "line": 0}


def channel_metadata(joint_names: list[str], robot: str) -> dict[str, str]:
    """The state channel's metadata (MCAP and live view alike): which joint each array index is, units."""
    return {"joints": ",".join(joint_names), "robot": robot, "units": json.dumps(UNITS),
            "frames": "t [s] loop time; timing [s]; foreign: frames on the buses no driver of this robot owns"}


def _vec(n: int) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}


def _timing_key(column: str) -> str:
    """A timing column's key in the state message's "timing" object ("cycle_time" is "cycle" there)."""
    return "cycle" if column == "cycle_time" else column


def state_schema(n: int) -> dict:
    props = {k: _vec(n) for k in JOINT_COLUMNS}
    props.update({"t": {"type": "number", "description": "loop time [s]"},
                  "cycle": {"type": "integer"},
                  "timing": {"type": "object", "properties": {_timing_key(k): {"type": "number"}
                                                              for k in TIMING_COLUMNS}},
                  "fault": {"type": "boolean"}, "clamped": {"type": "integer"},
                  "foreign": {"type": "integer", "description": "frames on the buses no driver owns (the SYNC, ...)"}})
    return {"title": "cdr_rt.State", "type": "object", "properties": props,
            "description": "one control cycle: positions [rad], torques [N m], controller internals"}


EVENT_SCHEMA = {"title": "cdr_rt.Event", "type": "object",
                "properties": {"kind": {"type": "string"}, "detail": {"type": "string"},
                               "data": {"type": "object"}}}


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def joint_names_of(config: dict | None, n: int) -> list[str]:
    joints = ((config or {}).get("robot") or {}).get("joints") or []
    names = [str(j.get("name")) for j in joints if isinstance(j, dict) and j.get("name")]
    return names if len(names) == n else [f"joint{j + 1}" for j in range(n)]


class Recorder:
    def __init__(self, path: str | Path, ring, flush_s: float = 1.0, config: dict | None = None):
        from mcap.writer import CompressionType, Writer  # noqa: PLC0415 - optional extra

        self.path = Path(path)
        self.ring = ring
        self.n = ring.n
        self.flush_s = flush_s
        self._f = open(self.path, "wb")
        try:
            import zstandard  # noqa: F401, PLC0415 - optional extra
            comp = CompressionType.ZSTD
        except ImportError:  # pragma: no cover
            comp = CompressionType.NONE
        self.w = Writer(self._f, chunk_size=1 << 20, compression=comp)
        self.w.start(profile="", library="cdr-rt")
        sid = self.w.register_schema("cdr_rt.State", "jsonschema", json.dumps(state_schema(self.n)).encode())
        eid = self.w.register_schema("cdr_rt.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        lid = self.w.register_schema("foxglove.Log", "jsonschema", json.dumps(LOG_SCHEMA).encode())
        robot = str(((config or {}).get("robot") or {}).get("name") or "cdr-rt")
        meta = channel_metadata(joint_names_of(config, self.n), robot)
        self.state_ch = self.w.register_channel(STATE_TOPIC, "json", sid, metadata=meta)
        self.fault_ch = self.w.register_channel(FAULT_TOPIC, "json", eid)
        self.event_ch = self.w.register_channel(EVENT_TOPIC, "json", eid)
        self.log_ch = self.w.register_channel(LOG_TOPIC, "json", lid)
        if config is not None:
            self.w.add_metadata("config", {"run": json.dumps(config, default=str)})
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self.messages = 0
        self.bytes = 0
        self._t_wall0 = time.time_ns()
        self._cols = ring.index

    def start(self) -> Recorder:
        """Record on a drain thread of its own (the daemon instead adds it to its TelemetryDrain)."""

        self._drain = TelemetryDrain(self.ring, [self]).start()
        return self

    # ---- a TelemetryDrain sink
    def tick(self, now: float) -> None:
        if now - self._last_flush >= self.flush_s:
            with self._lock:
                self.w.flush()
            self._last_flush = now

    def _template(self) -> str:
        """One %-format string per message: ~4x cheaper than building a dict for json.dumps,
        which matters because this thread shares the interpreter with the control loop."""
        n = self.n

        def vec():
            return "[" + ",".join(["%.9g"] * n) + "]"
        parts = ['{"t":%.9g,"cycle":%d']
        for name in JOINT_COLUMNS:
            parts.append(f'"{name}":' + vec())
        parts.append('"timing":{' + ",".join(f'"{_timing_key(k)}":%.6g' for k in TIMING_COLUMNS) + '}')
        parts.append('"fault":%s,"clamped":%d,"foreign":%d}')
        return ",".join(parts)

    def drain(self) -> int:
        return self.rows(self.ring.drain())

    def rows(self, rows: np.ndarray) -> int:
        """Record telemetry rows (a TelemetryDrain hands each drained batch to every sink)."""
        if not len(rows):
            return 0
        if not hasattr(self, "_tpl"):
            self._tpl = self._template()
            n, c = self.n, self._cols
            vec_cols = [c[f"{name}{j}"] for name in JOINT_COLUMNS for j in range(n)]
            self._order = [c["t"], c["cycle"]] + vec_cols + [c[k] for k in TIMING_COLUMNS]
        c = self._cols
        tpl = self._tpl
        vals = rows[:, self._order]
        faults = rows[:, c["fault"]] > 0
        clamped = rows[:, c["clamped"]].astype(int)
        foreign = rows[:, c["foreign"]].astype(int)
        finite = np.isfinite(vals).all(axis=1)
        with self._lock:
            for i in range(len(rows)):
                v = vals[i].tolist()
                v[1] = int(v[1])
                text = tpl % (*v, "true" if faults[i] else "false", clamped[i], foreign[i])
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
        line = json.dumps(log_message(kind, detail, fault, ts)).encode()
        with self._lock:
            self.w.add_message(self.fault_ch if fault else self.event_ch, ts, payload, ts)
            self.w.add_message(self.log_ch, ts, line, ts)

    def close(self) -> None:
        drain = getattr(self, "_drain", None)
        if drain is not None:
            drain.stop()           # its last drain records the rows still in the ring
        else:
            self.drain()
        with self._lock:
            self.w.finish()
        self._f.close()


# ------------------------------------------------------------------ reading back

MCAP_MAGIC = b"\x89MCAP0\r\n"
COLUMNS = JOINT_COLUMNS


class RecordingError(ValueError):
    """A file that is not a readable recording: names the file and what is wrong with it."""


def _open_checked(path: str | Path):
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{path}: no such file")
    if not p.is_file():
        raise RecordingError(f"{path}: not a file")
    f = open(p, "rb")
    head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        f.close()
        what = "an empty file" if not head else f"starts with {head[:8]!r}"
        raise RecordingError(f"{path}: not an MCAP recording ({what}; `cdr-rt run --record FILE.mcap` writes one)")
    f.seek(0)
    return f


def read_states(path: str | Path) -> tuple[list[dict], list[dict]]:
    """All state messages and fault/event messages; tolerates a file cut short (SIGKILL).

    Raises RecordingError for a missing file or one that is not MCAP."""
    from mcap.reader import NonSeekingReader  # noqa: PLC0415 - optional extra

    states, events = [], []
    with _open_checked(path) as f:
        reader = NonSeekingReader(f)
        try:
            for _schema, channel, message in reader.iter_messages():
                d = json.loads(message.data)
                if channel.topic == STATE_TOPIC:
                    states.append(d)
                elif channel.topic == LOG_TOPIC:     # the faults and events again, as foxglove.Log
                    continue
                else:
                    d["topic"] = channel.topic
                    events.append(d)
        except Exception as exc:  # a truncated last chunk: keep everything before it
            log.warning("%s: stopped reading at a damaged record (%s)", path, exc)
    return states, events


def read_config(path: str | Path) -> dict | None:
    """The run configuration the daemon stored in the recording's metadata, if any."""
    from mcap.reader import NonSeekingReader  # noqa: PLC0415 - optional extra

    with _open_checked(path) as f:
        try:
            for md in NonSeekingReader(f).iter_metadata():
                if md.name == "config" and "run" in md.metadata:
                    return json.loads(md.metadata["run"])
        except Exception as exc:  # damaged or cut short: no config, the data may still be read
            log.debug("%s: no metadata (%s)", path, exc)
    return None


def _states_or_fail(path: str | Path) -> tuple[list[dict], list[dict]]:
    states, events = read_states(path)
    if not states:
        raise RecordingError(f"{path}: holds no {STATE_TOPIC} messages (the run stopped before its first cycle?)")
    return states, events


def as_arrays(states: list[dict]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"t": np.array([s["t"] for s in states]),
                                  "cycle": np.array([s["cycle"] for s in states])}
    for k in COLUMNS:
        out[k] = np.array([[np.nan if v is None else v for v in s[k]] for s in states], dtype=float)
    # the cycle's timing [s] (TIMING_COLUMNS; "cycle_time" because "cycle" is the cycle's number)
    if states and "timing" in states[0]:
        for k in TIMING_COLUMNS:
            out[k] = np.array([s["timing"].get(_timing_key(k), np.nan) for s in states], dtype=float)
    return out


def csv_columns(names: list[str]) -> list[str]:
    """The export's header: each joint's quantity by name with its unit (shoulder_q_deg, elbow_tau_Nm, ...)."""
    return ["t_s", "cycle"] + [f"{j}_{k}_{CSV_UNITS[k][0]}" for k in COLUMNS for j in names]


def export_csv(path: str | Path, out: str | Path) -> int:
    """Every cycle as a CSV row; angles in degrees, torques in N m, columns named by joint and unit."""
    states, _ = _states_or_fail(path)
    a = as_arrays(states)
    n = a["q"].shape[1]
    names = joint_names_of(read_config(path), n)
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(csv_columns(names))
        for i in range(len(states)):
            row = [a["t"][i], int(a["cycle"][i])]
            for k in COLUMNS:
                row += list(a[k][i] * CSV_UNITS[k][1])
            w.writerow(row)
    return len(states)


def plot(path: str | Path, out: str | Path) -> Path:
    """The paper-style figure from a recording: tracking, error, torque, adaptive gain, Nhat, faults marked.

    The format follows `out`'s suffix (png, pdf, svg)."""

    states, events = _states_or_fail(path)
    cfg = read_config(path) or {}
    ctrl = (cfg.get("controller") or {}).get("type")
    names = [j.get("name", f"joint {k + 1}") for k, j in enumerate((cfg.get("robot") or {}).get("joints") or [])]
    a = as_arrays(states)
    t = a["t"]
    n = a["q"].shape[1]
    names = names if len(names) == n else [f"joint {j + 1}" for j in range(n)]
    faults = [e for e in events if e.get("topic") == FAULT_TOPIC and "time" in e.get("data", {})]
    gain = {"pid_nftsm": K3, "van_pid_nftsm": K4}.get(ctrl or "", "adaptive gain")
    with figure(5, n, 7.6, sharex=True) as (fig, ax):
        for j in range(n):
            col = ax[:, j]
            col[0].plot(t, a["q"][:, j] * DEG, color="black", lw=0.9, label="measured q")
            col[0].plot(t, a["ref"][:, j] * DEG, color="0.45", ls="--", lw=0.8, label="reference")
            col[1].plot(t, a["e"][:, j] * DEG, color="black", lw=0.8)
            col[2].plot(t, a["tau_cmd"][:, j], color="tab:orange", lw=0.7, label="τ of the controller")
            col[2].plot(t, a["tau"][:, j], color="black", lw=0.8, label="τ sent (after the safety stage)")
            col[3].plot(t, a["gain"][:, j], color="black", lw=0.8)
            col[4].plot(t, a["nhat"][:, j], color="black", lw=0.8)
            t0 = float(t[0]) + 0.5
            scale_after_transient(col[2], t, [a["tau"][:, j], a["tau_cmd"][:, j]], "N m", t0)
            scale_after_transient(col[4], t, [a["nhat"][:, j]], "N m", t0)
            for i, (title, ylabel) in enumerate([("tracking", "q [deg]"), ("tracking error", "e [deg]"),
                                                 ("torque", "τ [N m]"), ("adaptive gain", gain),
                                                 ("TDE estimate N̂", "N̂ [N m]")]):
                col[i].set_title(f"({'abcde'[i]}) {names[j]}: {title}")
                col[i].set_ylabel(ylabel)
                for e in faults:
                    col[i].axvline(e["data"]["time"], color="tab:red", lw=0.8, zorder=5,
                                   label="fault" if i == 0 and e is faults[0] else None)
        for c in ax[-1]:
            c.set_xlabel("t [s]")
        h0, l0 = ax[0, 0].get_legend_handles_labels()           # q, reference, then the fault if any
        h2, l2 = ax[2, 0].get_legend_handles_labels()
        h, lab = h0[:2] + h2[::-1] + h0[2:], l0[:2] + l2[::-1] + l0[2:]
        title = f"{Path(path).name}: {len(states)} cycles" + (f", {name_of(ctrl)} ({ctrl})" if ctrl else "")
        fig.legend(h, lab, loc="outside upper center", ncol=3, frameon=False, title=title)
        return save(fig, out)
