"""Human-readable summary of a validated campaign (``python -m ncsverify validate FILE``)."""

from __future__ import annotations

import math
from pathlib import Path

from ncsverify.campaign import limits
from ncsverify.campaign.schema import CampaignSpec, load_campaign
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.sim.controller_node import CONTROLLERS


def _controllers(spec: CampaignSpec) -> str:
    """``mpc (exact)``, or the compared kinds with ``vs`` (each scenario runs under every one)."""
    kinds = [
        kind + (f" ({spec.controller.solver})" if CONTROLLERS[kind].solver else "")
        for kind in spec.controller.kinds
    ]
    if len(kinds) == 1:
        return kinds[0]
    return " vs ".join(kinds) + f"  ({spec.scenarios} scenarios, each under every controller)"


def describe(spec: CampaignSpec) -> str:
    """Name, runs, design, sampled dimensions, channels, reference and gates of ``spec``."""
    dims = spec.dimensions()
    feedback_set = spec.controller.feedback_set
    lines = [
        f"campaign   {spec.name}  (hash {spec.campaign_hash()[:16]})",
        f"source     {spec.source}",
        f"runs       {spec.runs}",
        f"design     {spec.design.kind}",
        f"seed       {spec.seed}",
        f"plant      {spec.plant.kind}" + (f", gear {spec.plant.gear}" if spec.plant.gear else ""),
        f"controller {_controllers(spec)}",
        f"wx box     {feedback_set}: {FEEDBACK_SETS.label(feedback_set)}",
        f"Ts         {spec.simulation.Ts_s} s",
    ]
    for ch in ("sensor_to_controller", "controller_to_actuator"):
        delay = spec.network.channel(ch)
        kinds = delay.labels if delay.kind == "choice" else (delay.kind,)
        lines.append(
            f"network    {ch}: {' | '.join(kinds)}; design τmax {spec.network.design_bound(ch)} s"
        )
    lines.extend(limits_lines(spec))
    lines.append(f"sampled    {len(dims)} dimension(s)")
    for path, dist in dims:
        lines.append(f"  {path} ~ {dist.to_config()}")
    gated = [i.name for i in spec.invariants if i.gated]
    lines.append(
        f"gates      {', '.join(gated) or 'none'} at {spec.statistics.confidence:.0%} "
        f"({spec.statistics.sided})"
    )
    return "\n".join(lines)


def limits_lines(spec: CampaignSpec) -> list[str]:
    """How far ``spec`` is from the limits of :mod:`ncsverify.campaign.limits`."""
    Ts = spec.simulation.Ts_s
    mode = limits.binding_mode(spec)
    if mode is None:
        resolve = "no plant mode constrains Ts"
    else:
        resolve = (
            f"{2 * math.pi / (abs(mode.lam) * Ts):.3g} samples per period of the fastest mode to "
            f"resolve ({abs(mode.lam):.4g} rad/s, {mode.piece}; limit Ts <= {mode.max_Ts():.3g} s)"
        )
    windows = limits.delay_windows(spec)
    return [
        f"sampling   {resolve}",
        f"windows    a = {windows['controller_to_actuator']}, "
        f"b = {windows['sensor_to_controller']} samples (at most {limits.MAX_DELAY_SAMPLES})",
    ]


def campaign_summary_text(path: str | Path) -> str:
    """Load, validate and describe a campaign file (ConfigError on any problem)."""
    return describe(load_campaign(path))
