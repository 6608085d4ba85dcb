"""The lockstep study runner and `cdr-rt compare`."""

import json

import numpy as np
import pytest

from cdr_rt.cli import main
from cdr_rt.study import simulate, with_overrides

from conftest import CONFIGS, with_controller


@pytest.fixture(scope="module")
def case1_metrics(run_cfg):
    return {name: simulate(with_controller(run_cfg, name), record=False).metrics[0]
            for name in ("pid_nftsm", "wang_nftsm", "van_pid_nftsm")}


def test_proposed_beats_both_comparisons_after_1s(case1_metrics):
    """Regression check against measured numbers (see the issue note), with a 2x margin.

    Measured (ideal sensor, substitute rigid part), RMS after 1 s, joint 1/2 [deg]:
    pid_nftsm 0.0056/0.0055, wang_nftsm 0.0585/0.0288, van_pid_nftsm 0.0512/0.0161.
    """
    p = np.array(case1_metrics["pid_nftsm"]["rms_deg_after_1s"])
    for other in ("wang_nftsm", "van_pid_nftsm"):
        o = np.array(case1_metrics[other]["rms_deg_after_1s"])
        assert np.all(2 * p < o), (other, p, o)
    for m in case1_metrics.values():
        assert not m["diverged"]


def test_adaptive_gains_behave_as_the_paper_says(case1_metrics):
    k3 = case1_metrics["pid_nftsm"]
    assert all(1.0 <= g <= 20.0 for g in k3["gain_max"] + k3["gain_final"])
    assert max(k3["gain_max"]) > min(k3["gain_final"])     # rose, then fell back
    van = case1_metrics["van_pid_nftsm"]
    assert all(gf == gm for gf, gm in zip(van["gain_final"], van["gain_max"]))  # only grows


def short(run, **over):
    return with_overrides(run, {"case.duration": 2.0, **over})


def test_batched_study_equals_single_runs(run_cfg):
    runs = [short(run_cfg, **{"controller.gains.kp": kp, "robot.plant.cable.stiffness": k})
            for kp, k in ((60.0, 1.5e4), (80.0, 2e4), (100.0, 2.5e4))]
    batch = simulate(runs, record=True)
    for i, r in enumerate(runs):
        single = simulate(r, record=True)
        assert single.metrics[0] == batch.metrics[i]
        np.testing.assert_array_equal(single.series["tau"][:, 0], batch.series["tau"][:, i])


def test_deterministic_for_a_seed(run_cfg):
    noisy = short(run_cfg, **{"robot.plant.sensor.noise_std": 1e-5, "robot.plant.sensor.bits": 17})
    a = simulate(noisy, record=False, seeds=[7]).metrics[0]
    b = simulate(noisy, record=False, seeds=[7]).metrics[0]
    c = simulate(noisy, record=False, seeds=[8]).metrics[0]
    assert a == b
    assert a["rms_deg"] != c["rms_deg"]


def test_noise_of_a_row_does_not_depend_on_its_batch(run_cfg):
    noisy = short(run_cfg, **{"robot.plant.sensor.noise_std": 1e-5})
    alone = simulate(noisy, record=False, seeds=[3]).metrics[0]
    batch = simulate([noisy, noisy], record=False, seeds=[5, 3]).metrics
    assert batch[1] == alone and batch[0] != alone


def test_divergence_is_detected_not_propagated(run_cfg):
    runs = [short(run_cfg), short(run_cfg, **{"controller.gains.mbar": 5.0})]
    res = simulate(runs, record=False)
    assert res.metrics[1]["diverged"] and not res.metrics[0]["diverged"]
    assert res.metrics[0] == simulate(runs[0], record=False).metrics[0]


def test_compare_json_and_figures(tmp_path, capsys):
    out = tmp_path / "fig"
    js = tmp_path / "m.json"
    case = tmp_path / "short.yaml"
    case.write_text((CONFIGS / "cases" / "case1.yaml").read_text().replace("duration: 20.0", "duration: 1.5"))
    assert main(["compare", str(case), "--controllers", "pid_nftsm,van_pid_nftsm", "--out", str(out),
                 "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "substitute rigid part" in text and "pid_nftsm" in text and "van_pid_nftsm" in text
    data = json.loads(js.read_text())
    for name in ("pid_nftsm", "van_pid_nftsm"):
        for key in ("rms_deg", "max_deg", "rms_deg_after_1s", "max_deg_after_1s", "tau_max", "gain_final",
                    "gain_max"):
            assert key in data[name]
        assert len(data[name]["rms_deg"]) == 2
    assert (out / "short.png").stat().st_size > 10_000
