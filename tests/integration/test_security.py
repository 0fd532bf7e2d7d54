"""The lab router's access control, against the real router with deploy/router.json5 and real
secrets: every check uses two sessions (a session receives its own denied put locally, so one
session proves nothing). The radio and the policy connect over the mutual-TLS listener."""

from __future__ import annotations

import argparse
import json
import time

import json5
import pytest
import zenoh

from koi.services.router.acl import render, router_config
from koi.services.runtime.flags import zenoh_config
from koi.services.secrets.make import make
from koi.services.up import procs

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
SETTLE = 0.6  # s for declarations to reach the router


class SecureLab:
    def __init__(self, tmp_path, monkeypatch):
        self.secrets = tmp_path / "secrets"
        make(self.secrets)
        monkeypatch.setenv("KOI_SECRETS", str(self.secrets))
        self.tcp, self.tls = procs.free_port(), procs.free_port()
        self.router = procs.start("router", "koi.services.router",
                                  ["--config", str(ROOT / "deploy" / "router.json5"), "--listen",
                                   f"tcp/127.0.0.1:{self.tcp}", "--listen", f"tls/127.0.0.1:{self.tls}"], tmp_path)
        procs.wait_port(self.router, self.tcp, 10.0)
        procs.wait_port(self.router, self.tls, 10.0)
        self.sessions: list[zenoh.Session] = []

    def session(self, identity: str | None, tls: bool = False, password: str | None = None) -> zenoh.Session:
        endpoint = f"tls/127.0.0.1:{self.tls}" if tls else f"tcp/127.0.0.1:{self.tcp}"
        ns = argparse.Namespace(config=None, mode="client", connect=[endpoint], listen=None, cfg=[], identity=identity)
        conf = zenoh_config(ns)
        if password is not None:
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        conf.insert_json5("connect/timeout_ms", "2000")
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s

    def close(self):
        for s in self.sessions:
            s.close()
        self.router.proc.terminate()
        self.router.proc.wait(5)


@pytest.fixture
def lab(tmp_path, monkeypatch):
    lab = SecureLab(tmp_path, monkeypatch)
    yield lab
    lab.close()


def listen(session, key) -> list:
    got: list = []
    session.declare_subscriber(key, lambda smp: got.append((str(smp.key_expr), smp.payload.to_bytes())))
    return got


def test_deploy_router_json5_is_the_acl_module_written_out():
    text = (ROOT / "deploy" / "router.json5").read_text()
    assert text == render()
    assert json5.loads(text) == router_config()
    zenoh.Config.from_file(str(ROOT / "deploy" / "router.json5"))  # zenoh reads it


def test_no_credentials_and_a_wrong_password_are_refused(lab):
    with pytest.raises(zenoh.ZError):
        lab.session(None)
    with pytest.raises(zenoh.ZError):
        lab.session("viewer", password="not-the-password")
    lab.session("viewer")  # the right one is let in


def test_only_the_policy_over_mutual_tls_moves_the_fish(lab):
    radio = lab.session("radio", tls=True)
    got = listen(radio, "koi/fish1/action")
    senders = {name: lab.session(name) for name in ("viewer", "task", "tracker", "trainer", "policy")}
    policy_tls = lab.session("policy", tls=True)
    time.sleep(SETTLE)
    for name, s in senders.items():
        s.put("koi/fish1/action", f"{name} over tcp".encode())
    policy_tls.put("koi/fish1/action", b"policy over tls")
    time.sleep(SETTLE)
    assert [p for _, p in got] == [b"policy over tls"]  # not even the policy's identity without its certificate


def test_only_the_task_setter_resets_and_arms(lab):
    sim = lab.session("sim")
    got = listen(sim, "koi/fish1/*")
    task, guidance, viewer = lab.session("task"), lab.session("guidance"), lab.session("viewer")
    time.sleep(SETTLE)
    for who in (guidance, viewer):
        who.put("koi/fish1/reset", b"not the task")
        who.put("koi/fish1/arm", b"not the task")
    guidance.put("koi/fish1/obs", b"guidance obs")
    task.put("koi/fish1/reset", b"task reset")
    task.put("koi/fish1/arm", b"task arm")
    time.sleep(SETTLE)
    assert sorted(got) == sorted([("koi/fish1/obs", b"guidance obs"), ("koi/fish1/reset", b"task reset"),
                                  ("koi/fish1/arm", b"task arm")])


def test_a_viewer_cannot_pass_for_a_service(lab):
    watcher = lab.session("record")
    tokens: list[str] = []
    watcher.liveliness().declare_subscriber("koi/svc/**", lambda smp: tokens.append(str(smp.key_expr)))
    viewer, policy = lab.session("viewer"), lab.session("policy", tls=True)
    time.sleep(SETTLE)
    viewer.liveliness().declare_token("koi/svc/policy/fake")
    policy.liveliness().declare_token("koi/svc/policy/real")
    time.sleep(SETTLE)
    assert {t for t in tokens if not t.startswith("koi/svc/router/")} == {"koi/svc/policy/real"}, tokens
    # and a replay may publish under replay/ only
    replay = lab.session("replay")
    got = listen(watcher, "replay/**")
    got_koi = listen(watcher, "koi/fish1/**")
    time.sleep(SETTLE)
    replay.put("replay/fish1/pose", b"replayed")
    replay.put("koi/fish1/pose", b"passing for the sim")
    time.sleep(SETTLE)
    assert got == [("replay/fish1/pose", b"replayed")] and got_koi == []


def test_identity_and_router_config_errors_are_clear(tmp_path, koi, monkeypatch):
    monkeypatch.delenv("KOI_SECRETS", raising=False)
    r = koi("status", "--identity", "viewer")
    assert r.returncode == 2 and "KOI_SECRETS" in r.stderr and "Traceback" not in r.stderr
    make(tmp_path / "s")
    monkeypatch.setenv("KOI_SECRETS", str(tmp_path / "s"))
    r = koi("status", "--identity", "nobody")
    assert r.returncode == 2 and "no such identity" in r.stderr and "viewer" in r.stderr
    monkeypatch.delenv("KOI_SECRETS")
    r = koi("router", "--config", str(ROOT / "deploy" / "router.json5"))
    assert r.returncode == 2 and "KOI_SECRETS" in r.stderr and "Traceback" not in r.stderr


def test_koi_up_secure_runs_the_lab_with_identities_and_gets_the_open_labs_results(tmp_path, koi):
    """`koi up --secure`: throwaway secrets, the lab's router config, every process with its
    identity (the policy over mutual TLS), recorded; the same metrics as the open lab, and the
    recording holds the policy's actions (so they passed the access control)."""
    import stat

    open_run = koi("up", "--sim", "--episodes", "2", "--seed", "4", "--out", str(tmp_path / "open"), "--no-plots")
    assert open_run.returncode == 0, open_run.stderr
    secure = koi("up", "--sim", "--secure", "--record", "--episodes", "2", "--seed", "4", "--out", str(tmp_path / "sec"),
                 "--no-plots")
    assert secure.returncode == 0, secure.stderr + secure.stdout
    metrics = [json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("open", "sec")]
    assert metrics[0] == metrics[1]
    secrets = tmp_path / "sec" / "secrets"
    assert stat.S_IMODE((secrets / "credentials.json").stat().st_mode) == 0o600
    log = (tmp_path / "sec" / "logs" / "policy.log").read_text()
    assert "to tls/127.0.0.1:" in log and "as identity policy" in log
    assert "as identity sim" in (tmp_path / "sec" / "logs" / "sim.log").read_text()
    r = koi("info", str(tmp_path / "sec" / "session.mcap"), "--json")
    counts = json.loads(r.stdout)["messages"]
    assert counts.get("koi/fish1/action", 0) >= 40 and counts.get("koi/fish1/obs", 0) >= 40
