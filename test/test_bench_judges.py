"""The benches judge their figures against targets and exit 1 on a miss (issue 13): the CAN
bridge bench's judge (bench/can_bridge.py) on figures that meet and that miss each target."""
from __future__ import annotations

import copy
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench(name: str):
    """bench/<name>.py as a module (the benches are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" /
                                                  f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def can_bench():
    return _bench("can_bridge")


#: Figures as the bench printed them on this machine (bench/results/can_bridge.json).
GOOD = {
    "core": {"engaged": True, "refused": "", "state_at_end": "engaged",
             "command_to_frame_ms": {"p50": 0.27, "p99": 0.47, "max": 0.61, "n": 301},
             "send_jitter_ms": {"p50": 0.13, "p99": 2.9, "max": 3.5, "n": 300},
             "decode_feedback_frames_per_s": 22177, "decode_garbage_frames_per_s": 409232},
    "real_run": {"steer_frames_per_s": 100.0,
                 "send_jitter_ms_on_bus": {"p50": 0.1, "p99": 2.1, "max": 2.4, "n": 300},
                 "command_to_frame_ms_end_to_end": {"p50": 8.3, "p99": 8.6, "max": 8.7,
                                                    "n": 12},
                 "bridge_state_at_end": "engaged", "bridge_reason": "none"}}


def _with(path: str, value):
    out = copy.deepcopy(GOOD)
    *keys, last = path.split(".")
    node = out
    for k in keys:
        node = node[k]
    node[last] = value
    return out


def test_figures_that_meet_every_target_pass(can_bench):
    targets, missed = can_bench.judge(GOOD)
    assert missed == []
    # the targets come from can.yaml: 100 Hz steering, 50 ms MDPS timeout, 500 frames/s of
    # feedback, 0.1 s command staleness
    assert targets["command_to_frame_p99_ms"] == pytest.approx(10.0)
    assert targets["longest_send_interval_ms"] == pytest.approx(50.0)
    assert targets["decode_frames_per_s"] == pytest.approx(5000.0)
    assert targets["command_to_frame_end_to_end_p99_ms"] == pytest.approx(100.0)


@pytest.mark.parametrize("path, value, says", [
    ("core.state_at_end", "stopping", "core not engaged"),
    ("core.command_to_frame_ms", {"p50": 5.0, "p99": 12.0, "max": 15.0, "n": 300},
     "command_to_frame p99"),
    ("core.send_jitter_ms", {"n": 0}, "longest send interval"),
    ("core.send_jitter_ms", {"p50": 1.0, "p99": 9.0, "max": 41.0, "n": 300},
     "longest send interval"),
    ("core.decode_feedback_frames_per_s", 4000, "decode_feedback_frames_per_s"),
    ("real_run.bridge_state_at_end", "disengaged", "bridge disengaged"),
    ("real_run.steer_frames_per_s", 90.0, "steer_frames_per_s"),
    ("real_run.send_jitter_ms_on_bus", {"p50": 1.0, "p99": 20.0, "max": 45.0, "n": 300},
     "on the bus"),
    ("real_run.command_to_frame_ms_end_to_end", {"p50": 50.0, "p99": 120.0, "max": 130.0,
                                                 "n": 12}, "end to end"),
])
def test_each_missed_target_is_named(can_bench, path, value, says):
    _, missed = can_bench.judge(_with(path, value))
    assert len(missed) == 1 and says in missed[0], missed


def test_a_skipped_real_run_is_judged_on_the_core_alone(can_bench):
    _, missed = can_bench.judge({"core": GOOD["core"], "real_run": {"skipped": "--no-real"}})
    assert missed == []


@pytest.fixture(scope="module")
def codec_bench():
    return _bench("can_codec")


def test_codec_bench_names_a_message_decoded_too_slowly(codec_bench):
    from opm_control.can import COMMAND_KINDS, FEEDBACK_KINDS, Codec
    from opm_control.paths import config_path
    codec = Codec.from_config(config_path("can.yaml"))
    fast = {k.value: {"decode_per_s": 1e5, "encode_per_s": 1e5}
            for k in COMMAND_KINDS + FEEDBACK_KINDS}
    out = {"messages": fast, "feedback_load_per_s": 500.0, "receive_path_per_s": 6000,
           "garbage_decode_per_s": 1e5}
    targets, missed = codec_bench.judge(out, codec)
    assert missed == [] and targets["receive_path_per_s"] == pytest.approx(5000.0)
    # a 100 Hz message decoded 900 times a second, and a receive path at 4000/s
    slow = copy.deepcopy(out)
    slow["messages"]["steering_angle"]["decode_per_s"] = 900
    slow["receive_path_per_s"] = 4000
    _, missed = codec_bench.judge(slow, codec)
    assert len(missed) == 2, missed
    assert missed[0].startswith("steering_angle decode_per_s 900 < 1000")
    assert missed[1].startswith("receive_path_per_s 4000 < 5000")


def test_latency_bench_counts_a_refused_lane_change_as_answered():
    """The lane_change node refuses a change in a turn with its reason: an answer that asks
    the planner for nothing. A request with no answer at all, or a run whose every lane
    change was refused, misses a target."""
    bench = _bench("planner_latency")
    rows = [{"kind": "opm", "e2e_s": 0.25}, {"kind": "lane", "e2e_s": 0.42},
            {"kind": "lane", "refused": "opm: no manoeuvre of 75-296 m stays inside the OPM"}]
    result = {"requests": rows, "failures": "0",
              "summary": {"all": {"e2e_s": {"max": 0.42}}, "late_lane_plans": 0}}
    _, missed = bench.judge(result)
    assert missed == []
    lost = copy.deepcopy(result)
    lost["requests"].append({"kind": "lane", "no_answer": True})
    _, missed = bench.judge(lost)
    assert missed == ["unanswered 1 of 4 requests"]
    refused = copy.deepcopy(result)
    refused["requests"][1] = {"kind": "lane", "refused": "in_progress"}
    _, missed = bench.judge(refused)
    assert len(missed) == 1 and missed[0].startswith("lane_changes_planned 0 < 1")
