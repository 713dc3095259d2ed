"""Conformance checkers for user extensions, re-exported by :mod:`ncsverify.testing`.

A user calls them in their own tests (Gymnasium's ``check_env`` is the model): each runs the
extension on seeded samples and raises :class:`~ncsverify.errors.ConformanceError` (an
``AssertionError``, so pytest shows it as a failed assertion) with one precise message — what
was expected, what was seen (shapes, values, the sample) — for the first broken rule:

* :func:`check_plant`: the :class:`~ncsverify.plant.base.Plant` protocol (dimensions, pieces,
  modes, constraints), ``piece_of``/``mode_of``/``output``/``reset`` shapes and types, the same
  bits for a state alone and inside a batch (docs/develop.md rule 6: a run's results never
  depend on its batch), the same result twice, and ``steady_state`` consistent with the pieces
  (an equilibrium, inside its piece, with the requested output, inside the input box).
* :func:`check_delay_process`: shape (n_runs, n_messages), float, no NaN, delivered delays
  within the declared ``[tau_min_s, tau_max_s]`` (``inf`` = lost), the same delays for the same
  seed, randomness only from the Generator passed in (the global numpy state does not matter).
* :func:`check_controller`: the Controller protocol (``ncsverify.control.base``) on seeded
  StepInputs: (R,) record fields, finite controls, determinism, batch independence, the box
  and the rate bound.
* :func:`check_invariant`: a ``ncsverify.userinvariants.UserInvariant`` on simulated traces:
  (R, K) float margins with a unit, determinism, batch independence.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ncsverify.errors import ConformanceError
from ncsverify.network.delays import check_delay_process
from ncsverify.plant.affine import AffinePiece
from ncsverify.plant.base import Constraints, SteadyState

__all__ = [
    "check_controller", "check_delay_process", "check_invariant", "check_plant", "sample_states",
    "sample_traces",
]  # fmt: skip


def _fail(what: str, message: str) -> None:
    raise ConformanceError(f"{what}: {message}")


def sample_states(plant: Any, n: int, seed: int = 0, *, scale: float = 10.0) -> np.ndarray:
    """``n`` states drawn uniformly in the plant's state box (±``scale`` where unbounded)."""
    c = plant.constraints
    lo = np.where(np.isfinite(c.x_min), c.x_min, -scale)
    hi = np.where(np.isfinite(c.x_max), c.x_max, scale)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, plant.n_x))


def _int_vector(what: str, name: str, value: Any, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        _fail(what, f"{name} of {n} states must have shape ({n},), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        _fail(what, f"{name} must return integers, got dtype {arr.dtype}")
    return arr


def check_plant(
    plant: Any,
    *,
    references: tuple[float, ...] = (),
    n_samples: int = 64,
    seed: int = 0,
    scale: float = 10.0,
) -> None:
    """Raise ConformanceError unless ``plant`` keeps the Plant protocol (module docstring).

    Parameters
    ----------
    plant : a Plant
    references : floats
        References whose steady states are checked (the campaign's reference values).
    n_samples : int
        States sampled in the state box (±``scale`` along unbounded states).
    seed : int
        Seed of the sampled states.
    """
    what = f"check_plant({type(plant).__name__})"
    for name in ("n_x", "n_u", "state_names", "input_name", "pieces", "mode_of_piece",
                 "constraints"):  # fmt: skip
        if not hasattr(plant, name):
            _fail(what, f"missing the Plant member {name!r}")
    n = plant.n_x
    if not isinstance(n, (int, np.integer)) or n < 1:
        _fail(what, f"n_x must be an int >= 1, got {n!r}")
    m = plant.n_u
    if not isinstance(m, (int, np.integer)) or m < 1:
        _fail(what, f"n_u must be an int >= 1, got {m!r}")
    if m > 1 and getattr(plant.constraints, "n_u", 1) != m:
        _fail(what, f"constraints must bound n_u = {m} inputs (u_min, u_max, du_max_per_s of "
                    f"shape ({m},)), got {np.shape(plant.constraints.u_min)}")  # fmt: skip
    if len(plant.state_names) != n:
        _fail(what, f"state_names must have n_x = {n} names, got {tuple(plant.state_names)}")
    pieces = plant.pieces
    if not isinstance(pieces, tuple) or not pieces:
        _fail(what, f"pieces must be a non-empty tuple, got {type(pieces).__name__}")
    for i, p in enumerate(pieces):
        if not isinstance(p, AffinePiece):
            _fail(what, f"pieces[{i}] must be an AffinePiece, got {type(p).__name__}")
        if p.A.shape != (n, n) or p.B.shape != (n, m) or p.f.shape != (n,):
            _fail(what, f"pieces[{i}] must have A ({n}, {n}), B ({n}, {m}), f ({n},), got "
                        f"{p.A.shape}, {p.B.shape}, {p.f.shape}")  # fmt: skip
    modes = np.asarray(plant.mode_of_piece)
    if modes.shape != (len(pieces),) or not np.issubdtype(modes.dtype, np.integer):
        _fail(what, f"mode_of_piece must be {len(pieces)} integers, got {modes!r}")
    if (modes < 1).any():
        _fail(what, f"mode numbers start at 1, got {modes.tolist()}")
    c = plant.constraints
    if not isinstance(c, Constraints):
        _fail(what, f"constraints must be a Constraints, got {type(c).__name__}")
    if c.x_min.shape != (n,):
        _fail(what, f"constraints must bound n_x = {n} states, got x_min {c.x_min.shape}")

    x = sample_states(plant, n_samples, seed, scale=scale)
    piece = _int_vector(what, "piece_of", plant.piece_of(x), n_samples)
    if (piece < 0).any() or (piece >= len(pieces)).any():
        bad = int(np.flatnonzero((piece < 0) | (piece >= len(pieces)))[0])
        _fail(what, f"piece_of({x[bad].tolist()}) = {int(piece[bad])}, not an index into "
                    f"{len(pieces)} pieces")  # fmt: skip
    mode = _int_vector(what, "mode_of", plant.mode_of(x), n_samples)
    if not np.array_equal(mode, modes[piece]):
        bad = int(np.flatnonzero(mode != modes[piece])[0])
        _fail(what, f"mode_of({x[bad].tolist()}) = {int(mode[bad])}, but its piece "
                    f"{int(piece[bad])} has mode {int(modes[piece[bad]])}")  # fmt: skip
    y = np.asarray(plant.output(x))
    if y.shape != (n_samples,) or not np.issubdtype(y.dtype, np.floating):
        _fail(what, f"output of {n_samples} states must be ({n_samples},) floats, got "
                    f"{y.shape} {y.dtype}")  # fmt: skip
    if not np.isfinite(y).all():
        bad = int(np.flatnonzero(~np.isfinite(y))[0])
        _fail(what, f"output({x[bad].tolist()}) = {y[bad]} is not finite")
    for name, fn in (("piece_of", plant.piece_of), ("output", plant.output)):
        again = np.asarray(fn(x.copy()))
        if not np.array_equal(again, piece if name == "piece_of" else y):
            _fail(what, f"{name} gave different values for the same states twice "
                        f"(nondeterministic)")  # fmt: skip
        for r in (0, n_samples // 2, n_samples - 1):
            alone = np.asarray(fn(x[r : r + 1]))
            batch = piece if name == "piece_of" else y
            if alone.shape != (1,) or alone[0] != batch[r]:
                _fail(
                    what,
                    f"{name} of state {r} alone is {alone.tolist()}, in a batch of {n_samples} "
                    f"{batch[r]!r}: results must not depend on the batch (sum each row in "
                    f"order, avoid BLAS products across rows)",
                )
    to = np.roll(piece, 1)
    reset = np.asarray(plant.reset(x.copy(), piece, to))
    if reset.shape != x.shape or not np.isfinite(reset).all():
        _fail(what, f"reset must return finite states of shape {x.shape}, got {reset.shape}")
    same = np.asarray(plant.reset(x.copy(), piece, piece))
    if same.shape != x.shape:
        _fail(what, f"reset must return shape {x.shape}, got {same.shape}")
    for ref in references:
        _check_steady_state(what, plant, float(ref))


def _check_steady_state(what: str, plant: Any, ref: float) -> None:
    ss = plant.steady_state(ref)
    if not isinstance(ss, SteadyState):
        _fail(what, f"steady_state({ref}) must return a SteadyState, got {type(ss).__name__}")
    n = plant.n_x
    if ss.x_ss.shape != (n,):
        _fail(what, f"steady_state({ref}).x_ss must have shape ({n},), got {ss.x_ss.shape}")
    piece = int(np.asarray(plant.piece_of(ss.x_ss[None, :]))[0])
    if piece != ss.piece:
        _fail(what, f"steady_state({ref}) says piece {ss.piece}, but piece_of(x_ss) = {piece}")
    p = plant.pieces[ss.piece]
    u_ss = np.atleast_1d(np.asarray(ss.u_ss, dtype=float))
    if u_ss.shape != (plant.n_u,):
        _fail(what, f"steady_state({ref}).u_ss must have {plant.n_u} entries (a float for one "
                    f"input), got shape {np.shape(ss.u_ss)}")  # fmt: skip
    dx = p.A @ ss.x_ss + p.B @ u_ss + p.f
    dx[list(ss.drifting_states)] = 0.0
    tol = 1e-8 * max(1.0, float(np.abs(ss.x_ss).max()), float(np.abs(u_ss).max()))
    if np.abs(dx).max() > tol * max(1.0, float(np.abs(p.A).max())):
        _fail(what, f"steady_state({ref}) is not an equilibrium of its piece: ẋ = {dx.tolist()}")
    y = float(np.asarray(plant.output(ss.x_ss[None, :]))[0])
    if abs(y - ref) > 1e-8 * max(1.0, abs(ref)):
        _fail(what, f"steady_state({ref}) has output {y}, not the reference")
    c = plant.constraints
    if not np.all((c.u_min <= u_ss) & (u_ss <= c.u_max)):
        _fail(what, f"steady_state({ref}).u_ss = {ss.u_ss} is outside the input box "
                    f"[{c.u_min}, {c.u_max}]")  # fmt: skip


def _step_inputs(plant: Any, n_runs: int, n_steps: int, seed: int, ts_s: float) -> tuple:
    """Seeded StepInputs of ``plant`` around its steady state at reference 0.5 (one per
    sample), with the design they were made by."""
    from ncsverify.control.base import StepInput
    from ncsverify.sim.controller_node import design_controller

    # Several inputs: the several-input node (its design is the MPC's, docs/method.md §6.1.2).
    kind, solver = ("baseline", "exact") if plant.n_u == 1 else ("mpc", "cvxpy")
    design = design_controller(plant, Ts_s=ts_s, design_reference=0.5, tau_max_sc_s=ts_s,
                               tau_max_ca_s=ts_s, kind=kind, solver=solver)  # fmt: skip
    rng = np.random.default_rng(seed)
    n = plant.n_x
    refs = rng.uniform(-1.0, 1.0, size=n_runs)
    x_ss, u_ss = design.steady_table(refs[:, None])
    x_ss, u_ss = x_ss[:, 0], u_ss[:, 0]
    c = plant.constraints
    out = []
    for k in range(n_steps):
        x_hat = x_ss + rng.normal(scale=0.1, size=(n_runs, n))
        pred = design.prediction_inputs(
            x_hat=x_hat, x_known=np.full((n_runs, 0, n), np.nan),
            u_known=np.zeros((n_runs, 0, *np.shape(u_ss)[1:])), k_local=0, x_ss=x_ss,
        )  # fmt: skip
        out.append(StepInput(
            k=k, x_hat=pred.x_hat, meas_index=np.full(n_runs, k - 1), reference=refs,
            reference_changed=np.full(n_runs, k == 0), x_ss=x_ss, u_ss=u_ss, Ad=pred.Ad,
            Bd=pred.Bd, fd=pred.fd, u_min=c.u_min, u_max=c.u_max, du_max=design.du_max,
            x_min=c.x_min, x_max=c.x_max, w_support=pred.w_support,
        ))  # fmt: skip
    return design, u_ss, out


def _one_run(inputs: Any, r: int) -> Any:
    """Run ``r``'s part of a StepInput (arrays over runs sliced to one row)."""
    from dataclasses import fields, replace

    sliced = {}
    for f in fields(inputs):
        value = getattr(inputs, f.name)
        # The bounds are per state or per input, not per run.
        bounds = ("x_min", "x_max", "u_min", "u_max", "du_max")
        if f.name not in bounds and isinstance(value, np.ndarray) and value.ndim:
            sliced[f.name] = value[r : r + 1]
    return replace(inputs, **sliced)


_RECORD_FIELDS = ("u", "lam", "ramp", "lam_w", "cost", "status", "fallback", "solve_time_s",
                  "work", "k")  # fmt: skip


def _rollout(controller: Any, u0: np.ndarray, inputs: list, what: str) -> np.ndarray:
    from ncsverify.control.base import DecisionRecord

    r = u0.shape[0]
    state = controller.initial_state(r, u0)
    us = []
    for step_input in inputs:
        out = controller.step(state, step_input)
        if not isinstance(out, tuple) or len(out) != 2:
            _fail(what, f"step must return (state, DecisionRecord), got {type(out).__name__}")
        state, record = out
        if not isinstance(record, DecisionRecord):
            _fail(what, f"step's record must be a DecisionRecord, got {type(record).__name__}")
        for name in _RECORD_FIELDS:
            value = np.asarray(getattr(record, name))
            # u has one value per input: (R,) for one input, (R, m) for m > 1.
            want = (r, *u0.shape[1:]) if name == "u" else (r,)
            if value.shape != want:
                _fail(what, f"DecisionRecord.{name} of {r} runs must have shape {want}, got "
                            f"{value.shape}")  # fmt: skip
        if not np.issubdtype(np.asarray(record.u).dtype, np.floating):
            _fail(what, f"DecisionRecord.u must be floats, got {np.asarray(record.u).dtype}")
        if not np.isfinite(record.u).all():
            _fail(what, f"the control u = {np.asarray(record.u).tolist()} is not finite")
        us.append(np.array(record.u, dtype=float))
    return np.stack(us, axis=1)


def check_controller(
    controller: Any,
    *,
    plant: Any = None,
    n_runs: int = 6,
    n_steps: int = 6,
    seed: int = 0,
    ts_s: float = 0.005,
    bounds: bool = True,
) -> None:
    """Raise ConformanceError unless ``controller`` keeps the Controller protocol: step
    returns (state, DecisionRecord) with (R,) fields (``u`` (R, m) for a plant with m > 1
    inputs), finite float controls, the same bits
    twice for the same inputs (deterministic), the same bits for a run alone and inside the
    batch (batch-independent), and (``bounds``) controls inside the input box and the rate
    bound (else I1 fails on every run).

    The inputs are seeded StepInputs of ``plant`` (default: the DC servo) around its steady
    states, as the simulator builds them.
    """
    from ncsverify.plant.linear import dc_servo

    what = f"check_controller({type(controller).__name__})"
    for name in ("initial_state", "step"):
        if not callable(getattr(controller, name, None)):
            _fail(what, f"missing the Controller method {name!r}")
    plant = dc_servo() if plant is None else plant
    design, u_ss, inputs = _step_inputs(plant, n_runs, n_steps, seed, ts_s)
    u = _rollout(controller, u_ss, inputs, what)
    again = _rollout(controller, u_ss, inputs, what)
    if not np.array_equal(u, again, equal_nan=True):
        _fail(what, "step gave other controls for the same state and inputs (nondeterministic: "
                    "keep all memory in the returned state, draw no random numbers)")  # fmt: skip
    for r in range(n_runs):
        alone = _rollout(controller, u_ss[r : r + 1], [_one_run(s, r) for s in inputs], what)
        if not np.array_equal(alone[0], u[r], equal_nan=True):
            step = int(np.argwhere(alone[0] != u[r])[0][0])
            _fail(what, f"run {r} alone got u = {alone[0][step]!r} at step {step}, in a batch of "
                        f"{n_runs} {u[r][step]!r}: a run's control must not depend on the other "
                        f"runs (sum rows in order, avoid BLAS products across runs)")  # fmt: skip
    if bounds:
        c = plant.constraints
        prev = np.concatenate([u_ss[:, None], u[:, :-1]], axis=1)
        out_box = (u < c.u_min - 1e-9) | (u > c.u_max + 1e-9)
        if out_box.any():
            r, k = map(int, np.argwhere(out_box)[0][:2])
            _fail(what, f"u = {u[r, k]} at run {r}, step {k} is outside the input box "
                        f"[{c.u_min}, {c.u_max}] (I1 would fail)")  # fmt: skip
        rate = np.abs(u - prev) > design.du_max + 1e-9
        if rate.any():
            r, k = map(int, np.argwhere(rate)[0][:2])
            _fail(what, f"u moves by {abs(u[r, k] - prev[r, k])} at run {r}, step {k}, beyond "
                        f"the rate bound {design.du_max} per sample (I1 would fail)")  # fmt: skip


def sample_traces(campaign: Any = None, *, runs: int = 4) -> tuple[Any, Any, list]:
    """Simulated traces to check an invariant on: the runs of ``campaign`` (a campaign
    mapping or file; default a short DC-servo step with delays up to one sample), simulated in
    one batch. Returns ``(trace, context, run_specs)``."""
    from ncsverify.campaign import expand, load_campaign, parse_campaign
    from ncsverify.runner import invariant_context, simulate_group

    if campaign is None:
        campaign = {
            "name": "conformance", "seed": 1, "runs": runs,
            "plant": {"kind": "dc-servo"},
            "network": {"design_tau_max_s": 0.005,
                        "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.005},
                        "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.005}},
            "reference": {"kind": "step", "name": "s", "start": 0.0, "end": 0.5, "at_s": 0.06,
                          "duration_s": 0.2},
        }  # fmt: skip
    spec = (parse_campaign(campaign, source="check_invariant") if isinstance(campaign, dict)
            else load_campaign(campaign))  # fmt: skip
    specs = list(expand(spec))
    trace, design, plants = simulate_group(specs)
    return trace, invariant_context(trace, design, plants, specs, reach=False), specs


def check_invariant(invariant: Any, *, campaign: Any = None, runs: int = 4) -> None:
    """Raise ConformanceError unless ``invariant`` (a ``ncsverify.userinvariants``
    declaration) gives (R, K) float margins with a unit, the same bits twice and the same
    margins for a run alone as inside the batch, on simulated traces (:func:`sample_traces`)."""
    from ncsverify.errors import ConfigError
    from ncsverify.runner import invariant_context, simulate_group
    from ncsverify.userinvariants import UserInvariant, evaluate

    what = f"check_invariant({getattr(invariant, 'name', type(invariant).__name__)})"
    if not isinstance(invariant, UserInvariant):
        _fail(what, f"expected a UserInvariant (@user_invariant), got {type(invariant).__name__}")
    trace, context, specs = sample_traces(campaign, runs=runs)
    try:
        result = evaluate(invariant, trace, context)
    except ConfigError as exc:
        _fail(what, str(exc))
    again = np.asarray(invariant.margins(trace, context))
    if not np.array_equal(again, result.step_margin, equal_nan=True):
        _fail(what, "margins gave other values for the same trace twice (nondeterministic)")
    if np.isnan(result.step_margin).all():
        _fail(what, "margins are NaN (not applicable) everywhere on the sample traces")
    for r, spec in enumerate(specs):
        alone, design, plants = simulate_group([spec])
        ctx = invariant_context(alone, design, plants, [spec], reach=False)
        one = np.asarray(invariant.margins(alone, ctx))
        if not np.array_equal(one[0], result.step_margin[r], equal_nan=True):
            k = int(np.flatnonzero(~((one[0] == result.step_margin[r])
                                     | (np.isnan(one[0]) & np.isnan(result.step_margin[r]))))[0])
            _fail(what, f"run {r} alone has margin {one[0][k]!r} at sample {k}, in a batch of "
                        f"{len(specs)} {result.step_margin[r][k]!r}: margins must not depend on "
                        f"the other runs")  # fmt: skip
