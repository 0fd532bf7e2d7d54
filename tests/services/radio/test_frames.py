"""The radio frame format, to the byte: the worked examples of services/radio/README.md checked
against independent COBS and CRC implementations (the `cobs` and `crc` packages), COBS edge cases,
every check in its order, the seq window and resync, the stream splitter."""

import struct

import pytest
from cobs import cobs as ref_cobs
from crc import Calculator, Configuration

from koi.services.radio import frames as F

KEY = bytes(range(32))
MCRF4XX = Calculator(Configuration(width=16, polynomial=0x1021, init_value=0xFFFF, final_xor_value=0x0000,
                                   reverse_input=True, reverse_output=True))
H = bytes.fromhex

EXAMPLES = [  # (body, seq, key, decoded, wire): services/radio/README.md
    (F.Command(5, 6, 350, 0), 1, None, "01 01 00 01 00 05 00 06 5e 01 00 1f dd",
     "03 01 01 02 01 02 05 04 06 5e 01 03 1f dd 00"),
    (F.Command(5, 2, -90, 0), 2, KEY, "01 01 01 02 00 05 00 02 a6 ff 00 17 2e 3b 45 69 b0 d2 78 33 95",
     "05 01 01 01 02 02 05 04 02 a6 ff 0b 17 2e 3b 45 69 b0 d2 78 33 95 00"),
    (F.Heartbeat(0), 65535, None, "01 02 00 ff ff 00 e0 23", "03 01 02 03 ff ff 03 e0 23 00"),
]


@pytest.mark.parametrize("body,seq,key,decoded,wire", EXAMPLES)
def test_worked_examples(body, seq, key, decoded, wire):
    frame = F.encode(body, seq, key)
    assert frame == H(decoded)
    assert F.to_wire(frame) == H(wire)
    # against independent implementations, so a symmetric bug cannot pass its own round trip
    assert MCRF4XX.checksum(frame[:-2]) == struct.unpack("<H", frame[-2:])[0]
    assert ref_cobs.encode(frame) + b"\x00" == H(wire)
    assert ref_cobs.decode(H(wire)[:-1]) == frame
    got = F.Receiver(F.TO_FISH, key).accept(H(wire)[:-1], now=0.0)
    assert got.body == body and got.seq == seq and got.signed == (key is not None)


def test_crc_check_value():
    assert F.crc16_mcrf4xx(b"123456789") == 0x6F91 == MCRF4XX.checksum(b"123456789")


@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00\x00", b"\x11\x00\x22", bytes(range(1, 254)),
                                  bytes(range(1, 255)), bytes([7]) * 254, bytes([7]) * 255, bytes([7]) * 600,
                                  bytes([7]) * 254 + b"\x00", b"\x00" + bytes([9]) * 254 + b"\x00" * 3,
                                  bytes(range(256)) * 3])
def test_cobs_edge_cases_match_the_reference(data):
    enc = F.cobs_encode(data)
    assert enc == ref_cobs.encode(data) and b"\x00" not in enc
    assert F.cobs_decode(enc) == data


@pytest.mark.parametrize("bad", [b"\x00", b"\x05\x01\x02", b"\x02\x00", b""])
def test_malformed_cobs_is_refused(bad):
    with pytest.raises(F.FrameError) as e:
        F.cobs_decode(bad)
    assert e.value.reason == "cobs"


def _wire_of(decoded: bytes) -> bytes:
    return F.cobs_encode(decoded)


def _recrc(decoded: bytes) -> bytes:
    body = decoded[:-2]
    return body + struct.pack("<H", F.crc16_mcrf4xx(body))


def test_every_check_in_its_order():
    """A frame broken in several ways is rejected for the first check it fails."""
    good = F.encode(F.Command(5, 6, 350, 0), 1)
    cases = []
    cases.append(("cobs", b"\x05\x01\x02"))
    cases.append(("length", _wire_of(good[:5])))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    cases.append(("crc", _wire_of(bytes(bad_crc))))
    v2 = bytearray(good)
    v2[0] = 2
    v2[2] = 0x80  # also bad flags, and a wrong type below: version is checked first
    cases.append(("version", _wire_of(_recrc(bytes(v2)))))
    fl = bytearray(good)
    fl[2] = 0x02
    fl[1] = 0x81
    cases.append(("flags", _wire_of(_recrc(bytes(fl)))))
    ty = bytearray(good)
    ty[1] = 0x81  # an ACK sent to the fish
    cases.append(("type", _wire_of(_recrc(bytes(ty)))))
    tl = good[:-3] + good[-2:]  # a byte short for a COMMAND
    cases.append(("type_length", _wire_of(_recrc(tl))))
    cases.append(("tag", _wire_of(F.encode(F.Command(5, 6, 350, 0), 1, KEY))))  # signed, no key here
    rng = F.encode(F.Command(5, 6, 350, 0), 1)
    rng = bytearray(rng)
    rng[7] = 9  # m = 9
    cases.append(("range", _wire_of(_recrc(bytes(rng)))))
    for reason, chunk in cases:
        rx = F.Receiver(F.TO_FISH, None)
        with pytest.raises(F.FrameError) as e:
            rx.accept(chunk, 0.0)
        assert e.value.reason == reason, (reason, str(e.value))
        assert rx.rx_bad == 1 and rx.bad[reason] == 1 and rx.rx_ok == 0
    assert list(F.REASONS) == [c[0] for c in cases[:8]] + ["seq", "range"]


def test_field_ranges():
    for body in (F.Command(1, 7, 0, 0), F.Command(1, 3, 1001, 0), F.Command(1, 3, 0, 3), F.Command(1, 3, 0, 1),
                 F.Command(1, 0xFF, 5, 2), F.Heartbeat(3)):
        with pytest.raises(F.FrameError) as e:
            F.encode(body, 1)
        assert e.value.reason == "range"
    F.encode(F.Command(1, 0xFF, 0, 1), 1)
    F.encode(F.Command(1, 0xFF, 0, 2), 1)


def test_keyed_receiver_rejects_unsigned_wrong_and_replayed_frames_and_resyncs():
    rx = F.Receiver(F.TO_FISH, KEY)
    wire = lambda body, seq, key=KEY: F.to_wire(F.encode(body, seq, key))[:-1]  # noqa: E731
    cmd = F.Command(1, 3, 0, 0)
    assert rx.accept(wire(cmd, 40000), 0.0).seq == 40000  # the first frame: any seq
    for chunk, reason in ((wire(cmd, 40001, None), "tag"), (wire(cmd, 40001, bytes(32)), "tag"),
                          (wire(cmd, 40000), "seq"), (wire(cmd, 39990), "seq"),
                          (wire(cmd, (40000 + 32768) % 65536), "seq")):
        with pytest.raises(F.FrameError) as e:
            rx.accept(chunk, 0.1)
        assert e.value.reason == reason
    assert rx.accept(wire(cmd, 40000 + 32767), 0.2).seq == (40000 + 32767) % 65536  # the far edge of the window
    assert rx.accept(wire(cmd, (40000 + 32767 + 5) % 65536), 0.3)  # wraps mod 65536
    # a sender that restarted (a random seq) is taken after 2.5 s of nothing accepted
    with pytest.raises(F.FrameError):
        rx.accept(wire(cmd, 100), 2.0)
    assert rx.accept(wire(cmd, 100), 0.3 + F.RESYNC_S).seq == 100 and rx.resyncs == 2  # at start, and now
    assert rx.rx_ok == 4 and rx.rx_bad == 6


def test_unkeyed_receiver_takes_any_seq():
    rx = F.Receiver(F.TO_GATEWAY, None)
    for seq in (7, 7, 3):
        rx.accept(F.to_wire(F.encode(F.Ack(seq, -90, 0), seq))[:-1], 0.0)
    assert rx.rx_ok == 3


def test_deframer_resyncs_after_garbage_and_bounds_oversize_chunks():
    d = F.Deframer()
    good = F.to_wire(F.encode(F.Heartbeat(0), 1))
    stream = b"\x17\x99\x01" + b"\x00" + b"\x00\x00" + good + bytes([5]) * 100 + b"\x00" + good
    chunks = []
    for i in range(0, len(stream), 7):  # in pieces, as a serial port delivers them
        chunks += d.feed(stream[i:i + 7])
    assert chunks == [good[:-1], None, good[:-1]]  # garbage before the first 0x00: dropped uncounted
    assert len(d.buf) == 0


def test_u_rounds_half_away_from_zero_and_k_wraps():
    assert [F.u_to_mrad(u) for u in (0.35, -0.09, 0.0005, -0.0005, 0.0004, -0.26, 1.0)] == [350, -90, 1, -1, 0, -260, 1000]
    with pytest.raises(ValueError):
        F.u_to_mrad(1.0006)
    assert F.k_wire(65541) == 5


def test_key_files(tmp_path):
    for n, ok in ((15, False), (16, True), (64, True), (65, False)):
        f = tmp_path / f"k{n}"
        f.write_bytes(b"\n" * n)  # raw bytes: a newline is key material, not stripped
        if ok:
            assert F.load_key(f) == b"\n" * n
        else:
            with pytest.raises(F.KeyFileError, match=f"has {n}"):
                F.load_key(f)


def test_seq_counter_starts_at_random_and_wraps():
    starts = {F.SeqCounter().next for _ in range(20)}
    assert len(starts) > 10
    c = F.SeqCounter(65535)
    assert [c.take(), c.take(), c.take()] == [65535, 0, 1]
