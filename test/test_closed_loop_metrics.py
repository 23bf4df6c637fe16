"""The closed loop's judgement of a drive (opm_control/tools/closed_loop.py _metrics), on a
synthetic recording: a straight 100 m drive that accelerates, cruises and brakes inside the
OPM, sampled at 10 Hz. Checked: compliance, lateral error and travel time come out as built,
a lost acceleration message is left out and counted (not judged a violation), and a real
excursion is found where it is."""
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from opm_control.opm import preset
from opm_control.evaluation import SAMPLE_HZ, drive_metrics as _metrics

OPM = preset("cautious")
DT = 1.0 / SAMPLE_HZ
T_PLAN = 1.0          # s: the plan's stamp; the car departs just after it


def _ramp(t, t0, rate=0.4, top=0.6):
    return np.clip((t - t0) * rate, 0.0, top)


def _drive():
    """Samples (t, x, v, a, index of rest) of a jerk-limited drive (|j_x| 0.4, |a_x| 0.6):
    up to 4.8 m/s, cruise, brake to rest at 29.5 s; stamps from T_PLAN."""
    t = np.round(np.arange(0.0, 40.0, DT), 6)
    a = (_ramp(t, 0.0) - _ramp(t, 8.0)) - (_ramp(t, 20.0) - _ramp(t, 28.0))
    v = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * DT)])
    stop = int(np.argmax(t >= 29.5))
    a[stop:], v[stop:] = 0.0, 0.0
    v = np.maximum(v, 0.0)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    return t + T_PLAN, x, v, a, stop


def _recorder(t, x, v, a, lateral_m, lose=()):
    rec = SimpleNamespace(lock=threading.Lock(), truth=[], accel={}, jerk={}, est_accel=[],
                          est_jerk=[])
    j = np.concatenate([[0.0], np.diff(a) / DT])
    for i, (ti, xi, vi, ai) in enumerate(zip(t, x, v, a)):
        ns = int(round(ti * 1e9))
        rec.truth.append((ns, xi, lateral_m, 0.0, vi, 0.0, 0.0))
        if i not in lose:
            rec.accel[ns] = (ai, 0.0)
            rec.jerk[ns] = (j[i], 0.0)
        rec.est_accel.append((ti, ai, 0.0))
        rec.est_jerk.append((ti, j[i], 0.0))
    return rec


def _plan(x_end: float, t_end: float) -> dict:
    n = 200
    xs = np.linspace(0.0, x_end, n)
    return {"x": xs, "y": np.zeros(n), "yaw": np.zeros(n), "v": np.full(n, 1.0),
            "a_x": np.zeros(n), "a_y": np.zeros(n), "yaw_rate": np.zeros(n),
            "t": np.linspace(0.0, t_end, n)}


def _departure() -> int:
    """The first sample the judge counts as moving (closed_loop DEPART_SPEED)."""
    from opm_control.evaluation import DEPART_SPEED
    return int(np.argmax(_drive()[2] > DEPART_SPEED))


def _judge(lateral_m=0.01, lose=(), spike_at=None):
    t, x, v, a, stop = _drive()
    if spike_at is not None:
        a = a.copy()
        a[spike_at] = OPM.a_x_max + 0.5          # one sample far outside the box
    rec = _recorder(t, x, v, a, lateral_m, lose)
    cols = _plan(float(x[stop]), float(t[stop] - t[0]))
    return _metrics(rec, OPM, cols, T_PLAN), t, stop


def test_a_clean_drive_is_inside_everywhere():
    m, t, stop = _judge()
    assert m["departed"] and m["reached_end"]
    assert m["accel_compliance_pct"] == 100.0 and m["jerk_compliance_pct"] == 100.0
    assert m["samples_missing_accel"] == 0 and m["samples_missing_jerk"] == 0
    assert m["lateral_error_max_m"] == pytest.approx(0.01, abs=1e-6)
    assert m["lateral_error_rms_m"] == pytest.approx(0.01, abs=1e-6)
    assert m["travel_time_s"] == pytest.approx(t[stop] - t[_departure()], abs=2 * DT)


def test_a_lost_acceleration_message_is_left_out_and_counted():
    m, _, _ = _judge(lose={50, 51, 120})
    assert m["accel_compliance_pct"] == 100.0 and m["jerk_compliance_pct"] == 100.0
    assert m["samples_missing_accel"] == 3
    assert m["samples_missing_jerk"] == 5           # the intervals that end at 50, 51, 52, 120, 121
    assert m["accel_violations"] == [] and m["jerk_violations"] == []


def test_a_real_excursion_is_found_where_it_is():
    m, t, _ = _judge(spike_at=100)
    assert m["accel_compliance_pct"] < 100.0
    assert [v["t_s"] for v in m["accel_violations"]] == [round(t[100] - t[_departure()], 2)]
    assert m["jerk_compliance_pct"] < 100.0          # into and out of the spike
    assert not math.isnan(m["accel_violations"][0]["a_x"])


# -- the wall clock: one time base, the same judge --------------------------------------------
#: an epoch stamp as the nodes' wall clock gives it (s)
EPOCH = 1_797_620_000.0


def test_a_wall_clock_drive_is_judged_as_on_simulated_time():
    """On the wall clock every record is stamped in epoch seconds with the publishing's jitter
    (mock_vehicle's record: the stamp, and the model time in t_model; the controller's
    estimates and the plan's stamp on the same clock): the same drive gives the same figures
    as on simulated time, the jerk over the model's exact 0.1 s."""
    t, x, v, a, stop = _drive()
    sim = _metrics(_recorder(t, x, v, a, 0.01), OPM, _plan(float(x[stop]),
                                                              float(t[stop] - t[0])), T_PLAN)
    jitter = np.random.default_rng(3).uniform(-0.004, 0.004, len(t))
    wall = t + EPOCH + jitter
    rec = _recorder(wall, x, v, a, 0.01)
    rec.model_t = {int(round(ti * 1e9)): tm - T_PLAN for ti, tm in zip(wall, t)}
    m = _metrics(rec, OPM, _plan(float(x[stop]), float(t[stop] - t[0])), T_PLAN + EPOCH)
    assert m["departed"] and m["reached_end"], m
    for k in ("accel_compliance_pct", "jerk_compliance_pct", "jerk_compliance_estimated_pct",
              "samples", "sample_gaps", "end_error_m"):
        assert m[k] == sim[k], (k, m[k], sim[k])
    assert m["travel_time_s"] == pytest.approx(sim["travel_time_s"], abs=1e-9)
    assert m["max_abs_j_x"] == pytest.approx(sim["max_abs_j_x"], rel=1e-9)


def test_records_on_two_time_bases_do_not_line_up():
    """What the wall-clock drive did before one time base (the ground truth in model time
    from 0, the plan and the estimates in epoch seconds): no sample is after the plan's
    stamp, the drive is not found. The judge is no stub: the stamps decide."""
    t, x, v, a, stop = _drive()
    m = _metrics(_recorder(t, x, v, a, 0.01), OPM, _plan(float(x[stop]), float(t[stop] - t[0])),
                 T_PLAN + EPOCH)
    assert m["departed"] is False and "end_error_m" not in m


def test_timing_from_the_bridge_and_controller_records(tmp_path):
    """_timing: over the engaged ticks up to the drive's end, the command ages (p99, max), the
    ticks past the deadline, the send jitter and the controller's worst period; what comes
    after the end (the nodes stopping) is not counted."""
    from opm_control.tools.closed_loop import BRIDGE_CSV, ESTIMATES_CSV, _timing
    n = 3000
    tick = EPOCH + 0.01 * np.arange(n)
    interval = np.full(n, 10.0)
    interval[1500] = 35.0                     # one late tick: jitter 25 ms
    age = 5.0 + 10.0 * (np.arange(n) % 2)     # 5 or 15 ms
    age[2000] = 120.0                         # one command past the 100 ms deadline
    age[2900:] = 500.0                        # the controller stopped: after the end
    engaged = (np.arange(n) >= 100).astype(int)
    rows = "\n".join(f"{a:.6f},{b:.3f},{c:.3f},{d}" for a, b, c, d in
                     zip(tick, age, interval, engaged))
    (tmp_path / BRIDGE_CSV).write_text("t,command_age_ms,interval_ms,engaged\n" + rows + "\n")
    step_t = EPOCH + 0.02 * np.arange(n // 2)
    step_t[700:] += 0.045                     # one 65 ms period
    est = "\n".join(f"{s:.6f},0,0,0,0,{1500 + (k % 3)}" for k, s in enumerate(step_t))
    (tmp_path / ESTIMATES_CSV).write_text("t,a_x,a_y,j_x,j_y,step_us\n" + est + "\n")
    out = _timing(tmp_path, t_end=float(tick[2890]), command_timeout_s=0.1, period_s=0.01)
    assert out["command_deadline_misses"] == 1
    assert out["command_age_ms_max"] == 120.0
    assert out["command_age_ms_p99"] == pytest.approx(15.0)
    assert out["can_period_ms_max"] == 35.0 and out["can_jitter_ms_p99"] < 1.0
    assert out["controller_period_ms_max"] == pytest.approx(65.0, abs=0.01)
    assert out["controller_step_us_max"] == 1502.0
    assert out["bridge_ticks"] == 2791


# -- the lane change against the OPM in force (issue 13 item 3) --------------------------------
def test_lane_change_is_judged_against_the_opm_in_force(tmp_path):
    """A lane change after a change of preference is held to the OPM in force at each of its
    samples (the series' a_y_max, j_y_max), not the drive's first one."""
    from opm_control.evaluation import lane_change_metrics
    from opm_control.tools.closed_loop import write_turn_route
    route = write_turn_route(tmp_path / "turn.csv")        # 60 m straight along x first
    n = 51
    x = np.linspace(0.0, 50.0, n)
    series = {"i0": np.array(0), "i1": np.array(n - 1), "x": x, "y": np.zeros(n),
              "a_y": np.full(n, 1.2), "j_y": np.full(n, 1.0), "j_y_inst": np.full(n, 1.0),
              "e_y": np.full(n, 0.01), "speed": np.full(n, 10.0)}
    lc = {"direction": "left", "accepted": True,
          "message": "lane change left to lane 1: 30.0 m from s=10.0 m to s=40.0 m of the route"}
    cautious, aggressive = preset("cautious"), preset("aggressive")
    old = lane_change_metrics(series, route, cautious, lc)      # no limits in the series
    k = old["samples"]                      # the samples within s 10-40 m of the route
    assert 25 <= k <= 31 and old["a_y_inside_pct"] == 0.0
    series.update(a_y_max=np.full(n, aggressive.a_y_max), j_y_max=np.full(n, aggressive.j_y_max))
    now = lane_change_metrics(series, route, cautious, lc)
    assert now["a_y_inside_pct"] == 100.0 and now["j_y_inside_pct"] == 100.0
    assert now["a_y_max_in_force"] == aggressive.a_y_max
    # a sample under cautious inside the span is judged against cautious
    series["a_y_max"][20] = cautious.a_y_max
    assert lane_change_metrics(series, route, cautious, lc)["a_y_inside_pct"] == pytest.approx(
        100.0 * (k - 1) / k)
