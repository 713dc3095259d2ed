"""Network delays as bounded disturbances: the paper's (2)–(12), docs/method.md §4–§5.

Pure functions on arrays; nothing here knows about plants, networks or controllers.

Timing convention (docs/method.md §4, ``sampled`` actuator): at step ``k`` the actuator applies the
newest control received, index ``j_k``, so ``a_k = k − j_k``; control ``u_j`` was computed at
``t_j`` from the newest measurement received, index ``m_j``, so ``b_j = j − m_j``. With
``a_k ≤ a`` and ``b_j ≤ b`` (``a = ⌈τca_max/Ts⌉``, ``b = ⌈τsc_max/Ts⌉``):

* forward disturbance (2): ``u^d_k = u_{j_k} − u_k`` lies in ``Wu = [−w, w]``,
  ``w = min(u_max − u_min, a·uΔ)`` ((4) ∩ (6));
* feedback disturbance (7), read as docs/method.md §5 says: ``x^d_k = x_{m_{j_k}} − x_{j_k}`` (the
  state the applied control was computed from minus the true state at that computation) lies in
  the box ``Wx_k`` of (11), the interval hull over every admissible pair ``(a', b')``;
* the controller's disturbance set is ``W = Bd·Wu ⊕ Wx_k`` (12), given here as vertices (small
  cases, tests) or by its exact support function.

Batching: functions used per simulation step take a leading run axis ``R``; unbatched inputs
(no run axis) give unbatched outputs.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ncsverify import _kernels
from ncsverify._validation import check_int, check_nonnegative, check_positive
from ncsverify.errors import ConfigError

__all__ = [
    "FeedbackGains",
    "delay_steps",
    "feedback_box",
    "feedback_disturbance",
    "feedback_gains",
    "forward_disturbance",
    "forward_set",
    "support_W",
    "w_support_pm",
    "w_vertices",
]


def delay_steps(tau_max_s: float, ts_s: float) -> int:
    """Worst-case delay in samples, ``⌈τ_max / Ts⌉`` (the paper's ``a``, ``b``).

    A relative slack of 1e-9 keeps an exact multiple (``τ = 3 Ts`` written as ``0.015``) at 3
    instead of letting floating-point rounding push it to 4.
    """
    tau = check_nonnegative("tau_max_s", tau_max_s)
    ts = check_positive("ts_s", ts_s)
    return max(0, math.ceil(tau / ts - 1e-9))


def forward_set(u_min, u_max, du_max, a_max: int):
    """Half-width ``w`` of the forward-channel set ``Wu = [−w, w]``, (4) ∩ (6).

    Parameters
    ----------
    u_min, u_max : float or array (R,)
        Input bounds (3), input units (N m for the drivetrain).
    du_max : float or array (R,)
        Rate bound per sample ``uΔ`` of (5), input units per sample.
    a_max : int
        ``a = ⌈τca_max / Ts⌉``, samples.

    Returns
    -------
    float or ndarray (R,)
        ``w = min(u_max − u_min, a·uΔ)``, input units; 0 when ``a = 0``.
    """
    a = check_int("a_max", a_max, minimum=0)
    span = np.asarray(u_max, dtype=float) - np.asarray(u_min, dtype=float)
    du = np.asarray(du_max, dtype=float)
    if np.any(span < 0):
        raise ConfigError(f"u_max must be >= u_min, got u_min={u_min!r}, u_max={u_max!r}")
    if np.any(du < 0):
        raise ConfigError(f"du_max must be >= 0, got {du_max!r}")
    # a = 0 means no forward delay: Wu = {0} even without a rate bound (0·inf is not 0).
    w = np.minimum(span, a * du) if a > 0 else np.zeros_like(span + du)
    return float(w) if w.ndim == 0 else w


def forward_disturbance(u_hist, k: int, j_applied):
    """Realised forward disturbance (2): ``u^d_k = u_{j_k} − u_k``.

    Parameters
    ----------
    u_hist : array (R, N) or (N,)
        Computed controls, ``u_hist[..., j] = u_j``.
    k : int
        Current step.
    j_applied : int or int array (R,)
        Index ``j_k`` of the control the actuator applies at step ``k``.
    """
    u = np.asarray(u_hist, dtype=float)
    j = np.asarray(j_applied)
    if u.ndim == 1:
        return float(u[int(j)] - u[k])
    rows = np.arange(u.shape[0])
    return u[rows, np.broadcast_to(j, (u.shape[0],))] - u[:, k]


def feedback_disturbance(x_hist, j_applied, m_used):
    """Realised feedback disturbance (7): ``x^d_k = x_{m_{j_k}} − x_{j_k}``.

    Parameters
    ----------
    x_hist : array (R, N, n) or (N, n)
        True states, ``x_hist[..., j, :] = x_j``.
    j_applied : int or int array (R,)
        ``j_k``, index of the control applied at step ``k``.
    m_used : int or int array (R,)
        ``m_{j_k}``, index of the measurement that control was computed from.
    """
    x = np.asarray(x_hist, dtype=float)
    if x.ndim == 2:
        return x[int(m_used)] - x[int(j_applied)]
    rows = np.arange(x.shape[0])
    r = x.shape[0]
    return (
        x[rows, np.broadcast_to(np.asarray(m_used), (r,))]
        - x[rows, np.broadcast_to(np.asarray(j_applied), (r,))]
    )


def _batch_model(Ad, Bd, fd, r: int, n: int):
    Ad = np.asarray(Ad, dtype=float)
    Bd = np.asarray(Bd, dtype=float)
    fd = np.zeros(n) if fd is None else np.asarray(fd, dtype=float)
    Ad = np.broadcast_to(Ad, (r, n, n)) if Ad.ndim == 2 else Ad
    Bd = np.broadcast_to(Bd, (r, n)) if Bd.ndim == 1 else Bd
    fd = np.broadcast_to(fd, (r, n)) if fd.ndim == 1 else fd
    for name, arr, shape in (("Ad", Ad, (r, n, n)), ("Bd", Bd, (r, n)), ("fd", fd, (r, n))):
        if arr.shape != shape:
            raise ConfigError(f"{name} must have shape {shape[1:]} or {shape}, got {arr.shape}")
    return Ad, Bd, fd


@dataclass(frozen=True, slots=True)
class FeedbackGains:
    """Matrix powers (11) needs, for lags ``b' = 1..b`` (arrays with a leading run axis R).

    Attributes
    ----------
    i_minus_power : (R, b, n, n)
        ``I − Ad^{b'}``.
    g : (R, b, n)
        ``Ad^i Bd`` for ``i = 0..b−1``.
    f_cum : (R, b, n)
        ``Σ_{i<b'} Ad^i fd``.
    rad_cum : (R, b, n)
        ``Σ_{i<b'} |Ad^i Bd|`` (times ``w`` this is the radius of the Wu part).
    """

    i_minus_power: np.ndarray
    g: np.ndarray
    f_cum: np.ndarray
    rad_cum: np.ndarray

    def take(self, index: np.ndarray) -> FeedbackGains:
        """Gains of the models ``index`` (R,) from a table whose leading axis is the model."""
        return FeedbackGains(*(np.take(a, index, axis=0) for a in (
            self.i_minus_power, self.g, self.f_cum, self.rad_cum)))  # fmt: skip


def feedback_gains(Ad, Bd, fd, b_max: int) -> FeedbackGains:
    """The powers of :class:`FeedbackGains` for models (R, n, n), (R, n), (R, n) or unbatched."""
    b = check_int("b_max", b_max, minimum=0)
    Ad = np.asarray(Ad, dtype=float)
    r = Ad.shape[0] if Ad.ndim == 3 else 1
    n = Ad.shape[-1]
    Ad, Bd, fd = _batch_model(Ad, Bd, fd, r, n)
    powers = np.empty((r, b + 1, n, n))
    powers[:, 0] = np.eye(n)
    for i in range(1, b + 1):
        powers[:, i] = np.matmul(powers[:, i - 1], Ad)
    g = np.einsum("rinm,rm->rin", powers[:, :b], Bd)
    return FeedbackGains(
        i_minus_power=np.eye(n) - powers[:, 1:],
        g=g,
        f_cum=np.cumsum(np.einsum("rinm,rm->rin", powers[:, :b], fd), axis=1),
        rad_cum=np.cumsum(np.abs(g), axis=1),
    )


_KERNEL_MODULE = "ncsverify._disturbance_numba"


def feedback_box(Ad, Bd, fd, x_hist, u_hist, k: int, a_max: int, b_max: int, wu, *, gains=None):
    """The box ``Wx_k`` of (11): interval hull of the feedback disturbance over all delays.

    For every admissible pair ``(a', b') ∈ {0..a} × {0..b}`` the feedback disturbance is, by
    (9)–(11) with the affine term of a PWA mode included,

        x^d = (I − Ad^{b'}) x_{k−a'−b'} − Σ_{i=0}^{b'−1} Ad^i (Bd (u_{k−a'−i−1} + u^d) + fd),
        u^d ∈ Wu = [−w, w]   (interval arithmetic: radius Σ_i |Ad^i Bd| w),

    and the returned box is the hull of all these boxes. Pairs with ``b' = 0`` give ``x^d = 0``,
    so the box always contains 0.

    **Missing entries (decision):** a pair whose state ``x_{k−a'−b'}`` or any of its controls
    ``u_{k−a'−i−1}`` is unknown (NaN, or an index before 0) is *skipped*. This is sound for the
    controller's own history: the pair that actually occurs, ``(a_k, b_{j_k})``, needs
    ``x_{m_{j_k}}``, the very measurement the applied control was computed from, which the
    controller had received by ``t_{j_k} ≤ t_k``, and controls it computed itself. So skipping never
    drops the realised pair as long as ``x_hist`` holds every measurement received so far. The
    simulator's invariant check passes the true (complete) history, where only indices before 0
    are skipped.

    Parameters
    ----------
    Ad : array (n, n) or (R, n, n)
        Discrete state matrix of the mode (``e^{A Ts}``).
    Bd : array (n,) or (R, n)
        Discrete input vector.
    fd : array (n,) or (R, n) or None
        Discrete affine term (0 for a linear plant).
    x_hist : array (R, N, n) or (N, n)
        State history, ``x_hist[..., j, :] = x_j``; NaN where unknown. Needs ``N ≥ k``.
    u_hist : array (R, N) or (N,)
        Computed controls, ``u_hist[..., j] = u_j``; NaN where unknown. Needs ``N ≥ k``.
    k : int
        Current step (entries up to ``k − 1`` are used).
    a_max, b_max : int
        ``a``, ``b`` in samples.
    wu : float or array (R,)
        Half-width of ``Wu``, input units.
    gains : FeedbackGains, optional
        :func:`feedback_gains` of ``(Ad, Bd, fd, b_max)`` precomputed (e.g. per PWA piece and
        gathered per run), to keep the matrix powers out of a per-step loop.

    The numpy reference below and the compiled kernel (:mod:`ncsverify._disturbance_numba`,
    chosen by :mod:`ncsverify._kernels`) perform the same operations in the same order (dot
    products summed left to right), so they return the same bits (tested).

    Returns
    -------
    lo, hi : ndarray (R, n) or (n,)
        Lower and upper corners of ``Wx_k``, state units.
    """
    k = check_int("k", k, minimum=0)
    a = check_int("a_max", a_max, minimum=0)
    b = check_int("b_max", b_max, minimum=0)
    x = np.asarray(x_hist, dtype=float)
    u = np.asarray(u_hist, dtype=float)
    unbatched = x.ndim == 2
    if unbatched:
        x, u = x[None], u[None]
    if x.ndim != 3 or u.ndim != 2 or u.shape[:2] != x.shape[:2]:
        raise ConfigError(
            f"x_hist must be (R, N, n) and u_hist (R, N) with the same R, N; "
            f"got {np.shape(x_hist)} and {np.shape(u_hist)}"
        )
    r, n_hist, n = x.shape
    if n_hist < k:
        raise ConfigError(f"x_hist/u_hist must hold at least k={k} entries, got N={n_hist}")
    w = np.broadcast_to(np.asarray(wu, dtype=float), (r,))
    if np.any(w < 0):
        raise ConfigError(f"wu must be >= 0, got {wu!r}")
    if b == 0:  # every pair has b' = 0: x^d = 0
        return (np.zeros(n), np.zeros(n)) if unbatched else (np.zeros((r, n)), np.zeros((r, n)))
    if gains is None:
        Ad, Bd, fd = _batch_model(Ad, Bd, fd, r, n)
        gains = feedback_gains(Ad, Bd, fd, b)
    if _kernels.use_numba() and gains.g.shape[0] == r and gains.g.shape[1] == b:
        # The kernel enumerates the pairs itself (skipping those reaching before index 0).
        # Contiguous arguments: one layout, one compilation.
        lo, hi = _kernels.load(_KERNEL_MODULE).feedback_box_batch(
            np.ascontiguousarray(x), np.ascontiguousarray(u), k, a, b, np.ascontiguousarray(w),
            gains.i_minus_power, gains.g,
            gains.f_cum, gains.rad_cum,
        )  # fmt: skip
        return (lo[0], hi[0]) if unbatched else (lo, hi)
    lo = np.zeros((r, n))
    hi = np.zeros((r, n))
    # All pairs (a', b') with b' >= 1 at once; b' = 0 gives x^d = 0, already in the box.
    ap, bp = (v.ravel() for v in np.meshgrid(np.arange(a + 1), np.arange(1, b + 1)))
    m = k - ap - bp
    lag = np.arange(b)
    uidx = k - ap[:, None] - lag[None, :] - 1  # u_{k−a'−i−1}, used for i < b'
    used = lag[None, :] < bp[:, None]
    keep = (m >= 0) & np.all((uidx >= 0) | ~used, axis=1)
    if not keep.any():
        return (lo[0], hi[0]) if unbatched else (lo, hi)
    ap, bp, m, uidx, used = ap[keep], bp[keep], m[keep], uidx[keep], used[keep]
    xm = x[:, m, :]  # (R, Q, n)
    um = np.where(used, u[:, np.maximum(uidx, 0)], 0.0)  # (R, Q, b)
    # Dot products summed left to right, as the compiled kernel's scalar loops do.
    imp = gains.i_minus_power[:, bp - 1]  # (R, Q, n, n)
    state = imp[..., 0] * xm[:, :, None, 0]
    for j in range(1, n):
        state = state + imp[..., j] * xm[:, :, None, j]
    inputs = gains.g[:, None, 0] * um[:, :, 0:1]
    for i in range(1, b):
        inputs = inputs + gains.g[:, None, i] * um[:, :, i : i + 1]
    center = state - inputs - gains.f_cum[:, bp - 1]
    rad = gains.rad_cum[:, bp - 1] * w[:, None, None]
    valid = np.all(np.isfinite(xm), axis=2) & np.all(np.isfinite(um), axis=2)  # (R, Q)
    lo = np.minimum(lo, np.where(valid[..., None], center - rad, np.inf).min(axis=1))
    hi = np.maximum(hi, np.where(valid[..., None], center + rad, -np.inf).max(axis=1))
    return (lo[0], hi[0]) if unbatched else (lo, hi)


def w_vertices(Bd, wu, box_lo, box_hi):
    """Vertices of ``W = Bd·Wu ⊕ Wx`` (12), for small cases and tests.

    Parameters
    ----------
    Bd : array (n,) or (R, n)
    wu : float or array (R,)
    box_lo, box_hi : array (n,) or (R, n)

    Returns
    -------
    ndarray (E, n) or (R, E, n), ``E = 2^{n+1}``
        Every sum of a box corner and ``±w Bd`` (duplicates kept when the box is flat).
    """
    lo = np.asarray(box_lo, dtype=float)
    hi = np.asarray(box_hi, dtype=float)
    unbatched = lo.ndim == 1
    lo2, hi2 = np.atleast_2d(lo), np.atleast_2d(hi)
    r, n = lo2.shape
    b2 = np.broadcast_to(np.asarray(Bd, dtype=float), (r, n))
    w = np.broadcast_to(np.asarray(wu, dtype=float), (r,))
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=n)))  # (2^n, n)
    box = lo2[:, None, :] + corners[None] * (hi2 - lo2)[:, None, :]  # (R, 2^n, n)
    seg = np.stack([w[:, None] * b2, -w[:, None] * b2], axis=1)  # (R, 2, n)
    verts = (box[:, :, None, :] + seg[:, None, :, :]).reshape(r, -1, n)
    return verts[0] if unbatched else verts


def support_W(directions, Bd, wu, box_lo, box_hi):
    """Exact support function of ``W = Bd·[−w, w] ⊕ [lo, hi]``.

    ``h_W(c) = |c·Bd| w + Σ_l max(c_l lo_l, c_l hi_l)`` (support of a sum = sum of supports; the
    segment's support is ``|c·Bd| w``, the box's is separable).

    Parameters
    ----------
    directions : array (q, n) or (R, q, n)
    Bd : array (n,) or (R, n)
    wu : float or array (R,)
    box_lo, box_hi : array (n,) or (R, n)

    Returns
    -------
    ndarray (q,) or (R, q)
    """
    c = np.asarray(directions, dtype=float)
    lo = np.asarray(box_lo, dtype=float)
    hi = np.asarray(box_hi, dtype=float)
    unbatched = lo.ndim == 1 and c.ndim == 2 and np.ndim(Bd) == 1 and np.ndim(wu) == 0
    lo2, hi2 = np.atleast_2d(lo), np.atleast_2d(hi)
    r, n = lo2.shape
    b2 = np.atleast_2d(np.asarray(Bd, dtype=float))
    r = max(r, b2.shape[0], c.shape[0] if c.ndim == 3 else 1)
    w = np.broadcast_to(np.asarray(wu, dtype=float), (r,))
    c3 = np.broadcast_to(c, (r, *c.shape[-2:])) if c.ndim == 2 else c
    b2, lo2, hi2 = (np.broadcast_to(v, (r, n))[:, None, :] for v in (b2, lo2, hi2))
    # Sums over the state left to right, as the compiled kernel's scalar loops do.
    dot = c3[..., 0] * b2[..., 0]
    box = np.maximum(c3[..., 0] * lo2[..., 0], c3[..., 0] * hi2[..., 0])
    for q in range(1, n):
        dot = dot + c3[..., q] * b2[..., q]
        box = box + np.maximum(c3[..., q] * lo2[..., q], c3[..., q] * hi2[..., q])
    h = np.abs(dot) * w[:, None] + box
    return h[0] if unbatched else h


def _rows(value, shape) -> np.ndarray:
    """``value`` as a C-contiguous float array of ``shape`` (broadcast only when needed)."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        arr = np.broadcast_to(arr, shape)
    return np.ascontiguousarray(arr)


def w_support_pm(P, Bd, wu, box_lo, box_hi):
    """Support of ``W`` in the directions ``+P_j`` then ``−P_j``: what (23) needs per CLF row.

    Parameters
    ----------
    P : array (p, n)
        CLF matrix of ``V(x) = ||P x||_∞`` (21).
    Bd, wu, box_lo, box_hi
        As in :func:`support_W`.

    Returns
    -------
    ndarray (2p,) or (R, 2p)
        ``[h_W(P_1), …, h_W(P_p), h_W(−P_1), …, h_W(−P_p)]``.

    Batched (R, n) boxes take the compiled kernel when :mod:`ncsverify._kernels` says so (the
    same bits as :func:`support_W`, tested).
    """
    P = np.asarray(P, dtype=float)
    lo = np.asarray(box_lo, dtype=float)
    if _kernels.use_numba() and lo.ndim == 2 and P.ndim == 2:
        r, n = lo.shape
        return _kernels.load(_KERNEL_MODULE).support_pm_batch(
            P, _rows(Bd, (r, n)), _rows(wu, (r,)), lo, _rows(box_hi, (r, n))
        )
    return support_W(np.concatenate([P, -P], axis=0), Bd, wu, box_lo, box_hi)
