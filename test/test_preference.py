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


# -- user presets (issue 15 item 3) ------------------------------------------------------------
def test_user_presets_missing_corrupt_and_bad_entries(tmp_path):
    from opm_control.preference import load_user_presets
    builtin = load_presets()
    path = tmp_path / "user_presets.yaml"
    assert load_user_presets(path, builtin) == ({}, [])
    path.write_text("{{{ not yaml")
    presets, errors = load_user_presets(path, builtin)
    assert presets == {} and "not valid YAML, ignored" in errors[0]
    path.write_text("- a list\n")
    assert "no 'presets' mapping" in load_user_presets(path, builtin)[1][0]
    path.write_text("presets:\n"
                    "  mine: {values: [1.0, -1.1, 1.2, 0.7, 0.6], source: a drive}\n"
                    "  aggressive: {values: [1.0, -1.1, 1.2, 0.7, 0.6]}\n"
                    "  custom: {values: [1.0, -1.1, 1.2, 0.7, 0.6]}\n"
                    "  '9lives': {values: [1.0, -1.1, 1.2, 0.7, 0.6]}\n"
                    "  short: {values: [1.0, -1.1]}\n"
                    "  nan: {values: [.nan, -1.1, 1.2, 0.7, 0.6]}\n"
                    "  novalues: {source: x}\n")
    presets, errors = load_user_presets(path, builtin)
    assert list(presets) == ["mine"]
    assert presets["mine"].opm == OPM(1.0, -1.1, 1.2, 0.7, 0.6)
    assert presets["mine"].source == "a drive"
    text = "\n".join(errors)
    for name, reason in (("aggressive", "is a built-in preset"), ("custom", "built-in"),
                         ("9lives", "not a preset name"), ("short", "an OPM has 5 values"),
                         ("nan", "finite"), ("novalues", "no values")):
        assert f"user preset {name!r} left out" in text and reason in text, (name, text)


def test_save_user_preset_keeps_the_others_and_refuses_a_builtin_name(tmp_path):
    from opm_control.preference import load_user_presets, save_user_preset
    builtin = load_presets()
    path = tmp_path / "sub" / "user_presets.yaml"
    save_user_preset(path, "mine", OPM(1.0, -1.1, 1.2, 0.7, 0.6), "drive 1", builtin,
                     {"closest_style": "public_transport"})
    save_user_preset(path, "theirs", OPM(2.0, -2.1, 2.2, 1.7, 1.6), "drive 2", builtin)
    save_user_preset(path, "mine", OPM(1.5, -1.1, 1.2, 0.7, 0.6), "drive 3", builtin)
    presets, errors = load_user_presets(path, builtin)
    assert errors == [] and set(presets) == {"mine", "theirs"}
    assert presets["mine"].opm.a_x_max == 1.5 and presets["theirs"].source == "drive 2"
    with pytest.raises(RequestError, match="built-in preset"):
        save_user_preset(path, "cautious", OPM(1.0, -1.1, 1.2, 0.7, 0.6), "x", builtin)
    with pytest.raises(RequestError, match="not a preset name"):
        save_user_preset(path, "my style", OPM(1.0, -1.1, 1.2, 0.7, 0.6), "x", builtin)
    assert [p.name for p in tmp_path.joinpath("sub").iterdir()] == ["user_presets.yaml"]
