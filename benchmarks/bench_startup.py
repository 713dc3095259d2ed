"""Start-up cost of the compiled (numba) fast paths: cold compile and cached load.

Plain script: ``python benchmarks/bench_startup.py``. ``run()`` returns ``{"name", "value",
"unit"}`` records. Each figure is the wall time of a fresh ``python -c`` that imports the solver
and the disturbance module and calls every kernel once on a tiny problem, with
``NUMBA_CACHE_DIR`` pointing at an empty folder (cold: everything compiles) and then at the same
folder again (warm: the cache written by the cold run is loaded). The same process with the
numpy kernels only (``NCSVERIFY_KERNELS=numpy``) is the reference for what a process pays
without numba.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

_SNIPPET = """
import numpy as np
from ncsverify.control.base import StepInput
from ncsverify.control.problem2 import ExactSolver, Problem2Weights, build_problem2
from ncsverify.disturbance import feedback_box, w_support_pm
solver = ExactSolver()
weights = Problem2Weights(P=np.eye(2), px=np.eye(2), qx=np.eye(2), r_weight=0.25,
    lam_weight=0.01, lam_bar_weight=1.0)
inputs = StepInput(k=0, x_hat=np.ones((1, 2)), meas_index=np.zeros(1, dtype=int),
    reference=np.zeros(1), reference_changed=np.zeros(1, dtype=bool), x_ss=np.zeros(2),
    u_ss=np.zeros(1), Ad=np.eye(2), Bd=np.array([0.0, 1.0]), fd=np.zeros(2), u_min=-1.0,
    u_max=1.0, du_max=0.5, x_min=np.full(2, -np.inf), x_max=np.full(2, np.inf))
data = build_problem2(weights, inputs, u_prev=0.0, alpha3=np.zeros(1), ramp=np.array([10.0]))
solver.solve(data)
lo, hi = feedback_box(np.eye(2), [0.0, 1.0], [0.0, 0.0], np.ones((1, 4, 2)), np.ones((1, 4)), 3,
    1, 2, np.array([0.1]))
w_support_pm(np.eye(2), np.array([[0.0, 1.0]]), np.array([0.1]), lo, hi)
"""


def _time_process(backend: str, cache_dir: str) -> float:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir, "NCSVERIFY_KERNELS": backend}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", _SNIPPET], env=env, check=True)
    return time.perf_counter() - t0


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="ncsv-numba-cache-") as cache:
        numpy_only = min(_time_process("numpy", cache) for _ in range(3))
        cold = _time_process("numba", cache)
        warm = min(_time_process("numba", cache) for _ in range(3))
    return [
        {"name": "process_numpy_backends", "value": numpy_only, "unit": "s"},
        {"name": "process_numba_cold", "value": cold, "unit": "s"},
        {"name": "process_numba_warm_cache", "value": warm, "unit": "s"},
        {"name": "numba_cold_compile", "value": cold - numpy_only, "unit": "s"},
        {"name": "numba_cached_load", "value": warm - numpy_only, "unit": "s"},
    ]


def main() -> None:
    for rec in run():
        print(f"{rec['name']:<36} {rec['value']:>10.3f} {rec['unit']}")


if __name__ == "__main__":
    main()
