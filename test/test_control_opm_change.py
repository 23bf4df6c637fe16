"""A change of OPM while driving (Controller.set_opm): the more lenient of the old and the new
OPM is in force until a trajectory received after the change has its transition behind the
car, then the new one. In-process on the closed-loop test's route (60 m, a 90 degree turn of
R 30 m, 60 m), the replan made as the planner node makes it (its start 1.5 s ahead of the car
on the old plan, stitched to it), judged as opm_control/tools/closed_loop.py judges a drive
with a change of preference."""
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import Controller, ControllerConfig, Mode, StateEstimate
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import preset
from opm_control.planning import Route
from opm_control.planning.stitch import choose_start, stitch
from opm_control.planning.velocity import PlannerConfig, VelocityPlanner
from opm_control.tools.closed_loop import write_turn_route
from opm_control.vehicle import VehicleParams

LOOKAHEAD_S = 1.5          # the planner node's replan_lookahead_s (config/params.yaml)
PLAN_LATENCY_S = 0.5       # request to new trajectory
BEHIND_M = 1.0             # the planner node's stitch: the old plan from 1 m behind the car


@lru_cache(maxsize=None)
def route():
    import tempfile
    from pathlib import Path
    path = Path(tempfile.mkdtemp(prefix="opm_change_")) / "turn_177m.csv"
    return Route.from_csv(write_turn_route(path), closed=False)


#: the multi-process stack as far as it matters here: no pedal positions from the car, some
#: command latency, and can_bridge's safety layer (rule 4: after a change, the lenient OPM for
#: can.yaml's opm_change_hold_s, then the newest)
STACK = (("stale_from", -1.0), ("stale_kinds", ("pedals",)), ("extra_delay", 0.03),
         ("safety_margin", 0.3))


#: no rule 4 at all (the controller's own rule-4 mirror off): what the controller does with
#: the change by itself, without can_bridge's limits
LENIENT_LAYER = (("safety_accel_margin", 0.0),)


@lru_cache(maxsize=None)
def drive(old_name, new_name, t_req, options=(), config=LENIENT_LAYER):
    """The drive; returns (SimResult, controller, info)."""
    old, new = preset(old_name), preset(new_name)
    planner = VelocityPlanner(PlannerConfig())
    first = planner.plan(route(), old)
    info = {}

    def request(ctl, state, t):
        ctl.set_opm(new)
        info["t_req"] = t

    def replan(ctl, state, t):
        s_car = ctl.ref.project(state.x, state.y).s
        start = choose_start(first, s_car, LOOKAHEAD_S, v_car=state.speed)
        assert start.stitch, start.reason
        prof = planner.plan(route(), new, v0=start.v, a0=start.a, s0=start.s,
                            fallback_opm=old)
        info["plan"] = stitch(first, prof, start.s, s_car - BEHIND_M)
        info["t_arrival"] = t
        ctl.set_trajectory(info["plan"])

    cfg = ControllerConfig.load().with_(**dict(config))
    ctl = Controller(cfg, VehicleParams.load())
    res = simulate(first, old, SimOptions(events=((t_req, request),
                                                  (t_req + PLAN_LATENCY_S, replan)),
                                          record_full=True, **dict(options)),
                   config=cfg, controller=ctl)
    return res, ctl, info


def segments(res, info, old, new):
    """Per sample the OPM in force, as the closed-loop metric has it: the old until the
    request, the more lenient of both until the car has passed the new plan's last sample
    outside the new OPM (1 %) plus 1 s (or the new plan's arrival plus 1 s), the new after."""
    prof = info["plan"]
    t, ax, ay = prof.t, prof.a_x, prof.a_y
    jx = np.concatenate([[0.0], np.diff(ax) / np.maximum(np.diff(t), 1e-6)])
    jy = np.concatenate([[0.0], np.diff(ay) / np.maximum(np.diff(t), 1e-6)])
    outside = ~(new.accel_inside(ax, ay, 0.01) & new.jerk_inside(jx, jy, 0.01))
    s_last = float(prof.s[np.flatnonzero(outside)[-1]]) if outside.any() else -np.inf
    i_pass = min(int(np.searchsorted(res.s, s_last)), len(res.t) - 1)
    t_new = max(info["t_arrival"], float(res.t[i_pass])) + 1.0
    which = np.where(res.t < info["t_req"], 0, np.where(res.t < t_new, 1, 2))
    out = []
    for k, o in enumerate([old, old.lenient(new), new]):
        sel = which == k
        a_in = o.accel_inside(res.a_x[sel], res.a_y[sel])
        j_in = o.jerk_inside(res.j_x[sel], res.j_y[sel])
        out.append({"samples": int(sel.sum()), "accel_pct": 100 * a_in.mean(),
                    "jerk_pct": 100 * j_in.mean()})
    return out


def test_opm_applies_at_once_at_rest_and_leniently_while_driving():
    cautious, aggressive = preset("cautious"), preset("aggressive")
    ctl = Controller(ControllerConfig.load(), VehicleParams.load())
    ctl.set_opm(aggressive)
    ctl.set_opm(cautious)                  # no trajectory yet: at once
    assert ctl.opm == cautious and ctl.opm_pending is None
    planner = VelocityPlanner(PlannerConfig())
    plan = planner.plan(route(), aggressive)
    ctl.set_opm(aggressive)
    ctl.set_trajectory(plan)
    est = StateEstimate(t=0.0, x=float(plan.x[0]), y=float(plan.y[0]),
                        yaw=float(plan.heading[0]), standstill=True)
    assert ctl.step(est, 0.0).mode == Mode.TRACKING
    ctl.set_opm(cautious)                  # driving: the more lenient of both
    assert ctl.opm == aggressive.lenient(cautious) and ctl.opm_pending == cautious
    ctl.step(est, 0.02)
    assert ctl.opm_pending == cautious     # no trajectory since the change: kept
    ctl.set_opm(cautious)                  # the same request again changes nothing
    assert ctl.opm_pending == cautious
    # a trajectory after the change: the transition is its stretch outside the cautious
    # governors (here all of it: the aggressive plan), so the lenient OPM stays for it
    ctl.set_trajectory(plan)
    assert ctl.transition_end(ctl.ref, cautious) > 0.9 * ctl.ref.t_end
    # one inside the new OPM: the new OPM once the car is past its start (plus the margin)
    inside = planner.plan(route(), cautious)
    ctl.set_trajectory(inside)
    assert ctl.transition_end(ctl.ref, cautious) == 0.0
    ctl._opm_transition(ctl.cfg.opm_transition_margin_s + 0.01)
    assert ctl.opm == cautious and ctl.opm_pending is None


def test_the_safety_layer_mirror_keeps_the_lenient_opm_for_the_layers_hold():
    """Controller.safety_layer_opm mirrors can_bridge's rule 4 (can.yaml opm_change_hold_s):
    after a change while driving, the lenient OPM from the first step after it for the hold
    (less SAFETY_HOLD_SLACK_S), then the new one, whatever the plan's transition."""
    from opm_control.can import load_can_config
    from opm_control.control.controller import SAFETY_HOLD_SLACK_S
    cautious, aggressive = preset("cautious"), preset("aggressive")
    ctl = Controller(ControllerConfig.load(), VehicleParams.load())
    hold = ctl.cfg.safety_opm_hold
    assert hold == load_can_config().safety.opm_change_hold_s     # the two files agree
    plan = VelocityPlanner(PlannerConfig()).plan(route(), aggressive)
    ctl.set_opm(aggressive)
    ctl.set_trajectory(plan)
    est = StateEstimate(t=0.0, x=float(plan.x[0]), y=float(plan.y[0]),
                        yaw=float(plan.heading[0]), standstill=True)
    ctl.step(est, 0.0)
    assert ctl.safety_layer_opm(0.0) == aggressive
    ctl.set_opm(cautious)
    lenient = aggressive.lenient(cautious)
    ctl.step(est, 2.0)                                   # the change, as of this step
    assert ctl.safety_layer_opm(2.0) == lenient
    assert ctl.safety_layer_opm(2.0 + hold - SAFETY_HOLD_SLACK_S - 0.01) == lenient
    assert ctl.safety_layer_opm(2.0 + hold - SAFETY_HOLD_SLACK_S) == cautious
    assert ctl.opm == lenient                # the controller's own limits: still the plan's


@pytest.mark.parametrize("t_req", [5.0, 8.0])
def test_aggressive_to_cautious_keeps_to_the_opm_in_force_and_ends_cautious(t_req):
    """Tightening. Before, the cautious limits applied at once clipped the aggressive plan's
    braking before the turn: the car entered it too fast (lateral jerk 2.5 m/s^3 against the
    lenient 1.5: 95.4 % / 82.0 % jerk compliance in the transition, 88.7 % acceleration
    after it, at 8 s), and at 5 s it fell so far behind the new plan that it stopped 19 m
    short of the end and stayed there."""
    old, new = preset("aggressive"), preset("cautious")
    res, ctl, info = drive("aggressive", "cautious", t_req)
    assert res.stop_reason == "trajectory_end"
    assert abs(float(info["plan"].s[-1] - res.s[-1])) < 0.5
    segs = segments(res, info, old, new)
    assert segs[1]["samples"] > 20 and segs[2]["samples"] > 50, segs
    for seg in segs:
        assert seg["accel_pct"] >= 99.0, segs
        assert seg["jerk_pct"] >= 98.0, segs
    # and the cautious OPM is the one in force at the end
    assert ctl.opm == new and ctl.opm_pending is None
    switched = [d["t"] for d in res.debug if d.get("opm_lenient") == 0.0
                and d["t"] >= info["t_req"]]
    assert switched and switched[0] > info["t_arrival"]


def test_cautious_to_aggressive():
    """Loosening: the lenient OPM is the new one; inside it throughout."""
    old, new = preset("cautious"), preset("aggressive")
    res, ctl, info = drive("cautious", "aggressive", 5.0)
    assert res.stop_reason == "trajectory_end"
    segs = segments(res, info, old, new)
    for seg in segs:
        if seg["samples"]:
            assert seg["accel_pct"] >= 99.0 and seg["jerk_pct"] >= 99.0, segs
    assert ctl.opm == new and ctl.opm_pending is None


@pytest.mark.parametrize("t_req", [5.0, 8.0])
def test_a_tighter_opm_in_the_safety_layer_does_not_mislead_the_mass_estimate(t_req):
    """As in the multi-process stack: no pedal feedback, 30 ms command latency, and the
    bridge's rule 4, which keeps the lenient OPM for its hold (can.yaml opm_change_hold_s)
    and then the new (cautious) one, while the controller may still brake through the
    aggressive transition. The controller keeps its commands inside that rule: clipped
    behind its back, the brake the pedal model assumed was not applied, theta went to 0.70
    (the range's end), and the over-driven car left cautious in 13 % of the samples after
    the transition, jerk 81 % (measured the same in the multi-process drive: 87.9 / 81.8 %).
    With the rule at the new OPM at once (no hold) the transition's jerk was 97.0 / 88.9 %
    (request at 5 / 8 s) and the new segment's 99.2 / 95.5 %; with the hold 97.7 / 100 and
    99.2 / 98.5 %."""
    old, new = preset("aggressive"), preset("cautious")
    res, ctl, info = drive("aggressive", "cautious", t_req, STACK, config=())
    assert res.stop_reason == "trajectory_end"
    assert abs(ctl._theta - 1.0) < 0.03
    assert all(abs(d["accel_gain"] - 1.0) < 0.05 for d in res.debug if "accel_gain" in d)
    segs = segments(res, info, old, new)
    assert segs[2]["accel_pct"] >= 99.0 and segs[2]["jerk_pct"] >= 98.0, segs
    assert segs[1]["accel_pct"] >= 99.0 and segs[1]["jerk_pct"] >= 97.0, segs
