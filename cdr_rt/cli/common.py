"""What every subcommand shares: its parser's look, user errors, and the checks of inputs and outputs."""

from __future__ import annotations

import argparse
import difflib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from cdr_rt.config import RunConfig, detect_kind, load_run
from cdr_rt.schema import load_yaml
from cdr_rt.service import paths


class CliError(Exception):
    """A user error: main() prints `error: <message>` on one line and exits with `code`."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows `(default: X)` after each help text, except where there is nothing to show."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or action.default == [] \
                or isinstance(action, argparse._HelpAction):
            return action.help
        return super()._get_help_string(action)


Handler = Callable[[argparse.Namespace], int]


def add_command(sub: Any, name: str, func: Handler, help: str, description: str | None = None
                ) -> argparse.ArgumentParser:
    """One subcommand: its parser (shared formatter) bound to `func(args) -> exit code`."""
    p = sub.add_parser(name, help=help, description=description or help[:1].upper() + help[1:] + ".",
                       formatter_class=HelpFormatter)
    p.set_defaults(func=func)
    return p


def hint(word: str, options: Iterable[str]) -> str:
    """' (did you mean X?)' for the closest option, or ''."""
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


def names_in(text: str) -> list[str]:
    """'a, b,,c' -> ['a', 'b', 'c']."""
    return [x.strip() for x in text.split(",") if x.strip()]


def choose(names: Sequence[str], known: Sequence[str], option: str) -> list[str]:
    """Refuse names that are not among `known`, naming the option, the closest match and the choices."""
    if not names:
        raise CliError(f"{option}: give at least one of {', '.join(known)}")
    for n in names:
        if n not in known:
            raise CliError(f"{option}: unknown {n!r}{hint(n, known)}; known: {', '.join(known)}")
    return list(names)


def input_file(path: str, what: str = "file") -> Path:
    p = Path(path)
    if not p.exists():
        raise CliError(f"{path}: no such {what}")
    if not p.is_file():
        raise CliError(f"{path}: not a file")
    return p


def expect_kind(path: str, kind: str) -> Path:
    """An existing configuration file of this kind: a robot file given where a run file is expected
    is one clear line, not the run schema's errors about everything a robot file lacks."""
    p = input_file(path, f"{kind} file")
    data, _ = load_yaml(p)
    found = detect_kind(data)
    if found is not None and found != kind:
        example = {"run": "runs/default.yaml", "controller": "controllers/pid_nftsm.yaml",
                   "robot": "robots/paper_2dof.yaml", "case": "cases/case1.yaml"}[kind]
        raise CliError(f"{path}: a {found} file, where a {kind} file is expected (e.g. {paths.config(example)})")
    return p


def load_run_file(path: str) -> RunConfig:
    return load_run(expect_kind(path, "run"))


def output_file(path: str | None) -> Path | None:
    """Check before the work, not after it, that an output file can be written where it is asked for."""
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{path}: is a folder; give a file name")
    if not p.parent.is_dir():
        raise CliError(f"{path}: cannot write here, the folder {p.parent} does not exist")
    return p


def output_dir(path: str) -> Path:
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f"{path}: exists and is not a folder")
    p.mkdir(parents=True, exist_ok=True)
    return p


def positive(kind: type = float) -> Callable[[str], Any]:
    """argparse type: a number > 0 (an argparse error, with the option's name, otherwise)."""
    def conv(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return v
    conv.__name__ = f"positive {kind.__name__}"
    return conv


FIGURE_FORMATS = ("png", "pdf", "svg")
