"""The feedback-disturbance box across the mode switches of a PWA plant (docs/method.md §5.1).

(11) bounds ``x^d = x_m − x_j`` (``j = k − a'``, ``m = j − b'``) with one affine model over the
``b'`` samples from ``t_m`` to ``t_j``. On a PWA plant the state may visit other pieces in
between and jump by a reset map ((29) on the drivetrain). In the controller's discrete PWA model
(docs/method.md §3: the piece of the state at a sample gives that sample's ZOH map) the state
after ``b'`` samples is, for each *piece sequence* ``σ_0 … σ_{b'−1}`` (with the resets of its
switches), an affine function of ``x_m``, the known controls and the forward disturbances
``u^d_s ∈ Wu`` of each sample:

    x_{s+1} = ρ_s (A_{σ_s} x_s + B_{σ_s} (u_s + u^d_s) + f_{σ_s}),

with ``ρ_s`` the identity or the reset of the switch ``σ_s → σ_{s+1}`` (coordinates set to 0,
a linear map). Each sequence's set of ``x_j`` is therefore a zonotope in the ``u^d``, whose
interval hull is exact (no wrapping). :func:`switching_box` enumerates the sequences
*consistent with the window*: starting from the piece of the known ``x_m``, a sequence is
extended by the pieces whose region meets the interval hull of its state
(:attr:`SwitchingModels.meets`), and by a reset only where the region of a piece whose entry
resets meets the image. The box is the hull of (11) and of ``x_m − x_j`` over every sequence
and every admissible pair; where every sequence is the prediction model's own piece without a
reset, it is (11)'s box to the bit.

Assumptions (docs/method.md §5.1): the plant is the nominal model, switching and resetting at
the sampling instants (the controller's discrete PWA model; a switch inside a sample is not
covered); the reset maps set coordinates to 0; the applied input of each sample lies in
``u_s + Wu`` (I3); ``a_k ≤ a``, ``b_k ≤ b`` (I9).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ncsverify.errors import ConfigError
from ncsverify.registry import Registry

__all__ = ["FEEDBACK_SETS", "FeedbackSetEntry", "SwitchingModels", "reset_masks",
           "switching_box"]

#: ``meets(lo, hi)``: (Q, n) box corners -> (Q, P) bool, the pieces whose region meets the box
#: (a superset is sound, only less tight).
Meets = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: More branches than this per (run, start) means the enumeration is not what a window of a few
#: samples holds; refused rather than slowing a campaign to a crawl.
MAX_BRANCHES = 4096


def reset_masks(reset: Callable[..., np.ndarray], n_pieces: int, n_x: int) -> np.ndarray:
    """(P, P, n) bool: the coordinates a plant's reset map sets to 0 on each switch σ → τ.

    ``reset(x, piece_from, piece_to)`` is the plant's batched reset map. :func:`switching_box`
    handles resets that set coordinates to 0 (the drivetrain's (29) and the wheel stop); any
    other reset is refused.
    """
    p = np.repeat(np.arange(n_pieces), n_pieces)
    q = np.tile(np.arange(n_pieces), n_pieces)
    probes = []
    for value in (2.0, -3.0):
        x = np.full((len(p), n_x), value)
        probes.append(np.asarray(reset(x, p, q), dtype=float))
    zero = (probes[0] == 0.0) & (probes[1] == 0.0)
    same = (probes[0] == 2.0) & (probes[1] == -3.0)
    if not np.all(zero | same):
        raise ConfigError(
            "controller.feedback_set = 'pwa' needs reset maps that set coordinates to 0 "
            "(docs/method.md §5.1); this plant's reset map does something else"
        )
    return zero.reshape(n_pieces, n_pieces, n_x)


@dataclass(frozen=True, slots=True, kw_only=True)
class SwitchingModels:
    """The discrete PWA model the ``pwa`` box is derived for (module doc).

    Attributes
    ----------
    Ad, Bd, fd : (P, n, n), (P, n), (P, n)
        Every piece's ZOH map over one sample.
    zeroed : (P, P, n) bool
        Coordinates the reset map sets to 0 on the switch σ → τ (:func:`reset_masks`).
    meets : callable
        (Q, n) ``lo``, ``hi`` -> (Q, P) bool, the pieces whose region meets the box.
    model_piece : (M,) int
        The piece each of the controller's prediction models is the map of.
    model_exact : (M,) bool
        Whether the prediction model is that piece's map unmodified (False: the open-mode
        reading, docs/method.md §6.5).
    """

    Ad: np.ndarray
    Bd: np.ndarray
    fd: np.ndarray
    zeroed: np.ndarray
    meets: Meets
    model_piece: np.ndarray
    model_exact: np.ndarray
    _masks: tuple[tuple[tuple[np.ndarray, np.ndarray], ...], ...] = field(init=False, repr=False)
    _plain: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        masks = []
        for sigma in range(len(self.Ad)):
            rows = self.zeroed[sigma]
            entries = []
            for mask in sorted({tuple(m) for m in rows if m.any()}):
                arr = np.array(mask, dtype=bool)
                entries.append((arr, np.all(rows == arr, axis=1)))
            masks.append(tuple(entries))
        object.__setattr__(self, "_masks", tuple(masks))
        # (P, P): the switches σ → τ without a reset (τ = σ included).
        object.__setattr__(self, "_plain", ~self.zeroed.any(axis=2))


def switching_box(
    sw: SwitchingModels,
    model: np.ndarray,
    x_hist: np.ndarray,
    u_hist: np.ndarray,
    k: int,
    a_max: int,
    b_max: int,
    wu: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hull of ``x_m − x_j`` over the piece sequences consistent with the window (module doc).

    Parameters
    ----------
    sw : SwitchingModels
    model : (R,) int
        Each run's prediction model (the one (11) is built with).
    x_hist, u_hist : (R, N, n), (R, N)
        The history as :func:`~ncsverify.disturbance.feedback_box` takes it (NaN: unknown; pairs
        needing an unknown entry are skipped, as there).
    k, a_max, b_max : int
        Current step of the window, the delay bounds in samples.
    wu : (R,)
        Half-width of ``Wu``.

    Returns
    -------
    lo, hi : (R, n)
        The hull (0 included: pairs with ``b' = 0``).
    switched : (R,) bool
        Whether some sequence left the prediction model's own piece or reset; where not, the
        hull is (11)'s box up to rounding and the caller keeps (11)'s.
    """
    R, _, n = x_hist.shape
    lo = np.zeros((R, n))
    hi = np.zeros((R, n))
    switched = np.zeros(R, dtype=bool)
    if b_max == 0 or k == 0:
        return lo, hi, switched
    starts = np.arange(max(0, k - a_max - b_max), k)
    rr, mm = (v.ravel() for v in np.meshgrid(np.arange(R), starts, indexing="ij"))
    xm = x_hist[rr, mm]
    ok = np.all(np.isfinite(xm), axis=1)
    rr, mm, xm = rr[ok], mm[ok], xm[ok]
    if rr.size == 0:
        return lo, hi, switched
    model = np.asarray(model)
    own = sw.model_piece[model[rr]]
    exact = sw.model_exact[model[rr]]
    w = np.asarray(wu, dtype=float)[rr]
    first_pair = np.maximum(1, k - a_max - mm)  # smallest b' with a' = k − m − b' ≤ a
    horizon = np.minimum(b_max, k - mm)
    # Branches: rows of (start, centre c, generators G of the u^d of each sample, switched).
    origin = np.arange(rr.size)
    c = xm.copy()
    G = np.zeros((rr.size, n, b_max))
    off = ~exact  # a modified prediction model: every sequence differs from it
    for t in range(b_max):
        alive = t < horizon[origin]
        origin, c, G, off = origin[alive], c[alive], G[alive], off[alive]
        if origin.size == 0:
            break
        us = u_hist[rr[origin], mm[origin] + t]
        fine = np.isfinite(us)
        origin, c, G, off, us = origin[fine], c[fine], G[fine], off[fine], us[fine]
        radius = np.abs(G).sum(axis=2) * w[origin, None]
        S = sw.meets(c - radius, c + radius)  # (q, P) candidate pieces of x_{m+t}
        q_idx, sigma = np.nonzero(S)
        origin, off = origin[q_idx], off[q_idx] | (sigma != own[origin[q_idx]])
        A = sw.Ad[sigma]
        c = np.einsum("qij,qj->qi", A, c[q_idx]) + sw.Bd[sigma] * us[q_idx, None] + sw.fd[sigma]
        G = np.einsum("qij,qjt->qit", A, G[q_idx])
        G[:, :, t] += sw.Bd[sigma]
        # Where the image meets a piece whose entry from σ resets, a reset branch.
        radius = np.abs(G).sum(axis=2) * w[origin, None]
        T = sw.meets(c - radius, c + radius)
        keep = np.any(T & sw._plain[sigma], axis=1)
        new = [(origin[keep], c[keep], G[keep], off[keep])]
        for s_val in np.unique(sigma):
            for mask, targets in sw._masks[s_val]:
                hit = (sigma == s_val) & np.any(T[:, targets], axis=1)
                if hit.any():
                    keep_coord = ~mask
                    new.append((origin[hit], c[hit] * keep_coord, G[hit] * keep_coord[:, None],
                                np.ones(int(hit.sum()), dtype=bool)))  # fmt: skip
        origin = np.concatenate([v[0] for v in new])
        c = np.concatenate([v[1] for v in new])
        G = np.concatenate([v[2] for v in new])
        off = np.concatenate([v[3] for v in new])
        if origin.size > MAX_BRANCHES * rr.size:
            raise RuntimeError(
                f"switching_box: {origin.size} piece sequences for {rr.size} windows; the "
                f"region test meets too many pieces (docs/method.md §5.1)"
            )
        # The pair (a', b' = t + 1) of each start, where admissible: x^d = x_m − x_{m+t+1}.
        pair = (t + 1) >= first_pair[origin]
        if pair.any():
            radius = np.abs(G[pair]).sum(axis=2) * w[origin[pair], None]
            run = rr[origin[pair]]
            d = xm[origin[pair]] - c[pair]
            np.minimum.at(lo, run, d - radius)
            np.maximum.at(hi, run, d + radius)
            np.logical_or.at(switched, run, off[pair])
    return lo, hi, switched


def _paper(sw, model, lo, hi, x_hist, u_hist, k, a_max, b_max, wu, frozen):
    return lo, hi


def _pwa(sw, model, lo, hi, x_hist, u_hist, k, a_max, b_max, wu, frozen):
    if k == 0 or b_max == 0:
        return lo, hi
    R = lo.shape[0]
    s_lo, s_hi, switched = switching_box(sw, model, x_hist, u_hist, k, a_max, b_max,
                                         np.broadcast_to(np.asarray(wu, dtype=float), (R,)))
    # Where no sequence leaves the model's own piece the box is (11)'s, to the bit; the
    # coordinate the open-mode reading discards (docs/method.md §6.5) stays as (11) gives it
    # (I4 does not check it either).
    widen = switched[:, None] & ~frozen
    return (np.where(widen, np.minimum(lo, s_lo), lo), np.where(widen, np.maximum(hi, s_hi), hi))


@dataclass(frozen=True, slots=True, kw_only=True)
class FeedbackSetEntry:
    """A definition of the box ``Wx_k`` the controller designs for and I4 checks.

    ``factory(sw, model, lo, hi, x_hist, u_hist, k, a, b, wu, frozen)`` -> ``(lo, hi)``: the
    box from (11)'s ``lo``, ``hi`` (R, n) and the history it was built from; ``frozen`` (R, n)
    marks the coordinates the open-mode reading discards. ``switching``: it needs the plant's
    :class:`SwitchingModels`.
    """

    name: str
    label: str
    factory: Callable[..., tuple[np.ndarray, np.ndarray]]
    unit: str = ""
    settings: tuple = ()
    switching: bool = False


#: What ``controller.feedback_set`` accepts (docs/method.md §5, §5.1).
FEEDBACK_SETS: Registry[FeedbackSetEntry] = Registry(
    "feedback set",
    (
        FeedbackSetEntry(name="paper", label="the paper's box (11), one model over the window",
                         factory=_paper),
        FeedbackSetEntry(name="pwa", label="(11) widened by the switches and resets the window "
                         "can hold (docs/method.md §5.1)", factory=_pwa, switching=True),
    ),
    default="paper",
)  # fmt: skip
