"""bfm view in headless Chromium: the page loads, receives feed messages and draws the points."""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest

from perception.feed import FeedServer, frame_message
from perception.view import make_server

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make test installs it as root)")
def test_page_draws_the_feed_in_headless_chromium(tmp_path):
    feed = FeedServer("127.0.0.1:0")
    srv = make_server(0, f"127.0.0.1:{feed.address[1]}")
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    stop = threading.Event()

    def publish():
        k = 0
        while not stop.is_set():
            targets = [{"id": 7, "class_id": 4, "position": [k * 1.0, 5.0, 0.0], "velocity": [1, 0, 0], "moving": True}]
            feed.publish(frame_message(k, k, np.eye(4), targets))
            k += 1
            time.sleep(0.05)

    threading.Thread(target=publish, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{srv.server_address[1]}/?frames=5"
        r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                            "--disable-component-update", "--disable-sync", "--no-first-run",
                            f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom", url],
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    finally:
        stop.set()
        srv.relay.running = False
        srv.shutdown()
        srv.server_close()
        feed.close()
    assert r.returncode == 0, r.stderr[-500:]
    drawn = re.search(r'data-drawn="(\d+)"', r.stdout)
    status = re.search(r'<span id="status">([^<]*)<', r.stdout)
    assert drawn and int(drawn.group(1)) >= 6, r.stdout[-800:]  # 5 agent positions and the target
    assert status and "1 targets" in status.group(1)
