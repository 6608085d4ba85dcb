"""The controller registry and the one way to build a controller from configuration.

A new controller is a module defining a `Controller` subclass plus one `register(...)` line
(in `cdr_rt/controllers/__init__.py`, or in the user's own code before the config is loaded).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cdr_rt.controllers.base import Controller, Measurement, Reference, params_as_arrays
from cdr_rt.controllers.kernel import HAVE_NUMBA
from cdr_rt.estimation import EstimationConfig

REGISTRY: dict[str, type[Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    """Add a controller class under its `name` (usable as a decorator)."""
    if not getattr(cls, "name", "") or cls.name == "base":
        raise ValueError(f"{cls.__name__} needs a `name` to be registered")
    REGISTRY[cls.name] = cls
    return cls


def make_controller(cfgs: Any, period: float, torque_lag: int = 0) -> Controller:
    """One controller for one ControllerConfig, or for a batch of configs of one type (gains on axis 0).

    torque_lag: periods between a commanded torque and the first sample that shows it, beyond
    one (the drive's feedback delay); the TDE pairs torques and accelerations across it.
    """
    if not isinstance(cfgs, Sequence):
        cls = REGISTRY[cfgs.type]
        return cls(params_as_arrays(cfgs.gains), period, cfgs.estimation, cfgs.bumpless_time, torque_lag)
    types = {c.type for c in cfgs}
    if len(types) != 1:
        raise ValueError(f"a batch needs one controller type, got {sorted(types)}")
    ests = {c.estimation for c in cfgs}
    if len(ests) != 1:
        raise ValueError("a batch needs one estimation configuration")
    cls = REGISTRY[types.pop()]
    per = [params_as_arrays(c.gains) for c in cfgs]
    params: dict[str, Any] = {}
    for k in per[0]:
        vals = [p[k] for p in per]
        if isinstance(vals[0], np.ndarray) or vals[0] is None:
            if all(v is None for v in vals):
                params[k] = None
            else:
                params[k] = np.stack([np.broadcast_to(v, per[0]["mbar"].shape if "mbar" in per[0] else v.shape)
                                      for v in vals])
        else:
            if len(set(vals)) != 1:
                raise ValueError(f"a batch needs one value of {k!r}, got {sorted(set(vals))}")
            params[k] = vals[0]
    return cls(params, period, ests.pop(), cfgs[0].bumpless_time, torque_lag)


def make_default(type_name: str, n_joints: int, period: float, estimation: EstimationConfig,
                 mbar: np.ndarray | None = None, torque_lag: int = 0) -> Controller:
    """A controller with its default gains for n joints (the safety stage's fallback, 'hold').

    mbar: the running controller's Mbar, so a TDE fallback takes over with the inertia the
    running law was tuned with, not its class default.
    """
    cls = REGISTRY[type_name]
    params = params_as_arrays(cls.Gains())
    if mbar is not None and "mbar" in params:
        params["mbar"] = np.asarray(mbar, dtype=float)
    params = {k: (np.broadcast_to(v, (n_joints,)).copy() if isinstance(v, np.ndarray) else v)
              for k, v in params.items()}
    return cls(params, period, estimation, torque_lag=torque_lag)


def warm_up() -> None:
    """Compile (or load from numba's cache) every registered law's kernel now, not in the first
    control cycle: a start, an update with and without hold, the bound watchdog."""
    if not HAVE_NUMBA:
        return
    z = np.zeros(2)
    for cls in REGISTRY.values():
        c = make_default(cls.name, 2, 0.001, EstimationConfig())     # the defaults are for 2 joints
        c.reset(Measurement(z, z, z, z), Reference(z, z, z), z)
        c.update(Measurement(z, z, z, z, True), Reference(z, z, z))
        c.update(Measurement(z, z, z, z, np.zeros(2, dtype=np.bool_)), Reference(z, z, z))
        c.gains_out_of_bounds()
        c.internals_finite()
        c.healthy()
