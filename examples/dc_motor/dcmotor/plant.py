"""The DC motor: speed ω (rad/s) and armature current i (A), input the armature voltage (V).

    J ω̇ = k_t i − b ω            L i̇ = −k_e ω − R i + v

with the torque and back-EMF constants equal (SI units, k_t = k_e = k). The campaign names
:func:`motor` (``kind = "dcmotor.plant:motor"``, or ``kind = "dc-motor"`` once the package is
installed: its ``ncsverify.plants`` entry point); its keyword parameters with numeric defaults
are the ones a campaign may sample (``plant.parameters.J``).
"""

from __future__ import annotations

from ncsverify.plant.lti import lti_plant


def motor(
    J: float = 0.01,  # rotor inertia, kg m²
    b: float = 0.005,  # viscous friction, N m s
    k: float = 0.05,  # torque / back-EMF constant, N m/A = V s
    R: float = 1.0,  # armature resistance, Ω
    L: float = 0.1,  # armature inductance, H
):
    """The motor as an ncsverify LTI plant: ±12 V, at most 2400 V/s, current within ±10 A."""
    A = [[-b / J, k / J], [-k / L, -R / L]]
    B = [0.0, 1.0 / L]
    return lti_plant(
        A, B, [1.0, 0.0],
        u_min=-12.0, u_max=12.0, du_max_per_s=2400.0,
        x_min=[-float("inf"), -10.0], x_max=[float("inf"), 10.0],
        state_names=["speed", "current"], state_units=["rad/s", "A"], input_name="voltage",
        input_unit="V",
        output_name="speed", output_unit="rad/s", label="DC motor",
    )  # fmt: skip
