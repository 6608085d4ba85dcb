"""The controllers an operator can run by name: the shipped files and the user's own.

A controller is a file (configs/controllers/NAME.yaml); its name is the file's stem. The catalog is
searched in order, the first file of a name wins (a user's `pid_nftsm_robot.yaml` shadows the shipped
one, as a PATH does): the folders of $CDR_RT_CONTROLLERS (os.pathsep-separated), the user's
$XDG_CONFIG_HOME/cdr-rt/controllers (~/.config/cdr-rt/controllers), folders the caller adds (the
daemon adds its run file's controller folder), then the shipped configs/controllers.

Each file says what it is for (`purpose: robot` or `purpose: study`, cdr_rt.config.ControllerConfig);
a file that does not say is listed as unstated.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cdr_rt.config import detect_kind, load_section
from cdr_rt.schema import ConfigError, load_yaml
from cdr_rt.service import paths

ENV = "CDR_RT_CONTROLLERS"


def shipped_dir() -> Path:
    return paths.configs() / "controllers"


def user_dirs(env: dict[str, str] | None = None) -> list[Path]:
    """The user's folders, in search order: $CDR_RT_CONTROLLERS, then the XDG config folder."""
    env = dict(os.environ) if env is None else env
    out = [Path(p).expanduser() for p in env.get(ENV, "").split(os.pathsep) if p]
    base = env.get("XDG_CONFIG_HOME") or str(Path(env.get("HOME", "~")).expanduser() / ".config")
    out.append(Path(base) / "cdr-rt" / "controllers")
    return out


def search_dirs(extra: Iterable[str | Path] = (), env: dict[str, str] | None = None) -> list[Path]:
    dirs: list[Path] = []
    for d in [*user_dirs(env), *(Path(x) for x in extra), shipped_dir()]:
        d = d.resolve()
        if d not in dirs:
            dirs.append(d)
    return dirs


@dataclass(frozen=True)
class Entry:
    name: str
    path: str
    source: str                     # "shipped" or "user"
    purpose: str | None             # robot, study, or None (the file does not say)
    type: str | None                # the control law; None when the file is invalid
    joints: int | None              # the joint count its per-joint lists fix; None: scalars, any count
    description: str                # the file's first comment line
    problem: str | None = None      # why it cannot run (on this robot, when a joint count was given)
    shadowed_by: str | None = None  # a file of the same name found earlier in the search

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _description(path: Path) -> str:
    try:
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.startswith("#"):
                return line.lstrip("# ").strip()
    except OSError:
        pass
    return ""


def _list_lengths(gains: Any) -> set[int]:
    if not isinstance(gains, dict):
        return set()
    return {len(v) for v in gains.values() if isinstance(v, list)}


def entry(path: Path, source: str, n_joints: int | None = None) -> Entry | None:
    """One file's entry, or None when the file is not a controller file (another kind of YAML)."""
    try:
        data, lines = load_yaml(path)
    except ConfigError as exc:
        return Entry(path.stem, str(path), source, None, None, None, _description(path), str(exc.issues[0]))
    if detect_kind(data) != "controller":
        return None
    lengths = _list_lengths(data.get("gains"))
    joints = next(iter(lengths)) if len(lengths) == 1 else None
    purpose = data.get("purpose") if isinstance(data.get("purpose"), str) else None
    problem = None
    typ = data.get("type") if isinstance(data.get("type"), str) else None
    if len(lengths) > 1:
        problem = f"its per-joint lists disagree in length ({', '.join(map(str, sorted(lengths)))})"
    try:
        load_section("controller", path, n_joints, data=data, lines=lines)
    except ConfigError as exc:
        problem = problem or str(exc.issues[0])
    return Entry(path.stem, str(path), source, purpose, typ, joints, _description(path), problem)


def catalog(extra: Iterable[str | Path] = (), n_joints: int | None = None,
            env: dict[str, str] | None = None) -> list[Entry]:
    """Every controller file of the search folders, in search order; a name found again is marked
    shadowed by the first."""
    shipped = shipped_dir().resolve()
    out: list[Entry] = []
    first: dict[str, str] = {}
    for d in search_dirs(extra, env):
        if not d.is_dir():
            continue
        source = "shipped" if d == shipped else "user"
        for p in sorted(d.glob("*.yaml")):
            e = entry(p, source, n_joints)
            if e is None:
                continue
            if e.name in first:
                e = Entry(**{**e.as_dict(), "shadowed_by": first[e.name]})
            else:
                first[e.name] = e.path
            out.append(e)
    return out


def resolve(name: str, entries: Sequence[Entry]) -> Entry:
    """The entry a name stands for (the first not shadowed); LookupError naming the close matches."""
    stem = name[:-5] if name.endswith(".yaml") else name
    for e in entries:
        if e.name == stem and e.shadowed_by is None:
            return e
    names = sorted({e.name for e in entries})
    close = difflib.get_close_matches(stem, names, n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]}?)" if close else ""
    raise LookupError(f"no controller named {name!r}{hint}; `cdr-rt controllers` lists them: {', '.join(names)}")


def robot_form(name: str, entries: Sequence[Entry]) -> str | None:
    """The robot controller of a study one's law (NAME_robot, e.g. pid_nftsm -> pid_nftsm_robot), if any."""
    for e in entries:
        if e.name == f"{name}_robot" and e.purpose == "robot" and e.shadowed_by is None:
            return e.name
    return None


__all__ = ["ENV", "Entry", "catalog", "entry", "resolve", "robot_form", "search_dirs", "shipped_dir", "user_dirs"]
