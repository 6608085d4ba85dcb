"""The judges: a row's result against what its scenario expects (lockstep rows: `judge`; the real-time
host-death rows: `judge_host_death`). The bounds of the real-time rows are what a loaded machine's
stalls of either process need (docs/reliability.md)."""

from __future__ import annotations

from cdr_rt.faults.scenarios import RIDE, RIDE_ANY, SAFE, SAFE_DRIVE, Scenario

KILL_SLACK_S = 0.08     # kill -> safe state, beyond the drive-side timeout (the server may stamp the last frame late)
# A fresh daemon's first second: its largest joint step per period must stay below the case's own top speed
# (case 1: 31 deg/s, 0.031 deg per period) with margin, and the joint must not go anywhere (a rush to a
# stale target, a replayed command) beyond the sag of a controller taking the load off the brake.
STEP_DEG = 0.05
SAG_DEG = 2.0
BLIP_S = 0.01           # the one stale command a SIGSTOP mid-cycle lets out after SIGCONT, until the next cycle


def judge(sc: Scenario, protocol: str, r: dict, clean: dict) -> tuple[str, bool, str]:
    exp = sc.expect(protocol)
    if r["fault"] is None:
        observed = "ride through"
        worse = max(a / b - 1 for a, b in zip(r["rms_deg"], clean["rms_deg"], strict=True))
        ok_ride = worse <= 0.10
        detail = f"RMS {'+' if worse >= 0 else ''}{100 * worse:.1f} % vs clean"
    else:
        observed = f"safe state ({r['fault']})"
        ok_ride = False
        detail = ""
    cause_ok = r["fault"] is not None and (sc.causes is None or r["fault"] in sc.causes)
    safe_ok = (cause_ok and r["safe_cycle"] is not None
               and r["safe_cycle"] - r["fault_cycle"] <= 2 and not r["moved_after_safe"])
    torque_ok = r["tau_after"] <= r["limit"] + 0.2
    spy_ok = r.get("spy_bad", 0) == 0
    if not spy_ok:
        detail = (detail + "; " if detail else "") + f"{r['spy_bad']} bad torque frames sent"
    if exp == RIDE:
        ok = ok_ride
    elif exp == RIDE_ANY:
        ok = r["fault"] is None and torque_ok
    elif exp == SAFE:
        ok = safe_ok and torque_ok
    elif exp == SAFE_DRIVE:
        ok, why = _drives_safe(sc, r)
        ok = ok and cause_ok and r["safe_cycle"] is not None and r["safe_cycle"] - r["fault_cycle"] <= 2 and torque_ok
        detail = why
    else:   # an encoder spike: riding through (at any RMS) or stopping are both acceptable
        ok = (r["fault"] is None or safe_ok) and torque_ok
    if r["fault"] is not None and not cause_ok:
        detail = (detail + "; " if detail else "") + f"expected {' or '.join(sc.causes or ())}"
    return observed, ok and spy_ok, detail


def _drives_safe(sc: Scenario, r: dict) -> tuple[bool, str]:
    """Every drive in its safe state within its own timeout of the fault (the last frame of ours it
    heard came at the latest then; a babbling node's queue may hold one longer), none re-enabled
    before the explicit reset, and after it the loop running again."""
    T = 0.001
    slack = 2 * T + (sc.params.get("queue", 0.01) if sc.kind == "babble" else 0.0)
    late = []
    for s_, t_ in zip(r["drive_safe_s"], r["drive_timeouts_s"], strict=True):
        if s_ is None or t_ is None or s_ > t_ + slack:
            late.append((s_, t_))
    ok = not late and not r["reenabled_before_reset"]
    ms = "/".join("-" if s_ is None else f"{1e3 * s_:.0f}" for s_ in r["drive_safe_s"])
    why = f"drives safe {ms} ms after the fault (timeouts " + \
          "/".join("none" if t_ is None else f"{1e3 * t_:g}" for t_ in r["drive_timeouts_s"]) + " ms)"
    if r["reenabled_before_reset"]:
        why += "; a drive produced torque again before the reset"
    if sc.reset_at is not None:
        # what must hold: nothing moves before the explicit reset, and the bus being back by then,
        # the reset brings every drive back and the loop runs on without a fault
        if r.get("running_after_reset") and r.get("fault_after_reset") is None:
            why += "; no motion until the reset, which resumes"
        else:
            why += f"; no motion until the reset, which did not resume: {r.get('reset')}" + (
                f" / {r['fault_after_reset']}" if r.get("fault_after_reset") else "")
            ok = False
    return ok, why


def judge_host_death(r: dict) -> tuple[bool, list[str]]:
    """(pass, what failed): the drives' safe state within their timeouts of the signal, a latched
    fault and no torque after SIGCONT, fresh daemons without a jump, no bad torque frame."""
    T = 0.001
    bad = []
    for what in ("sigstop", "sigkill"):
        got = r.get(what)
        if got is None:
            bad.append(f"{what}: not measured")
            continue
        rows = zip(got["to_safe_s"], got["since_last_rx_s"], r["drive_timeouts_s"], strict=True)
        for j, (s_, rx, to) in enumerate(rows):
            if to is None:
                bad.append(f"{what}: joint {j} has no drive-side timeout")
            elif s_ > to + KILL_SLACK_S or rx > to + 2 * T:
                bad.append(f"{what}: joint {j} safe {1e3 * s_:.0f} ms after the signal, {1e3 * rx:.0f} ms after "
                           f"its last frame (timeout {1e3 * to:g} ms)")
    stop = r.get("sigstop", {})
    if "sigstop" in r and not stop.get("fault"):
        bad.append("SIGCONT: no fault latched")
    # A SIGSTOP that lands between a cycle's wake and its write lets that one command out after SIGCONT
    # (an MIT motor applies it); the next cycle latches host_stall and disables. That is one period of
    # the torque computed before the freeze, not motion resumed; more is (docs/reliability.md).
    for e in stop.get("reenabled", []):
        if e["for_s"] is None or e["for_s"] > BLIP_S:
            bad.append(f"SIGCONT: joint {e['joint']} produced torque again {1e3 * e['after_s']:.0f} ms after it"
                       + ("" if e["for_s"] is None else f", for {1e3 * e['for_s']:.0f} ms"))
    for what in ("fresh_after_sigstop", "fresh_after_sigkill"):
        got = r.get(what)
        if got is None:
            bad.append(f"{what}: not measured")
        elif max(got["max_step_deg"]) > STEP_DEG or max(got["max_displacement_deg"]) > SAG_DEG:
            bad.append(f"{what}: a jump in the first second: steps up to {max(got['max_step_deg']):.3f} deg per "
                       f"period, {max(got['max_displacement_deg']):.2f} deg from where it enabled")
    if r.get("spy_bad"):
        bad.append(f"{r['spy_bad']} torque frames non-finite or over the limit: {r['spy_bad_frames']}")
    return not bad, bad


