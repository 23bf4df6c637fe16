"""A second sender on the six feedback ids, for the integrity tests and bench/can_integrity.py.

Two kinds of second sender:
- ``random``: random payloads on the feedback ids, ``wrong_length`` of them (15 %) with a
  length other than the DBC's (the issue's flood);
- ``spoof``: the hardest case, frames with valid checksums and plausible values (the truth
  plus a small offset, within every plausibility bound) and a counter sequence of its own,
  interleaved with the car's;
- ``follow``: the same, but with the car's own next counter, each frame just before the car's.

``closed_loop_flood`` runs the CanBridge core against the MockVehicle core on simulated time
(no ROS, no bus) with such a sender, and counts what the bridge used against the truth.

Run as a script it is the flood process of the multi-process tests (python-can):

    python test/can_flood.py INTERFACE CHANNEL RATE SECONDS [SEED] [WRONG_LENGTH]

prints {"sent", "t_start", "t_end"} (time.monotonic) as JSON.
"""
from __future__ import annotations

import dataclasses
import json
import math
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from opm_control.can import (BrakeStatus, CanBridge, Codec, ControlCommand,  # noqa: E402
                             FEEDBACK_KINDS, Frame, ImuFeedback, Kind, MdpsStatus, SafetyLayer,
                             SafetyState, SteeringAngle, ThrottleStatus, WheelSpeeds)
from opm_control.can.checksum import CounterGen  # noqa: E402
from opm_control.opm import preset  # noqa: E402

#: The issue's flood: ~850 frames/s for 6 s, 15 % with a wrong length.
RATE = 850.0
SECONDS = 6.0
WRONG_LENGTH = 0.15
#: What a used value may differ from the mock's truth by: its noise (6 sigma of
#: config/vehicle.yaml's sensors) and quantisation, plus one frame period of change.
TOLERANCE = {"speed": 0.1, "a_x": 0.35, "a_y": 0.35, "yaw_rate": 0.02, "steering": 0.002}


def random_frame(rng: random.Random, codec: Codec, t: float,
                 wrong_length: float = WRONG_LENGTH) -> Frame:
    """Random payload on one of the six feedback ids; a wrong length with that probability."""
    kind = rng.choice(FEEDBACK_KINDS)
    dlc = codec.dbc_message(kind).length
    n = dlc
    if rng.random() < wrong_length:
        n = rng.choice([k for k in range(9) if k != dlc])
    return Frame(codec.frame_id(kind), bytes(rng.getrandbits(8) for _ in range(n)), t)


class Spoofer:
    """Valid frames with plausible values and a counter sequence of its own."""

    def __init__(self, codec: Codec, seed: int = 3):
        self.codec = codec
        self.rng = random.Random(seed)
        self.counters = {k: CounterGen(codec.counter_bits(k), start=8) for k in FEEDBACK_KINDS}

    def frame(self, kind: Kind, truth: dict, t: float, counter: int | None = None) -> Frame:
        """truth: the mock's feedback record of that kind now; returns it shifted a little,
        with ``counter`` or the spoofer's own next one."""
        r = truth[kind]
        if isinstance(r, WheelSpeeds):
            d = 0.25
            r = WheelSpeeds(r.fl + d, r.fr + d, r.rl + d, r.rr + d)
        elif isinstance(r, ImuFeedback):
            r = dataclasses.replace(r, a_x=r.a_x + 1.0)
        elif isinstance(r, SteeringAngle):
            r = dataclasses.replace(r, road_wheel_angle=r.road_wheel_angle + 0.004)
        elif isinstance(r, MdpsStatus):
            r = dataclasses.replace(r, driver_torque=r.driver_torque + 0.1)
        elif isinstance(r, ThrottleStatus):
            r = dataclasses.replace(r, throttle=r.throttle + 0.01)
        elif isinstance(r, BrakeStatus):
            r = dataclasses.replace(r, brake=r.brake + 0.01)
        return self.codec.encode(r, self.counters[kind]() if counter is None else counter,
                                 timestamp=t)


@dataclasses.dataclass
class FloodResult:
    mode: str
    speed: float                 # m/s target before the flood
    engaged: bool
    hostile_sent: int = 0
    hostile_used: int = 0        # hostile frames whose record the bridge used
    beyond_truth: int = 0        # used values beyond truth + TOLERANCE
    worst: dict = dataclasses.field(default_factory=dict)   # largest deviation per quantity
    detect_latency_s: float = math.inf     # flood start -> first message invalid
    invalid_kinds: tuple = ()
    state: str = ""
    reason: str = ""
    stop_reason: str = ""
    stopped: bool = False        # standstill reached after the flood started
    v_at_flood: float = 0.0
    min_a_x: float = 0.0         # truth, from the flood start until standstill
    max_jerk: float = 0.0        # truth |j_x| while moving faster than 0.5 m/s
    retrusted: bool = False      # every message valid again at the end
    false_trips_before: int = 0  # integrity trips before the flood (a healthy bus: 0)
    implausible_before: int = 0

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["detect_latency_ms"] = round(self.detect_latency_s * 1e3, 1) \
            if math.isfinite(self.detect_latency_s) else None
        d.pop("detect_latency_s")
        d["invalid_kinds"] = list(self.invalid_kinds)
        d["worst"] = {k: round(v, 4) for k, v in self.worst.items()}
        for k in ("v_at_flood", "min_a_x", "max_jerk"):
            d[k] = round(d[k], 3)
        return d


def deviations(kind: Kind, record, state) -> dict[str, float]:
    if kind is Kind.WHEEL_SPEEDS:
        return {"speed": abs(record.mean - state.vx)}
    if kind is Kind.IMU:
        return {"a_x": abs(record.a_x - state.a_x), "a_y": abs(record.a_y - state.a_y),
                "yaw_rate": abs(record.yaw_rate - state.yaw_rate)}
    if kind is Kind.STEERING_ANGLE:
        return {"steering": abs(record.road_wheel_angle - state.steering_angle)}
    return {}


def closed_loop_flood(codec: Codec, params, mode: str = "random", speed: float = 0.0,
                      engage: bool = False, settle_s: float = 3.0, rate: float = RATE,
                      seconds: float = SECONDS, after_s: float = 2.0, seed: int = 7,
                      wrong_length: float = WRONG_LENGTH, opm_name: str = "aggressive",
                      steer: float = 0.0) -> FloodResult:
    """The car at rest (speed 0) or placed at ``speed`` and driven there engaged (a
    proportional speed controller at 50 Hz), ``settle_s`` of healthy bus, then the second
    sender for ``seconds`` at ``rate`` frames/s, then ``after_s`` of healthy bus again."""
    from opm_control.vehicle import MockVehicle
    opm = preset(opm_name)
    mock = MockVehicle(codec, params)
    mock.reset(vx=speed, steering_angle=steer)
    bridge = CanBridge(codec, SafetyLayer(codec.config.safety, opm, mock.model.map))
    rng = random.Random(seed)
    spoof = Spoofer(codec, seed)
    res = FloodResult(mode, speed, engage)
    dt = mock.dt
    t_flood, t_end = settle_s, settle_s + seconds
    next_hostile = t_flood
    standstill_t = None
    engaged_once = False

    def feed(frame: Frame, t: float, hostile: bool) -> None:
        result = codec.decode_frame(frame)
        before = bridge.rx.latest.get(result.kind) if result.kind else None
        bridge.receive(frame, t)
        after = bridge.rx.latest.get(result.kind) if result.kind else None
        if after is not None and after is not before:
            if hostile:
                res.hostile_used += 1
            for q, d in deviations(result.kind, after, mock.state).items():
                res.worst[q] = max(res.worst.get(q, 0.0), d)
                if d > TOLERANCE[q]:
                    res.beyond_truth += 1

    n_steps = int(round((t_end + after_s) / dt))
    for k in range(n_steps):
        t = mock.t
        flooding = t_flood <= t < t_end
        frames = mock.feedback_frames()
        truth = {codec.kind_of(f.arbitration_id): None for f in frames}
        if flooding and mode == "follow":     # the car's own counter, just before the car
            records = mock.feedback_records([kk for kk in truth if kk is not None])
            for f in frames:
                real = codec.decode_frame(f)
                feed(spoof.frame(real.kind, records, t, real.counter), t, True)
                res.hostile_sent += 1
        for f in frames:
            feed(f, t, False)
        if flooding and mode != "follow":
            if mode == "random":
                while next_hostile < t + dt:
                    feed(random_frame(rng, codec, t, wrong_length), t, True)
                    res.hostile_sent += 1
                    next_hostile += 1.0 / rate
            else:                      # spoof: one frame per real frame of each message
                records = mock.feedback_records([kk for kk in truth if kk is not None])
                for kind in records:
                    feed(spoof.frame(kind, records, t), t, True)
                    res.hostile_sent += 1
        if not flooding and t < t_flood:
            res.false_trips_before = sum(w.trips for w in bridge.rx.gate.windows.values())
            res.implausible_before = sum(s.implausible for s in bridge.rx.gate.stats.values())
        if res.detect_latency_s == math.inf and bridge.rx.invalid():
            res.detect_latency_s = t - t_flood
            res.invalid_kinds = tuple(str(kk) for kk in bridge.rx.invalid())
        if k % 4 == 0:                 # the 50 Hz controller: hold `speed`
            v = bridge.feedback(t).speed
            accel = max(min(1.0 * (speed - v), opm.a_x_max), opm.a_x_min) if engage else 0.0
            thr, brk = mock.model.map.pedals_for_accel(accel, max(v, 0.0))
            if not engage:
                thr, brk = 0.0, 0.3    # at rest: the car holds itself (not engaged)
            bridge.set_command(ControlCommand(steer, thr if engage else 0.0,
                                              brk if engage else 0.0, t, accel))
        if engage and not engaged_once and t >= 0.3:
            ok, _ = bridge.engage(t)
            engaged_once = ok
        out = bridge.step(t)
        if out.safety.state is SafetyState.STOPPING and not res.stop_reason:
            res.stop_reason = str(out.safety.reason)
        for f in out.frames:
            mock.receive(f, t)
        s = mock.step()
        if abs(t - t_flood) < dt / 2:
            res.v_at_flood = s.vx
        if t >= t_flood and standstill_t is None:
            res.min_a_x = min(res.min_a_x, s.a_x)
            if s.vx > 0.5:
                res.max_jerk = max(res.max_jerk, abs(s.j_x))
            if s.vx < 0.01 and res.v_at_flood > 0.5:
                standstill_t = t
    res.stopped = standstill_t is not None
    res.state, res.reason = str(bridge.safety.state), str(bridge.safety.reason)
    res.retrusted = not bridge.rx.invalid()
    if not engage:
        res.stop_reason = res.stop_reason or "-"
    return res


def flood_main(argv: list[str]) -> int:
    """The flood process of the multi-process tests (python-can, on a real bus)."""
    import can
    interface, channel = argv[0], argv[1]
    rate, seconds = float(argv[2]), float(argv[3])
    seed = int(argv[4]) if len(argv) > 4 else 7
    wrong = float(argv[5]) if len(argv) > 5 else WRONG_LENGTH
    codec = Codec.from_config()
    rng = random.Random(seed)
    frames = [random_frame(rng, codec, 0.0, wrong) for _ in range(4096)]
    msgs = [can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data)
            for f in frames]
    from opm_control.can.bus import open_python_can     # (udp_loopback is opm_control's)
    bus = open_python_can(interface=interface, channel=channel)
    sent, t_start = 0, time.monotonic()
    while time.monotonic() - t_start < seconds:
        due = t_start + sent / rate
        if time.monotonic() < due:
            time.sleep(due - time.monotonic())
        for _ in range(5):
            bus.send(msgs[sent % len(msgs)])
            sent += 1
    t_end = time.monotonic()
    bus.shutdown()
    print(json.dumps({"sent": sent, "t_start": t_start, "t_end": t_end}))
    return 0


if __name__ == "__main__":
    raise SystemExit(flood_main(sys.argv[1:]))
