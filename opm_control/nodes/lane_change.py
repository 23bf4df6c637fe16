"""Node `lane_change`: the reference path, and lane changes on request (docs/nodes.md#lane_change;
core: opm_control/planning/lane_change.py, method in docs/lane_change.md).

At start it loads the route and publishes it, latched, on /planning/reference_path. On
~/change_left or ~/change_right (std_srvs/Trigger) it decides from the car's pose and speed
(/localization/odometry) and the active OPM (/opm/active) whether one lane over is possible
now; if so it publishes the new reference path (from just behind the car: the present lane, the
manoeuvre, the new lane to the route's end) and answers with the manoeuvre's length and span,
otherwise it answers success=false with the reason. The planner plans on the new path from the
car's state, the controller follows.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import replace
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import MultiDOFJointTrajectory

from .. import topics
from ..opm import OPM
from ..paths import config_path
from ..planning.errors import PlanningError
from ..planning.lane_change import (CarState, LaneChangeConfig,
                                    LaneChangeRefused, LaneState, lane_path, locate,
                                    plan_lane_change)
from ..planning.route import Route
from ..ros.convert import odometry_from_msg, opm_from_msg, xy_to_path
from ..ros.mcap_tap import MCAP_FILE_DESCRIPTION, open_tap
from ..ros.params import declare as declare_from_config
from ..ros.params import COMMON_RANGES
from ..ros.qos import LATCHED, subscribe_sensor
from ..ros.runner import run

#: Parameters that are fields of LaneChangeConfig (the rest are the node's own).
CONFIG_FIELDS = ("lane_width", "lanes", "route_lane", "min_speed", "margin", "lead_time_s",
                 "min_lead_m", "behind_m", "min_length", "max_length", "stop_margin_m",
                 "spacing", "pose_timeout_s", "max_offset_error", "max_heading_error")
#: A car farther than this (m) from the route near the last position is looked for on the
#: whole route.
RELOCATE_M = 10.0
#: The lead of a manoeuvre is at least LATENCY_FACTOR times the longest time the planner took,
#: over the last LATENCY_CHANGES lane changes, from the new path's publication to the first
#: trajectory after it (node clock), at most LEAD_CAP_S unless lead_time_s is longer: the
#: trajectory on the new path must reach the controller before the car reaches the manoeuvre.
LATENCY_FACTOR = 1.5
LATENCY_CHANGES = 5
LEAD_CAP_S = 8.0

DESCRIPTIONS = {
    "sensor_reliability": "QoS reliability of the sensor subscriptions (odometry): "
                          "best_effort (matches best-effort and reliable publishers) or "
                          "reliable",
    "route_file": "route CSV (x,y[,speed_limit]); relative names are under config/routes/; "
                  "open routes only",
    "frame_id": "frame of the route and the published path",
    "lane_width": "centre-to-centre width of the lanes, m",
    "lanes": "number of lanes",
    "route_lane": "the lane the route runs in (0 = rightmost)",
    "min_speed": "slower than this (m/s), a lane change is refused",
    "margin": "share of the OPM's |a_y| and |j_y| the manoeuvre leaves free, [0, 1)",
    "lead_time_s": "the manoeuvre begins max(min_lead_m, lead_time_s * v) ahead of the car, "
                   "s (lengthened to 1.5 x the planner's slowest recent answer, at most 8 s)",
    "min_lead_m": "the manoeuvre begins at least this far ahead of the car, m",
    "behind_m": "the new path begins this far behind the car, m",
    "min_length": "shortest manoeuvre, m",
    "max_length": "longest manoeuvre, m",
    "stop_margin_m": "room kept after the manoeuvre and the stopping distance, m",
    "spacing": "sample spacing of the published path, m",
    "pose_timeout_s": "an older pose is stale (requests refused), s",
    "max_offset_error": "the car must be this close to its lane's centre line to begin, m",
    "max_heading_error": "the car's heading must be this close to its lane's to begin, rad",
    "diagnostics_period": "seconds between /diagnostics messages",
    "mcap_file": MCAP_FILE_DESCRIPTION,
}
#: Inclusive ranges of the numeric parameters (ros/params.py descriptor(); docs/nodes.md).
RANGES = {
    "lane_width": (2.0, 6.0), "lanes": (1, 10), "route_lane": (0, 9), "min_speed": (0.0, 40.0),
    "margin": (0.0, 0.9), "lead_time_s": (0.0, 30.0), "min_lead_m": (0.0, 500.0),
    "behind_m": (0.0, 100.0), "min_length": (1.0, 1000.0), "max_length": (1.0, 5000.0),
    "stop_margin_m": (0.0, 100.0), "spacing": (0.1, 5.0), "pose_timeout_s": (0.01, 10.0),
    "max_offset_error": (0.0, 5.0), "max_heading_error": (0.0, 1.57),
    **COMMON_RANGES,
}


class LaneChangeNode(Node):
    def __init__(self) -> None:
        super().__init__(topics.LANE_CHANGE_NODE)
        p = declare_from_config(self, DESCRIPTIONS, section=topics.LANE_CHANGE_NODE,
                                ranges=RANGES)
        values = {k: p[k] for k in CONFIG_FIELDS}
        for k in ("lanes", "route_lane"):
            values[k] = int(values[k])
        for k in set(CONFIG_FIELDS) - {"lanes", "route_lane"}:
            values[k] = float(values[k])
        self._cfg = LaneChangeConfig(**values)     # PlanningError (reason config) if bad
        self._frame = str(p["frame_id"])
        if not p["route_file"]:
            raise ValueError("route_file: needed (the lanes follow the route)")
        path = Path(p["route_file"])
        if not path.is_absolute():
            path = config_path("routes") / path
        self._route = Route.from_csv(path, closed=False)
        self._lanes = LaneState.initial(self._cfg)
        self._opm: OPM | None = None
        self._odom: tuple[int, float, float, float, float] | None = None  # ns, x, y, yaw, v
        self._hint: float | None = None
        self._stats = {"accepted": 0, "refused": 0, "last_refusal": "", "last_change": "",
                       "last_cpu_ms": float("nan"), "bad_opm": 0, "late_plans": 0,
                       "plan_latency_s": float("nan"), "lead_time_s": self._cfg.lead_time_s}
        # (publication time ns, manoeuvre start s) of the last lane change until the planner's
        # trajectory after it arrives; the latencies of the last ones, s
        self._awaiting: tuple[int, float] | None = None
        self._latencies: deque[float] = deque(maxlen=LATENCY_CHANGES)

        self._pub_path = self.create_publisher(PathMsg, topics.REFERENCE_PATH, LATCHED)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        open_tap(str(p["mcap_file"]), self)   # (every publisher above)
        self.create_subscription(Float64MultiArray, topics.OPM_ACTIVE, self._on_opm, LATCHED)
        subscribe_sensor(self, Odometry, topics.ODOMETRY, self._on_odom,
                         p["sensor_reliability"])
        self.create_subscription(MultiDOFJointTrajectory, topics.TRAJECTORY, self._on_traj,
                                 LATCHED)
        self.create_service(Trigger, topics.CHANGE_LEFT,
                            lambda req, res: self._on_request("left", res))
        self.create_service(Trigger, topics.CHANGE_RIGHT,
                            lambda req, res: self._on_request("right", res))
        self.create_timer(float(p["diagnostics_period"]), self._publish_diagnostics)

        first = lane_path(self._route, self._lanes, 0.0, self._cfg.spacing)
        self._publish_path(first)
        self.get_logger().info(
            f"route {path}: {self._route.length:.0f} m, lane {self._lanes.lane} of "
            f"{self._cfg.lanes} ({self._cfg.lane_width:g} m wide); published it on "
            f"{topics.REFERENCE_PATH}")

    # -- inputs -------------------------------------------------------------------------------
    def _on_opm(self, msg: Float64MultiArray) -> None:
        try:
            self._opm = opm_from_msg(msg)
        except ValueError as exc:
            self._stats["bad_opm"] += 1
            self.get_logger().error(f"ignored an invalid OPM message: {exc}")

    def _on_odom(self, msg: Odometry) -> None:
        _, x, y, yaw, vx, vy, _ = odometry_from_msg(msg)
        stamp = Time.from_msg(msg.header.stamp).nanoseconds \
            or self.get_clock().now().nanoseconds
        self._odom = (stamp, x, y, yaw, math.hypot(vx, vy))

    def _on_traj(self, msg: MultiDOFJointTrajectory) -> None:
        """The planner's first trajectory after a lane change: how long it took, and whether
        the car had reached the manoeuvre by then (the reference then steps laterally)."""
        if self._awaiting is None:
            return
        t_pub, s_start = self._awaiting
        self._awaiting = None
        latency = (self.get_clock().now().nanoseconds - t_pub) * 1e-9
        self._latencies.append(latency)
        self._stats["plan_latency_s"] = latency
        car = self._car()
        if car is not None and car.s > s_start:
            self._stats["late_plans"] += 1
            self.get_logger().warning(
                f"the planner's trajectory on the new path came {latency:.2f} s after it, "
                f"with the car {car.s - s_start:.1f} m into the manoeuvre (lead too short)")

    def _car(self) -> CarState | None:
        """The car on the route from the newest odometry (its age by the node's clock)."""
        if self._odom is None:
            return None
        stamp, x, y, yaw, v = self._odom
        age = max(0.0, (self.get_clock().now().nanoseconds - stamp) * 1e-9)
        car = locate(self._route, x, y, yaw, v, age, hint_s=self._hint)
        if self._hint is not None and abs(car.offset) > RELOCATE_M:
            car = locate(self._route, x, y, yaw, v, age)
        self._hint = car.s
        return car

    # -- requests -----------------------------------------------------------------------------
    def _refuse(self, res: Trigger.Response, message: str) -> Trigger.Response:
        res.success = False
        res.message = message
        self._stats["refused"] += 1
        self._stats["last_refusal"] = message
        self._publish_diagnostics()
        return res

    def _on_request(self, direction: str, res: Trigger.Response) -> Trigger.Response:
        car = self._car()
        lead = max(self._cfg.lead_time_s,
                   min(LATENCY_FACTOR * max(self._latencies, default=0.0), LEAD_CAP_S))
        self._stats["lead_time_s"] = lead
        try:
            change = plan_lane_change(self._route, self._lanes, car, direction, self._opm,
                                      replace(self._cfg, lead_time_s=lead))
        except LaneChangeRefused as exc:
            self.get_logger().warning(f"refused a lane change {direction}: {exc.reason}: {exc}")
            return self._refuse(res, f"{exc.reason}: {exc}")
        except PlanningError as exc:     # not expected: a bug or a route it cannot handle
            self.get_logger().error(f"lane change {direction} failed: {exc}")
            return self._refuse(res, f"error: {exc}")
        self._lanes = change.lanes
        self._publish_path(change.path)
        self._awaiting = (self.get_clock().now().nanoseconds, change.manoeuvre.s_start)
        res.success = True
        res.message = change.describe()
        self._stats["accepted"] += 1
        self._stats["last_change"] = res.message
        self._stats["last_cpu_ms"] = change.cpu_s * 1e3
        self.get_logger().info(f"{res.message}; path generated in {change.cpu_s * 1e3:.1f} ms "
                               f"of CPU, published ({len(change.path.x)} poses)")
        self._publish_diagnostics()
        return res

    def _publish_path(self, path) -> None:
        stamp = self.get_clock().now().to_msg()
        self._pub_path.publish(xy_to_path(path.x, path.y, path.heading, stamp, self._frame))

    # -- diagnostics ----------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        car = self._car()
        status = DiagnosticStatus(name=f"{self.get_name()}: lanes", hardware_id="opm_control")
        busy = self._lanes.in_progress(car.s) if car is not None else None
        if self._opm is None or car is None:
            status.level = DiagnosticStatus.WARN
            status.message = "waiting for " + " and ".join(
                w for w, missing in (("the OPM", self._opm is None), ("a pose", car is None))
                if missing)
        elif car.age_s > self._cfg.pose_timeout_s:
            status.level = DiagnosticStatus.WARN
            status.message = "pose stale"
        else:
            status.level = DiagnosticStatus.OK
            status.message = (f"changing to lane {self._lanes.lane}" if busy is not None
                              else f"in lane {self._lanes.lane}")
        kv = {"lane": self._lanes.lane, "lanes": self._cfg.lanes,
              "route_lane": self._cfg.route_lane, "lane_width": f"{self._cfg.lane_width:g}",
              "route_length_m": f"{self._route.length:.1f}",
              "changing": busy is not None,
              "accepted": self._stats["accepted"], "refused": self._stats["refused"],
              "last_refusal": self._stats["last_refusal"],
              "last_change": self._stats["last_change"],
              "last_cpu_ms": f"{self._stats['last_cpu_ms']:.2f}",
              "invalid_opm_messages": self._stats["bad_opm"],
              "lead_time_s": f"{self._stats['lead_time_s']:.2f}",
              "plan_latency_s": f"{self._stats['plan_latency_s']:.3f}",
              "late_plans": self._stats["late_plans"]}
        if car is not None:
            kv.update(car_s=f"{car.s:.1f}", car_offset_m=f"{car.offset:+.3f}",
                      pose_age_s=f"{car.age_s:.3f}")
        if busy is not None:
            kv.update(manoeuvre_start_s=f"{busy.s_start:.1f}",
                      manoeuvre_end_s=f"{busy.s_end:.1f}")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in kv.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)


def main(args: list[str] | None = None) -> int:
    return run(LaneChangeNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
