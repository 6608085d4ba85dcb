"""`cdr-rt margin`: the TDE stability margin of a run's pipeline, per joint (cdr_rt.study.margin)."""

from __future__ import annotations

import argparse
import json

from cdr_rt.cli.common import CliError, add_command, load_run_file, output_file, positive
from cdr_rt.study.margin import WARN_FRACTION, margin


def margin_cmd(args: argparse.Namespace) -> int:
    run = load_run_file(args.config)
    out = output_file(args.json)
    try:
        rep = margin(run, duration=args.duration, delays=not args.no_delay)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(f"TDE stability margin: {run.controller.type} on {run.robot.name} ({rep.criterion}; "
          f"{rep.runs} batched lockstep runs)")
    print(rep.table())
    for note in rep.notes:
        print(f"note: {note}")
    for w in rep.warnings(args.threshold):
        print(f"warning: {w}")
    if out is not None:
        out.write_text(json.dumps(rep.as_dict(), indent=1))
    return 0


def register(sub) -> None:
    p = add_command(sub, "margin", margin_cmd, "the TDE stability margin per joint: largest stable Mbar, extra delay",
                    "Bisect the largest stable Mbar of each joint over batched lockstep runs of the run's pipeline "
                    "(robot, drives, estimation, the loop's delays), and the delay the configured gains tolerate; "
                    "warn where the configured Mbar is above a fraction of its limit.")
    p.add_argument("config", metavar="RUN.yaml", help="run file (robot + controller + case + loop)")
    p.add_argument("--duration", type=positive(float), default=8.0, help="simulated seconds of the case per run")
    p.add_argument("--no-delay", action="store_true", help="skip the extra-delay search")
    p.add_argument("--threshold", type=positive(float), default=WARN_FRACTION,
                   help="warn above this fraction of the stability limit")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the report as JSON")
