"""Controller latency, measured apart from the evidence.

The results table and the verdict must not depend on the machine or its load, so the solver's
wall time is never recorded during a campaign. Instead, after the runs, a few runs are
re-simulated with a :class:`RecordingController` that keeps every step's inputs
(:mod:`ncsverify.runner.latency`); chosen steps are then re-solved, unbatched, ``repeats`` times
each, and the median (robust to a preempted repeat) and the minimum of each step's times are
reported with the machine they were measured on. A controller step is pure (state in, state
and decision out), so repeating it with the recorded inputs repeats exactly the computation the
loop did (the paper's "< 2 ms per sample" covers building and solving Problem 2).
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from ncsverify.control.base import Controller, ControllerState, DecisionRecord, StepInput

__all__ = ["RecordingController", "StepLatency", "machine_description", "time_steps"]


_Call = tuple[ControllerState, StepInput]


@dataclass(slots=True)
class RecordingController:
    """Wraps a controller and records ``(state, inputs)`` of every step (copies of arrays)."""

    inner: Controller
    calls: list[tuple[ControllerState, StepInput]] = field(default_factory=list)

    def initial_state(self, n_runs: int, u0: float | np.ndarray) -> ControllerState:
        return self.inner.initial_state(n_runs, u0)

    def step(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[ControllerState, DecisionRecord]:
        arrays = ((f.name, getattr(inputs, f.name)) for f in fields(inputs))
        copies: dict[str, Any] = {n: np.array(v) for n, v in arrays if isinstance(v, np.ndarray)}
        self.calls.append((state, replace(inputs, **copies)))
        return self.inner.step(state, inputs)


@dataclass(frozen=True, slots=True, kw_only=True)
class StepLatency:
    """Measured wall time of one controller step (seconds) and why it was chosen."""

    run: int
    step: int
    work: int
    chosen: str  # "largest work" or "random"
    median_s: float
    min_s: float
    repeats: int

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def time_steps(
    controller: Controller,
    calls: Sequence[_Call] | Mapping[int, _Call],
    steps: list[tuple[int, int, str]],
    *,
    run: int,
    repeats: int,
) -> list[StepLatency]:
    """Re-run ``controller.step`` on the recorded inputs of each ``(step, work, chosen)``
    (``calls[step]``: all of a run's recorded calls, or only those of the chosen steps)."""
    out = []
    for k, work, chosen in steps:
        state, inputs = calls[k]
        controller.step(state, inputs)  # warm: the first call of a step pays cache misses
        times = np.empty(repeats)
        for i in range(repeats):
            t0 = time.perf_counter()
            controller.step(state, inputs)
            times[i] = time.perf_counter() - t0
        median, fastest = float(np.median(times)), float(times.min())
        out.append(StepLatency(run=run, step=k, work=int(work), chosen=chosen, median_s=median,
                               min_s=fastest, repeats=repeats))  # fmt: skip
    return out


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_description() -> dict[str, Any]:
    """Where a wall-time figure was measured: host, CPU model, cores, load, Python."""
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {
        "host": platform.node(), "cpu": _cpu_model(), "cores": os.cpu_count(),
        "load_1min": load, "python": platform.python_version(), "platform": platform.platform(),
    }  # fmt: skip
