"""The node's loop: a handler that raises is counted and logged a bounded number of times, and the
service goes on."""

import argparse
import logging

from koi.services.runtime import Node, add_zenoh_flags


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
