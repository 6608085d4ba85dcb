"""`cdr-rt` subcommands: parse, call, print. The work lives in the modules."""

from __future__ import annotations

import argparse
import sys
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
                plain = {k: to_plain(getattr(cfg, k)) for k in ("robot", "controller", "case", "loop", "safety")}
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

    print("The daemon (issue 6) is not built yet; running the lockstep study of case 1 instead.",
          file=sys.stderr)
    from .compare import compare_main

    return compare_main([str(CONFIGS / "cases" / "case1.yaml")], ["pid_nftsm"], None, None, None)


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

    p = sub.add_parser("probe", help="list the drives that answer on a bus")
    p.add_argument("--bus", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:can0 or cdr_sim:paper-2dof")
    p.add_argument("--option", action="append", default=[], help="bus option KEY=VALUE (host, port, bitrate)")
    p.add_argument("--sim", default=None, help="with cdr_sim: start the simulated robot of this run file")
    p.add_argument("--mit-ids", default="", help="MIT motor ids to query (their ids overlap ODrive node 0)")
    p.add_argument("--listen", type=float, default=0.5, help="seconds to listen for heartbeats")
    p.set_defaults(func=_probe)

    p = sub.add_parser("run", help="run the controller (default: paper robot, simulated, case 1)")
    p.add_argument("config", nargs="?")
    p.set_defaults(func=_run)

    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
