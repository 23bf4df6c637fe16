"""Preference core: how change requests are judged, and the state file."""
import pytest

from opm_control.opm import CUSTOM, OPM, load_presets, preset
from opm_control.preference import (Preference, RequestError, StateFileError, expand_request,
                                    load_state, resolve_request, save_state)

PRESETS = load_presets()
CURRENT = Preference("cautious", preset("cautious"))


def test_expand_named_preset_brings_its_values():
    full = expand_request({"preset": "aggressive"}, PRESETS)
    assert full["preset"] == "aggressive" and full["a_y_max"] == 3.5 and len(full) == 6


def test_expand_values_alone_mean_custom():
    assert expand_request({"a_y_max": 1.2}, PRESETS) == {"a_y_max": 1.2, "preset": CUSTOM}


def test_expand_leaves_conflicts_and_unknowns_for_resolve():
    assert expand_request({"preset": "cautious", "a_y_max": 2.0}, PRESETS) == {
        "preset": "cautious", "a_y_max": 2.0}
    assert expand_request({"preset": "nope"}, PRESETS) == {"preset": "nope"}


def test_resolve_preset():
    assert resolve_request(CURRENT, {"preset": "road_test"}, PRESETS) == Preference(
        "road_test", preset("road_test"))


def test_resolve_custom_partial_keeps_other_values():
    pref = resolve_request(CURRENT, {"preset": CUSTOM, "a_y_max": 1.4}, PRESETS)
    assert pref.name == CUSTOM
    assert pref.opm.as_tuple() == (0.9, -0.9, 1.4, 0.6, 0.6)


@pytest.mark.parametrize("request_,reason", [
    ({"preset": "sporty"}, "unknown preset 'sporty'"),
    ({"preset": 3}, "preset: must be a string"),
    ({"preset": "cautious", "a_y_max": 2.0}, "a_y_max: preset 'cautious' fixes it"),
    ({"preset": CUSTOM, "a_x_min": 0.9}, "a_x_min: must be negative"),
    ({"preset": CUSTOM, "j_x_max": float("nan")}, "j_x_max: must be a finite number"),
    ({"preset": CUSTOM, "a_y_max": "fast"}, "a_y_max: must be a number"),
    ({"speed": 3.0}, "speed: not a preference parameter"),
])
def test_resolve_refuses_with_reason(request_, reason):
    with pytest.raises(RequestError, match=reason):
        resolve_request(CURRENT, request_, PRESETS)


def test_state_round_trip_preset_and_custom(tmp_path):
    path = tmp_path / "sub" / "pref.yaml"
    save_state(path, Preference("aggressive", preset("aggressive")))
    assert load_state(path, PRESETS) == Preference("aggressive", preset("aggressive"))
    custom = Preference(CUSTOM, OPM.from_sequence([1.0, -1.2, 1.5, 0.8, 0.8]))
    save_state(path, custom)
    assert load_state(path, PRESETS) == custom
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".preference.")]


@pytest.mark.parametrize("text,reason", [
    (None, "no saved preference"),
    ("{{{ not yaml", "not valid YAML"),
    ("- 1\n- 2\n", "not a preference file"),
    ("preset: gone\nvalues: {}\n", "unknown preset 'gone'"),
    ("preset: custom\nvalues: {a_x_max: 1.0}\n", "values: expected"),
    ("preset: custom\nvalues: {a_x_max: 1, a_x_min: 1, a_y_max: 1, j_x_max: 1, j_y_max: 1}\n",
     "a_x_min: must be negative"),
])
def test_state_file_errors(tmp_path, text, reason):
    path = tmp_path / "pref.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(StateFileError, match=reason):
        load_state(path, PRESETS)
