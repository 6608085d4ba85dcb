"""`driver.protocol` in the robot file -> the driver class, as cdr_rt.protocols registers it (once)."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from cdr_rt.protocols import PROTOCOLS

from .base import Driver

DRIVERS: Mapping[str, type[Driver]] = MappingProxyType({name: p.driver for name, p in PROTOCOLS.items()})


def make_driver(joint, period: float) -> Driver:
    """The driver for a JointConfig, told the joint's torque clamp."""
    driver = DRIVERS[joint.driver.protocol](joint.name, joint.driver, period)
    driver.torque_limit = joint.limits.torque
    return driver
