"""The sim's fish engines behind one interface (`SurrogateFish` and `PhysicsSingleFish`), and the
flags that choose one (shared by `koi sim`, `koi experiment` and `koi eval`; `koi up` checks
its --fish-model here).

Both engines have `reset(run, x, y, yaw)`, `step(m)`, `pose_along(m, tau)` (the pose a fraction tau of
the current step under action m), and the state `x, y` (m), `yaw` (rad, wrapped), `k`, `run`, `t`
(s). The sim service, the in-process loop and `koi eval` use them.
"""

from __future__ import annotations

import argparse

import numpy as np

from koi.services.sim.camera import PHYSICS_DEFAULT, CameraSpec
from koi.services.sim.fish import SurrogateFish
from koi.services.sim.fishmodel import FishModel, FishModelError
from koi.services.sim.physics import PhysicsFish
from koi.services.angles import wrap_angle
from koi.services.sim.surrogate import SurrogateModel

ENGINES = ("surrogate", "physics")


class PhysicsSingleFish:
    """One physics fish stepped by actions m (the surrogate table's inputs X^m, rad).

    `pose_along(m, tau)` integrates from the step's start state, so a late action re-plans the
    step from its start (as the surrogate engine does); calls with the same m and growing tau
    continue from where the last stopped."""

    def __init__(self, model: FishModel, X):
        self.model = model
        self.X = np.asarray(X, dtype=np.float64)
        self.fish = PhysicsFish(1, model)
        self.h = model.cpg.h
        self.k, self.run = 0, -1
        self._start = self.fish.snapshot()
        self._m: int | None = None
        self._set_pose()

    def _set_pose(self) -> None:
        x, y, yaw = self.fish.pose()
        self.x, self.y, self.yaw = float(x[0]), float(y[0]), float(wrap_angle(yaw[0]))

    @property
    def t(self) -> float:
        return self.k * self.h

    def joints(self) -> list[float]:
        """The joint angles phi_1..3 now (rad), as the last pose was taken."""
        return self.fish.phi[0].tolist()

    def reset(self, run: int, x: float, y: float, yaw: float) -> None:
        self.run, self.k = run, 0
        self.fish.reset(x, y, yaw)
        self.fish.amplitude[:] = 1.0
        self._start, self._m = self.fish.snapshot(), None
        self._set_pose()

    @property
    def t_session(self) -> float:
        """The session clock the battery fade reads, s. It runs while the fish swims; the sim
        service and the session generator set it at each reset (as for the surrogate fish), so
        the time between runs counts too."""
        return float(self.fish.t_session[0])

    @t_session.setter
    def t_session(self, t: float) -> None:
        self.fish.t_session[:] = t
        self._start, self._m = self.fish.snapshot(), None

    def stop(self) -> None:
        """The CPG's amplitudes go to 0 from now on (the fish coasts to rest); a reset swims again."""
        self.fish.amplitude[:] = 0.0
        self._start, self._m = self.fish.snapshot(), None

    def pose_along(self, m: int, tau: float) -> tuple[float, float, float]:
        target = tau * self.h
        if self._m != m or self.fish.tau[0] > target + 1e-9:
            self.fish.restore(self._start)
            self._m = m
        self.fish.advance(np.array([self.X[m]]), target)
        x, y, yaw = self.fish.pose()
        return float(x[0]), float(y[0]), float(wrap_angle(yaw[0]))

    def step(self, m: int) -> None:
        self.pose_along(m, 1.0)
        self.fish.end_step(np.array([self.X[m]]))
        self._start, self._m = self.fish.snapshot(), None
        self.k += 1
        self._set_pose()


class RadioPhysicsFish:
    """One physics fish driven by the commands its firmware applies (`koi radio emulate`'s
    `applied`: u in rad and a mode), as they come, in real time: from each swim command's arrival
    X_c = u for h/2, then 0 until the next (eq. 2 timed by the radio, not by a step clock); mode 1
    takes the CPG's amplitude targets to 0 (the fish coasts), mode 2 swims with u = 0. `t` is the
    time since the reset (s); the fish starts stopped until a swim command comes."""

    def __init__(self, model: FishModel):
        self.model = model
        self.fish = PhysicsFish(1, model)
        self.fish.amplitude[:] = 0.0
        self.u = 0.0
        self.t = 0.0
        self.run, self.k = -1, 0
        self._set_pose()

    def _set_pose(self) -> None:
        x, y, yaw = self.fish.pose()
        self.x, self.y, self.yaw = float(x[0]), float(y[0]), float(wrap_angle(yaw[0]))

    def joints(self) -> list[float]:
        """The joint angles phi_1..3 now (rad)."""
        return self.fish.phi[0].tolist()

    def reset(self, run: int, x: float, y: float, yaw: float) -> None:
        amplitude = self.fish.amplitude.copy()
        self.fish.reset(x, y, yaw)
        self.fish.amplitude[:] = amplitude
        self.run, self.k, self.t = run, 0, 0.0
        self._set_pose()

    def command(self, u: float, mode: int) -> None:
        """A command applied now: its offset stroke starts here."""
        self.fish.end_step(np.array([self.u]))
        self.u = float(u) if mode == 0 else 0.0
        self.fish.amplitude[:] = 0.0 if mode == 1 else 1.0

    def advance_to(self, t: float) -> None:
        """Integrate to `t` seconds after the reset."""
        dt = t - self.t
        if dt > 0:
            self.fish.advance(np.array([self.u]), float(self.fish.tau[0]) + dt)
            self.t = t
            self._set_pose()


def make_fish(engine: str, table: SurrogateModel, fish_model: FishModel | None = None):
    """A fish of `engine`: the surrogate with `table`, or the physics fish (`fish_model`, the
    shipped default if None) driven by `table`'s inputs X^m."""
    if engine == "surrogate":
        return SurrogateFish(table)
    if engine == "physics":
        return PhysicsSingleFish(fish_model or FishModel.default(), table.X)
    raise ValueError(f"unknown engine {engine!r} (known: {', '.join(ENGINES)})")


def add_engine_flags(ap: argparse.ArgumentParser, camera: bool = True) -> None:
    """--engine, --model, --fish-model, and with `camera` the camera model's flags."""
    ap.add_argument("--engine", choices=ENGINES, default="surrogate",
                    help="surrogate (a table) or physics (the physics fish; default surrogate)")
    ap.add_argument("--model", metavar="FILE", help="surrogate table (surrogate.json format; default, or empty: Table 1); "
                    "with --engine physics its inputs X^m drive the fish")
    ap.add_argument("--fish-model", metavar="FILE",
                    help="physics fish model (default, or empty: the shipped physics_fish.json)")
    if camera:
        d = PHYSICS_DEFAULT
        ap.add_argument("--camera-pos-noise", type=float, default=d.pos_sigma, metavar="M",
                        help=f"physics engine: camera position noise, m (default {d.pos_sigma})")
        ap.add_argument("--camera-yaw-noise", type=float, default=d.yaw_sigma, metavar="RAD",
                        help=f"physics engine: camera heading noise, rad (default {d.yaw_sigma})")
        ap.add_argument("--camera-latency", type=float, default=d.latency, metavar="S",
                        help=f"physics engine: camera latency in real-time mode, s (default {d.latency})")
        ap.add_argument("--camera-drop", type=float, default=d.drop, metavar="P",
                        help=f"physics engine: share of 25 Hz frames lost in real-time mode (default {d.drop})")
        ap.add_argument("--camera-seed", type=int, default=0, help="seed of the camera's noise (default 0)")
        ap.add_argument("--camera", choices=("model", "off"), default="model",
                        help="physics engine: model (the camera model's poses, source camera-sim; default) or off (the "
                             "truth, source sim)")
        ap.add_argument("--camera-off", action="store_const", dest="camera", const="off", help="the same as --camera off")


def fish_model_for(engine: str, path: str | None) -> FishModel | None:
    """The physics engine's fish model (`path`, or the shipped one); None for the surrogate engine.
    Raises FishModelError naming the problem (also for --fish-model without --engine physics)."""
    if engine != "physics":
        if path:
            raise FishModelError("--fish-model needs --engine physics")
        return None
    return FishModel.load(path) if path else FishModel.default()


def load_engine(args) -> tuple[SurrogateModel, FishModel | None]:
    """The table and the fish model the flags of `add_engine_flags` ask for; raises ModelError or
    FishModelError naming the problem."""
    table = SurrogateModel.load(args.model) if args.model else SurrogateModel.default()
    return table, fish_model_for(args.engine, args.fish_model)


def camera_spec(args) -> CameraSpec | None:
    """The camera the flags of `add_engine_flags(camera=True)` ask for: None on the surrogate engine
    or with --camera-off. Raises FishModelError for values out of range."""
    if args.engine != "physics" or args.camera == "off":
        return None
    spec = CameraSpec(args.camera_pos_noise, args.camera_yaw_noise, args.camera_latency, args.camera_drop)
    problems = spec.check()
    if problems:
        raise FishModelError("; ".join(problems))
    return spec
