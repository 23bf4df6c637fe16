"""tools/report.py: the run record and the SVG figures of a drive."""
import json
import math
import xml.etree.ElementTree as ET

import numpy as np

from opm_control.opm import load_presets
from opm_control.tools.report import RUN_KEYS, run_record, write_gg_svg, write_speed_svg

SVG = "{http://www.w3.org/2000/svg}"


def _series(n=50, i0=5, i1=40):
    t = np.arange(n) * 0.1
    return {"a_x": 0.5 * np.sin(t), "a_y": 0.8 * np.cos(t), "s": 2.0 * t, "speed": 2.0 + 0 * t,
            "opm_index": (t > 2.0).astype(int), "i0": np.array(i0), "i1": np.array(i1),
            "plan_x": 2.0 * t, "plan_y": 0 * t, "plan_v": 2.0 + 0 * t}


def test_run_record_has_every_key_and_is_strict_json():
    rec = run_record({"name": "x", "travel_time_s": math.nan, "lateral_error_max_m": 0.02,
                      "outcome": "rest_at_end", "other": 1}, extra=("outcome",))
    assert set(RUN_KEYS) <= set(rec) and rec["outcome"] == "rest_at_end" and "other" not in rec
    assert rec["travel_time_s"] is None and rec["route"] is None
    json.loads(json.dumps(rec, allow_nan=False))


def test_gg_diagram_draws_the_drive_samples_by_opm_and_the_boxes(tmp_path):
    p = load_presets()
    opms = [p["cautious"].opm, p["aggressive"].opm]
    root = ET.parse(write_gg_svg(tmp_path / "gg.svg", _series(), opms, ["c", "a"])).getroot()
    dots = root.findall(f"{SVG}circle")
    assert len(dots) == 36                     # the samples i0..i1, both included
    colours = {d.get("fill") for d in dots}
    assert len(colours) == 2                   # one colour per OPM in force
    boxes = [pl for pl in root.findall(f"{SVG}polyline") if pl.get("stroke-dasharray")]
    assert len(boxes) == 2
    texts = " ".join(t.text for t in root.findall(f"{SVG}text"))
    assert "c: 16 samples" in texts and "a: 20 samples" in texts


def test_speed_figure_has_plan_and_truth(tmp_path):
    root = ET.parse(write_speed_svg(tmp_path / "v.svg", _series())).getroot()
    lines = root.findall(f"{SVG}polyline")
    assert len(lines) == 2
    assert all(len(pl.get("points").split()) > 10 for pl in lines)
