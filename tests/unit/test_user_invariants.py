"""User invariants: declared with a unit, reduced like the built-ins, checked by
check_invariant, which catches each broken one."""

from __future__ import annotations

import numpy as np
import pytest

from ncsverify.conformance import sample_traces
from ncsverify.errors import ConfigError, ConformanceError
from ncsverify.testing import check_invariant
from ncsverify.userinvariants import UserInvariant, evaluate, user_invariant


@user_invariant(unit="V", label="input headroom to the box")
def headroom(trace, context):
    """Distance of the computed input to the nearer bound of the box."""
    return np.minimum(trace.u - context.u_min, context.u_max - trace.u)


def test_a_user_invariant_is_reduced_like_the_built_ins():
    trace, context, _ = sample_traces(runs=3)
    result = evaluate(headroom, trace, context, tolerance=0.0)
    # oracle: the worst step of each run, by brute force over the samples
    u = trace.u
    step = np.minimum(u - context.u_min, context.u_max - u)
    for r in range(u.shape[0]):
        k = int(np.argmin(step[r]))
        assert result.margin[r] == step[r, k]
        assert result.t_worst_s[r] == pytest.approx(k * trace.Ts_s)
        assert bool(result.passed[r]) == (step[r, k] >= 0)
    assert headroom.unit == "V" and headroom.role == "requirement"
    assert headroom.label == "input headroom to the box"
    check_invariant(headroom)


def test_a_user_invariant_needs_a_unit_and_a_role():
    with pytest.raises(ConfigError, match="unit must be a non-empty string"):
        UserInvariant(name="x", unit="", margins=lambda t, c: t.u)
    with pytest.raises(ConfigError, match="role"):
        UserInvariant(name="x", unit="V", role="wish", margins=lambda t, c: t.u)


_RNG = np.random.default_rng()


@pytest.mark.parametrize(
    ("margins", "words"),
    [
        (lambda t, c: t.u[:, :-1], "must have shape (runs, samples)"),
        (lambda t, c: (t.u > 0).astype(int), "must be floats"),
        (lambda t, c: t.u + _RNG.random(), "nondeterministic"),
        (lambda t, c: t.u + t.u.shape[0], "must not depend on the other runs"),
        (lambda t, c: np.full(t.u.shape, np.nan), "NaN (not applicable) everywhere"),
    ],
)
def test_check_invariant_catches_a_broken_invariant(margins, words):
    broken = UserInvariant(name="broken", unit="V", margins=margins)
    with pytest.raises(ConformanceError, match=r"check_invariant\(broken\)") as info:
        check_invariant(broken)
    assert words in str(info.value)


def test_check_invariant_refuses_a_plain_function():
    with pytest.raises(ConformanceError, match="expected a UserInvariant"):
        check_invariant(lambda t, c: t.u)


INVARIANT_MODULE = '''
import numpy as np
from ncsverify.userinvariants import user_invariant


@user_invariant(unit="V")
def headroom(trace, context):
    """Input headroom to the box."""
    return np.minimum(trace.u - context.u_min, context.u_max - trace.u)


NOT_ONE = 3
'''


def _servo_campaign(invariants):
    return {
        "name": "user-invariant", "seed": 1, "runs": 2, "plant": {"kind": "dc-servo"},
        "network": {"design_tau_max_s": 0.005,
                    "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.005},
                    "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.005}},
        "reference": {"kind": "step", "name": "s", "start": 0.0, "end": 0.5, "at_s": 0.06,
                      "duration_s": 0.2},
        "invariants": invariants,
    }  # fmt: skip


def test_a_campaigns_user_invariant_gets_columns_and_a_gate(tmp_path, monkeypatch):
    from ncsverify.campaign import expand, parse_campaign
    from ncsverify.ci_report import campaign_summary
    from ncsverify.results import results_frame
    from ncsverify.runner import invariant_options, simulate_runs

    (tmp_path / "user_inv_mod.py").write_text(INVARIANT_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = parse_campaign(_servo_campaign(
        {"room": {"check": "user_inv_mod:headroom", "target_p": 0.05}}))  # fmt: skip
    assert [i.name for i in spec.invariants][-1] == "room"
    rows = simulate_runs(list(expand(spec)), invariant_options(spec))
    assert all(row["error"] is None and row["room_margin"] >= 0 for row in rows)
    df = results_frame(rows, sampled_paths=(), invariants=[i.name for i in spec.invariants])
    summary = campaign_summary(df, spec, results_dir=tmp_path)
    room = summary.invariants["room"]
    assert room.gated and room.role == "requirement" and room.violations == 0


@pytest.mark.parametrize(
    ("check", "words"),
    [
        ("user_inv_mod:NOT_ONE", "expected a UserInvariant (@user_invariant), got int"),
        ("user_inv_missing:x", "invariants.room.check = 'user_inv_missing:x': module"),
        (3, "invariants.room.check must be a 'package.module:attribute' string"),
        ("no-such-entry-point", "invariants.room.check = 'no-such-entry-point': expected a "
         "'package.module:attribute' reference or the name of an installed entry point in "
         "group 'ncsverify.invariants'"),
    ],
)
def test_a_bad_user_invariant_names_the_key(tmp_path, monkeypatch, check, words):
    from ncsverify.campaign import parse_campaign

    (tmp_path / "user_inv_mod.py").write_text(INVARIANT_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError) as info:
        parse_campaign(_servo_campaign({"room": {"check": check}}))
    assert words in str(info.value)
