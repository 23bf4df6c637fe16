"""The estimator when the localisation pose arrives before the CAN feedback (as on the car
and in the multi-process closed loop: the controller hears the pose seconds before the bridge
is up): the gyro bias must not be learnt from the pose's yaw noise meanwhile."""
import math

import numpy as np

from opm_control.control.config import ControllerConfig
from opm_control.control.estimator import StateEstimator
from opm_control.vehicle.params import VehicleParams

BIAS = math.radians(0.05)            # rad/s, the gyro's (config/vehicle.yaml's value)


def _at_rest(pose_only_s: float, seed: int = 3):
    est = StateEstimator(VehicleParams.load(), ControllerConfig.load().estimator)
    rng = np.random.default_rng(seed)
    yaw_std, pos_std, gyro_std = math.radians(0.2), 0.02, math.radians(0.1)
    t, k = 0.0, 0
    while t < pose_only_s + 4.0:
        t = k * 0.01
        if k % 5 == 0:                                    # GNSS/INS pose, 20 Hz
            est.pose(t, pos_std * rng.standard_normal(), pos_std * rng.standard_normal(),
                     yaw_std * rng.standard_normal(), 0.0, 0.0, 0.0)
        if t >= pose_only_s:                              # the CAN feedback from then on
            est.imu(t, 0.0, 0.0, BIAS + gyro_std * rng.standard_normal())
            if k % 2 == 0:
                est.vehicle_speed(t, 0.0)
        k += 1
    return est, t


def test_gyro_bias_and_heading_at_rest_after_a_pose_only_start():
    for seed in range(5):
        est, t = _at_rest(pose_only_s=10.0, seed=seed)
        b = est.pose_kf.x[3, 0]
        e = est.estimate(t)
        assert abs(b - BIAS) < math.radians(0.02), (seed, math.degrees(b))
        assert abs(e.yaw) < 0.002, (seed, e.yaw)


def test_pose_only_start_learns_nothing_of_the_gyro():
    est, _ = _at_rest(pose_only_s=10.0)
    est2 = StateEstimator(VehicleParams.load(), ControllerConfig.load().estimator)
    rng = np.random.default_rng(0)
    for k in range(200):                                  # 10 s of poses, no gyro
        est2.pose(k * 0.05, 0.0, 0.0, math.radians(0.2) * rng.standard_normal(), 0.0, 0.0, 0.0)
    assert est2.pose_kf.x[3, 0] == 0.0
