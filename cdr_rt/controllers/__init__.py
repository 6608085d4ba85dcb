"""Controllers: pure math on arrays (..., n_joints). A new controller is a new file plus one line here."""

from .base import Controller, Measurement, Reference
from .pid import Pid
from .pid_nftsm import PidNftsm
from .tde_pd import TdePd
from .van_pid_nftsm import VanPidNftsm
from .wang_nftsm import WangNftsm

REGISTRY: dict[str, type[Controller]] = {c.name: c for c in (PidNftsm, WangNftsm, VanPidNftsm, TdePd, Pid)}

__all__ = ["Controller", "Measurement", "Reference", "REGISTRY"]
