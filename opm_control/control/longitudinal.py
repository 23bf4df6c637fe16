"""Longitudinal control: speed tracking with the planned acceleration as feed-forward, taken
from the plan ahead by each actuator's lag; a PI on the speed error with anti-windup; a
governor that keeps the commanded acceleration inside the OPM box and its rate inside the OPM
jerk; and the throttle/brake map that is the exact inverse of the vehicle's
(LongitudinalMap.pedals_for_accel), corrected for the cornering drag and the body frame.

Why "ahead by the lag": the powertrain and the brake are first-order lags (tau_t = 0.6 s,
tau_b = 0.25 s). Fed u(t) = a_ref(t + tau), a lag returns a_ref(t) exactly on every ramp, and
it never asks for more than the plan does (so the request stays inside the OPM, unlike the
exact inverse a + tau j, which overshoots the box by tau * j_max at every corner of the plan).

The controlled stop (``StopLaw``) is here as well: decelerate with at most the OPM's jerk to
at most the OPM's deceleration, and come back along an approach curve a(v) whose deceleration
is almost gone when the speed is, the brake handing over to a throttle that cancels the
rolling resistance (which vanishes at rest). The departure from rest (``depart``) releases
the held brake before the plan starts. No rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .lag import LagEstimatorConfig
from .lateral import BicycleParams, steady_cornering


@dataclass(frozen=True)
class LongitudinalConfig:
    kp: float = 0.6                 # 1/s, speed error -> acceleration
    ki: float = 0.08                # 1/s^2
    i_limit: float = 0.3            # m/s^2, integrator clamp
    fb_limit: float = 0.6           # m/s^2, feedback clamp
    tau_throttle: float = 0.6       # s, the controller's model of the powertrain lag
    tau_brake: float = 0.25         # s, of the brake lag
    adapt_lags: bool = True         # learn both lags online (control/lag.py, Controller)
    lags: LagEstimatorConfig = field(default_factory=LagEstimatorConfig)
    dead_time: float = 0.0          # s, extra actuator delay the feed-forward looks ahead by
    accel_margin: float = 0.02      # relative: the governor keeps a inside OPM * (1 - margin)
    jerk_margin: float = 0.03       # relative: and its rate inside OPM jerk * (1 - margin)
    body_frame: bool = True         # correct the request for side slip (body a_x vs a_t)
    cornering_drag: bool = True     # feed forward the tyres' cornering drag
    stop_speed: float = 0.05        # m/s: below this the car is stopped (hold brake)
    hold_brake: float = 0.3         # 0..1 at standstill
    stop_approach: float = 0.85     # share of the stop jerk used by the final approach curve
    blind_speed_uncertainty: float = 0.05   # relative error of the speed predicted blind
    blind_creep_decel: float = 0.15 # m/s^2, deceleration below that uncertainty, blind
    dob_gain: float = 0.0           # 0..1: share of the measured accel disturbance compensated
    dob_tau: float = 1.0            # s, its filter
    catchup: float = 0.1            # fb <= catchup * a_x_max (m/s^2) when the car is late
    proportional_braking: bool = True   # a late car brakes by (v / v_ref)^2 of the plan's
    lateral_jerk_margin: float = 0.04   # relative: and |normal jerk| <= j_y_max (1 - m)
    lateral_margin: float = 0.01    # relative: speed governor keeps v^2 kappa <= a_y_max (1 - m)
    governor_horizon: float = 3.0   # s of path ahead the speed governor looks at
    governor_points: int = 30
    # The last part of a stop (StopLaw): the brake hands over to the throttle, which holds
    # the drive force just below the rolling resistance, so the car comes to rest with
    # almost no deceleration left (the rolling resistance vanishes at rest).
    stop_final_jerk: float = 0.3    # share of the stop jerk on the final piece
    stop_final_s: float = 0.15      # s, duration of the final piece (> one 10 Hz sample)
    stop_final_decel_s: float = 0.05    # s: deceleration left at rest = this x stop jerk
    hold_gentle_s: float = 0.5      # s: at rest, the brake first rises at the final jerk
    stop_speed_gain: float = 2.0    # 1/s: the stop law's speed is pulled to the measured one
    stop_final_wait_s: float = 0.5  # s after the final piece: a car still rolling then gets
                                    # more deceleration (at the final jerk)
    # Departure from rest: the plan waits until the held brake has released so far that its
    # remaining release rate F_b / tau_b is at most this share of m j_x_max; meanwhile the
    # throttle preloads this share of the rolling resistance (the car cannot move on it).
    depart_release: float = 1.0     # -
    depart_preload: float = 0.9     # -
    depart_timeout: float = 3.0     # s: start the plan anyway after this long
    # The stop point (the end of a trajectory that ends at rest): the stop is closed on the
    # remaining distance. Within the OPM's deceleration and jerk while that suffices; beyond
    # it (a heavier car, an unmodelled delay) up to a_x_min - stop_point_decel_margin and a
    # jerk of max(j_x_max, stop_point_jerk) rather than overshoot.
    stop_point: bool = True
    stop_point_decel_margin: float = 0.25   # m/s^2 beyond the OPM's deceleration, at most
    stop_point_jerk: float = 2.0    # m/s^3, the emergency jerk (when above the OPM's)
    stop_point_gain: float = 2.0    # 1/s: the law's remaining distance is pulled to the measured


@dataclass
class LongOutput:
    throttle: float
    brake: float
    accel_request: float      # m/s^2, tangential acceleration the pedals are meant to give now
    debug: dict


class LongitudinalController:
    def __init__(self, lmap, params: BicycleParams, config: LongitudinalConfig, dt: float):
        self.map, self.p, self.cfg, self.dt = lmap, params, config, dt
        self.mass = params.mass
        # the actuators' lags the law assumes: the configured ones, or the Controller's online
        # estimates of them (adapt_lags)
        self.tau_t, self.tau_b = config.tau_throttle, config.tau_brake
        self.reset()

    def reset(self) -> None:
        """Forget the feedback's state (integrator, observer). The model of the pedal
        positions is kept: it is the actuators' physical state, not the law's."""
        self.integ = 0.0
        self.dob = 0.0
        self.last_request = 0.0

    # -- the controller's own model of the pedal positions --------------------------------------
    def commanded(self, throttle: float, brake: float) -> None:
        """Every command that goes out (any mode: tracking, stop, hold, idle), one period:
        the first-order lags of the actuators, used when the car does not report its actual
        pedal positions. A model that only ran while tracking took the held brake for
        released and pulled against it at the departure."""
        cfg, dt = self.cfg, self.dt
        self._model_thr += (throttle - self._model_thr) * (1.0 - math.exp(-dt / self.tau_t))
        self._model_brk += (brake - self._model_brk) * (1.0 - math.exp(-dt / self.tau_b))

    def pedal_state(self, thr_act: float | None, brk_act: float | None) -> tuple[float, float]:
        """Actual pedal positions: the car's feedback, else the controller's model."""
        return (self._model_thr if thr_act is None else thr_act,
                self._model_brk if brk_act is None else brk_act)

    def depart(self, thr_act: float | None, brk_act: float | None,
               opm) -> tuple[float, float, bool]:
        """Departure from rest, before the plan starts: (throttle, brake, ready). The held
        brake is released (command 0) and the throttle preloads a drive force below the
        rolling resistance (the car cannot move on it: drive <= rolling + brake). Ready once
        the brake force left, F_b, releases at F_b / tau_b <= depart_release * m j_x_max:
        from then on the brake's own release adds at most that to the car's jerk when the
        throttle pulls away; before, it would (a held brake of 0.3 releases at ~10 m/s^3
        worth of force rate, and the car moves as soon as drive > brake + rolling)."""
        cfg, lmap, dt = self.cfg, self.map, self.dt
        thr0, brk0 = self.pedal_state(thr_act, brk_act)
        f_b = lmap.brake_force(brk0)
        ready = f_b <= cfg.depart_release * self.mass * opm.j_x_max * self.tau_b
        # the preload is reached within a few steps (the throttle lags 0.6 s): the command
        # that takes the lag half way there in one period (the reported position is up to a
        # period old), never more than the pedal map allows for a_x_max (the safety layer's
        # rule); the brake still holds the car meanwhile
        f_max = lmap.max_drive_force(0.0)
        f_pre = cfg.depart_preload * lmap.rolling_force()
        f_now = thr0 * f_max
        e = 1.0 - math.exp(-dt / self.tau_t)
        f_cmd = f_now + 0.5 * (f_pre - f_now) / e
        f_cap = self.mass * opm.a_x_max * (1.0 - cfg.accel_margin) + lmap.rolling_force()
        thr = min(max(f_cmd, 0.0), f_cap) / f_max
        return thr, 0.0, ready

    # -- force model --------------------------------------------------------------------------
    def _long_accel_for(self, a_t: float, v: float, kappa: float) -> float:
        """Body-x acceleration the longitudinal force must produce (as the map sees it, i.e.
        F_long / m minus resistances) for a tangential acceleration a_t at speed v on kappa."""
        if kappa == 0.0 or v <= 0.1:
            return a_t
        c = steady_cornering(self.p, v, kappa, iterations=3)
        a_n = v * v * kappa
        out = a_t
        if self.cfg.body_frame:
            out = a_t * math.cos(c.beta) - a_n * math.sin(c.beta)
        if self.cfg.cornering_drag:
            out += c.fyf * math.sin(c.delta) / self.mass
        return out

    def allocate(self, a_t_thr, v_t, kap_t, a_t_brk, v_b, kap_b, v, a_now, thr0, brk0,
                 lo, hi, j_lo, j_hi, brake_left: float | None = None):
        """Pedals for tangential accelerations wanted one throttle lag (a_t_thr at speed v_t on
        curvature kap_t) and one brake lag (a_t_brk, v_b, kap_b) from now: never both pedals;
        the pedal that acts also takes up what the released one still does; a box governor
        (predicted acceleration inside [lo, hi]) and a jerk governor (rate of the actuators'
        net force in [j_lo, j_hi] m). ``brake_left``: the share of the actual brake force
        the throttle takes up (None: what is left one throttle lag later, exp(-tau_t/tau_b)).
        Returns (throttle, brake, regime, jerk_limited, box_limited)."""
        cfg, m, lmap = self.cfg, self.mass, self.map
        tau_t, tau_b = self.tau_t, self.tau_b
        if cfg.dead_time > 0.0:
            scale_t, scale_b = tau_t / (tau_t + cfg.dead_time), tau_b / (tau_b + cfg.dead_time)
        else:
            scale_t = scale_b = 1.0
        # net force the map must deliver then (drive - brake), N
        f_thr = m * self._long_accel_for(a_t_thr, v_t, kap_t) + lmap.resistance(v_t)
        f_brk = m * self._long_accel_for(a_t_brk, v_b, kap_b) + lmap.resistance(v_b)
        # what the actual pedal positions will still do when the other pedal acts
        fmax_v = lmap.max_drive_force(max(v, 0.0))
        fb_max = lmap.brake_force(1.0)
        if f_brk >= 0.0 and f_thr > 0.0:
            regime = "throttle"
            share = math.exp(-tau_t / self.tau_b) if brake_left is None else brake_left
            f_brake_left = brk0 * fb_max * share
            thr = (f_thr + f_brake_left) / lmap.max_drive_force(v_t)
            brk = 0.0
        else:
            # braking, or between the throttle's release and the brake's onset: the brake also
            # takes up what the released throttle will still be driving then
            f_drive_left = thr0 * fmax_v * math.exp(-tau_b / self.tau_t)
            regime = "brake" if f_brk < 0.0 else "release"
            thr = 0.0
            brk = max(f_drive_left - f_brk, 0.0) / fb_max
        thr, brk = min(max(thr, 0.0), 1.0), min(max(brk, 0.0), 1.0)
        # box governor: the acceleration the held command will produce over the next second
        # (first-order lags from the actual pedal positions, speed changing as planned)
        # stays inside [lo, hi] (shifted by the cornering terms of the map's input)
        box_lim = False
        if regime == "throttle":
            off = self._drag(v_t, kap_t)
            u_max = self._throttle_max(v, a_now, hi + off, thr0, brk0)
            if thr > u_max:
                thr, box_lim = max(u_max, 0.0), True
        else:
            off = self._drag(v_b, kap_b)
            b_max = self._brake_max(v, a_now, lo + off, thr0, brk0)
            if brk > b_max:
                brk, box_lim = max(b_max, 0.0), True
        # jerk governor: the rate of the actuators' net force now, dF/dt / m in [j_lo, j_hi]
        # (a dead time shortens the time the lag gives: the limits shrink with it)
        sc = scale_t if regime == "throttle" else scale_b
        j_lo, j_hi = j_lo * sc, j_hi * sc
        rate_other_t = brk0 * fb_max / tau_b            # brake releasing (commanded 0)
        rate_other_b = -thr0 * fmax_v / tau_t           # throttle releasing
        sat = False
        if regime == "throttle":
            lo_c = thr0 + tau_t / fmax_v * (m * j_lo - rate_other_t)
            hi_c = thr0 + tau_t / fmax_v * (m * j_hi - rate_other_t)
            if hi_c < lo_c:
                lo_c = hi_c = max(hi_c, 0.0)
            c = min(max(thr, lo_c), hi_c)
            if abs(c - thr) > 1e-9:
                sat = True
                thr = min(max(c, 0.0), 1.0)
        else:
            # dF/dt = rate_other_b - fb_max (brk - brk0) / tau_b
            lo_c = brk0 + tau_b / fb_max * (rate_other_b - m * j_hi)
            hi_c = brk0 + tau_b / fb_max * (rate_other_b - m * j_lo)
            if hi_c < lo_c:
                lo_c = hi_c = min(max(lo_c, 0.0), 1.0)
            c = min(max(brk, lo_c), hi_c)
            if abs(c - brk) > 1e-9:
                sat = True
                brk = min(max(c, 0.0), 1.0)
        return thr, brk, regime, sat, box_lim

    def follow(self, a_now: float, rate: float, v: float, opm, thr_act: float | None,
               brk_act: float | None, jerk: float,
               a_lo: float | None = None) -> tuple[float, float, str]:
        """Pedals that make the car's acceleration follow a(t) = a_now + rate t (the stop law),
        through the same allocation and governors as the tracking. Straight-line (no
        cornering terms).

        The stop law's a(t) is smooth (its rate is the one that will hold), so each pedal is
        the exact inverse of its lag, u = a + tau da/dt. Once the brake's command reaches zero
        (its force left is then tau_b m da/dt), the throttle takes over: the drive must be
        m a + F_rr + F_b(t) with the brake force decaying as dF_b/dt = -F_b / tau_b, so
        u F_max = m (a + tau_t da/dt) + F_rr + F_b (1 - tau_t / tau_b), which starts at zero
        and takes up the brake's release (the preview a(t + tau) with the brake left after
        tau_t, right on the ramps of a plan, would start the throttle too late and too
        hard at this hand-over, and the car would come to rest with the rolling resistance
        still uncancelled). ``a_lo``: the lowest acceleration allowed (default the OPM's
        deceleration; the stop point's emergency deceleration when that would overshoot)."""
        cfg = self.cfg
        thr0, brk0 = self.pedal_state(thr_act, brk_act)
        lo = opm.a_x_min * (1.0 - cfg.accel_margin) if a_lo is None else a_lo
        hi = opm.a_x_max * (1.0 - cfg.accel_margin)
        ht, hb = self.tau_t + cfg.dead_time, self.tau_b + cfg.dead_time
        a_t = min(max(a_now + rate * ht, lo), hi)
        a_b = min(max(a_now + rate * hb, lo), hi)
        v_t = max(v + a_now * ht, 0.0)
        v_b = max(v + a_now * hb, 0.0)
        thr, brk, regime, _, _ = self.allocate(a_t, v_t, 0.0, a_b, v_b, 0.0, v, a_now, thr0,
                                               brk0, lo, hi, -jerk, jerk,
                                               brake_left=1.0 - ht / self.tau_b)
        return thr, brk, regime

    def lateral_governor(self, ref, s: float, v: float, opm, a_plan: float) -> float:
        """Largest tangential acceleration with which v^2 + 2 a ds stays below the speed the
        path ahead allows: a_y = v^2 kappa <= a_y_max (1 - lateral_margin) (less the side-slip
        share a_t sin(beta) of the body-frame a_y) and the normal jerk
        |v^3 dkappa/ds + 2 v a kappa| <= j_y_max (1 - lateral_jerk_margin)."""
        cfg = self.cfg
        n = cfg.governor_points
        ds = np.arange(1, n + 1) * (max(v, 1.0) * cfg.governor_horizon / n)
        sa = s + ds
        kap = ref.curvature_at_s(sa)
        akap = np.abs(kap)
        lim = opm.a_y_max * (1.0 - cfg.lateral_margin)
        if cfg.body_frame:
            # sin(beta) ~ kappa (l_r - m l_f v^2 / (C_r L)) (steady state)
            p = self.p
            sb = akap * abs(p.lr - p.mass * p.lf * v * v / (p.cr * p.wheelbase))
            lim = lim - max(a_plan, 0.0) * sb
        vmax2 = np.where(akap > 1e-6, lim / np.maximum(akap, 1e-6), 1e6)
        if cfg.lateral_jerk_margin < 1.0:
            jl = opm.j_y_max * (1.0 - cfg.lateral_jerk_margin)
            dk = ref.dkappa_at_s(sa)
            ap = np.interp(sa, ref.s, ref.a_x)
            # first speed at which |v^3 dk + 2 v a kappa| reaches jl (bisection, per point)
            lo = np.zeros(n)
            hi = np.full(n, 40.0)
            for _ in range(18):
                mid = 0.5 * (lo + hi)
                over = np.abs(mid ** 3 * dk + 2.0 * mid * ap * kap) > jl
                hi = np.where(over, mid, hi)
                lo = np.where(over, lo, mid)
            vmax2 = np.minimum(vmax2, lo * lo)
        return float(np.min((vmax2 - v * v) / (2.0 * ds)))

    def _drag(self, v: float, kappa: float) -> float:
        """Cornering drag F_yf sin(delta) / m (steady state), m/s^2."""
        if kappa == 0.0 or v <= 0.1 or not self.cfg.cornering_drag:
            return 0.0
        c = steady_cornering(self.p, v, kappa, iterations=3)
        return c.fyf * math.sin(c.delta) / self.mass

    def body_jerk_extra(self, ref, now, v: float) -> float:
        """d/dt of the body a_x = a_t cos(beta) - a_n sin(beta), less the j_t part:
        -a_t sin(beta) beta' - j_n sin(beta) - a_n cos(beta) beta' (linear steady-state side
        slip beta = kappa (l_r - c v^2), c = m l_f / (C_r L))."""
        p = self.p
        kap = now["curvature"]
        if v <= 0.5 or kap == 0.0:
            return 0.0
        a = now["a_x"]
        kdot = v * float(ref.dkappa_at_s(now["s"]))
        c = p.mass * p.lf / (p.cr * p.wheelbase)
        beta = kap * (p.lr - c * v * v)
        beta_dot = (p.lr - c * v * v) * kdot - 2.0 * c * v * a * kap
        a_n = v * v * kap
        j_n = 2.0 * v * a * kap + v * v * kdot
        sb, cb = math.sin(beta), math.cos(beta)
        return -a * sb * beta_dot - j_n * sb - a_n * cb * beta_dot

    _H = np.array([0.1, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.3])

    def _throttle_max(self, v, a_plan, a_hi, thr0, brk0) -> float:
        """Largest throttle command whose predicted net acceleration stays <= a_hi."""
        lmap, m, cfg = self.map, self.mass, self.cfg
        best = 1.0
        for h in self._H:
            vh = max(v + a_plan * h, 0.0)
            e_t = math.exp(-h / self.tau_t)
            f_brk = brk0 * lmap.brake_force(1.0) * math.exp(-h / self.tau_b)
            thr_ok = (a_hi * m + lmap.resistance(vh) + f_brk) / lmap.max_drive_force(vh)
            u = (thr_ok - thr0 * e_t) / (1.0 - e_t)
            best = min(best, u)
        return best

    def _brake_max(self, v, a_plan, a_lo, thr0, brk0) -> float:
        """Largest brake command whose predicted net acceleration stays >= a_lo."""
        lmap, m, cfg = self.map, self.mass, self.cfg
        fbm = lmap.brake_force(1.0)
        best = 1.0
        for h in self._H:
            vh = max(v + a_plan * h, 0.0)
            e_b = math.exp(-h / self.tau_b)
            f_drv = thr0 * lmap.max_drive_force(vh) * math.exp(-h / self.tau_t)
            brk_ok = (f_drv - lmap.resistance(vh) - a_lo * m) / fbm
            u = (brk_ok - brk0 * e_b) / (1.0 - e_b)
            best = min(best, u)
        return best

    def pedals(self, a_body: float, v: float) -> tuple[float, float]:
        return self.map.pedals_for_accel(a_body, max(v, 0.0))

    def actuator_accel(self, throttle: float, brake: float, v: float) -> float:
        """Steady-state acceleration of the current actual pedal positions at speed v."""
        return self.map.accel_for_pedals(throttle, brake, max(v, 0.0))

    # -- tracking -------------------------------------------------------------------------------
    def step(self, ref, t_plan: float, rate: float, v: float, opm, thr_act: float | None,
             brk_act: float | None, a_meas: float | None = None,
             catchup_opm=None) -> LongOutput:
        """One step. ``ref``: the Reference; ``t_plan``: the plan time the car is at; ``rate``:
        plan seconds per second; ``v``: estimated speed; ``thr_act``/``brk_act``: actual pedal
        positions from the CAN feedback (None: the controller's own model of them)."""
        cfg, dt, m, lmap = self.cfg, self.dt, self.mass, self.map
        now = ref.at_time(t_plan)
        e_v = now["v"] - v
        # catching up with the plan (car slower than planned) is limited to a small share of
        # the OPM's acceleration: being late is allowed, overshooting the plan's limits is not
        # (while a change of OPM takes effect the limits are the more lenient OPM's, for the
        # plan's transition; the catch-up is the new OPM's: ``catchup_opm``)
        fb_hi = min(cfg.fb_limit, cfg.catchup * min(
            opm.a_x_max, catchup_opm.a_x_max if catchup_opm is not None else math.inf))
        fb = min(max(cfg.kp * e_v + self.integ + self.dob, -cfg.fb_limit), fb_hi)
        lo = opm.a_x_min * (1.0 - cfg.accel_margin)
        hi = opm.a_x_max * (1.0 - cfg.accel_margin)
        # the plan ahead by each pedal's lag (and the dead time)
        tau_t, tau_b = self.tau_t, self.tau_b
        pt_t = ref.at_time(t_plan + rate * (tau_t + cfg.dead_time))
        pt_b = ref.at_time(t_plan + rate * (tau_b + cfg.dead_time))
        dv = v - now["v"]
        v_t, v_b = max(pt_t["v"] + dv, 0.0), max(pt_b["v"] + dv, 0.0)
        # lateral speed governor: no acceleration that would carry the car into the path
        # ahead faster than a_y_max allows there
        a_gov = self.lateral_governor(ref, now["s"], v, opm, pt_t["a_x"])
        # a car slower than the plan where it is brakes in proportion: the plan's braking
        # a_ref = v_ref dv_ref/ds, applied as it is to a car at v < v_ref, takes it to rest
        # where the plan still has v_ref^2 - v^2 left, short of the stop point, where it then
        # stood braking for good (its plan clock stalled: measured after a change of OPM);
        # (v / v_ref)^2 a_ref keeps v / v_ref and reaches rest where the plan does
        ff_t, ff_b = pt_t["a_x"], pt_b["a_x"]
        if cfg.proportional_braking and now["v"] > 0.0 and v < now["v"]:
            k2 = (max(v, 0.0) / now["v"]) ** 2
            ff_t = ff_t * k2 if ff_t < 0.0 else ff_t
            ff_b = ff_b * k2 if ff_b < 0.0 else ff_b
        a_t_thr = min(max(min(ff_t + fb, a_gov), lo), hi)
        a_t_brk = min(max(min(ff_b + fb, a_gov), lo), hi)
        thr0, brk0 = self.pedal_state(thr_act, brk_act)
        # jerk limits less the body-frame share of the jerk that turning adds (side slip
        # changing in a clothoid, the normal jerk seen through the slip angle)
        j_lim = opm.j_x_max * (1.0 - cfg.jerk_margin)
        j_extra = self.body_jerk_extra(ref, now, v) if cfg.body_frame else 0.0
        thr, brk, regime, sat, box_lim = self.allocate(
            a_t_thr, v_t, pt_t["curvature"], a_t_brk, v_b, pt_b["curvature"], v, now["a_x"],
            thr0, brk0, lo, hi, min(-j_lim - j_extra, 0.0), max(j_lim - j_extra, 0.0))
        # anti-windup: integrate only while nothing limits the command (or to unwind)
        gov_lim = a_gov < ff_t + fb or a_gov < ff_b + fb
        clipped = (sat or box_lim or gov_lim or a_t_thr in (lo, hi) or a_t_brk in (lo, hi)
                   or fb >= fb_hi or fb <= -cfg.fb_limit)
        if not clipped or (e_v * self.integ < 0.0):
            self.integ = min(max(self.integ + cfg.ki * e_v * dt, -cfg.i_limit), cfg.i_limit)
        # disturbance observer (optional): measured minus expected body acceleration
        if cfg.dob_gain > 0.0 and a_meas is not None:
            a_exp = (lmap.drive_force(thr0, v) - lmap.brake_force(brk0) - lmap.resistance(v)) / m
            k = dt / (cfg.dob_tau + dt)
            self.dob += k * (cfg.dob_gain * (a_exp - a_meas) - self.dob)
        a_request = min(max(now["a_x"] + fb, lo), hi)
        self.last_request = a_request
        a_act = (lmap.drive_force(thr0, v) - lmap.brake_force(brk0) - lmap.resistance(v)) / m
        return LongOutput(thr, brk, a_request, {
            "e_v": e_v, "a_fb": fb, "a_int": self.integ, "a_ff_throttle": pt_t["a_x"],
            "a_ff_brake": pt_b["a_x"], "regime": regime, "jerk_limited": sat,
            "a_actuator": a_act, "dob": self.dob, "a_gov": a_gov, "j_extra": j_extra})

    _model_thr = 0.0
    _model_brk = 0.0


def curve_distance(v: float, k: float) -> float:
    """Distance to rest along the approach curve a(v) = -sqrt(2 k v) (da/dt = k): from
    a_0 = sqrt(2 k v), v(t) = v - a_0 t + k t^2 / 2 for t <= a_0 / k, so d = a_0^3 / (6 k^2)."""
    a0 = math.sqrt(2.0 * k * max(v, 0.0))
    return a0 ** 3 / (6.0 * k * k)


def stop_distance(v: float, a: float, p: float, jerk: float, k: float) -> float:
    """Distance to rest of a stop from speed v and acceleration a whose acceleration ramps at
    ``jerk`` to -p, holds -p, and comes back along the approach curve a(v) = -sqrt(2 k v) to
    0 at rest (what StopLaw does). A ramp that meets the curve before it reaches -p joins
    the curve there."""
    v = max(v, 0.0)
    p = max(p, 1e-6)
    v_r = p * p / (2.0 * k)              # where the curve meets -p
    if v <= v_r or a * a >= 2.0 * k * v and a < 0.0:
        return curve_distance(v, k)      # on the curve's part already
    sgn = -1.0 if a > -p else 1.0
    T = abs(a + p) / jerk

    def state(tau):
        return (v + a * tau + sgn * jerk * tau * tau / 2.0,
                v * tau + a * tau * tau / 2.0 + sgn * jerk * tau ** 3 / 6.0,
                a + sgn * jerk * tau)

    v1, d1, _ = state(T)
    if v1 > v_r:
        return d1 + (v1 * v1 - v_r * v_r) / (2.0 * p) + p ** 3 / (6.0 * k * k)
    # the ramp meets the curve first: v(tau) = a(tau)^2 / (2 k), found by bisection
    lo, hi = 0.0, T
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        vm, _, am = state(mid)
        if vm - am * am / (2.0 * k) > 0.0:
            lo = mid
        else:
            hi = mid
    vm, dm, _ = state(lo)
    return dm + curve_distance(vm, k)


class StopLaw:
    """Jerk-limited stop. a(t) ramps (at most j_stop) to a_stop and comes back along an
    approach curve a(v) that reaches a small final deceleration a_f exactly when v reaches 0:

        a(v) = -sqrt(2 J (v - v_1) + a_1^2)   for v > v_1   (J = stop_approach j_stop)
        a(v) = -sqrt(2 J_e v + a_f^2)         for v <= v_1  (J_e = stop_final_jerk j_stop)

    (along a(v) = -sqrt(2 J v + c), da/dt = J: each piece is a constant-jerk ramp, and
    J < j_stop lets the ramp keep up with it). The pedals are the exact inverse of both lags
    (``lon.follow``), so the brake hands over to the throttle on the way (its command reaches
    zero at a = -(F_rr/m + tau_b J)) and the throttle builds up the drive that cancels the
    rolling resistance (c_rr g = 0.118 m/s^2), which vanishes in one step at rest: the car
    comes to rest with only a_f = stop_final_decel_s x j_stop left, the drive m a_f below the
    rolling resistance (so it surely stops and cannot creep; the throttle, still rising at
    m J_e for the up to 40 ms until the wheels report rest, does not make up that margin).
    The final piece lasts stop_final_s, longer than one 10 Hz sample, so the sample that
    holds the moment of rest sees at most J_e + a_f / 0.1 s (0.7 j_stop).

    The curve is read at the measured speed; with the speed estimated at zero and the wheels
    not yet at rest the law holds a_f. At rest the brake is held, applied first at the final
    piece's jerk (hold_gentle_s), then at the stop jerk: a speed estimate that reaches 0 early
    does not jerk a rolling car."""

    def __init__(self, lmap, config: LongitudinalConfig, dt: float,
                 lon: "LongitudinalController | None" = None):
        self.map, self.cfg, self.dt, self.lon = lmap, config, dt, lon
        self.a = 0.0
        self.active = False
        self.stopped = False
        self.v_pred = 0.0
        self._hold = 0.0
        self._hold_t = 0.0
        self._v_unc = 0.3
        self._zero_t = 0.0
        self._final = False
        self._final_t = 0.0
        self._blind_rest = False
        self.d_hat: float | None = None
        self.emergency = False
        self.governed = False

    def start(self, a_now: float, v_now: float) -> None:
        self.a = a_now
        self._v_unc = self.cfg.blind_speed_uncertainty * max(v_now, 0.0) + 0.3
        self.active = True
        self.stopped = v_now <= 0.0
        self.v_pred = v_now
        self._hold = 0.0
        self._hold_t = 0.0
        self._zero_t = 0.0
        self._final = False
        self._final_t = 0.0
        self._blind_rest = False
        self.d_hat = None
        self.emergency = False
        self.governed = False       # the stop point has asked for more than the OPM's stop

    def segments(self, j: float) -> tuple[float, float, float, float]:
        """(J_e, a_f, a_1, v_1) of the final piece for the stop jerk j (a_f, a_1 > 0 are
        decelerations)."""
        cfg = self.cfg
        j_e = cfg.stop_final_jerk * j
        a_f = cfg.stop_final_decel_s * j
        a_1 = a_f + j_e * cfg.stop_final_s
        v_1 = (a_1 * a_1 - a_f * a_f) / (2.0 * j_e)
        return j_e, a_f, a_1, v_1

    def curve(self, v: float, j: float) -> tuple[float, float]:
        """Approach curve: (a(v), its jerk da/dt along it)."""
        j_e, a_f, a_1, v_1 = self.segments(j)
        v = max(v, 0.0)
        if v <= v_1:
            return -math.sqrt(2.0 * j_e * v + a_f * a_f), j_e
        k = self.cfg.stop_approach * j
        return -math.sqrt(2.0 * k * (v - v_1) + a_1 * a_1), k

    def emergency_limits(self, opm) -> tuple[float, float]:
        """(deceleration > 0, jerk) the stop point may use when the OPM's would overshoot."""
        cfg = self.cfg
        return (abs(opm.a_x_min) + cfg.stop_point_decel_margin,
                max(opm.j_x_max, cfg.stop_point_jerk))

    def distance_target(self, d: float, v: float, a: float, opm, j: float, a_min: float,
                        exact: bool = False) -> tuple[float, bool] | None:
        """The acceleration a stop at the stop point d metres ahead needs: (target, emergency).
        None when the OPM's stop (ramp at j to a_min < 0, approach curve at stop_approach j)
        fits in d (it ends short of the point) and not ``exact``; with ``exact`` (the stop
        point has governed this stop) the deceleration that ends at the point, also when that
        is less than the OPM's: having braked harder than the OPM's stop would have, the law
        then aims at the point rather than stop short of it.

        Within the hold: the deceleration p with stop_distance(v, a, p) = d, ramping at the
        OPM's jerk while p is within a_min, at the emergency jerk beyond it (emergency True),
        at most the emergency deceleration. On the approach curve's part, or too close for
        any hold, the curve closed on the distance: a = -2 v^2 / (3 d), which is the curve
        a = -sqrt(2 k v) exactly when the car is on it (d = curve_distance(v, k)), and along
        which da/dt = 2 v^3 / (9 d^2) is constant."""
        k = self.cfg.stop_approach * j
        a_e, j_e = self.emergency_limits(opm)
        p_opm = -a_min
        if v <= self.segments(j)[3]:
            return None           # the final piece (a few mm/s, millimetres): in time
        if d <= 0.0:
            return -a_e, True     # past the point
        a_rel = -2.0 * v * v / (3.0 * d)
        a_curve = -math.sqrt(2.0 * k * v)
        if v <= p_opm * p_opm / (2.0 * k):
            # the approach curve's part
            if a_rel < a_curve - 1e-9:
                return max(a_rel, -a_e), a_rel < a_min
            return (a_rel, False) if exact else None
        fits = stop_distance(v, a, p_opm, j, k) <= d
        if fits and not exact:
            return None
        if fits:
            lo, hi, jj, emergency = 0.0, min(-a_curve, p_opm), j, False
        else:
            lo, hi, jj, emergency = p_opm, min(-a_curve, a_e), j_e, True
            if stop_distance(v, a, hi, jj, k) >= d:
                # too close for any hold: the curve closed on the distance
                return max(a_rel, -a_e), True
        for _ in range(24):
            mid = 0.5 * (lo + hi)
            if stop_distance(v, a, mid, jj, k) > d:
                lo = mid
            else:
                hi = mid
        return -hi, emergency

    def step(self, v: float | None, opm, standstill: bool = False, a_stop: float | None = None,
             jerk: float | None = None, thr_act: float | None = None,
             brk_act: float | None = None,
             distance: float | None = None) -> tuple[float, float, float, dict]:
        """(throttle, brake, accel_request, debug). ``v`` None: the speed is stale, the law
        runs on its own prediction of the speed. ``standstill``: the wheels report rest.

        The curve is read at the law's own speed v_hat, which integrates its a(t) and is
        pulled towards the measured speed (stop_speed_gain): the pedals follow a(t) through
        the exact inverse of their lags, u = a + tau da/dt, so da/dt must be smooth, and read
        straight at the measured speed the curve (steep in v near rest) turned a few mm/s of
        estimator error into large throttle steps. A car that does not slow as planned still
        pulls v_hat up and the curve down: the law asks for more deceleration, not less.

        ``distance``: the measured remaining distance to the stop point (the end of a
        trajectory that ends at rest; None: no stop point, or not measured now). The law
        integrates its own distance d_hat with v_hat, pulled towards the measured one
        (stop_point_gain), and where the OPM's stop would overshoot d_hat it decelerates
        more (distance_target), up to the emergency limits."""
        cfg, dt = self.cfg, self.dt
        j = (jerk if jerk is not None else opm.j_x_max) * (1.0 - cfg.jerk_margin)
        a_min = (a_stop if a_stop is not None else opm.a_x_min) * (1.0 - cfg.accel_margin)
        if v is not None and not self.stopped:
            self.v_pred += (v - self.v_pred) * min(cfg.stop_speed_gain * dt, 1.0)
        if distance is not None and cfg.stop_point:
            self.d_hat = distance if self.d_hat is None else self.d_hat + (
                distance - self.d_hat) * min(cfg.stop_point_gain * dt, 1.0)
        vv = self.v_pred
        j_e, a_f, a_1, v_1 = self.segments(j)
        # at rest: the wheels say so (or, blind, the prediction; or the speed has been at
        # zero for half a second without the wheels confirming it)
        v_meas = vv if v is None else v
        self._zero_t = self._zero_t + dt if v_meas <= 0.0 else 0.0
        at_rest = standstill or self.stopped or (v is None and vv <= 0.0) or \
            self._zero_t >= 0.5
        if at_rest:
            if not self.stopped:
                # blind, "at rest" is only the prediction: the car may still roll at up to
                # its uncertainty
                self._blind_rest = v is None and not standstill
            self.stopped = True
            self.a = 0.0
            self.v_pred = 0.0
            if self._blind_rest and self._hold_t < self._v_unc / cfg.blind_creep_decel:
                # keep the creep deceleration (brake plus rolling resistance) until a car
                # that still rolls has surely stopped, then the hold: ramping the brake
                # onto a rolling car made it stop at 0.4 m/s^2 (4 m/s^3 in that sample)
                f_b = max(self.map._mass * cfg.blind_creep_decel - self.map.rolling_force(),
                          0.0)
                self._hold = f_b / self.map.brake_force(1.0)
                self._hold_t += dt
                return 0.0, self._hold, 0.0, {"stop_phase": "hold", "v_stop": v_meas}
            # brake fraction per second: the final piece's jerk first, then the stop's
            rate_j = j_e if self._hold_t < cfg.hold_gentle_s else j
            hold_rate = rate_j * self.map._mass / self.map.brake_force(1.0)
            base = brk_act if (brk_act is not None and self._hold == 0.0) else self._hold
            self._hold = min(max(base, 0.0) + hold_rate * dt, cfg.hold_brake)
            self._hold_t += dt
            return 0.0, self._hold, 0.0, {"stop_phase": "hold", "v_stop": v_meas}
        # the speed the car will have when this command acts (the actuator dead time)
        vv_d = max(vv + self.a * cfg.dead_time, 0.0) if v is not None else vv
        jr = j
        self.emergency = False
        if v is not None and (self._final or (vv_d <= v_1 and self.a >= -a_1)):
            # the final piece, in time: up at J_e to -a_f, then hold -a_f until the wheels
            # report rest (it lasts stop_final_s, from a few mm/s: no feedback needed). A car
            # that still rolls well after that (lighter than the map says, a slope, a speed
            # estimate far off) gets more deceleration, again at J_e, until it stops.
            self._final = True
            self._final_t += dt
            late = self._final_t - cfg.stop_final_s - cfg.stop_final_wait_s
            target = -a_f - j_e * max(late, 0.0)
            da = min(max(target - self.a, -j_e * dt), j_e * dt)
        else:
            target = max(a_min, self.curve(vv_d, j)[0])
            if v is None and vv < self._v_unc:
                # blind (no speed): the predicted speed is uncertain by ~v_unc; below it, only
                # a gentle deceleration, so whenever the car really comes to rest it does so
                # softly
                target = max(target, -cfg.blind_creep_decel)
            if self.d_hat is not None and cfg.stop_point:
                # the stop point: decelerate more where the OPM's stop would overshoot it
                # (the distance when this command acts: the dead time)
                dd = self.d_hat - vv * cfg.dead_time
                got = self.distance_target(dd, vv_d, self.a, opm, j, a_min,
                                           exact=self.governed)
                if got is not None and (self.governed or got[0] < target):
                    target, self.emergency = got
                    self.governed = True
                    if self.emergency:
                        jr = self.emergency_limits(opm)[1]
            da = min(max(target - self.a, -jr * dt), jr * dt)
        self.a += da
        rate = da / dt
        if self.lon is not None:
            a_lo = (-self.emergency_limits(opm)[0] if self.emergency else
                    min(target, a_min) if self.governed else None)
            thr, brk, regime = self.lon.follow(self.a, rate, max(vv, 0.0), opm, thr_act,
                                               brk_act, jr, a_lo=a_lo)
        else:
            vm = max(vv, 0.1)
            thr, brk = self.map.pedals_for_accel(self.a, vm)
            tau = cfg.tau_throttle if thr > 0 else cfg.tau_brake
            thr, brk = self.map.pedals_for_accel(self.a + tau * rate, vm)
            regime = "throttle" if thr > 0 else "brake"
        # speed prediction: the lag-compensated pedals make the car follow a(t)
        self.v_pred = max(vv + self.a * dt, 0.0)
        if self.d_hat is not None:
            self.d_hat -= vv * dt
        self._hold = 0.0
        self._hold_t = 0.0
        return thr, brk, self.a, {"stop_phase": "final" if self._final else "decel",
                                  "stop_target": target, "v_stop": v_meas, "v_hat": vv,
                                  "regime": regime, "stop_rate": rate,
                                  "stop_point_m": (self.d_hat if self.d_hat is not None
                                                   else math.nan),
                                  "stop_emergency": self.emergency,
                                  "stop_point_governs": self.governed}
