"""Three-inertia piecewise-affine vehicle drivetrain (docs/method.md §2, the paper's (26)–(32)).

States (26): ``x = (x1, x2, ωe, ωt, ωw)`` with x1 = θe − g_t θt (clutch torsion), x2 = θt/g_f − θw
(driveshaft torsion), ωe engine, ωt gearbox output, ωw wheel speed (rad, rad/s); input u = Te (Nm)::

    ẋ1 = ωe − g_t ωt                     ẋ2 = ωt/g_f − ωw
    Je ω̇e = u − Tc − b_e ωe
    Jt ω̇t = g_t Tc − Ts/g_f − b_t ωt
    Jw ω̇w = Ts − (b_w + b_aero) ωw − T_roll           (Jw = wheel inertia + m r_w²)
    Tc = κ(x1) + c_c (ωe − g_t ωt)   in the engaged modes, 0 in the open mode
    Ts = k_s x2 + c_s (ωt/g_f − ωw)

Clutch modes (27)–(28): 1 open (ωe ≤ ωe_closing), 2 closing (−θ1c ≤ x1 ≤ θ1d), 3 closed
(θ1 < |x1| ≤ θ2, split into pieces closed+ and closed−), 4 locked (|x1| > θ2, locked+ / locked−).
κ is the continuous piecewise-linear spring of Fig. 5a (docs/method.md §2 Decision): slope k_c1 up
to θ1, k_c2 up to θ2, the stop stiffness k_c3 = ratio·k_c2 beyond; drive (x1 > 0) and coast (x1 < 0)
sides have their own angles and stiffnesses. Each piece carries the affine offset of κ in ``f``.

Decisions (each also commented in ``drivetrain.toml``):

* **Aerodynamic drag** ½ρCdA v² is not affine; it is folded into the wheel damping as its secant
  through v = 0 and ``aero_secant_speed_kmh`` (default 30 km/h): ``b_aero = ½ρCdA v_a r_w²``.
  Exact at rest and at 30 km/h, passive, and zero at rest (a tangent would push a slow car).
* **Rolling resistance only while moving** (docs/method.md §2 Decision). The wheel has three
  regions, crossed with the six clutch pieces (18 pieces):

  - ``moving``    ωw > 0: T_roll = c0 m g r_w + c1 m g r_w² ωw;
  - ``stuck``     ωw ≤ 0 and Ts ≤ c0 m g r_w: the ground holds the wheel, ω̇w = 0 (static
    friction as in Karnopp's stick–slip model; the ground reaction balances Ts);
  - ``breakaway`` ωw ≤ 0 and Ts > c0 m g r_w: the moving dynamics (the wheel starts to roll).

  The vector field is continuous across stuck/breakaway (ω̇w = 0 at Ts = c0 m g r_w). Entering
  ``stuck`` or ``breakaway`` from another wheel region applies a stop reset ωw := 0 (the wheel
  reached zero speed inside the step), so a vehicle never rolls backwards and a vehicle at rest
  with zero engine torque stays at rest exactly. The model has no reverse driving: a negative Ts
  at rest is held by the ground.
* **Reset (29)**: leaving the open mode (ωe rises above ωe_closing) sets x1 := 0, which always
  lands in ``closing`` (|0| ≤ θ1). The open-mode x1 is meaningless (Tc = 0 there).
* **Idle and closing speed**: idle 800 rpm, ωe_closing 900 rpm (between idle and the 1106 rpm of
  10 km/h in 1st gear); damping b_e, b_t, b_w and the torque rate bound are [E] estimates whose
  reasons are given in ``drivetrain.toml``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ncsverify._validation import check_finite
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import AffinePiece
from ncsverify.plant.base import Constraints, Signals, SteadyState
from ncsverify.plant.params import RPM_TO_RAD_S, DrivetrainParams, load_drivetrain_params

__all__ = ["CLUTCH_PIECES", "WHEEL_PIECES", "Drivetrain", "drivetrain"]

#: Clutch pieces in order; their paper mode numbers (27)–(28) follow.
CLUTCH_PIECES = ("open", "closing", "closed+", "closed-", "locked+", "locked-")
_CLUTCH_MODE = (1, 2, 3, 3, 4, 4)
#: Wheel regions in order (see module docstring).
WHEEL_PIECES = ("stuck", "breakaway", "moving")
_N_WHEEL = len(WHEEL_PIECES)
_OPEN, _CLOSING, _CLOSED_P, _CLOSED_N, _LOCKED_P, _LOCKED_N = range(6)
_STUCK, _BREAKAWAY, _MOVING = range(3)

# piece_of: code 3·(drive thresholds passed) + (coast thresholds passed) -> clutch piece.
_CLUTCH_OF_CODE = np.array([_CLOSING, _CLOSED_N, _LOCKED_N, _CLOSED_P, -1, -1, _LOCKED_P])

# State indices (26).
X1, X2, WE, WT, WW = range(5)


#: The drivetrain's signals in plots: the clutch modes of (27)–(28), docs/method.md §2.
DRIVETRAIN_SIGNALS = Signals(
    output="vehicle speed", output_unit="km/h", input="engine torque", input_unit="Nm",
    mode_names=((1, "open"), (2, "closing"), (3, "closed"), (4, "locked")),
    mode_title="clutch mode (27)–(28)", bound_unit="rad/s",
)  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class Drivetrain:
    """The PWA drivetrain implementing :class:`~ncsverify.plant.base.Plant`.

    Piece index ``p = 3·c + w`` with ``c`` the clutch piece (:data:`CLUTCH_PIECES`) and ``w`` the
    wheel region (:data:`WHEEL_PIECES`); :meth:`piece_index` builds it from names.

    Parameters
    ----------
    params : DrivetrainParams
    """

    params: DrivetrainParams
    n_x: int = field(init=False, default=5)
    n_u: int = field(init=False, default=1)
    state_names: tuple[str, ...] = field(
        init=False, default=("x1_clutch_rad", "x2_shaft_rad", "we_rad_s", "wt_rad_s", "ww_rad_s")
    )
    input_name: str = field(init=False, default="engine_torque_nm")
    pieces: tuple[AffinePiece, ...] = field(init=False)
    mode_of_piece: np.ndarray = field(init=False)
    constraints: Constraints = field(init=False)
    reset_on_exit: np.ndarray = field(init=False)
    _clutch_of_piece: np.ndarray = field(init=False, repr=False)
    _wheel_of_piece: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.params, DrivetrainParams):
            raise ConfigError(f"Drivetrain.params must be DrivetrainParams, got {self.params!r}")
        pieces = []
        modes, clutch_of, wheel_of = [], [], []
        for c, cname in enumerate(CLUTCH_PIECES):
            for w, wname in enumerate(WHEEL_PIECES):
                A, B, f = self._piece_matrices(c, w)
                pieces.append(AffinePiece(A=A, B=B, f=f, name=f"{cname} / {wname}"))
                modes.append(_CLUTCH_MODE[c])
                clutch_of.append(c)
                wheel_of.append(w)
        for name, value in (
            ("mode_of_piece", modes),
            ("_clutch_of_piece", clutch_of),
            ("_wheel_of_piece", wheel_of),
        ):
            array = np.asarray(value, dtype=int)
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "pieces", tuple(pieces))
        # Leaving the open clutch (mode 1) resets x1 := 0 (29).
        open_clutch = self.mode_of_piece == 1
        open_clutch.setflags(write=False)
        object.__setattr__(self, "reset_on_exit", open_clutch)
        p = self.params
        object.__setattr__(
            self,
            "constraints",
            Constraints(
                u_min=p.te_min_nm,
                u_max=p.te_max_nm,
                du_max_per_s=p.torque_rate_nm_per_s,
                # (31)-(32): engine speed between ωe_min and ωe_max, wheel speed in
                # [0, ωw_max]; the torsions are unbounded (x1 grows freely while open).
                x_min=np.array([-np.inf, -np.inf, p.engine_speed_min_rpm * RPM_TO_RAD_S,
                                -np.inf, 0.0]),
                x_max=np.array([np.inf, np.inf, p.engine_speed_max_rpm * RPM_TO_RAD_S,
                                np.inf, p.vehicle_speed_max_kmh / 3.6 / p.r_w_m]),
            ),
        )  # fmt: skip

    # ---------------------------------------------------------------------------------------
    # The spring κ and the affine pieces.
    def _spring_segment(self, c: int) -> tuple[float, float]:
        """(slope Nm/rad, offset Nm) of κ on clutch piece ``c``: κ(x1) = slope·x1 + offset."""
        p = self.params
        if c == _OPEN:
            return 0.0, 0.0
        if c == _CLOSING:
            return p.k_c1, 0.0
        t1d, t2d, t1c, t2c = (p.theta1_drive_rad, p.theta2_drive_rad,
                              p.theta1_coast_rad, p.theta2_coast_rad)  # fmt: skip
        if c == _CLOSED_P:
            return p.k_c2_drive, p.k_c1 * t1d - p.k_c2_drive * t1d
        if c == _CLOSED_N:
            return p.k_c2_coast, -p.k_c1 * t1c + p.k_c2_coast * t1c
        if c == _LOCKED_P:
            at_t2 = p.k_c1 * t1d + p.k_c2_drive * (t2d - t1d)
            return p.k_c3_drive, at_t2 - p.k_c3_drive * t2d
        at_t2 = -(p.k_c1 * t1c + p.k_c2_coast * (t2c - t1c))
        return p.k_c3_coast, at_t2 + p.k_c3_coast * t2c

    def spring_torque(self, x1: np.ndarray) -> np.ndarray:
        """κ(x1) in Nm for clutch torsion ``x1`` (rad), any shape; the engaged-mode spring."""
        x1 = np.asarray(x1, dtype=float)
        p = self.params
        t1d, t2d, t1c, t2c = (p.theta1_drive_rad, p.theta2_drive_rad,
                              p.theta1_coast_rad, p.theta2_coast_rad)  # fmt: skip
        drive = np.where(
            x1 <= t1d,
            p.k_c1 * x1,
            np.where(
                x1 <= t2d,
                p.k_c1 * t1d + p.k_c2_drive * (x1 - t1d),
                p.k_c1 * t1d + p.k_c2_drive * (t2d - t1d) + p.k_c3_drive * (x1 - t2d),
            ),
        )
        coast = np.where(
            x1 >= -t1c,
            p.k_c1 * x1,
            np.where(
                x1 >= -t2c,
                -p.k_c1 * t1c + p.k_c2_coast * (x1 + t1c),
                -p.k_c1 * t1c - p.k_c2_coast * (t2c - t1c) + p.k_c3_coast * (x1 + t2c),
            ),
        )
        return np.where(x1 >= 0, drive, coast)

    def _piece_matrices(self, c: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.params
        je, jt, jw = p.je_kgm2, p.jt_kgm2, p.jw_kgm2
        gt, gf = p.g_t, p.g_f
        A = np.zeros((5, 5))
        B = np.zeros((5, 1))
        f = np.zeros(5)
        # Kinematics of the torsions (26).
        A[X1, WE], A[X1, WT] = 1.0, -gt
        A[X2, WT], A[X2, WW] = 1.0 / gf, -1.0
        # Tc = k x1 + k0 + c_c (ωe − g_t ωt) as a row over x plus a constant.
        tc = np.zeros(5)
        tc0 = 0.0
        if c != _OPEN:
            k, tc0 = self._spring_segment(c)
            tc[X1] = k
            tc[WE], tc[WT] = p.c_c, -p.c_c * gt
        ts = np.zeros(5)
        ts[X2], ts[WT], ts[WW] = p.k_s, p.c_s / gf, -p.c_s
        # Je ω̇e = u − Tc − b_e ωe
        A[WE] = -tc / je
        A[WE, WE] -= p.b_e / je
        B[WE, 0] = 1.0 / je
        f[WE] = -tc0 / je
        # Jt ω̇t = g_t Tc − Ts/g_f − b_t ωt
        A[WT] = (gt * tc - ts / gf) / jt
        A[WT, WT] -= p.b_t / jt
        f[WT] = gt * tc0 / jt
        # Jw ω̇w = Ts − (b_w + b_aero + b_roll) ωw − T_roll0 while rolling; 0 when stuck.
        if w != _STUCK:
            A[WW] = ts / jw
            A[WW, WW] -= (p.b_w + p.aero_damping + p.rolling_damping) / jw
            f[WW] = -p.rolling_torque_nm / jw
        return A, B, f

    # ---------------------------------------------------------------------------------------
    # Plant protocol.
    def piece_index(self, clutch: str, wheel: str = "moving") -> int:
        """Index of the piece named by its clutch piece and wheel region."""
        if clutch not in CLUTCH_PIECES:
            raise ConfigError(f"clutch must be one of {list(CLUTCH_PIECES)}, got {clutch!r}")
        if wheel not in WHEEL_PIECES:
            raise ConfigError(f"wheel must be one of {list(WHEEL_PIECES)}, got {wheel!r}")
        return CLUTCH_PIECES.index(clutch) * _N_WHEEL + WHEEL_PIECES.index(wheel)

    def clutch_of_piece(self, piece: np.ndarray) -> np.ndarray:
        """(R,) piece indices -> (R,) clutch piece indices into :data:`CLUTCH_PIECES`."""
        return self._clutch_of_piece[np.asarray(piece, dtype=int)]

    def wheel_of_piece(self, piece: np.ndarray) -> np.ndarray:
        """(R,) piece indices -> (R,) wheel region indices into :data:`WHEEL_PIECES`."""
        return self._wheel_of_piece[np.asarray(piece, dtype=int)]

    def shaft_torque(self, x: np.ndarray) -> np.ndarray:
        """Ts = k_s x2 + c_s (ωt/g_f − ωw) in Nm, (R, 5) -> (R,)."""
        return _shaft_torque(np.asarray(x, dtype=float), self.params)

    def region_parameters(self) -> dict[str, float]:
        """The parameters the piece boundaries depend on (for stacking runs, see PlantBatch)."""
        return {name: float(getattr(self.params, name)) for name in REGION_PARAMETERS}

    def kernel_regions(self) -> np.ndarray:
        """:meth:`region_parameters` in the order of the compiled sub-stepping kernel
        (:mod:`ncsverify.plant._drivetrain_numba`), (len(REGION_PARAMETERS),)."""
        regions = self.region_parameters()
        return np.array([regions[name] for name in REGION_PARAMETERS])

    def physical_scales(self, output_tolerance: float) -> tuple[np.ndarray, float]:
        """Bryson scales (docs/method.md §2, §6.1): x1 the clutch's stage-2 travel
        ``θ2 − θ1`` (drive side, the range the closed mode spans before the stop); x2 the shaft
        torsion that carries the peak engine torque in this gear, ``Te_max g_t g_f / k_s``; ωw
        the speed tolerance ``output_tolerance/(3.6 r_w)`` (km/h) and ωt, ωe the same tolerance
        through ``g_f`` and ``g_t g_f`` (rigid driveline); the input ``Te_max − Te_min``."""
        p = self.params
        ww = output_tolerance / 3.6 / p.r_w_m
        x_scale = np.array([
            p.theta2_drive_rad - p.theta1_drive_rad,
            p.te_max_nm * p.g_t * p.g_f / p.k_s,
            ww * p.g_t * p.g_f,
            ww * p.g_f,
            ww,
        ])  # fmt: skip
        return x_scale, float(p.te_max_nm - p.te_min_nm)

    def piece_of(self, x: np.ndarray) -> np.ndarray:
        """(R, 5) -> (R,) piece index; regions (28) and the wheel split, total and unique.

        Boundaries: open is ωe ≤ ωe_closing; closing −θ1c ≤ x1 ≤ θ1d; closed+ θ1d < x1 ≤ θ2d;
        locked+ x1 > θ2d (mirrored on the coast side); moving ωw > 0; stuck ωw ≤ 0 and
        Ts ≤ c0 m g r_w; breakaway otherwise.
        """
        return piece_of_regions(np.asarray(x, dtype=float), self.params)

    def pieces_meeting(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(Q, 5) box corners -> (Q, 18) bool: the pieces whose region meets the box ``[lo, hi]``
        (exact: the clutch regions are intervals of x1 and ωe, the wheel's of ωw and the shaft
        torque, linear in x2, ωt, ωw; used by the feedback set across switches,
        docs/method.md §5.1)."""
        return pieces_meeting_regions(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float),
                                      self.params)  # fmt: skip

    def mode_of(self, x: np.ndarray) -> np.ndarray:
        """(R, 5) -> (R,) the paper's mode 1..4 (open, closing, closed, locked)."""
        return self.mode_of_piece[self.piece_of(x)]

    def widen_piece(self, x: np.ndarray, piece: np.ndarray, target: int, band: float) -> np.ndarray:
        """``piece`` (R,) with the closing states within ``band`` rad of ``target``'s clutch
        boundary given to ``target`` (same wheel region): the prediction piece of the
        dead-zone band (docs/method.md §6.6). ``target`` must be a closed piece (closed+:
        the band is ``θ1d − band ≤ x1 ≤ θ1d``; closed−: ``−θ1c ≤ x1 ≤ −θ1c + band``); other
        targets leave ``piece`` unchanged."""
        piece = np.asarray(piece)
        clutch = self.clutch_of_piece(piece)
        target_clutch = int(self.clutch_of_piece(np.array([target]))[0])
        x1 = np.asarray(x, dtype=float)[:, X1]
        p = self.params
        if target_clutch == _CLOSED_P:
            near = x1 >= p.theta1_drive_rad - band
        elif target_clutch == _CLOSED_N:
            near = x1 <= -p.theta1_coast_rad + band
        else:
            return piece
        moved = (clutch == _CLOSING) & near
        return np.where(moved, piece + (target_clutch - _CLOSING) * _N_WHEEL, piece)

    def reset(self, x: np.ndarray, piece_from: np.ndarray, piece_to: np.ndarray) -> np.ndarray:
        """Reset maps on a piece switch, batched: ``x`` (R, 5), pieces (R,) -> new ``x``.

        (29): open -> any engaged piece sets x1 := 0 (the clutch starts closing untwisted).
        Stop: entering the wheel's rest region (stuck / breakaway) from another wheel region
        sets ωw := 0. Callers re-evaluate :meth:`piece_of` on the result.
        """
        x = np.array(x, dtype=float, copy=True)
        c_from = self.clutch_of_piece(piece_from)
        c_to = self.clutch_of_piece(piece_to)
        w_from = self.wheel_of_piece(piece_from)
        w_to = self.wheel_of_piece(piece_to)
        engage = (c_from == _OPEN) & (c_to != _OPEN)
        x[engage, X1] = 0.0
        stop = (w_to != _MOVING) & (w_from != w_to)
        x[stop, WW] = 0.0
        return x

    @property
    def signals(self) -> Signals:
        """Vehicle speed (km/h), engine torque (Nm) and the clutch modes (27)–(28)."""
        return DRIVETRAIN_SIGNALS

    def output(self, x: np.ndarray) -> np.ndarray:
        """(R, 5) -> (R,) vehicle speed in km/h (the tracked quantity)."""
        return self.vehicle_speed_kmh(x)

    def vehicle_speed_kmh(self, x: np.ndarray) -> np.ndarray:
        """(R, 5) -> (R,) vehicle speed ``3.6 r_w ωw`` in km/h."""
        return 3.6 * self.params.r_w_m * np.asarray(x, dtype=float)[:, WW]

    def trace_columns(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """``axle_wrap`` (:meth:`axle_wrap`), the driveline oscillation the report plots."""
        return {"axle_wrap": self.axle_wrap(x)}

    def axle_wrap(self, x: np.ndarray) -> np.ndarray:
        """(R, 5) -> (R,) ``ωe/(g_t g_f) − ωw`` in rad/s (driveline oscillation measure)."""
        x = np.asarray(x, dtype=float)
        return x[:, WE] / self.params.total_ratio - x[:, WW]

    def _spring_inverse(self, torque_nm: float) -> float:
        p = self.params
        if torque_nm >= 0:
            t1, k2, t2, k3, sign = (p.theta1_drive_rad, p.k_c2_drive, p.theta2_drive_rad,
                                    p.k_c3_drive, 1.0)  # fmt: skip
        else:
            t1, k2, t2, k3, sign = (p.theta1_coast_rad, p.k_c2_coast, p.theta2_coast_rad,
                                    p.k_c3_coast, -1.0)  # fmt: skip
        k1 = p.k_c1
        t = abs(torque_nm)
        if t <= k1 * t1:
            return sign * t / k1
        if t <= k1 * t1 + k2 * (t2 - t1):
            return sign * (t1 + (t - k1 * t1) / k2)
        return sign * (t2 + (t - k1 * t1 - k2 * (t2 - t1)) / k3)

    def steady_state(self, reference: float) -> SteadyState:
        """Equilibrium at vehicle speed ``reference`` km/h (docs/method.md §6.3).

        For a speed > 0: the driveline turns rigidly (no slip, ωe = g_t g_f ωw), the shaft
        carries the road load, the clutch the load plus the gearbox loss, and u_ss balances the
        clutch torque plus engine drag; the piece is the engaged piece whose κ segment holds
        that torque, wheel ``moving``. For 0: the idling vehicle at rest (open / stuck, ωe at
        idle, u_ss = b_e ωe_idle); x1 then drifts (``drifting_states == (0,)``, docs/method.md
        §6.5).

        Raises
        ------
        ConfigError
            A negative speed, or one whose engine speed is at or below ωe_closing (the clutch
            would be open, so no moving equilibrium exists in this gear).
        """
        v_kmh = check_finite("reference", reference)
        p = self.params
        if v_kmh < 0:
            raise ConfigError(f"reference must be a speed >= 0 km/h, got {v_kmh}")
        if v_kmh == 0:
            we = p.idle_speed_rad_s
            x = np.array([0.0, 0.0, we, 0.0, 0.0])
            piece = self.piece_index("open", "stuck")
            return SteadyState(x_ss=x, u_ss=p.b_e * we, piece=piece,
                               mode=int(self.mode_of_piece[piece]), reference=v_kmh,
                               drifting_states=(X1,))  # fmt: skip
        ww = v_kmh / 3.6 / p.r_w_m
        wt = p.g_f * ww
        we = p.g_t * wt
        if not we > p.closing_speed_rad_s:
            raise ConfigError(
                f"reference={v_kmh} km/h needs {we / RPM_TO_RAD_S:.0f} rpm in gear {p.gear}, at "
                f"or below the closing speed {p.closing_speed_rpm:.0f} rpm: the clutch would be "
                "open, so there is no moving equilibrium (use a lower gear or a higher speed)"
            )
        ts = (p.b_w + p.aero_damping + p.rolling_damping) * ww + p.rolling_torque_nm
        tc = (ts / p.g_f + p.b_t * wt) / p.g_t
        x = np.array([self._spring_inverse(tc), ts / p.k_s, we, wt, ww])
        u = tc + p.b_e * we
        piece = int(self.piece_of(x[None, :])[0])
        return SteadyState(x_ss=x, u_ss=u, piece=piece, mode=int(self.mode_of_piece[piece]),
                           reference=v_kmh)  # fmt: skip


#: Parameters the region boundaries (28) and the wheel split depend on.
REGION_PARAMETERS = (
    "theta1_drive_rad", "theta2_drive_rad", "theta1_coast_rad", "theta2_coast_rad",
    "closing_speed_rad_s", "rolling_torque_nm", "k_s", "c_s", "g_f",
)  # fmt: skip


def _shaft_torque(x: np.ndarray, p) -> np.ndarray:
    return p.k_s * x[:, X2] + p.c_s * (x[:, WT] / p.g_f - x[:, WW])


def piece_of_regions(x: np.ndarray, p) -> np.ndarray:
    """Piece index of each state from region parameters ``p`` (attributes of
    :data:`REGION_PARAMETERS`, each a float or an (R,) array of per-run values)."""
    x1 = x[:, X1]
    # Arithmetic instead of np.select (this runs once per sub-step): pos/neg count the
    # drive/coast thresholds passed (they exclude each other since θ > 0), code -> piece.
    pos = (x1 > p.theta1_drive_rad).astype(int) + (x1 > p.theta2_drive_rad)
    neg = (x1 < -p.theta1_coast_rad).astype(int) + (x1 < -p.theta2_coast_rad)
    engaged = x[:, WE] > p.closing_speed_rad_s
    clutch = np.where(engaged, _CLUTCH_OF_CODE[3 * pos + neg], _OPEN)
    with np.errstate(over="ignore", invalid="ignore"):
        # Huge finite states may overflow Ts to ±inf (or nan): the comparison still
        # assigns exactly one region (nan -> stuck), keeping piece_of total.
        breakaway = _shaft_torque(x, p) > p.rolling_torque_nm
    wheel = np.where(x[:, WW] > 0.0, _MOVING, np.where(breakaway, _BREAKAWAY, _STUCK))
    return clutch * _N_WHEEL + wheel


def pieces_meeting_regions(lo: np.ndarray, hi: np.ndarray, p) -> np.ndarray:
    """Which pieces' regions (:func:`piece_of_regions`) meet the boxes ``[lo, hi]`` (Q, 5).

    The clutch piece depends on (x1, ωe) and the wheel region on (x2, ωt, ωw), disjoint
    coordinates, so a box meets a piece exactly when it meets both of its regions.
    """
    x1_lo, x1_hi = lo[:, X1], hi[:, X1]
    engaged = hi[:, WE] > p.closing_speed_rad_s
    clutch = np.stack([
        lo[:, WE] <= p.closing_speed_rad_s,  # open
        engaged & (x1_hi >= -p.theta1_coast_rad) & (x1_lo <= p.theta1_drive_rad),  # closing
        engaged & (x1_hi > p.theta1_drive_rad) & (x1_lo <= p.theta2_drive_rad),  # closed+
        engaged & (x1_lo < -p.theta1_coast_rad) & (x1_hi >= -p.theta2_coast_rad),  # closed−
        engaged & (x1_hi > p.theta2_drive_rad),  # locked+
        engaged & (x1_lo < -p.theta2_coast_rad),  # locked−
    ], axis=1)  # fmt: skip
    # The shaft torque k_s x2 + c_s (ωt/g_f − ωw) over the box: a linear function's range.
    centre = _shaft_torque((lo + hi) / 2, p)
    spread = p.k_s * (hi[:, X2] - lo[:, X2]) / 2 + p.c_s * (
        (hi[:, WT] - lo[:, WT]) / (2 * p.g_f) + (hi[:, WW] - lo[:, WW]) / 2
    )
    at_rest = lo[:, WW] <= 0.0
    wheel = np.stack([
        at_rest & (centre - spread <= p.rolling_torque_nm),  # stuck
        at_rest & (centre + spread > p.rolling_torque_nm),  # breakaway
        hi[:, WW] > 0.0,  # moving
    ], axis=1)  # fmt: skip
    return (clutch[:, :, None] & wheel[:, None, :]).reshape(len(lo), -1)


def drivetrain(*, gear: int = 1, overrides: Mapping[str, float] | None = None) -> Drivetrain:
    """Convenience: ``Drivetrain(load_drivetrain_params(gear=gear, overrides=overrides))``."""
    return Drivetrain(params=load_drivetrain_params(gear=gear, overrides=overrides))
