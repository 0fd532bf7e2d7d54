"""The MPC reference: better than LOS on seeded curves, one planner for one fish and for a batch."""

import math

import numpy as np
import pytest
import torch

from koi.services.guidance import bezier, path
from koi.services.guidance.curves import random_curve
from koi.services.loop import run_episode
from koi.services.policy.learn.evaluate import eval_curves, evaluate
from koi.services.policy.los import LOSPolicy
from koi.services.policy.mpc import MPCConfig, MPCPolicy, plan
from koi.services.sim.surrogate import SurrogateModel


def test_mpc_beats_los_on_seeded_curves():
    model = SurrogateModel.default()
    curves = eval_curves(3, 1, 3)
    res = evaluate({"mpc": lambda: MPCPolicy(model), "los": lambda: LOSPolicy(model=model)}, model, curves)
    mpc, los = res["summary"]["mpc"], res["summary"]["los"]
    assert mpc["completion"] == 1.0 and los["completion"] == 1.0
    assert mpc["e_bar"] < 0.95 * los["e_bar"], (mpc, los)
    assert mpc["e_max"] <= los["e_max"] + 0.005


def test_mpc_needs_the_path_and_the_pose():
    with pytest.raises(RuntimeError, match="needs the path"):
        MPCPolicy().act(0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="horizon"):
        MPCPolicy(cfg=MPCConfig(horizon=0))


def fish_near_curves(seed: int, degrees, n: int, m_lo: int, turn: float):
    """n fish near the starts of random curves of these degrees (fish i on curve i mod len), with a
    random heading, step, previous action (m_lo..6) and previous turn (within +-turn rad), and
    their progress samples: (curves, table, rows, x, y, yaw, k, m_prev, turn_prev, i_prev)."""
    from koi.services.guidance.geometry import locate

    rng = np.random.default_rng(seed)
    curves = [random_curve(rng, d) for d in degrees]
    table = path.build(curves)
    rows = np.arange(n) % len(curves)
    (B0,) = bezier.evaluate(table.P[rows], np.full(n, 0.1))
    x, y = B0[:, 0] + rng.uniform(-0.1, 0.1, n), B0[:, 1] + rng.uniform(-0.1, 0.1, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    k = rng.integers(0, 50, n)
    m_prev = rng.integers(m_lo, 7, n)
    turn_prev = rng.uniform(-turn, turn, n)
    return curves, table, rows, x, y, yaw, k, m_prev, turn_prev, locate(table, x, y, rows).i


def test_the_batched_plan_decides_as_the_one_fish_plan():
    """The trainer's teacher (torch, many fish on many paths) and the loop's MPC (numpy, one fish)
    are one function: the same actions and costs to 1e-9 in float64."""
    model = SurrogateModel.default()
    curves, table, rows, x, y, yaw, k, m_prev, turn_prev, i_prev = fish_near_curves(4, (6, 8, 10), 12, -1, 0.2)
    n = 12
    cfg = MPCConfig()
    tt = table.to(__import__("array_api_compat.torch", fromlist=["x"]), "cpu", torch.float64)
    T = lambda a: torch.as_tensor(a)  # noqa: E731
    best_t, cost_t = plan(tt, T(model.D), T(model.A), model.ramp_base, model.h, model.effects, T(x), T(y), T(yaw),
                          T(k), T(m_prev), T(turn_prev), T(i_prev), T(rows), cfg)
    for j in range(n):
        one = path.build([curves[rows[j]]])
        best, cost = plan(one, model.D, model.A, model.ramp_base, model.h, model.effects, x[j:j + 1], y[j:j + 1],
                          yaw[j:j + 1], k[j:j + 1], m_prev[j:j + 1], turn_prev[j:j + 1], i_prev[j:j + 1],
                          np.zeros(1, dtype=np.int64), cfg)
        assert int(best[0]) == int(best_t[j])
        np.testing.assert_allclose(cost[0], cost_t[j].numpy(), atol=1e-9)


def test_mpc_with_the_models_effects_uses_them():
    """An actuator bias the table leaves out: the MPC that models it (the effects block) follows
    better than the one that does not, on a fish that has it."""
    base = SurrogateModel.default()
    biased = base.with_effects({"actuator_bias": {"rad_per_step": 0.06}})
    P, start = random_curve(np.random.default_rng(11), 8), None
    from koi.services.guidance.curves import start_near

    start = start_near(np.random.default_rng(12), P)
    knows = run_episode(biased, P, start, MPCPolicy(biased))
    blind = run_episode(biased, P, start, MPCPolicy(base))
    assert knows["e_bar"] < blind["e_bar"]



def test_the_batched_plan_takes_each_fishs_own_effects():
    """Effects held per fish (the trainer's randomised recoil, a torch tensor) plan each fish as the
    one-fish plan with that fish's own number does: the same actions and costs to 1e-9."""
    from koi.services.sim.effects import Effects

    model = SurrogateModel.default()
    n = 10
    curves, table, rows, x, y, yaw, k, m_prev, turn_prev, i_prev = fish_near_curves(8, (6, 10), n, 0, 0.3)
    carry = np.linspace(-0.45, 0.3, n)
    cfg = MPCConfig()
    tt = table.to(__import__("array_api_compat.torch", fromlist=["x"]), "cpu", torch.float64)
    T = lambda a: torch.as_tensor(a)  # noqa: E731
    best_t, cost_t = plan(tt, T(model.D), T(model.A), model.ramp_base, model.h, Effects({"yaw_inertia": {"carry": T(carry)}}),
                          T(x), T(y), T(yaw), T(k), T(m_prev), T(turn_prev), T(i_prev), T(rows), cfg)
    plain = plan(tt, T(model.D), T(model.A), model.ramp_base, model.h, model.effects, T(x), T(y), T(yaw), T(k),
                 T(m_prev), T(turn_prev), T(i_prev), T(rows), cfg)[1]
    assert float((cost_t - plain).abs().max()) > 1e-3  # the carries act
    for j in range(n):
        one = path.build([curves[rows[j]]])
        s = slice(j, j + 1)
        best, cost = plan(one, model.D, model.A, model.ramp_base, model.h, Effects({"yaw_inertia": {"carry": float(carry[j])}}),
                          x[s], y[s], yaw[s], k[s], m_prev[s], turn_prev[s], i_prev[s], np.zeros(1, dtype=np.int64), cfg)
        assert int(best[0]) == int(best_t[j])
        np.testing.assert_allclose(cost[0], cost_t[j].numpy(), atol=1e-9)


def test_a_sequence_that_reaches_the_paths_end_has_ended_there():
    """A fish 5 cm before the end of a line, heading along it, at full speed: every first action
    takes it past the end, where the run ends; each first action then costs that pose's distance to
    the end point alone (no second step, no terminal heading term), and the plan takes the action
    that lands nearest the end."""
    from koi.services.sim.effects import StepState, advance

    model = SurrogateModel.default()
    table = path.build([np.array([[0.5, 1.0], [1.5, 1.0]])])
    x, y, yaw, k = np.full(7, 1.45), np.full(7, 1.0), np.zeros(7), np.full(7, 20)
    m_prev, turn_prev = np.full(7, 3), np.zeros(7)
    best, cost = plan(table, model.D, model.A, model.ramp_base, model.h, model.effects, x[:1], y[:1], yaw[:1], k[:1],
                      m_prev[:1], turn_prev[:1], np.array([90]), np.zeros(1, dtype=np.int64), MPCConfig(horizon=2))
    m = np.arange(7)
    x1, y1, _, _ = advance(x, y, yaw, m, StepState(k, m_prev, turn_prev, k * model.h), model.D, model.A,
                           model.ramp_base, model.h, model.effects)
    assert np.all(x1 > 1.5)  # past the end
    to_end = np.hypot(x1 - 1.5, y1 - 1.0)
    np.testing.assert_allclose(cost[0], to_end, atol=1e-9)
    assert int(best[0]) == int(np.argmin(to_end))
