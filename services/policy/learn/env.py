"""The batched surrogate environment: N fish stepped together as torch tensors (CPU or CUDA).

It runs the very code the services run: `koi.services.sim.effects.advance` (the surrogate's step
with the model's effects block, if any) for the motion and `koi.services.guidance.task.observe` for
s_k, the reward and termination. Only the bookkeeping of many fish (starts, auto-reset, episode
statistics) lives here. An eager env on the CPU (up to NUMPY_MAX_FISH fish) runs that math on
numpy views of its tensors (`NumpyCore`): a numpy call costs a fraction of a torch call at these
sizes; compiled, on a GPU or past that size it runs on torch (`EnvConfig.core`).

Task (NOTES.md, section 3.6): by default a straight line in open water (no walls, 30 m long; 100
steps cover about 14 m), starts on its right with d(0) uniform in (0, R_E) and alpha(0) uniform in
[-pi/4, pi/4], 1 m after the line's start; a run ends off the path (|d| >= R_E) or at k_max = 100
(a time-out). On curves (`curve` = bezier, bezier6, bezier8, bezier10) each reset draws one of a
seeded pool of curves from the curve generator and starts near its start point, offset to the
right by U(0, 0.3) m with heading within +-pi/4 of the tangent; reaching the end also ends a run.

Observation s_k = [t_a, v, d, alpha, beta] (raw units; the policy network scales it). Optional
robustness: Gaussian observation noise (`obs_noise`, standard deviations in the observation's
units, applied to what the policy sees, not to the reward) and per-fish randomised surrogate
tables (`randomize_D`: relative spread of D, `randomize_A`: spread of A in rad, both uniform per
entry; `randomize_bias`: one uniform turn per fish added to every entry of A, rad per step;
`randomize_split`: one uniform turn per fish added to the first half beat's entries (t_a = 0) and
taken from the second's, rad: where in the beat the camera catches the head's yaw; `randomize_speed`
(lo, hi): one factor per fish, uniform, on every entry of D: a fish faster or slower than its
table as a whole, as the physics fish, 1.2 x Table 1's speed, is); and a per-fish
recoil (`randomize_recoil` (lo, hi): drawn uniformly at each reset, the share of the previous
step's turn the fish gives back, `yaw_inertia` with carry = the model's own carry (0 without one)
minus the recoil, held per fish in the effects, so a teacher that plans with `env.effects` knows
each fish's).

Effects (a schema-2 model's `effects`, e.g. `koi mismatch`'s corrected.json) act on every step as
they do in `koi sim` (but on the training line, in open water, the tank's `pump_current` and
`wall_effect` do not); each fish keeps its previous action and turn, and a session clock for the
battery fade that starts each run at a time drawn uniformly over the fade's [0, t1] (s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import array_api_compat.torch as xt
import numpy as np
import torch

from koi.services.guidance import path, task
from koi.services.guidance.bezier import evaluate
from koi.services.guidance.curves import CurveSpec, degree_of, random_curve
from koi.services.guidance.geometry import R_E, is_line
from koi.services.guidance.task import TIME_LIMIT
from koi.services.angles import wrap_angle
from koi.services.arrays import array_namespace
from koi.services.policy.base import M_PREV_DEFAULT
from koi.services.sim.effects import TANK_BOUND, Effects, StepState, advance
from koi.services.sim.surrogate import SurrogateModel

CURVES = ("line", "bezier", "bezier6", "bezier8", "bezier10")
LINE = np.array([[0.0, 0.0], [30.0, 0.0]])
"""The training line: 30 m along +x from the origin (open water: no tank)."""
LINE_START_S = 1.0
"""Where along the line starts are placed, metres."""
POOL_STEPS = 4
"""The pool of draws of a pooled env holds this many steps' worth of resets of every fish."""
POOL_CAP_SHARE = 16
"""A pooled step's graph resets up to 1 in this many of the fish (at least 64); the rest of a
larger batch of ends is reset after it, by the reset's own graph."""
FLOAT_START_MAX = 8
"""Up to this many fish whose runs end at a step, the numpy core starts them one by one on plain
floats (`NumpyCore.restart`). On the 2-core VM (256 fish, float32) a batch took 0.26 ms on the line
and 1.5 ms on curves whatever its size up to 24 (0.66 ms for one fish on curves: the batch's fixed
cost of a few hundred numpy calls), the floats 0.05 + 0.02 ms a fish on the line and 0.06 + 0.16
ms a fish on curves: the two cross at 9-10 fish."""
CORES = ("auto", "torch", "numpy")
NUMPY_MAX_FISH = 16384
"""Up to this many fish an eager env on the CPU runs its step's math on numpy (`EnvConfig.core`). On
the 2-core VM numpy's step took 0.3-0.5 of torch's time up to 4,096 fish, 0.7-0.8 at 8,192 and
16,384; at 65,536 the line's was 1.4 x torch's (torch's two threads), the curves' still 0.8."""


def _scale(u, lo: float, hi: float):
    """Uniform draws u in [0, 1) mapped onto [lo, hi)."""
    return lo + (hi - lo) * u


def speed_problem(speed) -> str | None:
    """Why a per-fish speed factor range (lo, hi) cannot be drawn, or None: 0 < lo <= hi."""
    lo, hi = speed
    if not (lo > 0 and hi > 0):
        return f"LO and HI must be > 0, got {lo} {hi}"
    if lo > hi:
        return f"LO must not exceed HI, got {lo} {hi}"
    return None


def recoil_problem(effects, recoil) -> str | None:
    """Why a per-fish recoil range (lo, hi) cannot be drawn for fish with these effects, or None:
    the range must lie in [0, 1) with lo <= hi, and the model's own yaw_inertia carry less hi must
    stay above -1."""
    lo, hi = recoil
    if not (0.0 <= lo and hi < 1.0):
        return f"LO and HI must lie in [0, 1), got {lo} {hi}"
    if lo > hi:
        return f"LO must not exceed HI, got {lo} {hi}"
    carry = effects.on.get("yaw_inertia", {}).get("carry", 0.0)
    if hi > 0 and carry - hi <= -1.0:
        return f"a recoil of up to {hi} on the model's own yaw_inertia carry {carry} leaves a carry of -1 or less"
    return None


@dataclass
class EnvConfig:
    """Configuration of the batched environment (units in each field's comment)."""

    n_envs: int = 256
    curve: str = "line"  # line | bezier (degrees 6, 8, 10 mixed) | bezier6 | bezier8 | bezier10
    k_max: int = task.K_MAX  # steps per run before a time-out
    d0: tuple[float, float] = (0.0, R_E)  # start offset to the right of the line, m
    alpha0: tuple[float, float] = (-math.pi / 4, math.pi / 4)  # start heading relative to the path, rad
    curve_d0: tuple[float, float] = (0.0, 0.3)  # start offset on curves, m
    n_curves: int = 128  # size of the curve pool
    obs_noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # std of v (m/s), d (m), alpha, beta (rad)
    randomize_D: float = 0.0  # relative half-width of the uniform spread of D per fish
    randomize_A: float = 0.0  # half-width of the uniform spread of A per fish, rad
    randomize_bias: float = 0.0  # half-width of a per-fish turn added to every entry of A, rad per step
    randomize_split: float = 0.0  # half-width of a per-fish turn moved from the second half beat to the first, rad
    randomize_speed: tuple[float, float] = (1.0, 1.0)  # per-fish factor on all of D, uniform in [lo, hi]
    randomize_recoil: tuple[float, float] = (0.0, 0.0)  # per-fish recoil, uniform in [lo, hi] (share of the last turn given back)
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"  # float32 for training speed; float64 reproduces the services bit for bit
    # torch.compile the step with its bookkeeping, and the start of the fish reset at a step (their
    # observation and state rows; one graph for any number): fuses their elementwise work and
    # saves most of the per-step overhead of many small ops; costs a compile at start. On the one
    # training line, without noise or randomised tables, the reset is inside the step's graph too
    # (`FishEnv.pooled`)
    compile: bool = False
    # which library runs the eager step's math (the motion, the observation, the bookkeeping, the
    # start of reset fish): "auto" is numpy on the CPU up to NUMPY_MAX_FISH fish without compile
    # (`NumpyCore`), torch otherwise; "torch" or "numpy" to choose
    core: str = "auto"
    model: SurrogateModel = field(default_factory=SurrogateModel.default)


class FishEnv:
    """N surrogate fish on paths, auto-resetting. `step(m)` returns (obs, reward, done, info)."""

    def __init__(self, cfg: EnvConfig, paths: list | None = None):
        if cfg.curve not in CURVES:
            raise ValueError(f"unknown curve {cfg.curve!r}; choose from {', '.join(CURVES)}")
        if cfg.core not in CORES:
            raise ValueError(f"unknown core {cfg.core!r}; choose from {', '.join(CORES)}")
        self.cfg = cfg
        self.n = cfg.n_envs
        self.device = torch.device(cfg.device)
        self.dtype = getattr(torch, cfg.dtype)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        if paths is None:
            paths = [LINE] if cfg.curve == "line" else self._curve_pool(cfg)
        open_water = cfg.curve == "line" and len(paths) == 1 and np.array_equal(paths[0], LINE)
        self.end_counts = not open_water
        table = path.build(paths)
        self.table = table.to(xt, self.device, self.dtype)
        B0, dB0 = evaluate(table.P, np.zeros(len(paths)), 1)
        self._start_xy = torch.as_tensor(B0, dtype=self.dtype, device=self.device)
        self._start_theta = torch.as_tensor(np.arctan2(dB0[:, 1], dB0[:, 0]), dtype=self.dtype, device=self.device)
        if cfg.curve == "line":
            self._start_xy = self._start_xy + LINE_START_S * torch.stack(
                [torch.cos(self._start_theta), torch.sin(self._start_theta)], dim=-1)
        m = cfg.model
        self.ramp_base = m.ramp_base
        self.h = m.h
        self.D0 = torch.as_tensor(m.D, dtype=self.dtype, device=self.device)
        self.A0 = torch.as_tensor(m.A, dtype=self.dtype, device=self.device)
        problem = speed_problem(cfg.randomize_speed)
        if problem:
            raise ValueError(f"randomize_speed: {problem}")
        self.speed_spread = tuple(cfg.randomize_speed) != (1.0, 1.0)
        self.randomized = self.speed_spread or any(
            v > 0 for v in (cfg.randomize_D, cfg.randomize_A, cfg.randomize_bias, cfg.randomize_split))
        self.D = self.D0.expand(self.n, 7, 2).clone() if self.randomized else self.D0
        self.A = self.A0.expand(self.n, 7, 2).clone() if self.randomized else self.A0
        self.noise = torch.tensor([0.0, *cfg.obs_noise], dtype=self.dtype, device=self.device)
        self.noisy = any(v > 0 for v in cfg.obs_noise)  # asked once: a device sync per step otherwise
        z = lambda dt=self.dtype: torch.zeros(self.n, dtype=dt, device=self.device)  # noqa: E731
        self.x, self.y, self.yaw = z(), z(), z()
        self.x_prev, self.y_prev = z(), z()
        self.k = z(torch.int64)
        self.m_prev = z(torch.int64) - 1
        self.turn_prev = z()
        self.t_session = z()
        # the training line is open water, 30 m long: the tank's pump and walls are not there
        self.effects = m.effects.without(TANK_BOUND) if open_water else m.effects
        problem = recoil_problem(self.effects, cfg.randomize_recoil)
        if problem:
            raise ValueError(f"randomize_recoil: {problem}")
        self.carry = None
        if cfg.randomize_recoil[1] > 0:
            self.carry0 = float(self.effects.on.get("yaw_inertia", {}).get("carry", 0.0))
            self.carry = z() + self.carry0  # drawn per fish at each reset; the effects hold this very tensor
            self.effects = Effects({**self.effects.on, "yaw_inertia": {"carry": self.carry}})
        bat = m.effects.on.get("battery_fade")
        self.session_span = float(bat["t1"]) if bat else 0.0
        self.i_prev = z(torch.int64)
        self.rows = z(torch.int64)
        self.ep_return = z()
        self.obs_raw = torch.zeros(self.n, 5, dtype=self.dtype, device=self.device)
        self.total_steps = 0
        # pooled: the compiled step also resets the fish whose runs ended, in its one graph with
        # static shapes (the host reads back only how many ended), its draws from a pool (below)
        self.pooled = cfg.compile and is_line(table) and table.n_paths == 1 and not (
            self.randomized or self.noisy or self.carry is not None)
        if self.pooled:
            self.cap = min(self.n, max(64, self.n // POOL_CAP_SHARE))  # how many a step's graph can restart
            self._pool_size = POOL_STEPS * 3 * self.n
            self._fill_pool()
        self._advance, self._restart = self._advance_eager, self._restart_eager
        self.np_core = NumpyCore(self, table) if self._runs_on_numpy(cfg) else None
        if self.np_core is not None:
            self._advance, self._restart = self.np_core.advance, self.np_core.restart
        if cfg.compile:
            self._advance = torch.compile(self._advance_and_restart_eager if self.pooled else self._advance_eager,
                                          dynamic=False)
            # the fish reset at a step are a different number each time: one graph for any number
            self._restart = torch.compile(self._restart_eager, dynamic=True)
        self.reset()

    # --- set-up ---------------------------------------------------------------------------------
    NUMPY_CORE = True
    """Whether this env's step can run on numpy (`NumpyCore`): its `_motion` is written against the
    array API."""

    def _runs_on_numpy(self, cfg: EnvConfig) -> bool:
        """Whether the eager step's math runs on numpy (`EnvConfig.core`); raises ValueError for a
        core this env cannot have."""
        if cfg.core == "numpy":
            if not self.NUMPY_CORE:
                raise ValueError(f"core 'numpy': {type(self).__name__} runs on torch")
            if cfg.compile or self.device.type != "cpu":
                raise ValueError("core 'numpy' runs the eager step on the CPU: not with compile or another device")
            return True
        return (cfg.core == "auto" and self.NUMPY_CORE and not cfg.compile and self.device.type == "cpu"
                and self.n <= NUMPY_MAX_FISH)

    @staticmethod
    def _curve_pool(cfg: EnvConfig) -> list[np.ndarray]:
        rng = np.random.default_rng([cfg.seed, 7])
        spec = CurveSpec()
        pool = []
        for i in range(cfg.n_curves):
            degree = (6, 8, 10)[i % 3] if cfg.curve == "bezier" else degree_of(cfg.curve, i)
            pool.append(random_curve(rng, degree, spec))
        return pool

    def _rand(self, n: int):
        """The generator's next n draws, uniform in [0, 1) [n] (through the pool, if pooled)."""
        if not self.pooled:
            return torch.rand(n, generator=self.gen, device=self.device, dtype=self.dtype)
        self._keep_pool(n)
        at = int(self._ptr)
        self._ptr = self._ptr + n
        return self._pool[at:at + n]

    def _uniform(self, n: int, lo: float, hi: float):
        return _scale(self._rand(n), lo, hi)

    def seed(self, seed: int):
        """Re-seed the env's generator (its next draws are those of a generator seeded so)."""
        self.gen.manual_seed(int(seed))
        if self.pooled:
            self._fill_pool()

    # --- the pool of draws (pooled: the compiled line's step resets fish in its own graph) -------
    # The step's graph cannot call the generator, so it reads the generator's next draws from a
    # pool drawn ahead: the fish reset at a step take, in order of index, the draws eager `reset`
    # makes (their offsets, then headings, then session clocks: three blocks of as many draws as
    # there are fish), and the step moves the pool's read position by that much. On the CPU's
    # generator n draws and then m more are the first n + m of one draw, so the numbers are
    # the eager env's; on CUDA's they are a different sample of the same distribution.
    def _fill_pool(self):
        self._pool = torch.rand(self._pool_size, generator=self.gen, device=self.device, dtype=self.dtype)
        self._ptr = torch.zeros((), dtype=torch.int64, device=self.device)

    def _keep_pool(self, need: int):
        """Keep at least `need` undrawn values in the pool: the unread tail moves to the front and
        the generator's next draws fill the rest (one host read of the position)."""
        at = int(self._ptr)
        if self._pool_size - at >= need:
            return
        fresh = torch.rand(at, generator=self.gen, device=self.device, dtype=self.dtype)
        self._pool = torch.cat([self._pool[at:], fresh])
        self._ptr = torch.zeros_like(self._ptr)

    # --- reset ----------------------------------------------------------------------------------
    def reset(self, ids=None, starts=None, rows=None):
        """Start new runs for fish `ids` (default: all) and return the observations of all fish.

        starts: optional [len(ids), 3] tensor of (x, y, yaw) to start from (else drawn as the module
        docstring says); rows: optional path index of each (else drawn from the pool)."""
        if ids is None:
            ids = torch.arange(self.n, device=self.device)
        ids = torch.as_tensor(ids, dtype=torch.int64, device=self.device)
        n = int(ids.shape[0])
        if n == 0:
            return self.observations()
        n_paths = self.table.n_paths
        if rows is None:
            rows = torch.randint(0, n_paths, (n,), generator=self.gen, device=self.device) if n_paths > 1 \
                else torch.zeros(n, dtype=torch.int64, device=self.device)
        rows = torch.as_tensor(rows, dtype=torch.int64, device=self.device)
        if starts is None:
            u_off = self._rand(n)
            x, y, yaw = (self.np_core or self)._start_pose(rows, u_off, self._rand(n))
        else:
            starts = torch.as_tensor(starts, dtype=self.dtype, device=self.device)
            x, y, yaw = (starts[:, j].contiguous() for j in range(3))
        t_session = self._uniform(n, 0.0, self.session_span)
        if self.randomized:
            cfg = self.cfg
            self.D[ids] = self.D0 * (1.0 + cfg.randomize_D * (2 * torch.rand(n, 7, 2, generator=self.gen, device=self.device, dtype=self.dtype) - 1))
            self.A[ids] = self.A0 + cfg.randomize_A * (2 * torch.rand(n, 7, 2, generator=self.gen, device=self.device, dtype=self.dtype) - 1)
            if self.speed_spread:  # one speed factor per fish on all of its D
                self.D[ids] = self.D[ids] * self._uniform(n, *cfg.randomize_speed)[:, None, None]
            if cfg.randomize_bias > 0:  # one bias per fish on every action: a fish that drifts to one side
                bias = cfg.randomize_bias * (2 * torch.rand(n, 1, 1, generator=self.gen, device=self.device, dtype=self.dtype) - 1)
                self.A[ids] = self.A[ids] + bias
            if cfg.randomize_split > 0:  # the beat's turn split differently between its halves (t_a 0 and 1)
                split = cfg.randomize_split * (2 * torch.rand(n, 1, generator=self.gen, device=self.device, dtype=self.dtype) - 1)
                self.A[ids] = self.A[ids] + torch.stack([split, -split], dim=-1)
        if self.carry is not None:  # in place: self.effects holds this tensor
            self.carry[ids] = self.carry0 - self._uniform(n, *self.cfg.randomize_recoil)
        self._start(ids, rows, x, y, yaw, t_session)
        return self.observations()

    def _start_pose(self, rows, u_off, u_alpha):
        """The start poses (x, y, yaw) (m, rad) on paths rows [n] from uniform draws in [0, 1) [n]:
        offset to the right of the path's start by U(d0) (curve_d0 on curves), heading the tangent's
        plus U(alpha0)."""
        lo, hi = self.cfg.d0 if self.cfg.curve == "line" else self.cfg.curve_d0
        off = _scale(u_off, lo, hi)
        theta = self._start_theta[rows]
        xp = array_namespace(theta)
        x = self._start_xy[rows, 0] + off * xp.sin(theta)
        y = self._start_xy[rows, 1] - off * xp.cos(theta)
        return x, y, wrap_angle(theta + _scale(u_alpha, *self.cfg.alpha0))

    def _start(self, ids, rows, x, y, yaw, t_session):
        """`_restart` of fish ids on the env's state tensors (compiled: one graph for any number)."""
        args = (ids, rows, x, y, yaw, t_session)
        if self.cfg.compile:
            for a in args:
                torch._dynamo.decorators.mark_unbacked(a, 0)  # no 0/1 specialisation: one graph for any number, 1 included
        self._restart(*args, self.x, self.y, self.yaw, self.x_prev, self.y_prev, self.k, self.m_prev, self.turn_prev,
                      self.t_session, self.ep_return, self.i_prev, self.rows, self.obs_raw)

    def observations(self):
        """What the policy sees: s_k [N, 5], with observation noise if configured."""
        if self.noisy:
            return self.obs_raw + self.noise * torch.randn(self.obs_raw.shape, generator=self.gen, device=self.device, dtype=self.dtype)
        return self.obs_raw

    def last_actions(self):
        """What a policy with `last_action` is given beside s_k: each fish's previous action index
        as a float [N, 1], M_PREV_DEFAULT (the straight action) before its first step."""
        return torch.where(self.m_prev < 0, M_PREV_DEFAULT, self.m_prev).to(torch.float32)[:, None]

    def ends_ahead(self):
        """What a policy with `see_end` is given beside s_k: each fish's s_left [N, 1] float32, the
        arc length from its projection P to its path's end (m; `task.end_ahead`), inf on open water."""
        return task.end_ahead(self.table, self.i_prev, self.rows, self.end_counts).to(torch.float32)[:, None]

    # --- step -----------------------------------------------------------------------------------
    def _motion(self, x0, y0, yaw0, k0, m, D, A, m_prev, turn_prev, t_session):
        """Where every fish's step under action m [N] takes it: (x, y, yaw, the step's turn); here
        the surrogate's step with the model's effects."""
        return advance(x0, y0, yaw0, m, StepState(k0, m_prev, turn_prev, t_session), D, A, self.ramp_base, self.h,
                       self.effects)

    def _advance_eager(self, x0, y0, yaw0, k0, i_prev, rows, m, D, A, m_prev, turn_prev, t_session, ep_return):
        """One step of every fish, pure: the motion (`_motion`), the task's observation, and the
        episode bookkeeping `step` reports (in one function, so that a compiled step fuses it too).
        Returns (x, y, yaw, k, i, obs, reward, code, turn, ep_return, info): info holds step's
        entries but the two masks, which `step` takes from code (an inductor CPU kernel that stores
        a bool output is far slower); info["final_obs"] is a copy (the reset overwrites obs)."""
        x, y, yaw, turn = self._motion(x0, y0, yaw0, k0, m, D, A, m_prev, turn_prev, t_session)
        yaw = wrap_angle(yaw)
        k = k0 + 1
        o = task.observe(self.table, x, y, yaw, k, x0, y0, i_prev, self.h, self.cfg.k_max, self.end_counts,
                         first=False, rows=rows)
        vec, reward, code = o.vector(), o.reward, o.done
        ep_return = ep_return + reward
        ended = code != 0
        xp = array_namespace(x)
        info = {
            "reason": code,
            "episode_reward": xp.where(ended, ep_return / xp.astype(k, ep_return.dtype), xp.full_like(reward, math.nan)),
            "episode_length": xp.where(ended, k, xp.zeros_like(k)),
            "final_obs": vec.copy() if isinstance(vec, np.ndarray) else vec.clone(),
            "final_pose": xp.stack([x, y, yaw], axis=-1),
        }
        return x, y, yaw, k, o.proj.i, vec, reward, code, turn, ep_return, info

    def _start_state(self, rows, x, y, yaw, t_session):
        """The state of fish starting runs on paths rows [n] at poses (x, y, yaw) [n] (m, rad) with
        session clocks t_session [n] (s), their start observation included: (x, y, yaw, x_prev,
        y_prev, k, m_prev, turn_prev, t_session, ep_return, i_prev, rows, obs), the order of
        `_restart_eager`'s state tensors. One fish as plain numbers (rows an int) gives plain
        numbers, its obs a list of 5."""
        xp = array_namespace(x)
        k = xp.zeros_like(rows)  # pose 0; also the i_prev that `first` makes observe ignore
        o = task.observe(self.table, x, y, yaw, k, x, y, k, self.h, self.cfg.k_max, self.end_counts,
                         first=True, rows=rows)  # every one searches its whole path; a bool: no graph break
        zero = xp.zeros_like(x)
        return x, y, yaw, x, y, k, k - 1, zero, t_session, zero, o.proj.i, rows, o.vector()

    def _restart_eager(self, ids, rows, x, y, yaw, t_session, X, Y, YAW, X_PREV, Y_PREV, K, M_PREV, TURN_PREV,
                       T_SESSION, EP_RETURN, I_PREV, ROWS, OBS):
        """Start new runs of fish ids [n] (`_start_state`): writes their rows of the state tensors
        (the capitals, given as arguments so that a compiled graph takes them as inputs and writes
        them in place). Shaped by how many fish; draws nothing."""
        state = (X, Y, YAW, X_PREV, Y_PREV, K, M_PREV, TURN_PREV, T_SESSION, EP_RETURN, I_PREV, ROWS, OBS)
        for S, v in zip(state, self._start_state(rows, x, y, yaw, t_session)):
            S[ids] = v

    def _advance_and_restart_eager(self, x0, y0, yaw0, k0, i_prev, rows, m, D, A, m_prev, turn_prev, t_session,
                                   ep_return, pool, ptr):
        """A pooled env's step, pure: `_advance_eager`, then the start (`_start_state`) of the first
        `cap` fish whose run ended (by index), their starts and clocks from the pool's draws at read
        position ptr (a 0-d tensor), as eager `reset` draws them. Returns the new state (x, y, yaw,
        x_prev, y_prev, k, m_prev, turn_prev, t_session, ep_return, i_prev, rows, obs), then
        (reward, code, the number of ends, the new read position, info). Static shapes: `cap` start
        slots; the unused ones repeat the first (the same fish, the same values), or with no end
        at all write fish 0's own state back."""
        x, y, yaw, k, i, vec, reward, code, turn, ep_return, info = self._advance_eager(
            x0, y0, yaw0, k0, i_prev, rows, m, D, A, m_prev, turn_prev, t_session, ep_return)
        cap = self.cap
        done = code != 0
        n_done = done.sum()
        slots = torch.arange(cap, dtype=ptr.dtype, device=ptr.device)
        slots = torch.where(slots < n_done, slots, 0)
        ids = torch.clamp(torch.nonzero_static(done, size=cap, fill_value=-1)[slots, 0], min=0)  # ascending
        rows_at = rows[ids]
        start = self._start_state(rows_at, *self._pooled_start(rows_at, pool, ptr, n_done, slots))
        ran = (x, y, yaw, x0, y0, k, m, turn, t_session + self.h, ep_return, i, rows, vec)
        any_end = n_done > 0
        state = [a.index_put((ids,), torch.where(any_end, b, a[ids])) for b, a in zip(start, ran)]
        return (*state, reward, code, n_done, ptr + 3 * n_done, info)

    def _step_pooled(self, m):
        """`step`'s state update on a pooled env: one graph; the ends past its `cap` (a burst of
        time-outs) are reset after it with the draws that follow."""
        self._keep_pool(3 * self.n)
        ptr = self._ptr
        (self.x, self.y, self.yaw, self.x_prev, self.y_prev, self.k, self.m_prev, self.turn_prev, self.t_session,
         self.ep_return, self.i_prev, self.rows, self.obs_raw, reward, code, n_done, self._ptr, info) = self._advance(
            self.x, self.y, self.yaw, self.k, self.i_prev, self.rows, m, self.D, self.A, self.m_prev, self.turn_prev,
            self.t_session, self.ep_return, self._pool, ptr)
        n_done = int(n_done)
        if n_done > self.cap:
            ids = torch.nonzero(code != 0)[self.cap:, 0]
            ranks = torch.arange(self.cap, n_done, device=self.device)
            rows_at = self.rows[ids]
            self._start(ids, rows_at, *self._pooled_start(rows_at, self._pool, ptr, n_done, ranks))
        return reward, code, info

    def _pooled_start(self, rows, pool, ptr, n_done, ranks):
        """The start poses and session clocks (x, y, yaw, t_session) of the ends of ranks [n] (their
        order by fish index among the n_done ends of a step) on paths rows [n], from the pool's draws
        at read position ptr: the reset's three blocks of n_done draws (offsets, headings, clocks)."""
        last = pool.shape[0] - 1

        def draws(block):  # the ranks' draws in the block-th block
            return pool[torch.clamp(ptr + block * n_done + ranks, max=last)]

        x, y, yaw = self._start_pose(rows, draws(0), draws(1))
        return x, y, yaw, _scale(draws(2), 0.0, self.session_span)

    def step(self, m):
        """Apply action indices m [N] (0..6). Returns (obs [N, 5], reward [N], done [N] bool, info)
        where info has `time_out` [N] bool (time-limit ends), `reason` [N] (termination codes),
        `episode_reward` [N] (mean reward of each run that ended here, NaN elsewhere) and
        `episode_length` [N], and `final_obs` [N, 5] and `final_pose` [N, 3] (x, y, yaw): the
observation and pose this step reached, before any reset. Fish whose run ended are reset; obs is
then their new obs 0."""
        m = m.to(device=self.device, dtype=torch.int64)
        if self.pooled:
            reward, code, info = self._step_pooled(m)
            done = code != 0
            self.total_steps += self.n
            return self.obs_raw, reward, done, {"time_out": code == TIME_LIMIT, **info}
        x, y, yaw, k, i, vec, reward, code, turn, ep_return, info = self._advance(
            self.x, self.y, self.yaw, self.k, self.i_prev, self.rows, m, self.D, self.A, self.m_prev, self.turn_prev,
            self.t_session, self.ep_return)
        self.m_prev, self.turn_prev, self.t_session = m.clone(), turn, self.t_session + self.h
        self.x_prev, self.y_prev = self.x, self.y
        self.x, self.y, self.yaw, self.k = x, y, yaw, k
        self.i_prev = i
        self.obs_raw = vec  # the reset overwrites rows of it in place; info["final_obs"] is a copy
        self.ep_return = ep_return
        done = code != 0
        info = {"time_out": code == TIME_LIMIT, **info}
        self.total_steps += self.n
        ids = torch.nonzero(done)[:, 0]
        if int(ids.shape[0]):
            self.reset(ids)
        return self.observations(), reward, done, info


class NumpyCore:
    """An eager CPU env's step on numpy: FishEnv's own pure functions (`_motion`, `_advance_eager`,
    `_start_state`, `_restart_eager`, the same source lines as on torch) called on numpy views of the
    env's tensors (which share their memory), with the path table and the effects as numpy arrays;
    their results come back as tensors over the same memory. At training batch sizes a numpy call
    costs a fraction of a torch call (an observation of 256 fish: 0.2 against 0.7 ms on the 2-core
    VM), and the step is several hundred such calls. The numbers are torch's up to the last bits of
    the elementary functions (sin, atan2: numpy's and torch's own implementations). A few fish whose
    runs end at a step start on plain floats (`restart`, FLOAT_START_MAX): the same `_start_state`
    on one fish's numbers, in float64 (a float32 env's start rounds once, when it is stored)."""

    _motion = FishEnv._motion
    _advance_eager = FishEnv._advance_eager
    _start_state = FishEnv._start_state
    _restart_eager = FishEnv._restart_eager

    def __init__(self, env: FishEnv, table: path.PathTable):
        """`table`: the env's path table before its move to torch."""
        self.cfg, self.h, self.ramp_base, self.end_counts = env.cfg, env.h, env.ramp_base, env.end_counts
        self.table = table.to(np, dtype=np.dtype(env.cfg.dtype))
        self._start_xy, self._start_theta = env._start_xy.numpy(), env._start_theta.numpy()
        self.effects = env.effects
        if env.carry is not None:  # the per-fish carry the env's reset writes, seen through a view
            self.effects = Effects({**env.effects.on, "yaw_inertia": {"carry": env.carry.numpy()}})

    def advance(self, *state):
        """`FishEnv._advance_eager` on numpy; its results as tensors."""
        *out, info = self._advance_eager(*(a.numpy() for a in state))
        return (*(torch.from_numpy(a) for a in out), {key: torch.from_numpy(v) for key, v in info.items()})

    def restart(self, *args):
        """`FishEnv._restart_eager` on numpy: writes the fish's rows of the env's state tensors. Up to
        FLOAT_START_MAX fish start one by one on plain floats instead (`_start_state` given one fish's
        numbers: guidance's one-fish path), as a batch of a few costs about what a batch of many does."""
        ids, rows, x, y, yaw, t_session, *state = (a.numpy() for a in args)
        if ids.shape[0] <= FLOAT_START_MAX:
            try:
                starts = [self._start_state(*fish) for fish in zip(*(a.tolist() for a in (rows, x, y, yaw, t_session)))]
            except (ArithmeticError, ValueError):
                starts = None  # a float overflow or domain error (a start far out): the batch gives inf / nan instead
            if starts is not None:
                for fish, start in zip(ids.tolist(), starts):
                    for S, v in zip(state, start):
                        S[fish] = v
                return
        self._restart_eager(ids, rows, x, y, yaw, t_session, *state)

    def _start_pose(self, rows, u_off, u_alpha):
        """`FishEnv._start_pose` on numpy; the poses as tensors."""
        return tuple(torch.from_numpy(a) for a in FishEnv._start_pose(self, rows.numpy(), u_off.numpy(), u_alpha.numpy()))


class PhysicsFishEnv(FishEnv):
    """The batched environment on the physics fish (`koi.services.sim.physics`, on torch): the same
    tasks, observation and reward, the motion from the physics fish under u = X^m of the table
    (which otherwise plays no part), its centre of gravity and heading seen at each step's end.
    Camera-like noise on what the policy sees is the config's `obs_noise`. Float64 (the physics
    fish's precision); no torch.compile."""

    NUMPY_CORE = False  # the physics fish's motion is torch's

    def __init__(self, cfg: EnvConfig, fish_model=None, paths: list | None = None):
        import dataclasses

        import array_api_compat.torch as xt

        from koi.services.sim.physics import PhysicsFish

        if cfg.compile:
            raise ValueError("the physics fish's environment is not compiled")
        if cfg.randomize_recoil[1] > 0:
            raise ValueError("randomize_recoil is the surrogate's: the physics fish's recoil comes from its body")
        self.fish = PhysicsFish(cfg.n_envs, fish_model, xp=xt, device=cfg.device)
        self.X = torch.as_tensor(cfg.model.X, dtype=torch.float64, device=cfg.device)
        super().__init__(dataclasses.replace(cfg, dtype="float64"), paths)

    def oracle(self, cfg):
        """The oracle planner (`koi.services.policy.oracle`) of these fish with MPC config cfg (kept)."""
        from koi.services.policy.oracle import OraclePlanner

        if getattr(self, "_oracle", None) is None or self._oracle.cfg != cfg:
            self._oracle = OraclePlanner(self.fish, cfg)
        return self._oracle

    def reset(self, ids=None, starts=None, rows=None):
        obs = super().reset(ids, starts, rows)
        ids = torch.arange(self.n, device=self.device) if ids is None else ids
        if int(ids.shape[0]):
            self.fish.reset(self.x[ids], self.y[ids], self.yaw[ids], ids)
        return obs

    def _motion(self, x0, y0, yaw0, k0, m, D, A, m_prev, turn_prev, t_session):
        oracle = getattr(self, "_oracle", None)
        if oracle is None or not oracle.step_planned(m):  # the oracle teacher may have swum this step already
            self.fish.step(self.X[m])
        x, y, yaw = self.fish.pose()
        return x, y, yaw, wrap_angle(yaw - yaw0)
