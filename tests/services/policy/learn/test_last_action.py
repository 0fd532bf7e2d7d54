"""A policy that also sees the action its fish swam in the previous step (`last_action`): the net,
its ONNX model's defaulted second input, the policy wrapper that keeps the action, the env's
m_prev and the policy service's hot swap."""

import io

import numpy as np
import onnxruntime as ort
import pytest
import torch

from koi.proto import Obs, PolicyUpdate
from koi.services.policy.base import M_PREV_DEFAULT
from koi.services.policy.learn.env import EnvConfig, FishEnv
from koi.services.policy.learn.export import OnnxPolicyRunner, export_onnx
from koi.services.policy.learn.nets import PolicyNet, load_checkpoint, make_checkpoint
from koi.services.policy.learned import load_policy_bytes, load_policy_file
from koi.services.sim.surrogate import SurrogateModel


def net_that_copies_its_last_action() -> PolicyNet:
    """A net whose choice depends on m_prev: m_prev's weight is large, so the logits differ by action."""
    torch.manual_seed(0)
    net = PolicyNet((16, 16), last_action=True)
    with torch.no_grad():
        net.prev.weight.mul_(20.0)
    return net.eval()


def observations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.integers(0, 2, n), rng.uniform(0, 0.35, n), rng.uniform(-0.6, 0.6, n),
                            rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)]).astype(np.float32)


def test_the_net_reads_m_prev_and_a_single_default_broadcasts():
    net = net_that_copies_its_last_action()
    obs = torch.from_numpy(observations(6))
    with torch.no_grad():
        default = net(obs)
        assert torch.equal(default, net(obs, torch.full((6, 1), float(M_PREV_DEFAULT))))
        assert torch.equal(default, net(obs, torch.full((1, 1), float(M_PREV_DEFAULT))))
        assert not torch.allclose(net(obs, torch.zeros(6, 1)), net(obs, torch.full((6, 1), 6.0)))
        plain = PolicyNet((16,))
        assert torch.equal(plain(obs), plain(obs, torch.zeros(6, 1)))  # a net without it ignores it


def test_the_checkpoint_keeps_last_action():
    net = net_that_copies_its_last_action()
    ck = make_checkpoint(net, "dagger", SurrogateModel.default().X, {}, {}, {})
    buf = io.BytesIO()
    torch.save(ck, buf)
    actor, ck2 = load_checkpoint(buf.getvalue())
    assert ck2["net"]["last_action"] is True and actor.last_action
    obs = torch.from_numpy(observations(5))
    m = torch.tensor([[0.0], [2.0], [3.0], [5.0], [6.0]])
    with torch.no_grad():
        assert torch.equal(actor(obs, m), net(obs, m))


def test_the_onnx_model_has_obs_as_its_one_input_and_m_prev_with_a_default(tmp_path):
    net = net_that_copies_its_last_action()
    export_onnx(net, tmp_path / "p.onnx", {"koi_policy": "dagger/x"})
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert [i.name for i in sess.get_overridable_initializers()] == ["m_prev"]
    runner = OnnxPolicyRunner(tmp_path / "p.onnx")
    assert runner.last_action
    obs = observations(7)
    m = np.arange(7, dtype=np.float32)[:, None]
    with torch.no_grad():
        ref = net(torch.from_numpy(obs), torch.from_numpy(m)).numpy()
        ref_default = net(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(runner(obs, m), ref, atol=1e-5)
    np.testing.assert_allclose(runner(obs), ref_default, atol=1e-5)  # a caller that knows nothing of m_prev
    with torch.no_grad():
        one = net(torch.from_numpy(obs[:1]), torch.from_numpy(m[5:6])).numpy()
    np.testing.assert_allclose(runner(obs[:1], m[5:6]), one, atol=1e-5)  # one fish, as the service asks
    export_onnx(PolicyNet((8,)), tmp_path / "plain.onnx")
    assert not OnnxPolicyRunner(tmp_path / "plain.onnx").last_action


def served(net: PolicyNet, fmt: str, tmp_path):
    """The policy a service would load from net saved as fmt ("koi-checkpoint" or "onnx")."""
    if fmt == "onnx":
        export_onnx(net, tmp_path / "p.onnx")
        blob = (tmp_path / "p.onnx").read_bytes()
    else:
        buf = io.BytesIO()
        torch.save(make_checkpoint(net, "dagger", SurrogateModel.default().X, {}, {}, {}), buf)
        blob = buf.getvalue()
    return load_policy_bytes(blob, fmt)


@pytest.mark.parametrize("fmt", ["koi-checkpoint", "onnx"])
def test_the_policy_feeds_its_own_last_action_and_each_fresh_copy_its_own(fmt, tmp_path):
    net = net_that_copies_its_last_action()
    policy = served(net, fmt, tmp_path)
    assert policy.last_action
    obs = observations(40, seed=1)

    def by_hand(m_first):
        out, prev = [], m_first
        for o in obs:
            with torch.no_grad():
                prev = int(torch.argmax(net(torch.from_numpy(o[None]), torch.tensor([[float(prev)]]))))
            out.append(prev)
        return out

    expected = by_hand(M_PREV_DEFAULT)
    assert len(set(expected)) > 1  # the sequence depends on what came before
    other = policy.fresh()
    got = [policy.act(*o) for o in obs]
    assert got == expected
    assert other.m_prev == M_PREV_DEFAULT  # the copy kept its own state
    policy.reset()
    assert [policy.act(*o) for o in obs] == expected
    policy.see_action(0)  # a step that another decided: the next decision follows it
    assert policy.act(*obs[0]) == by_hand(0)[0]


def test_the_env_gives_each_fish_its_previous_action():
    env = FishEnv(EnvConfig(n_envs=6, curve="line", seed=1))
    assert torch.equal(env.last_actions(), torch.full((6, 1), float(M_PREV_DEFAULT)))
    m = torch.tensor([0, 1, 2, 4, 5, 6])
    env.step(m)
    assert torch.equal(env.last_actions()[:, 0], m.float())
    env.reset(torch.tensor([1, 4]))
    assert env.last_actions()[:, 0].tolist() == [0.0, 3.0, 2.0, 4.0, 3.0, 6.0]


def test_a_hot_swap_mid_run_hands_the_new_policy_the_action_sent_last(tmp_path):
    import hashlib

    from tests.services.policy.test_service_mpc import FakeNode
    from koi.services.policy.los import LOSPolicy
    from koi.services.policy.service import PolicyService

    node = FakeNode()
    svc = PolicyService(node, LOSPolicy(), SurrogateModel.default(), "fish1")
    for k in range(3):
        node.handlers["obs"](Obs("fish1", 0, k, 0.0, k % 2, 0.2, 0.3, 0.4, 0.0, 0.0, False, None, "p1"), "")
    sent = node.sent[-1].m
    export_onnx(net_that_copies_its_last_action(), tmp_path / "p.onnx")
    blob = (tmp_path / "p.onnx").read_bytes()
    update = PolicyUpdate("fish1", "v1", "onnx", hashlib.sha256(blob).hexdigest(), blob, 0.0, "test")
    svc._check_update(update)
    assert svc.policy.last_action and svc.policy.m_prev == sent
    o = Obs("fish1", 0, 3, 0.0, 1, 0.2, 0.3, 0.4, 0.0, 0.0, False, None, "p1")
    expected = load_policy_file(tmp_path / "p.onnx")
    expected.see_action(sent)
    node.handlers["obs"](o, "")
    assert node.sent[-1].m == expected.act(1, 0.2, 0.3, 0.4, 0.0) and svc.policy.m_prev == node.sent[-1].m
