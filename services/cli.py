"""`koi`: one command for every service and tool. `koi help` lists them, `koi help COMMAND` (or
`koi COMMAND --help`) shows one's options; a bare `koi` prints the list and exits 2."""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "up": ("koi.services.up.main", "start the router and services and run episodes (koi up --sim)"),
    "task": ("koi.services.up.task", "the task setter alone: episodes (path + reset) on a running lab, Table 2"),
    "router": ("koi.services.router.service", "run a Zenoh router (--config deploy/router.json5: the lab's access control)"),
    "secrets": ("koi.services.secrets.make", "make the lab's identities, passwords, radio key and TLS certificates"),
    "sim": ("koi.services.sim.service", "the simulated fish: reset + action in, pose out"),
    "guidance": ("koi.services.guidance.service", "path + pose in, observation out"),
    "policy": ("koi.services.policy.service", "observation in, action out (koi policy push PATH: send a policy)"),
    "train": ("koi.services.policy.learn.train", "train a policy on the batched surrogate (A2C or PPO)"),
    "eval": ("koi.services.policy.learn.evaluate", "the paper's Table 2: a policy against the LOS baseline"),
    "tracker": ("koi.services.tracker.service", "the overhead camera to the fish's pose (calibrate, track, render)"),
    "radio": ("koi.services.radio.service", "the radio gateway to the fish (koi radio emulate: the firmware in software)"),
    "experiment": ("koi.services.sim.experiment", "the paper's experiment: fit a surrogate table to a fish or a recording"),
    "mismatch": ("koi.services.mismatch.main", "sim-to-real: what the simulator leaves out of recordings, modelled and checked"),
    "record": ("koi.services.record.recorder", "record the bus to MCAP"),
    "recover": ("koi.services.record.recover", "rewrite a crashed recording with a full summary and index"),
    "replay": ("koi.services.record.replay", "publish a recording back onto the bus"),
    "info": ("koi.services.record.info", "what a recording holds: duration, messages per key, runs, services"),
    "report": ("koi.services.record.report", "metrics, plots and an HTML page from a recording"),
    "export": ("koi.services.record.export", "a recording as Foxglove-readable JSON MCAP, or CSV"),
    "status": ("koi.services.tools.status", "list the services alive on the bus"),
    "echo": ("koi.services.tools.echo", "print decoded messages on a key expression"),
}


def usage() -> str:
    width = max(len(name) for name in COMMANDS) + 2
    lines = ["usage: koi <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}{help_}" for name, (_, help_) in COMMANDS.items()]
    lines += [f"  {'help':<{width}}this list; koi help COMMAND: that command's options",
              "", "Run `koi <command> --help` (or `koi help <command>`) for a command's options; "
              "`koi --version` for the version."]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        print(usage(), file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help") or argv == ["help"]:
        print(usage())
        return 0
    if argv[0] == "help":
        argv = [argv[1], "--help"]
    if argv[0] == "--version":
        import koi.services

        print(f"koi {koi.services.__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"koi: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(COMMANDS[name][0])
    except ModuleNotFoundError as exc:
        print(f"koi {name}: needs the Python package {exc.name!r}; install the learning extras with "
              f"pip install -e '.[learn]'", file=sys.stderr)
        return 2
    try:
        return int(module.main(rest) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
