"""End-to-end protection of the CAN frames, in the manner of AUTOSAR E2E profile 2.

Layout (every frame of config/rig.dbc):

- byte 0: CRC-8/2F ("CRC-8/AUTOSAR": poly 0x2F, init 0xFF, final xor 0xFF, no reflection)
  over bytes 1..n-1 of the frame followed by one DataID byte;
- byte 1, low nibble: the alive counter 0..15, incremented by one per transmission;
- the DataID is ``DataIDList[counter]``, a per-frame list of 16 bytes in the DBC
  (attribute ``E2EDataIDList``). The lists of all frames are disjoint, so a frame that
  reaches the wrong id fails its CRC. This is the same computation as
  ``cantools.autosar.compute_profile2_crc``; tests/test_codec_cantools.py checks it.

Receive side (:class:`E2EReceiver`), one per frame id, checked in this order:

1. wrong length -> ``LENGTH``; CRC mismatch -> ``CRC``;
2. counter equal to the last accepted one -> ``REPEATED`` (a frozen sender);
3. counter delta (mod 16) above ``max_delta`` -> ``SEQUENCE`` (a jump, or an older frame
   arriving out of order, which shows as a delta of 15): rejected, and the receiver
   re-synchronises;
4. after start, a timeout or a sequence error, the receiver needs two consecutive frames
   (delta 1) before it accepts data again: the first is reported as ``SYNC`` (not
   used). A sender with a frozen counter is therefore never accepted;
5. otherwise ``OK``; a delta of 2..max_delta counts the skipped frames as ``lost``.

Staleness: :meth:`E2EReceiver.stale` is true when no ``OK`` frame has arrived for more
than ``timeout`` seconds of loop time; each such episode counts once as ``timeout``.

Nothing here allocates per frame, logs or raises in ``protect``/``check``/``stale``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from roller_rig.drivers.codec import FrameCodec
from roller_rig.rig.errors import ConfigError

CRC8_POLY = 0x2F
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _make_table(CRC8_POLY)


def crc8_autosar(data: bytes | bytearray | memoryview, init: int = CRC8_INIT) -> int:
    """CRC-8/AUTOSAR (poly 0x2F) of ``data``; the check value of b"123456789" is 0xDF."""
    crc = init
    table = CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOROUT


CrcFn = Callable[[bytes | bytearray | memoryview, int], int]


def _profile2_crc_fn(length: int) -> CrcFn:
    """An unrolled ``crc(data, data_id)`` over data[1:length] + data_id, for one length."""
    expr = f"{CRC8_INIT}"
    for i in range(1, length):
        expr = f"T[{expr} ^ d[{i}]]"
    expr = f"T[{expr} ^ did] ^ {CRC8_XOROUT}"
    ns: dict[str, Any] = {"T": CRC8_TABLE}
    exec(f"def crc(d, did):\n    return {expr}\n", ns)  # generated from a fixed template
    fn: CrcFn = ns["crc"]
    return fn


def profile2_crc(data: bytes | bytearray | memoryview, data_ids: Sequence[int]) -> int:
    """The profile-2 CRC of a whole frame (DataID chosen by the counter in ``data[1]``)."""
    did = data_ids[data[1] & 0x0F]
    return crc8_autosar(bytes(data[1:]) + bytes([did]))


def _require_e2e(frame: FrameCodec) -> tuple[int, ...]:
    if frame.data_ids is None:
        raise ConfigError(f"frame {frame.name} carries no E2E profile-2 fields")
    return frame.data_ids


class E2ESender:
    """Transmit side for one frame: increments the counter and writes the CRC.

    Fault-injection knobs for the plant simulator: ``frozen = True`` keeps the counter
    from advancing; ``corrupt_crc = True`` sends a wrong CRC (the right one xor 0xFF).
    """

    __slots__ = ("_crc", "_ids", "corrupt_crc", "counter", "frame", "frozen")

    def __init__(self, frame: FrameCodec, start_counter: int = 0) -> None:
        self.frame = frame
        self._ids = _require_e2e(frame)
        self._crc = _profile2_crc_fn(frame.length)
        self.counter = start_counter & 0x0F
        """The counter of the frame sent last (the next one gets counter + 1)."""
        self.frozen = False
        self.corrupt_crc = False

    def protect(self, buf: bytearray) -> None:
        """Set the next counter and the CRC in ``buf`` (the frame's bytes) in place."""
        c = self.counter if self.frozen else (self.counter + 1) & 0x0F
        self.counter = c
        buf[1] = (buf[1] & 0xF0) | c
        crc = self._crc(buf, self._ids[c])
        buf[0] = crc ^ 0xFF if self.corrupt_crc else crc

    def encode_into(self, buf: bytearray, values: Sequence[float]) -> None:
        """Pack the payload signals (``frame.payload_names`` order) and protect ``buf``.

        Raises :class:`drivers.codec.SignalRangeError` for an out-of-range value; callers
        on the hot path clamp first.
        """
        self.frame.encode_payload_into(buf, values)
        self.protect(buf)


class E2EStatus(IntEnum):
    """Result of checking one received frame."""

    OK = 0
    CRC = 1
    LENGTH = 2
    REPEATED = 3
    SEQUENCE = 4
    SYNC = 5


@dataclass(frozen=True, slots=True)
class E2ECounts:
    """Per-frame check counts since the receiver was created (each a number of frames,
    except ``timeout``, a number of stale episodes, and ``lost``, skipped counters)."""

    ok: int
    crc: int
    length: int
    repeated: int
    sequence: int
    sync: int
    lost: int
    timeout: int

    @property
    def errors(self) -> int:
        """All rejected frames plus timeouts (``sync`` and ``lost`` excluded)."""
        return self.crc + self.length + self.repeated + self.sequence + self.timeout


class E2EReceiver:
    """Receive-side checks for one frame id.

    ``timeout``: seconds of loop time without an ``OK`` frame after which the data is
    stale. ``max_delta``: the largest accepted counter step (1 = no loss tolerated;
    2 = one lost frame tolerated and counted as ``lost``).
    """

    __slots__ = (
        "_crc",
        "_ids",
        "_last",
        "_seen_ok",
        "_stale",
        "_synced",
        "frame",
        "last_ok_t",
        "max_delta",
        "n_crc",
        "n_length",
        "n_lost",
        "n_ok",
        "n_repeated",
        "n_sequence",
        "n_sync",
        "n_timeout",
        "timeout",
    )

    def __init__(self, frame: FrameCodec, timeout: float, max_delta: int = 2, t0: float = 0.0):
        if not timeout > 0.0:
            raise ConfigError(f"frame {frame.name}: E2E timeout must be > 0 s, got {timeout!r}")
        if not 1 <= max_delta <= 14:
            raise ConfigError(f"frame {frame.name}: max_delta must be in 1..14, got {max_delta}")
        self.frame = frame
        self._ids = _require_e2e(frame)
        self._crc = _profile2_crc_fn(frame.length)
        self.timeout = timeout
        self.max_delta = max_delta
        self.n_ok = self.n_crc = self.n_length = self.n_repeated = 0
        self.n_sequence = self.n_sync = self.n_lost = self.n_timeout = 0
        self._last = -1
        self._synced = False
        self._stale = False
        self._seen_ok = False
        self.last_ok_t = t0
        """Loop time of the last ``OK`` frame [s] (or of :meth:`reset`)."""

    def reset(self, t: float) -> None:
        """Start (again) at loop time ``t`` [s]: forget the counter, restart the timeout."""
        self._last = -1
        self._synced = False
        self._stale = False
        self._seen_ok = False
        self.last_ok_t = t

    def check(self, data: bytes | bytearray | memoryview, t: float) -> E2EStatus:
        """Check one received frame at loop time ``t`` [s]; only ``OK`` data may be used."""
        if len(data) != self.frame.length:
            self.n_length += 1
            return E2EStatus.LENGTH
        c = data[1] & 0x0F
        if self._crc(data, self._ids[c]) != data[0]:
            self.n_crc += 1
            return E2EStatus.CRC
        last = self._last
        if last < 0:
            self._last = c
            self.n_sync += 1
            return E2EStatus.SYNC
        delta = (c - last) & 0x0F
        if delta == 0:
            self.n_repeated += 1
            return E2EStatus.REPEATED
        self._last = c
        if not self._synced:
            if delta != 1:
                self.n_sync += 1
                return E2EStatus.SYNC
            self._synced = True
        elif delta > self.max_delta:
            self._synced = False
            self.n_sequence += 1
            return E2EStatus.SEQUENCE
        else:
            self.n_lost += delta - 1
        self.n_ok += 1
        self.last_ok_t = t
        self._stale = False
        self._seen_ok = True
        return E2EStatus.OK

    def stale(self, t: float) -> bool:
        """True if no ``OK`` frame arrived in the last ``timeout`` seconds before ``t``.

        A timeout counts (``timeout``, an E2E error) only once the frame has been
        received since :meth:`reset`: a frame that has not arrived yet (the plant still
        starting, the link not up) is stale, but its absence is for the watchdogs on
        missing frames and heartbeats (rig/daemon/safety.py), not an end-to-end failure; at
        start-up every consumed frame would otherwise count one.
        """
        if t - self.last_ok_t > self.timeout:
            if not self._stale:
                self._stale = True
                if self._seen_ok:
                    self.n_timeout += 1
                self._last = -1
                self._synced = False
            return True
        return False

    def counts(self) -> E2ECounts:
        """A snapshot of the counters (allocates: call it at the health-snapshot rate)."""
        return E2ECounts(
            ok=self.n_ok,
            crc=self.n_crc,
            length=self.n_length,
            repeated=self.n_repeated,
            sequence=self.n_sequence,
            sync=self.n_sync,
            lost=self.n_lost,
            timeout=self.n_timeout,
        )
