"""The node's loop: a handler that raises is counted and logged a bounded number of times, and the
service goes on."""

import argparse
import logging

from koi.services.runtime import Node, add_zenoh_flags
from koi.services.runtime.bus import declare_publisher


def test_handler_errors_are_counted_and_rate_limited(caplog):
    ap = argparse.ArgumentParser()
    add_zenoh_flags(ap)
    args = ap.parse_args(["--mode", "peer", "--cfg", "listen/endpoints:[]", "--instance", "t"])
    node = Node("test", args)

    def bad_handler():
        raise ValueError("boom")

    with caplog.at_level(logging.WARNING):
        for _ in range(2000):
            node.call_soon(bad_handler)
        node.call_soon(node.stop)
        assert node.run() == 0
    assert node.counters["errors"] == 2000
    lines = [r for r in caplog.records if "bad_handler failed" in r.getMessage()]
    assert len(lines) == 1 + 2000 // 100  # the first, then every 100th
    assert lines[0].exc_info and not any(r.exc_info for r in lines[1:])  # one traceback


def test_inline_handlers_run_one_at_a_time_and_never_nest(bus):
    """inline=True: messages are handled on Zenoh's thread, never while a timer's handler (on the
    loop) runs; a message the handler's own publication delivers to its own subscription is handled
    once, after the handler, without a deadlock (were it delivered on the publishing thread, the
    node would queue it for the loop rather than nest it); a bad payload is still counted and dropped."""
    import threading
    import time

    from koi.proto import Obs, encode

    ap = argparse.ArgumentParser()
    add_zenoh_flags(ap)
    args = ap.parse_args(["--mode", "client", "--connect", bus.endpoint, "--instance", "t"])
    node = Node("test", args, inline=True)
    key = node.keys.fish("fish1", "obs")
    state = {"busy": False, "overlaps": 0, "depth": 0, "max_depth": 0, "msg_threads": set(), "timer_runs": 0, "msgs": 0,
             "echoes": 0}
    loop_thread = []

    def enter():
        if state["busy"]:
            state["overlaps"] += 1
        state["busy"] = True
        state["depth"] += 1
        state["max_depth"] = max(state["max_depth"], state["depth"])

    def leave():
        state["depth"] -= 1
        state["busy"] = False

    def on_obs(msg, _key):
        enter()
        state["msg_threads"].add(threading.get_ident())
        state["msgs"] += 1
        if msg.path_id == "echo":
            state["echoes"] += 1
        elif msg.k % 10 == 0:  # publish to our own key from inside the handler: delivered after it
            node.publish("obs", Obs("fish1", 0, msg.k, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, False, None, "echo"), key=key)
        time.sleep(0.0005)
        leave()

    def on_timer(_t):
        if not loop_thread:
            loop_thread.append(threading.get_ident())
        enter()
        state["timer_runs"] += 1
        time.sleep(0.0005)
        leave()

    node.subscribe("obs", on_obs, key=key)
    node.every(0.001, on_timer)
    runner = threading.Thread(target=node.run)
    runner.start()
    try:
        client = bus.client()
        pub = declare_publisher(client, key)
        time.sleep(0.5)
        for k in range(200):
            pub.put(encode(Obs("fish1", 0, k, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, False, None, "p")))
            time.sleep(0.001)
        pub.put(b"\xc1 not msgpack")
        deadline = time.monotonic() + 5
        while (state["msgs"] < 200 + 20 or node.counters["dropped.obs"] < 1) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        node.stop()
        runner.join(5)
    assert state["msgs"] == 220 and state["echoes"] == 20
    assert state["overlaps"] == 0 and state["max_depth"] == 1
    assert state["timer_runs"] > 20
    assert node.counters["dropped.obs"] == 1 and node.counters["errors"] == 0
    assert state["msg_threads"] - set(loop_thread)  # messages were handled off the loop thread


def test_an_info_query_that_comes_while_a_handler_runs_is_answered_after_it(bus):
    """Info is a snapshot between two handlers: a client that publishes a message and asks at once
    sees the message's effect in the first answer (koi up's driver sends a path and asks guidance
    whether it holds it), even when the handler takes a while; a handler that runs for longer than
    INFO_WAIT_S does not hold the answer back for longer than that."""
    import threading
    import time

    from koi.proto import Obs, encode
    from koi.services.runtime import query_info
    from koi.services.runtime.node import INFO_WAIT_S

    ap = argparse.ArgumentParser()
    add_zenoh_flags(ap)
    args = ap.parse_args(["--mode", "client", "--connect", bus.endpoint, "--instance", "t"])
    seen = {"k": None}
    node = Node("test", args, state=lambda: dict(seen), inline=True)
    key = node.keys.fish("fish1", "obs")
    hold = {"s": 0.05}

    def on_obs(msg, _key):
        time.sleep(hold["s"])  # a path's table being built
        seen["k"] = msg.k

    node.subscribe("obs", on_obs, key=key)
    runner = threading.Thread(target=node.run)
    runner.start()
    try:
        client = bus.client()
        pub = declare_publisher(client, key)  # as the driver's (express: sent at once, in order)
        time.sleep(0.5)
        for k in range(5):
            pub.put(encode(Obs("fish1", 0, k, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, False, None, "p")))
            time.sleep(0.005)  # the handler is running (for 50 ms) when the query comes
            infos = query_info(client, node.keys.infos("test"))
            assert [i.state["k"] for i in infos] == [k]
        hold["s"] = INFO_WAIT_S * 5
        pub.put(encode(Obs("fish1", 0, 99, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, False, None, "p")))
        time.sleep(0.1)
        t = time.monotonic()
        infos = query_info(client, node.keys.infos("test"))
        assert time.monotonic() - t < INFO_WAIT_S * 3 and [i.state["k"] for i in infos] == [4]
    finally:
        node.stop()
        runner.join(5)


def test_a_message_for_another_fish_than_its_key_names_is_dropped(bus, caplog):
    """A message names the fish its key is for: on a fixed key (worked out once) and on a wildcard
    key (from each sample's key), one that names another fish is counted `dropped.<topic>` with a
    line naming the field, and the others are handled."""
    import threading
    import time

    from koi.proto import Obs, encode

    ap = argparse.ArgumentParser()
    add_zenoh_flags(ap)
    args = ap.parse_args(["--mode", "client", "--connect", bus.endpoint, "--instance", "t"])
    node = Node("test", args, inline=True)
    got = {"fixed": [], "wild": []}
    runner = threading.Thread(target=node.run)
    try:
        node.subscribe("obs", lambda msg, key: got["fixed"].append((msg.fish, key)), key=node.keys.fish("fish1", "obs"))
        node.subscribe("obs", lambda msg, key: got["wild"].append((msg.fish, key)), key=f"{node.keys.prefix}/*/obs")
        runner.start()
        client = bus.client()
        pubs = {f: declare_publisher(client, node.keys.fish(f, "obs")) for f in ("fish1", "fish2")}
        time.sleep(0.5)
        with caplog.at_level(logging.WARNING):
            for key_fish, msg_fish in (("fish1", "fish1"), ("fish1", "fish2"), ("fish2", "fish2"), ("fish2", "fish1")):
                pubs[key_fish].put(encode(Obs(msg_fish, 0, 0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, False, None, "p")))
            deadline = time.monotonic() + 5
            while len(got["wild"]) + node.counters["dropped.obs"] < 2 + 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.1)
    finally:
        if runner.is_alive():
            node.stop()
            runner.join(5)
        else:
            node.close()
    assert got["fixed"] == [("fish1", node.keys.fish("fish1", "obs"))]
    assert got["wild"] == [("fish1", node.keys.fish("fish1", "obs")), ("fish2", node.keys.fish("fish2", "obs"))]
    assert node.counters["dropped.obs"] == 3  # fish2 on fish1's key (twice: both subscriptions), fish1 on fish2's
    assert any("obs.fish 'fish2' is not the fish of its key" in r.getMessage() for r in caplog.records)
