"""The package as a user installs it: a wheel (not the checkout) in a fresh virtual environment."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from cdr_rt.service import paths

from helpers import CONFIGS, ROOT

SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
# What a wheel is built from: the sources, not whatever else a checkout holds (.venv, build/, out/).
SOURCES = ("cdr_rt", "drivers", "sim_bus", "configs", "pyproject.toml", "README.md")


def test_every_package_is_listed_in_pyproject():
    """The package list is explicit (configs/ is mapped into cdr_rt): a new package must be added to it."""
    code = {".".join(p.parent.relative_to(ROOT).parts) for top in ("cdr_rt", "drivers", "sim_bus")
            for p in (ROOT / top).rglob("__init__.py")}
    data = {"cdr_rt.configs"} | {f"cdr_rt.configs.{d.name}" for d in CONFIGS.iterdir() if d.is_dir()}
    listed = set(SETUPTOOLS["packages"])
    assert not code - listed, f"add {sorted(code - listed)} to [tool.setuptools] packages in pyproject.toml"
    assert not data - listed, f"add {sorted(data - listed)} to [tool.setuptools] packages in pyproject.toml"
    assert not listed - code - data, f"{sorted(listed - code - data)} are listed but do not exist"


def _extra(name: str, extras: dict[str, list[str]]) -> set[str]:
    """The distributions an extra pulls in, through the cdr-rt[...] self-references."""
    out: set[str] = set()
    for req in extras[name]:
        if req.startswith("cdr-rt["):
            for sub in req[len("cdr-rt["):-1].split(","):
                out |= _extra(sub, extras)
        else:
            out.add(req.split(">")[0].split("=")[0].split("[")[0].strip())
    return out


def test_make_run_installs_what_running_needs_and_make_test_the_tools():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    run, full = _extra("run", extras), _extra("all", extras)
    assert {"numba", "mcap", "foxglove-sdk"} <= run                      # the compiled law, --record, --live
    assert not run & {"pytest", "hypothesis", "mypy", "ruff", "distributed", "matplotlib", "scipy"}
    assert run < full and {"pytest", "pytest-xdist", "mypy", "ruff"} <= full
    make = (ROOT / "Makefile").read_text()
    assert "run: $(RUN_STAMP)\n" in make and "-e '.[run]'" in make and "-e '.[all]'" in make
    for target in ("test", "lint"):
        assert f"\n{target}: " in make
    assert "lint: $(STAMP)" in make and "test: lint\n" in make


def test_every_shipped_config_is_package_data():
    globs = SETUPTOOLS["package-data"]["cdr_rt.configs"]
    shipped = {p for g in globs for p in CONFIGS.glob(g)}
    assert shipped == {p for p in CONFIGS.rglob("*") if p.is_file()}


def test_shipped_configs_are_found_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert paths.configs().resolve() == CONFIGS.resolve()       # a checkout: its own configs/
    assert paths.config("runs", "default.yaml").is_file()


def _constraints(path: Path) -> Path:
    """This environment's versions: the fresh one installs what is already in the local caches."""
    pins = sorted({f"{d.metadata['Name']}=={d.version}" for d in metadata.distributions()
                   if d.metadata["Name"] and d.metadata["Name"].lower() != "cdr-rt"})
    path.write_text("\n".join(pins) + "\n")
    return path


@pytest.fixture(scope="session")
def installed(tmp_path_factory) -> tuple[Path, dict[str, float]]:
    """A wheel of this worktree installed (with its dependencies, not editable) into a new venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in SOURCES:
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy2)(ROOT / name, src / name, **(
            {"ignore": ignore} if (ROOT / name).is_dir() else {}))
    took = {}
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp / "dist"), str(src)],
                   check=True, capture_output=True, timeout=600)
    took["build wheel"] = time.monotonic() - t0
    wheel = next((tmp / "dist").glob("cdr_rt-*.whl"))
    venv = tmp / "venv"
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q",
                    "--constraint", str(_constraints(tmp / "constraints.txt")), str(wheel)],
                   check=True, capture_output=True, timeout=600)
    took["venv and install"] = time.monotonic() - t0
    return venv, took


@pytest.mark.realtime
def test_a_wheel_runs_from_an_empty_folder(installed, tmp_path):
    venv, took = installed
    bin_ = venv / "bin"
    work, xdg = tmp_path / "empty", tmp_path / "xdg"
    work.mkdir()
    xdg.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(XDG_RUNTIME_DIR=str(xdg), PATH=f"{bin_}{os.pathsep}{env.get('PATH', '')}")

    def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run([str(a) for a in args], cwd=work, env=env, capture_output=True, text=True,
                              timeout=timeout)

    t0 = time.monotonic()
    want = f"cdr-rt {metadata.version('cdr-rt')}"
    assert run(bin_ / "cdr-rt", "--version").stdout.strip() == want
    assert run(bin_ / "python", "-m", "cdr_rt", "--version").stdout.strip() == want
    assert run(bin_ / "python", "-m", "sim_bus", "--version").stdout.strip() == want.replace("cdr-rt", "cdr-sim")

    where = run(bin_ / "python", "-c", "import cdr_rt, cdr_rt.service.paths as p; print(cdr_rt.__file__); "
                                       "print(p.config('runs', 'default.yaml')); "
                                       "print(len(list(p.config('cases').glob('case*.yaml'))))")
    module, default_run, cases = where.stdout.split()
    assert Path(module).is_relative_to(venv) and Path(default_run).is_relative_to(venv), where.stdout
    assert int(cases) == len(list((CONFIGS / "cases").glob("case*.yaml")))     # compare --all finds them

    check = run(bin_ / "cdr-rt", "check", default_run)
    assert check.returncode == 0 and "valid run configuration" in check.stdout, check.stderr

    daemon = run(bin_ / "cdr-rt", "run", "--duration", "2", "--json", "s.json", timeout=120)
    assert daemon.returncode == 0, daemon.stderr[-2000:]
    summary = json.loads((work / "s.json").read_text())
    assert summary["cycles"] > 0 and summary["loop"]["cycles"] > 0 and summary["controller"] == "pid_nftsm"
    took["commands"] = time.monotonic() - t0
    print("packaging test took: " + ", ".join(f"{k} {v:.1f} s" for k, v in took.items()))



_SIM_MODULES = """
import json, sys
from pathlib import Path
from cdr_rt.config import load_run
import cdr_rt.service.daemon
from cdr_rt.service.launch import launch
sim = lambda: sorted(m for m in sys.modules if m.split('.')[0] == 'sim_bus')
before = sim()
launch(load_run(Path(sys.argv[1]))).close()
print(json.dumps([before, sim()]))
"""


@pytest.mark.parametrize(("interface", "clock"), [("virtual", "realtime"), ("cdr_sim", "lockstep")])
def test_the_simulator_is_imported_only_by_a_run_on_it(tmp_path, interface, clock):
    """The hardware daemon does not load the simulator: importing the daemon and launching a run on a
    non-sim bus leave sim_bus out of sys.modules; a run on cdr_sim does load it (the check can fail)."""
    robot = (CONFIGS / "robots" / "paper_2dof.yaml").read_text()
    (tmp_path / "robot.yaml").write_text(robot.replace("interface: cdr_sim", f"interface: {interface}  #"))
    (tmp_path / "run.yaml").write_text(f"robot: {tmp_path / 'robot.yaml'}\n"
                                       f"controller: {CONFIGS / 'controllers' / 'pid.yaml'}\n"
                                       f"case: {CONFIGS / 'cases' / 'case1.yaml'}\n"
                                       f"loop: {{period: 0.001, clock: {clock}}}\n")
    out = subprocess.run([sys.executable, "-c", _SIM_MODULES, str(tmp_path / "run.yaml")], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    before, after = json.loads(out.stdout.strip().splitlines()[-1])
    assert before == []
    if interface == "virtual":
        assert after == []
    else:
        assert "sim_bus.world" in after
