"""CAN bridge timing, as one JSON object on stdout.

    .venv/bin/python bench/can_bridge.py [--seconds 3] [--no-real]

Exits 1 when a target is missed (judge(): the targets, from can.yaml, are printed beside the
figures, the missed ones in targets_missed).

core (in-process, no ROS): the CanBridge core at 100 Hz on absolute deadlines, as the node's
send thread runs it, with a reader thread feeding it the mock vehicle's feedback (500
frames/s) under a lock: command-to-frame latency (a new command to its encoded frames, the
compute part) and send jitter (|interval - 10 ms|), p50/p99/max; and decode throughput of the
receive path (decode + checks) for valid feedback and for random garbage.

real_run (root and `ip netns`): mock_vehicle and can_bridge as processes on udp_multicast in
a network namespace of its own (test/netns.py), a controller thread in the namespace
publishing /control/command at 50 Hz and toggling the steering target, and a python-can
sniffer on the bus: ACU_STEER_CMD send jitter from the frames' receive timestamps, and
command-to-frame latency from publishing a new target to the first frame moving towards it
(DDS, the bridge's wait for its next 10 ms tick, the bus). Plus the bridge's own figures from
/diagnostics. Skipped, with the reason, where namespaces are not available.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "test"))

import numpy as np  # noqa: E402

from opm_control.can import COMMAND_KINDS, CanBridge, ControlCommand, Frame, Kind  # noqa: E402
from opm_control.opm import preset  # noqa: E402
from opm_control.vehicle import LongitudinalMap, MockVehicle, VehicleParams  # noqa: E402

PERIOD = 0.01
GROUP = "239.74.163.2"


def stats_ms(values) -> dict[str, float]:
    if len(values) == 0:
        return {"n": 0}
    a = np.asarray(values, dtype=float) * 1e3
    return {"p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3),
            "n": int(a.size)}


def feedback_frames(codec, seconds: float) -> list[Frame]:
    mock = MockVehicle(codec)
    mock.reset(vx=10.0)
    frames = []
    while mock.t < seconds:
        mock.step()
        frames += mock.feedback_frames()
    return frames


def core_run(seconds: float) -> dict[str, object]:
    bridge = CanBridge.from_config(preset("aggressive"), LongitudinalMap(VehicleParams.load()))
    codec = bridge.codec
    lock = threading.Lock()
    stop = threading.Event()
    fb = feedback_frames(codec, seconds + 2.0)
    t0 = time.monotonic()

    def reader():                      # the feedback, 500 frames/s, as the bus delivers it
        i, start = 0, time.monotonic()
        while not stop.is_set() and i < len(fb):
            due = start + fb[i].timestamp
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            with lock:
                bridge.receive(fb[i], time.monotonic() - t0)
            i += 1

    rx = threading.Thread(target=reader, daemon=True)
    rx.start()
    time.sleep(0.2)
    now = time.monotonic() - t0
    with lock:
        bridge.set_command(ControlCommand(0.0, 0.1, 0.0, now))
        ok, reason = bridge.engage(now)
    latencies, sends = [], []
    due = time.monotonic() + PERIOD
    end = due + seconds
    angle = 0.0
    while due < end:
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t_cmd = time.monotonic()
        angle = -angle if angle else 0.02
        with lock:
            now = t_cmd - t0
            bridge.set_command(ControlCommand(angle, 0.1, 0.0, now))
            step = bridge.step(now)
        t_frame = time.monotonic()
        latencies.append(t_frame - t_cmd)
        sends.append(t_frame)
        due += PERIOD
    stop.set()
    rx.join()
    jitter = [abs(b - a - PERIOD) for a, b in zip(sends, sends[1:])]

    def rate(fn, frames, seconds=0.5) -> float:
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            for f in frames:
                fn(f)
            n += len(frames)
        return round(n / (time.perf_counter() - t))

    probe = CanBridge.from_config(preset("aggressive"), LongitudinalMap(VehicleParams.load()))
    rng = random.Random(1)
    garbage = [Frame(rng.randint(0, 0x7FF), bytes(rng.getrandbits(8)
                                                  for _ in range(rng.randint(0, 8))))
               for _ in range(2000)]
    good = fb[:2000]
    return {"engaged": ok, "refused": str(reason) if not ok else "",
            "state_at_end": str(step.safety.state),
            "command_to_frame_ms": stats_ms(latencies), "send_jitter_ms": stats_ms(jitter),
            "decode_feedback_frames_per_s": rate(lambda f: probe.receive(f, f.timestamp), good),
            "decode_garbage_frames_per_s": rate(lambda f: probe.receive(f, 1.0), garbage)}


# -- a real run: two processes on udp_multicast in a namespace ------------------------------------
def real_run(seconds: float) -> dict[str, object]:
    from netns import NetNamespace, Unavailable
    try:
        ns = NetNamespace.create()
    except Unavailable as exc:
        return {"skipped": str(exc)}
    env = dict(os.environ)
    run_dir = tempfile.mkdtemp(prefix="opm_bench_")
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_LOG_DIR=os.path.join(run_dir, "log"),
               PYTHONPATH=os.pathsep.join([ROOT, env.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                           "ROS_LOG_DIR")})
    procs, logs = [], []
    common = ["-p", "interface:=udp_multicast", "-p", f"channel:={GROUP}",
              "-p", "diagnostics_period:=0.5"]
    out: dict[str, object] = {"bus": f"udp_multicast {GROUP} in netns {ns.name}"}
    try:
        for node, extra in (("mock_vehicle", []), ("can_bridge", ["-p", "auto_engage:=true"])):
            log = open(os.path.join(run_dir, f"{node}.log"), "w")
            logs.append(log)
            procs.append(subprocess.Popen(
                ns.exec_prefix + [sys.executable, "-m", f"opm_control.nodes.{node}",
                                  "--ros-args", *common, *extra],
                stdout=log, stderr=subprocess.STDOUT, env=env, cwd=run_dir,
                start_new_session=True))
        out.update(_measure(ns, seconds))
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(2)
                try:
                    p.wait(8)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        for log in logs:
            log.close()
        ns.remove()
    return out


def _measure(ns, seconds: float) -> dict[str, object]:
    import can
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from opm_control.can import Codec
    from opm_control.ros.convert import command_to_msg, opm_to_msg
    from opm_control.ros.qos import LATCHED, STREAM

    codec = Codec.from_config()
    steer_id = codec.frame_id(Kind.STEERING_COMMAND)
    diag: dict[str, dict[str, str]] = {}
    target = {"angle": 0.0, "sent": 0.0}
    published: list[tuple[float, float]] = []       # (wall time, new target) as published
    frames: list[tuple[float, float, bool]] = []    # (kernel timestamp, angle, enable)
    state = {"running": True, "ready": threading.Event(), "bus": None, "error": None}

    def client():
        try:
            ns.enter_thread()
            ctx = Context()
            rclpy.init(context=ctx)
            node = rclpy.create_node("opm_bench_client", context=ctx)
            node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag.update(
                {s.name: {kv.key: kv.value for kv in s.values} for s in m.status}), 20)
            pub = node.create_publisher(JointState, "/control/command", STREAM)
            opm = node.create_publisher(Float64MultiArray, "/opm/active", LATCHED)
            opm.publish(opm_to_msg(preset("aggressive")))
            def send():                              # the controller's 50 Hz
                angle = target["angle"]
                if angle != target["sent"]:
                    published.append((time.time(), angle))
                    target["sent"] = angle
                pub.publish(command_to_msg(angle, 0.0, 0.2))
            node.create_timer(0.02, send)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            state["bus"] = can.Bus(interface="udp_multicast", channel=GROUP)
        except BaseException as exc:
            state["error"] = exc
            state["ready"].set()
            return
        state["ready"].set()
        while state["running"]:
            ex.spin_once(timeout_sec=0.01)
        node.destroy_node()
        rclpy.shutdown(context=ctx)

    def sniffer():
        bus = state["bus"]
        while state["running"]:
            msg = bus.recv(0.05)
            if msg is None or msg.arbitration_id != steer_id:
                continue
            r = codec.decode(msg.arbitration_id, bytes(msg.data), msg.timestamp)
            if r.ok:
                frames.append((msg.timestamp, r.record.road_wheel_angle, r.record.enable))

    th = threading.Thread(target=client, daemon=True)
    th.start()
    state["ready"].wait(30)
    if state["error"] is not None:
        raise state["error"]
    sn = threading.Thread(target=sniffer, daemon=True)
    sn.start()
    try:
        deadline = time.monotonic() + 30
        while diag.get("can_bridge: safety", {}).get("state") != "engaged":
            if time.monotonic() > deadline:
                return {"error": "the bridge did not engage within 30 s",
                        "diagnostics": diag.get("can_bridge: safety", {})}
            time.sleep(0.05)
        t_start = time.time()
        end = time.monotonic() + seconds
        sign = 1.0
        while time.monotonic() < end:                 # a new steering target every 0.25 s
            target["angle"] = 0.02 * sign
            sign = -sign
            time.sleep(0.25)
        t_end = time.time()
        bridge_tx = dict(diag.get("can_bridge: tx", {}))
        safety = dict(diag.get("can_bridge: safety", {}))
    finally:
        state["running"] = False
        sn.join(2)
        th.join(5)
        if state["bus"] is not None:
            state["bus"].shutdown()
    window = [f for f in frames if t_start <= f[0] <= t_end]
    stamps = [f[0] for f in window]
    jitter = [abs(b - a - PERIOD) for a, b in zip(stamps, stamps[1:])]
    latencies = []
    for (t_pub, angle), nxt in zip(published, published[1:] + [(t_end, None)]):
        prev = None
        for ts, a, _ in window:
            if ts < t_pub:
                prev = a
                continue
            if ts > nxt[0]:
                break
            if prev is not None and (a - prev) * angle > 0:     # moving towards the target
                latencies.append(ts - t_pub)
                break
            prev = a
    span = (stamps[-1] - stamps[0]) if len(stamps) > 1 else float("nan")
    return {"seconds": round(t_end - t_start, 2),
            "steer_frames_per_s": round((len(stamps) - 1) / span, 1) if len(stamps) > 1 else 0,
            "send_jitter_ms_on_bus": stats_ms(jitter),
            "command_to_frame_ms_end_to_end": stats_ms(latencies),
            "bridge_reported": {**{k: bridge_tx.get(k) for k in (
                "jitter_p50_ms", "jitter_p99_ms", "jitter_max_ms", "latency_p50_ms",
                "latency_p99_ms")}, **{k: safety.get(k) for k in ("late_ticks", "missed_ticks")}},
            "bridge_state_at_end": safety.get("state"), "bridge_reason": safety.get("reason")}


#: Decode throughput against the feedback load the bus delivers (can.yaml's rates): at least
#: this many times over, so that the receive path is never what falls behind.
DECODE_HEADROOM = 10.0


def judge(out: dict) -> tuple[dict, list[str]]:
    """The targets (from can.yaml, the one source) and the ones missed.

    - Every command reaches a frame within one send period (the core's compute part).
    - No interval between two sends, in the core and on the bus, comes near the vehicle's
      command timeout: the longest interval stays below the shortest `timeout_s` of the
      command messages (the MDPS releases after it).
    - The bus carries the steering command at its rate (within 5 %).
    - A new command reaches the bus within the safety layer's `command_timeout_s`, end to
      end (DDS, the bridge's tick, the bus).
    - The receive path decodes DECODE_HEADROOM times the feedback load, valid or garbage.
    - The bridge stays engaged."""
    from opm_control.can import FEEDBACK_KINDS, Kind, SafetyState
    inf = float("inf")
    core_bridge = CanBridge.from_config(preset("road_test"),
                                        LongitudinalMap(VehicleParams.load()))
    codec = core_bridge.codec
    period = 1.0 / max(codec.rate_hz(k) for k in COMMAND_KINDS)
    timeout = min(codec.timeout_s(k) for k in COMMAND_KINDS)
    load = sum(codec.rate_hz(k) for k in FEEDBACK_KINDS)
    steer_hz = codec.rate_hz(Kind.STEERING_COMMAND)
    stale = core_bridge.safety.cfg.command_timeout_s
    targets = {"command_to_frame_p99_ms": 1e3 * period,
               "longest_send_interval_ms": 1e3 * timeout,
               "steer_frames_per_s": [0.95 * steer_hz, 1.05 * steer_hz],
               "command_to_frame_end_to_end_p99_ms": 1e3 * stale,
               "decode_frames_per_s": DECODE_HEADROOM * load, "engaged": True}
    missed: list[str] = []
    core = out["core"]
    if not core["engaged"] or core["state_at_end"] != str(SafetyState.ENGAGED):
        missed.append(f"core not engaged: {core['refused'] or core['state_at_end']}")
    if not core["command_to_frame_ms"].get("p99", inf) <= targets["command_to_frame_p99_ms"]:
        missed.append(f"core command_to_frame p99 {core['command_to_frame_ms'].get('p99')} ms > "
                      f"{targets['command_to_frame_p99_ms']:g}")

    def interval(where: str, jitter_ms: dict) -> None:
        """The longest send interval (a period plus the worst jitter) against the timeout."""
        longest = 1e3 * period + jitter_ms.get("max", inf)
        if not longest < targets["longest_send_interval_ms"]:
            missed.append(f"{where} {longest:.1f} ms >= the command timeout "
                          f"{targets['longest_send_interval_ms']:g} ms")
    interval("core longest send interval", core["send_jitter_ms"])
    for key in ("decode_feedback_frames_per_s", "decode_garbage_frames_per_s"):
        if not core[key] >= targets["decode_frames_per_s"]:
            missed.append(f"{key} {core[key]} < {targets['decode_frames_per_s']:g} "
                          f"({DECODE_HEADROOM:g} x the feedback load)")
    real = out["real_run"]
    if "skipped" not in real:
        if str(real.get("bridge_state_at_end")) != "engaged":
            missed.append(f"bridge {real.get('bridge_state_at_end')}: "
                          f"{real.get('bridge_reason')}")
        lo, hi = targets["steer_frames_per_s"]
        if not lo <= real["steer_frames_per_s"] <= hi:
            missed.append(f"steer_frames_per_s {real['steer_frames_per_s']} outside "
                          f"[{lo:g}, {hi:g}]")
        interval("longest send interval on the bus", real["send_jitter_ms_on_bus"])
        e2e = real["command_to_frame_ms_end_to_end"].get("p99", inf)
        if not e2e <= targets["command_to_frame_end_to_end_p99_ms"]:
            missed.append(f"command_to_frame end to end p99 {e2e} ms > "
                          f"{targets['command_to_frame_end_to_end_p99_ms']:g} "
                          f"(command_timeout_s)")
    return targets, missed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="per measurement")
    ap.add_argument("--no-real", action="store_true", help="skip the two-process run")
    args = ap.parse_args()
    out: dict[str, object] = {"python": sys.version.split()[0],
                              "command_kinds": [str(k) for k in COMMAND_KINDS],
                              "core": core_run(args.seconds)}
    out["real_run"] = {"skipped": "--no-real"} if args.no_real else real_run(args.seconds)
    out["targets"], out["targets_missed"] = judge(out)
    print(json.dumps(out))
    return 1 if out["targets_missed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
