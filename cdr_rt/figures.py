"""Figures in the style of the paper's Fig. 1 and Fig. 4 (matplotlib, PNG; the `plot` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .study import StudyResult

DEG = 180.0 / np.pi
COLORS = {"pid_nftsm": "tab:red", "wang_nftsm": "tab:blue", "van_pid_nftsm": "tab:green",
          "tde_pd": "tab:purple", "pid": "tab:gray"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def study_figure(case: str, runs: Sequence[tuple[str, StudyResult]], path: Path) -> None:
    """(a) tracking (b) error (c) torque (d) error zoom at a peak (e) N - Nhat (f) gains (g) Van's u_hat."""
    plt = _plt()
    fig, ax = plt.subplots(7, 2, figsize=(13, 20))
    t = runs[0][1].t
    for name, res in runs:
        s = res.row(0)
        c = COLORS.get(name, None)
        for j in range(2 if s["q"].shape[1] > 1 else 1):
            ax[0, j].plot(t, s["q"][:, j] * DEG, color=c, lw=0.8, label=name)
            ax[1, j].plot(t, s["e"][:, j] * DEG, color=c, lw=0.8, label=name)
            ax[2, j].plot(t, s["tau"][:, j], color=c, lw=0.8, label=name)
            ax[4, j].plot(t, s["n_true"][:, j] - s["nhat"][:, j], color=c, lw=0.6, label=name)
            if not np.all(np.isnan(s["gain"][:, j])):
                ax[5, j].plot(t, s["gain"][:, j], color=c, lw=0.9,
                              label="k3hat" if name == "pid_nftsm" else ("k4hat" if "van" in name else name))
            if name == "van_pid_nftsm":
                ax[6, j].plot(t, s["ed"][:, j] * DEG, color="k", lw=0.6, label="ed [deg/s]")
                ax[6, j].plot(t, s["u_hat"][:, j], color="tab:green", lw=0.6, label="u_hat")
                ax[6, j].plot(t, s["ed_singular"][:, j], color="tab:orange", lw=0.6, label="|ed|^(1-th2)")
    s0 = runs[0][1].row(0)
    for j in range(min(2, s0["q"].shape[1])):
        ax[0, j].plot(t, s0["ref"][:, j] * DEG, "k--", lw=0.8, label="reference")
        # (d) zoom around the reference's first peak after 1 s
        k1 = int(np.searchsorted(t, 1.0))
        kp = k1 + int(np.argmax(np.abs(s0["ref"][k1:, j])))
        lo, hi = max(0, kp - 300), min(len(t), kp + 300)
        for name, res in runs:
            ax[3, j].plot(t[lo:hi], res.row(0)["e"][lo:hi, j] * DEG, color=COLORS.get(name), lw=0.9, label=name)
        titles = ["(a) tracking [deg]", "(b) error [deg]", "(c) torque [N m]", "(d) error at a peak [deg]",
                  "(e) N - Nhat [N m]", "(f) adaptive gains", "(g) Van: ed, u_hat, |ed|^(1-th2)"]
        for i, title in enumerate(titles):
            ax[i, j].set_title(f"joint {j + 1}: {title}", fontsize=9)
            ax[i, j].grid(alpha=0.3)
            ax[i, j].legend(fontsize=7, loc="upper right")
        ax[6, j].set_xlabel("t [s]")
    fig.suptitle(f"{case}: substitute rigid part", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def variants_figure(case: str, runs: Sequence[tuple[str, StudyResult]], path: Path) -> None:
    """Fig. 4 style: the proposed control's error and k3hat per variant (disturbance amplitude)."""
    plt = _plt()
    fig, ax = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    for label, res in runs:
        s = res.row(0)
        for j in range(min(2, s["q"].shape[1])):
            ax[0, j].plot(res.t, s["e"][:, j] * DEG, lw=0.8, label=label)
            ax[1, j].plot(res.t, s["tau"][:, j], lw=0.8, label=label)
            ax[2, j].plot(res.t, s["gain"][:, j], lw=0.8, label=label)
    for j in range(2):
        for i, title in enumerate(["error [deg]", "torque [N m]", "k3hat"]):
            ax[i, j].set_title(f"joint {j + 1}: {title}", fontsize=9)
            ax[i, j].grid(alpha=0.3)
            ax[i, j].legend(fontsize=7)
        ax[2, j].set_xlabel("t [s]")
    fig.suptitle(f"{case}: proposed control per disturbance amplitude (substitute rigid part)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
