"""Sweeps, Monte Carlo robustness and gain tuning on the batched lockstep runner.

A trial is a pure function of (configuration, seed): the overrides it applies to a base
run and the seed of its sensor noise. Trials are batched with numpy inside a worker and
spread over workers through a `concurrent.futures.Executor` (a local process pool, or a
Dask cluster's `Client.get_executor()`), so a result never depends on where it ran.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import dataclasses
import difflib
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from cdr_rt.config import PlantConfig, RunConfig, load_run_data, load_section, run_to_plain, to_plain
from cdr_rt.config import write_controller as write_controller_file
from cdr_rt.schema import ConfigError
from cdr_rt.study.figures import LABEL, figure, save
from cdr_rt.study.progress import progress
from cdr_rt.study.runner import simulate


class SweepError(ValueError):
    """A sweep that cannot be run as asked (an unknown key, a wrong value): refused before the work."""


@dataclass(frozen=True)
class Param:
    key: str
    lo: float
    hi: float
    n: int
    integer: bool

    @classmethod
    def parse(cls, text: str) -> Param:
        """NAME=LO:HI:N, e.g. controller.gains.kp=40:120:5 or robot.plant.sensor.bits=14:20:7."""
        try:
            key, rng = text.split("=", 1)
            lo_s, hi_s, n_s = rng.split(":")
            integer = all(s.strip().lstrip("-").isdigit() for s in (lo_s, hi_s))
            p = cls(key.strip(), float(lo_s), float(hi_s), int(n_s), integer)
        except ValueError:
            raise ValueError(f"--param {text!r}: expected NAME=LO:HI:N (e.g. controller.gains.kp=40:120:5)") from None
        if p.n < 1:
            raise ValueError(f"--param {text!r}: N must be >= 1")
        if not p.key:
            raise ValueError(f"--param {text!r}: no key before '='")
        return p

    def values(self) -> list[float]:
        v = np.linspace(self.lo, self.hi, self.n) if self.n > 1 else np.array([self.lo])
        return [int(round(x)) for x in v] if self.integer else [float(x) for x in v]

    def sample(self, rng: np.random.Generator) -> float:
        if self.integer:
            return int(rng.integers(int(self.lo), int(self.hi) + 1))
        return float(rng.uniform(self.lo, self.hi))


def config_keys(plain: Any, prefix: str = "") -> list[str]:
    """Every dotted key of a run tree (with list indices: robot.joints.0.limits.torque, controller.gains.kp.1)."""
    out: list[str] = []
    items = plain.items() if isinstance(plain, dict) else enumerate(plain) if isinstance(plain, list) else ()
    for k, v in items:
        key = f"{prefix}.{k}" if prefix else str(k)
        out.append(key)
        out.extend(config_keys(v, key))
    return out


def key_hint(key: str, known: Sequence[str]) -> str:
    """' (did you mean a.b.key?)': keys that end like it first, then the closest spellings."""
    ends = [k for k in known if k.endswith("." + key)]
    if not ends:
        ends = difflib.get_close_matches(key, known, n=1, cutoff=0.75)
    if not ends:
        last = {k.rsplit(".", 1)[-1]: k for k in known}
        ends = [last[m] for m in difflib.get_close_matches(key.rsplit(".", 1)[-1], list(last), n=1, cutoff=0.75)]
    if not ends:
        return ""
    return f" (did you mean {' or '.join(sorted(ends, key=len)[:3])}?)"


def check_params(base: RunConfig, params: Sequence[Param]) -> None:
    """Refuse, before any trial runs, a key the run does not have (with a close-match hint like
    `cdr-rt check`'s) or a range none of whose grid values the schema accepts."""
    plain = plain_run(base)
    known = config_keys(plain)
    for p in params:
        values = p.values()
        values = values[::max(1, len(values) // 20)]        # enough to find one valid value, fast
        errors = []
        for v in values:
            try:
                load_run_data(plain, {p.key: v})
            except ConfigError as exc:
                errors.append("; ".join(str(i) for i in exc.issues))
            else:
                break
        if len(errors) < len(values):
            continue
        if p.key not in known:
            raise SweepError(f"--param {p.key}: no such configuration key{key_hint(p.key, known)}")
        raise SweepError(f"--param {p.key}={p.lo:g}:{p.hi:g}:{p.n}: no value in the range is valid: {errors[0]}")


def grid(params: Sequence[Param]) -> list[dict[str, Any]]:
    return [dict(zip((p.key for p in params), combo)) for combo in itertools.product(*(p.values() for p in params))]


def random_trials(params: Sequence[Param], n: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    return [{p.key: p.sample(rng) for p in params} for _ in range(n)]


def trial_seeds(seed: int, n: int) -> list[int]:
    """One independent, reproducible noise seed per trial."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n)]


def _plant_of(run: RunConfig) -> PlantConfig:
    if run.robot.plant is None:
        raise SweepError(f"robot {run.robot.name!r} has no plant section: a sweep simulates the robot, so its robot "
                         f"file needs one (see configs/robots/paper_2dof.yaml)")
    return run.robot.plant


def plain_run(run: RunConfig) -> dict[str, Any]:
    """A run as plain data: picklable, so it can travel to any worker."""
    return run_to_plain(run)


def _batch_key(run: RunConfig) -> str:
    plant = _plant_of(run)
    return repr((run.controller.type, run.controller.estimation, plant.substeps, run.case.reference,
                 run.case.duration, run.loop.period, plant.links.model,
                 isinstance(run.case.initial.motor_deg, str)))


def run_trials(base: dict[str, Any], trials: Sequence[tuple[dict[str, Any], int]]) -> list[dict[str, Any]]:
    """The worker's job, a pure function: each (overrides, seed) -> metrics, batched with numpy."""

    out: list[dict[str, Any] | None] = [None] * len(trials)
    runs: list[RunConfig | None] = []
    for i, (ov, _) in enumerate(trials):
        try:
            runs.append(load_run_data(base, ov))
        except ConfigError as exc:
            runs.append(None)
            out[i] = {"error": "; ".join(str(x) for x in exc.issues), "diverged": True}
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        if r is not None:
            groups.setdefault(_batch_key(r), []).append(i)
    for idx in groups.values():
        res = simulate([cast(RunConfig, runs[i]) for i in idx], record=False, seeds=[trials[i][1] for i in idx])
        for i, m in zip(idx, res.metrics):
            out[i] = m
    return out  # type: ignore[return-value]


def make_executor(workers: int | None = None, dask: str | None = None):
    if dask:
        from distributed import Client  # noqa: PLC0415 - optional extra

        client = Client(dask)
        return client.get_executor(pure=False), client
    return cf.ProcessPoolExecutor(max_workers=workers), None


def execute(base: RunConfig, overrides: Sequence[dict[str, Any]], seeds: Sequence[int], executor,
            batch: int = 64, desc: str | None = None) -> list[dict[str, Any]]:
    """Every trial's metrics, in order; with `desc`, a progress bar of that name (on a terminal)."""
    plain = plain_run(base)
    trials = list(zip(overrides, seeds))
    chunks = [trials[i:i + batch] for i in range(0, len(trials), batch)]
    futs = {executor.submit(run_trials, plain, chunk): k for k, chunk in enumerate(chunks)}
    results: list[list[dict] | None] = [None] * len(chunks)
    with progress(total=len(trials), desc=desc, unit="trial", quiet=desc is None) as bar:
        for fut in cf.as_completed(futs):
            results[futs[fut]] = fut.result()
            bar.update(len(chunks[futs[fut]]))
    return [m for chunk in results for m in chunk]  # type: ignore[union-attr]


def score(m: dict[str, Any]) -> float:
    """One number per trial: mean over joints of the RMS error after 1 s [deg] (inf if diverged)."""
    if m.get("diverged") or "rms_deg_after_1s" not in m:
        return math.inf
    return float(np.mean(m["rms_deg_after_1s"]))


def rows(overrides, seeds, metrics) -> tuple[list[str], list[list[Any]]]:
    keys = list(overrides[0]) if overrides else []
    n = next((len(m["rms_deg"]) for m in metrics if "rms_deg" in m), 0)
    mcols = [f"{k}_{j}" for k in ("rms_deg_after_1s", "max_deg_after_1s", "rms_deg", "tau_max") for j in range(n)]
    header = ["trial", "seed"] + keys + ["score_deg"] + mcols + ["diverged", "error"]
    out = []
    for i, (ov, s, m) in enumerate(zip(overrides, seeds, metrics)):
        vals = []
        for k in ("rms_deg_after_1s", "max_deg_after_1s", "rms_deg", "tau_max"):
            vals += list(m.get(k) or [math.nan] * n)
        out.append([i, s] + [ov[k] for k in keys] + [score(m)] + vals + [bool(m.get("diverged")), m.get("error", "")])
    return header, out


def write_table(path: Path, header: list[str], data: list[list[Any]]) -> None:
    if path.suffix == ".parquet":
        try:
            import pandas as pd  # noqa: PLC0415 - optional extra
        except ImportError:
            raise SweepError(f"{path}: Parquet needs pandas and pyarrow (pip install pandas pyarrow); "
                             f"use --format csv instead") from None
        pd.DataFrame(data, columns=header).to_parquet(path)
        return
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(data)


def sweep_plot(path: Path, params: Sequence[Param], overrides, metrics) -> Path:
    """The score over one swept key (log axis, diverged trials marked), or a map over two (PNG/PDF/SVG
    by the suffix)."""
    s = np.array([score(m) for m in metrics])
    with figure(1, 1, 4.2) as (fig, axes):
        ax = axes[0, 0]
        if len(params) == 2 and all(p.n > 1 for p in params) and len(overrides) == params[0].n * params[1].n:
            a, b = params
            z = s.reshape(a.n, b.n)
            db, da = (b.hi - b.lo) / (2 * (b.n - 1)), (a.hi - a.lo) / (2 * (a.n - 1))     # cells centred on values
            im = ax.imshow(np.log10(np.where(np.isfinite(z), z, np.nan)), origin="lower", aspect="auto",
                           extent=(b.lo - db, b.hi + db, a.lo - da, a.hi + da), cmap="viridis")
            fig.colorbar(im, ax=ax, label="log10 of the RMS error after 1 s [deg]")
            ax.set_xlabel(b.key)
            ax.set_ylabel(a.key)
            ax.grid(False)
        else:
            key = params[0].key
            x = np.array([ov[key] for ov in overrides], dtype=float)
            ax.scatter(x, np.where(np.isfinite(s), s, np.nan), s=12, color="black", label="trial")
            ax.set_xlabel(key)
            ax.set_ylabel("RMS tracking error after 1 s [deg]")
            div = ~np.isfinite(s)
            if div.any():
                ax.scatter(x[div], np.full(div.sum(), np.nanmax(s[~div]) if (~div).any() else 1.0), marker="x",
                           color="tab:red", label="diverged or invalid (drawn at the top)")
                ax.legend(frameon=False)
            if (s[np.isfinite(s)] > 0).sum() > 1:
                ax.set_yscale("log")
        bad = int((~np.isfinite(s)).sum())
        where = " (white)" if bad and ax.images else ""
        ax.set_title(f"sweep of {len(overrides)} trials, {bad} diverged or invalid{where}; {LABEL}")
        return save(fig, path)


# ------------------------------------------------------------------ robustness

UNCERTAINTY = {  # key -> (kind, lo, hi) : multiplicative on the nominal, or absolute
    "robot.plant.links.masses": ("scale", 0.7, 1.3),
    "robot.plant.friction.viscous": ("scale", 0.5, 2.0),
    "robot.plant.friction.coulomb": ("scale", 0.5, 2.0),
    "robot.plant.cable.stiffness": ("scale", 0.5, 1.5),
    "case.disturbance.amplitude": ("abs", 0.0, 10.0),
}
ENCODER_BITS = (None, 20, 19, 18, 17, 16)


def robustness_trials(base: RunConfig, n: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    plant = _plant_of(base)
    nominal = {"robot.plant.links.masses": np.array(plant.links.masses),
               "robot.plant.friction.viscous": np.array(plant.friction.viscous),
               "robot.plant.friction.coulomb": np.array(plant.friction.coulomb),
               "robot.plant.cable.stiffness": np.array(plant.cable.stiffness)}
    out = []
    for _ in range(n):
        ov: dict[str, Any] = {}
        for key, (kind, lo, hi) in UNCERTAINTY.items():
            f = rng.uniform(lo, hi)
            ov[key] = float(f) if kind == "abs" else [float(x) for x in nominal[key] * f]
        ov["robot.plant.sensor.bits"] = ENCODER_BITS[int(rng.integers(len(ENCODER_BITS)))]
        out.append(ov)
    return out


def failed(m: dict[str, Any], run: RunConfig) -> bool:
    """Diverged, or a watchdog would have tripped (tracking-error limit, torque fault ratio)."""
    if m.get("diverged") or "max_deg" not in m:
        return True
    lim_e = [j.limits.tracking_error_deg for j in run.robot.joints]
    lim_t = [j.limits.torque * run.safety.torque_fault_ratio for j in run.robot.joints]
    return any(e > l for e, l in zip(m["max_deg"], lim_e)) or any(t > l for t, l in zip(m["tau_max"], lim_t))


def with_controller(run: RunConfig, name: str, configs: Path) -> RunConfig:
    return dataclasses.replace(run, controller=load_section("controller", configs / f"{name}.yaml", run.n_joints))


# ------------------------------------------------------------------ tuning (paper section 3.4)

TUNE_STEPS = (
    ("1: eta1, eta2, then Mbar", ("eta1", "eta2", "mbar")),
    ("2: Delta, then rho1 and rho2", ("delta", "rho1", "rho2")),
    ("3: kp = kI, and kD as in PID", ("kp=ki", "kd")),
    ("4: k1, k2", ("k1", "k2")),
    ("5: k3max, k3min, then eps", ("k3max", "k3min", "eps")),
)
FACTORS = (0.5, 0.7, 1.0, 1.4, 2.0)


def tune(base: RunConfig, executor, log: Callable[[str], None] = print, rounds: int = 1,
         desc: str | None = None) -> tuple[RunConfig, list]:
    """Coordinate search in the paper's order, each step on its own parameters, on the simulator.

    Starts from the base controller's gains (the paper's zeros are not valid gains of the deployed
    law) and accepts a change only when the case's RMS error after 1 s improves.
    """
    if base.controller.type != "pid_nftsm":
        raise ValueError("tune follows the guideline of the proposed controller (type pid_nftsm)")
    history = []
    best_gains = to_plain(base.controller.gains)
    bar = progress(total=1 + rounds * sum(len(names) for _, names in TUNE_STEPS), desc=desc, unit="step",
                   quiet=desc is None)
    best = score(execute(base, [{}], [base.case.seed], executor, batch=1)[0])
    bar.update()
    log(f"paper gains: RMS after 1 s {best:.5f} deg")
    history.append(("start", dict(best_gains), best))
    for _ in range(rounds):
        for step, names in TUNE_STEPS:
            for name in names:
                bar.set_postfix_str(f"step {step.split(':')[0]}: {name}")
                keys = name.split("=")
                cands = []
                for f in FACTORS:
                    g = dict(best_gains)
                    for k in keys:
                        v = g[k]
                        g[k] = [x * f for x in v] if isinstance(v, list) else v
                    cands.append({"controller.gains": g})
                res = execute(base, cands, [base.case.seed] * len(cands), executor, batch=len(cands))
                scores = [score(m) if "error" not in m else math.inf for m in res]
                i = int(np.argmin(scores))
                if scores[i] < best * (1 - 1e-6):
                    best, best_gains = scores[i], cands[i]["controller.gains"]
                    log(f"step {step}: {name} x{FACTORS[i]:g} -> RMS after 1 s {best:.5f} deg")
                history.append((f"{step} {name}", dict(best_gains), best))
                bar.update()
    bar.close()
    tuned = load_run_data(plain_run(base), {"controller.gains": best_gains})
    return tuned, history


def write_tuned(path: Path, cfg) -> None:
    """The controller `tune` found, as a controller file (a study one unless it says otherwise)."""
    write_controller_file(path, cfg, "written by cdr-rt tune (paper section 3.4, on the simulator)",
                     purpose=cfg.purpose or "study")


