"""Safety layer between the controller and the CAN command frames.

Pure logic with explicit time inputs (no clock inside), in the spirit of panda's safety
hooks: every rule is a small, separately tested check. Input: the controller's command
(road-wheel steering angle in rad, throttle and brake 0..1, optionally the acceleration it
expects), the vehicle feedback and ``now``. Output: the command to encode (SafetyOutput),
the state, the reason for the last disengagement or stop, the rules that fired this step,
and cumulative counters.

States: DISENGAGED (no actuation at all, the driver drives), ENGAGED (commands pass, clamped
by the rules), STOPPING (the controller went silent: MDPS released, controlled deceleration
ramp within the OPM's deceleration and jerk, brake held at standstill; latched until
engage() or a disengage condition).

Rules:
 1. Road-wheel angle within +-max_road_wheel_angle (clamped; at the limit is allowed).
 2. Angle rate limit by speed, windup / unwind tables (clamped against the last output).
 3. Throttle and brake never both requested: brake wins, throttle is zeroed.
 4. Acceleration request, and the acceleration the pedals imply at the current speed (via the
    vehicle's pedal map), within [a_x_min - margin, a_x_max + margin] of the active OPM. The
    offending pedal is reduced, never the other one raised. A change of OPM while engaged
    takes effect at once where it loosens and opm_change_hold_s later where it tightens
    (the more lenient of the two in between): the plan in force was made under the old
    OPM, and the planner's transition to the new one starts from the car's state.
 5. No actuation unless engaged.
 6. Stale or missing command (> command_timeout) -> STOPPING.
 7. Driver override (column torque or MDPS flag, brake pedal, accelerator pedal), MDPS fault,
    brake fault -> DISENGAGED, reason reported.
 8. A run of bad received frames (bad_frame_run_limit) or a timed-out feedback message ->
    DISENGAGED.
 9. A feedback message declared invalid by the integrity window (integrity.py: a second
    sender, a faulty ECU) -> the controlled stop of rule 6 when engaged (STOPPING, reason
    feedback_invalid; it keeps stopping while the message stays invalid); engagement refused.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol, Sequence

from ..opm import OPM
from .config import SafetyConfig
from .records import LongitudinalCommand, SteeringCommand


def rule4_bounds(opm: OPM, margin: float, brake_load_allowance: float) -> tuple[float, float]:
    """Rule 4's (lowest, highest) acceleration, judged on the nominal car's map:
    [(1 + brake_load_allowance) a_x_min - margin, a_x_max + margin] (config/can.yaml). The brake
    side allows for a heavier car than the map's, which the same brake decelerates less."""
    return ((1.0 + brake_load_allowance) * opm.a_x_min - margin, opm.a_x_max + margin)


class PedalMap(Protocol):
    """Steady-state longitudinal map of the vehicle (opm_control.vehicle.LongitudinalMap)."""

    def accel_for_pedals(self, throttle: float, brake: float, speed: float) -> float: ...

    def pedals_for_accel(self, accel: float, speed: float) -> tuple[float, float]: ...


class SafetyState(str, Enum):
    DISENGAGED = "disengaged"
    ENGAGED = "engaged"
    STOPPING = "stopping"

    def __str__(self) -> str:
        return self.value


class Reason(str, Enum):
    NONE = "none"
    USER = "user"                                  # disengage() called
    DRIVER_STEERING = "driver_steering_override"
    DRIVER_BRAKE = "driver_brake"
    DRIVER_THROTTLE = "driver_throttle"
    MDPS_FAULT = "mdps_fault"
    BRAKE_FAULT = "brake_fault"
    RX_BAD_FRAMES = "rx_bad_frames"
    RX_INVALID = "feedback_invalid"
    FEEDBACK_TIMEOUT = "feedback_timeout"
    COMMAND_STALE = "command_stale"

    def __str__(self) -> str:
        return self.value


class Violation(str, Enum):
    ANGLE_LIMIT = "angle_limit"
    RATE_LIMIT = "rate_limit"
    BOTH_PEDALS = "both_pedals"
    ACCEL_LIMIT = "accel_limit"
    PEDAL_RANGE = "pedal_range"        # throttle or brake outside 0..1
    NON_FINITE = "non_finite"          # command with NaN/inf: ignored
    NOT_ENGAGED = "not_engaged"        # actuation asked for while not engaged: blocked

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class ControlCommand:
    """The controller's output, as the bridge received it."""
    steering_angle: float              # rad road wheel, positive = left
    throttle: float                    # 0..1
    brake: float                       # 0..1
    timestamp: float                   # s, when it was produced/received (same clock as now)
    accel: float | None = None         # m/s^2 the controller expects, if it says


@dataclass(frozen=True)
class VehicleFeedback:
    """What the safety layer knows of the vehicle (SI), built from decoded CAN frames."""
    speed: float = 0.0                 # m/s
    road_wheel_angle: float = 0.0      # rad
    mdps_active: bool = False
    mdps_fault: bool = False
    driver_torque: float = 0.0         # Nm
    driver_steering_override: bool = False   # the MDPS's flag
    driver_braking: bool = False
    driver_pedal: float = 0.0          # 0..1
    driver_throttle_pressed: bool = False
    brake_fault: bool = False
    standstill: bool | None = None     # the vehicle's own standstill flag, if it sends one
    rx_bad_run: int = 0                # longest current run of bad feedback frames
    rx_timeouts: tuple = ()            # feedback kinds without a fresh frame
    rx_invalid: tuple = ()             # feedback kinds the integrity window declared invalid


@dataclass(frozen=True)
class SafetyOutput:
    steering_angle: float              # rad road wheel, to encode
    steer_enable: bool
    throttle: float                    # 0..1
    brake: float                       # 0..1
    accel: float                       # m/s^2 expected from the pedals
    long_enable: bool
    stop_request: bool
    state: SafetyState
    reason: Reason                     # why not ENGAGED (NONE while engaged)
    violations: frozenset = field(default_factory=frozenset)

    @property
    def actuating(self) -> bool:
        return self.steer_enable or self.long_enable

    def steering_command(self) -> SteeringCommand:
        return SteeringCommand(self.steering_angle, self.steer_enable)

    def longitudinal_command(self) -> LongitudinalCommand:
        return LongitudinalCommand(self.throttle, self.brake, self.accel, self.long_enable,
                                   self.stop_request)


def interp(x: float, xs: Sequence[float], ys: Sequence[float]) -> float:
    """Piecewise-linear, flat outside the table."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, x)
    x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
    return y0 + (y1 - y0) * (x - x0) / (x1 - x0)


def _finite(*values: float | None) -> bool:
    return all(v is None or (isinstance(v, (int, float)) and math.isfinite(v)) for v in values)


class SafetyLayer:
    def __init__(self, config: SafetyConfig, opm: OPM, pedal_map: PedalMap):
        self.cfg = config
        self.opm = opm
        self.map = pedal_map
        self.state = SafetyState.DISENGAGED
        self.reason = Reason.NONE
        self.counters: dict[str, int] = {str(v): 0 for v in Violation}
        self.counters.update({f"disengage.{r}": 0 for r in Reason if r is not Reason.NONE})
        self.counters.update(stops=0, engagements=0, steps=0)
        self.counters.update({f"stop.{r}": 0 for r in (Reason.COMMAND_STALE, Reason.RX_INVALID)})
        self._cmd: ControlCommand | None = None     # last valid command
        self._last_angle = 0.0
        self._last_accel = 0.0
        self._last_t: float | None = None
        self._stop_t0 = 0.0
        self._stop_a0 = 0.0
        self.opm_pending: OPM | None = None         # a tighter OPM, in force from _opm_due
        self._opm_due = 0.0

    # -- configuration ---------------------------------------------------------------------------
    def set_opm(self, opm: OPM, now: float | None = None) -> None:
        """The OPM of rule 4 (rule 4's note). Disengaged, or with ``now`` None: at once.
        Engaged or stopping: the more lenient of the OPM in force and ``opm`` now, and
        ``opm`` itself opm_change_hold_s after ``now`` (a later change restarts the hold)."""
        opm.validate()
        if now is None or self.state is SafetyState.DISENGAGED:
            self.opm, self.opm_pending = opm, None
            return
        lenient = self.opm.lenient(opm)
        self.opm = lenient
        self.opm_pending = None if lenient == opm else opm
        self._opm_due = now + self.cfg.opm_change_hold_s

    def _opm_hold_over(self, now: float) -> None:
        if self.opm_pending is not None and (now >= self._opm_due
                                             or self.state is SafetyState.DISENGAGED):
            self.opm, self.opm_pending = self.opm_pending, None

    @property
    def accel_bounds(self) -> tuple[float, float]:
        return rule4_bounds(self.opm, self.cfg.accel_margin_mps2, self.cfg.brake_load_allowance)

    @property
    def stop_target(self) -> tuple[float, float]:
        """(deceleration target < 0, jerk limit > 0) of the controlled stop."""
        return (max(self.opm.a_x_min, self.cfg.stop.max_decel_mps2),
                min(self.opm.j_x_max, self.cfg.stop.max_jerk_mps3))

    # -- engagement ------------------------------------------------------------------------------
    def fault_reason(self, fb: VehicleFeedback) -> Reason:
        """The first disengage condition that holds, or NONE (rules 7 and 8)."""
        c = self.cfg
        if fb.rx_invalid:          # first: the other fields may come from the bad sender
            return Reason.RX_INVALID
        if fb.mdps_fault:
            return Reason.MDPS_FAULT
        if fb.brake_fault:
            return Reason.BRAKE_FAULT
        if fb.rx_bad_run >= c.bad_frame_run_limit:
            return Reason.RX_BAD_FRAMES
        if fb.rx_timeouts:
            return Reason.FEEDBACK_TIMEOUT
        if fb.driver_steering_override or abs(fb.driver_torque) > c.driver_torque_override_nm:
            return Reason.DRIVER_STEERING
        if fb.driver_braking:
            return Reason.DRIVER_BRAKE
        if fb.driver_throttle_pressed or fb.driver_pedal > c.driver_pedal_override:
            return Reason.DRIVER_THROTTLE
        return Reason.NONE

    def register(self, cmd: ControlCommand) -> bool:
        """Take a controller command as the latest (step() does this too). A command with a
        non-finite value is ignored (False); an older one than the latest is dropped."""
        if not _finite(cmd.steering_angle, cmd.throttle, cmd.brake, cmd.accel, cmd.timestamp):
            return False
        if self._cmd is None or cmd.timestamp >= self._cmd.timestamp:
            self._cmd = cmd
        return True

    def stopped(self, fb: VehicleFeedback) -> bool:
        """At standstill: the vehicle's flag when it sends one (the hold brake must not bite
        while the car still rolls), else the speed below standstill_speed_mps."""
        if fb.standstill is not None:
            return fb.standstill
        return fb.speed < self.cfg.standstill_speed_mps

    def _stale(self, now: float) -> bool:
        return self._cmd is None or now - self._cmd.timestamp > self.cfg.command_timeout_s

    def engage(self, fb: VehicleFeedback, now: float) -> tuple[bool, Reason]:
        """Engage if no disengage condition holds and a fresh command is there; else
        (False, the reason)."""
        reason = self.fault_reason(fb)
        if reason is Reason.NONE and self._stale(now):
            reason = Reason.COMMAND_STALE
        if reason is not Reason.NONE:
            return False, reason
        self.state = SafetyState.ENGAGED
        self.reason = Reason.NONE
        self._last_angle = fb.road_wheel_angle
        self._last_accel = 0.0
        self._last_t = now
        self.counters["engagements"] += 1
        return True, Reason.NONE

    def disengage(self, reason: Reason = Reason.USER) -> None:
        if self.state is not SafetyState.DISENGAGED:
            self.counters[f"disengage.{reason}"] += 1
        self.state = SafetyState.DISENGAGED
        self.reason = reason

    # -- the step ----------------------------------------------------------------------------------
    def step(self, cmd: ControlCommand | None, fb: VehicleFeedback, now: float) -> SafetyOutput:
        self.counters["steps"] += 1
        violations: set[Violation] = set()
        if cmd is not None and not self.register(cmd):
            violations.add(Violation.NON_FINITE)

        if self.state is not SafetyState.DISENGAGED:
            reason = self.fault_reason(fb)
            if reason is Reason.RX_INVALID:
                if self.state is SafetyState.ENGAGED:      # rule 9: the controlled stop
                    self._start_stop(now, reason)
            elif reason is not Reason.NONE:
                self.disengage(reason)
        self._opm_hold_over(now)
        if self.state is SafetyState.ENGAGED and self._stale(now):
            self._start_stop(now, Reason.COMMAND_STALE)

        if self.state is SafetyState.ENGAGED:
            out = self._engaged(self._cmd, fb, now, violations)   # type: ignore[arg-type]
        elif self.state is SafetyState.STOPPING:
            out = self._stopping(fb, now, violations)
        else:
            if cmd is not None and Violation.NON_FINITE not in violations and (
                    cmd.throttle > self.cfg.pedal_epsilon or cmd.brake > self.cfg.pedal_epsilon):
                violations.add(Violation.NOT_ENGAGED)
            out = SafetyOutput(fb.road_wheel_angle, False, 0.0, 0.0, 0.0, False, False,
                               self.state, self.reason, frozenset(violations))
        for v in violations:
            self.counters[str(v)] += 1
        self._last_t = now
        return out

    def _start_stop(self, now: float, reason: Reason) -> None:
        self.state = SafetyState.STOPPING
        self.reason = reason
        self.counters["stops"] += 1
        self.counters[f"stop.{reason}"] += 1
        self._stop_t0 = now
        self._stop_a0 = self._last_accel

    def _engaged(self, cmd: ControlCommand, fb: VehicleFeedback, now: float,
                 violations: set[Violation]) -> SafetyOutput:
        c = self.cfg
        # rule 1: angle limit
        target = cmd.steering_angle
        lim = c.max_road_wheel_angle_rad
        if abs(target) > lim:
            violations.add(Violation.ANGLE_LIMIT)
            target = math.copysign(lim, target)
        # rule 2: rate limit against the last output
        last = self._last_angle
        dt = 0.0 if self._last_t is None else min(max(now - self._last_t, 0.0), c.max_step_dt_s)
        windup = last * target >= 0.0 and abs(target) > abs(last)
        rl = c.rate_limit
        rate = interp(fb.speed, rl.speed_mps, rl.windup_rad_s if windup else rl.unwind_rad_s)
        max_delta = rate * dt
        delta = target - last
        if abs(delta) > max_delta * (1.0 + 1e-9) + 1e-12:
            violations.add(Violation.RATE_LIMIT)
            delta = math.copysign(max_delta, delta)
        angle = last + delta
        # pedals in range
        throttle, brake = cmd.throttle, cmd.brake
        if not (0.0 <= throttle <= 1.0 and 0.0 <= brake <= 1.0):
            violations.add(Violation.PEDAL_RANGE)
            throttle, brake = min(max(throttle, 0.0), 1.0), min(max(brake, 0.0), 1.0)
        # rule 3: never both pedals
        if throttle > c.pedal_epsilon and brake > c.pedal_epsilon:
            violations.add(Violation.BOTH_PEDALS)
            throttle = 0.0
        # rule 4: acceleration within the OPM plus margin
        lo, hi = self.accel_bounds
        v = max(fb.speed, 0.0)
        implied = self.map.accel_for_pedals(throttle, brake, v)
        if implied > hi + 1e-9 and throttle > 0.0:
            violations.add(Violation.ACCEL_LIMIT)
            throttle = min(throttle, self.map.pedals_for_accel(hi, v)[0])
        elif implied < lo - 1e-9 and brake > 0.0 and v >= c.standstill_speed_mps:
            violations.add(Violation.ACCEL_LIMIT)
            brake = min(brake, self.map.pedals_for_accel(lo, v)[1])
        if cmd.accel is not None:
            accel = cmd.accel
            if not lo <= accel <= hi:
                violations.add(Violation.ACCEL_LIMIT)
                accel = min(max(accel, lo), hi)
        else:
            accel = min(max(self.map.accel_for_pedals(throttle, brake, v), lo), hi)
        self._last_angle = angle
        self._last_accel = accel
        return SafetyOutput(angle, True, throttle, brake, accel, True, False, self.state,
                            Reason.NONE, frozenset(violations))

    def _stopping(self, fb: VehicleFeedback, now: float,
                  violations: set[Violation]) -> SafetyOutput:
        c = self.cfg
        a_target, jerk = self.stop_target
        elapsed = max(now - self._stop_t0, 0.0)
        a0 = self._stop_a0
        accel = a0 + max(min(a_target - a0, jerk * elapsed), -jerk * elapsed)
        v = max(fb.speed, 0.0)
        if self.stopped(fb):
            throttle, brake, accel = 0.0, c.stop.hold_brake, min(accel, 0.0)
        else:
            throttle, brake = self.map.pedals_for_accel(accel, v)
        self._last_accel = accel
        self._last_angle = fb.road_wheel_angle
        return SafetyOutput(fb.road_wheel_angle, False, throttle, brake, accel, True, True,
                            self.state, self.reason, frozenset(violations))
