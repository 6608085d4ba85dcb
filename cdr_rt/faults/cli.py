"""The table `cdr-rt faults` prints (cdr_rt.cli.tools parses its options): every scenario on each
protocol in lockstep, then the real-time rows; exit 1 on any FAIL."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from cdr_rt.faults.bus_vanish import run_bus_vanish
from cdr_rt.faults.host_death import run_host_death
from cdr_rt.faults.judges import judge, judge_host_death
from cdr_rt.faults.lockstep import run_scenario
from cdr_rt.faults.scenarios import SAFE, SAFE_DRIVE, SCENARIOS, Scenario
from cdr_rt.protocols import PROTOCOLS

HEAD = (f"{'scenario':<46} {'protocol':<8} {'expected':<31} {'observed':<40} {'cycles to safe':>15} "
        f"{'max|tau| after':>14} {'lost':>5}  result")


def _row(name, p, expected, observed, cyc, tau, lost, ok, detail) -> None:
    print(f"{name:<46} {p:<8} {expected:<31} {observed:<40} {cyc:>15} {tau:>14} {lost:>5}  "
          f"{'PASS' if ok else 'FAIL'} {detail}", flush=True)


def _cycles(sc: Scenario, r: dict) -> str:
    if r["fault"] is None:
        return "-"
    if sc.expected == SAFE_DRIVE:
        worst = [s_ for s_ in r["drive_safe_s"] if s_ is not None]
        return f"drives {1e3 * max(worst):.0f} ms" if worst else "drives never"
    return "-" if r["safe_cycle"] is None else str(r["safe_cycle"] - r["fault_cycle"])


def _lockstep_rows(chosen: list[Scenario], clean: dict, rows: list) -> int:
    failed = 0
    for sc in chosen:
        for p in sc.protocols:
            r = run_scenario(sc, p)
            observed, ok, detail = judge(sc, p, r, clean[p])
            failed += not ok
            _row(sc.name, p, sc.expect(p), observed, _cycles(sc, r), f"{r['tau_after']:.1f}", r["frames_lost"], ok,
                 detail)
            rows.append({"scenario": sc.name, "kind": sc.kind, "protocol": p, "expected": sc.expect(p),
                         "observed": observed, "pass": ok, "detail": detail, **r})
    return failed


def _bus_vanish_row(p: str, rows: list) -> int:
    try:
        r = run_bus_vanish(p)
    except (RuntimeError, TimeoutError, OSError) as exc:
        r = {"fault": None, "error": f"{type(exc).__name__}: {exc}"}
    resumed = bool(r.get("running_after_reset")) and r.get("fault_after_reset") is None
    ok = (r["fault"] in ("bus_error", "stale_feedback") and r.get("safe_cycle") is not None
          and r["safe_cycle"] - r["fault_cycle"] <= 2 and bool(r.get("still_faulted_after_return")) and resumed)
    detail = ("no motion on return; the reset reconnects and resumes" if resumed else
              f"no motion on return; the reset did not resume: {r.get('error') or r.get('reset')}"
              + (f" / {r['fault_after_reset']}" if r.get("fault_after_reset") else ""))
    _row("bus vanishes and comes back (real time)", p, SAFE, f"safe state ({r['fault']})",
         str(r["safe_cycle"] - r["fault_cycle"]) if r.get("safe_cycle") is not None else "-", "-", "-", ok, detail)
    rows.append({"scenario": "bus vanishes and comes back", "kind": "bus_vanish", "protocol": p,
                 "expected": SAFE, "pass": ok, "detail": detail, **r})
    return int(not ok)


def _host_death_detail(what: str, r: dict, got: dict, ok: bool, bad: list[str]) -> str:
    ms = "/".join(f"{1e3 * s_:.0f}" for s_ in got.get("to_safe_s", [])) or "-"
    fresh = r.get("fresh_after_" + what) or {}
    jump = max(fresh.get("max_displacement_deg", [math.nan]))
    step = max(fresh.get("max_step_deg", [math.nan]))
    detail = (f"drives safe {ms} ms after the signal (timeouts "
              + "/".join("none" if t_ is None else f"{1e3 * t_:g}" for t_ in r.get("drive_timeouts_s", []))
              + f" ms); fresh daemon's first second: steps <= {step:.3f} deg/period, {jump:.2f} deg "
              f"from where it enabled")
    if got.get("moved_after_deg"):
        detail += f"; the joints moved up to {max(got['moved_after_deg']):.1f} deg after the signal"
    if what == "sigstop" and got:
        blips = got.get("reenabled") or []
        detail += (f"; after SIGCONT: {got.get('fault')}, no torque again" if not blips else
                   f"; after SIGCONT: {got.get('fault')}, one stale command for "
                   + "/".join("?" if b["for_s"] is None else f"{1e3 * b['for_s']:.1f} ms" for b in blips))
    if not ok:
        detail += "; " + "; ".join(bad)
    return detail


def _host_death_rows(p: str, rows: list) -> int:
    try:
        r = run_host_death(p)
        ok, bad = judge_host_death(r)
    except (RuntimeError, TimeoutError, OSError) as exc:
        r, ok, bad = {"error": f"{type(exc).__name__}: {exc}"}, False, [str(exc)]
    for what, name in (("sigstop", "daemon frozen (SIGSTOP), real time"),
                       ("sigkill", "daemon killed (SIGKILL), real time")):
        got = r.get(what) or {}
        ms = "/".join(f"{1e3 * s_:.0f}" for s_ in got.get("to_safe_s", [])) or "-"
        _row(name, p, SAFE_DRIVE, f"safe state ({got.get('fault', 'drive-side')})" if got else "not measured",
             f"drives {ms} ms" if got else "-", "-", "-", ok, _host_death_detail(what, r, got, ok, bad))
    rows.append({"scenario": "controller process dies (SIGSTOP, SIGKILL)", "kind": "host_death", "protocol": p,
                 "expected": SAFE_DRIVE, "pass": ok, "failed": bad, **r})
    return 2 * (not ok)


def main(json_path: str | None = None, only: list[str] | None = None) -> int:
    logging.getLogger("cdr_rt").setLevel(logging.CRITICAL)
    logging.getLogger("drivers").setLevel(logging.CRITICAL)
    rows: list[dict[str, Any]] = []
    chosen = [sc for sc in SCENARIOS if not only or sc.kind in only]
    clean = {p: run_scenario(None, p) for p in PROTOCOLS}
    print(HEAD)
    print("-" * len(HEAD))
    failed = _lockstep_rows(chosen, clean, rows)
    for p in PROTOCOLS if not only or "bus_vanish" in only else ():
        failed += _bus_vanish_row(p, rows)
    for p in PROTOCOLS if not only or "host_death" in only else ():
        failed += _host_death_rows(p, rows)
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1, default=str))
    n_rows = sum(2 if r_["kind"] == "host_death" else 1 for r_ in rows)
    print(f"{n_rows - failed}/{n_rows} scenarios passed (torque limit {next(iter(clean.values()))['limit']:g} N m; "
          f"'cycles to safe' counts from the cycle that detected the fault; 'drives N ms': the drives' own "
          f"timeouts, from the fault to their safe state)")
    return 1 if failed else 0
