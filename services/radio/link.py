"""A serial link in software between two ends, with fault injection: two pseudo-terminals whose
masters this module relays into each other, each slave reachable through a stable symlink (a
gateway opens one as its --port, the emulator the other). Faults: byte loss and bit flips (a
probability per byte), a delay, and a disconnect (bytes dropped both ways) that can be ended
again. Used by the tests and the radio benchmark; the services see a real tty."""

from __future__ import annotations

import os
import random
import select
import threading
import time
import tty
from pathlib import Path


class Link:
    def __init__(self, folder: str | Path, names=("gateway", "fish"), seed: int = 0):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.loss = 0.0  # probability that a byte is lost
        self.flip = 0.0  # probability that a byte has one bit flipped
        self.delay = 0.0  # seconds every chunk is held
        self.connected = True
        self.rng = random.Random(seed)
        self.moved = [0, 0]
        self._ends: list[tuple[int, int] | None] = []
        self.paths = []
        self._lock = threading.Lock()
        for name in names:
            self.paths.append(str(self.folder / name))
            self._ends.append(self._plug(self.paths[-1]))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True, name="radio-link")
        self._thread.start()

    @staticmethod
    def _plug(path: str) -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(slave)
        p = Path(path)
        if p.is_symlink() or p.exists():
            p.unlink()
        p.symlink_to(os.ttyname(slave))
        return master, slave

    def unplug(self, i: int) -> None:
        """End i's device goes away (as a USB adapter pulled out): its pty is closed, its link removed."""
        with self._lock:
            end, self._ends[i] = self._ends[i], None
        if end is not None:
            for fd in end:
                try:
                    os.close(fd)
                except OSError:
                    pass
        try:
            os.unlink(self.paths[i])
        except OSError:
            pass

    def replug(self, i: int) -> None:
        """End i's device is back: a new pty behind the same stable link."""
        end = self._plug(self.paths[i])
        with self._lock:
            self._ends[i] = end

    def _mangle(self, data: bytes) -> bytes:
        if not (self.loss or self.flip):
            return data
        out = bytearray()
        for b in data:
            if self.loss and self.rng.random() < self.loss:
                continue
            if self.flip and self.rng.random() < self.flip:
                b ^= 1 << self.rng.randrange(8)
            out.append(b)
        return bytes(out)

    def _relay(self) -> None:
        pending: list[tuple[float, int, bytes]] = []
        while not self._stop.is_set():
            with self._lock:
                masters = [e[0] if e is not None else None for e in self._ends]
            live = [m for m in masters if m is not None]
            timeout = 0.01 if pending else 0.05
            try:
                r, _, _ = select.select(live, [], [], timeout)
            except (OSError, ValueError):  # an end was unplugged meanwhile
                continue
            now = time.monotonic()
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                i = masters.index(fd)
                if not self.connected or not data:
                    continue
                pending.append((now + self.delay, 1 - i, self._mangle(data)))
            keep = []
            for due, j, data in pending:
                if due <= now:
                    if masters[j] is not None:
                        try:
                            os.write(masters[j], data)
                            self.moved[j] += len(data)
                        except OSError:
                            pass
                else:
                    keep.append((due, j, data))
            pending = keep

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for end in self._ends:
            for fd in end or ():
                try:
                    os.close(fd)
                except OSError:
                    pass
        for p in self.paths:
            try:
                os.unlink(p)
            except OSError:
                pass
