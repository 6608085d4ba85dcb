"""Sweeps, robustness and tuning: pure trials, identical results wherever they ran."""

import concurrent.futures as cf

import pytest

from cdr_rt.cli import main
from cdr_rt.config import load_run, load_section
from cdr_rt.study import sweep as S
from cdr_rt.study.runner import simulate, with_overrides

from helpers import CONFIGS

BASE = CONFIGS / "runs" / "study_case1.yaml"


def short(seconds=1.5, **ov):
    return with_overrides(load_run(BASE), {"case.duration": seconds, **ov})


def test_param_parsing_and_grid():
    p = S.Param.parse("controller.gains.kp=40:120:3")
    assert p.values() == [40, 80, 120] and p.integer
    q = S.Param.parse("robot.plant.cable.stiffness=1e4:3e4:2")
    assert q.values() == [1e4, 3e4] and not q.integer
    assert len(S.grid([p, q])) == 6
    with pytest.raises(ValueError, match="NAME=LO:HI:N"):
        S.Param.parse("controller.gains.kp=40-120")


def test_trial_is_a_pure_function_of_config_and_seed():
    base = short(**{"robot.plant.sensor.noise_std": 1e-5})
    plain = S.plain_run(base)
    trials = [({"controller.gains.kp": 60.0}, 11), ({"controller.gains.kp": 90.0}, 12), ({}, 13)]
    a = S.run_trials(plain, trials)
    b = S.run_trials(plain, trials)
    alone = S.run_trials(plain, trials[1:2])
    assert a == b and a[1] == alone[0]
    c = S.run_trials(plain, [(trials[1][0], 99)])
    assert c[0] != a[1]          # the seed matters (sensor noise)


def test_invalid_trial_is_reported_not_run():
    out = S.run_trials(S.plain_run(short()), [({"controller.gains.rho1": 3.0}, 0)])
    assert out[0]["diverged"] and "gains.rho1" in out[0]["error"]


def test_local_pool_and_dask_cluster_give_identical_results():
    distributed = pytest.importorskip("distributed")
    base = short(**{"robot.plant.sensor.noise_std": 1e-5})
    overrides = S.grid([S.Param.parse("controller.gains.kp=50:110:3"),
                        S.Param.parse("robot.plant.cable.stiffness=1.5e4:2.5e4:2")])
    seeds = S.trial_seeds(7, len(overrides))
    with cf.ProcessPoolExecutor(max_workers=2) as ex:
        local = S.execute(base, overrides, seeds, ex, batch=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        ex = client.get_executor(pure=False)
        remote = S.execute(base, overrides, seeds, ex, batch=3)      # other batching too
    assert local == remote
    assert all(not m["diverged"] for m in local)


def test_sweep_cli_writes_table_and_plot(tmp_path, capsys):
    run = tmp_path / "run.yaml"
    run.write_text(BASE.read_text().replace("../", str(CONFIGS) + "/").replace(
        "case: " + str(CONFIGS) + "/cases/case1.yaml", "case:\n  name: short\n  duration: 1.5\n"))
    assert main(["sweep", str(run), "--param", "controller.gains.kp=40:120:3", "--out", str(tmp_path / "o"),
                 "--workers", "1", "--batch", "2"]) == 0
    text = (tmp_path / "o" / "sweep.csv").read_text().splitlines()
    assert len(text) == 4 and text[0].startswith("trial,seed,controller.gains.kp,score_deg")
    assert (tmp_path / "o" / "sweep.png").stat().st_size > 5000
    assert "simulated s per wall s" in capsys.readouterr().out


def test_robustness_cli(tmp_path, capsys):
    run = tmp_path / "run.yaml"
    run.write_text(BASE.read_text().replace("../", str(CONFIGS) + "/").replace(
        "case: " + str(CONFIGS) + "/cases/case1.yaml", "case:\n  name: short\n  duration: 1.5\n"))
    assert main(["robustness", str(run), "--trials", "6", "--controllers", "pid_nftsm,van_pid_nftsm",
                 "--out", str(tmp_path / "r"), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "pid_nftsm" in out and "failure rate" in out
    assert (tmp_path / "r" / "robustness.png").exists()


def test_tune_is_no_worse_than_the_paper_and_loads(tmp_path, capsys):
    out = tmp_path / "tuned.yaml"
    with cf.ThreadPoolExecutor(max_workers=1) as ex:      # same pure function, no process start-up
        base = short(3.0)
        tuned, history = S.tune(base, ex, log=lambda s: None)
    S.write_tuned(out, tuned.controller)
    assert main(["check", str(out)]) == 0                  # `cdr-rt check` accepts it
    cfg = load_section("controller", out, 2)                # `cdr-rt swap` loads it the same way
    assert cfg.purpose == (tuned.controller.purpose or "study")   # the catalog says what it is for
    paper = simulate(base, record=False).metrics[0]
    mine = simulate(with_overrides(base, {"controller.gains": S.to_plain(cfg.gains)}), record=False).metrics[0]
    assert S.score(mine) <= S.score(paper) * (1 + 1e-9)
    assert history[0][2] == pytest.approx(S.score(paper))


def test_sweep_refuses_unknown_keys_up_front_and_counts_invalid_trials(tmp_path, capsys):
    run = tmp_path / "run.yaml"
    run.write_text(BASE.read_text().replace("../", str(CONFIGS) + "/").replace(
        "case: " + str(CONFIGS) + "/cases/case1.yaml", "case:\n  name: short\n  duration: 1.0\n"))
    with pytest.raises(S.SweepError, match=r"no such configuration key \(did you mean controller.gains.kp\?\)"):
        S.check_params(load_run(run), [S.Param.parse("kp=40:80:2")])
    with pytest.raises(S.SweepError, match="no value in the range is valid"):
        S.check_params(load_run(run), [S.Param.parse("controller.gains.rho1=1.5:2.5:3")])
    # rho1 must be in (0.5, 1): 0.3 is refused by the schema, 0.9 runs; the sweep goes on and says so
    assert main(["sweep", str(run), "--param", "controller.gains.rho1=0.3:0.9:2", "--out", str(tmp_path / "o"),
                 "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "0 diverged, 1 invalid configurations" in out and "rho1" in out.splitlines()[1]
