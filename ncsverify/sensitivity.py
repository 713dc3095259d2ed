"""What drives failures: sensitivity of each invariant to the campaign's factors, from its results.

Everything here reads the results table alone; nothing is simulated again.

**Factors.** Every sampled dimension of the campaign (``CampaignSpec.dimensions()``, the design's
columns of the table; a ``choice`` is a categorical factor) and, per channel, features of the
delay sequence the run saw: its mean delay, the share of messages delivered at or above
``NEAR_TAU_MAX`` × the design τmax, the longest burst (consecutive messages that were lost or
that high) and the number of lost messages. The runner records them at campaign time from the
very delays the simulation drew (``ncsverify.runner.DELAY_FEATURES_FILE``); here they are read.

**Regional sensitivity analysis** (Monte Carlo filtering; Hornberger & Spear 1981, Saltelli et
al. 2008, *Global Sensitivity Analysis: The Primer*, ch. 5): the checked runs are split into two
groups and, per factor, the distance between the factor's distributions in the two groups is
measured: the Kolmogorov–Smirnov distance sup_x |F₁(x) − F₂(x)| for a numeric factor, the total
variation distance ½ Σ_c |p₁(c) − p₂(c)| for a categorical one (equal to KS for two values; KS
would depend on an arbitrary order of the values). 0: the factor's distribution is the same in
both groups; 1: the groups do not overlap in that factor. Two splits per invariant:

* **pass/fail**: violating runs against the others;
* **margin**: the runs with the ``WORST_SHARE`` smallest margins against the others, which also
  ranks factors when every run fails (or none does).

Each distance comes with a stratified bootstrap interval (the runs of each group resampled with
replacement, ``RESAMPLES`` times; percentile interval at ``CONFIDENCE``) and a noise level: the
``CONFIDENCE`` quantile of the distance when the group labels are permuted at random (what a
factor with no influence reaches by chance with these group sizes and ties). A factor whose
distance is below its noise level is not distinguishable from no influence.

SALib's RSA bins the output by quantiles and compares with the Cramér–von Mises statistic; it has
no threshold-defined groups (a pass/fail split) and no intervals, so the distances are computed
here directly (vectorised over the resamples) and tested against ``scipy.stats.ks_2samp``.

**Too few runs.** Below ``MIN_RUNS`` checked runs, or with fewer than ``MIN_GROUP`` runs in
either group, nothing is ranked and :attr:`RsaAnalysis.reason` says why: with k runs in a group
a distance is resolved only in steps of 1/k and chance alone reaches ≈ 1.36/√k.

**Sobol' indices** (:func:`sobol_indices`, only for ``design.kind = "saltelli"``): first-order and
total indices of each invariant's margin (and violation indicator) over the sampled dimensions
with SALib's estimator (Saltelli et al. 2010) and its bootstrap intervals.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ncsverify.campaign.designs import DESIGNS
from ncsverify.campaign.schema import CampaignSpec
from ncsverify.errors import ConfigError
from ncsverify.results import invariant_columns
from ncsverify.runner.records import delay_feature_columns

#: Share of the checked runs (smallest margins) that forms the margin split's worst group.
WORST_SHARE = 0.1
#: Fewest checked runs, and fewest runs in each group, for which anything is ranked.
MIN_RUNS = 20
MIN_GROUP = 10
#: Fewest base points N of a Saltelli design for which Sobol' indices are drawn (the estimator's
#: error shrinks as 1/√N; at N = 32 a bootstrap half-width is still ≈ 0.1–0.3).
MIN_SOBOL_BASE = 32
#: Bootstrap and permutation replicates, and the level of intervals and noise levels.
RESAMPLES = 200
CONFIDENCE = 0.95


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Factors:
    """The factors of the runs of a results table, in the table's row order.

    Attributes
    ----------
    keys, labels : tuple of str
        Column path (``plant.parameters.k_s``, ``delay.sc.losses``) and its label for the page.
    values : tuple of (n,) arrays
        Float values; a categorical factor holds the index of its value in ``categories``.
    categories : tuple of (tuple of str or None)
        The values of a categorical factor (None for a numeric one).
    problem : str or None
        Why the delay features are missing (their process could not be rebuilt), if they are.
    """

    keys: tuple[str, ...]
    labels: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    categories: tuple[tuple[str, ...] | None, ...]
    problem: str | None = None


def _is_text(series: pd.Series) -> bool:
    return series.dtype == object or pd.api.types.is_string_dtype(series.dtype)


def campaign_factors(
    table: pd.DataFrame, dimensions: Sequence[str], features: pd.DataFrame | None = None,
) -> Factors:
    """Every sampled dimension in ``dimensions`` (columns of ``table``) and the delay features of
    every row's run, as recorded at campaign time (``features``: the
    :data:`~ncsverify.runner.DELAY_FEATURES_FILE` table, by ``run_index``; None when the
    results hold none, and the features are left out with the reason).
    """  # fmt: skip
    keys: list[str] = []
    labels: list[str] = []
    values: list[np.ndarray] = []
    cats: list[tuple[str, ...] | None] = []
    for path in dimensions:
        if path not in table.columns:
            continue
        col = table[path]
        keys.append(path)
        labels.append(path)
        if _is_text(col):
            text = col.astype(str).to_numpy()
            levels = tuple(sorted(set(text.tolist())))
            values.append(np.array([levels.index(v) for v in text], dtype=float))
            cats.append(levels)
        else:
            values.append(col.to_numpy(dtype=float))
            cats.append(None)
    problem = None
    columns = delay_feature_columns()
    if features is None:
        problem = "the results hold no delay features (a campaign run by an older version)"
    elif not set(columns) <= set(features.columns) or not set(table["run_index"]) <= set(
        features["run_index"]
    ):
        problem = "the recorded delay features do not cover every run of the table"
    else:
        by_run = features.set_index("run_index").loc[table["run_index"]]
        for key, label in columns.items():
            keys.append(key)
            labels.append(label)
            values.append(by_run[key].to_numpy(dtype=float))
            cats.append(None)
    return Factors(keys=tuple(keys), labels=tuple(labels), values=tuple(values),
                   categories=tuple(cats), problem=problem)  # fmt: skip


# ------------------------------------------------------------------------------------------
# Distances between two groups of runs. Each replicate (a column) is given by ``diff`` = the first
# group's weights over their sum minus the second's, shape (n, replicates): the two weighted
# empirical distributions' difference, whose cumulative sum is F₁ − F₂.
def _ks_distance(x: np.ndarray, diff: np.ndarray) -> np.ndarray:
    """KS distance sup |F₁ − F₂| over the values of ``x`` (n,), per column of ``diff``; ties
    are one step of the CDFs."""
    order = np.argsort(x, kind="stable")
    xs = x[order]
    ends = np.flatnonzero(np.append(xs[1:] != xs[:-1], True))  # last index of each tie group
    # (clipped: rounding in the cumulative sum may overshoot 1 by ~1e-15)
    return np.minimum(np.abs(np.cumsum(diff[order], axis=0)[ends]).max(axis=0), 1.0)


def _tv_distance(codes: np.ndarray, k: int, diff: np.ndarray) -> np.ndarray:
    """Total variation distance ½ Σ_c |p₁(c) − p₂(c)| per column of ``diff``."""
    onehot = np.zeros((k, codes.size), dtype=diff.dtype)
    onehot[codes.astype(int), np.arange(codes.size)] = 1.0
    return np.minimum(0.5 * np.abs(onehot @ diff).sum(axis=0), 1.0)


def _distance(x: np.ndarray, categories: tuple[str, ...] | None, diff: np.ndarray) -> np.ndarray:
    if categories is None:
        return _ks_distance(x, diff)
    return _tv_distance(x, len(categories), diff)


def _difference(wa: np.ndarray, wb: np.ndarray) -> np.ndarray:
    """(n, R) ``diff`` of the weights (R, n) of the two groups."""
    return np.ascontiguousarray(
        (wa / wa.sum(axis=1, keepdims=True) - wb / wb.sum(axis=1, keepdims=True)).T
    )


def _bootstrap_weights(group: np.ndarray, rng: np.random.Generator, reps: int) -> np.ndarray:
    """(reps, n) resampling counts of the runs in ``group`` (each group resampled to its size)."""
    n = group.size
    idx = np.flatnonzero(group)
    draws = rng.integers(0, idx.size, size=(reps, idx.size)) + np.arange(reps)[:, None] * idx.size
    counts = np.bincount(draws.ravel(), minlength=reps * idx.size).reshape(reps, idx.size)
    w = np.zeros((reps, n))
    w[:, idx] = counts
    return w


@dataclass(frozen=True, slots=True, kw_only=True)
class FactorEffect:
    """One factor's distance between the two groups, its interval and its noise level."""

    key: str
    label: str
    distance: float
    low: float
    high: float
    noise: float
    categorical: bool

    @property
    def above_noise(self) -> bool:
        return self.distance > self.noise


@dataclass(frozen=True, slots=True, kw_only=True)
class RsaAnalysis:
    """A regional sensitivity analysis of one invariant for one split of its checked runs.

    ``split`` is ``"pass/fail"`` or ``"margin"``; ``group`` names the first group ("violating
    runs", "the 52 smallest margins (≤ −0.3)"); ``n`` checked runs, ``n_group`` of them in the first
    group; ``effects`` sorted by distance (largest first), empty when ``reason`` says why
    nothing is ranked; ``constant``: factors with a single value in these runs (no distance).
    """

    invariant: str
    split: str
    group: str
    n: int
    n_group: int
    effects: tuple[FactorEffect, ...]
    constant: tuple[str, ...] = ()
    reason: str | None = None
    resamples: int = RESAMPLES
    confidence: float = CONFIDENCE


def rsa(
    factors: Factors, group: np.ndarray, *, rng: np.random.Generator, resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE,
) -> tuple[list[FactorEffect], list[str]]:
    """Each factor's distance between the runs in ``group`` (bool, n) and the others, with its
    bootstrap interval and permutation noise level; sorted largest first. Returns the effects
    and the labels of factors constant over these runs."""  # fmt: skip
    g = np.asarray(group, dtype=bool)
    point = _difference(g[None, :].astype(float), (~g)[None, :].astype(float))
    boot = _difference(_bootstrap_weights(g, rng, resamples),
                       _bootstrap_weights(~g, rng, resamples))  # fmt: skip
    perm = rng.permuted(np.tile(g, (resamples, 1)), axis=1).astype(float)
    null_diff = _difference(perm, 1.0 - perm)
    # For a numeric factor without ties the KS distance depends on the ranks alone, so its
    # permutation distribution is the same for every such factor: computed once, on the ranks.
    untied_null: np.ndarray | None = None
    alpha = 1.0 - confidence
    effects, constant = [], []
    for key, label, x, cats in zip(
        factors.keys, factors.labels, factors.values, factors.categories, strict=True
    ):
        n_unique = np.unique(x).size
        if np.isnan(x).any() or n_unique < 2:
            constant.append(label)
            continue
        d = float(_distance(x, cats, point)[0])
        spread = _distance(x, cats, boot)
        if cats is None and n_unique == x.size:
            if untied_null is None:
                untied_null = _ks_distance(np.arange(x.size, dtype=float), null_diff)
            null = untied_null
        else:
            null = _distance(x, cats, null_diff)
        lo, hi = np.quantile(spread, [alpha / 2, 1 - alpha / 2])
        effects.append(
            FactorEffect(key=key, label=label, distance=d, low=float(lo), high=float(hi),
                         noise=float(np.quantile(null, confidence)), categorical=cats is not None)
        )  # fmt: skip
    effects.sort(key=lambda e: (-e.distance, e.label))
    return effects, constant


def _too_few(n: int, n_group: int, what: str, other: str) -> str | None:
    if n and n_group in (0, n):
        return f"{'all' if n_group else 'none'} of the {n} checked runs {what}: nothing to compare"
    if n < MIN_RUNS:
        return (f"{n} checked runs: too few to say anything (at least {MIN_RUNS} are needed, and "
                f"{MIN_GROUP} in each group)")  # fmt: skip
    if min(n_group, n - n_group) < MIN_GROUP:
        return (f"{n_group} of the {n} checked runs {what}, {n - n_group} {other}: too few in "
                f"one group to compare (at least {MIN_GROUP} each; with k runs a distance is "
                f"resolved in steps of 1/k and chance alone reaches ≈ 1.36/√k)")  # fmt: skip
    return None


def _checked(table: pd.DataFrame, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked-row mask, violation flags and margins of ``name`` per row."""
    margin_col, _, pass_col = invariant_columns(name)
    if pass_col not in table.columns:
        n = len(table)
        return np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.full(n, np.nan)
    flags = table[pass_col].astype("boolean")
    checked = ~flags.isna().to_numpy()
    violated = checked & ~flags.fillna(True).to_numpy(dtype=bool)
    margin = table[margin_col].to_numpy(dtype=float)
    return checked & ~np.isnan(margin), violated, margin


def _subset(factors: Factors, rows: np.ndarray) -> Factors:
    return Factors(keys=factors.keys, labels=factors.labels,
                   values=tuple(v[rows] for v in factors.values),
                   categories=factors.categories, problem=factors.problem)  # fmt: skip


def analyse_invariant(
    table: pd.DataFrame, factors: Factors, name: str, *, rng: np.random.Generator,
    resamples: int = RESAMPLES,
) -> tuple[RsaAnalysis, RsaAnalysis]:
    """The pass/fail and the margin analysis of invariant ``name`` over its checked runs
    (``factors`` in the rows of ``table``)."""  # fmt: skip
    checked, violated, margin = _checked(table, name)
    sub = _subset(factors, checked)
    n = int(checked.sum())
    out = []
    m = margin[checked]
    # The worst group: margins up to the WORST_SHARE quantile, ties included (so it can hold
    # more than that share of the runs; the group's size is stated).
    cut = float(np.quantile(m, WORST_SHARE, method="lower")) if n else math.nan
    worst = m <= cut
    splits = (
        ("pass/fail", "violating runs", violated[checked], "violate it", "hold it"),
        ("margin", f"the {int(worst.sum())} smallest margins (≤ {cut:.4g})", worst,
         "are in the smallest-margin group", "are not"),
    )  # fmt: skip
    for split, group_name, group, what, other in splits:
        k = int(group.sum())
        reason = _too_few(n, k, what, other)
        if n and split == "margin" and np.unique(m).size < 2:
            reason = f"the margin takes one value in all {n} checked runs: nothing to explain"
        if reason is not None:
            out.append(RsaAnalysis(invariant=name, split=split, group=group_name, n=n,
                                   n_group=k, effects=(), reason=reason, resamples=resamples))
            continue  # fmt: skip
        effects, constant = rsa(sub, group, rng=rng, resamples=resamples)
        out.append(RsaAnalysis(invariant=name, split=split, group=group_name, n=n, n_group=k,
                               effects=tuple(effects), constant=tuple(constant),
                               resamples=resamples))  # fmt: skip
    return out[0], out[1]


def sensitivity(
    table: pd.DataFrame, dimensions: Sequence[str], names: Sequence[str], *, seed: int = 0,
    resamples: int = RESAMPLES, features: pd.DataFrame | None = None,
) -> tuple[Factors, list[tuple[RsaAnalysis, RsaAnalysis]]]:
    """The factors (``features``: see :func:`campaign_factors`) and, per invariant in ``names``,
    its two analyses (deterministic in ``seed``; the table is read in run order)."""  # fmt: skip
    if "run_index" in table.columns:
        table = table.sort_values("run_index", kind="stable").reset_index(drop=True)
    factors = campaign_factors(table, dimensions, features)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))
    return factors, [analyse_invariant(table, factors, n, rng=rng, resamples=resamples)
                     for n in names]  # fmt: skip


# ------------------------------------------------------------------------------------------
# Sobol' indices of a Saltelli design.
@dataclass(frozen=True, slots=True, kw_only=True)
class SobolAnalysis:
    """First-order (S1) and total (ST) Sobol' indices of one output of one invariant.

    ``target``: ``"margin"`` or ``"violation"`` (the 0/1 indicator, whose variance is
    p(1 − p)); ``s1``/``st`` per factor in ``factors`` order with SALib's interval half-widths
    ``s1_conf``/``st_conf`` (±z·bootstrap standard deviation at ``confidence``); ``reason``
    says why there are none.
    """

    invariant: str
    target: str
    n_base: int
    factors: tuple[str, ...]
    s1: tuple[float, ...] = ()
    st: tuple[float, ...] = ()
    s1_conf: tuple[float, ...] = ()
    st_conf: tuple[float, ...] = ()
    reason: str | None = None
    resamples: int = RESAMPLES
    confidence: float = CONFIDENCE


@dataclass(frozen=True, slots=True, kw_only=True)
class SampledDesign:
    """What Sobol' indices need of a campaign: its design kind, sampled paths (in order), number
    of runs and seed — from a :class:`CampaignSpec` (:meth:`of`) or a recorded campaign."""

    kind: str
    paths: tuple[str, ...]
    runs: int
    seed: int

    @classmethod
    def of(cls, spec: CampaignSpec) -> SampledDesign:
        return cls(kind=spec.design.kind, paths=tuple(p for p, _ in spec.dimensions()),
                   runs=spec.runs, seed=spec.seed)  # fmt: skip


def sobol_indices(
    design: SampledDesign, table: pd.DataFrame, names: Sequence[str], *,
    resamples: int = RESAMPLES, confidence: float = CONFIDENCE,
) -> list[SobolAnalysis]:
    """Sobol' indices of each invariant in ``names`` for a ``design.kind = "saltelli"`` campaign
    (ConfigError for another design): of its margin, and of its violation indicator when some
    runs violate it and some do not."""  # fmt: skip
    from ncsverify.campaign.saltelli import saltelli_base_samples

    if not DESIGNS[design.kind].variance_based:
        raise ConfigError(
            f"Sobol' indices need a variance-based design (design.kind = 'saltelli'), got "
            f"{design.kind!r}"
        )
    paths = design.paths
    n_base = saltelli_base_samples(design.runs, len(paths))
    if "run_index" in table.columns:
        table = table.sort_values("run_index", kind="stable").reset_index(drop=True)
    complete = "run_index" in table.columns and table["run_index"].tolist() == list(
        range(design.runs)
    )
    out = []
    seed = int(np.random.SeedSequence(design.seed, spawn_key=(3,)).generate_state(1)[0]) | 1
    for name in names:
        checked, violated, margin = _checked(table, name)
        targets = (("margin", margin), ("violation", violated.astype(float)))
        for target, y in targets:
            base = dict(invariant=name, target=target, n_base=n_base, factors=paths,
                        resamples=resamples, confidence=confidence)  # fmt: skip
            if n_base < MIN_SOBOL_BASE:
                reason = (f"N = {n_base} base points are too few to say anything (at least "
                          f"{MIN_SOBOL_BASE}, i.e. runs = {MIN_SOBOL_BASE * (len(paths) + 2)})")
            elif not complete or not checked.all():
                missing = design.runs - int(checked.sum()) if complete else design.runs - len(table)
                reason = (f"{missing} of the design's {design.runs} runs have no finite {name} "
                          "margin (errored, not checked or missing): Sobol' estimators need "
                          "every run of the design")  # fmt: skip
            elif target == "margin" and not np.isfinite(y).all():
                reason = f"{int((~np.isfinite(y)).sum())} runs have an infinite margin"
            elif np.ptp(y) == 0:
                reason = (f"the {target} of {name} is the same in all {design.runs} runs: no "
                          "variance to apportion")  # fmt: skip
            else:
                reason = None
            if reason is not None:
                out.append(SobolAnalysis(**base, reason=reason))  # type: ignore[arg-type]
                continue
            s = _salib_sobol(paths, y, resamples=resamples, confidence=confidence, seed=seed)
            out.append(SobolAnalysis(**base, **s))  # type: ignore[arg-type]
    return out


def _salib_sobol(
    paths: Sequence[str], y: np.ndarray, *, resamples: int, confidence: float, seed: int
) -> Mapping[str, tuple[float, ...]]:
    from SALib.analyze import sobol  # here: SALib imports pandas and matplotlib helpers

    problem = {"num_vars": len(paths), "names": list(paths), "bounds": [[0.0, 1.0]] * len(paths)}
    si = sobol.analyze(problem, np.asarray(y, dtype=float), calc_second_order=False,
                       num_resamples=resamples, conf_level=confidence, seed=seed)  # fmt: skip
    return {k: tuple(float(v) for v in si[key])
            for k, key in (("s1", "S1"), ("st", "ST"), ("s1_conf", "S1_conf"),
                           ("st_conf", "ST_conf"))}  # fmt: skip
