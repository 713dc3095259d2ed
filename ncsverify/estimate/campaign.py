"""``ncsverify estimate``: a rare-violation probability of one invariant of a campaign.

The limit state of a point ``u`` of the campaign's unit cube (:mod:`ncsverify.estimate.inputs`)
is the invariant's margin on the run built from ``u`` plus its tolerance, so ``g < 0`` is
exactly the runner's "violated" (``margin < −tolerance``, docs/method.md §8). The estimand is the
probability that a run of the campaign violates the invariant, under the campaign's own
distributions and without conditioning on the invariant's assumptions (a guarantee violated on a
run where one of its assumptions failed counts).

Every evaluated point is simulated as a campaign run and written like one (``chunks/``, the run
carrying its delay sequences explicitly, so ``replay DIR --run N`` re-simulates it exactly), with
``evaluations.parquet`` beside it: per run the stage or level, the margin, the log likelihood
ratio (the importance weight), whether a subset move was accepted, and the tilt it was drawn
with. ``estimate.json`` holds the estimate, its interval and diagnostics, the stages or levels
and the failing runs, the most likely first; ``estimate.html`` shows them.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ncsverify._validation import check_choice, check_in_range, check_int, check_positive
from ncsverify.campaign.schema import CampaignSpec
from ncsverify.errors import ConfigError
from ncsverify.estimate.core import (
    FAMILIES,
    METHODS,
    Estimate,
    cross_entropy,
    subset_simulation,
)
from ncsverify.estimate.inputs import InputModel

EXIT_REPORTED = 0
EXIT_REFUSED = 3
EXIT_ERRORED = 4
EVALUATIONS_FILE = "evaluations.parquet"
ESTIMATE_FILE = "estimate.json"
TRACES_DIR = "traces"
_MAX_BATCH_MESSAGES = 250_000
# Failing runs listed in estimate.json and the page, the most likely first.
_LISTED_FAILURES = 20


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimateSettings:
    """What ``estimate`` is asked for (the CLI flags), checked on construction."""

    invariant: str
    method: str = "cross-entropy"
    budget: int = 20_000
    target_cov: float = 0.3
    seed: int | None = None
    per_stage: int = 1000
    tilt: str = "normal"
    segments: int = 8
    p0: float = 0.1
    confidence: float = 0.95
    jobs: int = 1

    def __post_init__(self) -> None:
        from ncsverify.campaign.schema import INVARIANT_NAMES

        check_choice("--invariant", self.invariant, INVARIANT_NAMES)
        check_choice("--method", self.method, METHODS)
        check_int("--budget", self.budget, minimum=20)
        check_positive("--target-cov", self.target_cov)
        if self.seed is not None:
            check_int("--seed", self.seed, minimum=0)
        check_int("--per-stage", self.per_stage, minimum=10)
        check_choice("--tilt", self.tilt, FAMILIES)
        check_int("--segments", self.segments, minimum=1)
        check_in_range("--p0", self.p0, 0.0, 0.5, closed=False)
        check_in_range("--confidence", self.confidence, 0.0, 1.0, closed=False)
        check_int("--jobs", self.jobs, minimum=1)
        if self.budget < 2 * self.per_stage:
            raise ConfigError(
                f"--budget must be at least twice --per-stage={self.per_stage} (one stage and a "
                f"final sample), got {self.budget}"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimateOutcome:
    """The estimate, where it was written, and the exit code it maps to."""

    estimate: Estimate
    out_dir: Path
    exit_code: int
    n_errored: int
    summary: dict[str, Any]


class _CampaignLimitState:
    """Points -> the invariant's margin + tolerance; every batch simulated and written."""

    def __init__(
        self,
        model: InputModel,
        invariant: str,
        options: dict[str, dict[str, Any]],
        out: Path,
        sampled_paths: Sequence[str],
        jobs: int,
    ) -> None:
        from ncsverify.invariants import resolve_options

        self.model, self.invariant, self.options, self.out = model, invariant, options, out
        self.sampled_paths = list(sampled_paths)
        self.tolerance = float(resolve_options(options)[invariant]["tolerance"])
        self.jobs = jobs
        # Runs built, simulated and written at a time: bounds the memory their explicit delay
        # tables and traces take (a batch of the estimator may be thousands of runs).
        self.max_batch = max(_MAX_BATCH_MESSAGES // max(1, model.n_messages), 2 * jobs)
        self.count = 0
        self.n_errored = 0
        self.errors: list[str] = []
        self.chunk = 0

    def __call__(self, u: np.ndarray) -> np.ndarray:
        return np.concatenate(
            [self._batch(u[i : i + self.max_batch]) for i in range(0, u.shape[0], self.max_batch)]
        )

    def _batch(self, u: np.ndarray) -> np.ndarray:
        from ncsverify.results import results_frame, write_chunk

        runs = self.model.runs(u, self.count)
        self.count += len(runs)
        rows = self._simulate(runs)
        write_chunk(self.out, self.chunk, results_frame(rows, sampled_paths=self.sampled_paths))
        self.chunk += 1
        column = f"{self.invariant}_margin"
        margins = np.empty(len(rows))
        for i, row in enumerate(rows):
            if row.get("error") is not None:
                self.n_errored += 1
                if len(self.errors) < 3:
                    self.errors.append(str(row["error"]).strip().splitlines()[-1][:200])
            value = row.get(column)
            margins[i] = math.nan if value is None or row.get("error") else float(value)
        return margins + self.tolerance

    def _simulate(self, runs: list[Any]) -> list[dict[str, Any]]:
        from ncsverify.runner import execute, simulate_chunk, simulate_runs

        if self.jobs == 1 or len(runs) < 2 * self.jobs:
            return simulate_runs(runs, self.options)
        size = math.ceil(len(runs) / self.jobs)
        tasks = [
            ([run.to_dict() for run in runs[i : i + size]], self.options)
            for i in range(0, len(runs), size)
        ]
        rows = [
            row
            for part in execute(
                simulate_chunk,
                tasks,
                n_jobs=self.jobs,
                backend="loky",
                scheduler=None,
                on_lost=_lost_rows,
            )
            for row in part
        ]
        return sorted(rows, key=lambda row: int(row["run_index"]))


def _lost_rows(task: tuple, cause: str) -> list[dict[str, Any]]:
    """Error rows for the runs of a chunk whose worker died twice (``on_lost`` of execute)."""
    from ncsverify.campaign.expand import RunSpec
    from ncsverify.results import make_row

    error = f"the worker simulating this run's chunk died: {cause}"
    return [make_row(RunSpec.from_dict(d), {}, error=error) for d in task[0]]


def check_estimable(spec: CampaignSpec, invariant: str) -> None:
    """Refuse (ConfigError) an invariant the campaign does not check or that cannot apply."""
    from ncsverify.ci_report import not_applicable

    enabled = _options(spec)
    if invariant not in enabled or not enabled[invariant].get("enabled", True):
        raise ConfigError(f"--invariant {invariant}: the campaign does not check it (enable it)")
    if invariant in not_applicable(spec):
        raise ConfigError(
            f"--invariant {invariant} does not apply to controller kind "
            f"{spec.controller.kind!r}: nothing to estimate"
        )


def _options(spec: CampaignSpec) -> dict[str, dict[str, Any]]:
    from ncsverify.runner import invariant_options

    return invariant_options(spec)


def estimate_campaign(
    spec: CampaignSpec,
    settings: EstimateSettings,
    *,
    out_dir: str | Path,
    command_line: Sequence[str] = (),
) -> EstimateOutcome:
    """Estimate ``P(invariant violated)`` for ``spec``'s runs and write everything to ``out_dir``.

    Raises ConfigError before anything is simulated for an invariant the campaign does not check,
    a delay process that is not a distribution over per-message uniforms, or an ``out_dir`` that
    already holds files.
    """
    from ncsverify._preflight import check_writable_folder
    from ncsverify.ci_report import write_summary_json
    from ncsverify.results import utc_now, write_manifest

    out = Path(out_dir)
    check_estimable(spec, settings.invariant)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(
            f"--out {str(out)!r} exists and is not empty; remove it or choose another"
        )
    check_writable_folder(out, f"--out {str(out)!r}")
    model = InputModel.from_campaign(spec, segments=settings.segments)
    options = _options(spec)
    out.mkdir(parents=True, exist_ok=True)
    started, t0 = utc_now(), time.perf_counter()
    limit = _CampaignLimitState(
        model, settings.invariant, options, out, [p for p, _ in spec.dimensions()], settings.jobs
    )
    seed = spec.seed if settings.seed is None else settings.seed
    # Its own stream, apart from the campaign's design (0,) and runs (1, i) streams.
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))
    try:
        if settings.method == "cross-entropy":
            est = cross_entropy(
                limit,
                model.dim,
                rng,
                budget=settings.budget,
                n_per_stage=settings.per_stage,
                groups=model.groups(),
                family=settings.tilt,
                target_cov=settings.target_cov,
                confidence=settings.confidence,
                keep_points=False,
            )
        else:
            est = subset_simulation(
                limit,
                model.dim,
                rng,
                budget=settings.budget,
                n_per_level=settings.per_stage,
                p0=settings.p0,
                confidence=settings.confidence,
                keep_points=False,
            )
    finally:
        if settings.jobs > 1:
            from ncsverify._pool import stop_workers

            stop_workers()
    evaluations = evaluation_table(est)
    if len(evaluations) != limit.count:
        raise AssertionError(f"{len(evaluations)} evaluations recorded, {limit.count} simulated")
    evaluations.to_parquet(out / EVALUATIONS_FILE, index=False)
    summary = estimate_summary(est, settings, model, evaluations, limit)
    write_summary_json(out / ESTIMATE_FILE, summary)
    write_manifest(
        out,
        campaign_hash=spec.campaign_hash(),
        seed=spec.seed,
        campaign_text=spec.text,
        command_line=list(command_line),
        timings={"total_s": time.perf_counter() - t0},
        extra={"runs": limit.count, "invariants": options, "estimate": summary["settings"]},
        started_utc=started,
    )
    from ncsverify.estimate.page import write_page

    if summary["most_likely_failure"] is not None:
        keep_trace(out, int(summary["most_likely_failure"]))
    write_page(out, summary)
    if limit.n_errored:
        code = EXIT_ERRORED
    elif est.reported and est.cov <= settings.target_cov:
        code = EXIT_REPORTED
    else:
        code = EXIT_REFUSED
    return EstimateOutcome(
        estimate=est, out_dir=out, exit_code=code, n_errored=limit.n_errored, summary=summary
    )


def keep_trace(out: Path, run_index: int) -> Path:
    """The full trace of one written run, re-simulated from its stored spec, as
    ``OUT/traces/run_NNNNNN.parquet`` (the most likely failing run is kept this way)."""
    from ncsverify.campaign.expand import RunSpec
    from ncsverify.results import read_results
    from ncsverify.runner import trace_runs

    table = read_results(out)
    stored = table.loc[table["run_index"] == run_index, "run_spec_json"].iloc[0]
    ((_, frame),) = trace_runs([RunSpec.from_dict(json.loads(stored))])
    path = out / TRACES_DIR / f"run_{run_index:06d}.parquet"
    path.parent.mkdir(exist_ok=True)
    frame.to_parquet(path, index=False)
    return path


def evaluation_table(est: Estimate) -> pd.DataFrame:
    """One row per evaluated point, in evaluation (= run index) order."""
    parts = []
    start = 0
    for stage in est.stages:
        n = stage.margins.size
        parts.append(
            pd.DataFrame(
                {
                    "run_index": np.arange(start, start + n, dtype=np.int64),
                    "stage_kind": stage.kind,
                    "stage": stage.index,
                    "limit_state": stage.margins,
                    "failed": stage.margins < 0,
                    "log_weight": stage.log_weights,
                    "accepted": stage.accepted,
                    "chain": stage.chain.astype(np.int64),
                    "threshold": stage.threshold,
                    # The nominal density is N(0, I) in z = Φ⁻¹(u): ‖z‖ ranks the failing runs by
                    # how likely they are under the campaign's distributions (the design point is
                    # the most likely one, structural reliability's sense).
                    "z_norm": stage.z_norm,
                    "tilt_json": json.dumps([round(float(t), 12) for t in stage.theta]),
                }
            )
        )
        start += n
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def _float(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def estimate_summary(
    est: Estimate,
    settings: EstimateSettings,
    model: InputModel,
    evaluations: pd.DataFrame,
    limit: _CampaignLimitState,
) -> dict[str, Any]:
    """JSON-ready record of the estimate (``estimate.json``)."""
    failing = evaluations[evaluations["failed"]].sort_values("z_norm", kind="stable")
    failures = [
        {
            "run_index": int(r.run_index),
            "stage": f"{r.stage_kind} {int(r.stage)}",
            "limit_state": float(r.limit_state),
            "log_weight": float(r.log_weight),
            "z_norm": float(r.z_norm),
        }
        for r in failing.head(_LISTED_FAILURES).itertuples()
    ]
    labels = model.describe_groups()
    stages = []
    for s in est.stages:
        entry: dict[str, Any] = {
            "kind": s.kind,
            "index": s.index,
            "evaluations": int(s.margins.size),
            "failures": int(np.sum(s.margins < 0)),
            "threshold": _float(s.threshold),
            "acceptance": _float(s.acceptance),
        }
        if s.theta.size:
            order = np.argsort(-np.abs(s.theta), kind="stable")[:8]
            entry["largest_tilts"] = {labels[i]: float(s.theta[i]) for i in order}
        stages.append(entry)
    return {
        "invariant": settings.invariant,
        "method": est.method,
        "reported": est.reported,
        "refused": est.refused,
        "probability": _float(est.probability),
        "cov": _float(est.cov),
        "interval": [_float(est.interval[0]), _float(est.interval[1])],
        "confidence": est.confidence,
        "target_cov": settings.target_cov,
        "evaluations": est.n_evaluations,
        "failures": est.n_failures,
        "ess": _float(est.ess),
        "max_weight_share": _float(est.max_weight_share),
        "pareto_k": _float(est.pareto_k),
        "levels": [float(b) for b in est.levels],
        "stages": stages,
        "most_likely_failure": failures[0]["run_index"] if failures else None,
        "failing_runs": failures,
        "errored_runs": limit.n_errored,
        "errors": limit.errors,
        "inputs": {
            "dimension": model.dim,
            "design": [p for p, _ in model.design],
            "messages": model.n_messages,
            "uniforms_per_message": list(model.slots),
            "tilt_groups": len(labels),
        },
        "settings": {
            "invariant": settings.invariant,
            "method": settings.method,
            "budget": settings.budget,
            "target_cov": settings.target_cov,
            "seed": settings.seed,
            "per_stage": settings.per_stage,
            "tilt": settings.tilt,
            "segments": settings.segments,
            "p0": settings.p0,
            "confidence": settings.confidence,
        },
    }
