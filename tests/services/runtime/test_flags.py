"""The shared flags: log levels in any case (flag and KOI_LOG), Zenoh's short flags, ZENOH_CONFIG and
the precedence of config sources, ISO timestamps in log lines, and what --help says."""

import argparse
import json
import logging
import re
import subprocess
import sys

import pytest

from koi.services.runtime import flags


def parse(argv, mode="client"):
    ap = argparse.ArgumentParser()
    flags.add_zenoh_flags(ap, mode=mode)
    return ap.parse_args(argv)


def conf_value(conf, key):
    return json.loads(conf.get_json(key))


@pytest.mark.parametrize("text", ["debug", "DEBUG", "Info", "warning"])
def test_log_level_any_case(text, monkeypatch):
    assert parse(["--log-level", text]).log_level == text.upper()
    monkeypatch.setenv("KOI_LOG", text)
    assert parse([]).log_level == text.upper()


def test_bad_log_levels_are_refused(monkeypatch, capsys):
    with pytest.raises(SystemExit) as e:
        parse(["--log-level", "loud"])
    assert e.value.code == 2 and "not a log level" in capsys.readouterr().err
    monkeypatch.setenv("KOI_LOG", "loud")
    with pytest.raises(SystemExit) as e:
        parse([])
    assert e.value.code == 2 and "KOI_LOG" in capsys.readouterr().err


def test_koi_log_reaches_a_router_and_help_says_what_it_does():
    from koi.services.up.procs import free_port

    port = free_port()
    env = {"KOI_LOG": "debug", "PATH": "/usr/bin:/bin"}
    p = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "router", "-l", f"tcp/127.0.0.1:{port}"], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        assert "koi-router INFO up as" in line, line
    finally:
        p.terminate()
        _, err = p.communicate(timeout=20)
    assert p.returncode == 0 and "Traceback" not in err and "stopped" in err
    p = subprocess.run([sys.executable, "-m", "koi.services.cli", "router", "--help"], env=env,
                       capture_output=True, text=True, timeout=60)
    text = " ".join(p.stdout.split())
    assert p.returncode == 0 and "listening on tcp/127.0.0.1:7447 by default" in text
    assert "default: the config file's, else router" in text
    p = subprocess.run([sys.executable, "-m", "koi.services.cli", "status", "--connect", "tcp/127.0.0.1:1"],
                       env={**env, "KOI_LOG": "nonsense"}, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "KOI_LOG" in p.stderr and "Traceback" not in p.stderr


def test_short_flags_and_precedence(tmp_path, monkeypatch):
    env_file = tmp_path / "env.json5"
    env_file.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:7001"]}, scouting: {multicast: {enabled: false}}}')
    file = tmp_path / "file.json5"
    file.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7002"]}, scouting: {multicast: {enabled: false}}}')
    monkeypatch.setenv("ZENOH_CONFIG", str(env_file))
    a = parse([])
    conf = flags.zenoh_config(a)
    assert a.mode == "peer" and conf_value(conf, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    a = parse(["-c", str(file)])  # --config beats ZENOH_CONFIG
    conf = flags.zenoh_config(a)
    assert a.mode == "client" and conf_value(conf, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    a = parse(["-c", str(file), "-m", "peer", "-e", "tcp/127.0.0.1:7003", "-l", "tcp/127.0.0.1:7004"])
    conf = flags.zenoh_config(a)  # the flags beat the file
    assert conf_value(conf, "mode") == "peer"
    assert conf_value(conf, "connect/endpoints") == ["tcp/127.0.0.1:7003"]
    assert conf_value(conf, "listen/endpoints") == ["tcp/127.0.0.1:7004"]
    a = parse(["-m", "peer", "--cfg", 'mode:"client"'])  # --cfg beats the flags
    assert conf_value(flags.zenoh_config(a), "mode") == "client"
    monkeypatch.delenv("ZENOH_CONFIG")
    a = parse([])
    conf = flags.zenoh_config(a)
    assert a.mode == "client" and conf_value(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert conf_value(conf, "scouting/multicast/enabled") is False
    assert parse([], mode="router").default_mode == "router"


def test_a_bad_zenoh_config_env_names_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "missing.json5"))
    with pytest.raises(SystemExit):
        flags.zenoh_config(parse([]))
    assert "ZENOH_CONFIG" in capsys.readouterr().err


def test_unreachable_router_says_what_to_start(capsys):
    a = parse(["-e", "tcp/127.0.0.1:1", "--cfg", "connect/timeout_ms:300", "--cfg", "connect/exit_on_failure:true"])
    with pytest.raises(SystemExit) as e:
        flags.open_session(a)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "koi router --listen tcp/127.0.0.1:1" in err


def test_log_lines_carry_an_iso_date_with_milliseconds():
    fmt = flags._IsoFormatter("%(asctime)s koi-x %(levelname)s %(message)s")
    rec = logging.LogRecord("koi-x", logging.INFO, __file__, 1, "hello", None, None)
    rec.created, rec.msecs = 1765676421.123, 123.0
    line = fmt.format(rec)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z koi-x INFO hello", line), line
    assert line.startswith("2025-12-14T01:40:21.123Z")


def test_a_router_without_multicast_does_not_wait_to_scout(tmp_path, monkeypatch):
    """zenoh.open waits scouting/delay for scouted peers: 0 for a router with multicast off (Koi's
    default); zenoh's own when a file turns multicast on; a client keeps zenoh's."""
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    assert conf_value(flags.zenoh_config(parse([], mode="router")), "scouting/delay") == 0
    assert conf_value(flags.zenoh_config(parse([])), "scouting/delay") != 0
    file = tmp_path / "multicast.json5"
    file.write_text('{mode: "router", scouting: {multicast: {enabled: true}}}')
    assert conf_value(flags.zenoh_config(parse(["-c", str(file)], mode="router")), "scouting/delay") != 0
