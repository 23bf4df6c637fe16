"""Node `mock_vehicle`: the simulated car at the other end of the CAN bus
(docs/nodes.md#mock_vehicle; core: opm_control/vehicle/, docs/vehicle.md).

    python -m opm_control.nodes.mock_vehicle --ros-args -p interface:=socketcan -p channel:=vcan0
    ros2 param set /mock_vehicle mdps_fault true        # fault injection at run time

A simulation thread steps the MockVehicle core at the model rate, paced by the wall clock
times real_time_factor: before each step it hands the core the frames the BusLink reader
thread received (stamped with the simulated time), after it sends the feedback frames that
are due (minus the injected losses and counter errors) and publishes the GNSS/INS pose, the
ground truth and, with publish_clock, /clock.

With publish_clock and lockstep, simulated time moves on only as fast as the stack keeps up:
after each /clock message the simulation waits (wall clock) until each peer has done the work
of that instant, so a drive is the same on a fast host, a loaded one and an emulated VM:

- the CAN bridge: a steering command frame on the bus after the /clock message (the bridge
  sends one per 10 ms slot of simulated time, at the fastest command rate);
- the controller: a /control/command stamped within its period (config/controller.yaml
  rate_hz) of the new time.

A peer is waited for once it has shown itself (a frame, a command); when it has not answered
within lockstep_timeout_s it is taken as gone (counted, logged) until it shows again, so a
node that died or was never started cannot freeze the car's world. Until the peers of
lockstep_expect have shown themselves (the bridge: its first command frame; the controller:
its first /control/command), however long they take to start, the simulated time creeps: one
/clock step per LOCKSTEP_CREEP_S of wall time (the lockstep lives in ros/lockstep.py, with
the bridge's side of it), so the simulation does not run ahead, burning
the CPU the starting nodes need, yet a starting peer always gets a new instant to answer (a
peer answers each instant once: standing still at one instant, an answer lost there, as a
frame sent before the receiving socket was open, would hold the simulation forever).

With publish_clock the simulated time starts only once this node's bus is up: a peer that
answers the first /clock must not answer into a socket that is not open yet.
"""
from __future__ import annotations

import math
import signal
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from .. import topics
from ..can import COMMAND_KINDS, FEEDBACK_KINDS, Codec
from ..can.bus import BusConfig, BusLink
from ..can.records import Kind
from ..paths import checkout_config_path
from ..ros.convert import (accel_msg, ground_truth_msg, jerk_msg, pose_msg, time_from_msg,
                           time_msg)
from ..ros.lockstep import LockstepOwner
from ..ros.mcap_tap import MCAP_FILE_DESCRIPTION, open_tap, wanted
from ..ros.params import declare as declare_from_config
from ..ros.params import BUS_RANGES, COMMON_RANGES
from ..ros.params import defaults, descriptor
from ..ros.qos import STREAM
from ..ros.runner import freeze_heap, open_record, run
from ..vehicle import MockVehicle, VehicleParams
from ..vehicle.mismatch import Mismatch, PoseBias
from ..vehicle.params import SensorParams

DESCRIPTIONS = {
    "interface": "python-can interface: socketcan, udp_multicast, virtual, ...",
    "channel": "python-can channel: vcan0, or a multicast group for udp_multicast",
    "bitrate": "bit/s; 0 leaves it to the interface",
    "reconnect_min_s": "s before the first reconnection attempt after the bus went away",
    "reconnect_max_s": "s, longest wait between reconnection attempts (doubling backoff)",
    "can_yaml": "CAN mapping; empty: config/can.yaml",
    "vehicle_yaml": "vehicle model and sensors; empty: config/vehicle.yaml",
    "initial_x": "initial position x in world_frame, m (where the localization puts the car: "
                 "with a pose bias the true car stands the bias away)",
    "initial_y": "initial position y in world_frame, m",
    "initial_yaw": "initial heading, rad (counter-clockwise from x)",
    "initial_speed": "initial speed, m/s (the actuators start holding it)",
    "publish_clock": "publish /clock from the simulated time (start 0 s)",
    "lockstep": "with publish_clock: after each /clock wait for the bridge's command frame "
                "and the controller's command of that instant",
    "lockstep_timeout_s": "wall-clock s a peer may take to answer before it is taken as gone",
    "lockstep_expect": "comma-separated peers (can_bridge, controller) the simulated time "
                       "creeps for (one /clock step per 0.1 s) until they have shown "
                       "themselves, however long they take to start",
    "clock_rate_hz": "rate of /clock, Hz of simulated time (at most the model rate)",
    "ground_truth_rate_hz": "rate of /sim/ground_truth*, Hz of simulated time",
    "world_frame": "frame_id of the odometry poses",
    "base_frame": "child_frame_id of the odometry, frame_id of the accelerations",
    "sensor_noise_scale": "factor on every sensor noise and bias of vehicle.yaml (0: exact)",
    "sensor_seed": "sensor noise seed; -1: the seed of vehicle.yaml",
    "actuator_delay_s": "s of dead time before the actuators follow a command (robustness)",
    "mismatch_mass": "factor on vehicle.yaml's mass and yaw inertia (a car unlike the "
                     "controller's model; 1: none)",
    "mismatch_cornering_front": "factor on the front axle's cornering stiffness",
    "mismatch_cornering_rear": "factor on the rear axle's cornering stiffness",
    "mismatch_steering_lag": "factor on the steering time constant",
    "mismatch_powertrain_lag": "factor on the powertrain time constant",
    "mismatch_brake_lag": "factor on the brake time constant",
    "mismatch_drag": "factor on the drag area",
    "mismatch_rolling": "factor on the rolling resistance coefficient",
    "mismatch_tyre_friction": "the tyre friction coefficient; 0: vehicle.yaml's",
    "pose_delay_s": "s a pose is published after it was measured (stamped on publication)",
    "pose_bias_m": "m, length of a slowly turning bias added to the pose's x, y (0: none)",
    "pose_bias_period_s": "s per turn of the pose bias's direction",
    "pose_bias_seed": "seed of the pose bias's initial direction",
    "record_file": "CSV of the ground truth at ground_truth_rate_hz (t, x, y, yaw, v_x, v_y, "
                   "yaw_rate, a_x, a_y, j_x, j_y, pose_bias_x, pose_bias_y, t_model), written "
                   "by the node; t is the stamp of /sim/ground_truth (the node's clock), "
                   "t_model the model's own time from 0; empty: none",
    "diagnostics_period": "s between /diagnostics messages",
    "mcap_file": MCAP_FILE_DESCRIPTION,
}
#: Inclusive ranges of the numeric parameters (ros/params.py descriptor(); docs/nodes.md);
#: those of WRITABLE are there.
RANGES = {
    **BUS_RANGES,
    "initial_x": (-1e6, 1e6), "initial_y": (-1e6, 1e6), "initial_yaw": (-6.3, 6.3),
    "initial_speed": (0.0, 70.0), "lockstep_timeout_s": (0.01, 3600.0),
    "clock_rate_hz": (1.0, 1000.0), "ground_truth_rate_hz": (1.0, 1000.0),
    "sensor_noise_scale": (0.0, 1000.0), "sensor_seed": (-1, 2_147_483_647),
    "actuator_delay_s": (0.0, 1.0), "mismatch_mass": (0.1, 10.0),
    "mismatch_cornering_front": (0.1, 10.0), "mismatch_cornering_rear": (0.1, 10.0),
    "mismatch_steering_lag": (0.1, 10.0), "mismatch_powertrain_lag": (0.1, 10.0),
    "mismatch_brake_lag": (0.1, 10.0), "mismatch_drag": (0.1, 10.0),
    "mismatch_rolling": (0.1, 10.0), "mismatch_tyre_friction": (0.0, 2.0),
    "pose_delay_s": (0.0, 1.0), "pose_bias_m": (0.0, 10.0), "pose_bias_period_s": (1.0, 1e6),
    "pose_bias_seed": (0, 2_147_483_647),
    **COMMON_RANGES,
}
#: Writable at run time: name -> (description, lowest, highest) (None: a bool).
WRITABLE = {
    "mdps_fault": ("the MDPS reports a fault and stops following", None, None),
    "brake_fault": ("the brake reports a fault and stops following", None, None),
    "frame_loss": ("probability that a feedback frame is not sent", 0.0, 1.0),
    "counter_errors": ("probability that a feedback frame carries a wrong counter", 0.0, 1.0),
    "imu_noise_scale": ("factor on the IMU noise (on top of sensor_noise_scale)", 0.0, 1000.0),
    "driver_torque": ("simulated driver's column torque, Nm (+ left)", -20.0, 20.0),
    "driver_brake_pedal": ("simulated driver's brake pedal, 0..1", 0.0, 1.0),
    "driver_accel_pedal": ("simulated driver's accelerator pedal, 0..1", 0.0, 1.0),
    "real_time_factor": ("simulated seconds per wall-clock second; with lockstep, the most "
                         "it may be", 0.01, 1000.0),
}
#: Of WRITABLE, the ones that are not fault injection.
PACING = {"real_time_factor"}
CLOCK_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
#: Wall-clock seconds the simulation may fall behind before it gives up catching up (on the
#: wall clock; with publish_clock it slips after two steps).
MAX_LAG_S = 0.1
#: Seconds the process may take to shut down after close() (see arm_shutdown_guard).
SHUTDOWN_GRACE_S = 5


def mismatch_of(cfg: dict) -> Mismatch:
    """The node's mismatch parameters as a vehicle.mismatch.Mismatch (ValueError if bad)."""
    mu = float(cfg["mismatch_tyre_friction"])
    return Mismatch(
        mass=float(cfg["mismatch_mass"]), cornering_front=float(cfg["mismatch_cornering_front"]),
        cornering_rear=float(cfg["mismatch_cornering_rear"]),
        steering_lag=float(cfg["mismatch_steering_lag"]),
        powertrain_lag=float(cfg["mismatch_powertrain_lag"]),
        brake_lag=float(cfg["mismatch_brake_lag"]), drag=float(cfg["mismatch_drag"]),
        rolling=float(cfg["mismatch_rolling"]), tyre_friction=mu if mu != 0.0 else None,
        pose_delay_s=float(cfg["pose_delay_s"]), pose_bias_m=float(cfg["pose_bias_m"]),
        pose_bias_period_s=float(cfg["pose_bias_period_s"]),
        pose_bias_seed=int(cfg["pose_bias_seed"]))


def controller_period() -> float:
    """s, the controller's step period (config/controller.yaml controller.rate_hz), from the
    file ControllerConfig.load(None) reads, without importing the controller core: its
    estimator imports filterpy and scipy.stats, measured 60 % of this node's import time (on
    the host 1.4 s; in the emulated vcan0 VM, where scipy.stats alone took 30-100 s)."""
    path = checkout_config_path("controller.yaml")
    doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    return 1.0 / float(doc["controller"]["rate_hz"])


def scaled_sensors(sp: SensorParams, k: float, seed: int) -> SensorParams:
    """Sensor parameters with every noise and bias multiplied by k (and the seed)."""
    i, g = sp.imu, sp.gnss
    return replace(
        sp, seed=sp.seed if seed < 0 else seed,
        imu=replace(i, accel_noise_std=i.accel_noise_std * k, accel_bias_x=i.accel_bias_x * k,
                    accel_bias_y=i.accel_bias_y * k, yaw_rate_noise_std=i.yaw_rate_noise_std * k,
                    yaw_rate_bias=i.yaw_rate_bias * k),
        wheel_speed=replace(sp.wheel_speed, noise_std=sp.wheel_speed.noise_std * k),
        steering_angle=replace(sp.steering_angle, noise_std=sp.steering_angle.noise_std * k),
        gnss=replace(g, position_noise_std=g.position_noise_std * k,
                     yaw_noise_std=g.yaw_noise_std * k, speed_noise_std=g.speed_noise_std * k,
                     yaw_rate_noise_std=g.yaw_rate_noise_std * k))


class MockVehicleNode(Node):
    def __init__(self) -> None:
        super().__init__(topics.MOCK_VEHICLE_NODE)
        section = topics.MOCK_VEHICLE_NODE
        cfg = declare_from_config(self, DESCRIPTIONS, section=section, skip=set(WRITABLE),
                                  ranges=RANGES)
        base = defaults(section)
        self._inject = {}
        for name, (desc, lo, hi) in WRITABLE.items():
            self._inject[name] = self.declare_parameter(
                name, base[name], descriptor(desc, base[name], read_only=False,
                                             bounds=None if lo is None else (lo, hi))).value
            reason = self._check(name, self._inject[name])
            if reason:
                raise ValueError(reason)
        if cfg["lockstep"] and not cfg["publish_clock"]:
            raise ValueError("lockstep: needs publish_clock (the simulation owns the time)")
        if cfg["sensor_noise_scale"] < 0:
            raise ValueError(f"sensor_noise_scale: must be >= 0, got {cfg['sensor_noise_scale']}")

        codec = Codec.from_config(cfg["can_yaml"] or None)
        params = VehicleParams.load(cfg["vehicle_yaml"] or None)
        params = replace(params, sensors=scaled_sensors(
            params.sensors, float(cfg["sensor_noise_scale"]), int(cfg["sensor_seed"])))
        mm = mismatch_of(cfg)
        params = mm.apply(params)
        bias = (PoseBias(mm.pose_bias_m, mm.pose_bias_period_s, mm.pose_bias_seed)
                if mm.pose_bias_m > 0.0 else None)
        self.mock = MockVehicle(codec, params, actuator_delay=float(cfg["actuator_delay_s"]),
                                pose_delay=mm.pose_delay_s, pose_bias=bias)
        # initial_x, initial_y: where the localization puts the car (with a pose bias the true
        # car stands that bias away from it)
        b0 = self.mock.bias_at(0.0)
        self.mock.reset(x=float(cfg["initial_x"]) - b0[0], y=float(cfg["initial_y"]) - b0[1],
                        yaw=float(cfg["initial_yaw"]), vx=float(cfg["initial_speed"]))
        rate = params.integration.rate_hz
        gt_rate = float(cfg["ground_truth_rate_hz"])
        if not 0 < gt_rate <= rate:
            raise ValueError(f"ground_truth_rate_hz: must be in (0, {rate:g}], got {gt_rate}")
        self._gt_every = max(int(round(rate / gt_rate)), 1)
        clock_rate = float(cfg["clock_rate_hz"])
        if not 0 < clock_rate <= rate:
            raise ValueError(f"clock_rate_hz: must be in (0, {rate:g}], got {clock_rate}")
        self._clock_every = max(int(round(rate / clock_rate)), 1)
        self._gnss = params.sensors.gnss
        self._imu_base = self.mock.sensors.imu.p
        self._rng = np.random.default_rng(params.sensors.seed + 1)
        self._rtf = float(self._inject["real_time_factor"])
        self._publish_clock = bool(cfg["publish_clock"])
        self._world, self._base = str(cfg["world_frame"]), str(cfg["base_frame"])
        self._period = float(cfg["diagnostics_period"])
        self._lock = threading.Lock()
        self._rx: deque = deque()
        self._arrivals = {k: deque(maxlen=2000) for k in COMMAND_KINDS}
        self._accepted = {k: 0 for k in COMMAND_KINDS}
        self._fresh = {k: False for k in COMMAND_KINDS}
        self._timeouts = {k: 0 for k in COMMAND_KINDS}
        self._injected = {"lost": 0, "counter_errors": 0}
        self._steps = 0
        self._overruns = 0
        self._pace = (time.monotonic(), self.mock.t)
        self._rtf_measured = math.nan
        self._apply_injection()
        self._lockstep = bool(cfg["lockstep"])
        self._cmd_id = codec.frame_id(Kind.STEERING_COMMAND)   # the fastest command: 100 Hz
        expect = [p.strip() for p in str(cfg["lockstep_expect"]).split(",") if p.strip()]
        if expect and not self._lockstep:
            raise ValueError("lockstep_expect: needs lockstep")
        # the peers' answers after each /clock instant (ros/lockstep.py)
        self._peers = LockstepOwner(
            expect, float(cfg["lockstep_timeout_s"]), controller_period(),
            republish=lambda t: self._pub_clock.publish(Clock(clock=time_msg(t))),
            say=self._say, stopped=lambda: self._stop.is_set())
        self._gt_published = 0               # /sim/ground_truth messages sent
        self._record = open_record(cfg["record_file"],
                                   "t,x,y,yaw,v_x,v_y,yaw_rate,a_x,a_y,j_x,j_y,"
                                   "pose_bias_x,pose_bias_y,t_model")

        self._pub_odom = self.create_publisher(Odometry, topics.ODOMETRY, STREAM)
        self._pub_gt = self.create_publisher(Odometry, topics.GROUND_TRUTH, STREAM)
        self._pub_acc = self.create_publisher(AccelStamped, topics.GROUND_TRUTH_ACCEL, STREAM)
        self._pub_jerk = self.create_publisher(AccelStamped, topics.GROUND_TRUTH_JERK, STREAM)
        self._pub_clock = (self.create_publisher(Clock, topics.CLOCK, CLOCK_QOS)
                           if self._publish_clock else None)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        # (the log time: the model's, which publishing /clock is the node's time)
        self._tap = open_tap(str(cfg["mcap_file"]), self,
                             (lambda: int(round(self.mock.t * 1e9)))
                             if self._publish_clock else None)
        self.add_on_set_parameters_callback(self._judge)
        self.add_post_set_parameters_callback(self._applied)

        bus_cfg = BusConfig(str(cfg["interface"]), str(cfg["channel"]), int(cfg["bitrate"]),
                            float(cfg["reconnect_min_s"]), float(cfg["reconnect_max_s"]))
        own = {codec.frame_id(k) for k in FEEDBACK_KINDS}
        freeze_heap()       # before the model loop runs (ros/runner.py)
        if self._lockstep:
            self.create_subscription(JointState, topics.CONTROL_COMMAND, self._on_command,
                                     STREAM)
        self.link = BusLink(bus_cfg, self._on_frame, own_ids=own).start()
        self._stop = threading.Event()
        # what the model and reader threads have to say, logged by the executor (_say)
        self._said: deque = deque()
        self._say_guard = self.create_guard_condition(self._log_said)
        self._step_due = math.nan            # monotonic s at which the current step was due
        self._frame_t = -math.inf            # model time given to the newest received frame
        self._thread = threading.Thread(target=self._simulate, name="sim", daemon=True)
        self._thread.start()
        self.create_timer(self._period, self._publish_diagnostics)
        s = self.mock.state
        self.get_logger().info(
            f"bus {bus_cfg.describe()}, model at {rate:g} Hz, real_time_factor {self._rtf:g}"
            f"{', publishing /clock' if self._publish_clock else ''}"
            f"{', lockstep with can_bridge and controller' if self._lockstep else ''}; "
            f"start at x={s.x:g} "
            f"y={s.y:g} yaw={s.yaw:g} v={s.vx:g}")

    # -- fault injection parameters -------------------------------------------------------------
    @staticmethod
    def _check(name: str, value) -> str:
        _, lo, hi = WRITABLE[name]
        if lo is None:
            return "" if isinstance(value, bool) else f"{name}: must be a bool, got {value!r}"
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value) or not lo <= value <= hi:
            return f"{name}: must be a number in [{lo:g}, {hi:g}], got {value!r}"
        return ""

    def _judge(self, params) -> SetParametersResult:
        for p in params:
            if p.name in WRITABLE:
                reason = self._check(p.name, p.value)
                if reason:
                    return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _applied(self, params) -> None:
        changed = {p.name: p.value for p in params if p.name in WRITABLE}
        if not changed:
            return
        with self._lock:
            self._inject.update(changed)
            self._apply_injection()
        faults = {k: v for k, v in changed.items() if k not in PACING}
        if faults:
            self.get_logger().warning(f"fault injection: {faults}")
        if "real_time_factor" in changed:
            self.get_logger().info(f"real_time_factor {self._rtf:g}")

    def _apply_injection(self) -> None:
        j, m = self._inject, self.mock
        self._rtf = float(j["real_time_factor"])
        m.faults.mdps, m.faults.brake = bool(j["mdps_fault"]), bool(j["brake_fault"])
        m.driver.torque = float(j["driver_torque"])
        m.driver.brake_pedal = float(j["driver_brake_pedal"])
        m.driver.accel_pedal = float(j["driver_accel_pedal"])
        k, b = float(j["imu_noise_scale"]), self._imu_base
        m.sensors.imu.p = replace(b, accel_noise_std=b.accel_noise_std * k,
                                  yaw_rate_noise_std=b.yaw_rate_noise_std * k)

    def _corrupt(self, frames):
        loss, errors = float(self._inject["frame_loss"]), float(self._inject["counter_errors"])
        if loss <= 0.0 and errors <= 0.0:
            return frames
        codec, out = self.mock.codec, []
        for f in frames:
            if loss > 0.0 and self._rng.random() < loss:
                self._injected["lost"] += 1
                continue
            if errors > 0.0 and self._rng.random() < errors:
                r = codec.decode_frame(f)
                if r.ok:
                    modulo = 1 << codec.counter_bits(r.kind)
                    wrong = (r.counter + int(self._rng.integers(1, modulo))) % modulo
                    f = codec.encode(r.record, wrong, timestamp=f.timestamp)
                    self._injected["counter_errors"] += 1
            out.append(f)
        return out

    # -- lockstep -------------------------------------------------------------------------------
    def _on_frame(self, frame) -> None:             # BusLink reader thread
        self._rx.append(frame)
        if self._lockstep and frame.arbitration_id == self._cmd_id:
            self._peers.frame_seen()

    def _on_command(self, msg: JointState) -> None:
        self._peers.command_seen(time_from_msg(msg.header.stamp))

    def _say(self, level: str, message: str) -> None:
        """A log line from the model or the reader thread, logged by the executor: rclpy's
        logger inspects the caller's frames and modules (0.1-1 s for a first call on a loaded
        machine), and in the model loop that stall made the next command frames late in model
        time: a cascade of timeouts, each logged."""
        self._said.append((level, message))
        self._say_guard.trigger()

    def _log_said(self) -> None:
        log = self.get_logger()
        while self._said:
            level, message = self._said.popleft()
            getattr(log, level)(message)

    def _arrival(self, frame) -> float | None:
        """On the wall clock, the model time at which frame reached this host (its receive
        timestamp, wall clock, against the wall time the current step was due): a frame that
        came while the model loop was held up (and now catches up) gets the time it came at,
        not the time of the step that takes it, so the actuators' command timeouts judge the
        bus, not this process's stalls. None (the step's time) on /clock and without a
        timestamp."""
        ts = getattr(frame, "timestamp", 0.0) or 0.0
        if self._publish_clock or ts <= 0.0 or not math.isfinite(self._step_due):
            return None
        came = time.monotonic() - (time.time() - ts)        # the arrival, monotonic s
        t = self.mock.t - max(self._step_due - came, 0.0) * self._rtf
        t = min(max(t, self._frame_t), self.mock.t)          # in order, not in the future
        self._frame_t = t
        return t

    # -- the simulation thread -------------------------------------------------------------------
    def _simulate(self) -> None:
        dt = self.mock.dt
        if self._publish_clock:
            # the time starts once this end of the bus can hear: a peer answering the first
            # /clock (the bridge's command frame of the slot) must reach an open socket
            while not self.link.up and not self._stop.wait(0.01):
                pass
        due = time.monotonic()
        while not self._stop.is_set():
            period = dt / self._rtf           # (writable: read at every step)
            # On /clock the simulated time is ours: when late, let it slip rather than catch
            # up in a burst (a burst moves /clock ahead of frames still queued at the
            # receivers). On the wall clock, catch up on short delays to stay with it.
            max_lag = 2 * period if self._publish_clock else MAX_LAG_S
            wall = time.monotonic()
            if wall < due:
                time.sleep(min(due - wall, 0.05))
                continue
            if wall - due > max_lag:          # cannot keep up: go on from now
                self._overruns += 1
                due = wall
            self._step_due = due
            due += period
            try:
                frames_before = self._peers.frames_now()
                t_clock = self._one_step(dt, frames_before)
                if t_clock is not None:
                    due = max(due, time.monotonic() - period)  # waiting is not falling behind
            except Exception as exc:  # a bug must show, not silently freeze the car
                if self._stop.is_set() or not self.context.ok():
                    return                    # shutting down (SIGINT ends the context first)
                self.get_logger().error(f"simulation step failed: {exc!r}")
                raise

    def _one_step(self, dt: float, frames_before: int = 0) -> float | None:
        """One model step; with lockstep, the simulated time if it waited for the peers."""
        with self._lock:
            m = self.mock
            while self._rx:
                frame = self._rx.popleft()
                came = self._arrival(frame)
                verdict = m.receive(frame, came)
                if verdict is not None and verdict.accepted and verdict.kind in self._arrivals:
                    self._arrivals[verdict.kind].append(m.t if came is None else came)
                    self._accepted[verdict.kind] += 1
            yaw_rate = m.state.yaw_rate
            state = m.step()
            frames = self._corrupt(m.feedback_frames())
            pose = m.gnss()
            self._steps += 1
            steps = self._steps
            self._watch_commands(state.t)
        stamp = time_msg(state.t) if self._publish_clock else self.get_clock().now().to_msg()
        waited = None
        if self._pub_clock is not None and steps % self._clock_every == 0:
            # The time first, then what was measured at it: a receiver (the bridge) stamps
            # frames with its newest /clock. With lockstep, only once the peers are at this
            # time (the bridge has sent its frame of the slot, so it has taken the /clock).
            self._pub_clock.publish(Clock(clock=time_msg(state.t)))
            if self._lockstep:
                # half a /clock step of tolerance for the controller's stamps (float sums)
                self._peers.await_answers(state.t, frames_before,
                                          0.5 * self.mock.dt * self._clock_every)
                waited = state.t
        self.link.send(frames)
        if steps % self._gt_every == 0:     # (messages are built only for subscribers)
            if self._record is not None:
                # t: the stamp of the messages, the time base of every record of a drive
                # (simulated time on /clock, else the node's wall clock, epoch s: the
                # controller's estimates are on it too); t_model: the model's time, whose
                # steps are exactly dt apart whatever the pacing (the jerk's time base)
                st = state
                self._record.write(f"{time_from_msg(stamp):.6f}," + ",".join(f"{v:.9g}" for v in (
                    st.x, st.y, st.yaw, st.vx, st.vy, st.yaw_rate, st.a_x, st.a_y,
                    st.j_x, st.j_y, *m.bias_at(st.t))) + f",{st.t:.6f}\n")
            if wanted(self._pub_gt, self._tap):
                self._pub_gt.publish(ground_truth_msg(state, stamp, self._world, self._base))
                self._gt_published += 1
            if wanted(self._pub_acc, self._tap):
                self._pub_acc.publish(accel_msg(state, stamp, self._base,
                                                (state.yaw_rate - yaw_rate) / dt))
            if wanted(self._pub_jerk, self._tap):
                self._pub_jerk.publish(jerk_msg(state, stamp, self._base))
        if pose is not None and wanted(self._pub_odom, self._tap):
            g = self._gnss
            self._pub_odom.publish(pose_msg(pose, stamp, self._world, self._base,
                                            g.position_noise_std, g.yaw_noise_std,
                                            g.speed_noise_std, g.yaw_rate_noise_std))
        return waited

    def _watch_commands(self, t: float) -> None:
        for kind in COMMAND_KINDS:
            fresh = not self.mock.rx[kind].timed_out(t)
            # a timeout releases something only while the commands held it (their enable
            # bit): the bridge, disengaged, sends frames that request nothing, and a gap in
            # those (its start-up) releases nothing
            cmd = self.mock.steer_cmd if kind.value == "steering_command" else self.mock.long_cmd
            if self._fresh[kind] and not fresh and bool(getattr(cmd, "enable", True)):
                self._timeouts[kind] += 1
                what = "MDPS released" if kind.value == "steering_command" else "pedals released"
                ms = self.mock.codec.timeout_s(kind) * 1e3
                self._say("warning",
                          f"{kind} timed out ({ms:.0f} ms without a valid frame): {what}")
            self._fresh[kind] = fresh

    # -- diagnostics ----------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        wall = time.monotonic()
        with self._lock:
            m, s = self.mock, self.mock.state
            w0, t0 = self._pace
            if wall > w0:
                self._rtf_measured = (s.t - t0) / (wall - w0)
            self._pace = (wall, s.t)
            window = self._period * self._rtf
            commands = {}
            for kind in COMMAND_KINDS:
                arr = [a for a in self._arrivals[kind] if a > s.t - window]
                gaps = np.diff([s.t - window] + arr + [s.t]) if arr else [window]
                commands[kind] = dict(rate_hz=len(arr) / window, max_gap_ms=max(gaps) * 1e3,
                                      accepted=self._accepted[kind], fresh=self._fresh[kind],
                                      timeouts=self._timeouts[kind])
            vehicle = dict(t=s.t, x=s.x, y=s.y, yaw=s.yaw, speed=s.speed, a_x=s.a_x, a_y=s.a_y,
                           steering_angle=s.steering_angle, throttle=s.throttle, brake=s.brake,
                           standstill=s.standstill, mdps_active=m.mdps_active,
                           rejected=m.rejected, unknown=m.unknown, **self._inject)
            sim = dict(t=s.t, steps=self._steps, ground_truth_published=self._gt_published,
                       real_time_factor=self._rtf,
                       measured_real_time_factor=self._rtf_measured, overruns=self._overruns,
                       publish_clock=self._publish_clock, lockstep=self._lockstep,
                       **self._peers.report(),
                       **{f"injected_{k}": v for k, v in self._injected.items()})
        name = self.get_name()

        def status(what, level, message, values):
            st = DiagnosticStatus(name=f"{name}: {what}", hardware_id="opm_control",
                                  level=level, message=message)
            st.values = [KeyValue(key=k, value=_fmt(v)) for k, v in values.items()]
            return st

        faults = [f for f in ("mdps_fault", "brake_fault") if self._inject[f]]
        v_status = status("vehicle", DiagnosticStatus.WARN if faults else DiagnosticStatus.OK,
                          f"faults injected: {', '.join(faults)}" if faults
                          else f"{vehicle['speed']:.2f} m/s", vehicle)
        stale = [str(k) for k, c in commands.items() if not c["fresh"] and c["accepted"]]
        c_values = {f"{k}.{f}": v for k, c in commands.items() for f, v in c.items()}
        c_status = status("commands", DiagnosticStatus.WARN if stale else DiagnosticStatus.OK,
                          f"timed out: {', '.join(stale)}" if stale else "ok", c_values)
        link = self.link.stats()
        b_status = status("bus", DiagnosticStatus.OK if link["state"] == "up"
                          else DiagnosticStatus.ERROR,
                          "up" if link["state"] == "up" else f"down: {link['last_error']}", link)
        s_status = status("sim", DiagnosticStatus.WARN if sim["overruns"] else DiagnosticStatus.OK,
                          f"t={sim['t']:.2f} s", sim)
        msg = DiagnosticArray(status=[v_status, c_status, b_status, s_status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def close(self) -> None:
        arm_shutdown_guard()
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.link.close()
        if self._record is not None:
            self._record.close()


def arm_shutdown_guard(seconds: int = SHUTDOWN_GRACE_S) -> None:
    """End the process if tearing down DDS hangs: Fast DDS 2.14 can deadlock destroying a
    participant while a peer's endpoints are being removed (the main thread spins in
    DomainParticipant::set_listener, holding the GIL). SIGALRM's default action ends the
    process even then; a normal exit within the grace time cancels nothing and loses nothing."""
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(seconds)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def main(args: list[str] | None = None) -> int:
    return run(MockVehicleNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
