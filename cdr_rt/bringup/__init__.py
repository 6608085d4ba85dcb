"""From a new robot to a tuned controller: the bring-up tools behind `cdr-rt inspect`, `sdo`,
`clear-errors`, `zero`, `jog` and `identify` (docs/bringup.md gives the order a user follows).

Each tool opens the robot through `rig.Rig` (the buses, drivers and session `cdr_rt.service.launch`
builds, nothing enabled), refuses to move anything until every joint's drive has answered the
probe without an error or a read-back that contradicts the robot file, and moves a joint only
inside a `cdr_rt.rt.loop.ControlLoop` whose safety stage has the robot file's limits (tightened,
never loosened, for the motion at hand).

One module per tool: `probe` (`cdr-rt inspect` and `clear-errors`: the deep probe), `sdo`
(any CiA 402 object), `zero` (the calibration file), `jog` (direction and gear-ratio check),
`identify` (inertia, damping, a recommended Mbar). `rig` is the shared machinery, `model` the
robot file's rigid-body model at a pose, `fit` the least-squares fit (pure math).
"""

from cdr_rt.bringup.rig import BringupRefused, Rig, bringup_run

__all__ = ["BringupRefused", "Rig", "bringup_run"]
