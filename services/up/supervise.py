"""koi up's supervisor: a child that dies after the lab came up is started again.

Each child runs with a stable instance name (`--instance up-<name>`), so its liveliness token is
the same key after a restart; the restarted process sees KOI_RESTARTS and shows it as its info's
`state.restarts`. A service in the loop (everything but the recorder) that dies ends the run in
progress: the fish stops by the sim's or the radio's failsafe when actions stop (or, in lockstep,
simply waits), and once the restarted service's new token is up the task setter starts a new run
with a reset. The recorder is restarted without touching the run (it writes a new numbered file).

Every event goes to `events` (and DIR/supervision.json): `died`, `restarted`, `alive` (the new
token), `resumed` (the first action of the new run), with Unix times. A child that dies before
the lab is up (a bad flag, a missing file) is not restarted: that is a configuration error. One
that dies more than `MAX_RESTARTS` times within `WINDOW_S` fails the run.
"""

from __future__ import annotations

import time

from koi.services.up import procs
from koi.services.up.procs import Child, UpError

MAX_RESTARTS = 5
WINDOW_S = 60.0
NOT_IN_LOOP = ("record",)


def instance_of(name: str) -> str:
    """The stable instance name of the child `name` (its liveliness token's last chunk)."""
    return f"up-{name}"


class Restarted(Exception):
    """Services of the loop were restarted: the run in progress is over."""

    def __init__(self, children: list[Child]):
        super().__init__(", ".join(c.name for c in children))
        self.children = children


class Supervisor:
    def __init__(self, children: list[Child], watch, service_of: dict[str, str] | None = None):
        self.children = children
        self.watch = watch
        self.service_of = service_of or {}  # child name -> its liveliness token's service (default: the name)
        self.events: list[dict] = []
        self._deaths: dict[str, list[float]] = {}
        self._restarted_at: dict[str, float] = {}

    def event(self, kind: str, child: Child | str, t: float | None = None, **more) -> None:
        self.events.append({"t": time.time() if t is None else t, "event": kind,
                            "child": child if isinstance(child, str) else child.name, **more})

    def poll(self) -> None:
        """Restart the children that died; raise Restarted if one of them is in the loop. Called only
        once the lab is up (before, koi up's wait_alive fails on a dead child)."""
        dead = [c for c in self.children if not c.alive()]
        if not dead:
            return
        now = time.time()
        for c in dead:
            recent = [t for t in self._deaths.get(c.name, []) if now - t < WINDOW_S] + [now]
            self._deaths[c.name] = recent
            if len(recent) > MAX_RESTARTS:
                raise UpError(f"{c.name} died {len(recent)} times within {WINDOW_S:.0f} s (status {c.proc.returncode}):\n"
                              f"{c.log_tail()}")
            self.event("died", c, now, status=c.proc.returncode)
            procs.restart(c)
            self._restarted_at[c.name] = time.time()
            self.event("restarted", c, restarts=c.restarts)
        loop = [c for c in dead if c.name not in NOT_IN_LOOP]
        if loop:
            raise Restarted(loop)

    def wait_back(self, children: list[Child], timeout: float = 20.0) -> None:
        """Wait for the restarted children's new tokens (restarting any that die meanwhile)."""
        pending = list(children)
        deadline = time.monotonic() + timeout
        while pending:
            c = pending[0]
            service = self.service_of.get(c.name, c.name)
            try:
                t = self.watch.wait_token(service, instance_of(c.name), self._restarted_at.get(c.name, 0.0),
                                          max(0.1, deadline - time.monotonic()), self.poll)
            except Restarted as again:
                pending += [x for x in again.children if x not in pending]
                continue
            if t is None:
                raise UpError(f"{c.name} did not come back within {timeout:.0f} s of its restart:\n{c.log_tail()}")
            self.event("alive", c, t)
            pending.pop(0)

    def note_run(self, run: int, action_times: dict) -> None:
        """After a run that followed a restart: its first action (receive time) is when the loop resumed."""
        ended = [e for e in self.events if e["event"] == "run_ended"]
        resumed = [e for e in self.events if e["event"] == "resumed"]
        if action_times and len(resumed) < len(ended) and ended[-1]["run"] < run:
            self.event("resumed", "loop", min(action_times.values()), run=run)

    def restarts(self) -> dict[str, int]:
        return {c.name: c.restarts for c in self.children if c.restarts}
