"""The live feed on loopback: several subscribers, a stalled one never blocks the producer."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest

from perception.feed import FeedServer, frame_message


def connect(server):
    return socket.create_connection(server.address, timeout=5)


def wait_subscribers(server, n):
    deadline = time.time() + 5
    while server.subscribers < n and time.time() < deadline:
        time.sleep(0.01)
    assert server.subscribers >= n


def read_lines(sock, n):
    buf = b""
    while buf.count(b"\n") < n:
        chunk = sock.recv(65536)
        assert chunk, "feed closed early"
        buf += chunk
    return [json.loads(x) for x in buf.split(b"\n")[:n]]


def test_two_subscribers_get_every_frame_and_a_stalled_one_does_not_block():
    srv = FeedServer("127.0.0.1:0", queue_size=8)
    try:
        a, b = connect(srv), connect(srv)
        stalled = connect(srv)  # never reads
        wait_subscribers(srv, 3)
        stalled.sendall(b"garbage that the feed ignores\n")
        t0 = time.perf_counter()
        for k in range(200):
            msg = frame_message(k, k * 100, np.eye(4), [{"id": 1, "class_id": 2, "position": [1.0, 2.0, 0.0],
                                                         "velocity": [0.0, 0.0, 0.0], "moving": False}])  # fmt: skip
            srv.publish(msg)
            if k < 5:
                assert read_lines(a, 1)[0]["frame"] == k
                assert read_lines(b, 1)[0]["frame"] == k
        assert time.perf_counter() - t0 < 5.0  # the producer never waited for the stalled reader
        assert srv.published == 200
        m = frame_message(0, 0, np.eye(4), [{"id": 3, "class_id": 4, "position": [0, 0, 0], "velocity": [0, 0, 0],
                                             "moving": True}])  # fmt: skip
        assert m["targets"][0]["type"] == "helicopter" and m["agent"]["quat_wxyz"] == [1.0, 0.0, 0.0, 0.0]
    finally:
        srv.close()


def test_port_in_use_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        with pytest.raises(OSError, match="live feed"):
            FeedServer(f"127.0.0.1:{s.getsockname()[1]}")
    finally:
        s.close()


def test_slam_goes_on_when_the_feed_port_is_taken(monkeypatch, capsys, tmp_path):
    import perception.slam.system as sy

    calls = {}

    class FakeSlam:
        def __init__(self, meta, cfg, feed=None, imu=None):
            calls["feed"] = feed

        def run(self, seq, src, progress):
            return {"frames": 0, "lost": [], "seconds": 1.0, "fps": 0.0}

        def write(self, out, r, extra):
            (tmp_path / "run.json").write_text('{"ok": true}')

    class FakeSeq:
        modalities = ("cam1/rgb",)
        meta = None

        def __init__(self, d):
            pass

    monkeypatch.setattr(sy, "DynamicSLAM", FakeSlam)
    monkeypatch.setattr(sy.fmt, "Sequence", FakeSeq)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        sy.run_slam("seq", tmp_path, None, sy.SlamConfig(mode="static"), progress=False, overwrite=True,
                    feed=f"127.0.0.1:{s.getsockname()[1]}")  # fmt: skip
    finally:
        s.close()
    assert calls["feed"] is None and "running without the live feed" in capsys.readouterr().err
