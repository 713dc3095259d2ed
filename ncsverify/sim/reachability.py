"""Can the plant reach each reference segment at its input bounds? (I10, docs/method.md §8)

A reference segment can only be tracked, and λ*_k only driven to zero on it, if the plant can get
to its reference at all. For every segment of a run, from the state the run is in at the
segment's first sample, the plant is driven open loop at the input bound towards the reference
(``u_max`` when the reference is above the output, ``u_min`` when below) and simulated with its
own exact propagator (docs/method.md §3), never with the controller. The first sampling instant at
which the output reaches the reference is the time that segment needs; ``inf`` if it does not
within ``horizon_s``.

**Decision, the bound input.** The input moves from the last computed control to the bound at
the rate bound (5) and then stays there, with no network delay. This is the fastest a controller
within (30) and (5) can move the output of a plant whose output grows with its input, and it
ignores the state bounds (31)–(32) and the delay, so it errs on the side of "reachable": a segment
reported unreachable is out of the actuator's authority whatever the controller does (the paper's
tip-in-out: with 0 ≤ u (30) the car coasts from 30 to only ≈ 15 km/h in the 5 s at 10 km/h), and
failing to track a reachable one is the controller's. On a plant with a lightly damped mode a
different input history could reach a level slightly earlier (an overshoot); the drivetrain's
shuffle mode is damped, and the reading is the paper's own ("limited by the actuator authority").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ncsverify.plant.base import Plant
from ncsverify.plant.propagate import shared_propagator
from ncsverify.sim.references import segment_bounds

__all__ = ["segment_reach_times"]

# Samples propagated between two checks of the outputs (the output is a per-plant call).
_CHUNK_STEPS = 200
# An output within this relative distance of its reference has already reached it.
_AT_REFERENCE = 1e-9


def segment_reach_times(
    plants: Sequence[Plant],
    X: np.ndarray,
    reference: np.ndarray,
    u_before: np.ndarray,
    *,
    Ts_s: float,
    u_min: float,
    u_max: float,
    du_max: float,
    substep_s: float,
    min_segment_steps: int,
    horizon_s: float,
) -> np.ndarray:
    """Time each reference segment needs at the input bounds, stamped at its first sample.

    Parameters
    ----------
    plants : sequence of R plants
        The simulated plant of each run (its own parameters, not the controller's model).
    X : (R, K+1, n)
        States at t_0..t_K; ``X[r, k]`` is the start state of a segment beginning at sample k.
    reference : (R, K)
        Sampled reference.
    u_before : (R, K)
        The control computed at the sample before each sample (``u0`` at k = 0): where the rate
        bound (5) starts from.
    Ts_s, u_min, u_max, du_max
        Sampling period and the input box (30) and rate bound per sample (5).
    substep_s : float
        The propagator's sub-step (the run's own).
    min_segment_steps : int
        Shorter segments are not evaluated.
    horizon_s : float
        How long past a segment's start to look for the reference.

    Returns
    -------
    (R, K) float
        At the first sample of each evaluated segment, the seconds the plant needs to reach the
        reference (0 if it is there already, ``inf`` if not within ``horizon_s``); NaN elsewhere.
    """
    reference = np.asarray(reference, dtype=float)
    R, K = reference.shape
    start, end = segment_bounds(reference)
    first = start == np.arange(K)
    rows, ks = np.nonzero(first & (end - start + 1 >= max(1, min_segment_steps)))
    out = np.full((R, K), np.nan)
    if rows.size == 0:
        return out
    items = [plants[r] for r in rows.tolist()]
    x = np.array(X[rows, ks], dtype=float)
    target = reference[rows, ks]
    u = np.asarray(u_before, dtype=float)[rows, ks]
    # A segment's time is a function of its plant, start state, reference and input alone (each
    # row is propagated on its own, whatever the batch): equal segments (every run of a campaign
    # starting at rest, within a group and across the groups a process simulates) are computed
    # once and remembered.
    setting = (Ts_s, u_min, u_max, du_max, substep_s, horizon_s)
    keys = [(id(p), x[i].tobytes(), float(target[i]), float(u[i]), setting)
            for i, p in enumerate(items)]  # fmt: skip
    value = {key: _KNOWN[key][1] for key in keys if key in _KNOWN}
    todo: dict[tuple, int] = {}
    for i, key in enumerate(keys):
        if key not in value and key not in todo:
            todo[key] = i
    if todo:
        pick = list(todo.values())
        need = _need([items[i] for i in pick], x[pick], target[pick], u[pick], Ts_s=Ts_s,
                     u_min=u_min, u_max=u_max, du_max=du_max, substep_s=substep_s,
                     horizon_s=horizon_s)  # fmt: skip
        for j, (key, i) in enumerate(todo.items()):
            value[key] = float(need[j])
            if len(_KNOWN) >= _KNOWN_MAX:
                _KNOWN.pop(next(iter(_KNOWN)))
            _KNOWN[key] = (items[i], value[key])  # the plant is held: its id stays its own
    out[rows, ks] = [value[key] for key in keys]
    return out


# Reach times already computed in this process: key -> (plant, seconds), oldest first.
_KNOWN: dict[tuple, tuple[Plant, float]] = {}
_KNOWN_MAX = 4096


def _need(
    items: Sequence[Plant], x: np.ndarray, target: np.ndarray, u: np.ndarray, *, Ts_s: float,
    u_min: float, u_max: float, du_max: float, substep_s: float, horizon_s: float,
) -> np.ndarray:
    """Seconds each start state ``x`` (Q, n) needs to reach ``target`` (Q,) at the bounds."""
    y0 = np.array([p.output(x[i : i + 1])[0] for i, p in enumerate(items)])
    gap = target - y0
    there = np.abs(gap) <= _AT_REFERENCE * (1.0 + np.abs(target))
    direction = np.where(there, 0.0, np.sign(gap))  # NaN output: sign NaN, never reached
    need = np.where(there, 0.0, np.inf)
    active = ~there & np.isfinite(direction)
    propagator = shared_propagator(items, substep_s=substep_s)
    piece = propagator.plant.piece_of(x)
    n_max = int(np.ceil(horizon_s / Ts_s - 1e-9))
    done = 0
    while active.any() and done < n_max:
        m = min(_CHUNK_STEPS, n_max - done)
        states = np.empty((m, *x.shape))
        for i in range(m):
            # The rate bound (5) towards the bound, then the bound (30).
            up, down = np.minimum(u + du_max, u_max), np.maximum(u - du_max, u_min)
            u = np.where(direction > 0, up, down)
            x, piece = propagator.advance(x, u, np.where(active, Ts_s, 0.0), piece)
            states[i] = x
        for i in np.flatnonzero(active).tolist():
            y = items[i].output(states[:, i])
            hit = np.flatnonzero((y - target[i]) * direction[i] >= 0)
            if hit.size:
                need[i] = (done + hit[0] + 1) * Ts_s
                active[i] = False
        done += m
    return need
