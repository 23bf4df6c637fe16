"""Sensors of the mock vehicle: IMU, wheel speeds, steering angle sensor, GNSS/INS pose.

Each sensor draws from its own numpy Generator spawned from one SeedSequence (the seed in
config/vehicle.yaml), so runs are reproducible and adding a sensor leaves the others' noise
unchanged. Quantisation steps come from the caller (the mock vehicle passes the DBC's
resolution from the codec), so they are never written down twice.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import VehicleState
from .params import (GnssParams, ImuParams, SensorParams, SteeringSensorParams, VehicleParams,
                     WheelSpeedParams)


def quantise(value: float, step: float | None) -> float:
    """Nearest multiple of ``step`` (no quantisation for None or 0)."""
    if not step:
        return value
    return round(value / step) * step


@dataclass(frozen=True)
class ImuReading:
    a_x: float          # m/s^2 body
    a_y: float          # m/s^2 body
    yaw_rate: float     # rad/s


@dataclass(frozen=True)
class WheelSpeedReading:
    fl: float           # m/s, >= 0
    fr: float
    rl: float
    rr: float


@dataclass(frozen=True)
class SteeringReading:
    road_wheel_angle: float     # rad
    road_wheel_rate: float      # rad/s (signed)


@dataclass(frozen=True)
class PoseReading:
    t: float
    x: float            # m world
    y: float
    yaw: float          # rad, wrapped to (-pi, pi]
    vx: float           # m/s body
    vy: float
    yaw_rate: float     # rad/s


class Imu:
    def __init__(self, params: ImuParams, rng: np.random.Generator):
        self.p, self.rng = params, rng

    def measure(self, s: VehicleState) -> ImuReading:
        n = self.rng.standard_normal(3)
        return ImuReading(s.a_x + self.p.accel_bias_x + self.p.accel_noise_std * n[0],
                          s.a_y + self.p.accel_bias_y + self.p.accel_noise_std * n[1],
                          s.yaw_rate + self.p.yaw_rate_bias + self.p.yaw_rate_noise_std * n[2])


def wheel_speeds(s: VehicleState, lf: float, lr: float, track: float) -> WheelSpeedReading:
    """True speed of each wheel along its own heading (front wheels steered), m/s, >= 0."""
    h = 0.5 * track
    cd, sd = math.cos(s.steering_angle), math.sin(s.steering_angle)

    def front(vx: float, vy: float) -> float:
        return max(vx * cd + vy * sd, 0.0)

    fl = front(s.vx - s.yaw_rate * h, s.vy + s.yaw_rate * lf)
    fr = front(s.vx + s.yaw_rate * h, s.vy + s.yaw_rate * lf)
    rl = max(s.vx - s.yaw_rate * h, 0.0)
    rr = max(s.vx + s.yaw_rate * h, 0.0)
    return WheelSpeedReading(fl, fr, rl, rr)


class WheelSpeedSensor:
    def __init__(self, params: WheelSpeedParams, lf: float, lr: float, track: float,
                 rng: np.random.Generator, resolution: float | None = None):
        self.p, self.rng, self.resolution = params, rng, resolution
        self._geom = (lf, lr, track)

    def measure(self, s: VehicleState) -> WheelSpeedReading:
        true = wheel_speeds(s, *self._geom)
        n = self.rng.standard_normal(4)
        out = []
        for v, e in zip((true.fl, true.fr, true.rl, true.rr), n):
            # a wheel at rest reads exactly zero (no noise on a stopped encoder)
            noisy = v + self.p.noise_std * e if v > 0.0 else 0.0
            out.append(max(quantise(noisy, self.resolution), 0.0))
        return WheelSpeedReading(*out)


class SteeringAngleSensor:
    def __init__(self, params: SteeringSensorParams, rng: np.random.Generator,
                 resolution: float | None = None, rate_resolution: float | None = None):
        self.p, self.rng = params, rng
        self.resolution, self.rate_resolution = resolution, rate_resolution

    def measure(self, s: VehicleState) -> SteeringReading:
        angle = s.steering_angle + self.p.noise_std * self.rng.standard_normal()
        return SteeringReading(quantise(angle, self.resolution),
                               quantise(s.steering_rate, self.rate_resolution))


class Gnss:
    """GNSS/INS pose at ``rate_hz`` (the caller decides when to sample)."""

    def __init__(self, params: GnssParams, rng: np.random.Generator):
        self.p, self.rng = params, rng

    @property
    def period_s(self) -> float:
        return 1.0 / self.p.rate_hz

    def measure(self, s: VehicleState) -> PoseReading:
        n = self.rng.standard_normal(6)
        yaw = s.yaw + self.p.yaw_noise_std * n[2]
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        return PoseReading(s.t, s.x + self.p.position_noise_std * n[0],
                           s.y + self.p.position_noise_std * n[1], yaw,
                           s.vx + self.p.speed_noise_std * n[3],
                           s.vy + self.p.speed_noise_std * n[4],
                           s.yaw_rate + self.p.yaw_rate_noise_std * n[5])


class SensorSuite:
    """All sensors, seeded from one seed. ``resolutions`` gives quantisation steps:
    keys 'wheel_speed' (m/s), 'steering_angle' (rad road wheel), 'steering_rate' (rad/s)."""

    def __init__(self, params: VehicleParams, resolutions: dict[str, float] | None = None,
                 seed: int | None = None):
        sp: SensorParams = params.sensors
        res = resolutions or {}
        children = np.random.SeedSequence(sp.seed if seed is None else seed).spawn(4)
        rngs = [np.random.default_rng(c) for c in children]
        ch = params.chassis
        self.imu = Imu(sp.imu, rngs[0])
        self.wheel_speed = WheelSpeedSensor(sp.wheel_speed, ch.lf, ch.lr, ch.track_width, rngs[1],
                                            res.get("wheel_speed"))
        self.steering = SteeringAngleSensor(sp.steering_angle, rngs[2], res.get("steering_angle"),
                                            res.get("steering_rate"))
        self.gnss = Gnss(sp.gnss, rngs[3])
