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
from typing import TYPE_CHECKING, cast

import can

from cdr_rt.config import RunConfig
from cdr_rt.controllers.kernel import HAVE_NUMBA
from cdr_rt.controllers.registry import warm_up as warm_up_laws
from cdr_rt.rt.loop import ControlLoop
from cdr_rt.rt.supervision import make_monitors
from cdr_rt.rt.timing import WallClock
from drivers import make_driver
from drivers.bus_io import BusIO
from drivers.busload import check_bus_load
from drivers.cyclic import socketcand_cyclic
from drivers.session import Session

if TYPE_CHECKING:   # the simulator is imported only where a run uses one (a hardware daemon never loads it)
    from sim_bus.proc import SimProcess
    from sim_bus.world import LockstepClock, SimRobot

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
    sims = start_sims(run, realtime_sim)
    buses: dict[str, can.BusABC] = {}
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


def start_sims(run: RunConfig, realtime_sim: bool) -> list[SimRobot | SimProcess]:
    """The simulated robot behind the run's cdr_sim buses, unless one already serves their channel."""
    sim_names = [n for n, b in run.robot.buses.items() if b.interface == "cdr_sim"]
    if not sim_names:
        return []
    from sim_bus.proc import SimProcess  # noqa: PLC0415 - only a run on the simulator loads it
    from sim_bus.world import SimRobot, lookup  # noqa: PLC0415

    first = run.robot.buses[sim_names[0]]
    if lookup(first.channel) is not None or SimProcess.lookup(first.channel) is not None:
        return []
    if realtime_sim and first.options.get("process"):
        # the real-time simulator in its own process: it does not share our interpreter
        return [SimProcess(run.robot, run.case, run.loop.period)]
    robot = SimRobot(run.robot, run.case, run.loop.period, realtime=realtime_sim).register()
    if realtime_sim:
        robot.start()
    return [robot]


def _without_process_option(run: RunConfig) -> RunConfig:
    buses = {n: dataclasses.replace(b, options={k: v for k, v in b.options.items() if k != "process"})
             for n, b in run.robot.buses.items()}
    return dataclasses.replace(run, robot=dataclasses.replace(run.robot, buses=buses))


def check_run(run: RunConfig) -> RunConfig:
    """The checks before any bus opens (bus load, plant, lockstep buses); the run as launched."""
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
    return run


def make_ios(run: RunConfig, buses: dict[str, can.BusABC], drivers: list) -> dict[str, BusIO]:
    """One BusIO per bus with its drivers, a reopener and (socketcand) the server's SYNC."""
    def opener(name: str):
        b = run.robot.buses[name]
        return lambda: can.Bus(interface=b.interface, channel=b.channel, **bus_kwargs(b))

    def periodic(name: str):
        b = run.robot.buses[name]      # socketcand: the SYNC from the server's broadcast manager
        return socketcand_cyclic(b.options, b.channel) if b.interface == "socketcand" else None

    return {name: BusIO(name, bus, [d for d, j in zip(drivers, run.robot.joints) if j.bus == name], opener(name),
                        periodic(name))
            for name, bus in buses.items()}


def make_clock(run: RunConfig, buses: dict[str, can.BusABC]) -> LockstepClock | WallClock:
    """The simulator's clock for `loop.clock: lockstep` (every bus on it, checked), else the wall clock."""
    if run.loop.clock != "lockstep":
        return WallClock(run.loop.wake, run.loop.spin_margin)
    from sim_bus.timing import from_config as timing_from_config  # noqa: PLC0415 - lockstep runs only
    from sim_bus.world import LockstepClock, lookup  # noqa: PLC0415

    robots = {id(r): r for r in (lookup(run.robot.buses[n].channel) for n in buses)}.values()
    base = Path(run.sources["loop"]).parent if run.sources.get("loop") else None
    return LockstepClock(*cast(Iterable["SimRobot"], robots), timing=timing_from_config(run.loop.timing, base))


def warm_up_law(run: RunConfig) -> None:
    """Compile (or load from numba's cache) the laws' kernels now, not in the first cycle."""
    if HAVE_NUMBA:
        warm_up_laws()
    else:
        log.warning("numba is not installed: the control laws run as plain Python (~20 us per update); "
                    "install the 'sim' extra")


def injectors(run: RunConfig, sims: list) -> list:
    """The run's configured faults on the simulated robot started here (none without one)."""
    if not run.faults:
        return []
    if not sims:
        log.warning("faults configured but no simulated robot started here: ignored")
        return []
    from sim_bus.faults import from_config  # noqa: PLC0415 - faults act on a simulated robot only

    return [from_config(sims[0], f) for f in run.faults]


def launch(run: RunConfig) -> Launched:
    """Open buses and build the loop (drives not yet enabled: call loop.start())."""
    run = check_run(run)
    buses, sims = open_buses(run, realtime_sim=run.loop.clock != "lockstep")
    try:
        drivers = [make_driver(j, run.loop.period) for j in run.robot.joints]
        ios = make_ios(run, buses, drivers)
        clock = make_clock(run, buses)
        session = Session(ios, clock, run.loop.period)
        warm_up_law(run)
        loop = ControlLoop(run, ios, drivers, clock, session)
        loop.monitors = make_monitors(run, ios, drivers)
        launched = Launched(loop, buses, sims)
        launched.injectors = injectors(run, sims)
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
