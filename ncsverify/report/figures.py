"""Figures of the campaign report, drawn with matplotlib's Agg canvas, never pyplot.

Every figure here is aggregate (histograms, binned statistics, envelopes over runs), so its size
does not grow with the number of runs: a 10,000-run campaign's report stays a few hundred kB.
Figures are embedded as SVG (vector: crisp on screen and in print; text kept as text, not glyph
paths, so files stay small). :func:`plot_run_panels` is public: the paper's Fig. 7/9 panels of one
run, reused by ``simulate --plot`` and ``replay``.
"""

from __future__ import annotations

import base64
import functools
import io
import itertools
import math
import re
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter
from matplotlib.typing import RcKeyType

from ncsverify.errors import ConfigError
from ncsverify.plant.base import Signals
from ncsverify.plant.drivetrain import DRIVETRAIN_SIGNALS

__all__ = [
    "MODE_NAMES",
    "DecisionPath",
    "EmbeddedFigure",
    "aligned_edges",
    "bin_counts",
    "decimate",
    "degenerate",
    "degenerate_text",
    "embed",
    "new_figure",
    "plot_controller_comparison",
    "plot_decision_paths",
    "plot_delay_histograms",
    "plot_lambda_ramp",
    "plot_latency",
    "plot_margin_comparison",
    "plot_margin_histograms",
    "plot_margins_vs_parameter",
    "plot_run_panels",
    "plot_violation",
]

#: Clutch modes of (27)–(28), docs/method.md §2.
MODE_NAMES = dict(DRIVETRAIN_SIGNALS.mode_names)

_RC: dict[RcKeyType, Any] = {
    "svg.fonttype": "none",  # text as <text>, not paths: far smaller files
    "svg.hashsalt": "ncsverify",  # deterministic element ids
    "font.size": 8.5,
    "axes.titlesize": 9,
    "axes.labelsize": 8.5,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "legend.fontsize": 7.5,
    "legend.framealpha": 0.8,
}
_PASS, _FAIL, _REF, _BOUND = "#3b75af", "#c0392b", "#555555", "#e67e22"


def _styled(fn):
    """Run a plotting function under the report's rcParams (font sizes apply at creation)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with rc_context(_RC):
            return fn(*args, **kwargs)

    return wrapper


@dataclass(frozen=True, slots=True, kw_only=True)
class EmbeddedFigure:
    """A figure ready for the page: title, alt text, caption and a ``data:`` URI (SVG)."""

    key: str
    title: str
    alt: str
    caption: str
    uri: str

    def __post_init__(self) -> None:
        if not self.uri.startswith("data:image/svg+xml;base64,"):
            raise ConfigError(f"EmbeddedFigure.uri must be an SVG data URI, got {self.uri[:40]!r}")
        if not self.alt.strip():
            raise ConfigError(f"EmbeddedFigure {self.key!r} needs alt text")


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on an Agg canvas (no pyplot, no global state).

    No layout engine: constrained layout doubles the drawing time, so each figure sets its
    margins with ``subplots_adjust``.
    """
    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def _adjust(fig: Figure, *, rows: int, top_in: float = 0.55, bottom_in: float = 0.5,
            hspace: float = 0.75, wspace: float = 0.35, left: float = 0.09) -> None:  # fmt: skip
    """Margins in inches at top/bottom (title, x labels) whatever the figure's height."""
    h = fig.get_figheight()
    fig.subplots_adjust(
        left=left, right=0.98, top=1.0 - top_in / h, bottom=bottom_in / h,
        hspace=hspace, wspace=wspace,
    )  # fmt: skip


_LONG_DECIMAL = re.compile(rb"(\d\.\d{2})\d+")
_PATH_BREAK = re.compile(rb" ?\n(?=[LMCQz])")


def svg_bytes(fig: Figure) -> bytes:
    """The figure as SVG bytes without date/creator metadata (deterministic output).

    Coordinates are cut to 2 decimals (1/100 of a point: invisible at any print size) and path
    commands joined on one line, which shrinks the file by about a third.
    """
    buf = io.BytesIO()
    with rc_context(_RC):
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    data = _LONG_DECIMAL.sub(rb"\1", buf.getvalue())
    return _PATH_BREAK.sub(b" ", data)


def embed(fig: Figure, *, key: str, title: str, alt: str, caption: str = "") -> EmbeddedFigure:
    """Render ``fig`` to an SVG ``data:`` URI (shown with ``<img>``, so it cannot run script)."""
    data = base64.b64encode(svg_bytes(fig)).decode("ascii")
    return EmbeddedFigure(
        key=key, title=title, alt=alt, caption=caption, uri=f"data:image/svg+xml;base64,{data}"
    )


def decimate(t: np.ndarray, y: np.ndarray, *, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep the first/last sample and each bin's min and max (an envelope that shows extremes).

    Parameters
    ----------
    t, y : (K,) arrays
    max_points : int
        Upper bound on the number of points kept (about two per bin).
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    n = len(y)
    if n <= max_points or max_points < 4:
        return t, y
    bins = max_points // 2 - 1
    edges = np.linspace(0, n, bins + 1).astype(int)
    keep = [0, n - 1]
    filled_lo = np.where(np.isnan(y), np.inf, y)
    filled_hi = np.where(np.isnan(y), -np.inf, y)
    for lo, hi in itertools.pairwise(edges):
        if hi > lo:
            keep.append(lo + int(np.argmin(filled_lo[lo:hi])))
            keep.append(lo + int(np.argmax(filled_hi[lo:hi])))
    idx = np.unique(keep)
    return t[idx], y[idx]


def _col(frame: pd.DataFrame, name: str) -> np.ndarray | None:
    return frame[name].to_numpy(dtype=float) if name in frame.columns else None


@_styled
def plot_run_panels(
    frame: pd.DataFrame,
    *,
    title: str,
    max_points: int = 2000,
    signals: Signals | None = None,
) -> Figure:
    """The paper's Fig. 7/9 panels for one run, sharing the time axis, in the plant's terms.

    Panels: (a) the output against the reference, (b) the input computed by the controller and
    applied at the plant (one panel per input for a plant with several, columns ``u<j>``),
    (c) axle wrap ωe/(g_t g_f) − ωw (rad/s, the drivetrain's), (d) λ*_k
    of Problem 2 with its ramp bound (18) (symmetric-log scale: λ* is often 0), (e) the mode.
    Names and units come from ``signals`` (default: the drivetrain's, vehicle speed in km/h,
    engine torque in Nm, the clutch modes (27)–(28)). Panels without data are left out: absent
    columns, a λ* that is NaN throughout (a controller without the CLF relaxation) and a mode
    panel for a plant with fewer than two named modes.

    Parameters
    ----------
    frame : DataFrame
        One run's trace, ``ncsverify.sim.trace.BatchTrace.run_frame`` columns (``t_s`` required).
    title : str
        Figure title (shown as text; matplotlib escapes it in SVG).
    signals : Signals, optional
        The plant's names and units (``ncsverify.plant.base.signals_of(plant)``).
    max_points : int
        Longer series are drawn as a min/max envelope of about this many points (:func:`decimate`),
        which keeps the extremes and the file small.

    Returns
    -------
    matplotlib.figure.Figure
        On an Agg canvas; save with ``fig.savefig(path)``.
    """
    if "t_s" not in frame.columns:
        raise ConfigError("plot_run_panels needs a 't_s' column (a BatchTrace.run_frame table)")
    sig = DRIVETRAIN_SIGNALS if signals is None else signals
    t = frame["t_s"].to_numpy(dtype=float)
    panels = []
    if "reference" in frame.columns or "output" in frame.columns:
        panels.append("speed")
    if "u" in frame.columns or "u_applied" in frame.columns:
        panels.append("torque")
    # Several inputs (docs/method.md §6.1.2): one panel per input, columns u<j>, u_applied<j>.
    n_inputs = 0
    while f"u{n_inputs + 1}" in frame.columns:
        n_inputs += 1
    panels.extend(f"input{j}" for j in range(n_inputs))
    input_labels = sig.input_labels() if n_inputs else []
    if len(input_labels) != n_inputs:
        input_labels = [f"u{j + 1}" for j in range(n_inputs)]
    if "axle_wrap" in frame.columns:
        panels.append("wrap")
    if "lam" in frame.columns and np.isfinite(frame["lam"].to_numpy(dtype=float)).any():
        panels.append("lambda")
    if "mode" in frame.columns and len(sig.mode_names) > 1:
        panels.append("mode")
    if not panels:
        raise ConfigError("plot_run_panels: the frame has none of the plotted columns")
    heights = [0.6 if p == "mode" else 1.0 for p in panels]
    fig = new_figure(7.5, 1.45 * sum(heights) + 0.6)
    axes = fig.subplots(len(panels), 1, sharex=True, gridspec_kw={"height_ratios": heights})
    axes = np.atleast_1d(axes)

    def line(ax, name, **kw):
        y = _col(frame, name)
        if y is not None:
            ax.plot(*decimate(t, y, max_points=max_points), **kw)

    for ax, panel in zip(axes, panels, strict=True):
        if panel == "speed":
            line(ax, "reference", color=_REF, ls="--", lw=1.0, label="reference")
            line(ax, "output", color=_PASS, lw=1.2, label=sig.output)
            ax.set_ylabel(sig.label("output"))
            ax.set_title(f"(a) {sig.output} and reference")
        elif panel == "torque":
            line(ax, "u", color=_BOUND, lw=1.0, drawstyle="steps-post", label="computed u_k")
            line(ax, "u_applied", color=_PASS, lw=1.0, drawstyle="steps-post", label="applied")
            ax.set_ylabel(sig.label("input"))
            ax.set_title(f"(b) {sig.input}: computed and applied")
        elif panel.startswith("input"):
            j = int(panel[len("input"):])
            line(ax, f"u{j + 1}", color=_BOUND, lw=1.0, drawstyle="steps-post",
                 label="computed u_k")  # fmt: skip
            line(ax, f"u_applied{j + 1}", color=_PASS, lw=1.0, drawstyle="steps-post",
                 label="applied")  # fmt: skip
            name = (sig.input_names[j] if len(sig.input_names) == n_inputs
                    else f"input {j + 1}")  # fmt: skip
            ax.set_ylabel(input_labels[j])
            ax.set_title(f"(b{j + 1}) {name}: computed and applied")
        elif panel == "wrap":
            line(ax, "axle_wrap", color=_PASS, lw=1.0)
            ax.set_ylabel("axle wrap (rad/s)")
            ax.set_title("(c) axle wrap ωe/(g_t g_f) − ωw")
        elif panel == "lambda":
            line(ax, "ramp", color=_FAIL, ls="--", lw=1.0, label="ramp bound (18)")
            line(ax, "lam", color=_PASS, lw=1.0, drawstyle="steps-post", label="λ*_k")
            ax.set_yscale("symlog", linthresh=1.0)
            ax.set_ylabel("λ (V units)")
            ax.set_title("(d) relaxation λ*_k of Problem 2 and its ramp (18)")
        elif panel == "mode":
            line(ax, "mode", color=_PASS, lw=1.2, drawstyle="steps-post")
            modes = dict(sig.mode_names)
            ax.set_yticks(list(modes), [f"{k} {v}" for k, v in modes.items()])
            ax.set_ylim(min(modes) - 0.5, max(modes) + 0.5)
            ax.set_ylabel(sig.mode_title.split(" (")[0])
            ax.set_title(f"(e) {sig.mode_title}")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best")
    axes[-1].set_xlabel("time (s)")
    _adjust(fig, rows=len(panels), hspace=0.55, left=0.13)
    fig.suptitle(title)
    return fig


@_styled
def plot_violation(
    t: np.ndarray,
    value: np.ndarray | None,
    lo: np.ndarray | None,
    hi: np.ndarray | None,
    *,
    value_hi: np.ndarray | None = None,
    label: str = "",
    step_margin: np.ndarray | None = None,
    tolerance: float = 0.0,
    margin_label: str = "margin per step",
    t_worst: float,
    pieces: np.ndarray | None = None,
    title: str,
    window_s: float = 0.25,
) -> Figure:
    """A violated quantity against its bound, and the per-step margin, the worst time marked.

    Top (when ``value`` is given): within ``window_s`` (at least 50 samples) either side of
    ``t_worst``, the signal (``value``, or the range ``value``..``value_hi`` per step) with the
    allowed set ``[lo, hi]`` shaded (NaN: unbounded on that side). Bottom (when ``step_margin``
    is given): the margin per step over the whole run against ``−tolerance``, the top panel's
    window shaded. Grey ticks mark the steps where ``pieces`` changes (a PWA piece switch).
    """
    if value is None and step_margin is None:
        raise ConfigError("plot_violation needs the signal or the per-step margin")
    panels = (["signal"] if value is not None else []) + (
        ["margin"] if step_margin is not None else [])  # fmt: skip
    fig = new_figure(7.5, 1.9 * len(panels) + 0.7)
    axes = np.atleast_1d(fig.subplots(len(panels), 1))
    Ts = float(t[1] - t[0]) if t.size > 1 else 1.0
    half = max(window_s, 50 * Ts)
    w0, w1 = max(float(t[0]), t_worst - half), min(float(t[-1]), t_worst + half)
    switch = (t[1:][pieces[1:] != pieces[:-1]] if pieces is not None and len(pieces) > 1
              else np.array([]))  # fmt: skip
    for ax, panel in zip(axes, panels, strict=True):
        if panel == "signal":
            assert value is not None
            sel = (t >= w0) & (t <= w1)
            ts = t[sel]
            lo_s = np.full(ts.size, np.nan) if lo is None else np.asarray(lo, float)[sel]
            hi_s = np.full(ts.size, np.nan) if hi is None else np.asarray(hi, float)[sel]
            v = np.asarray(value, float)[sel]
            vh = None if value_hi is None else np.asarray(value_hi, float)[sel]
            top = np.nanmax(np.concatenate([v, hi_s, vh if vh is not None else v]))
            bottom = np.nanmin(np.concatenate([v, lo_s, vh if vh is not None else v]))
            span = top - bottom if np.isfinite(top - bottom) and top > bottom else 1.0
            a = np.where(np.isfinite(lo_s), lo_s, bottom - span)
            b = np.where(np.isfinite(hi_s), hi_s, top + span)
            ax.fill_between(ts, a, b, step="post", color=_PASS, alpha=0.15, lw=0,
                            label="allowed set")
            for bound in (lo_s, hi_s):
                if np.isfinite(bound).any():
                    ax.plot(ts, bound, color=_BOUND, lw=0.9, drawstyle="steps-post")
            if vh is not None:
                ax.fill_between(ts, v, vh, step="post", color=_FAIL, alpha=0.5, lw=0)
                ax.plot(ts, vh, color=_FAIL, lw=0.8, drawstyle="steps-post")
            ax.plot(ts, v, color=_FAIL, lw=1.1, drawstyle="steps-post", label=label or "signal")
            ax.set_ylim(bottom - 0.15 * span, top + 0.15 * span)
            ax.set_xlim(w0, w1)
            ax.set_title(label or "signal against its bound")
            for x in switch[(switch >= w0) & (switch <= w1)]:
                ax.axvline(x, color=_REF, lw=0.5, alpha=0.4)
        else:
            assert step_margin is not None
            m = np.asarray(step_margin, float)
            finite = np.where(np.isfinite(m), m, np.nan)
            ax.plot(*decimate(t, finite, max_points=1500), color=_PASS, lw=0.9)
            ax.axhline(-tolerance, color=_FAIL, lw=1.0, label=f"−tolerance ({tolerance:.3g})")
            ax.axhline(0.0, color="black", lw=0.6)
            ax.axvspan(w0, w1, color=_BOUND, alpha=0.12, lw=0)
            ax.set_title(margin_label)
            if switch.size:
                ax.plot(switch, np.zeros(switch.size), "|", color=_REF, ms=6, alpha=0.6,
                        label="piece change")
        ax.axvline(t_worst, color=_FAIL, ls="--", lw=1.0)
        ax.set_xlabel("time (s)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best")
    _adjust(fig, rows=len(panels), hspace=0.75, left=0.12)
    fig.suptitle(title)
    return fig


# ------------------------------------------------------------------------------------------
# Aggregate figures.
@dataclass(frozen=True, slots=True, kw_only=True)
class MarginSeries:
    """One invariant's per-run margins for a histogram.

    Attributes
    ----------
    name : str
        ``"I1"`` .. ``"I9"``.
    label : str
        Short description (subplot title).
    unit : str
        The margin's unit as displayed (axis label).
    scale : float
        Multiplier from the stored unit to the displayed one (e.g. 1e3 for s -> ms).
    margin : (R,) float array
        Per-run worst margins (NaN: not checked; +inf: never applied).
    passed : (R,) float array
        1.0 held, 0.0 violated, NaN not checked.
    tolerance : float
        The invariant's tolerance (stored unit): a run violates it below ``−tolerance``.
    """

    name: str
    label: str
    unit: str
    scale: float
    margin: np.ndarray
    passed: np.ndarray
    tolerance: float = 0.0

    @property
    def bound(self) -> float:
        """The violation threshold in the displayed unit: margins below it violate."""
        return -self.tolerance * self.scale


def _bins(values: np.ndarray, n: int = 30) -> np.ndarray:
    lo, hi = float(np.min(values)), float(np.max(values))
    if hi - lo <= 1e-12 * max(1.0, abs(lo), abs(hi)):
        # All (numerically) equal: a visible window around the value, not a 1e-9-wide one.
        pad = 0.05 * abs(lo) if abs(lo) > 1e-6 else 0.5
        lo, hi = lo - pad, hi + pad
    return np.linspace(lo, hi, n + 1)


def degenerate(values: np.ndarray) -> bool:
    """All values (numerically) equal: a histogram would only draw one arbitrary-width bar."""
    lo, hi = float(np.min(values)), float(np.max(values))
    return hi - lo <= 1e-12 * max(1.0, abs(lo), abs(hi))


def degenerate_text(values: np.ndarray, s: MarginSeries) -> str:
    """A sentence for margins that are all (numerically) equal (:func:`degenerate`)."""
    lo, hi = float(np.min(values)), float(np.max(values))
    holds = "all hold" if lo >= s.bound else "some violate"
    where = f"margin {lo:.4g}" if lo == hi else f"margins from {lo:.4g} to {hi:.4g}"
    return (f"all {values.size} runs: {where} {s.unit} ({holds}; tolerance "
            f"{-s.bound:.3g} {s.unit})")  # fmt: skip


def aligned_edges(
    lo: float, hi: float, anchor: float, *, n: int = 30, snap: Sequence[float] = (),
    floor: float | None = None,
) -> np.ndarray:  # fmt: skip
    """About ``n`` equal bins covering ``[lo, hi]`` with ``anchor`` exactly an edge.

    A declared bound as an edge means no bar straddles it: a bar on one side holds only values
    on that side. Each value of ``snap`` (further bounds) replaces the edge nearest to it, so it is
    an edge too (neighbouring bins then differ in width by at most half a bin). ``floor``, a
    lower end of the support (a delay's 0), is the first edge: no bar lies below it.
    """
    if floor is not None:
        lo, snap = max(lo, floor), (*snap, floor)
    lo, hi = min(lo, anchor), max(hi, anchor)
    width = (hi - lo) / n if hi > lo else max(abs(anchor), 1.0) * 0.05
    if floor is not None and anchor > floor:
        # A whole number of bins between the floor and the anchor: both edges, equal widths.
        width = (anchor - floor) / max(1, round((anchor - floor) / width))
    k0 = math.floor((lo - anchor) / width)
    k1 = max(math.ceil((hi - anchor) / width), k0 + 1)
    edges = anchor + width * np.arange(k0, k1 + 1, dtype=float)
    edges[-k0] = anchor  # exactly, whatever the rounding of width * 0
    for v in snap:
        if edges[0] <= v <= edges[-1]:
            i = int(np.argmin(np.abs(edges - v)))
            if edges[i] != anchor:
                edges[i] = v
    if floor is not None:
        edges = edges[edges >= floor]
    return np.unique(edges)


def bin_counts(values: np.ndarray, edges: np.ndarray, *, closed: str = "left") -> np.ndarray:
    """Counts per bin: ``[a, b)`` bins (``closed="left"``, for lower bounds: a value at the
    bound counts on the holding side) or ``(a, b]`` (``"right"``, for upper bounds such as
    τmax); values outside the edges are not counted, the outermost bins are closed."""
    v = np.asarray(values, dtype=float)
    side: Literal["left", "right"] = "right" if closed == "left" else "left"
    idx = np.searchsorted(edges, v, side=side) - 1
    n = len(edges) - 1
    if closed == "left":
        idx = np.where(v == edges[-1], n - 1, idx)
    else:
        idx = np.where(v == edges[0], 0, idx)
    ok = (idx >= 0) & (idx < n)
    return np.bincount(idx[ok], minlength=n)[:n]


#: Below this share of violating runs the counts are drawn on a log axis (they would be
#: invisible next to the holding runs).
_LOG_SHARE = 0.05


@_styled
def plot_margin_histograms(series: Sequence[MarginSeries], *, title: str) -> Figure:
    """Histograms of each invariant's per-run worst margin; violating runs in red, 0 marked."""
    n = len(series)
    cols = 3
    rows = max(1, -(-n // cols))
    fig = new_figure(7.5, 2.5 * rows + 0.4)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, s in zip(axes, series, strict=False):
        m = np.asarray(s.margin, dtype=float) * s.scale
        checked = ~np.isnan(np.asarray(s.passed, dtype=float))
        finite = np.isfinite(m) & checked
        passed = np.asarray(s.passed, dtype=float) != 0.0
        bound = s.bound
        ax.set_title("\n".join(textwrap.wrap(f"{s.name}: {s.label}", 38)), fontsize=8)
        ax.set_xlabel(f"worst margin per run ({s.unit});\nviolated below −tolerance "
                      f"{-bound:.3g}", fontsize=7.5)  # fmt: skip
        ax.set_ylabel("runs")
        if not finite.any():
            ax.text(0.5, 0.5, "no finite margins", ha="center", va="center",
                    transform=ax.transAxes)  # fmt: skip
            continue
        v = m[finite]
        if degenerate(v):
            # One value: a sentence, not a bar of arbitrary width on an arbitrary axis.
            ax.text(0.5, 0.5, "\n".join(textwrap.wrap(degenerate_text(v, s), 30)),
                    ha="center", va="center", transform=ax.transAxes, fontsize=8)  # fmt: skip
            ax.set_xticks([])
            ax.set_yticks([])
            ax.grid(False)
            continue
        lo, hi = float(v.min()), float(v.max())
        # The bound is an edge, and on the axis unless it lies far from every run.
        near = lo - bound <= (hi - lo)
        edges = aligned_edges(lo, hi, bound) if near or lo < bound else _bins(v)
        # Stacked as two filled outlines (one SVG path each, not one per bar): all runs in red,
        # the holding runs drawn over them in blue, so the red part is the violating runs.
        total = bin_counts(v, edges)
        good = bin_counts(m[finite & passed], edges)
        bad = v.size - int(passed[finite].sum())
        log = 0 < bad < _LOG_SHARE * v.size
        base = 0.7 if log else 0.0
        if bad:
            ax.stairs(np.maximum(total, base), edges, fill=True, color=_FAIL, baseline=base,
                      label=f"violated ({bad})")  # fmt: skip
        ax.stairs(np.maximum(good, base), edges, fill=True, color=_PASS, baseline=base,
                  label="holds")  # fmt: skip
        if log:
            ax.set_yscale("log")
            ax.set_ylim(base, max(2.0, float(total.max()) * 1.5))
            ax.set_ylabel("runs (log)")
        if bad:
            # A rug: one tick per violating run's margin, visible however few they are.
            ax.plot(m[finite & ~passed], np.zeros(bad), ls="none", marker="|", ms=9,
                    color=_FAIL, transform=ax.get_xaxis_transform(), clip_on=False)  # fmt: skip
        if edges[0] <= bound <= edges[-1]:
            ax.axvline(bound, color="black", lw=0.8)
        if bad:
            ax.legend(loc="best")
    for ax in axes[n:]:
        ax.set_visible(False)
    _adjust(fig, rows=rows, hspace=1.15, top_in=0.95)
    fig.suptitle(title)
    return fig


@_styled
def plot_margin_comparison(
    old: Sequence[MarginSeries], new: Sequence[MarginSeries], *, title: str
) -> Figure:
    """Per invariant, the distribution of worst margins of two result sets (step histograms)."""
    n = len(new)
    cols = 3
    rows = max(1, -(-n // cols))
    fig = new_figure(7.5, 2.0 * rows + 0.4)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    old_by = {s.name: s for s in old}
    for ax, s in zip(axes, new, strict=False):
        m_new = np.asarray(s.margin, dtype=float) * s.scale
        o = old_by.get(s.name)
        m_old = np.asarray(o.margin, dtype=float) * o.scale if o is not None else np.array([])
        both = np.concatenate([m_new[np.isfinite(m_new)], m_old[np.isfinite(m_old)]])
        ax.set_title("\n".join(textwrap.wrap(f"{s.name}: {s.label}", 38)), fontsize=8)
        ax.set_xlabel(f"worst margin per run ({s.unit})")
        ax.set_ylabel("fraction of runs")
        if both.size == 0:
            ax.text(0.5, 0.5, "no finite margins", ha="center", va="center",
                    transform=ax.transAxes)  # fmt: skip
            continue
        lo, hi = float(both.min()), float(both.max())
        near = hi > lo and (lo - s.bound <= hi - lo)
        edges = aligned_edges(lo, hi, s.bound) if near or lo < s.bound else _bins(both)
        for values, color, label in ((m_old, _REF, "old"), (m_new, _PASS, "new")):
            v = values[np.isfinite(values)]
            if v.size:
                counts = bin_counts(v, edges)
                ax.stairs(counts / v.size, edges, color=color, label=label, lw=1.2)
        if edges[0] <= s.bound <= edges[-1]:
            ax.axvline(s.bound, color="black", lw=0.8)
        ax.legend(loc="best")
    for ax in axes[n:]:
        ax.set_visible(False)
    _adjust(fig, rows=rows, hspace=0.8)
    fig.suptitle(title)
    return fig


@_styled
def plot_delay_histograms(
    delays_s: Mapping[str, np.ndarray],
    *,
    design_tau_max_s: Mapping[str, float],
    declared_tau_max_s: Mapping[str, Sequence[float]],
    title: str,
) -> Figure:
    """Realised delays per channel (ms) against the declared support and the design τmax.

    Parameters
    ----------
    delays_s : channel -> (M,) array
        Delivered delays in seconds (lost messages, ``inf``, must already be removed).
    design_tau_max_s : channel -> float
        The τmax the controller was designed for (sets a and b of (6), (11)).
    declared_tau_max_s : channel -> sequence of float
        The delay processes' declared τmax values (one per distinct process).
    """
    channels = list(delays_s)
    fig = new_figure(7.5, 2.3)
    axes = np.atleast_1d(fig.subplots(1, len(channels)))
    for ax, ch in zip(axes, channels, strict=True):
        d = np.asarray(delays_s[ch], dtype=float) * 1e3
        design = design_tau_max_s[ch] * 1e3
        declared = sorted({float(v) * 1e3 for v in declared_tau_max_s.get(ch, ())})
        top = max([design, *declared, float(d.max()) if d.size else 0.0])
        # τmax is an edge and bins are (a, b]: a delay at τmax is counted inside the bound; 0 is
        # the first edge, and a delay of 0 counts in the first bin.
        edges = aligned_edges(0.0, top * 1.05 if top > 0 else 1.0, design if design == design
                              else top, n=40, snap=declared, floor=0.0)  # fmt: skip
        if d.size:
            counts = bin_counts(d, edges, closed="right")
            ax.stairs(counts, edges, fill=True, color=_PASS, label=f"{d.size} delivered messages")
        ax.axvline(design, color=_FAIL, lw=1.4, label=f"design τmax {design:.3g} ms")
        for i, v in enumerate(declared):
            ax.axvline(v, color=_BOUND, ls="--", lw=1.0,
                       label="declared τmax" if i == 0 else None)  # fmt: skip
        ax.set_xlabel("realised delay (ms)")
        ax.set_ylabel("messages")
        ax.set_title(ch.replace("_", " "))
        ax.legend(loc="best")
    _adjust(fig, rows=1, wspace=0.28)
    fig.suptitle(title)
    return fig


def _time_envelope(
    frames: Sequence[pd.DataFrame], column: str, *, n_bins: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per time bin over all frames: (bin centre s, median, max) of ``column``."""
    t = np.concatenate([f["t_s"].to_numpy(dtype=float) for f in frames])
    v = np.concatenate([f[column].to_numpy(dtype=float) for f in frames])
    ok = np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size == 0:
        return np.array([]), np.array([]), np.array([])
    edges = np.linspace(t.min(), t.max() + 1e-12, n_bins + 1)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, n_bins - 1)
    df = pd.DataFrame({"bin": which, "v": v}).groupby("bin")["v"]
    med, mx = df.median(), df.max()
    centre = 0.5 * (edges[:-1] + edges[1:])
    return centre[med.index.to_numpy()], med.to_numpy(), mx.to_numpy()


@_styled
def plot_lambda_ramp(frames: Sequence[pd.DataFrame], *, title: str, n_bins: int = 300) -> Figure:
    """λ*_k against the ramp (18) across runs: envelopes over time of λ*, the ramp and λ*/ramp.

    Top: the largest and median λ* over the runs and the smallest ramp (symmetric-log scale).
    Bottom: the largest and median ratio λ*/ramp; I5 requires it ≤ 1.
    """
    fig = new_figure(7.5, 3.8)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ratio_frames = []
    for f in frames:
        ramp = f["ramp"].to_numpy(dtype=float)
        lam = f["lam"].to_numpy(dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(ramp > 0, lam / ramp, np.nan)
        ratio_frames.append(pd.DataFrame({"t_s": f["t_s"].to_numpy(dtype=float), "ratio": r}))
    tc, lam_med, lam_max = _time_envelope(frames, "lam", n_bins=n_bins)
    tr_, _, ramp_neg_max = _time_envelope(
        [pd.DataFrame({"t_s": f["t_s"], "neg": -f["ramp"].to_numpy(dtype=float)}) for f in frames],
        "neg", n_bins=n_bins,
    )  # fmt: skip
    ax1.plot(tr_, -ramp_neg_max, color=_FAIL, ls="--", lw=1.0, label="smallest ramp (18)")
    ax1.plot(tc, lam_max, color=_BOUND, lw=1.0, label="largest λ*")
    ax1.plot(tc, lam_med, color=_PASS, lw=1.0, label="median λ*")
    ax1.set_yscale("symlog", linthresh=1.0)
    ax1.set_ylabel("λ (V units)")
    ax1.set_title(f"λ*_k and ramp over {len(frames)} kept runs")
    ax1.legend(loc="best")
    tq, q_med, q_max = _time_envelope(ratio_frames, "ratio", n_bins=n_bins)
    ax2.plot(tq, q_max, color=_BOUND, lw=1.0, label="largest λ*/ramp")
    ax2.plot(tq, q_med, color=_PASS, lw=1.0, label="median λ*/ramp")
    ax2.axhline(1.0, color=_FAIL, ls="--", lw=1.0, label="I5 bound (ratio 1)")
    ax2.set_yscale("symlog", linthresh=1e-3)
    ax2.set_ylabel("λ*/ramp (1)")
    ax2.set_xlabel("time (s)")
    ax2.legend(loc="best")
    _adjust(fig, rows=2, hspace=0.35, left=0.1)
    fig.suptitle(title)
    return fig


@_styled
def plot_latency(
    median_s: np.ndarray, work: np.ndarray, *, budget_s: float, title: str
) -> Figure:
    """Measured controller-step latency (ms) of the latency pass against the budget.

    Left: the distribution of the measured steps' medians (log scale). Right: each step's median
    against its deterministic solver work, which is how the steps were chosen.
    """
    fig = new_figure(7.5, 2.4)
    axes = fig.subplots(1, 2)
    v = np.asarray(median_s, dtype=float) * 1e3
    w = np.asarray(work, dtype=float)
    ok = np.isfinite(v) & (v > 0)
    left, right = axes
    left.set_title("median of repeats, per measured step")
    left.set_xlabel("controller step latency (ms)")
    left.set_ylabel("steps")
    right.set_title("latency against the solver's work")
    right.set_xlabel("solver work (deterministic count)")
    right.set_ylabel("latency (ms)")
    if ok.any():
        budget = budget_s * 1e3
        lo = min(v[ok].min(), budget) * 0.8
        hi = max(v[ok].max(), budget) * 1.25
        # Log-spaced bins with the budget an edge, closed on the right: a step at the budget
        # is within it.
        log_edges = aligned_edges(math.log10(lo), math.log10(hi), math.log10(budget), n=29)
        edges = 10.0**log_edges
        edges[np.argmin(np.abs(log_edges - math.log10(budget)))] = budget
        counts = bin_counts(v[ok], edges, closed="right")
        left.stairs(counts, edges, fill=True, color=_PASS, label=f"{int(ok.sum())} steps")
        left.set_xscale("log")
        left.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:g}"))
        left.xaxis.set_minor_formatter(FuncFormatter(lambda x, _: ""))
        right.scatter(w[ok], v[ok], s=10, color=_PASS)
        right.set_yscale("log")
    else:
        left.text(0.5, 0.5, "nothing measured", ha="center", va="center",
                  transform=left.transAxes)  # fmt: skip
    left.axvline(budget_s * 1e3, color=_FAIL, lw=1.4, label=f"budget {budget_s * 1e3:.3g} ms")
    right.axhline(budget_s * 1e3, color=_FAIL, lw=1.4)
    left.legend(loc="best")
    _adjust(fig, rows=1, wspace=0.3)
    fig.suptitle(title)
    return fig


@dataclass(frozen=True, slots=True, kw_only=True)
class DecisionPath:
    """One gate's evidence against the number of checked runs (for :func:`plot_decision_paths`).

    ``n`` (N,) checked runs; fixed n: ``lower``/``upper`` Clopper–Pearson bounds and the target;
    sequential: ``log_lr`` with the PASS and FAIL levels.
    """

    name: str
    n: np.ndarray
    target_p: float
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    log_lr: np.ndarray | None = None
    pass_level: float = math.nan
    fail_level: float = math.nan


@_styled
def plot_decision_paths(paths: Sequence[DecisionPath], *, title: str) -> Figure:
    """Each gate's bounds (or SPRT statistic) against the run count, with its thresholds."""
    cols = min(3, max(1, len(paths)))
    rows = -(-len(paths) // cols)
    fig = new_figure(7.5, 2.0 * rows + 0.4)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, path in zip(axes, paths, strict=False):
        ax.set_title(path.name)
        ax.set_xlabel("checked runs")
        if path.log_lr is not None:
            ax.plot(path.n, path.log_lr, color=_PASS, lw=1.2, label="log likelihood ratio")
            ax.axhline(path.pass_level, color=_REF, ls="--", lw=1, label="PASS level")
            ax.axhline(path.fail_level, color=_FAIL, ls="--", lw=1, label="FAIL level")
            ax.set_ylabel("log LR")
        elif path.upper is not None and path.lower is not None:
            ax.plot(path.n, path.upper, color=_PASS, lw=1.2, label="upper bound")
            ax.plot(path.n, np.maximum(path.lower, 1e-12), color=_BOUND, lw=1.2,
                    label="lower bound")  # fmt: skip
            if path.target_p > 0:
                ax.axhline(path.target_p, color=_FAIL, ls="--", lw=1, label="target")
            ax.set_yscale("log")
            lows = path.lower[path.lower > 0]
            bottom = min(path.target_p or 1, float(np.min(path.upper)),
                         float(lows.min()) if lows.size else 1.0)  # fmt: skip
            ax.set_ylim(max(1e-6, bottom / 3), 1.5)
            ax.set_ylabel("violation probability")
        ax.set_xscale("log")
    for ax in axes[len(paths):]:
        ax.set_visible(False)
    if paths:
        axes[0].legend(loc="best", fontsize=7)
    _adjust(fig, rows=rows, wspace=0.35)
    fig.suptitle(title)
    return fig


@dataclass(frozen=True, slots=True, kw_only=True)
class BinnedMargins:
    """Per-bin statistics of one invariant's margins against one parameter.

    Attributes
    ----------
    x : (B,) float
        Bin position (median parameter value in the bin, or category index).
    minimum, median : (B,) float
        Smallest and median worst margin of the bin's runs (displayed units).
    violations, runs : (B,) int
    """

    x: np.ndarray
    minimum: np.ndarray
    median: np.ndarray
    violations: np.ndarray
    runs: np.ndarray


def bin_margins(
    values: np.ndarray, margin: np.ndarray, passed: np.ndarray, *, categories: Sequence[str] | None,
    n_bins: int = 12,
) -> BinnedMargins:  # fmt: skip
    """Group runs by parameter value (quantile bins, or ``categories``) and summarise margins.

    ``passed`` is 1 (held), 0 (violated) or NaN (not checked); unchecked runs are left out.
    """
    margin = np.asarray(margin, dtype=float)
    passed = np.asarray(passed, dtype=float)
    checked = ~np.isnan(passed)
    if categories is not None:
        codes = np.array([categories.index(v) if v in categories else -1 for v in values])
        keys = np.arange(len(categories))
        xs = keys.astype(float)
    else:
        v = np.asarray(values, dtype=float)
        finite = np.isfinite(v)
        edges = np.unique(np.quantile(v[finite], np.linspace(0, 1, n_bins + 1))) if finite.any() \
            else np.array([0.0, 1.0])  # fmt: skip
        if len(edges) == 1:
            edges = np.array([edges[0], edges[0]])
        codes = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, max(len(edges) - 2, 0))
        codes = np.where(finite, codes, -1)
        keys = np.arange(max(len(edges) - 1, 1))
        xs = np.array([np.median(v[codes == k]) if (codes == k).any() else np.nan for k in keys])
    out: dict[str, list[float]] = {"x": [], "minimum": [], "median": [], "violations": [],
                                   "runs": []}  # fmt: skip
    for k, x in zip(keys, xs, strict=True):
        sel = (codes == k) & checked
        if not sel.any():
            continue
        m = margin[sel]
        fm = m[np.isfinite(m)]
        out["x"].append(x)
        out["minimum"].append(float(fm.min()) if fm.size else np.nan)
        out["median"].append(float(np.median(fm)) if fm.size else np.nan)
        out["violations"].append(int((passed[sel] == 0).sum()))
        out["runs"].append(int(sel.sum()))
    return BinnedMargins(**{k: np.asarray(v) for k, v in out.items()})


@_styled
def plot_margins_vs_parameter(
    parameter: str,
    unit: str,
    values: np.ndarray,
    series: Sequence[MarginSeries],
    *,
    categories: Sequence[str] | None = None,
) -> Figure:
    """Worst margins against one sampled parameter, one subplot per invariant (binned).

    Each subplot: per bin of the parameter, the smallest (line) and median (dashed) worst margin;
    bins holding a violating run are marked in red. Numeric parameters use quantile bins
    (equal run counts); a choice parameter uses its values.
    """
    n = len(series)
    cols = 3
    rows = max(1, -(-n // cols))
    fig = new_figure(7.5, 2.1 * rows + 0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True)).ravel()
    for ax, s in zip(axes, series, strict=False):
        passed = np.asarray(s.passed, dtype=float)
        b = bin_margins(values, np.asarray(s.margin, dtype=float) * s.scale, passed,
                        categories=categories)  # fmt: skip
        ax.set_title("\n".join(textwrap.wrap(f"{s.name}: {s.label}", 38)), fontsize=8)
        ax.set_ylabel(f"margin ({s.unit})")
        if b.x.size:
            # Categories are unordered: markers only; numeric bins are joined by lines.
            ls_min, ls_med = ("none", "none") if categories is not None else ("-", "--")
            ax.plot(b.x, b.minimum, color=_PASS, marker="o", ms=3, lw=1.0, ls=ls_min,
                    label="smallest")  # fmt: skip
            ax.plot(b.x, b.median, color=_REF, marker="_", ms=8, lw=0.9, ls=ls_med,
                    label="median")  # fmt: skip
            bad = b.violations > 0
            if bad.any():
                ax.plot(b.x[bad], b.minimum[bad], ls="none", marker="o", ms=5, color=_FAIL,
                        label="bin with violations")  # fmt: skip
            ax.axhline(s.bound, color="black", lw=0.7)  # violated below −tolerance
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax in axes[max(0, n - cols) : n]:
        ax.set_xlabel(f"{parameter} ({unit})")
        if categories is not None:
            ax.set_xticks(range(len(categories)), [c[:14] for c in categories], rotation=30)
    if n:
        axes[0].legend(loc="best")
    _adjust(fig, rows=rows, hspace=1.0, top_in=0.95, bottom_in=0.75 if categories else 0.5)
    fig.suptitle(f"Worst margins against {parameter}")
    return fig


@_styled
def plot_controller_comparison(
    peaks: Mapping[str, Mapping[str, np.ndarray]],
    violations: Sequence[tuple[str, Mapping[str, tuple[int, int]]]],
    *,
    peak_label: str,
    title: str,
) -> Figure:
    """Compared controllers side by side, on the same delay streams.

    Parameters
    ----------
    peaks : mapping window -> (mapping kind -> (S,) array)
        Per time window of the runs (e.g. "whole run", "second half") and controller kind, the
        peak of the compared trace quantity (``peak_label``, e.g. |axle wrap|) on each of the
        same S delay streams (NaN where the run has no kept trace). Left panel: one dot per
        stream, a grey line joining the runs of one stream, black bars at the medians.
    violations : sequence of (invariant, {kind: (violated, checked)})
        Right panel: the share of checked runs each kind violated, per invariant, with the
        counts ("n/a" where a kind is not checked for it).
    """
    kinds = list(dict.fromkeys([*(k for w in peaks.values() for k in w),
                                *(k for _, v in violations for k in v)]))  # fmt: skip
    # Neutral colours: red means a failure everywhere else in the report.
    palette = (_PASS, _BOUND, _REF, "#7d3c98")
    colors = {k: palette[i % len(palette)] for i, k in enumerate(kinds)}
    fig = new_figure(7.5, max(2.8, 0.3 * len(violations) + 1.1))
    left, right = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.2, 1.3]})
    drawn = False
    ticks, labels = [], []
    for w, (window, by_kind) in enumerate(peaks.items()):
        own = [k for k in kinds if k in by_kind]
        if not own:
            continue
        table = np.array([np.asarray(by_kind[k], dtype=float) for k in own])
        x = w * (len(kinds) + 1) + np.arange(len(own), dtype=float)
        for s in np.flatnonzero(np.all(np.isfinite(table), axis=0)):
            left.plot(x, table[:, s], color=_REF, lw=0.5, alpha=0.35)
        for i, kind in enumerate(own):
            v = table[i][np.isfinite(table[i])]
            if not v.size:
                continue
            drawn = True
            left.scatter(np.full(v.size, x[i]), v, s=9, color=colors[kind], zorder=3,
                         label=f"{kind} (n = {v.size})" if w == 0 else None)  # fmt: skip
            left.hlines(np.median(v), x[i] - 0.3, x[i] + 0.3, color="black", lw=1.2, zorder=4)
            ticks.append(x[i])
            labels.append(kind)
        left.annotate(window, xy=(float(x.mean()), 0.0), xycoords=("data", "axes fraction"),
                      xytext=(0, -24), textcoords="offset points", ha="center", fontsize=7.5)
    if drawn:
        left.set_xticks(ticks, labels, fontsize=7)
        left.set_ylim(bottom=0.0)
        left.set_ylabel(peak_label)
        left.set_title(f"(a) {peak_label} per delay stream")
        left.legend(loc="best")
    else:
        left.set_axis_off()
        left.text(0.5, 0.5, "no kept traces to compare", ha="center", va="center",
                  transform=left.transAxes)  # fmt: skip
    names = [name for name, _ in violations]
    y = np.arange(len(names), dtype=float)
    height = 0.8 / max(len(kinds), 1)
    for i, kind in enumerate(kinds):
        share: list[float] = []
        text: list[str] = []
        for _, counts in violations:
            bad, checked = counts.get(kind, (0, 0))
            share.append(bad / checked if checked else 0.0)
            text.append(f"{bad}/{checked}" if checked else "n/a")
        pos = y - 0.4 + height * (i + 0.5)
        right.barh(pos, share, height=height * 0.9, color=colors[kind], label=kind)
        for p, frac, t in zip(pos, share, text, strict=True):
            right.text(min(frac, 1.0) + 0.01, float(p), t, va="center", fontsize=6.5)
    right.set_yticks(y, names)
    right.invert_yaxis()
    right.set_xlim(0.0, 1.25)
    right.set_xticks([0.0, 0.25, 0.5, 0.75, 1.0])
    right.set_xlabel("share of checked runs violated")
    right.set_title("(b) violations per invariant")
    right.legend(loc="lower right")
    _adjust(fig, rows=1, wspace=0.45, left=0.08)
    fig.suptitle(title)
    return fig
