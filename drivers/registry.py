"""The protocol registry: `driver.protocol` in the robot file -> the driver class."""

from __future__ import annotations

from .base import Driver
from .cia402 import Cia402Driver
from .mit import MitDriver
from .odrive import OdriveDriver

DRIVERS: dict[str, type[Driver]] = {d.protocol: d for d in (Cia402Driver, MitDriver, OdriveDriver)}


def make_driver(joint, period: float) -> Driver:
    """The driver for a JointConfig, told the joint's torque clamp."""
    driver = DRIVERS[joint.driver.protocol](joint.name, joint.driver, period)
    driver.torque_limit = joint.limits.torque
    return driver
