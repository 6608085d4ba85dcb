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
class Protocol:
    name: str
    driver_ref: str            # "module:Class" of the host's driver
    twin_ref: str              # "module:Class" of the simulated drive
    shipped_run: str           # configs/runs/<name>.yaml: the simulated robot on this protocol
    shipped_robot: str         # configs/robots/<name>.yaml
    # driver keys the fault table sets on the shipped robot for the rows where only the drives'
    # own timeouts can stop them (a drive without such a timeout by default gets the others' 0.1 s)
    fault_table_driver: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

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
    Protocol("cia402", "drivers.cia402:Cia402Driver", "sim_bus.firmware.cia402:Cia402Twin",
             "default", "paper_2dof"),
    Protocol("mit", "drivers.mit:MitDriver", "sim_bus.firmware.mit:MitTwin",
             "sim_mit", "paper_2dof_mit", MappingProxyType({"mit": {"firmware_timeout": 0.1}})),
    Protocol("odrive", "drivers.odrive:OdriveDriver", "sim_bus.firmware.odrive:OdriveTwin",
             "sim_odrive", "paper_2dof_odrive"),
)})


def protocol(name: str) -> Protocol:
    """The bundle of `driver.protocol: name`; a KeyError naming the known ones otherwise."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise KeyError(f"unknown protocol {name!r}: known are {', '.join(PROTOCOLS)}") from None
