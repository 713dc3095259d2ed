"""The report's "against the paper's figures" section (ncsverify.report.paper_section)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd

from ncsverify.report.paper_section import paper_section


def _frame(reference, speed, wrap, lam, mode):
    n = len(reference)
    return pd.DataFrame({"t_s": np.arange(n) * 0.005, "reference": reference, "output": speed,
                         "axle_wrap": wrap, "lam": lam, "mode": mode})  # fmt: skip


def test_scenario_1_measures_time_to_29_kmh_peak_wrap_final_lambda_and_mode_changes():
    n = 400
    speed = np.minimum(np.arange(n) * 0.1, 30.0)  # 29 km/h at sample 290: 1.45 s
    wrap = np.sin(np.arange(n)) * np.linspace(2.0, 0.0, n)
    mode = np.r_[np.ones(10), 2 * np.ones(5), 3 * np.ones(n - 15)]
    frame = _frame(np.full(n, 30.0), speed, wrap, np.r_[np.ones(n - 1), 0.0], mode)
    rs = SimpleNamespace(design={"designs": [{"feedback_label": "the set checked"}]})
    section = paper_section(rs, {0: frame, 1: frame})
    assert section is not None and section.key == "paper-figures"
    rows = {r[0]: r[2] for r in section.context["tables"][0]["rows"]}
    assert rows["time to reference"].startswith("1.450 s")
    assert rows["peak axle wrap"].startswith(f"{np.abs(wrap).max():.2f} rad/s")
    assert rows["λ* at the end"].startswith("0.000")
    assert rows["clutch mode changes"].startswith("2 (")
    assert "the set checked" in section.context["paragraphs"][1]


def test_scenario_2_counts_from_the_tip_in_and_other_references_have_no_section():
    n = 600
    ref = np.r_[np.full(100, 30.0), np.full(200, 10.0), np.full(300, 30.0)]
    speed = np.r_[np.full(100, 30.0), np.full(200, 15.0), np.minimum(15 + np.arange(300) * 0.1,
                                                                    30.0)]  # fmt: skip
    frame = _frame(ref, speed, np.zeros(n), np.zeros(n), np.full(n, 3.0))
    section = paper_section(SimpleNamespace(design=None), {3: frame})
    rows = {r[0]: r[2] for r in section.context["tables"][0]["rows"]}
    assert rows["time to reference"].startswith(f"{140 * 0.005:.3f} s")  # 29 km/h at +140
    other = _frame(np.full(n, 15.0), speed, np.zeros(n), np.zeros(n), np.zeros(n))
    assert paper_section(SimpleNamespace(design=None), {0: other}) is None
    assert paper_section(SimpleNamespace(design=None), {}) is None
