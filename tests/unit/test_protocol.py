"""The priors socket on loopback: round trip, and every failure is an error, never a hang."""

from __future__ import annotations

import socket
import struct
import threading

import numpy as np
import pytest

from perception import protocol as pp
from perception.priors import FramePriors


def frames(n=4, h=12, w=16):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        out.append(FramePriors(i, 1_000_000 * i, rng.integers(0, 4, (h, w)).astype(np.uint16),
                               [{"id": 1, "class_id": 2, "score": 0.9, "box_xyxy": [0, 0, 3, 4]}],
                               rng.normal(size=(h, w, 2)).astype(np.float32) if i < n - 1 else None,
                               rng.uniform(1, 50, (h, w)).astype(np.float32)))  # fmt: skip
    return out


def start_server(fr, max_clients=1, drop_after=None, mangle=None):
    """A server thread on an ephemeral loopback port; returns 'host:port'."""
    ready = threading.Event()
    addr = {}

    def gen(start):
        for fp in fr[start:]:
            if drop_after is not None and fp.frame == drop_after and not addr.get("dropped"):
                addr["dropped"] = True
                raise OSError("simulated drop")
            yield fp

    def run():
        pp.serve(gen, len(fr), (16, 12), "127.0.0.1:0", max_clients=max_clients,
                 ready=lambda a: (addr.update(a=a), ready.set()), accept_timeout=10)  # fmt: skip

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert ready.wait(5)
    return f"{addr['a'][0]}:{addr['a'][1]}", t


def test_round_trip():
    fr = frames()
    address, t = start_server(fr)
    src = pp.SocketPriors(address, timeout=5)
    assert src.n == len(fr)
    for i, want in enumerate(fr):
        got = src.get(i)
        assert got.frame == i and got.t_ns == want.t_ns and got.detections == want.detections
        np.testing.assert_array_equal(got.instance, want.instance)
        np.testing.assert_array_equal(got.depth_m, want.depth_m)
        if want.flow is None:
            assert got.flow is None
        else:
            np.testing.assert_array_equal(got.flow, want.flow)
            assert got.flow.dtype == np.float32
    with pytest.raises(pp.ProtocolError, match="sequential"):
        src.get(0)
    src.close()
    t.join(5)


def test_dropped_connection_reconnects_and_resumes():
    fr = frames(5)
    address, t = start_server(fr, max_clients=2, drop_after=2)
    src = pp.SocketPriors(address, timeout=5, retries=2)
    got = [src.get(i).frame for i in range(5)]
    assert got == [0, 1, 2, 3, 4]
    src.close()
    t.join(5)


class _Pipe:
    """A connected socket pair: write raw bytes at one end, decode at the other."""

    def __init__(self, data: bytes, close=True):
        self.a, self.b = socket.socketpair()
        self.b.settimeout(1.0)
        self.a.sendall(data)
        if close:
            self.a.close()


def test_truncated_message():
    msg = pp.encode({"type": "frame"}, {"x": np.arange(100, dtype=np.float32)})
    with pytest.raises(pp.ProtocolError, match="truncated"):
        pp.decode(_Pipe(msg[:-10]).b)


def test_corrupt_payload_fails_the_checksum():
    msg = bytearray(pp.encode({"type": "frame"}, {"x": np.arange(100, dtype=np.float32)}))
    msg[-5] ^= 0xFF
    with pytest.raises(pp.ProtocolError, match="checksum"):
        pp.decode(_Pipe(bytes(msg)).b)


def test_bad_magic_and_version():
    msg = pp.encode({"type": "hello"})
    with pytest.raises(pp.ProtocolError, match="magic"):
        pp.decode(_Pipe(b"XXXX" + msg[4:]).b)
    other = msg[:4] + struct.pack(">H", pp.PROTOCOL_VERSION + 1) + msg[6:]
    with pytest.raises(pp.ProtocolError, match="version"):
        pp.decode(_Pipe(other).b)


def test_absurd_sizes_are_refused_without_allocating():
    prefix = pp.PREFIX.pack(pp.MAGIC, pp.PROTOCOL_VERSION, 10, 1 << 62, 0)
    with pytest.raises(pp.ProtocolError, match="exceed"):
        pp.decode(_Pipe(prefix).b)


def test_silent_peer_times_out():
    p = _Pipe(b"BFMP", close=False)  # a partial prefix, then silence
    with pytest.raises(pp.ProtocolError, match="timed out"):
        pp.decode(p.b)
    p.a.close()


def test_no_server_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(pp.ProtocolError, match="cannot connect"):
        pp.SocketPriors(f"127.0.0.1:{port}", timeout=1, connect_wait=0.5)


def test_port_in_use_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        with pytest.raises(OSError, match="cannot listen"):
            pp.serve(lambda start: iter(()), 0, (1, 1), f"127.0.0.1:{port}", max_clients=1, accept_timeout=1)
    finally:
        s.close()


@pytest.mark.parametrize("text", ["localhost", "1.2.3.4:", "h:99999", "h:abc"])
def test_bad_addresses(text):
    with pytest.raises(ValueError, match="HOST:PORT"):
        pp.parse_address(text)


def test_unsendable_dtype():
    with pytest.raises(ValueError, match="cannot be sent"):
        pp.encode({"type": "frame"}, {"x": np.zeros(3, np.complex64)})
