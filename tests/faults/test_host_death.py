"""The controller process dies: three processes in real time (cdr-sim serve --watch, the daemon over
socketcand, this one with a socketcand spy). SIGSTOP and SIGKILL mid-motion; the drives' own timeouts
must stop them, the frozen daemon must latch a fault after SIGCONT, fresh daemons must come up
without a jump. The bounds are the drive-side timeouts plus what this machine's 5-70 ms stalls need
(cdr_rt.faults.KILL_SLACK_S); the measured numbers go to docs/reliability.md from `cdr-rt faults`.

CiA 402 (the drive faults itself: the daemon sees its EMCY after SIGCONT) and MIT (the firmware only
zeroes its command: the daemon's host_stall monitor is all that keeps it from resuming); ODrive runs in
`cdr-rt faults --only host_death`."""

import pytest

from cdr_rt import faults as F

pytestmark = pytest.mark.realtime

T = 0.001


@pytest.mark.parametrize("protocol", ["cia402", "mit"])
def test_the_drives_stop_on_their_own_when_the_daemon_is_frozen_or_killed(protocol, tmp_path):
    r = F.run_host_death(protocol, tmp_path)
    ok, bad = F.judge_host_death(r)
    assert ok, (bad, r)
    timeouts = r["drive_timeouts_s"]
    assert timeouts == [0.1, 0.1]           # RPDO deadline 0x1400:5; MIT firmware timeout set to 0.1 s
    for what in ("sigstop", "sigkill"):
        got = r[what]
        for to_safe, since_rx, timeout in zip(got["to_safe_s"], got["since_last_rx_s"], timeouts, strict=True):
            # the drive's own guarantee, exactly: its timeout after the last frame it heard (checked
            # at its period boundaries); from the signal, what scheduling on this machine adds
            assert timeout - 2 * T <= since_rx <= timeout + 2 * T, (what, got)
            assert to_safe <= timeout + F.KILL_SLACK_S, (what, got)
    stop = r["sigstop"]
    expected = {"cia402": {"driver_fault"}, "mit": {"host_stall"}}[protocol]
    assert stop["fault"] in expected | {"host_stall"}, stop
    assert all(e["for_s"] is not None and e["for_s"] <= F.BLIP_S for e in stop["reenabled"]), stop
    for what in ("fresh_after_sigstop", "fresh_after_sigkill"):
        assert max(r[what]["max_step_deg"]) <= F.STEP_DEG and max(r[what]["max_displacement_deg"]) <= F.SAG_DEG
    assert r["fresh_fault"] is None
    assert r["spy_frames"] > 1000 and r["spy_bad"] == 0     # the spy saw the daemons' commands, none bad
