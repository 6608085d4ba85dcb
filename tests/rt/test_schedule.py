"""The schedule stage (cdr_rt.rt.schedule): what the cycle is anchored to, the instant of its
time on the loop's clock, and the realignment after a read that found a later SYNC's samples."""

import dataclasses

import pytest

from cdr_rt.rt.record import CycleRecord
from cdr_rt.rt.schedule import Schedule
from cdr_rt.rt.timing import LoopStats

from helpers import lockstep_run


class Clock:
    def __init__(self):
        self.t = 10.0

    def now(self):
        return self.t

    def sleep_until(self, deadline):
        self.t = max(self.t, deadline)
        return self.t


class Ahead:
    def __init__(self, ahead):
        self.ahead = ahead

    def sync_ahead(self, rec, T):
        return self.ahead


def _schedule(**loop):
    cfg = dataclasses.replace(lockstep_run().loop, **loop)
    stats = LoopStats()
    return Schedule(cfg, {}, [], Clock(), stats), stats, cfg


def test_a_host_timed_cycle_is_due_at_its_deadline():
    s, _, cfg = _schedule(sync="loop")
    start, now = s.find_start(10.0)
    assert start is None and now == 10.0
    s.anchor(now, start, 0)
    rec = CycleRecord(2, cfg.period)
    rec.k = 3
    s.wait(rec)
    assert rec.deadline == pytest.approx(10.0 + 3 * cfg.period) and rec.t == pytest.approx(3 * cfg.period)
    assert s.t_clock(rec) == rec.deadline and s.name == "loop" and s.anchors == 1
    assert not s.aligns and not s.feedback_due


def test_a_cycle_anchored_on_a_sync_has_its_time_at_the_sync_not_the_wake():
    s, _, cfg = _schedule(sync="loop")
    s.anchor(10.0, 9.9995, 0)              # a SYNC grid found on a timer the loop does not run
    rec = CycleRecord(2, cfg.period)
    s.wait(rec)
    offset = cfg.read_offset * cfg.period
    assert offset > 0
    assert s.t_clock(rec) == pytest.approx(rec.deadline - offset)
    assert s.name == "drive timer"


@pytest.mark.parametrize("align", [True, False])
def test_a_read_past_the_next_sync_makes_the_cycle_that_syncs(align):
    s, stats, cfg = _schedule(sync="loop", sync_align=align)
    s.anchor(10.0, 9.9995, 0)
    rec = CycleRecord(2, cfg.period)
    s.wait(rec)
    k, deadline = rec.k, rec.deadline
    assert s.aligns is align and s.feedback_due
    if s.aligns:
        s.realign(rec, Ahead(2))
    if align:
        assert rec.k == k + 2 and rec.deadline == pytest.approx(deadline + 2 * cfg.period)
        assert stats.skipped == 2 and stats.overruns == 1
    else:
        assert rec.k == k and stats.skipped == 0
