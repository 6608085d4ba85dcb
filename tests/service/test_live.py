"""The live view: a Foxglove WebSocket client connects to a running daemon and gets schema-valid
messages; the shipped layout is the one cdr_rt.service.live builds."""

import json
import logging
import os
import re
import subprocess
import sys
import threading
import time

import pytest

from cdr_rt.cli import main
from cdr_rt.reference.setpoints import SetpointCommands
from cdr_rt.rt.telemetry import Ring
from cdr_rt.service import paths
from cdr_rt.service.daemon import Daemon
from cdr_rt.service.live import SDK_LOGGER, SUBPROTOCOL, LiveView, layout_json
from daemon_helpers import wait_for, write_run

from helpers import ROOT, started
from live_client import FoxgloveSession, WsClient, validate

foxglove = pytest.importorskip("foxglove", reason="the live view needs the `live` extra (foxglove-sdk)")


def test_the_shipped_layout_is_the_generated_one():
    shipped = paths.config("foxglove", "cdr-rt.json")
    assert shipped.read_text() == layout_json(), "regenerate: python -c 'from cdr_rt.service.live import " \
                                                 "write_layout; write_layout(\"configs/foxglove/cdr-rt.json\")'"
    topics = set(re.findall(r'"(/cdr_rt/[a-z]+)', shipped.read_text()))
    assert topics == {"/cdr_rt/state", "/cdr_rt/log", "/cdr_rt/fault"}


def test_an_unavailable_port_is_one_clear_line(capsys, tmp_path):
    taken = LiveView(2, ["a", "b"], port=0)
    port = taken.port
    try:
        code = main(["run", "--live-port", str(port), "--duration", "1"])
    finally:
        taken.close()
    err = capsys.readouterr().err
    assert code == 1 and f"cannot listen on 127.0.0.1:{port}" in err and "Traceback" not in err
    assert err.count("\n") == 1


@pytest.mark.realtime
def test_a_client_gets_schema_valid_messages_during_a_run(tmp_path):
    run = write_run(tmp_path, extra="live: {enabled: true, port: 0, rate_hz: 50}\n")
    err_path = tmp_path / "err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "cdr_rt.cli", "run", str(run), "--duration", "20"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=err,
                                env={**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)})
    try:
        url = wait_for(lambda: re.search(r"live view on ws://127\.0\.0\.1:(\d+)", err_path.read_text()), what="url")
        s = FoxgloveSession("127.0.0.1", int(url.group(1)))
        s.pump(lambda s: s.topic("/cdr_rt/state") and s.topic("/cdr_rt/fault") and s.topic("/cdr_rt/log"))
        assert s.server_info["name"].startswith("cdr-rt")
        state = s.topic("/cdr_rt/state")
        assert state["encoding"] == "json" and state["schemaEncoding"] == "jsonschema"
        assert s.topic("/cdr_rt/log")["schemaName"] == "foxglove.Log"
        schema = json.loads(state["schema"])
        s.subscribe("/cdr_rt/state")
        s.pump(lambda s: len(s.messages.get("/cdr_rt/state", [])) >= 25, timeout=15)
        msgs = [(t, json.loads(d)) for t, d in s.messages["/cdr_rt/state"]]
        for _, m in msgs:
            assert validate(m, schema) == [], m
        assert all(len(m["q"]) == 2 and len(m["gain"]) == 2 for _, m in msgs)
        loop_t = [m["t"] for _, m in msgs]
        assert all(b > a for a, b in zip(loop_t, loop_t[1:]))
        # decimated to 50 per second of loop time (a stall may skip periods, never add messages)
        assert min(b - a for a, b in zip(loop_t, loop_t[1:])) >= 0.02 - 1.5e-3
        assert abs(msgs[0][0] / 1e9 - __import__("time").time()) < 60       # log times: epoch nanoseconds
        s.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert proc.returncode == 0, err_path.read_text()


def test_faults_reach_a_client_from_the_drain_thread_not_the_caller():
    """event() (the loop's fault callback, on the control thread) only queues; tick() (the drain) publishes."""

    lv = LiveView(2, ["a", "b"], port=0).bind(Ring(2, 16))
    s = FoxgloveSession("127.0.0.1", lv.port)
    try:
        s.pump(lambda s: s.topic("/cdr_rt/fault") and s.topic("/cdr_rt/log"))
        s.subscribe("/cdr_rt/fault", "/cdr_rt/log")
        wait_for(lambda: lv.subscribers.any("/cdr_rt/fault") and lv.subscribers.any("/cdr_rt/log"), what="subscribed")
        lv.event("fault", "FAULT stale_feedback joint elbow", {"cause": "stale_feedback"}, fault=True)
        assert lv._events                                   # queued, nothing sent yet
        lv.tick(0.0)
        s.pump(lambda s: s.messages.get("/cdr_rt/fault") and s.messages.get("/cdr_rt/log"))
        fault = json.loads(s.messages["/cdr_rt/fault"][0][1])
        schema = json.loads(s.topic("/cdr_rt/fault")["schema"])
        assert validate(fault, schema) == [] and fault["data"]["cause"] == "stale_feedback"
        assert b"stale_feedback" in s.messages["/cdr_rt/log"][0][1]         # a foxglove.Log (protobuf) text
    finally:
        s.close()
        lv.close()


@pytest.fixture
def acting(launched, monkeypatch, tmp_path):
    """A lockstep daemon whose control thread is a thread here, with a live view wired to its requests."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    L = started(launched)
    d = Daemon(None, L.loop.run_cfg, console=False)
    d.loop = L.loop
    SetpointCommands(L.loop.run_cfg).install(d)
    lv = LiveView(2, ["shoulder", "elbow"], port=0, commands=d.handle).bind(L.loop.ring)
    stop = threading.Event()

    def control():
        while not stop.is_set():
            L.loop.cycle()
            time.sleep(0.0002)          # (lockstep: let the server's threads in)
    t = threading.Thread(target=control, daemon=True)
    t.start()
    s = FoxgloveSession("127.0.0.1", lv.port)
    yield s, lv, d, L
    s.close()
    stop.set()
    t.join(timeout=10)
    lv.close()


def test_a_client_acts_through_the_services_and_the_parameters(acting):
    s, lv, d, L = acting
    s.pump(lambda s: s.server_info is not None and {"/cdr_rt/swap", "/cdr_rt/move", "/cdr_rt/stop",
                                                      "/cdr_rt/reset_fault", "/cdr_rt/follow"} <= set(s.services))
    assert {"services", "parameters"} <= set(s.server_info["capabilities"])
    # a study controller is refused as on the control socket: the call's error says why, nothing changes
    kind, msg = s.call("/cdr_rt/swap", {"name": "pid_nftsm"})
    assert kind == "error" and b"study controller" in msg and L.loop.controller_cfg.type == "pid_nftsm"
    assert L.loop.controller_cfg.purpose == "robot"
    kind, body = s.call("/cdr_rt/swap", {"name": "tde_pd_robot"})
    assert kind == "ok" and json.loads(body)["controller"] == "tde_pd" and L.loop.controller_cfg.type == "tde_pd"
    kind, body = s.call("/cdr_rt/move", {"q_deg": {"shoulder": 2.0}})
    assert kind == "ok" and json.loads(body)["target_deg"]["shoulder"] == pytest.approx(2.0)
    kind, msg = s.call("/cdr_rt/move", {"q_deg": {"wrist": 2.0}})
    assert kind == "error" and b"wrist" in msg
    # the running gains as parameters; a set is a validated, bumpless swap
    got = {p["name"]: p["value"] for p in s.get_parameters([])}
    assert got["controller.gains.kp"] == [400.0, 400.0] and got["controller.gains.mbar"] == [0.15, 0.09]
    after = {p["name"]: p["value"] for p in s.set_parameters([{"name": "controller.gains.kp", "value": [300.0, 350.0],
                                                               "type": "float64_array"}])}
    assert after["controller.gains.kp"] == [300.0, 350.0] and L.loop.controller_cfg.gains.kp == (300.0, 350.0)
    assert d.gains_set_live == ["kp"]
    s.set_parameters([{"name": "controller.gains.mbar", "value": [-1.0, 0.1], "type": "float64_array"}])
    assert L.loop.controller_cfg.gains.mbar == (0.15, 0.09)            # refused: Mbar > 0
    assert any(c[0] == "parameters" and not c[2]["ok"] and "mbar" in c[2]["error"] for c in lv.calls)
    kind, body = s.call("/cdr_rt/stop", {})
    assert kind == "ok" and d.stop_event.is_set()


def test_a_client_asking_for_another_subprotocol_is_told_which_to_use(caplog):
    lv = LiveView(2, ["a", "b"], port=0)
    try:
        with caplog.at_level(logging.ERROR, logger=SDK_LOGGER):
            with pytest.raises(ConnectionError, match="400"):
                WsClient("127.0.0.1", lv.port, subprotocol="foxglove.websocket.v1")
            wait_for(lambda: any("handshake failed" in m for m in caplog.messages), what="the SDK's log line")
        line = next(m for m in caplog.messages if "handshake failed" in m)
        assert SUBPROTOCOL in line and "foxglove.websocket.v1" in line and "docs/live.md" in line
        assert WsClient("127.0.0.1", lv.port).subprotocol == SUBPROTOCOL     # the one it speaks
    finally:
        lv.close()
