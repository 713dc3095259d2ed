"""Failures explained where they appear: a diagnosis per violated invariant and the worst runs.

For each enabled invariant with a violating run, :func:`diagnoses` computes from the recorded
data only (the results table, the kept traces, the design record):

* **when** the worst points fall: quantiles of ``t_worst`` over the violating runs, and their
  share inside the *launch window* of the kept traces (from t = 0 until the plant first stays in
  one PWA piece for :data:`SETTLED_S`);
* **where**: the plant's piece at the worst time in the kept violating runs, with that piece's
  CLF contraction ρ_V from the design record (docs/method.md §6.1), whether the plant changed
  piece within the a + b samples before it (the window (11) looks back over, docs/method.md §5)
  and whether the controller's model piece differed from the plant's;
* **with which inputs**: violating against clean runs per sampled input (a rank statistic for a
  number, the violation share per value for a choice);
* the violated quantity against its bound over time for the worst violating run, with its
  recorded per-step margin and the worst time marked.

The sentences are generated from these numbers. :func:`drilldown` lists the worst run of every
enabled invariant, with a heading naming the invariants that run violates.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.ci_report import replay_command
from ncsverify.disturbance import delay_steps
from ncsverify.invariants import DECLARATIONS, INVARIANTS
from ncsverify.report import figures as F
from ncsverify.report.data import ResultsSet, fmt
from ncsverify.report.sections import (
    clf_certificates,
    is_text,
    ordered,
    sampled_columns,
)
from ncsverify.results import invariant_columns

__all__ = ["SETTLED_S", "Diagnosis", "diagnoses", "drilldown"]

Frames = Mapping[int, pd.DataFrame]

#: The launch window ends when the plant first stays this long in one piece (seconds).
SETTLED_S = 0.5
#: At most this many sampled inputs are named per diagnosis (the strongest differences).
_TOP_INPUTS = 3
_MIN_GROUP = 5


@dataclass(frozen=True, slots=True, kw_only=True)
class Diagnosis:
    """One violated invariant explained: sentences generated from the data, the rows of its
    input comparison, the certificate of its worst run's design and the worst run's figure."""

    name: str
    label: str
    unit: str
    worst_run: int
    sentences: tuple[str, ...]
    pieces: tuple[dict[str, Any], ...] = ()
    inputs: tuple[dict[str, Any], ...] = ()
    certificate: dict[str, Any] | None = field(default=None)
    #: The invariant whose diagnosis already shows this design's certificate (not repeated).
    certificate_shown_at: str | None = None
    figure: F.EmbeddedFigure | None = None
    trace_note: str | None = None


# ------------------------------------------------------------------------------------------
# Reading traces.
def _ts(frame: pd.DataFrame) -> float:
    t = frame["t_s"].to_numpy(dtype=float)
    return float(t[1] - t[0]) if t.size > 1 else math.nan


def _row(frame: pd.DataFrame, name: str, t_worst: float) -> int | None:
    """The trace row of an invariant's worst point at ``t_worst`` (None outside the trace)."""
    Ts = _ts(frame)
    if not math.isfinite(t_worst) or not math.isfinite(Ts):
        return None
    k = round(t_worst / Ts) - DECLARATIONS[name].worst_row_lag
    return k if 0 <= k < len(frame) else None


def launch_end_s(frame: pd.DataFrame, settled_s: float = SETTLED_S) -> float | None:
    """When the plant first stays ``settled_s`` in one piece (None: no piece column, or it
    never settles within the trace); 0 when it starts settled."""
    if "piece" not in frame.columns or len(frame) < 2:
        return None
    piece = frame["piece"].to_numpy()
    t = frame["t_s"].to_numpy(dtype=float)
    Ts = _ts(frame)
    need = max(1, round(settled_s / Ts))
    change = np.flatnonzero(piece[1:] != piece[:-1]) + 1  # rows where a new piece starts
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(piece)]])
    for s, e in zip(starts, ends, strict=True):
        if e - s >= need:
            return float(t[s])
    return None


def _look_back(rs: ResultsSet, run: int, Ts: float) -> int | None:
    """a + b of the run's design (samples): the history window of (11), from its recorded
    design delay bounds (docs/method.md §5)."""
    spec = _run_spec(rs, run)
    tau = ((spec or {}).get("network") or {}).get("design_tau_max_s") or {}
    try:
        return int(delay_steps(float(tau["controller_to_actuator"]), Ts)
                   + delay_steps(float(tau["sensor_to_controller"]), Ts))  # fmt: skip
    except (KeyError, TypeError, ValueError):
        return None


def _run_spec(rs: ResultsSet, run: int) -> dict[str, Any] | None:
    match = rs.table.index[rs.table["run_index"] == run]
    return rs.run_specs[int(match[0])] if len(match) else None


def _design_of(rs: ResultsSet, run: int) -> dict[str, Any] | None:
    """The design record (``design.json``) whose runs include ``run``."""
    for d in (rs.design or {}).get("designs") or ():
        if "error" not in d and run in d.get("runs", ()):
            return dict(d)
    return None


# ------------------------------------------------------------------------------------------
# The numbers.
def _when(runs: Sequence[tuple[int, float]], frames: Frames) -> list[str]:
    """Sentences on when the worst points fall (``runs``: the violating runs' (run, t_worst))."""
    t = np.array([w for _, w in runs], dtype=float)
    t = t[np.isfinite(t)]
    if not t.size:
        return ["No violating run has a worst time (the violation is of unknown time)."]
    q50, q90 = np.quantile(t, [0.5, 0.9])
    durations = [float(f["t_s"].iloc[-1] + _ts(f)) for f in frames.values() if len(f) > 1]
    of = f" of the {fmt(max(durations), 3)} s runs" if durations else ""
    if t.size == 1:
        out = [f"The worst point of the 1 violating run lies at t = {fmt(t[0], 3)} s{of}."]
    else:
        out = [
            f"The worst points of the {t.size} violating runs lie between t = "
            f"{fmt(t.min(), 3)} s and {fmt(t.max(), 3)} s{of} (median {fmt(q50, 3)} s, 90 % by "
            f"{fmt(q90, 3)} s)."
        ]
    ends = [e for e in (launch_end_s(f) for f in frames.values()) if e is not None]
    window = float(np.median(ends)) if ends else math.nan
    if ends and window > 0:
        inside = int((t <= window).sum())
        out.append(
            f"{inside} of {t.size} ({inside / t.size:.0%}) lie in the launch window, the first "
            f"{fmt(window, 3)} s (the median over {len(ends)} kept traces of when the plant "
            f"first stays {fmt(SETTLED_S)} s in one piece)."
        )
    elif ends:
        out.append(f"The plant starts settled (in the {len(ends)} kept traces it stays "
                   f"{fmt(SETTLED_S)} s in its first piece): the run has no launch window.")
    # Against the reference: how long after its last change before the worst point.
    after = []
    for run, w in runs:
        frame = frames.get(run)
        if frame is None or "reference" not in frame.columns or not math.isfinite(w):
            continue
        ref, ts = frame["reference"].to_numpy(float), frame["t_s"].to_numpy(float)
        changes = ts[1:][ref[1:] != ref[:-1]]
        before = changes[changes <= w]
        if before.size:
            after.append(w - float(before[-1]))
    if after:
        out.append(
            f"In {len(after)} kept violating run{'s' if len(after) > 1 else ''} the worst "
            f"point follows the last reference change before it by {fmt(min(after), 3)} to "
            f"{fmt(max(after), 3)} s (median {fmt(float(np.median(after)), 3)} s)."
        )
    return out


def _where(
    rs: ResultsSet, name: str, runs: Sequence[tuple[int, float]], frames: Frames
) -> tuple[list[str], list[dict[str, Any]]]:
    """Sentences and a per-piece table on the plant's piece at the worst time of the kept
    violating runs (``runs``: (run, t_worst))."""
    at: dict[int, int] = {}
    transitions: dict[tuple[int, int], int] = {}  # (from, to) -> runs switching so in the window
    switched = mismatch = looked = 0
    window = None
    for run, t in runs:
        frame = frames.get(run)
        if frame is None or "piece" not in frame.columns:
            continue
        k = _row(frame, name, t)
        if k is None:
            continue
        piece = frame["piece"].to_numpy()
        at[run] = int(piece[k])
        if "piece_hat" in frame.columns and int(frame["piece_hat"].iloc[k]) != int(piece[k]):
            mismatch += 1
        L = _look_back(rs, run, _ts(frame))
        if L is not None:
            window = L
            looked += 1
            # Pieces the plant was in over the interval (11) looks back over and the worst step.
            window_pieces = piece[max(0, k - L - 1) : k + 1]
            if len(set(window_pieces.tolist())) > 1:
                switched += 1
                steps = np.flatnonzero(window_pieces[1:] != window_pieces[:-1])
                for pair in {(int(window_pieces[j]), int(window_pieces[j + 1])) for j in steps}:
                    transitions[pair] = transitions.get(pair, 0) + 1
    if not at:
        return [], []
    n = len(at)
    names: dict[int, str] = {}
    rho: dict[int, float] = {}
    for run in at:
        d = _design_of(rs, run)
        for p in (d or {}).get("pieces") or ():
            names.setdefault(int(p["index"]), str(p["name"]))
            rho.setdefault(int(p["index"]), float(p["rho_v"]))
    counts = pd.Series(list(at.values())).value_counts()
    rows: list[dict[str, Any]] = []
    for piece, count in counts.items():
        r = rho.get(int(piece), math.nan)
        rows.append({
            "piece": int(piece), "name": names.get(int(piece), f"piece {piece}"),
            "runs": int(count), "rho": r,
            "certified": None if math.isnan(r) else bool(r < 1),
        })  # fmt: skip
    top = rows[0]
    cert = "" if top["certified"] is None else (
        f", ρ_V = {fmt(top['rho'], 4)}: {'certified' if top['certified'] else 'not certified'} "
        "by the design's P"
    )  # fmt: skip
    out = [
        f"In the {n} kept violating run{'s' if n > 1 else ''} the plant was at the worst time in "
        f"piece “{top['name']}” in {top['runs']}{cert}"
        + (f"; {len(rows) - 1} other piece{'s' if len(rows) > 2 else ''} in the rest."
           if len(rows) > 1 else ".")
    ]  # fmt: skip
    if looked and window is not None:
        window_set = DECLARATIONS[name].window_set
        what = f"the a + b = {window} samples that {window_set} looks back over" \
            if window_set else f"the {window} samples (a + b) before it"
        text = f"In {switched} of {looked} the plant changed piece within {what}"
        if transitions:
            (a, b), count = max(transitions.items(), key=lambda kv: (kv[1], -kv[0][0], -kv[0][1]))
            text += (f"; the most frequent change there: “{names.get(a, a)}” → "
                     f"“{names.get(b, b)}” (in {count})")  # fmt: skip
        out.append(text + ".")
        if window_set and switched >= 0.8 * looked:
            # (11) and (12) predict the history with one affine model (docs/method.md §5, §8).
            out.append(f"So {switched / looked:.0%} of these worst points follow a piece change "
                       f"inside the window over which {window_set} assumes one affine "
                       "model of the plant.")  # fmt: skip
    if mismatch:
        out.append(f"In {mismatch} of {n} the controller's model piece (from its stale "
                   "measurement) differed from the plant's at that time.")  # fmt: skip
    uncertified = sum(int(r["runs"]) for r in rows if r["certified"] is False)
    if uncertified and rho:
        out.append(f"{uncertified} of {n} worst points lie in pieces the design's P does not "
                   "certify (ρ_V ≥ 1 in the certificate table).")  # fmt: skip
    return out, rows


def _auc(x_bad: np.ndarray, x_good: np.ndarray) -> float:
    """P(X_violating > X_clean) + ½ P(=), from ranks (Mann–Whitney U / (n₁ n₂))."""
    ranks = pd.Series(np.concatenate([x_bad, x_good])).rank().to_numpy()
    n1, n2 = len(x_bad), len(x_good)
    u = ranks[:n1].sum() - n1 * (n1 + 1) / 2
    return float(u / (n1 * n2))


def _inputs(rs: ResultsSet, name: str) -> tuple[list[str], list[dict[str, Any]]]:
    """Violating against clean runs per sampled input."""
    cols = sampled_columns(rs)
    p = rs.passed(name)
    bad, good = p == 0, p == 1
    nb, ng = int(bad.sum()), int(good.sum())
    if not cols:
        return ["Nothing is sampled but the delay streams (each run's seed), so no input can be "
                "compared between violating and clean runs."], []  # fmt: skip
    if ng == 0:
        return [f"Every checked run violates {name}: there is no clean run to compare the "
                "sampled inputs with."], []  # fmt: skip
    if nb < _MIN_GROUP or ng < _MIN_GROUP:
        note = (f"Only {nb} violating and {ng} clean runs: too few to compare the sampled "
                "inputs.")  # fmt: skip
        return [note], []
    rows: list[dict[str, Any]] = []
    for path in cols:
        col = rs.table[path]
        if is_text(col):
            values = col.astype(str).to_numpy()
            shares = []
            for v in sorted(set(values.tolist())):
                sel = (values == v) & (bad | good)
                shares.append((v, int((bad & sel).sum()), int(sel.sum())))
            rates = [b / n for _, b, n in shares if n]
            rows.append({
                "path": path, "kind": "choice", "strength": max(rates) - min(rates),
                "text": "; ".join(f"{v}: {b} of {n} violate" for v, b, n in shares),
            })  # fmt: skip
            continue
        x = col.to_numpy(dtype=float)
        xb, xg = x[bad & np.isfinite(x)], x[good & np.isfinite(x)]
        if len(xb) < _MIN_GROUP or len(xg) < _MIN_GROUP:
            continue
        auc = _auc(xb, xg)
        rows.append({
            "path": path, "kind": "number", "strength": abs(auc - 0.5) * 2,
            "text": f"median {fmt(np.median(xb))} in violating against {fmt(np.median(xg))} in "
            f"clean runs; P(violating > clean) = {fmt(auc, 2)}",
        })  # fmt: skip
    rows.sort(key=lambda r: -r["strength"])
    shown = rows[:_TOP_INPUTS]
    if not shown:
        return [], []
    lead = shown[0]
    sentence = (
        f"Of the {len(rows)} sampled inputs compared ({nb} violating against {ng} clean runs), "
        f"{lead['path']} differs most: {lead['text']}."
    )
    if lead["kind"] == "number" and lead["strength"] < 0.2:
        sentence += " No input separates them clearly (0.5 would be no difference)."
    return [sentence], shown


# ------------------------------------------------------------------------------------------
# The violated quantity against its bound.
@dataclass(frozen=True, slots=True, kw_only=True)
class Quantity:
    """One signal of a trace and the bound it is checked against (NaN where unbounded)."""

    label: str
    value: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    value_hi: np.ndarray | None = None  # a range per step (u^d over the interval)
    note: str = ""  # how to read the drawing, when the bound is not the set itself


def _cols(frame: pd.DataFrame, *names: str) -> bool:
    return all(n in frame.columns for n in names)


def _n_states(frame: pd.DataFrame) -> int:
    return sum(1 for c in frame.columns if c.startswith("xd") and c[2:].isdigit())


def _binding(value: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> int:
    """The coordinate nearest to (or furthest beyond) a face at row ``k``, each measured in
    its largest box width over the run."""
    # An unbounded coordinate (a user plant's free state) has no finite width in any row.
    width = np.where(np.isfinite(hi - lo), hi - lo, -np.inf).max(axis=0)
    width = np.where(np.isfinite(width) & (width > 0), width, 1.0)
    dist = np.minimum(value[k] - lo[k], hi[k] - value[k]) / width
    dist = np.where(np.isnan(dist), np.inf, dist)
    return int(np.argmin(dist))


#: Draws an invariant's signal and bound from a kept trace: (results, trace, run, row) -> it.
_Draw = Callable[[ResultsSet, pd.DataFrame, int, int], "Quantity | None"]
#: Each invariant's drawing (:func:`quantity`), registered by name with :func:`_signal_of`.
_SIGNALS: dict[str, _Draw] = {}


def _signal_of(name: str) -> Callable[[_Draw], _Draw]:
    def register(draw: _Draw) -> _Draw:
        _SIGNALS[name] = draw
        return draw

    return register


def quantity(rs: ResultsSet, name: str, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    """The signal ``name`` checks and its bound, from the trace's columns (None when the
    trace does not hold them). An invariant without a drawing of its own (a user's,
    ``ncsverify.userinvariants``, declares margins but no signal) is drawn by its margin
    (:func:`_margin_itself`)."""
    draw = _SIGNALS.get(name)
    if draw is None:
        return None if name in INVARIANTS else _margin_itself(rs, name, frame, run, k)
    return draw(rs, frame, run, k)


def _margin_itself(rs: ResultsSet, name: str, frame: pd.DataFrame, run: int,
                   k: int) -> Quantity | None:  # fmt: skip
    """The invariant's own per-step margin against −tolerance (its violated set), or, in a
    trace kept without it, the run's worst margin from the results table at its worst time."""
    info = rs.info(name)
    n = len(frame)
    tol = np.full(n, -rs.tolerance(name) * info.scale)
    column = f"margin_{name}"
    if column in frame.columns:
        value = frame[column].to_numpy(float) * info.scale
        note = (f"{name} declares margins, not a signal of its own: its per-step margin is "
                "drawn against minus its tolerance (holds above).")  # fmt: skip
    else:
        mcol, _, _ = invariant_columns(name)
        row = rs.table.loc[rs.table["run_index"] == run]
        if row.empty or k >= n:
            return None
        value = np.full(n, np.nan)
        value[k] = float(row[mcol].iloc[0]) * info.scale
        note = (f"This trace holds no per-step margin of {name}: the run's worst margin from "
                "the results table is drawn at its worst time.")  # fmt: skip
    return Quantity(label=f"{name} margin ({info.unit})", value=value, lo=tol,
                    hi=np.full(n, np.nan), note=note)  # fmt: skip


def _n_inputs(frame: pd.DataFrame) -> int:
    """Inputs of a trace with several (columns ``u1..um``, docs/method.md §6.1.2); 0 for one."""
    return sum(1 for c in frame.columns if c.startswith("u_min") and c[5:].isdigit())


@_signal_of("I1")
def _input_in_its_box(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    m = _n_inputs(frame)
    if m and _cols(frame, *(f"u{j + 1}" for j in range(m)), *(f"u_max{j + 1}" for j in range(m))):
        v, lo, hi = (_columns(frame, name, m) for name in ("u", "u_min", "u_max"))
        i = _binding(v, lo, hi, k)  # the input nearest to (or beyond) its box at the worst row
        return Quantity(label=f"u{i + 1}_k (input {i + 1})", value=v[:, i], lo=lo[:, i],
                        hi=hi[:, i])  # fmt: skip
    if not _cols(frame, "u", "u_min", "u_max"):
        return None
    return Quantity(label=f"u_k ({rs.info('I1').unit})", value=frame["u"].to_numpy(float),
                    lo=frame["u_min"].to_numpy(float), hi=frame["u_max"].to_numpy(float))


@_signal_of("I2")
def _state_in_its_bounds(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    m = sum(1 for c in frame.columns if c.startswith("x_min"))
    if not (m and _cols(frame, *(f"x{i + 1}" for i in range(m)))):
        return None
    X = np.column_stack([frame[f"x{i + 1}"].to_numpy(float) for i in range(m)])
    X = np.vstack([X[1:], X[-1:]])  # the state reached at t_{k+1}
    lo = np.column_stack([frame[f"x_min{i + 1}"].to_numpy(float) for i in range(m)])
    hi = np.column_stack([frame[f"x_max{i + 1}"].to_numpy(float) for i in range(m)])
    lo, hi = np.where(np.isfinite(lo), lo, np.nan), np.where(np.isfinite(hi), hi, np.nan)
    bounded = np.isfinite(lo).any(axis=0) | np.isfinite(hi).any(axis=0)
    i = _binding(np.where(bounded, X, np.nan), lo, hi, k)
    return Quantity(label=f"x{i + 1}(t_(k+1))", value=X[:, i], lo=lo[:, i], hi=hi[:, i])


@_signal_of("I3")
def _input_disturbance(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    m = _n_inputs(frame)
    if m and _cols(frame, *(f"ud_hi{j + 1}" for j in range(m)), *(f"wu{j + 1}" for j in range(m))):
        w = _columns(frame, "wu", m)
        v_lo, v_hi = _columns(frame, "ud_lo", m), _columns(frame, "ud_hi", m)
        worst = np.where(np.abs(v_lo) > np.abs(v_hi), v_lo, v_hi)
        i = _binding(worst, -w, w, k)
        return Quantity(label=f"u^d of input {i + 1} over the interval", value=v_lo[:, i],
                        value_hi=v_hi[:, i], lo=-w[:, i], hi=w[:, i])  # fmt: skip
    if not _cols(frame, "ud_lo", "ud_hi", "wu"):
        return None
    w = frame["wu"].to_numpy(float)
    return Quantity(label=f"u^d over the interval ({rs.info('I3').unit})",
                    value=frame["ud_lo"].to_numpy(float),
                    value_hi=frame["ud_hi"].to_numpy(float), lo=-w, hi=w)


def _binding_coordinate(frame: pd.DataFrame, k: int, v: np.ndarray, lo: np.ndarray,
                        hi: np.ndarray, label: str, note: str = "") -> Quantity:  # fmt: skip
    """The coordinate of a vector signal nearest to (or furthest beyond) its box at row k."""
    if "frozen" in frame.columns:  # the open-mode prediction does not model x1 (§6.5)
        v[frame["frozen"].to_numpy(bool), 0] = np.nan
    i = _binding(v, lo, hi, k)
    return Quantity(label=label.format(i=i + 1), value=v[:, i], lo=lo[:, i], hi=hi[:, i],
                    note=note)  # fmt: skip


def _columns(frame: pd.DataFrame, prefix: str, m: int) -> np.ndarray:
    return np.column_stack([frame[f"{prefix}{i + 1}"].to_numpy(float) for i in range(m)])


@_signal_of("I4")
def _state_disturbance(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    m = _n_states(frame)
    if not (m and _cols(frame, *(f"wx_lo{i + 1}" for i in range(m)))):
        return None
    return _binding_coordinate(
        frame, k, _columns(frame, "xd", m), _columns(frame, "wx_lo", m),
        _columns(frame, "wx_hi", m), "x^d_{i} (7) in the box Wx_k (11)",
    )  # fmt: skip


@_signal_of("I8")
def _prediction_error(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    m = _n_states(frame)
    if not (m and _cols(frame, "wu", *(f"wxc_lo{i + 1}" for i in range(m)),
                        *(f"Bd_hat{i + 1}" for i in range(m)))):  # fmt: skip
        return None
    reach = frame["wu"].to_numpy(float)[:, None] * np.abs(_columns(frame, "Bd_hat", m))
    return _binding_coordinate(
        frame, k, _columns(frame, "pred_error", m), _columns(frame, "wxc_lo", m) - reach,
        _columns(frame, "wxc_hi", m) + reach,
        "prediction error e_{i} against the extent of W (12) in x{i}",
        note="W = B_d Wu ⊕ Wx_k is not a box: the shaded band is its extent in one coordinate, "
        "so an error inside every band can still lie outside W; the margin below is W's own.",
    )  # fmt: skip


@_signal_of("I5")
def _relaxation_ramp(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    if not _cols(frame, "lam", "ramp"):
        return None
    return Quantity(label="λ*_k against the ramp (18) (V units)",
                    value=frame["lam"].to_numpy(float), lo=np.zeros(len(frame)),
                    hi=frame["ramp"].to_numpy(float))  # fmt: skip


@_signal_of("I6")
def _relaxation_end(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    if "lam" not in frame.columns:
        return None
    n = len(frame)
    tol = float(rs.options("I6").get("lambda_tolerance", math.nan))
    return Quantity(label="λ*_k against its tolerance (V units)",
                    value=frame["lam"].to_numpy(float), lo=np.full(n, np.nan),
                    hi=np.full(n, tol))  # fmt: skip


@_signal_of("I6_tracking")
def _tracking_error(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    if not _cols(frame, "output", "reference"):
        return None
    n = len(frame)
    tol = float(rs.options("I6_tracking").get("tracking_tolerance", math.nan))
    err = np.abs(np.append(frame["output"].to_numpy(float)[1:], np.nan)
                 - frame["reference"].to_numpy(float))  # fmt: skip
    return Quantity(label="|output − reference| against its tolerance", value=err,
                    lo=np.full(n, np.nan), hi=np.full(n, tol))


@_signal_of("I7")
def _solver_status(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    if "status" not in frame.columns:
        return None
    n = len(frame)
    return Quantity(label="solver status (0 = optimal)",
                    value=frame["status"].to_numpy(float), lo=np.zeros(n), hi=np.zeros(n))


@_signal_of("I9")
def _message_ages(rs: ResultsSet, frame: pd.DataFrame, run: int, k: int) -> Quantity | None:
    n = len(frame)
    full = np.full(n, np.nan)
    if not _cols(frame, "ctrl_age_s", "meas_age_s"):
        return None
    spec = _run_spec(rs, run) or {}
    tau = (spec.get("network") or {}).get("design_tau_max_s") or {}
    Ts = _ts(frame)
    try:
        a = delay_steps(float(tau["controller_to_actuator"]), Ts) * Ts
        b = delay_steps(float(tau["sensor_to_controller"]), Ts) * Ts
    except (KeyError, TypeError, ValueError):
        return None
    ca, sc = frame["ctrl_age_s"].to_numpy(float), frame["meas_age_s"].to_numpy(float)
    use_ca = (a - ca[k]) <= (b - sc[k])
    return Quantity(
        label=("age of the applied control (ms) against a·Ts" if use_ca
               else "age of the used measurement (ms) against b·Ts"),
        value=(ca if use_ca else sc) * 1e3, lo=full, hi=np.full(n, (a if use_ca else b) * 1e3),
    )  # fmt: skip


def _figure(rs: ResultsSet, name: str, run: int, t_worst: float,
            frame: pd.DataFrame) -> tuple[F.EmbeddedFigure | None, str | None]:  # fmt: skip
    k = _row(frame, name, t_worst)
    if k is None:
        return None, f"The worst time of run {run} lies outside its kept trace."
    q = quantity(rs, name, frame, run, k)
    info = rs.info(name)
    step_col = f"margin_{name}"
    step = frame[step_col].to_numpy(float) * info.scale if step_col in frame.columns else None
    if q is None and step is None:
        return None, (f"The kept trace of run {run} holds neither the signal {name} checks nor "
                      "its per-step margin (a trace kept before they were recorded); the replay "
                      "command re-simulates it.")  # fmt: skip
    t = frame["t_s"].to_numpy(float)
    t_mark = float(t[k] + DECLARATIONS[name].worst_row_lag * _ts(frame))
    fig = F.plot_violation(
        t, q.value if q else None, q.lo if q else None, q.hi if q else None,
        value_hi=q.value_hi if q else None, label=q.label if q else "",
        step_margin=step, tolerance=rs.tolerance(name) * info.scale,
        margin_label=f"{name} margin per step ({info.unit})", t_worst=t_mark,
        pieces=frame["piece"].to_numpy() if "piece" in frame.columns else None,
        title=f"Run {run}: {name} against its bound (worst at t = {fmt(t_mark, 4)} s)",
    )  # fmt: skip
    note = q.note if q is not None and q.note else None
    if step is None:
        note = (f"This trace holds no per-step margin of {name} (kept before it was recorded): "
                "only the signal is drawn.")  # fmt: skip
    elif q is None:
        note = f"This trace does not hold the signal {name} checks: only its margin is drawn."
    return F.embed(
        fig, key=f"violation-{name}-{run}", title=f"{name} in run {run}: the violated quantity",
        alt=f"Run {run}: the quantity {name} checks against its bound over time near the worst "
        "point, and the per-step margin over the whole run, the worst time marked.",
        caption="Top: around the worst time (dashed line), the signal in the coordinate that "
        "binds there with its bound (shaded: the allowed set). Bottom: the recorded per-step "
        "margin over the run against minus the tolerance; grey ticks mark piece changes.",
    ), note  # fmt: skip


# ------------------------------------------------------------------------------------------
def diagnoses(rs: ResultsSet, frames: Frames) -> list[Diagnosis]:
    """One :class:`Diagnosis` per enabled invariant a checked run violates (failed gates first)."""
    certificates = clf_certificates(rs) or []
    shown: dict[int, str] = {}  # certificate (position) -> the diagnosis showing it
    out = []
    for name in ordered(rs):
        s = rs.invariant(name)
        if not s.enabled or not s.violations:
            continue
        info = rs.info(name)
        mcol, tcol, _ = invariant_columns(name)
        bad = rs.passed(name) == 0
        table = rs.table[bad].sort_values([mcol, "run_index"], kind="stable")
        runs = [(int(r), float(t)) for r, t in zip(table["run_index"], table[tcol], strict=True)]
        sentences = _when(runs, frames)
        where, pieces = _where(rs, name, [(r, t) for r, t in runs if r in frames], frames)
        if not any(r in frames for r, _ in runs):
            where = ["No violating run's trace was kept, so the plant's piece at the worst time "
                     "is unknown (campaign [keep])."]  # fmt: skip
        said, inputs = _inputs(rs, name)
        worst_run, t_worst = runs[0]
        cert, shown_at = None, None
        if DECLARATIONS[name].rests_on_clf:
            at = next((i for i, c in enumerate(certificates) if worst_run in c.get("runs", ())),
                      None)  # fmt: skip
            if at is not None and at in shown:
                shown_at = shown[at]
            elif at is not None:
                cert, shown[at] = certificates[at], name
        figure, note = None, None
        frame = frames.get(worst_run)
        if frame is None:
            note = (f"No trace of run {worst_run} was kept, so its {name} signal cannot be drawn "
                    "(campaign [keep]); the replay command re-simulates it.")  # fmt: skip
        else:
            figure, note = _figure(rs, name, worst_run, t_worst, frame)
        out.append(Diagnosis(
            name=name, label=info.label, unit=info.unit, worst_run=worst_run,
            sentences=tuple([*sentences, *where, *said]), pieces=tuple(pieces),
            inputs=tuple(inputs), certificate=cert, certificate_shown_at=shown_at,
            figure=figure, trace_note=note,
        ))  # fmt: skip
    return out


def drilldown(rs: ResultsSet, frames: Frames, replay_dir: str) -> list[dict[str, Any]]:
    """One entry per distinct run that is the worst (or worst violating) run of an enabled
    invariant: every invariant's run is shown (one per invariant, so no cap). Each heading
    names the invariants the run violates, then those it is the worst run of."""
    chosen: dict[int, list[str]] = {}
    signals = rs.signals
    for name in ordered(rs):
        s = rs.invariant(name)
        if not s.enabled:
            continue
        pick = s.first_violating
        if pick is not None:
            chosen.setdefault(pick.run, []).append(name)
    df = rs.table.set_index("run_index")
    sampled = sampled_columns(rs)
    out = []
    for run, worst_of in chosen.items():
        row = df.loc[run]
        margins, violated = [], []
        for name in rs.invariant_names:
            mcol, tcol, pcol = invariant_columns(name)
            if mcol not in df.columns:
                continue
            info = rs.info(name)
            passed = row[pcol]
            status = ("n/a" if passed is pd.NA or passed is None
                      else ("holds" if bool(passed) else "violated"))  # fmt: skip
            if status == "violated":
                violated.append(name)
            margins.append({
                "name": name, "unit": info.unit, "margin": fmt(float(row[mcol]) * info.scale),
                "t": fmt(row[tcol]), "status": status,
            })  # fmt: skip
        heading = [f"violates {', '.join(violated)}" if violated else "violates nothing"]
        heading.append("worst run of " + ", ".join(
            f"{n} ({'violated' if n in violated else 'holds'})" for n in worst_of))  # fmt: skip
        fig = None
        if run in frames:
            fig = F.embed(
                F.plot_run_panels(frames[run], title=f"Run {run}", max_points=800,
                                  signals=signals),
                key=f"run-{run}", title=f"Run {run}: trajectories",
                alt=f"Run {run}: vehicle speed against the reference, engine torque computed "
                "and applied, axle wrap, lambda-star with its ramp bound, and the clutch mode "
                "over time.",
                caption="The paper's Fig. 7/9 panels for this run, from its kept trace.",
            )  # fmt: skip
        out.append({
            "run": run, "worst_of": worst_of, "violated": violated,
            "heading": "; ".join(heading), "outcome": str(row["outcome"]), "margins": margins,
            "inputs": [(p, str(row[p])) for p in sampled],
            "replay": replay_command(replay_dir, run), "figure": fig,
        })  # fmt: skip
    return out
