"""The nonsingular fast terminal sliding surface of eqs (6)-(9): lam1, lam2 of eq (8) from the
gains (once, at construction), and the surface itself on arrays (the kernels' kernel.surface)."""

from __future__ import annotations

import numpy as np

from cdr_rt.controllers import kernel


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


_surface = np.vectorize(kernel.surface, otypes=[float, float, float])


def surface(e, ed, eta1, eta2, rho1, rho2, delta, lam1, lam2):
    """w(e) of eq (7), wd of eq (9) and sbar, elementwise: kernel.surface on arrays (for tests
    and figures; the laws call kernel.surface per row)."""
    return _surface(e, ed, eta1, eta2, rho1, rho2, delta, lam1, lam2)
