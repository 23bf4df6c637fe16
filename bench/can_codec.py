"""Decode/encode throughput of the CAN codec, as JSON on stdout.

    .venv/bin/python bench/can_codec.py [--seconds 0.5]

For each message: frames per second decoded (valid frames, with checksum check) and
encoded; plus random garbage frames decoded (the never-raise path) and the full receive
path (decode + RxMonitor). A bridge receives 500 feedback frames/s (can.yaml rates). Prints
its targets (judge()) beside the figures and exits 1 when one is missed.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from opm_control.can import COMMAND_KINDS, FEEDBACK_KINDS, Codec, RxMonitor  # noqa: E402
from opm_control.can.records import (BrakeStatus, ImuFeedback, LongitudinalCommand,  # noqa: E402
                                     MdpsStatus, SteeringAngle, SteeringCommand,
                                     ThrottleStatus, WheelSpeeds)
from opm_control.paths import config_path  # noqa: E402

SAMPLES = {
    "steering_command": SteeringCommand(0.1, True),
    "longitudinal_command": LongitudinalCommand(0.3, 0.0, 0.5, True),
    "steering_angle": SteeringAngle(-0.05, 0.1),
    "wheel_speeds": WheelSpeeds(10.0, 10.1, 9.9, 10.0),
    "imu": ImuFeedback(0.4, -1.2, 0.1),
    "mdps": MdpsStatus(0.5, False, True),
    "throttle_status": ThrottleStatus(0.2),
    "brake_status": BrakeStatus(0.0, False),
}


def rate(fn, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while True:
        for _ in range(200):
            fn()
        n += 200
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=0.3, help="per measurement")
    ap.add_argument("--can-yaml", default=None, help="default: config_path('can.yaml')")
    args = ap.parse_args()
    codec = Codec.from_config(args.can_yaml or config_path("can.yaml"))
    out: dict[str, object] = {"python": sys.version.split()[0], "messages": {}}
    for kind in COMMAND_KINDS + FEEDBACK_KINDS:
        record = SAMPLES[kind.value]
        frame = codec.encode(record, 3)
        out["messages"][kind.value] = {
            "name": codec.message_name(kind),
            "decode_per_s": round(rate(lambda: codec.decode_frame(frame), args.seconds)),
            "encode_per_s": round(rate(lambda: codec.encode(record, 3), args.seconds)),
        }
    rng = random.Random(0)
    ids = [codec.frame_id(k) for k in COMMAND_KINDS + FEEDBACK_KINDS] + [0x123, 0x7FF]
    garbage = [(rng.choice(ids), bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
               for _ in range(1000)]
    it = iter(range(10 ** 12))
    out["garbage_decode_per_s"] = round(rate(
        lambda: codec.decode(*garbage[next(it) % 1000]), args.seconds))
    mon = RxMonitor.for_codec(codec, FEEDBACK_KINDS)
    frames = [codec.encode(SAMPLES[k.value], c) for c in range(16) for k in FEEDBACK_KINDS]
    it2 = iter(range(10 ** 12))

    def rx() -> None:
        i = next(it2)
        mon.feed(codec.decode_frame(frames[i % len(frames)]), i * 1e-3)
    out["receive_path_per_s"] = round(rate(rx, args.seconds))
    out["feedback_load_per_s"] = sum(codec.rate_hz(k) for k in FEEDBACK_KINDS)
    out["targets"], out["targets_missed"] = judge(out, codec)
    print(json.dumps(out, indent=2))
    return 1 if out["targets_missed"] else 0


#: Throughput against what the bus needs of it (can.yaml's rates): at least this many times
#: over, so the codec is never what falls behind on the bridge's or the mock's 10 ms slots.
HEADROOM = 10.0


def judge(out: dict, codec: Codec) -> tuple[dict, list[str]]:
    """The targets and the ones missed: each message decoded and encoded at HEADROOM times
    its own rate, the whole receive path (decode + RxMonitor) and garbage at HEADROOM times
    the feedback load."""
    load = out["feedback_load_per_s"]
    targets = {"per_message_x_rate": HEADROOM, "receive_path_per_s": HEADROOM * load,
               "garbage_decode_per_s": HEADROOM * load}
    missed = []
    for kind in COMMAND_KINDS + FEEDBACK_KINDS:
        m, need = out["messages"][kind.value], HEADROOM * codec.rate_hz(kind)
        for key in ("decode_per_s", "encode_per_s"):
            if not m[key] >= need:
                missed.append(f"{kind.value} {key} {m[key]} < {need:g}")
    for key in ("receive_path_per_s", "garbage_decode_per_s"):
        if not out[key] >= targets[key]:
            missed.append(f"{key} {out[key]} < {targets[key]:g}")
    return targets, missed


if __name__ == "__main__":
    raise SystemExit(main())
