"""TCP egress accounting (netem.egress_count): the scoreboard against a byte-set reference,
header parsing on crafted frames, and the live AF_PACKET counter on loopback."""

from __future__ import annotations

import socket
import struct
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from netem.egress_count import EgressAccountant, FlowScoreboard, parse_ipv4_tcp

MOD = 1 << 32


def frame(seq: int, payload: int, sport: int = 5000, dport: int = 7447,
          eth: bool = True, opts: int = 12) -> bytes:
    """An Ethernet/IPv4/TCP frame header (payload bytes are not included: only counted)."""
    doff = 20 + opts
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + doff + payload, 1, 0, 64, 6, 0,
                     bytes([10, 0, 0, 1]), bytes([10, 0, 0, 2]))
    tcp = struct.pack("!HHIIBBHHH", sport, dport, seq, 0, (doff // 4) << 4, 0x18, 65535, 0, 0)
    tcp += b"\x01" * opts
    return (b"\x00" * 12 + b"\x08\x00" if eth else b"") + ip + tcp


def test_parse_counts_payload_from_the_ip_length() -> None:
    key, seq, plen = parse_ipv4_tcp(frame(123456, 1448))
    assert (seq, plen) == (123456, 1448) and key[2:] == (5000, 7447)
    assert parse_ipv4_tcp(frame(1, 0, eth=False), has_ethernet=False)[2] == 0
    arp = b"\x00" * 12 + b"\x08\x06" + b"\x00" * 40
    assert parse_ipv4_tcp(arp) is None
    assert parse_ipv4_tcp(frame(1, 10)[:30]) is None          # truncated headers


def test_retransmission_of_a_dropped_segment_is_new_a_resend_is_duplicate() -> None:
    sb = FlowScoreboard(base=1000)
    assert sb.add(1000, 100) == 100
    assert sb.add(1200, 100) == 100        # 1100..1200 was dropped upstream: a hole
    assert sb.add(1100, 100) == 100        # its retransmission fills the hole: new bytes
    assert sb.add(1000, 300) == 0          # a spurious resend of everything: duplicate
    assert sb.add(1250, 100) == 50         # partial overlap
    assert sb.contig == 350 and sb.ranges == []


def test_sequence_wrap_and_rebase() -> None:
    sb = FlowScoreboard(base=MOD - 150)
    assert sb.add(MOD - 150, 100) == 100
    assert sb.add(MOD - 50, 100) == 100    # wraps through 2³²
    assert sb.add(40, 10) == 0             # already seen, after the wrap
    assert sb.add(50, 10) == 10            # the next bytes after it
    big = FlowScoreboard(base=7)
    pos = 7
    for _ in range(3):                      # > 2³⁰ bytes forces a rebase, twice over
        assert big.add(pos % MOD, 1 << 29) == 1 << 29
        pos += 1 << 29
    assert big.add((pos - 10) % MOD, 20) == 10


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 400), st.integers(0, 60)), min_size=1, max_size=40),
       st.integers(0, MOD - 1))
def test_scoreboard_equals_a_byte_set_reference(segs: list[tuple[int, int]], base: int) -> None:
    acct = EgressAccountant()
    seen: set[int] = set()
    first = min(s for s, _ in segs)
    segs = [(first, 1), *segs]              # the flow starts at its lowest sequence number
    for s, n in segs:
        acct.segment((b"a", b"b", 1, 2), (base + s) % MOD, n)
        seen.update(range(s, s + n))
    t = acct.totals
    assert t.unique_payload_bytes == len(seen)
    assert t.payload_bytes == sum(n for _, n in segs)
    assert t.dup_payload_bytes == t.payload_bytes - len(seen)


def test_live_counter_on_loopback_sees_a_tcp_stream() -> None:
    try:
        from netem.egress_count import EgressCounter
        ec = EgressCounter("lo")
    except (OSError, AttributeError) as e:
        pytest.skip(f"AF_PACKET capture unavailable here: {e}")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    got = bytearray()

    def serve() -> None:
        c, _ = srv.accept()
        while chunk := c.recv(65536):
            got.extend(chunk)
        c.close()

    th = threading.Thread(target=serve)
    th.start()
    cli = socket.create_connection(srv.getsockname())
    cli.sendall(b"x" * 300_000)
    cli.close()
    th.join(timeout=10)
    srv.close()
    tot = ec.stop()
    assert len(got) == 300_000
    # loopback: each segment is seen once outgoing (no drops, no retransmissions expected)
    assert tot["unique_payload_bytes"] == 300_000, tot
    assert tot["dup_payload_bytes"] == 0
