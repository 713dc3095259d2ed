"""Message timing of the loop of Fig. 1 (docs/method.md §4), precomputed from the sampled delays.

Which measurement the controller uses and which control the actuator applies depend only on the
delays, never on the signal values, so the whole index bookkeeping is computed once per chunk of
runs, vectorised over the run axis, before the plant is simulated.

Conventions (all arrays have a leading run axis R):

* message ``j`` of a channel is sent at ``t_j = j Ts`` and arrives at ``t_j + tau_j``; ``tau_j =
  inf`` is a lost message, never delivered;
* a message arriving exactly at ``t_k`` counts as received at ``t_k``, so the paper's
  ``a_k = ceil(tau/Ts)`` (Section 2) is the number of samples a message is late;
* the controller and a ``sampled`` actuator act at the sampling instants and always use the newest
  message received so far; an older message arriving later is discarded (docs/method.md §4);
* index ``-1`` is the pre-start message: before the first delivery the controller knows the initial
  state and the actuator holds the initial input (the loop was at rest before ``t = 0``).
"""

from __future__ import annotations

import numpy as np

from ncsverify._validation import check_positive

# Arrival times are j*Ts + tau in floating point; a delay of exactly m*Ts must count as m samples.
_EPS_SAMPLES = 1e-9


def arrival_sample(tau_s: np.ndarray, Ts: float) -> np.ndarray:
    """First sampling index at which each message is available (``ceil``), ``-1`` if lost.

    Parameters
    ----------
    tau_s : (R, K) float
        Delay of message ``j`` (sent at ``j Ts``) in seconds; ``inf`` marks a lost message.
    Ts : float
        Sampling period in seconds.

    Returns
    -------
    (R, K) int64
        ``s_j = j + ceil(tau_j / Ts)`` (with a tolerance for exact multiples), or ``-1`` if lost.
    """
    check_positive("Ts", Ts)
    tau = np.asarray(tau_s, dtype=float)
    if np.any(tau < 0) or np.any(np.isnan(tau)):
        raise ValueError("tau_s must be >= 0 (inf for a lost message), got negative or NaN values")
    lost = ~np.isfinite(tau)
    late = np.ceil(np.where(lost, 0.0, tau) / Ts - _EPS_SAMPLES)
    j = np.arange(tau.shape[1])
    return np.where(lost, -1, j + np.maximum(late, 0).astype(np.int64))


def newest_index(available_at: np.ndarray, n_steps: int) -> np.ndarray:
    """Index of the newest message received by each sampling instant.

    Parameters
    ----------
    available_at : (R, K) int
        Output of :func:`arrival_sample`.
    n_steps : int
        Number of sampling instants ``k = 0 .. n_steps - 1``.

    Returns
    -------
    (R, n_steps) int64
        ``max{j : available_at[j] <= k}``, or ``-1`` (the pre-start message) if none yet.
    """
    R = available_at.shape[0]
    # First instant each message counts (n_steps: lost, or after the last instant).
    first = np.where((available_at >= 0) & (available_at < n_steps), available_at, n_steps)
    # c_j = min over j' >= j of first_j': the first instant some message of index >= j is
    # received. It does not decrease with j, and the newest index at k is >= j iff c_j <= k,
    # so the newest index is #{j : c_j <= k} - 1 (several messages available at the same
    # instant: the newest wins).
    c = np.minimum.accumulate(first[:, ::-1], axis=1)[:, ::-1]
    flat = (np.arange(R)[:, None] * (n_steps + 1) + c).ravel()
    counts = np.bincount(flat, minlength=R * (n_steps + 1)).reshape(R, n_steps + 1)
    return np.cumsum(counts[:, :n_steps], axis=1, dtype=np.int64) - 1


def intra_sample_switches(
    tau_s: np.ndarray, Ts: float, n_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Input switches inside each sampling interval for the ``on-arrival`` actuator.

    An ``on-arrival`` actuator applies a control the instant it arrives, if it is newer than the
    one it holds (docs/method.md §4). At ``t_k`` it holds the same control as a ``sampled``
    actuator; messages arriving strictly inside ``(t_k, t_{k+1})`` then switch the input.

    Returns
    -------
    offsets_s : (R, n_steps, S) float
        Start of each input segment inside interval ``k`` in seconds from ``t_k``; the first is
        0 and unused slots are ``Ts`` (zero-length segments).
    index : (R, n_steps, S) int64
        Control index applied on each segment (``-1`` = pre-start input).
    """
    tau = np.asarray(tau_s, dtype=float)
    R, K = tau.shape
    start = newest_index(arrival_sample(tau, Ts), n_steps)
    finite = np.isfinite(tau)
    arrival = np.arange(K) * Ts + np.where(finite, tau, 0.0)
    interval = np.where(finite, np.floor(arrival / Ts + _EPS_SAMPLES), np.inf)
    offset = np.where(finite, arrival - np.where(finite, interval, 0.0) * Ts, np.inf)
    inside = finite & (offset > _EPS_SAMPLES * Ts) & (interval < n_steps)
    # The most messages that arrive strictly inside one interval in any run fixes S.
    counts = np.zeros((R, n_steps), dtype=np.int64)
    rows, cols = np.nonzero(inside)
    ks = interval[rows, cols].astype(np.int64)
    np.add.at(counts, (rows, ks), 1)
    n_slots = 1 + (int(counts.max()) if counts.size else 0)
    offsets = np.full((R, n_steps, n_slots), Ts)
    index = np.repeat(start[:, :, None], n_slots, axis=2)
    offsets[:, :, 0] = 0.0
    if rows.size:
        # Order the arrivals of each (run, interval) by time; slot 1.. in that order.
        order = np.lexsort((offset[rows, cols], ks, rows))
        rows, cols, ks = rows[order], cols[order], ks[order]
        group_start = np.r_[0, np.flatnonzero((np.diff(rows) != 0) | (np.diff(ks) != 0)) + 1]
        rank = np.arange(rows.size) - np.repeat(group_start, np.diff(np.r_[group_start, rows.size]))
        # Arrivals within the tolerance of the previous one in the same interval are the same
        # instant (j Ts + tau rounds differently per message): snap them to it, so the older of
        # two simultaneous messages gets a zero-length segment and is never applied.
        off = offset[rows, cols]
        tie = np.r_[False, np.diff(off) <= _EPS_SAMPLES * Ts] & (rank > 0)
        off = off[np.maximum.accumulate(np.where(tie, 0, np.arange(off.size)))]
        offsets[rows, ks, 1 + rank] = off
        index[rows, ks, 1 + rank] = cols
        # Newest wins: an older message arriving later is discarded.
        index = np.maximum.accumulate(index, axis=2)
    return offsets, index
