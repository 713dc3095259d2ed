"""Reference profiles as data: steps, ramps and piecewise-constant sequences.

A profile is a piecewise-linear function of time given by breakpoints; a step is two equal-time
breakpoints. The MPC's ramp (18) is re-initialised whenever the sampled reference changes
(docs/method.md §6), so a ramp re-initialises it at every sample of the ramp.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ncsverify._validation import (
    check_array,
    check_choice,
    check_finite,
    check_known_keys,
    check_nonnegative,
    check_positive,
)
from ncsverify.errors import ConfigError
from ncsverify.registry import Entry, Registry, Setting


@dataclass(frozen=True, slots=True, kw_only=True)
class ReferenceProfile:
    """Piecewise-linear reference ``r(t)``, held constant after the last breakpoint.

    Parameters
    ----------
    name : str
        Label used in reports.
    times_s : (B,) float
        Non-decreasing breakpoint times in seconds, the first at 0. Two equal consecutive times
        make a step.
    values : (B,) float
        Reference at each breakpoint, in the plant's reference unit (km/h for the drivetrain).
    duration_s : float
        Length of a run using this profile, in seconds.
    """

    name: str
    times_s: tuple[float, ...]
    values: tuple[float, ...]
    duration_s: float
    initial: float | None = field(default=None)

    def __post_init__(self) -> None:
        times = check_array(f"reference {self.name!r}.times_s", self.times_s, shape=(None,))
        values = check_array(f"reference {self.name!r}.values", self.values, shape=(None,))
        if times.size == 0:
            raise ConfigError(f"reference {self.name!r}.times_s must not be empty")
        if times.size != values.size:
            raise ConfigError(
                f"reference {self.name!r}: times_s has {times.size} entries but values has "
                f"{values.size}"
            )
        if times[0] != 0.0 or np.any(np.diff(times) < 0):
            raise ConfigError(
                f"reference {self.name!r}.times_s must start at 0 and never decrease, "
                f"got {list(self.times_s)}"
            )
        check_positive(f"reference {self.name!r}.duration_s", self.duration_s)

    @property
    def start_value(self) -> float:
        """Value the run starts from: ``initial`` if given, else ``r(0)`` (before any step at 0)."""
        return float(self.values[0] if self.initial is None else self.initial)

    def sample(self, Ts: float, n_steps: int) -> np.ndarray:
        """The reference at ``t_k = k Ts`` for ``k = 0 .. n_steps - 1``; shape (n_steps,).

        At a step (equal breakpoint times) the value after the step is used from that instant.
        """
        t = np.arange(n_steps) * Ts
        times = np.asarray(self.times_s, dtype=float)
        values = np.asarray(self.values, dtype=float)
        # np.interp takes the right-most value at repeated abscissae, i.e. the value after a step.
        return np.interp(t, times, values)


def step(
    name: str, *, start: float, end: float, at_s: float, duration_s: float
) -> ReferenceProfile:
    """A step from ``start`` to ``end`` at ``at_s`` seconds."""
    return ReferenceProfile(
        name=name,
        times_s=(0.0, at_s, at_s),
        values=(start, start, end),
        duration_s=duration_s,
        initial=start,
    )


def piecewise_constant(
    name: str, *, values: list[float], switch_times_s: list[float], duration_s: float
) -> ReferenceProfile:
    """``values[0]`` until ``switch_times_s[0]``, then ``values[1]`` ... (steps between)."""
    if len(values) != len(switch_times_s) + 1:
        raise ConfigError(
            f"reference {name!r}: {len(values)} values need {len(values) - 1} switch times, "
            f"got {len(switch_times_s)}"
        )
    times, vals = [0.0], [values[0]]
    for t, before, after in zip(switch_times_s, values[:-1], values[1:], strict=True):
        times += [t, t]
        vals += [before, after]
    return ReferenceProfile(
        name=name,
        times_s=tuple(times),
        values=tuple(vals),
        duration_s=duration_s,
        initial=values[0],
    )


def ramp(
    name: str, *, start: float, end: float, from_s: float, to_s: float, duration_s: float
) -> ReferenceProfile:
    """Linear ramp from ``start`` at ``from_s`` to ``end`` at ``to_s``."""
    return ReferenceProfile(
        name=name,
        times_s=(0.0, from_s, to_s),
        values=(start, start, end),
        duration_s=duration_s,
        initial=start,
    )


# The paper's scenarios (Section 5): 0 -> 30 km/h from rest, and tip-in/tip-out 30 -> 10 -> 30 km/h.
# The paper gives no timings; these leave each segment long enough to settle (I6,
# docs/method.md §8).
NAMED_PROFILES: dict[str, ReferenceProfile] = {
    "acceleration": step("acceleration", start=0.0, end=30.0, at_s=0.0, duration_s=10.0),
    "tip-in-out": piecewise_constant(
        "tip-in-out", values=[30.0, 10.0, 30.0], switch_times_s=[1.0, 6.0], duration_s=12.0
    ),
}


def segment_bounds(reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last sample of the reference segment each sample belongs to.

    A segment is a maximal run of samples with the same reference value, so a ramp is a chain of
    one-sample segments (each re-initialises the ramp (18)).

    Parameters
    ----------
    reference : (R, K)
        Sampled reference per run.

    Returns
    -------
    start, end : (R, K) int64
        ``start[r, k] <= k <= end[r, k]``, the segment's first and last sample indices.
    """
    ref = np.asarray(reference)
    R, K = ref.shape
    idx = np.arange(K)
    last = np.ones((R, K), dtype=bool)
    last[:, :-1] = ref[:, 1:] != ref[:, :-1]
    first = np.ones((R, K), dtype=bool)
    first[:, 1:] = last[:, :-1]
    start = np.maximum.accumulate(np.where(first, idx, 0), axis=1)
    end = np.minimum.accumulate(np.where(last, idx, K)[:, ::-1], axis=1)[:, ::-1]
    return start, end


def named_profile(name: str) -> ReferenceProfile:
    """One of :data:`NAMED_PROFILES`; an unknown name gets a did-you-mean hint."""
    check_choice("reference", name, NAMED_PROFILES)
    return NAMED_PROFILES[name]


def _check_name(name: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{name} must be a non-empty string, got {value!r}")
    return value


def _check_named(name: str, value: Any) -> str:
    return check_choice(name, value, NAMED_PROFILES)


def _named(*, name: str) -> ReferenceProfile:
    return named_profile(name)


_LABEL = Setting(key="name", check=_check_name, sampled=False, doc="label in reports")
_DURATION = Setting(key="duration_s", check=check_positive, required=True, doc="run length, s")
_START = Setting(key="start", check=check_finite, required=True, doc="value before, plant unit")
_END = Setting(key="end", check=check_finite, required=True, doc="value after, plant unit")

#: Reference profile kinds: ``[reference] kind`` and its keys; ``factory(**keys)`` -> profile.
REFERENCES: Registry[Entry] = Registry(
    "reference kind",
    (
        Entry(name="named", label="a named scenario of the paper", factory=_named,
              settings=(Setting(key="name", check=_check_named, required=True, sampled=False,
                                doc="one of NAMED_PROFILES"),)),
        Entry(name="step", label="step", factory=step, unit="s",
              settings=(_LABEL, _START, _END,
                        Setting(key="at_s", check=check_nonnegative, required=True,
                                doc="time of the step, s"), _DURATION)),
        Entry(name="ramp", label="ramp", factory=ramp, unit="s",
              settings=(_LABEL, _START, _END,
                        Setting(key="from_s", check=check_nonnegative, required=True,
                                doc="start of the ramp, s"),
                        Setting(key="to_s", check=check_nonnegative, required=True,
                                doc="end of the ramp, s"), _DURATION)),
        Entry(name="piecewise", label="piecewise constant", factory=piecewise_constant,
              unit="s",
              settings=(_LABEL,
                        Setting(key="values", check=check_finite, required=True, is_list=True,
                                doc="value of each segment, plant unit"),
                        Setting(key="switch_times_s", check=check_nonnegative, required=True,
                                is_list=True, doc="times between the segments, s"),
                        _DURATION)),
    ),
)  # fmt: skip


def profile_from_config(config: dict[str, Any], *, where: str = "reference") -> ReferenceProfile:
    """Build a profile from a tagged table ``{kind = ..., keys}`` (a kind of :data:`REFERENCES`)."""
    entry = REFERENCES.get(f"{where}.kind", config.get("kind"))
    check_known_keys(where, config, ("kind", *(s.key for s in entry.settings)))
    args = {k: v for k, v in config.items() if k != "kind"}
    if "name" not in args and entry.name != "named":
        args["name"] = entry.name
    try:
        return entry.factory(**args)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
