"""The oracle planner: the MPC's cost with the physics fish as its model, one planner for the
bench's one fish (numpy) and the trainer's batch (torch)."""

import array_api_compat.torch as xt
import numpy as np
import pytest
import torch

from koi.services.angles import wrap_angle
from koi.services.guidance import geometry
from koi.services.policy.mpc import MPCConfig, add_terminal_cost, score_pose
from koi.services.policy.oracle import OraclePlanner
from koi.services.sim.physics import PhysicsFish
from koi.services.sim.surrogate import SurrogateModel

from tests.services.policy.test_mpc import fish_near_curves


def swum_fish(n: int, seed: int, xp=np):
    """n physics fish near the starts of random curves, each having swum 3 steps of random inputs
    (so body, servos and CPG are in motion): (fish, curves, table, rows, i_prev)."""
    model = SurrogateModel.default()
    curves, table, rows, x, y, yaw, *_ = fish_near_curves(seed, (6, 8, 10), n, 0, 0.2)
    fish = PhysicsFish(n, xp=xp, device="cpu" if xp is xt else None)
    T = (lambda a: torch.as_tensor(a)) if xp is xt else np.asarray
    fish.reset(T(x), T(y), T(yaw))
    rng = np.random.default_rng(seed + 1)
    for _ in range(3):
        fish.step(T(model.X[rng.integers(0, 7, n)]))
    return fish, curves, table, rows


@pytest.mark.parametrize("horizon", [1, 2])
def test_the_batched_oracle_plans_as_the_one_fish_oracle(horizon):
    """A torch batch of fish on several paths and each fish planned alone (numpy, its own path)
    give the same actions and costs to 1e-9; the batch's state is left as it was."""
    from koi.services.guidance import path

    model = SurrogateModel.default()
    n = 6 if horizon == 1 else 3
    cfg = MPCConfig(horizon=horizon)
    fish_t, curves, table, rows = swum_fish(n, 5, xt)
    fish_n, *_ = swum_fish(n, 5)
    x, y, _ = fish_n.pose()
    i_prev = geometry.locate(table, x, y, rows).i
    tt = table.to(xt, "cpu", torch.float64)
    before = [s.clone() for s in fish_t.snapshot()]
    best_t, cost_t = OraclePlanner(fish_t, cfg).plan(tt, torch.as_tensor(model.X), torch.as_tensor(i_prev),
                                                     torch.as_tensor(rows))
    assert all(torch.equal(a, b) for a, b in zip(before, fish_t.snapshot()))
    planner = OraclePlanner(fish_n, cfg)
    for j in range(n):
        one = path.build([curves[rows[j]]])
        best, cost = planner.plan(one, model.X, i_prev[j:j + 1], None, np.array([j]))
        assert int(best[0]) == int(best_t[j])
        np.testing.assert_allclose(cost[0], cost_t[j].numpy(), atol=1e-9)


def test_the_one_step_oracles_cost_is_the_step_the_fish_then_swims():
    """For every first action, the oracle's one-step cost is the MPC's cost of the pose the fish
    itself reaches under that action (restored from a snapshot each time)."""
    model = SurrogateModel.default()
    cfg = MPCConfig(horizon=1)
    fish, curves, table, rows = swum_fish(4, 9)
    x, y, _ = fish.pose()
    i_prev = geometry.locate(table, x, y, rows).i
    best, cost = OraclePlanner(fish, cfg).plan(table, model.X, i_prev, rows)
    snap = fish.snapshot()
    for m in range(7):
        fish.restore(snap)
        fish.step(np.full(4, model.X[m]))
        px, py, pyaw = fish.pose()
        c, alive, d, alpha, _ = score_pose(table, np.zeros(4), np.ones(4, dtype=bool), px, py, wrap_angle(pyaw), i_prev,
                                           rows, 0, cfg)
        np.testing.assert_allclose(cost[:, m], add_terminal_cost(c, alive, d, alpha, cfg), atol=1e-12)
    assert np.array_equal(best, np.argmin(cost, axis=1))
    assert len(set(best.tolist()) | {int(np.argmax(cost[0]))}) > 1  # the actions differ in cost


def test_the_step_the_oracle_swam_is_the_fishs_own_step():
    """After a whole-batch plan, `step_planned(m)` leaves the fish where `step(X^m)` would (1e-12);
    once the fish has moved since the plan (a step, or a reset in place) it declines."""
    model = SurrogateModel.default()
    fish, curves, table, rows = swum_fish(5, 3, xt)
    twin, *_ = swum_fish(5, 3, xt)
    x, y, _ = fish.pose()
    tt = table.to(xt, "cpu", torch.float64)
    i_prev = torch.as_tensor(geometry.locate(table, x.numpy(), y.numpy(), rows).i)
    planner = OraclePlanner(fish, MPCConfig(horizon=1))
    X, R = torch.as_tensor(model.X), torch.as_tensor(rows)
    m = torch.tensor([0, 6, 3, 2, 5])
    planner.plan(tt, X, i_prev, R)
    assert planner.step_planned(m)
    twin.step(X[m])
    for a, b in zip(fish.snapshot(), twin.snapshot()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert not planner.step_planned(m)  # used once
    planner.plan(tt, X, i_prev, R)
    fish.reset(x[1:2], y[1:2], torch.zeros(1), torch.tensor([1]))
    assert not planner.step_planned(m)
    planner.plan(tt, X, i_prev[:2], R[:2], torch.tensor([0, 1]))
    assert not planner.step_planned(m)  # a plan for some fish only
