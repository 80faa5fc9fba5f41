"""Reading recordings back: channels, counts, drops, faults, messages and arrays.

Every function here reads the file sequentially with mcap's :class:`StreamReader`
and tolerates a file that ends early (a recording whose process was killed): it
returns what the complete chunks hold and marks the result ``truncated``. A chunk
that was cut off, or whose CRC does not match, ends the reading there. Messages
come in file order, which is the order they were pushed.

A file that is not an MCAP file at all, or does not exist, raises
:class:`rig.errors.LogFormatError`.
"""

from __future__ import annotations

import base64
import dataclasses
import itertools
import json
import math
import mmap
import struct
import zlib
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson
from mcap import stream_reader as _mcap_stream
from mcap.data_stream import ReadDataStream
from mcap.exceptions import RecordLengthLimitExceeded, UnsupportedCompressionError
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from roller_rig.rig.errors import LogFormatError
from roller_rig.rig.recording.recorder import (
    CAN_FRAME_SCHEMA,
    FAULT_SCHEMA,
    RECORDER_STATUS_TOPIC,
    SUMMARY_METADATA,
    TRANSITION_SCHEMA,
)


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a recording.

    fields: the ordered field names of its messages (from the channel metadata, or
    the JSON Schema's properties); count: messages read; first_ns/last_ns: their
    log time range [ns] (0 when the channel has no message).
    """

    id: int
    topic: str
    schema_name: str
    schema: Mapping[str, Any]
    fields: tuple[str, ...]
    message_encoding: str
    metadata: Mapping[str, str]
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def is_frame_channel(self) -> bool:
        """True for CAN frame channels (schema ``rig.CanFrame``)."""
        return self.schema_name == CAN_FRAME_SCHEMA


@dataclass(frozen=True)
class LogMessage:
    """One decoded message: topic, log time [ns] and the JSON object as a dict."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass(frozen=True)
class CanFrameRecord:
    """One CAN frame from a frame channel; ``t_ns`` is its log time [ns]."""

    topic: str
    bus: str
    direction: str
    t_ns: int
    can_id: int
    is_fd: bool
    is_extended: bool
    is_error: bool
    bitrate_switch: bool
    error_state_indicator: bool
    dlc: int
    data: bytes


@dataclass(frozen=True)
class LogInfo:
    """What ``rig log info`` shows.

    complete: the file ends with its footer (clean stop). truncated_reason says where
    and why reading stopped otherwise. drops: queue drops from the recorder summary
    (clean stop) or from its last status message (killed recording), None if neither
    exists; drops_source says which. transitions and faults: the messages of
    channels with schema ``rig.StateTransition`` and ``rig.Fault``.
    """

    path: str
    complete: bool
    truncated_reason: str
    channels: tuple[ChannelInfo, ...]
    message_count: int
    start_ns: int
    end_ns: int
    drops: int | None
    drops_source: str
    invalid: int | None
    metadata: Mapping[str, Mapping[str, str]]
    attachments: tuple[str, ...]
    transitions: tuple[LogMessage, ...] = field(default=())
    faults: tuple[LogMessage, ...] = field(default=())

    @property
    def duration_s(self) -> float:
        """Time from the first to the last message [s]."""
        return (self.end_ns - self.start_ns) * 1e-9 if self.message_count else 0.0


def _describe(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class _Scan:
    """A tolerant sequential pass over a recording."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, Attachment] = {}
        self.complete = False
        self.truncated_reason = ""

    def records(self) -> Iterator[Channel | Message]:
        """Yield channels and messages in file order, collecting the rest on the way."""
        try:
            fh = self.path.open("rb")
        except OSError as exc:
            raise LogFormatError(f"{self.path}: cannot open: {exc}") from exc
        with fh:
            head = fh.read(8)
            if head != b"\x89MCAP0\r\n":
                raise LogFormatError(f"{self.path}: not an MCAP file")
            fh.seek(0)
            reader = StreamReader(fh, emit_chunks=True, record_size_limit=1 << 31)
            it = iter(reader.records)
            while True:
                try:
                    record = next(it)
                except StopIteration:
                    break
                except Exception as exc:  # a torn record at the end of a killed recording
                    self.complete = False
                    self.truncated_reason = (
                        f"file ends inside a record at byte {fh.tell()} ({_describe(exc)})"
                    )
                    return
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # cut-off chunk: decompression or CRC fails
                        self.truncated_reason = f"last chunk is incomplete ({_describe(exc)})"
                        return
                    for r in inner:
                        if isinstance(r, Schema):
                            self.schemas[r.id] = r
                        elif isinstance(r, Channel):
                            self.channels[r.id] = r
                            yield r
                        elif isinstance(r, Message):
                            yield r
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                    yield record
                elif isinstance(record, Message):
                    yield record
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    self.attachments[record.name] = record
                elif isinstance(record, Footer):
                    self.complete = True
            if not self.complete and not self.truncated_reason:
                self.truncated_reason = "file has no footer"

    def channel_info(self, ch: Channel) -> ChannelInfo:
        schema = self.schemas.get(ch.schema_id)
        schema_name = schema.name if schema else ""
        try:
            schema_doc: dict[str, Any] = json.loads(schema.data) if schema else {}
        except ValueError:
            schema_doc = {}
        if ch.metadata.get("fields"):
            fields = tuple(ch.metadata["fields"].split(","))
        else:
            fields = tuple(schema_doc.get("properties", {}))
        meta = {k: v for k, v in ch.metadata.items() if k != "fields"}
        return ChannelInfo(
            id=ch.id,
            topic=ch.topic,
            schema_name=schema_name,
            schema=schema_doc,
            fields=fields,
            message_encoding=ch.message_encoding,
            metadata=meta,
        )


def _decode(data: bytes, ch: Channel, path: Path) -> dict[str, Any]:
    if ch.message_encoding != "json":
        raise LogFormatError(
            f"{path}: topic {ch.topic!r} has encoding {ch.message_encoding!r}, not json"
        )
    try:
        obj = json.loads(data)
    except ValueError as exc:
        raise LogFormatError(f"{path}: a message of {ch.topic!r} is not JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise LogFormatError(f"{path}: a message of {ch.topic!r} is not a JSON object")
    return obj


def read_info(path: str | Path) -> LogInfo:
    """Channels, counts, duration, drops, transitions and faults of a recording."""
    return scan_log(path).info


@dataclasses.dataclass(frozen=True)
class TopicColumns:
    """The messages of one topic, column by column, in file order.

    t_ns: their log times [ns]. values: one array per field asked for: kind
    ``"float"`` gives float64 (JSON null or an absent field: NaN), kind ``"bool"``
    gives bool (``bool(value)``; null or absent: False).
    """

    t_ns: npt.NDArray[np.int64]
    values: dict[str, npt.NDArray[Any]]


@dataclasses.dataclass(frozen=True)
class LogScan:
    """One pass over a recording: its info, the decoded messages of the topics asked
    for (in file order, per topic), the columns asked for and the attachments' data by
    name."""

    info: LogInfo
    messages: dict[str, list[LogMessage]]
    attachments: dict[str, bytes]
    columns: dict[str, TopicColumns] = field(default_factory=dict)


COLUMN_KINDS = ("float", "bool")
"""What :func:`scan_log` ``columns`` can ask for per field."""


def scan_log(
    path: str | Path,
    topics: Collection[str] = (),
    *,
    columns: Mapping[str, Mapping[str, str]] | None = None,
    reader: str = "fast",
) -> LogScan:
    """Read a recording once: :func:`read_info`'s summary plus the decoded messages of
    ``topics``, the fields of ``columns`` ({topic: {field: "float" or "bool"}}, see
    :class:`TopicColumns`) and every attachment (what replay needs, without three
    passes). Messages of other topics are counted but not decoded. Works on killed
    recordings.

    reader: ``"fast"`` (default) walks the file's records itself (:class:`_FastScan`);
    ``"mcap"`` uses the mcap library's StreamReader. Both return the same result; the
    fast reader hands a file over to the library reader whenever it meets something
    it does not reproduce byte for byte (a malformed record inside a complete part of
    the file, a channel redefined with other contents, a message that is not JSON).
    """
    cols = {t: dict(f) for t, f in (columns or {}).items()}
    for t, fields in cols.items():
        bad = {k for k in fields.values() if k not in COLUMN_KINDS}
        if bad:
            raise ValueError(f"column kinds for {t!r} must be in {COLUMN_KINDS}, got {bad}")
    if reader == "mcap":
        return _scan_log_mcap(path, topics, cols)
    if reader != "fast":
        raise ValueError(f"reader must be 'fast' or 'mcap', got {reader!r}")
    try:
        return _scan_log_fast(path, topics, cols)
    except _Irregular:
        return _scan_log_mcap(path, topics, cols)


class _Specials:
    """Channel kinds whose messages the summary decodes: status, transitions, faults."""

    def __init__(self) -> None:
        self.kind: dict[int, str] = {}
        self.transitions: list[LogMessage] = []
        self.faults: list[LogMessage] = []
        self.last_status: dict[str, Any] | None = None

    def on_channel(self, info: ChannelInfo) -> None:
        if info.schema_name in (TRANSITION_SCHEMA, FAULT_SCHEMA):
            self.kind[info.id] = info.schema_name
        elif info.topic == RECORDER_STATUS_TOPIC:
            self.kind[info.id] = RECORDER_STATUS_TOPIC

    def on_message(self, kind: str, topic: str, log_time: int, obj: dict[str, Any]) -> None:
        if kind == RECORDER_STATUS_TOPIC:
            self.last_status = obj
        elif kind == TRANSITION_SCHEMA:
            self.transitions.append(LogMessage(topic, log_time, obj))
        else:
            self.faults.append(LogMessage(topic, log_time, obj))


def _scan_log_mcap(
    path: str | Path, topics: Collection[str], cols: dict[str, dict[str, str]]
) -> LogScan:
    """scan_log with mcap's StreamReader (the reference the fast reader is tested against)."""
    scan = _Scan(path)
    want = set(topics)
    collected: dict[str, list[LogMessage]] = {t: [] for t in want}
    col_msgs: dict[str, list[LogMessage]] = {t: [] for t in cols}
    wanted_ids: dict[int, list[list[LogMessage]]] = {}
    counts: dict[int, list[int]] = {}
    specials = _Specials()
    for rec in scan.records():
        if isinstance(rec, Channel):
            specials.on_channel(scan.channel_info(rec))
            sinks = []
            if rec.topic in want:
                sinks.append(collected[rec.topic])
            if rec.topic in cols:
                sinks.append(col_msgs[rec.topic])
            if sinks:
                wanted_ids[rec.id] = sinks
            continue
        for sink in wanted_ids.get(rec.channel_id, ()):
            ch = scan.channels[rec.channel_id]
            sink.append(LogMessage(ch.topic, rec.log_time, _decode(rec.data, ch, scan.path)))
        c = counts.get(rec.channel_id)
        if c is None:
            counts[rec.channel_id] = [1, rec.log_time, rec.log_time]
        else:
            c[0] += 1
            c[1] = min(c[1], rec.log_time)
            c[2] = max(c[2], rec.log_time)
        kind = specials.kind.get(rec.channel_id)
        if kind is not None:
            ch = scan.channels[rec.channel_id]
            specials.on_message(kind, ch.topic, rec.log_time, _decode(rec.data, ch, scan.path))
    columns = {t: _columns_of(scan.path, t, col_msgs[t], fields) for t, fields in cols.items()}
    return _finish(
        scan,
        counts,
        specials,
        collected,
        columns,
        {k: bytes(v.data) for k, v in scan.attachments.items()},
    )


def _finish(
    scan: _Scan,
    counts: Mapping[int, Sequence[int]],
    specials: _Specials,
    collected: dict[str, list[LogMessage]],
    columns: dict[str, TopicColumns],
    attachments: dict[str, bytes],
) -> LogScan:
    channels = []
    for cid, ch in sorted(scan.channels.items()):
        info = scan.channel_info(ch)
        c = counts.get(cid, (0, 0, 0))
        channels.append(dataclasses.replace(info, count=c[0], first_ns=c[1], last_ns=c[2]))
    total = sum(c[0] for c in counts.values())
    drops: int | None = None
    invalid: int | None = None
    source = ""
    summary = scan.metadata.get(SUMMARY_METADATA)
    last_status = specials.last_status
    if summary is not None:
        drops, invalid = int(summary["dropped"]), int(summary["invalid"])
        source = "recorder summary (clean stop)"
    elif last_status is not None:
        drops, invalid = int(last_status["dropped"]), int(last_status["invalid"])
        source = "last recorder status message (recording did not stop cleanly)"
    log_info = LogInfo(
        path=str(scan.path),
        complete=scan.complete,
        truncated_reason=scan.truncated_reason,
        channels=tuple(channels),
        message_count=total,
        start_ns=min((c[1] for c in counts.values()), default=0),
        end_ns=max((c[2] for c in counts.values()), default=0),
        drops=drops,
        drops_source=source,
        invalid=invalid,
        metadata=scan.metadata,
        attachments=tuple(scan.attachments),
        transitions=tuple(specials.transitions),
        faults=tuple(specials.faults),
    )
    return LogScan(info=log_info, messages=collected, attachments=attachments, columns=columns)


def _columns_of(
    path: Path, topic: str, msgs: list[LogMessage], fields: Mapping[str, str]
) -> TopicColumns:
    """Columns from decoded messages: the definition the fast column decoder matches."""
    values: dict[str, npt.NDArray[Any]] = {}
    for f, kind in fields.items():
        got = [m.data.get(f) for m in msgs]
        if kind == "bool":
            values[f] = np.asarray([bool(v) for v in got], dtype=bool)
            continue
        try:
            values[f] = np.asarray(
                [math.nan if v is None else float(v) for v in got], dtype=np.float64
            )
        except (TypeError, ValueError) as exc:
            raise LogFormatError(
                f"{path}: field {f!r} of {topic!r} is not a number: {exc}"
            ) from exc
    return TopicColumns(np.asarray([m.log_time_ns for m in msgs], dtype=np.int64), values)


# ---------------------------------------------------------------------------- fast reader
# MCAP records: opcode u8, length u64 LE, body (https://mcap.dev/spec). The fast reader
# parses the records that carry the data (Chunk, Message) with struct and hands every
# other record to the mcap library's own record parser, so those come out identical.
_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_CHUNK_INDEX = 0x08
_RECORD_SIZE_LIMIT = 1 << 31  # as _Scan gives StreamReader
_zstandard: Any = getattr(_mcap_stream, "zstandard", None)  # the modules mcap decompresses
_lz4: Any = getattr(_mcap_stream, "lz4", None)  # with (None when not installed)
_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<BQHIQ")  # opcode, length, channel id, sequence, log time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_U64 = struct.Struct("<Q")
_INDEX_HEAD = struct.Struct("<HI")  # MessageIndex: channel id, byte length of the entries
_INDEX_ENTRY = np.dtype([("t", "<u8"), ("o", "<u8")])  # log time, offset in the chunk
_MSG_FIXED = np.dtype(  # a Message record's header, packed (23 B)
    [("op", "u1"), ("len", "<u8"), ("cid", "<u2"), ("seq", "<u4"), ("lt", "<u8")]
)
_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    _OP_SCHEMA: Schema.read,
    _OP_CHANNEL: Channel.read,
    _OP_FOOTER: Footer.read,
    0x01: Header.read,
    0x07: MessageIndex.read,
    0x08: ChunkIndex.read,
    0x09: Attachment.read,
    0x0A: AttachmentIndex.read,
    0x0B: Statistics.read,
    0x0C: Metadata.read,
    0x0D: MetadataIndex.read,
    0x0E: SummaryOffset.read,
    0x0F: DataEnd.read,
}
"""The library's parser per top-level opcode (StreamReader._read_record's table)."""
_CACHED = (_OP_SCHEMA, _OP_CHANNEL)
INDEX_MIN_ENTRIES = 2048
"""Fewest message index entries for which chunks are read through their indexes: numpy's
fixed cost per pass (about 0.15 ms) outweighs walking fewer records (about 0.3 us
each); bench/bench_replay.py measured the crossover near 1200 entries. Consecutive
indexed chunks are read in one pass (:data:`INDEX_BATCH_ENTRIES`), so the recorder's
default 64 KiB chunks (about 300 messages of the 1 kHz mix each) go through their
indexes too; a lone small chunk is walked."""
INDEX_BATCH_ENTRIES = 1 << 16
"""Index entries gathered from consecutive chunks before they are read in one pass
(about 200 of the recorder's 64 KiB chunks, 13 MB decompressed)."""


class _Irregular(Exception):
    """Something the fast reader does not reproduce exactly: use the library reader."""


def _parse(opcode: int, body: bytes) -> Any:
    """One record body parsed by the library; it must use exactly ``len(body)`` bytes
    inside a chunk and at most that at the top level (the rest is padding)."""
    stream = ReadDataStream(BytesIO(body))
    try:
        rec = _READERS[opcode](stream)
    except Exception as exc:
        raise _Irregular(f"opcode {opcode}: {_describe(exc)}") from exc
    if stream.count > len(body):
        raise _Irregular(f"opcode {opcode} parses beyond its length")
    return rec


class _FastScan(_Scan):
    """The same pass as :class:`_Scan`, walking the records with struct.

    Messages are not turned into objects: per channel it keeps the log times, per
    wanted channel the raw data, so channels nobody asked for cost one struct unpack
    per message. A chunk's decompression and CRC check are the library's
    (zstandard/lz4 and zlib.crc32, as mcap's breakup_chunk does).
    """

    def __init__(self, path: str | Path, want: Collection[str]) -> None:
        super().__init__(path)
        self.want = set(want)
        self.specials = _Specials()
        self.times: dict[int, list[int]] = {}
        # per wanted topic: the log times and the data of its messages, in file order
        self.sinks: dict[str, tuple[list[int], list[bytes]]] = {t: ([], []) for t in self.want}
        self._sink_of: dict[int, tuple[list[int], list[bytes]]] = {}
        self.special_msgs: list[tuple[int, int, bytes]] = []
        # per channel: [count, first, last log time] of the chunks read through their
        # message indexes (self.times holds the walked ones)
        self.index_stats: dict[int, list[int]] = {}
        self.indexed_chunks = 0
        self.walked_chunks = 0
        self._parsed: dict[tuple[int, bytes], Any] = {}
        # consecutive decompressed chunks with their message indexes, not yet read
        self._pending: list[tuple[bytes, list[tuple[int, npt.NDArray[Any]]]]] = []
        self._pending_entries = 0
        self._zstd: Any = None  # one zstd decompression context for every chunk

    def run(self) -> None:
        try:
            fh = self.path.open("rb")
        except OSError as exc:
            raise LogFormatError(f"{self.path}: cannot open: {exc}") from exc
        with fh:
            if fh.read(8) != _MAGIC:
                raise LogFormatError(f"{self.path}: not an MCAP file")
            with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
                self._walk(data)
                self._flush_pending()

    def _walk(self, data: mmap.mmap, start: int = 8, stop: int = -1) -> int:
        """Read the records from byte ``start`` (a record's first byte) to the end;
        with ``stop`` (a record's first byte, after ``start``), up to it only. Returns
        ``stop`` when it got there, -1 when reading ended before (footer, torn record,
        cut chunk)."""
        n = len(data)
        pos = start
        while True:
            if pos == stop:
                return stop
            if pos + 9 > n:
                self._torn(n, f"{n - pos} B left for a record header at byte {pos}")
                return -1
            op, ln = _HEAD.unpack_from(data, pos)
            if ln > _RECORD_SIZE_LIMIT:
                self._torn(
                    pos + 9, _describe(RecordLengthLimitExceeded(op, ln, _RECORD_SIZE_LIMIT))
                )
                return -1
            body_at = pos + 9
            end = body_at + ln
            if end > n:
                self._torn(n, f"a record of {ln} B at byte {pos}, {n - body_at} B left")
                return -1
            if op == _OP_CHUNK:
                if not self._chunk(data, body_at, ln, end):
                    return -1
                pos = end
                continue
            if op == _OP_MESSAGE_INDEX:  # read through _message_indexes after its chunk
                _check_message_index(data, body_at, ln)
                pos = end
                continue
            self._flush_pending()  # the chunks before this record come first
            if op == _OP_CHUNK_INDEX:  # nothing to keep; checked as the library parses it
                _check_chunk_index(data, body_at, ln)
            elif op == _OP_MESSAGE:
                if ln < 22:
                    raise _Irregular("short message record")
                cid, _seq, lt = struct.unpack_from("<HIQ", data, body_at)
                self._messages([(cid, lt, data[body_at + 22 : end])])
            elif op in _READERS:
                body = data[body_at:end]
                rec = self._parse_known(op, body) if op in _CACHED else _parse(op, body)
                if op == _OP_FOOTER:
                    self.complete = True
                    if data[end : end + 8] != _MAGIC:
                        self.complete = False
                        self._torn(min(n, end + 8), "no closing magic after the footer")
                    return -1
                self._record(rec)
            pos = end

    def _parse_known(self, op: int, body: bytes) -> Any:
        """:func:`_parse` of a schema or channel record, once per distinct body (the
        summary section repeats the data section's schemas and channels)."""
        key = (op, body)
        rec = self._parsed.get(key)
        if rec is None:
            rec = self._parsed[key] = _parse(op, body)
        return rec

    def _torn(self, at: int, what: str) -> None:
        self.complete = False
        self.truncated_reason = f"file ends inside a record at byte {at} ({what})"

    def _record(self, rec: Any) -> None:
        if isinstance(rec, Schema):
            old_schema = self.schemas.get(rec.id)
            if old_schema is not None and old_schema != rec:
                raise _Irregular("schema redefined")
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            old = self.channels.get(rec.id)
            if old is not None:
                if old != rec:
                    raise _Irregular("channel redefined")
                return
            self.channels[rec.id] = rec
            self.specials.on_channel(self.channel_info(rec))
            if rec.topic in self.want:
                self._sink_of[rec.id] = self.sinks[rec.topic]
        elif isinstance(rec, Metadata):
            self.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Attachment):
            self.attachments[rec.name] = rec

    def _chunk(self, data: mmap.mmap, at: int, ln: int, after: int) -> bool:
        """Decompress, check and read one chunk (through its message indexes, which
        start at ``after``, when they are complete and agree with it, else by walking
        its records); False when reading ends here."""
        if ln < 40:
            raise _Irregular("short chunk record")
        _start, _end, usize, crc, clen = _CHUNK_HEAD.unpack_from(data, at)
        c_at = at + 32
        if c_at + clen + 8 > at + ln:
            raise _Irregular("chunk header beyond its record")
        try:
            compression = str(data[c_at : c_at + clen], "utf-8")
        except UnicodeDecodeError as exc:
            raise _Irregular("chunk compression name") from exc
        (dlen,) = _U64.unpack_from(data, c_at + clen)
        d_at = c_at + clen + 8
        if d_at + dlen > at + ln:
            raise _Irregular("chunk data beyond its record")
        packed = data[d_at : d_at + dlen]
        try:  # as mcap.stream_reader.get_chunk_data_stream
            if compression == "zstd":
                if _zstandard is None:
                    raise UnsupportedCompressionError("zstandard")
                if self._zstd is None:
                    self._zstd = _zstandard.ZstdDecompressor()
                raw: bytes = self._zstd.decompress(packed, max_output_size=usize)
            elif compression == "lz4":
                if _lz4 is None:
                    raise UnsupportedCompressionError("lz4")
                raw = _lz4.decompress(packed)
            else:
                raw = packed
            if crc != 0:
                actual = zlib.crc32(raw)
                if actual != crc:
                    raise CRCValidationError(
                        expected=crc,
                        actual=actual,
                        record=Chunk(
                            compression=compression,
                            data=packed,
                            message_end_time=_end,
                            message_start_time=_start,
                            uncompressed_crc=crc,
                            uncompressed_size=usize,
                        ),
                    )
        except Exception as exc:  # cut-off chunk: decompression or CRC fails
            self.truncated_reason = f"last chunk is incomplete ({_describe(exc)})"
            return False
        indexes = _message_indexes(data, after)
        if indexes is None:
            self._flush_pending()
            self.walked_chunks += 1
            self._chunk_records(raw, 0, len(raw))
            return True
        self._pending.append((raw, indexes))
        self._pending_entries += sum(len(e) for _, e in indexes)
        if self._pending_entries >= INDEX_BATCH_ENTRIES:
            self._flush_pending()
        return True

    def _flush_pending(self) -> None:
        """Read the chunks gathered by :meth:`_chunk`: all in one pass through their
        indexes when they hold :data:`INDEX_MIN_ENTRIES` entries or more and the indexes
        describe them; else each on its own, through its indexes or walked."""
        pending = self._pending
        if not pending:
            return
        entries = self._pending_entries
        self._pending = []
        self._pending_entries = 0
        if entries >= INDEX_MIN_ENTRIES and self._indexed_chunks(pending):
            return
        for one in pending:
            if (
                len(pending) > 1
                and sum(len(e) for _, e in one[1]) >= INDEX_MIN_ENTRIES
                and self._indexed_chunks([one])
            ):
                continue
            self.walked_chunks += 1
            self._chunk_records(one[0], 0, len(one[0]))

    def _indexed_chunks(
        self, chunks: list[tuple[bytes, list[tuple[int, npt.NDArray[Any]]]]]
    ) -> bool:
        """Read consecutive chunks (decompressed, each with its message indexes) through
        their indexes: the result :meth:`_chunk_records` gives chunk after chunk, or
        False (nothing read) when the indexes do not describe the chunks.

        Every index entry must point at a Message record of its channel inside its own
        chunk, and the records must not overlap; what lies between them (the schemas and
        channels, and anything else) is walked, chunk by chunk, and must hold no Message
        record. So every byte of every chunk is accounted for and each message is read
        exactly once, from its own record (log time and data; the index's log times are
        not used). Only the wanted and the special channels' data are sliced out, in
        file order. The chunks are read as one buffer, their indexes as one array.
        """
        raw = chunks[0][0] if len(chunks) == 1 else b"".join(r for r, _ in chunks)
        m = len(raw)
        cid_l: list[int] = []
        size_l: list[int] = []
        off_l: list[npt.NDArray[Any]] = []
        base_l: list[int] = []  # per index record: where its chunk starts in raw [B]
        end_l: list[int] = []  # ... and ends
        chunk_starts: list[int] = []  # where each chunk after the first starts in raw
        base = 0
        for r, idx in chunks:
            n = len(r)
            if n < 31:  # a Message record has at least 31 B
                return False
            if base:
                chunk_starts.append(base)
            for c, e in idx:
                cid_l.append(c)
                size_l.append(len(e))
                off_l.append(e["o"])
                base_l.append(base)
                end_l.append(base + n)
            base += n
        cids = np.asarray(cid_l, dtype=np.uint16)
        sizes = np.asarray(size_l, dtype=np.int64)
        offs_u = np.concatenate(off_l) if len(off_l) > 1 else off_l[0]
        chunk_end = np.repeat(np.asarray(end_l, dtype=np.int64), sizes)
        chunk_base = np.repeat(np.asarray(base_l, dtype=np.int64), sizes)
        if (offs_u > np.uint64(m)).any():
            return False
        offs = offs_u.astype(np.int64) + chunk_base
        if (offs > chunk_end - 31).any():
            return False
        rows = np.lib.stride_tricks.sliding_window_view(
            np.frombuffer(raw, dtype=np.uint8), _MSG_FIXED.itemsize
        )
        head = rows[offs].view(_MSG_FIXED)[:, 0]  # each message's first 23 bytes
        lens = head["len"]
        icid = np.repeat(cids, sizes)
        if (
            (head["op"] != _OP_MESSAGE).any()
            or (lens < 22).any()
            or (lens > m).any()
            or (head["cid"] != icid).any()
        ):
            return False
        ends = offs + 9 + lens.astype(np.int64)
        if (ends > chunk_end).any():  # a message across the end of its chunk
            return False
        order = np.argsort(offs, kind="stable")
        s_offs, s_ends = offs[order], ends[order]
        if (s_ends[:-1] > s_offs[1:]).any():
            return False
        # the gaps between the messages: walk their record headers before reading anything
        cut = np.flatnonzero(s_ends[:-1] != s_offs[1:])
        gaps = list(zip(s_ends[cut].tolist(), s_offs[cut + 1].tolist(), strict=True))
        if s_offs[0] > 0:
            gaps.insert(0, (0, int(s_offs[0])))
        if s_ends[-1] < m:
            gaps.append((int(s_ends[-1]), m))
        if chunk_starts:  # no record crosses from one chunk into the next
            gaps = _split_at(gaps, chunk_starts)
        for a, b in gaps:
            q = a
            while q < b:
                if q + 9 > b:
                    return False
                op, ln = _HEAD.unpack_from(raw, q)
                if op == _OP_MESSAGE or q + 9 + ln > b:
                    return False  # a message the indexes miss, or a record across a message
                if op == _OP_CHANNEL and ln >= 2:
                    # a message of this channel before its channel record: the walk does
                    # not hand it to the channel's sink; leave such a chunk to the walk
                    (ch_id,) = struct.unpack_from("<H", raw, q + 9)
                    if (offs[icid == ch_id] < q).any():
                        return False
                q += 9 + ln
        for a, b in gaps:
            self._chunk_records(raw, a, b)
        # counts and time range per channel, from the records' own log times
        lts = head["lt"]
        nonempty = np.flatnonzero(sizes)
        starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))[nonempty]
        lo = np.minimum.reduceat(lts, starts).tolist()
        hi = np.maximum.reduceat(lts, starts).tolist()
        for c, k, a, b in zip(
            cids[nonempty].tolist(), sizes[nonempty].tolist(), lo, hi, strict=True
        ):
            add_stat(self.index_stats, c, k, a, b)
        # the data of the wanted and the special channels, in file order
        present = set(cids[nonempty].tolist())
        by_sink: dict[int, tuple[tuple[list[int], list[bytes]], list[int]]] = {}
        for c in present:
            sink = self._sink_of.get(c)
            if sink is not None:
                by_sink.setdefault(id(sink), (sink, []))[1].append(c)
        for sink, chans in by_sink.values():
            sel = self._in_order(order, icid, chans)
            sink[0].extend(lts[sel].tolist())
            a_b = zip(offs[sel].tolist(), ends[sel].tolist(), strict=True)
            sink[1].extend([raw[a + 31 : b] for a, b in a_b])
        special = [c for c in present if c in self.specials.kind]
        if special:
            sel = self._in_order(order, icid, special)
            self.special_msgs.extend(
                (c, t, raw[a + 31 : b])
                for c, t, a, b in zip(
                    icid[sel].tolist(),
                    lts[sel].tolist(),
                    offs[sel].tolist(),
                    ends[sel].tolist(),
                    strict=True,
                )
            )
        self.indexed_chunks += len(chunks)
        return True

    @staticmethod
    def _in_order(
        order: npt.NDArray[np.intp], icid: npt.NDArray[np.uint16], chans: list[int]
    ) -> npt.NDArray[np.intp]:
        """The entries of channels ``chans``, in file order (``order`` sorts by offset)."""
        mask = icid == chans[0] if len(chans) == 1 else np.isin(icid, chans)
        return order[mask[order]]

    def _chunk_records(self, raw: bytes, q: int, m: int) -> None:
        """The records of one decompressed chunk from byte q to byte m (mcap's
        breakup_chunk, inlined)."""
        unpack = _MSG_HEAD.unpack_from
        times = self.times
        sink_of = self._sink_of
        special = self.specials.kind
        special_msgs = self.special_msgs
        last = m - _MSG_HEAD.size
        while q < m:
            if q <= last:
                op, ln, cid, _seq, lt = unpack(raw, q)
            elif q + 9 <= m:
                op, ln = _HEAD.unpack_from(raw, q)
            else:
                raise _Irregular("torn record header inside a chunk")
            end = q + 9 + ln
            if end > m:
                raise _Irregular("record beyond its chunk")
            if op == _OP_MESSAGE:
                if ln < 22:
                    raise _Irregular("short message record")
                tl = times.get(cid)
                if tl is None:
                    times[cid] = [lt]
                else:
                    tl.append(lt)
                sink = sink_of.get(cid)
                if sink is not None:
                    sink[0].append(lt)
                    sink[1].append(raw[q + 31 : end])
                if cid in special:
                    special_msgs.append((cid, lt, raw[q + 31 : end]))
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                body = raw[q + 9 : end]
                rec = self._parse_known(op, body)
                stream_len = len(body)
                if op == _OP_CHANNEL and _channel_size(rec) != stream_len:
                    raise _Irregular("channel record length")
                if op == _OP_SCHEMA and _schema_size(rec) != stream_len:
                    raise _Irregular("schema record length")
                self._record(rec)
            q = end

    def _messages(self, msgs: list[tuple[int, int, bytes]]) -> None:
        """Messages outside chunks (the slow way; writers put them in chunks)."""
        for cid, lt, payload in msgs:
            self.times.setdefault(cid, []).append(lt)
            sink = self._sink_of.get(cid)
            if sink is not None:
                sink[0].append(lt)
                sink[1].append(payload)
            if cid in self.specials.kind:
                self.special_msgs.append((cid, lt, payload))


def _check_chunk_index(data: mmap.mmap, at: int, ln: int) -> None:
    """Raise _Irregular where mcap's ChunkIndex.read fails on this record body (as
    :func:`_parse` would), without building the record: its fixed fields, whole
    (channel id, offset) entries up to the stated byte length, and a UTF-8
    compression name must fit in ``ln`` bytes."""
    end = at + ln
    if ln < 36:
        raise _Irregular("short chunk index record")
    (offsets_len,) = struct.unpack_from("<I", data, at + 32)
    p = at + 36 + 10 * -(-offsets_len // 10) + 8  # whole entries, then the index length
    if p + 4 > end:
        raise _Irregular("chunk index entries beyond its record")
    (name_len,) = struct.unpack_from("<I", data, p)
    p += 4
    if p + name_len + 16 > end:
        raise _Irregular("chunk index fields beyond its record")
    try:
        str(data[p : p + name_len], "utf-8")
    except UnicodeDecodeError as exc:
        raise _Irregular("chunk index compression name") from exc


def add_stat(into: dict[int, list[int]], cid: int, count: int, first: int, last: int) -> None:
    """Add ``count`` messages of channel ``cid`` logged from ``first`` to ``last`` [ns]
    to the per-channel [count, first, last] in ``into``."""
    st = into.get(cid)
    if st is None:
        into[cid] = [count, first, last]
    else:
        st[0] += count
        st[1] = min(st[1], first)
        st[2] = max(st[2], last)


def _split_at(gaps: list[tuple[int, int]], cuts: list[int]) -> list[tuple[int, int]]:
    """``gaps`` (sorted, disjoint [a, b) ranges) split at every point of ``cuts``
    (sorted) strictly inside one."""
    out: list[tuple[int, int]] = []
    i, k = 0, len(cuts)
    for a, b in gaps:
        while i < k and cuts[i] <= a:
            i += 1
        while i < k and cuts[i] < b:
            out.append((a, cuts[i]))
            a = cuts[i]
            i += 1
        out.append((a, b))
    return out


def _check_message_index(data: mmap.mmap, at: int, ln: int) -> None:
    """Raise _Irregular where mcap's MessageIndex.read fails on this record body (as
    :func:`_parse` would), without building its list of entries."""
    if ln < 6:
        raise _Irregular("short message index record")
    _cid, rl = _INDEX_HEAD.unpack_from(data, at)
    if 6 + -(-rl // 16) * 16 > ln:  # the library reads whole entries up to rl
        raise _Irregular("message index entries beyond its record")


def _message_indexes(data: mmap.mmap, at: int) -> list[tuple[int, npt.NDArray[Any]]] | None:
    """The MessageIndex records that follow a chunk (from byte ``at``) as (channel id,
    entries) for the channels with entries; None when there are none, when one is not
    well formed, or when the file ends before a record that is not a message index (the
    chunk's indexes may then be incomplete: a recording killed after the chunk)."""
    n = len(data)
    out: list[tuple[int, npt.NDArray[Any]]] = []
    p = at
    while p < n and data[p] == _OP_MESSAGE_INDEX:
        if p + 9 > n:
            return None
        _op, ln = _HEAD.unpack_from(data, p)
        b = p + 9
        if ln > _RECORD_SIZE_LIMIT or b + ln > n or ln < 6:
            return None
        cid, rl = _INDEX_HEAD.unpack_from(data, b)
        if rl % 16 or 6 + rl > ln:
            return None
        if rl:
            out.append((cid, np.frombuffer(data[b + 6 : b + 6 + rl], dtype=_INDEX_ENTRY)))
        p = b + ln
    if p >= n or not out:
        return None
    return out


def _str_size(text: str) -> int:
    return 4 + len(text.encode())


def _channel_size(ch: Any) -> int:
    return (
        4
        + _str_size(ch.topic)
        + _str_size(ch.message_encoding)
        + 4
        + sum(_str_size(k) + _str_size(v) for k, v in ch.metadata.items())
    )


def _schema_size(s: Any) -> int:
    return 2 + _str_size(s.name) + _str_size(s.encoding) + 4 + len(s.data)


def _scan_log_fast(
    path: str | Path, topics: Collection[str], cols: dict[str, dict[str, str]]
) -> LogScan:
    want = set(topics) | set(cols)
    if cols and not topics:  # columns only: a long file is read on two CPUs
        from roller_rig.rig.recording.reader_split import (
            scan_split,  # here: that module imports this one
        )

        try:
            split = scan_split(path, want, cols)
        except LogFormatError as exc:
            raise _Irregular(str(exc)) from exc
        if split is not None:
            return split
    scan = _FastScan(path, want)
    scan.run()  # raises LogFormatError: cannot open, not MCAP
    try:
        return _decode_fast(scan, topics, cols)
    except LogFormatError as exc:  # the library reader raises it, for the first in file order
        raise _Irregular(str(exc)) from exc


def _decode_fast(
    scan: _FastScan,
    topics: Collection[str],
    cols: dict[str, dict[str, str]],
    parts: Mapping[str, TopicColumns | tuple[list[int], list[bytes]]] | None = None,
    own: Mapping[str, TopicColumns] | None = None,
) -> LogScan:
    """The scan's result; ``parts`` (rig.logread_split) holds, per topic of ``cols``, the
    columns of the messages after the scan's own (or their raw data, when orjson would
    not decode them), read by another process; ``own``, the columns of the scan's own
    messages when already decoded (:func:`_topic_columns` of its sinks)."""
    if not scan.complete and not scan.truncated_reason:
        scan.truncated_reason = "file has no footer"
    for cid, lt, payload in scan.special_msgs:
        ch = scan.channels[cid]
        scan.specials.on_message(
            scan.specials.kind[cid], ch.topic, lt, _decode(payload, ch, scan.path)
        )
    encoding = {ch.topic: ch.message_encoding for ch in scan.channels.values()}
    collected: dict[str, list[LogMessage]] = {}
    for t in set(topics):
        lts, datas = scan.sinks[t]
        ch = _channel_of(scan, t)
        collected[t] = [
            LogMessage(t, lt, _decode(d, ch, scan.path)) for lt, d in zip(lts, datas, strict=True)
        ]
    columns: dict[str, TopicColumns] = {}
    for t, fields in cols.items():
        lts, datas = scan.sinks[t]
        if own is not None:
            got = own[t]
        else:
            got = _topic_columns(scan, t, lts, datas, fields, encoding.get(t))
        part = parts.get(t) if parts else None
        if part is not None:  # the rest of the file, read by another process
            if not isinstance(part, TopicColumns):
                part = _topic_columns(scan, t, part[0], part[1], fields, encoding.get(t))
            got = TopicColumns(
                np.concatenate((got.t_ns, part.t_ns)),
                {f: np.concatenate((v, part.values[f])) for f, v in got.values.items()},
            )
        columns[t] = got
    counts = {cid: (len(tl), min(tl), max(tl)) for cid, tl in scan.times.items()}
    for cid, (k, lo, hi) in scan.index_stats.items():
        c = counts.get(cid)
        counts[cid] = (k, lo, hi) if c is None else (c[0] + k, min(c[1], lo), max(c[2], hi))
    return _finish(
        scan,
        counts,
        scan.specials,
        collected,
        columns,
        {k: bytes(v.data) for k, v in scan.attachments.items()},
    )


def _topic_columns(
    scan: _Scan,
    topic: str,
    lts: list[int],
    datas: list[bytes],
    fields: Mapping[str, str],
    encoding: str | None,
) -> TopicColumns:
    """The columns of one topic's messages (log times ``lts``, data ``datas``): with
    orjson when it decodes them as json does, else message by message with json."""
    got = _orjson_columns(datas, fields) if encoding == "json" else None
    if got is None:
        ch = _channel_of(scan, topic)
        msgs = [
            LogMessage(topic, lt, _decode(d, ch, scan.path))
            for lt, d in zip(lts, datas, strict=True)
        ]
        return _columns_of(scan.path, topic, msgs, fields)
    return TopicColumns(np.asarray(lts, dtype=np.int64), got)


def _channel_of(scan: _Scan, topic: str) -> Any:
    """The first channel of ``topic`` (for the encoding check of its messages)."""
    for _cid, ch in sorted(scan.channels.items()):
        if ch.topic == topic:
            return ch
    return None  # no channel: no message either


def _orjson_columns(
    datas: list[bytes], fields: Mapping[str, str]
) -> dict[str, npt.NDArray[Any]] | None:
    """The fields of json messages decoded with orjson, as :func:`_columns_of` gives
    them from the json-decoded messages; None when a message is not what orjson
    decodes exactly as json does (then json decodes message by message).

    orjson (a strict RFC 8259 parser) decodes every text it accepts to the object json
    gives, with one difference: an integer beyond 64 bits comes out as the nearest
    float instead of an int. The columns are float() and bool() of the values, and
    float(int) rounds to that same nearest float (tests/test_logread_orjson.py checks
    it), bool is the same for both; an integer so long that orjson refuses it, a NaN
    or Infinity literal, a lone surrogate, another encoding than UTF-8: orjson raises
    and json takes over. So does a value float() refuses, whose error json's path
    reports.
    """
    loads = orjson.loads
    try:
        objs = [loads(d) for d in datas]
    except orjson.JSONDecodeError:
        return None
    if not set(map(type, objs)) <= {dict}:
        return None
    out: dict[str, npt.NDArray[Any]] = {}
    nan = math.nan
    try:
        for f, kind in fields.items():
            got = list(map(dict.get, objs, itertools.repeat(f)))
            types = set(map(type, got))
            # numpy converts exactly these as bool() and float() do (None: NaN); the
            # rest (a string, a container) value by value
            if kind == "bool":
                if types <= {bool}:
                    out[f] = np.array(got, dtype=bool)
                else:
                    out[f] = np.asarray([bool(v) for v in got], dtype=bool)
            elif types <= _PLAIN_NUMBERS:
                out[f] = np.array(got, dtype=np.float64)
            else:
                out[f] = np.asarray([nan if v is None else float(v) for v in got], dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return out


_PLAIN_NUMBERS = {float, int, type(None)}


def iter_messages(path: str | Path, topic: str | None = None) -> Iterator[LogMessage]:
    """Decoded messages of ``topic`` (all topics when None), in file order.

    Raises :class:`LogFormatError` when the topic does not exist in the file.
    """
    scan = _Scan(path)
    seen = False
    for rec in scan.records():
        if isinstance(rec, Channel):
            seen = seen or topic is None or rec.topic == topic
            continue
        ch = scan.channels.get(rec.channel_id)
        if ch is None or (topic is not None and ch.topic != topic):
            continue
        yield LogMessage(ch.topic, rec.log_time, _decode(rec.data, ch, scan.path))
    if not seen:
        raise LogFormatError(
            f"{scan.path}: no topic {topic!r}; topics are "
            f"{', '.join(sorted(c.topic for c in scan.channels.values())) or 'none'}"
        )


def iter_frames(path: str | Path, topic: str | None = None) -> Iterator[CanFrameRecord]:
    """CAN frames of the frame channel ``topic`` (all frame channels when None)."""
    scan = _Scan(path)
    frame_ids: set[int] = set()
    seen = False
    for rec in scan.records():
        if isinstance(rec, Channel):
            schema = scan.schemas.get(rec.schema_id)
            if schema is not None and schema.name == CAN_FRAME_SCHEMA:
                if topic is None or rec.topic == topic:
                    frame_ids.add(rec.id)
                    seen = True
            elif topic is not None and rec.topic == topic:
                raise LogFormatError(f"{scan.path}: topic {topic!r} is not a CAN frame channel")
            continue
        if rec.channel_id not in frame_ids:
            continue
        ch = scan.channels[rec.channel_id]
        obj = _decode(rec.data, ch, scan.path)
        try:
            yield CanFrameRecord(
                topic=ch.topic,
                bus=ch.metadata.get("bus", "can0"),
                direction=ch.metadata.get("direction", "rx"),
                t_ns=rec.log_time,
                can_id=int(obj["id"]),
                is_fd=bool(obj["is_fd"]),
                is_extended=bool(obj["is_extended"]),
                is_error=bool(obj["is_error"]),
                bitrate_switch=bool(obj.get("bitrate_switch", False)),
                error_state_indicator=bool(obj.get("error_state_indicator", False)),
                dlc=int(obj["dlc"]),
                data=base64.b64decode(obj["data"]),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise LogFormatError(f"{scan.path}: bad CAN frame on {ch.topic!r}: {exc}") from exc
    if not seen:
        what = f"frame channel {topic!r}" if topic else "CAN frame channel"
        raise LogFormatError(f"{scan.path}: no {what}")


def load_topic(path: str | Path, topic: str) -> dict[str, npt.NDArray[Any]]:
    """A topic as arrays: ``t_ns`` (int64 log times [ns]) and one array per field.

    Numbers become float64 (int64 when every value is an integer; JSON null, written
    for NaN and infinities, becomes NaN), booleans bool, anything else an object array.
    """
    scan = _Scan(path)
    fields: tuple[str, ...] | None = None
    times: list[int] = []
    columns: dict[str, list[Any]] = {}
    cid: int | None = None
    for rec in scan.records():
        if isinstance(rec, Channel):
            if rec.topic == topic and cid is None:  # the summary repeats channels
                cid = rec.id
                fields = scan.channel_info(rec).fields
                columns = {f: [] for f in fields}
            continue
        if rec.channel_id != cid:
            continue
        assert fields is not None
        obj = _decode(rec.data, scan.channels[rec.channel_id], scan.path)
        times.append(rec.log_time)
        for f in fields:
            columns[f].append(obj.get(f))
    if cid is None:
        raise LogFormatError(
            f"{scan.path}: no topic {topic!r}; topics are "
            f"{', '.join(sorted(c.topic for c in scan.channels.values())) or 'none'}"
        )
    out: dict[str, npt.NDArray[Any]] = {"t_ns": np.asarray(times, dtype=np.int64)}
    for f, values in columns.items():
        out[f] = _column(values)
    return out


def _column(values: list[Any]) -> npt.NDArray[Any]:
    if values and all(isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=bool)
    if all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in values):
        if values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            return np.asarray(values, dtype=np.int64)
        return np.asarray([np.nan if v is None else v for v in values], dtype=np.float64)
    arr = np.empty(len(values), dtype=object)
    arr[:] = values
    return arr


def read_attachment(path: str | Path, name: str) -> bytes:
    """The data of attachment ``name`` (``rig.dbc``, ``config.json``)."""
    scan = _Scan(path)
    for _ in scan.records():
        pass
    att = scan.attachments.get(name)
    if att is None:
        raise LogFormatError(
            f"{scan.path}: no attachment {name!r}; attachments are "
            f"{', '.join(scan.attachments) or 'none'}"
        )
    return bytes(att.data)
