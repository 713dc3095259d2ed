"""Reusable hypothesis strategies and fixtures for testing ncsverify and code built on it.

Public module: users can draw the same random delay patterns, input sequences and Problem 2
instances the project's own tests use. Each contributor adds strategies here with targeted edits.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

__all__ = [
    "dc_servo_discrete",
    "message_delays",
    "rate_bounded_inputs",
]


# --- delays and inputs (disturbance model, METHOD.md §4–§5) -------------------------------------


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
