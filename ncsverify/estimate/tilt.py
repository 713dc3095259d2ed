"""The truncated exponential family on [0, 1]: the tilts of cross-entropy importance sampling.

Every random input of an estimate is an independent uniform ``u`` on [0, 1] (the campaign's
distributions are reached through their inverse CDFs, :mod:`ncsverify.estimate.inputs`), so a
tilt of ``u`` toward 1 is a tilt of a delay toward τmax, of a loss indicator toward "lost", of a
parameter toward its upper end. The family

    q_θ(u) = θ e^{θu} / (e^θ − 1)   on [0, 1],   q_0 = uniform,

is a natural exponential family with sufficient statistic ``u``: its cross-entropy update (the
weighted maximum-likelihood fit to the elite samples) is moment matching, ``m(θ) = ū_w`` with
``m(θ) = E_θ[u] = 1/(1 − e^{−θ}) − 1/θ`` increasing in θ, solved here by bisection. The
likelihood ratio of the uniform against ``q_θ`` is ``1/q_θ(u)``: exact, and finite everywhere
on [0, 1] for a finite θ, so no weight is infinite.
"""

from __future__ import annotations

import numpy as np

# |θ| beyond this puts the whole mass within ~1/THETA_MAX of an end point; the tilt is clipped
# there so that a stage whose elites all sit at u = 1 cannot ask for an infinite parameter.
THETA_MAX = 1000.0
_SMALL = 1e-6  # below it the series expansions are used (relative error < 1e-12)


def log_density(u: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``log q_θ(u)`` elementwise (broadcasting ``theta`` against ``u``)."""
    u = np.asarray(u, dtype=float)
    theta = np.broadcast_to(np.asarray(theta, dtype=float), u.shape)
    return _log_normaliser(theta) + theta * u


def _log_normaliser(theta: np.ndarray) -> np.ndarray:
    """``log(θ / (e^θ − 1))``, stable for every sign and size of θ (0 at θ = 0)."""
    theta = np.asarray(theta, dtype=float)
    a = np.abs(theta)
    small = a < _SMALL
    safe = np.where(small, 1.0, a)
    # For θ > 0: log θ − θ − log(1 − e^{−θ}); for θ < 0 the density is the mirror image,
    # log(|θ| / (1 − e^{−|θ|})) = log|θ| − log(−expm1(−|θ|)).
    positive = np.log(safe) - safe - np.log(-np.expm1(-safe))
    negative = np.log(safe) - np.log(-np.expm1(-safe))
    value = np.where(theta > 0, positive, negative)
    return np.where(small, -theta / 2.0, value)


def mean(theta: np.ndarray) -> np.ndarray:
    """``E_θ[u] = 1/(1 − e^{−θ}) − 1/θ`` (1/2 at θ = 0)."""
    theta = np.asarray(theta, dtype=float)
    small = np.abs(theta) < _SMALL
    safe = np.where(small, 1.0, theta)
    value = -1.0 / np.expm1(-safe) - 1.0 / safe
    return np.where(small, 0.5 + theta / 12.0, value)


def solve_mean(target: np.ndarray) -> np.ndarray:
    """The θ with ``mean(θ) = target`` (clipped to ``[−THETA_MAX, THETA_MAX]``), by bisection."""
    target = np.asarray(target, dtype=float)
    lo = np.full(target.shape, -THETA_MAX)
    hi = np.full(target.shape, THETA_MAX)
    # 80 halvings of a 2000-wide bracket leave < 2e-21: below double resolution near any root.
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        below = mean(mid) < target
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def sample(rng: np.random.Generator, theta: np.ndarray, n: int) -> np.ndarray:
    """``n`` draws of ``u ~ q_θ`` per coordinate: shape ``(n, len(theta))``, by inverse CDF.

    The CDF is ``(e^{θu} − 1)/(e^θ − 1)``; its inverse ``log1p(v (e^θ − 1))/θ`` is written for
    θ > 0 as ``1 + log(v + (1 − v) e^{−θ})/θ`` so that a large θ does not overflow.
    """
    theta = np.asarray(theta, dtype=float)
    v = rng.random((n, theta.size))
    a = np.abs(theta)
    small = a < _SMALL
    safe = np.where(small, 1.0, a)
    # For |θ| the draw near 1; a negative θ is the mirror image u -> 1 − u.
    w = np.where(small, v, 1.0 + np.log(v + (1.0 - v) * np.exp(-safe)) / safe)
    u = np.where(theta < 0, 1.0 - w, w)
    return np.clip(u, 0.0, 1.0)
