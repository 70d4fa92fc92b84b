"""Configuration of the simulator: one small dataclass per physical effect.

Every effect has ``enabled`` and its sizes (SI units). ``SimConfig.all_off()``
switches every effect and the sensor noise off; the simulator then computes exactly
the crude-model accelerations with the ``base`` parameters (survey eq. 1), which is
what the tests check against :class:`heli_torch.dynamics.CrudeModel`.

``to_dict`` / ``from_dict`` round-trip through plain dicts (YAML, JSON, Hydra);
unknown keys raise ``ValueError`` naming them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

__all__ = [
    "SimConfig",
    "RotorConfig",
    "TranslationalLiftConfig",
    "RotorSpeedConfig",
    "FlappingConfig",
    "TorqueConfig",
    "QuadraticDragConfig",
    "WindConfig",
    "GroundEffectConfig",
    "PayloadConfig",
    "CgOffsetConfig",
    "CyclicCrossCouplingConfig",
    "ActuatorLagConfig",
    "ControlsConfig",
    "InertiaErrorConfig",
    "SensorConfig",
    "GroundConfig",
    "BASE_PARAMS",
    "NOMINAL_ROTOR_SPEED",
]

NOMINAL_ROTOR_SPEED = 1600.0 * 2.0 * math.pi / 60.0  # rad/s (1600 rpm headspeed)

_I = (0.18, 0.34, 0.28)
# Crude-form parameters (names as heli_torch.dynamics.crude.PARAM_NAMES). The numbers
# are copied from the crude model's XCell-Tempest defaults on purpose: the simulator
# shares conventions with the model, never its code.
BASE_PARAMS: dict[str, float] = {
    "A_x": -0.18, "A_y": -0.43, "A_z": -0.49,
    "B_x": -12.78, "B_y": -10.12, "B_z": -8.16,
    "C_1": 33.04, "C_2": -33.32, "C_3": 70.54, "C_4": -42.15,
    "D_0": -0.54, "D_1": 0.0, "D_2": 0.0, "D_3": 0.0, "D_4": 0.0,
    "E_x": (_I[1] - _I[2]) / _I[0],
    "E_y": (_I[2] - _I[0]) / _I[1],
    "E_z": (_I[0] - _I[1]) / _I[2],
}  # fmt: skip


@dataclass
class RotorConfig:
    """Main-rotor geometry and aerodynamics (always present; used by the effects)."""

    radius: float = 0.8  # m
    solidity: float = 0.05  # sigma = blades * chord / (pi R)
    lift_slope: float = 5.7  # a, 1/rad
    profile_drag: float = 0.006  # C_d0
    air_density: float = 1.225  # rho, kg/m^3
    collective_range_deg: float = 12.0  # theta_0 = u_4 * range (symmetric: inverted flight)
    hub_height: float = 0.25  # m, rotor hub above the centre of gravity


@dataclass
class TranslationalLiftConfig:
    """Blade-element thrust with momentum (Glauert) inflow: translational lift, climb
    and descent (vortex-ring, windmill) dependence. Replaces ``C_4 u_4 + D_4`` and the
    heave damping ``A_z w`` (which then emerges from the inflow)."""

    enabled: bool = True
    inflow_time_constant: float = 0.05  # s, first-order dynamic inflow


@dataclass
class RotorSpeedConfig:
    """Rotor speed Omega as a state: governor (PI) + engine power limit vs rotor drag."""

    enabled: bool = True
    rotor_inertia: float = 0.1  # I_r, kg m^2
    max_power: float = 1500.0  # W, engine power limit (heavy collective droops Omega)
    governor_kp: float = 0.6  # N m / (rad/s)
    governor_ki: float = 1.6  # N m / rad
    engine_on: bool = True  # initial engine state (HeliSim.engine_on is settable)
    cyclic_torque: float = 0.0  # N m per unit cyclic^2 (u_1^2 + u_2^2): blade profile drag rising with cyclic pitch
    collective_torque: float = 0.0  # N m per unit collective^2 (u_4^2): profile drag rising with collective pitch


@dataclass
class FlappingConfig:
    """First-order tip-path-plane tilt (servo/flapping lag) driven by cyclic.
    Replaces ``B_x p + C_1 u_1`` and ``B_y q + C_2 u_2``; rate damping emerges."""

    enabled: bool = True
    time_constant: float = 0.05  # tau_f, s
    hub_stiffness: float = 40.0  # K_beta, N m / rad (at nominal rotor speed)


@dataclass
class TorqueConfig:
    """Main-rotor torque reaction on yaw and a tail rotor geared to Omega (thrust ~
    Omega^2 pitch), its side force and rolling moment. Replaces ``C_3 u_3 + D_3``
    and ``D_0``; collective-yaw coupling falls out of it."""

    enabled: bool = True
    tail_arm: float = 0.9  # m, tail rotor behind the c.g.
    tail_height: float = 0.1  # m, tail rotor above the c.g.
    tail_radius: float = 0.13  # m (induced power of the tail rotor)


@dataclass
class QuadraticDragConfig:
    """Fuselage drag ``-1/2 rho CdA |v| v`` per body axis (air-relative). With
    ``replace_linear`` it replaces the crude linear drag ``A_x u, A_y v, A_z w`` (which
    lumps rotor and fuselage effects; at 10 m/s ``A_x u`` is ten times a small
    helicopter's fuselage drag and would dominate an autorotative glide)."""

    enabled: bool = True
    drag_area: tuple[float, float, float] = (0.03, 0.1, 0.15)  # C_d A, m^2 (x, y, z)
    replace_linear: bool = True


@dataclass
class WindConfig:
    """Steady wind plus Ornstein-Uhlenbeck (first-order Gauss-Markov) turbulence."""

    enabled: bool = True
    steady: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, NED (air velocity)
    turbulence_std: tuple[float, float, float] = (0.3, 0.3, 0.15)  # m/s, NED
    turbulence_time_constant: float = 2.0  # s


@dataclass
class GroundEffectConfig:
    """Cheeseman-Bennett ``T_IGE / T_OGE = 1 / (1 - (R/4z)^2 / (1 + (V/v_h)^2))``,
    tapered smoothly to none between ``full_below`` and ``none_above`` diameters."""

    enabled: bool = True
    full_below_diameters: float = 1.0
    none_above_diameters: float = 2.0
    min_height_radii: float = 0.5  # z clamp (the formula is singular at R/4)


@dataclass
class PayloadConfig:
    """Time-varying mass (fuel burn / payload release): ``mdot = mass_rate``.
    ``HeliSim.set_mass`` works whether or not this is enabled."""

    enabled: bool = False
    mass_rate: float = 0.0  # kg/s
    min_mass: float = 1.0  # kg
    max_mass: float = 0.0  # kg, the mass stops growing here (0: no limit)
    initial_mass: float = 0.0  # kg, the mass at construction (0: the nominal ``SimConfig.mass``)


@dataclass
class CgOffsetConfig:
    """Centre of gravity displaced from the rotor shaft: thrust makes a moment."""

    enabled: bool = True
    offset: tuple[float, float, float] = (0.01, 0.005, 0.0)  # m, c.g. position in body axes


@dataclass
class CyclicCrossCouplingConfig:
    """Rotor phase lag: the cyclic moment vector is rotated by ``phase_deg`` (so
    longitudinal cyclic also rolls and lateral cyclic also pitches)."""

    enabled: bool = True
    phase_deg: float = 8.0


@dataclass
class ActuatorLagConfig:
    """First-order servo lag on all four inputs."""

    enabled: bool = True
    time_constant: float = 0.03  # s


@dataclass
class ControlsConfig:
    """Servo mapping of the commanded controls: ``u_applied = clip(scale u, -limit, limit)``
    per channel (a miscalibrated servo throw, a mechanical travel limit). Off: ``u``."""

    enabled: bool = False
    scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    limit: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)


@dataclass
class InertiaErrorConfig:
    """The true moments of inertia are ``scale`` times the nominal ones: every angular
    acceleration (about body x, y, z) is divided by ``scale``."""

    enabled: bool = False
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class SensorConfig:
    """Estimator-like measurement errors: per channel an Ornstein-Uhlenbeck (colored)
    error with stationary std ``*_std`` and correlation time ``*_time`` (0: white,
    redrawn every ``step``)."""

    enabled: bool = True
    pos_std: float = 0.07  # m
    vel_std: float = 0.05  # m/s
    att_std_deg: float = 0.4  # deg (body rotation vector, per axis)
    rate_std: float = 0.015  # rad/s
    rotor_speed_std: float = 1.0  # rad/s (tachometer)
    pos_time: float = 1.0  # s
    vel_time: float = 0.3
    att_time: float = 0.5
    rate_time: float = 0.0
    rotor_speed_time: float = 0.0
    rate_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s, constant gyro bias (p, q, r)
    att_offset_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # deg, constant attitude error (body rotation vector)


@dataclass
class GroundConfig:
    """Ground plane at height 0 (h = -pos_d): contact, friction, crash detection."""

    crash_vertical_speed: float = 1.5  # m/s, downwards at contact
    crash_tilt_deg: float = 30.0  # attitude from level at contact
    friction: float = 0.6  # Coulomb coefficient on the skids
    level_time_constant: float = 0.05  # s, a helicopter resting on its skids settles level


_EFFECTS = (
    "translational_lift", "rotor_speed", "flapping", "torque", "quadratic_drag", "wind",
    "ground_effect", "payload", "cg_offset", "cyclic_cross_coupling", "actuator_lag", "controls", "inertia_error",
)  # fmt: skip


@dataclass
class SimConfig:
    """Everything the simulator needs. Units SI; angles in degrees only where named."""

    physics_hz: float = 200.0
    mass: float = 5.0  # kg (nominal; the crude-form base accelerations are per this mass)
    inertia: tuple[float, float, float] = _I  # kg m^2, (I_xx, I_yy, I_zz)
    gravity: float = 9.80665  # m/s^2
    nominal_rotor_speed: float = NOMINAL_ROTOR_SPEED  # Omega_0, rad/s
    base: dict[str, float] = field(default_factory=lambda: dict(BASE_PARAMS))
    rotor: RotorConfig = field(default_factory=RotorConfig)
    translational_lift: TranslationalLiftConfig = field(default_factory=TranslationalLiftConfig)
    rotor_speed: RotorSpeedConfig = field(default_factory=RotorSpeedConfig)
    flapping: FlappingConfig = field(default_factory=FlappingConfig)
    torque: TorqueConfig = field(default_factory=TorqueConfig)
    quadratic_drag: QuadraticDragConfig = field(default_factory=QuadraticDragConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    ground_effect: GroundEffectConfig = field(default_factory=GroundEffectConfig)
    payload: PayloadConfig = field(default_factory=PayloadConfig)
    cg_offset: CgOffsetConfig = field(default_factory=CgOffsetConfig)
    cyclic_cross_coupling: CyclicCrossCouplingConfig = field(default_factory=CyclicCrossCouplingConfig)
    actuator_lag: ActuatorLagConfig = field(default_factory=ActuatorLagConfig)
    controls: ControlsConfig = field(default_factory=ControlsConfig)
    inertia_error: InertiaErrorConfig = field(default_factory=InertiaErrorConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)

    EFFECTS = _EFFECTS  # names of the switchable effects (class attribute, not a field)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if self.physics_hz < 100.0:
            raise ValueError(f"physics_hz must be >= 100, got {self.physics_hz}")
        if self.mass <= 0 or min(self.inertia) <= 0:
            raise ValueError(f"mass and inertia must be positive, got {self.mass}, {self.inertia}")
        if len(self.inertia) != 3:
            raise ValueError(f"inertia must have 3 values (I_xx, I_yy, I_zz), got {self.inertia}")
        unknown = set(self.base) - set(BASE_PARAMS)
        if unknown:
            raise ValueError(f"unknown base parameter(s) {sorted(unknown)}; expected among {list(BASE_PARAMS)}")
        self.base = {**BASE_PARAMS, **{k: float(v) for k, v in self.base.items()}}
        for name in ("inflow_time_constant",):
            if getattr(self.translational_lift, name) <= 0:
                raise ValueError(f"translational_lift.{name} must be > 0")
        if self.flapping.time_constant <= 0 or self.actuator_lag.time_constant <= 0:
            raise ValueError("flapping.time_constant and actuator_lag.time_constant must be > 0")
        if self.rotor_speed.rotor_inertia <= 0 or self.wind.turbulence_time_constant <= 0:
            raise ValueError("rotor_speed.rotor_inertia and wind.turbulence_time_constant must be > 0")
        if min(self.inertia_error.scale) <= 0 or min(self.controls.limit) <= 0:
            raise ValueError(f"inertia_error.scale and controls.limit must be > 0, got {self.inertia_error.scale}, {self.controls.limit}")
        if self.payload.initial_mass < 0 or self.payload.max_mass < 0:
            raise ValueError("payload.initial_mass and payload.max_mass must be >= 0 (0: nominal / no limit)")

    @classmethod
    def all_off(cls, **overrides: Any) -> "SimConfig":
        """Every effect and the sensor noise off: the crude model with ``base``."""
        cfg = cls(**overrides)
        for name in _EFFECTS:
            getattr(cfg, name).enabled = False
        cfg.sensors.enabled = False
        return cfg

    def enabled_effects(self) -> tuple[str, ...]:
        return tuple(n for n in _EFFECTS if getattr(self, n).enabled)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples become lists)."""

        def conv(v: Any) -> Any:
            if dataclasses.is_dataclass(v):
                return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
            if isinstance(v, (tuple, list)):
                return [conv(x) for x in v]
            if isinstance(v, dict):
                return {k: conv(x) for k, x in v.items()}
            return v

        return conv(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SimConfig":
        """Build from a (partial) nested dict; missing keys keep their defaults.

        Raises:
            ValueError: unknown keys (named with their path), or a section that is not a dict.
        """
        return _build(cls, d, "")


def _build(dc: type, d: Mapping[str, Any], path: str):
    if not isinstance(d, Mapping):
        raise ValueError(f"config section {path or '<root>'!r} must be a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(dc)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        where = f" in {path!r}" if path else ""
        raise ValueError(f"unknown sim config key(s){where}: {[path + '.' + k if path else k for k in unknown]}; "
                         f"expected among {sorted(fields)}")
    kwargs = {}
    for k, v in d.items():
        f = fields[k]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kwargs[k] = _build(type(default), v, f"{path}.{k}" if path else k)
        elif isinstance(default, tuple):
            kwargs[k] = tuple(float(x) for x in v)
            if len(kwargs[k]) != len(default):
                raise ValueError(f"config key {k!r} needs {len(default)} values, got {list(v)}")
        elif isinstance(default, dict):
            kwargs[k] = dict(v)
        elif isinstance(default, bool):
            kwargs[k] = bool(v)
        else:
            kwargs[k] = type(default)(v)
    return dc(**kwargs)
