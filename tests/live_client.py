"""A small client of the Foxglove WebSocket protocol for the live-view tests: RFC 6455 framing
over a plain socket (the standard library has no WebSocket client), the protocol's JSON
operations (serverInfo, advertise, subscribe) and its binary message data frames.

Protocol: https://github.com/foxglove/ws-protocol (docs/spec.md): the client asks for the
subprotocol `foxglove.websocket.v1`; the server advertises channels
{id, topic, encoding, schemaName, schema, schemaEncoding}; after {"op": "subscribe",
"subscriptions": [{"id": S, "channelId": C}]} it sends binary frames
0x01 | subscription id (uint32 LE) | log time (uint64 LE, ns) | payload.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import socket
import struct
import time

GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"          # RFC 6455 section 1.3
SUBPROTOCOL = "foxglove.sdk.v1"


class WsClient:
    def __init__(self, host: str, port: int, timeout: float = 5.0, subprotocol: str = SUBPROTOCOL):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16))
        self.sock.sendall(b"GET / HTTP/1.1\r\nHost: %s:%d\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          b"Sec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: %s\r\n\r\n"
                          % (host.encode(), port, key, subprotocol.encode()))
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f"closed during the handshake: {head!r}")
            head += chunk
        head, self._buf = head.split(b"\r\n\r\n", 1)
        lines = head.decode().split("\r\n")
        if not lines[0].startswith("HTTP/1.1 101"):
            raise ConnectionError(f"no upgrade: {lines[0]}")
        headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)}
        want = base64.b64encode(hashlib.sha1(key + GUID).digest()).decode()
        if headers.get("sec-websocket-accept") != want:
            raise ConnectionError(f"bad Sec-WebSocket-Accept: {headers}")
        self.subprotocol = headers.get("sec-websocket-protocol")

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """One message: (opcode, payload); fragments are joined, pings answered."""
        parts, first_op = [], None
        while True:
            b0, b1 = self._read(2)
            op, fin = b0 & 0x0F, b0 & 0x80
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._read(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._read(8))
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            if op == 0x9:                          # ping
                self._send(0xA, data)
                continue
            if op == 0x8:
                raise ConnectionError(f"closed by the server: {data!r}")
            if op != 0x0:
                first_op = op
            parts.append(data)
            if fin:
                return first_op or 0, b"".join(parts)

    def _send(self, op: int, data: bytes) -> None:
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x80 | op])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def send_json(self, obj: dict) -> None:
        self._send(0x1, json.dumps(obj).encode())

    def close(self) -> None:
        try:
            self._send(0x8, b"")
        except OSError:
            pass
        self.sock.close()


class FoxgloveSession:
    """Connect, collect advertised channels, subscribe to topics, gather their messages."""

    def __init__(self, host: str, port: int):
        self.ws = WsClient(host, port)
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}         # channel id -> advertisement
        self.subs: dict[int, dict] = {}              # subscription id -> channel
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        self.services: dict[str, dict] = {}           # name -> advertisement {id, name, type, request, ...}
        self.responses: dict[int, tuple[str, bytes]] = {}   # call id -> ("ok", payload) or ("error", message)
        self.parameters: dict[str, list[dict]] = {}   # request id -> parameterValues' parameters
        self.published_parameters: list[list[dict]] = []   # unsolicited parameterValues (after a change)
        self.statuses: list[dict] = []
        self._call_id = 0

    def pump(self, until, timeout: float = 10.0) -> None:
        """Handle messages until `until(self)` is true (a deadline, never a sleep)."""
        end = time.monotonic() + timeout
        while not until(self):
            if time.monotonic() > end:
                raise AssertionError(f"timed out: channels {[c['topic'] for c in self.channels.values()]}, "
                                     f"messages {({k: len(v) for k, v in self.messages.items()})}")
            op, data = self.ws.recv()
            if op == 0x1:
                msg = json.loads(data)
                if msg.get("op") == "serverInfo":
                    self.server_info = msg
                elif msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                elif msg.get("op") == "unadvertise":
                    for cid in msg["channelIds"]:
                        self.channels.pop(cid, None)
                elif msg.get("op") == "advertiseServices":
                    for sv in msg["services"]:
                        self.services[sv["name"]] = sv
                elif msg.get("op") == "serviceCallFailure":
                    self.responses[msg["callId"]] = ("error", msg["message"].encode())
                elif msg.get("op") == "parameterValues":
                    if msg.get("id"):
                        self.parameters[msg["id"]] = msg["parameters"]
                    else:
                        self.published_parameters.append(msg["parameters"])
                elif msg.get("op") == "status":
                    self.statuses.append(msg)
            elif op == 0x2 and data[:1] == b"\x03":           # a service call's response
                _sid, call_id, n = struct.unpack_from("<III", data, 1)
                self.responses[call_id] = ("ok", data[13 + n:])
            elif op == 0x2 and data[:1] == b"\x01":
                sid, log_time = struct.unpack_from("<IQ", data, 1)
                ch = self.subs.get(sid)
                if ch is not None:
                    self.messages.setdefault(ch["topic"], []).append((log_time, data[13:]))

    def topic(self, name: str) -> dict | None:
        return next((c for c in self.channels.values() if c["topic"] == name), None)

    def subscribe(self, *topics: str) -> None:
        subs = []
        for t in topics:
            ch = self.topic(t)
            sid = len(self.subs) + 1
            self.subs[sid] = ch
            subs.append({"id": sid, "channelId": ch["id"]})
        self.ws.send_json({"op": "subscribe", "subscriptions": subs})

    def call(self, service: str, request: dict, timeout: float = 10.0) -> tuple[str, bytes]:
        """Call an advertised service with a JSON request (binary op 0x02); ("ok", response) or
        ("error", the server's message)."""
        self.pump(lambda s: service in s.services, timeout)
        self._call_id += 1
        cid = self._call_id
        enc = b"json"
        self.ws._send(0x2, struct.pack("<BIII", 0x02, self.services[service]["id"], cid, len(enc)) + enc
                      + json.dumps(request).encode())
        self.pump(lambda s: cid in s.responses, timeout)
        return self.responses[cid]

    def get_parameters(self, names: list[str], timeout: float = 10.0) -> list[dict]:
        rid = f"get{len(self.parameters)}"
        self.ws.send_json({"op": "getParameters", "parameterNames": names, "id": rid})
        self.pump(lambda s: rid in s.parameters, timeout)
        return self.parameters[rid]

    def set_parameters(self, params: list[dict], timeout: float = 10.0) -> list[dict]:
        rid = f"set{len(self.parameters)}"
        self.ws.send_json({"op": "setParameters", "parameters": params, "id": rid})
        self.pump(lambda s: rid in s.parameters, timeout)
        return self.parameters[rid]

    def close(self) -> None:
        self.ws.close()


def validate(instance, schema: dict, path: str = "$") -> list[str]:
    """The JSON Schema keywords the cdr-rt schemas use (type, properties, required, items, minItems,
    maxItems); returns the violations, empty when the instance is valid."""
    kinds = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    errs = []
    t = schema.get("type")
    if t is not None:
        types = t if isinstance(t, list) else [t]
        ok = False
        for k in types:
            if k == "number":
                ok |= isinstance(instance, (int, float)) and not isinstance(instance, bool)
            elif k == "integer":
                ok |= isinstance(instance, int) and not isinstance(instance, bool)
            else:
                ok |= isinstance(instance, kinds[k])
        if not ok:
            return [f"{path}: {instance!r} is not of type {t}"]
    if isinstance(instance, dict):
        for key in schema.get("required", []):
            if key not in instance:
                errs.append(f"{path}: {key} is required")
        for key, sub in schema.get("properties", {}).items():
            if key in instance:
                errs += validate(instance[key], sub, f"{path}.{key}")
    if isinstance(instance, list):
        if "minItems" in schema and len(instance) < schema["minItems"]:
            errs.append(f"{path}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(instance) > schema["maxItems"]:
            errs.append(f"{path}: more than {schema['maxItems']} items")
        if "items" in schema:
            for i, x in enumerate(instance):
                errs += validate(x, schema["items"], f"{path}[{i}]")
    return errs
