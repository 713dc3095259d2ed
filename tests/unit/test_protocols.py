"""The interfaces hold under the type checker (docs/develop.md rule 2): every shipped
implementation is assignable to its Protocol, and a class that does not conform is refused (so
the check can fail). One mypy run, with the project's configuration, on two small modules."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mypy")

ROOT = Path(__file__).resolve().parents[2]

CONFORMING = """
from ncsverify.control.base import Controller
from ncsverify.control.baseline import SaturatedLqr
from ncsverify.control.mpc import OneStepMpc
from ncsverify.control.problem2 import CvxpySolver, ExactSolver, Problem2Solver
from ncsverify.plant.base import Plant
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.plant.linear import LinearPlant
from ncsverify.sim.latency import RecordingController


def conform(
    dt: Drivetrain, lin: LinearPlant, mpc: OneStepMpc, lqr: SaturatedLqr,
    rec: RecordingController, exact: ExactSolver, cvx: CvxpySolver,
) -> None:
    plants: list[Plant] = [dt, lin]
    controllers: list[Controller] = [mpc, lqr, rec]
    solvers: list[Problem2Solver] = [exact, cvx]
"""

# A step taking keywords instead of a StepInput is not a Controller.
NOT_A_CONTROLLER = """
from ncsverify.control.base import Controller, ControllerState, DecisionRecord


class Keywords:
    def initial_state(self, n_runs: int, u0: float) -> ControllerState:
        raise NotImplementedError

    def step(
        self, state: ControllerState, **inputs: object
    ) -> tuple[ControllerState, DecisionRecord]:
        raise NotImplementedError


controller: Controller = Keywords()
"""


def test_shipped_implementations_satisfy_their_protocols_and_others_do_not(tmp_path):
    (tmp_path / "conforming.py").write_text(CONFORMING)
    (tmp_path / "not_a_controller.py").write_text(NOT_A_CONTROLLER)
    # In a child process: mypy raises the interpreter's recursion limit for good.
    done = subprocess.run([
        sys.executable, "-m", "mypy",
        "--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(ROOT / ".mypy_cache"),
        str(tmp_path / "conforming.py"), str(tmp_path / "not_a_controller.py"),
    ], capture_output=True, text=True, check=False)  # fmt: skip
    out, err = done.stdout, done.stderr
    errors = [line for line in (out + err).splitlines() if ": error:" in line]
    assert not [e for e in errors if "conforming.py" in e and "not_a_" not in e], out + err
    assert [e for e in errors if "not_a_controller.py" in e] == [
        next(e for e in errors if 'expression has type "Keywords", variable has type '
             '"Controller"' in e)
    ], out + err  # fmt: skip
