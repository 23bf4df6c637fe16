"""Node `controller`: the integrated lateral and longitudinal controller with its state
estimator (docs/nodes.md#controller; core: opm_control/control/, docs/controller.md).

Every 1/rate_hz s it estimates the vehicle state from the latest CAN feedback and pose, steps
the controller along the planned trajectory and publishes /control/command. Without a valid
trajectory and OPM it holds the brake; on stale inputs or the end of the trajectory it brings
the car to a stop within the OPM's deceleration and jerk, and says why on /diagnostics.

The trajectory is taken by a helper node spun in a thread of its own (_TrajectoryTaker): a
plan of the 1.3 km urban block is 1300 points, and rclpy's conversion of the message into
Python objects (about 0.1 ms a point) plus the Reference built from it held the executor, and
with it the 50 Hz step, for 150-400 ms: longer than the bridge's command timeout (100 ms), a
controlled stop as the first plan came. In the helper's thread it only shares the interpreter
with the step (switch interval 1 ms), and the step takes the new Reference at its start.
"""
from __future__ import annotations

import gc
import sys
import threading
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped, TwistStamped
from nav_msgs.msg import Odometry
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import MultiDOFJointTrajectory

from .. import topics
from ..control.config import ControllerConfig
from ..control.controller import Controller, Mode
from ..control.estimator import StateEstimator
from ..control.inbox import ReorderBuffer
from ..control.reference import Reference
from ..ros.convert import (command_to_msg, estimate_accel_msg, estimate_jerk_msg,
                           estimate_odometry_msg,
                           imu_from_msg, odometry_from_msg, opm_from_msg, pedals_from_msg,
                           steering_from_msg, time_msg, trajectory_arrays,
                           twist_from_msg)
from ..ros.mcap_tap import MCAP_FILE_DESCRIPTION, open_tap, wanted
from ..ros.params import declare as declare_from_config
from ..ros.params import COMMON_RANGES
from ..ros.qos import LATCHED, STREAM, sensor_qos, subscribe_sensor
from ..ros.runner import open_record, run
from ..vehicle.params import VehicleParams

DESCRIPTIONS = {
    "sensor_reliability": "QoS reliability of the sensor subscriptions (pose, IMU, twist, "
                          "steering, pedals): best_effort (matches best-effort and reliable "
                          "publishers) or reliable",
    "controller_config": "controller and estimator YAML; empty: config/controller.yaml",
    "vehicle_config": "vehicle YAML (the model the controller inverts); empty: "
                      "config/vehicle.yaml",
    "base_frame": "frame of the estimates",
    "world_frame": "frame of the estimated pose (the localisation's)",
    "reorder_window_s": "s the measurements are held to reach the estimator in stamp order",
    "use_pedal_feedback": "feed the actual pedal positions of /vehicle/pedals to the estimator "
                          "and the longitudinal law",
    "record_file": "CSV of the estimates at every step (t, a_x, a_y, j_x, j_y, step_us: the "
                   "step's compute time); empty: none",
    "diagnostics_period": "seconds between /diagnostics messages",
    "mcap_file": MCAP_FILE_DESCRIPTION,
}
#: Inclusive ranges of the numeric parameters (ros/params.py descriptor(); docs/nodes.md).
RANGES = {
    "reorder_window_s": (0.0, 0.5),
    **COMMON_RANGES,
}

#: Stops for inputs that timed out (Controller.stale_reason).
STALE_STOPS = ("pose_stale", "speed_stale", "imu_stale")
#: s after a new trajectory during which a car at rest after such a stop drives again as soon
#: as its inputs are fresh (the trajectory's own arrival can hold the loop up 50-100 ms).
RESUME_WINDOW_S = 2.0


class ControllerNode(Node):
    def __init__(self) -> None:
        super().__init__("controller")
        cfg = declare_from_config(self, DESCRIPTIONS, section="controller", ranges=RANGES)
        ctl_cfg = ControllerConfig.load(cfg["controller_config"] or None)
        vp = VehicleParams.load(cfg["vehicle_config"] or None)
        self._ctl = Controller(ctl_cfg, vp)
        self._est = StateEstimator(vp, ctl_cfg.estimator)
        # the measurements reach the estimator in stamp order (control/inbox.py)
        self._inbox = ReorderBuffer(float(cfg["reorder_window_s"]))
        self._frame = cfg["base_frame"]
        self._step_us: deque[float] = deque(maxlen=1000)
        self._trajectories = 0
        self._last_error = ""
        self._last_out = None
        self._resume_until: float | None = None
        self._pedals = 0              # /vehicle/pedals messages taken
        self._bad_pedals = 0          # and refused as malformed
        self._record = open_record(cfg["record_file"], "t,a_x,a_y,j_x,j_y,step_us")
        self._period_s: deque[float] = deque(maxlen=1000)   # s between step starts
        self._last_step: float | None = None                 # time.monotonic() of the last
        self._traj_lock = threading.Lock()
        self._new_ref: Reference | None = None               # taken, not yet in the core
        # the cyclic GC's pauses (every thread of the process stops): the longest, and the
        # full collections, for /diagnostics
        self._gc = {"start": 0.0, "max_ms": 0.0, "full": 0, "max_gen": -1}
        gc.callbacks.append(self._on_gc)

        self._pub_cmd = self.create_publisher(JointState, topics.CONTROL_COMMAND, STREAM)
        self._pub_acc = self.create_publisher(AccelStamped, topics.ESTIMATED_ACCEL, STREAM)
        self._pub_jerk = self.create_publisher(AccelStamped, topics.ESTIMATED_JERK, STREAM)
        self._pub_odom = self.create_publisher(Odometry, topics.ESTIMATED_ODOMETRY, STREAM)
        self._world = cfg["world_frame"]
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        self._tap = open_tap(str(cfg["mcap_file"]), self)   # (every publisher above)
        self._taker = _TrajectoryTaker(self, self._on_traj)
        self.create_subscription(Float64MultiArray, topics.OPM_ACTIVE, self._on_opm, LATCHED)
        rel = cfg["sensor_reliability"]
        sensor_qos(rel)                       # ValueError at start-up for a wrong name
        subscribe_sensor(self, Odometry, topics.ODOMETRY, self._on_odom, rel)
        subscribe_sensor(self, Imu, topics.VEHICLE_IMU, self._on_imu, rel)
        subscribe_sensor(self, TwistStamped, topics.VEHICLE_TWIST, self._on_twist, rel)
        subscribe_sensor(self, JointState, topics.VEHICLE_STEERING, self._on_steering, rel)
        if cfg["use_pedal_feedback"]:
            subscribe_sensor(self, JointState, topics.VEHICLE_PEDALS, self._on_pedals, rel)
        self.create_timer(1.0 / ctl_cfg.rate_hz, self._step)
        self.create_timer(float(cfg["diagnostics_period"]), self._publish_diagnostics)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _stamp(self, t: float) -> float:
        return t if t > 0.0 else self._now()

    # -- inputs ---------------------------------------------------------------------------------
    def _on_traj(self, msg: MultiDOFJointTrajectory) -> None:     # _TrajectoryTaker thread
        try:
            ref = Reference.from_arrays(**trajectory_arrays(msg),
                                        speed_scale=self._ctl.cfg.speed_scale)
        except ValueError as exc:
            self._last_error = f"ignored trajectory: {exc}"
            self.get_logger().error(self._last_error)
            return
        with self._traj_lock:
            self._new_ref = ref

    def _on_gc(self, phase: str, info: dict) -> None:
        g = self._gc
        if phase == "start":
            g["start"] = time.perf_counter()
            return
        ms = (time.perf_counter() - g["start"]) * 1e3
        if info.get("generation") == 2:
            g["full"] += 1
        if ms > g["max_ms"]:
            g["max_ms"], g["max_gen"] = ms, info.get("generation", -1)

    def _take_reference(self, t: float) -> None:
        """A trajectory taken since the last step goes into the core (the step's thread)."""
        with self._traj_lock:
            ref, self._new_ref = self._new_ref, None
        if ref is not None:
            self._ctl.set_reference(ref)
            self._trajectories += 1
            self._resume_until = t + RESUME_WINDOW_S

    def _on_opm(self, msg: Float64MultiArray) -> None:
        try:
            self._ctl.set_opm(opm_from_msg(msg))
        except ValueError as exc:
            self._last_error = f"ignored OPM: {exc}"
            self.get_logger().error(self._last_error)

    def _on_odom(self, msg: Odometry) -> None:
        t, x, y, yaw, vx, vy, yaw_rate = odometry_from_msg(msg)
        self._inbox.push(self._stamp(t), self._est.pose, x, y, yaw, vx, vy, yaw_rate)

    def _on_imu(self, msg: Imu) -> None:
        t, a_x, a_y, yaw_rate = imu_from_msg(msg)
        self._inbox.push(self._stamp(t), self._est.imu, a_x, a_y, yaw_rate)

    def _on_twist(self, msg: TwistStamped) -> None:
        t, v = twist_from_msg(msg)
        self._inbox.push(self._stamp(t), self._est.vehicle_speed, v)

    def _on_steering(self, msg: JointState) -> None:
        try:
            t, angle = steering_from_msg(msg)
        except ValueError as exc:
            self._last_error = str(exc)
            return
        self._inbox.push(self._stamp(t), self._est.steering, angle)

    def _on_pedals(self, msg: JointState) -> None:
        try:
            t, throttle, brake = pedals_from_msg(msg)
        except ValueError as exc:
            self._bad_pedals += 1
            self._last_error = f"ignored pedals: {exc}"
            if self._bad_pedals == 1:
                self.get_logger().error(f"{self._last_error} (further malformed "
                                        f"{topics.VEHICLE_PEDALS} only counted on "
                                        f"{topics.DIAGNOSTICS})")
            return
        self._pedals += 1
        self._inbox.push(self._stamp(t), self._est.pedals, throttle, brake)

    # -- the 50 Hz step -----------------------------------------------------------------------
    def _step(self) -> None:
        t = self._now()
        start = time.perf_counter()
        wall = time.monotonic()
        if self._last_step is not None:
            self._period_s.append(wall - self._last_step)
        self._last_step = wall
        self._take_reference(t)
        self._inbox.release(t)
        est = self._est.estimate(t)
        if self._resume_until is not None:
            # A stop for stale inputs is latched; one at rest (e.g. at start-up, before the
            # first CAN feedback and pose arrived) is left for a new trajectory once the
            # inputs are fresh again (within RESUME_WINDOW_S of it), not never.
            ctl = self._ctl
            if t > self._resume_until or ctl.mode != Mode.STOPPED \
                    or ctl.stop_reason not in STALE_STOPS:
                self._resume_until = None
            elif not ctl.stale_reason(est):
                ctl.resume()
                self._resume_until = None
        out = self._ctl.step(est, t)
        # the controller's model of the pedal positions: the estimator's map aid (and its
        # mass estimate) uses it whenever /vehicle/pedals is off or stale
        self._est.pedals_modelled(t, *self._ctl.pedal_model())
        step_us = (time.perf_counter() - start) * 1e6
        self._step_us.append(step_us)
        self._last_out = out
        if self._record is not None:
            self._record.write(f"{t:.6f},{est.a_x:.6g},{est.a_y:.6g},{est.j_x:.6g},"
                               f"{est.j_y:.6g},{step_us:.0f}\n")
        stamp = time_msg(t)
        self._pub_cmd.publish(command_to_msg(out.steering_angle, out.throttle, out.brake,
                                             out.accel_request, stamp))
        self._pub_acc.publish(estimate_accel_msg(est, stamp, self._frame))
        self._pub_jerk.publish(estimate_jerk_msg(est, stamp, self._frame))
        if wanted(self._pub_odom, self._tap):
            self._pub_odom.publish(estimate_odometry_msg(est, stamp, self._world, self._frame))

    def close(self) -> None:
        self._taker.close()
        if self._record is not None:
            self._record.close()

    def _publish_diagnostics(self) -> None:
        out = self._last_out
        status = DiagnosticStatus(name="controller: tracking", hardware_id="opm_control")
        mode = str(out.mode) if out is not None else "starting"
        if out is not None and out.stop_reason and out.stop_reason != "trajectory_end":
            status.level = DiagnosticStatus.WARN
            status.message = f"{mode}: {out.stop_reason}"
        else:
            status.level = DiagnosticStatus.OK
            status.message = mode + (f": {out.stop_reason}" if out and out.stop_reason else "")
        steps = np.array(self._step_us) if self._step_us else np.zeros(1)
        periods = np.array(self._period_s) * 1e3 if self._period_s else np.zeros(1)
        kv = {"mode": mode, "stop_reason": out.stop_reason if out else "",
              "trajectories": self._trajectories,
              "late_measurements": self._inbox.late, "last_error": self._last_error,
              "pedals": self._pedals, "pedals_malformed": self._bad_pedals,
              "pedal_throttle": _fmt_opt(self._est.throttle),
              "pedal_brake": _fmt_opt(self._est.brake),
              "opm": _fmt_opm(self._ctl.opm),
              "opm_pending": _fmt_opm(self._ctl.opm_pending),
              "step_us_p50": f"{np.percentile(steps, 50):.0f}",
              "step_us_p99": f"{np.percentile(steps, 99):.0f}",
              "period_ms_p99": f"{np.percentile(periods, 99):.1f}",
              "period_ms_max": f"{periods.max():.1f}",
              "gc_pause_ms_max": f"{self._gc['max_ms']:.1f}",
              "gc_pause_max_generation": self._gc["max_gen"],
              "gc_full_collections": self._gc["full"]}
        if out is not None:
            kv.update({k: f"{v:.4f}" for k, v in out.debug.items()
                       if isinstance(v, (int, float))})
        status.values = [KeyValue(key=k, value=str(v)) for k, v in kv.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)


class _TrajectoryTaker:
    """The trajectory subscription of a controller node in a helper node of its own, spun by
    an executor in a thread of its own (module doc): same context (one DDS participant), the
    topic as the controller resolves it (its remappings), no parameter services, no rosout."""

    def __init__(self, owner: Node, callback) -> None:
        self.node = rclpy.create_node(f"{owner.get_name()}_trajectory", context=owner.context,
                                      use_global_arguments=False,   # not the owner's remaps
                                      start_parameter_services=False, enable_rosout=False)
        self.node.create_subscription(MultiDOFJointTrajectory,
                                      owner.resolve_topic_name(topics.TRAJECTORY), callback,
                                      LATCHED)
        self.executor = SingleThreadedExecutor(context=owner.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="trajectory", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:      # shutting down
            pass

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


def _fmt_opt(v: float | None) -> str:
    return "" if v is None else f"{v:.4f}"


def _fmt_opm(opm) -> str:
    """The five values of an OPM (in FIELDS order), or '' for none. While a change of OPM
    takes effect, "opm" is the more lenient of the old and the new (the limits in force) and
    "opm_pending" the new one."""
    return "" if opm is None else ",".join(f"{v:g}" for v in opm.as_tuple())


def main(args: list[str] | None = None) -> int:
    sys.setswitchinterval(0.001)   # the step waits at most 1 ms for the trajectory thread
    return run(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
