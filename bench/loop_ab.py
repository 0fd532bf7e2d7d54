"""A/B of the lockstep loop's code: two labs up side by side, their episodes alternating.

`bench/loop_bench.py` runs one lab and then the bare relay; on this VM the loop's rate moves by
10-20 % between runs a minute apart, more than most changes to the services are worth. Here each
--variant is a checkout of Koi (a folder holding `services/` and `proto/`, e.g. a `git worktree`
of an older commit; `.` is this one). The `koi up --sim` processes of every variant are started at
once on their own routers, and the episodes (`--curve`, seeded) go to the labs in turn, episode i
to every lab before episode i+1 (the order flipped at every episode), so both see the same spells
of the machine. Each --block episodes make one rate per lab; the script prints the labs' block
rates, their medians, and each lab's ratio to the first one's per block (median, and how many
blocks it was faster in). The driving client is this checkout's `Driver` for every lab.

    python bench/loop_ab.py --variant old=/tmp/old --variant new=. [--episodes 200] [--block 10]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from koi.services.guidance.curves import episode_curve  # noqa: E402
from koi.services.up import procs  # noqa: E402
from loop_bench import start_sim_lab  # noqa: E402

WARM_EPISODES = 3
"""Episodes each lab runs before the measured ones (not counted)."""


def variant(text: str) -> tuple[str, Path]:
    name, sep, where = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--variant {text!r}: expected NAME=CHECKOUT")
    root = Path(where).resolve()
    if not (root / "services").is_dir() or not (root / "proto").is_dir():
        raise argparse.ArgumentTypeError(f"--variant {text!r}: {root} holds no services/ and proto/ (a Koi checkout)")
    return name, root


def import_root(root: Path, scratch: Path) -> dict[str, str]:
    """The environment under which `python -m koi...` imports the checkout at `root`: a folder
    `koi` linking its services/ and proto/, first on PYTHONPATH."""
    if root == Path(__file__).resolve().parents[1]:
        return {}
    pkg = scratch / "koi"
    pkg.mkdir(parents=True)
    for part in ("services", "proto"):
        (pkg / part).symlink_to(root / part)
    return {"PYTHONPATH": os.pathsep.join([str(scratch)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}


def start(name: str, env: dict, children: list, out: Path):
    """Start one lab (koi up --sim's processes with `env` set) on a free port; (session, driver)."""
    saved = dict(os.environ)
    os.environ.update(env)
    try:
        return start_sim_lab(out / name, children, ["--port", str(procs.free_port())])
    finally:
        os.environ.clear()
        os.environ.update(saved)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", type=variant, action="append", required=True,
                    help="NAME=CHECKOUT (two or more; the first is the one the others are compared with)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--block", type=int, default=10, help="episodes per rate")
    ap.add_argument("--curve", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if len(a.variant) < 2 or len({n for n, _ in a.variant}) != len(a.variant):
        ap.error("give two or more --variant NAME=CHECKOUT with different names")
    if a.episodes < a.block or a.block < 1:
        ap.error("--episodes must be at least --block, and --block at least 1")
    out = Path(tempfile.mkdtemp(prefix="koi-loop-ab-"))
    plan = [episode_curve(a.curve, a.seed, i) for i in range(max(a.episodes, WARM_EPISODES))]
    children: list = []
    labs: dict[str, tuple] = {}
    blocks: dict[str, list[float]] = {}
    try:
        for name, root in a.variant:
            labs[name] = start(name, import_root(root, out / f"import-{name}"), children, out)
            blocks[name] = []
        for _, driver in labs.values():
            for i in range(WARM_EPISODES):
                P, st = plan[i]
                driver.send_path(f"warm{i}", P)
                driver.run_episode(10_000 + i, st, 15.0)
        acc = {n: [0, 0.0] for n in labs}
        for i in range(a.episodes):
            order = list(labs) if i % 2 == 0 else list(labs)[::-1]
            for name in order:
                driver = labs[name][1]
                P, st = plan[i]
                driver.send_path(f"ab{i}", P)
                t0 = time.perf_counter()
                log = driver.run_episode(i, st, 15.0)
                acc[name][1] += time.perf_counter() - t0
                acc[name][0] += log.done.k
            if (i + 1) % a.block == 0:
                for name in labs:
                    blocks[name].append(acc[name][0] / acc[name][1])
                    acc[name] = [0, 0.0]
        for s, driver in labs.values():
            driver.close()
            s.close()
    finally:
        procs.stop_all(children)
    med = statistics.median
    names = list(labs)
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"episodes: {a.episodes} ({a.curve}, seed {a.seed}) on each lab, alternating; blocks of {a.block}")
    for name, root in a.variant:
        print(f"{name} ({root}): {med(blocks[name]):.0f} steps/s median "
              f"(blocks: {', '.join(f'{r:.0f}' for r in blocks[name])}; episode time only)")
    for name in names[1:]:
        r = [b / a_ for a_, b in zip(blocks[names[0]], blocks[name])]
        print(f"{name} / {names[0]}: {med(r):.3f} (median of the blocks' ratios, {min(r):.3f}-{max(r):.3f}); "
              f"faster in {sum(x > 1 for x in r)} of {len(r)} blocks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
