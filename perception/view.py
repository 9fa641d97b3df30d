"""`bfm view --port P --feed HOST:PORT`: a small local web page that draws the live feed.

The server subscribes to the JSON-lines feed of `bfm slam --feed` and relays each line to the
browser as a server-sent event (``GET /events``); ``GET /`` is the page: a canvas with the
agent's trajectory and the targets on the ground plane (x, y), coloured by type and labelled,
updated as messages arrive (the paper's front-end window, Fig. 14d). ``/?frames=N`` stops after
N frames (for snapshots and the headless browser test). Loopback by default.
"""

from __future__ import annotations

import http.server
import json
import queue
import socket
import threading
import time
import urllib.parse

from perception.protocol import parse_address

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>bfm live map</title>
<style>body{font:13px sans-serif;margin:8px;background:#111;color:#ddd}
canvas{background:#1b1f1b;border:1px solid #444}</style>
</head><body>
<div>bfm live map: agent (red) and targets on the ground plane &mdash; <span id="status">waiting</span></div>
<canvas id="map" width="800" height="600"></canvas>
<script>
const cv = document.getElementById("map"), ctx = cv.getContext("2d");
const agent = [], targets = {};
let frames = 0;
window.bfm = {frames: () => frames, points: () => agent.length + Object.keys(targets).length};
const colors = ["#e6e64c", "#4ce6e6", "#e64ce6", "#4c8ce6", "#e6a04c", "#8ce64c", "#e64c8c", "#ffffff"];
function draw() {
  const pts = agent.concat(...Object.values(targets).map(t => t.path));
  if (!pts.length) return;
  let x0 = Math.min(...pts.map(p => p[0])), x1 = Math.max(...pts.map(p => p[0]));
  let y0 = Math.min(...pts.map(p => p[1])), y1 = Math.max(...pts.map(p => p[1]));
  const s = Math.min((cv.width - 40) / Math.max(x1 - x0, 1), (cv.height - 40) / Math.max(y1 - y0, 1));
  const X = p => 20 + (p[0] - x0) * s, Y = p => cv.height - 20 - (p[1] - y0) * s;
  ctx.clearRect(0, 0, cv.width, cv.height);
  ctx.strokeStyle = "#e63c3c"; ctx.lineWidth = 2; ctx.beginPath();
  agent.forEach((p, i) => i ? ctx.lineTo(X(p), Y(p)) : ctx.moveTo(X(p), Y(p))); ctx.stroke();
  for (const [id, t] of Object.entries(targets)) {
    ctx.fillStyle = colors[(t.class_id - 1) % colors.length];
    t.path.forEach(p => ctx.fillRect(X(p) - 1.5, Y(p) - 1.5, 3, 3));
    const p = t.path[t.path.length - 1];
    ctx.fillText(id + ": " + t.type + (t.moving ? " (moving)" : ""), X(p) + 4, Y(p) - 4);
  }
}
const es = new EventSource("/events");
const maxFrames = Number(new URLSearchParams(location.search).get("frames") || 0);  // ?frames=N: stop after N
es.onmessage = ev => {
  const m = JSON.parse(ev.data);
  if (!m.agent) return;  // not a frame message
  frames += 1;
  if (maxFrames && frames >= maxFrames) es.close();
  agent.push(m.agent.position);
  for (const t of m.targets) {
    targets[t.id] = targets[t.id] || {path: [], type: t.type, class_id: t.class_id};
    targets[t.id].path.push(t.position); targets[t.id].moving = t.moving;
  }
  document.getElementById("status").textContent = "frame " + m.frame + ", " + Object.keys(targets).length + " targets";
  draw();
  document.body.dataset.drawn = String(window.bfm.points());
};
es.onerror = () => { document.getElementById("status").textContent = "feed lost, retrying"; };
</script></body></html>
"""


class Relay:
    """Subscribes to the feed (reconnecting) and fans each line out to the page's event streams."""

    def __init__(self, feed: str):
        self.host, self.port = parse_address(feed)
        self.listeners: list[queue.Queue] = []
        self.lock = threading.Lock()
        self.running = True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while self.running:
            try:
                with socket.create_connection((self.host, self.port), timeout=2) as s:
                    s.settimeout(1.0)
                    buf = b""
                    while self.running:
                        try:
                            chunk = s.recv(65536)
                        except TimeoutError:
                            continue
                        if not chunk:
                            break
                        buf += chunk
                        *lines, buf = buf.split(b"\n")
                        for line in lines:
                            self._fan_out(line)
            except OSError:
                time.sleep(0.5)  # no feed yet, or it went away: try again

    def _fan_out(self, line: bytes) -> None:
        try:
            json.loads(line)  # only well-formed messages reach the page
        except ValueError:
            return
        with self.lock:
            for q in self.listeners:
                if q.full():
                    q.get_nowait()
                q.put_nowait(line)

    def listen(self) -> queue.Queue:
        q: queue.Queue = queue.Queue(512)
        with self.lock:
            self.listeners.append(q)
        return q

    def forget(self, q: queue.Queue) -> None:
        with self.lock:
            self.listeners = [x for x in self.listeners if x is not q]


def make_server(port: int, feed: str, host: str = "127.0.0.1") -> http.server.ThreadingHTTPServer:
    relay = Relay(feed)

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):  # quiet
            pass

        def do_GET(self):  # noqa: N802 - http.server's name
            path = urllib.parse.urlparse(self.path).path
            if path in ("/", "/index.html"):
                body = PAGE.encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
            elif path == "/events":
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                q = relay.listen()
                try:
                    while True:
                        try:
                            line = q.get(timeout=15)
                            self.wfile.write(b"data: " + line + b"\n\n")
                        except queue.Empty:
                            self.wfile.write(b": keep-alive\n\n")
                        self.wfile.flush()
                except OSError:
                    pass  # the page was closed
                finally:
                    relay.forget(q)
            else:
                self.send_error(404, "only / and /events")

    try:
        srv = http.server.ThreadingHTTPServer((host, port), Handler)
    except OSError as e:
        raise OSError(f"cannot serve the view on {host}:{port}: {e.strerror} (port in use? pick another)") from None
    srv.daemon_threads = True
    srv.relay = relay
    return srv
