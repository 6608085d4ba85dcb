"""Figures in the style of the paper's Fig. 1 and Fig. 4 (matplotlib: the `plot` extra).

Drawn at the printed size (7.16 in, a two-column page's width) with 7.5-9 pt text, so a PNG
at 300 dpi, a PDF or an SVG goes into a paper or a talk as it is. One legend per figure, with
the paper's names; the proposed controller in black, drawn on top of the others (the paper's
colours: Van blue, Wang red). Panels whose first instants dwarf the rest (the torque and
N - Nhat at t = 0) are scaled to what follows and say what is off scale.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:     # the study's runner drives the simulator: a daemon drawing a recording never loads it
    from cdr_rt.study.runner import StudyResult

DEG = 180.0 / np.pi
NAMES = {"pid_nftsm": "proposed", "wang_nftsm": "TDE-NFTSM (Y. Wang)", "van_pid_nftsm": "PID-NFTSM (M. Van)",
         "tde_pd": "TDE-PD", "pid": "PID"}
COLORS = {"pid_nftsm": "black", "wang_nftsm": "tab:red", "van_pid_nftsm": "tab:blue",
          "tde_pd": "tab:purple", "pid": "tab:gray"}
PROPOSED = "pid_nftsm"
LABEL = "substitute rigid part"
K3, K4, UHAT, ED = r"$\hat{k}_3$", r"$\hat{k}_4$", r"$\hat{u}$", r"$\dot{e}$"
# every number of the study carries it (see configs/robots/paper_2dof.yaml)
SINGULAR = r"$|\dot{e}|^{1-\vartheta_2}$"
WIDTH = 7.16                   # in: the text width of a two-column paper
SETTLE = 0.5                   # s: the initial transient that off-scale panels leave out
STYLE = {"font.size": 8, "axes.titlesize": 8.5, "axes.titlelocation": "left", "axes.labelsize": 8,
         "xtick.labelsize": 7.5, "ytick.labelsize": 7.5, "legend.fontsize": 8, "legend.title_fontsize": 8,
         "lines.linewidth": 0.8, "axes.grid": True, "grid.alpha": 0.3, "grid.linewidth": 0.5,
         "axes.spines.top": False, "axes.spines.right": False, "axes.linewidth": 0.6,
         "savefig.dpi": 300, "pdf.fonttype": 42, "svg.fonttype": "none", "path.simplify": True}


def pyplot():
    import matplotlib  # noqa: PLC0415 - optional extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 - optional extra

    return plt


_plt = pyplot      # the old name, still imported elsewhere


def name_of(controller: str) -> str:
    """The paper's name for a controller id (the id itself for one the paper does not have)."""
    return NAMES.get(controller, controller)


@contextmanager
def figure(nrows: int, ncols: int, height: float, **kw: Any) -> Iterator[tuple[Any, np.ndarray]]:
    """A figure at the printed size in the shared style; closed on exit."""
    plt = pyplot()
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(nrows, ncols, figsize=(WIDTH, height), squeeze=False, layout="constrained", **kw)
        try:
            yield fig, ax
        finally:
            plt.close(fig)


def save(fig: Any, path: str | Path) -> Path:
    """PNG at 300 dpi, or PDF / SVG by the suffix; no timestamps, so a rerun gives the same file."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    meta = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}.get(fmt, {})
    plt = pyplot()
    with plt.rc_context(STYLE):
        fig.savefig(path, format=fmt, metadata=meta)
    return path


def _drawing_order(runs: Sequence[tuple[str, StudyResult]]) -> list[tuple[str, StudyResult]]:
    """Van's chattering trace first (it would hide the others), the proposed controller last, on top."""
    return sorted(runs, key=lambda r: (r[0] == PROPOSED) - (r[0] == "van_pid_nftsm"))


def _line(ax: Any, t: np.ndarray, y: np.ndarray, name: str) -> None:
    top = name == PROPOSED
    ax.plot(t, y, color=COLORS.get(name), lw=1.0 if top else 0.7, zorder=3 if top else 2,
            alpha=1.0 if top else 0.85, label=name_of(name))


def scale_after_transient(ax: Any, t: np.ndarray, ys: Sequence[np.ndarray], unit: str, t0: float = SETTLE) -> None:
    """Scale the y axis to t >= t0 when the start would flatten the rest, and say what is off scale."""
    k = int(np.searchsorted(t, t0))
    if k >= len(t) - 2:
        return
    tail = np.concatenate([np.asarray(y[k:], float).ravel() for y in ys])
    full = np.concatenate([np.asarray(y, float).ravel() for y in ys])
    tail, full = tail[np.isfinite(tail)], full[np.isfinite(full)]
    if not len(tail):
        return
    lo, hi = float(tail.min()), float(tail.max())
    flo, fhi = float(full.min()), float(full.max())
    span = max(hi - lo, 1e-9)
    if flo >= lo - 0.5 * span and fhi <= hi + 0.5 * span:
        return                                          # nothing dwarfs the rest: the full range
    pad = 0.08 * span
    ax.set_ylim(lo - pad, hi + pad)
    off = [f"min {flo:.3g}"] * (flo < lo - pad) + [f"max {fhi:.3g}"] * (fhi > hi + pad)
    ax.text(0.06, 0.96, f"off scale for t < {t0:g} s: {', '.join(off)} {unit}", transform=ax.transAxes,
            ha="left", va="top", fontsize=7, color="0.25", zorder=5,
            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.7", "lw": 0.4, "alpha": 0.9})


def _peak_window(t: np.ndarray, ref: np.ndarray, half: float = 0.3) -> slice:
    """Around the reference's largest excursion after 1 s (where the paper enlarges the error)."""
    k1 = int(np.searchsorted(t, 1.0))
    if k1 >= len(t) - 1:
        k1 = 0
    kp = k1 + int(np.argmax(np.abs(ref[k1:])))
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    w = int(round(half / dt))
    return slice(max(0, kp - w), min(len(t), kp + w))


def _joints(runs: Sequence[tuple[str, StudyResult]]) -> int:
    return runs[0][1].row(0)["q"].shape[1]


def _legend(fig: Any, ax: Any, title: str, extra: Sequence[Any] = ()) -> None:
    handles, labels = ax.get_legend_handles_labels()
    order = [i for i, l in enumerate(labels) if l == NAMES[PROPOSED]] + \
        [i for i, l in enumerate(labels) if l != NAMES[PROPOSED]]
    h = [handles[i] for i in order] + list(extra)
    fig.legend(h, [x.get_label() for x in h], loc="outside upper center", ncol=min(len(h), 4), frameon=False,
               title=title, handlelength=2.2)


def _bottom(ax: np.ndarray) -> None:
    for a in ax[-1]:
        a.set_xlabel("t [s]")


def study_figure(case: str, runs: Sequence[tuple[str, StudyResult]], path: str | Path) -> Path:
    """Fig. 1 (a)-(e): tracking, error, torque, error near a peak, TDE error N - Nhat; one column per joint."""
    n = _joints(runs)
    t = runs[0][1].t
    s0 = runs[0][1].row(0)
    ordered = _drawing_order(runs)
    with figure(5, n, 8.2) as (fig, ax):
        for j in range(n):
            col = ax[:, j]
            win = _peak_window(t, s0["ref"][:, j])
            for name, res in ordered:
                s = res.row(0)
                _line(col[0], t, s["q"][:, j] * DEG, name)
                _line(col[1], t, s["e"][:, j] * DEG, name)
                _line(col[2], t, s["tau"][:, j], name)
                _line(col[3], t[win], s["e"][win, j] * DEG, name)
                _line(col[4], t, s["n_true"][:, j] - s["nhat"][:, j], name)
            col[0].plot(t, s0["ref"][:, j] * DEG, color="0.45", ls="--", lw=0.8, zorder=4, label="reference")
            scale_after_transient(col[2], t, [r.row(0)["tau"][:, j] for _, r in runs], "N m")
            scale_after_transient(col[4], t, [r.row(0)["n_true"][:, j] - r.row(0)["nhat"][:, j] for _, r in runs],
                                  "N m")
            scale_after_transient(col[1], t, [r.row(0)["e"][:, j] * DEG for _, r in runs], "deg")
            jt = f"joint {j + 1}"
            for a, (letter, title, ylabel) in zip(col, [
                    ("a", "tracking", "q [deg]"), ("b", "tracking error", "e [deg]"),
                    ("c", "control torque", r"$\tau$ [N m]"),
                    ("d", f"tracking error, enlarged at t = {t[(win.start + win.stop) // 2]:.1f} s", "e [deg]"),
                    ("e", "TDE error", r"$N - \hat{N}$ [N m]")]):
                a.set_title(f"({letter}) {jt}: {title}")
                a.set_ylabel(ylabel)
        _bottom(ax)
        _legend(fig, ax[0, 0], f"{case}, {LABEL}")
        return save(fig, path)


def gains_figure(case: str, runs: Sequence[tuple[str, StudyResult]], path: str | Path,
                 gains: dict[str, dict] | None = None) -> Path:
    """Fig. 1 (f)-(h): the adaptive gains, each on its own axis (k3hat 1-20, k4hat up to ~1000), and
    Van's singular term: u_hat, and ed with |ed|^(1-th2) near a peak (the paper's right y-axis)."""
    gains = gains or {}
    series = {n: r.row(0) for n, r in runs}
    has_prop, has_van = PROPOSED in series, "van_pid_nftsm" in series
    others = [(n, r) for n, r in runs if r.gain_name and n not in (PROPOSED, "van_pid_nftsm")]
    rows = ["k3"] * has_prop + ["k4"] * has_van + ["other"] * bool(others) + ["uhat", "zoom"] * has_van
    if not rows:
        raise ValueError("no adaptive gain to draw: neither the proposed controller nor Van's ran")
    n = _joints(runs)
    t = runs[0][1].t
    ref = runs[0][1].row(0)["ref"]
    with figure(len(rows), n, 1.55 * len(rows) + 0.7) as (fig, ax):
        for j in range(n):
            for a, row in zip(ax[:, j], rows):
                _gain_panel(a, row, j, t, ref, series, others, gains)
        _bottom(ax)
        shown = [n for n, _ in runs if n in (PROPOSED, "van_pid_nftsm")] + [n for n, _ in others]
        handles = [_proxy(n) for n in sorted(shown, key=lambda n: n != PROPOSED)]
        fig.legend(handles, [h.get_label() for h in handles], loc="outside upper center",
                   ncol=min(len(handles), 4), frameon=False, title=f"{case}, {LABEL}")
        return save(fig, path)


def _gain_panel(a, row: str, j: int, t: np.ndarray, ref: np.ndarray, series: dict, others: list,
                gains: dict[str, dict]) -> None:
    """One panel of gains_figure: `row` (k3, k4, other, uhat, zoom) of joint j."""
    jt = f"joint {j + 1}"
    if row == "k3":
        _k3_panel(a, j, t, series[PROPOSED]["gain"][:, j], gains.get(PROPOSED, {}))
    elif row == "k4":
        _line(a, t, series["van_pid_nftsm"]["gain"][:, j], "van_pid_nftsm")
        a.set_title(f"(f′) {jt}: adaptive gain {K4}, M. Van (only grows)")
        a.set_ylabel(K4)
    elif row == "other":
        for name, r in others:
            _line(a, t, r.row(0)["gain"][:, j], name)
        a.set_title(f"{jt}: adaptive gains of the other controllers")
        a.set_ylabel("gain")
    elif row == "uhat":
        s = series["van_pid_nftsm"]
        a.plot(t, s["u_hat"][:, j], color=COLORS["van_pid_nftsm"], lw=0.6)
        scale_after_transient(a, t, [s["u_hat"][:, j]], "rad/s²")
        a.set_title(f"(g) {jt}: M. Van's singular term {UHAT} (eq. 37)")
        a.set_ylabel(UHAT + r" [rad/s$^2$]")
    else:
        s = series["van_pid_nftsm"]
        win = _peak_window(t, ref[:, j])
        a.plot(t[win], s["ed"][win, j] * DEG, color=COLORS["van_pid_nftsm"], lw=0.9)
        a.axhline(0, color="0.6", lw=0.5)
        a.set_ylabel(ED + " [deg/s]", color=COLORS["van_pid_nftsm"])
        b = a.twinx()
        b.plot(t[win], s["ed_singular"][win, j], color="tab:orange", lw=0.8)
        b.set_ylabel(SINGULAR, color="tab:orange")
        b.tick_params(axis="y", colors="tab:orange", labelsize=7.5)
        b.grid(False)
        b.spines["right"].set_visible(True)
        a.set_title(f"(h) {jt}: Van's {ED} and {SINGULAR}, enlarged")


def _k3_panel(a, j: int, t: np.ndarray, gain: np.ndarray, bounds: dict) -> None:
    """The proposed law's bounded gain k3hat with its configured bounds marked."""
    _line(a, t, gain, PROPOSED)
    for key, label in (("k3min", r"$k_{3,\min}$"), ("k3max", r"$k_{3,\max}$")):
        v = _of_joint(bounds.get(key), j)
        if v is not None:
            a.axhline(v, color="0.5", ls=":", lw=0.8)
            a.annotate(f"{label} = {v:g}", (1.0, v), xycoords=("axes fraction", "data"),
                       xytext=(3, 0), textcoords="offset points", ha="left", va="center",
                       fontsize=7, color="0.35", annotation_clip=False)
    hi = _of_joint(bounds.get("k3max"), j)
    if hi is not None:
        a.set_ylim(0, hi * 1.12)
    a.set_title(f"(f) joint {j + 1}: adaptive gain {K3}, proposed (bounded)")
    a.set_ylabel(K3)


def _of_joint(v: Any, j: int) -> float | None:
    """A gain given as a scalar (every joint) or per joint."""
    if isinstance(v, (list, tuple)):
        return float(v[j]) if j < len(v) else None
    return None if v is None else float(v)


def _proxy(name: str) -> Any:
    from matplotlib.lines import Line2D  # noqa: PLC0415 - optional extra

    return Line2D([], [], color=COLORS.get(name), lw=1.0 if name == PROPOSED else 0.8, label=name_of(name))


def _variant_label(v: str) -> str:
    key, _, val = v.partition("=")
    if key == "case.disturbance.amplitude" or key.endswith("disturbance.amplitude"):
        return rf"$\tau_d$ amplitude {float(val):g} N m"
    return f"{key} = {val}"


def variants_figure(case: str, runs: Sequence[tuple[str, StudyResult]], path: str | Path) -> Path:
    """Fig. 4: the proposed control's error, torque and k3hat per variant (e.g. disturbance amplitude)."""
    n = _joints([(PROPOSED, runs[0][1])])
    t = runs[0][1].t
    plt = pyplot()
    colors = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, len(runs)))
    with figure(3, n, 5.4, sharex=True) as (fig, ax):
        for j in range(n):
            for (label, res), c in zip(runs, colors):
                s = res.row(0)
                ax[0, j].plot(t, s["e"][:, j] * DEG, color=c, lw=0.8, label=_variant_label(label))
                ax[1, j].plot(t, s["tau"][:, j], color=c, lw=0.8)
                ax[2, j].plot(t, s["gain"][:, j], color=c, lw=0.8)
            scale_after_transient(ax[1, j], t, [r.row(0)["tau"][:, j] for _, r in runs], "N m")
            scale_after_transient(ax[0, j], t, [r.row(0)["e"][:, j] * DEG for _, r in runs], "deg")
            for i, (title, ylabel) in enumerate([("tracking error", "e [deg]"), ("control torque", r"$\tau$ [N m]"),
                                                 (f"adaptive gain {K3}", K3)]):
                ax[i, j].set_title(f"({'abc'[i]}) joint {j + 1}: {title}")
                ax[i, j].set_ylabel(ylabel)
        _bottom(ax)
        h, l = ax[0, 0].get_legend_handles_labels()
        fig.legend(h, l, loc="outside upper center", ncol=min(len(h), 4), frameon=False,
                   title=f"{case}: proposed control per disturbance, {LABEL}")
        return save(fig, path)


def robustness_figure(path: str | Path, scores: Mapping[str, Sequence[float]], trials: int) -> Path:
    """Box plot of the RMS error after 1 s per controller over the Monte Carlo plants (log axis)."""
    with figure(1, 1, 3.2) as (fig, ax):
        a = ax[0, 0]
        names = list(scores)
        bp = a.boxplot([[x for x in scores[n] if np.isfinite(x)] or [np.nan] for n in names],
                       tick_labels=[name_of(n) for n in names], patch_artist=True, widths=0.5,
                       medianprops={"color": "black", "lw": 1.2})
        for patch, n in zip(bp["boxes"], names):
            patch.set(facecolor="white", edgecolor=COLORS.get(n, "black"))
        a.set_yscale("log")
        a.set_ylabel("RMS tracking error after 1 s [deg]")
        a.set_title(f"robustness over {trials} random plants ({LABEL})")
        return save(fig, path)
