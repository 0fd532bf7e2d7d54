"""koi train end to end with tiny budgets: it learns, the stop rule stops it, its checkpoint and
ONNX model decide the same actions, and it resumes."""

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from koi.services.policy.learn import train
from koi.services.policy.learn.a2c import A2C, A2CConfig, uniform_start
from koi.services.policy.learn.env import EnvConfig, FishEnv
from koi.services.policy.learn.nets import PolicyNet, ValueNet, load_checkpoint
from koi.services.policy.learn.stoprule import StopRule


def run_train(tmp_path, name, *args):
    out = tmp_path / name
    rc = train.main(["--out", str(out), "--no-progress", "--eval-episodes", "200", *args])
    assert rc == 0
    return out, json.loads((out / "train.json").read_text())


def test_stop_rule_orders_and_stops():
    s = StopRule(threshold=0.5, window=3)
    s.add([0.0, 1.0])
    assert not s.full and not s.reached
    s.add([0.2])  # window [0, 1, 0.2]: mean 0.4
    assert not s.reached
    s.add([0.9, 0.1])  # [0.2, 0.9, 0.1] after [1.0, 0.2, 0.9] (0.7 >= 0.5) was passed on the way
    assert s.reached and s.reached_at == 4 and s.mean_at_reach == pytest.approx(0.7)
    assert s.history == [0.0, 1.0, 0.2, 0.9, 0.1]


def test_a2c_improves_and_the_threshold_stops_it(tmp_path, capsys):
    """On a fixed seed a small A2C budget raises the window mean well above the first episodes'; a
    reachable threshold stops training as soon as the window crosses it, and the summary line names
    the episode and window mean of the crossing (not those of the last update's later ends)."""
    out, doc = run_train(tmp_path, "a2c", "--algo", "a2c", "--seed", "3", "--threshold", "0.7", "--max-seconds", "120")
    t = doc["train"]
    assert t["reached"] and t["stopped_by"] == "threshold" and t["window_mean_at_threshold"] >= 0.7
    said = capsys.readouterr().out
    assert (f"reached the threshold 0.7 at episode {t['episodes_to_threshold']} "
            f"(last-50 mean {t['window_mean_at_threshold']:.3f}); stopped after {t['episodes']} episodes") in said
    assert t["window_mean_at_threshold"] > t["first_window_mean"] + 0.2
    ck = torch.load(out / "policy.pt", weights_only=True)
    assert ck["train"]["episodes_to_threshold"] == t["episodes_to_threshold"]
    # the learning curve and the TensorBoard log exist
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert any((out / "tb").iterdir())
    assert t["greedy_eval"]["mean_reward"] > 0.5


def test_checkpoint_and_onnx_decide_alike(tmp_path):
    out, doc = run_train(tmp_path, "ppo", "--algo", "ppo", "--seed", "1", "--threshold", "0.6", "--max-seconds", "120")
    assert doc["train"]["reached"]
    actor, ck = load_checkpoint(out / "policy.pt")
    assert ck["obs_order"] == ["t_a", "v", "d", "alpha", "beta"] and len(ck["actions"]) == 7
    sess = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    inp, outp = sess.get_inputs()[0], sess.get_outputs()[0]
    assert (inp.name, outp.name) == ("obs", "logits") and inp.shape[1] == 5 and outp.shape[1] == 7
    rng = np.random.default_rng(0)
    obs = np.column_stack([rng.integers(0, 2, 500), rng.uniform(0, 0.35, 500), rng.uniform(-0.6, 0.6, 500),
                           rng.uniform(-3, 3, 500), rng.uniform(-3, 3, 500)]).astype(np.float32)
    logits = sess.run(None, {"obs": obs})[0]
    with torch.no_grad():
        ref = actor(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(logits, ref, atol=1e-4)
    assert np.array_equal(logits.argmax(1), ref.argmax(1))
    assert sess.get_modelmeta().custom_metadata_map["koi_policy"] == f"ppo/{ck['version']}"


def test_resume_and_bad_resume(tmp_path):
    out, _ = run_train(tmp_path, "first", "--algo", "a2c", "--seed", "2", "--max-episodes", "300")
    _, doc = run_train(tmp_path, "second", "--algo", "a2c", "--seed", "2", "--max-episodes", "300",
                       "--resume", str(out / "policy.pt"))
    assert doc["config"]["resume"].endswith("policy.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as e:
        train.main(["--out", str(tmp_path / "x"), "--resume", str(bad)])
    assert e.value.code == 2


def test_resume_loads_the_weights_and_the_optimizer(tmp_path):
    for algo in ("a2c", "ppo"):
        out, _ = run_train(tmp_path, f"{algo}-1", "--algo", algo, "--seed", "2", "--max-episodes", "200")
        ck = torch.load(out / "policy.pt", weights_only=True)
        assert ck["optimizer"] and ck["optimizer"]["state"]  # Adam's moments were saved
        _, doc = run_train(tmp_path, f"{algo}-2", "--algo", algo, "--seed", "2", "--max-episodes", "50",
                           "--resume", str(out / "policy.pt"))
        r = doc["train"]["resumed"]
        assert r["checkpoint_version"] == ck["version"] == r["loaded_weights_version"]
        assert r["optimizer_state"] is True


@pytest.mark.parametrize("minibatches, sizes", [(1, [8]), (3, [3, 3, 2]), (20, [1] * 8)])
def test_a2c_takes_a_gradient_step_per_minibatch_on_every_sample_once(minibatches, sizes):
    """An update of 8 fish x rollout 1 with M minibatches takes min(M, 8) optimizer steps whose
    samples, together, are the update's 8, each once; with M = 1 they stay in env order."""
    torch.manual_seed(0)
    algo = A2C(PolicyNet((20,)), ValueNet((20,)), A2CConfig(gamma=0.9, lr=1e-2, rollout=1, entropy_coef=0.01,
                                                            minibatches=minibatches))
    env = FishEnv(EnvConfig(n_envs=8, seed=1))
    obs = env.observations()
    seen, update = [], algo._update

    def spy(O, A, R, T, F):
        seen.append(O)
        return update(O, A, R, T, F)

    algo._update = spy
    before = [q.detach().clone() for q in algo.params]
    algo.iteration(env, obs, lambda rewards: None)
    assert [len(o) for o in seen] == sizes
    together = torch.cat(seen)
    key = lambda o: sorted(map(tuple, o.tolist()))  # noqa: E731
    assert key(together) == key(obs.float())
    if minibatches == 1:
        assert torch.equal(together, obs.float())
    assert algo.optimizer.state[algo.params[0]]["step"] == len(sizes)
    assert any(not torch.equal(b, q) for b, q in zip(before, algo.params))


def test_a2c_starts_near_the_uniform_policy():
    """koi train's A2C actor starts with its output layer scaled down: every action's probability
    is within 2 % of 1/7 over the observations' range (torch's default start is farther off)."""
    torch.manual_seed(0)
    obs = torch.rand(512, 5) * torch.tensor([1.0, 0.3, 1.3, 6.3, 6.3]) - torch.tensor([0.0, 0.0, 0.65, 3.14, 3.14])
    actor = PolicyNet((20,))
    with torch.no_grad():
        default = torch.softmax(actor(obs), -1)
        uniform_start(actor)
        p = torch.softmax(actor(obs), -1)
    assert float((p - 1 / 7).abs().max()) < 0.02 / 7 < float((default - 1 / 7).abs().max())


def test_the_trainers_adam_is_fused_and_steps_as_torchs_adam():
    """A2C's and PPO's optimiser is torch's fused Adam over the actor's and critic's parameters
    (PPO: rsl-rl's, in rsl-rl's order), and a step of it moves the weights as the unfused Adam does,
    to float32 rounding."""
    from koi.services.policy.learn.nets import adam
    from koi.services.policy.learn.rsl import PPO

    torch.manual_seed(0)
    a2c = A2C(PolicyNet((20,)), ValueNet((20,)), A2CConfig(gamma=0.9, lr=1e-2, rollout=1, entropy_coef=0.01,
                                                          minibatches=1))
    ppo = PPO(FishEnv(EnvConfig(n_envs=4, seed=0)), lambda rewards: None, (20,), 5e-3, 4, 0.01, 0.9, "cpu", 2)
    alg = ppo.runner.alg
    for opt, params in ((a2c.optimizer, a2c.params), (alg.optimizer, [*alg.actor.parameters(), *alg.critic.parameters()])):
        group = opt.param_groups[0]
        assert group["fused"] is True and [id(p) for p in group["params"]] == [id(p) for p in params]
    assert ppo.optimizer is alg.optimizer

    net = [torch.nn.Linear(5, 20), torch.nn.Linear(20, 7)]
    twin = [torch.nn.Linear(5, 20), torch.nn.Linear(20, 7)]
    for a, b in zip(net, twin):
        b.load_state_dict(a.state_dict())
    fused = adam([p for m in net for p in m.parameters()], 1e-2)
    plain = torch.optim.Adam([p for m in twin for p in m.parameters()], lr=1e-2, foreach=False)
    x = torch.randn(64, 5)
    for _ in range(5):
        for layers, opt in ((net, fused), (twin, plain)):
            opt.zero_grad()
            layers[1](torch.tanh(layers[0](x))).square().mean().backward()
            opt.step()
    for a, b in zip(net, twin):
        for p, q in zip(a.parameters(), b.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    assert not torch.equal(net[0].weight, torch.nn.Linear(5, 20).weight)


def test_ppo_minibatches_must_fit_its_update(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--algo", "ppo", "--envs", "2", "--rollout", "3", "--minibatches", "7", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    assert "--minibatches 7: ppo's update has 6 samples" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("flag", [["--envs", "0"], ["--rollout", "0"], ["--minibatches", "0"], ["--hidden", "0"], ["--max-episodes", "-3"],
                                  ["--threshold", "-1"], ["--threshold", "1.5"], ["--lr", "0"], ["--window", "0"],
                                  ["--eval-episodes", "0"], ["--gamma", "0"], ["--envs", "many"]])
def test_bad_numbers_are_refused(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--out", str(tmp_path / "x"), *flag])
    assert e.value.code == 2
    assert flag[0] in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_sigint_keeps_the_policy_and_resume_continues(tmp_path):
    """Ctrl-C mid-training writes policy.pt, policy.onnx and train.json marked incomplete and exits
    130; the checkpoint resumes."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "cut"
    p = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "train", "--out", str(out), "--no-progress",
                          "--threshold", "1.0", "--max-seconds", "120", "--eval-episodes", "100"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / "tb").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)  # some training
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "interrupted by SIGINT" in err and "Traceback" not in err
    doc = json.loads((out / "train.json").read_text())
    assert doc["complete"] is False and doc["train"]["stopped_by"] == "interrupted" and doc["train"]["episodes"] > 0
    assert (out / "policy.onnx").stat().st_size > 0
    actor, ck = load_checkpoint(out / "policy.pt")
    assert ck["train"]["complete"] is False
    _, doc2 = run_train(tmp_path, "more", "--max-episodes", "50", "--resume", str(out / "policy.pt"))
    assert doc2["complete"] is True and doc2["train"]["resumed"]["loaded_weights_version"] == ck["version"]


def test_periodic_checkpoint_is_marked_incomplete(tmp_path):
    """A checkpoint written while training runs is whole and says it is not the final one."""
    import subprocess
    import sys
    import time

    out = tmp_path / "periodic"
    p = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "train", "--out", str(out), "--no-progress",
                          "--threshold", "1.0", "--max-seconds", "30", "--checkpoint-seconds", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "train.json").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        doc = json.loads((out / "train.json").read_text())
        assert doc["complete"] is False and doc["train"]["stopped_by"] == "running"
        load_checkpoint(out / "policy.pt")
    finally:
        p.kill()
        p.wait()


def test_tensorboard_logs_losses_every_iteration_and_the_final_state(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, doc = run_train(tmp_path, "tb", "--algo", "ppo", "--seed", "1", "--max-episodes", "300")
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"loss/surrogate", "loss/value", "policy/entropy", "policy/kl", "train/learning_rate",
            "reward/mean_last_window", "reward/greedy_eval"} <= tags
    its = doc["train"]["iterations"]
    assert [e.step for e in acc.Scalars("loss/value")][-1] == its
    assert len(acc.Scalars("loss/value")) >= its  # every iteration (and the final one again)
    for tag in ("loss/surrogate", "policy/entropy", "policy/kl", "train/learning_rate", "train/episodes"):
        assert [e.step for e in acc.Scalars(tag)][:its] == list(range(1, its + 1)), tag  # one event per iteration holds them all
    assert acc.Scalars("train/episodes")[its - 1].value == doc["train"]["episodes"]
    assert acc.Scalars("reward/mean_last_window")[-1].value == pytest.approx(doc["train"]["final_window_mean"], abs=1e-6)
