"""The simulated robot (sim_bus): motor (1), cable (3), rigid links (2), friction, sensor, actuator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from cdr_rt.schema import Vec, in_range, nonneg, positive, spec


@dataclass(frozen=True)
class MotorConfig:
    inertia: Vec = spec((0.5, 0.2), positive(), doc="I, motor-side inertia (eq 1) [kg m^2]")
    damping: Vec = spec((0.1, 0.02), nonneg(), doc="Dm, motor damping (eq 1) [N m s/rad]")


@dataclass(frozen=True)
class CableConfig:
    stiffness: Vec = spec((2e4, 1e4), positive(), doc="KP, cable stiffness (eq 3) [N m/rad]")
    damping: Vec = spec((50.0, 40.0), nonneg(), doc="KD, cable damping (eq 3) [N m s/rad]")


MAX_CHAIN_LINKS = 12   # planar_chain is tested up to it (tests/sim_bus/test_plant.py, tests/rt/test_many_joints.py)


@dataclass(frozen=True)
class LinksConfig:
    model: Literal["planar_2r", "single", "planar_chain"] = spec(
        "planar_2r", doc="rigid-link model (eq 2): planar_2r (2 joints), single (1 joint), or planar_chain "
        f"(vertical planar chain of 1..{MAX_CHAIN_LINKS} links, relative joint angles, q = 0 horizontal)")
    masses: Vec = spec((2.0, 1.0), positive(), doc="link masses [kg]")
    lengths: Vec = spec((0.4, 0.3), positive(), doc="link lengths [m]")
    com_fraction: Vec = spec(0.5, in_range(0, 1, hi_open=False), doc="centre of mass at this fraction of the length")
    inertia: Vec | None = spec(None, positive(), doc="link inertia about the COM; null = uniform rod m l^2/12")
    gravity: float = spec(9.81, nonneg(), doc="g0 [m/s^2]; 0 for a horizontal plane")


@dataclass(frozen=True)
class FrictionConfig:
    viscous: Vec = spec((0.5, 0.3), nonneg(), doc="Fv [N m s/rad]")
    coulomb: Vec = spec((1.0, 0.5), nonneg(), doc="Fc [N m]")
    velocity_scale: float = spec(0.01, positive(), doc="f = Fv qd + Fc tanh(qd / scale) [rad/s]")


@dataclass(frozen=True)
class SensorConfig:
    location: Literal["joint", "motor"] = spec("joint", doc="where the encoder measures position")
    bits: int | None = spec(None, in_range(1, 32, False, False),
                            doc="encoder counts per revolution = 2^bits; null = ideal")
    resolution_rad: float | None = spec(None, positive(), doc="position step at the joint [rad] (instead of bits)")
    noise_std: Vec = spec(0.0, nonneg(), doc="position noise standard deviation [rad]")
    delay_periods: int = spec(0, (lambda v: v >= 0, "must be >= 0"), doc="measurement delay [periods]")


@dataclass(frozen=True)
class ActuatorConfig:
    torque_limit: Vec | None = spec(None, positive(), doc="motor torque saturation [N m]; null = none")
    quantization: Vec = spec(0.0, nonneg(), doc="torque quantization step [N m]; 0 = ideal")


@dataclass(frozen=True)
class PlantConfig:
    motor: MotorConfig = spec(MotorConfig())
    cable: CableConfig = spec(CableConfig())
    links: LinksConfig = spec(LinksConfig())
    friction: FrictionConfig = spec(FrictionConfig())
    sensor: SensorConfig = spec(SensorConfig())
    actuator: ActuatorConfig = spec(ActuatorConfig())
    substeps: int = spec(5, in_range(1, 1000, False, False), doc="RK4 sub-steps per control period")
    brakes: bool = spec(True, doc="simulated drives hold the motor with a brake while they produce no torque")
    drive_clock_ppm: Vec = spec(0.0, in_range(-1000, 1000, False, False),
                                doc="each simulated drive's crystal against the host's clock [ppm]: a timer on the "
                                    "drive's own clock (ODrive's encoder estimates) runs that much fast (+) or slow; "
                                    "0 = the host's clock")


def check_plant_for(plant: PlantConfig, n_joints: int, err) -> None:
    """Checks of the plant that need the robot's joint count (err(key, message), key under plant)."""
    if plant.links.model == "planar_2r" and n_joints != 2:
        err("links.model", f"planar_2r needs 2 joints, the robot has {n_joints}")
    if plant.links.model == "single" and n_joints != 1:
        err("links.model", f"single needs 1 joint, the robot has {n_joints}")
    if plant.links.model == "planar_chain" and not 1 <= n_joints <= MAX_CHAIN_LINKS:
        err("links.model", f"planar_chain takes 1 to {MAX_CHAIN_LINKS} joints, the robot has {n_joints}")
