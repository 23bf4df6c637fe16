"""config/controller.yaml -> ControllerConfig: the file loads, and a bad field is refused with
its place in the file and the reason (never a silent default)."""
import copy
from pathlib import Path

import pytest
import yaml

from opm_control.control import ControllerConfig
from opm_control.control.config import CONTROLLER_CONFIG_FILE, ControllerConfigError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"   # the checkout's config/


def _doc() -> dict:
    return yaml.safe_load((CONFIG_DIR / CONTROLLER_CONFIG_FILE).read_text(encoding="utf-8"))


def test_the_shipped_file_loads():
    cfg = ControllerConfig.from_dict(_doc())
    assert cfg == ControllerConfig.load(CONFIG_DIR / CONTROLLER_CONFIG_FILE)
    assert cfg.rate_hz == 50.0 and cfg.safety_opm_hold > 0.0


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["longitudinal"].update(kp_per_s=-1.0), "longitudinal.kp_per_s: must be >= 0"),
    (lambda d: d["lateral"].update(r="high"), "lateral.r: must be a finite number"),
    (lambda d: d["lateral"].update(q=[1.0, 2.0]), "lateral.q: must be a list of 5 numbers"),
    (lambda d: d["lateral"].update(q=[1.0, 2.0, float("nan"), 1.0, 1.0]),
     "lateral.q: must hold finite numbers"),
    (lambda d: d["controller"].pop("safety_opm_change_hold_s"),
     "controller: missing 'safety_opm_change_hold_s'"),
    (lambda d: d.pop("longitudinal"), "controller.yaml: missing section 'longitudinal'"),
])
def test_a_bad_field_is_refused_with_its_place_and_reason(edit, message):
    doc = copy.deepcopy(_doc())
    edit(doc)
    with pytest.raises(ControllerConfigError, match=message.replace(".", r"\.")):
        ControllerConfig.from_dict(doc)
