"""The integrated controller: lateral LQR-preview steering and longitudinal speed tracking on
one plan clock, with the controlled stop for stale inputs, a lost path and the trajectory's end.

    ctl = Controller(ControllerConfig.load(), VehicleParams.load())
    ctl.set_opm(opm)
    ctl.set_trajectory(profile)            # or set_reference(Reference.from_arrays(...))
    every 1 / ctl.cfg.rate_hz seconds:
        out = ctl.step(estimator.estimate(t), t)   # ControlOutput
    ctl.request_stop("reason")             # the node: inputs stale, OPM gone, ...

No rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from ..can.safety import rule4_bounds
from ..vehicle.model import LongitudinalMap
from ..vehicle.params import VehicleParams
from .config import ControllerConfig
from .estimator import StateEstimate
from .lag import LagEstimator
from .lateral import BicycleParams, LateralController, steady_cornering
from .longitudinal import LongitudinalController, StopLaw
from .reference import PlanClock, Reference

#: The safety layer may take a change of OPM up to a step before this controller does: the
#: rule-4 mirror ends the lenient hold this much earlier than the layer (never looser).
SAFETY_HOLD_SLACK_S = 0.1


class Mode(str, Enum):
    IDLE = "idle"            # no trajectory or no OPM yet: brake held
    TRACKING = "tracking"
    STOPPING = "stopping"    # controlled stop running (stop_reason says why)
    STOPPED = "stopped"      # at rest after a stop, brake held

    def __str__(self) -> str:
        return self.value


@dataclass
class ControlOutput:
    steering_angle: float      # rad road wheel, positive left
    throttle: float            # 0..1
    brake: float               # 0..1
    accel_request: float       # m/s^2, the acceleration the pedals are meant to give
    mode: Mode = Mode.IDLE
    stop_request: bool = False  # a controlled stop is running or holding (ACU_StopReq)
    stop_reason: str = ""
    debug: dict = field(default_factory=dict)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Controller:
    def __init__(self, config: ControllerConfig | None = None,
                 vehicle_params: VehicleParams | None = None):
        self.cfg = config if config is not None else ControllerConfig.load()
        vp = vehicle_params if vehicle_params is not None else VehicleParams.load()
        if self.cfg.mass_factor != 1.0:
            ch = vp.chassis
            vp = replace(vp, chassis=replace(ch, mass=ch.mass * self.cfg.mass_factor,
                                             yaw_inertia=ch.yaw_inertia * self.cfg.mass_factor))
        self.vehicle_params = vp
        self.dt = self.cfg.dt
        self.bike = BicycleParams.from_vehicle(vp)
        self.map = LongitudinalMap(vp)
        self.lat = LateralController(self.bike, self.cfg.lateral, self.dt)
        self.lon = LongitudinalController(self.map, self.bike, self.cfg.longitudinal, self.dt)
        self.stop = StopLaw(self.map, self.cfg.longitudinal, self.dt, self.lon)
        self.map.offset_speed = self.cfg.accel_offset_fade_speed
        lc = self.cfg.longitudinal
        self.lags = (LagEstimator(lc.tau_throttle, lc.lags), LagEstimator(lc.tau_brake, lc.lags))
        self._sent: tuple[float, float] | None = None     # the last period's pedal commands
        self.opm = None
        self.ref: Reference | None = None
        self.clock: PlanClock | None = None
        self.mode = Mode.IDLE
        self.stop_reason = ""
        self._hint: int | None = None
        self._last_out: ControlOutput | None = None
        self._fresh_ref = False

    # -- inputs from the node -------------------------------------------------------------------
    def set_opm(self, opm) -> None:
        """The passenger's OPM (/opm/active). Before a drive, or at rest, it applies at once.
        While driving, the plan being followed was planned under the old OPM and the
        planner's new one blends from the old state (its transition), so the limits are the
        more lenient of the two (OPM.lenient) from the change until a trajectory received
        after it has its transition behind the car (opm_transition_margin_s of plan time
        after its last sample outside the new OPM's governors), then the new OPM. Applied at
        once, a tighter OPM clipped the old plan's braking ahead of a turn (the car entered
        it too fast: 86-93 % jerk compliance in the transition)."""
        if opm is None:
            return
        if self.opm is None or self.ref is None or self.mode in (Mode.IDLE, Mode.STOPPED):
            self.opm = opm
            self._opm_target = None
            self._opm_switch_t = None
            return
        target = self._opm_target if self._opm_target is not None else self.opm
        if opm == target:
            return
        self._opm_target = opm
        self._opm_switch_t = None           # until a trajectory planned after the change
        self._opm_change_t = None           # the next step's time
        self.opm = self.opm.lenient(opm)

    _opm_target = None
    _opm_switch_t: float | None = None
    _opm_change_t: float | None = None

    def safety_layer_opm(self, t: float):
        """The OPM of the safety layer's rule 4 at time t (can.yaml opm_change_hold_s,
        mirrored as safety_opm_change_hold_s): after a change while driving, the more
        lenient of the old and the new (what this controller has then) for the hold, then
        the newest; None before any OPM."""
        if self._opm_target is None:
            return self.opm
        if self._opm_change_t is None or \
                t < self._opm_change_t + self.cfg.safety_opm_hold - SAFETY_HOLD_SLACK_S:
            return self.opm
        return self._opm_target

    @property
    def opm_pending(self):
        """The OPM that replaces the lenient one in force once the new plan has taken over
        (None: no change under way)."""
        return self._opm_target

    def transition_end(self, ref: Reference, opm) -> float:
        """Plan time (re-timed) of the end of the last stretch of ``ref`` the governors would
        clip under ``opm`` (acceleration beyond OPM (1 - accel_margin), jerk beyond
        OPM jerk (1 - jerk_margin)): the planner's transition from the old OPM; 0 if none."""
        lc = self.cfg.longitudinal
        ka, kj = 1.0 - lc.accel_margin, 1.0 - lc.jerk_margin
        a_x, a_y = ref.a_x, ref.a_y
        out = ((a_x > opm.a_x_max * ka) | (a_x < opm.a_x_min * ka)
               | (np.abs(a_y) > opm.a_y_max * ka))
        dt = np.diff(ref.t)
        seg = dt > 1e-3                   # (samples at rest share a time)
        jx = np.where(seg, np.diff(a_x) / np.where(seg, dt, 1.0), 0.0)
        jy = np.where(seg, np.diff(a_y) / np.where(seg, dt, 1.0), 0.0)
        jout = (np.abs(jx) > opm.j_x_max * kj) | (np.abs(jy) > opm.j_y_max * kj)
        idx = np.flatnonzero(out)
        last = float(ref.t[idx[-1]]) if len(idx) else 0.0
        jdx = np.flatnonzero(jout)
        if len(jdx):
            last = max(last, float(ref.t[jdx[-1] + 1]))
        return last

    def _opm_transition(self, t_p: float) -> None:
        """Replace the lenient OPM by the new one once the new plan's transition is behind.
        (Waiting besides for the car to be inside the new OPM's box was measured worse: the
        governors that bring it there are the new OPM's, so in a turn driven a little fast
        the lenient lateral limits stayed, and so did the excess.)"""
        if self._opm_target is not None and self._opm_switch_t is not None and \
                t_p >= self._opm_switch_t:
            self.opm = self._opm_target
            self._opm_target = None
            self._opm_switch_t = None

    def make_reference(self, profile) -> Reference:
        return Reference.from_profile(profile, speed_scale=self.cfg.speed_scale)

    def set_trajectory(self, profile) -> None:
        """A planning Profile (re-timed by config speed_scale)."""
        self.set_reference(self.make_reference(profile))

    def set_reference(self, ref: Reference) -> None:
        """A new trajectory (a replan starts where the car is: the plan clock is set from the
        car's position on the next step)."""
        self.ref = ref
        self.clock = PlanClock(ref, self.cfg.plan_clock_gain, self.cfg.plan_clock_v_min)
        self._hint = None
        self._fresh_ref = True
        if self._opm_target is not None:
            # a plan received after the change of OPM: the new OPM once its transition (and
            # the margin) is behind the car
            self._opm_switch_t = (self.transition_end(ref, self._opm_target)
                                  + self.cfg.opm_transition_margin_s)
        if self.mode in (Mode.STOPPING, Mode.STOPPED) and self.stop_reason == "trajectory_end":
            self.mode = Mode.IDLE
            self._stop_point_early = False

    def request_stop(self, reason: str, a_now: float | None = None) -> None:
        """Start a controlled stop (latched until resume() or a new trajectory after the end).
        ``a_now``: the acceleration the stop law starts from (default: the estimated one)."""
        if self.mode in (Mode.STOPPING, Mode.STOPPED):
            return
        last = self._last_out
        if a_now is None:
            a_now = self._last_accel if self._last_accel is not None else (
                last.accel_request if last is not None else 0.0)
        v_now = self._last_speed
        self.stop.start(a_now, v_now)
        self.mode = Mode.STOPPED if self.stop.stopped else Mode.STOPPING
        self.stop_reason = reason

    def resume(self) -> None:
        """Leave a stop (the node: inputs fresh again and the passenger/driver re-engages)."""
        if self.mode in (Mode.STOPPING, Mode.STOPPED):
            self.mode = Mode.IDLE
            self.stop_reason = ""
            self.lon.reset()
            if self.ref is not None:
                self.clock = PlanClock(self.ref, self.cfg.plan_clock_gain,
                                       self.cfg.plan_clock_v_min)
                self._fresh_ref = True

    _last_speed = 0.0
    _last_accel: float | None = None

    # -- the step -------------------------------------------------------------------------------
    def stale_reason(self, est: StateEstimate) -> str:
        c = self.cfg
        if est.pose_age > c.pose_timeout:
            return "pose_stale"
        if est.speed_age > c.speed_timeout:
            return "speed_stale"
        if est.imu_age > c.imu_timeout:
            return "imu_stale"
        return ""

    def _adapt_mass(self, est: StateEstimate) -> None:
        """Use the estimator's map gain theta = m_nom / m (a heavier or loaded car) in the
        longitudinal map, so the feed-forward pedals give the planned acceleration."""
        c = self.cfg
        if not c.adapt_mass or est.accel_gain_std > c.accel_gain_max_std:
            return
        theta = min(max(est.accel_gain, c.accel_gain_range[0]), c.accel_gain_range[1])
        if abs(theta - self._theta) < c.accel_gain_step:
            return
        self._theta = theta
        vp = self.vehicle_params
        ch = vp.chassis
        lmap = LongitudinalMap(replace(vp, chassis=replace(ch, mass=ch.mass / theta)))
        lmap.offset, lmap.offset_speed = self.lon.map.offset, self.lon.map.offset_speed
        self.lon.map = lmap
        self.lon.mass = ch.mass / theta
        self.stop.map = lmap

    _theta = 1.0

    def _adapt_offset(self, est: StateEstimate) -> None:
        """Use the estimator's map offset d (the car decelerates d more than the map says:
        more resistance than vehicle.yaml, a grade) in the longitudinal map, so a request
        inside the OPM box is inside it on the car; the speed feedback then need not make up
        for it (and does so only after the speed error has built up). Only while the car
        reports its pedal positions: on the controller's model of them (nominal lags) a car
        whose actuators lag more than the model puts the lag's transients into d (measured on
        a real road with issue 12's mismatch: 160 samples below the OPM's deceleration and
        226 above its acceleration with it, 145 and 0 without); the last value is kept.
        It is not taken up below accel_offset_min_speed: near rest (a held brake, the rolling
        resistance vanishing) the map does not hold, and the estimate there at the end of a
        stop (d -0.32 against 0.11 while driving; rural road, issue 12's car) went into the
        stop's last metres. (theta is left as it was: gated alike, it came later at the
        departure and a 20 % heavier car with 50 ms dead time took 4.7 % longer than its plan
        instead of under 4 %, test_control_closed_loop.)"""
        c = self.cfg
        if (not c.adapt_offset or est.accel_offset_std > c.accel_offset_max_std
                or est.throttle is None or est.brake is None
                or est.vx < c.accel_offset_min_speed):
            return
        lim = c.accel_offset_limit
        self.lon.map.offset = min(max(est.accel_offset, -lim), lim)

    def _adapt_lags(self, est: StateEstimate, t: float) -> None:
        """Learn the pedals' lags from the last period's commands and the car's reports
        (control/lag.py) and, once each is known, use it in the longitudinal law: a brake that
        lags 1.5 x its model is otherwise commanded 1.5 x too late at every plan corner, and
        the law's jerk and box governors, which predict the pedals through the lags, are off
        by as much."""
        if not self.cfg.longitudinal.adapt_lags:
            return
        if self._sent is not None:
            self.lags[0].update(t, self._sent[0], est.throttle)
            self.lags[1].update(t, self._sent[1], est.brake)
        tau_t, tau_b = self.lags[0].estimate(), self.lags[1].estimate()
        if tau_t is not None:
            self.lon.tau_t = tau_t
        if tau_b is not None:
            self.lon.tau_b = tau_b

    def step(self, est: StateEstimate, t: float) -> ControlOutput:
        self._pedals_now = self.lon.pedal_state(None, None)
        self._adapt_lags(est, t)
        if self._opm_target is not None and self._opm_change_t is None:
            self._opm_change_t = t
        out = self._step(est, t)
        self._keep_to_safety_layer(out, est, t)
        # the controller's model of the pedal positions follows every command it sends
        self.lon.commanded(out.throttle, out.brake)
        self._sent = (out.throttle, out.brake)
        return out

    def _keep_to_safety_layer(self, out: ControlOutput, est: StateEstimate, t: float) -> None:
        """The safety layer's rule 4 (opm_control/can/safety.py): the acceleration the pedals
        imply at the current speed (the nominal car's map) within [(1 + brake_load_allowance)
        a_x_min - margin, a_x_max + margin] (can.safety.rule4_bounds) of the OPM it has (safety_layer_opm: after a change, the lenient
        one for its hold, then the newest, whatever the plan's transition). The command is
        kept inside (by safety_accel_margin_mps2 less 0.01), so that the layer never clips it
        and the controller's model of the pedal positions stays what the car does: clipped
        behind its back during a change to a tighter OPM, the brake the model assumed was
        not applied, the estimator took the car for 40 % heavier (theta 0.70) and the
        map then over-drove it (1.02 m/s^2 against cautious 0.9, jerk 1.8-2.1 m/s^3)."""
        m = self.cfg.safety_accel_margin
        opm = self.safety_layer_opm(t)
        if m <= 0.0 or opm is None or (out.throttle <= 0.0 and out.brake <= 0.0):
            return
        lo, hi = rule4_bounds(opm, max(m - 0.01, 0.0), self.cfg.safety_brake_load_allowance)
        v = max(est.speed, 0.0)
        implied = self.map.accel_for_pedals(out.throttle, out.brake, v)
        if implied > hi and out.throttle > 0.0:
            out.throttle = min(out.throttle, self.map.pedals_for_accel(hi, v)[0])
            out.debug["safety_clip"] = 1.0
        elif implied < lo and out.brake > 0.0 and v >= self.cfg.safety_standstill_speed:
            out.brake = min(out.brake, self.map.pedals_for_accel(lo, v)[1])
            out.debug["safety_clip"] = -1.0

    def pedal_model(self) -> tuple[float, float]:
        """(throttle, brake): the controller's model of the actual pedal positions at the
        last step's time (every command it sent, through the actuator lags), for the
        estimator's map aid when the car reports none (StateEstimator.pedals_modelled)."""
        return self._pedals_now

    _pedals_now = (0.0, 0.0)

    def _step(self, est: StateEstimate, t: float) -> ControlOutput:
        if self._opm_target is not None and self.mode in (Mode.IDLE, Mode.STOPPED):
            self.set_opm(self._opm_target)          # at rest: the new OPM at once
        self._adapt_mass(est)
        self._adapt_offset(est)
        stale = self.stale_reason(est)
        speed_ok = est.speed_age <= self.cfg.speed_timeout
        if speed_ok:
            self._last_speed = est.speed
        self._last_accel = est.a_x if est.imu_age <= self.cfg.imu_timeout else None
        if stale and self.mode not in (Mode.STOPPING, Mode.STOPPED):
            self.request_stop(stale)
        if self.mode == Mode.IDLE:
            if self.ref is not None and self.opm is not None and not stale:
                self.mode = Mode.TRACKING
            else:
                out = ControlOutput(self.lat.hold(), 0.0, self.cfg.longitudinal.hold_brake, 0.0,
                                    Mode.IDLE, True, "no_trajectory" if self.ref is None
                                    else ("no_opm" if self.opm is None else stale))
                self._last_out = out
                return out
        if self.mode == Mode.TRACKING:
            out = self._track(est, t)
            if out is not None:
                self._last_out = out
                return out
        out = self._stopping(est, t, pose_ok=est.pose_age <= self.cfg.pose_timeout,
                             speed_ok=speed_ok)
        self._last_out = out
        return out

    def _lateral(self, est: StateEstimate, proj, t_p: float, rate: float) -> tuple[float, dict]:
        ref = self.ref
        e_psi = _wrap(est.yaw - proj.heading)
        width = self.cfg.lateral.curvature_smoothing_m
        kap = ref.curvature_smoothed(proj.s, width)
        vx, vy, r = est.vx, est.vy, est.yaw_rate
        ce, se = math.cos(e_psi), math.sin(e_psi)
        sdot = (vx * ce - vy * se) / max(1.0 - kap * proj.e_y, 0.1)
        de_y = vx * se + vy * ce
        de_psi = r - kap * sdot
        n = self.lat.n_prev + 1
        pv = ref.preview(t_p, self.dt, n, rate)
        v_i = np.maximum(est.speed + (pv["v"] - pv["v"][0]) * rate, 0.0)
        w = v_i * ref.curvature_smoothed(pv["s"], width)
        self.lat.adapt(est.speed, est.steering_angle, r, est.a_y)
        cmd, dbg = self.lat.step(proj.e_y, de_y, e_psi, de_psi, est.steering_angle,
                                 est.speed, kap, w)
        dbg.update({"e_y": proj.e_y, "e_psi": e_psi, "de_y": de_y, "de_psi": de_psi})
        return cmd, dbg

    def _track(self, est: StateEstimate, t: float) -> ControlOutput | None:
        ref, cfg = self.ref, self.cfg
        proj = ref.project(est.x, est.y, self._hint)
        self._hint = proj.index
        self._s_open = proj.s
        if abs(proj.e_y) > cfg.max_lateral_error:
            self.request_stop("off_path")
            return None
        clock = self.clock
        if self._fresh_ref:
            clock.reset(ref.t_at_s(proj.s) if proj.s > ref.s0 + 0.5 else 0.0)
            self._fresh_ref = False
            # a car at rest departs: the held brake is released before the plan starts
            self._departing = bool(est.standstill)
            self._depart_t = 0.0
        if self._departing:
            out = self._depart(est, proj)
            if out is not None:
                return out
        t_p = clock.update(t, proj.s, est.speed)
        self._opm_transition(t_p)
        if t_p >= ref.t_end - 1e-9 or proj.s >= ref.s_end - cfg.end_distance and \
                ref.at_time(t_p)["v"] < cfg.plan_clock_v_min:
            self.request_stop("trajectory_end")
            return None
        d_stop = self._stop_point_distance(proj)
        if d_stop is not None and self._stop_point_due(d_stop, est):
            # the plan's own stop would overshoot the stop point (the car is late in its
            # deceleration: heavier than the map, an unmodelled delay): the distance-closed
            # stop takes over, from the acceleration the pedals give now (no step in them)
            self.request_stop("trajectory_end", a_now=self._actuator_accel(est))
            self._stop_point_early = True
            return None
        steer, ldbg = self._lateral(est, proj, t_p, clock.rate)
        lo = self.lon.step(ref, t_p, clock.rate, est.speed, self.opm, est.throttle, est.brake,
                           est.a_x, catchup_opm=self._opm_target)
        dbg = {"t_plan": t_p, "clock_rate": clock.rate, "s": proj.s, **ldbg, **lo.debug,
               "opm_lenient": float(self._opm_target is not None), "accel_gain": self._theta,
               "accel_offset": self.lon.map.offset, "tau_throttle": self.lon.tau_t,
               "tau_brake": self.lon.tau_b}
        return ControlOutput(steer, lo.throttle, lo.brake, lo.accel_request, Mode.TRACKING,
                             False, "", dbg)

    def _stop_point_distance(self, proj) -> float | None:
        """m from the car to the stop point (the end of a trajectory that ends at rest;
        negative past it), or None (the trajectory ends moving, or no stop point law)."""
        ref = self.ref
        if ref is None or not self.cfg.longitudinal.stop_point or \
                ref.v[-1] >= self.cfg.plan_clock_v_min:
            return None
        return ref.s_end - proj.s

    def _stop_point_due(self, d: float, est: StateEstimate) -> bool:
        """True when even the OPM's hardest stop from here (ramp at its jerk to its
        deceleration, then the approach curve: StopLaw) would end past the stop point d
        metres ahead. On plan it never is: the re-timed plan brakes at lambda^2 (97.5 %) of
        the OPM's deceleration, the stop at 98.5 %."""
        opm, cfg = self.opm, self.cfg.longitudinal
        j = opm.j_x_max * (1.0 - cfg.jerk_margin)
        a_min = opm.a_x_min * (1.0 - cfg.accel_margin)
        a_now = self._actuator_accel(est)
        self._stop_point_demand = self.stop.distance_target(d, est.speed, a_now, opm, j, a_min)
        return self._stop_point_demand is not None

    _stop_point_demand = None
    _stop_point_early = False

    def _actuator_accel(self, est: StateEstimate) -> float:
        """Longitudinal acceleration the actual pedal positions give through the
        controller's map (its model of them without feedback): the stop law's a(t) starts
        there, so its pedals continue the tracking's without a step (the estimated a_x
        differs from it by the map's error: 17 % with a 20 % heavier car unadapted)."""
        thr0, brk0 = self.lon.pedal_state(est.throttle, est.brake)
        lmap, v = self.lon.map, max(est.speed, 0.0)
        return (lmap.drive_force(thr0, v) - lmap.brake_force(brk0) - lmap.resistance(v)) \
            / self.lon.mass

    def _depart(self, est: StateEstimate, proj) -> ControlOutput | None:
        """Departure from rest: hold the plan clock while the brake releases (the throttle
        preloads less than the rolling resistance); None once the plan may start. Without
        it the plan's clock runs while a held brake of 0.3 (2.4 m/s^2) still releases: the
        car starts late and the jerk governor, or (no pedal feedback) nothing, has to absorb
        the brake's release once the throttle pulls."""
        thr, brk, ready = self.lon.depart(est.throttle, est.brake, self.opm)
        self._depart_t += self.dt
        if ready or self._depart_t > self.cfg.longitudinal.depart_timeout \
                or not est.standstill:
            self._departing = False
            return None
        t_hold = self.clock.t_p
        self.clock.reset(t_hold)                 # restarts from here, without a jump
        steer, ldbg = self._lateral(est, proj, t_hold, 0.0)
        return ControlOutput(steer, thr, brk, 0.0, Mode.TRACKING, False, "",
                             {"t_plan": t_hold, "clock_rate": 0.0, "s": proj.s,
                              "departing": True, **ldbg})

    _departing = False
    _depart_t = 0.0

    def _stopping(self, est: StateEstimate, t: float, pose_ok: bool,
                  speed_ok: bool) -> ControlOutput:
        fresh = speed_ok and est.imu_age <= self.cfg.imu_timeout   # pedal feedback too
        imu_ok = est.imu_age <= self.cfg.imu_timeout
        dead_reckoning = speed_ok and imu_ok     # the estimator's pose still holds for seconds
        ref = self.ref
        proj = None
        if ref is not None and not self.stop.stopped and (pose_ok or dead_reckoning):
            proj = ref.project(est.x, est.y, self._hint)
            self._hint = proj.index
        # the stop point (a trajectory that ends at rest): measured while the pose is (or
        # dead reckoning; else the law integrates its own remaining distance)
        d_stop = self._stop_point_distance(proj) if proj is not None else None
        thr, brk, a_req, sdbg = self.stop.step(est.speed if speed_ok else None,
                                               self.opm_or_default,
                                               standstill=speed_ok and est.standstill,
                                               thr_act=est.throttle if fresh else None,
                                               brk_act=est.brake if fresh else None,
                                               distance=d_stop)
        if self.stop.stopped:
            self.mode = Mode.STOPPED
        steer_dbg: dict = {}
        if proj is not None and not self.stop.stopped:
            self._open_offset = None
            # keep following the path with the (possibly dead-reckoned) pose
            self._s_open = proj.s
            n = self.lat.n_prev + 1
            width = self.cfg.lateral.curvature_smoothing_m
            kap = 0.0 if proj.beyond_end else self.ref.curvature_smoothed(proj.s, width)
            pts = self.ref.curvature_smoothed(proj.s + est.speed * self.dt * np.arange(n),
                                              width)
            w = est.speed * (np.zeros(n) if proj.beyond_end else pts)
            e_psi = _wrap(est.yaw - proj.heading)
            ce, se = math.cos(e_psi), math.sin(e_psi)
            sdot = (est.vx * ce - est.vy * se) / max(1.0 - kap * proj.e_y, 0.1)
            steer, steer_dbg = self.lat.step(proj.e_y, est.vx * se + est.vy * ce, e_psi,
                                             est.yaw_rate - kap * sdot, est.steering_angle,
                                             est.speed, kap, w)
        elif ref is not None and not self.stop.stopped and self._s_open is not None:
            # nothing fresh: steer the path's curvature open loop at the predicted progress
            v = self.stop.v_pred
            self._s_open += v * self.dt
            kap = float(ref.curvature_at_s(self._s_open)) if self._s_open < ref.s_end else 0.0
            ss = steady_cornering(self.bike, v, kap).delta
            last = self.lat.hold()
            if self._open_offset is None:
                self._open_offset = last - ss        # no step when the loop opens ...
            self._open_offset *= math.exp(-self.dt / 1.0)   # ... and no drift after it
            cmd = ss + self._open_offset
            steer = self.lat.hold(self.lat.rate_limit(v, cmd, last))
            steer_dbg = {"open_loop_s": self._s_open}
        else:
            steer = self.lat.hold()
        return ControlOutput(steer, thr, brk, a_req, self.mode, True, self.stop_reason,
                             {**sdbg, **steer_dbg, "stop_point_early": self._stop_point_early})

    _s_open: float | None = None
    _open_offset: float | None = None

    @property
    def opm_or_default(self):
        if self.opm is not None:
            return self.opm
        from ..opm import OPM
        return OPM(0.6, -0.6, 1.5, 0.6, 0.6)       # the gentlest preset as a fallback
