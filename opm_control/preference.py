"""The passenger's preference: which OPM is active, how a change request is judged, and how the
last accepted one is kept across restarts. No rclpy: the `preference` node adapts this to ROS
parameters (opm_control/nodes/preference.py).

A request is a mapping of parameter names to values: 'preset' and/or the five OPM fields.
- preset=<name> selects a preset; its five values come with it.
- preset='custom' with some or all of the five values: the values not given stay as they are.
- the five values without a preset mean 'custom'.
A request is accepted whole or refused whole, with the reason.
"""
from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Mapping

import yaml

from .opm import CUSTOM, FIELDS, OPM, Limits, OPMError, Preset

PRESET_KEY = "preset"
STATE_VERSION = 1


@dataclass(frozen=True)
class Preference:
    name: str      # a preset name or 'custom'
    opm: OPM

    def describe(self) -> str:
        return f"{self.name} {self.opm}"


class RequestError(ValueError):
    """A change request that is refused; str() is the reason given to the passenger."""


def expand_request(request: Mapping[str, object], presets: Mapping[str, Preset]
                   ) -> dict[str, object]:
    """What a request means in full, so that it can be applied atomically: a named preset
    brings its five values, values alone bring preset='custom'. Conflicts are left for
    :func:`resolve_request` to refuse."""
    full = dict(request)
    values_given = any(f in full for f in FIELDS)
    name = full.get(PRESET_KEY)
    if name is None:
        if values_given:
            full[PRESET_KEY] = CUSTOM
    elif isinstance(name, str) and name != CUSTOM and name in presets and not values_given:
        full.update(presets[name].opm.as_dict())
    return full


def resolve_request(current: Preference, request: Mapping[str, object],
                    presets: Mapping[str, Preset], limits: Limits | None = None) -> Preference:
    """The preference a request asks for; raises RequestError with the reason if it must be
    refused. ``current`` is never changed."""
    unknown = sorted(set(request) - set(FIELDS) - {PRESET_KEY})
    if unknown:
        raise RequestError(f"{unknown[0]}: not a preference parameter")
    name = request.get(PRESET_KEY, CUSTOM)
    if not isinstance(name, str):
        raise RequestError(f"preset: must be a string, got {name!r}")
    if name != CUSTOM:
        if name not in presets:
            raise RequestError(f"preset: unknown preset {name!r} (known: "
                               f"{', '.join(sorted(presets))}, or '{CUSTOM}' with values)")
        wanted = presets[name].opm
        for field in FIELDS:
            if field in request and not _same(request[field], getattr(wanted, field)):
                raise RequestError(
                    f"{field}: preset {name!r} fixes it to {getattr(wanted, field):g}; "
                    f"set preset to '{CUSTOM}' to choose the values yourself")
        return Preference(name, wanted)
    values = current.opm.as_dict()
    values.update({f: request[f] for f in FIELDS if f in request})
    try:
        return Preference(CUSTOM, OPM.create(limits, **values))
    except OPMError as exc:
        raise RequestError(str(exc)) from exc


def _same(a: object, b: float) -> bool:
    try:
        return math.isclose(float(a), b, rel_tol=1e-12, abs_tol=1e-12)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


# -- persistence ------------------------------------------------------------------------------
class StateFileError(ValueError):
    """The state file is missing, unreadable or holds no valid preference."""


def default_state_file() -> Path:
    """$ROS_HOME/opm_control/preference.yaml ($ROS_HOME defaults to ~/.ros)."""
    ros_home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return Path(ros_home) / "opm_control" / "preference.yaml"


def _write_atomically(path: Path, header: str, doc: dict) -> None:
    """Write YAML atomically (temporary file + rename), so a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", dir=str(path.parent))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(header)
            yaml.safe_dump(doc, f, sort_keys=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def save_state(path: Path, pref: Preference) -> None:
    doc = {"version": STATE_VERSION, "preset": pref.name,
           "values": dict(zip(FIELDS, pref.opm.as_tuple())),
           "saved_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    _write_atomically(path, "# Last preference accepted by the opm_preference node. Safe to "
                      "delete.\n", doc)


def load_state(path: Path, presets: Mapping[str, Preset], limits: Limits | None = None
               ) -> Preference:
    """The preference saved in ``path``; StateFileError with the reason if there is none or
    it is not valid (a named preset that no longer exists, bad values, bad YAML)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StateFileError(f"{path}: no saved preference") from None
    except OSError as exc:
        raise StateFileError(f"{path}: cannot read: {exc}") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StateFileError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("values"), dict):
        raise StateFileError(f"{path}: not a preference file")
    name = doc.get("preset")
    if not isinstance(name, str):
        raise StateFileError(f"{path}: no preset name")
    request: dict[str, object] = {PRESET_KEY: name}
    if name == CUSTOM:
        request.update(doc["values"])
    placeholder = Preference(CUSTOM, OPM(1.0, -1.0, 1.0, 1.0, 1.0))
    try:
        if name == CUSTOM and set(doc["values"]) != set(FIELDS):
            raise RequestError(f"values: expected {', '.join(FIELDS)}")
        return resolve_request(placeholder, request, presets, limits)
    except RequestError as exc:
        raise StateFileError(f"{path}: {exc}") from exc


# -- user presets ---------------------------------------------------------------------------
USER_PRESETS_VERSION = 1
#: a user preset's name: a letter, then letters, digits, '_' or '-' (at most 40)
USER_PRESET_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,39}$")


def default_user_presets_file(state_file: Path | None = None) -> Path:
    """user_presets.yaml in the preference node's state folder (beside its state file)."""
    return Path(state_file or default_state_file()).parent / "user_presets.yaml"


def check_user_preset_name(name: object, builtin: Mapping[str, Preset]) -> str:
    """``name`` if it can name a user preset; RequestError with the reason otherwise."""
    if not isinstance(name, str) or not USER_PRESET_NAME.match(name):
        raise RequestError(f"name: {name!r} is not a preset name (a letter, then letters, "
                           f"digits, '_' or '-', at most 40)")
    if name == CUSTOM or name in builtin:
        raise RequestError(f"name: {name!r} is a built-in preset; choose another name")
    return name


def load_user_presets(path: Path, builtin: Mapping[str, Preset], limits: Limits | None = None
                      ) -> tuple[dict[str, Preset], list[str]]:
    """The user presets in ``path`` and what is wrong with it. A missing file is no presets
    and no error; an unreadable or corrupt file, no presets and its reason; a bad entry (a
    built-in's name, bad values) is left out with its reason. Never raises for the file's
    content."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}, []
    except OSError as exc:
        return {}, [f"{path}: cannot read: {exc}"]
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        return {}, [f"{path}: not valid YAML, ignored: {exc}"]
    if doc is None:
        return {}, []
    if not isinstance(doc, Mapping) or not isinstance(doc.get("presets"), Mapping):
        return {}, [f"{path}: not a user presets file (no 'presets' mapping), ignored"]
    out: dict[str, Preset] = {}
    errors: list[str] = []
    for name, entry in doc["presets"].items():
        try:
            check_user_preset_name(name, builtin)
            if not isinstance(entry, Mapping) or "values" not in entry:
                raise RequestError("no values")
            opm = OPM.from_sequence(entry["values"], limits)
        except (RequestError, OPMError, TypeError) as exc:
            errors.append(f"{path}: user preset {name!r} left out: {exc}")
            continue
        out[name] = Preset(name, opm, str(entry.get("source", "")).strip())
    return out, errors


def save_user_preset(path: Path, name: str, opm: OPM, source: str,
                     builtin: Mapping[str, Preset], extra: Mapping | None = None) -> None:
    """Add (or replace) the user preset ``name`` in ``path``, atomically; the file's other
    valid presets are kept. RequestError if the name is not allowed."""
    check_user_preset_name(name, builtin)
    opm.validate()
    current, _ = load_user_presets(path, builtin)
    try:    # the valid presets' entries as they are (with whatever else they note)
        raw = yaml.safe_load(Path(path).read_text(encoding="utf-8"))["presets"]
        presets = {n: dict(raw[n]) for n in current}
    except (OSError, yaml.YAMLError, TypeError, KeyError):
        presets = {}
    entry = {"values": [round(float(v), 4) for v in opm.as_tuple()], "source": source,
             "saved_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    if extra:
        entry.update(extra)
    presets[name] = entry
    _write_atomically(Path(path), "# The passenger's own presets (pref learn --name NAME). "
                      "Values in FIELDS order:\n# a_x_max, a_x_min, a_y_max, j_x_max, "
                      "j_y_max (m/s^2, m/s^3).\n",
                      {"version": USER_PRESETS_VERSION, "presets": presets})
