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
    import logging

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
