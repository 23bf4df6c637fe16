"""config/controller.yaml -> ControllerConfig (SI: degrees become radians here)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import yaml

from ..config_fields import number, numbers, section
from ..paths import checkout_config_path
from .estimator import EstimatorConfig
from .lag import LagEstimatorConfig
from .lateral import LateralConfig
from .longitudinal import LongitudinalConfig

CONTROLLER_CONFIG_FILE = "controller.yaml"


class ControllerConfigError(ValueError):
    pass


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 50.0                 # controller step rate
    speed_scale: float = 0.9875           # lambda: the plan is re-timed by it (docs)
    plan_clock_gain: float = 2.0          # 1/s, pull of the plan clock to the car's position
    plan_clock_v_min: float = 1.0         # m/s, below: the plan clock runs with time
    pose_timeout: float = 0.25            # s: older pose -> stale input -> controlled stop
    speed_timeout: float = 0.1            # s: older wheel speeds -> stale
    imu_timeout: float = 0.1              # s
    max_lateral_error: float = 1.5        # m: further off the path -> controlled stop
    end_distance: float = 0.5             # m before the end where the final stop takes over
    mass_factor: float = 1.0              # the controller's mass / vehicle.yaml's
    adapt_mass: bool = True               # use the estimator's map gain (m_nom / m)
    accel_gain_range: tuple[float, float] = (0.7, 1.3)
    accel_gain_step: float = 0.01         # rebuild the map when the gain moved this much
    accel_gain_max_std: float = 0.01      # adapt only once the estimate is this certain
    adapt_offset: bool = True             # and its offset d (extra resistance, grade)
    accel_offset_limit: float = 0.3       # m/s^2, |d| used at most
    accel_offset_max_std: float = 0.02    # m/s^2: use d only once known this well
    accel_offset_min_speed: float = 2.0   # m/s: and taken up only above this
    accel_offset_fade_speed: float = 0.2  # m/s: d fades linearly to none at rest below this
    opm_transition_margin_s: float = 0.5  # s of plan time after the new plan's transition
                                          # before a changed OPM replaces the lenient one
    safety_accel_margin: float = 0.3      # m/s^2: can.yaml's accel_margin_mps2 (rule 4)
    safety_brake_load_allowance: float = 0.25  # can.yaml's brake_load_allowance (rule 4)
    safety_standstill_speed: float = 0.1  # m/s: can.yaml's standstill_speed_mps
    safety_opm_hold: float = 10.0         # s: can.yaml's opm_change_hold_s
    lateral: LateralConfig = field(default_factory=LateralConfig)
    longitudinal: LongitudinalConfig = field(default_factory=LongitudinalConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @classmethod
    def load(cls, path: str | Path | None = None) -> "ControllerConfig":
        """From ``path``, else config/controller.yaml: the one beside this code when it runs
        from a source checkout (so code and gains match while an older install sits on the
        ament prefix), else the installed share/ one."""
        if path is None:
            path = checkout_config_path(CONTROLLER_CONFIG_FILE)
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
        if not isinstance(doc, Mapping):
            raise ControllerConfigError(f"{path}: expected a mapping")
        return cls.from_dict(doc)

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> "ControllerConfig":
        top = _sec(doc, "controller")
        lat = _sec(doc, "lateral")
        lon = _sec(doc, "longitudinal")
        est = _sec(doc, "estimator")
        d2r = math.pi / 180.0
        lateral = LateralConfig(
            q=tuple(float(v) for v in _list(lat, "q", 5, "lateral")),
            r=_num(lat, "r", "lateral", positive=True),
            q_ff=tuple(float(v) for v in _list(lat, "q_ff", 5, "lateral")),
            r_ff=_num(lat, "r_ff", "lateral", positive=True),
            r_ff_exponent=_num(lat, "r_ff_weight_exponent", "lateral"),
            r_ff_speed=_num(lat, "r_ff_weight_speed_mps", "lateral", positive=True),
            preview_s=_num(lat, "preview_s", "lateral", positive=True),
            curvature_smoothing_m=_num(lat, "curvature_smoothing_m", "lateral", nonneg=True),
            dead_time_s=_num(lat, "dead_time_s", "lateral", nonneg=True),
            speeds=tuple(_list(lat, "schedule_speeds_mps", 3, "lateral")),
            max_angle=d2r * _num(lat, "max_road_wheel_angle_deg", "lateral", positive=True),
            rate_speed=tuple(_list(lat, "rate_limit_speed_mps", None, "lateral")),
            rate_windup=tuple(d2r * v for v in _list(lat, "rate_limit_windup_deg_s", None,
                                                     "lateral")),
            rate_unwind=tuple(d2r * v for v in _list(lat, "rate_limit_unwind_deg_s", None,
                                                     "lateral")),
            fb_filter_s=_num(lat, "feedback_filter_s", "lateral", nonneg=True),
            r_exponent=_num(lat, "weight_exponent", "lateral"),
            r_speed=_num(lat, "weight_speed_mps", "lateral", positive=True),
            r_low_exponent=_num(lat, "weight_low_exponent", "lateral"),
            r_low_speed=_num(lat, "weight_low_speed_mps", "lateral", positive=True),
            adapt_understeer=bool(lat.get("adapt_understeer", True)),
            understeer_memory_s=_num(lat, "understeer_memory_s", "lateral", positive=True),
            understeer_min_speed=_num(lat, "understeer_min_speed_mps", "lateral",
                                      positive=True),
            understeer_max_yaw_accel=_num(lat, "understeer_max_yaw_accel_rad_s2", "lateral",
                                          positive=True),
            understeer_prior=_num(lat, "understeer_prior_mps2_sq", "lateral", positive=True),
            understeer_range=tuple(float(v) for v in _list(lat, "understeer_range_rad_per_mps2",
                                                           2, "lateral")),
            understeer_dead_band=_num(lat, "understeer_dead_band_rad_per_mps2", "lateral",
                                      nonneg=True),
            understeer_j_prior_scale=_num(lat, "understeer_j_prior_scale", "lateral",
                                          positive=True),
            understeer_j_dead_band=_num(lat, "understeer_j_dead_band_s2", "lateral",
                                        nonneg=True),
            understeer_j_max=_num(lat, "understeer_j_max_s2", "lateral", nonneg=True),
            adapt_steering_lag=bool(lat.get("adapt_steering_lag", True)),
            steering_lag_memory_s=_num(lat, "steering_lag_memory_s", "lateral", positive=True),
            steering_lag_min_error=d2r * _num(lat, "steering_lag_min_error_deg", "lateral",
                                              nonneg=True),
            steering_lag_prior=d2r ** 2 * _num(lat, "steering_lag_prior_deg_sq", "lateral",
                                               positive=True),
            steering_lag_range=tuple(float(v) for v in _list(lat, "steering_lag_range", 2,
                                                             "lateral")))
        if not (len(lateral.rate_speed) == len(lateral.rate_windup) == len(lateral.rate_unwind)):
            raise ControllerConfigError("lateral: the rate limit tables must have equal length")
        longitudinal = LongitudinalConfig(
            kp=_num(lon, "kp_per_s", "longitudinal", nonneg=True),
            ki=_num(lon, "ki_per_s2", "longitudinal", nonneg=True),
            i_limit=_num(lon, "integrator_limit_mps2", "longitudinal", nonneg=True),
            fb_limit=_num(lon, "feedback_limit_mps2", "longitudinal", nonneg=True),
            tau_throttle=_num(lon, "tau_throttle_s", "longitudinal", positive=True),
            tau_brake=_num(lon, "tau_brake_s", "longitudinal", positive=True),
            adapt_lags=bool(lon.get("adapt_lags", True)),
            lags=LagEstimatorConfig(
                factors=_factors(lon, "lag_factors", "longitudinal"),
                window_s=_num(lon, "lag_window_s", "longitudinal", positive=True),
                excitation=_num(lon, "lag_excitation", "longitudinal", positive=True),
                forget=_num(lon, "lag_forget", "longitudinal", positive=True),
                min_windows=int(_num(lon, "lag_min_windows", "longitudinal", positive=True)),
                contrast=_num(lon, "lag_contrast", "longitudinal", positive=True)),
            dead_time=_num(lon, "dead_time_s", "longitudinal", nonneg=True),
            accel_margin=_num(lon, "accel_margin", "longitudinal", nonneg=True),
            jerk_margin=_num(lon, "jerk_margin", "longitudinal", nonneg=True),
            body_frame=bool(lon.get("body_frame", True)),
            cornering_drag=bool(lon.get("cornering_drag", True)),
            stop_speed=_num(lon, "stop_speed_mps", "longitudinal", positive=True),
            hold_brake=_num(lon, "hold_brake", "longitudinal", nonneg=True),
            stop_approach=_num(lon, "stop_approach", "longitudinal", positive=True),
            blind_speed_uncertainty=_num(lon, "blind_speed_uncertainty", "longitudinal",
                                         nonneg=True),
            blind_creep_decel=_num(lon, "blind_creep_decel_mps2", "longitudinal",
                                   positive=True),
            dob_gain=_num(lon, "disturbance_observer_gain", "longitudinal", nonneg=True),
            dob_tau=_num(lon, "disturbance_observer_tau_s", "longitudinal", positive=True),
            catchup=_num(lon, "catch_up_share", "longitudinal", nonneg=True),
            proportional_braking=bool(lon.get("proportional_braking", True)),
            lateral_margin=_num(lon, "lateral_margin", "longitudinal", nonneg=True),
            lateral_jerk_margin=_num(lon, "lateral_jerk_margin", "longitudinal", nonneg=True),
            governor_horizon=_num(lon, "governor_horizon_s", "longitudinal", positive=True),
            governor_points=int(_num(lon, "governor_points", "longitudinal", positive=True)),
            stop_final_jerk=_num(lon, "stop_final_jerk_share", "longitudinal", positive=True),
            stop_final_s=_num(lon, "stop_final_s", "longitudinal", positive=True),
            stop_final_decel_s=_num(lon, "stop_final_decel_s", "longitudinal", nonneg=True),
            hold_gentle_s=_num(lon, "hold_gentle_s", "longitudinal", nonneg=True),
            stop_speed_gain=_num(lon, "stop_speed_gain_per_s", "longitudinal", nonneg=True),
            stop_final_wait_s=_num(lon, "stop_final_wait_s", "longitudinal", nonneg=True),
            depart_release=_num(lon, "depart_release", "longitudinal", positive=True),
            depart_preload=_num(lon, "depart_preload", "longitudinal", nonneg=True),
            depart_timeout=_num(lon, "depart_timeout_s", "longitudinal", positive=True),
            stop_point=bool(lon.get("stop_point", True)),
            stop_point_decel_margin=_num(lon, "stop_point_decel_margin_mps2", "longitudinal",
                                         nonneg=True),
            stop_point_jerk=_num(lon, "stop_point_jerk_mps3", "longitudinal", positive=True),
            stop_point_gain=_num(lon, "stop_point_gain_per_s", "longitudinal", nonneg=True))
        estimator = EstimatorConfig(
            snap_psd_x=_num(est, "snap_psd_x", "estimator", positive=True),
            snap_psd_y=_num(est, "snap_psd_y", "estimator", positive=True),
            bias_psd=_num(est, "accel_bias_psd", "estimator", nonneg=True),
            yaw_jerk_psd=_num(est, "yaw_jerk_psd", "estimator", positive=True),
            gyro_bias_psd=_num(est, "gyro_bias_psd", "estimator", nonneg=True),
            pose_pos_psd=_num(est, "pose_position_psd", "estimator", positive=True),
            pose_yaw_psd=_num(est, "pose_yaw_psd", "estimator", positive=True),
            vy_offset_psd=_num(est, "vy_offset_psd", "estimator", positive=True),
            accel_noise=_num(est, "accel_noise_mps2", "estimator", positive=True),
            yaw_rate_noise=d2r * _num(est, "yaw_rate_noise_deg_s", "estimator", positive=True),
            wheel_noise=_num(est, "wheel_speed_noise_mps", "estimator", positive=True),
            wheel_resolution=_num(est, "wheel_speed_resolution_mps", "estimator", nonneg=True),
            pose_position_noise=_num(est, "pose_position_noise_m", "estimator", positive=True),
            pose_yaw_noise=d2r * _num(est, "pose_yaw_noise_deg", "estimator", positive=True),
            pose_speed_noise=_num(est, "pose_speed_noise_mps", "estimator", positive=True),
            zupt_noise=_num(est, "zero_velocity_update_noise", "estimator", positive=True),
            pose_latency_estimate=bool(est.get("pose_latency_estimate", True)),
            pose_latency_max=_num(est, "pose_latency_max_s", "estimator", positive=True),
            pose_latency_step=_num(est, "pose_latency_step_s", "estimator", positive=True),
            pose_latency_window=_num(est, "pose_latency_window_s", "estimator", positive=True),
            pose_latency_min_samples=int(_num(est, "pose_latency_min_samples", "estimator",
                                              nonneg=True)),
            pose_latency_initial=_num(est, "pose_latency_initial_s", "estimator", nonneg=True),
            pose_latency_min_gain=_num(est, "pose_latency_min_gain", "estimator", positive=True),
            pose_latency_min=_num(est, "pose_latency_min_s", "estimator", nonneg=True),
            model_aided=bool(est.get("model_aided", True)),
            model_noise=_num(est, "model_accel_noise_mps2", "estimator", positive=True),
            model_offset_psd=_num(est, "model_offset_psd", "estimator", positive=True),
            model_min_speed=_num(est, "model_min_speed_mps", "estimator", nonneg=True),
            pedal_timeout=_num(est, "pedal_timeout_s", "estimator", positive=True),
            modelled_pedals=bool(est.get("modelled_pedals", True)),
            modelled_pedal_noise=_num(est, "modelled_pedal_noise_mps2", "estimator",
                                      positive=True),
            modelled_pedal_latency=_num(est, "modelled_pedal_latency_s", "estimator",
                                        nonneg=True),
            estimate_accel_gain=bool(est.get("estimate_accel_gain", True)),
            accel_gain_psd=_num(est, "accel_gain_psd", "estimator", nonneg=True),
            accel_gain_std0=_num(est, "accel_gain_std0", "estimator", positive=True),
            lateral_model=bool(est.get("lateral_model", True)),
            lateral_model_noise=_num(est, "lateral_model_noise_mps2", "estimator",
                                     positive=True))
        cfg = cls(
            rate_hz=_num(top, "rate_hz", "controller", positive=True),
            speed_scale=_num(top, "speed_scale", "controller", positive=True),
            plan_clock_gain=_num(top, "plan_clock_gain_per_s", "controller", nonneg=True),
            plan_clock_v_min=_num(top, "plan_clock_min_speed_mps", "controller", positive=True),
            pose_timeout=_num(top, "pose_timeout_s", "controller", positive=True),
            speed_timeout=_num(top, "speed_timeout_s", "controller", positive=True),
            imu_timeout=_num(top, "imu_timeout_s", "controller", positive=True),
            max_lateral_error=_num(top, "max_lateral_error_m", "controller", positive=True),
            end_distance=_num(top, "end_distance_m", "controller", nonneg=True),
            mass_factor=_num(top, "mass_factor", "controller", positive=True),
            adapt_mass=bool(top.get("adapt_mass", True)),
            accel_gain_range=tuple(_list(top, "accel_gain_range", 2, "controller")),
            accel_gain_step=_num(top, "accel_gain_step", "controller", positive=True),
            accel_gain_max_std=_num(top, "accel_gain_max_std", "controller", positive=True),
            adapt_offset=bool(top.get("adapt_offset", True)),
            accel_offset_limit=_num(top, "accel_offset_limit_mps2", "controller", nonneg=True),
            accel_offset_max_std=_num(top, "accel_offset_max_std_mps2", "controller",
                                      positive=True),
            accel_offset_min_speed=_num(top, "accel_offset_min_speed_mps", "controller",
                                        nonneg=True),
            accel_offset_fade_speed=_num(top, "accel_offset_fade_speed_mps", "controller",
                                         positive=True),
            opm_transition_margin_s=_num(top, "opm_transition_margin_s", "controller",
                                         nonneg=True),
            safety_accel_margin=_num(top, "safety_accel_margin_mps2", "controller",
                                     nonneg=True),
            safety_brake_load_allowance=_num(top, "safety_brake_load_allowance", "controller",
                                             nonneg=True),
            safety_standstill_speed=_num(top, "safety_standstill_speed_mps", "controller",
                                         nonneg=True),
            safety_opm_hold=_num(top, "safety_opm_change_hold_s", "controller", nonneg=True),
            lateral=lateral, longitudinal=longitudinal, estimator=estimator)
        if not 0.5 <= cfg.speed_scale <= 1.0:
            raise ControllerConfigError("controller.speed_scale: must be in [0.5, 1]")
        return cfg

    def with_(self, **changes) -> "ControllerConfig":
        """A copy with top-level fields or 'lateral.x' / 'longitudinal.x' / 'estimator.x'
        fields changed."""
        top = {k: v for k, v in changes.items() if "." not in k}
        cfg = replace(self, **top) if top else self
        for sub in ("lateral", "longitudinal", "estimator"):
            sc = {k.split(".", 1)[1]: v for k, v in changes.items() if k.startswith(sub + ".")}
            if sc:
                cfg = replace(cfg, **{sub: replace(getattr(cfg, sub), **sc)})
        return cfg


def _sec(doc, key):
    return section(doc, key, CONTROLLER_CONFIG_FILE, ControllerConfigError)


def _num(sec, key, where, positive=False, nonneg=False) -> float:
    return number(sec, key, where, ControllerConfigError, positive=positive, nonneg=nonneg)


def _list(sec, key, n, where) -> list[float]:
    return numbers(sec, key, n, where, ControllerConfigError)


def _factors(sec, key, where) -> tuple[float, ...]:
    """An ascending list of at least 3 positive numbers (a bank of candidate factors)."""
    v = sec.get(key) if isinstance(sec, Mapping) else None
    if (not isinstance(v, list) or len(v) < 3
            or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in v)
            or any(b <= a for a, b in zip(v, v[1:]))):
        raise ControllerConfigError(f"{where}.{key}: must be an ascending list of at least 3 "
                                    f"positive numbers, got {v!r}")
    return tuple(float(x) for x in v)


__all__ = ["ControllerConfig", "ControllerConfigError", "CONTROLLER_CONFIG_FILE"]
