"""The nonsingular fast terminal sliding surface w(e), wd(e) of eqs (6)-(9), shared."""

from __future__ import annotations

import numpy as np


def lambdas(rho1: np.ndarray, rho2: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lam1, lam2 of eq (8), which make w and wd continuous at |e| = Delta.

    With Delta = 0 or rho2 = 1 (the tuning guideline's step 1) both are 0.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok = (delta > 0) & (rho2 != 1)
        d = np.where(delta > 0, delta, 1.0)
        r2m1 = np.where(rho2 != 1, rho2 - 1.0, 1.0)
        lam1 = np.where(ok, (rho2 - rho1) / r2m1 * d ** (rho1 - 1.0), 0.0)
        lam2 = np.where(ok, (rho1 - 1.0) / r2m1 * d ** (rho1 - rho2), 0.0)
    return lam1, lam2


def surface(e: np.ndarray, ed: np.ndarray, eta1, eta2, rho1, rho2, delta, lam1, lam2):
    """w(e) of eq (7) and wd of eq (9); returns (w, wd, sbar).

    Near branch (sbar != 0 and |e| < Delta): w = lam1 e + lam2 sig(e)^rho2, a smooth
    polynomial that avoids the singular |e|^(rho1-1) of the far branch near e = 0.
    Far branch: w = sig(e)^rho1, wd = rho1 |e|^(rho1-1) ed (0 where e = 0).
    Written with few numpy calls: a 2-joint update is dominated by per-call overhead.
    """
    ae = np.abs(e)
    nz = ae > 0
    ae_safe = ae + ~nz                          # 1 where e = 0, so no 0**negative
    pow1 = ae_safe ** rho1
    sig1 = pow1 * np.sign(e)                    # sig(e)^rho1, 0 at e = 0
    sbar = ed + eta1 * e + eta2 * sig1
    near = (ae < delta) & (sbar != 0)
    pow2 = ae ** (rho2 - 1.0)                   # 0 at e = 0 for rho2 > 1 (lam2 = 0 when rho2 = 1)
    w = np.where(near, e * (lam1 + lam2 * pow2), sig1)
    wd = np.where(near, lam1 + lam2 * rho2 * pow2, rho1 * pow1 / ae_safe * nz) * ed
    return w, wd, sbar
