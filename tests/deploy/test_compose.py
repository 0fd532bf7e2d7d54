"""deploy/compose.yaml: each profile's services as written down, valid for docker-compose, every
command a valid koi command line; the image; a profile started as local processes runs an episode."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from koi.services.up.compose import expand, load, local_services, profile_services, profiles

COMPOSE = Path(__file__).resolve().parents[2] / "deploy" / "compose.yaml"
DEPLOY = COMPOSE.parent
ROOT = DEPLOY.parent

ALWAYS = ["router", "guidance", "policy", "record"]
EXPECTED = {
    None: ALWAYS,
    "lab": ALWAYS + ["tracker", "radio"],
    "sim": ALWAYS + ["sim"],
    "camera": ALWAYS + ["sim-camera", "tracker-synthetic"],
    "box": ALWAYS + ["sim-truth", "tracker-synthetic", "emulator", "radio-box"],
    "train": ALWAYS + ["trainer"],
    "replay": ALWAYS + ["replay"],
}
"""What `docker compose --profile P up` starts (also written in compose.yaml's header and the README)."""


def test_each_profile_starts_the_services_written_down():
    doc = load(COMPOSE, {})
    assert profiles(doc) == ["lab", "sim", "camera", "box", "train", "replay"]
    for profile, names in EXPECTED.items():
        assert profile_services(doc, profile) == names, profile
    header = COMPOSE.read_text()
    for profile, names in EXPECTED.items():
        extra = " ".join(n for n in names if n not in ALWAYS)
        assert (f"#   {profile:<7} + {extra}" if profile else "#   (none)  " + " ".join(ALWAYS)) in header


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed")
def test_docker_compose_validates_every_profile_and_resolves_the_same_services():
    """docker-compose's own reading (its interpolation, anchors and merges): each profile is valid
    and, by the profile rule, starts the written-down services. (Debian's docker-compose 1.29 lists
    every service under `config --services` whatever the profile, so the rule is applied here to
    its resolved file; Compose v2's `--services` applies it itself.)"""
    for profile, names in EXPECTED.items():
        cmd = ["docker-compose", "-f", str(COMPOSE)] + (["--profile", profile] if profile else []) + ["config"]
        p = subprocess.run(cmd, capture_output=True, text=True)
        assert p.returncode == 0, (profile, p.stderr)
        resolved = yaml.safe_load(p.stdout)
        got = {n for n, s in resolved["services"].items() if not s.get("profiles") or profile in s["profiles"]}
        assert got == set(names), profile
        if profile is None:
            assert resolved["services"]["router"]["command"][-1] == "tls/0.0.0.0:7448"  # ${VAR:-x} as compose expands it


def test_every_command_is_a_valid_koi_command_line(tmp_path):
    """Each service's command (after the image's `koi` entry point) parses with that koi command's
    own parser, the container paths made local; every identity it names is a lab identity."""
    import importlib

    from koi.services.cli import COMMANDS
    from koi.services.secrets.identities import IDENTITIES

    doc = load(COMPOSE, {"KOI_SECRETS_DIR": str(tmp_path / "secrets")})
    names = list(doc["services"])
    for svc in local_services(doc, names, DEPLOY, tmp_path / "sandbox"):
        argv = svc.argv
        assert argv[0] in COMMANDS, svc.name
        module = importlib.import_module(COMMANDS[argv[0]][0])
        rest = argv[1:]
        if argv[:2] == ["radio", "emulate"]:
            module, rest = importlib.import_module("koi.services.radio.emulate"), argv[2:]
        args = module.parser().parse_args(rest)
        if svc.service == "router":  # the router reads $KOI_SECRETS for its dictionary and TLS files
            assert "--config" in argv and getattr(args, "identity", None) is None
        else:
            assert getattr(args, "identity", None) in IDENTITIES, svc.name
        assert svc.env["KOI_SECRETS"].startswith(str(tmp_path / "sandbox" / svc.name)), svc.name
    # the healthchecks: koi status --require <the service> as the container's own identity
    from koi.services.tools.status import parser as status_parser

    checked = 0
    for name, svc in doc["services"].items():
        hc = svc.get("healthcheck")
        if not hc:
            continue
        test = hc["test"]
        assert test[:3] == ["CMD", "koi", "status"], name
        args = status_parser().parse_args(test[3:])
        assert args.require and args.identity in IDENTITIES and "--identity" in svc["command"], name
        assert args.identity == svc["command"][svc["command"].index("--identity") + 1], name
        checked += 1
    assert checked == len(names) - 3  # all but the router, the trainer and the replay


def test_variables_expand_as_compose_does():
    env = {"A": "x", "EMPTY": ""}
    assert expand("${A:-d} ${B:-d} ${EMPTY:-d} ${EMPTY-d} $A $$", env) == "x d d  x $"
    with pytest.raises(ValueError, match=r"\$\{B\} is required"):
        expand("${B:?set B}", env)


def test_a_profile_started_as_local_processes_runs_an_episode(tmp_path, koi):
    """`koi up --compose sim`: the compose file's router (its access control and identities, with
    throwaway secrets), guidance, policy (mutual TLS), recorder and real-time sim as local
    processes, this test's koi up the task setter; the episode reaches the end of its path and
    the compose recorder wrote the session."""
    r = koi("up", "--compose", "sim", "--episodes", "1", "--curve", "line", "--out", str(tmp_path / "o"), "--no-plots",
            "--compose-file", str(COMPOSE), timeout=180)
    assert r.returncode == 0, r.stderr + r.stdout
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["episodes"][0]["reason"] == "end_of_path" and m["episodes"][0]["e_bar"] < 0.06
    assert f"compose profile sim ({COMPOSE}): router" in r.stdout
    assert "as identity policy" in (tmp_path / "o" / "logs" / "policy.log").read_text()
    info = koi("info", str(tmp_path / "o" / "recordings" / "session.mcap"), "--json")
    assert json.loads(info.stdout)["messages"].get("koi/fish1/action", 0) >= 15


def test_the_image_serves_learned_policies_with_the_cpu_torch():
    """The image installs the learning extras (a learned policy and a hot swap need torch and
    onnxruntime), torch from the CPU wheel index before anything else asks for it, and the
    versions of constraints.txt; the build context leaves the virtual environment out."""
    text = DEPLOY.joinpath("Dockerfile").read_text()
    run = " ".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    assert '".[learn]"' in run and "-c constraints.txt" in run and "COPY pyproject.toml README.md constraints.txt" in run
    cpu = run.index("--index-url https://download.pytorch.org/whl/cpu")
    assert cpu < run.index('".[learn]"') and '"torch==2.13.0"' in run
    ignored = ROOT.joinpath(".dockerignore").read_text().split()
    assert ".venv/" in ignored and "runs/" in ignored and ".git/" in ignored
    # the lab's secrets (koi secrets deploy/secrets) are in neither the image nor the repository
    assert "deploy/secrets/" in ignored and "deploy/secrets/" in ROOT.joinpath(".gitignore").read_text().split()


def test_the_lab_in_a_box_runs_through_camera_tracker_radio_and_firmware(tmp_path, koi):
    """`koi up --box`: the box profile's processes at 1280x720 in real time; the recording's poses
    are all the tracker's, telemetry and applied commands come from the radio and the emulator;
    Table 2 beside the direct loop and the latency chain are printed and in box.json. How many
    frames the tracker keeps up with and how long the chain takes depend on the machine (a
    loaded CI machine runs slower): their figures are the README's, measured by `koi up --box`
    on a quiet one; here the tracker must see most frames and every stage must have its samples."""
    try:
        r = koi("up", "--box", "--episodes", "1", "--curve", "line", "--out", str(tmp_path / "o"), "--no-plots",
                "--compose-file", str(COMPOSE), timeout=240)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"koi up --box took over 240 s; it printed:\n{exc.stdout}\n{exc.stderr}\n{log_tails(tmp_path / 'o')}")
    assert r.returncode == 0, r.stderr + r.stdout + log_tails(tmp_path / "o")
    doc = json.loads((tmp_path / "o" / "box.json").read_text())
    assert set(doc["pose_sources"]) == {"tracker"} and doc["truth_frames"] >= 150
    assert doc["telemetry"] >= 5 and doc["tracker_poses"] >= 0.5 * doc["truth_frames"]
    lat = doc["latency"]
    steps = ("capture_to_pose", "obs_to_action", "action_to_frame", "capture_to_frame")
    assert all(lat[stage]["n"] >= 15 and lat[stage]["p50_ms"] > 0 for stage in steps), lat
    assert lat["frame_to_ack"]["n"] >= 5 and lat["frame_to_ack"]["p50_ms"] > 0, lat  # one per telemetry message
    assert "box" in doc["table2"] and "direct" in doc["table2"]
    assert "latency chain" in r.stdout and "direct" in r.stdout
    info = json.loads(koi("info", str(tmp_path / "o" / "recordings" / "session.mcap"), "--json").stdout)
    assert info["messages"].get("koi/fish1/applied", 0) >= 15 and "emulator" in " ".join(info["services"])
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["episodes"][0]["reason"] == "end_of_path", log_tails(tmp_path / "o")


def log_tails(out, lines: int = 4) -> str:
    """The last lines of every service log under out/ (the services' counters are in their last
    line): what a failure's message should show."""
    parts = []
    for log in sorted(out.glob("**/logs/*.log")):
        tail = log.read_text(errors="replace").strip().splitlines()[-lines:]
        parts.append(f"--- {log.relative_to(out)}\n" + "\n".join(tail))
    return "\n".join(parts)


def test_an_open_lab_drops_the_security_and_nothing_else(tmp_path):
    """compose.open_lab: no --identity, the router without its access-control config and TLS
    listener, TLS connections to the TCP listener, no KOI_SECRETS; every other flag as written.
    compose.connect_to: no router, every service on the given endpoints."""
    from koi.services.up.compose import connect_to, open_lab

    env = {"KOI_SECRETS_DIR": str(tmp_path / "s"), "KOI_ROUTER_PORT": "7001", "KOI_ROUTER_TLS_PORT": "7002"}
    doc = load(COMPOSE, env)
    secure = local_services(doc, profile_services(doc, "sim"), DEPLOY, tmp_path / "sb")
    opened = {s.name: s for s in open_lab(secure, 7001, 7002)}
    assert opened["router"].argv == ["router", "--listen", "tcp/127.0.0.1:7001"]
    policy = opened["policy"].argv
    assert "--identity" not in policy and policy[policy.index("--connect") + 1] == "tcp/127.0.0.1:7001"
    assert policy[:3] == ["policy", "--policy", "los"] and "KOI_SECRETS" not in opened["policy"].env
    assert opened["sim"].argv == ["sim", "--engine", "surrogate", "--clock", "realtime", "--camera", "model", "--model",
                                  "", "--fish-model", "", "--connect", "tcp/127.0.0.1:7001"]
    secure_sim = next(s for s in secure if s.name == "sim").argv
    assert secure_sim[-4:] == ["--identity", "sim", "--connect", "tcp/127.0.0.1:7001"]
    moved = connect_to(list(opened.values()), ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"])
    assert [s.name for s in moved] == ["guidance", "policy", "record", "sim"]
    for svc in moved:
        assert [svc.argv[i + 1] for i, a in enumerate(svc.argv) if a == "--connect"] == ["tcp/10.0.0.1:7447",
                                                                                        "tcp/10.0.0.2:7447"]


def test_koi_up_sim_runs_the_processes_the_compose_file_declares(tmp_path, koi):
    """koi up --sim takes its processes and flags from the compose file: a copy whose guidance
    has a 5-step time limit ends the episode at step 5 by the time limit, and the guidance log
    names the flag koi up never passes by itself."""
    doc = yaml.safe_load(COMPOSE.read_text())
    doc["services"]["guidance"]["command"] += ["--k-max", "5"]
    copy = tmp_path / "deploy" / "compose.yaml"
    copy.parent.mkdir()
    copy.write_text(yaml.safe_dump(doc, sort_keys=False))
    (copy.parent / "router.json5").write_text((DEPLOY / "router.json5").read_text())
    r = koi("up", "--sim", "--episodes", "1", "--curve", "line", "--out", str(tmp_path / "o"), "--no-plots",
            "--compose-file", str(copy), timeout=120)
    assert r.returncode == 0, r.stderr + r.stdout
    ep = json.loads((tmp_path / "o" / "metrics.json").read_text())["episodes"][0]
    assert ep["reason"] == "time_limit" and len(ep["steps"]) - 1 == 5
    assert f"compose profile sim ({copy}, open): router (koi router), guidance" in r.stdout
    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["services"]["guidance"]["config"]["k_max"] == 5
