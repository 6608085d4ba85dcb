"""`cdr-sim serve CONFIG`: the simulated robot as a socketcand server, or on a real bus."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cdr-sim")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("serve", help="run the simulated robot in real time behind a CAN endpoint")
    p.add_argument("config", help="run or robot file (the robot, its case for the initial state)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=29536)
    p.add_argument("--bus", default=None,
                   help="INTERFACE:CHANNEL of a python-can bus to put the twins on instead of socketcand, "
                        "e.g. socketcan:vcan0 on a Linux robot PC")
    p.add_argument("--log-level", default="WARNING")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")

    from cdr_rt.config import detect_kind, load_run, load_section
    from cdr_rt.schema import ConfigError, load_yaml

    from .world import SimRobot

    try:
        data, _ = load_yaml(args.config)
        if detect_kind(data) == "run":
            run = load_run(args.config)
            robot_cfg, case, period = run.robot, run.case, run.loop.period
        else:
            robot_cfg, case, period = load_section("robot", args.config), None, 0.001
    except ConfigError as exc:
        for i in exc.issues:
            print(f"error: {i}", file=sys.stderr)
        return 2
    robot = SimRobot(robot_cfg, case, period, realtime=True).register()
    robot.start()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    closers = []
    if args.bus:
        import can

        from .attach import BusAttachment

        iface, _, chan = args.bus.partition(":")
        ext = can.Bus(interface=iface, channel=chan)
        sim_channel = next(iter(robot.endpoints))
        att = BusAttachment(robot, sim_channel, ext)
        closers += [att.close, ext.shutdown]
        print(f"cdr-sim: {robot_cfg.name} on {args.bus}", flush=True)
    else:
        from .socketcand import SocketcandServer

        srv = SocketcandServer(robot, args.host, args.port).start()
        closers.append(srv.close)
        print(f"cdr-sim: {robot_cfg.name} on socketcand {srv.host}:{srv.port} channels "
              f"{', '.join(robot.endpoints)}", flush=True)
    stop.wait()
    for c in closers:
        c()
    robot.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main())
