"""Readable text for the daemon's replies: pure functions of the reply dicts.

The status object is `ControlLoop.status()` plus what `Daemon._refresh_status` adds (tracking,
ok) and, from the daemon, its identity (`daemon`: pid, run_file, robot, socket). Both grow, so
every field is optional here and unknown fields are ignored (`cdr-rt status --json` shows all).
"""

from __future__ import annotations

import math
from typing import Any


def _num(x: Any, fmt: str) -> str:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return "-"
    return format(int(round(x)) if fmt.endswith("d") else x, fmt)


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def identity(reply: dict, socket: str | None = None) -> str:
    """Which daemon answered: pid, robot, run file and socket, or that it did not say."""
    d = reply.get("daemon") if isinstance(reply, dict) else None
    where = f" on {socket}" if socket else ""
    if not isinstance(d, dict):
        return f"daemon identity not reported{where}"
    run_file = d.get("run_file") or "the built-in default run"
    return (f"daemon pid {d.get('pid', '?')}, robot {d.get('robot', '?')}, run file {run_file}, "
            f"socket {d.get('socket') or socket or '?'}")


def _fault(f: Any) -> str:
    if not f:
        return "none"
    if not isinstance(f, dict):
        return str(f)
    s = str(f.get("cause", "fault"))
    if f.get("joint"):
        s += f" on joint {f['joint']}"
    when = []
    if isinstance(f.get("time"), (int, float)):
        when.append(f"t = {_num(f['time'], '.3f')} s")
    if isinstance(f.get("cycle"), int):
        when.append(f"cycle {f['cycle']}")
    if when:
        s += f" at {', '.join(when)}"
    if f.get("detail"):
        s += f": {f['detail']}"
    return s


def _reference(r: Any) -> str:
    """What the loop tracks: the transition from where the robot stood, the case, a hold, setpoints."""
    if not isinstance(r, dict):
        return ""
    s = str(r.get("source", "?"))
    if r.get("joining"):
        frm, to = r.get("transition_from_deg"), r.get("transition_to_deg")
        s += (f", joining from {'/'.join(_num(x, '.2f') for x in frm or [])} deg to its start "
              f"{'/'.join(_num(x, '.2f') for x in to or [])} deg (joins in {_num(r.get('joins_in_s'), '.2f')} s)")
    elif _finite(r.get("motion_time_s")):
        s += f", at its t = {_num(r['motion_time_s'], '.2f')} s"
    if isinstance(r.get("hold_deg"), list):
        s += f" at {'/'.join(_num(x, '.2f') for x in r['hold_deg'])} deg"
    return s


def _black_box(bb: Any) -> str:
    """The newest fault's black box, in one line: worst wake, command gaps, oldest feedback, verdict
    (`cdr-rt status --black-box` prints every cycle)."""
    d = bb.get("digest") if isinstance(bb, dict) else None
    if not isinstance(d, dict):
        return ""
    gaps = ", ".join(f"{b} {_num(g, '.1f')} ms" for b, g in (d.get("command_gap_max_ms") or {}).items())
    ages = ", ".join(f"{j} {_num(a, '.1f')} ms" for j, a in (d.get("feedback_age_max_ms") or {}).items())
    s = (f"the {_num(bb.get('window_s'), '.2f')} s before it: longest wake delay "
         f"{_num(d.get('wake_delay_max_ms'), '.1f')} ms, longest gap between commands {gaps}, oldest feedback {ages}")
    verdict = _get(d, "evidence", "verdict")
    return s + (f"; {verdict}" if verdict else "")


def _row(label: str, values: Any, fmt: str, lw: int, width: int) -> str | None:
    if not isinstance(values, (list, tuple)) or not values:
        return None
    return f"  {label:<{lw}}" + "".join(f"{_num(v, fmt):>{width}}" for v in values)


def _ms(hist: Any, key: str) -> str:
    v = hist.get(key) if isinstance(hist, dict) else None
    return _num(v * 1e3, ".3f") + " ms" if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def format_status(st: dict, socket: str | None = None) -> str:
    """The status reply as a few aligned lines: daemon, state, fault, per-joint table, loop, buses."""
    lines = [identity(st, socket), "state:   " + _state_line(st), "fault:   " + _fault(st.get("fault"))]
    bb = _black_box(st.get("black_box"))
    if bb:
        lines.append("black box: " + bb)
    ref = _reference(st.get("reference"))
    if ref:
        lines.append("reference: " + ref)
    lines += _joint_table(st)
    lp = st.get("loop")
    if isinstance(lp, dict):
        lines += _loop_lines(lp)
    mon = _monitors(st.get("monitors"))
    if mon:
        lines.append("watch:   " + mon)
    lines += _bus_lines(st)
    return "\n".join(lines)


def _state_line(st: dict) -> str:
    """The state, the running controller (its file, purpose, gains set live), the time and the swaps."""
    head = [str(st.get("state", "?"))]
    if st.get("controller"):
        c = f"controller {st['controller']}"
        live = st.get("gains_set_live")
        src = [str(x) for x in (st.get("controller_file"), st.get("controller_purpose") and
                                f"purpose {st['controller_purpose']}",
                                isinstance(live, list) and live and f"gains set live: {', '.join(map(str, live))}")
               if x]
        head.append(c + (f" ({', '.join(src)})" if src else ""))
    if isinstance(st.get("time"), (int, float)):
        t = f"t = {_num(st['time'], '.2f')} s"
        if isinstance(st.get("cycle"), int):
            t += f" (cycle {st['cycle']})"
        head.append(t)
    if isinstance(st.get("swaps"), int):
        head.append(f"{st['swaps']} swap{'s' * (st['swaps'] != 1)}")
    return ", ".join(head)


def _joint_table(st: dict) -> list[str]:
    """One column per joint: tracking, position, error, torque, gain, safety counters (rows given only)."""
    tr: dict[str, Any] = st["tracking"] if isinstance(st.get("tracking"), dict) else {}
    per_joint: list[tuple[str, Any, str]] = [
        ("tracking error RMS [deg]", tr.get("rms_deg"), ".4f"),
        ("tracking error max [deg]", tr.get("max_deg"), ".4f"),
        ("  after 1 s: RMS [deg]", tr.get("rms_deg_after_1s"), ".4f"),
        ("  after 1 s: max [deg]", tr.get("max_deg_after_1s"), ".4f"),
        ("position [deg]", st.get("q_deg"), ".2f"),
        ("error now [deg]", st.get("e_deg"), ".4f"),
        ("torque [N m]", st.get("tau"), ".2f"),
        ("adaptive gain", st.get("gain"), ".2f"),
    ]
    sf: dict[str, Any] = st["safety"] if isinstance(st.get("safety"), dict) else {}
    per_joint += [("torque clamped [cycles]", sf.get("torque_clamped"), "d"),
                  ("torque rate-limited [cycles]", sf.get("torque_rate_limited"), "d"),
                  ("reference clamped [cycles]", sf.get("reference_clamped"), "d")]
    per_joint = [r for r in per_joint if isinstance(r[1], (list, tuple)) and r[1]]
    n = max((len(v) for _, v, _ in per_joint), default=0)
    if not n:
        return []
    lw = max(len(label) for label, _, _ in per_joint)
    given = st.get("joints")
    raw: list[Any] = given if isinstance(given, list) and len(given) == n else [f"joint {j + 1}" for j in range(n)]
    names = [str(x.get("name", "?")) if isinstance(x, dict) else str(x) for x in raw]
    w = max(11, *(len(x) + 2 for x in names))
    return [f"  {'':<{lw}}" + "".join(f"{x:>{w}}" for x in names)] + \
        [r for label, v, fmt in per_joint if (r := _row(label, v, fmt, lw, w)) is not None]


def _loop_lines(lp: dict) -> list[str]:
    """The loop's overruns and timing percentiles, and how it meets the drives' feedback."""
    lines, parts = [], []
    if "overruns" in lp:
        o = f"{lp['overruns']} overruns"
        extra = [f"longest streak {lp['max_overrun_streak']}"] if lp.get("max_overrun_streak") else []
        if lp.get("skipped_periods"):
            extra.append(f"{lp['skipped_periods']} periods skipped")
        parts.append(o + (f" ({', '.join(extra)})" if extra else ""))
    if isinstance(lp.get("wake_s"), dict):
        parts.append(f"wake-up late p99 {_ms(lp['wake_s'], 'p99')}, max {_ms(lp['wake_s'], 'max')}")
    if isinstance(lp.get("cycle_s"), dict):
        parts.append(f"cycle p99 {_ms(lp['cycle_s'], 'p99')}")
    if isinstance(lp.get("host_cycle_s"), dict):
        parts.append(f"host share p99 {_ms(lp['host_cycle_s'], 'p99')}")
    if parts:
        lines.append("loop:    " + "; ".join(parts))
    feedback = _feedback(lp)
    if feedback:
        lines.append("sync:    " + feedback)
    return lines


def _bus_lines(st: dict) -> list[str]:
    """Per bus: its frame counters and what its supervision saw."""
    buses = st.get("buses")
    lines: list[str] = []
    if not isinstance(buses, dict):
        return lines
    for name, b in buses.items():
        if isinstance(b, dict):
            counts = ", ".join(f"{k.replace('_', ' ')} {v}" + (FOREIGN if k == "foreign" else "")
                               for k, v in b.items())
            lines.append(f"bus {name}: {counts}")
            seen = _bus_supervision(st.get("monitors"), name)
            if seen:
                lines.append(f"  {seen}")
    return lines


FOREIGN = " (frames no driver of this robot owns: the SYNC, other nodes)"


def _feedback(lp: dict) -> str:
    """How the loop meets its drives' feedback: the SYNC mode and what the reader had to do."""
    parts = []
    if lp.get("sync") is not None:
        parts.append(str(lp["sync"]))
    for key, label in (("feedback_waits", "feedback waits"), ("feedback_wait_timeouts", "timed out"),
                       ("reads_past_next_sync", "reads past the next SYNC"),
                       ("sample_count_corrections", "sample-count corrections"),
                       ("extrapolated", "extrapolated"), ("reseeded", "reseeded")):
        if isinstance(lp.get(key), int) and not isinstance(lp.get(key), bool):
            parts.append(f"{label} {lp[key]}")
    return ", ".join(parts)


def _monitors(m: Any) -> str:
    """The supervisor's watches that are not per bus: host stalls, the loop's rate, a second master."""
    if not isinstance(m, dict):
        return ""
    parts = []
    hs = m.get("HostStall")
    if isinstance(hs, dict):
        parts.append(f"host stall worst {_num(_ms_of(hs.get('worst_wake_delay_s')), '.1f')} ms of "
                     f"{_num(_ms_of(hs.get('limit_s')), '.0f')} ms ({hs.get('tripped', 0)} trips)")
    lr = m.get("LoopRate")
    if isinstance(lr, dict) and _finite(lr.get("worst_fraction")):
        parts.append(f"loop rate worst {_num(lr['worst_fraction'] * 100, '.0f')} % of cycles run "
                     f"(limit {_num((lr.get('min_fraction') or 0) * 100, '.0f')} %)")
    sm = m.get("SecondMaster")
    if isinstance(sm, dict):
        parts.append(f"second master {sm.get('detected') or 'none'}")
    return "; ".join(parts)


def _ms_of(x: Any) -> Any:
    return x * 1e3 if _finite(x) else None


def _bus_supervision(monitors: Any, bus: str) -> str:
    """What the supervisor measures on one bus: the load it carries against its admission, and
    its error state (SocketCAN error frames, error-passive, bus-off)."""
    parts = []
    load = _get(monitors, "BusLoad", bus)
    if isinstance(load, dict):
        pct = {k: load[k] * 100 if _finite(load.get(k)) else None for k in ("load", "admitted_load")}
        parts.append(f"load {_num(pct['load'], '.1f')} % measured ({_num(load.get('frames_per_s'), '.0f')} "
                     f"frames/s), admitted {_num(pct['admitted_load'], '.1f')} %")
    err = _get(monitors, "BusErrors", bus)
    if isinstance(err, dict):
        parts.append(f"{err.get('state', '?')}, {err.get('error_frames', 0)} error frames, "
                     f"{err.get('bus_offs', 0)} bus-offs")
    return "; ".join(parts)
