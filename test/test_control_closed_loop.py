"""Short closed loop in-process: planner profile, controller, vehicle model, sensors and the
estimator (opm_control/control/sim.py) on a 280 m route with a 20 m-radius corner, as the
urban block's. The full routes are measured in docs/controller.md."""
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import Controller, ControllerConfig
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import VehicleParams


@lru_cache(maxsize=None)
def profile(name):
    g = R.integrate(R.straight(120) + R.turn(-90, 20, 10) + R.straight(120), step=1.0)
    route = Route.from_polyline(g["x"][::2], g["y"][::2])      # smoothed like config/routes
    return VelocityPlanner().plan(route, preset(name))


@lru_cache(maxsize=None)
def run(name, **opts):
    return simulate(profile(name), preset(name), SimOptions(**opts),
                    config=ControllerConfig.load())


@pytest.mark.parametrize("name", ["road_test", "cautious"])
def test_compliance_lateral_error_and_time_with_the_estimator(name):
    m = run(name).metrics()
    assert m["stop_reason"] == "trajectory_end"
    assert m["accel_pct"] >= 99.5                  # truth, 10 Hz, as the paper counts
    assert m["jerk_pct_truth"] >= 98.5
    assert m["accel_pct_est"] >= 99.0              # what the estimator reports
    assert m["jerk_pct_est"] >= 97.0
    assert m["lat_err_max_cm"] < 5.0 and m["lat_err_rms_cm"] < 2.0
    assert 0.0 < m["travel_time_pct"] < 3.0        # 1/lambda = +1.3 %, start and stop on top


@pytest.mark.parametrize("name", ["road_test", "cautious"])
def test_estimated_jerk_beats_differentiating_the_imu_fivefold(name):
    m = run(name).metrics()
    assert m["jerk_rms_est_x"] < m["jerk_rms_diff_x"] / 5.0
    assert m["jerk_rms_est_y"] < m["jerk_rms_diff_y"] / 5.0


def test_heavier_car_and_actuator_delay_stay_stable():
    """20 % more mass than the controller assumes and 50 ms extra actuator dead time."""
    m = run("cautious", mass_factor=1.2, extra_delay=0.05).metrics()
    assert m["stop_reason"] == "trajectory_end"
    assert m["accel_pct"] >= 99.0 and m["jerk_pct_truth"] >= 97.0
    assert m["lat_err_max_cm"] < 10.0
    assert m["travel_time_pct"] < 4.0


def test_one_step_is_cheap():
    m = run("road_test").metrics()
    assert m["step_us_p50"] < 2000.0               # 50 Hz leaves 20 000 us


def test_controller_builds_from_config_and_its_output_is_bounded():
    cfg = ControllerConfig.load()
    assert cfg.rate_hz == 50.0 and 0.9 < cfg.speed_scale <= 1.0
    ctl = Controller(cfg, VehicleParams.load())
    assert np.all(ctl.lat.poles < 1.0)
    res = run("road_test")
    assert np.all(np.abs(res.a_y) <= preset("road_test").a_y_max)
