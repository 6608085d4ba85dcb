"""Clients that command the running robot: `cdr-rt move JOINT=DEG ...`, `cdr-rt follow FILE`."""

from __future__ import annotations

import argparse
import json
import math
import time

from cdr_rt.cli.common import CliError, add_command, input_file, positive
from cdr_rt.cli.service import _ask
from cdr_rt.cli.status import identity
from cdr_rt.reference.setpoints import load_trajectory


def parse_targets(items: list[str], option: str = "JOINT=DEG") -> dict[str, float]:
    """['shoulder=30', 'elbow=-20'] -> {'shoulder': 30.0, 'elbow': -20.0}; the daemon checks the names."""
    out: dict[str, float] = {}
    for item in items:
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq or not name:
            raise CliError(f"{item!r}: expected {option}, e.g. shoulder=30 (a joint's name or index, degrees)")
        try:
            v = float(value)
        except ValueError:
            raise CliError(f"{item!r}: {value!r} is not a number of degrees") from None
        if not math.isfinite(v):
            raise CliError(f"{item!r}: expected a finite number of degrees")
        if name in out:
            raise CliError(f"{item!r}: joint {name!r} given twice")
        out[name] = v
    return out


def _print(args: argparse.Namespace, reply: dict, sock: str, what: str) -> None:
    if args.json:
        print(json.dumps(reply, indent=1))
    else:
        print(identity(reply, sock))
    if not reply.get("ok"):
        raise CliError(f"{what} refused by the daemon: {reply.get('error', 'no reason given')}", 1)


def _poll(args: argparse.Namespace, doing: str, reached, timed_out: str) -> None:
    """Poll the daemon's status every 0.1 s until `reached(status)` returns the line to print; a fault
    ends the wait, and so does --wait's deadline."""
    deadline = time.monotonic() + args.wait
    while True:
        st, _ = _ask(args, {"cmd": "status"})
        if st.get("fault"):
            raise CliError(f"the robot faulted while {doing}: {st['fault'].get('cause')}", 1)
        line = reached(st)
        if line:
            if not args.json:
                print(line)
            return
        if time.monotonic() > deadline:
            raise CliError(timed_out, 1)
        time.sleep(0.1)


def _wait(args: argparse.Namespace, reply: dict) -> None:
    """Wait until every joint moved is within --tolerance of its target."""
    index = {n: i for i, n in enumerate(reply.get("joints") or [])}
    targets = {index[n]: v for n, v in (reply.get("target_deg") or {}).items() if n in index}

    def reached(st: dict) -> str | None:
        q = st.get("q_deg")
        if isinstance(q, list) and targets:
            err = max(abs(q[i] - v) for i, v in targets.items())
            if err <= args.tolerance:
                return f"reached: within {err:.3f} deg of the target"
        return None

    _poll(args, "moving", reached, f"not within {args.tolerance} deg of the target after {args.wait} s")


def move(args: argparse.Namespace) -> int:
    targets = parse_targets(args.targets)
    msg: dict = {"cmd": "setpoint", "q_deg": targets}
    if args.velocity:
        msg["dq_deg_s"] = parse_targets(args.velocity, "JOINT=DEG_S")
    reply, sock = _ask(args, msg)
    _print(args, reply, sock, "move")
    if not args.json:
        tgt = ", ".join(f"{n} {v:.2f} deg" for n, v in reply.get("target_deg", {}).items())
        print(f"move: target {tgt}" + (f" (clamped to the soft limits: {', '.join(reply['clamped'])})"
                                      if reply.get("clamped") else ""))
    if args.wait:
        _wait(args, reply)
    return 0


def follow(args: argparse.Namespace) -> int:
    path = input_file(args.file, "trajectory file").resolve()
    load_trajectory(path)          # the file's own errors here, with lines; the daemon checks the joints
    reply, sock = _ask(args, {"cmd": "trajectory", "file": str(path)})
    _print(args, reply, sock, "follow")
    if not args.json:
        print(f"follow: {reply.get('waypoints')} waypoints over {reply.get('duration_s', 0):.2f} s from {path}")
    if args.wait:
        _wait_trajectory(args, reply)
    return 0


def _wait_trajectory(args: argparse.Namespace, reply: dict) -> None:
    """Wait until the trajectory has run to its end and every joint is within --tolerance of the
    reference; a fault, or another command taking over the reference, ends the wait."""
    file = reply.get("file")
    applied = reply.get("cycle")        # the cycle it was applied at: the status may be a snapshot before it

    def reached(st: dict) -> str | None:
        ref = st.get("reference") or {}
        if ref.get("source") != "trajectory" or (file and ref.get("file") != file):
            if applied is not None and isinstance(st.get("cycle"), int) and st["cycle"] <= applied:
                return None
            raise CliError(f"the trajectory was replaced before its end (the reference is now "
                           f"{ref.get('source', '?')})", 1)
        e = st.get("e_deg")
        if ref.get("done") and isinstance(e, list) and e:
            err = max(abs(x) for x in e)
            if err <= args.tolerance:
                return f"follow: done, within {err:.3f} deg of the last waypoint"
        return None

    _poll(args, "following", reached,
          f"the trajectory had not ended within {args.tolerance} deg after {args.wait} s")


def _socket_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", default=None, metavar="PATH",
                   help="the daemon's control socket (default: $XDG_RUNTIME_DIR/cdr-rt.sock, else "
                        "/run/cdr-rt/cdr-rt.sock)")
    p.add_argument("--json", action="store_true", help="print the daemon's raw reply as JSON")


def register(sub) -> None:
    p = add_command(sub, "move", move, "send joint targets to the running robot (shaped to the rate limits)",
                    "Send joint targets to the running daemon. The reference goes there within the run file's "
                    "setpoints limits (velocity, acceleration, soft position limits) and holds it.")
    p.add_argument("targets", nargs="+", metavar="JOINT=DEG", help="a target per joint, by name or index, in degrees")
    p.add_argument("--velocity", nargs="+", default=None, metavar="JOINT=DEG_S",
                   help="velocity feed-forward per joint [deg/s] (for as long as setpoints.timeout_s)")
    p.add_argument("--wait", type=positive(float), default=None, metavar="S",
                   help="wait up to S seconds until every joint is within --tolerance of its target (default: "
                        "return at once)")
    p.add_argument("--tolerance", type=positive(float), default=0.5, metavar="DEG",
                   help="how close is reached, for --wait")
    _socket_args(p)
    p = add_command(sub, "follow", follow, "make the running robot follow a trajectory file (timed waypoints)",
                    "Send a trajectory file (timed waypoints, see docs/setpoints.md) to the running daemon: "
                    "quintic segments from the present reference, within the setpoints limits.")
    p.add_argument("file", metavar="TRAJECTORY.yaml", help="waypoints file: waypoints: [{t: S, q_deg: [...]}, ...]")
    p.add_argument("--wait", type=positive(float), default=None, metavar="S",
                   help="wait up to S seconds until the trajectory has ended and every joint is within --tolerance "
                        "(default: return at once)")
    p.add_argument("--tolerance", type=positive(float), default=0.5, metavar="DEG",
                   help="how close to the reference is reached, for --wait")
    _socket_args(p)
