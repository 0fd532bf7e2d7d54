"""Benchmark of the batched surrogate environment: env-steps per second on CPU.

FishEnv at N = 1, 64, 4096, 65536 fish, on the training line and on Bezier curves (a pool of 128,
degrees 6/8/10): eager with its step's math on numpy (the default on the CPU up to NUMPY_MAX_FISH
fish) and on torch (as on a GPU; the default past that), and with --compile the compiled step;
beside the reference rate of the bare surrogate step on numpy (one core; and one fish on floats,
as the sim runs it), and against gymnasium's SyncVectorEnv over the single-fish
koi/PathFollowing-v0 (capped step count) in the same run. Actions are uniform random indices (many
runs end and reset, as early in training). Each figure is the median of 3 timed repeats after a
warm-up.

    python bench/env_bench.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from koi.services.policy.learn.env import NUMPY_MAX_FISH, EnvConfig, FishEnv  # noqa: E402
from koi.services.policy.learn.gym_env import ENV_ID  # noqa: E402
from koi.services.sim.effects import StepState, advance  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


def time_fish_env(n: int, curve: str, dtype: str, budget: int, repeats: int = 3, compile: bool = False,
                  core: str = "auto") -> float:
    env = FishEnv(EnvConfig(n_envs=n, curve=curve, dtype=dtype, seed=1, compile=compile, core=core))
    gen = torch.Generator().manual_seed(0)
    steps = max(10, budget // n)
    actions = [torch.randint(0, 7, (n,), generator=gen) for _ in range(16)]
    for i in range(5):
        env.step(actions[i % 16])
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(steps):
            env.step(actions[i % 16])
        rates.append(steps * n / (time.perf_counter() - t))
    return statistics.median(rates)


def time_numpy_step(n: int, budget: int, repeats: int = 3) -> float:
    """The reference: the bare surrogate step (`effects.advance`, no observation) of n fish on numpy
    (one core: numpy's elementwise work is single-threaded), or of one fish on plain floats as the
    sim service runs it (n = 1). Fish-steps per second, median of `repeats`."""
    model = SurrogateModel.default()
    rng = np.random.default_rng(0)
    steps = max(10, budget // n)
    if n == 1:
        st = StepState(0, -1, 0.0, 0.0)
        state = (0.0, 0.0, 0.0)
        def one(i):
            nonlocal state, st
            x, y, yaw, turn = advance(*state, i % 7, st, model.D, model.A, model.ramp_base, model.h, model.effects)
            state, st = (x, y, yaw), StepState(st.k + 1, i % 7, turn, st.t_session + model.h)
    else:
        x, y, yaw = (rng.uniform(0, 1, n) for _ in range(3))
        ms = [rng.integers(0, 7, n) for _ in range(16)]
        st = StepState(np.zeros(n, dtype=np.int64), np.full(n, -1), np.zeros(n), np.zeros(n))
        def one(i):
            advance(x, y, yaw, ms[i % 16], st, model.D, model.A, model.ramp_base, model.h, model.effects)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(steps):
            one(i)
        rates.append(steps * n / (time.perf_counter() - t))
    return statistics.median(rates)


def time_sync_vector(n: int, steps: int, repeats: int = 3) -> float:
    venv = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID) for _ in range(n)])
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(steps):
            venv.step(rng.integers(0, 7, n))
        rates.append(steps * n / (time.perf_counter() - t))
    venv.close()
    return statistics.median(rates)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller budgets (for a smoke run)")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--compile", action="store_true", help="also time the torch.compile'd step")
    a = ap.parse_args()
    budget = 200_000 if a.quick else 4_000_000
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, dtype {a.dtype}")
    print(f"{'env':<28} {'N':>6} {'steps/s':>12}")
    for curve in ("line", "bezier"):
        for n in (1, 64, 4096, 65536):
            b = budget // (20 if curve == "bezier" else 1)
            if n == 1:
                b = min(b, 3000 if curve == "line" else 600)
            for core in ("numpy", "torch") if n <= NUMPY_MAX_FISH else ("torch",):
                rate = time_fish_env(n, curve, a.dtype, b, core=core)
                print(f"{f'FishEnv {curve} ({core})':<28} {n:>6} {rate:>12.4g}", flush=True)
    if a.compile:
        for curve, n in (("line", 256), ("line", 4096), ("line", 65536), ("bezier", 4096), ("bezier", 65536)):
            rate = time_fish_env(n, curve, a.dtype, budget // (20 if curve == "bezier" else 1), compile=True)
            print(f"{'FishEnv ' + curve + ' compiled':<28} {n:>6} {rate:>12.4g}", flush=True)
    for n in (1, 65536):
        rate = time_numpy_step(n, budget // (20 if n == 1 else 1))
        print(f"{'surrogate step (reference)' if n > 1 else 'surrogate step, floats':<28} {n:>6} {rate:>12.4g}", flush=True)
    for n in (1, 64):
        steps = 1000 if n == 1 else 60
        if a.quick:
            steps //= 5
        rate = time_sync_vector(n, steps)
        print(f"{'SyncVectorEnv(gym) line':<28} {n:>6} {rate:>12.4g}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
