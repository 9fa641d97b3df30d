"""bfm view: the page is served and the feed's messages reach its event stream."""

from __future__ import annotations

import json
import threading
import time
import urllib.request

import numpy as np

from perception.feed import FeedServer, frame_message
from perception.view import make_server


def test_page_and_events_relay_the_feed():
    feed = FeedServer("127.0.0.1:0")
    srv = make_server(0, f"127.0.0.1:{feed.address[1]}")
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        page = urllib.request.urlopen(base + "/", timeout=5).read().decode()
        assert "<canvas" in page and "EventSource" in page
        events = urllib.request.urlopen(base + "/events", timeout=10)
        deadline = time.time() + 5
        while feed.subscribers < 1 and time.time() < deadline:  # the relay subscribes to the feed
            time.sleep(0.05)
        time.sleep(0.3)  # the event stream has registered its queue
        feed.publish({"not": "a frame"})  # well-formed JSON passes through; the page ignores what it cannot draw
        for k in range(3):
            feed.publish(frame_message(k, k, np.eye(4), [{"id": 1, "class_id": 2, "position": [k, 0, 0],
                                                          "velocity": [1, 0, 0], "moving": True}]))  # fmt: skip
        got = []
        while len(got) < 4:
            line = events.readline().decode().strip()
            if line.startswith("data: "):
                got.append(json.loads(line[6:]))
        assert [m.get("frame") for m in got[1:]] == [0, 1, 2] and got[1]["targets"][0]["type"] == "tank"
        try:
            urllib.request.urlopen(base + "/nope", timeout=5)
        except urllib.error.HTTPError as e:
            assert e.code == 404
    finally:
        srv.relay.running = False
        srv.shutdown()
        srv.server_close()
        feed.close()
