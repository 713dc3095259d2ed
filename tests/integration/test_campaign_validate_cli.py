"""``python -m ncsverify validate FILE``: exit 0 on every shipped campaign, 2 on bad files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ncsverify.campaign.strategies import BAD_CAMPAIGN_MUTATIONS, minimal_campaign, to_toml

ROOT = Path(__file__).parents[2]
CAMPAIGNS = sorted((ROOT / "campaigns").glob("*.toml"))

# One interpreter runs the CLI entry point on many files (an interpreter per file would cost
# ~2 s of imports each); stdout/stderr of each call are captured separately.
_DRIVER = r"""
import contextlib, io, json, sys
from ncsverify.cli import main
out = []
for path in sys.argv[1:]:
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        try:
            code = main(["validate", path])
        except SystemExit as exc:
            code = exc.code
    out.append({"path": path, "code": code, "stdout": so.getvalue(), "stderr": se.getvalue()})
print(json.dumps(out))
"""


def _validate_many(paths: list[Path]) -> list[dict]:
    res = subprocess.run(
        [sys.executable, "-c", _DRIVER, *map(str, paths)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return json.loads(res.stdout)


def _python_m(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ncsverify", "validate", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_python_m_validate_exit_codes(tmp_path):
    good = _python_m(ROOT / "campaigns" / "smoke.toml")
    assert good.returncode == 0, good.stderr
    assert "campaign   smoke" in good.stdout and "plant.parameters.k_s" in good.stdout
    bad = tmp_path / "bad.toml"
    m = minimal_campaign()
    m["network"]["sensor_to_controller"]["tau_max_s"] = -0.001
    bad.write_text(to_toml(m), encoding="utf-8")
    res = _python_m(bad)
    assert res.returncode == 2
    assert "network.sensor_to_controller.tau_max_s must be > 0, got -0.001" in res.stderr
    assert "Traceback" not in res.stderr


def test_every_shipped_campaign_and_every_bad_file(tmp_path):
    paths = list(CAMPAIGNS)
    for i, (_label, mutate, _key) in enumerate(BAD_CAMPAIGN_MUTATIONS):
        path = tmp_path / f"bad{i}.toml"
        path.write_text(to_toml(mutate(minimal_campaign())), encoding="utf-8")
        paths.append(path)
    syntax = tmp_path / "syntax.toml"
    syntax.write_text("name = 'x'\nseed = = 1\nruns = 3\n", encoding="utf-8")
    paths.append(syntax)
    results = _validate_many(paths)
    shipped, bad, last = results[: len(CAMPAIGNS)], results[len(CAMPAIGNS) : -1], results[-1]
    for path, res in zip(CAMPAIGNS, shipped, strict=True):
        assert res["code"] == 0, res
        assert f"campaign   {path.stem}" in res["stdout"] and "sampled" in res["stdout"]
        # The feedback box the controller designs for and I4 checks (docs/method.md §5.1).
        expected = "pwa" if path.stem.endswith("-pwa") else "paper"
        assert f"wx box     {expected}: " in res["stdout"], res["stdout"]
    for (label, _m, key), res in zip(BAD_CAMPAIGN_MUTATIONS, bad, strict=True):
        assert res["code"] == 2, (label, res)
        assert key in res["stderr"], (label, res["stderr"])
    assert last["code"] == 2 and "line 2" in last["stderr"]
