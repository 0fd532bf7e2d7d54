"""A service's shell: session, liveliness token, info queryable, typed pub/sub, one event loop.

The liveliness token is declared when the loop starts, after the service's subscriptions, so a
service seen alive is one that receives.

Zenoh delivers samples on its own threads; the node decodes them there (a bad payload, or one whose
`fish` (or a policy update's `name`) is not the one its key names, is counted as `dropped.<type>`
and dropped, with a rate-limited log line) and queues the message for the node's loop. A handler
that raises is counted in `errors`, logged with its traceback the first time and then every 100th
time. A message that cannot be encoded (a non-finite real) is not sent: `refused.<type>`. Losing
and regaining the router is logged once each. All handlers, timers included, run one at a time,
so service code needs no locks. SIGINT and SIGTERM stop the loop; the node then undeclares
everything and closes the session.

`inline=True` (the control loop's services: sim, guidance, policy) runs a decoded message's
handler at once on the Zenoh thread that delivered it, under the lock the loop holds for each of
its own events, instead of queueing it: one thread hand-off less per message (about 50 us of a
lockstep step's three hops each, on a 2-core machine). A message delivered while a handler of the
same thread runs (a session's own publication, delivered locally) is queued, never nested. Only
for services whose handlers are short: a handler holds the Zenoh thread, and with it the
delivery of what comes after.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from typing import Any, Callable

import zenoh

import koi.services
from koi.proto import DecodeError, EncodeError, Info, Keys, decode, encode
from koi.proto.keys import FISH_TOPICS, topic_type
from koi.services.runtime.bus import MSGPACK, declare_publisher
from koi.services.runtime.flags import default_instance, open_session, setup_logging

_STOP = object()
_DROP_LOG_EVERY = 100  # after the first, log every 100th drop of a key
ROUTER_WATCH_S = 0.5
"""How often a client looks whether it still has its router."""
_SIGNAL_POLL_S = 0.2
"""The loop wakes at least this often to look at the flag a SIGINT/SIGTERM sets (Python runs signal
handlers on the main thread only, and a signal the kernel hands to one of zenoh's threads would
otherwise wait for the next message)."""
INFO_WAIT_S = 0.2
"""s: the longest an info query waits for the handler running when it came (then it answers anyway)."""


class Node:
    """One running service instance. `config` is its effective configuration (for info)."""

    def __init__(self, service: str, args, config: dict | None = None, state: Callable[[], dict] | None = None,
                 inline: bool = False):
        self.service = service
        self.inline = inline
        self._lock = threading.Lock()  # held while a handler runs: one at a time
        self._running_in: int | None = None  # the thread whose handler holds the lock
        self.args = args
        self.keys = Keys(args.prefix)
        self.fish = getattr(args, "fish", None)
        self.instance = args.instance or default_instance()
        self.log = setup_logging(f"koi-{service}", args.log_level)
        self.config = dict(config or {})
        self.counters: Counter[str] = Counter()
        self.state = state or (lambda: {})
        self._events: queue.Queue = queue.Queue()
        self._stopped = threading.Event()
        self._signalled = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._routes: dict[tuple, tuple] = {}  # (topic, key argument) -> (key, tx counter, publisher)
        self._declared: list[Any] = []
        self._timers: list[threading.Thread] = []
        self._at_close: list[Callable[[], None]] = []
        self.session = open_session(args)
        self._info_key = self.keys.info(service, self.instance)
        self._declared.append(self.session.declare_queryable(self._info_key, self._on_info))

    # --- info -------------------------------------------------------------------------------
    def info(self) -> Info:
        return Info(self.service, self.instance, koi.services.__version__, self.config,
                    dict(self.counters), self._state())

    def _state(self) -> dict:
        """The service's state, with `restarts` when a supervisor restarted it (KOI_RESTARTS)."""
        state = self.state()
        restarts = os.environ.get("KOI_RESTARTS")
        if restarts and restarts.isdigit():
            state = {**state, "restarts": int(restarts)}
        return state

    def _on_info(self, query: zenoh.Query) -> None:
        # a snapshot between two handlers: a query that comes while one runs (guidance building a
        # path's table) is answered after it, so whoever published a message and then asks sees
        # its effect at the first ask; never waits longer than INFO_WAIT_S (a long handler)
        locked = self._lock.acquire(timeout=INFO_WAIT_S)
        try:
            info = self.info()
        finally:
            if locked:
                self._lock.release()
        try:
            query.reply(self._info_key, encode(info), encoding=MSGPACK)
        except Exception as exc:  # a reply to a vanished querier must not kill the thread
            self.log.warning("info reply failed: %s", exc)

    # --- counted, rate-limited logging ------------------------------------------------------------
    def count_and_log(self, counter: str, fmt: str, *args, exc_info: bool = False) -> None:
        """Count `counter`; log the first occurrence and then every 100th (with the count so far)."""
        self.counters[counter] += 1
        n = self.counters[counter]
        if n == 1 or n % _DROP_LOG_EVERY == 0:
            self.log.warning(fmt + " (%d so far)", *args, n, exc_info=exc_info)

    # --- pub/sub ----------------------------------------------------------------------------
    def subscribe(self, topic: str, handler: Callable[[Any, str], None], key: str | None = None) -> None:
        """Call handler(msg, key) on the loop for each valid `topic` message on `key` (default: this
        fish's key for the topic). Invalid payloads are counted as `dropped.<topic>` and logged."""
        key = key or self.keys.fish(self.fish, topic)
        fixed = not any(c in key for c in "*$")  # a key without wildcards: every sample comes on it
        rx, type_name = f"rx.{topic}", topic_type(topic)
        owner_of_key = _owner(topic, key) if fixed else None  # worked out once for a fixed key

        def on_sample(sample: zenoh.Sample) -> None:
            key_expr = key if fixed else str(sample.key_expr)
            try:
                msg = decode(type_name, sample.payload.to_bytes())
                owner = owner_of_key if fixed else _owner(topic, key_expr)
                if owner is not None and getattr(msg, owner[0]) != owner[1]:
                    raise DecodeError(f"{topic}.{owner[0]} {getattr(msg, owner[0])!r} is not the {owner[0]} of its key "
                                      f"{key_expr!r}")
            except DecodeError as exc:
                self.count_and_log(f"dropped.{topic}", "dropped bad %s on %s: %s", topic, key_expr, exc)
                return
            self.counters[rx] += 1
            self._deliver(handler, (msg, key_expr))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, handler: Callable[[str, bytes, int], None]) -> None:
        """Call handler(key, payload, receive_time_ns) on the loop for every sample on `key` (a key
        expression), undecoded (for the recorder, which keeps the exact wire bytes)."""

        def on_sample(sample: zenoh.Sample) -> None:
            t = time.time_ns()
            self.counters["rx.raw"] += 1
            self._events.put((handler, (str(sample.key_expr), sample.payload.to_bytes(), t)))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def publish(self, topic: str, msg: Any, key: str | None = None) -> None:
        """Publish a message on `key` (default: this fish's key for the topic), reliably and
        blocking under congestion (nothing is dropped), without batching delay, as msgpack."""
        route = self._routes.get((topic, key))
        if route is None:  # first message of this topic on this key: its key, counter name, publisher
            full = key or self.keys.fish(self.fish, topic)
            pub = self._publishers.get(full)
            if pub is None:
                pub = self._publishers[full] = declare_publisher(self.session, full)
            route = self._routes[(topic, key)] = (full, f"tx.{topic}", pub)
        key, counter, pub = route
        try:
            payload = encode(msg)
        except EncodeError as exc:
            self.count_and_log(f"refused.{topic}", "did not send %s on %s: %s", topic, key, exc)
            return
        pub.put(payload)
        self.counters[counter] += 1

    def ask_task(self, handler: Callable[[Any], None], timeout: float = 2.0) -> None:
        """Query this fish's task setter (`<prefix>/<fish>/task`) and call handler(task) on the loop
        with each valid reply; a bad reply is counted `dropped.task`, no answer is no call."""
        key = self.keys.fish(self.fish, "task")

        def on_reply(reply) -> None:
            if reply.ok is None:
                return
            try:
                task = decode("task", reply.ok.payload.to_bytes())
            except DecodeError as exc:
                self.count_and_log("dropped.task", "dropped bad task reply: %s", exc)
                return
            self.call_soon(handler, task)

        try:
            self.session.get(key, on_reply, timeout=timeout)
        except Exception as exc:
            self.log.warning("could not ask %s for the task: %s", key, exc)

    # --- loop -------------------------------------------------------------------------------
    def _deliver(self, handler: Callable, args: tuple) -> None:
        """Run a message's handler now on this thread (inline) or queue it for the loop."""
        if not self.inline or self._running_in == threading.get_ident():
            self._events.put((handler, args))
            return
        with self._lock:
            if self._stopped.is_set():
                return
            self._run_handler(handler, args)

    def _run_handler(self, fn: Callable, fargs: tuple) -> None:
        """fn(*fargs) with the lock held by the caller; an exception is counted and logged."""
        self._running_in = threading.get_ident()
        try:
            fn(*fargs)
        except Exception as exc:
            self.count_and_log("errors", "handler %s failed: %s: %s", getattr(fn, "__name__", fn),
                               type(exc).__name__, exc, exc_info=self.counters["errors"] == 0)
        finally:
            self._running_in = None

    def call_soon(self, fn: Callable, *args) -> None:
        """Run fn(*args) on the loop."""
        self._events.put((fn, args))

    def every(self, period: float, fn: Callable[[float], None]) -> None:
        """Call fn(t) on the loop every `period` seconds (t: the scheduled Unix time)."""

        def tick() -> None:
            t = time.time()
            while not self._stopped.is_set():
                t += period
                delay = t - time.time()
                if delay > 0 and self._stopped.wait(delay):
                    return
                self._events.put((fn, (t,)))

        th = threading.Thread(target=tick, daemon=True, name=f"{self.service}-timer")
        self._timers.append(th)
        th.start()

    def _watch_router(self, _t: float) -> None:
        """Log once when the router goes away and once when it is back (client mode)."""
        try:
            up = bool(list(self.session.info.routers_zid()))
        except Exception:
            return
        if up != self._router_up:
            self._router_up = up
            self.counters["router.lost" if not up else "router.regained"] += 1
            if up:
                self.log.info("router is back: connected again")
            else:
                self.log.warning("lost the router (%s): waiting for it to come back",
                                 ", ".join(getattr(self.args, "connect", None) or ["the configured endpoint"]))

    def at_close(self, fn: Callable[[], None]) -> None:
        """Call fn() at shutdown, after the subscriptions are gone and before the session closes."""
        self._at_close.append(fn)

    def stop(self, *_: Any) -> None:
        """Stop the loop (from any thread; not from a signal handler: see _on_signal)."""
        self._stopped.set()
        self._events.put(_STOP)

    def _on_signal(self, *_: Any) -> None:
        # no locks here: the handler runs on the main thread between two bytecodes, possibly while
        # that thread holds the event queue's lock, so it only sets a flag the loop reads
        self._signalled = True

    def run(self) -> int:
        """Handle events until SIGINT/SIGTERM or stop(); then close. Returns the exit status."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._on_signal)
            signal.signal(signal.SIGTERM, self._on_signal)
        # the token goes last: whoever sees this service alive knows its subscriptions are declared
        token_key = self.keys.token(self.service, self.instance)
        self._declared.append(self.session.liveliness().declare_token(token_key))
        via = ", ".join(getattr(self.args, "connect", None) or [])
        who = getattr(self.args, "identity", None)
        self.log.info("up as %s (zenoh %s%s%s, id %s)", token_key, self.args.mode, f" to {via}" if via else "",
                      f" as identity {who}" if who else "", self.session.info.zid())
        if self.args.mode == "client":
            self._router_up = True
            self.every(ROUTER_WATCH_S, self._watch_router)
        status = 0
        try:
            while not self._signalled:
                try:  # a timeout, so that the loop sees a signal's flag without a message
                    item = self._events.get(timeout=_SIGNAL_POLL_S)
                except queue.Empty:
                    continue
                if item is _STOP:
                    break
                fn, fargs = item
                with self._lock:
                    self._run_handler(fn, fargs)
        finally:
            self.close()
        return status

    def close(self) -> None:
        with self._lock:  # an inline handler running now finishes first; none starts after this
            self._stopped.set()
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        for p in self._publishers.values():
            try:
                p.undeclare()
            except Exception:
                pass
        for fn in self._at_close:
            try:
                fn()
            except Exception:
                self.log.exception("shutdown step %s failed", getattr(fn, "__name__", fn))
        try:
            self.session.close()
        except Exception:
            pass
        self.log.info("stopped (%s)", ", ".join(f"{k}={v}" for k, v in sorted(self.counters.items())) or "no traffic")


def _owner(topic: str, key_expr: str) -> tuple[str, str] | None:
    """(field, value): a message names the fish (or policy) its key is for, in that field; a
    message whose field says otherwise is a bad message. None: the key names no owner."""
    parts = key_expr.split("/")
    if topic in FISH_TOPICS and len(parts) >= 3:
        return "fish", parts[-2]
    if topic == "policy":
        return "name", parts[-1]
    return None


def query_info(session: zenoh.Session, key_expr: str, timeout: float = 2.0) -> list[Info]:
    """The Info replies of the info queryables matching key_expr (e.g. `koi/svc/*/*/info`);
    replies that fail or do not decode are skipped."""
    out = []
    for reply in session.get(key_expr, target=zenoh.QueryTarget.ALL, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            out.append(decode("info", reply.ok.payload.to_bytes()))
        except DecodeError:
            continue
    return out


def fish_infos(session: zenoh.Session, keys: Keys, service: str, fish: str, timeout: float = 2.0) -> list[Info]:
    """The Info replies of the instances of `service` that serve `fish` (their config's `fish`)."""
    return [i for i in query_info(session, keys.infos(service), timeout) if i.config.get("fish") == fish]


logging.getLogger("zenoh").setLevel(logging.WARNING)
