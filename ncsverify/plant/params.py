"""Drivetrain parameters: a validated frozen dataclass and its loader from ``drivetrain.toml``.

The defaults and the source of every value (or the reason for an [E] estimate) live in
``ncsverify/plant/drivetrain.toml`` (package data). Users override any field by name, in code
(``load_drivetrain_params(overrides={...})``) or from a campaign file (the same mapping).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

from ncsverify._validation import (
    check_finite,
    check_int,
    check_known_keys,
    check_nonnegative,
    check_positive,
)
from ncsverify.errors import ConfigError

__all__ = ["DrivetrainParams", "available_gears", "load_drivetrain_params"]

RPM_TO_RAD_S = 2.0 * math.pi / 60.0

_POSITIVE = (
    "je_kgm2", "jt_base_kgm2", "j_wheel_kgm2", "mass_kg", "r_w_m", "g_t", "g_f",
    "k_c1", "theta1_drive_rad", "theta1_coast_rad", "k_c2_drive",
    "k_c2_coast", "theta2_drive_rad", "theta2_coast_rad", "k_s", "torque_rate_nm_per_s",
    "engine_speed_max_rpm", "idle_speed_rpm", "closing_speed_rpm", "vehicle_speed_max_kmh",
    "gravity_m_s2",
)  # fmt: skip
_NONNEGATIVE = (
    "j_gear_kgm2", "c_c", "c_s", "b_e", "b_t", "b_w", "roll_c0", "roll_c1_s_per_m", "drag_cd",
    "frontal_area_m2", "air_density_kg_m3", "aero_secant_speed_kmh", "engine_speed_min_rpm",
)  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class DrivetrainParams:
    """Parameters of the three-inertia PWA drivetrain (docs/method.md §2), one gear.

    Units: inertias kg m², stiffnesses ``k_*`` Nm/rad (clutch values at the clutch, i.e. per rad
    of x1 = θe − g_t θt), dampings ``c_*``/``b_*`` Nm s/rad (``b_e`` at the engine, ``b_t`` at the
    gearbox output θt, ``b_w`` at the wheels), angles rad, speeds as named. See
    ``drivetrain.toml`` for the meaning and source of each field.
    """

    gear: int
    je_kgm2: float
    jt_base_kgm2: float
    j_gear_kgm2: float
    j_wheel_kgm2: float
    mass_kg: float
    r_w_m: float
    g_t: float
    g_f: float
    k_c1: float
    theta1_drive_rad: float
    theta1_coast_rad: float
    k_c2_drive: float
    k_c2_coast: float
    theta2_drive_rad: float
    theta2_coast_rad: float
    stop_stiffness_ratio: float
    c_c: float
    k_s: float
    c_s: float
    b_e: float
    b_t: float
    b_w: float
    roll_c0: float
    roll_c1_s_per_m: float
    gravity_m_s2: float
    drag_cd: float
    frontal_area_m2: float
    air_density_kg_m3: float
    aero_secant_speed_kmh: float
    te_max_nm: float
    te_min_nm: float
    torque_rate_nm_per_s: float
    engine_speed_max_rpm: float
    engine_speed_min_rpm: float
    idle_speed_rpm: float
    closing_speed_rpm: float
    vehicle_speed_max_kmh: float

    def __post_init__(self) -> None:
        check_int("DrivetrainParams.gear", self.gear, minimum=1)
        for f in dataclasses.fields(self):
            if f.name == "gear":
                continue
            value = check_finite(f"DrivetrainParams.{f.name}", getattr(self, f.name))
            object.__setattr__(self, f.name, value)
        for name in _POSITIVE:
            check_positive(f"DrivetrainParams.{name}", getattr(self, name))
        for name in _NONNEGATIVE:
            check_nonnegative(f"DrivetrainParams.{name}", getattr(self, name))
        for side in ("drive", "coast"):
            t1 = getattr(self, f"theta1_{side}_rad")
            t2 = getattr(self, f"theta2_{side}_rad")
            if not t2 > t1:
                raise ConfigError(
                    f"DrivetrainParams.theta2_{side}_rad must exceed theta1_{side}_rad={t1} "
                    f"(stage 2 ends after stage 1), got {t2}"
                )
        if self.stop_stiffness_ratio < 1.0:
            raise ConfigError(
                "DrivetrainParams.stop_stiffness_ratio must be >= 1 (the stop is stiffer than "
                f"stage 2), got {self.stop_stiffness_ratio}"
            )
        if not self.te_max_nm > self.te_min_nm:
            raise ConfigError(
                f"DrivetrainParams.te_max_nm must exceed te_min_nm={self.te_min_nm}, "
                f"got {self.te_max_nm}"
            )
        if not self.idle_speed_rpm < self.closing_speed_rpm < self.engine_speed_max_rpm:
            raise ConfigError(
                "DrivetrainParams.closing_speed_rpm must lie strictly between idle_speed_rpm="
                f"{self.idle_speed_rpm} and engine_speed_max_rpm={self.engine_speed_max_rpm}, "
                f"got {self.closing_speed_rpm}"
            )
        if not self.engine_speed_min_rpm < self.engine_speed_max_rpm:
            raise ConfigError(
                "DrivetrainParams.engine_speed_min_rpm must be below engine_speed_max_rpm="
                f"{self.engine_speed_max_rpm}, got {self.engine_speed_min_rpm}"
            )

    # Derived quantities (SI). ---------------------------------------------------------------
    @property
    def jt_kgm2(self) -> float:
        """Transmission inertia at θt: ``jt_base_kgm2 + j_gear_kgm2``."""
        return self.jt_base_kgm2 + self.j_gear_kgm2

    @property
    def jw_kgm2(self) -> float:
        """Lumped wheel inertia ``j_wheel + m r_w²`` (docs/method.md §2)."""
        return self.j_wheel_kgm2 + self.mass_kg * self.r_w_m**2

    @property
    def total_ratio(self) -> float:
        """``g_t · g_f``: engine speed over wheel speed when everything is locked."""
        return self.g_t * self.g_f

    @property
    def closing_speed_rad_s(self) -> float:
        return self.closing_speed_rpm * RPM_TO_RAD_S

    @property
    def idle_speed_rad_s(self) -> float:
        return self.idle_speed_rpm * RPM_TO_RAD_S

    @property
    def k_c3_drive(self) -> float:
        """Stop stiffness beyond θ2 on the drive side, Nm/rad."""
        return self.stop_stiffness_ratio * self.k_c2_drive

    @property
    def k_c3_coast(self) -> float:
        return self.stop_stiffness_ratio * self.k_c2_coast

    @property
    def rolling_torque_nm(self) -> float:
        """Static part of the rolling resistance at the wheel, ``c0 m g r_w`` (Nm)."""
        return self.roll_c0 * self.mass_kg * self.gravity_m_s2 * self.r_w_m

    @property
    def rolling_damping(self) -> float:
        """Speed-proportional rolling resistance at the wheel, ``c1 m g r_w²`` (Nm s/rad)."""
        return self.roll_c1_s_per_m * self.mass_kg * self.gravity_m_s2 * self.r_w_m**2

    @property
    def aero_damping(self) -> float:
        """Secant of the quadratic drag through 0 and ``aero_secant_speed_kmh``, at the wheel.

        ``½ ρ Cd A v_a r_w²`` in Nm s/rad, so that ``F r_w = aero_damping · ωw`` equals the
        quadratic drag at ωw = 0 and at v = v_a.
        """
        v_a = self.aero_secant_speed_kmh / 3.6
        return (
            0.5
            * self.air_density_kg_m3
            * self.drag_cd
            * self.frontal_area_m2
            * v_a
            * (self.r_w_m**2)
        )

    def engine_speed_at_kmh(self, speed_kmh: float) -> float:
        """Engine speed (rad/s) with the whole driveline locked at ``speed_kmh``."""
        return speed_kmh / 3.6 / self.r_w_m * self.total_ratio


@cache
def _defaults() -> dict[str, Any]:
    text = resources.files("ncsverify.plant").joinpath("drivetrain.toml").read_text("utf-8")
    return tomllib.loads(text)


def available_gears() -> tuple[int, ...]:
    """Gear numbers with shipped ratios and inertias (1-based)."""
    return tuple(range(1, len(_defaults()["gears"]["g_t"]) + 1))


def load_drivetrain_params(
    *, gear: int = 1, overrides: Mapping[str, float] | None = None
) -> DrivetrainParams:
    """Defaults from ``drivetrain.toml`` for ``gear``, with ``overrides`` applied by field name.

    Raises
    ------
    ConfigError
        Unknown gear (message names ``gear``), unknown override key (with a did-you-mean hint),
        or any invalid value (names the field and value).
    """
    if isinstance(gear, bool) or not isinstance(gear, int) or gear not in available_gears():
        raise ConfigError(f"gear must be one of {list(available_gears())}, got {gear!r}")
    data = _defaults()
    values: dict[str, Any] = dict(data["drivetrain"])
    values["g_t"] = data["gears"]["g_t"][gear - 1]
    values["j_gear_kgm2"] = data["gears"]["j_gear_kgm2"][gear - 1]
    known = [f.name for f in dataclasses.fields(DrivetrainParams) if f.name != "gear"]
    if overrides:
        check_known_keys("drivetrain", overrides, known)
        values.update(overrides)
    return DrivetrainParams(gear=gear, **values)
