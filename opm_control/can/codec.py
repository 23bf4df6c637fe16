"""DBC codec: typed records <-> CAN frames, with rolling counters and checksums.

Built from the DBC and the mapping in config/can.yaml, so another car's DBC can be used by
renaming messages and signals there. Every byte goes through cantools (no hand packing); the
checksum is computed over the cantools-encoded bytes with the checksum field zeroed and then
written with a second cantools encode.

``Codec.decode`` never raises: random, truncated or unknown frames give a ``DecodeError``
with a reason. ``Codec.encode`` raises ValueError on a non-finite value (a caller's bug) and
clamps finite values into the DBC signal's range.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import cantools

from . import checksum as cks
from .config import CanConfig, ConfigError, MessageConfig, load_can_config
from .records import (RECORD_TYPES, Decoded, DecodeError, DecodeErrorReason, DecodeResult, Frame,
                      Kind, LongitudinalCommand, Record, SteeringCommand)

# DBC unit string -> (quantity, factor to SI). Lower-cased, spaces removed before lookup.
UNIT_TO_SI: dict[str, tuple[str, float]] = {
    "deg": ("angle", math.pi / 180.0), "degree": ("angle", math.pi / 180.0),
    "degrees": ("angle", math.pi / 180.0), "rad": ("angle", 1.0),
    "deg/s": ("angular_rate", math.pi / 180.0), "degree/s": ("angular_rate", math.pi / 180.0),
    "rad/s": ("angular_rate", 1.0),
    "km/h": ("speed", 1.0 / 3.6), "kph": ("speed", 1.0 / 3.6), "kmh": ("speed", 1.0 / 3.6),
    "m/s": ("speed", 1.0), "mph": ("speed", 0.44704),
    "m/s^2": ("accel", 1.0), "m/s2": ("accel", 1.0), "m/s²": ("accel", 1.0),
    "m/s/s": ("accel", 1.0), "g": ("accel", 9.80665),
    "%": ("fraction", 0.01), "": ("unitless", 1.0),
    "nm": ("torque", 1.0), "n.m": ("torque", 1.0), "n*m": ("torque", 1.0),
    "bar": ("pressure", 1.0e5), "kpa": ("pressure", 1.0e3), "pa": ("pressure", 1.0),
}


@dataclass(frozen=True)
class FieldDef:
    """One logical field of a record: its can.yaml key, the record attribute, the physical
    quantity, whether the mapping must provide it, and whether the steering ratio applies
    (the DBC carries steering-wheel angle, the record road-wheel angle)."""
    key: str
    attr: str
    quantity: str            # angle, angular_rate, speed, accel, fraction, torque, pressure, bool
    required: bool = True
    ratio: bool = False


SCHEMA: dict[Kind, tuple[FieldDef, ...]] = {
    Kind.STEERING_COMMAND: (
        FieldDef("steering_wheel_angle", "road_wheel_angle", "angle", ratio=True),
        FieldDef("enable", "enable", "bool")),
    Kind.LONGITUDINAL_COMMAND: (
        FieldDef("throttle", "throttle", "fraction"),
        FieldDef("brake", "brake", "fraction"),
        FieldDef("accel", "accel", "accel", required=False),
        FieldDef("enable", "enable", "bool"),
        FieldDef("stop_request", "stop_request", "bool", required=False)),
    Kind.STEERING_ANGLE: (
        FieldDef("steering_wheel_angle", "road_wheel_angle", "angle", ratio=True),
        FieldDef("steering_wheel_rate", "road_wheel_rate", "angular_rate", required=False,
                 ratio=True),
        FieldDef("valid", "valid", "bool", required=False)),
    Kind.WHEEL_SPEEDS: tuple(FieldDef(w, w, "speed") for w in ("fl", "fr", "rl", "rr")),
    Kind.IMU: (
        FieldDef("a_x", "a_x", "accel"), FieldDef("a_y", "a_y", "accel"),
        FieldDef("yaw_rate", "yaw_rate", "angular_rate"),
        FieldDef("a_x_valid", "a_x_valid", "bool", required=False),
        FieldDef("a_y_valid", "a_y_valid", "bool", required=False),
        FieldDef("yaw_rate_valid", "yaw_rate_valid", "bool", required=False),
        FieldDef("brake_pressure", "brake_pressure", "pressure", required=False)),
    Kind.MDPS: (
        FieldDef("driver_torque", "driver_torque", "torque"),
        FieldDef("fault", "fault", "bool"),
        FieldDef("active", "active", "bool"),
        FieldDef("unavailable", "unavailable", "bool", required=False),
        FieldDef("driver_override", "driver_override", "bool", required=False),
        FieldDef("output_torque", "output_torque", "torque", required=False)),
    Kind.THROTTLE_STATUS: (
        FieldDef("throttle", "throttle", "fraction"),
        FieldDef("driver_pedal", "driver_pedal", "fraction", required=False),
        FieldDef("driver_pressed", "driver_pressed", "bool", required=False)),
    Kind.BRAKE_STATUS: (
        FieldDef("brake", "brake", "fraction"),
        FieldDef("driver_braking", "driver_braking", "bool"),
        FieldDef("standstill", "standstill", "bool", required=False),
        FieldDef("brake_light", "brake_light", "bool", required=False),
        FieldDef("fault", "fault", "bool", required=False)),
}


@dataclass(frozen=True)
class _Field:
    fdef: FieldDef
    signal: Any                  # cantools Signal
    to_si: float                 # DBC physical value * to_si (/ ratio) = record value
    is_bool: bool


@dataclass(frozen=True)
class _Part:
    signal: str
    bits: int


class _MessageSpec:
    def __init__(self, cfg: MessageConfig, message: Any, ratio: float):
        self.cfg = cfg
        self.kind = cfg.kind
        self.message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended_id: bool = bool(message.is_extended_frame)
        self.length: int = message.length
        self.ratio = ratio
        self.record_type = RECORD_TYPES[cfg.kind]
        where = f"messages.{cfg.kind.value}"
        sigs = {s.name: s for s in message.signals}

        def part(name: str, what: str) -> _Part:
            if name not in sigs:
                raise ConfigError(f"{where}.{what}: no signal {name!r} in DBC message {self.name}")
            s = sigs[name]
            if s.scale != 1 or s.offset != 0 or s.is_signed or s.is_float:
                raise ConfigError(f"{where}.{what}: {name} must be an unsigned integer signal")
            return _Part(name, s.length)

        self.counter_parts = tuple(part(n, "counter") for n in cfg.counter)
        self.checksum_parts = tuple(part(n, "checksum") for n in cfg.checksum)
        self.counter_bits = sum(p.bits for p in self.counter_parts)
        self.checksum_bits = sum(p.bits for p in self.checksum_parts)
        if cfg.checksum_algorithm not in cks.ALGORITHMS:
            raise ConfigError(f"{where}.checksum_algorithm: unknown {cfg.checksum_algorithm!r} "
                              f"(known: {', '.join(cks.ALGORITHMS)})")
        if self.checksum_bits > cks.ALGORITHM_WIDTH[cfg.checksum_algorithm]:
            raise ConfigError(f"{where}.checksum: {self.checksum_bits} bits is wider than "
                              f"{cfg.checksum_algorithm} gives")
        schema = {f.key: f for f in SCHEMA[cfg.kind]}
        unknown = sorted(set(cfg.signals) - set(schema))
        if unknown:
            raise ConfigError(f"{where}.signals.{unknown[0]}: not a field of {cfg.kind.value} "
                              f"(fields: {', '.join(schema)})")
        self.fields: list[_Field] = []
        for key, fdef in schema.items():
            if key not in cfg.signals:
                if fdef.required:
                    raise ConfigError(f"{where}.signals: missing required field '{key}'")
                continue
            smap = cfg.signals[key]
            if smap.name not in sigs:
                raise ConfigError(f"{where}.signals.{key}: no signal {smap.name!r} in DBC "
                                  f"message {self.name}")
            sig = sigs[smap.name]
            if fdef.quantity == "bool":
                self.fields.append(_Field(fdef, sig, 1.0, True))
                continue
            unit = (smap.unit if smap.unit is not None else (sig.unit or "")).strip().lower()
            unit = unit.replace(" ", "")
            if unit not in UNIT_TO_SI:
                known = ", ".join(sorted(UNIT_TO_SI))
                raise ConfigError(f"{where}.signals.{key}: unknown unit {unit!r} of {smap.name} "
                                  f"(give 'unit:' in can.yaml; known: {known})")
            quantity, factor = UNIT_TO_SI[unit]
            if quantity != fdef.quantity and not (quantity == "unitless"
                                                  and fdef.quantity == "fraction"):
                raise ConfigError(f"{where}.signals.{key}: {smap.name} is in {unit!r} "
                                  f"({quantity}), expected a {fdef.quantity}")
            self.fields.append(_Field(fdef, sig, factor * smap.sign, False))
        # bits of the checksum field(s): raw max there, zero elsewhere
        raw = {s.name: 0 for s in message.signals}
        for p in self.checksum_parts:
            raw[p.signal] = (1 << p.bits) - 1
        mask = message.encode(raw, scaling=False, strict=False)
        self.keep_mask = bytes((~b) & 0xFF for b in mask)
        self.defaults = {s.name: _physical_zero(s) for s in message.signals}

    # -- helpers -------------------------------------------------------------------------------
    def split(self, value: int, parts: tuple[_Part, ...]) -> dict[str, int]:
        out, shift = {}, 0
        for p in parts:
            out[p.signal] = (value >> shift) & ((1 << p.bits) - 1)
            shift += p.bits
        return out

    def join(self, decoded: Mapping[str, Any], parts: tuple[_Part, ...]) -> int:
        value, shift = 0, 0
        for p in parts:
            value |= (int(decoded[p.signal]) & ((1 << p.bits) - 1)) << shift
            shift += p.bits
        return value

    def resolution(self, key: str) -> float:
        for f in self.fields:
            if f.fdef.key == key:
                res = abs(f.signal.scale * f.to_si)
                return res / self.ratio if f.fdef.ratio else res
        raise KeyError(f"{self.kind.value} has no mapped field {key!r}")

    def field_range(self, key: str) -> tuple[float, float]:
        """The record value range the DBC signal can carry (SI, ratio applied)."""
        for f in self.fields:
            if f.fdef.key == key:
                lo, hi = _signal_range(f.signal)
                a, b = lo * f.to_si, hi * f.to_si
                if f.fdef.ratio:
                    a, b = a / self.ratio, b / self.ratio
                return (min(a, b), max(a, b))
        raise KeyError(f"{self.kind.value} has no mapped field {key!r}")


def _signal_range(sig: Any) -> tuple[float, float]:
    if sig.minimum is not None and sig.maximum is not None:
        return float(sig.minimum), float(sig.maximum)
    if sig.is_signed:
        lo_raw, hi_raw = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo_raw, hi_raw = 0, (1 << sig.length) - 1
    a, b = lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset
    return min(a, b), max(a, b)


def _physical_zero(sig: Any) -> float:
    lo, hi = _signal_range(sig)
    return min(max(0.0, lo), hi)


def _clamp_physical(sig: Any, value: float) -> float:
    lo, hi = _signal_range(sig)
    return min(max(value, lo), hi)


class Codec:
    """Encode records to frames and decode frames to records, per the DBC and can.yaml."""

    def __init__(self, config: CanConfig, database: Any | None = None):
        self.config = config
        try:
            self.db = database if database is not None else cantools.database.load_file(
                str(config.dbc_path), strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ConfigError(f"cannot load DBC {config.dbc_path}: {exc}") from exc
        self.steering_ratio = config.steering_ratio
        self._specs: dict[Kind, _MessageSpec] = {}
        self._by_id: dict[tuple[int, bool], _MessageSpec] = {}
        for kind, mcfg in config.messages.items():
            try:
                message = self.db.get_message_by_name(mcfg.name)
            except KeyError:
                raise ConfigError(f"messages.{kind.value}.name: no message {mcfg.name!r} in "
                                  f"{config.dbc_path.name}") from None
            spec = _MessageSpec(mcfg, message, self.steering_ratio)
            self._specs[kind] = spec
            self._by_id[(spec.frame_id, spec.is_extended_id)] = spec

    @classmethod
    def from_config(cls, path: str | Path | None = None) -> "Codec":
        """A Codec from config/can.yaml (or ``path``) and the DBC it names."""
        return cls(load_can_config(path))

    # -- lookup --------------------------------------------------------------------------------
    def frame_id(self, kind: Kind) -> int:
        return self._specs[kind].frame_id

    def message_name(self, kind: Kind) -> str:
        return self._specs[kind].name

    def kind_of(self, arbitration_id: int, is_extended_id: bool = False) -> Kind | None:
        spec = self._by_id.get((arbitration_id, is_extended_id))
        return spec.kind if spec else None

    def rate_hz(self, kind: Kind) -> float:
        return self._specs[kind].cfg.rate_hz

    def period_s(self, kind: Kind) -> float:
        return self._specs[kind].cfg.period_s

    def timeout_s(self, kind: Kind) -> float:
        return self._specs[kind].cfg.timeout_s

    def counter_bits(self, kind: Kind) -> int:
        return self._specs[kind].counter_bits

    def resolution(self, kind: Kind, key: str) -> float:
        """SI resolution of a logical field (e.g. WHEEL_SPEEDS 'fl' -> 0.03125 km/h in m/s;
        STEERING_ANGLE 'steering_wheel_angle' -> 0.1 deg at the wheel, in road-wheel rad)."""
        return self._specs[kind].resolution(key)

    def field_range(self, kind: Kind, key: str) -> tuple[float, float]:
        return self._specs[kind].field_range(key)

    def mapped_fields(self, kind: Kind) -> tuple[str, ...]:
        return tuple(f.fdef.key for f in self._specs[kind].fields)

    def dbc_message(self, kind: Kind) -> Any:
        """The cantools Message behind a kind (for tools and tests)."""
        return self._specs[kind].message

    # -- encode --------------------------------------------------------------------------------
    def encode(self, record: Record, counter: int, timestamp: float = 0.0) -> Frame:
        """Frame for a record (any kind), with its counter and checksum."""
        kind = type(record).KIND
        spec = self._specs[kind]
        values = dict(spec.defaults)
        for f in spec.fields:
            v = getattr(record, f.fdef.attr)
            if f.is_bool:
                values[f.signal.name] = 1 if v else 0
                continue
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"{kind.value}.{f.fdef.attr}: not finite ({v})")
            if f.fdef.ratio:
                v *= self.steering_ratio
            values[f.signal.name] = _clamp_physical(f.signal, v / f.to_si)
        return self._finish(spec, values, counter, timestamp)

    def encode_signals(self, kind: Kind, values: Mapping[str, float], counter: int,
                       timestamp: float = 0.0) -> Frame:
        """Frame from DBC signal values (physical, DBC units) by signal name; unnamed signals
        are zero (or their range's nearest value to zero); counter and checksum are filled."""
        spec = self._specs[kind]
        merged = dict(spec.defaults)
        for name, v in values.items():
            if name not in merged:
                raise KeyError(f"{spec.name} has no signal {name!r}")
            merged[name] = v
        return self._finish(spec, merged, counter, timestamp)

    def _finish(self, spec: _MessageSpec, values: dict[str, Any], counter: int,
                timestamp: float) -> Frame:
        values.update(spec.split(int(counter) % (1 << spec.counter_bits), spec.counter_parts))
        values.update(spec.split(0, spec.checksum_parts))
        zeroed = spec.message.encode(values, scaling=True, padding=False, strict=True)
        value = cks.frame_checksum(spec.cfg.checksum_algorithm, spec.frame_id, zeroed,
                                   spec.checksum_bits, spec.is_extended_id)
        values.update(spec.split(value, spec.checksum_parts))
        data = spec.message.encode(values, scaling=True, padding=False, strict=True)
        return Frame(spec.frame_id, bytes(data), float(timestamp), spec.is_extended_id)

    def encode_steering(self, angle: float, enable: bool, counter: int, *,
                        steering_wheel: bool = False, timestamp: float = 0.0) -> Frame:
        """Steering-angle request. ``angle`` in rad: road wheel (default), or steering wheel
        with ``steering_wheel=True`` (divided by the steering ratio)."""
        road = angle / self.steering_ratio if steering_wheel else angle
        return self.encode(SteeringCommand(road, bool(enable)), counter, timestamp)

    def encode_longitudinal(self, throttle: float, brake: float, counter: int, *,
                            accel: float = 0.0, enable: bool = True, stop_request: bool = False,
                            timestamp: float = 0.0) -> Frame:
        return self.encode(LongitudinalCommand(throttle, brake, accel, bool(enable),
                                               bool(stop_request)), counter, timestamp)

    # -- decode --------------------------------------------------------------------------------
    def decode(self, arbitration_id: int, data: bytes, timestamp: float = 0.0,
               is_extended_id: bool = False) -> DecodeResult:
        """Record of a frame, or the reason it is not one. Never raises."""
        try:
            return self._decode(arbitration_id, data, timestamp, is_extended_id)
        except Exception as exc:  # noqa: BLE001 - decode must not raise, whatever the input
            try:
                aid = int(arbitration_id)
            except Exception:  # noqa: BLE001
                aid = -1
            return DecodeError(DecodeErrorReason.INVALID_INPUT, aid, _safe_time(timestamp),
                               detail=f"{type(exc).__name__}: {exc}")

    def decode_frame(self, frame: Frame) -> DecodeResult:
        return self.decode(frame.arbitration_id, frame.data, frame.timestamp, frame.is_extended_id)

    def _decode(self, arbitration_id: int, data: bytes, timestamp: float,
                is_extended_id: bool) -> DecodeResult:
        ts = _safe_time(timestamp)
        if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int):
            return DecodeError(DecodeErrorReason.INVALID_INPUT, -1, ts,
                               detail=f"arbitration id {arbitration_id!r} is not an int")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            return DecodeError(DecodeErrorReason.INVALID_INPUT, arbitration_id, ts,
                               detail=f"data of type {type(data).__name__} is not bytes")
        data = bytes(data)
        spec = self._by_id.get((arbitration_id, bool(is_extended_id)))
        if spec is None:
            return DecodeError(DecodeErrorReason.UNKNOWN_ID, arbitration_id, ts)
        if len(data) != spec.length:
            return DecodeError(DecodeErrorReason.WRONG_LENGTH, arbitration_id, ts, spec.kind,
                               spec.name, detail=f"{len(data)} bytes, DBC says {spec.length}")
        try:
            raw = spec.message.decode(data, decode_choices=False, scaling=True,
                                      allow_truncated=False)
        except Exception as exc:  # noqa: BLE001
            return DecodeError(DecodeErrorReason.SIGNAL_ERROR, arbitration_id, ts, spec.kind,
                               spec.name, detail=f"{type(exc).__name__}: {exc}")
        counter = spec.join(raw, spec.counter_parts)
        got = spec.join(raw, spec.checksum_parts)
        zeroed = bytes(b & m for b, m in zip(data, spec.keep_mask))
        want = cks.frame_checksum(spec.cfg.checksum_algorithm, spec.frame_id, zeroed,
                                  spec.checksum_bits, spec.is_extended_id)
        if got != want:
            return DecodeError(DecodeErrorReason.BAD_CHECKSUM, arbitration_id, ts, spec.kind,
                               spec.name, counter, detail=f"checksum {got}, expected {want}")
        kwargs: dict[str, Any] = {}
        for f in spec.fields:
            v = raw[f.signal.name]
            if f.is_bool:
                kwargs[f.fdef.attr] = bool(v)
                continue
            v = float(v) * f.to_si
            if f.fdef.ratio:
                v /= self.steering_ratio
            kwargs[f.fdef.attr] = v
        record = spec.record_type(**kwargs)
        return Decoded(spec.kind, spec.name, arbitration_id, ts, counter, record)


def _safe_time(timestamp: Any) -> float:
    try:
        t = float(timestamp)
    except (TypeError, ValueError):
        return float("nan")
    return t


def record_fields(kind: Kind) -> tuple[str, ...]:
    """Attribute names of the record type of a kind."""
    return tuple(f.name for f in fields(RECORD_TYPES[kind]))


# -- python-can helpers ---------------------------------------------------------------------------
def to_can_message(frame: Frame, channel: Any = None) -> Any:
    """python-can Message for a Frame."""
    import can  # python-can; imported here so the codec itself does not need it
    return can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id,
                       is_extended_id=frame.is_extended_id, data=frame.data,
                       dlc=len(frame.data), channel=channel, is_rx=False)


def from_can_message(message: Any) -> Frame:
    """Frame from a python-can Message (error and remote frames give empty data)."""
    data = b"" if (message.is_error_frame or message.is_remote_frame) else bytes(message.data)
    return Frame(int(message.arbitration_id), data, float(message.timestamp),
                 bool(message.is_extended_id))
