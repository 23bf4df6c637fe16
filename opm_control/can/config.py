"""Dataclasses for config/can.yaml (signal mapping, rates, timeouts, safety limits).

Units are in the key names (``_s``, ``_deg``, ``_mps2`` ...) and are converted to SI here:
everything downstream (codec, rx checks, safety) works in SI only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Mapping

import yaml

from ..config_fields import number
from ..paths import config_path
from .records import COMMAND_KINDS, FEEDBACK_KINDS, Kind

CAN_CONFIG_FILE = "can.yaml"


class ConfigError(ValueError):
    """A can.yaml (or DBC) that the bridge cannot use; the message says where and why."""


@dataclass(frozen=True)
class SignalMap:
    name: str                        # DBC signal
    sign: float = 1.0                # +1 or -1: direction convention of the DBC vs ours
    unit: str | None = None          # overrides the DBC's unit string


@dataclass(frozen=True)
class MessageConfig:
    kind: Kind
    name: str                        # DBC message
    rate_hz: float                   # Hz
    timeout_s: float                 # s: a receiver flags the message late/timed out past this
    counter: tuple[str, ...]         # counter signals, least significant first
    checksum: tuple[str, ...]        # checksum signals, least significant first
    checksum_algorithm: str
    signals: Mapping[str, SignalMap]

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class RateLimit:
    """Road-wheel angle rate limit by speed, rad/s (interpolated; flat outside the table)."""
    speed_mps: tuple[float, ...]
    windup_rad_s: tuple[float, ...]
    unwind_rad_s: tuple[float, ...]


@dataclass(frozen=True)
class StopConfig:
    max_decel_mps2: float            # < 0
    max_jerk_mps3: float             # > 0
    hold_brake: float                # 0..1


@dataclass(frozen=True)
class SafetyConfig:
    max_road_wheel_angle_rad: float
    rate_limit: RateLimit
    max_step_dt_s: float
    pedal_epsilon: float
    accel_margin_mps2: float
    brake_load_allowance: float
    opm_change_hold_s: float
    command_timeout_s: float
    driver_torque_override_nm: float
    driver_pedal_override: float
    bad_frame_run_limit: int
    standstill_speed_mps: float
    stop: StopConfig


class Check(str, Enum):
    """The failed checks the integrity window counts (can.yaml integrity.limits keys)."""
    COUNTER = "counter"            # counter skip or repeat
    CHECKSUM = "checksum"
    LENGTH = "length"              # wrong length or undecodable
    IMPLAUSIBLE = "implausible"    # a plausibility rule refused the value
    CONFLICT = "conflict"          # the same counter again with other content: two senders

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class IntegrityConfig:
    window_s: float                  # s, sliding window of failed checks
    limits: Mapping[Check, int]      # failed checks of one message within the window: invalid
    clean_s: float                   # s without a failed check before it is trusted again


@dataclass(frozen=True)
class PlausibilityConfig:
    """What a car can do, in SI (road-wheel angles); see can.yaml `plausibility`."""
    max_speed_mps: float
    max_accel_mps2: float
    wheel_speed_margin_mps: float
    max_road_wheel_angle_rad: float
    max_steering_rate_rad_s: float
    steering_margin_rad: float
    imu_accel_range_mps2: float
    max_yaw_accel_rad_s2: float
    yaw_rate_margin_rad_s: float
    imu_window_s: float
    imu_accel_tolerance_mps2: float
    imu_low_speed_mps: float
    max_pedal_rate_per_s: float
    pedal_margin: float
    max_torque_rate_nm_s: float
    torque_margin_nm: float


@dataclass(frozen=True)
class CanConfig:
    dbc_path: Path
    steering_ratio: float
    messages: Mapping[Kind, MessageConfig]
    required_feedback: tuple[Kind, ...]
    safety: SafetyConfig
    integrity: IntegrityConfig
    plausibility: PlausibilityConfig
    source: Path | None = field(default=None, compare=False)


def _req(doc: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(doc, Mapping) or key not in doc:
        raise ConfigError(f"{where}: missing '{key}'")
    return doc[key]


def _num(doc: Mapping[str, Any], key: str, where: str, **sign: bool) -> float:
    return number(doc, key, where, ConfigError, **sign)


def _names(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,)
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise ConfigError(f"{where}: must be a signal name or a non-empty list of names, got {value!r}")


def _signal_map(value: Any, where: str) -> SignalMap:
    if isinstance(value, str):
        return SignalMap(value)
    if isinstance(value, Mapping):
        name = _req(value, "name", where)
        sign = float(value.get("sign", 1.0))
        if sign not in (1.0, -1.0):
            raise ConfigError(f"{where}.sign: must be 1 or -1, got {sign:g}")
        unit = value.get("unit")
        return SignalMap(str(name), sign, None if unit is None else str(unit))
    raise ConfigError(f"{where}: must be a signal name or a mapping with 'name', got {value!r}")


def _message(kind: Kind, doc: Mapping[str, Any]) -> MessageConfig:
    where = f"messages.{kind.value}"
    signals = _req(doc, "signals", where)
    if not isinstance(signals, Mapping):
        raise ConfigError(f"{where}.signals: must be a mapping")
    return MessageConfig(
        kind=kind, name=str(_req(doc, "name", where)),
        rate_hz=_num(doc, "rate_hz", where, positive=True),
        timeout_s=_num(doc, "timeout_s", where, positive=True),
        counter=_names(_req(doc, "counter", where), f"{where}.counter"),
        checksum=_names(_req(doc, "checksum", where), f"{where}.checksum"),
        checksum_algorithm=str(_req(doc, "checksum_algorithm", where)),
        signals={str(k): _signal_map(v, f"{where}.signals.{k}") for k, v in signals.items()})


def _safety(doc: Mapping[str, Any]) -> SafetyConfig:
    w = "safety"
    rl = _req(doc, "rate_limit", w)
    bp = tuple(float(v) for v in _req(rl, "speed_mps", f"{w}.rate_limit"))
    up = tuple(math.radians(float(v)) for v in _req(rl, "windup_deg_s", f"{w}.rate_limit"))
    down = tuple(math.radians(float(v)) for v in _req(rl, "unwind_deg_s", f"{w}.rate_limit"))
    if not (len(bp) == len(up) == len(down) and bp):
        raise ConfigError(f"{w}.rate_limit: speed_mps, windup_deg_s, unwind_deg_s must have "
                          f"the same, non-zero length")
    if any(b >= a for a, b in zip(bp[1:], bp[:-1])) or min(up + down) <= 0:
        raise ConfigError(f"{w}.rate_limit: speeds must increase and rates be > 0")
    stop = _req(doc, "stop", w)
    hold = _num(stop, "hold_brake", f"{w}.stop", nonneg=True)
    if hold > 1.0:
        raise ConfigError(f"{w}.stop.hold_brake: must be within 0..1, got {hold:g}")
    run = _req(doc, "bad_frame_run_limit", w)
    if isinstance(run, bool) or not isinstance(run, int) or run < 1:
        raise ConfigError(f"{w}.bad_frame_run_limit: must be an integer >= 1, got {run!r}")
    return SafetyConfig(
        max_road_wheel_angle_rad=math.radians(
            _num(doc, "max_road_wheel_angle_deg", w, positive=True)),
        rate_limit=RateLimit(bp, up, down),
        max_step_dt_s=_num(doc, "max_step_dt_s", w, positive=True),
        pedal_epsilon=_num(doc, "pedal_epsilon", w, nonneg=True),
        accel_margin_mps2=_num(doc, "accel_margin_mps2", w, nonneg=True),
        brake_load_allowance=_num(doc, "brake_load_allowance", w, nonneg=True),
        opm_change_hold_s=_num(doc, "opm_change_hold_s", w, nonneg=True),
        command_timeout_s=_num(doc, "command_timeout_s", w, positive=True),
        driver_torque_override_nm=_num(doc, "driver_torque_override_nm", w, positive=True),
        driver_pedal_override=_num(doc, "driver_pedal_override", w, positive=True),
        bad_frame_run_limit=run,
        standstill_speed_mps=_num(doc, "standstill_speed_mps", w, positive=True),
        stop=StopConfig(max_decel_mps2=_num(stop, "max_decel_mps2", f"{w}.stop", negative=True),
                        max_jerk_mps3=_num(stop, "max_jerk_mps3", f"{w}.stop", positive=True),
                        hold_brake=hold))


def _integrity(doc: Mapping[str, Any]) -> IntegrityConfig:
    w = "integrity"
    limits_doc = _req(doc, "limits", w)
    if not isinstance(limits_doc, Mapping):
        raise ConfigError(f"{w}.limits: must be a mapping of check -> count")
    unknown = sorted(set(map(str, limits_doc)) - {c.value for c in Check})
    if unknown:
        raise ConfigError(f"{w}.limits.{unknown[0]}: not a check (known: "
                          f"{', '.join(c.value for c in Check)})")
    limits = {}
    for c in Check:
        n = _req(limits_doc, c.value, f"{w}.limits")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"{w}.limits.{c}: must be an integer >= 1, got {n!r}")
        limits[c] = n
    return IntegrityConfig(window_s=_num(doc, "window_s", w, positive=True), limits=limits,
                           clean_s=_num(doc, "clean_s", w, positive=True))


def _plausibility(doc: Mapping[str, Any], ratio: float) -> PlausibilityConfig:
    w = "plausibility"
    sw = math.pi / 180.0 / ratio          # steering-wheel deg -> road-wheel rad

    def pos(key: str) -> float:
        return _num(doc, key, w, positive=True)
    return PlausibilityConfig(
        max_speed_mps=pos("max_speed_mps"), max_accel_mps2=pos("max_accel_mps2"),
        wheel_speed_margin_mps=pos("wheel_speed_margin_mps"),
        max_road_wheel_angle_rad=pos("max_steering_wheel_angle_deg") * sw,
        max_steering_rate_rad_s=pos("max_steering_wheel_rate_deg_s") * sw,
        steering_margin_rad=pos("steering_margin_deg") * sw,
        imu_accel_range_mps2=pos("imu_accel_range_mps2"),
        max_yaw_accel_rad_s2=pos("max_yaw_accel_rad_s2"),
        yaw_rate_margin_rad_s=math.radians(pos("yaw_rate_margin_deg_s")),
        imu_window_s=pos("imu_window_s"),
        imu_accel_tolerance_mps2=pos("imu_accel_tolerance_mps2"),
        imu_low_speed_mps=pos("imu_low_speed_mps"),
        max_pedal_rate_per_s=pos("max_pedal_rate_per_s"), pedal_margin=pos("pedal_margin"),
        max_torque_rate_nm_s=pos("max_torque_rate_nm_s"),
        torque_margin_nm=pos("torque_margin_nm"))


def parse_can_config(doc: Mapping[str, Any], base_dir: Path | None = None,
                     source: Path | None = None) -> CanConfig:
    """CanConfig from an already-loaded can.yaml mapping. A relative ``dbc`` is looked up in
    ``base_dir`` (default: the package's config/)."""
    if not isinstance(doc, Mapping):
        raise ConfigError("can.yaml: expected a mapping")
    dbc = Path(str(_req(doc, "dbc", "can.yaml")))
    if not dbc.is_absolute():
        dbc = (base_dir if base_dir is not None else config_path(".").resolve()) / dbc
    ratio = _num(doc, "steering_ratio", "can.yaml", positive=True)
    msgs_doc = _req(doc, "messages", "can.yaml")
    messages: dict[Kind, MessageConfig] = {}
    for kind in COMMAND_KINDS + FEEDBACK_KINDS:
        messages[kind] = _message(kind, _req(msgs_doc, kind.value, "messages"))
    unknown = sorted(set(msgs_doc) - {k.value for k in messages})
    if unknown:
        raise ConfigError(f"messages.{unknown[0]}: not a known message kind "
                          f"(known: {', '.join(k.value for k in messages)})")
    required = []
    for name in _req(doc, "required_feedback", "can.yaml"):
        try:
            kind = Kind(name)
        except ValueError:
            raise ConfigError(f"required_feedback: {name!r} is not a message kind") from None
        if kind not in FEEDBACK_KINDS:
            raise ConfigError(f"required_feedback: {name!r} is not a feedback message")
        required.append(kind)
    return CanConfig(dbc_path=dbc, steering_ratio=ratio, messages=messages,
                     required_feedback=tuple(required),
                     safety=_safety(_req(doc, "safety", "can.yaml")),
                     integrity=_integrity(_req(doc, "integrity", "can.yaml")),
                     plausibility=_plausibility(_req(doc, "plausibility", "can.yaml"), ratio),
                     source=source)


def load_can_config(path: str | Path | None = None) -> CanConfig:
    """CanConfig from config/can.yaml, or from ``path``; a relative ``dbc`` in the file is
    looked up next to the file."""
    p = Path(path) if path is not None else config_path(CAN_CONFIG_FILE)
    with open(p, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    return parse_can_config(doc, base_dir=p.resolve().parent, source=p)
