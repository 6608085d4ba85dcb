"""`cdr-rt estimators`: the state estimators compared under real encoders, sensor delay and for the TDE margin.

One table: estimator x encoder (ideal; 20, 18, 17, 16, 14 bit at the joint; 17 bit on the motor
through the 10:1 gear) x sensor delay (0, 1 period) -> the proposed controller's case-1 RMS and
max tracking error after 1 s (gains of configs/controllers/pid_nftsm_robot.yaml, substitute rigid
part), whether it diverged, the ratio to the ideal-sensor RMS of the paper's law, and the TDE
stability margin: the largest stable Mbar per joint.

"Stable" at one Mbar: the run (that joint's Mbar scaled, the others nominal) did not diverge
(the study runner's |e| > 90 deg or a non-finite state) and its max |e| after 1 s stays below
`--bound-deg` (1 deg) on every joint, which a limit cycle does not. The largest stable Mbar is
the largest value of the grid (nominal x 2^(k/4)) with every grid value below it stable too.

Runs go through the lockstep study runner, batched: one batch per (estimator, delay) holds every
encoder and every margin row. With a sensor delay of d periods, every estimator gets
`torque_delay: d` (the torque that moved the sample is d samples older than the last one) and the
TDE L = 1 + d, which is what the control loop does for drives whose feedback is one cycle old.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cdr_rt.config import RunConfig, load_run, load_section
from cdr_rt.study.runner import simulate, with_overrides

ROOT = Path(__file__).resolve().parents[2]
RUN = ROOT / "configs" / "runs" / "study_case1.yaml"
CONTROLLER = ROOT / "configs" / "controllers" / "pid_nftsm_robot.yaml"
LABEL = "substitute rigid part"
TARGET_IDEAL, TARGET_17 = 1.2, 2.0     # x the ideal-sensor RMS, same configuration (docs/estimators.md)


@dataclass(frozen=True)
class Candidate:
    name: str
    label: str
    estimation: dict[str, Any]


# The tuned entries (the *_j rows) come from scripts/estimator_tuning.py: bandwidth and the
# model's inertia J swept on case 1 at the ideal sensor and 17 bit; docs/estimators.md has it.
J_TUNED = [0.75, 0.4]
CANDIDATES: tuple[Candidate, ...] = (
    Candidate("differences", "backward differences, no filter (the paper's eq 18)", {}),
    Candidate("filters", "qd 2nd order 70 Hz + Nhat 1st order 50 Hz (pid_nftsm_robot.yaml today)",
              {"velocity_filter": {"order": 2, "cutoff_hz": 70.0}, "nhat_filter": {"order": 1, "cutoff_hz": 50.0}}),
    Candidate("kalman", "Kalman filter, white-noise jerk, 350 Hz",
              {"method": "kalman", "kalman": {"bandwidth_hz": 350.0}}),
    Candidate("eso", "linear ESO as a differentiator (b0 = 0), 450 Hz",
              {"method": "eso", "eso": {"bandwidth_hz": 450.0}}),
    Candidate("levant", "Levant differentiator, L = 1e4 rad/s^3",
              {"method": "levant", "levant": {"lipschitz": 1.0e4}}),
    Candidate("kalman+tau", "Kalman filter, torque input, J = Mbar, 150 Hz",
              {"method": "kalman", "kalman": {"bandwidth_hz": 150.0, "torque_input": True}}),
    Candidate("eso+tau", "ESO, torque input, b0 = 1/Mbar, 100 Hz",
              {"method": "eso", "eso": {"bandwidth_hz": 100.0, "torque_input": True}}),
    Candidate("levant+tau_j", f"Levant, torque input, J = {J_TUNED}, L = 300, current",
              {"method": "levant", "levant": {"lipschitz": 300.0, "torque_input": True, "current": True,
                                              "inertia": J_TUNED}}),
    Candidate("eso+tau_j", f"ESO, torque input, J = {J_TUNED}, 70 Hz",
              {"method": "eso", "eso": {"bandwidth_hz": 70.0, "torque_input": True, "inertia": J_TUNED}}),
    Candidate("kalman+tau_j", f"Kalman filter, torque input, J = {J_TUNED}, 70 Hz",
              {"method": "kalman", "kalman": {"bandwidth_hz": 70.0, "torque_input": True, "inertia": J_TUNED}}),
)

MOTOR_RES = 2 * math.pi / (2 ** 17 * 10.0)    # the CiA 402 robot: 2^17 counts per motor turn, 10:1
SENSORS: dict[str, dict[str, Any]] = {
    "ideal": {"location": "joint"},
    "20": {"location": "joint", "bits": 20},
    "18": {"location": "joint", "bits": 18},
    "17": {"location": "joint", "bits": 17},
    "16": {"location": "joint", "bits": 16},
    "14": {"location": "joint", "bits": 14},
    "motor17": {"location": "motor", "resolution_rad": MOTOR_RES},
}
SENSOR_LABEL = {"ideal": "ideal", "motor17": "motor 17 bit x10", **{k: f"joint {k} bit" for k in SENSORS
                                                                      if k.isdigit()}}


def base_run(run_path: str | Path = RUN, controller_path: str | Path = CONTROLLER) -> RunConfig:
    run = load_run(run_path)
    return dataclasses.replace(run, controller=load_section("controller", controller_path, run.n_joints))


def _row_run(base: RunConfig, cand: Candidate, sensor: str, delay: int, duration: float | None,
             mbar: Sequence[float] | None = None) -> RunConfig:
    ov: dict[str, Any] = {"controller.estimation": {**cand.estimation, "torque_delay": delay, "tde_delay": 1 + delay},
                          "robot.plant.sensor": {**SENSORS[sensor], "delay_periods": delay}}
    if duration is not None:
        ov["case.duration"] = duration
    if mbar is not None:
        ov["controller.gains.mbar"] = list(mbar)
    return with_overrides(base, ov)


def largest_stable(values: Sequence[float], stable: Sequence[bool]) -> float | None:
    """The largest value with every smaller grid value stable too (None if the smallest is not)."""
    best = None
    for v, ok in sorted(zip(values, stable)):
        if not ok:
            break
        best = v
    return best


def run_study(cands: Sequence[Candidate], sensors: Sequence[str], delays: Sequence[int],
              margin_sensors: Sequence[str], grid: Sequence[int], duration: float | None = None,
              bound_deg: float = 1.0, base: RunConfig | None = None, log=print) -> dict[str, Any]:
    """Every (estimator, delay) as one batch: the encoder rows, then the margin rows."""
    base = base or base_run()
    n = base.n_joints
    nominal = list(base.controller.gains.mbar)
    factors = [2.0 ** (k / 4.0) for k in grid]
    ref_run = _row_run(base, Candidate("reference", "", {}), "ideal", 0, duration)
    ref = simulate(ref_run, record=False).metrics[0]
    rows: list[dict[str, Any]] = []
    margins: list[dict[str, Any]] = []
    for cand in cands:
        for d in delays:
            t0 = time.perf_counter()
            runs = [_row_run(base, cand, s, d, duration) for s in sensors]
            keys = []
            for s in margin_sensors:
                for j in range(n):
                    for f in factors:
                        mb = list(nominal)
                        mb[j] = nominal[j] * f
                        runs.append(_row_run(base, cand, s, d, duration, mb))
                        keys.append((s, j, mb[j]))
            with np.errstate(over="ignore", invalid="ignore"):    # diverging rows overflow on their way out
                ms = simulate(runs, record=False).metrics
            for s, m in zip(sensors, ms):
                rows.append({"estimator": cand.name, "sensor": s, "delay": d,
                             "rms_deg_after_1s": m["rms_deg_after_1s"], "max_deg_after_1s": m["max_deg_after_1s"],
                             "ratio": [a / b for a, b in zip(m["rms_deg_after_1s"], ref["rms_deg_after_1s"])],
                             "diverged": m["diverged"], "gain_max": m["gain_max"]})
            mrows = ms[len(sensors):]
            for s in margin_sensors:
                best = []
                for j in range(n):
                    sel = [(k[2], not m["diverged"] and max(m["max_deg_after_1s"]) < bound_deg)
                           for k, m in zip(keys, mrows) if k[0] == s and k[1] == j]
                    best.append(largest_stable([v for v, _ in sel], [ok for _, ok in sel]))
                top = [nominal[j] * factors[-1] for j in range(n)]
                margins.append({"estimator": cand.name, "sensor": s, "delay": d, "largest_stable_mbar": best,
                                "grid_top": [b is not None and b >= t * (1 - 1e-12) for b, t in zip(best, top)],
                                "runs": [{"joint": k[1], "mbar": k[2], "diverged": m["diverged"],
                                          "max_deg_after_1s": m["max_deg_after_1s"]}
                                         for k, m in zip(keys, mrows) if k[0] == s]})
            log(f"  {cand.name:<14} delay {d}: {len(runs)} runs in {time.perf_counter() - t0:.1f} s",
                file=sys.stderr, flush=True)
    return {"label": LABEL, "case": str(base.case.name), "duration": base.case.duration if duration is None
            else duration, "nominal_mbar": nominal, "bound_deg": bound_deg, "grid_factors": factors,
            "reference": {"estimator": "differences", "sensor": "ideal", "delay": 0,
                          "rms_deg_after_1s": ref["rms_deg_after_1s"], "max_deg_after_1s": ref["max_deg_after_1s"]},
            "candidates": [{"name": c.name, "label": c.label, "estimation": c.estimation} for c in cands],
            "rows": rows, "margins": margins, "targets": targets(rows, cands)}


def targets(rows: list[dict[str, Any]], cands: Sequence[Candidate]) -> dict[str, Any]:
    """Per estimator: the issue's targets (ideal <= 1.2x, 17 bit <= 2x of the ideal-sensor RMS, delay 0)."""
    out = {}
    for c in cands:
        r = {row["sensor"]: row for row in rows if row["estimator"] == c.name and row["delay"] == 0}
        if "ideal" not in r or "17" not in r:
            continue
        ok_i = not r["ideal"]["diverged"] and max(r["ideal"]["ratio"]) <= TARGET_IDEAL
        ok_17 = not r["17"]["diverged"] and max(r["17"]["ratio"]) <= TARGET_17
        out[c.name] = {"ideal_ratio": r["ideal"]["ratio"], "bit17_ratio": r["17"]["ratio"],
                       "meets_ideal": ok_i, "meets_17": ok_17, "meets_both": ok_i and ok_17}
    return out


def _j(v, fmt=".4f") -> str:
    return "-" if v is None else "/".join("-" if x is None else ("inf" if x == math.inf else format(x, fmt))
                                          for x in v)


def table(res: dict[str, Any]) -> str:
    mg = {(m["estimator"], m["sensor"], m["delay"]): "/".join(
        "-" if v is None else (">=" if top else "") + f"{v:.3f}" for v, top in zip(m["largest_stable_mbar"],
                                                                           m["grid_top"]))
        for m in res["margins"]}
    head = (f"{'estimator':<14} {'sensor':<17} {'delay':>5} {'RMS>1s [deg]':>15} {'max>1s [deg]':>15} "
            f"{'x ideal':>11} {'diverged':>8} {'largest stable Mbar':>20}")
    ref = res["reference"]
    lines = [(f"{res['case']} ({LABEL}), proposed control, {res['duration']:g} s; values joint 1/joint 2; "
              f"ideal-sensor reference (paper's law) RMS after 1 s {_j(ref['rms_deg_after_1s'])} deg"),
             (f"stable: not diverged and max |e| after 1 s < {res['bound_deg']:g} deg; Mbar grid nominal "
              f"{_j(res['nominal_mbar'], '.3f')} x 2^(k/4) up to {max(res['grid_factors']):.3g}x (>= at its top)"),
             head, "-" * len(head)]
    for r in res["rows"]:
        m = mg.get((r["estimator"], r["sensor"], r["delay"]))
        lines.append(f"{r['estimator']:<14} {SENSOR_LABEL.get(r['sensor'], r['sensor']):<17} {r['delay']:>5} "
                     f"{_j(r['rms_deg_after_1s']):>15} {_j(r['max_deg_after_1s'], '.3f'):>15} "
                     f"{_j(r['ratio'], '.2f'):>11} {('yes' if r['diverged'] else 'no'):>8} "
                     f"{(m or ''):>20}")
    lines.append("")
    lines.append(f"targets (delay 0): ideal sensor <= {TARGET_IDEAL}x, joint 17 bit <= {TARGET_17}x "
                 "of the reference RMS, every joint")
    for name, t in res["targets"].items():
        lines.append(f"  {name:<14} ideal {_j(t['ideal_ratio'], '.2f'):>9}  17 bit {_j(t['bit17_ratio'], '.2f'):>11}"
                     f"  {'MEETS BOTH' if t['meets_both'] else 'misses'}")
    return "\n".join(lines)


def write_csv(res: dict[str, Any], path: Path) -> None:
    mg = {(m["estimator"], m["sensor"], m["delay"]): m["largest_stable_mbar"] for m in res["margins"]}
    n = len(res["nominal_mbar"])
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["estimator", "sensor", "delay_periods", "diverged"]
                   + [f"rms_after_1s_deg_j{j + 1}" for j in range(n)]
                   + [f"max_after_1s_deg_j{j + 1}" for j in range(n)]
                   + [f"ratio_to_ideal_j{j + 1}" for j in range(n)]
                   + [f"largest_stable_mbar_j{j + 1}" for j in range(n)])
        for r in res["rows"]:
            m = mg.get((r["estimator"], r["sensor"], r["delay"])) or [None] * n
            w.writerow([r["estimator"], r["sensor"], r["delay"], int(r["diverged"])]
                       + [f"{x:.6g}" for x in r["rms_deg_after_1s"]] + [f"{x:.6g}" for x in r["max_deg_after_1s"]]
                       + [f"{x:.4g}" for x in r["ratio"]] + ["" if x is None else f"{x:.4g}" for x in m])


def figure(res: dict[str, Any], path: Path) -> None:
    """(a, b) RMS after 1 s over the ideal-sensor RMS, estimator x encoder, per sensor delay; (c) the margin."""
    import matplotlib  # noqa: PLC0415 - optional extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 - optional extra
    from matplotlib.colors import LogNorm  # noqa: PLC0415 - optional extra

    plt.rcParams.update({"font.size": 8, "axes.labelsize": 8, "legend.fontsize": 7, "xtick.labelsize": 7,
                         "ytick.labelsize": 7, "axes.titlesize": 8.5})
    names = [c["name"] for c in res["candidates"]]
    sensors = list(dict.fromkeys(r["sensor"] for r in res["rows"]))
    delays = sorted({r["delay"] for r in res["rows"]})
    heights = [1.0] * len(delays) + ([0.9] if res["margins"] else [])
    fig = plt.figure(figsize=(7.2, 2.6 * sum(heights) + 0.4), constrained_layout=True)
    gs = fig.add_gridspec(len(heights), 1, height_ratios=heights)
    norm = LogNorm(vmin=0.5, vmax=100.0)
    im = None
    for panel, d in enumerate(delays):
        im = _ratio_panel(fig.add_subplot(gs[panel]), res, names, sensors, d, "ab"[panel], norm)
    if im is not None:
        cb = fig.colorbar(im, ax=fig.axes, shrink=0.6, location="right")
        cb.set_label("RMS ratio (log scale)")
    if res["margins"]:
        _margin_panel(fig.add_subplot(gs[len(delays)]), res, names, "abc"[len(delays)])
    fig.savefig(path, dpi=200)
    plt.close(fig)


def _ratio_panel(a, res: dict[str, Any], names: list[str], sensors: list[str], d: int, letter: str, norm):
    """One heat map, estimator x encoder, of the worse joint's RMS ratio at sensor delay d; its image."""
    import matplotlib.pyplot as plt  # noqa: PLC0415 - optional extra

    xlab = [SENSOR_LABEL.get(s, s).replace("joint ", "").replace("motor 17 bit x10", "motor 17 bit\n(10:1 gear)")
            for s in sensors]
    grid = np.full((len(names), len(sensors)), np.nan)
    for r in res["rows"]:
        if r["delay"] == d and r["estimator"] in names and r["sensor"] in sensors:
            grid[names.index(r["estimator"]), sensors.index(r["sensor"])] = (
                math.inf if r["diverged"] else max(r["ratio"]))
    shown = np.where(np.isfinite(grid), grid, np.nan)
    im = a.imshow(shown, cmap="RdYlGn_r", norm=norm, aspect="auto")
    for (i, k), v in np.ndenumerate(grid):
        txt = "" if np.isnan(v) else ("div." if not math.isfinite(v) else f"{v:.2f}" if v < 10 else f"{v:.0f}")
        a.text(k, i, txt, ha="center", va="center", fontsize=6.5,
               color="k" if not math.isfinite(v) or 0.8 < v < 30 else "w")
        if not np.isnan(v) and not math.isfinite(v):
            a.add_patch(plt.Rectangle((k - 0.5, i - 0.5), 1, 1, color="0.85", zorder=0))
    a.set_xticks(range(len(sensors)), xlab)
    a.set_yticks(range(len(names)), names)
    a.set_xlabel("encoder (bits per joint revolution, joint side unless noted)")
    a.set_title(f"({letter}) RMS error after 1 s / ideal-sensor RMS of the paper's law "
                f"(worse joint), sensor delay {d} period{'s' if d != 1 else ''}")
    return im


def _margin_panel(a, res: dict[str, Any], names: list[str], letter: str) -> None:
    """Bars of the largest stable Mbar per estimator, joint and encoder, at sensor delay 0."""
    n = len(res["nominal_mbar"])
    msens = list(dict.fromkeys(m["sensor"] for m in res["margins"] if m["delay"] == 0))
    groups = [(j, s) for j in range(n) for s in msens]
    width = 0.8 / max(len(groups), 1)
    colors = ("tab:blue", "tab:cyan", "tab:red", "tab:orange")
    for g, (j, s) in enumerate(groups):
        vals = []
        for name in names:
            m = [mm for mm in res["margins"] if mm["estimator"] == name and mm["sensor"] == s
                 and mm["delay"] == 0]
            v = m[0]["largest_stable_mbar"][j] if m else None
            vals.append((0.0 if v is None else v, bool(m and m[0]["grid_top"][j])))
        xs = [i + (g - (len(groups) - 1) / 2) * width for i in range(len(names))]
        a.bar(xs, [v for v, _ in vals], width, label=f"joint {j + 1}, {SENSOR_LABEL.get(s, s)}",
              color=colors[g % len(colors)])
        for x_, (v, top) in zip(xs, vals):
            if top:
                a.text(x_, v, "$\\geq$", ha="center", va="bottom", fontsize=6)
    a.axhline(res["nominal_mbar"][0], color="k", lw=0.8, ls="--", label="nominal Mbar")
    a.set_xticks(range(len(names)), names, rotation=30, ha="right")
    a.set_ylabel("largest stable Mbar [kg m$^2$]")
    a.set_title(f"({letter}) TDE stability margin, sensor delay 0 "
                "($\\geq$ = stable up to the grid's top; 0 = unstable at its smallest)")
    a.grid(True, axis="y", lw=0.3, alpha=0.5)
    a.legend(ncol=3, frameon=False, loc="upper left")


def _list(text: str, known: Sequence[str], what: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in items if s not in known]
    if bad:
        raise ValueError(f"unknown {what} {', '.join(bad)}; known: {', '.join(known)}")
    return items


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The study's options, shared by `cdr-rt estimators` and this module's own main."""
    ap.add_argument("--run", default=str(RUN), help="run file (robot, case, loop); default study_case1.yaml")
    ap.add_argument("--controller", default=str(CONTROLLER), help="controller file whose gains are used")
    ap.add_argument("--estimators", default=",".join(c.name for c in CANDIDATES), help="comma list of estimators")
    ap.add_argument("--sensors", default=",".join(SENSORS), help="comma list of encoders")
    ap.add_argument("--delays", default="0,1", help="sensor delays [periods], comma list")
    ap.add_argument("--margin-sensors", default="ideal,17", help="encoders for the Mbar margin ('' = none)")
    ap.add_argument("--grid", default="-6:12", help="Mbar grid nominal x 2^(k/4), k in LO:HI")
    ap.add_argument("--bound-deg", type=float, default=1.0, help="max |e| after 1 s a stable run stays below")
    ap.add_argument("--duration", type=float, default=None, help="override the case duration [s]")
    ap.add_argument("--out", default=None, help="directory for estimators.csv, .json, .png and .txt")
    ap.add_argument("--json", default=None, help="write the results as JSON here too")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cdr-rt estimators", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    try:
        return run(ap.parse_args(argv), argv if argv is not None else sys.argv[1:])
    except ValueError as exc:
        raise SystemExit(f"cdr-rt estimators: {exc}") from None


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """The study for parsed options; argv is echoed into the results as the command that made them."""
    by_name = {c.name: c for c in CANDIDATES}
    cands = [by_name[n] for n in _list(args.estimators, list(by_name), "estimator")]
    sensors = _list(args.sensors, list(SENSORS), "sensor")
    msens = _list(args.margin_sensors, list(SENSORS), "sensor") if args.margin_sensors else []
    try:
        delays = [int(d) for d in args.delays.split(",") if d.strip()]
    except ValueError:
        raise ValueError(f"--delays {args.delays!r}: a comma list of whole periods, e.g. 0,1") from None
    try:
        lo, hi = (int(v) for v in args.grid.split(":"))
    except ValueError:
        raise ValueError(f"--grid {args.grid!r}: LO:HI, two integers (Mbar = nominal x 2^(k/4))") from None
    if lo > hi or any(d < 0 for d in delays):
        raise ValueError(f"--grid {args.grid!r} / --delays {args.delays!r}: LO <= HI and delays >= 0")
    t0 = time.perf_counter()
    res = run_study(cands, sensors, delays, msens, list(range(lo, hi + 1)), args.duration, args.bound_deg,
                    base_run(args.run, args.controller))
    res["command"] = "cdr-rt estimators " + " ".join(argv)
    res["seconds"] = round(time.perf_counter() - t0, 1)
    text = table(res)
    print(text, flush=True)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "estimators.txt").write_text(text + "\n")
        (out / "estimators.json").write_text(json.dumps(_clean(res), indent=1) + "\n")
        write_csv(res, out / "estimators.csv")
        try:
            figure(res, out / "estimators.png")
        except ImportError:
            print("matplotlib is not installed (the 'plot' extra): no figure", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(_clean(res), indent=1) + "\n")
    return 0


def _clean(o):
    """Strict JSON: a diverged run's infinite errors become null (its `diverged` says why)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
