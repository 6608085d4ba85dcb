"""Controllers: pure math on arrays (..., n_joints). A new controller is a new file plus one `register` line."""

from cdr_rt.controllers.base import Controller, Measurement, Reference
from cdr_rt.controllers.pid import Pid
from cdr_rt.controllers.pid_nftsm import PidNftsm
from cdr_rt.controllers.registry import REGISTRY, make_controller, make_default, register
from cdr_rt.controllers.tde_pd import TdePd
from cdr_rt.controllers.van_pid_nftsm import VanPidNftsm
from cdr_rt.controllers.wang_nftsm import WangNftsm

for _cls in (PidNftsm, WangNftsm, VanPidNftsm, TdePd, Pid):
    register(_cls)

__all__ = ["Controller", "Measurement", "Reference", "REGISTRY", "make_controller", "make_default", "register"]
