"""`cdr-rt sdo`: read or write any object of a CiA 402 drive's object dictionary.

Through python `canopen`'s SDO client where it is installed (the `bench` extra): it does
expedited and segmented transfers (strings such as 0x1008 device name, 0x100A software version)
and knows every abort code. canopen runs here on the bus the tool already opened (`Network(bus)`
plus a `can.Notifier`, as `Network.connect` does, without opening a bus of its own), so it works
on any python-can interface, the simulated one included. Without canopen, the project's own
client (`Cia402Driver.sdo`, the one bring-up uses, via `drivers.session.Session.sdo`) does
expedited transfers (values of up to 4 bytes). The result says which client ran.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import can

from cdr_rt.bringup.rig import BringupRefused
from cdr_rt.config import DriverConfig
from cdr_rt.rt.timing import WallClock
from drivers import cia402
from drivers.base import BringupError
from drivers.bus_io import BusIO
from drivers.session import Session

CLIENTS = ("auto", "canopen", "cdr-rt")
NOTIFIER_CYCLE = 0.05          # [s]: canopen's notifier thread polls the bus this often


@dataclass(frozen=True)
class SdoResult:
    op: str                    # read or write
    node: int
    index: int
    sub: int
    data: bytes                # what was read or written
    client: str                # canopen or cdr-rt

    @property
    def value(self) -> int:
        return int.from_bytes(self.data, "little") if self.data else 0

    @property
    def signed(self) -> int:
        v = self.value
        return v - (1 << (8 * len(self.data))) if self.data and v >> (8 * len(self.data) - 1) else v

    def text(self) -> str:
        where = f"node {self.node} 0x{self.index:04X}:{self.sub}"
        shown = f"0x{self.value:0{2 * max(len(self.data), 1)}X} = {self.value}"
        if self.signed != self.value:
            shown += f" (signed {self.signed})"
        if len(self.data) > 4 and all(32 <= b < 127 for b in self.data.rstrip(b"\0")):     # a string (segmented)
            shown = repr(self.data.rstrip(b"\0").decode("ascii"))
        verb = "read" if self.op == "read" else "wrote"
        return f"{where}: {verb} {shown} [{len(self.data)} bytes, via {self.client}]"

    def as_dict(self) -> dict[str, Any]:
        return {"op": self.op, "node": self.node, "index": self.index, "sub": self.sub, "value": self.value,
                "signed": self.signed, "bytes": self.data.hex(), "client": self.client}


def have_canopen() -> bool:
    try:
        import canopen  # noqa: F401, PLC0415 - an optional extra (bench)
    except ImportError:
        return False
    return True


def transfer(bus: can.BusABC, node: int, index: int, sub: int = 0, value: int | None = None, size: int = 4,
             client: str = "auto", timeout: float = 1.0, clock=None, period: float = 0.001) -> SdoResult:
    """One SDO read (value None) or write on `bus`; `client`: auto (canopen if installed), canopen, cdr-rt."""
    if not 1 <= node <= 0x7F:
        raise BringupRefused(f"node {node}: CANopen node ids are 1..127")
    if not (0 <= index <= 0xFFFF and 0 <= sub <= 0xFF):
        raise BringupRefused(f"object 0x{index:X}:{sub}: the index is 16 bits, the sub-index 8")
    if value is not None:
        if size not in (1, 2, 4):
            raise BringupRefused(f"--size {size}: an expedited write is 1, 2 or 4 bytes")
        if not -(1 << (8 * size - 1)) <= value < (1 << (8 * size)):
            raise BringupRefused(f"value {value} does not fit in {size} bytes")
    if client not in CLIENTS:
        raise BringupRefused(f"client {client!r}: use one of {', '.join(CLIENTS)}")
    use_canopen = client == "canopen" or (client == "auto" and have_canopen())
    if client == "canopen" and not have_canopen():
        raise BringupRefused("the canopen client is not installed (pip install cdr-rt[bench]); --client cdr-rt "
                             "uses the project's own")
    raw = None if value is None else int(value).to_bytes(size, "little", signed=value < 0)
    if use_canopen:
        return _canopen(bus, node, index, sub, raw, timeout)
    return _own(bus, node, index, sub, value, size, timeout, clock, period)


def _canopen(bus, node: int, index: int, sub: int, raw: bytes | None, timeout: float) -> SdoResult:
    import canopen  # noqa: PLC0415 - an optional extra (bench)

    net = canopen.Network(bus)
    net.notifier = can.Notifier(bus, net.listeners, NOTIFIER_CYCLE)
    remote = canopen.RemoteNode(node, canopen.ObjectDictionary())
    net.add_node(remote)
    remote.sdo.RESPONSE_TIMEOUT = timeout
    what = f"node {node} SDO {'read' if raw is None else 'write'} 0x{index:04X}:{sub}"
    try:
        if raw is None:
            data = bytes(remote.sdo.upload(index, sub))
        else:
            remote.sdo.download(index, sub, raw)
            data = raw
    except canopen.SdoAbortedError as exc:
        raise BringupRefused(f"{what} refused: {exc}") from None
    except canopen.SdoCommunicationError as exc:
        raise BringupRefused(f"{what}: {exc} (is node {node} on this bus, and in PRE-OPERATIONAL or "
                             f"OPERATIONAL?)") from None
    finally:
        net.notifier.stop(1.0)
    return SdoResult("read" if raw is None else "write", node, index, sub, data, "canopen")


def _own(bus, node: int, index: int, sub: int, value: int | None, size: int, timeout: float, clock,
         period: float) -> SdoResult:
    d = cia402.Cia402Driver(f"node {node}", DriverConfig(protocol="cia402", node_id=node), period)
    io = BusIO("bus", bus, [d])
    session = Session({"bus": io}, clock or WallClock(), period, timeout=timeout)
    try:
        got = session.sdo(d, index, sub, value, size)
    except BringupError as exc:
        raise BringupRefused(str(exc)) from None
    if value is None:
        data = int(got or 0).to_bytes(cia402.expedited_size(d.sdo_last), "little")
        return SdoResult("read", node, index, sub, data, "cdr-rt")
    return SdoResult("write", node, index, sub, int(value).to_bytes(size, "little", signed=value < 0), "cdr-rt")


__all__ = ["CLIENTS", "SdoResult", "have_canopen", "transfer"]
