"""The CPG of section 2.2 (eq. 1-2): three coupled oscillators, one per joint.

Pure and written against an array namespace, so it runs on numpy or torch and over a batch of
fish. Decisions from `../shared/paper/NOTES.md`:
- the damping term is `-4 zeta_phi (phi_i' - 2 pi f)` (the paper prints phi_i for phi_i');
- the body wave runs head to tail: phi_1 - phi_2 = 1.396 rad, phi_2 - phi_3 = 2.094 rad at
  equilibrium, with the coupling biases b_ij = the desired phi_i - phi_j;
- eq. 2: X_c = u(k) during the first half of step k (h = T/2 = 0.5 s) and 0 in the second half.

theta_i is the angle of joint i relative to the link before it, in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from koi.services.arrays import array_namespace


@dataclass(frozen=True)
class CPGParams:
    """Fixed CPG parameters of section 2.2 (units in each field's comment)."""

    f: float = 1.0  # swing frequency, Hz
    R: tuple[float, float, float] = (0.0873, 0.1746, 0.2619)  # amplitudes, rad
    phase_lags: tuple[float, float] = (1.396, 2.094)  # varphi_12, varphi_23, rad
    zeta_r: float = 11.68  # 1/s
    zeta_phi: float = 5.84  # 1/s
    zeta_x: float = 14.4  # 1/s

    @property
    def h(self) -> float:
        """Control step h = T/2 = 1/(2 f), seconds."""
        return 0.5 / self.f

    def bias(self) -> np.ndarray:
        """b[i, j] = desired phi_i - phi_j (rad), 3 x 3."""
        phi = np.array([0.0, -self.phase_lags[0], -self.phase_lags[0] - self.phase_lags[1]])
        return phi[:, None] - phi[None, :]


@dataclass
class CPGState:
    """Oscillator state, each field shaped [..., 3]: amplitude r (rad), offset x (rad),
    phase phi (rad) and phase rate phi_dot (rad/s)."""

    r: object
    x: object
    phi: object
    phi_dot: object

    @classmethod
    def rest(cls, batch_shape: tuple[int, ...] = (), xp=np) -> "CPGState":
        """All oscillators at rest: zero amplitude, offset, phase and phase rate."""
        z = xp.zeros(batch_shape + (3,), dtype=xp.float64)
        return cls(z, xp.asarray(z, copy=True), xp.asarray(z, copy=True), xp.asarray(z, copy=True))


def x_target(t_in_step, u, h: float):
    """Eq. 2: X_c(t) = u(k) for t - kh < h/2, else 0 (rad)."""
    xp = array_namespace(u)
    return xp.where(xp.asarray(t_in_step < h / 2), u, xp.zeros_like(u))


def derivatives(state: CPGState, X_c, params: CPGParams, bias, xp=None):
    """Time derivatives of (r, x, phi, phi_dot) under eq. 1 for a common offset target X_c (rad),
    X_c shaped like the batch (it applies to all three joints). `xp`: the array namespace, found
    from the state when not given."""
    xp = xp or array_namespace(state.r)
    R = xp.asarray(params.R, dtype=state.r.dtype, device=state.r.device)  # the state's device (a GPU's)
    dr = params.zeta_r * (R - state.r)
    dx = params.zeta_x * (X_c[..., None] - state.x)
    diff = state.phi[..., :, None] - state.phi[..., None, :] - bias  # [..., i, j]
    coupling = xp.sum(diff, axis=-1)  # the j = i term is 0 - 0 - b_ii = 0
    ddphi = -(params.zeta_phi**2) * coupling - 4.0 * params.zeta_phi * (state.phi_dot - 2.0 * math.pi * params.f)
    return dr, dx, state.phi_dot, ddphi


def step_rk4(state: CPGState, X_c, dt: float, params: CPGParams, bias) -> CPGState:
    """Advance the CPG by dt seconds with the offset target X_c held constant (classical RK4)."""

    def add(s: CPGState, d, a: float) -> CPGState:
        return CPGState(s.r + a * d[0], s.x + a * d[1], s.phi + a * d[2], s.phi_dot + a * d[3])

    xp = array_namespace(state.r)
    k1 = derivatives(state, X_c, params, bias, xp)
    k2 = derivatives(add(state, k1, dt / 2), X_c, params, bias, xp)
    k3 = derivatives(add(state, k2, dt / 2), X_c, params, bias, xp)
    k4 = derivatives(add(state, k3, dt), X_c, params, bias, xp)
    d = [(a + 2 * b + 2 * c + e) / 6.0 for a, b, c, e in zip(k1, k2, k3, k4)]
    return add(state, d, dt)


def joint_angles(state: CPGState):
    """theta_i = x_i + r_i sin(phi_i), rad."""
    xp = array_namespace(state.r)
    return state.x + state.r * xp.sin(state.phi)


def run(u_seq, params: CPGParams = CPGParams(), dt: float = 0.001, state: CPGState | None = None):
    """Integrate the CPG over len(u_seq) steps of h seconds, u(k) applied as eq. 2.

    u_seq: inputs u(k) in rad, shaped [K] or [K, batch]. Returns (t [T], theta [T, ..., 3], state)
    where T = K * round(h / dt) + 1 samples, theta in rad, t in seconds from the first step.
    """
    xp = array_namespace(u_seq)
    u_seq = xp.asarray(u_seq, dtype=xp.float64)
    n_sub = int(round(params.h / dt))
    if abs(n_sub * dt - params.h) > 1e-9:
        raise ValueError(f"dt={dt} s must divide the step h={params.h} s")
    batch = tuple(u_seq.shape[1:])
    if state is None:
        state = CPGState.rest(batch, xp)
    bias = xp.asarray(params.bias(), dtype=xp.float64)
    thetas = [joint_angles(state)]
    for k in range(u_seq.shape[0]):
        for j in range(n_sub):
            # the target of eq. 2 at the start of the substep (a step change at h/2 lands on a
            # substep boundary because dt divides h/2 for the default dt)
            X_c = x_target(j * dt, u_seq[k, ...], params.h)
            state = step_rk4(state, X_c, dt, params, bias)
            thetas.append(joint_angles(state))
    t = xp.arange(len(thetas), dtype=xp.float64) * dt
    return t, xp.stack(thetas, axis=0), state
