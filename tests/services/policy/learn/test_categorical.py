"""The categorical distribution added to rsl-rl: log-prob, entropy and KL are those of a
categorical distribution over 7 actions."""

import math

import torch

from koi.services.policy.learn.categorical import CategoricalDistribution


def test_log_prob_entropy_kl():
    torch.manual_seed(0)
    logits = torch.randn(5, 7)
    d = CategoricalDistribution(1, 7)
    d.update(logits)
    p = torch.softmax(logits, -1)
    actions = torch.tensor([[0.0], [3.0], [6.0], [2.0], [5.0]])
    expected = torch.log(p[torch.arange(5), actions[:, 0].long()])
    torch.testing.assert_close(d.log_prob(actions), expected)
    torch.testing.assert_close(d.entropy, -(p * p.log()).sum(-1))
    other = torch.randn(5, 7)
    q = torch.softmax(other, -1)
    torch.testing.assert_close(d.kl_divergence((logits,), (other,)), (p * (p.log() - q.log())).sum(-1))
    assert torch.allclose(d.kl_divergence((logits,), (logits,)), torch.zeros(5), atol=1e-6)


def test_uniform_logits_and_samples():
    d = CategoricalDistribution(1, 7)
    d.update(torch.zeros(20000, 7))
    assert torch.allclose(d.entropy, torch.full((20000,), math.log(7)))
    s = d.sample()
    assert s.shape == (20000, 1) and s.dtype == torch.float32
    counts = torch.bincount(s[:, 0].long(), minlength=7).float() / 20000
    assert torch.all((counts - 1 / 7).abs() < 0.015)
    assert d.params[0].shape == (20000, 7) and d.input_dim == 7


def test_deterministic_output_is_the_argmax():
    d = CategoricalDistribution(1, 7)
    logits = torch.tensor([[0.1, 3.0, 0.0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 9.0]])
    assert d.deterministic_output(logits).tolist() == [[1.0], [6.0]]
    assert d.as_deterministic_output_module()(logits).tolist() == [[1.0], [6.0]]
