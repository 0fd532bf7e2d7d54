"""`koi replay FILE`: publish a recording back onto Zenoh, with its original timing.

`--rate R` plays at R times the recorded speed; `--fast` as fast as the receivers take it (the
publishers are reliable with congestion control BLOCK, so nothing is lost; each key keeps its
order, but a receiver may interleave messages of different keys otherwise than recorded, so
replays that must keep causality across keys, such as a path before the poses on it, use
`--rate`); `--loop` starts again at the end (its memory stays bounded); `--start`/`--end` (seconds
from the recording's first message) cut it; `--keys` (key expressions) picks channels and
`--exclude` drops channels; `--prefix NEW` replaces the recorded prefix in every key. Space pauses
and resumes and `s` publishes one message while paused (in a terminal; SIGUSR1 and SIGUSR2 do the
same without one); `--start-paused` starts paused. The exact recorded bytes are published, so a
replay is indistinguishable from the original session on the bus. The conventions follow
rosbag2's player where they fit (rate, loop, start offset, topic filters, start paused, play next).
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

import zenoh

from koi.services.record.mcapfile import Recording, open_recording, topic_filter
from koi.services.runtime import add_zenoh_flags, open_session
from koi.services.runtime.bus import declare_publisher, wait_matched
from koi.services.helpfmt import HelpFormatter


class Pause:
    """Pause, resume and single steps of a replay.

    In a terminal: space toggles pause, `s` (or `.`) publishes the next message while paused.
    Without one (scripts, tests): SIGUSR1 toggles pause, SIGUSR2 steps. The state is plain
    attributes, never a lock: signal handlers may run while the replay loop is inside one."""

    def __init__(self, start_paused: bool = False, keys: bool = True, signals: bool = True):
        self.paused = start_paused
        self.steps = 0  # single steps asked for and not yet taken
        self.stop = threading.Event()
        self._thread = None
        if start_paused:
            print("paused (space or SIGUSR1 resumes, s or SIGUSR2 steps one message)", file=sys.stderr)
        if keys and sys.stdin.isatty():
            self._thread = threading.Thread(target=self._keys, daemon=True)
            self._thread.start()
        if signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda *_: self.toggle())
            signal.signal(signal.SIGUSR2, lambda *_: self.step())

    def toggle(self) -> None:
        self.paused = not self.paused
        print("paused (space to resume)" if self.paused else "resumed", file=sys.stderr)

    def step(self) -> None:
        if self.paused:
            self.steps += 1

    def take_step(self) -> bool:
        if self.steps > 0:
            self.steps -= 1
            return True
        return False

    def _keys(self) -> None:
        import termios
        import tty

        fd = sys.stdin.fileno()
        old = termios.tcgetattr(fd)
        try:
            tty.setcbreak(fd)
            while not self.stop.is_set():
                r, _, _ = select.select([fd], [], [], 0.2)
                if not r:
                    continue
                key = os.read(fd, 1)
                if key == b" ":
                    self.toggle()
                elif key in (b"s", b"."):
                    self.step()
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, old)


def rename(topic: str, old: str, new: str | None) -> str:
    if new is None or not topic.startswith(old + "/"):
        return topic
    return new + topic[len(old):]


LATENESS_KEPT = 100_000
"""The replay keeps the lateness of its last this many messages (a --loop runs for ever)."""


def replay(session: zenoh.Session, rec: Recording, rate: float = 1.0, fast: bool = False, loop: bool = False,
           start: float | None = None, end: float | None = None, keys=None, prefix: str | None = None,
           pause: Pause | None = None, stop: threading.Event | None = None, settle: float = 0.5,
           exclude=None) -> dict:
    """Publish the recording; returns {"messages", "wall_s", "lateness": [s per message, the last
    LATENESS_KEPT], "first_due": time.perf_counter() at which the first message was due}. `keys`
    picks channels (key expressions), `exclude` drops channels.

    Every publisher is declared first, and the replay waits until each has a matching subscriber,
    at most `settle` seconds (a publisher declared at its first put can miss the subscribers for a
    moment). After a pause or a single step, the timing starts again from the next message."""
    rng = rec.time_range()
    if rng is None:
        return {"messages": 0, "wall_s": 0.0, "lateness": [], "first_due": None}
    t_first = rng[0]
    a = None if start is None else t_first + start
    b = None if end is None else t_first + end
    old_prefix = rec.prefix
    dropped = topic_filter(exclude) if exclude else (lambda _t: False)
    topics = sorted(ch.topic for ch in rec.channels.values() if not dropped(ch.topic))
    if keys:
        picked = topic_filter(keys)
        topics = [t for t in topics if picked(t)]
    pubs: dict[str, zenoh.Publisher] = {}
    for topic in topics:
        key = rename(topic, old_prefix, prefix)
        pubs[key] = declare_publisher(session, key)
    wait_matched(pubs.values(), settle)
    n, lateness = 0, deque(maxlen=LATENESS_KEPT)
    t_begin = time.perf_counter()
    first_due = None
    while topics:
        t0_wall, t0_log = None, None
        for m in rec.messages(start=a, end=b, topics=topics):
            if stop is not None and stop.is_set():
                return {"messages": n, "wall_s": time.perf_counter() - t_begin, "lateness": list(lateness),
                        "first_due": first_due}
            if t0_wall is None:
                t0_wall, t0_log = time.perf_counter(), m.log_time
                first_due = t0_wall if first_due is None else first_due
            if pause is not None and pause.paused:
                stepped = False
                while pause.paused and not (stepped := pause.take_step()):
                    if stop is not None and stop.is_set():
                        break
                    time.sleep(0.02)
                t0_wall, t0_log = time.perf_counter(), m.log_time  # timing starts again here
                if stepped:
                    print(f"step: {m.topic} at {m.log_time - t_first:.3f} s", file=sys.stderr)
            if not fast:
                due = t0_wall + (m.log_time - t0_log) / rate
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                lateness.append(time.perf_counter() - due)
            pubs[rename(m.topic, old_prefix, prefix)].put(m.payload)
            n += 1
        if not loop:
            break
    for p in pubs.values():
        p.undeclare()
    return {"messages": n, "wall_s": time.perf_counter() - t_begin, "lateness": list(lateness), "first_due": first_due}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", metavar="FILE", help="recording (.mcap)")
    ap.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    ap.add_argument("--loop", action="store_true", help="start again at the end")
    ap.add_argument("--start", type=float, help="seconds from the first message to start at")
    ap.add_argument("--end", type=float, help="seconds from the first message to end at")
    ap.add_argument("--keys", metavar="PATTERN", action="append",
                    help="key expression of the channels to replay (repeatable: any of them; default: all)")
    ap.add_argument("--exclude", metavar="PATTERN", action="append",
                    help="key expression of channels not to replay (repeatable; applied before --keys)")
    ap.add_argument("--start-paused", action="store_true",
                    help="start paused: space (or SIGUSR1) starts, s (or SIGUSR2) publishes one message at a time")
    ap.add_argument("--fast", action="store_true", help="as fast as the receivers take it")
    ap.add_argument("--wait", type=float, default=0.5,
                    help="seconds between declaring the publishers and the first message (default 0.5)")
    add_zenoh_flags(ap, fish=False)
    # the shared --prefix flag here means: publish under this prefix instead of the recorded one
    ap.set_defaults(prefix=None)
    for action in ap._actions:
        if action.dest == "prefix":
            action.metavar = "NEW"
            action.help = "publish under this prefix instead of the recorded one (default: the recorded prefix)"
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    if a.rate <= 0:
        ap.error("--rate must be positive")
    rec = open_recording(a.file, "replay")
    session = open_session(a)
    pause = Pause(start_paused=a.start_paused)
    try:
        out = replay(session, rec, a.rate, a.fast, a.loop, a.start, a.end, a.keys, a.prefix, pause, settle=a.wait,
                     exclude=a.exclude)
        time.sleep(0.2)
    except KeyboardInterrupt:
        out = None
    finally:
        pause.stop.set()
        session.close()
    if out is not None:
        print(f"replayed {out['messages']} messages from {Path(a.file).name} in {out['wall_s']:.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
