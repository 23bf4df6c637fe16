"""Sensors: reproducible seeded noise with the configured statistics, quantisation to the
DBC resolution, wheel kinematics."""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from opm_control.can import Codec, Kind, WheelSpeeds
from opm_control.vehicle import SensorSuite, VehicleParams, quantise, wheel_speeds
from opm_control.vehicle.model import VehicleState

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
P = VehicleParams.load(CONFIG_DIR / "vehicle.yaml")
CODEC = Codec.from_config(CONFIG_DIR / "can.yaml")
RES = {"wheel_speed": CODEC.resolution(Kind.WHEEL_SPEEDS, "fl"),
       "steering_angle": CODEC.resolution(Kind.STEERING_ANGLE, "steering_wheel_angle")}
N = 4000
MOVING = VehicleState(t=1.0, x=3.0, y=-2.0, yaw=3.1, vx=12.0, vy=0.1, yaw_rate=0.15,
                      steering_angle=0.04, a_x=0.5, a_y=1.8, standstill=False)


def _noiseless() -> VehicleParams:
    s = P.sensors
    return replace(P, sensors=replace(
        s, imu=replace(s.imu, accel_noise_std=0.0, yaw_rate_noise_std=0.0),
        wheel_speed=replace(s.wheel_speed, noise_std=0.0),
        steering_angle=replace(s.steering_angle, noise_std=0.0),
        gnss=replace(s.gnss, position_noise_std=0.0, yaw_noise_std=0.0, speed_noise_std=0.0,
                     yaw_rate_noise_std=0.0)))


def _readings(suite, n=50):
    return [(suite.imu.measure(MOVING), suite.wheel_speed.measure(MOVING),
             suite.steering.measure(MOVING), suite.gnss.measure(MOVING)) for _ in range(n)]


def test_same_seed_same_noise_other_seed_other_noise():
    assert _readings(SensorSuite(P, RES)) == _readings(SensorSuite(P, RES))
    assert _readings(SensorSuite(P, RES)) != _readings(SensorSuite(P, RES, seed=P.sensors.seed + 1))


def test_streams_are_independent_per_sensor():
    """Changing one sensor's noise leaves another sensor's readings unchanged."""
    louder = replace(P, sensors=replace(P.sensors, imu=replace(P.sensors.imu, accel_noise_std=1.0)))
    a = [SensorSuite(P, RES).wheel_speed.measure(MOVING) for _ in range(3)]
    b = [SensorSuite(louder, RES).wheel_speed.measure(MOVING) for _ in range(3)]
    assert a == b


def test_imu_noise_and_bias_statistics():
    imu = SensorSuite(P, RES).imu
    r = np.array([[m.a_x, m.a_y, m.yaw_rate] for m in (imu.measure(MOVING) for _ in range(N))])
    p = P.sensors.imu
    truth = np.array([MOVING.a_x + p.accel_bias_x, MOVING.a_y + p.accel_bias_y,
                      MOVING.yaw_rate + p.yaw_rate_bias])
    std = np.array([p.accel_noise_std, p.accel_noise_std, p.yaw_rate_noise_std])
    assert np.all(np.abs(r.mean(axis=0) - truth) < 4.0 * std / math.sqrt(N))
    assert r.std(axis=0) == pytest.approx(std, rel=0.06)
    assert p.accel_bias_x != 0.0 and p.yaw_rate_bias != 0.0      # the biases are really there


def test_wheel_speeds_are_quantised_to_the_dbc_step():
    ws = SensorSuite(P, RES).wheel_speed
    step = RES["wheel_speed"]
    assert step == pytest.approx(0.03125 / 3.6)
    for _ in range(100):
        r = ws.measure(MOVING)
        for v in (r.fl, r.fr, r.rl, r.rr):
            assert v / step == pytest.approx(round(v / step), abs=1e-6)
    frame = CODEC.encode(WheelSpeeds(r.fl, r.fr, r.rl, r.rr), 0)
    back = CODEC.decode_frame(frame).record
    assert (back.fl, back.fr, back.rl, back.rr) == pytest.approx((r.fl, r.fr, r.rl, r.rr), abs=1e-9)


def test_wheel_kinematics_in_a_left_turn():
    lf, lr, tw = P.chassis.lf, P.chassis.lr, P.chassis.track_width
    w = wheel_speeds(MOVING, lf, lr, tw)
    assert w.rr > w.rl and w.fr > w.fl                       # outer (right) wheels faster
    assert w.rl == pytest.approx(MOVING.vx - MOVING.yaw_rate * tw / 2)
    assert w.rr == pytest.approx(MOVING.vx + MOVING.yaw_rate * tw / 2)
    straight = replace(MOVING, yaw_rate=0.0, vy=0.0, steering_angle=0.0)
    ws = wheel_speeds(straight, lf, lr, tw)
    assert (ws.fl, ws.fr, ws.rl, ws.rr) == pytest.approx((12.0,) * 4)


def test_stopped_wheels_read_zero():
    ws = SensorSuite(P, RES).wheel_speed
    for _ in range(50):
        r = ws.measure(VehicleState())
        assert (r.fl, r.fr, r.rl, r.rr) == (0.0, 0.0, 0.0, 0.0)


def test_steering_angle_sensor_quantised_and_unbiased():
    sas = SensorSuite(P, RES).steering
    step = RES["steering_angle"]
    vals = np.array([sas.measure(MOVING).road_wheel_angle for _ in range(N)])
    assert np.allclose(vals / step, np.round(vals / step), atol=1e-6)
    assert abs(vals.mean() - MOVING.steering_angle) < 4 * max(P.sensors.steering_angle.noise_std,
                                                               step) / math.sqrt(N)
    clean = SensorSuite(_noiseless(), RES).steering.measure(MOVING)
    assert clean.road_wheel_angle == pytest.approx(quantise(MOVING.steering_angle, step))


def test_gnss_noise_and_wrapped_yaw():
    g = SensorSuite(P, RES).gnss
    r = [g.measure(MOVING) for _ in range(N)]
    xs = np.array([p.x for p in r])
    assert xs.std() == pytest.approx(P.sensors.gnss.position_noise_std, rel=0.06)
    near_pi = replace(MOVING, yaw=math.pi - 0.001)             # + noise wraps past pi
    yaws = [g.measure(near_pi).yaw for _ in range(200)]
    assert all(-math.pi < y <= math.pi for y in yaws)
    assert any(y < 0 for y in yaws) and any(y > 0 for y in yaws)
    assert g.period_s == pytest.approx(1.0 / P.sensors.gnss.rate_hz)


def test_noiseless_suite_reports_the_truth():
    s = SensorSuite(_noiseless())
    i = s.imu.measure(MOVING)
    b = P.sensors.imu
    assert (i.a_x, i.a_y, i.yaw_rate) == pytest.approx(
        (MOVING.a_x + b.accel_bias_x, MOVING.a_y + b.accel_bias_y,
         MOVING.yaw_rate + b.yaw_rate_bias))
    p = s.gnss.measure(MOVING)
    assert (p.x, p.y, p.vx) == pytest.approx((MOVING.x, MOVING.y, MOVING.vx))
