"""Network benchmarks: bus-simulation frames per second, delay-process samples per second.

Plain script (``python benchmarks/bench_network.py``); ``run()`` returns the measurements as a
list of ``{"name", "value", "unit"}`` dicts for a common benchmark command. Every figure is the
median over ``repeats`` timed repetitions after one warm-up.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ncsverify.network import (
    BernoulliLoss,
    BusDelayProcess,
    ConstantDelay,
    GilbertElliottLoss,
    Interferer,
    MarkovModulatedDelay,
    TraceReplay,
    TruncatedExponentialDelay,
    TruncatedGammaDelay,
    UniformDelay,
    load_toml,
    response_time_analysis,
    simulate_bus,
)

EXAMPLE = Path(__file__).parents[1] / "ncsverify" / "network" / "data" / "drivetrain_bus.toml"
TAU_MAX_S = 0.017  # the paper's τmax = 3.4 Ts, Ts = 5 ms


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(*, repeats: int = 5, n_runs: int = 1000, n_messages: int = 2000) -> list[dict]:
    """Measure; returns ``[{"name": str, "value": float, "unit": str}, ...]``."""
    results: list[dict] = []
    bus = load_toml(EXAMPLE)
    interferer = Interferer(period_s=1e-3, probability=0.3)
    sim_s = 10.0

    def simulate(queue: str) -> Callable[[], object]:
        return lambda: simulate_bus(
            bus, sim_s, np.random.default_rng(0), interferer=interferer, queue=queue
        )

    n_frames = simulate_bus(bus, sim_s, np.random.default_rng(0), interferer=interferer).n_frames
    for queue in ("priority", "fifo"):
        t = _median_time(simulate(queue), repeats)
        results.append(
            {"name": f"can_bus.simulate[{queue}]", "value": n_frames / t, "unit": "frames/s"}
        )
    t = _median_time(lambda: response_time_analysis(bus), repeats)
    results.append({"name": "can_rta.drivetrain_bus", "value": 1.0 / t, "unit": "analyses/s"})

    rng_trace = np.random.default_rng(1)
    processes = {
        "constant": ConstantDelay(delay_s=2e-3),
        "uniform": UniformDelay(tau_max_s=TAU_MAX_S),
        "truncated_exponential": TruncatedExponentialDelay(scale_s=4e-3, tau_max_s=TAU_MAX_S),
        "truncated_gamma": TruncatedGammaDelay(shape=2.5, scale_s=3e-3, tau_max_s=TAU_MAX_S),
        "markov_modulated": MarkovModulatedDelay(
            good=UniformDelay(tau_max_s=1e-3),
            bad=UniformDelay(low_s=5e-3, tau_max_s=TAU_MAX_S),
            p_gb=0.05,
            p_bg=0.3,
        ),
        "bernoulli_loss": BernoulliLoss(inner=UniformDelay(tau_max_s=TAU_MAX_S), p_loss=0.05),
        "gilbert_elliott_loss": GilbertElliottLoss(
            inner=UniformDelay(tau_max_s=TAU_MAX_S), p_gb=0.02, p_bg=0.25, loss_bad=0.6
        ),
        "trace_replay": TraceReplay(delays_s=rng_trace.uniform(0, TAU_MAX_S, 100_000)),
    }
    n = n_runs * n_messages
    for name, proc in processes.items():
        t = _median_time(
            lambda p=proc: p.sample(np.random.default_rng(2), n_runs, n_messages), repeats
        )
        results.append({"name": f"delays.{name}", "value": n / t, "unit": "samples/s"})
    # The bus-backed process simulates the whole bus per run: far fewer samples per second.
    bus_proc = BusDelayProcess(message_set=bus, message="wheel_speed", interferer=interferer)
    small_runs, small_msgs = 10, 400
    t = _median_time(
        lambda: bus_proc.sample(np.random.default_rng(3), small_runs, small_msgs), repeats
    )
    results.append(
        {"name": "delays.can_bus", "value": small_runs * small_msgs / t, "unit": "samples/s"}
    )
    return results


def main() -> None:
    for row in run():
        print(f"{row['name']:<36} {row['value']:>14.4g} {row['unit']}")


if __name__ == "__main__":
    main()
