"""Reusable hypothesis strategies and fixtures for testing ncsverify and code built on it.

Public module: users can draw the same random delay patterns, input sequences and Problem 2
instances the project's own tests use, and check their own extensions with the conformance
checkers (``check_plant``, ``check_delay_process``, ...: :mod:`ncsverify.conformance`).
Each contributor adds strategies here with targeted edits.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import strategies as st

from ncsverify.conformance import (
    check_controller,
    check_delay_process,
    check_invariant,
    check_plant,
)
from ncsverify.control.base import StepInput
from ncsverify.control.problem2 import Problem2Data, Problem2Weights, build_problem2

__all__ = [
    "bad_campaign_mutations",
    "campaign_runs",
    "campaign_specs",
    "can_message_sets",
    "check_controller",
    "check_delay_process",
    "check_invariant",
    "check_plant",
    "check_run",
    "dc_servo_discrete",
    "delay_sequences",
    "distributions",
    "drivetrain_params",
    "drivetrain_states",
    "finite_states",
    "loop_delays",
    "message_delays",
    "problem2_data",
    "problem2_instances",
    "rate_bounded_inputs",
]


# --- delays and inputs (disturbance model, docs/method.md §4–§5) ----------------------------------


def message_delays(n_messages: int, max_delay: int) -> st.SearchStrategy[list[int]]:
    """Per-message delays in whole samples, each in ``{0..max_delay}``.

    Message ``i`` (sent at ``t_i``) arrives at ``t_{i + d_i}``; combined with "newest received
    wins" this yields any realised ``a_k``/``b_k`` sequence with ``a_k ≤ max_delay``.
    """
    return st.lists(
        st.integers(min_value=0, max_value=max_delay), min_size=n_messages, max_size=n_messages
    )


@st.composite
def rate_bounded_inputs(draw, n_steps: int, u_min: float, u_max: float, du_max: float):
    """A control sequence ``u_0..u_{N−1}`` inside ``[u_min, u_max]`` with ``|Δu| ≤ du_max`` (5).

    Steps are drawn as fractions of ``du_max`` including the extremes ±1 (the worst cases for (6)).
    """
    u0 = draw(st.floats(min_value=u_min, max_value=u_max, allow_nan=False))
    fracs = draw(
        st.lists(
            st.one_of(st.sampled_from([-1.0, 1.0, 0.0]), st.floats(min_value=-1.0, max_value=1.0)),
            min_size=n_steps - 1,
            max_size=n_steps - 1,
        )
    )
    u = [u0]
    for f in fracs:
        u.append(min(u_max, max(u_min, u[-1] + f * du_max)))
    return np.array(u)


def dc_servo_discrete(ts_s: float = 0.005):
    """The DC servo ``1000 / (s (s + 1))`` (states: position, velocity) sampled by exact ZOH.

    Built with :func:`scipy.signal.cont2discrete`, independent of ``ncsverify.plant``.

    Returns
    -------
    Ad : ndarray (2, 2)
    Bd : ndarray (2,)
    """
    from scipy.signal import cont2discrete

    a = np.array([[0.0, 1.0], [0.0, -1.0]])
    b = np.array([[0.0], [1000.0]])
    ad, bd, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), ts_s, method="zoh")
    return ad, bd[:, 0]


# --- Problem 2 instances (docs/method.md §6) ------------------------------------------------------


_WEIGHTS = ("P", "px", "qx", "r_weight", "lam_weight", "lam_bar_weight")
_OWN = ("u_prev", "alpha3", "ramp", "v_now")


def problem2_data(**kw: Any) -> Problem2Data:
    """:func:`~ncsverify.control.problem2.build_problem2` from one flat set of keywords (the
    weights' fields, the controller's terms ``u_prev``, ``alpha3``, ``ramp``, ``v_now`` and the
    rest as :class:`~ncsverify.control.base.StepInput` fields), as tests write instances.

    ``x_min``/``x_max`` default to ``∓inf``; the step-input fields Problem 2 does not read
    (``k``, ``meas_index``, ``reference``, ``reference_changed``) are filled in.
    """
    weights = Problem2Weights(**{name: kw.pop(name) for name in _WEIGHTS})
    own = {name: kw.pop(name) for name in _OWN if name in kw}
    r = np.atleast_2d(np.asarray(kw["x_hat"])).shape[0]
    kw.setdefault("x_min", -np.inf)
    kw.setdefault("x_max", np.inf)
    inputs = StepInput(
        k=0, meas_index=np.zeros(r, dtype=int), reference=np.full(r, np.nan),
        reference_changed=np.zeros(r, dtype=bool), **kw,
    )  # fmt: skip
    return build_problem2(weights, inputs, **own)


@st.composite
def problem2_instances(draw, *, n_runs: int = 1, max_n: int = 4):
    """Random raw Problem 2 inputs: keyword arguments of :func:`problem2_data`.

    Structural choices (sizes, which state bounds and ramp are active, degenerate pieces such as
    zero weights or a zero input column) are drawn by hypothesis; the numbers come from a
    ``np.random.Generator`` seeded by hypothesis. Tight state bounds and small ramps make a good
    share of the instances infeasible (with and without the ramp). ``w_vertices`` are the
    ``2^{n+1}`` vertices of a random ``Bd·[−w, w] ⊕ box`` (12).
    """
    n = draw(st.integers(1, max_n))
    p = draw(st.integers(n, 2 * n + 2))
    nx = draw(st.integers(1, n))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale_p = draw(st.sampled_from([1.0, 10.0, 1e4]))
    r = n_runs
    P = np.vstack([np.eye(n), rng.normal(size=(p - n, n))])[rng.permutation(p)] * scale_p
    px = rng.normal(size=(nx, n)) * draw(st.sampled_from([1e-4, 0.1, 1.0]))
    qx = rng.normal(size=(nx, n)) * 0.1
    ad = rng.normal(size=(r, n, n)) / np.sqrt(n)
    bd = rng.normal(size=(r, n))
    if draw(st.booleans()):
        bd[:, rng.integers(n)] = 0.0  # an unactuated direction
    fd = rng.normal(size=(r, n)) * 0.1
    x_hat = rng.normal(size=(r, n))
    x_ss = rng.normal(size=(r, n)) * 0.5
    u_min = rng.uniform(-3.0, 0.0, size=r)
    u_max = u_min + rng.uniform(0.1, 4.0, size=r)
    du = (u_max - u_min) * rng.uniform(0.05, 1.0, size=r)
    u_prev = rng.uniform(u_min, u_max)
    u_ss = rng.uniform(u_min - 0.5, u_max + 0.5)
    x_pred0 = np.einsum("rij,rj->ri", ad, x_hat) + fd
    bounds = draw(st.sampled_from(["none", "loose", "tight"]))
    x_min = np.full((r, n), -np.inf)
    x_max = np.full((r, n), np.inf)
    if bounds != "none":
        width = 3.0 if bounds == "loose" else 0.3
        rows = rng.random(n) < 0.6
        centre = x_pred0 + bd * rng.uniform(u_min, u_max)[:, None]
        x_min[:, rows] = (centre - rng.uniform(0, width, size=(r, n)))[:, rows]
        x_max[:, rows] = (centre + rng.uniform(0, width, size=(r, n)))[:, rows]
    dev = x_hat - x_ss
    v_now = np.abs(dev @ P.T).max(axis=1)
    q = draw(st.sampled_from([0.0, 0.02, 0.3]))
    ramp_kind = draw(st.sampled_from(["inf", "large", "small", "zero"]))
    ramp = {
        "inf": np.full(r, np.inf),
        "large": np.full(r, 1e3) * scale_p,
        "small": rng.uniform(0, 0.5, size=r) * v_now,
        "zero": np.zeros(r),
    }[ramp_kind]
    w = rng.uniform(0, 0.3, size=r) * draw(st.sampled_from([0.0, 1.0]))
    lo = -rng.uniform(0, 0.2, size=(r, n))
    hi = rng.uniform(0, 0.2, size=(r, n))
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
    box = lo[:, None, :] + corners[None] * (hi - lo)[:, None, :]
    seg = np.stack([w[:, None] * bd, -w[:, None] * bd], axis=1)
    verts = (box[:, :, None, :] + seg[:, None, :, :]).reshape(r, -1, n)
    return {
        "x_hat": x_hat,
        "Ad": ad,
        "Bd": bd,
        "fd": fd,
        "x_ss": x_ss,
        "u_ss": u_ss,
        "P": P,
        "px": px,
        "qx": qx,
        "r_weight": draw(st.sampled_from([0.0, 0.25, 1.0])),
        "lam_weight": draw(st.sampled_from([0.01, 1.0])),
        "lam_bar_weight": draw(st.sampled_from([0.0, 1.0, 10.0])),
        "alpha3": q * v_now,
        "u_min": u_min,
        "u_max": u_max,
        "du_max": du,
        "u_prev": u_prev,
        "x_min": x_min,
        "x_max": x_max,
        "ramp": ramp,
        "w_vertices": verts,
    }


# --- network: delay sequences and CAN message sets (docs/method.md §4, §7) ------------------------


def delay_sequences(
    n_messages: int, tau_max_s: float, *, tau_min_s: float = 0.0, allow_loss: bool = True
) -> st.SearchStrategy[np.ndarray]:
    """Per-message delays in seconds, shape (n_messages,), inside ``[tau_min_s, tau_max_s]``.

    The support's ends are drawn often (the worst cases); ``np.inf`` (a lost message, the
    DelayProcess convention) appears when ``allow_loss``.
    """
    element = st.one_of(
        st.sampled_from([tau_min_s, tau_max_s]),
        st.floats(min_value=tau_min_s, max_value=tau_max_s, allow_nan=False),
    )
    if allow_loss:
        element = st.one_of(element, st.just(np.inf))
    return st.lists(element, min_size=n_messages, max_size=n_messages).map(
        lambda xs: np.array(xs, dtype=float)
    )


@st.composite
def loop_delays(
    draw,
    *,
    n_runs: int,
    n_steps: int,
    Ts_s: float,
    max_samples: int = 4,
    allow_loss: bool = True,
) -> np.ndarray:
    """Delays of one loop channel, shape (n_runs, n_steps) seconds, with the timing edge cases.

    Each message's delay is ``0``, an exact multiple ``m Ts`` (arrives exactly at a sampling
    instant: counts as received there, docs/method.md §4), ``(m + f) Ts`` with ``f`` in
    ``[1e-6, 1 - 1e-6]`` (arrives strictly inside an interval, clear of the timing module's
    1e-9-sample tolerance so the intended instant is unambiguous), or ``inf`` (lost) when
    ``allow_loss``; ``m`` in ``0..max_samples``. Fractions are drawn from a small set half of
    the time so that arrivals of different messages coincide (ties, out-of-order deliveries).
    """
    whole = st.integers(min_value=0, max_value=max_samples)
    frac = st.one_of(
        st.sampled_from([0.25, 0.5, 0.75]), st.floats(min_value=1e-6, max_value=1.0 - 1e-6)
    )
    element = st.one_of(
        st.just(0.0),
        whole.map(lambda m: m * Ts_s),
        st.tuples(st.integers(min_value=0, max_value=max(max_samples - 1, 0)), frac).map(
            lambda mf: (mf[0] + mf[1]) * Ts_s
        ),
    )
    if allow_loss:
        element = st.one_of(element, st.just(np.inf))
    size = n_runs * n_steps
    values = draw(st.lists(element, min_size=size, max_size=size))
    return np.array(values, dtype=float).reshape(n_runs, n_steps)


@st.composite
def can_message_sets(
    draw,
    *,
    min_size: int = 1,
    max_size: int = 6,
    bitrates_bps: tuple[float, ...] = (125_000.0, 250_000.0, 500_000.0, 1_000_000.0),
    max_utilisation: float = 0.95,
    jitter: bool = True,
    extended: bool = True,
    n_nodes: int = 3,
):
    """A :class:`~ncsverify.network.MessageSet` with its bit rate and utilisation below the cap.

    A target utilisation U is drawn in ``[0.05, max_utilisation]`` (its upper end often) and split
    over the messages by random integer weights; each period is its frame time over its share of
    U, rounded *up* to a grid step, so the utilisation is at most U (< 1: every WCRT is finite).
    The grid step is 100 µs or one 8-byte frame time (135 bits), so releases often coincide with
    frame ends, and heavy loads give multi-instance busy periods: both edge cases of the analysis.
    Identifiers are unique in arbitration (11- and, if ``extended``, 29-bit); jitters are whole
    µs up to half a period; senders are drawn from ``n_nodes`` nodes.
    """
    from ncsverify.network.can_frames import frame_bits
    from ncsverify.network.can_rta import Message, MessageSet

    size = draw(st.integers(min_value=min_size, max_value=max_size))
    bitrate = draw(st.sampled_from(bitrates_bps))
    step = draw(st.sampled_from([1e-4, 135 / bitrate]))
    target = draw(
        st.one_of(
            st.just(max_utilisation),
            st.floats(min_value=min(0.05, max_utilisation), max_value=max_utilisation),
        )
    )

    def arbitration_key(pair: tuple[bool, int]) -> tuple[int, int, int]:
        ext, ident = pair
        return (ident >> 18, 1, ident & 0x3FFFF) if ext else (ident, 0, 0)

    ids = draw(
        st.lists(
            st.one_of(
                st.tuples(st.just(False), st.integers(min_value=0, max_value=0x7FF)),
                st.tuples(st.just(True), st.integers(min_value=0, max_value=0x1FFFFFFF))
                if extended
                else st.nothing(),
            ),
            min_size=size,
            max_size=size,
            unique_by=arbitration_key,
        )
    )
    n_bytes = [draw(st.integers(min_value=0, max_value=8)) for _ in ids]
    weights = [draw(st.integers(min_value=1, max_value=10)) for _ in ids]
    messages = []
    for k, ((ext, ident), nb, weight) in enumerate(zip(ids, n_bytes, weights, strict=True)):
        c_s = frame_bits(nb, extended=ext) / bitrate
        share = target * weight / sum(weights)
        period = int(np.ceil(c_s / share / step * (1 + 1e-12))) * step
        jit_us = draw(st.integers(min_value=0, max_value=int(period * 5e5))) if jitter else 0
        messages.append(
            Message(
                name=f"m{k}",
                can_id=ident,
                extended=ext,
                period_s=period,
                n_bytes=nb,
                jitter_s=jit_us * 1e-6,
                node=f"node{draw(st.integers(min_value=0, max_value=n_nodes - 1))}",
            )
        )
    return MessageSet(messages=tuple(messages), bitrate_bps=bitrate)


# --- campaigns: distributions, valid campaign mappings, invalid mutations -------------------------
# Implemented in ncsverify.campaign.strategies (with minimal_campaign() and to_toml()).
from ncsverify.campaign.strategies import (  # noqa: E402
    bad_campaign_mutations,
    campaign_specs,
    distributions,
)

# --- falsification: runs inside a campaign's support, margins reported to hypothesis.target ----
# Implemented in ncsverify.falsify.strategies (a documented example is in its docstring).
from ncsverify.falsify.strategies import campaign_runs, check_run  # noqa: E402

# --- plants: drivetrain parameter overrides and states (docs/method.md §2) ----------------------
# Implemented in ncsverify.plant.strategies.
from ncsverify.plant.strategies import (  # noqa: E402
    drivetrain_params,
    drivetrain_states,
    finite_states,
)
