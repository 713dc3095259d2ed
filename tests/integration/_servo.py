"""A DC servo in the closed loop with given delays: a linear plant where (2)-(12) are exact."""

from __future__ import annotations

import numpy as np

from ncsverify.invariants import InvariantContext, check_invariants
from ncsverify.plant import Propagator, dc_servo
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate

TS = 0.005


def servo_step_loop(
    tau_sc, tau_ca, *, du_max_per_s, design_tau_s, fidelity="sampled", u0=None, K=160
):
    """DC servo (rate bound ``du_max_per_s``), reference step 0 -> 1 at sample 10, both
    channels' delays given (R, K): ``(trace, design, every invariant's result)``."""
    plant = dc_servo(du_max_per_s=du_max_per_s)
    # open_mode_reset=False: the drivetrain's open-mode reading (docs/method.md §6.5) must not
    # apply to a linear plant, whose single mode is also numbered 1 (the default freezes x1).
    design = design_controller(
        plant, Ts_s=TS, design_reference=1.0, tau_max_sc_s=design_tau_s,
        tau_max_ca_s=design_tau_s, settings={"open_mode_reset": False},
    )  # fmt: skip
    R = tau_sc.shape[0]
    ref = np.ones((R, K))
    ref[:, :10] = 0.0
    trace = simulate(
        design, Propagator(plant, substep_s=5e-4), x0=np.zeros((R, 2)),
        u0=np.zeros(R) if u0 is None else u0, reference=ref, tau_sc_s=tau_sc, tau_ca_s=tau_ca,
        settings=LoopSettings(fidelity=fidelity),
    )  # fmt: skip
    c = plant.constraints
    ctx = InvariantContext(
        u_min=c.u_min, u_max=c.u_max, du_max=design.du_max, x_min=c.x_min, x_max=c.x_max,
        tau_max_sc_s=design_tau_s, tau_max_ca_s=design_tau_s,
        output=np.stack([plant.output(trace.X[r]) for r in range(R)]),
    )  # fmt: skip
    return trace, design, check_invariants(trace, ctx)
