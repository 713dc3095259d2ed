"""The project's own tests of its plant, controller, delay process and invariant, with
ncsverify's conformance checkers.

Run from the project folder: ``python -m pytest tests`` (ncsverify installed, this folder on
``PYTHONPATH`` or the project installed).
"""

from __future__ import annotations

from dcmotor.plant import motor
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify.testing import check_plant


def test_the_nominal_motor_keeps_the_plant_protocol():
    check_plant(motor(), references=(0.0, 20.0))


@settings(max_examples=25, deadline=None)
@given(
    J=st.floats(0.005, 0.02),
    R=st.floats(0.5, 2.0),
    speed=st.floats(-30.0, 30.0),
)
def test_every_motor_in_the_campaigns_range_keeps_the_protocol(J, R, speed):
    # the campaign samples J and R within ±10 %; the property holds well beyond
    check_plant(motor(J=J, R=R), references=(speed,), n_samples=16)


def test_the_controller_and_the_invariant_keep_their_protocols():
    from dcmotor.control import pi
    from dcmotor.invariants import overshoot

    from ncsverify.testing import check_controller, check_invariant

    check_controller(pi(), plant=motor())
    check_invariant(overshoot)


@settings(max_examples=25, deadline=None)
@given(
    frame_s=st.floats(1e-5, 1e-3),
    max_queued=st.integers(0, 40),
    p_busy=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_the_can_link_keeps_the_delay_process_protocol(frame_s, max_queued, p_busy, seed):
    from dcmotor.network import CanLink

    from ncsverify.testing import check_delay_process

    check_delay_process(CanLink(frame_s=frame_s, max_queued=max_queued, p_busy=p_busy),
                        seed=seed)  # fmt: skip
