"""The physics fish: a planar swimmer of a head and three links, driven by the CPG through servos.

Batched over N fish (every state array has the fish first), written against an array namespace:
numpy by default (the reference the services, `koi experiment` and `koi mismatch` run), torch
(`PhysicsFish(n, model, xp=array_api_compat.torch, device=...)`) for batched training on CPU or
GPU; the two agree to rounding (tests/services/sim/test_physics_torch.py). A fish model (body,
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
from koi.services.arrays import array_namespace

from koi.services.sim import cpg
from koi.services.sim.fishmodel import FishModel

RHO = 1000.0
"""Water density, kg/m^3."""


def pump_field(xy, speed: float, sense: float, tank):
    """The circulation cell of a pump in the tank: stream function
    psi = A sin(pi x / Lx) sin(pi y / Ly), no flow through the walls, largest speed `speed` (m/s)
    at the middle of the long walls; sense +1 counter-clockwise. xy [..., 2] (m) -> [..., 2] m/s."""
    xp = array_namespace(xy)
    Lx, Ly = tank
    A = sense * speed * Ly / math.pi
    x, y = xy[..., 0], xy[..., 1]
    u = A * (math.pi / Ly) * xp.sin(math.pi * x / Lx) * xp.cos(math.pi * y / Ly)  # d psi / dy
    v = -A * (math.pi / Lx) * xp.cos(math.pi * x / Lx) * xp.sin(math.pi * y / Ly)  # -d psi / dx
    return xp.stack([u, v], axis=-1)


def solve3(A, b):
    """x with A x = b for a batch of 3 x 3 systems, A [N, 3, 3], b [N, 3] (Cramer's rule written
    out: on small batches it is several times faster than numpy.linalg.solve)."""
    xp = array_namespace(A)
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
    return xp.stack([x0, x1, x2], axis=-1) / det[:, None]


def _matvec(M, v, xp):
    """M [N, i, j] times v [N, j] -> [N, i]."""
    return xp.matmul(M, v[..., None])[..., 0]


class PhysicsFish:
    """N physics fish integrated together.

    State: head centre and heading q = (X, Y, theta) [N, 3] (m, rad) and its rates qd, servo angles
    phi [N, 3] (rad) and rates phid, the CPG state, the time within the current step tau [N] and
    the session time t_session [N] (s, for battery fade). `u_prev` [N] is the last step's input
    (for the command delay). `xp`: the array namespace of the state (numpy by default; e.g.
    `array_api_compat.torch`), `device` its device, float64 throughout."""

    def __init__(self, n: int, model: FishModel | None = None, xp=np, device=None):
        self.n = n
        self.xp, self.device = xp, device
        self.model = model = model or FishModel.default()
        b = model.body
        c = self._const
        l_ = np.asarray(b.length, dtype=np.float64)
        m_ = np.asarray(b.mass, dtype=np.float64)
        h_ = np.asarray(b.height, dtype=np.float64)
        self.l, self.m, self.h = c(l_), c(m_), c(h_)
        self.C_N = c(b.C_N)
        self.I = c(m_ * l_**2 / 12.0)
        m_n = math.pi / 4 * RHO * h_**2 * l_ * b.beta
        self.m_n = c(m_n)
        self.m_a = c(b.axial_ratio * m_n)
        self.I_a = c(m_n * l_**2 / 12.0)
        self.A_side = c(h_ * l_)
        self.A_wet = c(2.0 * h_ * l_)
        self.CfA_wet = c(b.C_f * 2.0 * h_ * l_)  # skin friction C_f A_wet per link, m^2
        self.m_te = math.pi / 4 * RHO * b.fin_span**2 * b.beta
        self.l_tail = float(l_[-1])
        e = model.effects
        self.CdA_head = b.C_D_head * b.A_front + (e.added_drag or 0.0)
        L = len(l_)
        # link centres r_i = R + sum_j a[i, j] e(theta_j), R the head's centre
        a = np.zeros((L, L))
        for i in range(1, L):
            a[i, 0] = -l_[0] / 2
            for j in range(1, i):
                a[i, j] = -l_[j]
            a[i, i] = -l_[i] / 2
        self.a, self.aT = c(a), c(a.T.copy())
        self.com_off = float(m_ @ a[:, 0] / m_.sum())  # centre of gravity along the heading from R
        # d alpha_i / dz for z = (X'', Y'', theta'', phi_1'', phi_2'', phi_3''): link i turns
        # with the head and against every joint ahead of it (theta_i = theta - sum_{j <= i} phi_j)
        S = np.zeros((L, 6))
        S[:, 2] = 1.0
        for i in range(1, L):
            S[i, 3:3 + i] = -1.0
        self.S, self.S_joints = c(S), c(S[:, 2:].copy())
        behind = np.tril(np.ones((L, L))).T.copy()  # [o, i]: link i is link o or behind it
        behind[0] = 1.0  # R, the head's centre: every link
        self.behind, self.behind_T, self._behind_np = c(behind), c(behind.T.copy()), behind
        # contact points (walls): the nose, the three joints and the tail tip, each on a link at
        # an offset along it from its centre
        self.pt_link = np.array([0, 1, 2, 3, 3])
        self.pt_off = c([l_[0] / 2, l_[1] / 2, l_[2] / 2, l_[3] / 2, -l_[3] / 2])
        self._behind_pts = {}  # point-force links -> the columns of `behind` they need
        self.bias_cpg = c(model.cpg.bias())
        self.joint_bias = c(np.asarray(model.servo.bias, dtype=np.float64) + np.asarray(e.joint_bias or (0.0, 0.0, 0.0)))
        self.eye3 = c(np.eye(3))
        self.t_session = self._zeros(n)
        self.amplitude = self._zeros(n) + 1.0  # the CPG's amplitude target, a share of R (0: stop swimming)
        self.delay = None  # a command delay per fish [N] (s) in place of the model's effects.delay, or None
        self.reset()

    # --- arrays -----------------------------------------------------------------------------------
    def _const(self, a):
        """A float64 array of this fish's namespace and device."""
        return self.xp.asarray(np.asarray(a, dtype=np.float64), dtype=self.xp.float64, device=self.device)

    def _zeros(self, *shape):
        return self.xp.zeros(shape, dtype=self.xp.float64, device=self.device)

    def _copy(self, a):
        return self.xp.asarray(a, copy=True)

    # --- state ------------------------------------------------------------------------------------
    def reset(self, x=0.0, y=0.0, yaw=0.0, ids=None) -> None:
        """Put fish `ids` (all by default) at rest, straight, centre of gravity at (x, y) (m),
        heading yaw (rad); CPG at rest. The session clock (battery) keeps running."""
        xp, n = self.xp, self.n
        if ids is None:
            ids = xp.arange(n, device=self.device)
            self.q = self._zeros(n, 3)
            self.qd = self._zeros(n, 3)
            self.phi = self._zeros(n, 3)
            self.phid = self._zeros(n, 3)
            self.cpg = cpg.CPGState(*(self._zeros(n, 3) for _ in range(4)))
            self.tau = self._zeros(n)
            self.u_prev = self._zeros(n)
        ids = xp.asarray(ids, device=self.device)
        off = self.com_off
        x, y, yaw = (xp.broadcast_to(xp.asarray(v, dtype=xp.float64, device=self.device), ids.shape) for v in (x, y, yaw))
        self.q[ids] = xp.stack([x - off * xp.cos(yaw), y - off * xp.sin(yaw), yaw], axis=-1)
        for arr in (self.qd, self.phi, self.phid, self.cpg.r, self.cpg.x, self.cpg.phi, self.cpg.phi_dot):
            arr[ids] = 0.0
        self.tau[ids] = 0.0
        self.u_prev[ids] = 0.0

    def snapshot(self) -> tuple:
        """A copy of the whole state (for re-planning a step)."""
        c = self.cpg
        return tuple(self._copy(v) for v in (self.q, self.qd, self.phi, self.phid, c.r, c.x, c.phi, c.phi_dot,
                                             self.tau, self.u_prev, self.t_session, self.amplitude))

    def restore(self, snap: tuple) -> None:
        (self.q, self.qd, self.phi, self.phid, r, x, ph, phd, self.tau, self.u_prev, self.t_session,
         self.amplitude) = (self._copy(v) for v in snap)
        self.cpg = cpg.CPGState(r, x, ph, phd)

    # --- kinematics -------------------------------------------------------------------------------
    def link_angles(self, q, phi):
        """Absolute link angles [N, 4] (rad); link i points from its tail end toward its head end
        along e(theta_i)."""
        xp = self.xp
        cum = xp.concat([self._zeros(q.shape[0], 1), -xp.cumulative_sum(phi, axis=1)], axis=1)
        return q[:, 2:3] + cum

    def centres(self, q, phi):
        """Link centres [N, 4, 2] (m)."""
        xp = self.xp
        th = self.link_angles(q, phi)
        return xp.stack([q[:, 0:1] + xp.cos(th) @ self.aT, q[:, 1:2] + xp.sin(th) @ self.aT], axis=-1)

    def centre_of_mass(self, q=None, phi=None):
        """Centre of gravity [N, 2] (m)."""
        q = self.q if q is None else q
        phi = self.phi if phi is None else phi
        r = self.centres(q, phi)
        return self.xp.sum(r * self.m[None, :, None], axis=1) / self.xp.sum(self.m)

    def points(self, q=None, phi=None):
        """The contact points [N, 5, 2] (m): nose, joints 1-3, tail tip."""
        xp = self.xp
        q = self.q if q is None else q
        phi = self.phi if phi is None else phi
        th = self.link_angles(q, phi)[:, self.pt_link]
        r = self.centres(q, phi)[:, self.pt_link]
        return r + self.pt_off[:, None] * xp.stack([xp.cos(th), xp.sin(th)], axis=-1)

    def pose(self):
        """(x, y, yaw) [N] each: the centre of gravity (m) and the head's heading (rad, unwrapped)."""
        com = self.centre_of_mass()
        return com[:, 0], com[:, 1], self._copy(self.q[:, 2])

    # --- the flow ---------------------------------------------------------------------------------
    def current_at(self, xy):
        """Water velocity [..., 2] (m/s) at points xy [..., 2], or None without a current."""
        c = self.model.effects.current
        if c is None:
            return None
        if c.kind == "uniform":
            return self.xp.broadcast_to(self._const(c.velocity), xy.shape)
        return pump_field(xy, c.speed, c.sense, self.model.effects.tank)

    def current_accel(self, xy):
        """Du_c/Dt = (u_c . grad) u_c [..., 2] (m/s^2) of the steady current at xy (central
        differences, 0.1 mm); zero for a uniform current."""
        c = self.model.effects.current
        if c is None or c.kind == "uniform":
            return None
        eps = 1e-4
        ex, ey = self._const([eps, 0.0]), self._const([0.0, eps])
        u = self.current_at(xy)
        dx = (self.current_at(xy + ex) - self.current_at(xy - ex)) / (2 * eps)
        dy = (self.current_at(xy + ey) - self.current_at(xy - ey)) / (2 * eps)
        return u[..., 0:1] * dx + u[..., 1:2] * dy

    # --- dynamics ---------------------------------------------------------------------------------
    def link_state(self, q, qd, phi, phid):
        """Per link [N, L]: angle th (rad), its cos and sin (tangent e = (c, s) toward the head,
        normal n = (-s, c)), angular rate om (rad/s), centre relative to R (rx, ry, m) and centre
        velocity (vx, vy, m/s): v_i = R' + sum_j a_ij om_j n_j."""
        xp = self.xp
        n = q.shape[0]
        th = self.link_angles(q, phi)
        om = qd[:, 2:3] + xp.concat([self._zeros(n, 1), -xp.cumulative_sum(phid, axis=1)], axis=1)
        c, s = xp.cos(th), xp.sin(th)
        rx, ry = c @ self.aT, s @ self.aT
        vx = qd[:, 0:1] + (-s * om) @ self.aT
        vy = qd[:, 1:2] + (c * om) @ self.aT
        return th, c, s, om, rx, ry, vx, vy

    def wall_force(self):
        """The walls' total contact force on each fish now [N, 2] (N); zero without walls."""
        xp = self.xp
        if self.model.effects.walls is None:
            return self._zeros(self.n, 2)
        th, _, _, om, rx, ry, vx, vy = self.link_state(self.q, self.qd, self.phi, self.phid)
        fx, fy, _, _ = self.contact(self.q, th, rx, ry, vx, vy, om)
        return xp.stack([xp.sum(fx, axis=1), xp.sum(fy, axis=1)], axis=-1)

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
        xp = self.xp
        n = q.shape[0]
        L = self.a.shape[0]
        th, c, s, om, rx, ry, vx, vy = self.link_state(q, qd, phi, phid)
        # d alpha_i / dz = S[i] and d a_i / dz = Ja[:, i] ([N, L, 2, 6]); centripetal b_i
        S = self.S
        Ja = self._zeros(n, L, 2, 6)
        Ja[:, :, 0, 0] = 1.0
        Ja[:, :, 1, 1] = 1.0
        # sum_k a_ik n_k S_k: [N, L, 6] per component
        Ja[:, :, 0, 2:] = (-s[:, None, :] * self.a) @ self.S_joints
        Ja[:, :, 1, 2:] = (c[:, None, :] * self.a) @ self.S_joints
        bx = (-c * om**2) @ self.aT
        by = (-s * om**2) @ self.aT
        centres = xp.stack([q[:, 0:1] + rx, q[:, 1:2] + ry], axis=-1)
        ux, uy = vx, vy  # velocity relative to the water
        flow = self.current_at(centres)
        if flow is not None:
            ux, uy = vx - flow[..., 0], vy - flow[..., 1]
        vt = ux * c + uy * s
        vn = -ux * s + uy * c
        # resistive forces
        Ft = -0.5 * RHO * self.CfA_wet * xp.abs(vt) * vt
        Ft[:, 0] -= 0.5 * RHO * self.CdA_head * xp.abs(vt[:, 0]) * vt[:, 0]
        Fn = -0.5 * RHO * self.C_N * self.A_side * xp.abs(vn) * vn
        Fx = Ft * c - Fn * s
        Fy = Ft * s + Fn * c
        tau = -(1.0 / 64.0) * RHO * self.C_N * self.h * self.l**4 * xp.abs(om) * om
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
        lt = self.l_tail / 2
        tip_rx, tip_ry = rx[:, -1] - lt * c[:, -1], ry[:, -1] - lt * s[:, -1]
        tvx = vx[:, -1] + lt * s[:, -1] * om[:, -1]
        tvy = vy[:, -1] - lt * c[:, -1] * om[:, -1]
        if flow is not None:
            tf = self.current_at(xp.stack([q[:, 0] + tip_rx, q[:, 1] + tip_ry], axis=-1))
            tvx, tvy = tvx - tf[:, 0], tvy - tf[:, 1]
        u_te = tvx * c[:, -1] + tvy * s[:, -1]
        w_te = -tvx * s[:, -1] + tvy * c[:, -1]
        body = self.model.body
        w_sep = body.w_sep + xp.abs(u_te) * math.tan(body.stall_angle)
        if bool(xp.any(w_sep > 0)):
            w_te = w_sep * xp.tanh(w_te / xp.where(w_sep > 0, w_sep, xp.ones_like(w_sep)))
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
            pfx += [cfx[:, i] for i in range(cfx.shape[1])]
            pfy += [cfy[:, i] for i in range(cfy.shape[1])]
            ppx += [cpx[:, i] for i in range(cpx.shape[1])]
            ppy += [cpy[:, i] for i in range(cpy.shape[1])]
            plink += [int(i) for i in self.pt_link]
        pfx, pfy, ppx, ppy = (xp.stack(v, axis=-1) for v in (pfx, pfy, ppx, ppy))
        # per link: E_i = Ec_i z + E0_i, H_i = Hc_i z + H0_i
        Ecx = Mxx[..., None] * Ja[:, :, 0] + Mxy[..., None] * Ja[:, :, 1]  # [N, L, 6]
        Ecy = Mxy[..., None] * Ja[:, :, 0] + Myy[..., None] * Ja[:, :, 1]
        E0x = Mxx * bx + Mxy * by + gx - Fx
        E0y = Mxy * bx + Myy * by + gy - Fy
        Hc = Itot[:, None] * S  # [L, 6]
        H0 = munk - tau
        # the moments about R (row 2) and about joint j, the head end of link j (rows 2 + j), each
        # over the links behind that point (W) and the point forces on them (Wp)
        zero = self._zeros(n, 1)
        ox = xp.concat([zero, rx[:, 1:] + self.l[1:] / 2 * c[:, 1:]], axis=1)  # [N, L]
        oy = xp.concat([zero, ry[:, 1:] + self.l[1:] / 2 * s[:, 1:]], axis=1)
        W = self.behind  # [L, L]: W[o, i] = 1 when link i is behind point o
        key = tuple(plink)
        Wp = self._behind_pts.get(key)
        if Wp is None:
            Wp = self._behind_pts[key] = self._const(self._behind_np[:, list(key)])
        lx = W * (rx[:, None, :] - ox[:, :, None])  # [N, L, L]
        ly = W * (ry[:, None, :] - oy[:, :, None])
        rows = lx @ Ecy - ly @ Ecx + W @ Hc  # [N, L, 6]
        const = xp.sum(lx * E0y[:, None, :] - ly * E0x[:, None, :], axis=-1) + H0 @ self.behind_T
        qx = ppx[:, None, :] - ox[:, :, None]
        qy = ppy[:, None, :] - oy[:, :, None]
        ext = xp.sum(Wp * (qx * pfy[:, None, :] - qy * pfx[:, None, :]), axis=-1)
        M = xp.concat([xp.sum(Ecx, axis=1)[:, None, :], xp.sum(Ecy, axis=1)[:, None, :], rows[:, 0:1], -rows[:, 1:]],
                      axis=1)
        # the servo's moment on link j is counter-clockwise, -T_j (phi_j grows clockwise)
        f = xp.concat([(xp.sum(pfx, axis=1) - xp.sum(E0x, axis=1))[:, None],
                       (xp.sum(pfy, axis=1) - xp.sum(E0y, axis=1))[:, None],
                       ext[:, 0:1] - const[:, 0:1], const[:, 1:] - ext[:, 1:]], axis=1)
        return M, f

    def prescribed(self, q, qd, phi, phid, phidd):
        """The head's accelerations (X'', Y'', theta'') [N, 3] and the joint torques T [N, 3] (N m)
        when the joints move with accelerations phidd [N, 3] whatever it takes (ideal servos)."""
        xp = self.xp
        M, f = self.equations(q, qd, phi, phid)
        qdd = solve3(M[:, :3, :3], f[:, :3] - _matvec(M[:, :3, 3:], phidd, xp))
        z = xp.concat([qdd, phidd], axis=-1)
        return qdd, _matvec(M[:, 3:], z, xp) - f[:, 3:]

    def servo_torque(self, phi, phid, cmd):
        """The torque (N m, along phi) each servo's motor gives at its output: an R/C servo drives
        its DC motor with a voltage proportional to the position error, saturating at the supply
        (full drive beyond 1 / `gain` rad of error), and the motor's torque falls linearly with
        speed, from `stall_torque` at rest to 0 at `no_load_speed` (back EMF):
        T_m = stall_torque (clip(gain (cmd - phi), -1, 1) - phid / no_load_speed)."""
        sv = self.model.servo
        return sv.stall_torque * (self.xp.clip(sv.gain * (cmd - phi), -1.0, 1.0) - phid / sv.no_load_speed)

    def servo_motion(self, q, qd, phi, phid, cmd):
        """z = (X'', Y'', theta'', phi'') [N, 6] under the servos' torques: the joints are not
        prescribed, each moves as its motor's torque (`servo_torque`) less the load and the
        motor's own inertia reflected through the gears (`servo.inertia`) allow:
        T_j(z) = T_m,j - J_r phi_j''."""
        xp = self.xp
        M, f = self.equations(q, qd, phi, phid)
        M[:, 3:, 3:] += self.model.servo.inertia * self.eye3
        f[:, 3:] += self.servo_torque(phi, phid, cmd)
        return xp.linalg.solve(M, f[..., None])[..., 0]

    def wall_gain(self, x, y):
        """Factor on the trailing-edge force near a wall (1 away from walls or without them)."""
        xp = self.xp
        w = self.model.effects.walls
        if w is None or w.thrust_gain == 0:
            return 1.0
        Lx, Ly = self.model.effects.tank
        d = xp.minimum(xp.minimum(x, Lx - x), xp.minimum(y, Ly - y))
        return 1.0 + w.thrust_gain * xp.exp(-xp.clip(d, 0.0, None) / self.model.body.fin_span)

    def contact(self, q, th, rx, ry, vx, vy, om):
        """Wall contact: each contact point closer to a wall than the body's half width is pushed
        back by a spring-damper normal force (no friction); returns the forces (N) and the points
        relative to R (m), each [N, 5] (nose, joints 1-3, tail tip)."""
        xp = self.xp
        w = self.model.effects.walls
        Lx, Ly = self.model.effects.tank
        li = self.pt_link
        c, s = xp.cos(th[:, li]), xp.sin(th[:, li])
        prx = rx[:, li] + self.pt_off * c
        pry = ry[:, li] + self.pt_off * s
        px, py = q[:, 0:1] + prx, q[:, 1:2] + pry
        pvx = vx[:, li] - self.pt_off * s * om[:, li]
        pvy = vy[:, li] + self.pt_off * c * om[:, li]
        r0 = w.half_width
        fx = xp.zeros_like(px)
        fy = xp.zeros_like(py)
        for pen, vel, sign, axis in ((r0 - px, pvx, 1.0, 0), (px - (Lx - r0), pvx, -1.0, 0),
                                     (r0 - py, pvy, 1.0, 1), (py - (Ly - r0), pvy, -1.0, 1)):
            f = xp.where(pen > 0, w.stiffness * pen - w.damping * sign * vel, xp.zeros_like(pen))
            if axis == 0:
                fx = fx + sign * xp.clip(f, 0.0, None)
            else:
                fy = fy + sign * xp.clip(f, 0.0, None)
        return fx, fy, prx, pry

    # --- integration ------------------------------------------------------------------------------
    def x_command(self, tau, u):
        """Eq. 2 with the command delay d: the CPG's offset target X_c (rad) at time tau into the
        step. It sees u(k) from tau = d to d + h/2; before d, the previous step's late tail."""
        xp = self.xp
        h = self.model.cpg.h
        d = self.model.effects.delay if self.delay is None else self.delay
        s = tau - d
        prev = (s + h) < h / 2
        zero = xp.zeros_like(u)
        return xp.where(s >= 0, xp.where(s < h / 2, u, zero), xp.where(prev, self.u_prev, zero))

    def cpg_params(self) -> cpg.CPGParams:
        """The CPG's parameters now: the amplitude target (`amplitude`, 1 = swim, 0 = stop: eq. 1's
        amplitudes then decay smoothly to 0, as the robot's CPG stops) and battery fade scale the
        amplitudes, battery fade the frequency, per fish."""
        xp = self.xp
        p = self.model.cpg
        bat = self.model.effects.battery
        full = bool(xp.all(self.amplitude == 1.0))
        if bat is None and full:
            return p
        scale = self.amplitude[:, None]
        f = p.f
        if bat is not None:
            frac = xp.clip(self.t_session / bat.over_s, 0.0, 1.0)[:, None]
            scale = scale * (1.0 - bat.amplitude_drop * frac)
            f = p.f * (1.0 - bat.frequency_drop * frac)
        return dataclasses.replace(p, R=self._const(p.R) * scale, f=f)

    def substep(self, u) -> None:
        """Advance every fish by dt (s) under its step input u [N] (rad)."""
        xp = self.xp
        dt = self.model.dt
        X_c = self.x_command(self.tau, u)
        self.cpg = cpg.step_rk4(self.cpg, X_c, dt, self.cpg_params(), self.bias_cpg)
        cmd = cpg.joint_angles(self.cpg)
        asym = self.model.servo.asymmetry
        if asym:
            cmd = xp.where(cmd < 0, cmd * (1.0 + asym), cmd)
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

    def _inputs(self, u):
        """u as a float64 array [N] of this fish's namespace (a scalar is every fish's)."""
        xp = self.xp
        u = xp.asarray(u, dtype=xp.float64, device=self.device)
        return xp.asarray(xp.broadcast_to(u, (self.n,)), copy=True)

    def advance(self, u, until: float) -> None:
        """Integrate the current step under u [N] (rad) up to `until` seconds into it."""
        u = self._inputs(u)
        dt = self.model.dt
        while float(self.tau[0]) < until - dt / 2:
            self.substep(u)

    def step(self, u) -> None:
        """One control step h (s) with inputs u [N] (rad), eq. 2; the next step starts after it."""
        u = self._inputs(u)
        self.advance(u, self.model.cpg.h)
        self.end_step(u)

    def end_step(self, u) -> None:
        """Close the current step (taken under u [N], rad): the next one starts at tau = 0."""
        self.tau = self._zeros(self.n)
        self.u_prev = self._inputs(u)
