"""Drawing actions by inverse transform: the categorical distribution's frequencies, never a
category of probability 0, and an index in range whatever the rounding of the probabilities."""

import torch

from koi.services.policy.learn.sampling import sample


def test_samples_follow_the_probabilities():
    torch.manual_seed(0)
    probs = torch.softmax(torch.tensor([[0.0, 1.0, -1.0, 2.0, 0.5, -3.0, 0.2]]), -1).expand(200000, 7)
    s = sample(probs)
    assert s.shape == (200000,) and s.dtype == torch.int64
    freq = torch.bincount(s, minlength=7).double() / s.shape[0]
    assert torch.all((freq - probs[0].double()).abs() < 4 * (probs[0].double() / s.shape[0]).sqrt() + 1e-4)


def test_a_category_of_probability_zero_is_never_drawn():
    torch.manual_seed(1)
    probs = torch.tensor([[0.0, 0.5, 0.0, 0.5, 0.0, 0.0, 0.0], [0.0] * 6 + [1.0], [1.0] + [0.0] * 6])
    s = sample(probs.repeat(5000, 1)).view(5000, 3)
    assert set(s[:, 0].tolist()) == {1, 3} and set(s[:, 1].tolist()) == {6} and set(s[:, 2].tolist()) == {0}


def test_a_sum_rounded_below_the_draw_gives_the_last_index():
    probs = torch.full((1000, 7), 0.1)  # sums to 0.7: draws above it fall past the last category
    s = sample(probs)
    assert int(s.max()) == 6 and int(s.min()) >= 0
