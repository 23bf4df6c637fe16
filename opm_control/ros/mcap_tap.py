"""A node's own MCAP recording (its ``mcap_file`` parameter): every message it publishes, and,
in can_bridge, the CAN frames it receives and sends.

Why in the node and not a recorder on DDS: a subscriber in a busy process lost 5-27 % of the
samples (opm_control/tools/closed_loop.py, ``_take_records``); what a node records of its own
publications cannot be lost. ``opm_control/tools/recording.py`` merges the nodes' files of a
drive into one, in log-time order.

The file is an MCAP of the ROS 2 profile, as rosbag2 writes it: a channel per topic, CDR
payloads exactly as rclpy puts them on the wire (``rclpy.serialization.serialize_message``),
and ``ros2msg`` schemas, the message definition followed by those it uses (read from the
packages' ``share/<pkg>/msg/*.msg``). The CAN frames are ``can_msgs/msg/Frame`` (the schema of
ros2_socketcan, on its topic names ``from_can_bus`` / ``to_can_bus`` under ``/can``), encoded
by mcap_ros2's CDR writer: the raw frames, so a decoding can be redone from the file with the
DBC. The log time is the node's clock (simulated time under use_sim_time) at the publication.

As the CSV records (runner.Record), the node's loops only append to a list; a thread of the
tap's own serialises the messages and frames and writes them every FLUSH_S, so no loop waits
for the serialisation or the disk.
"""
from __future__ import annotations

import os
import re
import sys
import threading
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

from .. import topics

#: rosbag2's separator between a message definition and each one it depends on.
DEFINITION_SEPARATOR = "=" * 80
PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                        "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"})
#: The raw CAN frame, as ros2_socketcan's can_msgs defines it (can_msgs is not on PyPI).
CAN_FRAME_TYPE = "can_msgs/msg/Frame"
CAN_FRAME_DEFINITION = """\
std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
"""
CAN_DATA_BYTES = 8
#: Uncompressed bytes per chunk (rosbag2's default is 768 KiB): a node killed without finishing
#: its file loses at most its last chunk, a few seconds of its messages.
CHUNK_BYTES = 512 * 1024
#: Every node's ``mcap_file`` parameter (docs/nodes.md).
MCAP_FILE_DESCRIPTION = ("MCAP file the node writes every message it publishes to (ROS 2 "
                         "profile, CDR; can_bridge also the CAN frames it receives and sends), "
                         "by a thread of its own; empty: none")
_FIELD_TYPE = re.compile(r"^([A-Za-z][\w/]*)")


class DefinitionError(LookupError):
    """A message definition (.msg) that cannot be found."""


def type_name(msg_type) -> str:
    """'nav_msgs/msg/Odometry' for the rclpy class nav_msgs.msg.Odometry."""
    pkg, kind = msg_type.__module__.split(".")[:2]
    return f"{pkg}/{kind}/{msg_type.__name__}"


def _share_dirs() -> list[Path]:
    dirs = [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
            if p]
    dirs.append(Path(sys.prefix) / "share")
    return dirs


@lru_cache(maxsize=None)
def _msg_text(pkg: str, name: str) -> str:
    for share in _share_dirs():
        path = share / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise DefinitionError(f"no definition of {pkg}/msg/{name} (share/{pkg}/msg/{name}.msg "
                          f"under AMENT_PREFIX_PATH or {sys.prefix})")


def _dependencies(pkg: str, text: str) -> list[tuple[str, str]]:
    """The (package, name) of every non-primitive field type of a .msg text, in order."""
    out: list[tuple[str, str]] = []
    for line in text.splitlines():
        fields = line.split("#", 1)[0].split()
        if len(fields) < 2:
            continue
        m = _FIELD_TYPE.match(fields[0])        # (without [N], [<=N], <=N)
        if not m or m.group(1) in PRIMITIVES:   # (constants are primitives only)
            continue
        parts = m.group(1).split("/")
        dep = (parts[0], parts[-1]) if len(parts) > 1 else (pkg, parts[0])
        if dep not in out:
            out.append(dep)
    return out


def message_definition(name: str, text: str | None = None) -> str:
    """The ros2msg schema of message type ``name`` ('pkg/msg/Type'): its .msg text followed by
    that of every type it uses, each after DEFINITION_SEPARATOR and 'MSG: pkg/Type' (the form
    rosbag2 and Foxglove read). ``text``: the type's own definition, if not from share/."""
    pkg, _, own = name.split("/")
    main = text if text is not None else _msg_text(pkg, own)
    seen: set[tuple[str, str]] = {(pkg, own)}
    order: list[tuple[str, str]] = []
    todo = _dependencies(pkg, main)
    while todo:
        dep = todo.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        order.append(dep)
        todo.extend(_dependencies(dep[0], _msg_text(*dep)))
    parts = [main.rstrip("\n")]
    for dep_pkg, dep_name in order:
        parts += [DEFINITION_SEPARATOR, f"MSG: {dep_pkg}/{dep_name}",
                  _msg_text(dep_pkg, dep_name).rstrip("\n")]
    return "\n".join(parts) + "\n"


class McapTap:
    """One MCAP file of a node's publications (and CAN frames). tap(node) wraps the publish
    of every publisher the node has; record_frame() adds a CAN frame; close() writes the rest
    and the file's summary."""

    FLUSH_S = 0.1

    def __init__(self, path: str | os.PathLike, now_ns: Callable[[], int],
                 chunk_size: int = CHUNK_BYTES) -> None:
        from mcap.writer import CompressionType, Writer
        from rclpy.serialization import serialize_message
        self._serialize = serialize_message
        self.now_ns = now_ns            # the log time of a message, ns
        self._f = open(path, "wb")
        self._writer = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="opm_control")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._pending: list[tuple] = []      # (kind, topic, type name, log ns, payload)
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._frame_encoder = None
        self._done = threading.Event()
        self.messages = 0
        self.failures = 0
        self._thread = threading.Thread(target=self._drain, name="mcap", daemon=True)
        self._thread.start()

    # -- what the node calls --------------------------------------------------------------
    def tap(self, node) -> "McapTap":
        """Record every message published on the node's publishers from now on."""
        for pub in list(node.publishers):
            self.tap_publisher(pub)
        return self

    def tap_publisher(self, pub) -> None:
        if getattr(pub, "_opm_mcap_tapped", False):
            return
        topic, name, publish = pub.topic_name, type_name(pub.msg_type), pub.publish

        def recorded(msg, _publish=publish, _topic=topic, _name=name):
            self.record(_topic, _name, msg)
            _publish(msg)
        pub.publish = recorded
        pub._opm_mcap_tapped = True

    def record(self, topic: str, name: str, msg: Any, log_ns: int | None = None) -> None:
        """A ROS message as published. It is serialised by the writer thread (50 us for an
        Odometry, as long as the publish itself: not on the node's loops), which is exact
        because no node reuses a message object once published."""
        t = self.now_ns() if log_ns is None else int(log_ns)
        with self._lock:
            self._pending.append(("cdr", topic, name, t, msg))

    def record_frame(self, direction: str, frame, t_s: float) -> None:
        """A CAN frame the bridge received ('rx') or sent ('tx') at t_s (node clock, s)."""
        topic = topics.RECORDED_CAN_RX if direction == "rx" else topics.RECORDED_CAN_TX
        item = ("frame", topic, CAN_FRAME_TYPE, int(round(t_s * 1e9)),
                (int(frame.arbitration_id), bytes(frame.data), bool(frame.is_extended_id)))
        with self._lock:
            self._pending.append(item)

    def close(self) -> None:
        if self._done.is_set():
            return
        self._done.set()
        self._thread.join(timeout=10.0)
        self._flush()
        with self._write_lock:
            self._writer.finish()
            self._f.close()

    # -- the writer thread ----------------------------------------------------------------
    def _drain(self) -> None:
        while not self._done.wait(self.FLUSH_S):
            self._flush()

    def _channel(self, topic: str, name: str, text: str | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(
                    name, "ros2msg", message_definition(name, text).encode())
                self._schemas[name] = sid
            cid = self._writer.register_channel(topic, "cdr", sid)
            self._channels[topic] = cid
        return cid

    def _encode_frame(self, t_ns: int, frame: tuple[int, bytes, bool]) -> bytes:
        if self._frame_encoder is None:
            from mcap_ros2._dynamic import serialize_dynamic
            self._frame_encoder = serialize_dynamic(
                CAN_FRAME_TYPE, message_definition(CAN_FRAME_TYPE, CAN_FRAME_DEFINITION)
            )[CAN_FRAME_TYPE]
        can_id, data, extended = frame
        sec, nsec = divmod(t_ns, 1_000_000_000)
        return self._frame_encoder({
            "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""},
            "id": can_id, "is_rtr": False, "is_extended": extended, "is_error": False,
            "dlc": len(data), "data": list(data.ljust(CAN_DATA_BYTES, b"\0")[:CAN_DATA_BYTES])})

    def _flush(self) -> None:
        with self._write_lock:
            with self._lock:
                items, self._pending = self._pending, []
            for kind, topic, name, t_ns, payload in items:
                try:
                    if kind == "frame":
                        cid = self._channel(topic, name, CAN_FRAME_DEFINITION)
                        payload = self._encode_frame(t_ns, payload)
                    else:
                        cid = self._channel(topic, name)
                        payload = self._serialize(payload)
                    seq = self._sequence.get(topic, 0)
                    self._sequence[topic] = seq + 1
                    self._writer.add_message(cid, log_time=t_ns, data=payload,
                                             publish_time=t_ns, sequence=seq)
                    self.messages += 1
                except Exception:       # a record must never stop the node; counted
                    self.failures += 1


def wanted(pub, tap: McapTap | None) -> bool:
    """Whether a message a node builds only on demand is worth building: someone subscribes
    to pub, or the node's recording takes it."""
    return tap is not None or pub.get_subscription_count() > 0


def open_tap(path: str, node, now_ns: Callable[[], int] | None = None) -> McapTap | None:
    """The node's MCAP tap on every publisher it has (McapTap); None for an empty path.
    now_ns: the log time (default: the node's clock, simulated time under use_sim_time)."""
    if not path:
        return None
    if now_ns is None:
        clock = node.get_clock()

        def now_ns() -> int:
            return int(clock.now().nanoseconds)
    tap = McapTap(path, now_ns).tap(node)
    node.mcap_tap = tap          # closed by ros/runner.run after the node's own close()
    return tap
