"""Vehicle model of the mock vehicle: dynamic bicycle blended into a kinematic bicycle at low
speed, with steering, powertrain and brake actuators and longitudinal resistances.

- Body: states x, y, yaw (world), vx, vy, yaw rate r (body, at the CG). Linear tyres
  (F_y = -C alpha, saturating at mu times the static axle load), front steered. Below
  ``blend_speed_low`` the derivatives are the kinematic bicycle's (with v_y and r relaxing to
  their kinematic values), above ``blend_speed_high`` the dynamic one's, linear in between:
  well-behaved down to standstill, no 1/v_x.
- Steering: first-order lag with a rate limit and the mechanical stop; a released MDPS holds
  the angle.
- Powertrain: throttle -> first-order lag -> drive force throttle * min(F_max, P_max / v).
  Brake: request -> its own first-order lag -> brake force. Rolling resistance and brake are
  Coulomb forces: they stop the car, never reverse it; aerodynamic drag ~ v^2.
- Fixed step (integration.rate_hz), RK4 for the body with the actuator outputs held over the
  step; actuator lags use the exact discretisation. Deterministic.

The accelerations in the state are what an IMU at the CG measures in the body frame:
a_x = dv_x/dt - r v_y, a_y = dv_y/dt + r v_x (centripetal terms included). Jerks are their
finite differences over one step (ground truth for the OPM jerk limits).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .params import VehicleParams


@dataclass(frozen=True)
class ActuatorCommand:
    """What the vehicle's actuators are asked for in one step."""
    steering_angle: float = 0.0      # rad road wheel, positive = left
    throttle: float = 0.0            # 0..1
    brake: float = 0.0               # 0..1
    steer_enable: bool = True        # False: MDPS released, the angle is held


@dataclass(frozen=True)
class VehicleState:
    t: float = 0.0                   # s
    x: float = 0.0                   # m, world
    y: float = 0.0                   # m, world
    yaw: float = 0.0                 # rad, world, counter-clockwise from x
    vx: float = 0.0                  # m/s, body
    vy: float = 0.0                  # m/s, body
    yaw_rate: float = 0.0            # rad/s
    steering_angle: float = 0.0      # rad road wheel, actual
    steering_rate: float = 0.0       # rad/s road wheel, actual
    throttle: float = 0.0            # 0..1, actuator actual
    brake: float = 0.0               # 0..1, actuator actual
    drive_force: float = 0.0         # N
    brake_force: float = 0.0         # N
    a_x: float = 0.0                 # m/s^2, body (IMU)
    a_y: float = 0.0                 # m/s^2, body (IMU)
    j_x: float = 0.0                 # m/s^3
    j_y: float = 0.0                 # m/s^3
    standstill: bool = True

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)


class LongitudinalMap:
    """The model's steady-state longitudinal force map (actuator lags settled, moving
    forward, no lateral tyre drag) and its exact inverse. The model uses these very force
    functions, so the map cannot drift from it."""

    def __init__(self, params: VehicleParams):
        self.p = params
        ch, rs = params.chassis, params.resistance
        self._mass = ch.mass
        self._rolling = rs.rolling_coefficient * ch.mass * ch.gravity
        self._aero_k = 0.5 * rs.air_density * rs.drag_area
        self._f_drive = params.powertrain.max_drive_force
        self._p_drive = params.powertrain.max_power
        self._f_brake = params.brake.max_brake_force
        # The controller's copy of the map may carry an estimated extra deceleration while
        # moving (more rolling resistance or drag than vehicle.yaml says, a grade): m/s^2,
        # full from offset_speed (m/s) up, fading linearly to none at rest; both set by the
        # controller (config/controller.yaml, accel_offset_*). The vehicle model's own map
        # keeps offset 0.
        self.offset = 0.0
        self.offset_speed = 1.0

    # -- forces ---------------------------------------------------------------------------------
    def max_drive_force(self, speed: float) -> float:
        """N at full throttle: constant force, then constant power."""
        v = max(speed, 0.0)
        return self._f_drive if v * self._f_drive <= self._p_drive else self._p_drive / v

    def drive_force(self, throttle: float, speed: float) -> float:
        return min(max(throttle, 0.0), 1.0) * self.max_drive_force(speed)

    def brake_force(self, brake: float) -> float:
        return min(max(brake, 0.0), 1.0) * self._f_brake

    def rolling_force(self) -> float:
        return self._rolling

    def aero_force(self, speed: float) -> float:
        return self._aero_k * speed * abs(speed)

    def resistance(self, speed: float) -> float:
        """Rolling + aerodynamic resistance while moving forward, N (plus the controller's
        estimated offset, if any)."""
        r = self._rolling + self.aero_force(speed)
        if self.offset:
            r += self._mass * self.offset * min(max(speed, 0.0) / self.offset_speed, 1.0)
        return r

    # -- maps -----------------------------------------------------------------------------------
    def accel_for_pedals(self, throttle: float, brake: float, speed: float) -> float:
        """Steady-state longitudinal acceleration at ``speed`` (> 0) for the pedals, m/s^2."""
        return (self.drive_force(throttle, speed) - self.brake_force(brake)
                - self.resistance(speed)) / self._mass

    def accel_range(self, speed: float) -> tuple[float, float]:
        """(full brake, full throttle) acceleration at ``speed``, m/s^2."""
        return (self.accel_for_pedals(0.0, 1.0, speed), self.accel_for_pedals(1.0, 0.0, speed))

    def coast_accel(self, speed: float) -> float:
        return self.accel_for_pedals(0.0, 0.0, speed)

    def pedals_for_accel(self, accel: float, speed: float) -> tuple[float, float]:
        """(throttle, brake) giving ``accel`` at ``speed`` in steady state: the exact inverse
        of accel_for_pedals within accel_range(speed), clipped outside it. Never both > 0."""
        force = self._mass * accel + self.resistance(speed)
        if force >= 0.0:
            f_max = self.max_drive_force(speed)
            return (min(force / f_max, 1.0), 0.0)
        return (0.0, min(-force / self._f_brake, 1.0))


def _lag(value: float, target: float, dt: float, tau: float) -> float:
    return value + (target - value) * (1.0 - math.exp(-dt / tau))


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


class VehicleModel:
    """Fixed-step vehicle simulation. ``step(cmd)`` advances one step of ``dt`` seconds."""

    def __init__(self, params: VehicleParams | None = None, state: VehicleState | None = None):
        self.params = params if params is not None else VehicleParams.load()
        self.map = LongitudinalMap(self.params)
        self.dt = self.params.integration.dt
        ch = self.params.chassis
        self._m, self._iz = ch.mass, ch.yaw_inertia
        self._lf, self._lr, self._L = ch.lf, ch.lr, ch.wheelbase
        self._cf, self._cr = ch.cornering_stiffness_front, ch.cornering_stiffness_rear
        self._fyf_max = ch.tyre_friction * ch.mass * ch.gravity * ch.lr / ch.wheelbase
        self._fyr_max = ch.tyre_friction * ch.mass * ch.gravity * ch.lf / ch.wheelbase
        ig = self.params.integration
        self._v_lo, self._v_hi = ig.blend_speed_low, ig.blend_speed_high
        self._tau_k = ig.kinematic_relax_time
        self._v_stand = ig.standstill_speed
        self._state = state if state is not None else VehicleState()
        self._steps = 0
        self._t0 = self._state.t

    # -- state ----------------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        return self._state

    @property
    def t(self) -> float:
        return self._state.t

    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, vx: float = 0.0,
              steering_angle: float = 0.0, t: float = 0.0, settle: bool = True) -> VehicleState:
        """Place the car. With ``settle``, a moving car starts with v_y and r of steady
        kinematic cornering at that steering angle and with the actuators holding the speed
        (throttle at the steady-state value), so it does not start with a transient."""
        throttle = brake = 0.0
        vy = r = 0.0
        if vx > 0.0 and settle:
            throttle, brake = self.map.pedals_for_accel(0.0, vx)
            r = vx * math.tan(steering_angle) / self._L
            vy = self._lr * r
        self._state = VehicleState(
            t=t, x=x, y=y, yaw=yaw, vx=vx, vy=vy, yaw_rate=r, steering_angle=steering_angle,
            throttle=throttle, brake=brake, drive_force=self.map.drive_force(throttle, vx),
            brake_force=self.map.brake_force(brake), standstill=vx <= self._v_stand)
        self._steps = 0
        self._t0 = t
        return self._state

    # -- dynamics -------------------------------------------------------------------------------
    def _derivs(self, vx: float, vy: float, r: float, yaw: float, delta: float, ddelta: float,
                f_drive_thr: float, f_brake: float) -> tuple[float, ...]:
        """(dx, dy, dyaw, dvx, dvy, dr, a_x, a_y) for a moving car."""
        m = self._m
        f_long = (self.map.drive_force(f_drive_thr, vx) - f_brake - self.map.resistance(vx))
        lam = _clip((vx - self._v_lo) / (self._v_hi - self._v_lo), 0.0, 1.0)
        dvx = dvy = dr = 0.0
        if lam > 0.0:
            vxd = max(vx, self._v_lo)
            alpha_f = math.atan2(vy + self._lf * r, vxd) - delta
            alpha_r = math.atan2(vy - self._lr * r, vxd)
            fyf = _clip(-self._cf * alpha_f, -self._fyf_max, self._fyf_max)
            fyr = _clip(-self._cr * alpha_r, -self._fyr_max, self._fyr_max)
            cd, sd = math.cos(delta), math.sin(delta)
            ax_d = (f_long - fyf * sd) / m
            ay_d = (fyf * cd + fyr) / m
            dvx += lam * (ax_d + r * vy)
            dvy += lam * (ay_d - r * vx)
            dr += lam * (self._lf * fyf * cd - self._lr * fyr) / self._iz
        if lam < 1.0:
            dvx_k = f_long / m
            tn = math.tan(delta)
            dr_exact = (dvx_k * tn + vx * (1.0 + tn * tn) * ddelta) / self._L
            r_k = vx * tn / self._L
            vy_k = self._lr * r_k
            k = 1.0 - lam
            dvx += k * dvx_k
            dr += k * (dr_exact + (r_k - r) / self._tau_k)
            dvy += k * (self._lr * dr_exact + (vy_k - vy) / self._tau_k)
        cy, sy = math.cos(yaw), math.sin(yaw)
        return (vx * cy - vy * sy, vx * sy + vy * cy, r, dvx, dvy, dr,
                dvx - r * vy, dvy + r * vx)

    def step(self, cmd: ActuatorCommand) -> VehicleState:
        s = self._state
        p, dt = self.params, self.dt
        # actuators (exact first-order lags; steering also rate-limited and clipped)
        delta0 = s.steering_angle
        if cmd.steer_enable and math.isfinite(cmd.steering_angle):
            target = _clip(cmd.steering_angle, -p.steering.max_angle, p.steering.max_angle)
            d = (target - delta0) * (1.0 - math.exp(-dt / p.steering.time_constant))
            lim = p.steering.max_rate * dt
            delta1 = delta0 + _clip(d, -lim, lim)
        else:
            delta1 = delta0
        ddelta = (delta1 - delta0) / dt
        thr_cmd = _clip(cmd.throttle, 0.0, 1.0) if math.isfinite(cmd.throttle) else 0.0
        brk_cmd = _clip(cmd.brake, 0.0, 1.0) if math.isfinite(cmd.brake) else 0.0
        thr = _lag(s.throttle, thr_cmd, dt, p.powertrain.time_constant)
        brk = _lag(s.brake, brk_cmd, dt, p.brake.time_constant)
        f_brake = self.map.brake_force(brk)
        t1 = self._t0 + (self._steps + 1) * dt

        moving = s.vx > self._v_stand or (
            self.map.drive_force(thr, 0.0) > f_brake + self.map.rolling_force())
        if not moving:
            new = replace(s, t=t1, vx=0.0, vy=0.0, yaw_rate=0.0, steering_angle=delta1,
                          steering_rate=ddelta, throttle=thr, brake=brk,
                          drive_force=self.map.drive_force(thr, 0.0), brake_force=f_brake,
                          a_x=0.0, a_y=0.0, j_x=(0.0 - s.a_x) / dt, j_y=(0.0 - s.a_y) / dt,
                          standstill=True)
        else:
            y0 = (s.x, s.y, s.yaw, s.vx, s.vy, s.yaw_rate)

            def f(yv: tuple[float, ...], frac: float) -> tuple[float, ...]:
                return self._derivs(yv[3], yv[4], yv[5], yv[2], delta0 + frac * (delta1 - delta0),
                                    ddelta, thr, f_brake)[:6]

            k1 = f(y0, 0.0)
            k2 = f(tuple(a + 0.5 * dt * b for a, b in zip(y0, k1)), 0.5)
            k3 = f(tuple(a + 0.5 * dt * b for a, b in zip(y0, k2)), 0.5)
            k4 = f(tuple(a + dt * b for a, b in zip(y0, k3)), 1.0)
            y1 = [a + dt / 6.0 * (b + 2.0 * c + 2.0 * d + e)
                  for a, b, c, d, e in zip(y0, k1, k2, k3, k4)]
            stopped = y1[3] <= 0.0
            if stopped:      # Coulomb forces stop the car; they do not reverse it
                y1[3] = y1[4] = y1[5] = 0.0
                ax = ay = 0.0
            else:
                _, _, _, _, _, _, ax, ay = self._derivs(y1[3], y1[4], y1[5], y1[2], delta1,
                                                        ddelta, thr, f_brake)
            new = VehicleState(
                t=t1, x=y1[0], y=y1[1], yaw=y1[2], vx=y1[3], vy=y1[4], yaw_rate=y1[5],
                steering_angle=delta1, steering_rate=ddelta, throttle=thr, brake=brk,
                drive_force=self.map.drive_force(thr, y1[3]), brake_force=f_brake,
                a_x=ax, a_y=ay, j_x=(ax - s.a_x) / dt, j_y=(ay - s.a_y) / dt,
                standstill=stopped)
        self._steps += 1
        self._state = new
        return new

    def run(self, cmd: ActuatorCommand, duration: float) -> VehicleState:
        """Hold ``cmd`` for ``duration`` seconds (rounded to whole steps)."""
        for _ in range(int(round(duration / self.dt))):
            self.step(cmd)
        return self._state
