"""A policy that also sees how far its path's end is (`see_end`): the net's input and its default,
the checkpoint and the ONNX model's defaulted input, the policy wrapper, the policy service, the
in-process loop and the DAgger student's stored inputs."""

import hashlib
import io
import math

import numpy as np
import onnxruntime as ort
import pytest
import torch

from koi.services.policy.learn.export import OnnxPolicyRunner, export_onnx
from koi.services.policy.learn.nets import S_END, S_LEFT_FAR, PolicyNet, load_checkpoint, make_checkpoint
from koi.services.sim.surrogate import SurrogateModel
from tests.services.policy.learn.test_last_action import observations


def net_that_reads_the_end() -> PolicyNet:
    """A net whose choice depends on s_left: its weights for it are large."""
    torch.manual_seed(2)
    net = PolicyNet((16, 16), last_action=True, last_obs=True, see_end=True)
    with torch.no_grad():
        net.end.weight.mul_(40.0)
    return net.eval()


def test_the_net_reads_s_left_only_within_s_end():
    net = net_that_reads_the_end()
    obs = torch.from_numpy(observations(6))
    with torch.no_grad():
        default = net(obs)
        for far in (S_END, 2.0, S_LEFT_FAR, math.inf):  # an end S_END or more ahead adds nothing
            assert torch.equal(default, net(obs, None, None, torch.full((6, 1), far)))
        near = net(obs, None, None, torch.full((1, 1), 0.1))
        assert not torch.allclose(default, near)
        assert torch.allclose(near, net(obs, None, None, torch.full((6, 1), 0.1)))  # [1, 1] broadcasts
        plain = PolicyNet((16,), last_action=True, last_obs=True)
        assert torch.equal(plain(obs), plain(obs, None, None, torch.zeros(6, 1)))  # a net without it ignores it
    with pytest.raises(ValueError, match="needs a hidden layer"):
        PolicyNet((), see_end=True)


def test_the_checkpoint_and_the_onnx_model_keep_see_end(tmp_path):
    net = net_that_reads_the_end()
    buf = io.BytesIO()
    torch.save(make_checkpoint(net, "dagger", SurrogateModel.default().X, {}, {}, {}), buf)
    actor, ck = load_checkpoint(buf.getvalue())
    assert ck["net"]["see_end"] is True and actor.see_end
    obs = observations(7)
    m = np.arange(7, dtype=np.float32)[:, None]
    change = (observations(7, seed=3) - obs).astype(np.float32)
    left = np.linspace(0.0, 0.9, 7, dtype=np.float32)[:, None]
    with torch.no_grad():
        ref = net(*map(torch.from_numpy, (obs, m, change, left))).numpy()
        ref_default = net(torch.from_numpy(obs)).numpy()
        assert np.array_equal(actor(*map(torch.from_numpy, (obs, m, change, left))).numpy(), ref)
    export_onnx(net, tmp_path / "p.onnx")
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert sorted(i.name for i in sess.get_overridable_initializers()) == ["m_prev", "obs_delta", "s_left"]
    runner = OnnxPolicyRunner(tmp_path / "p.onnx")
    assert runner.see_end and runner.last_action and runner.last_obs
    np.testing.assert_allclose(runner(obs, m, change, left), ref, atol=1e-5)
    np.testing.assert_allclose(runner(obs), ref_default, atol=1e-5)  # a caller that knows none of them
    np.testing.assert_allclose(runner(obs[:1], None, None, left[1:2]),
                               net(torch.from_numpy(obs[:1]), None, None, torch.from_numpy(left[1:2])).detach().numpy(),
                               atol=1e-5)
    older = PolicyNet((8,), last_obs=True)  # a model without it: no s_left input
    export_onnx(older, tmp_path / "old.onnx")
    assert not OnnxPolicyRunner(tmp_path / "old.onnx").see_end


def test_the_policy_uses_s_left_for_the_next_decision_only(tmp_path):
    from koi.services.policy.learned import load_policy_file

    export_onnx(net_that_reads_the_end(), tmp_path / "p.onnx")
    policy = load_policy_file(tmp_path / "p.onnx")
    assert policy.see_end
    obs = [tuple(float(v) if i else int(v) for i, v in enumerate(o)) for o in observations(12, seed=5)]

    def run(lefts):
        policy.reset()
        out = []
        for o, s in zip(obs, lefts):
            if s is not None:
                policy.see_s_left(s)
            out.append(policy.act(*o))
        return out

    far = run([None] * 12)
    assert run([S_LEFT_FAR] * 12) == far and run([3.0] * 12) == far
    near = run([0.05] * 12)
    assert near != far
    once = run([0.05] + [None] * 11)  # handed once: used for that decision, then the default again
    assert once[0] == near[0]
    policy.reset()
    policy.see_s_left(0.05)
    policy.reset()  # a new run forgets it
    assert policy.s_left is None


def test_the_service_hands_the_policy_each_obs_s_left(tmp_path):
    from koi.proto import Obs, PolicyUpdate
    from koi.services.policy.learned import load_policy_file
    from koi.services.policy.los import LOSPolicy
    from koi.services.policy.service import PolicyService
    from tests.services.policy.test_service_mpc import FakeNode

    node = FakeNode()
    svc = PolicyService(node, LOSPolicy(), SurrogateModel.default(), "fish1")
    export_onnx(net_that_reads_the_end(), tmp_path / "p.onnx")
    blob = (tmp_path / "p.onnx").read_bytes()
    svc._check_update(PolicyUpdate("fish1", "v1", "onnx", hashlib.sha256(blob).hexdigest(), blob, 0.0, "test"))
    assert svc.policy.see_end
    lefts = [None, 2.0, 0.4, 0.2, 0.1, 0.03, None]
    seen = [Obs("fish1", 0, k, 0.0, k % 2, 0.2, 0.1 - 0.03 * k, 0.3 - 0.1 * k, -0.1 * k, 0.0, False, None, "p1",
                s_left=s) for k, s in enumerate(lefts)]
    expected = load_policy_file(tmp_path / "p.onnx")
    want = []
    for o in seen:
        node.handlers["obs"](o, "")
        expected.see_s_left(o.s_left)
        want.append(expected.act(o.t_a, o.v, o.d, o.alpha, o.beta))
    assert [a.m for a in node.sent[-len(seen):]] == want
    blind = load_policy_file(tmp_path / "p.onnx")  # the same obs without s_left: not the same choices
    assert [blind.act(o.t_a, o.v, o.d, o.alpha, o.beta) for o in seen] != want


def test_the_loop_hands_the_policy_s_left_before_each_decision():
    from koi.services.guidance.curves import random_curve, start_near
    from koi.services.loop import run_episode

    from koi.services.policy.los import LOSPolicy

    class Spy(LOSPolicy):
        """LOS, noting the s_left it was handed before each decision."""
        see_end = True

        def __init__(self):
            super().__init__()
            self.lefts, self.pending = [], None

        def see_s_left(self, s):
            self.pending = s

        def act(self, *obs):
            self.lefts.append(self.pending)
            self.pending = None
            return super().act(*obs)

    P = random_curve(np.random.default_rng(4), 6)
    spy = Spy()
    rec = run_episode(SurrogateModel.default(), P, start_near(np.random.default_rng(1), P), spy)
    assert rec["reason"] == "end_of_path"
    assert len(spy.lefts) == len(rec["steps"]) - 1 and all(s is not None for s in spy.lefts)
    assert spy.lefts == sorted(spy.lefts, reverse=True)  # the fish swims on along the path
    assert 0 < spy.lefts[-1] < 0.2 and spy.lefts[0] > 1.5


def test_the_student_stores_each_fishs_s_left():
    """Dagger.collect keeps s_left as the 12th input of each label: the env's `ends_ahead`, the
    arc length from each fish's projection to its path's end."""
    from koi.services.policy.learn.dagger import Dagger, DaggerConfig
    from koi.services.policy.learn.env import EnvConfig, FishEnv
    from koi.services.policy.mpc import MPCConfig

    env = FishEnv(EnvConfig(n_envs=6, curve="bezier", n_curves=3, seed=5))
    trainer = Dagger(PolicyNet((8,), see_end=True), DaggerConfig(steps_per_round=30), MPCConfig(horizon=1), seed=0)
    first = env.ends_ahead()
    assert first.shape == (6, 1) and bool(torch.all(first > 1.0))  # the curves are >= 2 m long
    trainer.collect([env], student_drives=False)
    X = torch.stack(trainer.obs)  # [steps, fish, 12]
    assert X.shape == (30, 6, 12)
    assert torch.equal(X[0, :, 11:], first)
    L = env.table.length[env.rows].float()
    assert bool(torch.all((X[..., 11] >= 0) & (X[..., 11] <= L.max() + 1e-6)))
    # the fish swim along: each one's s_left falls until its run ends and a new one starts afresh
    drops = (X[1:, :, 11] < X[:-1, :, 11]).float().mean()
    assert float(drops) > 0.8
