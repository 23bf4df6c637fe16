"""Drive like me (opm_control/learn.py, issue 15): the percentiles on synthetic drives with
known limits, each refusal, the readers, and the round trip on a short drive of the stack."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from opm_control.learn import (LearnConfig, LearnError, Recording, closest_style, learn,
                               percentile_interval, read_csv, read_recording, read_rosbag2,
                               write_csv)
from opm_control.opm import FIELDS, PAPER_STYLES, load_presets

RATE = 100.0


def _pulse(peak: float, jerk: float, hold: float) -> np.ndarray:
    """A manoeuvre as a driver makes it: the acceleration rises to ``peak`` along a raised
    cosine whose largest jerk is ``jerk``, is held ``hold`` s, and falls back the same way."""
    ramp_s = math.pi * abs(peak) / (2.0 * jerk)
    tau = np.arange(0.0, ramp_s, 1.0 / RATE) / ramp_s
    ramp = peak * 0.5 * (1.0 - np.cos(math.pi * tau))
    return np.concatenate((ramp, np.full(int(hold * RATE), peak), ramp[::-1]))


def synthetic(cycles: int = 10, accel=None, brake=None, lateral=None, jerk_x: float = 0.8,
              jerk_y: float = 0.6, noise: float = 0.05, bias=(0.02, -0.01), seed: int = 1,
              rate: float = RATE) -> Recording:
    """``cycles`` times: 2 s at rest, an acceleration, 3 s cruise, a curve (alternately left
    and right), 3 s cruise, a braking back to rest. The peaks are per cycle (sequences) or one
    value; the IMU adds ``bias`` and white noise. Sampled at ``rate`` Hz."""
    accel = np.broadcast_to(accel if accel is not None else 1.2, cycles)
    brake = np.broadcast_to(brake if brake is not None else 1.4, cycles)
    lateral = np.broadcast_to(lateral if lateral is not None else 1.5, cycles)
    ax, ay = [], []

    def add(x, y):
        ax.append(x)
        ay.append(y)
    for i in range(cycles):
        add(np.zeros(int(2 * RATE)), np.zeros(int(2 * RATE)))
        up = _pulse(accel[i], jerk_x, 2.0)
        add(up, np.zeros(up.size))
        add(np.zeros(int(3 * RATE)), np.zeros(int(3 * RATE)))
        bend = _pulse(lateral[i] * (1 if i % 2 == 0 else -1), jerk_y, 2.0)
        add(np.zeros(bend.size), bend)
        add(np.zeros(int(3 * RATE)), np.zeros(int(3 * RATE)))
        dv = up.sum() / RATE
        hold = max(0.0, dv / brake[i] - math.pi * brake[i] / (2.0 * jerk_x))
        down = _pulse(-brake[i], jerk_x, hold)
        down *= dv / (-down.sum() / RATE)            # back to rest exactly
        add(down, np.zeros(down.size))
    add(np.zeros(int(2 * RATE)), np.zeros(int(2 * RATE)))
    a_x, a_y = np.concatenate(ax), np.concatenate(ay)
    t = np.arange(a_x.size) / RATE
    v = np.maximum(np.cumsum(a_x) / RATE, 0.0)
    rng = np.random.default_rng(seed)
    step = max(1, int(round(RATE / rate)))
    sl = slice(None, None, step)
    return Recording(t[sl], (a_x + bias[0] + noise * rng.standard_normal(t.size))[sl],
                     (a_y + bias[1] + noise * rng.standard_normal(t.size))[sl], v[sl],
                     source="synthetic")


@pytest.fixture(scope="module")
def cfg():
    return LearnConfig.load()


def test_config_holds_every_field_and_a_bad_one_is_refused(tmp_path):
    cfg = LearnConfig.load()
    assert cfg.percentile == 95.0 and cfg.min_brakings == 5
    assert isinstance(cfg.bootstrap_samples, int)
    bad = tmp_path / "learn.yaml"
    bad.write_text("learn:\n  percentile: 90\n")
    with pytest.raises(ValueError, match="confidence missing"):
        LearnConfig.load(bad)


def test_each_limit_is_the_percentile_of_the_manoeuvres_peaks(cfg):
    accel = np.linspace(1.0, 1.9, 10)
    brake = np.linspace(1.2, 2.1, 10)
    lateral = np.linspace(1.0, 2.8, 10)
    rec = synthetic(accel=accel, brake=brake, lateral=lateral, noise=0.05)
    res = learn(rec, cfg)
    assert res.limits["a_x_max"].events == 10
    assert res.limits["a_x_min"].events == 10
    assert res.limits["a_y_max"].events == 10
    for field, peaks in (("a_x_max", accel), ("a_x_min", -brake), ("a_y_max", lateral)):
        want = np.sign(peaks[0]) * np.percentile(np.abs(peaks), cfg.percentile)
        got = getattr(res.opm, field)
        assert got == pytest.approx(want, rel=0.02), (field, got, want)
        lo, hi = res.limits[field].interval
        assert lo <= got <= hi, (field, lo, got, hi)
    # each manoeuvre's entry and exit, once each
    assert res.limits["j_x_max"].events == 40
    assert res.limits["j_y_max"].events == 20
    assert res.opm.j_x_max == pytest.approx(0.8, rel=0.10)
    assert res.opm.j_y_max == pytest.approx(0.6, rel=0.10)
    # the bias was taken at rest
    assert res.estimate.bias_x == pytest.approx(0.02, abs=0.01)
    assert res.estimate.bias_y == pytest.approx(-0.01, abs=0.01)


def test_jerks_come_from_the_estimator_not_from_differences(cfg):
    rec = synthetic(noise=0.2, jerk_x=0.8, jerk_y=0.6, seed=3)
    res = learn(rec, cfg)
    assert res.estimate.noise_x == pytest.approx(0.2, rel=0.1)
    assert res.opm.j_x_max == pytest.approx(0.8, rel=0.15)
    assert res.opm.j_y_max == pytest.approx(0.6, rel=0.15)
    differenced = np.percentile(np.abs(np.diff(rec.a_x) * RATE), 99)
    assert differenced > 10 * res.opm.j_x_max     # what differentiating the IMU gives


def test_ten_hertz_is_enough(cfg):
    res = learn(synthetic(noise=0.05, rate=10.0), cfg)
    assert res.opm.a_x_max == pytest.approx(1.2, rel=0.05)
    assert res.opm.a_y_max == pytest.approx(1.5, rel=0.05)
    assert res.opm.j_x_max == pytest.approx(0.8, rel=0.15)


def test_bootstrap_interval_is_reproducible_and_brackets_the_percentile():
    x = np.random.default_rng(0).uniform(1.0, 2.0, 30)
    a = percentile_interval(x, 90.0, 0.9, 1000, 7)
    b = percentile_interval(x, 90.0, 0.9, 1000, 7)
    assert a == b
    value, (lo, hi), bias = a
    assert value == pytest.approx(np.percentile(x, 90.0)) and bias == 0.0
    assert lo < value <= hi
    narrow = percentile_interval(np.full(30, 1.5), 90.0, 0.9, 1000, 7)[1]
    assert narrow == (1.5, 1.5)
    # with replicates: a read that is always 0.1 high is corrected, its scatter widens it
    rng = np.random.default_rng(1)
    reads = x[:, None] + 0.1 + 0.02 * rng.standard_normal((30, 8))
    value, (lo2, hi2), bias = percentile_interval(x + 0.1, 90.0, 0.9, 1000, 7, (x, reads))
    assert bias == pytest.approx(0.1, abs=0.01)
    assert value == pytest.approx(np.percentile(x, 90.0), abs=0.01)
    assert lo2 == pytest.approx(lo, abs=0.03) and hi2 == pytest.approx(hi, abs=0.03)


def test_closest_style(cfg):
    presets = load_presets()
    aggressive = presets["aggressive"].opm
    name, dist, all_ = closest_style(aggressive, PAPER_STYLES)
    assert name == "aggressive" and dist == pytest.approx(0.0)
    assert set(all_) == set(PAPER_STYLES)
    res = learn(synthetic(accel=0.9, brake=0.9, lateral=0.93, jerk_x=0.6, jerk_y=0.6), cfg)
    assert res.style == "public_transport", res.style_distances


# -- refusals --------------------------------------------------------------------------------
def _with(rec: Recording, **arrays) -> Recording:
    d = {k: getattr(rec, k) for k in ("t", "a_x", "a_y", "v", "yaw_rate")}
    d.update(arrays)
    return Recording(**d, source="edited")


def test_refuses_too_few_manoeuvres(cfg):
    with pytest.raises(LearnError, match=r"3 accelerations \(at least 5\)") as e:
        learn(synthetic(cycles=3), cfg)
    assert e.value.rule == "too_few"


def test_refuses_nan(cfg):
    rec = synthetic()
    ax = rec.a_x.copy()
    ax[500] = math.nan
    with pytest.raises(LearnError, match="a_x: 1 sample.*t = 5.00 s") as e:
        learn(_with(rec, a_x=ax), cfg)
    assert e.value.rule == "nan" and e.value.at_s == pytest.approx(5.0)


def test_refuses_a_gap(cfg):
    rec = synthetic()
    keep = np.ones(rec.t.size, bool)
    keep[3000:3200] = False           # 2 s missing
    cut = Recording(rec.t[keep], rec.a_x[keep], rec.a_y[keep], rec.v[keep])
    with pytest.raises(LearnError, match="gap of 2.01 s.*t = 29.99 s") as e:
        learn(cut, cfg)
    assert e.value.rule == "gap"


def test_refuses_a_slow_rate(cfg):
    with pytest.raises(LearnError, match="5.0 Hz, at least 10 Hz") as e:
        learn(synthetic(rate=5.0), cfg)
    assert e.value.rule == "rate"


def test_refuses_clipped_samples(cfg):
    rec = synthetic(noise=0.05)
    with pytest.raises(LearnError, match="a_x: .* samples in a row at 1 m/s\\^2") as e:
        learn(_with(rec, a_x=np.minimum(rec.a_x, 1.0)), cfg)
    assert e.value.rule == "saturation"


def test_refuses_gravity_left_in(cfg):
    rec = synthetic()
    with pytest.raises(LearnError, match="a_y: 9.7. m/s\\^2 on average at rest") as e:
        learn(_with(rec, a_y=rec.a_y + 9.81 * math.sin(math.radians(85))), cfg)
    assert e.value.rule in ("gravity", "units")
    big = synthetic()
    with pytest.raises(LearnError, match="beyond 15 m/s\\^2") as e:
        learn(_with(big, a_x=big.a_x + 9.81 * 1.5), cfg)
    assert e.value.rule == "units"


def test_refuses_wrong_units(cfg):
    rec = synthetic()
    with pytest.raises(LearnError, match="a_x in g") as e:
        learn(_with(rec, a_x=rec.a_x / 9.81), cfg)
    assert e.value.rule == "units"
    with pytest.raises(LearnError, match="speed in km/h") as e:
        learn(_with(rec, v=rec.v * 3.6), cfg)
    assert e.value.rule == "units"


def test_refuses_a_learnt_opm_that_fails_validation(cfg):
    # |a_y| 9.5 with a_x 3: the G-G corner needs more grip than tyres have
    rec = synthetic(accel=3.0, brake=3.0, lateral=9.5, jerk_x=3.0, jerk_y=6.0)
    with pytest.raises(LearnError, match="not valid: a_x_max\\+a_y_max") as e:
        learn(rec, cfg)
    assert e.value.rule == "invalid_opm"


# -- readers ---------------------------------------------------------------------------------
def test_csv_round_trip_and_a_bad_csv(tmp_path, cfg):
    rec = synthetic()
    path = tmp_path / "drive.csv"
    write_csv(path, rec)
    back = read_recording(path)
    assert np.allclose(back.a_x, rec.a_x, rtol=1e-8) and np.allclose(back.t, rec.t)
    got, want = learn(back, cfg).opm, learn(rec, cfg).opm
    for f in FIELDS:
        assert getattr(got, f) == pytest.approx(getattr(want, f), rel=1e-6)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,a_x,v\n0,0,0\n")
    with pytest.raises(LearnError, match="missing column\\(s\\) a_y"):
        read_csv(bad)
    (tmp_path / "drive.txt").write_text("x")
    with pytest.raises(LearnError, match="expected a .csv, a .mcap or a rosbag2 folder"):
        read_recording(tmp_path / "drive.txt")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2_folder(tmp_path, storage, cfg):
    """A rosbag2 folder as `ros2 bag record /vehicle/imu /vehicle/twist` writes it."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    Imu = ts.types["sensor_msgs/msg/Imu"]
    Twist = ts.types["geometry_msgs/msg/TwistStamped"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Vec = ts.types["geometry_msgs/msg/Vector3"]
    Quat = ts.types["geometry_msgs/msg/Quaternion"]
    TwistM = ts.types["geometry_msgs/msg/Twist"]
    rec = synthetic(rate=50.0)
    folder = tmp_path / "bag"
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(folder, version=8, storage_plugin=plugin) as w:
        ci = w.add_connection("/vehicle/imu", Imu.__msgtype__, typestore=ts)
        cs = w.add_connection("/vehicle/twist", Twist.__msgtype__, typestore=ts)
        z9 = np.zeros(9)
        for t, ax, ay, v in zip(rec.t, rec.a_x, rec.a_y, rec.v):
            ns = int(round((t + 100.0) * 1e9))
            hdr = Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base_link")
            imu = Imu(header=hdr, orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                      orientation_covariance=z9, angular_velocity=Vec(x=0.0, y=0.0, z=0.0),
                      angular_velocity_covariance=z9,
                      linear_acceleration=Vec(x=float(ax), y=float(ay), z=9.81),
                      linear_acceleration_covariance=z9)
            w.write(ci, ns, ts.serialize_cdr(imu, Imu.__msgtype__))
            tw = Twist(header=hdr, twist=TwistM(linear=Vec(x=float(v), y=0.0, z=0.0),
                                                angular=Vec(x=0.0, y=0.0, z=0.0)))
            w.write(cs, ns, ts.serialize_cdr(tw, Twist.__msgtype__))
    back = read_rosbag2(folder)
    assert back.t.size == rec.t.size
    assert np.allclose(back.t - 100.0, rec.t, atol=1e-6)
    assert np.allclose(back.a_x, rec.a_x) and np.allclose(back.v, rec.v)
    assert read_recording(folder).t.size == rec.t.size
    got, want = learn(back, cfg).opm, learn(rec, cfg).opm
    for f in FIELDS:
        assert getattr(got, f) == pytest.approx(getattr(want, f), rel=1e-6)


def test_an_unreadable_mcap_is_refused(tmp_path):
    bad = tmp_path / "drive.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(LearnError, match="not a readable MCAP") as e:
        read_recording(bad)
    assert e.value.rule == "format"


def test_an_unreadable_rosbag2_folder_is_refused(tmp_path):
    (tmp_path / "metadata.yaml").write_text("not: a bag\n")
    with pytest.raises(LearnError, match="not a readable rosbag2 folder") as e:
        read_rosbag2(tmp_path)
    assert e.value.rule == "format"


# -- the round trip on a drive of the stack ----------------------------------------------------
def test_round_trip_on_a_short_drive(cfg):
    """The first 1.1 km of spreewaldring (config/routes/real/) driven cautious in-process
    (the planner, controller, estimator and vehicle model of the stack), its IMU (truth, the
    car's bias, 0.2 m/s^2 of noise) learnt back: each limit within 10 % (jerks 15 %) of the
    OPM driven, the drive's nearest style public transport (cautious's neighbour). A circuit's
    curves ride the lateral jerk limit; a city's corners at the turning circle do not (on
    helsinki_punavuori the plan's |j_y| stays at 0.52 of the 0.6 and the true peaks' 95th
    percentile at 0.55, so the learnt 0.49 is right about the drive and 18 % off the OPM)."""
    from opm_control.control.sim import SimOptions, simulate
    from opm_control.opm import preset
    from opm_control.planning.real_roads import real_road_set
    from opm_control.planning.route import Route, load_route_csv
    from opm_control.planning.velocity import VelocityPlanner, node_planner_config
    road = next(r for r in real_road_set() if r.name == "spreewaldring")
    x, y, lim = load_route_csv(road.path)
    s = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))))
    n = int(np.searchsorted(s, 1100.0))
    route = Route.from_polyline(x[:n], y[:n], speed_limit=None if lim is None else lim[:n])
    opm = preset("cautious")
    prof = VelocityPlanner(node_planner_config()).plan(route, opm)
    res = simulate(prof, opm, SimOptions(record_sensors=True))
    assert res.stop_reason == "trajectory_end"
    imu = res.imu_100
    t = np.asarray(imu["t"])
    rng = np.random.default_rng(5)
    rec = Recording(t, np.asarray(imu["true_a_x"]) + 0.02 + 0.2 * rng.standard_normal(t.size),
                    np.asarray(imu["true_a_y"]) - 0.01 + 0.2 * rng.standard_normal(t.size),
                    np.interp(t, res.t, res.v), np.asarray(imu["r"]))
    got = learn(rec, cfg)
    for f in FIELDS:
        tol = 0.15 if f.startswith("j_") else 0.10
        assert getattr(got.opm, f) == pytest.approx(getattr(opm, f), rel=tol), (
            f, got.as_dict()["limits"][f])
    assert got.style in ("public_transport", "normal"), got.style_distances
    with pytest.raises(LearnError, match="curves \\(at least 100\\)"):
        learn(rec, replace(cfg, min_curves=100))


def test_smoother_is_filterpys_kalman_filter_and_rts_smoother():
    """learn.smooth applies precomputed gains to many columns at once; it must be exactly the
    filterpy filter and smoother it replaces, on uneven sample times too."""
    from filterpy.kalman import KalmanFilter

    from opm_control.learn import smooth
    rng = np.random.default_rng(2)
    t = np.cumsum(0.01 + 0.002 * rng.random(3000))
    z = np.sin(t) + 0.2 * rng.standard_normal(t.size)
    a, j = smooth(t, z, 0.2, 0.8)
    two_a, _ = smooth(t, np.stack([z, 2 * z], axis=1), 0.2, 0.8)
    assert np.allclose(two_a[:, 0], a) and np.allclose(two_a[:, 1], 2 * a)
    dts = np.diff(t)
    dt = float(np.median(dts))
    q = 0.2 ** 2 * dt * (2 * math.pi * 0.8) ** 4
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.H, kf.R = np.array([[1.0, 0.0]]), np.array([[0.04]])
    kf.x, kf.P = np.array([z[0], 0.0]), np.diag([0.04, 1.0])
    steps = np.concatenate(([dt], dts))
    fs = [np.array([[1.0, h], [0.0, 1.0]]) for h in steps]
    qs = [q * np.array([[h ** 3 / 3, h ** 2 / 2], [h ** 2 / 2, h]]) for h in steps]
    mu, cov, _, _ = kf.batch_filter(z, Fs=fs, Qs=qs)
    xs, _, _, _ = kf.rts_smoother(mu, cov, Fs=fs, Qs=qs)
    assert np.abs(xs[:, 0] - a).max() < 1e-9 and np.abs(xs[:, 1] - j).max() < 1e-9


@pytest.mark.parametrize("rate,hz", [(100.0, 0.3), (100.0, 0.8), (10.0, 0.5)])
def test_jerk_noise_gain(rate, hz):
    """The bandwidth rule's constant: the smoother's jerk on white noise alone."""
    from opm_control.learn import JERK_NOISE_GAIN, smooth
    t = np.arange(0.0, 600.0, 1.0 / rate)
    _, j = smooth(t, np.random.default_rng(3).standard_normal(t.size), 1.0, hz)
    want = JERK_NOISE_GAIN * math.sqrt(1.0 / rate) * (2 * math.pi * hz) ** 1.5
    assert j[1000:-1000].std() == pytest.approx(want, rel=0.06)


def test_pref_learn_without_a_node(tmp_path, capsys, monkeypatch):
    """`pref learn` alone: prints the learnt OPM and its closest style, draws the PNG, saves the
    user preset where told; a drive it cannot learn from is refused with the reason (exit 1),
    bad usage exits 64."""
    from opm_control import pref
    monkeypatch.chdir(tmp_path)
    drive = tmp_path / "drive.csv"
    write_csv(drive, synthetic())
    presets = tmp_path / "user_presets.yaml"
    assert pref.main(["learn", str(drive), "--name", "mine", "--presets-file",
                      str(presets)]) == 0
    out = capsys.readouterr()
    assert "a_y_max" in out.out and "closest of the paper's styles" in out.out
    assert (tmp_path / "mine_gg.png").is_file()
    assert "mine:" in presets.read_text() and "saved as user preset 'mine'" in out.err
    short = tmp_path / "short.csv"
    write_csv(short, synthetic(cycles=2))
    assert pref.main(["learn", str(short), "--no-png"]) == 1
    assert "too few manoeuvres" in capsys.readouterr().err
    assert pref.main(["learn", str(drive), "--name", "cautious", "--no-png"]) == 64
    assert "built-in preset" in capsys.readouterr().err
    assert pref.main(["learn", str(drive), "--apply", "--no-png"]) == 64
    assert pref.main(["cautious", "--no-png"]) == 64
