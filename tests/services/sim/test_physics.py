"""Sanity of the physics fish's dynamics (services/sim/physics.py) and the calibration bounds."""

import dataclasses
import math

import numpy as np

from koi.services.sim.calibration import check_bounds, experiment_fit, experiment_fits
from koi.services.sim.cpg import CPGParams
from koi.services.sim import cpg
from koi.services.sim.fishmodel import FishModel
from koi.services.sim.physics import PhysicsFish, solve3

DEFAULT = FishModel.default()
SYMMETRIC = dataclasses.replace(DEFAULT, servo=dataclasses.replace(DEFAULT.servo, bias=(0.0, 0.0, 0.0), asymmetry=0.0))
# ideal flow: added mass only (no drag, no trailing-edge force)
IDEAL = dataclasses.replace(DEFAULT, body=dataclasses.replace(DEFAULT.body, C_N=(0.0,) * 4, C_f=0.0, C_D_head=0.0,
                                                               fin_span=1e-9))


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


def impulse(fish: PhysicsFish):
    """Total linear momentum [N, 2] (kg m/s) and angular momentum about the origin [N] (kg m^2/s)
    of body plus fluid: per link m v + the fluid's impulse m_a v_t e + m_n v_n n, and
    (I + I_a) omega plus r x (that momentum)."""
    _, c, s, om, _, _, vx, vy = fish.link_state(fish.q, fish.qd, fish.phi, fish.phid)
    vt, vn = vx * c + vy * s, -vx * s + vy * c
    px = fish.m * vx + fish.m_a * vt * c - fish.m_n * vn * s
    py = fish.m * vy + fish.m_a * vt * s + fish.m_n * vn * c
    r = fish.centres(fish.q, fish.phi)
    L = (r[..., 0] * py - r[..., 1] * px + (fish.I + fish.I_a) * om).sum(1)
    return np.stack([px.sum(1), py.sum(1)], -1), L


def kinetic_energy(fish: PhysicsFish, q, qd, phi, phid) -> float:
    """Kinetic energy of body plus fluid (J) of fish 0."""
    _, c, s, om, _, _, vx, vy = fish.link_state(q, qd, phi, phid)
    vt, vn = vx * c + vy * s, -vx * s + vy * c
    return float((0.5 * fish.m * (vx**2 + vy**2) + 0.5 * fish.m_a * vt**2 + 0.5 * fish.m_n * vn**2
                  + 0.5 * (fish.I + fish.I_a) * om**2)[0].sum())


def test_momentum_and_angular_momentum_are_conserved_in_ideal_flow():
    """Drag off, no trailing-edge force: the servos are internal, so the total linear and angular
    momentum of body plus fluid stay zero from rest while the fish wiggles and turns, up to the
    integrator's error, which falls with dt."""
    worst = []
    for dt in (0.01, 0.005):
        fish = PhysicsFish(1, dataclasses.replace(IDEAL, dt=dt))
        P, L, yaw = [], [], []
        for u in [0.35, -0.26, 0.0, 0.18] * 2:
            for _ in range(round(fish.model.cpg.h / dt)):
                fish.substep(np.array([u]))
                p, l = impulse(fish)
                P.append(np.abs(p).max())
                L.append(abs(l[0]))
                yaw.append(fish.q[0, 2])
            fish.end_step(np.array([u]))
        worst.append((max(P), max(L)))
        assert np.ptp(yaw) > 0.1  # the head did swing and turn: there was angular motion to conserve
    # the body's own momentum reaches ~0.1 kg m/s in the beat; the totals stay ~1e-4 of that
    (p1, l1), (p2, l2) = worst
    assert p1 < 2e-5 and l1 < 1e-5, worst
    assert p2 < p1 / 4 and l2 < l1 / 4, worst


def test_the_servo_torques_do_the_work_the_body_and_fluid_gain():
    """In ideal flow the power the servos put in, sum T_j phi_j', equals the rate of change of the
    kinetic energy of body plus fluid (the joint rows of the equations of motion against energy,
    at random states and joint accelerations)."""
    fish = PhysicsFish(1, IDEAL)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.array([[0.3, 0.2, rng.uniform(-3, 3)]])
        qd, phi, phid = rng.normal(size=(1, 3)), 0.3 * rng.normal(size=(1, 3)), rng.normal(size=(1, 3))
        phidd = 3 * rng.normal(size=(1, 3))
        qdd, T = fish.prescribed(q, qd, phi, phid, phidd)
        e = 1e-6
        dK = (kinetic_energy(fish, q + e * qd, qd + e * qdd, phi + e * phid, phid + e * phidd)
              - kinetic_energy(fish, q - e * qd, qd - e * qdd, phi - e * phid, phid - e * phidd)) / (2 * e)
        assert abs(float((T * phid).sum()) - dK) < 1e-6 * max(1.0, abs(dK))
        assert abs(dK) > 1e-3


def steady(model: FishModel, us, steps: int = 40):
    """Steady distance per step (m) and beat turn (rad) of fish holding the inputs us, over the last 10 steps."""
    P = run(PhysicsFish(len(us), model), [np.asarray(us, dtype=np.float64)] * steps)
    d = np.hypot(*np.diff(P[-11:, :, :2], axis=0).transpose(2, 0, 1))
    return d.mean(0), (P[-1, :, 2] - P[-11, :, 2]) / 5


def test_it_swims_straight_at_table_1s_speed_and_turning_does_not_make_it_faster():
    """Steady straight speed inside the issue's bound (0.24-0.37 m/s); held turn inputs swim no
    more than 1.25 x as fast and turn with the sign of u (u > 0 turns left)."""
    us = [0.0, -0.18, 0.18, 0.35]
    D, beat = steady(DEFAULT, us)
    assert 0.24 <= D[0] / 0.5 <= 0.37, D
    assert np.all(D[1:] <= 1.25 * D[0]), D
    assert beat[1] < -0.2 and beat[2] > 0.2 and beat[3] > beat[2], beat


def test_the_servos_torque_limit_is_what_keeps_the_turning_fish_from_out_swimming_the_straight_one():
    """The cause of the earlier flaw, pinned: with servos ten times as strong the one-sided strokes
    of eq. 2 are followed at full speed and a held u = 0.18 out-swims the straight fish."""
    strong = dataclasses.replace(DEFAULT, servo=dataclasses.replace(DEFAULT.servo, stall_torque=1.4))
    D, _ = steady(strong, [0.0, 0.18], steps=30)
    assert D[1] > 1.4 * D[0], D


def test_a_servo_gives_its_stall_torque_at_rest_and_none_at_its_no_load_speed():
    fish = PhysicsFish(1)
    sv = fish.model.servo
    big = np.array([[1.0, -1.0, 0.0]])
    T = fish.servo_torque(np.zeros((1, 3)), np.array([[0.0, 0.0, sv.no_load_speed]]), big)
    np.testing.assert_allclose(T, [[sv.stall_torque, -sv.stall_torque, -sv.stall_torque]])
    T = fish.servo_torque(np.zeros((1, 3)), np.array([[sv.no_load_speed, -sv.no_load_speed, 0.0]]), big)
    np.testing.assert_allclose(T, [[0.0, 0.0, 0.0]], atol=1e-12)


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
    """The issue's bounds on the tables the paper's experiment measures on the shipped fish, with
    seed 0 and three more seeds (the seed draws the random-input runs)."""
    fits = experiment_fits(DEFAULT, [0, 1, 2, 3])
    for seed, fit in enumerate(fits):
        ok, why = check_bounds(fit.model)
        assert ok, (seed, why)
    # and the check itself can fail: servos ten times as strong out-swim the straight fish
    strong = dataclasses.replace(DEFAULT, servo=dataclasses.replace(DEFAULT.servo, stall_torque=1.4))
    ok, why = check_bounds(experiment_fit(strong).model)
    assert not ok and any("as far per step as the straight fish" in w for w in why)
