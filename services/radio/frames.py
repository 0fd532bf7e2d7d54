"""The serial frame format of the radio link (version 1), pure: no I/O.

services/radio/README.md specifies it to the byte, with worked examples. A decoded frame is
`version u8 | type u8 | flags u8 | seq u16 | body | [tag 8] | crc u16`, little-endian, the tag the
first 8 bytes of HMAC-SHA256(key, bytes 0 .. end of body) when flags bit 0 is set, the CRC
CRC-16/MCRF4XX over every byte before it. On the wire each frame is COBS-encoded and followed by
one 0x00. A receiver checks, in this order, and the first failure names the reason: cobs,
length, crc, version, flags, type (valid for the direction), type_length (length for the type and
flags), tag (signed iff the receiver has a key, and the tag right), seq (with a key: 1 <= d <=
32767 after the last accepted, resync after silence), range (the fields' values).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass
from pathlib import Path

from koi.proto.messages import FISH_STATES, GATEWAY_STATES  # noqa: F401 (the frames' state numbers index these)

VERSION = 1
FLAG_SIGNED = 0x01
COMMAND, HEARTBEAT, ACK, TELEMETRY = 0x01, 0x02, 0x81, 0x82
BODY_LENGTH = {COMMAND: 6, HEARTBEAT: 1, ACK: 5, TELEMETRY: 7}
TO_FISH = frozenset({COMMAND, HEARTBEAT})
"""Frame types the gateway sends and the fish accepts."""
TO_GATEWAY = frozenset({ACK, TELEMETRY})
"""Frame types the fish sends and the gateway accepts."""
HEADER_LENGTH, TAG_LENGTH, CRC_LENGTH = 5, 8, 2
MIN_FRAME = HEADER_LENGTH + CRC_LENGTH
MAX_FRAME = HEADER_LENGTH + max(BODY_LENGTH.values()) + TAG_LENGTH + CRC_LENGTH
MAX_CHUNK = 64
"""A received chunk (COBS-encoded, between two 0x00) longer than this is one bad frame."""
MODE_SWIM, MODE_STOP, MODE_STRAIGHT = 0, 1, 2
M_NONE = 0xFF
"""The `m` of a COMMAND that carries no action (modes stop and straight)."""
U_MAX_MRAD = 1000
# HEARTBEAT `state` 0, 1, 2 are GATEWAY_STATES[0..2]; TELEMETRY `state` 0, 1, 2 are FISH_STATES[0..2]
# (2: stopped by its own link timeout): the names the bus carries (koi.proto.messages)
SEQ_WINDOW = 32767
RESYNC_S = 2.5
"""A keyed receiver that accepted nothing for this long (or since start) takes the next valid
frame whatever its seq."""
REASONS = ("cobs", "length", "crc", "version", "flags", "type", "type_length", "tag", "seq", "range")
"""Why a frame is rejected, in the order of the checks."""
KEY_BYTES = (16, 64)


class FrameError(ValueError):
    """A rejected frame: `reason` is one of REASONS, the text says more."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class KeyFileError(ValueError):
    """A key file that cannot be used; the text names the file and the problem."""


# --- bodies ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """Gateway to fish: step `k` (mod 65536), action `m` (0..6, M_NONE), u in mrad, `mode` 0/1/2."""

    k: int
    m: int
    u_mrad: int
    mode: int = MODE_SWIM
    TYPE = COMMAND
    FORMAT = "<HBhB"

    def fields(self):
        return (self.k, self.m, self.u_mrad, self.mode)

    def check(self) -> None:
        if not (0 <= self.m <= 6 or self.m == M_NONE):
            raise FrameError("range", f"COMMAND m {self.m} is not 0..6 or 0xFF")
        if abs(self.u_mrad) > U_MAX_MRAD:
            raise FrameError("range", f"COMMAND u {self.u_mrad} mrad is beyond +-{U_MAX_MRAD}")
        if self.mode not in (MODE_SWIM, MODE_STOP, MODE_STRAIGHT):
            raise FrameError("range", f"COMMAND mode {self.mode} is not 0, 1 or 2")
        if self.mode != MODE_SWIM and (self.m != M_NONE or self.u_mrad != 0):
            raise FrameError("range", f"COMMAND mode {self.mode} must carry m 0xFF and u 0")


@dataclass(frozen=True)
class Heartbeat:
    """Gateway to fish: the gateway's `state` (0 armed, 1 failsafe, 2 disarmed)."""

    state: int
    TYPE = HEARTBEAT
    FORMAT = "<B"

    def fields(self):
        return (self.state,)

    def check(self) -> None:
        if not 0 <= self.state <= 2:
            raise FrameError("range", f"HEARTBEAT state {self.state} is not 0, 1 or 2")


@dataclass(frozen=True)
class Ack:
    """Fish to gateway: the seq of the COMMAND accepted, the u (mrad) and mode it applies now."""

    acked_seq: int
    u_mrad: int
    mode: int
    TYPE = ACK
    FORMAT = "<HhB"

    def fields(self):
        return (self.acked_seq, self.u_mrad, self.mode)

    def check(self) -> None:
        if abs(self.u_mrad) > U_MAX_MRAD:
            raise FrameError("range", f"ACK u {self.u_mrad} mrad is beyond +-{U_MAX_MRAD}")
        if self.mode not in (MODE_SWIM, MODE_STOP, MODE_STRAIGHT):
            raise FrameError("range", f"ACK mode {self.mode} is not 0, 1 or 2")


@dataclass(frozen=True)
class Telemetry:
    """Fish to gateway: battery (mV), state (0 swimming, 1 stopped, 2 stopped by its link timeout),
    frames accepted and rejected (mod 65536)."""

    battery_mv: int
    state: int
    rx_ok: int
    rx_bad: int
    TYPE = TELEMETRY
    FORMAT = "<HBHH"

    def fields(self):
        return (self.battery_mv, self.state, self.rx_ok, self.rx_bad)

    def check(self) -> None:
        if not 0 <= self.state <= 2:
            raise FrameError("range", f"TELEMETRY state {self.state} is not 0, 1 or 2")


BODIES = {cls.TYPE: cls for cls in (Command, Heartbeat, Ack, Telemetry)}


@dataclass(frozen=True)
class Frame:
    """A decoded, accepted frame."""

    type: int
    seq: int
    body: Command | Heartbeat | Ack | Telemetry
    signed: bool


# --- units ----------------------------------------------------------------------------------------
def u_to_mrad(u: float) -> int:
    """u (rad) as the wire's mrad: 1000 u rounded half away from zero; |u| <= 1 rad."""
    x = 1000.0 * float(u)
    if not math.isfinite(x):
        raise ValueError(f"u {u} is not finite")
    mrad = int(math.copysign(math.floor(abs(x) + 0.5), x))
    if abs(mrad) > U_MAX_MRAD:
        raise ValueError(f"u {u} rad is beyond +-{U_MAX_MRAD / 1000} rad")
    return mrad


def k_wire(k: int) -> int:
    """An action's k on the wire: k mod 65536."""
    return int(k) % 65536


# --- CRC and COBS ---------------------------------------------------------------------------------
def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


def crc16_mcrf4xx(data: bytes) -> int:
    """CRC-16/MCRF4XX: poly 0x1021 reflected (0x8408), init 0xFFFF, reflected in and out, xorout 0
    (check value 0x6F91 for b"123456789")."""
    c = 0xFFFF
    table = _CRC_TABLE
    for b in data:
        c = (c >> 8) ^ table[(c ^ b) & 0xFF]
    return c


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing (Cheshire and Baker): no 0x00 in the output. A block of 254
    non-zero bytes (code 0xFF) that ends the data is not followed by an empty block."""
    out = bytearray([0])
    code_at, code = 0, 1
    n = len(data)
    for i, b in enumerate(data):
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF and i + 1 < n:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """The inverse of cobs_encode; raises FrameError("cobs") for a malformed block."""
    out = bytearray()
    i, n = 0, len(data)
    if n == 0:
        raise FrameError("cobs", "empty")
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError("cobs", f"a zero byte at {i}")
        end = i + code
        if end > n:
            raise FrameError("cobs", f"block at {i} runs past the end")
        block = data[i + 1:end]
        if 0 in block:
            raise FrameError("cobs", "a zero byte inside a block")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --- frames ---------------------------------------------------------------------------------------
def tag_of(key: bytes, signed_part: bytes) -> bytes:
    return hmac.new(key, signed_part, hashlib.sha256).digest()[:TAG_LENGTH]


def encode(body, seq: int, key: bytes | None = None) -> bytes:
    """The decoded frame (header, body, tag if keyed, CRC) of `body` with sequence number `seq`."""
    body.check()
    flags = FLAG_SIGNED if key else 0
    data = struct.pack("<BBBH", VERSION, body.TYPE, flags, seq % 65536) + struct.pack(body.FORMAT, *body.fields())
    if key:
        data += tag_of(key, data)
    return data + struct.pack("<H", crc16_mcrf4xx(data))


def to_wire(frame: bytes) -> bytes:
    """A decoded frame as it goes on the wire: COBS, then one 0x00."""
    return cobs_encode(frame) + b"\x00"


def check_frame(chunk: bytes, accept: frozenset, key: bytes | None) -> Frame:
    """Decode and check a received chunk (COBS-encoded, without its 0x00) up to the tag: cobs,
    length, crc, version, flags, type, type_length, tag. The seq and range checks follow in
    `Receiver.accept`. Raises FrameError naming the first failure."""
    if len(chunk) > MAX_CHUNK:
        raise FrameError("length", f"{len(chunk)}-byte chunk is over {MAX_CHUNK}")
    data = cobs_decode(chunk)
    if not MIN_FRAME <= len(data) <= MAX_FRAME:
        raise FrameError("length", f"{len(data)} bytes (a frame has {MIN_FRAME}..{MAX_FRAME})")
    (crc,) = struct.unpack_from("<H", data, len(data) - CRC_LENGTH)
    if crc16_mcrf4xx(data[:-CRC_LENGTH]) != crc:
        raise FrameError("crc", f"0x{crc:04x} is not 0x{crc16_mcrf4xx(data[:-CRC_LENGTH]):04x}")
    version, ftype, flags, seq = struct.unpack_from("<BBBH", data)
    if version != VERSION:
        raise FrameError("version", f"{version} (this is version {VERSION})")
    if flags & ~FLAG_SIGNED:
        raise FrameError("flags", f"0x{flags:02x} has bits 1-7 set")
    if ftype not in accept:
        raise FrameError("type", f"0x{ftype:02x} is not a type this end accepts")
    signed = bool(flags & FLAG_SIGNED)
    n_body = BODY_LENGTH[ftype]
    if len(data) != HEADER_LENGTH + n_body + (TAG_LENGTH if signed else 0) + CRC_LENGTH:
        raise FrameError("type_length", f"{len(data)} bytes for type 0x{ftype:02x}{' signed' if signed else ''}")
    body_end = HEADER_LENGTH + n_body
    if key is not None and not signed:
        raise FrameError("tag", "unsigned frame, and this receiver has a key")
    if key is None and signed:
        raise FrameError("tag", "signed frame, and this receiver has no key")
    if signed and not hmac.compare_digest(data[body_end:body_end + TAG_LENGTH], tag_of(key, data[:body_end])):
        raise FrameError("tag", "wrong tag")
    cls = BODIES[ftype]
    body = cls(*struct.unpack_from(cls.FORMAT, data, HEADER_LENGTH))
    return Frame(ftype, seq, body, signed)


class Receiver:
    """One end's receiving side: the checks in order, the seq window with a key, counters.

    `accept(chunk, now)` returns the Frame or raises FrameError; `rx_ok` and `rx_bad` (and
    `bad[reason]`) count what it saw. With a key, d = (seq - last accepted) mod 65536 must be in
    1..32767, except right after start or RESYNC_S seconds of nothing accepted: then any valid
    frame is taken whatever its seq (`resyncs` counts those, the first one at start included)."""

    def __init__(self, accept: frozenset, key: bytes | None = None):
        self.types, self.key = accept, key
        self.last_seq: int | None = None
        self.last_at: float | None = None
        self.rx_ok = self.rx_bad = 0
        self.resyncs = 0
        self.bad: dict[str, int] = {r: 0 for r in REASONS}

    def accept(self, chunk: bytes, now: float) -> Frame:
        try:
            frame = check_frame(chunk, self.types, self.key)
            resync = False
            if self.key is not None:
                if self.last_seq is None or self.last_at is None or now - self.last_at >= RESYNC_S:
                    resync = True
                else:
                    d = (frame.seq - self.last_seq) % 65536
                    if not 1 <= d <= SEQ_WINDOW:
                        raise FrameError("seq", f"{frame.seq} after {self.last_seq} (d = {d})")
            frame.body.check()
        except FrameError as exc:
            self.rx_bad += 1
            self.bad[exc.reason] += 1
            raise
        if resync:
            self.resyncs += 1
        self.last_seq, self.last_at = frame.seq, now
        self.rx_ok += 1
        return frame

    def bad_frame(self, reason: str) -> None:
        """Count a frame rejected before it reached `accept` (an oversize chunk)."""
        self.rx_bad += 1
        self.bad[reason] += 1


class Deframer:
    """Splits a received byte stream into chunks at every 0x00. Bytes before the first 0x00 after
    the port opened are discarded uncounted (a frame cut by the opening); empty chunks are ignored;
    a chunk over MAX_CHUNK bytes comes out as None (one bad frame) without being kept whole."""

    def __init__(self):
        self.synced = False
        self.buf = bytearray()
        self.oversize = False

    def feed(self, data: bytes) -> list[bytes | None]:
        out: list[bytes | None] = []
        data = bytes(data)
        start = 0
        while True:
            i = data.find(b"\x00", start)
            if i < 0:
                self._keep(data[start:])
                return out
            self._keep(data[start:i])
            if self.synced:
                if self.oversize:
                    out.append(None)
                elif self.buf:
                    out.append(bytes(self.buf))
            self.synced = True
            self.buf.clear()
            self.oversize = False
            start = i + 1

    def _keep(self, part: bytes) -> None:
        if self.oversize or not part:
            return
        if len(self.buf) + len(part) > MAX_CHUNK:
            self.oversize = True
            self.buf.clear()
        else:
            self.buf += part


class SeqCounter:
    """A sender's sequence numbers: a random start, then +1 per frame written, mod 65536."""

    def __init__(self, start: int | None = None):
        import secrets

        self.next = secrets.randbelow(65536) if start is None else start % 65536

    def take(self) -> int:
        seq, self.next = self.next, (self.next + 1) % 65536
        return seq


def load_key(path: str | Path) -> bytes:
    """A key file's raw bytes (16-64 of them, not decoded or stripped)."""
    try:
        key = Path(path).read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the key ({exc.strerror})") from None
    lo, hi = KEY_BYTES
    if not lo <= len(key) <= hi:
        raise KeyFileError(f"{path}: a key has {lo} to {hi} bytes, this file has {len(key)}")
    return key
