"""The radio's port: a network far end that comes up later is waited for at start; a refused one
with no wait, or a device that is not there, fails at once with a message naming the URL."""

import socket
import threading
import time

import pytest

from koi.services.radio.port import Port, PortError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_socket_far_end_that_starts_later_is_waited_for():
    p = free_port()
    got = []

    def far_end():
        time.sleep(0.6)  # the emulator's container starts after the radio's
        with socket.socket() as srv:
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(("127.0.0.1", p))
            srv.listen(1)
            conn, _ = srv.accept()
            with conn:
                got.append(conn.recv(16))

    t = threading.Thread(target=far_end, daemon=True)
    t.start()
    t0 = time.monotonic()
    port = Port(f"socket://127.0.0.1:{p}", 57600, start_wait=5.0)
    try:
        assert time.monotonic() - t0 >= 0.5
        assert port.write(b"\x00abc\x00")
        t.join(3)
        assert got and got[0].startswith(b"\x00abc")
    finally:
        port.close()


def test_a_refused_socket_without_a_wait_and_a_missing_device_fail_at_once():
    url = f"socket://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(PortError, match=f"cannot open {url}"):
        Port(url, 57600)
    with pytest.raises(PortError, match=r"retried for 0.3 s"):
        Port(url, 57600, start_wait=0.3)
    with pytest.raises(PortError, match="cannot open /dev/koi-no-such-tty"):
        Port("/dev/koi-no-such-tty", 57600, start_wait=5.0)  # a device is not waited for
    assert time.monotonic() - t0 < 4.0
