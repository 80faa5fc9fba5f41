"""One MCAP recording being written, with foxglove-sdk's MCAP writer (``foxglove.open_mcap``,
compiled) through its public API (the writer process's work,
:mod:`rig.recording.writer_proc`).

Why this writer: in the writer process it writes the daemon's mix about 3 times as fast
as the mcap library's pure-Python ``mcap.writer.Writer`` (52 000 against 18 000
messages/s, encoding included, on the loaded 2-CPU development machine), and it could
later also feed a live Foxglove view. Its write errors are not raised by
``Channel.log`` (the SDK prints them); the file object it writes to
(:class:`_ErrorKeepingFile`) keeps the first OS error, which is raised after the
message and on every chunk close, so a full disk fails the recording with the OS's text.

Chunks
    The recorder closes chunks itself, with the writer's public ``flush()``: when the
    open chunk's uncompressed size reaches ``chunk_size`` or when ``flush_interval_s``
    has passed. Every closed chunk goes to the operating system at once (``fsync``
    optionally), so a kill of the process loses only the chunk in progress. Chunks are
    compressed at the writer's default level (zstd or lz4, or none), on the writer
    process's one thread (``compression_threads = 0``); message indexes follow every
    chunk.

Time base
    Producers stamp messages on the ``time.monotonic_ns`` clock. The file's log time
    and publish time are Unix epoch nanoseconds: ``t_ns + epoch_offset_ns``, with
    ``epoch_offset_ns = time.time_ns() - time.monotonic_ns()`` taken once when the
    recording opens, so a step of the realtime clock during a recording does not
    bend its time axis. Metadata ``rig.recording`` holds ``time_base`` (``unix_epoch``)
    and ``epoch_offset_ns``; a reader gets the monotonic time back as
    ``log_time - epoch_offset_ns``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from roller_rig.rig.recording.schema import (
    CHANNELS_METADATA,
    CONFIG_ATTACHMENT,
    CONFIG_METADATA,
    DBC_ATTACHMENT,
    JSON_ENCODER,
    MESSAGE_RECORD_OVERHEAD,
    RECORDER_STATUS_FIELDS,
    RECORDER_STATUS_SCHEMA,
    RECORDER_STATUS_TOPIC,
    RECORDING_METADATA,
    SUMMARY_METADATA,
    TIME_BASE_EPOCH,
    ChannelSpec,
    encode_frame,
    fixed_encoder,
    flatten,
    record_encoder,
    record_schema,
)
from roller_rig.rig.recording.settings import RecorderConfig

COMPRESSION: Final[Mapping[str, MCAPCompression | None]] = {
    "zstd": MCAPCompression.Zstd,
    "lz4": MCAPCompression.Lz4,
    "none": None,
}


class _ErrorKeepingFile:
    """The file object the writer writes to: the recording's stream, keeping the first
    OSError of a write, seek or flush in ``error`` (the SDK does not raise it to the
    caller of ``Channel.log``)."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream
        self.error: OSError | None = None

    def _keeping(self, call: Callable[..., Any], *args: Any) -> Any:
        try:
            return call(*args)
        except OSError as exc:
            self.error = self.error or exc
            raise exc from None

    def write(self, data: bytes | bytearray) -> int:
        return int(self._keeping(self.stream.write, data))

    def seek(self, offset: int, whence: int = 0) -> int:
        return int(self._keeping(self.stream.seek, offset, whence))

    def tell(self) -> int:
        return self.stream.tell()

    def flush(self) -> None:
        self._keeping(self.stream.flush)

    def check(self) -> None:
        """Raise the kept error, if any."""
        if self.error is not None:
            raise self.error


@dataclass(frozen=True)
class FileContext:
    """Where and with what a recording is written: path, tag, DBC text, resolved
    configuration (sent to the writer process with the set-up)."""

    path: Path
    tag: str
    dbc_text: str | None
    resolved_config: Mapping[str, Any] | None


class Counters:
    """The writer's counters; written by the writer process only, and sent as they are
    (pickled) in its reports to the recording process, which only reads them."""

    __slots__ = ("bytes", "chunks", "durable", "invalid", "last_invalid", "written")

    def __init__(self) -> None:
        self.written = 0
        self.durable = 0
        self.invalid = 0
        self.chunks = 0
        self.bytes = 0
        self.last_invalid = ""


def _encoder_for(spec: ChannelSpec) -> Callable[[int, tuple[Any, ...]], bytes]:
    if spec.kind == "frame":
        return encode_frame
    if spec.layout is not None:
        return fixed_encoder(spec.layout)
    return record_encoder(spec.fields)


class McapFile:
    """One recording being written (not thread-safe: the writer process's one thread).
    ``gap``, when given, is called before every chunk close (the alignment to the
    control loop, :func:`rig.recording.recorder.wait_for_gap`)."""

    def __init__(
        self,
        config: RecorderConfig,
        specs: Sequence[ChannelSpec],
        stream: IO[bytes],
        context: FileContext,
        counters: Counters,
        gap: Callable[[], None] | None = None,
    ) -> None:
        self.config = config
        self.specs = tuple(specs)
        self.stream = stream
        self.context = context
        self.c = counters
        self.gap = gap
        self.sink = _ErrorKeepingFile(stream)
        self.fox = foxglove.Context()
        self.writer: Any = None
        self.channels: list[Any] = []  # index: channel id - 1 (ids start at 1)
        self.encoders = [_encoder_for(spec) for spec in self.specs]
        self.status: Any = None
        self.chunk_bytes = 0
        self.chunk_messages = 0
        self.last_t_ns: int | None = None
        self.epoch_offset_ns = 0
        """Unix epoch [ns] minus ``time.monotonic_ns`` at :meth:`open`."""
        self.last_flush = self.last_status = time.monotonic()

    def open(self) -> None:
        """Start the file; called on the thread that then writes and closes it."""
        ctx = self.context
        self.writer = w = foxglove.open_mcap(
            self.sink,
            context=self.fox,
            writer_options=MCAPWriteOptions(
                compression=COMPRESSION[self.config.compression],
                profile="",
                chunk_size=None,  # chunks are closed by _close_chunk
                compression_threads=0,
            ),
        )
        self.channels.extend(self._channel(spec) for spec in self.specs)
        self.status = self._channel(
            ChannelSpec(
                0,
                RECORDER_STATUS_TOPIC,
                RECORDER_STATUS_SCHEMA,
                record_schema(
                    RECORDER_STATUS_SCHEMA, RECORDER_STATUS_FIELDS, "The recorder's own counters"
                ),
                tuple(f.name for f in RECORDER_STATUS_FIELDS),
                "record",
                {},
            )
        )
        now_mono = time.monotonic_ns()
        now_wall = time.time_ns()
        self.epoch_offset_ns = now_wall - now_mono
        w.write_metadata(
            RECORDING_METADATA,
            {
                "time_base": TIME_BASE_EPOCH,
                "epoch_offset_ns": str(self.epoch_offset_ns),
                "started_wall_ns": str(now_wall),
                "started_monotonic_ns": str(now_mono),
                "host": socket.gethostname(),
                "tag": ctx.tag,
                "file": ctx.path.name,
                "recorder_config": json.dumps(dataclasses.asdict(self.config)),
            },
        )
        w.write_metadata(
            CHANNELS_METADATA,
            {
                spec.topic: json.dumps(
                    {
                        "schema": spec.schema_name,
                        "encoding": "cdr" if spec.layout is not None else "json",
                        "fields": list(spec.fields),
                        "metadata": dict(spec.metadata),
                    }
                )
                for spec in self.specs
            },
        )
        if ctx.resolved_config is not None:
            flat: dict[str, str] = {}
            flatten("", ctx.resolved_config, flat)
            w.write_metadata(CONFIG_METADATA, flat)
            w.attach(
                create_time=now_wall,
                log_time=now_wall,
                name=CONFIG_ATTACHMENT,
                media_type="application/json",
                data=json.dumps(ctx.resolved_config, indent=2, default=str).encode(),
            )
        if ctx.dbc_text is not None:
            w.attach(
                create_time=now_wall,
                log_time=now_wall,
                name=DBC_ATTACHMENT,
                media_type="text/plain",
                data=ctx.dbc_text.encode(),
            )
        w.flush()
        self.sink.check()
        self.c.bytes = self.stream.tell()

    def _channel(self, spec: ChannelSpec) -> Any:
        """The SDK channel of ``spec``: ros2msg schema and CDR messages for a fixed
        layout, else JSON Schema and JSON; metadata ``fields`` lists the field names."""
        if spec.layout is not None:
            encoding, data, message_encoding = "ros2msg", spec.layout.ros2msg, "cdr"
        else:
            encoding, data = "jsonschema", json.dumps(spec.schema, sort_keys=False)
            message_encoding = "json"
        return foxglove.Channel(
            spec.topic,
            schema=foxglove.Schema(name=spec.schema_name, encoding=encoding, data=data.encode()),
            message_encoding=message_encoding,
            context=self.fox,
            metadata={**spec.metadata, "fields": ",".join(spec.fields)},
        )

    def write(self, cid: int, t_ns: int, values: tuple[Any, ...]) -> None:
        """Encode and add one message stamped ``t_ns`` (``time.monotonic_ns`` clock),
        logged at Unix epoch ``t_ns + epoch_offset_ns``; a bad one is counted in
        ``invalid``, not raised. Closes the chunk when it has reached ``chunk_size``.
        Write errors raise."""
        c = self.c
        try:
            if not (0 < cid <= len(self.channels)):
                raise ValueError(f"unknown channel id {cid!r}")
            if type(t_ns) is not int:
                raise ValueError(f"time stamp {t_ns!r} is not an integer [ns]")
            t_ns += self.epoch_offset_ns
            if not (0 <= t_ns < 1 << 64):
                raise ValueError(f"time stamp {t_ns!r} is not in [0, 2**64) ns of Unix epoch")
            data = self.encoders[cid - 1](t_ns, values)
        except Exception as exc:  # a bad message is counted, not fatal
            c.invalid += 1
            c.last_invalid = f"channel {cid!r}: {type(exc).__name__}: {exc}"
            return
        self.channels[cid - 1].log(data, log_time=t_ns)
        self.sink.check()
        c.written += 1
        self.chunk_messages += 1
        self.last_t_ns = t_ns
        self.chunk_bytes += MESSAGE_RECORD_OVERHEAD + len(data)
        if self.chunk_bytes >= self.config.chunk_size:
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
        """Close the open chunk (in the loop's gap) and hand it to the OS (and to disk
        when fsync is on)."""
        if self.gap is not None:
            self.gap()
        self.writer.flush()
        self.sink.check()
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
        data = JSON_ENCODER.encode(
            {
                "written": c.written,
                "dropped": dropped,
                "invalid": c.invalid,
                "queue_depth": queue_depth,
            }
        ).encode()
        self.status.log(data, log_time=self.last_t_ns)
        self.sink.check()
        self.chunk_bytes += MESSAGE_RECORD_OVERHEAD + len(data)

    def close(self, dropped: int) -> None:
        """Write the last status, the summary and the footer; close the file."""
        c = self.c
        self._write_status(dropped, 0)
        self.writer.write_metadata(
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
        self.writer.close()
        self.sink.check()
        c.durable = c.written
        self.stream.flush()
        if self.config.fsync:
            os.fsync(self.stream.fileno())
        c.bytes = self.stream.tell()
        self.stream.close()

    def cause(self, exc: BaseException) -> BaseException:
        """The OS error behind a failure of the writer (the SDK raises its own error
        for it), else ``exc`` itself."""
        return self.sink.error or exc

    def abandon(self) -> None:
        """Close the file after a failure, ignoring further errors."""
        if self.writer is not None:
            with contextlib.suppress(Exception):  # the SDK's error on a broken stream
                self.writer.close()
        try:
            self.stream.close()
        except Exception:  # the stream is already broken; nothing more to report
            raw = getattr(self.stream, "raw", None)
            if raw is not None:
                with contextlib.suppress(OSError):
                    raw.close()
