"""Delay processes (docs/method.md §4): support, exact distributions (KS), seeding, loss rates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from ncsverify.errors import ConfigError
from ncsverify.network import (
    BernoulliLoss,
    ChannelDelays,
    ConstantDelay,
    DelayProcess,
    GilbertElliottLoss,
    MarkovModulatedDelay,
    TraceReplay,
    TruncatedExponentialDelay,
    TruncatedGammaDelay,
    UniformDelay,
    channel_delays_from_config,
    delay_process_from_config,
    two_state_chain,
)
from ncsverify.testing import delay_sequences

TS = 5e-3
TAU_MAX = 3.4 * TS  # the paper's τmax = 3.4 Ts
ALPHA = 1e-3  # KS / binomial tests at a fixed seed: p-values below this would be a failure

GOOD = UniformDelay(tau_max_s=1e-3)
BAD = UniformDelay(low_s=5e-3, tau_max_s=TAU_MAX)

PROCESSES = {
    "constant": ConstantDelay(delay_s=2e-3),
    "uniform": UniformDelay(tau_max_s=TAU_MAX),
    "uniform_low": UniformDelay(low_s=1e-3, tau_max_s=TAU_MAX),
    "trunc_exp": TruncatedExponentialDelay(scale_s=4e-3, tau_max_s=TAU_MAX, offset_s=0.3e-3),
    "trunc_exp_flat": TruncatedExponentialDelay(scale_s=1.0, tau_max_s=TAU_MAX),
    "trunc_gamma": TruncatedGammaDelay(shape=2.5, scale_s=3e-3, tau_max_s=TAU_MAX, offset_s=0.3e-3),
    "trunc_gamma_tail": TruncatedGammaDelay(shape=0.7, scale_s=0.05, tau_max_s=TAU_MAX),
    "markov": MarkovModulatedDelay(good=GOOD, bad=BAD, p_gb=0.05, p_bg=0.3),
    "bernoulli": BernoulliLoss(inner=UniformDelay(tau_max_s=TAU_MAX), p_loss=0.1),
    "gilbert": GilbertElliottLoss(
        inner=UniformDelay(tau_max_s=TAU_MAX), p_gb=0.02, p_bg=0.25, loss_good=0.01, loss_bad=0.6
    ),
    "trace": TraceReplay(delays_s=[1e-3, 2e-3, math.inf, 4e-3, 3e-3], tau_max_s=TAU_MAX),
}


@pytest.mark.parametrize("name", sorted(PROCESSES))
def test_samples_stay_inside_declared_support(name):
    proc = PROCESSES[name]
    assert isinstance(proc, DelayProcess)
    x = proc.sample(np.random.default_rng(11), 400, 250)
    assert x.shape == (400, 250)
    finite = x[np.isfinite(x)]
    assert finite.size > 0
    assert np.all(finite >= proc.tau_min_s)
    assert np.all(finite <= proc.tau_max_s)
    assert not np.any(np.isnan(x))
    assert not np.any(x == -np.inf)


@pytest.mark.parametrize("name", sorted(PROCESSES))
def test_same_seed_same_samples_and_other_seed_differs(name):
    proc = PROCESSES[name]
    a = proc.sample(np.random.default_rng(5), 30, 40)
    b = proc.sample(np.random.default_rng(5), 30, 40)
    np.testing.assert_array_equal(a, b)
    if name != "constant":
        assert not np.array_equal(a, proc.sample(np.random.default_rng(6), 30, 40))


@pytest.mark.parametrize("name", sorted(PROCESSES))
def test_zero_sizes(name):
    assert PROCESSES[name].sample(np.random.default_rng(0), 0, 7).shape == (0, 7)
    assert PROCESSES[name].sample(np.random.default_rng(0), 3, 0).shape == (3, 0)


def _truncated(dist, lo: float, hi: float):
    """CDF of ``dist`` conditioned on [lo, hi], derived from scipy's (independent of our code)."""
    f_lo, f_hi = dist.cdf(lo), dist.cdf(hi)
    return lambda t: np.clip((dist.cdf(t) - f_lo) / (f_hi - f_lo), 0.0, 1.0)


EXACT_CDFS = {
    "uniform": stats.uniform(loc=0.0, scale=TAU_MAX).cdf,
    "uniform_low": stats.uniform(loc=1e-3, scale=TAU_MAX - 1e-3).cdf,
    # scipy's truncexpon is the exponential conditioned on [0, b·scale]: an independent oracle.
    "trunc_exp": stats.truncexpon(b=(TAU_MAX - 0.3e-3) / 4e-3, loc=0.3e-3, scale=4e-3).cdf,
    "trunc_exp_flat": stats.truncexpon(b=TAU_MAX / 1.0, scale=1.0).cdf,
    "trunc_gamma": _truncated(stats.gamma(a=2.5, loc=0.3e-3, scale=3e-3), 0.3e-3, TAU_MAX),
    "trunc_gamma_tail": _truncated(stats.gamma(a=0.7, scale=0.05), 0.0, TAU_MAX),
}


@pytest.mark.parametrize("name", sorted(EXACT_CDFS))
def test_iid_distribution_matches_exact_cdf(name):
    proc = PROCESSES[name]
    x = proc.sample(np.random.default_rng(2024), 50, 400).ravel()
    assert stats.kstest(x, EXACT_CDFS[name]).pvalue > ALPHA
    # The process's own cdf() agrees with the scipy-derived one.
    grid = np.linspace(proc.tau_min_s - 1e-3, proc.tau_max_s + 1e-3, 101)
    np.testing.assert_allclose(proc.cdf(grid), EXACT_CDFS[name](grid), atol=1e-12)


def test_ks_detects_clipping_instead_of_conditioning():
    # Power check: a clipped exponential (atom at tau_max) must fail the conditioned-CDF test.
    rng = np.random.default_rng(2024)
    clipped = np.minimum(0.3e-3 + rng.exponential(4e-3, 20_000), TAU_MAX)
    assert stats.kstest(clipped, EXACT_CDFS["trunc_exp"]).pvalue < ALPHA


def test_markov_modulated_marginal_is_the_stationary_mixture():
    proc = PROCESSES["markov"]
    pi_bad = proc.p_gb / (proc.p_gb + proc.p_bg)
    # One column across independent runs: i.i.d. draws from the stationary marginal.
    x = proc.sample(np.random.default_rng(7), 20_000, 6)[:, 4]

    def mixture(t):
        return (1 - pi_bad) * GOOD.cdf(t) + pi_bad * BAD.cdf(t)

    assert stats.kstest(x, mixture).pvalue > ALPHA


@pytest.mark.parametrize(("p_gb", "p_bg"), [(0.05, 0.3), (0.9, 0.7), (0.5, 0.5), (1.0, 1.0)])
def test_markov_modulated_transition_frequencies(p_gb, p_bg):
    proc = MarkovModulatedDelay(good=GOOD, bad=BAD, p_gb=p_gb, p_bg=p_bg)
    bad = proc.sample(np.random.default_rng(3), 300, 400) > 2e-3  # disjoint supports: state visible
    prev, nxt = bad[:, :-1].ravel(), bad[:, 1:].ravel()
    from_good = ~prev
    assert stats.binomtest(int(np.sum(nxt[from_good])), int(from_good.sum()), p_gb).pvalue > ALPHA
    assert stats.binomtest(int(np.sum(~nxt[prev])), int(prev.sum()), p_bg).pvalue > ALPHA


def _chain_loop(u: np.ndarray, p_gb: float, p_bg: float, p_bad0: float) -> np.ndarray:
    """Reference: the textbook sequential chain driven by the same uniforms."""
    state = np.empty(u.shape, dtype=bool)
    state[:, 0] = u[:, 0] < p_bad0
    for i in range(1, u.shape[1]):
        threshold = np.where(state[:, i - 1], 1.0 - p_bg, p_gb)
        state[:, i] = u[:, i] < threshold
    return state


@given(
    p_gb=st.floats(min_value=0.0, max_value=1.0),
    p_bg=st.floats(min_value=0.0, max_value=1.0),
    initial=st.sampled_from(["good", "bad", "stationary"]),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
)
def test_vectorised_chain_equals_sequential_loop(p_gb, p_bg, initial, seed):
    if initial == "stationary" and p_gb + p_bg == 0:
        with pytest.raises(ConfigError, match="stationary"):
            two_state_chain(np.random.default_rng(seed), 3, 5, p_gb=p_gb, p_bg=p_bg)
        return
    states = two_state_chain(
        np.random.default_rng(seed), 7, 60, p_gb=p_gb, p_bg=p_bg, initial=initial
    )
    u = np.random.default_rng(seed).random((7, 60))
    p_bad0 = (
        {"good": 0.0, "bad": 1.0}.get(initial)
        if initial != "stationary"
        else (p_gb / (p_gb + p_bg))
    )
    np.testing.assert_array_equal(states, _chain_loop(u, p_gb, p_bg, p_bad0))


def test_bernoulli_loss_fraction():
    proc = PROCESSES["bernoulli"]
    x = proc.sample(np.random.default_rng(8), 200, 500)
    lost = int(np.isinf(x).sum())
    assert stats.binomtest(lost, x.size, proc.p_loss).pvalue > ALPHA
    # Delivered messages keep the inner distribution.
    assert stats.kstest(x[np.isfinite(x)], EXACT_CDFS["uniform"]).pvalue > ALPHA


def test_gilbert_elliott_stationary_loss_rate():
    proc = PROCESSES["gilbert"]
    pi_bad = 0.02 / 0.27
    assert proc.stationary_loss_rate == pytest.approx((1 - pi_bad) * 0.01 + pi_bad * 0.6)
    x = proc.sample(np.random.default_rng(9), 40_000, 8)
    column = np.isinf(x[:, 5])  # independent runs: an exact binomial sample
    assert stats.binomtest(int(column.sum()), column.size, proc.stationary_loss_rate).pvalue > ALPHA
    # Losses are bursty: P(lost | previous lost) well above the stationary rate.
    prev, nxt = np.isinf(x[:, :-1]).ravel(), np.isinf(x[:, 1:]).ravel()
    assert nxt[prev].mean() > 3 * proc.stationary_loss_rate


def test_trace_replay_windows_are_cyclic_and_random():
    trace = np.array([1.0, 2.0, 3.0, math.inf, 5.0]) * 1e-3
    proc = TraceReplay(delays_s=trace)
    assert (proc.tau_min_s, proc.tau_max_s) == (1e-3, 5e-3)
    x = proc.sample(np.random.default_rng(1), 200, 12)
    starts = set()
    for row in x:
        start = int(np.flatnonzero(trace == row[0])[0])
        starts.add(start)
        np.testing.assert_array_equal(row, trace[(start + np.arange(12)) % 5])
    assert starts == set(range(5))
    fixed = TraceReplay(delays_s=trace, random_start=False).sample(np.random.default_rng(1), 3, 5)
    np.testing.assert_array_equal(fixed, np.tile(trace, (3, 1)))


def test_trace_replay_from_times_and_csv(tmp_path):
    proc = TraceReplay.from_times([0.0, 0.005, 0.010], [0.001, float("nan"), 0.0125])
    np.testing.assert_allclose(proc.delays_s, [0.001, math.inf, 0.0025])
    path = tmp_path / "trace.csv"
    path.write_text("send_s,receive_s\n0.0,0.001\n0.005,\n0.010,0.0125\n")
    np.testing.assert_allclose(TraceReplay.from_csv(path).delays_s, [0.001, math.inf, 0.0025])
    only = tmp_path / "delays.csv"
    only.write_text("k,delay_s\n0,0.002\n1,inf\n2,\n3,0.004\n")
    got = TraceReplay.from_csv(only, delay_column="delay_s").delays_s
    np.testing.assert_allclose(got, [0.002, math.inf, math.inf, 0.004])


def test_trace_replay_csv_errors_name_line_and_column(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("send_s,receive_s\n0.0,0.001\n0.005,oops\n")
    with pytest.raises(
        ConfigError, match=r"bad.csv line 3: receive_s must be a number$"
    ):
        TraceReplay.from_csv(path)
    path.write_text("send_s,receive_s\n0.0,0.001\n0.005,0.004\n")
    with pytest.raises(ConfigError, match=r"line 3: receive_s=0.004 is before send_s=0.005"):
        TraceReplay.from_csv(path)
    with pytest.raises(ConfigError, match=r"line 1: no column 'delay'"):
        TraceReplay.from_csv(path, delay_column="delay")


def test_trace_replay_rejects_narrower_support_and_bad_values():
    with pytest.raises(ConfigError, match="tau_max_s must be >= the trace maximum"):
        TraceReplay(delays_s=[1e-3, 4e-3], tau_max_s=3e-3)
    with pytest.raises(ConfigError, match=r"delays_s\[1\] must be >= 0"):
        TraceReplay(delays_s=[1e-3, -1e-3])
    with pytest.raises(ConfigError, match=r"delays_s\[0\]"):
        TraceReplay(delays_s=[float("nan")])


def _write_candump(path, rows):
    path.write_text("".join(f"({t:.6f}) {ch} {cid:03X}#{data}\n" for t, ch, cid, data in rows))


def test_trace_replay_from_candump_log(tmp_path):
    # Frame 0x0C0 seen at the sender's interface (can0) and after a gateway (can1).
    rows = [
        (10.000000, "can0", 0x0C0, "0102"),
        (10.000120, "can0", 0x123, "FF"),  # other traffic, ignored
        (10.000400, "can1", 0x0C0, "0102"),
        (10.005000, "can0", 0x0C0, "0103"),  # never forwarded: lost
        (10.010000, "can0", 0x0C0, "0104"),
        (10.010300, "can1", 0x0C0, "0104"),
        (10.015000, "can0", 0x0C0, "0105"),
        (10.015050, "can1", 0x0C0, "9999"),  # different data: not a match
    ]
    path = tmp_path / "bus.log"
    _write_candump(path, rows)
    proc = TraceReplay.from_can_log(path, can_id=0x0C0, send_channel="can0", receive_channel="can1")
    np.testing.assert_allclose(proc.delays_s, [400e-6, math.inf, 300e-6, math.inf], atol=1e-9)
    with pytest.raises(ConfigError, match="receive_channel='can7'"):
        TraceReplay.from_can_log(path, can_id=0x0C0, send_channel="can0", receive_channel="can7")


def test_trace_replay_from_vector_asc(tmp_path):
    import can

    path = tmp_path / "bus.asc"
    with can.ASCWriter(path) as writer:
        for t, ch, data in [
            (1.0, 1, b"\x01"),
            (1.0007, 2, b"\x01"),
            (1.005, 1, b"\x02"),
            (1.0052, 2, b"\x02"),
        ]:
            writer.on_message_received(
                can.Message(
                    timestamp=t, arbitration_id=0x0D0, data=data, is_extended_id=False, channel=ch
                )
            )
    proc = TraceReplay.from_can_log(path, can_id=0x0D0, send_channel=1, receive_channel=2)
    np.testing.assert_allclose(proc.delays_s, [700e-6, 200e-6], atol=2e-6)


def test_channel_delays_sample_both_channels():
    ch = ChannelDelays(sc=PROCESSES["uniform"], ca=PROCESSES["constant"])
    sc, ca = ch.sample(np.random.default_rng(0), 4, 9)
    assert sc.shape == ca.shape == (4, 9)
    assert np.all(ca == 2e-3)
    with pytest.raises(ConfigError, match="sc must be a DelayProcess"):
        ChannelDelays(sc=3.0, ca=PROCESSES["constant"])


@pytest.mark.parametrize(
    ("config", "expected"),
    [
        ({"kind": "uniform", "tau_max_s": 0.017}, UniformDelay(tau_max_s=0.017)),
        ({"kind": "constant", "delay_s": 0.002}, ConstantDelay(delay_s=0.002)),
        (
            {"kind": "truncated_gamma", "shape": 2, "scale_s": 0.003, "tau_max_s": 0.017},
            TruncatedGammaDelay(shape=2, scale_s=0.003, tau_max_s=0.017),
        ),
        (
            {
                "kind": "markov_modulated",
                "p_gb": 0.1,
                "p_bg": 0.5,
                "good": {"kind": "uniform", "tau_max_s": 0.001},
                "bad": {"kind": "truncated_exponential", "scale_s": 0.004, "tau_max_s": 0.017},
            },
            MarkovModulatedDelay(
                good=UniformDelay(tau_max_s=0.001),
                bad=TruncatedExponentialDelay(scale_s=0.004, tau_max_s=0.017),
                p_gb=0.1,
                p_bg=0.5,
            ),
        ),
        (
            {
                "kind": "gilbert_elliott_loss",
                "p_gb": 0.1,
                "p_bg": 0.5,
                "loss_bad": 0.5,
                "inner": {
                    "kind": "bernoulli_loss",
                    "p_loss": 0.01,
                    "inner": {"kind": "uniform", "tau_max_s": 0.017},
                },
            },
            GilbertElliottLoss(
                inner=BernoulliLoss(inner=UniformDelay(tau_max_s=0.017), p_loss=0.01),
                p_gb=0.1,
                p_bg=0.5,
                loss_bad=0.5,
            ),
        ),
    ],
)
def test_factory_builds_the_same_process(config, expected):
    built = delay_process_from_config(config)
    assert built == expected
    np.testing.assert_array_equal(
        built.sample(np.random.default_rng(1), 3, 4),
        expected.sample(np.random.default_rng(1), 3, 4),
    )


def test_factory_trace_kinds(tmp_path):
    proc = delay_process_from_config({"kind": "trace", "delays_s": [0.001, "inf", 0.003]})
    np.testing.assert_array_equal(proc.delays_s, [0.001, math.inf, 0.003])
    (tmp_path / "t.csv").write_text("delay_s\n0.002\n0.004\n")
    proc = delay_process_from_config(
        {"kind": "trace", "csv": "t.csv", "delay_column": "delay_s", "tau_max_s": 0.01},
        base_dir=tmp_path,
    )
    assert proc.tau_max_s == 0.01


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"tau_max_s": 0.017}, r"delay\.kind is required"),
        ({"kind": "unifrom", "tau_max_s": 0.017}, r"delay\.kind .*got 'unifrom'.*'uniform'"),
        ({"kind": "uniform"}, r"delay\.tau_max_s is required"),
        ({"kind": "uniform", "tau_max_s": -1}, r"delay\.tau_max_s must be > 0, got -1"),
        ({"kind": "uniform", "tau_max": 0.01}, r"unknown key delay\.tau_max .*'tau_max_s'"),
        ({"kind": "uniform", "tau_max_s": "17ms"}, r"delay\.tau_max_s must be a real number"),
        (
            {
                "kind": "bernoulli_loss",
                "p_loss": 0.1,
                "inner": {"kind": "uniform", "tau_max_s": 0.01, "low_s": 0.02},
            },
            r"delay\.inner\.low_s must be <= tau_max_s=0.01, got 0.02",
        ),
        (
            {"kind": "bernoulli_loss", "p_loss": 1.5, "inner": {"kind": "constant", "delay_s": 0}},
            r"delay\.p_loss must lie in \[0.0, 1.0\], got 1.5",
        ),
        ({"kind": "bernoulli_loss", "p_loss": 0.1}, r"delay\.inner is required"),
        (
            {
                "kind": "markov_modulated",
                "p_gb": 0.1,
                "p_bg": 0.1,
                "good": {"kind": "uniform", "tau_max_s": 0.01},
                "bad": {"kind": "x"},
            },
            r"delay\.bad\.kind must be one of",
        ),
        ({"kind": "trace"}, r"delay needs exactly one of 'delays_s' or 'csv'"),
        ("uniform", r"delay must be a table"),
    ],
)
def test_factory_errors_name_key_path_and_value(config, message):
    with pytest.raises(ConfigError, match=message):
        delay_process_from_config(config)


def test_channel_factory():
    ch = channel_delays_from_config(
        {"sc": {"kind": "uniform", "tau_max_s": 0.01}, "ca": {"kind": "constant", "delay_s": 0.0}}
    )
    assert ch.sc == UniformDelay(tau_max_s=0.01)
    with pytest.raises(ConfigError, match=r"delays\.ca\.delay_s must be >= 0"):
        channel_delays_from_config(
            {
                "sc": {"kind": "uniform", "tau_max_s": 0.01},
                "ca": {"kind": "constant", "delay_s": -1},
            }
        )
    with pytest.raises(ConfigError, match=r"delays\.ca is required"):
        channel_delays_from_config({"sc": {"kind": "uniform", "tau_max_s": 0.01}})


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (UniformDelay, {"tau_max_s": 0.0}, "tau_max_s"),
        (TruncatedExponentialDelay, {"scale_s": 0.0, "tau_max_s": 0.01}, "scale_s"),
        (
            TruncatedExponentialDelay,
            {"scale_s": 1.0, "tau_max_s": 0.01, "offset_s": 0.02},
            "offset_s",
        ),
        (TruncatedGammaDelay, {"shape": 50.0, "scale_s": 1.0, "tau_max_s": 0.01}, "tau_max_s"),
        (MarkovModulatedDelay, {"good": GOOD, "bad": "x", "p_gb": 0.1, "p_bg": 0.1}, "bad"),
        (MarkovModulatedDelay, {"good": GOOD, "bad": BAD, "p_gb": 0.0, "p_bg": 0.0}, "stationary"),
        (GilbertElliottLoss, {"inner": GOOD, "p_gb": 0.1, "p_bg": 0.1, "loss_bad": 2}, "loss_bad"),
    ],
)
def test_constructor_validation_names_the_field(cls, kwargs, field):
    with pytest.raises(ConfigError, match=field):
        cls(**kwargs)


@given(delays=delay_sequences(20, TAU_MAX))
def test_reusable_delay_sequence_strategy_replays_inside_support(delays):
    if not np.any(np.isfinite(delays)):
        return
    proc = TraceReplay(delays_s=delays, tau_min_s=0.0, tau_max_s=TAU_MAX, random_start=False)
    x = proc.sample(np.random.default_rng(0), 2, 20)
    np.testing.assert_array_equal(x[0], delays)
    finite = x[np.isfinite(x)]
    assert np.all((finite >= 0.0) & (finite <= TAU_MAX))
