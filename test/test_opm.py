"""OPM core: presets, validation (the bad-input table), G-G compliance, parsing."""
import math

import numpy as np
import pytest

from opm_control.opm import (FIELDS, OPM, Limits, OPMError, compliance, load_limits,
                             load_presets, parse, preset)

GOOD = dict(a_x_max=1.0, a_x_min=-1.0, a_y_max=1.0, j_x_max=0.5, j_y_max=0.5)


def with_(**kw):
    return {**GOOD, **kw}


# (values, field named in the error, rule, text the message must contain)
BAD = [
    (with_(a_x_max=float("nan")), "a_x_max", "finite", "finite"),
    (with_(a_x_min=float("-inf")), "a_x_min", "finite", "finite"),
    (with_(a_y_max=float("inf")), "a_y_max", "finite", "finite"),
    (with_(j_x_max=float("nan")), "j_x_max", "finite", "finite"),
    (with_(j_y_max="0.6"), "j_y_max", "type", "number"),
    (with_(a_x_max=None), "a_x_max", "type", "number"),
    (with_(a_y_max=True), "a_y_max", "type", "number"),
    (with_(a_x_max=0.0), "a_x_max", "sign", "positive"),
    (with_(a_x_max=-0.9), "a_x_max", "sign", "positive"),
    (with_(a_x_min=0.9), "a_x_min", "sign", "negative"),   # the paper's eq. (2) typo
    (with_(a_x_min=0.0), "a_x_min", "sign", "negative"),
    (with_(a_y_max=0.0), "a_y_max", "sign", "positive"),
    (with_(a_y_max=-1.5), "a_y_max", "sign", "positive"),
    (with_(j_x_max=0.0), "j_x_max", "sign", "positive"),
    (with_(j_y_max=-0.6), "j_y_max", "sign", "positive"),
    (with_(a_x_max=10.5), "a_x_max", "tyre_limit", "tyres"),
    (with_(a_x_min=-12.0), "a_x_min", "tyre_limit", "tyres"),
    (with_(a_y_max=9.9), "a_y_max", "tyre_limit", "tyres"),
    (with_(a_x_max=7.0, a_y_max=7.0), "a_x_max+a_y_max", "tyre_limit", "G-G corner"),
    (with_(a_x_min=-8.0, a_y_max=6.0), "a_x_min+a_y_max", "tyre_limit", "G-G corner"),
    (with_(j_x_max=100.0), "j_x_max", "jerk_limit", "comfort"),
    (with_(j_y_max=26.0), "j_y_max", "jerk_limit", "comfort"),
]


@pytest.mark.parametrize("values,field,rule,text", BAD)
def test_bad_inputs_are_refused_with_field_and_rule(values, field, rule, text):
    with pytest.raises(OPMError) as err:
        OPM.create(**values)
    assert err.value.field == field
    assert err.value.rule == rule
    assert str(err.value).startswith(field + ":")
    assert text in str(err.value)


def test_bad_table_is_large_enough():
    assert len(BAD) >= 20


def test_missing_unknown_and_count():
    vals = dict(GOOD)
    del vals["j_y_max"]
    with pytest.raises(OPMError, match="j_y_max: missing"):
        OPM.create(**vals)
    with pytest.raises(OPMError, match="speed: not an OPM field"):
        OPM.create(**GOOD, speed=3.0)
    with pytest.raises(OPMError, match="5 values"):
        OPM.from_sequence([1.0, -1.0, 1.0, 0.5])


def test_good_values_accepted_and_ordered():
    opm = OPM.create(**GOOD)
    assert opm.as_tuple() == (1.0, -1.0, 1.0, 0.5, 0.5)
    assert list(opm.as_dict()) == list(FIELDS)
    assert OPM.from_sequence([2, -2, 3, 1, 1]).a_y_max == 3.0  # ints are numbers


def test_paper_presets():
    assert preset("cautious").as_tuple() == (0.9, -0.9, 0.9, 0.6, 0.6)
    assert preset("aggressive").as_tuple() == (2.2, -2.5, 3.5, 1.5, 1.5)
    assert preset("road_test").as_tuple() == (0.6, -0.6, 1.5, 0.6, 0.6)
    presets = load_presets()
    for style in ("public_transport", "normal", "aggressive", "extremely_aggressive"):
        assert style in presets
        assert presets[style].source, f"{style} must say where its numbers come from"
    # every preset passes validation (load_presets validates; check again explicitly)
    for p in presets.values():
        p.opm.validate()


def test_unknown_preset_lists_known():
    with pytest.raises(KeyError, match="cautious"):
        preset("sporty")


def test_preset_file_errors(tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("presets:\n  wrong:\n    values: [0.9, 0.9, 0.9, 0.6, 0.6]\n")
    with pytest.raises(ValueError, match="preset 'wrong' is invalid: a_x_min"):
        load_presets(bad)
    reserved = tmp_path / "r.yaml"
    reserved.write_text("presets:\n  custom:\n    values: [0.9, -0.9, 0.9, 0.6, 0.6]\n")
    with pytest.raises(ValueError, match="reserved"):
        load_presets(reserved)


def test_limits_from_config():
    lim = load_limits()
    assert lim.max_abs_accel == pytest.approx(9.81)
    tight = Limits(max_abs_accel=2.0, max_jerk=1.0)
    with pytest.raises(OPMError, match="a_y_max"):
        OPM.create(tight, **with_(a_y_max=2.5))
    with pytest.raises(OPMError, match="j_x_max"):
        OPM.create(tight, **with_(a_x_max=0.5, a_x_min=-0.5, a_y_max=0.5, j_x_max=1.5))


def test_parse():
    assert parse("cautious") == preset("cautious")
    assert parse("1, -1.2, 1.5, 0.8, 0.8").as_tuple() == (1.0, -1.2, 1.5, 0.8, 0.8)
    with pytest.raises(OPMError, match="a_x_min: must be a number"):
        parse("1,abc,1,1,1")
    with pytest.raises(OPMError, match="5 values"):
        parse("1,-1,1,1")
    with pytest.raises(OPMError, match="5 values"):
        parse("1,-1,1,1,1,1")


class TestCompliance:
    opm = OPM.create(**GOOD)

    def test_box_edges_and_outside(self):
        a_x = np.array([0.0, 1.0, -1.0, 1.01, -1.01, 0.0, 0.0, 0.5])
        a_y = np.array([0.0, 1.0, -1.0, 0.0, 0.0, 1.01, -1.01, math.nan])
        c = compliance(self.opm, a_x, a_y)
        assert c.samples == 8
        assert c.accel_fraction == pytest.approx(3 / 8)  # on the edge counts, NaN does not
        assert c.jerk_fraction is None
        assert compliance(self.opm, a_x, a_y, tol=0.02).accel_fraction == pytest.approx(7 / 8)

    def test_asymmetric_box(self):
        opm = OPM.create(**with_(a_x_max=0.5, a_x_min=-2.0))
        c = compliance(opm, [0.6, -1.9, -2.1], [0.0, 0.0, 0.0])
        assert c.accel_fraction == pytest.approx(1 / 3)

    def test_jerk(self):
        c = compliance(self.opm, [0, 0, 0, 0], [0, 0, 0, 0],
                       j_x=[0.5, -0.5, 0.6, 0.0], j_y=[0.0, 0.0, 0.0, -0.51])
        assert c.accel_fraction == 1.0
        assert c.jerk_fraction == pytest.approx(0.5)
        assert c.as_dict()["jerk_compliance_pct"] == pytest.approx(50.0)

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="equal length"):
            compliance(self.opm, [0, 0], [0])
        with pytest.raises(ValueError, match="no samples"):
            compliance(self.opm, [], [])
        with pytest.raises(ValueError, match="both"):
            compliance(self.opm, [0], [0], j_x=[0])


def test_lenient_takes_the_looser_limit_of_each_field():
    cautious = OPM.create(a_x_max=0.9, a_x_min=-0.9, a_y_max=0.9, j_x_max=0.6, j_y_max=0.6)
    odd = OPM.create(a_x_max=0.5, a_x_min=-2.0, a_y_max=3.0, j_x_max=0.4, j_y_max=1.0)
    both = cautious.lenient(odd)
    assert both == OPM(0.9, -2.0, 3.0, 0.6, 1.0)
    assert odd.lenient(cautious) == both
    assert cautious.lenient(cautious) == cautious
