"""Lateral control: discrete LQR with curvature preview on the dynamic-bicycle path-error model,
the steering actuator lag (and an optional dead time) in the design model, gain-scheduled on
speed; steady-state cornering feed-forward; angle and speed-dependent rate limits.

Error model (Rajamani, Vehicle Dynamics and Control, sec. 2.5, with per-axle stiffnesses),
states x = [e_y, de_y, e_psi, de_psi, delta], input u = commanded road-wheel angle,
disturbance w = yaw rate of the path (v kappa):

    dx/dt = A(v) x + B u + E(v) w,      d(delta)/dt = (u - delta) / tau_steer

e_y is the lateral offset of the CG (positive left of the path), e_psi = psi - psi_path.

The controller regulates the deviation from steady cornering, x~ = x - x_ss(w), u~ = u - u_ss(w),
with x_ss, u_ss the exact (nonlinear) steady state of the model's bicycle at (v, kappa): on a
constant curvature the lateral error goes to zero without an integrator. Curvature changes
enter x~ as the known disturbance g (w_k - w_k+1), and the LQ-optimal control for a known
future disturbance adds a preview term (Tomizuka 1975):

    u~_k = -K x~_k - sum_i Kd_i (w_k+i - w_k+i+1),   Kd_i = S^-1 B' (A_cl')^i P g

which also anticipates the steering lag (it is in the model). No rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_discrete_are


@dataclass(frozen=True)
class BicycleParams:
    """The controller's model of the car (per-axle cornering stiffnesses)."""
    mass: float
    yaw_inertia: float
    lf: float
    lr: float
    cf: float
    cr: float
    tau_steer: float

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    @classmethod
    def from_vehicle(cls, params, mass_factor: float = 1.0) -> "BicycleParams":
        ch = params.chassis
        return cls(ch.mass * mass_factor, ch.yaw_inertia * mass_factor, ch.lf, ch.lr,
                   ch.cornering_stiffness_front, ch.cornering_stiffness_rear,
                   params.steering.time_constant)


@dataclass(frozen=True)
class Cornering:
    """Steady cornering of the bicycle at speed v (CG) on curvature kappa."""
    beta: float         # rad, side slip at the CG (velocity direction minus heading)
    delta: float        # rad, road-wheel angle
    fyf: float          # N, front axle lateral force (wheel frame)
    fyr: float          # N
    vx: float           # m/s
    vy: float           # m/s
    yaw_rate: float     # rad/s

    @property
    def e_psi(self) -> float:
        """Heading error psi - psi_path with the CG on the path."""
        return -self.beta


def steady_cornering(p: BicycleParams, v: float, kappa: float, iterations: int = 4) -> Cornering:
    """Exact steady state of the nonlinear single-track model (slip angles by atan2, front
    force projected by cos/sin delta, linear tyres) with the CG on a circle of curvature kappa
    at speed v: yaw rate v kappa, no side-slip change."""
    if v <= 1e-6:
        return Cornering(p.lr * kappa, math.atan(p.wheelbase * kappa), 0.0, 0.0, 0.0, 0.0, 0.0)
    return single_track(p, v, v * kappa, iterations=iterations)


def single_track(p: BicycleParams, v: float, r: float, a_y: float | None = None,
                 dr: float = 0.0, iterations: int = 4) -> Cornering:
    """The nonlinear single-track model's state (slip angles by atan2, front force projected
    by cos/sin delta, linear tyres) at speed v (> 0) and yaw rate r, the axle forces from the
    lateral acceleration a_y and the yaw acceleration dr (a_y None: r v_x, the steady state)."""
    m, L = p.mass, p.wheelbase

    def lateral_force(vx: float) -> float:        # m a_y
        return m * r * vx if a_y is None else m * a_y

    beta = 0.0
    vx, vy = v, 0.0
    fyr = 0.0
    for _ in range(iterations):
        vx = v * math.cos(beta)
        fyr = (lateral_force(vx) * p.lf - p.yaw_inertia * dr) / L
        vy = p.lr * r - vx * math.tan(fyr / p.cr)
        beta = math.atan2(vy, vx)
    delta = math.atan2(vy + p.lf * r, vx)
    fyf = 0.0
    for _ in range(iterations):
        fyf = (lateral_force(vx) * p.lr + p.yaw_inertia * dr) / (L * math.cos(delta))
        delta = math.atan2(vy + p.lf * r, vx) + fyf / p.cf
    return Cornering(beta, delta, fyf, fyr, vx, vy, r)


def error_model(p: BicycleParams, v: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (A, B, E) of the 5-state error model at speed v (> 0)."""
    m, iz, lf, lr, cf, cr = p.mass, p.yaw_inertia, p.lf, p.lr, p.cf, p.cr
    A = np.zeros((5, 5))
    A[0, 1] = 1.0
    A[1, 1] = -(cf + cr) / (m * v)
    A[1, 2] = (cf + cr) / m
    A[1, 3] = (-cf * lf + cr * lr) / (m * v)
    A[1, 4] = cf / m
    A[2, 3] = 1.0
    A[3, 1] = -(cf * lf - cr * lr) / (iz * v)
    A[3, 2] = (cf * lf - cr * lr) / iz
    A[3, 3] = -(cf * lf * lf + cr * lr * lr) / (iz * v)
    A[3, 4] = cf * lf / iz
    A[4, 4] = -1.0 / p.tau_steer
    B = np.zeros(5)
    B[4] = 1.0 / p.tau_steer
    E = np.zeros(5)
    E[1] = -(cf * lf - cr * lr) / (m * v) - v
    E[3] = -(cf * lf * lf + cr * lr * lr) / (iz * v)
    return A, B, E


def _discretise(A, B, E, dt, F=None):
    """ZOH discretisation of dx/dt = A x + B u + E w (+ F dw/dt), u, w, dw/dt held."""
    n = A.shape[0]
    F = np.zeros(n) if F is None else F
    M = np.zeros((n + 3, n + 3))
    M[:n, :n] = A
    M[:n, n] = B
    M[:n, n + 1] = E
    M[:n, n + 2] = F
    Md = expm(M * dt)
    return Md[:n, :n], Md[:n, n], Md[:n, n + 1], Md[:n, n + 2]


def _steady_gain(A, B, E) -> tuple[np.ndarray, float]:
    """x_ss, u_ss per unit w (e_y = de_y = de_psi = 0, delta = u) of the continuous model."""
    # unknowns e_psi, delta; rows 1 and 3
    M = np.array([[A[1, 2], A[1, 4] + 0.0], [A[3, 2], A[3, 4]]])
    rhs = -np.array([E[1], E[3]])
    e_psi, delta = np.linalg.solve(M, rhs)
    g = np.array([0.0, 0.0, e_psi, 0.0, delta])
    return g, float(delta)


@dataclass(frozen=True)
class LateralConfig:
    # feedback (acts on measured minus model state): low gain, for the estimator's noise
    q: tuple[float, float, float, float, float] = (20.0, 1.0, 200.0, 1.0, 0.0)
    r: float = 2000.0
    # feed-forward design (the LQ-preview law run on the nominal model): high gain, exact
    q_ff: tuple[float, float, float, float, float] = (20000.0, 10.0, 1000.0, 1.0, 0.0)
    r_ff: float = 1000.0
    # The feed-forward design's control weight follows G(v) below r_ff_speed: r_ff(v) =
    # r_ff (min(G(v), G(r_ff_speed)) / G(r_ff_speed))^r_ff_exponent. 0: one weight for all.
    r_ff_exponent: float = 0.5
    r_ff_speed: float = 4.0
    preview_s: float = 1.6          # s of curvature preview
    # m: the path's curvature as the steering law reads it (at the car and in the preview) is
    # averaged over this length (Reference.curvature_smoothed): the linear interpolation
    # between samples changes its slope at every sample, which made the steady-state and
    # preview steering's rate step there; the front axle turns a rate step into a step of
    # lateral acceleration (C_f / m per rad), jerk spikes at low speed in tight turns.
    curvature_smoothing_m: float = 2.0
    dead_time_s: float = 0.0        # s of steering dead time in the design model
    speeds: tuple[float, float, float] = (1.0, 30.0, 0.5)   # schedule grid: min, max, step
    max_angle: float = math.radians(32.0)
    rate_speed: tuple[float, ...] = (0.0, 5.0, 15.0, 30.0)
    rate_windup: tuple[float, ...] = tuple(math.radians(a) for a in (27.0, 18.0, 7.2, 2.7))
    rate_unwind: tuple[float, ...] = tuple(math.radians(a) for a in (27.0, 22.5, 10.8, 4.5))
    # The feedback's command passes a first-order filter (in the feedback's design model, so
    # the LQR accounts for it): the front axle turns a steering change into lateral force at
    # once, C_f / m = 47 m/s^2 per rad, while the steady-state gain G(v) (below) is 8 at
    # 5 m/s, so at low speed the estimator's high-frequency pose noise, fed straight through,
    # became 0.1-0.5 m/s^3 of lateral jerk. Time constant fb_filter_s x clip(C_f / (m G(v))
    # - 1, 0, 1): the full one below 8.6 m/s, none from 12.4 m/s, where the direct response
    # no longer exceeds the steady one. 0: no filter.
    fb_filter_s: float = 0.2
    # The feedback's control weight follows the lateral acceleration a steering correction
    # makes, r(v) = r (G(v) / G(r_speed))^r_exponent, G(v) = v^2 / (L + K v^2) the steady
    # yaw gain (m/s^2 per rad): the same correction costs the passenger 6x more a_y at
    # 13 m/s than at 5 m/s, so the loop may be stiffer at low speed than at high speed.
    # 0: one weight for all speeds. Below r_low_speed the weight falls faster, by a further
    # (G(v) / G(r_low_speed))^r_low_exponent: the slow S-bends of real roads (2-3.5 m/s) need
    # the stiffer loop, while from r_low_speed on the pose noise it would pass is lateral jerk
    # (docs/controller.md, "Slow S-bends"). 0: no further fall.
    r_exponent: float = 1.0
    r_speed: float = 13.0
    r_low_exponent: float = 1.0
    r_low_speed: float = 4.0
    # Online understeer (LateralController.adapt): the measured road-wheel angle minus the
    # nominal bicycle's, delta = L r / v + K a_y + J dr/dt, regressed on (a_y, dr/dt) for
    # (dK, dJ) by recursive least squares; added to the steady-state angle the law regulates
    # about: dK v^2 kappa + dJ d(v kappa)/dt (docs/controller.md, "A car unlike its model").
    adapt_understeer: bool = True
    understeer_memory_s: float = 20.0    # s, the estimate's exponential memory
    understeer_min_speed: float = 4.0    # m/s
    understeer_max_yaw_accel: float = 1.0    # rad/s^2: more is taken as a glitch
    understeer_prior: float = 50.0       # (m/s^2)^2 of prior information on dK = 0
    understeer_range: tuple[float, float] = (-0.004, 0.012)   # rad per m/s^2, dK clamped
    # |dK| up to this is taken as none (the estimate's bias from transients on the nominal
    # car is ~5e-5, and the gentle feedback turns 1e-4 rad of steady angle into ~5 mm)
    understeer_dead_band: float = 3e-4   # rad per m/s^2
    understeer_j_prior_scale: float = 0.1   # prior on dJ: this x understeer_prior, (rad/s^2)^2
    understeer_j_dead_band: float = 0.002   # s^2 (rad per rad/s^2), |dJ| up to this: none
    understeer_j_max: float = 0.02          # |dJ| clamped (J_nom 0.024)
    # Online steering lag (the nominal one: the model's, vehicle.yaml's): the measured road-wheel angle's step response to the command sent
    # (recursive least squares on d_delta = a (u - delta), exponential memory), and the command
    # pre-compensated so the actuator follows as the nominal lag would:
    # u' = delta + (a_nom / a) (u - delta).
    adapt_steering_lag: bool = True
    steering_lag_memory_s: float = 10.0  # s
    steering_lag_min_error: float = math.radians(0.1)   # rad of u - delta to learn from
    steering_lag_prior: float = math.radians(0.5) ** 2 * 50   # rad^2 of prior information
    steering_lag_range: tuple[float, float] = (0.5, 3.0)    # the lag clamped to x nominal


def _lqr(Ad, Bd, q, r):
    Bm = Bd.reshape(-1, 1)
    P = solve_discrete_are(Ad, Bm, np.diag(q), np.array([[r]]))
    S = float(r + (Bm.T @ P @ Bm)[0, 0])
    K = (Bm.T @ P @ Ad).ravel() / S
    return K, P, S


class LateralController:
    """Two-degree-of-freedom steering law. Feed-forward: the LQ-preview law of a high-gain
    design run on the nominal error model (its state x_m is where the car is expected to be,
    e.g. the heading lag in a clothoid); feedback: a low-gain LQR on the measured minus the
    expected state, so the estimator's noise meets a gentle loop and the plan a stiff one.
    ``step`` takes the path errors and the preview of the path yaw rate; returns the
    road-wheel angle command (rad) and a debug dict."""

    def __init__(self, params: BicycleParams, config: LateralConfig, dt: float):
        self.p, self.cfg, self.dt = params, config, dt
        self.n_prev = max(int(round(config.preview_s / dt)), 1)
        self.n_delay = int(round(config.dead_time_s / dt))
        vmin, vmax, vstep = config.speeds
        self.v_grid = np.arange(vmin, vmax + 1e-9, vstep)
        nv, nx = len(self.v_grid), 5 + self.n_delay
        self.nx = nx
        self.fb_alpha = np.zeros(nv)         # the feedback filter's pole, by speed
        self.K = np.zeros((nv, nx + 1))      # feedback (on the state and the filter's)
        self.Kff = np.zeros((nv, nx))        # feed-forward model's state feedback
        self.Kd = np.zeros((nv, self.n_prev))
        self.Ad = np.zeros((nv, nx, nx))
        self.Bd = np.zeros((nv, nx))
        self.G = np.zeros((nv, nx))
        self.poles = np.zeros(nv)
        for k, v in enumerate(self.v_grid):
            self._design(k, float(v))
        self.reset()

    def _design(self, k: int, v: float) -> None:
        A, B, E = error_model(self.p, v)
        g, _ = _steady_gain(A, B, E)
        # d(de_psi)/dt also has -dw/dt (the path's yaw acceleration, v^2 dkappa/ds in a
        # clothoid), which the constant-curvature model of Rajamani leaves out
        Fw = np.zeros(5)
        Fw[3] = -1.0
        Ad, Bd, _, Fd = _discretise(A, B, E, self.dt, Fw)
        # x~_k+1 = A x~ + B u~ + G (w_k - w_k+1), G = g - Fd / dt
        G = g - Fd / self.dt
        nd = self.n_delay
        if nd:
            # input delay chain: z_1 = u_k-1 ... z_nd = u_k-nd; the plant is driven by z_nd
            n = 5 + nd
            Aa = np.zeros((n, n))
            Aa[:5, :5] = Ad
            Aa[:5, 4 + nd] = Bd
            for i in range(1, nd):
                Aa[5 + i, 4 + i] = 1.0
            Ba = np.zeros(n)
            Ba[5] = 1.0
            Ad, Bd = Aa, Ba
            G = np.concatenate([G, np.full(nd, g[4])])
        z = np.zeros(nd)
        # feedback: the plant behind the feedback filter f_k+1 = a f_k + (1 - a) u_k, the
        # filtered f_k+1 being the command of step k
        n = Ad.shape[0]
        p = self.p
        tf = self.cfg.fb_filter_s * min(max(p.cf / (p.mass * self._yaw_gain(v)) - 1.0, 0.0),
                                        1.0)
        a = math.exp(-self.dt / tf) if tf > 0.0 else 0.0
        self.fb_alpha[k] = a
        Af = np.zeros((n + 1, n + 1))
        Af[:n, :n] = Ad
        Af[:n, n] = a * Bd
        Af[n, n] = a
        Bf = np.concatenate([(1.0 - a) * Bd, [1.0 - a]])
        K, _, _ = _lqr(Af, Bf, np.concatenate([np.asarray(self.cfg.q, float), z, [0.0]]),
                       self.feedback_weight(v))
        Kff, P, S = _lqr(Ad, Bd, np.concatenate([np.asarray(self.cfg.q_ff, float), z]),
                         self.cfg.r_ff * self._below(v, self.cfg.r_ff_speed,
                                                     self.cfg.r_ff_exponent))
        Acl = Ad - np.outer(Bd, Kff)
        self.poles[k] = float(np.max(np.abs(np.linalg.eigvals(Af - np.outer(Bf, K)))))
        vec = P @ G
        kd = np.zeros(self.n_prev)
        AclT = Acl.T
        for i in range(self.n_prev):
            kd[i] = float(Bd @ vec) / S
            vec = AclT @ vec
        self.K[k], self.Kff[k], self.Kd[k] = K, Kff, kd
        self.Ad[k], self.Bd[k], self.G[k] = Ad, Bd, G

    def feedback_weight(self, v: float) -> float:
        """The feedback's control weight r(v) at speed v (LateralConfig.r_exponent and
        r_low_exponent)."""
        c = self.cfg
        return (c.r * (self._yaw_gain(v) / self._yaw_gain(c.r_speed)) ** c.r_exponent
                * self._below(v, c.r_low_speed, c.r_low_exponent))

    def _below(self, v: float, speed: float, exponent: float) -> float:
        """(min(G(v), G(speed)) / G(speed))^exponent: a weight's further fall with the steady
        yaw gain below ``speed`` (1 from ``speed`` on)."""
        g = self._yaw_gain(speed)
        return (min(self._yaw_gain(v), g) / g) ** exponent

    def _yaw_gain(self, v: float) -> float:
        """Steady-state lateral acceleration per road-wheel angle, v^2 / (L + K v^2)."""
        p = self.p
        L = p.wheelbase
        k_us = p.mass / L * (p.lr / p.cf - p.lf / p.cr)
        return v * v / (L + k_us * v * v)

    def reset(self) -> None:
        self.d_understeer = 0.0                 # K - K_nom estimate, rad per m/s^2 (applied)
        self.d_understeer_raw = 0.0
        self.d_yaw_term = 0.0                   # J - J_nom (the dr/dt term), s rad^-1 ...
        self._us_P = np.diag([self.cfg.understeer_prior,
                              self.cfg.understeer_prior * self.cfg.understeer_j_prior_scale])
        self._us_b = np.zeros(2)
        self._us_last: tuple | None = None
        a_nom = 1.0 - math.exp(-self.dt / self.p.tau_steer)
        self._a_nom = a_nom
        self._lag_xx = self.cfg.steering_lag_prior
        self._lag_xy = a_nom * self.cfg.steering_lag_prior
        self.steering_lag = self.p.tau_steer
        self._delta_prev: float | None = None
        self._last_cmd: float | None = None
        self._past = [0.0] * self.n_delay      # commands not yet applied (dead time)
        self.x_m = np.zeros(self.nx)            # the feed-forward model's deviation state
        self.f_fb = 0.0                         # the feedback filter's state (its command)

    def _sched(self, v: float):
        vg = self.v_grid
        vc = min(max(v, vg[0]), vg[-1])
        i = min(int((vc - vg[0]) / (vg[1] - vg[0])), len(vg) - 2)
        f = (vc - vg[i]) / (vg[i + 1] - vg[i])
        return i, f

    @staticmethod
    def _mix(tab, i, f):
        return tab[i] + f * (tab[i + 1] - tab[i])

    def rate_limit(self, v: float, cmd: float, last: float) -> float:
        c = self.cfg
        wind = float(np.interp(v, c.rate_speed, c.rate_windup))
        unwind = float(np.interp(v, c.rate_speed, c.rate_unwind))
        d = cmd - last
        away = (d > 0) == (last >= 0) if last != 0 else True
        lim = (wind if away else unwind) * self.dt
        return last + min(max(d, -lim), lim)

    def adapt(self, v: float, delta: float, yaw_rate: float, a_y: float) -> None:
        """One controller period's measurements (speed, road-wheel angle, yaw rate, lateral
        acceleration) for the understeer estimate.

        The linear bicycle needs, exactly (small angles, no steady-state assumption: the axle
        forces from a_y and dr/dt, the rear slip from the kinematics),
        delta = L r / v + K a_y + J dr/dt, J = I_z / L (1 / C_f + 1 / C_r); the measured angle
        minus the nominal car's (its single-track angle without the small-angle kinematics,
        _nominal_angle) is regressed on (a_y, dr/dt) for (dK, dJ), both at the
        midpoint of two periods, by recursive least squares with exponential memory and a
        constant pull to zero (the prior)."""
        c = self.cfg
        last, self._us_last = self._us_last, (v, delta, yaw_rate, a_y)
        if not c.adapt_understeer or last is None:
            return
        vm, dm, rm, aym = ((a + b) / 2.0 for a, b in zip(last, (v, delta, yaw_rate, a_y)))
        dr = (yaw_rate - last[2]) / self.dt
        if vm < c.understeer_min_speed or abs(dr) > c.understeer_max_yaw_accel:
            return
        # against the nonlinear single-track's angle (_nominal_angle), not the small-angle
        # L r / v + K a_y + J dr/dt, which biased dK by -0.2 .. -1.9e-3 on the nominal car in
        # tight slow corners
        y = dm - self._nominal_angle(vm, rm, aym, dr)
        phi = np.array([aym, dr])
        lam = math.exp(-self.dt / c.understeer_memory_s)
        prior = np.diag([c.understeer_prior, c.understeer_prior * c.understeer_j_prior_scale])
        self._us_P = lam * self._us_P + (1.0 - lam) * prior + np.outer(phi, phi)
        self._us_b = lam * self._us_b + phi * y
        th = np.linalg.solve(self._us_P, self._us_b)
        lo, hi = c.understeer_range
        dk = min(max(float(th[0]), lo), hi)
        self.d_understeer_raw = dk
        self.d_understeer = math.copysign(max(abs(dk) - c.understeer_dead_band, 0.0), dk)
        dj = float(th[1])
        self.d_yaw_term = math.copysign(max(abs(dj) - c.understeer_j_dead_band, 0.0), dj) \
            if abs(dj) < c.understeer_j_max else math.copysign(c.understeer_j_max, dj)

    def _nominal_angle(self, v: float, r: float, a_y: float, dr: float) -> float:
        """The nominal single-track's road-wheel angle at speed v, yaw rate r, lateral
        acceleration a_y and yaw acceleration dr (single_track)."""
        return single_track(self.p, v, r, a_y, dr).delta

    def step(self, e_y: float, de_y: float, e_psi: float, de_psi: float, delta: float,
             v: float, kappa: float, w_preview: np.ndarray) -> tuple[float, dict]:
        """``w_preview``: path yaw rate v kappa at the next n_prev + 1 controller steps (rad/s),
        the first the current one. ``delta``: measured road-wheel angle."""
        c = steady_cornering(self.p, max(v, 0.0), kappa)
        w = np.asarray(w_preview, float)
        dw = (w[1] - w[0]) / self.dt if len(w) > 1 else 0.0
        u_ss = c.delta + self.d_understeer * v * v * kappa + self.d_yaw_term * dw
        i, f = self._sched(v)
        K, Kff, Kd = (self._mix(t, i, f) for t in (self.K, self.Kff, self.Kd))
        w = np.asarray(w_preview, float)
        d = w[:-1] - w[1:]
        nn = min(len(d), len(Kd))
        # feed-forward: the preview law on the model
        u_ff = -float(Kff @ self.x_m) - float(Kd[:nn] @ d[:nn])
        xt = np.empty(self.nx)
        xt[:5] = (e_y, de_y, e_psi - c.e_psi, de_psi, delta - u_ss)
        if self.n_delay:
            xt[5:] = [z - u_ss for z in self._past]
        u_fb = -float(K[:self.nx] @ (xt - self.x_m)) - float(K[self.nx]) * self.f_fb
        a = float(self._mix(self.fb_alpha, i, f))
        fb = a * self.f_fb + (1.0 - a) * u_fb
        self.f_fb = fb
        raw = u_ss + u_ff + fb
        cmd = self._lag_compensated(raw, delta)
        cmd = min(max(cmd, -self.cfg.max_angle), self.cfg.max_angle)
        if self._last_cmd is not None:
            cmd = self.rate_limit(v, cmd, self._last_cmd)
        self._last_cmd = cmd
        if self.n_delay:
            self._past = [cmd] + self._past[:-1]
        # propagate the model with its own input
        Ad, Bd, G = (self._mix(t, i, f) for t in (self.Ad, self.Bd, self.G))
        self.x_m = Ad @ self.x_m + Bd * u_ff + G * (d[0] if len(d) else 0.0)
        return cmd, {"delta_ss": u_ss, "delta_fb": fb, "delta_preview": u_ff,
                     "delta_raw": raw, "e_psi_ss": c.e_psi, "beta_ss": c.beta,
                     "model_e_y": float(self.x_m[0]), "d_understeer": self.d_understeer, "d_yaw_term": self.d_yaw_term,
                     "steering_lag": self.steering_lag}

    def _lag_compensated(self, u: float, delta: float) -> float:
        """Learn the steering lag from the last step's response; the command that makes the
        actuator follow u as the nominal lag would."""
        c = self.cfg
        prev, self._delta_prev = self._delta_prev, delta
        if not c.adapt_steering_lag:
            return u
        if prev is not None and self._last_cmd is not None:
            x = self._last_cmd - prev
            if abs(x) >= c.steering_lag_min_error:
                lam = math.exp(-self.dt / c.steering_lag_memory_s)
                # the prior pulls towards the nominal lag with a constant weight
                self._lag_xx = lam * self._lag_xx + (1 - lam) * c.steering_lag_prior + x * x
                self._lag_xy = (lam * self._lag_xy + (1 - lam) * c.steering_lag_prior
                                * self._a_nom + x * (delta - prev))
                a = self._lag_xy / self._lag_xx
                lo, hi = c.steering_lag_range
                tau = -self.dt / math.log(1.0 - min(max(a, 1e-6), 1.0 - 1e-6))
                self.steering_lag = min(max(tau, lo * self.p.tau_steer), hi * self.p.tau_steer)
        a = 1.0 - math.exp(-self.dt / self.steering_lag)
        return delta + self._a_nom / a * (u - delta)

    def hold(self, cmd: float | None = None) -> float:
        """Keep the last command (stale pose): returns it."""
        if cmd is not None:
            self._last_cmd = cmd
        return 0.0 if self._last_cmd is None else self._last_cmd
