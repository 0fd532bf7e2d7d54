"""Hot swap under a running real-time loop: a pushed policy takes over between two steps, no step
is missed, and corrupt updates are rejected while the old policy keeps running."""

import hashlib
import json
import time

import pytest
import torch

from koi.proto import Keys, Path, PolicyUpdate, Reset, decode, encode
from koi.services.policy.learn.nets import PolicyNet, make_checkpoint
from koi.services.policy.push import policy_update
from koi.services.runtime import query_info
from koi.services.runtime.bus import declare_publisher
from koi.services.sim.surrogate import SurrogateModel

KEYS = Keys()


def constant_policy(m: int) -> PolicyNet:
    """A valid learned-policy network that always prefers action m."""
    net = PolicyNet()
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.mlp[-1].bias[m] = 5.0
    return net


def save(tmp_path, name, m):
    model = SurrogateModel.default()
    ck = make_checkpoint(constant_policy(m), "a2c", model.X, model.to_dict(), {"test": name}, {})
    f = tmp_path / f"{name}.pt"
    torch.save(ck, f)
    return f, f"a2c/{ck['version']}"


def test_hot_swap_in_real_time(bus, tmp_path, koi):
    a_path, a_name = save(tmp_path, "a", 3)
    b_path, b_name = save(tmp_path, "b", 4)
    bus.start("sim", "koi.services.sim")  # real time: a late action would cost a step
    bus.start("guidance", "koi.services.guidance", ["--k-max", "14"])
    bus.start("policy", "koi.services.policy", ["--checkpoint", str(a_path)])
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance", "policy"})
    poses, actions, obs = {}, {}, {}

    def on_pose(smp):
        p = decode("pose", smp.payload.to_bytes())
        if p.k is not None and p.run == 1:
            poses[p.k] = p

    def on_action(smp):
        a = decode("action", smp.payload.to_bytes())
        actions[a.k] = (a, time.time())

    def on_obs(smp):
        o = decode("obs", smp.payload.to_bytes())
        obs[o.k] = o

    subs = [s.declare_subscriber(KEYS.fish("fish1", t), cb) for t, cb in (("pose", on_pose), ("action", on_action), ("obs", on_obs))]
    s.put(KEYS.fish("fish1", "path"), encode(Path("fish1", "line", [[0.2, 1.0], [2.8, 1.0]])))
    time.sleep(0.5)
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, 0.3, 1.0, 0.0)))
    deadline = time.time() + 20
    while 3 not in actions and time.time() < deadline:
        time.sleep(0.05)
    pub = declare_publisher(s, KEYS.policy("fish1"))
    pub.put(encode(policy_update(b_path, "fish1")))  # what koi policy push sends (its own test below)
    while not any(a.policy == b_name for a, _t in list(actions.values())) and time.time() < deadline:
        time.sleep(0.05)  # the swap is in force before the corrupt updates come
    blob = b_path.read_bytes()
    pub.put(encode(PolicyUpdate("fish1", "bad1", "koi-checkpoint", "0" * 64, blob, time.time(), "test")))
    while not query_info(s, "koi/svc/policy/*/info")[0].counters.get("rejected.policy") and time.time() < deadline:
        time.sleep(0.05)  # checked before the next comes (two at once: the newest wins, the first is superseded)
    garbage = b"\x00not a checkpoint"
    pub.put(encode(PolicyUpdate("fish1", "bad2", "koi-checkpoint", hashlib.sha256(garbage).hexdigest(), garbage,
                                time.time(), "test")))
    while not (obs and any(o.done for o in obs.values())) and time.time() < deadline:
        time.sleep(0.05)
    for sub in subs:
        sub.undeclare()
    K = max(obs)
    assert obs[K].done and obs[K].reason == "time_limit" and K == 14
    assert sorted(actions) == list(range(K)), "a step went without an action"
    for k in range(K):
        assert actions[k][1] < poses[k + 1].stamp, f"action {k} arrived after its step ended"
    names = [actions[k][0].policy for k in range(K)]
    swap = names.index(b_name)
    # the update goes out after action 3; the service checks it (loads it) and switches between two steps
    assert names[:swap] == [a_name] * swap and names[swap:] == [b_name] * (K - swap) and 4 <= swap <= 12
    assert [actions[k][0].m for k in range(K)] == [3] * swap + [4] * (K - swap)
    (info,) = query_info(s, "koi/svc/policy/*/info")
    assert info.counters.get("swapped.policy") == 1 and info.counters.get("rejected.policy") == 2
    assert info.state["policy"] == b_name
    (sim_info,) = query_info(s, "koi/svc/sim/*/info")
    assert sim_info.counters.get("ignored.action", 0) == 0
    log = (bus.log_dir / "policy.log").read_text()
    assert "sha256 mismatch" in log and "not a torch checkpoint" in log and "switched policy" in log


def test_koi_policy_push_switches_a_running_service(bus, tmp_path, koi):
    """`koi policy push FILE`: checked here, sent, checked again and served by the policy service."""
    a_path, a_name = save(tmp_path, "a", 3)
    b_path, b_name = save(tmp_path, "b", 4)
    bus.start("policy", "koi.services.policy", ["--checkpoint", str(a_path)])
    s = bus.client()
    bus.wait_alive(s, {"policy"})
    p = koi("policy", "push", str(b_path), "--connect", bus.endpoint, "--name", "fish1")
    assert p.returncode == 0, p.stderr
    assert "pushed koi-checkpoint policy version" in p.stderr and b_name.split("/")[-1] in p.stderr
    deadline = time.time() + 15
    while query_info(s, "koi/svc/policy/*/info")[0].state["policy"] != b_name and time.time() < deadline:
        time.sleep(0.1)
    (info,) = query_info(s, "koi/svc/policy/*/info")
    assert info.state["policy"] == b_name and info.counters.get("swapped.policy") == 1
    p = koi("policy", "push", str(tmp_path / "missing.pt"), "--connect", bus.endpoint)
    assert p.returncode != 0 and "cannot read" in p.stderr and "Traceback" not in p.stderr


def test_serving_a_bad_file_fails_clearly(tmp_path, koi):
    bad = tmp_path / "p.onnx"
    bad.write_bytes(b"nope")
    p = koi("policy", "--onnx", str(bad))
    assert p.returncode == 2 and "not a usable ONNX policy" in p.stderr and "Traceback" not in p.stderr
    p = koi("policy", "--checkpoint", str(tmp_path / "missing.pt"))
    assert p.returncode == 2 and "cannot read" in p.stderr
    p = koi("policy", "--policy", str(tmp_path / "missing.pt"))  # --policy takes los, mpc or a file
    assert p.returncode == 2 and "give los, mpc, or a learned policy file" in p.stderr and "Traceback" not in p.stderr
    p = koi("policy", "--policy", str(bad))
    assert p.returncode == 2 and "not a usable ONNX policy" in p.stderr


@pytest.mark.parametrize("fmt", ["pt", "onnx"])
def test_up_serves_a_learned_policy(tmp_path, koi, fmt):
    from koi.services.policy.learn.export import export_onnx

    f, name = save(tmp_path, "c", 3)
    if fmt == "onnx":
        export_onnx(constant_policy(3), tmp_path / "c.onnx", {"koi_policy": "a2c/const3"})
        f, name = tmp_path / "c.onnx", "a2c/const3"
    p = koi("up", "--sim", "--episodes", "1", "--curve", "line", "--policy", str(f), "--out", str(tmp_path / "o"), "--no-plots")
    assert p.returncode == 0, p.stderr
    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["services"]["policy"]["config"]["policy"] == name
    steps = json.loads((tmp_path / "o" / "metrics.json").read_text())["episodes"][0]["steps"]
    assert all(s["m"] == 3 for s in steps[:-1])


def test_trainer_publishes_to_a_running_policy_service(bus, tmp_path, koi):
    bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"policy"})
    p = koi("train", "--max-episodes", "200", "--eval-episodes", "20", "--no-progress", "--out", str(tmp_path / "t"),
            "--publish", "--connect", bus.endpoint, "--name", "fish1", timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    version = json.loads((tmp_path / "t" / "train.json").read_text())["version"]
    deadline = time.time() + 15
    state = None
    while time.time() < deadline:
        state = query_info(s, "koi/svc/policy/*/info")[0].state
        if state["policy"] == f"a2c/{version}":
            break
        time.sleep(0.2)
    assert state["policy"] == f"a2c/{version}"


def straight_until_the_end() -> PolicyNet:
    """A policy that reads only s_left: straight (action 3) while the path's end is 0.6 m or more
    ahead, action 4 from a little nearer on."""
    net = PolicyNet((4,), see_end=True)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.end.weight[0, 0] = 5.0
        net.mlp[-1].bias[3] = 1.0
        net.mlp[-1].weight[4, 0] = 3.0
    return net.eval()


def test_up_feeds_a_see_end_policy_the_path_end_as_the_in_process_loop_does(tmp_path, koi):
    """A policy that reads s_left, served by `koi up` (guidance sends s_left in each obs, the policy
    service hands it over): the run's actions are the in-process loop's for the same curve and
    start, and they change near the end, as they would not without s_left."""
    from koi.services.guidance.curves import episode_curve
    from koi.services.loop import run_episode
    from koi.services.policy.learn.export import export_onnx
    from koi.services.policy.learned import load_policy_file

    export_onnx(straight_until_the_end(), tmp_path / "end.onnx", {"koi_policy": "dagger/end"})
    p = koi("up", "--sim", "--episodes", "1", "--curve", "line", "--seed", "1", "--policy", str(tmp_path / "end.onnx"),
            "--out", str(tmp_path / "o"), "--no-plots")
    assert p.returncode == 0, p.stderr
    steps = json.loads((tmp_path / "o" / "metrics.json").read_text())["episodes"][0]["steps"]
    P, start = episode_curve("line", 1, 0)
    ref = run_episode(SurrogateModel.default(), P, start, load_policy_file(tmp_path / "end.onnx"))
    assert ref["reason"] == "end_of_path"
    ms = [s["m"] for s in steps[:-1]]
    assert ms == [s["m"] for s in ref["steps"][:-1]]
    assert ms[:10] == [3] * 10 and ms[-1] == 4  # straight, then the end's action
