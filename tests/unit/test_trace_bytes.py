"""The trace-memory estimate the runner sizes its chunks by (``sim.trace.trace_bytes``) covers
what a run's trace really holds, for one input and for several."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ncsverify.campaign import expand, load_campaign
from ncsverify.plant.registry import PLANTS, dimensions
from ncsverify.runner.batch import simulate_group
from ncsverify.sim.trace import trace_bytes

CAMPAIGNS = Path(__file__).resolve().parents[2] / "campaigns"


@pytest.mark.parametrize("name", ["smoke", "user-lti-two-inputs"])
def test_the_estimate_covers_a_runs_arrays(name: str) -> None:
    spec = load_campaign(CAMPAIGNS / f"{name}.toml")
    (run,) = expand(dataclasses.replace(spec, runs=1))
    trace, _, _ = simulate_group([run])
    arrays = (getattr(trace, f.name) for f in dataclasses.fields(trace))
    held = sum(a.nbytes for a in arrays if isinstance(a, np.ndarray))
    n_x, n_u = dimensions(PLANTS[run.plant["kind"]], run.plant.get("model"))
    assert n_u == (2 if name == "user-lti-two-inputs" else 1)
    estimate = trace_bytes(trace.n_steps, n_x, n_u)
    # An estimate to size chunks by: at least what is held, and not more than twice it.
    assert held <= estimate <= 2 * held, (held, estimate)
