"""Online estimate of a pedal's first-order lag (throttle -> drive force, brake -> brake
force) from the commands the controller sent and the positions the car reports. No rclpy.

A bank of first-order models, one per candidate time constant (``factors`` x the nominal
one), is started from the reported position at the beginning of each window and driven by
the commands sent during it (exact discretisation, the command held over each period); at the
window's end each candidate's squared prediction error is added to its score, which forgets
old windows geometrically. Windows in which the command stays close to the position (nothing
to tell the lags apart) are not scored. The estimate is the minimum of the score, refined by
a parabola through it and its two neighbours (in log tau); it is reported once enough windows
were scored and the minimum stands out from the bank's mean score.

Why windows rather than a one-step regression: the reported positions are quantised (the DBC's
resolution), and in a 20 ms step the position moves by less than a quantum when the command is
near it; a regression on such steps is biased towards a slow lag (the quantisation noise is in
its regressor). Over a window of ~1 s the response is many quanta and the start is re-anchored
to the report, so the bank's models cannot drift.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LagEstimatorConfig:
    factors: tuple = (0.6, 0.75, 0.9, 1.0, 1.1, 1.25, 1.4, 1.6, 1.8, 2.1, 2.5)
    window_s: float = 1.0          # s per scored window
    excitation: float = 0.02       # a window counts when |command - position| exceeds this
    forget: float = 0.97           # score kept per scored window
    min_windows: int = 8           # scored windows before an estimate is reported
    contrast: float = 0.5          # minimum score below this share of the bank's mean


class LagEstimator:
    """One pedal. ``update(t, command, position)`` once per controller period, ``command``
    the command sent in the previous period (what the actuator followed meanwhile),
    ``position`` the car's latest report (None: no report, the window is dropped)."""

    def __init__(self, tau_nominal: float, config: LagEstimatorConfig | None = None):
        self.cfg = config or LagEstimatorConfig()
        self.taus = float(tau_nominal) * np.asarray(self.cfg.factors, dtype=float)
        self.score = np.zeros(len(self.taus))
        self.windows = 0
        self._model: np.ndarray | None = None
        self._t0 = self._t = 0.0
        self._excited = False

    def update(self, t: float, command: float, position: float | None) -> None:
        if position is None or not math.isfinite(position):
            self._model = None
            return
        if self._model is None:
            self._model = np.full(len(self.taus), float(position))
            self._t0 = self._t = t
            self._excited = False
            return
        dt = t - self._t
        if dt <= 0.0:
            return
        self._t = t
        if abs(command - float(np.mean(self._model))) > self.cfg.excitation:
            self._excited = True
        self._model += (command - self._model) * (1.0 - np.exp(-dt / self.taus))
        if t - self._t0 >= self.cfg.window_s - 1e-9:
            if self._excited:
                self.score = self.cfg.forget * self.score + (position - self._model) ** 2
                self.windows += 1
            self._model = np.full(len(self.taus), float(position))
            self._t0 = t
            self._excited = False

    def estimate(self) -> float | None:
        """The time constant (s), or None while the windows cannot tell it yet."""
        if self.windows < self.cfg.min_windows:
            return None
        s = self.score
        i = int(np.argmin(s))
        if not s[i] <= self.cfg.contrast * float(np.mean(s)):
            return None
        x = np.log(self.taus)
        if 0 < i < len(s) - 1:
            # parabola through the minimum and its neighbours (in log tau)
            x0, x1, x2 = x[i - 1], x[i], x[i + 1]
            y0, y1, y2 = s[i - 1], s[i], s[i + 1]
            den = (x0 - x1) * (x0 - x2) * (x1 - x2)
            a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
            b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
            if a > 0.0:
                return float(math.exp(min(max(-b / (2.0 * a), x0), x2)))
        return float(self.taus[i])
