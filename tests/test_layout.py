"""The house rules, checked on the source (ast): what each package may import, and the limits of
docs/architecture.md (top-level modules, protocol knowledge only in drivers/ and sim_bus/firmware/,
the real-time path free of the simulator)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = [p for base in ("cdr_rt", "drivers", "sim_bus") for p in sorted((ROOT / base).rglob("*.py"))]


def _package(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "cdr_rt" and len(parts) > 1 else parts[0]


def _module(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def _imports(path: Path, top_level_only: bool = False) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    out: set[str] = set()
    for n in nodes:
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            out.add(n.module)
            out |= {f"{n.module}.{a.name}" for a in n.names}
    return out


# package -> the packages (of cdr_rt, drivers, sim_bus, and the CAN libraries) it may import
MAY_IMPORT: dict[str, set[str]] = {
    "cdr_rt.schema": set(),
    "cdr_rt.controllers": {"cdr_rt.schema", "cdr_rt.estimation", "numba"},
    "cdr_rt.estimation": {"cdr_rt.schema", "cdr_rt.controllers", "numba"},
    "drivers": {"can", "cdr_rt.config", "cdr_rt.schema", "cdr_rt.protocols"},
}
FORBIDDEN_EVERYWHERE_BUT = {"can": {"cdr_rt.rt", "cdr_rt.service", "cdr_rt.study", "cdr_rt.faults", "cdr_rt.bringup",
                                    "cdr_rt.cli", "drivers", "sim_bus"}}
KNOWN = ("cdr_rt", "drivers", "sim_bus", "can", "canopen", "numba")


@pytest.mark.parametrize("package", sorted(MAY_IMPORT))
def test_a_package_imports_only_what_it_may(package):
    bad = []
    for f in SOURCES:
        if _package(_module(f)) != package:
            continue
        for m in _imports(f):
            if m.split(".")[0] not in KNOWN:
                continue
            dest = _package(m)
            if dest != package and dest not in MAY_IMPORT[package] and not any(
                    dest == p or m.startswith(p + ".") for p in MAY_IMPORT[package]):
                bad.append(f"{f.relative_to(ROOT)} imports {m}")
    assert not bad, "\n".join(bad)


def test_the_can_library_is_used_only_by_io_and_tools():
    bad = [f"{f.relative_to(ROOT)}" for f in SOURCES
           if any(m == "can" or m.startswith("can.") for m in _imports(f))
           and _package(_module(f)) not in FORBIDDEN_EVERYWHERE_BUT["can"]]
    assert not bad, bad


def test_at_most_twelve_modules_at_the_top_of_cdr_rt():
    top = [p.name for p in (ROOT / "cdr_rt").iterdir()
           if (p.suffix == ".py" and p.stem not in ("__init__", "__main__")) or (p / "__init__.py").is_file()]
    assert len(top) <= 12, sorted(top)


PROTOCOL_BRANCH = re.compile(r"""(==|!=)\s*["'](cia402|mit|odrive)["']|["'](cia402|mit|odrive)["']\s*(==|!=)|"""
                             r"""\{\s*["'](cia402|mit|odrive)["']\s*:""")


def test_protocol_knowledge_lives_in_the_drivers_and_the_firmware():
    bad = []
    for f in SOURCES:
        rel = f.relative_to(ROOT).as_posix()
        if rel.startswith(("drivers/", "sim_bus/firmware/")) or rel == "cdr_rt/protocols.py":
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if PROTOCOL_BRANCH.search(line):
                bad.append(f"{rel}:{i}: {line.strip()}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle_between_modules_of_the_real_time_path():
    rt = {_module(f): f for f in SOURCES if _module(f).startswith("cdr_rt.rt.")}
    graph = {m: {d for d in _imports(f, top_level_only=True) if d in rt} for m, f in rt.items()}

    def reaches(a: str, b: str, seen: set[str]) -> bool:
        return any(n == b or (n not in seen and reaches(n, b, seen | {n})) for n in graph[a])

    cycles = sorted(f"{a} <-> {b}" for a in graph for b in graph[a] if a < b and reaches(b, a, {b}))
    assert not cycles, cycles


def _sim_modules(*modules: str) -> list[str]:
    code = (f"import sys, {', '.join(modules)}; "
            "print(sorted(m for m in sys.modules if m == 'sim_bus' or m.startswith('sim_bus.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    return ast.literal_eval(out.stdout.strip())


def test_the_hardware_daemon_does_not_load_the_simulator():
    assert _sim_modules("cdr_rt.service.daemon", "cdr_rt.service.launch", "cdr_rt.rt.loop") == []


def test_the_command_line_loads_no_simulated_robot_until_a_command_runs_one():
    """The study and bring-up modules model with the plant's equations (sim_bus.plant); the simulated
    robot itself (world, bus, drives, injectors) is imported by the commands that run one."""
    assert set(_sim_modules("cdr_rt.cli", "cdr_rt.faults")) <= {"sim_bus", "sim_bus.plant", "sim_bus.kernels"}


def test_at_most_three_functions_over_sixty_lines_outside_the_numba_kernels():
    long = []
    for f in SOURCES:
        for fn in ast.walk(ast.parse(f.read_text())):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and fn.end_lineno is not None:
                kernel = any("jit" in ast.unparse(d) or "row_kernel" in ast.unparse(d) for d in fn.decorator_list)
                if fn.end_lineno - fn.lineno + 1 > 60 and not kernel:
                    long.append(f"{f.relative_to(ROOT)}:{fn.lineno} {fn.name}")
    assert len(long) <= 3, long


def test_the_control_loop_only_wires_its_stages():
    tree = ast.parse((ROOT / "cdr_rt" / "rt" / "loop.py").read_text())
    (cls,) = [n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == "ControlLoop"]
    stores = {n.attr for n in ast.walk(cls) if isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Store)
              and isinstance(n.value, ast.Name) and n.value.id == "self"}
    (cycle,) = [f for f in cls.body if isinstance(f, ast.FunctionDef) and f.name == "cycle"]
    assert len(stores) <= 25, sorted(stores)
    assert cycle.end_lineno is not None and cycle.end_lineno - cycle.lineno + 1 <= 30
