"""The batched env runs the services' code: same poses, observations and rewards as the single-fish
path (SurrogateFish + Follower) under the same actions; and the Gymnasium env passes check_env."""


import gymnasium as gym
import numpy as np
import pytest
import torch

from koi.services.guidance.curves import random_curve
from koi.services.guidance.follower import Follower
from koi.services.policy.learn.env import LINE, EnvConfig, FishEnv
from koi.services.policy.learn.gym_env import ENV_ID, PathFollowingEnv
from koi.services.sim.fish import SurrogateFish
from koi.services.sim.surrogate import SurrogateModel


def single_fish(path, start, actions, end_counts):
    """Poses, observations and rewards from the services' single-fish path."""
    model = SurrogateModel.default()
    fish, tr = SurrogateFish(model), Follower(path, end_counts=end_counts)
    fish.reset(0, *start)
    out = []
    o = tr.observe(0, 0, fish.x, fish.y, fish.yaw)
    out.append((fish.x, fish.y, fish.yaw, o.t_a, o.v, o.d, o.alpha, o.beta, o.reward, o.done))
    for m in actions:
        if o.done:
            break
        fish.step(m)
        o = tr.observe(0, fish.k, fish.x, fish.y, fish.yaw)
        out.append((fish.x, fish.y, fish.yaw, o.t_a, o.v, o.d, o.alpha, o.beta, o.reward, o.done))
    return np.array(out, dtype=np.float64)


@pytest.mark.parametrize("curve", ["line", "bezier"])
def test_batched_env_equals_single_fish(curve):
    rng = np.random.default_rng(5)
    n, K = 6, 40
    if curve == "line":
        from koi.services.policy.learn.env import LINE

        paths = [LINE]
    else:
        paths = [random_curve(rng, d) for d in (6, 8, 10)]
    env = FishEnv(EnvConfig(n_envs=n, curve=curve, dtype="float64", seed=1), paths=paths)
    rows = torch.tensor([i % len(paths) for i in range(n)])
    starts = []
    for i in range(n):
        P = paths[i % len(paths)]
        starts.append((P[0, 0] + 1.0 + 0.02 * i if curve == "line" else P[0, 0], P[0, 1] - 0.05 * i, 0.1 * i - 0.2))
    env.reset(starts=torch.tensor(starts), rows=rows)
    actions = rng.integers(1, 6, (K, n))
    got = [[] for _ in range(n)]
    alive = np.ones(n, dtype=bool)
    for i in range(n):
        got[i].append((env.x[i].item(), env.y[i].item(), env.yaw[i].item(), *env.obs_raw[i].tolist(), 0.0, False))
    for t in range(K):
        _, r, done, info = env.step(torch.as_tensor(actions[t]))
        for i in np.nonzero(alive)[0]:
            got[i].append((*info["final_pose"][i].tolist(), *info["final_obs"][i].tolist(), r[i].item(), bool(done[i])))
            alive[i] = not bool(done[i])
    for i in range(n):
        ref = single_fish(paths[i % len(paths)], starts[i], actions[:, i], end_counts=curve != "line")
        mine = np.array(got[i], dtype=np.float64)
        assert mine.shape == ref.shape
        np.testing.assert_allclose(mine, ref, atol=1e-9)


def test_auto_reset_and_episode_reward():
    env = FishEnv(EnvConfig(n_envs=64, seed=3))
    finished = []
    for _ in range(120):
        _, r, done, info = env.step(torch.full((64,), 3))
        finished += info["episode_reward"][done].tolist()
        assert torch.all(env.k[done] == 0)
    assert len(finished) >= 64  # every fish ended at least once (time limit at 100 at the latest)
    assert all(-1.0 <= f <= 1.0 for f in finished)


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (5,) and obs[1] == 0.0 and 0 < obs[2] < 0.643


def test_gym_env_truncates_at_k_max():
    env = PathFollowingEnv(k_max=5)
    env.reset(seed=0, options={"start": (1.0, 0.0, 0.0)})
    outs = [env.step(3) for _ in range(5)]
    assert [o[2] for o in outs] == [False] * 5 and [o[3] for o in outs] == [False] * 4 + [True]


def test_reset_with_a_path_starts_on_that_path_and_does_not_stick():
    """options={"path": P} starts near P's start point (inside the tank), the first step is not
    off the path, and the next plain reset is back on the training line."""
    from koi.services.guidance.bezier import evaluate
    from koi.services.guidance.curves import TANK, random_curve

    P = random_curve(np.random.default_rng(11), 6)
    env = PathFollowingEnv()
    obs, info = env.reset(seed=1, options={"path": P})
    (B0,) = evaluate(P, np.array([0.0]))
    assert np.hypot(info["x"] - B0[0, 0], info["y"] - B0[0, 1]) <= 0.16
    assert 0 < info["x"] < TANK[0] and 0 < info["y"] < TANK[1]
    assert 0 < obs[2] <= 0.16  # d: on the right of the curve, as the curve generator's starts
    _, _, terminated, _, step_info = env.step(3)
    assert not terminated and step_info["reason"] is None
    obs, info = env.reset(seed=2)
    assert info["x"] == 1.0 and -0.643 < info["y"] <= 0.0  # the training line again
    assert env.control_points is LINE


def test_registration_and_rgb_render():
    spec = gym.spec(ENV_ID)
    assert spec.max_episode_steps == 100 and spec.reward_threshold == 0.94
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step(3)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 100
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10  # a drawing, not a blank frame


def test_make_vec_gives_the_batched_env():
    from koi.services.policy.learn.gym_env import PathFollowingVectorEnv

    venv = gym.make_vec(ENV_ID, num_envs=16, vectorization_mode="vector_entry_point")
    assert isinstance(venv, PathFollowingVectorEnv) and venv.num_envs == 16
    obs, _ = venv.reset(seed=4)
    assert obs.shape == (16, 5) and obs.dtype == np.float32
    assert venv.observation_space.shape == (16, 5)
    ends = 0
    for _ in range(101):
        obs, r, term, trunc, info = venv.step(np.full(16, 3))
        assert r.shape == (16,) and not np.any(term & trunc)
        ends += int(np.sum(term | trunc))
        assert np.array_equal(info["_final_obs"], term | trunc)
    assert ends >= 16  # the time limit ends every run by step 100
    obs2, _ = venv.reset(seed=4)
    assert np.array_equal(obs2, venv.reset(seed=4)[0])


def test_episode_reward_is_the_mean_of_the_step_rewards():
    """The stop rule of koi train reads episode_reward: it must be the mean of that run's rewards."""
    env = FishEnv(EnvConfig(n_envs=8, seed=5, dtype="float64"))
    sums, steps, checked = torch.zeros(8, dtype=torch.float64), torch.zeros(8), 0
    gen = torch.Generator().manual_seed(0)
    for _ in range(150):
        _, r, done, info = env.step(torch.randint(0, 7, (8,), generator=gen))
        sums += r
        steps += 1
        for i in torch.nonzero(done)[:, 0].tolist():
            assert info["episode_reward"][i].item() == pytest.approx(sums[i].item() / steps[i].item(), abs=1e-12)
            assert info["episode_length"][i].item() == steps[i].item()
            sums[i], steps[i] = 0.0, 0
            checked += 1
        assert torch.all(torch.isnan(info["episode_reward"][~done]))
    assert checked >= 8


def test_the_module_qualified_id_registers_itself():
    """gymnasium.make("koi.services.policy.learn:koi/PathFollowing-v0") works without importing Koi first."""
    import subprocess
    import sys

    code = ("import gymnasium as gym; e = gym.make('koi.services.policy.learn:koi/PathFollowing-v0'); "
            "o, _ = e.reset(seed=0); print(o.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "(5,)", out.stderr


def test_the_physics_env_swims_as_the_physics_fish_and_observes_as_guidance():
    """PhysicsFishEnv: the physics fish (numpy reference) under the same inputs reaches the same
    poses, and guidance's Follower sees them as the env's observations."""
    from koi.services.policy.learn.env import PhysicsFishEnv
    from koi.services.angles import wrap_angle
    from koi.services.sim.physics import PhysicsFish

    rng = np.random.default_rng(2)
    P = random_curve(rng, 8)
    env = PhysicsFishEnv(EnvConfig(n_envs=3, curve="bezier8", seed=0), paths=[P])
    starts = torch.tensor([[P[0, 0], P[0, 1] - 0.05 * i, 0.2 * i - 0.2] for i in range(3)], dtype=torch.float64)
    env.reset(starts=starts)
    ref = PhysicsFish(3)
    ref.reset(starts[:, 0].numpy(), starts[:, 1].numpy(), starts[:, 2].numpy())
    X = SurrogateModel.default().X
    follower = [Follower(P) for _ in range(3)]
    for i in range(3):
        follower[i].observe(0, 0, *starts[i].tolist())
    for k in range(4):
        m = rng.integers(0, 7, 3)
        _, _, done, info = env.step(torch.as_tensor(m))
        ref.step(X[m])
        x, y, yaw = ref.pose()
        pose = info["final_pose"].numpy()
        np.testing.assert_allclose(pose, np.stack([x, y, wrap_angle(yaw)], -1), atol=1e-6)
        for i in range(3):
            o = follower[i].observe(0, k + 1, *pose[i].tolist())
            np.testing.assert_allclose(info["final_obs"][i].numpy(), [o.t_a, o.v, o.d, o.alpha, o.beta], atol=1e-9)
        assert not bool(done.any())


def test_koi_train_on_the_physics_fish(tmp_path):
    from koi.services.policy.learn import train

    out = tmp_path / "phys"
    rc = train.main(["--engine", "physics", "--curve", "bezier", "--envs", "8", "--max-seconds", "2", "--out", str(out),
                     "--no-progress", "--eval-episodes", "20", "--checkpoint-seconds", "0"])
    assert rc == 0
    import json

    doc = json.loads((out / "train.json").read_text())
    assert doc["config"]["engine"] == "physics" and doc["train"]["env_steps"] > 0
    assert (out / "policy.onnx").exists()


@pytest.mark.parametrize("curve", ["line", "bezier"])
def test_compiled_env_gives_the_eager_numbers_through_resets(curve):
    """compile=True (the step and its bookkeeping in one graph, the reset fish's start, their
    observation included, in one graph for any number of them) gives the eager env's observations,
    rewards, ends and episode statistics, step by step, while runs
    end and restart (random actions: many go off the path), and draws the same starts: on the line
    (closed forms) and on curves (the sample searches and Newton refinements); a reset from given
    starts on given paths too. On the line the compiled step resets fish in its own graph, with the
    draws read from a pool (`pooled`); its graph is given 5 slots here, so that steps with more ends
    reset the rest after it; the battery fade's session clocks are drawn too."""
    n, steps = 48, 30
    model = SurrogateModel.default().with_effects({"battery_fade": {"fraction_lost": 0.2, "t0": 0.0, "t1": 100.0}})
    envs = [FishEnv(EnvConfig(n_envs=n, curve=curve, n_curves=8, dtype="float64", seed=3, compile=c, model=model))
            for c in (False, True)]
    assert envs[1].pooled == (curve == "line") and not envs[0].pooled
    assert envs[0].np_core is not None and envs[1].np_core is None  # the eager env's step runs on numpy
    if envs[1].pooled:
        envs[1].cap = 5
    gen = torch.Generator().manual_seed(1)
    resets = past_cap = 0
    for step in range(steps):
        if step == 15:
            starts = torch.tensor([[0.1, -0.05, 0.2], [0.3, 0.02, -0.1], [0.0, 0.1, 0.0]], dtype=torch.float64)
            for env in envs:
                env.reset(torch.tensor([3, 7, 11]), starts=starts, rows=[0, env.table.n_paths - 1, 0])
            torch.testing.assert_close(envs[1].obs_raw, envs[0].obs_raw, rtol=0, atol=1e-9)
        m = torch.randint(0, 7, (n,), generator=gen)
        (oa, ra, da, ia), (ob, rb, db, ib) = envs[0].step(m), envs[1].step(m)
        torch.testing.assert_close(ob, oa, rtol=0, atol=1e-9)
        torch.testing.assert_close(rb, ra, rtol=0, atol=1e-9)
        assert torch.equal(da, db)
        assert set(ia) == set(ib)
        for key in ia:  # the episode statistics, final observations and poses too
            torch.testing.assert_close(ib[key], ia[key], rtol=0, atol=1e-9, equal_nan=True)
        resets += int(da.sum())
        past_cap += int(da.sum()) > 5
    assert resets > 10  # the reset path ran, with several different numbers of fish
    assert past_cap > 0 and float(envs[0].t_session.std()) > 1.0  # more ends than slots; clocks drawn


def test_the_tanks_pump_and_walls_are_not_on_the_open_water_line():
    """The training line runs 30 m through open water: a corrected model's wall effect and pump
    (tank frame, walls at y = 0 and x = 3) must not act there, while a uniform current does; on
    curves, which lie in the tank, they act."""
    tank = {"wall_effect": {"band_m": 0.3, "slowdown": 0.8, "push_speed": 0.05},
            "pump_current": {"peak_speed": 0.05, "direction": 0.0, "region": [0.0, 3.0, 0.0, 0.5], "falloff_m": 0.15}}
    current = {"current": {"vx": 0.0, "vy": 0.03}}

    def poses(curve, effects):
        env = FishEnv(EnvConfig(n_envs=32, curve=curve, seed=3, dtype="float64",
                                model=SurrogateModel.default().with_effects(effects)))
        for _ in range(6):
            env.step(torch.full((32,), 3))
        return env.x.clone(), env.y.clone()

    plain = poses("line", {})
    assert all(torch.equal(a, b) for a, b in zip(poses("line", tank), plain))
    assert not torch.allclose(poses("line", current)[1], plain[1])
    on_curves, clean = poses("bezier", tank), poses("bezier", {})
    assert not torch.allclose(on_curves[0], clean[0])


def test_a_randomised_recoil_is_drawn_per_fish_at_each_reset_and_steps_each_fish_by_its_own():
    """randomize_recoil: each fish's yaw_inertia carry is the model's own less a recoil drawn in
    [lo, hi] at its reset, and its step is the effects' step with that fish's carry."""
    from koi.services.sim.effects import Effects, StepState, advance

    T = SurrogateModel.default()
    for base, model in ((0.0, T), (0.1, T.with_effects({"yaw_inertia": {"carry": 0.1}}))):
        env = FishEnv(EnvConfig(n_envs=64, curve="line", dtype="float64", seed=2, randomize_recoil=(0.1, 0.3),
                                model=model))
        assert env.effects.per_fish
        c = env.carry.clone()
        assert float(c.max()) <= base - 0.1 + 1e-12 and float(c.min()) >= base - 0.3 - 1e-12
        assert float(c.std()) > 0.03  # drawn per fish, not one for all
        m = torch.randint(0, 7, (64,), generator=torch.Generator().manual_seed(0))
        for _ in range(3):
            x0, y0, yaw0, k0, mp, tp = (v.clone() for v in (env.x, env.y, env.yaw, env.k, env.m_prev, env.turn_prev))
            env.step(m)
            for i in range(0, 64, 9):
                st = StepState(int(k0[i]), int(mp[i]), float(tp[i]), 0.0)
                ref = advance(float(x0[i]), float(y0[i]), float(yaw0[i]), int(m[i]), st, T.D, T.A, T.ramp_base, T.h,
                              Effects({"yaw_inertia": {"carry": float(c[i])}}))
                assert float(env.turn_prev[i]) == pytest.approx(ref[3], abs=1e-12)
                assert float(env.x[i]) == pytest.approx(ref[0], abs=1e-12)
        env.reset(torch.arange(8))
        assert not torch.equal(env.carry[:8], c[:8]) and torch.equal(env.carry[8:], c[8:])
    with pytest.raises(ValueError, match="randomize_recoil"):
        FishEnv(EnvConfig(n_envs=4, randomize_recoil=(0.3, 0.1)))
    plain = FishEnv(EnvConfig(n_envs=4))
    assert plain.carry is None and not plain.effects.per_fish


def test_a_randomised_speed_scales_each_fishs_whole_table_by_its_own_factor():
    """randomize_speed: one factor per fish in [lo, hi] on every entry of D (A untouched), drawn
    again at the fish's reset only; the motion uses it (a faster fish goes further)."""
    env = FishEnv(EnvConfig(n_envs=64, curve="line", dtype="float64", seed=3, d0=(0.0, 0.3), randomize_speed=(0.8, 1.3)))
    factor = env.D / env.D0
    per_fish = factor[:, :1, :1]
    assert torch.allclose(factor, per_fish.expand_as(factor))  # one factor for all of a fish's entries
    assert float(per_fish.min()) >= 0.8 and float(per_fish.max()) <= 1.3 and float(per_fish.std()) > 0.05
    assert torch.equal(env.A, env.A0.expand_as(env.A))
    x0, y0 = env.x.clone(), env.y.clone()
    env.step(torch.full((64,), 3))
    step = torch.hypot(env.x - x0, env.y - y0) / per_fish[:, 0, 0]  # the first step, over the fish's factor
    assert float(step.std() / step.mean()) < 1e-9  # the same for every fish: the factor made the differences
    before = env.D.clone()
    env.reset(torch.tensor([5]))
    assert not torch.equal(env.D[5], before[5]) and torch.equal(env.D[6:], before[6:])
    with pytest.raises(ValueError, match="randomize_speed"):
        FishEnv(EnvConfig(n_envs=4, randomize_speed=(1.2, 1.0)))


@pytest.mark.parametrize("curve", ["line", "bezier"])
def test_the_numpy_core_gives_the_torch_cores_numbers(curve):
    """An eager env on the CPU runs its step's math on numpy (`NumpyCore`, core "auto"); core "torch"
    (as on a GPU) gives the same observations, rewards, ends, episode statistics and state, step by
    step through resets, to 1e-12 in float64, with observation noise, randomised tables, recoil and
    the battery fade's clocks; in float32 every output and state tensor has the torch core's dtype."""
    model = SurrogateModel.default().with_effects({"battery_fade": {"fraction_lost": 0.2, "t0": 0.0, "t1": 100.0}})
    extra = dict(obs_noise=(0.01, 0.01, 0.02, 0.02), randomize_D=0.1, randomize_A=0.05, randomize_recoil=(0.0, 0.3))
    state = ("x", "y", "yaw", "x_prev", "y_prev", "k", "m_prev", "turn_prev", "t_session", "i_prev", "rows",
             "ep_return", "obs_raw", "D", "A", "carry")
    for dtype, tol in (("float64", 1e-12), ("float32", None)):
        envs = [FishEnv(EnvConfig(n_envs=32, curve=curve, n_curves=8, dtype=dtype, seed=3, core=c, model=model, **extra))
                for c in ("torch", "numpy")]
        assert envs[0].np_core is None and envs[1].np_core is not None
        gen = torch.Generator().manual_seed(1)
        resets = 0
        for _ in range(40):
            m = torch.randint(0, 7, (32,), generator=gen)
            (oa, ra, da, ia), (ob, rb, db, ib) = envs[0].step(m), envs[1].step(m)
            assert torch.equal(da, db) and set(ia) == set(ib)
            pairs = [(oa, ob), (ra, rb), *((ia[key], ib[key]) for key in ia),
                     *((getattr(envs[0], f), getattr(envs[1], f)) for f in state)]
            for a, b in pairs:
                assert a.dtype == b.dtype and a.shape == b.shape
                if tol is not None:
                    torch.testing.assert_close(b, a, rtol=0, atol=tol, equal_nan=True)
            resets += int(da.sum())
        assert resets > 10  # the start of reset fish ran on numpy (on floats, a few at a step) too


@pytest.mark.parametrize("curve", ["line", "bezier"])
def test_a_few_fish_start_on_floats_with_the_batchs_numbers(curve, monkeypatch):
    """The numpy core starts up to FLOAT_START_MAX ending fish at a step one by one on floats; with
    every start in a batch instead (FLOAT_START_MAX 0) the env gives the same observations, rewards,
    ends and state to 1e-12 in float64, through resets of one to several fish on many paths; in
    float32 to float32's rounding, with the same ends."""
    import koi.services.policy.learn.env as env_module

    state = ("x", "y", "yaw", "x_prev", "y_prev", "k", "m_prev", "turn_prev", "t_session", "i_prev", "rows",
             "ep_return", "obs_raw")
    floats = env_module.FLOAT_START_MAX
    for dtype, tol in (("float64", 1e-12), ("float32", 1e-4)):
        runs, sizes = [], []
        for cap in (floats, 0):
            monkeypatch.setattr(env_module, "FLOAT_START_MAX", cap)
            env = FishEnv(EnvConfig(n_envs=24, curve=curve, n_curves=6, dtype=dtype, seed=5))
            gen = torch.Generator().manual_seed(2)
            steps = []
            for _ in range(60):
                obs, r, done, _ = env.step(torch.randint(0, 7, (24,), generator=gen))
                steps.append([obs.clone(), r, done, *(getattr(env, f).clone() for f in state)])
                if cap:
                    sizes.append(int(done.sum()))
            runs.append(steps)
        for a, b in zip(*runs):
            assert torch.equal(a[2], b[2])
            for u, v in zip(a, b):
                assert u.dtype == v.dtype
                torch.testing.assert_close(u, v, rtol=0, atol=tol)
        assert sum(1 <= s <= floats for s in sizes) > 10  # the floats' start ran


def test_a_start_too_far_for_floats_gives_the_batchs_non_finite_numbers():
    """A start pose whose floats overflow (numpy's arrays give inf / nan instead of raising) starts
    in a batch: reset does not raise, and the fish's observation is the batch's."""
    obs = []
    for core in ("numpy", "torch"):
        env = FishEnv(EnvConfig(n_envs=4, curve="bezier", n_curves=3, dtype="float64", seed=1, core=core))
        obs.append(env.reset(torch.tensor([1]), starts=torch.tensor([[1e200, -1e200, 0.0]]), rows=torch.tensor([2]))[1])
    assert not bool(torch.isfinite(obs[0]).all())
    torch.testing.assert_close(obs[0], obs[1], equal_nan=True)


def test_the_core_is_numpy_for_an_eager_cpu_env_only():
    from koi.services.policy.learn.env import NUMPY_MAX_FISH, PhysicsFishEnv

    assert FishEnv(EnvConfig(n_envs=8)).np_core is not None
    assert FishEnv(EnvConfig(n_envs=NUMPY_MAX_FISH + 1)).np_core is None  # past it torch's threads win
    assert FishEnv(EnvConfig(n_envs=8, core="torch")).np_core is None
    # a compiled env's step is torch's: test_compiled_env_gives_the_eager_numbers_through_resets
    assert PhysicsFishEnv(EnvConfig(n_envs=2)).np_core is None
    for cfg, problem in ((EnvConfig(n_envs=8, core="numpy", compile=True), "not with compile"),
                         (EnvConfig(n_envs=8, core="jax"), "unknown core")):
        with pytest.raises(ValueError, match=problem):
            FishEnv(cfg)
    with pytest.raises(ValueError, match="runs on torch"):
        PhysicsFishEnv(EnvConfig(n_envs=2, core="numpy"))
