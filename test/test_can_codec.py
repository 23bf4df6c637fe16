"""DBC and codec: layout after the brief, round trips, robustness of decode, checksums."""
from __future__ import annotations

import math
from dataclasses import fields, replace
from pathlib import Path

import can
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from opm_control.can import (COMMAND_KINDS, FEEDBACK_KINDS, Codec, ConfigError, Decoded,
                             DecodeError, DecodeErrorReason, Kind, crc8_j1850,
                             from_can_message, load_can_config, nibble_sum, parse_can_config,
                             to_can_message)
from opm_control.can.codec import SCHEMA
from opm_control.can.records import (RECORD_TYPES, BrakeStatus, ImuFeedback, LongitudinalCommand,
                                     MdpsStatus, SteeringAngle, SteeringCommand, ThrottleStatus,
                                     WheelSpeeds)
from opm_control.paths import config_path

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"   # the checkout's config/
CAN_YAML = CONFIG_DIR / "can.yaml"

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.from_config(CAN_YAML)


CODEC = Codec.from_config(CAN_YAML)     # for strategies built at import time


# -- the DBC as the brief asks ---------------------------------------------------------------
def test_feedback_frames_follow_hyundai_ids_and_scales(codec):
    sas = codec.dbc_message(Kind.STEERING_ANGLE)
    assert (sas.name, sas.frame_id) == ("SAS11", 0x2B0)
    angle = sas.get_signal_by_name("SAS_Angle")
    assert angle.scale == pytest.approx(0.1) and angle.is_signed and angle.unit == "deg"
    whl = codec.dbc_message(Kind.WHEEL_SPEEDS)
    assert (whl.name, whl.frame_id) == ("WHL_SPD11", 902)
    for w in ("FL", "FR", "RL", "RR"):
        s = whl.get_signal_by_name(f"WHL_SPD_{w}")
        assert s.scale == pytest.approx(0.03125) and s.unit == "km/h"


def test_every_message_has_a_4bit_counter_and_a_checksum(codec):
    for kind in COMMAND_KINDS + FEEDBACK_KINDS:
        assert codec.counter_bits(kind) == 4, kind
        mc = codec.config.messages[kind]
        assert mc.checksum and mc.checksum_algorithm in ("crc8_j1850", "nibble_sum")


def test_rates_in_can_yaml_match_the_dbc_cycle_times(codec):
    for kind in COMMAND_KINDS + FEEDBACK_KINDS:
        cycle_ms = codec.dbc_message(kind).cycle_time
        assert cycle_ms == pytest.approx(1000.0 / codec.rate_hz(kind)), kind
        assert codec.timeout_s(kind) > codec.period_s(kind), kind


def test_resolutions_in_si(codec):
    assert codec.resolution(Kind.WHEEL_SPEEDS, "rr") == pytest.approx(0.03125 / 3.6)
    assert codec.resolution(Kind.STEERING_ANGLE, "steering_wheel_angle") == pytest.approx(
        math.radians(0.1) / codec.steering_ratio)
    assert codec.resolution(Kind.IMU, "yaw_rate") == pytest.approx(math.radians(0.01))


def test_checksum_reference_values():
    assert crc8_j1850(b"123456789") == 0x4B        # CRC-8/SAE-J1850 check value
    assert nibble_sum(bytes([0x12, 0xF0])) == 15 - (1 + 2 + 15 + 0) % 16
    assert nibble_sum(bytes([0x94, 0x03])) == 15      # TCS13's id: nibbles sum to 0 mod 16


# -- round trips --------------------------------------------------------------------------------
def _raw_range(sig):
    lo = round((sig.minimum - sig.offset) / sig.scale)
    hi = round((sig.maximum - sig.offset) / sig.scale)
    return min(lo, hi), max(lo, hi)


def _signal_values(kind):
    msg = CODEC.dbc_message(kind)
    skip = set(CODEC.config.messages[kind].counter) | set(CODEC.config.messages[kind].checksum)
    strategies = {}
    for sig in msg.signals:
        if sig.name in skip:
            continue
        lo, hi = _raw_range(sig)
        strategies[sig.name] = st.integers(lo, hi).map(
            lambda raw, s=sig: raw * s.scale + s.offset)
    return st.fixed_dictionaries(strategies)


@pytest.mark.parametrize("kind", COMMAND_KINDS + FEEDBACK_KINDS, ids=str)
def test_every_signal_round_trips_over_its_range(kind):
    """frame -> record -> frame gives the same bytes, for any in-range value of every signal
    (so each mapped signal's conversion and the counter/checksum handling invert exactly)."""
    mapped = {CODEC.config.messages[kind].signals[k].name for k in CODEC.mapped_fields(kind)}

    @SETTINGS
    @given(values=_signal_values(kind), counter=st.integers(0, 15))
    def check(values, counter):
        values = {k: v for k, v in values.items() if k in mapped}
        frame = CODEC.encode_signals(kind, values, counter)
        got = CODEC.decode_frame(frame)
        assert isinstance(got, Decoded), got
        assert got.kind is kind and got.counter == counter
        again = CODEC.encode(got.record, counter)
        assert again.data == frame.data
        raw = CODEC.dbc_message(kind).decode(frame.data, decode_choices=False)
        for name, v in values.items():
            sig = CODEC.dbc_message(kind).get_signal_by_name(name)
            assert raw[name] == pytest.approx(v, abs=sig.scale / 2)

    check()


def _record_strategy(kind):
    kw = {}
    for fdef in SCHEMA[kind]:
        if fdef.key not in CODEC.mapped_fields(kind):
            continue
        if fdef.quantity == "bool":
            kw[fdef.attr] = st.booleans()
        else:
            lo, hi = CODEC.field_range(kind, fdef.key)
            kw[fdef.attr] = st.floats(lo, hi, allow_nan=False)
    return st.builds(RECORD_TYPES[kind], **kw)


@pytest.mark.parametrize("kind", COMMAND_KINDS + FEEDBACK_KINDS, ids=str)
def test_records_round_trip_within_half_a_resolution_step(kind):
    @SETTINGS
    @given(record=_record_strategy(kind), counter=st.integers(0, 15))
    def check(record, counter):
        got = CODEC.decode_frame(CODEC.encode(record, counter))
        assert isinstance(got, Decoded), got
        for fdef in SCHEMA[kind]:
            if fdef.key not in CODEC.mapped_fields(kind):
                continue
            want, have = getattr(record, fdef.attr), getattr(got.record, fdef.attr)
            if fdef.quantity == "bool":
                assert have == want
            else:
                assert have == pytest.approx(want, abs=0.5001 * CODEC.resolution(kind, fdef.key))

    check()


def test_steering_command_carries_steering_wheel_degrees(codec):
    frame = codec.encode_steering(math.radians(2.0), True, 7)        # road wheel 2 deg
    raw = codec.dbc_message(Kind.STEERING_COMMAND).decode(frame.data, decode_choices=False)
    assert raw["ACU_SteerAngleReq"] == pytest.approx(2.0 * codec.steering_ratio, abs=0.05)
    assert raw["ACU_SteerEnable"] == 1 and raw["ACU_SteerMsgCount"] == 7
    sw = codec.encode_steering(math.radians(30.0), True, 7, steering_wheel=True)
    back = codec.decode_frame(sw).record
    assert back.road_wheel_angle == pytest.approx(math.radians(30.0) / codec.steering_ratio,
                                                  abs=1e-4)


def test_longitudinal_command_fields(codec):
    frame = codec.encode_longitudinal(0.25, 0.0, 3, accel=0.8, enable=True, stop_request=True)
    rec = codec.decode_frame(frame).record
    assert rec == LongitudinalCommand(pytest.approx(0.25), 0.0, pytest.approx(0.8), True, True)


def test_out_of_range_values_are_clamped_and_non_finite_rejected(codec):
    rec = codec.decode_frame(codec.encode(WheelSpeeds(-1.0, 200.0, 5.0, 5.0), 0)).record
    assert rec.fl == 0.0 and rec.fr == pytest.approx(511.96875 / 3.6)
    with pytest.raises(ValueError):
        codec.encode(SteeringCommand(float("nan"), True), 0)


# -- decode never raises --------------------------------------------------------------------------
ALL_IDS = [CODEC.frame_id(k) for k in COMMAND_KINDS + FEEDBACK_KINDS]


@SETTINGS
@given(aid=st.one_of(st.sampled_from(ALL_IDS), st.integers(0, 0x1FFFFFFF)),
       data=st.binary(min_size=0, max_size=64), ext=st.booleans())
def test_random_frames_never_raise(aid, data, ext):
    got = CODEC.decode(aid, data, 1.0, ext)
    assert isinstance(got, (Decoded, DecodeError))
    if isinstance(got, Decoded):
        # a random frame that passes its checks must mean what it says: re-encoding its record
        # gives a frame that decodes to the same record (unused bits may differ)
        again = CODEC.decode(aid, CODEC.encode(got.record, got.counter).data, 1.0, ext)
        assert isinstance(again, Decoded) and again.record == got.record


@given(kind=st.sampled_from(COMMAND_KINDS + FEEDBACK_KINDS), cut=st.integers(0, 7))
@SETTINGS
def test_truncated_frames_are_wrong_length(kind, cut):
    frame = CODEC.encode(_default_record(kind), 1)
    data = frame.data[:cut] if cut < len(frame.data) else frame.data + b"\x00"
    got = CODEC.decode(frame.arbitration_id, data)
    assert isinstance(got, DecodeError) and got.reason is DecodeErrorReason.WRONG_LENGTH
    assert got.kind is kind


@pytest.mark.parametrize("bad", [None, "abc", 3.5, [1, 2, 3]])
def test_garbage_inputs_never_raise(codec, bad):
    got = codec.decode(0x2B0, bad)
    assert isinstance(got, DecodeError) and got.reason is DecodeErrorReason.INVALID_INPUT
    got = codec.decode(bad, b"\x00" * 5)
    assert isinstance(got, DecodeError)


def test_unknown_id_and_extended_id(codec):
    assert codec.decode(0x7FF, b"\x00" * 8).reason is DecodeErrorReason.UNKNOWN_ID
    frame = codec.encode(_default_record(Kind.STEERING_ANGLE), 0)
    got = codec.decode(frame.arbitration_id, frame.data, is_extended_id=True)
    assert got.reason is DecodeErrorReason.UNKNOWN_ID


# -- checksums catch corruption --------------------------------------------------------------------
def _default_record(kind):
    return {Kind.STEERING_COMMAND: SteeringCommand(0.1, True),
            Kind.LONGITUDINAL_COMMAND: LongitudinalCommand(0.3, 0.0, 0.5, True),
            Kind.STEERING_ANGLE: SteeringAngle(-0.05, 0.1),
            Kind.WHEEL_SPEEDS: WheelSpeeds(10.0, 10.1, 9.9, 10.0),
            Kind.IMU: ImuFeedback(0.4, -1.2, 0.1),
            Kind.MDPS: MdpsStatus(0.5, False, True),
            Kind.THROTTLE_STATUS: ThrottleStatus(0.2),
            Kind.BRAKE_STATUS: BrakeStatus(0.0, False)}[kind]


@pytest.mark.parametrize("kind", COMMAND_KINDS + FEEDBACK_KINDS, ids=str)
def test_every_single_bit_flip_is_a_bad_checksum(codec, kind):
    frame = codec.encode(_default_record(kind), 5)
    assert codec.decode_frame(frame).ok
    for bit in range(8 * len(frame.data)):
        data = bytearray(frame.data)
        data[bit // 8] ^= 1 << (bit % 8)
        got = codec.decode(frame.arbitration_id, bytes(data))
        assert isinstance(got, DecodeError) and got.reason is DecodeErrorReason.BAD_CHECKSUM, bit


def test_checksum_covers_the_id(codec):
    """A command frame replayed on the other command id (same length) does not pass."""
    steer = codec.encode(_default_record(Kind.STEERING_COMMAND), 2)
    got = codec.decode(codec.frame_id(Kind.LONGITUDINAL_COMMAND), steer.data)
    assert isinstance(got, DecodeError) and got.reason is DecodeErrorReason.BAD_CHECKSUM


def test_all_zero_frames_fail(codec):
    for kind in COMMAND_KINDS + FEEDBACK_KINDS:
        n = codec.dbc_message(kind).length
        got = codec.decode(codec.frame_id(kind), bytes(n))
        assert isinstance(got, DecodeError) and got.reason is DecodeErrorReason.BAD_CHECKSUM


def test_split_counter_of_wheel_speeds(codec):
    msg = codec.dbc_message(Kind.WHEEL_SPEEDS)
    for counter in range(16):
        frame = codec.encode(_default_record(Kind.WHEEL_SPEEDS), counter)
        raw = msg.decode(frame.data)
        assert raw["WHL_SPD_AliveCounter_LSB"] == counter & 3
        assert raw["WHL_SPD_AliveCounter_MSB"] == counter >> 2
        assert codec.decode_frame(frame).counter == counter


# -- python-can helpers -------------------------------------------------------------------------
def test_python_can_round_trip(codec):
    frame = replace(codec.encode(_default_record(Kind.IMU), 9), timestamp=12.5)
    msg = to_can_message(frame, channel="vcan0")
    assert isinstance(msg, can.Message) and not msg.is_extended_id and msg.dlc == 8
    assert from_can_message(msg) == frame
    err = can.Message(arbitration_id=frame.arbitration_id, is_error_frame=True,
                      is_extended_id=False)
    got = codec.decode_frame(from_can_message(err))
    assert got.reason is DecodeErrorReason.WRONG_LENGTH


# -- the mapping is configuration ---------------------------------------------------------------
def _doc():
    with open(CAN_YAML, encoding="utf-8") as f:
        return yaml.safe_load(f)


def test_sign_flip_and_unit_override_in_the_mapping(codec):
    doc = _doc()
    doc["messages"]["imu"]["signals"]["yaw_rate"] = {"name": "YAW_RATE", "sign": -1}
    doc["steering_ratio"] = 10.0
    flipped = Codec(parse_can_config(doc, base_dir=CONFIG_DIR))
    frame = codec.encode(ImuFeedback(0.0, 0.0, 0.2), 0)
    assert flipped.decode_frame(frame).record.yaw_rate == pytest.approx(-0.2, abs=1e-3)
    sas = codec.encode(SteeringAngle(0.1), 0)
    assert flipped.decode_frame(sas).record.road_wheel_angle == pytest.approx(0.15, abs=1e-3)


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["messages"]["imu"]["signals"].update(a_x="NOPE"), "NOPE"),
    (lambda d: d["messages"]["imu"].update(name="ESP99"), "ESP99"),
    (lambda d: d["messages"]["imu"]["signals"].update(a_x="YAW_RATE"), "expected a accel"),
    (lambda d: d["messages"]["mdps"]["signals"].pop("fault"), "fault"),
    (lambda d: d["messages"]["imu"].update(checksum_algorithm="md5"), "md5"),
    (lambda d: d["messages"]["imu"].update(counter="LAT_ACCEL"), "unsigned integer"),
    (lambda d: d["safety"].update(max_road_wheel_angle_deg=-1), "max_road_wheel_angle_deg"),
])
def test_bad_mapping_is_a_readable_config_error(mutate, match):
    doc = _doc()
    mutate(doc)
    with pytest.raises(ConfigError, match=match):
        Codec(parse_can_config(doc, base_dir=CONFIG_DIR))


def test_default_path_loads_the_same_config():
    """Codec.from_config() with no path reads the installed share (config_path)."""
    if not config_path("can.yaml").is_file():
        pytest.skip("package share has no can.yaml yet: run make install")
    assert load_can_config().messages == load_can_config(CAN_YAML).messages


def test_config_units_are_si():
    cfg = load_can_config(CAN_YAML)
    assert cfg.safety.max_road_wheel_angle_rad == pytest.approx(math.radians(32.0))
    assert cfg.safety.command_timeout_s == pytest.approx(0.1)
    assert set(cfg.required_feedback) == set(FEEDBACK_KINDS)
    assert all(f.name for f in fields(cfg.safety))


def test_si_values_land_in_dbc_units(codec):
    """Concrete unit conversions (a wrong factor applied both ways would pass a round trip)."""
    def raw(kind, record):
        return codec.dbc_message(kind).decode(codec.encode(record, 0).data, decode_choices=False)

    assert raw(Kind.WHEEL_SPEEDS, WheelSpeeds(10.0, 0, 0, 0))["WHL_SPD_FL"] == pytest.approx(
        36.0, abs=0.02)
    r = raw(Kind.IMU, ImuFeedback(1.5, -0.5, math.radians(10.0), brake_pressure=2.0e6))
    assert r["LONG_ACCEL"] == pytest.approx(1.5, abs=0.006)
    assert r["LAT_ACCEL"] == pytest.approx(-0.5, abs=0.006)
    assert r["YAW_RATE"] == pytest.approx(10.0, abs=0.006) and r["CYL_PRES"] == pytest.approx(20.0)
    r = raw(Kind.LONGITUDINAL_COMMAND, LongitudinalCommand(0.25, 0.0, -1.0, True))
    assert r["ACU_ThrottleReq"] == pytest.approx(25.0) and r["ACU_AccelReq"] == pytest.approx(-1.0)
    r = raw(Kind.MDPS, MdpsStatus(-1.25, True, False))
    assert r["CR_Mdps_StrColTq"] == pytest.approx(-1.25) and r["CF_Mdps_Def"] == 1
