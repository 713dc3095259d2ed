"""Controllers compared within one campaign (``[controller] kind = {dist = "choice", ...}``).

* The choice is crossed with the design: run 2i and 2i + 1 are scenario i (its design point and
  its delay stream) under the MPC and under the baseline; the delays both controllers meet are
  the same bits, and the same as run i of a campaign with the MPC alone (the delay draw does not
  depend on the controller).
* I5 and I6 (about λ*) are judged on the MPC's runs: checked there, not checked on the
  baseline's, and they still gate.
* The report shows both controllers in one figure.
* The schema's rules: runs a multiple of the compared kinds, no weights, settings every compared
  kind takes.
"""

from __future__ import annotations

import numpy as np
import pytest

from ncsverify.campaign import expand, parse_campaign
from ncsverify.errors import ConfigError
from ncsverify.runner import run_campaign, trace_runs


def _campaign(controller: dict, runs: int = 4, **over) -> dict:
    out = {
        "name": "compare",
        "seed": 11,
        "runs": runs,
        "plant": {"parameters": {"k_s": {"dist": "uniform-relative", "low": -0.1, "high": 0.1}}},
        "network": {
            "design_tau_max_s": 0.017,
            "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.017},
            "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.017},
        },
        "reference": {"kind": "step", "start": 10.0, "end": 15.0, "at_s": 0.2,
                      "duration_s": 1.4},
        "controller": controller,
        "invariants": {"I6": {"window_s": 0.5}, "I6_tracking": {"window_s": 0.5},
                       "I7_latency": {"enabled": False}},
        "keep": {"worst_per_invariant": 0, "random_sample": runs},
    }
    out.update(over)
    return out


BOTH = {"kind": {"dist": "choice", "values": ["mpc", "baseline"]}}


def test_compared_controllers_are_crossed_with_the_design():
    spec = parse_campaign(_campaign(BOTH, runs=6))
    assert spec.controller.kinds == ("mpc", "baseline") and spec.scenarios == 3
    assert spec.sampled_paths() == ("plant.parameters.k_s", "controller.kind")
    runs = expand(spec)
    for i in range(3):
        mpc, base = runs[2 * i], runs[2 * i + 1]
        assert (mpc.controller["kind"], base.controller["kind"]) == ("mpc", "baseline")
        assert mpc.seed_spawn_key == base.seed_spawn_key == (1, i)
        assert {k: v for k, v in mpc.sampled.items() if k != "controller.kind"} == {
            k: v for k, v in base.sampled.items() if k != "controller.kind"
        }
        assert mpc.plant == base.plant and mpc.network == base.network
    # The scenarios are those of the single-controller campaign with as many runs.
    alone = expand(parse_campaign(_campaign({"kind": "mpc"}, runs=3)))
    assert [r.sampled["plant.parameters.k_s"] for r in alone] == [
        r.sampled["plant.parameters.k_s"] for r in runs[::2]
    ]


def test_both_controllers_see_the_same_delay_streams():
    spec = parse_campaign(_campaign(BOTH, runs=4))
    alone = parse_campaign(_campaign({"kind": "mpc"}, runs=2))
    # trace_runs returns the runs grouped by controller design: index them by run.
    frames = {r.index: f for r, f in trace_runs(list(expand(spec)))}
    single = {r.index: f for r, f in trace_runs(list(expand(alone)))}
    for i in range(2):
        mpc, base, ref = frames[2 * i], frames[2 * i + 1], single[i]
        for col in ("tau_sc_s", "tau_ca_s"):
            a, b, c = (f[col].to_numpy() for f in (mpc, base, ref))
            assert np.array_equal(a, b, equal_nan=True) and np.array_equal(a, c, equal_nan=True)
        # ... while the controllers differ: the MPC has λ*, the baseline none.
        assert np.isfinite(mpc["lam"]).any() and not np.isfinite(base["lam"]).any()
    # Different streams do differ (the check above is not vacuous).
    assert not np.array_equal(frames[0]["tau_sc_s"], frames[2]["tau_sc_s"])


def test_clf_invariants_are_judged_on_the_runs_where_they_apply(tmp_path):
    from ncsverify.report import render_report

    spec = parse_campaign(_campaign(BOTH, runs=4))
    outcome = run_campaign(spec, out_dir=tmp_path / "out", progress=False)
    summary = outcome.summary
    assert summary["not_applicable"] == []
    table = outcome.table
    kinds = table["controller.kind"].astype(str).to_numpy()
    assert list(kinds) == ["mpc", "baseline", "mpc", "baseline"]
    for name in ("I5", "I6"):
        passed = table[f"{name}_pass"]
        assert passed[kinds == "baseline"].isna().all()
        assert passed[kinds == "mpc"].notna().all()
        entry = summary["invariants"][name]
        assert entry["checked"] == 2 and entry["gated"] and entry["applicable"]
    assert summary["invariants"]["I1"]["checked"] == 4
    html = render_report(tmp_path / "out", tmp_path / "index.html").read_text(encoding="utf-8")
    section = html[html.index('id="baseline"') : html.index('id="drilldown"')]
    assert "Controllers side by side" in section and "data:image/svg+xml;base64," in section
    assert "kept runs: baseline 2, mpc 2" in section
    assert "baseline-absent" not in section


@pytest.mark.parametrize(
    ("controller", "runs", "message"),
    [
        (BOTH, 5, "runs must be a multiple of 2"),
        ({"kind": {"dist": "choice", "values": ["mpc", "baseline"], "weights": [1, 1]}}, 4,
         "controller.kind.weights"),
        ({**BOTH, "settings": {"rho": 0.9}}, 4, "controller.settings.rho"),
        ({"kind": {"dist": "choice", "values": ["mpc", "mpcc"]}}, 4, "did you mean 'mpc'"),
        ({"kind": "baseline", "solver": "exact"}, 4, "controller.solver"),
    ],
)  # fmt: skip
def test_bad_comparisons_are_refused_naming_the_key(controller, runs, message):
    with pytest.raises(ConfigError, match=message):
        parse_campaign(_campaign(controller, runs=runs))


def test_settings_every_compared_controller_takes_are_accepted():
    spec = parse_campaign(_campaign({**BOTH, "settings": {"lqr_output_tolerance": 2.0}}))
    assert {r.controller["settings"]["lqr_output_tolerance"] for r in expand(spec)} == {2.0}
