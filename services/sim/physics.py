"""A physics fish: a planar swimmer of a head and three links, driven by the CPG through servos.

Work in progress toward the physics-fish issue (the model is here and checked for sanity; its
calibration against Table 1, the switchable effects, the camera model and the service engine are
not done yet; see the issue's note). Known flaw, to fix before calibrating: a strongly bent body
swims much faster than a straight one (held u = -0.26 rad: about 0.27 m per step against 0.04 for
u = 0), which real fish do not; the trailing-edge force, applied to a tail at large angles, is the
first suspect (Lighthill's small-amplitude form), and a search that raised the trailing-edge depth
to match Table 1's straight speed made it worse.

Model (all SI; angles counter-clockwise):
- Bodies: link 0 is the head, links 1..3 follow it tail-ward; link 3 carries the caudal fin.
  Joint i (1..3) sits between link i-1 and link i; its angle phi_i is link i's angle relative to
  link i-1, so link i points along theta + sum_{j<=i} phi_j (theta: the head's heading).
- Actuation: the CPG (`services.sim.cpg`, eq. 1-2) gives the commanded joint angles; each servo
  tracks its command as a critically damped second-order system of natural frequency `servo_w`
  with its rate limited to `servo_rate` (rad/s).
- Free motion: the head's (X, Y, theta) follow from Newton-Euler for the whole body with the joint
  angles prescribed: the three equations (total force, total moment about the head) are linear in
  (X'', Y'', theta'') and solved per fish, batched over fish.
- Fluid forces per link, with the link's velocity relative to the water split into its tangential
  part v_t and normal part v_n:
  * resistive drag: F_t = -1/2 rho C_f A_wet |v_t| v_t, F_n = -1/2 rho C_N h l |v_n| v_n, and a
    rotational damping moment -(1/64) rho C_N h l^4 |omega| omega (physics NOTES.md);
  * reactive (added-mass) forces in the spirit of Lighthill's elongated-body theory: each link
    carries a lateral added mass m_n = (pi/4) rho h^2 l beta, an axial one 0.07 m_n and a
    rotational one m_n l^2 / 12 (physics NOTES.md); the fluid's momentum p = M_a v (M_a in the link
    frame) and angular momentum I_a omega act back on the body as -dp/dt and -(dh/dt + v x p).
  Thrust and turning come out of these forces on the bending body: nothing is prescribed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.sim import cpg

RHO = 1000.0
"""Water density, kg/m^3."""


@dataclass(frozen=True)
class Body:
    """The fish's body: per link 0 (head) .. 3 (tail with fin). Lengths and heights in m, masses
    in kg, inertias about each link's centre in kg m^2 (a uniform rod's m l^2 / 12 by default)."""

    length: tuple = (0.20, 0.065, 0.065, 0.113)  # sums to 0.443 m
    mass: tuple = (0.61, 0.09, 0.08, 0.07)  # sums to 0.85 kg
    height: tuple = (0.075, 0.055, 0.045, 0.09)  # depth incl. fins: the caudal fin is tallest
    C_N: tuple = (1.0, 1.0, 1.0, 1.0)  # normal drag coefficients (fitted ~1.0 for body and fin)
    C_f: float = 0.006  # skin friction at Re ~ 1.3e5 (laminar 0.0036 .. turbulent 0.0070)
    beta: float = 1.0  # Lighthill's added-mass factor
    axial_ratio: float = 0.07  # axial over lateral added mass (a 5:1 prolate body)

    def arrays(self):
        l, m, h = (np.asarray(v, dtype=np.float64) for v in (self.length, self.mass, self.height))
        I = m * l**2 / 12.0
        m_n = math.pi / 4 * RHO * h**2 * l * self.beta
        m_a = self.axial_ratio * m_n
        I_a = m_n * l**2 / 12.0
        A_side = h * l
        A_wet = 2.0 * h * l
        return l, m, I, m_n, m_a, I_a, A_side, A_wet, np.asarray(self.C_N, dtype=np.float64)


@dataclass(frozen=True)
class Servo:
    w: float = 40.0  # natural frequency, rad/s (a hobby servo: ~0.04 s to settle)
    rate: float = 8.0  # rate limit, rad/s


@dataclass(frozen=True)
class FishModel:
    body: Body = field(default_factory=Body)
    servo: Servo = field(default_factory=Servo)
    cpg: cpg.CPGParams = field(default_factory=cpg.CPGParams)
    dt: float = 0.005  # integration step, s (divides h/2)


def _e(a):
    return np.cos(a), np.sin(a)


class PhysicsFish:
    """N physics fish integrated together. State: head pose (X, Y, theta) and rates, servo angles
    phi [N, 3] and rates, and the CPG state."""

    def __init__(self, n: int, model: FishModel = FishModel()):
        self.n, self.model = n, model
        b = model.body
        (self.l, self.m, self.I, self.m_n, self.m_a, self.I_a, self.A_side, self.A_wet, self.C_N) = b.arrays()
        self.C_f = b.C_f
        self.m_te = math.pi / 4 * RHO * b.height[-1] ** 2 * b.beta  # added mass per length at the trailing edge, kg/m
        L = len(self.l)
        # r_i = R + sum_j a[i, j] e(theta_j): centres of links, R the head's centre
        a = np.zeros((L, L))
        for i in range(1, L):
            a[i, 0] = -self.l[0] / 2
            for j in range(1, i):
                a[i, j] = -self.l[j]
            a[i, i] = -self.l[i] / 2
        self.a = a
        self.bias = model.cpg.bias()
        self.reset()

    def reset(self, x=0.0, y=0.0, yaw=0.0, ids=None) -> None:
        n = self.n
        if ids is None:
            self.q = np.zeros((n, 3))
            self.qd = np.zeros((n, 3))
            self.phi = np.zeros((n, 3))
            self.phid = np.zeros((n, 3))
            self.cpg = cpg.CPGState.rest((n,))
            self.t = np.zeros(n)
            ids = np.arange(n)
        # place the centre of gravity (straight body) at (x, y)
        off = np.asarray(self.m) @ self.a[:, 0] / np.sum(self.m)  # along the heading, from the head's centre
        x, y, yaw = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(yaw, float))
        self.q[ids] = np.stack([x - off * np.cos(yaw), y - off * np.sin(yaw), yaw], -1)
        self.qd[ids] = 0.0
        self.phi[ids] = 0.0
        self.phid[ids] = 0.0
        for f in ("r", "x", "phi", "phi_dot"):
            getattr(self.cpg, f)[ids] = 0.0
        self.t[ids] = 0.0

    # --- kinematics -------------------------------------------------------------------------------
    def link_angles(self, q, phi):
        """Absolute angles theta_i [N, 4] of the links (the head first). A positive joint angle
        deflects the tail to the LEFT (the body's link i points along -e(theta + ...), so that is a
        clockwise rotation of the link): then a positive u turns the fish left, as in Table 1."""
        cum = np.concatenate([np.zeros((q.shape[0], 1)), -np.cumsum(phi, axis=1)], axis=1)
        return q[:, 2:3] + cum

    def centres(self, q, phi):
        """Link centres [N, 4, 2] (m)."""
        th = self.link_angles(q, phi)
        c, s = _e(th)
        x = q[:, 0:1] + c @ self.a.T
        y = q[:, 1:2] + s @ self.a.T
        return np.stack([x, y], axis=-1)

    def centre_of_mass(self, q, phi):
        r = self.centres(q, phi)
        return np.einsum("nld,l->nd", r, self.m) / self.m.sum()

    # --- dynamics --------------------------------------------------------------------------------
    def accelerations(self, q, qd, phi, phid, phidd, current=None):
        """(X'', Y'', theta'') [N, 3] from Newton-Euler with prescribed joint motion."""
        n = q.shape[0]
        th = self.link_angles(q, phi)  # [N, L]
        cum_d = np.concatenate([np.zeros((n, 1)), -np.cumsum(phid, axis=1)], axis=1)
        cum_dd = np.concatenate([np.zeros((n, 1)), -np.cumsum(phidd, axis=1)], axis=1)
        om = qd[:, 2:3] + cum_d  # link angular rates
        c, s = _e(th)
        # e = (c, s), e_perp = (-s, c)
        # velocity v_i = R' + sum_j a_ij om_j e_perp_j
        vx = qd[:, 0:1] + (-s * om) @ self.a.T
        vy = qd[:, 1:2] + (c * om) @ self.a.T
        # acceleration a_i = R'' + theta'' w_i + b_i with w_i = sum_j a_ij e_perp_j and
        # b_i = sum_j a_ij (cum_dd_j e_perp_j - om_j^2 e_j)
        wx, wy = (-s) @ self.a.T, c @ self.a.T
        bx = (-s * cum_dd - c * om**2) @ self.a.T
        by = (c * cum_dd - s * om**2) @ self.a.T
        # fluid velocity relative to the link
        ux, uy = vx, vy
        if current is not None:
            ux, uy = vx - current[..., 0], vy - current[..., 1]
        # link-frame axes of each link: tangent e_i (toward the head) and normal
        ex, ey = c, s
        nx, ny = -s, c
        vt = ux * ex + uy * ey
        vn = ux * nx + uy * ny
        # resistive forces
        Ft = -0.5 * RHO * self.C_f * self.A_wet * np.abs(vt) * vt
        Fn = -0.5 * RHO * self.C_N * self.A_side * np.abs(vn) * vn
        Fx = Ft * ex + Fn * nx
        Fy = Ft * ey + Fn * ny
        tau = -(1.0 / 64.0) * RHO * self.C_N * self.height_arr() * self.l**4 * np.abs(om) * om
        # Lighthill's reactive force at the trailing edge (the tip of the last link), with t the tail
        # tangent toward the head and n its normal: F_TE = 1/2 m_TE w^2 t - m_TE u w n
        lt = self.l[-1] / 2
        tip_x = (c @ self.a[-1:].T)[:, 0] - lt * c[:, -1]  # tip relative to R
        tip_y = (s @ self.a[-1:].T)[:, 0] - lt * s[:, -1]
        vtx = ux[:, -1] + lt * s[:, -1] * om[:, -1]  # v_tip = v_3 + om x (-lt e_3)
        vty = uy[:, -1] - lt * c[:, -1] * om[:, -1]
        u_te = vtx * c[:, -1] + vty * s[:, -1]
        w_te = vtx * nx[:, -1] + vty * ny[:, -1]
        F_te_x = 0.5 * self.m_te * w_te**2 * c[:, -1] - self.m_te * u_te * w_te * nx[:, -1]
        F_te_y = 0.5 * self.m_te * w_te**2 * s[:, -1] - self.m_te * u_te * w_te * ny[:, -1]
        # added mass: the fluid's momentum p = m_a vt e + m_n vn n. With e' = om n, n' = -om e,
        # vt' = a.e + om vn and vn' = a.n - om vt:  dp/dt = M_a a + om (m_a - m_n)(vn e + vt n)
        k = om * (self.m_a - self.m_n)
        gx = k * (vn * ex + vt * nx)  # the velocity-dependent part of dp/dt
        gy = k * (vn * ey + vt * ny)
        munk = (self.m_n - self.m_a) * vt * vn  # v x p = vt vn (m_n - m_a)
        # effective mass matrix of each link in the world frame: m I + M_a
        Mxx = self.m + self.m_a * ex * ex + self.m_n * nx * nx
        Mxy = self.m_a * ex * ey + self.m_n * nx * ny
        Myy = self.m + self.m_a * ey * ey + self.m_n * ny * ny
        Itot = self.I + self.I_a
        # unknowns z = (X'', Y'', theta''); link accel a_i = (1,0)X'' + (0,1)Y'' + w_i theta'' + b_i
        # force on link i needed: f_i = M_i a_i + g_i ; must equal fluid resistive F_i
        # total force: sum_i M_i a_i = sum_i (F_i - g_i)
        # moment about R: sum_i [ (r_i - R) x (M_i a_i + g_i) + Itot_i (theta'' + cum_dd_i) + munk_i ] = sum_i [(r_i - R) x F_i + tau_i]
        rx, ry = c @ self.a.T, s @ self.a.T  # r_i - R
        A = np.zeros((n, 3, 3))
        rhs = np.zeros((n, 3))
        # rows 0, 1: force balance
        A[:, 0, 0] = Mxx.sum(1)
        A[:, 0, 1] = Mxy.sum(1)
        A[:, 0, 2] = (Mxx * wx + Mxy * wy).sum(1)
        A[:, 1, 0] = Mxy.sum(1)
        A[:, 1, 1] = Myy.sum(1)
        A[:, 1, 2] = (Mxy * wx + Myy * wy).sum(1)
        Mbx = Mxx * bx + Mxy * by
        Mby = Mxy * bx + Myy * by
        rhs[:, 0] = (Fx - gx - Mbx).sum(1) + F_te_x
        rhs[:, 1] = (Fy - gy - Mby).sum(1) + F_te_y
        # row 2: moment balance about R; (r x f) = rx fy - ry fx
        A[:, 2, 0] = (rx * Mxy - ry * Mxx).sum(1)
        A[:, 2, 1] = (rx * Myy - ry * Mxy).sum(1)
        A[:, 2, 2] = (rx * (Mxy * wx + Myy * wy) - ry * (Mxx * wx + Mxy * wy) + Itot).sum(1)
        rhs[:, 2] = (rx * (Fy - gy - Mby) - ry * (Fx - gx - Mbx) + tau - Itot * cum_dd - munk).sum(1) \
            + tip_x * F_te_y - tip_y * F_te_x
        return np.linalg.solve(A, rhs[..., None])[..., 0]

    def height_arr(self):
        return np.asarray(self.model.body.height, dtype=np.float64)

    # --- integration ------------------------------------------------------------------------------
    def servo_acc(self, phi, phid, cmd):
        w = self.model.servo.w
        return w * w * (cmd - phi) - 2.0 * w * phid

    def substep(self, u, t_in_step, current=None) -> None:
        """Advance every fish by dt with its step input u [N] (rad) at time t_in_step into the step."""
        dt = self.model.dt
        X_c = cpg.x_target(np.asarray(t_in_step), u, self.model.cpg.h)
        self.cpg = cpg.step_rk4(self.cpg, X_c, dt, self.model.cpg, self.bias)
        cmd = cpg.joint_angles(self.cpg)
        rate = self.model.servo.rate

        def deriv(q, qd, phi, phid):
            phidd = self.servo_acc(phi, phid, cmd)
            over = np.abs(phid) >= rate
            phidd = np.where(over & (np.sign(phidd) == np.sign(phid)), 0.0, phidd)
            qdd = self.accelerations(q, qd, phi, phid, phidd, current)
            return qd, qdd, phid, phidd

        s = (self.q, self.qd, self.phi, self.phid)
        k1 = deriv(*s)
        k2 = deriv(*(x + dt / 2 * d for x, d in zip(s, k1)))
        k3 = deriv(*(x + dt / 2 * d for x, d in zip(s, k2)))
        k4 = deriv(*(x + dt * d for x, d in zip(s, k3)))
        self.q, self.qd, self.phi, self.phid = (x + dt / 6 * (a + 2 * b + 2 * c_ + d)
                                               for x, a, b, c_, d in zip(s, k1, k2, k3, k4))
        self.t = self.t + dt

    def step(self, u) -> None:
        """One control step h with input u [N] (rad), eq. 2."""
        h, dt = self.model.cpg.h, self.model.dt
        for j in range(int(round(h / dt))):
            self.substep(np.asarray(u, dtype=np.float64), j * dt)

    def pose(self):
        """(x, y, yaw) [N] of each fish: its centre of gravity and the head's heading."""
        com = self.centre_of_mass(self.q, self.phi)
        return com[:, 0], com[:, 1], self.q[:, 2]
