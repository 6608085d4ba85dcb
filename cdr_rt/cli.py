"""`cdr-rt` subcommands: parse, call, print. The work lives in the modules."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import yaml


def _check(args) -> int:
    from .config import detect_kind, load_run, load_section, to_plain
    from .schema import ConfigError, load_yaml

    status = 0
    for f in args.files:
        try:
            data, lines = load_yaml(f)
            kind = detect_kind(data)
            if kind is None:
                raise ConfigError([__import__("cdr_rt.schema", fromlist=["Issue"]).Issue(
                    f, "", 1, "cannot tell what this file is: a run file has robot/controller/case, a robot file "
                              "has joints, a controller file has type, a case file has reference")])
            if kind == "run":
                cfg = load_run(f)
                plain = {k: to_plain(getattr(cfg, k)) for k in ("robot", "controller", "case", "loop", "safety",
                                                                 "daemon", "faults")}
                plain["controller"] = {"type": cfg.controller.type, **plain["controller"]}
            else:
                cfg = load_section(kind, f, data=data, lines=lines)
                plain = to_plain(cfg)
            print(f"# {f}: valid {kind} configuration (resolved)")
            print(yaml.safe_dump(plain, sort_keys=False, default_flow_style=None).rstrip())
        except ConfigError as exc:
            for issue in exc.issues:
                print(f"error: {issue}", file=sys.stderr)
            status = 2
    return status


def _compare(args) -> int:
    from .compare import CONFIGS, compare_main

    if args.all:
        cases = sorted(str(p) for p in (CONFIGS / "cases").glob("case*.yaml"))
    elif args.case:
        cases = [args.case]
    else:
        print("error: give a CASE.yaml or --all", file=sys.stderr)
        return 2
    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    return compare_main(cases, ctrls, args.out, args.json, args.robot)


def _bench(args) -> int:
    from .bench import main as bench_main

    return bench_main(quick=args.quick, json_path=args.json, markdown=not args.no_markdown)


def _run(args) -> int:

    from .compare import CONFIGS
    from .config import load_run
    from .daemon import Daemon
    from .schema import ConfigError

    from .daemon import queue_logging

    listener = queue_logging(args.log_level.upper())
    path = args.config or str(CONFIGS / "runs" / "default.yaml")
    try:
        run = load_run(path)
    except ConfigError as exc:
        for i in exc.issues:
            print(f"error: {i}", file=sys.stderr)
        return 2
    try:
        return Daemon(path, run, duration=args.duration, record=args.record, summary=args.json).main()
    finally:
        listener.stop()


def _socket_path(args) -> str:
    from .daemon import default_socket_path

    return args.socket or default_socket_path()


def _client(cmd: str):
    def go(args) -> int:
        import json

        from .daemon import request

        msg = {"cmd": cmd}
        if cmd == "swap":
            msg["file"] = str(Path(args.file).resolve())
        try:
            reply = request(_socket_path(args), msg)
        except OSError as exc:
            print(f"error: no daemon on {_socket_path(args)}: {exc}", file=sys.stderr)
            return 1
        print(json.dumps(reply, indent=1))
        return 0 if reply.get("ok") else 1
    return go


def _plot(args) -> int:
    from .recorder import plot

    out = args.out or str(Path(args.file).with_suffix(".png"))
    plot(args.file, out)
    print(f"wrote {out}")
    return 0


def _export(args) -> int:
    from .recorder import export_csv

    n = export_csv(args.file, args.csv)
    print(f"wrote {n} cycles to {args.csv}")
    return 0


def _probe(args) -> int:
    import can

    from drivers.probe import probe

    iface, _, chan = args.bus.partition(":")
    kwargs = {}
    for opt in args.option:
        k, _, v = opt.partition("=")
        kwargs[k] = int(v) if v.isdigit() else v
    if iface == "cdr_sim" and args.sim:
        kwargs.update(config=args.sim, realtime=True)
    try:
        bus = can.Bus(interface=iface, channel=chan, **kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        print(f"error: cannot open bus {args.bus}: {exc}", file=sys.stderr)
        return 2
    try:
        ids = [int(x, 0) for x in args.mit_ids.split(",")] if args.mit_ids else []
        found = probe(bus, args.listen, ids)
    finally:
        bus.shutdown()
    if not found:
        print(f"no drive answered on {args.bus}")
        return 1
    for f in found:
        print(f)
    return 0


def _load_or_exit(path: str):
    from .config import load_run
    from .schema import ConfigError

    try:
        return load_run(path)
    except ConfigError as exc:
        for i in exc.issues:
            print(f"error: {i}", file=sys.stderr)
        raise SystemExit(2)


def _sweep(args) -> int:
    from . import sweep as S

    base = _load_or_exit(args.config)
    try:
        params = [S.Param.parse(p) for p in args.param]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not params:
        print("error: give at least one --param NAME=LO:HI:N", file=sys.stderr)
        return 2
    overrides = S.random_trials(params, args.random, args.seed) if args.random else S.grid(params)
    seeds = S.trial_seeds(args.seed, len(overrides))
    executor, client = S.make_executor(args.workers, args.dask)
    t0 = time.monotonic()
    try:
        metrics = S.execute(base, overrides, seeds, executor, args.batch, S.progress_bar)
    finally:
        executor.shutdown()
        if client is not None:
            client.close()
    wall = time.monotonic() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    header, data = S.rows(overrides, seeds, metrics)
    table = out / f"sweep.{args.format}"
    S.write_table(table, header, data)
    S.sweep_plot(out / "sweep.png", params, overrides, metrics)
    sim_s = len(overrides) * base.case.duration
    best = min(range(len(metrics)), key=lambda i: S.score(metrics[i]))
    print(f"{len(overrides)} trials in {wall:.1f} s ({sim_s / wall:.1f} simulated s per wall s); "
          f"{sum(bool(m.get('diverged')) for m in metrics)} diverged")
    print(f"best: {overrides[best]} -> RMS after 1 s {S.score(metrics[best]):.5f} deg (substitute rigid part)")
    print(f"wrote {table} and {out / 'sweep.png'}")
    return 0


def _robustness(args) -> int:
    import numpy as np

    from . import sweep as S
    from .compare import CONFIGS

    base = _load_or_exit(args.config)
    overrides = S.robustness_trials(base, args.trials, args.seed)
    seeds = S.trial_seeds(args.seed, len(overrides))
    executor, client = S.make_executor(args.workers, args.dask)
    results = {}
    try:
        for name in args.controllers.split(","):
            run = S.with_controller(base, name.strip(), CONFIGS / "controllers")
            results[name] = (run, S.execute(run, overrides, seeds, executor, args.batch, S.progress_bar))
    finally:
        executor.shutdown()
        if client is not None:
            client.close()
    print(f"Monte Carlo over {args.trials} plants (masses +-30 %, friction x0.5-2, cable stiffness +-50 %, "
          f"disturbance 0-10 N m, encoder {S.ENCODER_BITS}); substitute rigid part")
    print(f"{'controller':<16} {'median':>10} {'p95':>10} {'worst':>10} {'failure rate':>13}   RMS after 1 s [deg]")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for name, (run, ms) in results.items():
        s = np.array([S.score(m) for m in ms])
        fail = np.array([S.failed(m, run) for m in ms])
        ok = s[np.isfinite(s)]
        med, p95, worst = (np.median(ok), np.percentile(ok, 95), ok.max()) if len(ok) else (np.inf,) * 3
        summary[name] = {"median": med, "p95": p95, "worst": worst, "failure_rate": float(fail.mean())}
        print(f"{name:<16} {med:>10.4f} {p95:>10.4f} {worst:>10.4f} {100 * fail.mean():>12.1f}%")
        header, data = S.rows(overrides, seeds, ms)
        S.write_table(out / f"robustness_{name}.csv", header, data)
    from .figures import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.boxplot([[x for x in (S.score(m) for m in ms) if math.isfinite(x)] for _, ms in results.values()],
               tick_labels=list(results))
    ax.set_yscale("log")
    ax.set_ylabel("RMS error after 1 s [deg]")
    ax.set_title(f"robustness, {args.trials} plants (substitute rigid part)")
    fig.tight_layout()
    fig.savefig(out / "robustness.png", dpi=90)
    (out / "robustness.json").write_text(__import__("json").dumps(summary, indent=1))
    print(f"wrote {out}/robustness.png, robustness.json and the per-trial tables")
    return 0


def _tune(args) -> int:
    from . import sweep as S

    base = _load_or_exit(args.config)
    if args.duration:
        from .study import with_overrides

        base = with_overrides(base, {"case.duration": args.duration})
    executor, client = S.make_executor(args.workers, args.dask)
    try:
        tuned, history = S.tune(base, executor)
    finally:
        executor.shutdown()
    out = Path(args.out)
    S.write_controller(out, tuned.controller)
    print(f"before: {history[0][2]:.5f} deg, after: {history[-1][2]:.5f} deg (RMS after 1 s, mean of joints, "
          f"{base.case.name}, substitute rigid part); wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cdr-rt", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("check", help="validate configuration files and print them resolved")
    p.add_argument("files", nargs="+")
    p.set_defaults(func=_check)

    p = sub.add_parser("compare", help="the paper's study: controllers on a case, table and figures")
    p.add_argument("case", nargs="?")
    p.add_argument("--all", action="store_true", help="every case under configs/cases")
    p.add_argument("--controllers", default="pid_nftsm,wang_nftsm,van_pid_nftsm")
    p.add_argument("--robot", default=None, help="robot file (default: the paper robot)")
    p.add_argument("--out", default=None, help="directory for PNG figures and tables")
    p.add_argument("--json", default=None, help="write the metrics as JSON")
    p.set_defaults(func=_compare)

    p = sub.add_parser("bench", help="benchmarks; prints a table and writes BENCHMARKS.md")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", default=None)
    p.add_argument("--no-markdown", action="store_true", help="do not rewrite BENCHMARKS.md")
    p.set_defaults(func=_bench)

    def executor_args(p):
        p.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPUs)")
        p.add_argument("--dask", default=None, help="submit to an existing Dask cluster at this address")
        p.add_argument("--batch", type=int, default=64, help="trials per worker task (numpy-batched)")

    p = sub.add_parser("sweep", help="grid or random sweep of closed-loop simulations")
    p.add_argument("config")
    p.add_argument("--param", action="append", default=[], help="NAME=LO:HI:N (any config key)")
    p.add_argument("--random", type=int, default=0, help="N random samples instead of the grid")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/sweep")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv")
    executor_args(p)
    p.set_defaults(func=_sweep)

    p = sub.add_parser("robustness", help="Monte Carlo over plant uncertainty, per controller")
    p.add_argument("config")
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controllers", default="pid_nftsm,wang_nftsm,van_pid_nftsm")
    p.add_argument("--out", default="out/robustness")
    executor_args(p)
    p.set_defaults(func=_robustness)

    p = sub.add_parser("tune", help="the paper's gain-selection guideline on the simulator")
    p.add_argument("config")
    p.add_argument("--out", default="tuned_pid_nftsm.yaml")
    p.add_argument("--duration", type=float, default=None, help="shorter case for a faster tune")
    executor_args(p)
    p.set_defaults(func=_tune)

    p = sub.add_parser("faults", help="every fault scenario on each protocol, lockstep, one table")
    p.add_argument("--json", default=None)
    p.add_argument("--only", default="", help="comma-separated fault kinds")
    p.set_defaults(func=lambda a: __import__("cdr_rt.faults", fromlist=["main"]).main(
        a.json, [k for k in a.only.split(",") if k]))

    p = sub.add_parser("probe", help="list the drives that answer on a bus")
    p.add_argument("--bus", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:can0 or cdr_sim:paper-2dof")
    p.add_argument("--option", action="append", default=[], help="bus option KEY=VALUE (host, port, bitrate)")
    p.add_argument("--sim", default=None, help="with cdr_sim: start the simulated robot of this run file")
    p.add_argument("--mit-ids", default="", help="MIT motor ids to query (their ids overlap ODrive node 0)")
    p.add_argument("--listen", type=float, default=0.5, help="seconds to listen for heartbeats")
    p.set_defaults(func=_probe)

    p = sub.add_parser("run", help="run the daemon (default: the paper robot simulated in real time, case 1)")
    p.add_argument("config", nargs="?", help="run file (default: configs/runs/default.yaml)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds of loop time")
    p.add_argument("--record", default=None, help="write an MCAP recording")
    p.add_argument("--json", default=None, help="write a summary (tracking, loop statistics, faults)")
    p.add_argument("--log-level", default="WARNING")
    p.set_defaults(func=_run)

    for name, helptext in (("status", "the running daemon's status"), ("reset-fault", "reset a latched fault"),
                           ("stop", "stop the daemon safely")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--socket", default=None)
        p.set_defaults(func=_client(name))
    p = sub.add_parser("swap", help="swap the running controller for the one in FILE (bumpless)")
    p.add_argument("file")
    p.add_argument("--socket", default=None)
    p.set_defaults(func=_client("swap"))

    p = sub.add_parser("plot", help="paper-style figure from a recording")
    p.add_argument("file")
    p.add_argument("--out", default=None)
    p.set_defaults(func=_plot)
    p = sub.add_parser("export", help="a recording as CSV")
    p.add_argument("file")
    p.add_argument("--csv", required=True)
    p.set_defaults(func=_export)

    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
