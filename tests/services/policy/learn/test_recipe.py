"""`koi train --recipe deploy`: a short seeded budget already follows better than LOS; the recipe
is recorded, explicit flags override it, flags that mean nothing to it are refused."""

import json

import numpy as np
import pytest

from koi.services.policy.learn import train
from koi.services.policy.learn.evaluate import eval_curves, evaluate
from koi.services.policy.learned import load_policy_file
from koi.services.policy.los import LOSPolicy
from koi.services.sim.surrogate import SurrogateModel

# its module fixture is built once: under xdist (--dist loadgroup) the whole module runs on one worker
pytestmark = pytest.mark.xdist_group("recipe")


@pytest.fixture(scope="module")
def short_recipe(tmp_path_factory):
    out = tmp_path_factory.mktemp("deploy")
    # one round (the time cap ends it after the first), 2-step teacher, 128 fish: a few seconds
    rc = train.main(["--recipe", "deploy", "--envs", "128", "--teacher-horizon", "2", "--max-seconds", "1",
                     "--seed", "3", "--eval-episodes", "200", "--no-progress", "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "train.json").read_text())


def test_the_recipes_policy_beats_los_on_unseen_curves(short_recipe):
    out, doc = short_recipe
    model = SurrogateModel.default()
    policy = load_policy_file(out / "policy.onnx")
    curves = eval_curves(5, 1, 4, offset=(0.05, 0.2), heading=0.3)  # wide starts, seeds the training never drew
    res = evaluate({"policy": lambda: policy, "los": lambda: LOSPolicy(model=model)}, model, curves)
    mine, los = res["summary"]["policy"], res["summary"]["los"]
    assert mine["completion"] == 1.0
    assert mine["e_bar"] < los["e_bar"], (mine, los)
    assert doc["train"]["greedy_eval"]["mean_reward"] >= 0.94  # the paper's bar on the line, kept


def test_train_json_records_the_recipe_and_the_overrides(short_recipe):
    out, doc = short_recipe
    cfg = doc["config"]
    assert cfg["recipe"] == "deploy" and sorted(cfg["overridden"]) == ["envs", "max_seconds", "teacher_horizon"]
    assert cfg["settings"]["envs"] == 128 and cfg["settings"]["hidden"] == [64, 64]
    assert cfg["settings"]["teacher_horizon"] == 2 and cfg["mpc"]["horizon"] == 2
    tr = doc["train"]
    assert tr["stopped_by"] == "max_seconds" and len(tr["rounds"]) == 1 and tr["rounds"][0]["driver"] == "teacher"
    assert tr["rounds"][0]["labels"] == 100 * 128
    assert doc["version"] in load_policy_file(out / "policy.pt").name
    assert [e["curve"] for e in doc["env"]] == ["bezier", "line"]
    assert doc["env"][0]["curve_d0"] == [-0.35, 0.35] and doc["env"][0]["n_envs"] == 96


@pytest.mark.parametrize("flag", [["--rollout", "4"], ["--minibatches", "4"], ["--algo", "ppo"], ["--resume", "x.pt"],
                                  ["--threshold", "0.9"]])
def test_flags_of_the_rl_protocols_are_refused(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--recipe", "deploy", *flag, "--out", str(tmp_path)])
    assert e.value.code == 2
    assert f"{flag[0]} does not apply to --recipe deploy" in capsys.readouterr().err


@pytest.mark.parametrize("flag", [["--teacher-horizon", "2"], ["--recoil", "0", "0.3"], ["--last-action", "on"],
                                  ["--last-obs", "on"], ["--see-end", "on"], ["--physics-teacher", "oracle"],
                                  ["--physics-share", "0.5"]])
def test_the_recipes_own_flags_belong_to_the_recipe(flag, tmp_path, capsys):
    with pytest.raises(SystemExit):
        train.main([*flag, "--out", str(tmp_path)])
    assert f"{flag[0]} belongs to --recipe deploy" in capsys.readouterr().err


@pytest.mark.parametrize("flag, msg", [(["--recoil", "0.3", "0.1"], "LO must not exceed HI"),
                                       (["--recoil", "0", "1.0"], "must be in [0, 1)"),
                                       (["--randomize-speed", "1.3", "1.0"], "LO must not exceed HI"),
                                       (["--randomize-speed", "0", "1.0"], "must be > 0"),
                                       (["--fish-model", "x.json", "--physics-rounds", "0"], "needs --physics-rounds"),
                                       (["--physics-teacher", "oracle", "--physics-rounds", "0"], "needs --physics-rounds"),
                                       (["--physics-share", "0.5", "--physics-rounds", "0"], "needs --physics-rounds"),
                                       (["--physics-share", "1", "--physics-rounds", "1"], "must be in (0, 1)"),
                                       (["--physics-teacher", "best"], "invalid choice"),
                                       (["--engine", "physics"], "--engine does not apply")])
def test_a_recoil_range_that_cannot_be_is_refused(flag, msg, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--recipe", "deploy", *flag, "--out", str(tmp_path)])
    assert e.value.code == 2 and msg in capsys.readouterr().err


def test_the_recipes_recoil_is_off_unless_asked_for(short_recipe):
    from koi.services.policy.learn import recipe

    _, doc = short_recipe
    assert doc["config"]["settings"]["recoil"] == [0.0, 0.0]
    assert all(e["randomize_recoil"] == [0.0, 0.0] for e in doc["env"])
    rec, over = recipe.settings({"recoil": [0.0, 0.4]})
    assert rec["recoil"] == [0.0, 0.4] and over == ["recoil"]


def test_physics_rounds_and_the_last_action(short_recipe, tmp_path, monkeypatch, capsys):
    """With --physics-rounds the student swims the physics fish (beside the surrogate's) for that
    many more rounds once the surrogate rounds have stopped by their rule: here after one round (a
    short DaggerConfig), then two rounds of 5 steps with 32 + 16 surrogate fish and 8 physics fish.
    By the recipe's defaults (--last-action on, --last-obs on, --see-end on) the policy sees m_prev,
    obs_delta and s_left: in the checkpoint and as the ONNX model's inputs with defaults
    (onnxruntime lists only obs)."""
    import onnxruntime as ort

    from koi.services.policy.learn import recipe
    from koi.services.policy.learn.dagger import DaggerConfig
    from koi.services.policy.learn.nets import load_checkpoint

    assert short_recipe[1]["config"]["settings"]["last_action"] is True  # the recipe's defaults
    assert short_recipe[1]["config"]["settings"]["last_obs"] is True
    assert short_recipe[1]["config"]["settings"]["see_end"] is True

    monkeypatch.setattr(recipe, "DaggerConfig", lambda **kw: DaggerConfig(
        **kw, steps_per_round=5, first_updates=5, updates=5, max_rounds=1, min_rounds=0))
    out = tmp_path / "phys"
    rc = train.main(["--recipe", "deploy", "--envs", "48", "--teacher-horizon", "1", "--physics-rounds", "2",
                     "--physics-envs", "8", "--physics-teacher", "table", "--seed", "4", "--eval-episodes", "20",
                     "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "train.json").read_text())
    tr = doc["train"]
    assert tr["stopped_by"] == "max_rounds" and len(tr["rounds"]) == 1
    assert len(tr["physics_rounds"]) == 2 and all(r["driver"] == "student" for r in tr["physics_rounds"])
    assert [r["labels"] for r in tr["physics_rounds"]] == [5 * 48 + 5 * 56, 5 * 48 + 10 * 56]
    assert tr["env_steps"] == 5 * 48 + 10 * 56  # the physics fish's steps counted too
    assert all(len(r["returns"]) == 3 for r in tr["physics_rounds"])
    assert doc["config"]["settings"]["physics_rounds"] == 2
    assert "curves, line, physics fish" in capsys.readouterr().err
    assert doc["config"]["settings"]["last_action"] is True and "last_action" not in doc["config"]["overridden"]
    actor, ck = load_checkpoint(out / "policy.pt")
    assert actor.last_action and ck["net"]["last_action"] is True and actor.last_obs and ck["net"]["last_obs"] is True
    assert actor.see_end and ck["net"]["see_end"] is True
    sess = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert sorted(i.name for i in sess.get_overridable_initializers()) == ["m_prev", "obs_delta", "s_left"]
    for f in ("policy.onnx", "policy.pt"):
        p = load_policy_file(out / f)
        assert p.last_action and p.last_obs and p.see_end


def test_the_oracle_teaches_the_physics_rounds(tmp_path, monkeypatch):
    """--physics-teacher oracle: the physics fish's states are labelled by the oracle planner (one
    step ahead on the physics fish itself), the surrogate's by the MPC; train.json records it and
    the share of the minibatches drawn from the physics fish's labels."""
    from koi.services.policy.learn import dagger, recipe
    from koi.services.policy.learn.dagger import DaggerConfig
    from koi.services.policy.learn.env import PhysicsFishEnv
    from koi.services.policy.oracle import OraclePlanner

    monkeypatch.setattr(recipe, "DaggerConfig", lambda **kw: DaggerConfig(
        **kw, steps_per_round=3, first_updates=5, updates=5, max_rounds=1, min_rounds=0))
    seen = {"oracle": 0, "table": 0}
    plan, teacher = OraclePlanner.plan, dagger.teacher

    def oracle_plan(self, *args, **kw):
        seen["oracle"] += 1
        assert self.cfg.horizon == recipe.ORACLE_HORIZON
        return plan(self, *args, **kw)

    def table_teacher(env, cfg, *args):
        assert not isinstance(env, PhysicsFishEnv)
        seen["table"] += 1
        return teacher(env, cfg, *args)

    monkeypatch.setattr(OraclePlanner, "plan", oracle_plan)
    monkeypatch.setattr(dagger, "teacher", table_teacher)
    draws = []
    sampler = dagger.Dagger._sampler
    monkeypatch.setattr(dagger.Dagger, "_sampler", lambda self: draws.append(self.physics[:]) or sampler(self))
    out = tmp_path / "oracle"
    rc = train.main(["--recipe", "deploy", "--envs", "24", "--teacher-horizon", "1", "--physics-rounds", "1",
                     "--physics-envs", "4", "--physics-teacher", "oracle", "--physics-share", "0.5", "--seed", "2",
                     "--eval-episodes", "10", "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "train.json").read_text())
    assert len(doc["train"]["physics_rounds"]) == 1
    assert seen == {"oracle": 3, "table": 3 * 2 + 3 * 2}  # 3 steps of the physics fish; curves and line in both rounds
    assert doc["config"]["settings"]["physics_teacher"] == "oracle" and doc["config"]["oracle"]["horizon"] == 1
    assert doc["config"]["dagger"]["physics_share"] == 0.5
    assert draws[-1].count(True) == 3 and not any(draws[0])


def test_a_physics_share_draws_that_share_of_every_minibatch():
    import torch

    from koi.services.policy.learn.dagger import Dagger, DaggerConfig
    from koi.services.policy.learn.nets import PolicyNet

    d = Dagger(PolicyNet((8,)), DaggerConfig(batch=40, physics_share=0.25), None, 0)
    d.obs = [torch.zeros(30, 6), torch.ones(10, 6), torch.zeros(50, 6)]
    d.physics = [False, True, False]
    for _ in range(5):
        idx = d._sampler()()
        assert idx.shape == (40,) and int(((idx >= 30) & (idx < 40)).sum()) == 10
    d.cfg = DaggerConfig(batch=40)  # every label alike: the physics fish's 10 of 90 get about 11 %
    draw = d._sampler()
    idx = torch.cat([draw() for _ in range(50)])
    assert 0.07 < float(((idx >= 30) & (idx < 40)).float().mean()) < 0.16 and int(idx.max()) < 90


def test_the_physics_rounds_swim_the_recipes_curves():
    from types import SimpleNamespace

    from koi.services.policy.learn import recipe
    from koi.services.policy.learn.env import EnvConfig, FishEnv, PhysicsFishEnv

    rec = {**recipe.DEPLOY, "physics_envs": 4, "n_curves": 6}
    pool = FishEnv._curve_pool(EnvConfig(curve="bezier", n_curves=6, seed=2000))
    env = recipe._physics_env(rec, SimpleNamespace(seed=2, device="cpu"), SurrogateModel.default(), None,
                              {"obs_noise": (0.0, 0.0, 0.0, 0.0), "alpha0": (-0.1, 0.1)}, pool)
    curves = FishEnv(EnvConfig(n_envs=4, curve="bezier", n_curves=6, seed=2000, dtype="float64"))
    assert isinstance(env, PhysicsFishEnv) and env.n == 4 and env.table.n_paths == 6
    assert np.array_equal(np.asarray(env.table.P), np.asarray(curves.table.P))  # the curve env's own pool


def test_soft_labels_prefer_the_cheaper_action():
    import torch

    from koi.services.policy.learn.dagger import soft_labels

    cost = torch.tensor([[0.010, 0.013, 0.040, 0.010, 0.5, 0.5, 0.5]])
    p = soft_labels(cost, 0.003)[0]
    assert abs(float(p.sum()) - 1) < 1e-6
    assert float(p[0]) == pytest.approx(float(p[3])) and p[0] > p[1] > p[2] > p[4]
    assert np.isclose(float(p[1] / p[0]), np.exp(-1.0))


def test_the_extra_inputs_can_be_turned_off(tmp_path, monkeypatch):
    """--see-end off --last-obs off: the student reads obs and m_prev only, and its ONNX model has
    just m_prev among its defaulted inputs; train.json records what was overridden."""
    import onnxruntime as ort

    from koi.services.policy.learn import recipe
    from koi.services.policy.learn.dagger import DaggerConfig
    from koi.services.policy.learn.nets import load_checkpoint

    monkeypatch.setattr(recipe, "DaggerConfig", lambda **kw: DaggerConfig(
        **kw, steps_per_round=3, first_updates=5, updates=5, max_rounds=1, min_rounds=0))
    out = tmp_path / "off"
    rc = train.main(["--recipe", "deploy", "--envs", "32", "--teacher-horizon", "1", "--physics-rounds", "0",
                     "--see-end", "off", "--last-obs", "off", "--seed", "1", "--eval-episodes", "10", "--no-progress",
                     "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "train.json").read_text())
    assert doc["config"]["settings"]["see_end"] is False and "see_end" in doc["config"]["overridden"]
    actor, ck = load_checkpoint(out / "policy.pt")
    assert not actor.see_end and ck["net"]["see_end"] is False and not actor.last_obs and actor.last_action
    sess = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_overridable_initializers()] == ["m_prev"]
    assert not load_policy_file(out / "policy.onnx").see_end
