"""The falsifier never leaves the campaign's declared support (every encoding, every optimiser),
and its encodings and shrinker do what they claim, on exact oracles."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify.campaign import load_campaign
from ncsverify.errors import ConfigError
from ncsverify.falsify.encoding import SEGMENT_LEVELS, Bursts, Segments, iid
from ncsverify.falsify.objective import Evaluation
from ncsverify.falsify.optimize import make_optimizer
from ncsverify.falsify.shrink import shrink
from ncsverify.falsify.space import ChannelSupport, SearchSpace, process_support
from ncsverify.network import delay_process_from_config

ROOT = Path(__file__).resolve().parents[2]
# smoke: a sampled parameter and the fidelity; nightly: choices of delay processes (Markov
# modulated with a gap in its support, Bernoulli and Gilbert-Elliott losses), of references;
# tau-sweep: a sampled τmax beyond the design bound.
CAMPAIGNS = ("smoke", "nightly", "tau-sweep")
SPACES = {name: SearchSpace.from_campaign(load_campaign(ROOT / "campaigns" / f"{name}.toml"))
          for name in CAMPAIGNS}  # fmt: skip


def _encodings(space: SearchSpace):
    return [*(Segments(space=space, segments=s) for s in SEGMENT_LEVELS), Bursts(space=space),
            iid(space)]  # fmt: skip


def _largest_bound(config) -> float:
    """The largest number under a ``tau_max_s`` or ``delay_s`` key (or its distribution's top)."""
    best = 0.0
    if isinstance(config, dict):
        for key, value in config.items():
            if key in ("tau_max_s", "delay_s"):
                if isinstance(value, dict):
                    best = max(best, *(float(v) for k, v in value.items() if k in ("high",
                               "value")), *(float(v) for v in value.get("values", [])))  # fmt: skip
                else:
                    best = max(best, float(value))
            else:
                best = max(best, _largest_bound(value))
    elif isinstance(config, list):
        for item in config:
            best = max(best, _largest_bound(item))
    return best


def _check_inside(space: SearchSpace, cand) -> None:
    assert space.contains(cand)
    run = space.to_run(cand, 0)
    spec = space.spec
    # The design values lie in the campaign's own distributions' supports.
    for path, dist in spec.dimensions():
        if path in run.sampled and not path.startswith("network."):
            assert dist.contains(run.sampled[path]), (path, run.sampled[path])
    for c, channel in enumerate(("sensor_to_controller", "controller_to_actuator")):
        table = run.network[channel]
        assert table["kind"] == "trace" and table["random_start"] is False
        process = delay_process_from_config(table, where=channel)  # validates the table
        delays = process.sample(np.random.default_rng(0), 1, len(table["delays_s"]))[0]
        support = space.support(cand.design_u, c)
        assert np.all(support.contains(delays))
        # Independently of ChannelSupport: the chosen option's process declares this support.
        option = space.option(cand.design_u, c)
        spec_channel = spec.network.channel(channel)
        if spec_channel.table is None:
            assert run.sampled[f"network.{channel}"] == spec_channel.labels[option]
        finite = delays[np.isfinite(delays)]
        assert np.all(finite >= support.nominal_s) and np.all(finite <= support.tau_max_s)
        assert support.can_lose or np.all(np.isfinite(delays))
        # Independently of the support model: no delay above the largest bound the campaign
        # file declares for the channel, and losses only under a loss process.
        config = spec_channel.to_config()
        assert np.all(finite <= _largest_bound(config) + 1e-15)
        if not np.all(np.isfinite(delays)):
            label = run.sampled.get(f"network.{channel}", spec_channel.kind)
            assert "loss" in str(label), label


@pytest.mark.parametrize("name", CAMPAIGNS)
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), extreme=st.sampled_from([None, 0.0, 1.0]))
def test_every_candidate_stays_inside_the_support(name, seed, extreme):
    space = SPACES[name]
    rng = np.random.default_rng(seed)
    for enc in _encodings(space):
        z = rng.random(enc.dim) if extreme is None else np.full(enc.dim, extreme)
        _check_inside(space, enc.decode(z))


@pytest.mark.parametrize("optimizer", ["cma", "cross-entropy", "random"])
@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_optimisers_propose_points_of_the_unit_cube(optimizer, seed):
    rng = np.random.default_rng(seed)
    space = SPACES["nightly"]
    enc = Segments(space=space, segments=4)
    opt = make_optimizer(optimizer, dim=enc.dim, rng=rng, population=8)
    for _ in range(4):
        z = opt.ask()
        assert z.shape == (8, enc.dim) and np.all((z >= 0) & (z <= 1))
        # An adversarial objective pushing every coordinate outward.
        opt.tell(z, -np.abs(z - 0.5).sum(axis=1))
        _check_inside(space, enc.decode(z[0]))


def test_support_refuses_what_it_cannot_represent():
    s = ChannelSupport(intervals=((0.0, 0.004), (0.008, 0.017)), loss_rate=0.0)
    assert not s.contains(np.array([0.006]))[0] and not s.contains(np.array([math.inf]))[0]
    assert not s.contains(np.array([0.0171]))[0] and s.contains(np.array([0.008]))[0]
    # u maps onto both intervals, never into the gap.
    assert np.all(s.contains(s.delay(np.linspace(0, 1, 1001))))
    with pytest.raises(ConfigError, match="trace"):
        process_support({"kind": "trace", "delays_s": [0.001]}, "network.sensor_to_controller")
    with pytest.raises(ConfigError, match="initial"):
        process_support(
            {"kind": "markov_modulated", "p_gb": 0.1, "p_bg": 0.1, "initial": "good",
             "good": {"kind": "constant", "delay_s": 0.0},
             "bad": {"kind": "constant", "delay_s": 0.01}}, "x",
        )  # fmt: skip
    assert process_support(
        {"kind": "bernoulli_loss", "p_loss": 0.1, "inner": {"kind": "uniform", "tau_max_s": 0.01}},
        "x",
    ) == (((0.0, 0.01),), 0.1)


def test_refinement_is_an_exact_warm_start():
    space = SPACES["nightly"]
    rng = np.random.default_rng(3)
    enc = Segments(space=space, segments=4)
    z = rng.random(enc.dim)
    for _ in range(4):
        finer, z2 = enc.refine(z)
        a, b = enc.decode(z), finer.decode(z2)
        assert np.array_equal(a.delay_u, b.delay_u) and np.array_equal(a.lost, b.lost)
        assert np.array_equal(a.design_u, b.design_u)
        enc, z = finer, z2


class _Oracle:
    """A problem whose "simulation" is a known rule: violated iff the sensor channel's message
    50 has delay coordinate ≥ 0.3 and message 80 is also delayed (≥ 0.1): the minimal
    counterexample has exactly these two off-nominal messages."""

    def __init__(self, space):
        self.space = space
        self.simulations = 0

    def evaluate(self, cands, first_index):
        out = []
        for i, c in enumerate(cands):
            self.simulations += 1
            hit = c.delay_u[0, 50] >= 0.3 and c.delay_u[0, 80] >= 0.1
            score = -1.0 if hit else 1.0
            run = self.space.to_run(c, first_index + i)
            violated = ("I4",) if hit else ()
            out.append(Evaluation(candidate=c, run=run, row={}, score=score, violated=violated))
        return out


def test_shrinker_finds_the_minimal_counterexample_of_an_oracle():
    space = SPACES["smoke"]
    oracle = _Oracle(space)
    rng = np.random.default_rng(0)
    cand = iid(space).decode(np.concatenate([rng.random(space.n_dims), 0.4 + 0.6 * rng.random(
        iid(space).dim - space.n_dims)]))  # fmt: skip
    (found,) = oracle.evaluate([cand], 0)
    assert found.falsified
    taken = [1]

    def next_index(n):
        taken[0] += n
        return taken[0] - n

    result = shrink(oracle, found, next_index=next_index, budget=2000)
    shrunk = result.shrunk.candidate
    assert result.shrunk.falsified
    assert result.off_nominal_after == 2 and result.off_nominal_before == 2 * space.n_messages
    off = np.argwhere(shrunk.delay_u > 0)
    assert off.tolist() == [[0, 50], [0, 80]]
    # Bisection moved both values toward nominal, to within the grid of the thresholds.
    assert 0.3 <= shrunk.delay_u[0, 50] < 0.45 and 0.1 <= shrunk.delay_u[0, 80] < 0.25
    assert result.simulations == oracle.simulations - 1  # everything but the search's run
    # Plant parameter k_s went back to nominal (δ = 0).
    k = [d.path for d in space.dims].index("plant.parameters.k_s")
    assert shrunk.design_u[k] == space.dims[k].nominal_u


def test_a_guarantee_violated_without_its_assumption_is_no_counterexample():
    from ncsverify.falsify.objective import ASSUMPTION_PENALTY, ERROR_SCORE, score_row

    held = {"outcome": "fail", "I4_margin": -0.2, "I4_pass": False, "I9_margin": 0.001,
            "I9_pass": True}  # fmt: skip
    broken = {**held, "I9_margin": -0.004, "I9_pass": False}
    assert score_row(held, ("I4",)) == (-0.2, ("I4",))
    score, violated = score_row(broken, ("I4",))
    assert violated == () and score >= ASSUMPTION_PENALTY
    # The assumption itself as the target: its violation is a counterexample.
    assert score_row(broken, ("I9",)) == (-0.004, ("I9",))
    assert score_row({"outcome": "error"}, ("I4",)) == (ERROR_SCORE, ())
    # Not applicable (NaN) is no evidence either way.
    assert score_row({"outcome": "pass", "I5_margin": math.nan, "I5_pass": None}, ("I5",)) == (
        ERROR_SCORE, ())  # fmt: skip
