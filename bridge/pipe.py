"""In-memory byte links for lockstep flights (the seam where a UDP socket goes in real time)."""
from __future__ import annotations

from collections import deque


class PipeEnd:
    """One end of a duplex in-memory link. ``write`` puts a datagram on the peer's queue."""

    def __init__(self) -> None:
        self._inbox: deque[bytes] = deque()
        self.peer: "PipeEnd | None" = None
        self.bytes_sent = 0

    def write(self, data: bytes) -> None:
        self.bytes_sent += len(data)
        self.peer._inbox.append(bytes(data))

    def read(self) -> list[bytes]:
        if not self._inbox:
            return []
        out = list(self._inbox)
        self._inbox.clear()
        return out


def pipe_pair() -> tuple[PipeEnd, PipeEnd]:
    """Two connected ends (a, b): what a writes, b reads, and back."""
    a, b = PipeEnd(), PipeEnd()
    a.peer, b.peer = b, a
    return a, b
