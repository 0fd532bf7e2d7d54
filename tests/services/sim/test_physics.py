"""Sanity of the physics fish's dynamics (the model in services/sim/physics.py)."""

import math

import numpy as np

from services.sim.cpg import CPGParams
from services.sim.physics import Body, FishModel, PhysicsFish


def run(fish: PhysicsFish, inputs) -> np.ndarray:
    out = [np.stack(fish.pose(), -1)]
    for u in inputs:
        fish.step(np.broadcast_to(np.asarray(u, dtype=np.float64), (fish.n,)))
        out.append(np.stack(fish.pose(), -1))
    return np.array(out)  # [K+1, N, 3]


def test_coasts_to_rest_with_the_cpg_off():
    fish = PhysicsFish(1, FishModel(cpg=CPGParams(R=(0.0, 0.0, 0.0))))
    fish.qd[:] = [0.3, 0.0, 0.0]
    P = run(fish, [0.0] * 60)
    v = np.hypot(*np.diff(P[:, 0, :2], axis=0).T) / 0.5
    # quadratic drag: the speed falls monotonically, roughly as 1 / t
    assert v[0] > 0.2 and v[-1] < 0.4 * v[0] and np.all(np.diff(v) <= 1e-12)


def test_mirrored_inputs_give_mirrored_motion():
    """(u, t_a) mirrors (-u, 1 - t_a): the mirrored fish gets the opposite inputs and its CPG a
    half-period phase shift, and its motion is the mirror image of the first's."""
    fish = PhysicsFish(2)
    fish.cpg.phi[1] += math.pi
    rng = np.random.default_rng(0)
    u = rng.choice([-0.26, -0.09, 0.0, 0.18, 0.35], 12)
    out = [np.stack(fish.pose(), -1)]
    for uk in u:
        fish.step(np.array([uk, -uk]))
        out.append(np.stack(fish.pose(), -1))
    P = np.array(out)
    np.testing.assert_allclose(P[:, 1, 0], P[:, 0, 0], atol=1e-9)
    np.testing.assert_allclose(P[:, 1, 1], -P[:, 0, 1], atol=1e-9)
    np.testing.assert_allclose(P[:, 1, 2], -P[:, 0, 2], atol=1e-9)
    assert np.max(np.abs(P[:, 0, 2])) > 0.1  # it did turn


def test_halving_the_time_step_changes_a_10_s_trajectory_little():
    """Tolerance: 5 mm in position (0.2 % of the 3 m swum) and 5 mrad in heading over 10 s."""
    inputs = [0.35, 0.35, -0.18, 0.0] * 5
    a = run(PhysicsFish(1, FishModel(dt=0.005)), inputs)
    b = run(PhysicsFish(1, FishModel(dt=0.0025)), inputs)
    assert np.max(np.hypot(a[:, 0, 0] - b[:, 0, 0], a[:, 0, 1] - b[:, 0, 1])) < 5e-3
    assert np.max(np.abs(a[:, 0, 2] - b[:, 0, 2])) < 5e-3


def test_momentum_is_conserved_without_fluid_forces():
    """No drag, no added mass, no trailing-edge force: the body wiggles but its centre of mass
    stays where it started (zero total momentum from rest), up to the integrator's error, which
    falls as dt^4 (RK4)."""
    body = Body(C_N=(0.0, 0.0, 0.0, 0.0), C_f=0.0, beta=0.0)
    drift = []
    for dt in (0.005, 0.0025):
        P = run(PhysicsFish(1, FishModel(body=body, dt=dt)), [0.35, -0.26, 0.0, 0.18] * 2)
        drift.append(np.max(np.abs(P[:, 0, :2] - P[0, 0, :2])))
    assert drift[0] < 1e-4 and drift[1] < drift[0] / 8


def test_it_swims_forward_and_turns_with_the_sign_of_u():
    fish = PhysicsFish(3)
    P = run(fish, [np.array([0.0, 0.35, -0.35])] * 16)
    assert P[-1, 0, 0] - P[0, 0, 0] > 0.05  # forward along +x (heading 0)
    assert P[-1, 1, 2] > 0.3 and P[-1, 2, 2] < -0.3  # u > 0 turns left (counter-clockwise)


def test_the_head_yaws_and_sways_with_the_tail_beat():
    fish = PhysicsFish(1)
    yaws, sways = [], []
    for k in range(12):
        for j in range(100):
            fish.substep(np.array([0.0]), j * fish.model.dt)
            yaws.append(fish.q[0, 2])
            sways.append(fish.q[0, 1])
    yaw = np.array(yaws[-400:])
    assert np.ptp(yaw) > 0.01  # the head oscillates in yaw by more than half a degree
    crossings = np.sum(np.diff(np.sign(yaw - yaw.mean())) != 0)
    assert 3 <= crossings <= 5  # two per beat: at the tail-beat frequency (2 s of 1 Hz beats)


def test_batched_fish_are_independent():
    one = run(PhysicsFish(1), [0.18] * 6)[:, 0]
    many = run(PhysicsFish(5), [np.array([0.18, 0.0, -0.26, 0.35, 0.18])] * 6)
    np.testing.assert_allclose(many[:, 0], one, atol=1e-12)
    np.testing.assert_allclose(many[:, 4], one, atol=1e-12)
