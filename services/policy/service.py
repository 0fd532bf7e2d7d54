"""`koi policy`: observation in, action out; learned policies swapped live.

Subscribes `<prefix>/<fish>/obs`, publishes `<prefix>/<fish>/action` for every observation that
is not `done`, with the same `run` and `k` and the deciding policy's name and version in
`policy`. The policy's per-run state is reset at k = 0.

Hot swap: the service also subscribes `<prefix>/policy/<name>` (`--name`, default the fish's
name). An update is checked off the event loop by one worker thread (sha256 of the blob, it loads,
a test forward pass gives finite [3, 7] logits); then the switch is queued on the loop, so it
happens between two observations and no step is missed. Updates wait in a queue of one, newest
wins: an update replaced before its check began is counted `superseded.policy`, so a flood of
updates costs one thread and one pending blob. A bad update is rejected with a logged reason
(counted as `rejected.policy`) and the old policy keeps running.

`koi policy push PATH` sends a policy file (see services/policy/push.py).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import threading
import time

from koi.proto import Action
from koi.services.policy.learned import PolicyLoadError, load_policy_bytes, load_policy_file
from koi.services.policy.los import LOSGains, LOSPolicy
from koi.services.runtime import Node, add_zenoh_flags
from koi.services.sim.surrogate import ModelError, SurrogateModel
from koi.services.helpfmt import HelpFormatter

POLICIES = ("los",)


class PolicyService:
    def __init__(self, node: Node, policy, model: SurrogateModel, name: str):
        self.node, self.policy, self.model = node, policy, model
        self.run: int | None = None
        self.seq = 0
        self.last: tuple[int, int] | None = None
        self.last_action: Action | None = None
        self._pending = None  # the newest update not yet checked (a queue of one)
        self._pending_lock = threading.Lock()
        self._wake = threading.Event()
        self._worker = threading.Thread(target=self._check_loop, daemon=True, name="policy-check")
        self._worker.start()
        node.subscribe("obs", self.on_obs)
        node.subscribe("policy", self.on_update, key=node.keys.policy(name))

    def state(self) -> dict:
        return {"policy": self.policy.name, "run": self.last[0] if self.last else None,
                "k": self.last[1] if self.last else None}

    def on_obs(self, msg, _key) -> None:
        if msg.done:
            return
        if (msg.run, msg.k) == self.last and self.last_action is not None:
            # an obs sent again (guidance saw no action for it): the same answer, the policy's state untouched
            self.node.counters["repeated.obs"] += 1
            self.node.publish("action", self.last_action)
            return
        if msg.run != self.run or msg.k == 0:
            self.policy.reset()
            self.run = msg.run
        m = self.policy.act(msg.t_a, msg.v, msg.d, msg.alpha, msg.beta)
        self.last = (msg.run, msg.k)
        self.seq += 1
        self.last_action = Action(self.node.fish, msg.run, msg.k, time.time(), m, float(self.model.X[m]),
                                  self.policy.name, seq=self.seq)
        self.node.publish("action", self.last_action)

    # --- hot swap -------------------------------------------------------------------------------
    def on_update(self, msg, _key) -> None:
        with self._pending_lock:
            if self._pending is not None:
                self.node.counters["superseded.policy"] += 1
            self._pending = msg
        self._wake.set()

    def _check_loop(self) -> None:
        while True:
            self._wake.wait()
            with self._pending_lock:
                msg, self._pending = self._pending, None
                self._wake.clear()
            if msg is not None:
                self._check_update(msg)

    def _check_update(self, msg) -> None:
        try:
            digest = hashlib.sha256(msg.blob).hexdigest()
            if digest != msg.sha256:
                raise PolicyLoadError(f"sha256 mismatch: blob has {digest[:12]}..., update says {msg.sha256[:12]}...")
            policy = load_policy_bytes(msg.blob, msg.format)
        except PolicyLoadError as exc:
            self.node.call_soon(self._reject, msg, str(exc))
            return
        except Exception as exc:  # anything else a hostile blob provokes
            self.node.call_soon(self._reject, msg, f"{type(exc).__name__}: {str(exc)[:200]}")
            return
        self.node.call_soon(self._switch, policy, msg)

    def _reject(self, msg, reason: str) -> None:
        self.node.counters["rejected.policy"] += 1
        self.node.log.warning("rejected policy update %s from %s: %s; keeping %s", msg.version, msg.source or "?",
                              reason, self.policy.name)

    def _switch(self, policy, msg) -> None:
        old = self.policy.name
        self.policy = policy
        self.node.counters["swapped.policy"] += 1
        self.node.config["policy"] = policy.name
        self.node.log.info("switched policy %s -> %s (from %s)", old, policy.name, msg.source or "?")


def parser() -> argparse.ArgumentParser:
    g = LOSGains()
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi policy", description="The policy service: obs in, action out. "
                                 "`koi policy push PATH` sends a policy to running services.")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--policy", choices=POLICIES, default="los", help="classical policy to serve (default: los)")
    src.add_argument("--checkpoint", metavar="PATH", help="serve this learned policy (policy.pt)")
    src.add_argument("--onnx", metavar="PATH", help="serve this learned policy (policy.onnx)")
    ap.add_argument("--name", help="policy name whose updates this service takes (default: the fish's name)")
    ap.add_argument("--model", metavar="FILE", help="surrogate table giving the actions X^m and, for LOS, "
                    "their turns (default: Table 1)")
    ap.add_argument("--los-delta", type=float, default=g.Delta, help=f"LOS look-ahead Delta, m (default {g.Delta})")
    ap.add_argument("--los-k", type=float, default=g.K, help=f"LOS turn gain K (default {g.K})")
    ap.add_argument("--los-sigma", type=float, default=g.sigma, help=f"ILOS integral gain sigma (default {g.sigma})")
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["push"]:
        from koi.services.policy.push import main as push_main

        return push_main(argv[1:])
    ap = parser()
    args = ap.parse_args(argv)
    if args.los_delta <= 0:
        ap.error("--los-delta must be positive")
    try:
        model = SurrogateModel.load(args.model) if args.model else SurrogateModel.default()
    except ModelError as exc:
        ap.exit(2, f"koi policy: error: {exc}\n")
    try:
        if args.checkpoint or args.onnx:
            policy = load_policy_file(args.checkpoint or args.onnx)
        else:
            policy = LOSPolicy(LOSGains(args.los_delta, args.los_k, args.los_sigma), model)
    except PolicyLoadError as exc:
        ap.exit(2, f"koi policy: error: {exc}\n")
    name = args.name or args.fish
    config = {"policy": policy.name, "source": args.checkpoint or args.onnx or args.policy, "name": name,
              "model": args.model or "embedded", "fish": args.fish, "prefix": args.prefix}
    if isinstance(policy, LOSPolicy):
        config["gains"] = {"Delta": policy.gains.Delta, "K": policy.gains.K, "sigma": policy.gains.sigma}
    node = Node("policy", args, config)
    svc = PolicyService(node, policy, model, name)
    node.state = svc.state
    return node.run()
