"""The payloads of one fixed-layout channel of a complete MCAP file, through its indexes.

Contract: :func:`fixed_payloads` returns the log times and the payloads of every
message of one channel whose payloads all have ``size`` bytes, in file order, exactly
as the mcap library's ``make_reader(f).iter_messages(topics=[topic],
log_time_order=False)`` yields them (tests/test_logread.py holds it to that). It
needs a complete file (the library's summary, with its chunk indexes) and message
indexes after the chunks (the library writer's default); it returns None when the file
does not have them, and the caller reads the file with the library reader instead.

Why it exists: the library reader parses every record of every chunk in Python
(about 9 messages of the daemon per cycle) to yield the one channel replay needs;
this reads the same chunks with the library's record classes
(:class:`mcap.records.Chunk`, :class:`mcap.records.MessageIndex`,
:func:`mcap.stream_reader.get_chunk_data_stream`, which decompresses and checks the
CRC) and takes the channel's messages out of each decompressed chunk at the offsets
of its message index, all of them in one numpy gather.
"""

from __future__ import annotations

from typing import IO, Any

import numpy as np
import numpy.typing as npt
from mcap.data_stream import ReadDataStream
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import get_chunk_data_stream

_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
"""Bytes of a Message record before its data: opcode, length, channel id, sequence,
log time, publish time."""
_OPCODE_MESSAGE = 0x05
_RECORD_HEAD = 1 + 8
"""Opcode and length of any record."""


class FixedLayoutMismatch(ValueError):
    """A message of the channel does not have the expected size."""


def fixed_payloads(
    stream: IO[bytes], summary: Any, channel_id: int, size: int
) -> tuple[npt.NDArray[np.int64], bytes] | None:
    """(log times [ns], the joined payloads) of channel ``channel_id`` of the file
    ``stream``, whose library summary is ``summary`` (``make_reader(stream).
    get_summary()``); None without chunk or message indexes. Raises
    :class:`FixedLayoutMismatch` when a message is not ``size`` bytes long, and the
    library's errors for a damaged chunk (CRC, decompression)."""
    if summary is None or not summary.chunk_indexes:
        return None
    times: list[npt.NDArray[np.int64]] = []
    payloads: list[npt.NDArray[np.uint8]] = []
    span = np.arange(size, dtype=np.int64)
    for ci in summary.chunk_indexes:
        if not ci.message_index_offsets:
            return None  # a chunk without message indexes: the library reader reads it
        at = ci.message_index_offsets.get(channel_id)
        if at is None:
            continue
        stream.seek(at + _RECORD_HEAD)
        entries = MessageIndex.read(ReadDataStream(stream)).records
        if not entries:
            continue
        stream.seek(ci.chunk_start_offset + _RECORD_HEAD)
        chunk = Chunk.read(ReadDataStream(stream))
        data_stream, n = get_chunk_data_stream(chunk, validate_crc=True)
        data = np.frombuffer(data_stream.read(n), dtype=np.uint8)
        index = np.asarray(entries, dtype=np.int64).reshape(-1, 2)
        offsets = index[:, 1]
        if offsets.max() + _MESSAGE_HEAD + size > n:
            raise FixedLayoutMismatch(f"a message of channel {channel_id} runs past its chunk")
        heads = data[offsets[:, None] + np.arange(_RECORD_HEAD)]
        lengths = heads[:, 1:].copy().view("<u8")[:, 0]
        if np.any(heads[:, 0] != _OPCODE_MESSAGE) or np.any(
            lengths != _MESSAGE_HEAD - _RECORD_HEAD + size
        ):
            raise FixedLayoutMismatch(
                f"a message of channel {channel_id} is not a {size}-byte fixed-layout message"
            )
        payloads.append(data[(offsets + _MESSAGE_HEAD)[:, None] + span].ravel())
        times.append(index[:, 0])
    if not times:
        return np.zeros(0, dtype=np.int64), b""
    return np.concatenate(times), np.concatenate(payloads).tobytes()
