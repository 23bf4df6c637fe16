"""Mock vehicle core: follows fresh, valid command frames; releases on timeout; reports
faults and driver input; sends feedback at the DBC rates."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from opm_control.can import Codec, Decoded, Kind
from opm_control.can.checksum import CounterGen
from opm_control.vehicle import MockVehicle, VehicleParams

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
CODEC = Codec.from_config(CONFIG_DIR / "can.yaml")
P = VehicleParams.load(CONFIG_DIR / "vehicle.yaml")


class Sender:
    """Sends command frames like the bridge would, at their rates."""

    def __init__(self, mock: MockVehicle):
        self.mock = mock
        self.c = {k: CounterGen() for k in (Kind.STEERING_COMMAND, Kind.LONGITUDINAL_COMMAND)}

    def run(self, seconds, angle=0.0, enable=True, throttle=0.0, brake=0.0, long_enable=True,
            send=True, mutate=None):
        m = self.mock
        for _ in range(int(round(seconds / m.dt))):
            k = int(round(m.t / m.dt))
            if send and k % 2 == 0:      # 100 Hz at a 200 Hz model
                f = CODEC.encode_steering(angle, enable, self.c[Kind.STEERING_COMMAND]())
                m.receive(mutate(f) if mutate else f)
            if send and k % 4 == 0:      # 50 Hz
                f = CODEC.encode_longitudinal(throttle, brake, self.c[Kind.LONGITUDINAL_COMMAND](),
                                              enable=long_enable)
                m.receive(mutate(f) if mutate else f)
            m.step()
            m.feedback_frames()
        return m.state


@pytest.fixture
def mock():
    return MockVehicle(CODEC, P)


def test_follows_steering_and_throttle(mock):
    s = Sender(mock).run(3.0, angle=0.1, throttle=0.3)
    assert mock.mdps_active
    assert s.steering_angle == pytest.approx(0.1, abs=1e-3)
    assert s.vx > 1.0 and s.throttle == pytest.approx(0.3, abs=0.02)


def test_disabled_commands_do_not_actuate(mock):
    s = Sender(mock).run(2.0, angle=0.1, enable=False, throttle=0.3, long_enable=False)
    assert not mock.mdps_active and s.steering_angle == 0.0 and s.standstill


def test_command_timeout_releases_the_actuators(mock):
    snd = Sender(mock)
    snd.run(2.0, angle=0.1, throttle=0.3)
    snd.run(CODEC.timeout_s(Kind.STEERING_COMMAND) - 0.01, send=False)
    assert mock.mdps_active                                    # still within the timeout
    snd.run(CODEC.timeout_s(Kind.LONGITUDINAL_COMMAND) + 0.01, send=False)
    assert not mock.mdps_active and mock.actuator_command().throttle == 0.0


def test_bad_checksum_frames_are_not_used(mock):
    def corrupt(f):
        data = bytearray(f.data)
        data[-1] ^= 0x10
        return type(f)(f.arbitration_id, bytes(data), f.timestamp)
    s = Sender(mock).run(1.0, angle=0.1, throttle=0.5, mutate=corrupt)
    assert mock.rejected > 0 and mock.steer_cmd is None and s.standstill


def test_mdps_fault_and_driver_torque_release_steering_and_are_reported(mock):
    snd = Sender(mock)
    snd.run(0.5, angle=0.05)
    assert mock.mdps_active
    mock.faults.mdps = True
    snd.run(0.05, angle=0.05)
    assert not mock.mdps_active
    rec = CODEC.decode_frame(CODEC.encode(mock.feedback_records([Kind.MDPS])[Kind.MDPS], 0)).record
    assert rec.fault and not rec.active
    mock.faults.mdps = False
    mock.driver.torque = P.mdps.override_torque + 0.5
    snd.run(0.05, angle=0.05)
    rec = mock.feedback_records([Kind.MDPS])[Kind.MDPS]
    assert not mock.mdps_active and rec.driver_override and rec.driver_torque > 0


def test_brake_beats_throttle_on_the_vehicle_side(mock):
    snd = Sender(mock)
    snd.run(0.2, throttle=0.5)
    mock.driver.brake_pedal = 0.2
    cmd = mock.actuator_command()
    assert cmd.throttle == 0.0 and cmd.brake == pytest.approx(0.2)


def test_feedback_rates_and_content(mock):
    mock.reset(vx=10.0)
    counts: Counter = Counter()
    decoded = {}
    for _ in range(int(round(1.0 / mock.dt))):
        mock.step()
        for f in mock.feedback_frames():
            r = CODEC.decode_frame(f)
            assert isinstance(r, Decoded)
            counts[r.kind] += 1
            decoded[r.kind] = r
    for kind in decoded:
        assert counts[kind] == pytest.approx(CODEC.rate_hz(kind), abs=1), kind
    assert len(decoded) == 6
    ws = decoded[Kind.WHEEL_SPEEDS].record
    assert ws.mean == pytest.approx(mock.state.vx, abs=0.1)
    imu = decoded[Kind.IMU].record
    assert imu.a_x == pytest.approx(mock.state.a_x, abs=0.3)
    assert decoded[Kind.BRAKE_STATUS].record.standstill is False


def test_counters_roll_per_message(mock):
    seen = {}
    for _ in range(100):
        mock.step()
        for f in mock.feedback_frames():
            r = CODEC.decode_frame(f)
            if r.kind in seen:
                assert r.counter == (seen[r.kind] + 1) % 16
            seen[r.kind] = r.counter


def test_gnss_at_its_rate(mock):
    n = 0
    for _ in range(int(round(1.0 / mock.dt))):
        mock.step()
        n += mock.gnss() is not None
    assert n == pytest.approx(P.sensors.gnss.rate_hz, abs=1)


def test_actuator_delay_shifts_the_response_by_the_dead_time():
    """The same throttle step with and without 50 ms of dead time: the delayed car's throttle
    is the undelayed one's of 50 ms before, and nothing moves during the dead time."""
    delay = 0.05
    plain, late = MockVehicle(CODEC, P), MockVehicle(CODEC, P, actuator_delay=delay)
    trace = {}
    for name, m in (("plain", plain), ("late", late)):
        s, out = Sender(m), []
        for _ in range(40):                    # 40 x 10 ms
            out.append(s.run(0.01, throttle=0.4).throttle)
        trace[name] = out
    n = int(round(delay / 0.01))
    assert trace["late"][:n - 1] == [0.0] * (n - 1)
    assert trace["plain"][5] > 0.01
    for k in range(n, 40):
        assert trace["late"][k] == pytest.approx(trace["plain"][k - n], abs=2e-3), k
    with pytest.raises(ValueError, match="actuator_delay"):
        MockVehicle(CODEC, P, actuator_delay=-0.1)
