"""Live situational feed: one JSON line per frame to every subscriber of a local TCP socket.

A message: {"frame", "t_ns", "agent": {"position": [x, y, z], "quat_wxyz": [...]},
"targets": [{"id", "class_id", "type", "position", "velocity", "moving"}]}, world frame of the
producer (SLAM's own world), metres and m/s. Subscribers connect to HOST:PORT and read lines;
what they send is ignored (a malformed request never reaches the producer). Each subscriber has
a bounded queue served by its own thread: a slow subscriber loses its oldest messages and a
vanished one is dropped, so the producer never waits.
"""

from __future__ import annotations

import json
import queue
import socket
import threading

from perception.protocol import parse_address
from sim.format import CLASSES


class FeedServer:
    def __init__(self, address: str, queue_size: int = 256):
        host, port = parse_address(address)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise OSError(
                f"cannot serve the live feed on {host}:{port}: {e.strerror} (port in use? pick another)"
            ) from None
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()
        self.queue_size = queue_size
        self.clients: list[tuple[socket.socket, queue.Queue]] = []
        self.lock = threading.Lock()
        self.running = True
        self.published = 0
        self.dropped = 0
        self._accept_thread = threading.Thread(target=self._accept, daemon=True)
        self._accept_thread.start()

    def _accept(self) -> None:
        while self.running:
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            conn.settimeout(5.0)
            q: queue.Queue = queue.Queue(self.queue_size)
            with self.lock:
                self.clients.append((conn, q))
            threading.Thread(target=self._serve, args=(conn, q), daemon=True).start()

    def _serve(self, conn: socket.socket, q: queue.Queue) -> None:
        try:
            while self.running:
                try:
                    line = q.get(timeout=0.2)
                except queue.Empty:
                    continue
                if line is None:
                    break
                conn.sendall(line)
        except OSError:
            pass  # the subscriber went away
        finally:
            with self.lock:
                self.clients = [c for c in self.clients if c[0] is not conn]
            conn.close()

    @property
    def subscribers(self) -> int:
        with self.lock:
            return len(self.clients)

    def publish(self, message: dict) -> None:
        """Queue one message for every subscriber; never blocks."""
        line = (json.dumps(message, separators=(",", ":")) + "\n").encode()
        with self.lock:
            clients = list(self.clients)
        for _, q in clients:
            try:
                q.put_nowait(line)
            except queue.Full:  # a slow subscriber: drop its oldest message
                try:
                    q.get_nowait()
                    self.dropped += 1
                    q.put_nowait(line)
                except (queue.Empty, queue.Full):
                    pass
        self.published += 1

    def close(self) -> None:
        self.running = False
        with self.lock:
            for _, q in self.clients:
                try:
                    q.put_nowait(None)
                except queue.Full:
                    pass
        self.sock.close()


def frame_message(frame: int, t_ns: int, T_world_cam, targets: list[dict]) -> dict:
    from sim.geometry import rot_to_quat

    q = rot_to_quat(T_world_cam[:3, :3])
    return {
        "frame": int(frame),
        "t_ns": int(t_ns),
        "agent": {"position": [float(x) for x in T_world_cam[:3, 3]], "quat_wxyz": [float(x) for x in q]},
        "targets": [{**t, "type": CLASSES.get(t["class_id"], "?")} for t in targets],
    }
