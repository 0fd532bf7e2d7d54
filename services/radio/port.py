"""A serial port behind a URL (pyserial: `/dev/ttyUSB0`, a pty or a symlink to one, `loop://`,
`socket://host:port`, `rfc2217://...`; and Koi's `listen://host:port`, the far end of a
`socket://` link: it listens for one TCP connection at a time, which is how the firmware emulator
sits in its own container, since a pty cannot cross containers) that survives the device going away: a reader thread
reads what comes, splits it into frames' chunks (`frames.Deframer`) and hands them on; when the
port fails it is closed and reopened with backoff (0.1 s doubling to 2 s), and the owner is told
once when it is lost and once when it is back."""

from __future__ import annotations

import threading
import time
from typing import Callable

import serial

from koi.services.radio.frames import Deframer

BACKOFF = (0.1, 2.0)
NETWORK = ("socket://", "rfc2217://")
"""URLs whose far end may come up after this end (another container): the first open waits for it."""


class PortError(RuntimeError):
    """A port that cannot be opened at start; the text names the URL and the reason."""


class Port:
    def __init__(self, url: str, baud: int, on_chunk: Callable[[bytes | None, float], None] = lambda c, t: None,
                 on_state: Callable[[str, str], None] = lambda state, why: None, start_wait: float = 0.0):
        """Open the port (PortError if that fails) and start reading; `on_chunk` and `on_state`
        may be set later (a service opens the port before its bus session, to fail early).
        `start_wait`: seconds a network URL (socket://, rfc2217://) is retried, with the backoff,
        before the first open fails (its far end may start later); a device opens at once or fails."""
        self.url, self.baud = url, baud
        self.on_chunk, self.on_state = on_chunk, on_state
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.ser = self._first_open(start_wait if url.startswith(NETWORK) else 0.0)
        self.up = True
        self.bytes_out = 0
        self._thread = threading.Thread(target=self._read_loop, daemon=True, name="radio-port")
        self._thread.start()

    def _first_open(self, wait: float):
        """The first open must work (a wrong device is an error, not a retry), but a network far end
        gets `wait` seconds to come up."""
        deadline = time.monotonic() + wait
        delay = BACKOFF[0]
        while True:
            try:
                return self._open()
            except PortError as exc:
                if time.monotonic() + delay > deadline:
                    raise PortError(f"{exc} (retried for {wait:g} s)" if wait > 0 else str(exc)) from None
                time.sleep(delay)
                delay = min(delay * 2, BACKOFF[1])

    def _open(self):
        if self.url.startswith("listen://"):
            return ListenLink(self.url)
        try:
            return serial.serial_for_url(self.url, baudrate=self.baud, timeout=0.05, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortError(f"cannot open {self.url}: {exc}") from None

    def write(self, data: bytes) -> bool:
        """Write the bytes (whole); False if the port is down (the frame is lost, as on a radio)."""
        with self._lock:
            ser = self.ser if self.up else None
            if ser is None:
                return False
            try:
                ser.write(data)
                ser.flush()
                self.bytes_out += len(data)
                return True
            except (serial.SerialException, OSError) as exc:
                self._lost(str(exc))
                return False

    def _lost(self, why: str) -> None:
        if self.up:
            self.up = False
            try:
                self.ser.close()
            except Exception:
                pass
            self.on_state("lost", why)

    def _read_loop(self) -> None:
        deframer = Deframer()
        delay = BACKOFF[0]
        while not self._stop.is_set():
            if not self.up:
                if self._stop.wait(delay):
                    return
                try:
                    ser = self._open()
                except PortError:
                    delay = min(delay * 2, BACKOFF[1])
                    continue
                with self._lock:
                    self.ser, self.up = ser, True
                deframer = Deframer()  # bytes before the first 0x00 after opening are not a frame
                delay = BACKOFF[0]
                self.on_state("back", self.url)
                continue
            try:  # one byte (or the 50 ms timeout), then whatever else is already there: no batching delay
                data = self.ser.read(1)
                if data and self.ser.in_waiting:
                    data += self.ser.read(self.ser.in_waiting)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                with self._lock:
                    self._lost(str(exc))
                continue
            if data:
                now = time.monotonic()
                for chunk in deframer.feed(data):
                    self.on_chunk(chunk, now)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        with self._lock:
            try:
                self.ser.close()
            except Exception:
                pass


class ListenLink:
    """`listen://host:port`: a TCP server that takes one connection at a time and reads and
    writes it like a serial port (pyserial's read / in_waiting / write / flush / close). With no
    one connected, reads return nothing after the timeout and writes are dropped (a radio with no
    receiver); a peer that hangs up is dropped and the next one accepted."""

    def __init__(self, url: str, timeout: float = 0.05):
        import socket

        host, sep, port = url[len("listen://"):].rpartition(":")
        if not sep or not port.isdigit():
            raise PortError(f"cannot open {url}: expected listen://HOST:PORT")
        self.timeout = timeout
        try:
            self.server = socket.create_server((host or "0.0.0.0", int(port)), reuse_port=False)
        except OSError as exc:
            raise PortError(f"cannot open {url}: {exc.strerror or exc}") from None
        self.server.settimeout(timeout)
        self.peer = None

    def _accept(self) -> bool:
        import socket

        if self.peer is not None:
            return True
        try:
            self.peer, _ = self.server.accept()
        except (socket.timeout, BlockingIOError):
            return False
        self.peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.peer.settimeout(self.timeout)
        return True

    def _drop(self) -> None:
        try:
            self.peer.close()
        except Exception:
            pass
        self.peer = None

    def read(self, n: int = 1) -> bytes:
        import socket

        if not self._accept():
            return b""
        try:
            data = self.peer.recv(n)
        except socket.timeout:
            return b""
        except OSError:
            data = b""
        if not data:
            self._drop()  # the gateway hung up: wait for the next
        return data

    @property
    def in_waiting(self) -> int:
        import fcntl
        import struct
        import termios

        if self.peer is None:
            return 0
        try:
            return struct.unpack("i", fcntl.ioctl(self.peer.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0]
        except OSError:
            return 0

    def write(self, data: bytes) -> int:
        if self.peer is None:
            return 0
        try:
            self.peer.sendall(data)
        except OSError:
            self._drop()
        return len(data)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.peer is not None:
            self._drop()
        self.server.close()


def serve(port: Port, node, on_chunk: Callable[[bytes | None, float], None]) -> None:
    """Run a port inside a service: its chunks go to `on_chunk(chunk, t)` on the node's loop, its
    losses and returns are logged there once each, and it closes with the node."""

    def on_state(state: str, why: str) -> None:
        if state == "lost":
            node.log.warning("serial port lost (%s): reopening with backoff", why)
        else:
            node.log.info("serial port back: %s", why)

    port.on_chunk = lambda chunk, t: node.call_soon(on_chunk, chunk, t)
    port.on_state = lambda state, why: node.call_soon(on_state, state, why)
    node.at_close(port.close)
