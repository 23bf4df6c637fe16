"""Figures of a drive with matplotlib (PNG and SVG): the G-G diagram and the drive along the
route.

    from opm_control.tools.plots import write_drive_figures
    paths = write_drive_figures(out_dir, series, opms, labels)   # series: samples.npz

``series`` is what tools/closed_loop.py saves per drive (samples.npz): the 10 Hz truth (s,
speed, e_y, a_x, a_y, j_x, j_y), ``opm_index`` (which of ``opms`` is in force at each
sample), the drive's first and last sample ``i0``, ``i1``, and the first plan
(``plan_x``, ``plan_y``, ``plan_v``).

- gg.png / gg.svg: every sample of the drive as (a_y, a_x), coloured by the OPM in force,
  each OPM's acceleration box in its colour, and the paper's four driving styles
  (config/opm_presets.yaml: public transport, normal, aggressive, extremely aggressive; Bae
  et al. 2019, Fig. 3) in grey for reference;
- drive.png / drive.svg: along the route, the planned and driven speed, the lateral error
  with the 5 cm goal, and both jerks with the limits of the OPM in force.

No rclpy; matplotlib with its Agg backend (no display needed).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..opm import OPM, PAPER_STYLES, load_presets
#: Figure sizes (inches) at DPI: gg 720 x 640 px, drive 900 x 900 px.
DPI = 100
GG_SIZE = (7.2, 6.4)
DRIVE_SIZE = (9.0, 9.0)
#: The lateral error goal drawn on the drive figure (issue 12; the paper's 5 cm).
LATERAL_GOAL_M = 0.05
COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple")


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _window(series: Mapping) -> slice:
    return slice(int(series["i0"]), int(series["i1"]) + 1)


def _box(opm: OPM) -> tuple[list[float], list[float]]:
    return ([-opm.a_y_max, opm.a_y_max, opm.a_y_max, -opm.a_y_max, -opm.a_y_max],
            [opm.a_x_min, opm.a_x_min, opm.a_x_max, opm.a_x_max, opm.a_x_min])


def _gg_frame(ax, title: str) -> None:
    """A G-G diagram's axes: labels, title, the zero lines, equal scales."""
    ax.set_xlabel("a_y (m/s²)")
    ax.set_ylabel("a_x (m/s²)")
    ax.set_title(title)
    ax.axhline(0.0, color="0.85", lw=0.8, zorder=0)
    ax.axvline(0.0, color="0.85", lw=0.8, zorder=0)
    ax.grid(True, color="0.92")
    ax.set_aspect("equal", adjustable="datalim")


def gg_figure(series: Mapping, opms: Sequence[OPM], labels: Sequence[str] | None = None,
              title: str = "G-G diagram"):
    """The G-G diagram (a matplotlib Figure)."""
    plt = _pyplot()
    w = _window(series)
    a_x, a_y = np.asarray(series["a_x"])[w], np.asarray(series["a_y"])[w]
    which = np.asarray(series.get("opm_index", np.zeros(len(series["a_x"]), int)))[w]
    labels = list(labels) if labels else [f"OPM {k + 1}" for k in range(len(opms))]
    fig, ax = plt.subplots(figsize=GG_SIZE, dpi=DPI, layout="constrained")
    presets = load_presets()
    for name in PAPER_STYLES:
        if name in presets:
            bx, by = _box(presets[name].opm)
            ax.plot(bx, by, color="0.75", lw=1.0, zorder=1)
            ax.annotate(name.replace("_", " "), (bx[2], by[2]), fontsize=7, color="0.5",
                        xytext=(2, 2), textcoords="offset points")
    for k, opm in enumerate(opms):
        colour = COLOURS[k % len(COLOURS)]
        sel = which == k
        ax.scatter(a_y[sel], a_x[sel], s=5, alpha=0.5, color=colour, zorder=3,
                   label=f"{labels[k]} ({int(np.sum(sel))} samples)")
        bx, by = _box(opm)
        ax.plot(bx, by, color=colour, lw=1.8, ls="--", zorder=4)
    _gg_frame(ax, title)
    ax.legend(loc="lower left", fontsize=8, title="truth at 10 Hz; dashed: the OPM in force;"
              " grey: the paper's styles", title_fontsize=7)
    return fig


def learnt_gg_figure(result, title: str = "the learnt OPM", max_points: int = 6000):
    """A learnt drive's G-G diagram (learn.LearnResult): the estimator's (a_y, a_x) along the
    drive, the learnt box, its intervals (the inner and outer boxes, shaded between), the
    closest paper style dashed and the others in grey."""
    plt = _pyplot()
    est = result.estimate
    step = max(1, est.t.size // max_points)
    fig, ax = plt.subplots(figsize=GG_SIZE, dpi=DPI, layout="constrained")
    presets = load_presets()
    for name in PAPER_STYLES:
        if name in presets:
            bx, by = _box(presets[name].opm)
            closest = name == result.style
            ax.plot(bx, by, color="0.3" if closest else "0.75", lw=1.4 if closest else 1.0,
                    ls="--" if closest else "-", zorder=5 if closest else 1,
                    label=f"closest style: {name.replace('_', ' ')}" if closest else None)
            ax.annotate(name.replace("_", " "), (bx[2], by[2]), fontsize=7, color="0.5",
                        xytext=(2, 2), textcoords="offset points")
    ax.scatter(est.a_y[::step], est.a_x[::step], s=3, alpha=0.35, color=COLOURS[0], zorder=3,
               label=f"the drive (estimated, {est.t[-1] - est.t[0]:.0f} s)")
    lim = result.limits
    inner = OPM(*(min(abs(v) for v in lim[f].interval) * (-1 if f == "a_x_min" else 1)
                  for f in ("a_x_max", "a_x_min", "a_y_max", "j_x_max", "j_y_max")))
    outer = OPM(*(max(abs(v) for v in lim[f].interval) * (-1 if f == "a_x_min" else 1)
                  for f in ("a_x_max", "a_x_min", "a_y_max", "j_x_max", "j_y_max")))
    ox, oy = _box(outer)
    ix, iy = _box(inner)
    ax.plot(ox, oy, color=COLOURS[1], lw=0.8, ls=":", zorder=4,
            label=f"its {int(round(100 * result.confidence))} % intervals")
    ax.plot(ix, iy, color=COLOURS[1], lw=0.8, ls=":", zorder=4)
    bx, by = _box(result.opm)
    ax.plot(bx, by, color=COLOURS[1], lw=2.0, zorder=4, label=f"learnt: {result.opm}")
    _gg_frame(ax, title)
    ax.legend(loc="lower left", fontsize=7)
    return fig


def _plan_along_s(series: Mapping) -> tuple[np.ndarray, np.ndarray]:
    px, py = np.asarray(series.get("plan_x", [])), np.asarray(series.get("plan_y", []))
    pv = np.asarray(series.get("plan_v", []))
    if len(px) < 2:
        return np.zeros(0), np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))]), pv


def drive_figure(series: Mapping, opms: Sequence[OPM], labels: Sequence[str] | None = None,
                 title: str = "the drive along the route"):
    """Speed, lateral error and both jerks along the route (a matplotlib Figure)."""
    plt = _pyplot()
    w = _window(series)
    s = np.asarray(series["s"])[w]
    which = np.asarray(series.get("opm_index", np.zeros(len(series["s"]), int)))[w]
    labels = list(labels) if labels else [f"OPM {k + 1}" for k in range(len(opms))]
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=DRIVE_SIZE, dpi=DPI,
                             layout="constrained")
    ps, pv = _plan_along_s(series)
    if len(ps):
        axes[0].plot(ps, pv * 3.6, color="0.5", ls="--", lw=1.5, label="plan (first)")
    axes[0].plot(s, np.asarray(series["speed"])[w] * 3.6, color=COLOURS[0], lw=1.2,
                 label="driven (truth)")
    axes[0].set_ylabel("speed (km/h)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].plot(s, np.asarray(series["e_y"])[w] * 100.0, color=COLOURS[0], lw=1.0,
                 label="lateral error of the CG")
    for sign in (-1.0, 1.0):
        axes[1].axhline(sign * LATERAL_GOAL_M * 100.0, color="k", ls=":", lw=1.0,
                        label=f"±{LATERAL_GOAL_M * 100:g} cm" if sign > 0 else None)
    axes[1].set_ylabel("lateral error (cm)")
    axes[1].legend(loc="upper right", fontsize=8)
    for ax, key, lim_of, name in ((axes[2], "j_x", "j_x_max", "jerk_x"),
                                  (axes[3], "j_y", "j_y_max", "jerk_y")):
        ax.plot(s, np.asarray(series[key])[w], color=COLOURS[0], lw=0.8,
                label=f"{name} (0.1 s mean, truth)")
        limit = np.array([getattr(opms[int(k)], lim_of) if 0 <= int(k) < len(opms)
                          else np.nan for k in which])
        ax.plot(s, limit, color=COLOURS[1], lw=1.2, drawstyle="steps-post",
                label="limit of the OPM in force")
        ax.plot(s, -limit, color=COLOURS[1], lw=1.2, drawstyle="steps-post")
        ax.set_ylabel(f"{name} (m/s³)")
        ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(True, color="0.92")
    axes[-1].set_xlabel("distance along the route (m)")
    axes[0].set_title(title + (" — " + ", then ".join(labels) if labels else ""), fontsize=10)
    return fig


def write_drive_figures(out_dir: str | Path, series: Mapping, opms: Sequence[OPM],
                        labels: Sequence[str] | None = None, title: str = "") -> list[Path]:
    """gg.png, gg.svg, drive.png, drive.svg in out_dir; returns their paths."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for stem, fig in (("gg", gg_figure(series, opms, labels,
                                       f"G-G diagram{', ' + title if title else ''}")),
                      ("drive", drive_figure(series, opms, labels,
                                             title or "the drive along the route"))):
        for ext in ("png", "svg"):
            path = out / f"{stem}.{ext}"
            fig.savefig(path, dpi=DPI)
            paths.append(path)
        plt.close(fig)
    return paths
