"""Configuration: robot, controller, case and run files, loaded into validated dataclasses.

The drive options live in `config.drives`, the simulated plant in `config.plant`; this module
holds the robot, case, loop, safety and run sections and the loaders, and re-exports the rest.

A run file composes the others (by relative path or inline). Every error names the
file, the dotted key path and the YAML line; all errors of a load are reported at once.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import yaml

from cdr_rt.config.drives import Cia402Options, DriverConfig, MitOptions, OdriveOptions
from cdr_rt.config.plant import (
    ActuatorConfig,
    CableConfig,
    FrictionConfig,
    LinksConfig,
    MotorConfig,
    PlantConfig,
    SensorConfig,
    check_plant_for,
)
from cdr_rt.config.setpoints import LiveConfig, SetpointConfig
from cdr_rt.config.supervision import SupervisionConfig
from cdr_rt.controllers import REGISTRY
from cdr_rt.estimation import EstimationConfig
from cdr_rt.reference.trajectory import ReferenceConfig
from cdr_rt.schema import (
    _FAIL,
    REQUIRED,
    ConfigError,
    Ctx,
    Issue,
    Vec,
    _hint,
    build,
    convert,
    in_range,
    load_yaml,
    nonneg,
    one_of,
    positive,
    spec,
)
from cdr_rt.service.calibration import apply_calibration

__all__ = [
    "ActuatorConfig", "BusConfig", "CONTROLLER_PURPOSES",
    "CableConfig", "CaseConfig", "Cia402Options", "ControllerConfig", "DaemonConfig",
    "DisturbanceConfig", "DriverConfig", "FAULT_KINDS", "FaultConfig", "FrictionConfig", "InitialConfig",
    "JointConfig", "JointLimits", "LinksConfig", "LiveConfig", "SetpointConfig", "LoopConfig", "MitOptions",
    "MotorConfig", "OdriveOptions", "OverrideError", "PlantConfig", "RobotConfig", "RunConfig", "SafetyConfig",
    "SensorConfig", "TimingConfig", "apply_overrides",
    "build_controller", "detect_kind", "load_run", "load_run_data", "load_section", "run_to_plain", "to_plain",
    "write_controller",
]

# ------------------------------------------------------------------ robot


@dataclass(frozen=True)
class BusConfig:
    interface: str = spec("cdr_sim", doc="python-can interface: cdr_sim, socketcan, socketcand, pcan, ...")
    channel: str = spec("sim0", doc="python-can channel, e.g. can0, vcan0, or the simulated bus name")
    bitrate: int = spec(1_000_000, (lambda v: v > 0, "must be > 0"), doc="bit rate [bit/s]")
    options: dict[str, Any] = spec({}, doc="extra keyword arguments for can.Bus (host, port, ...)")
    max_load: float = spec(0.8, in_range(0, 1, hi_open=False), doc="refuse configurations above this worst-case load")


@dataclass(frozen=True)
class JointLimits:
    """A joint's limits, every one stated by the robot file or a documented default: position limits
    are never invented (a joint without them says `continuous: true`)."""

    torque: float = spec(REQUIRED, positive(), doc="torque clamp at the joint [N m]")
    torque_rate: float | None = spec(None, positive(), doc="torque rate limit [N m/s], null = off")
    position_min_deg: float | None = spec(None, doc="hard lower position limit [deg]: required, unless continuous")
    position_max_deg: float | None = spec(None, doc="hard upper position limit [deg]: required, unless continuous")
    continuous: bool = spec(False, doc="a joint that turns without position limits (give no position_min/max_deg)")
    soft_margin_deg: float = spec(5.0, nonneg(), doc="references are clamped this far inside the hard limits")
    velocity_deg_s: float = spec(720.0, positive(), doc="velocity limit [deg/s]")
    tracking_error_deg: float = spec(30.0, positive(), doc="tracking-error limit [deg]")

    @property
    def lower_deg(self) -> float:
        """The hard lower limit [deg]; -inf for a continuous joint."""
        return -math.inf if self.position_min_deg is None else self.position_min_deg

    @property
    def upper_deg(self) -> float:
        return math.inf if self.position_max_deg is None else self.position_max_deg

    def check(self, err) -> None:
        if self.continuous:
            for key in ("position_min_deg", "position_max_deg"):
                if getattr(self, key) is not None:
                    err(key, "a continuous joint has no position limits: remove this key, or `continuous: true`")
            return
        for key in ("position_min_deg", "position_max_deg"):
            if getattr(self, key) is None:
                err(key, "missing: every joint states its position limits (position_min_deg and position_max_deg "
                         "[deg]), or says `continuous: true` if it has none")
        lo, hi = self.position_min_deg, self.position_max_deg
        if lo is not None and hi is not None and lo + 2 * self.soft_margin_deg >= hi:
            err("position_max_deg", f"must exceed position_min_deg + 2*soft_margin_deg, got "
                f"[{lo}, {hi}] with margin {self.soft_margin_deg}")


@dataclass(frozen=True)
class JointConfig:
    name: str = spec(REQUIRED, doc="joint name")
    bus: str = spec(REQUIRED, doc="name of a bus under `buses`")
    driver: DriverConfig = spec(REQUIRED)
    limits: JointLimits = spec(REQUIRED)

    def check(self, err) -> None:
        """The limits must be ones the joint's protocol can encode and its drive can give: a limit
        past them would saturate in the command encoder where the safety stage believes it has room."""
        for key, msg in self.driver.driver_class.limit_issues(self.driver, self.limits):
            err(key, msg)


@dataclass(frozen=True)
class RobotConfig:
    name: str = spec(REQUIRED, doc="robot name")
    joints: tuple[JointConfig, ...] = spec(REQUIRED, doc="one entry per joint, in order")
    buses: dict[str, BusConfig] = spec({"sim0": BusConfig()}, doc="CAN buses by name")
    plant: PlantConfig | None = spec(None, doc="the simulated robot (sim_bus): needed only where the robot is "
                                              "simulated (cdr_sim buses, studies); hardware robots leave it out")

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def check(self, err) -> None:
        seen_names: set[str] = set()
        seen_ids: dict[tuple[str, str, int], str] = {}
        for i, j in enumerate(self.joints):
            if j.name in seen_names:
                err(f"joints[{i}].name", f"duplicate joint name {j.name!r}")
            seen_names.add(j.name)
            if j.bus not in self.buses:
                err(f"joints[{i}].bus", f"no bus {j.bus!r} under buses (have: {', '.join(self.buses)})")
            key = (j.bus, j.driver.protocol, j.driver.node_id)
            if key in seen_ids:
                err(f"joints[{i}].driver.node_id",
                    f"node id {j.driver.node_id} already used by joint {seen_ids[key]!r} on bus {j.bus!r}")
            seen_ids[key] = j.name
        # drives sharing a bus see the same SYNC frame and the same master heartbeat: they must agree
        first: dict[tuple[str, str, str], tuple[int, Any]] = {}
        for i, j in enumerate(self.joints):
            proto, drv = j.driver.protocol, j.driver.driver_class
            for attr in drv.bus_shared_options:
                value = getattr(getattr(j.driver, proto), attr)
                seen = first.setdefault((j.bus, proto, attr), (i, value))
                if seen[1] != value:
                    err(f"joints[{i}].driver.{proto}.{attr}",
                        f"the {drv.title} drives on bus {j.bus!r} must agree: joints[{seen[0]}] has {seen[1]}, "
                        f"this one {value}")
        if self.plant is not None:
            check_plant_for(self.plant, self.n_joints, lambda k, m: err(f"plant.{k}", m))


# ------------------------------------------------------------------ controller


CONTROLLER_PURPOSES = ("robot", "study")


@dataclass(frozen=True)
class ControllerConfig:
    """`purpose` says what the file is for: `robot` (the estimation a real encoder and clock need),
    `study` (the paper's ideal sensor: a swap onto a running robot is refused without --force), or
    None when the file does not say (a user's file: accepted, shown as unstated)."""

    type: str
    gains: Any
    estimation: EstimationConfig = EstimationConfig()
    bumpless_time: float = 0.05
    purpose: str | None = None


def build_controller(data: Any, ctx: Ctx) -> Any:
    if not isinstance(data, dict):
        ctx.error(f"expected a mapping, got {data!r}")
        return _FAIL
    allowed = ("purpose", "type", "gains", "estimation", "bumpless_time")
    for k in data:
        if k not in allowed:
            ctx.child(k).error(f"unknown key{_hint(str(k), list(allowed))}")
    typ = data.get("type")
    if typ is None:
        ctx.child("type").error(f"missing required key (one of {', '.join(REGISTRY)})")
        return _FAIL
    if not one_of(typ, REGISTRY, ctx.child("type"), "controller type"):
        return _FAIL
    cls = REGISTRY[typ]
    gains = build(cls.Gains, data.get("gains", {}), ctx.child("gains"))
    est = build(EstimationConfig, data.get("estimation", {}), ctx.child("estimation"))
    bt = data.get("bumpless_time", 0.05)
    bt = convert(float, bt, ctx.child("bumpless_time"), (nonneg(),))
    purpose = data.get("purpose")
    if purpose is not None and not one_of(purpose, CONTROLLER_PURPOSES, ctx.child("purpose"), "purpose"):
        return _FAIL
    if any(x is _FAIL for x in (gains, est, bt)) or any(k not in allowed for k in data):
        return _FAIL
    return ControllerConfig(typ, gains, est, bt, purpose)


# ------------------------------------------------------------------ case


@dataclass(frozen=True)
class DisturbanceConfig:
    amplitude: Vec = spec(1.0, nonneg(), doc="tau_d = A sin(2 pi f t + phase) [N m]")
    frequency_hz: float = spec(0.25, nonneg(), doc="f [Hz] (paper: sin(pi t / 2) -> 0.25)")
    phase_deg: Vec = spec(0.0, doc="phase per joint [deg]")


@dataclass(frozen=True)
class InitialConfig:
    q_deg: Vec = spec(-0.5, doc="q(0) [deg]")
    qd_deg_s: Vec = spec(-5.0, doc="qd(0) [deg/s]")
    motor_deg: Vec | str = spec(0.0, doc="phi(0) [deg], or 'equilibrium' for the cable deflection that holds q(0)")
    motor_deg_s: Vec = spec(0.0, doc="phid(0) [deg/s]")

    def check(self, err) -> None:
        if isinstance(self.motor_deg, str) and self.motor_deg != "equilibrium":
            err("motor_deg", f"must be a number, a list, or 'equilibrium', got {self.motor_deg!r}")


@dataclass(frozen=True)
class CaseConfig:
    name: str = spec(REQUIRED, doc="case name")
    duration: float = spec(20.0, positive(), doc="run length [s]")
    reference: ReferenceConfig = spec(ReferenceConfig())
    disturbance: DisturbanceConfig = spec(DisturbanceConfig())
    initial: InitialConfig = spec(InitialConfig())
    seed: int = spec(0, doc="seed for sensor noise and random faults")
    variants: dict[str, tuple[Any, ...]] = spec({}, doc="dotted key -> values: the study runs one variant per value")


# ------------------------------------------------------------------ loop / safety / run


@dataclass(frozen=True)
class TimingConfig:
    """Lockstep timing emulation (sim_bus.timing): what the wall clock does to the loop, in simulated time.

    `kind: random` draws late wakes, stalls and compute times; the keys left out (null) take the
    `profile`'s values (PROFILES): `measured` stands for the real-time acceptance runs, `stress` for
    a harder timing, for stress tests; docs/realtime.md gives the runs behind both.
    """

    kind: Literal["none", "random", "trace", "histogram"] = spec(
        "none", doc="none; random draws; trace replays a recording's wakes; histogram samples a summary's")
    seed: int = spec(0, doc="seed of the random draws")
    profile: Literal["measured", "stress"] = spec(
        "measured", doc="random: the values of the keys below left null (TimingConfig.PROFILES)")
    late_fraction: float | None = spec(None, doc="fraction of wakes that come late (measured 0.0125, stress 0.02)")
    late_ms: tuple[float, float] | None = spec(None, doc="a late wake is this late [ms] (measured [0.2, 1], "
                                                         "stress [1, 3])")
    stall_fraction: float | None = spec(None, doc="fraction of wakes that are stalls (measured 3e-6: one in "
                                                  "5.5 min at 1 kHz; stress 5e-4: one in 2 s)")
    stall_ms: tuple[float, float] | None = spec(None, doc="a stall is this long [ms] (measured [5, 20], "
                                                          "stress [5, 50])")
    compute_ms: tuple[float, float] = spec((0.0, 0.0), doc="time from the wake to the commands leaving [ms] "
                                                           "(this VM's host cycle: [0.15, 0.4])")
    read_ms: tuple[float, float] = spec((0.0, 0.0),
                                      doc="how long the read stage takes after the wake [ms]; frames arriving "
                                          "meanwhile are read")
    feedback_late_fraction: float = spec(0.0, in_range(0, 1, False, False),
                                         doc="fraction of drive frames that reach the host late")
    feedback_late_ms: tuple[float, float] = spec((0.0, 0.0),
                                               doc="how late such a frame is [ms]")
    file: str | None = spec(None, doc="trace: an MCAP recording; histogram: a run summary (--json)")

    # the `random` draws a profile fills in
    PROFILES: ClassVar[dict[str, dict[str, Any]]] = {
        "measured": {"late_fraction": 0.0125, "late_ms": (0.2, 1.0), "stall_fraction": 3e-6,
                     "stall_ms": (5.0, 20.0)},
        "stress": {"late_fraction": 0.02, "late_ms": (1.0, 3.0), "stall_fraction": 5e-4,
                   "stall_ms": (5.0, 50.0)},
    }

    def resolved(self) -> TimingConfig:
        """The keys left null filled in from the profile."""
        prof = self.PROFILES[self.profile]
        return dataclasses.replace(self, **{k: v for k, v in prof.items() if getattr(self, k) is None})

    def check(self, err) -> None:
        if self.kind in ("trace", "histogram") and not self.file:
            err("file", f"timing kind {self.kind!r} needs a file")
        for key in ("late_fraction", "stall_fraction"):
            v = getattr(self, key)
            if v is not None and not 0 <= v <= 1:
                err(key, f"must be in [0, 1], got {v!r}")
        for key in ("late_ms", "stall_ms", "compute_ms", "read_ms", "feedback_late_ms"):
            v = getattr(self, key)
            if v is not None and (len(v) != 2 or not 0 <= v[0] <= v[1]):
                err(key, f"must be [lo, hi] with 0 <= lo <= hi, got {list(v)}")


@dataclass(frozen=True)
class LoopConfig:
    period: float = spec(0.001, in_range(1e-5, 1.0), doc="control period T [s]")
    clock: Literal["lockstep", "realtime"] = spec("realtime", doc="simulated lockstep or wall clock")
    wake: Literal["sleep", "spin"] = spec("sleep", doc="sleep to the deadline, or sleep to deadline - margin then spin")
    spin_margin: float = spec(0.0002, nonneg(), doc="spin margin before the deadline [s]")
    sync: Literal["periodic", "loop"] = spec(
        "periodic", doc="CiA 402 SYNC: periodic = a producer independent of the loop thread (python-can "
                        "send_periodic: the kernel's broadcast manager on SocketCAN), the loop wakes read_offset "
                        "after it; loop = the loop sends one after its commands (drives then sample when it does)")
    read_offset: float = spec(0.25, in_range(0, 0.8, lo_open=False, hi_open=False),
                              doc="periodic SYNC: wake this fraction of a period after each SYNC (its feedback "
                                  "has to arrive; the commands must leave before the next SYNC)")
    read_wait: float = spec(0.3, in_range(0, 0.9, lo_open=False, hi_open=False),
                            doc="periodic SYNC: wait up to this fraction of a period past the deadline for fresh "
                                "feedback")
    sync_align: bool = spec(True, doc="periodic SYNC: a cycle whose read found the next SYNC's samples becomes "
                                      "that SYNC's cycle (skipping one), so each sample is paired with the reference "
                                      "of its own instant; false: labelled by the cycle that read it (for comparison)")
    overrun_policy: Literal["count", "skip", "fault"] = spec("skip", doc="what an overrun does")
    overrun_fault_after: int = spec(10, (lambda v: v >= 1, "must be >= 1"), doc="consecutive overruns before a fault")
    overrun_warn_rate: float = spec(50.0, positive(),
                                    doc="log a WARNING when a second holds this many overruns (a normal run on a "
                                        "shared 2-vCPU VM sees a few per second: counted, not logged)")
    overrun_warn_streak: int = spec(3, (lambda v: v >= 1, "must be >= 1"),
                                    doc="or when this many consecutive cycles overrun")
    rt_priority: int | None = spec(None, in_range(1, 99, False, False), doc="SCHED_FIFO priority; null = leave")
    cpu_affinity: tuple[int, ...] | None = spec(None, doc="CPUs to pin the loop to; null = leave")
    lock_memory: bool = spec(False, doc="mlockall(MCL_CURRENT|MCL_FUTURE)")
    gc: Literal["normal", "freeze", "disable"] = spec("freeze", doc="garbage collector while running")
    switch_interval: float = spec(0.0001, in_range(1e-6, 0.1),
                                  doc="sys.setswitchinterval while running [s]: bounds how long another thread can "
                                      "hold the GIL")
    timing: TimingConfig = spec(TimingConfig(), doc="lockstep only: emulate the wall clock's late wakes and stalls")
    lean: bool = spec(True, doc="ignored, kept so that run files that set it still load: every control law is "
                                "its compiled kernel (numba, the 'sim' extra; without it the same kernel runs as "
                                "plain Python)")


@dataclass(frozen=True)
class SafetyConfig:
    reaction: Literal["hold", "zero_torque", "disable"] = spec("disable", doc="what a latched fault does")
    fallback: str = spec("tde_pd", doc="controller type used by reaction 'hold'")
    feedback_timeout_cycles: int = spec(5, (lambda v: v >= 1, "must be >= 1"),
                                        doc="fault when a joint has no fresh frame for this many cycles")
    torque_fault_ratio: float = spec(3.0, in_range(1, None, lo_open=False),
                                     doc="controller torque beyond this x the limit is a fault, not a clamp")

    def check(self, err) -> None:
        fallback = Ctx("", {})
        if not one_of(self.fallback, REGISTRY, fallback, "controller type"):
            err("fallback", fallback.issues[0].message)


@dataclass(frozen=True)
class DaemonConfig:
    socket: str | None = spec(None, doc="control socket path; null = $XDG_RUNTIME_DIR/cdr-rt.sock or "
                                        "/run/cdr-rt/cdr-rt.sock")
    status_interval: float = spec(0.5, in_range(0.5, None, lo_open=False), doc="status line refresh [s] (>= 0.5)")
    record_flush: float = spec(1.0, in_range(0.05, 10.0, False, False), doc="recording chunk flush period [s]")
    max_message: int = spec(65536, (lambda v: v >= 256, "must be >= 256"), doc="largest control-socket line [bytes]")


FAULT_KINDS = ("loss_random", "loss_burst", "duplicate", "jitter", "reorder", "corrupt_dlc", "corrupt_id",
               "corrupt_payload", "stuck_encoder", "encoder_spike", "encoder_wrap", "drive_fault", "silent_drive",
               "reboot")


@dataclass(frozen=True)
class FaultConfig:
    """A fault the simulated bus injects (simulated robots only; ignored on hardware)."""

    kind: str = spec(REQUIRED, doc="one of " + ", ".join(FAULT_KINDS))
    start: float = spec(1.0, nonneg(), doc="simulated time it begins [s]")
    duration: float | None = spec(None, positive(), doc="how long it lasts [s]; null = to the end")
    joint: int = spec(0, (lambda v: v >= 0, "must be >= 0"), doc="index of the joint whose drive it hits")
    rate: float = spec(0.0, in_range(0, 1, False, False), doc="probability per frame (loss, duplicates, jitter)")
    counts: int = spec(0, doc="encoder spike size in position steps")
    seed: int = spec(0, doc="seed of its random choices")

    def check(self, err) -> None:
        kind = Ctx("", {})
        if not one_of(self.kind, FAULT_KINDS, kind, "fault kind"):
            err("kind", kind.issues[0].message)


@dataclass(frozen=True)
class RunConfig:
    robot: RobotConfig
    controller: ControllerConfig
    case: CaseConfig
    loop: LoopConfig
    safety: SafetyConfig
    sources: dict[str, str]
    daemon: DaemonConfig = DaemonConfig()
    faults: tuple[FaultConfig, ...] = ()
    setpoints: SetpointConfig = SetpointConfig()
    live: LiveConfig = LiveConfig()
    supervision: SupervisionConfig = SupervisionConfig()

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints


# A run file without a case: the loop holds the pose the robot stands at (and, on a simulated
# robot, the simulation starts from the case defaults' initial state).
NO_CASE = {"name": "hold", "reference": {"type": "hold_measured"}}

SECTIONS = {"robot": RobotConfig, "case": CaseConfig, "loop": LoopConfig, "safety": SafetyConfig,
            "daemon": DaemonConfig, "setpoints": SetpointConfig, "live": LiveConfig,
            "supervision": SupervisionConfig}


def _n_joints_of(data: Any) -> int | None:
    if isinstance(data, dict) and isinstance(data.get("joints"), list) and data["joints"]:
        return len(data["joints"])
    return None


def detect_kind(data: Any) -> str | None:
    if not isinstance(data, dict):
        return None
    if any(k in data for k in ("robot", "controller", "case")) and "joints" not in data:
        return "run"
    if "joints" in data:
        return "robot"
    if "type" in data:
        return "controller"
    if "reference" in data or "duration" in data:
        return "case"
    return None


def load_section(kind: str, path: str | Path, n_joints: int | None = None, data=None, lines=None,
                 prefix: str = "") -> Any:
    """Load one robot / controller / case file (or an inline section) and validate it."""
    if data is None:
        data, lines = load_yaml(path)
    if kind == "robot" and n_joints is None:
        n_joints = _n_joints_of(data)
    ctx = Ctx(str(path), lines or {}, (), prefix, n_joints)
    if kind == "controller":
        out = build_controller(data, ctx)
    else:
        out = build(SECTIONS[kind], data, ctx)
    ctx.raise_if_any()
    return out


def load_run(path: str | Path, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Load a run file: its robot, controller and case may be relative paths or inline mappings.

    `overrides` maps dotted keys (controller.gains.kp, robot.plant.cable.stiffness) to
    values that replace those of the files before validation.
    """
    path = Path(path)
    data, lines = load_yaml(path)
    return _load_run_tree(data, lines, path, overrides)


def load_run_data(data: dict[str, Any], overrides: dict[str, Any] | None = None,
                  sources: dict[str, str] | None = None) -> RunConfig:
    """Validate an in-memory run tree (sections inline), e.g. a config with sweep overrides."""
    run = _load_run_tree(data, {}, Path("<memory>"), overrides)
    if sources:
        run = dataclasses.replace(run, sources=dict(sources))
    return run


# a run file's sections, in the order they are built: the robot first, as it fixes the number of
# joints the other files' vectors are checked against
RUN_SECTIONS = ("robot", "controller", "case", "loop", "safety", "daemon", "faults", "setpoints", "live",
                "supervision")


def _resolve_section(data: dict, lines, path: Path, key: str, issues: list[Issue]) -> tuple[Any, Any, str, str]:
    """(data, lines, file, prefix) of a run file's section given inline or as a path (relative to
    the run file); data is _FAIL, its issues in `issues`, where the file does not load."""
    v = data.get(key)
    if isinstance(v, str):
        sub = (path.parent / v).resolve()
        try:
            d, ln = load_yaml(sub)
        except ConfigError as exc:
            issues.extend(exc.issues)
            return _FAIL, None, str(sub), ""
        return d, ln, _rel(sub), ""
    sub_lines = {k[1:]: ln for k, ln in lines.items() if k and k[0] == key}
    return v, sub_lines, str(path), key


def _build_section(key: str, d: Any, ctx: Ctx) -> Any:
    if key == "controller":
        return build_controller(d, ctx)
    if key == "faults":
        return convert(tuple[FaultConfig, ...], d if d != {} else [], ctx)
    return build(SECTIONS[key], d, ctx)


def _load_run_tree(data: Any, lines, path: Path, overrides) -> RunConfig:
    issues: list[Issue] = []
    top = Ctx(str(path), lines)
    if not isinstance(data, dict):
        raise ConfigError([Issue(str(path), "", 1, "expected a mapping with robot, controller and case")])
    allowed = RUN_SECTIONS
    for k in data:
        if k not in allowed:
            top.child(k).error(f"unknown key{_hint(str(k), list(allowed))}")
    issues.extend(top.issues)

    # an override of a whole section (robot: OTHER.yaml, or an inline mapping) replaces it; a path
    # is relative to the run file, as in the file itself
    data = {**data, **{k: v for k, v in (overrides or {}).items() if k in allowed}}

    for k in overrides or {}:
        if k.split(".")[0] not in allowed:
            issues.append(Issue("<override>", k, None, f"unknown section {k.split('.')[0]!r}; use one of "
                                f"{', '.join(allowed)}"))
    sections: dict[str, Any] = {}
    sources: dict[str, str] = {}
    where: dict[str, Ctx] = {}           # each section's context: later checks across sections name their line
    n = None
    for key in allowed:
        if key in ("robot", "controller") and key not in data:
            issues.append(Issue(str(path), key, None, "missing required key (a path or an inline mapping)"))
            continue
        if key == "case" and key not in data:       # no motion named: hold where the robot stands
            d, ln, file, prefix = dict(NO_CASE), {}, str(path), key
        else:
            d, ln, file, prefix = (_resolve_section(data, lines, path, key, issues) if key in data
                                   else ({}, {}, str(path), key))
        if d is _FAIL:
            continue
        if overrides:
            try:
                d = apply_overrides(d, {k[len(key) + 1:]: v for k, v in overrides.items()
                                        if k.startswith(key + ".")}, prefix=key)
            except OverrideError as exc:
                issues.append(Issue("<override>", f"{key}.{exc.key}", None, exc.msg))
                continue
        sources[key] = file
        if key == "robot":
            n = _n_joints_of(d)
        ctx = Ctx(file, ln or {}, (), prefix, n)
        where[key] = Ctx(file, ln or {}, (), "", n)
        val = _build_section(key, d, ctx)
        issues.extend(ctx.issues)
        if val is not _FAIL:
            if key == "robot":
                val = apply_calibration(val, file if file != str(path) else None)
                n = val.n_joints
            sections[key] = val
    if issues:
        raise ConfigError(issues)
    run = RunConfig(sections["robot"], sections["controller"], sections["case"], sections["loop"],
                    sections["safety"], sources, sections["daemon"], sections.get("faults", ()),
                    sections["setpoints"], sections["live"], sections["supervision"])
    _check_run(run, where)
    return run


def _check_run(run: RunConfig, where: dict[str, Ctx]) -> None:
    """Checks across sections (the controller's filters against the loop's period), each issue at
    the line of the field that is wrong."""
    ctrl = where["controller"]
    ctrl.issues = []
    run.controller.estimation.check_period(run.loop.period, lambda k, m: ctrl.at(f"estimation.{k}").error(m))
    ctrl.raise_if_any()


class OverrideError(ValueError):
    """A dotted key that does not lead anywhere in the tree (names the key and where it stopped)."""

    def __init__(self, dotted: str, msg: str):
        super().__init__(f"{dotted}: {msg}")
        self.key, self.msg = dotted, msg


def apply_overrides(data: Any, overrides: dict[str, Any], prefix: str = "") -> Any:
    """Set dotted keys (a.b.0.c) in a plain YAML tree; used by variants and sweeps.

    Raises OverrideError when a key walks through a scalar or past the end of a list,
    instead of an IndexError or TypeError from deep inside.
    """

    data = copy.deepcopy(data) if data is not None else {}
    for dotted, value in overrides.items():
        if not isinstance(dotted, str) or not dotted:
            raise OverrideError(str(dotted), "expected a dotted key such as controller.gains.kp")
        keys: list[Any] = [int(k) if k.isdigit() else k for k in dotted.split(".")]
        node = data
        for depth, k in enumerate(keys):
            last = depth == len(keys) - 1
            where = ".".join([prefix] * bool(prefix) + [str(k_) for k_ in keys[:depth]]) or "<top>"
            if isinstance(node, list):
                if not isinstance(k, int) or not -len(node) <= k < len(node):
                    raise OverrideError(dotted, f"{where} is a list of {len(node)}; {k!r} is not an index in it")
                if last:
                    node[k] = value
                else:
                    node = node[k]
            elif isinstance(node, dict):
                if last:
                    node[k] = value
                else:
                    node = node.setdefault(k, {})
            else:
                raise OverrideError(dotted, f"{where} is a value ({node!r}), it has no key {k!r}")
    return data


def _rel(p: Path) -> str:
    try:
        return str(p.relative_to(Path.cwd()))
    except ValueError:
        return str(p)


def run_to_plain(run: RunConfig) -> dict[str, Any]:
    """A run as plain, picklable YAML-shaped data (sweep workers, overrides, recordings)."""
    c = run.controller
    return {"robot": to_plain(run.robot),
            "controller": {**({"purpose": c.purpose} if c.purpose else {}), "type": c.type,
                           "gains": to_plain(c.gains), "estimation": to_plain(c.estimation),
                           "bumpless_time": c.bumpless_time},
            "case": to_plain(run.case), "loop": to_plain(run.loop), "safety": to_plain(run.safety),
            "daemon": to_plain(run.daemon), "faults": to_plain(run.faults), "setpoints": to_plain(run.setpoints),
            "live": to_plain(run.live), "supervision": to_plain(run.supervision)}


def write_controller(path: Path, cfg: ControllerConfig, header: str, n_joints: int | None = None,
                     **keys: Any) -> Path:
    """A controller file of `cfg` (purpose, type, gains, estimation; `keys` replace or add top-level
    keys) under `header` as comment lines; with `n_joints`, loaded back: what is written must load."""
    plain: dict[str, Any] = {"purpose": cfg.purpose, "type": cfg.type, "gains": to_plain(cfg.gains),
                             "estimation": to_plain(cfg.estimation)}
    plain.update(keys)
    path.write_text("".join(f"# {line}\n" for line in header.splitlines())
                    + yaml.safe_dump(plain, sort_keys=False, default_flow_style=None))
    if n_joints is not None:
        load_section("controller", path, n_joints)
    return path


def to_plain(obj: Any) -> Any:
    """A config dataclass tree as plain YAML-able data (for `cdr-rt check` and recordings)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, float) and math.isinf(obj):
        return str(obj)
    return obj
