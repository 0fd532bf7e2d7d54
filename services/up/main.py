"""`koi up --sim`: a Zenoh router and the sim, guidance and policy services as separate OS
processes, episodes on seeded random curves, and the paper's Table 2 at the end.

The processes and their flags are deploy/compose.yaml's (`koi.services.up.compose` reads it):
--sim runs its sim profile (the camera profile with --camera tracker) with the profile's
variables set from koi up's flags, --compose PROFILE and --box run a profile as written.

Writes to --out (default `runs/<timestamp>/`): metrics.json (deterministic: the same seed gives
the same file), run.json (effective config, versions, seed, timing), one PNG per episode,
table.txt (the printed table), logs/ (one log per process) and compose/ (each process's mounted
files, as links).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

import koi.services
from koi.proto import Keys
from koi.services.guidance import buspath
from koi.services.guidance.curves import CURVE_KINDS, CurveError, episode_curve, start_near
from koi.services.guidance.pathfile import PathFileError
from koi.services.guidance.pathfile import load as load_path
from koi.services.loop import episode_record
from koi.services.runtime.bus import AliveWatch
from koi.services.runtime.flags import FlagError, add_zenoh_flags, open_session
from koi.services.runtime.node import query_info
from koi.services.runtime.version import git_revision
from koi.services.up import procs
from koi.services.up.driver import Driver, steps_of
from koi.services.up.plots import plot_episode
from koi.services.sim.engines import ENGINES, fish_model_for
from koi.services.sim.fishmodel import FishModelError
from koi.services.up.procs import UpError
from koi.services.up.supervise import Restarted, Supervisor, instance_of
from koi.services.helpfmt import HelpFormatter

SERVICES = ("sim", "guidance", "policy")
MAX_RUNS_PER_EPISODE = 20  # runs of one episode ended by restarts (a crash loop is the supervisor's limit)
ALIVE_SERVICES = ("sim", "guidance", "policy", "record", "tracker", "radio", "emulator")
"""Services a run waits to see alive before its first episode (the router is waited for on its port)."""


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi up", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim", action="store_true",
                    help="everything in simulation (the surrogate fish, or --engine physics): the compose file's sim "
                         "profile (camera with --camera tracker) as local processes, its variables set from these flags")
    ap.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    ap.add_argument("--curve", choices=CURVE_KINDS, default="paper",
                    help="curve of each episode; paper = degrees 6, 10, 8 in turn as in Table 2 (default)")
    ap.add_argument("--path", metavar="FILE", help="follow this path file in every episode instead")
    ap.add_argument("--seed", type=int, default=0, help="seed of the curves and starts (default 0)")
    ap.add_argument("--policy", default="los", metavar="los|mpc|PATH",
                    help="policy to serve: los (default), mpc (the look-ahead reference on the surrogate table) or a "
                         "learned policy.pt / policy.onnx")
    ap.add_argument("--model", metavar="FILE", help="surrogate table for the sim and the policy (default: Table 1)")
    ap.add_argument("--engine", choices=ENGINES, default="surrogate",
                    help="the sim's fish: surrogate (a table) or physics (the physics fish seen by the camera model)")
    ap.add_argument("--fish-model", metavar="FILE", help="with --engine physics: the fish model file (default: shipped)")
    ap.add_argument("--camera-off", action="store_true", help="with --engine physics: no camera model (the truth)")
    ap.add_argument("--camera", choices=("model", "tracker"), default="model",
                    help="tracker: the sim publishes its truth, the synthetic camera renders it and the tracker publishes "
                         "the poses (guidance on its step clock); implies --realtime and no camera model")
    ap.add_argument("--no-compare", action="store_true",
                    help="with --camera tracker or --box: skip the second run (on the sim's truth, or the direct loop)")
    ap.add_argument("--camera-size", default=None, metavar="WxH",
                    help="with --camera tracker: the synthetic camera's image size (default 640x360: rendering larger "
                         "frames at 25 Hz starves the sim on a 2-core machine; with --box / --compose: the compose file's, "
                         "1280x720)")
    ap.add_argument("--out", metavar="DIR", help="output folder (default: runs/<timestamp>/)")
    ap.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    ap.add_argument("--realtime", action="store_true", help="run the sim in real time (h = 0.5 s a step)")
    ap.add_argument("--timeout", type=float, default=15.0,
                    help="seconds without progress before giving up (default 15)")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    ap.add_argument("--record", action="store_true", help="record the session to DIR/session.mcap (koi record)")
    ap.add_argument("--compose", metavar="PROFILE", nargs="?", const="sim",
                    help="start the services of this deploy/compose.yaml profile (default sim) as local processes, as "
                         "docker compose would (koi.services.up.compose: the file is the one declaration of the lab's "
                         "processes), with throwaway secrets, and run the episodes through them as the task setter")
    ap.add_argument("--box", action="store_true",
                    help="the lab in a box (the compose file's box profile as local processes: physics fish -> truth -> "
                         "synthetic camera + tracker at 1280x720 -> guidance -> policy -> radio -> firmware "
                         "emulator over TCP -> physics fish, recorded, in real time), then the same episodes on "
                         "koi up --sim --engine physics --realtime --camera-off: both Table 2s and the latency chain")
    ap.add_argument("--compose-file", metavar="FILE",
                    help="the compose file that declares the lab's processes (default: $KOI_COMPOSE_FILE, else the "
                         "source tree's deploy/compose.yaml)")
    ap.add_argument("--secure", action="store_true",
                    help="with --sim: the lab's security as the compose file declares it: throwaway secrets in "
                         "DIR/secrets (koi secrets), the router with the lab's access control (deploy/router.json5), "
                         "every process with its --identity, the policy over mutual TLS")
    add_zenoh_flags(ap, fish=False)
    for action in ap._actions:  # what the shared flags mean for koi up
        if action.dest == "connect":
            action.help = "use the router at this endpoint instead of starting one (repeatable)"
        elif action.dest == "listen":
            action.help = "the router koi up starts also listens here, so that other machines can join (repeatable)"
        elif action.dest == "mode":
            action.help = "zenoh mode of the services it starts (default: client)"
        elif action.dest in ("config", "cfg"):
            action.help += "; passed to every process koi up starts"
        elif action.dest == "log_level":
            action.help += "; passed to every process koi up starts"
        elif action.dest == "instance":
            action.help = "instance name of koi up's router (default: up)"
    return ap


def plan(args) -> list[tuple[np.ndarray, tuple]]:
    """(control points, start) for each episode. A --path file must pass guidance's own rule for
    a bus path (checked here, not 11 s later in guidance's log)."""
    if args.path:
        P = load_path(args.path)
        try:
            buspath.table(P)
        except buspath.BusPathError as exc:
            raise PathFileError(f"{args.path}: guidance would refuse this path: {exc}") from None
        return [(P, start_near(np.random.default_rng([args.seed, i]), P)) for i in range(args.episodes)]
    return [episode_curve(args.curve, args.seed, i) for i in range(args.episodes)]


def plan_and_folder(args, prog: str, default_dir: str):
    """The episodes' plan and the output folder (created, with logs/), or None after printing
    `prog: error: ...` for a bad path file, curve or --out (the caller exits 2)."""
    try:
        episodes_plan = plan(args)
    except (PathFileError, CurveError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return None
    out = Path(args.out or default_dir)
    try:
        (out / "logs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{prog}: error: --out {out}: cannot create it ({exc.strerror})", file=sys.stderr)
        return None
    return episodes_plan, out


def table(episodes: list[dict]) -> str:
    """The printed table: one row per episode, then Table 2's means per curve degree."""
    lines = [f"{'ep':>3} {'degree':>6} {'K':>4} {'e_bar (m)':>10} {'e_max (m)':>10} {'k_o':>4}  reason"]
    for i, e in enumerate(episodes):
        lines.append(f"{i:>3} {e['curve']['degree']:>6} {len(e['steps']) - 1:>4} {e['e_bar']:>10.3f} "
                     f"{e['e_max']:>10.3f} {e['k_o']:>4}  {e['reason']}")
    lines += ["", "Table 2 (mean over the episodes of each degree): e_bar / e_max / k_o"]
    for deg, s in summary(episodes)["by_degree"].items():
        lines.append(f"  degree {deg:>2}: {s['e_bar']:.3f} / {s['e_max']:.3f} / {s['k_o']:.1f}"
                     f"   ({s['episodes']} episodes, {s['completion']:.0%} reached the end)")
    return "\n".join(lines)


def summary(episodes: list[dict]) -> dict:
    def agg(es):
        return {"episodes": len(es), "e_bar": float(np.mean([e["e_bar"] for e in es])),
                "e_max": float(np.mean([e["e_max"] for e in es])), "k_o": float(np.mean([e["k_o"] for e in es])),
                "completion": float(np.mean([e["reached_end"] for e in es]))}

    degrees = []
    for e in episodes:
        if e["curve"]["degree"] not in degrees:
            degrees.append(e["curve"]["degree"])
    return {"by_degree": {str(d): agg([e for e in episodes if e["curve"]["degree"] == d]) for d in degrees},
            "all": agg(episodes)}


def service_infos(session, keys: Keys) -> dict:
    return {i.service: {"instance": i.instance, "version": i.version, "config": i.config, "counters": i.counters,
                        "restarts": (i.state or {}).get("restarts", 0)}
            for i in query_info(session, keys.all_infos)}


def wait_alive(watch: AliveWatch, children, timeout: float, services=SERVICES) -> None:
    """Wait for the services' liveliness tokens; fail at once if a child exits."""
    def check():
        for c in children:
            if not c.alive():
                raise UpError(f"{c.name} exited with status {c.proc.returncode} at start-up:\n{c.log_tail()}")

    missing = watch.wait_for(services, timeout, check)
    if missing:
        raise UpError(f"services not alive within {timeout:.0f} s: {', '.join(sorted(missing))}")


def drive(args, ns, children, out: Path, episodes_plan, services, service_of=None):
    """Run the episodes through the started services as the task setter (a session with `ns`'s
    flags): wait for `services` to be alive, send each path and reset, collect each episode,
    restarting a child that dies (`koi.services.up.supervise`: the run in progress ends and the
    episode runs again). Returns (records, the services' infos, loop seconds, steps);
    DIR/supervision.json when anything died."""
    session = open_session(ns)
    keys = Keys("koi")
    watch = AliveWatch(session, keys.all_tokens)
    sup = Supervisor(children, watch, service_of or {})
    try:
        wait_alive(watch, children, 20.0, services)
        driver = Driver(session, keys, "fish1")
        records = []
        t_loop = time.perf_counter()
        n_steps = 0
        run = 0
        for i, (P, start) in enumerate(episodes_plan):
            for _attempt in range(MAX_RUNS_PER_EPISODE):
                try:
                    driver.send_path(f"ep{i}", P)
                    log = driver.run_episode(run, start, args.timeout, sup.poll)
                except Restarted as r:
                    print(f"episode {i}: run {run} ended: {r} died and was restarted; a new run follows", flush=True)
                    sup.note_run(run, driver.runs[run].received["action"])
                    sup.event("run_ended", str(r), run=run)
                    run += 1
                    sup.wait_back(r.children)
                    continue
                sup.note_run(run, log.received["action"])
                run += 1
                break
            else:
                raise UpError(f"episode {i}: {MAX_RUNS_PER_EPISODE} runs in a row ended by restarts")
            rec = episode_record(P, start, steps_of(log), log.done.reason)
            records.append(rec)
            n_steps += len(rec["steps"]) - 1
            print(f"episode {i}: degree {rec['curve']['degree']}, {len(rec['steps']) - 1} steps, "
                  f"e_bar {rec['e_bar']:.3f} m, {rec['reason']}", flush=True)
        loop_s = time.perf_counter() - t_loop
        infos = service_infos(session, keys)
        driver.close()
    finally:
        watch.close()
        session.close()
        if sup.events:
            (out / "supervision.json").write_text(json.dumps({"restarts": sup.restarts(), "events": sup.events}, indent=1))
    return records, infos, loop_s, n_steps


def write_outputs(args, out: Path, records, infos, loop_s, n_steps, endpoint, external, t_start) -> None:
    """metrics.json, run.json, the plots, table.txt; prints the table."""
    metrics_doc = {"episodes": records, "summary": summary(records)}
    (out / "metrics.json").write_text(json.dumps(metrics_doc, indent=1))
    run_doc = {
        "koi_version": koi.services.__version__, "git_revision": git_revision(), "seed": args.seed,
        "args": vars(args), "router": endpoint, "router_started": not external, "services": infos, "python": platform.python_version(),
        "host": platform.node(), "started": t_start, "wall_s": time.time() - t_start,
        "loop_s": loop_s, "steps": n_steps, "steps_per_s": n_steps / loop_s if loop_s > 0 else None,
    }
    (out / "run.json").write_text(json.dumps(run_doc, indent=1, default=str))
    if not args.no_plots:
        for i, rec in enumerate(records):
            plot_episode(rec, out / f"episode_{i:03d}.png")
    text = table(records)
    (out / "table.txt").write_text(text + "\n")
    print()
    print(text)
    print(f"\n{n_steps} steps in {loop_s:.2f} s over Zenoh; outputs in {out}/")


DEFAULT_COMPOSE = Path(koi.services.__file__).resolve().parent.parent / "deploy" / "compose.yaml"
"""The lab's compose file next to the source tree (an install from a checkout); KOI_COMPOSE_FILE
or --compose-file name another (the image sets KOI_COMPOSE_FILE)."""


def compose_file(args) -> Path:
    """--compose-file, else $KOI_COMPOSE_FILE, else the source tree's deploy/compose.yaml, else the
    working folder's (a missing file is `compose.load`'s error)."""
    given = args.compose_file or os.environ.get("KOI_COMPOSE_FILE")
    if given:
        return Path(given)
    return DEFAULT_COMPOSE if DEFAULT_COMPOSE.is_file() else Path("deploy/compose.yaml")


def compose_env(args, out: Path) -> dict[str, str]:
    """The compose file's variables for this run: free ports, DIR/secrets, the recordings' folder,
    and with --sim the sim profile's knobs from koi up's flags (with --compose / --box only those
    flags that were given)."""
    env = {"KOI_SECRETS_DIR": str((out / "secrets").resolve()), "KOI_ROUTER_PORT": str(args.port or procs.free_port()),
           "KOI_ROUTER_TLS_PORT": str(procs.free_port()), "KOI_EMULATOR_PORT": str(procs.free_port()),
           "KOI_RECORDINGS": str((out / "recordings").resolve()), "KOI_RUNS": str((out / "runs").resolve()),
           "KOI_LOG": args.log_level.lower()}
    given = {"KOI_MODEL": args.model and str(Path(args.model).resolve()),
             "KOI_FISH_MODEL": args.fish_model and str(Path(args.fish_model).resolve()),
             "KOI_POLICY": args.policy if args.policy in ("los", "mpc") else str(Path(args.policy).resolve()),
             "KOI_CAMERA_SIZE": args.camera_size}
    if args.sim:
        tracker = args.camera == "tracker"
        env.update({"KOI_ENGINE": args.engine, "KOI_MODEL": given["KOI_MODEL"] or "",
                    "KOI_FISH_MODEL": given["KOI_FISH_MODEL"] or "", "KOI_POLICY": given["KOI_POLICY"],
                    "KOI_SIM_CLOCK": "realtime" if args.realtime else "lockstep",
                    "KOI_SIM_CAMERA": "off" if args.camera_off else "model",
                    "KOI_GUIDANCE_CLOCK": "step" if tracker else "pose",  # the tracker's poses carry no step number
                    "KOI_CAMERA_SIZE": args.camera_size or "640x360",
                    "KOI_RECORDINGS": str(out.resolve())})  # --record: DIR/session.mcap
    else:
        if args.policy == "los":
            del given["KOI_POLICY"]
        env.update({k: v for k, v in given.items() if v})
        if args.engine != "surrogate":
            env["KOI_ENGINE"] = args.engine
    return env


@dataclass
class Lab:
    """The lab's processes for one `koi up`, as the compose file declares them: the profile's
    services (`compose.LocalService`, after `open_lab` / `connect_to`), where the task setter
    connects, and the secrets when it runs with the lab's security."""

    path: Path
    profile: str
    services: list
    endpoints: list[str]
    secrets: Path | None  # the throwaway secrets (DIR/secrets) when the lab runs with its security


def plan_lab(args, out: Path) -> Lab:
    """The compose file's processes for koi up's flags (see run_lab); secrets written to
    DIR/secrets when secure. Raises UpError (a port in use) or compose.ComposeError / OSError."""
    from koi.services.secrets.make import make
    from koi.services.up.compose import ComposeError, connect_to, load, local_services, open_lab, profile_services, profiles

    path = compose_file(args)
    profile = args.compose or ("camera" if args.camera == "tracker" else "sim")
    secure = bool(args.compose) or args.secure
    env = compose_env(args, out)
    port, tls_port = int(env["KOI_ROUTER_PORT"]), int(env["KOI_ROUTER_TLS_PORT"])
    if not args.connect and procs.port_in_use(port):
        raise UpError(f"port {port} on 127.0.0.1 is in use (choose another with --port, or 0 for a free one)")
    doc = load(path, dict(os.environ, **env))
    if profile not in profiles(doc):
        raise ComposeError(f"{path}: no profile {profile!r} (it has: {', '.join(profiles(doc))})")
    names = profile_services(doc, profile)
    if args.sim and not args.record:
        names = [n for n in names if n != "record"]
    if secure:
        make(out / "secrets", force=True)
    for d in () if args.sim else ("recordings", "runs"):
        (out / d).mkdir(exist_ok=True)
    services = local_services(doc, names, path.resolve().parent, out / "compose")
    if not secure:
        services = open_lab(services, port, tls_port)
    endpoints = list(args.connect) if args.connect else [f"tcp/127.0.0.1:{port}"]
    if args.connect:
        services = connect_to(services, endpoints)
    return Lab(path, profile, services, endpoints, (out / "secrets").resolve() if secure else None)


def start_lab(args, lab: Lab, log_dir: Path, children: list) -> argparse.Namespace:
    """Start the lab's processes (appended to `children` as they start, so the caller can stop
    them whatever happens), each with koi up's shared flags and `--instance up-<service>`, waiting
    for each one's listening port; the task setter's identity in the environment. Returns the
    task setter's session flags."""
    if lab.secrets:
        os.environ["KOI_SECRETS"] = str(lab.secrets)  # the task setter's own identity
    else:
        os.environ.pop("KOI_SECRETS", None)  # an open lab: the router must not ask for passwords
    passed = (["--config", args.config] if args.config else []) + [x for item in args.cfg for x in ("--cfg", item)]
    for svc in lab.services:
        command = svc.argv + passed
        if svc.service == "router":
            command += [x for e in args.listen or [] for x in ("--listen", e)]
            command += ["--instance", args.instance or instance_of("router")]
        else:  # --mode is the services' (the router is a router)
            command += (["--mode", args.mode] if args.mode else []) + ["--instance", instance_of(svc.name)]
        child = procs.start(svc.name, "koi.services.cli", command, log_dir, svc.env)
        children.append(child)
        for p in svc.listens():  # the next service may connect at once (compose would restart it)
            procs.wait_port(child, p, 10.0)
    return argparse.Namespace(config=args.config, mode="client", connect=lab.endpoints, listen=None, cfg=args.cfg,
                              identity="task" if lab.secrets else None)


def run_lab(args, out: Path, episodes_plan, argv: list[str]) -> int:
    """The lab's processes as the compose file declares them, started here as local processes
    (`koi.services.up.compose`), then the episodes through them as the task setter, and the usual
    outputs. --compose PROFILE / --box: the profile as written, with throwaway secrets in
    DIR/secrets. --sim: the sim profile (the camera profile with --camera tracker), its recorder
    only with --record, open (`compose.open_lab`) unless --secure, on a router that runs already
    with --connect (`compose.connect_to`)."""
    from koi.services.up.compose import ComposeError

    try:
        lab = plan_lab(args, out)
    except (UpError, ComposeError, OSError) as exc:
        print(f"koi up: error: {exc}", file=sys.stderr)
        return 2
    children = []
    t_start = time.time()
    try:
        ns = start_lab(args, lab, out / "logs", children)
        alive = tuple(s.service for s in lab.services if s.service in ALIVE_SERVICES)
        records, infos, loop_s, n_steps = drive(args, ns, children, out, episodes_plan, alive,
                                                service_of={s.name: s.service for s in lab.services})
    except UpError as exc:
        print(f"koi up: error: {exc}", file=sys.stderr)
        return 1
    except FlagError:
        return 2
    finally:
        procs.stop_all(children)
    print(f"compose profile {lab.profile} ({lab.path}{'' if lab.secrets else ', open'}): "
          + ", ".join(f"{s.name} (koi {' '.join(s.argv[:1])})" for s in lab.services))
    write_outputs(args, out, records, infos, loop_s, n_steps, lab.endpoints[0], bool(args.connect), t_start)
    if args.box:
        return box_report(args, out, records)
    if args.camera == "tracker" and not args.no_compare:
        return compare_with_truth(argv, out, records)
    return 0


def box_report(args, out: Path, records: list[dict]) -> int:
    """After the box: the latency chain and the poses' sources from its recording, then the same
    episodes on the direct loop (`koi up --sim --engine physics --realtime --camera-off`), both
    Table 2s; box.json."""
    from koi.services.up.box import chain, text

    doc = chain(sorted((out / "recordings").glob("*.mcap")))
    if args.no_compare:
        (out / "box.json").write_text(json.dumps(doc, indent=1))
        print(text(doc))
        return 0
    cmd = [sys.executable, "-m", "koi.services.cli", "up", "--sim", "--engine", "physics", "--realtime", "--camera-off",
           "--episodes", str(args.episodes), "--curve", args.curve, "--seed", str(args.seed), "--no-plots",
           "--timeout", str(args.timeout), "--out", str(out / "direct")]
    if args.path:
        cmd += ["--path", args.path]
    print("\nthe same episodes on the direct loop: koi up " + " ".join(cmd[4:]), flush=True)
    r = procs.run(cmd)
    if r.returncode != 0:
        print(f"koi up: error: the direct run failed:\n{r.stderr.strip()}", file=sys.stderr)
        return 1
    ref = json.loads((out / "direct" / "metrics.json").read_text())["episodes"]
    a, b = summary(records)["by_degree"], summary(ref)["by_degree"]
    report = beside("Table 2, the lab in a box (camera, tracker, radio, firmware) beside the direct loop", records, ref,
                    "box", "direct") + "\n" + text(doc)
    (out / "table.txt").write_text((out / "table.txt").read_text() + "\n" + report + "\n")
    doc["table2"] = {"box": a, "direct": b}
    (out / "box.json").write_text(json.dumps(doc, indent=1))
    print(report)
    return 0


def _interrupt(signum, _frame):
    """SIGTERM and SIGHUP stop koi up as Ctrl-C does: its children are stopped on the way out."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)
    if args.box:
        if args.compose not in (None, "box"):
            ap.error("--box is the compose file's box profile: no other --compose")
        args.compose = "box"
    if not args.sim and not args.compose:
        ap.error("give --sim (everything in simulation) or --compose PROFILE (a deploy/compose.yaml profile's services)")
    try:
        fish_model_for(args.engine, args.fish_model)  # fail here, not in the sim's log
    except FishModelError as exc:
        print(f"koi up: error: {exc}", file=sys.stderr)
        return 2
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if not 0 <= args.port <= 65535:
        ap.error(f"--port {args.port}: a TCP port is 0 (a free one) to 65535")
    if not args.timeout > 0:
        ap.error(f"--timeout {args.timeout}: must be a positive number of seconds")
    if args.policy not in ("los", "mpc") and not Path(args.policy).is_file():
        ap.error(f"--policy {args.policy}: no such file (give los, mpc, or a policy.pt / policy.onnx)")
    prepared = plan_and_folder(args, "koi up", f"runs/{datetime.now().strftime('%Y%m%d-%H%M%S')}")
    if prepared is None:
        return 2
    episodes_plan, out = prepared
    if args.compose and (args.connect or args.secure):
        ap.error("--compose starts the compose file's own router (with the lab's access control): no --connect or --secure")
    if args.secure and args.connect:
        ap.error("--secure starts its own router with the lab's access control: it cannot use --connect")
    return run_lab(args, out, episodes_plan, sys.argv[1:] if argv is None else list(argv))


def beside(title: str, records: list[dict], ref: list[dict], left: str, right: str) -> str:
    """Table 2 of two runs of the same episodes, degree by degree: e_bar / e_max / k_o."""
    a, b = summary(records)["by_degree"], summary(ref)["by_degree"]
    lines = [f"{title}: e_bar / e_max / k_o"]
    for deg in a:
        x, y = a[deg], b.get(deg)
        other = f"{y['e_bar']:.3f} / {y['e_max']:.3f} / {y['k_o']:.1f}" if y else "-"
        lines.append(f"  degree {deg:>2}: {left} {x['e_bar']:.3f} / {x['e_max']:.3f} / {x['k_o']:.1f}   {right} {other}")
    return "\n".join(lines)


def compare_with_truth(argv: list[str], out: Path, records: list[dict]) -> int:
    """The same episodes again with the sim's truth as the pose (`--realtime --camera-off`, no
    tracker), as its own koi up in out/truth/, and Table 2 of both side by side."""
    skip = {"--camera", "--camera-size", "--out", "--port"}
    rest, i = [], 0
    while i < len(argv):
        a = argv[i]
        name = a.split("=")[0]
        if name in skip:
            i += 1 if "=" in a else 2
            continue
        if name not in ("--no-compare", "--camera-off", "--realtime"):
            rest.append(a)
        i += 1
    cmd = [sys.executable, "-m", "koi.services.cli", "up", *rest, "--realtime", "--camera-off", "--no-compare",
           "--out", str(out / "truth")]
    print("\nthe same episodes on the sim's truth (no camera): koi up " + " ".join(cmd[4:]), flush=True)
    r = procs.run(cmd)
    if r.returncode != 0:
        print(f"koi up: error: the comparison run failed:\n{r.stderr.strip()}", file=sys.stderr)
        return 1
    ref = json.loads((out / "truth" / "metrics.json").read_text())["episodes"]
    text = beside("Table 2, tracker (synthetic camera) beside the truth", records, ref, "tracker", "truth")
    (out / "table.txt").write_text((out / "table.txt").read_text() + "\n" + text + "\n")
    print(text)
    return 0
