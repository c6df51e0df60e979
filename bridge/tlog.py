"""Telemetry logs (.tlog) of a MAVLink link, in the format QGroundControl and MAVProxy write and pymavlink
(mavutil.mavlink_connection(path), mavlogdump.py) reads: for each packet an 8-byte big-endian timestamp
[us since the Unix epoch], then the raw packet bytes (signature included), nothing else.

``TlogWriter(path)`` is a ``bridge.codec.MavEndpoint`` tap (``endpoint.tap = writer``): it logs every packet
sent and every packet received and accepted. Records collect in memory and go to the file (one os.write of
whole records) when ``flush_interval_s`` has passed since the last flush (checked on each write and by a
background thread, so an idle link is flushed too) or ``max_buffer_bytes`` are waiting: a killed process
loses at most its last ``flush_interval_s``. ``fsync=True`` also fsyncs each flush (power loss).
Timestamps never go backwards (a wall-clock step back repeats the last one). Writes are thread-safe.

Opening: a new file by default; an existing non-empty file is refused unless ``mode="append"`` (records go
after the last complete record: a truncated trailing record from a killed writer is cut off first, so the
records appended stay aligned) or ``mode="overwrite"``. A file write error (disk full) is counted in
``write_errors`` and the pending records are dropped; it is never raised into the caller's loop.
"""
from __future__ import annotations

import os
import struct
import threading
import time
from pathlib import Path
from typing import Callable, Literal

MARKER_V1, MARKER_V2 = 0xFE, 0xFD
_TS = struct.Struct(">Q")


class TlogError(ValueError):
    """A tlog path or option that cannot be used (names the path)."""


def complete_length(data: bytes) -> int | None:
    """Bytes of ``data`` made of whole tlog records (a truncated last record excluded); None if ``data`` is not
    a tlog of MAVLink 1/2 packets (a record that does not start with a packet marker)."""
    pos, n = 0, len(data)
    while pos < n:
        h = pos + 8  # the packet starts after the timestamp
        if h + 3 > n:
            return pos
        marker, plen = data[h], data[h + 1]
        if marker == MARKER_V2:
            size = 10 + plen + 2 + (13 if data[h + 2] & 0x01 else 0)
        elif marker == MARKER_V1:
            size = 6 + plen + 2
        else:
            return None
        if h + size > n:
            return pos
        pos = h + size
    return pos


class TlogWriter:
    """Append-only .tlog writer. ``clock`` [s]: Unix time (time.time); flush_interval_s [s] > 0."""

    def __init__(self, path: str | os.PathLike, mode: Literal["new", "append", "overwrite"] = "new", *,
                 flush_interval_s: float = 1.0, fsync: bool = False, max_buffer_bytes: int = 1 << 16,
                 clock: Callable[[], float] = time.time):
        if not flush_interval_s > 0.0:
            raise TlogError(f"flush_interval_s {flush_interval_s} s must be > 0")
        if mode not in ("new", "append", "overwrite"):
            raise TlogError(f"tlog mode {mode!r}: one of new, append, overwrite")
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.max_buffer_bytes = max_buffer_bytes
        self.clock = clock
        self._fd = self._open(mode)
        self._lock = threading.Lock()
        self._buf = bytearray()
        self._last_us = 0
        self._last_flush = time.monotonic()
        self.records = 0
        self.write_errors = 0
        self.last_error = ""
        self._closed = False
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name=f"tlog {self.path.name}", daemon=True)
        self._flusher.start()

    def _open(self, mode: str) -> int:
        p = self.path
        flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0)
        try:
            if mode == "overwrite":
                return os.open(p, flags | os.O_TRUNC, 0o644)
            if mode == "new":
                if p.exists() and p.stat().st_size > 0:
                    raise TlogError(f"tlog {str(p)!r} exists and is not empty (mode 'append' or 'overwrite')")
                return os.open(p, flags, 0o644)
            fd = os.open(p, flags, 0o644)  # append: cut a truncated trailing record, then write at the end
            with open(p, "rb") as f:
                data = f.read()
            good = complete_length(data)
            if good is None:
                os.close(fd)
                raise TlogError(f"tlog {str(p)!r} is not a tlog of MAVLink packets: will not append to it")
            if good < len(data):
                os.ftruncate(fd, good)
            os.lseek(fd, good, os.SEEK_SET)
            return fd
        except OSError as e:
            raise TlogError(f"tlog {str(p)!r}: cannot open ({e.strerror or type(e).__name__})") from None

    # --------------------------------------------------------------------------------------------- writing
    def write(self, packet: bytes, t_unix_s: float | None = None) -> None:
        """Log one packet at ``t_unix_s`` [s] (default: the clock now)."""
        t_us = int(round((self.clock() if t_unix_s is None else t_unix_s) * 1e6))
        with self._lock:
            if self._closed:
                return
            t_us = max(t_us, self._last_us)
            self._last_us = t_us
            self._buf += _TS.pack(t_us)
            self._buf += packet
            self.records += 1
            if len(self._buf) >= self.max_buffer_bytes or time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()

    def __call__(self, packet: bytes, outgoing: bool) -> None:
        """The MavEndpoint tap: both directions go to the same log."""
        self.write(packet)

    def flush(self) -> None:
        """Write what is pending now (and fsync if asked)."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._last_flush = time.monotonic()
        if self._closed or not self._buf:
            return
        data, self._buf = bytes(self._buf), bytearray()
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            if self.fsync:
                os.fsync(self._fd)
        except OSError as e:
            self.write_errors += 1
            self.last_error = f"{type(e).__name__}: {e.strerror}"

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s / 2):
            with self._lock:
                if time.monotonic() - self._last_flush >= self.flush_interval_s / 2:
                    self._flush_locked()

    def close(self) -> None:
        """Flush, fsync and close (idempotent)."""
        self._stop.set()
        if self._flusher.is_alive() and threading.current_thread() is not self._flusher:
            self._flusher.join(timeout=2.0)
        with self._lock:
            if self._closed:
                return
            self._flush_locked()
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            os.close(self._fd)
            self._closed = True

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"TlogWriter({str(self.path)!r}, records={self.records}, write_errors={self.write_errors})"
