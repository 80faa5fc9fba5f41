"""Worst-case bus load from the DBC's cycle times and the bit rates.

Classic CAN (ISO 11898-1), worst-case bit stuffing (Davis, Burns, Bril, Lukkien,
"Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised",
Real-Time Systems 35, 2007, eq. 1)::

    bits(n) = g + 8 n + 13 + floor((g + 8 n - 1) / 4)

with n data bytes, g = 34 stuffable header/CRC bits for an 11-bit id (SOF, id, RTR, IDE,
r0, DLC, CRC-15) or g = 54 for a 29-bit id, and 13 unstuffed trailer bits (CRC
delimiter, ACK slot and delimiter, 7 EOF bits, 3 intermission bits).

CAN FD (ISO 11898-1:2015) with bit-rate switch, counted per phase:

- arbitration phase at the nominal rate: SOF, id (11, or 11+SRR+IDE+18), RRS, IDE, FDF,
  res, BRS = 17 bits (36 extended) with worst-case dynamic stuffing floor((L - 1) / 4);
  after the data phase ACK slot, ACK delimiter, 7 EOF and 3 intermission bits = 12 bits;
- data phase at the data rate: ESI + DLC (5 bits) + 8 n data bits with worst-case dynamic
  stuffing ceil(L / 4) (the stuff condition carries over from the arbitration phase, so
  the first stuff bit may come early); then the stuff count (4 bits), CRC-17 (n <= 16)
  or CRC-21 (n > 16), with fixed stuff bits (one before the stuff count and one after
  every 4 bits: 6 for CRC-17, 7 for CRC-21), and the CRC delimiter (1 bit).

n is rounded up to the next valid FD length (0..8, 12, 16, 20, 24, 32, 48, 64).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from roller_rig.drivers.codec import FrameCodec
from roller_rig.rig.errors import ConfigError

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case length of a classic CAN data frame with ``n_bytes`` (0..8) [bit]."""
    if not 0 <= n_bytes <= 8:
        raise ConfigError(f"a classic CAN frame carries 0..8 bytes, not {n_bytes}")
    g = 54 if extended else 34
    return g + 8 * n_bytes + 13 + (g + 8 * n_bytes - 1) // 4


def fd_length(n_bytes: int) -> int:
    """The smallest valid CAN FD data length holding ``n_bytes`` [byte]."""
    for n in FD_LENGTHS:
        if n >= n_bytes:
            return n
    raise ConfigError(f"a CAN FD frame carries at most 64 bytes, not {n_bytes}")


def fd_frame_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case (nominal-rate bits, data-rate bits) of a CAN FD frame with BRS."""
    n = fd_length(n_bytes)
    arb = 36 if extended else 17
    nominal = arb + (arb - 1) // 4 + 12
    dyn = 5 + 8 * n
    crc_bits, fixed_stuff = (17, 6) if n <= 16 else (21, 7)
    data = dyn + (dyn + 3) // 4 + 4 + crc_bits + fixed_stuff + 1
    return nominal, data


@dataclass(frozen=True, slots=True)
class FrameLoad:
    """Contribution of one cyclic frame: ``time`` on the bus per transmission [s],
    ``period`` [s], ``load`` = time / period (fraction of the bus)."""

    name: str
    frame_id: int
    n_bytes: int
    bits: int
    time: float
    period: float
    load: float


@dataclass(frozen=True, slots=True)
class BusLoad:
    """Worst-case load of all cyclic frames; ``total`` is a fraction (0.5 = 50 %)."""

    frames: tuple[FrameLoad, ...]
    total: float
    fd: bool
    bitrate: float
    data_bitrate: float
    event_frames: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """What the load computation needs of a frame: period [s] (None: not cyclic)."""

    name: str
    frame_id: int
    n_bytes: int
    extended: bool
    period: float | None


def bus_load(
    frames: Iterable[FrameSpec],
    bitrate: float = 1_000_000.0,
    fd: bool = False,
    data_bitrate: float | None = None,
) -> BusLoad:
    """Worst-case load of ``frames`` at ``bitrate`` [bit/s] (and ``data_bitrate`` for FD)."""
    if not bitrate > 0:
        raise ConfigError(f"bit rate must be > 0 bit/s, got {bitrate!r}")
    dbr = bitrate if data_bitrate is None else data_bitrate
    if fd and not dbr > 0:
        raise ConfigError(f"data bit rate must be > 0 bit/s, got {dbr!r}")
    loads: list[FrameLoad] = []
    events: list[str] = []
    for f in frames:
        if f.period is None or f.period <= 0:
            events.append(f.name)
            continue
        if fd:
            nom, dat = fd_frame_bits(f.n_bytes, f.extended)
            bits = nom + dat
            time = nom / bitrate + dat / dbr
        else:
            bits = classic_frame_bits(f.n_bytes, f.extended)
            time = bits / bitrate
        loads.append(
            FrameLoad(f.name, f.frame_id, f.n_bytes, bits, time, f.period, time / f.period)
        )
    return BusLoad(
        frames=tuple(loads),
        total=sum(fl.load for fl in loads),
        fd=fd,
        bitrate=float(bitrate),
        data_bitrate=float(dbr),
        event_frames=tuple(events),
    )


def specs_from_codec(frames: Iterable[FrameCodec]) -> list[FrameSpec]:
    """FrameSpecs of compiled DBC frames (their DLC, id format and GenMsgCycleTime)."""
    return [FrameSpec(f.name, f.frame_id, f.length, f.is_extended, f.cycle_time) for f in frames]
