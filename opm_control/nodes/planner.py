"""Node `planner`: the minimum-time velocity profile along the route under the active OPM
(docs/nodes.md#planner; core: opm_control/planning/).

It plans when the first OPM arrives, and replans when the passenger changes the OPM or a new
reference path arrives. A replan on the same route starts where the last plan has the car
replan_lookahead_s after the request and is published stitched to the last plan (from just
behind the car to that start: opm_control/planning/stitch.py), so the trajectory the controller
follows stays continuous; otherwise it starts from the vehicle's current state. Solves run in
a worker thread, so the executor keeps serving; a failed solve keeps the last good trajectory
and says why on /diagnostics. The worker builds the NLPs of every size at start-up, before the
first plan (prebuild_nlps), so that no replan waits for a build; /diagnostics says where the
last plan's time from the request to the publication went (latency_*).
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry, Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import MultiDOFJointTrajectory

from .. import topics
from ..opm import OPM
from ..paths import config_path
from ..planning.errors import PlanningError
from ..planning.projection import project
from ..planning.route import Route
from ..planning.stitch import Start, choose_start, stitch, time_at
from ..planning.vehicle_limits import steering_limits
from ..planning.velocity import PlannerConfig, Profile, VelocityPlanner
from ..ros.convert import (opm_from_msg, path_to_xy, profile_to_trajectory,
                           xy_to_path)
from ..ros.mcap_tap import MCAP_FILE_DESCRIPTION, open_tap
from ..ros.params import declare as declare_from_config
from ..ros.params import COMMON_RANGES, defaults, descriptor
from ..ros.qos import LATCHED, subscribe_sensor
from ..ros.runner import run

KMH = 1.0 / 3.6
#: m of the last plan kept behind the car in a stitched trajectory, so that the controller
#: projects the car inside it (not before its first point)
BEHIND_M = 1.0
#: The lookahead of a stitched replan is at least this times the longest request-to-publication
#: time of the last LATENCY_PLANS plans (node clock; a loaded machine, or simulated time
#: running faster than the wall clock, lengthens it; the share of a solve spent building NLPs,
#: once per size, left out), at most LOOKAHEAD_CAP_S unless replan_lookahead_s is longer.
LATENCY_FACTOR = 1.5
LATENCY_PLANS = 5
LOOKAHEAD_CAP_S = 4.0

DESCRIPTIONS = {
    "sensor_reliability": "QoS reliability of the sensor subscriptions (odometry): "
                          "best_effort (matches best-effort and reliable publishers) or "
                          "reliable",
    "closed": "the route is a closed loop",
    "end": "'stop' (come to rest at the end) or 'free'",
    "frame_id": "frame of the route, the trajectory and the path",
    "v_max_kmh": "vehicle speed cap, km/h, on top of the route's speed limits",
    "jerk_margin": "the jerk limits are planned at OPM * (1 - jerk_margin), [0, 0.2): "
                   "headroom for the car's tracking",
    "stop_decel_fraction": "the stop at the route's end brakes at most this share of the "
                           "OPM's deceleration, [0.5, 1]: the rest is the controller's, for a "
                           "car late on the plan",
    "turning_margin": "share of the turning circle's curvature the reference keeps free, "
                      "[0, 1)",
    "steering_rate_margin": "share of the safety layer's steering-rate limit the plan keeps "
                            "free, [0, 1)",
    "max_corner_deviation_m": "no corner rounding leaves the route's polyline by more than "
                              "this, m (two-sided); a route that needs more is refused",
    "ds": "output resolution, m",
    "state_timeout": "odometry older than this (s) is not used as the current state",
    "speed_tolerance": "replan from the measured speed when it differs from the plan by "
                       "more than this, m/s",
    "replan_lookahead_s": "a replan on the same route starts where the last plan has the car "
                          "this long (s) after the request, and is stitched to the last plan; "
                          "must exceed the solve time; 0: start at the car",
    "prebuild_nlps": "build every NLP size at start-up, before the first plan (about 3 s of "
                     "CPU), so that no replan builds one or waits for one; false: build "
                     "each size when a plan first needs it",
    "diagnostics_period": "seconds between /diagnostics messages",
    "mcap_file": MCAP_FILE_DESCRIPTION,
}
#: Writable at run time (declared by the node itself): setting it plans on the new route, as
#: a new /planning/reference_path does; a file that cannot be read or planned on is refused with
#: the reason, and the route in use stays.
ROUTE_FILE_DESCRIPTION = ("route CSV (x,y[,speed_limit]); relative names are under "
                          "config/routes/; empty: wait for /planning/reference_path; writable "
                          "(a new route, planned on at once)")
#: Inclusive ranges of the numeric parameters (ros/params.py descriptor(); docs/nodes.md).
RANGES = {
    "v_max_kmh": (1.0, 250.0), "jerk_margin": (0.0, 0.2), "stop_decel_fraction": (0.5, 1.0),
    "turning_margin": (0.0, 0.9),
    "steering_rate_margin": (0.0, 0.9), "max_corner_deviation_m": (0.0, 20.0),
    "ds": (0.1, 5.0), "state_timeout": (0.01, 10.0), "speed_tolerance": (0.0, 10.0),
    "replan_lookahead_s": (0.0, 4.0),
    **COMMON_RANGES,
}


@dataclass
class _Request:
    """The oldest unanswered request; requests merged into one replan keep its times (the
    latency reported is the longest any of them waited). Node clock (ns) and seconds."""
    why: str
    arrived_ns: int             # the callback began (the message was taken from DDS)
    queued_ns: int              # handed to the worker (after reading and smoothing a path)
    route_s: float = 0.0        # reading and smoothing the path(s), wall time
    delivery_s: float = float("nan")   # a path: its header stamp to arrival
    wait_prebuild_s: float = 0.0       # of the wait for the worker: prebuilding an NLP


@dataclass
class _Plan:
    profile: Profile
    route: Route
    stamp_ns: int       # clock time at which the vehicle is at profile's first point


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__(topics.PLANNER_NODE)
        cfg = declare_from_config(self, DESCRIPTIONS, section="planner", ranges=RANGES,
                                  skip={"route_file"})
        default_route = defaults("planner")["route_file"]
        cfg["route_file"] = self.declare_parameter(
            "route_file", default_route,
            descriptor(ROUTE_FILE_DESCRIPTION, default_route, read_only=False)).value
        if cfg["end"] not in ("stop", "free"):
            raise ValueError(f"end: must be 'stop' or 'free', got {cfg['end']!r}")
        if not float(cfg["replan_lookahead_s"]) >= 0.0:
            raise ValueError(f"replan_lookahead_s: must be >= 0, got "
                             f"{cfg['replan_lookahead_s']!r}")
        self._cfg = cfg
        # what the car can steer: the route's corners are rounded to its turning circle
        self._steering = steering_limits(planner=cfg)
        self._route_options = dict(max_curvature=self._steering.max_curvature,
                                   max_corner_deviation=float(cfg["max_corner_deviation_m"]))
        self._planner = VelocityPlanner(PlannerConfig(ds=float(cfg["ds"]),
                                                      v_max=float(cfg["v_max_kmh"]) * KMH,
                                                      jerk_margin=float(cfg["jerk_margin"]),
                                                      stop_decel_fraction=float(
                                                          cfg["stop_decel_fraction"]),
                                                      steering=self._steering))
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._route: Route | None = None
        self._route_version = 0
        self._opm: OPM | None = None
        self._odom: tuple[int, float, float, float] | None = None  # (stamp ns, x, y, v)
        self._pending: _Request | None = None
        self._plan: _Plan | None = None
        self._stats = {"plans": 0, "failures": 0, "last_error": "", "status": "waiting",
                       "stitched": 0, "seam_passed": 0, "replan_latency_s": float("nan"),
                       "lookahead_s": float("nan"), "start": "", "latency": {},
                       "prebuilt": 0, "prebuild_sizes": 0, "prebuild_s": 0.0,
                       "prebuild_cpu_s": 0.0}
        self._latencies: deque[float] = deque(maxlen=LATENCY_PLANS)   # s, node clock
        if cfg["prebuild_nlps"]:
            self._stats["prebuild_sizes"] = len(self._planner.unbuilt_sizes())
        self._running = True

        self._pub_traj = self.create_publisher(MultiDOFJointTrajectory, topics.TRAJECTORY,
                                               LATCHED)
        self._pub_path = self.create_publisher(PathMsg, topics.TRAJECTORY_PATH, LATCHED)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        open_tap(str(cfg["mcap_file"]), self)   # (every publisher above)
        self.create_subscription(Float64MultiArray, topics.OPM_ACTIVE, self._on_opm, LATCHED)
        self.create_subscription(PathMsg, topics.REFERENCE_PATH, self._on_path, LATCHED)
        subscribe_sensor(self, Odometry, topics.ODOMETRY, self._on_odom,
                         cfg["sensor_reliability"])
        self.create_timer(float(cfg["diagnostics_period"]), self._publish_diagnostics)

        if cfg["route_file"]:
            path = self._route_path(str(cfg["route_file"]))
            self._set_route(self._read_route(path), f"route {path}")
        # a route_file set at run time: read (and judged) before it is accepted
        self._new_route: tuple[str, Route, Path] | None = None
        self.add_on_set_parameters_callback(self._judge)
        self.add_post_set_parameters_callback(self._applied)
        self._worker = threading.Thread(target=self._work, name="planner-solve", daemon=True)
        self._worker.start()
        self.get_logger().info("waiting for the active OPM on " + topics.OPM_ACTIVE
                               if self._opm is None else "ready")

    # -- inputs -------------------------------------------------------------------------------
    @staticmethod
    def _route_path(name: str) -> Path:
        path = Path(name)
        return path if path.is_absolute() else config_path("routes") / path

    def _read_route(self, path: Path) -> Route:
        return Route.from_csv(path, closed=bool(self._cfg["closed"]), **self._route_options)

    def _judge(self, params) -> SetParametersResult:
        """A route_file set at run time is read now: refused, with the reason, when it is
        empty (the route in use cannot be dropped), missing or not a route the car can
        drive."""
        for p in params:
            if p.name != "route_file":
                continue
            name = str(p.value)
            if not name:
                return SetParametersResult(
                    successful=False, reason="route_file: empty; a route in use stays (a "
                                             "new one: /planning/reference_path)")
            path = self._route_path(name)
            if not path.is_file():          # (not a FIFO or a device: the read must end)
                return SetParametersResult(
                    successful=False, reason=f"route_file {path}: not a regular file")
            try:
                route = self._read_route(path)
            except (OSError, PlanningError, ValueError) as exc:
                return SetParametersResult(successful=False,
                                           reason=f"route_file {path}: {exc}")
            self._new_route = (name, route, path)
        return SetParametersResult(successful=True)

    def _applied(self, params) -> None:
        for p in params:
            if p.name == "route_file" and self._new_route is not None \
                    and self._new_route[0] == str(p.value):
                _, route, path = self._new_route
                self._new_route = None
                self._set_route(route, f"route {path} (route_file set)")

    def _on_opm(self, msg: Float64MultiArray) -> None:
        arrived = self.get_clock().now().nanoseconds
        try:
            opm = opm_from_msg(msg)
        except ValueError as exc:
            self._fail(f"ignored an invalid OPM message: {exc}")
            return
        with self._lock:
            if opm == self._opm:
                return
            self._opm = opm
            self._request("new OPM", arrived)

    def _on_path(self, msg: PathMsg) -> None:
        arrived = self.get_clock().now().nanoseconds
        t0 = time.perf_counter()
        x, y = path_to_xy(msg)
        try:
            route = Route.from_polyline(x, y, closed=bool(self._cfg["closed"]),
                                        **self._route_options)
        except (PlanningError, ValueError) as exc:
            self._fail(f"ignored reference path: {exc}")
            return
        stamp = Time.from_msg(msg.header.stamp).nanoseconds
        self._set_route(route, f"reference path of {len(x)} poses", arrived,
                        time.perf_counter() - t0,
                        (arrived - stamp) * 1e-9 if stamp else float("nan"))

    def _set_route(self, route: Route, what: str, arrived_ns: int | None = None,
                   route_s: float = 0.0, delivery_s: float = float("nan")) -> None:
        if arrived_ns is None:
            arrived_ns = self.get_clock().now().nanoseconds
        with self._lock:
            self._route = route
            self._route_version += 1
            self._request(what, arrived_ns, route_s, delivery_s)
        corners = "".join(f"; corner at s={c['s_m']:.0f} m ({c['x_m']:.1f}, {c['y_m']:.1f}): "
                          f"{c['turn_deg']:.0f} deg at R {c['radius_m']:.1f} m, "
                          f"{c['deviation_m']:.2f} m off" for c in route.corners)
        self.get_logger().info(f"{what}: {route.length:.0f} m, smoothed within "
                               f"{route.max_deviation_m:.3f} m away from its "
                               f"{len(route.corners)} rounded corner(s){corners}")

    def _on_odom(self, msg: Odometry) -> None:
        stamp = Time.from_msg(msg.header.stamp).nanoseconds or self.get_clock().now().nanoseconds
        v = float(np.hypot(msg.twist.twist.linear.x, msg.twist.twist.linear.y))
        with self._lock:
            self._odom = (stamp, msg.pose.pose.position.x, msg.pose.pose.position.y, v)

    def _request(self, why: str, arrived_ns: int, route_s: float = 0.0,
                 delivery_s: float = float("nan")) -> None:
        """Ask the worker for a (re)plan; called with the lock held. Requests that arrive
        during a solve are merged into one replan from the newest inputs (and the oldest
        one's times)."""
        now = self.get_clock().now().nanoseconds
        if self._pending is None:
            self._pending = _Request(why, arrived_ns, now, route_s, delivery_s)
        else:
            self._pending.why = why
            self._pending.route_s += route_s
        self._wake.notify()

    # -- the worker -----------------------------------------------------------------------------
    def _ready(self) -> bool:
        return self._pending is not None and self._opm is not None and self._route is not None

    def _work(self) -> None:
        if self._cfg["prebuild_nlps"]:
            self._prebuild()
        while True:
            with self._lock:
                while self._running and not self._ready():
                    self._wake.wait(0.5)
                if not self._running:
                    return
                req, self._pending = self._pending, None
                route, opm, odom, prev = self._route, self._opm, self._odom, self._plan
            try:
                self._replan(req, route, opm, odom, prev)
            except Exception as exc:  # noqa: BLE001 - the worker must survive a bad replan
                self._fail(f"plan failed ({req.why}) unexpectedly; keeping the last "
                           f"trajectory: {type(exc).__name__}: {exc}")

    def _prebuild(self) -> None:
        """Build the NLP of every size before the first plan. A build cannot be interrupted
        (casadi's symbolic derivatives and IPOPT's set-up, 0.01-0.3 s of CPU per size, and
        casadi's symbolics are not thread-safe, so it cannot run beside a solve either): built
        while driving, between plans, it made a replan wait for it (or build the size it
        needed itself), seconds of wall time on a loaded machine (docs/nodes.md, planner)."""
        todo = self._planner.unbuilt_sizes()
        t0, cpu0 = time.perf_counter(), time.thread_time()
        for n in todo:
            if not self._running:
                return
            b0 = self.get_clock().now().nanoseconds
            self._planner.warm_up([n])
            b1 = self.get_clock().now().nanoseconds
            with self._lock:
                self._stats["prebuilt"] += 1
                self._stats["prebuild_s"] = time.perf_counter() - t0
                self._stats["prebuild_cpu_s"] = time.thread_time() - cpu0
                if self._pending is not None:   # a request (the first plan) waited for it
                    self._pending.wait_prebuild_s += (
                        b1 - max(b0, self._pending.queued_ns)) * 1e-9
        self.get_logger().info(
            f"built the NLPs of {len(todo)} sizes in {time.perf_counter() - t0:.1f} s "
            f"({time.thread_time() - cpu0:.1f} s of CPU); no plan will build one")

    def _replan(self, req: _Request, route: Route, opm: OPM,
                odom: tuple[int, float, float, float] | None, prev: _Plan | None) -> None:
        """One (re)plan from the inputs taken under the lock; publishes, or reports why not."""
        why = req.why
        now_ns = self.get_clock().now().nanoseconds
        t_pick = time.perf_counter()
        cpu0 = time.thread_time()
        built0 = self._planner.build_seconds
        start = self._choose_start(route, prev, odom, now_ns)
        if start.stitch:
            s0 = start.s % route.length if route.closed else start.s
            v0, a0 = start.v, start.a
        else:
            s0, v0, a0 = self._start_state(route, prev, odom, now_ns)
        t_plan = time.perf_counter()
        try:
            # a gentler OPM chosen just before a turn that cannot be driven within it:
            # the core eases over with the previous OPM and flags started_outside
            fallback = prev.profile.opm if prev is not None else None
            profile = self._planner.plan(route, opm, v0=v0, a0=a0, s0=s0,
                                         end=self._cfg["end"], fallback_opm=fallback)
        except (PlanningError, ValueError) as exc:
            self._fail(f"plan failed ({why}); keeping the last trajectory: {exc}")
            return
        done_ns = self.get_clock().now().nanoseconds
        t_stitch = time.perf_counter()
        plan_s = t_stitch - t_plan
        build_s = self._planner.build_seconds - built0
        stamp_ns, note, passed = now_ns, "", False
        if start.stitch:
            with self._lock:
                odom_now = self._odom
            s_car, _, t_car, at_ns = self._car_on(route, prev, odom_now, done_ns)
            try:
                profile = stitch(prev.profile, profile, start.s, s_car - BEHIND_M,
                                 route.length if route.closed else None)
            except PlanningError as exc:
                self._fail(f"plan failed ({why}): cannot join it to the last "
                           f"trajectory: {exc}")
                return
            # the stamp is the time the car is at the first point: at at_ns it was at
            # plan time t_car of the last plan, the first point is at t0_prev
            stamp_ns = at_ns - int((t_car - profile.info["t0_prev"]) * 1e9)
            note = (f", stitched at s={start.s:.1f} m ({start.s - s_car:.1f} m ahead of "
                    f"the car)")
            passed = s_car >= start.s
            if passed:
                note = (f", the car passed the planned start by {s_car - start.s:.1f} m "
                        f"during the solve (replan_lookahead_s too short)")
        plan = _Plan(profile, route, stamp_ns)
        t_publish = time.perf_counter()
        with self._lock:
            self._plan = plan
            # (without the share of building NLPs, which happens once per size)
            built = min(profile.build_time_s / max(profile.solve_time_s, 1e-9), 1.0)
            self._latencies.append((done_ns - now_ns) * 1e-9 * (1.0 - built))
            self._stats["plans"] += 1
            plan_no = self._stats["plans"]
            self._stats["status"] = profile.status
            self._stats["start"] = start.reason
            if prev is not None:
                self._stats["replan_latency_s"] = (done_ns - now_ns) * 1e-9
                self._stats["lookahead_s"] = start.lookahead
            if start.stitch:
                self._stats["stitched"] += 1
                self._stats["seam_passed"] += int(passed)
        stamp = Time(nanoseconds=stamp_ns).to_msg()
        frame = self._cfg["frame_id"]
        self._pub_traj.publish(profile_to_trajectory(profile, stamp, frame))
        published_ns = self.get_clock().now().nanoseconds
        t_published = time.perf_counter()
        self._pub_path.publish(xy_to_path(profile.x, profile.y, profile.heading, stamp,
                                          frame))
        # where the time from the request to the publication went (docs/nodes.md, planner)
        latency = {"request": why, "plan": plan_no,
                   "request_time": req.arrived_ns * 1e-9,
                   "start_time": now_ns * 1e-9,
                   "published_time": published_ns * 1e-9,
                   "total_s": (published_ns - req.arrived_ns) * 1e-9,
                   "delivery_s": req.delivery_s,
                   "route_s": req.route_s,
                   "wait_s": (now_ns - req.queued_ns) * 1e-9,
                   "wait_prebuild_s": req.wait_prebuild_s,
                   "start_s": t_plan - t_pick,
                   "build_s": build_s,
                   "solve_s": plan_s - build_s,
                   "stitch_s": t_publish - t_stitch,
                   "publish_s": t_published - t_publish,
                   "cpu_s": time.thread_time() - cpu0}
        with self._lock:
            self._stats["latency"] = latency
        if profile.started_outside:
            note += (f", started outside the OPM ({', '.join(profile.outside_reasons)}); "
                     f"inside from s={profile.inside_from_s:.0f} m")
        text = (f"planned ({why}) from s={s0:.1f} m v={v0:.2f} m/s a={a0:.2f} m/s^2: "
                f"{profile.length_m:.0f} m in {profile.travel_time_s:.1f} s, solved in "
                f"{profile.solve_time_s * 1e3:.0f} ms "
                f"({'+'.join(profile.info.get('attempts', []))}){note}")
        # (rclpy wants one severity per call site)
        if passed:
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)
        self._publish_diagnostics()

    def _car_on(self, route: Route, prev: _Plan | None,
                odom: tuple[int, float, float, float] | None,
                now_ns: int) -> tuple[float | None, float | None, float, int]:
        """(arc length on the last plan's profile, measured speed, plan time there, clock
        time of that position) of the car: its position projected on the route if the
        odometry is fresh (at the odometry's stamp), else where the last plan has it now
        (speed None). (None, None, nan, now) without a last plan on this route."""
        if prev is None or prev.route is not route:
            return None, None, float("nan"), now_ns
        p = prev.profile
        if odom is not None and (now_ns - odom[0]) * 1e-9 <= self._cfg["state_timeout"]:
            s, _ = project(route.s, route.x, route.y, odom[1], odom[2], route.closed,
                           route.length)
            if route.closed:   # the profile's s runs on past one lap: the lap it is on
                base = float(p.s[0]) - 5.0
                s = base + (s - base) % route.length
            return s, odom[3], time_at(p, s), odom[0]
        t = float(p.t[0]) + max(0.0, (now_ns - prev.stamp_ns) * 1e-9)
        return float(np.interp(t, p.t, p.s)), None, t, now_ns

    def _choose_start(self, route: Route, prev: _Plan | None,
                      odom: tuple[int, float, float, float] | None, now_ns: int) -> Start:
        """Stitch to the last plan (its state a lookahead ahead of the car), or not. The
        lookahead is replan_lookahead_s, or LATENCY_FACTOR times the longest recent
        request-to-publication time if that is longer (capped)."""
        lookahead = float(self._cfg["replan_lookahead_s"])
        if prev is None or lookahead <= 0.0:
            return Start(False, "no previous plan" if prev is None else "lookahead 0")
        with self._lock:
            recent = max(self._latencies, default=0.0)
        lookahead = max(lookahead, min(LATENCY_FACTOR * recent, LOOKAHEAD_CAP_S))
        s_car, v_car, _, _ = self._car_on(route, prev, odom, now_ns)
        return choose_start(prev.profile, s_car, lookahead, v_car=v_car,
                            speed_tolerance=float(self._cfg["speed_tolerance"]),
                            same_route=prev.route is route)

    def _start_state(self, route: Route, prev: _Plan | None,
                     odom: tuple[int, float, float, float] | None,
                     now_ns: int) -> tuple[float, float, float]:
        """(s0, v0, a0) to plan from: the vehicle's position on the route if the odometry is
        fresh, else where the last plan says it is now; speed and acceleration from the last
        plan at that point (so the new plan joins it without a step; on a new route, such as
        a lane change, the last plan's point where the car is on the last route), the
        measured speed if it differs from the plan by more than speed_tolerance; at rest
        without either."""
        fresh = odom is not None and (now_ns - odom[0]) * 1e-9 <= self._cfg["state_timeout"]
        s0 = v0 = a0 = 0.0
        if fresh:
            s0, _ = project(route.s, route.x, route.y, odom[1], odom[2], route.closed,
                            route.length)
            v0 = odom[3]
        if prev is not None:
            p = prev.profile
            if prev.route is route and fresh:
                s_prev = s0
                if route.closed:  # the previous plan's s may run past one lap
                    while s_prev < p.s[0]:
                        s_prev += route.length
            elif fresh:
                # a new route (a lane change): the last plan's state where the car is on
                # the last route, not where the plan's clock has it (the controller follows
                # the plan by position, so the two differ by its lag)
                s_prev = self._car_on(prev.route, prev, odom, now_ns)[0]
            else:
                elapsed = max(0.0, (now_ns - prev.stamp_ns) * 1e-9)
                s_prev = float(np.interp(p.t[0] + elapsed, p.t, p.s))
                if prev.route is route:
                    s0 = s_prev % route.length if route.closed else s_prev
                else:   # a new route: where the last plan has the car, on the new route
                    here = p.at(min(max(s_prev, p.s[0]), p.s[-1]))
                    s0, _ = project(route.s, route.x, route.y, here["x"], here["y"],
                                    route.closed, route.length)
            at = p.at(min(max(s_prev, p.s[0]), p.s[-1]))
            if not fresh or abs(at["v"] - v0) <= self._cfg["speed_tolerance"]:
                v0 = at["v"]
            a0 = at["a_x"]
        if not route.closed:
            s0 = min(s0, route.length)
        return s0, max(v0, 0.0), a0

    def _fail(self, message: str) -> None:
        with self._lock:
            self._stats["failures"] += 1
            self._stats["last_error"] = message
        self.get_logger().error(message)
        self._publish_diagnostics()

    # -- diagnostics ----------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            stats, plan, opm = dict(self._stats), self._plan, self._opm
            route = self._route
            have_route = route is not None
        status = DiagnosticStatus(name="planner: velocity profile", hardware_id="opm_control")
        if plan is None:
            status.level = DiagnosticStatus.ERROR if stats["failures"] else DiagnosticStatus.WARN
            building = stats["prebuilt"] < stats["prebuild_sizes"]
            status.message = ("no plan: " + ("waiting for the OPM" if opm is None else
                                             "waiting for a route" if not have_route else
                                             f"building the NLPs ({stats['prebuilt']} of "
                                             f"{stats['prebuild_sizes']})" if building else
                                             "solving"))
        elif stats["last_error"]:
            status.level = DiagnosticStatus.WARN
            status.message = "last plan failed; keeping the previous trajectory"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "planned"
        kv = {"plans": stats["plans"], "failures": stats["failures"],
              "last_error": stats["last_error"], "solver_status": stats["status"],
              "last_start": stats["start"], "stitched": stats["stitched"],
              "seam_passed": stats["seam_passed"],
              "replan_latency_s": f"{stats['replan_latency_s']:.3f}",
              "lookahead_s": f"{stats['lookahead_s']:.3f}",
              "prebuilt": stats["prebuilt"], "prebuild_s": f"{stats['prebuild_s']:.3f}",
              "prebuild_cpu_s": f"{stats['prebuild_cpu_s']:.3f}"}
        if route is not None:
            # the reference the car drives: its deviation from the route's polyline away from
            # corners, and each corner rounded to the turning circle (two-sided deviation)
            kv.update(route_length_m=f"{route.length:.1f}",
                      route_max_deviation_m=f"{route.max_deviation_m:.3f}",
                      route_corners=len(route.corners),
                      route_max_corner_deviation_m=f"{route.max_corner_deviation_m:.3f}",
                      turning_radius_m=f"{1.0 / self._steering.max_curvature:.2f}")
            for i, c in enumerate(route.corners):
                kv[f"corner_{i}"] = (f"s={c['s_m']:.1f} x={c['x_m']:.2f} y={c['y_m']:.2f} "
                                     f"turn_deg={c['turn_deg']:.1f} radius_m={c['radius_m']:.2f} "
                                     f"deviation_m={c['deviation_m']:.3f}")
        for k, v in stats["latency"].items():
            # the last plan's request-to-publication time and where it went; request_time,
            # start_time, published_time: node clock (s)
            kv[k if k.endswith("_time") else "latency_" + k] = (
                v if isinstance(v, (str, int)) else f"{v:.6f}" if k.endswith("_time")
                else f"{v:.4f}")
        if plan is not None:
            p = plan.profile
            kv.update(solve_time_s=f"{p.solve_time_s:.4f}", travel_time_s=f"{p.travel_time_s:.2f}",
                      length_m=f"{p.length_m:.1f}", nodes=p.nodes, windows=p.windows,
                      started_outside=p.started_outside)
        status.values = [KeyValue(key=k, value=str(v)) for k, v in kv.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def close(self) -> None:
        with self._lock:
            self._running = False
            self._wake.notify_all()
        self._worker.join(timeout=5.0)


def main(args: list[str] | None = None) -> int:
    return run(PlannerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
