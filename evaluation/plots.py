"""Figures of a flight in the manner of the paper's Figs. 6-10, rendered to PNG bytes with matplotlib's Agg
canvas (no pyplot, no global backend state, no display).

Colours follow the paper: truth blue, VIO estimate red, control (UKF) estimate green; setpoint black dashed.
World W is NED: z plots are drawn with the axis inverted so that climbing goes up the page.
"""
from __future__ import annotations

import base64
import io
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

AXES = ("x", "y", "z")
TRUE, VIO, CONTROL, SETPOINT = "tab:blue", "tab:red", "tab:green", "black"


def to_png(fig: Figure, dpi: int = 90) -> bytes:
    """Render a figure to PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def png_data_uri(png: bytes) -> str:
    """A ``data:image/png;base64,...`` URI for embedding in HTML."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


Series = tuple  # (t (M,), values (M, 3), label, colour[, marker]): with a marker, points without a line


def _plot_series(ax, s: Series, i: int) -> None:
    te, ve, label, colour = s[:4]
    marker = s[4] if len(s) > 4 else None
    if marker:
        ax.plot(te, ve[:, i], linestyle="none", marker=marker, ms=2.5, color=colour, alpha=0.8, label=label,
                zorder=4)
    else:
        ax.plot(te, ve[:, i], color=colour, lw=0.8, alpha=0.8, label=label, zorder=2)


def per_axis(t: np.ndarray, true: np.ndarray, desired: np.ndarray | None, extra: Sequence[Series],
             quantity: str, unit: str) -> Figure:
    """Three stacked panels x, y, z against time: truth, desired (dashed) and any estimate series.

    t (N,) [s]; true, desired (N, 3); ``extra`` = (t_k, values_k (M, 3), label, colour[, marker]) tuples
    (with a marker, e.g. ".", the samples are drawn as points: the VIO keyframes).
    """
    fig = Figure(figsize=(9, 6.5))
    axs = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axs):
        if desired is not None:
            ax.plot(t, desired[:, i], "--", color=SETPOINT, lw=1.0, label="desired")
        ax.plot(t, true[:, i], color=TRUE, lw=1.2, label="truth", zorder=3)
        for s in extra:
            _plot_series(ax, s, i)
        ax.set_ylabel(f"{quantity} {AXES[i]} [{unit}]" + (" (NED, down)" if i == 2 else ""))
        if i == 2:
            ax.invert_yaxis()
        ax.grid(True, alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8, ncol=4)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(f"{quantity} per axis")
    return fig


def error_per_axis(series: Sequence[Series], quantity: str, unit: str,
                   band: tuple[np.ndarray, np.ndarray, str] | None = None,
                   span: tuple[float, float] | None = None) -> Figure:
    """Estimate errors against the ground truth per axis: three stacked panels of (t, error (M, 3), label,
    colour[, marker]) series, optionally a +-band (t (K,), half-width (K, 3), label) shaded around zero (e.g.
    3 sigma of the VIO covariance) and the span (t0, t1) [s] the metrics cover marked by vertical lines."""
    fig = Figure(figsize=(9, 6.5))
    axs = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axs):
        if band is not None:
            tb, hw, label = band
            ax.fill_between(tb, -hw[:, i], hw[:, i], color=VIO, alpha=0.12, lw=0, label=label, zorder=1)
        ax.axhline(0.0, color="0.5", lw=0.6)
        for s in series:
            _plot_series(ax, s, i)
        if span is not None:
            for tv in span:
                ax.axvline(tv, color="0.4", lw=0.8, ls=":")
            inside = [np.abs(s[1][(s[0] >= span[0]) & (s[0] <= span[1]), i]) for s in series]
            top = max((float(np.max(a)) for a in inside if a.size), default=0.0)
            if top > 0.0:  # scaled to the evaluated span: a take-off or landing transient does not flatten it
                ax.set_ylim(-1.3 * top, 1.3 * top)
        ax.set_ylabel(f"{quantity} error {AXES[i]} [{unit}]")
        ax.grid(True, alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8, ncol=4)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(f"{quantity} estimate error per axis (estimate - ground truth)")
    return fig


def path_3d(p_true: np.ndarray, p_setpoint: np.ndarray | None,
            p_est: np.ndarray | None = None) -> Figure:
    """The flown path and the setpoint path in 3-D (NED axes, z inverted so that up is up). (N, 3) each."""
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if p_setpoint is not None:
        ax.plot(p_setpoint[:, 0], p_setpoint[:, 1], p_setpoint[:, 2], "--", color=SETPOINT, lw=1.0,
                label="setpoint")
    ax.plot(p_true[:, 0], p_true[:, 1], p_true[:, 2], color=TRUE, lw=1.2, label="truth")
    if p_est is not None:
        ax.plot(p_est[:, 0], p_est[:, 1], p_est[:, 2], color=CONTROL, lw=0.8, label="estimate")
    ax.set_xlabel("x north [m]")
    ax.set_ylabel("y east [m]")
    ax.set_zlabel("z down [m]")
    ax.invert_zaxis()
    ax.invert_yaxis()  # seen from above-left with east to the right of north, as on a map
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("3-D path")
    return fig


def phase_segments(phase: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of equal phase code: (start index, end index exclusive, code)."""
    phase = np.asarray(phase)
    if phase.size == 0:
        return []
    cuts = np.nonzero(np.diff(phase) != 0)[0] + 1
    starts = np.r_[0, cuts]
    ends = np.r_[cuts, phase.size]
    return [(int(a), int(b), int(phase[a])) for a, b in zip(starts, ends)]


def error_over_time(t: np.ndarray, err_norm: np.ndarray, phase: np.ndarray | None = None,
                    phase_names: Sequence[str] | None = None, tilt_deg: np.ndarray | None = None) -> Figure:
    """Tracking error norm |p - p_d| [m] against time with the mission phases shaded; the tilt [deg] below
    when given."""
    fig = Figure(figsize=(9, 4.5 if tilt_deg is None else 6))
    axs = fig.subplots(1 if tilt_deg is None else 2, 1, sharex=True, squeeze=False)[:, 0]
    ax = axs[0]
    if phase is not None:
        cmap = ["#dbe9f6", "#fde0c5", "#d9f0d3", "#e7d4e8", "#fff2ae", "#f0f0f0", "#c7e9c0", "#fcbba1"]
        seen: set[int] = set()
        for a, b, code in phase_segments(phase):
            name = (str(phase_names[code]) if phase_names is not None and 0 <= code < len(phase_names)
                    else f"phase {code}")
            t1 = t[b] if b < len(t) else t[-1]
            for axk in axs:
                axk.axvspan(t[a], t1, color=cmap[code % len(cmap)], alpha=0.8, lw=0,
                            label=None if (code in seen or axk is not ax) else name)
            seen.add(code)
    ax.plot(t, err_norm, color="tab:red", lw=1.0, label="|p - p_d|")
    ax.set_ylabel("position error [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    if tilt_deg is not None:
        axs[1].plot(t, tilt_deg, color="tab:purple", lw=1.0)
        axs[1].set_ylabel("tilt [deg]")
        axs[1].grid(True, alpha=0.3)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle("tracking error and phases")
    return fig
