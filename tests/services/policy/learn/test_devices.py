"""The batched code runs on the device it is given (a GPU's): no tensor of it is made on the CPU.

This machine has no GPU, and on one device every tensor meets every other, so a tensor made
without a device (torch's default, the CPU) goes unnoticed here and fails on a GPU at its first
meeting with the state there ("Expected all tensors to be on the same device"). Two checks that
fail on the CPU instead:
- `FactoryWatch` sees every tensor factory call (arange, zeros, full, asarray of an array, ...)
  that names no device and makes more than a scalar (a 0-d CPU tensor meets a GPU's, as a number
  does) in the batched environments' steps and resets (the torch core, which a GPU runs; on this
  CPU the env would take the numpy one), the physics fish's and the greedy evaluation;
- the observation on torch's `meta` device, where every array of the table and the fish lives, so
  a CPU array anywhere raises.
The modules that make the networks (`nn.Linear`, buffers) are left out: `.to(device)` moves them."""

from __future__ import annotations

import traceback

import array_api_compat.torch as xt
import pytest
import torch
from torch.overrides import TorchFunctionMode

from koi.services.guidance import task
from koi.services.guidance.curves import episode_curve
from koi.services.guidance.path import build
from koi.services.policy.learn.a2c import greedy_eval
from koi.services.policy.learn.env import EnvConfig, FishEnv, PhysicsFishEnv
from koi.services.policy.learn.nets import PolicyNet

FACTORIES = {torch.arange, torch.zeros, torch.ones, torch.full, torch.empty, torch.tensor, torch.as_tensor,
             torch.asarray, torch.rand, torch.randn, torch.randint, torch.randperm, torch.eye, torch.linspace}


class FactoryWatch(TorchFunctionMode):
    """Records (function, the calling line of Koi's code) of each factory call that names no device
    and makes a tensor of more than 0 dimensions (asarray / as_tensor of a tensor keep its device)."""

    def __init__(self):
        super().__init__()
        self.hits: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if (func in FACTORIES and kwargs.get("device") is None and isinstance(out, torch.Tensor) and out.ndim > 0
                and not (func in (torch.as_tensor, torch.asarray) and args and isinstance(args[0], torch.Tensor))):
            stack = [f for f in traceback.extract_stack() if "/tests/" not in f.filename.replace("\\", "/")]
            ours = [f for f in stack if "/services/" in f.filename.replace("\\", "/")]
            where = f"{ours[-1].filename}:{ours[-1].lineno}" if ours else "outside Koi's code"
            self.hits.append(f"{func.__name__} at {where}")
        return out


@pytest.mark.parametrize("curve", ["line", "bezier"])
def test_the_torch_environment_makes_no_tensor_off_its_device(curve):
    env = FishEnv(EnvConfig(n_envs=16, curve=curve, seed=1, core="torch"))
    actions = torch.randint(0, 7, (6, 16), device="cpu")
    with FactoryWatch() as watch:
        env.reset()
        for a in actions:
            env.step(a)
        env.ends_ahead()
        env.last_actions()
    assert not watch.hits, sorted(set(watch.hits))


def test_the_physics_environment_and_the_greedy_evaluation_make_no_tensor_off_their_device():
    env = PhysicsFishEnv(EnvConfig(n_envs=4, curve="bezier", seed=1))
    actor = PolicyNet((8,), last_action=True, last_obs=True, see_end=True)
    with FactoryWatch() as watch:
        env.reset()
        for m in range(2):
            env.step(torch.full((4,), m, dtype=torch.int64, device="cpu"))
    assert not watch.hits, sorted(set(watch.hits))
    curves = FishEnv(EnvConfig(n_envs=8, curve="bezier", seed=2, core="torch", k_max=12))
    with FactoryWatch() as watch:
        reward = greedy_eval(actor, curves)
    assert not watch.hits, sorted(set(watch.hits))
    assert reward == reward  # a number: every fish's episode ended


def test_the_watch_sees_a_tensor_made_without_a_device():
    with FactoryWatch() as watch:
        torch.arange(3)
        torch.zeros(())  # a scalar: meets any device's tensors
        torch.asarray(torch.ones(2, device="cpu"))  # keeps its input's device
        torch.zeros(2, device="cpu")
    assert len(watch.hits) == 1 and watch.hits[0].startswith("arange")


@pytest.mark.parametrize("n_paths, rows_given", [(1, False), (2, False), (2, True)])
def test_the_observation_runs_where_its_table_lives(n_paths, rows_given):
    paths = [episode_curve("paper", 0, i)[0] for i in range(n_paths)]
    table = build(paths).to(xt, "meta", torch.float32)
    n = n_paths if not rows_given else 4
    x = torch.full((n,), 1.0, device="meta")
    k = torch.ones(n, dtype=torch.int64, device="meta")
    i_prev = torch.zeros(n, dtype=torch.int64, device="meta")
    rows = torch.zeros(n, dtype=torch.int64, device="meta") if rows_given else None
    o = task.observe(table, x, x, x * 0, k, x, x, i_prev, first=False, rows=rows)
    for f in (o.d, o.alpha, o.beta, o.reward, o.done, o.s_left):
        assert f.device.type == "meta" and f.shape == (n,)
