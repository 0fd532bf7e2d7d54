"""The codec: round trips, unknown fields, missing and mistyped fields, garbage, oversize."""

import math

import msgpack
import pytest

from koi.proto import MAX_PAYLOAD_BYTES, Action, DecodeError, Info, Obs, Path, PolicyUpdate, Pose, Reset, decode, decode_any, encode

SAMPLES = {
    "pose": Pose("fish1", 7, 1.7e9, 1.25, 0.5, -3.0, "sim", k=3, run=2, t=1.5),
    "obs": Obs("fish1", 2, 3, 1.7e9, 1, 0.29, -0.05, 0.1, -0.2, 0.92, False, None, "p1", seq=4, s_left=1.25,
               pose_seq=41),
    "action": Action("fish1", 2, 3, 1.7e9, 6, 0.35, "los/1", seq=9),
    "path": Path("fish1", "p1", [[0.3, 1.0], [1.5, 1.8], [2.7, 1.0]]),
    "reset": Reset("fish1", 2, 0.3, 0.9, 0.1),
    "info": Info("sim", "h-1", "0.1.0", {"lockstep": True}, {"rx.action": 3}, {"k": 3}),
    "policy": PolicyUpdate("fish", "abc123", "onnx", "00" * 32, b"\x00\x01binary", 1.7e9, "trainer@h"),
}


def raw(name):
    return msgpack.unpackb(encode(SAMPLES[name]))


@pytest.mark.parametrize("name", SAMPLES)
def test_round_trip(name):
    """Every message type decodes to exactly what was encoded, with schema 1 on the wire."""
    payload = encode(SAMPLES[name])
    assert msgpack.unpackb(payload)["schema"] == 1
    assert decode(name, payload) == SAMPLES[name]


def test_optional_fields_may_be_absent_or_nil():
    body = raw("pose")
    del body["k"]
    body["run"] = None
    msg = decode("pose", msgpack.packb(body))
    assert msg.k is None and msg.run is None and msg.t == 1.5


def test_an_obs_without_s_left_decodes_and_a_negative_one_is_refused():
    body = raw("obs")
    del body["s_left"]  # a guidance that does not send it
    assert decode("obs", msgpack.packb(body)).s_left is None
    body["s_left"] = -0.01
    with pytest.raises(DecodeError, match=r"obs\.s_left: must be >= 0"):
        decode("obs", msgpack.packb(body))


def test_unknown_fields_are_ignored():
    body = raw("action")
    body["future_field"] = {"nested": [1, 2]}
    assert decode("action", msgpack.packb(body)) == SAMPLES["action"]


def test_int_accepted_where_a_real_is_expected():
    body = raw("reset")
    body["x"] = 1
    msg = decode("reset", msgpack.packb(body))
    assert msg.x == 1.0 and isinstance(msg.x, float)


@pytest.mark.parametrize("name,field", [("pose", "x"), ("obs", "done"), ("action", "m"), ("path", "control_points"),
                                        ("reset", "run"), ("obs", "reason")])
def test_missing_required_field_is_named(name, field):
    body = raw(name)
    del body[field]
    with pytest.raises(DecodeError, match=rf"{name}\.{field}: missing"):
        decode(name, msgpack.packb(body))


@pytest.mark.parametrize("name,field,value,words", [
    ("pose", "x", "1.0", "expected a number"),
    ("pose", "seq", 1.5, "expected an integer"),
    ("pose", "seq", True, "expected an integer"),
    ("obs", "done", 1, "expected a boolean"),
    ("obs", "path_id", 3, "expected a string"),
    ("pose", "yaw", math.nan, "must be finite"),
    ("pose", "x", None, "must not be nil"),
    ("pose", "source", "webcam", "not one of"),
    ("obs", "reason", "bored", "not one of"),
    ("obs", "t_a", 2, "must be 0 or 1"),
    ("action", "m", 7, r"must be in 0\.\.6"),
    ("path", "control_points", [[0, 0]], "at least 2 points"),
    ("policy", "blob", "text", "expected binary data"),
    ("policy", "format", "pickle", "not one of"),
    ("path", "control_points", [[0, 0], [1, "a"]], r"\[1\]: expected \[x, y\]"),
])
def test_mistyped_field_is_named(name, field, value, words):
    body = raw(name)
    body[field] = value
    with pytest.raises(DecodeError, match=rf"{name}\.{field}.*{words}"):
        decode(name, msgpack.packb(body))


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01\x02", b"not msgpack at all", msgpack.packb([1, 2]),
                                     msgpack.packb({1: 2}), msgpack.packb({"schema": "1"})])
def test_garbage_is_rejected(payload):
    with pytest.raises(DecodeError):
        decode("pose", payload)


def test_other_schema_version_is_rejected():
    body = raw("pose")
    body["schema"] = 2
    with pytest.raises(DecodeError, match="version 2 is not supported"):
        decode("pose", msgpack.packb(body))


def test_oversize_payload_is_rejected_unread():
    body = raw("path")
    body["control_points"] = [[0.0, 0.0]] * (MAX_PAYLOAD_BYTES // 9 + 10)
    payload = msgpack.packb(body)
    assert len(payload) > MAX_PAYLOAD_BYTES
    with pytest.raises(DecodeError, match="exceeds"):
        decode("path", payload)
    with pytest.raises(DecodeError, match="exceeds"):
        decode_any(payload)


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        encode({"schema": 1})


@pytest.mark.parametrize("bad", [float("inf"), float("-inf"), float("nan")])
def test_encoder_refuses_non_finite_reals(bad):
    """What the decoder refuses on the way in never goes out: a reset at 1e308 gives d = -inf."""
    from koi.proto import EncodeError, Obs, Path, Pose

    with pytest.raises(EncodeError, match="pose.x"):
        encode(Pose("fish1", 1, 0.0, bad, 1.0, 0.0, "sim"))
    with pytest.raises(EncodeError, match="obs.d"):
        encode(Obs("fish1", 1, 0, 0.0, 0, 0.1, bad, 0.0, 0.0, 0.0, False, None, "p"))
    with pytest.raises(EncodeError, match=r"path.control_points\[1\]\[0\]"):
        encode(Path("fish1", "p", [[0.0, 0.0], [bad, 1.0]]))


@pytest.mark.parametrize("schema,words", [(True, "not an integer"), (None, "not an integer"), (1.0, "not an integer"),
                                          (0, "version 0 is not supported")])
def test_a_schema_that_is_not_the_integer_1_is_named(schema, words):
    body = raw("action")
    body["schema"] = schema
    with pytest.raises(DecodeError, match=rf"action\.schema: .*{words}"):
        decode("action", msgpack.packb(body))


def test_missing_optional_fields_take_their_defaults_each_their_own():
    """A field left out gets its dataclass default; a mutable one (a factory's) is new per message."""
    body = raw("info")
    del body["counters"], body["state"]
    a, b = decode("info", msgpack.packb(body)), decode("info", msgpack.packb(body))
    assert a.counters == {} and a.state == {} and a.counters is not b.counters
    body = raw("pose")
    del body["k"], body["quality"]
    msg = decode("pose", msgpack.packb(body))
    assert msg.k is None and msg.quality is None and msg.t == 1.5


def test_a_failed_encoding_leaves_the_next_one_whole():
    """The encoder keeps one msgpack packer per thread: a message it cannot pack (a value msgpack
    has no type for) raises, and the next message's bytes are exactly its own, on any thread."""
    import threading

    want = {name: msgpack.packb(msgpack.unpackb(encode(msg)), use_bin_type=True) for name, msg in SAMPLES.items()}
    with pytest.raises(TypeError):
        encode(Info("sim", "h-1", "0.1.0", {"bad": object()}, {}, {}))
    assert {name: encode(msg) for name, msg in SAMPLES.items()} == want
    got, errors = [], []

    def worker():
        try:
            for _ in range(200):
                for name, msg in SAMPLES.items():
                    got.append(encode(msg) == want[name])
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(got) == 4 * 200 * len(SAMPLES) and all(got)
