"""Node `can_bridge`: the controller's command through the safety layer onto CAN, and the
car's CAN feedback back to ROS (docs/nodes.md#can_bridge; core: opm_control/can/).

    python -m opm_control.nodes.can_bridge --ros-args -p interface:=socketcan -p channel:=can0

Threads: a BusLink reader thread feeds every received frame to the CanBridge core; a send
thread steps the core and sends the command frames at 100 Hz on absolute deadlines (steady
clock; under use_sim_time the simulated time, woken by every /clock update, which a helper
node takes in a thread of its own so a busy executor cannot hold the simulated time back);
the executor runs the subscriptions, services and diagnostics. One lock guards the core, so
reading the bus never holds up a send for longer than one frame's decode. The send loop is not
an rclpy timer: in Python the executor's timers showed tens of milliseconds of jitter whenever
other callbacks were busy (the multi-threaded executor spins while a callback group is taken);
a dedicated thread keeps it to the interpreter's switch interval (set to 1 ms here).
"""
from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from .. import topics
from ..can import COMMAND_KINDS, FEEDBACK_KINDS, CanBridge, Kind, Reason, SafetyState
from ..can.bus import BusConfig, BusLink
from ..opm import preset
from ..ros.convert import (command_from_msg, imu_msg, opm_from_msg, pedals_msg, steering_msg,
                           time_from_msg, time_msg, twist_msg)
from ..ros.lockstep import SIM_TIME_EPS, ClockFollower, SlotPacer, wait_while
from ..ros.mcap_tap import MCAP_FILE_DESCRIPTION, open_tap, wanted
from ..ros.params import declare as declare_from_config
from ..ros.params import BUS_RANGES, COMMON_RANGES
from ..ros.qos import LATCHED, STREAM
from ..ros.runner import freeze_heap, open_record, run
from ..vehicle import LongitudinalMap, VehicleParams

DESCRIPTIONS = {
    "interface": "python-can interface: socketcan, udp_multicast, virtual, pcan, ...",
    "channel": "python-can channel: vcan0, can0, or a multicast group for udp_multicast",
    "bitrate": "bit/s; 0 leaves it to the interface",
    "reconnect_min_s": "s before the first reconnection attempt after the bus went away",
    "reconnect_max_s": "s, longest wait between reconnection attempts (doubling backoff)",
    "can_yaml": "CAN mapping and safety limits; empty: config/can.yaml",
    "vehicle_yaml": "vehicle whose pedal map the safety layer uses; empty: config/vehicle.yaml",
    "auto_engage": "engage once by itself: fresh command, feedback healthy for 1 s",
    "initial_preset": "OPM preset used until /opm/active arrives",
    "base_frame": "frame_id of /vehicle/twist and /vehicle/imu",
    "jitter_window_s": "s of ticks over which send jitter and latency are reported",
    "record_file": "CSV written at every tick (t, command_age_ms, interval_ms, engaged: as "
                   "the tick began, the state its command was judged in); empty: none",
    "diagnostics_period": "s between /diagnostics messages",
    "mcap_file": MCAP_FILE_DESCRIPTION,
}
#: Inclusive ranges of the numeric parameters (ros/params.py descriptor(); docs/nodes.md).
RANGES = {
    **BUS_RANGES,
    "jitter_window_s": (1.0, 3600.0),
    **COMMON_RANGES,
}

#: Why engagement was refused, for people.
EXPLAIN = {
    Reason.COMMAND_STALE: f"no fresh command on {topics.CONTROL_COMMAND}",
    Reason.FEEDBACK_TIMEOUT: "vehicle feedback missing or late",
    Reason.RX_BAD_FRAMES: "a run of bad feedback frames",
    Reason.RX_INVALID: "a feedback message failed its integrity checks (a second sender?)",
    Reason.MDPS_FAULT: "the MDPS reports a fault",
    Reason.BRAKE_FAULT: "the brake reports a fault",
    Reason.DRIVER_STEERING: "the driver is steering",
    Reason.DRIVER_BRAKE: "the driver is braking",
    Reason.DRIVER_THROTTLE: "the driver is pressing the accelerator",
}
#: /clock: the newest only, reliably (mock_vehicle's lockstep waits for this node's frame of
#: each /clock instant: a lost message would hold the simulation up).
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
#: Under use_sim_time, wall-clock s a tick waits for the reader thread to take the feedback
#: of the slot before (see _await_reader).
READER_WAIT_S = 0.5
#: Under use_sim_time, wall-clock s a tick of an engaged bridge waits for its executor to take
#: a command when the newest is half the command timeout old (see _await_command).
COMMAND_WAIT_S = 1.0
#: auto_engage waits for this long a stretch of healthy feedback, s.
AUTO_ENGAGE_SETTLE_S = 1.0
#: Disengagement reasons that are the driver's doing (WARN), not a fault (ERROR).
DRIVER_REASONS = {Reason.DRIVER_STEERING, Reason.DRIVER_BRAKE, Reason.DRIVER_THROTTLE}


def percentiles(values, qs=(50, 99)) -> dict[str, float]:
    if not values:
        return {f"p{q}": math.nan for q in qs} | {"max": math.nan}
    arr = np.asarray(values, dtype=float)
    out = {f"p{q}": float(np.percentile(arr, q)) for q in qs}
    out["max"] = float(arr.max())
    return out


class CanBridgeNode(Node):
    def __init__(self) -> None:
        super().__init__(topics.CAN_BRIDGE_NODE)
        cfg = declare_from_config(self, DESCRIPTIONS, section=topics.CAN_BRIDGE_NODE,
                                  ranges=RANGES)
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        # under use_sim_time: /clock, taken in a thread of its own (ros/lockstep.py)
        self._sim_clock: ClockFollower | None = None
        bus_cfg = BusConfig(str(cfg["interface"]), str(cfg["channel"]), int(cfg["bitrate"]),
                            float(cfg["reconnect_min_s"]), float(cfg["reconnect_max_s"]))
        vehicle = VehicleParams.load(cfg["vehicle_yaml"] or None)
        self.bridge = CanBridge.from_config(preset(str(cfg["initial_preset"])),
                                            LongitudinalMap(vehicle), cfg["can_yaml"] or None)
        codec = self.bridge.codec
        self._period = 1.0 / max(codec.rate_hz(k) for k in COMMAND_KINDS)
        # the feedback that comes every slot (the reader's pace under sim time)
        self._per_slot = [k for k in FEEDBACK_KINDS
                          if codec.period_s(k) <= self._period + SIM_TIME_EPS]
        self._frame = str(cfg["base_frame"])
        imu = vehicle.sensors.imu
        self._imu_std = (imu.accel_noise_std, imu.yaw_rate_noise_std)
        self._auto_engage = bool(cfg["auto_engage"])
        self._healthy_since: float | None = None
        self._lock = threading.Lock()
        # notified (with _lock held) when a frame or a command has been taken
        self._news = threading.Condition(self._lock)
        self._state_lock = threading.Lock()

        # bookkeeping (under the lock)
        window = max(int(float(cfg["jitter_window_s"]) / self._period), 10)
        self._intervals: deque = deque(maxlen=window)     # s between sends
        self._latencies: deque = deque(maxlen=window)     # s command arrival -> its frame sent
        self._last_send: float | None = None
        self._cmd_arrival: float | None = None            # _tick_time(), not yet sent
        self._cmd_time = -math.inf                        # _now() of the newest command
        self._cmd_stamp = -math.inf                       # its header stamp (sim time)
        self._cmd_period = math.nan                       # between the last two stamps
        self._commands = 0
        self._bad_commands = 0
        self._last_bad_command = ""
        self._opm_source = f"initial_preset {cfg['initial_preset']}"
        self._opm_refused = 0
        self._last_refusal = ""
        self._state = (self.bridge.safety.state, self.bridge.safety.reason)
        self._invalid: dict[Kind, str] = {}   # feedback declared invalid, as last reported
        self._published: dict[Kind, object] = {}
        self._ticks = 0
        self._late_ticks = 0         # sent more than 1.5 periods after the previous one
        self._missed_ticks = 0       # periods skipped because the loop was that late
        self._max_jitter = 0.0       # s, since start

        self._pub_twist = self.create_publisher(TwistStamped, topics.VEHICLE_TWIST, STREAM)
        self._pub_imu = self.create_publisher(Imu, topics.VEHICLE_IMU, STREAM)
        self._pub_steer = self.create_publisher(JointState, topics.VEHICLE_STEERING, STREAM)
        self._pub_pedals = self.create_publisher(JointState, topics.VEHICLE_PEDALS, STREAM)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        self._tap = open_tap(str(cfg["mcap_file"]), self)   # (every publisher above)
        io_group = MutuallyExclusiveCallbackGroup()
        self.create_subscription(JointState, topics.CONTROL_COMMAND, self._on_command, STREAM,
                                 callback_group=io_group)
        self.create_subscription(Float64MultiArray, topics.OPM_ACTIVE, self._on_opm, LATCHED,
                                 callback_group=io_group)
        self.create_service(Trigger, topics.ENGAGE, self._srv_engage, callback_group=io_group)
        self.create_service(Trigger, topics.DISENGAGE, self._srv_disengage,
                            callback_group=io_group)

        self._record = open_record(str(cfg["record_file"]),
                                   "t,command_age_ms,interval_ms,engaged")
        own = {codec.frame_id(k) for k in COMMAND_KINDS}
        # what start-up built out of the cyclic GC before the threads run (ros/runner.py)
        freeze_heap()
        self.link = BusLink(bus_cfg, self._on_frame, own_ids=own).start()
        self._bus_state = "starting"      # so the first state, up or down, is logged
        self._stop = threading.Event()
        if self._sim_time:
            self._sim_clock = ClockFollower(self, topics.CLOCK, CLOCK_QOS)
        self.create_timer(float(cfg["diagnostics_period"]), self._publish_diagnostics,
                          callback_group=io_group)
        # A change of the safety or bus state is logged and reported by the executor, woken
        # by the send loop: rclpy's logger inspects the caller's frames and modules (measured
        # here 0.1-1 s for a first call on a loaded machine), and in the send loop that made
        # the next frames that late (the mock's MDPS timed out at every state change).
        self._state_changed = self.create_guard_condition(self._check_state,
                                                          callback_group=io_group)
        self.get_logger().info(
            f"bus {bus_cfg.describe()}, sending at {1.0 / self._period:.0f} Hz, "
            f"OPM {self.bridge.safety.opm} until {topics.OPM_ACTIVE} arrives"
            f"{', auto_engage' if self._auto_engage else ''}")
        # The send loop starts from the executor's first callback: the constructor's and the
        # runner's start-up (its GC collection, the executor's first wait) are done by then.
        # Started in the constructor, its first frame was followed by a 220 ms gap on an idle
        # machine (the mock's MDPS and pedal command timeouts at start-up).
        self._sender = threading.Thread(target=self._send_loop, name="can-tx", daemon=True)
        self._start_timer = self.create_timer(0.0, self._start_sender, callback_group=io_group)

    def _start_sender(self) -> None:
        self._start_timer.cancel()
        if self._sender.ident is None and not self._stop.is_set():   # (once)
            self._sender.start()

    # -- time -----------------------------------------------------------------------------------
    def _now(self) -> float:
        if self._sim_clock is not None:
            return self._sim_clock.now
        return self.get_clock().now().nanoseconds * 1e-9

    def _frame_time(self, frame) -> float:
        """The node's time when frame reached this host's socket (python-can's receive
        timestamp, wall clock, from the kernel for socketcan and udp_multicast). Under sim
        time, the newest /clock taken before that instant: the reader thread may take the
        frame only after a later /clock (measured: 1 frame in 10 stamped a 10 ms slot late,
        which skews the estimator's time base); the kernel's stamp is not late."""
        if self._sim_clock is None:
            return self._now()
        return self._sim_clock.at(frame.timestamp)

    def _tick_time(self) -> float:
        """Clock of the jitter measurement: steady wall time, or ROS time under sim time."""
        return self._now() if self._sim_time else time.monotonic()

    # -- inputs ---------------------------------------------------------------------------------
    def _on_frame(self, frame) -> None:       # BusLink reader thread
        now = self._frame_time(frame)
        with self._lock:
            self.bridge.receive(frame, now)
            self._news.notify_all()
        if self._tap is not None:
            self._tap.record_frame("rx", frame, now)

    def _on_command(self, msg: JointState) -> None:
        now = self._now()
        try:
            cmd = command_from_msg(msg, now)
        except ValueError as exc:
            with self._lock:
                self._bad_commands += 1
                first = self._last_bad_command != str(exc)
                self._last_bad_command = str(exc)
            if first:
                self.get_logger().error(f"ignoring malformed command: {exc}")
            return
        stamp = time_from_msg(msg.header.stamp)
        with self._lock:
            self.bridge.set_command(cmd)
            self._cmd_time = now
            if stamp > self._cmd_stamp:
                if self._cmd_stamp > 0.0:
                    self._cmd_period = stamp - self._cmd_stamp
                self._cmd_stamp = stamp
            self._commands += 1
            self._news.notify_all()
            if self._cmd_arrival is None:
                self._cmd_arrival = self._tick_time()

    def _on_opm(self, msg: Float64MultiArray) -> None:
        try:
            opm = opm_from_msg(msg)
            with self._lock:
                # engaged, a tighter OPM takes over after safety.opm_change_hold_s (rule 4)
                self.bridge.safety.set_opm(opm, self._now())
                self._opm_source = topics.OPM_ACTIVE
        except ValueError as exc:
            with self._lock:
                self._opm_refused += 1
            self.get_logger().error(f"refused OPM on {topics.OPM_ACTIVE}: {exc}; keeping "
                                    f"{self.bridge.safety.opm}")
            return
        self.get_logger().info(f"OPM now {opm}")

    # -- engagement -----------------------------------------------------------------------------
    def _engage_locked(self, now: float) -> tuple[bool, str]:
        if self.bridge.safety.state is SafetyState.ENGAGED:
            return True, "already engaged"
        ok, reason = self.bridge.engage(now)
        if ok:
            return True, "engaged"
        detail = EXPLAIN.get(reason, "")
        if reason is Reason.FEEDBACK_TIMEOUT:
            stale = self.bridge.rx.monitor.timed_out(now)
            detail += f": {', '.join(str(k) for k in stale)}"
        elif reason is Reason.RX_INVALID:
            detail += f": {_describe_invalid(self.bridge.rx.invalid())}"
        self._last_refusal = f"{reason}: {detail}" if detail else str(reason)
        return False, self._last_refusal

    def _auto_engage_step(self, now: float) -> None:
        """auto_engage: engage once the feedback has been healthy for AUTO_ENGAGE_SETTLE_S
        (not at the first frame of a link that is still settling) and a command is fresh."""
        fb = self.bridge.feedback(now)
        if self.bridge.safety.fault_reason(fb) is not Reason.NONE:
            self._healthy_since = None
        elif self._healthy_since is None:
            self._healthy_since = now
        elif now - self._healthy_since >= AUTO_ENGAGE_SETTLE_S:
            ok, _ = self._engage_locked(now)
            if ok:
                self._auto_engage = False

    def _srv_engage(self, request, response):
        with self._lock:
            response.success, response.message = self._engage_locked(self._now())
        if response.success:
            self._auto_engage = False
        else:
            self.get_logger().warning(f"engage refused: {response.message}")
        self._check_state()
        return response

    def _srv_disengage(self, request, response):
        with self._lock:
            self.bridge.disengage(Reason.USER)
        self._auto_engage = False
        response.success, response.message = True, "disengaged"
        self._check_state()
        return response

    # -- the 100 Hz send loop ------------------------------------------------------------------
    def _send_loop(self) -> None:
        try:
            if self._sim_time:
                self._loop_ros_time()
            else:
                self._loop_steady()
        except Exception as exc:  # a bug: say so loudly; the car's command timeout takes over
            if self._stop.is_set() or not self.context.ok():
                return                    # shutting down (SIGINT ends the context first)
            self.get_logger().fatal(f"send loop failed, no more command frames: {exc!r}")
            raise

    def _loop_steady(self) -> None:
        period = self._period
        due = time.monotonic() + period
        while not self._stop.is_set():
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
                continue
            self._tick()
            due += period
            behind = time.monotonic() - due
            if behind > period:              # whole periods missed: skip them, keep the phase
                missed = int(behind // period) + 1
                due += missed * period
                with self._lock:
                    self._missed_ticks += missed

    def _loop_ros_time(self) -> None:
        woken = self._sim_clock.tick
        slots = SlotPacer(self._period)
        while not self._stop.is_set():
            woken.clear()
            now = self._now()
            if slots.due is None and now > 0.0 and not self.link.up:
                # the first tick waits for the bus: on simulated time a slot is ticked once,
                # and mock_vehicle's lockstep waits for the frame of the slot, so a first
                # frame dropped by a bus still opening would never be sent again
                woken.wait(0.05)
                continue
            missed, late = slots.missed, slots.late
            due = slots.next_slot(now)
            if due is None:                  # no /clock yet, or the slot is not due
                woken.wait(0.05)
                continue
            if (slots.missed, slots.late) != (missed, late):
                with self._lock:
                    self._missed_ticks += slots.missed - missed
                    self._late_ticks += slots.late - late
            # Each 10 ms slot of simulated time gets its tick, at the slot's time, even when
            # /clock jumped over it (a /clock message taken late or dropped): the frames are
            # due by simulated time and the receiver checks them on it.
            self._await_reader(due)
            self._await_command(due)
            self._tick(due)
            slots.done()

    def _await_reader(self, due: float) -> None:
        """Under sim time: before the tick of slot ``due``, give the reader thread up to
        READER_WAIT_S (wall clock) to take the every-slot feedback of the slot before, if it
        came in the slot before that. The simulation sent those frames before this /clock;
        a reader thread that the process starves of CPU (measured with the load at 4x the
        cores) has them only in the socket, and the tick would judge them missing: a
        feedback timeout that is the host's, not the car's. Frames that do not come are
        still judged missing, READER_WAIT_S later. (50 ms was not enough with two drives
        side by side on the 2 cores: the bench's runs disengaged for a feedback timeout.)"""
        want = due - self._period - SIM_TIME_EPS
        checkers = self.bridge.rx.monitor.checkers

        def behind() -> bool:
            return any(k in checkers and checkers[k].last_accepted is not None
                       and want - self._period <= checkers[k].last_accepted < want
                       for k in self._per_slot)
        self._await_news(behind, READER_WAIT_S)

    def _await_command(self, due: float) -> None:
        """Under sim time, engaged: before the tick of slot ``due``, give the executor up to
        COMMAND_WAIT_S (wall clock) to take a newer command when the newest it took arrived
        half the command timeout or more before ``due``. In lockstep the controller has
        sent a command within its period (20 ms) of every instant before the instant moves
        on (mock_vehicle waits for it), but this node's executor takes it in its own time:
        measured on a loaded host, it fell 100 ms of simulated time behind this thread (10
        lockstep slots) and the bridge stopped for a stale command that had been sent. A
        controller that is really gone still makes the command stale, COMMAND_WAIT_S per
        slot later."""
        limit = 0.5 * self.bridge.safety.cfg.command_timeout_s
        self._await_news(lambda: self.bridge.safety.state is SafetyState.ENGAGED
                         and due - self._cmd_time >= limit, COMMAND_WAIT_S)
        # The command of this very instant, when the controller's stamps say one is due now
        # (its period after the last): without this the frame of the slot carried that
        # command or the one before, as the processes happened to run, and the same drive
        # gave jerk compliance 0.3 points apart. No deadlock: the controller's step needs
        # only this /clock, and mock_vehicle waits for that command as well.
        period = self._cmd_period
        if period == period and 0.0 < period <= limit:
            self._await_news(lambda: self.bridge.safety.state is SafetyState.ENGAGED
                             and self._cmd_stamp + period <= due + 0.25 * self._period
                             and due - self._cmd_stamp < limit, COMMAND_WAIT_S)

    def _await_news(self, waiting, timeout: float) -> None:
        """Wait (wall clock, at most timeout) while waiting() holds, evaluated under the lock
        and again whenever a frame or a command has been taken (lockstep.wait_while)."""
        wait_while(self._news, waiting, timeout, self._stop)

    def _tick(self, now: float | None = None) -> None:
        if now is None:
            now = self._now()
        with self._lock:
            if self._auto_engage and self.bridge.safety.state is not SafetyState.ENGAGED:
                self._auto_engage_step(now)
            # engaged as the tick begins: the state its command is judged in (the tick whose
            # stale command stops the car is an engaged tick, with that command's age)
            engaged = self.bridge.safety.state is SafetyState.ENGAGED
            step = self.bridge.step(now)
            arrival, self._cmd_arrival = self._cmd_arrival, None
            t = now if self._sim_time else time.monotonic()
            age = now - self._cmd_time
            interval = math.nan
            if self._last_send is not None:
                interval = t - self._last_send
                self._intervals.append(interval)
                if interval > 1.5 * self._period:
                    self._late_ticks += 1
                if abs(interval - self._period) > self._max_jitter:
                    self._max_jitter = abs(interval - self._period)
            self._last_send = t
            self._ticks += 1
            rx = self.bridge.rx
            imu, sas = rx.imu(), rx.get(Kind.STEERING_ANGLE)
            wheels, mdps = rx.get(Kind.WHEEL_SPEEDS), rx.get(Kind.MDPS)
            pedals = rx.get(Kind.THROTTLE_STATUS), rx.get(Kind.BRAKE_STATUS)
            # the stamps with the records, under the lock: the reader thread may accept
            # a newer frame before they are published
            checkers = {k: c.last_accepted for k, c in rx.monitor.checkers.items()}
        if self._sim_time:
            # on simulated time the command frame is this slot's "done" for mock_vehicle's
            # lockstep: the feedback goes out before it (else it lags the pose by the time
            # this process takes to publish, in simulated time)
            self._publish_feedback(imu, sas, wheels, mdps, pedals, checkers)
        self.link.send(step.frames)
        if self._tap is not None:
            for frame in step.frames:
                self._tap.record_frame("tx", frame, now)
        if arrival is not None:
            latency = self._tick_time() - arrival
            with self._lock:
                self._latencies.append(latency)
        if not self._sim_time:
            self._publish_feedback(imu, sas, wheels, mdps, pedals, checkers)
        if self._record is not None:
            # (the age the safety layer judges: the command's arrival to this tick)
            self._record.write(f"{now:.6f},{age * 1e3:.3f},{interval * 1e3:.3f},"
                               f"{int(engaged)}\n")
        safety = self.bridge.safety
        if (safety.state, safety.reason) != self._state or self.link.state != self._bus_state:
            self._state_changed.trigger()       # _check_state, in the executor

    def _stamp(self, checkers, kind: Kind):
        t = checkers.get(kind)
        return time_msg(t) if t is not None else self.get_clock().now().to_msg()

    def _fresh(self, kind: Kind, record, pub) -> bool:
        """A record not published yet, and someone to publish it to (building messages for
        nobody costs the 100 Hz loop time; with mcap_file the recording is someone)."""
        if record is None or self._published.get(kind) is record:
            return False
        self._published[kind] = record
        return wanted(pub, self._tap)

    def _publish_feedback(self, imu, sas, wheels, mdps, pedals, checkers) -> None:
        if self._fresh(Kind.IMU, imu, self._pub_imu):
            self._pub_imu.publish(imu_msg(imu, self._stamp(checkers, Kind.IMU), self._frame,
                                          *self._imu_std))
        if self._fresh(Kind.STEERING_ANGLE, sas, self._pub_steer):
            self._pub_steer.publish(steering_msg(sas, mdps,
                                                 self._stamp(checkers, Kind.STEERING_ANGLE)))
        if self._fresh(Kind.WHEEL_SPEEDS, wheels, self._pub_twist):
            yaw_rate = imu.yaw_rate if imu is not None else 0.0
            self._pub_twist.publish(twist_msg(wheels.mean, yaw_rate,
                                              self._stamp(checkers, Kind.WHEEL_SPEEDS),
                                              self._frame))
        # /vehicle/pedals: both positions, on each new THROTTLE_STATUS or BRAKE_STATUS (once
        # both have come), stamped with the newer one's acceptance
        throttle, brake = pedals
        new = [k for k, r in ((Kind.THROTTLE_STATUS, throttle), (Kind.BRAKE_STATUS, brake))
               if r is not None and self._published.get(k) is not r]
        if new:
            self._published[Kind.THROTTLE_STATUS] = throttle
            self._published[Kind.BRAKE_STATUS] = brake
            if (throttle is not None and brake is not None
                    and wanted(self._pub_pedals, self._tap)):
                stamp = max((self._stamp(checkers, k) for k in new),
                            key=lambda s: (s.sec, s.nanosec))
                self._pub_pedals.publish(pedals_msg(throttle.throttle, brake.brake, stamp))

    def _check_state(self) -> None:
        """Log and report at once when the safety state or the bus state changes."""
        with self._state_lock:
            safety = self.bridge.safety
            state = (safety.state, safety.reason)
            bus = self.link.state
            with self._lock:
                invalid = self.bridge.rx.invalid()
            if bus == "down" and self._bus_state == "starting" and not self.link.last_error:
                bus = "starting"                 # still opening: nothing to report yet
            if state == self._state and bus == self._bus_state and invalid == self._invalid:
                return
            old_state, old_bus, old_invalid = self._state, self._bus_state, self._invalid
            self._state, self._bus_state, self._invalid = state, bus, invalid
        for kind, why in invalid.items():
            if kind not in old_invalid:
                self.get_logger().error(f"feedback {kind} ({self.bridge.codec.message_name(kind)}) "
                                        f"invalid: {why}; its values are not used until "
                                        f"{self.bridge.codec.config.integrity.clean_s:g} s "
                                        f"without a failed check")
        for kind in old_invalid:
            if kind not in invalid:
                self.get_logger().info(f"feedback {kind} trusted again after a clean window")
        if state != old_state:
            st, reason = state
            log = self.get_logger()
            if st is SafetyState.ENGAGED:
                log.info("engaged")
            elif st is SafetyState.STOPPING:
                log.warning(f"controlled stop: {reason} (MDPS released, decelerating within "
                            f"the OPM)")
            elif reason in (Reason.USER, Reason.NONE):
                log.info(f"disengaged ({reason})")
            else:
                log.error(f"disengaged: {reason} ({EXPLAIN.get(reason, '')}{self._rx_detail()})")
        if bus != old_bus:
            if bus == "up":
                self.get_logger().info(f"bus {self.link.config.describe()} up")
            else:
                self.get_logger().error(f"bus {self.link.config.describe()} down: "
                                        f"{self.link.last_error}; reconnecting")
        self._publish_diagnostics()

    def _rx_detail(self) -> str:
        """Which feedback is stale or bad, for the log line of a disengagement."""
        with self._lock:
            now = self._now()
            checkers = self.bridge.rx.monitor.checkers
            stale = [f"{k} {c.age(now) * 1e3:.0f} ms" for k, c in checkers.items()
                     if c.timed_out(now)]
            bad = [f"{k} {c.bad_run} bad" for k, c in checkers.items() if c.bad_run]
            invalid = self.bridge.rx.invalid()
        parts = ([f"stale: {', '.join(stale)}"] if stale else []) + bad
        if invalid:
            parts.append(f"invalid: {_describe_invalid(invalid)}")
        return f"; {'; '.join(parts)}" if parts else ""

    # -- diagnostics ----------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            safety = self.bridge.safety
            st, reason = safety.state, safety.reason
            now = self._now()
            stats = self.bridge.stats(now)
            invalid = self.bridge.rx.invalid()
            stale = self.bridge.rx.monitor.timed_out(now)
            intervals, latencies = list(self._intervals), list(self._latencies)
            opm = safety.opm
            pending = safety.opm_pending
            max_jitter = self._max_jitter
            misc = dict(opm_pending="" if pending is None else
                        ",".join(f"{v:g}" for v in pending.as_tuple()),
                        commands=self._commands, bad_commands=self._bad_commands,
                        last_bad_command=self._last_bad_command, opm_source=self._opm_source,
                        opm_refused=self._opm_refused, last_refusal=self._last_refusal,
                        ticks=self._ticks, late_ticks=self._late_ticks,
                        missed_ticks=self._missed_ticks)
        # the statistics outside the lock: the send loop must not wait for them
        jitter = percentiles([abs(i - self._period) * 1e3 for i in intervals])
        period = percentiles([i * 1e3 for i in intervals], qs=(50,))
        latency = percentiles([x * 1e3 for x in latencies])
        name = self.get_name()
        s_safety = DiagnosticStatus(name=f"{name}: safety", hardware_id="opm_control")
        if st is SafetyState.ENGAGED:
            s_safety.level, s_safety.message = DiagnosticStatus.OK, "engaged"
        elif st is SafetyState.STOPPING:
            s_safety.level, s_safety.message = DiagnosticStatus.WARN, f"stopping: {reason}"
        elif reason in (Reason.NONE, Reason.USER):
            s_safety.level, s_safety.message = DiagnosticStatus.OK, f"disengaged: {reason}"
        else:
            s_safety.level = (DiagnosticStatus.WARN if reason in DRIVER_REASONS
                              else DiagnosticStatus.ERROR)
            s_safety.message = f"disengaged: {reason}"
        kv = {"state": str(st), "reason": str(reason), **{f: f"{v:g}" for f, v in
                                                          opm.as_dict().items()}}
        kv.update({k: str(v) for k, v in misc.items()})
        kv.update({k: str(v) for k, v in stats["safety"].items()})

        link = self.link.stats()
        s_bus = DiagnosticStatus(name=f"{name}: bus", hardware_id=str(link["bus"]))
        s_bus.level = DiagnosticStatus.OK if link["state"] == "up" else DiagnosticStatus.ERROR
        s_bus.message = ("up" if link["state"] == "up"
                         else f"down: {link['last_error']}")

        s_rx = DiagnosticStatus(name=f"{name}: rx", hardware_id="opm_control")
        parts = []
        if invalid:      # ERROR: a message's frames fail their checks beyond a healthy bus's
            parts.append(f"invalid: {_describe_invalid(invalid)}")
        if stale:
            parts.append(f"stale: {', '.join(str(k) for k in stale)}")
        s_rx.level = (DiagnosticStatus.ERROR if invalid else
                      DiagnosticStatus.WARN if stale else DiagnosticStatus.OK)
        s_rx.message = "; ".join(parts) if parts else "ok"
        rx_kv = {"unknown": str(stats["rx"].get("unknown", {}).get("frames", 0)),
                 "stale": ",".join(str(k) for k in stale),
                 "invalid": ",".join(str(k) for k in invalid)}
        for kind, counts in stats["rx"].items():
            if kind == "unknown":
                continue
            rx_kv.update({f"{kind}.{k}": str(v) for k, v in counts.items()})
        for kind, counts in stats["integrity"].items():
            rx_kv.update({f"{kind}.{k}": str(v) for k, v in counts.items()})

        s_tx = DiagnosticStatus(name=f"{name}: tx", hardware_id="opm_control")
        s_tx.level = DiagnosticStatus.OK
        s_tx.message = (f"jitter p99 {jitter['p99']:.2f} ms, command->frame p99 "
                        f"{latency['p99']:.2f} ms")
        tx_kv = {f"sent.{k}": str(v) for k, v in stats["tx"].items()}
        tx_kv.update({f"jitter_{k}_ms": f"{v:.3f}" for k, v in jitter.items()})
        tx_kv["period_p50_ms"] = f"{period['p50']:.3f}"
        tx_kv["jitter_max_since_start_ms"] = f"{max_jitter * 1e3:.3f}"
        tx_kv.update({f"latency_{k}_ms": f"{v:.3f}" for k, v in latency.items()})
        tx_kv["clock"] = "ros (sim)" if self._sim_time else "steady"

        s_safety.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        s_bus.values = [KeyValue(key=k, value=str(v)) for k, v in link.items()]
        s_rx.values = [KeyValue(key=k, value=v) for k, v in rx_kv.items()]
        s_tx.values = [KeyValue(key=k, value=v) for k, v in tx_kv.items()]
        msg = DiagnosticArray(status=[s_safety, s_bus, s_rx, s_tx])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def close(self) -> None:
        arm_shutdown_guard()
        self._stop.set()
        if self._sender.is_alive():
            self._sender.join(timeout=1.0)
        self.link.close()
        if self._record is not None:
            self._record.close()
        if self._sim_clock is not None:
            self._sim_clock.close()


def _describe_invalid(invalid) -> str:
    """'wheel_speeds (checksum 2 in 0.5 s), imu (...)' for /diagnostics and the log."""
    return ", ".join(f"{k} ({why})" for k, why in invalid.items())


def arm_shutdown_guard(seconds: int = 5) -> None:
    """End the process if tearing down DDS hangs (Fast DDS 2.14 can deadlock destroying a
    participant while a peer's endpoints are being removed, spinning with the GIL held):
    SIGALRM's default action ends it even then."""
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(seconds)


def main(args: list[str] | None = None) -> int:
    sys.setswitchinterval(0.001)   # a thread waiting for the GIL gets it within 1 ms
    return run(CanBridgeNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
