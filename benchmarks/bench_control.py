"""Per-step solve time of the Problem 2 solvers on the drivetrain (docs/method.md §6.2).

Plain script: ``python benchmarks/bench_control.py``. ``run()`` returns a list of
``{"name", "value", "unit"}`` records; ``main()`` prints them.

Workload: the 1st-gear drivetrain, CLF designed on the mode of the 30 km/h steady state
(paper weights, P scaled to 1e4, q = 0.02), delays a = 4, b = 4 (τmax = 3.4 Ts) giving W from
ncsverify.disturbance. A closed-loop trajectory from the 10 km/h to the 30 km/h steady state on
that mode's discrete model (exact solver, sampled timing with a constant 1-sample delay each way)
provides realistic per-step Problem 2 data; both solvers are timed on the same data, each in a
loop of its own over the steps (as a controller calls it once per sample). The exact solve right
after a cvxpy solve (caches evicted) is reported too: ``exact_step_R1_cold_median``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ncsverify.control.base import ControllerState, StepInput
from ncsverify.control.clf import synthesize_clf
from ncsverify.control.mpc import OneStepMpc
from ncsverify.control.problem2 import get_solver
from ncsverify.disturbance import feedback_box, forward_set, w_support_pm

TS_S = 0.005
A_MAX = B_MAX = 4


def _setup():
    from ncsverify.plant import discretize_zoh, drivetrain

    dt = drivetrain(gear=1)
    ss30 = dt.steady_state(30.0)
    ss10 = dt.steady_state(10.0)
    piece = dt.pieces[ss30.piece]
    model = discretize_zoh(piece.A, piece.B, piece.f, TS_S)
    ad, bd, fd = model.Ad, np.ravel(model.Bd), np.ravel(model.fd)
    design = synthesize_clf(ad, bd)
    c = dt.constraints
    return dt, ss10, ss30, ad, bd, fd, design, c


def _trajectory(n_steps=400):
    """Problem 2 inputs per step along a closed-loop 10 -> 30 km/h run."""
    _, ss10, ss30, ad, bd, fd, design, c = _setup()
    mpc = OneStepMpc(P=design.P)
    du = c.du_max_per_s * TS_S
    w = forward_set(c.u_min, c.u_max, du, A_MAX)
    x = ss10.x_ss.copy()
    xs, us, steps = [x.copy()], [], []
    state = mpc.initial_state(1, ss10.u_ss)
    for k in range(n_steps):
        x_hat = xs[max(0, k - 1)]
        lo, hi = feedback_box(ad, bd, fd, np.array(xs), np.array([*us, 0.0]), k, A_MAX, B_MAX, w)
        inputs = StepInput(
            k=k,
            x_hat=x_hat[None],
            meas_index=np.array([max(0, k - 1)]),
            reference=np.array([30.0]),
            reference_changed=np.array([k == 0]),
            x_ss=ss30.x_ss[None],
            u_ss=np.array([ss30.u_ss]),
            Ad=ad,
            Bd=bd,
            fd=fd,
            u_min=c.u_min,
            u_max=c.u_max,
            du_max=du,
            x_min=c.x_min,
            x_max=c.x_max,
            w_support=w_support_pm(design.P, bd, w, lo, hi)[None],
        )
        steps.append((state, inputs))
        state, rec = mpc.step(state, inputs)
        us.append(rec.u[0])
        u_applied = us[max(0, k - 1)]
        x = ad @ x + bd * u_applied + fd
        xs.append(x.copy())
    speed_kmh = float(xs[-1][4] * 0.2945 * 3.6)
    return mpc, steps, speed_kmh


def _data(mpc, state, inputs):
    """The controller's own Problem 2 for one step (``OneStepMpc.problem``)."""
    return mpc.problem(state, inputs)[0]


def _time(fn, reps=1):
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn()
    return (time.perf_counter() - t0) / reps, out


def _per_step(fn, items, rounds):
    """Wall time of ``fn(item)`` per item, every item ``rounds`` times, in a loop of its own."""
    times = []
    for _ in range(rounds):
        for item in items:
            t0 = time.perf_counter()
            fn(item)
            times.append(time.perf_counter() - t0)
    return np.asarray(times)


def run() -> list[dict]:
    mpc, steps, speed_kmh = _trajectory()
    datas = [_data(mpc, *s) for s in steps]
    exact, cvx = get_solver("exact"), get_solver("cvxpy")
    cvx.solve(datas[0])  # build the DPP problem once, outside the timing
    for d in datas[:20]:
        exact.solve(d)
    # Each solver runs the trajectory's steps in its own loop, as a controller calls it once per
    # sample; the rounds alternate so load drifts hit both. The "cold" figure is the exact solve
    # right after a cvxpy solve has evicted its code and data from the caches.
    t_exact, t_cvx, t_build = [], [], []
    for _ in range(3):
        t_exact.append(_per_step(exact.solve, datas, 2))
        t_cvx.append(_per_step(cvx.solve, datas, 1))
        t_build.append(_per_step(lambda s: _data(mpc, *s), steps, 1))
    t_exact, t_cvx, t_build = map(np.concatenate, (t_exact, t_cvx, t_build))
    t_cold, max_gap = [], 0.0
    for d in datas:
        sc = cvx.solve(d)
        t0 = time.perf_counter()
        se = exact.solve(d)
        t_cold.append(time.perf_counter() - t0)
        if se.status[0] == 0 and sc.status[0] == 0:
            max_gap = max(max_gap, abs(se.cost[0] - sc.cost[0]) / max(1.0, abs(sc.cost[0])))
    # Batched: 1000 runs, states from the trajectory with small perturbations.
    rng = np.random.default_rng(0)
    r = 1000
    pick = rng.integers(0, len(steps), r)
    x_hat = np.vstack([steps[i][1].x_hat for i in pick]) * (1 + 1e-3 * rng.normal(size=(r, 5)))
    first = steps[0][1]
    state = ControllerState(
        u_prev=np.concatenate([steps[i][0].u_prev for i in pick]),
        lam_prev=np.concatenate([steps[i][0].lam_prev for i in pick]),
        k=np.concatenate([steps[i][0].k for i in pick]),
    )
    big = replace(
        first,
        x_hat=x_hat,
        meas_index=np.concatenate([steps[i][1].meas_index for i in pick]),
        reference=np.repeat(first.reference, r),
        x_ss=np.repeat(first.x_ss, r, 0),
        u_ss=np.repeat(first.u_ss, r),
        w_support=np.vstack([steps[i][1].w_support for i in pick]),
        reference_changed=np.concatenate([steps[i][1].reference_changed for i in pick]),
    )
    d_big = _data(mpc, state, big)
    exact.solve(d_big)
    t_big, _ = _time(lambda: exact.solve(d_big), reps=5)
    med_e, med_c = float(np.median(t_exact)), float(np.median(t_cvx))
    return [
        {"name": "exact_step_R1_median", "value": med_e * 1e6, "unit": "us"},
        {
            "name": "exact_step_R1_p99",
            "value": float(np.percentile(t_exact, 99)) * 1e6,
            "unit": "us",
        },
        {"name": "cvxpy_step_R1_median", "value": med_c * 1e6, "unit": "us"},
        {"name": "cvxpy_step_R1_p99", "value": float(np.percentile(t_cvx, 99)) * 1e6, "unit": "us"},
        {"name": "speedup_cvxpy_over_exact_median", "value": med_c / med_e, "unit": "x"},
        {
            "name": "exact_step_R1_cold_median",
            "value": float(np.median(t_cold)) * 1e6,
            "unit": "us",
        },
        {
            "name": "speedup_cvxpy_over_exact_cold_median",
            "value": med_c / np.median(t_cold),
            "unit": "x",
        },
        {
            "name": "build_problem2_R1_median",
            "value": float(np.median(t_build)) * 1e6,
            "unit": "us",
        },
        {"name": "exact_per_run_step_R1000", "value": t_big / r * 1e6, "unit": "us"},
        {"name": "speedup_cvxpy_R1_over_exact_R1000", "value": med_c / (t_big / r), "unit": "x"},
        {"name": "max_rel_cost_gap_exact_vs_cvxpy", "value": max_gap, "unit": "1"},
        {"name": "clf_rows_p", "value": float(mpc.P.shape[0]), "unit": "rows"},
        {"name": "trajectory_final_speed", "value": speed_kmh, "unit": "km/h"},
    ]


def main() -> None:
    for rec in run():
        print(f"{rec['name']:<36} {rec['value']:>14.4g} {rec['unit']}")


if __name__ == "__main__":
    main()
