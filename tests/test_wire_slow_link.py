"""Zenoh sessions across a slow link (loopback through a rate-limiting TCP relay).

A Zenoh peer reads whole batches and closes a transport that delivers no complete batch within
its lease. With Zenoh's default 64 KB batches a 30 KB message over a 2.5 kB/s link never
arrived (the transport died every lease, the message with it); wire.session's batch size makes
it arrive at the link's rate. The relay is real TCP on loopback: it forwards at most `rate`
bytes/s and keeps its receive buffer small, so the sender's socket fills as at a bottleneck.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import pytest

from wire.session import BATCH_BYTES, LEASE_S, MIN_LINK_BYTES_PER_S, bulk_publisher, open_session

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SlowRelay:
    """TCP relay 127.0.0.1:port → 127.0.0.1:target_port; the forward direction (client to
    target) is limited to `rate` bytes/s, the reverse is not."""

    def __init__(self, target_port: int, rate: float) -> None:
        self.target_port, self.rate, self.forwarded = target_port, rate, 0
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._srv.getsockname()[1])
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self._srv.settimeout(0.2)
        while not self._stop.is_set():
            try:
                a, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            a.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            b = socket.create_connection(("127.0.0.1", self.target_port))
            threading.Thread(target=self._pump, args=(a, b, self.rate), daemon=True).start()
            threading.Thread(target=self._pump, args=(b, a, None), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, rate: float | None) -> None:
        try:
            while not self._stop.is_set():
                chunk = src.recv(512 if rate else 65536)
                if not chunk:
                    break
                dst.sendall(chunk)
                if rate:
                    self.forwarded += len(chunk)
                    time.sleep(len(chunk) / rate)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.close()

    def close(self) -> None:
        self._stop.set()
        self._srv.close()


def test_batch_size_fits_the_lease_on_the_slowest_link() -> None:
    assert BATCH_BYTES <= MIN_LINK_BYTES_PER_S * LEASE_S / 2


def test_a_large_message_crosses_a_link_slower_than_a_batch_per_lease() -> None:
    rate, size = 2500.0, 30_000          # 12 s at the link's rate: > the 10 s lease
    edge_port = _free_port()
    edge = open_session([f"tcp/127.0.0.1:{edge_port}"], [])
    relay = SlowRelay(edge_port, rate)
    got: list[tuple[float, int]] = []
    sub = edge.declare_subscriber("slam/dev0/kf/up",
                                  lambda s: got.append((time.monotonic(), len(s.payload))))
    dev = open_session([], [f"tcp/127.0.0.1:{relay.port}"])
    try:
        time.sleep(1.5)                                   # the transport opens
        pub = bulk_publisher(dev, "slam/dev0/kf/up")
        t0 = time.monotonic()
        pub.put(b"k" * size)
        deadline = t0 + 2.5 * size / rate
        while not got and time.monotonic() < deadline:
            time.sleep(0.2)
        assert got, (f"the {size} B message did not arrive within {deadline - t0:.0f} s "
                     f"({relay.forwarded} B forwarded by the relay)")
        took = got[0][0] - t0
        assert got[0][1] == size
        assert took >= 0.8 * size / rate, took               # the relay did limit the rate
        assert len(got) == 1
    finally:
        sub.undeclare()
        dev.close()
        edge.close()
        relay.close()
