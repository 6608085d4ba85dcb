"""Typed YAML -> dataclass building with errors that name file, key path and line.

Why a small builder of our own: every configuration error must say *where* it is
(file, dotted key path, YAML line) and every error in a file is reported at once,
so an engineer fixes a config in one pass instead of one key per run.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

__all__ = [
    "ConfigError",
    "Issue",
    "Ctx",
    "Vec",
    "spec",
    "build",
    "load_yaml",
    "positive",
    "nonneg",
    "in_range",
    "REQUIRED",
    "one_of",
]

# A per-joint vector: a YAML scalar broadcasts to every joint, a list must have
# one value per joint. Stored as a tuple so config dataclasses stay hashable.
Vec = tuple[float, ...]


class _Required:
    def __repr__(self) -> str:  # pragma: no cover - cosmetic
        return "REQUIRED"


REQUIRED: Any = _Required()


@dataclass(frozen=True)
class Issue:
    file: str
    path: str
    line: int | None
    message: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line else self.file
        return f"{where}: {self.path or '<top>'}: {self.message}"


class ConfigError(Exception):
    """One or more configuration problems, each naming file, key path and line."""

    def __init__(self, issues: list[Issue]):
        self.issues = list(issues)
        super().__init__("\n".join(str(i) for i in self.issues))


Lines = dict[tuple, int]
_PART = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


@dataclass
class Ctx:
    """Where a value came from, and where its errors go."""

    file: str
    lines: Lines
    local: tuple = ()  # key path inside `file` (for line lookup)
    prefix: str = ""  # dotted path shown to the user
    n_joints: int | None = None
    issues: list[Issue] = field(default_factory=list)

    def child(self, key: Any) -> Ctx:
        shown = f"{self.prefix}[{key}]" if isinstance(key, int) else (
            f"{self.prefix}.{key}" if self.prefix else str(key))
        return Ctx(self.file, self.lines, self.local + (key,), shown, self.n_joints, self.issues)

    def at(self, dotted: str) -> Ctx:
        """The context of a dotted key path below this one ('joints[1].driver.node_id'): a check
        across fields names the field that is wrong, at its own line."""
        ctx = self
        for name, index in _PART.findall(dotted):
            ctx = ctx.child(int(index) if index else name)
        return ctx

    def line(self) -> int | None:
        path = self.local
        while True:
            if path in self.lines:
                return self.lines[path]
            if not path:
                return None
            path = path[:-1]

    def error(self, message: str) -> None:
        self.issues.append(Issue(self.file, self.prefix, self.line(), message))

    def raise_if_any(self) -> None:
        if self.issues:
            raise ConfigError(self.issues)


# ---------------------------------------------------------------- YAML with lines


def load_yaml(path: str | Path, text: str | None = None) -> tuple[Any, Lines]:
    """Parse YAML keeping the 1-based line of every key; duplicate keys are errors."""
    path = str(path)
    if text is None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError([Issue(path, "", None, "file not found")]) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError([Issue(path, "", None, f"cannot read file: {exc}")]) from None
    loader = _loader_class()(text)
    try:
        node = loader.get_single_node()
        lines: Lines = {}
        issues: list[Issue] = []
        data = _to_py(loader, node, (), lines, issues, path)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else None
        msg = f"invalid YAML: {exc.problem or exc.context}"
        raise ConfigError([Issue(path, "", line, msg)]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([Issue(path, "", None, f"invalid YAML: {exc}")]) from None
    finally:
        loader.dispose()
    if issues:
        raise ConfigError(issues)
    return data, lines


_LOADER = None


def _loader_class():
    """SafeLoader that also reads 2e4 and 1.0e-3 as floats (YAML 1.1 wants a dot and a sign)."""
    global _LOADER
    if _LOADER is None:
        class Loader(yaml.SafeLoader):
            pass

        Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
        Loader.add_implicit_resolver(
            "tag:yaml.org,2002:float",
            re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
            list("-+0123456789"))
        _LOADER = Loader
    return _LOADER


def _to_py(loader, node, path, lines, issues, file):
    if node is None:
        return None
    lines.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        out: dict = {}
        loader.flatten_mapping(node)
        for knode, vnode in node.value:
            key = loader.construct_object(knode, deep=True)
            if not isinstance(key, (str, int, float, bool)) or isinstance(key, bool):
                key = str(key)
            if key in out:
                issues.append(Issue(file, ".".join(map(str, path + (key,))),
                                    knode.start_mark.line + 1, "duplicate key"))
            lines[path + (key,)] = knode.start_mark.line + 1
            out[key] = _to_py(loader, vnode, path + (key,), lines, issues, file)
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_to_py(loader, v, path + (i,), lines, issues, file) for i, v in enumerate(node.value)]
    return loader.construct_object(node, deep=True)


# ---------------------------------------------------------------- field specs


Check = tuple[Callable[[Any], bool], str]


def spec(default: Any = REQUIRED, *checks: Check, doc: str = "", per_joint_len: bool = True) -> Any:
    """A dataclass field with a default, element-wise checks and a docstring."""
    meta = {"checks": checks, "doc": doc}
    if default is REQUIRED:
        return field(metadata=meta)
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def positive() -> Check:
    return (lambda v: v > 0, "must be > 0")


def nonneg() -> Check:
    return (lambda v: v >= 0, "must be >= 0")


def in_range(lo: float | None, hi: float | None, lo_open: bool = True, hi_open: bool = True) -> Check:
    def ok(v: float) -> bool:
        if lo is not None and (v <= lo if lo_open else v < lo):
            return False
        if hi is not None and (v >= hi if hi_open else v > hi):
            return False
        return True

    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return (ok, f"must be in {left}{lo_s}, {hi_s}{right}")


# ---------------------------------------------------------------- building


def _type_name(tp: Any) -> str:
    if tp == Vec:
        return "a number or a list of one number per joint"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (list, tuple):
        return "a list"
    if origin is dict:
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


_FAIL = object()


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def convert(tp: Any, value: Any, ctx: Ctx, checks: tuple = ()) -> Any:
    """Convert one YAML value to the field's type; on a problem record it and return _FAIL."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return _convert_union(tp, value, ctx, checks)
    if tp == Vec:
        return _convert_vec(value, ctx, checks)
    if dataclasses.is_dataclass(tp):
        return build(typing.cast(type, tp), value, ctx)
    if origin is Literal:
        choices = get_args(tp)
        if not any(_same_literal(value, c) for c in choices):
            hint = _hint(str(value), [str(c) for c in choices])
            ctx.error(f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}{hint}")
            return _FAIL
        return value
    if origin is list or origin is tuple or origin is dict:
        return _convert_container(tp, value, ctx, checks)
    if tp in _SCALARS:
        return _convert_scalar(tp, value, ctx, checks)
    if tp is Any:
        return value
    raise TypeError(f"schema: unsupported type {tp!r}")  # programming error


def _convert_union(tp: Any, value: Any, ctx: Ctx, checks: tuple) -> Any:
    """Optional[X] as X or None; X | Y as the first that takes the value without an issue."""
    args = [a for a in get_args(tp) if a is not type(None)]
    if value is None and type(None) in get_args(tp):
        return None
    if len(args) == 1:
        return convert(args[0], value, ctx, checks)
    for a in args:  # try each without recording
        probe = Ctx(ctx.file, ctx.lines, ctx.local, ctx.prefix, ctx.n_joints, [])
        out = convert(a, value, probe, checks)
        if out is not _FAIL and not probe.issues:
            return out
    ctx.error(f"expected {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    return _FAIL


def _convert_container(tp: Any, value: Any, ctx: Ctx, checks: tuple) -> Any:
    """A list (as a tuple) or a mapping, each item converted at its own key."""
    if get_origin(tp) is dict:
        _, vt = get_args(tp)
        if not isinstance(value, dict):
            ctx.error(f"expected a mapping, got {value!r}")
            return _FAIL
        out = {str(k): convert(vt, v, ctx.child(str(k)), checks) for k, v in value.items()}
        return _FAIL if any(o is _FAIL for o in out.values()) else out
    (item,) = get_args(tp)[:1]
    if not isinstance(value, list):
        ctx.error(f"expected a list, got {value!r}")
        return _FAIL
    items = [convert(item, v, ctx.child(i), checks) for i, v in enumerate(value)]
    return _FAIL if any(o is _FAIL for o in items) else tuple(items)


def _convert_scalar(tp: type, value: Any, ctx: Ctx, checks: tuple) -> Any:
    if tp is float:
        if not _is_number(value):
            ctx.error(f"expected a number, got {value!r}")
            return _FAIL
        value = float(value)
        if not math.isfinite(value):
            ctx.error(f"must be finite, got {value!r}")
            return _FAIL
        return value if _run_checks(value, ctx, checks) else _FAIL
    if tp is int and (not isinstance(value, int) or isinstance(value, bool)):
        ctx.error(f"expected an integer, got {value!r}")
        return _FAIL
    if tp is bool:
        if not isinstance(value, bool):
            ctx.error(f"expected true or false, got {value!r}")
            return _FAIL
        return value
    if tp is str and not isinstance(value, str):
        ctx.error(f"expected a string, got {value!r}")
        return _FAIL
    return value if _run_checks(value, ctx, checks) else _FAIL


_SCALARS = (float, int, bool, str)


def _run_checks(v: Any, ctx: Ctx, checks: tuple) -> bool:
    for pred, msg in checks:
        if not pred(v):
            ctx.error(f"{msg}, got {v!r}")
            return False
    return True


def _convert_vec(value: Any, ctx: Ctx, checks: tuple) -> Any:
    n = ctx.n_joints
    if _is_number(value):
        items = [value] * (n or 1)
    elif isinstance(value, list):
        if not value:
            ctx.error("expected a number or a non-empty list")
            return _FAIL
        if n is not None and len(value) != n:
            ctx.error(f"expected one value per joint ({n}), got {len(value)} values")
            return _FAIL
        items = value
    else:
        ctx.error(f"expected a number or a list of one number per joint, got {value!r}")
        return _FAIL
    out = []
    ok = True
    for i, v in enumerate(items):
        sub = ctx.child(i) if isinstance(value, list) else ctx
        if not _is_number(v) or not math.isfinite(float(v)):
            sub.error(f"expected a finite number, got {v!r}")
            ok = False
            continue
        if not _run_checks(float(v), sub, checks):
            ok = False
        out.append(float(v))
    return tuple(out) if ok else _FAIL


def _is_vec(tp: Any) -> bool:
    if tp == Vec:
        return True
    if get_origin(tp) in (typing.Union, types.UnionType):
        return any(a == Vec for a in get_args(tp))
    return False


def one_of(value: Any, options: Any, ctx: Ctx, what: str) -> bool:
    """Is `value` (from a user's file) one of the names in `options`? Records a clear error if not.

    A value read from YAML can be a list or a mapping, which cannot be looked up in a dict
    (unhashable): every registry lookup of a user value goes through here first.
    """
    names = [str(o) for o in options]
    if not isinstance(value, str):
        ctx.error(f"expected the name of a {what} (one of {', '.join(names)}), got {value!r}")
        return False
    if value not in names:
        ctx.error(f"unknown {what} {value!r}; known: {', '.join(names)}{_hint(value, names)}")
        return False
    return True


def _same_literal(value: Any, choice: Any) -> bool:
    """Literal membership without Python's bool == int (YAML `true` is not the choice 1)."""
    return type(value) is type(choice) and value == choice


def _hint(key: str, options: list[str]) -> str:
    close = difflib.get_close_matches(key, options, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def build(cls: type, data: Any, ctx: Ctx) -> Any:
    """Build dataclass `cls` from a YAML mapping, recording every problem in ctx."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        ctx.error(f"expected a mapping, got {data!r}")
        return _FAIL
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    failed = False
    for key in data:
        if key not in fields:
            ctx.child(key).error(f"unknown key{_hint(str(key), list(fields))}")
            failed = True
    for name, f in fields.items():
        sub = ctx.child(name)
        if name not in data:
            if dataclasses.is_dataclass(hints[name]):
                # Build nested sections from {} so their defaults broadcast to the joints.
                value = build(hints[name], {}, sub)
                if value is _FAIL:
                    failed = True
                else:
                    kwargs[name] = value
                continue
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                sub.error("missing required key")
                failed = True
            elif _is_vec(hints[name]) and f.default is not None and f.default is not dataclasses.MISSING:
                # Defaults broadcast to the joint count like written values do.
                d = list(f.default) if isinstance(f.default, tuple) else f.default
                before = len(ctx.issues)
                value = convert(hints[name], d, sub, f.metadata.get("checks", ()))
                if value is _FAIL:
                    for i in range(before, len(ctx.issues)):
                        iss = ctx.issues[i]
                        ctx.issues[i] = Issue(iss.file, iss.path, iss.line,
                                              f"not set, and its default {f.default} does not fit: {iss.message}")
                    failed = True
                else:
                    kwargs[name] = value
            continue
        value = convert(hints[name], data[name], sub, f.metadata.get("checks", ()))
        if value is _FAIL:
            failed = True
        else:
            kwargs[name] = value
    if failed:
        return _FAIL
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if check is not None:
        before = len(ctx.issues)
        check(lambda key, msg: ctx.at(key).error(msg) if key else ctx.error(msg))
        if len(ctx.issues) > before:
            return _FAIL
    return obj
