"""Controllers by name: every file says what it is for, the catalog finds the shipped and the user's,
a swap by name refuses a study controller on the running robot unless forced, and scalar gains fit
any robot (lockstep)."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest

from cdr_rt.config import load_run, load_section
from cdr_rt.estimation import FilterConfig
from cdr_rt.service import catalog
from cdr_rt.service.daemon import Daemon

from helpers import CONFIGS, started

SHIPPED = sorted((CONFIGS / "controllers").glob("*.yaml"))
GENERIC = CONFIGS / "controllers" / "pid_nftsm_generic.yaml"
TDE_LAWS = ("pid_nftsm", "wang_nftsm", "van_pid_nftsm", "tde_pd")


def test_every_shipped_controller_says_what_it_is_for_on_its_first_line():
    for p in SHIPPED:
        first = p.read_text().splitlines()[0]
        assert first in ("purpose: robot", "purpose: study"), p
        cfg = load_section("controller", p)
        # a TDE law on the robot carries the estimation a real encoder and clock need, not the
        # ideal sensor's plain differences
        est = cfg.estimation
        if cfg.purpose == "robot" and cfg.type in TDE_LAWS:
            assert est.method != "filters" or FilterConfig() not in (est.velocity_filter,) or \
                est.nhat_filter != FilterConfig(), p


def test_a_purpose_other_than_robot_or_study_is_an_error_at_its_line(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("type: pid\npurpose: robots\ngains: {kp: 1.0, ki: 1.0}\n")
    with pytest.raises(Exception) as exc:
        load_section("controller", bad, 2)
    assert f"{bad}:2: purpose: unknown purpose 'robots'" in str(exc.value) and "did you mean 'robot'" in str(exc.value)


def test_the_catalog_lists_shipped_and_user_files_and_a_user_file_shadows(tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "tde_pd_robot.yaml").write_text("purpose: robot\n# my own gains\ntype: tde_pd\n"
                                            "gains: {kp: 300.0, kd: 30.0, mbar: 0.1}\n")
    (user / "notes.yaml").write_text("x: 1\n")                   # not a controller file: not listed
    (user / "broken.yaml").write_text("type: pid\ngains: {kp: [1.0, 2.0, 3.0]}\n")
    env = {catalog.ENV: str(user), "XDG_CONFIG_HOME": str(tmp_path / "nothing"), "HOME": str(tmp_path)}
    entries = catalog.catalog(n_joints=2, env=env)
    by = {(e.name, e.source): e for e in entries}
    assert ("notes", "user") not in by
    mine, shipped = by[("tde_pd_robot", "user")], by[("tde_pd_robot", "shipped")]
    assert mine.shadowed_by is None and shipped.shadowed_by == mine.path and mine.joints is None
    assert mine.description == "my own gains" and mine.purpose == "robot"
    assert "expected one value per joint (2), got 3" in by[("broken", "user")].problem
    assert by[("broken", "user")].purpose is None               # unstated
    assert catalog.resolve("tde_pd_robot", entries).path == mine.path
    assert by[("pid_nftsm", "shipped")].purpose == "study" and by[("pid_nftsm", "shipped")].joints == 2
    assert catalog.robot_form("pid_nftsm", entries) == "pid_nftsm_robot"
    with pytest.raises(LookupError, match="did you mean pid_nftsm_robot"):
        catalog.resolve("pid_nftsm_robt", entries)


def test_scalar_gains_fit_any_robot_and_the_shipped_lists_stay_valid():
    for n in (1, 3, 4, 12):
        cfg = load_section("controller", GENERIC, n)
        assert all(len(v) == n for v in vars(cfg.gains).values() if isinstance(v, tuple))
    run = load_run(CONFIGS / "runs" / "default.yaml")                         # 2-lists, 2 joints
    assert run.controller.gains.mbar == (0.15, 0.09)
    entries = {e.name: e for e in catalog.catalog(n_joints=3, env={"HOME": "/nonexistent"})}
    assert entries["pid_nftsm_generic"].problem is None and entries["pid_nftsm_generic"].joints is None
    assert "expected one value per joint (3), got 2" in entries["pid_nftsm_robot"].problem


def test_the_template_robot_runs_the_generic_controller_without_a_case(tmp_path):
    run = tmp_path / "run.yaml"
    run.write_text(f"robot: {CONFIGS / 'robots' / 'template_socketcan.yaml'}\ncontroller: {GENERIC}\n")
    cfg = load_run(run)
    assert cfg.n_joints == 4 and cfg.case.reference.type == "hold_measured"
    assert cfg.controller.purpose == "robot" and len(cfg.controller.gains.mbar) == 4


def test_the_generic_controller_holds_a_robot_it_was_not_written_for(launched):
    """Usable, not only valid: on the simulated paper robot (lockstep, no case) it holds the measured
    pose without a fault."""
    L = started(launched, controller=str(GENERIC), case={"name": "hold", "reference": {"type": "hold_measured"}})
    for _ in range(1500):
        L.loop.cycle()
    assert L.loop.safety.fault is None and L.loop.controller_cfg.purpose == "robot"
    tr = L.loop.tracking()          # (weaker than the robot's own pid_nftsm_robot: a smaller Mbar)
    assert max(tr["max_deg_after_1s"]) < 0.5 and max(tr["max_deg"]) < 5.0, tr


def _swap_in_a_thread(d: Daemon, L, **kw) -> dict:
    """Daemon.swap waits for the control thread's cycle boundary: run cycles until it answers."""
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(d.swap(None, **kw)))
    t.start()
    while t.is_alive():
        L.loop.cycle()
    t.join()
    return out


def test_a_swap_by_name_refuses_a_study_controller_unless_forced(launched, caplog, monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))          # no user folder of the machine's
    monkeypatch.delenv(catalog.ENV, raising=False)
    caplog.set_level(logging.ERROR, logger="cdr_rt")      # another test in this worker may have silenced it
    L = started(launched)
    for _ in range(100):
        L.loop.cycle()
    d = Daemon(None, L.loop.run_cfg, console=False)
    d.loop = L.loop
    before = L.loop.swaps
    r = d.swap(None, name="pid_nftsm")
    assert r["ok"] is False and "study controller" in r["error"] and "pid_nftsm_robot" in r["error"]
    assert "--force" in r["error"] and L.loop.swaps == before
    assert sum("refused" in m for m in caplog.messages) == 1          # one line, not two
    r = d.swap(None, name="pid_nftsm_robo")
    assert r["ok"] is False and "did you mean pid_nftsm_robot" in r["error"]
    r = _swap_in_a_thread(d, L, name="tde_pd_robot")
    assert r["ok"] and r["controller"] == "tde_pd" and r["purpose"] == "robot"
    assert d.controller_file and d.controller_file.endswith("tde_pd_robot.yaml")
    listed = d.controllers()
    assert listed["running"]["file"] == d.controller_file and listed["joints"] == ["shoulder", "elbow"]
    r = _swap_in_a_thread(d, L, name="tde_pd", force=True)
    assert r["ok"] and r["forced"] is True and L.loop.controller_cfg.purpose == "study"
    assert np.isfinite(L.loop.status()["tau"]).all()
