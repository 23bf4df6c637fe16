"""Drive like me: a passenger's OPM learnt from a recorded drive (docs/learn.md).

    rec = read_recording("drive.mcap")      # or a rosbag2 folder, or a CSV t,a_x,a_y,v[,yaw_rate]
    result = learn(rec)                     # LearnResult, or LearnError with the reason
    result.opm, result.limits["a_y_max"].interval, result.style

The recording's IMU accelerations (10-100 Hz or faster, with noise and bias) go through an
offline estimator: per axis a Kalman filter on (a, jerk), the jerk a random walk, and its
Rauch-Tung-Striebel smoother, the noise estimated from the data. The jerks are that
estimator's state, not differences of the IMU. The drive is cut into manoeuvres where each
limit binds: accelerations (a_x above a threshold for long enough), brakings, curves (|a_y|);
each manoeuvre gives its peak (a_x, a_x, |a_y|) and the largest jerk of its entry and of its
exit (j_x for accelerations and brakings, j_y for curves). Each limit is a high percentile of
those peaks, with a bootstrap interval over the manoeuvres and their number.

Refused with the reason (LearnError): a drive with too few manoeuvres, bad data (NaN, gaps,
too slow a rate, clipped samples, gravity not removed, wrong units) and a learnt OPM that the
OPM's own validation refuses. Configuration: config/learn.yaml. No rclpy.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from .config_fields import number, section
from .opm import FIELDS, OPM, PAPER_STYLES, OPMError, load_limits, load_presets
from .paths import checkout_config_path

LEARN_CONFIG_FILE = "learn.yaml"
#: the CSV's columns (yaw_rate optional), SI units: s, m/s^2, m/s^2, m/s, rad/s
CSV_COLUMNS = ("t", "a_x", "a_y", "v")
#: which manoeuvres each limit is learnt from
SOURCES = {"a_x_max": "accelerations", "a_x_min": "brakings", "a_y_max": "curves",
           "j_x_max": "accelerations' and brakings' entries and exits",
           "j_y_max": "curves' entries and exits"}


class LearnError(ValueError):
    """A recording that cannot be learnt from, or a learnt OPM that must not be used.
    ``rule`` names the check (``nan``, ``gap``, ``rate``, ``saturation``, ``gravity``,
    ``units``, ``too_few``, ``invalid_opm``, ``format``), ``at_s`` the recording's time where
    it failed (None if nowhere in particular); str() is a sentence a passenger can read."""

    def __init__(self, rule: str, message: str, at_s: float | None = None):
        super().__init__(message)
        self.rule = rule
        self.at_s = at_s


_MAY_BE_ZERO = {"bootstrap_seed", "noise_replicates"}


@dataclass(frozen=True)
class LearnConfig:
    """config/learn.yaml's ``learn`` section (the file documents each field; it is the
    one source of the values: no defaults here)."""
    percentile: float
    confidence: float
    bootstrap_samples: int
    bootstrap_seed: int
    noise_replicates: int
    replicate_proxy_hz: float
    min_accelerations: int
    min_brakings: int
    min_curves: int
    min_rate_hz: float
    max_gap_s: float
    saturation_samples: int
    max_abs_accel_mps2: float
    rest_speed_mps: float
    rest_min_s: float
    max_rest_accel_mps2: float
    units_ratio_range: tuple[float, float]
    jerk_noise_mps3: float
    smoother_min_hz: float
    smoother_max_hz: float
    noise_floor_mps2: float
    event_threshold_mps2: float
    event_min_s: float
    event_merge_s: float
    jerk_window_s: float

    @classmethod
    def load(cls, path: str | Path | None = None) -> "LearnConfig":
        path = Path(path) if path is not None else checkout_config_path(LEARN_CONFIG_FILE)
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
        sec = section(doc, "learn", str(path), ValueError)
        values: dict[str, Any] = {}
        for f_ in fields(cls):
            if f_.name not in sec:
                raise ValueError(f"{path}: learn.{f_.name} missing")
            if f_.name == "units_ratio_range":
                lo_hi = sec["units_ratio_range"]
                if (not isinstance(lo_hi, list) or len(lo_hi) != 2
                        or not 0 < float(lo_hi[0]) < 1 < float(lo_hi[1])):
                    raise ValueError(f"{path}: learn.units_ratio_range must be [lo < 1, hi > 1]")
                values["units_ratio_range"] = (float(lo_hi[0]), float(lo_hi[1]))
            else:
                v = number(sec, f_.name, "learn", ValueError,
                           positive=f_.name not in _MAY_BE_ZERO, nonneg=True)
                values[f_.name] = int(v) if f_.type in ("int", int) else v
        cfg = cls(**values)
        if not 50.0 <= cfg.percentile < 100.0:
            raise ValueError(f"{path}: learn.percentile must be in [50, 100), got {cfg.percentile}")
        if not 0.5 <= cfg.confidence < 1.0:
            raise ValueError(f"{path}: learn.confidence must be in [0.5, 1), got {cfg.confidence}")
        return cfg


# -- the recording ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Recording:
    """A drive's samples: time (s), body accelerations a_x, a_y (m/s^2, gravity removed), speed
    (m/s), the yaw rate (rad/s) if known. ``source`` says where it came from."""
    t: np.ndarray
    a_x: np.ndarray
    a_y: np.ndarray
    v: np.ndarray
    yaw_rate: np.ndarray | None = None
    source: str = ""

    def __post_init__(self):
        for name in ("t", "a_x", "a_y", "v", "yaw_rate"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, np.asarray(value, dtype=float).ravel())
        n = self.t.size
        for name in ("a_x", "a_y", "v", "yaw_rate"):
            value = getattr(self, name)
            if value is not None and value.size != n:
                raise LearnError("format", f"{name}: {value.size} samples, t has {n}")

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.t.size > 1 else 0.0


def read_csv(path: str | Path) -> Recording:
    """A CSV with a header naming at least t, a_x, a_y, v (any order; yaw_rate optional)."""
    path = Path(path)
    try:
        return _read_csv(path)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise LearnError("format", f"{path}: cannot read: {exc}") from exc


def _read_csv(path: Path) -> Recording:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise LearnError("format", f"{path}: empty file") from None
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise LearnError("format", f"{path}: missing column(s) {', '.join(missing)} "
                             f"(need {','.join(CSV_COLUMNS)}[,yaw_rate])")
        cols = {c: header.index(c) for c in (*CSV_COLUMNS, "yaw_rate") if c in header}
        rows: list[list[float]] = []
        for line, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                rows.append([float(row[i]) if i < len(row) and row[i].strip() else math.nan
                             for i in cols.values()])
            except ValueError:
                raise LearnError("format", f"{path}:{line}: not a number in {row!r}") from None
    if not rows:
        raise LearnError("format", f"{path}: no samples")
    data = np.array(rows, dtype=float)
    got = dict(zip(cols, data.T))
    return Recording(got["t"], got["a_x"], got["a_y"], got["v"], got.get("yaw_rate"),
                     source=str(path))


def write_csv(path: str | Path, rec: Recording) -> None:
    """The recording as read_csv reads it."""
    names = list(CSV_COLUMNS) + (["yaw_rate"] if rec.yaw_rate is not None else [])
    cols = [rec.t, rec.a_x, rec.a_y, rec.v] + ([rec.yaw_rate] if rec.yaw_rate is not None
                                               else [])
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*cols):
            w.writerow([f"{x:.9g}" for x in row])


def _from_messages(imu: list[tuple[float, float, float, float]],
                   speed: list[tuple[float, float]], source: str) -> Recording:
    """IMU (t, a_x, a_y, yaw rate) and speed (t, v) samples: the speed interpolated to the
    IMU's times."""
    if not imu:
        raise LearnError("format", f"{source}: no IMU messages (sensor_msgs/Imu)")
    if not speed:
        raise LearnError("format", f"{source}: no speed messages (geometry_msgs/TwistStamped)")
    imu_a = np.array(sorted(imu), dtype=float)
    sp = np.array(sorted(speed), dtype=float)
    v = np.interp(imu_a[:, 0], sp[:, 0], sp[:, 1], left=math.nan, right=math.nan)
    keep = np.isfinite(v)      # IMU samples before the first or after the last speed: cut
    if not keep.any():
        raise LearnError("format", f"{source}: the IMU and speed messages do not overlap in time")
    imu_a, v = imu_a[keep], v[keep]
    return Recording(imu_a[:, 0], imu_a[:, 1], imu_a[:, 2], v, imu_a[:, 3], source=source)


def _collect(messages, imu_topic: str, speed_topic: str, source: str) -> Recording:
    """A Recording from (topic, message) pairs of sensor_msgs/Imu and geometry_msgs/
    TwistStamped, decoded by any reader (the converters read attributes only)."""
    from .ros.convert import imu_from_msg, twist_from_msg
    imu: list = []
    speed: list = []
    for topic, m in messages:
        if topic == imu_topic:
            imu.append(imu_from_msg(m))
        elif topic == speed_topic:
            speed.append(twist_from_msg(m))
    return _from_messages(imu, speed, f"{source} ({imu_topic}, {speed_topic})")


def read_mcap(path: str | Path, imu_topic: str | None = None,
              speed_topic: str | None = None) -> Recording:
    """A drive's MCAP (the stack's drive.mcap, or any ROS 2 MCAP with sensor_msgs/Imu and
    geometry_msgs/TwistStamped): the IMU's linear_acceleration x, y and angular_velocity z,
    the twist's linear.x as the speed, each at its header stamp."""
    from . import topics
    from .tools.recording import decoded
    imu_topic = imu_topic or topics.VEHICLE_IMU
    speed_topic = speed_topic or topics.VEHICLE_TWIST
    try:
        pairs = [(topic, m) for topic, _, m in decoded(Path(path), (imu_topic, speed_topic))]
    except Exception as exc:  # mcap raises its own error classes (bad magic, CRC, records)
        raise LearnError("format", f"{path}: not a readable MCAP: {exc}") from exc
    return _collect(pairs, imu_topic, speed_topic, str(path))


def read_rosbag2(folder: str | Path, imu_topic: str | None = None,
                 speed_topic: str | None = None) -> Recording:
    """A rosbag2 folder (metadata.yaml and its sqlite3 or mcap files), read with rosbags."""
    from . import topics
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as exc:  # pragma: no cover - a pinned dependency
        raise LearnError("format", f"reading a rosbag2 folder needs rosbags: {exc}") from exc
    imu_topic = imu_topic or topics.VEHICLE_IMU
    speed_topic = speed_topic or topics.VEHICLE_TWIST
    try:
        with AnyReader([Path(folder)]) as reader:
            conns = [c for c in reader.connections if c.topic in (imu_topic, speed_topic)]
            pairs = [(conn.topic, reader.deserialize(raw, conn.msgtype))
                     for conn, _, raw in reader.messages(connections=conns)]
    except Exception as exc:  # rosbags raises its own error classes per storage
        raise LearnError("format", f"{folder}: not a readable rosbag2 folder: {exc}") from exc
    return _collect(pairs, imu_topic, speed_topic, str(folder))


def read_recording(path: str | Path) -> Recording:
    """A CSV, an MCAP file or a rosbag2 folder, by what ``path`` is."""
    path = Path(path)
    if path.is_dir():
        return read_rosbag2(path)
    if not path.is_file():
        raise LearnError("format", f"{path}: no such file or folder")
    if path.suffix.lower() == ".mcap":
        return read_mcap(path)
    if path.suffix.lower() == ".csv":
        return read_csv(path)
    raise LearnError("format", f"{path}: expected a .csv, a .mcap or a rosbag2 folder")


# -- checks ----------------------------------------------------------------------------------
def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where ``mask`` is true."""
    if mask.size == 0:
        return []
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def noise_std(a: np.ndarray) -> float:
    """White-noise standard deviation of a sampled signal, from its second differences (a
    smooth signal's are tiny; noise's have 6 sigma^2 of variance): robust median estimate."""
    if a.size < 5:
        return 0.0
    d2 = np.diff(a, 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def _rest_runs(rec: Recording, cfg: LearnConfig) -> list[tuple[int, int]]:
    return [(i, j) for i, j in _runs(np.abs(rec.v) < cfg.rest_speed_mps)
            if rec.t[j - 1] - rec.t[i] >= cfg.rest_min_s]


def check(rec: Recording, cfg: LearnConfig) -> None:
    """Raise LearnError for the first way the recording is unusable."""
    n = rec.t.size
    if n < 10:
        raise LearnError("format", f"only {n} samples")
    for name in ("t", "a_x", "a_y", "v", "yaw_rate"):
        x = getattr(rec, name)
        if x is None:
            continue
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            at = float(rec.t[i]) if np.isfinite(rec.t[i]) else None
            raise LearnError("nan", f"{name}: {int(bad.sum())} sample(s) not a number, the "
                             f"first at sample {i}" + (f" (t = {at:.2f} s)" if at is not None
                                                       else ""), at)
    dt = np.diff(rec.t)
    if (dt <= 0).any():
        i = int(np.flatnonzero(dt <= 0)[0])
        raise LearnError("format", f"t: not increasing at t = {rec.t[i]:.3f} s", float(rec.t[i]))
    rate = 1.0 / float(np.median(dt))
    if rate < cfg.min_rate_hz * 0.98:     # (2 % for the clock's jitter)
        raise LearnError("rate", f"the samples come at {rate:.1f} Hz, at least "
                         f"{cfg.min_rate_hz:g} Hz are needed")
    gap = cfg.max_gap_s
    if (dt > gap).any():
        i = int(np.argmax(dt))
        raise LearnError("gap", f"a gap of {dt[i]:.2f} s in the recording at t = "
                         f"{rec.t[i]:.2f} s (at most {gap:g} s)", float(rec.t[i]))
    for name in ("a_x", "a_y"):
        a = getattr(rec, name)
        big = np.abs(a) > cfg.max_abs_accel_mps2
        if big.any():
            i = int(np.flatnonzero(big)[0])
            raise LearnError("units", f"{name}: {a[i]:g} m/s^2 at t = {rec.t[i]:.2f} s, beyond "
                             f"{cfg.max_abs_accel_mps2:g} m/s^2: not m/s^2, or gravity not "
                             f"removed", float(rec.t[i]))
    for name in ("a_x", "a_y"):
        a = getattr(rec, name)
        sigma = noise_std(a)
        if sigma <= cfg.noise_floor_mps2:
            continue      # a noise-free signal (a simulation, a filtered log): flat tops are real
        for extreme in (a.max(), a.min()):
            if abs(extreme) < cfg.event_threshold_mps2:
                continue
            for i, j in _runs(a == extreme):
                if j - i >= cfg.saturation_samples:
                    raise LearnError("saturation", f"{name}: {j - i} samples in a row at "
                                     f"{extreme:g} m/s^2 from t = {rec.t[i]:.2f} s: the sensor "
                                     f"clipped there", float(rec.t[i]))
    rest = _rest_runs(rec, cfg)
    for name in ("a_x", "a_y"):
        a = getattr(rec, name)
        for i, j in rest:
            m = float(np.mean(a[i:j]))
            if abs(m) > cfg.max_rest_accel_mps2:
                raise LearnError("gravity", f"{name}: {m:.2f} m/s^2 on average at rest from "
                                 f"t = {rec.t[i]:.1f} s: gravity is not removed (or the IMU "
                                 f"is tilted)", float(rec.t[i]))


#: the units check: the speed's rate and a_x are compared as means over this window (a wheel
#: speed is noisy too), on at least this many samples
UNITS_WINDOW_S = 0.5
UNITS_MIN_SAMPLES = 20
#: the ratios that name the likely mistake: a_x in g (9.81), the speed in km/h (3.6)
G_RATIO = (7.0, 13.0)
KMH_RATIO = (2.8, 4.5)


def _units_ratio(t: np.ndarray, v: np.ndarray, a_x: np.ndarray, cfg: LearnConfig) -> float | None:
    """The least-squares ratio of the speed's rate of change to a_x over the samples where
    either is above the event threshold (None if there are too few)."""
    k = max(1, int(round(UNITS_WINDOW_S / float(np.median(np.diff(t))))))
    kernel = np.ones(k) / k
    dvdt = np.convolve(np.gradient(v, t), kernel, mode="same")
    ax = np.convolve(a_x, kernel, mode="same")
    # either side above the threshold: a_x in g is small, a speed in km/h changes fast
    use = ((np.abs(ax) > cfg.event_threshold_mps2) | (np.abs(dvdt) > cfg.event_threshold_mps2))
    if use.sum() < UNITS_MIN_SAMPLES or not np.dot(ax[use], ax[use]) > 0.0:
        return None
    return float(np.dot(dvdt[use], ax[use]) / np.dot(ax[use], ax[use]))


# -- the estimator ---------------------------------------------------------------------------
def smooth(t: np.ndarray, z: np.ndarray, sigma: float, bandwidth_hz: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """The acceleration and its jerk from noisy samples ``z`` (noise std ``sigma``; one
    column per replicate if 2-D): a Kalman filter on (a, j), the jerk a random walk, and its
    Rauch-Tung-Striebel smoother. The jerk's process noise q makes the filter's bandwidth
    ``bandwidth_hz``: q = R_c w^4 for the measurement noise density R_c = sigma^2 dt (the
    cut-off of the steady-state filter of a double integrator).

    The gains depend on the sample times only, not on ``z``: they are computed once (scalar
    recursions) and applied to every column at once. The result is filterpy's
    KalmanFilter.batch_filter + rts_smoother to rounding (test_learn), many times faster."""
    z = np.asarray(z, dtype=float)
    cols = z.reshape(z.shape[0], -1)
    n = cols.shape[0]
    dts = np.diff(t)
    dt = float(np.median(dts))
    w = 2.0 * math.pi * bandwidth_hz
    q = sigma ** 2 * dt * w ** 4
    r = sigma ** 2
    h = np.concatenate(([dt], dts)).tolist()
    k1, k2 = np.empty(n), np.empty(n)
    c = np.empty((n, 4))                 # the smoother's gain C_k = P_k F' inv(P_k+1|k)
    p11, p12, p22 = r, 0.0, 1.0          # the prior: a from the first sample, j unknown
    pred = []
    for k in range(n):
        hk = h[k]
        # predict P_k|k-1 = F P F' + Q (from the prior too, as filterpy does)
        p11, p12, p22 = (p11 + 2.0 * hk * p12 + hk * hk * p22 + q * hk ** 3 / 3.0,
                         p12 + hk * p22 + q * hk * hk / 2.0, p22 + q * hk)
        pred.append((p11, p12, p22))
        s_ = p11 + r                      # update with z_k
        g1, g2 = p11 / s_, p12 / s_
        k1[k], k2[k] = g1, g2
        p11, p12, p22 = (1.0 - g1) * p11, (1.0 - g1) * p12, p22 - g2 * p12
        pred[-1] = (*pred[-1], p11, p12, p22)
    for k in range(n - 1):
        _, _, _, f11, f12, f22 = pred[k]
        pp11, pp12, pp22 = pred[k + 1][:3]
        hk = h[k + 1]
        det = pp11 * pp22 - pp12 * pp12
        m11, m12, m21, m22 = f11 + hk * f12, f12, f12 + hk * f22, f22   # P_k F'
        c[k] = ((m11 * pp22 - m12 * pp12) / det, (m12 * pp11 - m11 * pp12) / det,
                (m21 * pp22 - m22 * pp12) / det, (m22 * pp11 - m21 * pp12) / det)
    af, jf = np.empty_like(cols), np.empty_like(cols)
    ap, jp = np.empty_like(cols), np.empty_like(cols)
    a, j = cols[0].copy(), np.zeros(cols.shape[1])
    for k in range(n):
        a = a + h[k] * j
        ap[k], jp[k] = a, j
        y = cols[k] - a
        a = a + k1[k] * y
        j = j + k2[k] * y
        af[k], jf[k] = a, j
    a_s, j_s = af.copy(), jf.copy()
    for k in range(n - 2, -1, -1):
        da, dj = a_s[k + 1] - ap[k + 1], j_s[k + 1] - jp[k + 1]
        a_s[k] = af[k] + c[k, 0] * da + c[k, 1] * dj
        j_s[k] = jf[k] + c[k, 2] * da + c[k, 3] * dj
    if z.ndim == 1:
        return a_s[:, 0], j_s[:, 0]
    return a_s, j_s


#: The smoother's jerk noise on white measurement noise: std(j) = JERK_NOISE_GAIN sigma
#: sqrt(dt) w^1.5 (measured, test_learn: 0.30-0.31 at 10 and 100 Hz, 0.3-0.8 Hz)
JERK_NOISE_GAIN = 0.30


def bandwidth(sigma: float, dt: float, cfg: "LearnConfig") -> float:
    """The smoother's bandwidth (Hz) for IMU noise ``sigma`` sampled every ``dt`` s: the
    widest that keeps the jerk estimate's noise at jerk_noise_mps3 (a wider one follows short
    jerk peaks better, but the largest jerk of a noisy estimate is biased up by its noise),
    within [smoother_min_hz, smoother_max_hz]."""
    w = (cfg.jerk_noise_mps3 / (JERK_NOISE_GAIN * sigma * math.sqrt(dt))) ** (2.0 / 3.0)
    return float(min(max(w / (2.0 * math.pi), cfg.smoother_min_hz), cfg.smoother_max_hz))


@dataclass(frozen=True)
class Estimate:
    """The estimator's output on the recording's samples (bias removed)."""
    t: np.ndarray
    v: np.ndarray
    a_x: np.ndarray
    a_y: np.ndarray
    j_x: np.ndarray
    j_y: np.ndarray
    noise_x: float           # m/s^2, the IMU's noise as estimated from the data
    noise_y: float
    bias_x: float            # m/s^2, removed (from the rest stretches)
    bias_y: float
    bandwidth_x_hz: float     # the smoother's (bandwidth())
    bandwidth_y_hz: float
    units_ratio: float | None
    z_x: np.ndarray           # the IMU's accelerations, bias removed
    z_y: np.ndarray


def estimate(rec: Recording, cfg: LearnConfig) -> Estimate:
    """Bias, noise, the smoothed accelerations and their jerks; the units check."""
    rest = _rest_runs(rec, cfg)
    if rest:
        idx = np.concatenate([np.arange(i, j) for i, j in rest])
        bias_x, bias_y = float(np.mean(rec.a_x[idx])), float(np.mean(rec.a_y[idx]))
    else:   # no stop long enough: a_x against the speed's change, a_y against v r
        moving = np.abs(rec.v) > cfg.rest_speed_mps
        bias_x = float(np.median((rec.a_x - np.gradient(rec.v, rec.t))[moving]))
        bias_y = (float(np.median((rec.a_y - rec.v * rec.yaw_rate)[moving]))
                  if rec.yaw_rate is not None else 0.0)
    ax, ay = rec.a_x - bias_x, rec.a_y - bias_y
    nx = max(noise_std(ax), cfg.noise_floor_mps2)
    ny = max(noise_std(ay), cfg.noise_floor_mps2)
    dt = float(np.median(np.diff(rec.t)))
    bw_x, bw_y = bandwidth(nx, dt, cfg), bandwidth(ny, dt, cfg)
    sax, sjx = smooth(rec.t, ax, nx, bw_x)
    say, sjy = smooth(rec.t, ay, ny, bw_y)
    ratio = _units_ratio(rec.t, rec.v, sax, cfg)
    if ratio is not None and not cfg.units_ratio_range[0] <= ratio <= cfg.units_ratio_range[1]:
        hint = ("a_x in g?" if G_RATIO[0] < ratio < G_RATIO[1] else "the speed in km/h?"
                if KMH_RATIO[0] < ratio < KMH_RATIO[1]
                else "the speed in m/s and a_x in m/s^2?")
        raise LearnError("units", f"the speed changes {ratio:.2f} times as fast as a_x says "
                         f"(about 1 in SI units): {hint}")
    return Estimate(rec.t, rec.v, sax, say, sjx, sjy, nx, ny, bias_x, bias_y, bw_x, bw_y, ratio,
                    ax, ay)


# -- manoeuvres ------------------------------------------------------------------------------
#: the signals an event's value is read from (find_events, event_values)
SIGNALS = ("a_x", "a_y", "j_x", "j_y")


@dataclass(frozen=True)
class Event:
    """One manoeuvre's value for one limit: its peak (or its entry's or exit's largest jerk),
    a magnitude (positive), at ``t`` s. It is read as the largest ``sign`` x ``signal`` over
    the samples [lo, hi) (event_values), so that the same event can be read again from
    another estimate of the same drive (the noise replicates of learn())."""
    kind: str          # "acceleration", "braking", "curve", "entry", "exit"
    t: float
    value: float
    start_s: float     # the manoeuvre's
    end_s: float
    signal: str        # one of SIGNALS
    sign: float
    lo: int
    hi: int


def manoeuvres(t: np.ndarray, signal: np.ndarray, cfg: LearnConfig) -> list[tuple[int, int]]:
    """[start, end) indices of the stretches where ``signal`` is above the threshold for at
    least event_min_s (stretches closer than event_merge_s merged)."""
    runs = _runs(signal > cfg.event_threshold_mps2)
    merged: list[list[int]] = []
    for i, j in runs:
        if merged and t[i] - t[merged[-1][1] - 1] < cfg.event_merge_s:
            merged[-1][1] = j
        else:
            merged.append([i, j])
    return [(i, j) for i, j in merged if t[j - 1] - t[i] >= cfg.event_min_s]


def event_values(events: Sequence[Event], signals: Mapping[str, np.ndarray]) -> np.ndarray:
    """Each event's value read from ``signals`` (SIGNALS -> samples, or samples x replicates):
    shape (events,) or (events, replicates)."""
    return np.array([np.max(e.sign * signals[e.signal][e.lo:e.hi], axis=0) for e in events])


def _signals(a_x, a_y, j_x, j_y) -> dict[str, np.ndarray]:
    return {"a_x": a_x, "a_y": a_y, "j_x": j_x, "j_y": j_y}


def find_events(est: "Estimate", cfg: LearnConfig) -> dict[str, list[Event]]:
    """The events behind each limit, by OPM field. Accelerations, brakings and curves are
    read over the manoeuvre; each one's entry from jerk_window_s before it starts to its peak,
    its exit from its peak to jerk_window_s after it ends (the largest jerk towards, then
    away from, the peak). A jerk peak shared by two manoeuvres (an S-bend's change of side)
    counts once."""
    t = est.t
    sig = _signals(est.a_x, est.a_y, est.j_x, est.j_y)
    spans = {("a_x", 1.0): manoeuvres(t, est.a_x, cfg), ("a_x", -1.0): manoeuvres(t, -est.a_x, cfg),
             ("a_y", 1.0): manoeuvres(t, est.a_y, cfg), ("a_y", -1.0): manoeuvres(t, -est.a_y, cfg)}
    kinds = {("a_x", 1.0): "acceleration", ("a_x", -1.0): "braking", ("a_y", 1.0): "curve",
             ("a_y", -1.0): "curve"}
    field_of = {("a_x", 1.0): "a_x_max", ("a_x", -1.0): "a_x_min", ("a_y", 1.0): "a_y_max",
                ("a_y", -1.0): "a_y_max"}
    ev: dict[str, list[Event]] = {f: [] for f in FIELDS}
    for (name, sign), found in spans.items():
        jname = "j" + name[1:]
        for i, j in found:
            k = i + int(np.argmax(sign * sig[name][i:j]))
            ev[field_of[(name, sign)]].append(Event(
                kinds[(name, sign)], float(t[k]), float(sign * sig[name][k]), float(t[i]),
                float(t[j - 1]), name, sign, i, j))
            lo = int(np.searchsorted(t, t[i] - cfg.jerk_window_s))
            hi = int(np.searchsorted(t, t[j - 1] + cfg.jerk_window_s, side="right"))
            for kind, a, b, s_ in (("entry", lo, k + 1, sign), ("exit", k, hi, -sign)):
                if b - a < 2:
                    continue
                m = a + int(np.argmax(s_ * sig[jname][a:b]))
                ev["j" + name[1:] + "_max"].append(Event(
                    kind, float(t[m]), float(s_ * sig[jname][m]), float(t[i]), float(t[j - 1]),
                    jname, s_, a, b))
    for f in FIELDS:
        ev[f].sort(key=lambda e: e.t)
    for f in ("j_x_max", "j_y_max"):
        out: list[Event] = []
        for e in ev[f]:
            if out and abs(e.t - out[-1].t) < 1.5 * float(np.median(np.diff(t))):
                continue
            out.append(e)
        ev[f] = out
    return ev


# -- the limits ------------------------------------------------------------------------------
@dataclass(frozen=True)
class LearntLimit:
    value: float                       # signed as the OPM field (a_x_min negative)
    interval: tuple[float, float]      # the bootstrap interval, same sign
    events: int
    source: str
    noise_bias: float = 0.0            # removed from the events' percentile (same sign)

    def as_dict(self) -> dict:
        return {"value": round(self.value, 4),
                "interval": [round(self.interval[0], 4), round(self.interval[1], 4)],
                "events": self.events, "from": self.source,
                "noise_bias_removed": round(self.noise_bias, 4)}


def percentile_interval(values: Sequence[float], q: float, confidence: float, samples: int,
                        seed: int, replicates: tuple[np.ndarray, np.ndarray] | None = None
                        ) -> tuple[float, tuple[float, float], float]:
    """The q-th percentile of the events' ``values``, its interval at ``confidence`` and the
    bias removed from it.

    Without ``replicates``: the plain percentile and the bootstrap percentile interval over
    the events (resampled with replacement ``samples`` times), bias 0.

    With ``replicates`` = (truth, reads): the noise's part as well, by a parametric bootstrap
    of the measurement (noise_replicates). In a replicated world whose truth is known (each
    event's value on a smooth stand-in of the drive, ``truth``), the same events read from
    that stand-in with the IMU's noise added anew (``reads``, events x K) err by
    e_b = P(reads[b, k_b]) - P(truth[b]) for a resample b of the events and a replicate k_b:
    the noise's largest values bias every peak upwards, and scatter it. The learnt value is
    the events' percentile minus mean(e); the interval, the quantiles of P(values[b]) - e_b
    (the events' sampling and the noise together)."""
    x = np.asarray(values, dtype=float)
    est = float(np.percentile(x, q))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(samples, x.size))
    alpha = (1.0 - confidence) / 2.0
    boot = np.percentile(x[idx], q, axis=1)
    if replicates is None:
        lo, hi = np.quantile(boot, [alpha, 1.0 - alpha])
        return est, (float(lo), float(hi)), 0.0
    truth, reads = (np.asarray(a, dtype=float) for a in replicates)
    k = rng.integers(0, reads.shape[1], size=(samples, 1))
    err = np.percentile(reads[idx, k], q, axis=1) - np.percentile(truth[idx], q, axis=1)
    bias = float(np.mean(err))
    lo, hi = np.quantile(boot - err, [alpha, 1.0 - alpha])
    return est - bias, (float(lo), float(hi)), bias


def noise_replicates(est: "Estimate", events: Mapping[str, list[Event]], cfg: LearnConfig,
                     seed: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """For percentile_interval: each event's value on a smooth stand-in of the drive (the IMU
    smoothed at replicate_proxy_hz, so that it holds none of the noise's own bumps), and
    read again (events x noise_replicates) from that stand-in with white noise of the IMU's
    estimated level added and smoothed at the estimate's own bandwidths."""
    n, reps = est.t.size, cfg.noise_replicates
    rng = np.random.default_rng(seed)
    px, pjx = smooth(est.t, est.z_x, est.noise_x, cfg.replicate_proxy_hz)
    py, pjy = smooth(est.t, est.z_y, est.noise_y, cfg.replicate_proxy_hz)
    ax, jx = smooth(est.t, px[:, None] + est.noise_x * rng.standard_normal((n, reps)),
                    est.noise_x, est.bandwidth_x_hz)
    ay, jy = smooth(est.t, py[:, None] + est.noise_y * rng.standard_normal((n, reps)),
                    est.noise_y, est.bandwidth_y_hz)
    truth = _signals(px, py, pjx, pjy)
    reads = _signals(ax, ay, jx, jy)
    return {f: (event_values(ev, truth), event_values(ev, reads)) for f, ev in events.items()}


@dataclass(frozen=True)
class LearnResult:
    opm: OPM
    limits: dict[str, LearntLimit]
    style: str                          # the closest of the paper's G-G styles
    style_distance: float               # RMS of the five log ratios to it
    style_distances: dict[str, float]
    estimate: Estimate
    events: dict[str, list[Event]]
    percentile: float
    confidence: float
    source: str = ""
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        e = self.estimate
        return {"source": self.source, "opm": self.opm.as_dict(),
                "limits": {k: v.as_dict() for k, v in self.limits.items()},
                "percentile": self.percentile, "confidence": self.confidence,
                "closest_style": self.style, "style_distance": round(self.style_distance, 4),
                "style_distances": {k: round(v, 4) for k, v in self.style_distances.items()},
                "imu": {"noise_x_mps2": round(e.noise_x, 4), "noise_y_mps2": round(e.noise_y, 4),
                        "bias_x_mps2": round(e.bias_x, 4), "bias_y_mps2": round(e.bias_y, 4),
                        "smoother_hz": [round(e.bandwidth_x_hz, 3), round(e.bandwidth_y_hz, 3)],
                        "units_ratio": None if e.units_ratio is None else round(e.units_ratio, 3)},
                "duration_s": round(float(e.t[-1] - e.t[0]), 2),
                "warnings": list(self.warnings)}


def closest_style(opm: OPM, styles: Sequence[str]) -> tuple[str, float, dict[str, float]]:
    """The style (a preset) nearest to ``opm``: the RMS over the five fields of log(learnt /
    style), so that 10 % too high and 10 % too low weigh the same on every axis."""
    presets = load_presets()
    unknown = [s for s in styles if s not in presets]
    if unknown:
        raise ValueError(f"styles: unknown preset(s) {', '.join(unknown)}")
    dist = {}
    for name in styles:
        ref = presets[name].opm
        r = [math.log(abs(getattr(opm, f)) / abs(getattr(ref, f))) for f in FIELDS]
        dist[name] = math.sqrt(sum(x * x for x in r) / len(r))
    best = min(dist, key=dist.get)
    return best, dist[best], dist


def learn(rec: Recording, cfg: LearnConfig | None = None) -> LearnResult:
    """The OPM of the drive ``rec``; LearnError with the reason if it cannot be learnt."""
    cfg = cfg or LearnConfig.load()
    check(rec, cfg)
    est = estimate(rec, cfg)
    ev = find_events(est, cfg)
    need = {"a_x_max": ("accelerations", cfg.min_accelerations),
            "a_x_min": ("brakings", cfg.min_brakings),
            "a_y_max": ("curves", cfg.min_curves)}
    short = [f"{len(ev[k])} {what} (at least {n})" for k, (what, n) in need.items()
             if len(ev[k]) < n]
    if short:
        raise LearnError("too_few", "too few manoeuvres to learn from: " + ", ".join(short)
                         + f" in {rec.duration_s:.0f} s of driving (a manoeuvre: |a| above "
                         f"{cfg.event_threshold_mps2:g} m/s^2 for {cfg.event_min_s:g} s or more)")
    for k in ("j_x_max", "j_y_max"):
        if len(ev[k]) < 2 * need["a_x_max" if k == "j_x_max" else "a_y_max"][1]:
            raise LearnError("too_few", f"{k}: only {len(ev[k])} entries and exits found")
    reps = (noise_replicates(est, ev, cfg, cfg.bootstrap_seed) if cfg.noise_replicates
            else {})
    limits: dict[str, LearntLimit] = {}
    for i, name in enumerate(FIELDS):
        value, (lo, hi), bias = percentile_interval(
            [e.value for e in ev[name]], cfg.percentile, cfg.confidence,
            cfg.bootstrap_samples, cfg.bootstrap_seed + i, reps.get(name))
        sign = -1.0 if name == "a_x_min" else 1.0
        interval = (sign * lo, sign * hi) if sign > 0 else (sign * hi, sign * lo)
        limits[name] = LearntLimit(sign * value, interval, len(ev[name]), SOURCES[name],
                                   sign * bias)
    try:
        opm = OPM.create(load_limits(), **{k: v.value for k, v in limits.items()})
    except OPMError as exc:
        raise LearnError("invalid_opm", f"the learnt OPM is not valid: {exc}") from exc
    style, dist, dists = closest_style(opm, PAPER_STYLES)
    warnings = []
    if est.units_ratio is None:
        warnings.append("too few longitudinal manoeuvres to check the units against the speed")
    if not _rest_runs(rec, cfg):
        warnings.append("no stop of at least %g s: the IMU's bias taken from the speed's change"
                        % cfg.rest_min_s)
    return LearnResult(opm, limits, style, dist, dists, est, ev, cfg.percentile,
                       cfg.confidence, rec.source, warnings)
