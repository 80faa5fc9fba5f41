"""The socket between a recording process and its MCAP writer process.

One :class:`Link` per end of a ``socket.socketpair()``. Each message is one pickled
Python object framed by its length (4 bytes, little endian). Sending blocks (with the
GIL released) when the peer's receive buffer is full; receiving never blocks longer
than its timeout. Messages (see :mod:`rig.recorder_proc`):

recording process -> writer
    ``("setup", RecorderConfig, tuple[ChannelSpec, ...], _FileContext)`` once, first;
    ``("batch", dropped, queue_depth, loop_t0_ns, loop_period_ns,
    [(channel_id, t_ns, values), ...])`` (the loop's phase, 0 0 when not aligned);
    ``("stop", dropped)`` last.
writer -> recording process
    ``("status", state, error, written, durable, invalid, chunks, bytes, last_invalid)``
    after every chunk, at least every status period, and once at the end.

A closed peer shows as :class:`EOFError` from :meth:`Link.recv` / :meth:`Link.poll`
and as :class:`OSError` (``BrokenPipeError``) from :meth:`Link.send`.
"""

from __future__ import annotations

import pickle
import select
import socket
import struct
import time
from typing import Any, Final

_HEADER: Final = struct.Struct("<I")
_RECV_CHUNK: Final = 1 << 16
"""Bytes one receive takes at most, into a buffer allocated once: a fresh large buffer
per receive is an mmap and munmap each time, and under mlockall (the daemon's RT
option) a populated, locked mapping whose page faults and mm lock stall the loop
thread of the same process."""
MAX_MESSAGE: Final = 1 << 30
"""Largest message accepted [B]; a longer length header means a corrupt stream."""


class Link:
    """Framed pickle messages over one end of a socket pair (one thread per direction)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._buf = bytearray()
        self._eof = False
        self._chunk = bytearray(_RECV_CHUNK)
        self._view = memoryview(self._chunk)

    def fileno(self) -> int:
        """The socket's file descriptor."""
        return self.sock.fileno()

    def send_bytes(self, payload: bytes) -> None:
        """Send one already pickled message (blocks while the peer's buffer is full)."""
        self.sock.sendall(_HEADER.pack(len(payload)) + payload)

    def send(self, obj: Any) -> None:
        """Pickle and send one message."""
        self.send_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))

    def _take(self) -> Any | None:
        buf = self._buf
        if len(buf) < _HEADER.size:
            return None
        (n,) = _HEADER.unpack_from(buf)
        if n > MAX_MESSAGE:
            raise EOFError(f"recorder link: message length {n} B exceeds {MAX_MESSAGE} B")
        end = _HEADER.size + n
        if len(buf) < end:
            return None
        obj = pickle.loads(memoryview(buf)[_HEADER.size : end])
        del buf[:end]
        return obj

    def _fill(self, timeout_s: float | None) -> bool:
        """Read what is available within ``timeout_s`` [s]; False when nothing came.
        Raises EOFError once the peer has closed and everything before was taken."""
        if self._eof:
            raise EOFError("recorder link: the peer closed the socket")
        if timeout_s is not None:
            ready, _, _ = select.select([self.sock], [], [], timeout_s)
            if not ready:
                return False
        n = self.sock.recv_into(self._chunk)
        if not n:
            self._eof = True
            return False
        self._buf += self._view[:n]
        return True

    def recv(self, timeout_s: float | None) -> Any | None:
        """The next message, or ``None`` when none is complete within ``timeout_s`` [s]
        (``None``: wait as long as it takes)."""
        obj = self._take()
        if obj is not None:
            return obj
        while self._fill(timeout_s):
            obj = self._take()
            if obj is not None:
                return obj
        if self._eof:
            raise EOFError("recorder link: the peer closed the socket")
        return None

    def poll(self) -> list[Any]:
        """Every complete message that has already arrived, without waiting."""
        out: list[Any] = []
        while True:
            obj = self._take()
            if obj is not None:
                out.append(obj)
                continue
            if out and self._eof:
                return out  # the EOFError comes with the next call
            if not self._fill(0.0):
                if self._eof and not out:
                    raise EOFError("recorder link: the peer closed the socket")
                return out

    def drain(self, timeout_s: float) -> bool:
        """Read and throw away raw bytes until the peer closes (True) or ``timeout_s``
        [s] passes (False); the framing is not kept, so nothing can be received after."""
        self._buf.clear()
        deadline = time.monotonic() + timeout_s
        while not self._eof:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            ready, _, _ = select.select([self.sock], [], [], left)
            if ready and not self.sock.recv_into(self._chunk):
                self._eof = True
        return True

    def close(self) -> None:
        """Close this end."""
        self.sock.close()
