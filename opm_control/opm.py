"""The Occupant's Preference Metric (OPM): the core type, its presets, validation and G-G compliance.

OPM = {a_x_max, a_x_min, a_y_max, j_x_max, j_y_max} (Bae et al. 2019, eq. 1), SI units:
accelerations in m/s^2, jerks in m/s^3. a_x_min is the deceleration limit and is negative.
The acceleration region is the box a_x_min <= a_x <= a_x_max, |a_y| <= a_y_max on the G-G
diagram; the jerk region is |j_x| <= j_x_max, |j_y| <= j_y_max.

Pure Python and numpy: no rclpy import (see docs/architecture.md).
"""
from __future__ import annotations

import math
from dataclasses import astuple, dataclass
from functools import lru_cache
from numbers import Real
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import yaml

from .paths import config_path

#: The five fields, in the order used everywhere (messages, CLI, YAML lists).
FIELDS: tuple[str, ...] = ("a_x_max", "a_x_min", "a_y_max", "j_x_max", "j_y_max")
UNITS: dict[str, str] = {
    "a_x_max": "m/s^2", "a_x_min": "m/s^2", "a_y_max": "m/s^2",
    "j_x_max": "m/s^3", "j_y_max": "m/s^3",
}
DESCRIPTIONS: dict[str, str] = {
    "a_x_max": "longitudinal acceleration limit (positive)",
    "a_x_min": "longitudinal deceleration limit (negative)",
    "a_y_max": "lateral acceleration limit |a_y| (positive)",
    "j_x_max": "longitudinal jerk limit |jerk_x| (positive)",
    "j_y_max": "lateral jerk limit |jerk_y| (positive)",
}
#: Name of a preference that is not one of the presets.
CUSTOM = "custom"
#: The paper's driving styles on its G-G diagram (Bae et al. 2019, Fig. 2), presets of
#: config/opm_presets.yaml: drawn on the drive's G-G figure (tools/plots.py), and the styles
#: a learnt OPM is said to be closest to (learn.py).
PAPER_STYLES = ("public_transport", "normal", "aggressive", "extremely_aggressive")

PRESETS_FILE = "opm_presets.yaml"


class OPMError(ValueError):
    """An OPM that must not be used. ``field`` names the offending field (or fields, joined
    by '+'), ``rule`` the rule it breaks; str() is a sentence a passenger can read."""

    def __init__(self, field: str, rule: str, message: str):
        super().__init__(message)
        self.field = field
        self.rule = rule


@dataclass(frozen=True)
class Limits:
    """What any OPM must respect: physics, not preference."""
    max_abs_accel: float = 9.81
    max_jerk: float = 25.0


@dataclass(frozen=True)
class OPM:
    """One occupant preference. Construct with :meth:`create` (validates) or
    :meth:`from_sequence`; the plain constructor does not validate."""
    a_x_max: float
    a_x_min: float
    a_y_max: float
    j_x_max: float
    j_y_max: float

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def create(cls, limits: Limits | None = None, **values: object) -> "OPM":
        """Validated OPM from keyword values; raises OPMError naming the field and rule."""
        unknown = sorted(set(values) - set(FIELDS))
        if unknown:
            raise OPMError(unknown[0], "unknown", f"{unknown[0]}: not an OPM field "
                           f"(fields are {', '.join(FIELDS)})")
        missing = [f for f in FIELDS if f not in values]
        if missing:
            raise OPMError(missing[0], "missing", f"{missing[0]}: missing")
        for name in FIELDS:
            _check_number(name, values[name])
        opm = cls(**{f: float(values[f]) for f in FIELDS})  # type: ignore[arg-type]
        opm.validate(limits)
        return opm

    @classmethod
    def from_sequence(cls, seq: Sequence[object], limits: Limits | None = None) -> "OPM":
        """Validated OPM from five values in FIELDS order."""
        seq = list(seq)
        if len(seq) != len(FIELDS):
            raise OPMError("values", "count",
                           f"values: an OPM has {len(FIELDS)} values ({', '.join(FIELDS)}), "
                           f"got {len(seq)}")
        return cls.create(limits, **dict(zip(FIELDS, seq)))

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        return astuple(self)  # type: ignore[return-value]

    def as_dict(self) -> dict[str, float]:
        return dict(zip(FIELDS, self.as_tuple()))

    def __str__(self) -> str:
        return ("{a_x +%.3g, a_x %.3g, |a_y| %.3g m/s^2, |jerk_x| %.3g, |jerk_y| %.3g m/s^3}"
                % self.as_tuple())

    # -- validation ---------------------------------------------------------------------------
    def validate(self, limits: Limits | None = None) -> None:
        """Raise OPMError for the first rule this OPM breaks."""
        lim = limits or load_limits()
        for name in FIELDS:
            _check_number(name, getattr(self, name))
        if not self.a_x_max > 0.0:
            raise OPMError("a_x_max", "sign",
                           f"a_x_max: must be positive (acceleration limit), got {self.a_x_max:g}")
        if not self.a_x_min < 0.0:
            raise OPMError("a_x_min", "sign",
                           f"a_x_min: must be negative (deceleration limit), got {self.a_x_min:g}")
        if not self.a_y_max > 0.0:
            raise OPMError("a_y_max", "sign",
                           f"a_y_max: must be positive (limit on |a_y|), got {self.a_y_max:g}")
        for name in ("j_x_max", "j_y_max"):
            value = getattr(self, name)
            if not value > 0.0:
                raise OPMError(name, "sign",
                               f"{name}: must be positive (limit on |jerk|), got {value:g}")
        g = lim.max_abs_accel
        for name in ("a_x_max", "a_x_min", "a_y_max"):
            value = getattr(self, name)
            if abs(value) > g:
                raise OPMError(name, "tyre_limit",
                               f"{name}: |{value:g}| m/s^2 is beyond what tyres allow "
                               f"(at most {g:g} m/s^2, about 1 g)")
        for name in ("a_x_max", "a_x_min"):
            corner = math.hypot(getattr(self, name), self.a_y_max)
            if corner > g:
                raise OPMError(f"{name}+a_y_max", "tyre_limit",
                               f"{name}+a_y_max: the G-G corner ({getattr(self, name):g}, "
                               f"{self.a_y_max:g}) needs {corner:.2f} m/s^2 of grip, beyond "
                               f"what tyres allow (at most {g:g} m/s^2)")
        for name in ("j_x_max", "j_y_max"):
            value = getattr(self, name)
            if value > lim.max_jerk:
                raise OPMError(name, "jerk_limit",
                               f"{name}: {value:g} m/s^3 is beyond any comfort setting "
                               f"(at most {lim.max_jerk:g} m/s^3)")

    # -- G-G compliance -----------------------------------------------------------------------
    def lenient(self, other: "OPM") -> "OPM":
        """The more lenient of two OPMs in each field: what a change of preference from one
        to the other may use while it takes effect (the planner's transition)."""
        return OPM(max(self.a_x_max, other.a_x_max), min(self.a_x_min, other.a_x_min),
                   max(self.a_y_max, other.a_y_max), max(self.j_x_max, other.j_x_max),
                   max(self.j_y_max, other.j_y_max))

    def accel_inside(self, a_x: np.ndarray, a_y: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean mask: which (a_x, a_y) samples lie inside the OPM box, widened by the
        relative tolerance ``tol`` (0.01 = 1 %)."""
        a_x = np.asarray(a_x, dtype=float)
        a_y = np.asarray(a_y, dtype=float)
        k = 1.0 + tol
        return ((a_x <= self.a_x_max * k) & (a_x >= self.a_x_min * k)
                & (np.abs(a_y) <= self.a_y_max * k))

    def jerk_inside(self, j_x: np.ndarray, j_y: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean mask: which (j_x, j_y) samples lie inside the jerk limits."""
        j_x = np.asarray(j_x, dtype=float)
        j_y = np.asarray(j_y, dtype=float)
        k = 1.0 + tol
        return (np.abs(j_x) <= self.j_x_max * k) & (np.abs(j_y) <= self.j_y_max * k)


@dataclass(frozen=True)
class Compliance:
    """Share of samples inside the OPM: the acceleration box, as the paper reports it (88.3 %
    cautious, 81.4 % aggressive, in simulation), and the jerk limits, which it did not
    measure."""
    samples: int
    accel_fraction: float
    jerk_fraction: float | None

    def as_dict(self) -> dict[str, object]:
        return {"samples": self.samples,
                "accel_compliance_pct": round(100.0 * self.accel_fraction, 3),
                "jerk_compliance_pct": (None if self.jerk_fraction is None
                                        else round(100.0 * self.jerk_fraction, 3))}


def compliance(opm: OPM, a_x: Iterable[float], a_y: Iterable[float],
               j_x: Iterable[float] | None = None, j_y: Iterable[float] | None = None,
               tol: float = 0.0) -> Compliance:
    """Fraction of samples inside the OPM acceleration box and, if jerks are given, inside
    the jerk limits. NaN samples count as outside. Raises ValueError on mismatched lengths
    or no samples."""
    ax = np.asarray(list(a_x) if not isinstance(a_x, np.ndarray) else a_x, dtype=float)
    ay = np.asarray(list(a_y) if not isinstance(a_y, np.ndarray) else a_y, dtype=float)
    if ax.shape != ay.shape or ax.ndim != 1:
        raise ValueError(f"a_x and a_y must be 1-D of equal length, got {ax.shape} and {ay.shape}")
    if ax.size == 0:
        raise ValueError("no samples")
    accel = float(np.mean(opm.accel_inside(ax, ay, tol)))
    jerk = None
    if j_x is not None or j_y is not None:
        if j_x is None or j_y is None:
            raise ValueError("give both j_x and j_y, or neither")
        jx = np.asarray(j_x, dtype=float)
        jy = np.asarray(j_y, dtype=float)
        if jx.shape != jy.shape or jx.ndim != 1 or jx.size == 0:
            raise ValueError(f"j_x and j_y must be 1-D of equal, non-zero length, "
                             f"got {jx.shape} and {jy.shape}")
        jerk = float(np.mean(opm.jerk_inside(jx, jy, tol)))
    return Compliance(samples=int(ax.size), accel_fraction=accel, jerk_fraction=jerk)


# -- presets ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Preset:
    name: str
    opm: OPM
    source: str


def _check_number(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise OPMError(name, "type", f"{name}: must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise OPMError(name, "finite", f"{name}: must be a finite number, got {float(value)}")


def _read_presets_file(path: Path) -> tuple[Limits, dict[str, Preset]]:
    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, Mapping) or not isinstance(doc.get("presets"), Mapping):
        raise ValueError(f"{path}: expected a mapping with 'presets'")
    val = doc.get("validation") or {}
    limits = Limits(max_abs_accel=float(val.get("max_abs_accel", Limits.max_abs_accel)),
                    max_jerk=float(val.get("max_jerk", Limits.max_jerk)))
    presets: dict[str, Preset] = {}
    for name, entry in doc["presets"].items():
        if name == CUSTOM:
            raise ValueError(f"{path}: '{CUSTOM}' is reserved, not a preset name")
        try:
            opm = OPM.from_sequence(entry["values"], limits)
        except (OPMError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: preset {name!r} is invalid: {exc}") from exc
        presets[str(name)] = Preset(str(name), opm, str(entry.get("source", "")).strip())
    return limits, presets


@lru_cache(maxsize=8)
def _load(path: str) -> tuple[Limits, dict[str, Preset]]:
    return _read_presets_file(Path(path))


def load_presets(path: str | Path | None = None) -> dict[str, Preset]:
    """All presets by name, from config/opm_presets.yaml unless ``path`` is given."""
    return dict(_load(str(path or config_path(PRESETS_FILE)))[1])


def load_limits(path: str | Path | None = None) -> Limits:
    return _load(str(path or config_path(PRESETS_FILE)))[0]


def preset(name: str, path: str | Path | None = None) -> OPM:
    """The OPM of a named preset; KeyError lists the known names."""
    presets = load_presets(path)
    if name not in presets:
        raise KeyError(f"unknown preset {name!r} (known: {', '.join(sorted(presets))})")
    return presets[name].opm


def parse(text: str, path: str | Path | None = None) -> OPM:
    """A preset name, or five comma-separated numbers in FIELDS order ('0.9,-0.9,0.9,0.6,0.6').
    Raises OPMError or KeyError with a readable reason."""
    text = text.strip()
    if "," in text:
        parts = [p.strip() for p in text.split(",")]
        values: list[object] = []
        for field, part in zip(FIELDS, parts):
            try:
                values.append(float(part))
            except ValueError:
                raise OPMError(field, "type", f"{field}: must be a number, got {part!r}") from None
        values.extend(parts[len(FIELDS):])
        return OPM.from_sequence(values, load_limits(path))
    return preset(text, path)
