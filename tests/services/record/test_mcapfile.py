"""The reader on complete, truncated, corrupted and foreign files; export to Foxglove JSON and CSV
against the schemas defined in proto/."""

import json
import time

import jsonschema
import pytest
from mcap.reader import make_reader

from koi.proto import Action, Keys, Obs, Path, PolicyUpdate, Pose, Reset, encode
from koi.proto.schemas import schema
from koi.services.record.export import export_csv, export_foxglove
from koi.services.record.mcapfile import McapSink, Recording, RecordingError
from koi.services.record.recover import recover

KEYS = Keys()
T0 = 1_700_000_000.0


def sample_messages():
    return [
        ("koi/fish1/path", "path", Path("fish1", "p1", [[0.3, 1.0], [2.7, 1.0]], seq=1)),
        ("koi/fish1/reset", "reset", Reset("fish1", 1, 0.3, 0.9, 0.0, seq=1)),
        ("koi/fish1/pose", "pose", Pose("fish1", 1, T0, 0.3, 0.9, 0.0, "sim", k=0, run=1, t=0.0)),
        ("koi/fish1/obs", "obs", Obs("fish1", 1, 0, T0, 0, 0.0, 0.1, 0.0, 0.2, 0.0, False, None, "p1", seq=1)),
        ("koi/fish1/action", "action", Action("fish1", 1, 0, T0, 4, 0.18, "los/1", seq=1)),
        ("koi/policy/fish1", "policy", PolicyUpdate("fish1", "v1", "onnx", "ab" * 32, b"\x00\x01\xff", T0, "t")),
    ]


def write_file(path, n_poses=200, chunk_seconds=0.5):
    sink = McapSink(path, KEYS, chunk_seconds=chunk_seconds)
    sink.metadata("koi.session", {"prefix": "koi", "paths": {"p1": [[0.3, 1.0], [2.7, 1.0]]}})
    sink.attach("surrogate.json", b'{"schema": 1}', "application/json")
    msgs = sample_messages()
    for i, (key, _, msg) in enumerate(msgs):
        sink.add(key, encode(msg), int((T0 + i * 0.01) * 1e9), int(T0 * 1e9))
    for i in range(n_poses):
        p = Pose("fish1", i + 2, T0 + 1 + i * 0.04, 0.3 + i * 0.001, 0.9, 0.0, "sim", run=1)
        sink.add("koi/fish1/pose", encode(p), int((T0 + 1 + i * 0.04) * 1e9), int(p.stamp * 1e9), p.seq)
    sink.close()
    return msgs


def test_round_trip_every_type(tmp_path):
    f = tmp_path / "a.mcap"
    msgs = write_file(f, n_poses=0)
    rec = Recording(f)
    assert rec.has_footer and not rec.truncated
    got = list(rec.messages())
    assert [(m.topic, m.type) for m in got] == [(k, t) for k, t, _ in msgs]
    for m, (_, _, msg) in zip(got, msgs):
        assert m.payload == encode(msg) and m.decode() == msg
    assert rec.session()["paths"] == {"p1": [[0.3, 1.0], [2.7, 1.0]]}
    assert rec.attachments[0].name == "surrogate.json"
    with open(f, "rb") as fh:  # the official reader sees a summary with every channel
        summary = make_reader(fh).get_summary()
    assert summary is not None and len(summary.channels) == 6
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}


def test_key_and_time_filters(tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=50)
    rec = Recording(f)
    assert all(m.topic == "koi/fish1/pose" for m in rec.messages("koi/*/pose"))
    assert len(list(rec.messages(["koi/*/path", "koi/*/reset"]))) == 2
    mid = list(rec.messages(start=T0 + 1.2, end=T0 + 1.6))
    assert mid and all(T0 + 1.2 <= m.log_time <= T0 + 1.6 for m in mid)
    with pytest.raises(RecordingError, match="bad key expression"):
        list(rec.messages("koi/**/**/#"))


def test_truncated_file_reads_partially_and_recovers(tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=2000, chunk_seconds=0.0)  # a chunk per message: many cut points
    full = len(list(Recording(f).messages()))
    data = f.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec = Recording(cut)
    assert rec.truncated and not rec.has_footer and rec.problem
    part = list(rec.messages())
    assert 0.3 * full < len(part) < 0.9 * full  # the summary and index at the end are gone too
    fixed = tmp_path / "fixed.mcap"
    n, _ = recover(cut, fixed)
    assert n == len(part)
    again = Recording(fixed)
    assert again.has_footer and not again.truncated and len(list(again.messages())) == n
    with open(fixed, "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count == n


def test_corrupted_file_stops_at_the_damage(tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=2000, chunk_seconds=0.0)
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = b"\xff" * 64
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    t = time.monotonic()
    rec = Recording(bad)
    n = len(list(rec.messages()))
    assert time.monotonic() - t < 10
    assert rec.truncated and rec.problem and 0 < n < 2006


@pytest.mark.parametrize("content,words", [(b"", "not an MCAP file"), (b"hello world, not mcap", "not an MCAP file"),
                                           (b"\x89MCAP0\r\n" + b"\x00" * 3, None)])
def test_not_mcap_or_empty(tmp_path, content, words):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    if words:
        with pytest.raises(RecordingError, match=words):
            Recording(f)
    else:
        rec = Recording(f)
        assert rec.truncated and list(rec.messages()) == []


def test_missing_file_and_foreign_encoding(tmp_path):
    with pytest.raises(RecordingError, match="cannot read"):
        Recording(tmp_path / "missing.mcap")
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=3)
    fox = tmp_path / "fox.mcap"
    export_foxglove(Recording(f), fox)
    with pytest.raises(RecordingError, match="message encoding 'json'"):
        Recording(fox)


def test_foxglove_export_validates_against_proto_schemas(tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=5)
    fox = tmp_path / "fox.mcap"
    n = export_foxglove(Recording(f), fox)
    assert n == (6 + 5) + 2 + 6 + 1  # Koi's messages, tf and the tank, a PoseInFrame per pose, the path's scene
    seen = set()
    with open(fox, "rb") as fh:
        reader = make_reader(fh)
        for sch, ch, msg in reader.iter_messages():
            assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
            if sch.name.startswith("foxglove."):
                continue  # tested against Foxglove's schemas below
            kind = sch.name.split(".", 1)[1]
            body = json.loads(msg.data)
            jsonschema.validate(body, schema(kind, json_form=True))  # the definitions in proto/, not the data
            seen.add(kind)
    assert seen == {"path", "reset", "pose", "obs", "action", "policy"}
    bad = {"schema": 1, "fish": "f", "run": "x", "k": 0, "stamp": 0, "m": 9, "u": 0.0, "policy": "p"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema("action", json_form=True))


def test_foxglove_well_known_types_validate_against_foxglove_schemas(tmp_path):
    """The fish as a PoseInFrame in the tank frame, the tank and path as scene lines, time as
    {sec, nsec}: each message valid under Foxglove's published JSON Schemas (a verbatim copy whose
    digests are checked), and a layout file beside the export."""
    import hashlib
    import math
    from importlib import resources

    d = resources.files("koi.services.record").joinpath("foxglove_schemas")
    for line in d.joinpath("SHA256SUMS").read_text().splitlines():
        digest, name = line.split()
        assert hashlib.sha256(d.joinpath(name).read_bytes()).hexdigest() == digest, name
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=5)
    fox = tmp_path / "fox.mcap"
    export_foxglove(Recording(f), fox)
    by_topic: dict = {}
    with open(fox, "rb") as fh:
        for sch, ch, msg in make_reader(fh).iter_messages():
            if sch is not None and sch.name.startswith("foxglove."):
                body = json.loads(msg.data)
                jsonschema.validate(body, json.loads(sch.data))
                assert sch.data == d.joinpath(sch.name.split(".")[1] + ".json").read_bytes()
                by_topic.setdefault(ch.topic, []).append(body)
    assert set(by_topic) == {"foxglove/tf", "foxglove/scene", "foxglove/fish1/pose"}
    poses = by_topic["foxglove/fish1/pose"]
    assert len(poses) == 6 and all(p["frame_id"] == "tank" for p in poses)
    first = poses[0]
    assert first["timestamp"] == {"sec": int(T0), "nsec": 0} and first["pose"]["position"] == {"x": 0.3, "y": 0.9, "z": 0.0}
    q = first["pose"]["orientation"]
    assert math.isclose(q["w"] ** 2 + q["z"] ** 2, 1.0)
    tank, path = by_topic["foxglove/scene"]
    assert tank["entities"][0]["id"] == "tank" and tank["entities"][0]["lines"][0]["type"] == 1
    outline = [(p["x"], p["y"]) for p in tank["entities"][0]["lines"][0]["points"]]
    assert outline == [(0, 0), (3.0, 0), (3.0, 2.0), (0, 2.0)]
    strip = path["entities"][0]["lines"][0]
    assert strip["type"] == 0 and strip["points"][0] == {"x": 0.3, "y": 1.0, "z": 0.0}
    assert strip["points"][-1] == {"x": 2.7, "y": 1.0, "z": 0.0}
    layout = json.loads((tmp_path / "fox.layout.json").read_text())
    assert layout["configById"]["3D!koi"]["followTf"] == "tank"
    assert "foxglove/fish1/pose" in layout["configById"]["3D!koi"]["topics"]
    for bad in ({**first, "timestamp": {"sec": 1.5, "nsec": 0}}, {**first, "frame_id": 3}):
        with pytest.raises(jsonschema.ValidationError):  # the schemas are strict enough to fail
            jsonschema.validate(bad, json.loads(d.joinpath("PoseInFrame.json").read_bytes()))


def test_csv_export(tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, n_poses=5)
    counts = export_csv(Recording(f), tmp_path / "csv")
    assert counts["koi/fish1/pose"] == 6
    lines = (tmp_path / "csv" / "koi.fish1.pose.csv").read_text().splitlines()
    assert lines[0].startswith("log_time,publish_time,schema,fish,seq,stamp,x,y,yaw,source") and len(lines) == 7
    assert "[[0.3, 1.0], [2.7, 1.0]]" in (tmp_path / "csv" / "koi.fish1.path.csv").read_text()


def test_every_message_type_has_a_schema():
    assert schema("info")["required"][:3] == ["schema", "service", "instance"]
    assert schema("policy")["properties"]["blob"] == {"x-msgpack": "bin"}
    assert schema("policy", json_form=True)["properties"]["blob"]["contentEncoding"] == "base64"
