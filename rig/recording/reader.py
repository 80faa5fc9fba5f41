"""Reading recordings back: channels, counts, drops, faults, messages and arrays.

Everything here reads with the mcap library. A complete file (it ends with its
footer and summary) is read through the library's ``make_reader`` and its summary;
any file can be walked record by record with the library's ``StreamReader``
(:class:`_Scan`), which tolerates a file that ends early (a recording whose writer
was killed: no footer, a cut chunk): it returns what the complete chunks hold and
says where and why reading stopped (``LogInfo.truncated_reason``). Messages come in
file order, which is the order they were pushed.

Messages are JSON (record and frame channels) or fixed-layout CDR (schema encoding
``ros2msg``, :mod:`rig.recording.schema`); :func:`read_fixed` reads a fixed-layout
topic as one structured numpy array.

Log times are Unix epoch nanoseconds in recordings whose metadata ``rig.recording``
says ``time_base = unix_epoch`` (``epoch_offset_ns`` gives the monotonic time back),
and the recording process's monotonic clock in older ones; the functions here return
them as they are.

A file that is not an MCAP file at all, or does not exist, raises
:class:`rig.errors.LogFormatError`.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from roller_rig.rig.errors import LogFormatError
from roller_rig.rig.recording.fixed_read import (
    FixedLayoutMismatch,
    channel_messages,
    fixed_payloads,
)
from roller_rig.rig.recording.schema import (
    CAN_FRAME_SCHEMA,
    CHANNELS_METADATA,
    FAULT_SCHEMA,
    RECORDER_STATUS_TOPIC,
    RECORDING_METADATA,
    SUMMARY_METADATA,
    TIME_BASE_EPOCH,
    TRANSITION_SCHEMA,
    FixedLayout,
    layout_from_ros2msg,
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
        with _open(self.path) as fh:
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
                inner = [record]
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
                    elif isinstance(r, Metadata):
                        self.metadata[r.name] = dict(r.metadata)
                    elif isinstance(r, Attachment):
                        self.attachments[r.name] = r
                    elif isinstance(r, Footer):
                        self.complete = True
            if not self.complete and not self.truncated_reason:
                self.truncated_reason = "file has no footer"

    def channel_info(self, ch: Channel) -> ChannelInfo:
        schema = self.schemas.get(ch.schema_id)
        schema_name = schema.name if schema else ""
        schema_doc: dict[str, Any] = {}
        if schema is not None and schema.encoding == "jsonschema":
            try:
                schema_doc = json.loads(schema.data)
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


    def declared(self) -> list[ChannelInfo]:
        """The registered channels that have no channel record in the file (no message
        was ever logged on them), from metadata ``rig.channels``; ids are negative."""
        present = {ch.topic for ch in self.channels.values()}
        out: list[ChannelInfo] = []
        for topic, text in self.metadata.get(CHANNELS_METADATA, {}).items():
            if topic in present:
                continue
            try:
                doc = json.loads(text)
                fields = tuple(str(f) for f in doc["fields"])
                out.append(
                    ChannelInfo(
                        id=-1 - len(out),
                        topic=topic,
                        schema_name=str(doc["schema"]),
                        schema={},
                        fields=fields,
                        message_encoding=str(doc["encoding"]),
                        metadata={str(k): str(v) for k, v in doc["metadata"].items()},
                    )
                )
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise LogFormatError(
                    f"{self.path}: metadata {CHANNELS_METADATA}: bad entry for {topic!r}: {exc}"
                ) from exc
        return out


def _open(path: Path) -> IO[bytes]:
    """``path`` opened for reading at its start, checked to be an MCAP file."""
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open: {exc}") from exc
    if fh.read(8) != b"\x89MCAP0\r\n":
        fh.close()
        raise LogFormatError(f"{path}: not an MCAP file")
    fh.seek(0)
    return fh


def _layout(scan: _Scan, ch: Channel) -> FixedLayout:
    """The fixed layout of a cdr channel, from its ros2msg schema."""
    schema = scan.schemas.get(ch.schema_id)
    if schema is None or schema.encoding != "ros2msg":
        raise LogFormatError(f"{scan.path}: topic {ch.topic!r} is cdr without a ros2msg schema")
    try:
        return layout_from_ros2msg(schema.name, schema.data.decode())
    except (ValueError, UnicodeDecodeError) as exc:
        raise LogFormatError(f"{scan.path}: topic {ch.topic!r}: {exc}") from exc


def _rows(layout: FixedLayout, joined: bytes, topic: str, path: Path) -> npt.NDArray[Any]:
    """The joined payloads of a fixed-layout topic as one structured array."""
    if len(joined) % layout.size:
        raise LogFormatError(
            f"{path}: a message of {topic!r} is not {layout.size} bytes (fixed layout)"
        )
    return np.frombuffer(joined, dtype=layout.dtype)


def _decode(scan: _Scan, data: bytes, ch: Channel) -> dict[str, Any]:
    """One message as a dict: JSON, or a fixed-layout CDR message field by field."""
    path = scan.path
    if ch.message_encoding == "cdr":
        row = _rows(_layout(scan, ch), bytes(data), ch.topic, path)
        if row.size != 1:
            raise LogFormatError(f"{path}: a message of {ch.topic!r} is not one row")
        return {f: row[f][0].item() for f in row.dtype.names or ()}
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
) -> LogScan:
    """Read a recording once: :func:`read_info`'s summary plus the decoded messages of
    ``topics``, the fields of ``columns`` ({topic: {field: "float" or "bool"}}, see
    :class:`TopicColumns`) and every attachment (what replay needs, without three
    passes). Messages of other topics are counted but not decoded. Works on killed
    recordings. A topic of ``columns`` that the file does not have gets no entry in
    ``LogScan.columns``.

    When only ``columns`` are asked for, all of them of fixed-layout topics (or absent),
    and the file is complete, it is read through its summary and indexes
    (:mod:`rig.recording.fixed_read`): only the chunks and records of those topics,
    plus the transitions and faults. ``ChannelInfo.first_ns`` and ``last_ns`` are then
    known for the column topics only (0 for the others); everything else is what the
    record-by-record walk gives.
    """
    cols = {t: dict(f) for t, f in (columns or {}).items()}
    for t, fields in cols.items():
        bad = {k for k in fields.values() if k not in COLUMN_KINDS}
        if bad:
            raise ValueError(f"column kinds for {t!r} must be in {COLUMN_KINDS}, got {bad}")
    if cols and not topics:
        indexed = _scan_indexed(Path(path), cols)
        if indexed is not None:
            return indexed
    return _scan_walk(_Scan(path), topics, cols)


def _fixed_columns(
    rows: npt.NDArray[Any], t_ns: npt.NDArray[np.int64], fields: Mapping[str, str], where: str
) -> TopicColumns:
    names = rows.dtype.names or ()
    values: dict[str, npt.NDArray[Any]] = {}
    for f, kind in fields.items():
        if f not in names:
            raise LogFormatError(f"{where}: no field {f!r}; fields are {', '.join(names)}")
        values[f] = rows[f].astype(bool if kind == "bool" else np.float64)
    return TopicColumns(np.asarray(t_ns, dtype=np.int64), values)


def _scan_indexed(path: Path, cols: dict[str, dict[str, str]]) -> LogScan | None:
    """scan_log through the summary and the indexes of a complete file; None when the
    file is not complete, lacks indexes, or a column topic is not fixed-layout."""
    with _open(path) as fh:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
        except Exception:  # no footer (a killed writer), a torn summary: walk it
            return None
        if summary is None or summary.statistics is None:
            return None
        scan = _Scan(path)
        scan.schemas.update(summary.schemas)
        scan.channels.update(summary.channels)
        scan.complete = True
        by_topic: dict[str, list[Channel]] = {}
        for ch in summary.channels.values():
            by_topic.setdefault(ch.topic, []).append(ch)
        columns: dict[str, TopicColumns] = {}
        ranges: dict[int, tuple[int, int]] = {}
        try:
            for topic, fields in cols.items():
                chans = by_topic.get(topic, [])
                if not chans:
                    continue
                if len(chans) != 1 or chans[0].message_encoding != "cdr":
                    return None
                ch = chans[0]
                layout = _layout(scan, ch)
                got = fixed_payloads(fh, summary, ch.id, layout.size)
                if got is None:
                    return None
                t_ns, joined = got
                rows = _rows(layout, joined, topic, path)
                columns[topic] = _fixed_columns(rows, t_ns, fields, f"{path}: {topic}")
                if t_ns.size:
                    ranges[ch.id] = (int(t_ns.min()), int(t_ns.max()))
            scan.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            scan.attachments = {a.name: a for a in reader.iter_attachments()}
            specials = _Specials()
            for ch in summary.channels.values():
                specials.on_channel(scan.channel_info(ch))
                kind = specials.kind.get(ch.id)
                if kind is None or (
                    kind == RECORDER_STATUS_TOPIC and SUMMARY_METADATA in scan.metadata
                ):
                    continue
                msgs = channel_messages(fh, summary, ch.id)
                if msgs is None:
                    return None
                for t, data in zip(msgs[0].tolist(), msgs[1], strict=True):
                    specials.on_message(kind, ch.topic, t, _decode(scan, data, ch))
        except (FixedLayoutMismatch, McapError):
            return None  # the walk reads it and says what is wrong
    stats = summary.statistics
    counts: dict[int, tuple[int, int, int]] = {}
    for cid, n in stats.channel_message_counts.items():
        lo, hi = ranges.get(cid, (0, 0))
        counts[cid] = (n, lo, hi)
    done = _finish(scan, counts, specials, {}, columns)
    info = dataclasses.replace(
        done.info,
        start_ns=stats.message_start_time if stats.message_count else 0,
        end_ns=stats.message_end_time if stats.message_count else 0,
    )
    return dataclasses.replace(done, info=info)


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


def _scan_walk(scan: _Scan, topics: Collection[str], cols: dict[str, dict[str, str]]) -> LogScan:
    """scan_log record by record with the library's StreamReader (any file)."""
    want = set(topics)
    decoded: dict[str, list[LogMessage]] = {t: [] for t in (*want, *cols)}
    fixed: dict[str, tuple[list[int], list[bytes]]] = {}  # cdr column topics: times, payloads
    fixed_ids: dict[int, tuple[list[int], list[bytes]]] = {}
    decoded_ids: dict[int, list[LogMessage]] = {}
    counts: dict[int, list[int]] = {}
    specials = _Specials()
    for rec in scan.records():
        if isinstance(rec, Channel):
            specials.on_channel(scan.channel_info(rec))
            if rec.topic in cols and rec.message_encoding == "cdr":
                fixed_ids[rec.id] = fixed.setdefault(rec.topic, ([], []))
            if rec.topic in want or (rec.topic in cols and rec.id not in fixed_ids):
                decoded_ids[rec.id] = decoded[rec.topic]
            continue
        sink = decoded_ids.get(rec.channel_id)
        if sink is not None:
            ch = scan.channels[rec.channel_id]
            sink.append(LogMessage(ch.topic, rec.log_time, _decode(scan, rec.data, ch)))
        raw = fixed_ids.get(rec.channel_id)
        if raw is not None:
            raw[0].append(rec.log_time)
            raw[1].append(rec.data)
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
            specials.on_message(kind, ch.topic, rec.log_time, _decode(scan, rec.data, ch))
    present = {ch.topic for ch in scan.channels.values()}
    columns: dict[str, TopicColumns] = {}
    for t, fields in cols.items():
        if t in fixed:
            ch = next(c for c in scan.channels.values() if c.topic == t)
            rows = _rows(_layout(scan, ch), b"".join(fixed[t][1]), t, scan.path)
            columns[t] = _fixed_columns(
                rows, np.asarray(fixed[t][0], dtype=np.int64), fields, f"{scan.path}: {t}"
            )
        elif t in present:
            columns[t] = _columns_of(scan.path, t, decoded[t], fields)
    return _finish(scan, counts, specials, {t: decoded[t] for t in want}, columns)


def _finish(
    scan: _Scan,
    counts: Mapping[int, Sequence[int]],
    specials: _Specials,
    collected: dict[str, list[LogMessage]],
    columns: dict[str, TopicColumns],
) -> LogScan:
    channels = []
    for cid, ch in sorted(scan.channels.items()):
        info = scan.channel_info(ch)
        c = counts.get(cid, (0, 0, 0))
        channels.append(dataclasses.replace(info, count=c[0], first_ns=c[1], last_ns=c[2]))
    channels += scan.declared()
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
    attachments = {k: bytes(v.data) for k, v in scan.attachments.items()}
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
        yield LogMessage(ch.topic, rec.log_time, _decode(scan, rec.data, ch))
    if not seen and all(c.topic != topic for c in scan.declared()):
        raise _no_topic(scan, topic)


def _no_topic(scan: _Scan, topic: str | None) -> LogFormatError:
    return LogFormatError(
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
        obj = _decode(scan, rec.data, ch)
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
    msgs = _scan_walk(scan, [topic], {}).messages[topic]
    chan = next((c for c in scan.channels.values() if c.topic == topic), None)
    if chan is not None:
        fields = scan.channel_info(chan).fields
    else:  # a registered channel without a message, or no such channel
        empty = next((c for c in scan.declared() if c.topic == topic), None)
        if empty is None:
            raise _no_topic(scan, topic)
        fields = empty.fields
    out: dict[str, npt.NDArray[Any]] = {
        "t_ns": np.asarray([m.log_time_ns for m in msgs], dtype=np.int64)
    }
    for f in fields:
        out[f] = _column([m.data.get(f) for m in msgs])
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
    """The data of attachment ``name`` (``rig.dbc``, ``config.json``): through the
    library's attachment index in a complete file, else by walking the file."""
    scan = _Scan(path)
    try:
        with scan.path.open("rb") as fh:
            reader = make_reader(fh)
            indexed = reader.get_summary() is not None
            if indexed:
                scan.attachments = {a.name: a for a in reader.iter_attachments()}
    except Exception:  # not complete (or not MCAP): the walk reads it or says why
        indexed = False
    if not indexed:
        for _ in scan.records():
            pass
    att = scan.attachments.get(name)
    if att is None:
        raise LogFormatError(
            f"{scan.path}: no attachment {name!r}; attachments are "
            f"{', '.join(scan.attachments) or 'none'}"
        )
    return bytes(att.data)


def epoch_offset_ns(metadata: Mapping[str, Mapping[str, str]]) -> int:
    """What was added to the recording process's ``time.monotonic_ns`` to make the log
    times, from a recording's metadata (:attr:`LogInfo.metadata`): ``epoch_offset_ns``
    of ``rig.recording`` when its ``time_base`` is ``unix_epoch``; 0 for an older
    recording, whose log times are the monotonic clock itself."""
    rec = metadata.get(RECORDING_METADATA, {})
    if rec.get("time_base") != TIME_BASE_EPOCH:
        return 0
    try:
        return int(rec["epoch_offset_ns"])
    except (KeyError, ValueError) as exc:
        raise LogFormatError(f"metadata {RECORDING_METADATA}: bad epoch_offset_ns: {exc}") from exc
