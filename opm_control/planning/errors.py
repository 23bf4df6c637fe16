"""The one error type of the planning core."""
from __future__ import annotations


class PlanningError(ValueError):
    """Bad input (route, OPM, state) or a solve that did not give a usable profile.

    ``str()`` is a readable sentence; ``reason`` is a short machine-readable tag
    (e.g. ``'route'``, ``'opm'``, ``'state'``, ``'solver'``)."""

    def __init__(self, message: str, reason: str = "input"):
        super().__init__(message)
        self.reason = reason
