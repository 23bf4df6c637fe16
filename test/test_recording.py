"""The MCAP recordings (issue 14 item 1): a node's own file (opm_control/ros/mcap_tap.py) and a
drive's merged one read back (opm_control/tools/recording.py). The multi-process drive's
recording is checked in test_closed_loop.py (test_passenger_changes_the_preference_during_the_
drive): topics, counts against the nodes' CSV records, every message decoded, the metrics
recomputed from it against the drive's."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from opm_control import topics
from opm_control.ros.mcap_tap import (CAN_FRAME_DEFINITION, CAN_FRAME_TYPE,
                                      DEFINITION_SEPARATOR, DefinitionError, McapTap,
                                      message_definition)
from opm_control.tools import recording

ROOT = Path(__file__).resolve().parents[1]


def _msg_sections(text: str) -> list[str]:
    return [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]


def test_definition_carries_every_type_it_uses_once():
    text = message_definition("nav_msgs/msg/Odometry")
    deps = _msg_sections(text)
    for want in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
                 "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                 "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist",
                 "geometry_msgs/Vector3"):
        assert deps.count(want) == 1, (want, deps)
    assert len(deps) == 9, deps
    assert text.count(DEFINITION_SEPARATOR) == len(deps)
    # the main definition first, as rosbag2 writes it
    assert text.index("std_msgs/Header header") < text.index("MSG: ")


def test_definition_is_what_mcap_ros2_builds_a_decoder_from():
    from mcap_ros2._dynamic import generate_dynamic
    for name in ("trajectory_msgs/msg/MultiDOFJointTrajectory", "sensor_msgs/msg/Imu",
                 "diagnostic_msgs/msg/DiagnosticArray", "std_msgs/msg/Float64MultiArray"):
        decoders = generate_dynamic(name, message_definition(name))
        assert name in decoders, name
    frame = message_definition(CAN_FRAME_TYPE, CAN_FRAME_DEFINITION)
    assert _msg_sections(frame) == ["std_msgs/Header", "builtin_interfaces/Time"]


def test_a_type_without_definition_is_named():
    with pytest.raises(DefinitionError, match="nav_msgs/msg/NoSuchType"):
        message_definition("nav_msgs/msg/NoSuchType")


class _Pub:
    """A stand-in of an rclpy publisher: what McapTap wraps (topic_name, msg_type, publish)."""

    def __init__(self, topic: str, msg_type) -> None:
        self.topic_name, self.msg_type, self.sent = topic, msg_type, []

    def publish(self, msg) -> None:
        self.sent.append(msg)


class _Node:
    def __init__(self, *pubs) -> None:
        self.publishers = list(pubs)


def _odometry(i: int):
    from nav_msgs.msg import Odometry
    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec = i, 250_000_000
    m.header.frame_id = "map"
    m.pose.pose.position.x = 0.5 * i
    m.twist.twist.angular.z = -0.01 * i
    return m


def _write(path: Path, times_ns, frames=(), chunk_size: int = 1 << 20) -> tuple[_Pub, _Pub]:
    from std_msgs.msg import String
    clock = iter(times_ns)
    tap = McapTap(path, lambda: next(clock), chunk_size=chunk_size)
    odom, text = _Pub(topics.GROUND_TRUTH, type(_odometry(0))), _Pub("/chat", String)
    tap.tap(_Node(odom, text))
    for i in range(len(times_ns) - 1):
        odom.publish(_odometry(i))
    text.publish(String(data="last"))
    for direction, frame, t in frames:
        tap.record_frame(direction, frame, t)
    tap.close()
    assert tap.failures == 0
    return odom, text


def test_tap_records_every_publication_exactly_as_rclpy_serialises_it(tmp_path):
    from mcap.reader import make_reader
    from rclpy.serialization import serialize_message
    from opm_control.can.records import Frame
    path = tmp_path / "node.mcap"
    times = [1_000_000_000 + 10_000_000 * i for i in range(21)]
    odom, text = _write(path, times, frames=[
        ("rx", Frame(0x386, bytes([1, 2, 3, 4, 5, 6, 7, 8])), 1.5),
        ("tx", Frame(0x18FF1234, b"\x09\x0a", is_extended_id=True), 1.6)])
    # the node's own publish still ran, once per message
    assert len(odom.sent) == 20 and len(text.sent) == 1
    s = recording.summary(path)
    assert s["topics"] == {
        topics.GROUND_TRUTH: {"type": "nav_msgs/msg/Odometry", "messages": 20},
        "/chat": {"type": "std_msgs/msg/String", "messages": 1},
        topics.RECORDED_CAN_RX: {"type": CAN_FRAME_TYPE, "messages": 1},
        topics.RECORDED_CAN_TX: {"type": CAN_FRAME_TYPE, "messages": 1}}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        raw = [m for _, ch, m in reader.iter_messages(topics=[topics.GROUND_TRUTH])]
    assert [m.log_time for m in raw] == times[:20]
    assert [m.data for m in raw] == [serialize_message(m) for m in odom.sent]
    got = list(recording.decoded(path))
    odoms = [m for t, _, m in got if t == topics.GROUND_TRUTH]
    assert [(m.header.stamp.sec, m.pose.pose.position.x, m.twist.twist.angular.z)
            for m in odoms] == [(i, 0.5 * i, -0.01 * i) for i in range(20)]
    frames = {t: m for t, _, m in got if t.startswith("/can/")}
    rx, tx = frames[topics.RECORDED_CAN_RX], frames[topics.RECORDED_CAN_TX]
    assert (rx.id, rx.dlc, bytes(rx.data), rx.is_extended) == (0x386, 8, bytes(range(1, 9)),
                                                               False)
    assert (tx.id, tx.dlc, bytes(tx.data)[:2], tx.is_extended) == (0x18FF1234, 2, b"\x09\x0a",
                                                                   True)
    assert (tx.header.stamp.sec, tx.header.stamp.nanosec) == (1, 600_000_000)


def test_merge_puts_the_nodes_files_in_log_time_order(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _write(a, [10, 30, 50, 70])
    _write(b, [20, 40, 60, 80, 90])
    counts, truncated = recording.merge([a, b], tmp_path / recording.DRIVE_MCAP)
    assert truncated == []
    assert counts == {topics.GROUND_TRUTH: 7, "/chat": 2}
    merged = list(recording.decoded(tmp_path / recording.DRIVE_MCAP))
    assert [t for _, t, _ in merged] == [10, 20, 30, 40, 50, 60, 70, 80, 90]
    # one channel per topic, both files' messages in it
    s = recording.summary(tmp_path / recording.DRIVE_MCAP)
    assert s["topics"][topics.GROUND_TRUTH]["messages"] == 7


def test_merge_keeps_what_a_killed_node_wrote(tmp_path):
    """A node killed before it finished its file leaves it without summary: the merge keeps
    the messages up to the cut and names the file."""
    whole = tmp_path / "whole.mcap"
    _write(whole, list(range(0, 2_000_000, 1000)), chunk_size=16 * 1024)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    counts, truncated = recording.merge([cut], tmp_path / "out.mcap")
    assert truncated == ["cut.mcap"]
    assert 0 < sum(counts.values()) < 2000


def test_cli_info_and_a_recording_without_a_drive(tmp_path):
    path = tmp_path / "node.mcap"
    _write(path, [1, 2, 3])
    run = [sys.executable, "-m", "opm_control.tools.recording"]
    info = subprocess.run(run + ["info", str(path)], capture_output=True, text=True, cwd=ROOT)
    assert info.returncode == 0, info.stderr
    assert topics.GROUND_TRUTH in info.stdout and "nav_msgs/msg/Odometry" in info.stdout
    met = subprocess.run(run + ["metrics", str(path)], capture_output=True, text=True, cwd=ROOT)
    assert met.returncode == 1
    assert f"no {topics.TRAJECTORY}" in met.stderr


def test_compare_names_what_differs():
    drive = {"samples": 100, "accel_compliance_pct": 99.5, "lateral_error_max_m": 0.031,
             "reached_end": True}
    same = dict(drive, accel_compliance_pct=99.55)
    assert not [d for d in recording.compare(drive, same) if "accel" in d]
    off = dict(drive, accel_compliance_pct=98.0, lateral_error_max_m=0.04)
    diffs = recording.compare(drive, off)
    assert any(d.startswith("accel_compliance_pct") for d in diffs)
    assert any(d.startswith("lateral_error_max_m") for d in diffs)
