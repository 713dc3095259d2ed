"""Rare-event estimators of ``p = P(g(U) < 0)`` for ``U`` uniform on the unit cube ``[0, 1]^d``.

``g`` is a limit-state function: a signed margin (> 0 holds, < 0 violated, as every invariant's
margin, docs/method.md §8), evaluated on a batch of points at once, ``(n, d) -> (n,)``. The
campaign's own distributions enter only through ``g``: a delay is ``F⁻¹(u)`` of its process, a
loss is ``u < p_loss``, a parameter is its inverse CDF (:mod:`ncsverify.estimate.inputs`). So the
nominal density of ``U`` is 1 and every likelihood ratio below is exact.

* :func:`cross_entropy` — importance sampling with per-group truncated exponential tilts
  (:mod:`ncsverify.estimate.tilt`) fitted in stages by the cross-entropy method (Rubinstein &
  Kroese, *The Cross-Entropy Method*, 2004, Alg. 3.4.1 with likelihood ratios): each stage's
  elite is its ρ-quantile of ``g`` (at most 0), the next tilt is the elite's weighted maximum
  likelihood fit; when a stage's quantile reaches 0 the tilt is frozen and a fresh final sample
  gives ``p̂ = mean(1{g < 0} / q_θ(u))``, unbiased whatever the stages did.
* :func:`subset_simulation` — Au & Beck (2001), *Estimation of small failure probabilities in
  high dimensions by subset simulation*, in the standard-normal space ``z = Φ⁻¹(u)``: nested
  levels ``g < b_1 < … < 0`` at conditional probability ``p0``, each populated by Markov chains
  started from the previous level's seeds. The move is the component-wise conditional sampling
  of Papaioannou et al. (2015), ``z' = ρ z + √(1 − ρ²) ξ`` accepted iff ``g(z') ≤ b``: the
  proposal is reversible with respect to N(0, I) and the accept step restricts it to the level,
  so each chain leaves N(0, I) conditioned on the level invariant. Its coefficient of variation
  is Au & Beck's (their eq. 29 with the chain correlation factor γ_j).

The estimators are written here rather than taken from OpenTURNS or UQpy (docs in the README):
the limit state here is a batched simulator whose every evaluated point must be kept (to be
written as a run and replayed), whose randomness must come from one explicit numpy Generator
(docs/develop.md rule 6), and whose cost is dominated by batch size — chains advance in lockstep,
one batch per MCMC step; neither library's subset-sampling interface gives all three.

A result that cannot be trusted is refused (``Estimate.refused`` holds the reason, the
probability is ``None``): weights degenerate (effective sample size below ``min_ess`` or one
weight above ``max_weight_share`` of the total), no failure reached within the budget, or
chains that never move.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr, ndtri

from ncsverify._validation import check_choice, check_in_range, check_int, check_positive
from ncsverify.errors import ConfigError
from ncsverify.estimate import tilt

LimitState = Callable[[np.ndarray], np.ndarray]
"""A batched limit state: points ``(n, d)`` in the unit cube -> margins ``(n,)``."""

METHODS = ("cross-entropy", "subset")
FAMILIES = ("exponential", "normal")
# Vehtari et al., "Pareto smoothed importance sampling" (JMLR 2024), §3: a tail shape k̂ above
# 0.7 means the weights' variance is effectively infinite and the estimate unreliable, whatever
# the effective sample size says.
MAX_PARETO_K = 0.7

NAN_REASON = "a margin is NaN (a run errored, or the invariant did not apply to it)"
# Interior clip of the cube: Φ⁻¹ and the inverse CDFs stay finite on [_EPS, 1 − _EPS].
_EPS = 1e-300


@dataclass(frozen=True, slots=True, kw_only=True)
class Stage:
    """The points of one cross-entropy stage or one subset level, with what was evaluated.

    Attributes
    ----------
    kind : {"ce-stage", "ce-final", "subset-level"}
    index : int
        Stage or level number, from 0.
    u : numpy.ndarray, shape (n, d)
        The evaluated points in the unit cube (every one of them a simulation); shape (n, 0)
        when the estimator was asked not to keep them (``keep_points=False``).
    margins : numpy.ndarray, shape (n,)
        ``g(u)``.
    log_weights : numpy.ndarray, shape (n,)
        ``log(1 / q(u))``, the exact log likelihood ratio of the nominal (uniform) density against
        the density the point was drawn from; 0 for subset levels, whose points are unweighted.
    theta : numpy.ndarray, shape (G,)
        The tilt each point was drawn with (cross-entropy; empty for subset levels).
    threshold : float
        The stage's elite quantile (cross-entropy) or the level's bound ``b`` the chains were
        conditioned on (subset; ``inf`` for level 0, ``g`` unconditioned).
    accepted : numpy.ndarray of bool, shape (n,)
        Subset levels ≥ 1: whether the proposal became its chain's next state (its rows are the
        proposals, every one simulated); True elsewhere.
    chain : numpy.ndarray of int, shape (n,)
        Subset levels ≥ 1: the chain of each proposal (−1 for level 0 and for cross-entropy).
    z_norm : numpy.ndarray, shape (n,)
        ``‖Φ⁻¹(u)‖`` of each point: the nominal density is N(0, I) in z, so it ranks points by
        how likely the campaign's distributions make them (the smallest is the most likely).
    acceptance : float
        Subset: the fraction of accepted moves at this level (NaN otherwise).
    """

    kind: str
    index: int
    u: np.ndarray
    margins: np.ndarray
    log_weights: np.ndarray
    theta: np.ndarray
    threshold: float
    accepted: np.ndarray
    chain: np.ndarray
    z_norm: np.ndarray
    acceptance: float = math.nan


@dataclass(frozen=True, slots=True, kw_only=True)
class Estimate:
    """A rare-event probability estimate and its diagnostics.

    ``probability`` is ``None`` when the estimate is refused (``refused`` gives why); the
    interval is the normal one ``p̂ ± z·se`` for importance sampling and the log-normal one
    ``p̂ · exp(±z·√log(1 + δ²))`` for subset simulation, both asymptotic (not exact bounds).
    """

    method: str
    probability: float | None
    cov: float
    interval: tuple[float, float]
    confidence: float
    n_evaluations: int
    n_failures: int
    ess: float
    max_weight_share: float
    refused: str | None
    stages: tuple[Stage, ...]
    levels: tuple[float, ...] = field(default=())
    pareto_k: float = math.nan

    @property
    def reported(self) -> bool:
        return self.refused is None


def _z(confidence: float) -> float:
    return float(ndtri(0.5 + confidence / 2.0))


def _margins(limit_state: LimitState, u: np.ndarray) -> np.ndarray:
    g = np.asarray(limit_state(u), dtype=float)
    if g.shape != (u.shape[0],):
        raise ConfigError(f"the limit state must return shape ({u.shape[0]},), got {g.shape}")
    # NaN (a run that raised, or a margin that does not apply) is evidence of nothing: refused
    # by the caller, never counted as holding.
    return g


def _check_common(dim: int, budget: int, confidence: float) -> None:
    check_int("dim", dim, minimum=1)
    check_int("budget", budget, minimum=1)
    check_in_range("confidence", confidence, 0.0, 1.0, closed=False)


def weight_diagnostics(failed: np.ndarray, log_weights: np.ndarray) -> tuple[float, float]:
    """Kish effective sample size and largest share of the failing samples' weights.

    ``(Σ w)² / Σ w²`` and ``max w / Σ w`` over the samples with ``failed``; ``(0, 1)`` if none.
    """
    if not np.any(failed):
        return 0.0, 1.0
    lw = log_weights[failed]
    w = np.exp(lw - lw.max())
    return float(w.sum() ** 2 / np.sum(w**2)), float(w.max() / w.sum())


def pareto_k(log_weights: np.ndarray) -> float:
    """Tail shape k̂ of the largest weights (Vehtari et al. 2024, PSIS §3; NaN below 10 weights).

    A generalised Pareto distribution is fitted to the excesses of the ``M = ⌈min(n/5, 3√n)⌉``
    largest weights over the next largest, by the empirical-Bayes estimator of Zhang & Stephens
    (2009, *Technometrics* 51(3)) with the weakly informative prior on k of Vehtari et al.
    """
    lw = np.sort(np.asarray(log_weights, dtype=float))
    n = lw.size
    if n < 10:
        return math.nan
    m = math.ceil(min(0.2 * n, 3.0 * math.sqrt(n)))
    w = np.exp(lw - lw[-1])
    excess = w[n - m :] - w[n - m - 1]
    if not np.any(excess > 0):
        return 0.0
    excess = np.sort(excess)
    n_x = excess.size
    n_grid = 30 + int(math.sqrt(n_x))
    b = 1.0 - np.sqrt(n_grid / (np.arange(1, n_grid + 1) - 0.5))
    b = b / (3.0 * excess[int(n_x / 4 + 0.5) - 1]) + 1.0 / excess[-1]
    k = np.log1p(-b[:, None] * excess).mean(axis=1)
    profile = n_x * (np.log(-b / k) - k - 1.0)
    weights = 1.0 / np.exp(profile - profile[:, None]).sum(axis=1)
    weights /= weights.sum()
    b_post = float(np.sum(b * weights))
    k_post = float(np.log1p(-b_post * excess).mean())
    # mean(log(1 − b x)) is the usual shape ξ (Zhang & Stephens's k is −ξ); the prior of
    # Vehtari et al. pulls it toward 0.5 with the weight of 10 observations.
    return (n_x * k_post + 10 * 0.5) / (n_x + 10)


def cross_entropy(
    limit_state: LimitState,
    dim: int,
    rng: np.random.Generator,
    *,
    budget: int,
    n_per_stage: int = 1000,
    groups: np.ndarray | None = None,
    family: str = "normal",
    rho: float = 0.1,
    smoothing: float = 0.7,
    max_stages: int = 30,
    target_cov: float | None = None,
    confidence: float = 0.95,
    min_ess: float = 30.0,
    max_weight_share: float = 0.2,
    keep_points: bool = True,
) -> Estimate:
    """Cross-entropy importance sampling of ``P(g(U) < 0)``.

    Parameters
    ----------
    limit_state : callable ``(n, d) -> (n,)``
    dim : int
        ``d``, the number of independent uniform inputs.
    budget : int
        Total evaluations of ``g`` (stages and final sample).
    n_per_stage : int
        Points per stage, and the batch size of the final sample.
    groups : numpy.ndarray of int, shape (d,), optional
        Coordinates with the same group share one tilt (e.g. the delays of one channel in one
        segment of the run); default one tilt per coordinate.
    family : {"exponential", "normal"}
        The tilt: truncated exponential on each ``u`` (:mod:`ncsverify.estimate.tilt`; a delay
        pushed toward τmax, a loss toward "lost") or a mean shift of ``z = Φ⁻¹(u)`` (the
        standard choice of structural reliability, exact for a half-space in z).
    rho : float
        Elite fraction of a stage.
    smoothing : float
        ``θ ← smoothing·θ_fit + (1 − smoothing)·θ`` (Rubinstein & Kroese §3.4 smoothed update).
    target_cov : float, optional
        Stop the final sample once its coefficient of variation is at most this (after at least
        one batch); default: use the whole remaining budget.
    min_ess, max_weight_share : float
        Refuse when the failing samples' effective sample size is below ``min_ess`` or one of
        their weights is more than ``max_weight_share`` of their sum.
    keep_points : bool
        Keep every evaluated point in the stages (``Stage.u``); False keeps only their norms,
        for limit states with many inputs whose points are recorded elsewhere.
    """
    _check_common(dim, budget, confidence)
    n_per_stage = check_int("n_per_stage", n_per_stage, minimum=10)
    check_in_range("rho", rho, 0.0, 0.5, closed=False)
    check_in_range("smoothing", smoothing, 0.0, 1.0)
    check_int("max_stages", max_stages, minimum=1)
    check_choice("family", family, FAMILIES)
    if target_cov is not None:
        check_positive("target_cov", target_cov)
    group = np.arange(dim) if groups is None else np.asarray(groups, dtype=int)
    if group.shape != (dim,) or group.min() < 0:
        raise ConfigError(f"groups must be {dim} non-negative integers, got shape {group.shape}")
    n_groups = int(group.max()) + 1
    counts = np.bincount(group, minlength=n_groups).astype(float)

    theta = np.zeros(n_groups)
    stages: list[Stage] = []
    used = 0
    reached = False
    n_keep = max(1, math.ceil(rho * n_per_stage))
    levels: list[float] = []
    for index in range(max_stages):
        if used + 2 * n_per_stage > budget:
            break
        u, g, lw, stat = _draw(limit_state, rng, family, theta, group, n_per_stage)
        used += n_per_stage
        order = np.sort(g)  # NaN sorts last
        gamma = max(float(order[n_keep - 1]), 0.0)
        stages.append(
            _ce_stage(
                "ce-stage", index, u if keep_points else u[:, :0], g, lw, theta, gamma, _norm_z(u)
            )
        )
        if np.any(np.isnan(g)):
            return _refused("cross-entropy", NAN_REASON, stages, used, confidence, levels)
        levels.append(gamma)
        elite = g <= gamma
        w = np.exp(lw[elite] - lw[elite].max())
        # Weighted per-group mean of the elite coordinates: the moment-matching fit (tilt.py).
        sums = np.zeros((w.size, n_groups))
        np.add.at(sums.T, group, stat[elite].T)
        target = (w @ sums) / w.sum() / counts
        fitted = tilt.solve_mean(target) if family == "exponential" else target
        theta = smoothing * fitted + (1.0 - smoothing) * theta
        if gamma == 0.0:
            reached = True
            break
    if not reached:
        return _refused(
            "cross-entropy",
            f"the stages did not reach the failure region (g < 0) within the budget of {budget} "
            f"evaluations ({len(stages)} stages, last elite margin "
            f"{levels[-1] if levels else math.nan:.3g})",
            stages,
            used,
            confidence,
            levels,
        )

    # Final sample: independent of the stages given θ, so the estimate is unbiased.
    us: list[np.ndarray] = []
    gs: list[np.ndarray] = []
    lws: list[np.ndarray] = []
    zns: list[np.ndarray] = []
    while used + n_per_stage <= budget or not gs:
        u, g, lw, _ = _draw(limit_state, rng, family, theta, group, n_per_stage)
        used += n_per_stage
        zns.append(_norm_z(u))
        us.append(u if keep_points else u[:, :0])
        gs.append(g)
        lws.append(lw)
        if target_cov is not None:
            _, cov, _ = _is_moments(np.concatenate(gs), np.concatenate(lws))
            if cov <= target_cov:
                break
    u, g, lw = np.concatenate(us), np.concatenate(gs), np.concatenate(lws)
    stages.append(_ce_stage("ce-final", len(stages), u, g, lw, theta, 0.0, np.concatenate(zns)))
    if np.any(np.isnan(g)):
        return _refused(
            "cross-entropy",
            NAN_REASON,
            stages,
            used,
            confidence,
            levels,
        )
    p, cov, se = _is_moments(g, lw)
    failed = g < 0
    ess, share = weight_diagnostics(failed, lw)
    k_hat = pareto_k(lw[failed])
    n_fail = int(failed.sum())
    refused = None
    if n_fail == 0:
        refused = f"no failure in the final sample of {g.size}"
    elif k_hat > MAX_PARETO_K:
        refused = (
            f"weights degenerate: their tail shape k̂ = {k_hat:.2f} exceeds "
            f"{MAX_PARETO_K} (heavy-tailed likelihood ratios; the variance estimate "
            "cannot be trusted)"
        )
    elif ess < min_ess:
        refused = (
            f"weights degenerate: effective sample size {ess:.1f} of the {n_fail} failing "
            f"samples is below {min_ess:g}"
        )
    elif share > max_weight_share:
        refused = (
            f"weights degenerate: one sample carries {share:.2f} of the failing weight "
            f"(limit {max_weight_share:g})"
        )
    z = _z(confidence)
    return Estimate(
        method="cross-entropy",
        probability=None if refused else p,
        cov=cov,
        interval=(max(0.0, p - z * se), p + z * se) if not refused else (math.nan, math.nan),
        confidence=confidence,
        n_evaluations=used,
        n_failures=n_fail,
        ess=ess,
        max_weight_share=share,
        refused=refused,
        stages=tuple(stages),
        levels=tuple(levels),
        pareto_k=k_hat,
    )


def _draw(
    limit_state: LimitState,
    rng: np.random.Generator,
    family: str,
    theta: np.ndarray,
    group: np.ndarray,
    n: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points of the tilted density: cube points, margins, log weights, statistics.

    The statistic is the family's sufficient statistic per coordinate (``u`` for the
    exponential tilt, ``z = Φ⁻¹(u)`` for the normal mean shift), whose elite mean is the fit.
    """
    per_coordinate = theta[group]
    if family == "exponential":
        u = tilt.sample(rng, per_coordinate, n)
        lw = -np.sum(tilt.log_density(u, per_coordinate), axis=1)
        stat = u
    else:
        # z ~ N(μ, I): log φ(z) − log φ(z − μ) = −μ·z + |μ|²/2 per coordinate.
        stat = per_coordinate + rng.standard_normal((n, per_coordinate.size))
        u = _to_cube(stat)
        lw = np.sum(-per_coordinate * stat + 0.5 * per_coordinate**2, axis=1)
    return u, _margins(limit_state, u), lw, stat


def _is_moments(g: np.ndarray, lw: np.ndarray) -> tuple[float, float, float]:
    """``(p̂, CoV, standard error)`` of ``mean(1{g < 0} w)``."""
    terms = np.where(g < 0, np.exp(lw), 0.0)
    p = float(terms.mean())
    se = float(terms.std(ddof=1) / math.sqrt(terms.size)) if terms.size > 1 else math.inf
    return p, (se / p if p > 0 else math.inf), se


def _ce_stage(
    kind: str,
    index: int,
    u: np.ndarray,
    g: np.ndarray,
    lw: np.ndarray,
    theta: np.ndarray,
    threshold: float,
    z_norm: np.ndarray,
) -> Stage:
    n = g.shape[0]
    return Stage(
        kind=kind,
        index=index,
        u=u,
        margins=g,
        log_weights=lw,
        theta=theta.copy(),
        threshold=threshold,
        accepted=np.ones(n, dtype=bool),
        chain=np.full(n, -1),
        z_norm=z_norm,
    )


def _refused(
    method: str, reason: str, stages: list[Stage], used: int, confidence: float, levels: list[float]
) -> Estimate:
    return Estimate(
        method=method,
        probability=None,
        cov=math.inf,
        interval=(math.nan, math.nan),
        confidence=confidence,
        n_evaluations=used,
        n_failures=0,
        ess=0.0,
        max_weight_share=1.0,
        refused=reason,
        stages=tuple(stages),
        levels=tuple(levels),
    )


def subset_simulation(
    limit_state: LimitState,
    dim: int,
    rng: np.random.Generator,
    *,
    budget: int,
    n_per_level: int = 1000,
    p0: float = 0.1,
    spread: float = 0.8,
    confidence: float = 0.95,
    min_ess: float = 30.0,
    keep_points: bool = True,
) -> Estimate:
    """Subset simulation of ``P(g(U) < 0)`` (Au & Beck 2001; conditional sampling moves).

    Parameters
    ----------
    n_per_level : int
        Points per level ``N``; ``p0·N`` seeds grow chains of ``1/p0`` states each.
    p0 : float
        Conditional probability of each intermediate level; ``1/p0`` must be an integer.
    spread : float
        Initial proposal spread σ of the move (``ρ = √(1 − σ²)``); after each level it is
        adapted toward an acceptance rate of 0.44 (Papaioannou et al. 2015), using only the
        finished level, so each level's chains are a fixed Markov kernel.
    min_ess : float
        Refuse when a level's effective sample size ``N/(1 + γ_j)`` is below it.
    keep_points : bool
        As for :func:`cross_entropy`.
    """
    _check_common(dim, budget, confidence)
    n = check_int("n_per_level", n_per_level, minimum=10)
    check_in_range("p0", p0, 0.0, 0.5, closed=False)
    chain_length = round(1.0 / p0)
    n_seeds = round(n * p0)
    if abs(chain_length * p0 - 1.0) > 1e-9 or n_seeds * chain_length != n:
        raise ConfigError(f"p0 must be 1/L with L dividing n_per_level={n}, got {p0}")
    sigma = check_in_range("spread", spread, 0.0, 1.0, closed=False)

    z = rng.standard_normal((n, dim))
    u = _to_cube(z)
    g = _margins(limit_state, u)
    used = n
    stages = [
        Stage(
            kind="subset-level",
            index=0,
            u=u if keep_points else u[:, :0],
            margins=g,
            log_weights=np.zeros(n),
            theta=np.zeros(0),
            threshold=math.inf,
            accepted=np.ones(n, dtype=bool),
            chain=np.full(n, -1),
            z_norm=np.sqrt(np.sum(z**2, axis=1)),
        )
    ]
    chains = np.full(n, -1)
    deltas2: list[float] = []
    ess_levels: list[float] = []
    levels: list[float] = []
    p_level = 1.0
    while True:
        if np.any(np.isnan(g)) or np.any(np.isnan(stages[-1].margins)):
            return _refused("subset", NAN_REASON, stages, used, confidence, levels)
        order = np.argsort(g, kind="stable")
        g_sorted = g[order]
        b = 0.5 * (g_sorted[n_seeds - 1] + g_sorted[n_seeds])
        # At least p0·N samples fail: the last level.
        final = bool(g_sorted[n_seeds - 1] < 0.0)
        tied = g == g_sorted[n_seeds - 1]
        # A plateau of g at the level (distinct points with one value; a chain's repeated
        # state is not one): P(g ≤ b) is then more than p0 however large N is, and counting it
        # as p0 would bias the estimate low. A discrete or saturating margin needs cross-entropy.
        if (
            not final
            and g_sorted[n_seeds] == g_sorted[n_seeds - 1]
            and (np.unique(z[tied], axis=0).shape[0] > 1)
        ):
            return _refused(
                "subset",
                f"the margin is flat at level {len(levels) + 1}: {int(tied.sum())} of "
                f"{n} samples have g = {b:.6g} exactly, so the level's probability is not p0 "
                "(a discrete or saturating margin; try --method cross-entropy)",
                stages,
                used,
                confidence,
                levels,
            )
        indicator = g < 0 if final else g <= b
        p_cond = float(indicator.mean()) if final else p0
        gamma = _chain_correlation(indicator, chains, chain_length)
        if p_cond > 0:
            deltas2.append((1.0 - p_cond) / (n * p_cond) * (1.0 + gamma))
        ess_levels.append(n / (1.0 + gamma))
        if final:
            p_level *= p_cond
            break
        p_level *= p0
        levels.append(float(b))
        if used + n - n_seeds > budget:
            return _refused(
                "subset",
                f"the failure region (g < 0) was not reached within the budget of {budget} "
                f"evaluations ({len(levels)} levels, last level margin {b:.3g}, "
                f"P(g < {b:.3g}) ≈ {p_level:.3g})",
                stages,
                used,
                confidence,
                levels,
            )
        seeds = order[:n_seeds]
        z, g, chains, proposals, acceptance = _grow_chains(
            limit_state, rng, z[seeds], g[seeds], b, sigma, chain_length
        )
        used += n - n_seeds
        stages.append(
            Stage(
                kind="subset-level",
                index=len(stages),
                u=_to_cube(proposals[0]) if keep_points else proposals[0][:, :0],
                margins=proposals[1],
                log_weights=np.zeros(n - n_seeds),
                theta=np.zeros(0),
                threshold=float(b),
                accepted=proposals[2],
                chain=proposals[3],
                z_norm=np.sqrt(np.sum(proposals[0] ** 2, axis=1)),
                acceptance=acceptance,
            )
        )
        if acceptance == 0.0:
            return _refused(
                "subset",
                f"no move was accepted at level {len(levels)} (b = {b:.3g})",
                stages,
                used,
                confidence,
                levels,
            )
        # Between levels only: aim at the 0.44 acceptance rate (Papaioannou et al. 2015, §4).
        sigma = float(np.clip(sigma * math.exp(acceptance - 0.44), 0.05, 0.999))

    n_fail = int(np.sum(g < 0))
    delta = math.sqrt(sum(deltas2)) if deltas2 else math.inf
    ess = min(ess_levels)
    refused = None
    if n_fail == 0:
        refused = f"no failure at the last level ({len(levels)} levels)"
    elif ess < min_ess:
        refused = f"chains degenerate: a level's effective sample size {ess:.1f} < {min_ess:g}"
    z_c = _z(confidence)
    spread_log = math.sqrt(math.log1p(delta**2)) if math.isfinite(delta) else math.inf
    interval = (p_level * math.exp(-z_c * spread_log), p_level * math.exp(z_c * spread_log))
    return Estimate(
        method="subset",
        probability=None if refused else p_level,
        cov=delta,
        interval=(math.nan, math.nan) if refused else interval,
        confidence=confidence,
        n_evaluations=used,
        n_failures=n_fail,
        ess=ess,
        max_weight_share=math.nan,
        refused=refused,
        stages=tuple(stages),
        levels=tuple(levels),
    )


def _norm_z(u: np.ndarray) -> np.ndarray:
    """``‖Φ⁻¹(u)‖`` per row."""
    return np.sqrt(np.sum(ndtri(np.clip(u, _EPS, 1.0 - 2**-53)) ** 2, axis=1))


def _to_cube(z: np.ndarray) -> np.ndarray:
    return np.clip(ndtr(z), _EPS, 1.0 - 2**-53)


def _grow_chains(
    limit_state: LimitState,
    rng: np.random.Generator,
    z0: np.ndarray,
    g0: np.ndarray,
    b: float,
    sigma: float,
    length: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, ...], float]:
    """All seeds' chains advanced in lockstep, one batch of ``len(seeds)`` evaluations per step.

    Returns the level's population (seed states first, then step by step: row ``s·C + c`` is
    step ``s`` of chain ``c``) as standard-normal points, their margins and chain numbers; the
    proposals ``(z, g, accepted, chain)``, every one evaluated; and the acceptance rate.
    """
    n_chains, dim = z0.shape
    rho = math.sqrt(1.0 - sigma**2)
    zs, gs = [z0], [g0]
    pz, pg, pa = [], [], []
    z, g = z0, g0
    for _ in range(length - 1):
        proposal = rho * z + sigma * rng.standard_normal((n_chains, dim))
        g_new = _margins(limit_state, _to_cube(proposal))
        # NaN compares False: a failed evaluation is rejected here and refused by the caller.
        accept = g_new <= b
        pz.append(proposal)
        pg.append(g_new)
        pa.append(accept)
        z = np.where(accept[:, None], proposal, z)
        g = np.where(accept, g_new, g)
        zs.append(z)
        gs.append(g)
    chains = np.tile(np.arange(n_chains), length)
    steps = length - 1
    proposals = (
        np.concatenate(pz) if pz else np.zeros((0, dim)),
        np.concatenate(pg) if pg else np.zeros(0),
        np.concatenate(pa) if pa else np.zeros(0, dtype=bool),
        np.tile(np.arange(n_chains), steps),
    )
    acceptance = float(proposals[2].mean()) if steps else 1.0
    return np.concatenate(zs), np.concatenate(gs), chains, proposals, acceptance


def _chain_correlation(indicator: np.ndarray, chains: np.ndarray, length: int) -> float:
    """Au & Beck's γ_j = 2 Σ_k (1 − k/L) ρ_j(k) of the level's indicator along its chains.

    ``chains == −1`` (level 0: independent draws) gives 0.
    """
    if np.all(chains < 0):
        return 0.0
    n_chains = int(chains.max()) + 1
    # Points are stored step-major: row s·n_chains + c is step s of chain c.
    table = indicator.reshape(length, n_chains).T.astype(float)
    p = table.mean()
    r0 = p * (1.0 - p)
    if r0 == 0.0:
        return 0.0
    gamma = 0.0
    n_total = table.size
    for k in range(1, length):
        r_k = np.sum(table[:, : length - k] * table[:, k:]) / (n_total - k * n_chains) - p**2
        gamma += 2.0 * (1.0 - k / length) * r_k / r0
    return float(gamma)
