"""Property tests over random valid campaigns (strategies from ncsverify.testing)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify.campaign import expand, expand_one, parse_campaign, sample_design
from ncsverify.campaign.distributions import parse_distribution
from ncsverify.errors import ConfigError
from ncsverify.testing import bad_campaign_mutations, campaign_specs, distributions


@settings(max_examples=40)
@given(mapping=campaign_specs())
def test_valid_campaigns_expand_deterministically_within_support(mapping):
    spec = parse_campaign(mapping)
    runs = expand(spec)
    assert len(runs) == spec.runs
    assert runs == expand(parse_campaign(mapping))
    dims = dict(spec.dimensions())
    for run in runs:
        assert set(run.sampled) == set(dims)
        for path, value in run.sampled.items():
            assert dims[path].contains(value), (path, value)
    i = spec.runs // 2
    assert expand_one(spec, i) == runs[i]


@given(table=distributions(), u=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20))
def test_ppf_is_monotone_and_in_support(table, u):
    dist = parse_distribution("x", table)
    u = np.sort(np.asarray(u))
    values = dist.ppf(u).astype(float)
    assert np.all(np.isfinite(values))
    assert all(dist.contains(v) for v in values)
    if table["dist"] != "choice" or len(table["values"]) == 1 or table.get("weights") is None:
        order = np.asarray(table["values"], float) if table["dist"] == "choice" else None
        if order is None or np.all(np.diff(order) > 0):
            assert np.all(np.diff(values) >= 0)


@given(table=distributions(low=1e-4, high=0.05, positive=True))
def test_positive_distributions_are_accepted_for_tau_max(table):
    from ncsverify.campaign.strategies import minimal_campaign

    m = minimal_campaign()
    m["network"]["sensor_to_controller"]["tau_max_s"] = table
    spec = parse_campaign(m)
    for run in expand(spec):
        assert run.network["sensor_to_controller"]["tau_max_s"] > 0


@given(mutation=bad_campaign_mutations(), base=campaign_specs())
def test_mutations_of_random_campaigns_name_the_key(mutation, base):
    label, mutate, key = mutation
    try:
        bad = mutate(base)
    except KeyError:
        return  # the mutation targets a key this random campaign does not have
    # On a random base two mutations can be harmless: a grid base has no ``runs`` to disagree
    # with, and "empty grid" only empties the plant parameters (other dimensions may remain).
    harmless = ("grid runs disagree", "empty grid")
    try:
        parse_campaign(bad)
    except ConfigError as exc:
        assert key in str(exc), (label, str(exc))
    else:
        assert label in harmless, label


def test_sample_design_shapes():
    from ncsverify.campaign.strategies import minimal_campaign

    spec = parse_campaign(minimal_campaign())
    table = sample_design(spec)
    assert table.unit.shape == (spec.runs, 1) and table.paths == ("plant.parameters.k_s",)
