"""`koi radio arm [--run N]`: arm the radio gateways of a fish (a put on `<prefix>/<fish>/arm`),
for run N or, without --run, for the run of the next action."""

from __future__ import annotations

import argparse
import sys
import time

from koi.proto import Arm, Keys, encode
from koi.services.helpfmt import HelpFormatter
from koi.services.runtime import add_zenoh_flags, open_session
from koi.services.runtime.bus import declare_publisher, wait_matched


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi radio arm", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=int, help="the run to arm for (default: the next action's)")
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    session = open_session(args)
    try:
        pub = declare_publisher(session, Keys(args.prefix).fish(args.fish, "arm"))
        if not wait_matched([pub], 2.0):
            print("koi radio arm: warning: no radio gateway subscribes; sending anyway", file=sys.stderr)
        pub.put(encode(Arm(args.fish, time.time(), 1, args.run)))
        time.sleep(0.2)
        pub.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
