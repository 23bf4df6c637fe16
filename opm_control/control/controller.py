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

from ..vehicle.model import LongitudinalMap
from ..vehicle.params import VehicleParams
from .config import ControllerConfig
from .estimator import StateEstimate
from .lateral import BicycleParams, LateralController, steady_cornering
from .longitudinal import LongitudinalController, StopLaw
from .reference import PlanClock, Reference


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
        self.opm = opm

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
        if self.mode in (Mode.STOPPING, Mode.STOPPED) and self.stop_reason == "trajectory_end":
            self.mode = Mode.IDLE

    def request_stop(self, reason: str) -> None:
        """Start a controlled stop (latched until resume() or a new trajectory after the end)."""
        if self.mode in (Mode.STOPPING, Mode.STOPPED):
            return
        last = self._last_out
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
        self.lon.map = lmap
        self.lon.mass = ch.mass / theta
        self.stop.map = lmap

    _theta = 1.0

    def step(self, est: StateEstimate, t: float) -> ControlOutput:
        out = self._step(est, t)
        # the controller's model of the pedal positions follows every command it sends
        self.lon.commanded(out.throttle, out.brake)
        return out

    def _step(self, est: StateEstimate, t: float) -> ControlOutput:
        self._adapt_mass(est)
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
        kap = proj.curvature
        vx, vy, r = est.vx, est.vy, est.yaw_rate
        ce, se = math.cos(e_psi), math.sin(e_psi)
        sdot = (vx * ce - vy * se) / max(1.0 - kap * proj.e_y, 0.1)
        de_y = vx * se + vy * ce
        de_psi = r - kap * sdot
        n = self.lat.n_prev + 1
        pv = ref.preview(t_p, self.dt, n, rate)
        v_i = np.maximum(est.speed + (pv["v"] - pv["v"][0]) * rate, 0.0)
        w = v_i * pv["curvature"]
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
        if t_p >= ref.t_end - 1e-9 or proj.s >= ref.s_end - cfg.end_distance and \
                ref.at_time(t_p)["v"] < cfg.plan_clock_v_min:
            self.request_stop("trajectory_end")
            return None
        steer, ldbg = self._lateral(est, proj, t_p, clock.rate)
        lo = self.lon.step(ref, t_p, clock.rate, est.speed, self.opm, est.throttle, est.brake,
                           est.a_x)
        dbg = {"t_plan": t_p, "clock_rate": clock.rate, "s": proj.s, **ldbg, **lo.debug}
        return ControlOutput(steer, lo.throttle, lo.brake, lo.accel_request, Mode.TRACKING,
                             False, "", dbg)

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
        thr, brk, a_req, sdbg = self.stop.step(est.speed if speed_ok else None,
                                               self.opm_or_default,
                                               standstill=speed_ok and est.standstill,
                                               thr_act=est.throttle if fresh else None,
                                               brk_act=est.brake if fresh else None)
        if self.stop.stopped:
            self.mode = Mode.STOPPED
        steer_dbg: dict = {}
        imu_ok = est.imu_age <= self.cfg.imu_timeout
        dead_reckoning = speed_ok and imu_ok     # the estimator's pose still holds for seconds
        ref = self.ref
        if ref is not None and not self.stop.stopped and (pose_ok or dead_reckoning):
            self._open_offset = None
            # keep following the path with the (possibly dead-reckoned) pose
            proj = ref.project(est.x, est.y, self._hint)
            self._hint = proj.index
            self._s_open = proj.s
            n = self.lat.n_prev + 1
            kap = 0.0 if proj.beyond_end else proj.curvature
            pts = self.ref.curvature_at_s(proj.s + est.speed * self.dt * np.arange(n))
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
                             {**sdbg, **steer_dbg})

    _s_open: float | None = None
    _open_offset: float | None = None

    @property
    def opm_or_default(self):
        if self.opm is not None:
            return self.opm
        from ..opm import OPM
        return OPM(0.6, -0.6, 1.5, 0.6, 0.6)       # the gentlest preset as a fallback
