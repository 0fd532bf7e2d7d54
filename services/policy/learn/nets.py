"""The learned policy's networks and its checkpoint format.

PolicyNet maps s_k = [t_a, v, d, alpha, beta] (raw units) to 7 logits; the fixed observation
scaling is its first operation, so it travels inside the checkpoint and the ONNX graph. Its
layers are laid out like rsl-rl's MLP (Linear, activation, ..., Linear, numbered from 0), so a
PPO actor trained with rsl-rl loads into it unchanged. A PolicyNet built with `last_action`
also sees m_prev, the action index (0..6) the fish swam in the previous step (M_PREV_DEFAULT,
the straight action, before the first): its own weights `prev` (Linear(1, first hidden), no
bias) add (m_prev - 3) / 3 to the first layer, so the observation input stays [B, 5] and a
single default m_prev [1, 1] broadcasts over any batch (the ONNX input's initializer default).
One built with `last_obs` also sees obs_delta = s_k - s_{k-1} (`koi.services.policy.base.obs_delta`,
zeros at a run's first step), scaled by OBS_DELTA_SCALE, through its own weights `delta`
(Linear(5, first hidden), no bias): how the fish's heading, distance and speed are changing,
which a body's turn rate and beat show and one observation does not. Its default, zeros [1, 5],
adds nothing. One built with `see_end` also sees s_left, the arc length from the projection P to
the path's end (m; `koi.services.guidance.task.end_ahead`), as 1 - min(s_left, S_END) / S_END
through its own weights `end` (Linear(1, first hidden), no bias): 0 while the end is S_END or
more ahead (its default, S_LEFT_FAR, and inf on open water add nothing), 1 at the end. s_k holds
no distance along the path, so without it a policy cannot plan where its last stride lands.

A checkpoint (`policy.pt`, torch.save of a dict of plain types and tensors, loadable with
weights_only=True) holds: format "koi-policy", format_version, algo, net (hidden sizes,
activation), actor (state dict), critic (state dict, for resuming), optimizer (for resuming),
obs_order, obs_scale, actions (X^m in rad), model (the surrogate table trained on), config,
train (the training figures) and version (the first 12 hex digits of the sha256 of the actor's
weights).
"""

from __future__ import annotations

import hashlib
import io
import math

import torch
from torch import nn

from koi.services.guidance.geometry import R_E
from koi.services.guidance.task import OBS_ORDER
from koi.services.policy.base import M_PREV_DEFAULT

OBS_SCALE = (1.0, 0.3, R_E, math.pi, math.pi)
"""Each observation is divided by this before the first layer: t_a, v (m/s), d (m), alpha, beta (rad)."""
OBS_DELTA_SCALE = (1.0, 0.06, R_E / 5, math.pi / 5, math.pi / 5)
"""obs_delta is divided by this: a step's changes are a fifth or less of the observation's range."""
S_END = 0.6
"""How far ahead a net with `see_end` sees the path's end, m: about 3.5 strides of the fastest
action (0.17 m), the teacher's 3-step look-ahead and a little more."""
S_LEFT_FAR = 1000.0
"""The s_left a net with `see_end` is given where none is known (the ONNX input's default), m:
far enough that the end adds nothing."""
N_ACTIONS = 7
FORMAT = "koi-policy"
FORMAT_VERSION = 1
ACTIVATIONS = {"tanh": nn.Tanh, "elu": nn.ELU, "relu": nn.ReLU}


def mlp(n_in: int, n_out: int, hidden: tuple[int, ...], activation: str) -> nn.Sequential:
    act = ACTIVATIONS[activation]
    layers, width = [], n_in
    for h in hidden:
        layers += [nn.Linear(width, h), act()]
        width = h
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class PolicyNet(nn.Module):
    """Actor: obs [B, 5] (and, with `last_action`, m_prev [B, 1] or [1, 1]; with `last_obs`,
    obs_delta [B, 5] or [1, 5]; with `see_end`, s_left [B, 1] or [1, 1]) -> logits [B, 7]. The
    paper's network: one hidden layer of 20 units, no extra input."""

    def __init__(self, hidden: tuple[int, ...] = (20,), activation: str = "tanh", last_action: bool = False,
                 last_obs: bool = False, see_end: bool = False):
        super().__init__()
        self.hidden, self.activation = tuple(hidden), activation
        self.last_action, self.last_obs, self.see_end = bool(last_action), bool(last_obs), bool(see_end)
        self.register_buffer("obs_scale", torch.tensor(OBS_SCALE, dtype=torch.float32))
        self.mlp = mlp(5, N_ACTIONS, self.hidden, activation)
        if self.extra_inputs and not self.hidden:
            raise ValueError("a policy with last_action, last_obs or see_end needs a hidden layer")
        if self.last_action:
            self.prev = nn.Linear(1, self.hidden[0], bias=False)
        if self.last_obs:
            self.register_buffer("delta_scale", torch.tensor(OBS_DELTA_SCALE, dtype=torch.float32))
            self.delta = nn.Linear(5, self.hidden[0], bias=False)
        if self.see_end:
            self.end = nn.Linear(1, self.hidden[0], bias=False)

    @property
    def extra_inputs(self) -> bool:
        """Whether the net reads anything beside obs."""
        return self.last_action or self.last_obs or self.see_end

    def forward(self, obs: torch.Tensor, m_prev: torch.Tensor | None = None,
                obs_delta: torch.Tensor | None = None, s_left: torch.Tensor | None = None) -> torch.Tensor:
        """m_prev (action indices as floats, [B, 1] or [1, 1]; default M_PREV_DEFAULT) is used only by
        a net with `last_action`, obs_delta ([B, 5] or [1, 5]; default zeros) only by one with
        `last_obs`, s_left (m, [B, 1] or [1, 1]; default S_LEFT_FAR) only by one with `see_end`; the
        others ignore them."""
        x = obs / self.obs_scale
        if not self.extra_inputs:
            return self.mlp(x)
        h = self.mlp[0](x)
        if self.last_action:
            if m_prev is None:
                m_prev = torch.full((1, 1), float(M_PREV_DEFAULT), dtype=x.dtype, device=x.device)
            h = h + self.prev((m_prev.to(x.dtype) - 3.0) / 3.0)
        if self.last_obs and obs_delta is not None:
            h = h + self.delta(obs_delta.to(x.dtype) / self.delta_scale)
        if self.see_end and s_left is not None:
            h = h + self.end(1.0 - torch.clamp(s_left.to(x.dtype), max=S_END) / S_END)
        return self.mlp[1:](h)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, m_prev: torch.Tensor | None = None,
            obs_delta: torch.Tensor | None = None, s_left: torch.Tensor | None = None) -> torch.Tensor:
        """Greedy action indices [B] (the deployment rule: highest probability)."""
        return torch.argmax(self(obs, m_prev, obs_delta, s_left), dim=-1)


class ValueNet(nn.Module):
    """Critic: obs [B, 5] -> V(s) [B]."""

    def __init__(self, hidden: tuple[int, ...] = (20,), activation: str = "tanh"):
        super().__init__()
        self.register_buffer("obs_scale", torch.tensor(OBS_SCALE, dtype=torch.float32))
        self.mlp = mlp(5, 1, tuple(hidden), activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(obs / self.obs_scale)[..., 0]


FUSED_DEVICES = ("cpu", "cuda")
"""Device types whose Adam step is torch's fused kernel (`adam`)."""


def adam(params, lr: float) -> torch.optim.Adam:
    """The RL trainers' Adam (A2C's, and PPO's in place of rsl-rl's own): torch's fused step on
    CPU and CUDA, one kernel for every parameter instead of a dozen operations each. The same
    update up to rounding; on the 2-core VM an A2C update at 256 fish took 2.4 ms against 2.9 ms,
    a PPO update (16 minibatches) 71 against 86 ms (README "Measured")."""
    params = list(params)
    return torch.optim.Adam(params, lr=lr, fused=bool(params) and params[0].device.type in FUSED_DEVICES)


def weights_version(actor: PolicyNet) -> str:
    """A short content hash of the actor's weights: the policy's version."""
    h = hashlib.sha256()
    for k, v in sorted(actor.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().to(torch.float32).numpy().tobytes())
    return h.hexdigest()[:12]


def make_checkpoint(actor: PolicyNet, algo: str, actions, model: dict, config: dict, train: dict,
                    critic: nn.Module | None = None, optimizer=None) -> dict:
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "algo": algo,
        "net": {"hidden": list(actor.hidden), "activation": actor.activation, "last_action": actor.last_action,
                "last_obs": actor.last_obs, "see_end": actor.see_end},
        "actor": {k: v.detach().cpu() for k, v in actor.state_dict().items()},
        "critic": {k: v.detach().cpu() for k, v in critic.state_dict().items()} if critic is not None else None,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "obs_order": list(OBS_ORDER), "obs_scale": list(OBS_SCALE), "actions": [float(a) for a in actions],
        "model": model, "config": config, "train": train, "version": weights_version(actor),
    }


class CheckpointError(ValueError):
    """A file or blob that is not a usable Koi policy checkpoint; the text says why."""


def load_checkpoint(source) -> tuple[PolicyNet, dict]:
    """(actor in eval mode, checkpoint dict) from a path or bytes. Raises CheckpointError."""
    try:
        f = io.BytesIO(source) if isinstance(source, (bytes, bytearray)) else source
        ck = torch.load(f, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{source}: no such file") from None
    except Exception as exc:
        raise CheckpointError(f"not a torch checkpoint ({type(exc).__name__}: {str(exc)[:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError("not a Koi policy checkpoint (format != 'koi-policy')")
    if ck.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint format_version {ck.get('format_version')} is not supported")
    if list(ck.get("obs_order", [])) != list(OBS_ORDER):
        raise CheckpointError(f"checkpoint observation order {ck.get('obs_order')} is not {list(OBS_ORDER)}")
    try:
        net = ck["net"]
        actor = PolicyNet(tuple(net["hidden"]), net["activation"], bool(net.get("last_action", False)),
                          bool(net.get("last_obs", False)), bool(net.get("see_end", False)))
        actor.load_state_dict(ck["actor"])
    except Exception as exc:
        raise CheckpointError(f"checkpoint weights do not fit the network ({str(exc)[:200]})") from None
    actor.eval()
    return actor, ck


def check_policy(actor: nn.Module) -> None:
    """A test forward pass: a batch of 3 observations must give finite logits [3, 7]."""
    obs = torch.tensor([[0, 0.0, 0.0, 0.0, 0.0], [1, 0.3, 0.2, -0.5, 0.3], [0, 0.2, -0.6, 3.0, -3.0]])
    with torch.no_grad():
        out = actor(obs)
    if tuple(out.shape) != (3, N_ACTIONS):
        raise CheckpointError(f"policy maps [3, 5] observations to {tuple(out.shape)}, not [3, 7] logits")
    if not bool(torch.all(torch.isfinite(out))):
        raise CheckpointError("policy gives non-finite logits")
