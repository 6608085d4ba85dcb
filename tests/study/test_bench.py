"""`cdr-rt bench --quick` runs end to end and every row has a number (speed is not asserted here)."""

import json
import math

from cdr_rt.cli import main


def test_bench_quick_rows_all_have_numbers(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out), "--no-markdown"]) == 0
    data = json.loads(out.read_text())
    rows = data["rows"]
    groups = {r["group"] for r in rows}
    for g in ("controller update", "closed loop (study)", "sweep", "plant vs scipy", "CiA 402 cyclic", "protocol",
              "host cycle (lockstep)", "lockstep CAN loop", "real time (default run)", "wake latency 1 kHz", "bus load",
              "recording", "control socket"):
        assert g in groups
    for r in rows:
        assert isinstance(r["value"], float) and math.isfinite(r["value"]), r
    # how long it took is reported (data["meta"]["seconds"]), never asserted: this machine is shared
    assert data["meta"]["command"] == "cdr-rt bench --quick" and data["meta"]["seconds"] > 0
