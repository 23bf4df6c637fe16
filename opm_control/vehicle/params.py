"""Dataclasses for config/vehicle.yaml, converted to SI (degrees become radians here)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from ..config_fields import number, section
from ..paths import config_path

VEHICLE_CONFIG_FILE = "vehicle.yaml"


class VehicleConfigError(ValueError):
    pass


def _section(doc: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    return section(doc, key, VEHICLE_CONFIG_FILE, VehicleConfigError)


def _num(sec: Mapping[str, Any], key: str, where: str, **sign: bool) -> float:
    return number(sec, key, where, VehicleConfigError, **sign)


@dataclass(frozen=True)
class ChassisParams:
    mass: float                      # kg
    yaw_inertia: float               # kg m^2
    lf: float                        # m
    lr: float                        # m
    cornering_stiffness_front: float  # N/rad per axle
    cornering_stiffness_rear: float   # N/rad per axle
    track_width: float               # m
    tyre_friction: float             # -
    gravity: float                   # m/s^2

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    @property
    def understeer_gradient(self) -> float:
        """K = m/L (lr/Cf - lf/Cr), rad per m/s^2: delta = L/R + K a_y in steady cornering."""
        return self.mass / self.wheelbase * (self.lr / self.cornering_stiffness_front
                                             - self.lf / self.cornering_stiffness_rear)


@dataclass(frozen=True)
class ResistanceParams:
    rolling_coefficient: float
    air_density: float               # kg/m^3
    drag_area: float                 # m^2


@dataclass(frozen=True)
class SteeringParams:
    max_angle: float                 # rad road wheel
    time_constant: float             # s
    max_rate: float                  # rad/s road wheel


@dataclass(frozen=True)
class PowertrainParams:
    max_drive_force: float           # N
    max_power: float                 # W
    time_constant: float             # s


@dataclass(frozen=True)
class BrakeParams:
    max_brake_force: float           # N
    time_constant: float             # s
    max_pressure: float              # Pa at full brake


@dataclass(frozen=True)
class MdpsParams:
    override_torque: float           # Nm


@dataclass(frozen=True)
class IntegrationParams:
    rate_hz: float
    blend_speed_low: float           # m/s
    blend_speed_high: float          # m/s
    kinematic_relax_time: float      # s
    standstill_speed: float          # m/s

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ImuParams:
    accel_noise_std: float           # m/s^2
    accel_bias_x: float              # m/s^2
    accel_bias_y: float              # m/s^2
    yaw_rate_noise_std: float        # rad/s
    yaw_rate_bias: float             # rad/s


@dataclass(frozen=True)
class WheelSpeedParams:
    noise_std: float                 # m/s


@dataclass(frozen=True)
class SteeringSensorParams:
    noise_std: float                 # rad road wheel


@dataclass(frozen=True)
class GnssParams:
    rate_hz: float
    position_noise_std: float        # m
    yaw_noise_std: float             # rad
    speed_noise_std: float           # m/s
    yaw_rate_noise_std: float        # rad/s


@dataclass(frozen=True)
class SensorParams:
    seed: int
    imu: ImuParams
    wheel_speed: WheelSpeedParams
    steering_angle: SteeringSensorParams
    gnss: GnssParams


@dataclass(frozen=True)
class VehicleParams:
    chassis: ChassisParams
    resistance: ResistanceParams
    steering: SteeringParams
    powertrain: PowertrainParams
    brake: BrakeParams
    mdps: MdpsParams
    integration: IntegrationParams
    sensors: SensorParams

    @classmethod
    def load(cls, path: str | Path | None = None) -> "VehicleParams":
        p = Path(path) if path is not None else config_path(VEHICLE_CONFIG_FILE)
        with open(p, encoding="utf-8") as f:
            return cls.from_dict(yaml.safe_load(f))

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> "VehicleParams":
        c = _section(doc, "chassis")
        chassis = ChassisParams(
            mass=_num(c, "mass_kg", "chassis", positive=True),
            yaw_inertia=_num(c, "yaw_inertia_kgm2", "chassis", positive=True),
            lf=_num(c, "lf_m", "chassis", positive=True),
            lr=_num(c, "lr_m", "chassis", positive=True),
            cornering_stiffness_front=_num(c, "cornering_stiffness_front_n_per_rad", "chassis",
                                           positive=True),
            cornering_stiffness_rear=_num(c, "cornering_stiffness_rear_n_per_rad", "chassis",
                                          positive=True),
            track_width=_num(c, "track_width_m", "chassis", positive=True),
            tyre_friction=_num(c, "tyre_friction", "chassis", positive=True),
            gravity=_num(c, "gravity_mps2", "chassis", positive=True))
        r = _section(doc, "resistance")
        resistance = ResistanceParams(
            rolling_coefficient=_num(r, "rolling_coefficient", "resistance", nonneg=True),
            air_density=_num(r, "air_density_kgpm3", "resistance", nonneg=True),
            drag_area=_num(r, "drag_area_m2", "resistance", nonneg=True))
        s = _section(doc, "steering")
        steering = SteeringParams(
            max_angle=math.radians(_num(s, "max_road_wheel_angle_deg", "steering", positive=True)),
            time_constant=_num(s, "time_constant_s", "steering", positive=True),
            max_rate=math.radians(_num(s, "max_rate_deg_s", "steering", positive=True)))
        pt = _section(doc, "powertrain")
        powertrain = PowertrainParams(
            max_drive_force=_num(pt, "max_drive_force_n", "powertrain", positive=True),
            max_power=_num(pt, "max_power_w", "powertrain", positive=True),
            time_constant=_num(pt, "time_constant_s", "powertrain", positive=True))
        b = _section(doc, "brake")
        brake = BrakeParams(
            max_brake_force=_num(b, "max_brake_force_n", "brake", positive=True),
            time_constant=_num(b, "time_constant_s", "brake", positive=True),
            max_pressure=1.0e5 * _num(b, "max_pressure_bar", "brake", positive=True))
        md = _section(doc, "mdps")
        mdps = MdpsParams(override_torque=_num(md, "override_torque_nm", "mdps", positive=True))
        i = _section(doc, "integration")
        integration = IntegrationParams(
            rate_hz=_num(i, "rate_hz", "integration", positive=True),
            blend_speed_low=_num(i, "blend_speed_low_mps", "integration", positive=True),
            blend_speed_high=_num(i, "blend_speed_high_mps", "integration", positive=True),
            kinematic_relax_time=_num(i, "kinematic_relax_time_s", "integration", positive=True),
            standstill_speed=_num(i, "standstill_speed_mps", "integration", positive=True))
        if integration.blend_speed_high <= integration.blend_speed_low:
            raise VehicleConfigError("integration: blend_speed_high_mps must exceed "
                                     "blend_speed_low_mps")
        if integration.kinematic_relax_time < 2.0 * integration.dt:
            raise VehicleConfigError("integration: kinematic_relax_time_s must be at least two "
                                     "steps (RK4 stability)")
        se = _section(doc, "sensors")
        imu, ws = _section(se, "imu"), _section(se, "wheel_speed")
        sa, g = _section(se, "steering_angle"), _section(se, "gnss")
        seed = se.get("seed")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise VehicleConfigError(f"sensors.seed: must be an integer, got {seed!r}")
        d2r = math.pi / 180.0
        sensors = SensorParams(
            seed=seed,
            imu=ImuParams(
                accel_noise_std=_num(imu, "accel_noise_std_mps2", "sensors.imu", nonneg=True),
                accel_bias_x=_num(imu, "accel_bias_x_mps2", "sensors.imu"),
                accel_bias_y=_num(imu, "accel_bias_y_mps2", "sensors.imu"),
                yaw_rate_noise_std=d2r * _num(imu, "yaw_rate_noise_std_deg_s", "sensors.imu",
                                              nonneg=True),
                yaw_rate_bias=d2r * _num(imu, "yaw_rate_bias_deg_s", "sensors.imu")),
            wheel_speed=WheelSpeedParams(_num(ws, "noise_std_mps", "sensors.wheel_speed",
                                              nonneg=True)),
            steering_angle=SteeringSensorParams(
                d2r * _num(sa, "noise_std_road_wheel_deg", "sensors.steering_angle", nonneg=True)),
            gnss=GnssParams(
                rate_hz=_num(g, "rate_hz", "sensors.gnss", positive=True),
                position_noise_std=_num(g, "position_noise_std_m", "sensors.gnss", nonneg=True),
                yaw_noise_std=d2r * _num(g, "yaw_noise_std_deg", "sensors.gnss", nonneg=True),
                speed_noise_std=_num(g, "speed_noise_std_mps", "sensors.gnss", nonneg=True),
                yaw_rate_noise_std=d2r * _num(g, "yaw_rate_noise_std_deg_s", "sensors.gnss",
                                              nonneg=True)))
        return cls(chassis, resistance, steering, powertrain, brake, mdps, integration, sensors)
