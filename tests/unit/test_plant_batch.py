"""PlantBatch: R plants with their own parameters advance in one call exactly as each alone."""

import numpy as np
import pytest

from ncsverify.errors import ConfigError
from ncsverify.plant import Propagator, dc_servo, drivetrain
from ncsverify.plant.batch import PlantBatch


def _launch_states(plants):
    # Idling at rest with the engine just below the closing speed: the launch crosses open ->
    # closing (reset (29)), stuck -> moving, and the closed stage for the stiffer clutches.
    x = np.stack([p.steady_state(0.0).x_ss for p in plants])
    x[:, 2] = [p.params.closing_speed_rad_s - 1.0 for p in plants]
    return x


def test_batch_rows_equal_each_plant_alone():
    # The campaign path (plain sub-steps) does the same arithmetic per row as a plant alone.
    # (The event-locating mode bisects until the whole batch's bracket is small, so a row can
    # be located more finely in a batch than alone; it is the reference path, not batched.)
    plants = [
        drivetrain(gear=1, overrides={"k_s": ks, "closing_speed_rpm": rpm, "theta1_drive_rad": t1})
        for ks, rpm, t1 in [(7200.0, 900.0, 0.113), (6000.0, 950.0, 0.05), (8500.0, 880.0, 0.09)]
    ]
    batch = Propagator(PlantBatch(plants), substep_s=5e-4)
    x = _launch_states(plants)
    u = np.array([120.0, 90.0, 150.0])
    piece = batch.plant.piece_of(x)
    pieces_seen = [set() for _ in plants]
    singles = [Propagator(p, substep_s=5e-4) for p in plants]
    xs = [x[i : i + 1].copy() for i in range(len(plants))]
    ps = [p.piece_of(xs[i]) for i, p in enumerate(plants)]
    for step in range(120):
        dt = np.array([5e-3, 3.3e-3, 5e-3]) if step % 3 else 5e-3
        x, piece = batch.advance(x, u, dt, piece)
        for i, single in enumerate(singles):
            dti = dt[i] if np.ndim(dt) else dt
            xs[i], ps[i] = single.advance(xs[i], u[i : i + 1], dti, ps[i])
            np.testing.assert_allclose(x[i], xs[i][0], rtol=1e-12, atol=1e-12)
            assert piece[i] == ps[i][0]
            pieces_seen[i].add(int(piece[i]))
    # The trajectories really differ and cross several pieces each.
    assert not np.allclose(x[0], x[1])
    assert all(len(seen) >= 3 for seen in pieces_seen)


def test_batch_piece_of_uses_each_runs_boundaries():
    plants = [drivetrain(overrides={"closing_speed_rpm": rpm}) for rpm in (850.0, 1000.0)]
    batch = PlantBatch(plants)
    x = np.tile(plants[0].steady_state(0.0).x_ss, (2, 1))
    x[:, 2] = 900.0 * np.pi / 30.0  # between the two closing speeds
    assert list(batch.piece_of(x)) == [plants[0].piece_of(x[:1])[0], plants[1].piece_of(x[1:])[0]]
    assert batch.piece_of(x)[0] != batch.piece_of(x)[1]
    assert list(batch.piece_of(x[1:], np.array([1]))) == [plants[1].piece_of(x[1:])[0]]


def test_batch_rejects_mixed_kinds_and_wrong_run_count():
    with pytest.raises(ConfigError, match=r"plants\[1\]"):
        PlantBatch([drivetrain(), dc_servo()])
    with pytest.raises(ConfigError, match="at least one"):
        PlantBatch([])
    prop = Propagator(PlantBatch([dc_servo(), dc_servo()]), substep_s=1e-3)
    with pytest.raises(ConfigError, match="2 runs"):
        prop.advance(np.zeros((3, 2)), np.zeros(3), 1e-3)
