"""Start, spin and stop a node the same way in every executable."""
from __future__ import annotations

import gc
import sys
import threading
from typing import Callable

import rclpy
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node


class Record:
    """A node's own CSV record (its record_file parameter), written by a thread of its own.

    write() only appends the line to a list: the node's loops (the bridge's 100 Hz ticks,
    the mock's model steps, the controller's 50 Hz steps) never wait for the disk. An
    appending write on ext4 waits for the journal's commit when one is under way: measured
    here, with other work writing to the disk, the mock's and the bridge's loops stopped for
    180-240 ms at the same instant (the bridge's tick, the car's feedback, the controller's
    input: speed_stale). The writer thread takes what has come every FLUSH_S and writes it
    (the interpreter is free meanwhile); close() writes the rest, so a node that ends by
    SIGINT or SIGTERM leaves its whole record."""

    FLUSH_S = 0.1

    def __init__(self, path: str, header: str) -> None:
        self._f = open(path, "w", encoding="utf-8")
        self._f.write(header + "\n")
        self._f.flush()
        self._lines: list[str] = []
        self._lock = threading.Lock()           # the lines
        self._file_lock = threading.Lock()      # the file: one writer at a time
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._drain, name="record", daemon=True)
        self._thread.start()

    def write(self, line: str) -> None:
        with self._lock:
            self._lines.append(line)

    def _flush(self) -> None:
        with self._file_lock:
            with self._lock:
                lines, self._lines = self._lines, []
            if lines:
                self._f.write("".join(lines))
                self._f.flush()

    def _drain(self) -> None:
        while not self._done.wait(self.FLUSH_S):
            self._flush()

    def close(self) -> None:
        if self._done.is_set():
            return
        self._done.set()
        self._thread.join(timeout=5.0)
        self._flush()
        self._f.close()


def open_record(path: str, header: str) -> Record | None:
    """A node's own CSV record (Record); None for an empty path."""
    if not path:
        return None
    return Record(path, header)


def freeze_heap() -> None:
    """Collect, then keep what exists now out of the cyclic GC (gc.freeze). run() does it once
    the node is built; a node that starts threads with deadlines in its constructor (the CAN
    bridge's send loop, the mock's model loop) calls it before it starts them: the first full
    collection, 20-70 ms with every thread stopped, otherwise fell right after their first
    frames (measured: the mock's MDPS and pedal command timeouts at start-up on the wall
    clock). The collection in run() then has almost nothing left to walk."""
    gc.collect()
    gc.freeze()


def run(make_node: Callable[[], Node], args: list[str] | None = None, threads: int = 1) -> int:
    """rclpy.init, build the node, spin until SIGINT/SIGTERM or shutdown, clean up.
    Returns the process exit code (non-zero if the node failed to start).

    threads=1 (the default) spins a SingleThreadedExecutor: measured here, a callback costs
    about 0.45 ms with it against 1.1 ms with a MultiThreadedExecutor, and a
    MultiThreadedExecutor of one thread busy-waits. Nodes that solve for long do it in a
    worker thread of their own (the planner), not in the executor."""
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    try:
        try:
            node = make_node()
        except Exception as exc:  # a node that cannot start says why, then exits non-zero
            rclpy.logging.get_logger("opm_control").fatal(f"cannot start: {exc}")
            return 1
        # What start-up built (modules, the DBC, models, gain tables) lives as long as the
        # process: keep it out of the cyclic GC, whose full collections otherwise walk it,
        # 20-70 ms with every thread stopped (measured in the controller, the bridge and the
        # mock): longer than the 50 ms feedback timeout of the CAN bridge.
        gc.collect()
        gc.freeze()
        executor = (SingleThreadedExecutor() if threads <= 1
                    else MultiThreadedExecutor(num_threads=threads))
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            tap = getattr(node, "mcap_tap", None)      # (ros/mcap_tap.open_tap)
            if tap is not None:
                tap.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
