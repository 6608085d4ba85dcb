"""Where the shipped configuration files are, in a checkout, an editable install and a wheel.

The repository keeps `configs/` at the top level (the layout users copy); the wheel maps it
into the package as `cdr_rt/configs` (pyproject.toml: package-dir). `configs()` is the one
place that knows both, so every default (`cdr-rt run`, `compare --all`, the fault scenarios,
the benchmarks) works from any folder.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parents[2] / "configs"


def configs() -> Path:
    """The folder of shipped configs: package data when installed from a wheel, else the checkout's."""
    shipped = resources.files("cdr_rt") / "configs"
    if shipped.is_dir():
        return Path(str(shipped))
    if _CHECKOUT.is_dir():
        return _CHECKOUT
    raise FileNotFoundError(f"the shipped configs are missing: neither {shipped} nor {_CHECKOUT} exists "
                            f"(a broken install? reinstall cdr-rt)")


def config(*parts: str) -> Path:
    """One shipped file, e.g. config("runs", "default.yaml")."""
    return configs().joinpath(*parts)
