"""The fault table: SIGKILL each service of the lab in a box mid-run, over many trials.

Runs one `koi up --box` (every part its own process, 1280x720, real time, recorded) with many
line episodes and, every few seconds, SIGKILLs one of its processes (by its stable instance name
`up-<service>`), cycling through tracker, guidance, policy, radio, sim, recorder, router and the
firmware emulator. koi up's supervisor restarts the process; a service of the loop ends the run
in progress (the radio's failsafe stops the fish when actions stop) and the next run starts with
a reset. From koi up's supervision.json and the recordings, per fault:
- loop downtime: the kill to the first action of the new run (for the recorder, which is not in
  the loop: the kill to its new file's first message);
- messages lost: gaps in `seq` per key in the recordings (the files in order, so what a killed
  recorder missed shows as a gap at its successor's first messages), within the fault's window;
  a restarted publisher's seq starts again, and what it would have published while it was down
  is not a gap: the loop's loss there is the run it ended, not messages.
Prints the table (median and max downtime, trials, messages lost) and the machine.

    python bench/fault_bench.py [--trials 10] [--every 9]
    python bench/fault_bench.py --analyse DIR     # the table again from a run's outputs

The kill times are written to DIR/kills.json as they happen; without that file (a run cut short)
the supervisor's `died` events stand in for them (they come up to 0.2 s after the kill, its
poll period, so the downtimes are then that much shorter than the truth).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.record.mcapfile import Recording, stamp_and_seq  # noqa: E402

TARGETS = ["tracker-synthetic", "guidance", "policy", "radio-box", "sim-truth", "record", "router", "emulator"]
LABEL = {"tracker-synthetic": "tracker", "radio-box": "radio", "sim-truth": "sim", "record": "recorder"}


def pid_of(name: str) -> int | None:
    out = subprocess.run(["pgrep", "-f", "--", f"--instance up-{name}"], capture_output=True, text=True).stdout.split()
    return int(out[0]) if out else None


def losses(files: list[Path]) -> list[tuple[float, int]]:
    """(log time of the message after a gap, messages missing) for every seq gap per key."""
    out, last = [], {}
    for f in files:
        for m in Recording(f).messages():
            _, seq = stamp_and_seq(m.payload)
            if seq is None:
                continue
            prev = last.get(m.topic)
            if prev is not None and seq > prev + 1:
                out.append((m.log_time, seq - prev - 1))
            last[m.topic] = seq
    return out


def run_trials(out: Path, trials: int, every: float) -> None:
    n_kills = trials * len(TARGETS)
    episodes = int(n_kills * every / 10) + 4
    up = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "up", "--box", "--episodes", str(episodes), "--curve",
                           "line", "--out", str(out), "--no-plots", "--no-compare", "--timeout", "30"],
                          stdout=open(out / "up.txt", "w"), stderr=subprocess.STDOUT, text=True)
    kills = []
    try:
        time.sleep(12.0)  # the lab comes up and the first episode runs
        for i in range(n_kills):
            if up.poll() is not None:
                break
            name = TARGETS[i % len(TARGETS)]
            pid = pid_of(name)
            if pid is None:
                print(f"no process for {name}", flush=True)
                continue
            t = time.time()
            os.kill(pid, signal.SIGKILL)
            kills.append((name, t))
            (out / "kills.json").write_text(json.dumps(kills))
            time.sleep(every + np.random.default_rng(i).uniform(-1.0, 1.0))
        time.sleep(12.0)  # the last fault's new run
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)  # koi up stops its children and writes supervision.json
            up.wait(60)


def analyse(out: Path, every: float) -> None:
    sup = json.loads((out / "supervision.json").read_text())
    events = sup["events"]
    if (out / "kills.json").exists():
        kills, source = [tuple(k) for k in json.loads((out / "kills.json").read_text())], "the kill times"
    else:
        kills, source = [(e["child"], e["t"]) for e in events if e["event"] == "died"], "the supervisor's died events"
    files = sorted((out / "recordings").glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    gaps = losses(files)
    starts = []  # each file's first message (log time), read once
    for f in files:
        try:
            r = Recording(f).time_range()
        except Exception:
            continue
        if r:
            starts.append(r[0])
    rows: dict[str, list] = {}
    for j, (name, t) in enumerate(kills):
        t_next = kills[j + 1][1] if j + 1 < len(kills) else float("inf")
        if name == "record":
            back = min((t0 for t0 in starts if t < t0 < t_next), default=None)
        else:
            back = next((e["t"] for e in events if e["event"] == "resumed" and t < e["t"] < t_next), None)
        lost = sum(n for lt, n in gaps if t <= lt < min(t_next, t + every))
        rows.setdefault(name, []).append((None if back is None else back - t, lost))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"koi up --box (1280x720, real time), {len(kills)} SIGKILLs timed from {source}; restarts {sup['restarts']}")
    print("| fault (SIGKILL) | trials | loop downtime median / max (s) | not resumed before the next fault | "
          "messages lost (total; median per fault) |")
    print("| --- | --- | --- | --- | --- |")
    for name in TARGETS:
        r = rows.get(name, [])
        d = [x for x, _ in r if x is not None]
        lost = [n for _, n in r]
        med = f"{np.median(d):.2f} / {max(d):.2f}" if d else "-"
        print(f"| {LABEL.get(name, name)} | {len(r)} | {med} | {len(r) - len(d)} | {sum(lost)}; "
              f"{np.median(lost) if lost else 0:.0f} |")
    print(f"(recorder: downtime = the kill to its new file's first message; outputs in {out})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10, help="kills per service")
    ap.add_argument("--every", type=float, default=9.0, help="seconds between kills")
    ap.add_argument("--out", default=None)
    ap.add_argument("--analyse", metavar="DIR", help="only print the table of an earlier run's outputs")
    a = ap.parse_args()
    if a.analyse:
        analyse(Path(a.analyse), a.every)
        return 0
    out = Path(a.out or tempfile.mkdtemp(prefix="koi-faults-"))
    out.mkdir(parents=True, exist_ok=True)
    run_trials(out, a.trials, a.every)
    analyse(out, a.every)
    return 0


if __name__ == "__main__":
    sys.exit(main())
