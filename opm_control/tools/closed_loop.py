"""The multi-process closed loop: one drive of the whole stack, every node a process of its own,
measured against the ground truth (the figures: opm_control/evaluation.py).

    from opm_control.tools.closed_loop import run_drive
    res = run_drive("urban_block.csv", "cautious", timeout_s=300, work_dir="/tmp/drive")
    res["jerk_compliance_pct"], res["lateral_error_max_m"], res["travel_time_s"]

How a drive is arranged (as test/test_can_nodes.py arranges can_bridge and mock_vehicle):

- The network (opm_control/tools/network.py picks it; ``network`` in the result says which
  and why). As root, a network namespace of its own (opm_control/tools/netns.py, iproute2):
  only a loopback with an IPv4 multicast route. Every node runs inside it
  (`ip netns exec NS nice -n -10 python -m opm_control.nodes.<name> --ros-args ...`), the CAN
  bus is python-can udp_multicast on that loopback, DDS stays on it
  (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST): nothing leaves the machine, nothing of another
  run gets in. As an ordinary user the nodes run in the host's network, DDS on localhost in
  the run's ROS_DOMAIN_ID, CAN on socketcan vcan0 when it is up, else on udp_loopback
  (opm_control/can/loopback.py: multicast on lo with TTL 0, a group and port of the run's
  own). nice -10 for mock_vehicle, can_bridge and controller, for the process and for
  its session's autogroup (_autogroup_nice): their loops and their 50-100 ms timeouts run
  ahead of other CPU-bound jobs on a shared machine, and ahead of the planner's solves; an
  ordinary user may not raise them, and every node runs at the caller's priority (lowering
  the planner to nice +10 instead put it behind the other jobs of a shared machine: in one
  demo drive as nobody the lane change then had 44 cm of lateral error, 0.8 cm without; the
  lockstep makes the real-time nodes' slowness harmless on simulated time).
- The nodes run the opm_control this process imported and, when that is a source checkout,
  its config/ (an ament prefix in work_dir whose share is the checkout comes first on their
  AMENT_PREFIX_PATH), not an installed copy that may be older.
- The nodes: mock_vehicle (initial pose at the start of the route: the planner's smoothed
  first point and heading), can_bridge (auto_engage on simulated time; on the wall clock the
  recorder engages it, see Sequence), controller, planner (closed false, end
  stop) and preference (the OPM; restore_last false, its state file in work_dir).
- The recorder is a thread of the calling process that has entered the namespace (setns acts
  on the calling thread only) with an rclpy Context of its own: it records the planned
  trajectory, /sim/ground_truth, /sim/ground_truth_accel, /sim/ground_truth_jerk (at 10 Hz of
  simulated time: mock_vehicle ground_truth_rate_hz 10), /control/estimated_accel and
  /control/estimated_jerk (best effort, see _Recorder._subscribe) and /diagnostics.
- Sequence. No node may join while the car is engaged or about to drive: a participant
  joining DDS stalled the nodes already running for 50-700 ms (the mock's model loop, the
  bridge's 50 ms feedback timeout: a disengagement), measured here (docs/architecture.md,
  "Timing"). So every node starts at once: mock_vehicle, controller, can_bridge, planner and
  preference (the lane_change node with them, when there is one); the planner has no
  route_file and waits for a route. On the wall clock the bridge does not engage by itself:
  ``settle_s`` after every node is up the recorder calls its engage service (again until it
  accepts: a fresh command, healthy feedback), so that engagement meets a settled stack (the
  controller holds the brake meanwhile). On simulated time the bridge engages by itself
  (auto_engage), and the simulated time creeps (0.1 x real time) until the bridge and the
  controller are up (mock_vehicle lockstep_expect: the lockstep is robust to their start
  order, docs/nodes.md#mock_vehicle). Once it has engaged, the car stands for
  ``calibration_s`` (the estimator learns its IMU biases at standstill, as control/sim.py's
  start_delay); then the recorder gives the planner the route, from a participant that
  exists since the start: on /planning/reference_path (latched, its publisher made at the
  start), or, for a route with a speed limit below the planner's cap (a Path has none), by
  the planner's writable route_file parameter. The planner plans from where the car stands,
  the controller drives. (With the lane_change node, which publishes the path, the
  preference node starts last, its OPM being the trigger: a participant that joins then.)
  The drive ends when the
  controller reports mode stopped with stop_reason trajectory_end and the true speed is ~0
  (or when the car has rested near the end of the route for 3 s), on any other stop, a
  disengagement, a node's death, or after ``timeout_s``. Everything is then stopped (SIGINT,
  then SIGKILL), the namespace (if any) removed.

Metrics, at 10 Hz of simulated time as the paper (and as control/sim.py samples), over the
samples from departure (the first with speed > 0.01 m/s) to rest (the first after it with
speed < 0.005 m/s no more than 2 m before the end; ``end_error_m`` is how far before it,
negative past it; ``reached_end``: at rest within 2 m of it), both included:

- ``accel_compliance_pct``, ``jerk_compliance_pct``: opm.compliance() of the true a_x, a_y
  and of the true jerk as the change of the true acceleration over each 0.1 s sample interval
  (its mean jerk, control/sim.py's ``jerk_pct_truth``); ``jerk_compliance_instant_pct`` with
  the model's instantaneous jerk (/sim/ground_truth_jerk at the sample instants).
- ``accel_compliance_estimated_pct``, ``jerk_compliance_estimated_pct``: the same of the
  controller's estimates (/control/estimated_*), the newest estimate at each sample.
- ``lateral_error_max_m``, ``lateral_error_rms_m``: the true position of the CG (what
  /sim/ground_truth carries) from the planned path. The controller tracks the CG on the path
  (control/lateral.py: e_y is the CG's offset; control/sim.py measures the same), so the path
  is the trajectory's x, y as the controller reads it (control/reference.py, the Hermite curve
  through the samples with their headings).
- ``travel_time_s``: departure to rest, simulated time; ``planned_time_s``: the plan's
  time_from_start at its end (the controller re-times the plan by config speed_scale, so it
  can be no shorter than planned_time_s / speed_scale).

Time base: with ``sim_time`` (the default) every node runs on mock_vehicle's /clock in
lockstep (docs/nodes.md#mock_vehicle), the waits of the sequence above are in simulated time,
and the stamps are simulated time; without it, the wall clock. Consecutive ground-truth
messages are exactly 20 model steps (0.1 s) of simulated time apart, so the sample times are
k * 0.1 s (on the wall clock the stamps jitter by the publishing; a gap of a lost message is
detected from the stamps and the jerk across it left out, counted in ``sample_gaps``). The
estimates are matched to a sample by stamp.

A change of preference (``preference_change``): the recorder sets the preference node's
preset by its set_parameters_atomically service, as the passenger's CLI does. Compliance is
then judged against the OPM in force at each sample: the first until the request, the more
lenient of both (OPM.lenient) until the new plan's last sample outside the new OPM (re-timed
by speed_scale, or the new plan's arrival if later) plus TRANSITION_MARGIN_S, the new one
after; ``opm_segments`` gives the figures of each.

A lane change (``lane_change`` at a time, ``lane_change_at_s`` at an arc length of the route):
the lane_change node runs too (started with the others; route_file the route, its lanes of
config/params.yaml) and is the source of /planning/reference_path (the planner has no
route_file; the preference node starts last, its OPM the trigger); at the request the recorder
calls its ~/change_left or ~/change_right (std_srvs/Trigger), as a passenger's button would.
The lateral error is then measured from the trajectory in force at each sample (the newest
whose stamp is not after it), the arc length and the end from the last one; ``lane_change``
in the result has the answer, the manoeuvre's span (route arc length), the car's final offset
from the route, and the true |a_y|, |j_y| (the change over each 0.1 s sample interval, as
``jerk_compliance_pct``) and lateral error over the manoeuvre.

Robustness options: ``imu_noise`` (m/s^2, the IMU accelerometer's white noise instead of
vehicle.yaml's; the controller's estimator is told, as in control/sim.py), ``mass_factor``
(the true car's mass and yaw inertia times this; the controller and the bridge keep the
nominal car): both through YAML copies in work_dir given to mock_vehicle (vehicle_yaml) and the
controller (controller_config). ``extra_delay``: actuator dead time of the mock
(mock_vehicle actuator_delay_s; the controller is not told).

No pytest here; the test (test/test_closed_loop.py) and the bench (bench/closed_loop.py) call
run_drive.
"""
from __future__ import annotations

import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import yaml

import opm_control

from .. import topics
from ..evaluation import (GOALS, REST_SPEED, SAMPLE_HZ, drive_metrics, goal_misses,
                          lane_change_metrics)
from ..opm import OPM, load_presets
from ..paths import config_path
from . import network
from .netns import NetNamespace, Unavailable

__all__ = ["run_drive", "write_turn_route", "truncate_route", "goal_misses", "Unavailable",
           "Unsupported", "DriveError", "SAMPLE_HZ", "GOALS", "TIMING_KEYS"]

UDP_GROUP = network.NETNS_GROUP
#: The nodes with real-time loops and 50-100 ms timeouts (the 200 Hz model, the 100 Hz bridge,
#: the 50 Hz controller) run at nice -10, ahead of other CPU-bound jobs of a shared machine;
#: the planner (an IPOPT solve of 0.1-1 s) and the preference node do not: a solve at the same
#: priority starved the mock and the bridge past their feedback timeouts (57 ms).
NICE = ["nice", "-n", "-10"]
PRIORITY = -10
REAL_TIME = ("mock_vehicle", "can_bridge", "controller")
#: On the wall clock the loops of REAL_TIME also run SCHED_FIFO at these priorities (the car's
#: world above the bridge's 100 Hz above the controller's 50 Hz): a CPU-bound process beside
#: them (a planner solve, a second drive, a busy loop) waits until they block, whatever its
#: nice value or session (docs/architecture.md, "Timing"). The kernel's RT throttling
#: (sched_rt_runtime_us) keeps 5 % of each second for the rest should one of them spin.
FIFO_PRIORITY = {"mock_vehicle": 30, "can_bridge": 25, "controller": 20}
#: Every node's math libraries single-threaded (OpenBLAS of numpy and of casadi, the OpenMP
#: of casadi's libgomp): by default each pool has a thread per core that spins after its
#: work, and a planner solve of the pool's width took both cores of this machine.
THREAD_LIMITS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
PACKAGE_PARENT = Path(opm_control.__file__).resolve().parent.parent
TAIL_S = 1.0                # s recorded after the rest
#: Under sim time, the most simulated seconds per wall-clock second: lockstep holds the
#: simulation to what the stack keeps up with; this bounds it from above so a planner solve
#: (wall-clock work the lockstep does not wait for) spans as much simulated time as on the car
#: at most this many times over.
DEFAULT_REAL_TIME_FACTOR = 2.0
#: Under sim_time, the most simulated seconds per wall-clock second until the plan is there:
#: the standing car's lockstep costs as much CPU per simulated second as driving, and run
#: fast it starved the starting planner (two bench drives side by side: no plan in 90 s).
STARTUP_REAL_TIME_FACTOR = 1.0
#: The nodes' own records in a drive's work folder (their record_file parameters).
TRUTH_CSV = "ground_truth.csv"
ESTIMATES_CSV = "estimates.csv"
BRIDGE_CSV = "can_bridge.csv"


#: The loops' timing figures of a drive (_timing), as the bench prints them.
TIMING_KEYS = ("controller_step_us_p99", "controller_step_us_max", "controller_period_ms_p99",
               "controller_period_ms_max", "command_age_ms_p50", "command_age_ms_p99",
               "command_age_ms_max", "command_deadline_misses", "can_jitter_ms_p99",
               "can_period_ms_max", "bridge_ticks", "timing_span_s", "scheduling")


class Unsupported(RuntimeError):
    """The stack cannot do what was asked (e.g. an actuator delay the mock does not have)."""


class DriveError(RuntimeError):
    """The drive could not be set up (a node did not start, no plan, no engagement)."""


# -- processes --------------------------------------------------------------------------------
def _autogroup_nice(pid: int, nice: int) -> int | None:
    """Give the session of pid (its own: start_new_session) the scheduling weight of nice.

    With CONFIG_SCHED_AUTOGROUP (/proc/sys/kernel/sched_autogroup_enabled = 1) every session
    is a scheduling group of its own, and a process's nice value only ranks it inside its
    group: `nice -n -10` alone does nothing against another session's CPU hog (measured here:
    a qemu at 130 % CPU starved the nice -10 mock past its 50 ms command timeout). The group's
    own nice (/proc/<pid>/autogroup) ranks it against the others. Returns the nice set, or
    None where there are no autogroups or it may not be set."""
    try:
        if Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() != "1":
            return None
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")
        return nice
    except OSError:
        return None


def _tail(path: Path, n: int) -> str:
    """The last n characters of a log file ('' if it cannot be read)."""
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


class _Proc:
    def __init__(self, name: str, args: list[str], env: dict, log_dir: Path,
                 priority: int | None = None, launcher: "_Launcher | None" = None,
                 fifo: int = 0):
        """args: the command; with a launcher, the node's own arguments (--ros-args ...).
        fifo: a SCHED_FIFO priority for the node (0: none; without a launcher args must
        already start with chrt)."""
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = None
        if launcher is not None:
            self.proc = launcher.fork(name, args, self.log_path, log_dir,
                                      PRIORITY if priority is not None else 0, fifo)
        else:
            self._log = open(self.log_path, "wb")
            self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT,
                                         env=env, cwd=str(log_dir), start_new_session=True)
        self.autogroup_nice: int | None = None
        if priority is not None:
            self.autogroup_nice = _autogroup_nice(self.proc.pid, priority)

    def scheduling(self) -> str:
        """The node's scheduling as the kernel has it: 'fifo 25', 'other nice -10', ..."""
        try:
            policy = os.sched_getscheduler(self.proc.pid)
            if policy in (os.SCHED_FIFO, os.SCHED_RR):
                prio = os.sched_getparam(self.proc.pid).sched_priority
                return f"{'fifo' if policy == os.SCHED_FIFO else 'rr'} {prio}"
            name = {os.SCHED_OTHER: "other", os.SCHED_BATCH: "batch",
                    os.SCHED_IDLE: "idle"}.get(policy, str(policy))
            return f"{name} nice {os.getpriority(os.PRIO_PROCESS, self.proc.pid)}"
        except OSError:
            return "gone"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 2500) -> str:
        return _tail(self.log_path, n)

    def interrupt(self) -> None:
        if self.alive():
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        if self.alive():
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            pass
        if self._log is not None:
            self._log.close()


def _stop_all(procs: Sequence[_Proc], grace_s: float = 8.0) -> None:
    """SIGINT to every node at once (as Ctrl-C on a launch), SIGKILL what is left after
    grace_s."""
    for p in reversed(procs):
        p.interrupt()
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.proc.wait(max(deadline - time.monotonic(), 0.05))
        except subprocess.TimeoutExpired:
            pass
    for p in procs:
        p.kill()


# -- the launcher: the nodes forked from one process that has imported them all ------------------
#: The launcher's program (python -c _LAUNCHER NODES [MODULE...]). It imports
#: opm_control.nodes.<node> for each of the comma-separated NODES, and the MODULEs, then for
#: each JSON line on stdin ({"node", "args", "log", "cwd", "nice", "fifo"}) forks a child that
#: starts a session of its own, sends its output to log, lowers its nice value by nice (and
#: with fifo > 0 takes SCHED_FIFO at that priority) and runs the node's main() with args;
#: answers each with {"pid": ...} once the child has its session, and reports each child's
#: end with {"exit": pid, "code": ...} (JSON lines on stdout).
_LAUNCHER = r"""
import importlib, json, os, signal, sys
def say(obj):
    os.write(1, (json.dumps(obj) + "\n").encode())
def reap(*_):
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        say({"exit": pid, "code": os.waitstatus_to_exitcode(status)})
nodes = {n: importlib.import_module("opm_control.nodes." + n) for n in sys.argv[1].split(",")}
for extra in sys.argv[2:]:
    importlib.import_module(extra)
signal.signal(signal.SIGCHLD, reap)
say({"ready": sorted(nodes)})
for line in sys.stdin:
    req = json.loads(line)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            os.close(r)
            os.setsid()
            with open("/proc/self/comm", "w") as comm:    # ps and top name the node
                comm.write(req["node"][:15])
            fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            os.close(fd)
            fd = os.open(os.devnull, os.O_RDONLY)
            os.dup2(fd, 0)
            os.close(fd)
            os.chdir(req["cwd"])
            if req["nice"]:
                try:
                    os.nice(req["nice"])
                except OSError:
                    pass
            if req.get("fifo"):
                try:       # (inherited by every thread the node starts)
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(req["fifo"]))
                except OSError as exc:
                    print(f"SCHED_FIFO {req['fifo']} refused: {exc}", file=sys.stderr)
            os.write(w, b"x")
            os.close(w)
            sys.stdin = open(0, closefd=False)
            sys.stdout = open(1, "w", buffering=1, closefd=False)
            sys.stderr = open(2, "w", buffering=1, closefd=False)
            sys.argv = ["opm_control.nodes." + req["node"], *req["args"]]
            code = nodes[req["node"]].main()
        except SystemExit as exc:
            code = exc.code
        except BaseException:
            import traceback
            traceback.print_exc()
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code if isinstance(code, int) else 1)
    os.close(w)
    os.read(r, 1)
    os.close(r)
    say({"pid": pid})
"""


class _Forked:
    """A node forked by the launcher, as much of subprocess.Popen as _Proc uses."""

    def __init__(self, launcher: "_Launcher", pid: int):
        self._launcher, self.pid, self.returncode = launcher, pid, None

    def poll(self) -> int | None:
        if self.returncode is None:
            code = self._launcher.exits.get(self.pid)
            if code is not None:
                self.returncode = code
            elif not os.path.exists(f"/proc/{self.pid}"):
                time.sleep(0.05)                     # its exit report may be on its way
                self.returncode = self._launcher.exits.get(self.pid, -1)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.02)
        return self.returncode


class _Launcher:
    """One process that imports every node's module, then forks the nodes from it
    (run_drive preload): each node is still a process of its own, but the imports, which
    dominate a node's start-up in the emulated vcan0 VM (about 35 times the host's CPU time
    for rclpy, numpy, scipy, casadi, cantools and opm_control, in each of the processes), are
    done once."""

    def __init__(self, nodes: Sequence[str], env: dict, work: Path, exec_prefix: list[str],
                 modules: Sequence[str] = ("casadi",)):
        self.log_path = work / "launcher.log"
        self._err = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            exec_prefix + [sys.executable, "-c", _LAUNCHER, ",".join(nodes), *modules],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._err, env=env,
            cwd=str(work), start_new_session=True, text=True)
        self.exits: dict[int, int] = {}
        self._answers: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        threading.Thread(target=self._read, name="launcher", daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if "exit" in msg:
                self.exits[int(msg["exit"])] = int(msg["code"])
            else:
                self._answers.put(msg)
        self._answers.put(None)                    # the launcher is gone

    def _answer(self, timeout: float, what: str) -> dict:
        try:
            msg = self._answers.get(timeout=timeout)
        except queue.Empty:
            msg = None
        if msg is None:
            raise DriveError(f"the node launcher {what}:\n{self.tail()}")
        return msg

    def wait_ready(self, timeout: float) -> None:
        self._answer(timeout, f"did not import the nodes within {timeout:.0f} s")

    def fork(self, node: str, args: list[str], log: Path, cwd: Path, nice: int,
             fifo: int = 0) -> _Forked:
        with self._lock:
            self.proc.stdin.write(json.dumps({"node": node, "args": args, "log": str(log),
                                              "cwd": str(cwd), "nice": nice,
                                              "fifo": fifo}) + "\n")
            self.proc.stdin.flush()
            return _Forked(self, int(self._answer(60.0, f"did not start {node}")["pid"]))

    def tail(self, n: int = 2500) -> str:
        return _tail(self.log_path, n)

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        self._err.close()


class _HostNetwork:
    """The host's own network in place of a namespace (where the run is isolated already,
    as in the vcan0 VM, or where the CAN bus lives in it: vcan0)."""
    name = "host"
    exec_prefix: list[str] = []

    def enter_thread(self) -> None:
        pass

    def remove(self) -> None:
        pass

    def exists(self) -> bool:
        return False


# -- the recorder: a ROS client in a thread inside the namespace --------------------------------
class _Recorder:
    def __init__(self, ns: NetNamespace, domain_id: int, reliable: bool = False):
        self.ns = ns
        self.domain_id = domain_id
        self.reliable = reliable
        self.lock = threading.Lock()
        self.trajectories: list[tuple[float, float, dict]] = []  # (monotonic, stamp, arrays)
        self.truth: list[tuple] = []       # (stamp, x, y, yaw, vx, vy, r)
        self.accel: dict[int, tuple] = {}  # stamp ns -> (a_x, a_y)
        self.jerk: dict[int, tuple] = {}
        self.model_t: dict[int, float] = {}   # stamp ns -> model time (node records only)
        self.est_accel: list[tuple] = []   # (stamp, a_x, a_y)
        self.est_jerk: list[tuple] = []
        self.diag: dict[str, dict[str, str]] = {}
        self.events: list[tuple[float, str, str]] = []   # (monotonic, status, message) changes
        self._calls: queue.Queue = queue.Queue()
        self._param_clients: dict = {}
        self._ready = threading.Event()
        self._running = True
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="closed-loop-recorder",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(60):
            raise DriveError("the recorder did not start within 60 s")
        if self._error is not None:
            raise DriveError(f"the recorder did not start: {self._error!r}")

    def _main(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        try:
            self.ns.enter_thread()
            try:
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), PRIORITY)
            except OSError:
                pass
            self.ctx = Context()
            rclpy.init(context=self.ctx, domain_id=self.domain_id)
            self.node = rclpy.create_node(f"opm_closed_loop_{os.getpid()}", context=self.ctx)
            self.executor = SingleThreadedExecutor(context=self.ctx)
            self.executor.add_node(self.node)
            # wakes the executor for a call (run) or the end (close): no polling, which in
            # the emulated vcan0 VM cost this process a third of a CPU
            self._wake = self.node.create_guard_condition(lambda: None)
            self._subscribe()
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while self._running:
                while not self._calls.empty():
                    fn, done = self._calls.get()
                    try:
                        done.set_result(fn())
                    except BaseException as exc:  # handed to the caller
                        done.set_exception(exc)
                self.executor.spin_once(timeout_sec=0.5)
        finally:
            self.node.destroy_node()
            self.executor.shutdown()
            rclpy.shutdown(context=self.ctx)

    def _subscribe(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped
        from nav_msgs.msg import Odometry
        from nav_msgs.msg import Path as PathMsg
        from trajectory_msgs.msg import MultiDOFJointTrajectory

        from ..ros.convert import (quaternion_to_yaw, time_from_msg,
                                   time_ns_from_msg as ns_of, trajectory_arrays)
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        from ..ros.qos import LATCHED
        # Best effort: this process is not one of the prioritised nodes, and a reliable
        # reader that falls behind can hold up the nodes' reliable writers (Fast DDS blocks
        # a full writer history up to max_blocking_time, 100 ms); with reliable readers here
        # about half the drives ended in a stale-input stop on this shared machine, with best
        # effort none of the next ones did. A sample lost shows as a gap (sample_gaps).
        # On simulated time (reliable) a writer held up holds up the lockstep, not the
        # car: there the samples are reliable (best effort, two drives side by side lost
        # 3-6 % of them).
        SAMPLES = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE if self.reliable
                             else ReliabilityPolicy.BEST_EFFORT)
        n = self.node

        def on_traj(msg):
            try:
                cols = trajectory_arrays(msg)
            except ValueError:
                return
            with self.lock:
                self.trajectories.append((time.monotonic(), time_from_msg(msg.header.stamp),
                                          cols))

        def on_truth(m):
            p, tw = m.pose.pose, m.twist.twist
            self.truth.append((ns_of(m.header.stamp), p.position.x, p.position.y,
                               quaternion_to_yaw(p.orientation), tw.linear.x, tw.linear.y,
                               tw.angular.z))

        def on_diag(msg):
            now = time.monotonic()
            with self.lock:
                for s in msg.status:
                    d = {kv.key: kv.value for kv in s.values}
                    d["_message"] = s.message
                    old = self.diag.get(s.name, {}).get("_message")
                    self.diag[s.name] = d
                    if old != s.message:
                        self.events.append((now, s.name, s.message))

        n.create_subscription(MultiDOFJointTrajectory, topics.TRAJECTORY, on_traj, LATCHED)
        n.create_subscription(Odometry, topics.GROUND_TRUTH, on_truth, SAMPLES)
        n.create_subscription(AccelStamped, topics.GROUND_TRUTH_ACCEL, lambda m: self.accel.
                              __setitem__(ns_of(m.header.stamp), (m.accel.linear.x,
                                                                  m.accel.linear.y)), SAMPLES)
        n.create_subscription(AccelStamped, topics.GROUND_TRUTH_JERK, lambda m: self.jerk.
                              __setitem__(ns_of(m.header.stamp), (m.accel.linear.x,
                                                                  m.accel.linear.y)), SAMPLES)
        n.create_subscription(AccelStamped, topics.ESTIMATED_ACCEL, lambda m: self.est_accel.
                              append((time_from_msg(m.header.stamp), m.accel.linear.x,
                                      m.accel.linear.y)), SAMPLES)
        n.create_subscription(AccelStamped, topics.ESTIMATED_JERK, lambda m: self.est_jerk.
                              append((time_from_msg(m.header.stamp), m.accel.linear.x,
                                      m.accel.linear.y)), SAMPLES)
        n.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diag, 50)
        # made now, not when the drive starts: a new endpoint then is discovery work for
        # every node at the moment that matters
        self._path_pub = n.create_publisher(PathMsg, topics.REFERENCE_PATH, LATCHED)
        from rcl_interfaces.srv import SetParametersAtomically
        self._param_clients[topics.PREFERENCE_NODE] = n.create_client(
            SetParametersAtomically, f"/{topics.PREFERENCE_NODE}/set_parameters_atomically")
        from std_srvs.srv import Trigger
        self._param_clients[topics.PLANNER_NODE] = n.create_client(
            SetParametersAtomically, f"/{topics.PLANNER_NODE}/set_parameters_atomically")
        self._engage = n.create_client(Trigger, topics.private(topics.CAN_BRIDGE_NODE,
                                                               topics.ENGAGE))
        self._lane = {d: n.create_client(Trigger, topics.private(topics.LANE_CHANGE_NODE, name))
                      for d, name in (("left", topics.CHANGE_LEFT),
                                      ("right", topics.CHANGE_RIGHT))}

    def sim_now(self) -> float:
        """The newest ground-truth stamp, s (simulated time under sim time; 0 before any)."""
        truth = self.truth
        return truth[-1][0] * 1e-9 if truth else 0.0

    def set_preset(self, preset: str, timeout: float = 30.0) -> tuple[bool, str]:
        """The passenger's request: the preference node's preset parameter, by the
        set_parameters_atomically service (as `python -m opm_control.pref` sends it).
        (accepted, reason)."""
        from ..preference import PRESET_KEY
        return self.set_param(topics.PREFERENCE_NODE, PRESET_KEY, preset, timeout)

    def set_param(self, node: str, name: str, value, timeout: float = 30.0) -> tuple[bool, str]:
        """One parameter of a node, by its set_parameters_atomically service: (accepted,
        reason)."""
        from rcl_interfaces.srv import SetParametersAtomically
        from rclpy.parameter import Parameter
        client = self._param_clients.get(node)
        if client is None:
            client = self._param_clients[node] = self.run(lambda: self.node.create_client(
                SetParametersAtomically, f"/{node}/set_parameters_atomically"))
        deadline = time.monotonic() + timeout
        while not self.run(lambda: client.service_is_ready()):
            if time.monotonic() > deadline:
                raise DriveError(f"{client.srv_name} is not available")
            time.sleep(0.05)
        req = SetParametersAtomically.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()])
        future = self.run(lambda: client.call_async(req))
        while not future.done():
            if time.monotonic() > deadline:
                raise DriveError(f"no answer from {client.srv_name} within {timeout:g} s")
            time.sleep(0.01)
        res = future.result().result
        return bool(res.successful), str(res.reason)

    def _trigger(self, client, timeout: float, wait_ready: bool) -> tuple[bool, str]:
        """A std_srvs/Trigger call: (success, message). wait_ready: wait (within timeout)
        for the service to appear, else it must be there now."""
        from std_srvs.srv import Trigger
        deadline = time.monotonic() + timeout
        while not self.run(lambda: client.service_is_ready()):
            if not wait_ready or time.monotonic() > deadline:
                raise DriveError(f"{client.srv_name} is not available")
            time.sleep(0.05)
        future = self.run(lambda: client.call_async(Trigger.Request()))
        while not future.done():
            if time.monotonic() > deadline:
                raise DriveError(f"no answer from {client.srv_name} within {timeout:g} s")
            time.sleep(0.01)
        res = future.result()
        return bool(res.success), str(res.message)

    def engage(self, timeout: float = 30.0) -> tuple[bool, str]:
        """can_bridge's engage service (std_srvs/Trigger): (engaged, its message)."""
        return self._trigger(self._engage, timeout, wait_ready=True)

    def change_lane(self, direction: str, timeout: float = 30.0) -> tuple[bool, str]:
        """A lane change request to the lane_change node (~/change_left or ~/change_right,
        std_srvs/Trigger): (accepted, its message)."""
        return self._trigger(self._lane[direction], timeout, wait_ready=False)

    def run(self, fn, timeout: float = 15.0):
        """fn() in the recorder's thread (its sockets belong to the namespace)."""
        done: Future = Future()
        self._calls.put((fn, done))
        self._wake.trigger()
        return done.result(timeout)

    def publish_route(self, x: np.ndarray, y: np.ndarray) -> None:
        from ..ros.convert import xy_to_path
        yaw = np.arctan2(np.diff(y, append=2 * y[-1] - y[-2]),
                         np.diff(x, append=2 * x[-1] - x[-2]))
        self.run(lambda: self._path_pub.publish(xy_to_path(
            x, y, yaw, self.node.get_clock().now().to_msg(), "map")))

    def status(self, name: str) -> dict[str, str]:
        with self.lock:
            return dict(self.diag.get(name, {}))

    def close(self) -> None:
        self._running = False
        wake = getattr(self, "_wake", None)
        if wake is not None:
            wake.trigger()
        self._thread.join(timeout=15)


# -- inputs -----------------------------------------------------------------------------------
def _config(name: str) -> Path:
    """A file under config/ as the nodes will read it (see _checkout_prefix)."""
    if (PACKAGE_PARENT / "package.xml").is_file() and (PACKAGE_PARENT / "config").is_dir():
        return PACKAGE_PARENT / "config" / name
    return config_path(name)


def _resolve_opm(opm) -> tuple[OPM, str]:
    """(the OPM, the preset name or 'custom')."""
    if isinstance(opm, str):
        presets = load_presets(_config("opm_presets.yaml"))
        if opm not in presets:
            raise ValueError(f"unknown preset {opm!r} (presets: {', '.join(sorted(presets))})")
        return presets[opm].opm, opm
    if isinstance(opm, OPM):
        return opm, "custom"
    if isinstance(opm, Mapping):
        return OPM.create(**opm), "custom"
    return OPM.from_sequence(list(opm)), "custom"


def _route_path(route_file: str | os.PathLike) -> Path:
    path = Path(route_file)
    if not path.is_absolute() and not path.exists():
        path = _config("routes") / path
    if not path.is_file():
        raise FileNotFoundError(f"route file {route_file}: not found (relative names are under "
                                f"{_config('routes')})")
    return path.resolve()


def _route_points(path: Path) -> tuple[np.ndarray, np.ndarray, bool]:
    """The route's points, and whether the planner may take them on /planning/reference_path
    (a Path carries no speed limits: only when none is below the planner's cap v_max_kmh)."""
    from ..planning.route import load_route_csv
    x, y, lim = load_route_csv(path)
    doc = yaml.safe_load(_config("params.yaml").read_text(encoding="utf-8"))
    v_max = float(doc["planner"]["ros__parameters"]["v_max_kmh"]) / 3.6
    return x, y, lim is None or bool(np.all(lim >= v_max - 1e-9))


def _start_pose(path: Path) -> tuple[float, float, float]:
    """The smoothed route's first point and heading: where the planner's path starts."""
    from ..planning.route import Route
    route = Route.from_csv(path, closed=False)
    return float(route.x[0]), float(route.y[0]), float(route.heading[0])


def _write_variant(src: Path, dst: Path, edits: Callable[[dict], None]) -> Path:
    """A copy of the YAML file src with edits applied (comments are not kept)."""
    doc = yaml.safe_load(src.read_text(encoding="utf-8"))
    edits(doc)
    dst.write_text("# written by opm_control.tools.closed_loop from "
                   f"{src}\n" + yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return dst


def _env(work: Path, domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_LOG_DIR"] = str(work / "ros_log")
    env["ROS_HOME"] = str(work / "ros_home")
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env.update(THREAD_LIMITS)
    # the nodes run the same opm_control as this process imported
    env["PYTHONPATH"] = os.pathsep.join(
        [str(PACKAGE_PARENT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        prefixes.insert(0, sys.prefix)
    checkout = _checkout_prefix(work)
    if checkout is not None:
        prefixes.insert(0, str(checkout))
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes)
    return env


def _checkout_prefix(work: Path) -> Path | None:
    """An ament prefix in work whose opm_control share is this source checkout, or None when
    opm_control was not imported from a checkout.

    The nodes run the code this process imported (PYTHONPATH); without this they would read
    config/ from the share directory of the first prefix on AMENT_PREFIX_PATH, an installed
    copy that may be older than the checkout's code (until `make install`)."""
    if not ((PACKAGE_PARENT / "package.xml").is_file() and (PACKAGE_PARENT / "config").is_dir()):
        return None
    prefix = work / "ament_prefix"
    index = prefix / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True, exist_ok=True)
    (index / "opm_control").touch()
    share = prefix / "share" / "opm_control"
    if not share.is_symlink():
        share.symlink_to(PACKAGE_PARENT, target_is_directory=True)
    return prefix


def write_turn_route(path: str | os.PathLike, straight_m: float = 60.0, radius_m: float = 30.0,
                     clothoid_m: float = 10.0, angle_deg: float = 90.0,
                     spacing_m: float = 1.0) -> Path:
    """A short route CSV: a straight, a turn (clothoid - arc - clothoid, positive left) and a
    straight again (the defaults: 177 m, a 90 degree left turn of radius 30 m)."""
    from ..planning import routes
    pieces = (routes.straight(straight_m) + routes.turn(angle_deg, radius_m, clothoid_m)
              + routes.straight(straight_m))
    pts = routes.sample(routes.integrate(pieces), spacing_m)
    path = Path(path)
    lines = [f"# {straight_m:g} m, {angle_deg:g} deg turn of R {radius_m:g} m "
             f"({clothoid_m:g} m clothoids), {straight_m:g} m; opm_control.tools.closed_loop",
             "# x_m,y_m"]
    lines += [f"{x:.4f},{y:.4f}" for x, y in zip(pts["x"], pts["y"])]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def truncate_route(src: str | os.PathLike, dst: str | os.PathLike, length_m: float) -> Path:
    """The first length_m of a route CSV (by the chords of its points), speed limits kept."""
    from ..planning.route import load_route_csv
    x, y, lim = load_route_csv(_route_path(src))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    n = int(np.searchsorted(s, length_m, side="right"))
    rows = [f"{a:.4f},{b:.4f}" + ("" if lim is None else f",{c:.4f}")
            for a, b, c in zip(x[:n], y[:n], lim[:n] if lim is not None else x[:n])]
    dst = Path(dst)
    dst.write_text(f"# the first {s[n - 1]:.0f} m of {Path(src).name}\n" + "\n".join(rows)
                   + "\n", encoding="utf-8")
    return dst


# -- metrics ----------------------------------------------------------------------------------
def _take_records(rec: _Recorder, work: Path) -> str:
    """The ground truth and the estimates from the nodes' own CSV records (record_file), in
    place of what the recorder received over DDS: a subscriber in a busy process lost 5-27 %
    of the samples, in runs of up to 2 s, with two drives side by side. Which was used."""
    truth_f, est_f = work / TRUTH_CSV, work / ESTIMATES_CSV
    if not (truth_f.is_file() and est_f.is_file()):
        return "dds (no node records)"
    tr = np.loadtxt(truth_f, delimiter=",", skiprows=1, ndmin=2)
    es = np.loadtxt(est_f, delimiter=",", skiprows=1, ndmin=2)
    if len(tr) < 3:
        return "dds (node records empty)"
    ns = np.round(tr[:, 0] * 1e9).astype(np.int64)
    rec.truth = [(int(k), *row[1:7]) for k, row in zip(ns, tr)]
    rec.accel = {int(k): (row[7], row[8]) for k, row in zip(ns, tr)}
    rec.jerk = {int(k): (row[9], row[10]) for k, row in zip(ns, tr)}
    with open(truth_f, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    if "t_model" in header:    # mock_vehicle's record since the wall-clock drives
        col = header.index("t_model")
        rec.model_t = {int(k): float(row[col]) for k, row in zip(ns, tr)}
    rec.est_accel = [(row[0], row[1], row[2]) for row in es]
    rec.est_jerk = [(row[0], row[3], row[4]) for row in es]
    return "node records"


def _merge_recordings(work: Path) -> dict:
    """The nodes' MCAP files of a drive merged into work/DRIVE_MCAP (tools/recording.py):
    its path, the message count per topic, and the inputs that were cut short (a node
    killed before it finished its file) or missing."""
    from . import recording
    inputs = sorted(p for p in work.glob("*.mcap") if p.name != recording.DRIVE_MCAP)
    out = work / recording.DRIVE_MCAP
    counts, truncated = recording.merge(inputs, out)
    return {"file": str(out), "inputs": [p.name for p in inputs], "truncated": truncated,
            "messages": sum(counts.values()), "topics": counts}


def _timing(work: Path, t_end: float, command_timeout_s: float,
             period_s: float) -> dict:
    """The loops' timing over the engaged drive, from the nodes' own records (the same code on
    both time bases; on simulated time the periods and ages are simulated time, the compute
    times wall time): the bridge's record (can_bridge.csv: at every 100 Hz tick the age of
    the newest command, the interval since the tick before, engaged) from its first engaged
    tick to t_end (the drive's end, before the nodes are stopped: a stop at shutdown is no
    miss), the controller's (estimates.csv: the step's time and compute time) over the same
    span. A missed deadline: an engaged tick whose command is older than the safety layer's
    command_timeout_s (the bridge stops the car at the first)."""
    br_f, est_f = work / BRIDGE_CSV, work / ESTIMATES_CSV
    if not (br_f.is_file() and est_f.is_file()):
        return {}
    br = np.loadtxt(br_f, delimiter=",", skiprows=1, ndmin=2)
    es = np.loadtxt(est_f, delimiter=",", skiprows=1, ndmin=2)
    if len(br) == 0 or br.shape[1] < 4 or len(es) < 2:
        return {}
    engaged = np.nonzero(br[:, 3] > 0.5)[0]
    if len(engaged) == 0:
        return {"command_deadline_misses": None, "timing_span_s": 0.0}
    t0 = float(br[engaged[0], 0])
    tick = (br[:, 0] >= t0) & (br[:, 0] <= t_end)
    eng = tick & (br[:, 3] > 0.5)
    age, interval = br[eng, 1], br[tick, 2]
    interval = interval[np.isfinite(interval)]
    step = (es[:, 0] >= t0) & (es[:, 0] <= t_end)
    ctl_period = np.diff(es[step, 0]) * 1e3

    def q(a, p):
        return round(float(np.percentile(a, p)), 3) if len(a) else math.nan

    def mx(a):
        return round(float(np.max(a)), 3) if len(a) else math.nan
    out = {"timing_span_s": round(float(min(t_end, br[-1, 0]) - t0), 1),
           "bridge_ticks": int(np.sum(tick)),
           "command_age_ms_p50": q(age, 50), "command_age_ms_p99": q(age, 99),
           "command_age_ms_max": mx(age),
           "command_deadline_ms": command_timeout_s * 1e3,
           "command_deadline_misses": int(np.sum(age > command_timeout_s * 1e3)),
           "can_jitter_ms_p99": q(np.abs(interval - period_s * 1e3), 99),
           "can_period_ms_max": mx(interval),
           "controller_period_ms_p99": q(ctl_period, 99),
           "controller_period_ms_max": mx(ctl_period)}
    if es.shape[1] > 5:
        step_us = es[step, 5]
        out.update(controller_step_us_p99=q(step_us, 99), controller_step_us_max=mx(step_us))
    return out


def _lockstep_timeouts(sim_status: Mapping[str, str]) -> dict[str, int]:
    """mock_vehicle's count of lockstep waits that timed out, per peer."""
    return {k[len("lockstep_timeouts_"):]: int(v) for k, v in sim_status.items()
            if k.startswith("lockstep_timeouts_")}


# -- the drive --------------------------------------------------------------------------------
def run_drive(route_file: str | os.PathLike, opm, *, imu_noise: float | None = None,
              mass_factor: float | None = None, extra_delay: float | None = None,
              timeout_s: float, work_dir: str | os.PathLike, name: str | None = None,
              calibration_s: float = 2.0, settle_s: float = 3.0,
              start_timeout_s: float = 90.0, sim_time: bool = True,
              real_time_factor: float = DEFAULT_REAL_TIME_FACTOR,
              bus: Mapping[str, str] | None = None, netns: bool | None = None,
              preference_change: tuple[float, str] | None = None,
              lane_change: tuple[float, str] | None = None,
              lane_change_at_s: tuple[float, str] | None = None,
              lane_change_node: bool = False,
              lockstep_timeout_s: float = 1.0,
              preload: bool = False, priority: bool = True, fifo: bool | None = None,
              node_params: Mapping[str, Mapping[str, object]] | None = None,
              mcap: bool = False,
              log: Callable[[str], None] | None = None) -> dict:
    """Drive route_file under opm (a preset name, an OPM, five values in FIELDS order or a
    mapping of them) with every node a separate process; return the metrics (module doc).

    sim_time: every node on the simulated time of mock_vehicle's /clock in lockstep (the
    default); False: every node on the wall clock, the real-time drive.
    real_time_factor: under sim_time, the most simulated seconds per wall-clock second once
    the plan is there (until then at most STARTUP_REAL_TIME_FACTOR).
    bus, netns: neither given, the network is the first usable of
    opm_control/tools/network.py (or $OPM_DRIVE_NETWORK): a namespace of the drive's own
    (root), else socketcan on vcan0, else udp_loopback (no privileges); ``network`` in the
    result names it and says why. netns True: a namespace (Unavailable without root); bus:
    python-can interface and channel (default udp_multicast in the namespace); netns False
    with a bus runs the nodes in this process's network (the vcan0 VM), without one on
    udp_loopback.
    preference_change: (seconds of simulated time after the plan, preset name): the
    passenger's request to the preference node during the drive.
    lane_change: (seconds of simulated time after the plan, 'left' or 'right'), or
    lane_change_at_s: (arc length of the route, m, the car's position; direction): a lane
    change request to the lane_change node, which then runs too (module doc).
    lane_change_node: the lane_change node runs, and gives the planner its path, without a
    lane change request too (the launch file's arrangement: every node of the stack).
    lockstep_timeout_s: wall-clock seconds mock_vehicle waits for a peer (longer in the VM).
    preload: the nodes are forked from one process that has imported them all (_Launcher: in
    the emulated vcan0 VM the imports are most of a node's start-up), not started one by one.
    priority: mock_vehicle, can_bridge and controller at nice -10 (REAL_TIME); False: all
    alike (in the VM, where nothing else runs and the lockstep makes slowness harmless, their
    priority starved the planner's start-up and solves).
    fifo: the nodes of REAL_TIME also SCHED_FIFO at FIFO_PRIORITY (None: on the wall clock
    when priority, not on simulated time, where the lockstep makes slowness harmless).
    node_params: more ROS parameters by node name, over run_drive's own (e.g. the planner's
    prebuild_nlps false in the VM).
    timeout_s: wall-clock seconds the drive may take from the plan's arrival to rest.
    extra_delay: s of actuator dead time in the mock (the controller is not told).
    Raises Unavailable (no network namespace here), DriveError (the stack did not come up: no engagement, no plan, a
    node died before the drive, a refused preference); a drive that starts but does not end
    well returns its metrics with ``outcome`` saying why."""
    say = log or (lambda _m: None)
    if extra_delay is not None and not extra_delay >= 0.0:
        raise ValueError(f"extra_delay: must be >= 0 s, got {extra_delay}")
    the_opm, preset_name = _resolve_opm(opm)
    new_opm = None
    if preference_change is not None:
        new_opm, _ = _resolve_opm(preference_change[1])
    route = _route_path(route_file)
    work = Path(work_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    x0, y0, yaw0 = _start_pose(route)
    domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"     # the recorder's DDS too
    env = _env(work, domain_id)
    auto = bus is None and netns is None
    if auto:
        net = network.choose(domain_id)
    elif bus is None:
        net = network.make("netns" if netns else "udp_loopback", domain_id, "asked for")
    else:
        net = network.DriveNetwork("netns" if netns is not False else "host",
                                   bus["interface"], bus["channel"], "asked for")
    bus = dict(net.bus)
    clock_params = {"use_sim_time": "true"} if sim_time else {}
    use_fifo = (not sim_time and priority) if fifo is None else bool(fifo and priority)
    if use_fifo and not preload and shutil.which("chrt") is None:
        use_fifo = False

    mock_params = dict(bus, initial_x=x0, initial_y=y0, initial_yaw=yaw0,
                       ground_truth_rate_hz=SAMPLE_HZ, diagnostics_period=0.5,
                       actuator_delay_s=float(extra_delay or 0.0))
    if sim_time:
        mock_params.update(publish_clock="true", lockstep="true",
                           real_time_factor=min(float(real_time_factor),
                                                STARTUP_REAL_TIME_FACTOR),
                           lockstep_timeout_s=float(lockstep_timeout_s),
                           lockstep_expect="can_bridge,controller")
    ctl_params: dict = dict(clock_params, diagnostics_period=0.2,
                            record_file=str(work / ESTIMATES_CSV))
    mock_params["record_file"] = str(work / TRUTH_CSV)
    if imu_noise is not None or (mass_factor is not None and mass_factor != 1.0):
        def vehicle_edits(doc):
            if imu_noise is not None:
                doc["sensors"]["imu"]["accel_noise_std_mps2"] = float(imu_noise)
            if mass_factor is not None:
                ch = doc["chassis"]
                ch["mass_kg"] = float(ch["mass_kg"]) * float(mass_factor)
                ch["yaw_inertia_kgm2"] = float(ch["yaw_inertia_kgm2"]) * float(mass_factor)
        mock_params["vehicle_yaml"] = str(_write_variant(
            _config("vehicle.yaml"), work / "vehicle_true.yaml", vehicle_edits))
    if imu_noise is not None:
        def controller_edits(doc):    # the estimator knows its sensor (as control/sim.py)
            doc["estimator"]["accel_noise_mps2"] = max(float(imu_noise), 1e-3)
        ctl_params["controller_config"] = str(_write_variant(
            _config("controller.yaml"), work / "controller.yaml", controller_edits))
    # on simulated time the bridge engages by itself (the lockstep waits for it); on the wall
    # clock the recorder engages it once the stack has settled (see the sequence above)
    bridge_params = dict(bus, **clock_params, auto_engage="true" if sim_time else "false",
                         diagnostics_period=0.5,
                         record_file=str(work / BRIDGE_CSV),
                         initial_preset=preset_name if preset_name != "custom" else "road_test")
    route_x, route_y, by_path = _route_points(route)
    lane_request = lane_change or lane_change_at_s
    if lane_change is not None and lane_change_at_s is not None:
        raise ValueError("lane_change and lane_change_at_s: one of them")
    if lane_request is not None and lane_request[1] not in ("left", "right"):
        raise ValueError(f"lane change direction: 'left' or 'right', got {lane_request[1]!r}")
    with_lane = lane_request is not None or lane_change_node
    if with_lane:
        if not by_path:
            raise Unsupported("the lane_change node needs a route without speed limits below "
                              "the planner's cap (the path goes by /planning/reference_path)")
        by_path = False     # the lane_change node publishes the path; the OPM triggers the plan
    # the route goes to the planner once the car is engaged and calibrated: on
    # /planning/reference_path, or (speed limits) by its writable route_file; with the
    # lane_change node, the OPM is the trigger (the preference node starts last)
    planner_params = dict(clock_params, route_file="", closed="false", end="stop",
                          diagnostics_period=0.5)
    lane_params = dict(clock_params, route_file=str(route), diagnostics_period=0.5)
    # The preference node keeps the wall clock even under sim_time: it has nothing on a clock
    # but the stamp of its /diagnostics, and /clock would cost it a callback per step.
    pref_params: dict = dict(preset=preset_name, restore_last="false",
                             state_file=str(work / "preference.yaml"))
    if preset_name == "custom":
        pref_params.update(the_opm.as_dict())
    if mcap:
        # recorded, on the drive's time base with the others (the OPM's publication is when
        # the recording's metrics take the change of preference)
        pref_params.update(clock_params)
    result: dict = {"name": name or f"{route.stem}-{preset_name}", "route": route.name,
                    "opm": the_opm.as_dict(), "preset": preset_name,
                    "imu_noise": imu_noise, "mass_factor": mass_factor,
                    "extra_delay": extra_delay, "work_dir": str(work),
                    "time_base": "simulated, lockstep" if sim_time else "wall clock",
                    "bus": f"{bus['interface']} {bus['channel']}",
                    "network": {"kind": net.kind, "why": net.why,
                                "euid": os.geteuid()}}

    t_begin = time.monotonic()
    try:
        ns = NetNamespace.create(prefix="opm_cl_") if net.netns else _HostNetwork()
    except Unavailable as exc:
        if not auto:
            raise
        net = network.choose(domain_id, skip_netns=str(exc))    # root, but no namespaces
        ns = _HostNetwork()
        for params in (mock_params, bridge_params):
            params.update(net.bus)
        result["bus"] = f"{net.interface} {net.channel}"
        result["network"].update(kind=net.kind, why=net.why)
    result["netns"] = ns.name
    procs: list[_Proc] = []
    rec: _Recorder | None = None
    rec_tap = None
    launcher: _Launcher | None = None

    def start(node: str, params: dict) -> _Proc:
        if mcap:        # the node's own recording, merged into DRIVE_MCAP after the drive
            params = dict(params, mcap_file=str(work / f"{node}.mcap"))
        ros_args = ["--ros-args"]
        for k, v in {**params, **(node_params or {}).get(node, {})}.items():
            ros_args += ["-p", f"{k}:={v if v != '' else repr('')}"]   # YAML '': empty string
        # root raises the real-time nodes; an ordinary user may not (then all alike)
        rt = priority and node in REAL_TIME and os.geteuid() == 0
        prio = FIFO_PRIORITY.get(node, 0) if rt and use_fifo else 0
        if launcher is not None:
            p = _Proc(node, ros_args, env, work, PRIORITY if rt else None, launcher=launcher,
                      fifo=prio)
        else:
            chrt = ["chrt", "-f", str(prio)] if prio else []
            args = ns.exec_prefix + chrt + (NICE if rt else []) + [
                sys.executable, "-m", f"opm_control.nodes.{node}", *ros_args]
            p = _Proc(node, args, env, work, PRIORITY if rt else None, fifo=prio)
        procs.append(p)
        return p

    def check_alive(what: str) -> None:
        dead = [p for p in procs if not p.alive()]
        if dead:
            raise DriveError(f"{', '.join(p.name for p in dead)} exited while waiting for "
                             f"{what}:\n" + "\n".join(f"--- {p.name} ---\n{p.tail()}"
                                                      for p in dead))

    def wait(cond: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return
            check_alive(what)
            time.sleep(0.05)
        raise DriveError(f"timed out after {timeout:.0f} s waiting for {what}\n" + "\n".join(
            f"--- {p.name} ---\n{p.tail(1500)}" for p in procs))

    def now() -> float:
        """The drive's clock: simulated time under sim_time, else the wall clock."""
        return rec.sim_now() if sim_time else time.monotonic()

    def pause(seconds: float, what: str) -> None:
        """seconds of the drive's clock (simulated: as fast as the stack runs)."""
        t_end = now() + seconds
        wait(lambda: now() >= t_end, start_timeout_s + seconds / min(real_time_factor, 1.0),
             what)

    def planner_says(what: str) -> Callable[[], bool]:
        return lambda: what in rec.status("planner: velocity profile").get("_message", "")

    try:
        if preload:
            launcher = _Launcher(["mock_vehicle", "controller", "can_bridge", "planner",
                                  "preference"]
                                 + (["lane_change"] if with_lane else []),
                                 env, work, ns.exec_prefix)
        rec = _Recorder(ns, domain_id, reliable=sim_time)
        if mcap:
            # what the bench itself publishes (the route, without the lane_change node)
            from ..ros.mcap_tap import McapTap
            rec_tap = McapTap(work / "bench.mcap", lambda: int(
                (rec.sim_now() if sim_time else time.time()) * 1e9))
            rec.run(lambda: rec_tap.tap_publisher(rec._path_pub))
        if launcher is not None:
            launcher.wait_ready(start_timeout_s)
            say(f"[{result['name']}] the launcher has imported the nodes")
        start("mock_vehicle", mock_params)
        start("controller", ctl_params)
        if sim_time:
            # on simulated time with the others: the simulated time creeps until the bridge
            # and the controller are up (mock_vehicle lockstep_expect), whatever their order
            start("can_bridge", bridge_params)
        start("planner", planner_params)
        if with_lane:
            start("lane_change", lane_params)
        if not sim_time:
            start("can_bridge", bridge_params)
        if not with_lane:
            start("preference", pref_params)
        say(f"[{result['name']}] nodes starting in {ns.name} ({result['time_base']}, "
            f"{result['bus']})")
        wait(lambda: bool(rec.status("mock_vehicle: sim")) and bool(
            rec.status("controller: tracking")) and bool(rec.status("can_bridge: safety")),
            start_timeout_s, "mock_vehicle, controller and can_bridge to come up")
        wait(planner_says("waiting for the OPM" if with_lane else "waiting for a route"),
             start_timeout_s, "the planner to come up" + ("" if with_lane else " with the OPM"))
        if with_lane:
            wait(lambda: bool(rec.status(f"{topics.LANE_CHANGE_NODE}: lanes")),
                 start_timeout_s, "the lane_change node to come up")
        if sim_time:
            wait(lambda: rec.status("can_bridge: safety").get("state") == "engaged",
                 start_timeout_s, "the bridge to engage (auto_engage)")
        else:
            # every node is up: settle (a participant's discovery work goes on for 1-3 s
            # after it joined, docs/architecture.md "Timing"), then engage by the service
            pause(settle_s, "the stack to settle")
            # (its answer is the engagement: a stop right after it is the drive's to report,
            # as any later one)
            engage_deadline = time.monotonic() + start_timeout_s
            while True:
                check_alive("the bridge to engage")
                try:
                    ok, why = rec.engage()
                except DriveError:
                    check_alive("the bridge to engage")     # a dead bridge says why
                    raise
                if ok:
                    break
                if time.monotonic() > engage_deadline:
                    raise DriveError(f"the bridge refused to engage for {start_timeout_s:.0f} "
                                     f"s: {why}")
                time.sleep(0.2)
        result["startup_s"] = round(time.monotonic() - t_begin, 1)
        say(f"[{result['name']}] engaged after {result['startup_s']} s; OPM {the_opm}")
        pause(calibration_s, "the estimator's calibration at standstill")
        if by_path:
            rec.publish_route(route_x, route_y)
        elif with_lane:
            start("preference", pref_params)
        else:
            ok, why = rec.set_param(topics.PLANNER_NODE, "route_file", str(route))
            if not ok:
                raise DriveError(f"the planner refused route_file {route}: {why}")
        wait(lambda: bool(rec.trajectories), start_timeout_s, "the planned trajectory")
        t_traj, t_plan, cols = rec.trajectories[0]
        t0 = now()
        lockstep_before = _lockstep_timeouts(rec.status("mock_vehicle: sim"))
        planned = float(cols["t"][-1] - cols["t"][0])
        result["planned_time_s"] = planned
        result["nodes"] = [p.name for p in procs]
        if sim_time and real_time_factor > STARTUP_REAL_TIME_FACTOR:
            ok, why = rec.set_param("mock_vehicle", "real_time_factor", float(real_time_factor))
            if not ok:
                raise DriveError(f"mock_vehicle refused real_time_factor {real_time_factor}: "
                                 f"{why}")
        say(f"[{result['name']}] planned {planned:.1f} s; driving")

        outcome = "timeout"
        rest_since = None
        tracked = False         # the controller has reported tracking since the plan came
        change: dict | None = None
        lane: dict | None = None
        lane_route = None
        if lane_change_at_s is not None:
            from ..planning.route import Route
            lane_route = Route.from_csv(route, closed=False)
        deadline = t_traj + timeout_s
        while time.monotonic() < deadline:
            dead = [p.name for p in procs if not p.alive()]
            if dead:
                outcome = f"died: {', '.join(dead)}"
                break
            if preference_change is not None and change is None \
                    and now() - t0 >= preference_change[0]:
                n_plans = len(rec.trajectories)
                t_req = rec.sim_now() if sim_time else time.time()
                ok, reason = rec.set_preset(preference_change[1])
                if not ok:
                    raise DriveError(f"the preference node refused {preference_change[1]!r}: "
                                     f"{reason}")
                change = {"t": t_req, "preset": preference_change[1], "opm": new_opm,
                          "plans_before": n_plans, "cols": None}
                say(f"[{result['name']}] passenger chose {preference_change[1]} at "
                    f"{now() - t0:.1f} s")
            if lane_request is not None and lane is None and rec.truth:
                if lane_change is not None:
                    due = now() - t0 >= lane_change[0]
                else:
                    from ..planning.lane_change import locate
                    due = locate(lane_route, rec.truth[-1][1], rec.truth[-1][2], 0.0,
                                 0.0).s >= lane_change_at_s[0]
                if due:
                    n_plans = len(rec.trajectories)
                    t_req = rec.sim_now() if sim_time else time.time()
                    ok, message = rec.change_lane(lane_request[1])
                    lane = {"t": t_req, "direction": lane_request[1], "accepted": ok,
                            "message": message, "plans_before": n_plans, "cols": None}
                    say(f"[{result['name']}] lane change {lane_request[1]} requested at "
                        f"{now() - t0:.1f} s: {'accepted' if ok else 'refused'}: {message}")
            if lane is not None and lane["accepted"] and lane["cols"] is None \
                    and len(rec.trajectories) > lane["plans_before"]:
                _, lane["stamp"], lane["cols"] = rec.trajectories[lane["plans_before"]]
                lane["arrival"] = rec.sim_now() if sim_time else time.time()
            if change is not None and change["cols"] is None \
                    and len(rec.trajectories) > change["plans_before"]:
                _, change["stamp"], change["cols"] = rec.trajectories[change["plans_before"]]
                change["arrival"] = rec.sim_now() if sim_time else time.time()
            ctl = rec.status("controller: tracking")
            safety = rec.status("can_bridge: safety")
            if safety.get("state") not in (None, "engaged"):
                outcome = f"bridge {safety.get('state')}: {safety.get('reason', '')}"
                break
            mode, reason = ctl.get("mode"), ctl.get("stop_reason", "")
            tracked = tracked or mode == "tracking"
            # (a status from before the plan may still show a start-up stop: judge the
            # controller once it has tracked, or when it has not begun after 5 s)
            if (tracked or now() - t0 > 5.0) and \
                    mode in ("stopping", "stopped") and reason != "trajectory_end":
                outcome = f"controller {mode}: {reason}"
                break
            v = math.hypot(rec.truth[-1][4], rec.truth[-1][5]) if rec.truth else math.inf
            if v < REST_SPEED and now() - t0 > 3.0:
                rest_since = rest_since or now()
            else:
                rest_since = None
            if rest_since is not None and tracked and mode == "stopped" \
                    and reason == "trajectory_end":
                outcome = "rest_at_end"
                break
            if rest_since is not None and tracked and now() - rest_since > 3.0 \
                    and mode not in ("tracking", None):
                outcome = f"at rest, controller {mode} {reason}".strip()
                break
            time.sleep(0.05)
        pause(TAIL_S, "the last samples")
        result["outcome"] = outcome
        result["drive_wall_s"] = round(time.monotonic() - t_traj, 1)
        sim = rec.status("mock_vehicle: sim")
        tx = rec.status("can_bridge: tx")
        ctl = rec.status("controller: tracking")
        result["trajectories"] = len(rec.trajectories)
        result["controller_mode"] = ctl.get("mode")
        result["stop_reason"] = ctl.get("stop_reason")
        result["ground_truth_published"] = sim.get("ground_truth_published")
        result["sim_overruns"] = int(float(sim.get("overruns", "nan"))) \
            if sim.get("overruns") not in (None, "nan") else None
        if sim_time:
            result["real_time_factor_measured"] = sim.get("measured_real_time_factor")
            result["lockstep_timeouts"] = _lockstep_timeouts(sim)
            result["lockstep"] = {k: v for k, v in sim.items() if k in (
                "t", "steps", "clock_repeats", "lockstep_wait_s", "lockstep_answer_s")
                or k.startswith("lockstep_waits_")}
            # (a peer silent at its start-up, as the bridge joining DDS, is no harm)
            result["lockstep_timeouts_driving"] = {
                k: v - lockstep_before.get(k, 0) for k, v in result["lockstep_timeouts"].items()}
        result["controller_step_us_p99"] = ctl.get("step_us_p99")
        result["controller_late_measurements"] = ctl.get("late_measurements")
        result["controller_gc"] = {k: ctl.get(k) for k in (
            "gc_pause_ms_max", "gc_pause_max_generation", "gc_full_collections",
            "period_ms_max")}
        result["bridge_rx"] = {k: v for k, v in rec.status("can_bridge: rx").items()
                               if not k.startswith("_")}
        result["bridge_tx"] = {k: v for k, v in tx.items() if not k.startswith("_")}
        result["bridge_jitter_p99_ms"] = tx.get("jitter_p99_ms")
        result["events"] = [f"{t - t_traj:+.1f}s {n}: {m}" for t, n, m in rec.events
                            if n.startswith(("controller", "can_bridge: safety"))][-20:]
        result["scheduling"] = {p.name: p.scheduling() for p in procs}
        # the drive's end on the records' time base (the node clock): what comes after is
        # the stopping of the nodes
        t_end = rec.sim_now() if sim_time else time.time()
        if change is not None:
            result["preference_change"] = {
                "preset": change["preset"], "opm": change["opm"].as_dict(),
                "requested_s": change["t"] - t_plan,
                "new_plan": change["cols"] is not None,
                "new_plan_after_s": (change["arrival"] - change["t"]
                                     if change["cols"] is not None else None)}
        # the nodes are done: stopped before the metrics, which then have the CPU (in the
        # vcan0 VM the metrics' imports and projections took a minute beside them)
        _stop_all(procs)
        if rec_tap is not None:
            rec_tap.close()
            result["mcap"] = _merge_recordings(work)
        result["record"] = _take_records(rec, work)
        in_force = [(st, c) for _, st, c in rec.trajectories] if with_lane else None
        # (imported after the drive: the controller core imports scipy.stats and filterpy,
        # half a minute of start-up in the vcan0 VM)
        from ..control.config import ControllerConfig
        speed_scale = ControllerConfig.load(_config("controller.yaml")).speed_scale
        try:
            metrics = drive_metrics(rec, the_opm, cols, t_plan, change, speed_scale,
                                    in_force=in_force)
        except ValueError as exc:
            raise DriveError(str(exc)) from exc
        series = metrics.pop("_series", None)
        result.update(metrics)
        from ..can import COMMAND_KINDS, CanBridge
        from ..opm import preset
        from ..vehicle import LongitudinalMap, VehicleParams
        core = CanBridge.from_config(preset("road_test"), LongitudinalMap(
            VehicleParams.load(_config("vehicle.yaml"))), _config("can.yaml"))
        result.update(_timing(work, t_end, core.safety.cfg.command_timeout_s,
                              1.0 / max(core.codec.rate_hz(k) for k in COMMAND_KINDS)))
        if lane is not None:
            lane["requested_s"] = lane["t"] - t_plan
            lane["new_plan_after_s"] = (lane["arrival"] - lane["t"]
                                        if lane["cols"] is not None else None)
            result["lane_change"] = (lane_change_metrics(series, route, the_opm, lane)
                                     if series is not None else
                                     {k: lane[k] for k in ("direction", "accepted", "message")})
        elif lane_request is not None:
            result["lane_change"] = {"direction": lane_request[1], "accepted": False,
                                     "message": "not requested: the drive ended first"}
        if result.get("reached_end") and outcome != "rest_at_end" \
                and not outcome.startswith("at rest"):
            result["reached_end"] = False
        if series is not None:
            np.savez_compressed(work / "samples.npz", **series,
                                **{f"plan_{k}": v for k, v in cols.items()})
    finally:
        _stop_all(procs)
        if rec_tap is not None:
            rec_tap.close()
        if launcher is not None:
            launcher.close()
        if rec is not None:
            rec.close()
        ns.remove()
        result["pids"] = [p.proc.pid for p in procs]
        result["wall_s"] = round(time.monotonic() - t_begin, 1)
    (work / "result.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    return result
