"""The step only simulates (docs/develop.md rule 12): the verifier's quantities come afterwards.

The loop records what the controller, actuator and plant did; the box (11) from the true history
(I4) and the one-step prediction error (I8) are derived from that record by
:func:`ncsverify.sim.verification.add_verification`. Checked here: the loop computes neither (it
runs with the post-pass's kernel disabled and calls the box kernel once per step, for the
controller's own box, or runs as the compiled closed loop), it records the same bits as the full
simulation, and the derived box equals a brute-force enumeration of (11) over the true history.
"""

import numpy as np
import pytest

import ncsverify.disturbance
import ncsverify.sim.controller_node
import ncsverify.sim.verification
from ncsverify._kernels import kernels
from ncsverify.errors import ConfigError
from ncsverify.plant import Propagator, double_integrator
from ncsverify.sim import _loop_numba
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate, simulate_loop
from ncsverify.sim.trace import VERIFICATION_VECTORS

TS = 0.005
TAU_MAX = 3.4 * TS
R, K = 3, 60
PLANT = double_integrator(du_max_per_s=0.2 / TS)
DESIGN = design_controller(
    PLANT, Ts_s=TS, design_reference=0.0, tau_max_sc_s=TAU_MAX, tau_max_ca_s=TAU_MAX, kind="mpc"
)


def _loop(function, fidelity):
    rng = np.random.default_rng(7)
    tau = rng.uniform(0.0, TAU_MAX, (2, R, K))
    tau[0, 1, 10:14] = np.inf  # run 1 loses measurements: the history windows differ per run
    return function(
        DESIGN, Propagator(PLANT, substep_s=TS), x0=rng.uniform(-1.0, 1.0, (R, 2)),
        u0=np.zeros(R), reference=np.zeros((R, K)), tau_sc_s=tau[0], tau_ca_s=tau[1],
        settings=LoopSettings(fidelity=fidelity),
    )  # fmt: skip


@pytest.mark.parametrize("choice", ["numpy", "numba"])
@pytest.mark.parametrize("fidelity", ["sampled", "on-arrival"])
def test_the_loop_computes_no_verification_quantity(monkeypatch, fidelity, choice):
    full = _loop(simulate, fidelity)
    calls = []
    box = ncsverify.sim.controller_node.feedback_box

    def controller_box(*args, **kwargs):
        calls.append(args[5])  # the step of the window: one call per sample
        return box(*args, **kwargs)

    def disabled(*args, **kwargs):
        raise AssertionError("the loop computed the verifier's box")

    monkeypatch.setattr(ncsverify.sim.controller_node, "feedback_box", controller_box)
    # The verifier's numpy pass (its box goes through the design's feedback_box, counted above).
    monkeypatch.setattr(ncsverify.sim.verification, "_reference", disabled)
    monkeypatch.setattr(ncsverify.disturbance, "feedback_box", disabled)
    # The compiled closed loop (sampled, numba) computes the controller's box itself, and the
    # verifier's pass is not called either.
    monkeypatch.setattr(_loop_numba, "verify", disabled)
    compiled = []
    run_loop = _loop_numba.run_loop
    monkeypatch.setattr(_loop_numba, "run_loop", lambda *a: (compiled.append(1), run_loop(*a)))
    with kernels(choice):
        loop = _loop(simulate_loop, fidelity)
    if choice == "numba" and fidelity == "sampled":
        assert compiled == [1] and calls == []
    else:
        assert compiled == []
        assert len(calls) == K  # the controller's own box (12), nothing else
    assert not set(VERIFICATION_VECTORS) & set(loop.arrays)  # not left as uninitialised memory
    assert set(full.arrays) == set(loop.arrays) | set(VERIFICATION_VECTORS)
    assert np.abs(loop.u).max() > 0  # the loop really acts
    for name, value in loop.arrays.items():
        assert np.array_equal(value, full.arrays[name], equal_nan=True), name
    assert loop.wx_lo is None and loop.wx_hi is None and loop.pred_error is None
    with pytest.raises(ConfigError, match="not derived"):
        loop.verification_vectors()


def test_derived_box_is_the_enumeration_of_11_over_the_true_history():
    """Wx_k (11) is the hull over (a', b') ∈ {0..a} × {0..b} of
    (I − Ad^{b'}) x_{k−a'−b'} − Σ_{i<b'} Ad^i Bd (u_{k−a'−i−1} + [−w, w]) (fd = 0 here), with
    x_{−1} = x0, u_{−1} = u0, and pairs reaching before index −1 left out."""
    trace = _loop(simulate, "sampled")
    Ad, Bd, w = DESIGN.Ad[0], DESIGN.Bd[0], DESIGN.wu
    x = np.concatenate([trace.X[:, :1], trace.X[:, :-1]], axis=1)  # x[:, j + 1] = x_j
    u = np.concatenate([trace.u0[:, None], trace.u], axis=1)  # u[:, j + 1] = u_j
    powers = [np.linalg.matrix_power(Ad, i) for i in range(DESIGN.b_max + 1)]
    for r in range(R):
        for k in range(K):
            lo, hi = np.zeros(2), np.zeros(2)  # b' = 0: x^d = 0
            for a in range(DESIGN.a_max + 1):
                for b in range(1, DESIGN.b_max + 1):
                    if k - a - b < -1:
                        continue
                    centre = (np.eye(2) - powers[b]) @ x[r, k - a - b + 1]
                    radius = np.zeros(2)
                    for i in range(b):
                        centre -= powers[i] @ Bd * u[r, k - a - i]
                        radius += np.abs(powers[i] @ Bd) * w
                    lo, hi = np.minimum(lo, centre - radius), np.maximum(hi, centre + radius)
            scale = 1e-12 * (1.0 + np.abs(x[r]).max() + np.abs(u[r]).max())
            np.testing.assert_allclose(trace.wx_lo[r, k], lo, rtol=0, atol=scale)
            np.testing.assert_allclose(trace.wx_hi[r, k], hi, rtol=0, atol=scale)
