"""The messages of one channel of a complete MCAP file, read through its indexes.

Contract: :func:`fixed_payloads` and :func:`channel_messages` return the log times and
the payloads of every message of one channel, in file order, exactly as the mcap
library's ``make_reader(f).iter_messages(topics=[topic], log_time_order=False)``
yields them (tests/test_logread.py holds them to that). They need a complete file
(the library's summary, with its chunk indexes) and message indexes after the chunks
(the library writer's default); they return None when the file does not have them,
and the caller reads the file with the library reader instead.

Why it exists: the library reader parses every record of every chunk in Python
(about ten messages of the daemon per cycle) to yield the one channel replay needs.
This reads the chunks with the library's :class:`mcap.records.Chunk` and
:func:`mcap.stream_reader.get_chunk_data_stream` (which decompresses and checks the
CRC), reads each chunk's MessageIndex record of the channel (channel id u16, byte
length u32, then (log time u64, offset u64) entries) in one ``np.frombuffer``, and
takes the channel's messages out of the decompressed chunk at those offsets: for a
fixed-layout channel in one numpy gather, else one slice per message (for the sparse
channels, transitions and faults). Chunks without a message of the channel are not
read at all.
"""

from __future__ import annotations

from typing import IO, Any

import numpy as np
import numpy.typing as npt
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Chunk
from mcap.stream_reader import get_chunk_data_stream

_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
"""Bytes of a Message record before its data: opcode, length, channel id, sequence,
log time, publish time."""
_OPCODE_MESSAGE = 0x05
_RECORD_HEAD = 1 + 8
"""Opcode and length of any record."""


_OPCODE_MESSAGE_INDEX = 0x07
_ENTRY = np.dtype([("t", "<u8"), ("o", "<u8")])


class FixedLayoutMismatch(ValueError):
    """A message of the channel does not have the expected size."""


def _index_entries(stream: IO[bytes], at: int, channel_id: int) -> npt.NDArray[Any]:
    """The (t, o) entries of the MessageIndex record at byte ``at``."""
    stream.seek(at)
    head = stream.read(_RECORD_HEAD + 6)
    if len(head) < _RECORD_HEAD + 6:
        raise McapError(f"the file ends inside the message index at byte {at}")
    opcode, length = head[0], int.from_bytes(head[1:9], "little")
    cid, n = int.from_bytes(head[9:11], "little"), int.from_bytes(head[11:15], "little")
    if opcode != _OPCODE_MESSAGE_INDEX or cid != channel_id or n != length - 6 or n % 16:
        raise McapError(f"no message index of channel {channel_id} at byte {at}")
    entries: npt.NDArray[Any] = np.frombuffer(stream.read(n), dtype=_ENTRY)
    return entries


def _chunk_bytes(stream: IO[bytes], chunk_start: int) -> npt.NDArray[np.uint8]:
    """The decompressed, CRC-checked records of the chunk at ``chunk_start``."""
    stream.seek(chunk_start + _RECORD_HEAD)
    chunk = Chunk.read(ReadDataStream(stream))
    data_stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    return np.frombuffer(data_stream.read(n), dtype=np.uint8)


def _chunks(
    stream: IO[bytes], summary: Any, channel_id: int
) -> list[tuple[npt.NDArray[np.uint8], npt.NDArray[Any]]] | None:
    """(chunk records, index entries) of every chunk that holds the channel."""
    if summary is None or not summary.chunk_indexes:
        return None
    out = []
    for ci in summary.chunk_indexes:
        if not ci.message_index_offsets:
            return None  # a chunk without message indexes: the library reader reads it
        at = ci.message_index_offsets.get(channel_id)
        if at is None:
            continue
        entries = _index_entries(stream, at, channel_id)
        if entries.size:
            out.append((_chunk_bytes(stream, ci.chunk_start_offset), entries))
    return out


def _lengths(data: npt.NDArray[np.uint8], offsets: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
    """The payload lengths of the Message records at ``offsets``; raises McapError
    when one is not a Message record or runs past its chunk."""
    if offsets.size and offsets.max() + _MESSAGE_HEAD > data.size:
        raise McapError("a message index points past its chunk")
    heads = data[offsets[:, None] + np.arange(_RECORD_HEAD)]
    lengths: npt.NDArray[Any] = heads[:, 1:].copy().view("<u8")[:, 0].astype(np.int64) - (
        _MESSAGE_HEAD - _RECORD_HEAD
    )
    if np.any(heads[:, 0] != _OPCODE_MESSAGE) or np.any(lengths < 0):
        raise McapError("a message index points at something else than a message")
    if np.any(offsets + _MESSAGE_HEAD + lengths > data.size):
        raise McapError("a message runs past its chunk")
    return lengths


def channel_messages(
    stream: IO[bytes], summary: Any, channel_id: int
) -> tuple[npt.NDArray[np.int64], list[bytes]] | None:
    """(log times [ns], payloads) of channel ``channel_id``; see the module contract."""
    chunks = _chunks(stream, summary, channel_id)
    if chunks is None:
        return None
    times: list[npt.NDArray[np.int64]] = []
    payloads: list[bytes] = []
    for data, entries in chunks:
        offsets = entries["o"].astype(np.int64)
        lengths = _lengths(data, offsets)
        raw = data.tobytes()
        starts = (offsets + _MESSAGE_HEAD).tolist()
        payloads += [raw[a : a + n] for a, n in zip(starts, lengths.tolist(), strict=True)]
        times.append(entries["t"].astype(np.int64))
    t = np.concatenate(times) if times else np.zeros(0, dtype=np.int64)
    return t, payloads


def fixed_payloads(
    stream: IO[bytes], summary: Any, channel_id: int, size: int
) -> tuple[npt.NDArray[np.int64], bytes] | None:
    """(log times [ns], the joined payloads) of channel ``channel_id`` of the file
    ``stream``, whose library summary is ``summary`` (``make_reader(stream).
    get_summary()``); None without chunk or message indexes. Raises
    :class:`FixedLayoutMismatch` when a message is not ``size`` bytes long, McapError
    for an index that does not fit its chunk, and the library's errors for a damaged
    chunk (CRC, decompression)."""
    chunks = _chunks(stream, summary, channel_id)
    if chunks is None:
        return None
    if not chunks:
        return np.zeros(0, dtype=np.int64), b""
    # all chunks side by side: one check and one gather for the whole file
    base = np.cumsum([0] + [d.size for d, _ in chunks[:-1]], dtype=np.int64)
    data = np.concatenate([d for d, _ in chunks])
    offsets = np.concatenate(
        [e["o"].astype(np.int64) + b for (_, e), b in zip(chunks, base.tolist(), strict=True)]
    )
    if np.any(_lengths(data, offsets) != size):
        raise FixedLayoutMismatch(
            f"a message of channel {channel_id} is not a {size}-byte fixed-layout message"
        )
    span = np.arange(size, dtype=np.int64)
    payloads = data[(offsets + _MESSAGE_HEAD)[:, None] + span]
    times = np.concatenate([e["t"] for _, e in chunks]).astype(np.int64)
    return times, payloads.tobytes()
