"""hypothesis strategies over a campaign's declared support, and a check that steers hypothesis
toward violations (re-exported by :mod:`ncsverify.testing`).

:func:`campaign_runs` draws runs the campaign itself could draw (the falsifier's search space:
design dimensions by their inverse CDFs, piecewise-constant delays within each channel's
support, losses where the process loses messages), with the delay sequences stored explicitly.
:func:`check_run` simulates one and reports each invariant's margin to ``hypothesis.target`` as
``-margin`` (hypothesis maximises targets), so hypothesis's targeted phase drives later examples
toward smaller margins, i.e. toward counterexamples, and shrinks a failure it finds::

    from hypothesis import given, settings
    from ncsverify.campaign import load_campaign
    from ncsverify.testing import campaign_runs, check_run

    SPEC = load_campaign("campaigns/smoke.toml")

    @settings(max_examples=50, deadline=None)
    @given(run=campaign_runs(SPEC, segments=8))
    def test_i4_holds(run):
        row = check_run(SPEC, run, ["I4"])
        assert row["I4_pass"] is not False, row["I4_margin"]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from hypothesis import strategies as st

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.falsify.encoding import Segments
from ncsverify.falsify.space import SearchSpace

_SPACES: dict[str, SearchSpace] = {}


def _space(spec: CampaignSpec) -> SearchSpace:
    key = spec.campaign_hash()
    if key not in _SPACES:
        _SPACES[key] = SearchSpace.from_campaign(spec)
    return _SPACES[key]


def campaign_runs(spec: CampaignSpec, *, segments: int = 8) -> st.SearchStrategy[RunSpec]:
    """Runs inside ``spec``'s declared support with ``segments`` piecewise-constant delay
    segments per channel (coordinates 0 and 1, the support's ends, drawn often)."""
    space = _space(spec)
    enc = Segments(space=space, segments=segments)
    coordinate = st.one_of(st.sampled_from([0.0, 1.0]), st.floats(min_value=0.0, max_value=1.0))
    return st.lists(coordinate, min_size=enc.dim, max_size=enc.dim).map(
        lambda z: space.to_run(enc.decode(np.array(z, dtype=float)), 0)
    )


def check_run(
    spec: CampaignSpec,
    run: RunSpec,
    invariants: Sequence[str],
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Simulate ``run`` with the campaign's invariant options; report ``-margin`` of each named
    invariant to ``hypothesis.target`` (label ``"-<name> margin"``); return the results row."""
    from hypothesis import target

    from ncsverify.runner import invariant_options, simulate_runs

    (row,) = simulate_runs([run], options if options is not None else invariant_options(spec))
    for name in invariants:
        margin = row.get(f"{name}_margin")
        if margin is not None and np.isfinite(margin):
            target(-float(margin), label=f"-{name} margin")
    return row
