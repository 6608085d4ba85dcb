"""The protocols cdr-rt speaks, each registered once and found by name.

A bundle ties what is spread over the packages to one `driver.protocol` name: the host's driver
(drivers/), the simulated drive speaking the same bytes (sim_bus/firmware/, imported only when a
run asks for it), the shipped robot and run files, and what the fault table sets on that robot.
Code outside drivers/ and sim_bus/firmware/ asks a bundle or a driver's hooks; it names no protocol.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from cdr_rt.service.paths import config

if TYPE_CHECKING:
    from drivers.base import Driver


def _load(ref: str) -> Any:
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class FaultTableRows:
    """What the fault table does differently on a protocol, by fault kind (cdr_rt.faults.scenarios)."""

    skips: frozenset[str] = frozenset()    # kinds the protocol cannot have (no SYNC, no torque in its frames, ...)
    expected: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))   # kind -> outcome
    params: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))  # kind -> injector
    # driver keys set on the shipped robot for the rows where only the drives' own timeouts can stop
    # them (a drive without such a timeout by default gets the others' 0.1 s)
    driver: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class Protocol:
    name: str
    driver_ref: str            # "module:Class" of the host's driver
    twin_ref: str              # "module:Class" of the simulated drive
    shipped_run: str           # configs/runs/<name>.yaml: the simulated robot on this protocol
    shipped_robot: str         # configs/robots/<name>.yaml
    fault_table: FaultTableRows = FaultTableRows()

    @property
    def fault_table_driver(self) -> Mapping[str, Any]:
        return self.fault_table.driver

    @property
    def driver(self) -> type[Driver]:
        return _load(self.driver_ref)

    @property
    def twin(self) -> type:
        """The simulated drive (imports the simulator)."""
        return _load(self.twin_ref)

    def run_file(self) -> Path:
        return config("runs", f"{self.shipped_run}.yaml")

    def robot_file(self) -> Path:
        return config("robots", f"{self.shipped_robot}.yaml")


PROTOCOLS: Mapping[str, Protocol] = MappingProxyType({p.name: p for p in (
    # CiA 402: position counts do not wrap within the travel; a current limit shows in the torque actual
    Protocol("cia402", "drivers.cia402:Cia402Driver", "sim_bus.firmware.cia402:Cia402Twin",
             "default", "paper_2dof", FaultTableRows(skips=frozenset({"encoder_wrap"}))),
    # MIT: a reply of the wrong length is not the driver's (dispatch needs 6 or 8 bytes), so it is a
    # lost frame; the motors listen on 0x001, so a babbling node takes 0x000; no SYNC and no NMT; a
    # rebooted motor comes back out of motor mode, which is the silent-drive row; the shipped robot
    # sets no firmware timeout
    Protocol("mit", "drivers.mit:MitDriver", "sim_bus.firmware.mit:MitTwin", "sim_mit", "paper_2dof_mit",
             FaultTableRows(skips=frozenset({"reboot", "foreign_frames"}),
                            expected=MappingProxyType({"corrupt_dlc": "ride through"}),
                            params=MappingProxyType({"babble": MappingProxyType({"frame_id": 0x000})}),
                            driver=MappingProxyType({"mit": {"firmware_timeout": 0.1}}))),
    # ODrive: its cyclic frames carry no torque (a current limit cannot be seen); no SYNC; no wrap
    Protocol("odrive", "drivers.odrive:OdriveDriver", "sim_bus.firmware.odrive:OdriveTwin",
             "sim_odrive", "paper_2dof_odrive",
             FaultTableRows(skips=frozenset({"encoder_wrap", "foreign_frames", "current_limit"}))),
)})


def protocol(name: str) -> Protocol:
    """The bundle of `driver.protocol: name`; a KeyError naming the known ones otherwise."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise KeyError(f"unknown protocol {name!r}: known are {', '.join(PROTOCOLS)}") from None
