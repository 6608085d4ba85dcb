"""The study commands, on the lockstep simulator: `compare`, `sweep`, `robustness`, `tune`."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from cdr_rt.cli.common import (
    FIGURE_FORMATS,
    CliError,
    add_command,
    choose,
    expect_kind,
    load_run_file,
    names_in,
    output_dir,
    output_file,
    positive,
)
from cdr_rt.service import paths
from cdr_rt.study import estimator_compare as estimator_study
from cdr_rt.study import sweep as S
from cdr_rt.study.compare import PAPER_CONTROLLERS, compare_main, controllers_in
from cdr_rt.study.figures import robustness_figure
from cdr_rt.study.progress import write
from cdr_rt.study.runner import with_overrides


def compare(args: argparse.Namespace) -> int:
    if args.all and args.case:
        raise CliError("give a CASE.yaml or --all, not both")
    if args.all:
        cases = sorted(str(p) for p in paths.config("cases").glob("case*.yaml"))
    elif args.case:
        cases = [str(expect_kind(args.case, "case"))]
    else:
        raise CliError("give a CASE.yaml or --all")
    ctrls = choose(names_in(args.controllers), controllers_in(), "--controllers")
    if args.robot:
        expect_kind(args.robot, "robot")
    output_file(args.json)
    if args.out:
        output_dir(args.out)
    return compare_main(cases, ctrls, args.out, args.json, args.robot, args.format)


def _executor(args: argparse.Namespace):
    try:
        return S.make_executor(args.workers, args.dask)
    except OSError as exc:
        raise CliError(f"--dask {args.dask}: cannot reach the cluster: {exc}", 1) from None


def _close(executor, client) -> None:
    executor.shutdown()
    if client is not None:
        client.close()


def sweep(args: argparse.Namespace) -> int:
    base = load_run_file(args.config)
    if not args.param:
        raise CliError("give at least one --param NAME=LO:HI:N, e.g. controller.gains.kp=40:120:5")
    try:
        params = [S.Param.parse(p) for p in args.param]
    except ValueError as exc:
        raise CliError(str(exc)) from None
    S.check_params(base, params)
    out = output_dir(args.out)
    overrides = S.random_trials(params, args.random, args.seed) if args.random else S.grid(params)
    seeds = S.trial_seeds(args.seed, len(overrides))
    executor, client = _executor(args)
    t0 = time.monotonic()
    try:
        metrics = S.execute(base, overrides, seeds, executor, args.batch, desc="sweep")
    finally:
        _close(executor, client)
    wall = time.monotonic() - t0
    header, data = S.rows(overrides, seeds, metrics)
    table = out / f"sweep.{args.format}"
    S.write_table(table, header, data)
    fig = S.sweep_plot(out / f"sweep.{args.figure_format}", params, overrides, metrics)
    invalid = [m for m in metrics if m.get("error")]
    diverged = sum(bool(m.get("diverged")) for m in metrics) - len(invalid)
    sim_s = len(overrides) * base.case.duration
    print(f"{len(overrides)} trials in {wall:.1f} s ({sim_s / wall:.1f} simulated s per wall s); "
          f"{diverged} diverged, {len(invalid)} invalid configurations")
    if invalid:
        print(f"first invalid: {invalid[0]['error']}")
    if len(invalid) == len(metrics):
        raise CliError(f"no trial had a valid configuration (first: {invalid[0]['error']})", 1)
    best = min(range(len(metrics)), key=lambda i: S.score(metrics[i]))
    print(f"best: {overrides[best]} -> RMS after 1 s {S.score(metrics[best]):.5f} deg (substitute rigid part)")
    print(f"wrote {table} and {fig}")
    return 0


def robustness(args: argparse.Namespace) -> int:
    base = load_run_file(args.config)
    names = choose(names_in(args.controllers), controllers_in(), "--controllers")
    out = output_dir(args.out)
    runs = {name: S.with_controller(base, name, paths.config("controllers")) for name in names}
    overrides = S.robustness_trials(base, args.trials, args.seed)
    seeds = S.trial_seeds(args.seed, len(overrides))
    executor, client = _executor(args)
    results = {}
    try:
        for name, run in runs.items():
            results[name] = (run, S.execute(run, overrides, seeds, executor, args.batch, desc=f"robustness {name}"))
    finally:
        _close(executor, client)
    print(f"Monte Carlo over {args.trials} plants (masses +-30 %, friction x0.5-2, cable stiffness +-50 %, "
          f"disturbance 0-10 N m, encoder {S.ENCODER_BITS}); substitute rigid part")
    print(f"{'controller':<16} {'median':>10} {'p95':>10} {'worst':>10} {'failure rate':>13}   RMS after 1 s [deg]")
    summary = {}
    scores = {}
    for name, (run, ms) in results.items():
        s = np.array([S.score(m) for m in ms])
        fail = np.array([S.failed(m, run) for m in ms])
        ok = s[np.isfinite(s)]
        med, p95, worst = (np.median(ok), np.percentile(ok, 95), ok.max()) if len(ok) else (math.inf,) * 3
        summary[name] = {"median": med, "p95": p95, "worst": worst, "failure_rate": float(fail.mean())}
        scores[name] = list(s)
        print(f"{name:<16} {med:>10.4f} {p95:>10.4f} {worst:>10.4f} {100 * fail.mean():>12.1f}%")
        header, data = S.rows(overrides, seeds, ms)
        S.write_table(out / f"robustness_{name}.csv", header, data)
    fig = robustness_figure(out / f"robustness.{args.figure_format}", scores, args.trials)
    (out / "robustness.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {fig}, {out / 'robustness.json'} and the per-trial tables")
    return 0


def tune(args: argparse.Namespace) -> int:
    base = load_run_file(args.config)
    if base.controller.type != "pid_nftsm":
        raise CliError(f"{args.config}: tune follows the guideline of the proposed controller (type pid_nftsm); "
                       f"this run's controller is {base.controller.type}")
    out = output_file(args.out) or Path(args.out)
    if args.duration:
        base = with_overrides(base, {"case.duration": args.duration})
    executor, client = _executor(args)
    try:
        tuned, history = S.tune(base, executor, log=write, desc="tune")
    finally:
        _close(executor, client)
    S.write_tuned(out, tuned.controller)
    print(f"before: {history[0][2]:.5f} deg, after: {history[-1][2]:.5f} deg (RMS after 1 s, mean of joints, "
          f"{base.case.name}, substitute rigid part); wrote {out}")
    return 0


def _executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=positive(int), default=None, metavar="N",
                   help="local worker processes (default: one per CPU)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="submit to an existing Dask cluster at this address instead (the clusters extra)")
    p.add_argument("--batch", type=positive(int), default=64, metavar="N",
                   help="trials per worker task (numpy-batched)")


def _figure_format(p: argparse.ArgumentParser, option: str = "--figure-format") -> None:
    p.add_argument(option, default="png", choices=FIGURE_FORMATS,
                   help="figure file format (PNG at 300 dpi, or vector PDF / SVG)")


def estimators(args: argparse.Namespace) -> int:
    try:
        return estimator_study.run(args, sys.argv[2:])
    except ValueError as exc:      # an unknown estimator or sensor in a comma list
        raise CliError(str(exc)) from None


def register(sub) -> None:
    default_ctrls = ",".join(PAPER_CONTROLLERS)
    p = add_command(sub, "compare", compare, "the paper's study: controllers on a case, table and figures",
                    "Run each controller on a case in lockstep simulation; print the metrics table, and with "
                    "--out write Fig. 1-style figures, the table and the metrics.")
    p.add_argument("case", nargs="?", metavar="CASE.yaml", help="case file (or --all)")
    p.add_argument("--all", action="store_true", help="every shipped case (cases/case*.yaml)")
    p.add_argument("--controllers", default=default_ctrls, metavar="A,B",
                   help="comma-separated controller names: files of the shipped controllers folder")
    p.add_argument("--robot", default=str(paths.config("robots", "paper_2dof_ideal.yaml")), metavar="ROBOT.yaml",
                   help="robot file (default: the paper's robot and ideal sensor, robots/paper_2dof_ideal.yaml)")
    p.add_argument("--out", default=None, metavar="DIR", help="folder for the figures, tables and metrics")
    p.add_argument("--json", default=None, metavar="FILE", help="write the metrics as JSON")
    _figure_format(p, "--format")

    p = add_command(sub, "sweep", sweep, "grid or random sweep of closed-loop simulations")
    p.add_argument("config", metavar="RUN.yaml", help="run file: the base configuration of every trial")
    p.add_argument("--param", action="append", default=[], metavar="KEY=LO:HI:N",
                   help="a configuration key and its range, e.g. controller.gains.kp=40:120:5 (repeat for a grid)")
    p.add_argument("--random", type=int, default=0, metavar="N",
                   help="N random samples of the ranges instead of the grid (0: the grid)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random samples and of each trial's noise")
    p.add_argument("--out", default="out/sweep", metavar="DIR", help="folder for the table and the figure")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv", help="table format")
    _figure_format(p)
    _executor_args(p)

    p = add_command(sub, "robustness", robustness, "Monte Carlo over plant uncertainty, per controller")
    p.add_argument("config", metavar="RUN.yaml", help="run file: the nominal plant and case")
    p.add_argument("--trials", type=positive(int), default=200, metavar="N", help="random plants")
    p.add_argument("--seed", type=int, default=0, help="seed of the random plants")
    p.add_argument("--controllers", default=default_ctrls, metavar="A,B",
                   help="comma-separated controller names: files of the shipped controllers folder")
    p.add_argument("--out", default="out/robustness", metavar="DIR", help="folder for the tables and the figure")
    _figure_format(p)
    _executor_args(p)

    p = add_command(sub, "tune", tune, "the paper's gain-selection guideline on the simulator")
    p.add_argument("config", metavar="RUN.yaml", help="run file with the proposed controller (type pid_nftsm)")
    p.add_argument("--out", default="tuned_pid_nftsm.yaml", metavar="FILE", help="controller file to write")
    p.add_argument("--duration", type=positive(float), default=None, metavar="S",
                   help="a shorter case for a faster tune (default: the case's own duration)")
    _executor_args(p)

    p = add_command(sub, "estimators", estimators,
                    "the estimation study: estimators x encoders x delays, RMS and the TDE margin (docs/estimators.md)")
    estimator_study.add_arguments(p)
