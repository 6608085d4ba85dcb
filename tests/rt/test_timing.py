"""The loop's timing statistics (cdr_rt.rt.timing): a cycle's phases recorded in one call."""

import math

import numpy as np

from cdr_rt.rt.timing import PHASES, Histogram, LoopStats


def _bin(x: float) -> int:
    """The log-spaced bin of x, from Histogram's definition (LO, HI, BINS)."""
    h = Histogram
    if x <= h.LO:
        return 0
    return min(int((math.log(x) - math.log(h.LO)) * h.BINS / math.log(h.HI / h.LO)) + 1, h.BINS + 1)


def test_a_cycles_phases_land_in_their_histograms_as_single_adds_would():
    rng = np.random.default_rng(7)
    st = LoopStats()
    ref = {p: Histogram(p) for p in PHASES}
    cycles = rng.lognormal(-10, 1.0, (4000, 5))
    cycles[::97] = 0.0                                     # the lowest bin
    cycles[::389, 3] = 50.0                                # past the top: the overflow bin
    for read, compute, write, cycle, sim in cycles.tolist():
        st.add_cycle(read, compute, write, cycle, sim)
        for p, x in zip(PHASES[1:], (read, compute, write, cycle, sim, cycle - sim)):
            ref[p].add(x)
    assert st.hist["wake"].n == 0                          # the pacer's, not the cycle's
    for p in PHASES[1:]:
        h, r = st.hist[p], ref[p]
        assert np.array_equal(h.counts, r.counts), p
        assert (h.n, h.max) == (r.n, r.max) == (len(cycles), r.max) and h.total == r.total
    host = cycles[:, 3] - cycles[:, 4]
    counts = np.bincount([_bin(x) for x in host.tolist()], minlength=Histogram.BINS + 2)
    assert np.array_equal(st.hist["host_cycle"].counts, counts)
    assert st.hist["cycle"].counts[-1] == len(cycles[::389]) and st.hist["read"].counts[0] >= len(cycles[::97])
    assert st.hist["host_cycle"].max == host.max() and math.isclose(st.hist["host_cycle"].total, host.sum())


def test_a_reset_clears_the_stats_rows_and_nothing_else():
    st = LoopStats()
    st.add_cycle(1e-5, 2e-5, 1e-5, 5e-5, 1e-5)
    st.hist["wake"].add(3e-4)
    st.hist["read"].reset()
    assert st.hist["read"].n == 0 and st.hist["read"].max == 0.0 and not st.hist["read"].counts.any()
    assert st.hist["cycle"].n == 1 and st.hist["wake"].n == 1 and st.hist["wake"].max == 3e-4
    assert st.summary()["cycle_s"]["max"] == 5e-5
