"""Sanity of the physics fish's dynamics (services/sim/physics.py) and the calibration bounds."""

import dataclasses
import math

import numpy as np

from koi.services.sim.calibration import check_bounds, experiment_fit
from koi.services.sim.cpg import CPGParams
from koi.services.sim.fishmodel import FishModel, Servo
from koi.services.sim.physics import PhysicsFish, solve3

DEFAULT = FishModel.default()
SYMMETRIC = dataclasses.replace(DEFAULT, servo=Servo(w=DEFAULT.servo.w, rate=DEFAULT.servo.rate))


def run(fish: PhysicsFish, inputs) -> np.ndarray:
    out = [np.stack(fish.pose(), -1)]
    for u in inputs:
        fish.step(np.broadcast_to(np.asarray(u, dtype=np.float64), (fish.n,)))
        out.append(np.stack(fish.pose(), -1))
    return np.array(out)  # [K+1, N, 3]


def test_solve3_matches_numpy():
    rng = np.random.default_rng(0)
    A, b = rng.normal(size=(6, 3, 3)) + 3 * np.eye(3), rng.normal(size=(6, 3))
    np.testing.assert_allclose(solve3(A, b), np.linalg.solve(A, b[..., None])[..., 0], atol=1e-12)


def test_coasts_to_rest_with_the_cpg_off():
    fish = PhysicsFish(1, dataclasses.replace(DEFAULT, cpg=CPGParams(R=(0.0, 0.0, 0.0))))
    fish.qd[:] = [0.3, 0.0, 0.0]
    P = run(fish, [0.0] * 60)
    v = np.hypot(*np.diff(P[:, 0, :2], axis=0).T) / 0.5
    # quadratic drag: the speed falls monotonically, roughly as 1 / t
    assert v[0] > 0.1 and v[-1] < 0.2 * v[0] and np.all(np.diff(v) <= 1e-12)
    assert abs(P[-1, 0, 1]) < 1e-9 and abs(P[-1, 0, 2]) < 1e-9  # straight ahead, no turn


def test_mirrored_inputs_give_mirrored_motion_for_a_symmetric_body():
    """(u, t_a) mirrors (-u, 1 - t_a): the mirrored fish gets the opposite inputs and its CPG a
    half-period phase shift, and its motion is the mirror image of the first's."""
    fish = PhysicsFish(2, SYMMETRIC)
    fish.cpg.phi[1] += math.pi
    rng = np.random.default_rng(0)
    u = rng.choice([-0.26, -0.09, 0.0, 0.18, 0.35], 12)
    P = run(fish, [np.array([uk, -uk]) for uk in u])
    np.testing.assert_allclose(P[:, 1, 0], P[:, 0, 0], atol=1e-9)
    np.testing.assert_allclose(P[:, 1, 1], -P[:, 0, 1], atol=1e-9)
    np.testing.assert_allclose(P[:, 1, 2], -P[:, 0, 2], atol=1e-9)
    assert np.max(np.abs(P[:, 0, 2])) > 0.1  # it did turn


def test_halving_the_time_step_changes_a_10_s_trajectory_little():
    """Stated tolerance: 1 cm in position (0.3 % of the ~3 m swum) and 0.01 rad in heading over 10 s."""
    inputs = [0.35, 0.35, -0.18, 0.0] * 5
    a = run(PhysicsFish(1, DEFAULT), inputs)
    b = run(PhysicsFish(1, dataclasses.replace(DEFAULT, dt=DEFAULT.dt / 2)), inputs)
    assert np.hypot(*(a[-1, 0, :2] - a[0, 0, :2])) > 2.0
    assert np.max(np.hypot(a[:, 0, 0] - b[:, 0, 0], a[:, 0, 1] - b[:, 0, 1])) < 0.01
    assert np.max(np.abs(a[:, 0, 2] - b[:, 0, 2])) < 0.01


def test_momentum_is_conserved_without_fluid_forces():
    """No drag, no added mass, no trailing-edge force: the body wiggles but its centre of mass
    stays where it started (zero total momentum from rest), up to the integrator's error, which
    falls with dt."""
    body = dataclasses.replace(DEFAULT.body, C_N=(0.0,) * 4, C_f=0.0, beta=0.0, C_D_head=0.0)
    drift = []
    for dt in (0.01, 0.005):
        P = run(PhysicsFish(1, dataclasses.replace(DEFAULT, body=body, dt=dt)), [0.35, -0.26, 0.0, 0.18] * 2)
        drift.append(np.max(np.abs(P[:, 0, :2] - P[0, 0, :2])))
    assert drift[0] < 5e-4 and drift[1] < drift[0] / 8  # 0.2 mm at dt = 10 ms, ~20 x less at 5 ms


def test_it_swims_forward_and_turns_with_the_sign_of_u():
    P = run(PhysicsFish(3), [np.array([0.0, 0.35, -0.35])] * 16)
    assert P[-1, 0, 0] - P[0, 0, 0] > 0.5  # forward along +x (heading 0)
    assert P[-1, 1, 2] > 0.5 and P[-1, 2, 2] < -0.5  # u > 0 turns left (counter-clockwise)


def test_the_head_yaws_and_sways_with_the_tail_beat():
    fish = PhysicsFish(1)
    yaws = []
    for k in range(12):
        for _ in range(round(fish.model.cpg.h / fish.model.dt)):
            fish.substep(np.array([0.0]))
            yaws.append(fish.q[0, 2])
        fish.end_step(np.array([0.0]))
    yaw = np.array(yaws[-4 * 50:])  # the last 2 s
    yaw = yaw - np.polyval(np.polyfit(np.arange(len(yaw)), yaw, 1), np.arange(len(yaw)))
    assert np.ptp(yaw) > 0.01  # the head oscillates in yaw by more than half a degree
    crossings = np.sum(np.diff(np.sign(yaw)) != 0)
    assert 3 <= crossings <= 5  # two per beat: at the tail-beat frequency (2 s of 1 Hz beats)


def test_batched_fish_are_independent():
    one = run(PhysicsFish(1), [0.18] * 6)[:, 0]
    many = run(PhysicsFish(5), [np.array([0.18, 0.0, -0.26, 0.35, 0.18])] * 6)
    np.testing.assert_allclose(many[:, 0], one, atol=1e-12)
    np.testing.assert_allclose(many[:, 4], one, atol=1e-12)


def test_the_shipped_fish_meets_the_calibration_bounds():
    """The issue's bounds on the table the paper's experiment measures on the shipped fish."""
    fit = experiment_fit(DEFAULT)
    ok, why = check_bounds(fit.model)
    assert ok, why
    # and the check itself can fail: the uncalibrated symmetric body misses Table 1's asymmetry
    ok, why = check_bounds(experiment_fit(SYMMETRIC).model)
    assert not ok and any("x Table 1" in w for w in why)
