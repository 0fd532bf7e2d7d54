"""Fuzz targets: one per decoder of outside input, each calling the decoder the services call and
letting through only the decoder's documented error. Used by the seeded property-based tests
(tests/fuzz/test_fuzz.py, hypothesis) and by the coverage-guided benchmark (bench/fuzz_bench.py,
atheris). A target returns normally or raises its decoder's error type; anything else is a bug.
"""

from __future__ import annotations

import os
import tempfile

import msgpack

from koi.proto import MESSAGE_TYPES, DecodeError, decode, encode
from koi.services.guidance import buspath
from koi.services.guidance.pathfile import PathFileError
from koi.services.guidance.pathfile import load as load_path
from koi.services.radio import frames as radio
from koi.services.record.mcapfile import Recording, RecordingError
from koi.services.sim.fishmodel import FishModel, FishModelError
from koi.services.sim.surrogate import ModelError, SurrogateModel

_DIR = tempfile.mkdtemp(prefix="koi-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)


def _file(data: bytes, name: str) -> str:
    path = os.path.join(_DIR, name)
    with open(path, "wb") as f:
        f.write(data)
    return path


def message(type_name: str):
    """decode(type_name, data): DecodeError only; a decoded path must then pass or fail guidance's
    bus rule with BusPathError only; whatever decodes must encode again (the wire is symmetric)."""

    def target(data: bytes) -> None:
        try:
            msg = decode(type_name, data)
        except DecodeError:
            return
        if type_name in ("path", "task"):
            try:
                buspath.check(msg.control_points)
            except buspath.BusPathError:
                pass
        encode(msg)

    target.__name__ = f"decode_{type_name}"
    return target


def mcap(data: bytes) -> None:
    """The MCAP reader: RecordingError at open; reading every message never raises."""
    path = _file(data, "f.mcap")
    try:
        rec = Recording(path)
    except RecordingError:
        return
    for m in rec.messages():
        if m.type:
            try:
                m.decode()
            except DecodeError:
                pass
    rec.time_range()
    rec.session()


def surrogate_model(data: bytes) -> None:
    try:
        SurrogateModel.load(_file(data, "surrogate.json"))
    except ModelError:
        pass


def fish_model(data: bytes) -> None:
    try:
        FishModel.load(_file(data, "fish.json"))
    except FishModelError:
        pass


def path_file(data: bytes) -> None:
    try:
        P = load_path(_file(data, "path.json"))
    except PathFileError:
        return
    try:
        buspath.table(P)
    except buspath.BusPathError:
        pass


_FISH_RX = radio.Receiver(radio.TO_FISH, bytes(range(32)))
_GATEWAY_RX = radio.Receiver(radio.TO_GATEWAY, None)


def radio_frames(data: bytes) -> None:
    """The radio receivers (a keyed fish, an unkeyed gateway) on a byte stream: FrameError only."""
    for chunk in radio.Deframer().feed(b"\x00" + data + b"\x00"):
        for rx in (_FISH_RX, _GATEWAY_RX):
            if chunk is None:
                rx.bad_frame("length")
                continue
            try:
                rx.accept(chunk, 0.0)
            except radio.FrameError:
                pass


TARGETS = {f"decode_{t}": message(t) for t in MESSAGE_TYPES}
TARGETS["radio_frames"] = radio_frames
TARGETS.update({"mcap": mcap, "surrogate_model": surrogate_model, "fish_model": fish_model, "path_file": path_file})


def seeds() -> dict[str, list[bytes]]:
    """Valid inputs per target, for the fuzzers to mutate."""
    from importlib import resources

    from tests.services.record.test_mcapfile import sample_messages, write_file

    out: dict[str, list[bytes]] = {name: [] for name in TARGETS}
    for _key, kind, msg in sample_messages():
        out[f"decode_{kind}"].append(encode(msg))
    from koi.proto import Applied, Arm, Info, Task, Telemetry

    out["decode_info"].append(encode(Info("sim", "h-1", "0.1.0", {"a": 1}, {"rx.pose": 3}, {"run": 1})))
    out["decode_task"].append(encode(Task("fish1", "p", [[0.3, 1.0], [2.7, 1.0]], 1, 1.7e9, 4, 1.7e9)))
    out["decode_arm"] += [encode(Arm("fish1", 1.7e9, 1, 3)), encode(Arm("fish1", 1.7e9))]
    out["decode_telemetry"].append(encode(Telemetry("fish1", 1.7e9, 1, 9, 7.4, "swimming", 10, 1, "ok", "armed", 8,
                                                    0.0004, 0)))
    out["decode_applied"].append(encode(Applied("fish1", 1.7e9, 1, 9, 5, 0.35, 0)))
    out["decode_pose"].append(msgpack.packb({"schema": 1, "fish": "f", "seq": 1, "stamp": 0, "x": 1, "y": 1, "yaw": 0,
                                             "source": "sim"}))
    mc = os.path.join(_DIR, "seed.mcap")
    write_file(mc, n_poses=5)
    with open(mc, "rb") as f:
        out["mcap"].append(f.read())
    sim = resources.files("koi.services.sim")
    out["surrogate_model"].append(sim.joinpath("surrogate.json").read_bytes())
    out["fish_model"].append(sim.joinpath("physics_fish.json").read_bytes())
    out["path_file"] += [b'{"control_points": [[0.3, 1.0], [1.5, 1.6], [2.7, 1.0]]}', b"[[0, 0], [1, 1]]"]
    key = bytes(range(32))
    out["radio_frames"] += [radio.to_wire(radio.encode(radio.Command(5, 6, 350, 0), 1, key)),
                            radio.to_wire(radio.encode(radio.Heartbeat(0), 65535, key)),
                            radio.to_wire(radio.encode(radio.Ack(1, -90, 0), 7)),
                            radio.to_wire(radio.encode(radio.Telemetry(7400, 0, 10, 2), 8))]
    return out
