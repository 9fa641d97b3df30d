"""The priors socket (paper section 5): per-frame priors streamed over TCP to the SLAM module.

A message on the wire::

    b"BFMP"          4 bytes  magic
    version          uint16   big-endian (PROTOCOL_VERSION)
    header_len       uint32   big-endian, at most MAX_HEADER
    payload_len      uint64   big-endian, at most MAX_PAYLOAD
    crc32            uint32   big-endian, of header + payload
    header           JSON (utf-8): {"type": "hello" | "frame" | "end", ...,
                     "arrays": [{"name", "dtype", "shape", "offset", "nbytes"}]}
    payload          the arrays' bytes, C order, little-endian dtypes

The server sends "hello" ({"frames", "image_size"}), then one "frame" per frame in order
({"frame", "t_ns", "detections"} + arrays instance / flow / depth_m when present), then "end".
The reader checks magic, version, sizes and checksum and raises :class:`ProtocolError` naming the
problem; every read has a timeout, so a vanished peer is an error, never a hang. A client may
reconnect: the server serves each new connection from frame 0 (or from "start" in the client's
request line).
"""

from __future__ import annotations

import json
import socket
import struct
import zlib

import numpy as np

from perception.priors import FramePriors, PriorsSource

MAGIC = b"BFMP"
PROTOCOL_VERSION = 1
PREFIX = struct.Struct(">4sHIQI")
MAX_HEADER = 16 * 1024 * 1024
MAX_PAYLOAD = 1024 * 1024 * 1024
DTYPES = {"uint8", "uint16", "int32", "float32", "float64"}


class ProtocolError(RuntimeError):
    """A malformed, truncated or incompatible priors message, or a lost connection."""


def encode(header: dict, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    specs, chunks, off = [], [], 0
    for name, a in (arrays or {}).items():
        a = np.ascontiguousarray(a)
        if a.dtype.name not in DTYPES:
            raise ValueError(f"array {name}: dtype {a.dtype} cannot be sent (allowed: {sorted(DTYPES)})")
        b = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        specs.append({"name": name, "dtype": a.dtype.name, "shape": list(a.shape), "offset": off, "nbytes": len(b)})
        chunks.append(b)
        off += len(b)
    head = json.dumps({**header, "arrays": specs}, separators=(",", ":")).encode()
    payload = b"".join(chunks)
    crc = zlib.crc32(payload, zlib.crc32(head))
    return PREFIX.pack(MAGIC, PROTOCOL_VERSION, len(head), len(payload), crc) + head + payload


def _recv_exact(sock: socket.socket, n: int, what: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(min(n - len(buf), 1 << 20))
        except TimeoutError:
            raise ProtocolError(f"timed out waiting for {what} ({len(buf)} of {n} bytes)") from None
        except OSError as e:
            raise ProtocolError(f"connection lost while reading {what}: {e}") from None
        if not chunk:
            raise ProtocolError(
                f"connection closed in the middle of {what} ({len(buf)} of {n} bytes): truncated message"
            )
        buf += chunk
    return bytes(buf)


def decode(sock: socket.socket) -> tuple[dict, dict[str, np.ndarray]]:
    """Read one message; (header, arrays)."""
    raw = _recv_exact(sock, PREFIX.size, "a message prefix")
    magic, version, hlen, plen, crc = PREFIX.unpack(raw)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r} (expected {MAGIC!r}): not a bfm priors stream")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version}, this reader speaks {PROTOCOL_VERSION}: "
                            "run the same bfm version on both ends")  # fmt: skip
    if hlen > MAX_HEADER or plen > MAX_PAYLOAD:
        raise ProtocolError(f"message sizes header {hlen} / payload {plen} exceed the limits: corrupt stream")
    head = _recv_exact(sock, hlen, "a message header")
    payload = _recv_exact(sock, plen, "a message payload")
    if zlib.crc32(payload, zlib.crc32(head)) != crc:
        raise ProtocolError("checksum mismatch: the message was corrupted in transit")
    try:
        header = json.loads(head)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ProtocolError(f"unreadable message header: {e}") from None
    arrays = {}
    for s in header.get("arrays", []):
        try:
            if s["dtype"] not in DTYPES:
                raise ProtocolError(f"array {s['name']}: dtype {s['dtype']!r} not allowed")
            dt = np.dtype(s["dtype"]).newbyteorder("<")
            a = np.frombuffer(payload, dt, count=int(np.prod(s["shape"])), offset=s["offset"])
            if a.nbytes != s["nbytes"] or s["offset"] + s["nbytes"] > len(payload):
                raise ProtocolError(f"array {s['name']}: sizes do not match the payload")
            arrays[s["name"]] = a.reshape(s["shape"]).astype(dt.newbyteorder("="))
        except (KeyError, ValueError, TypeError) as e:
            raise ProtocolError(f"malformed array spec {s!r}: {e}") from None
    return header, arrays


def frame_message(fp: FramePriors) -> bytes:
    arrays = {}
    for name in ("instance", "flow", "depth_m"):
        a = getattr(fp, name)
        if a is not None:
            arrays[name] = a
    return encode({"type": "frame", "frame": fp.frame, "t_ns": fp.t_ns, "detections": fp.detections}, arrays)


def parse_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:  # 0 = any free port (servers)
        raise ValueError(f"address must be HOST:PORT (e.g. 127.0.0.1:5599), got {text!r}")
    return host or "127.0.0.1", int(port)


def serve(frames_fn, n: int, image_size: tuple[int, int], address: str, max_clients: int | None = None,
          ready=None, accept_timeout: float | None = None) -> int:  # fmt: skip
    """Serve the priors stream. ``frames_fn(start)`` yields FramePriors from frame ``start``.
    Serves clients one after the other (a reconnecting client starts again); returns how many were
    served when ``max_clients`` is reached or ``accept_timeout`` passes without a client."""
    host, port = parse_address(address)
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        srv.bind((host, port))
    except OSError as e:
        srv.close()
        raise OSError(f"cannot listen on {host}:{port}: {e.strerror} (is another server using the port?)") from None
    srv.listen(1)
    srv.settimeout(accept_timeout)
    if ready is not None:
        ready(srv.getsockname())
    served = 0
    try:
        while max_clients is None or served < max_clients:
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                break
            served += 1
            with conn:
                conn.settimeout(30.0)
                try:
                    start = _read_request(conn)
                    conn.sendall(encode({"type": "hello", "frames": n, "image_size": list(image_size), "start": start}))
                    for fp in frames_fn(start):
                        conn.sendall(frame_message(fp))
                    conn.sendall(encode({"type": "end"}))
                except (OSError, ProtocolError):
                    continue  # the client went away: wait for the next one
    finally:
        srv.close()
    return served


def _read_request(conn: socket.socket) -> int:
    """The client's request line: b"BFMP-REQ <version> <start>\\n"."""
    line = b""
    while not line.endswith(b"\n"):
        c = conn.recv(1)
        if not c or len(line) > 64:
            raise ProtocolError("no request line from the client")
        line += c
    parts = line.decode(errors="replace").split()
    if len(parts) != 3 or parts[0] != "BFMP-REQ" or not parts[2].isdigit():
        raise ProtocolError(f"bad request line {line!r}")
    if int(parts[1]) != PROTOCOL_VERSION:
        conn.sendall(encode({"type": "error", "message": f"server speaks protocol {PROTOCOL_VERSION}"}))
        raise ProtocolError(f"client speaks protocol {parts[1]}")
    return int(parts[2])


class SocketPriors(PriorsSource):
    """The SLAM side of the socket: frames in order, with reconnects on a dropped connection."""

    def __init__(self, address: str, timeout: float = 30.0, retries: int = 3, connect_wait: float = 10.0):
        self.host, self.port = parse_address(address)
        self.timeout, self.retries, self.connect_wait = timeout, retries, connect_wait
        self.sock = None
        self.next = 0
        self.n = 0
        self._connect(0)

    def _connect(self, start: int) -> None:
        import time

        deadline = time.monotonic() + self.connect_wait
        while True:
            try:
                self.sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
                break
            except OSError as e:
                if time.monotonic() > deadline:
                    raise ProtocolError(
                        f"cannot connect to the priors server at {self.host}:{self.port}: {e}"
                    ) from None
                time.sleep(0.2)
        self.sock.settimeout(self.timeout)
        self.sock.sendall(f"BFMP-REQ {PROTOCOL_VERSION} {start}\n".encode())
        head, _ = decode(self.sock)
        if head.get("type") == "error":
            raise ProtocolError(f"server refused: {head.get('message')}")
        if head.get("type") != "hello":
            raise ProtocolError(f"expected a hello message, got {head.get('type')!r}")
        self.n = int(head["frames"])
        self.next = start

    def get(self, i: int) -> FramePriors:
        if i != self.next:
            raise ProtocolError(f"the priors stream is sequential: asked for frame {i}, next is {self.next}")
        for attempt in range(self.retries + 1):
            try:
                head, arrays = decode(self.sock)
                break
            except ProtocolError:
                if attempt == self.retries:
                    raise
                self.close()
                self._connect(i)  # reconnect and resume at this frame
        if head.get("type") == "end":
            raise ProtocolError(f"the server ended the stream before frame {i}")
        if head.get("type") != "frame" or head.get("frame") != i:
            raise ProtocolError(f"expected frame {i}, got {head.get('type')!r} {head.get('frame')!r}")
        self.next = i + 1
        return FramePriors(i, int(head["t_ns"]), arrays.get("instance"), head.get("detections", []),
                           arrays.get("flow"), arrays.get("depth_m"))  # fmt: skip

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            finally:
                self.sock = None
