"""The CPG settles to the stated frequency, phase differences and amplitudes; offsets follow eq. 2."""

import math

import numpy as np
import pytest

from koi.services.sim import cpg

P = cpg.CPGParams()


@pytest.fixture(scope="module")
def settled():
    t, theta, state = cpg.run(np.zeros(30), dt=0.001)
    return t, theta, state


def test_amplitudes_settle_to_R(settled):
    _, theta, _ = settled
    last_beat = theta[-1000:]
    np.testing.assert_allclose(last_beat.max(axis=0), P.R, rtol=1e-3)
    np.testing.assert_allclose(-last_beat.min(axis=0), P.R, rtol=1e-3)


def test_phase_rate_settles_to_2_pi_f(settled):
    _, _, state = settled
    np.testing.assert_allclose(state.phi_dot, 2 * math.pi * P.f, rtol=1e-6)


def test_phase_differences_settle_head_to_tail(settled):
    _, _, state = settled
    assert state.phi[0] - state.phi[1] == pytest.approx(1.396, abs=1e-6)
    assert state.phi[1] - state.phi[2] == pytest.approx(2.094, abs=1e-6)


def test_frequency_from_zero_crossings(settled):
    t, theta, _ = settled
    th = theta[-5000:, 2]
    ups = np.nonzero((th[:-1] < 0) & (th[1:] >= 0))[0]
    period = np.mean(np.diff(t[-5000:][ups]))
    assert period == pytest.approx(1.0 / P.f, rel=1e-3)


def test_offsets_follow_eq_2():
    """x_i rises toward u(k) during the first half of a step and decays toward 0 in the second."""
    u = 0.3
    _, _, state = cpg.run(np.zeros(10))
    xs = []
    s = state
    bias = P.bias()
    for j in range(500):
        s = cpg.step_rk4(s, cpg.x_target(np.float64(j * 0.001), np.array(u), P.h), 0.001, P, bias)
        xs.append(s.x.copy())
    xs = np.array(xs)
    # first-order response: x(t) = u (1 - exp(-zeta_x t)) until h/2, then decay
    t_half = 0.25
    assert xs[249, 0] == pytest.approx(u * (1 - math.exp(-P.zeta_x * t_half)), rel=1e-6)
    assert xs[499, 0] == pytest.approx(xs[249, 0] * math.exp(-P.zeta_x * 0.25), rel=1e-6)
    assert np.all(np.diff(xs[:249, 0]) > 0) and np.all(np.diff(xs[251:, 0]) < 0)
    np.testing.assert_allclose(xs[:, 0], xs[:, 2])  # X_i = X_c for all joints


def test_run_checks_dt_and_batches():
    with pytest.raises(ValueError, match="must divide"):
        cpg.run(np.zeros(2), dt=0.003)
    t, theta, _ = cpg.run(np.zeros((2, 4)), dt=0.01)
    assert theta.shape == (101, 4, 3) and t[-1] == pytest.approx(1.0)
