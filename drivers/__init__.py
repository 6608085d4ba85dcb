"""CAN protocol adapters: one driver per joint, chosen by the robot config's `driver.protocol`."""

from .base import Driver, DriverFault, Feedback, ProtocolError
from .cia402 import Cia402Driver
from .mit import MitDriver
from .odrive import OdriveDriver

DRIVERS: dict[str, type[Driver]] = {d.protocol: d for d in (Cia402Driver, MitDriver, OdriveDriver)}


def make_driver(joint, period: float) -> Driver:
    """The driver for a JointConfig."""
    return DRIVERS[joint.driver.protocol](joint.name, joint.driver, period)


__all__ = ["Driver", "DriverFault", "Feedback", "ProtocolError", "DRIVERS", "make_driver"]
