"""The report's "against the paper's figures" section (an optional section, ``render``).

For a campaign of the paper's two scenarios (recognised by its reference, from rest to 30 km/h
or 30 → 10 → 30 km/h, and a plant with an axle wrap) it puts the measured time to the
reference, peak axle wrap, λ* and clutch switching beside what the paper's Figs. 7–9 show, as
far as its text states them (the figures carry no numbers the text repeats), and names the
feedback box I4 checked (``design.json``, docs/method.md §5.1). The measured figures are
read from the kept traces (the worst runs per invariant and a random sample), as recorded at
campaign time; nothing is simulated.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ncsverify.report.data import ResultsSet

if TYPE_CHECKING:
    from ncsverify.report.render import OptionalSection

__all__ = ["paper_section"]

#: Within this of the final reference counts as reached (the paper's 30 km/h: 29 km/h).
REACHED_KMH = 1.0

# What the paper's text says of its figures (paraphrased), per scenario and quantity.
_PAPER = {
    "scenario 1 (Figs. 7–8)": {
        "time to reference": "Fig. 7: the speed rises from 0 to 30 km/h; no time is stated",
        "peak axle wrap": "Fig. 8 (bottom left) plots it; no amplitude is stated",
        "λ* at the end": "Fig. 7 (top left): under the bound (18), may fall to 0 and rise "
                         "again, converges to 0",
        "clutch mode changes": "Fig. 8: frequent switches between the modes in the transient",
    },
    "scenario 2 (Fig. 9)": {
        "time to reference": "Fig. 9: back to 30 km/h after the tip-in; no time is stated; the "
                             "deceleration is limited by the actuator's authority",
        "peak axle wrap": "Fig. 9 plots it; no amplitude is stated",
        "λ* at the end": "the bound (18) is re-initialised at each reference change; λ* "
                         "converges to 0",
        "clutch mode changes": "not discussed",
    },
}  # fmt: skip


def _scenario(reference: np.ndarray, start_kmh: float) -> str | None:
    """The paper's scenario a run is, from its reference's segment values and its starting
    speed (km/h)."""
    values = [float(v) for i, v in enumerate(reference) if i == 0 or v != reference[i - 1]]
    if len(values) == 1 and np.isclose(values[0], 30.0) and abs(start_kmh) < REACHED_KMH:
        return "scenario 1 (Figs. 7–8)"
    if len(values) == 3 and np.allclose(values, [30.0, 10.0, 30.0]):
        return "scenario 2 (Fig. 9)"
    return None


def _measures(frame: pd.DataFrame) -> dict[str, float]:
    ref = frame["reference"].to_numpy()
    t = frame["t_s"].to_numpy()
    change = np.flatnonzero(np.diff(ref) != 0)
    start = int(change[-1]) + 1 if change.size else 0
    target = ref[-1] - REACHED_KMH  # both scenarios end rising to 30 km/h
    reached = np.flatnonzero(frame["output"].to_numpy()[start:] >= target)
    mode = frame["mode"].to_numpy() if "mode" in frame else np.zeros(len(frame))
    return {
        "time to reference": float(t[start + reached[0]] - t[start]) if reached.size else np.nan,
        "peak axle wrap": float(np.abs(frame["axle_wrap"].to_numpy()).max()),
        "λ* at the end": float(frame["lam"].to_numpy()[-1]),
        "clutch mode changes": float(np.count_nonzero(np.diff(mode))),
    }


def _cell(values: np.ndarray, unit: str, digits: int) -> str:
    v = values[np.isfinite(values)]
    if not v.size:
        return "not reached in any kept run"
    med, lo, hi = np.median(v), v.min(), v.max()
    unit = f" {unit}" if unit else ""
    return f"{med:.{digits}f}{unit} (kept runs: {lo:.{digits}f}–{hi:.{digits}f})"


def paper_section(rs: ResultsSet, frames: Mapping[int, pd.DataFrame]) -> OptionalSection | None:
    """The section, or None when the campaign is not one of the paper's scenarios."""
    from ncsverify.report.render import OptionalSection  # render lists this builder

    usable = {i: f for i, f in frames.items()
              if {"reference", "output", "axle_wrap", "lam", "t_s"} <= set(f.columns)}  # fmt: skip
    if not usable:
        return None
    first = next(iter(usable.values()))
    scenario = _scenario(first["reference"].to_numpy(), float(first["output"].iloc[0]))
    if scenario is None:
        return None
    rows = [_measures(f) for f in usable.values()]
    units = {"time to reference": ("s", 3), "peak axle wrap": ("rad/s", 2),
             "λ* at the end": ("V units", 3), "clutch mode changes": ("", 0)}  # fmt: skip
    table_rows = []
    for quantity, (unit, digits) in units.items():
        values = np.array([r[quantity] for r in rows])
        table_rows.append([quantity, _PAPER[scenario][quantity], _cell(values, unit, digits)])
    sets = sorted({str(d.get("feedback_label") or d.get("feedback_set") or "not recorded")
                   for d in (rs.design or {}).get("designs", ())})  # fmt: skip
    paragraphs = [
        f"This campaign runs the paper's {scenario}. The paper's figures are plots whose values "
        f"its text does not repeat, so the comparison is with what the text says of them. "
        f"Measured: over the {len(rows)} kept traces (the worst runs per invariant and a random "
        f"sample); the time to reference counts from the last reference change until the speed "
        f"is within {REACHED_KMH:g} km/h of the final reference.",
        "Feedback box Wx_k that the controller designed for and I4 checked: "
        + ("; ".join(sets) if sets else "not recorded") + " (docs/method.md §5, §5.1).",
    ]
    return OptionalSection(
        key="paper-figures",
        title="Against the paper's figures",
        context={"paragraphs": paragraphs, "tables": [{
            "caption": f"The paper's {scenario} and this campaign",
            "head": ["quantity", "the paper (as its text states)", "measured here"],
            "rows": table_rows,
        }]},
    )  # fmt: skip
