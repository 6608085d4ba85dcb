"""`cdr-rt bench`: one table of speed numbers, each comparison a ratio measured in the same run.

This machine is shared and noisy: numbers are medians and percentiles of one run, and
every "against" row is measured right beside what it is compared with.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import datetime
import json
import logging
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from cdr_rt.config import load_run, load_section
from cdr_rt.controllers import Measurement, Reference, make_controller
from cdr_rt.estimation import Differentiator
from cdr_rt.protocols import PROTOCOLS
from cdr_rt.reference.trajectory import Trajectory
from cdr_rt.rt.timing import Histogram, WallClock
from cdr_rt.service.daemon import ControlServer, Daemon
from cdr_rt.service.launch import launch
from cdr_rt.service.paths import configs as _configs
from cdr_rt.service.recording import Recorder
from cdr_rt.study import sweep as S
from cdr_rt.study.runner import simulate, with_overrides
from drivers import cia402 as C
from drivers.busload import bus_loads
from drivers.cia402 import Cia402Driver
from sim_bus import kernels
from sim_bus.firmware.cia402 import object_dictionary
from sim_bus.plant import Plant

CONFIGS = _configs()

ROOT = Path(__file__).resolve().parents[2]


class Table:
    def __init__(self):
        self.rows: list[dict[str, Any]] = []

    def add(self, group: str, name: str, value: float, unit: str, note: str = "") -> None:
        self.rows.append({"group": group, "name": name, "value": float(value), "unit": unit, "note": note})
        print(f"  {group:<22} {name:<58} {value:>12.4g} {unit:<10} {note}", flush=True)


def _median_us(fn: Callable[[], Any], n: int) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e6


def _run_cfg(name: str = "default", **ov):
    return load_run(CONFIGS / "runs" / f"{name}.yaml", ov)


# ------------------------------------------------------------------ rows

def bench_controllers(t: Table, quick: bool) -> None:
    rng = np.random.default_rng(0)
    for name in ("pid_nftsm", "wang_nftsm", "van_pid_nftsm", "tde_pd", "pid"):
        cfg = load_section("controller", CONFIGS / "controllers" / f"{name}.yaml", 2)
        for B in (None, 1000):
            c = make_controller(cfg if B is None else [cfg] * B, 0.001)
            shape = (2,) if B is None else (B, 2)
            m = Measurement(*(rng.normal(0, s, shape) for s in (0.1, 1, 1, 1)))
            r = Reference(*(rng.normal(0, s, shape) for s in (0.1, 1, 1)))
            c.reset(m, r)
            c.update(m, r)
            us = _median_us(lambda: c.update(m, r), 2000 if B is None else 100)  # noqa: B023 - called right here
            goal = {None: "goal <= 10 us", 1000: "goal <= 300 us"}[B] if name == "pid_nftsm" else ""
            t.add("controller update", f"{name} {'2 joints' if B is None else '1000 x 2 batched'}", us, "us", goal)


def bench_plant(t: Table, quick: bool) -> None:
    base = _run_cfg("study_case1")      # the paper's ideal sensor: the sub-step row measures integration, not counts

    paper = dataclasses.replace(base, controller=load_section("controller", CONFIGS / "controllers" / "pid_nftsm.yaml",
                                                              2))
    simulate(with_overrides(paper, {"case.duration": 0.1}), record=False)   # warm-up (JIT load)
    dur = 20.0
    t0 = time.perf_counter()
    single = simulate(paper, record=False)
    t_single = time.perf_counter() - t0
    t.add("closed loop (study)", "20 s case 1, 1 kHz, 5 RK4 sub-steps, one run", t_single, "s wall",
          f"{dur / t_single:.1f}x real time; goal <= 2 s")
    B = 100 if quick else 1000
    runs = [with_overrides(paper, {"controller.gains.kp": 60.0 + 40.0 * i / B}) for i in range(B)]
    t0 = time.perf_counter()
    simulate(runs, record=False)
    t_batch = time.perf_counter() - t0
    t.add("closed loop (study)", f"{B} x 20 s case 1 batched", t_batch, "s wall",
          f"{'goal <= 60 s for 1000' if B == 1000 else 'quick: 100'}")
    t.add("closed loop (study)", f"batched / looped single runs (per run, {B} vs 1)", (t_batch / B) / t_single, "ratio",
          "lower is better")
    # accuracy of the sub-step: RMS difference against a run at 10x smaller steps
    acc = with_overrides(paper, {"case.duration": 2.0}) if quick else paper     # quick: the first 2 s
    fine = simulate(with_overrides(acc, {"robot.plant.substeps": 50}), record=True)
    coarse = simulate(acc, record=True)
    d = np.sqrt(np.mean((fine.series["e"] - coarse.series["e"]) ** 2)) * 180 / np.pi
    t.add("closed loop (study)", "RMS error difference, T/5 vs T/50 steps", d, "deg",
          f"of RMS {np.mean(single.metrics[0]['rms_deg']):.4f} deg" + (" (first 2 s)" if quick else ""))
    bench_solve_ivp(t, paper, quick)


def bench_solve_ivp(t: Table, run, quick: bool) -> None:
    """Our fixed-step RK4 against scipy's RK45 on the same zero-order-hold closed loop."""
    try:
        from scipy.integrate import solve_ivp  # noqa: PLC0415 - optional extra
    except ImportError:  # pragma: no cover
        t.add("plant vs scipy", "solve_ivp unavailable", math.nan, "-", "install the bench extra")
        return

    dur = 2.0 if quick else 20.0
    run = with_overrides(run, {"case.duration": dur})
    t0 = time.perf_counter()
    ours = simulate(run, record=False).metrics[0]
    t_ours = time.perf_counter() - t0

    T = run.loop.period
    plant = Plant.from_config(run.robot.plant, 2, T)
    plant.set_disturbance(run.case.disturbance)
    q0, qd0 = np.radians(run.case.initial.q_deg), np.radians(run.case.initial.qd_deg_s)
    plant.reset(q0, qd0, np.radians(run.case.initial.motor_deg), np.zeros(2))
    ctrl = make_controller(run.controller, T)
    traj = Trajectory(run.case.reference, 2, T)
    diff = Differentiator(run.controller.estimation, T)
    diff.reset(plant.q[0], qd0)
    tau_last = np.zeros(2)
    ctrl.reset(Measurement(plant.q[0], diff.qd, diff.qdd, tau_last), traj.sample(0.0))
    acc = np.zeros((1, 4))
    jp, lk, model = plant.p.joint, plant.p.link, plant.p.model

    def f(tt, y, tau):
        x = y.reshape(1, 8)
        kernels.accelerations(x, tau, plant.dist, tt, jp, lk, model, acc)
        return np.array([y[2], y[3], acc[0, 0], acc[0, 1], y[6], y[7], acc[0, 2], acc[0, 3]])

    y = plant.x[0].copy()
    K = int(round(dur / T))
    s2 = np.zeros(2)
    k1 = int(1.0 / T)
    n_after = 0
    t0 = time.perf_counter()
    for k in range(K):
        q = y[4:6]
        if k:
            diff.update(q)
        ref = traj.sample(k * T)
        tau = ctrl.update(Measurement(q, diff.qd, diff.qdd, tau_last), ref)
        tau_last = tau
        if k >= k1:
            e = ref.q - q
            s2 += e * e
            n_after += 1
        sol = solve_ivp(f, (k * T, (k + 1) * T), y, method="RK45", rtol=1e-7, atol=1e-10,
                        args=(tau.reshape(1, 2),))
        y = sol.y[:, -1]
    t_ivp = time.perf_counter() - t0
    rms = np.degrees(np.sqrt(s2 / n_after))
    match = np.max(np.abs(rms - np.array(ours["rms_deg_after_1s"])) / np.array(ours["rms_deg_after_1s"]))
    t.add("plant vs scipy", f"our RK4 closed loop, {dur:g} s case 1", t_ours, "s wall")
    t.add("plant vs scipy", "solve_ivp RK45 (rtol 1e-7), same ZOH loop", t_ivp, "s wall",
          f"tracking RMS differs by {100 * match:.2f} %")
    t.add("plant vs scipy", "solve_ivp / ours", t_ivp / t_ours, "ratio", "higher: ours faster")


def bench_cia402_vs_canopen(t: Table, quick: bool) -> None:
    robot = load_section("robot", CONFIGS / "robots" / "paper_2dof.yaml")
    drivers = [Cia402Driver(j.name, j.driver, 0.001) for j in robot.joints]
    tpdos = [can.Message(arbitration_id=C.TPDO1 + d.node_id, data=C.encode_tpdo1(0x0237, 1234, 50),
                         is_extended_id=False) for d in drivers]

    def ours():
        for d, m in zip(drivers, tpdos):
            d.command(1.5)
            d.handle(m, 0.0)

    n = 2000 if quick else 10000
    us_ours = _median_us(ours, n)
    try:
        import canopen  # noqa: PLC0415 - optional extra
    except ImportError:  # pragma: no cover
        t.add("CiA 402 cyclic", "canopen unavailable", math.nan, "-")
        return
    ch = f"bench-{os.getpid()}"
    net = canopen.Network()
    net.connect(interface="virtual", channel=ch)
    nodes = []
    for d in drivers:
        node = canopen.RemoteNode(d.node_id, object_dictionary(d.node_id, 10000))
        net.add_node(node)
        node.pdo.read(from_od=True)
        nodes.append(node)
    rp = [n_.rpdo[1] for n_ in nodes]
    tp = [n_.tpdo[1] for n_ in nodes]

    def theirs():
        for r, tpd, m in zip(rp, tp, tpdos):
            r[0x6040].raw = 0x0F
            r[0x6071].raw = 150
            r.transmit()
            tpd.on_message(m.arbitration_id, m.data, 0.0)
            (tpd[0x6041].raw, tpd[0x6064].raw, tpd[0x6077].raw)

    us_theirs = _median_us(theirs, n)
    net.disconnect()
    t.add("CiA 402 cyclic", "our driver: encode RPDO + decode TPDO, 2 joints", us_ours, "us")
    t.add("CiA 402 cyclic", "canopen PDO maps: set, transmit, read, 2 joints", us_theirs, "us", "same virtual bus")
    t.add("CiA 402 cyclic", "canopen / ours", us_theirs / us_ours, "ratio", "higher: ours faster")


def bench_protocol_codecs(t: Table, quick: bool) -> None:
    """Encode a command + decode a reply for 2 joints, and a full exchange over the simulated bus."""

    for proto, bundle in PROTOCOLS.items():
        run = _run_cfg(bundle.shipped_run, **{"loop.clock": "lockstep"})
        L = launch(run)
        try:
            L.loop.start()
            io = L.loop.buses["sim0"]
            drivers = L.loop.drivers
            # a feedback frame per joint as the drive sends it, captured from the bus
            replies: list[can.Message] = []
            io.send([m for d in drivers for m in d.command(0.0)])
            io.sync()
            L.loop.clock.sleep_until(L.loop.clock.now() + L.loop.T)
            while (m := io.bus.recv(0.0)) is not None:
                for d in drivers:
                    if d.owns(m) and m.arbitration_id in d.feedback_ids() and len(replies) < len(drivers) and \
                            m.arbitration_id not in [r.arbitration_id for r in replies]:
                        replies.append(m)

            def codec(drivers=drivers, replies=replies):
                for d, m in zip(drivers, replies):
                    d.command(1.0)
                    d.handle(m, 0.0)

            def exchange(io=io, drivers=drivers):
                io.send([m for d in drivers for m in d.command(1.0)])
                io.sync()
                io.drain(0.0)

            t.add("protocol", f"{proto}: encode command + decode reply, 2 joints", _median_us(codec, 2000), "us")
            t.add("protocol", f"{proto}: send/receive exchange over cdr_sim, 2 joints", _median_us(exchange, 2000),
                  "us", "includes the twins' firmware; goal < 100 us")
        finally:
            L.loop.stop()
            L.close()


class _HostCycle:
    """One lockstep loop whose cycles are timed in blocks: per cycle the host side (read..write
    minus the simulated drives' work inside it, sim.deliver) [s], and the simulated s per wall s
    of the whole lockstep loop (the drives included)."""

    def __init__(self, run):
        self.L = L = launch(run)
        self.spent = 0.0
        self.wall = self.simulated = 0.0
        for sim in L.sims:
            orig = sim.deliver

            def deliver(*a, _orig=orig, **k):
                t0 = time.perf_counter()
                _orig(*a, **k)
                self.spent += time.perf_counter() - t0
            sim.deliver = deliver
        L.loop.start()
        L.loop.begin()
        for _ in range(300):
            L.loop.cycle()

    def block(self, n: int) -> np.ndarray:
        loop = self.L.loop
        host = np.empty(n)
        t0 = time.perf_counter()
        for i in range(n):
            self.spent = 0.0
            loop.cycle()
            host[i] = loop.rec.cycle_s - self.spent
        self.wall += time.perf_counter() - t0
        self.simulated += n * loop.T
        return host

    def close(self) -> None:
        self.L.loop.stop()
        self.L.close()


class _Reference:
    """A fixed piece of Python and numpy work timed in the same turns as the loops: this machine's
    speed at the minute (its slow phases raise it with the cycles), to read the cycle against."""

    def __init__(self):
        self.a = np.zeros(2)

    def block(self, n: int) -> np.ndarray:
        out = np.empty(n)
        a = self.a
        for i in range(n):
            t0 = time.perf_counter()
            x = 0.0
            for j in range(100):
                x += a[j & 1] * 0.5 + j
            out[i] = time.perf_counter() - t0
        return out


def _interleaved(runs: dict[str, Any], n: int, block: int = 250) -> tuple[dict[str, tuple[np.ndarray, float]],
                                                                          np.ndarray]:
    """Each run's host cycles, n of them in blocks taken in turns, and the machine's reference
    work timed in the same turns: the runs see the same minutes of this shared machine (its slow
    phases double every cycle for minutes; one protocol after the other compared those minutes,
    not the protocols)."""
    loops = {name: _HostCycle(run) for name, run in runs.items()}
    ref = _Reference()
    try:
        samples: dict[str, list[np.ndarray]] = {name: [] for name in runs}
        refs = []
        for _ in range(max(1, n // block)):
            for name, hc in loops.items():
                samples[name].append(hc.block(block))
            refs.append(ref.block(block // 5))
        out = {name: (np.concatenate(samples[name]), hc.simulated / hc.wall) for name, hc in loops.items()}
        return out, np.concatenate(refs)
    finally:
        for hc in loops.values():
            hc.close()


def bench_cycle(t: Table, quick: bool) -> None:
    """The host side of one cycle, lockstep: what a robot PC spends (decode, estimate, control,
    safety, encode, send), apart from the simulated drives' firmware work, which on hardware runs
    in the drives (on the simulated bus it runs inside send). The protocols in turns, 250 cycles
    at a time."""
    n = 2000 if quick else 10000
    runs = {proto: _run_cfg(bundle.shipped_run, **{"loop.clock": "lockstep", "case.duration": 1e6})
            for proto, bundle in PROTOCOLS.items()}
    cycles, ref = _interleaved(runs, n)
    ref_us = float(np.median(ref)) * 1e6
    t.add("host cycle (lockstep)", "machine: a fixed reference work, median", ref_us, "us",
          "timed in the same turns; a slow phase of this machine raises it with the cycles")
    for proto, (host, speed) in cycles.items():
        t.add("host cycle (lockstep)", f"{proto}, 2 joints: host side median", np.median(host) * 1e6, "us",
              "goal <= 50 us; protocols in turns")
        t.add("host cycle (lockstep)", f"{proto}, 2 joints: host side median / reference work",
              np.median(host) * 1e6 / ref_us, "ratio", "reads across runs on machines of one kind")
        t.add("host cycle (lockstep)", f"{proto}, 2 joints: host side p99", np.percentile(host, 99) * 1e6, "us")
        t.add("lockstep CAN loop", f"{proto}: simulated s per wall s", speed, "x", "incl. the simulated drives")
    run = _run_cfg("arm12", **{"loop.clock": "lockstep", "case.duration": 1e6})
    (host, _), = _interleaved({"arm12": run}, n // 4)[0].values()
    t.add("host cycle (lockstep)", "cia402, 12 joints on 4 buses: host side median", np.median(host) * 1e6, "us",
          "goal <= 150 us")
    t.add("host cycle (lockstep)", "cia402, 12 joints on 4 buses: host side p99", np.percentile(host, 99) * 1e6, "us")


def bench_realtime(t: Table, quick: bool) -> None:
    """The default run on the wall clock: cycle time and overruns, and the simulator in a process of its own
    (paper_2dof_proc). Interleaved: ROUNDS turns of each in turn, so that the three see the same
    minutes of this shared machine (its wake latency changes from one minute to the next, and one
    run after the other compared those minutes, not the code: 0.66x to 12x in two bench runs)."""

    rounds, seconds = (1, 5.0) if quick else (6, 10.0)
    variants: list[tuple[str, str, dict[str, Any]]] = [
        ("default run", "default", {}),
        ("default run, simulator in its own process", "default", {"robot": "../robots/paper_2dof_proc.yaml"}),
        ("arm12 run (12 joints, 4 buses)", "arm12", {})]
    agg: dict[str, dict[str, Any]] = {
        label: {"hist": {p: Histogram(p) for p in ("cycle", "host_cycle", "wake")}, "overruns": 0, "faults": [],
                "work": None}
        for label, _, _ in variants}
    for _ in range(rounds):
        for label, name, ov in variants:
            a = agg[label]
            L = launch(_run_cfg(name, **{"case.duration": 1e6, **ov}))
            try:
                L.loop.run(duration=seconds)
                st = L.loop.stats
                for name, h in a["hist"].items():
                    h.merge(st.hist[name])
                a["overruns"] += st.overruns
                if L.loop.safety.fault is not None:
                    a["faults"].append(str(L.loop.safety.fault)[:100])
                sims = [s for s in L.sims if hasattr(s, "work_s")]
                if sims:                      # an in-process simulator (a SimProcess's works elsewhere)
                    a["work"] = (a["work"] or 0.0) + sims[0].work_s
            finally:
                L.loop.stop()
                L.close()
    total = rounds * seconds
    name_of = {label: name for label, name, _ in variants}
    per_min = {label: a["overruns"] * 60.0 / total for label, a in agg.items()}
    for label, a in agg.items():
        group = f"real time ({label})"
        cyc, host, wake = a["hist"]["cycle"], a["hist"]["host_cycle"], a["hist"]["wake"]
        t.add(group, "cycle (read..write) p50", cyc.percentile(50) * 1e6, "us",
              f"{rounds} x {seconds:g} s, interleaved")
        t.add(group, "cycle (read..write) p99", cyc.percentile(99) * 1e6, "us",
              "incl. the in-process simulator's work done in the loop's reads")
        t.add(group, "host side of the cycle p50", host.percentile(50) * 1e6, "us",
              "the cycle without the simulated robot's work (what a robot PC spends)")
        t.add(group, "host side of the cycle p99", host.percentile(99) * 1e6, "us",
              "goal <= 250 us" if name_of[label] == "default" else "")
        t.add(group, "wake p99", wake.percentile(99) * 1e6, "us")
        note = f"{a['overruns']} in {total:g} s; an overrun = a wake after the next SYNC"
        t.add(group, "overruns per minute", per_min[label], "1/min", note)
        t.add(group, "faults", float(len(a["faults"])), "count", "; ".join(a["faults"]))
        if a["work"] is not None:
            t.add(group, "simulated drives' work per period", a["work"] / total * 1e3, "us",
                  "in the simulator's thread and in reads that catch it up; on hardware: in the drives")


def bench_wake(t: Table, quick: bool) -> None:
    seconds = 2.0 if quick else 10.0
    n = int(seconds * 1000)
    for wake in ("sleep", "spin"):
        c = WallClock(wake, 0.0002)
        lat = np.empty(n)
        t0 = time.monotonic() + 0.01
        for k in range(n):
            d = t0 + k * 0.001
            lat[k] = c.sleep_until(d) - d
        end = time.monotonic()
        drift = (end - t0) - (n - 1) * 0.001
        for p, name in ((50, "p50"), (99, "p99"), (99.9, "p99.9")):
            t.add("wake latency 1 kHz", f"absolute {wake}: {name}", np.percentile(lat, p) * 1e6, "us")
        t.add("wake latency 1 kHz", f"absolute {wake}: max", lat.max() * 1e6, "us")
        t.add("wake latency 1 kHz", f"absolute {wake}: drift over {seconds:g} s", drift * 1e3, "ms",
              "last wake - first - (N-1) T")
    lat = np.empty(n)
    t0 = time.monotonic()
    prev = t0
    for k in range(n):
        time.sleep(0.001)
        now = time.monotonic()
        lat[k] = now - prev - 0.001
        prev = now
    drift = (time.monotonic() - t0) - n * 0.001
    t.add("wake latency 1 kHz", "naive time.sleep(T): p50 of period excess", np.percentile(lat, 50) * 1e6, "us")
    t.add("wake latency 1 kHz", "naive time.sleep(T): p99 of period excess", np.percentile(lat, 99) * 1e6, "us")
    t.add("wake latency 1 kHz", f"naive time.sleep(T): drift over {seconds:g} s", drift * 1e3, "ms",
          f"= {100 * drift / seconds:.1f} % slow")


def bench_busload(t: Table, quick: bool) -> None:
    for p in sorted((CONFIGS / "robots").glob("*.yaml")):
        robot = load_section("robot", p)
        for b in bus_loads(robot, 0.001):
            t.add("bus load", f"{p.stem} bus {b.bus} at 1 kHz ({b.frames} frames/cycle)", 100 * b.load, "%",
                  f"worst case of {b.bitrate / 1e3:g} kbit/s")


def bench_recording(t: Table, quick: bool) -> None:
    seconds = 2.0 if quick else 10.0
    # a controller that is stable on the wall clock here (the TDE ones are not: see the issue notes)
    ov = {"controller.type": "pid", "controller.gains": {"kp": [600.0, 200.0], "ki": [300.0, 100.0],
                                                          "kd": [30.0, 8.0], "tau_limit": 200.0},
          "controller.estimation": {}}
    res = {}
    for on in (False, True):
        L = launch(_run_cfg("default", **ov))
        rec = None
        with tempfile.TemporaryDirectory() as tmp:
            try:
                if on:
                    rec = Recorder(Path(tmp) / "b.mcap", L.loop.ring).start()
                L.loop.run(duration=seconds)
                res[on] = (L.loop.stats.hist["wake"].percentile(99), L.loop.stats.overruns)
            finally:
                L.loop.stop()
                if rec:
                    rec.close()
                    size = (Path(tmp) / "b.mcap").stat().st_size
                L.close()
    t.add("recording", "MCAP bytes per second (1 kHz state, zstd chunks)", size / seconds, "B/s")
    t.add("recording", "loop wake p99, recording off", res[False][0] * 1e6, "us", f"{res[False][1]} overruns")
    t.add("recording", "loop wake p99, recording on", res[True][0] * 1e6, "us", f"{res[True][1]} overruns")


def bench_socket(t: Table, quick: bool) -> None:
    """The loop's wake p99 while a client polls `status` over the control socket at 100 Hz."""

    seconds = 2.0 if quick else 10.0
    ov = {"controller.type": "pid", "controller.gains": {"kp": [600.0, 200.0], "ki": [300.0, 100.0],
                                                          "kd": [30.0, 8.0], "tau_limit": 200.0},
          "controller.estimation": {}}
    for polled in (False, True):
        L = launch(_run_cfg("default", **ov))
        with tempfile.TemporaryDirectory() as tmp:
            path = str(Path(tmp) / "s.sock")

            d = Daemon(None, L.loop.run_cfg)
            d.loop = L.loop
            srv = ControlServer(path, d.handle).start()

            def refresh(d: Daemon = d) -> None:
                for _ in range(int(seconds * 10) + 20):
                    d._refresh_status()
                    time.sleep(0.1)
            refresher = threading.Thread(target=refresh, daemon=True)
            refresher.start()      # the daemon's supervisor refreshes the snapshot at 10 Hz
            # the client is another process, as `cdr-rt status` or a dashboard would be
            code = ("import sys, time\nfrom cdr_rt.service.daemon import request\nn = 0\nnxt = time.monotonic()\n"
                    f"end = nxt + {seconds}\n"
                    "while time.monotonic() < end:\n"
                    f"    request({path!r}, {{'cmd': 'status'}})\n    n += 1\n    nxt += 0.01\n"
                    "    time.sleep(max(0.0, nxt - time.monotonic()))\nprint(n)\n")

            proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) if polled else None
            try:
                L.loop.run(duration=seconds)
            finally:
                polls = [int(proc.communicate(timeout=30)[0] or 0)] if proc else [0]
                srv.close()
                L.loop.stop()
                L.close()
        h = L.loop.stats.hist
        label = f"status polled at 100 Hz ({polls[0]} replies)" if polled else "no client"
        t.add("control socket", f"loop wake p99, {label}", h["wake"].percentile(99) * 1e6, "us",
              f"{L.loop.stats.overruns} overruns in {seconds:g} s")


def bench_sweep(t: Table, quick: bool) -> None:
    n, dur = (100, 2.0) if quick else (1000, 20.0)
    base = with_overrides(_run_cfg("study_case1"), {"case.duration": dur})
    params = [S.Param.parse("controller.gains.kp=40:120:10"), S.Param.parse(f"controller.gains.ki=2:10:{n // 10}")]
    overrides = S.grid(params)
    seeds = S.trial_seeds(0, len(overrides))
    workers = os.cpu_count() or 1
    with cf.ProcessPoolExecutor(max_workers=workers) as ex:
        t0 = time.perf_counter()
        S.execute(base, overrides, seeds, ex, batch=max(1, len(overrides) // (4 * workers)))
        wall = time.perf_counter() - t0
    k = 3
    t0 = time.perf_counter()
    for i in range(k):
        simulate(with_overrides(base, overrides[i]), record=False)
    single = (time.perf_counter() - t0) / k
    t.add("sweep", f"{len(overrides)}-trial sweep, {dur:g} s case 1 each, local pool ({workers} workers)",
          len(overrides) * dur / wall, "sim s/wall s", f"{wall:.1f} s wall")
    t.add("sweep", "trials per minute, local pool", 60 * len(overrides) / wall, "trials/min")
    t.add("sweep", "sweep / looped single runs (wall per trial)", (wall / len(overrides)) / single, "ratio",
          "lower is better")


SECTIONS = [bench_controllers, bench_plant, bench_sweep, bench_cia402_vs_canopen, bench_protocol_codecs, bench_cycle,
            bench_realtime, bench_wake, bench_busload, bench_recording, bench_socket]


def main(quick: bool = False, json_path: str | None = None, markdown: bool = True) -> int:
    logging.basicConfig(level=logging.ERROR)
    t = Table()
    start = time.monotonic()
    print(f"cdr-rt bench{' --quick' if quick else ''}: {platform.node()} {platform.machine()} "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}", flush=True)
    for section in SECTIONS:
        section(t, quick)
    took = time.monotonic() - start
    print(f"took {took:.1f} s")
    meta = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}",
            "python": platform.python_version(), "numpy": np.__version__,
            "command": "cdr-rt bench" + (" --quick" if quick else ""), "seconds": round(took, 1)}
    if json_path:
        Path(json_path).write_text(json.dumps({"meta": meta, "rows": t.rows}, indent=1))
    if markdown and not quick:
        write_markdown(t, meta, ROOT / "BENCHMARKS.md")
    return 0


def write_markdown(t: Table, meta: dict, path: Path) -> None:
    lines = ["# Benchmarks", "",
             f"Generated by `{meta['command']}` (`make bench`) on {meta['date']}; it took {meta['seconds']} s.",
             f"Machine: {meta['machine']}; Python {meta['python']}, numpy {meta['numpy']}.",
             "This machine is shared and noisy: compare rows of one run, not across runs.", "",
             "| group | measurement | value | unit | note |", "| --- | --- | ---: | --- | --- |"]
    for r in t.rows:
        lines.append(f"| {r['group']} | {r['name']} | {r['value']:.4g} | {r['unit']} | {r['note']} |")
    path.write_text("\n".join(lines) + "\n")
