"""``python -m ncsverify falsify``: a found counterexample replays exactly from its stored run,
the shrunk one still violates, the folder, JUnit and exit codes are as documented."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from _smoke import short_smoke_text

from ncsverify.campaign import RunSpec
from ncsverify.cli import main
from ncsverify.results import read_results
from ncsverify.runner import n_steps, replay, run_delays


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    path = tmp_path_factory.mktemp("falsify") / "short.toml"
    path.write_text(short_smoke_text("falsify-short", runs=4, duration_s=0.6))
    return path


@pytest.fixture(scope="module")
def falsified(campaign, tmp_path_factory):
    out = tmp_path_factory.mktemp("falsify-out") / "res"
    junit = out.parent / "junit.xml"
    code = main(["falsify", str(campaign), "--invariant", "I4", "--budget", "24", "--trials",
                 "2", "--population", "8", "--shrink-budget", "40", "--out", str(out),
                 "--junit", str(junit), "--seed", "5"])  # fmt: skip
    return code, out, junit


def test_counterexample_replays_bit_for_bit_and_the_shrunk_one_still_violates(falsified):
    code, out, _ = falsified
    assert code == 1
    record = json.loads((out / "falsify.json").read_text())
    assert record["falsified"] >= 1 and "valid under the campaign's own assumptions" in (
        record["validity"])  # fmt: skip
    table = read_results(out).set_index("run_index")
    for trial in record["per_trial"]:
        if not trial["falsified"]:
            continue
        runs = [trial["best_run"], trial["shrunk"]["run"]]
        for n in runs:
            run, row, _ = replay(out, n)
            stored = table.loc[n]
            for name in ("I4", "I9", "I3"):
                a, b = row[f"{name}_margin"], stored[f"{name}_margin"]
                assert a == b or (math.isnan(a) and math.isnan(b)), (n, name, a, b)
            assert row["I4_pass"] is False and row["I9_pass"] is True
            assert row["I4_margin"] < 0
            # The stored sequences are what the run simulates (explicit, not from a seed).
            spec = json.loads(stored["run_spec_json"])
            tau_sc, _ = run_delays(RunSpec.from_dict(spec), n_steps(run))
            stored_sc = [math.inf if v == "lost" else v
                         for v in spec["network"]["sensor_to_controller"]["delays_s"]]  # fmt: skip
            assert np.array_equal(tau_sc, np.array(stored_sc)[: tau_sc.size])
            assert spec["network"]["controller_to_actuator"]["random_start"] is False
        sh = trial["shrunk"]
        assert sh["off_nominal_after"] <= sh["off_nominal_before"]
        assert sh["simulations"] <= 40 + 1


def test_replay_command_reports_identical_margins(falsified, capsys):
    _, out, _ = falsified
    record = json.loads((out / "falsify.json").read_text())
    n = next(t["shrunk"]["run"] for t in record["per_trial"] if t["falsified"])
    capsys.readouterr()
    assert main(["replay", str(out), "--run", str(n), "--out", str(out.parent / "rp")]) == 0
    text = capsys.readouterr().out
    assert "DIFFERS" not in text and "I4: stored" in text


def test_junit_has_one_failure_per_falsified_invariant_and_html_page(falsified):
    _, out, junit = falsified
    root = ET.parse(junit).getroot()
    cases = root.findall(".//testcase")
    assert [c.get("name") for c in cases] == ["I4"]
    assert cases[0].find("failure") is not None
    page = (out / "index.html").read_text()
    assert "data:image/png;base64," in page and "Delays before and after shrinking" in page
    assert "valid under the campaign" in page


@pytest.mark.parametrize(
    ("optimizer", "encoding"), [("random", "segments"), ("cross-entropy", "bursts")]
)
def test_no_counterexample_is_exit_0_and_says_so(campaign, tmp_path, capsys, optimizer, encoding):
    # I1 holds by construction of Problem 2 (the box and the rate bound), whatever the network.
    out = tmp_path / "i1"
    code = main(["falsify", str(campaign), "--invariant", "I1", "--budget", "8", "--trials", "1",
                 "--population", "8", "--optimizer", optimizer, "--encoding", encoding,
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    assert "no counterexample found in 8 simulations" in capsys.readouterr().out
    table = read_results(out)
    assert len(table) == 1 and bool(pd.notna(table["I1_margin"]).all())


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--budget", "0"], "--budget must be"),
        (["--invariant", "I99"], "--invariant must be one of"),
        (["--optimizer", "nelder"], "--optimizer"),
        (["--trials", "-1"], "--trials must be"),
        (["--population", "1"], "--population must be"),
    ],
)
def test_bad_flags_exit_2_with_one_line(campaign, tmp_path, capsys, flags, message):
    code = main(["falsify", str(campaign), "--out", str(tmp_path / "x"), *flags])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1


def test_existing_results_are_never_overwritten(campaign, tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    code = main(["falsify", str(campaign), "--out", str(tmp_path / "full")])
    err = capsys.readouterr().err
    assert code == 2 and "exists and is not empty" in err


class _Violation(Exception):
    pass


def test_hypothesis_strategies_target_margins_and_find_a_violation(campaign, monkeypatch):
    import hypothesis
    from hypothesis import given, settings

    from ncsverify.campaign import load_campaign
    from ncsverify.testing import campaign_runs, check_run

    spec = load_campaign(campaign)
    reported = []
    real_target = hypothesis.target

    def spy(observation, *, label=""):
        reported.append((label, observation))
        return real_target(observation, label=label)

    monkeypatch.setattr(hypothesis, "target", spy)

    @settings(max_examples=6, deadline=None, database=None, phases=["generate", "target"])
    @given(run=campaign_runs(spec, segments=4))
    def user_test(run):
        row = check_run(spec, run, ["I4"])
        assert reported[-1] == ("-I4 margin", -row["I4_margin"])
        if row["I4_pass"] is False:
            raise _Violation(row["I4_margin"])

    with pytest.raises(_Violation):
        user_test()
    assert reported and all(label == "-I4 margin" for label, _ in reported)


def test_known_answer_constant_delay_limit_from_phase_margin(tmp_path):
    """The DC servo loop's delay margin d* = PM/ω_c (scipy frequency response) agrees with the
    spectral radius of the delayed loop, and falsify's verdict agrees with both: no
    counterexample at the limit ⌊d*⌋ Ts, one at 1.1 × the limit."""
    from benchmarks.bench_falsify import CASES_DIR, servo_analysis

    a = servo_analysis()
    d_star, rho = a["delay_margin_samples"], a["spectral_radius_by_delay"]
    assert 1.0 < d_star < 2.0 and a["limit_s"] == 0.005
    assert rho[0] < 1 and rho[1] < 1 and all(r > 1 for r in rho[2:])
    for name, expected in (("inside", 0), ("beyond", 1)):
        code = main(["falsify", str(CASES_DIR / f"servo-known-{name}.toml"), "--invariant",
                     "I6_tracking", "--budget", "8", "--trials", "1", "--population", "4",
                     "--shrink-budget", "8", "--out", str(tmp_path / name)])  # fmt: skip
        assert code == expected, name
