"""The physics fish on torch is the numpy reference's own code in another namespace: the same
equations to 1e-12 and the same motion, every effect on, to rounding."""

import array_api_compat.torch as xt
import numpy as np
import pytest
import torch

from koi.services.sim.fishmodel import Battery, Current, FishModel, Walls
from koi.services.sim.physics import PhysicsFish
from koi.services.sim.surrogate import SurrogateModel

BASE = FishModel.default()
ALL = BASE.with_effects(current=Current("pump", speed=0.05, sense=1.0), delay=0.1, battery=Battery(over_s=20.0),
                        joint_bias=(0.01, -0.02, 0.0), added_drag=0.001, walls=Walls())
STARTS = (np.array([0.2, 1.0, 2.0, 2.8]), np.array([0.1, 1.0, 1.0, 1.9]), np.array([0.0, 1.0, -2.0, 3.0]))


def pair(model):
    ref, port = PhysicsFish(4, model), PhysicsFish(4, model, xp=xt, device="cpu")
    ref.reset(*STARTS)
    port.reset(*(torch.as_tensor(a) for a in STARTS))
    return ref, port


@pytest.mark.parametrize("model", [BASE, ALL], ids=["plain", "every-effect"])
def test_the_equations_agree_to_1e_12(model):
    ref, port = pair(model)
    rng = np.random.default_rng(1)
    state = [rng.normal(0, 0.3, (4, 3)) for _ in range(4)]
    state[0][:, :2] = np.stack(STARTS[:2], -1)  # near the walls, for the contacts
    M, f = ref.equations(*state)
    Mt, ft = port.equations(*(torch.as_tensor(s) for s in state))
    np.testing.assert_allclose(Mt.numpy(), M, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ft.numpy(), f, rtol=0, atol=1e-12)


@pytest.mark.parametrize("model", [BASE, ALL], ids=["plain", "every-effect"])
def test_the_motion_agrees(model):
    ref, port = pair(model)
    X = SurrogateModel.default().X
    rng = np.random.default_rng(0)
    for _ in range(3):
        u = X[rng.integers(0, 7, 4)]
        ref.step(u)
        port.step(torch.as_tensor(u))
        for a, b in zip(ref.pose(), port.pose()):
            np.testing.assert_allclose(b.numpy(), a, rtol=0, atol=1e-6)
        np.testing.assert_allclose(port.phi.numpy(), ref.phi, rtol=0, atol=1e-6)
    assert isinstance(port.q, torch.Tensor) and port.q.dtype == torch.float64
