"""What the wall clock does to the loop, reproduced in lockstep (sim_bus.timing), and what holds under it.

The timing is this machine's, emulated in simulated time: 3 % of wakes 1-3 ms late, 0.2 % stalls of
10-50 ms (more than measured here: a hard but short test), 0.15-0.4 ms of compute between the
sample and the command. Seeded, so a failure reproduces exactly.
"""

import math

import numpy as np
import pytest

from cdr_rt.config import load_run
from cdr_rt.schema import ConfigError
from cdr_rt.service.launch import launch
from cdr_rt.service.recording import Recorder, as_arrays, read_states
from sim_bus.timing import RandomTiming, TraceTiming, from_config

from helpers import CONFIGS, lockstep_run

WALL = {"kind": "random", "seed": 0, "late_fraction": 0.03, "late_ms": [1.0, 3.0], "stall_fraction": 0.002,
        "stall_ms": [10.0, 50.0], "compute_ms": [0.15, 0.4]}
REF_SPEED_DEG_S = 31.4       # case 1's top speed: 20 deg * pi / 2 rad/s
GOAL_RMS_DEG = 0.0112        # the accuracy on the wire: 2x the paper's ideal figure (docs/accuracy.md)
HALF_COUNT_DEG = 0.5 * 360.0 / 2**17    # half a count of the shipped robots' 17-bit joint encoder


def _close_to(rms, clean):
    """Within 20 % of the clean run, or half an encoder count: the clean RMS is a few counts."""
    return np.all(rms < 1.2 * clean + HALF_COUNT_DEG)


def _run(launched, seconds, **over):
    L = launched("cia402", **over)
    loop = L.loop
    loop.start()
    loop.begin()
    while loop.k < int(seconds / loop.T):
        loop.cycle()
        if loop.safety.fault is not None:
            break
    return L


def _max_after_1s(seconds, **over) -> float:
    L = launch(lockstep_run("cia402", **over))
    try:
        L.loop.start()
        L.loop.run(duration=seconds)
        assert L.loop.safety.fault is None, L.loop.safety.fault
        return max(L.loop.tracking()["max_deg_after_1s"])
    finally:
        L.loop.stop()
        L.close()


@pytest.fixture(scope="module")
def clean_rms():
    L = launch(lockstep_run("cia402"))
    try:
        L.loop.start()
        L.loop.run(duration=12.0)
        return np.array(L.loop.tracking()["rms_deg_after_1s"])
    finally:
        L.loop.stop()
        L.close()


def test_the_defaults_hold_on_an_emulated_wall_clock(launched, clean_rms):
    """The reproduction of the real-time issue: before the drive-timed SYNC, the TDE pairing
    across the feedback delay and the elbow's Mbar margin, this seed lost the elbow (max error
    14 deg after 15 s; see docs/realtime.md). Now: no fault, and the worst error stays below
    0.5 deg plus what the longest stall explains."""
    L = _run(launched, 12.0, **{"loop.timing": WALL})
    loop = L.loop
    assert loop.safety.fault is None, loop.safety.fault
    tm = loop.clock.timing.summary()
    assert tm["stalls"] >= 10 and tm["late_wakes"] >= 200          # the emulation did its job
    tr = loop.tracking()
    bound = 0.5 + REF_SPEED_DEG_S * tm["longest_late_s"]
    assert max(tr["max_deg_after_1s"]) < bound, (tr, bound)
    # the stalls' drift (up to 50 ms without a command) dominates here: the RMS is several times the
    # clean run's (a few encoder counts) and still within the accuracy goal on the wire
    assert np.all(np.array(tr["rms_deg_after_1s"]) < GOAL_RMS_DEG), (tr, clean_rms)
    assert tr["longest_wake"]["delay_s"] == pytest.approx(tm["longest_late_s"], rel=0.05)
    assert loop.estimate.reseeded > 0 and loop.ctrl.tde.held > 0   # stalls were handled as gaps


def test_after_a_stall_a_sample_is_judged_at_its_own_instant():
    """The SYNC sent by the loop after its commands: the first cycle after a stall reads a sample
    taken before it (no SYNC went out meanwhile). Judged at the cycle's time, that sample showed the
    stall's length at the reference's speed as error (half a degree and more); judged at its own
    instant, the loop's figures are the simulator's truth (the reference against the plant at each
    cycle's instant)."""
    L = launch(lockstep_run("cia402", **{"loop.timing": WALL, "loop.sync": "loop"}))
    try:
        loop, sim = L.loop, L.sims[0]
        loop.start()
        loop.begin()
        s2, n, worst, nominal = np.zeros(2), 0, 0.0, 0.0
        while loop.k < 6000:
            loop.cycle()
            rec = loop.rec
            if rec.t >= 1.0:
                t = rec.t + sim.t - loop.t_clock(rec)            # the world's instant in loop time
                e = loop.motion.raw(t - loop.ref_t0)[0] - sim.q
                s2, n, worst = s2 + e * e, n + 1, max(worst, float(np.abs(e).max()))
                nominal = max(nominal, float(np.abs(rec.ref.q - rec.q).max()))
        assert loop.safety.fault is None and loop.clock.timing.summary()["stalls"] >= 5
        tr = loop.tracking()
    finally:
        L.loop.stop()
        L.close()
    true_rms, true_max = np.degrees(np.sqrt(s2 / n)), math.degrees(worst)
    np.testing.assert_allclose(tr["rms_deg_after_1s"], true_rms, rtol=0.15)
    assert 0.7 * true_max < max(tr["max_deg_after_1s"]) < 1.3 * true_max, (tr, true_max)
    assert math.degrees(nominal) > 5 * true_max, (math.degrees(nominal), true_max)


def test_a_single_stall_is_a_gap_not_a_spike(launched):
    """One 40 ms stall at t = 3 s: the estimator re-seeds across it, the TDE holds Nhat, the
    torque stays finite and inside its limit, and the error is back below 0.2 deg within 0.3 s."""
    L = launched("cia402")
    loop = L.loop
    loop.clock.timing = RandomTiming(seed=0, late_fraction=0.0, stall_fraction=0.0, stall_at=(3000,),
                                     stall_at_s=0.040)
    loop.start()
    loop.begin()
    errs, taus = [], []
    while loop.k < 4000:
        loop.cycle()
        errs.append((loop.k * loop.T, float(np.abs(np.degrees(loop.rec.ref.q - loop.rec.q)).max())))
        taus.append(float(np.abs(loop.tau).max()))
    assert loop.safety.fault is None
    assert loop.estimate.reseeded >= 2 and loop.ctrl.tde.held >= 1
    assert max(taus) <= loop.safety.tau_max.max()
    after = [e for t, e in errs if 3.35 <= t < 4.0]
    assert after and max(after) < 0.2, max(after)


def test_timing_models_are_deterministic_and_replayable():
    a = RandomTiming(seed=3, late_fraction=0.1, stall_fraction=0.01)
    b = RandomTiming(seed=3, late_fraction=0.1, stall_fraction=0.01)
    seq_a = [a.next_cycle(k) for k in range(2000)]
    assert seq_a == [b.next_cycle(k) for k in range(2000)]
    assert any(late > 0.004 for late, _ in seq_a) and any(0.0009 < late < 0.0031 for late, _ in seq_a)
    tr = TraceTiming([0.0, 0.002, 0.0], [0.0003, 0.0004, 0.0002])
    assert [tr.next_cycle(k) for k in range(4)] == [(0.0, 0.0003), (0.002, 0.0004), (0.0, 0.0002), (0.0, 0.0003)]


def _wakes(cfg: dict, cycles: int) -> np.ndarray:
    model = from_config(load_run(CONFIGS / "runs" / "default.yaml", {"loop.clock": "lockstep",
                                                                    "loop.timing": cfg}).loop.timing)
    return np.array([model.next_cycle(k)[0] for k in range(cycles)])


def test_the_default_draws_are_this_machines_measured_wakes():
    """`kind: random` with nothing else is the real-time acceptance runs' wall clock (docs/realtime.md:
    the idle VM's 30-minute CiA 402 run had a wake p99 of 0.35 ms, 0.4 % of wakes past 0.75 ms and a
    longest wake of 10.4 ms; the 10-minute MIT and ODrive runs 0.03 % and 0.06 % past a period /
    0.75 ms, longest 5.3 and 1.8 ms): over 30 emulated minutes, a p99 of 0.25-0.5 ms, 0.03-0.8 %
    past 0.75 ms and a handful of stalls, none past 20 ms."""
    late = _wakes({"kind": "random"}, 1_800_000)
    assert 0.25e-3 < np.percentile(late, 99) < 0.5e-3
    assert 0.0003 < np.mean(late > 0.75e-3) < 0.008
    assert 1 <= np.sum(late > 5e-3) <= 15 and late.max() <= 20e-3


def test_the_stress_profile_is_the_old_default_and_keys_override_a_profile():
    """`profile: stress` draws what `kind: random` drew before the calibration (a stall every ~2 s);
    a key given overrides the profile's value."""
    old = RandomTiming(seed=0, late_fraction=0.02, late_s=(1e-3, 3e-3), stall_fraction=0.0005,
                       stall_s=(5e-3, 50e-3))
    stress = _wakes({"kind": "random", "profile": "stress"}, 20000)
    np.testing.assert_allclose(stress, [old.next_cycle(k)[0] for k in range(20000)], rtol=1e-12, atol=0)
    assert np.sum(stress > 5e-3) >= 5
    assert not np.any(_wakes({"kind": "random", "profile": "stress", "stall_fraction": 0.0}, 20000) > 3.1e-3)


def test_timing_config_errors_name_the_key():
    with pytest.raises(ConfigError) as exc:
        load_run(CONFIGS / "runs" / "default.yaml", {"loop.clock": "lockstep",
                                                    "loop.timing": {"kind": "random", "late_ms": [3.0, 1.0]}})
    assert "loop.timing.late_ms: must be [lo, hi]" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        load_run(CONFIGS / "runs" / "default.yaml", {"loop.timing": {"kind": "trace"}})
    assert "loop.timing.file: timing kind 'trace' needs a file" in str(exc.value)
    assert math.isfinite(WALL["stall_fraction"])


# Reads that take time, as on this machine's wall clock (wake p50 0.13 ms, read p50 0.23 ms, p99
# 0.9 ms): a third of the wakes 0.2-0.7 ms late and reads of 0.1-0.4 ms, so a read often runs past
# the next SYNC. No stalls: this is about the labelling of samples, not about gaps.
SLOW_READS = {"kind": "random", "seed": 1, "late_fraction": 0.3, "late_ms": [0.2, 0.7], "stall_fraction": 0.0,
              "read_ms": [0.1, 0.4], "compute_ms": [0.1, 0.2]}


def test_a_read_past_the_next_sync_is_that_syncs_cycle(clean_rms):
    """The real-time issue's doubled RMS, reproduced: a read that runs past the next SYNC takes
    that SYNC's samples. Labelled with the cycle that read them (loop.sync_align: false, the code
    before the fix), the state is a period ahead of its reference and the next cycle finds nothing
    fresh: RMS many times the clean run's. Made the cycle of their SYNC (the default), the same
    timing costs nothing measurable."""
    labelled_by_read, _ = _rms_after_1s_on("cia402", 5.0, **{"loop.timing": SLOW_READS, "loop.sync_align": False})
    aligned, loop = _rms_after_1s_on("cia402", 5.0, **{"loop.timing": SLOW_READS})
    assert loop.reader.ahead > 100                           # the emulation did produce such reads
    assert np.all(labelled_by_read > 4.0 * clean_rms), (labelled_by_read, clean_rms)
    assert _close_to(aligned, clean_rms), (aligned, clean_rms)


def test_a_count_that_starts_one_sync_off_is_voted_back(launched):
    """A first sample from the SYNC before its cycle's (a frame still on its way) would label every
    later sample one period off; the vote over the first window puts the count right, and no
    cycle realigns before that."""
    L = launched("cia402")
    loop = L.loop
    loop.start()
    loop.begin()
    reader = loop.reader
    while min(reader._sample_k) < 0:             # until every joint's count has started
        loop.cycle()
    # as if the first fresh sample had been the SYNC before's: every later one would be counted a
    # SYNC ahead of its cycle
    reader._sample_k[:] += 1
    while loop.k < 3 * reader.VOTE_WINDOW:
        loop.cycle()
    assert reader.relabelled == 2        # one correction per joint
    assert reader.ahead == 0 and loop.stats.skipped == 0
    assert reader._sample_k.tolist() == [loop.k - 1] * 2       # the last cycle's samples, counted right


def test_a_recorded_runs_timing_replays_with_its_reads(tmp_path):
    """TraceTiming.from_recording reads a recording's per-cycle wake, read and compute times."""
    L = launch(lockstep_run("cia402", **{"loop.timing": SLOW_READS}))
    path = tmp_path / "r.mcap"
    try:
        rec = Recorder(path, L.loop.ring, 0.1)
        L.loop.start()
        L.loop.run(duration=0.5)
        rec.drain()
        rec.close()
    finally:
        L.loop.stop()
        L.close()
    a = as_arrays(read_states(path)[0])
    tr = TraceTiming.from_recording(path)
    assert len(tr.wake) == len(a["t"]) > 400
    assert np.array_equal(tr.read, np.maximum(a["read"], 0.0)) and np.array_equal(tr.compute, a["compute"])
    assert tr.read_time(3) == tr.read[3] and tr.next_cycle(3) == (tr.wake[3], tr.compute[3])


# ODrive's estimates come on the drive's timer; here half the wakes are up to 0.1 ms late and every
# estimate reaches the host up to 0.1 ms after it leaves: a deadline on the drive's timer straddles.
STRADDLE = {"kind": "random", "seed": 0, "late_fraction": 0.5, "late_ms": [0.0, 0.1], "stall_fraction": 0.0,
            "feedback_late_fraction": 1.0, "feedback_late_ms": [0.0, 0.1]}


def test_a_drive_timers_feedback_anchors_the_schedule_after_it():
    """The ODrive robot's real-time RMS of 0.67-0.95 deg (0.037 in lockstep), reproduced: with the
    deadline on the drive's timer (read_offset 0, no wait) the wake's jitter decides from cycle to
    cycle whether this period's estimate is read or the last one's, and about half the cycles are
    extrapolated. Anchored read_offset after the timer's phase (the default), every cycle reads
    its own estimate and the RMS is the clean run's. The phase is the earliest arrival
    (Schedule.feedback_phase, cdr_rt.rt.schedule), so a deadline on the timer is one 50 us after it (read_offset
    0.05), in the middle of the estimates' 0-0.1 ms in transit."""
    on_timer, _ = _rms_after_1s_on("odrive", 5.0, **{"loop.timing": STRADDLE, "loop.read_offset": 0.05,
                                                     "loop.read_wait": 0.0})
    anchored, loop = _rms_after_1s_on("odrive", 5.0, **{"loop.timing": STRADDLE})
    clean, _ = _rms_after_1s_on("odrive", 5.0)
    assert loop.schedule == "drive timer"
    assert loop.estimate.extrapolated < 10
    assert np.all(on_timer > 5.0 * clean), (on_timer, clean)
    assert np.all(anchored < 1.2 * clean), (anchored, clean)


def test_a_drive_crystal_that_drifts_is_absorbed_without_re_anchoring():
    """A drive's timer on its own crystal (plant.drive_clock_ppm): the phase the schedule was
    anchored to moves by ppm x T each period. At +-200 ppm (a real drive's crystal is within
    +-20-50) it moves a whole period every 5 s. An estimate that comes earlier and earlier is read
    a little older, and relabelled by the SYNC count when it crosses a deadline; one that comes
    later and later is taken by the bounded read wait (without the wait: 5x the RMS and more).
    Either way the RMS is the anchored run's. This is why the schedule has no phase-locked loop:
    measured, there is nothing for one to win here."""
    clean, _ = _rms_after_1s_on("odrive", 6.0, **{"loop.timing": STRADDLE})
    fast, lf = _rms_after_1s_on("odrive", 6.0, **{"loop.timing": STRADDLE, "robot.plant.drive_clock_ppm": 200.0})
    slow, ls = _rms_after_1s_on("odrive", 6.0, **{"loop.timing": STRADDLE, "robot.plant.drive_clock_ppm": -200.0})
    no_wait, _ = _rms_after_1s_on("odrive", 6.0, **{"loop.timing": STRADDLE, "robot.plant.drive_clock_ppm": -200.0,
                                                   "loop.read_wait": 0.0})
    assert lf.reader.ahead > 100                 # the fast crystal's samples do come a SYNC early
    assert ls.reader.wait_timeouts < 60 and ls.estimate.extrapolated < 60
    assert _close_to(fast, clean) and _close_to(slow, clean), (fast, slow, clean)
    assert np.all(no_wait > 5.0 * clean), (no_wait, clean)


def _rms_after_1s_on(protocol, seconds, **over):
    L = launch(lockstep_run(protocol, **over))
    try:
        L.loop.start()
        L.loop.run(duration=seconds)
        assert L.loop.safety.fault is None, L.loop.safety.fault
        return np.array(L.loop.tracking()["rms_deg_after_1s"]), L.loop
    finally:
        L.loop.stop()
        L.close()
