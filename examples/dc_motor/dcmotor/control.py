"""The project's own speed controller: a PI loop written as a per-run Python function.

ncsverify calls :func:`pi_step` once per run and sample through
:class:`ncsverify.usercontrol.CallableController` (slower than a batched controller, simple to
write). The campaign names the factory :func:`pi` (``kind = "dcmotor.control:pi"``); its
keyword parameters with numeric defaults (``kp``, ``ki``) are settings a campaign may give, and
``design`` receives what the controller node designed (the sampling period).
"""

from __future__ import annotations

from functools import partial

from ncsverify.usercontrol import CallableController, DesignInfo, RunView


def pi_step(view: RunView, integral: float, *, kp: float, ki: float, ts_s: float):
    """``u = u_ss + kp e + ki ∫e`` on the newest measured speed, clipped to the box and the rate
    bound; the integral is frozen while the output saturates (anti-windup)."""
    if view.reference_changed:
        integral = 0.0
    e = view.reference - float(view.x_hat[0])
    raw = view.u_ss + kp * e + ki * (integral + e * ts_s)
    lo = max(view.u_min, view.u_prev - view.du_max)
    hi = min(view.u_max, view.u_prev + view.du_max)
    u = min(max(raw, lo), hi)
    if u == raw:  # not saturated: integrate
        integral += e * ts_s
    return u, integral


def pi(kp: float = 0.4, ki: float = 2.0, design: DesignInfo | None = None) -> CallableController:
    """The PI controller for the campaign (``design`` gives the sampling period)."""
    ts_s = 0.005 if design is None else design.Ts_s
    return CallableController(fn=partial(pi_step, kp=kp, ki=ki, ts_s=ts_s), init=lambda: 0.0)
