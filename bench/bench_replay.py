"""Replay speed in multiples of real time on the reference log (issue 6, target >= 100x).

    .venv/bin/python bench/bench_replay.py [--repeat 5] [--log LOG.mcap] [--long K]
                                           [--reader fast|mcap]

Three figures per log, each the median over ``--repeat`` runs:

* controller re-run: rig.replay.replay over an already loaded log (the controller
  stepped cycle by cycle, the comparison with the logged commands);
* load: rig.replay.load_replay_log (rig.logread's fast reader by default: it walks the
  MCAP records with struct, decompresses and CRC-checks each chunk, and, when the
  chunk is followed by MCAP message indexes of at least
  rig.logread.INDEX_MIN_ENTRIES messages, reads only the records of the channels
  replay needs through them; otherwise it walks every record, skipping the
  messages of the channels replay does not need, CAN frames included, without decoding
  them; then it decodes the five controller channels' messages with orjson and reads
  the needed fields column by column);
  ``--reader mcap`` loads through the mcap library's StreamReader and json instead;
* end to end: load plus re-run, in process.

Without ``--log`` two logs are measured: the committed reference (recorded without
message indexes) and the same recording re-recorded with rig.recorder.Recorder
(writer thread, ``message_index = true``, the reference's chunking: one 16 MiB chunk
per 10 s) under /tmp: the same channels, the same messages (payload bytes checked) at
the same times; only the recorder's own /rig/recorder/status messages are its own.

``--long K`` benchmarks a longer log built from the reference instead: K copies one
after the other (written with the mcap library, 64 KiB zstd chunks as the recorder's
default, under /tmp, not in git), once without and once with message indexes; between
copies one extra /meas/laser message makes a gap, so each copy's controller state is
re-seeded from the log and the replay stays exact.

Speed = the log's duration / the wall time.
"""

from __future__ import annotations

import argparse
import base64
import functools
import json
import statistics
import tempfile
import time
from pathlib import Path

from roller_rig.rig.daemon.channels import Laser
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.tools import replay as replay_mod
from roller_rig.rig.tools.replay import load_replay_log, replay

REFERENCE = Path(__file__).parents[1] / "tests" / "data" / "replay" / "reference.mcap"


def rerecord(
    src: Path,
    out: Path,
    *,
    message_index: bool = True,
    chunk_size: int = 16 * 1024 * 1024,
    flush_interval_s: float = 10.0,
) -> Path:
    """Record the messages of the recording ``src`` again with rig.recorder.Recorder
    (writer thread) into ``out``: the same channels (ids, topics, schemas, metadata),
    the same message payloads at the same log times, in file order, the same
    ``config.json`` and ``rig.dbc``; the recorder writes its own status channel
    (/rig/recorder/status), whose messages in ``src`` are left out. Checks that every
    payload reads back as the same JSON (keys in order, floats bit for bit: the
    recorder's orjson may write a float in another form, 1e-05 as 1e-5); returns
    ``out``."""
    from mcap.reader import make_reader

    from roller_rig.rig.recording.recorder import (
        CAN_FRAME_SCHEMA,
        RECORDER_STATUS_TOPIC,
        Field,
        Recorder,
        RecorderConfig,
    )

    with src.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        messages = [
            (ch.id, m.log_time, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)
            if ch.topic != RECORDER_STATUS_TOPIC
        ]
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    rec = Recorder(
        RecorderConfig(
            chunk_size=chunk_size,
            flush_interval_s=flush_interval_s,
            status_interval_s=60.0,
            message_index=message_index,
            writer="thread",
            queue_capacity=10_000_000,
        ),
        dbc_text=attachments["rig.dbc"].decode() if "rig.dbc" in attachments else None,
        resolved_config=json.loads(attachments["config.json"])
        if "config.json" in attachments
        else None,
    )
    ids: dict[int, int] = {}
    fields: dict[int, list[str]] = {}
    frames: set[int] = set()
    for cid, ch in sorted(summary.channels.items()):
        if ch.topic == RECORDER_STATUS_TOPIC:
            continue
        schema = summary.schemas[ch.schema_id]
        meta = {k: v for k, v in ch.metadata.items() if k != "fields"}
        if schema.name == CAN_FRAME_SCHEMA:
            direction = "tx" if meta["direction"] == "tx" else "rx"
            ids[cid] = rec.register_frame_channel(ch.topic, bus=meta["bus"], direction=direction)
            frames.add(cid)
            continue
        doc = json.loads(schema.data)
        fields[cid] = ch.metadata["fields"].split(",")
        ids[cid] = rec.register_channel(
            ch.topic,
            schema.name,
            [
                Field(
                    f,
                    doc["properties"][f]["type"],
                    description=doc["properties"][f].get("description", ""),
                )
                for f in fields[cid]
            ],
            description=doc.get("description", ""),
            metadata=meta,
        )
    rec.start(out)
    for cid, t, data in messages:
        obj = json.loads(data)
        if cid in frames:
            ok = rec.push_frame(
                ids[cid],
                t,
                obj["id"],
                obj["is_fd"],
                obj["is_extended"],
                obj["is_error"],
                obj["dlc"],
                base64.b64decode(obj["data"]),
                obj["bitrate_switch"],
                obj["error_state_indicator"],
            )
        else:
            ok = rec.push(ids[cid], t, tuple(obj.get(f) for f in fields[cid]))
        assert ok, "the recorder refused a message"
    status = rec.stop()
    assert status.state == "stopped" and not status.invalid, status
    with out.open("rb") as fh:
        reader = make_reader(fh)
        topic_of = {c.id: c.topic for c in summary.channels.values()}
        got = [
            (ch.topic, m.log_time, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)
            if ch.topic != RECORDER_STATUS_TOPIC
        ]
    want = [(topic_of[c], t, d) for c, t, d in messages]
    assert [(c, t) for c, t, _ in got] == [(c, t) for c, t, _ in want], "messages differ"
    assert all(
        _exact(json.loads(a)) == _exact(json.loads(b))
        for (_, _, a), (_, _, b) in zip(got, want, strict=True)
    ), "payloads differ"
    return out


def _exact(value: object) -> object:
    """A JSON value with its floats as their hex form (so -0.0 != 0.0 and NaN == NaN)
    and its objects as lists of items (so key order counts)."""
    if isinstance(value, float):
        return ("float", value.hex())
    if isinstance(value, dict):
        return [(k, _exact(v)) for k, v in value.items()]
    if isinstance(value, list):
        return [_exact(v) for v in value]
    return value


def build_long_log(k: int, out: Path, message_index: bool = False) -> Path:
    """K copies of the reference log, shifted in time, with a gap between copies
    (with MCAP message indexes after every chunk when ``message_index``)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    with REFERENCE.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        messages = [(ch.id, m.log_time, m.data) for _, ch, m in reader.iter_messages()]
        attachments = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    first = min(t for _, t, _ in messages)
    span = max(t for _, t, _ in messages) - first + 1_000_000
    laser = next(c.id for c in summary.channels.values() if c.topic == Laser.topic)
    laser_msg = next(d for cid, _, d in messages if cid == laser)
    with out.open("wb") as fh:
        w = Writer(
            fh,
            chunk_size=65536,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL if message_index else IndexType.CHUNK,
        )
        w.start()
        schema_ids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        channel_ids = {
            cid: w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
            )
            for cid, c in summary.channels.items()
        }
        for i in range(k):
            shift = i * (span + 1_000_000)
            if i:  # a cycle in /meas/laser only: replay sees a gap and re-seeds the state
                t = shift + first - 1_000_000
                w.add_message(channel_ids[laser], log_time=t, data=laser_msg, publish_time=t)
            for cid, t, data in messages:
                w.add_message(
                    channel_ids[cid], log_time=t + shift, data=data, publish_time=t + shift
                )
        for name, media, data in attachments:
            w.add_attachment(
                log_time=first, create_time=first, name=name, media_type=media, data=data
            )
        for name, meta in metadata:
            w.add_metadata(name, meta)
        w.finish()
    return out


def measure(path: Path, repeat: int, reader: str) -> None:
    """Print the three figures for one log."""
    rerun: list[float] = []
    load: list[float] = []
    total: list[float] = []
    log = load_replay_log(path)
    for _ in range(repeat):
        t0 = time.perf_counter()
        lg = load_replay_log(path)
        t1 = time.perf_counter()
        res = replay(lg)
        t2 = time.perf_counter()
        assert res.exact
        rerun.append(t2 - t1)
        load.append(t1 - t0)
        total.append(t2 - t0)
    scan = logread._FastScan(path, ())
    scan.run()
    d = log.duration_s
    rr, ld, tt = statistics.median(rerun), statistics.median(load), statistics.median(total)
    print(
        f"log {path.name}: {log.cycles} cycles, {d:.3f} s, "
        f"{path.stat().st_size / 1e3:.0f} kB; reader {reader}; chunks read through message "
        f"indexes {scan.indexed_chunks}, walked {scan.walked_chunks}"
    )
    print(
        f"  controller re-run: {rr * 1e3:.1f} ms = {d / rr:.0f}x real time "
        f"({rr / log.cycles * 1e6:.1f} us per cycle), median of {repeat}"
    )
    print(
        f"  load (read + decode): {ld * 1e3:.1f} ms = {d / ld:.0f}x real time, median of {repeat}"
    )
    print(
        f"  end to end (load + re-run): {tt * 1e3:.1f} ms = {d / tt:.0f}x real time, "
        f"median of {repeat}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--log", type=Path, default=None, help="benchmark this log only")
    ap.add_argument(
        "--long",
        type=int,
        default=0,
        metavar="K",
        help="benchmark K copies of the reference log instead (without and with indexes)",
    )
    ap.add_argument("--reader", choices=("fast", "mcap"), default="fast")
    args = ap.parse_args()
    tmp = Path(tempfile.gettempdir())
    if args.log is not None:
        paths = [args.log]
    elif args.long:
        paths = [
            build_long_log(
                args.long, tmp / f"rig-bench-replay-long-{args.long}{suffix}.mcap", index
            )
            for index, suffix in ((False, ""), (True, "-indexed"))
        ]
    else:
        paths = [REFERENCE, rerecord(REFERENCE, tmp / "rig-bench-replay-indexed.mcap")]
    if args.reader != "fast":
        replay_mod.logread.scan_log = functools.partial(  # type: ignore[assignment]
            logread.scan_log, reader=args.reader
        )
    for path in paths:
        measure(path, args.repeat, args.reader)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
