"""The compiled closed loop (numba): :func:`ncsverify.sim.engine.simulate_loop` and
:func:`ncsverify.sim.verification.add_verification` for one run at a time, every step.

The engine's numpy loop runs over samples and pays its Python (~40 numpy calls, three frozen
records) once per sample, whatever the batch: at R = 1 that is ~0.3 ms per sample around a few
microseconds of arithmetic. :func:`run_loop` does the common case as one call per batch: per run
and sample, the controller node (newest measurement, the nominal model's piece and the open-mode
reading of docs/method.md §6.5, the box (11) over the history the controller holds, the support
of W (12)), Problem 2 (the ramp (18), its data as ``build_problem2`` packs it, the exact solve of
:mod:`ncsverify.control._problem2_numba`) and the plant's sub-steps (the drivetrain's regions and
resets (28)–(29), or a single affine piece), writing into the trace's preallocated arrays.
:func:`verify` derives the verifier's box (11) from the true history and the one-step
prediction error (I4, I8) from the recorded loop, as a separate pass (docs/develop.md rule 12).

**Bit identity.** The pieces are the compiled kernels the numpy path calls (same functions, per
run), and what the numpy path does with numpy calls is done here in the order numpy does it.
The one order that is not left to right is ``np.einsum``'s for a reduction of fewer than eight
terms (``A_d x̂`` and the rows of ``P (x̂ − x_ss)``, ``Q_x (x̂ − x_ss)``): numpy's baseline SIMD
loop keeps two partial sums, of the even and of the odd terms, and adds them at the end
(:func:`dot_einsum_order`). That order belongs to the numpy build, so the engine checks it on
the running numpy before it takes this path (:func:`einsum_order_holds`) and keeps the numpy
loop otherwise. Each run is computed alone: its bits do not depend on the batch.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ncsverify._disturbance_numba import pair_center, pair_valid, support_pm_run
from ncsverify.control._problem2_numba import scratch, solve_run
from ncsverify.plant._drivetrain_numba import _piece, substeps_run

__all__ = ["dot_einsum_order", "einsum_order_holds", "run_loop", "verify"]


@njit(cache=True, nogil=True, error_model="numpy")
def dot_einsum_order(a, b):
    """``Σ_j a[j] b[j]`` (fewer than 8 terms) summed as ``np.einsum`` sums it on this numpy:
    two lanes of partial sums (even and odd terms) from zero, added at the end."""
    n = a.shape[0]
    even = 0.0 + a[0] * b[0]
    odd = 0.0
    if n > 1:
        odd = 0.0 + a[1] * b[1]
    for j in range(2, n):
        if j % 2 == 0:
            even = even + a[j] * b[j]
        else:
            odd = odd + a[j] * b[j]
    return 0.0 + (even + odd)


@njit(cache=True, nogil=True, error_model="numpy")
def _dot_rows(a, x):
    """(m, n), (m, n) -> (m,) :func:`dot_einsum_order` of each row pair (the self-check)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = dot_einsum_order(a[i], x[i])
    return out


_ORDER_HOLDS: dict[int, bool] = {}


def einsum_order_holds(n: int) -> bool:
    """Whether :func:`dot_einsum_order` gives ``np.einsum``'s bits for ``n``-term products on
    this numpy build (``"rij,rj->ri"`` and ``"rn,qn->rq"``, the two forms the numpy path uses),
    on random data over a wide range of magnitudes; cached per ``n``."""
    held = _ORDER_HOLDS.get(n)
    if held is None:
        held = False
        if 1 <= n < 8:
            rng = np.random.default_rng(n)
            m = 64
            scale = 10.0 ** rng.integers(-12, 12, (2, m, n, n))
            A = rng.standard_normal((m, n, n)) * scale[0]
            x = rng.standard_normal((m, n)) * scale[1, :, 0]
            ok_a = np.array_equal(
                np.einsum("rij,rj->ri", A, x),
                _dot_rows(A.reshape(m * n, n), np.repeat(x, n, axis=0)).reshape(m, n),
            )
            P = A[0]
            ok_p = np.array_equal(
                np.einsum("rn,qn->rq", x, P),
                _dot_rows(np.tile(P, (m, 1)), np.repeat(x, n, axis=0)).reshape(m, n),
            )
            held = bool(ok_a and ok_p)
        _ORDER_HOLDS[n] = held
    return held


@njit(cache=True, nogil=True, error_model="numpy")
def _abs_max_rows(d, M):
    """``max_j |Σ_q M[j, q] d[q]|`` as ``np.abs(np.einsum("rn,qn->rq", d, M)).max(1)``
    gives it for one run (NaN if any row is NaN, as ``ndarray.max``)."""
    m = abs(dot_einsum_order(M[0], d))
    nan = np.isnan(m)
    for j in range(1, M.shape[0]):
        v = abs(dot_einsum_order(M[j], d))
        if v > m:
            m = v
        if np.isnan(v):
            nan = True
    return np.nan if nan else m


@njit(cache=True, nogil=True, error_model="numpy")
def _model_piece(x, regions, single):
    """The nominal model's piece of ``x``: the drivetrain regions (28), or 0 for one piece."""
    if single:
        return 0
    return _piece(x, regions)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _box(X, U, k, a, b, w, arrival, check_known, imp, g, f_cum, rad_cum, mdl, n_models, lo, hi,
         ckey, clo, chi):  # fmt: skip
    """The box (11) at step ``k`` of one run: :func:`ncsverify._disturbance_numba.feedback_box_run`
    on the window of history slots ``max(0, k − a − b) .. k`` of ``X`` (K+2, n), ``U`` (K+1),
    with the same value for every pair, each pair's computed once per run.

    Slot ``h`` holds ``x_{h−1}`` and ``u_{h−1}``; pair ``(a', b')`` uses the state of slot
    ``h = k + 1 − a' − b'`` and the controls of slots ``h .. h + b' − 1``, so its box
    ``center ± radius`` is a function of ``(b', h)`` and the model (``mdl`` of ``n_models``)
    only: it is kept in ``ckey`` (b, a+1) (``h · n_models + mdl``, ``-1`` at the start of a
    run), ``clo``, ``chi`` (b, a+1, n) and reused at the later steps that need it (the pair
    ``(a' + 1, b')`` of the next step). ``check_known``: the state of slot ``h ≥ 1`` counts
    only if its message arrived by ``k`` (``arrival`` (K,), the controller's history; else every
    slot counts, the verifier's true history); a pair not counted now is not kept. The hull
    starts at 0 and takes strict minima and maxima, so its bits do not depend on the order of
    the pairs.
    """
    n = X.shape[1]
    for q in range(n):
        lo[q] = 0.0
        hi[q] = 0.0
    for bp in range(1, b + 1):
        for ap in range(a + 1):
            h = k + 1 - ap - bp
            if h < 0:
                break  # an index before the pre-start slot (its controls are before it too)
            if check_known and h > 0:
                arrived = arrival[h - 1]
                if not (arrived >= 0 and arrived <= k):
                    continue
            ring = h % (a + 1)
            key = h * n_models + mdl
            if ckey[bp - 1, ring] != key:
                last = h + bp - 1  # the slot of u_{k−a'−1}
                if not pair_valid(X, h, U, last, bp):
                    continue
                for q in range(n):
                    center = pair_center(X, h, U, last, bp, b, imp, g, f_cum, q)
                    rad = rad_cum[bp - 1, q] * w
                    clo[bp - 1, ring, q] = center - rad
                    chi[bp - 1, ring, q] = center + rad
                ckey[bp - 1, ring] = key
            # Selects, not branches: which box extends the hull is data-dependent (branches
            # mispredict), and ``v if v < m else m`` is the strict minimum all the same.
            for q in range(n):
                v = clo[bp - 1, ring, q]
                m = lo[q]
                lo[q] = v if v < m else m
                v = chi[bp - 1, ring, q]
                m = hi[q]
                hi[q] = v if v > m else m


@njit(cache=True, nogil=True, error_model="numpy")
def run_loop(
    X, U, meas, ctrl, sc_arrival, changed, x_tab, u_tab, steady,
    model_regions, model_single, freeze, n_model_pieces, mA, mB, mf, imp, g, f_cum, rad_cum,
    a_max, b_max, wu, P_w, P, px, qx, q_alpha, rw, lw, lb, root, root_pow, delta,
    u_min, u_max, du_max, x_min, x_max, frac, max_rounds,
    pA, pB, pf, table_row, plant_regions, region_row, plant_single, n_sub, piece0,
    lam, ramp, lam_w, cost, status, fallback, ramp_k, work, piece_hat, piece, frozen,
    wxc_lo, wxc_hi, bd_hat, x_hat, meas_index, ctrl_index, meas_of_ctrl, u_rec, u_applied,
    ud_lo, ud_hi, xd, x_ss, u_ss,
):  # fmt: skip
    """The closed loop of every run, every sample (the numpy loop of ``simulate_loop`` with
    one control held over each whole sample).

    Inputs: ``X`` (R, K+2, n) with slots 0 and 1 set to x0 (slot j+1 = x(t_j), filled here),
    ``U`` (R, K+1) with slot 0 = u0 (slot j+1 = u_j, filled here); ``meas``, ``ctrl``,
    ``sc_arrival`` (R, K) the precomputed timing (m_k, j_k, the sensor messages' arrival
    samples); ``changed`` (R, K) where the reference changes; ``x_tab``, ``u_tab`` the steady
    states of its distinct values and ``steady`` (R, K) each sample's row of them
    (``ControllerDesign.steady_index``). The controller node: the nominal model's
    ``model_regions`` (or ``model_single``), ``freeze`` (pieces read open-mode), its
    prediction models ``mA, mB, mf`` and their gains (11) (models ``0..n_model_pieces-1`` as
    is, the next as frozen), ``a_max``, ``b_max``, ``wu``, the CLF matrix ``P_w`` of the
    support of W (12). Problem 2: ``P``, ``px``, ``qx``,
    ``q_alpha`` (α3 = q V), the weights, the ramp's ``root`` = ρ^{1/M} and ``root_pow[k]`` =
    root^{k−1} (numpy's power), ``delta``, the bounds, the solver's grid ``frac`` and
    ``max_rounds``. The plant: sub-step maps ``pA, pB, pf``
    (T, pieces, ...) of table ``table_row[i]``, region rows, ``n_sub`` sub-steps per sample, the
    initial pieces. Outputs: the trace's (R, K) and (R, K, n) arrays named as in ``BatchTrace``
    (``u_rec``: its ``u``), the ones the numpy loop records by indexing as copies and the same
    subtractions, so with the same bits.
    """
    R = X.shape[0]
    K = meas.shape[1]
    n = X.shape[2]
    p = P.shape[0]
    xh = np.empty(n)
    n_models = mA.shape[0]
    ckey = np.empty((max(b_max, 1), a_max + 1), dtype=np.int64)
    clo = np.empty((max(b_max, 1), a_max + 1, n))
    chi = np.empty((max(b_max, 1), a_max + 1, n))
    dev = np.empty(n)
    xs = np.empty(n)
    y = np.empty(n)
    vec = np.empty((5, n))
    pr = np.empty(9)
    ws = np.empty(2 * p)
    L, nl, tmp = scratch(p, px.shape[0])
    for i in range(R):
        ckey[:] = -1
        u_prev = U[i, 0]
        lam_prev = 0.0
        k_next = 1
        pc = piece0[i]
        t = table_row[i]
        reg = plant_regions[region_row[i]]
        for q in range(n):
            xs[q] = X[i, 1, q]
        for k in range(K):
            # --- controller node at t_k (prediction_inputs) --------------------------------
            m = meas[i, k]
            ss = steady[i, k]
            for q in range(n):
                xh[q] = X[i, m + 1, q]
                x_hat[i, k, q] = xh[q]
            mp = _model_piece(xh, model_regions, model_single)
            fz = freeze[mp]
            if fz:
                xh[0] = 0.0  # the open-mode reading (docs/method.md §6.5)
            mdl = mp + n_model_pieces if fz else mp
            # The box (11) from the history the controller holds (received measurements).
            _box(X[i], U[i], k, a_max, b_max, wu, sc_arrival[i], True, imp[mdl], g[mdl],
                 f_cum[mdl], rad_cum[mdl], mdl, n_models, wxc_lo[i, k], wxc_hi[i, k], ckey, clo,
                 chi)  # fmt: skip
            support_pm_run(P_w, mB[mdl], wu, wxc_lo[i, k], wxc_hi[i, k], ws)
            # --- Problem 2 (OneStepMpc.problem, build_problem2) -----------------------------
            if changed[i, k]:
                kk = 1
                lp = 0.0
            else:
                kk = k_next
                lp = lam_prev
            rmp = root * (lp + root_pow[kk] * delta)  # (18)
            for q in range(n):
                dev[q] = xh[q] - x_tab[ss, q]
            v_now = _abs_max_rows(dev, P)
            for a in range(n):
                x_pred = mf[mdl, a] + dot_einsum_order(mA[mdl, a], xh)
                vec[0, a] = x_pred - x_tab[ss, a]
                vec[1, a] = mB[mdl, a]
                vec[2, a] = x_pred
                vec[3, a] = x_min[a]
                vec[4, a] = x_max[a]
            pr[0] = _abs_max_rows(dev, qx)
            pr[1] = v_now
            pr[2] = q_alpha * v_now
            pr[3] = u_tab[ss]
            pr[4] = u_min
            pr[5] = u_max
            pr[6] = du_max
            pr[7] = u_prev
            pr[8] = rmp
            u, c, lm, lmw, st, fb, wk = solve_run(vec, pr, ws, P, px, rw, lw, lb, frac,
                                                  max_rounds, L, nl, tmp)  # fmt: skip
            U[i, k + 1] = u
            u_prev = u
            lam_prev = lm
            k_next = kk + 1
            lam[i, k] = lm
            ramp[i, k] = rmp
            lam_w[i, k] = lmw
            cost[i, k] = c
            status[i, k] = st
            fallback[i, k] = fb
            ramp_k[i, k] = kk
            work[i, k] = wk
            piece_hat[i, k] = mp
            frozen[i, k] = fz
            for q in range(n):
                bd_hat[i, k, q] = mB[mdl, q]
            # --- actuator and plant over [t_k, t_{k+1}) -------------------------------------
            jc = ctrl[i, k]
            ua = U[i, jc + 1]
            # The record of the step: (2) u^d = applied − computed, (7) x^d = x_{m_j} − x_j
            # (every slot up to k + 1 is filled: j_k ≤ k).
            m_of_j = meas[i, jc] if jc >= 0 else -1
            meas_index[i, k] = m
            ctrl_index[i, k] = jc
            meas_of_ctrl[i, k] = m_of_j
            u_rec[i, k] = u
            u_applied[i, k] = ua
            ud = ua - u
            ud_lo[i, k] = ud
            ud_hi[i, k] = ud
            u_ss[i, k] = u_tab[ss]
            for q in range(n):
                xd[i, k, q] = X[i, m_of_j + 1, q] - X[i, jc + 1, q]
                x_ss[i, k, q] = x_tab[ss, q]
            if plant_single:
                for _ in range(n_sub):
                    for a in range(n):
                        acc = pA[t, 0, a, 0] * xs[0]
                        for j in range(1, n):
                            acc = acc + pA[t, 0, a, j] * xs[j]
                        y[a] = acc + pB[t, 0, a] * ua + pf[t, 0, a]
                    for a in range(n):
                        xs[a] = y[a]
            else:
                pc = substeps_run(xs, ua, pc, n_sub, pA[t], pB[t], pf[t], reg)
            for q in range(n):
                X[i, k + 2, q] = xs[q]
            piece[i, k] = pc


@njit(cache=True, nogil=True, error_model="numpy")
def verify(X, u, u0, x_hat, piece_hat, frozen, n_model_pieces, mA, mB, mf, imp, g, f_cum,
           rad_cum, a_max, b_max, wu, wx_lo, wx_hi, pred_error):  # fmt: skip
    """``add_verification`` for every run and sample: the box (11) from the true history and
    the one-step prediction error, into ``wx_lo``, ``wx_hi``, ``pred_error`` (R, K, n).

    ``X`` (R, K+1, n), ``u`` (R, K), ``u0`` (R,): the recorded states, controls and pre-start
    input, read per run into the histories shifted by one (slot 0 = index −1: ``x_0`` and
    ``u0``, as the loop holds them); ``x_hat``, ``piece_hat``, ``frozen``: the record; the
    models and gains as in :func:`run_loop`.
    """
    R, K = piece_hat.shape
    n = X.shape[2]
    xh = np.empty(n)
    Xi = np.empty((K + 2, n))
    Ui = np.empty(K + 1)
    n_models = mA.shape[0]
    ckey = np.empty((max(b_max, 1), a_max + 1), dtype=np.int64)
    clo = np.empty((max(b_max, 1), a_max + 1, n))
    chi = np.empty((max(b_max, 1), a_max + 1, n))
    none = np.empty(0, dtype=np.int64)
    for i in range(R):
        for q in range(n):
            Xi[0, q] = X[i, 0, q]
        for j in range(K + 1):
            for q in range(n):
                Xi[j + 1, q] = X[i, j, q]
        Ui[0] = u0[i]
        for j in range(K):
            Ui[j + 1] = u[i, j]
        ckey[:] = -1
        for k in range(K):
            fz = frozen[i, k]
            mdl = piece_hat[i, k] + n_model_pieces if fz else piece_hat[i, k]
            _box(Xi, Ui, k, a_max, b_max, wu, none, False, imp[mdl], g[mdl], f_cum[mdl],
                 rad_cum[mdl], mdl, n_models, wx_lo[i, k], wx_hi[i, k], ckey, clo,
                 chi)  # fmt: skip
            for q in range(n):
                xh[q] = x_hat[i, k, q]
            if fz:
                xh[0] = 0.0
            uk = Ui[k + 1]
            for a in range(n):
                pred = (dot_einsum_order(mA[mdl, a], xh) + mB[mdl, a] * uk) + mf[mdl, a]
                pred_error[i, k, a] = Xi[k + 2, a] - pred
