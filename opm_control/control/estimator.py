"""State estimator (filterpy): speed, accelerations and jerks, lateral velocity and pose from
the CAN feedback (IMU, wheel speeds, steering angle, pedal positions) and the localisation pose.

Filters (each a filterpy KalmanFilter, measurements applied one scalar at a time as they come,
each predicted to its own time stamp):

- longitudinal, x = [v_x, a_x, j_x, b_ax]: constant jerk (white snap), kinematics
  dv_x/dt = a_x + r v_y (the IMU measures a_x = dv_x/dt - r v_y), IMU bias as a random walk.
  Measured: IMU a_x (+ bias), v_x from the four wheel speeds (the rear wheels move at v_x -+ r
  track/2, the front ones along their steered heading), the pose's v_x.
- lateral, x = [a_y, j_y, b_ay]: constant jerk; IMU a_y (+ bias).
- yaw, x = [r, dr/dt, d2r/dt2]: constant yaw jerk on the gyro (bias removed by the pose filter).
- pose, x = [x, y, psi, b_r]: dead reckoning with (v_x, v_y, r - b_r), corrected by the
  localisation pose; b_r is the gyro bias (observable through the pose heading).
- lateral velocity from the rear axle, exact for the linear-tyre single-track model:
  v_y = l_r r - v_x (l_f m a_y - I_z dr/dt) / (L C_r)   (F_yr from the two equations of motion).

At standstill (all four wheels read 0) the filters take zero-velocity updates: v = a = j = 0
and the IMU and gyro readings are their biases. No rclpy.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from ..vehicle.model import LongitudinalMap


@dataclass
class StateEstimate:
    """What the controller needs each step (SI, body frame at the CG)."""
    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0
    a_x: float = 0.0
    a_y: float = 0.0
    j_x: float = 0.0
    j_y: float = 0.0
    steering_angle: float = 0.0
    throttle: float | None = None      # actual pedal positions (CAN feedback), None: unknown
    brake: float | None = None
    standstill: bool = False
    accel_gain: float = 1.0            # estimated m_nom / m (the map's effectiveness)
    accel_gain_std: float = 1.0        # its 1-sigma uncertainty
    accel_offset: float = 0.0          # m/s^2, estimated extra deceleration d over the map's
    accel_offset_std: float = 1.0      # its 1-sigma uncertainty
    pose_age: float = 0.0              # s since the last pose / speed / IMU measurement
    speed_age: float = 0.0
    imu_age: float = 0.0

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    @classmethod
    def from_vehicle_state(cls, s, actuators: bool = True) -> "StateEstimate":
        """Ground truth as an estimate (control-law tests)."""
        return cls(t=s.t, x=s.x, y=s.y, yaw=s.yaw, vx=s.vx, vy=s.vy, yaw_rate=s.yaw_rate,
                   a_x=s.a_x, a_y=s.a_y, j_x=s.j_x, j_y=s.j_y,
                   steering_angle=s.steering_angle,
                   throttle=s.throttle if actuators else None,
                   brake=s.brake if actuators else None, standstill=s.standstill)


@dataclass(frozen=True)
class EstimatorConfig:
    snap_psd_x: float = 0.05        # (m/s^4)^2/Hz, white snap driving the a_x jerk
    snap_psd_y: float = 0.05        # same, lateral
    bias_psd: float = 1e-8          # (m/s^2)^2/s, IMU accel bias random walk
    yaw_jerk_psd: float = 0.02      # (rad/s^3)^2/Hz
    gyro_bias_psd: float = 1e-10    # (rad/s)^2/s
    pose_pos_psd: float = 1e-4      # m^2/s, dead-reckoning position random walk
    pose_yaw_psd: float = 1e-6      # rad^2/s
    model_aided: bool = True        # use the pedal positions through the car's map
    model_noise: float = 0.005      # m/s^2, of the map's acceleration (quantised pedals)
    model_offset_psd: float = 0.01  # (m/s^2)^2/s, drift of the map's offset (mass, grade)
    model_min_speed: float = 0.05   # m/s: the map holds only while the car moves
    estimate_accel_gain: bool = True    # estimate theta = m_nom / m (a heavier car)
    accel_gain_psd: float = 1e-5    # 1/s, random walk of theta
    accel_gain_std0: float = 0.15   # initial uncertainty of theta
    lateral_model: bool = True      # couple a_y and the yaw rate through the rear axle
    lateral_model_noise: float = 0.01   # m/s^2, of that relation (tyre model error)
    # Without pedal positions from the car, the map aid (and with it theta, the mass) runs on
    # the controller's model of them (its commands through the actuator lags, pedals_modelled),
    # with this noise: the command path's latency is not in that model.
    modelled_pedals: bool = True
    modelled_pedal_noise: float = 0.02  # m/s^2
    modelled_pedal_latency: float = 0.05    # s: the model may lead the car by up to this;
                                            # its noise grows by this x the rate of the
                                            # modelled pedal force (m/s^3)
    pedal_timeout: float = 0.1      # s: reported positions older than this are not used
    vy_offset_psd: float = 1e-4     # (m/s)^2/s, offset of the v_y model (mass, tyres)
    accel_noise: float = 0.05       # m/s^2, IMU a_x, a_y white noise (1 sigma)
    yaw_rate_noise: float = math.radians(0.10)
    wheel_noise: float = 0.01       # m/s per wheel
    wheel_resolution: float = 0.03125 / 3.6
    pose_position_noise: float = 0.02
    pose_yaw_noise: float = math.radians(0.2)
    pose_speed_noise: float = 0.02
    zupt_noise: float = 1e-3
    track_width: float = 1.40
    # The pose's latency (it describes the car pose_latency ago, stamped on arrival): estimated
    # from the pose's own yaw rate and speed against the gyro's and the wheels' history, and
    # compensated by the dead-reckoned motion since (docs/controller.md, "A late pose").
    pose_latency_estimate: bool = True
    pose_latency_max: float = 0.15      # s, the candidates 0 .. this
    pose_latency_step: float = 0.01     # s between candidates
    pose_latency_window: float = 10.0   # s, the cost's exponential memory
    pose_latency_min_samples: int = 100  # moving poses before the estimate is used
    pose_latency_initial: float = 0.0   # s, used until then
    pose_latency_min_gain: float = 0.8  # the cost at the estimate must be at most this x the
                                        # cost at no latency, else no latency (a flat cost)
    pose_latency_min: float = 0.0       # s, a smaller estimate counts as none


def _q_chain3(dt: float, q: float) -> np.ndarray:
    d2, d3, d4, d5 = dt * dt, dt ** 3, dt ** 4, dt ** 5
    return q * np.array([[d5 / 20, d4 / 8, d3 / 6], [d4 / 8, d3 / 3, d2 / 2],
                         [d3 / 6, d2 / 2, dt]])


def _q_chain2(dt: float, q: float) -> np.ndarray:
    return q * np.array([[dt ** 3 / 3, dt * dt / 2], [dt * dt / 2, dt]])


class _Filter:
    """A filterpy KalmanFilter with its own time, predicted to each measurement's stamp."""

    def __init__(self, dim: int, x0, P0, F_of, Q_of):
        self.kf = KalmanFilter(dim_x=dim, dim_z=1)
        self.kf.x = np.asarray(x0, float).reshape(-1, 1)
        self.kf.P = np.diag(np.asarray(P0, float))
        self.F_of, self.Q_of = F_of, Q_of
        self.t: float | None = None
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def predict_to(self, t: float, u: np.ndarray | None = None) -> None:
        if self.t is None:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        key = round(dt, 6)
        FQ = self._cache.get(key)
        if FQ is None:
            FQ = (self.F_of(dt), self.Q_of(dt))
            if len(self._cache) < 64:
                self._cache[key] = FQ
        F, Q = FQ
        if u is not None:
            self.kf.predict(u=np.array([[1.0]]), B=u.reshape(-1, 1), F=F, Q=Q)
        else:
            self.kf.predict(F=F, Q=Q)
        self.t = t

    def update(self, z: float, H, r: float) -> None:
        self.kf.update(np.array([[z]]), R=np.array([[r]]), H=np.asarray(H, float).reshape(1, -1))

    def extrapolate(self, t: float, u: np.ndarray | None = None) -> np.ndarray:
        """State at t >= self.t without changing the filter."""
        x = self.kf.x.ravel()
        if self.t is None or t <= self.t:
            return x.copy()
        dt = t - self.t
        out = self.F_of(dt) @ x
        if u is not None:
            out = out + u
        return out

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.ravel()


class StateEstimator:
    """Feed measurements as they arrive (any order of kinds, each with its time stamp);
    ``estimate(t)`` gives the StateEstimate at t (extrapolated from the last measurements)."""

    def __init__(self, vehicle_params, config: EstimatorConfig | None = None):
        self.cfg = config or EstimatorConfig()
        ch = vehicle_params.chassis
        self.lf, self.lr, self.L = ch.lf, ch.lr, ch.wheelbase
        self.mass, self.iz, self.cr = ch.mass, ch.yaw_inertia, ch.cornering_stiffness_rear
        self.track = ch.track_width
        c = self.cfg

        def F_lon(dt):
            F = np.eye(6)
            F[0, 1], F[0, 2], F[1, 2] = dt, dt * dt / 2, dt
            return F

        def Q_lon(dt):
            Q = np.zeros((6, 6))
            Q[:3, :3] = _q_chain3(dt, c.snap_psd_x)
            Q[3, 3] = c.bias_psd * dt
            Q[4, 4] = c.model_offset_psd * dt
            Q[5, 5] = c.accel_gain_psd * dt
            return Q

        def F_ly(dt):
            F = np.eye(6)
            F[0, 1] = dt
            F[3, 4], F[3, 5], F[4, 5] = dt, dt * dt / 2, dt
            return F

        def Q_ly(dt):
            Q = np.zeros((6, 6))
            Q[:2, :2] = _q_chain2(dt, c.snap_psd_y)
            Q[2, 2] = c.bias_psd * dt
            Q[3:, 3:] = _q_chain3(dt, c.yaw_jerk_psd)
            return Q

        # longitudinal: [v_x, a_x, j_x, IMU bias, map offset d, map gain theta (m_nom / m)]
        self.lon = _Filter(6, [0, 0, 0, 0, 0, 1.0],
                           [1.0, 1.0, 1.0, 0.05 ** 2, 0.05 ** 2, c.accel_gain_std0 ** 2],
                           F_lon, Q_lon)
        self.map = LongitudinalMap(vehicle_params)
        # lateral and yaw: [a_y, j_y, b_ay, r, dr/dt, d2r/dt2], coupled by the rear axle
        self.ly = _Filter(6, [0] * 6, [1.0, 1.0, 0.05 ** 2, 0.1, 0.1, 0.1], F_ly, Q_ly)
        self._c1 = self.lf * self.mass / (self.L * self.cr)
        self._c2 = self.iz / (self.L * self.cr)
        self.pose_kf = KalmanFilter(dim_x=5, dim_z=1)
        self.pose_kf.x = np.zeros((5, 1))
        self.pose_kf.P = np.diag([100.0, 100.0, 1.0, math.radians(0.5) ** 2, 0.05 ** 2])
        self._pose_t: float | None = None
        self._pose_init = False
        self.delta = 0.0
        self.throttle: float | None = None
        self.brake: float | None = None
        self._t_throttle = self._t_brake = -math.inf
        self._modelled: tuple[float, float] | None = None
        self._modelled_f: tuple[float, float, float] | None = None    # (t, throttle, brake)
        self._modelled_rate = 0.0
        self.standstill = True
        self._t_pose = self._t_speed = self._t_imu = -math.inf
        self._gyro: float | None = None
        self._last_t = 0.0
        # dead-reckoned motion (never corrected) and the raw signals the latency is told from
        self._odo = np.zeros(3)
        self._hist: deque = deque()     # (t, odo x, odo y, odo psi, gyro - bias, v_x)
        n_cand = int(round(self.cfg.pose_latency_max / self.cfg.pose_latency_step)) + 1
        self._lat_cand = np.arange(n_cand) * self.cfg.pose_latency_step
        self._lat_cost = np.zeros(n_cand)
        self._lat_n = 0
        self._lat_t: float | None = None
        self.pose_latency = float(self.cfg.pose_latency_initial)

    # -- helpers --------------------------------------------------------------------------------
    def _vy(self, vx: float, r: float, dr: float, a_y: float) -> float:
        return self.lr * r - vx * (self.lf * self.mass * a_y - self.iz * dr) / (self.L * self.cr)

    def pedal_positions(self, t: float | None = None) -> tuple[float, float, bool] | None:
        """(throttle, brake, reported) the map aid uses at t: the car's own report while both
        positions are fresh (pedal_timeout), else the controller's model of them
        (pedals_modelled; reported False), else None."""
        c = self.cfg
        t = self._last_t if t is None else t
        if self.throttle is not None and self.brake is not None and \
                t - min(self._t_throttle, self._t_brake) <= c.pedal_timeout:
            return self.throttle, self.brake, True
        if c.modelled_pedals and self._modelled is not None:
            return self._modelled[0], self._modelled[1], False
        return None

    def _pulling_away(self) -> bool:
        ped = self.pedal_positions()
        if ped is None:
            return False
        lm = self.map
        return lm.drive_force(ped[0], 0.0) > (lm.brake_force(ped[1]) + lm.rolling_force())

    def model_terms(self) -> tuple[float, float] | None:
        """(u_F, c) with body a_x = theta u_F + c for the pedal positions (pedal_positions):
        u_F the pedal and aerodynamic forces over the nominal mass (theta = m_nom / m scales
        them), c = -(rolling resistance per mass) - cornering drag F_yf sin(delta) / m, with
        F_yf cos(delta) = (m a_y l_r + I_z dr/dt) / L (the lateral equations of motion)."""
        ped = self.pedal_positions()
        if not self.cfg.model_aided or ped is None:
            return None
        throttle, brake, _ = ped
        v = max(self.lon.x[0], 0.0)
        lm = self.map
        u_f = (lm.drive_force(throttle, v) - lm.brake_force(brake)
               - lm.aero_force(v)) / self.mass
        d = self.delta
        drag = math.tan(d) * (self.ly.x[0] * self.lr + self.iz * self.ly.x[4] / self.mass) \
            / self.L
        return u_f, -lm.rolling_force() / self.mass - drag

    def model_accel(self) -> float | None:
        """Body a_x the actual pedal positions give with the nominal mass (theta = 1)."""
        terms = self.model_terms()
        return None if terms is None else terms[0] + terms[1]

    def _vy_now(self) -> float:
        """Current v_y estimate: the rear-axle model plus its estimated offset."""
        vx = self.lon.x[0]
        vy = self._vy(vx, self.ly.x[3], self.ly.x[4], self.ly.x[0])
        return vy + (self.pose_kf.x[4, 0] if vx > 0.5 else 0.0)

    def _lon_input(self, t: float) -> np.ndarray | None:
        """Kinematic input r v_y over the step to t (dv_x = a_x dt + r v_y dt)."""
        if self.lon.t is None:
            return None
        dt = t - self.lon.t
        if dt <= 0:
            return None
        return np.array([self.ly.x[3] * self._vy_now() * dt, 0.0, 0.0, 0.0, 0.0, 0.0])

    def _predict_pose(self, t: float) -> None:
        if self._pose_t is None:
            self._pose_t = t
            return
        dt = t - self._pose_t
        if dt <= 0.0:
            return
        x, y, psi, b, dvy = self.pose_kf.x.ravel()
        vx = self.lon.x[0]
        # the heading integrates the raw gyro (bias removed): no filter lag in turns
        r = (self._gyro - b) if self._gyro is not None else self.ly.x[3]
        vy = self._vy(vx, r, self.ly.x[4], self.ly.x[0]) + (dvy if vx > 0.5 else 0.0)
        pm = psi + 0.5 * r * dt
        c, s = math.cos(pm), math.sin(pm)
        fx = np.array([x + (vx * c - vy * s) * dt, y + (vx * s + vy * c) * dt,
                       psi + r * dt, b, dvy])
        F = np.eye(5)
        F[0, 2] = (-vx * s - vy * c) * dt
        F[1, 2] = (vx * c - vy * s) * dt
        if self._gyro is not None:
            # the heading integrates the gyro minus its bias; before the first gyro reading
            # (the pose may come seconds before the CAN feedback) it does not, and the bias
            # must not learn from the pose's yaw noise (it did: 0.003 rad/s, held with a
            # variance that the later readings took seconds to undo)
            F[2, 3] = -dt
        if vx > 0.5:
            F[0, 4] = -s * dt
            F[1, 4] = c * dt
        cfg = self.cfg
        q_pos = cfg.pose_pos_psd * dt
        Q = np.diag([q_pos, q_pos, cfg.pose_yaw_psd * dt, cfg.gyro_bias_psd * dt,
                     cfg.vy_offset_psd * dt])
        Bu = (fx - F @ self.pose_kf.x.ravel()).reshape(-1, 1)
        self.pose_kf.predict(u=np.array([[1.0]]), B=Bu, F=F, Q=Q)
        self._pose_t = t
        self._odo += fx[:3] - np.array([x, y, psi])

    def _remember(self, t: float, r: float, vx: float) -> None:
        h = self._hist
        h.append((t, self._odo[0], self._odo[1], self._odo[2], r, vx))
        keep = self.cfg.pose_latency_max + 0.1
        while len(h) > 2 and h[0][0] < t - keep:
            h.popleft()

    def _history_at(self, t: float) -> np.ndarray | None:
        """(odo x, odo y, odo psi, gyro - bias, v_x) at t, linear between the records."""
        h = self._hist
        if not h or t < h[0][0] - 1e-9:
            return None
        if t >= h[-1][0]:
            return np.array(h[-1][1:])
        lo, hi = 0, len(h) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if h[mid][0] <= t:
                lo = mid
            else:
                hi = mid
        a, b = h[lo], h[hi]
        f = (t - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
        return np.array(a[1:]) + f * (np.array(b[1:]) - np.array(a[1:]))

    def _learn_latency(self, t: float, vx: float | None, yaw_rate: float | None) -> None:
        """The pose's yaw rate and speed against the gyro's and the wheels' history at t - d
        for every candidate d: the exponentially weighted squared residual, its minimum the
        latency (parabolic between candidates)."""
        c = self.cfg
        if not c.pose_latency_estimate or yaw_rate is None or vx is None or self.standstill \
                or self.lon.x[0] < 1.0:
            return
        res = np.empty(len(self._lat_cand))
        for i, d in enumerate(self._lat_cand):
            h = self._history_at(t - d)
            if h is None:
                return
            res[i] = ((yaw_rate - h[3]) / c.yaw_rate_noise) ** 2 \
                + ((vx - h[4]) / c.pose_speed_noise) ** 2
        dt = t - self._lat_t if self._lat_t is not None else 0.05
        self._lat_t = t
        a = min(1.0, max(dt, 0.0) / c.pose_latency_window)
        self._lat_cost += a * (res - self._lat_cost) if self._lat_n else res - self._lat_cost
        self._lat_n += 1
        if self._lat_n < c.pose_latency_min_samples:
            return
        J = self._lat_cost
        i = int(np.argmin(J))
        d = float(self._lat_cand[i])
        if 0 < i < len(J) - 1:
            den = J[i - 1] - 2.0 * J[i] + J[i + 1]
            if den > 0:
                d += 0.5 * c.pose_latency_step * (J[i - 1] - J[i + 1]) / den
        if J[i] > c.pose_latency_min_gain * J[0] or d < c.pose_latency_min:
            d = 0.0                 # no latency to speak of: the cost is flat, or its minimum
                                    # no further from 0 than noise takes it on a timely pose
        self.pose_latency = min(max(d, 0.0), c.pose_latency_max)

    def _touch(self, t: float) -> None:
        self._last_t = max(self._last_t, t)

    # -- measurements ---------------------------------------------------------------------------
    def imu(self, t: float, a_x: float, a_y: float, yaw_rate: float) -> None:
        c = self.cfg
        self.lon.predict_to(t, self._lon_input(t))
        self.ly.predict_to(t)
        ra = c.accel_noise ** 2
        self.lon.update(a_x, [0, 1, 0, 1, 0, 0], ra)
        self.ly.update(a_y, [1, 0, 1, 0, 0, 0], ra)
        self.ly.update(yaw_rate - self.pose_kf.x[3, 0], [0, 0, 0, 1, 0, 0],
                       c.yaw_rate_noise ** 2)
        vx = self.lon.x[0]
        if c.lateral_model and not self.standstill:
            # rear axle (linear tyre, F_yr from the two equations of motion):
            # v_y = l_r r - v_x (c1 a_y - c2 dr/dt)  and  a_y = dv_y/dt + v_x r, so
            # 0 = v_x r + l_r r' - a_x (c1 a_y - c2 r') - v_x (c1 j_y - c2 r'') - a_y
            ax = self.lon.x[1]
            c1, c2 = self._c1, self._c2
            H = [-1.0 - ax * c1, -vx * c1, 0.0, vx, self.lr + ax * c2, vx * c2]
            self.ly.update(0.0, H, c.lateral_model_noise ** 2)
        terms = self.model_terms()
        if terms is not None and not self.standstill and (
                self.lon.x[0] > c.model_min_speed or self._pulling_away()):
            # the acceleration the actual pedal positions give through the car's own map:
            # a_x + d = theta u_F + c (theta: the mass the map assumes over the real one)
            u_f, cc = terms
            gain = u_f if c.estimate_accel_gain else 0.0
            z = cc + (0.0 if c.estimate_accel_gain else u_f)
            if self.pedal_positions(t)[2]:
                r = c.model_noise ** 2
            else:
                r = c.modelled_pedal_noise ** 2 + (c.modelled_pedal_latency
                                                   * self._modelled_rate) ** 2
            self.lon.update(z, [0, 1, 0, 0, 1, -gain], r)
        if self._pose_init:
            self._predict_pose(t)       # with the gyro reading of the interval just ended
        self._gyro = yaw_rate
        if self._pose_init:
            self._remember(t, yaw_rate - self.pose_kf.x[3, 0], self.lon.x[0])
        if self.standstill:
            z = c.zupt_noise ** 2
            self.lon.update(0.0, [0, 1, 0, 0, 0, 0], z)
            self.lon.update(0.0, [0, 0, 1, 0, 0, 0], z)
            self.ly.update(0.0, [1, 0, 0, 0, 0, 0], z)
            self.ly.update(0.0, [0, 1, 0, 0, 0, 0], z)
            self.ly.update(0.0, [0, 0, 0, 1, 0, 0], z)
            self.ly.update(0.0, [0, 0, 0, 0, 1, 0], z)
            self._predict_pose(t)
            # at rest the gyro reads its bias
            self.pose_kf.update(np.array([[yaw_rate]]), R=np.array([[c.yaw_rate_noise ** 2]]),
                                H=np.array([[0.0, 0.0, 0.0, 1.0, 0.0]]))
        self._t_imu = t
        self._touch(t)

    def wheel_speeds(self, t: float, fl: float, fr: float, rl: float, rr: float) -> None:
        c = self.cfg
        zero = fl == 0.0 and fr == 0.0 and rl == 0.0 and rr == 0.0
        # wheels at 0 while the pedals already drive harder than brake and rolling resistance
        # hold: the car is pulling away (below the encoder's resolution), not standing
        self.standstill = zero and not self._pulling_away()
        self.lon.predict_to(t, self._lon_input(t))
        n2 = c.wheel_noise ** 2 + c.wheel_resolution ** 2 / 12.0
        if self.standstill:
            self.lon.update(0.0, [1, 0, 0, 0, 0, 0], c.zupt_noise ** 2)
        else:
            # v_x from the four wheels: rear = v_x -+ r h; front along the steered heading
            r = self.ly.x[3]
            d = self.delta
            cd, sd = math.cos(d), math.sin(d)
            vy_f = self._vy_now() + self.lf * r
            front = 0.5 * (fl + fr)
            vx_front = (front - vy_f * sd) / max(cd, 0.5)
            vx_rear = 0.5 * (rl + rr)
            z = 0.5 * (vx_front + vx_rear)
            self.lon.update(z, [1, 0, 0, 0, 0, 0], n2 / 4.0)
        self._t_speed = t
        self._touch(t)

    def vehicle_speed(self, t: float, mean_of_four: float) -> None:
        """The mean of the four wheel speeds (what /vehicle/twist carries) instead of the four:
        the front wheels turn with the steering, so mean = v_x (1 + cos d) / 2 +
        (v_y + l_f r) sin(d) / 2; inverted for v_x before the update."""
        d = self.delta
        if mean_of_four == 0.0:
            self.wheel_speeds(t, 0.0, 0.0, 0.0, 0.0)
            return
        vy_f = self._vy_now() + self.lf * self.ly.x[3]
        vx = (2.0 * mean_of_four - vy_f * math.sin(d)) / (1.0 + math.cos(d))
        self.wheel_speeds(t, *(vx * math.cos(d) + vy_f * math.sin(d),) * 2, vx, vx)

    def steering(self, t: float, road_wheel_angle: float) -> None:
        self.delta = road_wheel_angle
        self._touch(t)

    def pedals(self, t: float, throttle: float | None = None, brake: float | None = None) -> None:
        if throttle is not None:
            self.throttle = throttle
            self._t_throttle = t
        if brake is not None:
            self.brake = brake
            self._t_brake = t
        self._touch(t)

    def pedals_modelled(self, t: float, throttle: float, brake: float) -> None:
        """The controller's model of the actual pedal positions at t (its commands through
        the actuator lags: Controller.pedal_model()). Used by the map aid, and so for theta
        (the mass), whenever the car reports no positions: without them theta was never
        learnt and a heavier car stayed 20 % short of every planned acceleration."""
        self._modelled = (float(throttle), float(brake))
        # the rate of the modelled pedal force: what an unknown latency of the command path
        # turns into an error of the modelled acceleration
        # (both at the current speed: the pedals' change, not the power limit's with speed)
        lm = self.map
        v = max(self.lon.x[0], 0.0)
        if self._modelled_f is not None and t > self._modelled_f[0]:
            t0, thr0, brk0 = self._modelled_f
            df = (lm.drive_force(throttle, v) - lm.drive_force(thr0, v)
                  - lm.brake_force(brake) + lm.brake_force(brk0)) / self.mass
            self._modelled_rate = abs(df) / (t - t0)
        self._modelled_f = (t, float(throttle), float(brake))

    def pose(self, t: float, x: float, y: float, yaw: float, vx: float | None = None,
             vy: float | None = None, yaw_rate: float | None = None) -> None:
        c = self.cfg
        if not self._pose_init:
            self.pose_kf.x = np.array([[x], [y], [yaw], [0.0], [0.0]])
            self._pose_t = t
            self._pose_init = True
        else:
            self._predict_pose(t)
            self._learn_latency(t, vx, yaw_rate)
            d = self.pose_latency
            if d > 0.0:
                # the pose is of the car d ago: add the dead-reckoned motion since
                h = self._history_at(t - d)
                if h is not None:
                    x += self._odo[0] - h[0]
                    y += self._odo[1] - h[1]
                    yaw += self._odo[2] - h[2]
                    if vx is not None:
                        vx += self.lon.x[1] * d
            kf = self.pose_kf
            kf.update(np.array([[x]]), R=np.array([[c.pose_position_noise ** 2]]),
                      H=np.array([[1.0, 0, 0, 0, 0]]))
            kf.update(np.array([[y]]), R=np.array([[c.pose_position_noise ** 2]]),
                      H=np.array([[0, 1.0, 0, 0, 0]]))
            psi = kf.x[2, 0]
            z = psi + math.atan2(math.sin(yaw - psi), math.cos(yaw - psi))
            kf.update(np.array([[z]]), R=np.array([[c.pose_yaw_noise ** 2]]),
                      H=np.array([[0, 0, 1.0, 0, 0]]))
            vx_e = self.lon.x[0]
            if vy is not None and vx_e > 0.5 and not self.standstill:
                # the pose's lateral velocity: offset of the rear-axle v_y model
                vy_model = self._vy(vx_e, self.ly.x[3], self.ly.x[4], self.ly.x[0])
                kf.update(np.array([[vy - vy_model]]), R=np.array([[c.pose_speed_noise ** 2]]),
                          H=np.array([[0, 0, 0, 0, 1.0]]))
        if vx is not None and not self.standstill:
            self.lon.predict_to(t, self._lon_input(t))
            self.lon.update(vx, [1, 0, 0, 0, 0, 0], c.pose_speed_noise ** 2)
        self._t_pose = t
        self._touch(t)

    # -- output ---------------------------------------------------------------------------------
    def estimate(self, t: float | None = None) -> StateEstimate:
        t = self._last_t if t is None else t
        lon = self.lon.extrapolate(t)
        ly = self.ly.extrapolate(t)
        px, py, psi, b, dvy = self.pose_kf.x.ravel()
        vx = max(lon[0], 0.0)
        r = ly[3]
        a_y = ly[0]
        vy = (self._vy(vx, r, ly[4], a_y) + (dvy if vx > 0.5 else 0.0)
              if not self.standstill else 0.0)
        if self._pose_t is not None and t > self._pose_t:
            dt = t - self._pose_t
            c, s = math.cos(psi), math.sin(psi)
            px += (vx * c - vy * s) * dt
            py += (vx * s + vy * c) * dt
            psi += r * dt
        a_x = lon[1]
        ped = self.pedal_positions(t)
        reported = ped is not None and ped[2]
        return StateEstimate(
            t=t, x=px, y=py, yaw=psi, vx=vx, vy=vy, yaw_rate=r, a_x=a_x, a_y=a_y,
            j_x=lon[2], j_y=ly[1], steering_angle=self.delta,
            throttle=self.throttle if reported else None,
            brake=self.brake if reported else None, standstill=self.standstill,
            accel_gain=float(lon[5]),
            accel_gain_std=float(math.sqrt(max(self.lon.kf.P[5, 5], 0.0))),
            accel_offset=float(lon[4]),
            accel_offset_std=float(math.sqrt(max(self.lon.kf.P[4, 4], 0.0))),
            pose_age=t - self._t_pose,
            speed_age=t - self._t_speed, imu_age=t - self._t_imu)
