"""What to do with a recording: `plot` (a paper-style figure) and `export` (CSV)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cdr_rt.cli.common import FIGURE_FORMATS, CliError, add_command, output_file
from cdr_rt.service.recording import export_csv
from cdr_rt.service.recording import plot as plot_recording


def plot(args: argparse.Namespace) -> int:
    if args.out:
        out = Path(args.out)
        suffix = out.suffix.lstrip(".").lower()
        if suffix not in FIGURE_FORMATS:
            raise CliError(f"--out {args.out}: give a .png, .pdf or .svg name")
        if args.format and args.format != suffix:
            raise CliError(f"--out {args.out} and --format {args.format} disagree; give one of them")
    else:
        out = Path(args.file).with_suffix("." + (args.format or "png"))
    output_file(str(out))
    print(f"wrote {plot_recording(args.file, out)}")
    return 0


def export(args: argparse.Namespace) -> int:
    output_file(args.csv)
    n = export_csv(args.file, args.csv)
    print(f"wrote {n} cycles to {args.csv}")
    return 0


def register(sub) -> None:
    p = add_command(sub, "plot", plot, "paper-style figure from a recording")
    p.add_argument("file", metavar="FILE.mcap", help="a recording of `cdr-rt run --record`")
    p.add_argument("--out", default=None, metavar="FIG.png",
                   help="figure file; its suffix sets the format (default: FILE with the --format suffix)")
    p.add_argument("--format", default=None, choices=FIGURE_FORMATS, help="figure format (default: png)")
    p = add_command(sub, "export", export, "a recording as CSV (one row per cycle)")
    p.add_argument("file", metavar="FILE.mcap", help="a recording of `cdr-rt run --record`")
    p.add_argument("--csv", required=True, metavar="OUT.csv", help="CSV file to write")
