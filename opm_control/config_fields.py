"""Checked reads of fields from a parsed YAML document, shared by the config loaders
(control/config.py, vehicle/params.py, can/config.py). Every failure raises the loader's own
error class with the field's place in the file, e.g. "chassis.mass_kg: must be > 0, got -1".
No rclpy."""
from __future__ import annotations

import math
from typing import Any, Mapping


def section(doc: Any, key: str, file: str, error: type[Exception]) -> Mapping[str, Any]:
    """The mapping doc[key]."""
    if not isinstance(doc, Mapping) or not isinstance(doc.get(key), Mapping):
        raise error(f"{file}: missing section '{key}'")
    return doc[key]


def _finite(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def number(sec: Any, key: str, where: str, error: type[Exception], *, positive: bool = False,
           negative: bool = False, nonneg: bool = False) -> float:
    """sec[key] as a finite float, with the sign asked for."""
    if not isinstance(sec, Mapping) or key not in sec:
        raise error(f"{where}: missing '{key}'")
    v = sec[key]
    if not _finite(v):
        raise error(f"{where}.{key}: must be a finite number, got {v!r}")
    v = float(v)
    if positive and not v > 0:
        raise error(f"{where}.{key}: must be > 0, got {v:g}")
    if negative and not v < 0:
        raise error(f"{where}.{key}: must be < 0, got {v:g}")
    if nonneg and not v >= 0:
        raise error(f"{where}.{key}: must be >= 0, got {v:g}")
    return v


def numbers(sec: Any, key: str, n: int | None, where: str,
            error: type[Exception]) -> list[float]:
    """sec[key] as a non-empty list of finite floats, of length n unless n is None."""
    v = sec.get(key) if isinstance(sec, Mapping) else None
    if not isinstance(v, list) or not v or (n is not None and len(v) != n):
        raise error(f"{where}.{key}: must be a list of {n if n is not None else 'some'} "
                    f"numbers")
    for x in v:
        if not _finite(x):
            raise error(f"{where}.{key}: must hold finite numbers, got {x!r}")
    return [float(x) for x in v]
