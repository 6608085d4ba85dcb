"""The lockstep study runner and `cdr-rt compare`."""

import json

import numpy as np
import pytest

import cdr_rt.study.figures as F
from cdr_rt.cli import main
from cdr_rt.config import load_run, to_plain
from cdr_rt.study.compare import PAPER_CONTROLLERS, plan_case
from cdr_rt.study.runner import simulate, with_overrides

from helpers import CONFIGS, with_controller


@pytest.fixture(scope="module")
def case1_metrics():
    """The paper's study: its robot with the ideal sensor (runs/study_case1.yaml; the shipped robots
    carry a 17-bit encoder, on which the study's unfiltered laws are not meant to run)."""
    study = load_run(CONFIGS / "runs" / "study_case1.yaml")
    assert study.robot.plant.sensor.bits is None
    return {name: simulate(with_controller(study, name), record=False).metrics[0]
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


def test_a_run_that_stops_on_divergence_records_nothing_after_it(run_cfg):
    """The series end where the run did: the steps after the cut hold NaN, never leftover memory
    (two identical runs record identical series)."""
    run = short(run_cfg, **{"controller.gains.mbar": 5.0})
    a, b = simulate(run), simulate(run)
    assert a.metrics[0]["diverged"]
    q = a.series["q"][:, 0]
    cut = int(np.argmax(np.isnan(q[:, 0])))
    assert 0 < cut < len(q) and np.isnan(q[cut:]).all() and np.isfinite(q[:cut]).all()
    for key in a.series:
        np.testing.assert_array_equal(a.series[key], b.series[key], err_msg=key)


def test_compare_json_and_figures(tmp_path, capsys):
    out = tmp_path / "fig"
    js = tmp_path / "m.json"
    case = tmp_path / "short.yaml"
    case.write_text((CONFIGS / "cases" / "case1.yaml").read_text().replace("duration: 20.0", "duration: 1.5"))
    assert main(["compare", str(case), "--controllers", "pid_nftsm,van_pid_nftsm", "--out", str(out),
                 "--json", str(js), "--format", "svg"]) == 0
    text = capsys.readouterr().out
    assert "substitute rigid part" in text and "pid_nftsm" in text and "van_pid_nftsm" in text
    data = json.loads(js.read_text())
    for name in ("pid_nftsm", "van_pid_nftsm"):
        for key in ("rms_deg", "max_deg", "rms_deg_after_1s", "max_deg_after_1s", "tau_max", "gain_final",
                    "gain_max"):
            assert key in data[name]
        assert len(data[name]["rms_deg"]) == 2
    for fig in ("short.svg", "short_gains.svg"):
        text = (out / fig).read_text()
        assert text.startswith("<?xml") and "<svg" in text and len(text) > 10_000
        assert ">proposed<" in text and "van_pid_nftsm" not in text       # the paper's names, as text


# ------------------------------------------------------------------ figures a paper can use

@pytest.fixture(scope="module")
def short_results(tmp_path_factory):
    case = tmp_path_factory.mktemp("case") / "short.yaml"
    case.write_text((CONFIGS / "cases" / "case1.yaml").read_text().replace("duration: 20.0", "duration: 1.5"))
    planned = plan_case(case, PAPER_CONTROLLERS)
    return case, planned, [(n, v, simulate(r)) for n, v, r in planned]


def _capture(monkeypatch):
    """The figures the study functions save, as matplotlib objects (no file written)."""

    figs = []
    monkeypatch.setattr(F, "save", lambda fig, path: figs.append(fig) or path)
    return figs


def test_figures_save_as_png_pdf_svg_reproducibly(tmp_path):
    with F.figure(1, 1, 2.0) as (fig, ax):
        ax[0, 0].plot([0, 1], [0, 1], label="proposed")
        ax[0, 0].set_ylabel(r"$\hat{k}_3$")
        ax[0, 0].set_xlabel("t [s]")
        paths = {fmt: F.save(fig, tmp_path / f"a.{fmt}") for fmt in ("png", "pdf", "svg")}
        again = F.save(fig, tmp_path / "b.pdf")
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert paths["pdf"].read_bytes()[:5] == b"%PDF-" and paths["pdf"].read_bytes() == again.read_bytes()
    svg = paths["svg"].read_text()
    assert "<svg" in svg and ">t [s]<" in svg          # text stays text: editable, searchable, sharp


def test_proposed_on_top_gains_on_their_own_axes(monkeypatch, short_results):
    _, planned, results = short_results
    figs = _capture(monkeypatch)
    base = [(n, r) for n, v, r in results]
    F.study_figure("short", base, "x.png")
    F.gains_figure("short", base, "x.png", {n: to_plain(r.controller.gains) for n, _, r in planned})
    study, gains = figs
    for ax in study.axes:
        lines = [ln for ln in ax.get_lines() if ln.get_label() in F.NAMES.values()]
        assert lines[-1].get_label() == "proposed" and lines[-1].get_zorder() == max(ln.get_zorder() for ln in lines)
        assert ax.get_ylabel(), ax.get_title(loc="left")           # every panel says what and in which unit
    assert len(study.legends) == 1 and not any(ax.get_legend() for ax in study.axes)   # one shared legend
    assert [t.get_text() for t in study.legends[0].get_texts()] == [
        "proposed", "PID-NFTSM (M. Van)", "TDE-NFTSM (Y. Wang)", "reference"]               # the paper's names
    torque = [ax for ax in study.axes if "control torque" in ax.get_title(loc="left")]
    assert torque and all(any("off scale for t < 0.5 s" in tx.get_text() for tx in ax.texts) for ax in torque)
    k3 = [ax for ax in gains.axes if any(ln.get_label() == "proposed" for ln in ax.get_lines())]
    k4 = [ax for ax in gains.axes if any(ln.get_label() == "PID-NFTSM (M. Van)" for ln in ax.get_lines())]
    assert k3 and k4 and not set(k3) & set(k4)              # k3hat (1-20) never shares an axis with k4hat
    assert all(ax.get_ylim()[1] <= 25 for ax in k3)
    assert not study.get_suptitle() and not gains.get_suptitle()


def test_transient_scaling_says_what_is_off_scale():
    plt = F.pyplot()
    fig, ax = plt.subplots()
    t = np.linspace(0, 5, 5001)
    y = np.sin(t)
    y[:3] = -750.0
    F.scale_after_transient(ax, t, [y], "N m")
    lo, hi = ax.get_ylim()
    assert -1.5 < lo < -0.9 and 0.9 < hi < 1.5
    assert [tx.get_text() for tx in ax.texts] == ["off scale for t < 0.5 s: min -750 N m"]
    ax2 = fig.add_subplot(2, 1, 2)
    F.scale_after_transient(ax2, t, [np.sin(t)], "N m")        # nothing to hide: the full range, no note
    assert not ax2.texts
    plt.close(fig)
