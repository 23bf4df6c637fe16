"""Helpers for multi-process ROS tests: node processes, and a spun client node with waits."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

import opm_control

ROOT = Path(__file__).resolve().parent.parent
PACKAGE_PARENT = Path(opm_control.__file__).resolve().parent.parent


class NodeProcess:
    def __init__(self, args: list[str], name: str, env: dict | None = None):
        self.name = name
        run_dir = os.environ.get("OPM_TEST_RUN_DIR", tempfile.gettempdir())
        self.log = tempfile.NamedTemporaryFile(prefix=f"{name}_", suffix=".log", delete=False,
                                               dir=run_dir)
        if env is None:
            env = dict(os.environ)
            # the node runs the same opm_control as the test process imported
            env["PYTHONPATH"] = os.pathsep.join(
                [str(PACKAGE_PARENT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                        if p]])
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT,
                                     cwd=run_dir, start_new_session=True, env=env)

    def output(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, as Ctrl-C or `ros2 launch` would; SIGKILL the group if it will not go."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
            except ProcessLookupError:
                pass
        return self.proc.returncode


class ProcessGroup:
    def __init__(self):
        self._procs: list[NodeProcess] = []

    def node(self, module: str, *ros_args: str, params: dict | None = None,
             name: str | None = None) -> NodeProcess:
        """python -m opm_control.nodes.<module> --ros-args -p k:=v ..."""
        args = [sys.executable, "-m", f"opm_control.nodes.{module}", "--ros-args", *ros_args]
        for k, v in (params or {}).items():
            args += ["-p", f"{k}:={v}"]
        return self.start(args, name or module)

    def start(self, args: list[str], name: str, env: dict | None = None) -> NodeProcess:
        """Any command; env=None runs it with this process's environment and opm_control."""
        p = NodeProcess(args, name, env)
        self._procs.append(p)
        return p

    def stop_all(self) -> None:
        for p in reversed(self._procs):
            p.stop()


class ClientNode:
    """A test-side node spun in a thread; wait_for() polls a condition with a deadline."""

    def __init__(self, name: str = "opm_test_client"):
        self.node: Node = rclpy.create_node(name + f"_{os.getpid()}_{time.monotonic_ns() % 10**6}")
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self.node)
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self._running:
            self._executor.spin_once(timeout_sec=0.05)

    def call(self, srv_type, name: str, request, timeout: float = 15.0):
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {name} not available within {timeout} s")
            future = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not future.done():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no answer from {name} within {timeout} s")
                time.sleep(0.01)
            return future.result()
        finally:
            self.node.destroy_client(client)

    @staticmethod
    def wait_for(condition: Callable[[], bool], timeout: float = 15.0, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            time.sleep(0.02)
        raise TimeoutError(f"timed out after {timeout} s waiting for {what or condition}")

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=5.0)
        self._executor.remove_node(self.node)
        self.node.destroy_node()


class Latest:
    """Every message of a topic the client node receives, in order (thread-safe)."""

    def __init__(self, client: ClientNode, msg_type, topic: str, qos):
        self.lock = threading.Lock()
        self.msgs: list = []
        client.node.create_subscription(msg_type, topic, self._on, qos)

    def _on(self, msg) -> None:
        with self.lock:
            self.msgs.append(msg)

    def __len__(self) -> int:
        with self.lock:
            return len(self.msgs)

    def last(self):
        with self.lock:
            return self.msgs[-1]
