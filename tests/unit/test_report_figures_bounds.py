"""Histograms are honest about declared bounds: every bound is a bin edge, so no bar holding
only values on one side of it is drawn across it; a few violations get a log axis and a rug;
one repeated value is a sentence, not a bar. Read from the figures' own artists."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.patches import StepPatch

from ncsverify.report import figures as F


def _bars(ax, label_start: str | None = None) -> list[tuple[float, float, float]]:
    """(left edge, right edge, count) of every drawn bar (count above the baseline)."""
    out = []
    for patch in ax.patches:
        if not isinstance(patch, StepPatch):
            continue
        if label_start is not None and not patch.get_label().startswith(label_start):
            continue
        values, edges, baseline = patch.get_data()
        base = 0.0 if baseline is None else float(np.max(baseline))
        out += [(float(a), float(b), float(v))
                for a, b, v in zip(edges[:-1], edges[1:], values, strict=True) if v > base]
    return out


@pytest.mark.parametrize("declared_ms", [17.0, 15.0])
def test_no_delay_bar_lies_beyond_the_bounds_the_delays_respect(declared_ms):
    rng = np.random.default_rng(3)
    tau = declared_ms * 1e-3
    # Delays on the whole support, both ends included (a constant process sits on τmax).
    d = np.concatenate([rng.uniform(0, tau, 3000), np.full(400, tau), np.zeros(50)])
    fig = F.plot_delay_histograms(
        {"sensor_to_controller": d}, design_tau_max_s={"sensor_to_controller": 0.017},
        declared_tau_max_s={"sensor_to_controller": [tau]}, title="t",
    )  # fmt: skip
    (ax,) = fig.axes
    bars = _bars(ax)
    assert sum(c for _, _, c in bars) == d.size  # every delay drawn, none dropped
    assert all(0.0 <= a and b <= declared_ms + 1e-12 for a, b, _ in bars)
    (patch,) = [p for p in ax.patches if isinstance(p, StepPatch)]
    edges = patch.get_data()[1]
    assert 17.0 in edges and declared_ms in edges and edges[0] == 0.0


def test_delays_beyond_the_design_bound_are_drawn_beyond_it():
    d = np.array([0.005, 0.010, 0.017, 0.0171, 0.020])
    fig = F.plot_delay_histograms(
        {"c": d}, design_tau_max_s={"c": 0.017}, declared_tau_max_s={"c": [0.03]}, title="t"
    )
    beyond = sum(c for a, _, c in _bars(fig.axes[0]) if a >= 17.0)
    assert beyond == 2  # 17.1 and 20 ms; 17.0 is within


def _series(margin, tolerance, passed=None):
    margin = np.asarray(margin, dtype=float)
    if passed is None:
        passed = (margin >= -tolerance).astype(float)
    return F.MarginSeries(name="I3", label="x", unit="Nm", scale=1.0, margin=margin,
                          passed=passed, tolerance=tolerance)  # fmt: skip


@pytest.mark.parametrize("tolerance", [0.0, 1e-9, 0.05])
def test_no_margin_bar_straddles_the_violation_bound(tolerance):
    rng = np.random.default_rng(5)
    m = np.concatenate([rng.uniform(-tolerance, 1.7, 500), np.full(20, -tolerance)])
    fig = F.plot_margin_histograms([_series(m, tolerance)], title="t")
    ax = fig.axes[0]
    bars = _bars(ax)
    assert sum(c for _, _, c in bars) == m.size
    assert all(a >= -tolerance for a, _, _ in bars)  # the data respects the bound, so do bars
    assert ax.get_yscale() == "linear"


def test_a_few_violations_get_a_log_axis_and_a_rug_and_stay_left_of_the_bound():
    rng = np.random.default_rng(6)
    m = np.concatenate([rng.uniform(0, 1, 997), [-0.3, -0.2, -0.01]])
    fig = F.plot_margin_histograms([_series(m, 1e-9)], title="t")
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    red = _bars(ax, "violated")
    blue = _bars(ax, "holds")
    assert sum(c for _, _, c in red) == m.size and sum(c for _, _, c in blue) == 997
    # Bars holding violations end at or below the bound; holding bars start at or above it.
    violating = [(a, b, c - next((cb for ab, _, cb in blue if ab == a), 0)) for a, b, c in red]
    assert all(b <= -1e-9 for a, b, c in violating if c > 0)
    assert all(a >= -1e-9 for a, _, _ in blue)
    rugs = [ln for ln in ax.lines if ln.get_marker() == "|"]
    assert len(rugs) == 1 and sorted(rugs[0].get_xdata()) == [-0.3, -0.2, -0.01]


def test_one_repeated_margin_is_a_sentence_not_a_bar():
    fig = F.plot_margin_histograms([_series(np.zeros(50), 1e-9)], title="t")
    ax = fig.axes[0]
    assert _bars(ax) == []
    text = " ".join(t.get_text().replace("\n", " ") for t in ax.texts)
    assert "all 50 runs: margin 0 Nm" in text and "tolerance 1e-09" in text


def test_bin_counts_match_numpy_and_close_on_the_chosen_side():
    rng = np.random.default_rng(7)
    v = rng.normal(size=1000)
    edges = np.linspace(-4, 4, 17)
    assert (F.bin_counts(v, edges) == np.histogram(v, bins=edges)[0]).all()
    on_edges = np.array([-4.0, 0.0, 0.5, 4.0])
    left = F.bin_counts(on_edges, edges)
    right = F.bin_counts(on_edges, edges, closed="right")
    assert left[8] == 1 and left[7] == 0  # 0.0 in [0, 0.5)
    assert right[7] == 1 and right[8] == 1  # 0.0 in (-0.5, 0], 0.5 in (0, 0.5]
    assert left.sum() == right.sum() == 4


def test_aligned_edges_hold_the_anchor_floor_and_snapped_values_exactly():
    edges = F.aligned_edges(0.0, 18.0, 17.0, n=40, snap=[15.0], floor=0.0)
    assert edges[0] == 0.0 and 17.0 in edges and 15.0 in edges
    assert (np.diff(edges) > 0).all()


def test_no_latency_bar_lies_beyond_the_budget_the_steps_respect():
    rng = np.random.default_rng(8)
    median = np.r_[rng.lognormal(np.log(3e-4), 0.5, 200).clip(max=2e-3), 2e-3, 2e-3]
    fig = F.plot_latency(median, np.arange(median.size, dtype=float), budget_s=2e-3, title="t")
    bars = _bars(fig.axes[0])
    assert sum(c for _, _, c in bars) == median.size
    assert all(b <= 2.0 for _, b, _ in bars)  # ms; two steps sit exactly on the budget
