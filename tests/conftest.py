import os

import pytest
from hypothesis import settings

from cdr_rt.config import load_run
from cdr_rt.service.launch import launch

from helpers import CONFIGS, lockstep_run

# CI replays a fixed set of examples (derandomized: seeded from each test, no example database),
# so a submission can never fail on a random example someone else's run happened to draw.
# `make fuzz` searches widely with fresh randomness; what it finds becomes an @example.
settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True)
settings.register_profile("fuzz", derandomize=False, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_collection_modifyitems(items):
    for item in items:
        if getattr(getattr(item, "function", None), "is_hypothesis_test", False):
            item.add_marker(pytest.mark.property)


@pytest.fixture(scope="session")
def run_cfg():
    return load_run(CONFIGS / "runs" / "default.yaml")


@pytest.fixture
def launched(request):
    """launched(protocol, **overrides) -> Launched, closed after the test."""
    made = []

    def make(protocol="cia402", **overrides):
        L = launch(lockstep_run(protocol, **overrides))
        made.append(L)
        return L

    yield make
    for L in made:
        try:
            L.loop.stop()
        finally:
            L.close()
