"""The surrogate's effects block: one step with each effect, the loader, numpy == torch, and the
sim's fish and the batched trainer running them."""

import json
import math

import numpy as np
import pytest
import torch

from koi.services.sim.effects import VOCABULARY, Effects, EffectsError, StepState, advance
from koi.services.sim.fish import SurrogateFish
from koi.services.sim.surrogate import ModelError, SurrogateModel, arc_pose, step_increments

T = SurrogateModel.default()


def one_step(effects, m=5, k=10, m_prev=3, turn_prev=0.0, t=0.0, x=1.5, y=1.0, yaw=0.3, tau=1.0):
    st = StepState(np.array([k]), np.array([m_prev]), np.array([turn_prev]), np.array([t]))
    out = advance(np.array([x]), np.array([y]), np.array([yaw]), np.array([m]), st, T.D, T.A, T.ramp_base, T.h,
                  Effects.from_dict(effects), tau)
    return [float(v[0]) for v in out]


def plain(m=5, k=10, x=1.5, y=1.0, yaw=0.3, tau=1.0):
    s, a = step_increments(np.array([k]), np.array([m]), T.D, T.A, T.ramp_base)
    return [float(v[0]) for v in arc_pose(np.array([x]), np.array([y]), np.array([yaw]), s, a, tau)] + [float(a[0])]


def test_no_effects_is_the_table_step():
    assert one_step({}) == pytest.approx(plain())


def test_current_drifts_by_velocity_times_h():
    x, y, yaw, _ = one_step({"current": {"vx": 0.02, "vy": -0.01}})
    px, py, pyaw, _ = plain()
    assert (x - px, y - py, yaw - pyaw) == pytest.approx((0.01, -0.005, 0.0))


def test_a_fish_released_at_rest_takes_up_the_current_over_pickup_s():
    """pickup_s: the drift is the water's velocity times 1 - exp(-(t / pickup_s)^2), t from the
    run's reset (k h into step k), trapezoidal over the step; 0 is the current at once."""
    c = {"vx": 0.02, "vy": -0.01}
    g = lambda t: 1 - math.exp(-(t / 2.0) ** 2)  # noqa: E731
    for k, tau in ((0, 1.0), (3, 1.0), (3, 0.4), (40, 1.0)):
        x, y, _, _ = one_step({"current": dict(c, pickup_s=2.0)}, k=k, tau=tau)
        px, py, _, _ = plain(k=k, tau=tau)
        t0, t1 = k * T.h, (k + tau) * T.h
        share = 0.5 * (g(t0) + g(t1))
        assert (x - px, y - py) == pytest.approx((0.02 * share * tau * T.h, -0.01 * share * tau * T.h), abs=1e-15)
    x0, _, _, _ = one_step({"current": dict(c, pickup_s=0.0)}, k=0)
    assert x0 - plain(k=0)[0] == pytest.approx(0.02 * T.h)
    eff = {"peak_speed": 0.03, "shape": "cell", "region": [0, 3, 0, 0.5]}
    slow = one_step({"pump_current": dict(eff, pickup_s=3.0)}, k=0, y=0.2)
    fast = one_step({"pump_current": eff}, k=0, y=0.2)
    base = plain(k=0, y=0.2)
    assert 0 < abs(slow[0] - base[0]) < 0.1 * abs(fast[0] - base[0])
    with pytest.raises(EffectsError, match="pickup_s must be >= 0"):
        Effects.from_dict({"current": {"vx": 0.01, "pickup_s": -1.0}})


def test_bias_inertia_and_misfit_change_the_turn():
    a = plain()[3]
    assert one_step({"actuator_bias": {"rad_per_step": 0.03}})[3] == pytest.approx(a + 0.03)
    assert one_step({"yaw_inertia": {"carry": 0.4}}, turn_prev=0.2)[3] == pytest.approx(0.6 * a + 0.4 * 0.2)
    out = one_step({"table_misfit": {"speed_factor": 1.0, "actions": [{"m": 5, "turn_factor": 0.5}]}})
    assert out[3] == pytest.approx(0.5 * a)


def test_a_negative_carry_is_a_recoil_and_a_held_input_still_turns_its_entry():
    """yaw_inertia with carry -r: a step turns (1 + r) x its entry and gives back r of the previous
    step's turn; a held input settles on the table's turn per step; carry -1 or below is refused."""
    a = plain(m=5)[3]
    assert one_step({"yaw_inertia": {"carry": -0.3}}, turn_prev=0.2)[3] == pytest.approx(1.3 * a - 0.3 * 0.2)
    turn = 0.0
    for _ in range(60):  # held input m = 5 at a k far into the run (no ramp)
        turn = one_step({"yaw_inertia": {"carry": -0.4}}, m=5, k=40, m_prev=5, turn_prev=turn)[3]
    assert turn == pytest.approx(plain(m=5, k=40)[3], abs=1e-9)
    for bad in (-1.0, 1.0):
        with pytest.raises(EffectsError, match="carry must be in"):
            Effects.from_dict({"yaw_inertia": {"carry": bad}})


def test_a_bias_with_a_slip_turns_the_track_not_the_heading():
    """slip_rad: the step's chord turned by it about the start (+ counter-clockwise), the heading
    and the arc length as without it; within the step the same angle."""
    for tau in (1.0, 0.4):
        x0, y0 = 1.5, 1.0
        bx, by, byaw, ba = one_step({"actuator_bias": {"rad_per_step": 0.03}}, tau=tau)
        x, y, yaw, a = one_step({"actuator_bias": {"rad_per_step": 0.03, "slip_rad": -0.05}}, tau=tau)
        assert (yaw, a) == pytest.approx((byaw, ba))
        assert math.hypot(x - x0, y - y0) == pytest.approx(math.hypot(bx - x0, by - y0))
        turned = math.atan2(y - y0, x - x0) - math.atan2(by - y0, bx - x0)
        assert turned == pytest.approx(-0.05)
    with pytest.raises(EffectsError, match="slip_rad must be within"):
        Effects.from_dict({"actuator_bias": {"rad_per_step": 0.0, "slip_rad": 2.0}})


def test_delay_moves_under_the_previous_command_first():
    lag = 0.1
    eff = {"actuation_delay": {"lag_s": lag}}
    # within the lag the fish still follows m_prev
    early = one_step(eff, m=6, m_prev=0, tau=lag / T.h / 2)
    ref = plain(m=0, tau=lag / T.h / 2)
    assert early[:3] == pytest.approx(ref[:3])
    turn = one_step(eff, m=6, m_prev=0)[3]
    A = T.A[:, 10 % 2]
    assert turn == pytest.approx(lag / T.h * A[0] + (1 - lag / T.h) * A[6])


def test_battery_fades_linearly_then_stays():
    s0 = math.dist(plain()[:2], (1.5, 1.0))
    eff = {"battery_fade": {"fraction_lost": 0.2, "t0": 0.0, "t1": 100.0}}
    for t, g in ((0.0, 1.0), (50.0, 0.9), (100.0, 0.8), (500.0, 0.8)):
        x, y, _, turn = one_step(eff, t=t)
        assert math.dist((x, y), (1.5, 1.0)) == pytest.approx(g * s0, rel=2e-3)  # a chord: the turn shrinks too
        assert turn == pytest.approx(g * plain()[3])


def test_battery_turn_share_sets_how_far_the_turns_fade_with_the_speed():
    s0, a0 = math.dist(plain(m=3)[:2], (1.5, 1.0)), plain()[3]
    for share in (0.0, 0.5):
        eff = {"battery_fade": {"fraction_lost": 0.2, "t0": 0.0, "t1": 100.0, "turn_share": share}}
        assert one_step(eff, t=100.0)[3] == pytest.approx((1 - 0.2 * share) * a0)
        assert math.dist(one_step(eff, m=3, t=100.0)[:2], (1.5, 1.0)) == pytest.approx(0.8 * s0, rel=2e-3)
    with pytest.raises(EffectsError, match="turn_share"):
        Effects.from_dict({"battery_fade": {"fraction_lost": 0.2, "turn_share": -1.0}})


def test_turn_speed_loss_and_speed_dependent_turning():
    s0 = math.dist(plain()[:2], (1.5, 1.0))
    a = plain()[3]
    x, y, _, _ = one_step({"turn_speed_loss": {"loss_per_rad": 0.5}})
    assert math.dist((x, y), (1.5, 1.0)) == pytest.approx(s0 * (1 - 0.5 * abs(a)), rel=1e-3)
    ramp = 1 - T.ramp_base ** -(2 + 1)
    assert one_step({"speed_dependent_turning": {"gain": 2.0}}, k=2)[3] == pytest.approx(plain(k=2)[3] * ramp ** 2)


def test_wall_effect_only_near_walls():
    eff = {"wall_effect": {"band_m": 0.3, "slowdown": 0.5, "push_speed": 0.02}}
    assert one_step(eff, x=1.5, y=1.0)[:3] == pytest.approx(plain(x=1.5, y=1.0)[:3])
    x, y, _, _ = one_step(eff, x=1.5, y=0.05, yaw=0.0, m=3)
    px, py, _, _ = plain(x=1.5, y=0.05, yaw=0.0, m=3)
    assert x - 1.5 < px - 1.5  # slowed
    assert y > py  # pushed away from the wall at y = 0


def test_pump_jet_flows_only_in_its_region():
    eff = {"pump_current": {"peak_speed": 0.04, "direction": 0.0, "region": [0.0, 3.0, 0.0, 0.5], "falloff_m": 0.05}}
    inside = one_step(eff, y=0.2)
    outside = one_step(eff, y=1.5)
    assert inside[0] - plain(y=0.2)[0] == pytest.approx(0.02, abs=1e-6)
    assert outside[0] - plain(y=1.5)[0] == pytest.approx(0.0, abs=1e-9)


def test_numpy_and_torch_agree():
    eff = Effects.from_dict({"current": {"vx": 0.01, "pickup_s": 2.0}, "actuation_delay": {"lag_s": 0.08},
                             "yaw_inertia": {"carry": 0.2}, "wall_effect": {"slowdown": 0.3},
                             "battery_fade": {"fraction_lost": 0.1}, "actuator_bias": {"rad_per_step": 0.01, "slip_rad": 0.04},
                             "pump_current": {"peak_speed": 0.03, "shape": "cell", "region": [0, 3, 0, 0.5],
                                              "pickup_s": 1.5}})
    rng = np.random.default_rng(0)
    n = 50
    args = dict(x=rng.uniform(0, 3, n), y=rng.uniform(0, 2, n), yaw=rng.uniform(-3, 3, n), m=rng.integers(0, 7, n),
                k=rng.integers(0, 30, n), mp=rng.integers(-1, 7, n), tp=rng.normal(0, 0.2, n), t=rng.uniform(0, 600, n))
    out_np = advance(args["x"], args["y"], args["yaw"], args["m"], StepState(args["k"], args["mp"], args["tp"], args["t"]),
                     T.D, T.A, T.ramp_base, T.h, eff, 0.7)
    tt = {k: torch.as_tensor(v) for k, v in args.items()}
    out_t = advance(tt["x"], tt["y"], tt["yaw"], tt["m"], StepState(tt["k"], tt["mp"], tt["tp"], tt["t"]),
                    torch.as_tensor(T.D), torch.as_tensor(T.A), T.ramp_base, T.h, eff, 0.7)
    for a, b in zip(out_np, out_t):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-12)


@pytest.mark.parametrize("shape", ["jet", "cell"])
def test_one_fish_on_floats_gives_the_batchs_numbers(shape):
    """The sim's one-fish path (plain floats through the same `advance`) equals the numpy batch to
    1e-12 with every effect on, near the walls and away from them, mid-step and at its end."""
    eff = Effects.from_dict({"current": {"vx": 0.01, "vy": -0.005, "pickup_s": 2.5}, "actuation_delay": {"lag_s": 0.08},
                             "yaw_inertia": {"carry": 0.2}, "turn_speed_loss": {"loss_per_rad": 0.3},
                             "speed_dependent_turning": {"gain": 0.5},
                             "wall_effect": {"slowdown": 0.3, "push_speed": 0.02, "band_m": 0.3},
                             "battery_fade": {"fraction_lost": 0.1}, "actuator_bias": {"rad_per_step": 0.02, "slip_rad": -0.03},
                             "table_misfit": {"speed_factor": 0.9, "actions": [{"m": 2, "turn_factor": 0.5}]},
                             "pump_current": {"peak_speed": 0.03, "shape": shape, "region": [0, 3, 0, 0.5],
                                              "pickup_s": 1.0}})
    rng = np.random.default_rng(3)
    n = 60
    args = dict(x=rng.uniform(0, 3, n), y=rng.uniform(0, 2, n), yaw=rng.uniform(-3, 3, n), m=rng.integers(0, 7, n),
                k=rng.integers(0, 30, n), mp=rng.integers(-1, 7, n), tp=rng.normal(0, 0.2, n), t=rng.uniform(0, 600, n))
    for tau in (0.3, 1.0):
        batch = advance(args["x"], args["y"], args["yaw"], args["m"], StepState(args["k"], args["mp"], args["tp"], args["t"]),
                        T.D, T.A, T.ramp_base, T.h, eff, tau)
        for f in range(n):
            one = advance(float(args["x"][f]), float(args["y"][f]), float(args["yaw"][f]), int(args["m"][f]),
                          StepState(int(args["k"][f]), int(args["mp"][f]), float(args["tp"][f]), float(args["t"][f])),
                          T.D, T.A, T.ramp_base, T.h, eff, tau)
            assert all(type(v) is float for v in one)
            np.testing.assert_allclose(one, [b[f] for b in batch], rtol=0, atol=1e-12)


def test_loader_schema_2_round_trip_and_rejections(tmp_path):
    body = T.with_effects({"current": {"vx": 0.01}}).to_dict()
    assert body["schema"] == 2 and body["effects"]["current"] == {"vx": 0.01, "vy": 0.0, "pickup_s": 0.0}
    p = tmp_path / "m.json"
    p.write_text(json.dumps(body))
    assert SurrogateModel.load(p).effects.names() == ["current"]
    assert T.to_dict()["schema"] == 1  # a table without effects stays schema 1
    for bad, msg in (({"currents": {}}, "unknown effect 'currents'"), ({"current": {"speed": 1}}, "unknown parameter"),
                     ({"actuation_delay": {"lag_s": 0.6}}, "lag_s must be in"),
                     ({"current": {"vx": "fast"}}, "must be a finite number")):
        p.write_text(json.dumps(dict(body, effects=bad)))
        with pytest.raises(ModelError, match=msg):
            SurrogateModel.load(p)
    p.write_text(json.dumps(dict(body, schema=1)))
    with pytest.raises(ModelError, match="needs schema 2"):
        SurrogateModel.load(p)
    with pytest.raises(EffectsError):
        Effects.from_dict({"table_misfit": {"actions": [{"m": 9, "turn_factor": 1}]}})
    assert set(VOCABULARY) == {"current", "pump_current", "actuation_delay", "yaw_inertia", "turn_speed_loss",
                               "speed_dependent_turning", "wall_effect", "battery_fade", "actuator_bias", "table_misfit"}


def test_fish_and_batched_trainer_run_the_same_effects():
    from koi.services.policy.learn.env import EnvConfig, FishEnv

    model = T.with_effects({"current": {"vx": 0.02, "vy": 0.01, "pickup_s": 1.5}, "yaw_inertia": {"carry": 0.3},
                            "actuation_delay": {"lag_s": 0.1}})
    env = FishEnv(EnvConfig(n_envs=1, model=model, dtype="float64", k_max=1000))
    start = (float(env.x[0]), float(env.y[0]), float(env.yaw[0]))
    fish = SurrogateFish(model)
    fish.reset(0, *start)
    for m in [3, 5, 6, 6, 1, 0, 3, 4]:
        env.step(torch.tensor([m]))
        fish.step(m)
        assert (float(env.x[0]), float(env.y[0])) == pytest.approx((fish.x, fish.y), abs=1e-9)
