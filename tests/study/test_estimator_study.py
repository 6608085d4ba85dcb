"""`cdr-rt estimators`: the study's table, files and margin definition (a tiny run, not the real study)."""

import csv
import json

import pytest

from cdr_rt.study.estimator_compare import CANDIDATES, SENSORS, _row_run, base_run, largest_stable, main


def test_largest_stable_is_the_top_of_the_stable_run_from_below():
    assert largest_stable([0.1, 0.2, 0.3, 0.4], [True, True, False, True]) == 0.2
    assert largest_stable([0.3, 0.1, 0.2], [True, True, True]) == 0.3          # order of the grid does not matter
    assert largest_stable([0.1, 0.2], [False, True]) is None


def test_a_small_study_writes_its_table_csv_json_and_figure(tmp_path, capsys):
    out = tmp_path / "est"
    assert main(["--estimators", "differences,kalman+tau_j", "--sensors", "ideal,17", "--delays", "0",
                 "--margin-sensors", "17", "--grid=0:1", "--duration", "1.3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "kalman+tau_j" in text and "joint 17 bit" in text and "largest stable Mbar" in text
    res = json.loads((out / "estimators.json").read_text(), parse_constant=pytest.fail)   # strict JSON
    assert {(r["estimator"], r["sensor"]) for r in res["rows"]} == {
        ("differences", "ideal"), ("differences", "17"), ("kalman+tau_j", "ideal"), ("kalman+tau_j", "17")}
    ref = res["reference"]["rms_deg_after_1s"]
    row = next(r for r in res["rows"] if r["estimator"] == "differences" and r["sensor"] == "ideal")
    assert row["ratio"] == pytest.approx([1.0, 1.0])                 # the reference is that very run
    assert row["rms_deg_after_1s"] == pytest.approx(ref)
    m = next(m for m in res["margins"] if m["estimator"] == "kalman+tau_j")
    assert len(m["runs"]) == 2 * 2                                    # 2 joints x 2 grid values
    assert set(res["targets"]) == {"differences", "kalman+tau_j"}
    with open(out / "estimators.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and "largest_stable_mbar_j2" in rows[0]
    assert (out / "estimators.png").stat().st_size > 10_000


def test_unknown_names_are_refused_with_the_known_ones():
    with pytest.raises(SystemExit, match="unknown estimator kalmn; known: differences"):
        main(["--estimators", "kalmn"])
    with pytest.raises(SystemExit, match="unknown sensor 19"):
        main(["--sensors", "19"])


def test_every_candidate_and_sensor_is_a_valid_configuration():
    base = base_run()
    for c in CANDIDATES:
        for s in SENSORS:
            run = _row_run(base, c, s, 1, 1.0)
            est = run.controller.estimation
            assert est.torque_delay == 1 and est.tde_delay == 2 and run.robot.plant.sensor.delay_periods == 1
