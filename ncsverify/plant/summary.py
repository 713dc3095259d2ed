"""Human-readable drivetrain summary for ``python -m ncsverify plant --gear N``.

Lists the pieces and their regions (28), the eigenfrequencies of the linearised stage-2
(closed+, moving) piece with the shuffle mode (docs/method.md §2 validation: ≈ 2.6 Hz in 1st gear,
≈ 3.5 Hz in 2nd) and the steady states at 10 and 30 km/h (docs/method.md §6.3).
"""

from __future__ import annotations

import numpy as np

from ncsverify.errors import ConfigError
from ncsverify.plant.drivetrain import WHEEL_PIECES, Drivetrain
from ncsverify.plant.params import RPM_TO_RAD_S, load_drivetrain_params

__all__ = ["modal_frequencies", "plant_summary", "shuffle_mode"]

SUMMARY_SPEEDS_KMH = (10.0, 30.0)


def modal_frequencies(A: np.ndarray) -> list[tuple[float, float, complex]]:
    """Oscillatory modes of ``A``: [(damped frequency Hz, damping ratio, eigenvalue)], ascending."""
    modes = []
    for lam in np.linalg.eigvals(np.asarray(A, dtype=float)):
        if lam.imag > 1e-9:
            modes.append((lam.imag / (2 * np.pi), -lam.real / abs(lam), complex(lam)))
    return sorted(modes)


def shuffle_mode(plant: Drivetrain) -> tuple[float, float, complex]:
    """The lowest oscillatory mode of the closed+ / moving piece: (Hz, damping ratio, λ)."""
    A = plant.pieces[plant.piece_index("closed+", "moving")].A
    modes = modal_frequencies(A)
    if not modes:
        raise ConfigError("the closed+ piece has no oscillatory mode with these parameters")
    return modes[0]


def _regions(plant: Drivetrain) -> dict[str, str]:
    p = plant.params
    cl = f"ωe > {p.closing_speed_rpm:.0f} rpm"
    return {
        "open": f"ωe ≤ {p.closing_speed_rpm:.0f} rpm (Tc = 0; x1 := 0 on leaving, (29))",
        "closing": f"{cl}, -{p.theta1_coast_rad} ≤ x1 ≤ {p.theta1_drive_rad} rad",
        "closed+": f"{cl}, {p.theta1_drive_rad} < x1 ≤ {p.theta2_drive_rad} rad",
        "closed-": f"{cl}, -{p.theta2_coast_rad} ≤ x1 < -{p.theta1_coast_rad} rad",
        "locked+": f"{cl}, x1 > {p.theta2_drive_rad} rad",
        "locked-": f"{cl}, x1 < -{p.theta2_coast_rad} rad",
        "stuck": f"ωw ≤ 0 and Ts ≤ {p.rolling_torque_nm:.1f} Nm (ω̇w = 0; ωw := 0 on entry)",
        "breakaway": f"ωw ≤ 0 and Ts > {p.rolling_torque_nm:.1f} Nm (rolling dynamics)",
        "moving": "ωw > 0 (rolling resistance and drag act)",
    }


def plant_summary(*, gear: int) -> str:
    """Multi-line summary of the drivetrain in ``gear`` (ConfigError naming ``gear`` if unknown)."""
    plant = Drivetrain(params=load_drivetrain_params(gear=gear))
    p = plant.params
    regions = _regions(plant)
    lines = [
        f"Drivetrain, gear {gear}: g_t = {p.g_t}, g_f = {p.g_f}, total ratio {p.total_ratio:.3f}",
        f"  Je = {p.je_kgm2} kg m², Jt = {p.jt_kgm2:.4f} kg m², Jw = {p.jw_kgm2:.2f} kg m²",
        f"  idle {p.idle_speed_rpm:.0f} rpm, closing {p.closing_speed_rpm:.0f} rpm, "
        f"u in [{p.te_min_nm}, {p.te_max_nm}] Nm, |du/dt| ≤ {p.torque_rate_nm_per_s} Nm/s",
        "",
        f"Modes (27)-(28) and pieces ({len(plant.pieces)} = clutch x wheel):",
    ]
    for mode, names in ((1, ["open"]), (2, ["closing"]), (3, ["closed+", "closed-"]),
                        (4, ["locked+", "locked-"])):  # fmt: skip
        label = names[0].rstrip("+-")
        lines.append(f"  mode {mode} {label}:")
        for name in names:
            lines.append(f"    {name:8s} {regions[name]}")
    lines.append("  wheel regions (crossed with every clutch piece):")
    for name in WHEEL_PIECES:
        lines.append(f"    {name:9s} {regions[name]}")
    freq, zeta, _ = shuffle_mode(plant)
    lines += ["", "Eigenfrequencies of the linearised stage-2 (closed+ / moving) piece:"]
    for f_hz, z, ev in modal_frequencies(plant.pieces[plant.piece_index("closed+")].A):
        lines.append(f"  {f_hz:9.3f} Hz  damping ratio {z:.4f}  λ = {ev.real:.3f} ± {ev.imag:.3f}i")
    lines.append(f"  shuffle mode: {freq:.3f} Hz (damping ratio {zeta:.4f})")
    lines += ["", "Steady states (docs/method.md §6.3), x = (x1 rad, x2 rad, ωe, ωt, ωw rad/s):"]
    for v in SUMMARY_SPEEDS_KMH:
        try:
            ss = plant.steady_state(v)
        except ConfigError as exc:
            lines.append(f"  {v:.0f} km/h: no moving equilibrium in gear {gear}: {exc}")
            continue
        x = ", ".join(f"{value:.6g}" for value in ss.x_ss)
        lines.append(
            f"  {v:.0f} km/h: mode {ss.mode} ({plant.pieces[ss.piece].name}), "
            f"u_ss = {ss.u_ss:.4f} Nm, engine {ss.x_ss[2] / RPM_TO_RAD_S:.0f} rpm, x_ss = ({x})"
        )
    return "\n".join(lines)
