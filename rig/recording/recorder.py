"""MCAP recorder: a writer thread behind a bounded queue, crash-safe, Foxglove-readable.

Producers (the control loop, the plant simulator, the operator interface) register
channels before :meth:`Recorder.start` and then call :meth:`Recorder.push` or
:meth:`Recorder.push_frame` with a channel id, a time stamp in nanoseconds and a
tuple of values. Those calls never block, never do JSON and never raise on a full
queue or a failed file: they append a tuple to the queue and return ``True``, or
count a drop and return ``False``.

The queue
    An unbounded :class:`collections.deque` used as a bounded queue: ``push`` checks
    ``len(queue) >= queue_capacity`` first and, when full, counts a drop and returns
    ``False``; the newest message is the one dropped and nothing already queued is
    overwritten (a ``deque(maxlen=...)`` would silently discard the oldest instead).
    ``deque.append`` and ``deque.popleft`` are atomic under the GIL, so any thread may
    push. With a single producing thread the counters are exact
    (``pushed == written + dropped + invalid``); with several producers the capacity
    check may be passed by one extra message per concurrent producer.

The writer thread
    Pops tuples, builds one JSON object per message from the channel's field names,
    and adds it to the MCAP file. Chunking is driven by the recorder, not by the
    mcap library: a chunk is closed when its uncompressed size reaches
    ``chunk_size`` or when ``flush_interval_s`` has passed, and every closed chunk is
    flushed to the operating system at once (``fsync`` optionally). A SIGKILL of the
    process therefore loses only the chunk in progress; the file stays readable with
    :mod:`rig.logread`, which tolerates the missing footer.

Failures
    Any error writing the file (a full disk, an I/O error) stops the recording: the
    state becomes ``failed`` with the error text, later pushes return ``False`` and
    the caller's thread never sees an exception. :meth:`Recorder.status` reports the
    state, the counts and the error.

Time stamps
    ``t_ns`` is written as the MCAP log time and publish time, in nanoseconds, on
    whatever clock the caller uses (the loop's monotonic clock or wall clock);
    metadata record ``rig.recording`` holds both clocks at the start so readers can
    convert.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import dataclasses
import itertools
import json
import math
import os
import pickle
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import IO, Any, Final, Literal

import mcap.writer as _mcap_writer
import orjson
import zstandard
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.records import Message, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from roller_rig.rig.config import CONFIG_DIR, bounded, from_table, load_toml
from roller_rig.rig.errors import ConfigError, InitializationError, OperationError
from roller_rig.rig.recording.link import Link
from roller_rig.rig.runtime.rt import LoopConfig, RtResult, set_affinity, set_sched_fifo

CAN_FRAME_SCHEMA: Final = "rig.CanFrame"
"""Schema name of CAN frame channels (see :meth:`Recorder.register_frame_channel`)."""
TRANSITION_SCHEMA: Final = "rig.StateTransition"
"""Schema name of state-transition channels: fields from_state, to_state, reason."""
FAULT_SCHEMA: Final = "rig.Fault"
"""Schema name of fault channels: fields code, message."""
RECORDER_STATUS_SCHEMA: Final = "rig.RecorderStatus"
"""Schema name of the recorder's own status channel."""
RECORDER_STATUS_TOPIC: Final = "/rig/recorder/status"
"""Topic of the recorder's own status channel, written by the writer thread."""
RECORDING_METADATA: Final = "rig.recording"
"""Metadata record written at start: clocks, host, tag, file name."""
CONFIG_METADATA: Final = "rig.config"
"""Metadata record with the resolved configuration, flattened to dotted keys."""
SUMMARY_METADATA: Final = "rig.recorder.summary"
"""Metadata record written at a clean stop: written, dropped and invalid counts."""
CONFIG_ATTACHMENT: Final = "config.json"
DBC_ATTACHMENT: Final = "rig.dbc"

JsonType = Literal["number", "integer", "boolean", "string"]
_JSON_TYPES: Final = ("number", "integer", "boolean", "string")
_TOPIC_RE: Final = re.compile(r"^/?[A-Za-z0-9_][A-Za-z0-9_./-]*$")
_FIELD_RE: Final = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TAG_RE: Final = re.compile(r"^[A-Za-z0-9_.-]+$")
_MESSAGE_RECORD_OVERHEAD: Final = 31
"""Bytes of an MCAP Message record besides its data: opcode 1, length 8, channel 2,
sequence 4, log time 8, publish time 8."""

RecorderState = Literal["idle", "recording", "stopped", "failed"]


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder settings, from config/recorder.toml ``[recorder]``."""

    enabled: bool = bounded(default=True)
    """Record from start-up in the main job and the daemon."""
    directory: str = bounded(default="recordings")
    """Directory of the recordings, relative to the working directory unless absolute."""
    file_name: str = bounded(default="%Y%m%d-%H%M%S-{tag}.mcap")
    """File name: strftime codes (local time at start) and ``{tag}``; must end in .mcap."""
    default_tag: str = bounded(default="run")
    """Tag used when start() is given none."""
    queue_capacity: int = bounded(ge=16, le=10_000_000, default=65536)
    """Messages the queue holds before push() drops."""
    chunk_size: int = bounded(ge=1024, le=64 * 1024 * 1024, unit="B", default=65536)
    """Uncompressed bytes after which a chunk is closed and flushed to the OS."""
    flush_interval_s: float = bounded(gt=0.0, le=60.0, unit="s", default=0.25)
    """Longest time a written message waits in an open chunk."""
    compression: str = bounded(choices=("zstd", "lz4", "none"), default="zstd")
    """Chunk compression."""
    zstd_level: int = bounded(ge=1, le=22, default=1)
    """zstd compression level of the chunks (``compression = "zstd"``). Level 1 builds a
    32 KiB match table for a 64 KiB chunk where zstd's default level 3 builds 384 KiB, for
    almost the same file size; the writer's compression then disturbs a control loop on
    the next CPU far less (BENCHMARKS.md, recorder lateness)."""
    poll_interval_s: float = bounded(gt=0.0, le=0.1, unit="s", default=0.002)
    """Writer thread's sleep when the queue is empty."""
    status_interval_s: float = bounded(gt=0.0, le=60.0, unit="s", default=1.0)
    """Period of the recorder status messages in the file."""
    fsync: bool = bounded(default=False)
    """fsync after every chunk (survives power loss, not only a process kill)."""
    writer_batch: int = bounded(ge=1, le=100_000, default=16)
    """Messages the writer encodes before it gives the GIL away for ``writer_yield_s``."""
    writer_yield_s: float = bounded(ge=0.0, le=0.01, unit="s", default=5e-5)
    """Sleep between batches while the queue is not empty (0: no yield)."""
    message_index: bool = bounded(default=False)
    """Write MCAP message indexes (per-message offsets after each chunk). Off: a chunk
    close costs the writer less (and stalls a waiting control loop less); readers
    still find every message through the chunk indexes."""
    loop_gap_after_s: float = bounded(ge=0.0, le=0.1, unit="s", default=3e-4)
    """With :meth:`Recorder.align_to_loop`: the writer thread (or, with the writer
    process, the shipper thread) works only from this long after a loop deadline (the
    cycle's read, update and write are done by then) ..."""
    loop_gap_before_s: float = bounded(ge=0.0, le=0.1, unit="s", default=3e-4)
    """... until this long before the next deadline (the loop wakes up to spin then)."""
    writer: str = bounded(choices=("process", "thread"), default="process")
    """Where messages are encoded and written. ``process``: in a child process
    (:mod:`rig.recorder_proc`); the recording process keeps only a shipper thread that
    pickles batches of queued tuples onto a socket, so JSON encoding, compression and
    file I/O never hold the recording process's GIL. ``thread``: in a writer thread of
    the recording process itself."""
    writer_nice: int = bounded(ge=0, le=19, default=10)
    """Nice value the writer process adds to its own (it yields the CPU to the loop
    and the plant simulator when they share a core)."""
    ship_batch: int = bounded(ge=1, le=1_000_000, default=4096)
    """Most messages the shipper thread pickles into one batch for the writer process."""

    def __post_init__(self) -> None:
        if not self.file_name.endswith(".mcap") or "/" in self.file_name:
            raise ValueError(f"file_name {self.file_name!r} must be a plain name ending in .mcap")
        if not _TAG_RE.match(self.default_tag):
            raise ValueError(f"default_tag {self.default_tag!r} may hold only A-Z a-z 0-9 _ . -")
        if not self.directory:
            raise ValueError("directory must not be empty")


def load_recorder_config(path: str | Path | None = None) -> RecorderConfig:
    """Load ``[recorder]`` from ``path`` (default config/recorder.toml)."""
    p = Path(path) if path is not None else CONFIG_DIR / "recorder.toml"
    doc = load_toml(p)
    if "recorder" not in doc:
        raise ConfigError(f"{p}: missing table [recorder]")
    return from_table(RecorderConfig, doc["recorder"], f"{p} [recorder]")


@dataclass(frozen=True)
class Field:
    """One field of a channel: JSON name, JSON Schema type, SI unit, description."""

    name: str
    type: JsonType = "number"
    unit: str = ""
    description: str = ""


@dataclass(frozen=True)
class ChannelSpec:
    """A registered channel: topic, schema name, JSON Schema and ordered field names."""

    id: int
    topic: str
    schema_name: str
    schema: Mapping[str, Any]
    fields: tuple[str, ...]
    kind: Literal["record", "frame"]
    metadata: Mapping[str, str]


@dataclass(frozen=True)
class RecorderStatus:
    """A snapshot of the recorder, safe to publish as telemetry.

    state: idle (never started), recording, stopped (cleanly), failed (error holds why).
    written: messages written to the file; durable: of those, messages in chunks
    already handed to the operating system (they survive a process kill);
    dropped: pushes refused because the queue was full; invalid: messages the writer
    could not encode (wrong arity, unknown channel, unserialisable value);
    queue_depth: messages waiting; bytes_written: file size so far [B].
    """

    state: RecorderState
    path: str
    error: str
    written: int
    durable: int
    dropped: int
    invalid: int
    queue_depth: int
    chunks: int
    bytes_written: int


def _flatten(prefix: str, value: Any, out: dict[str, str]) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = json.dumps(value, default=str)


def _to_builtin(obj: Any) -> Any:
    """JSON fallback for numpy scalars and bytes."""
    item = getattr(obj, "item", None)
    if callable(item):
        return item()
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(obj)).decode("ascii")
    raise TypeError(f"value {obj!r} of type {type(obj).__name__} is not JSON serialisable")


def _sanitize(values: Sequence[Any]) -> list[Any]:
    """Replace non-finite floats (not valid JSON) by None (JSON null)."""
    return [None if isinstance(v, float) and not math.isfinite(v) else v for v in values]


_ENCODER: Final = json.JSONEncoder(
    allow_nan=False, separators=(",", ":"), default=_to_builtin, ensure_ascii=True
)


def _record_schema(schema_name: str, fields: Sequence[Field], description: str) -> dict[str, Any]:
    props: dict[str, Any] = {}
    for f in fields:
        prop: dict[str, Any] = {"type": f.type}
        text = f.description
        if f.unit:
            text = f"{text} [{f.unit}]".strip()
        if text:
            prop["description"] = text
        props[f.name] = prop
    schema: dict[str, Any] = {
        "title": schema_name,
        "type": "object",
        "properties": props,
        "required": [f.name for f in fields],
    }
    if description:
        schema["description"] = description
    return schema


FRAME_FIELDS: Final = (
    "timestamp",
    "id",
    "is_fd",
    "is_extended",
    "is_error",
    "bitrate_switch",
    "error_state_indicator",
    "dlc",
    "data",
    "data_hex",
)

FRAME_JSON_SCHEMA: Final[Mapping[str, Any]] = {
    "title": CAN_FRAME_SCHEMA,
    "type": "object",
    "description": "One CAN or CAN FD frame as seen on the bus.",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "Frame time (the message log time split in seconds and nanoseconds)",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "id": {"type": "integer", "description": "Arbitration id (11 or 29 bit)"},
        "is_fd": {"type": "boolean"},
        "is_extended": {"type": "boolean", "description": "29-bit identifier"},
        "is_error": {"type": "boolean", "description": "Error frame"},
        "bitrate_switch": {"type": "boolean", "description": "CAN FD BRS flag"},
        "error_state_indicator": {"type": "boolean", "description": "CAN FD ESI flag"},
        "dlc": {"type": "integer", "description": "Data length [B]"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "data_hex": {"type": "string", "description": "Data as upper-case hex, for humans"},
    },
    "required": list(FRAME_FIELDS),
}

_RECORDER_STATUS_FIELDS: Final = (
    Field("written", "integer", description="messages written so far"),
    Field("dropped", "integer", description="pushes refused because the queue was full"),
    Field("invalid", "integer", description="messages that could not be encoded"),
    Field("queue_depth", "integer", description="messages waiting in the queue"),
)


def _encode_frame(t_ns: int, values: tuple[Any, ...]) -> bytes:
    can_id, is_fd, is_ext, is_err, brs, esi, dlc, data = values
    sec, nsec = divmod(t_ns, 1_000_000_000)
    obj = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "id": int(can_id),
        "is_fd": bool(is_fd),
        "is_extended": bool(is_ext),
        "is_error": bool(is_err),
        "bitrate_switch": bool(brs),
        "error_state_indicator": bool(esi),
        "dlc": int(dlc),
        "data": base64.b64encode(data).decode("ascii"),
        "data_hex": data.hex().upper(),
    }
    return orjson.dumps(obj)


_ORJSON_OPTIONS: Final = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME
"""Dataclasses and datetimes go to ``_to_builtin`` (and are refused), as json refuses them."""


def _record_encoder(fields: tuple[str, ...]) -> Callable[[int, tuple[Any, ...]], bytes]:
    """The JSON encoder of one record channel's messages. orjson writes them (about 7x
    faster than json: 1.3 against 9.2 us for the 16 fields of /ctrl/cascade), NaN and
    infinities as null, floats in their shortest form that reads back to the same
    float; what orjson refuses (an integer beyond 64 bits, a lone surrogate, a value
    ``_to_builtin`` cannot turn into JSON) goes to json, which writes it or refuses it
    as before."""
    n = len(fields)
    dumps = orjson.dumps
    refused = orjson.JSONEncodeError
    options = _ORJSON_OPTIONS

    def encode(t_ns: int, values: tuple[Any, ...]) -> bytes:
        if len(values) != n:
            raise ValueError(f"{len(values)} values for {n} fields {fields}")
        obj = dict(zip(fields, values, strict=True))
        try:
            return dumps(obj, default=_to_builtin, option=options)
        except refused:
            pass
        try:
            text = _ENCODER.encode(obj)
        except ValueError:
            text = _ENCODER.encode(dict(zip(fields, _sanitize(values), strict=True)))
        return text.encode("ascii")

    return encode


class _ZstdAtLevel:
    """Stands in for the zstandard module inside mcap.writer, which compresses every
    chunk with ``zstandard.compress(data)`` (zstd's default level 3, a new compression
    context each time) and has no setting for either: the thread that writes a
    recording compresses at the level its :class:`_McapFile` set
    (:func:`_use_zstd_level`), with one context it keeps; any other thread as the
    library would. Measured (BENCHMARKS.md, recorder lateness): the library's level 3
    with a new context per chunk raised the lateness p99 of a control loop on the next
    CPU by about 100 us; level 1 with a kept context by far less."""

    def __init__(self) -> None:
        self._local = threading.local()

    def set_level(self, level: int) -> None:
        if getattr(self._local, "level", None) != level:
            self._local.level = level
            self._local.compressor = zstandard.ZstdCompressor(level=level)

    def compress(self, data: bytes) -> bytes:
        compressor = getattr(self._local, "compressor", None)
        if compressor is None:
            return zstandard.compress(data)
        out: bytes = compressor.compress(data)
        return out


_ZSTD: Final = _ZstdAtLevel()
setattr(_mcap_writer, "zstandard", _ZSTD)  # noqa: B010 - not exported; see _ZstdAtLevel


def _use_zstd_level(level: int) -> None:
    """Compress the chunks this thread's mcap Writer closes at zstd ``level``."""
    _ZSTD.set_level(level)


_MESSAGE_RECORD: Final = struct.Struct("<BQHIQQ")
"""A Message record's opcode, length, channel id, sequence, log and publish time."""


class _FastMessageIndex(MessageIndex):
    """mcap's MessageIndex, written with one struct call instead of two per entry."""

    def write(self, stream: RecordBuilder) -> None:
        recs = self.records
        n = len(recs)
        stream.write(
            struct.pack(
                f"<BQHI{2 * n}Q",
                0x07,  # MessageIndex
                6 + 16 * n,
                self.channel_id,
                16 * n,
                *itertools.chain.from_iterable(recs),
            )
        )


class _FastChunkBuilder(ChunkBuilder):
    """mcap's ChunkBuilder, the same bytes with less Python per message: the Message
    record goes out in two writes instead of seven, and its index in one
    (tests/test_recorder.py compares whole files with the library's builder)."""

    def add_message(self, message: Message) -> None:
        t = message.log_time
        if self.num_messages == 0 or t < self.message_start_time:
            self.message_start_time = t
        if t > self.message_end_time:
            self.message_end_time = t
        cid = message.channel_id
        index = self.message_indices.get(cid)
        if index is None:
            index = self.message_indices[cid] = _FastMessageIndex(channel_id=cid, records=[])
        out = self.record_writer
        index.records.append((t, out.count))
        self.num_messages += 1
        data = message.data
        out.write(
            _MESSAGE_RECORD.pack(
                0x05, 22 + len(data), cid, message.sequence, t, message.publish_time
            )
        )
        out.write(data)


def _use_fast_chunks(writer: Writer) -> None:
    """Give an mcap Writer the :class:`_FastChunkBuilder` (it has no setting for its
    chunk builder; the attribute is the library's, pinned in pyproject.toml)."""
    if getattr(writer, "_Writer__chunk_builder", None) is not None:
        writer._Writer__chunk_builder = _FastChunkBuilder()  # type: ignore[attr-defined]


RECORDER_THREAD_STACK_BYTES: Final = 512 * 1024
"""Stack of the recorder's own thread (shipper or writer) [bytes]. The default is the
stack ulimit, 8 MiB here, and under the daemon's ``mlockall(MCL_FUTURE)`` the kernel
populates and locks all of it when the thread starts, milliseconds of work under the
process's memory lock. The thread needs little: pickle, orjson and the mcap
writer recurse over flat tuples."""

_STACK_LOCK: Final = threading.Lock()


def _start_small_stack(thread: threading.Thread) -> None:
    """Start ``thread`` with :data:`RECORDER_THREAD_STACK_BYTES` of stack.
    ``threading.stack_size`` is process-wide: it is set only around this start, under a
    lock, and restored at once."""
    with _STACK_LOCK:
        old = threading.stack_size(RECORDER_THREAD_STACK_BYTES)
        try:
            thread.start()
        finally:
            threading.stack_size(old)


WRITER_MODULE: Final = "roller_rig.rig.recording.writer_proc"
"""The writer process's module, run with ``python -m``."""

_COMPRESSION: Final = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class Recorder:
    """MCAP recorder with a non-blocking push API and its own writer thread.

    ``dbc_text`` and ``resolved_config`` (the configuration the run uses, a nested
    mapping) are stored in every file this recorder writes, as attachments
    ``rig.dbc`` and ``config.json`` and as metadata ``rig.config``; :meth:`start` may
    replace them. Register channels before the first :meth:`start`.

    With ``writer = "process"`` the writer process of a recording that stopped cleanly
    serves the next one too (:meth:`_spawn_writer`); :meth:`close` ends it.
    """

    def __init__(
        self,
        config: RecorderConfig | None = None,
        *,
        dbc_text: str | None = None,
        resolved_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.config = config if config is not None else RecorderConfig()
        self._dbc_text = dbc_text
        self._resolved_config = resolved_config
        self._specs: list[ChannelSpec | None] = [None]  # index = channel id (ids start at 1)
        self._topics: set[str] = set()
        self._queue: collections.deque[tuple[int, int, tuple[Any, ...]]] = collections.deque()
        self._phase: tuple[Callable[[], int], int] | None = None
        self._capacity = self.config.queue_capacity
        self._accepting = False
        self._stop_requested = False
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # start/stop only, never taken by push
        self._state: RecorderState = "idle"
        self._path = ""
        self._error = ""
        self._dropped = 0
        self._counters = _Counters()
        self._ship_invalid = 0
        self._ship_last_invalid = ""
        self._stop_timeout_s = 30.0
        self._ship_rt: tuple[int, tuple[int, ...]] = (0, ())
        self._writer_rt: tuple[RtResult, ...] = ()
        self.writer_pid = 0
        """Process id of the newest writer process (0: none started yet)."""
        self._idle_writer: tuple[subprocess.Popen[bytes], Link] | None = None
        """The writer process of the last recording that stopped cleanly, waiting for
        the next set-up (see :meth:`start`); None when there is none."""
        self.ship_rt_results: tuple[RtResult, ...] = ()
        """What the operating system said to the shipper thread's real-time settings
        (see :meth:`align_to_loop`); empty until a recording with the writer process
        has started."""

    # ------------------------------------------------------------------ set-up
    def _add_spec(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        fields: tuple[str, ...],
        kind: Literal["record", "frame"],
        metadata: Mapping[str, str],
    ) -> int:
        if self._thread is not None:
            raise InitializationError(f"channel {topic!r}: register channels before start()")
        if not _TOPIC_RE.match(topic):
            raise InitializationError(f"channel topic {topic!r} is not a valid topic name")
        if topic in self._topics or topic == RECORDER_STATUS_TOPIC:
            raise InitializationError(f"channel topic {topic!r} is registered twice")
        if not schema_name:
            raise InitializationError(f"channel {topic!r}: empty schema name")
        cid = len(self._specs)
        self._specs.append(
            ChannelSpec(cid, topic, schema_name, schema, fields, kind, dict(metadata))
        )
        self._topics.add(topic)
        return cid

    def register_channel(
        self,
        topic: str,
        schema_name: str,
        fields: Sequence[str | Field],
        *,
        description: str = "",
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a record channel; returns its id for :meth:`push`.

        ``fields`` are the ordered field names of the value tuples, each a
        :class:`Field` or a plain name (a number). The JSON Schema is generated
        with ``title = schema_name`` and one typed property per field, so Foxglove
        plots ``/topic.field`` directly.
        """
        specs = [f if isinstance(f, Field) else Field(f) for f in fields]
        if not specs:
            raise InitializationError(f"channel {topic!r}: no fields")
        names = tuple(f.name for f in specs)
        for f in specs:
            if not _FIELD_RE.match(f.name):
                raise InitializationError(f"channel {topic!r}: bad field name {f.name!r}")
            if f.type not in _JSON_TYPES:
                raise InitializationError(
                    f"channel {topic!r}: field {f.name!r} has type {f.type!r}, "
                    f"expected one of {', '.join(_JSON_TYPES)}"
                )
        if len(set(names)) != len(names):
            raise InitializationError(f"channel {topic!r}: duplicate field names in {names}")
        schema = _record_schema(schema_name, specs, description)
        return self._add_spec(topic, schema_name, schema, names, "record", metadata or {})

    def register_frame_channel(
        self, topic: str, *, bus: str = "can0", direction: Literal["rx", "tx"] = "rx"
    ) -> int:
        """Register a CAN frame channel (schema ``rig.CanFrame``); returns its id.

        ``bus`` (the interface name, e.g. ``can0``) and ``direction`` go into the
        channel metadata; ``rig log export --format candump`` uses them.
        """
        if direction not in ("rx", "tx"):
            raise InitializationError(f"frame channel {topic!r}: direction must be rx or tx")
        if not bus or any(c.isspace() for c in bus):
            raise InitializationError(f"frame channel {topic!r}: bad bus name {bus!r}")
        return self._add_spec(
            topic,
            CAN_FRAME_SCHEMA,
            FRAME_JSON_SCHEMA,
            FRAME_FIELDS,
            "frame",
            {"bus": bus, "direction": direction},
        )

    def register_transition_channel(self, topic: str = "/rig/state/transitions") -> int:
        """Register a state-transition channel: push (from_state, to_state, reason)."""
        return self.register_channel(
            topic,
            TRANSITION_SCHEMA,
            [
                Field("from_state", "string"),
                Field("to_state", "string"),
                Field("reason", "string"),
            ],
            description="A transition of the safety state machine",
        )

    def register_fault_channel(self, topic: str = "/rig/faults") -> int:
        """Register a fault channel: push (code, message)."""
        return self.register_channel(
            topic,
            FAULT_SCHEMA,
            [Field("code", "string"), Field("message", "string")],
            description="A fault raised by a watchdog or a driver",
        )

    @property
    def channels(self) -> tuple[ChannelSpec, ...]:
        """The registered channels, in id order."""
        return tuple(s for s in self._specs if s is not None)

    # ------------------------------------------------------------------ hot path
    def push(self, channel_id: int, t_ns: int, values: tuple[Any, ...]) -> bool:
        """Queue one message; never blocks, never raises. Call from the control loop.

        ``t_ns``: time stamp [ns]; ``values``: an immutable tuple in the channel's
        field order. Returns ``False`` when not recording, or when the queue is full
        (counted in ``status().dropped``).
        """
        if not self._accepting:
            return False
        queue = self._queue
        if len(queue) >= self._capacity:
            self._dropped += 1
            return False
        queue.append((channel_id, t_ns, values))
        return True

    def push_frame(
        self,
        channel_id: int,
        t_ns: int,
        can_id: int,
        is_fd: bool,
        is_extended: bool,
        is_error: bool,
        dlc: int,
        data_bytes: bytes | bytearray,
        bitrate_switch: bool = False,
        error_state_indicator: bool = False,
    ) -> bool:
        """Queue one CAN frame on a frame channel; never blocks, never raises.

        ``dlc`` is the data length in bytes. A ``bytearray`` is copied (the caller may
        reuse its buffer); ``bytes`` are kept as they are.
        """
        if not self._accepting:
            return False
        queue = self._queue
        if len(queue) >= self._capacity:
            self._dropped += 1
            return False
        queue.append(
            (
                channel_id,
                t_ns,
                (
                    can_id,
                    is_fd,
                    is_extended,
                    is_error,
                    bitrate_switch,
                    error_state_indicator,
                    dlc,
                    bytes(data_bytes),
                ),
            )
        )
        return True

    # ------------------------------------------------------------------ control
    def make_path(self, tag: str | None = None, now: datetime | None = None) -> Path:
        """The next recording path from the naming scheme (not yet existing)."""
        tag = tag if tag is not None else self.config.default_tag
        if not _TAG_RE.match(tag):
            raise OperationError(f"recording tag {tag!r} may hold only A-Z a-z 0-9 _ . -")
        when = now or datetime.now()
        name = tag.join(when.strftime(part) for part in self.config.file_name.split("{tag}"))
        base = Path(self.config.directory) / name
        path = base
        n = 1
        while path.exists():
            path = base.with_name(f"{base.stem}-{n}{base.suffix}")
            n += 1
        return path

    def align_to_loop(
        self,
        t0_ns: Callable[[], int],
        period_ns: int,
        *,
        sched_fifo_priority: int = 0,
        cpu_affinity: tuple[int, ...] = (),
        cycle_end_ns: Callable[[], int] | None = None,
    ) -> None:
        """Let the writer thread work only in the gap between two control cycles.

        ``t0_ns()`` gives the loop's deadline 0 on the ``time.monotonic_ns`` clock (0
        while the loop has not started), ``period_ns`` its period. The writer then
        encodes and writes only from ``loop_gap_after_s`` after a deadline until
        ``loop_gap_before_s`` before the next, so it holds the GIL while the loop
        sleeps, not while it runs: with the writer running at any time a waking loop
        waited for the GIL after every blocking call (measured: 1 % overruns at 1 kHz
        against 0.14 % without the recorder).

        With the writer process, ``sched_fifo_priority`` (1..99, below the loop's) and
        ``cpu_affinity`` (the loop's CPUs) put the shipper thread on the loop's core
        under SCHED_FIFO, beneath the loop: it then runs only while the loop sleeps,
        and no ordinary process can preempt it while it holds the GIL (a descheduled
        GIL holder would keep a waking loop waiting for a whole time slice). The writer
        process is then kept off the loop's CPUs (on a kernel without full preemption,
        its file writes would otherwise delay the loop's wake-up). What the operating
        system refuses is reported in :attr:`ship_rt_results`; 0 and ``()`` leave the
        threads alone.

        ``cycle_end_ns()``, when given, is the time the loop's newest cycle ended
        (:attr:`rig.loop.Loop.cycle_end_ns`): the threads of this process then start
        only once the current cycle has really ended, however long it runs (a plant
        cycle that sends eight frames takes 0.7 ms, longer than ``loop_gap_after_s``),
        not merely ``loop_gap_after_s`` after its deadline.
        """
        self._phase = (t0_ns, period_ns)
        self._cycle_end = cycle_end_ns
        self._ship_rt = (sched_fifo_priority, tuple(cpu_affinity))

    def start(
        self,
        path: str | Path | None = None,
        *,
        tag: str | None = None,
        dbc_text: str | None = None,
        resolved_config: Mapping[str, Any] | None = None,
    ) -> Path:
        """Open a new recording and start the writer thread; returns the file path.

        ``path`` defaults to the naming scheme with ``tag``. Raises
        :class:`InitializationError` when the file cannot be created and
        :class:`OperationError` when already recording. Errors writing the file
        after this returns are reported in :meth:`status`, not raised.
        """
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                raise OperationError(f"already recording to {self._path}")
            if len(self._specs) == 1:
                raise InitializationError("no channel registered before start()")
            if dbc_text is not None:
                self._dbc_text = dbc_text
            if resolved_config is not None:
                self._resolved_config = resolved_config
            p = Path(path) if path is not None else self.make_path(tag)
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                stream = open(p, "wb")  # noqa: SIM115 - closed by the writer thread
            except OSError as exc:
                self._state = "failed"
                self._error = f"cannot create {p}: {exc}"
                raise InitializationError(self._error) from exc
            self._queue.clear()
            self._path = str(p)
            self._error = ""
            self._dropped = 0
            self._counters = _Counters()
            self._ship_invalid = 0
            self._ship_last_invalid = ""
            self._stop_requested = False
            self._state = "recording"
            self._accepting = True
            context = _FileContext(
                path=p,
                tag=tag if tag is not None else self.config.default_tag,
                dbc_text=self._dbc_text,
                resolved_config=self._resolved_config,
            )
            if self.config.writer == "process":
                stream.close()
                proc, link = self._spawn_writer(context)
                self._thread = threading.Thread(
                    target=self._ship, args=(proc, link), name="rig-recorder-ship", daemon=True
                )
            else:
                self._thread = threading.Thread(
                    target=self._run, args=(stream, context), name="rig-recorder", daemon=True
                )
            _start_small_stack(self._thread)
            return p

    def _keep_off_loop_cpus(self, pid: int) -> tuple[RtResult, ...]:
        """Pin the writer process to the CPUs the loop does not use (when it uses some)."""
        loop_cpus = set(self._ship_rt[1])
        if not loop_cpus or not hasattr(os, "sched_setaffinity"):
            return ()
        others = sorted(os.sched_getaffinity(0) - loop_cpus)
        key = "cpu_affinity"
        if not others:
            return (
                RtResult(
                    key,
                    False,
                    f"recorder writer process shares the loop's CPUs "
                    f"{sorted(loop_cpus)}: no other CPU is allowed",
                ),
            )
        try:
            os.sched_setaffinity(pid, others)
        except OSError as exc:
            return (
                RtResult(
                    key, False, f"recorder writer process not moved off the loop's CPUs: {exc}"
                ),
            )
        return (
            RtResult(
                key,
                True,
                f"recorder writer process pinned to CPUs {others}, off "
                f"the loop's {sorted(loop_cpus)}",
            ),
        )

    def _spawn_writer(self, context: _FileContext) -> tuple[subprocess.Popen[bytes], Link]:
        """The writer process for a new recording, sent its set-up: the idle one of the
        previous recording when it is still alive, else a new ``python -m
        rig.recorder_proc``. A new process starts Python and imports the mcap and zstd
        modules, about 0.1 s of CPU at whatever phase of the control loop (``time python
        -c 'import rig.recorder_proc'``: 0.09-0.14 s); on the 2-vCPU VM that made
        the loop's p99 2-3 ms for half a second after an operator's start (BENCHMARKS.md,
        "transients"), so a process once started serves every later recording."""
        try:
            setup = pickle.dumps(
                ("setup", self.config, self.channels, context), protocol=pickle.HIGHEST_PROTOCOL
            )
        except Exception as exc:
            self._state = "failed"
            self._error = f"recording set-up cannot be sent to the writer process: {exc}"
            raise InitializationError(self._error) from exc
        idle, self._idle_writer = self._idle_writer, None
        if idle is not None:
            proc, link = idle
            if proc.poll() is None:
                try:
                    link.send_bytes(setup)
                    return proc, link
                except OSError:
                    pass  # it went away meanwhile: a new one below
            _end_writer(proc, link, 1.0)
        proc, link = self._new_writer()
        try:
            link.send_bytes(setup)
        except OSError as exc:
            _end_writer(proc, link, 0.0)
            self._state = "failed"
            self._error = f"the writer process did not take its set-up: {exc}"
            raise InitializationError(self._error) from exc
        return proc, link

    def _new_writer(self) -> tuple[subprocess.Popen[bytes], Link]:
        """Start ``python -m rig.recorder_proc`` on its end of a new socket pair."""
        ours, theirs = socket.socketpair()
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", WRITER_MODULE, str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
            )
        except OSError as exc:
            ours.close()
            self._state = "failed"
            self._error = f"cannot start the writer process ({sys.executable}): {exc}"
            raise InitializationError(self._error) from exc
        finally:
            theirs.close()
        self._writer_rt = self._keep_off_loop_cpus(proc.pid)
        self.writer_pid = proc.pid
        return proc, Link(ours)

    def close(self, timeout_s: float = 30.0) -> RecorderStatus:
        """Stop recording (see :meth:`stop`) and end the idle writer process; returns
        the last status. The recorder may start again afterwards (with a new writer
        process). Without it the idle writer ends when this process does (it reads end
        of file on its socket)."""
        status = self.stop(timeout_s)
        with self._lock:
            idle, self._idle_writer = self._idle_writer, None
        if idle is not None:
            _end_writer(*idle, timeout_s)
        return status

    def stop(self, timeout_s: float = 30.0) -> RecorderStatus:
        """Stop accepting, write what is queued, finish the file; returns the status.

        Safe to call when not recording. Raises :class:`OperationError` only if the
        writer thread does not finish within ``timeout_s`` [s].
        """
        with self._lock:
            self._accepting = False
            self._stop_timeout_s = timeout_s
            self._stop_requested = True
            thread = self._thread
            if thread is not None:
                thread.join(timeout_s)
                if thread.is_alive():
                    raise OperationError(
                        f"recorder writer did not finish {self._path} within {timeout_s} s"
                    )
                self._thread = None
            return self.status()

    def status(self) -> RecorderStatus:
        """A snapshot of state and counters; callable from any thread."""
        c = self._counters
        return RecorderStatus(
            state=self._state,
            path=self._path,
            error=self._error,
            written=c.written,
            durable=c.durable,
            dropped=self._dropped,
            invalid=c.invalid + self._ship_invalid,
            queue_depth=len(self._queue),
            chunks=c.chunks,
            bytes_written=c.bytes,
        )

    @property
    def last_invalid(self) -> str:
        """Why the most recent invalid message was refused ("" when none was)."""
        return self._counters.last_invalid or self._ship_last_invalid

    @property
    def recording(self) -> bool:
        """True while pushes are accepted."""
        return self._accepting

    # ------------------------------------------------------------------ writer thread
    def _run(self, stream: IO[bytes], context: _FileContext) -> None:
        gap = self._gap_wait if self._phase is not None else None
        file = _McapFile(self.config, self.channels, stream, context, self._counters, gap)
        try:
            file.open()
            self._drain(file)
            file.close(self._dropped)
            self._state = "stopped"
        except Exception as exc:  # any failure stops the recording, never raises out
            self._accepting = False
            self._error = f"write error on {context.path}: {type(exc).__name__}: {exc}"
            self._state = "failed"
            file.abandon()

    def _drain(self, file: _McapFile) -> None:
        """The writer thread's loop: encode and write queued messages until stopped."""
        cfg = self.config
        queue = self._queue
        popleft = queue.popleft
        write = file.write
        batch_max = cfg.writer_batch
        yield_s = cfg.writer_yield_s
        sleep = time.sleep
        gap = file.gap
        while True:
            batch = 0
            while queue and batch < batch_max:
                if gap is not None:
                    gap()
                cid, t_ns, values = popleft()
                batch += 1
                write(cid, t_ns, values)
            file.tick(self._dropped, len(queue))
            if not queue:
                if self._stop_requested:
                    return
                sleep(cfg.poll_interval_s)
            elif yield_s:
                # Give the GIL away: a control loop waking now would otherwise wait up to
                # sys.getswitchinterval() (5 ms by default) for this thread to let go.
                sleep(yield_s)

    # ------------------------------------------------------------------ shipper thread
    def _ship(self, proc: subprocess.Popen[bytes], link: Link) -> None:
        """The shipper thread (writer process mode): batches of queued tuples go to the
        writer process, its counter reports come back into :meth:`status`."""
        queue = self._queue
        popleft = queue.popleft
        batch_max = self.config.ship_batch
        poll_s = self.config.poll_interval_s
        gap = self._gap_wait if self._phase is not None else None
        sleep = time.sleep
        priority, cpus = self._ship_rt
        results: list[RtResult] = []
        if cpus:
            results.append(set_affinity(cpus, "recorder shipper thread"))
        if priority:
            results.append(set_sched_fifo(priority, "recorder shipper thread"))
        self.ship_rt_results = (*self._writer_rt, *results)
        try:
            while True:
                if queue:
                    if gap is not None:
                        gap()
                    items = [popleft() for _ in range(min(len(queue), batch_max))]
                    link.send_bytes(self._pickle_batch(items))
                for msg in link.poll():
                    self._take_report(msg)
                if self._state == "failed":
                    return
                if not queue:
                    if self._stop_requested:
                        link.send(("stop", self._dropped))
                        self._await_end(link)
                        return
                    sleep(poll_s)
        except (OSError, EOFError) as exc:
            self._writer_lost(proc, link, exc)
        finally:
            if self._state == "stopped" and proc.poll() is None:
                self._idle_writer = (proc, link)  # it waits for the next set-up
            else:
                _end_writer(proc, link, self._stop_timeout_s)

    def _pickle_batch(self, items: list[tuple[int, int, tuple[Any, ...]]]) -> bytes:
        """One batch message; a tuple that cannot be pickled is counted invalid."""
        dumps = pickle.dumps
        try:
            return dumps(
                ("batch", self._dropped, len(self._queue), *self._loop_phase(), items), protocol=5
            )
        except Exception:
            good = []
            for item in items:
                try:
                    dumps(item, protocol=5)
                except Exception as exc:  # a bad message is counted, not fatal
                    self._ship_invalid += 1
                    self._ship_last_invalid = (
                        f"channel {item[0]!r}: cannot be sent to the writer process: "
                        f"{type(exc).__name__}: {exc}"
                    )
                    continue
                good.append(item)
            return dumps(
                ("batch", self._dropped, len(self._queue), *self._loop_phase(), good), protocol=5
            )

    def _take_report(self, msg: Any) -> str:
        """Copy a writer process report into the counters; returns its state."""
        _, state, error, written, durable, invalid, chunks, nbytes, last_invalid = msg
        c = _Counters()
        c.written, c.durable, c.invalid = written, durable, invalid
        c.chunks, c.bytes, c.last_invalid = chunks, nbytes, last_invalid
        self._counters = c  # one assignment: status() sees a consistent snapshot
        if state == "failed":
            self._accepting = False
            self._error = error
            self._state = "failed"
        return str(state)

    def _await_end(self, link: Link) -> None:
        """After ``stop``: wait for the writer's last report (bounded by stop's timeout)."""
        deadline = time.monotonic() + self._stop_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise EOFError(f"no final report within {self._stop_timeout_s} s")
            msg = link.recv(left)
            if msg is not None and self._take_report(msg) in ("stopped", "failed"):
                if self._state != "failed":
                    self._state = "stopped"
                return

    def _writer_lost(self, proc: subprocess.Popen[bytes], link: Link, exc: BaseException) -> None:
        """The socket broke: take the writer's last reports (a failed one says why),
        else report the writer process as lost."""
        self._accepting = False
        with contextlib.suppress(OSError, EOFError):
            while (msg := link.recv(0.5)) is not None:
                self._take_report(msg)
        if self._state == "failed":
            return
        try:
            code: int | None = proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        self._error = (
            f"writer process for {self._path} lost (exit status {code}): "
            f"{type(exc).__name__}: {exc}"
        )
        self._state = "failed"

    def _gap_wait(self) -> None:
        """Sleep until the loop is between two cycles (see :meth:`align_to_loop`)."""
        phase = self._phase
        if phase is None:
            return
        cfg = self.config
        wait_for_gap(
            phase[0](),
            phase[1],
            int(cfg.loop_gap_after_s * 1e9),
            int(cfg.loop_gap_before_s * 1e9),
            self._cycle_end,
        )

    def _loop_phase(self) -> tuple[int, int]:
        """(deadline 0 [ns, monotonic], period [ns]) of the aligned loop; (0, 0) if none."""
        phase = self._phase
        return (phase[0](), phase[1]) if phase is not None else (0, 0)


def _end_writer(proc: subprocess.Popen[bytes], link: Link, timeout_s: float) -> None:
    """Close the socket to a writer process (it finishes and exits on end of file) and
    reap it; killed after ``timeout_s`` [s]."""
    link.close()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


SHIP_PRIORITY_BELOW_LOOP: Final = 10
"""The shipper thread runs SCHED_FIFO this much below a SCHED_FIFO loop, on its CPUs: it
takes the loop's idle time, never its cycle."""


def shipper_rt(loop: LoopConfig, apply_rt: bool = True) -> tuple[int, tuple[int, ...]]:
    """(sched_fifo_priority, cpu_affinity) for :meth:`Recorder.align_to_loop` that put
    the shipper thread beneath the loop configured by ``loop`` on the loop's CPUs;
    (0, ()) when the loop itself does not ask for them (or ``apply_rt`` is false)."""
    if not apply_rt:
        return 0, ()
    prio = loop.sched_fifo_priority
    return (max(1, prio - SHIP_PRIORITY_BELOW_LOOP) if prio else 0), tuple(loop.cpu_affinity)


def wait_for_gap(
    t0_ns: int,
    period_ns: int,
    after_ns: int,
    before_ns: int,
    cycle_end_ns: Callable[[], int] | None = None,
) -> None:
    """Sleep until a loop with deadline 0 at ``t0_ns`` (``time.monotonic_ns``; 0: no
    loop yet) and period ``period_ns`` is between two cycles, and until ``before_ns``
    before the next deadline at the latest. Between two cycles means: from ``after_ns``
    after a deadline or, with ``cycle_end_ns`` (the end of the loop's newest cycle
    [ns]), from the moment the current cycle has ended. Returns at once when already
    there, when the gap is empty, and after two periods of waiting whatever the loop
    does (a loop that stopped or overruns for long must not stall its recorder). The
    monotonic clock is system-wide, so another process (the writer) can align too."""
    if not t0_ns or after_ns + before_ns >= period_ns:
        return
    clock = time.monotonic_ns
    give_up = clock() + 2 * period_ns
    while True:
        now = clock()
        x = (now - t0_ns) % period_ns
        if now >= give_up:
            return
        if x > period_ns - before_ns:
            # past the gap: wake again `after` into the next cycle, never at its deadline
            # (a thread waking then would ask for the GIL just as the loop starts)
            time.sleep((period_ns - x + after_ns) * 1e-9)
        elif cycle_end_ns is not None and cycle_end_ns() >= now - x:
            return  # the cycle of the newest deadline has ended
        elif x < after_ns:
            time.sleep((after_ns - x) * 1e-9)
        elif cycle_end_ns is None:
            return
        else:
            time.sleep(_CYCLE_POLL_S)  # a long cycle, still running past `after`


_CYCLE_POLL_S: Final = 1e-4
"""How often a waiting thread looks again whether a long cycle has ended [s] (each look
takes the GIL, so not more often than the loop's switch interval)."""


@dataclass(frozen=True)
class _FileContext:
    path: Path
    tag: str
    dbc_text: str | None
    resolved_config: Mapping[str, Any] | None


class _Counters:
    """The writer's counters; written by one thread only (the writer thread, the writer
    process, or the shipper thread copying the writer process's reports)."""

    __slots__ = ("bytes", "chunks", "durable", "invalid", "last_invalid", "written")

    def __init__(self) -> None:
        self.written = 0
        self.durable = 0
        self.invalid = 0
        self.chunks = 0
        self.bytes = 0
        self.last_invalid = ""


def _encoder_for(spec: ChannelSpec) -> Callable[[int, tuple[Any, ...]], bytes]:
    return _encode_frame if spec.kind == "frame" else _record_encoder(spec.fields)


class _McapFile:
    """One recording being written (not thread-safe: the writer thread or the writer
    process only). ``gap``, when given, is called before every message and every chunk
    close (the writer thread's alignment to the control loop)."""

    def __init__(
        self,
        config: RecorderConfig,
        specs: Sequence[ChannelSpec],
        stream: IO[bytes],
        context: _FileContext,
        counters: _Counters,
        gap: Callable[[], None] | None = None,
    ) -> None:
        self.config = config
        self.specs = tuple(specs)
        self.stream = stream
        self.context = context
        self.c = counters
        self.gap = gap
        self.writer = Writer(
            stream,
            chunk_size=2**62,  # chunks are closed by _close_chunk, never by the library
            compression=_COMPRESSION[config.compression],
            index_types=IndexType.ALL
            if config.message_index
            else IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA,
        )
        _use_fast_chunks(self.writer)
        self.mcap_ids: list[int] = [0]
        self.encoders: list[Callable[[int, tuple[Any, ...]], bytes] | None] = [None]
        for spec in self.specs:
            self.encoders.append(_encoder_for(spec))
        self.status_id = 0
        self.chunk_bytes = 0
        self.chunk_messages = 0
        self.last_t_ns: int | None = None
        self.last_flush = self.last_status = time.monotonic()

    def open(self) -> None:
        """Start the file; called on the thread that then writes and closes it."""
        _use_zstd_level(self.config.zstd_level)  # this thread's chunks, at this level
        ctx, w = self.context, self.writer
        w.start(profile="", library="rig.recorder")
        schema_ids: dict[tuple[str, str], int] = {}
        for spec in self.specs:
            data = json.dumps(spec.schema, sort_keys=False)
            key = (spec.schema_name, data)
            if key not in schema_ids:
                schema_ids[key] = w.register_schema(
                    name=spec.schema_name, encoding="jsonschema", data=data.encode()
                )
            meta = dict(spec.metadata)
            meta["fields"] = ",".join(spec.fields)
            self.mcap_ids.append(
                w.register_channel(
                    topic=spec.topic,
                    message_encoding="json",
                    schema_id=schema_ids[key],
                    metadata=meta,
                )
            )
        status_schema = _record_schema(
            RECORDER_STATUS_SCHEMA, _RECORDER_STATUS_FIELDS, "The recorder's own counters"
        )
        sid = w.register_schema(
            name=RECORDER_STATUS_SCHEMA,
            encoding="jsonschema",
            data=json.dumps(status_schema).encode(),
        )
        self.status_id = w.register_channel(
            topic=RECORDER_STATUS_TOPIC,
            message_encoding="json",
            schema_id=sid,
            metadata={"fields": ",".join(f.name for f in _RECORDER_STATUS_FIELDS)},
        )
        now_wall = time.time_ns()
        w.add_metadata(
            RECORDING_METADATA,
            {
                "started_wall_ns": str(now_wall),
                "started_monotonic_ns": str(time.monotonic_ns()),
                "host": socket.gethostname(),
                "tag": ctx.tag,
                "file": ctx.path.name,
                "recorder_config": json.dumps(dataclasses.asdict(self.config)),
            },
        )
        if ctx.resolved_config is not None:
            flat: dict[str, str] = {}
            _flatten("", ctx.resolved_config, flat)
            w.add_metadata(CONFIG_METADATA, flat)
            w.add_attachment(
                create_time=now_wall,
                log_time=now_wall,
                name=CONFIG_ATTACHMENT,
                media_type="application/json",
                data=json.dumps(ctx.resolved_config, indent=2, default=str).encode(),
            )
        if ctx.dbc_text is not None:
            w.add_attachment(
                create_time=now_wall,
                log_time=now_wall,
                name=DBC_ATTACHMENT,
                media_type="text/plain",
                data=ctx.dbc_text.encode(),
            )
        self.stream.flush()
        self.c.bytes = self.stream.tell()

    def write(self, cid: int, t_ns: int, values: tuple[Any, ...]) -> None:
        """Encode and add one message; a bad one is counted in ``invalid``, not raised.
        Closes the chunk when it has reached ``chunk_size``. Write errors raise."""
        c = self.c
        try:
            if not (0 < cid < len(self.mcap_ids)):
                raise ValueError(f"unknown channel id {cid!r}")
            if type(t_ns) is not int or not (0 <= t_ns < 1 << 64):
                raise ValueError(f"time stamp {t_ns!r} is not an integer in [0, 2**64) ns")
            encoder = self.encoders[cid]
            assert encoder is not None
            data = encoder(t_ns, values)
        except Exception as exc:  # a bad message is counted, not fatal
            c.invalid += 1
            c.last_invalid = f"channel {cid!r}: {type(exc).__name__}: {exc}"
            return
        self.writer.add_message(self.mcap_ids[cid], t_ns, data, t_ns)
        c.written += 1
        self.chunk_messages += 1
        self.last_t_ns = t_ns
        self.chunk_bytes += _MESSAGE_RECORD_OVERHEAD + len(data)
        if self.chunk_bytes >= self.config.chunk_size:
            if self.gap is not None:
                self.gap()
            self._close_chunk()

    def tick(self, dropped: int, queue_depth: int) -> None:
        """Write the status message and close a chunk that waited ``flush_interval_s``,
        when due."""
        now = time.monotonic()
        cfg = self.config
        if now - self.last_status >= cfg.status_interval_s:
            self._write_status(dropped, queue_depth)
            self.last_status = now
        if self.chunk_bytes and now - self.last_flush >= cfg.flush_interval_s:
            if self.gap is not None:
                self.gap()
            self._close_chunk()

    def next_tick_s(self) -> float:
        """Seconds until :meth:`tick` has something to do (at most the status period)."""
        cfg = self.config
        now = time.monotonic()
        due = self.last_status + cfg.status_interval_s
        if self.chunk_bytes:
            due = min(due, self.last_flush + cfg.flush_interval_s)
        return max(0.0, due - now)

    def _close_chunk(self) -> None:
        """Close the open chunk and hand it to the OS (and to disk when fsync is on)."""
        self.writer.flush()  # type: ignore[no-untyped-call]
        if self.config.fsync:
            os.fsync(self.stream.fileno())
        c = self.c
        c.chunks += 1
        c.durable += self.chunk_messages
        c.bytes = self.stream.tell()
        self.chunk_bytes = 0
        self.chunk_messages = 0
        self.last_flush = time.monotonic()

    def _write_status(self, dropped: int, queue_depth: int) -> None:
        if self.last_t_ns is None:
            return
        c = self.c
        data = _ENCODER.encode(
            {
                "written": c.written,
                "dropped": dropped,
                "invalid": c.invalid,
                "queue_depth": queue_depth,
            }
        ).encode()
        self.writer.add_message(self.status_id, self.last_t_ns, data, self.last_t_ns)
        self.chunk_bytes += _MESSAGE_RECORD_OVERHEAD + len(data)

    def close(self, dropped: int) -> None:
        """Write the last status, the summary and the footer; close the file."""
        c = self.c
        self._write_status(dropped, 0)
        self.writer.add_metadata(
            SUMMARY_METADATA,
            {
                "written": str(c.written),
                "dropped": str(dropped),
                "invalid": str(c.invalid),
                "last_invalid": c.last_invalid,
                "stopped_wall_ns": str(time.time_ns()),
            },
        )
        if self.chunk_bytes:
            c.chunks += 1
        self.writer.finish()  # type: ignore[no-untyped-call]
        c.durable = c.written
        self.stream.flush()
        if self.config.fsync:
            os.fsync(self.stream.fileno())
        c.bytes = self.stream.tell()
        self.stream.close()

    def abandon(self) -> None:
        """Close the file after a failure, ignoring further errors."""
        try:
            self.stream.close()
        except Exception:  # the stream is already broken; nothing more to report
            raw = getattr(self.stream, "raw", None)
            if raw is not None:
                with contextlib.suppress(OSError):
                    raw.close()
