"""Assemble a control loop from a run configuration: buses, drivers, session, clock.

The only place that decides between hardware and simulation: a bus with interface
`cdr_sim` gets the simulated robot behind it (started here if nobody else did), and
`loop.clock: lockstep` takes the simulator's clock instead of the wall clock.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import can

from cdr_rt.config import RunConfig
from cdr_rt.controllers.lean import HAVE_NUMBA
from cdr_rt.controllers.lean import warm_up as lean_warm_up
from cdr_rt.rt.loop import ControlLoop
from cdr_rt.rt.supervision import make_monitors
from cdr_rt.rt.timing import WallClock
from drivers import make_driver
from drivers.bus_io import BusIO
from drivers.busload import check_bus_load
from drivers.cyclic import socketcand_cyclic
from drivers.session import Session
from sim_bus.faults import from_config
from sim_bus.proc import SimProcess
from sim_bus.timing import from_config as timing_from_config
from sim_bus.world import LockstepClock, SimRobot, lookup

log = logging.getLogger(__name__)


class StartupError(RuntimeError):
    """A start that cannot proceed (bus absent, drive silent, bad config): one clear line."""


@dataclass
class Launched:
    loop: ControlLoop
    buses: dict[str, can.BusABC]
    sims: list = field(default_factory=list)
    injectors: list = field(default_factory=list)

    def close(self) -> None:
        for b in self.buses.values():
            try:
                b.shutdown()
            except Exception:  # pragma: no cover - best effort at exit
                log.exception("bus shutdown")
        for s in self.sims:
            s.unregister()


def bus_kwargs(b) -> dict:
    kwargs = dict(b.options)
    if b.interface not in ("cdr_sim", "socketcand", "virtual"):
        kwargs.setdefault("bitrate", b.bitrate)
    return kwargs


def open_buses(run: RunConfig, realtime_sim: bool) -> tuple[dict[str, can.BusABC], list]:
    sims: list[SimRobot | SimProcess] = []
    buses: dict[str, can.BusABC] = {}
    sim_names = [n for n, b in run.robot.buses.items() if b.interface == "cdr_sim"]
    if sim_names:
        first = run.robot.buses[sim_names[0]]
        if lookup(first.channel) is None and SimProcess.lookup(first.channel) is None:
            if realtime_sim and first.options.get("process"):
                # the real-time simulator in its own process: it does not share our interpreter
                sims.append(SimProcess(run.robot, run.case, run.loop.period))
            else:
                robot = SimRobot(run.robot, run.case, run.loop.period, realtime=realtime_sim).register()
                if realtime_sim:
                    robot.start()
                sims.append(robot)
    try:
        for name, b in run.robot.buses.items():
            buses[name] = can.Bus(interface=b.interface, channel=b.channel, **bus_kwargs(b))
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        for bus in buses.values():
            bus.shutdown()
        for s in sims:
            s.unregister()
        raise StartupError(f"cannot open bus {name!r} ({b.interface}:{b.channel}): {exc}") from None
    return buses, sims


def _without_process_option(run: RunConfig) -> RunConfig:
    buses = {n: dataclasses.replace(b, options={k: v for k, v in b.options.items() if k != "process"})
             for n, b in run.robot.buses.items()}
    return dataclasses.replace(run, robot=dataclasses.replace(run.robot, buses=buses))


def launch(run: RunConfig) -> Launched:
    """Open buses and build the loop (drives not yet enabled: call loop.start())."""
    try:
        loads = check_bus_load(run.robot, run.loop.period)
    except ValueError as exc:
        raise StartupError(str(exc)) from None
    for b in loads:
        log.info("%s", b)
    lockstep = run.loop.clock == "lockstep"
    if run.robot.plant is None and any(b.interface == "cdr_sim" for b in run.robot.buses.values()):
        raise StartupError(f"robot {run.robot.name!r}: a cdr_sim bus needs the robot's plant section (the simulated "
                           f"robot); a robot on hardware buses needs none")
    if lockstep:
        # the lockstep clock drives an in-process simulator
        run = _without_process_option(run)
    if lockstep and any(b.interface != "cdr_sim" for b in run.robot.buses.values()):
        raise StartupError("loop.clock lockstep needs every bus on the simulator (interface cdr_sim)")
    buses, sims = open_buses(run, realtime_sim=not lockstep)
    try:
        drivers = [make_driver(j, run.loop.period) for j in run.robot.joints]
        def opener(name: str):
            b = run.robot.buses[name]
            return lambda: can.Bus(interface=b.interface, channel=b.channel, **bus_kwargs(b))

        def periodic(name: str):
            b = run.robot.buses[name]      # socketcand: the SYNC from the server's broadcast manager
            return socketcand_cyclic(b.options, b.channel) if b.interface == "socketcand" else None

        ios = {name: BusIO(name, bus, [d for d, j in zip(drivers, run.robot.joints) if j.bus == name], opener(name),
                           periodic(name))
               for name, bus in buses.items()}
        if lockstep:
            robots = {id(r): r for r in (lookup(run.robot.buses[n].channel) for n in buses)}.values()
            base = Path(run.sources["loop"]).parent if run.sources.get("loop") else None
            # every bus is on the simulator (checked above): each channel has its robot
            clock: LockstepClock | WallClock = LockstepClock(*cast(Iterable[SimRobot], robots),
                                                             timing=timing_from_config(run.loop.timing, base))
        else:
            clock = WallClock(run.loop.wake, run.loop.spin_margin)
        session = Session(ios, clock, run.loop.period)
        if run.loop.lean:
            if HAVE_NUMBA:
                lean_warm_up()           # compile or load the kernels now, not in the first cycle
            else:
                log.warning("numba is not installed: the control law runs on the numpy path, several times slower "
                            "per cycle (install the 'sim' extra for the lean path)")
        loop = ControlLoop(run, ios, drivers, clock, session)
        loop.monitors = make_monitors(run, ios, drivers)
        launched = Launched(loop, buses, sims)
        if run.faults:
            if not sims:
                log.warning("faults configured but no simulated robot started here: ignored")
            launched.injectors = [from_config(sims[0], f) for f in run.faults] if sims else []
    except Exception as exc:
        # a step after the buses opened failed: close what was opened (a simulated robot left
        # registered would be found by the next launch on its channel), then say why
        for bus in buses.values():
            try:
                bus.shutdown()
            except Exception:  # best effort: the error below is the one to report
                pass
        for sim in sims:
            sim.unregister()
        if isinstance(exc, (ValueError, can.CanError, OSError)):
            raise StartupError(str(exc)) from None
        raise
    return launched
