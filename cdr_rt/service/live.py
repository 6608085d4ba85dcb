"""The live view (the `live` extra): a Foxglove WebSocket server on 127.0.0.1 that publishes the
running robot from the telemetry drain's rows, never from the control thread.

Topics are those of an MCAP recording (cdr_rt.service.recording), with the same JSON schemas, so the shipped
layout (configs/foxglove/cdr-rt.json, `layout()`) opens a live run and a recording alike:

    /cdr_rt/state   one message per 1/rate_hz of loop time: q, qd, ref, e [rad, rad/s], tau_cmd, tau [N m],
                    s_pid, gain (the adaptive gain), nhat, timing, fault, clamped
    /cdr_rt/fault   latched faults        /cdr_rt/event   swaps, injected faults, ...
    /cdr_rt/log     faults and events as foxglove.Log (the Log panel)

Nothing is encoded while no client subscribes. Faults reach `event()` on the control thread
(the loop's on_fault callbacks): they are queued there and published by the drain thread.

Given the daemon's request handler (`commands`), the view also acts, through exactly the requests and
validation of the control socket (cdr_rt.service.daemon.Daemon.handle): Foxglove services `/cdr_rt/swap`,
`/cdr_rt/reset_fault`, `/cdr_rt/move`, `/cdr_rt/follow`, `/cdr_rt/stop` (JSON requests, the daemon's
reply as the response, a refusal as the call's error), and the running controller's gains as
parameters (`controller.gains.NAME`, one value per joint; setting one is a bumpless swap to the running
law with that gain changed, refused as a swap would be).
"""

from __future__ import annotations

import collections
import copy
import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cdr_rt.service.recording import (
    COLUMNS,
    EVENT_SCHEMA,
    EVENT_TOPIC,
    FAULT_TOPIC,
    LOG_TOPIC,
    STATE_TOPIC,
    channel_metadata,
    state_schema,
)

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
INSTALL_HINT = "the live view needs the `live` extra: pip install 'cdr-rt[live]' (foxglove-sdk)"
SUBPROTOCOL = "foxglove.sdk.v1"
SDK_LOGGER = "foxglove.websocket.server"
HANDSHAKE_HINT = (f"the live view speaks the WebSocket subprotocol {SUBPROTOCOL} (foxglove-sdk's server); a "
                  "client that asks only for another (foxglove.websocket.v1: older Foxglove Studio, the "
                  "ws-protocol example clients) is refused with HTTP 400: use the Foxglove app's 'Foxglove "
                  "WebSocket' connection (docs/live.md)")

# service name -> (the control-socket command, the request's JSON schema)
SERVICES: dict[str, tuple[str, dict]] = {
    "/cdr_rt/swap": ("swap", {"type": "object", "properties": {
        "name": {"type": "string", "description": "a controller's name (cdr-rt controllers)"},
        "file": {"type": "string", "description": "or a controller file on the robot PC"},
        "force": {"type": "boolean", "description": "swap to a purpose: study controller anyway"}}}),
    "/cdr_rt/reset_fault": ("reset-fault", {"type": "object", "properties": {}}),
    "/cdr_rt/move": ("setpoint", {"type": "object", "properties": {
        "q_deg": {"type": "object", "description": "joint name (or index) -> target [deg]",
                  "additionalProperties": {"type": "number"}}}, "required": ["q_deg"]}),
    "/cdr_rt/follow": ("trajectory", {"type": "object", "properties": {
        "file": {"type": "string", "description": "a trajectory file on the robot PC"},
        "waypoints": {"type": "array", "description": "or the waypoints: [{t: S, q_deg: [...]}, ...]"}}}),
    "/cdr_rt/stop": ("stop", {"type": "object", "properties": {}}),
}
GAIN_PREFIX = "controller.gains."


class HandshakeHint(logging.Filter):
    """foxglove-sdk logs a refused WebSocket handshake as `Dropping client ...: handshake failed` and no
    more; the usual cause is a client asking for another subprotocol. One line then says which to use."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if "handshake failed" in msg and HANDSHAKE_HINT not in msg:
            record.msg, record.args = f"{msg}: {HANDSHAKE_HINT}", ()
        return True


def hint_handshakes() -> None:
    lg = logging.getLogger(SDK_LOGGER)
    if not any(isinstance(f, HandshakeHint) for f in lg.filters):
        lg.addFilter(HandshakeHint())


class LiveUnavailable(RuntimeError):
    """foxglove-sdk is not installed, or the server cannot listen: one clear line."""


def _foxglove():
    try:
        import foxglove  # noqa: PLC0415 - optional extra
        from foxglove.channels import LogChannel  # noqa: PLC0415 - optional extra
        from foxglove.messages import Log, LogLevel, Timestamp  # noqa: PLC0415 - optional extra
    except ImportError as exc:
        raise LiveUnavailable(f"{INSTALL_HINT} ({exc})") from None
    return foxglove, LogChannel, Log, LogLevel, Timestamp


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def live_state_schema(n: int) -> dict:
    """The recording's state schema, with null allowed where a value is not finite (a controller without a
    sliding variable or an adaptive gain has NaN there; JSON has no NaN, so the message says null)."""
    schema = copy.deepcopy(state_schema(n))
    for name in COLUMNS:
        schema["properties"][name]["items"]["type"] = ["number", "null"]
    for prop in schema["properties"]["timing"]["properties"].values():
        prop["type"] = ["number", "null"]
    return schema


class _Subscribers:
    """A foxglove ServerListener (called on the server's thread): counts who subscribes to what, and
    answers parameter requests from the running controller's gains."""

    def __init__(self, view: LiveView | None = None):
        self.topics: dict[str, set] = collections.defaultdict(set)
        self.view = view

    def on_get_parameters(self, client, param_names, request_id=None):
        return self.view.parameters(param_names) if self.view is not None else []

    def on_set_parameters(self, client, parameters, request_id=None):
        return self.view.set_parameters(parameters) if self.view is not None else []

    def on_subscribe(self, client, channel) -> None:
        self.topics[channel.topic].add(client.id)

    def on_unsubscribe(self, client, channel) -> None:      # also on a disconnect
        self.topics[channel.topic].discard(client.id)

    def any(self, topic: str) -> bool:
        return bool(self.topics.get(topic))


class LiveView:
    """A telemetry-drain sink (rows, tick, event, close) publishing to its own Foxglove server."""

    def __init__(self, n_joints: int, joint_names: list[str], port: int = 8765, rate_hz: float = 50.0,
                 robot: str = "cdr-rt", commands: Callable[[dict], dict] | None = None):
        fg, LogChannel, self._Log, self._LogLevel, self._Timestamp = _foxglove()
        import foxglove.websocket as ws  # noqa: PLC0415 - optional extra

        self._ws = ws
        self.n = n_joints
        self.rate_hz = rate_hz
        self.ctx = fg.Context()
        self.commands = commands
        self.subscribers = _Subscribers(self)
        # (service, request, reply): what clients asked, the newest 100 (a daemon runs for months)
        self.calls: collections.deque[tuple[str, dict, dict]] = collections.deque(maxlen=100)
        self._gains_seen: dict | None = None
        self._next_gains_check = 0.0
        hint_handshakes()
        extra: dict[str, Any] = {}
        if commands is not None:
            extra = {"capabilities": [ws.Capability.Services, ws.Capability.Parameters],
                     "supported_encodings": ["json"], "services": self._services(fg, ws)}
        try:
            self.server = fg.start_server(name=f"cdr-rt {robot}", host=HOST, port=port, context=self.ctx,
                                          server_listener=self.subscribers, **extra)
        except Exception as exc:  # the SDK raises RuntimeError (address in use, ...)
            raise LiveUnavailable(f"live view: cannot listen on {HOST}:{port}: {exc}") from None
        meta = channel_metadata(joint_names, robot)
        self.state = fg.Channel(STATE_TOPIC, schema=live_state_schema(n_joints), message_encoding="json",
                                context=self.ctx, metadata=meta)
        self.fault_ch = fg.Channel(FAULT_TOPIC, schema=EVENT_SCHEMA, message_encoding="json", context=self.ctx)
        self.event_ch = fg.Channel(EVENT_TOPIC, schema=EVENT_SCHEMA, message_encoding="json", context=self.ctx)
        self.log_ch = LogChannel(LOG_TOPIC, context=self.ctx)
        self._index: dict[str, int] | None = None
        self._events: collections.deque = collections.deque()
        self._next_t = -math.inf
        self._t_wall0 = time.time_ns()
        self.published = 0
        self.closed = False

    @property
    def port(self) -> int:
        return self.server.port

    # -------------------------------------------------------------- acting: services and parameters
    def _services(self, fg, ws) -> list:
        out = []
        for name, (cmd, schema) in SERVICES.items():
            req = ws.MessageSchema(encoding="json", schema=fg.Schema(
                name=f"cdr_rt.{cmd}.Request", encoding="jsonschema", data=json.dumps(schema).encode()))
            resp = ws.MessageSchema(encoding="json", schema=fg.Schema(
                name="cdr_rt.Reply", encoding="jsonschema", data=json.dumps({"type": "object"}).encode()))
            out.append(ws.Service(name, schema=ws.ServiceSchema(f"cdr_rt.{cmd}", request=req, response=resp),
                                  handler=self._handler(name, cmd)))
        return out

    def _handler(self, service: str, cmd: str) -> Callable[[Any], bytes]:
        def handle(request) -> bytes:
            reply = self.call(service, cmd, bytes(request.payload))
            if not reply.get("ok"):
                raise RuntimeError(str(reply.get("error", "refused")))   # the SDK sends it as the call's error
            return json.dumps(reply, default=str).encode()
        return handle

    def call(self, service: str, cmd: str, payload: bytes) -> dict:
        """A service request as the control socket takes it: a JSON object, the command named by the
        service, then the daemon's handler (its validation, its one answer)."""
        try:
            req = json.loads(payload or b"{}")
        except (ValueError, UnicodeDecodeError) as exc:
            reply = {"ok": False, "error": f"{service}: the request is not JSON: {exc}"}
        else:
            if not isinstance(req, dict):
                reply = {"ok": False, "error": f"{service}: expected a JSON object, got {req!r}"}
            elif self.commands is None:
                reply = {"ok": False, "error": "the live view is not connected to a daemon"}
            else:
                req = {**req, "cmd": cmd}
                try:
                    reply = self.commands(req)
                except Exception as exc:  # never let a client's call take the server thread down
                    log.exception("live view: %s", service)
                    reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        self.calls.append((service, req if isinstance(req, dict) else {}, reply))
        log.info("live view: %s -> %s", service, "ok" if reply.get("ok") else reply.get("error"))
        return reply

    def _gains(self) -> dict[str, Any]:
        if self.commands is None:
            return {}
        reply = self.commands({"cmd": "gains"})
        return reply.get("gains") or {} if reply.get("ok") else {}

    def _as_parameters(self, gains: dict[str, Any], names: list[str] | None = None) -> list:
        P, T = self._ws.Parameter, self._ws.ParameterType
        out = []
        for k, v in gains.items():
            if names and GAIN_PREFIX + k not in names:
                continue
            if isinstance(v, list):
                out.append(P(GAIN_PREFIX + k, value=[float(x) for x in v], type=T.Float64Array))
            else:
                out.append(P(GAIN_PREFIX + k, value=float(v), type=T.Float64))
        return out

    def parameters(self, names: list[str]) -> list:
        return self._as_parameters(self._gains(), list(names))

    def set_parameters(self, parameters: list) -> list:
        """Changed gains, in one swap to the running law with them (validated as a controller file is)."""
        changes: dict[str, Any] = {}
        for p in parameters:
            if not p.name.startswith(GAIN_PREFIX):
                log.warning("live view: parameter %s is not a gain (%s...); not set", p.name, GAIN_PREFIX)
                continue
            v = p.get_value()
            changes[p.name[len(GAIN_PREFIX):]] = list(v) if isinstance(v, (list, tuple)) else v
        if changes and self.commands is not None:
            reply = self.commands({"cmd": "gains", "set": changes})
            self.calls.append(("parameters", {"set": changes}, reply))
            if not reply.get("ok"):
                log.error("live view: setting %s refused: %s", ", ".join(changes), reply.get("error"))
                self.server.publish_status(f"gains not set: {reply.get('error')}", self._ws.StatusLevel.Error)
        gains = self._gains()
        self._gains_seen = gains
        return self._as_parameters(gains)

    def _publish_gains_if_changed(self, now: float) -> None:
        """A swap from anywhere (the socket, SIGHUP) shows in a client's parameters within a second."""
        if self.commands is None or now < self._next_gains_check:
            return
        self._next_gains_check = now + 1.0
        gains = self._gains()
        if gains and gains != self._gains_seen:
            self._gains_seen = gains
            self.server.publish_parameter_values(self._as_parameters(gains))

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    def bind(self, ring) -> LiveView:
        """The ring whose rows this sink receives (its column index); returns self (a sink factory)."""
        self._index = ring.index
        return self

    # -------------------------------------------------------------- a TelemetryDrain sink
    def rows(self, rows: np.ndarray) -> None:
        if self._index is None or not len(rows):
            return
        c = self._index
        t_col = rows[:, c["t"]]
        if not self.subscribers.any(STATE_TOPIC):     # nobody watching: keep the schedule, encode nothing
            self._next_t = float(t_col[-1]) + 1.0 / self.rate_hz
            return
        step = 1.0 / self.rate_hz
        n = self.n
        for i in range(len(rows)):
            t = float(t_col[i])
            if self._next_t - 2 * step <= t < self._next_t - 1e-9:   # (a fault reset restarts loop time at 0)
                continue
            self._next_t = t + step
            r = rows[i]
            msg: dict[str, Any] = {"t": t, "cycle": int(r[c["cycle"]])}
            for name in COLUMNS:
                j0 = c[f"{name}0"]
                msg[name] = [_num(x) for x in r[j0:j0 + n].tolist()]
            msg["timing"] = {"wake": _num(r[c["wake"]]), "read": _num(r[c["read"]]),
                             "compute": _num(r[c["compute"]]), "write": _num(r[c["write"]]),
                             "cycle": _num(r[c["cycle_time"]])}
            msg["fault"] = bool(r[c["fault"]] > 0)
            msg["clamped"] = int(r[c["clamped"]])
            msg["foreign"] = int(r[c["foreign"]])
            self.state.log(msg, log_time=self._t_wall0 + int(t * 1e9))
            self.published += 1

    def tick(self, now: float) -> None:
        self._publish_gains_if_changed(now)
        while self._events:
            kind, detail, data, fault, ns = self._events.popleft()
            payload = {"kind": kind, "detail": detail, "data": data or {}}
            (self.fault_ch if fault else self.event_ch).log(json.loads(json.dumps(payload, default=str)),
                                                             log_time=ns)
            level = self._LogLevel.Error if fault else self._LogLevel.Info
            self.log_ch.log(self._Log(timestamp=self._Timestamp(sec=ns // 10**9, nsec=ns % 10**9), level=level,
                                      message=f"{kind}: {detail}", name="cdr_rt"), log_time=ns)

    def event(self, kind: str, detail: str, data: dict | None = None, fault: bool = False) -> None:
        """Any thread (faults come from the control thread): queue only; tick() publishes."""
        self._events.append((kind, detail, data, fault, time.time_ns()))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.tick(time.monotonic())        # the last events (the safe stop) still go out
        finally:
            self.server.stop()


# ------------------------------------------------------------------ the shipped layout

def layout():
    """The Foxglove layout shipped as configs/foxglove/cdr-rt.json, for any number of joints (each
    array plotted by index): positions and references, tracking error, torques, the adaptive gain,
    loop timing, faults and events. It opens a live run and a recording alike."""
    try:
        import foxglove.layouts as fl  # noqa: PLC0415 - optional extra
    except ImportError as exc:
        raise LiveUnavailable(f"{INSTALL_HINT} ({exc})") from None

    def plot(title: str, *series: tuple[str, str], y: str) -> Any:
        # automatic time window: the last 30 s of a live run, the whole of a recording
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{STATE_TOPIC}.{path}", label=label, array_expansion="byIndex")
                   for path, label in series], y_axis_label=y, time_window_mode="automatic"))

    def item(content, p: float = 1.0):
        return fl.SplitItem(proportion=p, content=content)

    left = fl.SplitContainer(direction="column", items=[
        item(plot("Joint positions and references [rad]", ("q", "q"), ("ref", "ref"), y="rad")),
        item(plot("Tracking error ref - q [rad]", ("e", "e"), y="rad")),
        item(plot("Torque sent and asked for [N m]", ("tau", "tau"), ("tau_cmd", "tau_cmd"), y="N m")),
    ])
    right = fl.SplitContainer(direction="column", items=[
        item(plot("Adaptive gain", ("gain", "gain"), y="gain")),
        item(fl.PlotPanel(title="Loop timing [s]", config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{STATE_TOPIC}.timing.cycle", label="cycle time"),
                   fl.PlotSeries(value=f"{STATE_TOPIC}.timing.wake", label="wake delay")],
            y_axis_label="s", time_window_mode="automatic"))),
        item(fl.LogPanel(title="Faults and events", config=fl.LogConfig(topic_to_render=LOG_TOPIC))),
        item(fl.RawMessagesPanel(title="Latest fault", config=fl.RawMessagesConfig(topic_path=FAULT_TOPIC))),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[item(left, 2.0), item(right, 1.0)]))


def layout_json() -> str:
    """The shipped layout's text (what configs/foxglove/cdr-rt.json holds)."""
    return json.dumps(json.loads(layout().to_json()), indent=1) + "\n"


def write_layout(path: str | Path) -> Path:
    p = Path(path)
    p.write_text(layout_json())
    return p


__all__ = ["live_state_schema", "LiveView", "LiveUnavailable", "layout", "layout_json", "write_layout", "LOG_TOPIC",
           "INSTALL_HINT", "SERVICES", "SUBPROTOCOL", "HandshakeHint", "hint_handshakes"]
