"""The paper's accuracy on the wire: every shipped protocol's default run (17-bit joint encoders, the
proposed law, case 1) holds case 1 through the CAN loop in lockstep within 2x of the paper's ideal
figure (docs/accuracy.md has the table of where the accuracy goes, and the commands)."""

import math

import numpy as np
import pytest

from cdr_rt.service.launch import launch

from helpers import RUNS, lockstep_run

PAPER_IDEAL_RMS_DEG = 0.0056     # `cdr-rt compare configs/cases/case1.yaml`: the proposed law, ideal sensor, no bus
GOAL_RMS_DEG = 2 * PAPER_IDEAL_RMS_DEG
GOAL_MAX_DEG = 0.05
SECONDS = 10.0


@pytest.fixture(scope="module", params=sorted(RUNS))
def default_run(request):
    L = launch(lockstep_run(request.param))
    try:
        L.loop.start()
        L.loop.run(duration=SECONDS)
        return request.param, L.loop.safety.fault, L.loop.tracking()
    finally:
        L.loop.stop()
        L.close()


# the wall clock as measured on this VM (loop.timing's `measured` profile, the real-time acceptance
# runs' wakes) with the host's compute time; the goal: within 1.5x of the clean lockstep figure
WALL_CLOCK = {"kind": "random", "seed": 0, "compute_ms": [0.15, 0.4]}


@pytest.fixture(scope="module")
def wall_clock_run(default_run):
    protocol = default_run[0]
    L = launch(lockstep_run(protocol, **{"loop.timing": WALL_CLOCK}))
    try:
        L.loop.start()
        L.loop.run(duration=SECONDS)
        return protocol, L.loop.safety.fault, L.loop.tracking(), L.loop.clock.timing.summary()
    finally:
        L.loop.stop()
        L.close()


def test_every_protocol_holds_case_1_on_the_emulated_wall_clock_within_1_5x(default_run, wall_clock_run):
    protocol, fault, tr, timing = wall_clock_run
    assert fault is None, (protocol, fault)
    assert timing["late_wakes"] > 50, timing                   # the emulation did its job
    rms, clean = np.array(tr["rms_deg_after_1s"]), np.array(default_run[2]["rms_deg_after_1s"])
    assert np.all(rms <= 1.5 * clean), (protocol, rms, clean)


def test_the_shipped_robots_carry_a_17_bit_joint_encoder():
    for protocol in RUNS:
        sensor = lockstep_run(protocol).robot.plant.sensor
        assert sensor.location == "joint" and sensor.bits == 17, (protocol, sensor)


def test_every_protocol_holds_case_1_within_2x_of_the_paper(default_run):
    protocol, fault, tr = default_run
    assert fault is None, (protocol, fault)
    rms, worst = np.array(tr["rms_deg_after_1s"]), np.array(tr["max_deg_after_1s"])
    assert np.all(rms <= GOAL_RMS_DEG), (protocol, rms)
    assert np.all(worst <= GOAL_MAX_DEG), (protocol, worst)
    # and not by measuring nothing: a 17-bit encoder's quantisation alone is step / sqrt(12)
    assert np.all(rms > 360.0 / 2**17 / math.sqrt(12) / 2), (protocol, rms)
