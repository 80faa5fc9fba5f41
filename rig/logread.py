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
import json
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from rig.errors import LogFormatError
from rig.recorder import (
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


def _decode(msg: Message, ch: Channel, path: Path) -> dict[str, Any]:
    if ch.message_encoding != "json":
        raise LogFormatError(
            f"{path}: topic {ch.topic!r} has encoding {ch.message_encoding!r}, not json"
        )
    try:
        obj = json.loads(msg.data)
    except ValueError as exc:
        raise LogFormatError(f"{path}: a message of {ch.topic!r} is not JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise LogFormatError(f"{path}: a message of {ch.topic!r} is not a JSON object")
    return obj


def read_info(path: str | Path) -> LogInfo:
    """Channels, counts, duration, drops, transitions and faults of a recording."""
    return scan_log(path).info


@dataclasses.dataclass(frozen=True)
class LogScan:
    """One pass over a recording: its info, the decoded messages of the topics asked
    for (in file order, per topic) and the attachments' data by name."""

    info: LogInfo
    messages: dict[str, list[LogMessage]]
    attachments: dict[str, bytes]


def scan_log(path: str | Path, topics: Collection[str] = ()) -> LogScan:
    """Read a recording once: :func:`read_info`'s summary plus the decoded messages of
    ``topics`` and every attachment (what replay needs, without three passes). Messages
    of other topics are counted but not decoded. Works on killed recordings."""
    scan = _Scan(path)
    want = set(topics)
    collected: dict[str, list[LogMessage]] = {t: [] for t in want}
    wanted_ids: dict[int, list[LogMessage]] = {}
    counts: dict[int, list[int]] = {}
    transitions: list[LogMessage] = []
    faults: list[LogMessage] = []
    last_status: dict[str, Any] | None = None
    special: dict[int, str] = {}
    for rec in scan.records():
        if isinstance(rec, Channel):
            info = scan.channel_info(rec)
            if info.schema_name in (TRANSITION_SCHEMA, FAULT_SCHEMA):
                special[rec.id] = info.schema_name
            elif rec.topic == RECORDER_STATUS_TOPIC:
                special[rec.id] = RECORDER_STATUS_TOPIC
            if rec.topic in want:
                wanted_ids[rec.id] = collected[rec.topic]
            continue
        sink = wanted_ids.get(rec.channel_id)
        if sink is not None:
            sink.append(LogMessage(scan.channels[rec.channel_id].topic, rec.log_time,
                                   _decode(rec, scan.channels[rec.channel_id], scan.path)))
        c = counts.get(rec.channel_id)
        if c is None:
            counts[rec.channel_id] = [1, rec.log_time, rec.log_time]
        else:
            c[0] += 1
            c[1] = min(c[1], rec.log_time)
            c[2] = max(c[2], rec.log_time)
        kind = special.get(rec.channel_id)
        if kind is not None:
            ch = scan.channels[rec.channel_id]
            obj = _decode(rec, ch, scan.path)
            if kind == RECORDER_STATUS_TOPIC:
                last_status = obj
            elif kind == TRANSITION_SCHEMA:
                transitions.append(LogMessage(ch.topic, rec.log_time, obj))
            else:
                faults.append(LogMessage(ch.topic, rec.log_time, obj))
    channels = []
    for cid, ch in sorted(scan.channels.items()):
        info = scan.channel_info(ch)
        c = counts.get(cid, [0, 0, 0])
        channels.append(dataclasses.replace(info, count=c[0], first_ns=c[1], last_ns=c[2]))
    total = sum(c[0] for c in counts.values())
    drops: int | None = None
    invalid: int | None = None
    source = ""
    summary = scan.metadata.get(SUMMARY_METADATA)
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
        transitions=tuple(transitions),
        faults=tuple(faults),
    )
    return LogScan(info=log_info, messages=collected,
                   attachments={k: bytes(v.data) for k, v in scan.attachments.items()})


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
        yield LogMessage(ch.topic, rec.log_time, _decode(rec, ch, scan.path))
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
        obj = _decode(rec, ch, scan.path)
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
        obj = _decode(rec, scan.channels[rec.channel_id], scan.path)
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
