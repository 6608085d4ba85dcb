"""Reliability and bring-up tools: `faults`, `bench`, `probe`."""

from __future__ import annotations

import argparse

import can

from cdr_rt import faults as F
from cdr_rt.cli.common import CliError, add_command, choose, names_in, output_file, positive
from drivers.probe import probe as probe_bus


def fault_kinds() -> list[str]:
    return sorted({sc.kind for sc in F.SCENARIOS} | set(F.REALTIME_KINDS))


def faults(args: argparse.Namespace) -> int:
    only = choose(names_in(args.only), fault_kinds(), "--only") if args.only else []
    output_file(args.json)
    return F.main(args.json, only)


def bench(args: argparse.Namespace) -> int:
    from cdr_rt.study import bench as B  # noqa: PLC0415 - it builds simulated drives: only for this command

    output_file(args.json)
    return B.main(quick=args.quick, json_path=args.json, markdown=not args.no_markdown)


def _bus_options(pairs: list[str]) -> dict:
    out: dict = {}
    for opt in pairs:
        k, eq, v = opt.partition("=")
        if not eq or not k:
            raise CliError(f"--option {opt!r}: expected KEY=VALUE, e.g. bitrate=1000000 or host=127.0.0.1")
        out[k] = int(v) if v.lstrip("-").isdigit() else v
    return out


def probe(args: argparse.Namespace) -> int:
    iface, colon, chan = args.bus.partition(":")
    if not colon or not iface:
        raise CliError(f"--bus {args.bus!r}: expected INTERFACE:CHANNEL, e.g. socketcan:can0 or cdr_sim:paper-2dof")
    if iface not in can.VALID_INTERFACES:
        raise CliError(f"--bus {args.bus}: python-can has no interface {iface!r}; known: "
                       f"{', '.join(sorted(can.VALID_INTERFACES))}")
    try:
        ids = [int(x, 0) for x in names_in(args.mit_ids)]
    except ValueError:
        raise CliError(f"--mit-ids {args.mit_ids!r}: expected comma-separated ids, e.g. 1,2 or 0x01,0x02") from None
    kwargs = _bus_options(args.option)
    if args.sim:
        if iface != "cdr_sim":
            raise CliError("--sim starts a simulated robot: only with --bus cdr_sim:CHANNEL")
        kwargs.update(config=args.sim, realtime=True)
    try:
        bus = can.Bus(interface=iface, channel=chan, **kwargs)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise CliError(f"cannot open bus {args.bus}: {exc}", 1) from None
    try:
        found = probe_bus(bus, args.listen, ids)
    finally:
        bus.shutdown()
    if not found:
        raise CliError(f"no drive answered on {args.bus} within {args.listen:g} s", 1)
    for f in found:
        print(f)
    return 0


def register(sub) -> None:
    p = add_command(sub, "faults", faults, "every fault scenario on each protocol, lockstep, one table",
                    "Run the fault scenarios on each protocol in lockstep simulation (plus, in real time over "
                    "socketcand in separate processes, a bus that vanishes and a daemon killed or frozen "
                    "mid-motion: about a minute); print expected and observed outcomes, the time to the drives' "
                    "safe state where only their own timeouts act; exit 1 on any FAIL.")
    p.add_argument("--json", default=None, metavar="FILE", help="write the rows as JSON")
    p.add_argument("--only", default="", metavar="KIND,KIND",
                   help=f"comma-separated scenario kinds (default: all): {', '.join(fault_kinds())}")

    p = add_command(sub, "bench", bench, "benchmarks; prints a table and writes BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, not numbers to quote)")
    p.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON")
    p.add_argument("--no-markdown", action="store_true", help="do not rewrite BENCHMARKS.md")

    p = add_command(sub, "probe", probe, "list the drives that answer on a bus")
    p.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL",
                   help="python-can interface and channel, e.g. socketcan:can0 or cdr_sim:paper-2dof")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a python-can bus option (host, port, bitrate, ...); repeat for several")
    p.add_argument("--sim", default=None, metavar="RUN.yaml",
                   help="with cdr_sim: start the simulated robot of this run file")
    p.add_argument("--mit-ids", default="", metavar="ID,ID",
                   help="MIT motor ids to query (their ids overlap ODrive node 0's, so only when asked)")
    p.add_argument("--listen", type=positive(float), default=0.5, metavar="S", help="seconds to listen for heartbeats")
