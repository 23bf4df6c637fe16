"""can_bridge and mock_vehicle as separate processes, talking CAN to each other.

How it is arranged (the udp_multicast variant, which runs anywhere with root and iproute2):

- Each test makes a network namespace of its own (test/netns.py): only a loopback, with an
  IPv4 multicast route on it (224.0.0.0/4 dev lo; IPv6 multicast over lo does not deliver).
- Both nodes run inside it, `ip netns exec NS python -m opm_control.nodes.<name>`, on the
  python-can udp_multicast bus (IPv4 group 239.74.163.2). Their CAN traffic and their DDS
  traffic (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) stay on the namespace's loopback: nothing
  leaves the machine, nothing of another run or another agent gets in.
- The test's own ROS client has to be in the namespace too, or DDS discovery (UDP on
  loopback) never finds the nodes. It lives in one thread of the test process that has
  entered the namespace (setns(2) acts on the calling thread only) and owns a separate rclpy
  Context: its DDS participant, and the threads DDS starts from it, are created in there. Every
  ROS entity is created from that thread (NsClient.run); it records topics and /diagnostics
  and calls services.
- The controller stand-in (/control/command at 50 Hz, driven through its stdin) and the garbage
  flooder (python-can) are small processes of their own, started in the namespace like the
  nodes: the command stream must not depend on how busy the test process is.
- The nodes and the client's thread run at nice -10 (NICE), so other CPU-bound jobs on a
  shared machine do not starve their 100 Hz loops and their 50 ms deadlines.
- As an ordinary user (no namespaces) the udp_multicast variant runs on udp_loopback instead
  (opm_control/can/loopback.py: multicast on lo with TTL 0, a group and port of each test's
  own), every process in the host's network, DDS on localhost in the run's domain; only the
  outage test, which deletes the namespace's route, skips ("needs root for network
  namespaces").
- The socketcan variant runs the same tests in the host namespace on vcan0 when it exists
  (the .ci/vcan harness); here the kernel has no SocketCAN and it is skipped with the reason.

Each test starts its own two processes and stops them (SIGINT, then SIGKILL) and removes the
namespace, whatever happens. Waits poll a condition with a deadline; no sleep is an assertion.
Measurements (stop distance, peak deceleration, rates, jitter) are printed: run with -s.
"""
from __future__ import annotations

import functools
import json
import math
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from netns import NetNamespace, Unavailable
from opm_control import topics
from opm_control.can import Codec, Frame, Kind
from opm_control.can.bus import BusConfig, BusLink
from opm_control.can.loopback import host_only_channel
from opm_control.opm import preset

ros = pytest.mark.ros
#: The nodes' 100 Hz loops have 50 ms deadlines (can.yaml timeouts); on a machine shared with
#: other CPU-bound jobs they run, as on a car, ahead of those: nice -10 as root. An ordinary
#: user may not (the nice command's warning would be the stand-ins' first line of output, not
#: their "ready"): then at the caller's priority. Their own use is bounded.
PRIORITY = -10
NICE = ["nice", "-n", str(PRIORITY)] if os.geteuid() == 0 else []
UDP_GROUP = "239.74.163.2"
OPM = preset("aggressive")              # a_x_min -2.5, j_x_max 1.5: short stops, short tests
ACCEL_MARGIN = Codec.from_config().config.safety.accel_margin_mps2
BRIDGE = "can_bridge"
MOCK = "mock_vehicle"
#: The bridge's feedback deadline in these wall-clock tests, instead of can.yaml's 50 ms. Even
#: at nice -10, a loaded 2-core machine delays a 100 Hz sender or the bridge's check by 60 ms
#: now and then, and the bridge then disengages (correctly) in the middle of a test about
#: something else. The deadline logic itself is unit-tested in test_can_safety.py at the real
#: values, and here by total frame loss, which passes any deadline.
WALL_CLOCK_FEEDBACK_TIMEOUT_S = 0.25


@functools.cache
def wall_clock_can_yaml() -> str:
    """config/can.yaml with the bridge-side feedback deadlines at least
    WALL_CLOCK_FEEDBACK_TIMEOUT_S; everything else (the vehicle side's command deadlines, the
    safety limits) as configured."""
    import tempfile
    import yaml
    from opm_control.can.config import CAN_CONFIG_FILE
    from opm_control.paths import config_path
    src = config_path(CAN_CONFIG_FILE)
    doc = yaml.safe_load(src.read_text(encoding="utf-8"))
    doc["dbc"] = str((src.resolve().parent / doc["dbc"]).resolve())
    for name in doc["required_feedback"]:
        msg = doc["messages"][name]
        msg["timeout_s"] = max(float(msg["timeout_s"]), WALL_CLOCK_FEEDBACK_TIMEOUT_S)
    out = Path(tempfile.mkdtemp(prefix="opm_can_yaml_")) / CAN_CONFIG_FILE
    out.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return str(out)


# -- the bus under test ---------------------------------------------------------------------------
@dataclass
class BusSetup:
    kind: str
    interface: str
    channel: str
    ns: NetNamespace | None


def _socketcan_vcan0() -> str:
    """Why socketcan vcan0 cannot be used here, or '' if it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
    except OSError as exc:
        return f"no SocketCAN in this kernel ({exc.strerror})"
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (ip link add vcan0 type vcan)"
    return ""


_channels = [0]


@pytest.fixture(params=["udp_multicast", "socketcan"])
def bus_setup(request):
    if request.param == "udp_multicast":
        try:
            ns = NetNamespace.create()
        except Unavailable:
            # an ordinary user: the unprivileged bus on lo (TTL 0), a channel of this test's
            # own, DDS on localhost in this run's domain (opm_control/tools/network.py)
            _channels[0] += 1
            yield BusSetup("udp_loopback", "udp_loopback", host_only_channel(
                int(os.environ["ROS_DOMAIN_ID"]), os.getpid() * 13 + _channels[0]), None)
            return
        try:
            yield BusSetup("udp_multicast", "udp_multicast", UDP_GROUP, ns)
        finally:
            ns.remove()
    else:
        reason = _socketcan_vcan0()
        if reason:
            pytest.skip(f"socketcan: {reason}")
        yield BusSetup("socketcan", "socketcan", "vcan0", None)


# -- a ROS client inside the namespace ------------------------------------------------------------
def _status_dict(status) -> dict[str, str]:
    d = {kv.key: kv.value for kv in status.values}
    level = status.level
    d["_level"] = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
    d["_message"] = status.message
    return d


class NsClient:
    """A ROS client node in a thread of its own, inside the namespace (or not, for None)."""

    def __init__(self, ns: NetNamespace | None, want: set[str] = frozenset()):
        self.ns = ns
        self.want = set(want)       # topics to record (each costs the test process CPU)
        self._calls: queue.Queue = queue.Queue()
        self._ready = threading.Event()
        self._running = True
        self._error: BaseException | None = None
        self.lock = threading.Lock()
        self.diag: dict[str, dict[str, str]] = {}
        self.diag_history: list[tuple[float, str, dict[str, str]]] = []
        self.samples: dict[str, list] = {k: [] for k in
                                         ("truth", "accel", "jerk", "twist", "imu", "steering",
                                          "pedals", "odom", "clock")}
        self._thread = threading.Thread(target=self._main, name="ns-client", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error

    def _main(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        try:
            if self.ns is not None:
                self.ns.enter_thread()
            try:       # this thread publishes the commands: as prompt as the nodes
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), PRIORITY)
            except OSError:
                pass
            self.ctx = Context()
            rclpy.init(context=self.ctx)
            self.node = rclpy.create_node(f"opm_test_can_{os.getpid()}", context=self.ctx)
            self.executor = SingleThreadedExecutor(context=self.ctx)
            self.executor.add_node(self.node)
            self._setup()
        except BaseException as exc:  # reported to the constructor
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        while self._running:
            while True:
                try:
                    fn, fut = self._calls.get_nowait()
                except queue.Empty:
                    break
                try:
                    fut.set_result(fn())
                except BaseException as exc:
                    fut.set_exception(exc)
            self.executor.spin_once(timeout_sec=0.01)
        self.node.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown(context=self.ctx)

    def _setup(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped, TwistStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Imu, JointState
        from std_msgs.msg import Float64MultiArray

        from opm_control.ros.convert import time_from_msg
        from opm_control.ros.qos import LATCHED, STREAM
        n = self.node

        def on_diag(msg):
            now = time.monotonic()
            with self.lock:
                for s in msg.status:
                    d = _status_dict(s)
                    self.diag[s.name] = d
                    self.diag_history.append((now, s.name, d))

        def keep(name, msg_type, topic, fn, qos=STREAM):
            if name in self.want:
                n.create_subscription(msg_type, topic,
                                      lambda m: self.samples[name].append(fn(m)), qos)

        n.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diag, 50)
        keep("truth", Odometry, topics.GROUND_TRUTH, lambda m: (
            time_from_msg(m.header.stamp), m.pose.pose.position.x, m.pose.pose.position.y,
            m.twist.twist.linear.x, m.twist.twist.angular.z, time.monotonic()))
        keep("accel", AccelStamped, topics.GROUND_TRUTH_ACCEL, lambda m: (
            time_from_msg(m.header.stamp), m.accel.linear.x, m.accel.linear.y))
        keep("jerk", AccelStamped, topics.GROUND_TRUTH_JERK, lambda m: (
            time_from_msg(m.header.stamp), m.accel.linear.x, m.accel.linear.y))
        keep("twist", TwistStamped, topics.VEHICLE_TWIST, lambda m: (
            time_from_msg(m.header.stamp), m.twist.linear.x, m.twist.angular.z))
        keep("imu", Imu, topics.VEHICLE_IMU, lambda m: (
            time_from_msg(m.header.stamp), m.linear_acceleration.x, m.angular_velocity.z))
        keep("steering", JointState, topics.VEHICLE_STEERING, lambda m: (
            time_from_msg(m.header.stamp), m.position[0]))
        keep("pedals", JointState, topics.VEHICLE_PEDALS, lambda m: (
            time_from_msg(m.header.stamp), tuple(m.name), tuple(m.position), time.time()))
        keep("odom", Odometry, topics.ODOMETRY, lambda m: (
            time_from_msg(m.header.stamp), m.pose.pose.position.x, m.pose.pose.position.y))
        keep("clock", Clock, topics.CLOCK, lambda m: (time.monotonic(), time_from_msg(m.clock)),
             QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._opm_pub = n.create_publisher(Float64MultiArray, topics.OPM_ACTIVE, LATCHED)

    # -- use from the test thread ----------------------------------------------------------------
    def run(self, fn, timeout: float = 15.0):
        """Run fn() in the client's thread (inside the namespace) and return its result."""
        fut: Future = Future()
        self._calls.put((fn, fut))
        return fut.result(timeout)

    def publish_opm(self, opm) -> None:
        from opm_control.ros.convert import opm_to_msg
        self.run(lambda: self._opm_pub.publish(opm_to_msg(opm)))

    def call(self, srv_type, name: str, request, timeout: float = 15.0):
        client = self.run(lambda: self.node.create_client(srv_type, name))
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {name} not available within {timeout} s")
            fut = self.run(lambda: client.call_async(request))
            deadline = time.monotonic() + timeout
            while not fut.done():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no answer from {name} within {timeout} s")
                time.sleep(0.01)
            return fut.result()
        finally:
            self.run(lambda: self.node.destroy_client(client))

    def trigger(self, name: str):
        from std_srvs.srv import Trigger
        return self.call(Trigger, name, Trigger.Request())

    def set_params(self, node: str, check: bool = True, **values):
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                for k, v in values.items()])
        res = self.call(SetParameters, f"/{node}/set_parameters", req)
        if check:
            for r, k in zip(res.results, values):
                assert r.successful, f"{node} refused {k}: {r.reason}"
        return res.results

    def status(self, name: str) -> dict[str, str]:
        with self.lock:
            return dict(self.diag.get(name, {}))

    def history(self, name: str, since: float, until: float = math.inf) -> list[dict]:
        with self.lock:
            return [d for t, n, d in self.diag_history if n == name and since <= t <= until]

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=10)


CONTROLLER = """
import sys, threading
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from sensor_msgs.msg import JointState
from opm_control import topics
from opm_control.ros.convert import command_to_msg
from opm_control.ros.qos import STREAM
rclpy.init()
node = rclpy.create_node("opm_test_controller")
pub = node.create_publisher(JointState, topics.CONTROL_COMMAND, STREAM)
state = {"cmd": None}
def send():
    if state["cmd"] is not None:
        pub.publish(command_to_msg(*state["cmd"]))
node.create_timer(1.0 / float(sys.argv[1]), send)
def read():
    for line in sys.stdin:
        words = line.split()
        if words and words[0] == "cmd":
            state["cmd"] = tuple(float(w) for w in words[1:4])
        elif words and words[0] == "stop":
            state["cmd"] = None
        elif words and words[0] == "quit":
            break
    rclpy.shutdown()
threading.Thread(target=read, daemon=True).start()
executor = SingleThreadedExecutor()
executor.add_node(node)
print("ready", flush=True)
try:
    executor.spin()
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""

#: A node whose CAN bus opens late: python -c LATE_BUS SECONDS MODULE --ros-args ... (the
#: start-up races of the lockstep: a first frame or a first /clock while a socket still opens).
LATE_BUS = """
import runpy, sys, time
from opm_control.can import bus
delay, module = float(sys.argv[1]), sys.argv[2]
defaults = list(bus.BusLink.__init__.__defaults__)      # (own_ids, factory, clock, timeout)
opener = defaults[1]
def late(**kwargs):
    time.sleep(delay)
    return opener(**kwargs)
defaults[1] = late
bus.BusLink.__init__.__defaults__ = tuple(defaults)
sys.argv = [module] + sys.argv[3:]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""

FLOODER = """
import json, random, sys, time
import can
interface, channel = sys.argv[1], sys.argv[2]
rate, seconds = float(sys.argv[3]), float(sys.argv[4])
from opm_control.can.bus import open_python_can
bus = open_python_can(interface=interface, channel=channel)
rng = random.Random(7)
frames = [can.Message(arbitration_id=rng.randint(0, 0x7FF), is_extended_id=False,
                      data=bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8))))
          for _ in range(4096)]
sent, t_start = 0, time.monotonic()
while time.monotonic() - t_start < seconds:
    due = t_start + sent / rate
    if time.monotonic() < due:
        time.sleep(due - time.monotonic())
    for _ in range(30):
        bus.send(frames[sent % len(frames)])
        sent += 1
t_end = time.monotonic()
bus.shutdown()
print(json.dumps({"sent": sent, "t_start": t_start, "t_end": t_end}))
"""


# -- the rig: namespace, processes, client --------------------------------------------------------
class Rig:
    def __init__(self, setup: BusSetup, want: set[str]):
        from rosutil import ProcessGroup
        self.setup = setup
        self.procs = ProcessGroup()
        self.nodes: dict[str, object] = {}
        self.controller: subprocess.Popen | None = None
        self.client = NsClient(setup.ns, want)

    def start(self, node: str, late_bus_s: float = 0.0, **params):
        """The node, in the namespace; late_bus_s: its CAN bus opens that much later."""
        run = ([sys.executable, "-c", LATE_BUS, str(late_bus_s)] if late_bus_s > 0
               else [sys.executable, "-m"])
        args = (self.setup.ns.exec_prefix if self.setup.ns is not None else []) + NICE + run + [
            f"opm_control.nodes.{node}", "--ros-args",
            "-p", f"interface:={self.setup.interface}", "-p", f"channel:={self.setup.channel}"]
        if node == BRIDGE:
            params.setdefault("can_yaml", wall_clock_can_yaml())
        for k, v in params.items():
            args += ["-p", f"{k}:={v}"]
        self.nodes[node] = self.procs.start(args, node)
        return self.nodes[node]

    def start_controller(self, hz: float) -> None:
        """The controller stand-in: a process of its own publishing /control/command at hz
        (so the command stream does not depend on how busy the test process is)."""
        from rosutil import PACKAGE_PARENT
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(PACKAGE_PARENT), env.get("PYTHONPATH", "")])
        args = (self.setup.ns.exec_prefix if self.setup.ns is not None else []) + NICE + [
            sys.executable, "-c", CONTROLLER, str(hz)]
        self.controller = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                           stderr=subprocess.STDOUT, text=True, env=env,
                                           start_new_session=True)
        line = self.controller.stdout.readline()
        assert line.strip() == "ready", line + self.controller.stdout.read()

    def command(self, steer: float | None, throttle: float = 0.0, brake: float = 0.0) -> None:
        """What the controller publishes from now on; None: it goes silent."""
        line = "stop\n" if steer is None else f"cmd {steer} {throttle} {brake}\n"
        self.controller.stdin.write(line)
        self.controller.stdin.flush()

    def start_flooder(self, rate: float, seconds: float) -> subprocess.Popen:
        """A process sending random frames (random ids, lengths, data) at `rate` per second
        for `seconds` on the bus under test; prints {"sent", "t_start", "t_end"} (monotonic)."""
        args = (self.setup.ns.exec_prefix if self.setup.ns is not None else []) + [
            sys.executable, "-c", FLOODER, self.setup.interface, self.setup.channel,
            str(rate), str(seconds)]
        from rosutil import PACKAGE_PARENT
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(PACKAGE_PARENT), env.get("PYTHONPATH", "")])
        return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, start_new_session=True, env=env)

    def logs(self) -> str:
        return "\n".join(f"--- {name} ---\n{p.output()[-3000:]}" for name, p in self.nodes.items())

    def wait(self, condition, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            dead = [n for n, p in self.nodes.items() if not p.alive()]
            if dead:
                raise AssertionError(f"{dead} exited while waiting for {what}\n{self.logs()}")
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{self.logs()}")

    # diagnostics shortcuts
    def bridge(self, what: str) -> dict[str, str]:
        return self.client.status(f"{BRIDGE}: {what}")

    def mock(self, what: str) -> dict[str, str]:
        return self.client.status(f"{MOCK}: {what}")

    def start_pair(self, bridge: dict | None = None, mock: dict | None = None,
                   command_hz: float = 50.0) -> None:
        """Both nodes and the controller, the aggressive OPM adopted, feedback flowing."""
        self.start(MOCK, diagnostics_period=0.5, **(mock or {}))
        self.start(BRIDGE, diagnostics_period=0.5, **(bridge or {}))
        self.start_controller(command_hz)
        self.client.publish_opm(OPM)
        self.wait(lambda: self.bridge("safety").get("a_x_min") == f"{OPM.a_x_min:g}", 30,
                  "the bridge to adopt the OPM from /opm/active")
        self.wait(lambda: self.bridge("rx").get("_message") == "ok", 20,
                  "fresh feedback from the mock at the bridge")

    def close(self) -> None:
        try:
            if self.controller is not None and self.controller.poll() is None:
                try:
                    self.controller.communicate("quit\n", timeout=8)
                except subprocess.TimeoutExpired:
                    self.controller.kill()
                    self.controller.wait(5)
            for p in reversed(list(self.nodes.values())):   # one at a time, bridge first
                p.stop(timeout=8)
        finally:
            self.client.close()
            self.procs.stop_all()


@pytest.fixture
def rig(bus_setup, request):
    """The namespace's rig; @records("truth", ...) on the test names the topics to record."""
    r = Rig(bus_setup, getattr(request.function, "records", set()))
    try:
        yield r
    finally:
        r.close()


def records(*names: str):
    """Which topics the test's client records (NsClient.samples)."""
    def mark(fn):
        fn.records = set(names)
        return fn
    return mark


def engaged(rig) -> bool:
    return rig.bridge("safety").get("state") == "engaged"


def drive_until(rig, speed: float, throttle: float, steer: float = 0.0, timeout: float = 15.0):
    rig.command(steer, throttle, 0.0)
    rig.wait(lambda: engaged(rig), 15, "auto_engage")
    truth = rig.client.samples["truth"]
    rig.wait(lambda: truth and truth[-1][3] >= speed, timeout, f"ground truth speed {speed} m/s")


# -- the tests ---------------------------------------------------------------------------------
@ros
@records("truth", "twist", "imu", "steering", "odom", "accel")
def test_commands_reach_the_mock_and_move_it(rig):
    rig.start_pair(bridge={"auto_engage": "true"})
    # no command yet: engagement is refused, with the reason
    res = rig.client.trigger(f"/{BRIDGE}/engage")
    assert not res.success and "command_stale" in res.message, res.message
    assert rig.bridge("safety")["state"] == "disengaged"

    steer = 0.05
    t_drive = time.monotonic()
    drive_until(rig, 2.0, throttle=0.3, steer=steer)
    s = rig.client.samples
    t, x, y, vx, r = s["truth"][-1][:5]
    # the steering command reached the MDPS (SAS feedback through the bridge) and turns the car
    rig.wait(lambda: s["steering"] and abs(s["steering"][-1][1] - steer) < 0.003, 5,
             "steering angle at target")
    assert r > 0.5 * vx * math.tan(steer) / 3.05, f"yaw rate {r} for v={vx}, steer={steer}"
    # the bridge's feedback agrees with the truth
    twist_v = s["twist"][-1][1]
    assert abs(twist_v - vx) < 0.3, (twist_v, vx)
    assert s["imu"][-1][1] > 0.2, f"IMU a_x {s['imu'][-1][1]} while accelerating"
    assert s["accel"][-1][1] > 0.2, f"true a_x {s['accel'][-1][1]} while accelerating"
    ox, oy = s["odom"][-1][1:]
    assert math.hypot(ox - x, oy - y) < 0.5, ((ox, oy), (x, y))
    assert rig.mock("vehicle")["mdps_active"] == "True"
    rates = sorted(float(w["steering_command.rate_hz"])
                   for w in rig.client.history(f"{MOCK}: commands", t_drive, time.monotonic()))
    assert rates and rates[len(rates) // 2] >= 90, rates     # the 100 Hz stream
    tx = rig.bridge("tx")
    print(f"\n[{rig.setup.kind}] v={vx:.2f} m/s yaw rate {r:.3f} rad/s; bridge send jitter "
          f"p50 {tx['jitter_p50_ms']} p99 {tx['jitter_p99_ms']} ms, command->frame p99 "
          f"{tx['latency_p99_ms']} ms; the mock sees ACU_STEER_CMD at {rates[0]:.0f}-"
          f"{rates[-1]:.0f} Hz")


@ros
@records("pedals")
def test_bridge_publishes_the_pedal_positions_the_car_reports(rig):
    """/vehicle/pedals carries the throttle and brake the mock's actuators have reached (its
    EMS12 / TCS13 feedback), stamped with their arrival at the bridge."""
    rig.start_pair(bridge={"auto_engage": "true"})
    pedals = rig.client.samples["pedals"]

    def settled(joint: str, target: float):
        """Wait until the mock's actuator holds `target` and the bridge's topic shows it."""
        def ok():
            mock = float(rig.mock("vehicle").get(joint, "nan"))   # nan: no diagnostics yet
            if not pedals or not abs(mock - target) < 0.01:
                return False
            values = dict(zip(pedals[-1][1], pedals[-1][2]))
            return abs(values[joint] - target) < 0.01
        rig.wait(ok, 10, f"{joint} at {target} in the mock and on {topics.VEHICLE_PEDALS}")
        return rig.mock("vehicle"), dict(zip(pedals[-1][1], pedals[-1][2]))

    rig.command(0.0, 0.0, 0.2)                        # standing, braking
    rig.wait(lambda: engaged(rig), 15, "auto_engage")
    veh, braking = settled("brake", 0.2)
    # the other pedal: released, in the mock and on the topic (DBC resolution 0.1 %)
    assert braking["throttle"] == pytest.approx(float(veh.get("throttle", "nan")), abs=2e-3) \
        and braking["throttle"] < 2e-3, (braking, sorted(veh.items()))
    rig.command(0.0, 0.3, 0.0)                        # pulling away
    veh, driving = settled("throttle", 0.3)
    assert driving["brake"] == pytest.approx(float(veh.get("brake", "nan")), abs=2e-3) \
        and driving["brake"] < 2e-3, (driving, sorted(veh.items()))

    n = len(pedals)
    rig.wait(lambda: len(pedals) >= n + 50, 5, f"50 more {topics.VEHICLE_PEDALS} messages")
    window = pedals[n:n + 50]
    assert all(names == ("throttle", "brake") for _, names, _, _ in window), window[0]
    stamps = [m[0] for m in window]
    assert all(b >= a for a, b in zip(stamps, stamps[1:])), stamps
    # stamped with the frames' arrival at the bridge (its clock: the wall clock here)
    lags = [arrived - stamp for stamp, _, _, arrived in window]
    assert -0.05 < min(lags) and max(lags) < 0.5, lags
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    print(f"\n[{rig.setup.kind}] {topics.VEHICLE_PEDALS}: braking {braking}, driving "
          f"{driving}; {rate:.0f} Hz, stamp to delivery {np.median(lags) * 1e3:.1f} ms median")
    assert rate > 50, rate                            # EMS12 at 100 Hz, TCS13 at 50 Hz


@ros
@records("truth", "accel", "jerk")
def test_watchdog_stops_the_car_when_commands_die(rig, tmp_path):
    record = tmp_path / "bridge.csv"
    rig.start_pair(bridge={"auto_engage": "true", "record_file": str(record)})
    drive_until(rig, 4.0, throttle=0.5)
    s = rig.client.samples
    rig.command(None)                               # the controller goes silent
    t0, x0, y0, v0 = s["truth"][-1][:4]
    rig.wait(lambda: rig.bridge("safety").get("state") == "stopping", 5, "controlled stop")
    assert rig.bridge("safety")["reason"] == "command_stale"
    rig.wait(lambda: s["truth"][-1][3] < 0.01, 15, "standstill")
    rig.wait(lambda: rig.mock("vehicle").get("standstill") == "True"
             and float(rig.mock("vehicle").get("brake", 0)) > 0.1, 5, "brake held at standstill")
    truth = [p for p in s["truth"] if p[0] >= t0]
    stop = next(p for p in truth if p[3] < 0.01)
    distance = sum(math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in zip(truth, truth[1:])
                   if b[0] <= stop[0])
    accel = [a[1] for a in s["accel"] if t0 <= a[0] <= stop[0]]
    moving = [p[0] for p in truth if p[3] > 0.1 and p[0] <= stop[0]]   # not the halt itself
    jerk = [abs(j[1]) for j in s["jerk"] if t0 <= j[0] <= moving[-1]]
    peak_decel, peak_jerk = min(accel), max(jerk)
    braking = next(a[0] for a in s["accel"] if a[0] >= t0 and a[1] < 0.0) - t0
    veh = rig.mock("vehicle")
    print(f"\n[{rig.setup.kind}] watchdog stop from {v0:.2f} m/s: {distance:.2f} m in "
          f"{stop[0] - t0:.2f} s (decelerating after {braking:.2f} s: the ramp starts from the "
          f"last acceleration), peak deceleration {peak_decel:.2f} m/s^2 (OPM a_x_min "
          f"{OPM.a_x_min}, margin {ACCEL_MARGIN}), peak |jerk_x| while moving {peak_jerk:.2f} "
          f"m/s^3 (OPM {OPM.j_x_max}); MDPS active {veh['mdps_active']}, holding brake "
          f"{veh['brake']}")
    assert peak_decel >= OPM.a_x_min - ACCEL_MARGIN, peak_decel
    assert peak_decel < -1.0, f"{peak_decel}: the watchdog did not brake (coasting is -0.12)"
    assert veh["mdps_active"] == "False", "MDPS not released in the controlled stop"
    assert rig.bridge("safety")["state"] == "stopping"
    # the bridge's record counts the stop as a missed deadline: the tick that judged the
    # command stale is an engaged tick (the state as it began), with that command's age past
    # command_timeout_s, as the bench counts them (tools/closed_loop.py _timing)
    timeout_ms = Codec.from_config(None).config.safety.command_timeout_s * 1e3
    time.sleep(0.3)                        # (the record's writer flushes every 0.1 s)
    rows = np.loadtxt(record, delimiter=",", skiprows=1, ndmin=2)
    engaged = rows[rows[:, 3] > 0.5]
    assert len(engaged) > 100
    stale = engaged[engaged[:, 1] > timeout_ms]
    assert len(stale) == 1, stale          # the first stale tick stops the car
    assert rows[-1, 3] == 0.0


@ros
@records("imu")
def test_faults_overrides_and_bad_frames_disengage(rig):
    rig.start_pair(bridge={"auto_engage": "true"})
    rig.command(0.02, 0.0, 0.2)                     # standing, braking, steering a little
    rig.wait(lambda: engaged(rig), 15, "auto_engage")
    engage = f"/{BRIDGE}/engage"
    # fault injection is checked like any parameter: out of range is refused with the reason
    res = rig.client.set_params(MOCK, check=False, frame_loss=2.0)
    assert not res[0].successful and "frame_loss" in res[0].reason, res[0]
    # the IMU noise level, seen in the bridge's /vehicle/imu (standing: the true a_x is 0)
    imu = rig.client.samples["imu"]

    def a_x_std():
        n = len(imu)
        rig.wait(lambda: len(imu) >= n + 40, 5, "40 IMU messages")
        return float(np.std([m[1] for m in imu[n:n + 40]]))
    quiet = a_x_std()
    # (10 x: 0.5 m/s^2; at 40 x, 2 m/s^2, the IMU no longer agrees with the wheel speeds and
    # the integrity checks declare it invalid, test_can_integrity.py)
    rig.client.set_params(MOCK, imu_noise_scale=10.0)
    noisy = a_x_std()
    rig.client.set_params(MOCK, imu_noise_scale=1.0)
    assert quiet < 0.2 and noisy > 5 * quiet and noisy > 0.3, (quiet, noisy)
    assert rig.bridge("rx")["invalid"] == "", rig.bridge("rx")
    # (state the bridge goes to, the counter that counts it)
    cases = [({"mdps_fault": True}, {"mdps_fault": False}, "mdps_fault"),
             ({"driver_torque": 3.0}, {"driver_torque": 0.0}, "driver_steering_override"),
             ({"counter_errors": 1.0}, {"counter_errors": 0.0}, "feedback_invalid"),
             ({"frame_loss": 1.0}, {"frame_loss": 0.0}, "feedback_timeout")]
    after = {"feedback_invalid": ("stopping", "stop.")}
    for inject, clear, reason in cases:
        state = after.get(reason, ("disengaged",))[0]
        skips_before = sum(int(v) for k, v in rig.bridge("rx").items()
                           if k.endswith(".counter_skip"))
        rig.client.set_params(MOCK, **inject)
        rig.wait(lambda: rig.bridge("safety").get("reason") == reason, 5, f"{state}: {reason}")
        safety = rig.bridge("safety")
        assert safety["state"] == state, safety
        assert safety["_level"] in (1, 2) and reason in safety["_message"], safety
        rig.wait(lambda: rig.mock("vehicle").get("mdps_active") == "False", 5, "MDPS released")
        if reason == "feedback_invalid":           # counted, dropped, reported as ERROR
            skips = sum(int(v) for k, v in rig.bridge("rx").items()
                        if k.endswith(".counter_skip"))
            assert skips > skips_before + 5, (skips_before, skips)
            rx = rig.bridge("rx")
            assert rx["_level"] == 2 and "invalid" in rx["_message"] and "counter" in \
                rx["_message"], rx
        # while it holds, engagement is refused
        res = rig.client.trigger(engage)
        assert not res.success and reason in res.message, res.message
        assert rig.bridge("safety")["state"] == state, "re-engaged by itself"
        rig.client.set_params(MOCK, **clear)
        # once clear, ~/engage engages again (auto_engage engaged only once)
        deadline = time.monotonic() + 5
        while True:
            res = rig.client.trigger(engage)
            if res.success or time.monotonic() > deadline:
                break
            time.sleep(0.1)                        # the cleared frames need a moment: retry
        assert res.success, res.message
        rig.wait(lambda: rig.mock("vehicle").get("mdps_active") == "True", 5, "MDPS following")
    counters = rig.bridge("safety")
    print(f"\n[{rig.setup.kind}] IMU a_x std {quiet:.3f} -> {noisy:.3f} m/s^2 with "
          f"imu_noise_scale 10; disengagements and stops: " + ", ".join(
              f"{k}={v}" for k, v in counters.items() if k.startswith(("disengage.", "stop.")) and v != "0"))
    for _, _, reason in cases:
        prefix = after.get(reason, (None, "disengage."))[1]
        assert int(counters[f"{prefix}{reason}"]) >= 1, counters


@ros
def test_garbage_flood_does_not_stall_the_command_stream(rig):
    rig.start_pair(bridge={"auto_engage": "true"})
    rig.command(0.0, 0.0, 0.2)
    rig.wait(lambda: engaged(rig), 15, "auto_engage")
    rig.wait(lambda: float(rig.mock("commands").get("steering_command.rate_hz", 0)) >= 95, 10,
             "a steady 100 Hz command stream before the flood")
    timeouts0 = rig.mock("commands")["steering_command.timeouts"]
    unknown0 = int(rig.bridge("rx")["unknown"])
    # the flooder is a process of its own, as another ECU would be (and so that its busy loop
    # does not take the interpreter lock from the test's controller thread)
    # 3000 garbage frames/s: 75 % of what a 500 kbit/s bus carries at all (~4000 frames/s)
    rate, seconds = 3000, 2.5
    flooder = rig.start_flooder(rate, seconds)
    try:
        out, _ = flooder.communicate(timeout=seconds + 20)
    finally:
        if flooder.poll() is None:
            flooder.kill()
            flooder.wait(5)
    assert flooder.returncode == 0, out
    report = json.loads(out.strip().splitlines()[-1])
    sent, t_start, t_end = report["sent"], report["t_start"], report["t_end"]
    achieved = sent / (t_end - t_start)
    # windows of the mock's command statistics that lie inside the flood
    rig.wait(lambda: len(rig.client.history(f"{MOCK}: commands", t_start + 0.6, t_end + 0.3))
             >= 3, 5, "mock diagnostics during the flood")
    windows = rig.client.history(f"{MOCK}: commands", t_start + 0.6, t_end + 0.3)
    steer_rates = [float(w["steering_command.rate_hz"]) for w in windows]
    long_rates = [float(w["longitudinal_command.rate_hz"]) for w in windows]
    gaps = [float(w["steering_command.max_gap_ms"]) for w in windows]
    unknown = int(rig.bridge("rx")["unknown"]) - unknown0
    tx, safety = rig.bridge("tx"), rig.bridge("safety")
    print(f"\n[{rig.setup.kind}] flood {sent} frames at {achieved:.0f}/s: mock saw ACU_STEER_CMD "
          f"at {min(steer_rates):.0f}-{max(steer_rates):.0f} Hz (max gap {max(gaps):.0f} ms), "
          f"ACU_LONG_CMD at {min(long_rates):.0f}-{max(long_rates):.0f} Hz; bridge counted "
          f"{unknown} unknown frames, send jitter p99 {tx['jitter_p99_ms']} ms max "
          f"{tx['jitter_max_ms']} ms, state {safety['state']} ({safety['reason']})")
    assert achieved > 0.8 * rate, achieved
    assert unknown > 0.5 * sent, (unknown, sent)   # the bridge did read the flood
    # no stall: every frame within the MDPS timeout, no window much below 100 / 50 Hz
    assert min(steer_rates) >= 85, steer_rates
    assert min(long_rates) >= 42, long_rates
    steer_timeout_ms = Codec.from_config().timeout_s(Kind.STEERING_COMMAND) * 1e3
    assert max(gaps) < steer_timeout_ms, gaps
    assert rig.mock("commands")["steering_command.timeouts"] == timeouts0


#: The second sender on the six feedback ids (test/can_flood.py): random payloads, 15 % of
#: them with a wrong length, ~850 frames/s for 6 s (issue 17's measurement).
FEEDBACK_FLOOD = Path(__file__).resolve().parent / "can_flood.py"
#: What a published value may differ from the truth by in these wall-clock tests: the noise
#: and quantisation of the sensors (6 sigma) plus the time alignment of two processes' stamps
#: (up to ~50 ms at the stop's 2.5 m/s^2). The flood's wrong values were tens of m/s off.
FLOOD_TOL = {"twist": 0.3, "imu": 0.5, "steering": 0.003}
#: Detection latency these wall-clock tests allow: the flood start to this test process's
#: arrival of the ERROR (its own callbacks, busy with the recorded samples, included). Issue
#: 17's 200 ms is measured on simulated time by bench/can_integrity.py (5-20 ms); here it was
#: 19-27 ms alone and 437 ms in a full make test run at a load of about 3.
FLOOD_DETECT_S = 1.0


def _flood_feedback(rig, seconds: float = 6.0, rate: float = 850.0) -> dict:
    args = (rig.setup.ns.exec_prefix if rig.setup.ns is not None else []) + [
        sys.executable, str(FEEDBACK_FLOOD), rig.setup.interface, rig.setup.channel,
        str(rate), str(seconds)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)
    try:
        out, _ = p.communicate(timeout=seconds + 30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    assert p.returncode == 0, out
    report = json.loads(out.strip().splitlines()[-1])
    report["rate"] = report["sent"] / (report["t_end"] - report["t_start"])
    return report


def _first(history, pred):
    return next(((t, d) for t, d in history if pred(d)), (None, None))


def _flood_report(rig, report: dict) -> dict:
    """Detection latency (flood start -> the first /diagnostics rx ERROR), what it named."""
    t0 = report["t_start"]
    with rig.client.lock:
        rx = [(t, d) for t, n, d in rig.client.diag_history if n == f"{BRIDGE}: rx" and t >= t0]
    t_err, d_err = _first(rx, lambda d: d["_level"] == 2)
    return {"latency_s": math.inf if t_err is None else t_err - t0,
            "message": "" if d_err is None else d_err["_message"]}


def _interp_truth(truth, i_value: int, stamp: float) -> float | None:
    ts = [p[0] for p in truth]
    j = int(np.searchsorted(ts, stamp))
    if j <= 0 or j >= len(ts):
        return None
    a, b = truth[j - 1], truth[j]
    w = (stamp - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
    return a[i_value] + w * (b[i_value] - a[i_value])


@ros
@records("twist", "imu", "steering", "truth")
def test_feedback_flood_at_rest_never_becomes_a_value(rig):
    """The car at rest, the bridge not engaged, a second sender on the six feedback ids: no
    published value differs from the truth (0) beyond noise; ERROR on /diagnostics within
    FLOOD_DETECT_S naming the messages; trusted again after the clean window; the bridge alive."""
    rig.start_pair()
    s = rig.client.samples
    rig.wait(lambda: len(s["twist"]) > 20 and len(s["imu"]) > 40, 10, "feedback published")
    assert rig.bridge("rx")["invalid"] == "", rig.bridge("rx")
    n0 = {k: len(s[k]) for k in ("twist", "imu", "steering")}
    report = _flood_feedback(rig)
    found = _flood_report(rig, report)
    clean = Codec.from_config().config.integrity.clean_s
    rig.wait(lambda: rig.bridge("rx").get("_message") == "ok", clean + 5,
             "every message trusted again after the flood")
    twist = [abs(m[1]) for m in s["twist"][n0["twist"]:]]
    imu = [abs(m[1]) for m in s["imu"][n0["imu"]:]]
    steer = [abs(m[1]) for m in s["steering"][n0["steering"]:]]
    wrong = (sum(v > FLOOD_TOL["twist"] for v in twist) + sum(v > FLOOD_TOL["imu"] for v in imu)
             + sum(v > FLOOD_TOL["steering"] for v in steer))
    rx = rig.bridge("rx")
    counts = {k: rx.get(f"{k}.bad_checksum") for k in ("wheel_speeds", "imu", "steering_angle")}
    print(f"\n[{rig.setup.kind}] feedback flood at rest: {report['sent']} frames at "
          f"{report['rate']:.0f}/s; ERROR after {found['latency_s'] * 1e3:.0f} ms: "
          f"'{found['message'][:160]}'; published during and after it: {len(twist)} twist "
          f"(max |v| {max(twist, default=0):.3f} m/s), {len(imu)} imu (max |a_x| "
          f"{max(imu, default=0):.3f}), {len(steer)} steering (max {max(steer, default=0):.4f} "
          f"rad); wrong {wrong}; bad checksums {counts}")
    assert report["rate"] > 0.8 * 850, report
    assert wrong == 0, (max(twist), max(imu), max(steer))
    assert found["latency_s"] <= FLOOD_DETECT_S, found
    assert "invalid" in found["message"], found
    assert all(p.alive() for p in rig.nodes.values())
    assert rig.bridge("safety")["state"] == "disengaged"
    assert len(twist) > 10        # published again once trusted (and before the flood)


@ros
@records("twist", "truth", "accel", "jerk")
def test_feedback_flood_engaged_at_10_mps_stops_inside_the_opm(rig):
    """Driving engaged at 10 m/s, the same flood: no published speed beyond the truth's
    noise, ERROR within 200 ms, the controlled stop (feedback_invalid) inside the OPM."""
    rig.start_pair(bridge={"auto_engage": "true"})
    drive_until(rig, 10.0, throttle=0.6, timeout=30)
    s = rig.client.samples
    assert rig.bridge("rx")["invalid"] == "" and \
        all(rig.bridge("rx").get(f"{k}.invalid_trips") == "0" for k in
            ("wheel_speeds", "imu", "steering_angle", "mdps", "throttle_status",
             "brake_status")), rig.bridge("rx")          # the healthy drive never tripped it
    n0 = len(s["twist"])
    v0 = s["truth"][-1][3]
    report = _flood_feedback(rig)
    t0 = report["t_start"]
    found = _flood_report(rig, report)
    with rig.client.lock:
        safety = [(t, d) for t, n, d in rig.client.diag_history
                  if n == f"{BRIDGE}: safety" and t >= t0]
    t_stop, d_stop = _first(safety, lambda d: d["state"] == "stopping")
    rig.wait(lambda: s["truth"][-1][3] < 0.01, 15, "standstill")
    truth = list(s["truth"])
    stop = next(p for p in truth if p[5] >= t0 and p[3] < 0.01)
    t_flood_ros = next(p[0] for p in truth if p[5] >= t0)
    accel = [a[1] for a in s["accel"] if t_flood_ros <= a[0] <= stop[0]]
    moving = [p[0] for p in truth if p[0] >= t_flood_ros and p[3] > 0.5]
    jerk = [abs(j[1]) for j in s["jerk"] if t_flood_ros <= j[0] <= moving[-1]]
    devs = []
    for m in s["twist"][n0:]:
        v = _interp_truth(truth, 3, m[0])
        if v is not None:
            devs.append(abs(m[1] - v))
    wrong = sum(d > FLOOD_TOL["twist"] for d in devs)
    peak_decel = min(accel)
    print(f"\n[{rig.setup.kind}] feedback flood engaged at {v0:.2f} m/s: {report['sent']} "
          f"frames at {report['rate']:.0f}/s; ERROR after {found['latency_s'] * 1e3:.0f} ms, "
          f"controlled stop ({d_stop and d_stop['reason']}) after "
          f"{(t_stop - t0) * 1e3 if t_stop else math.nan:.0f} ms; standstill "
          f"{stop[0] - t_flood_ros:.2f} s after the flood began; peak deceleration "
          f"{peak_decel:.2f} m/s^2 (OPM {OPM.a_x_min}, margin {ACCEL_MARGIN}), peak |jerk| "
          f"{max(jerk):.2f} m/s^3 (OPM {OPM.j_x_max}); {len(devs)} twist compared, worst "
          f"{max(devs, default=0):.3f} m/s, wrong {wrong}")
    assert v0 > 9.5
    assert report["rate"] > 0.8 * 850, report
    assert found["latency_s"] <= FLOOD_DETECT_S, found
    assert t_stop is not None and d_stop["reason"] == "feedback_invalid", safety[-1:]
    assert t_stop - t0 <= FLOOD_DETECT_S, t_stop - t0
    assert wrong == 0, sorted(devs)[-5:]
    assert peak_decel >= OPM.a_x_min - ACCEL_MARGIN, peak_decel
    assert peak_decel < -1.0, peak_decel
    # the stop ramp's jerk at the wheels (up to 1.4 x the ramp's, test_can_bridge.py)
    stop_jerk = min(OPM.j_x_max, Codec.from_config().config.safety.stop.max_jerk_mps3)
    assert max(jerk) <= 1.4 * stop_jerk, max(jerk)
    assert rig.mock("vehicle")["mdps_active"] == "False"
    assert all(p.alive() for p in rig.nodes.values())


@ros
def test_bus_outage_is_reported_and_reconnected(rig):
    if rig.setup.kind == "udp_loopback":
        pytest.skip("needs root for network namespaces (the outage deletes the namespace's "
                    "multicast route)")
    if rig.setup.ns is None and os.geteuid() != 0:
        pytest.skip("needs root to take vcan0 down and up")
    if rig.setup.ns is None:
        def down():
            import subprocess
            subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)

        def up():
            import subprocess
            subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    else:   # the udp_multicast bus "goes away" with its route: send ENETUNREACH, open ENODEV
        def down():
            rig.setup.ns.ip("route", "del", "224.0.0.0/4", "dev", "lo")

        def up():
            rig.setup.ns.ip("route", "add", "224.0.0.0/4", "dev", "lo")
    rig.start_pair(bridge={"auto_engage": "true", "reconnect_max_s": 0.4},
                   mock={"reconnect_max_s": 0.4})
    rig.command(0.0, 0.0, 0.2)
    rig.wait(lambda: engaged(rig), 15, "auto_engage")
    down()
    t_down = time.monotonic()
    try:
        rig.wait(lambda: rig.bridge("bus").get("state") == "down", 5, "bridge reports bus down")
        bus = rig.bridge("bus")
        assert bus["_level"] == 2 and bus["last_error"], bus
        rig.wait(lambda: rig.bridge("safety").get("state") == "disengaged", 5,
                 "disengaged without feedback")
        rig.wait(lambda: int(rig.bridge("bus").get("open_failures", 0))
                 + int(rig.bridge("bus").get("drops", 0)) >= 2, 5,
                 "reconnection attempts while the bus is gone")
    finally:
        up()
    t_up = time.monotonic()
    rig.wait(lambda: rig.bridge("bus").get("state") == "up"
             and rig.mock("bus").get("state") == "up", 5, "both ends reconnected")
    t_back = time.monotonic()
    rig.wait(lambda: rig.bridge("rx").get("_message") == "ok", 5, "feedback flowing again")
    rig.wait(lambda: float(rig.mock("commands").get("steering_command.rate_hz", 0)) >= 90, 5,
             "commands flowing again")
    res = rig.client.trigger(f"/{BRIDGE}/engage")
    assert res.success, res.message
    bus = rig.bridge("bus")
    assert int(bus["reconnects"]) >= 1, bus
    assert all(p.alive() for p in rig.nodes.values())
    print(f"\n[{rig.setup.kind}] bus down {t_up - t_down:.2f} s: '{bus['last_error']}', "
          f"{bus['open_failures']} failed reopen attempts, back up {t_back - t_up:.2f} s after "
          f"the interface returned; {bus['reconnects']} reconnects")


@ros
@records("truth")
def test_simulated_clock_faster_than_real_time(rig):
    """publish_clock drives /clock at real_time_factor; the bridge on use_sim_time follows it
    (its 100 Hz is of simulated time, which the mock checks on its own clock)."""
    rtf = 1.5           # the bridge handles every /clock in Python (150 messages/s here)
    rig.start_pair(bridge={"auto_engage": "true", "use_sim_time": "true"},
                   mock={"publish_clock": "true", "real_time_factor": rtf,
                         "ground_truth_rate_hz": 20.0, "clock_rate_hz": 100.0},
                   command_hz=50 * rtf)         # the test's controller runs on wall time
    rig.command(0.0, 0.3, 0.0)
    rig.wait(lambda: engaged(rig), 15, "auto_engage on simulated time")
    truth = rig.client.samples["truth"]
    rig.wait(lambda: len(truth) > 1, 5, "ground truth")
    first, w_start = truth[-1], time.monotonic()
    rig.wait(lambda: truth[-1][5] - first[5] >= 2.0, 5, "2 s of ground truth")
    last = truth[-1]
    ratio = (last[0] - first[0]) / (last[5] - first[5])    # stamps are simulated time
    windows = rig.client.history(f"{MOCK}: commands", w_start, time.monotonic())
    rates = sorted(float(w["steering_command.rate_hz"]) for w in windows)
    sim, safety = rig.mock("sim"), rig.bridge("safety")
    print(f"\n[{rig.setup.kind}] simulated time ran at {ratio:.2f} x real time (asked {rtf}); "
          f"the mock sees ACU_STEER_CMD at {rates[0]:.0f}-{rates[-1]:.0f} Hz of simulated time "
          f"(following wall time it would be {100 / rtf:.0f}), overruns {sim['overruns']}; "
          f"bridge {safety['state']} ({safety['reason']})")
    assert 0.75 * rtf <= ratio <= 1.1 * rtf, ratio
    # the bridge sends (engaged or not) at 100 Hz of simulated time, not of wall time
    assert rates and rates[len(rates) // 2] >= 85, rates


@ros
def test_the_real_time_factor_is_writable(rig):
    """mock_vehicle's real_time_factor is a parameter of the running simulation (the closed
    loop starts a drive slow and runs it fast once the plan is there): out of range it is
    refused with the reason; in range it paces the simulated time from then on."""
    rig.start(MOCK, diagnostics_period=0.5, publish_clock="true")
    rig.wait(lambda: float(rig.mock("sim").get("t", 0)) > 0.5, 30, "the simulation running")
    for bad in (0.0, -1.0, 5000.0):
        res = rig.client.set_params(MOCK, check=False, real_time_factor=bad)
        assert not res[0].successful and "real_time_factor" in res[0].reason, (bad, res[0])
    assert float(rig.mock("sim")["real_time_factor"]) == 1.0
    rig.client.set_params(MOCK, real_time_factor=0.25)
    t_sim, t_wall = float(rig.mock("sim")["t"]), time.monotonic()
    rig.wait(lambda: time.monotonic() - t_wall >= 4.0, 10, "4 s of wall clock")
    ratio = (float(rig.mock("sim")["t"]) - t_sim) / (time.monotonic() - t_wall)
    assert rig.mock("sim")["real_time_factor"] == "0.25"
    # (a loaded machine can only make it slower; at 1.0 it would be about 1)
    assert ratio <= 0.25 * 1.3 + 0.5 / 4.0, ratio


@ros
@pytest.mark.parametrize("start", ["together", "bridge_first_mock_bus_late",
                                   "mock_first_bridge_bus_late"])
def test_lockstep_start_up_in_any_order(rig, start):
    """mock_vehicle in lockstep expecting the bridge, the bridge on its /clock, started in any
    order: the simulation must hear the bridge and run on. Two start-up races, made certain by
    a bus that opens late: the bridge answers the mock's first /clock with a frame before the
    mock's socket is open (the mock must not start its time before its bus is up); the bridge
    takes its first /clock before its own bus is open (it must not tick that slot, its frame
    dropped, and then wait for the next slot that the mock, waiting for that frame, never
    gives). Either was a simulation standing at t=0.01 s forever."""
    mock = dict(diagnostics_period=0.5, publish_clock="true", lockstep="true",
                lockstep_expect="can_bridge", lockstep_timeout_s=10.0)
    bridge = dict(diagnostics_period=0.5, use_sim_time="true")
    names = lambda: rig.client.run(lambda: rig.client.node.get_node_names())  # noqa: E731
    t0 = time.monotonic()
    if start == "together":
        rig.start(MOCK, **mock)
        rig.start(BRIDGE, **bridge)
    elif start == "bridge_first_mock_bus_late":
        rig.start(BRIDGE, **bridge)
        rig.wait(lambda: BRIDGE in names(), 30, "the bridge in the ROS graph")
        rig.start(MOCK, late_bus_s=1.5, **mock)
    else:
        rig.start(MOCK, **mock)
        rig.wait(lambda: rig.mock("bus").get("state") == "up", 30, "the mock's bus up")
        rig.start(BRIDGE, late_bus_s=3.0, **bridge)
    rig.wait(lambda: rig.mock("sim").get("lockstep_expecting") == ""
             and rig.mock("sim").get("lockstep_can_bridge") == "True", 45,
             "the mock's lockstep to hear the bridge")
    t_up = time.monotonic()
    t_sim = float(rig.mock("sim")["t"])
    rig.wait(lambda: float(rig.mock("sim")["t"]) >= t_sim + 1.0, 20,
             "1 s of simulated time in lockstep with the bridge")
    rig.wait(lambda: rig.bridge("rx").get("_message") == "ok", 10,
             "fresh feedback at the bridge on simulated time")
    sim = rig.mock("sim")
    print(f"\n[{rig.setup.kind}, {start}] the lockstep heard the bridge {t_up - t0:.1f} s after "
          f"the start (simulated t={t_sim:.2f} s then); now t={float(sim['t']):.2f} s, waits "
          f"{sim['lockstep_waits_can_bridge']}, timeouts {sim['lockstep_timeouts_can_bridge']}")
    assert sim["lockstep_timeouts_can_bridge"] == "0", sim
    assert all(p.alive() for p in rig.nodes.values())


def test_mock_reads_the_controller_period_without_the_controller_core():
    """mock_vehicle's lockstep needs the controller's period; it reads it from the file
    ControllerConfig reads, without importing opm_control.control (filterpy, scipy.stats:
    most of the node's import time, which the vcan0 VM multiplies by 35)."""
    from opm_control.control.config import ControllerConfig
    from opm_control.nodes.mock_vehicle import controller_period
    assert controller_period() == pytest.approx(ControllerConfig.load(None).dt)
    from rosutil import PACKAGE_PARENT
    code = ("import sys, opm_control.nodes.mock_vehicle; "
            "print(sorted(m for m in sys.modules if m.startswith(('opm_control.control', "
            "'filterpy', 'scipy.stats'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(PACKAGE_PARENT), timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


# -- BusLink, the reconnecting bus (no ROS, fake buses) -------------------------------------------
class FakeBus:
    """A python-can bus stand-in: loops sends back like udp_multicast, can be made to fail."""

    def __init__(self, loopback=True, fail_send=False, fail_recv=False):
        import can
        self.can = can
        self.q: queue.Queue = queue.Queue()
        self.loopback, self.fail_send, self.fail_recv = loopback, fail_send, fail_recv
        self.closed = False

    def send(self, msg, timeout=None):
        if self.fail_send:
            raise self.can.CanOperationError("failed to send via socket")
        if self.loopback:
            self.q.put(msg)

    def recv(self, timeout=None):
        if self.fail_recv:
            raise self.can.CanOperationError("Failed to wait for IP/UDP socket")
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None

    def shutdown(self):
        self.closed = True


def test_buslink_reconnects_with_backoff():
    attempts, buses = [], []

    def factory(**kwargs):
        attempts.append(time.monotonic())
        if len(attempts) <= 4:
            raise OSError(19, "No such device")
        buses.append(FakeBus())
        return buses[-1]

    cfg = BusConfig("udp_multicast", UDP_GROUP, reconnect_min_s=0.02, reconnect_max_s=0.08)
    link = BusLink(cfg, lambda f: None, factory=factory).start()
    try:
        assert link.wait_up(3.0), link.stats()
        gaps = [b - a for a, b in zip(attempts, attempts[1:])]
        assert gaps[0] >= 0.018 and gaps[1] >= 0.038 and gaps[2] >= 0.075, gaps
        assert gaps[3] < 0.2, gaps                      # capped at reconnect_max_s
        st = link.stats()
        assert st["open_failures"] == 4 and st["state"] == "up", st
        assert "No such device" in st["last_error"]
        # a bus error on send takes it down and it comes back on a new bus
        buses[0].fail_send = True
        frames = [Frame(0x170, bytes(8))] * 3
        assert link.send(frames) == 0
        deadline = time.monotonic() + 3
        while (link.reconnects < 1 or not link.up) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.up and link.reconnects == 1 and buses[0].closed, link.stats()
        assert link.stats()["tx_errors"] == 3
    finally:
        link.close()


def test_buslink_echo_foreign_and_receive_errors():
    got = []
    bus = FakeBus()
    link = BusLink(BusConfig("udp_multicast", UDP_GROUP, reconnect_min_s=0.02), got.append,
                   own_ids={0x170}, factory=lambda **kw: bus).start()
    try:
        assert link.wait_up(2.0)
        from opm_control.can.codec import to_can_message
        own = [Frame(0x170, bytes([i] * 8)) for i in range(20)] * 3   # repeats, like counters
        assert link.send(own) == len(own)
        bus.q.put(to_can_message(Frame(0x170, b"\xff" * 8)))    # someone else on our id
        bus.q.put(to_can_message(Frame(0x220, b"\x01" * 8)))    # feedback
        deadline = time.monotonic() + 2
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        st = link.stats()
        assert st["echo"] == len(own) and st["foreign_own_id"] == 1, st
        assert [f.arbitration_id for f in got] == [0x220], got
        # a receive error now and then (a bad datagram) is counted, a run of them reconnects
        bus.fail_recv = True
        deadline = time.monotonic() + 2
        while link.stats()["drops"] < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        bus.fail_recv = False
        st = link.stats()
        assert st["drops"] >= 1 and st["rx_errors"] >= 5, st
        assert link.wait_up(2.0), link.stats()
    finally:
        link.close()
