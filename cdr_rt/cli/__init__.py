"""`cdr-rt`: run the controller service, talk to it, and study the controllers.

One module per command group; each has `register(sub)`, which adds its subcommands with
`common.add_command(sub, name, handler, help)`. A handler takes the parsed arguments and returns
the exit code. To add a subcommand (e.g. `cdr-rt jog`):

1. write `cdr_rt/cli/jog.py`:

       from cdr_rt.cli.common import CliError, add_command

       def jog(args) -> int:
           if args.deg == 0:
               raise CliError("--deg: give a step other than 0")   # -> "error: ..." and exit 2
           ...
           return 0

       def register(sub) -> None:
           p = add_command(sub, "jog", jog, "move one joint by a small step")
           p.add_argument("--deg", type=float, default=1.0, help="step [deg]")   # help on every argument

2. add `jog` to GROUPS below: that is the one registration line.
3. add bad arguments for it to BAD_ARGS in tests/cli/test_cli.py (the test fails until every
   subcommand has some; it also checks that every argument has a help text).

User errors raise `CliError` (or a `ConfigError`, `RecordingError`, `SweepError` from the
library); `main` turns them into one `error: ...` line (a ConfigError: one per issue) and a
non-zero exit, never a traceback. Anything else is a bug: it is reported in one line too
("error: unexpected ..."), with exit 1 as Python's own; CDR_RT_TRACEBACK=1 shows the traceback.
Work longer than a few seconds shows `cdr_rt.study.progress.progress(...)`.
"""

from __future__ import annotations

import argparse
import os
import sys

from cdr_rt import __version__
from cdr_rt.cli import bringup, configs, margin, motion, recordings, service, study, tools
from cdr_rt.cli.common import CliError, HelpFormatter
from cdr_rt.schema import ConfigError
from cdr_rt.service.recording import RecordingError
from cdr_rt.study.sweep import SweepError

GROUPS = (configs, service, motion, study, margin, tools, recordings, bringup)
EXIT_BUG = 1           # what an uncaught exception gives; the message says it is a bug
EXIT_PIPE = 141        # stdout closed by the reader (`cdr-rt check ... | head`): 128 + SIGPIPE, as a shell's

# an optional dependency's top-level module -> the extra that installs it (pyproject.toml); `make run`
# installs the `run` extra only, so a command that needs another one says which
EXTRAS = {"matplotlib": "plot", "mcap": "record", "foxglove": "live", "numba": "sim", "scipy": "bench",
          "canopen": "bench", "distributed": "clusters", "dask": "clusters", "hypothesis": "test",
          "odrive_can": "test", "cantools": "test"}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cdr-rt", description=__doc__.split("\n\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
                    help="print the installed version and exit")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.register(sub)
    return ap


def _error(text: str) -> None:
    print(f"error: {text}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:           # --help, --version, or argparse's own one-line error (exit 2)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        _error(str(exc))
        return exc.code
    except ConfigError as exc:
        for issue in exc.issues:
            _error(str(issue))
        return 2
    except (RecordingError, SweepError) as exc:
        _error(str(exc))
        return 2
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    except BrokenPipeError:
        try:
            sys.stdout = open(os.devnull, "w")     # nothing more to write to; no second error at exit
        except OSError:
            pass
        return EXIT_PIPE
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        _error(f"{where}{exc.strerror or exc}")
        return 1
    except Exception as exc:
        top = (exc.name or "").split(".")[0] if isinstance(exc, ModuleNotFoundError) else ""
        if top in EXTRAS:
            _error(f"{args.cmd} needs {top}, from the `{EXTRAS[top]}` extra: pip install 'cdr-rt[{EXTRAS[top]}]' "
                   f"(`make run` installs the run extra only; `make test`'s .venv has every extra)")
            return 1
        if os.environ.get("CDR_RT_TRACEBACK"):
            raise
        _error(f"unexpected {type(exc).__name__}: {exc} (a bug in cdr-rt {__version__}: please report it; "
               f"CDR_RT_TRACEBACK=1 shows where)")
        return EXIT_BUG


__all__ = ["main", "build_parser", "CliError"]
