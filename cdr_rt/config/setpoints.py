"""Run-file sections for commanding and watching a running robot (`setpoints:`, `live:`), and the
trajectory files `cdr-rt follow` sends (timed waypoints)."""

from __future__ import annotations

from dataclasses import dataclass

from cdr_rt.schema import REQUIRED, Vec, in_range, nonneg, positive, spec


@dataclass(frozen=True)
class SetpointConfig:
    """How references commanded while running (setpoints, trajectory files) are shaped. Every such
    reference goes through a limiter: it never moves faster than `velocity_deg_s` (nor than the
    robot file's joint velocity limit), never accelerates harder than `acceleration_deg_s2`, and
    stays inside the joints' soft position limits."""

    timeout_s: float = spec(0.5, positive(), doc="a setpoint stream silent this long holds its last target "
                                                 "(its velocity feed-forward stops)")
    velocity_deg_s: Vec = spec(60.0, positive(), doc="rate limit of a commanded reference [deg/s] (the joint's "
                                                      "own velocity limit applies too: the lower one wins)")
    acceleration_deg_s2: Vec = spec(240.0, positive(), doc="acceleration limit of a commanded reference [deg/s^2]")
    approach_gain: float = spec(20.0, positive(), doc="near its target the reference closes in exponentially at "
                                                      "this rate [1/s] (capped at half the loop rate)")
    join_tolerance_deg: float = spec(1.0, nonneg(),
                                     doc="at a start or a reset, a robot this close to the motion's start position "
                                         "starts the motion at once; farther, the reference joins it from the "
                                         "measured pose over a transition within velocity_deg_s and "
                                         "acceleration_deg_s2 (the motion's clock starts at the join)")
    join_tolerance_deg_s: float = spec(30.0, nonneg(),
                                       doc="and this close to the motion's start velocity [deg/s]")


@dataclass(frozen=True)
class LiveConfig:
    enabled: bool = spec(False, doc="publish the live view (the `live` extra: foxglove-sdk)")
    port: int = spec(8765, in_range(0, 65535, False, False), doc="WebSocket port on 127.0.0.1 (0: any free port)")
    rate_hz: float = spec(50.0, in_range(0, 1000, True, False),
                          doc="state messages per second (the loop's rows decimated; at most the loop rate)")


# ------------------------------------------------------------------ trajectory files (`cdr-rt follow`)

@dataclass(frozen=True)
class WaypointConfig:
    t: float = spec(REQUIRED, nonneg(), doc="time after the start of the trajectory [s]")
    q_deg: Vec = spec(REQUIRED, doc="joint positions [deg]: one per joint, or a number for every joint")
    dq_deg_s: Vec | None = spec(None, doc="joint velocities here [deg/s] (default: a smooth pass through, "
                                          "0 where the path turns and at the last waypoint)")


@dataclass(frozen=True)
class TrajectoryConfig:
    """Timed waypoints, joined by quintic segments (continuous position, velocity and acceleration).
    Without a waypoint at t = 0 the path starts from the present reference."""

    waypoints: tuple[WaypointConfig, ...] = spec(REQUIRED, doc="the waypoints, in time order")

    def check(self, err) -> None:
        if not self.waypoints:
            err("waypoints", "give at least one waypoint")

    def out_of_order(self) -> list[tuple[int, str]]:
        """(index, message) of each waypoint not after the one before it (the loader names its line)."""
        return [(i, f"t = {b.t:g} s is not after waypoint {i - 1}'s t = {a.t:g} s: times must increase")
                for i, (a, b) in enumerate(zip(self.waypoints, self.waypoints[1:]), start=1) if b.t <= a.t]
