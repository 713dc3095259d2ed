"""The batched closed-loop NCS engine: the loop of Fig. 1 for R runs in lockstep.

Per sampling instant ``t_k = k Ts`` (docs/method.md §4):

1. the sensor samples ``x(t_k)`` and sends it with index ``k`` (delay ``τsc_k``);
2. the time-driven controller takes the newest measurement received, ``x̂_k = x_{m_k}``, builds
   Problem 2 from its nominal model and its received history, and sends ``u_k`` (delay ``τca_k``);
3. the actuator applies the newest control received: held over the whole interval (``sampled``,
   the paper's discrete model) or switched the instant a newer one arrives (``on-arrival``);
4. the plant runs in continuous time with exact per-piece propagation (docs/method.md §3).

All message bookkeeping is precomputed from the delays (:mod:`ncsverify.sim.timing`); the loop
runs over samples, never over runs. A step only simulates (docs/develop.md rule 12): it records
what the controller, the actuator and the plant did as arrays with a leading run axis
(:class:`~ncsverify.sim.trace.BatchTrace`, :func:`simulate_loop`); what only the verifier needs
(the box (11) from the true history, the one-step prediction error) is derived from that record
afterwards (:mod:`ncsverify.sim.verification`); :func:`simulate` does both.

Where every piece of a step has a compiled form (:func:`_compiled_loop` says which), the same
loop runs as one compiled call per batch instead (:mod:`ncsverify.sim._loop_numba`: per run,
every sample), with the numpy loop's bits; the numpy loop stays the reference and the path for
everything else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ncsverify import _kernels
from ncsverify._validation import check_array, check_choice, check_positive
from ncsverify.control.base import StepInput
from ncsverify.errors import ConfigError
from ncsverify.plant.base import input_shape
from ncsverify.plant.propagate import Propagator
from ncsverify.registry import Entry, Registry
from ncsverify.sim.controller_node import ControllerDesign
from ncsverify.sim.timing import arrival_sample, intra_sample_switches, newest_index
from ncsverify.sim.trace import BatchTrace, TraceRecorder
from ncsverify.sim.verification import add_verification

__all__ = ["DEFAULT_SUBSTEP_S", "FIDELITIES", "LoopSettings", "simulate", "simulate_loop"]

#: Longest plant sub-step between mode checks when a campaign gives none, seconds.
DEFAULT_SUBSTEP_S = 5e-4


def _sampled_segments(
    tau_ca_s: np.ndarray, ctrl: np.ndarray, Ts: float, K: int
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's discrete model: the newest control held over the whole interval."""
    return ctrl[:, :, None], np.full((ctrl.shape[0], K, 1), Ts)


def _on_arrival_segments(
    tau_ca_s: np.ndarray, ctrl: np.ndarray, Ts: float, K: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each control applied from the instant it arrives (sub-intervals of a sample)."""
    seg_offset, seg_index = intra_sample_switches(tau_ca_s, Ts, K)
    seg_end = np.concatenate([seg_offset[:, :, 1:], np.full((ctrl.shape[0], K, 1), Ts)], axis=2)
    return seg_index, np.maximum(seg_end - seg_offset, 0.0)


#: Actuator fidelities (docs/method.md §4): ``factory(tau_ca_s, ctrl, Ts, K)`` -> the index of
#: the control applied in each sub-interval of every sample and the sub-intervals' lengths,
#: (R, K, S) each, from the controller-to-actuator delays and the sampled actuator's indices.
FIDELITIES: Registry[Entry] = Registry(
    "simulation fidelity",
    (
        Entry(name="sampled", label="sampled actuator (applied at the next sample)",
              factory=_sampled_segments),
        Entry(name="on-arrival", label="actuator switches on arrival",
              factory=_on_arrival_segments),
    ),
    default="sampled",
)  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class LoopSettings:
    """Settings shared by every run of a batch.

    Attributes
    ----------
    fidelity : str
        Actuator model (docs/method.md §4), a name in :data:`FIDELITIES`.
    substep_s : float
        Longest plant sub-step between mode checks, seconds (see :class:`Propagator`).
    """

    fidelity: str = "sampled"
    substep_s: float = DEFAULT_SUBSTEP_S

    def __post_init__(self) -> None:
        check_choice("simulation.fidelity", self.fidelity, FIDELITIES)
        check_positive("simulation.substep_s", self.substep_s)


def simulate(
    design: ControllerDesign,
    propagator: Propagator,
    *,
    x0: np.ndarray,
    u0: np.ndarray,
    reference: np.ndarray,
    tau_sc_s: np.ndarray,
    tau_ca_s: np.ndarray,
    settings: LoopSettings,
) -> BatchTrace:
    """Simulate R closed loops (:func:`simulate_loop`, same parameters) and derive what the
    invariants need besides (:func:`~ncsverify.sim.verification.add_verification`)."""
    trace = simulate_loop(
        design, propagator, x0=x0, u0=u0, reference=reference, tau_sc_s=tau_sc_s,
        tau_ca_s=tau_ca_s, settings=settings,
    )  # fmt: skip
    return add_verification(trace, design)


def simulate_loop(
    design: ControllerDesign,
    propagator: Propagator,
    *,
    x0: np.ndarray,
    u0: np.ndarray,
    reference: np.ndarray,
    tau_sc_s: np.ndarray,
    tau_ca_s: np.ndarray,
    settings: LoopSettings,
) -> BatchTrace:
    """Simulate R closed loops for ``K = reference.shape[1]`` samples, recording the loop only.

    Parameters
    ----------
    design : ControllerDesign
        The controller node (nominal model, ``P``, ``Wu``, controller).
    propagator : Propagator
        Exact propagation of the simulated plant (may differ from ``design.model``).
    x0 : (R, n)
        State at ``t = 0``; the loop is taken at rest before (pre-start messages, index −1).
    u0 : (R,), or (R, m) for a plant with m > 1 inputs
        Input applied until the first control arrives, and ``u_{−1}`` for the rate bound.
    reference : (R, K)
        Reference at each sampling instant (drivetrain: km/h).
    tau_sc_s, tau_ca_s : (R, K)
        Delay of each sensor / control message in seconds; ``inf`` = lost.
    settings : LoopSettings

    Returns
    -------
    BatchTrace
        Without the :data:`~ncsverify.sim.trace.VERIFICATION_VECTORS`.
    """
    Ts = design.Ts_s
    ref = check_array("reference", reference, shape=(None, None))
    R, K = ref.shape
    n = design.model.n_x
    x = check_array("x0", x0, shape=(R, n)).copy()
    # One input: u arrays (R, ...) as always; m > 1 inputs add a trailing axis (R, ..., m).
    n_u = design.model.n_u
    u_shape = input_shape(n_u)
    u_init = check_array("u0", u0, shape=(R, *u_shape))
    for name, tau in (("tau_sc_s", tau_sc_s), ("tau_ca_s", tau_ca_s)):
        if np.shape(tau) != (R, K):
            raise ConfigError(f"{name} must have shape {(R, K)}, got {np.shape(tau)}")
    rows = np.arange(R)

    # Timing, precomputed (docs/method.md §4). Histories are shifted by one: slot 0 is index −1.
    sc_arrival = arrival_sample(tau_sc_s, Ts)
    meas = newest_index(sc_arrival, K)  # m_k
    ctrl = newest_index(arrival_sample(tau_ca_s, Ts), K)  # j_k (sampled actuator)
    seg_index, seg_len = FIDELITIES[settings.fidelity].factory(tau_ca_s, ctrl, Ts, K)

    X = np.empty((R, K + 2, n))  # X[:, j + 1] = x(t_j); X[:, 0] = pre-start state
    X[:, 0] = x
    X[:, 1] = x
    U = np.empty((R, K + 1, *u_shape))  # U[:, j + 1] = u_j; U[:, 0] = u_{-1} = u0
    U[:, 0] = u_init
    x_tab, u_tab, steady = design.steady_index(ref)
    changed = np.zeros((R, K), dtype=bool)
    changed[:, 1:] = ref[:, 1:] != ref[:, :-1]

    recorder = TraceRecorder(R=R, K=K, n=n, Ts_s=Ts, fidelity=settings.fidelity, n_u=n_u)
    compiled = _compiled_loop(
        design, propagator, recorder, X=X, U=U, meas=meas, ctrl=ctrl, sc_arrival=sc_arrival,
        seg_index=seg_index, seg_len=seg_len, changed=changed, x_tab=x_tab, u_tab=u_tab,
        steady=steady,
    )  # fmt: skip
    if compiled:
        return recorder.finish(
            X=X[:, 1:], reference=ref, tau_sc_s=tau_sc_s, tau_ca_s=tau_ca_s, u0=u_init,
            wu=design.wu,
        )  # fmt: skip
    x_ss, u_ss = x_tab[steady], u_tab[steady]  # as design.steady_table(ref)
    c = design.model.constraints
    du_max = design.du_max
    # (11) needs x and u back to index k − a − b; the window may reach the pre-start slot 0
    # (index −1: x0 and u0, which the controller knows), so a control computed from the
    # pre-start state still has its realised pair inside the box.
    reach = design.a_max + design.b_max
    state = design.controller.initial_state(R, u_init)
    piece = propagator.plant.piece_of(x)
    for k in range(K):
        # --- controller at t_k -------------------------------------------------------------
        m = meas[:, k]
        lo = max(0, k - reach)  # history slots lo..k hold indices lo−1..k−1
        arrived = sc_arrival[:, max(lo - 1, 0) : k]
        known = (arrived >= 0) & (arrived <= k)
        if lo == 0:
            known = np.concatenate([np.ones((R, 1), dtype=bool), known], axis=1)
        x_win = X[:, lo : k + 1]
        u_win = U[:, lo : k + 1]
        pred = design.prediction_inputs(
            x_hat=X[rows, m + 1],
            x_known=np.where(known[:, :, None], x_win, np.nan),
            u_known=u_win,
            k_local=k - lo + 1,
            x_ss=x_ss[:, k],
        )
        step_input = StepInput(
            k=k, x_hat=pred.x_hat, meas_index=m, reference=ref[:, k],
            reference_changed=changed[:, k], x_ss=x_ss[:, k], u_ss=u_ss[:, k],
            Ad=pred.Ad, Bd=pred.Bd, fd=pred.fd, u_min=c.u_min, u_max=c.u_max,
            du_max=du_max, x_min=c.x_min, x_max=c.x_max, w_support=pred.w_support,
        )  # fmt: skip
        state, decision = design.controller.step(state, step_input)
        U[:, k + 1] = decision.u

        # --- actuator and plant over [t_k, t_{k+1}) ---------------------------------------
        ud_lo = np.full((R, *u_shape), np.inf)
        ud_hi = np.full((R, *u_shape), -np.inf)
        for s in range(seg_index.shape[2]):
            length = seg_len[:, k, s]
            u_applied = U[rows, seg_index[:, k, s] + 1]
            if s == 0 or np.any(length > 0):
                x, piece = propagator.advance(x, u_applied, length, piece)
            # (2) u^d = applied − computed; every value applied inside the step counts.
            active = ((length > 0) | (s == 0)).reshape((R,) + (1,) * len(u_shape))
            ud = u_applied - decision.u
            ud_lo = np.where(active, np.minimum(ud_lo, ud), ud_lo)
            ud_hi = np.where(active, np.maximum(ud_hi, ud), ud_hi)
        X[:, k + 2] = x

        # --- realised disturbances (2), (7) ----------------------------------------------
        j = ctrl[:, k]
        m_of_j = np.where(j >= 0, meas[rows, np.maximum(j, 0)], -1)
        xd = X[rows, m_of_j + 1] - X[rows, j + 1]
        recorder.record(
            k,
            x_hat=X[rows, m + 1], meas_index=m, ctrl_index=j, meas_of_ctrl=m_of_j,
            u=decision.u, u_applied=U[rows, ctrl[:, k] + 1], ud_lo=ud_lo, ud_hi=ud_hi, xd=xd,
            wxc_lo=pred.wx_lo, wxc_hi=pred.wx_hi, frozen=pred.frozen,
            piece_hat=pred.piece, Bd_hat=pred.Bd,
            piece=piece, decision=decision, x_ss=x_ss[:, k], u_ss=u_ss[:, k],
        )  # fmt: skip
    return recorder.finish(
        X=X[:, 1:], reference=ref, tau_sc_s=tau_sc_s, tau_ca_s=tau_ca_s, u0=u_init, wu=design.wu
    )


def _compiled_loop(
    design: ControllerDesign,
    propagator: Propagator,
    recorder: TraceRecorder,
    *,
    X: np.ndarray,
    U: np.ndarray,
    meas: np.ndarray,
    ctrl: np.ndarray,
    sc_arrival: np.ndarray,
    seg_index: np.ndarray,
    seg_len: np.ndarray,
    changed: np.ndarray,
    x_tab: np.ndarray,
    u_tab: np.ndarray,
    steady: np.ndarray,
) -> bool:
    """Run the whole loop as one compiled call (:func:`ncsverify.sim._loop_numba.run_loop`),
    filling ``X``, ``U`` and ``recorder``'s arrays, where it gives the numpy loop's bits;
    False (nothing done) elsewhere.

    It applies when the kernels are compiled (:mod:`ncsverify._kernels`) and every piece has
    a compiled form: the actuator holds one control over each whole sample (``sampled``, or
    ``on-arrival`` with no arrival inside a sample), the controller says how to take its step
    (:meth:`~ncsverify.control.mpc.OneStepMpc.kernel_problem`), the nominal model's pieces are
    the drivetrain's regions or a single piece, the propagator advances a sample in whole
    sub-steps (:meth:`~ncsverify.plant.propagate.Propagator.kernel_maps`), and numpy's
    summation order for the model's products is the kernel's
    (:func:`~ncsverify.sim._loop_numba.einsum_order_holds`), the dead-zone band
    (docs/method.md §6.6, applied by ``prediction_inputs`` only) is off, the feedback box is
    (11)'s (``feedback_set = "paper"``; docs/method.md §5.1), and the plant has one input (the
    kernels are scalar-input: several inputs, docs/method.md §6.1.2, take the numpy loop).
    """
    # The compiled loop builds (11)'s box; a feedback set that widens it takes the numpy loop.
    if not _kernels.use_numba() or design.dead_zone_band > 0.0 or design.switching is not None:
        return False
    if design.model.n_u != 1:
        return False
    Ts = design.Ts_s
    R, K = meas.shape
    n = design.model.n_x
    if seg_index.shape[2] != 1 or not (
        np.array_equal(seg_index[:, :, 0], ctrl) and np.all(seg_len == Ts)
    ):
        return False
    kernel_problem = getattr(design.controller, "kernel_problem", None)
    mpc = kernel_problem() if kernel_problem is not None else None
    if mpc is None:
        return False
    model = design.model
    model_regions = model.kernel_regions()
    model_single = len(model.pieces) == 1
    if model_regions is None and not model_single:
        return False
    maps = propagator.kernel_maps(Ts)
    if maps is None:
        return False
    loop = _kernels.load("ncsverify.sim._loop_numba")
    if not loop.einsum_order_holds(n):
        return False
    pA, pB, pf, plant_regions, batched, plant_single, n_sub = maps
    rows = np.arange(R) if batched else np.zeros(R, dtype=np.int64)
    mA, mB, mf, gains = design.prediction_tables()
    c = model.constraints
    # docs/method.md §6.5: the pieces read open-mode, as prediction_inputs decides them.
    freeze = np.asarray(model.reset_on_exit, dtype=bool) & design.open_mode_reset
    # (18)'s ρ^{(k−1)/M} for every k, by numpy's power as ramp_bound computes it.
    root_pow = mpc["root"] ** (np.arange(K + 2) - 1.0)
    piece0 = np.asarray(propagator.plant.piece_of(X[:, 1]), dtype=np.int64)
    a = recorder.arrays
    contiguous = np.ascontiguousarray
    loop.run_loop(
        X, U, meas, ctrl, sc_arrival, changed, contiguous(x_tab, dtype=float),
        contiguous(u_tab, dtype=float), steady,
        contiguous(model_regions if model_regions is not None else np.zeros(1), dtype=float),
        model_single, freeze, len(design.Ad), contiguous(mA), contiguous(mB), contiguous(mf),
        contiguous(gains.i_minus_power), contiguous(gains.g), contiguous(gains.f_cum),
        contiguous(gains.rad_cum), design.a_max, design.b_max, float(design.wu),
        contiguous(design.clf.P, dtype=float), contiguous(mpc["P"]), contiguous(mpc["px"]),
        contiguous(mpc["qx"]), mpc["q_alpha"], mpc["rw"], mpc["lw"], mpc["lb"], mpc["root"],
        root_pow, mpc["delta"], float(c.u_min), float(c.u_max), float(design.du_max),
        contiguous(c.x_min, dtype=float), contiguous(c.x_max, dtype=float), mpc["frac"],
        mpc["max_rounds"],
        contiguous(pA), contiguous(pB), contiguous(pf), rows, contiguous(plant_regions), rows,
        plant_single, n_sub, piece0,
        a["lam"], a["ramp"], a["lam_w"], a["cost"], a["status"], a["fallback"], a["ramp_k"],
        a["solver_work"], a["piece_hat"], a["piece"], a["frozen"], a["wxc_lo"], a["wxc_hi"],
        a["Bd_hat"], a["x_hat"], a["meas_index"], a["ctrl_index"], a["meas_of_ctrl"], a["u"],
        a["u_applied"], a["ud_lo"], a["ud_hi"], a["xd"], a["x_ss"], a["u_ss"],
    )  # fmt: skip
    return True
