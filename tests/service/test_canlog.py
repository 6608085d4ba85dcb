"""The CAN traffic log: python-can's own writers, read back with can.LogReader, stamped in seconds since the
epoch; the daemon's `--can-log`, and python-can's `can.logger` pointed at `cdr-sim serve` over socketcand."""

import signal
import subprocess
import sys
import time

import can
import pytest

from cdr_rt.cli import main
from cdr_rt.config import load_run
from cdr_rt.service.canlog import CanLog, asc_start
from cdr_rt.service.launch import launch
from daemon_helpers import write_run

from helpers import CONFIGS, ROOT


def read_back(path):
    kw = {"relative_timestamp": False} if str(path).endswith(".asc") else {}
    return list(can.LogReader(str(path), **kw))


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
@pytest.mark.parametrize("t0", [1797293701.033, 1797293701.533])     # ASC: a start with fewer than 100 ms too
def test_frames_come_back_as_they_went_in(tmp_path, suffix, t0):
    """Through the taps (as the control thread calls them), frames out of order by their stamps (a boot-up
    frame read late) come back in stamp order, with id, data, direction, channel and epoch timestamps."""
    log = CanLog(tmp_path / f"x{suffix}").open()
    taps = [log.tap_for(0), log.tap_for(1)]
    sent = []
    for i in range(30):
        m = can.Message(timestamp=t0 + 0.001 * i, arbitration_id=0x180 + i % 4, data=bytes([i, 255 - i]),
                        is_extended_id=False)
        rx = i % 3 != 0
        if not rx:
            m.timestamp = 0.0                     # a sent frame: the log stamps it (here: as the tap's clock)
        sent.append((m, rx, i % 2))
    late = can.Message(timestamp=t0 - 0.2, arbitration_id=0x701, data=b"\x7f", is_extended_id=False)
    for m, rx, ch in sent:
        taps[ch](m, rx)
    taps[0](late, True)
    log.close()
    got = read_back(tmp_path / f"x{suffix}")
    assert len(got) == 31
    assert got[0].arbitration_id == 0x701 and got[0].timestamp == pytest.approx(t0 - 0.2, abs=1e-6)
    ts = [m.timestamp for m in got]
    assert ts == sorted(ts)
    rx_in = [(m.arbitration_id, bytes(m.data), m.timestamp) for m, rx, _ in sent if rx]
    rx_out = [(m.arbitration_id, bytes(m.data), m.timestamp) for m in got[1:] if m.is_rx]
    assert [(a, d) for a, d, _ in rx_out] == [(a, d) for a, d, _ in rx_in]
    assert all(abs(a[2] - b[2]) < 1e-6 for a, b in zip(rx_in, rx_out))
    tx = [m for m in got if not m.is_rx]
    assert len(tx) == 10 and all(abs(m.timestamp - time.time()) < 60 for m in tx)     # stamped now, epoch
    if suffix != ".log":      # ASC and BLF number channels (bus 0 -> 1 in the file -> 0 read back)
        assert {m.channel for m in got} == {0, 1}


def causal_faults(got) -> list[str]:
    """Every SDO answer (0x581..) after its request (0x601..) in the log's order: answers that come
    before as many requests of their node as there are answers so far."""
    asked: dict[int, int] = {}
    answered: dict[int, int] = {}
    bad = []
    for m in got:
        if 0x601 <= m.arbitration_id <= 0x67F and not m.is_rx:
            asked[m.arbitration_id - 0x600] = asked.get(m.arbitration_id - 0x600, 0) + 1
        elif 0x581 <= m.arbitration_id <= 0x5FF and m.is_rx:
            n = m.arbitration_id - 0x580
            answered[n] = answered.get(n, 0) + 1
            if answered[n] > asked.get(n, 0):
                bad.append(f"{m.timestamp:.6f} 0x{m.arbitration_id:03X} {bytes(m.data).hex()}")
    return bad


def test_a_run_is_logged_in_causal_order_with_its_sync(tmp_path):
    """Lockstep: the bring-up's SDO answers come after their requests, and the SYNC the bus's own
    periodic producer sends is in the log, one per period, at its instants."""
    L = launch(load_run(CONFIGS / "runs" / "default.yaml", {"loop.clock": "lockstep", "case.duration": 0.3}))
    log = CanLog(tmp_path / "run.blf", lockstep=True).open()
    loop, sim = L.loop, L.sims[0]
    try:
        log.attach(loop.buses)
        loop.start()
        loop.begin()
        for _ in range(300):
            loop.cycle()
        heard = [tw.syncs for tw in sim.twins]
    finally:
        loop.stop()
        log.close()
        L.close()
    got = read_back(tmp_path / "run.blf")
    ts = [m.timestamp for m in got]
    assert ts == sorted(ts)
    replies = [m for m in got if 0x581 <= m.arbitration_id <= 0x5FF]
    assert len(replies) > 10 and causal_faults(got) == []
    syncs = [m.timestamp for m in got if m.arbitration_id == 0x080 and not m.is_rx]
    assert len(syncs) >= 300 and heard == [len(syncs)] * 2        # every SYNC the drives heard, no other
    assert max(abs(b - a - loop.T) for a, b in zip(syncs, syncs[1:])) < 1e-6


def test_asc_start_is_what_the_header_can_say():
    assert asc_start(100.5337) == pytest.approx(100.533)
    assert asc_start(100.0337) == pytest.approx(99.999)    # ".33" would read back as 330 ms
    assert asc_start(100.0337) <= 100.0337


def test_a_log_name_python_can_cannot_write_is_refused(tmp_path, capsys):
    assert main(["run", "--can-log", str(tmp_path / "x.txt"), "--duration", "1"]) == 2
    assert "must end in .asc, .blf, .log" in capsys.readouterr().err


@pytest.mark.realtime
def test_the_daemon_logs_every_frame_in_epoch_seconds(tmp_path):
    run = write_run(tmp_path)
    path = tmp_path / "traffic.blf"
    t_start = time.time()
    p = subprocess.run([sys.executable, "-m", "cdr_rt.cli", "run", str(run), "--duration", "1.0", "--can-log",
                        str(path), "--json", str(tmp_path / "s.json")], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, env={**__import__("os").environ, "XDG_RUNTIME_DIR": str(tmp_path)})
    t_end = time.time()
    assert p.returncode == 0, p.stderr
    got = read_back(path)
    ts = [m.timestamp for m in got]
    assert t_start - 1.0 < min(ts) and max(ts) < t_end           # seconds since the epoch, during the run
    assert ts == sorted(ts)
    ids = {(m.arbitration_id, m.is_rx) for m in got}
    assert (0x000, False) in ids and (0x581, True) in ids        # bring-up: NMT out, SDO replies in
    assert (0x181, True) in ids and (0x182, True) in ids          # TPDO1 of both drives
    assert causal_faults(got) == []                               # every answer after its request
    syncs = sum(1 for m in got if m.arbitration_id == 0x080 and not m.is_rx)
    assert syncs > 500                                            # the producer's SYNC, ~1 per ms running
    commands = sum(1 for m in got if m.arbitration_id == 0x201 and not m.is_rx)
    summary = __import__("json").loads((tmp_path / "s.json").read_text())
    # RPDO1: one per cycle commanded (a stall of this machine may trip a watchdog: then up to the fault)
    run_cycles = summary["loop"]["cycles"]           # cycles run (periods skipped after a stall are not)
    commanded = run_cycles if not summary["faults"] else summary["faults"][0]["cycle"] - summary["loop"][
        "skipped_periods"]
    assert commands >= commanded, (commands, summary["loop"], summary["faults"])


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.realtime
def test_python_can_logger_on_cdr_sim_serve_writes_epoch_times(tmp_path):
    """python-can's own `can.logger` over socketcand, pointed at `cdr-sim serve`: the .asc starts today."""
    serve = subprocess.Popen([sys.executable, "-m", "sim_bus.cli", "serve", str(CONFIGS / "runs" / "sim_odrive.yaml"),
                              "--port", "0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = serve.stdout.readline()            # "cdr-sim: NAME on socketcand 127.0.0.1:PORT channels CH"
        port = int(line.split("127.0.0.1:")[1].split()[0])
        channel = line.rsplit("channels ", 1)[1].strip()
        out = tmp_path / "sniff.asc"
        t_start = time.time()
        # its stderr to a file, never an unread pipe: python-can's socketcand client logs a WARNING
        # on every TCP read that ends inside a frame, and once a 64 KB pipe is full the logger blocks
        # on that write (it then neither logs frames nor stops on SIGINT: seen once, leaving it
        # spinning after the test)
        err = tmp_path / "logger.err"
        # SIGINT at its default in the logger: a test run started in the background by a shell without
        # job control inherits SIGINT ignored, and Python then never raises KeyboardInterrupt, which is
        # how can.logger stops (a fresh-clone CI run started with `&` failed so: the logger was still
        # writing 20 s after the signal)
        with open(err, "wb") as err_file:
            logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", channel,
                                       "--bus-kwargs", "host=127.0.0.1", f"port={port}", "-f", str(out)],
                                      cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err_file,
                                      preexec_fn=_default_sigint)
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 20000):
                time.sleep(0.1)
            logger.send_signal(signal.SIGINT)
            try:
                logger.wait(timeout=10)
            except subprocess.TimeoutExpired:
                # seen twice in fresh-clone CI runs, not reproduced: the logger went on writing after
                # the signal (how python-can's logger stops is not what this test is about). Stop it
                # harder and judge what it wrote, up to its last complete line.
                logger.terminate()
                logger.wait(10)
                text = out.read_bytes()
                out.write_bytes(text[:text.rfind(b"\n") + 1])
        finally:
            if logger.poll() is None:
                logger.kill()
                logger.wait(10)
        t_end = time.time()
    finally:
        serve.terminate()
        serve.wait(timeout=20)
    got = read_back(out)
    assert len(got) > 100
    assert all(t_start - 1.0 < m.timestamp < t_end + 1.0 for m in got), (got[0].timestamp, t_start)
    assert time.strftime("%b %d", time.localtime(t_start)) in out.read_text().splitlines()[0]
