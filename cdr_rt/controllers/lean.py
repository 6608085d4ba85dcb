"""Names of the former lean path, kept importable while the loop, the launcher and the bench move to
the controllers themselves (every controller is now its compiled kernel): `LeanController` is
`Controller`, `lean(ctrl, n)` the controller itself, `warm_up` the registry's."""

from __future__ import annotations

from cdr_rt.controllers.base import Controller
from cdr_rt.controllers.kernel import HAVE_NUMBA, njit
from cdr_rt.controllers.registry import warm_up

LeanController = Controller


def lean(ctrl: Controller, n: int) -> Controller:
    """The controller itself: its update is one compiled call already."""
    return ctrl


__all__ = ["HAVE_NUMBA", "LeanController", "lean", "njit", "warm_up"]
