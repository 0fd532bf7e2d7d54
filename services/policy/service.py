"""`koi policy`: observation in, action out.

Subscribes `<prefix>/<fish>/obs`, publishes `<prefix>/<fish>/action` for every observation that
is not `done`, with the same `run` and `k`. The policy's per-run state is reset at k = 0.
"""

from __future__ import annotations

import argparse
import time

from proto import Action
from services.policy.los import LOSGains, LOSPolicy
from services.runtime import Node, add_zenoh_flags
from services.sim.surrogate import ModelError, SurrogateModel

POLICIES = ("los",)


class PolicyService:
    def __init__(self, node: Node, policy, model: SurrogateModel):
        self.node, self.policy, self.model = node, policy, model
        self.run: int | None = None
        self.seq = 0
        self.last: tuple[int, int] | None = None
        node.subscribe("obs", self.on_obs)

    def state(self) -> dict:
        return {"policy": self.policy.name, "run": self.last[0] if self.last else None,
                "k": self.last[1] if self.last else None}

    def on_obs(self, msg, _key) -> None:
        if msg.done:
            return
        if msg.run != self.run or msg.k == 0:
            self.policy.reset()
            self.run = msg.run
        m = self.policy.act(msg.t_a, msg.v, msg.d, msg.alpha, msg.beta)
        self.last = (msg.run, msg.k)
        self.seq += 1
        self.node.publish("action", Action(self.node.fish, msg.run, msg.k, time.time(), m, float(self.model.X[m]),
                                           self.policy.name, seq=self.seq))


def parser() -> argparse.ArgumentParser:
    g = LOSGains()
    ap = argparse.ArgumentParser(prog="koi policy", description="The policy service: obs in, action out.")
    ap.add_argument("--policy", choices=POLICIES, default="los", help="which policy to serve (default: los)")
    ap.add_argument("--model", metavar="FILE", help="surrogate table giving the actions X^m and, for LOS, "
                    "their turns (default: Table 1)")
    ap.add_argument("--los-delta", type=float, default=g.Delta, help=f"LOS look-ahead Delta, m (default {g.Delta})")
    ap.add_argument("--los-k", type=float, default=g.K, help=f"LOS turn gain K (default {g.K})")
    ap.add_argument("--los-sigma", type=float, default=g.sigma, help=f"ILOS integral gain sigma (default {g.sigma})")
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.los_delta <= 0:
        ap.error("--los-delta must be positive")
    try:
        model = SurrogateModel.load(args.model) if args.model else SurrogateModel.default()
    except ModelError as exc:
        ap.exit(2, f"koi policy: error: {exc}\n")
    policy = LOSPolicy(LOSGains(args.los_delta, args.los_k, args.los_sigma), model)
    config = {"policy": policy.name, "gains": vars(policy.gains) if hasattr(policy.gains, "__dict__") else {},
              "model": args.model or "embedded", "fish": args.fish, "prefix": args.prefix}
    node = Node("policy", args, config)
    svc = PolicyService(node, policy, model)
    node.state = svc.state
    return node.run()
