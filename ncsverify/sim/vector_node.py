"""The controller node for a plant with several inputs (docs/method.md §6.1.2).

:func:`design_vector_controller` is what :func:`ncsverify.sim.controller_node.design_controller`
does for an LTI plant with ``m > 1`` inputs: the ZOH model at ``Ts`` (docs/method.md §3), the
local LQR ``K`` (m, n) with Bryson's-rule weights and the certified ``P``
(:func:`~ncsverify.control.multi_input.synthesize_clf_inputs`), the box Wu (m,) half-widths from
the design delay bounds (4)/(6) per input, and the robust one-step MPC with Problem 2 through
cvxpy/Clarabel (:class:`~ncsverify.control.multi_input.VectorMpcController`).

:class:`VectorControllerDesign` is a :class:`~ncsverify.sim.controller_node.ControllerDesign`
whose per-sample arrays carry an input axis: ``Bd`` (R, n, m), ``u_known`` (R, N, m), ``wu``
(m,). The box Wx_k (11) is :func:`~ncsverify.control.multi_input.feedback_box_inputs` per run
and the support of W (12) :func:`~ncsverify.control.multi_input.support_w` in the ±P rows.

What is not derived for several inputs is refused with the key and the reason
(:func:`check_vector_assumptions`): the ``pwa`` feedback set (§5.1 enumerates the scalar
input's pieces), the dead-zone band (§6.6, the drivetrain's), the switching CLF (§6.1.3), the
saturated-LQR baseline, the exact solver (§6.2: an interval of the scalar ``u``), and plants
of several pieces. A user controller (``ncsverify.usercontrol``) runs with the input axis.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ncsverify.control.base import Controller
from ncsverify.control.clf import ClfDesign, contraction_factor
from ncsverify.control.multi_input import (
    VectorCvxpySolver,
    VectorMpcController,
    feedback_box_inputs,
    forward_box,
    support_w,
    synthesize_clf_inputs,
)
from ncsverify.control.problem2 import SOLVERS, CvxpySolver, Problem2Weights
from ncsverify.disturbance import FeedbackGains, delay_steps
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import discretize_zoh
from ncsverify.plant.base import Plant
from ncsverify.sim.controller_node import (
    CLF_DESIGNS,
    ControllerDesign,
    ControllerEntry,
    PredictionInputs,
)

__all__ = ["VectorControllerDesign", "check_vector_assumptions", "design_vector_controller"]


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorControllerDesign(ControllerDesign):
    """A :class:`~ncsverify.sim.controller_node.ControllerDesign` for ``m > 1`` inputs (module
    docstring): ``Ad``, ``Bd``, ``fd`` (1, n, n), (1, n, m), (1, n) (one piece), ``wu`` (m,),
    ``clf.K`` (m, n); no open-mode reading (an LTI plant has no reset)."""

    def __post_init__(self) -> None:
        n = self.Ad.shape[1]
        object.__setattr__(self, "_models", (self.Ad, self.Bd, self.fd))
        # The scalar (11) tables are not used: the box is built per run (feedback_box_runs).
        empty = np.zeros((len(self.Ad), 0, n))
        object.__setattr__(self, "_gains", FeedbackGains(np.zeros((len(self.Ad), 0, n, n)),
                                                         empty, empty, empty))  # fmt: skip
        object.__setattr__(self, "_resets", False)

    @property
    def n_u(self) -> int:
        return int(self.Bd.shape[2])

    @property
    def rho_v_pieces(self) -> np.ndarray:
        """(1,) the contraction factor of ``V`` with ``A_d + B_d K`` (docs/method.md §6.1)."""
        return np.array([contraction_factor(self.clf.P, self.Ad[0] + self.Bd[0] @ self.clf.K)[0]])

    def feedback_box_runs(
        self, Ad: np.ndarray, Bd: np.ndarray, fd: np.ndarray, x_hist: np.ndarray,
        u_hist: np.ndarray, k_local: int,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The box ``Wx_k`` (11) of R runs, (R, n) each: ``Ad`` (R, n, n), ``Bd`` (R, n, m),
        ``fd`` (R, n), ``x_hist`` (R, N, n), ``u_hist`` (R, N, m) (NaN where unknown). The
        controller (its received history) and the I4 check (the true history) both call it."""
        R, n = fd.shape
        lo, hi = np.empty((R, n)), np.empty((R, n))
        for r in range(R):
            lo[r], hi[r] = feedback_box_inputs(Ad[r], Bd[r], fd[r], x_hist[r], u_hist[r],
                                               k_local, self.a_max, self.b_max, self.wu)
        return lo, hi

    def prediction_inputs(
        self,
        *,
        x_hat: np.ndarray,
        x_known: np.ndarray,
        u_known: np.ndarray,
        k_local: int,
        x_ss: np.ndarray,
    ) -> PredictionInputs:
        """:meth:`ControllerDesign.prediction_inputs` with the input axis: ``u_known``
        (R, N, m), ``Bd`` (R, n, m) and the support of W (12) by
        :func:`~ncsverify.control.multi_input.support_w`."""
        R = x_hat.shape[0]
        piece = self.model.piece_of(x_hat)
        frozen = np.zeros(R, dtype=bool)
        Ad, Bd, fd = self.Ad[piece], self.Bd[piece], self.fd[piece]
        lo, hi = self.feedback_box_runs(Ad, Bd, fd, x_known, u_known, k_local)
        P = self.clf.P
        directions = np.vstack([P, -P])
        support = np.stack([support_w(directions, Bd[r], self.wu, lo[r], hi[r])
                            for r in range(R)])  # fmt: skip
        return PredictionInputs(
            x_hat=x_hat, Ad=Ad, Bd=Bd, fd=fd, piece=piece, frozen=frozen, wx_lo=lo, wx_hi=hi,
            w_support=support,
        )  # fmt: skip


def check_vector_assumptions(
    model: Plant, *, entry: ControllerEntry, solver: str, settings: Mapping[str, Any],
    feedback_set: str,
) -> None:  # fmt: skip
    """Refuse, naming the key, what the method is not derived for with several inputs
    (module docstring, docs/method.md §6.1.2): the controller ``entry`` must declare
    ``several_inputs``, the MPC (the entry that solves Problem 2) needs the cvxpy solver, and
    the feedback set and the CLF synthesis must be the defaults (the paper's)."""
    m = model.n_u
    if len(model.pieces) != 1:
        raise ConfigError(
            f"plant: {m} inputs and {len(model.pieces)} affine pieces; the method for several "
            f"inputs is derived for one piece (an LTI plant, docs/method.md §6.1.2)"
        )
    if not entry.several_inputs:
        raise ConfigError(
            f"controller.kind = {entry.name!r}: the plant has {m} inputs and this controller "
            f"is built for one (the MPC and user controllers take several, docs/method.md "
            f"§6.1.2)"
        )
    if entry.solver and SOLVERS.get("controller.solver", solver).factory is not CvxpySolver:
        raise ConfigError(
            f"controller.solver = {solver!r}: the plant has {m} inputs; this solver works on an "
            f"interval of the one input (docs/method.md §6.2), several inputs are solved by "
            f"cvxpy/Clarabel: set controller.solver = \"cvxpy\""
        )
    if feedback_set != FEEDBACK_SETS.default:
        raise ConfigError(
            f"controller.feedback_set = {feedback_set!r}: not derived for {m} inputs (the set "
            f"of docs/method.md §5.1 is built for one input and PWA pieces); use "
            f"{FEEDBACK_SETS.default!r}"
        )
    if float(settings.get("dead_zone_band", 0.0)) > 0.0:
        raise ConfigError(
            f"controller.settings.dead_zone_band = {settings['dead_zone_band']:g}: the band of "
            f"docs/method.md §6.6 is the drivetrain's; not derived for {m} inputs"
        )
    clf = settings.get("clf", CLF_DESIGNS.default)
    if clf != CLF_DESIGNS.default:
        raise ConfigError(
            f"controller.settings.clf = {clf!r}: the switching CLF (docs/method.md §6.1.3) is "
            f"for one input and PWA pieces; not derived for {m} inputs"
        )


def design_vector_controller(
    model: Plant,
    *,
    Ts_s: float,
    design_reference: float,
    tau_max_sc_s: float,
    tau_max_ca_s: float,
    cfg: Mapping[str, Any],
    lqr_q: np.ndarray | None,
    lqr_r: float,
    kind: str = "mpc",
    user: Callable[[ClfDesign, Mapping[str, Any], str], Controller] | None = None,
) -> VectorControllerDesign:
    """The design of the module docstring, from the resolved MPC settings ``cfg`` and the
    local LQR weights (``R`` a scalar times identity). ``user``: the factory of a user
    controller of ``kind`` (``ControllerEntry.factory``), built with this design's ``K``
    (m, n) and ``P`` in place of the MPC; it gets vector inputs (R, m)
    (``ncsverify.usercontrol``)."""
    piece = model.pieces[0]
    zoh = discretize_zoh(piece.A, piece.B, piece.f, Ts_s)
    Ad, Bd, fd = zoh.Ad[None], zoh.Bd[None], zoh.fd[None]
    try:
        clf: ClfDesign = synthesize_clf_inputs(zoh.Ad, zoh.Bd, Q=lqr_q, R=lqr_r,
                                               max_entry=float(cfg["P_scale"]))  # fmt: skip
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(
            f"controller: the local LQR of the plant has no solution ({exc}); the method needs "
            f"a stabilising local feedback (docs/method.md §6.1)"
        ) from exc
    except ConfigError as exc:
        raise ConfigError(f"controller: no CLF certificate rho_V < 1 found ({exc})") from exc
    c = model.constraints
    a_max = delay_steps(tau_max_ca_s, Ts_s)
    b_max = delay_steps(tau_max_sc_s, Ts_s)
    wu = forward_box(c.u_min, c.u_max, c.du_max(Ts_s), a_max)
    weights = Problem2Weights(
        P=clf.P, px=cfg["Px"] * np.eye(model.n_x), qx=cfg["Qx"] * np.eye(model.n_x),
        r_weight=cfg["R"], lam_weight=cfg["Lambda"], lam_bar_weight=cfg["Lambda_bar"],
    )  # fmt: skip
    controller: Controller = VectorMpcController(
        weights=weights, rho=cfg["rho"], delta=cfg["Delta"], m_horizon=int(cfg["M"]),
        q=cfg["q"], solver=VectorCvxpySolver(),
    )  # fmt: skip
    if user is not None:
        controller = user(clf, {**cfg, "Ts_s": float(Ts_s)}, "cvxpy")
    model.steady_state(design_reference)  # refuses a reference without an equilibrium
    return VectorControllerDesign(
        model=model, Ts_s=float(Ts_s), Ad=Ad, Bd=Bd, fd=fd, clf=clf, controller=controller,
        a_max=a_max, b_max=b_max, wu=wu, open_mode_reset=False, kind=kind, design_piece=0,
    )  # fmt: skip
