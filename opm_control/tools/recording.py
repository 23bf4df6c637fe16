"""A drive's MCAP recording: the nodes' own files merged into one, read back, and the drive's
metrics recomputed from it alone.

Every node of a drive writes what it publishes (its ``mcap_file`` parameter,
opm_control/ros/mcap_tap.py); ``merge`` puts them into one file (``drive.mcap``, beside the
drive's report.json), every message in log-time order, the payloads untouched. Opened with
``ros2 bag info``, Foxglove or PlotJuggler it has every topic of the stack, the ground truth and
the raw CAN frames (``/can/from_can_bus``, ``/can/to_can_bus``, can_msgs/msg/Frame).

``drive_metrics`` decodes the file with mcap_ros2 (a decoder independent of rclpy: what another
tool reads) and computes the drive's figures with the drive's own metrics (opm_control/evaluation.py) from what
it holds:
the ground truth and its accelerations and jerks, the estimates, the planned trajectories, the
OPMs the preference node published.

    python -m opm_control.tools.recording info drive.mcap
    python -m opm_control.tools.recording metrics drive.mcap [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from .. import topics

#: The merged file of a drive, in its work folder (and copied beside its report).
DRIVE_MCAP = "drive.mcap"


def _read_all(path: Path) -> tuple[list, bool]:
    """Every (schema, channel, message) of a file in file order, and whether it was cut short
    (a node killed before it finished its file: what was written up to there is kept)."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message, Schema
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: list = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels[record.channel_id]
                    out.append((schemas[ch.schema_id], ch, record))
        except (McapError, EOFError, KeyError, ValueError):
            return out, True
    return out, False


def merge(inputs: Sequence[Path], output: Path) -> tuple[dict[str, int], list[str]]:
    """The messages of every input file in one file, in log-time order (stable: equal times
    keep the inputs' order and each input's own), the payloads untouched; schemas and channels
    carried over by name. Returns the message count per topic and the inputs that were cut
    short."""
    from mcap.writer import CompressionType, Writer
    rows: list = []
    truncated: list[str] = []
    for k, p in enumerate(inputs):
        msgs, cut = _read_all(Path(p))
        if cut:
            truncated.append(Path(p).name)
        rows += [(m.log_time, k, n, sch, ch, m) for n, (sch, ch, m) in enumerate(msgs)]
    rows.sort(key=lambda r: r[:3])
    counts: Counter = Counter()
    with open(output, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="opm_control tools/recording.py")
        schemas: dict[tuple[str, bytes], int] = {}
        channels: dict[tuple[str, int], int] = {}
        for _, _, _, schema, channel, message in rows:
            skey = (schema.name, schema.data)
            if skey not in schemas:
                schemas[skey] = writer.register_schema(schema.name, schema.encoding,
                                                       schema.data)
            ckey = (channel.topic, schemas[skey])
            if ckey not in channels:
                channels[ckey] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[skey],
                    metadata=dict(channel.metadata))
            writer.add_message(channels[ckey], log_time=message.log_time, data=message.data,
                               publish_time=message.publish_time, sequence=message.sequence)
            counts[channel.topic] += 1
        writer.finish()
    return dict(counts), truncated


def summary(path: Path) -> dict:
    """Topics (type, message count), the time span and the message count, from the summary."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    if s is None or s.statistics is None:
        raise ValueError(f"{path}: no MCAP summary (the file was not finished)")
    st = s.statistics
    topics_ = {}
    for cid, ch in s.channels.items():
        topics_[ch.topic] = {"type": s.schemas[ch.schema_id].name,
                             "messages": int(st.channel_message_counts.get(cid, 0))}
    return {"messages": int(st.message_count), "start_s": st.message_start_time * 1e-9,
            "end_s": st.message_end_time * 1e-9, "topics": dict(sorted(topics_.items()))}


def decoded(path: Path, only: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """(topic, log time ns, message) of every message (of the topics ``only``), decoded by
    mcap_ros2 from the file's own schemas."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(
                topics=list(only) if only is not None else None, log_time_order=True):
            yield channel.topic, message.log_time, msg


@dataclass
class DriveData:
    """What evaluation.drive_metrics reads of a drive (its recorder's fields), from an MCAP."""
    truth: list = field(default_factory=list)       # (stamp ns, x, y, yaw, vx, vy, r)
    accel: dict = field(default_factory=dict)       # stamp ns -> (a_x, a_y)
    jerk: dict = field(default_factory=dict)
    est_accel: list = field(default_factory=list)   # (stamp s, a_x, a_y)
    est_jerk: list = field(default_factory=list)
    trajectories: list = field(default_factory=list)   # (log s, stamp s, cols)
    opms: list = field(default_factory=list)        # (log s, values): the OPMs published
    paths: int = 0                                  # reference paths published
    model_t: dict = field(default_factory=dict)


def read_drive(path: Path) -> DriveData:
    # (the converters read attributes only: mcap_ros2's decoded messages do as rclpy's)
    from ..ros.convert import (quaternion_to_yaw as _yaw, time_from_msg,
                               time_ns_from_msg as _stamp_ns, trajectory_arrays)
    d = DriveData()
    wanted = (topics.GROUND_TRUTH, topics.GROUND_TRUTH_ACCEL, topics.GROUND_TRUTH_JERK,
              topics.ESTIMATED_ACCEL, topics.ESTIMATED_JERK, topics.TRAJECTORY,
              topics.OPM_ACTIVE, topics.REFERENCE_PATH)
    for topic, log_ns, m in decoded(path, wanted):
        if topic == topics.GROUND_TRUTH:
            p, tw = m.pose.pose, m.twist.twist
            d.truth.append((_stamp_ns(m.header.stamp), p.position.x, p.position.y,
                            _yaw(p.orientation), tw.linear.x, tw.linear.y, tw.angular.z))
        elif topic in (topics.GROUND_TRUTH_ACCEL, topics.GROUND_TRUTH_JERK):
            table = d.accel if topic == topics.GROUND_TRUTH_ACCEL else d.jerk
            table[_stamp_ns(m.header.stamp)] = (m.accel.linear.x, m.accel.linear.y)
        elif topic in (topics.ESTIMATED_ACCEL, topics.ESTIMATED_JERK):
            table = d.est_accel if topic == topics.ESTIMATED_ACCEL else d.est_jerk
            table.append((time_from_msg(m.header.stamp), m.accel.linear.x,
                          m.accel.linear.y))
        elif topic == topics.TRAJECTORY:
            d.trajectories.append((log_ns * 1e-9, time_from_msg(m.header.stamp),
                                   trajectory_arrays(m)))
        elif topic == topics.OPM_ACTIVE:
            d.opms.append((log_ns * 1e-9, [float(v) for v in m.data]))
        elif topic == topics.REFERENCE_PATH:
            d.paths += 1
    return d


def drive_metrics(path: Path, speed_scale: float | None = None) -> dict:
    """The drive's figures (evaluation.drive_metrics) from its MCAP alone: the OPM the drive began
    with and a change of preference from the OPMs published on /opm/active (the request's
    time: the new OPM's publication), the plan from the first trajectory, with a lane change
    (a second reference path) the trajectory in force at each sample."""
    from ..control.config import ControllerConfig
    from ..evaluation import drive_metrics as metrics_of
    from ..opm import OPM
    from .closed_loop import _config
    d = read_drive(path)
    if not d.trajectories:
        raise ValueError(f"{path}: no {topics.TRAJECTORY} in the recording")
    if not d.opms:
        raise ValueError(f"{path}: no {topics.OPM_ACTIVE} in the recording")
    if speed_scale is None:
        speed_scale = ControllerConfig.load(_config("controller.yaml")).speed_scale
    _, t_plan, cols = d.trajectories[0]
    first = OPM.from_sequence(d.opms[0][1])
    change = None
    later = [(t, v) for t, v in d.opms[1:] if OPM.from_sequence(v) != first]
    if later:
        t_req, values = later[0]
        change = {"t": t_req, "opm": OPM.from_sequence(values), "cols": None}
        after = [tr for tr in d.trajectories if tr[0] >= t_req]
        if after:       # the new plan: its publication is its arrival
            change["arrival"], change["stamp"], change["cols"] = after[0]
    in_force = [(st, c) for _, st, c in d.trajectories] if d.paths > 1 else None
    out = metrics_of(d, first, cols, t_plan, change, speed_scale, in_force=in_force)
    out.pop("_series", None)
    return out


#: The figures compared with the drive's own (report.json), and how far they may differ: the
#: drive's come from the nodes' CSV records (9 significant digits) and time the change of
#: preference at its request, the recording's from the messages and at the new OPM's
#: publication, a sample or two later.
COMPARED = {"samples": 0, "travel_time_s": 1e-6, "reached_end": 0,
            "accel_compliance_pct": 0.1, "jerk_compliance_pct": 0.1,
            "jerk_compliance_estimated_pct": 0.1, "lateral_error_max_m": 1e-4,
            "lateral_error_rms_m": 1e-4, "end_error_m": 1e-3, "max_abs_j_x": 1e-3,
            "max_abs_j_y": 1e-3}


def compare(drive: dict, recorded: dict) -> list[str]:
    """What differs between a drive's figures and those recomputed from its recording by more
    than COMPARED allows ([] when they agree); the segments of a change of preference too."""
    out = []

    def check(what: str, a, b, tol: float) -> None:
        if a is None or b is None or isinstance(a, bool) or isinstance(b, bool):
            if a != b:
                out.append(f"{what}: drive {a}, recording {b}")
        elif not (math.isnan(a) and math.isnan(b)) and not abs(float(a) - float(b)) <= tol:
            out.append(f"{what}: drive {a}, recording {b} (tolerance {tol:g})")
    for key, tol in COMPARED.items():
        check(key, drive.get(key), recorded.get(key), tol)
    segs_a, segs_b = drive.get("opm_segments") or [], recorded.get("opm_segments") or []
    if len(segs_a) != len(segs_b):
        out.append(f"OPM segments: drive {len(segs_a)}, recording {len(segs_b)}")
    for k, (a, b) in enumerate(zip(segs_a, segs_b)):
        for key in ("accel_compliance_pct", "jerk_compliance_pct"):
            # (a segment boundary a sample later moves a short segment's share a little)
            check(f"segment {k} {key}", a.get(key), b.get(key), 1.0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m opm_control.tools.recording",
                                 description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_info = sub.add_parser("info", help="topics, types, message counts, time span")
    p_info.add_argument("mcap", type=Path)
    p_met = sub.add_parser("metrics", help="the drive's figures from the recording alone")
    p_met.add_argument("mcap", type=Path)
    p_met.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            s = summary(args.mcap)
            print(f"{args.mcap}: {s['messages']} messages, {s['start_s']:.3f} .. "
                  f"{s['end_s']:.3f} s")
            for topic, t in s["topics"].items():
                print(f"  {topic:34s} {t['type']:42s} {t['messages']:8d}")
            return 0
        m = drive_metrics(args.mcap)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(m, indent=1, default=str))
    else:
        for k in COMPARED:
            print(f"{k:32s} {m.get(k)}")
        for k, seg in enumerate(m.get("opm_segments") or []):
            print(f"segment {k}: from {seg['from_s']:.2f} s, {seg['samples']} samples, accel "
                  f"{seg['accel_compliance_pct']:.2f} %, jerk {seg['jerk_compliance_pct']:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
