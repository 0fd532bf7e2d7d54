"""Files from other recorders (the `mcap` library's plain Writer: no Koi channel metadata, schemaless
or jsonschema channels, another prefix), `koi info`, and what every reading tool does with a
truncated, empty or non-MCAP file."""

import json
import subprocess
import sys

import pytest
from mcap.writer import Writer

from koi.proto import Action, Pose, Reset, encode
from koi.services.record.info import info
from koi.services.record.mcapfile import Recording
from tests.services.record.test_mcapfile import T0, write_file


def foreign_file(path, prefix="lab/tank2", schemaless=True):
    """A session written by someone else's recorder: topic = key, msgpack payloads, nothing of Koi's."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone-else")
        schema = 0 if schemaless else w.register_schema("pose", "jsonschema", b'{"type": "object"}')
        chans = {t: w.register_channel(f"{prefix}/fishA/{t}", "msgpack", schema if t == "pose" else 0)
                 for t in ("reset", "pose", "action")}
        other = w.register_channel("/camera/info", "json", 0)
        w.add_message(chans["reset"], log_time=int(T0 * 1e9), data=encode(Reset("fishA", 7, 1.0, 1.0, 0.0)),
                      publish_time=int(T0 * 1e9))
        for i in range(25):
            t = int((T0 + 0.04 * i) * 1e9)
            w.add_message(chans["pose"], log_time=t, data=encode(Pose("fishA", i + 1, T0 + 0.04 * i, 1.0 + 0.01 * i,
                                                                       1.0, 0.0, "tracker")), publish_time=t)
            if i % 12 == 0:
                w.add_message(chans["action"], log_time=t + 1000, publish_time=t + 1000,
                              data=encode(Action("fishA", 7, i // 12, T0 + 0.04 * i, 3, 0.0, "los/1")))
        w.add_message(other, log_time=int(T0 * 1e9), data=b"{}", publish_time=int(T0 * 1e9))
        w.finish()


@pytest.mark.parametrize("schemaless", [True, False])
def test_a_foreign_recorders_file_is_typed_by_its_keys(tmp_path, schemaless):
    f = tmp_path / "foreign.mcap"
    foreign_file(f, schemaless=schemaless)
    rec = Recording(f)
    assert rec.prefix == "lab/tank2" and rec.indexed
    poses = [m.decode() for m in rec.messages("lab/tank2/*/pose")]
    assert len(poses) == 25 and poses[0].source == "tracker"
    assert {m.type for m in rec.messages()} == {"reset", "pose", "action"}
    assert any("other message encodings" in w for w in rec.warnings)
    doc = info(rec)
    assert doc["runs"] == [{"fish": "fishA", "run": 7, "actions": 3}]
    assert doc["messages"]["lab/tank2/fishA/pose"] == 25


def test_a_file_with_no_koi_keys_says_so(tmp_path):
    f = tmp_path / "none.mcap"
    with open(f, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("/tf", "msgpack", 0)
        w.add_message(ch, log_time=1, data=b"\x80", publish_time=1)
        w.finish()
    rec = Recording(f)
    assert any("no Koi keys" in w for w in rec.warnings)


def koi(*args):
    return subprocess.run([sys.executable, "-m", "koi.services.cli", *args], capture_output=True, text=True, timeout=60)


def test_koi_info(tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=50)
    p = koi("info", str(f), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["state"] == "complete" and doc["indexed"] is True
    assert doc["messages"]["koi/fish1/pose"] == 51 and doc["messages"]["koi/fish1/reset"] == 1
    assert doc["duration_s"] == pytest.approx(1 + 49 * 0.04, abs=1e-6)
    assert doc["runs"] == [{"fish": "fish1", "run": 1, "actions": 1}]
    assert doc["attachments"] == [{"name": "surrogate.json", "media_type": "application/json", "bytes": 13}]
    p = koi("info", str(f))
    assert p.returncode == 0 and "koi/fish1/pose" in p.stdout and "duration" in p.stdout


@pytest.mark.parametrize("tool", [["info"], ["report"], ["export", "--format", "csv", "-o", "OUT"], ["recover"],
                                  ["experiment", "--out", "OUT", "--from"]])
def test_every_reader_on_bad_and_truncated_files(tmp_path, tool):
    def cmd(path):
        args = [a.replace("OUT", str(tmp_path / "o")) for a in tool]
        return (args + [str(path)]) if tool[-1] == "--from" else ([args[0], str(path)] + args[1:])

    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "text.mcap"
    text.write_text("not a recording")
    for bad, words in ((empty, "empty file"), (text, "bad magic")):
        p = koi(*cmd(bad))
        assert p.returncode == 2 and words in p.stderr and "Traceback" not in p.stderr, (tool, p.stderr)
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=400, chunk_seconds=0.0)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    p = koi(*cmd(cut))
    if tool == ["recover"]:  # the repair itself: says what it found and wrote
        assert p.returncode == 0 and "truncated" in p.stdout and Recording(cut).has_footer
    else:
        assert "truncated" in p.stderr and "koi recover" in p.stderr and "Traceback" not in p.stderr, (tool, p.stderr)
