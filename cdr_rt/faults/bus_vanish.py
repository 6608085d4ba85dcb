"""Real time over socketcand: the server is killed mid-run, then comes back (one row per protocol)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading
from typing import Any

from cdr_rt.config import BusConfig, load_section
from cdr_rt.faults.lockstep import lockstep_run
from cdr_rt.faults.procs import free_port, wait_for
from cdr_rt.protocols import protocol as bundle
from cdr_rt.service.launch import launch
from cdr_rt.service.paths import config


def load_section_pid():
    return load_section("controller", config("controllers", "pid.yaml"), 2)


def _serve(run_file, port: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(run_file), "--port", str(port)],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    if p.stdout is None or "socketcand" not in p.stdout.readline():
        raise RuntimeError("cdr-sim serve did not start")
    return p


def _socketcand_run(protocol: str, port: int):
    """The shipped run in real time over socketcand, PID, overruns skipped. Across two processes over TCP
    on a loaded machine a SYNC's answer is sometimes late by several periods: the scenario is about the
    bus vanishing, so the feedback watchdog gets the slack of that path (30 periods), not the 5 of an
    in-process or real bus (docs/reliability.md)."""
    run = lockstep_run(protocol, 1e6, {"safety.feedback_timeout_cycles": 30})
    run = dataclasses.replace(run, controller=load_section_pid(),
                              loop=dataclasses.replace(run.loop, clock="realtime", overrun_policy="skip"))
    buses = {n: BusConfig(interface="socketcand", channel=b.channel,
                          options={"host": "127.0.0.1", "port": port, "tcp_tune": True})
             for n, b in run.robot.buses.items()}
    return dataclasses.replace(run, robot=dataclasses.replace(run.robot, buses=buses))


def _vanish_and_return(loop, server: subprocess.Popen, run_file, port: int, out: dict[str, Any]) -> subprocess.Popen:
    wait_for(lambda: loop.state == "running" and loop.k >= 500, 15, "the loop running for 500 cycles")
    k_kill = loop.k
    server.kill()
    server.wait()
    # the fault latches in a cycle's read phase, the reaction later in the same cycle
    wait_for(lambda: loop.safe_since_cycle is not None, 5, "the safe state after the bus vanished")
    f = loop.safety.fault
    out.update(fault=None if f is None else f.cause, fault_cycle=None if f is None else f.cycle,
               safe_cycle=loop.safe_since_cycle, cycles_after_kill=None if f is None else f.cycle - k_kill)
    server = _serve(run_file, port)            # the bus comes back
    k_back = loop.k
    wait_for(lambda: loop.k >= k_back + 1000, 15, "1000 cycles with the bus back")   # an observation window
    out["still_faulted_after_return"] = loop.safety.fault is not None and loop.state == "faulted"
    return server


def run_bus_vanish(protocol: str = "cia402", port: int | None = None) -> dict[str, Any]:
    """Expected: the safe state on the service side within 2 cycles of detecting the loss, no
    motion when the server returns, and motion again only after an explicit reset (which
    reconnects and brings the drives up again)."""
    port = free_port() if port is None else port
    run_file = bundle(protocol).run_file()
    run = _socketcand_run(protocol, port)
    server = _serve(run_file, port)
    L = launch(run)
    loop = L.loop
    th = threading.Thread(target=loop.run, daemon=True)
    out: dict[str, Any] = {}
    try:
        th.start()
        server = _vanish_and_return(loop, server, run_file, port, out)
        fut = loop.call_in_loop(loop.reset_fault)
        # bounded: a reconnect that cannot complete fails the reset with its reason (drivers.session)
        out["reset"] = fut.result(timeout=30)
        wait_for(lambda: loop.k >= 500 or loop.safety.fault is not None, 15, "500 cycles after the reset")
        out["running_after_reset"] = loop.state == "running" and all(d.enabled for d in loop.drivers)
        out["fault_after_reset"] = None if loop.safety.fault is None else str(loop.safety.fault)
    finally:
        loop.request_stop()
        th.join(10)
        loop.stop()
        L.close()
        server.kill()
    return out
