"""Coverage-guided fuzzing of every decoder of outside input (atheris, libFuzzer's engine).

Each target of tests/fuzz/targets.py (every message type's decoder, the MCAP reader, the surrogate
table, fish-model and path files) runs in its own process for --runs inputs (default 1,000,000),
starting from the valid seeds and mutating them under coverage guidance, with libFuzzer's hang
(-timeout) and memory (-rss_limit_mb) limits. A target may raise only its decoder's documented
error; anything else, a hang or a memory blow-up is a finding and fails the run. Prints one row per
target: inputs, seconds, inputs per second, peak RSS, result.

    pip install -e '.[bench]'        # atheris
    python bench/fuzz_bench.py [--runs N] [--targets a,b] [--timeout S] [--rss-mb MB] [--plain]

--plain runs a seeded random-and-mutation fuzzer in this process instead of atheris (no coverage
guidance, no instrumentation, so several times faster; the same targets and seeds, and the same
mutations as the test suite's hypothesis strategy: bit flips, cuts, inserts, special bytes).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(name: str, runs: int, timeout: int, rss_mb: int, seed: int) -> None:
    """Run one target under atheris in this process (atheris exits the process at the end)."""
    sys.path.insert(0, str(ROOT))
    import atheris

    with atheris.instrument_imports(include=["koi", "msgpack", "mcap"]):
        from tests.fuzz.targets import TARGETS, seeds
    corpus = Path(tempfile.mkdtemp(prefix=f"koi-corpus-{name}-"))
    for i, data in enumerate(seeds()[name]):
        (corpus / f"seed{i}").write_bytes(data)
    target = TARGETS[name]
    atheris.Setup([sys.argv[0], f"-runs={runs}", f"-timeout={timeout}", f"-rss_limit_mb={rss_mb}", f"-seed={seed}",
                   "-max_len=4096", "-print_final_stats=1", str(corpus)], target)
    atheris.Fuzz()


def mutate(rng, pool: list[bytes]) -> bytes:
    """A random input, or a valid seed with 1-6 mutations."""
    if not pool or rng.random() < 0.2:
        return rng.randbytes(rng.randrange(0, 256))
    data = bytearray(rng.choice(pool))
    for _ in range(rng.randrange(1, 7)):
        op, i = rng.randrange(4), rng.randrange(max(1, len(data)))
        if op == 0 and data:
            data[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            del data[i:i + rng.randrange(1, 17)]
        elif op == 2:
            data[i:i] = rng.randbytes(rng.randrange(1, 17))
        elif data:
            data[i] = rng.choice([0x00, 0xFF, 0x7F, 0x80, 0xC0, 0xC1, 0xCB, 0xDC, 0xDE, 0x5B, 0x7B])
    return bytes(data)


def plain(names, runs: int, timeout: float, seed: int) -> int:
    """The in-process fuzzer of --plain; prints a row per target, returns the number of findings."""
    import random

    from tests.fuzz.targets import TARGETS, seeds

    pools = seeds()
    findings = 0
    print(f"{'target':<16} {'inputs':>9} {'s':>8} {'inputs/s':>9} {'peak RSS MB':>11}  result (plain)")
    for name in names:
        rng, target = random.Random(seed), TARGETS[name]
        t0, slowest, result = time.perf_counter(), 0.0, "ok"
        for i in range(runs):
            data = mutate(rng, pools[name])
            t = time.perf_counter()
            try:
                target(data)
            except Exception as exc:  # a target lets only its documented error through: this is a finding
                result = f"FINDING at input {i}: {type(exc).__name__}: {exc} (input {data[:64].hex()})"
                break
            slowest = max(slowest, time.perf_counter() - t)
            if slowest > timeout:
                result = f"FINDING: input {i} took {slowest:.1f} s"
                break
        wall = time.perf_counter() - t0
        findings += result != "ok"
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{name:<16} {i + 1:>9} {wall:>8.1f} {(i + 1) / wall:>9.0f} {rss:>11.0f}  {result}; slowest input "
              f"{slowest * 1e3:.1f} ms", flush=True)
    return findings


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1_000_000, help="inputs per target (default 1,000,000)")
    ap.add_argument("--targets", help="comma-separated target names (default: all)")
    ap.add_argument("--timeout", type=int, default=10, help="seconds one input may take (default 10)")
    ap.add_argument("--rss-mb", type=int, default=2048, help="memory limit of a target process, MB (default 2048)")
    ap.add_argument("--seed", type=int, default=1, help="libFuzzer seed (default 1)")
    ap.add_argument("--plain", action="store_true", help="a seeded mutation fuzzer in this process, not atheris")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(a.child, a.runs, a.timeout, a.rss_mb, a.seed)
        return 0
    sys.path.insert(0, str(ROOT))
    from tests.fuzz.targets import TARGETS

    names = a.targets.split(",") if a.targets else sorted(TARGETS)
    if a.plain:
        return 1 if plain(names, a.runs, a.timeout, a.seed) else 0
    print(f"{'target':<16} {'inputs':>9} {'s':>8} {'inputs/s':>9} {'peak RSS MB':>11}  result")
    failed = 0
    for name in names:
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, __file__, "--child", name, "--runs", str(a.runs), "--timeout", str(a.timeout),
                            "--rss-mb", str(a.rss_mb), "--seed", str(a.seed)], capture_output=True, text=True,
                           env=dict(os.environ, PYTHONHASHSEED="0"))
        wall = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        done = [line for line in p.stderr.splitlines() if line.startswith("stat::number_of_executed_units")]
        n = int(done[-1].split(":")[-1]) if done else 0
        ok = p.returncode == 0 and n >= a.runs
        failed += not ok
        result = "ok" if ok else f"FINDING (exit {p.returncode}): " + " | ".join(
            line for line in p.stderr.splitlines()[-12:] if line.strip())[-600:]
        print(f"{name:<16} {n:>9} {wall:>8.1f} {n / wall if wall else 0:>9.0f} {rss:>11.0f}  {result}", flush=True)
    print(f"machine: {os.cpu_count()} cores, Python {sys.version.split()[0]}; peak RSS is the largest child so far")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
