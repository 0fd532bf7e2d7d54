"""How Koi puts messages on Zenoh and waits for the other side, in one place.

Every Koi publisher is RELIABLE, congestion control BLOCK, express, with the encoding
`application/msgpack` (proto/README.md, Transport). Instead of sleeping "long enough", a sender
waits for Zenoh's own signals: a publisher's matching status (a subscriber is there) and
liveliness tokens (a service is up, see `koi/svc/<service>/<instance>`).
"""

from __future__ import annotations

import threading
import time

import zenoh

from koi.proto import ENCODING

MSGPACK = zenoh.Encoding(ENCODING)


def declare_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A Koi publisher on `key`: reliable, blocking under congestion, express, msgpack."""
    return session.declare_publisher(key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE, express=True)


def wait_matched(publishers, timeout: float) -> bool:
    """Wait until every publisher has a matching subscriber (Zenoh's matching status), at most
    `timeout` seconds; True if all matched."""
    pubs = list(publishers)
    events = []
    listeners = []
    for pub in pubs:
        ev = threading.Event()
        listeners.append(pub.declare_matching_listener(lambda status, ev=ev: ev.set() if status.matching else None))
        if pub.matching_status.matching:
            ev.set()
        events.append(ev)
    deadline = time.monotonic() + timeout
    try:
        return all(ev.wait(max(0.0, deadline - time.monotonic())) for ev in events)
    finally:
        for listener in listeners:
            try:
                listener.undeclare()
            except Exception:
                pass


class AliveWatch:
    """The services whose liveliness tokens under `<prefix>/svc/**` are present, kept up to date by
    a liveliness subscriber (with history: tokens declared before it are seen too)."""

    def __init__(self, session: zenoh.Session, tokens_key: str):
        self._lock = threading.Condition()
        self.alive: dict[str, set[str]] = {}  # service -> instances
        self.appeared: dict[tuple[str, str], float] = {}  # (service, instance) -> when its token last came (time.time())
        self._sub = session.liveliness().declare_subscriber(tokens_key, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 3:
            return
        service, instance = parts[-2], parts[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.setdefault(service, set()).add(instance)
                self.appeared[(service, instance)] = time.time()
            else:
                self.alive.get(service, set()).discard(instance)
                if not self.alive.get(service):
                    self.alive.pop(service, None)
            self._lock.notify_all()

    def services(self) -> set[str]:
        with self._lock:
            return set(self.alive)

    def _wait(self, ready, timeout: float, check, poll: float):
        """Wait (holding the lock between looks) until ready() gives something truthy, or `timeout`
        s; check() runs every `poll` seconds, without the lock. Returns ready()'s last value."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                value = ready()
                left = deadline - time.monotonic()
                if value or left <= 0:
                    return value
                self._lock.wait(min(poll, left))
                self._lock.release()
                try:
                    check()
                finally:
                    self._lock.acquire()

    def wait_for(self, services, timeout: float, check=lambda: None, poll: float = 0.2) -> set[str]:
        """Wait until all `services` are alive; returns those still missing after `timeout` s (an
        empty set when all came). check() runs every `poll` seconds (to raise if a child died)."""
        want = set(services)
        self._wait(lambda: not (want - set(self.alive)), timeout, check, poll)
        with self._lock:
            return want - set(self.alive)

    def wait_token(self, service: str, instance: str, since: float, timeout: float, check=lambda: None,
                   poll: float = 0.2) -> float | None:
        """Wait for the token of `service`/`instance` to come after `since` (time.time(): a
        restarted service's new token, not its old one); when it came, or None after `timeout` s."""

        def came():
            t = self.appeared.get((service, instance))
            return t if t is not None and t > since and instance in self.alive.get(service, set()) else None

        return self._wait(came, timeout, check, poll)

    def close(self) -> None:
        self._sub.undeclare()
