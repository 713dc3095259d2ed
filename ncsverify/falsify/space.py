"""The search space of a falsification: exactly what the campaign declares it samples.

A candidate is a point of the unit cube: one coordinate per sampled design dimension (plant
parameters, the reference choice, the fidelity, controller settings, each channel's choice of
delay process), mapped through the dimension's own inverse CDF (``Distribution.ppf``, as the
campaign's designs do in ``ncsverify.campaign.design``), and, per channel and message, a delay
coordinate and a loss flag. A delay coordinate maps onto the channel's declared support of
delivered delays, a union of intervals read off the delay process (docs/method.md §4: every
process declares ``[tau_min_s, tau_max_s]``; a Markov-modulated one has its two states'
supports); a message may be lost only where the process can lose one. Every candidate is
therefore a run the campaign itself could have drawn (a point of positive probability density),
so a counterexample found here is valid under the campaign's own assumptions.

"Nominal", the point a counterexample is shrunk toward, is the smallest delay of the support
(zero delay whenever the support contains it), no loss, and for a plant parameter its model
value (relative perturbation 0) when the declared range contains it. Choices (reference,
fidelity, delay-process option) have no nominal and are not shrunk.

A run built from a candidate carries its delay sequences explicitly, as ``trace`` tables read
from index 0 (``random_start = false``) with the support declared, so it is stored in the
results table (``run_spec_json``) and replayed exactly, never regenerated from a seed.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ncsverify.campaign.distributions import (
    Choice,
    Constant,
    Distribution,
    UniformRelative,
    _UniformOn,
)
from ncsverify.campaign.expand import RunSpec, run_from_sampled
from ncsverify.campaign.schema import CHANNELS, CampaignSpec, DelaySpec, FrozenTable, leaf_extent
from ncsverify.errors import ConfigError
from ncsverify.network import delay_process_from_config
from ncsverify.network.delays import (
    BernoulliLoss,
    ConstantDelay,
    GilbertElliottLoss,
    MarkovModulatedDelay,
    TruncatedExponentialDelay,
    TruncatedGammaDelay,
    UniformDelay,
)
from ncsverify.plant.registry import PLANTS, nominal_parameters

#: Delay processes whose support is one interval [tau_min_s, tau_max_s] falsify can search.
INTERVAL_PROCESSES: tuple[type, ...] = (
    ConstantDelay, UniformDelay, TruncatedExponentialDelay, TruncatedGammaDelay,
)
#: At most this many sampled numbers inside one delay-process table (2^n corners are tried).
MAX_PROCESS_LEAVES = 8

Intervals = tuple[tuple[float, float], ...]


def _merge(intervals: Sequence[tuple[float, float]]) -> Intervals:
    out: list[list[float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1]:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return tuple((a, b) for a, b in out)


def process_support(config: Mapping[str, Any], where: str) -> tuple[Intervals, float]:
    """``(intervals, loss_rate)`` of a realised delay-process table.

    ``intervals``: the delivered delays every message may take (each value has positive density
    or is an atom of the process); ``loss_rate``: the process's probability of losing a message
    (0: it never loses one). Raises ConfigError for a process whose support is not of this form
    (a recorded trace, the CAN bus simulation) or whose state chain constrains the sequence.
    """
    p = delay_process_from_config(config, where=where)
    if isinstance(p, INTERVAL_PROCESSES):
        return ((float(p.tau_min_s), float(p.tau_max_s)),), 0.0
    if isinstance(p, MarkovModulatedDelay):
        if config.get("initial", "stationary") != "stationary" or not all(
            0.0 < float(config[k]) < 1.0 for k in ("p_gb", "p_bg")
        ):
            raise ConfigError(
                f"{where}: falsify needs 0 < p_gb, p_bg < 1 and initial = 'stationary' (then every "
                f"good/bad sequence is possible), got {dict(config)!r}"
            )
        good, loss_g = process_support(config["good"], f"{where}.good")
        bad, loss_b = process_support(config["bad"], f"{where}.bad")
        return _merge([*good, *bad]), max(loss_g, loss_b)
    if isinstance(p, BernoulliLoss):
        inner, _ = process_support(config["inner"], f"{where}.inner")
        p_loss = float(config["p_loss"])
        if p_loss >= 1.0:
            raise ConfigError(
                f"{where}.p_loss = {p_loss}: every message is lost, nothing to search"
            )
        return inner, p_loss
    if isinstance(p, GilbertElliottLoss):
        inner, _ = process_support(config["inner"], f"{where}.inner")
        lg, lb = float(config.get("loss_good", 0.0)), float(config.get("loss_bad", 1.0))
        if min(lg, lb) >= 1.0:
            raise ConfigError(f"{where}: every message is lost, nothing to search")
        if lg == lb:
            return inner, lg
        if config.get("initial", "stationary") != "stationary" or not all(
            0.0 < float(config[k]) < 1.0 for k in ("p_gb", "p_bg")
        ):
            raise ConfigError(
                f"{where}: falsify needs 0 < p_gb, p_bg < 1 and initial = 'stationary' (then every "
                f"loss pattern is possible), got {dict(config)!r}"
            )
        pi_b = float(config["p_gb"]) / (float(config["p_gb"]) + float(config["p_bg"]))
        return inner, (1 - pi_b) * lg + pi_b * lb
    raise ConfigError(
        f"{where}.kind = {config.get('kind')!r}: falsify searches only delay processes whose "
        "support is a set of intervals (one interval, a Markov-modulated pair of them, or either "
        "with Bernoulli or Gilbert–Elliott losses)"
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class ChannelSupport:
    """One delay-process option of a channel: its delivered-delay intervals and loss.

    ``leaf_values``: values of the option's sampled numbers (key path -> value) at which the
    process has this support (the corner of their ranges with the widest support).
    """

    intervals: Intervals
    loss_rate: float
    leaf_values: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.intervals or any(lo > hi or lo < 0 for lo, hi in self.intervals):
            raise ConfigError(f"ChannelSupport.intervals must be ordered, got {self.intervals}")

    @property
    def can_lose(self) -> bool:
        return self.loss_rate > 0.0

    @property
    def nominal_s(self) -> float:
        """The smallest delay of the support (zero when it contains zero)."""
        return self.intervals[0][0]

    @property
    def tau_max_s(self) -> float:
        return self.intervals[-1][1]

    def delay(self, u: np.ndarray) -> np.ndarray:
        """Unit coordinates (clipped to [0, 1]) -> delays: each interval takes an equal share
        of [0, 1], mapped linearly; u = 0 is the nominal delay."""
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        n = len(self.intervals)
        if n == 1:
            lo, hi = self.intervals[0]
            return np.clip(lo + u * (hi - lo), lo, hi)
        piece = np.minimum((u * n).astype(np.int64), n - 1)
        frac = u * n - piece
        los = np.array([a for a, _ in self.intervals])[piece]
        his = np.array([b for _, b in self.intervals])[piece]
        return np.clip(los + frac * (his - los), los, his)

    def contains(self, delays: np.ndarray) -> np.ndarray:
        """Whether each delay lies in the support (inf, a loss, only where loss is possible)."""
        d = np.asarray(delays, dtype=float)
        ok = np.zeros(d.shape, dtype=bool)
        for lo, hi in self.intervals:
            ok |= (d >= lo) & (d <= hi)
        return ok | (np.isinf(d) & (d > 0) & self.can_lose)


def _corners(table: FrozenTable, prefix: str) -> Iterator[dict[str, float]]:
    sampled = [
        (p, leaf)
        for p, leaf in table.leaves(prefix)
        if isinstance(leaf, Distribution) and not isinstance(leaf, Constant)
    ]
    if len(sampled) > MAX_PROCESS_LEAVES:
        raise ConfigError(
            f"{prefix}: {len(sampled)} sampled numbers in one delay process; falsify handles at "
            f"most {MAX_PROCESS_LEAVES}"
        )
    extents = [leaf_extent(leaf) for _, leaf in sampled]
    for (path, _), (lo, hi) in zip(sampled, extents, strict=True):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ConfigError(f"{path}: an unbounded distribution has no searchable extent")
    for combo in itertools.product(*[sorted({lo, hi}) for lo, hi in extents]):
        yield {p: float(v) for (p, _), v in zip(sampled, combo, strict=True)}


def _option_support(table: FrozenTable, prefix: str) -> ChannelSupport:
    """The widest support over the corners of the option's sampled ranges (a conservative
    subset of the union over every value: each candidate is one corner's run)."""
    best: tuple[tuple[float, float, float], ChannelSupport] | None = None
    for values in _corners(table, prefix):

        def value_of(path: str, leaf: Any, v: dict[str, float] = values) -> Any:
            return v.get(path, leaf)

        config = table.realise(prefix, value_of)
        intervals, loss = process_support(config, prefix)
        width = sum(hi - lo for lo, hi in intervals)
        key = (intervals[-1][1], width, loss)
        if best is None or key > best[0]:
            best = (key, ChannelSupport(intervals=intervals, loss_rate=loss, leaf_values=values))
    assert best is not None
    return best[1]


def _options(ch: DelaySpec) -> tuple[tuple[str, ...], tuple[tuple[FrozenTable, str], ...]]:
    if ch.table is not None:
        return (ch.kind,), ((ch.table, ch.prefix),)
    return ch.labels, tuple((o, f"{ch.prefix}.options[{i}]") for i, o in enumerate(ch.options))


@dataclass(frozen=True, slots=True, kw_only=True)
class Dimension:
    """One sampled design dimension: its campaign distribution and nominal unit coordinate
    (None: not shrunk)."""

    path: str
    dist: Distribution
    nominal_u: float | None

    def value(self, u: float) -> float | str:
        v = self.dist.ppf(np.array([float(np.clip(u, 0.0, 1.0))]))[0]
        return v if isinstance(v, str) else float(v)


def _nominal_u(path: str, dist: Distribution, spec: CampaignSpec) -> float | None:
    """Unit coordinate of a plant parameter's model value (relative perturbation 0), if its
    declared range contains it; None for every other dimension."""
    if not path.startswith("plant.parameters.") or not isinstance(dist, _UniformOn):
        return None
    if isinstance(dist, UniformRelative):
        target = 0.0
    else:
        entry = PLANTS.get("plant.kind", spec.plant.kind)
        params = nominal_parameters(entry, spec.plant.gear, spec.plant.model_table)
        name = path.rsplit(".", 1)[1]
        if params is None:
            return None
        value = params.get(name) if isinstance(params, Mapping) else getattr(params, name, None)
        if value is None:
            return None
        target = float(value)
    lo, hi = float(dist.low), float(dist.high)
    if dist.kind == "loguniform":
        if target <= 0:
            return None
        lo, hi, target = math.log(lo), math.log(hi), math.log(target)
    u = (target - lo) / (hi - lo)
    return u if 0.0 <= u <= 1.0 else None


def choice_u(dist: Choice, index: int) -> float:
    """A unit coordinate that ``dist`` maps to its value ``index`` (the middle of its stratum)."""
    grid = (np.arange(4096) + 0.5) / 4096
    hits = grid[dist.index(grid) == index]
    if hits.size == 0:
        raise ConfigError(f"choice value {index} of {dist.values!r} is never drawn")
    return float(np.median(hits))


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Candidate:
    """A point of the search space.

    Attributes
    ----------
    design_u : (n_dims,) float
        Unit coordinates of :attr:`SearchSpace.dims`, in [0, 1].
    delay_u : (2, n_messages) float
        Per channel (sensor→controller, controller→actuator) and message, the delay coordinate
        in [0, 1] (0 = nominal).
    lost : (2, n_messages) bool
        Lost messages (only where the chosen option can lose one).
    """

    design_u: np.ndarray
    delay_u: np.ndarray
    lost: np.ndarray

    def __post_init__(self) -> None:
        for name in ("design_u", "delay_u"):
            a = np.clip(np.asarray(getattr(self, name), dtype=float), 0.0, 1.0)
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        lost = np.asarray(self.lost, dtype=bool).copy()
        lost.flags.writeable = False
        object.__setattr__(self, "lost", lost)
        if self.delay_u.ndim != 2 or self.delay_u.shape[0] != 2:
            raise ConfigError(f"Candidate.delay_u must be (2, n), got {self.delay_u.shape}")
        if self.lost.shape != self.delay_u.shape:
            raise ConfigError("Candidate.lost must have the shape of delay_u")

    def replace(self, **changes: Any) -> Candidate:
        data = {"design_u": self.design_u, "delay_u": self.delay_u, "lost": self.lost}
        data.update(changes)
        return Candidate(**data)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class SearchSpace:
    """Everything a campaign samples, as a unit cube (see the module docstring).

    ``dims``: the design dimensions (every sampled path but those inside a delay-process table);
    ``supports``: per channel, one :class:`ChannelSupport` per delay-process option (in the
    order of the channel's labels); ``n_messages``: messages per channel, the longest run's
    number of steps (a shorter run uses the first ones).
    """

    spec: CampaignSpec
    dims: tuple[Dimension, ...]
    supports: tuple[tuple[ChannelSupport, ...], tuple[ChannelSupport, ...]]
    labels: tuple[tuple[str, ...], tuple[str, ...]]
    n_messages: int
    process_paths: tuple[str, ...]

    @classmethod
    def from_campaign(cls, spec: CampaignSpec) -> SearchSpace:
        from ncsverify.runner import n_steps

        supports: list[tuple[ChannelSupport, ...]] = []
        labels: list[tuple[str, ...]] = []
        inner: list[str] = []
        for name in CHANNELS:
            ch = spec.network.channel(name)
            lab, options = _options(ch)
            labels.append(lab)
            supports.append(tuple(_option_support(t, p) for t, p in options))
            inner.extend(path for t, p in options for path, _ in t.leaves(p))
        inner_set = set(inner)
        dims = tuple(
            Dimension(path=path, dist=dist, nominal_u=_nominal_u(path, dist, spec))
            for path, dist in spec.dimensions()
            if path not in inner_set
        )
        space = cls(
            spec=spec, dims=dims, supports=(supports[0], supports[1]),
            labels=(labels[0], labels[1]), n_messages=1,
            process_paths=tuple(p for p, _ in spec.dimensions() if p in inner_set),
        )  # fmt: skip
        # The horizon depends on the reference (and a sampled duration): take the longest over
        # the extreme coordinates of each choice.
        steps = 1
        for u in (0.0, 0.5, 1.0 - 1e-12):
            for choice_u in _choice_corners(dims, u):
                steps = max(steps, n_steps(space._base_run(choice_u, 0)))
        return cls(
            spec=spec, dims=dims, supports=space.supports, labels=space.labels,
            n_messages=steps, process_paths=space.process_paths,
        )  # fmt: skip

    @property
    def n_dims(self) -> int:
        return len(self.dims)

    def option(self, design_u: np.ndarray, channel: int) -> int:
        """Index of the delay-process option ``design_u`` chooses for ``channel``."""
        path = f"network.{CHANNELS[channel]}"
        for i, d in enumerate(self.dims):
            if d.path == path:
                assert isinstance(d.dist, Choice)
                return int(d.dist.index(np.array([design_u[i]]))[0])
        return 0

    def support(self, design_u: np.ndarray, channel: int) -> ChannelSupport:
        return self.supports[channel][self.option(design_u, channel)]

    def nominal(self, design_u: np.ndarray | None = None) -> Candidate:
        """The nominal candidate (design coordinates: nominal where defined, else ``design_u``
        or the median)."""
        base = np.full(self.n_dims, 0.5) if design_u is None else np.asarray(design_u, float)
        u = np.array([d.nominal_u if d.nominal_u is not None else b for d, b in zip(
            self.dims, base, strict=True)], dtype=float)  # fmt: skip
        z = np.zeros((2, self.n_messages))
        return Candidate(design_u=u, delay_u=z, lost=z.astype(bool))

    def sampled(self, design_u: np.ndarray) -> dict[str, float | str]:
        """The run's sampled values: design dimensions from their coordinates, the numbers
        inside delay-process tables at the values of the chosen option's support."""
        out: dict[str, float | str] = {
            d.path: d.value(u) for d, u in zip(self.dims, design_u, strict=True)
        }
        for c in range(2):
            for s in self.supports[c]:
                out.update(s.leaf_values)
        return out

    def _base_run(self, design_u: np.ndarray, index: int) -> RunSpec:
        return run_from_sampled(self.spec, self.sampled(design_u), index)

    def delays(self, candidate: Candidate, n_steps: int | None = None) -> np.ndarray:
        """(2, n) delays in seconds (``inf`` = lost) of ``candidate``."""
        n = self.n_messages if n_steps is None else n_steps
        out = np.empty((2, n))
        for c in range(2):
            s = self.support(candidate.design_u, c)
            d = s.delay(candidate.delay_u[c, :n])
            if s.can_lose:
                d = np.where(candidate.lost[c, :n], np.inf, d)
            out[c] = d
        return out

    def off_nominal(self, candidate: Candidate, n_steps: int | None = None) -> int:
        """Messages whose delay differs from the nominal delay or that are lost."""
        d = self.delays(candidate, n_steps)
        nominal = np.array([[self.support(candidate.design_u, c).nominal_s] for c in range(2)])
        return int(np.count_nonzero(d != nominal))

    def to_run(self, candidate: Candidate, index: int) -> RunSpec:
        """The run of ``candidate`` with its delay sequences stored explicitly."""
        from ncsverify.runner import n_steps

        base = self._base_run(candidate.design_u, index)
        n = n_steps(base)
        delays = self.delays(candidate, n)
        network = copy.deepcopy(base.network)
        for c, name in enumerate(CHANNELS):
            s = self.support(candidate.design_u, c)
            network[name] = {
                "kind": "trace",
                # A lost message as "lost": the run's JSON holds no non-finite number.
                "delays_s": [float(x) if math.isfinite(x) else "lost" for x in delays[c]],
                "tau_min_s": s.nominal_s,
                "tau_max_s": s.tau_max_s,
                "random_start": False,
            }
        return RunSpec(
            index=base.index, seed_entropy=base.seed_entropy, seed_spawn_key=base.seed_spawn_key,
            sampled=base.sampled, plant=base.plant, network=network, reference=base.reference,
            controller=base.controller, simulation=base.simulation,
            campaign_hash=base.campaign_hash,
        )  # fmt: skip

    def contains(self, candidate: Candidate) -> bool:
        """Whether the candidate's run lies inside the campaign's declared support."""
        for d, u in zip(self.dims, candidate.design_u, strict=True):
            if not d.dist.contains(d.value(u)):
                return False
        delays = self.delays(candidate)
        return all(
            bool(np.all(self.support(candidate.design_u, c).contains(delays[c]))) for c in range(2)
        )


def _choice_corners(dims: Sequence[Dimension], u: float) -> Iterator[np.ndarray]:
    """Design coordinates at ``u`` with every choice dimension at each of its values."""
    choices = [(i, d.dist) for i, d in enumerate(dims) if isinstance(d.dist, Choice)]
    levels = [[choice_u(dist, j) for j in range(len(dist.values))] for _, dist in choices]
    for combo in itertools.product(*levels):
        base = np.full(len(dims), u)
        for (i, _), v in zip(choices, combo, strict=True):
            base[i] = v
        yield base
