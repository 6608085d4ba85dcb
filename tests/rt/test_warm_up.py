"""Nothing compiles once the loop runs: numba compiling (or loading from its cache) in a control cycle
holds the GIL for 0.1-1.5 s, longer than the drives' 100 ms command deadline (the CI soak tripped the
CiA 402 RPDO timer this way on a fresh clone). Run in a fresh process, so no earlier test has
compiled the kernels for us."""

import json
import subprocess
import sys

import pytest

from helpers import ROOT

pytest.importorskip("numba")

SCRIPT = r"""
import gc, json, sys
from numba.core.dispatcher import Dispatcher
sys.path.insert(0, "tests")
from helpers import lockstep_run
from cdr_rt.service.launch import launch

def overloads():
    return {f"{d.py_func.__module__}.{d.py_func.__qualname__}": len(d.overloads)
            for d in gc.get_objects() if isinstance(d, Dispatcher)}

timing = {"kind": "random", "seed": 3, "late_fraction": 0.05, "late_ms": [1.0, 3.0], "stall_fraction": 0.003,
          "stall_ms": [5.0, 30.0], "compute_ms": [0.15, 0.4]}
L = launch(lockstep_run(sys.argv[1], **{"loop.timing": timing}))
before = overloads()
L.loop.start()
L.loop.run(duration=3.0)
after = overloads()
L.loop.stop()
L.close()
print(json.dumps({"new": {k: v - before.get(k, 0) for k, v in after.items() if v != before.get(k, 0)},
                  "fault": None if L.loop.safety.fault is None else str(L.loop.safety.fault)}))
"""


@pytest.mark.parametrize("protocol", ["cia402", "mit"])
def test_no_kernel_compiles_after_launch(protocol):
    proc = subprocess.run([sys.executable, "-c", SCRIPT, protocol], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["new"] == {}, f"compiled inside control cycles: {res['new']}"
