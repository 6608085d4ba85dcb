"""`cdr-rt faults`: every fault scenario on each protocol, in lockstep simulation, one table.

Expected outcomes: isolated frame loss, duplicates and one-period jitter ride through with a
tracking RMS within 10 % of the clean run; loss past the feedback watchdog, corrupted values
that decode to non-finite or out-of-range numbers, drive faults, silent or rebooting drives,
and an overrun streak reach the safe state within 2 cycles of detection, with no torque above
the limit after it and no motion until an explicit reset. An encoder spike may do either, but
never produces a torque above the limit.

Issue 18 adds the faults the loop cannot react to by commanding, because the loop or the bus
under it is what failed: a host frozen past the drives' timeouts, a bus-off interface, a
babbling node that starves the bus. There the drives must reach their safe state on their own
drive-side timeouts ("safe state (drive-side timeout)": judged by the simulated drives'
truth, sim_bus.faults.DriveWatch, each within its timeout of the fault); and the faults the
supervision monitors (cdr_rt.rt.supervision) detect: error frames, error-passive, bus overload,
a second master, a frozen position under a live velocity, a drive in current limit, a slack
cable. Real-time rows over socketcand, in separate processes: the bus vanishing, and the
daemon killed (SIGKILL) or frozen (SIGSTOP) mid-motion with the time to the drives' safe state
measured per protocol, then a fresh daemon bringing them up without a jump.

Every row runs a bus spy: not one frame with a non-finite or over-limit torque leaves the
service (TorqueSpy decodes every command frame it sends).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import yaml

from cdr_rt.config import BusConfig, load_run, load_section
from cdr_rt.rt.safety import BUS_ERROR, DRIVER_FAULT, STALE_FEEDBACK
from cdr_rt.rt.supervision import (
    BUS_ERROR_RATE,
    BUS_OFF,
    BUS_OVERLOAD,
    HOST_STALL,
    POSITION_VELOCITY_MISMATCH,
    SECOND_MASTER,
    TORQUE_MISMATCH,
)
from cdr_rt.service.daemon import request
from cdr_rt.service.launch import launch
from cdr_rt.service.paths import configs as _configs
from drivers import cia402, make_driver, mit, odrive
from drivers.watchdogs import drive_timeouts
from sim_bus.faults import DriveWatch, FaultInjector, FaultSpec, is_safe

CONFIGS = _configs()

RUNS = {"cia402": "default", "mit": "sim_mit", "odrive": "sim_odrive"}
RIDE, SAFE, EITHER = "ride through", "safe state", "either, torque within limit"
RIDE_ANY = "ride through, no RMS bound"   # the issue bounds RMS for loss, duplicates and jitter only
SAFE_DRIVE = "safe state (drive-side timeout)"   # our frames cannot reach the drives: their own timeouts act
REALTIME_KINDS = ("bus_vanish", "host_death")

# The MIT motors' firmware CAN timeout (set in their serial menu, documented in the robot file as
# driver.mit.firmware_timeout): the shipped robot has none, and `cdr-rt check` warns about it. The
# rows where only the drives' own timeouts can stop them run with 0.1 s, as the others' defaults.
MIT_TIMEOUT = {f"robot.joints.{j}.driver.mit.firmware_timeout": 0.1 for j in (0, 1)}
# CiA 402 drives report a velocity only with 0x606C mapped (TPDO2)
CIA_VELOCITY = {f"robot.joints.{j}.driver.cia402.velocity_mapped": True for j in (0, 1)}
SKIP = {"loop.overrun_policy": "skip"}     # what the daemon runs with: a stall skips the periods it lost


@dataclass(frozen=True)
class Scenario:
    name: str
    kind: str
    expected: str
    params: dict
    protocols: tuple[str, ...] = ("cia402", "mit", "odrive")
    expected_by: dict | None = None     # protocol -> expected, where it differs
    overrides: dict | None = None       # run-config changes the scenario needs
    params_by: dict | None = None       # protocol -> injector parameters, where they differ
    causes: tuple[str, ...] | None = None   # the fault causes that count as detecting it (None: any)
    duration: float = 3.0               # simulated run [s]
    start: float = 1.5                  # the fault begins [s]
    reset_at: float | None = None       # an explicit reset at this time [s] (after the fault cleared)

    def expect(self, protocol: str) -> str:
        return (self.expected_by or {}).get(protocol, self.expected)

    def params_for(self, protocol: str) -> dict:
        return {**self.params, **(self.params_by or {}).get(protocol, {})}


SCENARIOS = (
    Scenario("isolated frame loss", "loss_random", RIDE, {"rate": 0.01}),
    Scenario("duplicated frames", "duplicate", RIDE, {"rate": 1.0}),
    Scenario("jitter of one period", "jitter", RIDE, {"rate": 0.02}),
    # drivers drop a frame older than the newest accepted (its timestamp): a reorder is a lost frame
    Scenario("reordered frames", "reorder", RIDE_ANY, {"rate": 0.02}),
    Scenario("loss past the watchdog", "loss_burst", SAFE, {"duration": 0.02}),
    # MIT replies of the wrong length are not the driver's (dispatch needs 6 or 8 bytes): a lost frame
    Scenario("wrong DLC", "corrupt_dlc", SAFE, {}, expected_by={"mit": RIDE}),
    Scenario("wrong id", "corrupt_id", RIDE, {}),
    Scenario("garbage payload (non-finite / out of range)", "corrupt_payload", SAFE, {}),
    Scenario("stuck encoder", "stuck_encoder", SAFE, {}),
    Scenario("encoder spike", "encoder_spike", EITHER, {"counts": 2000}),
    # a robot file whose travel crosses +-P_MAX is refused (cdr-rt check: the reply's position is
    # ambiguous there at a start); at run time, the drive's zero moved under a valid file (the vendor
    # tool re-zeroed it): the reply jumps to just below +P_MAX, and case 1 drives it across
    Scenario("drive's zero moved to +-P_MAX", "encoder_wrap", SAFE, {}, protocols=("mit",)),
    Scenario("drive fault", "drive_fault", SAFE, {}),
    Scenario("drive stops answering", "silent_drive", SAFE, {}),
    Scenario("drive reboots", "reboot", SAFE, {}, protocols=("cia402", "odrive")),
    Scenario("CPU hog (overrun streak)", "cpu_hog", SAFE, {}),
    # ---- issue 18: the host and the bus fail under the loop (lockstep)
    Scenario("host frozen 300 ms (past the drive timeouts)", "host_freeze", SAFE_DRIVE, {"stall": 0.3},
             overrides={**MIT_TIMEOUT, **SKIP}, causes=(HOST_STALL, DRIVER_FAULT), duration=1.2, start=0.5),
    Scenario("host stalls 50 ms (within the drive timeouts)", "host_freeze", RIDE_ANY, {"stall": 0.05},
             overrides={**MIT_TIMEOUT, **SKIP}, duration=1.2, start=0.5),
    Scenario("isolated error frames", "error_frames", RIDE_ANY, {"count": 3, "interval": 0.1},
             duration=1.2, start=0.5),
    Scenario("error-frame burst (2000/s)", "error_frames", SAFE, {"interval": 0.0005}, causes=(BUS_ERROR_RATE,),
             duration=1.0, start=0.5),
    Scenario("interface error-passive for 0.3 s", "error_passive", RIDE_ANY, {"duration": 0.3},
             duration=1.2, start=0.5),
    # bus-off: nothing of ours reaches the drives (their timeouts stop them); the interface restarts
    # after 0.3 s (restart-ms): still no motion until the explicit reset at 1.2 s
    Scenario("interface bus-off, restarts, reset", "bus_off", SAFE_DRIVE, {"duration": 0.3},
             overrides=MIT_TIMEOUT, causes=(BUS_OFF, BUS_ERROR), duration=1.8, start=0.5, reset_at=1.2),
    # a babbling node above every id of ours (MIT motors listen on 0x001: there it takes 0x000)
    Scenario("babbling node at the full bus rate", "babble", SAFE_DRIVE, {"load": 1.0, "data": bytes(8)},
             overrides=MIT_TIMEOUT, params_by={"mit": {"frame_id": 0x000}},
             causes=(STALE_FEEDBACK, BUS_OVERLOAD), duration=1.0, start=0.5),
    # ... that stops after 0.3 s: no motion until the explicit reset at 1.2 s, which resumes
    Scenario("babbling node stops, reset", "babble", SAFE_DRIVE, {"load": 1.0, "data": bytes(8), "duration": 0.3},
             overrides=MIT_TIMEOUT, params_by={"mit": {"frame_id": 0x000}},
             causes=(STALE_FEEDBACK, BUS_OVERLOAD), duration=1.8, start=0.5, reset_at=1.2),
    Scenario("babbling node at 35 % of the bus", "babble", SAFE, {"load": 0.35, "data": bytes(8)},
             params_by={"mit": {"frame_id": 0x000}}, causes=(BUS_OVERLOAD,), duration=1.0, start=0.5),
    # ---- a second master
    Scenario("second master's SYNC", "foreign_frames", SAFE,
             {"frame_id": cia402.SYNC_ID, "data": b"", "interval": 0.001}, protocols=("cia402",),
             causes=(SECOND_MASTER,), duration=1.0, start=0.5005),
    Scenario("second master's NMT (start all nodes)", "foreign_frames", SAFE,
             {"frame_id": cia402.NMT, "data": bytes([cia402.NMT_START, 0]), "count": 1}, protocols=("cia402",),
             causes=(SECOND_MASTER,), duration=1.0, start=0.5),
    Scenario("second master sends our commands", "second_master", SAFE, {}, causes=(SECOND_MASTER,),
             duration=1.0, start=0.5),
    # ---- numbers from a drive that still talks
    Scenario("position frozen, velocity live", "position_frozen", SAFE, {}, overrides=CIA_VELOCITY,
             causes=(POSITION_VELOCITY_MISMATCH,), duration=1.0, start=0.5),
    # ODrive's cyclic frames carry no torque: the mismatch cannot be seen there (docs/reliability.md)
    Scenario("drive in current limit (3 N m)", "current_limit", SAFE, {"limit": 3.0}, protocols=("cia402", "mit"),
             causes=(TORQUE_MISMATCH,), duration=1.0, start=0.5),
    # the drive's velocity from its motor encoder, its position from the joint's: the motor runs, the link falls
    Scenario("cable goes slack (motor-side velocity)", "cable_slack", SAFE, {"factor": 0.0}, overrides=CIA_VELOCITY,
             causes=(POSITION_VELOCITY_MISMATCH,), duration=1.0, start=0.5),
)


class TorqueSpy:
    """Decodes every torque command the service sends (a BusIO tap, or frames a second socketcand
    client sees): counts the frames whose torque is non-finite or beyond the joint's limit."""

    def __init__(self, drivers, limits):
        self.decoders: dict[int, tuple[int, Any]] = {}
        self.limit = [float(lim) + max(d.torque_resolution(), 1e-9) for d, lim in zip(drivers, limits, strict=True)]
        for i, d in enumerate(drivers):
            if d.protocol == "cia402":
                self.decoders[cia402.RPDO1 + d.node_id] = (i, self._cia402(d))
            elif d.protocol == "mit":
                self.decoders[d.node_id] = (i, self._mit(d))
            elif d.protocol == "odrive":
                self.decoders[odrive.arb_id(d.node_id, odrive.SET_INPUT_TORQUE)] = (i, self._odrive(d))
        self.frames = 0
        self.bad: list[str] = []
        self.max_abs = [0.0] * len(drivers)

    @staticmethod
    def _cia402(d):
        def torque(data: bytes) -> float | None:
            if len(data) != 4:
                return None
            _, permille = cia402.decode_rpdo1(data)
            return d.units.joint_torque(permille / 1000.0 * d.rated)
        return torque

    @staticmethod
    def _mit(d):
        def torque(data: bytes) -> float | None:
            if len(data) != 8 or bytes(data) in mit.MAGIC:
                return None
            _, _, kp, kd, t = mit.unpack_command(bytes(data), d.r)
            if kp or kd:            # position gains on: the torque is not the command alone
                return math.inf
            return d.units.joint_torque(t)
        return torque

    @staticmethod
    def _odrive(d):
        def torque(data: bytes) -> float | None:
            return d.units.joint_torque(odrive.decode_input_torque(bytes(data))) if len(data) >= 4 else None
        return torque

    def __call__(self, msg, received: bool = False) -> None:
        if received or msg.is_error_frame:
            return
        dec = self.decoders.get(msg.arbitration_id)
        if dec is None:
            return
        i, decode = dec
        tau = decode(bytes(msg.data))
        if tau is None:
            return
        self.frames += 1
        if not math.isfinite(tau) or abs(tau) > self.limit[i]:
            if len(self.bad) < 20:
                self.bad.append(f"joint {i}: {tau} N m in 0x{msg.arbitration_id:03X} {bytes(msg.data).hex(' ')}")
            else:
                self.bad.append("...")
        elif abs(tau) > self.max_abs[i]:
            self.max_abs[i] = abs(tau)

    def summary(self) -> dict[str, Any]:
        return {"spy_frames": self.frames, "spy_bad": len(self.bad), "spy_bad_frames": self.bad[:5],
                "spy_max_torque": max(self.max_abs, default=0.0)}


def _run(protocol: str, duration: float, overrides: dict | None = None):
    return load_run(CONFIGS / "runs" / f"{RUNS[protocol]}.yaml",
                    {"loop.clock": "lockstep", "case.duration": duration, "loop.overrun_policy": "fault",
                     "loop.overrun_fault_after": 5, **(overrides or {})})


HARNESS_KINDS = ("cpu_hog", "none", "host_freeze")    # done to the clock here, not by an injector


def run_scenario(sc: Scenario | None, protocol: str, duration: float | None = None, start: float | None = None,
                 seed: int = 0) -> dict[str, Any]:


    duration = (sc.duration if sc else 3.0) if duration is None else duration
    start = (sc.start if sc else 1.5) if start is None else start
    L = launch(_run(protocol, duration, sc.overrides if sc else None))
    loop, sim = L.loop, L.sims[0]
    inj = None
    params = sc.params_for(protocol) if sc else {}
    T = loop.T
    try:
        if sc is not None and sc.kind not in HARNESS_KINDS:
            spec = FaultSpec(sc.kind, start=start, seed=seed, **params)
            inj = FaultInjector(sim, spec)
        watch = DriveWatch(sim)
        spy = TorqueSpy(loop.drivers, loop.safety.tau_max)
        for io in loop.buses.values():
            io.taps.append(spy)
        loop.start()
        loop.begin()
        lim = loop.safety.tau_max
        K = int(round(duration / T))
        s2, n = np.zeros(loop.n), 0
        tau_after = 0.0
        moved_after_safe = False
        real_sleep = loop.clock.sleep_until
        frozen = False
        reset: str | None = None
        reset_t = None
        safe_cycle = None
        for _ in range(K):
            t = sim.t            # the fault's start is simulated (world) time, as the injectors' is
            if sc is not None and sc.kind == "cpu_hog" and t >= start:
                loop.clock.sleep_until = lambda d: real_sleep(d) + 1.5 * T  # type: ignore[method-assign, assignment]  # every wake late
            if sc is not None and sc.kind == "host_freeze" and t >= start and not frozen:
                frozen = True
                stall = params["stall"]

                def late(d, stall=stall):      # one wake `stall` late: the plant runs on meanwhile
                    loop.clock.sleep_until = real_sleep
                    return real_sleep(d + stall)
                loop.clock.sleep_until = late  # type: ignore[method-assign]
            if sc is not None and sc.reset_at is not None and reset is None and sim.t >= sc.reset_at:
                reset_t = sim.t
                try:
                    reset = loop.reset_fault()
                except Exception as exc:  # reported in the row, judged as not running after it
                    reset = f"reset failed: {type(exc).__name__}: {exc}"
            loop.cycle()
            f = loop.safety.fault
            if safe_cycle is None and reset is None and loop.safe_since_cycle is not None:
                safe_cycle = loop.safe_since_cycle
            if f is None and loop.k * T >= 1.0 and reset is None:
                e = loop.ref.q - sim.q
                s2 += e * e
                n += 1
            if sim.t >= start:     # the torque the drives apply from the injection on
                tau_after = max(tau_after, float(np.max(np.abs([tw.joint_torque() for tw in sim.twins]))))
            if f is not None and reset is None and sc is not None and sc.expect(protocol) != SAFE_DRIVE:
                if loop.safe_since_cycle is not None and loop.k > loop.safe_since_cycle + 2:
                    moved_after_safe |= not all(is_safe(tw) for tw in sim.twins)
        f = loop.safety.fault
        first = loop.safety.faults_seen[0] if loop.safety.faults_seen else None
        rms = np.degrees(np.sqrt(s2 / max(n, 1)))
        out = {"fault": None if first is None else first.cause, "fault_cycle": None if first is None else first.cycle,
               "fault_detail": None if first is None else first.detail,
               "safe_cycle": safe_cycle,
               "tau_after": tau_after, "limit": float(lim.max()),
               "moved_after_safe": moved_after_safe, "rms_deg": rms.tolist(),
               "frames_lost": 0 if inj is None else inj.dropped,
               "injected": 0 if inj is None else inj.injected,
               "monitors": loop.status()["monitors"], **spy.summary()}
        # the drives' own truth: when each reached its safe state after the fault began, and whether
        # any produced torque again before the explicit reset
        timeouts = [t_.seconds for t_ in drive_timeouts(loop.run_cfg.robot, T)]
        safe_t = watch.safe_times(after=start)
        until = reset_t if reset_t is not None else math.inf
        out["drive_timeouts_s"] = timeouts
        out["drive_safe_s"] = [None if s_ is None else s_ - start for s_ in safe_t]
        out["reenabled_before_reset"] = any(
            e["t"] < until and safe_t[e["index"]] is not None and e["t"] > safe_t[e["index"]]
            for e in watch.enabled_after(start))
        if reset is not None:
            out["reset"] = reset
            out["running_after_reset"] = loop.state == "running" and all(d.enabled for d in loop.drivers)
            out["fault_after_reset"] = None if f is None else str(f)
        return out
    finally:
        loop.stop()
        for io in loop.buses.values():        # a bus an explicit reset reopened is not among L.buses
            if all(io.bus is not b for b in L.buses.values()):
                io.bus.shutdown()
        L.close()


def run_bus_vanish(protocol: str = "cia402", port: int | None = None) -> dict[str, Any]:
    """Real time over socketcand: the server is killed mid-run, then comes back.

    Expected: the safe state on the service side within 2 cycles of detecting the loss, no
    motion when the server returns, and motion again only after an explicit reset (which
    reconnects and brings the drives up again).
    """


    if port is None:
        with socket.socket() as s_:
            s_.bind(("127.0.0.1", 0))
            port = s_.getsockname()[1]
    cfg = CONFIGS / "runs" / f"{RUNS[protocol]}.yaml"

    def serve():
        p = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(cfg), "--port", str(port)],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        if "socketcand" not in p.stdout.readline():
            raise RuntimeError("cdr-sim serve did not start")
        return p

    # Across two processes over TCP on a shared 2-vCPU machine a SYNC's answer is sometimes 5-10 ms
    # late (either process not scheduled): the scenario is about the bus vanishing, so the feedback
    # watchdog gets the slack of that path (30 periods), not the 5 of an in-process or real bus.
    run = _run(protocol, 1e6, {"safety.feedback_timeout_cycles": 30})
    pid = load_section_pid()
    run = dataclasses.replace(run, controller=pid, loop=dataclasses.replace(run.loop, clock="realtime",
                                                                              overrun_policy="skip"))
    buses = {n: BusConfig(interface="socketcand", channel=b.channel,
                          options={"host": "127.0.0.1", "port": port, "tcp_tune": True})
             for n, b in run.robot.buses.items()}
    run = dataclasses.replace(run, robot=dataclasses.replace(run.robot, buses=buses))
    server = serve()
    L = launch(run)
    loop = L.loop
    th = threading.Thread(target=loop.run, daemon=True)
    out: dict[str, Any] = {}
    try:
        th.start()
        _wait(lambda: loop.state == "running" and loop.k >= 500, 15, "the loop running for 500 cycles")
        k_kill = loop.k
        server.kill()
        server.wait()
        # the fault latches in a cycle's read phase, the reaction later in the same cycle
        _wait(lambda: loop.safe_since_cycle is not None, 5, "the safe state after the bus vanished")
        f = loop.safety.fault
        out.update(fault=None if f is None else f.cause, fault_cycle=None if f is None else f.cycle,
                   safe_cycle=loop.safe_since_cycle, cycles_after_kill=None if f is None else f.cycle - k_kill)
        server = serve()                      # the bus comes back
        k_back = loop.k
        _wait(lambda: loop.k >= k_back + 1000, 15, "1000 cycles with the bus back")   # an observation window
        out["still_faulted_after_return"] = loop.safety.fault is not None and loop.state == "faulted"
        fut = loop.call_in_loop(loop.reset_fault)
        # bounded: a reconnect that cannot complete fails the reset with its reason (drivers.session)
        out["reset"] = fut.result(timeout=30)
        _wait(lambda: loop.k >= 500 or loop.safety.fault is not None, 15, "500 cycles after the reset")
        out["running_after_reset"] = loop.state == "running" and all(d.enabled for d in loop.drivers)
        out["fault_after_reset"] = None if loop.safety.fault is None else str(loop.safety.fault)
    finally:
        loop.request_stop()
        th.join(10)
        loop.stop()
        L.close()
        server.kill()
    return out


def _wait(pred, timeout: float, what: str, alive=None):
    """Poll a condition of a running scenario until it holds (returns its value); a scenario that
    cannot reach it fails with its name (and at once if the process it waits on exited)."""

    end = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if alive is not None and alive.poll() is not None:
            raise RuntimeError(f"the process exited (code {alive.returncode}) before {what}")
        if time.monotonic() > end:
            raise TimeoutError(f"no {what} within {timeout:g} s")
        time.sleep(0.005)


def load_section_pid():
    return load_section("controller", CONFIGS / "controllers" / "pid.yaml", 2)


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


# ====================================================================== real time, across processes
ROBOTS = {"cia402": "paper_2dof", "mit": "paper_2dof_mit", "odrive": "paper_2dof_odrive"}
# What the real-time host-death rows must show on this machine (5-70 ms stalls of either process):
KILL_SLACK_S = 0.08     # kill -> safe state, beyond the drive-side timeout (the server may stamp the last frame late)
# A fresh daemon's first second: its largest joint step per period must stay below the case's own top speed
# (case 1: 31 deg/s, 0.031 deg per period) with margin, and the joint must not go anywhere (a rush to a
# stale target, a replayed command) beyond the sag of a controller taking the load off the brake.
STEP_DEG = 0.05
SAG_DEG = 2.0
BLIP_S = 0.01           # the one stale command a SIGSTOP mid-cycle lets out after SIGCONT, until the next cycle


def _free_port() -> int:
    with socket.socket() as s_:
        s_.bind(("127.0.0.1", 0))
        return s_.getsockname()[1]


class _Served:
    """`cdr-sim serve --watch` in its own process, and what it reports of the drives (read in a thread)."""

    def __init__(self, run_file: Path, port: int, log: Path):
        self._log = open(log, "w")          # noqa: SIM115 - open for the server's lifetime, closed in close()
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(run_file), "--port", str(port),
                                      "--watch", "--watch-interval", "0.05"],
                                     stdout=subprocess.PIPE, stderr=self._log, text=True)
        assert self.proc.stdout is not None
        self._out = self.proc.stdout
        first = self._out.readline()
        if "socketcand" not in first:
            self.close()
            raise RuntimeError(f"cdr-sim serve did not start ({first.strip()!r}; see {log})")
        self.events: list[dict] = []
        self.state: dict | None = None
        self.states: list[dict] = []          # every state line (20 per second)
        threading.Thread(target=self._read, name="served-watch", daemon=True).start()
        _wait(lambda: self.state is not None, 10.0, "a state line from cdr-sim serve --watch", alive=self.proc)

    def q(self) -> list[float]:
        """Every joint's position now [deg] (the newest state line)."""
        assert self.state is not None
        return list(self.state["q_deg"])

    def _read(self) -> None:
        for line in self._out:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if ev.get("watch") == "state":
                self.state = ev
                self.states.append(ev)
            else:
                self.events.append(ev)

    def moved(self, since: float, q0: list[float]) -> list[float]:
        """The largest distance of each joint from q0 in the state lines since host-clock time `since`."""
        rows = [s_["q_deg"] for s_ in self.states if s_["monotonic"] >= since]
        return [max((abs(r[i] - q0[i]) for r in rows), default=0.0) for i in range(len(q0))]

    def since(self, mark: int, kind: str) -> list[dict]:
        return [e for e in self.events[mark:] if e.get("watch") == kind]

    def first_per_joint(self, mark: int, kind: str, n: int) -> list[dict | None]:
        out: list[dict | None] = [None] * n
        for e in self.since(mark, kind):
            if out[e["index"]] is None:
                out[e["index"]] = e
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except Exception:  # pragma: no cover - a server that ignores SIGTERM
                self.proc.kill()
        self._log.close()


class _Daemon:
    """`cdr-rt run RUN.yaml` in its own process, asked over its control socket."""

    def __init__(self, run_file: Path, sock: Path, log: Path):
        self.sock = str(sock)
        self._log = open(log, "w")
        self.log_path = log
        self.proc = subprocess.Popen([sys.executable, "-m", "cdr_rt.cli", "run", str(run_file)],
                                     stdout=subprocess.DEVNULL, stderr=self._log)

    def status(self, timeout: float = 1.0) -> dict | None:
        try:
            return request(self.sock, {"cmd": "status"}, timeout=timeout)
        except (OSError, ValueError):
            return None

    def wait_cycles(self, cycles: int, timeout: float) -> dict:
        def running():
            st = self.status()
            return st if st and st.get("state") == "running" and st.get("cycle", 0) >= cycles else None
        return _wait(running, timeout, f"the daemon running for {cycles} cycles (log: {self.log_path})",
                     alive=self.proc)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGCONT)
                self.proc.terminate()
                self.proc.wait(15)
            except Exception:  # pragma: no cover - a daemon that does not stop
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


class _SocketcandSpy:
    """A second socketcand client on the simulated bus: every frame the daemon sends passes the spy."""

    def __init__(self, channel: str, port: int, spy: TorqueSpy):
        # python-can's socketcand client warns on every frame split across two TCP reads
        logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
        self.bus = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)
        self.spy = spy
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="socketcand-spy", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except can.CanError:
                return
            if msg is not None:
                self.spy(msg, False)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.bus.shutdown()


def host_death_runs(protocol: str, tmp: Path, port: int) -> tuple[Path, Any]:
    """The server's run file, and a maker of the daemon's: the shipped robot over socketcand (MIT with its
    firmware timeout set), PID (robust on this machine's wall clock), the feedback watchdog's slack for
    a path across two processes (as run_bus_vanish)."""

    robot = yaml.safe_load((CONFIGS / "robots" / f"{ROBOTS[protocol]}.yaml").read_text())
    if protocol == "mit":
        for j in robot["joints"]:
            j["driver"].setdefault("mit", {})["firmware_timeout"] = 0.1
    controller = str(CONFIGS / "controllers" / "pid.yaml")
    case1 = str(CONFIGS / "cases" / "case1.yaml")
    server = tmp / "serve.yaml"
    # case 1's initial state, without its disturbance: a joint nothing holds (MIT's timeout leaves it limp)
    # comes to rest hanging, instead of swinging on for ever under the sine
    served_case = {**yaml.safe_load((CONFIGS / "cases" / "case1.yaml").read_text()), "disturbance": {"amplitude": 0.0}}
    server.write_text(yaml.safe_dump({"robot": robot, "controller": controller, "case": served_case,
                                      "loop": {"period": 0.001, "clock": "realtime"}}))
    daemon_robot = json.loads(json.dumps(robot))
    for b in daemon_robot["buses"].values():
        b.update(interface="socketcand", options={"host": "127.0.0.1", "port": port, "tcp_tune": True})

    def daemon_run(name: str, hold_deg: list[float] | None = None) -> tuple[Path, Path]:
        """hold_deg: hold there for 1.5 s, then a smooth 10 deg step (a fresh daemon starting where the
        drives stopped); None: case 1 from its start."""
        if hold_deg is None:
            case: Any = case1
        else:
            case = {"name": "hold-then-step", "reference": {
                "type": "step", "offset_deg": [round(q, 4) for q in hold_deg], "amplitude_deg": 10.0,
                "step_time": 1.5, "prefilter": {"type": "crit3", "bandwidth_hz": 2.0}}}
        sock = tmp / f"{name}.sock"
        run = tmp / f"{name}.yaml"
        run.write_text(yaml.safe_dump({"robot": daemon_robot, "controller": controller, "case": case,
                                       "loop": {"period": 0.001, "clock": "realtime"},
                                       "safety": {"reaction": "disable", "feedback_timeout_cycles": 30},
                                       "daemon": {"socket": str(sock)}}))
        return run, sock

    return server, daemon_run


def run_host_death(protocol: str = "cia402", workdir: str | Path | None = None) -> dict[str, Any]:
    """Real time, three processes: `cdr-sim serve --watch`, the daemon (`cdr-rt run` over socketcand),
    and this one (a socketcand spy on every torque frame, the control socket, the watch lines).

    1. SIGSTOP the daemon mid-motion: every drive must reach its safe state on its drive-side
       timeout (measured from the signal, and from the last frame the drive heard); after SIGCONT
       the daemon latches a fault and no drive produces torque again.
    2. A fresh daemon brings the drives up from there (the largest joint step and displacement
       in its first second), moves, and is SIGKILLed mid-motion: the drives' safe state again.
    3. Another fresh daemon comes up after the kill, without a jump.
    """



    tmp_ctx = tempfile.TemporaryDirectory(prefix="cdr-host-death-") if workdir is None else None
    tmp = Path(tmp_ctx.name) if tmp_ctx is not None else Path(str(workdir))
    tmp.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    server_run, daemon_run = host_death_runs(protocol, tmp, port)
    robot = load_run(server_run).robot
    T = 0.001
    n = robot.n_joints
    timeouts = [t_.seconds for t_ in drive_timeouts(robot, T)]
    spy = TorqueSpy([make_driver(j, T) for j in robot.joints], [j.limits.torque for j in robot.joints])
    out: dict[str, Any] = {"protocol": protocol, "drive_timeouts_s": timeouts, "workdir": str(tmp)}
    served = _Served(server_run, port, tmp / "serve.log")
    watcher = None
    daemons: list[_Daemon] = []

    def every_joint(mark: int, kind: str):
        got = served.first_per_joint(mark, kind, n)
        return got if all(got) else None

    def to_safe(mark: int, t0: float, what: str) -> dict[str, Any]:
        got = _wait(lambda: every_joint(mark, "safe"), 5.0, f"every drive's safe state after {what}")
        return {"to_safe_s": [e["monotonic"] - t0 for e in got], "since_last_rx_s": [e["since_last_rx_s"] for e in got],
                "states": [e["state"] for e in got]}

    def latched(d: _Daemon):
        st = d.status()
        return st if st and st.get("fault") else None

    def first_second(mark: int, d: _Daemon) -> dict[str, Any]:
        wins = _wait(lambda: every_joint(mark, "enabled_window"), 60.0,
                     f"a second of motion after the fresh daemon enabled (log: {d.log_path})", alive=d.proc)
        return {"max_displacement_deg": [w["max_displacement_deg"] for w in wins],
                "max_step_deg": [w["max_step_deg"] for w in wins], "max_torque": [w["max_torque"] for w in wins]}

    def rest(t_signal: float, q0: list[float], got: dict[str, Any]) -> list[float]:
        """Wait until the links are at rest (on their brakes, or, where a drive's safe state leaves
        the joint limp, hanging); record how far they went from q0 since the signal."""
        t0 = time.monotonic()
        seen: list[list[float]] = []
        while True:
            time.sleep(0.05)
            q = served.q()
            seen = (seen + [q])[-10:]
            if len(seen) == 10 and all(max(c) - min(c) < 0.1 for c in zip(*seen, strict=True)):
                break
            if time.monotonic() - t0 > 20.0:
                raise TimeoutError("the links did not come to rest within 20 s")
        got["moved_after_deg"] = served.moved(t_signal, q0)
        got["rest_after_s"] = time.monotonic() - t_signal
        return q

    try:
        watcher = _SocketcandSpy(robot.buses[next(iter(robot.buses))].channel, port, spy)
        # ---- 1. SIGSTOP mid-motion, then SIGCONT
        run, sock = daemon_run("frozen")
        d = _Daemon(run, sock, tmp / "frozen.log")
        daemons.append(d)
        d.wait_cycles(1000, 60.0)
        mark = len(served.events)
        q_stop = served.q()
        t_stop = time.monotonic()
        os.kill(d.proc.pid, signal.SIGSTOP)
        stop = to_safe(mark, t_stop, "SIGSTOP")
        time.sleep(0.2)
        mark = len(served.events)
        t_cont = time.monotonic()
        os.kill(d.proc.pid, signal.SIGCONT)
        st = _wait(lambda: latched(d), 10.0, "a latched fault in the daemon after SIGCONT", alive=d.proc)
        stop["latched_s"] = time.monotonic() - t_cont
        stop["fault"] = st["fault"]["cause"]
        stop["fault_detail"] = st["fault"]["detail"]
        time.sleep(0.5)                          # an observation window: nothing may start again
        stop["reenabled"] = []
        for e in served.since(mark, "enabled"):
            back = [s_["monotonic"] for s_ in served.since(mark, "safe") if s_["index"] == e["index"]
                    and s_["monotonic"] >= e["monotonic"]]
            stop["reenabled"].append({"joint": e["joint"], "after_s": e["monotonic"] - t_cont,
                                      "for_s": (min(back) - e["monotonic"]) if back else None})
        out["sigstop"] = stop
        d.close()
        # ---- 2. a fresh daemon from the drives' safe state; SIGKILL it mid-motion
        run, sock = daemon_run("fresh", rest(t_stop, q_stop, stop))
        mark = len(served.events)
        d = _Daemon(run, sock, tmp / "fresh.log")
        daemons.append(d)
        out["fresh_after_sigstop"] = first_second(mark, d)
        d.wait_cycles(1800, 60.0)               # 0.3 s into its step: moving
        mark = len(served.events)
        q_kill = served.q()
        t_kill = time.monotonic()
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)
        kill = out["sigkill"] = to_safe(mark, t_kill, "SIGKILL")
        # ---- 3. a fresh daemon after the kill
        run, sock = daemon_run("after-kill", rest(t_kill, q_kill, kill))
        mark = len(served.events)
        d = _Daemon(run, sock, tmp / "after-kill.log")
        daemons.append(d)
        out["fresh_after_sigkill"] = first_second(mark, d)
        out["fresh_fault"] = (d.status() or {}).get("fault")
        d.close()
    finally:
        for d in daemons:
            d.close()
        if watcher is not None:
            watcher.close()
        served.close()
        # what the drives did, for a look afterwards (with a workdir)
        (tmp / "watch.jsonl").write_text("".join(json.dumps(e) + "\n" for e in served.events + served.states))
        out.update(spy.summary())
        if tmp_ctx is not None:
            tmp_ctx.cleanup()
    return out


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



def _cycles(sc: Scenario, r: dict) -> str:
    if r["fault"] is None:
        return "-"
    if sc.expected == SAFE_DRIVE:
        worst = [s_ for s_ in r["drive_safe_s"] if s_ is not None]
        return f"drives {1e3 * max(worst):.0f} ms" if worst else "drives never"
    return "-" if r["safe_cycle"] is None else str(r["safe_cycle"] - r["fault_cycle"])


def main(json_path: str | None = None, only: list[str] | None = None) -> int:
    logging.getLogger("cdr_rt").setLevel(logging.CRITICAL)
    logging.getLogger("drivers").setLevel(logging.CRITICAL)
    rows = []
    chosen = [sc for sc in SCENARIOS if not only or sc.kind in only]
    clean = {p: run_scenario(None, p) for p in RUNS}
    head = (f"{'scenario':<46} {'protocol':<8} {'expected':<31} {'observed':<40} {'cycles to safe':>15} "
            f"{'max|tau| after':>14} {'lost':>5}  result")
    print(head)
    print("-" * len(head))
    failed = 0

    def row(name, p, expected, observed, cyc, tau, lost, ok, detail):
        print(f"{name:<46} {p:<8} {expected:<31} {observed:<40} {cyc:>15} {tau:>14} {lost:>5}  "
              f"{'PASS' if ok else 'FAIL'} {detail}", flush=True)

    for sc in chosen:
        for p in sc.protocols:
            r = run_scenario(sc, p)
            observed, ok, detail = judge(sc, p, r, clean[p])
            failed += not ok
            row(sc.name, p, sc.expect(p), observed, _cycles(sc, r), f"{r['tau_after']:.1f}", r["frames_lost"], ok,
                detail)
            rows.append({"scenario": sc.name, "kind": sc.kind, "protocol": p, "expected": sc.expect(p),
                         "observed": observed, "pass": ok, "detail": detail, **r})
    for p in RUNS if not only or "bus_vanish" in only else ():
        try:
            r = run_bus_vanish(p)
        except (RuntimeError, TimeoutError, OSError) as exc:
            r = {"fault": None, "error": f"{type(exc).__name__}: {exc}"}
        resumed = bool(r.get("running_after_reset")) and r.get("fault_after_reset") is None
        ok = (r["fault"] in ("bus_error", "stale_feedback") and r.get("safe_cycle") is not None
              and r["safe_cycle"] - r["fault_cycle"] <= 2 and bool(r.get("still_faulted_after_return")) and resumed)
        failed += not ok
        detail = ("no motion on return; the reset reconnects and resumes" if resumed else
                  f"no motion on return; the reset did not resume: {r.get('error') or r.get('reset')}"
                  + (f" / {r['fault_after_reset']}" if r.get("fault_after_reset") else ""))
        row("bus vanishes and comes back (real time)", p, SAFE, f"safe state ({r['fault']})",
            str(r["safe_cycle"] - r["fault_cycle"]) if r.get("safe_cycle") is not None else "-", "-", "-", ok,
            detail)
        rows.append({"scenario": "bus vanishes and comes back", "kind": "bus_vanish", "protocol": p,
                     "expected": SAFE, "pass": ok, "detail": detail, **r})
    if not only or "host_death" in only:
        for p in RUNS:
            try:
                r = run_host_death(p)
                ok, bad = judge_host_death(r)
            except (RuntimeError, TimeoutError, OSError) as exc:
                r, ok, bad = {"error": f"{type(exc).__name__}: {exc}"}, False, [str(exc)]
            failed += 2 * (not ok)
            for what, name in (("sigstop", "daemon frozen (SIGSTOP), real time"),
                               ("sigkill", "daemon killed (SIGKILL), real time")):
                got = r.get(what) or {}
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
                row(name, p, SAFE_DRIVE, f"safe state ({got.get('fault', 'drive-side')})" if got else "not measured",
                    f"drives {ms} ms" if got else "-", "-", "-", ok, detail)
            rows.append({"scenario": "controller process dies (SIGSTOP, SIGKILL)", "kind": "host_death", "protocol": p,
                         "expected": SAFE_DRIVE, "pass": ok, "failed": bad, **r})
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1, default=str))
    n_rows = sum(2 if r_["kind"] == "host_death" else 1 for r_ in rows)
    print(f"{n_rows - failed}/{n_rows} scenarios passed (torque limit {clean['cia402']['limit']:g} N m; "
          f"'cycles to safe' counts from the cycle that detected the fault; 'drives N ms': the drives' own "
          f"timeouts, from the fault to their safe state)")
    return 1 if failed else 0
