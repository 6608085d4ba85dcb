import dataclasses
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def run_cfg():
    from cdr_rt.config import load_run

    return load_run(CONFIGS / "runs" / "default.yaml")


def controller_cfg(name: str, n: int = 2):
    from cdr_rt.config import load_section

    return load_section("controller", CONFIGS / "controllers" / f"{name}.yaml", n)


def with_controller(run, name: str):
    return dataclasses.replace(run, controller=controller_cfg(name, run.n_joints))


CONTROLLERS = ("pid_nftsm", "wang_nftsm", "van_pid_nftsm", "tde_pd", "pid")
