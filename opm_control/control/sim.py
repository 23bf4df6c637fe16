"""In-process closed loop: a planned profile, the controller, the vehicle model and (optionally)
the sensors and the estimator, each at its own fixed rate on one simulated clock.

    res = simulate(profile, opm, SimOptions())          # SimResult
    res.metrics()                                       # the numbers of docs/controller.md

Rates: the model at vehicle.yaml's rate (200 Hz); IMU, steering angle, throttle at 100 Hz,
wheel speeds and brake at 50 Hz (the DBC rates), the pose at the GNSS rate (20 Hz); the
controller at its rate (50 Hz), its command held until the next step (plus ``extra_delay``).

Samples at 10 Hz as the paper: true a_x, a_y (body, at the CG: what an IMU measures), the jerks
as the change of the true acceleration over each 0.1 s sample interval (its mean jerk), the
instantaneous model jerk at the sample instant, the estimator's values, the lateral error of
the CG from the path, the speed. No rclpy.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from ..can.safety import rule4_bounds
from ..opm import OPM, compliance
from ..vehicle.mismatch import Mismatch, PoseBias
from ..vehicle.model import ActuatorCommand, VehicleModel
from ..vehicle.params import VehicleParams
from ..vehicle.sensors import SensorSuite
from .config import ControllerConfig
from .controller import Controller, Mode
from .estimator import StateEstimate, StateEstimator
from .reference import Reference


@dataclass(frozen=True)
class SimOptions:
    use_estimator: bool = True        # False: the controller sees the true state
    imu_noise: float | None = None    # m/s^2, overrides vehicle.yaml's IMU accel noise
    mass_factor: float = 1.0          # the true car's mass (and yaw inertia) / the controller's
    extra_delay: float = 0.0          # s, actuator dead time added to every command
    pedal_delay: float = 0.0          # s the pedal positions reach the estimator late (the
                                      # CAN feedback's path in the multi-process stack)
    safety_margin: float | None = None  # m/s^2: the safety layer's rule 4 between controller
                                      # and car (opm_control/can/safety.py), with the latest
                                      # OPM the controller was given, as can_bridge has it
    sample_rate: float = 10.0         # Hz, evaluation samples
    max_time_factor: float = 1.6      # stop the run at this times the plan's travel time + 20 s
    seed: int | None = None           # sensor seed (None: vehicle.yaml's)
    stale_from: float | None = None   # s: from then on these sensors reach the estimator no more
    stale_kinds: tuple = ("imu", "wheel_speeds", "steering", "pedals", "pose")
    record_full: bool = False         # keep the 50 Hz controller debug too
    truth_fields: tuple = ()          # StateEstimate fields taken from the truth (diagnosis)
    record_sensors: bool = False      # keep every sensor reading (SimResult.sensor_log)
    start_delay: float = 2.0          # s at rest before the trajectory is given (the estimator
                                      # calibrates its IMU biases at standstill meanwhile)
    hold_after_stop: float = 1.0      # s recorded at rest after the final stop (creep checks)
    # (t, fn): fn(controller, true state, t) is called once at t s after the trajectory was
    # given (before that period's controller step): a change of OPM, a replan, ...
    events: tuple = ()
    # a car unlike its model (vehicle/mismatch.py): factors on the true car, the pose late
    # (stamped on arrival) and biased; the controller is not told
    mismatch: Mismatch | None = None


@dataclass
class SimResult:
    opm: OPM
    t: np.ndarray                 # 10 Hz sample times
    a_x: np.ndarray
    a_y: np.ndarray
    j_x: np.ndarray               # mean jerk over the sample interval (true)
    j_y: np.ndarray
    j_x_inst: np.ndarray          # instantaneous model jerk (200 Hz difference) at the sample
    j_y_inst: np.ndarray
    j_x_true_c: np.ndarray        # centred 0.1 s mean jerk (truth for the estimator's error)
    j_y_true_c: np.ndarray
    est_a_x: np.ndarray
    est_a_y: np.ndarray
    est_j_x: np.ndarray
    est_j_y: np.ndarray
    imu_a_x: np.ndarray           # raw IMU readings at the samples (baseline)
    imu_a_y: np.ndarray
    e_y: np.ndarray               # m, true lateral error of the CG
    e_y_loc: np.ndarray           # m, of the point the (biased) localization takes for the CG
    est_e_y: np.ndarray           # m, the estimator's (its position projected on the path)
    v: np.ndarray
    v_ref: np.ndarray
    s: np.ndarray
    travel_time: float            # s, until the car stood still at the end (nan: never)
    plan_travel_time: float
    step_us: np.ndarray           # controller step compute times, microseconds
    estimator_us: np.ndarray      # estimator time per controller period, microseconds
    modes: list
    stop_reason: str
    est_err: np.ndarray | None = None   # estimate - truth of vy, vx, yaw, yaw rate (10 Hz)
    sensor_log: list = field(default_factory=list)  # (kind, t, values) with record_sensors
    t0: float = 0.0               # s, when the trajectory was given (samples start there)
    imu_100: dict = field(default_factory=dict)   # 100 Hz IMU and truth (estimator study)
    debug: list = field(default_factory=list)

    def metrics(self) -> dict:
        o = self.opm
        ct = compliance(o, self.a_x, self.a_y, self.j_x, self.j_y)
        ci = compliance(o, self.a_x, self.a_y, self.j_x_inst, self.j_y_inst)
        ce = compliance(o, self.est_a_x, self.est_a_y, self.est_j_x, self.est_j_y)
        # estimator error against the centred truth, and the numeric-differentiation baseline
        dt = float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.1
        bx = np.diff(self.imu_a_x, prepend=self.imu_a_x[0]) / dt
        by = np.diff(self.imu_a_y, prepend=self.imu_a_y[0]) / dt
        sl = slice(1, None)
        rms = lambda e: float(np.sqrt(np.mean(np.square(e[sl]))))  # noqa: E731
        return {
            "samples": ct.samples,
            "accel_pct": 100 * ct.accel_fraction,
            "jerk_pct_truth": 100 * ct.jerk_fraction,
            "jerk_pct_truth_instant": 100 * ci.jerk_fraction,
            "accel_pct_est": 100 * ce.accel_fraction,
            "jerk_pct_est": 100 * ce.jerk_fraction,
            "lat_err_max_cm": 100 * float(np.max(np.abs(self.e_y))),
            "lat_err_rms_cm": 100 * float(np.sqrt(np.mean(self.e_y ** 2))),
            "lat_err_loc_max_cm": 100 * float(np.max(np.abs(self.e_y_loc))),
            "lat_err_loc_rms_cm": 100 * float(np.sqrt(np.mean(self.e_y_loc ** 2))),
            "lat_est_err_rms_cm": 100 * float(np.sqrt(np.mean((self.est_e_y - self.e_y) ** 2))),
            "lat_est_err_max_cm": 100 * float(np.max(np.abs(self.est_e_y - self.e_y))),
            "travel_time_s": self.travel_time,
            "plan_travel_time_s": self.plan_travel_time,
            "travel_time_pct": 100 * (self.travel_time / self.plan_travel_time - 1.0),
            "jerk_rms_est_x": rms(self.est_j_x - self.j_x_true_c),
            "jerk_rms_est_y": rms(self.est_j_y - self.j_y_true_c),
            "jerk_rms_diff_x": rms(bx - self.j_x_true_c),
            "jerk_rms_diff_y": rms(by - self.j_y_true_c),
            "step_us_p50": float(np.percentile(self.step_us, 50)),
            "step_us_p99": float(np.percentile(self.step_us, 99)),
            "estimator_us_p50": float(np.percentile(self.estimator_us, 50)),
            "max_a_x": float(np.max(self.a_x)), "min_a_x": float(np.min(self.a_x)),
            "max_abs_a_y": float(np.max(np.abs(self.a_y))),
            "max_abs_j_x": float(np.max(np.abs(self.j_x))),
            "max_abs_j_y": float(np.max(np.abs(self.j_y))),
            "stop_reason": self.stop_reason,
        }


def _safety_rule4(ctl, thr: float, brk: float, v: float, margin: float,
                  t: float) -> tuple[float, float]:
    """The safety layer's rule 4 as can_bridge applies it: its OPM after a change is the
    lenient one for its hold, then the newest (Controller.safety_layer_opm); the map the
    nominal car's."""
    opm = ctl.safety_layer_opm(t)
    if opm is None:
        return thr, brk
    lmap = ctl.map
    lo, hi = rule4_bounds(opm, margin, ctl.cfg.safety_brake_load_allowance)
    v = max(v, 0.0)
    implied = lmap.accel_for_pedals(thr, brk, v)
    if implied > hi + 1e-9 and thr > 0.0:
        thr = min(thr, lmap.pedals_for_accel(hi, v)[0])
    elif implied < lo - 1e-9 and brk > 0.0 and v >= 0.1:
        brk = min(brk, lmap.pedals_for_accel(lo, v)[1])
    return thr, brk


def feed(estimator: StateEstimator, measurements) -> None:
    """Hand (kind, t, values) tuples to the estimator (as the node's callbacks would)."""
    for kind, t, vals in measurements:
        if kind == "imu":
            estimator.imu(t, *vals)
        elif kind == "wheel_speeds":
            estimator.wheel_speeds(t, *vals)
        elif kind == "steering":
            estimator.steering(t, *vals)
        elif kind == "pedals":
            estimator.pedals(t, throttle=vals[0], brake=vals[1])
        elif kind == "pose":
            estimator.pose(t, *vals)


def vehicle_params_for(options: SimOptions, base: VehicleParams | None = None) -> VehicleParams:
    """The true car's parameters for a run."""
    vp = base if base is not None else VehicleParams.load()
    if options.imu_noise is not None:
        vp = replace(vp, sensors=replace(vp.sensors, imu=replace(
            vp.sensors.imu, accel_noise_std=float(options.imu_noise))))
    if options.mass_factor != 1.0:
        ch = vp.chassis
        vp = replace(vp, chassis=replace(ch, mass=ch.mass * options.mass_factor,
                                         yaw_inertia=ch.yaw_inertia * options.mass_factor))
    if options.mismatch is not None:
        vp = options.mismatch.apply(vp)
    return vp


def simulate(profile_or_ref, opm: OPM, options: SimOptions | None = None,
             config: ControllerConfig | None = None,
             vehicle_params: VehicleParams | None = None,
             controller: Controller | None = None) -> SimResult:
    """Drive ``profile_or_ref`` (a planning Profile, or a Reference) from rest at its start."""
    opt = options or SimOptions()
    nominal = vehicle_params if vehicle_params is not None else VehicleParams.load()
    cfg = config if config is not None else ControllerConfig.load()
    ctl = controller or Controller(cfg, nominal)
    if isinstance(profile_or_ref, Reference):
        ref = profile_or_ref
    else:
        ref = ctl.make_reference(profile_or_ref)
    geo = Reference(ref.s, ref.x, ref.y, ref.heading, ref.curvature, ref.v / ref.speed_scale,
                    ref.a_x / ref.speed_scale ** 2, ref.t * ref.speed_scale)   # plan timing
    plan_T = geo.t_end
    ctl.set_opm(opm)
    t_start = max(float(opt.start_delay), 0.0)
    true_vp = vehicle_params_for(opt, nominal)
    est_cfg = cfg.estimator
    if opt.imu_noise is not None:
        est_cfg = replace(est_cfg, accel_noise=max(float(opt.imu_noise), 1e-3))
    estimator = StateEstimator(nominal, est_cfg)
    model = VehicleModel(true_vp)
    h0 = float(ref.heading[0])
    # the car starts where its localization puts it on the path: with a pose bias, the true
    # car stands the bias away from there
    b0 = PoseBias(opt.mismatch.pose_bias_m, opt.mismatch.pose_bias_period_s,
                  opt.mismatch.pose_bias_seed)(0.0) if opt.mismatch is not None else (0.0, 0.0)
    model.reset(x=float(ref.x[0]) - b0[0], y=float(ref.y[0]) - b0[1], yaw=h0, vx=0.0)
    sensors = SensorSuite(true_vp, seed=opt.seed)
    dt_m = model.dt
    n_ctl = max(int(round(ctl.dt / dt_m)), 1)
    n_imu = max(int(round(0.01 / dt_m)), 1)
    n_whl = max(int(round(0.02 / dt_m)), 1)
    n_gnss = max(int(round(sensors.gnss.period_s / dt_m)), 1)
    n_smp = max(int(round(1.0 / opt.sample_rate / dt_m)), 1)
    delay_steps = int(round(opt.extra_delay / dt_m))
    pending: deque = deque()
    cmd = ActuatorCommand(0.0, 0.0, cfg.longitudinal.hold_brake)
    t_max = opt.max_time_factor * plan_T + 20.0
    k_start = int(round(t_start / dt_m))
    n_max = int((t_max + t_start) / dt_m)
    # records
    rec_t, rec_ax, rec_ay, rec_jxi, rec_jyi = [], [], [], [], []
    est_ey, diag, sensor_log = [], [], []
    est_rec, imu_rec, ey_rec, v_rec, vref_rec, s_rec = [], [], [], [], [], []
    eyl_rec = []
    step_us, est_us, modes, dbg = [], [], [], []
    ax200, ay200 = [], []
    imu100 = {"t": [], "a_x": [], "a_y": [], "r": [], "true_a_x": [], "true_a_y": []}
    last_imu = (0.0, 0.0, 0.0)
    hint = None
    travel_time = math.nan
    est_time_acc = 0.0
    state = model.state
    stop_at = None
    pending_events = sorted(opt.events, key=lambda e: e[0])
    late_pedals: deque = deque()
    mm = opt.mismatch or Mismatch()
    bias = PoseBias(mm.pose_bias_m, mm.pose_bias_period_s, mm.pose_bias_seed)
    late_poses: deque = deque()
    for k in range(n_max):
        t = k * dt_m
        state = model.state
        ax200.append(state.a_x)
        ay200.append(state.a_y)
        feeding = opt.stale_from is None or t < opt.stale_from
        # -- sensors -> estimator (each at its CAN rate)
        meas = []
        if k % n_imu == 0:
            imu = sensors.imu.measure(state)
            sa = sensors.steering.measure(state)
            meas.append(("imu", t, (imu.a_x, imu.a_y, imu.yaw_rate)))
            meas.append(("steering", t, (sa.road_wheel_angle,)))
            meas.append(("pedals", t, (round(state.throttle, 3), None)))
            last_imu = (imu.a_x, imu.a_y, imu.yaw_rate)
            if opt.record_sensors:
                imu100["t"].append(t)
                imu100["a_x"].append(imu.a_x)
                imu100["a_y"].append(imu.a_y)
                imu100["r"].append(imu.yaw_rate)
                imu100["true_a_x"].append(state.a_x)
                imu100["true_a_y"].append(state.a_y)
        if k % n_whl == 0:
            ws = sensors.wheel_speed.measure(state)
            meas.append(("wheel_speeds", t, (ws.fl, ws.fr, ws.rl, ws.rr)))
            meas.append(("pedals", t, (None, round(state.brake, 3))))
        if k % n_gnss == 0:
            g = sensors.gnss.measure(state)
            bx, by = bias(t)
            # (a late first pose is of the car standing there before the start: due at once)
            late_poses.append((t + (mm.pose_delay_s if k else 0.0), (g.x + bx, g.y + by, g.yaw, g.vx, g.vy,
                                                      g.yaw_rate)))
        while late_poses and late_poses[0][0] <= t + 1e-9:
            meas.append(("pose", t, late_poses.popleft()[1]))   # stamped on arrival
        if opt.pedal_delay > 0.0:
            late_pedals.extend(m for m in meas if m[0] == "pedals")
            meas = [m for m in meas if m[0] != "pedals"]
            while late_pedals and late_pedals[0][1] <= t - opt.pedal_delay + 1e-9:
                kind, t_m, vals = late_pedals.popleft()
                meas.append((kind, t, vals))     # stamped on arrival, as the bridge does
        if not feeding:
            meas = [m for m in meas if m[0] not in opt.stale_kinds]
            feeding = True
        if feeding and meas:
            if opt.record_sensors:
                sensor_log.extend(meas)
            if opt.use_estimator:
                t0 = time.perf_counter_ns()
                feed(estimator, meas)
                est_time_acc += (time.perf_counter_ns() - t0) / 1000.0
        # -- controller
        if k == k_start:
            ctl.set_reference(ref)
        while k >= k_start and pending_events and t - t_start >= pending_events[0][0] - 1e-9:
            pending_events.pop(0)[1](ctl, state, t)
        if k % n_ctl == 0:
            if opt.use_estimator:
                t0 = time.perf_counter_ns()
                est = estimator.estimate(t)
                est_time_acc += (time.perf_counter_ns() - t0) / 1000.0
                for name in opt.truth_fields:
                    setattr(est, name, getattr(state, name))
                est_us.append(est_time_acc)
                est_time_acc = 0.0
            else:
                est = StateEstimate.from_vehicle_state(state)
                est.t = t
            t0 = time.perf_counter_ns()
            out = ctl.step(est, t)
            step_us.append((time.perf_counter_ns() - t0) / 1000.0)
            if opt.use_estimator:
                # as the node: the controller's model of the pedal positions, which the
                # estimator uses when the car's own report is missing or stale
                estimator.pedals_modelled(t, *ctl.pedal_model())
            modes.append(out.mode)
            if opt.record_full:
                dbg.append({"t": t, "steer": out.steering_angle, "thr": out.throttle,
                            "brk": out.brake, "a_req": out.accel_request, **out.debug})
            thr, brk = out.throttle, out.brake
            if opt.safety_margin is not None:
                thr, brk = _safety_rule4(ctl, thr, brk, state.speed, opt.safety_margin, t)
            new = ActuatorCommand(out.steering_angle, thr, brk)
            if delay_steps:
                pending.append((k + delay_steps, new))
            else:
                cmd = new
        while pending and pending[0][0] <= k:
            cmd = pending.popleft()[1]
        # -- samples
        if k >= k_start and (k - k_start) % n_smp == 0:
            proj = geo.project(state.x, state.y, hint)
            hint = proj.index
            rec_t.append(t)
            rec_ax.append(state.a_x)
            rec_ay.append(state.a_y)
            rec_jxi.append(state.j_x)
            rec_jyi.append(state.j_y)
            e = estimator.estimate(t) if opt.use_estimator else StateEstimate.from_vehicle_state(
                state)
            est_rec.append((e.a_x, e.a_y, e.j_x, e.j_y))
            est_ey.append(geo.project(e.x, e.y, proj.index).e_y)
            diag.append((e.vy - state.vy, e.vx - state.vx, e.yaw - state.yaw,
                         e.yaw_rate - state.yaw_rate))
            imu_rec.append(last_imu[:2])
            ey_rec.append(proj.e_y)
            bx, by = bias(t)
            eyl_rec.append(geo.project(state.x + bx, state.y + by, proj.index).e_y)
            v_rec.append(state.speed)
            vref_rec.append(geo.at_s(proj.s)["v"] * ref.speed_scale)
            s_rec.append(proj.s)
            if (stop_at is None and ctl.mode == Mode.STOPPED and state.standstill
                    and proj.s > geo.s_end - 5.0):
                stop_at = t
                travel_time = t - t_start
            if stop_at is not None and t - stop_at >= opt.hold_after_stop:
                break
            if opt.stale_from is not None and ctl.mode == Mode.STOPPED and state.standstill \
                    and t - opt.stale_from > 1.0:
                break
        model.step(cmd)
    n = len(rec_t)
    ax, ay = np.array(rec_ax), np.array(rec_ay)
    ax200, ay200 = np.array(ax200), np.array(ay200)
    # mean jerk over each sample interval, and the centred one (truth for the estimator)
    jx = np.zeros(n)
    jy = np.zeros(n)
    jx[1:] = np.diff(ax) * opt.sample_rate
    jy[1:] = np.diff(ay) * opt.sample_rate
    idx = k_start + np.arange(n) * n_smp
    half = n_smp // 2
    lo = np.clip(idx - half, 0, len(ax200) - 1)
    hi = np.clip(idx + half, 0, len(ax200) - 1)
    span = np.maximum((hi - lo) * dt_m, dt_m)
    jxc = (ax200[hi] - ax200[lo]) / span
    jyc = (ay200[hi] - ay200[lo]) / span
    er = np.array(est_rec) if est_rec else np.zeros((n, 4))
    ir = np.array(imu_rec) if imu_rec else np.zeros((n, 2))
    return SimResult(
        opm=opm, t=np.array(rec_t), a_x=ax, a_y=ay, j_x=jx, j_y=jy,
        j_x_inst=np.array(rec_jxi), j_y_inst=np.array(rec_jyi), j_x_true_c=jxc, j_y_true_c=jyc,
        est_a_x=er[:, 0], est_a_y=er[:, 1], est_j_x=er[:, 2], est_j_y=er[:, 3],
        imu_a_x=ir[:, 0], imu_a_y=ir[:, 1], e_y=np.array(ey_rec), e_y_loc=np.array(eyl_rec),
        est_e_y=np.array(est_ey), v=np.array(v_rec),
        v_ref=np.array(vref_rec), s=np.array(s_rec), travel_time=travel_time,
        plan_travel_time=plan_T, step_us=np.array(step_us),
        estimator_us=np.array(est_us) if est_us else np.zeros(1), modes=modes,
        est_err=np.array(diag), sensor_log=sensor_log, t0=t_start, stop_reason=ctl.stop_reason, imu_100={k: np.array(v) for k, v in imu100.items()},
        debug=dbg)
