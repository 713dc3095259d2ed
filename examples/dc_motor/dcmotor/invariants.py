"""The project's own invariant: the speed never overshoots its reference by more than 2 rad/s.

A campaign gates it like a built-in invariant (``[invariants] overshoot = { check =
"dcmotor.invariants:overshoot" }``); its margin is in rad/s, > 0 where it holds.
"""

from __future__ import annotations

import numpy as np

from ncsverify.userinvariants import user_invariant

#: Allowed overshoot of the speed above its reference, rad/s.
MAX_OVERSHOOT = 2.0


@user_invariant(unit="rad/s", label="speed overshoot at most 2 rad/s")
def overshoot(trace, context) -> np.ndarray:
    """2 rad/s minus the speed's excess over the reference, at every sample (the speed reached
    at t_{k+1} against the reference in force over [t_k, t_{k+1}))."""
    return MAX_OVERSHOOT - (context.output[:, 1:] - trace.reference)
