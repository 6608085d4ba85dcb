"""From a new robot to a tuned controller: `inspect`, `sdo`, `clear-errors`, `zero`, `jog`, `identify`.

Thin: parse, open the robot (cdr_rt.bringup.rig.Rig), call the tool, print its report (or JSON).
Every tool that moves a joint refuses to before the probe passes (exit 1, one line saying why).
docs/bringup.md gives the order.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import can

from cdr_rt.bringup import identify as I
from cdr_rt.bringup import jog as J
from cdr_rt.bringup import probe as P
from cdr_rt.bringup import sdo as S
from cdr_rt.bringup import zero as Z
from cdr_rt.bringup.rig import HOLD_TYPES, BringupRefused, Rig
from cdr_rt.cli.common import CliError, add_command, input_file, names_in, output_file, positive
from cdr_rt.config import detect_kind
from cdr_rt.schema import load_yaml
from drivers.base import BringupError


def _config(path: str) -> Path:
    p = input_file(path, "robot or run file")
    data, _ = load_yaml(p)
    kind = detect_kind(data)
    if kind not in ("robot", "run"):
        raise CliError(f"{path}: a {kind or 'file of no known kind'}, where a robot or run file is expected "
                       f"(e.g. configs/robots/paper_2dof.yaml)")
    return p


def _open(args: argparse.Namespace) -> Rig:
    try:
        return Rig.open(_config(args.config), lockstep=args.lockstep)
    except BringupRefused as exc:
        raise CliError(str(exc), 1) from None


def _emit(args: argparse.Namespace, text: str, data: Any) -> None:
    if args.json == "-":
        print(json.dumps(data, indent=1, default=str))
        return
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(data, indent=1, default=str))


def _json_target(args: argparse.Namespace) -> None:
    if args.json and args.json != "-":
        output_file(args.json)


def _run(args: argparse.Namespace, work) -> Any:
    """Open the robot, run `work(rig)`, close it (safe state) whatever happens."""
    _json_target(args)
    rig = _open(args)
    try:
        return work(rig)
    except BringupRefused as exc:
        raise CliError(str(exc), 1) from None
    except BringupError as exc:
        raise CliError(f"bring-up: {exc}", 1) from None
    finally:
        rig.close()


def _floats(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in names_in(text)]
    except ValueError:
        raise CliError(f"{what} {text!r}: expected comma-separated numbers, e.g. 10,20") from None


# ------------------------------------------------------------------ inspect, clear-errors

def inspect_cmd(args: argparse.Namespace) -> int:
    rep = _run(args, lambda rig: P.inspect(rig, args.listen, scan=not args.no_scan))
    _emit(args, rep.text(), rep.as_dict())
    return 0 if rep.ok else 1


def clear_errors_cmd(args: argparse.Namespace) -> int:
    out = _run(args, lambda rig: P.clear_errors(rig, args.joint or None))
    _emit(args, "\n".join(c.text() for c in out), [c.__dict__ for c in out])
    return 0 if all(c.after == "none" for c in out) else 1


# ------------------------------------------------------------------ sdo

def _int(text: str, what: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise CliError(f"{what} {text!r}: expected an integer (decimal or 0x hex)") from None


def _sdo_bus(args: argparse.Namespace) -> tuple[can.BusABC, Rig | None]:
    if bool(args.bus) == bool(args.config):
        raise CliError("give the bus: --bus INTERFACE:CHANNEL, or --config ROBOT.yaml (its bus with that node)")
    if args.config:
        rig = _open(args)
        node = _int(args.node, "NODE")
        for io in rig.buses.values():
            if any(d.sdo_server and d.node_id == node for d in io.drivers):
                return io.bus, rig
        rig.close()
        raise CliError(f"{args.config}: no CiA 402 joint with node id {node}")
    iface, colon, chan = args.bus.partition(":")
    if not colon or not iface:
        raise CliError(f"--bus {args.bus!r}: expected INTERFACE:CHANNEL, e.g. socketcan:can0 or cdr_sim:paper-2dof")
    if iface not in can.VALID_INTERFACES:
        raise CliError(f"--bus {args.bus}: python-can has no interface {iface!r}")
    kwargs: dict[str, Any] = {}
    for opt in args.option:
        k, eq, v = opt.partition("=")
        if not eq or not k:
            raise CliError(f"--option {opt!r}: expected KEY=VALUE, e.g. host=127.0.0.1")
        kwargs[k] = int(v) if v.lstrip("-").isdigit() else v
    if args.sim:
        if iface != "cdr_sim":
            raise CliError("--sim starts a simulated robot: only with --bus cdr_sim:CHANNEL")
        input_file(args.sim, "run file")
        kwargs.update(config=args.sim, realtime=True)
    try:
        return can.Bus(interface=iface, channel=chan, **kwargs), None
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise CliError(f"cannot open bus {args.bus}: {exc}", 1) from None


def sdo_cmd(args: argparse.Namespace) -> int:
    node, index = _int(args.node, "NODE"), _int(args.index, "INDEX")
    sub = _int(args.sub, "SUB") if args.sub is not None else 0
    if args.op == "write" and args.value is None:
        raise CliError("sdo write: give SUB and VALUE, e.g. cdr-rt sdo write 1 0x1017 0 50 --size 2")
    if args.op == "read" and args.value is not None:
        raise CliError("sdo read takes NODE INDEX [SUB], no VALUE")
    value = _int(args.value, "VALUE") if args.value is not None else None
    _json_target(args)
    bus, rig = _sdo_bus(args)
    try:
        res = S.transfer(bus, node, index, sub, value, args.size, args.client, clock=rig.clock if rig else None)
    except BringupRefused as exc:
        raise CliError(str(exc), 1) from None
    finally:
        if rig is not None:
            rig.close()
        else:
            bus.shutdown()
    _emit(args, res.text(), res.as_dict())
    return 0


# ------------------------------------------------------------------ zero, jog, identify

def zero_cmd(args: argparse.Namespace) -> int:
    pose = _floats(args.pose_deg, "--pose-deg")
    res = _run(args, lambda rig: Z.zero(rig, pose, args.method, args.joint or None))
    _emit(args, res.text(), {"calibration": str(res.path), "joints": [j.__dict__ for j in res.joints]})
    return 0


def jog_cmd(args: argparse.Namespace) -> int:
    res = _run(args, lambda rig: J.jog(rig, args.joint, args.amplitude_deg, args.period, args.repeats,
                                       args.torque_limit, args.hold, args.tolerance))
    _emit(args, res.text(), res.as_dict())
    return 0 if res.ok else 1


def _band(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    lo, colon, hi = text.partition(":")
    try:
        band = (float(lo), float(hi))
    except ValueError:
        raise CliError(f"--band {text!r}: expected LOW:HIGH in Hz, e.g. 2:10") from None
    if not colon or not 0 < band[0] < band[1]:
        raise CliError(f"--band {text!r}: expected 0 < LOW < HIGH, e.g. 2:10")
    return band


def identify_cmd(args: argparse.Namespace) -> int:
    amp = _floats(args.amplitude, "--amplitude")
    band = _band(args.band)
    out = output_file(args.out) if args.out else None
    model_out = output_file(args.model_out) if args.model_out else None
    if args.case:
        input_file(args.case, "case file")
    res = _run(args, lambda rig: I.identify(rig, amp, args.duration, band, args.hold, args.max_deviation,
                                            args.joint or None, args.case, args.margin_duration, out, model_out))
    _emit(args, res.text(), res.as_dict())
    if res.aborted:
        print("error: identification aborted by the safety stage (see above); the drives are in their safe state",
              file=sys.stderr)
        return 1
    return 0 if res.recommended is not None else 1


# ------------------------------------------------------------------ registration

def _common(p: argparse.ArgumentParser, config: bool = True) -> None:
    if config:
        p.add_argument("config", metavar="ROBOT_OR_RUN.yaml",
                       help="robot file (opened with a hold case) or run file (its robot, controller, case, loop)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated robots only: run in simulated time (fast, deterministic) instead of real time")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="also write the report as JSON to FILE ('-': JSON on stdout instead of the text)")


def _register_inspect(sub) -> None:
    """`inspect` and `clear-errors`: read the drives, reset their errors."""
    p = add_command(sub, "inspect", inspect_cmd, "the probe, deeper: who answers, and one page per joint",
                    "What answers on each bus of the robot, then per joint: identity, firmware, state, errors, "
                    "encoder resolution and rated torque as read back against the robot file. Nothing is enabled. "
                    "Exit 1 if a joint is not OK.")
    _common(p)
    p.add_argument("--listen", type=positive(float), default=0.3, metavar="S", help="seconds to listen on each bus")
    p.add_argument("--no-scan", action="store_true", help="skip listening for drives the robot file does not name")

    p = add_command(sub, "clear-errors", clear_errors_cmd, "reset each drive's latched errors",
                    "CiA 402 fault reset, MIT exit motor mode, ODrive Clear_Errors; prints what each drive "
                    "reported before and after. Exit 1 if an error stays.")
    _common(p)
    p.add_argument("--joint", action="append", default=[], metavar="NAME", help="only this joint (repeat for several)")


def _register_sdo(sub) -> None:
    """`sdo`: any object of a CiA 402 drive."""
    p = add_command(sub, "sdo", sdo_cmd, "read or write any object of a CiA 402 drive",
                    "An SDO read or write through python canopen's client where it is installed (expedited and "
                    "segmented), else the project's own (expedited); the output says which ran. "
                    "E.g. `cdr-rt sdo read 1 0x6041 --bus socketcan:can0`, "
                    "`cdr-rt sdo write 1 0x1017 0 50 --size 2 --config robot.yaml`.")
    p.add_argument("op", choices=("read", "write"), help="read or write")
    p.add_argument("node", metavar="NODE", help="CANopen node id (1..127)")
    p.add_argument("index", metavar="INDEX", help="object index, e.g. 0x6041")
    p.add_argument("sub", nargs="?", default=None, metavar="SUB", help="sub-index (default 0)")
    p.add_argument("value", nargs="?", default=None, metavar="VALUE", help="write: the value (decimal or 0x hex)")
    p.add_argument("--size", type=int, default=4, choices=(1, 2, 4), help="write: bytes of the value")
    p.add_argument("--bus", default=None, metavar="INTERFACE:CHANNEL", help="python-can interface and channel")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a python-can bus option (host, port, bitrate, ...); repeat for several")
    p.add_argument("--sim", default=None, metavar="RUN.yaml", help="with cdr_sim: start the simulated robot of "
                                                                   "this run file")
    p.add_argument("--config", default=None, metavar="ROBOT_OR_RUN.yaml",
                   help="instead of --bus: the bus of the robot file's CiA 402 joint with that node id")
    p.add_argument("--client", choices=S.CLIENTS, default="auto",
                   help="canopen, the project's own (cdr-rt), or auto: canopen where installed")
    p.add_argument("--lockstep", action="store_true", help="with --config on a simulated robot: simulated time")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the result as JSON ('-': stdout)")


def _register_zero_jog(sub) -> None:
    """`zero` and `jog`: the joint's zero, direction and gear ratio."""
    p = add_command(sub, "zero", zero_cmd, "set each joint's zero at the pose the robot is held at",
                    "Hold the robot at a known pose (default: all joints at 0 deg), then either set each drive's own "
                    "zero there (--method drive: MIT set zero, CiA 402 homing on the current position, ODrive "
                    "Set_Absolute_Position) or compute the offset from its reading (--method offset). Writes "
                    "<robot>.calibration.yaml next to the robot file; runs load it, `cdr-rt check` shows it.")
    _common(p)
    p.add_argument("--pose-deg", default=None, metavar="A,B,...", help="the pose's joint angles [deg], one per joint")
    p.add_argument("--method", choices=Z.METHODS, default="drive", help="where the zero is kept")
    p.add_argument("--joint", action="append", default=[], metavar="NAME", help="only this joint (repeat for several)")

    p = add_command(sub, "jog", jog_cmd, "move one joint a few degrees and back; check direction and gear ratio",
                    "Enable one joint with a low torque limit, move it out and back under a position hold, and "
                    "report whether positive torque gives positive motion, its direction and gear ratio against "
                    "the robot file's model (gravity, inertia), and the fix for a mismatch. Exit 1 on a mismatch.")
    _common(p)
    p.add_argument("--joint", required=True, metavar="NAME", help="the joint to jog")
    p.add_argument("--amplitude-deg", type=float, default=5.0, help="how far out [deg] (sign: which way first)")
    p.add_argument("--period", type=positive(float), default=0.5, help="one out-and-back [s]")
    p.add_argument("--repeats", type=positive(int), default=3, help="out-and-back moves")
    p.add_argument("--torque-limit", type=positive(float), default=None, metavar="NM",
                   help="torque limit for the jog [N m] (default: 20 %% of the robot file's)")
    p.add_argument("--hold", choices=HOLD_TYPES, default="pid", help="the position hold controller")
    p.add_argument("--tolerance", type=positive(float), default=0.25,
                   help="report a gear ratio further than this fraction from the configured")


def _register_identify(sub) -> None:
    """`identify`: the joints' inertia and damping, and the Mbar they allow."""
    p = add_command(sub, "identify", identify_cmd, "excite each joint, fit inertia and damping, recommend Mbar",
                    "A low-amplitude chirp of torque on each joint around its held pose (aborted by the safety "
                    "stage), a least-squares fit of effective inertia and viscous damping, the TDE stability margin "
                    "of the run's pipeline on the identified model, and a controller file with the recommended Mbar "
                    "(45 % of the largest stable).")
    _common(p)
    p.add_argument("--amplitude", default=None, metavar="NM[,NM]", help="chirp amplitude per joint [N m] "
                                                                        "(default: 5 %% of the torque limit)")
    p.add_argument("--duration", type=positive(float), default=2.0, help="chirp length per joint [s]")
    p.add_argument("--band", default=None, metavar="LOW:HIGH",
                   help="chirp band [Hz] (default: 2 Hz to a fifth of the model's cable resonance, at most 10)")
    p.add_argument("--hold", choices=HOLD_TYPES, default="pid", help="the position hold controller")
    p.add_argument("--max-deviation", type=positive(float), default=10.0, metavar="DEG",
                   help="the safety stage stops a joint that leaves its pose by more [deg]")
    p.add_argument("--joint", action="append", default=[], metavar="NAME", help="only this joint (repeat for several)")
    p.add_argument("--case", default=None, metavar="CASE.yaml",
                   help="the case the margin is computed on (default: the run's; case 1 for a robot file)")
    p.add_argument("--margin-duration", type=positive(float), default=4.0, help="simulated seconds per margin run")
    p.add_argument("--out", default=None, metavar="CONTROLLER.yaml",
                   help="write the controller with the recommended Mbar")
    p.add_argument("--model-out", default=None, metavar="RUN.yaml",
                   help="write the identified model as a run file (for `cdr-rt margin`, `cdr-rt tune`)")


def register(sub) -> None:
    for add in (_register_inspect, _register_sdo, _register_zero_jog, _register_identify):
        add(sub)
