"""What the report shows of the controller designs and delay processes, recorded with the
results (``DESIGN_FILE``), so a report reads them instead of rebuilding them."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.network import delay_process_from_config
from ncsverify.plant.base import signals_of
from ncsverify.runner.build import build_plant, design_for_key, design_key, n_steps, run_delays
from ncsverify.sim.controller_node import ControllerDesign

__all__ = [
    "DELAY_FEATURES", "DELAY_FEATURES_FILE", "NEAR_TAU_MAX", "delay_feature_columns",
    "delay_feature_table", "delay_features", "design_record", "recorded_runs",
]

_CHANNELS = ("sensor_to_controller", "controller_to_actuator")


def recorded_runs(table: pd.DataFrame) -> list[dict[str, Any]]:
    """The run specs as recorded in the table's ``run_spec_json`` (run order)."""
    return [json.loads(t) for t in table["run_spec_json"]]


def _piece_certificates(design: ControllerDesign, design_reference: float) -> dict[str, Any]:
    rho = design.rho_v_pieces
    return {
        # The box Wx_k the controller designed for and I4 checks (docs/method.md §5.1).
        "feedback_set": design.feedback_set,
        "feedback_label": FEEDBACK_SETS[design.feedback_set].label,
        "design_piece": int(design.model.steady_state(design_reference).piece),
        "pieces": [
            {"index": p, "name": piece.name, "rho_v": float(rho[p])}
            for p, piece in enumerate(design.model.pieces)
        ],
    }


def design_record(
    run_specs: Sequence[Mapping[str, Any]], spec: CampaignSpec | None = None
) -> dict[str, Any]:
    """The CLF certificate of every controller design and the declared τmax of every run's delay
    processes, as plain data (``DESIGN_FILE`` beside the results, read by the report).

    ``designs``: one entry per :func:`design_key` (ordered by first run), with its runs and
    ``ρ_V`` of the design's ``P`` on every PWA piece in closed loop with its ``K``
    (docs/method.md §6.1; below 1 the piece is certified), or ``error`` when the design cannot
    be built (its runs are error rows). ``declared_tau_max_s``: per channel, aligned with
    ``run_index``, the ``tau_max_s`` of the run's delay process (null when it cannot be built,
    e.g. a moved trace file). ``signals``: the plant's names and units for plots
    (:class:`~ncsverify.plant.base.Signals` of the first run whose plant builds; null if none
    does). Each design and each distinct process is built once. With
    ``spec``, ``campaign``: the validated campaign (``config``, its canonical plain data, and
    ``dimensions``, the sampled inputs with their distributions), so the report never
    re-validates the campaign text with today's schema.
    """
    groups: dict[str, list[int]] = {}
    for data in run_specs:
        try:
            run = RunSpec.from_dict(data)
            key = design_key(run)
        except Exception:  # an unkeyable run is an error row already
            continue
        groups.setdefault(key, []).append(run.index)
    designs = []
    for key in sorted(groups, key=lambda k: groups[k][0]):
        info = json.loads(key)
        entry = {"key": key, "runs": groups[key]}
        try:
            entry |= _piece_certificates(design_for_key(key), info["design_reference"])
        except Exception as exc:  # its runs are error rows already
            entry["error"] = f"{type(exc).__name__}: {exc}"
        designs.append(entry)
    cache: dict[str, float] = {}
    declared: dict[str, list[float]] = {ch: [] for ch in _CHANNELS}
    for data in run_specs:
        net = data.get("network") or {}
        for ch in _CHANNELS:
            cfg = net.get(ch)
            if cfg is None:
                declared[ch].append(math.nan)
                continue
            key = json.dumps([cfg, net.get("base_dir")], sort_keys=True)
            if key not in cache:
                try:
                    process = delay_process_from_config(
                        cfg, where=f"network.{ch}", base_dir=net.get("base_dir")
                    )
                    cache[key] = float(process.tau_max_s)
                except Exception:  # a moved trace file: the bound is then unknown, not fatal
                    cache[key] = math.nan
            declared[ch].append(cache[key])
    record: dict[str, Any] = {} if spec is None else {"campaign": {
        "config": spec.to_config(),
        "dimensions": [{"path": path, "distribution": dist.to_config()}
                       for path, dist in spec.dimensions()],
    }}  # fmt: skip
    signals = None
    for data in run_specs:
        try:
            plant = build_plant(RunSpec.from_dict(data).plant, nominal=True)
        except Exception:  # an unbuildable plant is an error row already
            continue
        signals = dataclasses.asdict(signals_of(plant))
        break
    return {
        **record,
        "format": 1,
        "designs": designs,
        "signals": signals,
        "declared_tau_max_s": {"run_index": [int(d["index"]) for d in run_specs], **declared},
    }


# ------------------------------------------------------------------------------------------
# The delays each run saw, summarised (read by the report's sensitivity analysis).
#: Per run and channel, the features of its delay sequence (``run_index`` and
#: :func:`delay_feature_columns`), beside the results.
DELAY_FEATURES_FILE = "delay_features.parquet"
#: A delivered delay at or above this fraction of the channel's design τmax counts as "near τmax".
NEAR_TAU_MAX = 0.9
#: Derived delay features per channel: key suffix -> label (with unit).
DELAY_FEATURES = {
    "mean_delay_ms": "mean delay (ms)",
    "share_near_tau_max": f"share ≥ {NEAR_TAU_MAX:g} τmax",
    "longest_burst": "longest burst",
    "losses": "lost messages",
}
_SHORT = {"sensor_to_controller": "sc", "controller_to_actuator": "ca"}


def delay_feature_columns() -> dict[str, str]:
    """Column -> label of the features table, e.g. ``delay.sc.losses`` -> ``sc lost messages``."""
    return {f"delay.{_SHORT[ch]}.{k}": f"{_SHORT[ch]} {label}"
            for ch in _CHANNELS for k, label in DELAY_FEATURES.items()}  # fmt: skip


def delay_features(delays_s: np.ndarray, design_tau_max_s: float) -> dict[str, float]:
    """The derived features (:data:`DELAY_FEATURES`) of one channel's delay sequence.

    ``delays_s``: per message, seconds, ``inf`` = lost. A burst is a run of consecutive
    messages each lost or delivered at ≥ ``NEAR_TAU_MAX``·τmax (none near when τmax = 0).
    """
    d = np.asarray(delays_s, dtype=float)
    lost = np.isinf(d)
    finite = d[~lost]
    near_level = NEAR_TAU_MAX * float(design_tau_max_s)
    near = ~lost & (d >= near_level) if design_tau_max_s > 0 else np.zeros(d.shape, dtype=bool)
    high = np.concatenate([[False], lost | near, [False]])
    edges = np.flatnonzero(np.diff(high.astype(np.int8)))
    runs = edges[1::2] - edges[::2]
    return {
        "mean_delay_ms": float(finite.mean() * 1e3) if finite.size else math.nan,
        "share_near_tau_max": float(near.sum() / d.size) if d.size else math.nan,
        "longest_burst": float(runs.max()) if runs.size else 0.0,
        "losses": float(lost.sum()),
    }


def delay_feature_table(run_specs: Sequence[Mapping[str, Any]]) -> pd.DataFrame:
    """The delay features of every run (:data:`DELAY_FEATURES_FILE`), from the very delays the
    simulation drew (:func:`run_delays`, one stream per run, docs/method.md §4); NaN for a run
    whose delays cannot be drawn (an error row already)."""
    columns = delay_feature_columns()
    rows = []
    for data in run_specs:
        row: dict[str, float] = dict.fromkeys(columns, math.nan)
        try:
            run = RunSpec.from_dict(data)
            sc, ca = run_delays(run, n_steps(run))
            tau = run.network["design_tau_max_s"]
            for ch, d in (("sensor_to_controller", sc), ("controller_to_actuator", ca)):
                for k, v in delay_features(d, float(tau[ch])).items():
                    row[f"delay.{_SHORT[ch]}.{k}"] = v
        except Exception:  # its run is an error row already
            pass
        rows.append({"run_index": int(data["index"]), **row})
    return pd.DataFrame(rows, columns=["run_index", *columns])

