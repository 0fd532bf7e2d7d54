"""The policy service's shell around the MPC, with a stand-in node: which pose it decides on."""

from collections import Counter
from types import SimpleNamespace

import numpy as np

from koi.proto import Keys, Obs, Path, Pose
from koi.services.guidance.curves import random_curve
from koi.services.policy.mpc import MPCPolicy
from koi.services.policy.service import PolicyService
from koi.services.sim.surrogate import SurrogateModel


class FakeNode:
    fish = "fish1"

    def __init__(self):
        self.keys, self.counters, self.sent, self.handlers = Keys(), Counter(), [], {}
        self.config, self.log = {}, SimpleNamespace(warning=lambda *a, **k: None, info=lambda *a, **k: None)
        self.asked = 0

    def ask_task(self, handler):
        self.asked += 1

    def subscribe(self, topic, handler, key=None):
        self.handlers[topic] = handler

    def every(self, period, fn):
        pass

    def publish(self, topic, msg, key=None):
        self.sent.append(msg)

    def count_and_log(self, counter, *args, **kw):
        self.counters[counter] += 1

    def call_soon(self, fn, *args):
        fn(*args)


def obs(run, k):
    return Obs("fish1", run, k, 0.0, k % 2, 0.0, 0.05, 0.1, 0.0, 0.0, False, None, "p1")


def service():
    node = FakeNode()
    P = random_curve(np.random.default_rng(3), 6)
    svc = PolicyService(node, MPCPolicy(), SurrogateModel.default(), "fish1")
    node.handlers["path"](Path("fish1", "p1", P.tolist()), "")
    return node, svc, P


def test_an_obs_waits_for_its_numbered_pose():
    node, svc, P = service()
    node.handlers["obs"](obs(0, 0), "")
    assert node.sent == []  # its pose has not come yet
    node.handlers["pose"](Pose("fish1", 1, 0.0, float(P[0, 0]), float(P[0, 1]) - 0.05, 0.0, "sim", k=0, run=0), "")
    assert len(node.sent) == 1 and node.sent[0].policy == "mpc/1" and node.sent[0].k == 0
    assert not node.counters["nopose.obs"]


def test_unnumbered_poses_stand_in_when_fresh():
    """A tracker's poses carry no step number: the latest one is the obs's pose."""
    node, svc, P = service()
    node.handlers["pose"](Pose("fish1", 1, 0.0, float(P[0, 0]), float(P[0, 1]) - 0.05, 0.0, "tracker", run=0), "")
    node.handlers["obs"](obs(0, 0), "")
    assert len(node.sent) == 1 and node.sent[0].policy == "mpc/1"


def test_without_a_pose_los_decides_and_it_is_counted():
    node, svc, P = service()
    node.handlers["obs"](obs(0, 0), "")
    svc.waiting = (svc.waiting[0], 0.0)  # its wait is over
    svc._wait_for_pose(0.0)
    assert len(node.sent) == 1 and node.sent[0].policy == "los/1" and node.counters["nopose.obs"] == 1


def test_an_unknown_path_is_asked_for_and_los_decides_meanwhile():
    node, svc, P = service()
    node.handlers["pose"](Pose("fish1", 1, 0.0, float(P[0, 0]), float(P[0, 1]), 0.0, "sim", k=0, run=0), "")
    o = obs(0, 0)
    o.path_id = "other"
    node.handlers["obs"](o, "")
    assert node.sent[-1].policy == "los/1" and node.counters["nopath.obs"] == 1 and node.asked == 1
