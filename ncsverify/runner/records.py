"""What the report shows of the controller designs and delay processes, recorded with the
results (``DESIGN_FILE``), so a report reads them instead of rebuilding them."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.network import delay_process_from_config
from ncsverify.plant.base import signals_of
from ncsverify.runner.build import build_plant, design_for_key, design_key
from ncsverify.sim.controller_node import ControllerDesign

__all__ = ["design_record", "recorded_runs"]

_CHANNELS = ("sensor_to_controller", "controller_to_actuator")


def recorded_runs(table: pd.DataFrame) -> list[dict[str, Any]]:
    """The run specs as recorded in the table's ``run_spec_json`` (run order)."""
    return [json.loads(t) for t in table["run_spec_json"]]


def _piece_certificates(design: ControllerDesign, design_reference: float) -> dict[str, Any]:
    rho = design.rho_v_pieces
    return {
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

