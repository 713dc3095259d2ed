"""Exact continuous-time propagation of a PWA plant between events (docs/method.md §3).

:class:`Propagator` advances a batch of R runs over per-run durations with the input held
constant. Inside one affine piece the ZOH map ``expm([[A, B, f], [0, 0, 0], [0, 0, 0]]·h)`` is
the *exact* solution, so the only approximation is *where* a piece switch happens:

* ``locate_events=False`` (campaign default): the interval is cut into sub-steps of length
  ``substep_s`` (plus one exact remainder), with per-piece propagators precomputed once; the
  piece is checked at the end of every sub-step, where the reset maps are applied. A switch is
  thus detected up to one sub-step late. Where the vector field is continuous across the
  boundary (κ between closing/closed/locked, stuck/breakaway) the local error is
  O(h² ‖ΔA‖ ‖ẋ‖); where it jumps (open → closing: Tc jumps by c_c times the slip speed; the
  wheel stopping) it is O(h ‖Δẋ‖), so the global error is first order in ``substep_s``.
  Cost: one batched matrix–vector product per sub-step plus ``piece_of``.
* ``locate_events=True`` (reference accuracy): when a sub-step ends in another piece, the
  first exit time inside it is bisected to ``event_tol_s`` with batched exact exponentials of
  the old piece, the state is advanced to just past the crossing, reset, and continued in the
  new piece. The error is then O(event_tol_s ‖Δẋ‖) per event at the cost of ~log2(h/tol)
  batched ``expm`` calls per crossing. A run that switches back into the piece it started the
  sub-step in (chattering on a boundary: a sliding mode) or that reaches
  ``max_events_per_substep`` switches finishes that sub-step in the plain mode.

Both modes are batched over the run axis: the loop runs over sub-steps, never over runs.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import scipy.linalg

from ncsverify import _kernels
from ncsverify._linalg import matvec_in_order
from ncsverify._validation import check_int, check_positive
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import augmented_matrix
from ncsverify.plant.base import Plant, input_shape
from ncsverify.plant.batch import PlantBatch

__all__ = ["Propagator", "expm_batch", "shared_propagator"]

_MAX_RESET_CHAIN = 4  # a reset may move the state into a third piece (e.g. stop then stuck)


# Scaling to a 1-norm of at most 4 and a degree-30 Taylor sum: truncation below 4^31/31! ≈ 6e-16.
# A larger norm than the usual 1/2 saves two squarings, which dominate the rounding error on the
# stiff locked pieces (compared with a long-double evaluation of the same exponential, the larger
# norm gives the smaller error).
_TAYLOR_NORM = 4.0
_TAYLOR_DEGREE = 30


def expm_batch(M: np.ndarray) -> np.ndarray:
    """Matrix exponentials of a stack (k, m, m), each computed independently of the others.

    Scaling and squaring with a Taylor polynomial: each matrix is scaled by its own power of two
    so that its 1-norm is at most 4, the degree-30 Taylor sum (Horner) is then exact to
    rounding, and the result is squared back. Used for the per-run durations of the on-arrival
    actuator, where ``scipy.linalg.expm`` on a stack (per-matrix norm estimates and Padé
    selection in Python) dominated the run time. Agrees with scipy to 1e-11 of the largest
    entry (tested).
    """
    M = np.asarray(M, dtype=float)
    norm = np.abs(M).sum(axis=-2).max(axis=-1)  # 1-norm of each matrix
    squarings = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / _TAYLOR_NORM)))
    squarings = squarings.astype(int)
    A = M / np.ldexp(1.0, squarings)[:, None, None]
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    # np.matmul on a stack calls BLAS once per matrix with the same (m, m, m) sizes, so each
    # product's bits do not depend on the other matrices in the stack (tested: on-arrival runs
    # alone and in a batch).
    E = eye + A / _TAYLOR_DEGREE
    for j in range(_TAYLOR_DEGREE - 1, 0, -1):
        E = eye + np.matmul(A, E) / j
    for i in range(int(squarings.max(initial=0))):
        more = squarings > i
        E = np.where(more[:, None, None], np.matmul(E, E), E)
    return E


class Propagator:
    """Exact sub-stepped propagation of ``plant`` with piecewise-constant input.

    Parameters
    ----------
    plant : Plant or PlantBatch
        Any PWA plant (``n_u`` inputs), or a :class:`~ncsverify.plant.batch.PlantBatch` of R
        plants with per-run parameters (then ``advance`` takes exactly those R runs).
    substep_s : float
        Longest sub-step in seconds; the piece is checked (and resets applied) after each.
    locate_events : bool
        Bisect the switching time inside a sub-step (reference accuracy, slower).
    event_tol_s : float
        Bisection tolerance on the switching time, seconds.
    max_events_per_substep : int
        Zeno guard for ``locate_events``.
    cache_size : int
        Number of distinct sub-step lengths whose per-piece propagators are cached.

    Whole sub-steps of the plain mode for a drivetrain (or a batch of them) take the compiled
    kernel (:mod:`ncsverify.plant._drivetrain_numba`, the same operations per run, the same
    bits, tested) when :mod:`ncsverify._kernels` says so; other plants and ``locate_events``
    always use the batched numpy loop below (the reference).
    """

    def __init__(
        self,
        plant: Plant | PlantBatch,
        *,
        substep_s: float = 1e-4,
        locate_events: bool = False,
        event_tol_s: float = 1e-11,
        max_events_per_substep: int = 8,
        cache_size: int = 64,
    ) -> None:
        self.plant = plant
        # One input keeps the scalar arrays (u (R,), Bd (…, n)); m > 1 inputs give u (R, m)
        # and Bd (…, n, m) (docs/method.md §6.1.2).
        self._m = int(plant.n_u)
        # A PlantBatch carries per-run pieces (R, P, ...); every internal call then also passes
        # the run indices (rows) so matrices and region boundaries are each run's own.
        self._batch = plant if isinstance(plant, PlantBatch) else None
        self._batched = self._batch is not None
        self.substep_s = check_positive("substep_s", substep_s)
        self.locate_events = bool(locate_events)
        self.event_tol_s = check_positive("event_tol_s", event_tol_s)
        self.max_events_per_substep = check_int(
            "max_events_per_substep", max_events_per_substep, minimum=1
        )
        self.cache_size = check_int("cache_size", cache_size, minimum=1)
        self._n = plant.n_x
        # (P, n+2, n+2) augmented generators of docs/method.md §3.
        self._M = (
            self._batch.generators
            if self._batch is not None
            else np.stack([augmented_matrix(p.A, p.B, p.f) for p in plant.pieces])
        )
        self._cache: OrderedDict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._maps(self.substep_s)
        self._fast = None if self.locate_events else self._fast_setup()

    def _fast_setup(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Kernel tables of the compiled sub-stepping, or None where it does not apply (the
        plant declares no kernel regions: :meth:`~ncsverify.plant.base.Plant.kernel_regions`)."""
        regions = self.plant.kernel_regions()
        if regions is None:
            return None
        Ad, Bd, fd = self._maps(self.substep_s)
        if not self._batched:
            Ad, Bd, fd, regions = Ad[None], Bd[None], fd[None], regions[None]
        return Ad, Bd, fd, regions

    # ---------------------------------------------------------------------------------------
    def _maps(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad, Bd, fd) of every piece ((P, ...) or (R, P, ...)) for sub-step ``h``, cached."""
        key = float(h)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        n, m = self._n, self._m
        E = scipy.linalg.expm(self._M * key)
        Bd = E[..., :n, n] if m == 1 else E[..., :n, n : n + m]
        maps = (E[..., :n, :n].copy(), Bd.copy(), E[..., :n, n + m].copy())
        self._cache[key] = maps
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return maps

    def _select(self, table: np.ndarray, piece: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return table[rows, piece] if self._batched else table[piece]

    def _piece_of(self, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        if self._batch is not None:
            return self._batch.piece_of(x, rows)
        return self.plant.piece_of(x)

    def _flow(
        self, x: np.ndarray, u: np.ndarray, piece: np.ndarray, tau: np.ndarray, rows: np.ndarray
    ) -> np.ndarray:
        """Exact flow of each run's piece for its own duration ``tau`` (k,), batched.

        Full sub-steps use the precomputed maps; any other duration gets its own exponential
        (:func:`expm_batch`). The choice depends only on the run's own duration, so a run's
        result is the same bits whatever else is in the batch.
        """
        if x.shape[0] == 0:
            return x.copy()
        full = tau == self.substep_s
        out = np.empty_like(x)
        if full.any():
            maps = self._maps(self.substep_s)
            Ad, Bd, fd = (self._select(m, piece[full], rows[full]) for m in maps)
            if self._m == 1:
                out[full] = matvec_in_order(Ad, x[full]) + Bd * u[full, None] + fd
            else:
                out[full] = matvec_in_order(Ad, x[full]) + matvec_in_order(Bd, u[full]) + fd
        other = ~full
        if other.any():
            n, m = self._n, self._m
            M = self._select(self._M, piece[other], rows[other])
            E = expm_batch(M * tau[other, None, None])
            if m == 1:
                forced = E[:, :n, n] * u[other, None]
            else:
                forced = matvec_in_order(E[:, :n, n : n + m], u[other])
            out[other] = matvec_in_order(E[:, :n, :n], x[other]) + forced + E[:, :n, n + m]
        return out

    def _settle(
        self, x: np.ndarray, piece_old: np.ndarray, piece_new: np.ndarray, rows: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Apply resets where the piece changed and re-evaluate until the piece is stable."""
        for _ in range(_MAX_RESET_CHAIN):
            changed = piece_new != piece_old
            if not changed.any():
                break
            x[changed] = self.plant.reset(x[changed], piece_old[changed], piece_new[changed])
            recheck = self._piece_of(x[changed], rows[changed])
            piece_old = piece_new.copy()
            piece_new = piece_new.copy()
            piece_new[changed] = recheck
        return x, piece_new

    def _substep(
        self, x: np.ndarray, u: np.ndarray, piece: np.ndarray, tau: np.ndarray, rows: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if not self.locate_events:
            x_new = self._flow(x, u, piece, tau, rows)
            return self._settle(x_new, piece, self._piece_of(x_new, rows), rows)
        x = x.copy()
        piece = piece.copy()
        start = piece.copy()
        rem = tau.astype(float).copy()
        todo = np.flatnonzero(rem > 0)
        for _ in range(self.max_events_per_substep):
            if todo.size == 0:
                return x, piece
            xs, us, ps, rs, ws = x[todo], u[todo], piece[todo], rem[todo], rows[todo]
            x_try = self._flow(xs, us, ps, rs, ws)
            p_try = self._piece_of(x_try, ws)
            stay = p_try == ps
            x[todo[stay]] = x_try[stay]
            piece[todo[stay]] = ps[stay]
            rem[todo[stay]] = 0.0
            cross = ~stay
            if not cross.any():
                return x, piece
            idx = todo[cross]
            xc, uc, pc, wc = xs[cross], us[cross], ps[cross], ws[cross]
            lo = np.zeros(idx.size)
            hi = rs[cross].copy()
            # Bisection on the first exit time: lo stays inside the old piece, hi outside.
            while np.max(hi - lo) > self.event_tol_s:
                mid = 0.5 * (lo + hi)
                inside = self._piece_of(self._flow(xc, uc, pc, mid, wc), wc) == pc
                lo = np.where(inside, mid, lo)
                hi = np.where(inside, hi, mid)
            x_hit = self._flow(xc, uc, pc, hi, wc)
            x_hit, p_hit = self._settle(x_hit, pc, self._piece_of(x_hit, wc), wc)
            x[idx] = x_hit
            piece[idx] = p_hit
            rem[idx] = rs[cross] - hi
            # Chattering guard: a run back in the piece it started the sub-step in (a sliding
            # mode on a boundary, e.g. the engine held at ωe_closing during a launch) finishes
            # the sub-step in the plain mode instead of bisecting every switch.
            chatter = p_hit == start[idx]
            todo = idx[(rem[idx] > 0) & ~chatter]
            late = idx[(rem[idx] > 0) & chatter]
            if late.size:
                wl = rows[late]
                x_new = self._flow(x[late], u[late], piece[late], rem[late], wl)
                x_new, p_new = self._settle(x_new, piece[late], self._piece_of(x_new, wl), wl)
                x[late] = x_new
                piece[late] = p_new
        if todo.size:  # Zeno guard: finish this sub-step without locating further switches.
            wt = rows[todo]
            x_new = self._flow(x[todo], u[todo], piece[todo], rem[todo], wt)
            x_new, p_new = self._settle(x_new, piece[todo], self._piece_of(x_new, wt), wt)
            x[todo] = x_new
            piece[todo] = p_new
        return x, piece

    def kernel_maps(
        self, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, bool, int] | None:
        """The compiled closed loop's view (``ncsverify.sim._loop_numba``) of :meth:`advance`
        over ``dt_s`` for every run, or ``None`` where it would not reproduce it: event
        location, a duration that is not a whole number of sub-steps (its remainder needs
        :func:`expm_batch`), or a plant of several pieces without kernel regions.

        Returns ``(Ad, Bd, fd, regions, batched, single, n_sub)``: the sub-step maps
        (T, pieces, ...) and region rows (T, ·) (T = 1, or R for a
        :class:`~ncsverify.plant.batch.PlantBatch`: ``batched``, run ``i`` uses table ``i``),
        whether the plant has one piece (no region test), and the sub-steps per ``dt_s``.
        """
        if self.locate_events or self._m != 1:
            return None
        h = self.substep_s
        dt = np.array([float(dt_s)])
        # advance's split of a duration into whole sub-steps and a remainder.
        n_full = np.floor(dt / h + 1e-9).astype(int)
        rest = np.maximum(dt - n_full * h, 0.0)
        rest[rest < 1e-12 * h] = 0.0
        if n_full[0] < 1 or rest[0] > 0:
            return None
        if self._fast is not None:
            Ad, Bd, fd, regions = self._fast
            return Ad, Bd, fd, regions, self._batched, False, int(n_full[0])
        if len(self.plant.pieces) != 1:
            return None
        Ad, Bd, fd = self._maps(h)
        if not self._batched:
            Ad, Bd, fd = Ad[None], Bd[None], fd[None]
        return Ad, Bd, fd, np.zeros((len(Ad), 1)), self._batched, True, int(n_full[0])

    # ---------------------------------------------------------------------------------------
    def advance(
        self,
        x: np.ndarray,
        u: np.ndarray,
        dt_s: float | np.ndarray,
        piece: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance R runs by ``dt_s`` with ``u`` held constant.

        Parameters
        ----------
        x : (R, n) array
            States at the start.
        u : (R,) array, or (R, m) for a plant with m > 1 inputs
            Input, constant over the interval.
        dt_s : float or (R,) array
            Duration per run in seconds, >= 0 (0 leaves that run unchanged).
        piece : (R,) int array, optional
            Current piece of each run (default ``plant.piece_of(x)``); the first sub-step uses
            it, later ones the piece found at each sub-step end.

        Returns
        -------
        x_new : (R, n) array
        piece_new : (R,) int array
            ``plant.piece_of(x_new)`` after any resets.
        """
        x = np.array(x, dtype=float, copy=True)
        if x.ndim != 2 or x.shape[1] != self._n:
            raise ConfigError(f"x must have shape (R, {self._n}), got {x.shape}")
        R = x.shape[0]
        if self._batch is not None and R != self._batch.n_runs:
            raise ConfigError(f"x must hold the batch's {self._batch.n_runs} runs, got {R}")
        rows = np.arange(R)
        u = np.broadcast_to(np.asarray(u, dtype=float), (R, *input_shape(self._m))).copy()
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (R,)).copy()
        if not (np.all(np.isfinite(dt)) and np.all(dt >= 0)):
            raise ConfigError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        if piece is None:
            piece = self._piece_of(x, rows)
        piece = np.broadcast_to(np.asarray(piece, dtype=int), (R,)).copy()
        if np.any((piece < 0) | (piece >= len(self.plant.pieces))):
            raise ConfigError(f"piece must index plant.pieces (0..{len(self.plant.pieces) - 1})")
        h = self.substep_s
        # Whole sub-steps (a relative 1e-9 slack absorbs dt/h rounding: 5e-3/1e-4 -> 50) and
        # one exact remainder; a remainder below 1e-12 h is below the state's rounding.
        n_full = np.floor(dt / h + 1e-9).astype(int)
        rest = np.maximum(dt - n_full * h, 0.0)
        rest[rest < 1e-12 * h] = 0.0
        if self._fast is not None and n_full.max(initial=0) > 0 and _kernels.use_numba():
            Ad, Bd, fd, regions = self._fast
            row = rows if self._batched else np.zeros(R, dtype=np.int64)
            piece = piece.astype(np.int64)
            kernel = _kernels.load("ncsverify.plant._drivetrain_numba").substeps
            kernel(x, u, piece, n_full, Ad, Bd, fd, row, regions, row)
            n_full = np.zeros_like(n_full)
        full_tau = np.full(R, h)
        for k in range(int(n_full.max(initial=0))):
            active = n_full > k
            if active.all():
                x, piece = self._substep(x, u, piece, full_tau, rows)
            else:
                x[active], piece[active] = self._substep(
                    x[active], u[active], piece[active], full_tau[active], rows[active]
                )
        tail = rest > 0
        if tail.any():
            x[tail], piece[tail] = self._substep(
                x[tail], u[tail], piece[tail], rest[tail], rows[tail]
            )
        return x, piece


#: Propagators built by :func:`shared_propagator`, by sub-step and the plants' identities, with
#: the plants themselves (held, so an identity is not reused while its entry lives).
_SHARED: OrderedDict[tuple, tuple[tuple[Plant, ...], Propagator]] = OrderedDict()
_SHARED_ENTRIES = 16


def shared_propagator(plants: Sequence[Plant], *, substep_s: float) -> Propagator:
    """A plain-mode :class:`Propagator` for runs with these plants (one object for every run,
    or one per run), the same object again while the same plant objects come with the same
    sub-step.

    Building one computes every piece's sub-step map (``expm``), which at a few runs costs more
    than simulating them; the runner builds each distinct plant once per process
    (:func:`ncsverify.runner.build.build_plant`), so later groups with the same plants (chunks
    of a campaign, a search's generations, the reachability check of I10) reuse the maps. A
    Propagator holds no state of a simulation, only maps derived from the plants, so reusing
    one changes no result."""
    first = plants[0]
    same = all(p is first for p in plants)
    key = (float(substep_s), id(first)) if same else (float(substep_s), *map(id, plants))
    hit = _SHARED.get(key)
    if hit is not None:
        _SHARED.move_to_end(key)
        return hit[1]
    propagator = Propagator(first if same else PlantBatch(list(plants)), substep_s=substep_s)
    _SHARED[key] = (tuple(plants), propagator)
    if len(_SHARED) > _SHARED_ENTRIES:
        _SHARED.popitem(last=False)
    return propagator
