"""The physics fish: a planar swimmer of a head and three links, driven by the CPG through servos.

Pure numpy, batched over N fish (every state array has the fish first). A fish model (body,
servos, calibration, switchable effects) comes from one JSON file (`koi.services.sim.fishmodel`); the
shipped default is `physics_fish.json`, calibrated against Table 1 (see its "calibration" block
and bench/physics_calibration.py).

Model (SI units; angles counter-clockwise; the tank frame of the project, origin at a corner):
- Bodies: link 0 is the head, links 1..3 follow it tail-ward; link 3 is the peduncle and the
  caudal fin. Joint i (1..3) sits between link i-1 and link i; its angle phi_i is link i's angle
  relative to link i-1. A positive joint angle deflects the tail to the left of the head, so a
  positive u turns the fish left, as in Table 1.
- Actuation: the CPG (`koi.services.sim.cpg`, eq. 1-2, u(k) applied as eq. 2) gives the commanded
  joint angles; the calibrated actuator asymmetry scales commands to the right (negative) by
  1 + `servo.asymmetry` and adds the rest angles `servo.bias` (plus the joint-bias effect). Each
  joint is an R/C servo, not a prescribed angle: a DC motor behind gears whose position controller
  drives it with a voltage proportional to the error, saturating at the supply, so its torque is
  T_m = stall_torque (clip(gain (cmd - phi), -1, 1) - phi' / no_load_speed) (`servo_torque`), and
  the joint moves as that torque, less its reflected rotor inertia, can move the links behind it
  against the water (`servo_motion`). The small beat of the straight gait needs a fraction of the
  stall torque; eq. 2's offset strokes (X_c = u on every joint for half a step, the whole tail
  swinging by up to 3 u twice a beat) need several times the stall torque at the speed the CPG
  asks, so the servos saturate and the strokes come slower and smaller. Without that limit the
  strokes out-swim the beat (with servos ten times as strong every turning input swims
  1.65-2.1 x as far per step as u = 0).
- Free motion: Newton-Euler for the chain (Boyer, Porez & Khalil 2006): the head's
  (X'', Y'', theta'') and the joints' phi'' solve one 6 x 6 linear system per fish: the whole
  body's force and moment balance about the head's centre, and at each joint the moment of the
  links behind it against the servo's torque (`equations`). The same rows give the joint
  torques of any prescribed motion (`prescribed`).
- Fluid forces per link, with the link's velocity relative to the water (the current subtracted)
  split into its tangential part v_t and normal part v_n:
  * resistive: F_t = -1/2 rho C_f A_wet |v_t| v_t (skin friction, A_wet = 2 h l),
    F_n = -1/2 rho C_N h l |v_n| v_n, a rotational damping moment -(1/64) rho C_N h l^4 |w| w,
    and the head's form drag -1/2 rho C_D A_front |v_t| v_t;
  * reactive, in the spirit of Lighthill's elongated-body theory: each link carries a lateral
    added mass m_n = (pi/4) rho h^2 l beta, an axial one 0.07 m_n and a rotational one
    m_n l^2 / 12; the fluid's momentum p = m_a v_t t + m_n v_n n and its angular momentum act
    back on the link as -dp/dt (this is the -d/dt integral(m w n) of the theory), and at the
    trailing edge the shed-momentum force F_TE = 1/2 m_TE w^2 t - m_TE u w n (m_TE = (pi/4) rho
    s^2 beta with s the fin's span, t the tail tangent toward the head, u and w the tip's
    tangential and normal velocity relative to the water);
  * flow separation at the fin: the theory assumes attached flow at the trailing edge. A fin
    swept sideways fast stalls; the model lets the normal velocity that feeds F_TE saturate
    smoothly, w_eff = w_s tanh(w / w_s) with w_s = `w_sep` + |u| tan(`stall_angle`) (m/s;
    calibrated, the stall-angle part off in the shipped fish), and the resistive normal force of
    the fin link carries the rest.
  Thrust and turning come out of these forces on the bending body: nothing is prescribed.
- What it matches and what it does not (bench/physics_calibration.py --seeds 0 1 2 3; README "The
  physics fish"): the fitted D at u = 0 is 0.97-1.05 x Table 1's, each input's D 0.95-1.20 x, no
  held input swims more than 1.15 x as far per step as u = 0, and the beat turns are 0.71-1.25 x
  Table 1's for |u| >= 0.09. It does not match the per-half-beat split of the turn (the head's yaw
  recoil lands on the step boundaries differently: at u = 0 A is about +0.12 / -0.17 rad against
  Table 1's +0.01 / -0.04, at u = +0.35 0.27 / 0.22 against 0.24 / 0.38); the largest inputs turn
  least like Table 1 (0.71-0.82 x: their strokes saturate the servos); random input sequences that
  alternate the side of the strokes swim faster than any held input (the paper's V_max rule gives
  0.47 m/s against 0.30).
- Effects (each off by default, `Effects`): a water current (uniform or the circulation cell a
  pump drives in the tank; every fluid force sees the relative velocity, and a non-uniform flow
  adds (m + M_a) Du_c/Dt, Froude-Krylov plus added mass, the body being neutrally buoyant); a
  command delay (the CPG sees u(k) that many seconds late); battery fade (the CPG's amplitudes
  and frequency fall linearly over a session); a joint bias; added drag (an extra drag area on
  the head); tank walls (see `Walls`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from koi.services.sim import cpg
from koi.services.sim.fishmodel import FishModel

RHO = 1000.0
"""Water density, kg/m^3."""


def pump_field(xy, speed: float, sense: float, tank):
    """The circulation cell of a pump in the tank: stream function
    psi = A sin(pi x / Lx) sin(pi y / Ly), no flow through the walls, largest speed `speed` (m/s)
    at the middle of the long walls; sense +1 counter-clockwise. xy [..., 2] (m) -> [..., 2] m/s."""
    Lx, Ly = tank
    A = sense * speed * Ly / math.pi
    x, y = xy[..., 0], xy[..., 1]
    u = A * (math.pi / Ly) * np.sin(math.pi * x / Lx) * np.cos(math.pi * y / Ly)  # d psi / dy
    v = -A * (math.pi / Lx) * np.cos(math.pi * x / Lx) * np.sin(math.pi * y / Ly)  # -d psi / dx
    return np.stack([u, v], axis=-1)


def solve3(A, b):
    """x with A x = b for a batch of 3 x 3 systems, A [N, 3, 3], b [N, 3] (Cramer's rule written
    out: on small batches it is several times faster than numpy.linalg.solve)."""
    a00, a01, a02 = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    a10, a11, a12 = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    a20, a21, a22 = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    m0 = a11 * a22 - a12 * a21
    m1 = a12 * a20 - a10 * a22
    m2 = a10 * a21 - a11 * a20
    det = a00 * m0 + a01 * m1 + a02 * m2
    x0 = b0 * m0 + a01 * (b2 * a12 - b1 * a22) + a02 * (b1 * a21 - b2 * a11)
    x1 = a00 * (b1 * a22 - b2 * a12) + b0 * m1 + a02 * (b2 * a10 - b1 * a20)
    x2 = a00 * (b2 * a11 - b1 * a21) + a01 * (b1 * a20 - b2 * a10) + b0 * m2
    return np.stack([x0, x1, x2], axis=-1) / det[:, None]


class PhysicsFish:
    """N physics fish integrated together.

    State: head centre and heading q = (X, Y, theta) [N, 3] (m, rad) and its rates qd, servo angles
    phi [N, 3] (rad) and rates phid, the CPG state, the time within the current step tau [N] and
    the session time t_session [N] (s, for battery fade). `u_prev` [N] is the last step's input
    (for the command delay)."""

    def __init__(self, n: int, model: FishModel | None = None):
        self.n = n
        self.model = model = model or FishModel.default()
        b = model.body
        self.l = np.asarray(b.length, dtype=np.float64)
        self.m = np.asarray(b.mass, dtype=np.float64)
        self.h = np.asarray(b.height, dtype=np.float64)
        self.C_N = np.asarray(b.C_N, dtype=np.float64)
        self.I = self.m * self.l**2 / 12.0
        self.m_n = math.pi / 4 * RHO * self.h**2 * self.l * b.beta
        self.m_a = b.axial_ratio * self.m_n
        self.I_a = self.m_n * self.l**2 / 12.0
        self.A_side = self.h * self.l
        self.A_wet = 2.0 * self.h * self.l
        self.CfA_wet = b.C_f * self.A_wet  # skin friction C_f A_wet per link, m^2
        self.m_te = math.pi / 4 * RHO * b.fin_span**2 * b.beta
        e = model.effects
        self.CdA_head = b.C_D_head * b.A_front + (e.added_drag or 0.0)
        L = len(self.l)
        # link centres r_i = R + sum_j a[i, j] e(theta_j), R the head's centre
        a = np.zeros((L, L))
        for i in range(1, L):
            a[i, 0] = -self.l[0] / 2
            for j in range(1, i):
                a[i, j] = -self.l[j]
            a[i, i] = -self.l[i] / 2
        self.a = a
        # d alpha_i / dz for z = (X'', Y'', theta'', phi_1'', phi_2'', phi_3''): link i turns
        # with the head and against every joint ahead of it (theta_i = theta - sum_{j <= i} phi_j)
        S = np.zeros((L, 6))
        S[:, 2] = 1.0
        for i in range(1, L):
            S[i, 3:3 + i] = -1.0
        self.S = S
        self.behind = np.tril(np.ones((L, L))).T.copy()  # [o, i]: link i is link o or behind it
        self.behind[0] = 1.0  # R, the head's centre: every link
        # contact points (walls): the nose, the three joints and the tail tip, each on a link at
        # an offset along it from its centre
        self.pt_link = np.array([0, 1, 2, 3, 3])
        self.pt_off = np.array([self.l[0] / 2, self.l[1] / 2, self.l[2] / 2, self.l[3] / 2, -self.l[3] / 2])
        self.bias_cpg = model.cpg.bias()
        self.joint_bias = np.asarray(model.servo.bias, dtype=np.float64) + np.asarray(e.joint_bias or (0.0, 0.0, 0.0))
        self.t_session = np.zeros(n)
        self.amplitude = np.ones(n)  # the CPG's amplitude target, a share of R (0: stop swimming)
        self.reset()

    # --- state ------------------------------------------------------------------------------------
    def reset(self, x=0.0, y=0.0, yaw=0.0, ids=None) -> None:
        """Put fish `ids` (all by default) at rest, straight, centre of gravity at (x, y) (m),
        heading yaw (rad); CPG at rest. The session clock (battery) keeps running."""
        n = self.n
        if ids is None:
            ids = np.arange(n)
            self.q = np.zeros((n, 3))
            self.qd = np.zeros((n, 3))
            self.phi = np.zeros((n, 3))
            self.phid = np.zeros((n, 3))
            self.cpg = cpg.CPGState.rest((n,))
            self.tau = np.zeros(n)
            self.u_prev = np.zeros(n)
        ids = np.asarray(ids)
        off = self.m @ self.a[:, 0] / self.m.sum()  # centre of gravity along the heading from R
        x, y, yaw = (np.broadcast_to(np.asarray(v, dtype=np.float64), ids.shape) for v in (x, y, yaw))
        self.q[ids] = np.stack([x - off * np.cos(yaw), y - off * np.sin(yaw), yaw], -1)
        for arr in (self.qd, self.phi, self.phid, self.cpg.r, self.cpg.x, self.cpg.phi, self.cpg.phi_dot):
            arr[ids] = 0.0
        self.tau[ids] = 0.0
        self.u_prev[ids] = 0.0

    def snapshot(self) -> tuple:
        """A copy of the whole state (for re-planning a step)."""
        c = self.cpg
        return tuple(np.copy(v) for v in (self.q, self.qd, self.phi, self.phid, c.r, c.x, c.phi, c.phi_dot,
                                          self.tau, self.u_prev, self.t_session, self.amplitude))

    def restore(self, snap: tuple) -> None:
        (self.q, self.qd, self.phi, self.phid, r, x, ph, phd, self.tau, self.u_prev, self.t_session,
         self.amplitude) = (np.copy(v) for v in snap)
        self.cpg = cpg.CPGState(r, x, ph, phd)

    # --- kinematics -------------------------------------------------------------------------------
    def link_angles(self, q, phi):
        """Absolute link angles [N, 4] (rad); link i points from its tail end toward its head end
        along e(theta_i)."""
        cum = np.concatenate([np.zeros((q.shape[0], 1)), -np.cumsum(phi, axis=1)], axis=1)
        return q[:, 2:3] + cum

    def centres(self, q, phi):
        """Link centres [N, 4, 2] (m)."""
        th = self.link_angles(q, phi)
        return np.stack([q[:, 0:1] + np.cos(th) @ self.a.T, q[:, 1:2] + np.sin(th) @ self.a.T], axis=-1)

    def centre_of_mass(self, q=None, phi=None):
        """Centre of gravity [N, 2] (m)."""
        q = self.q if q is None else q
        phi = self.phi if phi is None else phi
        return np.einsum("nld,l->nd", self.centres(q, phi), self.m) / self.m.sum()

    def points(self, q=None, phi=None):
        """The contact points [N, 5, 2] (m): nose, joints 1-3, tail tip."""
        q = self.q if q is None else q
        phi = self.phi if phi is None else phi
        th = self.link_angles(q, phi)[:, self.pt_link]
        r = self.centres(q, phi)[:, self.pt_link]
        return r + self.pt_off[:, None] * np.stack([np.cos(th), np.sin(th)], -1)

    def pose(self):
        """(x, y, yaw) [N] each: the centre of gravity (m) and the head's heading (rad, unwrapped)."""
        com = self.centre_of_mass()
        return com[:, 0], com[:, 1], self.q[:, 2].copy()

    # --- the flow ---------------------------------------------------------------------------------
    def current_at(self, xy):
        """Water velocity [..., 2] (m/s) at points xy [..., 2], or None without a current."""
        c = self.model.effects.current
        if c is None:
            return None
        if c.kind == "uniform":
            return np.broadcast_to(np.asarray(c.velocity, dtype=np.float64), xy.shape)
        return pump_field(xy, c.speed, c.sense, self.model.effects.tank)

    def current_accel(self, xy):
        """Du_c/Dt = (u_c . grad) u_c [..., 2] (m/s^2) of the steady current at xy (central
        differences, 0.1 mm); zero for a uniform current."""
        c = self.model.effects.current
        if c is None or c.kind == "uniform":
            return None
        eps = 1e-4
        u = self.current_at(xy)
        dx = (self.current_at(xy + [eps, 0.0]) - self.current_at(xy - [eps, 0.0])) / (2 * eps)
        dy = (self.current_at(xy + [0.0, eps]) - self.current_at(xy - [0.0, eps])) / (2 * eps)
        return u[..., 0:1] * dx + u[..., 1:2] * dy

    # --- dynamics ---------------------------------------------------------------------------------
    def link_state(self, q, qd, phi, phid):
        """Per link [N, L]: angle th (rad), its cos and sin (tangent e = (c, s) toward the head,
        normal n = (-s, c)), angular rate om (rad/s), centre relative to R (rx, ry, m) and centre
        velocity (vx, vy, m/s): v_i = R' + sum_j a_ij om_j n_j."""
        n = q.shape[0]
        th = self.link_angles(q, phi)
        om = qd[:, 2:3] + np.concatenate([np.zeros((n, 1)), -np.cumsum(phid, axis=1)], axis=1)
        c, s = np.cos(th), np.sin(th)
        rx, ry = c @ self.a.T, s @ self.a.T
        vx = qd[:, 0:1] + (-s * om) @ self.a.T
        vy = qd[:, 1:2] + (c * om) @ self.a.T
        return th, c, s, om, rx, ry, vx, vy

    def wall_force(self):
        """The walls' total contact force on each fish now [N, 2] (N); zero without walls."""
        if self.model.effects.walls is None:
            return np.zeros((self.n, 2))
        th, _, _, om, rx, ry, vx, vy = self.link_state(self.q, self.qd, self.phi, self.phid)
        fx, fy, _, _ = self.contact(self.q, th, rx, ry, vx, vy, om)
        return np.stack([fx.sum(1), fy.sum(1)], -1)

    def equations(self, q, qd, phi, phid):
        """The equations of motion, linear in z = (X'', Y'', theta'', phi_1'', phi_2'', phi_3''):
        (M [N, 6, 6], f [N, 6]). Rows 0-2 are the whole body's force and moment balance about the
        head's centre R: M[:, :3] z = f[:, :3]. Row 2 + j (j = 1..3) is the moment that joint j's
        servo must apply to the links behind it for the motion z: T_j = M[:, 2 + j] z - f[:, 2 + j]
        (N m, along phi_j, the direction in which phi_j grows).

        Newton-Euler for the chain (Boyer, Porez & Khalil 2006): link i's centre accelerates as
        a_i = R'' + sum_k a_ik n_k alpha_k + b_i with alpha_k = theta'' - sum_{j <= k} phi_j'' the
        links' angular accelerations and b_i the centripetal part; each link needs the force
        E_i = M_i a_i + g_i - F_i (M_i its mass plus added mass, g_i the velocity part of the
        fluid momentum's rate, F_i the resistive forces) and the moment
        H_i = I_i alpha_i + munk_i - tau_i. The body's balance sums them over all links against
        the trailing-edge force and the wall contacts; the moment about joint j sums them over
        the links behind it."""
        n = q.shape[0]
        L = len(self.l)
        th, c, s, om, rx, ry, vx, vy = self.link_state(q, qd, phi, phid)
        # d alpha_i / dz = S[i] and d a_i / dz = Ja[:, i] ([N, L, 2, 6]); centripetal b_i
        S = self.S
        Ja = np.zeros((n, L, 2, 6))
        Ja[:, :, 0, 0] = 1.0
        Ja[:, :, 1, 1] = 1.0
        # sum_k a_ik n_k S_k: [N, L, 6] per component
        Ja[:, :, 0, 2:] = (-s[:, None, :] * self.a) @ S[:, 2:]
        Ja[:, :, 1, 2:] = (c[:, None, :] * self.a) @ S[:, 2:]
        bx = (-c * om**2) @ self.a.T
        by = (-s * om**2) @ self.a.T
        centres = np.stack([q[:, 0:1] + rx, q[:, 1:2] + ry], -1)
        ux, uy = vx, vy  # velocity relative to the water
        flow = self.current_at(centres)
        if flow is not None:
            ux, uy = vx - flow[..., 0], vy - flow[..., 1]
        vt = ux * c + uy * s
        vn = -ux * s + uy * c
        # resistive forces
        Ft = -0.5 * RHO * self.CfA_wet * np.abs(vt) * vt
        Ft[:, 0] -= 0.5 * RHO * self.CdA_head * np.abs(vt[:, 0]) * vt[:, 0]
        Fn = -0.5 * RHO * self.C_N * self.A_side * np.abs(vn) * vn
        Fx = Ft * c - Fn * s
        Fy = Ft * s + Fn * c
        tau = -(1.0 / 64.0) * RHO * self.C_N * self.h * self.l**4 * np.abs(om) * om
        # added mass: p = m_a vt e + m_n vn n; with e' = om n and n' = -om e, the velocity part of
        # dp/dt is om (m_a - m_n)(vn e + vt n); the fluid's moment on the link is -(v x p)
        k = om * (self.m_a - self.m_n)
        gx = k * (vn * c - vt * s)
        gy = k * (vn * s + vt * c)
        munk = (self.m_n - self.m_a) * vt * vn
        Mxx = self.m + self.m_a * c * c + self.m_n * s * s
        Mxy = (self.m_a - self.m_n) * c * s
        Myy = self.m + self.m_a * s * s + self.m_n * c * c
        Itot = self.I + self.I_a
        acc = self.current_accel(centres)
        if acc is not None:  # Froude-Krylov and added mass of the accelerating flow
            Fx = Fx + Mxx * acc[..., 0] + Mxy * acc[..., 1]
            Fy = Fy + Mxy * acc[..., 0] + Myy * acc[..., 1]
        # the trailing edge: the tip of the last link
        lt = self.l[-1] / 2
        tip_rx, tip_ry = rx[:, -1] - lt * c[:, -1], ry[:, -1] - lt * s[:, -1]
        tvx = vx[:, -1] + lt * s[:, -1] * om[:, -1]
        tvy = vy[:, -1] - lt * c[:, -1] * om[:, -1]
        if flow is not None:
            tf = self.current_at(np.stack([q[:, 0] + tip_rx, q[:, 1] + tip_ry], -1))
            tvx, tvy = tvx - tf[:, 0], tvy - tf[:, 1]
        u_te = tvx * c[:, -1] + tvy * s[:, -1]
        w_te = -tvx * s[:, -1] + tvy * c[:, -1]
        w_sep = self.model.body.w_sep + np.abs(u_te) * math.tan(self.model.body.stall_angle)
        if np.any(w_sep > 0):
            w_te = w_sep * np.tanh(w_te / np.where(w_sep > 0, w_sep, 1.0))
        gain = self.m_te * self.wall_gain(q[:, 0] + tip_rx, q[:, 1] + tip_ry)
        f_t = gain * 0.5 * w_te**2
        f_n = -gain * u_te * w_te
        # external point forces [N, P] at points (px, py) relative to R, on links pl: the
        # trailing edge and the wall contacts
        pfx = [f_t * c[:, -1] - f_n * s[:, -1]]
        pfy = [f_t * s[:, -1] + f_n * c[:, -1]]
        ppx, ppy, plink = [tip_rx], [tip_ry], [L - 1]
        if self.model.effects.walls is not None:
            cfx, cfy, cpx, cpy = self.contact(q, th, rx, ry, vx, vy, om)
            pfx += list(cfx.T)
            pfy += list(cfy.T)
            ppx += list(cpx.T)
            ppy += list(cpy.T)
            plink += list(self.pt_link)
        pfx, pfy, ppx, ppy = (np.stack(v, -1) for v in (pfx, pfy, ppx, ppy))
        plink = np.asarray(plink)
        # per link: E_i = Ec_i z + E0_i, H_i = Hc_i z + H0_i
        Ecx = Mxx[..., None] * Ja[:, :, 0] + Mxy[..., None] * Ja[:, :, 1]  # [N, L, 6]
        Ecy = Mxy[..., None] * Ja[:, :, 0] + Myy[..., None] * Ja[:, :, 1]
        E0x = Mxx * bx + Mxy * by + gx - Fx
        E0y = Mxy * bx + Myy * by + gy - Fy
        Hc = Itot[None, :, None] * S[None]  # [1, L, 6]
        H0 = munk - tau
        # the moments about R (row 2) and about joint j, the head end of link j (rows 2 + j), each
        # over the links behind that point (W) and the point forces on them (Wp)
        ox = np.concatenate([np.zeros((n, 1)), rx[:, 1:] + self.l[1:] / 2 * c[:, 1:]], 1)  # [N, L]
        oy = np.concatenate([np.zeros((n, 1)), ry[:, 1:] + self.l[1:] / 2 * s[:, 1:]], 1)
        W = self.behind  # [L, L]: W[o, i] = 1 when link i is behind point o
        Wp = W[:, plink]
        lx = W * (rx[:, None, :] - ox[:, :, None])  # [N, L, L]
        ly = W * (ry[:, None, :] - oy[:, :, None])
        rows = lx @ Ecy - ly @ Ecx + W @ Hc[0]  # [N, L, 6]
        const = (lx * E0y[:, None, :] - ly * E0x[:, None, :]).sum(-1) + H0 @ W.T
        qx = ppx[:, None, :] - ox[:, :, None]
        qy = ppy[:, None, :] - oy[:, :, None]
        ext = (Wp * (qx * pfy[:, None, :] - qy * pfx[:, None, :])).sum(-1)
        M = np.empty((n, 6, 6))
        f = np.empty((n, 6))
        M[:, 0] = Ecx.sum(1)
        M[:, 1] = Ecy.sum(1)
        f[:, 0] = pfx.sum(1) - E0x.sum(1)
        f[:, 1] = pfy.sum(1) - E0y.sum(1)
        M[:, 2], f[:, 2] = rows[:, 0], ext[:, 0] - const[:, 0]
        # the servo's moment on link j is counter-clockwise, -T_j (phi_j grows clockwise)
        M[:, 3:], f[:, 3:] = -rows[:, 1:], const[:, 1:] - ext[:, 1:]
        return M, f

    def prescribed(self, q, qd, phi, phid, phidd):
        """The head's accelerations (X'', Y'', theta'') [N, 3] and the joint torques T [N, 3] (N m)
        when the joints move with accelerations phidd [N, 3] whatever it takes (ideal servos)."""
        M, f = self.equations(q, qd, phi, phid)
        qdd = solve3(M[:, :3, :3], f[:, :3] - np.einsum("nij,nj->ni", M[:, :3, 3:], phidd))
        z = np.concatenate([qdd, phidd], -1)
        return qdd, np.einsum("nij,nj->ni", M[:, 3:], z) - f[:, 3:]

    def servo_torque(self, phi, phid, cmd):
        """The torque (N m, along phi) each servo's motor gives at its output: an R/C servo drives
        its DC motor with a voltage proportional to the position error, saturating at the supply
        (full drive beyond 1 / `gain` rad of error), and the motor's torque falls linearly with
        speed, from `stall_torque` at rest to 0 at `no_load_speed` (back EMF):
        T_m = stall_torque (clip(gain (cmd - phi), -1, 1) - phid / no_load_speed)."""
        sv = self.model.servo
        return sv.stall_torque * (np.clip(sv.gain * (cmd - phi), -1.0, 1.0) - phid / sv.no_load_speed)

    def servo_motion(self, q, qd, phi, phid, cmd):
        """z = (X'', Y'', theta'', phi'') [N, 6] under the servos' torques: the joints are not
        prescribed, each moves as its motor's torque (`servo_torque`) less the load and the
        motor's own inertia reflected through the gears (`servo.inertia`) allow:
        T_j(z) = T_m,j - J_r phi_j''."""
        M, f = self.equations(q, qd, phi, phid)
        M[:, 3:, 3:] += self.model.servo.inertia * np.eye(3)
        f[:, 3:] += self.servo_torque(phi, phid, cmd)
        return np.linalg.solve(M, f[..., None])[..., 0]

    def wall_gain(self, x, y):
        """Factor on the trailing-edge force near a wall (1 away from walls or without them)."""
        w = self.model.effects.walls
        if w is None or w.thrust_gain == 0:
            return 1.0
        Lx, Ly = self.model.effects.tank
        d = np.minimum(np.minimum(x, Lx - x), np.minimum(y, Ly - y))
        return 1.0 + w.thrust_gain * np.exp(-np.maximum(d, 0.0) / self.model.body.fin_span)

    def contact(self, q, th, rx, ry, vx, vy, om):
        """Wall contact: each contact point closer to a wall than the body's half width is pushed
        back by a spring-damper normal force (no friction); returns the forces (N) and the points
        relative to R (m), each [N, 5] (nose, joints 1-3, tail tip)."""
        w = self.model.effects.walls
        Lx, Ly = self.model.effects.tank
        li = self.pt_link
        c, s = np.cos(th[:, li]), np.sin(th[:, li])
        prx = rx[:, li] + self.pt_off * c
        pry = ry[:, li] + self.pt_off * s
        px, py = q[:, 0:1] + prx, q[:, 1:2] + pry
        pvx = vx[:, li] - self.pt_off * s * om[:, li]
        pvy = vy[:, li] + self.pt_off * c * om[:, li]
        r0 = w.half_width
        fx = np.zeros_like(px)
        fy = np.zeros_like(py)
        for pen, vel, sign, out in ((r0 - px, pvx, 1.0, fx), (px - (Lx - r0), pvx, -1.0, fx),
                                    (r0 - py, pvy, 1.0, fy), (py - (Ly - r0), pvy, -1.0, fy)):
            f = np.where(pen > 0, w.stiffness * pen - w.damping * sign * vel, 0.0)
            out += sign * np.maximum(f, 0.0)
        return fx, fy, prx, pry

    # --- integration ------------------------------------------------------------------------------
    def x_command(self, tau, u):
        """Eq. 2 with the command delay d: the CPG's offset target X_c (rad) at time tau into the
        step. It sees u(k) from tau = d to d + h/2; before d, the previous step's late tail."""
        h = self.model.cpg.h
        d = self.model.effects.delay
        s = tau - d
        prev = (s + h) < h / 2
        return np.where(s >= 0, np.where(s < h / 2, u, 0.0), np.where(prev, self.u_prev, 0.0))

    def cpg_params(self) -> cpg.CPGParams:
        """The CPG's parameters now: the amplitude target (`amplitude`, 1 = swim, 0 = stop: eq. 1's
        amplitudes then decay smoothly to 0, as the robot's CPG stops) and battery fade scale the
        amplitudes, battery fade the frequency, per fish."""
        p = self.model.cpg
        bat = self.model.effects.battery
        full = bool(np.all(self.amplitude == 1.0))
        if bat is None and full:
            return p
        scale = self.amplitude[:, None]
        f = p.f
        if bat is not None:
            frac = np.clip(self.t_session / bat.over_s, 0.0, 1.0)[:, None]
            scale = scale * (1.0 - bat.amplitude_drop * frac)
            f = p.f * (1.0 - bat.frequency_drop * frac)
        return dataclasses.replace(p, R=np.asarray(p.R) * scale, f=f)

    def substep(self, u) -> None:
        """Advance every fish by dt (s) under its step input u [N] (rad)."""
        dt = self.model.dt
        X_c = self.x_command(self.tau, u)
        self.cpg = cpg.step_rk4(self.cpg, X_c, dt, self.cpg_params(), self.bias_cpg)
        cmd = cpg.joint_angles(self.cpg)
        asym = self.model.servo.asymmetry
        if asym:
            cmd = np.where(cmd < 0, cmd * (1.0 + asym), cmd)
        cmd = cmd + self.joint_bias

        def deriv(q, qd, phi, phid):
            z = self.servo_motion(q, qd, phi, phid, cmd)
            return qd, z[:, :3], phid, z[:, 3:]

        s0 = (self.q, self.qd, self.phi, self.phid)
        k1 = deriv(*s0)
        k2 = deriv(*(x + dt / 2 * d for x, d in zip(s0, k1)))
        k3 = deriv(*(x + dt / 2 * d for x, d in zip(s0, k2)))
        k4 = deriv(*(x + dt * d for x, d in zip(s0, k3)))
        self.q, self.qd, self.phi, self.phid = (x + dt / 6 * (a + 2 * b + 2 * c + d)
                                               for x, a, b, c, d in zip(s0, k1, k2, k3, k4))
        self.tau = self.tau + dt
        self.t_session = self.t_session + dt

    def advance(self, u, until: float) -> None:
        """Integrate the current step under u [N] (rad) up to `until` seconds into it."""
        u = np.asarray(u, dtype=np.float64)
        dt = self.model.dt
        while self.tau[0] < until - dt / 2:
            self.substep(u)

    def step(self, u) -> None:
        """One control step h (s) with inputs u [N] (rad), eq. 2; the next step starts after it."""
        u = np.broadcast_to(np.asarray(u, dtype=np.float64), (self.n,))
        self.advance(u, self.model.cpg.h)
        self.end_step(u)

    def end_step(self, u) -> None:
        """Close the current step (taken under u [N], rad): the next one starts at tau = 0."""
        self.tau = np.zeros(self.n)
        self.u_prev = np.array(np.broadcast_to(np.asarray(u, dtype=np.float64), (self.n,)))
