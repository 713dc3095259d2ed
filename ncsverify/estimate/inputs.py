"""A campaign's randomness as independent uniforms: the input space of an estimate.

A run of a campaign is a function of independent uniforms ``u`` in ``[0, 1]^d``:

* one coordinate per sampled design dimension (plant parameters, the reference choice, the
  fidelity, the choice of a delay process, …), mapped through the dimension's inverse CDF
  (``Distribution.ppf``, as the campaign's designs do, ``campaign/design.py``) — a design (LHS,
  Sobol) changes how a campaign covers the cube, not the marginals, so the estimand is the
  probability under the marginals, i.e. under Monte Carlo sampling;
* per channel and message, the uniforms the channel's delay process consumes
  (:func:`uniforms_per_message`): the delay through the inverse CDF of the delivered delays
  (uniform, truncated exponential, truncated gamma: the formulas of ``ncsverify.network.delays``),
  a loss indicator ``u < p_loss``, the next state of a good/bad chain ``u < q(state)``.

The distribution of the run built from a uniform ``U`` is therefore exactly the campaign's
(docs/method.md §4), the nominal density on the cube is 1, and an importance-sampling weight is
``1/q(u)`` with no approximation. A recorded trace or the CAN bus simulation is not a
distribution over per-message uniforms and is refused.

The run built from a point carries its delay sequences explicitly (``kind = "trace"`` tables read
from index 0, ``random_start = false``, a lost message as ``"lost"``, the support declared), so
it is stored in the results table (``run_spec_json``) and replayed exactly, never regenerated
from a seed.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import special

from ncsverify._validation import check_int
from ncsverify.campaign.distributions import Choice, Distribution
from ncsverify.campaign.expand import RunSpec, run_from_sampled
from ncsverify.campaign.schema import CHANNELS, CampaignSpec, DelaySpec
from ncsverify.errors import ConfigError
from ncsverify.network import delay_process_from_config
from ncsverify.network.delays import (
    BernoulliLoss,
    ConstantDelay,
    DelayProcess,
    GilbertElliottLoss,
    MarkovModulatedDelay,
    TruncatedExponentialDelay,
    TruncatedGammaDelay,
    UniformDelay,
)

#: The delay processes that are distributions over per-message uniforms (what estimate tilts).
SUPPORTED_PROCESSES: tuple[type, ...] = (
    ConstantDelay, UniformDelay, TruncatedExponentialDelay, TruncatedGammaDelay, BernoulliLoss,
    GilbertElliottLoss, MarkovModulatedDelay,
)
# At most this many combinations of choice values are tried to find the longest run.
_MAX_CHOICE_CORNERS = 256


def uniforms_per_message(process: DelayProcess, where: str = "delay process") -> int:
    """How many uniforms per message :func:`delays_from_uniforms` reads for ``process``."""
    if isinstance(process, ConstantDelay):
        return 0
    if isinstance(process, UniformDelay | TruncatedExponentialDelay | TruncatedGammaDelay):
        return 1
    if isinstance(process, BernoulliLoss):
        return uniforms_per_message(process.inner, where) + 1
    if isinstance(process, GilbertElliottLoss):
        return uniforms_per_message(process.inner, where) + 2
    if isinstance(process, MarkovModulatedDelay):
        # The delay uniform is shared by both states: given the state, it is independent of it.
        return 1 + max(
            uniforms_per_message(process.good, where), uniforms_per_message(process.bad, where)
        )
    raise ConfigError(
        f"{where}: estimate needs a delay process that is a distribution over per-message "
        f"uniforms ({', '.join(c.__name__ for c in SUPPORTED_PROCESSES)}), got "
        f"{type(process).__name__}"
    )


def delays_from_uniforms(process: DelayProcess, u: np.ndarray) -> np.ndarray:
    """Delays (seconds, ``inf`` = lost) of shape (n, K) from uniforms ``u`` (n, K, slots).

    ``slots ≥ uniforms_per_message(process)``; extra slots are ignored. For ``U`` uniform the
    result has the distribution of ``process.sample`` (inverse CDFs and chains as there).
    """
    if isinstance(process, ConstantDelay):
        return np.full(u.shape[:2], process.delay_s)
    if isinstance(process, UniformDelay):
        x = process.low_s + u[..., 0] * (process.tau_max_s - process.low_s)
        return np.clip(x, process.low_s, process.tau_max_s)
    if isinstance(process, TruncatedExponentialDelay):
        span = (process.tau_max_s - process.offset_s) / process.scale_s
        x = process.offset_s - process.scale_s * np.log1p(u[..., 0] * np.expm1(-span))
        return np.clip(x, process.offset_s, process.tau_max_s)
    if isinstance(process, TruncatedGammaDelay):
        mass = special.gammainc(
            process.shape, (process.tau_max_s - process.offset_s) / process.scale_s
        )
        x = process.offset_s + process.scale_s * special.gammaincinv(
            process.shape, u[..., 0] * mass
        )
        return np.clip(x, process.offset_s, process.tau_max_s)
    if isinstance(process, BernoulliLoss):
        k = uniforms_per_message(process.inner)
        delays = delays_from_uniforms(process.inner, u[..., :k])
        return np.where(u[..., k] < process.p_loss, np.inf, delays)
    if isinstance(process, GilbertElliottLoss):
        k = uniforms_per_message(process.inner)
        delays = delays_from_uniforms(process.inner, u[..., :k])
        bad = chain_from_uniforms(
            u[..., k], p_gb=process.p_gb, p_bg=process.p_bg, initial=process.initial
        )
        p = np.where(bad, process.loss_bad, process.loss_good)
        return np.where(u[..., k + 1] < p, np.inf, delays)
    if isinstance(process, MarkovModulatedDelay):
        bad = chain_from_uniforms(
            u[..., 0], p_gb=process.p_gb, p_bg=process.p_bg, initial=process.initial
        )
        return np.where(
            bad,
            delays_from_uniforms(process.bad, u[..., 1:]),
            delays_from_uniforms(process.good, u[..., 1:]),
        )
    uniforms_per_message(process)  # raises for an unsupported process
    raise AssertionError("unreachable")


def chain_from_uniforms(u: np.ndarray, *, p_gb: float, p_bg: float, initial: str) -> np.ndarray:
    """Good/bad chain states (True = bad), shape (n, K), from one uniform per message.

    ``bad_0 = u_0 < P(bad at 0)``, ``bad_k = u_k < (1 − p_bg if bad_{k−1} else p_gb)``: the law
    of ``ncsverify.network.delays.two_state_chain``.
    """
    if initial == "good":
        p0 = 0.0
    elif initial == "bad":
        p0 = 1.0
    else:
        p0 = p_gb / (p_gb + p_bg)
    states = np.empty(u.shape, dtype=bool)
    if u.shape[1] == 0:
        return states
    states[:, 0] = u[:, 0] < p0
    for k in range(1, u.shape[1]):
        states[:, k] = u[:, k] < np.where(states[:, k - 1], 1.0 - p_bg, p_gb)
    return states


def _median_leaf(path: str, leaf: Any) -> Any:
    if hasattr(leaf, "ppf"):
        value = leaf.ppf(np.array([0.5]))[0]
        return value if isinstance(value, str) else float(value)
    return leaf


def _option_tables(ch: DelaySpec) -> list[tuple[Any, str]]:
    if ch.table is not None:
        return [(ch.table, ch.prefix)]
    return [(o, f"{ch.prefix}.options[{i}]") for i, o in enumerate(ch.options)]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class InputModel:
    """The unit cube of a campaign (module docstring): ``dim`` coordinates, design first.

    Attributes
    ----------
    spec : CampaignSpec
    design : tuple of (path, Distribution)
        The sampled design dimensions, coordinates ``0 .. len(design) − 1``.
    n_messages : int
        Messages per channel: the longest run's number of samples (a shorter run uses the
        first ones).
    slots : (int, int)
        Uniforms per message on each channel (the most any of its process options reads).
    segments : int
        Each channel's horizon is cut into this many equal segments for the tilt groups.
    """

    spec: CampaignSpec
    design: tuple[tuple[str, Distribution], ...]
    n_messages: int
    slots: tuple[int, int]
    segments: int

    @classmethod
    def from_campaign(cls, spec: CampaignSpec, *, segments: int = 8) -> InputModel:
        from ncsverify.runner import n_steps

        check_int("segments", segments, minimum=1)
        slots = []
        for name in CHANNELS:
            ch = spec.network.channel(name)
            needed = 0
            for table, prefix in _option_tables(ch):
                config = table.realise(prefix, _median_leaf)
                process = delay_process_from_config(
                    config, where=prefix, base_dir=spec.network.base_dir
                )
                needed = max(needed, uniforms_per_message(process, prefix))
            slots.append(needed)
        design = spec.dimensions()
        model = cls(
            spec=spec, design=design, n_messages=1, slots=(slots[0], slots[1]), segments=segments
        )
        # The horizon may depend on a choice (of reference, say): the longest over the choices.
        choices = [(i, d) for i, (_, d) in enumerate(design) if isinstance(d, Choice)]
        grids = [[(j + 0.5) / len(d.values) for j in range(len(d.values))] for _, d in choices]
        steps = 1
        for combo in itertools.islice(itertools.product(*grids), _MAX_CHOICE_CORNERS):
            u = np.full(len(design), 0.5)
            for (i, _), v in zip(choices, combo, strict=True):
                u[i] = v
            steps = max(steps, n_steps(model.base_run(u, 0)))
        return cls(
            spec=spec,
            design=design,
            n_messages=steps,
            slots=model.slots,
            segments=min(segments, steps),
        )

    @property
    def n_design(self) -> int:
        return len(self.design)

    @property
    def dim(self) -> int:
        return self.n_design + self.n_messages * sum(self.slots)

    def groups(self) -> np.ndarray:
        """(dim,) tilt group of each coordinate: one per design dimension, then one per
        (channel, slot, segment) — the delays of one channel in one segment share a tilt."""
        out = [np.arange(self.n_design)]
        nxt = self.n_design
        seg = (np.arange(self.n_messages) * self.segments) // self.n_messages
        for c in range(2):
            for _ in range(self.slots[c]):
                out.append(nxt + seg)
                nxt += self.segments
        return np.concatenate(out)

    def describe_groups(self) -> list[str]:
        """A label per tilt group (``"plant.parameters.k_s"``, ``"sensor_to_controller slot 0
        segment 3"``)."""
        labels = [path for path, _ in self.design]
        for c, name in enumerate(CHANNELS):
            for s in range(self.slots[c]):
                labels += [f"{name} u{s} segment {j}" for j in range(self.segments)]
        return labels

    def _message_block(self, u: np.ndarray, channel: int) -> np.ndarray:
        """(n, K, slots) uniforms of ``channel`` (message-major within a slot column block)."""
        start = self.n_design + self.n_messages * sum(self.slots[:channel])
        block = u[:, start : start + self.n_messages * self.slots[channel]]
        return block.reshape(u.shape[0], self.slots[channel], self.n_messages).transpose(0, 2, 1)

    def base_run(self, design_u: np.ndarray, index: int) -> RunSpec:
        """The campaign's run ``index`` with its sampled values taken from ``design_u``."""
        sampled: dict[str, float | str] = {}
        for (path, dist), x in zip(self.design, design_u, strict=True):
            value = dist.ppf(np.array([float(x)]))[0]
            sampled[path] = value if isinstance(value, str) else float(value)
        return run_from_sampled(self.spec, sampled, index)

    def runs(self, u: np.ndarray, first_index: int) -> list[RunSpec]:
        """The runs of the points ``u`` (n, dim), indexed ``first_index, first_index + 1, …``."""
        from ncsverify.runner import n_steps

        u = np.asarray(u, dtype=float)
        if u.ndim != 2 or u.shape[1] != self.dim:
            raise ConfigError(f"points must have shape (n, {self.dim}), got {u.shape}")
        blocks = [self._message_block(u, c) for c in range(2)]
        out = []
        for r in range(u.shape[0]):
            base = self.base_run(u[r, : self.n_design], first_index + r)
            n = n_steps(base)
            network = copy.deepcopy(base.network)
            for c, name in enumerate(CHANNELS):
                process = delay_process_from_config(
                    base.network[name],
                    where=f"network.{name}",
                    base_dir=base.network.get("base_dir"),
                )
                delays = delays_from_uniforms(process, blocks[c][r : r + 1, :n])[0]
                network[name] = explicit_trace(delays, process)
            out.append(_with_network(base, network))
        return out


def explicit_trace(delays: np.ndarray, process: DelayProcess) -> dict[str, Any]:
    """A ``trace`` table that replays ``delays`` from index 0 with the process's support."""
    return {
        "kind": "trace",
        # A lost message as "lost": the run's JSON holds no non-finite number.
        "delays_s": [float(x) if math.isfinite(x) else "lost" for x in delays],
        "tau_min_s": float(process.tau_min_s),
        "tau_max_s": float(process.tau_max_s),
        "random_start": False,
    }


def _with_network(base: RunSpec, network: Mapping[str, Any]) -> RunSpec:
    return RunSpec(
        index=base.index,
        seed_entropy=base.seed_entropy,
        seed_spawn_key=base.seed_spawn_key,
        sampled=base.sampled,
        plant=base.plant,
        network=dict(network),
        reference=base.reference,
        controller=base.controller,
        simulation=base.simulation,
        campaign_hash=base.campaign_hash,
    )
