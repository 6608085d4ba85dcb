"""The drives' side of the wire: simulated firmware for each protocol."""

from .cia402 import Cia402Twin
from .mit import MitTwin
from .odrive import OdriveTwin

TWINS = {t.protocol: t for t in (Cia402Twin, MitTwin, OdriveTwin)}
