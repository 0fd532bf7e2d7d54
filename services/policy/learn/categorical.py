"""A categorical action distribution for rsl-rl-lib, through its Distribution interface.

rsl-rl ships Gaussian and Beta distributions only. Here the actor's MLP outputs 7 logits (the
distribution's `input_dim`), a sample is one action index stored as a float in an action vector
of size 1 (`output_dim`, the env's `num_actions`), and log-prob, entropy and KL are those of the
categorical distribution. The deterministic output is the argmax (the deployment rule).
"""

from __future__ import annotations

import torch
from rsl_rl.modules.distribution import Distribution
from torch import nn

from koi.services.policy.learn.sampling import sample


class _Argmax(nn.Module):
    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return torch.argmax(logits, dim=-1, keepdim=True).to(logits.dtype)


class CategoricalDistribution(Distribution):
    def __init__(self, output_dim: int, n_categories: int = 7) -> None:
        if output_dim != 1:
            raise ValueError(f"a categorical action is one index: output_dim must be 1, got {output_dim}")
        super().__init__(output_dim)
        self.n_categories = n_categories
        self.logits: torch.Tensor | None = None  # the last update's, as the MLP gave them
        self.log_p: torch.Tensor | None = None  # their log-softmax: log-probabilities [B, n]

    def update(self, mlp_output: torch.Tensor) -> None:
        self.logits = mlp_output
        self.log_p = torch.log_softmax(mlp_output, dim=-1)

    def sample(self) -> torch.Tensor:
        return sample(self.log_p.exp()).unsqueeze(-1).to(self.logits.dtype)

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return torch.argmax(mlp_output, dim=-1, keepdim=True).to(mlp_output.dtype)

    def as_deterministic_output_module(self) -> nn.Module:
        return _Argmax()

    @property
    def input_dim(self) -> int:
        return self.n_categories

    @property
    def mean(self) -> torch.Tensor:
        """The most probable action index, [B, 1] (rsl-rl logs it as the mean)."""
        return torch.argmax(self.logits, dim=-1, keepdim=True).to(self.logits.dtype)

    @property
    def std(self) -> torch.Tensor:
        """Standard deviation of the action index under the distribution, [B, 1]."""
        p = self.log_p.exp()
        idx = torch.arange(self.n_categories, dtype=p.dtype, device=p.device)
        mean = (p * idx).sum(-1, keepdim=True)
        return ((p * (idx - mean) ** 2).sum(-1, keepdim=True)).sqrt()

    @property
    def entropy(self) -> torch.Tensor:
        return -(self.log_p.exp() * self.log_p).sum(-1)

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        return (self.logits,)

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        return self.log_p.gather(-1, outputs.long())[..., 0]

    def kl_divergence(self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]) -> torch.Tensor:
        old = torch.log_softmax(old_params[0], dim=-1)
        new = torch.log_softmax(new_params[0], dim=-1)
        return (old.exp() * (old - new)).sum(-1)

    def init_mlp_weights(self, mlp: nn.Module) -> None:
        """Small last-layer weights: near-uniform initial action probabilities."""
        last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.orthogonal_(last.weight, gain=0.01)
        nn.init.zeros_(last.bias)
