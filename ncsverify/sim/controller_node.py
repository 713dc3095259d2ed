"""The controller node of Fig. 1: its offline design and its per-sample inputs.

The controller knows only a *nominal* plant model (campaigns perturb the simulated plant, never the
model the controller was designed on). Offline it discretizes every piece of that model at ``Ts``
(docs/method.md §3), designs the local feedback and the CLF matrix ``P`` on the piece of the design
reference's steady state (docs/method.md §6.1), and fixes ``Wu`` from the design delay bounds
(4)/(6). Online, per sample, :meth:`ControllerDesign.prediction_inputs` turns the newest measurement
into the arrays Problem 2 needs: the model of the measured piece (with the open-mode reading of
docs/method.md §6.5), the steady state of the reference, and the support of ``W`` (12) in the ±P
rows.

**Decision, local feedback weights (docs/method.md §6.1).** ``K`` is the LQR of the design piece
with Bryson's-rule weights (:func:`ncsverify.control.clf.bryson_weights`) from physical scales
(:func:`bryson_scales`), not ``Q = I, R = 1``. Reason: one-step Problem 2 trades ``Λ̄·λ`` against
``R|u − u_ss|``, so the input moves only when the row of ``P`` that attains ``V`` has
``|P_j B_d| > R/Λ̄`` per input unit; ``P``'s rows are the real block form of ``A_d + B_d K``, so
``K`` decides which modal coordinates ``V`` is made of. The Bryson scales (drivetrain: clutch
stage-2 travel θ2 − θ1, the shaft torsion at Te_max in this gear, a speed tolerance of
``lqr_output_tolerance`` km/h mapped to each shaft by the gear ratios, and Te_max for ``u``) make
the speed error the dominant, input-controlled coordinate of ``V``. The scale of ``P`` stays
``max |P_ij| = 1e4`` (docs/method.md §6 "Decision scale"). The evidence for both choices, and the
alternatives tried and not used, are in docs/method.md §6 and §6.1.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ncsverify._validation import (
    check_array,
    check_finite,
    check_in_range,
    check_int,
    check_nonnegative,
    check_positive,
)
from ncsverify.control.base import Controller, StepInput
from ncsverify.control.baseline import SaturatedLqr
from ncsverify.control.clf import (
    ClfDesign,
    bryson_weights,
    certify_pieces,
    synthesize_clf,
    synthesize_switching_clf,
    unreachable_modes,
)
from ncsverify.control.mpc import OneStepMpc, freeze_state_in_prediction
from ncsverify.disturbance import (
    FeedbackGains,
    delay_steps,
    feedback_box,
    feedback_gains,
    forward_set,
    w_support_pm,
)
from ncsverify.disturbance_pwa import FEEDBACK_SETS, SwitchingModels, reset_masks
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import discretize_zoh
from ncsverify.plant.base import Plant, SteadyState
from ncsverify.registry import Registry, Setting, check_bool, check_settings, settings_defaults
from ncsverify.usercode import has_entry_point, is_reference, load_entry_point, load_object
from ncsverify.usercontrol import DesignInfo, build_user_controller, settings_of, with_name

__all__ = [
    "CLF_DESIGNS",
    "CONTROLLERS",
    "ControllerDesign",
    "ControllerEntry",
    "PredictionInputs",
    "bryson_scales",
    "check_method_assumptions",
    "controller_defaults",
    "design_controller",
    "switching_pieces",
]

def _check_open_unit(name: str, value: Any) -> float:
    return check_in_range(name, value, 0.0, 1.0, closed=False)


def _check_int_ge1(name: str, value: Any) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    return check_int(name, value, minimum=1)


def _check_optional_positive(name: str, value: Any) -> float | None:
    return None if value is None else check_positive(name, value)


def _check_clf_design(name: str, value: Any) -> str:
    return CLF_DESIGNS.get(name, value).name


def _check_optional_scales(name: str, value: Any) -> tuple[float, ...] | None:
    # The length is the plant's state count, checked when the controller is designed.
    if value is None:
        return None
    if not isinstance(value, list | tuple) or not value:
        raise ConfigError(f"{name} must be a non-empty list of numbers > 0, got {value!r}")
    return tuple(check_positive(f"{name}[{i}]", x) for i, x in enumerate(value))


# The local feedback K (LQR by Bryson's rule, module docstring, Decision) and the open-mode
# reading (docs/method.md §6.5) belong to every controller built on this node.
_LQR_SETTINGS = (
    Setting(key="open_mode_reset", check=check_bool, default=True, sampled=False,
            doc="predict from x1 := 0 while the measured mode is open (docs/method.md §6.5)"),
    Setting(key="lqr_output_tolerance", check=check_positive, default=1.0,
            doc="Bryson scale of the tracked output, its unit (drivetrain: km/h)"),
    Setting(key="lqr_x_scale", check=_check_optional_scales, default=None, sampled=False,
            doc="explicit Bryson scales of the n states (None: the plant's own)"),
    Setting(key="lqr_u_scale", check=_check_optional_positive, default=None,
            doc="explicit Bryson scale of the input (None: the plant's own)"),
)  # fmt: skip
# The paper's values (docs/method.md §6): ρ and Δ, M of the ramp (18), q of
# α3 = ||q P (x − x_ss)||_inf, P's normalisation scale, and the cost weights (scalars times
# identity).
_MPC_SETTINGS = (
    Setting(key="Px", check=check_positive, default=1e-4, doc="state cost weight"),
    Setting(key="Qx", check=check_positive, default=2e-3, doc="terminal state cost weight"),
    Setting(key="R", check=check_positive, default=0.25, doc="input cost weight"),
    Setting(key="Lambda", check=check_positive, default=0.01, doc="cost weight of λ"),
    Setting(key="Lambda_bar", check=check_positive, default=1.0, doc="cost weight of λ̄"),
    Setting(key="rho", check=_check_open_unit, default=0.99, doc="decrease rate ρ of V (18)"),
    Setting(key="Delta", check=check_nonnegative, default=15000.0, doc="ramp height Δ (18)"),
    Setting(key="M", check=_check_int_ge1, default=5, doc="ramp length M (18), samples"),
    Setting(key="q", check=_check_open_unit, default=0.02,
            doc="q of α3 = ||q P (x − x_ss)||_inf"),
    Setting(key="P_scale", check=check_positive, default=1e4,
            doc="max |P_ij| (docs/method.md §6 \"Decision scale\")"),
    Setting(key="clf", check=_check_clf_design, default="paper", sampled=False,
            doc="CLF synthesis: the design piece's (paper) or common to the switching pieces "
                "(switching), docs/method.md §6.1.3"),
    Setting(key="clf_neighbourhood", check=check_positive, default=0.25, sampled=False,
            doc="clf = switching: certify the pieces within this many Bryson scales of the "
                "design steady state, per state"),
    Setting(key="dead_zone_band", check=check_nonnegative, default=0.0, sampled=False,
            doc="predict with the design piece in this band below its boundary with the "
                "spring's dead zone (drivetrain: rad of x1; 0: off), docs/method.md §6.6"),
    *_LQR_SETTINGS,
)  # fmt: skip


def _mpc(clf: ClfDesign, cfg: Mapping[str, Any], solver: str) -> OneStepMpc:
    return OneStepMpc(
        P=clf.P, px=cfg["Px"], qx=cfg["Qx"], r_weight=cfg["R"], lam_weight=cfg["Lambda"],
        lam_bar_weight=cfg["Lambda_bar"], rho=cfg["rho"], delta=cfg["Delta"],
        m_horizon=int(cfg["M"]), q=cfg["q"], solver=solver,
    )  # fmt: skip


def _baseline(clf: ClfDesign, cfg: Mapping[str, Any], solver: str) -> SaturatedLqr:
    return SaturatedLqr(K=clf.K)


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerEntry:
    """A controller kind (``ncsverify.registry``).

    Attributes
    ----------
    name, label : str
    factory : callable
        ``factory(clf, settings, solver)`` -> the controller, from the CLF design of the
        design piece (``K``, ``P``), the resolved settings and the Problem 2 solver's name.
    settings : tuple of Setting
        What ``controller.settings`` may hold for this kind, with defaults.
    clf : bool
        Whether it has the CLF relaxation λ* and its ramp (18): the invariants about them
        (``ncsverify.invariants.CLF_ONLY``) cannot apply to the others.
    solver : bool
        Whether it solves Problem 2 (``controller.solver`` applies).
    several_inputs : bool
        Whether it takes a plant with several inputs (docs/method.md §6.1.2: the MPC, designed
        by ``ncsverify.sim.vector_node``, and user controllers, which get vector inputs).
    """

    name: str
    label: str
    factory: Callable[[ClfDesign, Mapping[str, Any], str], Controller]
    unit: str = ""
    settings: tuple[Setting, ...] = ()
    clf: bool = False
    solver: bool = False
    several_inputs: bool = False


def _user_controller(where: str, name: str) -> ControllerEntry | None:
    """The entry of a user controller named by a campaign (``ncsverify.usercontrol``): a
    ``"package.module:attribute"`` reference or an installed ``ncsverify.controllers`` entry
    point; None when ``name`` is neither."""
    if is_reference(name):
        obj = load_object(where, name)
    elif has_entry_point("ncsverify.controllers", name):
        obj = load_entry_point(where, "ncsverify.controllers", name)
    else:
        return None
    if isinstance(obj, ControllerEntry):
        return with_name(obj, name)
    if not callable(obj):
        raise ConfigError(f"{where} = {name!r}: expected a ControllerEntry or a controller "
                          f"factory, got {type(obj).__name__}")  # fmt: skip
    node = {s.key for s in _MPC_SETTINGS}
    own = tuple(Setting(key=key, check=check_finite, default=value, doc="the controller's own")
                for key, value in settings_of(obj).items() if key not in node)  # fmt: skip

    def factory(clf: ClfDesign, cfg: Mapping[str, Any], solver: str) -> Controller:
        info = DesignInfo(Ts_s=float(cfg["Ts_s"]), K=clf.K, P=clf.P)
        controller: Controller = build_user_controller(where, name, obj, info, cfg)
        return controller

    # The node's settings (the MPC's and the local LQR's) are accepted and not used, so a user
    # controller can be compared with the MPC in one campaign under the MPC's settings.
    return ControllerEntry(name=name, label=f"user controller {name}", factory=factory,
                           settings=(*_MPC_SETTINGS, *own), several_inputs=True)  # fmt: skip


#: Controller kinds: what ``controller.kind`` accepts, in the CLI's and the report's order.
CONTROLLERS: Registry[ControllerEntry] = Registry(
    "controller kind",
    (
        ControllerEntry(name="mpc", label="robust one-step MPC (Problem 2)", factory=_mpc,
                        settings=_MPC_SETTINGS, clf=True, solver=True, several_inputs=True),
        ControllerEntry(name="baseline", label="saturated LQR baseline", factory=_baseline,
                        settings=_LQR_SETTINGS),
    ),
    default="mpc",
    resolve=_user_controller,
)  # fmt: skip


def _paper_clf(model: Plant, Ad: np.ndarray, Bd: np.ndarray, steady: SteadyState,
               Q: np.ndarray | None, R: float, cfg: Mapping[str, Any]) -> ClfDesign:
    """docs/method.md §6.1: LQR and polygonal P of the design piece."""
    return synthesize_clf(Ad[steady.piece], Bd[steady.piece], Q=Q, R=R,
                          max_entry=float(cfg["P_scale"]))  # fmt: skip


def switching_pieces(model: Plant, steady: SteadyState, x_scale: np.ndarray,
                     reach: float) -> list[int]:
    """The pieces of the states ``x_ss ± t·reach·x_scale_j e_j`` (t = 1/2, 1, each state j):
    the operating region around the design steady state that the switching CLF certifies
    (docs/method.md §6.1.3)."""
    x_ss = np.asarray(steady.x_ss, dtype=float)
    n = x_ss.size
    steps = np.array([-1.0, -0.5, 0.5, 1.0]) * reach
    probes = [x_ss]
    for j in range(n):
        for t in steps:
            probes.append(x_ss + t * x_scale[j] * np.eye(n)[j])
    return sorted({int(p) for p in model.piece_of(np.array(probes))})


def _switching_clf(model: Plant, Ad: np.ndarray, Bd: np.ndarray, steady: SteadyState,
                   Q: np.ndarray | None, R: float, cfg: Mapping[str, Any]) -> ClfDesign:
    """docs/method.md §6.1.3: one P certified on every piece of the operating region."""
    x_scale = np.ones(model.n_x) if Q is None else 1.0 / np.sqrt(np.diag(Q))
    pieces = switching_pieces(model, steady, x_scale, float(cfg["clf_neighbourhood"]))
    return synthesize_switching_clf(Ad, Bd, design_piece=steady.piece, pieces=pieces, Q=Q, R=R,
                                    x_scale=x_scale, max_entry=float(cfg["P_scale"]))  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class ClfEntry:
    """A CLF synthesis (``controller.settings.clf``): ``factory(model, Ad, Bd, steady, Q, R,
    settings)`` -> :class:`~ncsverify.control.clf.ClfDesign`."""

    name: str
    label: str
    factory: Callable[..., ClfDesign]


#: CLF syntheses: what ``controller.settings.clf`` accepts.
CLF_DESIGNS: Registry[ClfEntry] = Registry(
    "CLF design",
    (
        ClfEntry(name="paper", label="the design piece's P (docs/method.md §6.1)",
                 factory=_paper_clf),
        ClfEntry(name="switching", label="one P for the operating region's pieces "
                 "(docs/method.md §6.1.3)", factory=_switching_clf),
    ),
    default="paper",
)  # fmt: skip


def controller_defaults(kind: str) -> dict[str, Any]:
    """The settings controller ``kind`` is designed with when a campaign gives none."""
    return settings_defaults(CONTROLLERS.get("controller.kind", kind).settings)


@dataclass(frozen=True, slots=True, kw_only=True)
class PredictionInputs:
    """Problem 2's per-sample model and disturbance arrays for the measured state, R runs.

    Built by :meth:`ControllerDesign.prediction_inputs` each sample (no checks: inner loop).

    Attributes
    ----------
    x_hat : (R, n)
        The measurement as the controller predicts from it (open-mode reading applied).
    Ad, Bd, fd : (R, n, n), (R, n), (R, n)
        The prediction model of the measured piece, open-mode reading applied.
    piece : (R,) int
        The measured piece in the nominal model.
    frozen : (R,) bool
        Where the open-mode reading (docs/method.md §6.5) is used.
    wx_lo, wx_hi : (R, n)
        The controller's box ``Wx_k`` (11) from the history it holds.
    w_support : (R, 2p)
        Support of ``W`` (12) in the ±P rows (:func:`ncsverify.disturbance.w_support_pm`).
    """

    x_hat: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    fd: np.ndarray
    piece: np.ndarray
    frozen: np.ndarray
    wx_lo: np.ndarray
    wx_hi: np.ndarray
    w_support: np.ndarray


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerDesign:
    """Everything the controller node fixes offline.

    Attributes
    ----------
    model : Plant
        Nominal plant the controller predicts with.
    Ts_s : float
        Sampling period, seconds.
    Ad, Bd, fd : (P, n, n), (P, n), (P, n)
        ZOH model of every piece of ``model`` at ``Ts_s``.
    clf : ClfDesign
        Local feedback ``K``, CLF matrix ``P`` and its certificate.
    controller : Controller
        :class:`~ncsverify.control.mpc.OneStepMpc` or
        :class:`~ncsverify.control.baseline.SaturatedLqr`.
    a_max, b_max : int
        Design delay bounds in samples, ``⌈τmax/Ts⌉`` per channel.
    wu : float, or (m,) for a plant with m > 1 inputs
        Half-width of ``Wu`` (4)/(6), input units (per input: the box of docs/method.md
        §6.1.2, :class:`ncsverify.sim.vector_node.VectorControllerDesign`).
    open_mode_reset : bool
        docs/method.md §6.5: predict from ``x1 := 0`` (frozen) while the measured mode is open.
    kind : str
        The controller kind (:data:`CONTROLLERS`).
    design_piece : int
        The piece of the design reference's steady state (-1: not given).
    dead_zone_band : float
        docs/method.md §6.6: measured states in the spring's dead zone within this band of the
        design piece's boundary are predicted with the design piece (0: off).
    feedback_set : str
        The definition of ``Wx_k`` (a name in
        :data:`~ncsverify.disturbance_pwa.FEEDBACK_SETS`): the controller designs for it and the
        I4 check (:mod:`ncsverify.sim.verification`) checks it.
    switching : SwitchingModels or None
        The plant's discrete PWA model the ``pwa`` set needs (docs/method.md §5.1).
    """

    model: Plant
    Ts_s: float
    Ad: np.ndarray
    Bd: np.ndarray
    fd: np.ndarray
    clf: ClfDesign
    controller: Controller
    a_max: int
    b_max: int
    wu: float | np.ndarray
    open_mode_reset: bool
    kind: str
    design_piece: int = -1
    dead_zone_band: float = 0.0
    feedback_set: str = "paper"
    switching: SwitchingModels | None = None
    _steady: dict[float, SteadyState] = field(default_factory=dict, repr=False, compare=False)
    _models: tuple[np.ndarray, np.ndarray, np.ndarray] = field(init=False, repr=False)
    _gains: FeedbackGains = field(init=False, repr=False)
    _resets: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # Every prediction model the controller can use, fixed offline: each piece as is and
        # with the open-mode reading (x1 frozen, docs/method.md §6.5), with the powers (11) needs.
        n = self.Ad.shape[1]
        _, A_f, B_f, f_f = freeze_state_in_prediction(np.zeros((len(self.Ad), n)), self.Ad,
                                                      self.Bd, self.fd)  # fmt: skip
        models = (np.concatenate([self.Ad, A_f]), np.concatenate([self.Bd, B_f]),
                  np.concatenate([self.fd, f_f]))  # fmt: skip
        object.__setattr__(self, "_models", models)
        object.__setattr__(self, "_gains", feedback_gains(*models, self.b_max))
        object.__setattr__(self, "_resets", bool(np.any(self.model.reset_on_exit)))

    @property
    def rho_v_pieces(self) -> np.ndarray:
        """(P,) contraction factor of ``V`` for each piece in closed loop with the same ``K``,
        or with the piece's witness gain of the switching CLF (docs/method.md §6.1.3) (< 1:
        certified by this ``P``). One LP per row of ``P`` and piece (~0.6 s on the
        drivetrain), so computed when asked for, not by every campaign worker."""
        return certify_pieces(self.clf.P, self.clf.K, list(zip(self.Ad, self.Bd, strict=True)),
                              self.clf.piece_gains)  # fmt: skip

    @property
    def du_max(self) -> float:
        """Rate bound per sample ``uΔ`` of (5), input units."""
        return self.model.constraints.du_max(self.Ts_s)

    def steady_state(self, reference: float) -> SteadyState:
        """Nominal steady state of ``reference`` (docs/method.md §6.3), cached."""
        key = float(reference)
        if key not in self._steady:
            self._steady[key] = self.model.steady_state(key)
        return self._steady[key]

    def steady_table(self, references: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Steady states for a table of references (R, K): ``x_ss`` (R, K, n), ``u_ss`` (R, K)."""
        x_tab, u_tab, index = self.steady_index(references)
        return x_tab[index], u_tab[index]

    def steady_index(self, references: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`steady_table` as tables and indices: the steady states of the distinct
        references, ``x_tab`` (V, n) and ``u_tab`` (V, ...), and each reference's row of them
        (R, K) int64 (for compiled loops that look the states up themselves)."""
        values, inverse = np.unique(references, return_inverse=True)
        states = [self.steady_state(v) for v in values]
        x_tab = np.stack([s.x_ss for s in states])
        u_tab = np.array([s.u_ss for s in states])
        return x_tab, u_tab, inverse.reshape(np.shape(references)).astype(np.int64, copy=False)

    def prediction_inputs(
        self,
        *,
        x_hat: np.ndarray,
        x_known: np.ndarray,
        u_known: np.ndarray,
        k_local: int,
        x_ss: np.ndarray,
    ) -> PredictionInputs:
        """Problem 2's per-sample model and disturbance arrays for the measured state.

        Parameters
        ----------
        x_hat : (R, n)
            Newest measurement received.
        x_known, u_known : (R, N, n), (R, N)
            Window of the measurement and control history the controller holds (NaN where not
            received), ending just before the current step ``k_local`` of the window.
        x_ss : (R, n)
            Steady state of the current reference.

        Returns
        -------
        PredictionInputs
        """
        piece = self.model.piece_of(x_hat)
        frozen = np.zeros(len(piece), dtype=bool)
        if self.open_mode_reset and self._resets:
            # The pieces whose x1 the reset discards (drivetrain: the open clutch, (29)).
            frozen = self.model.reset_on_exit[piece]
            x_hat = self.prediction_state(x_hat, frozen)
        model_piece = piece
        if self.dead_zone_band > 0.0:
            # docs/method.md §6.6: the dead-zone edge is predicted with the certified piece.
            model_piece = self.model.widen_piece(  # type: ignore[attr-defined]
                x_hat, piece, self.design_piece, self.dead_zone_band
            )
        Ad, Bd, fd, gains = self.prediction_model(model_piece, frozen)
        lo, hi = self.feedback_box(model_piece, frozen, Ad, Bd, fd, gains, x_known, u_known,
                                   k_local)  # fmt: skip
        support = w_support_pm(self.clf.P, Bd, self.wu, lo, hi)
        return PredictionInputs(
            x_hat=x_hat, Ad=Ad, Bd=Bd, fd=fd, piece=piece, frozen=frozen, wx_lo=lo, wx_hi=hi,
            w_support=support,
        )  # fmt: skip

    def feedback_box(
        self,
        piece: np.ndarray,
        frozen: np.ndarray,
        Ad: np.ndarray,
        Bd: np.ndarray,
        fd: np.ndarray,
        gains: FeedbackGains,
        x_hist: np.ndarray,
        u_hist: np.ndarray,
        k_local: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The box ``Wx_k`` of :attr:`feedback_set` for R runs: (11) from the history
        (:func:`~ncsverify.disturbance.feedback_box`, the prediction model ``Ad, Bd, fd`` of
        :meth:`prediction_model` with its ``gains``), widened as the set defines. The controller
        (its received history) and the I4 check (the true history) both call this."""
        lo, hi = feedback_box(
            Ad, Bd, fd, x_hist, u_hist, k_local, self.a_max, self.b_max, self.wu, gains=gains
        )
        entry = FEEDBACK_SETS[self.feedback_set]
        if not entry.switching:
            return lo, hi
        model = piece + len(self.Ad) * frozen
        coords = frozen[:, None] & (np.arange(lo.shape[1]) == 0)
        return entry.factory(self.switching, model, lo, hi, x_hist, u_hist, k_local,
                             self.a_max, self.b_max, self.wu, coords)  # fmt: skip

    def prediction_model(
        self, piece: np.ndarray, frozen: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, FeedbackGains]:
        """The model the controller predicts with for measured pieces ``piece`` (R,):
        ``Ad, Bd, fd`` (R, n, n), (R, n), (R, n) and their powers for (11); ``frozen`` (R,)
        selects the open-mode reading (docs/method.md §6.5)."""
        # Models 0..P-1 are the pieces, P..2P-1 the same with x1 frozen.
        model = piece + len(self.Ad) * frozen
        Ad, Bd, fd = self._models[0][model], self._models[1][model], self._models[2][model]
        return Ad, Bd, fd, self._gains.take(model)

    def prediction_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, FeedbackGains]:
        """Every prediction model :meth:`prediction_model` picks from, by model index (piece,
        then ``P + piece`` for the open-mode reading): ``Ad, Bd, fd`` (2P, n, n), (2P, n),
        (2P, n) and their :class:`~ncsverify.disturbance.FeedbackGains` (for compiled loops
        that index them per run themselves)."""
        return (*self._models, self._gains)

    @staticmethod
    def prediction_state(x_hat: np.ndarray, frozen: np.ndarray) -> np.ndarray:
        """The measurement ``x_hat`` (R, n) as the controller predicts from it: ``x1 := 0``
        where ``frozen`` (R,) (the open-mode reading, docs/method.md §6.5)."""
        return np.where(frozen[:, None] & (np.arange(x_hat.shape[1]) == 0), 0.0, x_hat)


def bryson_scales(model: Plant, *, output_tolerance: float) -> tuple[np.ndarray, float] | None:
    """Physical scales of the states and the input for Bryson's-rule LQR weights: the plant's
    own (:meth:`~ncsverify.plant.base.Plant.physical_scales`; drivetrain: docs/method.md §2),
    ``None`` when it knows none (``Q = I``, ``R = 1``; pass ``lqr_x_scale``/``lqr_u_scale``
    instead).

    Parameters
    ----------
    model : Plant
    output_tolerance : float
        Acceptable error of the tracked output, its units (drivetrain: km/h).

    Returns
    -------
    (x_scale (n,), u_scale) or None
    """
    check_positive("controller.settings.lqr_output_tolerance", output_tolerance)
    return model.physical_scales(output_tolerance)


def _lqr_weights(model: Plant, cfg: dict[str, Any]) -> tuple[np.ndarray | None, float]:
    """(Q, R) for the local LQR from the settings (explicit scales win over the plant's)."""
    scales = bryson_scales(model, output_tolerance=float(cfg["lqr_output_tolerance"]))
    x_scale, u_scale = scales if scales is not None else (None, None)
    if cfg["lqr_x_scale"] is not None:
        x_scale = check_array(
            "controller.settings.lqr_x_scale", cfg["lqr_x_scale"], shape=(model.n_x,)
        )
    if cfg["lqr_u_scale"] is not None:
        u_scale = check_positive("controller.settings.lqr_u_scale", cfg["lqr_u_scale"])
    if x_scale is None and u_scale is None:
        return None, 1.0
    x_scale = np.ones(model.n_x) if x_scale is None else x_scale
    return bryson_weights(x_scale, 1.0 if u_scale is None else u_scale)


def _discretize_pieces(plant: Plant, Ts_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ad, Bd, fd) of every piece stacked: docs/method.md §3's exact ZOH (scalar input)."""
    maps = [discretize_zoh(p.A, p.B, p.f, Ts_s) for p in plant.pieces]
    return (np.stack([d.Ad for d in maps]), np.stack([d.Bd[:, 0] for d in maps]),
            np.stack([d.fd for d in maps]))  # fmt: skip


def design_controller(
    model: Plant,
    *,
    Ts_s: float,
    design_reference: float,
    tau_max_sc_s: float,
    tau_max_ca_s: float,
    kind: str = "mpc",
    solver: str = "exact",
    settings: dict[str, Any] | None = None,
    feedback_set: str = "paper",
) -> ControllerDesign:
    """Design the controller node offline (docs/method.md §5, §6.1).

    Parameters
    ----------
    model : Plant
        Nominal plant.
    Ts_s : float
        Sampling period, seconds.
    design_reference : float
        Reference whose steady-state piece the local feedback and ``P`` are designed on
        (drivetrain: a vehicle speed in km/h, e.g. the scenario's target).
    tau_max_sc_s, tau_max_ca_s : float
        Design delay bounds of the sensor→controller and controller→actuator channels, seconds;
        they fix ``b``, ``a`` and hence ``Wu`` and ``Wx`` (4), (6), (11).
    kind : str
        A name in :data:`CONTROLLERS`.
    solver : str
        A name in ``ncsverify.control.problem2.SOLVERS`` (used by kinds with ``solver``).
    settings : dict, optional
        Overrides of the kind's settings (:func:`controller_defaults`; unknown keys are errors
        with a did-you-mean).
    feedback_set : str
        The definition of ``Wx_k``, a name in :data:`~ncsverify.disturbance_pwa.FEEDBACK_SETS`.
    """
    check_positive("Ts_s", Ts_s)
    check_nonnegative("tau_max_sc_s", tau_max_sc_s)
    check_nonnegative("tau_max_ca_s", tau_max_ca_s)
    entry = CONTROLLERS.get("controller.kind", kind)
    options = check_settings("controller.settings", dict(settings or {}), entry.settings)
    cfg = {**settings_defaults(entry.settings), **options}
    if model.n_u > 1:
        # Several inputs: the method of docs/method.md §6.1.2 (ncsverify.sim.vector_node).
        from ncsverify.sim.vector_node import check_vector_assumptions, design_vector_controller

        check_vector_assumptions(model, entry=entry, solver=solver, settings=cfg,
                                 feedback_set=feedback_set)  # fmt: skip
        lqr_q, lqr_r = _lqr_weights(model, cfg)
        mpc_cfg = {**settings_defaults(_MPC_SETTINGS), **cfg}
        return design_vector_controller(
            model, Ts_s=Ts_s, design_reference=design_reference, tau_max_sc_s=tau_max_sc_s,
            tau_max_ca_s=tau_max_ca_s, cfg=mpc_cfg, lqr_q=lqr_q, lqr_r=lqr_r, kind=kind,
            user=None if entry.solver else entry.factory,
        )  # fmt: skip
    Ad, Bd, fd = _discretize_pieces(model, Ts_s)
    steady = model.steady_state(design_reference)
    design_piece = steady.piece
    check_method_assumptions(model, Ad[design_piece], Bd[design_piece])
    lqr_q, lqr_r = _lqr_weights(model, cfg)
    # P's scale matters only to a controller with the CLF constraint; the others keep the
    # campaign default (the same K either way: the scale multiplies P, not the LQR).
    p_scale = cfg.get("P_scale", settings_defaults(_MPC_SETTINGS)["P_scale"])
    clf_entry = CLF_DESIGNS.get("controller.settings.clf", cfg.get("clf", CLF_DESIGNS.default))
    try:
        clf = clf_entry.factory(model, Ad, Bd, steady, lqr_q, lqr_r,
                                {**cfg, "P_scale": float(p_scale)})  # fmt: skip
    except (np.linalg.LinAlgError, ValueError) as exc:  # the Riccati equation has no solution
        raise ConfigError(
            f"controller: the local LQR of the design piece has no solution ({exc}); the "
            f"method needs a stabilising local feedback (docs/method.md §6.1)"
        ) from exc
    except ConfigError as exc:
        raise ConfigError(
            f"controller: no CLF certificate rho_V < 1 found for the design piece ({exc})"
        ) from exc
    band = float(cfg.get("dead_zone_band", 0.0))
    if band > 0.0 and not hasattr(model, "widen_piece"):
        raise ConfigError(
            f"controller.settings.dead_zone_band = {band:g}: the plant has no spring dead zone "
            f"(docs/method.md §6.6 applies to the drivetrain); remove the setting"
        )
    a_max = delay_steps(tau_max_ca_s, Ts_s)
    b_max = delay_steps(tau_max_sc_s, Ts_s)
    c = model.constraints
    wu = float(forward_set(c.u_min, c.u_max, c.du_max(Ts_s), a_max))
    # A user controller's factory also gets the sampling period (ncsverify.usercontrol).
    controller: Controller = entry.factory(clf, {**cfg, "Ts_s": float(Ts_s)}, solver)
    entry_set = FEEDBACK_SETS.get("controller.feedback_set", feedback_set)
    switching = None
    if entry_set.switching:
        switching = _switching_models(model, Ad, Bd, fd)
    design = ControllerDesign(
        model=model, Ts_s=float(Ts_s), Ad=Ad, Bd=Bd, fd=fd, clf=clf,
        controller=controller, a_max=a_max, b_max=b_max, wu=wu,
        open_mode_reset=bool(cfg["open_mode_reset"]), kind=kind, design_piece=design_piece,
        dead_zone_band=band, feedback_set=entry_set.name, switching=switching,
    )  # fmt: skip
    _warm_up(design, design_reference)
    return design


def _switching_models(model: Plant, Ad: np.ndarray, Bd: np.ndarray, fd: np.ndarray
                      ) -> SwitchingModels:
    """The discrete PWA model the ``pwa`` feedback set enumerates (docs/method.md §5.1)."""
    n_pieces = len(Ad)
    meets = getattr(model, "pieces_meeting", None)
    if meets is None:
        # No region test: every piece may be met (sound, and exact for one piece).
        def meets(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
            return np.ones((len(lo), n_pieces), dtype=bool)
    pieces = np.arange(n_pieces)
    return SwitchingModels(
        Ad=Ad, Bd=Bd, fd=fd, zeroed=reset_masks(model.reset, n_pieces, Ad.shape[1]),
        meets=meets, model_piece=np.concatenate([pieces, pieces]),
        model_exact=np.concatenate([np.ones(n_pieces, bool), np.zeros(n_pieces, bool)]),
    )  # fmt: skip


def check_method_assumptions(
    model: Plant, Ad: np.ndarray, Bd: np.ndarray, steady: SteadyState | None = None
) -> None:
    """Refuse, with the reason, a plant the paper's method cannot be designed for
    (docs/method.md §6.1, "Where the method applies").

    ``Ad`` (n, n), ``Bd`` (n,) (or (n, m) for m inputs) are the design piece's ZOH model,
    ``steady`` the design reference's steady state. The method needs a stabilisable design
    piece (the local LQR and the CLF ``V = ||P x||_∞`` with ``ρ_V < 1`` exist only then: every
    mode with ``|λ| ≥ 1`` must be reachable from the inputs, the PBH test), and (when
    ``steady`` is given) a steady state inside the input box and the state bounds (else
    Problem 2 tracks an unreachable target and λ* cannot converge, I6). :func:`design_controller`
    checks the first; a campaign with a user plant is checked for the second when it is read (a
    shipped campaign may aim outside the bounds on purpose, to see I2 fail). What several
    inputs do not support is refused by ``ncsverify.sim.vector_node.check_vector_assumptions``.
    """
    unreachable = unreachable_modes(Ad, Bd)
    if unreachable:
        lam = unreachable[0]
        raise ConfigError(
            f"plant: the design piece's mode λ = {lam:.6g} (|λ| = {abs(lam):.6g} ≥ 1 at Ts) is "
            f"not reachable from the input, so no feedback stabilises it and no CLF "
            f"certificate rho_V < 1 exists (the method's local controller, "
            f"docs/method.md §6.1)"
        )
    if steady is None:
        return
    c = model.constraints
    u_ss, u_lo, u_hi = (np.atleast_1d(v) for v in (steady.u_ss, c.u_min, c.u_max))
    outside = np.flatnonzero((u_ss < u_lo) | (u_ss > u_hi))
    if outside.size:
        i = int(outside[0])
        which = f"input {i + 1}" if u_ss.size > 1 else "the input"
        raise ConfigError(
            f"reference {steady.reference:g}: its steady state needs {which} at u_ss = "
            f"{u_ss[i]:.6g}, outside the input box [{u_lo[i]:g}, {u_hi[i]:g}]; the method "
            f"tracks a steady state the input can hold (docs/method.md §6.3)"
        )
    outside = np.flatnonzero((steady.x_ss < c.x_min) | (steady.x_ss > c.x_max))
    if outside.size:
        i = int(outside[0])
        raise ConfigError(
            f"reference {steady.reference:g}: its steady state has {model.state_names[i]} = "
            f"{steady.x_ss[i]:.6g}, outside the state bounds [{c.x_min[i]:g}, {c.x_max[i]:g}]"
        )


def _warm_up(design: ControllerDesign, reference: float) -> None:
    """Solve one step offline: first calls pay one-time costs (lazy imports, caches, compiled
    kernels) that would otherwise land in the first sample's measured solve time (I7)."""
    ss = design.steady_state(reference)
    x = ss.x_ss[None, :]
    inputs = design.prediction_inputs(
        x_hat=x, x_known=np.full((1, 0, x.shape[1]), np.nan), u_known=np.zeros((1, 0)),
        k_local=0, x_ss=x,
    )  # fmt: skip
    c = design.model.constraints
    step_input = StepInput(
        k=0, x_hat=inputs.x_hat, meas_index=np.array([-1]), reference=np.array([reference]),
        reference_changed=np.array([True]), x_ss=x, u_ss=np.array([ss.u_ss]), Ad=inputs.Ad,
        Bd=inputs.Bd, fd=inputs.fd, u_min=c.u_min, u_max=c.u_max, du_max=design.du_max,
        x_min=c.x_min, x_max=c.x_max, w_support=inputs.w_support,
    )  # fmt: skip
    design.controller.step(design.controller.initial_state(1, ss.u_ss), step_input)
