"""Offline CLF synthesis: local LQR feedback and an ∞-norm Lyapunov matrix (docs/method.md §6.1).

``V(x) = ||P x||_∞`` (21) with ``P`` (p × n, full column rank) such that
``||P A_cl x||_∞ ≤ ρ_V ||P x||_∞`` for ``A_cl = A_d + B_d K``.

Construction (Polański, IEEE TAC 1995; Christophersen & Morari): bring ``A_cl`` to real block form
``T⁻¹ A_cl T = blockdiag(λ_i, r_j·Rot(θ_j))``. A real eigenvalue gives one row (contraction
``|λ_i|``). A complex pair rotates its 2-D coordinates, so it gets ``N`` rows
``[cos(kπ/N), sin(kπ/N)]``, a regular 2N-gon, whose norm is within ``cos(π/2N)`` of the Euclidean
one: the block contracts by at most ``r_j / cos(π/2N)``. ``N`` is raised until the LP certificate
below is below the target.

Certificate (exact, not sampled): ``ρ_V = min ||H||_∞ s.t. H P = P A_cl``. Row by row this is
``min ||h||_1 s.t. h P = P_i A_cl``, the LP dual of ``max P_i A_cl x s.t. ||P x||_∞ ≤ 1``, so
``ρ_V`` *equals* the contraction factor ``max_{V(x) ≤ 1} V(A_cl x)`` (P full column rank makes the
primal bounded). Solved with HiGHS.

**Scale (decision, docs/method.md §6 "Decision scale").** ``P`` is normalised so
``max |P_ij| = 1e4`` by default (configurable, ``max_entry``): the CLF terms (22)–(23) must
dominate the small cost weights ``Px = 1e-4 I``, ``Qx = 2e-3 I``, or the cheapest step is to hold
``u_ss``. ρ_V does not depend on the scale. The default ``α3 = q·||P (x − x_ss)||_∞`` uses
``q = 0.02`` (set in :class:`ncsverify.control.mpc.OneStepMpc`).

Bounds (14) for (21): ``α1(s) = σ_min(P)/√p · s`` and ``α2(s) = ||P||_∞ s`` (induced ∞-norm,
max row sum): ``V(x) ≥ ||P x||_2/√p ≥ σ_min ||x||_2/√p`` and
``V(x) ≤ ||P||_∞ ||x||_∞ ≤ ||P||_∞ ||x||_2``, so (14) holds with the Euclidean norm for both
(and ``α2`` also with the ∞-norm).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import solve_discrete_are
from scipy.optimize import linprog

from ncsverify._validation import check_in_range, check_int, check_positive
from ncsverify.errors import ConfigError

__all__ = [
    "ClfDesign",
    "bryson_weights",
    "certified_matrix",
    "certify_pieces",
    "common_quadratic_gains",
    "contraction_factor",
    "lqr_gain",
    "polygonal_lyapunov",
    "polyhedral_common_lyapunov",
    "synthesize_clf",
    "synthesize_switching_clf",
    "unreachable_modes",
]


def lqr_gain(Ad, Bd, Q=None, R=1.0) -> np.ndarray:
    """Discrete LQR gain ``K`` (``u = K x``, so ``A_cl = A_d + B_d K``).

    Parameters
    ----------
    Ad : array (n, n); Bd : array (n,)
    Q : array (n, n), default identity; R : float > 0

    Returns
    -------
    ndarray (n,)
    """
    Ad = np.asarray(Ad, dtype=float)
    b = np.asarray(Bd, dtype=float).reshape(-1, 1)
    n = Ad.shape[0]
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    r = np.array([[check_positive("R", R)]])
    X = solve_discrete_are(Ad, b, Q, r)
    return -np.linalg.solve(r + b.T @ X @ b, b.T @ X @ Ad)[0]


def bryson_weights(x_scale, u_scale) -> tuple[np.ndarray, float]:
    """LQR weights from physical scales (Bryson's rule): ``Q = diag(x_scale⁻²)``, ``R = u_scale⁻²``.

    Each scale is the largest deviation of that state (input) one is willing to accept, in its
    own unit, so ``x' Q x + R u²`` counts every deviation in "fractions of acceptable" and the
    LQR no longer depends on the units the model happens to be written in (with ``Q = I`` a
    0.1 rad torsion and a 0.1 rad/s speed error weigh the same).

    Parameters
    ----------
    x_scale : array (n,)
        Acceptable deviation per state, > 0, state units.
    u_scale : float
        Acceptable input deviation, > 0, input units.

    Returns
    -------
    Q : ndarray (n, n); R : float
    """
    x = np.asarray(x_scale, dtype=float)
    if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)) or np.any(x <= 0):
        raise ConfigError(
            f"x_scale must be a non-empty vector of finite values > 0, got {x_scale!r}"
        )
    u = check_positive("u_scale", u_scale)
    return np.diag(1.0 / x**2), 1.0 / u**2


def contraction_factor(P, A) -> tuple[float, np.ndarray]:
    """Exact ``ρ_V = max_{||P x||_∞ ≤ 1} ||P A x||_∞`` by the LP ``min ||H||_∞ s.t. H P = P A``.

    Returns
    -------
    rho : float
        ``+inf`` if some row has no solution (``P`` not full column rank).
    row_norms : ndarray (p,)
        ``||h_i||_1`` per row (the contraction of each face).
    """
    P = np.asarray(P, dtype=float)
    A = np.asarray(A, dtype=float)
    p = P.shape[0]
    target = P @ A
    a_eq = np.hstack([P.T, -P.T])  # h = h⁺ − h⁻, (h⁺ − h⁻) P = c
    cost = np.ones(2 * p)
    norms = np.empty(p)
    for i in range(p):
        res = linprog(cost, A_eq=a_eq, b_eq=target[i], bounds=(0, None), method="highs")
        norms[i] = res.fun if res.status == 0 else math.inf
    return float(norms.max()), norms


def _real_block_form(A):
    """Real basis ``T`` and blocks: list of (kind, columns, modulus) with kind 'real'/'complex'."""
    w, v = np.linalg.eig(A)
    cols: list[np.ndarray] = []
    blocks: list[tuple[str, list[int], float]] = []
    used = np.zeros(len(w), dtype=bool)
    for i in np.argsort(-np.abs(w)):
        if used[i]:
            continue
        used[i] = True
        if abs(w[i].imag) <= 1e-12 * max(1.0, abs(w[i])):
            blocks.append(("real", [len(cols)], abs(w[i].real)))
            cols.append(v[:, i].real)
        else:
            j = next(j for j in range(len(w)) if not used[j] and np.isclose(w[j], np.conj(w[i])))
            used[j] = True
            blocks.append(("complex", [len(cols), len(cols) + 1], abs(w[i])))
            cols += [v[:, i].real, v[:, i].imag]
    T = np.column_stack(cols)
    cond = np.linalg.cond(T)
    if not np.isfinite(cond) or cond > 1e12:
        raise ConfigError(
            f"A_cl is (nearly) defective, eigenvector condition number {cond:.3g}: choose other "
            "LQR weights Q, R so the closed loop has distinct eigenvalues"
        )
    return T, blocks


def polygonal_lyapunov(A_cl, sides: Sequence[int] | int):
    """``P`` of the real block form with ``N`` polygon rows per complex pair (``sides``).

    Parameters
    ----------
    A_cl : array (n, n)
    sides : int or one int per complex pair (ordered by decreasing modulus)

    Returns
    -------
    P : ndarray (p, n)
    """
    T, blocks = _real_block_form(np.asarray(A_cl, dtype=float))
    t_inv = np.linalg.inv(T)
    n_complex = sum(1 for b in blocks if b[0] == "complex")
    sides = [sides] * n_complex if isinstance(sides, int) else list(sides)
    rows, c = [], 0
    for kind, idx, _ in blocks:
        if kind == "real":
            rows.append(t_inv[idx[0]])
        else:
            n_sides = sides[c]
            c += 1
            ang = np.arange(n_sides) * math.pi / n_sides
            poly = np.column_stack([np.cos(ang), np.sin(ang)])
            rows.extend(poly @ t_inv[idx])
    return np.array(rows)


@dataclass(frozen=True, slots=True, kw_only=True)
class ClfDesign:
    """Result of :func:`synthesize_clf`.

    Attributes
    ----------
    K : ndarray (n,)
        Local feedback, ``u = K x``.
    P : ndarray (p, n)
        CLF matrix, scaled to ``max |P_ij| = max_entry``.
    rho_v : float
        Certified contraction factor of ``V`` under ``A_cl`` (LP, exact).
    a_cl : ndarray (n, n)
        ``A_d + B_d K``.
    sides : tuple of int
        Polygon rows per complex pair.
    spectral_radius : float
        ``max |eig(A_cl)|`` (lower bound for any ``ρ_V``).
    piece_gains : dict of int -> ndarray (n,)
        The feedback that witnesses the certificate of each piece it names (the switching
        design, docs/method.md §6.1.3); the pieces it does not name are certified with ``K``.
    """

    K: np.ndarray
    P: np.ndarray
    rho_v: float
    a_cl: np.ndarray
    sides: tuple[int, ...]
    spectral_radius: float
    piece_gains: dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if np.linalg.matrix_rank(self.P) < self.P.shape[1]:
            raise ConfigError(f"ClfDesign.P must have full column rank, got shape {self.P.shape}")

    def alpha1(self, s):
        """``α1(s) = σ_min(P)/√p · s`` of (14), for the Euclidean norm of ``x``."""
        sv = np.linalg.svd(self.P, compute_uv=False)
        return sv.min() / math.sqrt(self.P.shape[0]) * np.asarray(s, dtype=float)

    def alpha2(self, s):
        """``α2(s) = ||P||_∞ s`` of (14) (max row sum), for the Euclidean or ∞-norm of ``x``."""
        return np.abs(self.P).sum(axis=1).max() * np.asarray(s, dtype=float)


def synthesize_clf(
    Ad,
    Bd,
    *,
    Q=None,
    R: float = 1.0,
    rho_target: float | None = None,
    max_entry: float = 1e4,
    max_sides: int = 4096,
) -> ClfDesign:
    """LQR gain and a certified ∞-norm Lyapunov matrix for ``A_d + B_d K`` (docs/method.md §6.1).

    Parameters
    ----------
    Ad : array (n, n); Bd : array (n,)
        The discrete model the local controller is designed on (e.g. the operating mode).
    Q, R
        LQR weights (default ``Q = I``, ``R = 1``).
    rho_target : float, optional
        Required ``ρ_V``; default ``(1 + spectral radius)/2``. Must exceed the spectral radius.
    max_entry : float
        Scale of ``P`` (``max |P_ij|``), see the module docstring.
    max_sides : int
        Cap on the polygon rows per complex pair.
    """
    Ad = np.asarray(Ad, dtype=float)
    Bd = np.asarray(Bd, dtype=float)
    check_positive("max_entry", max_entry)
    check_int("max_sides", max_sides, minimum=2)
    K = lqr_gain(Ad, Bd, Q, R)
    a_cl = Ad + np.outer(Bd, K)
    P, rho, sides, radius = certified_matrix(a_cl, rho_target=rho_target, max_entry=max_entry,
                                             max_sides=max_sides)  # fmt: skip
    return ClfDesign(K=K, P=P, rho_v=rho, a_cl=a_cl, sides=sides, spectral_radius=radius)


def certified_matrix(
    a_cl: np.ndarray, *, rho_target: float | None = None, max_entry: float = 1e4,
    max_sides: int = 4096,
) -> tuple[np.ndarray, float, tuple[int, ...], float]:  # fmt: skip
    """The ∞-norm Lyapunov matrix ``P`` of a closed loop ``a_cl`` (module docstring) with its
    LP certificate: ``(P scaled to max |P_ij| = max_entry, ρ_V, polygon rows per complex pair,
    spectral radius)``. Raises ConfigError when ``ρ_V ≤ rho_target`` (default ``(1 +
    spectral radius)/2``) cannot be certified with ``max_sides`` rows per pair."""
    radius = float(np.abs(np.linalg.eigvals(a_cl)).max())
    target = (1.0 + radius) / 2.0 if rho_target is None else float(rho_target)
    if target <= radius:
        raise ConfigError(
            f"rho_target must exceed the spectral radius {radius:.6g} of A_cl, got {rho_target}"
        )
    _, blocks = _real_block_form(a_cl)
    mods = [m for kind, _, m in blocks if kind == "complex"]
    # First guess from the polygon bound r / cos(π/2N) ≤ target, then refine until certified.
    sides = [
        max(2, math.ceil(math.pi / (2 * math.acos(min(1.0, m / target))))) if m > 0 else 2
        for m in mods
    ]
    while True:
        P = polygonal_lyapunov(a_cl, sides)
        rho, _ = contraction_factor(P, a_cl)
        if rho <= target:
            break
        if max(sides, default=0) * 2 > max_sides or not mods:
            raise ConfigError(
                f"could not certify rho_V <= {target:.6g} (got {rho:.6g}) with at most "
                f"{max_sides} polygon rows per complex pair; raise max_sides or rho_target"
            )
        sides = [s * 2 for s in sides]
    P = P * (max_entry / np.abs(P).max())
    return P, rho, tuple(sides), radius


def unreachable_modes(Ad: Any, Bd: Any) -> list[complex]:
    """The modes ``λ`` of ``A_d`` with ``|λ| ≥ 1`` that no input reaches (PBH rank test on
    ``[λI − A_d, B_d]``): no feedback stabilises them, so no CLF certificate exists
    (docs/method.md §6.1.1). ``B_d`` is (n,) or (n, m)."""
    A = np.asarray(Ad, dtype=float)
    n = A.shape[0]
    B = np.asarray(Bd, dtype=float).reshape(n, -1)
    scale = max(1.0, float(np.abs(A).max()), float(np.abs(B).max()))
    out = []
    for lam in np.linalg.eigvals(A):
        if abs(lam) < 1.0 - 1e-12:
            continue
        sv = np.linalg.svd(np.hstack([lam * np.eye(n) - A, B]), compute_uv=False)
        if sv.min() <= 1e-9 * scale:
            out.append(complex(lam))
    return out


def certify_pieces(
    P,
    K,
    models: Sequence[tuple[np.ndarray, np.ndarray]],
    gains: Mapping[int, np.ndarray] | None = None,
) -> np.ndarray:
    """``ρ_V`` of the same ``P`` for each PWA piece in closed loop with ``K``, or with the
    piece's own gain where ``gains`` names one (the switching design's witnesses).

    Parameters
    ----------
    P : array (p, n); K : array (n,)
    models : sequence of (Ad (n, n), Bd (n,))
        Discrete pieces (affine terms do not affect the contraction of the linear part).
    gains : mapping piece index -> array (n,), optional

    Returns
    -------
    ndarray (len(models),)
        ``ρ_V`` per piece; the piece is certified by this ``P`` iff ``ρ_V < 1``.
    """
    gains = gains or {}
    out = []
    for i, (a, b) in enumerate(models):
        k = np.asarray(gains.get(i, K), dtype=float)
        out.append(contraction_factor(P, np.asarray(a) + np.outer(np.asarray(b), k))[0])
    return np.array(out)


def common_quadratic_gains(
    models: Sequence[tuple[np.ndarray, np.ndarray]], *, rate: float, x_scale=None
) -> list[np.ndarray]:
    """Per-piece gains ``K_i`` with a common quadratic Lyapunov function contracting at ``rate``.

    The LMI of the switched linear system (docs/method.md §6.1.3): find ``X ≻ 0`` and ``Y_i``
    with ``[[rate² X, (A_i X + B_i Y_i)ᵀ], [A_i X + B_i Y_i, X]] ⪰ 0`` for every piece
    (Schur complement of ``(A_i + B_i K_i)ᵀ X⁻¹ (A_i + B_i K_i) ⪯ rate² X⁻¹``, ``K_i =
    Y_i X⁻¹``), written in the coordinates ``x = diag(x_scale) z`` for conditioning and solved
    with Clarabel, maximising ``λ_min(X)`` under ``trace X ≤ n`` (a round ellipsoid).

    Returns
    -------
    list of ndarray (n,), one gain per model
    """
    import cvxpy as cp  # only the switching design needs an SDP solver

    n = np.asarray(models[0][0]).shape[0]
    scale = np.ones(n) if x_scale is None else np.asarray(x_scale, dtype=float)
    s_inv = 1.0 / scale
    X = cp.Variable((n, n), symmetric=True)
    Ys = [cp.Variable((1, n)) for _ in models]
    cons = [X >> 1e-9 * np.eye(n), cp.trace(X) <= n]
    for (a, b), Y in zip(models, Ys, strict=True):
        A = s_inv[:, None] * np.asarray(a, dtype=float) * scale[None, :]
        B = (s_inv * np.asarray(b, dtype=float)).reshape(n, 1)
        M = cp.bmat([[rate**2 * X, (A @ X + B @ Y).T], [A @ X + B @ Y, X]])
        cons.append((M + M.T) / 2 >> 0)
    problem = cp.Problem(cp.Maximize(cp.lambda_min(X)), cons)
    problem.solve(solver="CLARABEL")
    if problem.status != "optimal" or X.value is None or problem.value <= 0:
        raise ConfigError(
            f"no common quadratic Lyapunov function contracting at rate {rate:g} for the "
            f"{len(models)} switching pieces (SDP status {problem.status})"
        )
    x_inv = np.linalg.inv(X.value)
    gains = [(np.asarray(Y.value) @ x_inv).ravel() * s_inv for Y in Ys]
    # A posteriori, in numpy: the solver's tolerance must not pass a piece that cannot contract
    # (an uncontrollable mode at |λ| ≥ rate gives a nearly singular X and a "solution").
    for i, ((a, b), k) in enumerate(zip(models, gains, strict=True)):
        radius = float(np.abs(np.linalg.eigvals(np.asarray(a) + np.outer(b, k))).max())
        if not radius <= rate * (1.0 + 1e-6):
            raise ConfigError(
                f"no common quadratic Lyapunov function contracting at rate {rate:g} for the "
                f"{len(models)} switching pieces (piece {i} of them: spectral radius "
                f"{radius:.6g} with its gain)"
            )
    return gains


def _support(rows: np.ndarray, c: np.ndarray) -> float:
    """``max c·x`` over ``||rows x||_∞ ≤ 1`` (HiGHS); ``+inf`` when unbounded."""
    res = linprog(-c, A_ub=np.vstack([rows, -rows]), b_ub=np.ones(2 * len(rows)),
                  bounds=(None, None), method="highs")  # fmt: skip
    return -float(res.fun) if res.status == 0 else math.inf


def _prune(rows: np.ndarray, tol: float) -> np.ndarray:
    """The rows of ``rows`` that are not implied by the others (each one LP)."""
    keep = np.ones(len(rows), dtype=bool)
    for j in range(len(rows)):
        keep[j] = False
        if _support(rows[keep], rows[j]) > 1.0 + tol:
            keep[j] = True
    return rows[keep]


def polyhedral_common_lyapunov(
    P0, closed_loops: Sequence[np.ndarray], *, rho: float, max_rows: int = 2000, tol: float = 1e-9
) -> np.ndarray:
    """A ``P`` whose ball ``||P x||_∞ ≤ 1`` every ``A_i`` maps into ``rho`` times itself.

    The largest such set inside ``||P0 x||_∞ ≤ 1`` is the limit of ``S ∩ ⋂_i A_i⁻¹(rho S)``
    (Blanchini's contractive-set iteration for a switched linear system): every row ``r`` of
    the current ``P`` yields the candidate rows ``r A_i / rho``, a candidate implied by the
    current rows (its maximum over the set ≤ 1, one LP) is dropped, and the iteration ends
    when no candidate is new. The result then satisfies ``||P A_i x||_∞ ≤ rho ||P x||_∞`` for
    every ``i``; it ends in finitely many rows when ``rho`` exceeds the joint spectral radius of
    the ``A_i`` (e.g. under :func:`common_quadratic_gains` at a smaller rate).

    Returns
    -------
    P : ndarray (p, n), redundant rows removed
    """
    rows = [np.asarray(r, dtype=float) for r in np.asarray(P0, dtype=float)]
    queue = list(range(len(rows)))
    while queue:
        r = rows[queue.pop(0)]
        for a in closed_loops:
            new = r @ a / rho
            if _support(np.array(rows), new) > 1.0 + tol:
                rows.append(new)
                queue.append(len(rows) - 1)
        if len(rows) > max_rows:
            raise ConfigError(
                f"the contractive-set iteration did not end within {max_rows} rows at rho = "
                f"{rho:g}: raise rho or clf_neighbourhood's pieces fewer"
            )
    return _prune(np.array(rows), tol)


def synthesize_switching_clf(
    Ad,
    Bd,
    *,
    design_piece: int,
    pieces: Sequence[int],
    Q=None,
    R: float = 1.0,
    x_scale=None,
    rate: float = 0.95,
    rho_target: float = 0.98,
    max_entry: float = 1e4,
    max_rows: int = 2000,
) -> ClfDesign:
    """One ``P`` that is a CLF on every piece in ``pieces`` (docs/method.md §6.1.3).

    The design piece's LQR ``K`` and the paper's ``P`` (:func:`synthesize_clf`) start it;
    :func:`common_quadratic_gains` gives each piece a gain ``K_i`` under which the pieces
    share a quadratic Lyapunov function at ``rate``, and :func:`polyhedral_common_lyapunov`
    grows the paper's ``P`` into a common ∞-norm one at ``rho_target`` for the closed loops
    ``A_i + B_i K_i``. Certificate: ``ρ_V`` of each piece with its ``K_i`` (LP,
    :func:`contraction_factor`), all ≤ ``rho_target``. ``K`` stays the design piece's LQR (the
    baseline's feedback); the witnesses are in ``piece_gains``.

    Parameters
    ----------
    Ad, Bd : arrays (P, n, n), (P, n)
        Every piece's discrete model.
    design_piece : int
    pieces : sequence of int
        The pieces to certify (the design piece is added).
    """
    check_in_range("rate", rate, 0.0, 1.0, closed=False)
    check_in_range("rho_target", rho_target, rate, 1.0, closed=False)
    Ad = np.asarray(Ad, dtype=float)
    Bd = np.asarray(Bd, dtype=float)
    paper = synthesize_clf(Ad[design_piece], Bd[design_piece], Q=Q, R=R, max_entry=1.0)
    family = [design_piece, *sorted({int(p) for p in pieces} - {int(design_piece)})]
    # Pieces with the same linear part (the drivetrain's moving and breakaway) share a gain.
    distinct: list[int] = []
    for p in family:
        if not any(np.array_equal(Ad[p], Ad[q]) and np.array_equal(Bd[p], Bd[q]) for q in distinct):
            distinct.append(p)
    gains_d = common_quadratic_gains([(Ad[p], Bd[p]) for p in distinct], rate=rate, x_scale=x_scale)
    gains: dict[int, np.ndarray] = {}
    for p in range(len(Ad)):  # every piece with a certified linear part gets its witness
        for q, k in zip(distinct, gains_d, strict=True):
            if np.array_equal(Ad[p], Ad[q]) and np.array_equal(Bd[p], Bd[q]):
                gains[p] = k
    loops = [Ad[p] + np.outer(Bd[p], gains[p]) for p in distinct]
    P = polyhedral_common_lyapunov(paper.P, loops, rho=rho_target, max_rows=max_rows)
    rho = max(contraction_factor(P, a)[0] for a in loops)
    P = P * (max_entry / np.abs(P).max())
    return ClfDesign(
        K=paper.K, P=P, rho_v=rho, a_cl=paper.a_cl, sides=paper.sides,
        spectral_radius=paper.spectral_radius, piece_gains=gains,
    )  # fmt: skip
