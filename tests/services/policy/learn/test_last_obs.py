"""A policy that also sees how its observation changed since the previous step (`last_obs`): the
change itself (obs_delta), the net, its ONNX model's defaulted input, the policy wrapper that keeps
the previous observation, and the DAgger student's stored inputs."""

import io
import math

import numpy as np
import onnxruntime as ort
import pytest
import torch

from koi.services.policy.base import M_PREV_DEFAULT, obs_delta
from koi.services.policy.learn.export import OnnxPolicyRunner, export_onnx
from koi.services.policy.learn.nets import PolicyNet, load_checkpoint, make_checkpoint
from koi.services.sim.surrogate import SurrogateModel
from tests.services.policy.learn.test_last_action import observations, served


def net_that_reads_the_change() -> PolicyNet:
    """A net whose choice depends on obs_delta: its weights are large, so the logits differ by change."""
    torch.manual_seed(1)
    net = PolicyNet((16, 16), last_action=True, last_obs=True)
    with torch.no_grad():
        net.delta.weight.mul_(20.0)
    return net.eval()


def test_the_change_of_the_observation_wraps_its_angles():
    a = np.array([[0, 0.20, 0.10, 3.1, -3.1]])
    b = np.array([[1, 0.15, 0.00, -3.1, 3.1]])
    d = obs_delta(a, b)
    np.testing.assert_allclose(d, [[-1, 0.05, 0.10, 6.2 - 2 * math.pi, 2 * math.pi - 6.2]], atol=1e-12)
    assert torch.allclose(obs_delta(torch.tensor(a), torch.tensor(b)), torch.tensor(d))
    assert not np.any(obs_delta(a, a))  # a run's first step: no change


def test_the_net_reads_obs_delta_and_zeros_are_its_default():
    net = net_that_reads_the_change()
    obs = torch.from_numpy(observations(6))
    m = torch.full((6, 1), float(M_PREV_DEFAULT))
    with torch.no_grad():
        default = net(obs, m)
        assert torch.equal(default, net(obs, m, torch.zeros(1, 5)))
        assert torch.allclose(default, net(obs, m, torch.zeros(6, 5)))
        change = torch.from_numpy(observations(6, seed=2)) - obs
        assert not torch.allclose(default, net(obs, m, change))
        plain = PolicyNet((16,), last_action=True)
        assert torch.equal(plain(obs, m), plain(obs, m, change))  # a net without it ignores it
    with pytest.raises(ValueError, match="needs a hidden layer"):
        PolicyNet((), last_obs=True)


def test_the_checkpoint_and_the_onnx_model_keep_last_obs(tmp_path):
    net = net_that_reads_the_change()
    buf = io.BytesIO()
    torch.save(make_checkpoint(net, "dagger", SurrogateModel.default().X, {}, {}, {}), buf)
    actor, ck = load_checkpoint(buf.getvalue())
    assert ck["net"]["last_obs"] is True and actor.last_obs and actor.last_action
    obs = observations(7)
    m = np.arange(7, dtype=np.float32)[:, None]
    change = (observations(7, seed=3) - obs).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(obs), torch.from_numpy(m), torch.from_numpy(change)).numpy()
        ref_default = net(torch.from_numpy(obs)).numpy()
        assert np.array_equal(actor(torch.from_numpy(obs), torch.from_numpy(m), torch.from_numpy(change)).numpy(), ref)
    export_onnx(net, tmp_path / "p.onnx", {"koi_policy": "dagger/x"})
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert sorted(i.name for i in sess.get_overridable_initializers()) == ["m_prev", "obs_delta"]
    runner = OnnxPolicyRunner(tmp_path / "p.onnx")
    assert runner.last_action and runner.last_obs
    np.testing.assert_allclose(runner(obs, m, change), ref, atol=1e-5)
    np.testing.assert_allclose(runner(obs), ref_default, atol=1e-5)  # a caller that knows neither input
    with torch.no_grad():  # one fish, as the service asks
        one = net(torch.from_numpy(obs[:1]), torch.from_numpy(m[2:3]), torch.from_numpy(change[4:5])).numpy()
    np.testing.assert_allclose(runner(obs[:1], m[2:3], change[4:5]), one, atol=1e-5)
    only = PolicyNet((8,), last_obs=True)  # without last_action: obs_delta alone
    export_onnx(only, tmp_path / "only.onnx")
    r = OnnxPolicyRunner(tmp_path / "only.onnx")
    assert r.last_obs and not r.last_action
    with torch.no_grad():
        np.testing.assert_allclose(r(obs, None, change), only(torch.from_numpy(obs), None, torch.from_numpy(change)).numpy(),
                                   atol=1e-5)


@pytest.mark.parametrize("fmt", ["koi-checkpoint", "onnx"])
def test_the_policy_feeds_the_change_since_its_previous_observation(fmt, tmp_path):
    net = net_that_reads_the_change()
    policy = served(net, fmt, tmp_path)
    assert policy.last_obs
    obs = observations(40, seed=4)

    def by_hand(history=True):
        out, m_prev, prev = [], M_PREV_DEFAULT, obs[0]
        for o in obs:
            with torch.no_grad():
                d = torch.from_numpy(obs_delta(o[None], prev[None] if history else o[None]))
                m_prev = int(torch.argmax(net(torch.from_numpy(o[None]), torch.tensor([[float(m_prev)]]), d)))
            out.append(m_prev)
            prev = o
        return out

    expected = by_hand()
    assert expected != by_hand(history=False)  # the choices depend on the changes
    got = [policy.act(*o) for o in obs]
    assert got == expected
    policy.reset()  # a new run: no previous observation, the first change is zero
    assert policy.obs_prev is None and [policy.act(*o) for o in obs] == expected
    assert policy.fresh().obs_prev is None and policy.obs_prev is not None  # a copy has its own state


def test_the_student_stores_each_fishs_change_and_starts_a_reset_fish_afresh():
    """Dagger.collect keeps [s_k, m_prev, s_k - s_{k-1}, s_left] per label; a fish's first step (and
    the first after its reset) has no change."""
    from koi.services.policy.learn.dagger import Dagger, DaggerConfig
    from koi.services.policy.learn.env import EnvConfig, FishEnv
    from koi.services.policy.mpc import MPCConfig

    env = FishEnv(EnvConfig(n_envs=5, curve="line", seed=3, k_max=4))
    trainer = Dagger(PolicyNet((8,), last_action=True, last_obs=True), DaggerConfig(steps_per_round=7),
                     MPCConfig(horizon=1), seed=0)
    trainer.collect([env], student_drives=False)
    X = torch.stack(trainer.obs)  # [steps, fish, 12]
    assert X.shape == (7, 5, 12)
    assert not torch.any(X[0, :, 6:11])  # the first step
    assert bool(torch.all(torch.isinf(X[..., 11])))  # the training line is open water: no end ahead
    # k_max 4: every fish's run ends at step 4 at the latest, so step 4 or 5 starts a run afresh
    restarted = (X[1:, :, 6:11] == 0).all(dim=-1)
    assert bool(restarted.any(dim=0).all())
    moving = ~restarted
    ref = obs_delta(X[1:, :, :5], X[:-1, :, :5])
    assert torch.allclose(X[1:, :, 6:11][moving], ref[moving].float())


def test_a_hot_swap_mid_run_hands_the_new_policy_the_obs_answered_last(tmp_path):
    import hashlib

    from koi.proto import Obs, PolicyUpdate
    from koi.services.policy.learned import load_policy_file
    from koi.services.policy.los import LOSPolicy
    from koi.services.policy.service import PolicyService
    from tests.services.policy.test_service_mpc import FakeNode

    node = FakeNode()
    svc = PolicyService(node, LOSPolicy(), SurrogateModel.default(), "fish1")
    seen = [Obs("fish1", 0, k, 0.0, k % 2, 0.2, 0.3 - 0.05 * k, 0.4 - 0.1 * k, 0.1 * k, 0.0, False, None, "p1")
            for k in range(4)]
    for o in seen[:3]:
        node.handlers["obs"](o, "")
    export_onnx(net_that_reads_the_change(), tmp_path / "p.onnx")
    blob = (tmp_path / "p.onnx").read_bytes()
    svc._check_update(PolicyUpdate("fish1", "v1", "onnx", hashlib.sha256(blob).hexdigest(), blob, 0.0, "test"))
    last = seen[2]
    assert np.array_equal(svc.policy.obs_prev, np.array([[last.t_a, last.v, last.d, last.alpha, last.beta]], np.float32))
    expected = load_policy_file(tmp_path / "p.onnx")
    expected.see_action(node.sent[-1].m)
    expected.see_obs(last.t_a, last.v, last.d, last.alpha, last.beta)
    o = seen[3]
    node.handlers["obs"](o, "")
    assert node.sent[-1].m == expected.act(o.t_a, o.v, o.d, o.alpha, o.beta)
