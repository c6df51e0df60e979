"""The phone's sensors to the onboard app: a localhost TCP stream of length-prefixed, checksummed records.

The sim (``SensorServer``) listens on 127.0.0.1 (default port ``DEFAULT_SENSOR_PORT`` 14590); the onboard app
(``SensorClient``) connects and reads. Each connection first gets a HELLO, then every record published after it.

Record (little-endian)::

    offset  size  field
    0       4     magic b"PPSL"
    4       1     type (below)
    5       1     version (1)
    6       2     reserved (0)
    8       4     payload length L [bytes]
    12      L     payload
    12+L    4     CRC-32 (zlib.crc32) of bytes 0 .. 12+L-1 (header and payload)

Types and payloads (f64 = IEEE double, all times on the sim clock [s] unless said otherwise)::

    1 HELLO     UTF-8 JSON object: version, t_sim, wall_unix, speed, imu_rate_hz, room, seed, camera {kind
                ("landmarks" or "render"), rate_hz, latency_s, width, height, hfov_deg, k1, k2, p1, p2, p_bc}
    2 CLOCK     t_sim f64, wall_unix f64 (Unix time [s] at that sim time): sent once a second
    3 IMU       t_capture f64, accel_b 3 x f64 [m/s^2] (specific force, body FRD), gyro_b 3 x f64 [rad/s]
    4 FEATURES  t_capture f64, frame_index i64, n u32, d u16 (descriptor bytes: 0 or 32),
                track_ids n x i64, uv n x 2 x f64 [px] (distorted pixels, row-major u, v), descriptors n x d u8
    5 IMAGE     t_capture f64, frame_index i64, height u16, width u16, gray height x width u8 (row-major)

IMU samples are sent when taken (200 Hz); camera records when the frame is "processed", at t_capture plus the
camera's latency (30 Hz). The server never blocks: each client has a bounded buffer (``max_buffer_bytes``);
when it is full, camera records are dropped first (queued ones included, counted in ``frames_dropped``), IMU
records only if no camera record is left to drop (``imu_dropped``). A record is never cut: a partly sent one is
finished first.

The client checks each record: bad magic, a length impossible for the type, a bad CRC, an unknown type or a
payload inconsistent with its length are counted (``RecordParser.errors``, ``last_error``), the bytes are
skipped and the stream resynchronises on the next magic; nothing is raised.
"""
from __future__ import annotations

import json
import select
import socket
import struct
import time
import zlib
from collections import deque
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

DEFAULT_SENSOR_PORT = 14590
MAGIC = b"PPSL"
VERSION = 1
HELLO, CLOCK, IMU, FEATURES, IMAGE = 1, 2, 3, 4, 5
TYPE_NAMES = {HELLO: "HELLO", CLOCK: "CLOCK", IMU: "IMU", FEATURES: "FEATURES", IMAGE: "IMAGE"}

_HEADER = struct.Struct("<4sBBHI")
_CRC = struct.Struct("<I")
_CLOCK = struct.Struct("<dd")
_IMU = struct.Struct("<d3d3d")
_FEATURES = struct.Struct("<dqIH")
_IMAGE = struct.Struct("<dqHH")
HEADER_SIZE, CRC_SIZE = _HEADER.size, _CRC.size
MAX_FEATURES = 20000
MAX_IMAGE_PIXELS = 1920 * 1080
MAX_PAYLOAD = {HELLO: 1 << 16, CLOCK: _CLOCK.size, IMU: _IMU.size,
               FEATURES: _FEATURES.size + MAX_FEATURES * (8 + 16 + 32), IMAGE: _IMAGE.size + MAX_IMAGE_PIXELS}
MIN_PAYLOAD = {HELLO: 2, CLOCK: _CLOCK.size, IMU: _IMU.size, FEATURES: _FEATURES.size, IMAGE: _IMAGE.size}


class SensorLinkError(ValueError):
    """A record that cannot be encoded or decoded (says which field is wrong)."""


# --- records --------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class HelloRecord:
    """The stream's description (see the module docstring for the keys)."""

    info: dict


@dataclass(frozen=True)
class ClockRecord:
    """t_sim [s] on the sim clock corresponds to wall_unix [s] (Unix time)."""

    t_sim: float
    wall_unix: float


@dataclass(frozen=True, eq=False)
class ImuRecord:
    """t_capture [s]; accel_b (3,) [m/s^2] specific force; gyro_b (3,) [rad/s]; body FRD."""

    t_capture: float
    accel_b: np.ndarray
    gyro_b: np.ndarray


@dataclass(frozen=True, eq=False)
class FeatureRecord:
    """The landmark camera's observations: track_ids (N,) int64, uv (N, 2) float64 [px], descriptors (N, 32)
    uint8 or None."""

    t_capture: float
    frame_index: int
    track_ids: np.ndarray
    uv: np.ndarray
    descriptors: np.ndarray | None


@dataclass(frozen=True, eq=False)
class ImageRecord:
    """A rendered frame: gray (H, W) uint8."""

    t_capture: float
    frame_index: int
    gray: np.ndarray


Record = Union[HelloRecord, ClockRecord, ImuRecord, FeatureRecord, ImageRecord]


# --- encoding --------------------------------------------------------------------------------------------------
def _frame(kind: int, payload: bytes) -> bytes:
    head = _HEADER.pack(MAGIC, kind, VERSION, 0, len(payload))
    return head + payload + _CRC.pack(zlib.crc32(payload, zlib.crc32(head)))


def encode_hello(info: dict) -> bytes:
    """HELLO from a JSON-serialisable dict."""
    payload = json.dumps(info, separators=(",", ":")).encode()
    if len(payload) > MAX_PAYLOAD[HELLO]:
        raise SensorLinkError(f"hello info is {len(payload)} bytes, more than {MAX_PAYLOAD[HELLO]}")
    return _frame(HELLO, payload)


def encode_clock(t_sim: float, wall_unix: float) -> bytes:
    return _frame(CLOCK, _CLOCK.pack(float(t_sim), float(wall_unix)))


def encode_imu(t_capture: float, accel_b, gyro_b) -> bytes:
    """IMU: t_capture [s], accel_b (3,) [m/s^2], gyro_b (3,) [rad/s]."""
    a, g = np.asarray(accel_b, float).ravel(), np.asarray(gyro_b, float).ravel()
    if a.shape != (3,) or g.shape != (3,):
        raise SensorLinkError(f"accel_b and gyro_b must have 3 values, got {a.shape}, {g.shape}")
    return _frame(IMU, _IMU.pack(float(t_capture), *a.tolist(), *g.tolist()))


def encode_features(t_capture: float, frame_index: int, track_ids, uv, descriptors=None) -> bytes:
    """FEATURES: track_ids (N,), uv (N, 2) [px], descriptors (N, 32) uint8 or None."""
    ids = np.ascontiguousarray(track_ids, dtype="<i8").ravel()
    uv = np.ascontiguousarray(uv, dtype="<f8")
    n = ids.shape[0]
    if uv.shape != (n, 2):
        raise SensorLinkError(f"uv must have shape ({n}, 2) for {n} track ids, got {uv.shape}")
    if n > MAX_FEATURES:
        raise SensorLinkError(f"{n} features, more than {MAX_FEATURES}")
    if descriptors is None:
        d, desc = 0, b""
    else:
        dd = np.ascontiguousarray(descriptors, dtype=np.uint8)
        if dd.shape != (n, 32):
            raise SensorLinkError(f"descriptors must have shape ({n}, 32), got {dd.shape}")
        d, desc = 32, dd.tobytes()
    head = _FEATURES.pack(float(t_capture), int(frame_index), n, d)
    return _frame(FEATURES, head + ids.tobytes() + uv.tobytes() + desc)


def encode_image(t_capture: float, frame_index: int, gray) -> bytes:
    """IMAGE: gray (H, W) uint8."""
    g = np.asarray(gray)
    if g.ndim != 2 or g.dtype != np.uint8 or g.size > MAX_IMAGE_PIXELS or g.size == 0:
        raise SensorLinkError(f"gray must be a 2-D uint8 image of at most {MAX_IMAGE_PIXELS} pixels, got "
                              f"{g.dtype} {g.shape}")
    h, w = g.shape
    return _frame(IMAGE, _IMAGE.pack(float(t_capture), int(frame_index), h, w) + np.ascontiguousarray(g).tobytes())


# --- decoding --------------------------------------------------------------------------------------------------
def decode_payload(kind: int, p: bytes) -> Record:
    """The typed record of one payload; SensorLinkError if it does not fit its type."""
    if kind == HELLO:
        try:
            info = json.loads(p.decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SensorLinkError(f"HELLO payload is not UTF-8 JSON: {e}") from None
        if not isinstance(info, dict):
            raise SensorLinkError("HELLO payload is not a JSON object")
        return HelloRecord(info)
    if kind == CLOCK:
        return ClockRecord(*_CLOCK.unpack(p))
    if kind == IMU:
        v = _IMU.unpack(p)
        return ImuRecord(v[0], np.array(v[1:4]), np.array(v[4:7]))
    if kind == FEATURES:
        t, idx, n, d = _FEATURES.unpack_from(p)
        if d not in (0, 32) or n > MAX_FEATURES or len(p) != _FEATURES.size + n * (8 + 16 + d):
            raise SensorLinkError(f"FEATURES payload of {len(p)} bytes does not hold {n} features with "
                                  f"{d}-byte descriptors")
        o = _FEATURES.size
        ids = np.frombuffer(p, "<i8", n, o).astype(np.int64)
        uv = np.frombuffer(p, "<f8", 2 * n, o + 8 * n).reshape(n, 2).copy()
        desc = np.frombuffer(p, np.uint8, n * d, o + 24 * n).reshape(n, d).copy() if d else None
        return FeatureRecord(t, idx, ids, uv, desc)
    if kind == IMAGE:
        t, idx, h, w = _IMAGE.unpack_from(p)
        if h * w == 0 or len(p) != _IMAGE.size + h * w:
            raise SensorLinkError(f"IMAGE payload of {len(p)} bytes does not hold a {h} x {w} image")
        return ImageRecord(t, idx, np.frombuffer(p, np.uint8, h * w, _IMAGE.size).reshape(h, w).copy())
    raise SensorLinkError(f"unknown record type {kind}")


class RecordParser:
    """Bytes in (any chunking), typed records out. Errors are counted and skipped, never raised."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.records = 0
        self.errors = 0
        """Bad records and resynchronisations (each counted once)."""
        self.skipped_bytes = 0
        self.last_error = ""

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete record waiting for the rest."""
        return len(self._buf)

    def _error(self, text: str, skip: int) -> None:
        self.errors += 1
        self.last_error = text
        self._skip(skip)

    def _skip(self, n: int) -> None:
        """Drop n bytes, then everything up to the next magic (or all but a possible magic prefix)."""
        buf = self._buf
        i = buf.find(MAGIC, n)
        if i < 0:
            i = max(n, len(buf) - (len(MAGIC) - 1))
        self.skipped_bytes += i
        del buf[:i]

    def feed(self, data: bytes) -> list[Record]:
        """Parse what ``data`` completes; keep the rest for the next call."""
        buf = self._buf
        buf += data
        out: list[Record] = []
        while len(buf) >= HEADER_SIZE:
            if buf[:4] != MAGIC:
                self._error("bytes outside a record (bad magic): resynchronising", 0)
                continue
            _, kind, version, _, length = _HEADER.unpack_from(buf)
            if version != VERSION:
                self._error(f"record version {version}, expected {VERSION}", 1)
                continue
            if kind not in MAX_PAYLOAD:
                self._error(f"unknown record type {kind}", 1)
                continue
            if not MIN_PAYLOAD[kind] <= length <= MAX_PAYLOAD[kind]:
                self._error(f"{TYPE_NAMES[kind]} record with an impossible length {length}", 1)
                continue
            end = HEADER_SIZE + length
            if len(buf) < end + CRC_SIZE:
                break  # wait for the rest
            (crc,) = _CRC.unpack_from(buf, end)
            if zlib.crc32(memoryview(buf)[:end]) != crc:
                self._error(f"{TYPE_NAMES[kind]} record with a bad CRC (corrupt or truncated)", 1)
                continue
            payload = bytes(buf[HEADER_SIZE:end])
            del buf[:end + CRC_SIZE]
            try:
                out.append(decode_payload(kind, payload))
                self.records += 1
            except (SensorLinkError, struct.error) as e:
                self.errors += 1
                self.last_error = f"malformed {TYPE_NAMES[kind]} payload: {e}"
        return out

    def finish(self) -> None:
        """The stream ended: a partial record left over is counted as truncated."""
        if self._buf:
            self.errors += 1
            self.last_error = f"stream ended inside a record ({len(self._buf)} bytes left)"
            self.skipped_bytes += len(self._buf)
            self._buf.clear()


# --- server (sim side) -------------------------------------------------------------------------------------------
class _Peer:
    def __init__(self, sock: socket.socket, addr) -> None:
        self.sock = sock
        self.addr = addr
        self.queue: deque[tuple[bool, bytes]] = deque()  # (is_camera, record)
        self.current = memoryview(b"")  # the record being sent (never dropped once started)
        self.queued_bytes = 0

    def buffered(self) -> int:
        return self.queued_bytes + len(self.current)


class SensorServer:
    """Non-blocking TCP server of sensor records; call :meth:`pump` often (every loop tick) from one thread.

    hello: the HELLO info (t_sim and wall_unix are filled in per connection from ``sim_time()``).
    max_buffer_bytes: per-client buffer beyond the socket's own (whose size is ``socket_buffer_bytes``).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_SENSOR_PORT, *, hello: dict | None = None,
                 sim_time: Callable[[], float] = lambda: 0.0, max_buffer_bytes: int = 1 << 20,
                 socket_buffer_bytes: int = 1 << 17, max_clients: int = 4, max_send_per_pump: int = 1 << 19):
        if max_buffer_bytes < 1 << 12 or max_clients < 1 or max_send_per_pump < 1:
            raise SensorLinkError("max_buffer_bytes must be >= 4096, max_clients and max_send_per_pump >= 1")
        self.hello = dict(hello or {})
        self.sim_time = sim_time
        self.max_buffer_bytes = max_buffer_bytes
        self.socket_buffer_bytes = socket_buffer_bytes
        self.max_clients = max_clients
        self.max_send_per_pump = max_send_per_pump
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listen.bind((host, port))
            self._listen.listen(4)
        except OSError:
            self._listen.close()
            raise
        self._listen.setblocking(False)
        self._peers: list[_Peer] = []
        self.frames_sent = self.frames_dropped = 0
        self.imu_sent = self.imu_dropped = 0
        self.bytes_sent = 0
        self.connections = self.disconnects = 0

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) listened on."""
        return self._listen.getsockname()

    @property
    def clients(self) -> int:
        return len(self._peers)

    # publishing
    def publish_imu(self, t_capture: float, accel_b, gyro_b) -> None:
        if self._peers:
            self._publish(encode_imu(t_capture, accel_b, gyro_b), IMU)

    def publish_features(self, t_capture: float, frame_index: int, track_ids, uv, descriptors=None) -> None:
        if self._peers:
            self._publish(encode_features(t_capture, frame_index, track_ids, uv, descriptors), FEATURES)

    def publish_image(self, t_capture: float, frame_index: int, gray) -> None:
        if self._peers:
            self._publish(encode_image(t_capture, frame_index, gray), IMAGE)

    def publish_clock(self, t_sim: float, wall_unix: float | None = None) -> None:
        if self._peers:
            self._publish(encode_clock(t_sim, time.time() if wall_unix is None else wall_unix), CLOCK)

    def _publish(self, record: bytes, kind: int) -> None:
        camera = kind in (FEATURES, IMAGE)
        for peer in self._peers:
            if self._make_room(peer, len(record), camera):
                peer.queue.append((camera, record))
                peer.queued_bytes += len(record)
                if camera:
                    self.frames_sent += 1
                elif kind == IMU:
                    self.imu_sent += 1
            elif camera:
                self.frames_dropped += 1
            elif kind == IMU:
                self.imu_dropped += 1

    def _make_room(self, peer: _Peer, size: int, camera: bool) -> bool:
        """True if ``size`` more bytes fit (after dropping queued camera records for a non-camera one)."""
        if peer.buffered() + size <= self.max_buffer_bytes:
            return True
        if camera:
            return False
        kept: deque = deque()
        for is_cam, rec in peer.queue:
            if is_cam and peer.buffered() + size > self.max_buffer_bytes:
                peer.queued_bytes -= len(rec)
                self.frames_dropped += 1
                self.frames_sent -= 1
            else:
                kept.append((is_cam, rec))
        peer.queue = kept
        return peer.buffered() + size <= self.max_buffer_bytes

    # I/O
    def pump(self) -> None:
        """Accept new clients (each gets a HELLO) and send what the sockets take now; never blocks."""
        self._accept()
        budget = self.max_send_per_pump
        for peer in list(self._peers):
            budget -= self._send(peer, budget)

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(self._peers) >= self.max_clients:
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.socket_buffer_bytes)
            peer = _Peer(sock, addr)
            info = dict(self.hello, t_sim=float(self.sim_time()), wall_unix=time.time())
            hello = encode_hello(info)
            peer.queue.append((False, hello))
            peer.queued_bytes += len(hello)
            self._peers.append(peer)
            self.connections += 1

    def _send(self, peer: _Peer, budget: int) -> int:
        sent_total = 0
        while sent_total < budget:
            if not peer.current:
                if not peer.queue:
                    break
                _, rec = peer.queue.popleft()
                peer.queued_bytes -= len(rec)
                peer.current = memoryview(rec)
            try:
                n = peer.sock.send(peer.current[:budget - sent_total])
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # the reader went away
                self._drop(peer)
                break
            peer.current = peer.current[n:]
            sent_total += n
            self.bytes_sent += n
        return sent_total

    def _drop(self, peer: _Peer) -> None:
        self._peers.remove(peer)
        self.disconnects += 1
        try:
            peer.sock.close()
        except OSError:
            pass

    def stats(self) -> dict:
        return {"clients": self.clients, "connections": self.connections, "disconnects": self.disconnects,
                "imu_sent": self.imu_sent, "imu_dropped": self.imu_dropped, "frames_sent": self.frames_sent,
                "frames_dropped": self.frames_dropped, "bytes_sent": self.bytes_sent}

    def close(self) -> None:
        for peer in list(self._peers):
            self._drop(peer)
        self._listen.close()

    def __enter__(self) -> "SensorServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- client (onboard side) ---------------------------------------------------------------------------------------
class SensorClient:
    """Connects to a SensorServer; :meth:`poll` returns the records received so far (never raises on bad
    bytes: see ``parser.errors``). ``hello`` holds the stream's HELLO once received; ``closed`` turns True when
    the server closes the connection."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_SENSOR_PORT, connect_timeout_s: float = 5.0,
                 recv_buffer_bytes: int | None = None):
        self.sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        if recv_buffer_bytes is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(recv_buffer_bytes))
        self.sock.setblocking(False)
        self.parser = RecordParser()
        self.hello: HelloRecord | None = None
        self.closed = False
        self.bytes_received = 0

    def poll(self, timeout_s: float = 0.0, max_bytes: int = 1 << 20) -> list[Record]:
        """Wait up to timeout_s [s] for data, then read what is there (at most about max_bytes)."""
        if self.closed:
            return []
        out: list[Record] = []
        got = 0
        ready, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        while ready and got < max_bytes:
            try:
                data = self.sock.recv(min(1 << 18, max_bytes - got))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                data = b""
            if not data:
                self.closed = True
                out += self.parser.feed(b"")
                self.parser.finish()
                break
            got += len(data)
            self.bytes_received += len(data)
            out += self.parser.feed(data)
        for r in out:
            if isinstance(r, HelloRecord):
                self.hello = r
        return out

    @property
    def errors(self) -> int:
        return self.parser.errors

    def close(self) -> None:
        self.closed = True
        self.sock.close()

    def __enter__(self) -> "SensorClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
