"""The messages of one channel of a complete MCAP file, read through its indexes.

Contract: :func:`fixed_payloads` and :func:`channel_messages` return the log times and
the payloads of every message of one channel, in file order, exactly as the mcap
library's ``make_reader(f).iter_messages(topics=[topic], log_time_order=False)``
yields them (tests/test_logread.py holds them to that). They need a complete file
(the library's summary, with its chunk indexes) and message indexes after the chunks
(what the recorder's writer writes); they return None when the file does not have them,
and the caller reads the file with the library reader instead.

Why it exists: the library reader parses every record of every chunk in Python
(about ten messages of the daemon per cycle) to yield the one channel replay needs.
This reads the chunks with the library's :class:`mcap.records.Chunk` and
:func:`mcap.stream_reader.get_chunk_data_stream` (which decompresses and checks the
CRC), reads each chunk's MessageIndex record of the channel (channel id u16, byte
length u32, then (log time u64, offset u64) entries) in one ``np.frombuffer``, and
takes the channel's messages out of the decompressed chunk at those offsets: for a
fixed-layout channel as one bytes slice per message, checked and stripped of their
record headers in one numpy array; else one slice per message (for the sparse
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


def _chunk_bytes(stream: IO[bytes], chunk_start: int) -> bytes:
    """The decompressed, CRC-checked records of the chunk at ``chunk_start``."""
    stream.seek(chunk_start + _RECORD_HEAD)
    chunk = Chunk.read(ReadDataStream(stream))
    data_stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    data: bytes = data_stream.read(n)
    return data


def _chunks(
    stream: IO[bytes], summary: Any, channel_id: int
) -> list[tuple[bytes, npt.NDArray[Any]]] | None:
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


def _times(chunks: list[tuple[bytes, npt.NDArray[Any]]]) -> npt.NDArray[np.int64]:
    """The log times of the index entries of ``chunks``, in file order [ns]."""
    times = [e["t"] for _, e in chunks]
    return np.concatenate(times).astype(np.int64) if times else np.zeros(0, dtype=np.int64)


def _message_at(data: bytes, at: int) -> bytes:
    """The payload of the Message record at byte ``at`` of a chunk's records."""
    if data[at : at + 1] != bytes((_OPCODE_MESSAGE,)):
        raise McapError("a message index points at something else than a message")
    length = int.from_bytes(data[at + 1 : at + _RECORD_HEAD], "little")
    end = at + _RECORD_HEAD + length
    if length < _MESSAGE_HEAD - _RECORD_HEAD or end > len(data):
        raise McapError("a message runs past its chunk")
    return data[at + _MESSAGE_HEAD : end]


def channel_messages(
    stream: IO[bytes], summary: Any, channel_id: int
) -> tuple[npt.NDArray[np.int64], list[bytes]] | None:
    """(log times [ns], payloads) of channel ``channel_id``; see the module contract."""
    chunks = _chunks(stream, summary, channel_id)
    if chunks is None:
        return None
    return _times(chunks), [_message_at(data, o) for data, e in chunks for o in e["o"].tolist()]


def fixed_payloads(
    stream: IO[bytes], summary: Any, channel_id: int, size: int
) -> tuple[npt.NDArray[np.int64], bytes] | None:
    """(log times [ns], the joined payloads) of channel ``channel_id`` of the file
    ``stream``, whose library summary is ``summary`` (``make_reader(stream).
    get_summary()``); None without chunk or message indexes. Raises
    :class:`FixedLayoutMismatch` when a message is not ``size`` bytes long, and the
    library's errors for a damaged chunk (CRC, decompression). The records are cut
    out of their chunks as bytes, then checked and stripped in one numpy array."""
    chunks = _chunks(stream, summary, channel_id)
    if chunks is None:
        return None
    record = _MESSAGE_HEAD + size
    parts = [data[o : o + record] for data, e in chunks for o in e["o"].tolist()]
    joined = b"".join(parts)
    if len(joined) != record * len(parts):
        raise FixedLayoutMismatch(f"a message of channel {channel_id} runs past its chunk")
    recs = np.frombuffer(joined, dtype=np.uint8).reshape(-1, record)
    lengths = recs[:, 1:_RECORD_HEAD].copy().view("<u8")[:, 0]
    if np.any(recs[:, 0] != _OPCODE_MESSAGE) or np.any(lengths != record - _RECORD_HEAD):
        raise FixedLayoutMismatch(
            f"a message of channel {channel_id} is not a {size}-byte fixed-layout message"
        )
    return _times(chunks), recs[:, _MESSAGE_HEAD:].tobytes()
