"""Degenerate campaigns, refused at validation: what a campaign must resolve and what it may cost.

A campaign whose sampling period does not resolve the plant, whose reference segments or whole
simulation last only a few samples, whose delay windows a, b (6)/(11) explode, whose controller
is designed for no delay while the network delays, or that cannot fit in memory would still run
and its invariants would still "hold" — evidence of nothing. :func:`check_not_degenerate` refuses
such a campaign with one ConfigError naming the key, the value and the limit. The limits:

* **Sampling vs the plant** (:func:`binding_mode`). The plant's modes are the eigenvalues λ of
  the continuous-time matrix A of every affine piece (docs/method.md §2–§3), at the nominal
  parameters and at the corners of the sampled parameter ranges. Each mode needs at least
  :data:`MIN_SAMPLES_PER_PERIOD` = 4 samples per 2π/|λ| (twice Nyquist's 2, so an oscillation
  is seen with its sign changes and a real mode is sampled several times per 2π time
  constants), *unless it is stiff*: time constant 1/|Re λ| ≤ Ts (it has decayed by e within one
  sample) and damping ratio ζ = −Re λ/|λ| ≥ :data:`STIFF_DAMPING_RATIO` = 0.1 (it loses more
  than 45 % of its amplitude per period, so it does not ring on between samples). A stiff mode
  is integrated exactly by the ZOH (3) and the sub-stepped propagator, and no controller sampled
  at Ts could act on it. Why the exemption: the drivetrain's clutch modes (closed/locked pieces,
  |λ| up to 3.9e3 rad/s in 1st gear) are faster than any 5 ms loop, but decay within ~2 ms
  (Re λ ≈ −515 s⁻¹, ζ ≥ 0.13); the paper's Ts = 5 ms then resolves every other mode of 1st gear
  with ≥ 5.8 samples per period (the binding one: the open-clutch mode, 217 rad/s, ζ ≈ 0.1,
  so Ts ≤ 7.2 ms), the ~2.6 Hz shuffle mode with ~77. Lightly damped modes are never exempt, so
  a large Ts (Ts_s = 5 or 10, seconds) cannot make the shuffle mode "stiff". In gears 2–5 the
  locked-clutch mode is lightly damped (ζ 0.04–0.09, 132–397 Hz) and needs Ts ≤ 0.6–1.9 ms.
* **Reference segments**: every segment of the reference (between consecutive distinct
  breakpoints, and from the last one to the end of the simulation) spans at least
  max(:data:`MIN_SAMPLES_PER_SEGMENT`, a + b + 1) samples: a measurement taken after a change
  can then reach the actuator (a + b samples of delay at most) within the segment, and the ramp
  (18) (M = 5 samples by default) decays inside it. With the paper's a = b = 4: 10 samples.
* **Simulation**: the reference fits in the simulation (``simulation.duration_s`` not shorter
  than the reference, no breakpoint after the end), and the simulation spans at least
  :data:`MIN_SIMULATION_STEPS` samples.
* **Delay windows**: a = ⌈τca_max/Ts⌉ and b = ⌈τsc_max/Ts⌉ of the design are at most
  :data:`MAX_DELAY_SAMPLES` = 50: the box (11) enumerates (a + 1)·b delay pairs per step, each a
  sum of up to b terms, ~1600× the paper's a = b = 4 at the limit.
* **Design for no delay**: ``network.design_tau_max_s = 0`` (a = b = 0) is refused when a
  channel can delay a message (its τmax > 0 at some corner of the sampled ranges).
* **Size**: ``runs`` ≤ ``schema.MAX_RUNS`` (checked by the spec itself), and the memory
  estimate of :func:`memory_estimate_bytes` must not exceed the machine's physical memory.

Sampled leaves are probed together at the corners ``schema.CORNERS`` (median, both ends).
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ncsverify.campaign.distributions import DIST_TYPES
from ncsverify.campaign.schema import (
    CHANNELS,
    CORNERS,
    CampaignSpec,
    ReferenceSpec,
    at_quantile,
    corner_overrides,
    realise_reference_table,
)
from ncsverify.errors import ConfigError
from ncsverify.plant.registry import PLANTS, dimensions, make_plant, nominal_parameters
from ncsverify.sim.trace import CHUNK_MEMORY_BUDGET_BYTES, trace_bytes
from ncsverify.usercode import is_user_kind

MIN_SAMPLES_PER_PERIOD = 4
STIFF_DAMPING_RATIO = 0.1
MIN_SAMPLES_PER_SEGMENT = 10
MIN_SIMULATION_STEPS = 10
MAX_DELAY_SAMPLES = 50
# Memory held per run for the whole campaign: its RunSpec, the task copy sent to the workers and
# its results row (the run spec as JSON plus ~40 numeric cells). The first three measure
# 4.7-7.6 KiB per run on the shipped campaigns (tracemalloc; nightly's mixed delay tables are the
# largest); 32 KiB leaves room for the row and pandas' overhead.
# tests/unit/test_campaign_limits.py measures the shipped campaigns against it.
BYTES_PER_RUN = 32 * 1024
GIB = 2**30


@dataclass(frozen=True, slots=True, kw_only=True)
class Mode:
    """A continuous-time mode ``lam`` (rad/s) of the plant piece ``piece``."""

    lam: complex
    piece: str

    @property
    def damping(self) -> float:
        return -self.lam.real / abs(self.lam)

    def is_stiff(self, Ts: float) -> bool:
        """Decays by e within one sample and does not ring (see the module docstring)."""
        return -self.lam.real * Ts >= 1.0 and self.damping >= STIFF_DAMPING_RATIO

    def max_Ts(self) -> float:
        """The longest Ts with :data:`MIN_SAMPLES_PER_PERIOD` samples per 2π/|λ|."""
        return 2 * math.pi / (MIN_SAMPLES_PER_PERIOD * abs(self.lam))


# ----------------------------------------------------------------------------------- plant
def _plants(spec: CampaignSpec) -> Iterator[Any]:
    """The campaign's plant at the nominal parameters and at each corner of the sampled ones."""
    entry = PLANTS[spec.plant.kind]
    model = spec.plant.model_table
    yield make_plant(entry, spec.plant.gear, model, {})
    nominal = nominal_parameters(entry, spec.plant.gear, model)
    if spec.plant.parameters and nominal is not None:
        for u in CORNERS:
            overrides = corner_overrides(spec.plant, nominal, u)
            yield make_plant(entry, spec.plant.gear, model, overrides)


def plant_modes(spec: CampaignSpec) -> list[Mode]:
    """Every mode (one per conjugate pair) of every piece, over the plants of :func:`_plants`."""
    modes = []
    for plant in _plants(spec):
        for piece in plant.pieces:
            for lam in np.linalg.eigvals(np.asarray(piece.A, dtype=float)):
                if lam.imag >= 0 and abs(lam) > 0:
                    modes.append(Mode(lam=complex(lam), piece=piece.name))
    return modes


def binding_mode(spec: CampaignSpec) -> Mode | None:
    """The fastest mode that Ts must resolve (not stiff at Ts); None if there is none."""
    Ts = spec.simulation.Ts_s
    candidates = [m for m in plant_modes(spec) if not m.is_stiff(Ts)]
    return max(candidates, key=lambda m: abs(m.lam), default=None)


def _check_sampling(spec: CampaignSpec) -> None:
    Ts = spec.simulation.Ts_s
    mode = binding_mode(spec)
    if mode is None or Ts <= mode.max_Ts() * (1 + 1e-12):
        return
    lam = mode.lam
    unit = " (Ts_s is in seconds: 5 ms is 0.005)" if Ts >= 1 else ""
    raise ConfigError(
        f"simulation.Ts_s = {Ts:g} does not resolve the plant: its mode λ = "
        f"{lam.real:.4g}{lam.imag:+.4g}j rad/s (piece {mode.piece!r}, damping ratio "
        f"{mode.damping:.2g}) needs at least {MIN_SAMPLES_PER_PERIOD} samples per "
        f"2π/|λ| = {2 * math.pi / abs(lam):.3g} s, so simulation.Ts_s <= {mode.max_Ts():.3g}"
        f"{unit}"
    )


# ---------------------------------------------------------------------------- delay windows
def delay_windows(spec: CampaignSpec) -> dict[str, int]:
    """The design's a (controller_to_actuator) and b (sensor_to_controller), in samples."""
    from ncsverify.disturbance import delay_steps

    Ts = spec.simulation.Ts_s
    return {ch: delay_steps(spec.network.design_bound(ch), Ts) for ch in CHANNELS}


def _check_delay_windows(spec: CampaignSpec) -> dict[str, int]:
    windows = delay_windows(spec)
    for ch, letter in (("controller_to_actuator", "a"), ("sensor_to_controller", "b")):
        if windows[ch] > MAX_DELAY_SAMPLES:
            key = (
                "network.design_tau_max_s"
                if spec.network.design_tau_max_s is not None
                else f"network.{ch}.tau_max_s"
            )
            raise ConfigError(
                f"{key} = {spec.network.design_bound(ch):g} s is {windows[ch]} samples of "
                f"simulation.Ts_s = {spec.simulation.Ts_s:g} (the delay window {letter} of "
                f"(6)/(11)); at most {MAX_DELAY_SAMPLES} samples are supported"
            )
    return windows


def channel_tau_max(spec: CampaignSpec, channel: str) -> float:
    """The largest τmax (s) channel ``channel`` can have over its options and corners."""
    from ncsverify.network import delay_process_from_config

    delay = spec.network.channel(channel)
    tables = [(delay.prefix, delay.table)] if delay.table is not None else [
        (f"{delay.prefix}.options[{i}]", option) for i, option in enumerate(delay.options)
    ]  # fmt: skip
    highest = 0.0
    for where, table in tables:
        for u in CORNERS:
            concrete = table.realise(where, at_quantile(u))
            process = delay_process_from_config(
                concrete, where=where, base_dir=spec.network.base_dir
            )
            highest = max(highest, float(process.tau_max_s))
    return highest


def _check_design_tau(spec: CampaignSpec) -> None:
    if spec.network.design_tau_max_s != 0:
        return
    for ch in CHANNELS:
        tau = channel_tau_max(spec, ch)
        if tau > 0:
            raise ConfigError(
                f"network.design_tau_max_s = 0 designs the controller for no delay (a = b = 0), "
                f"but network.{ch} delays messages by up to {tau:g} s; set "
                f"network.design_tau_max_s to the delay bound the controller must tolerate"
            )


# ------------------------------------------------------------------------ reference, duration
def _references(spec: CampaignSpec) -> Iterator[tuple[str, ReferenceSpec]]:
    if spec.reference.kind == "choice":
        for i, option in enumerate(spec.reference.options):
            yield f"reference.options[{i}]", option
    else:
        yield "reference", spec.reference


def _check_durations(spec: CampaignSpec, windows: dict[str, int]) -> int:
    """Check every reference at every corner against the simulation; the most steps of a run."""
    from ncsverify.sim.references import profile_from_config

    Ts = spec.simulation.Ts_s
    sim_duration = spec.simulation.duration_s
    a, b = windows["controller_to_actuator"], windows["sensor_to_controller"]
    per_segment = max(MIN_SAMPLES_PER_SEGMENT, a + b + 1)
    most_steps = 0
    for where, ref in _references(spec):
        for u in CORNERS:
            table = realise_reference_table(ref, at_quantile(u), where)
            profile = profile_from_config(table, where=where)
            label = f"{where} ({profile.name!r}, {profile.duration_s:g} s)"
            if sim_duration is not None and sim_duration < profile.duration_s:
                raise ConfigError(
                    f"simulation.duration_s = {sim_duration:g} s is shorter than {label}: the "
                    f"runs would stop before the reference ends; omit simulation.duration_s or "
                    f"shorten the reference"
                )
            end = profile.duration_s if sim_duration is None else sim_duration
            steps = round(end / Ts)  # as the runner counts them
            if steps < MIN_SIMULATION_STEPS:
                raise ConfigError(
                    f"simulation.Ts_s = {Ts:g} leaves {label} {steps} sample(s); a simulation "
                    f"needs at least {MIN_SIMULATION_STEPS}"
                )
            changes = sorted(set(profile.times_s))
            if changes[-1] >= end:
                raise ConfigError(
                    f"{where}: the reference changes at t = {changes[-1]:g} s, not before the "
                    f"simulation ends at {end:g} s"
                )
            points = [*changes, end]
            for t0, t1 in itertools.pairwise(points):
                samples = (t1 - t0) / Ts
                if samples < per_segment - 1e-9:
                    raise ConfigError(
                        f"{where}: the reference segment [{t0:g} s, {t1:g} s] lasts {samples:.3g} "
                        f"samples of simulation.Ts_s = {Ts:g}; each segment needs at least "
                        f"{per_segment} (max({MIN_SAMPLES_PER_SEGMENT}, a + b + 1) with "
                        f"a = {a}, b = {b})"
                    )
            most_steps = max(most_steps, steps)
            if not any(isinstance(leaf, DIST_TYPES) for _, leaf in ref.leaves()):
                break  # nothing sampled: the other corners are the same profile
    return most_steps


# ---------------------------------------------------------------------------------- memory
def machine_memory_bytes() -> int | None:
    """This machine's physical memory in bytes (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def run_trace_bytes(spec: CampaignSpec, steps: int) -> int:
    """Trace memory of one run of ``steps`` samples (the runner's chunk-sizing figures)."""
    return trace_bytes(steps, *dimensions(PLANTS[spec.plant.kind], spec.plant.model_table))


def memory_estimate_bytes(spec: CampaignSpec, steps: int) -> tuple[int, int]:
    """(bytes held for all runs, bytes of one chunk's traces) of running ``spec``.

    Runs: ``runs × BYTES_PER_RUN``. Traces: the runner's chunk budget, or one run's trace when a
    single run of ``steps`` samples is larger (a chunk holds at least one run).
    """
    return spec.runs * BYTES_PER_RUN, max(CHUNK_MEMORY_BUDGET_BYTES, run_trace_bytes(spec, steps))


def check_memory(spec: CampaignSpec, steps: int) -> None:
    """Refuse ``spec`` when :func:`memory_estimate_bytes` exceeds the machine's memory."""
    available = machine_memory_bytes()
    if available is None:
        return
    runs_bytes, trace_bytes = memory_estimate_bytes(spec, steps)
    if runs_bytes + trace_bytes <= available:
        return
    one_run = run_trace_bytes(spec, steps)
    if one_run > available:  # a single run does not fit: its length is the cause
        raise ConfigError(
            f"a run of {steps} samples (the simulation's duration / simulation.Ts_s) needs about "
            f"{one_run / GIB:.1f} GiB of trace memory, more than this machine's "
            f"{available / GIB:.1f} GiB; shorten the simulation or raise simulation.Ts_s"
        )
    raise ConfigError(
        f"runs = {spec.runs} needs about {(runs_bytes + trace_bytes) / GIB:.1f} GiB of memory "
        f"({BYTES_PER_RUN // 1024} KiB per run plus {trace_bytes / GIB:.2f} GiB of traces), more "
        f"than this machine's {available / GIB:.1f} GiB; lower runs (at most about "
        f"{max(1, int((available - trace_bytes) // BYTES_PER_RUN))} here)"
    )


def check_size(spec: CampaignSpec) -> None:
    """The memory check alone, for a validated spec whose ``runs`` changed (``run --runs N``)."""
    check_memory(spec, _check_durations(spec, delay_windows(spec)))


# ----------------------------------------------------------------------------------- entry
def check_not_degenerate(spec: CampaignSpec) -> None:
    """Refuse a degenerate campaign (module docstring) with a ConfigError naming the key."""
    _check_sampling(spec)
    windows = _check_delay_windows(spec)
    _check_design_tau(spec)
    steps = _check_durations(spec, windows)
    check_memory(spec, steps)
    _check_method(spec)


#: Runs whose design references a user plant's campaign is checked at (the design is built for
#: each distinct one; a choice of profiles rarely has more).
_METHOD_CHECK_RUNS = 16


def _check_method(spec: CampaignSpec) -> None:
    """For a user plant (a model kind) or a user controller, design the controller now, so a
    plant the method does not apply to (exit 2, with the reason:
    ``ncsverify.sim.controller_node.check_method_assumptions``) or a user controller that
    cannot be built is refused when the campaign is read, not by every run. The shipped
    plants with the shipped controllers are designed for by construction and skip this."""
    entry = PLANTS[spec.plant.kind]
    if not entry.takes_model and not any(is_user_kind(k) for k in spec.controller.kinds):
        return
    from ncsverify.campaign.expand import expand
    from ncsverify.sim.controller_node import check_method_assumptions, design_controller
    from ncsverify.sim.references import profile_from_config

    plant = make_plant(entry, spec.plant.gear, spec.plant.model_table, {})
    seen: set[float] = set()
    for run in expand(spec, range(min(spec.runs, _METHOD_CHECK_RUNS))):
        reference = float(max(profile_from_config(dict(run.reference)).values))
        if reference in seen:
            continue
        seen.add(reference)
        tau = run.network["design_tau_max_s"]
        for kind in spec.controller.kinds:
            design = design_controller(
                plant, Ts_s=float(run.simulation["Ts_s"]), design_reference=reference,
                tau_max_sc_s=tau["sensor_to_controller"],
                tau_max_ca_s=tau["controller_to_actuator"],
                kind=kind, solver=spec.controller.solver,
                settings=dict(run.controller.get("settings") or {}),
                feedback_set=spec.controller.feedback_set,
            )  # fmt: skip
            steady = design.steady_state(reference)
            check_method_assumptions(plant, design.Ad[steady.piece], design.Bd[steady.piece],
                                     steady)  # fmt: skip
