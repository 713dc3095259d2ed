"""The diagnosis of violated invariants is computed from the recorded data (no simulation).

On a synthetic results folder (``test_report_render.write_synthetic``) whose kept traces get PWA
piece sequences chosen here, the diagnosis' numbers are checked against independent
computations: the quantiles and the launch-window share of the violating runs' worst times, the
piece at the worst time with its recorded ρ_V, piece changes within the a + b samples before it,
and the comparison of a sampled input between violating and clean runs (scipy's Mann–Whitney U).
"""

from __future__ import annotations

import json
import re

import lxml.html
import numpy as np
import pandas as pd
import pytest
from scipy import stats
from test_report_render import small_spec, write_synthetic

from ncsverify.report import render_report
from ncsverify.report.data import load_results_set
from ncsverify.report.diagnosis import SETTLED_S, diagnoses, launch_end_s
from ncsverify.results import DESIGN_FILE


def _launch_end_brute(piece: np.ndarray, Ts: float) -> float | None:
    """The first sample from which the piece stays constant SETTLED_S long, by brute force."""
    need = round(SETTLED_S / Ts)
    for i in range(len(piece)):
        if (i == 0 or piece[i] != piece[i - 1]) and i + need <= len(piece) \
                and np.all(piece[i:i + need] == piece[i]):
            return i * Ts
    return None


def test_launch_end_is_where_the_piece_first_settles():
    Ts = 0.005
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(50, 400))
        piece = np.repeat(rng.integers(0, 4, 40), rng.integers(1, 130, 40))[:n]
        frame = pd.DataFrame({"t_s": np.arange(len(piece)) * Ts, "piece": piece})
        assert launch_end_s(frame) == pytest.approx(_launch_end_brute(piece, Ts)) \
            if _launch_end_brute(piece, Ts) is not None else launch_end_s(frame) is None


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    spec = small_spec(runs=40, plant={"kind": "drivetrain", "gear": 1, "parameters": {
        "k_s": {"dist": "uniform-relative", "low": -0.1, "high": 0.1}}})
    tmp = tmp_path_factory.mktemp("diag") / "res"
    # I4 violated on the first 30 runs (so 10 clean ones), the rest hold.
    out = write_synthetic(tmp, spec, seed=5, violate={"I4": np.arange(40) < 30})
    # Kept traces: pieces switch 3 -> 6 -> 8 during the first 0.2 s, then stay in piece 8.
    for path in (out / "traces").glob("run_*.parquet"):
        frame = pd.read_parquet(path)
        t = frame["t_s"].to_numpy()
        piece = np.where(t < 0.1, 3, np.where(t < 0.2, 6, 8))
        frame["piece"] = piece
        frame["piece_hat"] = np.where(t < 0.25, 3, 8)
        frame.to_parquet(path)
    return out


def test_the_diagnosis_numbers_are_the_datas(folder):
    rs = load_results_set(folder)
    d = {x.name: x for x in diagnoses(rs, rs.kept_frames())}["I4"]
    table = rs.table[rs.table["I4_pass"].astype("boolean") == False]  # noqa: E712
    t = table["I4_t_worst_s"].to_numpy(float)
    first = d.sentences[0]
    assert f"worst points of the {len(t)} violating runs" in first
    assert f"between t = {t.min():.3g} s and {t.max():.3g} s" in first
    assert f"median {np.median(t):.3g} s" in first
    # Launch window: every kept trace settles in piece 8 at t = 0.2 s.
    inside = int((t <= 0.2).sum())
    assert f"{inside} of {len(t)} ({inside / len(t):.0%}) lie in the launch window, the first " \
           "0.2 s" in d.sentences[1]
    # The piece at the worst time of each kept violating run, named with its recorded ρ_V.
    record = json.loads((folder / DESIGN_FILE).read_text())
    pieces = {p["index"]: p for p in record["designs"][0]["pieces"]}
    Ts = 0.005
    kept = [r for r in rs.kept if r in set(table["run_index"])]
    at = {r: int(np.where(round(w / Ts) * Ts < 0.1, 3, np.where(round(w / Ts) * Ts < 0.2, 6, 8)))
          for r, w in zip(table["run_index"], t, strict=True) if r in kept}
    counts = pd.Series(list(at.values())).value_counts()
    assert [(p["piece"], p["runs"]) for p in d.pieces] == list(counts.items())
    for p in d.pieces:
        assert p["rho"] == pieces[p["piece"]]["rho_v"]
        assert p["certified"] == (pieces[p["piece"]]["rho_v"] < 1)
    # a + b = 8 samples for τmax = 17 ms, Ts = 5 ms: a switch (at 0.1 s or 0.2 s) within the
    # 9 samples up to the worst one.
    window = [r for r, w in zip(table["run_index"], t, strict=True) if r in kept
              and any(0 <= round(w / Ts) - round(s / Ts) <= 8 for s in (0.1, 0.2))]
    assert f"In {len(window)} of {len(at)} the plant changed piece within the a + b = 8" \
        in " ".join(d.sentences)
    # The sampled input against violations: scipy's U statistic gives P(violating > clean).
    bad = rs.table["I4_pass"].astype("boolean") == False  # noqa: E712
    x = rs.table["plant.parameters.k_s"].to_numpy(float)
    u = stats.mannwhitneyu(x[bad], x[~bad]).statistic / (bad.sum() * (~bad).sum())
    row = next(i for i in d.inputs if i["path"] == "plant.parameters.k_s")
    assert f"P(violating > clean) = {u:.2g}" in row["text"]


def test_the_certificate_sits_next_to_the_i4_diagnosis(folder, tmp_path):
    html = render_report(folder, tmp_path / "index.html").read_text(encoding="utf-8")
    doc = lxml.html.fromstring(html)
    block = doc.get_element_by_id("diagnosis-I4")
    rows = block.xpath('.//table[@class="certificate-near"]//tr[@data-piece]')
    record = json.loads((folder / DESIGN_FILE).read_text())
    assert [float(r.get("data-rho")) for r in rows] == [
        p["rho_v"] for p in record["designs"][0]["pieces"]]
    # A synthetic trace records no per-step margin: the page says so instead of drawing one.
    notes = " ".join(p.text_content() for p in block.xpath('.//p[contains(@class, "trace-note")]'))
    assert "per-step margin" in notes or block.xpath(".//figure")
    assert re.search(r"worst points of the 30 violating runs", block.text_content())
