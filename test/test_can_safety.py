"""Safety layer, one rule at a time, in the style of panda's safety tests: a value at the limit
passes untouched, just past it is clamped (or blocked) and the violation is reported."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from opm_control.can import (ControlCommand, Reason, SafetyLayer, SafetyState, VehicleFeedback,
                             Violation, load_can_config)
from opm_control.can.safety import interp
from opm_control.opm import OPM, preset
from opm_control.vehicle import LongitudinalMap, VehicleParams

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
CFG = load_can_config(CONFIG_DIR / "can.yaml").safety
PMAP = LongitudinalMap(VehicleParams.load(CONFIG_DIR / "vehicle.yaml"))
OPM_N = preset("normal")
DT = 0.01
LIMIT = CFG.max_road_wheel_angle_rad
EPS = 1e-4


def fb(**kw) -> VehicleFeedback:
    base = dict(speed=10.0, road_wheel_angle=0.0, mdps_active=True)
    base.update(kw)
    return VehicleFeedback(**base)


def cmd(t, steer=0.0, throttle=0.0, brake=0.0, accel=None) -> ControlCommand:
    return ControlCommand(steer, throttle, brake, t, accel)


def engaged(opm: OPM = OPM_N, feedback: VehicleFeedback | None = None,
            first: ControlCommand | None = None) -> SafetyLayer:
    s = SafetyLayer(CFG, opm, PMAP)
    s.register(first or cmd(0.0))
    ok, reason = s.engage(feedback or fb(), 0.0)
    assert ok, reason
    return s


def windup_rate(v):
    return interp(v, CFG.rate_limit.speed_mps, CFG.rate_limit.windup_rad_s)


def unwind_rate(v):
    return interp(v, CFG.rate_limit.speed_mps, CFG.rate_limit.unwind_rad_s)


# -- rule 1: road-wheel angle limit ---------------------------------------------------------------
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_angle_at_limit_is_allowed(sign):
    f = fb(road_wheel_angle=sign * (LIMIT - EPS))
    s = engaged(feedback=f)
    out = s.step(cmd(DT, sign * LIMIT), f, DT)
    assert out.steering_angle == pytest.approx(sign * LIMIT) and out.steer_enable
    assert Violation.ANGLE_LIMIT not in out.violations


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("past", [1e-4, math.radians(1.0), math.radians(60.0)])
def test_angle_past_limit_is_clamped(sign, past):
    f = fb(road_wheel_angle=sign * (LIMIT - EPS))
    s = engaged(feedback=f)
    out = s.step(cmd(DT, sign * (LIMIT + past)), f, DT)
    assert out.steering_angle == pytest.approx(sign * LIMIT)
    assert Violation.ANGLE_LIMIT in out.violations
    assert s.counters["angle_limit"] == 1


@settings(max_examples=60, deadline=None)
@given(angle=st.floats(-10.0, 10.0), speed=st.floats(0.0, 40.0))
def test_output_angle_never_exceeds_the_limit(angle, speed):
    f = fb(speed=speed, road_wheel_angle=math.copysign(LIMIT, angle))
    s = engaged(feedback=f)
    for k in range(1, 4):
        out = s.step(cmd(k * DT, angle), f, k * DT)
        assert abs(out.steering_angle) <= LIMIT + 1e-12


# -- rule 2: steering rate limit ------------------------------------------------------------------
@pytest.mark.parametrize("speed", [0.0, 5.0, 10.0, 15.0, 30.0, 50.0])
def test_rate_at_limit_is_allowed_and_past_it_clamped(speed):
    f = fb(speed=speed)
    step = windup_rate(speed) * DT
    s = engaged(feedback=f)
    out = s.step(cmd(DT, step), f, DT)                       # exactly at the limit
    assert out.steering_angle == pytest.approx(step)
    assert Violation.RATE_LIMIT not in out.violations
    out = s.step(cmd(2 * DT, 2 * step + 1e-5), f, 2 * DT)    # just past it
    assert out.steering_angle == pytest.approx(2 * step)
    assert Violation.RATE_LIMIT in out.violations


def test_unwind_may_be_faster_than_windup():
    speed = 15.0
    assert unwind_rate(speed) > windup_rate(speed)
    start = math.radians(10.0)
    f = fb(speed=speed, road_wheel_angle=start)
    s = engaged(feedback=f)
    out = s.step(cmd(DT, 0.0), f, DT)                         # towards straight ahead
    assert out.steering_angle == pytest.approx(start - unwind_rate(speed) * DT)
    s = engaged(feedback=f)
    out = s.step(cmd(DT, LIMIT), f, DT)                        # away from straight ahead
    assert out.steering_angle == pytest.approx(start + windup_rate(speed) * DT)


def test_rate_limit_interpolates_between_speeds():
    bp, up = CFG.rate_limit.speed_mps, CFG.rate_limit.windup_rad_s
    mid = 0.5 * (bp[1] + bp[2])
    assert windup_rate(mid) == pytest.approx(0.5 * (up[1] + up[2]))


def test_a_late_step_does_not_grant_a_big_jump():
    f = fb(speed=10.0)
    s = engaged(feedback=f)
    out = s.step(cmd(0.05, LIMIT), f, 0.05)     # steps late but the command is fresh
    assert out.steering_angle == pytest.approx(windup_rate(10.0) * CFG.max_step_dt_s)


def test_rate_limit_starts_from_the_measured_angle_at_engagement():
    f = fb(speed=10.0, road_wheel_angle=math.radians(5.0))
    s = engaged(feedback=f)
    out = s.step(cmd(DT, 0.0), f, DT)
    assert out.steering_angle == pytest.approx(math.radians(5.0) - unwind_rate(10.0) * DT)


# -- rule 3: never both pedals ------------------------------------------------------------------
def test_both_pedals_brake_wins():
    s = engaged()
    out = s.step(cmd(DT, throttle=0.3, brake=0.2), fb(), DT)
    assert out.throttle == 0.0 and out.brake == pytest.approx(0.2)
    assert Violation.BOTH_PEDALS in out.violations and s.counters["both_pedals"] == 1


def test_pedal_within_epsilon_is_not_both():
    s = engaged()
    out = s.step(cmd(DT, throttle=0.3, brake=CFG.pedal_epsilon), fb(), DT)
    assert out.throttle == pytest.approx(0.3) and Violation.BOTH_PEDALS not in out.violations


@settings(max_examples=80, deadline=None)
@given(thr=st.floats(-1.0, 2.0), brk=st.floats(-1.0, 2.0), v=st.floats(0.0, 40.0))
def test_output_never_has_both_pedals_and_stays_in_range(thr, brk, v):
    s = engaged(feedback=fb(speed=v))
    out = s.step(cmd(DT, throttle=thr, brake=brk), fb(speed=v), DT)
    assert 0.0 <= out.throttle <= 1.0 and 0.0 <= out.brake <= 1.0
    assert not (out.throttle > CFG.pedal_epsilon and out.brake > CFG.pedal_epsilon)


def test_pedal_out_of_range_is_clipped():
    s = engaged(opm=preset("extremely_aggressive"), feedback=fb(speed=25.0))
    out = s.step(cmd(DT, throttle=1.5), fb(speed=25.0), DT)
    assert out.throttle <= 1.0 and Violation.PEDAL_RANGE in out.violations


# -- rule 4: acceleration within the OPM plus margin ----------------------------------------------
@pytest.mark.parametrize("name", ["cautious", "normal", "aggressive"])
@pytest.mark.parametrize("speed", [2.0, 10.0, 25.0])
def test_throttle_implying_more_than_opm_plus_margin_is_reduced(name, speed):
    opm = preset(name)
    hi = opm.a_x_max + CFG.accel_margin_mps2
    f = fb(speed=speed)
    at = PMAP.pedals_for_accel(hi - 1e-6, speed)[0]
    s = engaged(opm, f)
    out = s.step(cmd(DT, throttle=at), f, DT)
    assert out.throttle == pytest.approx(at) and Violation.ACCEL_LIMIT not in out.violations
    out = s.step(cmd(2 * DT, throttle=min(at + 0.05, 1.0)), f, 2 * DT)
    if PMAP.accel_for_pedals(min(at + 0.05, 1.0), 0.0, speed) > hi:
        assert Violation.ACCEL_LIMIT in out.violations
        assert PMAP.accel_for_pedals(out.throttle, out.brake, speed) == pytest.approx(hi, abs=1e-6)


@pytest.mark.parametrize("name", ["cautious", "normal", "aggressive"])
def test_brake_implying_more_than_opm_decel_plus_margin_is_reduced(name):
    opm = preset(name)
    lo = (1.0 + CFG.brake_load_allowance) * opm.a_x_min - CFG.accel_margin_mps2
    f = fb(speed=15.0)
    at = PMAP.pedals_for_accel(lo + 1e-6, 15.0)[1]
    s = engaged(opm, f)
    out = s.step(cmd(DT, brake=at), f, DT)
    assert out.brake == pytest.approx(at) and Violation.ACCEL_LIMIT not in out.violations
    out = s.step(cmd(2 * DT, brake=1.0), f, 2 * DT)
    assert Violation.ACCEL_LIMIT in out.violations and out.throttle == 0.0
    assert PMAP.accel_for_pedals(0.0, out.brake, 15.0) == pytest.approx(lo, abs=1e-6)


@pytest.mark.parametrize("name", ["normal", "aggressive", "extremely_aggressive"])
def test_the_brake_a_car_20_percent_heavier_needs_passes(name):
    """Rule 4 judges the pedals on vehicle.yaml's map: a car 20 % heavier than it (load)
    needs 1.2 times the map's deceleration from the brake to brake at a_x_min; the layer
    lets it through (it withheld it with the margin alone, and the car stopped past its end),
    while a full brake is still reduced."""
    opm = preset(name)
    need = 1.2 * opm.a_x_min - 0.2 * PMAP.accel_for_pedals(0.0, 0.0, 15.0)
    brk = PMAP.pedals_for_accel(need, 15.0)[1]
    assert PMAP.accel_for_pedals(0.0, brk, 15.0) < opm.a_x_min - CFG.accel_margin_mps2
    s = engaged(opm, fb(speed=15.0))
    out = s.step(cmd(DT, brake=brk), fb(speed=15.0), DT)
    assert out.brake == pytest.approx(brk) and Violation.ACCEL_LIMIT not in out.violations
    out = s.step(cmd(2 * DT, brake=1.0), fb(speed=15.0), 2 * DT)
    assert Violation.ACCEL_LIMIT in out.violations and out.brake < 1.0


def test_the_controllers_copy_of_rule_4_is_the_layers():
    """config/controller.yaml mirrors can.yaml's rule 4 so that its commands stay inside."""
    from opm_control.control.config import ControllerConfig
    c = ControllerConfig.load()
    assert c.safety_accel_margin == CFG.accel_margin_mps2
    assert c.safety_brake_load_allowance == CFG.brake_load_allowance
    assert c.safety_standstill_speed == CFG.standstill_speed_mps
    assert c.safety_opm_hold == CFG.opm_change_hold_s


def test_accel_request_is_clipped_to_opm_plus_margin():
    s = engaged()
    lo = (1.0 + CFG.brake_load_allowance) * OPM_N.a_x_min - CFG.accel_margin_mps2
    hi = OPM_N.a_x_max + CFG.accel_margin_mps2
    out = s.step(cmd(DT, accel=hi), fb(), DT)
    assert out.accel == pytest.approx(hi) and Violation.ACCEL_LIMIT not in out.violations
    out = s.step(cmd(2 * DT, accel=hi + 0.01), fb(), 2 * DT)
    assert out.accel == pytest.approx(hi) and Violation.ACCEL_LIMIT in out.violations
    out = s.step(cmd(3 * DT, accel=lo - 0.01), fb(), 3 * DT)
    assert out.accel == pytest.approx(lo)


def test_changing_the_opm_changes_the_bounds():
    s = engaged(preset("aggressive"))
    thr = PMAP.pedals_for_accel(2.0, 10.0)[0]
    assert Violation.ACCEL_LIMIT not in s.step(cmd(DT, throttle=thr), fb(), DT).violations
    s.set_opm(preset("cautious"))
    out = s.step(cmd(2 * DT, throttle=thr), fb(), 2 * DT)
    assert Violation.ACCEL_LIMIT in out.violations
    assert PMAP.accel_for_pedals(out.throttle, 0.0, 10.0) == pytest.approx(
        preset("cautious").a_x_max + CFG.accel_margin_mps2, abs=1e-6)


def test_a_tighter_opm_while_engaged_takes_over_after_the_hold():
    """The plan in force was made under the old OPM, and the planner's transition to the
    new one starts from the car's state: the more lenient of the two, then the new one."""
    s = engaged(preset("aggressive"))
    brk = PMAP.pedals_for_accel(-2.4, 10.0)[1]          # the aggressive plan's braking
    s.set_opm(preset("cautious"), DT)
    assert s.opm == preset("aggressive") and s.opm_pending == preset("cautious")
    hold = CFG.opm_change_hold_s
    t = DT
    while t < DT + hold - 2 * DT:
        t += DT
        out = s.step(cmd(t, brake=brk), fb(), t)
        assert Violation.ACCEL_LIMIT not in out.violations, t
    t = DT + hold + DT
    out = s.step(cmd(t, brake=brk), fb(), t)
    assert Violation.ACCEL_LIMIT in out.violations
    assert s.opm == preset("cautious") and s.opm_pending is None
    assert PMAP.accel_for_pedals(0.0, out.brake, 10.0) == pytest.approx(
        (1.0 + CFG.brake_load_allowance) * preset("cautious").a_x_min
        - CFG.accel_margin_mps2, abs=1e-6)


def test_a_looser_opm_applies_at_once_and_a_change_back_ends_the_hold():
    s = engaged(preset("cautious"))
    s.set_opm(preset("aggressive"), DT)
    assert s.opm == preset("aggressive") and s.opm_pending is None
    s.set_opm(preset("cautious"), 2 * DT)                  # and back, within the hold
    assert s.opm == preset("aggressive") and s.opm_pending == preset("cautious")
    s.set_opm(preset("aggressive"), 3 * DT)                # back again: nothing pending
    assert s.opm == preset("aggressive") and s.opm_pending is None


def test_disengaged_a_new_opm_applies_at_once_and_disengaging_ends_a_hold():
    s = SafetyLayer(CFG, preset("aggressive"), PMAP)
    s.set_opm(preset("cautious"), 0.0)
    assert s.opm == preset("cautious") and s.opm_pending is None
    s = engaged(preset("aggressive"))
    s.set_opm(preset("cautious"), DT)
    s.disengage(Reason.USER)
    s.step(None, fb(), 2 * DT)
    assert s.opm == preset("cautious") and s.opm_pending is None


def test_holding_the_brake_at_standstill_is_not_limited():
    f = fb(speed=0.0)
    s = engaged(feedback=f)
    out = s.step(cmd(DT, brake=1.0), f, DT)
    assert out.brake == 1.0 and Violation.ACCEL_LIMIT not in out.violations


# -- rule 5: no actuation unless engaged -----------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(steer=st.floats(-1.0, 1.0), thr=st.floats(0.0, 1.0), brk=st.floats(0.0, 1.0),
       angle=st.floats(-0.5, 0.5))
def test_not_engaged_never_actuates(steer, thr, brk, angle):
    s = SafetyLayer(CFG, OPM_N, PMAP)
    f = fb(road_wheel_angle=angle)
    out = s.step(cmd(0.0, steer, thr, brk), f, 0.0)
    assert out.state is SafetyState.DISENGAGED
    assert not out.steer_enable and not out.long_enable and not out.stop_request
    assert out.throttle == 0.0 and out.brake == 0.0 and out.accel == 0.0
    assert out.steering_angle == angle                     # harmless: the measured angle
    assert (Violation.NOT_ENGAGED in out.violations) == (thr > CFG.pedal_epsilon
                                                         or brk > CFG.pedal_epsilon)


def test_user_disengage_stops_actuation():
    s = engaged()
    assert s.step(cmd(DT, 0.01, 0.2), fb(), DT).actuating
    s.disengage()
    out = s.step(cmd(2 * DT, 0.01, 0.2), fb(), 2 * DT)
    assert not out.actuating and out.reason is Reason.USER and s.counters["disengage.user"] == 1


# -- rule 6: stale or missing command -> controlled stop -------------------------------------------
def test_no_command_no_engagement():
    s = SafetyLayer(CFG, OPM_N, PMAP)
    assert s.engage(fb(), 0.0) == (False, Reason.COMMAND_STALE)
    s.register(cmd(0.0))
    assert s.engage(fb(), CFG.command_timeout_s + 0.01) == (False, Reason.COMMAND_STALE)


def test_command_at_timeout_is_fresh_just_past_is_stale():
    s = engaged()
    T = CFG.command_timeout_s
    assert s.step(None, fb(), T).state is SafetyState.ENGAGED
    out = s.step(None, fb(), T + 1e-3)
    assert out.state is SafetyState.STOPPING and out.reason is Reason.COMMAND_STALE
    assert not out.steer_enable and out.long_enable and out.stop_request
    assert s.counters["stops"] == 1


def _run_stop(opm, speed, a_start):
    """Engaged with a command asking for a_start, then silence; returns the outputs."""
    thr, brk = PMAP.pedals_for_accel(a_start, speed)
    s = engaged(opm, fb(speed=speed), cmd(0.0, throttle=thr, brake=brk, accel=a_start))
    s.step(None, fb(speed=speed), DT)
    outs, t = [], DT
    while t < 20.0:
        t += DT
        outs.append((t, s.step(None, fb(speed=speed), t)))
    return s, outs


@pytest.mark.parametrize("name", ["cautious", "normal", "aggressive", "extremely_aggressive"])
@pytest.mark.parametrize("a_start", [0.8, 0.0, -0.5])
def test_stale_command_ramps_to_the_opm_decel_within_jerk(name, a_start):
    opm = preset(name)
    a_target = max(opm.a_x_min, CFG.stop.max_decel_mps2)
    jerk = min(opm.j_x_max, CFG.stop.max_jerk_mps3)
    s, outs = _run_stop(opm, 15.0, a_start)
    stopping = [(t, o) for t, o in outs if o.state is SafetyState.STOPPING]
    assert stopping, "never stopped"
    prev = a_start
    for t, o in stopping:
        assert not o.steer_enable and o.stop_request
        assert o.accel >= a_target - 1e-9                             # never harsher than the OPM
        assert abs(o.accel - prev) <= jerk * DT + 1e-9                # jerk bounded
        assert not (o.throttle > 0 and o.brake > 0)
        prev = o.accel
    assert stopping[-1][1].accel == pytest.approx(a_target)          # and it does decelerate
    t_ramp = abs(a_target - a_start) / jerk
    t0 = stopping[0][0]
    mid = [o.accel for t, o in stopping if t - t0 < t_ramp - 0.05]
    assert mid and all(a > a_target for a in mid)                     # a ramp, not a step


def test_stop_pedals_follow_the_map_and_hold_at_standstill():
    s, outs = _run_stop(OPM_N, 15.0, 0.0)
    last = outs[-1][1]
    assert PMAP.accel_for_pedals(last.throttle, last.brake, 15.0) == pytest.approx(last.accel)
    out = s.step(None, fb(speed=0.0), 30.0)
    assert out.state is SafetyState.STOPPING
    assert out.brake == pytest.approx(CFG.stop.hold_brake) and out.throttle == 0.0


def test_hold_brake_waits_for_the_vehicles_standstill_flag():
    s, outs = _run_stop(OPM_N, 15.0, 0.0)
    a_target = s.stop_target[0]
    rolling = s.step(None, fb(speed=0.05, standstill=False), 30.0)    # slow, but still rolling
    assert rolling.accel == pytest.approx(a_target)
    assert rolling.brake == pytest.approx(PMAP.pedals_for_accel(a_target, 0.05)[1])
    held = s.step(None, fb(speed=0.05, standstill=True), 30.01)
    assert held.brake == pytest.approx(CFG.stop.hold_brake) and held.throttle == 0.0


def test_stop_is_latched_until_engage():
    s = engaged()
    s.step(None, fb(), 0.2)
    assert s.state is SafetyState.STOPPING
    out = s.step(cmd(0.21, 0.0, 0.5), fb(), 0.21)                   # the controller is back
    assert out.state is SafetyState.STOPPING and out.stop_request and not out.steer_enable
    assert s.engage(fb(), 0.22) == (True, Reason.NONE)
    assert s.step(cmd(0.23, 0.0, 0.2), fb(), 0.23).throttle == pytest.approx(0.2)


def test_non_finite_command_is_ignored_and_goes_stale():
    s = engaged()
    out = s.step(cmd(0.05, float("nan"), 0.1), fb(), 0.05)
    assert Violation.NON_FINITE in out.violations and out.state is SafetyState.ENGAGED
    assert out.throttle == 0.0                                        # last valid command
    out = s.step(cmd(0.12, 0.0, float("inf")), fb(), 0.12)
    assert out.state is SafetyState.STOPPING


# -- rule 7: driver override and faults disengage, with the reason --------------------------------
@pytest.mark.parametrize("field, value, reason", [
    ("driver_torque", 1.0, Reason.DRIVER_STEERING),
    ("driver_torque", -1.0, Reason.DRIVER_STEERING),
    ("driver_steering_override", True, Reason.DRIVER_STEERING),
    ("driver_braking", True, Reason.DRIVER_BRAKE),
    ("driver_pedal", 1.0, Reason.DRIVER_THROTTLE),
    ("driver_throttle_pressed", True, Reason.DRIVER_THROTTLE),
    ("mdps_fault", True, Reason.MDPS_FAULT),
    ("brake_fault", True, Reason.BRAKE_FAULT),
])
@pytest.mark.parametrize("while_stopping", [False, True])
def test_override_or_fault_disengages_and_reports(field, value, reason, while_stopping):
    s = engaged()
    t = 0.2 if while_stopping else DT
    s.step(None if while_stopping else cmd(t, 0.01, 0.2), fb(), t)
    assert s.state is (SafetyState.STOPPING if while_stopping else SafetyState.ENGAGED)
    if field == "driver_torque":
        value = math.copysign(CFG.driver_torque_override_nm + 0.01, value)
    out = s.step(cmd(t + DT, 0.01, 0.2), fb(**{field: value}), t + DT)
    assert out.state is SafetyState.DISENGAGED and out.reason is reason
    assert not out.actuating and out.throttle == 0.0 and out.brake == 0.0
    assert s.counters[f"disengage.{reason}"] == 1
    assert s.engage(fb(**{field: value}), t + 2 * DT) == (False, reason)   # and stays out


def test_driver_torque_at_threshold_does_not_disengage():
    s = engaged()
    out = s.step(cmd(DT), fb(driver_torque=CFG.driver_torque_override_nm), DT)
    assert out.state is SafetyState.ENGAGED
    out = s.step(cmd(2 * DT), fb(driver_pedal=CFG.driver_pedal_override), 2 * DT)
    assert out.state is SafetyState.ENGAGED


# -- rule 8: bad frames and timeouts disengage -----------------------------------------------------
def test_bad_frame_run_disengages_at_the_limit():
    s = engaged()
    n = CFG.bad_frame_run_limit
    assert s.step(cmd(DT), fb(rx_bad_run=n - 1), DT).state is SafetyState.ENGAGED
    out = s.step(cmd(2 * DT), fb(rx_bad_run=n), 2 * DT)
    assert out.state is SafetyState.DISENGAGED and out.reason is Reason.RX_BAD_FRAMES


def test_feedback_timeout_disengages():
    s = engaged()
    out = s.step(cmd(DT), fb(rx_timeouts=("wheel_speeds",)), DT)
    assert out.state is SafetyState.DISENGAGED and out.reason is Reason.FEEDBACK_TIMEOUT


def test_reengagement_after_a_clean_period():
    s = engaged()
    s.step(cmd(DT), fb(mdps_fault=True), DT)
    assert s.state is SafetyState.DISENGAGED
    s.register(cmd(2 * DT))
    assert s.engage(fb(), 2 * DT) == (True, Reason.NONE)
    assert s.counters["engagements"] == 2


# -- rule 9: invalid feedback (the integrity window) makes the controlled stop ----------------------
def test_invalid_feedback_makes_the_controlled_stop_not_a_disengagement():
    s = engaged(feedback=fb(speed=10.0))
    out = s.step(cmd(DT, throttle=0.2), fb(speed=10.0, rx_invalid=("wheel_speeds",)), DT)
    assert out.state is SafetyState.STOPPING and out.reason is Reason.RX_INVALID
    assert not out.steer_enable and out.long_enable and out.stop_request
    assert s.counters["stop.feedback_invalid"] == 1 and s.counters["stops"] == 1
    # it goes on while the message stays invalid, with everything else the bad sender may fake
    # (here an MDPS fault and the driver's brake) not taken as a reason to disengage
    t = 2 * DT
    a_target, jerk = s.stop_target
    for _ in range(300):
        out = s.step(cmd(t, throttle=0.2), fb(speed=10.0, rx_invalid=("wheel_speeds", "mdps"),
                                               mdps_fault=True, driver_braking=True), t)
        assert out.state is SafetyState.STOPPING and out.reason is Reason.RX_INVALID
        assert out.accel >= a_target - 1e-9
        t += DT
    assert out.accel == pytest.approx(a_target) and out.brake > 0.0 and out.throttle == 0.0
    # engagement is refused while it is invalid; the stop is latched once it is valid again
    assert s.engage(fb(rx_invalid=("wheel_speeds",)), t) == (False, Reason.RX_INVALID)
    assert s.step(cmd(t), fb(speed=0.0), t).state is SafetyState.STOPPING
    # a real fault after the message is trusted again disengages as usual
    assert s.step(cmd(t + DT), fb(mdps_fault=True), t + DT).reason is Reason.MDPS_FAULT


def test_invalid_feedback_while_disengaged_only_refuses_engagement():
    s = SafetyLayer(CFG, OPM_N, PMAP)
    s.register(cmd(DT))
    out = s.step(cmd(DT), fb(rx_invalid=("imu",)), DT)
    assert out.state is SafetyState.DISENGAGED and not out.actuating
    assert s.engage(fb(rx_invalid=("imu",)), DT) == (False, Reason.RX_INVALID)
    assert s.engage(fb(), DT) == (True, Reason.NONE)
