"""The controller's own Wx_k (11), built from what it has received, holds the realised x^d.

In the paper's discrete model (linear plant, sampled actuator, delays within the design bounds)
the box the controller computes from its received history must contain the realised feedback
disturbance at every step, including the first samples, before measurement 0 has arrived, when the
control in force was computed from the pre-start state (that pair must not be skipped).
"""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify.plant import Propagator, double_integrator
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate

TS = 0.005
TAU_MAX = 3.4 * TS
K = 40
PLANT = double_integrator(du_max_per_s=0.2 / TS)
DESIGN = design_controller(
    PLANT, Ts_s=TS, design_reference=0.0, tau_max_sc_s=TAU_MAX, tau_max_ca_s=TAU_MAX, kind="mpc"
)
PROPAGATOR = Propagator(PLANT, substep_s=TS)


def _inside(trace) -> np.ndarray:
    slack = 1e-9 * (1.0 + np.abs(trace.xd) + np.abs(trace.wxc_lo) + np.abs(trace.wxc_hi))
    return (trace.xd >= trace.wxc_lo - slack) & (trace.xd <= trace.wxc_hi + slack)


def _run(tau_sc, tau_ca, x0=(0.5, 0.0)):
    return simulate(
        DESIGN, PROPAGATOR, x0=np.array([x0]), u0=np.zeros(1), reference=np.zeros((1, K)),
        tau_sc_s=np.array([tau_sc]), tau_ca_s=np.array([tau_ca]), settings=LoopSettings(),
    )  # fmt: skip


def test_controls_computed_from_the_pre_start_state_are_covered():
    # Every measurement takes the full design delay, every control arrives at once: for the
    # first samples the control in force was computed from the pre-start state x_{-1}.
    trace = _run(np.full(K, TAU_MAX), np.zeros(K))
    assert (trace.meas_of_ctrl[0, :3] == -1).all()
    assert np.abs(trace.xd[0, 1:4]).max() > 0  # the state moved: x^d is not trivially 0
    assert _inside(trace).all()


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, TAU_MAX), min_size=K, max_size=K),
    st.lists(st.floats(0.0, TAU_MAX), min_size=K, max_size=K),
    st.floats(-1.0, 1.0),
)
def test_realised_xd_inside_the_controllers_box_for_delays_within_the_design(tau_sc, tau_ca, p0):
    trace = _run(tau_sc, tau_ca, x0=(p0, 0.0))
    assert _inside(trace).all()
