"""`koi task`: the task setter alone, for a lab that is already running (`docker compose up`, or
services started by hand): it sends each episode's path and reset, collects the run, and writes
what `koi up` writes (metrics.json, run.json, table.txt, plots) and prints Table 2. It starts no
process; in the lab it runs as the `task` identity (`--identity task`, the only one the router
lets publish path, reset and arm).

    koi task --connect tcp/<server>:7447 --identity task [--episodes N] [--curve paper | --path FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import datetime

from koi.services.guidance.curves import CURVE_KINDS
from koi.services.helpfmt import HelpFormatter
from koi.services.runtime.flags import FlagError, add_zenoh_flags
from koi.services.up.procs import UpError


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi task", description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    ap.add_argument("--curve", choices=CURVE_KINDS, default="paper", help="curve of each episode (default paper)")
    ap.add_argument("--path", metavar="FILE", help="follow this path file in every episode instead")
    ap.add_argument("--seed", type=int, default=0, help="seed of the curves and starts (default 0)")
    ap.add_argument("--wait", default="guidance,policy", metavar="SERVICES",
                    help="services to see alive before the first episode, comma-separated (default guidance,policy)")
    ap.add_argument("--timeout", type=float, default=15.0, help="seconds without progress before giving up (default 15)")
    ap.add_argument("--out", metavar="DIR", help="output folder (default: runs/task-<timestamp>/)")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    add_zenoh_flags(ap, fish=False)
    return ap


def main(argv=None) -> int:
    from koi.services.up.main import drive, plan_and_folder, write_outputs

    ap = parser()
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if not args.timeout > 0:
        ap.error("--timeout must be a positive number of seconds")
    prepared = plan_and_folder(args, "koi task", f"runs/task-{datetime.now().strftime('%Y%m%d-%H%M%S')}")
    if prepared is None:
        return 2
    episodes_plan, out = prepared
    services = tuple(s for s in args.wait.split(",") if s)
    t_start = time.time()
    try:
        records, infos, loop_s, n_steps = drive(args, args, [], out, episodes_plan, services)
    except UpError as exc:
        print(f"koi task: error: {exc}", file=sys.stderr)
        return 1
    except FlagError:
        return 2
    endpoint = (args.connect or ["tcp/127.0.0.1:7447"])[0]
    write_outputs(args, out, records, infos, loop_s, n_steps, endpoint, True, t_start)
    return 0


if __name__ == "__main__":
    sys.exit(main())
